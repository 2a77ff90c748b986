//! Scenarios with static obstacles end to end: the robot's contact, pedestrians among pillars,
//! the presets, and how obstacles are drawn — each against a hand-worked answer.

use std::sync::Arc;

use cptrl_sim::walls::{ObstacleSpec, StaticGeometry};
use cptrl_sim::{
    Baseline, BaselineController, Disc, Env, Frame, Intensities, ObservationConfig, PedCount,
    Pedestrian, Renderer, ScenarioConfig, Scene, SimError, Termination, Vec2, World, run_episode,
};

/// The action "toward the goal" at 1 m/s in the default (arena-centred) frame.
fn toward_goal(cfg: &ScenarioConfig) -> usize {
    1 + (cfg.actions.headings / 4) * cfg.actions.speeds_mps.len() + 3
}

fn preset(name: &str) -> ScenarioConfig {
    let path = format!(
        "{}/../../configs/scenarios/{name}.json",
        env!("CARGO_MANIFEST_DIR")
    );
    let text = std::fs::read_to_string(&path).unwrap();
    let cfg: ScenarioConfig = serde_json::from_str(&text).unwrap();
    cfg.validate().unwrap();
    cfg
}

/// A square of half side `h` centred at the origin, one face square to the robot's path from
/// `start`: the robot (radius 0.3 m, 1 m/s) meets that face when its centre is h + 0.3 m from
/// the origin, after (5 − h − 0.3) s — a collision, there.
#[test]
fn a_robot_driving_into_an_obstacle_collides_when_its_edge_touches_it() {
    let seed = 11;
    let open = ScenarioConfig {
        peds: PedCount::Fixed(0),
        ..ScenarioConfig::default()
    };
    let mut world = World::new(Arc::new(open.clone())).unwrap();
    world.reset(seed).unwrap();
    let u = world.start().normalize();
    let w = Vec2::new(-u.y, u.x);
    let h = 0.5;
    let corners = [(1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0)]
        .map(|(a, b)| h * (a * u + b * w))
        .map(|p| [p.x, p.y]);
    let cfg = ScenarioConfig {
        obstacles: ObstacleSpec(vec![corners.to_vec()]),
        ..open
    };
    let mut world = World::new(Arc::new(cfg.clone())).unwrap();
    world.reset(seed).unwrap();
    let mut last = None;
    while last.is_none() {
        last = world.step(toward_goal(&cfg)).unwrap().termination;
    }
    assert_eq!(last, Some(Termination::Collision));
    let o = world.outcome().unwrap();
    assert!((o.time_s - (5.0 - h - 0.3)).abs() < 1e-9, "{}", o.time_s);
    let clearance = world.walls().clearance_m(world.robot());
    assert!((clearance - 0.3).abs() < 1e-9, "{clearance}");
}

/// Among the pillars, ORCA's obstacle lines keep every pedestrian's disc out of every pillar
/// (its centre at least a radius away at all times: 0.31 m, ORCA's radius, at the closest),
/// and spawns and goals are clear of them.
#[test]
fn pedestrians_walk_around_the_pillars() {
    let cfg = Arc::new(preset("pillars"));
    let mut env = Env::new(Arc::clone(&cfg)).unwrap();
    env.world_mut().set_recording(true);
    let mut worst = f64::INFINITY;
    for seed in 0..20 {
        let mut stop = BaselineController::new(Baseline::Stop);
        run_episode(&mut env, &mut stop, seed, |_| {}).unwrap();
        let walls = env.world().walls();
        for step in &env.world().trajectory().steps {
            for p in &step.peds {
                worst = worst.min(walls.clearance_m(*p));
            }
        }
        for p in env.world().pedestrians() {
            assert!(
                walls.clearance_m(p.goal) >= cfg.ped_radius_m,
                "goal {:?}",
                p.goal
            );
        }
    }
    assert!(
        worst >= cfg.ped_radius_m,
        "a pedestrian came {worst} m from a pillar"
    );
}

/// Every preset loads and validates, and its obstacles or crowd are in the way: the greedy baseline
/// (straight at the goal) collides in some of 40 episodes of each.
#[test]
fn the_presets_load_and_block_the_straight_line() {
    for name in ["pillars", "random-convex", "corridor", "doorway"] {
        let cfg = Arc::new(preset(name));
        let mut env = Env::new(Arc::clone(&cfg)).unwrap();
        let mut collisions = 0;
        for seed in 0..40 {
            let mut greedy = BaselineController::new(Baseline::Greedy);
            let o = run_episode(&mut env, &mut greedy, seed, |_| {}).unwrap();
            collisions += usize::from(o.outcome == Termination::Collision);
        }
        assert!(
            collisions > 0,
            "{name}: the straight line never hit anything"
        );
    }
}

