//! The HTTP API through a real server on a loopback port, with a real ONNX model on disk.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::sync::Arc;

use base64::Engine;
use cptrl::api::{AppState, Server};
use cptrl::policy::build::{HeadStyle, Naming};

use crate::fixtures::{tiny_model, tiny_weights};

/// Starts the server on port 0 over a fresh models folder holding one tiny policy.
fn spawn_app() -> SocketAddr {
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!(
        "api-{}-{:?}",
        std::process::id(),
        std::thread::current().id()
    ));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(
        dir.join("tiny.onnx"),
        tiny_model(21, Naming::Cptrl, HeadStyle::Gemm),
    )
    .unwrap();
    let state = Arc::new(AppState::from_models_dir(&dir, 0).unwrap());
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let rt = tokio::runtime::Runtime::new().unwrap();
        rt.block_on(async move {
            let server = Server::bind("127.0.0.1:0".parse().unwrap(), state)
                .await
                .unwrap();
            tx.send(server.local_addr).unwrap();
            server
                .run_until_stopped(std::future::pending())
                .await
                .unwrap();
        });
    });
    rx.recv().unwrap()
}

/// One HTTP/1.1 request; returns status, content type and body.
fn http(addr: SocketAddr, method: &str, path: &str, body: Option<&str>) -> (u16, String, String) {
    let mut s = TcpStream::connect(addr).unwrap();
    let body = body.unwrap_or("");
    write!(s, "{method} {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}", body.len()).unwrap();
    let mut raw = String::new();
    s.read_to_string(&mut raw).unwrap();
    let (head, rest) = raw.split_once("\r\n\r\n").unwrap();
    let status = head.split(' ').nth(1).unwrap().parse().unwrap();
    let ctype = head
        .lines()
        .find_map(|l| {
            l.to_ascii_lowercase()
                .strip_prefix("content-type: ")
                .map(str::to_owned)
        })
        .unwrap_or_default();
    (status, ctype, rest.to_owned())
}

fn json(body: &str) -> serde_json::Value {
    serde_json::from_str(body).unwrap()
}

#[test]
fn policies_are_listed_and_act_answers_in_every_encoding() {
    let addr = spawn_app();
    assert_eq!(http(addr, "GET", "/livez", None).0, 200);
    let (status, _, body) = http(addr, "GET", "/v1/policies", None);
    assert_eq!(status, 200);
    let list = json(&body);
    let id = list[0]["id"].as_str().unwrap().to_owned();
    assert_eq!(list[0]["observation"], serde_json::json!([4, 32, 32]));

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
    let addr = spawn_app();
    let id = json(&http(addr, "GET", "/v1/policies", None).2)[0]["id"]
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
    let addr = spawn_app();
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
