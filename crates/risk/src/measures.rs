//! The other risk measures of a sample of full-episode rewards: mean, quantiles/VaR, CVaR and
//! the exponential utility. All take the samples as given (any order) and refuse empty or
//! non-finite input.

use super::RiskError;
use super::cpt::check_samples;

/// The sample mean (the paper's AVG objective).
pub fn mean(samples: &[f64]) -> Result<f64, RiskError> {
    check_samples(samples)?;
    Ok(samples.iter().sum::<f64>() / samples.len() as f64)
}

/// Sample variance with Bessel's correction (0 for one sample).
pub fn variance(samples: &[f64]) -> Result<f64, RiskError> {
    let m = mean(samples)?;
    let n = samples.len();
    if n < 2 {
        return Ok(0.0);
    }
    Ok(samples.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (n - 1) as f64)
}

/// The `p`-quantile of sorted samples by linear interpolation between order statistics
/// (Hyndman & Fan's type 7, numpy's and R's default): with `h = (m − 1)·p`,
/// `q = x₍⌊h⌋₎ + (h − ⌊h⌋)·(x₍⌊h⌋+1₎ − x₍⌊h⌋₎)` (0-based).
pub fn quantile_sorted(sorted: &[f64], p: f64) -> Result<f64, RiskError> {
    check_samples(sorted)?;
    if !(0.0..=1.0).contains(&p) {
        return Err(RiskError::Param(format!(
            "quantile level must be in [0, 1], got {p}"
        )));
    }
    let h = (sorted.len() - 1) as f64 * p;
    let lo = h.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    Ok(sorted[lo] + (h - lo as f64) * (sorted[hi] - sorted[lo]))
}

/// The `p`-quantile of unsorted samples (see [`quantile_sorted`]).
pub fn quantile(samples: &[f64], p: f64) -> Result<f64, RiskError> {
    let mut s = samples.to_vec();
    s.sort_unstable_by(f64::total_cmp);
    quantile_sorted(&s, p)
}

/// CVaR_α of sorted samples: the mean of the lowest α-fraction of the empirical distribution,
/// counting the atom at the α-quantile fractionally, so the value is continuous in α:
/// with `k = α·m`, `CVaR = (Σ_{i<⌊k⌋} x₍ᵢ₎ + (k − ⌊k⌋)·x₍⌊k⌋₎) / k`. CVaR₁ is the mean.
pub fn cvar_sorted(sorted: &[f64], alpha: f64) -> Result<f64, RiskError> {
    check_samples(sorted)?;
    if !(alpha > 0.0 && alpha <= 1.0) {
        return Err(RiskError::Param(format!(
            "CVaR alpha must be in (0, 1], got {alpha}"
        )));
    }
    let k = alpha * sorted.len() as f64;
    let whole = (k.floor() as usize).min(sorted.len());
    let mut sum: f64 = sorted[..whole].iter().sum();
    let frac = k - whole as f64;
    if frac > 0.0 && whole < sorted.len() {
        sum += frac * sorted[whole];
    }
    Ok(sum / k)
}

/// CVaR_α of unsorted samples (see [`cvar_sorted`]).
pub fn cvar(samples: &[f64], alpha: f64) -> Result<f64, RiskError> {
    let mut s = samples.to_vec();
    s.sort_unstable_by(f64::total_cmp);
    cvar_sorted(&s, alpha)
}

