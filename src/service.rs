//! The composition root of `cptrl serve`: the store, the model registry, the job queue and the
//! API's state put together, and the start-up import of the shipped models.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use sha2::Digest;

use cptrl_api::{ApiConfig, AppState};
use cptrl_jobs::{EvaluateSpec, JobError, JobSpec, Library, LibraryError, Queue, QueueConfig};
use cptrl_learn::eval::EvalConfig;
use cptrl_policy::{EngineKind, PolicyError};
use cptrl_serving::BatchConfig;
use cptrl_store::{Store, StoreError};

/// How the service runs.
#[derive(Clone, Debug)]
pub struct ServiceConfig {
    /// A SQLite file or a PostgreSQL server.
    pub db: cptrl_store::Location,
    /// Shipped models imported at start-up (top-level `*.onnx`).
    pub models_dir: PathBuf,
    pub workers: usize,
    /// Bearer token for state-changing endpoints; `None` leaves them open (loopback only).
    pub token: Option<String>,
    pub engine: EngineKind,
    /// Seeds sampled actions of requests that bring no seed.
    pub seed: u64,
    /// Episodes an evaluation job commits at a time (what a crash can lose at most).
    pub chunk_episodes: usize,
    /// How long a worker's claim on a job lasts unless renewed, and claims per job.
    pub lease: cptrl_store::LeaseTerms,
    /// How often idle workers look for work no one woke them for.
    pub poll: Duration,
    /// Memory the loaded policies may take (least recently used evicted first).
    pub registry_bytes: usize,
    /// How concurrent act requests for one policy are batched.
    pub batch: BatchConfig,
    /// `Host` names answered besides the bound address's own (see [`guard::Hosts`]).
    pub allowed_hosts: Vec<String>,
}

/// The running service: state, job workers, and the start-up import.
pub struct Service {
    pub state: Arc<AppState>,
    workers: Vec<tokio::task::JoinHandle<()>>,
    startup: tokio::task::JoinHandle<()>,
}

#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Jobs(#[from] JobError),
}

/// Why the start-up import stopped (the service runs on, not ready).
#[derive(Debug, thiserror::Error)]
enum WarmUpError {
    #[error(transparent)]
    Library(#[from] LibraryError),
    #[error(transparent)]
    Jobs(#[from] JobError),
    #[error("{}: {source}", .path.display())]
    Manifest {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error("the shipped evaluation settings: {0}")]
    Settings(#[source] serde_json::Error),
    #[error("warming up policy {id}: {source}")]
    Engine { id: String, source: PolicyError },
    #[error("warming up policy {id}: {source}")]
    Join {
        id: String,
        source: tokio::task::JoinError,
    },
}

impl Service {
    /// Opens the database (applying migrations), starts the job workers (a job found running
    /// stays its lease holder's until the lease runs out, then any worker resumes it), and in the
    /// background imports the shipped models and warms each up with one inference — `/readyz`
    /// says when that is done.
    pub async fn start(cfg: ServiceConfig) -> Result<Self, ServiceError> {
        let store = Store::connect(&cfg.db).await?;
        let library = Arc::new(Library::new(store, cfg.engine, cfg.registry_bytes));
        let queue = Queue::new(
            Arc::clone(&library),
            QueueConfig {
                workers: cfg.workers,
                name: cptrl_jobs::process_name(),
                lease: cfg.lease,
                poll: cfg.poll,
                work_dir: QueueConfig::work_dir_for(&cfg.db),
                chunk_episodes: cfg.chunk_episodes,
            },
        );
        let workers = queue.start().await?;
        let api = ApiConfig {
            token: cfg.token.clone(),
            seed: cfg.seed,
            batch: cfg.batch,
            allowed_hosts: cfg.allowed_hosts.clone(),
        };
        let state = Arc::new(AppState::new(library, queue, api));
        // The one token: when a shutdown is asked for, the workers hear it at once.
        let (queue, token) = (Arc::clone(&state.queue), state.shutdown_token().clone());
        tokio::spawn(async move {
            token.cancelled().await;
            queue.stop();
        });
        let s = Arc::clone(&state);
        let startup = tokio::spawn(async move {
            match warm_up(&s, &cfg.models_dir).await {
                Ok(()) => s.set_ready(),
                Err(e) => tracing::error!(
                    models = %cfg.models_dir.display(),
                    error = %e,
                    "start-up import failed"
                ),
            }
        });
        Ok(Self {
            state,
            workers,
            startup,
        })
    }

    /// Waits for the start-up import (tests use it to start from a known state).
    pub async fn ready(&mut self) {
        let _ = (&mut self.startup).await;
    }

    /// Stops the workers (running jobs checkpoint and go back to the queue) and closes the pool.
    pub async fn shutdown(self) {
        self.state.shutdown_token().cancel();
        self.startup.abort();
        self.state.queue.shutdown(self.workers).await;
        self.state.library.store().close().await;
    }
}

/// The evaluations every shipped model gets (`models/evaluations.json`), so a fresh service can
/// compare them without anyone submitting a job.
#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct ShippedEvaluations {
    evaluations: Vec<EvalConfig>,
}

async fn warm_up(s: &AppState, models_dir: &Path) -> Result<(), WarmUpError> {
    let rows = s.library.import_dir(models_dir).await?;
    let path = models_dir.join("evaluations.json");
    let shipped: Vec<EvalConfig> = match std::fs::read(&path) {
        Ok(bytes) => {
            serde_json::from_slice::<ShippedEvaluations>(&bytes)
                .map_err(|source| WarmUpError::Manifest { path, source })?
                .evaluations
        }
        Err(_) => vec![],
    };
    let names: Vec<&str> = rows.iter().map(|r| r.name.as_str()).collect();
    tracing::info!(models = %models_dir.display(), imported = ?names, "shipped policies imported");
    if !shipped.is_empty() && !rows.is_empty() {
        let episodes: usize = shipped.iter().map(|c| c.episodes).sum::<usize>() * rows.len();
        tracing::info!(
            jobs = shipped.len() * rows.len(),
            episodes,
            "evaluations of the shipped policies queued below users' jobs (idempotent: a restart \
             queues none again; at a few hundred episodes a second a fresh start takes minutes)"
        );
    }
    for row in &rows {
        for cfg in &shipped {
            // Idempotent per (model, settings): a restart queues nothing twice.
            let settings = serde_json::to_vec(cfg).map_err(WarmUpError::Settings)?;
            let digest = sha2::Sha256::digest(&settings);
            let key = format!(
                "shipped:{}:{}",
                row.id,
                cptrl_policy::contract::hex(&digest[..8])
            );
            let spec = JobSpec::Evaluate(EvaluateSpec {
                policy: row.id.clone(),
                evaluation: cfg.clone(),
            });
            // Below what users submit: a user's first job does not wait for 40,000 episodes.
            s.queue
                .submit_at(spec, Some(&key), cptrl_store::Priority::Background)
                .await?;
        }
    }
    for row in rows {
        let policy = s.library.get(&row.id).await?;
        let id = row.id;
        let warmed = tokio::task::spawn_blocking(move || {
            let f = &policy.file;
            let obs = vec![0.0f32; f.observation_len()];
            policy.engine.run(&obs, 1).map(|_| ())
        })
        .await;
        match warmed {
            Ok(Ok(())) => {}
            Ok(Err(source)) => return Err(WarmUpError::Engine { id, source }),
            Err(source) => return Err(WarmUpError::Join { id, source }),
        }
    }
    Ok(())
}
