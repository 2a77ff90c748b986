//! The job queue's table: enqueue, atomic claim under a lease with an owner, renewal, fenced
//! progress and finish, retries with backoff, cancel.

use std::str::FromStr;
use std::time::Duration;

use serde::Serialize;
use sqlx::{FromRow, Row};

use super::db::{NOW_MS, SKIP_LOCKED, Tx, sql};
use super::{Result, Store, StoreError, now_ms};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum JobStatus {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl JobStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            JobStatus::Queued => "queued",
            JobStatus::Running => "running",
            JobStatus::Succeeded => "succeeded",
            JobStatus::Failed => "failed",
            JobStatus::Cancelled => "cancelled",
        }
    }

    pub fn is_finished(self) -> bool {
        matches!(
            self,
            JobStatus::Succeeded | JobStatus::Failed | JobStatus::Cancelled
        )
    }
}

impl FromStr for JobStatus {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        Ok(match s {
            "queued" => JobStatus::Queued,
            "running" => JobStatus::Running,
            "succeeded" => JobStatus::Succeeded,
            "failed" => JobStatus::Failed,
            "cancelled" => JobStatus::Cancelled,
            _ => return Err(format!("unknown job status {s:?}")),
        })
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct JobRow {
    pub id: i64,
    pub kind: String,
    pub params: String,
    pub policy_id: Option<String>,
    pub status: JobStatus,
    pub progress: f64,
    pub progress_detail: Option<String>,
    pub cancel_requested: bool,
    pub attempts: i64,
    pub result: Option<String>,
    pub error: Option<String>,
    pub created_ms: i64,
    pub started_ms: Option<i64>,
    pub heartbeat_ms: Option<i64>,
    pub finished_ms: Option<i64>,
    /// The worker holding (or last holding) the job's lease.
    pub lease_owner: Option<String>,
    /// When the lease runs out unless renewed (the database's clock).
    pub lease_until_ms: Option<i64>,
    /// Why the last attempt ended in a retry, if one did.
    pub last_error: Option<String>,
    /// Higher runs first ([`Priority::value`]).
    pub priority: i64,
}

/// Decodes a `jobs` row of either backend (the status column is text on both).
macro_rules! job_row_from {
    ($row:ty) => {
        impl<'r> FromRow<'r, $row> for JobRow {
            fn from_row(r: &'r $row) -> sqlx::Result<Self> {
                let status: String = r.try_get("status")?;
                Ok(JobRow {
                    id: r.try_get("id")?,
                    kind: r.try_get("kind")?,
                    params: r.try_get("params")?,
                    policy_id: r.try_get("policy_id")?,
                    status: status
                        .parse()
                        .map_err(|e: String| sqlx::Error::Decode(e.into()))?,
                    progress: r.try_get("progress")?,
                    progress_detail: r.try_get("progress_detail")?,
                    cancel_requested: r.try_get("cancel_requested")?,
                    attempts: r.try_get("attempts")?,
                    result: r.try_get("result")?,
                    error: r.try_get("error")?,
                    created_ms: r.try_get("created_ms")?,
                    started_ms: r.try_get("started_ms")?,
                    heartbeat_ms: r.try_get("heartbeat_ms")?,
                    finished_ms: r.try_get("finished_ms")?,
                    lease_owner: r.try_get("lease_owner")?,
                    lease_until_ms: r.try_get("lease_until_ms")?,
                    last_error: r.try_get("last_error")?,
                    priority: r.try_get("priority")?,
                })
            }
        }
    };
}
job_row_from!(sqlx::sqlite::SqliteRow);
job_row_from!(sqlx::postgres::PgRow);

pub struct NewJob<'a> {
    pub kind: &'a str,
    pub params: &'a str,
    pub policy_id: Option<&'a str>,
    pub idempotency_key: Option<&'a str>,
    /// SHA-256 (hex) of the request, compared when the key is seen again.
    pub request_sha256: &'a str,
    /// Workers take higher priorities first, then older jobs ([`Priority`]).
    pub priority: Priority,
}

