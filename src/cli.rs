//! The command line: the binary's edge, where library errors become messages and exit codes.

use std::fs::File;
use std::io::{BufRead, BufWriter, Write};
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use serde::{Deserialize, Serialize};

use crate::eval::{self, EvalConfig};
use crate::experiment::{self, ReproduceConfig};
use crate::fsio;
use crate::policy::build::{self, CnnSpec, CnnWeights, HeadStyle, Naming};
use crate::policy::contract::{DEFAULT_MAX_BYTES, ModelFile, standard_metadata};
use crate::policy::{ActionMode, EngineKind, Lineage, Policy};
use crate::risk::Objective;
use crate::risk::report::{RiskRequest, SampleInput, report};
use crate::sim::orca::CircleExample;
use crate::sim::{
    Baseline, BaselineController, Env, Orca, OrcaAgent, OrcaParams, PedCount, ScenarioConfig, Vec2,
    picture, run_episode,
};
use crate::train::ppo::{self, PpoConfig, Preset};
use crate::train::spsa::{AdamConfig, SpsaConfig};
use crate::train::stage2::{self, Stage2Config};

#[derive(Debug, Parser)]
#[command(
    name = "cptrl",
    version,
    about = "Deep CPT-RL: risk-sensitive crowd navigation"
)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Serves the policies in the models folder over HTTP (see docs/API.md).
    Serve {
        #[arg(long, env = "CPTRL_ADDR", default_value = "127.0.0.1:8080")]
        addr: std::net::SocketAddr,
        /// Folder of shipped `*.onnx` policies to load at start.
        #[arg(long, env = "CPTRL_MODELS", default_value = "models")]
        models: PathBuf,
        /// Seeds sampled actions of requests that give no seed.
        #[arg(long, env = "CPTRL_SEED", default_value_t = 0)]
        seed: u64,
    },
    /// CrowdSim episodes.
    #[command(subcommand)]
    Sim(SimCommand),
    /// The ORCA pedestrian model on its own, for comparison with other implementations.
    #[command(subcommand)]
    Orca(OrcaCommand),
    /// Policy files: inspect one, or write an untrained conforming network.
    #[command(subcommand)]
    Policy(PolicyCommand),
    /// Stage 1: trains the CNN policy with PPO and writes it as a conforming ONNX file.
    Train(TrainArgs),
    /// The paper's experiment end to end: Stage 1, Stage 2 for AVG/CPT/CVaR, evaluation, tables
    /// and figures. Resumable: run the same command again to continue.
    Reproduce {
        /// cpu or paper: the config in `configs/reproduce-PRESET.json`.
        #[arg(long, default_value = "cpu")]
        preset: String,
        /// A config file instead of the preset's.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Start from this Stage 1 model instead of training one.
        #[arg(long)]
        stage1: Option<PathBuf>,
        #[arg(long, default_value = "reproduction")]
        out: PathBuf,
    },
    /// Stage 2 of Algorithm 2: re-initialise the policy head and optimise it for a risk measure.
    Stage2(Stage2Args),
    /// Evaluates a policy on seeded episodes and prints the Table 1/2 statistics as JSON.
    Evaluate(EvaluateArgs),
    /// Risk measures and statistics of samples read from a file or stdin: one number per line, or
    /// JSON `{"samples": [...], "reference": ..., "measure": {...}}`; prints a JSON report.
    Risk {
        /// Input file (default: stdin).
        #[arg(long)]
        input: Option<PathBuf>,
        /// Measure to evaluate: mean, cvar:ALPHA, cpt or exp:BETA (overrides the JSON's).
        #[arg(long)]
        measure: Option<Objective>,
    },
}

#[derive(Debug, Subcommand)]
enum SimCommand {
    /// Runs one episode and prints its outcome as JSON.
    Run {
        /// Scenario seed: fixes spawn, goals and every later draw.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Pedestrians: N, or A-B drawn uniformly by the seed.
        #[arg(long)]
        peds: Option<PedCount>,
        /// Baseline controller: stop, random or greedy.
        #[arg(long, default_value = "greedy")]
        policy: Baseline,
        /// Scenario config (JSON; missing fields take the paper's defaults).
        #[arg(long, env = "CPTRL_SCENARIO")]
        config: Option<PathBuf>,
        /// Writes every agent's position per step as JSON.
        #[arg(long)]
        trajectory: Option<PathBuf>,
        /// Writes a PNG strip of up to 16 observation frames spread over the episode.
        #[arg(long)]
        render: Option<PathBuf>,
    },
}

