//! The likelihood-ratio (score-function) gradient of a risk measure of full-episode reward,
//! the first-order alternative to SPSA for Stage 2.
//!
//! Only the last layer trains and actions are sampled from its softmax, so an episode's score
//! `Σₜ ∇_θ log π_θ(aₜ | sₜ)` is exact and cheap ([`Head::accumulate_score`]), and
//! `∇ρ(θ) = E[ψ(X)·Σₜ ∇ log π(aₜ | sₜ)]` with `ψ` the measure's influence function
//! ([`cptrl_risk::Objective::sensitivities`]: the mean's deviation — REINFORCE —, CVaR's tail
//! indicator, CPT's rank-dependent weights). One update rolls out `m` episodes at θ itself — not
//! `2·M·m` at perturbed points —, forms `ĝ = (1/m)·Σᵢ Σₜ (ψᵢ − bᵢₜ)·∇ log π(aᵢₜ | sᵢₜ)` with a
//! per-step baseline `bᵢₜ` ([`Baseline`]) and takes the same projected Adam step as SPSA.
//! Seeds are drawn before the rollout, so the update is a function of the state alone and a
//! resume is bit for bit.

use std::time::Instant;

use rand::Rng;
use serde::{Deserialize, Serialize};

use super::TrainError;
use super::spsa::{AdamConfig, SpsaState, UpdateRecord, ascend};
use crate::eval::ScoredEpisode;
use cptrl_policy::Head;
use cptrl_risk::{Objective, Sample};
use cptrl_sim::EpisodeOutcome;

/// The likelihood-ratio optimiser's settings.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LikelihoodRatioConfig {
    /// Episodes per update, `m`: every one is a sample of both ρ and its gradient.
    pub episodes: usize,
    /// What each step's weight `ψᵢ` is measured against.
    pub baseline: Baseline,
    /// Projection box Θ = [lo, hi]^d.
    pub bounds: (f64, f64),
    pub adam: AdamConfig,
}

/// The baseline subtracted from an episode's weight at each of its steps. Any function of the
/// episode's past leaves the gradient unbiased (`E[b(hₜ)·∇ log π(aₜ | hₜ)] = 0`); the closer it
/// is to `E[ψ | hₜ]`, the less noise the step adds. Measured (benches/README.md): the value
/// baseline helps at the Stage 1 head for the mean and CPT, and hurts at a re-initialised head,
/// whose policy the frozen value head does not describe; so it is not the default.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Baseline {
    /// None beyond the batch's own: `ψ` sums to zero over the batch.
    #[default]
    None,
    /// `ψ` of the episode's reward so far plus the frozen value head's estimate of the rest:
    /// an advantage for the measure, with no critic to train.
    Value,
}

impl Default for LikelihoodRatioConfig {
    /// m = 128 episodes an update (the gradient's cosine to a 4,096-episode reference is
    /// 0.7–0.8 there at a re-initialised head for every objective: benches/README.md) and Adam
    /// at 0.003, small enough that a warm-started head does not leave PPO's basin in a few noisy
    /// steps.
    fn default() -> Self {
        Self {
            episodes: 128,
            baseline: Baseline::None,
            bounds: (-10.0, 10.0),
            adam: AdamConfig {
                lr: 0.003,
                ..AdamConfig::default()
            },
        }
    }
}

impl LikelihoodRatioConfig {
    pub fn validate(&self) -> Result<(), TrainError> {
        if !(2..=100_000).contains(&self.episodes) {
            let got = format!("must be in 2..=100000, got {}", self.episodes);
            return Err(TrainError::setting("likelihood_ratio.episodes", got));
        }
        let (lo, hi) = self.bounds;
        if !(lo.is_finite() && hi.is_finite() && lo < hi) {
            let got = format!("must be finite with lo < hi, got ({lo}, {hi})");
            return Err(TrainError::setting("likelihood_ratio.bounds", got));
        }
        self.adam.validate("likelihood_ratio.adam")
    }
}

/// Episodes rolled out at one head, with every step recorded.
pub struct Batch {
    pub episodes: Vec<ScoredEpisode>,
    /// The route's length, to turn progress into the fraction CPT's reference reads.
    pub full_progress_m: f64,
}

