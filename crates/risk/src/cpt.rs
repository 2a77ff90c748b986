//! Cumulative prospect theory: utility, probability weighting and the sorted-sample CPT-value
//! estimator of Prashanth et al. (2016), the paper's Algorithm 1.

use serde::{Deserialize, Serialize};

use super::RiskError;

/// The utility `u = (u⁺, u⁻)` of outcomes measured from the reference point. Both parts are
/// non-negative: `u⁺` values gains, `u⁻` the size of losses, and the CPT value is `C⁺ − C⁻`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Utility {
    /// `u⁺(x) = x^α` for gains, `u⁻(x) = λ·(−x)^β` for losses (Tversky & Kahneman 1992:
    /// α = β = 0.88, λ = 2.25 — losses loom larger than gains).
    Power { alpha: f64, beta: f64, lambda: f64 },
    /// `u⁺(x) = max(x, 0)`, `u⁻(x) = max(−x, 0)`: with identity weights the CPT value is the mean.
    Identity,
}

impl Utility {
    /// Tversky & Kahneman (1992)'s median estimates.
    pub const TK92: Utility = Utility::Power {
        alpha: 0.88,
        beta: 0.88,
        lambda: 2.25,
    };

    fn validate(&self) -> Result<(), RiskError> {
        if let Utility::Power {
            alpha,
            beta,
            lambda,
        } = *self
        {
            for (name, v) in [("utility.alpha", alpha), ("utility.beta", beta)] {
                if !(v.is_finite() && v > 0.0 && v <= 2.0) {
                    return Err(RiskError::Param(format!(
                        "{name} must be in (0, 2], got {v}"
                    )));
                }
            }
            if !(lambda.is_finite() && lambda > 0.0 && lambda <= 100.0) {
                return Err(RiskError::Param(format!(
                    "utility.lambda must be in (0, 100], got {lambda}"
                )));
            }
        }
        Ok(())
    }

    /// `u⁺(x)`.
    pub fn gain(&self, x: f64) -> f64 {
        if x <= 0.0 {
            return 0.0;
        }
        match *self {
            Utility::Power { alpha, .. } => x.powf(alpha),
            Utility::Identity => x,
        }
    }

    /// `u⁻(x)` (non-negative).
    pub fn loss(&self, x: f64) -> f64 {
        if x >= 0.0 {
            return 0.0;
        }
        match *self {
            Utility::Power { beta, lambda, .. } => lambda * (-x).powf(beta),
            Utility::Identity => -x,
        }
    }
}

/// A probability weighting function `w: [0, 1] → [0, 1]`, `w(0) = 0`, `w(1) = 1`, increasing.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Weighting {
    /// Tversky & Kahneman (1992): `p^η / (p^η + (1−p)^η)^{1/η}`; inverse-S for η < 1 (rare
    /// outcomes over-weighted). Monotone only for η above about 0.279.
    TverskyKahneman {
        eta: f64,
    },
    /// Prelec (1998): `exp(−(−ln p)^η)`, monotone for every η > 0.
    Prelec {
        eta: f64,
    },
    Identity,
}

/// Below this η the Tversky–Kahneman weighting is not monotone (its derivative changes sign
/// near p = 0 once η < 0.2791; the margin keeps rounding away from the edge).
pub const TK_MIN_ETA: f64 = 0.28;

impl Weighting {
    /// Tversky & Kahneman (1992)'s estimates: γ = 0.61 for gains, δ = 0.69 for losses.
    pub const TK92_GAINS: Weighting = Weighting::TverskyKahneman { eta: 0.61 };
    pub const TK92_LOSSES: Weighting = Weighting::TverskyKahneman { eta: 0.69 };

    fn validate(&self, name: &str) -> Result<(), RiskError> {
        match *self {
            Weighting::TverskyKahneman { eta }
                if !(eta.is_finite() && (TK_MIN_ETA..=2.0).contains(&eta)) =>
            {
                Err(RiskError::Param(format!(
                    "{name}: Tversky-Kahneman eta must be in [{TK_MIN_ETA}, 2] for the weighting to be monotone, got {eta}"
                )))
            }
            Weighting::Prelec { eta } if !(eta.is_finite() && eta > 0.0 && eta <= 5.0) => Err(
                RiskError::Param(format!("{name}: Prelec eta must be in (0, 5], got {eta}")),
            ),
            _ => Ok(()),
        }
    }