/// Where a job stands in the queue: a worker takes the highest priority first, and the oldest
/// job within it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord)]
pub enum Priority {
    /// Work the service queues for itself (the shipped models' evaluations).
    Background,
    /// What users submit.
    #[default]
    Normal,
}

impl Priority {
    /// The value stored in the `priority` column.
    pub fn value(self) -> i64 {
        match self {
            Self::Background => -1,
            Self::Normal => 0,
        }
    }
}

/// A worker's name in the job table: unique per worker (process and slot), so a lease names
/// exactly one thread of work.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct WorkerId(String);

impl WorkerId {
    /// The longest name stored.
    pub const MAX_LEN: usize = 200;

    pub fn new(name: impl Into<String>) -> std::result::Result<Self, String> {
        let name = name.into();
        if name.is_empty() || name.len() > Self::MAX_LEN {
            return Err(format!(
                "a worker id has 1 to {} bytes, not {}",
                Self::MAX_LEN,
                name.len()
            ));
        }
        Ok(Self(name))
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl std::fmt::Display for WorkerId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

/// A claimed job: the right to write it while `owner` still holds its lease. Every write of a
/// running job takes one and is refused with [`StoreError::LeaseLost`] once another worker
/// has claimed the job (or it was finished without us).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Lease {
    pub job_id: i64,
    pub owner: WorkerId,
}

/// How long a lease lasts unless renewed, and how many claims a job gets.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LeaseTerms {
    pub duration: Duration,
    /// Claims before a job whose workers keep disappearing (or failing it with a retryable
    /// error) is failed for good.
    pub max_attempts: u32,
}

impl Default for LeaseTerms {
    fn default() -> Self {
        Self {
            duration: Duration::from_secs(30),
            max_attempts: 3,
        }
    }
}

impl LeaseTerms {
    pub(crate) fn duration_ms(&self) -> i64 {
        self.duration.as_millis().min(i64::MAX as u128) as i64
    }
}

impl Store {
    /// Queues a job; with an idempotency key already used for the same request (the same
    /// `request_sha256`), returns that job instead (`false`), and with one used for another
    /// request refuses with [`StoreError::KeyReused`]. One statement decides, so concurrent
    /// submissions with one key make exactly one job.
    pub async fn enqueue(&self, j: &NewJob<'_>) -> Result<(JobRow, bool)> {
        let inserted: Option<JobRow> = sql(
            "INSERT INTO jobs (kind, params, policy_id, idempotency_key, request_sha256, created_ms, priority)
             VALUES (?, ?, ?, ?, ?, ?, ?)
             ON CONFLICT (idempotency_key) DO NOTHING RETURNING *",
        )
        .bind(j.kind)
        .bind(j.params)
        .bind(j.policy_id)
        .bind(j.idempotency_key)
        .bind(j.request_sha256)
        .bind(now_ms())
        .bind(j.priority.value())
        .fetch_optional(&self.db)
        .await?;
        if let Some(row) = inserted {
            return Ok((row, true));
        }
        // Only a key can conflict (ids are generated), so the key is there and stays there.
        let key = j.idempotency_key.unwrap_or_default();
        let row: JobRow = sql("SELECT * FROM jobs WHERE idempotency_key = ?")
            .bind(key)
            .fetch_one(&self.db)
            .await?;
        let digest: Option<String> = sql("SELECT request_sha256 FROM jobs WHERE id = ?")
            .bind(row.id)
            .scalar(&self.db)
            .await?;
        // Jobs queued before digests were stored match on their parameters.
        let same = match digest {
            Some(d) => d == j.request_sha256,
            None => row.params == j.params && row.kind == j.kind,
        };
        if !same {
            return Err(StoreError::KeyReused {
                key: key.to_owned(),
            });
        }
        Ok((row, false))
    }

