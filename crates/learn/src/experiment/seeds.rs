//! Stage 2 as an experiment over training seeds and starting points. An *arm* is one objective
//! from one head initialisation; it trains one model per Stage 2 seed. The within-run intervals
//! of Tables 1–2 cover the test episodes of one trained model; the summaries here cover the
//! training too: each statistic once per seed, then its spread across seeds, and each paired
//! contrast (CPT − AVG, a warm start − Stage 1) once per seed pair, then across pairs.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::{Outcomes, ReproduceConfig, Row};
use crate::train::spsa::HeadInit;
use cptrl_risk::spread::{Spread, spread};
use cptrl_risk::stats::{Bootstrap, PairedDifference, paired_difference};
use cptrl_risk::{Measure, Objective, RiskError};

/// The label of the Stage 1 model in every table.
pub const STAGE1: &str = "Stage1";

/// One objective trained from one starting point.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Arm {
    pub objective: Objective,
    pub init: HeadInit,
}

impl Arm {
    /// `AVG`, `CPT`, `CVaR_0.25` for the paper's re-initialisation; `CPT-warm` from the Stage 1
    /// head; `CPT-param_count` for the literal bound.
    pub fn label(&self) -> String {
        let objective = self.objective.label();
        match self.init {
            HeadInit::FanIn => objective,
            HeadInit::Stage1 => format!("{objective}-warm"),
            other => format!("{objective}-{}", other.name()),
        }
    }
}

/// One model the experiment evaluates: Stage 1 (no arm, no seed) or one arm's run on one seed.
#[derive(Clone, Debug)]
pub struct Model {
    pub label: String,
    pub arm: Option<Arm>,
    pub seed: Option<u64>,
    pub path: PathBuf,
}

impl Model {
    fn arm_label(&self) -> String {
        self.arm.map_or_else(|| STAGE1.to_string(), |a| a.label())
    }
}

impl ReproduceConfig {
    /// The Stage 2 seeds: `seeds`, or `stage2.seed` alone.
    pub fn stage2_seeds(&self) -> Vec<u64> {
        if self.seeds.is_empty() {
            vec![self.stage2.seed]
        } else {
            self.seeds.clone()
        }
    }

    /// Every arm, the inits outermost: `inits` (or `stage2.init` alone) × `objectives`.
    pub fn arms(&self) -> Vec<Arm> {
        let inits = if self.inits.is_empty() {
            vec![self.stage2.init]
        } else {
            self.inits.clone()
        };
        inits
            .iter()
            .flat_map(|&init| {
                self.objectives
                    .iter()
                    .map(move |&objective| Arm { objective, init })
            })
            .collect()
    }

    /// Stage 1, then every arm's model per seed. With one seed a model is named by its arm
    /// (`stage2-CPT.onnx`), as the single-seed experiment always was; with several, by arm and
    /// seed (`stage2-CPT-s3.onnx`).
    pub fn experiment_models(&self, out: &Path) -> Vec<Model> {
        let seeds = self.stage2_seeds();
        let one = seeds.len() == 1;
        let stage1 = Model {
            label: STAGE1.to_string(),
            arm: None,
            seed: None,
            path: out.join("stage1.onnx"),
        };
        let runs = self.arms().into_iter().flat_map(|arm| {
            seeds.iter().map(move |&seed| {
                let label = if one {
                    arm.label()
                } else {
                    format!("{}-s{seed}", arm.label())
                };
                Model {
                    path: out.join(format!("stage2-{label}.onnx")),
                    label,
                    arm: Some(arm),
                    seed: Some(seed),
                }
            })
        });
        std::iter::once(stage1).chain(runs).collect()
    }
}

/// One arm under one condition, each statistic across its seeds.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ArmRow {
    pub arm: String,
    pub condition: String,
    pub seeds: Vec<u64>,
    pub mean: Spread,
    pub median: Spread,
    pub q01: Spread,
    pub cvar_25: Spread,
    pub cpt: Spread,
    pub success: Spread,
    pub velocity_mps: Spread,
    /// The test episodes' own uncertainty, beside the spread across seeds.
    #[serde(default)]
    pub within_run: WithinRun,
}

/// What one run's statistics owe to its test episodes, averaged over the arm's seeds: when the
/// between-seed interval is much wider than these, the training, not the test, is the noise.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct WithinRun {
    /// The standard error of a run's mean reward.
    pub mean_se: f64,
    /// The width of a run's bootstrap 95 % interval of the 0.01-quantile.
    pub q01_ci_width: f64,
}