    /// `w(p)` for `p ∈ [0, 1]` (clamped).
    pub fn weight(&self, p: f64) -> f64 {
        let p = p.clamp(0.0, 1.0);
        if p == 0.0 || p == 1.0 {
            return p;
        }
        match *self {
            Weighting::TverskyKahneman { eta } => {
                let a = p.powf(eta);
                a / (a + (1.0 - p).powf(eta)).powf(1.0 / eta)
            }
            Weighting::Prelec { eta } => (-(-p.ln()).powf(eta)).exp(),
            Weighting::Identity => p,
        }
    }

    /// `w'(p)` for `p ∈ (0, 1)`: the weight an outcome's probability mass gets at decumulative
    /// level `p`, which the CPT policy gradient needs. Both parametric families are infinitely
    /// steep at 0 and 1 (for η < 1); callers use it inside the open interval only.
    pub fn slope(&self, p: f64) -> f64 {
        match *self {
            // ln w = η ln p − (1/η) ln D with D = p^η + (1−p)^η, so
            // w' = w·(η/p − (p^{η−1} − (1−p)^{η−1})/D).
            Weighting::TverskyKahneman { eta } => {
                let d = p.powf(eta) + (1.0 - p).powf(eta);
                let dd = p.powf(eta - 1.0) - (1.0 - p).powf(eta - 1.0);
                self.weight(p) * (eta / p - dd / d)
            }
            // w' = w·η·(−ln p)^{η−1}/p.
            Weighting::Prelec { eta } => self.weight(p) * eta * (-p.ln()).powf(eta - 1.0) / p,
            Weighting::Identity => 1.0,
        }
    }
}

/// The CPT functional's parameters: utility and the two weighting functions.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CptParams {
    pub utility: Utility,
    /// `w⁺`, applied to the decumulative probabilities of gains.
    pub gains: Weighting,
    /// `w⁻`, applied to the cumulative probabilities of losses.
    pub losses: Weighting,
}

impl Default for CptParams {
    /// Tversky & Kahneman (1992) throughout.
    fn default() -> Self {
        Self {
            utility: Utility::TK92,
            gains: Weighting::TK92_GAINS,
            losses: Weighting::TK92_LOSSES,
        }
    }
}

impl CptParams {
    /// Identity utility and weights: the CPT value is then the sample mean.
    pub const IDENTITY: CptParams = CptParams {
        utility: Utility::Identity,
        gains: Weighting::Identity,
        losses: Weighting::Identity,
    };

    pub fn validate(&self) -> Result<(), RiskError> {
        self.utility.validate()?;
        self.gains.validate("gains")?;
        self.losses.validate("losses")
    }

    /// Algorithm 1 on outcomes already measured from their reference points (`x_i − ref_i`).
    /// Sorts `outcomes` in place (the one `O(m log m)` step; the rest is linear):
    ///
    /// `C⁺ = Σᵢ u⁺(X₍ᵢ₎)·(w⁺((m+1−i)/m) − w⁺((m−i)/m))`,
    /// `C⁻ = Σᵢ u⁻(X₍ᵢ₎)·(w⁻(i/m) − w⁻((i−1)/m))`, value `C⁺ − C⁻`.
    pub fn value_of_sorted_in_place(&self, outcomes: &mut [f64]) -> Result<f64, RiskError> {
        check_samples(outcomes)?;
        outcomes.sort_unstable_by(f64::total_cmp);
        let m = outcomes.len() as f64;
        // The decision weights telescope: consecutive order statistics share an end point, so
        // each weight is evaluated once, walking losses up from the bottom and gains down from
        // the top (one weighting call per sample instead of two).
        let (mut losses, mut w_prev) = (0.0, 0.0);
        for (k, &x) in outcomes.iter().enumerate().take_while(|(_, x)| **x < 0.0) {
            let w = self.losses.weight((k + 1) as f64 / m);
            losses += self.utility.loss(x) * (w - w_prev);
            w_prev = w;
        }
        let (mut gains, mut w_prev) = (0.0, 0.0);
        for (k, &x) in outcomes
            .iter()
            .rev()
            .enumerate()
            .take_while(|(_, x)| **x > 0.0)
        {
            let w = self.gains.weight((k + 1) as f64 / m);
            gains += self.utility.gain(x) * (w - w_prev);
            w_prev = w;
        }
        Ok(gains - losses)
    }
}

