//! Durable state in SQLite (WAL, busy timeout) or PostgreSQL, with each backend's migrations
//! embedded: policies with their ONNX bytes, aliases, the job queue with its leases, evaluations
//! and their episodes, job artefacts and the change feed. The only module that speaks SQL.
//!
//! The interface is narrow and typed — rows in, rows out, every multi-row write in one
//! transaction — and the same on both backends: statements are written once and spelled per
//! dialect by [`db`]. JSON columns hold values the caller already validated; this module stores
//! and returns them as text.

mod changes;
mod db;
mod evaluations;
mod jobs;
mod policies;
#[cfg(any(test, feature = "testing"))]
pub mod testing;

use std::path::Path;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use sqlx::postgres::PgPoolOptions;
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions};

pub use changes::{Change, ChangeKind, ChangeSignal};
use db::Db;
pub use db::Location;
pub use evaluations::{ChunkClaim, ChunkLease, EvaluationRow};
pub use jobs::{JobRow, JobStatus, Lease, LeaseTerms, NewJob, Priority, WorkerId};
pub use policies::{
    AMBIGUOUS_SHOWN, AliasRow, Cascade, MIN_ID_PREFIX, Match, NewPolicy, PolicyQuery, PolicyRow,
    Resolved,
};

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

/// Connections per process: the API's handlers, the workers and the change feed share them.
const POOL_CONNECTIONS: u32 = 8;

#[derive(Clone, Debug)]
pub struct Store {
    db: Db,
}

/// The connection pool's state: what a leak would show as a climb.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PoolStats {
    /// Connections open, in use or idle.
    pub open: u32,
    pub idle: usize,
}

impl Store {
    pub fn pool_stats(&self) -> PoolStats {
        let (open, idle) = match &self.db {
            Db::Sqlite(p) => (p.size(), p.num_idle()),
            Db::Postgres(p) => (p.size(), p.num_idle()),
        };
        PoolStats { open, idle }
    }

    /// Opens (creating if needed) the SQLite file and applies the embedded migrations.
    pub async fn open(path: &Path) -> Result<Self> {
        Self::connect(&Location::Sqlite(path.to_owned())).await
    }

    /// Opens the database `at` — a SQLite file (created if needed) or a PostgreSQL server —
    /// and applies that backend's embedded migrations (concurrent processes apply them once:
    /// sqlx holds the database's lock while it migrates).
    pub async fn connect(at: &Location) -> Result<Self> {
        let db = match at {
            Location::Sqlite(path) => {
                let options = SqliteConnectOptions::new()
                    .filename(path)
                    .create_if_missing(true)
                    .journal_mode(SqliteJournalMode::Wal)
                    .busy_timeout(Duration::from_secs(10))
                    .foreign_keys(true);
                let pool = SqlitePoolOptions::new()
                    .max_connections(POOL_CONNECTIONS)
                    .connect_with(options)
                    .await?;
                sqlx::migrate!("../../migrations/sqlite").run(&pool).await?;
                Db::Sqlite(pool)
            }
            Location::Postgres(url) => {
                let pool = PgPoolOptions::new()
                    .max_connections(POOL_CONNECTIONS)
                    .acquire_timeout(Duration::from_secs(10))
                    .connect(url)
                    .await?;
                sqlx::migrate!("../../migrations/postgres")
                    .run(&pool)
                    .await?;
                Db::Postgres(pool)
            }
        };
        Ok(Self { db })
    }

    /// `sqlite` or `postgres`.
    pub fn backend(&self) -> &'static str {
        match self.db {
            Db::Sqlite(_) => "sqlite",
            Db::Postgres(_) => "postgres",
        }
    }

    /// Whether the database answers a query.
    pub async fn ping(&self) -> Result<()> {
        db::sql("SELECT 1").scalar::<i32>(&self.db).await.map(drop)
    }

    /// Waits for open connections and closes them (SQLite's WAL is checkpointed by the last).
    pub async fn close(&self) {
        self.db.close().await;
    }
}

#[cfg(test)]
mod tests;
