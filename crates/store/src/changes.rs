//! The change feed's table: what changed, in order, for processes that did not make the change.
//! On PostgreSQL each recorded change is also announced on the channel [`CHANNEL`] (`NOTIFY`, sent
//! at commit), so a follower wakes when there is something to read instead of on its next poll.

use std::time::Duration;

use sqlx::FromRow;
use sqlx::postgres::PgListener;

use super::db::{Db, NOW_MS, sql};
use super::{Result, Store};

/// The PostgreSQL channel the change triggers notify; the payload is the change's `rev`.
pub const CHANNEL: &str = "cptrl_changes";

/// What a change is about.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ChangeKind {
    /// A job was queued or changed state or progress; the key is its id.
    Job(i64),
    /// A policy was deleted; the key is its id.
    PolicyDeleted(String),
    /// An alias was set, moved or removed; the key is its name.
    Alias(String),
}

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Change {
    /// Its place in the order of changes (increasing).
    pub rev: i64,
    pub kind: ChangeKind,
}

#[derive(FromRow)]
struct ChangeRow {
    rev: i64,
    kind: String,
    key: String,
}

/// What a change feed waits on between reads: a PostgreSQL `LISTEN` on [`CHANNEL`], or (on
/// SQLite, which has no notifications between processes) the poll interval alone.
pub struct ChangeSignal {
    listener: Option<PgListener>,
}

impl ChangeSignal {
    /// A signal that announces nothing: the feed polls.
    pub fn polling() -> Self {
        Self { listener: None }
    }

    /// Returns when a change was announced or `up_to` passed, whichever is first. A lost
    /// listening connection is reconnected by sqlx; meanwhile this degrades to polling.
    pub async fn wait(&mut self, up_to: Duration) {
        match &mut self.listener {
            Some(l) => {
                let _ = tokio::time::timeout(up_to, l.recv()).await;
            }
            None => tokio::time::sleep(up_to).await,
        }
    }

    /// Whether changes are announced (PostgreSQL) rather than only polled for.
    pub fn is_notified(&self) -> bool {
        self.listener.is_some()
    }
}

impl Store {
    /// A signal for a change feed to wait on between reads.
    pub async fn change_signal(&self) -> Result<ChangeSignal> {
        let listener = match &self.db {
            Db::Sqlite(_) => None,
            Db::Postgres(pool) => {
                let mut l = PgListener::connect_with(pool).await?;
                l.listen(CHANNEL).await?;
                Some(l)
            }
        };
        Ok(ChangeSignal { listener })
    }

    /// The newest change's `rev` (0 when there is none): where a new feed starts.
    pub async fn latest_change(&self) -> Result<i64> {
        sql("SELECT COALESCE(MAX(rev), 0) FROM changes")
            .scalar(&self.db)
            .await
    }

    /// Up to `limit` changes after `rev`, oldest first. Rows of an unknown kind (written by a
    /// newer version) are skipped, their `rev` still counted.
    pub async fn changes_since(&self, rev: i64, limit: i64) -> Result<Vec<Change>> {
        let rows: Vec<ChangeRow> =
            sql("SELECT rev, kind, key FROM changes WHERE rev > ? ORDER BY rev LIMIT ?")
                .bind(rev)
                .bind(limit)
                .fetch_all(&self.db)
                .await?;
        Ok(rows
            .into_iter()
            .filter_map(|r| {
                let kind = match r.kind.as_str() {
                    "job" => ChangeKind::Job(r.key.parse().ok()?),
                    "policy_deleted" => ChangeKind::PolicyDeleted(r.key),
                    "alias" => ChangeKind::Alias(r.key),
                    _ => return None,
                };
                Some(Change { rev: r.rev, kind })
            })
            .collect())
    }

    /// Deletes changes older than `age` (by the database's clock); returns how many.
    pub async fn prune_changes(&self, age: Duration) -> Result<u64> {
        sql(format!("DELETE FROM changes WHERE at_ms < {NOW_MS} - ?"))
            .bind(age.as_millis().min(i64::MAX as u128) as i64)
            .execute(&self.db)
            .await
    }
}
