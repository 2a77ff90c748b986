//! Jobs: submit (idempotently), list, inspect, cancel, and watch live as Server-Sent Events.

use std::convert::Infallible;
use std::sync::Arc;

use axum::Json;
use axum::extract::State;
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use tokio_stream::wrappers::BroadcastStream;
use tokio_stream::{Stream, StreamExt};

use super::extract::from_value;
use super::policies::{Page, page_limit};
use super::{ApiError, ApiJson, ApiPath as Path, ApiQuery as Query, AppState, Authorized};
use cptrl_jobs::{Budget, JobEvent, JobSpec, ProgressDetail, event};
use cptrl_learn::eval::EvalConfig;
use cptrl_learn::train::ppo::PpoConfig;
use cptrl_learn::train::spsa::HeadInit;
use cptrl_learn::train::stage2::Stage2Config;
use cptrl_store::{JobRow, JobStatus};

#[derive(Serialize)]
pub struct JobView {
    id: i64,
    kind: String,
    status: JobStatus,
    progress: f64,
    detail: Option<ProgressDetail>,
    params: serde_json::Value,
    policy_id: Option<String>,
    attempts: i64,
    cancel_requested: bool,
    result: Option<serde_json::Value>,
    error: Option<String>,
    created_ms: i64,
    started_ms: Option<i64>,
    heartbeat_ms: Option<i64>,
    finished_ms: Option<i64>,
    worker: Option<String>,
    lease_until_ms: Option<i64>,
    last_error: Option<String>,
    /// Higher runs first: 0 for submitted jobs, −1 for the shipped models' evaluations.
    priority: i64,
    /// A sweep's jobs (its Stage 1 and a Stage 2 per point) by status, once it has queued them.
    #[serde(skip_serializing_if = "Option::is_none")]
    children: Option<Children>,
}

/// How many of a sweep's jobs are in each state.
#[derive(Default, Serialize)]
struct Children {
    queued: u32,
    running: u32,
    succeeded: u32,
    failed: u32,
    cancelled: u32,
}

/// A sweep is done when its jobs are: a sweep that has queued them (and so succeeded as a job)
/// shows their state instead — running while any is unfinished, with their progress averaged,
/// then failed where any failed, cancelled where any was cancelled, and finished with the last.
async fn as_sweep(s: &AppState, mut v: JobView) -> Result<JobView, ApiError> {
    let Some(result) = v.result.clone().filter(|_| v.kind == "sweep") else {
        return Ok(v);
    };
    let Ok(sweep) = serde_json::from_value::<super::frontier::SweepResult>(result) else {
        return Ok(v);
    };
    let ids = std::iter::once(sweep.stage1_job).chain(sweep.children.iter().map(|c| c.job));
    let (mut counts, mut progress, mut last_ms, mut total) = (Children::default(), 0.0, None, 0);
    for id in ids {
        let Some(child) = s.library.store().job(id).await? else {
            continue;
        };
        total += 1;
        progress += child.progress;
        last_ms = last_ms.max(child.finished_ms);
        *match child.status {
            JobStatus::Queued => &mut counts.queued,
            JobStatus::Running => &mut counts.running,
            JobStatus::Succeeded => &mut counts.succeeded,
            JobStatus::Failed => &mut counts.failed,
            JobStatus::Cancelled => &mut counts.cancelled,
        } += 1;
    }
    let unfinished = counts.queued + counts.running;
    v.progress = if total > 0 {
        progress / f64::from(total)
    } else {
        1.0
    };
    v.detail = Some(ProgressDetail {
        phase: "children".into(),
        done: u64::from(total - unfinished),
        total: u64::from(total),
        eta_s: None,
        metric: None,
    });
    (v.status, v.finished_ms) = match counts {
        _ if unfinished > 0 => (JobStatus::Running, None),
        Children { failed: 1.., .. } => (JobStatus::Failed, last_ms),
        Children { cancelled: 1.., .. } => (JobStatus::Cancelled, last_ms),
        _ => (JobStatus::Succeeded, last_ms.max(v.finished_ms)),
    };
    if counts.failed > 0 && unfinished == 0 {
        v.error = Some(format!("{} of its {total} jobs failed", counts.failed));
    }
    v.children = Some(counts);
    Ok(v)
}

fn view(j: JobRow) -> JobView {
    JobView {
        detail: j
            .progress_detail
            .as_deref()
            .and_then(|t| serde_json::from_str(t).ok()),
        params: serde_json::from_str(&j.params).unwrap_or_default(),
        result: j
            .result
            .as_deref()
            .and_then(|t| serde_json::from_str(t).ok()),
        id: j.id,
        kind: j.kind,
        status: j.status,
        progress: j.progress,
        policy_id: j.policy_id,
        attempts: j.attempts,
        cancel_requested: j.cancel_requested,
        error: j.error,
        created_ms: j.created_ms,
        started_ms: j.started_ms,
        heartbeat_ms: j.heartbeat_ms,
        finished_ms: j.finished_ms,
        worker: j.lease_owner,
        lease_until_ms: j.lease_until_ms,
        last_error: j.last_error,
        priority: j.priority,
        children: None,
    }
}

