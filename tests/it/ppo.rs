//! Stage 1 end to end on a trivial scenario: PPO must improve on its random start.

use std::sync::atomic::AtomicBool;

use cptrl::policy::Policy;
use cptrl::sim::PedCount;
use cptrl::train::ppo::{self, PpoConfig, Preset};

/// With no pedestrians, walking up earns up to 1 − 0.02·9.7 ≈ 0.8; a uniform random policy
/// earns about −0.5 (it dawdles until the 25 s timeout). A few dozen small updates must move the
/// policy clearly toward the goal.
#[test]
fn ppo_improves_on_an_empty_arena_and_exports_a_conforming_policy() {
    let cfg = PpoConfig {
        preset: Preset::Tiny,
        total_steps: 16 * 16 * 40,
        envs: 16,
        window: 16,
        minibatch: 64,
        lr: 1e-3,
        peds: PedCount::Fixed(0),
        eval_every: 0,
        ..PpoConfig::default()
    };
    let run = ppo::train(&cfg, None, 10, &AtomicBool::new(false), |_| {}).unwrap();
    assert_eq!(run.curve.len(), 40);
    let progress_rate = |points: &[ppo::CurvePoint]| {
        // Reward per environment step, over the rollouts of these updates: robust to how many
        // episodes happened to finish.
        let total: f64 = points
            .iter()
            .filter_map(|p| p.mean_reward.map(|r| r * p.episodes as f64))
            .sum();
        let episodes: usize = points.iter().map(|p| p.episodes).sum();
        total / episodes.max(1) as f64
    };
    let (early, late) = (
        progress_rate(&run.curve[..5]),
        progress_rate(&run.curve[35..]),
    );
    assert!(
        late > early + 0.2,
        "mean episode reward {early:.3} -> {late:.3}"
    );
    let policy = Policy::from_bytes(&ppo::export_run(&run).unwrap()).unwrap();
    assert_eq!(policy.file.lineage().stage, "stage1");
    assert_eq!((policy.file.height_px(), policy.file.features()), (32, 32));
}

/// Six updates of the tiny network on 8 environments × 8 steps, two pedestrians.
fn six_tiny_updates() -> PpoConfig {
    PpoConfig {
        preset: Preset::Tiny,
        total_steps: 8 * 8 * 6,
        envs: 8,
        window: 8,
        minibatch: 32,
        epochs: 2,
        peds: PedCount::Fixed(2),
        eval_every: 0,
        ..PpoConfig::default()
    }
}

/// A curve point without its wall-clock fields, which no two runs share.
fn untimed(p: &ppo::CurvePoint) -> ppo::CurvePoint {
    ppo::CurvePoint {
        steps_per_s: 0.0,
        network_share: 0.0,
        ..p.clone()
    }
}

/// `stop_at_steps` ends the run early without changing its schedule: the stopped run is the
/// first part of the full one, update for update, and its learning rate follows the full
/// horizon's linear decay.
#[test]
fn a_stopped_run_is_the_prefix_of_the_full_schedule() {
    let full = six_tiny_updates();
    let stopped = PpoConfig {
        // Not a multiple of the 64-step batch: the run finishes the update it is in.
        stop_at_steps: Some(8 * 8 * 2 + 1),
        ..full.clone()
    };
    assert_eq!((full.run_updates(), stopped.run_updates()), (6, 3));
    let never = AtomicBool::new(false);
    let a = ppo::train(&full, None, 100, &never, |_| {}).unwrap();
    let b = ppo::train(&stopped, None, 100, &never, |_| {}).unwrap();
    assert_eq!((a.curve.len(), b.curve.len()), (6, 3));
    for (k, (x, y)) in a.curve.iter().zip(&b.curve).enumerate() {
        assert_eq!(untimed(x), untimed(y), "update {}", k + 1);
        let want = full.lr * (1.0 - k as f64 / 6.0);
        assert!((y.lr - want).abs() < 1e-15, "lr {} vs {want}", y.lr);
    }
    assert_eq!(
        b.next_seed,
        a.curve[..3].iter().map(|p| p.episodes as u64).sum::<u64>() + 8
    );
}

