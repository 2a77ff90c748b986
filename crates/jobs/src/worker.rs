//! The worker loop: claiming jobs and chunks, running them off the async runtime, renewing
//! their leases, and recording how each attempt ended.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use cptrl_store::{JobRow, JobStatus, Lease, LeaseTerms, StoreError, WorkerId};
use tokio_util::sync::CancellationToken;
use tracing::Instrument;

use super::{JobError, Queue, UNREACHABLE_BACKOFF, run};

/// How a running job is told to stop: cancelled by a user, interrupted by shutdown (then it
/// goes back to the queue), or taken over by another worker (then it writes nothing more).
#[derive(Default)]
pub(crate) struct Control {
    pub(crate) stop: AtomicBool,
    pub(crate) shutting_down: AtomicBool,
    pub(crate) lost: AtomicBool,
}

impl Control {
    pub(crate) fn lose(&self) {
        self.lost.store(true, Ordering::SeqCst);
        self.stop.store(true, Ordering::SeqCst);
    }
}

/// The wait before retry `attempt` (1, 2, ...): 1 s doubling, at most a minute.
fn backoff(attempt: i64) -> Duration {
    let doublings = (attempt.max(1) - 1).min(6) as u32;
    Duration::from_secs(1 << doublings).min(Duration::from_secs(60))
}

impl Queue {
    pub(crate) async fn worker(self: Arc<Self>, id: WorkerId) {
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

    /// Runs one attempt of `job` inside its span (job id, kind, lease owner, attempt), which the
    /// blocking thread, the lease ticker and every log line of the attempt carry.
    async fn execute(self: &Arc<Self>, job: JobRow, lease: Lease) {
        let span = tracing::info_span!(
            "job",
            id = job.id,
            kind = %job.kind,
            owner = %lease.owner,
            attempt = job.attempts
        );
        self.attempt(job, lease, span.clone())
            .instrument(span)
            .await
    }

    async fn attempt(self: &Arc<Self>, job: JobRow, lease: Lease, span: tracing::Span) {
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
        let hold = Arc::clone(self).hold(lease.clone(), Arc::clone(&control), done.clone());
        let ticker = tokio::spawn(hold.instrument(span.clone()));
        let ctx = run::Ctx::new(
            Arc::clone(self),
            job.clone(),
            lease.clone(),
            Arc::clone(&control),
        );
        let outcome = tokio::task::spawn_blocking(move || span.in_scope(|| run::execute(ctx)))
            .await
            .unwrap_or_else(|e| Err(JobError::from_join(job.id, e)));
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
        if !outcome.as_ref().is_err_and(JobError::is_retryable) {
            self.infra_retries.lock().remove(&job.id);
        }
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
                let retries = {
                    let mut all = self.infra_retries.lock();
                    let n = all.entry(job.id).or_insert(0);
                    *n += 1;
                    *n
                };
                tracing::warn!(job = job.id, retries, error = %e, "the infrastructure failed the job; retrying, no attempt spent");
                store
                    .retry_later(lease, backoff(retries), &e.public_message())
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
        let span = tracing::info_span!("chunk", job = job_id, owner = %id, first);
        let ran = tokio::task::spawn_blocking(move || {
            span.in_scope(|| run::help(&queue, &claim, control))
        })
        .await
        .unwrap_or_else(|e| Err(JobError::from_join(job_id, e)));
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
pub(crate) enum Renewal {
    /// Still held; `stop` when the work was asked to stop.
    Held { stop: bool },
    /// Taken by another worker, finished, or unrenewed for a whole term.
    Lost,
}

/// Calls `renew` every third of the lease's term until `done`, telling `on` what it found. A
/// refusal is final; renewals failing for a whole term (the database unreachable) count as a
/// loss too, since by the database's clock the lease has then run out and another worker may
/// hold it.
pub(crate) async fn keep_renewing<F, Fut>(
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
