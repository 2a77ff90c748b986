//! The optional onnxruntime engine (`--features ort`), loaded at run time from the shared
//! library named by `ORT_DYLIB_PATH` — for example the `libonnxruntime.so` inside the PyPI
//! `onnxruntime` wheel (1.31 or newer). onnxruntime handles whole batches well, so a batch is
//! one call, parallelised by onnxruntime's own intra-op threads.

use std::sync::OnceLock;

use parking_lot::Mutex;

use ort::environment::Environment;
use ort::session::Session;
use ort::value::Tensor;

use super::PolicyError;
use super::contract::{ModelFile, OUT_FEATURES, OUT_LOGITS, OUT_VALUE};
use super::engine::{InferenceEngine, Outputs};

fn err(e: impl Into<ort::Error>) -> PolicyError {
    PolicyError::Runtime {
        engine: "onnxruntime",
        cause: Box::new(e.into()),
    }
}

/// The process-wide onnxruntime environment, created on first use.
fn environment() -> Result<&'static Environment, PolicyError> {
    static ENV: OnceLock<Result<Environment, String>> = OnceLock::new();
    ENV.get_or_init(|| {
        let path = std::env::var("ORT_DYLIB_PATH").map_err(|_| {
            "set ORT_DYLIB_PATH to libonnxruntime.so (e.g. from the PyPI onnxruntime wheel)"
                .to_string()
        })?;
        ort::init_from(&path)
            .map_err(|e| format!("loading {path}: {e}"))?
            .build()
            .map_err(|e| e.to_string())
    })
    .as_ref()
    .map_err(|e| PolicyError::Engine(format!("onnxruntime: {e}")))
}

/// A model in onnxruntime.
pub struct OrtEngine {
    session: Mutex<Session>,
    chw: [usize; 3],
    actions: usize,
    features: usize,
}

impl OrtEngine {
    /// Loads a validated model with `threads` intra-op threads.
    pub fn new(file: &ModelFile, bytes: &[u8], threads: usize) -> Result<Self, PolicyError> {
        let session = Session::builder(environment()?)
            .map_err(err)?
            .with_intra_threads(threads)
            .map_err(err)?
            .commit_from_memory(bytes)
            .map_err(err)?;
        Ok(Self {
            session: Mutex::new(session),
            chw: [file.frames, file.height_px, file.width_px],
            actions: file.actions,
            features: file.features,
        })
    }
}

impl InferenceEngine for OrtEngine {
    fn run(&self, obs: &[f32], n: usize) -> Result<Outputs, PolicyError> {
        let [c, h, w] = self.chw;
        if obs.len() != n * c * h * w {
            return Err(PolicyError::Input(format!(
                "expected {n} observations of {} values, got {}",
                c * h * w,
                obs.len()
            )));
        }
        let input = Tensor::from_array(([n, c, h, w], obs.to_vec())).map_err(err)?;
        let mut session = self.session.lock();
        let out = session.run(ort::inputs!["obs" => input]).map_err(err)?;
        let take = |name: &str, per: usize| -> Result<Vec<f32>, PolicyError> {
            let (_, data) = out[name].try_extract_tensor::<f32>().map_err(err)?;
            if data.len() != n * per {
                return Err(PolicyError::Engine(format!(
                    "output {name} has {} values, expected {}",
                    data.len(),
                    n * per
                )));
            }
            Ok(data.to_vec())
        };
        Ok(Outputs {
            n,
            logits: take(OUT_LOGITS, self.actions)?,
            value: take(OUT_VALUE, 1)?,
            features: take(OUT_FEATURES, self.features)?,
        })
    }

    fn name(&self) -> &'static str {
        "onnxruntime"
    }
}
