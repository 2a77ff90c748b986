//! The job queue's table: enqueue, atomic claim, progress and heartbeat, finish, cancel.

use std::str::FromStr;
use std::time::Duration;

use serde::Serialize;
use sqlx::{FromRow, Row};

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
}

impl<'r> FromRow<'r, sqlx::sqlite::SqliteRow> for JobRow {
    fn from_row(r: &'r sqlx::sqlite::SqliteRow) -> sqlx::Result<Self> {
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
        })
    }
}

pub struct NewJob<'a> {
    pub kind: &'a str,
    pub params: &'a str,
    pub policy_id: Option<&'a str>,
    pub idempotency_key: Option<&'a str>,
    /// SHA-256 (hex) of the request, compared when the key is seen again.
    pub request_sha256: &'a str,
}

/// A job whose heartbeat is older than this is taken to have lost its worker.
pub const STALE_AFTER: Duration = Duration::from_secs(60);

impl Store {
    /// Queues a job; with an idempotency key already used for the same request (the same
    /// `request_sha256`), returns that job instead (`false`), and with one used for another
    /// request refuses with [`StoreError::KeyReused`]. One statement decides, so concurrent
    /// submissions with one key make exactly one job.
    pub async fn enqueue(&self, j: &NewJob<'_>) -> Result<(JobRow, bool)> {
        let inserted: Option<JobRow> = sqlx::query_as(
            "INSERT INTO jobs (kind, params, policy_id, idempotency_key, request_sha256, created_ms)
             VALUES (?, ?, ?, ?, ?, ?)
             ON CONFLICT (idempotency_key) DO NOTHING RETURNING *",
        )
        .bind(j.kind)
        .bind(j.params)
        .bind(j.policy_id)
        .bind(j.idempotency_key)
        .bind(j.request_sha256)
        .bind(now_ms())
        .fetch_optional(&self.pool)
        .await?;
        if let Some(row) = inserted {
            return Ok((row, true));
        }
        // Only a key can conflict (ids are generated), so the key is there and stays there.
        let key = j.idempotency_key.unwrap_or_default();
        let (row, digest): (JobRow, Option<String>) = {
            let r = sqlx::query("SELECT * FROM jobs WHERE idempotency_key = ?")
                .bind(key)
                .fetch_one(&self.pool)
                .await?;
            (JobRow::from_row(&r)?, r.try_get("request_sha256")?)
        };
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

    /// Atomically takes the oldest queued job — or a running one whose heartbeat went stale —
    /// and marks it running.
    pub async fn claim(&self) -> Result<Option<JobRow>> {
        let now = now_ms();
        let stale = now - STALE_AFTER.as_millis() as i64;
        Ok(sqlx::query_as(
            "UPDATE jobs SET status = 'running', attempts = attempts + 1, started_ms = COALESCE(started_ms, ?),
                 heartbeat_ms = ?
             WHERE id = (SELECT id FROM jobs
                         WHERE (status = 'queued' AND cancel_requested = 0)
                            OR (status = 'running' AND heartbeat_ms < ?)
                         ORDER BY id LIMIT 1)
             RETURNING *",
        )
        .bind(now)
        .bind(now)
        .bind(stale)
        .fetch_optional(&self.pool)
        .await?)
    }

    /// Puts jobs found running back in the queue: called at start-up, when no worker of this
    /// database can still be alive. Returns how many.
    pub async fn requeue_running(&self) -> Result<u64> {
        Ok(
            sqlx::query("UPDATE jobs SET status = 'queued' WHERE status = 'running'")
                .execute(&self.pool)
                .await?
                .rows_affected(),
        )
    }

    /// Gives a running job back to the queue (the server is stopping; the job checkpointed).
    pub async fn requeue(&self, id: i64) -> Result<()> {
        sqlx::query("UPDATE jobs SET status = 'queued' WHERE id = ? AND status = 'running'")
            .bind(id)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// Records progress and a heartbeat; returns whether cancellation was requested.
    pub async fn set_progress(&self, id: i64, progress: f64, detail: &str) -> Result<bool> {
        let cancel: Option<bool> = sqlx::query_scalar(
            "UPDATE jobs SET progress = ?, progress_detail = ?, heartbeat_ms = ?
             WHERE id = ? RETURNING cancel_requested",
        )
        .bind(progress)
        .bind(detail)
        .bind(now_ms())
        .bind(id)
        .fetch_optional(&self.pool)
        .await?;
        Ok(cancel.unwrap_or(true))
    }

    pub async fn finish_job(
        &self,
        id: i64,
        status: JobStatus,
        result: Option<&str>,
        error: Option<&str>,
    ) -> Result<JobRow> {
        sqlx::query_as(
            "UPDATE jobs SET status = ?, result = ?, error = ?, finished_ms = ?,
                 progress = CASE WHEN ? = 'succeeded' THEN 1.0 ELSE progress END
             WHERE id = ? RETURNING *",
        )
        .bind(status.as_str())
        .bind(result)
        .bind(error)
        .bind(now_ms())
        .bind(status.as_str())
        .bind(id)
        .fetch_optional(&self.pool)
        .await?
        .ok_or_else(|| StoreError::NotFound(format!("no job {id}")))
    }

    /// Asks a job to stop: a queued job is cancelled at once, a running one is flagged for its
    /// worker; a finished job is left as it is.
    pub async fn request_cancel(&self, id: i64) -> Result<JobRow> {
        let now = now_ms();
        sqlx::query_as(
            "UPDATE jobs SET cancel_requested = CASE WHEN status IN ('queued', 'running') THEN 1 ELSE cancel_requested END,
                 finished_ms = CASE WHEN status = 'queued' THEN ? ELSE finished_ms END,
                 status = CASE WHEN status = 'queued' THEN 'cancelled' ELSE status END
             WHERE id = ? RETURNING *",
        )
        .bind(now)
        .bind(id)
        .fetch_optional(&self.pool)
        .await?
        .ok_or_else(|| StoreError::NotFound(format!("no job {id}")))
    }

    pub async fn job(&self, id: i64) -> Result<Option<JobRow>> {
        Ok(sqlx::query_as("SELECT * FROM jobs WHERE id = ?")
            .bind(id)
            .fetch_optional(&self.pool)
            .await?)
    }

    pub async fn count_jobs(&self, status: JobStatus) -> Result<i64> {
        Ok(
            sqlx::query_scalar("SELECT COUNT(*) FROM jobs WHERE status = ?")
                .bind(status.as_str())
                .fetch_one(&self.pool)
                .await?,
        )
    }

    /// The newest jobs first, before the cursor `before` (0: from the newest).
    pub async fn list_jobs(
        &self,
        before: i64,
        limit: i64,
        status: Option<JobStatus>,
    ) -> Result<Vec<JobRow>> {
        Ok(sqlx::query_as(
            "SELECT * FROM jobs WHERE (? = 0 OR id < ?) AND (? IS NULL OR status = ?)
             ORDER BY id DESC LIMIT ?",
        )
        .bind(before)
        .bind(before)
        .bind(status.map(JobStatus::as_str))
        .bind(status.map(JobStatus::as_str))
        .bind(limit)
        .fetch_all(&self.pool)
        .await?)
    }
}
