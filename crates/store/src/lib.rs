//! Durable state in SQLite (WAL, busy timeout, embedded migrations): policies with their ONNX
//! bytes, aliases, the job queue, evaluations and their episodes. The only module that speaks SQL.
//!
//! The interface is narrow and typed — rows in, rows out, every multi-row write in one
//! transaction — so a Postgres backend can be put behind the same methods. JSON columns hold
//! values the caller already validated; this module stores and returns them as text.

mod changes;
mod evaluations;
mod jobs;
mod policies;

use std::path::Path;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions};

pub use changes::{Change, ChangeKind};
pub use evaluations::{ChunkClaim, ChunkLease, EvaluationRow};
pub use jobs::{JobRow, JobStatus, Lease, LeaseTerms, NewJob, WorkerId};
pub use policies::{AliasRow, NewPolicy, PolicyQuery, PolicyRow};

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
    /// An idempotency key already names a job queued for a different request.
    #[error("idempotency key {key:?} was used for a different request")]
    KeyReused { key: String },
    /// A write of a running job by a worker that no longer holds its lease: another worker
    /// claimed it, or it was finished. The write was refused and nothing changed.
    #[error("job {job_id}: this worker no longer holds its lease")]
    LeaseLost { job_id: i64 },
    /// As [`StoreError::LeaseLost`], for one chunk of an evaluation.
    #[error(
        "evaluation {evaluation_id}, chunk at episode {first_idx}: this worker no longer holds it"
    )]
    ChunkLost { evaluation_id: i64, first_idx: i64 },
}

impl StoreError {
    /// A unique, foreign-key or check constraint refused the write: the caller's change
    /// conflicts with what is stored (the driver's text names tables and columns).
    pub fn is_constraint_violation(&self) -> bool {
        matches!(self, StoreError::Db(sqlx::Error::Database(db))
            if db.is_unique_violation() || db.is_foreign_key_violation() || db.is_check_violation())
    }
}

type Result<T> = std::result::Result<T, StoreError>;

/// Milliseconds since the Unix epoch, the unit of every time column.
pub fn now_ms() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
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
        sqlx::migrate!("../../migrations").run(&pool).await?;
        Ok(Self { pool })
    }

    /// Waits for open connections and closes them (the WAL is checkpointed by the last one).
    pub async fn close(&self) {
        self.pool.close().await;
    }
}

#[cfg(test)]
mod tests;
