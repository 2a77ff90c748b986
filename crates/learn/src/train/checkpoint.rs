//! Where a training run keeps its checkpoint between sessions: a file for the CLI and the
//! experiment, the job's artefact row in the database for the service (so a job resumes on
//! whichever machine claims it). Checkpoints are JSON; this module reads and writes them
//! through either.

use std::path::PathBuf;

use serde::Serialize;
use serde::de::DeserializeOwned;

use super::TrainError;

/// A place holding at most one checkpoint.
pub trait CheckpointStore {
    /// The checkpoint's bytes, or `None` while there is none.
    fn load(&self) -> Result<Option<Vec<u8>>, TrainError>;
    /// Replaces the checkpoint, whole or not at all.
    fn save(&self, bytes: &[u8]) -> Result<(), TrainError>;
    /// Names it in errors.
    fn name(&self) -> String;
}

/// A file, replaced atomically.
impl CheckpointStore for PathBuf {
    fn load(&self) -> Result<Option<Vec<u8>>, TrainError> {
        match std::fs::read(self) {
            Ok(bytes) => Ok(Some(bytes)),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(source) => Err(TrainError::CheckpointIo {
                at: self.name(),
                source: Box::new(source),
            }),
        }
    }

    fn save(&self, bytes: &[u8]) -> Result<(), TrainError> {
        crate::fsio::write_atomic(self, bytes).map_err(|source| TrainError::CheckpointIo {
            at: self.name(),
            source: Box::new(source),
        })
    }

    fn name(&self) -> String {
        self.display().to_string()
    }
}

/// The checkpoint `store` holds, decoded.
pub fn read<T: DeserializeOwned>(store: &dyn CheckpointStore) -> Result<Option<T>, TrainError> {
    let Some(bytes) = store.load()? else {
        return Ok(None);
    };
    serde_json::from_slice(&bytes)
        .map(Some)
        .map_err(|source| TrainError::CheckpointFormat {
            at: store.name(),
            source,
        })
}

/// Encodes `value` and saves it in `store`.
pub fn write<T: Serialize>(store: &dyn CheckpointStore, value: &T) -> Result<(), TrainError> {
    let json = serde_json::to_vec(value).map_err(|source| TrainError::CheckpointFormat {
        at: store.name(),
        source,
    })?;
    store.save(&json)
}