/// `POST /v1/jobs`: 202 with `Location` for a new job; with an `Idempotency-Key` already used,
/// 200 and the job it made.
pub async fn submit(
    _: Authorized,
    State(s): State<Arc<AppState>>,
    headers: HeaderMap,
    ApiJson(body): ApiJson<serde_json::Value>,
) -> Result<Response, ApiError> {
    let spec = parse_spec(body)?;
    let key = match headers.get("idempotency-key") {
        None => None,
        Some(v) => match v.to_str() {
            Ok(k) if !k.is_empty() && k.len() <= 200 => Some(k.to_owned()),
            _ => {
                return Err(ApiError::invalid(
                    "Idempotency-Key",
                    "the key must be 1 to 200 visible ASCII characters",
                ));
            }
        },
    };
    let (row, created) = s.queue.submit(spec, key.as_deref()).await?;
    let status = if created {
        StatusCode::ACCEPTED
    } else {
        StatusCode::OK
    };
    let location = format!("/v1/jobs/{}", row.id);
    Ok((status, [(header::LOCATION, location)], Json(view(row))).into_response())
}

/// What a job would cost, answered before it is queued.
#[derive(Serialize)]
pub struct Estimate {
    kind: &'static str,
    /// The spec as it would be queued: defaults filled in, the policy resolved to its id.
    spec: JobSpec,
    budget: Budget,
    /// Episodes a second of the latest finished evaluations (absent before any has run).
    rate_eps: Option<f64>,
    /// The job's episodes at that pace on one worker (absent without a rate or for PPO).
    eta_s: Option<f64>,
    /// Settings that give what a user rarely wants, said before the time is spent.
    warnings: Vec<String>,
}

/// Below this many updates a re-initialised head stays far below the Stage 1 head it replaces
/// (a few hundred updates leave it near random; the paper runs 1,500).
const SHORT_REINIT_UPDATES: u64 = 1000;

fn warnings(spec: &JobSpec) -> Vec<String> {
    let stage2 = match spec {
        JobSpec::Stage2(s) => &s.stage2,
        JobSpec::Sweep(s) => &s.stage2,
        _ => return vec![],
    };
    let mut out = vec![];
    let init = match stage2.init {
        HeadInit::FanIn => "fan_in",
        HeadInit::ParamCount => "param_count",
        HeadInit::Stage1 => return out,
    };
    if stage2.updates < SHORT_REINIT_UPDATES {
        out.push(format!(
            "the head is re-initialised (init {init}, as in the paper): after {} updates it is still far below the Stage 1 head it replaces (the paper runs 1,500); \"init\": \"stage1\" starts from the Stage 1 head instead",
            stage2.updates
        ));
    }
    out
}

/// The settings a job's spec takes where it leaves them out, part by part.
#[derive(Serialize)]
pub struct Defaults {
    evaluation: EvalConfig,
    stage2: Stage2Config,
    ppo: PpoConfig,
}

/// `GET /v1/jobs/defaults`: the configs' own defaults, what the UI's form starts from.
pub async fn defaults() -> Json<Defaults> {
    Json(Defaults {
        evaluation: EvalConfig::default(),
        stage2: Stage2Config::default(),
        ppo: PpoConfig::default(),
    })
}

/// `POST /v1/jobs/estimate`: the body of `POST /v1/jobs`, checked as a submission is, and what
/// it would roll out and for how long; nothing is queued.
pub async fn estimate(
    State(s): State<Arc<AppState>>,
    ApiJson(body): ApiJson<serde_json::Value>,
) -> Result<Json<Estimate>, ApiError> {
    let spec = s.queue.prepare(parse_spec(body)?).await?;
    let budget = spec.budget();
    let rate_eps = s.queue.measured_rate_eps().await?;
    let episodes = budget.training_episodes + budget.evaluation_episodes;
    let eta_s = rate_eps
        .filter(|_| episodes > 0)
        .map(|r| episodes as f64 / r);
    Ok(Json(Estimate {
        kind: spec.kind(),
        warnings: warnings(&spec),
        spec,
        budget,
        rate_eps,
        eta_s,
    }))
}

