//! The background job queue: evaluations, Stage 2 retraining and Stage 1 training, run by a pool
//! of workers off the async runtime, durable in the store.
//!
//! A job is claimed atomically from the `jobs` table under a lease that names its worker and
//! runs out on the database's clock unless a ticker renews it. Every write of the running job
//! is fenced by that lease, so a worker that lost it (killed, partitioned away, paused past its
//! deadline) cannot write over the worker that claimed the job next. Work is cut into
//! resumable pieces — an evaluation commits its episodes chunk by chunk, training writes
//! checkpoints — so a job whose worker died is resumed where it was by whichever worker claims
//! it, and killing a process loses no finished work. Progress goes to the store and to
//! subscribers (the API's Server-Sent Events) as [`JobEvent`]s.

mod error;
mod feed;
mod run;
mod spec;
mod worker;

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use parking_lot::Mutex;
use serde::{Deserialize, Serialize};
use sha2::Digest;
use tokio::sync::{Notify, broadcast};
use tokio::task::JoinHandle;

pub use cptrl_serving::{Library, LibraryError, library};
pub use error::JobError;
pub use spec::{Budget, EvaluateSpec, JobSpec, ReproduceSpec, Stage2Spec, SweepSpec, TrainSpec};

use cptrl_learn::eval::EvalConfig;
use cptrl_sim::ScenarioConfig;
use cptrl_sim::walls::ObstacleSpec;
use cptrl_store::{JobRow, JobStatus, LeaseTerms, NewJob, Priority, WorkerId};

use worker::Control;

/// A progress report: the phase, how far it is, and an estimate of what is left.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ProgressDetail {
    /// `evaluate`, `stage2`, `train`, `queue` (a sweep queueing its children), or a
    /// reproduction's stage ("stage 2: CPT", "evaluate CPT, 11-15 pedestrians").
    pub phase: String,
    pub done: u64,
    pub total: u64,
    /// Seconds left at this attempt's pace.
    pub eta_s: Option<f64>,
    /// The phase's latest figure: the Stage 2 objective, or PPO's mean episode reward.
    pub metric: Option<f64>,
}

/// What subscribers hear: a job's state after a change.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct JobEvent {
    pub id: i64,
    pub status: JobStatus,
    pub progress: f64,
    pub detail: Option<ProgressDetail>,
}

/// Settings of the worker pool.
#[derive(Clone, Debug)]
pub struct QueueConfig {
    pub workers: usize,
    /// This process's name in leases; worker `k` is `<name>/<k>`.
    pub name: String,
    /// How long a claim lasts unless renewed, and how many claims a job gets.
    pub lease: LeaseTerms,
    /// How often an idle worker looks for work it was not woken for (jobs queued by another
    /// process, chunks of another worker's evaluation, leases run out).
    pub poll: Duration,
    /// Where training checkpoints live (beside the database).
    pub work_dir: PathBuf,
    /// Episodes committed together by an evaluation.
    pub chunk_episodes: usize,
}

/// How often the change feed looks for changes made by other processes, where they are not
/// announced (SQLite).
const FEED_POLL: Duration = Duration::from_millis(200);
/// The longest a worker waits between tries while the database does not answer.
const UNREACHABLE_BACKOFF: Duration = Duration::from_secs(5);
/// How long a feed whose changes are announced (PostgreSQL) waits for one before it looks.
const FEED_BACKSTOP: Duration = Duration::from_secs(1);
/// Changes read per look.
const FEED_BATCH: i64 = 1000;
/// Changes are kept this long for processes that fell behind, then pruned.
const FEED_KEEP: Duration = Duration::from_secs(600);
/// Jobs whose last event is remembered (for not repeating it); beyond it, forgotten at once.
const SENT_REMEMBERED: usize = 10_000;

