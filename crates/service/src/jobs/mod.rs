//! The background job queue: evaluations, Stage 2 retraining and Stage 1 training, run by a pool
//! of workers off the async runtime, durable in the store.
//!
//! A job is claimed atomically from the `jobs` table. Its work is cut into resumable pieces — an
//! evaluation commits its episodes chunk by chunk, training writes checkpoints — so a job whose
//! worker died (found running at start-up, or with a stale heartbeat) is resumed where it was and
//! killing the server loses no finished work. Progress goes to the store (with the heartbeat)
//! and to subscribers (the API's Server-Sent Events) as [`JobEvent`]s.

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
use cptrl_sim::ScenarioConfig;
use cptrl_store::{JobRow, JobStatus, NewJob, StoreError};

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
    #[serde(default)]
    pub stage2: Stage2Config,
    /// The evaluation of the retrained policy that follows.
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
        }
    }

    /// The policy the job reads, if any.
    pub fn policy(&self) -> Option<&str> {
        match self {
            JobSpec::Evaluate(e) => Some(&e.policy),
            JobSpec::Stage2(s) => Some(&s.policy),
            JobSpec::Train(_) => None,
            JobSpec::Reproduce(r) => r.stage1.as_deref(),
        }
    }

    fn policy_mut(&mut self) -> Option<&mut String> {
        match self {
            JobSpec::Evaluate(e) => Some(&mut e.policy),
            JobSpec::Stage2(s) => Some(&mut s.policy),
            JobSpec::Train(_) => None,
            JobSpec::Reproduce(r) => r.stage1.as_mut(),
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
    /// Where training checkpoints live (beside the database).
    pub work_dir: PathBuf,
    /// Episodes committed together by an evaluation.
    pub chunk_episodes: usize,
}

/// How a running job is told to stop: cancelled by a user, or interrupted by shutdown (then it
/// goes back to the queue).
#[derive(Default)]
struct Control {
    stop: AtomicBool,
    shutting_down: AtomicBool,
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
    running: Mutex<HashMap<i64, Arc<Control>>>,
    wake: Notify,
    events: broadcast::Sender<JobEvent>,
    stopping: AtomicBool,
    pub metrics: JobMetrics,
}

/// How often an idle worker looks for work it was not woken for (jobs of another process, or a
/// stale heartbeat).
const POLL: Duration = Duration::from_secs(2);

impl Queue {
    pub fn new(library: Arc<Library>, cfg: QueueConfig) -> Arc<Self> {
        Arc::new(Self {
            library,
            cfg,
            running: Mutex::new(HashMap::new()),
            wake: Notify::new(),
            events: broadcast::channel(1024).0,
            stopping: AtomicBool::new(false),
            metrics: JobMetrics::default(),
        })
    }

    pub fn library(&self) -> &Arc<Library> {
        &self.library
    }

    pub fn subscribe(&self) -> broadcast::Receiver<JobEvent> {
        self.events.subscribe()
    }

    fn emit(&self, job: &JobRow) {
        // No subscribers is not an error.
        let _ = self.events.send(event(job));
    }

    /// Validates and queues a job (the policy alias resolved to its id).
    pub async fn submit(
        &self,
        mut spec: JobSpec,
        idempotency_key: Option<&str>,
    ) -> Result<(JobRow, bool), JobError> {
        spec.validate()?;
        let field = if matches!(spec, JobSpec::Reproduce(_)) {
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
            })
            .await?;
        if created {
            self.emit(&row);
            self.wake.notify_one();
        }
        Ok((row, created))
    }

    /// Checks each pedestrian count of `spec` against the scenario of the policy it runs, so a
    /// count the arena cannot seat is refused now rather than failing the job later.
    async fn check_pedestrians(&self, spec: &JobSpec) -> Result<(), JobError> {
        let counts = match spec {
            JobSpec::Evaluate(e) => vec![("evaluation.peds", e.evaluation.peds)],
            JobSpec::Stage2(s) => vec![
                ("stage2.peds", s.stage2.peds),
                ("evaluation.peds", s.evaluation.peds),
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
        for (field, peds) in counts {
            let scenario = ScenarioConfig {
                peds,
                ..description.scenario.clone()
            };
            scenario.validate().map_err(|e| JobError::Invalid {
                field: field.into(),
                detail: e.to_string(),
            })?;
        }
        Ok(())
    }

    /// Cancels a queued job at once, or tells a running one to stop (it does within ~1 s).
    pub async fn cancel(&self, id: i64) -> Result<JobRow, JobError> {
        let row = self.library.store().request_cancel(id).await?;
        if let Some(c) = self.running.lock().get(&id) {
            c.stop.store(true, Ordering::Relaxed);
        }
        self.emit(&row);
        Ok(row)
    }

    /// Puts orphaned running jobs back in the queue and starts the workers. With no workers
    /// (an API-only process) nothing is requeued: running jobs belong to another process.
    pub async fn start(self: &Arc<Self>) -> Result<Vec<JoinHandle<()>>, JobError> {
        if self.cfg.workers > 0 {
            self.library.store().requeue_running().await?;
        }
        std::fs::create_dir_all(&self.cfg.work_dir).map_err(|e| {
            JobError::Library(LibraryError::Io {
                path: self.cfg.work_dir.display().to_string(),
                cause: e,
            })
        })?;
        Ok((0..self.cfg.workers)
            .map(|_| tokio::spawn(Arc::clone(self).worker()))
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
        for c in self.running.lock().values() {
            c.shutting_down.store(true, Ordering::SeqCst);
            c.stop.store(true, Ordering::SeqCst);
        }
        self.wake.notify_waiters();
    }

    async fn worker(self: Arc<Self>) {
        while !self.stopping.load(Ordering::SeqCst) {
            match self.library.store().claim().await {
                Ok(Some(job)) => self.execute(job).await,
                Ok(None) => {
                    tokio::select! {
                        _ = self.wake.notified() => {}
                        _ = tokio::time::sleep(POLL) => {}
                    }
                }
                Err(e) => {
                    tracing::error!(error = %e, "job queue: claiming a job");
                    tokio::time::sleep(POLL).await;
                }
            }
        }
    }

    async fn execute(self: &Arc<Self>, job: JobRow) {
        let control = Arc::new(Control::default());
        if job.cancel_requested || self.stopping.load(Ordering::SeqCst) {
            control.stop.store(true, Ordering::SeqCst);
        }
        self.running.lock().insert(job.id, Arc::clone(&control));
        self.emit(&job);
        let started = std::time::Instant::now();
        let ctx = run::Ctx::new(Arc::clone(self), job.clone(), Arc::clone(&control));
        let outcome = tokio::task::spawn_blocking(move || run::execute(ctx))
            .await
            .unwrap_or_else(|e| Err(JobError::Panicked(e)));
        self.running.lock().remove(&job.id);
        let store = self.library.store();
        let finished = match outcome {
            Ok(result) => {
                let result = serde_json::to_string(&result).unwrap_or_else(|_| "null".into());
                store
                    .finish_job(job.id, JobStatus::Succeeded, Some(&result), None)
                    .await
            }
            Err(_) if control.shutting_down.load(Ordering::SeqCst) => {
                match store.requeue(job.id).await {
                    Ok(()) => store.job(job.id).await.and_then(|j| {
                        j.ok_or_else(|| StoreError::NotFound(format!("job {} is gone", job.id)))
                    }),
                    Err(e) => Err(e),
                }
            }
            Err(_) if control.stop.load(Ordering::SeqCst) => {
                store
                    .finish_job(job.id, JobStatus::Cancelled, None, Some("cancelled"))
                    .await
            }
            Err(e) => {
                tracing::warn!(job = job.id, error = %e, "job failed");
                store
                    .finish_job(job.id, JobStatus::Failed, None, Some(&e.public_message()))
                    .await
            }
        };
        match finished {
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
