//! How much each sample moves a risk measure: the empirical influence function, the per-episode
//! weight of a risk-sensitive policy gradient.
//!
//! For a measure `ρ` of the full-episode reward of a policy `π_θ`, the likelihood-ratio gradient
//! is `∇ρ = E[ψ(X)·∇ log p_θ(τ)]`, where `ψ` is `ρ`'s influence function — the derivative of `ρ`
//! when a little probability mass moves onto the outcome `x` (the mean: `x − E X`; CVaR: the
//! tail indicator of Tamar et al. 2015; CPT: the rank-dependent weights of Lepel & Barakat 2024,
//! "Policy Gradients for Cumulative Prospect Theory in Reinforcement Learning"). On `m` samples
//! `ψᵢ = d/dε ρ̂((1−ε)·F̂ₘ + ε·δ_{xᵢ})` at `ε = 0`, the exact derivative of the estimator that
//! [`Objective::evaluate`] computes, so each one is checked against a finite difference of a
//! weighted estimator in the tests. The `ψᵢ` sum to zero: they carry their own baseline.

use super::RiskError;
use super::cpt::{CptParams, Weighting, check_samples};
use super::measures;
use super::objective::{Measure, Objective, Sample};

impl Objective {
    /// `ψᵢ` for every sample, in sample order (see the module doc).
    pub fn sensitivities(&self, samples: &[Sample]) -> Result<Vec<f64>, RiskError> {
        self.influence(samples, samples)
    }

    /// The influence function of `samples`' empirical distribution evaluated at the outcomes
    /// `at`, which need not be among them: `ψ(y)` is what moving a little mass onto `y` does to
    /// the measure. A baseline for a step of an episode in flight is `ψ` of a guess at its
    /// outcome (its reward so far plus the value of its state): a function of the past alone.
    /// CPT's influence past the sample's largest gain or loss is taken flat there: the exact one
    /// grows without bound where the weighting's slope at 0 is infinite (TK92's, Prelec's).
    pub fn influence(&self, samples: &[Sample], at: &[Sample]) -> Result<Vec<f64>, RiskError> {
        let mut xs: Vec<f64> = samples.iter().map(|s| s.reward).collect();
        let mut ys: Vec<f64> = at.iter().map(|s| s.reward).collect();
        check_samples(&xs)?;
        if let Some(i) = ys.iter().position(|y| !y.is_finite()) {
            return Err(RiskError::NotFinite {
                index: i,
                value: ys[i],
            });
        }
        match *self.measure() {
            Measure::Mean => {
                let mean = measures::mean(&xs)?;
                Ok(ys.iter().map(|y| y - mean).collect())
            }
            Measure::Cvar { alpha } => cvar(&xs, &ys, alpha),
            Measure::ExpUtility { beta } => Ok(exp_utility(&xs, &ys, beta)),
            Measure::Cpt { params, reference } => {
                for (x, r) in xs.iter_mut().zip(reference.points(samples)?) {
                    *x -= r;
                }
                for (y, r) in ys.iter_mut().zip(reference.points(at)?) {
                    *y -= r;
                }
                Ok(cpt(&params, &xs, &ys))
            }
        }
    }
}

impl Objective {
    /// The measure of a weighted sample — a discrete distribution with mass `weights[i]` on
    /// `samples[i]` (normalised) — written from each measure's definition (CVaR as the mean of
    /// the lowest α of the mass, CPT as the layer-cake integral of weighted survival), not from
    /// the sorted-sample formulas. With equal weights it equals [`Objective::evaluate`]; it
    /// scores an exactly known distribution, and it is the check on [`Objective::sensitivities`].
    pub fn evaluate_weighted(&self, samples: &[Sample], weights: &[f64]) -> Result<f64, RiskError> {
        let xs: Vec<f64> = samples.iter().map(|s| s.reward).collect();
        check_samples(&xs)?;
        let total: f64 = weights.iter().sum();
        if weights.len() != xs.len()
            || weights.iter().any(|w| !(w.is_finite() && *w >= 0.0))
            || total.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater)
        {
            return Err(RiskError::Param(format!(
                "weights must be {} finite non-negative numbers with a positive sum",
                xs.len()
            )));
        }
        let w: Vec<f64> = weights.iter().map(|v| v / total).collect();
        Ok(match *self.measure() {
            Measure::Mean | Measure::ExpUtility { beta: 0.0 } => {
                xs.iter().zip(&w).map(|(x, w)| x * w).sum()
            }
            Measure::ExpUtility { beta } => {
                let shift = xs
                    .iter()
                    .map(|x| beta * x)
                    .fold(f64::NEG_INFINITY, f64::max);
                let sum: f64 = xs
                    .iter()
                    .zip(&w)
                    .map(|(x, w)| w * (beta * x - shift).exp())
                    .sum();
                (shift + sum.ln()) / beta
            }
            Measure::Cvar { alpha } => {
                // (1/α)·∫₀^α F⁻¹(u) du, walking up the sorted outcomes.
                let mut idx: Vec<usize> = (0..xs.len()).collect();
                idx.sort_by(|&a, &b| xs[a].total_cmp(&xs[b]));
                let (mut mass, mut sum) = (0.0, 0.0);
                for i in idx {
                    let take = w[i].min(alpha - mass);
                    if take <= 0.0 {
                        break;
                    }
                    sum += take * xs[i];
                    mass += take;
                }
                sum / alpha
            }
            Measure::Cpt { params, reference } => {
                let refs = reference.points(samples)?;
                let ys: Vec<f64> = xs.iter().zip(refs).map(|(x, r)| x - r).collect();
                let gains: Vec<f64> = ys.iter().map(|&y| params.utility.gain(y)).collect();
                let losses: Vec<f64> = ys.iter().map(|&y| params.utility.loss(y)).collect();
                weighted_layer_cake(&gains, &w, &params.gains)
                    - weighted_layer_cake(&losses, &w, &params.losses)
            }
        })
    }
}

