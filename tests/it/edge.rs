//! The service's edge under hostile and concurrent input: what an anonymous caller can spend,
//! races on one Idempotency-Key, cross-site and rebinding requests, validation at the door, and
//! a shutdown with browsers still connected. Each test names the defect it pins; each failed on
//! the service before the change that fixed it.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::{Duration, Instant};

use serde_json::json;

use crate::serve::serve_process;
use crate::service::{App, Reply, TOKEN, request, scratch};

/// A served process, killed when the test ends however it ends (a child left running would
/// hold the test harness's output open).
struct Served(std::process::Child);

impl Drop for Served {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn tiny_id(app: &App) -> String {
    app.get("/v1/policies").json()["items"][0]["id"]
        .as_str()
        .unwrap()
        .to_owned()
}

/// Peak resident memory of a process so far (kB), from `/proc`.
fn peak_rss_kb(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap()
}

/// Posts `body` while reading the answer: the server may answer (and stop reading) long before
/// the body is all sent, so the writer runs on its own thread and its errors are expected.
/// `chunked` sends no length up front, so only the decoder can refuse the body.
fn post_streaming(addr: SocketAddr, path: &str, body: Vec<u8>, chunked: bool) -> (u16, String) {
    let mut s = TcpStream::connect(addr).unwrap();
    let length = if chunked {
        "Transfer-Encoding: chunked".to_owned()
    } else {
        format!("Content-Length: {}", body.len())
    };
    let head = format!(
        "POST {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nContent-Type: application/json\r\n{length}\r\n\r\n"
    );
    s.write_all(head.as_bytes()).unwrap();
    let mut w = s.try_clone().unwrap();
    let writer = std::thread::spawn(move || {
        if !chunked {
            let _ = w.write_all(&body);
            return;
        }
        for c in body.chunks(64 << 10) {
            if w.write_all(format!("{:x}\r\n", c.len()).as_bytes())
                .is_err()
                || w.write_all(c).is_err()
                || w.write_all(b"\r\n").is_err()
            {
                return;
            }
        }
        let _ = w.write_all(b"0\r\n\r\n");
    });
    s.set_read_timeout(Some(Duration::from_secs(120))).unwrap();
    let mut raw = Vec::new();
    let mut buf = [0u8; 65536];
    loop {
        match s.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => raw.extend_from_slice(&buf[..n]),
            Err(_) if !raw.is_empty() => break,
            Err(e) => panic!("no answer: {e}"),
        }
        if raw.windows(4).any(|w| w == b"\r\n\r\n") && raw.ends_with(b"}") {
            break;
        }
    }
    drop(s);
    let _ = writer.join();
    let text = String::from_utf8_lossy(&raw).into_owned();
    let status = text
        .split(' ')
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    (status, text)
}

