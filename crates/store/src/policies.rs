//! Policies (with their ONNX bytes) and the aliases that name them.

use sqlx::FromRow;

use super::db::sql;
use super::{Result, Store, StoreError, now_ms};

#[derive(Clone, Debug, PartialEq, FromRow)]
pub struct PolicyRow {
    pub seq: i64,
    pub id: String,
    pub name: String,
    pub size_bytes: i64,
    pub stage: String,
    pub objective: Option<String>,
    pub parent_id: Option<String>,
    pub job_id: Option<i64>,
    /// JSON describing the model (observation spec, lineage, scenario).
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
    pub name: Option<String>,
}

/// What else a policy's deletion may delete.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Cascade {
    /// Nothing: a policy with evaluations is kept.
    None,
    /// Its evaluations and their episodes.
    Evaluations,
}

/// The fewest hex digits of an id that name a policy by prefix.
pub const MIN_ID_PREFIX: usize = 8;

/// How many of the policies an ambiguous reference matched are named in the answer.
pub const AMBIGUOUS_SHOWN: usize = 5;

/// What a policy reference named (see [`Store::resolve`]).
#[derive(Clone, Debug, PartialEq)]
pub enum Resolved {
    One(String),
    /// Several policies share the name or the id prefix: the newest few of them.
    Many {
        by: Match,
        ids: Vec<String>,
    },
    None,
}

/// Which kind of reference matched several policies.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Match {
    Name,
    Prefix,
}

impl Resolved {
    fn of(mut ids: Vec<String>, by: Match) -> Self {
        match ids.len() {
            0 => Resolved::None,
            1 => Resolved::One(ids.remove(0)),
            _ => {
                ids.truncate(AMBIGUOUS_SHOWN);
                Resolved::Many { by, ids }
            }
        }
    }
}

#[derive(Clone, Debug, PartialEq, FromRow)]
pub struct AliasRow {
    pub name: String,
    pub policy_id: String,
    pub updated_ms: i64,
}

const POLICY_COLUMNS: &str =
    "seq, id, name, size_bytes, stage, objective, parent_id, job_id, info, created_ms";

