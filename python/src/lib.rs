//! `cptrl._native`: CrowdSim and the risk measures for Python. The Python package (`cptrl`)
//! wraps these in gymnasium's `Env` and `VectorEnv` and in `cptrl.risk`; this module holds only
//! what must be native: stepping many environments in parallel with the GIL released, rendering
//! straight into numpy buffers the caller owns, and the risk code `cptrl risk` runs.

mod risk;
mod vector;

use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

/// A Python `ValueError` carrying an error's whole chain of causes.
fn value_error(context: &str, e: &dyn std::error::Error) -> PyErr {
    let mut msg = format!("{context}: {e}");
    let mut source = e.source();
    while let Some(s) = source {
        msg.push_str(&format!(": {s}"));
        source = s.source();
    }
    PyValueError::new_err(msg)
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("RENDERER_VERSION", cptrl_sim::RENDERER_VERSION.to_string())?;
    m.add_class::<vector::VecEnv>()?;
    m.add_function(wrap_pyfunction!(vector::default_scenario_json, m)?)?;
    m.add_function(wrap_pyfunction!(risk::risk_report, m)?)?;
    m.add_function(wrap_pyfunction!(risk::objective_value, m)?)?;
    m.add_function(wrap_pyfunction!(risk::summarize, m)?)?;
    Ok(())
}
