//! Evaluation and Stage 2 on real (tiny) ONNX policies through tract.

use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use cptrl::eval::{EpisodeJob, EvalConfig, Rollout, evaluate};
use cptrl::policy::build::HeadStyle;
use cptrl::policy::{ActionMode, Head, Policy};
use cptrl::risk::Objective;
use cptrl::sim::PedCount;
use cptrl::train::spsa::{AdamConfig, SpsaConfig};
use cptrl::train::stage2::{self, Stage2Config};

use crate::fixtures::{Naming, tiny_model};

fn tiny_policy() -> Policy {
    Policy::from_bytes(&tiny_model(7, Naming::PyTorch, HeadStyle::Gemm)).unwrap()
}

#[test]
fn rollouts_do_not_depend_on_batching() {
    let policy = tiny_policy();
    let jobs: Vec<EpisodeJob> = (0..10).map(|seed| EpisodeJob { head: 0, seed }).collect();
    let run = |max_envs| {
        let r = Rollout {
            engine: policy.engine.as_ref(),
            scenario: Arc::new(policy.file.scenario().clone()),
            mode: ActionMode::Sample,
            max_envs,
        };
        r.run(
            std::slice::from_ref(&policy.head),
            &jobs,
            &AtomicBool::new(false),
            |_| {},
        )
        .unwrap()
    };
    let (a, b) = (run(3), run(10));
    assert_eq!(a, b);
    assert_eq!(
        a.iter().map(|o| o.seed).collect::<Vec<_>>(),
        (0..10).collect::<Vec<_>>()
    );
}

#[test]
fn evaluation_streams_every_episode_and_summarises_them() {
    let policy = tiny_policy();
    let cfg = EvalConfig {
        episodes: 12,
        peds: PedCount::Range { min: 11, max: 15 },
        max_envs: 5,
        ..EvalConfig::default()
    };
    let mut seen = vec![];
    let s = evaluate(&policy, &cfg, &AtomicBool::new(false), |chunk| {
        seen.extend_from_slice(chunk)
    })
    .unwrap();
    assert_eq!(seen.len(), 12);
    assert!(seen.iter().all(|o| (11..=15).contains(&o.peds)));
    let mean = seen.iter().map(|o| o.reward).sum::<f64>() / 12.0;
    assert!((s.rewards.mean.mean - mean).abs() < 1e-12);
    assert_eq!(
        s.behaviour.success,
        seen.iter().filter(|o| o.success).count() as f64 / 12.0
    );
    assert!(
        evaluate(
            &policy,
            &EvalConfig { episodes: 0, ..cfg },
            &AtomicBool::new(false),
            |_| {}
        )
        .is_err()
    );
    let cancelled = AtomicBool::new(true);
    assert!(
        evaluate(
            &policy,
            &EvalConfig {
                episodes: 3,
                ..EvalConfig::default()
            },
            &cancelled,
            |_| {}
        )
        .is_err()
    );
}

fn quick(objective: Objective, updates: u64) -> Stage2Config {
    Stage2Config {
        objective,
        updates,
        spsa: SpsaConfig {
            delta0: 0.05,
            perturbations: 2,
            episodes: 4,
            adam: AdamConfig {
                lr: 0.05,
                ..AdamConfig::default()
            },
            ..SpsaConfig::default()
        },
        peds: PedCount::Fixed(0),
        max_envs: 16,
        checkpoint_every: 2,
        ..Stage2Config::default()
    }
}

