//! Many CrowdSim environments stepped in lockstep, in parallel, into numpy buffers.

use std::sync::Arc;

use cptrl_sim::{EnvBatch, EpisodeOutcome, ObsBuf, ScenarioConfig, StepBufs, Termination};
use numpy::{PyArray1, PyArray4, PyArrayMethods, PyReadonlyArray1, PyUntypedArrayMethods};
use pyo3::exceptions::{PyRuntimeError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyString};

use super::value_error;

/// The most environments one vector holds: each renders its own frames, so this bounds memory.
const MAX_ENVS: usize = 4096;

/// The paper's scenario (the defaults of `ScenarioConfig`), as JSON.
#[pyfunction]
pub fn default_scenario_json() -> String {
    serde_json::to_string(&ScenarioConfig::default()).expect("the default config serialises")
}

/// Parses and validates a scenario: an unknown key or a bad value is refused with its path.
fn scenario_from_json(json: &str) -> PyResult<ScenarioConfig> {
    let de = &mut serde_json::Deserializer::from_str(json);
    let cfg: ScenarioConfig = serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        PyValueError::new_err(format!("scenario config: {path}: {}", e.into_inner()))
    })?;
    cfg.validate()
        .map_err(|e| value_error("scenario config", &e))?;
    Ok(cfg)
}

/// `num_envs` CrowdSim environments of one scenario, stepped together. Observations are written
/// into a caller-owned `(num_envs, frames, height, width)` C-contiguous numpy array of `float32`
/// (values in [0, 1]) or `uint8` (the same scaled by 255), with the GIL released.
///
/// Seeds: after `reset(seeds)`, environment `i` plays `seeds[i]`, then (autoreset)
/// `seeds[i] + num_envs`, `seeds[i] + 2·num_envs`, … — so seeds `s + i` enumerate `s, s+1, …`
/// across the vector. Each episode equals `cptrl sim run --seed` of its seed, bit for bit.
#[pyclass(module = "cptrl._native")]
pub struct VecEnv {
    batch: EnvBatch,
}

#[pymethods]
impl VecEnv {
    #[new]
    #[pyo3(signature = (config_json, num_envs, autoreset = true))]
    fn new(config_json: &str, num_envs: usize, autoreset: bool) -> PyResult<Self> {
        if !(1..=MAX_ENVS).contains(&num_envs) {
            return Err(PyValueError::new_err(format!(
                "num_envs must be in 1..={MAX_ENVS}, got {num_envs}"
            )));
        }
        let cfg = Arc::new(scenario_from_json(config_json)?);
        let batch = EnvBatch::new(cfg, num_envs, autoreset)
            .map_err(|e| value_error("scenario config", &e))?;
        Ok(Self { batch })
    }

    #[getter]
    fn num_envs(&self) -> usize {
        self.batch.len()
    }

    /// `(frames, height, width)` of one observation.
    #[getter]
    fn obs_shape(&self) -> (usize, usize, usize) {
        let o = &self.batch.config().observation;
        (o.frames, o.height_px, o.width_px)
    }

    #[getter]
    fn num_actions(&self) -> usize {
        self.batch.config().num_actions()
    }

    /// The scenario with every default filled in, as JSON.
    #[getter]
    fn config_json(&self) -> String {
        serde_json::to_string(&**self.batch.config()).expect("a validated config serialises")
    }

    /// Starts environment `i` on `seeds[i]` wherever `mask[i]` (all when no mask) and writes
    /// their first observations into `obs`.
    #[pyo3(signature = (seeds, obs, mask = None))]
    fn reset(
        &mut self,
        py: Python<'_>,
        seeds: PyReadonlyArray1<'_, u64>,
        obs: &Bound<'_, PyAny>,
        mask: Option<PyReadonlyArray1<'_, bool>>,
    ) -> PyResult<()> {
        let seeds = seeds.as_slice()?;
        let mask = mask.as_ref().map(|m| m.as_slice()).transpose()?;
        let shape = self.obs_shape();
        let batch = &mut self.batch;
        with_obs(obs, batch.len(), shape, |buf| {
            py.allow_threads(|| batch.reset(seeds, mask, buf))
        })?
        .map_err(|e| value_error("reset", &e))
    }

