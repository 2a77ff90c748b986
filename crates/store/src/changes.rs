//! The change feed's table: what changed, in order, for processes that did not make the change.

use std::time::Duration;

use sqlx::FromRow;

use super::jobs::DB_NOW_MS;
use super::{Result, Store};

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

impl Store {
    /// The newest change's `rev` (0 when there is none): where a new feed starts.
    pub async fn latest_change(&self) -> Result<i64> {
        Ok(
            sqlx::query_scalar("SELECT COALESCE(MAX(rev), 0) FROM changes")
                .fetch_one(&self.pool)
                .await?,
        )
    }

    /// Up to `limit` changes after `rev`, oldest first. Rows of an unknown kind (written by a
    /// newer version) are skipped, their `rev` still counted.
    pub async fn changes_since(&self, rev: i64, limit: i64) -> Result<Vec<Change>> {
        let rows: Vec<ChangeRow> =
            sqlx::query_as("SELECT rev, kind, key FROM changes WHERE rev > ? ORDER BY rev LIMIT ?")
                .bind(rev)
                .bind(limit)
                .fetch_all(&self.pool)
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
        Ok(sqlx::query(&format!(
            "DELETE FROM changes WHERE at_ms < {DB_NOW_MS} - ?"
        ))
        .bind(age.as_millis().min(i64::MAX as u128) as i64)
        .execute(&self.pool)
        .await?
        .rows_affected())
    }
}