impl Batch {
    /// The risk measures' view of the episodes.
    pub fn samples(&self) -> Vec<Sample> {
        self.episodes
            .iter()
            .map(|e| sample(&e.outcome, self.full_progress_m))
            .collect()
    }
}

/// The risk measures' view of one episode on a route of `full_progress_m`.
pub fn sample(outcome: &EpisodeOutcome, full_progress_m: f64) -> Sample {
    Sample {
        reward: outcome.reward,
        progress_frac: outcome.progress_m / full_progress_m,
        reference: None,
    }
}

/// Episodes rolled out at θ, one per seed, in seed order.
pub trait ScoredRollout {
    fn rollout(&self, theta: &[f64], seeds: &[u64]) -> Result<Batch, TrainError>;
}

/// `ĝ = (1/m)·Σᵢ Σₜ (ψᵢ − bᵢₜ)·∇ log π(aᵢₜ | sᵢₜ)` for the head `head` the batch ran, and the
/// measure's estimate on the same episodes.
pub fn gradient(
    objective: &Objective,
    batch: &Batch,
    baseline: Baseline,
    head: &Head,
) -> Result<(Vec<f64>, f64), TrainError> {
    let objective_error = TrainError::Risk;
    let samples = batch.samples();
    let psi = objective.sensitivities(&samples).map_err(objective_error)?;
    let estimate = objective.evaluate(&samples).map_err(objective_error)?;
    let steps = batch.episodes.iter().flat_map(|e| &e.steps);
    // One baseline per step, in step order; none at all without one.
    let baselines = match baseline {
        Baseline::None => None,
        Baseline::Value => {
            let guesses: Vec<Sample> = steps
                .map(|s| Sample {
                    reward: s.reward_before + f64::from(s.value),
                    progress_frac: s.progress_before_m / batch.full_progress_m,
                    reference: None,
                })
                .collect();
            Some(
                objective
                    .influence(&samples, &guesses)
                    .map_err(objective_error)?,
            )
        }
    };
    let m = samples.len() as f64;
    let mut grad = vec![0.0; head.theta_len()];
    let mut b = baselines.iter().flatten();
    for (episode, psi) in batch.episodes.iter().zip(psi) {
        for step in &episode.steps {
            let weight = (psi - b.next().copied().unwrap_or(0.0)) / m;
            head.accumulate_score(&step.features, &step.logits, step.action, weight, &mut grad);
        }
    }
    Ok((grad, estimate))
}

