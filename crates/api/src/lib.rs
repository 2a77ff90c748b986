//! The HTTP API (`/v1`, JSON, RFC 9457 problem+json errors) and the browser UI's files: the only
//! module that knows HTTP and JSON shapes. Handlers are thin: they validate, call the library,
//! the queue or the risk maths, and shape the answer. See `docs/API.md`.

mod compare;
mod compute;
mod error;
mod evaluations;
mod extract;
mod frontier;
mod guard;
mod jobs;
mod metrics;
mod observations;
mod policies;
mod routes;
mod scene;
pub mod trace;
mod ui;
mod v2;
mod words;

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use axum::extract::{FromRequestParts, State};
use axum::http::request::Parts;
use axum::http::{StatusCode, header};
use axum::response::IntoResponse;
use axum::{Json, Router};
use tokio_util::sync::CancellationToken;

pub use compare::MAX_UNCACHED_EPISODES;
pub use error::ApiError;
pub use extract::{ApiJson, ApiPath, ApiQuery};
pub use observations::MAX_BATCH;
pub use routes::route_table;

use cptrl_jobs::{Library, Queue};
use cptrl_policy::Policy;
use cptrl_risk::report::{RiskReport, RiskRequest, report};
use cptrl_serving::batch::{BatchConfig, Batcher};

/// Largest body of a policy upload.
pub const MAX_BODY_BYTES: usize = 64 << 20;
/// Largest body of every other route but act, whose limit follows its model's shape.
pub const SMALL_BODY_BYTES: usize = 1 << 20;
/// Most bootstrap work one `/v1/risk` request may ask for: samples × resamples (5,000 episodes
/// at the default 2,000 resamples is 10 M; ~0.5 s of one core at this limit).
pub const MAX_BOOTSTRAP_DRAWS: usize = 20_000_000;
/// How long open connections (event streams included, which end at once) get to finish after
/// a shutdown is asked for.
pub const DRAIN: Duration = Duration::from_secs(10);
/// Act bodies decoded at once; more wait (each holds at most one batch of observations).
const CONCURRENT_ACT_DECODES: usize = 32;

/// What the API needs besides the registry and the queue.
#[derive(Clone, Debug, Default)]
pub struct ApiConfig {
    /// Bearer token for state-changing endpoints; `None` leaves them open (loopback only).
    pub token: Option<String>,
    /// Seeds sampled actions of requests that bring no seed.
    pub seed: u64,
    /// How concurrent act requests for one policy are batched.
    pub batch: BatchConfig,
    /// `Host` names answered besides the bound address's own (see [`guard::Hosts`]).
    pub allowed_hosts: Vec<String>,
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
    /// CPU work of requests (statistics, comparisons, rendering, replays).
    compute: compute::Compute,
    /// Act bodies being decoded.
    act_decodes: tokio::sync::Semaphore,
    /// Summaries of complete evaluations, which never change.
    summaries: evaluations::SummaryCache,
    /// Cancelled when the service stops: ends event streams and the server's drain.
    shutdown: CancellationToken,
    allowed_hosts: Vec<String>,
    /// The Open Inference Protocol's per-model statistics.
    v2_stats: v2::Stats,
}

impl AppState {
    pub fn new(library: Arc<Library>, queue: Arc<Queue>, cfg: ApiConfig) -> Self {
        Self {
            library,
            queue,
            token: cfg.token,
            ready: AtomicBool::new(false),
            next_seed: AtomicU64::new(cfg.seed),
            metrics: Arc::default(),
            batch: cfg.batch,
            compute: compute::Compute::new(compute::Compute::default_threads()),
            act_decodes: tokio::sync::Semaphore::new(CONCURRENT_ACT_DECODES),
            summaries: evaluations::SummaryCache::default(),
            shutdown: CancellationToken::new(),
            allowed_hosts: cfg.allowed_hosts,
            v2_stats: v2::Stats::default(),
        }
    }

    /// `/readyz` answers 200 from now on: the start-up import is done.
    pub fn set_ready(&self) {
        self.ready.store(true, Ordering::SeqCst);
    }

    /// Cancelled when the service stops: event streams end and the server drains.
    pub fn shutdown_token(&self) -> &CancellationToken {
        &self.shutdown
    }

    /// The batcher of a loaded policy's engine, kept by the model registry with the policy.
    fn batcher(&self, policy: &Arc<Policy>) -> Arc<Batcher> {
        self.library.batcher(policy, || {
            let metrics = Arc::clone(&self.metrics);
            Batcher::new(Arc::clone(&policy.engine), self.batch, move |n| {
                metrics.act_batch.observe(n as f64)
            })
        })
    }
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

async fn risk(
    State(s): State<Arc<AppState>>,
    ApiJson(req): ApiJson<RiskRequest>,
) -> Result<Json<RiskReport>, ApiError> {
    let draws = req.samples.len().saturating_mul(req.bootstrap.resamples);
    if draws > MAX_BOOTSTRAP_DRAWS {
        return Err(ApiError::invalid(
            "bootstrap.resamples",
            format!(
                "samples × bootstrap.resamples must be at most {MAX_BOOTSTRAP_DRAWS}, got {} × {}: lower the resamples",
                req.samples.len(),
                req.bootstrap.resamples
            ),
        ));
    }
    s.compute
        .run(move || report(&req))
        .await?
        .map(Json)
        .map_err(|e| ApiError::invalid("samples", e.to_string()))
}

async fn livez() -> &'static str {
    "ok"
}

