//! The command line: the binary's edge, where library errors become messages and exit codes.
//! The learning commands (policy, train, stage2, evaluate, reproduce) live in [`learn`].

mod bench_act;
mod bench_engine;
mod bench_soak;
mod bench_stage2;
mod bench_store;
mod learn;
pub mod malloc;
mod ops;

use learn::{
    EvaluateArgs, PolicyCommand, Stage2Args, TrainArgs, evaluate, policy_inspect, policy_random,
    reproduce, stage2, train,
};

use std::fs::File;
use std::io::{BufRead, BufWriter, Write};
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use serde::{Deserialize, Serialize};

use cptrl_risk::Objective;
use cptrl_risk::report::{RiskRequest, SampleInput, report};
use cptrl_sim::{
    Baseline, BaselineController, Env, Obstacles, Orca, OrcaAgent, OrcaParams, PedCount,
    Rvo2Example, ScenarioConfig, Vec2, picture, run_episode,
};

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
    /// Runs the service: policies in SQLite, actions over HTTP, the job queue and the browser UI
    /// (see docs/API.md). Every flag is also an environment variable.
    Serve(ops::ServeArgs),
    /// Runs job workers only (no HTTP) on the database that `serve` processes use: add them on
    /// any machine to run evaluations and training sooner. Every flag is also an environment
    /// variable.
    Worker(ops::QueueArgs),
    /// Exits 0 when the service at ADDR answers `/livez` (for container health checks).
    Healthcheck {
        #[arg(long, env = "CPTRL_ADDR", default_value = "127.0.0.1:8080")]
        addr: std::net::SocketAddr,
    },
    /// Benchmarks against a running service.
    #[command(subcommand)]
    Bench(ops::BenchCommand),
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
    /// RVO2's Circle example in its f32 arithmetic (bit for bit RVO2's); prints agent
    /// positions after each step as JSON lines.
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
    /// RVO2's Blocks example (100 agents around four square obstacles), its symmetry-breaking
    /// perturbations drawn from `--seed`; prints agent positions after each step as JSON lines.
    Blocks {
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Stop after this many steps even if not all agents arrived.
        #[arg(long, default_value_t = 10_000)]
        steps: usize,
    },
    /// Reads JSON lines `{"agents": [...], "obstacles": [[[x, y], ...], ...], "params": {...},
    /// "dt_s": 0.25}` (obstacles optional) on stdin and prints
    /// each line's new velocities as `{"velocities": [[vx, vy], ...]}`.
    Replay,
}

/// One line of `cptrl orca replay` input.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ReplayCase {
    agents: Vec<OrcaAgent>,
    /// Static obstacles: polygons as RVO2's `addObstacle` takes them (counterclockwise).
    #[serde(default)]
    obstacles: Vec<Vec<Vec2>>,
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
    // Logs go to stderr, filtered by RUST_LOG (default: info for cptrl, warnings elsewhere).
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn,cptrl=info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .try_init();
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
        Command::Orca(OrcaCommand::Blocks { seed, steps }) => {
            orca_example(Rvo2Example::blocks(seed), steps)
        }
        Command::Orca(OrcaCommand::Replay) => orca_replay(),
        Command::Risk { input, measure } => risk(input, measure),
        Command::Stage2(args) => stage2(args),
        Command::Train(args) => train(args),
        Command::Serve(args) => ops::serve(args),
        Command::Worker(args) => ops::worker(args),
        Command::Healthcheck { addr } => ops::healthcheck(addr),
        Command::Bench(cmd) => ops::bench(cmd),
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
    orca_example(Rvo2Example::circle(n, radius), max_steps)
}

/// Runs one of RVO2's examples, printing every step's positions as a JSON line.
fn orca_example(mut ex: Rvo2Example, max_steps: usize) -> Result<()> {
    let mut out = BufWriter::new(std::io::stdout().lock());
    let mut step = 0;
    while !ex.all_arrived() && step < max_steps {
        ex.step();
        step += 1;
        let positions: Vec<Vec2> = ex.positions().collect();
        writeln!(
            out,
            "{}",
            serde_json::json!({ "step": step, "time_s": step as f64 * ex.dt_s(), "positions": positions })
        )?;
    }
    out.flush()?;
    if !ex.all_arrived() {
        bail!("not every agent arrived within {max_steps} steps");
    }
    eprintln!(
        "every agent arrived after {step} steps ({} s)",
        step as f64 * ex.dt_s()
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
        let obstacles =
            Obstacles::new(&case.obstacles).with_context(|| format!("line {}", n + 1))?;
        // Each line is a scene of its own, as a fresh RVO2 simulator sees it.
        orca.reset();
        orca.new_velocities(
            &case.agents,
            &obstacles,
            &case.params,
            case.dt_s,
            &mut velocities,
        );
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