    /// Writes the current observation of every environment where `mask[i]` (all when no mask).
    #[pyo3(signature = (obs, mask = None))]
    fn observe(
        &mut self,
        py: Python<'_>,
        obs: &Bound<'_, PyAny>,
        mask: Option<PyReadonlyArray1<'_, bool>>,
    ) -> PyResult<()> {
        let mask = mask.as_ref().map(|m| m.as_slice()).transpose()?;
        let shape = self.obs_shape();
        let batch = &mut self.batch;
        with_obs(obs, batch.len(), shape, |buf| {
            py.allow_threads(|| batch.observe(mask, buf))
        })?
        .map_err(|e| value_error("observe", &e))
    }

    /// Resets, on their next seeds, the environments whose episode ended, writing only their
    /// first observations into `obs`; returns their indices (Stable-Baselines3's same-step
    /// autoreset).
    fn reset_ended(&mut self, py: Python<'_>, obs: &Bound<'_, PyAny>) -> PyResult<Vec<usize>> {
        let shape = self.obs_shape();
        let batch = &mut self.batch;
        with_obs(obs, batch.len(), shape, |buf| {
            py.allow_threads(|| batch.reset_ended(buf))
        })?
        .map_err(|e| value_error("reset", &e))
    }

    /// Steps every environment with `actions[i]` (an integer array) and writes observations,
    /// rewards and gymnasium's `terminated` (goal, collision) and `truncated` (time limit) flags
    /// into the given arrays. Returns `None` when no episode ended, else `(mask, columns)`: the
    /// ended environments and their outcome records as one array per field (`seed`, `steps`,
    /// `time_s`, `reward`, `progress_m`, `velocity_mps`, `success`, `outcome`, `peds`), zero
    /// (or `None`) where the mask is false.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: &Bound<'py, PyAny>,
        obs: &Bound<'py, PyAny>,
        rewards: &Bound<'py, PyArray1<f64>>,
        terminated: &Bound<'py, PyArray1<bool>>,
        truncated: &Bound<'py, PyArray1<bool>>,
    ) -> PyResult<Option<Ended<'py>>> {
        let actions = indices(actions, self.batch.len())?;
        let mut rewards = rewards.try_readwrite()?;
        let mut terminated = terminated.try_readwrite()?;
        let mut truncated = truncated.try_readwrite()?;
        let (rewards, terminated, truncated) = (
            rewards.as_slice_mut()?,
            terminated.as_slice_mut()?,
            truncated.as_slice_mut()?,
        );
        let shape = self.obs_shape();
        let batch = &mut self.batch;
        let outcomes = with_obs(obs, batch.len(), shape, |obs| {
            let out = StepBufs {
                obs,
                rewards,
                terminated,
                truncated,
            };
            py.allow_threads(|| batch.step(&actions, out))
        })?
        .map_err(|e| match e {
            cptrl_sim::SimError::NotRunning { .. } => PyRuntimeError::new_err(e.to_string()),
            e => value_error("step", &e),
        })?;
        outcome_columns(py, &outcomes)
    }

    /// Environment `i`'s state in world coordinates (m): for checks and replays.
    fn state<'py>(&self, py: Python<'py>, i: usize) -> PyResult<Bound<'py, PyDict>> {
        let env = self.batch.env(i).ok_or_else(|| {
            PyValueError::new_err(format!("index {i} out of range 0..{}", self.batch.len()))
        })?;
        let w = env.world();
        let d = PyDict::new(py);
        d.set_item("seed", w.seed())?;
        d.set_item("time_s", w.time_s())?;
        d.set_item("robot", (w.robot().x, w.robot().y))?;
        d.set_item("goal", (w.goal().x, w.goal().y))?;
        d.set_item("start", (w.start().x, w.start().y))?;
        let peds: Vec<(f64, f64)> = w
            .pedestrians()
            .iter()
            .map(|p| (p.position.x, p.position.y))
            .collect();
        d.set_item("peds", peds)?;
        Ok(d)
    }
}

/// The actions as indices; a negative one is refused here, one past the action set by the batch.
fn indices(actions: &Bound<'_, PyAny>, n: usize) -> PyResult<Vec<usize>> {
    let raw: Vec<i64> = actions.extract().map_err(|_| {
        PyTypeError::new_err(format!("actions must be {n} integers (an int array)"))
    })?;
    raw.iter()
        .enumerate()
        .map(|(i, &a)| {
            usize::try_from(a).map_err(|_| {
                PyValueError::new_err(format!(
                    "actions[{i}] = {a} is out of range: it is negative"
                ))
            })
        })
        .collect()
}

