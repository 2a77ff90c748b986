//! The Open Inference Protocol (`/v2`) on a live server: its numbers are `/v1` act's for the
//! same observations, its binary framing carries exactly the JSON form's values, and its limits
//! hold before a body is read. (Triton's and KServe's own clients run in `tests/kserve`.)

use serde_json::{Value, json};

use crate::service::{App, Reply, request, scratch};

fn tiny(app: &App) -> (String, [usize; 3]) {
    let id = app.get("/v1/policies").json()["items"][0]["id"]
        .as_str()
        .unwrap()
        .to_owned();
    let meta = app.get(&format!("/v2/models/{id}")).json();
    let shape: Vec<usize> = meta["inputs"][0]["shape"].as_array().unwrap()[1..]
        .iter()
        .map(|d| d.as_u64().unwrap() as usize)
        .collect();
    (id, [shape[0], shape[1], shape[2]])
}

/// `n` observations of shape `chw`, values in [0, 1] that differ by observation.
fn observations(n: usize, chw: [usize; 3]) -> Vec<f32> {
    let per = chw[0] * chw[1] * chw[2];
    (0..n * per)
        .map(|i| ((i * 7 + i / per * 3) % 17) as f32 / 16.0)
        .collect()
}

fn post(app: &App, path: &str, headers: &[(&str, &str)], body: &[u8]) -> Reply {
    request(app.addr, "POST", path, headers, body)
}

