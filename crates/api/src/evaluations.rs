//! Evaluations: Table 1/2 statistics, histograms, every episode (JSON or CSV) and one episode's
//! replay; the summaries cache that `compare` shares.

use std::sync::Arc;

use std::collections::HashMap;

use axum::Json;
use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use base64::Engine;
use serde::{Deserialize, Serialize};

use parking_lot::Mutex;

use super::policies::{Page, page_limit};
use super::{ApiError, ApiPath as Path, ApiQuery as Query, AppState};
use cptrl_learn::eval::{EvalConfig, replay, stats_row};
use cptrl_policy::Description;
use cptrl_risk::compare::linspace;
use cptrl_risk::stats::{
    Bins, Bootstrap, Histogram, PairedDifference, Summary, histogram as bin, summarize,
};
use cptrl_sim::{EpisodeOutcome, Trajectory};
use cptrl_store::EvaluationRow;

/// An evaluation as the API shows it (the store's row, shaped for the wire here).
#[derive(Serialize)]
pub struct EvaluationView {
    id: i64,
    policy_id: String,
    job_id: Option<i64>,
    episodes_total: i64,
    episodes_done: i64,
    complete: bool,
    created_ms: i64,
    config: serde_json::Value,
    policy_name: Option<String>,
    objective: Option<String>,
    /// The workers that rolled out its episodes (one per chunk at least).
    workers: Vec<String>,
}

pub(super) async fn row(s: &AppState, id: i64) -> Result<EvaluationRow, ApiError> {
    s.library
        .store()
        .evaluation(id)
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("no evaluation {id}")))
}

pub(super) async fn view(s: &AppState, row: EvaluationRow) -> Result<EvaluationView, ApiError> {
    let policy = s.library.store().policy(&row.policy_id).await?;
    let workers = s.library.store().evaluation_workers(row.id).await?;
    Ok(EvaluationView {
        workers,
        config: serde_json::from_str(&row.config).unwrap_or_default(),
        policy_name: policy.as_ref().map(|p| p.name.clone()),
        objective: policy.and_then(|p| p.objective),
        id: row.id,
        policy_id: row.policy_id,
        job_id: row.job_id,
        episodes_total: row.episodes_total,
        episodes_done: row.episodes_done,
        complete: row.complete,
        created_ms: row.created_ms,
    })
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ListQuery {
    policy: Option<String>,
    /// Cursor from the previous page's `next`.
    before: Option<i64>,
    limit: Option<i64>,
}

/// `GET /v1/evaluations`: newest first, a page at a time as every list.
pub async fn list(
    State(s): State<Arc<AppState>>,
    Query(q): Query<ListQuery>,
) -> Result<Json<Page<EvaluationView>>, ApiError> {
    let limit = page_limit(q.limit)?;
    let policy = match q.policy {
        Some(p) => Some(s.library.resolve(&p).await?),
        None => None,
    };
    let rows = s
        .library
        .store()
        .list_evaluations(policy.as_deref(), q.before.unwrap_or(0), limit + 1)
        .await?;
    let more = rows.len() as i64 > limit;
    let mut items = Vec::with_capacity(rows.len());
    for r in rows.into_iter().take(limit as usize) {
        items.push(view(&s, r).await?);
    }
    let next = more
        .then(|| items.last().map(|e: &EvaluationView| e.id))
        .flatten();
    Ok(Json(Page { items, next }))
}

/// The start–goal distance the evaluated policy was trained for (m).
pub(super) async fn full_progress_m(s: &AppState, row: &EvaluationRow) -> Result<f64, ApiError> {
    let p = s
        .library
        .store()
        .policy(&row.policy_id)
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("policy {} is gone", row.policy_id)))?;
    let d: Description = serde_json::from_str(&p.info)
        .map_err(|e| ApiError::internal("a stored policy's description", e))?;
    Ok(d.scenario.full_progress_m())
}

/// Entries kept at most per map; beyond it a map is cleared (entries are a few hundred bytes and
/// recomputed in well under a second, so a simple bound beats an LRU's bookkeeping).
const CACHE_CAP: usize = 1024;

/// Table 1/2 summaries and paired differences of complete evaluations: their episodes never
/// change, so neither do these, and the bootstraps behind them are the costly part of a
/// comparison.
#[derive(Default)]
pub struct SummaryCache {
    pub(super) summaries: Mutex<HashMap<i64, Summary>>,
    pub(super) paired: Mutex<HashMap<(i64, i64), PairedDifference>>,
    /// The risk frontier's statistics per evaluation.
    pub(super) frontier: Mutex<HashMap<i64, super::frontier::PointStats>>,
}