/// Regression: one anonymous 64 MiB act body of nested JSON raised the server's peak RSS from
/// 62 MB to 2,515 MB and took 40 s before its 422.
#[test]
fn a_64_mib_act_body_is_refused_early_in_bounded_memory() {
    let dir = scratch("edge-rss");
    let (child, addr) = serve_process(&dir);
    let child = Served(child);
    let id = request(addr, "GET", "/v1/policies", &[], b"").json()["items"][0]["id"]
        .as_str()
        .unwrap()
        .to_owned();
    let act = format!("/v1/policies/{id}/act");
    let pid = child.0.id();
    let before = peak_rss_kb(pid);

    // 33.5 M numbers in one flat array, as in the report.
    let mut flat = Vec::with_capacity(64 << 20);
    flat.extend_from_slice(b"{\"observations\": [");
    while flat.len() < (64 << 20) - 8 {
        flat.extend_from_slice(b"0,");
    }
    flat.extend_from_slice(b"0]}");
    // Its declared length is over what a full batch can take: refused before a byte is read.
    let (status, text) = post_streaming(addr, &act, flat.clone(), false);
    assert_eq!(status, 413, "{text}");
    assert!(text.contains("\"field\":\"body\""), "{text}");
    // Sent without a length, the decoder refuses it at the first number (a flat array is not
    // an observation's shape).
    let t = Instant::now();
    let (status, text) = post_streaming(addr, &act, flat, true);
    assert_eq!(status, 422, "{text}");
    assert!(text.contains("\"field\":\"observations\""), "{text}");
    let flat_s = t.elapsed();

    // Well-shaped observations, one more than a batch may hold: refused at the 257th.
    let nest = |inner: String, n: usize| format!("[{}]", vec![inner; n].join(","));
    let one = nest(nest(nest("0.5".into(), 32), 32), 4);
    let too_many = format!(
        "{{\"observations\": [{}]}}",
        vec![one.as_str(); 257].join(",")
    );
    let (status, text) = post_streaming(addr, &act, too_many.into_bytes(), true);
    assert_eq!(status, 422, "{text}");
    assert!(text.contains("batch size"), "{text}");

    // A full valid batch of 256 as nested JSON still answers.
    let full = format!(
        "{{\"observations\": [{}], \"mode\": \"greedy\"}}",
        vec![one.as_str(); 256].join(",")
    );
    let (status, text) = post_streaming(addr, &act, full.into_bytes(), false);
    assert_eq!(status, 200, "{}", &text[..text.len().min(500)]);

    let grown_kb = peak_rss_kb(pid).saturating_sub(before);
    eprintln!(
        "peak RSS grew {grown_kb} kB over the three requests (flat body refused in {flat_s:?})"
    );
    assert!(
        grown_kb < 64 * 1024,
        "peak RSS grew {grown_kb} kB: the body is not decoded in bounded memory"
    );
}

/// Stores `count` complete evaluations of `episodes` synthetic episodes (the same seeds) for
/// `policy`, straight into the service's database, and returns their ids.
fn seed_evaluations(db: &std::path::Path, policy: &str, count: usize, episodes: usize) -> Vec<i64> {
    use cptrl::sim::{EpisodeOutcome, Termination};
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let store = cptrl::store::Store::open(db).await.unwrap();
        let sets: Vec<Vec<EpisodeOutcome>> = (0..count)
            .map(|m| {
                (0..episodes)
                    .map(|k| {
                        let x = ((k * 7919 + m * 104_729) % 1000) as f64 / 1000.0;
                        EpisodeOutcome {
                            seed: k as u64,
                            peds: 10,
                            steps: 40,
                            time_s: 10.0,
                            reward: x - 0.2,
                            progress_m: 10.0 * x,
                            velocity_mps: x,
                            outcome: if x > 0.5 {
                                Termination::Goal
                            } else {
                                Termination::Collision
                            },
                            success: x > 0.5,
                        }
                    })
                    .collect()
            })
            .collect();
        let cfg = json!({ "episodes": episodes }).to_string();
        let rows: Vec<(&str, &str, &[EpisodeOutcome])> = sets
            .iter()
            .map(|s| (policy, cfg.as_str(), s.as_slice()))
            .collect();
        let ids = store.insert_evaluations(None, &rows).await.unwrap();
        store.close().await;
        ids
    })
}

