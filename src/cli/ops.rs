//! The service's commands: `serve`, the container `healthcheck`, and `bench act`, a load
//! generator that drives a running service from a second process.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use base64::Engine;

use cptrl_policy::{EngineKind, Policy};

#[derive(clap::Args, Debug)]
pub struct ServeArgs {
    #[arg(long, env = "CPTRL_ADDR", default_value = "127.0.0.1:8080")]
    addr: std::net::SocketAddr,
    /// The SQLite database (created, and migrated, when missing).
    #[arg(long, env = "CPTRL_DB", default_value = "cptrl.db")]
    db: PathBuf,
    /// Folder of shipped `*.onnx` policies, imported at start (the same bytes only once).
    #[arg(long, env = "CPTRL_MODELS", default_value = "models")]
    models: PathBuf,
    /// Job workers (default: the number of cores); 0 serves the API and queues jobs for the
    /// workers of other processes on the same database.
    #[arg(long, env = "CPTRL_WORKERS")]
    workers: Option<usize>,
    /// Bearer token required by endpoints that change state. Required on a non-loopback address.
    #[arg(long, env = "CPTRL_TOKEN", hide_env_values = true)]
    token: Option<String>,
    #[arg(long, env = "CPTRL_ENGINE", default_value = "tract")]
    engine: EngineKind,
    /// Seeds sampled actions of requests that give no seed.
    #[arg(long, env = "CPTRL_SEED", default_value_t = 0)]
    seed: u64,
    /// Episodes an evaluation job commits at a time: at most this much work is lost to a crash.
    #[arg(long, env = "CPTRL_CHUNK_EPISODES", default_value_t = 256, value_parser = clap::value_parser!(u64).range(1..=100_000))]
    chunk_episodes: u64,
    /// Act requests for one policy are batched up to this many observations...
    #[arg(long, env = "CPTRL_MAX_BATCH", default_value_t = 64, value_parser = clap::value_parser!(u64).range(1..=4096))]
    max_batch: u64,
    /// ...or until the first has waited this long (ms); 0 batches what queued while the engine
    /// was busy, adding no latency.
    #[arg(long, env = "CPTRL_MAX_DELAY_MS", default_value_t = 0.0)]
    max_delay_ms: f64,
    /// Host names answered besides the bound address's own (comma-separated): a reverse
    /// proxy's or a DNS name. Requests for other `Host`s get 403, which stops DNS rebinding.
    #[arg(long, env = "CPTRL_ALLOWED_HOSTS", value_delimiter = ',')]
    allowed_hosts: Vec<String>,
}

pub(super) fn serve(a: ServeArgs) -> Result<()> {
    if a.token.is_none() && !a.addr.ip().is_loopback() {
        bail!(
            "refusing to serve on {} without a token: set CPTRL_TOKEN (or --token), or bind a loopback address",
            a.addr
        );
    }
    let workers = a.workers.unwrap_or_else(|| {
        std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get)
    });
    let cfg = cptrl_service::api::ServiceConfig {
        db: a.db.clone(),
        models_dir: a.models.clone(),
        workers,
        token: a.token,
        engine: a.engine,
        seed: a.seed,
        chunk_episodes: a.chunk_episodes as usize,
        batch: cptrl_policy::batch::BatchConfig {
            max_batch: a.max_batch as usize,
            max_delay: std::time::Duration::try_from_secs_f64(a.max_delay_ms / 1e3)
                .ok()
                .filter(|d| *d <= std::time::Duration::from_secs(1))
                .context("--max-delay-ms must be in 0..=1000")?,
        },
        allowed_hosts: a.allowed_hosts.clone(),
    };
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    runtime.block_on(async move {
        let service = cptrl_service::api::Service::start(cfg)
            .await
            .with_context(|| format!("opening {}", a.db.display()))?;
        let server =
            cptrl_service::api::Server::bind(a.addr, std::sync::Arc::clone(&service.state))
                .await
                .with_context(|| format!("binding {}", a.addr))?;
        tracing::info!(
            "cptrl serving on http://{} (database {}, models from {}, {workers} job workers)",
            server.local_addr,
            a.db.display(),
            a.models.display()
        );
        server
            .run_until_stopped(shutdown_signal())
            .await
            .context("serving")?;
        tracing::info!("stopping: running jobs checkpoint and return to the queue");
        service.shutdown().await;
        Ok(())
    })
}

