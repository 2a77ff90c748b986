//! `GET /v1/compare`: several evaluations side by side, each paired with the first (the
//! baseline) on the seeds they share, with notes where the pairing or the conditions need saying.

use std::sync::Arc;

use axum::Json;
use axum::extract::State;
use serde::{Deserialize, Serialize};

use super::evaluations::{EvaluationView, MAX_BINS, full_progress_m, remember, row, view};
use super::{ApiError, ApiQuery as Query, AppState};
use cptrl_learn::eval::stats_row;
use cptrl_risk::compare::{Compared as Input, ComparedStats, MIN_PAIRED, RewardQuantiles};
use cptrl_risk::stats::{Episode, Histogram, PairedDifference, Summary};
use cptrl_store::EvaluationRow;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CompareQuery {
    /// Comma-separated evaluation ids; the first is the baseline of the paired differences.
    evaluations: String,
    bins: Option<usize>,
}

const MAX_COMPARED: usize = 8;

#[derive(Serialize)]
pub struct Compared {
    evaluation: EvaluationView,
    summary: Summary,
    /// Reward minus the baseline's, episode by episode, on the seeds both ran (`notes` says
    /// why where that is not all of them).
    paired_vs_first: Option<PairedDifference>,
    /// How many of its seeds the baseline ran too (absent for the baseline).
    #[serde(skip_serializing_if = "Option::is_none")]
    shared_seeds: Option<usize>,
    reward_histogram: Histogram,
    velocity_histogram: Histogram,
    #[serde(flatten)]
    quantiles: RewardQuantiles,
}

#[derive(Serialize)]
pub struct Comparison {
    /// Every evaluation ran exactly the baseline's seeds.
    same_seeds: bool,
    /// What a reader of the paired differences must know: pairs on part of the seeds, or none,
    /// and evaluations run under other conditions than the baseline.
    notes: Vec<String>,
    items: Vec<Compared>,
}

/// Most episodes one comparison may bootstrap (at 2,000 resamples) that the cache does not
/// already hold, summaries and paired differences counted apiece: eight evaluations of 25,000
/// episodes fit (375,000). Cached results cost nothing and do not count.
pub const MAX_UNCACHED_EPISODES: usize = 400_000;

fn check_bootstrap_budget(
    s: &AppState,
    ids: &[i64],
    rows: &[EvaluationRow],
) -> Result<(), ApiError> {
    let uncached: usize = rows
        .iter()
        .enumerate()
        .map(|(k, r)| {
            let n = usize::try_from(r.episodes_done).unwrap_or(0);
            let summary = if s.summaries.summaries.lock().contains_key(&r.id) {
                0
            } else {
                n
            };
            let paired = if k > 0 && !s.summaries.paired.lock().contains_key(&(ids[0], r.id)) {
                n
            } else {
                0
            };
            summary + paired
        })
        .sum();
    if uncached > MAX_UNCACHED_EPISODES {
        return Err(ApiError::invalid(
            "evaluations",
            format!(
                "this comparison would bootstrap {uncached} episodes not yet summarised; at most {MAX_UNCACHED_EPISODES} at once: compare fewer evaluations, or open each first (complete evaluations' summaries are kept)"
            ),
        ));
    }
    Ok(())
}

/// One compared evaluation's data, with what the cache already knew.
struct Loaded {
    row: EvaluationRow,
    seeds: Vec<u64>,
    episodes: Vec<Episode>,
    full_m: f64,
    summary: Option<Summary>,
    paired: Option<PairedDifference>,
}

/// The comparison's statistics (CPU work: bootstraps and histograms over every episode).
fn compare_stats(
    loaded: &[Loaded],
    bins: usize,
) -> Result<(bool, Vec<ComparedStats>), cptrl_risk::RiskError> {
    let items: Vec<Input> = loaded
        .iter()
        .map(|l| Input {
            seeds: &l.seeds,
            episodes: &l.episodes,
            full_progress_m: l.full_m,
            summary: l.summary,
            paired_vs_first: l.paired,
        })
        .collect();
    cptrl_risk::compare::compare(&items, bins)
}

impl CompareQuery {
    /// The evaluation ids, baseline first, and the histograms' bins.
    fn checked(&self) -> Result<(Vec<i64>, usize), ApiError> {
        let ids: Vec<i64> = self
            .evaluations
            .split(',')
            .map(|t| t.trim().parse::<i64>())
            .collect::<Result<_, _>>()
            .map_err(|_| {
                ApiError::invalid("evaluations", "a comma-separated list of evaluation ids")
            })?;
        if ids.is_empty() || ids.len() > MAX_COMPARED {
            return Err(ApiError::invalid(
                "evaluations",
                format!("compare 1 to {MAX_COMPARED} evaluations, got {}", ids.len()),
            ));
        }
        let bins = self.bins.unwrap_or(30);
        if !(1..=MAX_BINS).contains(&bins) {
            return Err(ApiError::invalid(
                "bins",
                format!("bins must be in 1..={MAX_BINS}"),
            ));
        }
        Ok((ids, bins))
    }
}

