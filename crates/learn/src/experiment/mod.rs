//! `cptrl reproduce`: the paper's protocol (§5) end to end — Stage 1 (or a given Stage 1 model),
//! Stage 2 for every objective from the same weights with the same budget and seeds, evaluation
//! of each model (and Stage 1 itself) on the same test seeds with 10 and with 11–15 pedestrians,
//! then Tables 1–2, paired CPT − AVG differences with bootstrap intervals, figures and one JSON.
//!
//! With several Stage 2 `seeds` (and `inits`: the paper's re-initialisation, a warm start from
//! the Stage 1 head) every objective runs once per seed and init, and the tables add each arm's
//! statistics across seeds and the paired contrasts seed by seed ([`seeds`]).
//!
//! Every stage writes its artefact into the output folder and is skipped when the artefact is
//! already there (Stage 1 and 2 resume from their checkpoints), so the same command continues
//! after a kill.

mod report;
pub mod seeds;

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

use serde::{Deserialize, Serialize};

use crate::eval::{EvalConfig, EvalError, evaluate};
use crate::fsio;
use crate::train::TrainError;
use crate::train::ppo::{self, PpoConfig};
use crate::train::spsa::HeadInit;
use crate::train::stage2::{self, Stage2Config};
use cptrl_policy::Policy;
use cptrl_risk::stats::{
    Bins, Bootstrap, Histogram, PairedDifference, Summary, histogram, paired_difference,
};
use cptrl_risk::{Objective, RiskError};
use cptrl_sim::{EpisodeOutcome, PedCount};
pub use report::tables;
use seeds::{ArmRow, Contrast, Model};

/// The whole experiment's settings (the presets live in `configs/`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReproduceConfig {
    pub stage1: PpoConfig,
    /// Stage 2 settings shared by every objective (its `objective` field is replaced per arm).
    pub stage2: Stage2Config,
    pub objectives: Vec<Objective>,
    /// Test episodes per condition (the paper: 5,000), the same seeds for every model.
    pub test_episodes: usize,
    pub test_seed_base: u64,
    pub conditions: Vec<PedCount>,
    /// Stage 2 seeds (the perturbations and the episode seeds both): every arm trains once per
    /// seed. Empty: `stage2.seed` alone.
    pub seeds: Vec<u64>,
    /// Where Stage 2 starts: every objective runs once per init. Empty: `stage2.init` alone.
    pub inits: Vec<HeadInit>,
}

impl Default for ReproduceConfig {
    fn default() -> Self {
        Self {
            stage1: PpoConfig::default(),
            stage2: Stage2Config::default(),
            objectives: vec![Objective::MEAN, Objective::paper_cpt(), Objective::CVAR_25],
            test_episodes: 5000,
            test_seed_base: 1_000_000,
            conditions: vec![PedCount::Fixed(10), PedCount::Range { min: 11, max: 15 }],
            seeds: vec![],
            inits: vec![],
        }
    }
}

impl ReproduceConfig {
    /// Relative costs of the stages in the order they run (Stage 1, each objective's Stage 2,
    /// then each condition × model evaluation), in inference-step equivalents, so progress moves
    /// at a steady pace. Measured on 2 cores: PPO trains about 130 env-steps/s against
    /// 11,000–16,000 for batched inference, so a training step counts 100; episodes average
    /// about 50 steps.
    fn stage_costs(&self, stage1_given: bool) -> Vec<f64> {
        const EPISODE_STEPS: f64 = 50.0;
        let s1 = &self.stage1;
        let stage1 = if stage1_given {
            0.0
        } else {
            100.0 * (s1.run_updates() * s1.steps_per_update()) as f64
        };
        let sp = &self.stage2.spsa;
        let stage2 = (self.stage2.updates * 2 * sp.perturbations as u64 * sp.episodes as u64)
            as f64
            * EPISODE_STEPS;
        let evaluation = self.test_episodes as f64 * EPISODE_STEPS;
        let runs = self.arms().len() * self.stage2_seeds().len();
        std::iter::once(stage1)
            .chain((0..runs).map(|_| stage2))
            .chain((0..self.conditions.len() * (1 + runs)).map(|_| evaluation))
            .collect()
    }

    /// The test evaluation under `condition`: the same seeds for every model.
    pub fn test(&self, condition: PedCount) -> EvalConfig {
        EvalConfig {
            episodes: self.test_episodes,
            peds: condition,
            seed_base: self.test_seed_base,
            ..EvalConfig::default()
        }
    }

