//! The Open Inference Protocol (KServe "V2", as Triton, KServe, MLServer and OpenVINO Model Server
//! speak it) over HTTP, beside `/v1`: health, server and model metadata, inference with JSON
//! tensors or the binary tensor data extension, the model repository index and per-model
//! statistics. Errors are the protocol's `{"error": "…"}`. See `docs/API.md`.
//!
//! A model's name is a policy id or an alias. Its versions are its lineage, newest first: the
//! policy the name resolves to, then its parent, and so on (a Stage 2 child's version list ends
//! with the Stage 1 policy it was trained from). A version is named by policy id, so a client
//! that pins one keeps getting that policy after the alias moves.
//!
//! Inference joins the same dynamic batches as `/v1` act, and `logits` are computed by the same
//! head from the engine's `features`, so both routes give the same numbers.

mod repository;
mod request;
mod response;
mod stats;
#[cfg(test)]
mod tests;

pub use repository::repository_index;

use std::sync::Arc;
use std::time::Instant;

use super::trace::ServerTiming;

use axum::Json;
use axum::body::Body;
use axum::extract::State;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use serde_json::json;

use super::extract::{ApiPath, require_content_type};
use super::observations::{Received, checked_limit, decode_body, whole_limit};
use super::{ApiError, AppState};
use cptrl_policy::Policy;
pub use stats::Stats;

/// The binary tensor data extension's header: the length of the JSON before the raw bytes.
pub const HEADER_LENGTH: &str = "inference-header-content-length";
/// Most policies a lineage walk follows (a guard against a cycle in hand-edited data).
const MAX_LINEAGE: usize = 64;

/// The extensions this server implements, as `GET /v2` lists them.
const EXTENSIONS: &[&str] = &[
    "binary_tensor_data",
    "model_configuration",
    "model_repository",
    "statistics",
];

/// An input tensor's element type.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Datatype {
    Fp32,
    /// Pixels 0–255, scaled by 1/255 as `/v1`'s `u8_base64`.
    Uint8,
}

impl Datatype {
    fn bytes(self) -> usize {
        match self {
            Datatype::Fp32 => 4,
            Datatype::Uint8 => 1,
        }
    }
    fn name(self) -> &'static str {
        match self {
            Datatype::Fp32 => "FP32",
            Datatype::Uint8 => "UINT8",
        }
    }
}

/// The model's outputs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OutputName {
    Logits,
    Value,
    Features,
}

impl OutputName {
    const ALL: [OutputName; 3] = [OutputName::Logits, OutputName::Value, OutputName::Features];

    fn as_str(self) -> &'static str {
        match self {
            OutputName::Logits => "logits",
            OutputName::Value => "value",
            OutputName::Features => "features",
        }
    }
}

/// An error as the protocol answers it: `{"error": "…"}` with the status `/v1` would give,
/// except that an invalid request is the protocol's 400 rather than 422.
pub struct V2Error(pub ApiError);

impl From<ApiError> for V2Error {
    fn from(e: ApiError) -> Self {
        V2Error(e)
    }
}

impl IntoResponse for V2Error {
    fn into_response(self) -> Response {
        let e = self.0;
        e.log_internal();
        let status = match &e {
            ApiError::Invalid { .. } => StatusCode::BAD_REQUEST,
            other => other.status(),
        };
        let message = match &e {
            ApiError::Invalid { field, detail } => format!("{field}: {detail}"),
            other => other.to_string(),
        };
        (status, Json(json!({ "error": message }))).into_response()
    }
}

/// `GET /v2/health/live`.
pub async fn live() -> Response {
    Json(json!({ "live": true })).into_response()
}

/// `GET /v2/health/ready`: 200 once the shipped models are imported and warm, else 400 (the
/// protocol's "4xx is false").
pub async fn ready(State(s): State<Arc<AppState>>) -> Response {
    if s.ready.load(std::sync::atomic::Ordering::SeqCst) {
        Json(json!({ "ready": true })).into_response()
    } else {
        (
            StatusCode::BAD_REQUEST,
            Json(json!({ "error": "the service is not ready yet" })),
        )
            .into_response()
    }
}