/// A job spec, read variant by variant so an error names its field's whole path (serde loses
/// the path inside an internally tagged enum).
fn parse_spec(mut body: serde_json::Value) -> Result<JobSpec, ApiError> {
    let kinds = "kind is one of evaluate, stage2, train, reproduce, sweep";
    let kind = match body.as_object_mut().map(|o| o.remove("kind")) {
        Some(Some(serde_json::Value::String(k))) => k,
        Some(_) => return Err(ApiError::invalid("kind", kinds)),
        None => return Err(ApiError::invalid("body", "a job is a JSON object")),
    };
    Ok(match kind.as_str() {
        "evaluate" => JobSpec::Evaluate(from_value(body)?),
        "stage2" => JobSpec::Stage2(from_value(body)?),
        "train" => JobSpec::Train(from_value(body)?),
        "reproduce" => JobSpec::Reproduce(from_value(body)?),
        "sweep" => JobSpec::Sweep(from_value(body)?),
        _ => return Err(ApiError::invalid("kind", kinds)),
    })
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ListQuery {
    before: Option<i64>,
    limit: Option<i64>,
    status: Option<String>,
}

pub async fn list(
    State(s): State<Arc<AppState>>,
    Query(q): Query<ListQuery>,
) -> Result<Json<Page<JobView>>, ApiError> {
    let limit = page_limit(q.limit)?;
    let status = q
        .status
        .map(|st| st.parse::<JobStatus>())
        .transpose()
        .map_err(|e| ApiError::invalid("status", e))?;
    let rows = s
        .library
        .store()
        .list_jobs(q.before.unwrap_or(0), limit + 1, status)
        .await?;
    let more = rows.len() as i64 > limit;
    let mut items = Vec::with_capacity(rows.len());
    for row in rows.into_iter().take(limit as usize) {
        items.push(as_sweep(&s, view(row)).await?);
    }
    let next = more.then(|| items.last().map(|j: &JobView| j.id)).flatten();
    Ok(Json(Page { items, next }))
}

async fn job(s: &AppState, id: i64) -> Result<JobRow, ApiError> {
    s.library
        .store()
        .job(id)
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("no job {id}")))
}

pub async fn get_one(
    State(s): State<Arc<AppState>>,
    Path(id): Path<i64>,
) -> Result<Json<JobView>, ApiError> {
    Ok(Json(as_sweep(&s, view(job(&s, id).await?)).await?))
}

pub async fn cancel(
    _: Authorized,
    State(s): State<Arc<AppState>>,
    Path(id): Path<i64>,
) -> Result<Json<JobView>, ApiError> {
    Ok(Json(view(s.queue.cancel(id).await?)))
}

pub async fn retry(
    _: Authorized,
    State(s): State<Arc<AppState>>,
    Path(id): Path<i64>,
) -> Result<Json<JobView>, ApiError> {
    Ok(Json(view(s.queue.retry(id).await?)))
}

fn sse_event(e: &JobEvent) -> Result<Event, Infallible> {
    // A job event is plain data; should it ever fail to serialise, say so in the stream.
    Ok(Event::default()
        .event("job")
        .json_data(e)
        .unwrap_or_else(|_| Event::default().comment("unserialisable event")))
}

/// Live events of every job until the service stops; a subscriber that falls behind skips
/// what it missed.
fn stream(s: &AppState) -> impl Stream<Item = JobEvent> + use<> {
    let live = BroadcastStream::new(s.queue.subscribe()).filter_map(|r| r.ok());
    futures_util::StreamExt::take_until(live, s.shutdown.clone().cancelled_owned())
}

/// Sent first on every stream, so the response's headers and a first byte reach the client at
/// once rather than with the first event or keep-alive.
fn opening() -> Result<Event, Infallible> {
    Ok(Event::default().comment("connected"))
}

/// `GET /v1/jobs/{id}/events`: the job's current state, then every change until it finishes
/// (the finishing event included); a finished job's stream sends its state and closes.
pub async fn events(
    State(s): State<Arc<AppState>>,
    Path(id): Path<i64>,
) -> Result<Sse<impl Stream<Item = Result<Event, Infallible>>>, ApiError> {
    // Subscribe before reading the row, so no change falls between the two.
    let live = stream(&s).filter(move |e| e.id == id);
    let first = event(&job(&s, id).await?);
    // Up to and including the first finishing event, ending as soon as it is sent (and at once
    // when the job had already finished).
    let live = Box::pin(live);
    let rest = futures_util::stream::unfold(
        (live, first.status.is_finished()),
        |(mut live, finished)| async move {
            if finished {
                return None;
            }
            let e = live.next().await?;
            let done = e.status.is_finished();
            Some((e, (live, done)))
        },
    );
    let all = tokio_stream::once(first).chain(rest).map(|e| sse_event(&e));
    Ok(Sse::new(tokio_stream::once(opening()).chain(all)).keep_alive(KeepAlive::default()))
}

/// `GET /v1/events`: every job's changes, for dashboards.
pub async fn all_events(
    State(s): State<Arc<AppState>>,
) -> Sse<impl Stream<Item = Result<Event, Infallible>>> {
    let all = stream(&s).map(|e| sse_event(&e));
    Sse::new(tokio_stream::once(opening()).chain(all)).keep_alive(KeepAlive::default())
}