    /// The models the experiment writes into `out`, by table label: Stage 1, then one per
    /// arm and seed ([`ReproduceConfig::experiment_models`]).
    pub fn models(&self, out: &Path) -> Vec<(String, PathBuf)> {
        self.experiment_models(out)
            .into_iter()
            .map(|m| (m.label, m.path))
            .collect()
    }

    /// Checks what the parts check, and that there is something to run.
    pub fn validate(&self) -> Result<(), TrainError> {
        self.stage1.validate().map_err(|e| e.within("stage1"))?;
        self.stage2.validate().map_err(|e| e.within("stage2"))?;
        if self.objectives.is_empty() || self.conditions.is_empty() {
            return Err(TrainError::Config(
                "objectives and conditions must not be empty".into(),
            ));
        }
        let mut seeds = self.seeds.clone();
        seeds.sort_unstable();
        seeds.dedup();
        let mut labels: Vec<String> = self.arms().iter().map(|a| a.label()).collect();
        labels.sort();
        labels.dedup();
        if seeds.len() != self.seeds.len() || labels.len() != self.arms().len() {
            return Err(TrainError::Config(
                "seeds, and objectives × inits, must not repeat".into(),
            ));
        }
        if self.seeds.len() > 64 || self.arms().len() > 64 {
            return Err(TrainError::Config(format!(
                "at most 64 seeds and 64 arms (objectives × inits), got {} and {}",
                self.seeds.len(),
                self.arms().len()
            )));
        }
        self.test(self.conditions[0])
            .validate()
            .map_err(TrainError::Eval)
    }
}

/// Where the test episodes of `model` under `condition` are written (JSON lines).
pub fn eval_path(out: &Path, model: &str, condition: PedCount) -> PathBuf {
    out.join(format!("eval-{model}-{condition}.jsonl"))
}

