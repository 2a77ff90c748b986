//! The HTTP API (`/v1`, JSON, problem+json errors): the only module that knows HTTP and JSON
//! shapes. This first slice serves the policies found in the models folder: list and inspect
//! them, act on posted observations, score posted samples with the risk library, and the
//! operational probes. Storage, jobs and the UI build on it.

mod error;
mod observations;

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use axum::extract::{DefaultBodyLimit, FromRequest, Path as UrlPath, State};
use axum::routing::{get, post};
use axum::{Json, Router};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

pub use error::ApiError;
use observations::ObservationsInput;

use crate::policy::head::{select, softmax};
use crate::policy::{ActionMode, Policy};
use crate::risk::report::{RiskReport, RiskRequest, report};

/// JSON bodies whose rejections are [`ApiError`]s, so every error has the same shape.
#[derive(FromRequest)]
#[from_request(via(axum::Json), rejection(ApiError))]
pub struct ApiJson<T>(pub T);

/// Largest accepted request body (64 observations of 4×126×126 as JSON numbers fit).
pub const MAX_BODY_BYTES: usize = 64 << 20;

/// What the handlers share.
pub struct AppState {
    /// Loaded policies by SHA-256.
    pub policies: BTreeMap<String, Arc<Policy>>,
    /// Seeds sampled actions when a request gives no seed: every draw flows from a seed.
    next_seed: AtomicU64,
}

impl AppState {
    /// Loads every `*.onnx` directly in `models_dir` (sub-folders are not shipped models).
    pub fn from_models_dir(
        models_dir: &Path,
        seed: u64,
    ) -> Result<Self, crate::policy::PolicyError> {
        let mut policies = BTreeMap::new();
        if let Ok(entries) = std::fs::read_dir(models_dir) {
            let mut paths: Vec<_> = entries
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|x| x == "onnx"))
                .collect();
            paths.sort();
            for p in paths {
                let policy = Policy::load(&p, Default::default())?;
                policies.insert(policy.file.sha256.clone(), Arc::new(policy));
            }
        }
        Ok(Self {
            policies,
            next_seed: AtomicU64::new(seed),
        })
    }

    fn policy(&self, id: &str) -> Result<&Arc<Policy>, ApiError> {
        self.policies
            .get(id)
            .ok_or_else(|| ApiError::NotFound(format!("no policy {id:?}")))
    }
}

#[derive(Serialize)]
struct PolicyInfo {
    id: String,
    observation: [usize; 3],
    actions: usize,
    features: usize,
    lineage: crate::policy::Lineage,
    scenario: crate::sim::ScenarioConfig,
}

fn info(p: &Policy) -> PolicyInfo {
    let f = &p.file;
    PolicyInfo {
        id: f.sha256.clone(),
        observation: [f.frames, f.height_px, f.width_px],
        actions: f.actions,
        features: f.features,
        lineage: f.lineage.clone(),
        scenario: f.scenario.clone(),
    }
}

async fn list_policies(State(s): State<Arc<AppState>>) -> Json<Vec<PolicyInfo>> {
    Json(s.policies.values().map(|p| info(p)).collect())
}

async fn get_policy(
    State(s): State<Arc<AppState>>,
    UrlPath(id): UrlPath<String>,
) -> Result<Json<PolicyInfo>, ApiError> {
    Ok(Json(info(s.policy(&id)?)))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ActRequest {
    observations: ObservationsInput,
    #[serde(default)]
    mode: ActionMode,
    seed: Option<u64>,
}

#[derive(Serialize)]
struct ActOutput {
    action: usize,
    /// The action's velocity (m/s) in the robot's observation frame (goal up).
    velocity_mps: [f64; 2],
    probabilities: Vec<f32>,
    value: f32,
}

#[derive(Serialize)]
struct ActResponse {
    policy: String,
    mode: ActionMode,
    seed: u64,
    actions: Vec<ActOutput>,
}

async fn act(
    State(s): State<Arc<AppState>>,
    UrlPath(id): UrlPath<String>,
    ApiJson(req): ApiJson<ActRequest>,
) -> Result<Json<ActResponse>, ApiError> {
    let policy = Arc::clone(s.policy(&id)?);
    let f = &policy.file;
    let (obs, n) = req
        .observations
        .decode([f.frames, f.height_px, f.width_px])?;
    let seed = req
        .seed
        .unwrap_or_else(|| s.next_seed.fetch_add(1, Ordering::Relaxed));
    let mode = req.mode;
    // Inference is CPU work: off the async runtime.
    let out = tokio::task::spawn_blocking(move || -> Result<ActResponse, ApiError> {
        let out = policy
            .engine
            .run(&obs, n)
            .map_err(|e| ApiError::Internal(e.to_string()))?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let a = policy.file.actions;
        let actions = (0..n)
            .map(|k| {
                let logits = &out.logits[k * a..(k + 1) * a];
                let action = select(logits, mode, &mut rng);
                let v = policy
                    .file
                    .scenario
                    .actions
                    .velocity_mps(action)
                    .unwrap_or_default();
                ActOutput {
                    action,
                    velocity_mps: [v.x, v.y],
                    probabilities: softmax(logits),
                    value: out.value[k],
                }
            })
            .collect();
        Ok(ActResponse {
            policy: policy.file.sha256.clone(),
            mode,
            seed,
            actions,
        })
    })
    .await
    .map_err(|e| ApiError::Internal(e.to_string()))??;
    Ok(Json(out))
}

async fn risk(ApiJson(req): ApiJson<RiskRequest>) -> Result<Json<RiskReport>, ApiError> {
    report(&req)
        .map(Json)
        .map_err(|e| ApiError::invalid("samples", e.to_string()))
}

async fn livez() -> &'static str {
    "ok"
}

/// The API's routes, for a server or for `tower::ServiceExt::oneshot` in tests.
pub fn router(state: Arc<AppState>) -> Router {
    Router::new()
        .route("/livez", get(livez))
        .route("/readyz", get(livez))
        .route("/v1/policies", get(list_policies))
        .route("/v1/policies/{id}", get(get_policy))
        .route("/v1/policies/{id}/act", post(act))
        .route("/v1/risk", post(risk))
        .fallback(|| async { ApiError::NotFound("no such route".into()) })
        .layer(DefaultBodyLimit::max(MAX_BODY_BYTES))
        .with_state(state)
}

/// A bound server: its address, and a future that serves until `shutdown` resolves.
pub struct Server {
    pub local_addr: SocketAddr,
    listener: tokio::net::TcpListener,
    router: Router,
}

impl Server {
    pub async fn bind(addr: SocketAddr, state: Arc<AppState>) -> std::io::Result<Self> {
        let listener = tokio::net::TcpListener::bind(addr).await?;
        Ok(Self {
            local_addr: listener.local_addr()?,
            listener,
            router: router(state),
        })
    }

    pub async fn run_until_stopped(
        self,
        shutdown: impl std::future::Future<Output = ()> + Send + 'static,
    ) -> std::io::Result<()> {
        axum::serve(self.listener, self.router)
            .with_graceful_shutdown(shutdown)
            .await
    }
}
