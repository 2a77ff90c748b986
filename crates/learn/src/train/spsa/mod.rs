//! Simultaneous-perturbation stochastic approximation with Adam: the inner loop of the paper's
//! Algorithm 2, generic over what it optimises.
//!
//! Each update draws M Rademacher perturbations `Δ` and, for each, a set of episode seeds; it
//! evaluates the noisy objective at `Γ(θ ± δₙΔ)` — with the *same* seeds for the + and − sides
//! (common random numbers), so their difference measures the parameter change rather than the
//! luck of the draw — forms `ĝ = (f⁺ − f⁻)/(2δₙ)·Δ` (eq. 2; `1/Δₖ = Δₖ` for ±1), averages the M
//! estimates and takes an Adam step *up* the gradient, projected onto the box Θ. Every random
//! draw of an update happens before its 2·M evaluations, which are handed over as one batch; the result
//! does not depend on the thread count, and the whole state serialises for a bit-identical resume.

use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::TrainError;

/// Adam's settings (Kingma & Ba 2015; their defaults but for the step size).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AdamConfig {
    /// Step size α.
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl Default for AdamConfig {
    /// α = 0.01 suits a re-initialised policy head whose weights start at ±1/√fan_in.
    fn default() -> Self {
        Self {
            lr: 0.01,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

/// SPSA's settings.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SpsaConfig {
    /// Perturbation size at update 0, `δ₀`; `δₙ = δ₀/(n+1)^γ`.
    pub delta0: f64,
    /// Decay exponent of the perturbation size (Spall 1998's practical 0.101).
    pub gamma: f64,
    /// Perturbations averaged per update (the paper's M).
    pub perturbations: usize,
    /// Episodes (seeds) per objective estimate (the paper's m).
    pub episodes: usize,
    /// Share seeds between the + and − evaluations of a perturbation (common random numbers).
    pub common_random_numbers: bool,
    /// Projection box Θ = [lo, hi]^d.
    pub bounds: (f64, f64),
    /// How the gradient estimate becomes a step: Adam (`adam`'s settings) or Spall's gains.
    pub step: SpsaStep,
    pub adam: AdamConfig,
}

/// The step rule of SPSA's recursion.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(tag = "rule", rename_all = "snake_case", deny_unknown_fields)]
pub enum SpsaStep {
    /// Adam on the estimate (the paper's Algorithm 2).
    #[default]
    Adam,
    /// Spall (1998)'s gain sequence `θ ← θ + aₖ·ĝ`, `aₖ = a/(A + k + 1)^α`, with `a` calibrated
    /// from the first estimate so the first step moves each parameter by `first_step` on
    /// average: `a = first_step·(A + 1)^α / mean|ĝ₀|`.
    Spall {
        /// The stability constant `A` (Spall: about a tenth of the updates).
        stability: f64,
        /// The decay exponent `α` (Spall's practical 0.602).
        alpha: f64,
        /// The mean absolute change of a parameter at the first update.
        first_step: f64,
    },
}

impl SpsaStep {
    /// Spall's practical values for a run of 1,500 updates and a first step of 0.01.
    pub const SPALL: SpsaStep = SpsaStep::Spall {
        stability: 150.0,
        alpha: 0.602,
        first_step: 0.01,
    };
}

impl Default for SpsaConfig {
    /// Stage 2's settings — the one set of defaults, for the CLI, jobs and partial JSON alike:
    /// M = 4 perturbations of m = 32 episodes and δ₀ = 0.02, sized for a head whose weights
    /// start at ±1/√F (δ₀ perturbs each logit by ~δ₀·√F·|f|).
    fn default() -> Self {
        Self {
            delta0: 0.02,
            gamma: 0.101,
            perturbations: 4,
            episodes: 32,
            common_random_numbers: true,
            bounds: (-10.0, 10.0),
            step: SpsaStep::Adam,
            adam: AdamConfig::default(),
        }
    }
}

impl SpsaConfig {
    pub fn validate(&self) -> Result<(), TrainError> {
        let bad = |field, detail: String| Err(TrainError::setting(field, detail));
        if !(self.delta0.is_finite() && self.delta0 > 0.0) {
            return bad(
                "spsa.delta0",
                format!("must be positive, got {}", self.delta0),
            );
        }
        if !(0.0..=1.0).contains(&self.gamma) {
            return bad(
                "spsa.gamma",
                format!("must be in [0, 1], got {}", self.gamma),
            );
        }
        if !(1..=4096).contains(&self.perturbations) {
            let got = format!("must be in 1..=4096, got {}", self.perturbations);
            return bad("spsa.perturbations", got);
        }
        if !(1..=100_000).contains(&self.episodes) {
            return bad(
                "spsa.episodes",
                format!("must be in 1..=100000, got {}", self.episodes),
            );
        }
        let (lo, hi) = self.bounds;
        if !(lo.is_finite() && hi.is_finite() && lo < hi) {
            return bad(
                "spsa.bounds",
                format!("must be finite with lo < hi, got ({lo}, {hi})"),
            );
        }
        if let SpsaStep::Spall {
            stability,
            alpha,
            first_step,
        } = self.step
            && !(stability >= 0.0
                && stability.is_finite()
                && alpha > 0.0
                && alpha <= 1.0
                && first_step > 0.0
                && first_step.is_finite())
        {
            return bad(
                "spsa.step",
                format!(
                    "(spall) needs stability ≥ 0, alpha in (0, 1] and first_step > 0, got {stability}, {alpha}, {first_step}"
                ),
            );
        }
        self.adam.validate("spsa.adam")
    }

    /// `δₙ`.
    pub fn delta(&self, iteration: u64) -> f64 {
        self.delta0 / ((iteration + 1) as f64).powf(self.gamma)
    }
}

/// Everything needed to continue an optimisation exactly where it stopped (either optimiser's:
/// both keep θ, Adam's moments and one random stream).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SpsaState {
    pub theta: Vec<f64>,
    /// Adam's first and second moment estimates.
    pub m: Vec<f64>,
    pub v: Vec<f64>,
    /// Updates done so far.
    pub iteration: u64,
    rng: ChaCha8Rng,
    /// Spall's gain `a`, once the first estimate has calibrated it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    spall_a: Option<f64>,
}

impl SpsaState {
    /// Starts at `theta` projected onto the box `bounds` (Γ of the paper's recursion), with the
    /// update stream seeded by `seed`.
    pub fn new(theta: Vec<f64>, bounds: (f64, f64), seed: u64) -> Self {
        let d = theta.len();
        Self {
            theta: theta
                .into_iter()
                .map(|t| t.clamp(bounds.0, bounds.1))
                .collect(),
            m: vec![0.0; d],
            v: vec![0.0; d],
            iteration: 0,
            rng: ChaCha8Rng::seed_from_u64(seed),
            spall_a: None,
        }
    }

    /// The update stream: every random draw of an update comes from it.
    pub(super) fn rng(&self) -> &ChaCha8Rng {
        &self.rng
    }

    pub(super) fn rng_mut(&mut self) -> &mut ChaCha8Rng {
        &mut self.rng
    }
}

/// What one update did, for learning curves (paper Figure 3).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct UpdateRecord {
    pub iteration: u64,
    pub delta: f64,
    /// Objective estimates at θ + δΔ and θ − δΔ, averaged over the perturbations.
    pub f_plus: f64,
    pub f_minus: f64,
    pub grad_norm: f64,
    pub step_norm: f64,
    pub wall_s: f64,
}

