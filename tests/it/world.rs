//! CrowdSim semantics end to end: termination, reward arithmetic, spawning, rendering and
//! determinism, each against a hand-worked or closed-form answer.

use std::sync::Arc;

use cptrl::sim::{
    ActionSet, Baseline, BaselineController, Env, FrameMode, Intensities, PedCount, Pedestrian,
    ScenarioConfig, Termination, Vec2, World, run_episode,
};
use proptest::prelude::*;
use rayon::prelude::*;

fn scenario(peds: u32) -> ScenarioConfig {
    ScenarioConfig {
        peds: PedCount::Fixed(peds),
        ..ScenarioConfig::default()
    }
}

/// The action "up" (toward the goal in the default frame) at speed index `s`.
fn up(cfg: &ScenarioConfig, s: usize) -> usize {
    1 + (cfg.actions.headings / 4) * cfg.actions.speeds_mps.len() + s
}

#[test]
fn a_straight_unobstructed_run_earns_one_minus_the_time_penalty() {
    let cfg = scenario(0);
    let mut world = World::new(Arc::new(cfg.clone())).unwrap();
    world.reset(42).unwrap();
    let (mut total, mut steps) = (0.0, 0);
    loop {
        let r = world.step(up(&cfg, 3)).unwrap();
        total += r.reward;
        steps += 1;
        if let Some(t) = r.termination {
            assert_eq!(t, Termination::Goal);
            break;
        }
    }
    let o = world.outcome().unwrap();
    // 10 m at 1 m/s, done when the centre is 0.3 m from the goal: T = 9.7 s, in the 39th step.
    assert_eq!(steps, 39);
    assert!((o.time_s - 9.7).abs() < 1e-9, "{}", o.time_s);
    assert!(
        (o.reward - (1.0 - 0.02 * 9.7)).abs() < 1e-12,
        "{}",
        o.reward
    );
    assert!((total - o.reward).abs() < 1e-12);
    assert!(o.success && (o.progress_m - 10.0).abs() < 1e-12);
    assert!((o.velocity_mps - 10.0 / 9.7).abs() < 1e-9);
}

#[test]
fn standing_still_times_out_at_the_limit() {
    let cfg = scenario(0);
    let mut env = Env::new(Arc::new(cfg)).unwrap();
    let o = run_episode(
        &mut env,
        &mut BaselineController::new(Baseline::Stop),
        5,
        |_| {},
    )
    .unwrap();
    assert_eq!(o.outcome, Termination::Timeout);
    assert_eq!(o.steps, 100);
    assert!((o.time_s - 25.0).abs() < 1e-9);
    assert!((o.reward + 0.5).abs() < 1e-12);
    assert!(!o.success);
}

#[test]
fn walking_into_an_oncoming_pedestrian_collides_at_the_closed_form_time() {
    let cfg = scenario(0);
    let mut world = World::new(Arc::new(cfg.clone())).unwrap();
    world.reset(7).unwrap();
    let dir = (world.goal() - world.start()).normalize();
    // 3 m ahead, walking at 1 m/s straight at the robot (its goal is behind the robot).
    let ped = world.start() + 3.0 * dir;
    world.set_pedestrians(vec![Pedestrian {
        position: ped,
        velocity: -dir,
        goal: world.start() - 0.5 * dir,
    }]);
    let mut result = None;
    for _ in 0..20 {
        let r = world.step(up(&cfg, 3)).unwrap();
        if r.termination.is_some() {
            result = r.termination;
            break;
        }
    }
    assert_eq!(result, Some(Termination::Collision));
    let o = world.outcome().unwrap();
    // Closing at 2 m/s over a gap of 3 − 0.6 m: contact after 1.2 s.
    // (ORCA's f32 arithmetic rounds the pedestrian's velocity at 1e-8.)
    assert!((o.time_s - 1.2).abs() < 1e-6, "{}", o.time_s);
    assert!((o.reward - (0.1 * 1.2 - 0.02 * 1.2)).abs() < 1e-6);
}

