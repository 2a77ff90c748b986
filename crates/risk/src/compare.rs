//! Comparing evaluations side by side: histograms over one shared set of edges, paired
//! differences against the first on the seeds each shares with it, and reward quantile curves
//! for CDF plots.

use serde::{Deserialize, Serialize};

use crate::RiskError;
use crate::measures::quantile_sorted;
use crate::stats::{
    Bins, Bootstrap, Episode, Histogram, PairedDifference, Summary, histogram, paired_difference,
    summarize,
};

/// Points of the quantile curves: the whole distribution, and its lowest tenth (where a risk
/// measure looks).
const QUANTILE_POINTS: usize = 101;
const TAIL_P: f64 = 0.1;

/// A reward quantile function: `reward_quantiles[k]` is the `k/100`-quantile and
/// `tail_quantiles[k]` the `0.1·k/100`-quantile (type 7, as everywhere).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RewardQuantiles {
    pub reward_quantiles: Vec<f64>,
    pub tail_quantiles: Vec<f64>,
}

/// The quantile curves of `rewards`.
pub fn reward_quantiles(rewards: &[f64]) -> Result<RewardQuantiles, RiskError> {
    let mut sorted = rewards.to_vec();
    sorted.sort_unstable_by(f64::total_cmp);
    let curve = |top: f64| {
        (0..QUANTILE_POINTS)
            .map(|k| quantile_sorted(&sorted, top * k as f64 / (QUANTILE_POINTS - 1) as f64))
            .collect::<Result<Vec<f64>, _>>()
    };
    Ok(RewardQuantiles {
        reward_quantiles: curve(1.0)?,
        tail_quantiles: curve(TAIL_P)?,
    })
}

/// `bins + 1` equally spaced edges from `lo` to `hi`.
pub fn linspace(lo: f64, hi: f64, bins: usize) -> Vec<f64> {
    (0..=bins)
        .map(|i| lo + (hi - lo) * i as f64 / bins as f64)
        .collect()
}

/// One evaluation to compare: its episodes in seed order, and what a cache already knows.
pub struct Compared<'a> {
    pub seeds: &'a [u64],
    pub episodes: &'a [Episode],
    pub full_progress_m: f64,
    pub summary: Option<Summary>,
    pub paired_vs_first: Option<PairedDifference>,
}

/// What a comparison shows of one evaluation.
#[derive(Clone, Debug, PartialEq)]
pub struct ComparedStats {
    pub summary: Summary,
    /// Its reward less the first evaluation's, paired on the seeds both ran; `None` for the
    /// first, and where fewer than [`MIN_PAIRED`] seeds are shared.
    pub paired_vs_first: Option<PairedDifference>,
    /// How many seeds it shares with the first (`None` for the first itself).
    pub shared_seeds: Option<usize>,
    pub reward_histogram: Histogram,
    pub velocity_histogram: Histogram,
    pub quantiles: RewardQuantiles,
}

/// The fewest shared seeds a paired difference is computed on.
pub const MIN_PAIRED: usize = 2;

/// The positions in `a` and in `b` (each in ascending seed order) of the seeds both hold.
fn shared_positions(a: &[u64], b: &[u64]) -> (Vec<usize>, Vec<usize>) {
    let (mut i, mut j) = (0, 0);
    let (mut at_a, mut at_b) = (vec![], vec![]);
    while i < a.len() && j < b.len() {
        match a[i].cmp(&b[j]) {
            std::cmp::Ordering::Less => i += 1,
            std::cmp::Ordering::Greater => j += 1,
            std::cmp::Ordering::Equal => {
                at_a.push(i);
                at_b.push(j);
                (i, j) = (i + 1, j + 1);
            }
        }
    }
    (at_a, at_b)
}