impl Store {
    /// Inserts a policy unless one with the same id exists; returns the stored row and whether
    /// it is new.
    pub async fn insert_policy(&self, p: &NewPolicy<'_>) -> Result<(PolicyRow, bool)> {
        let inserted = sql(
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
        .execute(&self.db)
        .await?;
        let row = self
            .policy(p.id)
            .await?
            .ok_or_else(|| StoreError::NotFound(format!("policy {} vanished", p.id)))?;
        Ok((row, inserted == 1))
    }

    pub async fn policy(&self, id: &str) -> Result<Option<PolicyRow>> {
        sql(format!(
            "SELECT {POLICY_COLUMNS} FROM policies WHERE id = ?"
        ))
        .bind(id)
        .fetch_optional(&self.db)
        .await
    }

    pub async fn policy_onnx(&self, id: &str) -> Result<Option<Vec<u8>>> {
        sql("SELECT onnx FROM policies WHERE id = ?")
            .bind(id)
            .scalar_optional(&self.db)
            .await
    }

    pub async fn list_policies(&self, q: &PolicyQuery) -> Result<Vec<PolicyRow>> {
        sql(format!(
            "SELECT {POLICY_COLUMNS} FROM policies WHERE seq > ?1
               AND (?2 IS NULL OR objective = ?2) AND (?3 IS NULL OR parent_id = ?3)
               AND (?4 IS NULL OR name = ?4)
             ORDER BY seq LIMIT ?5"
        ))
        .bind(q.after)
        .bind(&q.objective)
        .bind(&q.parent_id)
        .bind(&q.name)
        .bind(q.limit)
        .fetch_all(&self.db)
        .await
    }

    /// Deletes a policy, refusing while an unfinished job reads it or an alias names it, and
    /// while it has evaluations unless `cascade` says they go too.
    pub async fn delete_policy(&self, id: &str, cascade: Cascade) -> Result<()> {
        let mut tx = self.db.begin().await?;
        let jobs: i64 = sql(
            "SELECT COUNT(*) FROM jobs WHERE policy_id = ? AND status IN ('queued', 'running')",
        )
        .bind(id)
        .scalar(&mut tx)
        .await?;
        if jobs > 0 {
            return Err(StoreError::Conflict(format!(
                "policy {id} is used by {jobs} unfinished job(s); cancel them first"
            )));
        }
        let aliases: Vec<String> =
            sql("SELECT name FROM aliases WHERE policy_id = ? ORDER BY name")
                .bind(id)
                .scalars(&mut tx)
                .await?;
        if !aliases.is_empty() {
            return Err(StoreError::Conflict(format!(
                "policy {id} is the target of alias(es) {}; move them first",
                aliases.join(", ")
            )));
        }
        let (evaluations, episodes): (i64, i64) = sql(
            "SELECT COUNT(*), CAST(COALESCE(SUM(episodes_total), 0) AS BIGINT)
             FROM evaluations WHERE policy_id = ?",
        )
        .bind(id)
        .fetch_one(&mut tx)
        .await?;
        if evaluations > 0 && cascade == Cascade::None {
            return Err(StoreError::Conflict(format!(
                "policy {id} has {evaluations} evaluation(s) of {episodes} episodes in all, which \
                 would be deleted with it: ask again with ?cascade=evaluations"
            )));
        }
        // The evaluations and their episodes go with the policy (they describe a model that no
        // longer exists); jobs keep their history, their policy id cleared.
        for statement in [
            "DELETE FROM episodes WHERE evaluation_id IN (SELECT id FROM evaluations WHERE policy_id = ?)",
            "DELETE FROM evaluations WHERE policy_id = ?",
            "UPDATE jobs SET policy_id = NULL WHERE policy_id = ?",
        ] {
            sql(statement).bind(id).execute(&mut tx).await?;
        }
        let gone = sql("DELETE FROM policies WHERE id = ?")
            .bind(id)
            .execute(&mut tx)
            .await?;
        if gone == 0 {
            return Err(StoreError::NotFound(format!("no policy {id:?}")));
        }
        tx.commit().await
    }

    /// What `reference` names, tried in this order: a whole id, an alias, a policy's name, an id
    /// prefix of at least [`MIN_ID_PREFIX`] hex digits. The first step that matches decides; a
    /// name or a prefix that several policies share names none of them.
    pub async fn resolve(&self, reference: &str) -> Result<Resolved> {
        let exact: Option<String> = sql("SELECT id FROM policies WHERE id = ?1
             UNION ALL SELECT policy_id FROM aliases WHERE name = ?1 LIMIT 1")
        .bind(reference)
        .scalar_optional(&self.db)
        .await?;
        if let Some(id) = exact {
            return Ok(Resolved::One(id));
        }
        let named: Vec<String> =
            sql("SELECT id FROM policies WHERE name = ? ORDER BY seq DESC LIMIT ?")
                .bind(reference)
                .bind(AMBIGUOUS_SHOWN as i64 + 1)
                .scalars(&self.db)
                .await?;
        if !named.is_empty() {
            return Ok(Resolved::of(named, Match::Name));
        }
        let is_prefix = (MIN_ID_PREFIX..64).contains(&reference.len())
            && reference
                .bytes()
                .all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f'));
        if !is_prefix {
            return Ok(Resolved::None);
        }
        // Ids are lowercase hex, so the prefix holds no LIKE wildcard.
        let prefixed: Vec<String> =
            sql("SELECT id FROM policies WHERE id LIKE ? ORDER BY seq DESC LIMIT ?")
                .bind(format!("{reference}%"))
                .bind(AMBIGUOUS_SHOWN as i64 + 1)
                .scalars(&self.db)
                .await?;
        Ok(Resolved::of(prefixed, Match::Prefix))
    }

    pub async fn set_alias(&self, name: &str, policy_id: &str) -> Result<AliasRow> {
        if self.policy(policy_id).await?.is_none() {
            return Err(StoreError::NotFound(format!("no policy {policy_id:?}")));
        }
        sql("INSERT INTO aliases (name, policy_id, updated_ms) VALUES (?, ?, ?)
             ON CONFLICT (name) DO UPDATE SET policy_id = excluded.policy_id, updated_ms = excluded.updated_ms
             RETURNING name, policy_id, updated_ms")
        .bind(name)
        .bind(policy_id)
        .bind(now_ms())
        .fetch_one(&self.db)
        .await
    }

    pub async fn aliases(&self) -> Result<Vec<AliasRow>> {
        sql("SELECT name, policy_id, updated_ms FROM aliases ORDER BY name")
            .fetch_all(&self.db)
            .await
    }

    pub async fn alias(&self, name: &str) -> Result<Option<AliasRow>> {
        sql("SELECT name, policy_id, updated_ms FROM aliases WHERE name = ?")
            .bind(name)
            .fetch_optional(&self.db)
            .await
    }

    pub async fn delete_alias(&self, name: &str) -> Result<bool> {
        let removed = sql("DELETE FROM aliases WHERE name = ?")
            .bind(name)
            .execute(&self.db)
            .await?;
        Ok(removed == 1)
    }
}