/// One update: `m` fresh seeds, their rollout at θ, the gradient, an Adam step up it. An
/// update that fails (a cancelled rollout) leaves the state as it was, its random stream too.
/// `shape` is the head's `(actions, features)`.
pub fn update(
    cfg: &LikelihoodRatioConfig,
    objective: &Objective,
    shape: (usize, usize),
    state: &mut SpsaState,
    f: &impl ScoredRollout,
) -> Result<UpdateRecord, TrainError> {
    let started = Instant::now();
    let rng_before = state.rng().clone();
    let seeds: Vec<u64> = (0..cfg.episodes)
        .map(|_| state.rng_mut().random())
        .collect();
    let head = Head::from_theta(shape.0, shape.1, &state.theta);
    let rolled = f
        .rollout(&state.theta, &seeds)
        .and_then(|batch| gradient(objective, &batch, cfg.baseline, &head));
    let (grad, estimate) = match rolled {
        Ok(g) => g,
        Err(e) => {
            *state.rng_mut() = rng_before;
            return Err(e);
        }
    };
    if grad.len() != state.theta.len() || grad.iter().any(|g| !g.is_finite()) {
        *state.rng_mut() = rng_before;
        return Err(TrainError::Objective(format!(
            "the gradient has {} components for {} parameters, or a non-finite one",
            grad.len(),
            state.theta.len()
        )));
    }
    let step_norm = ascend(&cfg.adam, cfg.bounds, state, &grad);
    Ok(UpdateRecord {
        iteration: state.iteration,
        delta: 0.0,
        f_plus: estimate,
        f_minus: estimate,
        grad_norm: grad.iter().map(|g| g * g).sum::<f64>().sqrt(),
        step_norm,
        wall_s: started.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::ScoredStep;
    use cptrl_risk::Measure;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// A one-step episode: a context `s` (two, equally likely), an action from the softmax of a
    /// 3×2 head on the context's features, a reward fixed by (s, a), reached progress fixed by
    /// the action. Its reward distribution is known exactly, so ρ(θ) and its finite-difference
    /// gradient are too.
    struct Bandit;

    const FEATURES: [[f32; 2]; 2] = [[1.0, 0.5], [-0.5, 1.0]];
    const REWARD: [[f64; 3]; 2] = [[0.9, 0.2, -0.4], [-0.6, 0.5, 0.1]];
    const PROGRESS: [f64; 3] = [0.9, 0.5, 0.2];

    fn probabilities(theta: &[f64], s: usize) -> Vec<f64> {
        let h = Head::from_theta(3, 2, theta);
        let l: Vec<f64> = h
            .logits(&FEATURES[s])
            .iter()
            .map(|&v| f64::from(v))
            .collect();
        let z: f64 = l.iter().map(|v| v.exp()).sum();
        l.iter().map(|v| v.exp() / z).collect()
    }

    fn sample(s: usize, a: usize) -> Sample {
        Sample {
            reward: REWARD[s][a],
            progress_frac: PROGRESS[a],
            reference: None,
        }
    }

    /// ρ of the exact outcome distribution.
    fn exact(objective: &Objective, theta: &[f64]) -> f64 {
        let (mut samples, mut mass) = (vec![], vec![]);
        for s in 0..2 {
            for (a, p) in probabilities(theta, s).into_iter().enumerate() {
                samples.push(sample(s, a));
                mass.push(0.5 * p);
            }
        }
        objective.evaluate_weighted(&samples, &mass).unwrap()
    }

    /// The bandit's value of a context: a guess at the reward, wrong on purpose (a baseline
    /// need not be right to leave the gradient unbiased).
    const VALUE: [f32; 2] = [0.3, -0.1];

    impl ScoredRollout for Bandit {
        fn rollout(&self, theta: &[f64], seeds: &[u64]) -> Result<Batch, TrainError> {
            let head = Head::from_theta(3, 2, theta);
            let episodes = seeds
                .iter()
                .map(|&seed| {
                    let mut rng = ChaCha8Rng::seed_from_u64(seed);
                    let s = rng.random_range(0..2);
                    let logits = head.logits(&FEATURES[s]);
                    let a = cptrl_policy::head::select(&logits, Default::default(), &mut rng);
                    let sample = sample(s, a);
                    let outcome = cptrl_sim::EpisodeOutcome {
                        seed,
                        peds: 0,
                        steps: 1,
                        time_s: 1.0,
                        reward: sample.reward,
                        progress_m: sample.progress_frac * 10.0,
                        velocity_mps: 0.0,
                        outcome: cptrl_sim::Termination::Goal,
                        success: true,
                    };
                    let step = ScoredStep {
                        features: FEATURES[s].to_vec(),
                        logits,
                        action: a,
                        reward_before: 0.0,
                        progress_before_m: 0.0,
                        value: VALUE[s],
                    };
                    ScoredEpisode {
                        outcome,
                        steps: vec![step],
                    }
                })
                .collect();
            Ok(Batch {
                episodes,
                full_progress_m: 10.0,
            })
        }
    }

    fn bandit_gradient(
        objective: &Objective,
        theta: &[f64],
        seeds: &[u64],
        baseline: Baseline,
    ) -> Vec<f64> {
        let batch = Bandit.rollout(theta, seeds).unwrap();
        let head = Head::from_theta(3, 2, theta);
        gradient(objective, &batch, baseline, &head).unwrap().0
    }

    fn cosine(a: &[f64], b: &[f64]) -> f64 {
        let dot: f64 = a.iter().zip(b).map(|(x, y)| x * y).sum();
        let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
        dot / (norm(a) * norm(b))
    }

    /// The estimator's mean over many batches against a central difference of the exact ρ, for
    /// the mean, CVaR_0.25 and the paper's CPT (its dynamic reference included). A flipped sign
    /// or a wrong factor fails the cosine or the length.
    #[test]
    fn the_expected_gradient_is_the_gradient_of_the_measure() {
        let theta = [0.3, -0.2, 0.1, 0.4, -0.3, 0.2, 0.05, -0.1, 0.0];
        let cpt_linear: Objective = Measure::Cpt {
            params: cptrl_risk::CptParams {
                utility: cptrl_risk::Utility::Identity,
                ..Default::default()
            },
            reference: cptrl_risk::Reference::PAPER,
        }
        .try_into()
        .unwrap();
        for objective in [
            Objective::MEAN,
            Objective::cvar(0.25).unwrap(),
            Objective::paper_cpt(),
            cpt_linear,
        ] {
            let truth: Vec<f64> = (0..9)
                .map(|i| {
                    let (mut up, mut down) = (theta, theta);
                    up[i] += 1e-4;
                    down[i] -= 1e-4;
                    (exact(&objective, &up) - exact(&objective, &down)) / 2e-4
                })
                .collect();
            for baseline in [Baseline::None, Baseline::Value] {
                let (batches, m) = (400, 1000);
                let mut mean = vec![0.0; 9];
                for b in 0..batches {
                    let seeds: Vec<u64> = (0..m).map(|i| (b * m + i) as u64).collect();
                    let g = bandit_gradient(&objective, &theta, &seeds, baseline);
                    for (acc, v) in mean.iter_mut().zip(g) {
                        *acc += v / batches as f64;
                    }
                }
                let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
                let (c, ratio) = (cosine(&mean, &truth), norm(&mean) / norm(&truth));
                assert!(
                    c > 0.99 && (0.9..1.1).contains(&ratio),
                    "{objective}, {baseline:?}: cosine {c}, length ratio {ratio}\n{mean:?}\n{truth:?}"
                );
            }
        }
    }

    /// SPSA's expectation is the same gradient: its estimate from many perturbations of the
    /// exact (noise-free) measure against the likelihood ratio's mean over many batches.
    #[test]
    fn the_expected_gradient_agrees_with_spsa_on_the_exact_measure() {
        use crate::train::spsa::{Parallel, SpsaConfig, gradient as spsa_gradient};
        let theta = [0.1, 0.3, -0.2, 0.0, 0.25, -0.15, 0.2, 0.0, -0.1];
        let objective = Objective::paper_cpt();
        let cfg = SpsaConfig {
            delta0: 1e-3,
            perturbations: 4000,
            episodes: 1,
            ..SpsaConfig::default()
        };
        let mut state = SpsaState::new(theta.to_vec(), cfg.bounds, 7);
        let exact_f = Parallel(|t: &[f64], _: &[u64]| exact(&objective, t));
        let (spsa, _, _) = spsa_gradient(&cfg, &mut state, &exact_f).unwrap();
        let mut lr = vec![0.0; 9];
        for b in 0..300u64 {
            let seeds: Vec<u64> = (0..1000).map(|i| 1_000_000 + b * 1000 + i).collect();
            let g = bandit_gradient(&objective, &theta, &seeds, Baseline::Value);
            for (acc, v) in lr.iter_mut().zip(g) {
                *acc += v / 300.0;
            }
        }
        let c = cosine(&spsa, &lr);
        assert!(
            c > 0.95,
            "cosine {c}\nspsa {spsa:?}\nlikelihood ratio {lr:?}"
        );
    }

    /// A short run of updates from a uniform head raises the exact measure.
    #[test]
    fn updates_climb_the_measure() {
        for objective in [
            Objective::MEAN,
            Objective::cvar(0.25).unwrap(),
            Objective::paper_cpt(),
        ] {
            let cfg = LikelihoodRatioConfig {
                episodes: 64,
                adam: AdamConfig {
                    lr: 0.05,
                    ..AdamConfig::default()
                },
                ..LikelihoodRatioConfig::default()
            };
            let start = vec![0.0; 9];
            let mut state = SpsaState::new(start.clone(), cfg.bounds, 1);
            for _ in 0..60 {
                update(&cfg, &objective, (3, 2), &mut state, &Bandit).unwrap();
            }
            let (before, after) = (exact(&objective, &start), exact(&objective, &state.theta));
            assert!(after > before + 0.05, "{objective}: {before} -> {after}");
        }
    }

    #[test]
    fn bad_settings_are_named() {
        let e = LikelihoodRatioConfig {
            episodes: 1,
            ..LikelihoodRatioConfig::default()
        }
        .validate()
        .unwrap_err()
        .to_string();
        assert!(e.contains("likelihood_ratio.episodes"), "{e}");
    }
}
