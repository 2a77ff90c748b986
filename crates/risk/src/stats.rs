//! Statistics of a reward distribution: the paper's Table 1 (mean ± SE, median, 0.01-quantile of
//! reward) and Table 2 (progress, time, velocity, success), the score of the same samples under
//! every objective, histograms, bootstrap confidence intervals and paired comparisons of two
//! models evaluated on the same seeds.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::RiskError;
use super::cpt::check_samples;
use super::measures::{cvar_sorted, mean, quantile_sorted, variance};
use super::objective::{Objective, Sample};

/// One episode's numbers, as the statistics need them.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Episode {
    pub reward: f64,
    pub progress_m: f64,
    pub time_s: f64,
    pub velocity_mps: f64,
    pub success: bool,
}

/// A mean with its standard error `s/√n`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MeanSe {
    pub mean: f64,
    pub se: f64,
}

impl MeanSe {
    pub fn of(values: &[f64]) -> Result<Self, RiskError> {
        Ok(Self {
            mean: mean(values)?,
            se: (variance(values)? / values.len() as f64).sqrt(),
        })
    }
}

/// A confidence interval.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Ci {
    pub lo: f64,
    pub hi: f64,
}

/// Paper Table 1: full-episode reward.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RewardTable {
    pub episodes: usize,
    pub mean: MeanSe,
    pub median: f64,
    pub q01: f64,
    /// Bootstrap 95 % intervals of the median and the 0.01-quantile.
    pub median_ci: Ci,
    pub q01_ci: Ci,
}

/// Paper Table 2: behaviour.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct BehaviourTable {
    pub progress_m: MeanSe,
    pub time_s: MeanSe,
    pub velocity_mps: MeanSe,
    /// Fraction of episodes that reached the goal without a collision.
    pub success: f64,
}

/// The same samples scored under every objective.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Scores {
    pub mean: f64,
    pub cvar_05: f64,
    pub cvar_25: f64,
    /// The paper's CPT objective (TK92 parameters, dynamic reference point).
    pub cpt: f64,
}

/// Everything Tables 1–2 report, plus the scores.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub rewards: RewardTable,
    pub behaviour: BehaviourTable,
    pub scores: Scores,
}

/// Bootstrap settings: resamples, interval level and the seed of the resampling.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Bootstrap {
    pub resamples: usize,
    pub level: f64,
    pub seed: u64,
}

impl Default for Bootstrap {
    /// 2,000 resamples at 95 %: percentile intervals settle to about ±0.5 % of their width.
    fn default() -> Self {
        Self {
            resamples: 2000,
            level: 0.95,
            seed: 0,
        }
    }
}

impl Bootstrap {
    fn validate(&self) -> Result<(), RiskError> {
        if !((10..=100_000).contains(&self.resamples) && self.level > 0.0 && self.level < 1.0) {
            return Err(RiskError::Param(format!(
                "bootstrap needs resamples in 10..=100000 and level in (0, 1), got {} and {}",
                self.resamples, self.level
            )));
        }
        Ok(())
    }

    /// Percentile interval of `statistic` over resamples of the paired index set `0..n`.
    fn interval(
        &self,
        n: usize,
        mut statistic: impl FnMut(&[usize]) -> f64,
    ) -> Result<Ci, RiskError> {
        self.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        let mut idx = vec![0usize; n];
        let mut stats: Vec<f64> = (0..self.resamples)
            .map(|_| {
                idx.iter_mut().for_each(|i| *i = rng.random_range(0..n));
                statistic(&idx)
            })
            .collect();
        stats.sort_unstable_by(f64::total_cmp);
        let tail = (1.0 - self.level) / 2.0;
        Ok(Ci {
            lo: quantile_sorted(&stats, tail)?,
            hi: quantile_sorted(&stats, 1.0 - tail)?,
        })
    }
}

/// The `p`-quantile of `values[idx]`, in linear time (selection, not sorting).
fn resampled_quantile(values: &[f64], idx: &[usize], p: f64, scratch: &mut Vec<f64>) -> f64 {
    scratch.clear();
    scratch.extend(idx.iter().map(|&i| values[i]));
    let h = (scratch.len() - 1) as f64 * p;
    let lo = h.floor() as usize;
    let (_, &mut a, upper) = scratch.select_nth_unstable_by(lo, f64::total_cmp);
    let b = upper.iter().copied().fold(f64::INFINITY, f64::min);
    if upper.is_empty() {
        a
    } else {
        a + (h - lo as f64) * (b - a)
    }
}