/// Resolves on ctrl-c or SIGTERM.
async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {}
        _ = term => {}
    }
}

pub(super) fn healthcheck(addr: SocketAddr) -> Result<()> {
    let mut s = TcpStream::connect_timeout(&addr, Duration::from_secs(2))
        .with_context(|| format!("connecting to {addr}"))?;
    s.set_read_timeout(Some(Duration::from_secs(2)))?;
    write!(
        s,
        "GET /livez HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )?;
    let mut line = String::new();
    BufReader::new(s).read_line(&mut line)?;
    if line.split(' ').nth(1) != Some("200") {
        bail!("{addr}/livez answered {line:?}");
    }
    Ok(())
}

#[derive(clap::Subcommand, Debug)]
pub enum BenchCommand {
    /// Loads `POST /v1/policies/{id}/act` with batch-1 base64 observations from CONCURRENCY
    /// keep-alive connections, and times the bare engine on the same model for reference.
    Act {
        #[arg(long, default_value = "127.0.0.1:8080")]
        addr: SocketAddr,
        /// The served policy's ONNX file (its id is its SHA-256; the bare engine runs it too).
        #[arg(long)]
        policy: PathBuf,
        /// Comma-separated client counts.
        #[arg(long, default_value = "1,16,256")]
        concurrency: String,
        /// Seconds per client count.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// The engine of the bare-engine reference: the one the server runs.
        #[arg(long, env = "CPTRL_ENGINE", default_value = "tract")]
        engine: EngineKind,
    },
    /// Steps ENVS CrowdSim environments in lockstep (rendering included, uniform random
    /// actions, autoreset) in this process: the Rust rate the Python vector env is compared to
    /// (`benches/python_env.py`).
    Env {
        #[arg(long, default_value_t = 64)]
        envs: usize,
        /// Observation side (pixels).
        #[arg(long, default_value_t = 64)]
        size: usize,
        #[arg(long, default_value = "10")]
        peds: cptrl_sim::PedCount,
        /// Observations as `u8` (as SB3's CNN policies take them) rather than `f32`.
        #[arg(long)]
        uint8: bool,
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
    },
}

pub(super) fn bench(cmd: BenchCommand) -> Result<()> {
    match cmd {
        BenchCommand::Act {
            addr,
            policy,
            concurrency,
            seconds,
            engine,
        } => bench_act(addr, &policy, &concurrency, seconds, engine),
        BenchCommand::Env {
            envs,
            size,
            peds,
            uint8,
            seconds,
        } => bench_env(envs, size, peds, uint8, seconds),
    }
}

fn bench_env(
    envs: usize,
    size: usize,
    peds: cptrl_sim::PedCount,
    uint8: bool,
    seconds: f64,
) -> Result<()> {
    use cptrl_sim::{EnvBatch, ObsBuf, ScenarioConfig, StepBufs};
    use rand::{Rng, SeedableRng};
    let mut cfg = ScenarioConfig {
        peds,
        ..ScenarioConfig::default()
    };
    cfg.observation.width_px = size;
    cfg.observation.height_px = size;
    let mut batch = EnvBatch::new(std::sync::Arc::new(cfg), envs, true)?;
    let len = envs * batch.config().observation.len();
    let (mut f32s, mut u8s) = (vec![0f32; len], vec![0u8; len]);
    let mut obs = |step: &mut dyn FnMut(ObsBuf<'_>) -> Result<(), cptrl_sim::SimError>| {
        step(if uint8 {
            ObsBuf::U8(&mut u8s)
        } else {
            ObsBuf::F32(&mut f32s)
        })
    };
    let seeds: Vec<u64> = (0..envs as u64).collect();
    obs(&mut |buf| batch.reset(&seeds, None, buf))?;
    let k = batch.config().num_actions();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let (mut rewards, mut terminated, mut truncated) =
        (vec![0.0; envs], vec![false; envs], vec![false; envs]);
    let (start, mut steps) = (Instant::now(), 0u64);
    while start.elapsed().as_secs_f64() < seconds {
        let actions: Vec<usize> = (0..envs).map(|_| rng.random_range(0..k)).collect();
        obs(&mut |buf| {
            let out = StepBufs {
                obs: buf,
                rewards: &mut rewards,
                terminated: &mut terminated,
                truncated: &mut truncated,
            };
            batch.step(&actions, out).map(drop)
        })?;
        steps += envs as u64;
    }
    let wall_s = start.elapsed().as_secs_f64();
    println!(
        "{}",
        serde_json::json!({"envs": envs, "size": size, "uint8": uint8, "env_steps": steps,
            "wall_s": wall_s, "env_steps_per_s": steps as f64 / wall_s})
    );
    Ok(())
}

fn bench_act(
    addr: SocketAddr,
    policy: &std::path::Path,
    concurrency: &str,
    seconds: f64,
    engine: EngineKind,
) -> Result<()> {
    let p = Policy::load(policy, engine)?;
    let f = &p.file;
    let obs: Vec<f32> = (0..f.frames * f.height_px * f.width_px)
        .map(|i| ((i * 7) % 13) as f32 / 13.0)
        .collect();
    let b64 = base64::engine::general_purpose::STANDARD.encode(
        obs.iter()
            .flat_map(|v| v.to_le_bytes())
            .collect::<Vec<u8>>(),
    );
    let body = serde_json::json!({
        "observations": {"encoding": "f32_base64", "shape": [f.frames, f.height_px, f.width_px], "data": b64},
        "mode": "greedy"
    })
    .to_string();
    let path = format!("/v1/policies/{}/act", f.sha256);
    let window = Duration::from_secs_f64(seconds);
    let mut rows = vec![];
    for c in concurrency.split(',') {
        let clients: usize = c.trim().parse().context("--concurrency: numbers")?;
        rows.push(load(addr, &path, &body, clients, window)?);
    }
    // The bare engine on this machine, batch 1 and batch 64, for the ratio.
    let engine_rate = |batch: usize| -> Result<f64> {
        let input: Vec<f32> = obs
            .iter()
            .copied()
            .cycle()
            .take(obs.len() * batch)
            .collect();
        let t = Instant::now();
        let mut n = 0usize;
        while t.elapsed() < window / 2 {
            p.engine.run(&input, batch)?;
            n += batch;
        }
        Ok(n as f64 / t.elapsed().as_secs_f64())
    };
    let report = serde_json::json!({
        "policy": f.sha256,
        "engine": p.engine.name(),
        "observation": [f.frames, f.height_px, f.width_px],
        "server": rows,
        "bare_engine_obs_per_s": {"batch_1": engine_rate(1)?, "batch_64": engine_rate(64)?},
    });
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}

/// One keep-alive request; returns the status.
fn post(conn: &mut BufReader<TcpStream>, path: &str, body: &str) -> Result<u16> {
    let host = conn.get_ref().peer_addr()?;
    write!(
        conn.get_mut(),
        "POST {path} HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}",
        body.len()
    )?;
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
    let mut sink = vec![0u8; length];
    conn.read_exact(&mut sink)?;
    Ok(status)
}

fn load(
    addr: SocketAddr,
    path: &str,
    body: &str,
    clients: usize,
    window: Duration,
) -> Result<serde_json::Value> {
    let start = Instant::now();
    let results: Vec<Result<(Vec<f64>, usize)>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..clients)
            .map(|_| {
                s.spawn(move || -> Result<(Vec<f64>, usize)> {
                    let mut conn = BufReader::new(TcpStream::connect(addr)?);
                    conn.get_ref().set_nodelay(true)?;
                    let (mut lat, mut errors) = (vec![], 0);
                    while start.elapsed() < window {
                        let t = Instant::now();
                        if post(&mut conn, path, body)? == 200 {
                            lat.push(t.elapsed().as_secs_f64() * 1e3);
                        } else {
                            errors += 1;
                        }
                    }
                    Ok((lat, errors))
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("client thread"))
            .collect()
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
    let q = |p: f64| {
        lat.get(((lat.len() as f64 - 1.0) * p).round() as usize)
            .copied()
    };
    Ok(serde_json::json!({
        "clients": clients,
        "requests": lat.len(),
        "errors": errors,
        "requests_per_s": lat.len() as f64 / wall,
        "p50_ms": q(0.5),
        "p99_ms": q(0.99),
    }))
}