/// `GET /v2`.
pub async fn server_metadata() -> Response {
    Json(json!({
        "name": "cptrl",
        "version": env!("CARGO_PKG_VERSION"),
        "extensions": EXTENSIONS,
    }))
    .into_response()
}

/// The policy a model name (and version) designates.
struct Model {
    /// The policy id that runs.
    id: String,
    policy: Arc<Policy>,
}

/// The policy ids of `id`'s lineage, `id` first, as far as the store holds them.
async fn lineage(s: &AppState, id: &str) -> Result<Vec<String>, ApiError> {
    let store = s.library.store();
    let mut out = vec![id.to_owned()];
    let mut row = store.policy(id).await?;
    while let Some(parent) = row.and_then(|r| r.parent_id) {
        if out.contains(&parent) || out.len() == MAX_LINEAGE {
            break;
        }
        row = store.policy(&parent).await?;
        if row.is_some() {
            out.push(parent);
        }
    }
    Ok(out)
}

async fn model(s: &AppState, name: &str, version: Option<&str>) -> Result<Model, ApiError> {
    let head = s.library.resolve(name).await?;
    let id = match version {
        None => head,
        Some(v) => {
            let versions = lineage(s, &head).await?;
            if !versions.iter().any(|id| id == v) {
                return Err(ApiError::NotFound(format!(
                    "model {name:?} has no version {v:?}: its versions are its lineage, {versions:?}"
                )));
            }
            v.to_owned()
        }
    };
    let policy = s.library.get(&id).await?;
    Ok(Model { id, policy })
}

/// `{name}` and, on the `/versions/{version}` routes, `{version}`: one handler serves both.
#[derive(Deserialize)]
pub struct ModelPath {
    name: String,
    version: Option<String>,
}

#[derive(Serialize)]
struct TensorMetadata {
    name: &'static str,
    datatype: &'static str,
    shape: Vec<i64>,
}

async fn metadata(s: &AppState, name: &str, version: Option<&str>) -> Result<Response, ApiError> {
    let m = model(s, name, version).await?;
    let versions = match version {
        Some(v) => vec![v.to_owned()],
        None => lineage(s, &m.id).await?,
    };
    let f = &m.policy.file;
    let obs = TensorMetadata {
        name: "obs",
        datatype: "FP32",
        shape: vec![
            -1,
            f.frames() as i64,
            f.height_px() as i64,
            f.width_px() as i64,
        ],
    };
    let out = |name, width: usize| TensorMetadata {
        name,
        datatype: "FP32",
        shape: vec![-1, width as i64],
    };
    Ok(Json(json!({
        "name": name,
        "versions": versions,
        "platform": "onnx",
        "inputs": [obs],
        "outputs": [out("logits", f.actions()), out("value", 1), out("features", f.features())],
        "parameters": { "engine": m.policy.engine.name(), "uint8_scale": "1/255" },
    }))
    .into_response())
}

/// The model configuration extension's answer, in Triton's `ModelConfig` JSON: the batch
/// dimension left out of `dims` because `max_batch_size` is positive, the batch `/v2` infer
/// takes at most.
async fn config(s: &AppState, p: ModelPath) -> Result<Response, ApiError> {
    let (name, version) = (p.name.as_str(), p.version.as_deref());
    let m = model(s, name, version).await?;
    let f = &m.policy.file;
    let tensor = |name: &str, dims: &[usize]| json!({ "name": name, "data_type": "TYPE_FP32", "dims": dims });
    Ok(Json(json!({
        "name": name,
        "platform": "onnxruntime_onnx",
        "max_batch_size": crate::observations::MAX_BATCH,
        "input": [tensor("obs", &f.chw())],
        "output": [
            tensor("logits", &[f.actions()]),
            tensor("value", &[1]),
            tensor("features", &[f.features()]),
        ],
        "dynamic_batching": {},
        "parameters": { "engine": { "string_value": m.policy.engine.name() } },
    }))
    .into_response())
}

/// `GET /v2/models/{name}[/versions/{version}]/config`: the model configuration extension
/// (tritonclient's `get_model_config`).
pub async fn model_config(
    State(s): State<Arc<AppState>>,
    p: Result<ApiPath<ModelPath>, ApiError>,
) -> Result<Response, V2Error> {
    Ok(config(&s, p?.0).await?)
}

