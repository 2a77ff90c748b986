//! Request tracing: every request carries an id — the caller's `x-request-id` when it sends a
//! usable one, else one made here — echoed in the response and recorded on the request's span,
//! so a client's report and the service's log lines meet.

use std::sync::OnceLock;
use std::sync::atomic::{AtomicU64, Ordering};

use axum::extract::Request;
use axum::http::{HeaderName, HeaderValue};
use axum::middleware::Next;
use axum::response::Response;
use tower_http::classify::{ServerErrorsAsFailures, SharedClassifier};
use tower_http::trace::{MakeSpan, TraceLayer};

pub const REQUEST_ID: HeaderName = HeaderName::from_static("x-request-id");

/// The longest caller-chosen id kept; a longer or unprintable one is replaced.
const MAX_ID_BYTES: usize = 128;

/// The request's id, for handlers and the span.
#[derive(Clone, Debug)]
pub struct RequestId(pub HeaderValue);

/// Gives the request its id and echoes it in the response.
pub async fn request_id(mut req: Request, next: Next) -> Response {
    let id = req
        .headers()
        .get(&REQUEST_ID)
        .filter(|v| usable(v))
        .cloned()
        .unwrap_or_else(fresh);
    req.extensions_mut().insert(RequestId(id.clone()));
    let mut res = next.run(req).await;
    res.headers_mut().insert(REQUEST_ID, id);
    res
}

fn usable(v: &HeaderValue) -> bool {
    let b = v.as_bytes();
    !b.is_empty() && b.len() <= MAX_ID_BYTES && b.iter().all(u8::is_ascii_graphic)
}

/// A process-unique id: this process's start (µs, hex) and a counter.
fn fresh() -> HeaderValue {
    static START: OnceLock<u128> = OnceLock::new();
    static NEXT: AtomicU64 = AtomicU64::new(1);
    let start = START.get_or_init(|| {
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_micros())
    });
    let n = NEXT.fetch_add(1, Ordering::Relaxed);
    // Hex digits and a dash: always a valid header value.
    HeaderValue::try_from(format!("{start:x}-{n:x}")).unwrap_or(HeaderValue::from_static("unnamed"))
}

/// One span per request, named by its id, method and path (not its query: it may hold data).
#[derive(Clone, Copy)]
pub struct RequestSpan;

impl<B> MakeSpan<B> for RequestSpan {
    fn make_span(&mut self, req: &axum::http::Request<B>) -> tracing::Span {
        let id = req
            .extensions()
            .get::<RequestId>()
            .and_then(|r| r.0.to_str().ok())
            .unwrap_or("");
        tracing::info_span!("request", id, method = %req.method(), path = req.uri().path())
    }
}

/// The tower-http trace layer with [`RequestSpan`]: responses and failures are logged at
/// `debug` (per request) and server errors at `error`, inside the request's span.
pub fn layer() -> TraceLayer<SharedClassifier<ServerErrorsAsFailures>, RequestSpan> {
    TraceLayer::new_for_http().make_span_with(RequestSpan)
}

/// `Server-Timing` (W3C): where a request's time went in the server, each part in milliseconds
/// — for act and infer, decoding the body, waiting for its batch, and the engine call.
#[derive(Clone, Debug, Default)]
pub struct ServerTiming(Vec<(&'static str, std::time::Duration)>);

impl ServerTiming {
    pub fn with(mut self, name: &'static str, took: std::time::Duration) -> Self {
        self.0.push((name, took));
        self
    }

    /// These parts, then `other`'s.
    pub fn extend(mut self, other: ServerTiming) -> Self {
        self.0.extend(other.0);
        self
    }

    pub fn value(&self) -> HeaderValue {
        let parts: Vec<String> = self
            .0
            .iter()
            .map(|(name, took)| format!("{name};dur={:.3}", took.as_secs_f64() * 1e3))
            .collect();
        // Names are static tokens and durations digits: always a valid header value.
        HeaderValue::try_from(parts.join(", ")).unwrap_or(HeaderValue::from_static(""))
    }
}

impl axum::response::IntoResponseParts for ServerTiming {
    type Error = std::convert::Infallible;

    fn into_response_parts(
        self,
        mut res: axum::response::ResponseParts,
    ) -> Result<axum::response::ResponseParts, Self::Error> {
        res.headers_mut().insert(
            axum::http::header::HeaderName::from_static("server-timing"),
            self.value(),
        );
        Ok(res)
    }
}
