//! The service's commands: `serve`, `worker`, the container `healthcheck`, and `bench` (`act`, the load
//! generator in `bench_act`, and `env`).

use std::io::{BufRead, BufReader, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};

use cptrl_policy::EngineKind;

/// What every process that runs jobs is told: the database, its workers and their leases.
#[derive(clap::Args, Debug)]
pub struct QueueArgs {
    /// The database: a SQLite file (`cptrl.db`, or `sqlite://cptrl.db`; created when missing)
    /// or a PostgreSQL server (`postgres://user:password@host:5432/name`), migrated on open.
    /// Every `serve` and `worker` process on one database shares its policies and its job
    /// queue; processes on several machines need PostgreSQL.
    #[arg(long, env = "CPTRL_DB", default_value = "cptrl.db")]
    db: cptrl_store::Location,
    /// Job workers (default: the number of cores). For `serve`, 0 serves the API and queues
    /// jobs for the workers of other processes on the same database.
    #[arg(long, env = "CPTRL_WORKERS")]
    workers: Option<usize>,
    /// Inference engine for every model: auto (direct where the graph is its Conv/ReLU/Gemm
    /// family, else onnxruntime where its library loads, else tract), direct, ort or tract.
    #[arg(long, env = "CPTRL_ENGINE", default_value = "auto")]
    engine: EngineKind,
    /// Episodes an evaluation job commits at a time: at most this much work is lost to a crash.
    #[arg(long, env = "CPTRL_CHUNK_EPISODES", default_value_t = 256, value_parser = clap::value_parser!(u64).range(1..=100_000))]
    chunk_episodes: u64,
    /// Seconds a worker's claim on a job lasts unless renewed (it renews every third of it). A
    /// job whose worker died is taken over this long after its last renewal.
    #[arg(long, env = "CPTRL_LEASE_S", default_value_t = 30, value_parser = clap::value_parser!(u64).range(1..=3600))]
    lease_s: u64,
    /// How often an idle worker looks for work that no one woke it for: jobs queued through
    /// another process, chunks of another worker's evaluation, leases run out (ms).
    #[arg(long, env = "CPTRL_POLL_MS", default_value_t = 1000, value_parser = clap::value_parser!(u64).range(10..=60_000))]
    poll_ms: u64,
    /// Memory the loaded policies may take, in MiB: beyond it the least recently used are
    /// dropped (and reloaded from the database when next asked for).
    #[arg(long, env = "CPTRL_MODEL_CACHE_MB", default_value_t = 1024, value_parser = clap::value_parser!(u64).range(1..=1_048_576))]
    model_cache_mb: u64,
    /// Claims a job gets (workers lost, or retryable failures) before it fails for good.
    #[arg(long, env = "CPTRL_MAX_ATTEMPTS", default_value_t = 3, value_parser = clap::value_parser!(u32).range(1..=100))]
    max_attempts: u32,
    /// glibc malloc arenas the process may use (0: glibc's default, 8 per core). One keeps the
    /// peak memory of many concurrent act bodies at about two thirds of the default's at the
    /// same throughput (benches/README.md, "Act over HTTP").
    #[arg(long, env = "CPTRL_MALLOC_ARENAS", default_value_t = 1, value_parser = clap::value_parser!(u32).range(0..=1024))]
    malloc_arenas: u32,
}

impl QueueArgs {
    fn workers(&self) -> usize {
        self.workers.unwrap_or_else(|| {
            std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get)
        })
    }

    /// Caps glibc's malloc arenas; called before the runtime starts any thread.
    fn limit_malloc_arenas(&self) {
        super::malloc::limit_arenas(self.malloc_arenas);
    }

    fn lease(&self) -> cptrl_store::LeaseTerms {
        cptrl_store::LeaseTerms {
            duration: Duration::from_secs(self.lease_s),
            max_attempts: self.max_attempts,
        }
    }
}