/// One point at which the noisy objective is wanted: parameters and the episode seeds.
#[derive(Clone, Debug, PartialEq)]
pub struct Probe {
    pub theta: Vec<f64>,
    pub seeds: Vec<u64>,
}

/// A noisy objective `f(θ, seeds)`, evaluated a batch of probes at a time so an implementation
/// can run all 2·M·m episodes of an update together.
pub trait NoisyObjective {
    /// One value per probe, in probe order.
    fn evaluate(&self, probes: &[Probe]) -> Result<Vec<f64>, TrainError>;
}

/// A plain function as a [`NoisyObjective`], its probes evaluated in parallel.
pub struct Parallel<F>(pub F);

impl<F: Fn(&[f64], &[u64]) -> f64 + Sync> NoisyObjective for Parallel<F> {
    fn evaluate(&self, probes: &[Probe]) -> Result<Vec<f64>, TrainError> {
        // collect() keeps probe order whatever the thread count.
        Ok(probes
            .par_iter()
            .map(|p| (self.0)(&p.theta, &p.seeds))
            .collect())
    }
}

/// The SPSA gradient estimate at `state.theta`, without stepping. Returns the averaged gradient
/// and the mean objective values at θ ± δΔ.
pub fn gradient(
    cfg: &SpsaConfig,
    state: &mut SpsaState,
    f: &impl NoisyObjective,
) -> Result<(Vec<f64>, f64, f64), TrainError> {
    let d = state.theta.len();
    let delta = cfg.delta(state.iteration);
    let (lo, hi) = cfg.bounds;
    let mut signs = Vec::with_capacity(cfg.perturbations);
    let mut probes = Vec::with_capacity(2 * cfg.perturbations);
    for _ in 0..cfg.perturbations {
        let rng = &mut state.rng;
        let sign: Vec<f64> = (0..d)
            .map(|_| if rng.random::<bool>() { 1.0 } else { -1.0 })
            .collect();
        let plus: Vec<u64> = (0..cfg.episodes).map(|_| rng.random()).collect();
        let minus = if cfg.common_random_numbers {
            plus.clone()
        } else {
            (0..cfg.episodes).map(|_| rng.random()).collect()
        };
        for (s, seeds) in [(1.0, plus), (-1.0, minus)] {
            let theta = state
                .theta
                .iter()
                .zip(&sign)
                .map(|(t, k)| (t + s * delta * k).clamp(lo, hi))
                .collect();
            probes.push(Probe { theta, seeds });
        }
        signs.push(sign);
    }
    let values = f.evaluate(&probes)?;
    if values.len() != probes.len() || values.iter().any(|v| !v.is_finite()) {
        return Err(TrainError::Objective(format!(
            "{} probes gave {:?}",
            probes.len(),
            values
        )));
    }
    let mut grad = vec![0.0; d];
    for (sign, pair) in signs.iter().zip(values.chunks_exact(2)) {
        let scale = (pair[0] - pair[1]) / (2.0 * delta * cfg.perturbations as f64);
        for (g, k) in grad.iter_mut().zip(sign) {
            *g += scale * k;
        }
    }
    let m = cfg.perturbations as f64;
    let (fp, fm) = values
        .chunks_exact(2)
        .fold((0.0, 0.0), |(a, b), p| (a + p[0] / m, b + p[1] / m));
    Ok((grad, fp, fm))
}

