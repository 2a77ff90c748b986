//! The risk frontier: each model's mean reward against its tail (the 0.01-quantile, CVaR_0.25)
//! and its success against its collision rate, with the models no other beats on both marked.
//! For a sweep job (its children as they finish) or any set of evaluations on the same seeds.

use std::sync::Arc;

use axum::Json;
use axum::extract::State;
use serde::{Deserialize, Serialize};

use super::{ApiError, ApiPath as Path, ApiQuery as Query, AppState};
use cptrl_risk::frontier::non_dominated;
use cptrl_risk::measures::{cvar_sorted, mean, quantile_sorted};
use cptrl_sim::{EpisodeOutcome, Termination};
use cptrl_store::JobStatus;

/// The most evaluations one frontier reads (a sweep's 64 points and its Stage 1).
pub const MAX_POINTS: usize = 65;

/// What the frontier needs of one evaluation's episodes.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct PointStats {
    pub episodes: usize,
    pub mean: f64,
    pub q01: f64,
    pub cvar_25: f64,
    pub success: f64,
    pub collision_rate: f64,
}

fn stats_of(episodes: &[EpisodeOutcome]) -> Result<PointStats, cptrl_risk::RiskError> {
    let mut rewards: Vec<f64> = episodes.iter().map(|e| e.reward).collect();
    rewards.sort_unstable_by(f64::total_cmp);
    let n = episodes.len() as f64;
    let count =
        |f: fn(&EpisodeOutcome) -> bool| episodes.iter().filter(|e| f(e)).count() as f64 / n;
    Ok(PointStats {
        episodes: episodes.len(),
        mean: mean(&rewards)?,
        q01: quantile_sorted(&rewards, 0.01)?,
        cvar_25: cvar_sorted(&rewards, 0.25)?,
        success: count(|e| e.success),
        collision_rate: count(|e| e.outcome == Termination::Collision),
    })
}

/// On which of the three frontiers a point lies.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct OnFrontier {
    /// Mean against the 0.01-quantile (both higher is better).
    pub mean_q01: bool,
    /// Mean against CVaR_0.25.
    pub mean_cvar_25: bool,
    /// Success against collision rate (lower is better).
    pub success_collision: bool,
}

#[derive(Serialize)]
pub struct FrontierPoint {
    pub label: String,
    pub evaluation: i64,
    pub policy_id: String,
    /// The job that made the evaluation, and the grid parameters of a sweep's child.
    pub job: Option<i64>,
    pub params: Option<serde_json::Value>,
    #[serde(flatten)]
    pub stats: PointStats,
    pub frontier: OnFrontier,
}

/// A sweep child not finished yet.
#[derive(Serialize)]
pub struct Pending {
    pub label: String,
    pub job: i64,
    pub status: JobStatus,
    pub progress: f64,
}

#[derive(Serialize)]
pub struct Frontier {
    /// Every point ran the same episode seeds (so the comparison is paired).
    pub same_seeds: bool,
    pub points: Vec<FrontierPoint>,
    pub pending: Vec<Pending>,
    /// The sweep's share done: its children's progress, averaged.
    pub progress: f64,
}

/// One point to read: an evaluation and how to name it.
struct Wanted {
    label: String,
    evaluation: i64,
    job: Option<i64>,
    params: Option<serde_json::Value>,
}

/// Reads each evaluation's episodes in turn (one in memory at a time), works out its statistics
/// on the compute pool (kept once complete), and marks the frontiers.
async fn frontier_of(
    s: &AppState,
    wanted: Vec<Wanted>,
    pending: Vec<Pending>,
) -> Result<Frontier, ApiError> {
    let mut seeds: Option<Vec<u64>> = None;
    let mut same_seeds = true;
    let mut points = Vec::with_capacity(wanted.len());
    for w in wanted {
        let row = super::evaluations::row(s, w.evaluation).await?;
        let episodes = s.library.store().episodes(w.evaluation).await?;
        if episodes.is_empty() {
            return Err(ApiError::invalid(
                "evaluations",
                format!("evaluation {} has no episodes yet", w.evaluation),
            ));
        }
        let mine: Vec<u64> = episodes.iter().map(|e| e.seed).collect();
        match &seeds {
            None => seeds = Some(mine),
            Some(first) => same_seeds &= *first == mine,
        }
        let cached = s.summaries.frontier.lock().get(&w.evaluation).copied();
        let stats = match cached {
            Some(hit) => hit,
            None => {
                let stats = s
                    .compute
                    .run(move || stats_of(&episodes))
                    .await?
                    .map_err(|e| ApiError::invalid("evaluations", e.to_string()))?;
                if row.complete {
                    super::evaluations::remember(&s.summaries.frontier, w.evaluation, stats);
                }
                stats
            }
        };
        points.push(FrontierPoint {
            label: w.label,
            evaluation: w.evaluation,
            policy_id: row.policy_id,
            job: w.job,
            params: w.params,
            stats,
            frontier: OnFrontier::default(),
        });
    }
    let marks = |f: fn(&PointStats) -> (f64, f64)| {
        non_dominated(&points.iter().map(|p| f(&p.stats)).collect::<Vec<_>>())
    };
    let (q01, cvar, safety) = (
        marks(|p| (p.mean, p.q01)),
        marks(|p| (p.mean, p.cvar_25)),
        marks(|p| (p.success, -p.collision_rate)),
    );
    for (i, p) in points.iter_mut().enumerate() {
        p.frontier = OnFrontier {
            mean_q01: q01[i],
            mean_cvar_25: cvar[i],
            success_collision: safety[i],
        };
    }
    let total = points.len() + pending.len();
    let progress = (points.len() as f64 + pending.iter().map(|p| p.progress).sum::<f64>())
        / total.max(1) as f64;
    Ok(Frontier {
        same_seeds,
        points,
        pending,
        progress,
    })
}

