//! Policies: upload, list, inspect, download, delete, aliases, and acting on posted
//! observations (acting on posted scenes is [`super::scene`]).

use std::sync::Arc;
use std::sync::atomic::Ordering;

use axum::Json;
use axum::body::{Body, Bytes};
use axum::extract::State;
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::extract::{body_rejection, require_content_type};
use super::observations::{checked_limit, read_act};
use super::trace::ServerTiming;
use super::{ApiError, ApiJson, ApiPath as Path, ApiQuery as Query, AppState, Authorized};
use cptrl_policy::head::{select, softmax};
use cptrl_policy::{ActionMode, Policy};
use cptrl_sim::Vec2;
use cptrl_store::{AliasRow, Cascade, PolicyQuery, PolicyRow};

/// A policy as the API shows it (the store's row, shaped for the wire here).
#[derive(Serialize)]
pub struct PolicyView {
    /// The list's cursor, not shown.
    #[serde(skip)]
    seq: i64,
    id: String,
    name: String,
    size_bytes: i64,
    stage: String,
    objective: Option<String>,
    parent_id: Option<String>,
    job_id: Option<i64>,
    created_ms: i64,
    aliases: Vec<String>,
    #[serde(flatten)]
    description: serde_json::Value,
}

async fn view(s: &AppState, row: PolicyRow) -> Result<PolicyView, ApiError> {
    let aliases = s.library.store().aliases().await?;
    view_with(row, &aliases)
}

/// The view of `row` given every alias (read once per request, however many policies it shows).
fn view_with(row: PolicyRow, all_aliases: &[AliasRow]) -> Result<PolicyView, ApiError> {
    let aliases = all_aliases
        .iter()
        .filter(|a| a.policy_id == row.id)
        .map(|a| a.name.clone())
        .collect();
    let description = serde_json::from_str(&row.info)
        .map_err(|e| ApiError::internal("a stored policy's description", e))?;
    Ok(PolicyView {
        seq: row.seq,
        id: row.id,
        name: row.name,
        size_bytes: row.size_bytes,
        stage: row.stage,
        objective: row.objective,
        parent_id: row.parent_id,
        job_id: row.job_id,
        created_ms: row.created_ms,
        aliases,
        description,
    })
}

async fn row_of(s: &AppState, id_or_alias: &str) -> Result<PolicyRow, ApiError> {
    let id = s.library.resolve(id_or_alias).await?;
    s.library
        .store()
        .policy(&id)
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("no policy {id:?}")))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ListQuery {
    /// Cursor from the previous page's `next`.
    after: Option<i64>,
    limit: Option<i64>,
    /// Stage 2 objective label (`AVG`, `CPT`, `CVaR_0.25`).
    objective: Option<String>,
    /// Parent policy id.
    parent: Option<String>,
    /// The policies of this name (names need not be unique).
    name: Option<String>,
}

pub const MAX_PAGE: i64 = 200;

/// A page size: 50 unless asked, at most [`MAX_PAGE`].
pub fn page_limit(limit: Option<i64>) -> Result<i64, ApiError> {
    let limit = limit.unwrap_or(50);
    if !(1..=MAX_PAGE).contains(&limit) {
        return Err(ApiError::invalid(
            "limit",
            format!("limit must be in 1..={MAX_PAGE}, got {limit}"),
        ));
    }
    Ok(limit)
}

#[derive(Serialize)]
pub struct Page<T> {
    pub items: Vec<T>,
    /// Pass as `after` (policies) or `before` (jobs) for the next page; absent on the last.
    pub next: Option<i64>,
}

pub async fn list(
    State(s): State<Arc<AppState>>,
    Query(q): Query<ListQuery>,
) -> Result<Json<Page<PolicyView>>, ApiError> {
    let limit = page_limit(q.limit)?;
    let rows = s
        .library
        .store()
        .list_policies(&PolicyQuery {
            after: q.after.unwrap_or(0),
            limit: limit + 1,
            objective: q.objective,
            parent_id: q.parent,
            name: q.name,
        })
        .await?;
    let more = rows.len() as i64 > limit;
    let aliases = s.library.store().aliases().await?;
    let items = rows
        .into_iter()
        .take(limit as usize)
        .map(|r| view_with(r, &aliases))
        .collect::<Result<Vec<_>, _>>()?;
    let next = more.then(|| items.last().map(|v| v.seq)).flatten();
    Ok(Json(Page { items, next }))
}

