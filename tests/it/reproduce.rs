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
        4,
        "one CVaR row per table and condition"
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
