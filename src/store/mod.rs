//! Durable state in SQLite (WAL, busy timeout, embedded migrations): policies with their ONNX
//! bytes, aliases, the job queue, evaluations and their episodes. The only module that speaks SQL.
//!
//! The interface is narrow and typed — rows in, rows out, every multi-row write in one
//! transaction — so a Postgres backend can be put behind the same methods. JSON columns hold
//! values the caller already validated; this module stores and returns them as text.

use std::path::Path;
use std::str::FromStr;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use serde::Serialize;
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions};
use sqlx::{FromRow, Row};

use crate::sim::{EpisodeOutcome, Termination};

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("database: {0}")]
    Db(#[from] sqlx::Error),
    #[error("database migration: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    #[error("{0}")]
    NotFound(String),
    /// The change would break something that depends on the row.
    #[error("{0}")]
    Conflict(String),
}

type Result<T> = std::result::Result<T, StoreError>;

/// Milliseconds since the Unix epoch, the unit of every time column.
pub fn now_ms() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}

/// A policy as stored, without its bytes.
#[derive(Clone, Debug, PartialEq, FromRow, Serialize)]
pub struct PolicyRow {
    #[serde(skip)]
    pub seq: i64,
    pub id: String,
    pub name: String,
    pub size_bytes: i64,
    pub stage: String,
    pub objective: Option<String>,
    pub parent_id: Option<String>,
    pub job_id: Option<i64>,
    /// JSON describing the model (observation spec, lineage, scenario).
    #[serde(skip)]
    pub info: String,
    pub created_ms: i64,
}

/// A policy to insert; `id` must be the SHA-256 of `onnx`, checked by the caller's contract.
pub struct NewPolicy<'a> {
    pub id: &'a str,
    pub name: &'a str,
    pub onnx: &'a [u8],
    pub stage: &'a str,
    pub objective: Option<&'a str>,
    pub parent_id: Option<&'a str>,
    pub job_id: Option<i64>,
    pub info: &'a str,
}

/// Which policies to list: after a cursor (the last `seq` seen), at most `limit`.
#[derive(Clone, Debug, Default)]
pub struct PolicyQuery {
    pub after: i64,
    pub limit: i64,
    pub objective: Option<String>,
    pub parent_id: Option<String>,
}

#[derive(Clone, Debug, PartialEq, FromRow, Serialize)]
pub struct AliasRow {
    pub name: String,
    pub policy_id: String,
    pub updated_ms: i64,
}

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
}

#[derive(Clone, Debug, PartialEq, FromRow, Serialize)]
pub struct EvaluationRow {
    pub id: i64,
    pub policy_id: String,
    pub job_id: Option<i64>,
    /// JSON `EvalConfig`.
    #[serde(skip)]
    pub config: String,
    pub episodes_total: i64,
    pub episodes_done: i64,
    pub complete: bool,
    pub created_ms: i64,
}

const EVALUATION_COLUMNS: &str = "id, policy_id, job_id, config, episodes_total, complete, created_ms, \
     (SELECT COUNT(*) FROM episodes WHERE evaluation_id = evaluations.id) AS episodes_done";

const POLICY_COLUMNS: &str =
    "seq, id, name, size_bytes, stage, objective, parent_id, job_id, info, created_ms";

/// A job whose heartbeat is older than this is taken to have lost its worker.
pub const STALE_AFTER: Duration = Duration::from_secs(60);

fn termination_str(t: Termination) -> &'static str {
    match t {
        Termination::Goal => "goal",
        Termination::Collision => "collision",
        Termination::Timeout => "timeout",
    }
}

fn termination_from(s: &str) -> sqlx::Result<Termination> {
    Ok(match s {
        "goal" => Termination::Goal,
        "collision" => Termination::Collision,
        "timeout" => Termination::Timeout,
        _ => return Err(sqlx::Error::Decode(format!("outcome {s:?}").into())),
    })
}

