//! The HTTP API through a real server on a loopback port, a real SQLite file and real ONNX
//! models; the expected values come from the reference forward pass, in-process evaluation, the
//! simulator's own renderer and hand-checked risk values.

use std::net::SocketAddr;

use base64::Engine;

use crate::fixtures::tiny_weights;
use crate::service::{App, request, scratch};

/// The old tests' client: status, content type, body.
fn http(addr: SocketAddr, method: &str, path: &str, body: Option<&str>) -> (u16, String, String) {
    let r = request(
        addr,
        method,
        path,
        &[("Content-Type", "application/json")],
        body.unwrap_or("").as_bytes(),
    );
    let ctype = r.header("content-type").unwrap_or_default().to_owned();
    (r.status, ctype, r.text())
}

fn json(body: &str) -> serde_json::Value {
    serde_json::from_str(body).unwrap()
}

/// An act answer says where its time went (`Server-Timing`: decoding, waiting for its batch, the
/// engine call — disjoint parts of the request, so they add up to less than the client waited)
/// and carries the request id the client sent, or one made for it.
#[test]
fn act_answers_carry_their_request_id_and_server_timing() {
    let app = App::start(&scratch("api-timing"));
    let addr = app.addr;
    let id = json(&http(addr, "GET", "/v1/policies", None).2)["items"][0]["id"]
        .as_str()
        .unwrap()
        .to_owned();
    let obs = vec![0.5f32; 4 * 32 * 32];
    let b64 = base64::engine::general_purpose::STANDARD.encode(
        obs.iter()
            .flat_map(|v| v.to_le_bytes())
            .collect::<Vec<u8>>(),
    );
    let body = serde_json::json!({ "observations": { "encoding": "f32_base64", "shape": [4, 32, 32], "data": b64 } })
        .to_string();
    let act = format!("/v1/policies/{id}/act");
    let sent = std::time::Instant::now();
    let r = request(
        addr,
        "POST",
        &act,
        &[
            ("Content-Type", "application/json"),
            ("X-Request-Id", "it-42"),
        ],
        body.as_bytes(),
    );
    let waited_ms = sent.elapsed().as_secs_f64() * 1e3;
    assert_eq!(r.status, 200, "{}", r.text());
    assert_eq!(r.header("x-request-id"), Some("it-42"));
    let timing = r.header("server-timing").expect("a Server-Timing header");
    let parts: Vec<(&str, f64)> = timing
        .split(", ")
        .map(|p| {
            let (name, dur) = p.split_once(";dur=").unwrap_or_else(|| panic!("{timing}"));
            (name, dur.parse().unwrap_or_else(|_| panic!("{timing}")))
        })
        .collect();
    let names: Vec<&str> = parts.iter().map(|p| p.0).collect();
    assert_eq!(names, ["decode", "queue", "engine"], "{timing}");
    assert!(parts.iter().all(|p| p.1 >= 0.0), "{timing}");
    assert!(parts[2].1 > 0.0, "the engine ran: {timing}");
    let total: f64 = parts.iter().map(|p| p.1).sum();
    assert!(
        total <= waited_ms,
        "{timing} in a request of {waited_ms} ms"
    );

    let other = request(
        addr,
        "POST",
        &act,
        &[("Content-Type", "application/json")],
        body.as_bytes(),
    );
    let made = other.header("x-request-id").unwrap_or_default();
    assert!(!made.is_empty() && made != "it-42", "{made}");
}