/// `a − b` on the same test seeds, once per Stage 2 seed, and across seeds.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Contrast {
    pub a: String,
    pub b: String,
    pub condition: String,
    pub seeds: Vec<u64>,
    /// The paired difference of each seed's pair, in `seeds`' order.
    pub per_seed: Vec<PairedDifference>,
    pub mean: Spread,
    pub median: Spread,
    pub q01: Spread,
    pub cvar_25: Spread,
    /// The paper's CPT value of `a` less that of `b` on the same test episodes (absent from
    /// results written before it was reported).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cpt: Option<Spread>,
    /// Seeds whose paired 0.01-quantile interval lies wholly above zero, and wholly below.
    pub q01_above: usize,
    pub q01_below: usize,
}

/// Every arm's statistics across its seeds, per condition (Stage 1 has one model and no row).
pub fn across_seeds(models: &[Model], rows: &[Row]) -> Result<Vec<ArmRow>, RiskError> {
    let mut out = vec![];
    let mut keys: Vec<(String, String)> = vec![];
    for row in rows {
        let Some(model) = models
            .iter()
            .find(|m| m.label == row.model && m.arm.is_some())
        else {
            continue;
        };
        let key = (model.arm_label(), row.condition.clone());
        if !keys.contains(&key) {
            keys.push(key);
        }
    }
    for (arm, condition) in keys {
        let mine: Vec<(u64, &Row)> = rows
            .iter()
            .filter(|r| r.condition == condition)
            .filter_map(|r| {
                let m = models.iter().find(|m| m.label == r.model)?;
                (m.arm.is_some() && m.arm_label() == arm).then(|| (m.seed.unwrap_or(0), r))
            })
            .collect();
        let of =
            |f: &dyn Fn(&Row) -> f64| spread(&mine.iter().map(|(_, r)| f(r)).collect::<Vec<_>>());
        let average = |f: &dyn Fn(&Row) -> f64| {
            mine.iter().map(|(_, r)| f(r)).sum::<f64>() / mine.len() as f64
        };
        let within_run = WithinRun {
            mean_se: average(&|r| r.summary.rewards.mean.se),
            q01_ci_width: average(&|r| r.summary.rewards.q01_ci.hi - r.summary.rewards.q01_ci.lo),
        };
        out.push(ArmRow {
            seeds: mine.iter().map(|(s, _)| *s).collect(),
            mean: of(&|r| r.summary.rewards.mean.mean)?,
            median: of(&|r| r.summary.rewards.median)?,
            q01: of(&|r| r.summary.rewards.q01)?,
            cvar_25: of(&|r| r.summary.scores.cvar_25)?,
            cpt: of(&|r| r.summary.scores.cpt)?,
            success: of(&|r| r.summary.behaviour.success)?,
            velocity_mps: of(&|r| r.summary.behaviour.velocity_mps.mean)?,
            within_run,
            arm,
            condition,
        });
    }
    Ok(out)
}

/// The contrasts that answer the experiment's questions, per condition and init: every other
/// objective against the mean (AVG) of the same init, seed by seed; and every warm-started arm
/// against the Stage 1 model it started from.
pub fn contrasts(
    cfg: &ReproduceConfig,
    models: &[Model],
    rows: &[Row],
    outcomes: &Outcomes,
) -> Result<Vec<Contrast>, RiskError> {
    let pairs = contrast_pairs(&cfg.arms());
    let run = Runs {
        cfg,
        models,
        rows,
        outcomes,
    };
    let mut out = vec![];
    for condition in cfg.conditions.iter().map(|c| c.to_string()) {
        for &(a, b) in &pairs {
            out.extend(run.contrast(a, b, &condition)?);
        }
    }
    Ok(out)
}

/// Every non-mean arm against the AVG arm of its init, then every warm arm against Stage 1
/// (`None`).
fn contrast_pairs(arms: &[Arm]) -> Vec<(Arm, Option<Arm>)> {
    let is_mean = |a: &Arm| matches!(a.objective.measure(), Measure::Mean);
    let mut pairs: Vec<(Arm, Option<Arm>)> = arms
        .iter()
        .filter(|a| !is_mean(a))
        .filter_map(|a| {
            arms.iter()
                .find(|b| b.init == a.init && is_mean(b))
                .map(|avg| (*a, Some(*avg)))
        })
        .collect();
    pairs.extend(
        arms.iter()
            .filter(|a| a.init == HeadInit::Stage1)
            .map(|a| (*a, None)),
    );
    pairs
}

