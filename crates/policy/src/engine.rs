//! Running a policy file: the [`InferenceEngine`] trait and its default, pure-Rust `tract`
//! implementation (load → optimise → run, as tract intends).
//!
//! tract runs large batches slowly on CPU (on the paper net: ~870 samples/s
//! at batch 64 on one thread, against ~3,700 for the same batch split into batch-1 runs over two
//! threads), so the model is optimised for batch 1 and a batch is spread over the rayon pool.
//! `benches/policy.rs` measured this layout at 2,731 samples/s for batch 64 on two cores here.

use std::sync::Arc;

use rayon::prelude::*;
use tract_onnx::prelude::*;

use super::PolicyError;
use super::contract::{ModelFile, OUT_FEATURES, OUT_LOGITS, OUT_VALUE};

/// A batch of network outputs, row-major.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Outputs {
    pub n: usize,
    /// `[n, A]`.
    pub logits: Vec<f32>,
    /// `[n]`.
    pub value: Vec<f32>,
    /// `[n, F]`.
    pub features: Vec<f32>,
}

/// Something that runs a conforming model on a batch of observations.
pub trait InferenceEngine: Send + Sync {
    /// Runs `n` observations (`obs` is `[n, C, H, W]`, row-major).
    fn run(&self, obs: &[f32], n: usize) -> Result<Outputs, PolicyError>;

    /// A short name for logs and benchmarks.
    fn name(&self) -> &'static str;
}

/// The tract engine: one optimised batch-1 plan, shared by every thread.
pub struct TractEngine {
    plan: Arc<TypedRunnableModel>,
    /// Reusable run states (one per concurrent caller): spawning one per call reallocates every
    /// intermediate buffer.
    states: parking_lot::Mutex<Vec<TypedSimpleState>>,
    chw: [usize; 3],
    actions: usize,
    features: usize,
    /// Positions of logits, value and features among the model's outputs.
    order: [usize; 3],
}

fn engine_err(e: tract_onnx::prelude::TractError) -> PolicyError {
    PolicyError::Runtime {
        engine: "tract",
        cause: e.into(),
    }
}

impl TractEngine {
    /// Loads and optimises a validated model.
    pub fn new(file: &ModelFile) -> Result<Self, PolicyError> {
        let graph = file.graph()?;
        let position = |name: &str| {
            graph
                .output
                .iter()
                .position(|o| o.name == name)
                .ok_or_else(|| PolicyError::Contract(format!("missing output {name:?}")))
        };
        let order = [
            position(OUT_LOGITS)?,
            position(OUT_VALUE)?,
            position(OUT_FEATURES)?,
        ];
        let chw = file.chw();
        // A hostile graph that passes the contract could still trip an assertion inside the
        // optimiser: that is a refusal of the file, not a crash of the process.
        let plan = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            tract_onnx::onnx()
                .model_for_proto_model(file.proto())
                .and_then(|m| m.with_input_fact(0, f32::fact([1, chw[0], chw[1], chw[2]]).into()))
                .and_then(|m| m.into_optimized())
                .and_then(|m| m.into_runnable())
        }))
        .map_err(|_| {
            PolicyError::Engine("the model could not be optimised (the engine panicked)".into())
        })?
        .map_err(engine_err)?;
        Ok(Self {
            plan,
            states: Default::default(),
            chw,
            actions: file.actions(),
            features: file.features(),
            order,
        })
    }

    fn run_one(&self, obs: &[f32]) -> Result<(Vec<f32>, f32, Vec<f32>), PolicyError> {
        let [c, h, w] = self.chw;
        let input = Tensor::from_shape(&[1, c, h, w], obs).map_err(engine_err)?;
        let pooled = self.states.lock().pop();
        let mut state = match pooled {
            Some(s) => s,
            None => self.plan.spawn().map_err(engine_err)?,
        };
        let out = state.run(tvec!(input.into_tvalue())).map_err(engine_err)?;
        self.states.lock().push(state);
        let view = |k: usize, len: usize| -> Result<Vec<f32>, PolicyError> {
            let plain = out[self.order[k]].try_as_plain_ram().map_err(engine_err)?;
            let v = plain.as_slice::<f32>().map_err(engine_err)?;
            if v.len() != len {
                return Err(PolicyError::Engine(format!(
                    "output {k} has {} values, expected {len}",
                    v.len()
                )));
            }
            Ok(v.to_vec())
        };
        Ok((
            view(0, self.actions)?,
            view(1, 1)?[0],
            view(2, self.features)?,
        ))
    }
}

impl InferenceEngine for TractEngine {
    fn run(&self, obs: &[f32], n: usize) -> Result<Outputs, PolicyError> {
        let len: usize = self.chw.iter().product();
        if obs.len() != n * len {
            return Err(PolicyError::Input(format!(
                "expected {n} observations of {len} values, got {} values",
                obs.len()
            )));
        }
        let rows: Vec<_> = obs
            .par_chunks(len)
            .map(|x| self.run_one(x))
            .collect::<Result<_, _>>()?;
        let mut out = Outputs {
            n,
            ..Outputs::default()
        };
        for (logits, value, features) in rows {
            out.logits.extend(logits);
            out.value.push(value);
            out.features.extend(features);
        }
        Ok(out)
    }

    fn name(&self) -> &'static str {
        "tract"
    }
}
