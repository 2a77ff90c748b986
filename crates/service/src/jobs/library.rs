//! The policy library: validates ONNX files against the model contract before they reach the
//! store, and keeps loaded (optimised, warmed) policies in memory so acting and jobs share them.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use parking_lot::Mutex;

use cptrl_policy::{EngineKind, Policy, PolicyError};
use cptrl_store::{NewPolicy, PolicyRow, Store, StoreError};

#[derive(Debug, thiserror::Error)]
pub enum LibraryError {
    #[error(transparent)]
    Store(#[from] StoreError),
    /// The file breaks the model contract; the reason names what.
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error("{0}")]
    NotFound(String),
    #[error("reading {path}: {cause}")]
    Io { path: String, cause: std::io::Error },
    #[error("policy worker: {0}")]
    Join(#[from] tokio::task::JoinError),
}

/// Loaded policies kept at most; beyond it the cache is cleared (policies are a few MB each and
/// reload in milliseconds, so a simple bound beats an LRU's bookkeeping).
const CACHE_CAP: usize = 32;

pub struct Library {
    store: Store,
    engine: EngineKind,
    cache: Mutex<HashMap<String, Arc<Policy>>>,
}

impl Library {
    pub fn new(store: Store, engine: EngineKind) -> Self {
        Self {
            store,
            engine,
            cache: Mutex::new(HashMap::new()),
        }
    }

    pub fn store(&self) -> &Store {
        &self.store
    }

    fn remember(&self, policy: Arc<Policy>) -> Arc<Policy> {
        let mut cache = self.cache.lock();
        if cache.len() >= CACHE_CAP {
            cache.clear();
        }
        cache.insert(policy.file.sha256.clone(), Arc::clone(&policy));
        policy
    }

    /// Validates `onnx` and stores it (once: the same bytes again return the stored row, `false`).
    pub async fn import(
        &self,
        onnx: Vec<u8>,
        name: &str,
        job_id: Option<i64>,
    ) -> Result<(PolicyRow, bool), LibraryError> {
        let engine = self.engine;
        let (policy, onnx) = tokio::task::spawn_blocking(move || {
            Policy::from_bytes_with(&onnx, engine).map(|p| (p, onnx))
        })
        .await
        .map_err(LibraryError::Join)??;
        let f = &policy.file;
        let info = serde_json::to_string(&f.describe())
            .map_err(|e| LibraryError::Policy(PolicyError::Contract(e.to_string())))?;
        let objective = f.lineage.objective.map(|o| o.label());
        let stage = if f.lineage.stage.is_empty() {
            "unknown"
        } else {
            f.lineage.stage.as_str()
        };
        let row = self
            .store
            .insert_policy(&NewPolicy {
                id: &f.sha256,
                name,
                onnx: &onnx,
                stage,
                objective: objective.as_deref(),
                parent_id: f.lineage.parent_sha256.as_deref(),
                job_id,
                info: &info,
            })
            .await?;
        self.remember(Arc::new(policy));
        Ok(row)
    }

    /// Imports every `*.onnx` directly in `dir` (sub-folders hold training artefacts, not
    /// models), named by file stem, in name order so parents come first where names say so.
    pub async fn import_dir(&self, dir: &Path) -> Result<Vec<PolicyRow>, LibraryError> {
        let io = |cause| LibraryError::Io {
            path: dir.display().to_string(),
            cause,
        };
        let mut paths: Vec<_> = match std::fs::read_dir(dir) {
            Ok(entries) => entries
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|x| x == "onnx"))
                .collect(),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => vec![],
            Err(e) => return Err(io(e)),
        };
        paths.sort();
        let mut rows = Vec::with_capacity(paths.len());
        for p in paths {
            let bytes = cptrl_policy::read_model_file(&p)?;
            let name = p
                .file_stem()
                .map_or_else(String::new, |s| s.to_string_lossy().into_owned());
            rows.push(self.import(bytes, &name, None).await?.0);
        }
        Ok(rows)
    }

    /// The loaded policy `id` (a SHA-256, already resolved from any alias).
    pub async fn get(&self, id: &str) -> Result<Arc<Policy>, LibraryError> {
        if let Some(p) = self.cache.lock().get(id) {
            return Ok(Arc::clone(p));
        }
        let bytes = self
            .store
            .policy_onnx(id)
            .await?
            .ok_or_else(|| LibraryError::NotFound(format!("no policy {id:?}")))?;
        let engine = self.engine;
        let policy = tokio::task::spawn_blocking(move || Policy::from_bytes_with(&bytes, engine))
            .await
            .map_err(LibraryError::Join)??;
        Ok(self.remember(Arc::new(policy)))
    }

    /// Resolves an id or alias to a policy id. A loaded policy's id answers without the
    /// database (aliases can never look like ids, so none can shadow it).
    pub async fn resolve(&self, id_or_alias: &str) -> Result<String, LibraryError> {
        if self.cache.lock().contains_key(id_or_alias) {
            return Ok(id_or_alias.to_owned());
        }
        self.store
            .resolve(id_or_alias)
            .await?
            .ok_or_else(|| LibraryError::NotFound(format!("no policy or alias {id_or_alias:?}")))
    }

    pub fn forget(&self, id: &str) {
        self.cache.lock().remove(id);
    }
}