/// `∫₀^∞ w(S(z)) dz` with `S(z)` the mass of the utilities above `z`, on the grid of the distinct
/// utilities.
fn weighted_layer_cake(us: &[f64], mass: &[f64], weighting: &Weighting) -> f64 {
    let mut levels: Vec<f64> = us.to_vec();
    levels.push(0.0);
    levels.sort_by(f64::total_cmp);
    levels.dedup();
    levels
        .windows(2)
        .map(|z| {
            let s: f64 = us
                .iter()
                .zip(mass)
                .filter(|(u, _)| **u > z[0])
                .map(|(_, m)| m)
                .sum();
            (z[1] - z[0]) * weighting.weight(s)
        })
        .sum()
}

/// `ψ(y) = min(y − q, 0)/α − (CVaR − q)` with `q` the α-quantile the estimator's tail ends in
/// (the order statistic holding the fractional atom; the lower one when `α·m` is whole, where
/// the estimator has a kink and this is its one-sided derivative from below).
fn cvar(xs: &[f64], ys: &[f64], alpha: f64) -> Result<Vec<f64>, RiskError> {
    let mut sorted = xs.to_vec();
    sorted.sort_unstable_by(f64::total_cmp);
    let value = measures::cvar_sorted(&sorted, alpha)?;
    let k = alpha * sorted.len() as f64;
    let q = sorted[(k.ceil() as usize).clamp(1, sorted.len()) - 1];
    Ok(ys
        .iter()
        .map(|&y| (y - q).min(0.0) / alpha - (value - q))
        .collect())
}

/// `ψ(y) = (e^{βy}/E e^{βX} − 1)/β`, the mean's `y − E X` at `β = 0`; shifted like the measure.
fn exp_utility(xs: &[f64], ys: &[f64], beta: f64) -> Vec<f64> {
    if beta == 0.0 {
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        return ys.iter().map(|y| y - mean).collect();
    }
    let shift = xs
        .iter()
        .map(|x| beta * x)
        .fold(f64::NEG_INFINITY, f64::max);
    let m = xs.iter().map(|x| (beta * x - shift).exp()).sum::<f64>() / xs.len() as f64;
    ys.iter()
        .map(|y| ((beta * y - shift).exp() / m - 1.0) / beta)
        .collect()
}

/// CPT of outcomes already measured from their references: gains' part minus losses' part.
fn cpt(params: &CptParams, xs: &[f64], ys: &[f64]) -> Vec<f64> {
    let u = &params.utility;
    let gains = Layers::new(xs.iter().map(|&x| u.gain(x)).collect(), |p| {
        params.gains.slope(p)
    });
    let losses = Layers::new(xs.iter().map(|&x| u.loss(x)).collect(), |p| {
        params.losses.slope(p)
    });
    ys.iter()
        .map(|&y| gains.influence(u.gain(y)) - losses.influence(u.loss(y)))
        .collect()
}

/// `∫₀^∞ w(P(U > z)) dz` of non-negative utilities as a stack of layers, for its influence.
///
/// Sorted descending, `u₍₁₎ ≥ … ≥ u₍ₘ₎`, the integral's layers lie between `u₍ₖ₊₁₎` and `u₍ₖ₎`
/// (`u₍ₘ₊₁₎ = 0`), where the survival is `k/m`. Moving mass ε onto an outcome of utility `v`
/// changes layer `k`'s survival at the heights below `v` by `ε·(1 − k/m)` and above it by
/// `−ε·k/m`, so `ψ(v) = Σₖ w'(k/m)·(|layer k below v| − hₖ·k/m)`. The layer at survival 1
/// (every sample above it) is left out: there `w'(1)` may be infinite, and no outcome inside
/// the sample's range moves it.
struct Layers {
    /// Layer tops, ascending: `u₍ₘ₎ ≤ … ≤ u₍₁₎`, with each layer's `w'(k/m)` (0 for the last).
    tops: Vec<f64>,
    slopes: Vec<f64>,
    /// `Σₖ w'(k/m)·hₖ` over the layers below each top, inclusive: the influence's first term
    /// for an outcome at that top.
    below: Vec<f64>,
    /// `Σₖ w'(k/m)·hₖ·k/m`.
    shared: f64,
}