#[derive(Debug, Subcommand)]
enum OrcaCommand {
    /// RVO2's Circle example; prints agent positions after each step as JSON lines.
    Circle {
        #[arg(short = 'n', long, default_value_t = 250)]
        agents: usize,
        /// Radius of the starting circle (m).
        #[arg(long, default_value_t = 200.0)]
        radius: f64,
        /// Stop after this many steps even if not all agents arrived.
        #[arg(long, default_value_t = 10_000)]
        steps: usize,
    },
    /// Reads JSON lines `{"agents": [...], "params": {...}, "dt_s": 0.25}` on stdin and prints
    /// each line's new velocities as `{"velocities": [[vx, vy], ...]}`.
    Replay,
}

#[derive(Debug, Subcommand)]
enum PolicyCommand {
    /// Validates a file against the model contract and prints what it declares.
    Inspect { file: PathBuf },
    /// Writes a randomly initialised network of the paper's architecture (or a smaller input).
    Random {
        #[arg(long)]
        out: PathBuf,
        /// Observation side in pixels (paper: 126; the paper's kernels need at least 36).
        #[arg(long, default_value_t = 126)]
        size: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

#[derive(Debug, clap::Args)]
struct TrainArgs {
    /// Network and observation size: cpu (64×64, sized for 2 cores), paper (126×126), tiny.
    #[arg(long, default_value = "cpu")]
    preset: Preset,
    /// Environment steps to train for.
    #[arg(long, default_value_t = 2_000_000)]
    steps: u64,
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// PPO settings (JSON, see `train::ppo::PpoConfig`); --preset/--steps/--seed override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Resumable state; an existing file for the same settings is resumed.
    /// Default: OUT with `.checkpoint.json` appended.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    #[arg(long, default_value_t = 5)]
    checkpoint_every: u64,
    /// Learning curve, one JSON object per update. Default: OUT with `.curve.jsonl` appended.
    #[arg(long)]
    curve: Option<PathBuf>,
}

#[derive(Debug, clap::Args)]
struct Stage2Args {
    /// The Stage 1 policy (ONNX).
    #[arg(long)]
    policy: PathBuf,
    /// mean, cvar:ALPHA, cpt (the paper's) or exp:BETA.
    #[arg(long, default_value = "cpt")]
    objective: Objective,
    /// Where to write the retrained policy (ONNX).
    #[arg(long)]
    out: PathBuf,
    /// Updates N.
    #[arg(long, default_value_t = 1500)]
    updates: u64,
    /// Perturbations M averaged per update.
    #[arg(long, default_value_t = 4)]
    perturbations: usize,
    /// Episodes m per objective estimate.
    #[arg(long, default_value_t = 32)]
    episodes: usize,
    /// Initial perturbation size δ₀.
    #[arg(long, default_value_t = 0.02)]
    delta0: f64,
    /// Adam step size.
    #[arg(long, default_value_t = 0.01)]
    lr: f64,
    /// Pedestrians per training episode: N or A-B.
    #[arg(long, default_value = "10")]
    peds: PedCount,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// sample (the stochastic policy, as optimised) or greedy.
    #[arg(long, default_value = "sample")]
    mode: ActionMode,
    /// Resumable state; an existing file for the same policy and settings is resumed.
    /// Default: OUT with `.checkpoint.json` appended.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    #[arg(long, default_value_t = 10)]
    checkpoint_every: u64,
    /// Inference engine: tract, or ort (needs the `ort` feature and ORT_DYLIB_PATH).
    #[arg(long, env = "CPTRL_ENGINE", default_value = "tract")]
    engine: EngineKind,
    /// Writes the learning curve (one JSON object per update) here.
    #[arg(long)]
    curve: Option<PathBuf>,
}

#[derive(Debug, clap::Args)]
struct EvaluateArgs {
    #[arg(long)]
    policy: PathBuf,
    #[arg(long, default_value_t = 5000)]
    episodes: usize,
    /// N, or A-B drawn uniformly by each seed.
    #[arg(long, default_value = "10")]
    peds: PedCount,
    /// Episode i uses seed SEED_BASE + i: the same seeds for every model and condition.
    #[arg(long, default_value_t = 1_000_000)]
    seed_base: u64,
    #[arg(long, default_value = "sample")]
    mode: ActionMode,
    /// Writes every episode outcome as a JSON line.
    #[arg(long)]
    episodes_out: Option<PathBuf>,
    /// Inference engine: tract, or ort (needs the `ort` feature and ORT_DYLIB_PATH).
    #[arg(long, env = "CPTRL_ENGINE", default_value = "tract")]
    engine: EngineKind,
}

/// One line of `cptrl orca replay` input.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ReplayCase {
    agents: Vec<OrcaAgent>,
    #[serde(default)]
    params: OrcaParams,
    #[serde(default = "default_dt")]
    dt_s: f64,
}

fn default_dt() -> f64 {
    0.25
}

#[derive(Serialize)]
struct ReplayResult<'a> {
    velocities: &'a [Vec2],
}