#[test]
fn policies_are_listed_and_act_answers_in_every_encoding() {
    let app = App::start(&scratch("api-act"));
    let addr = app.addr;
    assert_eq!(http(addr, "GET", "/livez", None).0, 200);
    assert_eq!(http(addr, "GET", "/readyz", None).0, 200);
    let (status, _, body) = http(addr, "GET", "/v1/policies", None);
    assert_eq!(status, 200);
    let list = json(&body)["items"].clone();
    let id = list[0]["id"].as_str().unwrap().to_owned();
    assert_eq!(list[0]["observation"], serde_json::json!([4, 32, 32]));
    assert_eq!(list[0]["name"], "tiny");
    // `auto` runs it on the direct engine (the tiny net is its Conv/ReLU/Gemm family);
    // readiness and the metrics both say so.
    let engine = "direct";
    let ready = http(addr, "GET", "/readyz", None).2;
    assert!(
        ready.lines().any(|l| l == format!("engine {engine} {id}")),
        "{ready}"
    );
    let metrics = http(addr, "GET", "/metrics", None).2;
    let gauge = format!("cptrl_policy_engine{{policy=\"{id}\",engine=\"{engine}\"}} 1");
    assert!(metrics.lines().any(|l| l == gauge), "{metrics}");

    // One observation as nested arrays; greedy must pick the reference forward pass's argmax.
    let obs: Vec<f32> = (0..4 * 32 * 32)
        .map(|k| ((k * 7) % 13) as f32 / 13.0)
        .collect();
    let nested: Vec<Vec<Vec<f32>>> = obs
        .chunks(32 * 32)
        .map(|c| c.chunks(32).map(|r| r.to_vec()).collect())
        .collect();
    let req = serde_json::json!({ "observations": nested, "mode": "greedy" }).to_string();
    let (status, _, body) = http(addr, "POST", &format!("/v1/policies/{id}/act"), Some(&req));
    assert_eq!(status, 200, "{body}");
    let r = json(&body);
    let (logits, value, _) = tiny_weights(21).forward(&obs);
    let best = logits
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .unwrap()
        .0;
    assert_eq!(r["actions"][0]["action"], best);
    assert!((r["actions"][0]["value"].as_f64().unwrap() - value as f64).abs() < 1e-4);
    let p: f64 = r["actions"][0]["probabilities"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .sum();
    assert!((p - 1.0).abs() < 1e-5);

    // The same observation twice as base64 f32, and as u8: a batch of two answers twice.
    let b64 = base64::engine::general_purpose::STANDARD;
    let f32s: Vec<u8> = obs
        .iter()
        .chain(&obs)
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let req = serde_json::json!({ "observations": { "encoding": "f32_base64", "shape": [2, 4, 32, 32], "data": b64.encode(&f32s) }, "mode": "greedy" });
    let r = json(
        &http(
            addr,
            "POST",
            &format!("/v1/policies/{id}/act"),
            Some(&req.to_string()),
        )
        .2,
    );
    assert_eq!(r["actions"].as_array().unwrap().len(), 2);
    assert_eq!(r["actions"][1]["action"], best);
    let u8s: Vec<u8> = obs.iter().map(|v| (v * 255.0).round() as u8).collect();
    let req = serde_json::json!({ "observations": { "encoding": "u8_base64", "shape": [4, 32, 32], "data": b64.encode(&u8s) }, "seed": 5 });
    let (status, _, body) = http(
        addr,
        "POST",
        &format!("/v1/policies/{id}/act"),
        Some(&req.to_string()),
    );
    assert_eq!(status, 200, "{body}");
    assert_eq!(json(&body)["seed"], 5);
}

#[test]
fn bad_requests_get_problem_json_naming_the_field() {
    let app = App::start(&scratch("api-bad"));
    let addr = app.addr;
    let id = json(&http(addr, "GET", "/v1/policies", None).2)["items"][0]["id"]
        .as_str()
        .unwrap()
        .to_owned();
    let act = format!("/v1/policies/{id}/act");
    let (status, ctype, body) = http(addr, "POST", &act, Some(r#"{"observations": [[1, 2]]}"#));
    assert_eq!((status, ctype.as_str()), (422, "application/problem+json"));
    assert_eq!(json(&body)["field"], "observations");
    let (status, ctype, _) = http(addr, "POST", &act, Some("{not json"));
    assert_eq!((status, ctype.as_str()), (400, "application/problem+json"));
    let req = serde_json::json!({ "observations": { "encoding": "f32_base64", "shape": [4, 32, 32], "data": "AAAAAA==" } });
    let (status, _, body) = http(addr, "POST", &act, Some(&req.to_string()));
    assert_eq!(status, 422);
    assert_eq!(json(&body)["field"], "observations.shape");
    let (status, ctype, _) = http(addr, "GET", "/v1/policies/nope", None);
    assert_eq!((status, ctype.as_str()), (404, "application/problem+json"));
    assert_eq!(http(addr, "GET", "/nowhere", None).0, 404);
}

#[test]
fn risk_scores_posted_samples() {
    let app = App::start(&scratch("api-risk"));
    let addr = app.addr;
    let (status, _, body) = http(
        addr,
        "POST",
        "/v1/risk",
        Some(r#"{"samples": [100, -100], "reference": 0}"#),
    );
    assert_eq!(status, 200, "{body}");
    // Tversky & Kahneman (1992): (100, ½; −100, ½) ≈ −34.5743.
    assert!((json(&body)["measure"]["value"].as_f64().unwrap() + 34.5743).abs() < 5e-4);
    let (status, ctype, body) = http(addr, "POST", "/v1/risk", Some(r#"{"samples": []}"#));
    assert_eq!((status, ctype.as_str()), (422, "application/problem+json"));
    assert_eq!(json(&body)["field"], "samples");
}

/// `/openapi.json` documents exactly the router's routes and methods: the router's own table
/// (it is built from it) against the document, then every method on every path against the
/// live server — a documented method is served, any other is 405.
#[test]
fn the_openapi_document_matches_the_router() {
    use std::collections::{BTreeMap, BTreeSet};
    let app = App::start(&scratch("api-openapi"));
    let (status, _, body) = http(app.addr, "GET", "/openapi.json", None);
    assert_eq!(status, 200);
    let doc = json(&body);
    assert_eq!(doc["openapi"], "3.1.0");
    let documented: BTreeMap<String, BTreeSet<String>> = doc["paths"]
        .as_object()
        .unwrap()
        .iter()
        .map(|(p, ops)| {
            (
                p.clone(),
                ops.as_object().unwrap().keys().cloned().collect(),
            )
        })
        .collect();
    let routed: BTreeMap<String, BTreeSet<String>> = cptrl::api::route_table()
        .into_iter()
        .map(|(p, ms)| (p.to_owned(), ms.iter().map(|m| m.to_string()).collect()))
        .collect();
    assert_eq!(documented, routed);
    let auth = format!("Bearer {}", crate::service::TOKEN);
    for (path, methods) in &routed {
        let concrete = path
            .replace("{id}", "1")
            .replace("{idx}", "0")
            .replace("{name}", "x");
        for method in ["get", "post", "put", "delete", "patch"] {
            if path.ends_with("events") && method == "get" {
                continue; // streams stay open
            }
            let r = request(
                app.addr,
                &method.to_uppercase(),
                &concrete,
                &[
                    ("Content-Type", "application/json"),
                    ("Authorization", &auth),
                ],
                b"{}",
            );
            assert_eq!(
                r.status == 405,
                !methods.contains(method),
                "{method} {path}: {} {}",
                r.status,
                r.text()
            );
            assert!(!r.text().contains("no such route"), "{method} {path}");
        }
    }
}

/// A service that holds act requests up to 300 ms to batch them, and its tiny policy's act path.
fn batching_app(name: &str) -> (App, String) {
    let app = App::start_with(&scratch(name), |c| {
        c.batch.max_batch = 64;
        c.batch.max_delay = std::time::Duration::from_millis(300);
    });
    let id = json(&http(app.addr, "GET", "/v1/policies", None).2)["items"][0]["id"]
        .as_str()
        .unwrap()
        .to_owned();
    (app, format!("/v1/policies/{id}/act"))
}

/// Concurrent act requests are gathered into fewer engine calls, and each answer is what the
/// request alone would get.
#[test]
fn concurrent_act_requests_are_batched_without_changing_answers() {
    let (app, path) = batching_app("api-batch");
    let body = |k: usize| {
        let obs: Vec<f32> = (0..4 * 32 * 32)
            .map(|i| ((i * (k + 3)) % 17) as f32 / 17.0)
            .collect();
        let b64 = base64::engine::general_purpose::STANDARD.encode(
            obs.iter()
                .flat_map(|v| v.to_le_bytes())
                .collect::<Vec<u8>>(),
        );
        serde_json::json!({ "observations": { "encoding": "f32_base64", "shape": [4, 32, 32], "data": b64 },
            "mode": "greedy", "seed": k })
        .to_string()
    };
    let addr = app.addr;
    let together: Vec<serde_json::Value> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..8)
            .map(|k| {
                let (path, body) = (path.clone(), body(k));
                s.spawn(move || json(&http(addr, "POST", &path, Some(&body)).2))
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let metrics = http(app.addr, "GET", "/metrics", None).2;
    let calls: u64 = metrics
        .lines()
        .find_map(|l| l.strip_prefix("cptrl_act_batch_size_count "))
        .unwrap()
        .parse()
        .unwrap();
    assert!(calls < 8, "8 concurrent requests took {calls} engine calls");
    for (k, r) in together.iter().enumerate() {
        let alone = json(&http(addr, "POST", &path, Some(&body(k))).2);
        assert_eq!(r["actions"], alone["actions"], "request {k}");
    }
}

/// Bodies over a route's limit are refused with 413 problem+json naming the body.
#[test]
fn bodies_over_the_limit_are_refused() {
    let app = App::start(&scratch("api-limit"));
    let big = format!(
        "{{\"samples\": [{}0]}}",
        "0,".repeat(cptrl::api::SMALL_BODY_BYTES / 2)
    );
    let (status, ctype, body) = http(app.addr, "POST", "/v1/risk", Some(&big));
    assert_eq!(
        (status, ctype.as_str()),
        (413, "application/problem+json"),
        "{body}"
    );
    assert_eq!(json(&body)["field"], "body");
}

/// Regression: a number before arrays at the same depth passed the decoder (its only length
/// check a `debug_assert`), joined a dynamic batch, and the engine's refusal of the concatenated
/// input failed every request in that batch with 500. Each request is now checked in full first.
#[test]
fn a_malformed_observation_fails_its_own_request_not_its_batch() {
    let (app, path) = batching_app("api-bad-batch");
    let row = format!("[{}]", vec!["0.5"; 32].join(","));
    let plane = format!("[{}]", vec![row.as_str(); 32].join(","));
    let good = format!("{{\"observations\": [{}]}}", [plane.as_str(); 4].join(","));
    // Four numbers where the first plane should be, then three planes: the wrong shape, which
    // the old decoder let through (it compared only the total, and only in a debug assertion).
    let bad = format!(
        "{{\"observations\": [0.5, 0.5, 0.5, 0.5, {}]}}",
        [plane.as_str(); 3].join(",")
    );
    let addr = app.addr;
    let answers: Vec<(u16, String)> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..6)
            .map(|k| {
                let (path, body) = (
                    path.clone(),
                    if k == 3 { bad.clone() } else { good.clone() },
                );
                s.spawn(move || {
                    let (status, _, body) = http(addr, "POST", &path, Some(&body));
                    (status, body)
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    for (k, (status, body)) in answers.iter().enumerate() {
        if k == 3 {
            assert_eq!(*status, 422, "{body}");
            assert_eq!(json(body)["field"], "observations");
        } else {
            assert_eq!(*status, 200, "request {k}: {body}");
        }
    }
}