#[derive(Deserialize)]
pub(super) struct Child {
    pub(super) job: i64,
    label: String,
    #[serde(default)]
    params: Option<serde_json::Value>,
}

/// What a sweep job leaves as its result: the jobs it queued.
#[derive(Deserialize)]
pub(super) struct SweepResult {
    pub(super) stage1_job: i64,
    pub(super) children: Vec<Child>,
}

/// `GET /v1/jobs/{id}/frontier`: a sweep's frontier, its finished children as points and the
/// rest as pending.
pub async fn of_sweep(
    State(s): State<Arc<AppState>>,
    Path(id): Path<i64>,
) -> Result<Json<Frontier>, ApiError> {
    let store = s.library.store();
    let job = store
        .job(id)
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("no job {id}")))?;
    // The job exists: naming one that is no sweep is a wrong request, not a missing resource.
    if job.kind != "sweep" {
        return Err(ApiError::invalid(
            "id",
            format!(
                "job {id} is a {} job: only sweeps have a frontier (GET /v1/frontier takes evaluations)",
                job.kind
            ),
        ));
    }
    let Some(result) = job.result.as_deref() else {
        let pending = vec![Pending {
            label: "sweep".into(),
            job: id,
            status: job.status,
            progress: 0.0,
        }];
        return Ok(Json(frontier_of(&s, vec![], pending).await?));
    };
    let result: SweepResult = serde_json::from_str(result)
        .map_err(|e| ApiError::internal(format!("job {id}'s result"), e))?;
    let children = std::iter::once(Child {
        job: result.stage1_job,
        label: "Stage 1".into(),
        params: None,
    })
    .chain(result.children);
    let (mut wanted, mut pending) = (vec![], vec![]);
    for child in children {
        let row = store.job(child.job).await?;
        let evaluation = row.as_ref().and_then(|r| {
            let v: serde_json::Value = serde_json::from_str(r.result.as_deref()?).ok()?;
            v.get("evaluation")?.as_i64()
        });
        match (row, evaluation) {
            (Some(r), Some(evaluation)) if r.status == JobStatus::Succeeded => {
                wanted.push(Wanted {
                    label: child.label,
                    evaluation,
                    job: Some(child.job),
                    params: child.params,
                })
            }
            (Some(r), _) => pending.push(Pending {
                label: child.label,
                job: child.job,
                status: r.status,
                progress: r.progress,
            }),
            (None, _) => {}
        }
    }
    Ok(Json(frontier_of(&s, wanted, pending).await?))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrontierQuery {
    /// Comma-separated evaluation ids.
    evaluations: String,
}

/// `GET /v1/frontier?evaluations=…`: the frontier of any evaluations (refused unless they ran
/// the same seeds, which is what makes their points comparable).
pub async fn of_evaluations(
    State(s): State<Arc<AppState>>,
    Query(q): Query<FrontierQuery>,
) -> Result<Json<Frontier>, ApiError> {
    let ids: Vec<i64> = q
        .evaluations
        .split(',')
        .take(MAX_POINTS + 1)
        .map(|t| t.trim().parse::<i64>())
        .collect::<Result<_, _>>()
        .map_err(|_| {
            ApiError::invalid("evaluations", "a comma-separated list of evaluation ids")
        })?;
    if ids.is_empty() || ids.len() > MAX_POINTS {
        return Err(ApiError::invalid(
            "evaluations",
            format!("1 to {MAX_POINTS} evaluations"),
        ));
    }
    let mut wanted = Vec::with_capacity(ids.len());
    for id in ids {
        let row = super::evaluations::row(&s, id).await?;
        let policy = s.library.store().policy(&row.policy_id).await?;
        wanted.push(Wanted {
            label: policy.map_or_else(|| row.policy_id.clone(), |p| p.name),
            evaluation: id,
            job: row.job_id,
            params: None,
        });
    }
    let f = frontier_of(&s, wanted, vec![]).await?;
    if !f.same_seeds {
        return Err(ApiError::invalid(
            "evaluations",
            "the evaluations ran different episode seeds: a frontier compares models on the same seeds",
        ));
    }
    Ok(Json(f))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ep(seed: u64, reward: f64, outcome: Termination) -> EpisodeOutcome {
        EpisodeOutcome {
            seed,
            peds: 10,
            steps: 10,
            time_s: 2.5,
            reward,
            progress_m: 1.0,
            velocity_mps: 0.4,
            outcome,
            success: outcome == Termination::Goal,
        }
    }

    /// Four episodes worked by hand: rewards −1, 0, 1, 2 (mean 0.5; the 0.01-quantile
    /// interpolates 3·0.01 of the way from −1 to 0; CVaR_0.25 is the lowest one), one goal, two
    /// collisions.
    #[test]
    fn point_statistics_of_a_hand_worked_set() {
        let eps = [
            ep(1, 1.0, Termination::Collision),
            ep(2, -1.0, Termination::Collision),
            ep(3, 2.0, Termination::Goal),
            ep(4, 0.0, Termination::Timeout),
        ];
        let s = stats_of(&eps).unwrap();
        assert_eq!(s.mean, 0.5);
        assert!((s.q01 - (-1.0 + 0.03)).abs() < 1e-12);
        assert_eq!(s.cvar_25, -1.0);
        assert_eq!((s.success, s.collision_rate), (0.25, 0.5));
    }
}