pub(super) fn remember<K: std::hash::Hash + Eq, V>(map: &Mutex<HashMap<K, V>>, k: K, v: V) {
    let mut m = map.lock();
    if m.len() >= CACHE_CAP {
        m.clear();
    }
    m.insert(k, v);
}

/// Table 1/2 statistics of episodes: CPU work (the bootstrap takes ~0.1 s per 5,000 episodes),
/// so callers run it on the compute pool.
fn summary_now(episodes: &[EpisodeOutcome], full_m: f64) -> Result<Summary, cptrl_risk::RiskError> {
    let rows: Vec<_> = episodes.iter().map(stats_row).collect();
    summarize(&rows, full_m, &Bootstrap::default())
}

/// The summary of an evaluation's stored episodes, computed on the compute pool and kept once
/// the evaluation is complete (callers look in the cache first, before reading episodes).
async fn summary_of(
    s: &AppState,
    row: &EvaluationRow,
    episodes: Vec<EpisodeOutcome>,
) -> Result<Summary, ApiError> {
    let full_m = full_progress_m(s, row).await?;
    let summary = s
        .compute
        .run(move || summary_now(&episodes, full_m))
        .await?
        .map_err(|e| ApiError::invalid("evaluation", e.to_string()))?;
    if row.complete {
        remember(&s.summaries.summaries, row.id, summary);
    }
    Ok(summary)
}

#[derive(Serialize)]
pub struct EvaluationDetail {
    #[serde(flatten)]
    view: EvaluationView,
    /// Over the episodes stored so far (all of them once `complete`); absent before the first.
    summary: Option<Summary>,
}

pub async fn get_one(
    State(s): State<Arc<AppState>>,
    Path(id): Path<i64>,
) -> Result<Json<EvaluationDetail>, ApiError> {
    let r = row(&s, id).await?;
    let cached = s.summaries.summaries.lock().get(&id).copied();
    let summary = match cached {
        Some(hit) => Some(hit),
        None => {
            let episodes = s.library.store().episodes(id).await?;
            if episodes.is_empty() {
                None
            } else {
                Some(summary_of(&s, &r, episodes).await?)
            }
        }
    };
    Ok(Json(EvaluationDetail {
        view: view(&s, r).await?,
        summary,
    }))
}

#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq)]
#[serde(rename_all = "snake_case")]
pub enum Metric {
    Reward,
    Velocity,
    Progress,
    Time,
}

