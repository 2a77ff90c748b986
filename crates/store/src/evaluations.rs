//! Evaluations and their episodes: chunked appends for running jobs (fenced by their lease),
//! whole inserts for finished experiments, and reads in index order. Episodes go in with
//! multi-row inserts.

use sqlx::FromRow;

use super::db::{NOW_MS, SKIP_LOCKED_C, Tx, sql, values_placeholders};
use super::{Lease, LeaseTerms, Result, Store, StoreError, WorkerId, now_ms};
use cptrl_sim::{EpisodeOutcome, Termination};

#[derive(Clone, Debug, PartialEq, FromRow)]
pub struct EvaluationRow {
    pub id: i64,
    pub policy_id: String,
    pub job_id: Option<i64>,
    /// JSON `EvalConfig`.
    pub config: String,
    pub episodes_total: i64,
    pub episodes_done: i64,
    pub complete: bool,
    pub created_ms: i64,
}

const EVALUATION_COLUMNS: &str = "id, policy_id, job_id, config, episodes_total, complete, created_ms, \
     (SELECT COUNT(*) FROM episodes WHERE evaluation_id = evaluations.id) AS episodes_done";

fn termination_str(t: Termination) -> &'static str {
    match t {
        Termination::Goal => "goal",
        Termination::Collision => "collision",
        Termination::Timeout => "timeout",
    }
}

fn termination_from(s: &str) -> Result<Termination> {
    Ok(match s {
        "goal" => Termination::Goal,
        "collision" => Termination::Collision,
        "timeout" => Termination::Timeout,
        _ => {
            return Err(StoreError::Db(sqlx::Error::Decode(
                format!("outcome {s:?}").into(),
            )));
        }
    })
}

/// An `episodes` row as stored: integers are i64 in SQL, so seeds are cast bit for bit.
#[derive(FromRow)]
struct EpisodeRow {
    seed: i64,
    peds: i64,
    steps: i64,
    reward: f64,
    progress_m: f64,
    time_s: f64,
    velocity_mps: f64,
    outcome: String,
    success: bool,
}

impl EpisodeRow {
    fn outcome(self) -> Result<EpisodeOutcome> {
        Ok(EpisodeOutcome {
            seed: self.seed as u64,
            peds: self.peds as u32,
            steps: self.steps as u32,
            reward: self.reward,
            progress_m: self.progress_m,
            time_s: self.time_s,
            velocity_mps: self.velocity_mps,
            outcome: termination_from(&self.outcome)?,
            success: self.success,
        })
    }
}

/// Rows per multi-row `INSERT`: 11 parameters each, well under SQLite's 32,766 (and
/// PostgreSQL's 65,535) bound parameters per statement.
const ROWS_PER_INSERT: usize = 512;

/// Inserts episodes `first_idx..` with one multi-row statement per [`ROWS_PER_INSERT`].
async fn insert_episodes(
    tx: &mut Tx,
    evaluation_id: i64,
    first_idx: i64,
    episodes: &[EpisodeOutcome],
) -> Result<()> {
    for (c, chunk) in episodes.chunks(ROWS_PER_INSERT).enumerate() {
        let base = first_idx + (c * ROWS_PER_INSERT) as i64;
        let mut q = sql(format!(
            "INSERT INTO episodes (evaluation_id, idx, seed, peds, steps, reward, progress_m, time_s,
                 velocity_mps, outcome, success) {}",
            values_placeholders(chunk.len(), 11)
        ));
        for (k, e) in chunk.iter().enumerate() {
            q = q
                .bind(evaluation_id)
                .bind(base + k as i64)
                // Seeds are u64; SQL integers are i64: the cast keeps every bit both ways.
                .bind(e.seed as i64)
                .bind(i64::from(e.peds))
                .bind(i64::from(e.steps))
                .bind(e.reward)
                .bind(e.progress_m)
                .bind(e.time_s)
                .bind(e.velocity_mps)
                .bind(termination_str(e.outcome))
                .bind(e.success);
        }
        q.execute(&mut *tx).await?;
    }
    Ok(())
}

impl Store {
    /// The evaluation a job writes, created on its first run and found again on a resume.
    pub async fn evaluation_for_job(
        &self,
        job_id: i64,
        policy_id: &str,
        config: &str,
        episodes_total: i64,
    ) -> Result<EvaluationRow> {
        sql(
            "INSERT INTO evaluations (policy_id, job_id, config, episodes_total, created_ms)
             VALUES (?, ?, ?, ?, ?) ON CONFLICT (job_id) DO NOTHING",
        )
        .bind(policy_id)
        .bind(job_id)
        .bind(config)
        .bind(episodes_total)
        .bind(now_ms())
        .execute(&self.db)
        .await?;
        sql(format!(
            "SELECT {EVALUATION_COLUMNS} FROM evaluations WHERE job_id = ?"
        ))
        .bind(job_id)
        .fetch_one(&self.db)
        .await
    }

