//! Jobs: submit (idempotently), list, inspect, cancel, and watch live as Server-Sent Events.

use std::convert::Infallible;
use std::sync::Arc;

use axum::Json;
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use tokio_stream::wrappers::BroadcastStream;
use tokio_stream::{Stream, StreamExt};

use super::policies::{Page, page_limit};
use super::{ApiError, ApiJson, AppState, Authorized};
use crate::jobs::{JobEvent, JobSpec, ProgressDetail, event};
use crate::store::{JobRow, JobStatus};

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
    }
}

/// `POST /v1/jobs`: 202 with `Location` for a new job; with an `Idempotency-Key` already used,
/// 200 and the job it made.
pub async fn submit(
    _: Authorized,
    State(s): State<Arc<AppState>>,
    headers: HeaderMap,
    ApiJson(spec): ApiJson<JobSpec>,
) -> Result<Response, ApiError> {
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

fn sse_event(e: &JobEvent) -> Result<Event, Infallible> {
    Ok(Event::default()
        .event("job")
        .json_data(e)
        .expect("events serialise"))
}

/// Live events of every job; a subscriber that falls behind skips what it missed.
fn stream(s: &AppState) -> impl Stream<Item = JobEvent> + use<> {
    BroadcastStream::new(s.queue.subscribe()).filter_map(|r| r.ok())
}

/// `GET /v1/jobs/{id}/events`: the job's current state, then every change until it finishes.
pub async fn events(
    State(s): State<Arc<AppState>>,
    Path(id): Path<i64>,
) -> Result<Sse<impl Stream<Item = Result<Event, Infallible>>>, ApiError> {
    // Subscribe before reading the row, so no change falls between the two.
    let live = stream(&s).filter(move |e| e.id == id);
    let first = event(&job(&s, id).await?);
    let done = first.status.is_finished();
    let live = live.take_while(|e| !e.status.is_finished());
    // The finishing event itself is sent too: take_while drops it, so it is re-read below.
    let s2 = Arc::clone(&s);
    let tail = tokio_stream::once(()).then(move |_| {
        let s2 = Arc::clone(&s2);
        async move {
            s2.library
                .store()
                .job(id)
                .await
                .ok()
                .flatten()
                .map(|j| event(&j))
        }
    });
    let all = tokio_stream::once(Some(first))
        .chain(live.map(Some).chain(tail).take_while(move |_| !done))
        .filter_map(|e| e)
        .map(|e| sse_event(&e));
    Ok(Sse::new(all).keep_alive(KeepAlive::default()))
}

/// `GET /v1/events`: every job's changes, for dashboards.
pub async fn all_events(
    State(s): State<Arc<AppState>>,
) -> Sse<impl Stream<Item = Result<Event, Infallible>>> {
    Sse::new(stream(&s).map(|e| sse_event(&e))).keep_alive(KeepAlive::default())
}