fn metric_of(m: Metric, e: &EpisodeOutcome) -> f64 {
    match m {
        Metric::Reward => e.reward,
        Metric::Velocity => e.velocity_mps,
        Metric::Progress => e.progress_m,
        Metric::Time => e.time_s,
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HistogramQuery {
    metric: Option<Metric>,
    /// `auto` (Freedman–Diaconis) or a bin count.
    bins: Option<String>,
    /// With a count: the range's ends (default the data's).
    lo: Option<f64>,
    hi: Option<f64>,
}

pub(super) const MAX_BINS: usize = 1000;

fn parse_bins(q: &HistogramQuery) -> Result<Bins, ApiError> {
    let count = match q.bins.as_deref() {
        None | Some("auto") if q.lo.is_none() && q.hi.is_none() => return Ok(Bins::Auto),
        None | Some("auto") => 30,
        Some(b) => b
            .parse::<usize>()
            .ok()
            .filter(|n| (1..=MAX_BINS).contains(n))
            .ok_or_else(|| {
                ApiError::invalid(
                    "bins",
                    format!("bins is `auto` or a count in 1..={MAX_BINS}"),
                )
            })?,
    };
    match (q.lo, q.hi) {
        (None, None) => Ok(Bins::Count(count)),
        (Some(lo), Some(hi)) if lo.is_finite() && hi.is_finite() && lo < hi => {
            Ok(Bins::Edges(linspace(lo, hi, count)))
        }
        _ => Err(ApiError::invalid(
            "lo",
            "give both lo and hi, finite, with lo < hi",
        )),
    }
}

#[derive(Serialize)]
pub struct HistogramView {
    metric: Metric,
    #[serde(flatten)]
    histogram: Histogram,
}

pub async fn histogram(
    State(s): State<Arc<AppState>>,
    Path(id): Path<i64>,
    Query(q): Query<HistogramQuery>,
) -> Result<Json<HistogramView>, ApiError> {
    row(&s, id).await?;
    let metric = q.metric.unwrap_or(Metric::Reward);
    let bins = parse_bins(&q)?;
    let values: Vec<f64> = s
        .library
        .store()
        .episodes(id)
        .await?
        .iter()
        .map(|e| metric_of(metric, e))
        .collect();
    let histogram = s
        .compute
        .run(move || bin(&values, &bins))
        .await?
        .map_err(|e| ApiError::invalid("evaluation", e.to_string()))?;
    Ok(Json(HistogramView { metric, histogram }))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodesQuery {
    /// `json` (default) or `csv`.
    format: Option<String>,
}

pub async fn episodes(
    State(s): State<Arc<AppState>>,
    Path(id): Path<i64>,
    Query(q): Query<EpisodesQuery>,
) -> Result<Response, ApiError> {
    row(&s, id).await?;
    let episodes = s.library.store().episodes(id).await?;
    match q.format.as_deref() {
        None | Some("json") => Ok(Json(episodes).into_response()),
        Some("csv") => {
            let csv = s.compute.run(move || csv_of(&episodes)).await?;
            Ok(([(header::CONTENT_TYPE, "text/csv; charset=utf-8")], csv).into_response())
        }
        Some(other) => Err(ApiError::invalid(
            "format",
            format!("format is json or csv, got {other:?}"),
        )),
    }
}

fn csv_of(episodes: &[EpisodeOutcome]) -> String {
    use std::fmt::Write;
    let mut csv =
        String::from("seed,peds,steps,reward,progress_m,time_s,velocity_mps,outcome,success\n");
    for e in episodes {
        let outcome = match e.outcome {
            cptrl_sim::Termination::Goal => "goal",
            cptrl_sim::Termination::Collision => "collision",
            cptrl_sim::Termination::Timeout => "timeout",
        };
        let _ = writeln!(
            csv,
            "{},{},{},{},{},{},{},{},{}",
            e.seed,
            e.peds,
            e.steps,
            e.reward,
            e.progress_m,
            e.time_s,
            e.velocity_mps,
            outcome,
            e.success
        );
    }
    csv
}

#[derive(Serialize)]
pub struct ReplayView {
    outcome: EpisodeOutcome,
    /// Whether the re-simulated outcome equals the stored one (it must, bit for bit).
    matches_stored: bool,
    trajectory: Trajectory,
    /// The arena's walls (`{"shape": "circle", "radius_m": 6}`), for drawing the replay.
    arena: cptrl_sim::Arena,
    /// With `frames=true`: `[height, width]` and each step's newest observation frame as
    /// base64 bytes (grey level × 255), reset frame first.
    #[serde(skip_serializing_if = "Option::is_none")]
    frame_shape: Option<[usize; 2]>,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    frames_u8_base64: Vec<String>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReplayQuery {
    #[serde(default)]
    frames: bool,
}

#[derive(Deserialize)]
pub struct EpisodePath {
    id: i64,
    idx: usize,
}

/// Re-simulates episode `idx` from its seed with the evaluated policy.
pub async fn trajectory(
    State(s): State<Arc<AppState>>,
    Path(EpisodePath { id, idx }): Path<EpisodePath>,
    Query(q): Query<ReplayQuery>,
) -> Result<Json<ReplayView>, ApiError> {
    let r = row(&s, id).await?;
    let episodes = s.library.store().episodes(id).await?;
    let stored = *episodes.get(idx).ok_or_else(|| {
        ApiError::invalid(
            "idx",
            format!("episode {idx} is not stored ({} are)", episodes.len()),
        )
    })?;
    let cfg: EvalConfig = serde_json::from_str(&r.config)
        .map_err(|e| ApiError::internal("a stored evaluation's settings", e))?;
    let policy = s.library.get(&r.policy_id).await?;
    let shape = [policy.file.height_px(), policy.file.width_px()];
    let arena = policy.file.scenario().arena;
    let replayed = s
        .compute
        .run(move || replay(&policy, &cfg, stored.seed, q.frames))
        .await?
        .map_err(|e| ApiError::internal("replaying an episode", e))?;
    let b64 = base64::engine::general_purpose::STANDARD;
    Ok(Json(ReplayView {
        matches_stored: replayed.outcome == stored,
        arena,
        outcome: replayed.outcome,
        trajectory: replayed.trajectory,
        frame_shape: q.frames.then_some(shape),
        frames_u8_base64: replayed
            .frames
            .iter()
            .map(|f| {
                let bytes: Vec<u8> = f
                    .iter()
                    .map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
                    .collect();
                b64.encode(bytes)
            })
            .collect(),
    }))
}