/// Parses the arguments, runs the command, and turns an error into a message and exit code 2.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Sim(SimCommand::Run {
            seed,
            peds,
            policy,
            config,
            trajectory,
            render,
        }) => sim_run(seed, peds, policy, config, trajectory, render),
        Command::Orca(OrcaCommand::Circle {
            agents,
            radius,
            steps,
        }) => orca_circle(agents, radius, steps),
        Command::Orca(OrcaCommand::Replay) => orca_replay(),
        Command::Risk { input, measure } => risk(input, measure),
        Command::Stage2(args) => stage2(args),
        Command::Train(args) => train(args),
        Command::Serve { addr, models, seed } => serve(addr, &models, seed),
        Command::Reproduce {
            preset,
            config,
            stage1,
            out,
        } => reproduce(&preset, config, stage1, &out),
        Command::Policy(PolicyCommand::Inspect { file }) => policy_inspect(&file),
        Command::Policy(PolicyCommand::Random { out, size, seed }) => {
            policy_random(&out, size, seed)
        }
        Command::Evaluate(args) => evaluate(args),
    }
}

fn progress_bar(len: u64, what: &str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(len);
    bar.set_style(
        indicatif::ProgressStyle::with_template(&format!("{{elapsed_precise}} [{{bar:30}}] {{pos}}/{{len}} {what} ({{per_sec}}, ETA {{eta}}) {{msg}}"))
            .expect("valid template"),
    );
    bar
}

fn policy_inspect(path: &std::path::Path) -> Result<()> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let f = ModelFile::parse(&bytes, DEFAULT_MAX_BYTES)?;
    println!(
        "{}",
        serde_json::to_string_pretty(&serde_json::json!({
            "sha256": f.sha256,
            "bytes": bytes.len(),
            "observation": [f.frames, f.height_px, f.width_px],
            "actions": f.actions,
            "features": f.features,
            "head": f.head,
            "scenario_from_metadata": f.scenario_from_metadata,
            "scenario": f.scenario,
            "lineage": f.lineage,
        }))?
    );
    Ok(())
}

fn policy_random(out: &std::path::Path, size: usize, seed: u64) -> Result<()> {
    if !(36..=512).contains(&size) {
        bail!("--size must be in 36..=512 (the paper's kernels need 36 pixels), got {size}");
    }
    let spec = CnnSpec {
        height_px: size,
        width_px: size,
        ..CnnSpec::paper()
    };
    let mut scenario = ScenarioConfig::default();
    scenario.observation.height_px = size;
    scenario.observation.width_px = size;
    let lineage = Lineage {
        stage: "untrained".into(),
        ..Lineage::default()
    };
    let proto = build::to_onnx(
        &CnnWeights::random(&spec, seed),
        Naming::Cptrl,
        HeadStyle::Gemm,
        &standard_metadata(&scenario, &lineage),
    );
    fsio::write_atomic(out, &prost::Message::encode_to_vec(&proto))
        .with_context(|| format!("writing {}", out.display()))?;
    Ok(())
}

