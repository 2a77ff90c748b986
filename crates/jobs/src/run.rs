//! Executing one job on a blocking thread: the store is reached through the runtime's handle,
//! progress is throttled, and every piece of finished work is committed before the next starts.

use std::ops::Range;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use serde_json::{Value, json};
use tokio::runtime::Handle;

use std::sync::atomic::AtomicBool;

use tokio_util::sync::CancellationToken;

use crate::worker::{Control, Renewal, keep_renewing};
use crate::{
    EvaluateSpec, JobError, JobSpec, LibraryError, ProgressDetail, Queue, ReproduceSpec,
    Stage2Spec, SweepSpec, TrainSpec,
};
use cptrl_learn::eval::{EpisodeJob, EvalConfig, Rollout, rollout};
use cptrl_learn::experiment::{self, eval_path};
use cptrl_learn::train::checkpoint::CheckpointStore;
use cptrl_learn::train::stage2::Stage2Config;
use cptrl_learn::train::{TrainError, ppo, stage2};
use cptrl_policy::Head;
use cptrl_policy::Policy;
use cptrl_sim::EpisodeOutcome;
use cptrl_store::{ChunkClaim, JobRow, Lease, StoreError};

/// Progress is written at most this often (the lease is renewed apart from it).
const REPORT_EVERY: Duration = Duration::from_millis(500);

pub(super) struct Ctx {
    queue: Arc<Queue>,
    job: JobRow,
    /// Every write of this job goes through it: refused once another worker holds the job.
    lease: Lease,
    control: Arc<Control>,
    handle: Handle,
    started: Instant,
    start_fraction: f64,
    last_report: Option<Instant>,
}

impl Ctx {
    pub(super) fn new(queue: Arc<Queue>, job: JobRow, lease: Lease, control: Arc<Control>) -> Self {
        Self {
            start_fraction: job.progress,
            queue,
            job,
            lease,
            control,
            handle: Handle::current(),
            started: Instant::now(),
            last_report: None,
        }
    }

    fn block<F: Future>(&self, f: F) -> F::Output {
        self.handle.block_on(f)
    }

    /// The job's checkpoint `what` (`stage2`, `ppo`), kept in the database.
    fn checkpoint(&self, what: &'static str) -> JobCheckpoint {
        JobCheckpoint {
            store: self.queue.library.store().clone(),
            lease: self.lease.clone(),
            name: what,
            legacy: self
                .queue
                .cfg
                .work_dir
                .join(format!("job-{}.{what}.json", self.job.id)),
            handle: self.handle.clone(),
            control: Arc::clone(&self.control),
        }
    }

    /// Reports `fraction` of the whole job; `force` bypasses the throttle (phase ends).
    fn progress(&mut self, fraction: f64, mut detail: ProgressDetail, force: bool) {
        if !force && self.last_report.is_some_and(|t| t.elapsed() < REPORT_EVERY) {
            return;
        }
        self.last_report = Some(Instant::now());
        let gained = fraction - self.start_fraction;
        if gained > 1e-9 {
            let elapsed = self.started.elapsed().as_secs_f64();
            detail.eta_s = Some(elapsed / gained * (1.0 - fraction).max(0.0));
        }
        // Plain data: serialising it cannot fail, and if it ever did the report is skipped.
        let Ok(text) = serde_json::to_string(&detail) else {
            return;
        };
        match self.block(
            self.queue
                .library
                .store()
                .set_progress(&self.lease, fraction, &text),
        ) {
            Ok(true) => self.control.stop.store(true, Ordering::SeqCst),
            Ok(false) => {}
            Err(StoreError::LeaseLost { .. }) => return self.control.lose(),
            Err(e) => tracing::warn!(job = self.job.id, error = %e, "recording progress"),
        }
        self.job.progress = fraction;
        self.job.progress_detail = Some(text);
        self.queue.emit(&self.job);
    }

    fn stopped(&self) -> bool {
        self.control.stop.load(Ordering::SeqCst)
    }
}

