//! CrowdSim speed: ORCA agent-steps/s at 10, 100 and 1,000 agents, on RVO2's Circle and Blocks,
//! and for 10 agents crossing a ring in the open and among the pillars; full environment steps/s with
//! rendering at 10 pedestrians, and the time to render one 126×126 frame.
//!
//! Reference in the same run: `python3 benches/rvo2_reference.py` times RVO2's C++ `doStep` on the
//! same scenarios (benches/README.md has the latest figures of both); CrowdNav's Python
//! environment steps at ~2.5 k/s.

use std::hint::black_box;
use std::sync::Arc;

use cptrl::sim::walls::Walls;
use cptrl::sim::{
    Baseline, BaselineController, Controller, Env, Obstacles, Orca, OrcaAgent, OrcaParams,
    Rvo2Example, ScenarioConfig, Vec2, World,
};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// `n` agents spread at CrowdSim's density (10 in a 6 m-radius disc), each walking to a random
/// point; the same layout as `rvo2_reference.py`'s.
fn crowd(n: usize) -> Vec<OrcaAgent> {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let half = 6.0 * (n as f64 / 10.0).sqrt();
    (0..n)
        .map(|_| {
            let p = Vec2::new(rng.random_range(-half..half), rng.random_range(-half..half));
            let g = Vec2::new(rng.random_range(-half..half), rng.random_range(-half..half));
            OrcaAgent {
                position: p,
                velocity: Vec2::zeros(),
                pref_velocity: (g - p).normalize(),
                radius_m: 0.31,
                max_speed_mps: 1.0,
            }
        })
        .collect()
}

/// 10 agents on a 4.5 m ring, each walking to the opposite point and back, with CrowdNav's ORCA
/// parameters; `rvo2_reference.py` times RVO2 on the same, in the open and among the pillars.
struct Ring {
    agents: Vec<OrcaAgent>,
    goals: Vec<Vec2>,
}

impl Ring {
    fn new() -> Self {
        let starts: Vec<Vec2> = (0..10)
            .map(|i| {
                let a = std::f64::consts::TAU * (i as f64 + 0.5) / 10.0;
                4.5 * Vec2::new(a.cos(), a.sin())
            })
            .collect();
        let agents = starts
            .iter()
            .map(|&position| OrcaAgent {
                position,
                velocity: Vec2::zeros(),
                pref_velocity: Vec2::zeros(),
                radius_m: 0.31,
                max_speed_mps: 1.0,
            })
            .collect();
        let goals = starts.iter().map(|&p| -p).collect();
        Self { agents, goals }
    }

    /// Toward each goal at up to 1 m/s (turning back within 0.3 m of it), then one ORCA step.
    fn step(&mut self, solver: &mut Orca, obstacles: &Obstacles, vel: &mut Vec<Vec2>) {
        for (a, goal) in self.agents.iter_mut().zip(&mut self.goals) {
            if (*goal - a.position).norm() < 0.3 {
                *goal = -*goal;
            }
            let to_goal = *goal - a.position;
            a.pref_velocity = to_goal / to_goal.norm().max(1.0);
        }
        solver.new_velocities(&self.agents, obstacles, &OrcaParams::default(), 0.25, vel);
        for (a, v) in self.agents.iter_mut().zip(vel.iter()) {
            a.velocity = *v;
            a.position += *v * 0.25;
        }
    }
}

