//! Risk-measure speed on 5,000 samples (the paper's test-set size): the CPT estimator (one sort,
//! then linear), printed beside a plain sort of the same samples as its reference, plus CVaR and
//! the Table 1/2 summary with its bootstrap intervals.

use std::hint::black_box;

use cptrl::risk::stats::{Bootstrap, Episode, summarize};
use cptrl::risk::{CptParams, Objective, Sample, measures};
use criterion::{Criterion, criterion_group, criterion_main};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn risk(c: &mut Criterion) {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let samples: Vec<Sample> = (0..5000)
        .map(|_| Sample {
            reward: rng.random_range(-0.3..1.0),
            progress_frac: rng.random_range(0.0..1.0),
            reference: None,
        })
        .collect();
    let rewards: Vec<f64> = samples.iter().map(|s| s.reward).collect();
    let mut group = c.benchmark_group("risk_5000");
    group.bench_function("reference_sort_only", |b| {
        b.iter(|| {
            let mut v = rewards.clone();
            v.sort_unstable_by(f64::total_cmp);
            black_box(v)
        })
    });
    group.bench_function("cpt_estimator", |b| {
        b.iter(|| {
            CptParams::default()
                .value_of_sorted_in_place(&mut black_box(rewards.clone()))
                .unwrap()
        })
    });
    let cpt = Objective::paper_cpt();
    group.bench_function("cpt_objective_dynamic_reference", |b| {
        b.iter(|| cpt.evaluate(black_box(&samples)).unwrap())
    });
    group.bench_function("cvar_25", |b| {
        b.iter(|| measures::cvar(black_box(&rewards), 0.25).unwrap())
    });
    let episodes: Vec<Episode> = samples
        .iter()
        .map(|s| Episode {
            reward: s.reward,
            progress_m: 10.0 * s.progress_frac,
            time_s: 12.0,
            velocity_mps: s.progress_frac,
            success: s.progress_frac > 0.9,
        })
        .collect();
    group.sample_size(10);
    group.bench_function("summary_with_2000_bootstrap_resamples", |b| {
        b.iter(|| summarize(black_box(&episodes), 10.0, &Bootstrap::default()).unwrap())
    });
    group.finish();
}

criterion_group!(benches, risk);
criterion_main!(benches);