#[derive(clap::Args, Debug)]
pub struct ServeArgs {
    #[arg(long, env = "CPTRL_ADDR", default_value = "127.0.0.1:8080")]
    addr: std::net::SocketAddr,
    #[command(flatten)]
    queue: QueueArgs,
    /// Folder of shipped `*.onnx` policies, imported at start (the same bytes only once).
    #[arg(long, env = "CPTRL_MODELS", default_value = "models")]
    models: PathBuf,
    /// Bearer token required by endpoints that change state. Required on a non-loopback address.
    #[arg(long, env = "CPTRL_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// Seeds sampled actions of requests that give no seed.
    #[arg(long, env = "CPTRL_SEED", default_value_t = 0)]
    seed: u64,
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
    let workers = a.queue.workers();
    let db = a.queue.db.clone();
    let cfg = crate::service::ServiceConfig {
        db: db.clone(),
        models_dir: a.models.clone(),
        workers,
        token: a.token,
        engine: a.queue.engine,
        seed: a.seed,
        chunk_episodes: a.queue.chunk_episodes as usize,
        lease: a.queue.lease(),
        poll: Duration::from_millis(a.queue.poll_ms),
        registry_bytes: (a.queue.model_cache_mb as usize) << 20,
        batch: cptrl_serving::batch::BatchConfig {
            max_batch: a.max_batch as usize,
            max_delay: std::time::Duration::try_from_secs_f64(a.max_delay_ms / 1e3)
                .ok()
                .filter(|d| *d <= std::time::Duration::from_secs(1))
                .context("--max-delay-ms must be in 0..=1000")?,
        },
        allowed_hosts: a.allowed_hosts.clone(),
    };
    a.queue.limit_malloc_arenas();
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    runtime.block_on(async move {
        let service = crate::service::Service::start(cfg)
            .await
            .with_context(|| format!("opening {db}"))?;
        let server = cptrl_api::Server::bind(a.addr, std::sync::Arc::clone(&service.state))
            .await
            .with_context(|| format!("binding {}", a.addr))?;
        tracing::info!(
            "cptrl serving on http://{} (database {db}, models from {}, {workers} job workers)",
            server.local_addr,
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

/// `cptrl worker`: job workers on the database, no HTTP, until ctrl-c or SIGTERM (then running
/// jobs checkpoint and go back to the queue).
pub(super) fn worker(a: QueueArgs) -> Result<()> {
    let workers = a.workers();
    if workers == 0 {
        bail!("--workers must be at least 1 for `cptrl worker`");
    }
    let cfg = cptrl_jobs::QueueConfig {
        workers,
        name: cptrl_jobs::process_name(),
        lease: a.lease(),
        poll: Duration::from_millis(a.poll_ms),
        work_dir: cptrl_jobs::QueueConfig::work_dir_for(&a.db),
        chunk_episodes: a.chunk_episodes as usize,
    };
    a.limit_malloc_arenas();
    // A worker's heaviest jobs are training (`train`, Stage 2); it answers no act requests, the
    // load whose peak memory `serve` keeps glibc's defaults for.
    super::malloc::keep_freed_memory();
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    runtime.block_on(async move {
        let name = cfg.name.clone();
        let (queue, handles) =
            cptrl_jobs::Queue::open(&a.db, a.engine, (a.model_cache_mb as usize) << 20, cfg)
                .await
                .with_context(|| format!("opening {}", a.db))?;
        tracing::info!(
            "cptrl worker {name}: {workers} job workers on database {}",
            a.db
        );
        shutdown_signal().await;
        tracing::info!("stopping: running jobs checkpoint and return to the queue");
        queue.shutdown(handles).await;
        queue.library().store().close().await;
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
    /// Loads the act route with batch-1 observations from CONCURRENCY keep-alive connections,
    /// in each of PROTOCOLS (`/v1` act with f32 or u8 base64, `/v2` infer with JSON or binary
    /// tensors), and times the bare engine on the same model for reference.
    Act {
        #[arg(long, default_value = "127.0.0.1:8080")]
        addr: SocketAddr,
        /// Comma-separated: v1-f32, v1-u8, v2-json, v2-binary.
        #[arg(long, default_value = "v1-f32")]
        protocols: String,
        /// Post to this path instead of the protocol's own (a reference server that takes
        /// `/v1` act bodies, such as `benches/fastapi_reference.py`).
        #[arg(long)]
        path: Option<String>,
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
        #[arg(long, env = "CPTRL_ENGINE", default_value = "auto")]
        engine: EngineKind,
        /// The server's process id: its peak resident memory during each load is reported
        /// (`server_peak_rss_mb`, sampled every 50 ms from `/proc`).
        #[arg(long)]
        server_pid: Option<u32>,
    },
    /// Runs a service under mixed load for MINUTES — act requests from CLIENTS keep-alive
    /// connections and evaluation jobs one after another — and prints a JSON line a minute:
    /// the server's resident memory, open file descriptors and database connections, and the
    /// minute's act latency; then the slope of each, so a leak shows.
    Soak {
        #[arg(long, default_value = "127.0.0.1:8080")]
        addr: SocketAddr,
        /// The served policy's ONNX file (its id is its SHA-256): acted with and evaluated.
        #[arg(long)]
        policy: PathBuf,
        /// The server's process id (its memory and files are read from `/proc`).
        #[arg(long)]
        server_pid: u32,
        #[arg(long, default_value_t = 30)]
        minutes: u32,
        #[arg(long, default_value_t = 8)]
        clients: usize,
        /// Episodes in each evaluation job.
        #[arg(long, default_value_t = 500)]
        job_episodes: u32,
        /// The server's token, for queueing the jobs.
        #[arg(long, env = "CPTRL_TOKEN")]
        token: Option<String>,
    },
    /// Times each inference engine on one model at each batch size, beside PyPI onnxruntime
    /// run from Python on the same file in the same run (`benches/onnxruntime_reference.py`),
    /// one JSON line per engine and batch with its ratio to that reference.
    Engine {
        /// `paper` (the paper's network, random weights), `cpu` (the shipped Stage 1 model) or
        /// an ONNX file.
        #[arg(long, default_value = "paper")]
        model: String,
        /// Comma-separated batch sizes.
        #[arg(long, default_value = "1,64", value_delimiter = ',')]
        batch: Vec<usize>,
        /// Comma-separated engines: tract, direct, ort.
        #[arg(long, default_value = "tract,direct,ort", value_delimiter = ',')]
        engines: Vec<EngineKind>,
        #[arg(long, default_value_t = 3.0)]
        seconds: f64,
        /// The reference script (python3 with onnxruntime and numpy); `none` skips it.
        #[arg(long, default_value = concat!(env!("CARGO_MANIFEST_DIR"), "/benches/onnxruntime_reference.py"))]
        reference: String,
    },
    /// Steps ENVS CrowdSim environments in lockstep (rendering included, uniform random
    /// actions, autoreset) in this process: the Rust rate the Python vector env is compared to
    /// (`benches/python_env.py`).
    Env(EnvBench),
    /// Stage 2's gradient estimators at one head of POLICY: for each objective, the cosine
    /// between independent estimates and to a high-budget likelihood-ratio reference (the
    /// gradient's signal-to-noise), and episodes/s; one JSON line per estimator and objective.
    Stage2(super::bench_stage2::Stage2Bench),
    /// Episodes per second the store accepts from each count of concurrent WRITERS committing
    /// evaluation chunks as workers do (claim under a lease, store and mark done in one fenced
    /// transaction); one JSON line per count. Point `--db` at a scratch database.
    Store {
        /// A SQLite file or a `postgres://` URL (a scratch database: the benchmark writes jobs,
        /// an evaluation and its episodes there).
        #[arg(long)]
        db: cptrl_store::Location,
        /// Comma-separated writer counts.
        #[arg(long, default_value = "1,2,4,8,16", value_delimiter = ',')]
        writers: Vec<usize>,
        #[arg(long, default_value_t = 3.0)]
        seconds: f64,
        #[arg(long, default_value_t = 64, value_parser = clap::value_parser!(u64).range(1..=10_000))]
        chunk_episodes: u64,
    },
}

pub(super) fn bench(cmd: BenchCommand) -> Result<()> {
    match cmd {
        BenchCommand::Act {
            addr,
            protocols,
            path,
            policy,
            concurrency,
            seconds,
            engine,
            server_pid,
        } => super::bench_act::run(super::bench_act::ActBench {
            addr,
            protocols: &protocols,
            path: path.as_deref(),
            policy: &policy,
            concurrency: &concurrency,
            seconds,
            engine,
            server_pid,
        }),
        BenchCommand::Soak {
            addr,
            policy,
            server_pid,
            minutes,
            clients,
            job_episodes,
            token,
        } => super::bench_soak::run(super::bench_soak::SoakBench {
            addr,
            policy: &policy,
            server_pid,
            minutes,
            clients,
            job_episodes,
            token: token.as_deref(),
        }),
        BenchCommand::Engine {
            model,
            batch,
            engines,
            seconds,
            reference,
        } => super::bench_engine::run(super::bench_engine::EngineBench {
            model: &model,
            batches: &batch,
            engines: &engines,
            seconds,
            reference: (reference != "none").then(|| Path::new(&reference)),
        }),
        BenchCommand::Env(b) => bench_envs(&b),
        BenchCommand::Stage2(b) => super::bench_stage2::run(b),
        BenchCommand::Store {
            db,
            writers,
            seconds,
            chunk_episodes,
        } => super::bench_store::run(super::bench_store::StoreBench {
            db: &db,
            writers: &writers,
            seconds,
            chunk_episodes: chunk_episodes as usize,
        }),
    }
}

/// `cptrl bench env`'s settings.
#[derive(Debug, clap::Args)]
pub(super) struct EnvBench {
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
    /// Seconds each scene is stepped in each round.
    #[arg(long, default_value_t = 2.0)]
    seconds: f64,
    /// Rounds, each timing the open arena and then every scene: a scene's rate is its
    /// median over the rounds, its ratio the median of its ratios to the same round's open
    /// arena (a busy machine moves a single run's rates by half).
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u32).range(1..=100))]
    rounds: u32,
    /// Robot-centred frames (as Stage 1 trains), drawn afresh every step, instead of the
    /// paper's arena-centred ones.
    #[arg(long)]
    robot_centred: bool,
    /// Comma-separated scenario files whose scenes (arena, route, obstacles) are timed
    /// beside the open arena in the same rounds, each with its rate relative to it.
    #[arg(long, value_delimiter = ',')]
    scenes: Vec<PathBuf>,
}

/// `cptrl bench env`: the open arena and every scene in the same rounds, one JSON line each.
fn bench_envs(b: &EnvBench) -> Result<()> {
    let mut open = cptrl_sim::ScenarioConfig {
        peds: b.peds,
        ..Default::default()
    };
    open.observation.width_px = b.size;
    open.observation.height_px = b.size;
    if b.robot_centred {
        open.observation.frame = cptrl_sim::FrameMode::RobotCentred;
    }
    let mut timed = vec![("open".to_string(), open.clone())];
    for path in &b.scenes {
        let scene = super::load_scenario(Some(path))?;
        let cfg = open.in_scene(Some(scene.arena), Some(&scene.route), &scene.obstacles);
        timed.push((path.display().to_string(), cfg));
    }
    let rates = env_rounds(&timed, b.rounds, |cfg| {
        bench_env(cfg, b.envs, b.uint8, b.seconds)
    })?;
    for ((name, _), rate) in timed.iter().zip(rates) {
        println!(
            "{}",
            serde_json::json!({"scene": name, "envs": b.envs, "size": b.size, "uint8": b.uint8,
                "robot_centred": b.robot_centred, "rounds": b.rounds,
                "env_steps_per_s": rate.median, "vs_open": rate.vs_open,
                "vs_open_min": rate.vs_open_min, "vs_open_max": rate.vs_open_max})
        );
    }
    Ok(())
}

/// One scene's rates over the rounds of `cptrl bench env`.
#[derive(Debug, PartialEq)]
struct SceneRate {
    /// Median env-steps/s.
    median: f64,
    /// Median, least and greatest ratio to the open arena's rate in the same round.
    vs_open: f64,
    vs_open_min: f64,
    vs_open_max: f64,
}

/// Times every scene once per round, the first (the open arena) first, logging each timing as
/// it ends; the rates per scene (the first's ratios are all 1).
fn env_rounds<T>(
    scenes: &[(String, T)],
    rounds: u32,
    mut time: impl FnMut(&T) -> Result<f64>,
) -> Result<Vec<SceneRate>> {
    let mut rates = vec![Vec::new(); scenes.len()];
    for round in 1..=rounds {
        for ((name, scene), rates) in scenes.iter().zip(&mut rates) {
            let rate = time(scene)?;
            tracing::info!(round, rounds, scene = %name, env_steps_per_s = rate, "bench env");
            rates.push(rate);
        }
    }
    let median = |v: &[f64]| cptrl_risk::measures::quantile(v, 0.5);
    let open = rates[0].clone();
    rates
        .iter()
        .map(|r| {
            let ratios: Vec<f64> = r.iter().zip(&open).map(|(x, o)| x / o).collect();
            Ok(SceneRate {
                median: median(r)?,
                vs_open: median(&ratios)?,
                vs_open_min: ratios.iter().copied().fold(f64::INFINITY, f64::min),
                vs_open_max: ratios.iter().copied().fold(f64::NEG_INFINITY, f64::max),
            })
        })
        .collect()
}

/// Env-steps/s of `envs` environments of `cfg` stepped in lockstep for `seconds`.
fn bench_env(
    cfg: &cptrl_sim::ScenarioConfig,
    envs: usize,
    uint8: bool,
    seconds: f64,
) -> Result<f64> {
    use cptrl_sim::{EnvBatch, ObsBuf, StepBufs};
    use rand::{Rng, SeedableRng};
    let mut batch = EnvBatch::new(std::sync::Arc::new(cfg.clone()), envs, true)?;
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
    Ok(steps as f64 / start.elapsed().as_secs_f64())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// By hand: the open arena at 100, 200 and 120 env-steps/s over three rounds and a scene at
    /// 50, 60 and 30 give the scene ratios 0.5, 0.3 and 0.25, so its median ratio is 0.3 (not
    /// the ratio of the medians, 50 / 120) and its median rate 50.
    #[test]
    fn a_scenes_ratio_is_the_median_of_its_rounds_ratios() {
        let scenes = [("open".to_string(), 0), ("hall".to_string(), 1)];
        let mut timings = [100.0, 50.0, 200.0, 60.0, 120.0, 30.0].into_iter();
        let mut calls = Vec::new();
        let rates = env_rounds(&scenes, 3, |&scene| {
            calls.push(scene);
            Ok(timings.next().unwrap())
        })
        .unwrap();
        assert_eq!(calls, [0, 1, 0, 1, 0, 1], "open first in every round");
        assert_eq!(
            rates,
            [
                SceneRate {
                    median: 120.0,
                    vs_open: 1.0,
                    vs_open_min: 1.0,
                    vs_open_max: 1.0
                },
                SceneRate {
                    median: 50.0,
                    vs_open: 0.3,
                    vs_open_min: 0.25,
                    vs_open_max: 0.5
                },
            ]
        );
    }
}
