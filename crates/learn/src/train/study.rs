//! How usable is a Stage 2 gradient estimate? At one fixed head, `K` independent estimates of
//! each estimator are compared with each other and with a high-budget reference — the
//! likelihood-ratio gradient on many episodes, computed twice on disjoint seeds so its own noise
//! shows — under each objective. A cosine near 0 between independent estimates means an update
//! is mostly noise; Adam then takes full-size steps in random directions.

use std::sync::atomic::AtomicBool;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::TrainError;
use super::score::{self, Baseline, Batch, ScoredRollout};
use super::spsa::{self, SpsaConfig, SpsaState};
use super::stage2::{HeadObjective, Optimizer, Stage2Config};
use cptrl_policy::{Head, Policy};
use cptrl_risk::Objective;

/// One estimator under study.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Estimator {
    pub optimizer: Optimizer,
    /// The likelihood ratio's per-step baseline; ignored by SPSA.
    pub baseline: Baseline,
    /// Episodes per estimate of the objective (SPSA's m) or per gradient (the likelihood ratio).
    pub episodes: usize,
    /// SPSA's M; ignored by the likelihood ratio.
    pub perturbations: usize,
}

impl Estimator {
    /// Episodes one gradient estimate costs.
    pub fn cost(&self) -> usize {
        match self.optimizer {
            Optimizer::Spsa => 2 * self.perturbations * self.episodes,
            Optimizer::LikelihoodRatio => self.episodes,
        }
    }

    pub fn label(&self) -> String {
        match self.optimizer {
            Optimizer::Spsa => format!("spsa M={} m={}", self.perturbations, self.episodes),
            Optimizer::LikelihoodRatio => match self.baseline {
                Baseline::None => format!("likelihood_ratio m={}", self.episodes),
                Baseline::Value => format!("likelihood_ratio+value m={}", self.episodes),
            },
        }
    }
}

/// One estimator under one objective.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct StudyRow {
    pub objective: String,
    pub estimator: String,
    pub episodes_per_estimate: usize,
    pub estimates: usize,
    /// Mean cosine between pairs of independent estimates.
    pub cosine_between: f64,
    /// Mean cosine between an estimate and the reference gradient.
    pub cosine_to_reference: f64,
    /// Cosine between the reference's two halves (its own noise: 1 is noise-free).
    pub reference_self_cosine: f64,
    /// Episodes rolled out per second of wall time while estimating.
    pub episodes_per_s: f64,
    /// Gradient estimates per second: updates per second, less Adam's negligible step.
    pub updates_per_s: f64,
}

/// What to study: the head, the estimators, how many estimates and the reference's budget.
pub struct Study<'a> {
    pub theta: &'a [f64],
    pub objectives: &'a [Objective],
    pub estimators: &'a [Estimator],
    pub estimates: usize,
    pub reference_episodes: usize,
    pub seed: u64,
}