/// One update of Algorithm 2's Stage 2: SPSA gradient, Adam ascent step, projection.
pub fn update(
    cfg: &SpsaConfig,
    state: &mut SpsaState,
    f: &impl NoisyObjective,
) -> Result<UpdateRecord, TrainError> {
    let started = Instant::now();
    let delta = cfg.delta(state.iteration);
    // An update that fails (cancelled mid-rollout) leaves the state as it was, its random
    // stream included, so the state checkpointed then resumes into the same run.
    let rng_before = state.rng.clone();
    let (grad, f_plus, f_minus) = gradient(cfg, state, f).inspect_err(|_| {
        state.rng = rng_before;
    })?;
    let step_norm = match cfg.step {
        SpsaStep::Adam => ascend(&cfg.adam, cfg.bounds, state, &grad),
        SpsaStep::Spall {
            stability,
            alpha,
            first_step,
        } => {
            let a = *state.spall_a.get_or_insert_with(|| {
                let mean_abs = grad.iter().map(|g| g.abs()).sum::<f64>() / grad.len().max(1) as f64;
                first_step * (stability + 1.0).powf(alpha) / mean_abs.max(f64::MIN_POSITIVE)
            });
            let gain = a / (stability + state.iteration as f64 + 1.0).powf(alpha);
            gain_step(gain, cfg.bounds, state, &grad)
        }
    };
    Ok(UpdateRecord {
        iteration: state.iteration,
        delta,
        f_plus,
        f_minus,
        grad_norm: grad.iter().map(|g| g * g).sum::<f64>().sqrt(),
        step_norm,
        wall_s: started.elapsed().as_secs_f64(),
    })
}

