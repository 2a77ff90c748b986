//! Policies: the ONNX model contract ([`contract`]), writing conforming models ([`build`]),
//! running them ([`engine`]) and the policy head with action selection ([`head`]). The only
//! module that knows tract.

pub mod build;
pub mod contract;
pub mod engine;
pub mod head;

use std::path::Path;
use std::sync::Arc;

pub use contract::{Lineage, ModelFile};
pub use engine::{InferenceEngine, Outputs, TractEngine};
pub use head::{ActionMode, Head};

/// Why a policy could not be loaded or run.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error("model file is {bytes} bytes, over the {limit}-byte limit")]
    TooLarge { bytes: usize, limit: usize },
    #[error("not a conforming cptrl policy: {0}")]
    Contract(String),
    #[error("inference engine: {0}")]
    Engine(String),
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

impl Policy {
    /// Validates `bytes` and loads them into the default (tract) engine.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, PolicyError> {
        let file = ModelFile::parse(bytes, contract::DEFAULT_MAX_BYTES)?;
        let (w, b) = file.head_params()?;
        let head = Head::from_rows(file.actions, file.features, &w, &b);
        let engine = Arc::new(TractEngine::new(&file)?);
        Ok(Self { file, engine, head })
    }

    pub fn load(path: &Path) -> Result<Self, PolicyError> {
        let bytes = std::fs::read(path).map_err(|source| PolicyError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_bytes(&bytes)
    }
}