#[test]
fn obstacles_that_block_the_start_or_leave_the_arena_are_refused() {
    let with = |ring: Vec<[f64; 2]>| ScenarioConfig {
        obstacles: ObstacleSpec(vec![ring]),
        ..ScenarioConfig::default()
    };
    let on_circle = with(vec![[4.9, -0.2], [5.3, -0.2], [5.3, 0.2], [4.9, 0.2]]);
    assert!(matches!(
        on_circle.validate(),
        Err(SimError::Obstacle { polygon: 0, .. })
    ));
    let outside = with(vec![[5.5, 3.0], [7.0, 3.0], [7.0, 4.0]]);
    assert!(outside.validate().is_err());
    let enclosing = with(vec![[-5.9, -0.5], [5.9, -0.5], [0.0, 5.9]]);
    assert!(enclosing.validate().is_err());
    let two_vertices = with(vec![[0.0, 0.0], [1.0, 0.0]]);
    assert!(two_vertices.validate().is_err());
}

/// The background's coverage ramp gives an obstacle its true area in pixels: a 1 m × 0.5 m
/// rectangle, turned 0.3 rad, covers 0.5 m² × (126 px / 12 m)² of "outside" intensity.
#[test]
fn an_obstacle_covers_its_area_in_pixels() {
    let (c, s) = (0.3f64.cos(), 0.3f64.sin());
    let rect = [(-0.5, -0.25), (0.5, -0.25), (0.5, 0.25), (-0.5, 0.25)]
        .map(|(x, y)| [1.3 + c * x - s * y, -0.7 + s * x + c * y]);
    let cfg = ScenarioConfig {
        arena: cptrl_sim::Arena::Circle { radius_m: 100.0 },
        start_goal_radius_m: 5.0,
        obstacles: ObstacleSpec(vec![rect.to_vec()]),
        observation: ObservationConfig {
            intensities: Intensities {
                free: 1.0,
                outside: 0.0,
                goal: 1.0,
                pedestrian: 1.0,
                robot: 1.0,
            },
            ..ObservationConfig::default()
        },
        ..ScenarioConfig::default()
    };
    let mut r = Renderer::for_scenario(&cfg).unwrap();
    let far = Disc {
        centre: Vec2::new(50.0, 50.0),
        radius_m: 0.1,
    };
    let scene = Scene {
        frame: Frame::identity(),
        robot: far,
        goal: far,
        peds: &[],
    };
    let mut out = vec![0.0; r.frame_len()];
    r.render(&scene, &mut out);
    let covered: f64 = out.iter().map(|&v| f64::from(1.0 - v)).sum();
    let want = 0.5 * (126.0f64 / 12.0).powi(2);
    assert!(
        (covered / want - 1.0).abs() < 0.01,
        "{covered} px vs {want}"
    );
    // The middle of the rectangle is wall, a metre away is floor.
    let px = |x: f64, y: f64| out[((6.0 - y) * 10.5) as usize * 126 + ((x + 6.0) * 10.5) as usize];
    assert_eq!(px(1.3, -0.7), 0.0);
    assert_eq!(px(1.3, 0.5), 1.0);
}

/// A pedestrian whose goal lies straight behind a wall: ORCA alone would press it against the
/// wall (its preferred velocity points into it), the roadmap takes it round an end and to the
/// goal — within the time the detour takes at its 1 m/s, plus slack for the corners.
#[test]
fn a_pedestrian_walks_round_a_wall_to_a_goal_behind_it() {
    let cfg = ScenarioConfig {
        peds: PedCount::Fixed(0),
        obstacles: ObstacleSpec(vec![vec![
            [-0.1, -2.0],
            [0.1, -2.0],
            [0.1, 2.0],
            [-0.1, 2.0],
        ]]),
        ..ScenarioConfig::default()
    };
    let mut world = World::new(Arc::new(cfg.clone())).unwrap();
    world.reset(3).unwrap();
    let goal = Vec2::new(3.0, 0.0);
    world.set_pedestrians(vec![Pedestrian {
        position: Vec2::new(-3.0, 0.0),
        velocity: Vec2::zeros(),
        goal,
    }]);
    // The detour: to the wall's end and back down, about 2·√(3² + 2.45²) ≈ 7.8 m.
    let mut reached = None;
    for step in 1..=60 {
        if world.step(0).unwrap().termination.is_some() {
            break;
        }
        if world.pedestrians()[0].goal != goal {
            reached = Some(step);
            break;
        }
    }
    let step = reached.expect("the pedestrian never reached its goal behind the wall");
    assert!(
        step as f64 * cfg.dt_s >= 7.5,
        "too fast for the detour: {step} steps"
    );
}