/// With no pedestrians the best policy walks straight to the goal; a near-uniform random head
/// earns about −0.5. Optimising the mean must climb toward 1 − 0.02·T.
#[test]
fn stage2_improves_the_mean_on_an_empty_arena() {
    let policy = tiny_policy();
    let cfg = quick(Objective::MEAN, 40);
    let run = stage2::run(&policy, &cfg, None, &AtomicBool::new(false), |_| {}).unwrap();
    let score = |head: &Head| {
        let r = Rollout {
            engine: policy.engine.as_ref(),
            scenario: Arc::new(cptrl::sim::ScenarioConfig {
                peds: PedCount::Fixed(0),
                ..policy.file.scenario().clone()
            }),
            mode: ActionMode::Sample,
            max_envs: 32,
        };
        let jobs: Vec<EpisodeJob> = (500..532)
            .map(|seed| EpisodeJob { head: 0, seed })
            .collect();
        let o = r
            .run(
                std::slice::from_ref(head),
                &jobs,
                &AtomicBool::new(false),
                |_| {},
            )
            .unwrap();
        o.iter().map(|o| o.reward).sum::<f64>() / o.len() as f64
    };
    let first = Head::from_theta(
        33,
        32,
        &stage2::run(
            &policy,
            &quick(Objective::MEAN, 1),
            None,
            &AtomicBool::new(false),
            |_| {},
        )
        .unwrap()
        .state
        .theta,
    );
    let last = Head::from_theta(33, 32, &run.state.theta);
    let (before, after) = (score(&first), score(&last));
    assert!(after > before + 0.2, "mean reward {before} -> {after}");
    assert_eq!(run.curve.len(), 40);
}