/// How long readiness waits for the database to answer.
const READY_DB_TIMEOUT: Duration = Duration::from_secs(2);

/// Ready once the shipped models are imported and while the database answers: a replica cut
/// off from a shared database leaves the load balancer's rotation. The body says which engine
/// runs each loaded model (`ready`, then one `engine <name> <policy id>` line per model).
async fn readyz(State(s): State<Arc<AppState>>) -> Result<String, ApiError> {
    if !s.ready.load(Ordering::SeqCst) {
        return Err(ApiError::Unavailable);
    }
    match tokio::time::timeout(READY_DB_TIMEOUT, s.library.store().ping()).await {
        Ok(Ok(())) => {
            let mut body = String::from("ready\n");
            for (id, engine) in s.library.engines() {
                body.push_str(&format!("engine {engine} {id}\n"));
            }
            Ok(body)
        }
        _ => Err(ApiError::Unavailable),
    }
}

async fn openapi() -> impl IntoResponse {
    (
        StatusCode::OK,
        [(header::CONTENT_TYPE, "application/json")],
        include_str!("openapi.json"),
    )
}

/// The answer to a request that panicked: logged, and a plain 500 problem (the last line of
/// defence: handlers return errors, they do not panic).
fn panic_response(cause: Box<dyn std::any::Any + Send + 'static>) -> axum::response::Response {
    let msg = cause
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| cause.downcast_ref::<String>().cloned())
        .unwrap_or_default();
    ApiError::internal_message(format!("a request handler panicked: {msg}")).into_response()
}

/// The API's routes and the UI.
pub fn router(state: Arc<AppState>) -> Router {
    let routes = routes::routes()
        .router
        .layer(axum::middleware::from_fn_with_state(
            Arc::clone(&state),
            metrics::track,
        ))
        .with_state(state);
    defended(routes)
}

/// The layers every route gets: problem+json for unknown routes and methods, the default body
/// limit, a panic turned into a 500 problem (the last line of defence), a span per request, and
/// the request's id (outermost, so even a panic's answer carries it).
fn defended(routes: Router) -> Router {
    routes
        .fallback(|uri: axum::http::Uri| async move {
            in_dialect(&uri, ApiError::NotFound("no such route".into()))
        })
        .method_not_allowed_fallback(|uri: axum::http::Uri| async move {
            in_dialect(&uri, ApiError::MethodNotAllowed)
        })
        .layer(axum::extract::DefaultBodyLimit::max(SMALL_BODY_BYTES))
        .layer(tower_http::catch_panic::CatchPanicLayer::custom(
            panic_response,
        ))
        .layer(trace::layer())
        .layer(axum::middleware::from_fn(trace::request_id))
}

/// `e` in the dialect of the path's protocol: the Open Inference Protocol's `{"error"}` under
/// `/v2`, problem+json everywhere else.
fn in_dialect(uri: &axum::http::Uri, e: ApiError) -> axum::response::Response {
    let path = uri.path();
    if path == "/v2" || path.starts_with("/v2/") {
        v2::V2Error(e).into_response()
    } else {
        e.into_response()
    }
}

/// A bound server: its address, and a future that serves until `shutdown` resolves.
pub struct Server {
    pub local_addr: SocketAddr,
    listener: tokio::net::TcpListener,
    router: Router,
    stop: CancellationToken,
}

impl Server {
    /// Binds `addr`; the server answers only `Host` names of that address (and the configured
    /// `allowed_hosts`) and refuses cross-site writes (`guard`).
    pub async fn bind(addr: SocketAddr, state: Arc<AppState>) -> std::io::Result<Self> {
        let listener = tokio::net::TcpListener::bind(addr).await?;
        let local_addr = listener.local_addr()?;
        let hosts = Arc::new(guard::Hosts::for_bind(local_addr, &state.allowed_hosts));
        let stop = state.shutdown.clone();
        let router = router(state).layer(axum::middleware::from_fn_with_state(
            hosts,
            guard::front_door,
        ));
        Ok(Self {
            local_addr,
            listener,
            router,
            stop,
        })
    }