/// A run stopped after three updates and resumed from its checkpoint makes the updates the
/// uninterrupted run makes, bit for bit: the checkpoint brings back the weights, Adam's moments
/// and every episode in progress (replayed from its seed and actions).
#[test]
fn a_resumed_run_is_the_uninterrupted_run_bit_for_bit() {
    let full = six_tiny_updates();
    let never = AtomicBool::new(false);
    let uninterrupted = ppo::train(&full, None, 100, &never, |_| {}).unwrap();

    let path = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("ppo-resume-{}.json", std::process::id()));
    let _ = std::fs::remove_file(&path);
    let first_half = PpoConfig {
        stop_at_steps: Some(8 * 8 * 3),
        ..full.clone()
    };
    let stopped = ppo::train(&first_half, Some(&path), 100, &never, |_| {}).unwrap();
    assert_eq!(stopped.curve.len(), 3);
    // 24 steps into episodes of up to 25 s: the resume lands mid-episode.
    assert!(stopped.episodes.iter().any(|t| !t.actions.is_empty()));
    assert!(stopped.adam.is_some());
    // The control: the same checkpoint without Adam's state resumes into another run, so the
    // equalities below are the moments' doing (burn's record of them is not byte-stable: its
    // tensors are laid out in a different order per process, so it is not compared as bytes).
    let forgetful = path.with_extension("no-adam.json");
    let mut no_adam: ppo::Checkpoint =
        serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    no_adam.adam = None;
    std::fs::write(&forgetful, serde_json::to_vec(&no_adam).unwrap()).unwrap();
    let fresh_moments = ppo::train(&full, Some(&forgetful), 100, &never, |_| {}).unwrap();
    std::fs::remove_file(&forgetful).unwrap();
    assert_ne!(fresh_moments.weights, uninterrupted.weights);

    let resumed = ppo::train(&full, Some(&path), 100, &never, |_| {}).unwrap();
    std::fs::remove_file(&path).unwrap();

    assert_eq!(resumed.curve.len(), 6);
    for (k, (x, y)) in uninterrupted.curve.iter().zip(&resumed.curve).enumerate() {
        assert_eq!(untimed(x), untimed(y), "update {}", k + 1);
    }
    assert_eq!(resumed.weights, uninterrupted.weights);
    assert_eq!(resumed.episodes, uninterrupted.episodes);
    assert_eq!(resumed.next_seed, uninterrupted.next_seed);
}

/// Another backend (a second implementation of every layer, of the loss's gradients and of
/// Adam) makes flex's first update: from the same weights and the same rollout (its actions are
/// sampled from the same logits), the losses agree to float rounding and the updated weights
/// to a hundredth of the step Adam takes.
#[cfg(any(feature = "tch", feature = "wgpu"))]
fn makes_the_first_update_flex_makes(backend: ppo::Backend) {
    let flex = PpoConfig {
        preset: Preset::Tiny,
        total_steps: 8 * 8,
        envs: 8,
        window: 8,
        minibatch: 64,
        epochs: 1,
        peds: PedCount::Fixed(2),
        eval_every: 0,
        ..PpoConfig::default()
    };
    let other = PpoConfig {
        backend,
        ..flex.clone()
    };
    let never = AtomicBool::new(false);
    let a = ppo::train(&flex, None, 100, &never, |_| {}).unwrap();
    let b = ppo::train(&other, None, 100, &never, |_| {}).unwrap();
    let (x, y) = (&a.curve[0], &b.curve[0]);
    assert_eq!((x.episodes, x.mean_reward), (y.episodes, y.mean_reward));
    for (name, p, q) in [
        ("policy loss", x.policy_loss, y.policy_loss),
        ("value loss", x.value_loss, y.value_loss),
        ("entropy", x.entropy, y.entropy),
    ] {
        assert!(
            (p - q).abs() <= 1e-5 * (1.0 + p.abs()),
            "{backend} {name}: {p} vs {q}"
        );
    }
    let all = |w: &cptrl::policy::build::CnnWeights| {
        let mut v: Vec<f32> = vec![];
        for (p, q) in w.convs.iter().chain([&w.fc, &w.policy, &w.value]) {
            v.extend(&p.data);
            v.extend(&q.data);
        }
        v
    };
    let worst = all(&a.weights)
        .iter()
        .zip(all(&b.weights))
        .map(|(u, v)| (u - v).abs())
        .fold(0.0f32, f32::max);
    assert!(
        f64::from(worst) < 0.01 * flex.lr,
        "{backend}: weights differ by up to {worst}"
    );
}

#[cfg(feature = "tch")]
#[test]
fn libtorch_makes_the_first_update_flex_makes() {
    makes_the_first_update_flex_makes(ppo::Backend::Libtorch);
}

/// On a machine without a GPU this runs on Mesa's lavapipe (Debian's `mesa-vulkan-drivers`).
#[cfg(feature = "wgpu")]
#[test]
fn wgpu_makes_the_first_update_flex_makes() {
    makes_the_first_update_flex_makes(ppo::Backend::Wgpu);
}