#[test]
fn stage2_resumes_bit_identically_and_exports_a_conforming_child() {
    let policy = tiny_policy();
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("stage2-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let ckpt = dir.join("run.json");
    let _ = std::fs::remove_file(&ckpt);
    let cfg = quick(Objective::paper_cpt(), 4);
    let straight = stage2::run(&policy, &cfg, None, &AtomicBool::new(false), |_| {}).unwrap();
    // Stop after two updates (as a kill would, at a checkpoint), then run the same command again.
    stage2::run(
        &policy,
        &Stage2Config {
            updates: 2,
            ..cfg.clone()
        },
        Some(&ckpt),
        &AtomicBool::new(false),
        |_| {},
    )
    .unwrap();
    let mut resumed_from = None;
    let resumed = stage2::run(&policy, &cfg, Some(&ckpt), &AtomicBool::new(false), |p| {
        resumed_from.get_or_insert(p.resumed_from);
    })
    .unwrap();
    assert_eq!(resumed_from, Some(2));
    assert!(resumed.state == straight.state, "the resumed run diverged");
    assert_eq!(resumed.curve.len(), 4);

    let child = Policy::from_bytes(&stage2::export(&policy, &resumed).unwrap()).unwrap();
    assert_eq!(
        child.file.lineage().parent_sha256.as_deref(),
        Some(policy.file.sha256())
    );
    assert_eq!(child.file.lineage().objective, Some(Objective::paper_cpt()));
    assert_eq!(child.head, Head::from_theta(33, 32, &resumed.state.theta));
    // A checkpoint of another run is refused, not silently mixed in.
    let other = Stage2Config {
        objective: Objective::MEAN,
        ..cfg
    };
    assert!(
        stage2::run(
            &policy,
            &other,
            Some(&ckpt),
            &AtomicBool::new(false),
            |_| {}
        )
        .unwrap_err()
        .to_string()
        .contains("checkpoint")
    );
}

/// A warm start begins at the Stage 1 head: after one update the head has moved from the
/// parent's by exactly the step SPSA reports, while the paper's re-initialisation starts far
/// from it.
#[test]
fn a_warm_start_refines_the_stage1_head() {
    use cptrl::train::spsa::HeadInit;
    let policy = tiny_policy();
    let parent = policy.head.theta();
    let distance = |init: HeadInit| {
        let cfg = Stage2Config {
            init,
            ..quick(Objective::paper_cpt(), 1)
        };
        let run = stage2::run(&policy, &cfg, None, &AtomicBool::new(false), |_| {}).unwrap();
        let moved = run
            .state
            .theta
            .iter()
            .zip(&parent)
            .map(|(a, b)| (a - b) * (a - b))
            .sum::<f64>()
            .sqrt();
        (moved, run.curve[0].update.step_norm)
    };
    let (warm, step) = distance(HeadInit::Stage1);
    assert!(step > 0.0);
    assert!(
        (warm - step).abs() <= 1e-9 * step.max(1.0),
        "{warm} vs {step}"
    );
    let (cold, step) = distance(HeadInit::FanIn);
    assert!(cold > 2.0 * step, "re-initialised: {cold}, step {step}");
}

fn likelihood_ratio(objective: Objective, updates: u64) -> Stage2Config {
    use cptrl::train::score::LikelihoodRatioConfig;
    use cptrl::train::stage2::{Optimizer, ValidationConfig};
    Stage2Config {
        optimizer: Optimizer::LikelihoodRatio,
        likelihood_ratio: LikelihoodRatioConfig {
            episodes: 16,
            adam: AdamConfig {
                lr: 0.05,
                ..AdamConfig::default()
            },
            ..LikelihoodRatioConfig::default()
        },
        validation: ValidationConfig {
            every: 10,
            episodes: 32,
            ..ValidationConfig::default()
        },
        ..quick(objective, updates)
    }
}

/// The likelihood-ratio gradient on a real (tiny) policy in the empty arena: every objective's
/// own validation score climbs from the re-initialised head, and the exported head is the best
/// validated one. Its gradient's sign flipped, the run descends and this fails.
#[test]
fn likelihood_ratio_stage2_raises_its_own_objective_on_validation_seeds() {
    let policy = tiny_policy();
    for objective in [
        Objective::MEAN,
        Objective::paper_cpt(),
        Objective::cvar(0.25).unwrap(),
    ] {
        let run = stage2::run(
            &policy,
            &likelihood_ratio(objective, 40),
            None,
            &AtomicBool::new(false),
            |_| {},
        )
        .unwrap();
        let start = run.start_validation.unwrap();
        let scored: Vec<f64> = run.curve.iter().filter_map(|p| p.validation).collect();
        assert_eq!(scored.len(), 4, "validated at 10, 20, 30 and 40");
        let best = run.best.as_ref().unwrap();
        assert!(
            best.validation > start + 0.2,
            "{objective}: validation {start} -> {scored:?}"
        );
        assert_eq!(
            best.validation,
            scored.iter().copied().fold(start, f64::max)
        );
        let child = Policy::from_bytes(&stage2::export(&policy, &run).unwrap()).unwrap();
        assert_eq!(child.head, Head::from_theta(33, 32, &best.theta));
    }
}

/// Stopped at a checkpoint and run again, a likelihood-ratio run with validation ends in the
/// same state, curve and selected head as one that was never stopped.
#[test]
fn likelihood_ratio_stage2_resumes_bit_identically() {
    let policy = tiny_policy();
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("stage2-lr-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let ckpt = dir.join("run.json");
    let _ = std::fs::remove_file(&ckpt);
    let cfg = likelihood_ratio(Objective::paper_cpt(), 14);
    let straight = stage2::run(&policy, &cfg, None, &AtomicBool::new(false), |_| {}).unwrap();
    // Cancelled after update 11 (past a validation): the update in flight is dropped and the
    // state before it checkpointed, as a worker told to stop does.
    let cancel = AtomicBool::new(false);
    let stopped = stage2::run(&policy, &cfg, Some(&ckpt), &cancel, |p| {
        if p.update == 11 {
            cancel.store(true, std::sync::atomic::Ordering::Relaxed);
        }
    });
    assert!(stopped.is_err(), "the cancelled run stops");
    let mut resumed_from = None;
    let resumed = stage2::run(&policy, &cfg, Some(&ckpt), &AtomicBool::new(false), |p| {
        resumed_from.get_or_insert(p.resumed_from);
    })
    .unwrap();
    assert_eq!(resumed_from, Some(11));
    assert!(resumed.state == straight.state, "the resumed run diverged");
    assert_eq!(resumed.best, straight.best);
    assert_eq!(resumed.start_validation, straight.start_validation);
    let validations = |c: &stage2::Checkpoint| {
        c.curve
            .iter()
            .map(|p| (p.update.iteration, p.objective, p.validation))
            .collect::<Vec<_>>()
    };
    assert_eq!(validations(&resumed), validations(&straight));
    assert_eq!(
        stage2::export(&policy, &resumed).unwrap(),
        stage2::export(&policy, &straight).unwrap()
    );
}

/// The likelihood ratio differentiates the sampled policy: a greedy run is refused by name.
#[test]
fn likelihood_ratio_needs_sampled_actions() {
    let policy = tiny_policy();
    let cfg = Stage2Config {
        mode: ActionMode::Greedy,
        ..likelihood_ratio(Objective::MEAN, 2)
    };
    let e = stage2::run(&policy, &cfg, None, &AtomicBool::new(false), |_| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("mode must be sample"), "{e}");
}