/// `rewards` less `base_rewards` on the seeds the two share, if they share enough.
fn paired_on_shared_seeds(
    (seeds, rewards): (&[u64], &[f64]),
    (base_seeds, base_rewards): (&[u64], &[f64]),
) -> Result<(usize, Option<PairedDifference>), RiskError> {
    if seeds == base_seeds {
        let p = paired_difference(rewards, base_rewards, &Bootstrap::default())?;
        return Ok((seeds.len(), Some(p)));
    }
    let (at, at_base) = shared_positions(seeds, base_seeds);
    if at.len() < MIN_PAIRED {
        return Ok((at.len(), None));
    }
    let pick = |values: &[f64], at: &[usize]| at.iter().map(|&i| values[i]).collect::<Vec<f64>>();
    let p = paired_difference(
        &pick(rewards, &at),
        &pick(base_rewards, &at_base),
        &Bootstrap::default(),
    )?;
    Ok((at.len(), Some(p)))
}

/// The comparison of `items` (the first is the base) with `bins` histogram bins over the range
/// of all of them, and whether they all ran the same seeds. Each is paired with the first on
/// the seeds they share. CPU work: bootstraps over every episode.
pub fn compare(items: &[Compared], bins: usize) -> Result<(bool, Vec<ComparedStats>), RiskError> {
    let Some(base) = items.first() else {
        return Ok((true, vec![]));
    };
    let same_seeds = items.iter().all(|c| c.seeds == base.seeds);
    let edges = |value: fn(&Episode) -> f64| {
        let all = items.iter().flat_map(|c| c.episodes.iter().map(value));
        let (lo, hi) = all.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
        let hi = if hi > lo { hi } else { lo + 1.0 };
        Bins::Edges(linspace(lo, hi, bins))
    };
    let reward = |e: &Episode| e.reward;
    let velocity = |e: &Episode| e.velocity_mps;
    let (reward_bins, velocity_bins) = (edges(reward), edges(velocity));
    let base_rewards: Vec<f64> = base.episodes.iter().map(reward).collect();
    let mut out = Vec::with_capacity(items.len());
    for (k, c) in items.iter().enumerate() {
        let rewards: Vec<f64> = c.episodes.iter().map(reward).collect();
        let velocities: Vec<f64> = c.episodes.iter().map(velocity).collect();
        let (shared_seeds, paired_vs_first) = match (k, c.paired_vs_first) {
            (0, _) => (None, None),
            (_, Some(p)) => (Some(shared_positions(c.seeds, base.seeds).0.len()), Some(p)),
            _ => {
                let (n, p) =
                    paired_on_shared_seeds((c.seeds, &rewards), (base.seeds, &base_rewards))?;
                (Some(n), p)
            }
        };
        let summary = match c.summary {
            Some(s) => s,
            None => summarize(c.episodes, c.full_progress_m, &Bootstrap::default())?,
        };
        out.push(ComparedStats {
            summary,
            paired_vs_first,
            shared_seeds,
            reward_histogram: histogram(&rewards, &reward_bins)?,
            velocity_histogram: histogram(&velocities, &velocity_bins)?,
            quantiles: reward_quantiles(&rewards)?,
        });
    }
    Ok((same_seeds, out))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episode(reward: f64, velocity_mps: f64) -> Episode {
        Episode {
            reward,
            progress_m: 1.0,
            time_s: 1.0,
            velocity_mps,
            success: reward > 0.0,
        }
    }

    /// The quantiles of 0, 1, …, 100 are the values themselves (type 7 lands on each), and the
    /// lowest tenth's curve runs 0 to 10 in steps of 0.1.
    #[test]
    fn quantiles_of_a_ladder_are_its_rungs() {
        let rewards: Vec<f64> = (0..=100).rev().map(f64::from).collect();
        let q = reward_quantiles(&rewards).unwrap();
        for k in 0..=100 {
            assert!((q.reward_quantiles[k] - k as f64).abs() < 1e-12);
            assert!((q.tail_quantiles[k] - k as f64 / 10.0).abs() < 1e-12);
        }
    }

    /// Two evaluations on the same seeds, the second one better by exactly 0.25 on every
    /// episode: one set of edges over both, a paired difference of 0.25 with a zero-width
    /// interval, and none for the first; other seeds give no pairing at all.
    #[test]
    fn the_same_seeds_pair_and_share_edges() {
        let a: Vec<Episode> = (0..40).map(|i| episode(f64::from(i) / 40.0, 1.0)).collect();
        let b: Vec<Episode> = a.iter().map(|e| episode(e.reward + 0.25, 0.5)).collect();
        let seeds: Vec<u64> = (100..140).collect();
        let item = |episodes| Compared {
            seeds: &seeds,
            episodes,
            full_progress_m: 1.0,
            summary: None,
            paired_vs_first: None,
        };
        let (same, stats) = compare(&[item(&a), item(&b)], 5).unwrap();
        assert!(same);
        assert_eq!(stats[0].reward_histogram.edges, linspace(0.0, 1.225, 5));
        assert_eq!(
            stats[0].reward_histogram.edges,
            stats[1].reward_histogram.edges
        );
        assert_eq!(stats[1].velocity_histogram.edges, linspace(0.5, 1.0, 5));
        let counts = |h: &Histogram| h.counts.iter().sum::<u64>() + h.below + h.above;
        assert_eq!(counts(&stats[0].reward_histogram), 40);
        assert!(stats[0].paired_vs_first.is_none());
        let p = stats[1].paired_vs_first.unwrap();
        assert!((p.mean.mean - 0.25).abs() < 1e-12, "{p:?}");
        assert!(p.mean.se.abs() < 1e-12, "{p:?}");
        assert!((p.mean_ci.lo - 0.25).abs() < 1e-12 && (p.mean_ci.hi - 0.25).abs() < 1e-12);

        let other: Vec<u64> = (200..240).collect();
        let shifted = Compared {
            seeds: &other,
            ..item(&b)
        };
        let (same, stats) = compare(&[item(&a), shifted], 5).unwrap();
        assert!(!same);
        assert!(stats.iter().all(|s| s.paired_vs_first.is_none()));
        assert_eq!(stats[1].shared_seeds, Some(0));
    }

    /// A shorter evaluation on part of the base's seeds is paired on those alone: worked by
    /// hand, `b` is 1.0 better than `a` on seeds 110..120 and nothing pairs seeds 140..150.
    #[test]
    fn overlapping_seeds_pair_on_the_shared_ones_only() {
        let a: Vec<Episode> = (0..40).map(|i| episode(f64::from(i), 1.0)).collect();
        let seeds_a: Vec<u64> = (100..140).collect();
        // Seeds 110..150: the first ten shared with `a` (at its positions 10..20), 1.0 above it.
        let seeds_b: Vec<u64> = (110..120).chain(140..150).collect();
        let b: Vec<Episode> = (0..20)
            .map(|i| {
                episode(
                    if i < 10 {
                        f64::from(i + 10) + 1.0
                    } else {
                        -100.0
                    },
                    1.0,
                )
            })
            .collect();
        let item = |seeds, episodes| Compared {
            seeds,
            episodes,
            full_progress_m: 1.0,
            summary: None,
            paired_vs_first: None,
        };
        let (same, stats) = compare(&[item(&seeds_a, &a), item(&seeds_b, &b)], 5).unwrap();
        assert!(!same);
        assert_eq!(
            (stats[0].shared_seeds, stats[1].shared_seeds),
            (None, Some(10))
        );
        let p = stats[1].paired_vs_first.unwrap();
        assert!(
            (p.mean.mean - 1.0).abs() < 1e-12 && p.mean.se.abs() < 1e-12,
            "{p:?}"
        );
        assert_eq!(
            shared_positions(&seeds_b, &seeds_a),
            ((0..10).collect(), (10..20).collect())
        );
        // One shared seed is too few to pair.
        let (one_a, one_b) = ([5u64, 7, 9], [1u64, 7]);
        let (n, p) = paired_on_shared_seeds((&one_b, &[0.0, 1.0]), (&one_a, &[0.0; 3])).unwrap();
        assert_eq!((n, p), (1, None));
    }
}