async fn insert_episodes(
    tx: &mut sqlx::Transaction<'_, sqlx::Sqlite>,
    evaluation_id: i64,
    first_idx: i64,
    episodes: &[EpisodeOutcome],
) -> Result<()> {
    for (k, e) in episodes.iter().enumerate() {
        sqlx::query(
            "INSERT INTO episodes (evaluation_id, idx, seed, peds, steps, reward, progress_m, time_s,
                 velocity_mps, outcome, success) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
        )
        .bind(evaluation_id)
        .bind(first_idx + k as i64)
        // Seeds are u64; SQLite integers are i64: the cast keeps every bit both ways.
        .bind(e.seed as i64)
        .bind(e.peds as i64)
        .bind(e.steps as i64)
        .bind(e.reward)
        .bind(e.progress_m)
        .bind(e.time_s)
        .bind(e.velocity_mps)
        .bind(termination_str(e.outcome))
        .bind(e.success)
        .execute(&mut **tx)
        .await?;
    }
    Ok(())
}

#[derive(Clone, Debug)]
pub struct Store {
    pool: SqlitePool,
}

impl Store {
    /// Opens (creating if needed) the database file and applies the embedded migrations.
    pub async fn open(path: &Path) -> Result<Self> {
        let options = SqliteConnectOptions::new()
            .filename(path)
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .busy_timeout(Duration::from_secs(10))
            .foreign_keys(true);
        let pool = SqlitePoolOptions::new()
            .max_connections(8)
            .connect_with(options)
            .await?;
        sqlx::migrate!("./migrations").run(&pool).await?;
        Ok(Self { pool })
    }

    /// Waits for open connections and closes them (the WAL is checkpointed by the last one).
    pub async fn close(&self) {
        self.pool.close().await;
    }

    // ---- policies ----