/// CVaR_α of `values[idx]` as [`cvar_sorted`] defines it, in linear time: the lowest `⌊α·m⌋`
/// values are found by selection and summed (in ascending order, as the sorted sum is), and the
/// next one counts fractionally.
fn resampled_cvar(values: &[f64], idx: &[usize], alpha: f64, scratch: &mut Vec<f64>) -> f64 {
    scratch.clear();
    scratch.extend(idx.iter().map(|&i| values[i]));
    let k = alpha * scratch.len() as f64;
    let whole = (k.floor() as usize).min(scratch.len());
    if whole < scratch.len() {
        scratch.select_nth_unstable_by(whole, f64::total_cmp);
    }
    let (lower, upper) = scratch.split_at_mut(whole);
    lower.sort_unstable_by(f64::total_cmp);
    let mut sum: f64 = lower.iter().sum();
    let frac = k - whole as f64;
    if frac > 0.0 && !upper.is_empty() {
        sum += frac * upper[0];
    }
    sum / k
}

/// Bootstrap interval of the `p`-quantile of `values`.
pub fn quantile_ci(values: &[f64], p: f64, bootstrap: &Bootstrap) -> Result<Ci, RiskError> {
    check_samples(values)?;
    let mut scratch = Vec::with_capacity(values.len());
    bootstrap.interval(values.len(), |idx| {
        resampled_quantile(values, idx, p, &mut scratch)
    })
}

/// Tables 1 and 2 and the scores of a set of episodes. `full_progress_m` is the start–goal
/// distance (10 m in the paper), which turns progress into the fraction the CPT reference uses.
pub fn summarize(
    episodes: &[Episode],
    full_progress_m: f64,
    bootstrap: &Bootstrap,
) -> Result<Summary, RiskError> {
    if episodes.is_empty() {
        return Err(RiskError::Empty);
    }
    let col = |f: fn(&Episode) -> f64| episodes.iter().map(f).collect::<Vec<f64>>();
    let rewards = col(|e| e.reward);
    let mut sorted = rewards.clone();
    check_samples(&sorted)?;
    sorted.sort_unstable_by(f64::total_cmp);
    let samples: Vec<Sample> = episodes
        .iter()
        .map(|e| Sample {
            reward: e.reward,
            progress_frac: e.progress_m / full_progress_m,
            reference: None,
        })
        .collect();
    Ok(Summary {
        rewards: RewardTable {
            episodes: episodes.len(),
            mean: MeanSe::of(&rewards)?,
            median: quantile_sorted(&sorted, 0.5)?,
            q01: quantile_sorted(&sorted, 0.01)?,
            median_ci: quantile_ci(&rewards, 0.5, bootstrap)?,
            q01_ci: quantile_ci(&rewards, 0.01, bootstrap)?,
        },
        behaviour: BehaviourTable {
            progress_m: MeanSe::of(&col(|e| e.progress_m))?,
            time_s: MeanSe::of(&col(|e| e.time_s))?,
            velocity_mps: MeanSe::of(&col(|e| e.velocity_mps))?,
            success: episodes.iter().filter(|e| e.success).count() as f64 / episodes.len() as f64,
        },
        scores: Scores {
            mean: mean(&rewards)?,
            cvar_05: cvar_sorted(&sorted, 0.05)?,
            cvar_25: cvar_sorted(&sorted, 0.25)?,
            cpt: Objective::paper_cpt().evaluate(&samples)?,
        },
    })
}

/// How to bin a histogram.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Bins {
    /// Freedman–Diaconis width `2·IQR·n^{−1/3}` (Sturges' rule when the IQR is 0), at most 200 bins.
    Auto,
    /// This many equal bins over the data's range.
    Count(usize),
    /// These edges (strictly increasing); values outside are counted in `below`/`above`.
    Edges(Vec<f64>),
}

