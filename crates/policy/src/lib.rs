//! Policies: the ONNX model contract ([`contract`]), writing conforming models ([`build`]),
//! running them ([`engine`]: tract, [`direct`] and [`ort_engine`]), and the policy head with
//! action selection ([`head`]). The only crate that knows tract and onnxruntime.

pub mod build;
pub mod contract;
pub mod direct;
pub mod engine;
pub mod head;
pub mod ort_engine;

use std::path::Path;
use std::sync::Arc;

pub use contract::{Description, Lineage, ModelFile};
pub use engine::{InferenceEngine, Outputs, TractEngine};
pub use head::{ActionMode, Head};

/// `e` and its causes, `": "`-separated.
fn chain(e: &(dyn std::error::Error + 'static)) -> String {
    let mut out = e.to_string();
    let mut next = e.source();
    while let Some(s) = next {
        out.push_str(": ");
        out.push_str(&s.to_string());
        next = s.source();
    }
    out
}

/// Why a policy could not be loaded or run.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error("model file is {bytes} bytes, over the {limit}-byte limit")]
    TooLarge { bytes: usize, limit: usize },
    #[error("not a conforming cptrl policy: {0}")]
    Contract(String),
    /// The engine's own failure, with its error. The message spells the error's whole chain
    /// (tract's says where analysis failed, then why), as callers show one line.
    #[error("inference engine {engine}: {}", chain(.cause.as_ref()))]
    Runtime {
        engine: &'static str,
        cause: Box<dyn std::error::Error + Send + Sync>,
    },
    /// The engine gave unusable output, or could not be built.
    #[error("inference engine: {0}")]
    Engine(String),
    #[error("inference engine: onnxruntime: {0}")]
    OrtUnavailable(#[source] ort_engine::OrtUnavailable),
    /// A metadata entry that is not the JSON its key calls for.
    #[error("not a conforming cptrl policy: metadata {key}: {source}")]
    Metadata {
        key: &'static str,
        source: serde_json::Error,
    },
    /// The scenario a model declares is not one the simulator accepts.
    #[error("not a conforming cptrl policy: metadata {key}: {source}")]
    Scenario {
        key: &'static str,
        source: cptrl_sim::SimError,
    },
    #[error("not a conforming cptrl policy: not an ONNX model: {0}")]
    NotOnnx(#[source] prost::DecodeError),
    /// The model fails on an observation of the shape it declares.
    #[error("not a conforming cptrl policy: the model does not run on its declared input: {0}")]
    DoesNotRun(#[source] Box<PolicyError>),
    #[error("invalid input: {0}")]
    Input(String),
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
}

/// A loaded policy: the validated file, its engine and its head.
pub struct Policy {
    pub file: ModelFile,
    pub engine: Arc<dyn InferenceEngine>,
    pub head: Head,
}

/// Which inference engine runs a policy.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EngineKind {
    /// The fastest engine that runs the model: [`EngineKind::Direct`] where the graph is its
    /// family and agrees with tract (fastest on evaluation and Stage 2, and the same bits in
    /// any batch, docs/ARCHITECTURE.md "Invariants"), else onnxruntime where its library loads, else tract.
    #[default]
    Auto,
    /// tract: pure Rust, any conforming graph.
    Tract,
    /// The direct engine: pure Rust, the Conv/ReLU/Gemm family only, checked against tract on
    /// every load.
    Direct,
    /// onnxruntime, loaded at run time (`ORT_DYLIB_PATH` or a PyPI wheel's library).
    Ort,
}

impl EngineKind {
    pub fn name(self) -> &'static str {
        match self {
            EngineKind::Auto => "auto",
            EngineKind::Tract => "tract",
            EngineKind::Direct => "direct",
            EngineKind::Ort => "onnxruntime",
        }
    }
}

impl std::str::FromStr for EngineKind {
    type Err = PolicyError;

    fn from_str(s: &str) -> Result<Self, PolicyError> {
        match s {
            "auto" => Ok(EngineKind::Auto),
            "tract" => Ok(EngineKind::Tract),
            "direct" => Ok(EngineKind::Direct),
            "ort" | "onnxruntime" => Ok(EngineKind::Ort),
            _ => Err(PolicyError::Input(format!(
                "engine {s:?}: expected auto, tract, direct or ort"
            ))),
        }
    }
}

/// How far the direct engine's answers may stray from tract's on the load check:
/// `|a − b| ≤ TOLERANCE · max(1, |b|)` (the two sum in different orders).
pub const TOLERANCE: f32 = 1e-4;

/// Whether two outputs agree to [`TOLERANCE`].
pub fn outputs_agree(a: &Outputs, b: &Outputs) -> bool {
    let close = |x: &[f32], y: &[f32]| {
        x.len() == y.len()
            && x.iter()
                .zip(y)
                .all(|(p, q)| (p - q).abs() <= TOLERANCE * q.abs().max(1.0))
    };
    a.n == b.n
        && close(&a.logits, &b.logits)
        && close(&a.value, &b.value)
        && close(&a.features, &b.features)
}

/// The direct engine for `file`, once its answers on random observations match tract's.
fn direct_checked(file: &ModelFile) -> Result<direct::DirectEngine, PolicyError> {
    use rand::{Rng, SeedableRng};
    let direct = direct::DirectEngine::plan(file).map_err(|e| PolicyError::Runtime {
        engine: "direct",
        cause: Box::new(e),
    })?;
    let tract = TractEngine::new(file)?;
    let len = file.observation_len();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x5eed);
    let obs: Vec<f32> = (0..3 * len).map(|_| rng.random::<f32>()).collect();
    let (a, b) = (direct.run(&obs, 3)?, tract.run(&obs, 3)?);
    if !outputs_agree(&a, &b) {
        return Err(PolicyError::Engine(format!(
            "direct: its answers differ from tract's on this model by more than {TOLERANCE}"
        )));
    }
    Ok(direct)
}