/// A job's checkpoint as an artefact row, written under the job's lease, so the job resumes on
/// whichever machine claims it. A checkpoint file an earlier version left in the work folder is
/// read when the database has none.
struct JobCheckpoint {
    store: cptrl_store::Store,
    lease: Lease,
    name: &'static str,
    legacy: PathBuf,
    handle: Handle,
    control: Arc<Control>,
}

impl JobCheckpoint {
    fn failed(&self, e: StoreError) -> TrainError {
        if matches!(e, StoreError::LeaseLost { .. }) {
            self.control.lose();
        }
        TrainError::CheckpointIo {
            at: CheckpointStore::name(self),
            source: Box::new(e),
        }
    }
}

impl CheckpointStore for JobCheckpoint {
    fn load(&self) -> Result<Option<Vec<u8>>, TrainError> {
        match self
            .handle
            .block_on(self.store.artefact(self.lease.job_id, self.name))
        {
            Ok(Some(bytes)) => Ok(Some(bytes)),
            Ok(None) => self.legacy.load(),
            Err(e) => Err(self.failed(e)),
        }
    }

    fn save(&self, bytes: &[u8]) -> Result<(), TrainError> {
        self.handle
            .block_on(self.store.put_artefact(&self.lease, self.name, bytes))
            .map_err(|e| self.failed(e))
    }

    fn name(&self) -> String {
        format!("job {} {}", self.lease.job_id, self.name)
    }
}

pub(super) fn execute(mut ctx: Ctx) -> Result<Value, JobError> {
    let spec: JobSpec = serde_json::from_str(&ctx.job.params)
        .map_err(JobError::params("the job's stored parameters"))?;
    match spec {
        JobSpec::Evaluate(s) => evaluate(&mut ctx, &s),
        JobSpec::Stage2(s) => retrain(&mut ctx, &s),
        JobSpec::Train(s) => train(&mut ctx, &s),
        JobSpec::Reproduce(s) => reproduce(&mut ctx, &s),
        JobSpec::Sweep(s) => sweep(&mut ctx, &s),
    }
}

fn load(ctx: &Ctx, id: &str) -> Result<Arc<Policy>, JobError> {
    Ok(ctx.block(ctx.queue.library.get(id))?)
}

fn evaluate(ctx: &mut Ctx, s: &EvaluateSpec) -> Result<Value, JobError> {
    let policy = load(ctx, &s.policy)?;
    let id = evaluate_into(ctx, &policy, &s.evaluation, 0.0..1.0)?;
    Ok(json!({ "evaluation": id }))
}

/// Runs (or resumes) the job's evaluation of `policy`: its episodes are cut into chunks of
/// `chunk_episodes`, each claimed and committed under its own lease, so idle workers of any
/// process on the database roll out chunks of it too ([`help`]). Its progress spans `span` of
/// the job's.
fn evaluate_into(
    ctx: &mut Ctx,
    policy: &Policy,
    cfg: &EvalConfig,
    span: Range<f64>,
) -> Result<i64, JobError> {
    let store = ctx.queue.library.store().clone();
    let config =
        serde_json::to_string(cfg).map_err(JobError::params("the evaluation's settings"))?;
    let total = cfg.episodes as i64;
    let row =
        ctx.block(store.evaluation_for_job(ctx.job.id, policy.file.sha256(), &config, total))?;
    let chunk = ctx.queue.cfg.chunk_episodes.max(1) as i64;
    ctx.block(store.plan_chunks(&ctx.lease, row.id, row.episodes_done, total, chunk))?;
    let roll = rollout(policy, cfg);
    let (owner, terms) = (ctx.lease.owner.clone(), ctx.queue.cfg.lease);
    loop {
        if ctx.stopped() {
            return Err(JobError::Stopped);
        }
        match ctx.block(store.claim_chunk(&owner, &terms, Some(row.id)))? {
            // Losing one of its own chunks (renewals failed for a term) costs the chunk, which
            // is claimed again; the job's own lease decides whether the job goes on.
            Some(claim) => match run_chunk(
                &ctx.queue,
                &roll,
                &policy.head,
                cfg,
                &claim,
                &ctx.control.stop,
                |_| {},
            ) {
                Ok(_) | Err(JobError::Store(StoreError::ChunkLost { .. })) => {}
                Err(e) => return Err(e),
            },
            // Every chunk left is held by a helper: wait for them (or for their leases to run out).
            None => std::thread::sleep(HELPERS_POLL),
        }
        let (left, done) = ctx.block(store.chunks_left(row.id))?;
        let f = span.start + (span.end - span.start) * done as f64 / total.max(1) as f64;
        let detail = ProgressDetail {
            phase: "evaluate".into(),
            done: done as u64,
            total: total as u64,
            eta_s: None,
            metric: None,
        };
        ctx.progress(f, detail, left == 0);
        if left == 0 {
            break;
        }
    }
    ctx.block(store.complete_evaluation(&ctx.lease, row.id))?;
    Ok(row.id)
}