/// Counts per bin `[edges[i], edges[i+1])`, the last bin closed.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Histogram {
    pub edges: Vec<f64>,
    pub counts: Vec<u64>,
    pub below: u64,
    pub above: u64,
}

const MAX_BINS: usize = 10_000;

/// Bins `values` as `bins` says.
pub fn histogram(values: &[f64], bins: &Bins) -> Result<Histogram, RiskError> {
    check_samples(values)?;
    let (min, max) = values
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
            (a.min(x), b.max(x))
        });
    let equal = |n: usize| -> Vec<f64> {
        let (lo, hi) = if max > min {
            (min, max)
        } else {
            (min - 0.5, max + 0.5)
        };
        // The last edge is `hi` itself: interpolation can round below the maximum.
        (0..=n)
            .map(|k| {
                if k == n {
                    hi
                } else {
                    lo + (hi - lo) * k as f64 / n as f64
                }
            })
            .collect()
    };
    let edges = match bins {
        Bins::Auto => {
            let mut s = values.to_vec();
            s.sort_unstable_by(f64::total_cmp);
            let iqr = quantile_sorted(&s, 0.75)? - quantile_sorted(&s, 0.25)?;
            let n = values.len() as f64;
            let count = if iqr > 0.0 && max > min {
                ((max - min) / (2.0 * iqr * n.powf(-1.0 / 3.0))).ceil() as usize
            } else {
                n.log2().ceil() as usize + 1
            };
            equal(count.clamp(1, 200))
        }
        Bins::Count(n) if (1..=MAX_BINS).contains(n) => equal(*n),
        Bins::Count(n) => {
            return Err(RiskError::Param(format!(
                "bins must be in 1..={MAX_BINS}, got {n}"
            )));
        }
        Bins::Edges(e) => {
            if e.len() < 2
                || e.len() > MAX_BINS + 1
                || e.windows(2).any(|w| w[0] >= w[1])
                || e.iter().any(|x| !x.is_finite())
            {
                return Err(RiskError::Param(format!(
                    "edges must be 2..={} finite, strictly increasing numbers",
                    MAX_BINS + 1
                )));
            }
            e.clone()
        }
    };
    let bins_n = edges.len() - 1;
    let (mut counts, mut below, mut above) = (vec![0u64; bins_n], 0, 0);
    for &x in values {
        if x < edges[0] {
            below += 1;
        } else if x > edges[bins_n] {
            above += 1;
        } else {
            // First edge greater than x, minus one; x equal to the last edge joins the last bin.
            let k = edges
                .partition_point(|&e| e <= x)
                .saturating_sub(1)
                .min(bins_n - 1);
            counts[k] += 1;
        }
    }
    Ok(Histogram {
        edges,
        counts,
        below,
        above,
    })
}

/// A paired comparison of two models on the same seeds: `a − b`, episode by episode.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PairedDifference {
    pub pairs: usize,
    /// Mean of the per-episode differences, with its standard error.
    pub mean: MeanSe,
    /// Bootstrap interval of the mean difference.
    pub mean_ci: Ci,
    /// Difference of medians and of 0.01-quantiles, with paired-bootstrap intervals.
    pub median: f64,
    pub median_ci: Ci,
    pub q01: f64,
    pub q01_ci: Ci,
    /// Difference of CVaR_0.25 (the mean of the worst quarter), with its paired-bootstrap
    /// interval.
    pub cvar_25: f64,
    pub cvar_25_ci: Ci,
}

