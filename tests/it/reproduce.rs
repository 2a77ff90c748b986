//! The reproduction pipeline end to end on a tiny configuration: every output exists and agrees
//! with the others.

use std::sync::atomic::AtomicBool;

use cptrl::experiment::{ReproduceConfig, reproduce};
use cptrl::sim::PedCount;
use cptrl::train::ppo::{PpoConfig, Preset};
use cptrl::train::spsa::SpsaConfig;
use cptrl::train::stage2::Stage2Config;

#[test]
fn a_tiny_reproduction_produces_consistent_tables_figures_and_json() {
    let out = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("reproduce-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let cfg = ReproduceConfig {
        stage1: PpoConfig {
            preset: Preset::Tiny,
            total_steps: 256,
            envs: 16,
            window: 16,
            minibatch: 64,
            eval_every: 0,
            ..PpoConfig::default()
        },
        stage2: Stage2Config {
            updates: 2,
            spsa: SpsaConfig {
                perturbations: 2,
                episodes: 3,
                ..SpsaConfig::default()
            },
            max_envs: 16,
            ..Stage2Config::default()
        },
        test_episodes: 12,
        conditions: vec![PedCount::Fixed(10), PedCount::Range { min: 11, max: 15 }],
        ..ReproduceConfig::default()
    };
    let mut heard: Vec<(String, u64, u64, f64)> = vec![];
    let r = reproduce(&cfg, &out, None, &AtomicBool::new(false), |p| {
        heard.push((p.stage.to_string(), p.done, p.total, p.fraction))
    })
    .unwrap();
    // Progress: every stage is heard in order and reaches its total; the experiment's share
    // never goes back and ends at 1.
    let mut stages: Vec<&str> = heard.iter().map(|h| h.0.as_str()).collect();
    stages.dedup();
    assert_eq!(stages.len(), 1 + 3 + 2 * 4, "{stages:?}");
    assert_eq!(
        stages[..4],
        [
            "stage 1: PPO",
            "stage 2: AVG",
            "stage 2: CPT",
            "stage 2: CVaR_0.25"
        ]
    );
    assert_eq!(stages[11], "evaluate CVaR_0.25, 11-15 pedestrians");
    for stage in &stages {
        let last = heard.iter().rev().find(|h| h.0 == *stage).unwrap();
        assert_eq!(last.1, last.2, "{stage} ends at its total");
    }
    assert!(
        heard
            .windows(2)
            .all(|w| w[0].3 <= w[1].3 && (0.0..=1.0).contains(&w[1].3))
    );
    assert!((heard.last().unwrap().3 - 1.0).abs() < 1e-12);
    // Four models (Stage 1, AVG, CPT, CVaR) × two conditions.
    assert_eq!(r.rows.len(), 8);
    assert!(r.rows.iter().all(|row| row.summary.rewards.episodes == 12));
    assert_eq!(r.cpt_minus_avg.len(), 2);
    for (cond, d) in &r.cpt_minus_avg {
        let row = |m: &str| {
            r.rows
                .iter()
                .find(|x| x.model == m && &x.condition == cond)
                .unwrap()
        };
        // The paired mean difference is the difference of the means.
        let diff = row("CPT").summary.rewards.mean.mean - row("AVG").summary.rewards.mean.mean;
        assert!((d.mean.mean - diff).abs() < 1e-12);
        assert_eq!(d.pairs, 12);
    }
    for fig in &r.histograms {
        let per_model = &fig.models;
        assert_eq!(per_model.len(), 4);
        assert!(
            per_model
                .iter()
                .all(|(_, h)| h.counts.iter().sum::<u64>() + h.below + h.above == 12)
        );
        assert!(
            per_model.windows(2).all(|w| w[0].1.edges == w[1].1.edges),
            "common bins"
        );
    }
    for f in [
        "results.json",
        "tables.md",
        "fig2-stage1.svg",
        "fig3-stage2.svg",
        "fig4-reward-10.svg",
        "fig5-velocity-11-15.svg",
        "stage2-CPT.onnx",
        "eval-AVG-11-15.jsonl",
    ] {
        assert!(out.join(f).exists(), "{f} missing");
    }
    // A model keeps its colour from figure to figure (the legend swatch before its name).
    let swatch = |fig: &str, model: &str| {
        let svg = std::fs::read_to_string(out.join(fig)).unwrap();
        let at = svg
            .find(&format!(">{model}</text>"))
            .expect("in the legend");
        let fill = svg[..at].rfind("fill=\"").expect("a swatch") + 6;
        svg[fill..fill + 7].to_string()
    };
    for model in ["AVG", "CPT", "CVaR_0.25"] {
        assert_eq!(
            swatch("fig3-stage2.svg", model),
            swatch("fig4-reward-10.svg", model),
            "{model}"
        );
    }
    assert_ne!(
        swatch("fig4-reward-10.svg", "CPT"),
        swatch("fig4-reward-10.svg", "AVG")
    );
    let tables = std::fs::read_to_string(out.join("tables.md")).unwrap();
    assert_eq!(
        tables
            .lines()
            .filter(|l| l.starts_with("| CVaR_0.25 |"))
            .count(),
        6,
        "one CVaR row per table (1, 2 and the frontier) and condition"
    );
    // Run again: every stage is found done, nothing is recomputed, the numbers are the same.
    let again = reproduce(&cfg, &out, None, &AtomicBool::new(false), |p| {
        panic!("{} re-ran", p.stage)
    })
    .unwrap();
    assert_eq!(
        serde_json::to_string(&again.rows).unwrap(),
        serde_json::to_string(&r.rows).unwrap()
    );
    // The training times come from the stages' curves, so the no-op second run still reports
    // what the first one spent training.
    let training = |w: &[(String, f64)]| -> Vec<(String, f64)> {
        w.iter()
            .filter(|(s, _)| s.starts_with("stage"))
            .cloned()
            .collect()
    };
    assert_eq!(training(&r.wall_s).len(), 4, "{:?}", r.wall_s);
    assert!(training(&r.wall_s).iter().all(|(_, s)| *s > 0.0));
    assert_eq!(training(&again.wall_s), training(&r.wall_s));
}