    /// Ends running jobs whose lease ran out after their last allowed attempt, and without
    /// progress since it was claimed: `failed` with the reason (or `cancelled`, if that was
    /// asked). Returns them, for their subscribers.
    pub async fn reap_expired(&self, terms: &LeaseTerms) -> Result<Vec<JobRow>> {
        sql(format!(
            "UPDATE jobs SET
                 status = CASE WHEN cancel_requested THEN 'cancelled' ELSE 'failed' END,
                 error = CASE WHEN cancel_requested THEN 'cancelled'
                     ELSE 'gave up after ' || attempts || ' attempts: ' ||
                          COALESCE(last_error, 'each worker stopped renewing its lease') END,
                 finished_ms = {NOW_MS}
             WHERE status = 'running' AND lease_until_ms < {NOW_MS} AND attempts >= ?
                 AND progress <= claim_progress
             RETURNING *"
        ))
        .bind(i64::from(terms.max_attempts))
        .fetch_all(&self.db)
        .await
    }

    /// Atomically takes the oldest job of the highest priority that is queued (and due), or
    /// running under a lease that ran out, for `owner`: one statement (its row locked and
    /// skipped by other claimers on PostgreSQL), so two workers never both get it. A claim
    /// spends an attempt, except a takeover of a job that progressed under its last claim: the
    /// worker that vanished was doing the job's work, not failing at it.
    pub async fn claim(&self, owner: &WorkerId, terms: &LeaseTerms) -> Result<Option<JobRow>> {
        sql(format!(
            "UPDATE jobs SET status = 'running',
                 attempts = attempts +
                     CASE WHEN status = 'running' AND progress > claim_progress THEN 0 ELSE 1 END,
                 claim_progress = progress,
                 started_ms = COALESCE(started_ms, {NOW_MS}), heartbeat_ms = {NOW_MS},
                 lease_owner = ?, lease_until_ms = {NOW_MS} + ?
             WHERE id = (SELECT id FROM jobs
                         WHERE (status = 'queued' AND NOT cancel_requested AND run_after_ms <= {NOW_MS})
                            OR (status = 'running' AND lease_until_ms < {NOW_MS}
                                AND (attempts < ? OR progress > claim_progress))
                         ORDER BY priority DESC, id LIMIT 1 {SKIP_LOCKED})
             RETURNING *"
        ))
        .bind(owner.as_str())
        .bind(terms.duration_ms())
        .bind(i64::from(terms.max_attempts))
        .fetch_optional(&self.db)
        .await
    }

    /// Extends the lease (the heartbeat); returns whether cancellation was requested.
    pub async fn renew(&self, lease: &Lease, terms: &LeaseTerms) -> Result<bool> {
        let cancel: Option<bool> = sql(format!(
            "UPDATE jobs SET lease_until_ms = {NOW_MS} + ?, heartbeat_ms = {NOW_MS}
             WHERE id = ? AND lease_owner = ? AND status = 'running' RETURNING cancel_requested"
        ))
        .bind(terms.duration_ms())
        .bind(lease.job_id)
        .bind(lease.owner.as_str())
        .scalar_optional(&self.db)
        .await?;
        cancel.ok_or(StoreError::LeaseLost {
            job_id: lease.job_id,
        })
    }

    /// Gives a running job back to the queue at once, not counting this attempt (the worker is
    /// stopping and the job checkpointed).
    pub async fn release(&self, lease: &Lease) -> Result<JobRow> {
        self.requeue(lease, Duration::ZERO, None).await
    }

    /// Puts a job that failed for a reason not its own (the database, the worker's thread) back
    /// in the queue, due after `delay`, without spending the attempt: infrastructure faults are
    /// retried, never counted.
    pub async fn retry_later(&self, lease: &Lease, delay: Duration, error: &str) -> Result<JobRow> {
        self.requeue(lease, delay, Some(error)).await
    }

