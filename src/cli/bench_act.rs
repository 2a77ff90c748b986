//! `cptrl bench act`: a load generator that drives a running service's act routes from a second
//! process, one batch-1 observation per request, in each wire protocol, beside the bare engine.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use base64::Engine;

use cptrl_policy::{EngineKind, Policy};

pub struct ActBench<'a> {
    pub addr: SocketAddr,
    pub protocols: &'a str,
    pub path: Option<&'a str>,
    pub policy: &'a Path,
    pub concurrency: &'a str,
    pub seconds: f64,
    pub engine: EngineKind,
    /// The server's process, whose resident memory is sampled during each load (Linux).
    pub server_pid: Option<u32>,
}

/// One request, ready to send again and again.
pub(super) struct Request {
    pub(super) path: String,
    /// Extra header lines, each ending in CRLF.
    pub(super) headers: String,
    pub(super) body: Vec<u8>,
}

/// The request body of `protocol` for one observation `obs` of shape `chw`.
pub(super) fn request(protocol: &str, id: &str, obs: &[f32], chw: [usize; 3]) -> Result<Request> {
    let b64 = base64::engine::general_purpose::STANDARD;
    let f32_bytes: Vec<u8> = obs.iter().flat_map(|v| v.to_le_bytes()).collect();
    // Pixels: the observations are multiples of 1/13, so these are their u8 form's nearest.
    let u8_bytes: Vec<u8> = obs.iter().map(|v| (v * 255.0).round() as u8).collect();
    let v1 = |encoding: &str, data: &[u8]| -> Request {
        Request {
            path: format!("/v1/policies/{id}/act"),
            headers: String::new(),
            body: serde_json::json!({
                "observations": {"encoding": encoding, "shape": chw, "data": b64.encode(data)},
                "mode": "greedy"
            })
            .to_string()
            .into_bytes(),
        }
    };
    let shape = [1, chw[0], chw[1], chw[2]];
    let infer = format!("/v2/models/{id}/infer");
    Ok(match protocol {
        "v1-f32" => v1("f32_base64", &f32_bytes),
        "v1-u8" => v1("u8_base64", &u8_bytes),
        "v2-json" => Request {
            path: infer,
            headers: String::new(),
            body: serde_json::json!({
                "inputs": [{"name": "obs", "shape": shape, "datatype": "FP32", "data": obs}],
                "outputs": [{"name": "logits"}, {"name": "value"}]
            })
            .to_string()
            .into_bytes(),
        },
        "v2-binary" => {
            let header = serde_json::json!({
                "inputs": [{"name": "obs", "shape": shape, "datatype": "UINT8",
                            "parameters": {"binary_data_size": u8_bytes.len()}}],
                "outputs": [{"name": "logits", "parameters": {"binary_data": true}},
                            {"name": "value", "parameters": {"binary_data": true}}]
            })
            .to_string();
            let mut body = header.clone().into_bytes();
            body.extend_from_slice(&u8_bytes);
            Request {
                path: infer,
                headers: format!("Inference-Header-Content-Length: {}\r\n", header.len()),
                body,
            }
        }
        other => bail!("--protocols: {other:?} is not one of v1-f32, v1-u8, v2-json, v2-binary"),
    })
}

pub fn run(b: ActBench<'_>) -> Result<()> {
    let p = Policy::load(b.policy, b.engine)?;
    let f = &p.file;
    let chw = f.chw();
    let obs: Vec<f32> = (0..f.observation_len())
        .map(|i| ((i * 7) % 13) as f32 / 13.0)
        .collect();
    let window = Duration::from_secs_f64(b.seconds);
    let mut rows = vec![];
    for protocol in b.protocols.split(',').map(str::trim) {
        let mut req = request(protocol, f.sha256(), &obs, chw)?;
        if let Some(path) = b.path {
            path.clone_into(&mut req.path);
        }
        for c in b.concurrency.split(',') {
            let clients: usize = c.trim().parse().context("--concurrency: numbers")?;
            let mut row = load(b.addr, &req, clients, window, b.server_pid)?;
            row["protocol"] = protocol.into();
            row["body_bytes"] = req.body.len().into();
            rows.push(row);
        }
    }
    // The bare engine on this machine, batch 1 and batch 64, for the ratio.
    let engine_rate = |batch: usize| -> Result<(f64, f64)> {
        let input: Vec<f32> = obs
            .iter()
            .copied()
            .cycle()
            .take(obs.len() * batch)
            .collect();
        let t = Instant::now();
        let mut lat = vec![];
        while t.elapsed() < window / 2 {
            let one = Instant::now();
            p.engine.run(&input, batch)?;
            lat.push(one.elapsed().as_secs_f64() * 1e3);
        }
        lat.sort_by(f64::total_cmp);
        let n = lat.len() * batch;
        Ok((n as f64 / t.elapsed().as_secs_f64(), lat[lat.len() / 2]))
    };
    let (rate_1, p50_1) = engine_rate(1)?;
    let (rate_64, _) = engine_rate(64)?;
    let report = serde_json::json!({
        "policy": f.sha256(),
        "engine": p.engine.name(),
        "observation": chw,
        "server": rows,
        "bare_engine_obs_per_s": {"batch_1": rate_1, "batch_64": rate_64},
        "bare_engine_batch_1_p50_ms": p50_1,
    });
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}

