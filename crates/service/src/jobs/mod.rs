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

pub mod library;
mod run;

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

pub use library::{Library, LibraryError};

use cptrl_learn::eval::EvalConfig;
use cptrl_learn::experiment::ReproduceConfig;
use cptrl_learn::train::TrainError;
use cptrl_learn::train::ppo::{self, PpoConfig};
use cptrl_learn::train::stage2::Stage2Config;
use cptrl_risk::grid::ObjectiveGrid;
use cptrl_sim::ScenarioConfig;
use cptrl_sim::walls::ObstacleSpec;
use cptrl_store::{
    ChangeKind, JobRow, JobStatus, Lease, LeaseTerms, NewJob, Priority, StoreError, WorkerId,
};
use tokio_util::sync::CancellationToken;

/// What a job does, as submitted (`kind` tags it).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum JobSpec {
    /// Roll a policy out on seeded episodes and store every outcome.
    Evaluate(EvaluateSpec),
    /// Retrain a policy's head for an objective, store the result, then evaluate it.
    Stage2(Stage2Spec),
    /// Train a Stage 1 policy with PPO and store it.
    Train(TrainSpec),
    /// The paper's experiment end to end; its models and evaluations are stored.
    Reproduce(ReproduceSpec),
    /// A Stage 2 job per point of a grid of objective parameters (and an evaluation of the
    /// Stage 1 model), all evaluated on the same seeds: the risk frontier's models.
    Sweep(SweepSpec),
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvaluateSpec {
    /// Policy id or alias (resolved to the id when the job is queued).
    pub policy: String,
    #[serde(default)]
    pub evaluation: EvalConfig,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stage2Spec {
    pub policy: String,
    /// The retrained policy's name; by default the parent's and the objective's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    #[serde(default)]
    pub stage2: Stage2Config,
    /// The evaluation of the retrained policy that follows.
    #[serde(default)]
    pub evaluation: EvalConfig,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepSpec {
    /// The Stage 1 policy every point retrains (id or alias).
    pub stage1: String,
    pub grid: ObjectiveGrid,
    /// Stage 2 settings shared by every point (its `objective` is the point's).
    #[serde(default)]
    pub stage2: Stage2Config,
    /// The evaluation of every child and of the Stage 1 model: the same seeds for all.
    #[serde(default)]
    pub evaluation: EvalConfig,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainSpec {
    #[serde(default)]
    pub ppo: PpoConfig,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReproduceSpec {
    #[serde(default)]
    pub config: ReproduceConfig,
    /// A stored Stage 1 policy to start from (id or alias); without it Stage 1 is trained.
    #[serde(default)]
    pub stage1: Option<String>,
}

impl JobSpec {
    pub fn kind(&self) -> &'static str {
        match self {
            JobSpec::Evaluate(_) => "evaluate",
            JobSpec::Stage2(_) => "stage2",
            JobSpec::Train(_) => "train",
            JobSpec::Reproduce(_) => "reproduce",
            JobSpec::Sweep(_) => "sweep",
        }
    }

    /// The policy the job reads, if any.
    pub fn policy(&self) -> Option<&str> {
        match self {
            JobSpec::Evaluate(e) => Some(&e.policy),
            JobSpec::Stage2(s) => Some(&s.policy),
            JobSpec::Train(_) => None,
            JobSpec::Reproduce(r) => r.stage1.as_deref(),
            JobSpec::Sweep(s) => Some(&s.stage1),
        }
    }

    fn policy_mut(&mut self) -> Option<&mut String> {
        match self {
            JobSpec::Evaluate(e) => Some(&mut e.policy),
            JobSpec::Stage2(s) => Some(&mut s.policy),
            JobSpec::Train(_) => None,
            JobSpec::Reproduce(r) => r.stage1.as_mut(),
            JobSpec::Sweep(s) => Some(&mut s.stage1),
        }
    }

    /// Checks every setting; the error names the field.
    pub fn validate(&self) -> Result<(), JobError> {
        let invalid = |field: &str, e: &dyn std::fmt::Display| JobError::Invalid {
            field: field.into(),
            detail: e.to_string(),
        };
        match self {
            JobSpec::Evaluate(e) => e
                .evaluation
                .validate()
                .map_err(|x| invalid("evaluation", &x)),
            JobSpec::Stage2(s) => {
                if s.name
                    .as_ref()
                    .is_some_and(|n| n.is_empty() || n.len() > 200)
                {
                    return Err(invalid("name", &"a policy name is 1 to 200 bytes"));
                }
                s.stage2.validate().map_err(|x| invalid("stage2", &x))?;
                s.evaluation
                    .validate()
                    .map_err(|x| invalid("evaluation", &x))
            }
            JobSpec::Train(_) | JobSpec::Reproduce(ReproduceSpec { stage1: None, .. })
                if !ppo::TRAINER_BUILT =>
            {
                Err(invalid("kind", &TrainError::NoTrainer))
            }
            JobSpec::Train(t) => t.ppo.validate().map_err(|x| invalid("ppo", &x)),
            JobSpec::Reproduce(r) => r.config.validate().map_err(|x| invalid("config", &x)),
            JobSpec::Sweep(s) => {
                s.grid.points().map_err(|x| invalid("grid", &x))?;
                s.stage2.validate().map_err(|x| invalid("stage2", &x))?;
                s.evaluation
                    .validate()
                    .map_err(|x| invalid("evaluation", &x))
            }
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum JobError {
    #[error("{detail}")]
    Invalid { field: String, detail: String },
    #[error(transparent)]
    Library(#[from] LibraryError),
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Eval(#[from] cptrl_learn::eval::EvalError),
    #[error(transparent)]
    Train(#[from] cptrl_learn::train::TrainError),
    #[error(transparent)]
    Experiment(#[from] cptrl_learn::experiment::ExperimentError),
    /// A job's parameters, or a record it reads, did not (de)serialise.
    #[error("{what}: {source}")]
    Params {
        what: String,
        source: serde_json::Error,
    },
    #[error("stopped")]
    Stopped,
    #[error("the job's worker panicked: {0}")]
    Panicked(#[source] tokio::task::JoinError),
}

impl JobError {
    /// A `map_err` adaptor naming what did not (de)serialise.
    pub(crate) fn params(what: impl Into<String>) -> impl FnOnce(serde_json::Error) -> JobError {
        let what = what.into();
        move |source| JobError::Params { what, source }
    }

    /// What a job's `error` shows its submitter: the reason for failures of the job's own
    /// making (settings, training, the model), and no more than "internal error" for ours —
    /// database and file-system text stays in the log.
    pub fn public_message(&self) -> String {
        let internal = match self {
            JobError::Store(_) | JobError::Panicked(_) | JobError::Params { .. } => true,
            JobError::Library(l) => {
                !matches!(l, LibraryError::Policy(_) | LibraryError::NotFound(_))
            }
            _ => false,
        };
        if internal {
            "internal error (details are in the service log)".into()
        } else {
            self.to_string()
        }
    }
}

impl JobError {
    /// Whether another attempt may succeed: the database or the worker failed, not the job.
    pub fn is_retryable(&self) -> bool {
        match self {
            JobError::Store(e) | JobError::Library(LibraryError::Store(e)) => {
                !matches!(e, StoreError::LeaseLost { .. } | StoreError::NotFound(_))
            }
            JobError::Panicked(_) | JobError::Library(LibraryError::Join(_)) => true,
            _ => false,
        }
    }

    /// This worker's lease was taken over: the job is someone else's now.
    pub fn is_lease_lost(&self) -> bool {
        matches!(
            self,
            JobError::Store(StoreError::LeaseLost { .. })
                | JobError::Library(LibraryError::Store(StoreError::LeaseLost { .. }))
        )
    }
}

/// A progress report: the phase, how far it is, and an estimate of what is left.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ProgressDetail {
    /// `evaluate`, `stage2` or `train`.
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

/// How a running job is told to stop: cancelled by a user, interrupted by shutdown (then it
/// goes back to the queue), or taken over by another worker (then it writes nothing more).
#[derive(Default)]
struct Control {
    stop: AtomicBool,
    shutting_down: AtomicBool,
    lost: AtomicBool,
}

impl Control {
    fn lose(&self) {
        self.lost.store(true, Ordering::SeqCst);
        self.stop.store(true, Ordering::SeqCst);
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

/// The wait before retry `attempt` (1, 2, ...): 1 s doubling, at most a minute.
fn backoff(attempt: i64) -> Duration {
    let doublings = (attempt.max(1) - 1).min(6) as u32;
    Duration::from_secs(1 << doublings).min(Duration::from_secs(60))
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

    /// Tells subscribers of a job's new state, once: the same state again (heard from the
    /// change feed after this process wrote it) is not repeated.
    fn emit(&self, job: &JobRow) {
        let e = event(job);
        {
            let mut sent = self.sent.lock();
            if sent.get(&e.id) == Some(&e) {
                return;
            }
            if sent.len() >= SENT_REMEMBERED {
                sent.clear();
            }
            sent.insert(e.id, e.clone());
        }
        // No subscribers is not an error.
        let _ = self.events.send(e);
    }

    /// Follows the database's change feed until the queue stops: job changes made by other
    /// processes become events here, and a policy deleted through another process leaves
    /// this one's cache.
    async fn follow_changes(self: Arc<Self>) {
        let store = self.library.store().clone();
        let mut rev = match store.latest_change().await {
            Ok(r) => r,
            Err(e) => {
                tracing::error!(error = %e, "change feed: finding where to start");
                0
            }
        };
        let mut signal = match store.change_signal().await {
            Ok(s) => s,
            Err(e) => {
                tracing::warn!(error = %e, "change feed: listening failed; polling instead");
                cptrl_store::ChangeSignal::polling()
            }
        };
        // Announced changes (PostgreSQL's NOTIFY) wake the feed at once; the poll behind them
        // is a backstop for a listening connection being re-established.
        let wait = if signal.is_notified() {
            FEED_BACKSTOP
        } else {
            FEED_POLL
        };
        let mut last_prune = tokio::time::Instant::now();
        while !self.stopping.load(Ordering::SeqCst) {
            signal.wait(wait).await;
            match store.changes_since(rev, FEED_BATCH).await {
                Ok(changes) => {
                    for c in changes {
                        rev = c.rev;
                        self.apply(c.kind).await;
                    }
                }
                Err(e) => tracing::warn!(error = %e, "change feed: reading changes"),
            }
            if last_prune.elapsed() >= FEED_KEEP / 10 {
                last_prune = tokio::time::Instant::now();
                if let Err(e) = store.prune_changes(FEED_KEEP).await {
                    tracing::warn!(error = %e, "change feed: pruning");
                }
            }
        }
    }

    async fn apply(&self, change: ChangeKind) {
        match change {
            ChangeKind::Job(id) => match self.library.store().job(id).await {
                Ok(Some(row)) => {
                    // A job queued through another process: an idle worker here may take it
                    // now rather than at its next poll.
                    if row.status == JobStatus::Queued {
                        self.wake.notify_one();
                    }
                    self.emit(&row)
                }
                Ok(None) => {}
                Err(e) => tracing::warn!(job = id, error = %e, "change feed: reading a job"),
            },
            ChangeKind::PolicyDeleted(id) => self.library.forget(&id),
            // Aliases are resolved in the database on every request: nothing is cached.
            ChangeKind::Alias(_) => {}
        }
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
        mut spec: JobSpec,
        idempotency_key: Option<&str>,
        priority: Priority,
    ) -> Result<(JobRow, bool), JobError> {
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

    /// Cancels a queued job at once, or tells a running one to stop (it does within ~1 s).
    pub async fn cancel(&self, id: i64) -> Result<JobRow, JobError> {
        let row = self.library.store().request_cancel(id).await?;
        for (job, c) in self.running.lock().values() {
            if *job == id {
                c.stop.store(true, Ordering::Relaxed);
            }
        }
        self.emit(&row);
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

    async fn worker(self: Arc<Self>, id: WorkerId) {
        let terms = self.cfg.lease;
        // While the database does not answer, a worker waits longer between tries (doubling
        // from its poll interval to `UNREACHABLE_BACKOFF`), so an outage is not a log flood.
        let mut backoff = self.cfg.poll;
        while !self.stopping.load(Ordering::SeqCst) {
            // Its failure is the claim's, just below (logged there, once per outage).
            match self.library.store().reap_expired(&terms).await {
                Ok(rows) => rows.iter().for_each(|r| self.emit(r)),
                Err(e) => tracing::debug!(error = %e, "job queue: ending abandoned jobs"),
            }
            match self.library.store().claim(&id, &terms).await {
                Ok(job) if backoff > self.cfg.poll => {
                    tracing::info!(worker = %id, "job queue: the database answers again");
                    backoff = self.cfg.poll;
                    self.run_or_wait(&id, job).await;
                }
                Ok(job) => self.run_or_wait(&id, job).await,
                Err(e) => {
                    if backoff == self.cfg.poll {
                        tracing::error!(worker = %id, error = %e, "job queue: claiming a job");
                    }
                    tokio::time::sleep(backoff).await;
                    backoff = (backoff * 2).min(UNREACHABLE_BACKOFF.max(self.cfg.poll));
                }
            }
        }
    }

    /// Runs the job a claim returned, or, with none, helps another worker's evaluation or
    /// waits to be woken (or the poll interval).
    async fn run_or_wait(self: &Arc<Self>, id: &WorkerId, claimed: Option<JobRow>) {
        match claimed {
            Some(job) => {
                let lease = Lease {
                    job_id: job.id,
                    owner: id.clone(),
                };
                self.execute(job, lease).await
            }
            None if self.help(id).await => {}
            None => {
                tokio::select! {
                    _ = self.wake.notified() => {}
                    _ = tokio::time::sleep(self.cfg.poll) => {}
                }
            }
        }
    }

    async fn execute(self: &Arc<Self>, job: JobRow, lease: Lease) {
        let control = Arc::new(Control::default());
        if job.cancel_requested || self.stopping.load(Ordering::SeqCst) {
            control.stop.store(true, Ordering::SeqCst);
        }
        self.running
            .lock()
            .insert(lease.owner.clone(), (job.id, Arc::clone(&control)));
        self.emit(&job);
        let started = std::time::Instant::now();
        let done = CancellationToken::new();
        let ticker =
            tokio::spawn(Arc::clone(self).hold(lease.clone(), Arc::clone(&control), done.clone()));
        let ctx = run::Ctx::new(
            Arc::clone(self),
            job.clone(),
            lease.clone(),
            Arc::clone(&control),
        );
        let outcome = tokio::task::spawn_blocking(move || run::execute(ctx))
            .await
            .unwrap_or_else(|e| Err(JobError::Panicked(e)));
        done.cancel();
        let _ = ticker.await;
        self.running.lock().remove(&lease.owner);
        if control.lost.load(Ordering::SeqCst)
            || outcome.as_ref().is_err_and(JobError::is_lease_lost)
        {
            tracing::warn!(job = job.id, worker = %lease.owner, "lease lost: the job is its new owner's");
            return;
        }
        match self.record_end(&job, &lease, &control, outcome).await {
            Ok(row) => {
                if row.status.is_finished() {
                    self.metrics.jobs_finished.fetch_add(1, Ordering::Relaxed);
                    *self.metrics.job_seconds_total.lock() += started.elapsed().as_secs_f64();
                }
                self.emit(&row)
            }
            Err(e) => tracing::error!(job = job.id, error = %e, "recording a job's end"),
        }
    }

    /// Writes how an attempt ended: succeeded, back in the queue (shutdown, or a retryable
    /// failure after a backoff), cancelled, or failed.
    async fn record_end(
        &self,
        job: &JobRow,
        lease: &Lease,
        control: &Control,
        outcome: Result<serde_json::Value, JobError>,
    ) -> Result<JobRow, StoreError> {
        let store = self.library.store();
        match outcome {
            Ok(result) => {
                let result = serde_json::to_string(&result).unwrap_or_else(|_| "null".into());
                store
                    .finish_job(lease, JobStatus::Succeeded, Some(&result), None)
                    .await
            }
            Err(_) if control.shutting_down.load(Ordering::SeqCst) => store.release(lease).await,
            Err(_) if control.stop.load(Ordering::SeqCst) => {
                store
                    .finish_job(lease, JobStatus::Cancelled, None, Some("cancelled"))
                    .await
            }
            Err(e) if e.is_retryable() => {
                tracing::warn!(job = job.id, attempt = job.attempts, error = %e, "job attempt failed; retrying");
                let (terms, delay) = (self.cfg.lease, backoff(job.attempts));
                store
                    .retry_later(lease, &terms, delay, &e.public_message())
                    .await
            }
            Err(e) => {
                tracing::warn!(job = job.id, error = %e, "job failed");
                store
                    .finish_job(lease, JobStatus::Failed, None, Some(&e.public_message()))
                    .await
            }
        }
    }

    /// Renews the job's lease until `done`: a cancellation heard stops the job, and a lease
    /// lost stops it without another write.
    async fn hold(self: Arc<Self>, lease: Lease, control: Arc<Control>, done: CancellationToken) {
        let (store, terms) = (self.library.store().clone(), self.cfg.lease);
        let what = format!("job {}", lease.job_id);
        let renew = move || {
            let (store, lease) = (store.clone(), lease.clone());
            async move { store.renew(&lease, &terms).await }
        };
        keep_renewing(terms, done, what, renew, move |r| match r {
            Renewal::Held { stop: true } => control.stop.store(true, Ordering::SeqCst),
            Renewal::Held { stop: false } => {}
            Renewal::Lost => control.lose(),
        })
        .await
    }

    /// With no job to claim, rolls out one chunk of another worker's evaluation; returns
    /// whether there was one. The chunk is this worker's to commit until its lease runs out.
    async fn help(self: &Arc<Self>, id: &WorkerId) -> bool {
        let store = self.library.store();
        let claim = match store.claim_chunk(id, &self.cfg.lease, None).await {
            Ok(Some(c)) => c,
            Ok(None) => return false,
            Err(e) => {
                tracing::error!(error = %e, "job queue: claiming a chunk");
                return false;
            }
        };
        let control = Arc::new(Control::default());
        if self.stopping.load(Ordering::SeqCst) {
            control.stop.store(true, Ordering::SeqCst);
        }
        self.running
            .lock()
            .insert(id.clone(), (claim.job_id, Arc::clone(&control)));
        let queue = Arc::clone(self);
        let (job_id, first) = (claim.job_id, claim.lease.first_idx);
        let ran = tokio::task::spawn_blocking(move || run::help(&queue, &claim, control))
            .await
            .unwrap_or_else(|e| Err(JobError::Panicked(e)));
        self.running.lock().remove(id);
        match ran {
            Ok(n) => tracing::debug!(job = job_id, first, episodes = n, "helped with a chunk"),
            Err(e) => {
                tracing::info!(job = job_id, first, error = %e, "a helped chunk was not committed")
            }
        }
        true
    }
}

/// What a renewal found.
enum Renewal {
    /// Still held; `stop` when the work was asked to stop.
    Held { stop: bool },
    /// Taken by another worker, finished, or unrenewed for a whole term.
    Lost,
}

/// Calls `renew` every third of the lease's term until `done`, telling `on` what it found. A
/// refusal is final; renewals failing for a whole term (the database unreachable) count as a
/// loss too, since by the database's clock the lease has then run out and another worker may
/// hold it.
async fn keep_renewing<F, Fut>(
    terms: LeaseTerms,
    done: CancellationToken,
    what: String,
    renew: F,
    on: impl Fn(Renewal),
) where
    F: Fn() -> Fut,
    Fut: Future<Output = Result<bool, StoreError>>,
{
    let mut last_held = tokio::time::Instant::now();
    loop {
        tokio::select! {
            _ = done.cancelled() => return,
            _ = tokio::time::sleep(terms.duration / 3) => {}
        }
        // A renewal that hangs (the database's host unreachable, TCP retransmitting) counts as
        // failed after a third of the term, so a partitioned worker gives up in time.
        let failure = match tokio::time::timeout(terms.duration / 3, renew()).await {
            Ok(Ok(stop)) => {
                last_held = tokio::time::Instant::now();
                on(Renewal::Held { stop });
                continue;
            }
            Ok(Err(StoreError::LeaseLost { .. } | StoreError::ChunkLost { .. })) => {
                return on(Renewal::Lost);
            }
            Ok(Err(e)) => e.to_string(),
            Err(_) => "no answer from the database".to_string(),
        };
        tracing::warn!(lease = %what, error = %failure, "renewing a lease");
        if last_held.elapsed() >= terms.duration {
            return on(Renewal::Lost);
        }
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