/// Exponential utility `(1/β)·log E[exp(β·Z)]` (paper §2): risk-averse for β < 0, risk-seeking
/// for β > 0, the mean in the limit β → 0 (returned exactly at β = 0). Computed with the
/// log-sum-exp shift, so large |β·Z| does not overflow.
pub fn exponential_utility(samples: &[f64], beta: f64) -> Result<f64, RiskError> {
    check_samples(samples)?;
    if !beta.is_finite() {
        return Err(RiskError::Param(format!(
            "exponential utility beta must be finite, got {beta}"
        )));
    }
    if beta == 0.0 {
        return mean(samples);
    }
    let shift = samples
        .iter()
        .map(|x| beta * x)
        .fold(f64::NEG_INFINITY, f64::max);
    let sum: f64 = samples.iter().map(|x| (beta * x - shift).exp()).sum();
    Ok((shift + (sum / samples.len() as f64).ln()) / beta)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn cvar_of_hand_worked_vectors() {
        let xs = [3.0, -1.0, 4.0, 1.0, -5.0, 9.0, 2.0, 6.0];
        // Sorted: −5 −1 1 2 3 4 6 9.
        assert_eq!(cvar(&xs, 0.25).unwrap(), -3.0); // k = 2: (−5 − 1)/2
        assert_eq!(cvar(&xs, 0.5).unwrap(), -0.75); // k = 4: (−5 − 1 + 1 + 2)/4
        // k = 3.2: (−5 − 1 + 1 + 0.2·2)/3.2
        assert!((cvar(&xs, 0.4).unwrap() - (-4.6 / 3.2)).abs() < 1e-15);
        // k = 0.8 < 1: only the worst outcome, fractionally: −5.
        assert_eq!(cvar(&xs, 0.1).unwrap(), -5.0);
        assert_eq!(cvar(&xs, 1.0).unwrap(), mean(&xs).unwrap());
        assert!(cvar(&xs, 0.0).is_err() && cvar(&xs, 1.5).is_err());
    }

    #[test]
    fn quantiles_interpolate_like_numpy() {
        let xs = [1.0, 2.0, 3.0, 4.0, 10.0];
        // numpy.quantile(xs, [0, 0.01, 0.25, 0.5, 0.9, 1]) = 1, 1.04, 2, 3, 7.6, 10.
        for (p, q) in [
            (0.0, 1.0),
            (0.01, 1.04),
            (0.25, 2.0),
            (0.5, 3.0),
            (0.9, 7.6),
            (1.0, 10.0),
        ] {
            assert!((quantile(&xs, p).unwrap() - q).abs() < 1e-12, "p {p}");
        }
    }

    #[test]
    fn exponential_utility_matches_closed_forms_and_does_not_overflow() {
        // Two outcomes 0 and 1 with β = ln 3: (1/β)·ln((1 + 3)/2) = ln 2 / ln 3.
        let b = 3f64.ln();
        assert!((exponential_utility(&[0.0, 1.0], b).unwrap() - 2f64.ln() / b).abs() < 1e-15);
        // Huge β·Z: the naive exp overflows; log-sum-exp gives max + ln(1/2)/β.
        let v = exponential_utility(&[1000.0, 0.0], 10.0).unwrap();
        assert!((v - (1000.0 + (0.5f64).ln() / 10.0)).abs() < 1e-9, "{v}");
        assert_eq!(exponential_utility(&[1.0, 3.0], 0.0).unwrap(), 2.0);
    }

    proptest! {
        #[test]
        fn cvar_lies_between_the_minimum_and_the_mean(xs in proptest::collection::vec(-100f64..100.0, 1..100), alpha in 0.001f64..1.0) {
            let c = cvar(&xs, alpha).unwrap();
            let min = xs.iter().cloned().fold(f64::INFINITY, f64::min);
            prop_assert!(c >= min - 1e-9 && c <= mean(&xs).unwrap() + 1e-9);
        }

        #[test]
        fn cvar_is_continuous_and_monotone_in_alpha(xs in proptest::collection::vec(-100f64..100.0, 2..50), alpha in 0.01f64..0.99) {
            let (a, b) = (cvar(&xs, alpha).unwrap(), cvar(&xs, alpha + 1e-9).unwrap());
            prop_assert!((a - b).abs() < 1e-4);
            prop_assert!(cvar(&xs, alpha + 0.01).unwrap() >= a - 1e-9);
        }

        /// Translation equivariance: shifting every outcome shifts each measure by the same amount.
        #[test]
        fn measures_are_translation_equivariant(xs in proptest::collection::vec(-100f64..100.0, 1..60), c in -50f64..50.0, alpha in 0.05f64..1.0, beta in -2f64..2.0) {
            let ys: Vec<f64> = xs.iter().map(|x| x + c).collect();
            prop_assert!((mean(&ys).unwrap() - mean(&xs).unwrap() - c).abs() < 1e-9);
            prop_assert!((cvar(&ys, alpha).unwrap() - cvar(&xs, alpha).unwrap() - c).abs() < 1e-9);
            prop_assert!((quantile(&ys, alpha).unwrap() - quantile(&xs, alpha).unwrap() - c).abs() < 1e-9);
            prop_assert!((exponential_utility(&ys, beta).unwrap() - exponential_utility(&xs, beta).unwrap() - c).abs() < 1e-7);
        }

        /// Risk aversion: with β < 0 the certainty equivalent is below the mean (Jensen).
        #[test]
        fn negative_beta_is_risk_averse(xs in proptest::collection::vec(-10f64..10.0, 2..40), beta in -3f64..-0.01) {
            prop_assert!(exponential_utility(&xs, beta).unwrap() <= mean(&xs).unwrap() + 1e-9);
        }
    }
}