    /// Serves until `shutdown` resolves or the service stops: then event streams end, requests
    /// in flight get [`DRAIN`] to finish, and whatever is still open is dropped.
    pub async fn run_until_stopped(
        self,
        shutdown: impl std::future::Future<Output = ()> + Send + 'static,
    ) -> std::io::Result<()> {
        use axum::serve::ListenerExt;
        // Answers are small and latency-bound: do not let Nagle hold them back.
        let listener = self.listener.tap_io(|tcp| {
            let _ = tcp.set_nodelay(true);
        });
        let stop = self.stop.clone();
        let signal = async move {
            tokio::select! {
                () = shutdown => {}
                () = stop.cancelled() => {}
            }
            stop.cancel();
        };
        let serving = axum::serve(listener, self.router).with_graceful_shutdown(signal);
        let drained = async {
            self.stop.cancelled().await;
            tokio::time::sleep(DRAIN).await;
        };
        tokio::select! {
            r = serving => r,
            () = drained => {
                tracing::warn!("connections still open {DRAIN:?} after shutdown: dropping them");
                Ok(())
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::body::Body;
    use axum::http::Request;
    use axum::routing::get;
    use tower::ServiceExt;

    /// A panicking handler answers a 500 problem and the router keeps serving.
    #[tokio::test]
    async fn a_panic_in_a_handler_is_a_500_problem() {
        let app = defended(Router::new().route(
            "/boom",
            get(|| async {
                let v: Vec<String> = vec![];
                v[1].clone()
            }),
        ));
        let r = app
            .clone()
            .oneshot(Request::get("/boom").body(Body::empty()).unwrap())
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::INTERNAL_SERVER_ERROR);
        assert_eq!(
            r.headers()[header::CONTENT_TYPE],
            "application/problem+json"
        );
        assert!(!r.headers()[trace::REQUEST_ID].is_empty());
        let r = app
            .oneshot(Request::get("/nowhere").body(Body::empty()).unwrap())
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::NOT_FOUND);
    }

    /// Every answer carries the request's id: the caller's when it sent a usable one, else a
    /// fresh one per request.
    #[tokio::test]
    async fn every_answer_carries_the_request_id() {
        let app = defended(Router::new().route("/ok", get(|| async { "ok" })));
        let send = |path: &str, id: Option<&str>| {
            let mut r = Request::get(path);
            if let Some(id) = id {
                r = r.header("x-request-id", id);
            }
            let app = app.clone();
            let r = r.body(Body::empty()).unwrap();
            async move {
                let res = app.oneshot(r).await.unwrap();
                res.headers()[trace::REQUEST_ID]
                    .to_str()
                    .unwrap()
                    .to_owned()
            }
        };
        assert_eq!(send("/ok", Some("client-7")).await, "client-7");
        assert_eq!(send("/nowhere", Some("client-8")).await, "client-8");
        let (a, b) = (send("/ok", None).await, send("/nowhere", None).await);
        assert!(!a.is_empty() && !b.is_empty() && a != b, "{a} {b}");
        let long = "x".repeat(200);
        for unusable in [long.as_str(), "two words"] {
            let got = send("/ok", Some(unusable)).await;
            assert!(got != unusable && !got.is_empty(), "{got}");
        }
    }

    /// An internal error keeps its chain of causes for the log and answers without them.
    #[tokio::test]
    async fn an_internal_error_keeps_its_causes_out_of_the_answer() {
        let disk = std::io::Error::other("disk /dev/sdz gone");
        let e = ApiError::internal("reading a checkpoint", disk);
        let ApiError::Internal(cause) = &e else {
            panic!("{e:?}")
        };
        assert_eq!(
            cause.to_string(),
            "reading a checkpoint: disk /dev/sdz gone"
        );
        let r = e.into_response();
        assert_eq!(r.status(), StatusCode::INTERNAL_SERVER_ERROR);
        let body = axum::body::to_bytes(r.into_body(), 1 << 16).await.unwrap();
        assert!(!String::from_utf8_lossy(&body).contains("sdz"));
    }

    /// Constraint violations are 409 in our words: the driver's text (table and column names)
    /// stays in the log; a job failing on the store shows none either.
    #[tokio::test]
    async fn a_database_constraint_violation_is_a_409_without_driver_text() {
        let pool = sqlx::SqlitePool::connect("sqlite::memory:").await.unwrap();
        sqlx::query("CREATE TABLE t (k TEXT UNIQUE)")
            .execute(&pool)
            .await
            .unwrap();
        sqlx::query("INSERT INTO t VALUES ('a')")
            .execute(&pool)
            .await
            .unwrap();
        let e = sqlx::query("INSERT INTO t VALUES ('a')")
            .execute(&pool)
            .await
            .unwrap_err();
        let api = ApiError::from(cptrl_store::StoreError::Db(e));
        assert!(matches!(api, ApiError::Conflict(_)), "{api:?}");
        let r = api.into_response();
        assert_eq!(r.status(), StatusCode::CONFLICT);
        let body = axum::body::to_bytes(r.into_body(), 1 << 16).await.unwrap();
        let text = String::from_utf8_lossy(&body);
        assert!(!text.contains("UNIQUE") && !text.contains("t.k"), "{text}");
        let e = sqlx::query("INSERT INTO nowhere VALUES (1)")
            .execute(&pool)
            .await
            .unwrap_err();
        let job = cptrl_jobs::JobError::Store(cptrl_store::StoreError::Db(e));
        assert!(!job.public_message().contains("nowhere"));
    }
}