/// One Adam step *up* `grad`, projected onto the box `bounds`; counts the update and returns
/// the step's length. Shared by every Stage 2 optimiser: they differ only in the gradient.
pub(super) fn ascend(
    a: &AdamConfig,
    bounds: (f64, f64),
    state: &mut SpsaState,
    grad: &[f64],
) -> f64 {
    let t = (state.iteration + 1) as i32;
    let (c1, c2) = (1.0 - a.beta1.powi(t), 1.0 - a.beta2.powi(t));
    let (lo, hi) = bounds;
    let mut step_sq = 0.0;
    for (((theta, m), v), g) in state
        .theta
        .iter_mut()
        .zip(&mut state.m)
        .zip(&mut state.v)
        .zip(grad)
    {
        *m = a.beta1 * *m + (1.0 - a.beta1) * g;
        *v = a.beta2 * *v + (1.0 - a.beta2) * g * g;
        let new = (*theta + a.lr * (*m / c1) / ((*v / c2).sqrt() + a.eps)).clamp(lo, hi);
        step_sq += (new - *theta) * (new - *theta);
        *theta = new;
    }
    state.iteration += 1;
    step_sq.sqrt()
}

/// `θ ← Γ(θ + gain·ĝ)`; counts the update and returns the step's length.
fn gain_step(gain: f64, bounds: (f64, f64), state: &mut SpsaState, grad: &[f64]) -> f64 {
    let mut step_sq = 0.0;
    for (theta, g) in state.theta.iter_mut().zip(grad) {
        let new = (*theta + gain * g).clamp(bounds.0, bounds.1);
        step_sq += (new - *theta) * (new - *theta);
        *theta = new;
    }
    state.iteration += 1;
    step_sq.sqrt()
}

impl AdamConfig {
    /// Checks the settings found at `at` (`spsa.adam`, `likelihood_ratio.adam`).
    pub(super) fn validate(&self, at: &str) -> Result<(), TrainError> {
        if !(self.lr > 0.0
            && self.lr.is_finite()
            && (0.0..1.0).contains(&self.beta1)
            && (0.0..1.0).contains(&self.beta2)
            && self.eps > 0.0)
        {
            let why = "needs lr > 0, beta1 and beta2 in [0, 1), eps > 0";
            return Err(TrainError::setting(at, why));
        }
        Ok(())
    }
}

/// Where Stage 2 starts: Algorithm 2's step 4 re-initialises the head as `Uniform(−b, b)` (the
/// first two rules bound `b`), or a warm start keeps the Stage 1 head.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum HeadInit {
    /// `b = fan_in^{−1/2}`: the conventional reading (PyTorch's default for linear layers).
    #[default]
    FanIn,
    /// `b = |θ₋₁|^{−1/2}`, the paper's formula read literally (the number of head parameters).
    ParamCount,
    /// The Stage 1 head itself: SPSA refines what PPO learnt instead of starting over.
    Stage1,
}

impl HeadInit {
    pub const NAMES: &'static str = "fan_in, param_count or stage1";

    /// The name used in configs and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::FanIn => "fan_in",
            Self::ParamCount => "param_count",
            Self::Stage1 => "stage1",
        }
    }
}

impl std::str::FromStr for HeadInit {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        [Self::FanIn, Self::ParamCount, Self::Stage1]
            .into_iter()
            .find(|i| i.name() == s)
            .ok_or_else(|| format!("unknown init {s:?}: expected {}", Self::NAMES))
    }
}

/// The head parameters Stage 2 starts from, for a layer of `stage1.len()` parameters with
/// `fan_in` inputs; the random rules draw from `rng`, the warm start draws nothing.
pub fn initial_head(
    stage1: Vec<f64>,
    fan_in: usize,
    rule: HeadInit,
    rng: &mut ChaCha8Rng,
) -> Vec<f64> {
    let len = stage1.len();
    let b = match rule {
        HeadInit::FanIn => 1.0 / (fan_in.max(1) as f64).sqrt(),
        HeadInit::ParamCount => 1.0 / (len.max(1) as f64).sqrt(),
        HeadInit::Stage1 => return stage1,
    };
    (0..len).map(|_| rng.random_range(-b..=b)).collect()
}

#[cfg(test)]
mod tests;