/// `GET /v2/models/{name}[/versions/{version}]`.
pub async fn model_metadata(
    State(s): State<Arc<AppState>>,
    p: Result<ApiPath<ModelPath>, ApiError>,
) -> Result<Response, V2Error> {
    let p = p?.0;
    Ok(metadata(&s, &p.name, p.version.as_deref()).await?)
}

/// `GET /v2/models/{name}[/versions/{version}]/ready`: 200 when the model loads, 404 when
/// there is none.
pub async fn model_ready(
    State(s): State<Arc<AppState>>,
    p: Result<ApiPath<ModelPath>, ApiError>,
) -> Result<Json<serde_json::Value>, V2Error> {
    let p = p?.0;
    model(&s, &p.name, p.version.as_deref()).await?;
    Ok(Json(json!({ "name": p.name, "ready": true })))
}

/// `POST /v2/models/{name}[/versions/{version}]/infer`.
pub async fn infer(
    State(s): State<Arc<AppState>>,
    p: Result<ApiPath<ModelPath>, ApiError>,
    headers: HeaderMap,
    body: Body,
) -> Result<Response, V2Error> {
    let ApiPath(p) = p?;
    Ok(run_infer(&s, &p.name, p.version.as_deref(), &headers, body).await)
}

async fn run_infer(
    s: &AppState,
    name: &str,
    version: Option<&str>,
    headers: &HeaderMap,
    body: Body,
) -> Response {
    let start = Instant::now();
    let m = match model(s, name, version).await {
        Ok(m) => m,
        Err(e) => return V2Error(e).into_response(),
    };
    match infer_on(s, name, version, &m, headers, body).await {
        Ok((response, n, compute)) => {
            s.v2_stats.success(&m.id, n, start.elapsed(), compute);
            response
        }
        Err(e) => {
            s.v2_stats.failure(&m.id, start.elapsed());
            V2Error(e).into_response()
        }
    }
}

/// A body's media type: JSON, raw bytes under the binary extension, or none (Triton's
/// clients send none); the form types a cross-site page could post are refused.
fn check_media_type(headers: &HeaderMap) -> Result<(), ApiError> {
    if !headers.contains_key(header::CONTENT_TYPE) {
        return Ok(());
    }
    require_content_type(headers, &["application/json", "application/octet-stream"])
}

fn header_length(headers: &HeaderMap, limit: usize) -> Result<Option<u64>, ApiError> {
    let Some(v) = headers.get(HEADER_LENGTH) else {
        return Ok(None);
    };
    let len = v
        .to_str()
        .ok()
        .and_then(|v| v.trim().parse::<u64>().ok())
        .ok_or_else(|| {
            ApiError::invalid(
                "Inference-Header-Content-Length",
                "must be the JSON header's length in bytes",
            )
        })?;
    if len > limit as u64 {
        return Err(ApiError::TooLarge);
    }
    Ok(Some(len))
}

/// Decodes, runs and encodes one request; returns the response, its batch size and the time
/// spent in the engine.
async fn infer_on(
    s: &AppState,
    name: &str,
    version: Option<&str>,
    m: &Model,
    headers: &HeaderMap,
    body: Body,
) -> Result<(Response, usize, std::time::Duration), ApiError> {
    check_media_type(headers)?;
    let f = &m.policy.file;
    let chw = f.chw();
    let limit = checked_limit(chw, headers)?;
    let header_len = header_length(headers, limit)?;
    let permit = s
        .act_decodes
        .acquire()
        .await
        .map_err(|_| ApiError::Unavailable)?;
    let decoding = Instant::now();
    let mut req = decode_body(
        body,
        limit,
        whole_limit(chw),
        move |received| match received {
            Received::Whole(bytes) => request::decode_infer(&mut bytes.as_slice(), header_len, chw),
            Received::Streamed(mut r) => request::decode_infer(&mut r, header_len, chw),
        },
    )
    .await?;
    drop(permit);
    let decode = decoding.elapsed();
    check_named(&req, name, version)?;
    let n = req.n;
    let engine_start = Instant::now();
    let served = s
        .batcher(&m.policy)
        .run(std::mem::take(&mut req.obs), n)
        .await
        .map_err(|e| ApiError::internal("the engine", e))?;
    let compute = engine_start.elapsed();
    let timing = ServerTiming::default()
        .with("decode", decode)
        .with("queue", served.queue)
        .with("engine", served.engine);
    let out = served.outputs;
    let policy = Arc::clone(&m.policy);
    let (model_name, version) = (name.to_owned(), m.id.clone());
    // The head and the encoding are CPU work proportional to the batch: off the runtime.
    let encoded = tokio::task::spawn_blocking(move || {
        encode_outputs(
            &policy,
            &out,
            &req.outputs,
            &model_name,
            &version,
            req.id.as_deref(),
        )
    })
    .await
    .map_err(|e| ApiError::internal("the response encoder", e))?;
    Ok((
        (timing, binary_response(encoded)).into_response(),
        n,
        compute,
    ))
}

