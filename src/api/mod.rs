//! The HTTP API (`/v1`, JSON, RFC 9457 problem+json errors) and the browser UI's files: the only
//! module that knows HTTP and JSON shapes. Handlers are thin: they validate, call the library,
//! the queue or the risk maths, and shape the answer. See `docs/API.md`.

mod error;
mod evaluations;
mod jobs;
mod metrics;
mod observations;
mod policies;
mod ui;

use std::collections::HashMap;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use axum::extract::{DefaultBodyLimit, FromRequest, FromRequestParts, State};
use axum::http::request::Parts;
use axum::http::{StatusCode, header};
use axum::response::IntoResponse;
use axum::routing::{get, post, put};
use axum::{Json, Router};
use sha2::Digest;

pub use error::ApiError;

use crate::jobs::{Library, Queue, QueueConfig};
use crate::policy::batch::{BatchConfig, Batcher};
use crate::policy::{EngineKind, Policy};
use crate::risk::report::{RiskReport, RiskRequest, report};
use crate::store::Store;

/// JSON bodies whose rejections are [`ApiError`]s, so every error has the same shape.
#[derive(FromRequest)]
#[from_request(via(axum::Json), rejection(ApiError))]
pub struct ApiJson<T>(pub T);

/// Largest body of the routes that carry models or observations (uploads, act).
pub const MAX_BODY_BYTES: usize = 64 << 20;
/// Largest body of every other route.
pub const SMALL_BODY_BYTES: usize = 1 << 20;

/// How the service runs.
#[derive(Clone, Debug)]
pub struct ServiceConfig {
    pub db: PathBuf,
    /// Shipped models imported at start-up (top-level `*.onnx`).
    pub models_dir: PathBuf,
    pub workers: usize,
    /// Bearer token for state-changing endpoints; `None` leaves them open (loopback only).
    pub token: Option<String>,
    pub engine: EngineKind,
    /// Seeds sampled actions of requests that bring no seed.
    pub seed: u64,
    /// Episodes an evaluation job commits at a time (what a crash can lose at most).
    pub chunk_episodes: usize,
    /// How concurrent act requests for one policy are batched.
    pub batch: BatchConfig,
}

/// What the handlers share.
pub struct AppState {
    pub library: Arc<Library>,
    pub queue: Arc<Queue>,
    token: Option<String>,
    ready: AtomicBool,
    next_seed: AtomicU64,
    metrics: Arc<metrics::Metrics>,
    batch: BatchConfig,
    batchers: Mutex<HashMap<String, Arc<Batcher>>>,
}

impl AppState {
    /// The batcher of a loaded policy's engine, made on first use.
    fn batcher(&self, policy: &Policy) -> Arc<Batcher> {
        let mut all = self.batchers.lock().expect("batchers lock");
        if let Some(b) = all.get(&policy.file.sha256) {
            return Arc::clone(b);
        }
        let metrics = Arc::clone(&self.metrics);
        let b = Arc::new(Batcher::new(
            Arc::clone(&policy.engine),
            self.batch,
            move |n| metrics.act_batch.observe(n as f64),
        ));
        all.insert(policy.file.sha256.clone(), Arc::clone(&b));
        b
    }
}

/// The running service: state, job workers, and the start-up import.
pub struct Service {
    pub state: Arc<AppState>,
    workers: Vec<tokio::task::JoinHandle<()>>,
    startup: tokio::task::JoinHandle<()>,
}

#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error(transparent)]
    Store(#[from] crate::store::StoreError),
    #[error(transparent)]
    Jobs(#[from] crate::jobs::JobError),
}

impl Service {
    /// Opens the database (applying migrations), starts the job workers (resuming orphaned
    /// jobs), and in the background imports the shipped models and warms each up with one
    /// inference — `/readyz` says when that is done.
    pub async fn start(cfg: ServiceConfig) -> Result<Self, ServiceError> {
        let store = Store::open(&cfg.db).await?;
        let library = Arc::new(Library::new(store, cfg.engine));
        let mut work_dir = cfg.db.clone().into_os_string();
        work_dir.push(".work");
        let queue = Queue::new(
            Arc::clone(&library),
            QueueConfig {
                workers: cfg.workers,
                work_dir: work_dir.into(),
                chunk_episodes: cfg.chunk_episodes,
            },
        );
        let workers = queue.start().await?;
        let state = Arc::new(AppState {
            library,
            queue,
            token: cfg.token.clone(),
            ready: AtomicBool::new(false),
            next_seed: AtomicU64::new(cfg.seed),
            metrics: Arc::default(),
            batch: cfg.batch,
            batchers: Mutex::default(),
        });
        let s = Arc::clone(&state);
        let startup = tokio::spawn(async move {
            match warm_up(&s, &cfg.models_dir).await {
                Ok(()) => s.ready.store(true, Ordering::SeqCst),
                Err(e) => eprintln!("start-up import of {}: {e}", cfg.models_dir.display()),
            }
        });
        Ok(Self {
            state,
            workers,
            startup,
        })
    }

    /// Waits for the start-up import (tests use it to start from a known state).
    pub async fn ready(&mut self) {
        let _ = (&mut self.startup).await;
    }

    /// Stops the workers (running jobs checkpoint and go back to the queue) and closes the pool.
    pub async fn shutdown(self) {
        self.startup.abort();
        self.state.queue.shutdown(self.workers).await;
        self.state.library.store().close().await;
    }
}

/// The evaluations every shipped model gets (`models/evaluations.json`), so a fresh service can
/// compare them without anyone submitting a job.
#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct ShippedEvaluations {
    evaluations: Vec<crate::eval::EvalConfig>,
}