/// `path` with `suffix` appended to its file name.
fn sibling(path: &std::path::Path, suffix: &str) -> PathBuf {
    let mut p = path.to_path_buf().into_os_string();
    p.push(suffix);
    p.into()
}

fn train(a: TrainArgs) -> Result<()> {
    let mut cfg: PpoConfig = match &a.config {
        Some(p) => serde_json::from_str(
            &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
        )
        .with_context(|| format!("parsing {}", p.display()))?,
        None => PpoConfig::default(),
    };
    cfg.preset = a.preset;
    cfg.total_steps = a.steps;
    cfg.seed = a.seed;
    let checkpoint = a
        .checkpoint
        .clone()
        .unwrap_or_else(|| sibling(&a.out, ".checkpoint.json"));
    let curve = a
        .curve
        .clone()
        .unwrap_or_else(|| sibling(&a.out, ".curve.jsonl"));
    let bar = progress_bar(cfg.updates() * (cfg.envs * cfg.window) as u64, "steps");
    let run = ppo::train(
        &cfg,
        Some(&checkpoint),
        a.checkpoint_every,
        &AtomicBool::new(false),
        |p| {
            bar.set_position(p.point.env_steps);
            let fmt = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.3}"));
            bar.set_message(format!(
                "reward {} success {} entropy {:.2}{}",
                fmt(p.point.mean_reward),
                fmt(p.point.success_rate),
                p.point.entropy,
                p.point
                    .eval_mean_reward
                    .map_or(String::new(), |r| format!(" | held-out reward {r:.3}"))
            ));
        },
    )?;
    bar.finish();
    let lines: String = run
        .curve
        .iter()
        .map(|p| serde_json::to_string(p).expect("serialises") + "\n")
        .collect();
    fsio::write_atomic(&curve, lines.as_bytes())
        .with_context(|| format!("writing {}", curve.display()))?;
    fsio::write_atomic(&a.out, &ppo::export_run(&run)?)
        .with_context(|| format!("writing {}", a.out.display()))?;
    println!(
        "{}",
        serde_json::json!({ "out": a.out, "updates": run.update, "env_steps": run.curve.last().map(|p| p.env_steps), "curve": curve })
    );
    Ok(())
}

fn reproduce(
    preset: &str,
    config: Option<PathBuf>,
    stage1: Option<PathBuf>,
    out: &std::path::Path,
) -> Result<()> {
    let text = match &config {
        Some(p) => {
            std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?
        }
        None => match preset {
            "cpu" => include_str!("../configs/reproduce-cpu.json").to_string(),
            "paper" => include_str!("../configs/reproduce-paper.json").to_string(),
            other => bail!("--preset {other:?}: expected cpu or paper (or give --config)"),
        },
    };
    let cfg: ReproduceConfig =
        serde_json::from_str(&text).context("parsing the reproduction config")?;
    let started = std::time::Instant::now();
    let results = experiment::reproduce(
        &cfg,
        out,
        stage1.as_deref(),
        &AtomicBool::new(false),
        |stage| {
            eprintln!("[{:>7.0} s] {stage}", started.elapsed().as_secs_f64());
        },
    )?;
    print!("{}", experiment::tables(&results));
    eprintln!("results in {}", out.display());
    Ok(())
}

fn serve(addr: std::net::SocketAddr, models: &std::path::Path, seed: u64) -> Result<()> {
    let state = std::sync::Arc::new(crate::api::AppState::from_models_dir(models, seed)?);
    let loaded = state.policies.len();
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    runtime.block_on(async move {
        let server = crate::api::Server::bind(addr, state)
            .await
            .with_context(|| format!("binding {addr}"))?;
        eprintln!(
            "cptrl serving {loaded} policies from {} on http://{}",
            models.display(),
            server.local_addr
        );
        server
            .run_until_stopped(async {
                let _ = tokio::signal::ctrl_c().await;
            })
            .await
            .context("serving")
    })
}