impl QueueConfig {
    /// Where the workers of the database `db` keep local scratch files (a reproduce job's
    /// folder, checkpoints of versions that kept them on disk): beside a SQLite file; for a
    /// server, in the temporary directory.
    pub fn work_dir_for(db: &cptrl_store::Location) -> PathBuf {
        match db {
            cptrl_store::Location::Sqlite(path) => {
                let mut dir = path.as_os_str().to_owned();
                dir.push(".work");
                dir.into()
            }
            // One folder per database: a job id names a job of one database only.
            cptrl_store::Location::Postgres(url) => {
                use std::hash::{Hash, Hasher};
                let mut h = std::collections::hash_map::DefaultHasher::new();
                url.hash(&mut h);
                std::env::temp_dir().join(format!("cptrl-{:016x}.work", h.finish()))
            }
        }
    }
}

/// A name for this process in leases: host, process id and start time, so a restarted process
/// (same host, maybe the same pid) never passes for its predecessor.
pub fn process_name() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .map_or_else(|| "host".into(), |h| h.trim().to_owned());
    let started = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_micros());
    format!("{host}:{}:{started:x}", std::process::id())
}

/// Counters for `/metrics`.
#[derive(Default)]
pub struct JobMetrics {
    pub episodes_simulated: AtomicU64,
    pub jobs_finished: AtomicU64,
    pub job_seconds_total: Mutex<f64>,
}

pub struct Queue {
    library: Arc<Library>,
    cfg: QueueConfig,
    /// What each of this process's workers is doing: the job it runs or helps, and how to stop it.
    running: Mutex<HashMap<WorkerId, (i64, Arc<Control>)>>,
    wake: Notify,
    events: broadcast::Sender<JobEvent>,
    /// The last event sent of each job, so the change feed does not repeat what this process
    /// already said.
    sent: Mutex<HashMap<i64, JobEvent>>,
    /// Infrastructure failures of each job in this process since it last ended, for the
    /// backoff of the next retry (they spend no attempt, so the attempt count cannot be it).
    infra_retries: Mutex<HashMap<i64, i64>>,
    stopping: AtomicBool,
    pub metrics: JobMetrics,
}

impl Queue {
    pub fn new(library: Arc<Library>, cfg: QueueConfig) -> Arc<Self> {
        Arc::new(Self {
            library,
            cfg,
            running: Mutex::new(HashMap::new()),
            wake: Notify::new(),
            events: broadcast::channel(1024).0,
            sent: Mutex::new(HashMap::new()),
            infra_retries: Mutex::new(HashMap::new()),
            stopping: AtomicBool::new(false),
            metrics: JobMetrics::default(),
        })
    }

    /// Opens the database `db` and starts `cfg.workers` workers on it: a process that runs
    /// jobs and serves nothing (`cptrl worker`).
    pub async fn open(
        db: &cptrl_store::Location,
        engine: cptrl_policy::EngineKind,
        registry_bytes: usize,
        cfg: QueueConfig,
    ) -> Result<(Arc<Self>, Vec<JoinHandle<()>>), JobError> {
        let store = cptrl_store::Store::connect(db).await?;
        let queue = Self::new(Arc::new(Library::new(store, engine, registry_bytes)), cfg);
        let workers = queue.start().await?;
        Ok((queue, workers))
    }

    pub fn library(&self) -> &Arc<Library> {
        &self.library
    }

    pub fn subscribe(&self) -> broadcast::Receiver<JobEvent> {
        self.events.subscribe()
    }

    /// Validates and queues a job (the policy alias resolved to its id) at normal priority.
    pub async fn submit(
        &self,
        spec: JobSpec,
        idempotency_key: Option<&str>,
    ) -> Result<(JobRow, bool), JobError> {
        self.submit_at(spec, idempotency_key, Priority::Normal)
            .await
    }