/// Runs `study` on `policy` in `base`'s training scenario (its peds, mode and batch size).
/// Likelihood-ratio rollouts are objective-free, so one set serves every objective.
pub fn gradient_study(
    policy: &Policy,
    base: &Stage2Config,
    study: &Study<'_>,
    cancel: &AtomicBool,
    mut on_row: impl FnMut(&StudyRow),
) -> Result<Vec<StudyRow>, TrainError> {
    if study.estimates < 2 || study.reference_episodes < 4 {
        return Err(TrainError::Config(
            "a gradient study needs at least 2 estimates and 4 reference episodes".into(),
        ));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(study.seed);
    let mut seeds = |n: usize| -> Vec<u64> { (0..n).map(|_| rng.random()).collect() };
    let roll = HeadObjective::new(policy, base, cancel);
    let half = study.reference_episodes / 2;
    let head = roll.head(study.theta);
    let reference = [
        roll.rollout(study.theta, &seeds(half))?,
        roll.rollout(study.theta, &seeds(half))?,
    ];
    // The reference is the value-baselined estimate: unbiased like every other, and the least
    // noisy one.
    let reference_gradient = |objective: &Objective, batch: &Batch| {
        lr_gradient(objective, batch, Baseline::Value, &head)
    };
    let mut rows = vec![];
    for estimator in study.estimators {
        let draws: Vec<Vec<u64>> = (0..study.estimates)
            .map(|_| seeds(estimator.episodes))
            .collect();
        let spsa_seed: u64 = seeds(1)[0];
        let started = Instant::now();
        let lr_rolls = match estimator.optimizer {
            Optimizer::LikelihoodRatio => draws
                .iter()
                .map(|s| roll.rollout(study.theta, s))
                .collect::<Result<Vec<_>, _>>()?,
            Optimizer::Spsa => vec![],
        };
        let lr_wall_s = started.elapsed().as_secs_f64();
        for objective in study.objectives {
            let refs = [
                reference_gradient(objective, &reference[0])?,
                reference_gradient(objective, &reference[1])?,
            ];
            let started = Instant::now();
            let grads: Vec<Vec<f64>> = match estimator.optimizer {
                Optimizer::LikelihoodRatio => lr_rolls
                    .iter()
                    .map(|r| lr_gradient(objective, r, estimator.baseline, &head))
                    .collect::<Result<_, _>>()?,
                Optimizer::Spsa => {
                    spsa_estimates(policy, base, study, estimator, objective, spsa_seed, cancel)?
                }
            };
            let wall_s = match estimator.optimizer {
                Optimizer::LikelihoodRatio => lr_wall_s,
                Optimizer::Spsa => started.elapsed().as_secs_f64(),
            };
            let row = study_row(objective, estimator, &grads, &refs, wall_s);
            on_row(&row);
            rows.push(row);
        }
    }
    Ok(rows)
}

/// The row of `grads`, an estimator's estimates of `objective`'s gradient, against the mean of
/// the reference's two halves `refs`.
fn study_row(
    objective: &Objective,
    estimator: &Estimator,
    grads: &[Vec<f64>],
    refs: &[Vec<f64>; 2],
    wall_s: f64,
) -> StudyRow {
    let reference: Vec<f64> = refs[0]
        .iter()
        .zip(&refs[1])
        .map(|(a, b)| 0.5 * (a + b))
        .collect();
    StudyRow {
        objective: objective.label(),
        estimator: estimator.label(),
        episodes_per_estimate: estimator.cost(),
        estimates: grads.len(),
        cosine_between: mean_pairwise_cosine(grads),
        cosine_to_reference: grads.iter().map(|g| cosine(g, &reference)).sum::<f64>()
            / grads.len() as f64,
        reference_self_cosine: cosine(&refs[0], &refs[1]),
        episodes_per_s: (estimator.cost() * grads.len()) as f64 / wall_s.max(1e-9),
        updates_per_s: grads.len() as f64 / wall_s.max(1e-9),
    }
}

fn lr_gradient(
    objective: &Objective,
    batch: &Batch,
    baseline: Baseline,
    head: &Head,
) -> Result<Vec<f64>, TrainError> {
    Ok(score::gradient(objective, batch, baseline, head)?.0)
}

/// `K` SPSA estimates at θ, each from its own perturbations and seeds.
fn spsa_estimates(
    policy: &Policy,
    base: &Stage2Config,
    study: &Study<'_>,
    estimator: &Estimator,
    objective: &Objective,
    seed: u64,
    cancel: &AtomicBool,
) -> Result<Vec<Vec<f64>>, TrainError> {
    let cfg = Stage2Config {
        objective: *objective,
        ..base.clone()
    };
    let f = HeadObjective::new(policy, &cfg, cancel);
    let spsa = SpsaConfig {
        perturbations: estimator.perturbations,
        episodes: estimator.episodes,
        ..base.spsa
    };
    let mut state = SpsaState::new(study.theta.to_vec(), spsa.bounds, seed);
    (0..study.estimates)
        .map(|_| Ok(spsa::gradient(&spsa, &mut state, &f)?.0))
        .collect()
}

pub fn cosine(a: &[f64], b: &[f64]) -> f64 {
    let dot: f64 = a.iter().zip(b).map(|(x, y)| x * y).sum();
    let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
    let n = norm(a) * norm(b);
    if n > 0.0 { dot / n } else { 0.0 }
}

fn mean_pairwise_cosine(grads: &[Vec<f64>]) -> f64 {
    let (mut sum, mut n) = (0.0, 0);
    for i in 0..grads.len() {
        for j in i + 1..grads.len() {
            sum += cosine(&grads[i], &grads[j]);
            n += 1;
        }
    }
    sum / n.max(1) as f64
}