impl Layers {
    fn new(mut us: Vec<f64>, slope: impl Fn(f64) -> f64) -> Self {
        us.sort_unstable_by(f64::total_cmp);
        let m = us.len();
        // Ascending index j is rank k = m − j: its layer spans (us[j−1], us[j]].
        let slopes: Vec<f64> = (0..m)
            .map(|j| {
                let k = m - j;
                if k == m {
                    0.0
                } else {
                    slope(k as f64 / m as f64)
                }
            })
            .collect();
        let (mut below, mut acc, mut shared) = (Vec::with_capacity(m), 0.0, 0.0);
        for j in 0..m {
            let h = us[j] - if j == 0 { 0.0 } else { us[j - 1] };
            acc += slopes[j] * h;
            shared += slopes[j] * h * (m - j) as f64 / m as f64;
            below.push(acc);
        }
        Self {
            tops: us,
            slopes,
            below,
            shared,
        }
    }

    fn influence(&self, v: f64) -> f64 {
        // The layers wholly below v, then the part of the one v ends in; above the top the
        // survival is 0 and w'(0) is never reached, so nothing more is added.
        let j = self.tops.partition_point(|&t| t <= v);
        let whole = if j == 0 { 0.0 } else { self.below[j - 1] };
        let part = match self.tops.get(j) {
            Some(&top) => {
                let floor = if j == 0 { 0.0 } else { self.tops[j - 1] };
                debug_assert!(v < top);
                self.slopes[j] * (v - floor).max(0.0)
            }
            None => 0.0,
        };
        whole + part - self.shared
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpt::Utility;
    use crate::objective::Reference;

    fn samples(n: usize, seed: u64) -> Vec<Sample> {
        // A deterministic spread of rewards and progress fractions, no ties.
        (0..n)
            .map(|i| {
                let t = ((i as u64 * 2654435761 + seed * 97) % 1000) as f64 / 1000.0;
                Sample {
                    reward: 1.6 * t - 0.55 + 0.001 * i as f64,
                    progress_frac: (t * 1.7) % 1.0,
                    reference: None,
                }
            })
            .collect()
    }

    fn objectives() -> Vec<Objective> {
        let prelec: Objective = Measure::Cpt {
            params: CptParams {
                utility: Utility::Power {
                    alpha: 0.7,
                    beta: 1.2,
                    lambda: 1.5,
                },
                gains: Weighting::Prelec { eta: 0.65 },
                losses: Weighting::TverskyKahneman { eta: 1.3 },
            },
            reference: Reference::Fixed { value: 0.2 },
        }
        .try_into()
        .unwrap();
        vec![
            Objective::MEAN,
            Objective::cvar(0.25).unwrap(),
            Objective::cvar(0.3).unwrap(),
            Objective::paper_cpt(),
            prelec,
            "exp:-2".parse().unwrap(),
        ]
    }

    #[test]
    fn the_weighted_estimators_agree_with_the_sorted_ones_at_equal_weights() {
        for o in objectives() {
            for n in [7, 33, 51] {
                let s = samples(n, 3);
                let w = vec![1.0 / n as f64; n];
                let (a, b) = (
                    o.evaluate(&s).unwrap(),
                    o.evaluate_weighted(&s, &w).unwrap(),
                );
                assert!((a - b).abs() < 1e-12, "{o} n={n}: {a} vs {b}");
            }
        }
    }

    /// Each ψᵢ against a central difference of the weighted estimator as mass ε moves onto
    /// sample i. α·m is not whole for the CVaR cases, so the estimator is smooth there.
    #[test]
    fn sensitivities_match_finite_differences_of_the_estimator() {
        for o in objectives() {
            for n in [7, 33, 51] {
                let s = samples(n, 5);
                let psi = o.sensitivities(&s).unwrap();
                let h = 1e-7;
                for i in 0..n {
                    let mix = |e: f64| {
                        let mut w = vec![(1.0 - e) / n as f64; n];
                        w[i] += e;
                        o.evaluate_weighted(&s, &w).unwrap()
                    };
                    let fd = (mix(h) - mix(-h)) / (2.0 * h);
                    assert!(
                        (psi[i] - fd).abs() < 1e-5 * (1.0 + fd.abs()),
                        "{o} n={n} sample {i}: psi {} vs fd {fd}",
                        psi[i]
                    );
                }
                let sum: f64 = psi.iter().sum();
                assert!(sum.abs() < 1e-9 * n as f64, "{o}: ψ sums to {sum}");
            }
        }
    }

    /// The influence at outcomes that are not samples — between them and, for the measures
    /// whose influence stays finite there, beyond them — against a central difference
    /// of the weighted estimator as mass ε moves onto the new outcome.
    #[test]
    fn influence_at_new_outcomes_matches_finite_differences() {
        for o in objectives() {
            let s = samples(33, 9);
            let rewards: Vec<f64> = s.iter().map(|x| x.reward).collect();
            let (lo, hi) = rewards
                .iter()
                .fold((f64::MAX, f64::MIN), |(a, b), &x| (a.min(x), b.max(x)));
            let mut points = vec![lo + 0.013, 0.5 * (lo + hi) + 0.0071, hi - 0.021];
            if !matches!(o.measure(), Measure::Cpt { .. }) {
                points.extend([lo - 0.3, hi + 0.4]);
            }
            for (k, &y) in points.iter().enumerate() {
                let at = Sample {
                    reward: y,
                    progress_frac: 0.37,
                    reference: None,
                };
                let psi = o.influence(&s, &[at]).unwrap()[0];
                let mut with = s.clone();
                with.push(at);
                let mix = |e: f64| {
                    let mut w = vec![(1.0 - e) / 33.0; 33];
                    w.push(e);
                    o.evaluate_weighted(&with, &w).unwrap()
                };
                let h = 1e-7;
                let fd = (mix(h) - mix(h / 2.0)) / (h / 2.0);
                assert!(
                    (psi - fd).abs() < 1e-4 * (1.0 + fd.abs()),
                    "{o} point {k} ({y}): psi {psi} vs fd {fd}"
                );
            }
        }
    }

    /// By hand: the mean's ψ is the deviation from the mean; CVaR_0.5 of (−2, −1, 1, 3) has
    /// q = −1 and value −1.5, so ψ(x) = 2·min(x + 1, 0) + 0.5 = (−1.5, 0.5, 0.5, 0.5).
    #[test]
    fn hand_worked_sensitivities() {
        let s: Vec<Sample> = [-2.0, -1.0, 1.0, 3.0].map(Sample::reward).to_vec();
        assert_eq!(
            Objective::MEAN.sensitivities(&s).unwrap(),
            vec![-2.25, -1.25, 0.75, 2.75]
        );
        // α·m = 2: q = x₍₂₎ = −1, CVaR = −1.5; ψ(x) = min(x+1, 0)/0.5 − (−1.5 + 1).
        let psi = Objective::cvar(0.5).unwrap().sensitivities(&s).unwrap();
        assert_eq!(psi, vec![-1.5, 0.5, 0.5, 0.5]);
        // Identity CPT about 0 is the mean: its ψ is the mean's.
        let id: Objective = Measure::Cpt {
            params: CptParams::IDENTITY,
            reference: Reference::Fixed { value: 0.0 },
        }
        .try_into()
        .unwrap();
        let psi = id.sensitivities(&s).unwrap();
        for (a, b) in psi.iter().zip([-2.25, -1.25, 0.75, 2.75]) {
            assert!((a - b).abs() < 1e-12, "{psi:?}");
        }
    }

    /// The paper's CPT weights the extremes: with TK92's inverse-S weighting the best and the
    /// worst of 32 outcomes move the value more per unit of utility than the middle ones do.
    #[test]
    fn cpt_sensitivity_is_steepest_in_the_tails() {
        let s: Vec<Sample> = (0..32)
            .map(|i| Sample {
                reward: i as f64 / 31.0 - 0.5,
                progress_frac: 0.0,
                reference: None,
            })
            .collect();
        let o: Objective = Measure::Cpt {
            params: CptParams {
                utility: Utility::Identity,
                ..CptParams::default()
            },
            reference: Reference::Fixed { value: 0.0 },
        }
        .try_into()
        .unwrap();
        let psi = o.sensitivities(&s).unwrap();
        let step = |i: usize| psi[i + 1] - psi[i];
        assert!(
            step(30) > 1.5 * step(23),
            "top {} vs middle {}",
            step(30),
            step(23)
        );
        assert!(
            step(0) > 1.5 * step(8),
            "bottom {} vs middle {}",
            step(0),
            step(8)
        );
    }

    #[test]
    fn bad_samples_are_refused() {
        assert!(Objective::MEAN.sensitivities(&[]).is_err());
        assert!(
            Objective::paper_cpt()
                .sensitivities(&[Sample::reward(f64::NAN)])
                .is_err()
        );
    }
}