    /// Validates and queues a job at `priority`.
    pub async fn submit_at(
        &self,
        spec: JobSpec,
        idempotency_key: Option<&str>,
        priority: Priority,
    ) -> Result<(JobRow, bool), JobError> {
        let spec = self.prepare(spec).await?;
        let params = serde_json::to_string(&spec).map_err(JobError::params("the job's spec"))?;
        // The request's identity for Idempotency-Key reuse: the normalised spec (aliases
        // resolved, defaults filled), so the same request spelled differently is the same.
        let request_sha256 = cptrl_policy::contract::hex(&sha2::Sha256::digest(
            format!("{}\n{params}", spec.kind()).as_bytes(),
        ));
        let (row, created) = self
            .library
            .store()
            .enqueue(&NewJob {
                kind: spec.kind(),
                params: &params,
                policy_id: spec.policy(),
                idempotency_key,
                request_sha256: &request_sha256,
                priority,
            })
            .await?;
        if created {
            self.emit(&row);
            self.wake.notify_one();
        }
        Ok((row, created))
    }

    /// A submitted spec as it would be queued: every setting checked, the policy resolved to
    /// its id, and each scenario it runs checked against the policy's arena.
    pub async fn prepare(&self, mut spec: JobSpec) -> Result<JobSpec, JobError> {
        spec.validate()?;
        let field = if matches!(spec, JobSpec::Reproduce(_) | JobSpec::Sweep(_)) {
            "stage1"
        } else {
            "policy"
        };
        if let Some(p) = spec.policy_mut() {
            *p = self
                .library
                .resolve(p)
                .await
                .map_err(|e| JobError::Invalid {
                    field: field.into(),
                    detail: e.to_string(),
                })?;
        }
        self.check_pedestrians(&spec).await?;
        Ok(spec)
    }

    /// Episodes a second of the latest finished evaluations (up to 50 of them) together: the
    /// pace a new job's episodes may be expected at. `None` before any has run.
    pub async fn measured_rate_eps(&self) -> Result<Option<f64>, JobError> {
        let done = self
            .library
            .store()
            .list_jobs(0, 50, Some(cptrl_store::JobStatus::Succeeded))
            .await?;
        let (mut episodes, mut seconds) = (0.0, 0.0);
        for job in &done {
            let Ok(JobSpec::Evaluate(e)) = serde_json::from_str::<JobSpec>(&job.params) else {
                continue;
            };
            if let (Some(start), Some(end)) = (job.started_ms, job.finished_ms) {
                episodes += e.evaluation.episodes as f64;
                seconds += (end - start).max(1) as f64 / 1000.0;
            }
        }
        Ok((seconds > 0.0).then(|| episodes / seconds))
    }

    /// Checks each scenario `spec` runs (the policy's, with the job's pedestrian count and
    /// scene) so a count the arena cannot seat, or a route or obstacle that does not fit, is
    /// refused now rather than failing the job later.
    async fn check_pedestrians(&self, spec: &JobSpec) -> Result<(), JobError> {
        let parts = match spec {
            JobSpec::Evaluate(e) => vec![("evaluation", e.evaluation.clone())],
            JobSpec::Stage2(Stage2Spec {
                stage2, evaluation, ..
            })
            | JobSpec::Sweep(SweepSpec {
                stage2, evaluation, ..
            }) => vec![
                (
                    "stage2",
                    EvalConfig {
                        peds: stage2.peds,
                        ..EvalConfig::default()
                    },
                ),
                ("evaluation", evaluation.clone()),
            ],
            JobSpec::Train(_) | JobSpec::Reproduce(_) => return Ok(()),
        };
        let Some(id) = spec.policy() else {
            return Ok(());
        };
        let row = self
            .library
            .store()
            .policy(id)
            .await?
            .ok_or_else(|| LibraryError::NotFound(format!("no policy {id:?}")))?;
        let description: cptrl_policy::Description = serde_json::from_str(&row.info)
            .map_err(JobError::params(format!("policy {id}'s description")))?;
        let base = &description.scenario;
        let check = |part: &str, field: &str, scenario: ScenarioConfig| {
            scenario.validate().map_err(|e| JobError::Invalid {
                field: format!("{part}.{field}"),
                detail: e.to_string(),
            })
        };
        for (part, cfg) in parts {
            // The pedestrians in the policy's own scenario, then the arena and route with them
            // (clear of any obstacle), then the obstacles too: the first that does not fit is
            // named.
            let own = EvalConfig {
                peds: cfg.peds,
                ..EvalConfig::default()
            };
            check(part, "peds", own.scenario(base))?;
            let open = ScenarioConfig {
                obstacles: ObstacleSpec::default(),
                ..cfg.scenario(base)
            };
            let field = if cfg.route.is_some() {
                "route"
            } else {
                "arena"
            };
            check(part, field, open)?;
            check(part, "obstacles", cfg.scenario(base))?;
        }
        Ok(())
    }

