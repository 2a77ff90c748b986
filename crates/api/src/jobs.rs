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
use cptrl_jobs::{JobEvent, JobSpec, ProgressDetail, event};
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
    let items: Vec<JobView> = rows.into_iter().take(limit as usize).map(view).collect();
    let next = more.then(|| items.last().map(|j| j.id)).flatten();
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
    Ok(Json(view(job(&s, id).await?)))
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