/// One keep-alive request; returns the status.
fn post(conn: &mut BufReader<TcpStream>, req: &Request) -> Result<u16> {
    Ok(exchange(conn, "POST", &req.path, &req.headers, &req.body)?.0)
}

/// One request on a keep-alive connection (`headers`: extra lines, each ending in CRLF);
/// returns the status and the body.
pub(super) fn exchange(
    conn: &mut BufReader<TcpStream>,
    method: &str,
    path: &str,
    headers: &str,
    body: &[u8],
) -> Result<(u16, Vec<u8>)> {
    let host = conn.get_ref().peer_addr()?;
    let head = format!(
        "{method} {path} HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\n{headers}Content-Length: {}\r\n\r\n",
        body.len()
    );
    let out = conn.get_mut();
    out.write_all(head.as_bytes())?;
    out.write_all(body)?;
    let mut status = 0;
    let mut length = 0usize;
    let mut line = String::new();
    loop {
        line.clear();
        if conn.read_line(&mut line)? == 0 {
            bail!("the server closed the connection");
        }
        let l = line.trim_end();
        if l.is_empty() {
            break;
        }
        if status == 0 {
            status = l
                .split(' ')
                .nth(1)
                .and_then(|s| s.parse().ok())
                .unwrap_or(0);
        } else if let Some(v) = l.to_ascii_lowercase().strip_prefix("content-length: ") {
            length = v.parse()?;
        }
    }
    let mut answer = vec![0u8; length];
    conn.read_exact(&mut answer)?;
    Ok((status, answer))
}

/// The `p`-quantile of `sorted` (the nearest rank); `None` when it is empty.
pub(super) fn quantile(sorted: &[f64], p: f64) -> Option<f64> {
    sorted
        .get(((sorted.len() as f64 - 1.0) * p).round() as usize)
        .copied()
}

/// A process's resident set (MiB), from `/proc/PID/status`; `None` where it cannot be read.
pub(super) fn rss_mb(pid: u32) -> Option<f64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let kb: f64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    Some(kb / 1024.0)
}

fn load(
    addr: SocketAddr,
    req: &Request,
    clients: usize,
    window: Duration,
    server_pid: Option<u32>,
) -> Result<serde_json::Value> {
    let start = Instant::now();
    let mut peak_rss_mb: Option<f64> = None;
    let results: Vec<Result<(Vec<f64>, usize)>> = std::thread::scope(|s| {
        // Every 50 ms while the clients run: the peak is what a memory limit must allow.
        let sampler = server_pid.map(|pid| {
            s.spawn(move || {
                let mut peak = None::<f64>;
                while start.elapsed() < window {
                    peak = match (peak, rss_mb(pid)) {
                        (Some(a), Some(b)) => Some(a.max(b)),
                        (a, b) => a.or(b),
                    };
                    std::thread::sleep(Duration::from_millis(50));
                }
                peak
            })
        });
        let handles: Vec<_> = (0..clients)
            .map(|_| {
                s.spawn(move || -> Result<(Vec<f64>, usize)> {
                    let mut conn = BufReader::new(TcpStream::connect(addr)?);
                    conn.get_ref().set_nodelay(true)?;
                    let (mut lat, mut errors) = (vec![], 0);
                    while start.elapsed() < window {
                        let t = Instant::now();
                        if post(&mut conn, req)? == 200 {
                            lat.push(t.elapsed().as_secs_f64() * 1e3);
                        } else {
                            errors += 1;
                        }
                    }
                    Ok((lat, errors))
                })
            })
            .collect();
        let results = handles
            .into_iter()
            .map(|h| h.join().expect("client thread"))
            .collect();
        peak_rss_mb = sampler.and_then(|h| h.join().expect("sampler thread"));
        results
    });
    let wall = start.elapsed().as_secs_f64();
    let mut lat = vec![];
    let mut errors = 0;
    for r in results {
        let (l, e) = r?;
        lat.extend(l);
        errors += e;
    }
    lat.sort_by(f64::total_cmp);
    let q = |p: f64| quantile(&lat, p);
    Ok(serde_json::json!({
        "clients": clients,
        "requests": lat.len(),
        "errors": errors,
        "requests_per_s": lat.len() as f64 / wall,
        "p50_ms": q(0.5),
        "p99_ms": q(0.99),
        "server_peak_rss_mb": peak_rss_mb,
    }))
}
