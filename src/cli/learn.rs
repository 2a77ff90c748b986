//! The learning commands: inspect and make policies, Stage 1 training, Stage 2, evaluation and
//! the whole reproduction.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

use anyhow::{Context, Result, bail};
use clap::Subcommand;

use cptrl_learn::eval::{self, EvalConfig};
use cptrl_learn::experiment::{self, ReproduceConfig};
use cptrl_learn::fsio;
use cptrl_learn::train::checkpoint;
use cptrl_learn::train::ppo::{self, Backend, PpoConfig, Preset};
use cptrl_learn::train::score::LikelihoodRatioConfig;
use cptrl_learn::train::spsa::{AdamConfig, HeadInit, SpsaConfig};
use cptrl_learn::train::stage2::{self, Optimizer, Stage2Config, ValidationConfig};
use cptrl_policy::build::{self, CnnSpec, CnnWeights, HeadStyle};
use cptrl_policy::contract::standard_metadata;
use cptrl_policy::{ActionMode, EngineKind, Lineage, Policy};
use cptrl_risk::Objective;
use cptrl_sim::{PedCount, ScenarioConfig};

#[derive(Debug, Subcommand)]
pub(super) enum PolicyCommand {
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
pub(super) struct TrainArgs {
    /// Network and observation size: cpu (64×64, sized for 2 cores), paper (126×126), tiny.
    #[arg(long, default_value = "cpu")]
    preset: Preset,
    /// Environment steps of the schedule (learning rate and clip range anneal to 0 over them).
    #[arg(long, default_value_t = 2_000_000)]
    steps: u64,
    /// Stop after this many environment steps, before the schedule's end.
    #[arg(long)]
    stop_at_steps: Option<u64>,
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
    /// Train in the scene of this scenario file: its arena, robot route and obstacles (e.g.
    /// configs/scenarios/pillars.json).
    #[arg(long)]
    scene_from: Option<PathBuf>,
    /// Start from the network of another run's checkpoint (same preset) instead of a random
    /// one: fine-tuning, e.g. the shipped open-arena model on an obstacle preset. Only a new
    /// run starts from it; an existing checkpoint resumes as always.
    #[arg(long)]
    init_from: Option<PathBuf>,
    /// Learning curve, one JSON object per update. Default: OUT with `.curve.jsonl` appended.
    #[arg(long)]
    curve: Option<PathBuf>,
    /// Where the network trains: flex (burn's pure-Rust CPU backend), libtorch (a build with
    /// the `tch` feature) or wgpu (a GPU; a build with the `wgpu` feature). Default: the
    /// config's, else flex.
    #[arg(long)]
    backend: Option<Backend>,
}

#[derive(Debug, clap::Args)]
pub(super) struct Stage2Args {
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
    /// The gradient: spsa (the paper's Algorithm 2) or likelihood_ratio (the score function of
    /// the risk measure; needs --mode sample).
    #[arg(long, default_value = "spsa")]
    optimizer: Optimizer,
    /// Perturbations M averaged per SPSA update [default: SPSA's, 4].
    #[arg(long)]
    perturbations: Option<usize>,
    /// Episodes m per objective estimate (SPSA) or per update (likelihood ratio) [default: the
    /// optimiser's, 32 or 128].
    #[arg(long)]
    episodes: Option<usize>,
    /// SPSA's initial perturbation size δ₀ [default: 0.02].
    #[arg(long)]
    delta0: Option<f64>,
    /// Adam's step size [default: the optimiser's, 0.01 or 0.003].
    #[arg(long)]
    lr: Option<f64>,
    /// Score the head on the validation seeds every this many updates and export the best
    /// [default: 25].
    #[arg(long)]
    validation_every: Option<u64>,
    /// Validation episodes; 0 exports the last iterate [default: 256].
    #[arg(long)]
    validation_episodes: Option<usize>,
    /// Pedestrians per training episode: N or A-B.
    #[arg(long, default_value = "10")]
    peds: PedCount,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Where the head starts: fan_in (re-initialised, the paper), param_count (the paper's bound
    /// read literally) or stage1 (a warm start from the policy's own head).
    #[arg(long, default_value = "fan_in")]
    init: HeadInit,
    /// sample (the stochastic policy, as optimised) or greedy.
    #[arg(long, default_value = "sample")]
    mode: ActionMode,
    /// Resumable state; an existing file for the same policy and settings is resumed.
    /// Default: OUT with `.checkpoint.json` appended.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    #[arg(long, default_value_t = 10)]
    checkpoint_every: u64,
    /// Inference engine: auto (direct where the graph is its Conv/ReLU/Gemm family, else
    /// onnxruntime where its library loads, else tract), direct, ort or tract.
    #[arg(long, env = "CPTRL_ENGINE", default_value = "auto")]
    engine: EngineKind,
    /// Writes the learning curve (one JSON object per update) here.
    #[arg(long)]
    curve: Option<PathBuf>,
}

#[derive(Debug, clap::Args)]
pub(super) struct EvaluateArgs {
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
    /// Evaluates in the scene of this scenario file — its arena, robot route and obstacles
    /// (e.g. configs/scenarios/corridor.json) — instead of the policy's own: out of
    /// distribution for a model trained in the open arena.
    #[arg(long, visible_alias = "obstacles-from")]
    scene_from: Option<PathBuf>,
    /// Inference engine: auto (direct where the graph is its Conv/ReLU/Gemm family, else
    /// onnxruntime where its library loads, else tract), direct, ort or tract.
    #[arg(long, env = "CPTRL_ENGINE", default_value = "auto")]
    engine: EngineKind,
}

fn progress_bar(len: u64, what: &str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(len);
    bar.set_style(
        indicatif::ProgressStyle::with_template(&format!("{{prefix}}{{elapsed_precise}} [{{bar:30}}] {{pos}}/{{len}} {what} ({{per_sec}}, ETA {{eta}}) {{msg}}"))
            .expect("valid template"),
    );
    bar
}

pub(super) fn policy_inspect(path: &std::path::Path) -> Result<()> {
    let bytes = cptrl_policy::read_model_file(path)?;
    // Loading validates the whole contract, one inference on a zero observation included.
    let policy = Policy::from_bytes(&bytes)?;
    // What each engine says of this model: which would run it, or why not.
    let engines: serde_json::Map<String, serde_json::Value> =
        [EngineKind::Ort, EngineKind::Direct, EngineKind::Tract]
            .into_iter()
            .map(|kind| {
                let verdict = match cptrl_policy::engine(kind, &policy.file, &bytes) {
                    Ok(_) => "runs it".to_string(),
                    Err(e) => e.to_string(),
                };
                (kind.name().to_string(), verdict.into())
            })
            .collect();
    let (engine, f) = (policy.engine.name(), policy.file);
    println!(
        "{}",
        serde_json::to_string_pretty(&serde_json::json!({
            "sha256": f.sha256(),
            "bytes": bytes.len(),
            "observation": f.chw(),
            "actions": f.actions(),
            "features": f.features(),
            "head": f.head(),
            "scenario_from_metadata": f.scenario_from_metadata(),
            "scenario": f.scenario(),
            "lineage": f.lineage(),
            "engine": engine,
            "engines": engines,
        }))?
    );
    Ok(())
}

pub(super) fn policy_random(out: &std::path::Path, size: usize, seed: u64) -> Result<()> {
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
        HeadStyle::Gemm,
        &standard_metadata(&scenario, &lineage)?,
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

pub(super) fn train(a: TrainArgs) -> Result<()> {
    super::malloc::keep_freed_memory();
    let mut cfg: PpoConfig = match &a.config {
        Some(p) => serde_json::from_str(
            &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
        )
        .with_context(|| format!("parsing {}", p.display()))?,
        None => PpoConfig::default(),
    };
    cfg.preset = a.preset;
    cfg.total_steps = a.steps;
    cfg.stop_at_steps = a.stop_at_steps.or(cfg.stop_at_steps);
    cfg.seed = a.seed;
    cfg.backend = a.backend.unwrap_or(cfg.backend);
    if let Some(p) = &a.scene_from {
        let scene = super::load_scenario(Some(p))?;
        let paper = ScenarioConfig::default();
        cfg.arena = (scene.arena != paper.arena).then_some(scene.arena);
        cfg.route = (scene.route != paper.route).then(|| scene.route.clone());
        cfg.obstacles = scene.obstacles;
    }
    cfg.validate()?;
    let checkpoint = a
        .checkpoint
        .clone()
        .unwrap_or_else(|| sibling(&a.out, ".checkpoint.json"));
    if let Some(from) = &a.init_from
        && !checkpoint.exists()
    {
        let source: ppo::Checkpoint = checkpoint::read(from)?
            .with_context(|| format!("--init-from: {} does not exist", from.display()))?;
        checkpoint::write(&checkpoint, &ppo::Checkpoint::fresh(&cfg, source.weights)?)
            .with_context(|| format!("writing {}", checkpoint.display()))?;
    }
    let curve = a
        .curve
        .clone()
        .unwrap_or_else(|| sibling(&a.out, ".curve.jsonl"));
    let bar = progress_bar(cfg.run_updates() * cfg.steps_per_update(), "steps");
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

pub(super) fn reproduce(
    preset: &str,
    config: Option<PathBuf>,
    stage1: Option<PathBuf>,
    out: &std::path::Path,
) -> Result<()> {
    super::malloc::keep_freed_memory();
    let text = match &config {
        Some(p) => {
            std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?
        }
        None => match preset {
            "cpu" => include_str!("../../configs/reproduce-cpu.json").to_string(),
            "paper" => include_str!("../../configs/reproduce-paper.json").to_string(),
            other => bail!("--preset {other:?}: expected cpu or paper (or give --config)"),
        },
    };
    let cfg: ReproduceConfig =
        serde_json::from_str(&text).context("parsing the reproduction config")?;
    // One bar per stage that runs; stages found done are skipped without a word.
    let mut bar: Option<(String, indicatif::ProgressBar)> = None;
    let results =
        experiment::reproduce(&cfg, out, stage1.as_deref(), &AtomicBool::new(false), |p| {
            if bar.as_ref().is_none_or(|(stage, _)| stage != p.stage) {
                if let Some((_, b)) = bar.take() {
                    b.finish();
                }
                // Also a plain line, for logs: the bars draw only on a terminal.
                eprintln!("{}", p.stage);
                let b = progress_bar(p.total, p.unit);
                b.set_prefix(format!("{} ", p.stage));
                bar = Some((p.stage.to_string(), b));
            }
            let (_, b) = bar.as_ref().expect("set above");
            b.set_position(p.done);
            b.set_message(format!("| experiment {:.1} %", 100.0 * p.fraction));
        })?;
    if let Some((_, b)) = bar {
        b.finish();
    }
    print!("{}", experiment::tables(&results));
    eprintln!("results in {}", out.display());
    Ok(())
}

/// The run `a` asks for: every setting it leaves out at its default.
fn stage2_config(a: &Stage2Args) -> Stage2Config {
    let defaults = Stage2Config::default();
    let (spsa, lr) = (defaults.spsa, defaults.likelihood_ratio);
    Stage2Config {
        objective: a.objective,
        updates: a.updates,
        optimizer: a.optimizer,
        spsa: SpsaConfig {
            delta0: a.delta0.unwrap_or(spsa.delta0),
            perturbations: a.perturbations.unwrap_or(spsa.perturbations),
            episodes: a.episodes.unwrap_or(spsa.episodes),
            adam: AdamConfig {
                lr: a.lr.unwrap_or(spsa.adam.lr),
                ..spsa.adam
            },
            ..spsa
        },
        likelihood_ratio: LikelihoodRatioConfig {
            episodes: a.episodes.unwrap_or(lr.episodes),
            adam: AdamConfig {
                lr: a.lr.unwrap_or(lr.adam.lr),
                ..lr.adam
            },
            ..lr
        },
        validation: ValidationConfig {
            every: a.validation_every.unwrap_or(defaults.validation.every),
            episodes: a
                .validation_episodes
                .unwrap_or(defaults.validation.episodes),
            ..defaults.validation
        },
        peds: a.peds,
        seed: a.seed,
        init: a.init,
        mode: a.mode,
        checkpoint_every: a.checkpoint_every,
        ..defaults
    }
}

pub(super) fn stage2(a: Stage2Args) -> Result<()> {
    let policy = Policy::load(&a.policy, a.engine)?;
    let cfg = stage2_config(&a);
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
        let validation = p
            .point
            .validation
            .map(|v| format!(" | validation {v:.4}"))
            .unwrap_or_default();
        bar.set_message(format!(
            "{} {:.4}{validation}",
            cfg.objective, p.point.objective
        ));
    })?;
    bar.finish();
    fsio::write_atomic(&a.out, &stage2::export(&policy, &run)?)
        .with_context(|| format!("writing {}", a.out.display()))?;
    if let Some(path) = &a.curve {
        let lines: String = run
            .curve
            .iter()
            .map(|p| serde_json::to_string(p).map(|l| l + "\n"))
            .collect::<Result<_, _>>()?;
        fsio::write_atomic(path, lines.as_bytes())
            .with_context(|| format!("writing {}", path.display()))?;
    }
    let last = run.curve.last().map(|p| p.objective);
    let selected = run
        .best
        .as_ref()
        .map(|b| serde_json::json!({ "update": b.update, "validation": b.validation }));
    println!(
        "{}",
        serde_json::json!({ "out": a.out, "updates": run.state.iteration, "objective": cfg.objective.label(), "final_estimate": last, "selected": selected })
    );
    Ok(())
}

pub(super) fn evaluate(a: EvaluateArgs) -> Result<()> {
    let policy = Policy::load(&a.policy, a.engine)?;
    let mut cfg = EvalConfig {
        episodes: a.episodes,
        peds: a.peds,
        seed_base: a.seed_base,
        mode: a.mode,
        ..EvalConfig::default()
    };
    if let Some(p) = &a.scene_from {
        cfg = cfg.in_scene_of(&super::load_scenario(Some(p))?, policy.file.scenario());
    }
    cfg.scenario(policy.file.scenario())
        .validate()
        .context("--scene-from: the scene does not fit the policy's scenario")?;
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
            &serde_json::json!({ "policy": policy.file.sha256(), "config": cfg, "summary": summary })
        )?
    );
    Ok(())
}
