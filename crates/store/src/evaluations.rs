//! Evaluations and their episodes: chunked appends for running jobs (fenced by their lease),
//! whole inserts for finished experiments, and reads in index order. Episodes go in with
//! multi-row inserts.

use serde::Serialize;
use sqlx::{FromRow, Row};

use super::{Lease, Result, Store, StoreError, now_ms};
use cptrl_sim::{EpisodeOutcome, Termination};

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

/// Rows per multi-row `INSERT`: 11 parameters each, well under SQLite's 32,766 (and
/// PostgreSQL's 65,535) bound parameters per statement.
const ROWS_PER_INSERT: usize = 512;

/// Inserts episodes `first_idx..` with one multi-row statement per [`ROWS_PER_INSERT`].
async fn insert_episodes(
    tx: &mut sqlx::Transaction<'_, sqlx::Sqlite>,
    evaluation_id: i64,
    first_idx: i64,
    episodes: &[EpisodeOutcome],
) -> Result<()> {
    for (c, chunk) in episodes.chunks(ROWS_PER_INSERT).enumerate() {
        let base = first_idx + (c * ROWS_PER_INSERT) as i64;
        let mut q = sqlx::QueryBuilder::<sqlx::Sqlite>::new(
            "INSERT INTO episodes (evaluation_id, idx, seed, peds, steps, reward, progress_m, time_s,
                 velocity_mps, outcome, success) ",
        );
        q.push_values(chunk.iter().enumerate(), |mut b, (k, e)| {
            b.push_bind(evaluation_id)
                .push_bind(base + k as i64)
                // Seeds are u64; SQL integers are i64: the cast keeps every bit both ways.
                .push_bind(e.seed as i64)
                .push_bind(i64::from(e.peds))
                .push_bind(i64::from(e.steps))
                .push_bind(e.reward)
                .push_bind(e.progress_m)
                .push_bind(e.time_s)
                .push_bind(e.velocity_mps)
                .push_bind(termination_str(e.outcome))
                .push_bind(e.success);
        });
        q.build().execute(&mut **tx).await?;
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
        tx.commit().await?;
        Ok(())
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
            None => self.pool.begin().await?,
        };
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

    /// Marks a job's evaluation complete, fenced by the job's lease.
    pub async fn complete_evaluation(&self, lease: &Lease, id: i64) -> Result<()> {
        let mut tx = self.fenced(lease).await?;
        sqlx::query("UPDATE evaluations SET complete = 1 WHERE id = ?")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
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