/// Runs `f` on `obs`, a C-contiguous `(n, frames, height, width)` array of `float32` or
/// `uint8`, as the batch's observation buffer.
fn with_obs<R>(
    obs: &Bound<'_, PyAny>,
    n: usize,
    (c, h, w): (usize, usize, usize),
    f: impl FnOnce(ObsBuf<'_>) -> R,
) -> PyResult<R> {
    let want = [n, c, h, w];
    let shape_err = |got: &[usize]| {
        PyValueError::new_err(format!(
            "obs must have shape {want:?} (C-contiguous), got {got:?}"
        ))
    };
    if let Ok(a) = obs.downcast::<PyArray4<f32>>() {
        let mut rw = a.try_readwrite()?;
        if rw.shape() != want {
            return Err(shape_err(rw.shape()));
        }
        let data = rw.as_slice_mut().map_err(|_| shape_err(&want))?;
        return Ok(f(ObsBuf::F32(data)));
    }
    if let Ok(a) = obs.downcast::<PyArray4<u8>>() {
        let mut rw = a.try_readwrite()?;
        if rw.shape() != want {
            return Err(shape_err(rw.shape()));
        }
        let data = rw.as_slice_mut().map_err(|_| shape_err(&want))?;
        return Ok(f(ObsBuf::U8(data)));
    }
    Err(PyTypeError::new_err(
        "obs must be a 4-d numpy array of float32 or uint8",
    ))
}

/// `(mask, columns)`: which environments' episodes ended, and their records, one array per
/// field over the batch (see `VecEnv::step`).
type Ended<'py> = (Bound<'py, PyArray1<bool>>, Bound<'py, PyDict>);

/// The ended episodes' records as columns over the batch (see `VecEnv::step`).
fn outcome_columns<'py>(
    py: Python<'py>,
    outcomes: &[Option<EpisodeOutcome>],
) -> PyResult<Option<Ended<'py>>> {
    if outcomes.iter().all(Option::is_none) {
        return Ok(None);
    }
    let col = |f: fn(&EpisodeOutcome) -> f64| -> Vec<f64> {
        outcomes.iter().map(|o| o.as_ref().map_or(0.0, f)).collect()
    };
    // Counts as int64, as gymnasium batches Python ints; seeds as uint64, their full range.
    let count = |f: fn(&EpisodeOutcome) -> u32| -> Vec<i64> {
        outcomes
            .iter()
            .map(|o| o.as_ref().map_or(0, |o| i64::from(f(o))))
            .collect()
    };
    let seeds: Vec<u64> = outcomes.iter().map(|o| o.map_or(0, |o| o.seed)).collect();
    let d = PyDict::new(py);
    d.set_item("seed", PyArray1::from_vec(py, seeds))?;
    d.set_item("peds", PyArray1::from_vec(py, count(|o| o.peds)))?;
    d.set_item("steps", PyArray1::from_vec(py, count(|o| o.steps)))?;
    d.set_item("time_s", PyArray1::from_vec(py, col(|o| o.time_s)))?;
    d.set_item("reward", PyArray1::from_vec(py, col(|o| o.reward)))?;
    d.set_item("progress_m", PyArray1::from_vec(py, col(|o| o.progress_m)))?;
    d.set_item(
        "velocity_mps",
        PyArray1::from_vec(py, col(|o| o.velocity_mps)),
    )?;
    let success: Vec<bool> = outcomes
        .iter()
        .map(|o| o.is_some_and(|o| o.success))
        .collect();
    d.set_item("success", PyArray1::from_vec(py, success))?;
    let name = |t: Termination| match t {
        Termination::Goal => "goal",
        Termination::Collision => "collision",
        Termination::Timeout => "timeout",
    };
    let names: Vec<PyObject> = outcomes
        .iter()
        .map(|o| match o {
            Some(o) => PyString::new(py, name(o.outcome)).into_any().unbind(),
            None => py.None(),
        })
        .collect();
    d.set_item("outcome", PyArray1::from_vec(py, names))?;
    let mask: Vec<bool> = outcomes.iter().map(Option::is_some).collect();
    Ok(Some((PyArray1::from_vec(py, mask), d)))
}