/// Each evaluation's episodes, with the summaries and paired differences already computed for
/// it against this baseline (`ids[0]`).
async fn load(
    s: &AppState,
    ids: &[i64],
    rows: Vec<EvaluationRow>,
) -> Result<Vec<Loaded>, ApiError> {
    let mut loaded = Vec::with_capacity(ids.len());
    for (row, &id) in rows.into_iter().zip(ids) {
        let episodes = s.library.store().episodes(id).await?;
        if episodes.is_empty() {
            return Err(ApiError::invalid(
                "evaluations",
                format!("evaluation {id} has no episodes yet"),
            ));
        }
        let full_m = full_progress_m(s, &row).await?;
        let summary = s.summaries.summaries.lock().get(&id).copied();
        let paired = s.summaries.paired.lock().get(&(ids[0], id)).copied();
        loaded.push(Loaded {
            row,
            seeds: episodes.iter().map(|e| e.seed).collect(),
            episodes: episodes.iter().map(stats_row).collect(),
            full_m,
            summary,
            paired,
        });
    }
    Ok(loaded)
}

pub async fn compare(
    State(s): State<Arc<AppState>>,
    Query(q): Query<CompareQuery>,
) -> Result<Json<Comparison>, ApiError> {
    let (ids, bins) = q.checked()?;
    let mut rows = Vec::with_capacity(ids.len());
    for &id in &ids {
        rows.push(row(&s, id).await?);
    }
    // Counted from the rows, before any episode is read.
    check_bootstrap_budget(&s, &ids, &rows)?;
    let loaded = load(&s, &ids, rows).await?;
    let (same_seeds, stats, loaded) = s
        .compute
        .run(move || compare_stats(&loaded, bins).map(|(same, st)| (same, st, loaded)))
        .await?
        .map_err(|e| ApiError::invalid("evaluations", e.to_string()))?;
    let rows: Vec<&EvaluationRow> = loaded.iter().map(|l| &l.row).collect();
    let notes = notes(&rows, &stats);
    let base_complete = loaded[0].row.complete;
    let mut items = Vec::with_capacity(loaded.len());
    for (l, st) in loaded.into_iter().zip(stats) {
        if l.row.complete {
            remember(&s.summaries.summaries, l.row.id, st.summary);
            if let (Some(p), true) = (st.paired_vs_first, base_complete) {
                remember(&s.summaries.paired, (ids[0], l.row.id), p);
            }
        }
        items.push(Compared {
            summary: st.summary,
            evaluation: view(&s, l.row).await?,
            paired_vs_first: st.paired_vs_first,
            shared_seeds: st.shared_seeds,
            reward_histogram: st.reward_histogram,
            velocity_histogram: st.velocity_histogram,
            quantiles: st.quantiles,
        });
    }
    Ok(Json(Comparison {
        same_seeds,
        notes,
        items,
    }))
}

/// The settings of an evaluation that make its conditions: all of its config but how many
/// episodes, from which seed, and how many environments stepped together.
fn conditions(row: &EvaluationRow) -> serde_json::Map<String, serde_json::Value> {
    let mut config = match serde_json::from_str(&row.config) {
        Ok(serde_json::Value::Object(m)) => m,
        _ => serde_json::Map::new(),
    };
    for key in ["episodes", "seed_base", "max_envs"] {
        config.remove(key);
    }
    config
}

/// What the paired differences do not say on their own, for each evaluation after the
/// baseline: that it was paired on part of its seeds or on none, and which conditions it ran
/// under that the baseline did not.
fn notes(rows: &[&EvaluationRow], stats: &[ComparedStats]) -> Vec<String> {
    let Some(base) = rows.first() else {
        return vec![];
    };
    let base_conditions = conditions(base);
    let mut out = vec![];
    for (row, st) in rows.iter().zip(stats).skip(1) {
        let (id, own) = (row.id, row.episodes_done);
        let shared = st.shared_seeds.unwrap_or(0);
        let of = format!(
            "evaluation {id} shares {shared} of its {own} seeds with the baseline (evaluation {}, {} episodes)",
            base.id, base.episodes_done
        );
        if shared < MIN_PAIRED {
            out.push(format!("{of}: too few to pair, so no paired difference"));
        } else if shared as i64 != own || shared as i64 != base.episodes_done {
            out.push(format!("{of}: paired on those {shared} alone"));
        }
        let mine = conditions(row);
        let mut keys: Vec<&String> = mine.keys().chain(base_conditions.keys()).collect();
        keys.sort();
        keys.dedup();
        let differ: Vec<String> = keys
            .into_iter()
            .filter(|k| mine.get(*k) != base_conditions.get(*k))
            .map(|k| {
                let show =
                    |v: Option<&serde_json::Value>| v.map_or("none".into(), |v| v.to_string());
                format!(
                    "{k} {} against {}",
                    show(mine.get(k)),
                    show(base_conditions.get(k))
                )
            })
            .collect();
        if !differ.is_empty() && shared >= MIN_PAIRED {
            out.push(format!(
                "evaluation {id} ran under other conditions than the baseline ({}): its paired difference compares the conditions as well as the policies",
                differ.join("; ")
            ));
        } else if !differ.is_empty() {
            out.push(format!(
                "evaluation {id} ran under other conditions than the baseline ({})",
                differ.join("; ")
            ));
        }
    }
    out
}