#[test]
fn a_very_fast_robot_cannot_step_through_a_pedestrian() {
    let cfg = ScenarioConfig {
        actions: ActionSet {
            speeds_mps: vec![10.0],
            headings: 8,
        },
        ped_pref_speed_mps: 1e-3,
        ..scenario(0)
    };
    let mut world = World::new(Arc::new(cfg.clone())).unwrap();
    world.reset(3).unwrap();
    let dir = (world.goal() - world.start()).normalize();
    let ped = world.start() + 1.3 * dir;
    world.set_pedestrians(vec![Pedestrian {
        position: ped,
        velocity: Vec2::zeros(),
        goal: ped + 3.0 * dir,
    }]);
    // One step moves the robot 2.5 m: from 1.3 m before the pedestrian to 1.2 m past it.
    let r = world.step(up(&cfg, 0)).unwrap();
    assert_eq!(r.termination, Some(Termination::Collision));
    let t = world.time_s();
    assert!((t - 0.07).abs() < 1e-3, "contact after {t} s");
}

#[test]
fn pedestrian_counts_come_from_the_range_and_spawns_keep_their_clearance() {
    let cfg = ScenarioConfig {
        peds: PedCount::Range { min: 11, max: 15 },
        ..ScenarioConfig::default()
    };
    let mut world = World::new(Arc::new(cfg.clone())).unwrap();
    let mut seen = [0u32; 16];
    for seed in 0..300 {
        world.reset(seed).unwrap();
        let peds = world.pedestrians();
        seen[peds.len()] += 1;
        for (i, p) in peds.iter().enumerate() {
            assert!((p.position - world.start()).norm() >= 0.3 + 0.3 + 1.0 - 1e-12);
            assert!(cfg.arena.clearance_m(p.position) >= 0.3 - 1e-12);
            for q in &peds[..i] {
                assert!((p.position - q.position).norm() >= 0.6 + 0.1 - 1e-12);
            }
        }
        assert!(
            (world.goal() + world.start()).norm() < 1e-12
                && (world.start().norm() - 5.0).abs() < 1e-12
        );
    }
    assert_eq!(seen[..11].iter().sum::<u32>(), 0);
    assert!(seen[11..].iter().all(|&c| c > 30), "{seen:?}");
}

#[test]
fn the_arena_centred_frame_shows_the_start_at_the_bottom_and_the_goal_at_the_top() {
    let mut cfg = scenario(0);
    cfg.observation.intensities = Intensities {
        free: 0.0,
        outside: 0.0,
        goal: 0.5,
        pedestrian: 0.0,
        robot: 1.0,
    };
    let mut env = Env::new(Arc::new(cfg)).unwrap();
    for seed in [1, 2, 3] {
        env.reset(seed).unwrap();
        let frame = env.newest_frame();
        // Coverage-weighted centroid of the bottom half (where the robot must be) and of the top
        // half (the goal); nothing else is drawn.
        let centroid = |rows: std::ops::Range<usize>| {
            let (mut sx, mut sy, mut sw) = (0.0, 0.0, 0.0);
            for row in rows {
                for col in 0..126 {
                    let w = frame[row * 126 + col] as f64;
                    sx += (col as f64 + 0.5) * w;
                    sy += (row as f64 + 0.5) * w;
                    sw += w;
                }
            }
            (sx / sw, sy / sw)
        };
        // 10.5 px per metre; the start 5 m below the centre, the goal 5 m above.
        let (rx, ry) = centroid(63..126);
        let (gx, gy) = centroid(0..63);
        assert!(
            (rx - 63.0).abs() < 0.05 && (ry - (63.0 + 52.5)).abs() < 0.05,
            "robot at ({rx}, {ry})"
        );
        assert!(
            (gx - 63.0).abs() < 0.05 && (gy - (63.0 - 52.5)).abs() < 0.05,
            "goal at ({gx}, {gy})"
        );
    }
}

#[test]
fn the_robot_centred_frame_keeps_the_robot_in_the_middle() {
    let mut cfg = scenario(3);
    cfg.observation.frame = FrameMode::RobotCentred;
    cfg.observation.intensities = Intensities {
        free: 0.0,
        outside: 0.0,
        goal: 0.0,
        pedestrian: 0.0,
        robot: 1.0,
    };
    let mut env = Env::new(Arc::new(cfg.clone())).unwrap();
    env.reset(9).unwrap();
    for _ in 0..5 {
        env.step(up(&cfg, 1)).unwrap();
    }
    let frame = env.newest_frame();
    let (mut sx, mut sy, mut sw) = (0.0, 0.0, 0.0);
    for (k, &v) in frame.iter().enumerate() {
        sx += ((k % 126) as f64 + 0.5) * v as f64;
        sy += ((k / 126) as f64 + 0.5) * v as f64;
        sw += v as f64;
    }
    assert!((sx / sw - 63.0).abs() < 0.05 && (sy / sw - 63.0).abs() < 0.05);
}

