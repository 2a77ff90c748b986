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
        let mut xs: Vec<f64> = samples.iter().map(|s| s.reward).collect();
        check_samples(&xs)?;
        match *self.measure() {
            Measure::Mean => {
                let mean = measures::mean(&xs)?;
                Ok(xs.iter().map(|x| x - mean).collect())
            }
            Measure::Cvar { alpha } => cvar(&xs, alpha),
            Measure::ExpUtility { beta } => Ok(exp_utility(&xs, beta)),
            Measure::Cpt { params, reference } => {
                for (x, r) in xs.iter_mut().zip(reference.points(samples)?) {
                    *x -= r;
                }
                Ok(cpt(&params, &xs))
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
            || !(total > 0.0)
        {
            return Err(RiskError::Param(format!(
                "weights must be {} finite non-negative numbers with a positive sum",
                xs.len()
            )));
        }
        let w: Vec<f64> = weights.iter().map(|v| v / total).collect();
        Ok(match *self.measure() {
            Measure::Mean => xs.iter().zip(&w).map(|(x, w)| x * w).sum(),
            Measure::ExpUtility { beta } if beta == 0.0 => {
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

/// `ψ(x) = min(x − q, 0)/α − (CVaR − q)` with `q` the α-quantile the estimator's tail ends in
/// (the order statistic holding the fractional atom; the lower one when `α·m` is whole, where
/// the estimator has a kink and this is its one-sided derivative from below).
fn cvar(xs: &[f64], alpha: f64) -> Result<Vec<f64>, RiskError> {
    let mut sorted = xs.to_vec();
    sorted.sort_unstable_by(f64::total_cmp);
    let value = measures::cvar_sorted(&sorted, alpha)?;
    let k = alpha * sorted.len() as f64;
    let q = sorted[(k.ceil() as usize).clamp(1, sorted.len()) - 1];
    Ok(xs
        .iter()
        .map(|&x| (x - q).min(0.0) / alpha - (value - q))
        .collect())
}

/// `ψ(x) = (e^{βx}/E e^{βX} − 1)/β`, the mean's `x − E X` at `β = 0`; shifted like the measure.
fn exp_utility(xs: &[f64], beta: f64) -> Vec<f64> {
    let mean = xs.iter().sum::<f64>() / xs.len() as f64;
    if beta == 0.0 {
        return xs.iter().map(|x| x - mean).collect();
    }
    let shift = xs
        .iter()
        .map(|x| beta * x)
        .fold(f64::NEG_INFINITY, f64::max);
    let e: Vec<f64> = xs.iter().map(|x| (beta * x - shift).exp()).collect();
    let m = e.iter().sum::<f64>() / e.len() as f64;
    e.iter().map(|v| (v / m - 1.0) / beta).collect()
}

/// CPT of outcomes already measured from their references: gains' part minus losses' part.
fn cpt(params: &CptParams, ys: &[f64]) -> Vec<f64> {
    let gains: Vec<f64> = ys.iter().map(|&y| params.utility.gain(y)).collect();
    let losses: Vec<f64> = ys.iter().map(|&y| params.utility.loss(y)).collect();
    let plus = layer_cake(&gains, |p| params.gains.slope(p));
    let minus = layer_cake(&losses, |p| params.losses.slope(p));
    plus.iter().zip(minus).map(|(g, l)| g - l).collect()
}

/// The influence on `∫₀^∞ w(P(U > z)) dz` of each non-negative utility `uᵢ`.
///
/// Sorted descending, `u₍₁₎ ≥ … ≥ u₍ₘ₎`, the integral is a stack of layers: between `u₍ₖ₊₁₎`
/// and `u₍ₖ₎` (width `hₖ`, `u₍ₘ₊₁₎ = 0`) the survival is `k/m`. Moving mass ε onto sample `i`
/// changes layer `k`'s survival by `ε·(1{rank(i) ≤ k} − k/m)`, so
/// `ψᵢ = Σₖ hₖ·w'(k/m)·(1{rank(i) ≤ k} − k/m)`. The layer at survival 1 (every sample above it)
/// changes for no one and is left out — where `w'(1)` is infinite.
fn layer_cake(us: &[f64], slope: impl Fn(f64) -> f64) -> Vec<f64> {
    let m = us.len();
    let mut order: Vec<usize> = (0..m).collect();
    order.sort_unstable_by(|&a, &b| us[b].total_cmp(&us[a]));
    // layer[k-1] = hₖ·w'(k/m) for k < m; 0 for the last layer and for empty ones.
    let layer: Vec<f64> = (1..=m)
        .map(|k| {
            let next = if k < m { us[order[k]] } else { 0.0 };
            let h = us[order[k - 1]] - next;
            if k == m || h == 0.0 {
                0.0
            } else {
                h * slope(k as f64 / m as f64)
            }
        })
        .collect();
    let shared: f64 = layer
        .iter()
        .enumerate()
        .map(|(k, l)| l * (k + 1) as f64 / m as f64)
        .sum();
    // Suffix sums: the sample of rank r is inside every layer k ≥ r.
    let mut psi = vec![0.0; m];
    let mut inside = 0.0;
    for (rank, &i) in order.iter().enumerate().rev() {
        inside += layer[rank];
        psi[i] = inside - shared;
    }
    psi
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