pub async fn get_one(
    State(s): State<Arc<AppState>>,
    Path(id): Path<String>,
) -> Result<Json<PolicyView>, ApiError> {
    let row = row_of(&s, &id).await?;
    Ok(Json(view(&s, row).await?))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UploadQuery {
    name: Option<String>,
}

/// `POST /v1/policies` with the ONNX file as the body: 201 when new, 200 when the same bytes
/// were uploaded before (the SHA-256 is the identity).
pub async fn upload(
    _: Authorized,
    State(s): State<Arc<AppState>>,
    Query(q): Query<UploadQuery>,
    headers: HeaderMap,
    body: Result<Bytes, axum::extract::rejection::BytesRejection>,
) -> Result<Response, ApiError> {
    require_content_type(&headers, &["application/octet-stream"])?;
    let body = body.map_err(body_rejection)?;
    if body.is_empty() {
        return Err(ApiError::invalid("body", "the body must be an ONNX file"));
    }
    let name = q.name.unwrap_or_else(|| "uploaded".into());
    if name.is_empty() || name.chars().count() > 200 {
        return Err(ApiError::invalid(
            "name",
            "name must be 1 to 200 characters",
        ));
    }
    let (row, created) = s.library.import(body.to_vec(), &name, None).await?;
    let location = format!("/v1/policies/{}", row.id);
    let status = if created {
        StatusCode::CREATED
    } else {
        StatusCode::OK
    };
    let v = view(&s, row).await?;
    Ok((status, [(header::LOCATION, location)], Json(v)).into_response())
}

pub async fn download(
    State(s): State<Arc<AppState>>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let row = row_of(&s, &id).await?;
    let bytes = s
        .library
        .store()
        .policy_onnx(&row.id)
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("no policy {id:?}")))?;
    let disposition = format!("attachment; filename=\"{}.onnx\"", &row.id[..16]);
    Ok((
        [
            (header::CONTENT_TYPE, "application/octet-stream".to_string()),
            (header::CONTENT_DISPOSITION, disposition),
        ],
        bytes,
    )
        .into_response())
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeleteQuery {
    /// `evaluations`: the policy's evaluations go with it (refused without).
    cascade: Option<String>,
}

/// `DELETE /v1/policies/{id}`: by whole id only, and its evaluations only when asked.
pub async fn delete(
    _: Authorized,
    State(s): State<Arc<AppState>>,
    Path(id): Path<String>,
    Query(q): Query<DeleteQuery>,
) -> Result<StatusCode, ApiError> {
    let cascade = match q.cascade.as_deref() {
        None => Cascade::None,
        Some("evaluations") => Cascade::Evaluations,
        Some(other) => {
            return Err(ApiError::invalid(
                "cascade",
                format!("cascade may only be \"evaluations\", got {other:?}"),
            ));
        }
    };
    s.library.store().delete_policy(&id, cascade).await?;
    s.library.forget(&id);
    Ok(StatusCode::NO_CONTENT)
}

/// An alias as the API shows it.
#[derive(Serialize)]
pub struct AliasView {
    name: String,
    policy_id: String,
    updated_ms: i64,
}

impl From<AliasRow> for AliasView {
    fn from(a: AliasRow) -> Self {
        Self {
            name: a.name,
            policy_id: a.policy_id,
            updated_ms: a.updated_ms,
        }
    }
}

pub async fn list_aliases(
    State(s): State<Arc<AppState>>,
) -> Result<Json<Vec<AliasView>>, ApiError> {
    let rows = s.library.store().aliases().await?;
    Ok(Json(rows.into_iter().map(AliasView::from).collect()))
}