fn softmax(logits: &[f64]) -> Vec<f64> {
    let max = logits.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let e: Vec<f64> = logits.iter().map(|l| (l - max).exp()).collect();
    let sum: f64 = e.iter().sum();
    e.iter().map(|x| x / sum).collect()
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

#[test]
fn infer_in_json_and_binary_gives_v1_acts_numbers() {
    let app = App::start(&scratch("v2-infer"));
    let (id, chw) = tiny(&app);
    let n = 3;
    let obs = observations(n, chw);
    let shape = [n, chw[0], chw[1], chw[2]];

    // /v1 act: the probabilities and values it answers for the same observations.
    let bytes: Vec<u8> = obs.iter().flat_map(|v| v.to_le_bytes()).collect();
    use base64::Engine;
    let b64 = base64::engine::general_purpose::STANDARD.encode(&bytes);
    let act = app.send(
        "POST",
        &format!("/v1/policies/{id}/act"),
        &json!({ "observations": { "encoding": "f32_base64", "shape": shape, "data": b64 }, "mode": "greedy" }),
    );
    assert_eq!(act.status, 200, "{}", act.text());
    let actions = act.json()["actions"].as_array().unwrap().clone();

    // /v2 with JSON tensors.
    let r = post(
        &app,
        &format!("/v2/models/{id}/infer"),
        &[("Content-Type", "application/json")],
        json!({ "id": "q1", "inputs": [{ "name": "obs", "shape": shape, "datatype": "FP32", "data": obs }] })
            .to_string()
            .as_bytes(),
    );
    assert_eq!(r.status, 200, "{}", r.text());
    assert_eq!(r.header("content-type"), Some("application/json"));
    let v = r.json();
    assert_eq!(v["id"], "q1");
    assert_eq!(v["model_name"], id.as_str());
    assert_eq!(v["model_version"], id.as_str());
    let out = |name: &str| {
        v["outputs"]
            .as_array()
            .unwrap()
            .iter()
            .find(|o| o["name"] == name)
            .unwrap()
            .clone()
    };
    let logits = floats(&out("logits")["data"]);
    let width = out("logits")["shape"][1].as_u64().unwrap() as usize;
    assert_eq!(out("logits")["shape"], json!([n, width]));
    for k in 0..n {
        let p = softmax(&logits[k * width..(k + 1) * width]);
        let q = floats(&actions[k]["probabilities"]);
        for (a, b) in p.iter().zip(&q) {
            assert!(
                (a - b).abs() < 1e-6,
                "observation {k}: {p:?} vs act's {q:?}"
            );
        }
        let value = out("value")["data"][k].as_f64().unwrap();
        assert!((value - actions[k]["value"].as_f64().unwrap()).abs() < 1e-6);
    }

    // The same request under the binary tensor data extension, as Triton's client sends it
    // (no Content-Type), outputs asked as binary.
    let header = json!({
        "inputs": [{ "name": "obs", "shape": shape, "datatype": "FP32",
                     "parameters": { "binary_data_size": bytes.len() } }],
        "outputs": [{ "name": "logits", "parameters": { "binary_data": true } }, { "name": "value" }]
    })
    .to_string();
    let mut body = header.clone().into_bytes();
    body.extend_from_slice(&bytes);
    let len = header.len().to_string();
    let r = post(
        &app,
        &format!("/v2/models/{id}/infer"),
        &[("Inference-Header-Content-Length", &len)],
        &body,
    );
    assert_eq!(r.status, 200, "{}", r.text());
    assert_eq!(r.header("content-type"), Some("application/octet-stream"));
    let json_len: usize = r
        .header("inference-header-content-length")
        .unwrap()
        .parse()
        .unwrap();
    let head: Value = serde_json::from_slice(&r.body[..json_len]).unwrap();
    assert_eq!(
        head["outputs"][0]["parameters"]["binary_data_size"],
        n * width * 4
    );
    assert_eq!(
        floats(&head["outputs"][1]["data"]),
        floats(&out("value")["data"])
    );
    let raw: Vec<f32> = r.body[json_len..]
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    // JSON carries each f32 in its shortest form, which parses back to the same f32.
    let json_f32: Vec<f32> = logits.iter().map(|&l| l as f32).collect();
    assert_eq!(
        raw, json_f32,
        "binary logits are the JSON ones, bit for bit"
    );
}

#[test]
fn metadata_health_and_errors_speak_the_protocol() {
    let app = App::start(&scratch("v2-meta"));
    let (id, chw) = tiny(&app);
    assert_eq!(app.get("/v2/health/live").status, 200);
    assert_eq!(app.get("/v2/health/ready").json(), json!({ "ready": true }));
    assert_eq!(app.get(&format!("/v2/models/{id}/ready")).status, 200);
    let meta = app.get(&format!("/v2/models/{id}")).json();
    assert_eq!(meta["platform"], "onnx");
    assert_eq!(meta["versions"], json!([id]));
    let missing = app.get("/v2/models/nobody");
    assert_eq!(missing.status, 404);
    assert_eq!(missing.header("content-type"), Some("application/json"));
    assert!(missing.json()["error"].as_str().unwrap().contains("nobody"));
    let r = app.get(&format!("/v2/models/{id}/versions/{}", "0".repeat(64)));
    assert_eq!(r.status, 404);
    // Routes and methods the protocol does not have answer in its dialect too; /v1 keeps its own.
    for (method, path, status) in [
        ("GET", "/v2/nowhere".to_owned(), 404),
        ("GET", format!("/v2/models/{id}/config/extra"), 404),
        ("DELETE", format!("/v2/models/{id}"), 405),
    ] {
        let r = request(app.addr, method, &path, &[], b"");
        assert_eq!(r.status, status, "{method} {path}");
        assert_eq!(r.header("content-type"), Some("application/json"), "{path}");
        assert!(r.json()["error"].is_string(), "{path}: {}", r.text());
    }
    let v1 = app.get("/v1/nowhere");
    assert_eq!(v1.header("content-type"), Some("application/problem+json"));

    let infer = format!("/v2/models/{id}/infer");
    // An observation of another shape: 400 naming the field and the model's shape.
    let wrong = json!({ "inputs": [{ "name": "obs", "shape": [1, chw[0], chw[1] + 1, chw[2]],
        "datatype": "FP32", "data": vec![0.0; chw[0] * (chw[1] + 1) * chw[2]] }] });
    let r = post(&app, &infer, &[], wrong.to_string().as_bytes());
    assert_eq!(r.status, 400);
    let e = r.json()["error"].as_str().unwrap().to_owned();
    assert!(
        e.starts_with("inputs[0].shape:")
            && e.contains(&format!("[N, {}, {}, {}]", chw[0], chw[1], chw[2])),
        "{e}"
    );
    // A form post, which a cross-site page could send without asking: refused.
    let r = post(&app, &infer, &[("Content-Type", "text/plain")], b"{}");
    assert_eq!(r.status, 415);
    // Over the limit by the declared length, or by the JSON header's declared length.
    let huge = (1u64 << 40).to_string();
    let r = post(
        &app,
        &infer,
        &[("Inference-Header-Content-Length", &huge)],
        b"{}",
    );
    assert_eq!(r.status, 413, "{}", r.text());
    assert!(r.json()["error"].is_string());
}

/// A `/v1` act and a `/v2` infer that arrive together run in one engine call: the policy's
/// batcher is shared, so `/v2` costs no second queue (the batch-size histogram counts one batch
/// of 1 + 2 observations).
#[test]
fn v1_and_v2_requests_share_one_dynamic_batch() {
    let app = App::start_with(&scratch("v2-batch"), |cfg| {
        cfg.batch = cptrl::serving::batch::BatchConfig {
            max_batch: 64,
            max_delay: std::time::Duration::from_millis(1500),
        };
    });
    let (id, chw) = tiny(&app);
    let (one, two) = (observations(1, chw), observations(2, chw));
    let v1 = json!({ "observations": { "encoding": "f32_base64", "shape": [1, chw[0], chw[1], chw[2]],
        "data": base64::Engine::encode(&base64::engine::general_purpose::STANDARD,
            one.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>()) } });
    let v2 = json!({ "inputs": [{ "name": "obs", "shape": [2, chw[0], chw[1], chw[2]],
        "datatype": "FP32", "data": two }] });
    let (a, b) = std::thread::scope(|s| {
        let a = s.spawn(|| app.send("POST", &format!("/v1/policies/{id}/act"), &v1));
        let b = s.spawn(|| {
            post(
                &app,
                &format!("/v2/models/{id}/infer"),
                &[],
                v2.to_string().as_bytes(),
            )
        });
        (a.join().unwrap(), b.join().unwrap())
    });
    assert_eq!(
        (a.status, b.status),
        (200, 200),
        "{} {}",
        a.text(),
        b.text()
    );
    let metrics = app.get("/metrics").text();
    let line = |name: &str| {
        metrics
            .lines()
            .find(|l| l.starts_with(name))
            .unwrap_or_else(|| panic!("{name} in {metrics}"))
            .to_owned()
    };
    assert_eq!(
        line("cptrl_act_batch_size_count"),
        "cptrl_act_batch_size_count 1"
    );
    assert_eq!(
        line("cptrl_act_batch_size_sum"),
        "cptrl_act_batch_size_sum 3"
    );
}