/// How often a job whose remaining chunks are all held by helpers looks again.
const HELPERS_POLL: Duration = Duration::from_millis(100);

/// Rolls out a claimed chunk and commits it, renewing the chunk's lease meanwhile (`on` hears
/// each renewal); returns the episodes committed.
fn run_chunk(
    queue: &Arc<Queue>,
    roll: &Rollout<'_>,
    head: &Head,
    cfg: &EvalConfig,
    claim: &ChunkClaim,
    stop: &AtomicBool,
    on: impl Fn(Renewal) + Send + 'static,
) -> Result<usize, JobError> {
    let jobs: Vec<EpisodeJob> = cfg
        .seeds()
        .skip(claim.lease.first_idx as usize)
        .take(claim.episodes as usize)
        .map(|seed| EpisodeJob { head: 0, seed })
        .collect();
    let (store, terms) = (queue.library.store().clone(), queue.cfg.lease);
    let done = CancellationToken::new();
    let lease = claim.lease.clone();
    let what = format!(
        "evaluation {} chunk {}",
        lease.evaluation_id, lease.first_idx
    );
    let renew = move || {
        let (store, lease) = (store.clone(), lease.clone());
        async move { store.renew_chunk(&lease, &terms).await }
    };
    let handle = Handle::current();
    let ticker = handle.spawn(keep_renewing(terms, done.clone(), what, renew, on));
    let outcomes = roll.run(std::slice::from_ref(head), &jobs, stop, |_| {});
    done.cancel();
    let _ = handle.block_on(ticker);
    let outcomes = outcomes?;
    handle.block_on(queue.library.store().commit_chunk(&claim.lease, &outcomes))?;
    queue
        .metrics
        .episodes_simulated
        .fetch_add(outcomes.len() as u64, Ordering::Relaxed);
    Ok(outcomes.len())
}

/// A helper's chunk of another worker's evaluation: the policy and settings come from the
/// evaluation's row; a cancellation or a lost lease stops it uncommitted.
pub(super) fn help(
    queue: &Arc<Queue>,
    claim: &ChunkClaim,
    control: Arc<Control>,
) -> Result<usize, JobError> {
    let handle = Handle::current();
    let policy = handle.block_on(queue.library.get(&claim.policy_id))?;
    let cfg: EvalConfig = serde_json::from_str(&claim.config)
        .map_err(JobError::params("the evaluation's stored settings"))?;
    let roll = rollout(&policy, &cfg);
    let flag = Arc::clone(&control);
    run_chunk(
        queue,
        &roll,
        &policy.head,
        &cfg,
        claim,
        &control.stop,
        move |r| match r {
            Renewal::Held { stop: true } | Renewal::Lost => flag.stop.store(true, Ordering::SeqCst),
            Renewal::Held { stop: false } => {}
        },
    )
}