fn stage2(a: Stage2Args) -> Result<()> {
    let policy = Policy::load(&a.policy, a.engine)?;
    let cfg = Stage2Config {
        objective: a.objective,
        updates: a.updates,
        spsa: SpsaConfig {
            delta0: a.delta0,
            perturbations: a.perturbations,
            episodes: a.episodes,
            adam: AdamConfig {
                lr: a.lr,
                ..AdamConfig::default()
            },
            ..Stage2Config::default().spsa
        },
        peds: a.peds,
        seed: a.seed,
        mode: a.mode,
        checkpoint_every: a.checkpoint_every,
        ..Stage2Config::default()
    };
    let checkpoint = a
        .checkpoint
        .clone()
        .unwrap_or_else(|| sibling(&a.out, ".checkpoint.json"));
    let bar = progress_bar(cfg.updates, "updates");
    let cancel = AtomicBool::new(false);
    let run = stage2::run(&policy, &cfg, Some(&checkpoint), &cancel, |p| {
        if p.update == p.resumed_from + 1 && p.resumed_from > 0 {
            bar.println(format!("resumed from update {}", p.resumed_from));
        }
        bar.set_position(p.update);
        bar.set_message(format!("{} {:.4}", cfg.objective, p.point.objective));
    })?;
    bar.finish();
    fsio::write_atomic(&a.out, &stage2::export(&policy, &run)?)
        .with_context(|| format!("writing {}", a.out.display()))?;
    if let Some(path) = &a.curve {
        let lines: String = run
            .curve
            .iter()
            .map(|p| serde_json::to_string(p).expect("serialises") + "\n")
            .collect();
        fsio::write_atomic(path, lines.as_bytes())
            .with_context(|| format!("writing {}", path.display()))?;
    }
    let last = run.curve.last().map(|p| p.objective);
    println!(
        "{}",
        serde_json::json!({ "out": a.out, "updates": run.state.iteration, "objective": cfg.objective.label(), "final_estimate": last })
    );
    Ok(())
}

fn evaluate(a: EvaluateArgs) -> Result<()> {
    let policy = Policy::load(&a.policy, a.engine)?;
    let cfg = EvalConfig {
        episodes: a.episodes,
        peds: a.peds,
        seed_base: a.seed_base,
        mode: a.mode,
        ..EvalConfig::default()
    };
    let mut sink = match &a.episodes_out {
        Some(p) => Some(BufWriter::new(
            File::create(p).with_context(|| format!("creating {}", p.display()))?,
        )),
        None => None,
    };
    let bar = progress_bar(cfg.episodes as u64, "episodes");
    let mut write_error = None;
    let summary = eval::evaluate(&policy, &cfg, &AtomicBool::new(false), |chunk| {
        bar.inc(chunk.len() as u64);
        if let Some(w) = sink.as_mut() {
            for o in chunk {
                if let Err(e) = serde_json::to_writer(&mut *w, o)
                    .map_err(std::io::Error::from)
                    .and_then(|_| writeln!(w))
                {
                    write_error.get_or_insert(e);
                }
            }
        }
    })?;
    bar.finish_and_clear();
    if let Some(e) = write_error {
        bail!("writing episodes: {e}");
    }
    if let Some(mut w) = sink {
        w.flush()?;
    }
    println!(
        "{}",
        serde_json::to_string_pretty(
            &serde_json::json!({ "policy": policy.file.sha256, "config": cfg, "summary": summary })
        )?
    );
    Ok(())
}

fn risk(input: Option<PathBuf>, measure: Option<Objective>) -> Result<()> {
    let text = match &input {
        Some(p) => {
            std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?
        }
        None => std::io::read_to_string(std::io::stdin().lock()).context("reading stdin")?,
    };
    let mut request: RiskRequest = if text.trim_start().starts_with('{') {
        serde_json::from_str(&text).context("parsing the JSON request")?
    } else {
        let samples = text
            .lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty())
            .map(|(n, l)| {
                l.trim()
                    .parse()
                    .map(SampleInput::Reward)
                    .with_context(|| format!("line {}: {:?} is not a number", n + 1, l.trim()))
            })
            .collect::<Result<_>>()?;
        RiskRequest {
            samples,
            reference: None,
            measure: None,
            bootstrap: Default::default(),
        }
    };
    if measure.is_some() {
        request.measure = measure;
    }
    println!("{}", serde_json::to_string_pretty(&report(&request)?)?);
    Ok(())
}