pub async fn get_alias(
    State(s): State<Arc<AppState>>,
    Path(name): Path<String>,
) -> Result<Json<AliasView>, ApiError> {
    let row = s.library.store().alias(&name).await?;
    let row = row.ok_or_else(|| ApiError::NotFound(format!("no alias {name:?}")))?;
    Ok(Json(row.into()))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AliasBody {
    /// Policy id, or another alias (resolved now).
    policy: String,
}

fn check_alias(name: &str) -> Result<(), ApiError> {
    let ok_chars = name
        .bytes()
        .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-' || b == b'_');
    let looks_like_id = name.len() == 64 && name.bytes().all(|b| b.is_ascii_hexdigit());
    if name.is_empty() || name.len() > 64 || !ok_chars || looks_like_id {
        return Err(ApiError::invalid(
            "name",
            "an alias is 1 to 64 characters of a-z, 0-9, '-' and '_', and not a 64-digit hex id",
        ));
    }
    Ok(())
}

pub async fn put_alias(
    _: Authorized,
    State(s): State<Arc<AppState>>,
    Path(name): Path<String>,
    ApiJson(body): ApiJson<AliasBody>,
) -> Result<Json<AliasView>, ApiError> {
    check_alias(&name)?;
    let id = s
        .library
        .resolve(&body.policy)
        .await
        .map_err(|e| ApiError::invalid("policy", e.to_string()))?;
    Ok(Json(s.library.store().set_alias(&name, &id).await?.into()))
}

pub async fn delete_alias(
    _: Authorized,
    State(s): State<Arc<AppState>>,
    Path(name): Path<String>,
) -> Result<StatusCode, ApiError> {
    if s.library.store().delete_alias(&name).await? {
        Ok(StatusCode::NO_CONTENT)
    } else {
        Err(ApiError::NotFound(format!("no alias {name:?}")))
    }
}

#[derive(Serialize)]
pub struct ActOutput {
    action: usize,
    /// The action's velocity (m/s): in the observation frame for `act` (goal up), in the world
    /// frame for `act-scene`.
    velocity_mps: [f64; 2],
    probabilities: Vec<f32>,
    value: f32,
}

#[derive(Serialize)]
pub struct ActResponse {
    policy: String,
    mode: ActionMode,
    seed: u64,
    actions: Vec<ActOutput>,
}

/// Runs `n` observations through `policy` and picks actions; `to_world` maps an observation-frame
/// velocity to the answer's frame. The timing holds the wait for the batch and the engine call.
pub(super) async fn decide(
    s: &AppState,
    policy: Arc<Policy>,
    obs: Vec<f32>,
    n: usize,
    mode: ActionMode,
    seed: Option<u64>,
    to_world: impl Fn(Vec2) -> Vec2,
) -> Result<(ServerTiming, ActResponse), ApiError> {
    let seed = seed.unwrap_or_else(|| s.next_seed.fetch_add(1, Ordering::Relaxed));
    let served = s
        .batcher(&policy)
        .run(obs, n)
        .await
        .map_err(|e| ApiError::internal("the engine", e))?;
    let timing = ServerTiming::default()
        .with("queue", served.queue)
        .with("engine", served.engine);
    let out = served.outputs;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let f = policy.file.features();
    let actions = (0..n)
        .map(|k| {
            // The head runs in nalgebra, like Stage 2's rollouts, so served actions equal them.
            let logits = policy.head.logits(&out.features[k * f..(k + 1) * f]);
            let action = select(&logits, mode, &mut rng);
            let v = policy
                .file
                .scenario()
                .actions
                .velocity_mps(action)
                .unwrap_or_default();
            let w = to_world(v);
            ActOutput {
                action,
                velocity_mps: [w.x, w.y],
                probabilities: softmax(&logits),
                value: out.value[k],
            }
        })
        .collect();
    let response = ActResponse {
        policy: policy.file.sha256().to_string(),
        mode,
        seed,
        actions,
    };
    Ok((timing, response))
}

/// `POST /v1/policies/{id}/act`: the body is decoded as it arrives, against the model's
/// shape, and refused at the first value past a full batch (`observations`).
pub async fn act(
    State(s): State<Arc<AppState>>,
    Path(id): Path<String>,
    headers: HeaderMap,
    body: Body,
) -> Result<(ServerTiming, Json<ActResponse>), ApiError> {
    require_content_type(&headers, &["application/json"])?;
    let id = s.library.resolve(&id).await?;
    let policy = s.library.get(&id).await?;
    let f = &policy.file;
    let chw = f.chw();
    let limit = checked_limit(chw, &headers)?;
    let permit = s
        .act_decodes
        .acquire()
        .await
        .map_err(|_| ApiError::Unavailable)?;
    let started = std::time::Instant::now();
    let req = read_act(body, limit, chw).await?;
    drop(permit);
    let decode = started.elapsed();
    let (timing, response) = decide(&s, policy, req.obs, req.n, req.mode, req.seed, |v| v).await?;
    Ok((
        ServerTiming::default()
            .with("decode", decode)
            .extend(timing),
        Json(response),
    ))
}
