//! Between-run spread: a statistic measured once per training seed, summarised across seeds
//! with Student's t interval. The bootstrap intervals of [`crate::stats`] cover the test
//! episodes of one trained model; this covers the training itself (a seed is one draw of the
//! whole Stage 2 run), which is what a claim about the method needs.

use serde::{Deserialize, Serialize};

use super::RiskError;
use super::measures::{mean, variance};
use super::stats::Ci;

/// One statistic across seeds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Spread {
    /// One value per seed, in the seeds' order.
    pub values: Vec<f64>,
    pub mean: f64,
    /// Sample standard deviation across seeds (0 for one seed).
    pub sd: f64,
    /// The 95 % t interval of the mean across seeds; none for a single seed.
    pub ci: Option<Ci>,
}

/// Student's t quantile `t_{0.975, df}`.
///
/// Exact to the published table's four decimals for 1–30 degrees of freedom; beyond, the
/// Cornish–Fisher expansion in `1/df` from the normal quantile (error < 1e-4 from 31 on).
pub fn t_975(df: usize) -> f64 {
    const TABLE: [f64; 30] = [
        12.7062, 4.3027, 3.1824, 2.7764, 2.5706, 2.4469, 2.3646, 2.3060, 2.2622, 2.2281, 2.2010,
        2.1788, 2.1604, 2.1448, 2.1314, 2.1199, 2.1098, 2.1009, 2.0930, 2.0860, 2.0796, 2.0739,
        2.0687, 2.0639, 2.0595, 2.0555, 2.0518, 2.0484, 2.0452, 2.0423,
    ];
    if (1..=30).contains(&df) {
        return TABLE[df - 1];
    }
    let z: f64 = 1.959_963_984_540_054;
    let n = df.max(1) as f64;
    let (z3, z5, z7) = (z.powi(3), z.powi(5), z.powi(7));
    z + (z3 + z) / (4.0 * n)
        + (5.0 * z5 + 16.0 * z3 + 3.0 * z) / (96.0 * n * n)
        + (3.0 * z7 + 19.0 * z5 + 17.0 * z3 - 15.0 * z) / (384.0 * n * n * n)
}

/// The spread of `values` (one per seed).
pub fn spread(values: &[f64]) -> Result<Spread, RiskError> {
    let m = mean(values)?;
    let n = values.len();
    let (sd, ci) = if n < 2 {
        (0.0, None)
    } else {
        let sd = variance(values)?.sqrt();
        let half = t_975(n - 1) * sd / (n as f64).sqrt();
        (
            sd,
            Some(Ci {
                lo: m - half,
                hi: m + half,
            }),
        )
    };
    Ok(Spread {
        values: values.to_vec(),
        mean: m,
        sd,
        ci,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Published values of t_{0.975} (any statistics table) beyond the built-in table.
    #[test]
    fn t_quantiles_match_the_published_table() {
        for (df, want) in [
            (4, 2.7764),
            (9, 2.2622),
            (40, 2.0211),
            (60, 2.0003),
            (120, 1.9799),
        ] {
            assert!((t_975(df) - want).abs() < 1e-4, "df {df}: {}", t_975(df));
        }
        assert!((t_975(1_000_000) - 1.959_964).abs() < 1e-5);
    }

    /// Five seeds worked by hand: mean 3, sd √2.5, half-width 2.7764·√2.5/√5.
    #[test]
    fn spread_of_a_hand_worked_set() {
        let s = spread(&[1.0, 2.0, 3.0, 4.0, 5.0]).unwrap();
        assert_eq!(s.mean, 3.0);
        assert!((s.sd - 2.5f64.sqrt()).abs() < 1e-12);
        let half = 2.7764 * (2.5f64 / 5.0).sqrt();
        let ci = s.ci.unwrap();
        assert!((ci.lo - (3.0 - half)).abs() < 1e-9 && (ci.hi - (3.0 + half)).abs() < 1e-9);
        let one = spread(&[0.25]).unwrap();
        assert_eq!((one.mean, one.sd, one.ci), (0.25, 0.0, None));
        assert!(spread(&[]).is_err());
    }
}