/// Stage 2 over two seeds and two starting points from a given Stage 1 model: one model per
/// objective, init and seed; the across-seed rows are the per-seed table rows summarised, and
/// each contrast's per-seed mean is the difference of the two models' table means.
#[test]
fn several_stage2_seeds_and_a_warm_start_give_spreads_and_contrasts_per_seed() {
    use cptrl::policy::build::HeadStyle;
    use cptrl::risk::Objective;
    use cptrl::train::spsa::HeadInit;

    use crate::fixtures::{Naming, tiny_model};

    let out = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("reproduce-seeds-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    std::fs::create_dir_all(&out).unwrap();
    let given = out.join("given.onnx");
    std::fs::write(&given, tiny_model(3, Naming::Cptrl, HeadStyle::Gemm)).unwrap();
    let cfg = ReproduceConfig {
        stage2: Stage2Config {
            updates: 1,
            spsa: SpsaConfig {
                perturbations: 1,
                episodes: 3,
                ..SpsaConfig::default()
            },
            max_envs: 16,
            ..Stage2Config::default()
        },
        objectives: vec![Objective::MEAN, Objective::paper_cpt()],
        seeds: vec![4, 9],
        inits: vec![HeadInit::FanIn, HeadInit::Stage1],
        test_episodes: 10,
        conditions: vec![PedCount::Fixed(3)],
        ..ReproduceConfig::default()
    };
    let r = reproduce(&cfg, &out, Some(&given), &AtomicBool::new(false), |_| {}).unwrap();
    let labels: Vec<&str> = r.rows.iter().map(|x| x.model.as_str()).collect();
    assert_eq!(
        labels,
        [
            "Stage1",
            "AVG-s4",
            "AVG-s9",
            "CPT-s4",
            "CPT-s9",
            "AVG-warm-s4",
            "AVG-warm-s9",
            "CPT-warm-s4",
            "CPT-warm-s9"
        ]
    );
    assert!(out.join("stage2-CPT-warm-s9.onnx").exists());
    let row_of = |m: &str| r.rows.iter().find(|x| x.model == m).unwrap();
    let mean_of = |m: &str| row_of(m).summary.rewards.mean.mean;
    assert_eq!(r.across_seeds.len(), 4);
    for arm in &r.across_seeds {
        assert_eq!(arm.seeds, [4, 9]);
        let values: Vec<f64> = arm
            .seeds
            .iter()
            .map(|s| mean_of(&format!("{}-s{s}", arm.arm)))
            .collect();
        assert_eq!(arm.mean.values, values);
        assert!((arm.mean.mean - (values[0] + values[1]) / 2.0).abs() < 1e-12);
        assert!(arm.mean.ci.is_some());
        // Within a run: the two runs' own standard errors and 0.01-quantile intervals, averaged.
        let rewards = |s: u64| &row_of(&format!("{}-s{s}", arm.arm)).summary.rewards;
        let (a, b) = (rewards(4), rewards(9));
        assert!((arm.within_run.mean_se - (a.mean.se + b.mean.se) / 2.0).abs() < 1e-12);
        let widths = (a.q01_ci.hi - a.q01_ci.lo) + (b.q01_ci.hi - b.q01_ci.lo);
        assert!((arm.within_run.q01_ci_width - widths / 2.0).abs() < 1e-12);
        assert!(arm.within_run.mean_se > 0.0);
    }
    // CPT − AVG per init, and each warm arm − Stage 1.
    let names: Vec<(String, String)> = r
        .contrasts
        .iter()
        .map(|c| (c.a.clone(), c.b.clone()))
        .collect();
    let pair = |a: &str, b: &str| (a.to_string(), b.to_string());
    assert_eq!(
        names,
        [
            pair("CPT", "AVG"),
            pair("CPT-warm", "AVG-warm"),
            pair("AVG-warm", "Stage1"),
            pair("CPT-warm", "Stage1")
        ]
    );
    for c in &r.contrasts {
        for (seed, d) in c.seeds.iter().zip(&c.per_seed) {
            let b = if c.b == "Stage1" {
                mean_of("Stage1")
            } else {
                mean_of(&format!("{}-s{seed}", c.b))
            };
            let want = mean_of(&format!("{}-s{seed}", c.a)) - b;
            assert!((d.mean.mean - want).abs() < 1e-12, "{} − {}", c.a, c.b);
        }
    }
    let tables = std::fs::read_to_string(out.join("tables.md")).unwrap();
    assert!(tables.contains("| CPT-warm − Stage1 | 2 |"), "{tables}");
    assert!(tables.contains("| AVG-warm | 2 |"), "{tables}");
    assert!(
        tables.contains("### Risk frontier, 3 pedestrians"),
        "{tables}"
    );
}