    /// Appends episodes `first_idx..` in one transaction fenced by the job's lease: a chunk is
    /// stored whole or not at all, and never by a worker that lost the job.
    pub async fn append_episodes(
        &self,
        lease: &Lease,
        evaluation_id: i64,
        first_idx: i64,
        episodes: &[EpisodeOutcome],
    ) -> Result<()> {
        let mut tx = self.fenced(lease).await?;
        insert_episodes(&mut tx, evaluation_id, first_idx, episodes).await?;
        tx.commit().await
    }

    /// Stores finished evaluations — `(policy id, JSON config, episodes)` — all in one
    /// transaction (all of them or none), complete; returns their ids in order. A job's write
    /// brings its lease and is refused without it.
    pub async fn insert_evaluations(
        &self,
        lease: Option<&Lease>,
        evaluations: &[(&str, &str, &[EpisodeOutcome])],
    ) -> Result<Vec<i64>> {
        let mut tx = match lease {
            Some(l) => self.fenced(l).await?,
            None => self.db.begin().await?,
        };
        let mut ids = Vec::with_capacity(evaluations.len());
        for (policy_id, config, episodes) in evaluations {
            let id: i64 = sql(
                "INSERT INTO evaluations (policy_id, config, episodes_total, complete, created_ms)
                 VALUES (?, ?, ?, TRUE, ?) RETURNING id",
            )
            .bind(*policy_id)
            .bind(*config)
            .bind(episodes.len() as i64)
            .bind(now_ms())
            .scalar(&mut tx)
            .await?;
            insert_episodes(&mut tx, id, 0, episodes).await?;
            ids.push(id);
        }
        tx.commit().await?;
        Ok(ids)
    }

    /// Marks a job's evaluation complete, fenced by the job's lease.
    pub async fn complete_evaluation(&self, lease: &Lease, id: i64) -> Result<()> {
        let mut tx = self.fenced(lease).await?;
        sql("UPDATE evaluations SET complete = TRUE WHERE id = ?")
            .bind(id)
            .execute(&mut tx)
            .await?;
        tx.commit().await
    }

    pub async fn evaluation(&self, id: i64) -> Result<Option<EvaluationRow>> {
        sql(format!(
            "SELECT {EVALUATION_COLUMNS} FROM evaluations WHERE id = ?"
        ))
        .bind(id)
        .fetch_optional(&self.db)
        .await
    }

    /// Evaluations, newest first, optionally of one policy.
    /// Evaluations newest first, of one policy or all: those with ids below `before` (0: from the
    /// newest), at most `limit`.
    pub async fn list_evaluations(
        &self,
        policy_id: Option<&str>,
        before: i64,
        limit: i64,
    ) -> Result<Vec<EvaluationRow>> {
        sql(format!(
            "SELECT {EVALUATION_COLUMNS} FROM evaluations
             WHERE (?1 IS NULL OR policy_id = ?1) AND (?2 = 0 OR id < ?2)
             ORDER BY id DESC LIMIT ?3"
        ))
        .bind(policy_id)
        .bind(before)
        .bind(limit)
        .fetch_all(&self.db)
        .await
    }

    /// An evaluation's episodes in index order.
    pub async fn episodes(&self, evaluation_id: i64) -> Result<Vec<EpisodeOutcome>> {
        let rows: Vec<EpisodeRow> = sql(
            "SELECT seed, peds, steps, reward, progress_m, time_s, velocity_mps, outcome, success
             FROM episodes WHERE evaluation_id = ? ORDER BY idx",
        )
        .bind(evaluation_id)
        .fetch_all(&self.db)
        .await?;
        rows.into_iter().map(EpisodeRow::outcome).collect()
    }
}

/// A chunk of an evaluation claimed by a worker: episodes `first_idx..first_idx + episodes`,
/// with what it takes to run them (the policy and the JSON `EvalConfig`).
#[derive(Clone, Debug, PartialEq)]
pub struct ChunkClaim {
    pub lease: ChunkLease,
    pub episodes: i64,
    pub job_id: i64,
    pub policy_id: String,
    pub config: String,
}

/// The right to commit one chunk while `owner` holds it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ChunkLease {
    pub evaluation_id: i64,
    pub first_idx: i64,
    pub owner: WorkerId,
}

impl Store {
    /// Cuts episodes `from_idx..total` of a job's evaluation into chunks of `chunk` (once: a
    /// resumed job finds its chunks already there), fenced by the job's lease.
    pub async fn plan_chunks(
        &self,
        lease: &Lease,
        evaluation_id: i64,
        from_idx: i64,
        total: i64,
        chunk: i64,
    ) -> Result<()> {
        let mut tx = self.fenced(lease).await?;
        let planned: i64 = sql("SELECT COUNT(*) FROM evaluation_chunks WHERE evaluation_id = ?")
            .bind(evaluation_id)
            .scalar(&mut tx)
            .await?;
        let starts: Vec<i64> = (from_idx..total).step_by(chunk.max(1) as usize).collect();
        if planned == 0 {
            for part in starts.chunks(ROWS_PER_INSERT) {
                let mut q = sql(format!(
                    "INSERT INTO evaluation_chunks (evaluation_id, first_idx, episodes) {}",
                    values_placeholders(part.len(), 3)
                ));
                for &first in part {
                    q = q
                        .bind(evaluation_id)
                        .bind(first)
                        .bind(chunk.min(total - first));
                }
                q.execute(&mut tx).await?;
            }
        }
        tx.commit().await
    }

