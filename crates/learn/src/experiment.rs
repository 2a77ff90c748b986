//! `cptrl reproduce`: the paper's protocol (§5) end to end — Stage 1 (or a given Stage 1 model),
//! Stage 2 for every objective from the same weights with the same budget and seeds, evaluation
//! of each model (and Stage 1 itself) on the same test seeds with 10 and with 11–15 pedestrians,
//! then Tables 1–2, paired CPT − AVG differences with bootstrap intervals, figures and one JSON.
//!
//! Every stage writes its artefact into the output folder and is skipped when the artefact is
//! already there (Stage 1 and 2 resume from their checkpoints), so the same command continues
//! after a kill.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

use serde::{Deserialize, Serialize};

use crate::eval::{EvalConfig, EvalError, evaluate};
use crate::train::TrainError;
use crate::train::ppo::{self, PpoConfig};
use crate::train::stage2::{self, Stage2Config};
use crate::{fsio, plot};
use cptrl_policy::Policy;
use cptrl_risk::stats::{
    Bins, Bootstrap, Histogram, PairedDifference, Summary, histogram, paired_difference,
};
use cptrl_risk::{Objective, RiskError};
use cptrl_sim::{EpisodeOutcome, PedCount};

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
}

impl Default for ReproduceConfig {
    fn default() -> Self {
        Self {
            stage1: PpoConfig::default(),
            stage2: Stage2Config::default(),
            objectives: vec![
                Objective::MEAN,
                Objective::paper_cpt(),
                Objective::cvar(0.25).expect("valid"),
            ],
            test_episodes: 5000,
            test_seed_base: 1_000_000,
            conditions: vec![PedCount::Fixed(10), PedCount::Range { min: 11, max: 15 }],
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
        std::iter::once(stage1)
            .chain(self.objectives.iter().map(|_| stage2))
            .chain((0..self.conditions.len() * (1 + self.objectives.len())).map(|_| evaluation))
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
    /// objective.
    pub fn models(&self, out: &Path) -> Vec<(String, PathBuf)> {
        std::iter::once(("Stage1".to_string(), out.join("stage1.onnx")))
            .chain(self.objectives.iter().map(|o| {
                let label = o.label();
                let path = out.join(format!("stage2-{label}.onnx"));
                (label, path)
            }))
            .collect()
    }

    /// Checks what the parts check, and that there is something to run.
    pub fn validate(&self) -> Result<(), TrainError> {
        self.stage1.validate()?;
        self.stage2.validate()?;
        if self.objectives.is_empty() || self.conditions.is_empty() {
            return Err(TrainError::Config(
                "objectives and conditions must not be empty".into(),
            ));
        }
        self.test(self.conditions[0])
            .validate()
            .map_err(|e| TrainError::Config(e.to_string()))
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
    /// CPT − AVG, episode by episode on the same seeds, per condition.
    pub cpt_minus_avg: Vec<(String, PairedDifference)>,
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

fn write(path: &Path, bytes: &[u8]) -> Result<(), ExperimentError> {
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
    let lines: String = rows
        .iter()
        .map(|o| serde_json::to_string(o).expect("serialises") + "\n")
        .collect();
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
    let models = cfg.models(out);
    let curves = stage_two(cfg, out, &parent, &models, cancel, &mut tracker, &mut wall)?;
    let (rows, outcomes) = evaluate_all(cfg, out, &models, cancel, &mut tracker, &mut wall)?;
    let (cpt_minus_avg, histograms) = compare(cfg, &outcomes)?;
    let results = Results {
        config: cfg.clone(),
        rows,
        cpt_minus_avg,
        histograms,
        wall_s: wall,
    };
    write(
        &out.join("results.json"),
        &serde_json::to_vec_pretty(&results).expect("serialises"),
    )?;
    write(&out.join("tables.md"), tables(&results).as_bytes())?;
    figures(&results, out, &stage1_curve, &curves)?;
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
        let curve: String = run
            .curve
            .iter()
            .map(|p| serde_json::to_string(p).expect("serialises") + "\n")
            .collect();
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

/// Each Stage 2 run's objective curve: `(label, [(update, value)])`.
type Curves = Vec<(String, Vec<(f64, f64)>)>;

/// A Stage 2 head per objective (trained, resumed, or already there); returns each one's
/// objective curve `(update, value)`.
fn stage_two<F: FnMut(&StageProgress<'_>)>(
    cfg: &ReproduceConfig,
    out: &Path,
    parent: &Policy,
    models: &[(String, PathBuf)],
    cancel: &AtomicBool,
    tracker: &mut Tracker<F>,
    wall: &mut Wall,
) -> Result<Curves, ExperimentError> {
    let mut curves = vec![];
    for (objective, (label, path)) in cfg.objectives.iter().zip(&models[1..]) {
        let s2 = Stage2Config {
            objective: *objective,
            ..cfg.stage2.clone()
        };
        let ckpt = out.join(format!("stage2-{label}.checkpoint.json"));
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
        curves.push((
            label.clone(),
            run.curve
                .iter()
                .map(|p| (p.update.iteration as f64, p.objective))
                .collect::<Vec<_>>(),
        ));
        let spent: f64 = run.curve.iter().map(|p| p.update.wall_s).sum();
        wall.push((format!("stage2 {label}"), spent));
    }
    Ok(curves)
}

/// `(model, condition, episodes)` of every evaluation.
type Outcomes = Vec<(String, String, Vec<EpisodeOutcome>)>;

/// Every model's episodes under every test condition (each evaluation resumable from its
/// file), and their Table 1/2 rows.
fn evaluate_all<F: FnMut(&StageProgress<'_>)>(
    cfg: &ReproduceConfig,
    out: &Path,
    models: &[(String, PathBuf)],
    cancel: &AtomicBool,
    tracker: &mut Tracker<F>,
    wall: &mut Wall,
) -> Result<(Vec<Row>, Outcomes), ExperimentError> {
    let mut rows = vec![];
    let mut outcomes: Outcomes = vec![];
    for condition in &cfg.conditions {
        let cond = condition.to_string();
        let t = std::time::Instant::now();
        for (name, path) in models {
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
                policy.file.scenario.full_progress_m(),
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

/// CPT − AVG paired on the shared seeds, and the reward and velocity histograms of every model
/// on common bins, per condition.
#[allow(clippy::type_complexity)] // the two result tables, as `Results` stores them
fn compare(
    cfg: &ReproduceConfig,
    outcomes: &Outcomes,
) -> Result<(Vec<(String, PairedDifference)>, Vec<Figure>), ExperimentError> {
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

/// Tables 1 and 2 in the paper's layout, one pair per condition.
pub fn tables(r: &Results) -> String {
    let mut s = String::new();
    for cond in r.config.conditions.iter().map(|c| c.to_string()) {
        let _ = writeln!(
            s,
            "### Rewards, {cond} pedestrians (Table 1)\n\n| Method | Mean | Median | 0.01-quantile | CVaR_0.25 | CPT |\n| --- | --- | --- | --- | --- | --- |"
        );
        for row in r.rows.iter().filter(|x| x.condition == cond) {
            let (t, sc) = (&row.summary.rewards, &row.summary.scores);
            let _ = writeln!(
                s,
                "| {} | {:.3} ± {:.3} | {:.3} | {:.3} | {:.3} | {:.3} |",
                row.model, t.mean.mean, t.mean.se, t.median, t.q01, sc.cvar_25, sc.cpt
            );
        }
        let _ = writeln!(
            s,
            "\n### Behaviour, {cond} pedestrians (Table 2)\n\n| Method | Progress (m) | Time (s) | Velocity (m/s) | Success |\n| --- | --- | --- | --- | --- |"
        );
        for row in r.rows.iter().filter(|x| x.condition == cond) {
            let b = &row.summary.behaviour;
            let _ = writeln!(
                s,
                "| {} | {:.2} ± {:.2} | {:.2} ± {:.2} | {:.3} ± {:.3} | {:.3} |",
                row.model,
                b.progress_m.mean,
                b.progress_m.se,
                b.time_s.mean,
                b.time_s.se,
                b.velocity_mps.mean,
                b.velocity_mps.se,
                b.success
            );
        }
        if let Some((_, d)) = r.cpt_minus_avg.iter().find(|(c, _)| *c == cond) {
            let _ = writeln!(
                s,
                "\nCPT − AVG on the same seeds: mean {:+.4} (95 % CI {:+.4} … {:+.4}), median {:+.4} ({:+.4} … {:+.4}), 0.01-quantile {:+.4} ({:+.4} … {:+.4})\n",
                d.mean.mean,
                d.mean_ci.lo,
                d.mean_ci.hi,
                d.median,
                d.median_ci.lo,
                d.median_ci.hi,
                d.q01,
                d.q01_ci.lo,
                d.q01_ci.hi
            );
        }
        s.push('\n');
    }
    s
}

fn figures(
    r: &Results,
    out: &Path,
    stage1_curve: &[ppo::CurvePoint],
    stage2_curves: &[(String, Vec<(f64, f64)>)],
) -> Result<(), ExperimentError> {
    // Each model keeps one colour across the figures: its place in the tables.
    let labels: Vec<String> = r.config.models(out).into_iter().map(|(l, _)| l).collect();
    let colour = |name: &str| labels.iter().position(|l| l == name).unwrap_or(0);
    if !stage1_curve.is_empty() {
        let points: Vec<(f64, f64)> = stage1_curve
            .iter()
            .filter_map(|p| p.mean_reward.map(|m| (p.env_steps as f64, m)))
            .collect();
        let svg = plot::lines(
            "Stage 1 (PPO)",
            "environment steps",
            "mean episode reward",
            &[plot::Series {
                name: "PPO",
                points,
                colour: colour("Stage1"),
            }],
        );
        write(&out.join("fig2-stage1.svg"), svg.as_bytes())?;
    }
    let series: Vec<plot::Series<'_>> = stage2_curves
        .iter()
        .map(|(n, p)| plot::Series {
            name: n,
            points: p.clone(),
            colour: colour(n),
        })
        .collect();
    write(
        &out.join("fig3-stage2.svg"),
        plot::lines(
            "Stage 2 (SPSA + Adam)",
            "update",
            "objective estimate",
            &series,
        )
        .as_bytes(),
    )?;
    for Figure {
        condition: cond,
        metric,
        models,
    } in &r.histograms
    {
        let series: Vec<plot::Series<'_>> = models
            .iter()
            .map(|(m, h)| {
                let total = h.counts.iter().sum::<u64>().max(1) as f64;
                let mut points: Vec<(f64, f64)> = h
                    .edges
                    .iter()
                    .zip(&h.counts)
                    .map(|(e, c)| (*e, *c as f64 / total))
                    .collect();
                points.push((*h.edges.last().expect("edges"), 0.0));
                plot::Series {
                    name: m,
                    points,
                    colour: colour(m),
                }
            })
            .collect();
        let fig = if metric == "reward" { 4 } else { 5 };
        let svg = plot::steps(
            &format!("{metric}, {cond} pedestrians"),
            metric,
            "fraction of episodes",
            &series,
        );
        write(
            &out.join(format!("fig{fig}-{metric}-{cond}.svg")),
            svg.as_bytes(),
        )?;
    }
    Ok(())
}
