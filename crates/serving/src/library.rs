//! The policy library: validates ONNX files against the model contract before they reach the
//! store, and is the process's one model registry — loaded (optimised, warmed) policies, each
//! with the batcher that gathers its act requests, kept least-recently-used first within a
//! memory bound — so acting and jobs share them.

use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, OnceLock};

use parking_lot::Mutex;

use crate::batch::Batcher;
use cptrl_policy::{EngineKind, Policy, PolicyError};
use cptrl_store::{
    AMBIGUOUS_SHOWN, MIN_ID_PREFIX, Match, NewPolicy, PolicyRow, Resolved, Store, StoreError,
};

#[derive(Debug, thiserror::Error)]
pub enum LibraryError {
    #[error(transparent)]
    Store(#[from] StoreError),
    /// The file breaks the model contract; the reason names what.
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error("{0}")]
    NotFound(String),
    /// A name or an id prefix that several policies share.
    #[error("{}", ambiguity(reference, *by, ids))]
    Ambiguous {
        reference: String,
        by: Match,
        ids: Vec<String>,
    },
    #[error("reading {path}: {cause}")]
    Io { path: String, cause: std::io::Error },
    #[error("policy worker: {0}")]
    Join(#[from] tokio::task::JoinError),
    #[error("describing the policy: {0}")]
    Describe(#[source] serde_json::Error),
}

/// Why a reference names no policy when it names several, and which they are.
fn ambiguity(reference: &str, by: Match, ids: &[String]) -> String {
    let what = match by {
        Match::Name => "name",
        Match::Prefix => "id prefix",
    };
    let count = if ids.len() < AMBIGUOUS_SHOWN {
        ids.len().to_string()
    } else {
        format!("{} or more", ids.len())
    };
    let shown: Vec<&str> = ids.iter().map(|id| &id[..id.len().min(12)]).collect();
    format!(
        "{reference:?} is the {what} of {count} policies (newest first: {}); name one by its id, a longer id prefix or an alias",
        shown.join(", ")
    )
}

/// What a loaded policy is taken to hold in memory, per byte of its ONNX file: the weights as
/// parsed, the engine's optimised copy, and their working buffers.
const MEMORY_PER_FILE_BYTE: usize = 3;

/// The default memory bound of the registry.
pub const DEFAULT_REGISTRY_BYTES: usize = 1 << 30;

/// A loaded policy and, once something acts on it, its batcher. Dropping the last handle ends
/// the batcher's gathering task.
struct Entry {
    policy: Arc<Policy>,
    batcher: OnceLock<Arc<Batcher>>,
    bytes: usize,
    /// The registry's clock at the last use: the smallest is evicted first.
    used: u64,
}

#[derive(Default)]
struct Registry {
    entries: HashMap<String, Entry>,
    bytes: usize,
    clock: u64,
}

impl Registry {
    fn touch(&mut self, id: &str) -> Option<&Entry> {
        self.clock += 1;
        let now = self.clock;
        let e = self.entries.get_mut(id)?;
        e.used = now;
        Some(e)
    }

    /// Adds (or keeps) `policy`, then evicts the least recently used others until the bound
    /// holds; a policy alone above the bound is still kept (it is in use).
    fn insert(&mut self, policy: Arc<Policy>, file_bytes: usize, cap_bytes: usize) -> Arc<Policy> {
        let id = policy.file.sha256().to_string();
        if let Some(e) = self.touch(&id) {
            return Arc::clone(&e.policy);
        }
        let bytes = file_bytes.saturating_mul(MEMORY_PER_FILE_BYTE);
        self.bytes += bytes;
        let entry = Entry {
            policy: Arc::clone(&policy),
            batcher: OnceLock::new(),
            bytes,
            used: self.clock,
        };
        self.entries.insert(id.to_string(), entry);
        while self.bytes > cap_bytes {
            let Some(oldest) = self
                .entries
                .iter()
                .filter(|(k, _)| **k != id)
                .min_by_key(|(_, e)| e.used)
                .map(|(k, _)| k.clone())
            else {
                break;
            };
            self.remove(&oldest);
        }
        policy
    }

    fn remove(&mut self, id: &str) {
        if let Some(e) = self.entries.remove(id) {
            self.bytes -= e.bytes;
        }
    }
}

pub struct Library {
    store: Store,
    engine: EngineKind,
    registry: Mutex<Registry>,
    cap_bytes: usize,
}

impl Library {
    /// A library over `store` whose loaded policies take about `cap_bytes` of memory at most.
    pub fn new(store: Store, engine: EngineKind, cap_bytes: usize) -> Self {
        Self {
            store,
            engine,
            registry: Mutex::default(),
            cap_bytes,
        }
    }

    pub fn store(&self) -> &Store {
        &self.store
    }

    fn remember(&self, policy: Arc<Policy>, file_bytes: usize) -> Arc<Policy> {
        self.registry
            .lock()
            .insert(policy, file_bytes, self.cap_bytes)
    }

    /// The batcher of the loaded policy `policy`, made by `make` on first use. A policy the
    /// registry no longer holds gets a batcher of its own for this call.
    pub fn batcher(&self, policy: &Arc<Policy>, make: impl FnOnce() -> Batcher) -> Arc<Batcher> {
        let mut registry = self.registry.lock();
        match registry.touch(policy.file.sha256()) {
            Some(e) if Arc::ptr_eq(&e.policy, policy) => {
                Arc::clone(e.batcher.get_or_init(|| Arc::new(make())))
            }
            _ => Arc::new(make()),
        }
    }

    /// The ids of the loaded policies, and the memory they are taken to hold.
    pub fn loaded(&self) -> (Vec<String>, usize) {
        let registry = self.registry.lock();
        let mut ids: Vec<String> = registry.entries.keys().cloned().collect();
        ids.sort();
        (ids, registry.bytes)
    }

    /// Each loaded policy's id and the engine that runs it.
    pub fn engines(&self) -> Vec<(String, &'static str)> {
        let registry = self.registry.lock();
        let mut out: Vec<_> = (registry.entries.iter())
            .map(|(id, e)| (id.clone(), e.policy.engine.name()))
            .collect();
        out.sort();
        out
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
        let info = serde_json::to_string(&f.describe()).map_err(LibraryError::Describe)?;
        let objective = f.lineage().objective.map(|o| o.label());
        let stage = if f.lineage().stage.is_empty() {
            "unknown"
        } else {
            f.lineage().stage.as_str()
        };
        let row = self
            .store
            .insert_policy(&NewPolicy {
                id: f.sha256(),
                name,
                onnx: &onnx,
                stage,
                objective: objective.as_deref(),
                parent_id: f.lineage().parent_sha256.as_deref(),
                job_id,
                info: &info,
            })
            .await?;
        self.remember(Arc::new(policy), onnx.len());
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
        if let Some(e) = self.registry.lock().touch(id) {
            return Ok(Arc::clone(&e.policy));
        }
        let bytes = self
            .store
            .policy_onnx(id)
            .await?
            .ok_or_else(|| LibraryError::NotFound(format!("no policy {id:?}")))?;
        let (engine, file_bytes) = (self.engine, bytes.len());
        let policy = tokio::task::spawn_blocking(move || Policy::from_bytes_with(&bytes, engine))
            .await
            .map_err(LibraryError::Join)??;
        Ok(self.remember(Arc::new(policy), file_bytes))
    }

    /// The policy id that `reference` names: an id, an alias, a unique name or an unambiguous id
    /// prefix ([`Store::resolve`]). A loaded policy's id answers without the database (aliases
    /// can never look like whole ids, so none can shadow one).
    pub async fn resolve(&self, reference: &str) -> Result<String, LibraryError> {
        if self.registry.lock().entries.contains_key(reference) {
            return Ok(reference.to_owned());
        }
        match self.store.resolve(reference).await? {
            Resolved::One(id) => Ok(id),
            Resolved::Many { by, ids } => Err(LibraryError::Ambiguous {
                reference: reference.to_owned(),
                by,
                ids,
            }),
            Resolved::None => Err(LibraryError::NotFound(format!(
                "no policy has the id, alias, name or id prefix (≥ {MIN_ID_PREFIX} hex digits) {reference:?}"
            ))),
        }
    }

    /// Drops a policy (deleted, here or by another process) and its batcher.
    pub fn forget(&self, id: &str) {
        self.registry.lock().remove(id);
    }
}