/// Regression: `/v1/risk` bootstraps and `/v1/compare` (8.5 s of CPU per request) ran on
/// tokio's workers, so on 2 cores two of them stalled `/livez` until the health check killed
/// the service. The bound is loose on purpose — a stalled runtime answers in seconds, a free one
/// in milliseconds — so it holds on a loaded machine; the figures (and the idle reference of the
/// same run) are printed for the record.
#[test]
fn livez_answers_while_worst_case_risk_and_compare_requests_run() {
    let dir = scratch("edge-livez");
    let app = App::start(&dir);
    let policy = tiny_id(&app);
    let ids = seed_evaluations(&dir.join("cptrl.db"), &policy, 8, 5000);
    let compare = format!(
        "/v1/compare?evaluations={}",
        ids.iter()
            .map(|i| i.to_string())
            .collect::<Vec<_>>()
            .join(",")
    );
    let samples: Vec<f64> = (0..100_000)
        .map(|k| ((k * 7919) % 1000) as f64 / 1000.0)
        .collect();
    let resamples = cptrl::api::MAX_BOOTSTRAP_DRAWS / samples.len();
    let risk = json!({ "samples": samples, "bootstrap": { "resamples": resamples } });
    let addr = app.addr;
    // The reference, same run: /livez with nothing else going on.
    let mut idle: Vec<Duration> = (0..200)
        .map(|_| {
            let t = Instant::now();
            assert_eq!(app.get("/livez").status, 200);
            t.elapsed()
        })
        .collect();
    idle.sort();
    let heavy: Vec<_> = (0..8)
        .map(|k| {
            let (compare, risk) = (compare.clone(), risk.clone());
            std::thread::spawn(move || {
                let r = if k % 2 == 0 {
                    request(
                        addr,
                        "POST",
                        "/v1/risk",
                        &[("Content-Type", "application/json")],
                        risk.to_string().as_bytes(),
                    )
                } else {
                    request(addr, "GET", &compare, &[], b"")
                };
                assert!(
                    r.status == 200 || r.status == 503,
                    "{} {}",
                    r.status,
                    r.text()
                );
            })
        })
        .collect();
    let mut latencies = vec![];
    while heavy.iter().any(|h| !h.is_finished()) {
        let t = Instant::now();
        assert_eq!(app.get("/livez").status, 200);
        latencies.push(t.elapsed());
        std::thread::sleep(Duration::from_millis(10));
    }
    for h in heavy {
        h.join().unwrap();
    }
    latencies.sort();
    let p99 = latencies[(latencies.len() * 99 / 100).min(latencies.len() - 1)];
    eprintln!(
        "/livez under load: {} probes, p50 {:?}, p99 {p99:?}, max {:?} (idle: p50 {:?}, p99 {:?})",
        latencies.len(),
        latencies[latencies.len() / 2],
        latencies.last().unwrap(),
        idle[100],
        idle[198]
    );
    assert!(p99 < Duration::from_millis(500), "/livez p99 {p99:?}");
    // And the compare answer is now cached: a repeat is cheap and identical.
    let first = app.get(&compare).json();
    assert_eq!(app.get(&compare).json(), first);
}

#[test]
fn risk_requests_over_the_bootstrap_budget_are_refused_naming_the_field() {
    let app = App::start(&scratch("edge-risk-cap"));
    let samples: Vec<f64> = (0..50_000).map(|k| k as f64 / 50_000.0).collect();
    let r = request(
        app.addr,
        "POST",
        "/v1/risk",
        &[("Content-Type", "application/json")],
        json!({ "samples": samples, "bootstrap": { "resamples": 100_000 } })
            .to_string()
            .as_bytes(),
    );
    assert_eq!(r.status, 422, "{}", r.text());
    assert_eq!(r.json()["field"], "bootstrap.resamples");
}

/// Submits `spec` with the token and `key`.
fn submit_with_key(addr: SocketAddr, key: &str, spec: &str) -> Reply {
    let auth = format!("Bearer {TOKEN}");
    request(
        addr,
        "POST",
        "/v1/jobs",
        &[
            ("Authorization", &auth),
            ("Content-Type", "application/json"),
            ("Idempotency-Key", key),
        ],
        spec.as_bytes(),
    )
}