fn orca(c: &mut Criterion) {
    let mut group = c.benchmark_group("orca");
    for n in [10, 100, 1000] {
        let mut agents = crowd(n);
        let (mut solver, mut vel, params) = (Orca::new(), Vec::new(), OrcaParams::default());
        group.throughput(Throughput::Elements(n as u64));
        group.bench_function(format!("agent_steps_{n}"), |b| {
            b.iter(|| {
                solver.new_velocities(&agents, &Obstacles::none(), &params, 0.25, &mut vel);
                for (a, v) in agents.iter_mut().zip(&vel) {
                    a.velocity = *v;
                    a.position += *v * 0.25;
                }
            })
        });
    }
    // RVO2's own examples, 100 agents each: the Circle without obstacles, Blocks among four
    // (`tests/rvo2/reference.py bench` times RVO2 on the same two).
    for (name, make) in [
        (
            "circle_100",
            (|| Rvo2Example::circle(100, 60.0)) as fn() -> Rvo2Example,
        ),
        ("blocks_100", || Rvo2Example::blocks(0)),
    ] {
        let mut ex = make();
        group.throughput(Throughput::Elements(100));
        group.bench_function(format!("agent_steps_{name}"), |b| {
            b.iter(|| {
                if ex.all_arrived() {
                    ex = make();
                }
                ex.step();
            })
        });
    }
    // What obstacles cost ORCA itself: the ring in the open and among the hall's pillars.
    let pillars = Walls::new(&scene("pillars").obstacles).unwrap().rings();
    for (name, obstacles) in [
        ("ring_10", Obstacles::none()),
        ("pillars_10", Obstacles::new(&pillars).unwrap()),
    ] {
        let (mut ring, mut solver, mut vel) = (Ring::new(), Orca::new(), Vec::new());
        group.throughput(Throughput::Elements(10));
        group.bench_function(format!("agent_steps_{name}"), |b| {
            b.iter(|| ring.step(&mut solver, &obstacles, &mut vel))
        });
    }
    group.finish();
}

fn env(c: &mut Criterion) {
    let cfg = Arc::new(ScenarioConfig::default());
    let mut group = c.benchmark_group("env");
    group.throughput(Throughput::Elements(1));
    let mut env = Env::new(Arc::clone(&cfg)).unwrap();
    let mut policy = BaselineController::new(Baseline::Random);
    let mut seed = 0;
    group.bench_function("step_rendered_10_peds", |b| {
        b.iter(|| {
            let a = policy.act(&env);
            if env.step(a).unwrap().termination.is_some() {
                seed += 1;
                env.reset(seed).unwrap();
            }
        })
    });
    let mut world = World::new(Arc::clone(&cfg)).unwrap();
    group.bench_function("step_unrendered_10_peds", |b| {
        b.iter(|| {
            if world.step(black_box(5)).unwrap().termination.is_some() {
                seed += 1;
                world.reset(seed).unwrap();
            }
        })
    });
    // The hall with pillars: obstacle ORCA, wall contact and a background drawn per episode.
    let pillars: ScenarioConfig =
        serde_json::from_str(include_str!("../configs/scenarios/pillars.json")).unwrap();
    let mut hall = Env::new(Arc::new(pillars)).unwrap();
    group.bench_function("step_rendered_10_peds_pillars", |b| {
        b.iter(|| {
            let a = policy.act(&hall);
            if hall.step(a).unwrap().termination.is_some() {
                seed += 1;
                hall.reset(seed).unwrap();
            }
        })
    });
    // What Stage 1 trains on (the cpu preset): a robot-centred 64×64 frame, so the background
    // is drawn every step, in the open arena and in each obstacle preset.
    let scenes = [
        ("open", ScenarioConfig::default()),
        ("pillars", scene("pillars")),
        ("random_convex", scene("random-convex")),
        ("corridor", scene("corridor")),
        ("doorway", scene("doorway")),
    ];
    for (name, mut scenario) in scenes {
        scenario.observation.width_px = 64;
        scenario.observation.height_px = 64;
        scenario.observation.frame = cptrl::sim::FrameMode::RobotCentred;
        let mut env = Env::new(Arc::new(scenario)).unwrap();
        group.bench_function(format!("step_robot_centred_64_{name}"), |b| {
            b.iter(|| {
                let a = policy.act(&env);
                if env.step(a).unwrap().termination.is_some() {
                    seed += 1;
                    env.reset(seed).unwrap();
                }
            })
        });
    }
    let mut renderer = cptrl::sim::Renderer::new(cfg.observation, cfg.arena);
    let mut discs = Vec::new();
    let mut frame = vec![0.0; renderer.frame_len()];
    world.reset(3).unwrap();
    group.bench_function("render_frame_126", |b| {
        b.iter(|| {
            let scene = world.scene(&mut discs);
            renderer.render(&scene, &mut frame);
            black_box(&frame);
        })
    });
    group.finish();
}

/// A preset of `configs/scenarios/`.
fn scene(name: &str) -> ScenarioConfig {
    let path = format!(
        "{}/configs/scenarios/{name}.json",
        env!("CARGO_MANIFEST_DIR")
    );
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

criterion_group!(benches, orca, env);
criterion_main!(benches);
