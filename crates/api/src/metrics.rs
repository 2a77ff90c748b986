//! `/metrics` in the Prometheus text format: request counts and latency histograms per route,
//! act batch sizes, queue depth, job durations and episodes simulated.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Instant;

use axum::extract::{MatchedPath, Request, State};
use axum::http::header;
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use parking_lot::Mutex;

use super::AppState;
use cptrl_store::JobStatus;

/// A cumulative histogram with fixed upper bounds.
pub struct Histogram {
    bounds: &'static [f64],
    inner: Mutex<(Vec<u64>, f64, u64)>,
}

impl Histogram {
    const fn new(bounds: &'static [f64]) -> Self {
        Self {
            bounds,
            inner: Mutex::new((Vec::new(), 0.0, 0)),
        }
    }

    pub fn observe(&self, v: f64) {
        let mut g = self.inner.lock();
        if g.0.is_empty() {
            g.0 = vec![0; self.bounds.len()];
        }
        for (b, c) in self.bounds.iter().zip(g.0.iter_mut()) {
            if v <= *b {
                *c += 1;
            }
        }
        g.1 += v;
        g.2 += 1;
    }

    fn write(&self, out: &mut String, name: &str, labels: &str) {
        let g = self.inner.lock();
        let sep = if labels.is_empty() { "" } else { "," };
        for (i, b) in self.bounds.iter().enumerate() {
            let c = g.0.get(i).copied().unwrap_or(0);
            let _ = writeln!(out, "{name}_bucket{{{labels}{sep}le=\"{b}\"}} {c}");
        }
        let _ = writeln!(out, "{name}_bucket{{{labels}{sep}le=\"+Inf\"}} {}", g.2);
        let braces = if labels.is_empty() {
            String::new()
        } else {
            format!("{{{labels}}}")
        };
        let _ = writeln!(out, "{name}_sum{braces} {}", g.1);
        let _ = writeln!(out, "{name}_count{braces} {}", g.2);
    }
}

const LATENCY_S: &[f64] = &[
    0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 10.0,
];
const BATCH: &[f64] = &[1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0];

pub struct Metrics {
    requests: Mutex<BTreeMap<(String, u16), u64>>,
    latency: Mutex<BTreeMap<String, Arc<Histogram>>>,
    pub act_batch: Histogram,
}

impl Default for Metrics {
    fn default() -> Self {
        Self {
            requests: Mutex::default(),
            latency: Mutex::default(),
            act_batch: Histogram::new(BATCH),
        }
    }
}

/// Middleware: times every request under its route template (not its raw path, which would
/// make a series per policy id).
pub async fn track(State(s): State<Arc<AppState>>, req: Request, next: Next) -> Response {
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map_or_else(|| "unmatched".to_string(), |m| m.as_str().to_string());
    let started = Instant::now();
    let response = next.run(req).await;
    let elapsed = started.elapsed().as_secs_f64();
    let status = response.status().as_u16();
    *s.metrics
        .requests
        .lock()
        .entry((route.clone(), status))
        .or_default() += 1;
    let h = Arc::clone(
        s.metrics
            .latency
            .lock()
            .entry(route)
            .or_insert_with(|| Arc::new(Histogram::new(LATENCY_S))),
    );
    h.observe(elapsed);
    response
}

pub async fn render(State(s): State<Arc<AppState>>) -> Response {
    let mut out = String::new();
    out.push_str("# TYPE cptrl_http_requests_total counter\n");
    for ((route, status), n) in s.metrics.requests.lock().iter() {
        let _ = writeln!(
            out,
            "cptrl_http_requests_total{{route=\"{route}\",status=\"{status}\"}} {n}"
        );
    }
    out.push_str("# TYPE cptrl_http_request_duration_seconds histogram\n");
    let latency: Vec<_> = s
        .metrics
        .latency
        .lock()
        .iter()
        .map(|(r, h)| (r.clone(), Arc::clone(h)))
        .collect();
    for (route, h) in latency {
        h.write(
            &mut out,
            "cptrl_http_request_duration_seconds",
            &format!("route=\"{route}\""),
        );
    }
    out.push_str("# TYPE cptrl_act_batch_size histogram\n");
    s.metrics
        .act_batch
        .write(&mut out, "cptrl_act_batch_size", "");
    out.push_str("# TYPE cptrl_policy_engine gauge\n");
    for (id, engine) in s.library.engines() {
        let _ = writeln!(
            out,
            "cptrl_policy_engine{{policy=\"{id}\",engine=\"{engine}\"}} 1"
        );
    }
    let store = s.library.store();
    out.push_str("# TYPE cptrl_jobs gauge\n");
    for st in [JobStatus::Queued, JobStatus::Running] {
        let n = store.count_jobs(st).await.unwrap_or(0);
        let _ = writeln!(out, "cptrl_jobs{{status=\"{}\"}} {n}", st.as_str());
    }
    let pool = store.pool_stats();
    let _ = writeln!(
        out,
        "# TYPE cptrl_db_connections gauge\ncptrl_db_connections{{state=\"open\"}} {}\ncptrl_db_connections{{state=\"idle\"}} {}",
        pool.open, pool.idle
    );
    let m = &s.queue.metrics;
    let _ = writeln!(
        out,
        "# TYPE cptrl_jobs_finished_total counter\ncptrl_jobs_finished_total {}",
        m.jobs_finished.load(Ordering::Relaxed)
    );
    let _ = writeln!(
        out,
        "# TYPE cptrl_job_seconds_total counter\ncptrl_job_seconds_total {}",
        *m.job_seconds_total.lock()
    );
    let _ = writeln!(
        out,
        "# TYPE cptrl_episodes_simulated_total counter\ncptrl_episodes_simulated_total {}",
        m.episodes_simulated.load(Ordering::Relaxed)
    );
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], out).into_response()
}