/// Stage 2 up to 80 % of the job, then the evaluation of the result.
fn retrain(ctx: &mut Ctx, s: &Stage2Spec) -> Result<Value, JobError> {
    const TRAIN_SHARE: f64 = 0.8;
    let parent = load(ctx, &s.policy)?;
    let checkpoint = ctx.checkpoint("stage2");
    let control = Arc::clone(&ctx.control);
    let run = stage2::run(&parent, &s.stage2, Some(&checkpoint), &control.stop, |p| {
        let detail = ProgressDetail {
            phase: "stage2".into(),
            done: p.update,
            total: p.updates,
            eta_s: None,
            metric: Some(p.point.objective),
        };
        ctx.progress(
            TRAIN_SHARE * p.update as f64 / p.updates as f64,
            detail,
            p.update == p.updates,
        );
    })?;
    let bytes = stage2::export(&parent, &run)?;
    let name = match &s.name {
        Some(name) => name.clone(),
        None => format!(
            "{} · {}",
            policy_name(ctx, parent.file.sha256())?,
            s.stage2.objective.label()
        ),
    };
    let (row, _) = ctx.block(ctx.queue.library.import(bytes, &name, Some(ctx.job.id)))?;
    let child = load(ctx, &row.id)?;
    let evaluation = evaluate_into(ctx, &child, &s.evaluation, TRAIN_SHARE..1.0)?;
    let selected = run
        .best
        .as_ref()
        .map(|b| json!({ "update": b.update, "validation": b.validation }));
    Ok(
        json!({ "policy": row.id, "evaluation": evaluation, "curve": run.curve,
        "start_validation": run.start_validation, "selected": selected }),
    )
}

fn train(ctx: &mut Ctx, s: &TrainSpec) -> Result<Value, JobError> {
    let checkpoint = ctx.checkpoint("ppo");
    let control = Arc::clone(&ctx.control);
    let run = ppo::train(&s.ppo, Some(&checkpoint), 5, &control.stop, |p| {
        let detail = ProgressDetail {
            phase: "train".into(),
            done: p.update,
            total: p.updates,
            eta_s: None,
            metric: p.point.mean_reward,
        };
        ctx.progress(p.update as f64 / p.updates as f64, detail, false);
    })?;
    // PPO stops after a checkpointed update when asked to; the job is then not finished.
    if ctx.stopped() {
        return Err(JobError::Stopped);
    }
    let bytes = ppo::export_run(&run)?;
    let name = format!("stage1-{:?}-job{}", s.ppo.preset, ctx.job.id).to_lowercase();
    let (row, _) = ctx.block(ctx.queue.library.import(bytes, &name, Some(ctx.job.id)))?;
    Ok(json!({ "policy": row.id, "curve": run.curve }))
}

/// A stored policy's name (its hash's first 12 digits when the row is gone).
fn policy_name(ctx: &Ctx, id: &str) -> Result<String, JobError> {
    let row = ctx.block(ctx.queue.library.store().policy(id))?;
    Ok(row.map_or_else(|| id[..12.min(id.len())].to_string(), |r| r.name))
}

/// Queues a Stage 2 job per grid point and an evaluation of the Stage 1 model on the same
/// seeds, each under an idempotency key of this job's (`cptrl-sweep/{job}/{point}`): a sweep
/// retried after a crash finds the children it made instead of making them twice. The children
/// run on whichever workers take them; the frontier is read from them as they finish
/// (`GET /v1/jobs/{id}/frontier`).
fn sweep(ctx: &mut Ctx, s: &SweepSpec) -> Result<Value, JobError> {
    let points = s.grid.points().map_err(|e| JobError::Invalid {
        field: "grid".into(),
        detail: e.to_string(),
    })?;
    let parent = policy_name(ctx, &s.stage1)?;
    let job = ctx.job.id;
    let key = |what: &str| format!("cptrl-sweep/{job}/{what}");
    let baseline = JobSpec::Evaluate(EvaluateSpec {
        policy: s.stage1.clone(),
        evaluation: s.evaluation.clone(),
    });
    let (stage1, _) = ctx.block(ctx.queue.submit(baseline, Some(&key("stage1"))))?;
    let mut children = Vec::with_capacity(points.len());
    for (i, point) in points.iter().enumerate() {
        let child = JobSpec::Stage2(Stage2Spec {
            policy: s.stage1.clone(),
            name: Some(format!("{parent} · {}", point.label())),
            stage2: Stage2Config {
                objective: point.objective,
                ..s.stage2.clone()
            },
            evaluation: s.evaluation.clone(),
        });
        let (row, _) = ctx.block(ctx.queue.submit(child, Some(&key(&i.to_string()))))?;
        children.push(json!({
            "point": i,
            "label": point.label(),
            "params": point.params,
            "objective": point.objective,
            "job": row.id,
        }));
        let detail = ProgressDetail {
            phase: "queue".into(),
            done: i as u64 + 1,
            total: points.len() as u64,
            eta_s: None,
            metric: None,
        };
        ctx.progress((i + 1) as f64 / points.len() as f64, detail, false);
    }
    Ok(json!({ "stage1_job": stage1.id, "children": children }))
}