    /// Cancels a queued job at once, or tells a running one to stop: a worker of this process
    /// hears it at once, a worker of another process through the change feed (at once on
    /// PostgreSQL's `NOTIFY`, within 200 ms on SQLite; its lease renewal is the backstop), and
    /// stops at its next episode step.
    pub async fn cancel(&self, id: i64) -> Result<JobRow, JobError> {
        let row = self.library.store().request_cancel(id).await?;
        self.stop_running(id);
        self.emit(&row);
        Ok(row)
    }

    /// Tells this process's workers and helpers running job `id` to stop.
    fn stop_running(&self, id: i64) {
        for (job, c) in self.running.lock().values() {
            if *job == id {
                c.stop.store(true, Ordering::SeqCst);
            }
        }
    }

    /// Puts a failed or cancelled job back in the queue with a fresh attempt budget; it resumes
    /// from what it committed.
    pub async fn retry(&self, id: i64) -> Result<JobRow, JobError> {
        let row = self.library.store().retry_job(id).await?;
        self.emit(&row);
        self.wake.notify_one();
        Ok(row)
    }

    /// Starts the workers and the change feed. Nothing is requeued: a job found running belongs to whichever worker
    /// holds its lease, and is claimed again only once that lease runs out.
    pub async fn start(self: &Arc<Self>) -> Result<Vec<JoinHandle<()>>, JobError> {
        std::fs::create_dir_all(&self.cfg.work_dir).map_err(|e| {
            JobError::Library(LibraryError::Io {
                path: self.cfg.work_dir.display().to_string(),
                cause: e,
            })
        })?;
        tokio::spawn(Arc::clone(self).follow_changes());
        let ids = (0..self.cfg.workers)
            .map(|k| WorkerId::new(format!("{}/{k}", self.cfg.name)))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|detail| JobError::Invalid {
                field: "name".into(),
                detail,
            })?;
        Ok(ids
            .into_iter()
            .map(|id| tokio::spawn(Arc::clone(self).worker(id)))
            .collect())
    }

    /// Stops the workers: running jobs checkpoint and return to the queue.
    pub async fn shutdown(&self, workers: Vec<JoinHandle<()>>) {
        self.stop();
        for w in workers {
            let _ = w.await;
        }
    }

    /// Tells every worker to stop (running jobs checkpoint and return to the queue) without
    /// waiting for them: called the moment a shutdown is asked for, so the jobs checkpoint while
    /// the server drains its connections.
    pub fn stop(&self) {
        self.stopping.store(true, Ordering::SeqCst);
        for (_, c) in self.running.lock().values() {
            c.shutting_down.store(true, Ordering::SeqCst);
            c.stop.store(true, Ordering::SeqCst);
        }
        self.wake.notify_waiters();
    }
}

/// A job row as an event.
pub fn event(job: &JobRow) -> JobEvent {
    JobEvent {
        id: job.id,
        status: job.status,
        progress: job.progress,
        detail: job
            .progress_detail
            .as_deref()
            .and_then(|d| serde_json::from_str(d).ok()),
    }
}