    /// Inserts a policy unless one with the same id exists; returns the stored row and whether
    /// it is new.
    pub async fn insert_policy(&self, p: &NewPolicy<'_>) -> Result<(PolicyRow, bool)> {
        let done = sqlx::query(
            "INSERT INTO policies (id, name, onnx, size_bytes, stage, objective, parent_id, job_id, info, created_ms)
             VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?) ON CONFLICT (id) DO NOTHING",
        )
        .bind(p.id)
        .bind(p.name)
        .bind(p.onnx)
        .bind(p.onnx.len() as i64)
        .bind(p.stage)
        .bind(p.objective)
        .bind(p.parent_id)
        .bind(p.job_id)
        .bind(p.info)
        .bind(now_ms())
        .execute(&self.pool)
        .await?;
        let row = self
            .policy(p.id)
            .await?
            .ok_or_else(|| StoreError::NotFound(format!("policy {} vanished", p.id)))?;
        Ok((row, done.rows_affected() == 1))
    }

    pub async fn policy(&self, id: &str) -> Result<Option<PolicyRow>> {
        Ok(sqlx::query_as(&format!(
            "SELECT {POLICY_COLUMNS} FROM policies WHERE id = ?"
        ))
        .bind(id)
        .fetch_optional(&self.pool)
        .await?)
    }

    pub async fn policy_onnx(&self, id: &str) -> Result<Option<Vec<u8>>> {
        Ok(sqlx::query_scalar("SELECT onnx FROM policies WHERE id = ?")
            .bind(id)
            .fetch_optional(&self.pool)
            .await?)
    }

    pub async fn list_policies(&self, q: &PolicyQuery) -> Result<Vec<PolicyRow>> {
        Ok(sqlx::query_as(&format!(
            "SELECT {POLICY_COLUMNS} FROM policies WHERE seq > ?
               AND (? IS NULL OR objective = ?) AND (? IS NULL OR parent_id = ?)
             ORDER BY seq LIMIT ?"
        ))
        .bind(q.after)
        .bind(&q.objective)
        .bind(&q.objective)
        .bind(&q.parent_id)
        .bind(&q.parent_id)
        .bind(q.limit)
        .fetch_all(&self.pool)
        .await?)
    }

    /// Deletes a policy, refusing while an unfinished job reads it or an alias names it.
    pub async fn delete_policy(&self, id: &str) -> Result<()> {
        let mut tx = self.pool.begin().await?;
        let jobs: i64 = sqlx::query_scalar(
            "SELECT COUNT(*) FROM jobs WHERE policy_id = ? AND status IN ('queued', 'running')",
        )
        .bind(id)
        .fetch_one(&mut *tx)
        .await?;
        if jobs > 0 {
            return Err(StoreError::Conflict(format!(
                "policy {id} is used by {jobs} unfinished job(s); cancel them first"
            )));
        }
        let aliases: Vec<String> =
            sqlx::query_scalar("SELECT name FROM aliases WHERE policy_id = ? ORDER BY name")
                .bind(id)
                .fetch_all(&mut *tx)
                .await?;
        if !aliases.is_empty() {
            return Err(StoreError::Conflict(format!(
                "policy {id} is the target of alias(es) {}; move them first",
                aliases.join(", ")
            )));
        }
        // Evaluations and jobs keep their history; their policy id then names a deleted policy.
        sqlx::query("DELETE FROM episodes WHERE evaluation_id IN (SELECT id FROM evaluations WHERE policy_id = ?)")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        sqlx::query("DELETE FROM evaluations WHERE policy_id = ?")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        sqlx::query("UPDATE jobs SET policy_id = NULL WHERE policy_id = ?")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        let gone = sqlx::query("DELETE FROM policies WHERE id = ?")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        if gone.rows_affected() == 0 {
            return Err(StoreError::NotFound(format!("no policy {id:?}")));
        }
        tx.commit().await?;
        Ok(())
    }

    /// The policy id an id or an alias names.
    pub async fn resolve(&self, id_or_alias: &str) -> Result<Option<String>> {
        Ok(sqlx::query_scalar(
            "SELECT id FROM policies WHERE id = ?
             UNION ALL SELECT policy_id FROM aliases WHERE name = ? LIMIT 1",
        )
        .bind(id_or_alias)
        .bind(id_or_alias)
        .fetch_optional(&self.pool)
        .await?)
    }

    pub async fn set_alias(&self, name: &str, policy_id: &str) -> Result<AliasRow> {
        if self.policy(policy_id).await?.is_none() {
            return Err(StoreError::NotFound(format!("no policy {policy_id:?}")));
        }
        Ok(sqlx::query_as(
            "INSERT INTO aliases (name, policy_id, updated_ms) VALUES (?, ?, ?)
             ON CONFLICT (name) DO UPDATE SET policy_id = excluded.policy_id, updated_ms = excluded.updated_ms
             RETURNING name, policy_id, updated_ms",
        )
        .bind(name)
        .bind(policy_id)
        .bind(now_ms())
        .fetch_one(&self.pool)
        .await?)
    }

    pub async fn aliases(&self) -> Result<Vec<AliasRow>> {
        Ok(
            sqlx::query_as("SELECT name, policy_id, updated_ms FROM aliases ORDER BY name")
                .fetch_all(&self.pool)
                .await?,
        )
    }

    pub async fn delete_alias(&self, name: &str) -> Result<bool> {
        let r = sqlx::query("DELETE FROM aliases WHERE name = ?")
            .bind(name)
            .execute(&self.pool)
            .await?;
        Ok(r.rows_affected() == 1)
    }

    // ---- jobs ----

    /// Queues a job; with an idempotency key already used, returns that job instead (`false`).
    pub async fn enqueue(&self, j: &NewJob<'_>) -> Result<(JobRow, bool)> {
        if let Some(key) = j.idempotency_key {
            let existing: Option<JobRow> =
                sqlx::query_as("SELECT * FROM jobs WHERE idempotency_key = ?")
                    .bind(key)
                    .fetch_optional(&self.pool)
                    .await?;
            if let Some(row) = existing {
                return Ok((row, false));
            }
        }
        let row = sqlx::query_as(
            "INSERT INTO jobs (kind, params, policy_id, idempotency_key, created_ms)
             VALUES (?, ?, ?, ?, ?) RETURNING *",
        )
        .bind(j.kind)
        .bind(j.params)
        .bind(j.policy_id)
        .bind(j.idempotency_key)
        .bind(now_ms())
        .fetch_one(&self.pool)
        .await?;
        Ok((row, true))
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

    // ---- evaluations ----

    /// The evaluation a job writes, created on its first run and found again on a resume.
    pub async fn evaluation_for_job(
        &self,
        job_id: i64,
        policy_id: &str,
        config: &str,
        episodes_total: i64,
    ) -> Result<EvaluationRow> {
        sqlx::query(
            "INSERT INTO evaluations (policy_id, job_id, config, episodes_total, created_ms)
             VALUES (?, ?, ?, ?, ?) ON CONFLICT (job_id) DO NOTHING",
        )
        .bind(policy_id)
        .bind(job_id)
        .bind(config)
        .bind(episodes_total)
        .bind(now_ms())
        .execute(&self.pool)
        .await?;
        Ok(sqlx::query_as(&format!(
            "SELECT {EVALUATION_COLUMNS} FROM evaluations WHERE job_id = ?"
        ))
        .bind(job_id)
        .fetch_one(&self.pool)
        .await?)
    }

    /// Appends episodes `first_idx..` in one transaction: a chunk is stored whole or not at all.
    pub async fn append_episodes(
        &self,
        evaluation_id: i64,
        first_idx: i64,
        episodes: &[EpisodeOutcome],
    ) -> Result<()> {
        let mut tx = self.pool.begin().await?;
        insert_episodes(&mut tx, evaluation_id, first_idx, episodes).await?;
        tx.commit().await?;
        Ok(())
    }

    /// Stores finished evaluations — `(policy id, JSON config, episodes)` — all in one
    /// transaction (all of them or none), complete; returns their ids in order.
    pub async fn insert_evaluations(
        &self,
        evaluations: &[(&str, &str, &[EpisodeOutcome])],
    ) -> Result<Vec<i64>> {
        let mut tx = self.pool.begin().await?;
        let mut ids = Vec::with_capacity(evaluations.len());
        for (policy_id, config, episodes) in evaluations {
            let id: i64 = sqlx::query_scalar(
                "INSERT INTO evaluations (policy_id, config, episodes_total, complete, created_ms)
                 VALUES (?, ?, ?, 1, ?) RETURNING id",
            )
            .bind(policy_id)
            .bind(config)
            .bind(episodes.len() as i64)
            .bind(now_ms())
            .fetch_one(&mut *tx)
            .await?;
            insert_episodes(&mut tx, id, 0, episodes).await?;
            ids.push(id);
        }
        tx.commit().await?;
        Ok(ids)
    }

    pub async fn complete_evaluation(&self, id: i64) -> Result<()> {
        sqlx::query("UPDATE evaluations SET complete = 1 WHERE id = ?")
            .bind(id)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    pub async fn evaluation(&self, id: i64) -> Result<Option<EvaluationRow>> {
        Ok(sqlx::query_as(&format!(
            "SELECT {EVALUATION_COLUMNS} FROM evaluations WHERE id = ?"
        ))
        .bind(id)
        .fetch_optional(&self.pool)
        .await?)
    }

    /// Evaluations, newest first, optionally of one policy.
    pub async fn list_evaluations(&self, policy_id: Option<&str>) -> Result<Vec<EvaluationRow>> {
        Ok(sqlx::query_as(&format!(
            "SELECT {EVALUATION_COLUMNS} FROM evaluations WHERE (? IS NULL OR policy_id = ?) ORDER BY id DESC"
        ))
        .bind(policy_id)
        .bind(policy_id)
        .fetch_all(&self.pool)
        .await?)
    }

    /// An evaluation's episodes in index order.
    pub async fn episodes(&self, evaluation_id: i64) -> Result<Vec<EpisodeOutcome>> {
        let rows = sqlx::query(
            "SELECT seed, peds, steps, reward, progress_m, time_s, velocity_mps, outcome, success
             FROM episodes WHERE evaluation_id = ? ORDER BY idx",
        )
        .bind(evaluation_id)
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|r| {
                let seed: i64 = r.try_get("seed")?;
                let peds: i64 = r.try_get("peds")?;
                let steps: i64 = r.try_get("steps")?;
                let outcome: String = r.try_get("outcome")?;
                Ok(EpisodeOutcome {
                    seed: seed as u64,
                    peds: peds as u32,
                    steps: steps as u32,
                    reward: r.try_get("reward")?,
                    progress_m: r.try_get("progress_m")?,
                    time_s: r.try_get("time_s")?,
                    velocity_mps: r.try_get("velocity_mps")?,
                    outcome: termination_from(&outcome)?,
                    success: r.try_get("success")?,
                })
            })
            .collect::<sqlx::Result<_>>()
            .map_err(StoreError::from)
    }
}