    /// Takes the first chunk nobody holds (or whose lease ran out) of a running job's
    /// evaluation — of `evaluation_id` only, if given — for `owner`, in one statement.
    pub async fn claim_chunk(
        &self,
        owner: &WorkerId,
        terms: &LeaseTerms,
        evaluation_id: Option<i64>,
    ) -> Result<Option<ChunkClaim>> {
        let claimed: Option<(i64, i64, i64)> = sql(format!(
            "UPDATE evaluation_chunks SET lease_owner = ?1, lease_until_ms = {NOW_MS} + ?2
             WHERE (evaluation_id, first_idx) = (
                 SELECT c.evaluation_id, c.first_idx FROM evaluation_chunks c
                 JOIN evaluations e ON e.id = c.evaluation_id JOIN jobs j ON j.id = e.job_id
                 WHERE NOT c.done AND (c.lease_owner IS NULL OR c.lease_until_ms < {NOW_MS})
                   AND j.status = 'running' AND NOT j.cancel_requested
                   AND (?3 IS NULL OR c.evaluation_id = ?3)
                 ORDER BY j.priority DESC, c.evaluation_id, c.first_idx LIMIT 1 {SKIP_LOCKED_C})
             RETURNING evaluation_id, first_idx, episodes"
        ))
        .bind(owner.as_str())
        .bind(terms.duration_ms())
        .bind(evaluation_id)
        .fetch_optional(&self.db)
        .await?;
        let Some((evaluation_id, first_idx, episodes)) = claimed else {
            return Ok(None);
        };
        let (job_id, policy_id, config): (Option<i64>, String, String) =
            sql("SELECT job_id, policy_id, config FROM evaluations WHERE id = ?")
                .bind(evaluation_id)
                .fetch_one(&self.db)
                .await?;
        Ok(Some(ChunkClaim {
            lease: ChunkLease {
                evaluation_id,
                first_idx,
                owner: owner.clone(),
            },
            episodes,
            job_id: job_id.unwrap_or_default(),
            policy_id,
            config,
        }))
    }

    /// Extends a chunk's lease; returns whether its job was asked to stop.
    pub async fn renew_chunk(&self, c: &ChunkLease, terms: &LeaseTerms) -> Result<bool> {
        let cancel: Option<bool> = sql(format!(
            "UPDATE evaluation_chunks SET lease_until_ms = {NOW_MS} + ?
             WHERE evaluation_id = ? AND first_idx = ? AND lease_owner = ? AND NOT done
             RETURNING (SELECT j.cancel_requested OR j.status <> 'running' FROM jobs j
                        JOIN evaluations e ON e.job_id = j.id
                        WHERE e.id = evaluation_chunks.evaluation_id)"
        ))
        .bind(terms.duration_ms())
        .bind(c.evaluation_id)
        .bind(c.first_idx)
        .bind(c.owner.as_str())
        .scalar_optional(&self.db)
        .await?;
        cancel.ok_or(StoreError::ChunkLost {
            evaluation_id: c.evaluation_id,
            first_idx: c.first_idx,
        })
    }

    /// Stores a chunk's episodes and marks it done, in one transaction that the chunk's owner
    /// alone can commit: a chunk is stored once, whole, by the worker holding it.
    pub async fn commit_chunk(&self, c: &ChunkLease, episodes: &[EpisodeOutcome]) -> Result<()> {
        let mut tx = self.db.begin().await?;
        let held = sql("UPDATE evaluation_chunks SET done = TRUE
             WHERE evaluation_id = ? AND first_idx = ? AND lease_owner = ? AND NOT done
               AND episodes = ?")
        .bind(c.evaluation_id)
        .bind(c.first_idx)
        .bind(c.owner.as_str())
        .bind(episodes.len() as i64)
        .execute(&mut tx)
        .await?;
        if held == 0 {
            tx.rollback().await?;
            return Err(StoreError::ChunkLost {
                evaluation_id: c.evaluation_id,
                first_idx: c.first_idx,
            });
        }
        insert_episodes(&mut tx, c.evaluation_id, c.first_idx, episodes).await?;
        tx.commit().await
    }

    /// The workers that committed an evaluation's chunks, in name order.
    pub async fn evaluation_workers(&self, evaluation_id: i64) -> Result<Vec<String>> {
        sql("SELECT DISTINCT lease_owner FROM evaluation_chunks
             WHERE evaluation_id = ? AND done ORDER BY lease_owner")
        .bind(evaluation_id)
        .scalars(&self.db)
        .await
    }

    /// Chunks of an evaluation not yet done, and episodes stored.
    pub async fn chunks_left(&self, evaluation_id: i64) -> Result<(i64, i64)> {
        sql(
            "SELECT (SELECT COUNT(*) FROM evaluation_chunks WHERE evaluation_id = ?1 AND NOT done),
                    (SELECT COUNT(*) FROM episodes WHERE evaluation_id = ?1)",
        )
        .bind(evaluation_id)
        .fetch_one(&self.db)
        .await
    }
}