/// The experiment in the job's folder (resumable per artefact), then its models and test
/// evaluations into the store, so the compare page shows it.
fn reproduce(ctx: &mut Ctx, s: &ReproduceSpec) -> Result<Value, JobError> {
    let out = ctx
        .queue
        .cfg
        .work_dir
        .join(format!("job-{}-reproduce", ctx.job.id));
    let io = |path: &std::path::Path| {
        let path = path.display().to_string();
        move |cause: std::io::Error| JobError::Library(LibraryError::Io { path, cause })
    };
    std::fs::create_dir_all(&out).map_err(io(&out))?;
    let store = ctx.queue.library.store().clone();
    let given = match &s.stage1 {
        Some(id) => {
            let bytes = ctx
                .block(store.policy_onnx(id))?
                .ok_or_else(|| LibraryError::NotFound(format!("no policy {id:?}")))?;
            let path = out.join("given-stage1.onnx");
            cptrl_learn::fsio::write_atomic(&path, &bytes).map_err(io(&path))?;
            Some(path)
        }
        None => None,
    };
    let cfg = &s.config;
    let control = Arc::clone(&ctx.control);
    let results = experiment::reproduce(cfg, &out, given.as_deref(), &control.stop, |p| {
        let detail = ProgressDetail {
            phase: p.stage.to_string(),
            done: p.done,
            total: p.total,
            eta_s: None,
            metric: None,
        };
        // The last 5 % is importing the models and storing their evaluations.
        ctx.progress(0.95 * p.fraction, detail, p.done == 0);
    })?;
    let mut policies = vec![];
    for (model, path) in cfg.models(&out) {
        let bytes = cptrl_policy::read_model_file(&path).map_err(LibraryError::Policy)?;
        let name = format!("reproduce-job{} · {model}", ctx.job.id);
        let (row, _) = ctx.block(ctx.queue.library.import(bytes, &name, Some(ctx.job.id)))?;
        policies.push((model, row.id));
    }
    let mut loaded: Vec<(String, String, String, Vec<EpisodeOutcome>)> = vec![];
    for &condition in &cfg.conditions {
        let config = serde_json::to_string(&cfg.test(condition))
            .map_err(JobError::params("the test condition"))?;
        for (model, id) in &policies {
            let path = eval_path(&out, model, condition);
            let text = std::fs::read_to_string(&path).map_err(io(&path))?;
            let episodes = text
                .lines()
                .map(serde_json::from_str)
                .collect::<Result<Vec<EpisodeOutcome>, _>>()
                .map_err(JobError::params(path.display().to_string()))?;
            loaded.push((condition.to_string(), id.clone(), config.clone(), episodes));
        }
    }
    let rows: Vec<(&str, &str, &[EpisodeOutcome])> = loaded
        .iter()
        .map(|(_, id, config, e)| (id.as_str(), config.as_str(), e.as_slice()))
        .collect();
    let ids = ctx.block(store.insert_evaluations(Some(&ctx.lease), &rows))?;
    let evaluations: Vec<Value> = loaded
        .iter()
        .zip(&ids)
        .zip(policies.iter().cycle())
        .map(|(((condition, policy, _, _), id), (model, _))| {
            json!({ "model": model, "condition": condition, "policy": policy, "evaluation": id })
        })
        .collect();
    Ok(json!({ "results": results, "evaluations": evaluations }))
}