    /// Back to the queue under the lease, due after `delay`, the attempt given back; `error`
    /// (if any) becomes its `last_error`.
    async fn requeue(&self, lease: &Lease, delay: Duration, error: Option<&str>) -> Result<JobRow> {
        sql(format!(
            "UPDATE jobs SET status = 'queued',
                 attempts = CASE WHEN attempts > 0 THEN attempts - 1 ELSE 0 END,
                 last_error = COALESCE(?1, last_error), run_after_ms = {NOW_MS} + ?2,
                 lease_owner = NULL, lease_until_ms = NULL
             WHERE id = ?3 AND lease_owner = ?4 AND status = 'running' RETURNING *"
        ))
        .bind(error)
        .bind(delay.as_millis().min(i64::MAX as u128) as i64)
        .bind(lease.job_id)
        .bind(lease.owner.as_str())
        .fetch_optional(&self.db)
        .await?
        .ok_or(StoreError::LeaseLost {
            job_id: lease.job_id,
        })
    }

    /// Records progress (and a heartbeat); returns whether cancellation was requested.
    pub async fn set_progress(&self, lease: &Lease, progress: f64, detail: &str) -> Result<bool> {
        let cancel: Option<bool> = sql(format!(
            "UPDATE jobs SET progress = ?, progress_detail = ?, heartbeat_ms = {NOW_MS}
             WHERE id = ? AND lease_owner = ? AND status = 'running' RETURNING cancel_requested"
        ))
        .bind(progress)
        .bind(detail)
        .bind(lease.job_id)
        .bind(lease.owner.as_str())
        .scalar_optional(&self.db)
        .await?;
        cancel.ok_or(StoreError::LeaseLost {
            job_id: lease.job_id,
        })
    }

    /// Ends a running job the lease holds: succeeded (progress 1), failed or cancelled. Its
    /// artefacts (checkpoints, kept for a resume that can no longer come) go with it.
    pub async fn finish_job(
        &self,
        lease: &Lease,
        status: JobStatus,
        result: Option<&str>,
        error: Option<&str>,
    ) -> Result<JobRow> {
        let mut tx = self.db.begin().await?;
        let finished = sql(format!(
            "UPDATE jobs SET status = ?1, result = ?2, error = ?3, finished_ms = {NOW_MS},
                 progress = CASE WHEN ?1 = 'succeeded' THEN 1.0 ELSE progress END
             WHERE id = ?4 AND lease_owner = ?5 AND status = 'running' RETURNING *"
        ))
        .bind(status.as_str())
        .bind(result)
        .bind(error)
        .bind(lease.job_id)
        .bind(lease.owner.as_str())
        .fetch_optional(&mut tx)
        .await?
        .ok_or(StoreError::LeaseLost {
            job_id: lease.job_id,
        })?;
        // A failed or cancelled job keeps its checkpoints: a retry resumes from them.
        if status == JobStatus::Succeeded {
            sql("DELETE FROM artefacts WHERE job_id = ?")
                .bind(lease.job_id)
                .execute(&mut tx)
                .await?;
        }
        tx.commit().await?;
        Ok(finished)
    }

    /// Puts a failed or cancelled job back in the queue with a fresh attempt budget, keeping
    /// everything it committed (episode chunks, checkpoints), so its next run resumes there.
    /// `Conflict` for a job in any other state.
    pub async fn retry_job(&self, id: i64) -> Result<JobRow> {
        let retried = sql(format!(
            "UPDATE jobs SET status = 'queued', attempts = 0, cancel_requested = (1 = 0),
                 error = NULL, last_error = NULL, finished_ms = NULL, run_after_ms = {NOW_MS},
                 lease_owner = NULL, lease_until_ms = NULL
             WHERE id = ? AND status IN ('failed', 'cancelled') RETURNING *"
        ))
        .bind(id)
        .fetch_optional(&self.db)
        .await?;
        match retried {
            Some(row) => Ok(row),
            None => match self.job(id).await? {
                None => Err(StoreError::NotFound(format!("no job {id}"))),
                Some(j) => Err(StoreError::Conflict(format!(
                    "job {id} is {}: only a failed or cancelled job can be retried",
                    j.status.as_str()
                ))),
            },
        }
    }