/// An experiment's models with their scores and test episodes.
struct Runs<'a> {
    cfg: &'a ReproduceConfig,
    models: &'a [Model],
    rows: &'a [Row],
    outcomes: &'a Outcomes,
}

impl Runs<'_> {
    fn rewards(&self, label: &str, condition: &str) -> Option<Vec<f64>> {
        self.outcomes
            .iter()
            .find(|(m, c, _)| m == label && c == condition)
            .map(|(_, _, e)| e.iter().map(|o| o.reward).collect())
    }

    /// Arm `arm`'s model of `seed`; Stage 1's (one for every seed) for `None`.
    fn model(&self, arm: Option<Arm>, seed: u64) -> Option<&Model> {
        self.models
            .iter()
            .find(|m| m.arm == arm && (arm.is_none() || m.seed == Some(seed)))
    }

    fn cpt(&self, label: &str, condition: &str) -> Option<f64> {
        self.rows
            .iter()
            .find(|r| r.model == label && r.condition == condition)
            .map(|r| r.summary.scores.cpt)
    }

    /// `a − b` in `condition`, paired on the test seeds within each Stage 2 seed and spread
    /// across the seeds both arms have; `None` when they share none.
    fn contrast(
        &self,
        a: Arm,
        b: Option<Arm>,
        condition: &str,
    ) -> Result<Option<Contrast>, RiskError> {
        let (mut seeds, mut per_seed, mut cpt) = (vec![], vec![], vec![]);
        for seed in self.cfg.stage2_seeds() {
            let (Some(ma), Some(mb)) = (self.model(Some(a), seed), self.model(b, seed)) else {
                continue;
            };
            let (Some(ra), Some(rb)) = (
                self.rewards(&ma.label, condition),
                self.rewards(&mb.label, condition),
            ) else {
                continue;
            };
            per_seed.push(paired_difference(&ra, &rb, &Bootstrap::default())?);
            seeds.push(seed);
            if let (Some(x), Some(y)) = (
                self.cpt(&ma.label, condition),
                self.cpt(&mb.label, condition),
            ) {
                cpt.push(x - y);
            }
        }
        if per_seed.is_empty() {
            return Ok(None);
        }
        let of =
            |f: fn(&PairedDifference) -> f64| spread(&per_seed.iter().map(f).collect::<Vec<_>>());
        Ok(Some(Contrast {
            a: a.label(),
            b: b.map_or_else(|| STAGE1.to_string(), |b| b.label()),
            condition: condition.to_string(),
            mean: of(|d| d.mean.mean)?,
            median: of(|d| d.median)?,
            q01: of(|d| d.q01)?,
            cvar_25: of(|d| d.cvar_25)?,
            cpt: (cpt.len() == per_seed.len())
                .then(|| spread(&cpt))
                .transpose()?,
            q01_above: per_seed.iter().filter(|d| d.q01_ci.lo > 0.0).count(),
            q01_below: per_seed.iter().filter(|d| d.q01_ci.hi < 0.0).count(),
            seeds,
            per_seed,
        }))
    }
}

/// A learning curve: `(update, objective estimate)` per update.
type Curve = Vec<(f64, f64)>;

/// Each arm's objective estimate per update, averaged over its seeds' curves (as long as the
/// shortest of them), for Figure 3.
pub fn mean_curves(models: &[Model], curves: &[(String, Curve)]) -> Vec<(String, Curve)> {
    let mut arms: Vec<(String, Vec<&Curve>)> = vec![];
    for (label, curve) in curves {
        let Some(model) = models.iter().find(|m| &m.label == label) else {
            continue;
        };
        let arm = model.arm_label();
        match arms.iter_mut().find(|(a, _)| *a == arm) {
            Some((_, list)) => list.push(curve),
            None => arms.push((arm, vec![curve])),
        }
    }
    arms.into_iter()
        .map(|(arm, list)| {
            let len = list.iter().map(|c| c.len()).min().unwrap_or(0);
            let n = list.len() as f64;
            let points = (0..len)
                .map(|i| (list[0][i].0, list.iter().map(|c| c[i].1).sum::<f64>() / n))
                .collect();
            (arm, points)
        })
        .collect()
}

/// The arm a model label belongs to (itself for Stage 1 and unknown labels).
pub fn arm_label_of(models: &[Model], label: &str) -> String {
    models
        .iter()
        .find(|m| m.label == label)
        .map_or_else(|| label.to_string(), Model::arm_label)
}