/// Refuses empty or non-finite samples: every estimator here needs at least one finite number.
pub(super) fn check_samples(samples: &[f64]) -> Result<(), RiskError> {
    if samples.is_empty() {
        return Err(RiskError::Empty);
    }
    if let Some(i) = samples.iter().position(|x| !x.is_finite()) {
        return Err(RiskError::NotFinite {
            index: i,
            value: samples[i],
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn cpt(params: &CptParams, xs: &[f64]) -> f64 {
        params.value_of_sorted_in_place(&mut xs.to_vec()).unwrap()
    }

    /// Tversky & Kahneman (1992), equiprobable two-outcome lotteries with their parameters.
    /// (100, ½; 0, ½): only the gain counts, with decision weight w⁺(½) = 0.4206...:
    /// 100^0.88 · w⁺(½) = 24.2053 (worked by hand from TK92's parameters).
    #[test]
    fn tk92_gain_lottery() {
        let v = cpt(&CptParams::default(), &[100.0, 0.0]);
        assert!((v - 24.2053).abs() < 5e-4, "{v}");
    }

    /// (100, ½; −100, ½) ≈ −34.5743: 100^0.88·(w⁺(½) − 2.25·w⁻(½)).
    #[test]
    fn tk92_mixed_lottery() {
        let v = cpt(&CptParams::default(), &[100.0, -100.0]);
        assert!((v + 34.5743).abs() < 5e-4, "{v}");
    }

    /// Derived by hand: (−100, ½; 0, ½) = −2.25 · 100^0.88 · w⁻(½), with
    /// w⁻(½) = 0.5^0.69 / (2·0.5^0.69)^{1/0.69} = 0.45400...; value −58.7796.
    #[test]
    fn tk92_loss_lottery() {
        let w = 0.5f64.powf(0.69) / (2.0 * 0.5f64.powf(0.69)).powf(1.0 / 0.69);
        let expected = -2.25 * 100f64.powf(0.88) * w;
        let v = cpt(&CptParams::default(), &[-100.0, 0.0]);
        assert!(
            (v - expected).abs() < 1e-9 && (v + 58.7796).abs() < 5e-4,
            "{v} vs {expected}"
        );
    }

    /// A three-outcome lottery (−10, ⅓; 5, ⅓; 20, ⅓) by hand from the rank-dependent weights:
    /// gains: 20 gets w⁺(⅓), 5 gets w⁺(⅔) − w⁺(⅓); the loss −10 gets w⁻(⅓).
    #[test]
    fn three_outcome_lottery_by_rank_dependent_weights() {
        let p = CptParams::default();
        let (wp, wm) = (|q: f64| p.gains.weight(q), |q: f64| p.losses.weight(q));
        let expected = 20f64.powf(0.88) * wp(1.0 / 3.0)
            + 5f64.powf(0.88) * (wp(2.0 / 3.0) - wp(1.0 / 3.0))
            - 2.25 * 10f64.powf(0.88) * wm(1.0 / 3.0);
        let v = cpt(&p, &[5.0, -10.0, 20.0]);
        assert!((v - expected).abs() < 1e-12, "{v} vs {expected}");
    }

    #[test]
    fn weighting_functions_fix_the_ends_and_overweight_rare_events() {
        for w in [
            Weighting::TK92_GAINS,
            Weighting::TK92_LOSSES,
            Weighting::Prelec { eta: 0.65 },
        ] {
            assert_eq!(w.weight(0.0), 0.0);
            assert_eq!(w.weight(1.0), 1.0);
            assert!(w.weight(0.01) > 0.01, "rare gains over-weighted");
            assert!(w.weight(0.99) < 0.99, "near-certain under-weighted");
        }
        // Prelec's fixed point is 1/e for every η.
        let w = Weighting::Prelec { eta: 0.5 };
        assert!((w.weight((-1.0f64).exp()) - (-1.0f64).exp()).abs() < 1e-15);
    }

    /// The slope against a central difference of the weighting itself, across the interval.
    #[test]
    fn weighting_slopes_match_central_differences() {
        for w in [
            Weighting::TK92_GAINS,
            Weighting::TK92_LOSSES,
            Weighting::TverskyKahneman { eta: 1.4 },
            Weighting::Prelec { eta: 0.65 },
            Weighting::Prelec { eta: 2.0 },
            Weighting::Identity,
        ] {
            for k in 1..100 {
                let p = k as f64 / 100.0;
                let h = 1e-6;
                let fd = (w.weight(p + h) - w.weight(p - h)) / (2.0 * h);
                let s = w.slope(p);
                assert!(
                    (s - fd).abs() < 1e-6 * (1.0 + fd.abs()),
                    "{w:?} at {p}: {s} vs {fd}"
                );
            }
        }
    }

    #[test]
    fn non_monotone_weightings_are_refused_by_name() {
        let p = CptParams {
            gains: Weighting::TverskyKahneman { eta: 0.2 },
            ..CptParams::default()
        };
        let e = p.validate().unwrap_err().to_string();
        assert!(e.contains("gains") && e.contains("monotone"), "{e}");
        // And the threshold is real: at η = 0.2 the weighting does decrease somewhere.
        let w = Weighting::TverskyKahneman { eta: 0.2 };
        assert!((1..1000).any(|k| w.weight(k as f64 / 1000.0) < w.weight((k - 1) as f64 / 1000.0)));
        assert!(
            CptParams {
                losses: Weighting::Prelec { eta: 0.0 },
                ..CptParams::default()
            }
            .validate()
            .is_err()
        );
        assert!(
            CptParams {
                utility: Utility::Power {
                    alpha: 0.88,
                    beta: 0.88,
                    lambda: -1.0
                },
                ..CptParams::default()
            }
            .validate()
            .is_err()
        );
    }

    #[test]
    fn empty_and_non_finite_samples_are_errors() {
        let p = CptParams::default();
        assert!(matches!(
            p.value_of_sorted_in_place(&mut []),
            Err(RiskError::Empty)
        ));
        assert!(matches!(
            p.value_of_sorted_in_place(&mut [1.0, f64::NAN]),
            Err(RiskError::NotFinite { index: 1, .. })
        ));
    }

    proptest! {
        #[test]
        fn identity_cpt_is_the_sample_mean(xs in proptest::collection::vec(-1e3f64..1e3, 1..200)) {
            let mean = xs.iter().sum::<f64>() / xs.len() as f64;
            prop_assert!((cpt(&CptParams::IDENTITY, &xs) - mean).abs() < 1e-9 * (1.0 + mean.abs()));
        }

        #[test]
        fn cpt_of_all_zero_outcomes_is_zero(n in 1usize..100) {
            prop_assert_eq!(cpt(&CptParams::default(), &vec![0.0; n]), 0.0);
        }

        /// Raising any outcome never lowers the CPT value (weights are non-negative and the
        /// utility increasing); raising all of them strictly raises it.
        #[test]
        fn cpt_is_monotone_in_outcomes(xs in proptest::collection::vec(-10f64..10.0, 1..60), k in 0usize..60, bump in 0.0f64..5.0) {
            let p = CptParams::default();
            let mut ys = xs.clone();
            let k = k % xs.len();
            ys[k] += bump;
            prop_assert!(cpt(&p, &ys) >= cpt(&p, &xs) - 1e-12);
            let shifted: Vec<f64> = xs.iter().map(|x| x + 1.0).collect();
            prop_assert!(cpt(&p, &shifted) > cpt(&p, &xs));
        }

        #[test]
        fn tk_weighting_is_monotone_above_the_threshold(eta in TK_MIN_ETA..2.0) {
            let w = Weighting::TverskyKahneman { eta };
            let mut prev = 0.0;
            for k in 1..=2000 {
                let v = w.weight(k as f64 / 2000.0);
                prop_assert!(v >= prev - 1e-12, "eta {eta} at p {}", k as f64 / 2000.0);
                prev = v;
            }
        }

        /// The estimator does not depend on the order of the samples.
        #[test]
        fn cpt_is_permutation_invariant(mut xs in proptest::collection::vec(-10f64..10.0, 1..50)) {
            let a = cpt(&CptParams::default(), &xs);
            xs.reverse();
            prop_assert_eq!(a, cpt(&CptParams::default(), &xs));
        }
    }
}