#[derive(Debug, thiserror::Error)]
pub enum ExperimentError {
    #[error(transparent)]
    Train(#[from] TrainError),
    #[error(transparent)]
    Eval(#[from] EvalError),
    #[error(transparent)]
    Risk(#[from] RiskError),
    #[error(transparent)]
    Policy(#[from] cptrl_policy::PolicyError),
    #[error("{0}: {1}")]
    Io(PathBuf, std::io::Error),
    #[error("writing the results as JSON: {0}")]
    Json(#[from] serde_json::Error),
}

/// One JSON document per line.
fn json_lines<T: Serialize>(items: &[T]) -> Result<String, serde_json::Error> {
    items
        .iter()
        .map(|item| serde_json::to_string(item).map(|l| l + "\n"))
        .collect()
}

/// One evaluated model under one condition.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Row {
    pub model: String,
    pub condition: String,
    pub summary: Summary,
}

/// One histogram figure: condition, metric, and each model's counts on common bins.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Figure {
    pub condition: String,
    pub metric: String,
    pub models: Vec<(String, Histogram)>,
}

/// Everything the experiment produced, as written to `results.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Results {
    pub config: ReproduceConfig,
    pub rows: Vec<Row>,
    /// CPT − AVG, episode by episode on the same seeds, per condition (single-seed runs of the
    /// paper's re-initialisation; see `contrasts` for every seed and init).
    pub cpt_minus_avg: Vec<(String, PairedDifference)>,
    /// Each arm's statistics across its Stage 2 seeds, per condition.
    #[serde(default)]
    pub across_seeds: Vec<ArmRow>,
    /// Paired contrasts per Stage 2 seed and across seeds, per condition.
    #[serde(default)]
    pub contrasts: Vec<Contrast>,
    /// Reward and velocity histograms per condition, on bins shared by all models.
    pub histograms: Vec<Figure>,
    /// Time per stage. Training stages report the sum of their updates' times as recorded in
    /// their curves, so a run resumed across several processes still reports its whole cost
    /// (Stage 1 without its held-out evaluations; no entry when Stage 1 was given). Evaluations
    /// report this process's elapsed time.
    pub wall_s: Vec<(String, f64)>,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ExperimentError + '_ {
    move |e| ExperimentError::Io(path.to_path_buf(), e)
}

pub(crate) fn write(path: &Path, bytes: &[u8]) -> Result<(), ExperimentError> {
    fsio::write_atomic(path, bytes).map_err(io(path))
}

/// Where the experiment is, after each update or chunk of episodes of a stage that runs (stages
/// found done are skipped silently).
#[derive(Clone, Debug)]
pub struct StageProgress<'a> {
    /// "stage 1: PPO", "stage 2: CPT", "evaluate CPT, 11-15 pedestrians".
    pub stage: &'a str,
    /// Units of this stage done, of `total`.
    pub done: u64,
    pub total: u64,
    /// What `done` counts: "updates" (training) or "episodes" (evaluation).
    pub unit: &'static str,
    /// The whole experiment's share done, stages weighted by their estimated cost.
    pub fraction: f64,
}

/// Turns per-stage counts into [`StageProgress`] over the whole experiment.
struct Tracker<F> {
    /// Estimated cost of every stage, in order.
    costs: Vec<f64>,
    stage: usize,
    on: F,
}

impl<F: FnMut(&StageProgress<'_>)> Tracker<F> {
    fn report(&mut self, stage: &str, done: u64, total: u64, unit: &'static str) {
        let all: f64 = self.costs.iter().sum();
        let before: f64 = self.costs[..self.stage].iter().sum();
        let share = done as f64 / total.max(1) as f64;
        (self.on)(&StageProgress {
            stage,
            done,
            total,
            unit,
            fraction: ((before + self.costs[self.stage] * share) / all).min(1.0),
        });
    }

    fn next_stage(&mut self) {
        self.stage = (self.stage + 1).min(self.costs.len() - 1);
    }
}

/// Reads `path`'s episode outcomes (JSON lines), or runs the evaluation and writes them.
fn evaluated<F: FnMut(&StageProgress<'_>)>(
    policy: &Policy,
    cfg: &EvalConfig,
    path: &Path,
    label: &str,
    cancel: &AtomicBool,
    tracker: &mut Tracker<F>,
) -> Result<Vec<EpisodeOutcome>, ExperimentError> {
    if let Ok(text) = std::fs::read_to_string(path) {
        let rows: Result<Vec<EpisodeOutcome>, _> = text.lines().map(serde_json::from_str).collect();
        if let Ok(rows) = rows
            && rows.len() == cfg.episodes
        {
            return Ok(rows);
        }
    }
    let total = cfg.episodes as u64;
    tracker.report(label, 0, total, "episodes");
    let mut rows = Vec::with_capacity(cfg.episodes);
    evaluate(policy, cfg, cancel, |chunk| {
        rows.extend_from_slice(chunk);
        tracker.report(label, rows.len() as u64, total, "episodes");
    })?;
    let lines = json_lines(&rows)?;
    write(path, lines.as_bytes())?;
    Ok(rows)
}

/// Runs (or continues) the experiment into `out`; `stage1` skips training. `progress` hears every
/// update and chunk of episodes.
pub fn reproduce(
    cfg: &ReproduceConfig,
    out: &Path,
    stage1: Option<&Path>,
    cancel: &AtomicBool,
    progress: impl FnMut(&StageProgress<'_>),
) -> Result<Results, ExperimentError> {
    std::fs::create_dir_all(out).map_err(io(out))?;
    let mut tracker = Tracker {
        costs: cfg.stage_costs(stage1.is_some()),
        stage: 0,
        on: progress,
    };
    let mut wall = vec![];
    let stage1_curve = stage_one(cfg, out, stage1, cancel, &mut tracker, &mut wall)?;
    tracker.next_stage();
    let parent = Policy::load(&out.join("stage1.onnx"), Default::default())?;
    let models = cfg.experiment_models(out);
    let curves = stage_two(&parent, &models, cfg, cancel, &mut tracker, &mut wall)?;
    let (rows, outcomes) = evaluate_all(cfg, out, &models, cancel, &mut tracker, &mut wall)?;
    let (cpt_minus_avg, histograms) = compare(cfg, &models, &outcomes)?;
    let results = Results {
        config: cfg.clone(),
        across_seeds: seeds::across_seeds(&models, &rows)?,
        contrasts: seeds::contrasts(cfg, &models, &rows, &outcomes)?,
        rows,
        cpt_minus_avg,
        histograms,
        wall_s: wall,
    };
    write(
        &out.join("results.json"),
        &serde_json::to_vec_pretty(&results)?,
    )?;
    write(&out.join("tables.md"), tables(&results).as_bytes())?;
    report::figures(
        &results,
        out,
        &models,
        &stage1_curve,
        &seeds::mean_curves(&models, &curves.training),
        &seeds::mean_curves(&models, &curves.validation),
    )?;
    Ok(results)
}

/// Wall seconds per stage, in the order they ran.
type Wall = Vec<(String, f64)>;

/// `out/stage1.onnx`: the given model, or PPO trained (or resumed) here; returns its learning
/// curve (empty when a model was given without one), which feeds Figure 2 and the stage's time.
fn stage_one<F: FnMut(&StageProgress<'_>)>(
    cfg: &ReproduceConfig,
    out: &Path,
    stage1: Option<&Path>,
    cancel: &AtomicBool,
    tracker: &mut Tracker<F>,
    wall: &mut Wall,
) -> Result<Vec<ppo::CurvePoint>, ExperimentError> {
    let stage1_path = out.join("stage1.onnx");
    if let Some(given) = stage1 {
        if !stage1_path.exists() {
            std::fs::copy(given, &stage1_path).map_err(io(given))?;
        }
    } else if !stage1_path.exists() {
        let run = ppo::train(
            &cfg.stage1,
            Some(&out.join("stage1.checkpoint.json")),
            5,
            cancel,
            |p| tracker.report("stage 1: PPO", p.update, p.updates, "updates"),
        )?;
        let curve = json_lines(&run.curve)?;
        write(&out.join("stage1.curve.jsonl"), curve.as_bytes())?;
        write(&stage1_path, &ppo::export_run(&run)?)?;
    }
    let curve: Vec<ppo::CurvePoint> = std::fs::read_to_string(out.join("stage1.curve.jsonl"))
        .map(|text| {
            text.lines()
                .filter_map(|l| serde_json::from_str(l).ok())
                .collect()
        })
        .unwrap_or_default();
    if stage1.is_none() {
        let batch = cfg.stage1.steps_per_update() as f64;
        let spent: f64 = curve.iter().map(|p| batch / p.steps_per_s).sum();
        wall.push(("stage1".to_string(), spent));
    }
    Ok(curve)
}

/// Each Stage 2 run's learning curve, by model label: the objective estimated on its training
/// episodes at every update, and its validation score where it was taken (update 0 the start).
#[derive(Default)]
struct Curves {
    training: Vec<(String, Vec<(f64, f64)>)>,
    validation: Vec<(String, Vec<(f64, f64)>)>,
}

/// A Stage 2 head per arm and seed (trained, resumed, or already there); returns each one's
/// objective curve `(update, value)`.
fn stage_two<F: FnMut(&StageProgress<'_>)>(
    parent: &Policy,
    models: &[Model],
    cfg: &ReproduceConfig,
    cancel: &AtomicBool,
    tracker: &mut Tracker<F>,
    wall: &mut Wall,
) -> Result<Curves, ExperimentError> {
    let mut curves = Curves::default();
    for model in models {
        let (Some(arm), Some(seed)) = (model.arm, model.seed) else {
            continue;
        };
        let (label, path) = (&model.label, &model.path);
        let s2 = Stage2Config {
            objective: arm.objective,
            init: arm.init,
            seed,
            ..cfg.stage2.clone()
        };
        let ckpt = path.with_file_name(format!("stage2-{label}.checkpoint.json"));
        if !path.exists() {
            let stage = format!("stage 2: {label}");
            let run = stage2::run(parent, &s2, Some(&ckpt), cancel, |p| {
                tracker.report(&stage, p.update, p.updates, "updates")
            })?;
            write(path, &stage2::export(parent, &run)?)?;
        }
        tracker.next_stage();
        let run: stage2::Checkpoint =
            serde_json::from_slice(&std::fs::read(&ckpt).map_err(io(&ckpt))?)
                .map_err(|e| ExperimentError::Io(ckpt.clone(), std::io::Error::other(e)))?;
        curves.training.push((
            label.clone(),
            run.curve
                .iter()
                .map(|p| (p.update.iteration as f64, p.objective))
                .collect::<Vec<_>>(),
        ));
        let validated = run
            .curve
            .iter()
            .filter_map(|p| Some((p.update.iteration as f64, p.validation?)));
        let start = run.start_validation.map(|v| (0.0, v));
        curves
            .validation
            .push((label.clone(), start.into_iter().chain(validated).collect()));
        let spent: f64 = run.curve.iter().map(|p| p.update.wall_s).sum();
        wall.push((format!("stage2 {label}"), spent));
    }
    Ok(curves)
}

/// `(model, condition, episodes)` of every evaluation.
pub(crate) type Outcomes = Vec<(String, String, Vec<EpisodeOutcome>)>;

/// Every model's episodes under every test condition (each evaluation resumable from its
/// file), and their Table 1/2 rows.
fn evaluate_all<F: FnMut(&StageProgress<'_>)>(
    cfg: &ReproduceConfig,
    out: &Path,
    models: &[Model],
    cancel: &AtomicBool,
    tracker: &mut Tracker<F>,
    wall: &mut Wall,
) -> Result<(Vec<Row>, Outcomes), ExperimentError> {
    let mut rows = vec![];
    let mut outcomes: Outcomes = vec![];
    for condition in &cfg.conditions {
        let cond = condition.to_string();
        let t = std::time::Instant::now();
        for Model {
            label: name, path, ..
        } in models
        {
            let policy = Policy::load(path, Default::default())?;
            let eps = evaluated(
                &policy,
                &cfg.test(*condition),
                &eval_path(out, name, *condition),
                &format!("evaluate {name}, {cond} pedestrians"),
                cancel,
                tracker,
            )?;
            tracker.next_stage();
            let stats: Vec<_> = eps.iter().map(crate::eval::stats_row).collect();
            let summary = cptrl_risk::stats::summarize(
                &stats,
                policy.file.scenario().full_progress_m(),
                &Bootstrap::default(),
            )?;
            rows.push(Row {
                model: name.clone(),
                condition: cond.clone(),
                summary,
            });
            outcomes.push((name.clone(), cond.clone(), eps));
        }
        wall.push((format!("evaluation {cond}"), t.elapsed().as_secs_f64()));
    }
    Ok((rows, outcomes))
}

/// CPT − AVG paired on the shared seeds, and the reward and velocity histograms on common bins,
/// per condition: of every model, or with several Stage 2 seeds of Stage 1 and the first seed's
/// models (a figure of every seed's histogram could not be read).
#[allow(clippy::type_complexity)] // the two result tables, as `Results` stores them
fn compare(
    cfg: &ReproduceConfig,
    models: &[Model],
    outcomes: &Outcomes,
) -> Result<(Vec<(String, PairedDifference)>, Vec<Figure>), ExperimentError> {
    let first = cfg.stage2_seeds()[0];
    let outcomes: Vec<_> = outcomes
        .iter()
        .filter(|(m, _, _)| {
            models
                .iter()
                .any(|x| &x.label == m && x.seed.is_none_or(|s| s == first))
        })
        .collect();
    let find = |model: &str, cond: &str| {
        outcomes
            .iter()
            .find(|(m, c, _)| m == model && c == cond)
            .map(|(_, _, e)| e)
    };
    let mut cpt_minus_avg = vec![];
    let mut histograms = vec![];
    for condition in &cfg.conditions {
        let cond = condition.to_string();
        if let (Some(cpt), Some(avg)) = (find("CPT", &cond), find("AVG", &cond)) {
            let r = |e: &Vec<EpisodeOutcome>| e.iter().map(|o| o.reward).collect::<Vec<f64>>();
            cpt_minus_avg.push((
                cond.clone(),
                paired_difference(&r(cpt), &r(avg), &Bootstrap::default())?,
            ));
        }
        for (metric, get) in [
            (
                "reward",
                (|o: &EpisodeOutcome| o.reward) as fn(&EpisodeOutcome) -> f64,
            ),
            ("velocity", |o| o.velocity_mps),
        ] {
            let all: Vec<f64> = outcomes
                .iter()
                .filter(|(_, c, _)| *c == cond)
                .flat_map(|(_, _, e)| e.iter().map(get))
                .collect();
            let edges = histogram(&all, &Bins::Count(40))?.edges;
            let per_model = outcomes
                .iter()
                .filter(|(_, c, _)| *c == cond)
                .map(|(m, _, e)| {
                    Ok((
                        m.clone(),
                        histogram(
                            &e.iter().map(get).collect::<Vec<_>>(),
                            &Bins::Edges(edges.clone()),
                        )?,
                    ))
                })
                .collect::<Result<Vec<_>, RiskError>>()?;
            histograms.push(Figure {
                condition: cond.clone(),
                metric: metric.to_string(),
                models: per_model,
            });
        }
    }
    Ok((cpt_minus_avg, histograms))
}