fn outcome_and_trajectory(seed: u64, policy: Baseline) -> (String, String) {
    let mut env = Env::new(Arc::new(scenario(10))).unwrap();
    env.world_mut().set_recording(true);
    let o = run_episode(&mut env, &mut BaselineController::new(policy), seed, |_| {}).unwrap();
    (
        serde_json::to_string(&o).unwrap(),
        serde_json::to_string(env.world().trajectory()).unwrap(),
    )
}

#[test]
fn the_same_seed_replays_bit_for_bit_on_any_thread() {
    let seeds: Vec<u64> = (100..116).collect();
    let sequential: Vec<_> = seeds
        .iter()
        .map(|&s| outcome_and_trajectory(s, Baseline::Random))
        .collect();
    let parallel: Vec<_> = seeds
        .par_iter()
        .map(|&s| outcome_and_trajectory(s, Baseline::Random))
        .collect();
    assert_eq!(sequential, parallel);
    let distinct: std::collections::HashSet<_> = sequential.iter().map(|(o, _)| o).collect();
    assert_eq!(
        distinct.len(),
        seeds.len(),
        "different seeds give different episodes"
    );
}

#[test]
fn observations_replay_bit_for_bit() {
    let run = || {
        let mut env = Env::new(Arc::new(scenario(10))).unwrap();
        let mut frames = Vec::new();
        run_episode(
            &mut env,
            &mut BaselineController::new(Baseline::Greedy),
            77,
            |e| {
                let mut obs = vec![0.0; e.config().observation.len()];
                e.write_observation(&mut obs);
                frames.push(obs.iter().map(|v| v.to_bits()).collect::<Vec<_>>());
            },
        )
        .unwrap();
        frames
    };
    assert_eq!(run(), run());
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]

    /// For any seed and any action sequence: everyone stays inside the walls, the step rewards
    /// add up to the episode's, and the episode reward is `0.1·progress − 0.02·T` exactly.
    #[test]
    fn episodes_keep_their_invariants(seed in any::<u64>(), actions in proptest::collection::vec(0usize..33, 100)) {
        let cfg = scenario(10);
        let mut world = World::new(Arc::new(cfg.clone())).unwrap();
        world.reset(seed).unwrap();
        let mut total = 0.0;
        for &a in &actions {
            let r = world.step(a).unwrap();
            total += r.reward;
            prop_assert!(cfg.arena.clearance_m(world.robot()) >= 0.3 - 1e-9);
            for p in world.pedestrians() {
                prop_assert!(cfg.arena.clearance_m(p.position) >= 0.3 - 1e-9);
            }
            if r.termination.is_some() { break; }
        }
        let o = world.outcome().expect("100 steps reach the time limit");
        prop_assert!((o.reward - total).abs() < 1e-9);
        prop_assert!((o.reward - (0.1 * o.progress_m - 0.02 * o.time_s)).abs() < 1e-9);
        prop_assert!(o.time_s <= 25.0 + 1e-9);
    }
}

#[test]
fn the_greedy_baseline_beats_standing_still_and_random() {
    let cfg = Arc::new(scenario(10));
    let mut env = Env::new(cfg).unwrap();
    let mean = |env: &mut Env, b: Baseline| {
        let mut c = BaselineController::new(b);
        (0..60)
            .map(|s| run_episode(env, &mut c, s, |_| {}).unwrap().reward)
            .sum::<f64>()
            / 60.0
    };
    let (greedy, stop, random) = (
        mean(&mut env, Baseline::Greedy),
        mean(&mut env, Baseline::Stop),
        mean(&mut env, Baseline::Random),
    );
    assert!(
        greedy > stop && greedy > random,
        "greedy {greedy}, stop {stop}, random {random}"
    );
}

/// Regression (found by `episodes_keep_their_invariants`, seed 1297118504219347170): a collision
/// during a step whose straight path had already crossed the wall left the robot outside it.
#[test]
fn a_collision_near_the_wall_leaves_the_robot_inside() {
    let cfg = scenario(10);
    let mut world = World::new(Arc::new(cfg.clone())).unwrap();
    for seed in [1297118504219347170u64, 1, 2, 3] {
        world.reset(seed).unwrap();
        for k in 0..100 {
            // Alternate hard pushes toward different walls.
            let r = world.step([8, 3, 20, 28][k % 4]).unwrap();
            assert!(
                cfg.arena.clearance_m(world.robot()) >= 0.3 - 1e-9,
                "seed {seed} step {k}"
            );
            if r.termination.is_some() {
                break;
            }
        }
    }
}