async fn warm_up(s: &AppState, models_dir: &std::path::Path) -> Result<(), ApiError> {
    let rows = s.library.import_dir(models_dir).await?;
    let manifest = models_dir.join("evaluations.json");
    let shipped: Vec<crate::eval::EvalConfig> = match std::fs::read(&manifest) {
        Ok(bytes) => {
            serde_json::from_slice::<ShippedEvaluations>(&bytes)
                .map_err(|e| ApiError::invalid("evaluations.json", e.to_string()))?
                .evaluations
        }
        Err(_) => vec![],
    };
    for row in &rows {
        for cfg in &shipped {
            // Idempotent per (model, settings): a restart queues nothing twice.
            let settings = serde_json::to_vec(cfg).expect("configs serialise");
            let digest = sha2::Sha256::digest(&settings);
            let key = format!(
                "shipped:{}:{}",
                row.id,
                digest[..8]
                    .iter()
                    .map(|b| format!("{b:02x}"))
                    .collect::<String>()
            );
            let spec = crate::jobs::JobSpec::Evaluate(crate::jobs::EvaluateSpec {
                policy: row.id.clone(),
                evaluation: cfg.clone(),
            });
            s.queue.submit(spec, Some(&key)).await?;
        }
    }
    for row in rows {
        let policy = s.library.get(&row.id).await?;
        tokio::task::spawn_blocking(move || {
            let obs =
                vec![0.0f32; policy.file.frames * policy.file.height_px * policy.file.width_px];
            policy.engine.run(&obs, 1).map(|_| ())
        })
        .await
        .map_err(|e| ApiError::Internal(e.to_string()))?
        .map_err(|e| ApiError::Internal(e.to_string()))?;
    }
    Ok(())
}

/// Proof that a request carries the service's bearer token (or that none is configured).
pub struct Authorized;

impl FromRequestParts<Arc<AppState>> for Authorized {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, s: &Arc<AppState>) -> Result<Self, ApiError> {
        let Some(token) = &s.token else {
            return Ok(Authorized);
        };
        let given = parts
            .headers
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "));
        match given {
            Some(g) if constant_time_eq(g.as_bytes(), token.as_bytes()) => Ok(Authorized),
            _ => Err(ApiError::Unauthorized),
        }
    }
}

/// Compares without an early exit, so response timing does not leak the token's prefix.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

async fn risk(ApiJson(req): ApiJson<RiskRequest>) -> Result<Json<RiskReport>, ApiError> {
    report(&req)
        .map(Json)
        .map_err(|e| ApiError::invalid("samples", e.to_string()))
}

async fn livez() -> &'static str {
    "ok"
}

async fn readyz(State(s): State<Arc<AppState>>) -> Result<&'static str, ApiError> {
    if s.ready.load(Ordering::SeqCst) {
        Ok("ready")
    } else {
        Err(ApiError::Unavailable)
    }
}

async fn openapi() -> impl IntoResponse {
    (
        StatusCode::OK,
        [(header::CONTENT_TYPE, "application/json")],
        include_str!("openapi.json"),
    )
}

/// The API's routes and the UI.
pub fn router(state: Arc<AppState>) -> Router {
    let big = DefaultBodyLimit::max(MAX_BODY_BYTES);
    Router::new()
        .route("/livez", get(livez))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics::render))
        .route("/openapi.json", get(openapi))
        .route(
            "/v1/policies",
            get(policies::list).post(policies::upload).layer(big),
        )
        .route(
            "/v1/policies/{id}",
            get(policies::get_one).delete(policies::delete),
        )
        .route("/v1/policies/{id}/onnx", get(policies::download))
        .route("/v1/policies/{id}/act", post(policies::act).layer(big))
        .route(
            "/v1/policies/{id}/act-scene",
            post(policies::act_scene).layer(big),
        )
        .route("/v1/aliases", get(policies::list_aliases))
        .route(
            "/v1/aliases/{name}",
            put(policies::put_alias).delete(policies::delete_alias),
        )
        .route("/v1/jobs", get(jobs::list).post(jobs::submit))
        .route("/v1/jobs/{id}", get(jobs::get_one))
        .route("/v1/jobs/{id}/cancel", post(jobs::cancel))
        .route("/v1/jobs/{id}/events", get(jobs::events))
        .route("/v1/events", get(jobs::all_events))
        .route("/v1/evaluations", get(evaluations::list))
        .route("/v1/evaluations/{id}", get(evaluations::get_one))
        .route(
            "/v1/evaluations/{id}/histogram",
            get(evaluations::histogram),
        )
        .route("/v1/evaluations/{id}/episodes", get(evaluations::episodes))
        .route(
            "/v1/evaluations/{id}/episodes/{idx}/trajectory",
            get(evaluations::trajectory),
        )
        .route("/v1/compare", get(evaluations::compare))
        .route("/v1/risk", post(risk))
        .merge(ui::routes())
        .fallback(|| async { ApiError::NotFound("no such route".into()) })
        .layer(DefaultBodyLimit::max(SMALL_BODY_BYTES))
        .layer(axum::middleware::from_fn_with_state(
            Arc::clone(&state),
            metrics::track,
        ))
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
        use axum::serve::ListenerExt;
        // Answers are small and latency-bound: do not let Nagle hold them back.
        let listener = self.listener.tap_io(|tcp| {
            let _ = tcp.set_nodelay(true);
        });
        axum::serve(listener, self.router)
            .with_graceful_shutdown(shutdown)
            .await
    }
}