/// The doorway's route with no pedestrians, driven straight at the goal (1 m/s along +x): a
/// start within 0.3 m (the robot's radius) of the door's axis fits through the 1.2 m door and
/// arrives after 9 − 0.3 = 8.7 s (the goal's tolerance); one more than 0.6 + 0.3 m off it meets
/// the wall's face at x = −0.2 when its centre is at −0.5, after 4.5 − 0.5 = 4.0 s, having come
/// 4.0 m. Every start lies on the route's segment and every goal 9 m across from it.
#[test]
fn the_doorway_lets_the_robot_through_only_at_the_door() {
    let cfg = ScenarioConfig {
        peds: PedCount::Fixed(0),
        ..preset("doorway")
    };
    assert_eq!(cfg.full_progress_m(), 9.0);
    let mut env = Env::new(Arc::new(cfg)).unwrap();
    let (mut through, mut blocked) = (0, 0);
    for seed in 0..200 {
        let mut greedy = BaselineController::new(Baseline::Greedy);
        let o = run_episode(&mut env, &mut greedy, seed, |_| {}).unwrap();
        let (start, goal) = (env.world().start(), env.world().goal());
        assert_eq!(start.x, -4.5);
        assert!(start.y.abs() <= 3.0, "{start:?}");
        assert_eq!(goal - start, Vec2::new(9.0, 0.0));
        if start.y.abs() < 0.3 - 1e-9 {
            through += 1;
            assert_eq!(o.outcome, Termination::Goal, "start {start:?}");
            assert!((o.time_s - 8.7).abs() < 1e-9, "{}", o.time_s);
            assert!((o.progress_m - 9.0).abs() < 1e-9, "{}", o.progress_m);
        } else if start.y.abs() > 0.9 + 1e-9 {
            blocked += 1;
            assert_eq!(o.outcome, Termination::Collision, "start {start:?}");
            assert!((o.time_s - 4.0).abs() < 1e-9, "{}", o.time_s);
            assert!((o.progress_m - 4.0).abs() < 1e-9, "{}", o.progress_m);
        } else {
            // Between, the robot's disc meets a corner of the door frame.
            assert_eq!(o.outcome, Termination::Collision, "start {start:?}");
        }
    }
    assert!(
        through > 0 && blocked > 0,
        "{through} through, {blocked} blocked"
    );
}

/// In the corridor, pedestrians spawn and take their goals between the walls only, and ORCA
/// keeps them there: none is ever outside the 4 m wide corridor (|y| ≤ 2 − 0.3 m).
#[test]
fn the_corridor_keeps_its_crowd_between_the_walls() {
    let cfg = Arc::new(preset("corridor"));
    let mut env = Env::new(Arc::clone(&cfg)).unwrap();
    env.world_mut().set_recording(true);
    let mut widest: f64 = 0.0;
    for seed in 0..10 {
        let mut stop = BaselineController::new(Baseline::Stop);
        run_episode(&mut env, &mut stop, seed, |_| {}).unwrap();
        for step in &env.world().trajectory().steps {
            for p in &step.peds {
                widest = widest.max(p.y.abs());
            }
        }
        assert!(
            env.world()
                .pedestrians()
                .iter()
                .all(|p| p.goal.y.abs() <= 1.7)
        );
    }
    assert!(
        widest <= 2.0 - 0.3 + 1e-9,
        "a pedestrian was at |y| = {widest}"
    );
}

/// A route must keep its starts and goals inside the arena and clear of the obstacles.
#[test]
fn routes_that_leave_the_arena_or_meet_an_obstacle_are_refused() {
    let doorway = preset("doorway");
    let mut far = doorway.clone();
    far.route = cptrl_sim::RobotRoute::Across {
        from_m: [-4.5, -3.0],
        to_m: [-4.5, 3.0],
        across_m: [10.3, 0.0],
    };
    let e = far.validate().unwrap_err().to_string();
    assert!(e.contains("route"), "{e}");
    let mut shut = doorway.clone();
    shut.route = cptrl_sim::RobotRoute::Across {
        from_m: [-4.5, -3.0],
        to_m: [-4.5, 3.0],
        across_m: [4.4, 0.0],
    };
    assert!(matches!(
        shut.validate(),
        Err(SimError::Obstacle { polygon: 0, .. })
    ));
    let mut zero = doorway;
    zero.route = cptrl_sim::RobotRoute::Across {
        from_m: [-4.5, -3.0],
        to_m: [-4.5, 3.0],
        across_m: [0.0, 0.0],
    };
    assert!(
        zero.validate()
            .unwrap_err()
            .to_string()
            .contains("across_m")
    );
}
