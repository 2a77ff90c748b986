//! The risk measures on numpy arrays: the same functions `cptrl risk` and the service call.

use cptrl_risk::report::{RiskRequest, report};
use cptrl_risk::stats::{Bootstrap, Episode};
use cptrl_risk::{Measure, Objective, Sample};
use numpy::PyReadonlyArray1;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use super::value_error;

/// The most samples one call takes (8 bytes each: 800 MB), so a mistake costs bounded memory.
const MAX_SAMPLES: usize = 100_000_000;

fn json_error(what: &str, e: serde_json::Error) -> PyErr {
    PyValueError::new_err(format!("{what}: {e}"))
}

/// `cptrl risk` on a request (JSON, the CLI's input), returning the report (JSON, its output).
#[pyfunction]
pub fn risk_report(py: Python<'_>, request_json: &str) -> PyResult<String> {
    let request: RiskRequest =
        serde_json::from_str(request_json).map_err(|e| json_error("risk request", e))?;
    check_len(request.samples.len())?;
    let out = py
        .allow_threads(|| report(&request))
        .map_err(|e| value_error("risk", &e))?;
    serde_json::to_string(&out).map_err(|e| json_error("risk report", e))
}

/// The value of one measure (`measure_json`: `{"measure": "cpt", …}` as in a Stage 2 job) on
/// `rewards`, with optional per-sample `progress_frac` (the paper's reference rule) and
/// `reference` points (`{"rule": "per_sample"}`).
#[pyfunction]
#[pyo3(signature = (measure_json, rewards, progress_frac = None, reference = None))]
pub fn objective_value(
    py: Python<'_>,
    measure_json: &str,
    rewards: PyReadonlyArray1<'_, f64>,
    progress_frac: Option<PyReadonlyArray1<'_, f64>>,
    reference: Option<PyReadonlyArray1<'_, f64>>,
) -> PyResult<f64> {
    let measure: Measure =
        serde_json::from_str(measure_json).map_err(|e| json_error("measure", e))?;
    let objective = Objective::try_from(measure).map_err(|e| value_error("measure", &e))?;
    let rewards = rewards.as_slice()?;
    check_len(rewards.len())?;
    let column =
        |a: &Option<PyReadonlyArray1<'_, f64>>, name: &str| -> PyResult<Option<Vec<f64>>> {
            let Some(a) = a else { return Ok(None) };
            let s = a.as_slice()?;
            if s.len() != rewards.len() {
                return Err(PyValueError::new_err(format!(
                    "{name} has {} values for {} rewards",
                    s.len(),
                    rewards.len()
                )));
            }
            Ok(Some(s.to_vec()))
        };
    let progress = column(&progress_frac, "progress_frac")?;
    let refs = column(&reference, "reference")?;
    let samples: Vec<Sample> = rewards
        .iter()
        .enumerate()
        .map(|(i, &reward)| Sample {
            reward,
            progress_frac: progress.as_ref().map_or(0.0, |p| p[i]),
            reference: refs.as_ref().map(|r| r[i]),
        })
        .collect();
    py.allow_threads(|| objective.evaluate(&samples))
        .map_err(|e| value_error("measure", &e))
}

/// Tables 1–2 and the scores of a set of episodes (`cptrl_risk::stats::summarize`), as JSON.
#[pyfunction]
#[pyo3(signature = (reward, progress_m, time_s, velocity_mps, success, full_progress_m = 10.0, bootstrap_json = None))]
#[allow(clippy::too_many_arguments)] // one column per Table 1/2 field, as the Python API names them
pub fn summarize(
    py: Python<'_>,
    reward: PyReadonlyArray1<'_, f64>,
    progress_m: PyReadonlyArray1<'_, f64>,
    time_s: PyReadonlyArray1<'_, f64>,
    velocity_mps: PyReadonlyArray1<'_, f64>,
    success: PyReadonlyArray1<'_, bool>,
    full_progress_m: f64,
    bootstrap_json: Option<&str>,
) -> PyResult<String> {
    let bootstrap: Bootstrap = match bootstrap_json {
        Some(j) => serde_json::from_str(j).map_err(|e| json_error("bootstrap", e))?,
        None => Bootstrap::default(),
    };
    let reward = reward.as_slice()?;
    check_len(reward.len())?;
    let cols = [
        progress_m.as_slice()?,
        time_s.as_slice()?,
        velocity_mps.as_slice()?,
    ];
    let success = success.as_slice()?;
    let names = ["progress_m", "time_s", "velocity_mps"];
    for (c, name) in cols.iter().zip(names) {
        if c.len() != reward.len() {
            return Err(PyValueError::new_err(format!(
                "{name} has {} values for {} rewards",
                c.len(),
                reward.len()
            )));
        }
    }
    if success.len() != reward.len() {
        return Err(PyValueError::new_err(format!(
            "success has {} values for {} rewards",
            success.len(),
            reward.len()
        )));
    }
    if !(full_progress_m.is_finite() && full_progress_m > 0.0) {
        return Err(PyValueError::new_err(format!(
            "full_progress_m must be a positive number of metres, got {full_progress_m}"
        )));
    }
    let episodes: Vec<Episode> = (0..reward.len())
        .map(|i| Episode {
            reward: reward[i],
            progress_m: cols[0][i],
            time_s: cols[1][i],
            velocity_mps: cols[2][i],
            success: success[i],
        })
        .collect();
    let summary = py
        .allow_threads(|| cptrl_risk::stats::summarize(&episodes, full_progress_m, &bootstrap))
        .map_err(|e| value_error("summarize", &e))?;
    serde_json::to_string(&summary).map_err(|e| json_error("summary", e))
}

fn check_len(n: usize) -> PyResult<()> {
    if n > MAX_SAMPLES {
        return Err(PyValueError::new_err(format!(
            "{n} samples is over the limit of {MAX_SAMPLES}"
        )));
    }
    Ok(())
}