    /// Opens a transaction whose first statement proves the lease is still held (and
    /// refreshes the heartbeat): the row lock it takes lasts until commit, so nobody can claim
    /// the job between the check and the writes that follow it.
    pub(crate) async fn fenced(&self, lease: &Lease) -> Result<Tx> {
        let mut tx = self.db.begin().await?;
        let held = sql(format!(
            "UPDATE jobs SET heartbeat_ms = {NOW_MS}
             WHERE id = ? AND lease_owner = ? AND status = 'running'"
        ))
        .bind(lease.job_id)
        .bind(lease.owner.as_str())
        .execute(&mut tx)
        .await?;
        if held == 0 {
            tx.rollback().await?;
            return Err(StoreError::LeaseLost {
                job_id: lease.job_id,
            });
        }
        Ok(tx)
    }

    /// Asks a job to stop: a queued job is cancelled at once, a running one is flagged for its
    /// worker; a finished job is left as it is.
    pub async fn request_cancel(&self, id: i64) -> Result<JobRow> {
        sql("UPDATE jobs SET
                 cancel_requested = (status IN ('queued', 'running') OR cancel_requested),
                 finished_ms = CASE WHEN status = 'queued' THEN ? ELSE finished_ms END,
                 status = CASE WHEN status = 'queued' THEN 'cancelled' ELSE status END
             WHERE id = ? RETURNING *")
        .bind(now_ms())
        .bind(id)
        .fetch_optional(&self.db)
        .await?
        .ok_or_else(|| StoreError::NotFound(format!("no job {id}")))
    }

    pub async fn job(&self, id: i64) -> Result<Option<JobRow>> {
        sql("SELECT * FROM jobs WHERE id = ?")
            .bind(id)
            .fetch_optional(&self.db)
            .await
    }

    pub async fn count_jobs(&self, status: JobStatus) -> Result<i64> {
        sql("SELECT COUNT(*) FROM jobs WHERE status = ?")
            .bind(status.as_str())
            .scalar(&self.db)
            .await
    }

    /// The newest jobs first, before the cursor `before` (0: from the newest).
    pub async fn list_jobs(
        &self,
        before: i64,
        limit: i64,
        status: Option<JobStatus>,
    ) -> Result<Vec<JobRow>> {
        sql(
            "SELECT * FROM jobs WHERE (?1 = 0 OR id < ?1) AND (?2 IS NULL OR status = ?2)
             ORDER BY id DESC LIMIT ?3",
        )
        .bind(before)
        .bind(status.map(JobStatus::as_str))
        .bind(limit)
        .fetch_all(&self.db)
        .await
    }

    /// Replaces the job's artefact `name` (a checkpoint), fenced by its lease.
    pub async fn put_artefact(&self, lease: &Lease, name: &str, bytes: &[u8]) -> Result<()> {
        let mut tx = self.fenced(lease).await?;
        sql(format!(
            "INSERT INTO artefacts (job_id, name, bytes, updated_ms) VALUES (?, ?, ?, {NOW_MS})
             ON CONFLICT (job_id, name) DO UPDATE SET bytes = excluded.bytes,
                 updated_ms = excluded.updated_ms"
        ))
        .bind(lease.job_id)
        .bind(name)
        .bind(bytes)
        .execute(&mut tx)
        .await?;
        tx.commit().await
    }

    /// The job's artefact `name`, if it has one.
    pub async fn artefact(&self, job_id: i64, name: &str) -> Result<Option<Vec<u8>>> {
        sql("SELECT bytes FROM artefacts WHERE job_id = ? AND name = ?")
            .bind(job_id)
            .bind(name)
            .scalar_optional(&self.db)
            .await
    }
}