/// Regression: `enqueue` was a SELECT then an INSERT, so 20 concurrent submissions with one
/// key gave 1–4 answers of 500 (`UNIQUE constraint failed`) in 3 runs of 7; and a reused key
/// with another body silently returned the earlier job.
#[test]
fn concurrent_submissions_with_one_key_make_one_job_and_no_500() {
    let app = App::start(&scratch("edge-idem"));
    let policy = tiny_id(&app);
    let spec = json!({ "kind": "evaluate", "policy": policy,
        "evaluation": { "episodes": 1, "max_envs": 1 } })
    .to_string();
    let addr = app.addr;
    let (runs, racers) = (100, 20);
    let mut errors = 0;
    for run in 0..runs {
        let key = format!("race-{run}");
        let answers: Vec<(u16, i64)> = std::thread::scope(|s| {
            let handles: Vec<_> = (0..racers)
                .map(|_| {
                    s.spawn(|| {
                        let r = submit_with_key(addr, &key, &spec);
                        let id = if r.status < 300 {
                            r.json()["id"].as_i64().unwrap()
                        } else {
                            -1
                        };
                        (r.status, id)
                    })
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        errors += answers.iter().filter(|(s, _)| *s >= 500).count();
        assert_eq!(
            answers.iter().filter(|(s, _)| *s == 202).count(),
            1,
            "run {run}: exactly one submission creates the job: {answers:?}"
        );
        assert!(
            answers.iter().all(|(s, _)| *s == 202 || *s == 200),
            "run {run}: {answers:?}"
        );
        assert!(
            answers.iter().all(|(_, id)| *id == answers[0].1),
            "run {run}: {answers:?}"
        );
    }
    assert_eq!(errors, 0);
    eprintln!("{runs} runs of {racers} concurrent submissions: 0 answers of 5xx");
    // The same key for a different request is refused, not answered with the earlier job.
    let other = json!({ "kind": "train", "ppo": { "total_steps": 2048 } }).to_string();
    let r = submit_with_key(addr, "race-0", &other);
    assert_eq!(r.status, 422, "{}", r.text());
    assert_eq!(r.json()["field"], "Idempotency-Key");
}

/// Regression: a page in the user's browser could cancel jobs (a body-less POST is a "simple"
/// cross-site request), store a policy as `text/plain`, and read everything through DNS
/// rebinding (`Host: evil.example` was answered).
#[test]
fn cross_site_writes_foreign_hosts_and_wrong_content_types_are_refused() {
    let app = App::start(&scratch("edge-csrf"));
    let addr = app.addr;
    let auth = format!("Bearer {TOKEN}");
    let job = app
        .send(
            "POST",
            "/v1/jobs",
            &json!({ "kind": "evaluate", "policy": tiny_id(&app),
            "evaluation": { "episodes": 2000, "max_envs": 1 } }),
        )
        .json()["id"]
        .as_i64()
        .unwrap();
    let cancel = format!("/v1/jobs/{job}/cancel");
    let problem = |r: &Reply, status: u16| {
        assert_eq!(r.status, status, "{}", r.text());
        assert_eq!(r.header("content-type"), Some("application/problem+json"));
    };
    let evil_port = format!("evil.example:{}", addr.port());
    for (method, path, header) in [
        ("POST", cancel.as_str(), ("Origin", "http://evil.example")),
        ("POST", cancel.as_str(), ("Sec-Fetch-Site", "cross-site")),
        ("GET", "/v1/policies", ("Host", "evil.example")),
        ("GET", "/v1/policies", ("Host", evil_port.as_str())),
    ] {
        problem(&request(addr, method, path, &[header], b""), 403);
    }
    assert_eq!(
        app.get(&format!("/v1/jobs/{job}")).json()["cancel_requested"],
        false
    );
    // The service's own pages and non-browser clients pass.
    let own = format!("http://{addr}");
    let r = request(
        addr,
        "POST",
        &cancel,
        &[
            ("Origin", &own),
            ("Authorization", &auth),
            ("Sec-Fetch-Site", "same-origin"),
        ],
        b"",
    );
    assert_eq!(r.status, 200, "{}", r.text());
    let r = request(
        addr,
        "GET",
        "/v1/policies",
        &[("Host", &format!("localhost:{}", addr.port()))],
        b"",
    );
    assert_eq!(r.status, 200);
    // Bodies need their type.
    let onnx = crate::fixtures::tiny_model(
        5,
        crate::fixtures::Naming::Cptrl,
        cptrl::policy::build::HeadStyle::Gemm,
    );
    let r = request(
        addr,
        "POST",
        "/v1/policies",
        &[("Authorization", &auth), ("Content-Type", "text/plain")],
        &onnx,
    );
    problem(&r, 415);
    assert_eq!(r.json()["field"], "Content-Type");
    let r = request(
        addr,
        "POST",
        "/v1/jobs",
        &[("Authorization", &auth), ("Content-Type", "text/plain")],
        b"{}",
    );
    problem(&r, 415);
    let r = request(addr, "POST", "/v1/risk", &[], br#"{"samples": [1]}"#);
    problem(&r, 415);
}

/// Regression: these were accepted with 202 and failed later (or, for `total_steps: 0`,
/// succeeded and stored an untrained network as Stage 1).
#[test]
fn job_settings_are_validated_when_queued() {
    let app = App::start(&scratch("edge-door"));
    let policy = tiny_id(&app);
    let cases = [
        (
            json!({ "kind": "evaluate", "policy": policy, "evaluation": { "peds": 1001 } }),
            "evaluation.peds",
        ),
        (
            json!({ "kind": "evaluate", "policy": policy, "evaluation": { "peds": 1000 } }),
            "evaluation.peds",
        ),
        (
            json!({ "kind": "evaluate", "policy": policy, "evaluation": { "peds": { "min": 15, "max": 11 } } }),
            "evaluation.peds",
        ),
        (
            json!({ "kind": "evaluate", "policy": policy, "evaluation": { "peds": -1 } }),
            "evaluation.peds",
        ),
        (
            json!({ "kind": "stage2", "policy": policy, "stage2": { "peds": 5000 } }),
            "stage2.peds",
        ),
        // On the robot's start-goal circle (5 m), and a polygon of two vertices.
        (
            json!({ "kind": "evaluate", "policy": policy, "evaluation": { "obstacles":
                [[[4.9, -0.2], [5.3, -0.2], [5.3, 0.2], [4.9, 0.2]]] } }),
            "evaluation.obstacles",
        ),
        (
            json!({ "kind": "stage2", "policy": policy, "evaluation": { "obstacles": [[[0, 0], [1, 0]]] } }),
            "evaluation.obstacles",
        ),
        // An arena too small for the policy's 5 m start-goal circle, a route whose goals
        // leave the arena, and a corridor wall over the route's starts.
        (
            json!({ "kind": "evaluate", "policy": policy, "evaluation": { "arena": { "shape": "circle", "radius_m": 3 } } }),
            "evaluation.arena",
        ),
        (
            json!({ "kind": "evaluate", "policy": policy, "evaluation": { "route":
                { "kind": "across", "from_m": [-5, -1], "to_m": [-5, 1], "across_m": [20, 0] } } }),
            "evaluation.route",
        ),
        (
            json!({ "kind": "evaluate", "policy": policy, "evaluation": {
                "route": { "kind": "across", "from_m": [-5, -1], "to_m": [-5, 1], "across_m": [10, 0] },
                "obstacles": [[[-5.5, 0.5], [-4.5, 0.5], [-4.5, 2.5], [-5.5, 2.5]]] } }),
            "evaluation.obstacles",
        ),
        (
            json!({ "kind": "train", "ppo": { "total_steps": 0 } }),
            "ppo.total_steps",
        ),
        (json!({ "kind": "evaluate", "policy": "nope" }), "policy"),
        (
            json!({ "kind": "evaluate", "policy": policy, "evaluation": { "episodes": 0 } }),
            "evaluation.episodes",
        ),
        (json!({ "kind": "evaluate" }), "policy"),
        (
            json!({ "kind": "evaluate", "policy": policy, "extra": 1 }),
            "extra",
        ),
    ];
    for (spec, field) in cases {
        let r = app.send("POST", "/v1/jobs", &spec);
        assert_eq!(r.status, 422, "{spec}: {}", r.text());
        assert_eq!(r.json()["field"], field, "{spec}: {}", r.text());
    }
    let r = app.send(
        "POST",
        "/v1/jobs",
        &json!({ "kind": "evaluate", "policy": policy, "evaluation": { "peds": -1 } }),
    );
    assert!(
        r.json()["detail"].as_str().unwrap().contains("\"min\": 11"),
        "{}",
        r.text()
    );
    assert_eq!(
        app.get("/v1/jobs").json()["items"]
            .as_array()
            .unwrap()
            .len(),
        0,
        "nothing was queued"
    );

    // A partial `spsa` keeps the one set of defaults for the fields it omits.
    let r = app.send(
        "POST",
        "/v1/jobs",
        &json!({ "kind": "stage2", "policy": policy,
        "stage2": { "updates": 1, "spsa": { "episodes": 8 } }, "evaluation": { "episodes": 1 } }),
    );
    assert_eq!(r.status, 202, "{}", r.text());
    let spsa = &r.json()["params"]["stage2"]["spsa"];
    let defaults = cptrl::train::spsa::SpsaConfig::default();
    assert_eq!(spsa["episodes"], 8);
    assert_eq!(
        spsa["perturbations"].as_u64().unwrap() as usize,
        defaults.perturbations
    );
    assert_eq!(spsa["delta0"].as_f64().unwrap(), defaults.delta0);
    assert_eq!(defaults.delta0, 0.02, "the CLI's default");
}

/// Regression: path and query parse errors, unknown query fields and 405s answered text/plain
/// or an empty body; 401s had no `WWW-Authenticate`.
#[test]
fn every_error_is_problem_json_naming_its_field() {
    let app = App::start(&scratch("edge-errors"));
    let ok_problem = |r: &Reply, status: u16| {
        assert_eq!(r.status, status, "{}", r.text());
        assert_eq!(
            r.header("content-type"),
            Some("application/problem+json"),
            "{}",
            r.text()
        );
        r.json()
    };
    for (path, field) in [
        ("/v1/jobs/abc", "id"),
        ("/v1/evaluations/1/histogram?metric=x", "metric"),
        ("/v1/evaluations/1/episodes/-1/trajectory", "idx"),
        ("/v1/policies?limit=abc", "limit"),
        ("/v1/policies?colour=red", "colour"),
        ("/v1/jobs?limit=0", "limit"),
    ] {
        let p = ok_problem(&app.get(path), 422);
        assert_eq!(p["field"], field, "{path}: {p}");
    }
    let r = request(app.addr, "PATCH", "/v1/policies", &[], b"");
    ok_problem(&r, 405);
    let r = request(
        app.addr,
        "POST",
        "/v1/jobs",
        &[("Content-Type", "application/json")],
        b"{}",
    );
    ok_problem(&r, 401);
    assert_eq!(r.header("www-authenticate"), Some("Bearer"));
    let r = app.send("POST", "/v1/jobs", &json!({ "kind": "evaluate", "policy": tiny_id(&app), "evaluation": { "episodes": "many" } }));
    assert_eq!(ok_problem(&r, 422)["field"], "evaluation.episodes");
}

/// Reads an event stream's raw bytes until EOF or `limit`; returns them and whether it ended.
fn read_stream(addr: SocketAddr, path: &str, limit: Duration) -> (String, bool, Option<Duration>) {
    let mut s = TcpStream::connect(addr).unwrap();
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nAccept: text/event-stream\r\n\r\n"
    )
    .unwrap();
    s.set_read_timeout(Some(Duration::from_millis(200)))
        .unwrap();
    let t = Instant::now();
    let (mut raw, mut headers_at) = (Vec::new(), None);
    let mut buf = [0u8; 4096];
    while t.elapsed() < limit {
        match s.read(&mut buf) {
            Ok(0) => return (String::from_utf8_lossy(&raw).into(), true, headers_at),
            Ok(n) => {
                raw.extend_from_slice(&buf[..n]);
                // The chunked body's last chunk: the response is complete.
                if raw.ends_with(b"\r\n0\r\n\r\n") {
                    return (String::from_utf8_lossy(&raw).into(), true, headers_at);
                }
                if headers_at.is_none() && raw.windows(4).any(|w| w == b"\r\n\r\n") {
                    headers_at = Some(t.elapsed());
                }
            }
            Err(_) => {}
        }
    }
    (String::from_utf8_lossy(&raw).into(), false, headers_at)
}

/// Regression: `/v1/events` never ended, so graceful shutdown waited forever with a browser
/// open and Docker's SIGKILL came before running jobs could checkpoint; the stream's headers
/// came only after ~15 s; a finished job's stream stayed open.
#[test]
fn a_shutdown_ends_open_event_streams_and_finishes() {
    let dir = scratch("edge-shutdown");
    let (child, addr) = serve_process(&dir);
    let mut child = Served(child);
    let policy = request(addr, "GET", "/v1/policies", &[], b"").json()["items"][0]["id"].clone();
    // A finished job's stream sends its state and closes.
    let auth = format!("Bearer {TOKEN}");
    let r = request(addr, "POST", "/v1/jobs", &[("Authorization", &auth), ("Content-Type", "application/json")],
        json!({ "kind": "evaluate", "policy": policy, "evaluation": { "episodes": 2, "max_envs": 2 } }).to_string().as_bytes());
    let id = r.json()["id"].as_i64().unwrap();
    let t = Instant::now();
    while request(addr, "GET", &format!("/v1/jobs/{id}"), &[], b"").json()["status"] != "succeeded"
    {
        assert!(t.elapsed() < Duration::from_secs(60));
        std::thread::sleep(Duration::from_millis(50));
    }
    let (text, ended, _) = read_stream(
        addr,
        &format!("/v1/jobs/{id}/events"),
        Duration::from_secs(10),
    );
    assert!(ended, "a finished job's stream closes: {text}");
    assert!(text.contains("\"status\":\"succeeded\""), "{text}");

    // A dashboard's stream: headers at once, then SIGTERM ends it and the process.
    let dashboard =
        std::thread::spawn(move || read_stream(addr, "/v1/events", Duration::from_secs(30)));
    std::thread::sleep(Duration::from_millis(1500));
    let status = std::process::Command::new("kill")
        .args(["-TERM", &child.0.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let t = Instant::now();
    let exited = loop {
        if let Some(s) = child.0.try_wait().unwrap() {
            break Some(s);
        }
        if t.elapsed() > Duration::from_secs(20) {
            break None;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let (text, ended, headers_at) = dashboard.join().unwrap();
    assert!(
        headers_at.is_some_and(|d| d < Duration::from_secs(1)),
        "headers after {headers_at:?}: {text}"
    );
    assert!(ended, "the stream ends at shutdown: {text}");
    let Some(status) = exited else {
        panic!("the server did not stop within 20 s of SIGTERM with a stream open");
    };
    assert!(status.success(), "{status:?}");
    eprintln!(
        "stopped {:?} after SIGTERM with an event stream open",
        t.elapsed()
    );
}

/// Regression: act-scene rendered up to 1,000 pedestrians of radius up to 100 m on the async
/// runtime; scenes are now capped (256 pedestrians, radii ≤ 2 m) and rendered on the pool.
#[test]
fn oversized_scenes_are_refused_naming_the_field() {
    let app = App::start(&scratch("edge-scene"));
    let path = format!("/v1/policies/{}/act-scene", tiny_id(&app));
    let crowd: Vec<[f64; 2]> = (0..257).map(|k| [k as f64 * 0.01, 1.0]).collect();
    for (scene, field) in [
        (
            json!({ "robot": [0, -5], "goal": [0, 5], "pedestrians": crowd }),
            "scenes[0].pedestrians",
        ),
        (
            json!({ "robot": [0, -5], "goal": [0, 5], "pedestrians": [[1, 0]], "radii_m": [3.0] }),
            "scenes[0].radii_m",
        ),
        // Bodies outside the arena by more than their radius.
        (
            json!({ "robot": [0, -50], "goal": [0, 5], "pedestrians": [[1, 0]] }),
            "scenes[0].robot",
        ),
        (
            json!({ "robot": [0, -5], "goal": [50, 0], "pedestrians": [[1, 0]] }),
            "scenes[0].goal",
        ),
        (
            json!({ "robot": [0, -5], "goal": [0, 5], "pedestrians": [[1, 0], [0, 40]] }),
            "scenes[0].pedestrians[1]",
        ),
    ] {
        let r = app.send(
            "POST",
            &path,
            &json!({ "scenes": [scene], "start": [0, -5] }),
        );
        assert_eq!(r.status, 422, "{}", r.text());
        assert_eq!(r.json()["field"], field);
        let detail = r.json()["detail"].as_str().unwrap().to_owned();
        assert!(
            !detail.contains('{') && !detail.contains("Some("),
            "{detail}"
        );
    }
    let ok = json!({ "scenes": [{ "robot": [0, -5], "goal": [0, 5], "pedestrians": [[1, 0]], "radii_m": [2.0] }],
        "start": [0, -5], "mode": "greedy" });
    assert_eq!(app.send("POST", &path, &ok).status, 200);
}

/// A comparison's uncached bootstrap work is bounded: beyond it the request is refused at once,
/// before any CPU is spent, naming the field.
#[test]
fn a_comparison_over_the_bootstrap_budget_is_refused() {
    let dir = scratch("edge-compare-cap");
    let app = App::start(&dir);
    let n = cptrl::api::MAX_UNCACHED_EPISODES / 3 + 1;
    let ids = seed_evaluations(&dir.join("cptrl.db"), &tiny_id(&app), 2, n);
    let t = Instant::now();
    let r = app.get(&format!("/v1/compare?evaluations={},{}", ids[0], ids[1]));
    assert_eq!(r.status, 422, "{}", r.text());
    assert_eq!(r.json()["field"], "evaluations");
    assert!(r.json()["detail"].as_str().unwrap().contains("at most"));
    eprintln!(
        "refused a {}-episode comparison in {:?}",
        2 * n,
        t.elapsed()
    );
}

/// An evaluation among obstacles (the pillars preset) runs on the same seeds as one in the
/// policy's open arena, stores the obstacles with its settings, and sees other episodes: the
/// robot now meets pillars.
#[test]
fn an_evaluation_among_obstacles_records_them_and_sees_other_episodes() {
    let app = App::start(&scratch("edge-obstacles"));
    let policy = tiny_id(&app);
    let pillars: serde_json::Value =
        serde_json::from_str(include_str!("../../configs/scenarios/pillars.json")).unwrap();
    let run = |evaluation: serde_json::Value| {
        let spec = json!({ "kind": "evaluate", "policy": policy, "evaluation": evaluation });
        let r = app.send("POST", "/v1/jobs", &spec);
        assert_eq!(r.status, 202, "{}", r.text());
        let done = app.wait_job(r.json()["id"].as_i64().unwrap(), Duration::from_secs(120));
        assert_eq!(done["status"], "succeeded", "{done}");
        let e = done["result"]["evaluation"].as_i64().unwrap();
        let mut view = app.get(&format!("/v1/evaluations/{e}")).json();
        let episodes = app.get(&format!("/v1/evaluations/{e}/episodes")).json();
        let replay = app
            .get(&format!("/v1/evaluations/{e}/episodes/0/trajectory"))
            .json();
        view["replayed_obstacles"].clone_from(&replay["trajectory"]["obstacles"]);
        (view, episodes)
    };
    let settings = json!({ "episodes": 40, "seed_base": 77 });
    let (open_view, open) = run(settings.clone());
    let mut among = settings.clone();
    among["obstacles"] = pillars["obstacles"].clone();
    let (view, hall) = run(among);
    assert_eq!(view["config"]["obstacles"], pillars["obstacles"], "{view}");
    assert!(
        open_view["config"].get("obstacles").is_none(),
        "{open_view}"
    );
    let items = |v: &serde_json::Value| v.as_array().unwrap().clone();
    let (open, hall) = (items(&open), items(&hall));
    assert_eq!(open.len(), 40);
    assert_eq!(hall.len(), 40);
    let differ = open
        .iter()
        .zip(&hall)
        .filter(|(a, b)| a["reward"] != b["reward"])
        .count();
    assert!(differ > 0, "every episode was the same among the pillars");

    // The corridor brings its arena and route: both are stored, and the replay starts on the
    // route's segment with the goal 10 m along the corridor.
    let corridor: serde_json::Value =
        serde_json::from_str(include_str!("../../configs/scenarios/corridor.json")).unwrap();
    let mut along = settings;
    for key in ["arena", "route", "obstacles"] {
        along[key] = corridor[key].clone();
    }
    let (view, _) = run(along);
    assert_eq!(view["config"]["route"], corridor["route"], "{view}");
    assert_eq!(view["config"]["arena"], corridor["arena"], "{view}");
    let e = view["id"].as_i64().unwrap();
    let replay = app
        .get(&format!("/v1/evaluations/{e}/episodes/3/trajectory"))
        .json();
    let (start, goal) = (
        &replay["trajectory"]["start"],
        &replay["trajectory"]["goal"],
    );
    assert_eq!(start[0], -5.0, "{replay}");
    assert!(start[1].as_f64().unwrap().abs() <= 1.2, "{replay}");
    assert_eq!(goal[0], 5.0, "{replay}");
    assert_eq!(goal[1], start[1], "{replay}");
}