/// The requested outputs of `out`, encoded as asked (JSON or binary).
fn encode_outputs(
    policy: &Policy,
    out: &cptrl_policy::Outputs,
    outputs: &[(OutputName, bool)],
    model_name: &str,
    version: &str,
    id: Option<&str>,
) -> response::Encoded {
    let n = out.n;
    let tensors: Vec<response::Tensor> = outputs
        .iter()
        .map(|&(name, binary)| {
            let (width, values) = match name {
                OutputName::Logits => {
                    (policy.file.actions(), head_logits(policy, &out.features, n))
                }
                OutputName::Value => (1, out.value.clone()),
                OutputName::Features => (policy.file.features(), out.features.clone()),
            };
            response::Tensor {
                name,
                width,
                values,
                binary,
            }
        })
        .collect();
    response::encode(model_name, version, id, n, &tensors)
}

/// A body that names a model or version (KServe's client names the model) must name the
/// path's.
fn check_named(
    req: &request::InferRequest,
    name: &str,
    version: Option<&str>,
) -> Result<(), ApiError> {
    if let Some(n) = req.model_name.as_deref().filter(|n| *n != name) {
        return Err(ApiError::invalid(
            "model_name",
            format!("the body names model {n:?} and the path {name:?}"),
        ));
    }
    if let Some(v) = req.model_version.as_deref().filter(|v| Some(*v) != version) {
        return Err(ApiError::invalid(
            "model_version",
            match version {
                Some(p) => format!("the body names version {v:?} and the path {p:?}"),
                None => format!(
                    "the body names version {v:?} and the path none: pin a version in the path (/versions/{{version}})"
                ),
            },
        ));
    }
    Ok(())
}

/// The logits `/v1` act computes: the policy's head on the engine's features.
fn head_logits(policy: &Policy, features: &[f32], n: usize) -> Vec<f32> {
    let f = policy.file.features();
    (0..n)
        .flat_map(|k| policy.head.logits(&features[k * f..(k + 1) * f]))
        .collect()
}

fn binary_response(e: response::Encoded) -> Response {
    let mut r = Response::new(Body::from(e.body));
    let h = r.headers_mut();
    match e.header_len {
        Some(len) => {
            h.insert(
                header::CONTENT_TYPE,
                HeaderValue::from_static("application/octet-stream"),
            );
            h.insert(HEADER_LENGTH, HeaderValue::from(len));
        }
        None => {
            h.insert(
                header::CONTENT_TYPE,
                HeaderValue::from_static("application/json"),
            );
        }
    }
    r
}

/// `GET /v2/models/stats`: every model served through `/v2` since the process started.
pub async fn all_stats(State(s): State<Arc<AppState>>) -> Response {
    Json(json!({ "model_stats": s.v2_stats.all() })).into_response()
}

/// `GET /v2/models/{name}[/versions/{version}]/stats`.
pub async fn model_stats(
    State(s): State<Arc<AppState>>,
    p: Result<ApiPath<ModelPath>, ApiError>,
) -> Result<Json<serde_json::Value>, V2Error> {
    let p = p?.0;
    let id = match p.version.as_deref() {
        None => s.library.resolve(&p.name).await.map_err(ApiError::from)?,
        version => model(&s, &p.name, version).await?.id,
    };
    Ok(Json(
        json!({ "model_stats": [s.v2_stats.of(&p.name, &id)] }),
    ))
}