/// Compares `a` and `b`, which must be the same seeds in the same order.
pub fn paired_difference(
    a: &[f64],
    b: &[f64],
    bootstrap: &Bootstrap,
) -> Result<PairedDifference, RiskError> {
    check_samples(a)?;
    check_samples(b)?;
    if a.len() != b.len() {
        return Err(RiskError::Param(format!(
            "paired samples differ in length: {} and {}",
            a.len(),
            b.len()
        )));
    }
    let d: Vec<f64> = a.iter().zip(b).map(|(x, y)| x - y).collect();
    let all: Vec<usize> = (0..a.len()).collect();
    let (mut sa, mut sb) = (Vec::new(), Vec::new());
    let mut quantile_diff = |idx: &[usize], p: f64| {
        resampled_quantile(a, idx, p, &mut sa) - resampled_quantile(b, idx, p, &mut sb)
    };
    let median = quantile_diff(&all, 0.5);
    let q01 = quantile_diff(&all, 0.01);
    let median_ci = bootstrap.interval(a.len(), |idx| quantile_diff(idx, 0.5))?;
    let q01_ci = bootstrap.interval(a.len(), |idx| quantile_diff(idx, 0.01))?;
    let mut cvar_diff = |idx: &[usize]| {
        resampled_cvar(a, idx, 0.25, &mut sa) - resampled_cvar(b, idx, 0.25, &mut sb)
    };
    let cvar_25 = cvar_diff(&all);
    let cvar_25_ci = bootstrap.interval(a.len(), &mut cvar_diff)?;
    let mean_ci = bootstrap.interval(a.len(), |idx| {
        idx.iter().map(|&i| d[i]).sum::<f64>() / idx.len() as f64
    })?;
    Ok(PairedDifference {
        pairs: a.len(),
        mean: MeanSe::of(&d)?,
        mean_ci,
        median,
        median_ci,
        q01,
        q01_ci,
        cvar_25,
        cvar_25_ci,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn ep(reward: f64, progress_m: f64, time_s: f64, success: bool) -> Episode {
        Episode {
            reward,
            progress_m,
            time_s,
            velocity_mps: progress_m / time_s,
            success,
        }
    }

    #[test]
    fn summary_of_a_hand_worked_set() {
        let eps = [
            ep(0.8, 10.0, 10.0, true),
            ep(0.1, 2.0, 5.0, false),
            ep(-0.1, 0.0, 5.0, false),
            ep(0.6, 8.0, 10.0, false),
        ];
        let s = summarize(&eps, 10.0, &Bootstrap::default()).unwrap();
        assert!((s.rewards.mean.mean - 0.35).abs() < 1e-15);
        // Sample sd of (0.8, 0.1, −0.1, 0.6): sqrt(0.53/3); SE = sd/2.
        assert!((s.rewards.mean.se - (0.53f64 / 3.0).sqrt() / 2.0).abs() < 1e-12);
        assert!((s.rewards.median - 0.35).abs() < 1e-15);
        assert!((s.rewards.q01 - (-0.1 + 0.03 * 0.2)).abs() < 1e-12);
        assert_eq!(s.behaviour.success, 0.25);
        assert!((s.behaviour.progress_m.mean - 5.0).abs() < 1e-15);
        assert!((s.scores.cvar_25 - -0.1).abs() < 1e-15);
        assert!(
            s.rewards.median_ci.lo <= s.rewards.median
                && s.rewards.median <= s.rewards.median_ci.hi
        );
    }

    #[test]
    fn histogram_counts_by_half_open_bins() {
        let h = histogram(
            &[0.0, 0.5, 1.0, 1.5, 2.0, 2.0, 3.0],
            &Bins::Edges(vec![0.0, 1.0, 2.0]),
        )
        .unwrap();
        assert_eq!(h.counts, [2, 4]);
        assert_eq!((h.below, h.above), (0, 1));
        let h = histogram(&[1.0, 2.0, 3.0, 4.0], &Bins::Count(3)).unwrap();
        assert_eq!(h.counts, [1, 1, 2]);
        assert!(histogram(&[1.0], &Bins::Edges(vec![1.0, 1.0])).is_err());
        let h = histogram(&[5.0; 10], &Bins::Auto).unwrap();
        assert_eq!(h.counts.iter().sum::<u64>(), 10);
    }

    /// Freedman–Diaconis on 0..1000: IQR 499.5, n^{−1/3} = 0.1, width 99.9, range 999 → 10 bins.
    #[test]
    fn auto_bins_follow_freedman_diaconis() {
        let xs: Vec<f64> = (0..1000).map(f64::from).collect();
        let h = histogram(&xs, &Bins::Auto).unwrap();
        assert_eq!(h.counts.len(), 10);
        assert_eq!(h.counts.iter().sum::<u64>(), 1000);
    }

    /// For a normal sample the bootstrap interval of the mean difference matches the normal
    /// theory interval mean ± 1.96·SE (an independent closed form) to within a few percent.
    #[test]
    fn paired_bootstrap_agrees_with_normal_theory() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let normal = |rng: &mut ChaCha8Rng| {
            // Box–Muller.
            let (u, v): (f64, f64) = (rng.random(), rng.random());
            (-2.0 * (1.0 - u).ln()).sqrt() * (std::f64::consts::TAU * v).cos()
        };
        let b: Vec<f64> = (0..4000).map(|_| normal(&mut rng)).collect();
        let a: Vec<f64> = b.iter().map(|x| x + 0.1 + 0.5 * normal(&mut rng)).collect();
        let p = paired_difference(&a, &b, &Bootstrap::default()).unwrap();
        let half = 1.96 * p.mean.se;
        assert!(
            (p.mean_ci.lo - (p.mean.mean - half)).abs() < 0.1 * half,
            "{p:?}"
        );
        assert!(
            (p.mean_ci.hi - (p.mean.mean + half)).abs() < 0.1 * half,
            "{p:?}"
        );
        assert!(
            p.mean_ci.lo > 0.0,
            "a shift of 0.1 with SE ~0.008 is detected"
        );
        assert!(paired_difference(&a, &b[1..], &Bootstrap::default()).is_err());
    }

    /// The paired CVaR difference is the difference of the two samples' CVaRs as the sorting
    /// definition computes them, and a shift of the worst quarter alone moves it by the shift.
    #[test]
    fn paired_cvar_difference_is_the_difference_of_sorted_cvars() {
        let b: Vec<f64> = (0..203).map(|i| ((i * 37) % 101) as f64 / 7.0).collect();
        let cut = crate::measures::quantile(&b, 0.25).unwrap();
        let a: Vec<f64> = b
            .iter()
            .map(|&x| if x < cut { x + 1.5 } else { x })
            .collect();
        let p = paired_difference(&a, &b, &Bootstrap::default()).unwrap();
        let want =
            crate::measures::cvar(&a, 0.25).unwrap() - crate::measures::cvar(&b, 0.25).unwrap();
        assert_eq!(p.cvar_25, want);
        assert!(p.cvar_25 > 1.0 && p.cvar_25 <= 1.5, "{p:?}");
        assert!(
            p.cvar_25_ci.lo <= p.cvar_25 && p.cvar_25 <= p.cvar_25_ci.hi,
            "{p:?}"
        );
        let mut scratch = vec![];
        for alpha in [0.001, 0.1, 0.25, 0.5, 0.999, 1.0] {
            let idx: Vec<usize> = (0..b.len()).rev().collect();
            assert_eq!(
                resampled_cvar(&b, &idx, alpha, &mut scratch),
                crate::measures::cvar(&b, alpha).unwrap(),
                "alpha {alpha}"
            );
        }
    }

    #[test]
    fn bootstrap_is_reproducible_from_its_seed() {
        let xs: Vec<f64> = (0..200).map(|i| ((i * 37) % 101) as f64).collect();
        let b = Bootstrap::default();
        assert_eq!(
            quantile_ci(&xs, 0.5, &b).unwrap(),
            quantile_ci(&xs, 0.5, &b).unwrap()
        );
        assert_ne!(
            quantile_ci(&xs, 0.5, &b).unwrap(),
            quantile_ci(&xs, 0.5, &Bootstrap { seed: 1, ..b }).unwrap()
        );
    }

    proptest! {
        #[test]
        fn histograms_conserve_counts(xs in proptest::collection::vec(-50f64..50.0, 1..300), n in 1usize..40) {
            let h = histogram(&xs, &Bins::Count(n)).unwrap();
            prop_assert_eq!(h.counts.iter().sum::<u64>() + h.below + h.above, xs.len() as u64);
            prop_assert_eq!(h.below + h.above, 0);
        }

        /// Selection-based resampled quantiles equal sort-based ones.
        #[test]
        fn selection_quantile_matches_sorting(xs in proptest::collection::vec(-50f64..50.0, 1..100), p in 0f64..1.0) {
            let idx: Vec<usize> = (0..xs.len()).collect();
            let mut s = xs.clone();
            s.sort_unstable_by(f64::total_cmp);
            let q = resampled_quantile(&xs, &idx, p, &mut Vec::new());
            prop_assert!((q - quantile_sorted(&s, p).unwrap()).abs() < 1e-12);
        }
    }
}