/// Reads a scenario file, or the defaults.
pub fn load_scenario(path: Option<&PathBuf>) -> Result<ScenarioConfig> {
    let cfg = match path {
        None => ScenarioConfig::default(),
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("reading scenario {}", p.display()))?;
            serde_json::from_str(&text)
                .with_context(|| format!("parsing scenario {}", p.display()))?
        }
    };
    cfg.validate()?;
    Ok(cfg)
}

fn sim_run(
    seed: u64,
    peds: Option<PedCount>,
    policy: Baseline,
    config: Option<PathBuf>,
    trajectory: Option<PathBuf>,
    render: Option<PathBuf>,
) -> Result<()> {
    let mut cfg = load_scenario(config.as_ref())?;
    if let Some(p) = peds {
        cfg.peds = p;
    }
    let mut env = Env::new(Arc::new(cfg))?;
    env.world_mut().set_recording(trajectory.is_some());
    let mut frames: Vec<Vec<f32>> = Vec::new();
    let keep_frames = render.is_some();
    let outcome = run_episode(&mut env, &mut BaselineController::new(policy), seed, |e| {
        if keep_frames {
            frames.push(e.newest_frame().to_vec());
        }
    })?;
    if let Some(path) = trajectory {
        let file = File::create(&path).with_context(|| format!("creating {}", path.display()))?;
        serde_json::to_writer(BufWriter::new(file), env.world().trajectory())?;
    }
    if let Some(path) = render {
        let shown = 16.min(frames.len());
        let picks: Vec<&[f32]> = (0..shown)
            .map(|k| frames[k * (frames.len() - 1) / (shown - 1).max(1)].as_slice())
            .collect();
        let o = env.config().observation;
        let file = File::create(&path).with_context(|| format!("creating {}", path.display()))?;
        picture::frames_png(&picks, o.width_px, o.height_px, 8, BufWriter::new(file))?;
    }
    println!("{}", serde_json::to_string(&outcome)?);
    Ok(())
}

fn orca_circle(n: usize, radius: f64, max_steps: usize) -> Result<()> {
    if n == 0 || n > 100_000 {
        bail!("--agents must be in 1..=100000, got {n}");
    }
    if !(radius.is_finite() && radius > 0.0) {
        bail!("--radius must be a positive number of metres, got {radius}");
    }
    let mut ex = CircleExample::new(n, radius);
    let mut out = BufWriter::new(std::io::stdout().lock());
    let mut step = 0;
    while !ex.all_arrived() && step < max_steps {
        ex.step();
        step += 1;
        let positions: Vec<Vec2> = ex.agents.iter().map(|a| a.position).collect();
        writeln!(
            out,
            "{}",
            serde_json::json!({ "step": step, "time_s": step as f64 * ex.dt_s, "positions": positions })
        )?;
    }
    out.flush()?;
    if !ex.all_arrived() {
        bail!("not every agent arrived within {max_steps} steps");
    }
    eprintln!(
        "all {n} agents arrived after {step} steps ({} s)",
        step as f64 * ex.dt_s
    );
    Ok(())
}

fn orca_replay() -> Result<()> {
    let mut orca = Orca::new();
    let mut velocities = Vec::new();
    let mut out = BufWriter::new(std::io::stdout().lock());
    for (n, line) in std::io::stdin().lock().lines().enumerate() {
        let line = line?;
        if line.trim().is_empty() {
            continue;
        }
        let case: ReplayCase =
            serde_json::from_str(&line).with_context(|| format!("line {}", n + 1))?;
        if !(case.dt_s.is_finite() && case.dt_s > 0.0) {
            bail!("line {}: dt_s must be positive, got {}", n + 1, case.dt_s);
        }
        orca.new_velocities(&case.agents, &case.params, case.dt_s, &mut velocities);
        writeln!(
            out,
            "{}",
            serde_json::to_string(&ReplayResult {
                velocities: &velocities
            })?
        )?;
    }
    out.flush()?;
    Ok(())
}