fn ort(file: &ModelFile, bytes: &[u8]) -> Result<Arc<dyn InferenceEngine>, PolicyError> {
    Ok(Arc::new(ort_engine::OrtEngine::new(
        file,
        bytes,
        rayon::current_num_threads(),
    )?))
}

/// Builds the engine `kind` for a validated file.
pub fn engine(
    kind: EngineKind,
    file: &ModelFile,
    bytes: &[u8],
) -> Result<Arc<dyn InferenceEngine>, PolicyError> {
    match kind {
        EngineKind::Tract => Ok(Arc::new(TractEngine::new(file)?)),
        EngineKind::Direct => Ok(Arc::new(direct_checked(file)?)),
        EngineKind::Ort => ort(file, bytes),
        EngineKind::Auto => {
            let why = match direct_checked(file) {
                Ok(e) => return Ok(Arc::new(e)),
                Err(e) => e,
            };
            if ort_engine::environment().is_ok() {
                match ort(file, bytes) {
                    Ok(e) => {
                        tracing::info!(reason = %why, "onnxruntime runs this model, not the direct engine");
                        return Ok(e);
                    }
                    Err(e) => tracing::info!(error = %e, "onnxruntime cannot run this model"),
                }
            }
            tracing::info!(reason = %why, "tract runs this model, not the direct engine");
            Ok(Arc::new(TractEngine::new(file)?))
        }
    }
}

impl Policy {
    /// Validates `bytes` and loads them into the default engine ([`EngineKind::Auto`]).
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, PolicyError> {
        Self::from_bytes_with(bytes, EngineKind::default())
    }

    /// Validates `bytes` and loads them into the engine `kind`. Validation ends with one
    /// inference on an all-zero observation: a file whose declared input contradicts its own
    /// weights (say `[3, 126, 126]` before a 4-channel convolution) passes every static check
    /// and fails only when run, so it is run here, before anyone relies on it.
    pub fn from_bytes_with(bytes: &[u8], kind: EngineKind) -> Result<Self, PolicyError> {
        let file = ModelFile::parse(bytes, contract::DEFAULT_MAX_BYTES)?;
        let (w, b) = file.head_params()?;
        let head = Head::from_rows(file.actions(), file.features(), &w, &b);
        let engine = engine(kind, &file, bytes)?;
        let policy = Self { file, engine, head };
        policy.check_runs()?;
        Ok(policy)
    }

    fn check_runs(&self) -> Result<(), PolicyError> {
        let f = &self.file;
        let obs = vec![0.0f32; f.observation_len()];
        let out = self
            .engine
            .run(&obs, 1)
            .map_err(|e| PolicyError::DoesNotRun(Box::new(e)))?;
        let shapes = (out.logits.len(), out.value.len(), out.features.len());
        if shapes != (f.actions(), 1, f.features()) {
            return Err(PolicyError::Contract(format!(
                "on one observation the model gave {} logits, {} values and {} features; its declaration says {}, 1 and {}",
                shapes.0,
                shapes.1,
                shapes.2,
                f.actions(),
                f.features()
            )));
        }
        Ok(())
    }

    pub fn load(path: &Path, kind: EngineKind) -> Result<Self, PolicyError> {
        Self::from_bytes_with(&read_model_file(path)?, kind)
    }
}

/// Reads a model file, refusing one over the contract's size limit before reading it (its
/// length from the file system, then a read that stops at the limit in case it grows).
pub fn read_model_file(path: &Path) -> Result<Vec<u8>, PolicyError> {
    use std::io::Read;
    let io = |source| PolicyError::Io {
        path: path.display().to_string(),
        source,
    };
    let limit = contract::DEFAULT_MAX_BYTES;
    let file = std::fs::File::open(path).map_err(io)?;
    let len = file.metadata().map_err(io)?.len();
    if len > limit as u64 {
        return Err(PolicyError::TooLarge {
            bytes: usize::try_from(len).unwrap_or(usize::MAX),
            limit,
        });
    }
    let mut bytes = Vec::with_capacity(len as usize);
    file.take(limit as u64 + 1)
        .read_to_end(&mut bytes)
        .map_err(io)?;
    if bytes.len() > limit {
        return Err(PolicyError::TooLarge {
            bytes: bytes.len(),
            limit,
        });
    }
    Ok(bytes)
}
