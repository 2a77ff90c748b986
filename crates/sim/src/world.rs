//! The crowd world: spawning from a seed, one step of robot and pedestrians, termination and
//! reward. State is explicit and owned; every random draw comes from the world's own generator,
//! seeded by the scenario seed, so a seed and an action sequence replay bit for bit.

use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::SimError;
use super::config::{FrameMode, ScenarioConfig};
use super::geom::{Arena, Vec2, first_contact_s};
use super::orca::{Obstacles, Orca, OrcaAgent};
use super::render::{Disc, Frame, Scene};
use super::roadmap::{Roadmap, Route};
use super::walls::{StaticGeometry, Walls};

/// Spawn attempts per pedestrian before the scenario is declared too crowded.
const SPAWN_ATTEMPTS: usize = 10_000;

/// How an episode ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Termination {
    Goal,
    Collision,
    Timeout,
}

/// What one step did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepResult {
    /// `−C_time·Δt + C_progress·(d_{t−1} − d_t)`.
    pub reward: f64,
    /// Set when this step ended the episode.
    pub termination: Option<Termination>,
}

/// One pedestrian: moved by ORCA toward its goal, blind to the robot.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Pedestrian {
    pub position: Vec2,
    pub velocity: Vec2,
    pub goal: Vec2,
}

/// The per-episode record (paper Tables 1–2 are statistics of these).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeOutcome {
    pub seed: u64,
    pub peds: u32,
    pub steps: u32,
    /// Episode duration T (s); a goal or collision ends it at the instant of contact.
    pub time_s: f64,
    /// Total (undiscounted) reward.
    pub reward: f64,
    /// `d_0 − d_T` (m), with `d_T = 0` on reaching the goal.
    pub progress_m: f64,
    /// Average velocity toward the goal, `progress / T` (paper eq. 5).
    pub velocity_mps: f64,
    pub outcome: Termination,
    /// Reached the goal without a collision.
    pub success: bool,
}

/// Every agent's position after each step, for replay.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Trajectory {
    pub start: Vec2,
    pub goal: Vec2,
    pub robot_radius_m: f64,
    pub ped_radius_m: f64,
    /// The scenario's obstacles (counterclockwise polygons, m); left out when there are none.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub obstacles: Vec<Vec<Vec2>>,
    /// Entry 0 is the state at reset.
    pub steps: Vec<TrajectoryStep>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryStep {
    pub time_s: f64,
    /// The action that led here (`None` at reset).
    pub action: Option<usize>,
    pub robot: Vec2,
    pub peds: Vec<Vec2>,
}

/// A CrowdSim episode in progress.
#[derive(Debug)]
pub struct World {
    cfg: Arc<ScenarioConfig>,
    rng: ChaCha8Rng,
    seed: u64,
    start: Vec2,
    goal: Vec2,
    robot: Vec2,
    peds: Vec<Pedestrian>,
    arena_frame: Frame,
    time_s: f64,
    steps: u32,
    reward: f64,
    dist_m: f64,
    done: Option<Termination>,
    record: bool,
    trajectory: Trajectory,
    orca: Orca,
    orca_agents: Vec<OrcaAgent>,
    new_velocities: Vec<Vec2>,
    /// The scenario's obstacles: as the robot and spawning meet them, and as ORCA does.
    walls: Walls,
    orca_obstacles: Obstacles,
    /// The pedestrians' way around the obstacles, and each one's route to its goal.
    roadmap: Roadmap,
    routes: Vec<Option<Route>>,
    /// Reused by every pedestrian's [`Roadmap::heading`].
    heading_scratch: Vec<f64>,
}

impl World {
    /// A world for this scenario; call [`World::reset`] before stepping.
    pub fn new(cfg: Arc<ScenarioConfig>) -> Result<Self, SimError> {
        cfg.validate()?;
        let walls = Walls::new(&cfg.obstacles)?;
        let orca_obstacles = Obstacles::new(&walls.rings())?;
        let roadmap = Roadmap::new(&walls, &orca_obstacles, &cfg.arena, cfg.ped_radius_m);
        let mut world = Self {
            cfg,
            rng: ChaCha8Rng::seed_from_u64(0),
            seed: 0,
            start: Vec2::zeros(),
            goal: Vec2::zeros(),
            robot: Vec2::zeros(),
            peds: Vec::new(),
            arena_frame: Frame::identity(),
            time_s: 0.0,
            steps: 0,
            reward: 0.0,
            dist_m: 0.0,
            done: None,
            record: false,
            trajectory: Trajectory::default(),
            orca: Orca::new(),
            orca_agents: Vec::new(),
            new_velocities: Vec::new(),
            walls,
            orca_obstacles,
            roadmap,
            routes: Vec::new(),
            heading_scratch: Vec::new(),
        };
        world.reset(0)?;
        Ok(world)
    }

    /// Keep every agent's position per step from the next reset on.
    pub fn set_recording(&mut self, on: bool) {
        self.record = on;
    }

    /// Starts the episode of `seed`: pedestrian count (when a range), robot start and goal (an
    /// angle on the circle, or a point of the route's start segment), then each pedestrian's
    /// position and goal, drawn in that order from the seed's generator.
    pub fn reset(&mut self, seed: u64) -> Result<(), SimError> {
        let cfg = Arc::clone(&self.cfg);
        self.rng = ChaCha8Rng::seed_from_u64(seed);
        self.seed = seed;
        // A new episode is a new ORCA scene: nothing of the last one's agent order is kept.
        self.orca.reset();
        let (min, max) = cfg.peds.bounds();
        let n = self.rng.random_range(min..=max) as usize;
        (self.start, self.goal) = match cfg.route.segments() {
            None => {
                let angle = self.rng.random_range(0.0..std::f64::consts::TAU);
                let start = cfg.start_goal_radius_m * Vec2::new(angle.cos(), angle.sin());
                (start, -start)
            }
            Some([(a, b), (goal_a, _)]) => {
                let u: f64 = self.rng.random();
                let start = a + u * (b - a);
                (start, start + (goal_a - a))
            }
        };
        self.robot = self.start;
        self.arena_frame = Frame::looking_along(Vec2::zeros(), self.goal - self.start);
        self.peds.clear();
        let min_robot = cfg.robot_radius_m + cfg.ped_radius_m + cfg.spawn_gap_robot_m;
        let min_ped = 2.0 * cfg.ped_radius_m + cfg.spawn_gap_ped_m;
        let min_wall = cfg.ped_radius_m + cfg.spawn_gap_ped_m;
        for i in 0..n {
            let position = (0..SPAWN_ATTEMPTS)
                .map(|_| sample_inside(&cfg.arena, cfg.ped_radius_m, &mut self.rng))
                .find(|p| {
                    (p - self.start).norm() >= min_robot
                        && self.peds.iter().all(|q| (p - q.position).norm() >= min_ped)
                        && self.walls.clearance_m(*p) >= min_wall
                })
                .ok_or(SimError::Crowded {
                    placed: i,
                    wanted: n,
                })?;
            let goal = self.sample_goal(position);
            self.peds.push(Pedestrian {
                position,
                velocity: Vec2::zeros(),
                goal,
            });
        }
        self.plan_routes();
        self.time_s = 0.0;
        self.steps = 0;
        self.reward = 0.0;
        self.dist_m = (self.goal - self.robot).norm();
        self.done = None;
        self.trajectory = Trajectory {
            start: self.start,
            goal: self.goal,
            robot_radius_m: cfg.robot_radius_m,
            ped_radius_m: cfg.ped_radius_m,
            obstacles: if self.record {
                self.walls.rings()
            } else {
                Vec::new()
            },
            steps: Vec::new(),
        };
        self.record_step(None);
        Ok(())
    }

    /// Replaces the pedestrians right after a reset (positions, velocities and goals in the world
    /// frame): for hand-built situations and for replaying a scene observed elsewhere.
    pub fn set_pedestrians(&mut self, peds: Vec<Pedestrian>) {
        self.peds = peds;
        self.plan_routes();
        self.trajectory.steps.clear();
        self.record_step(None);
    }

    /// The robot's velocity (m/s) for `action`, in the observation frame.
    pub fn action_velocity(&self, action: usize) -> Result<Vec2, SimError> {
        self.cfg
            .actions
            .velocity_mps(action)
            .ok_or(SimError::Action {
                action,
                actions: self.cfg.num_actions(),
            })
    }

    /// Advances one step with the robot taking `action`.
    pub fn step(&mut self, action: usize) -> Result<StepResult, SimError> {
        if self.done.is_some() {
            return Err(SimError::EpisodeOver);
        }
        let cfg = Arc::clone(&self.cfg);
        let robot_vel = self.frame().dir_to_world(self.action_velocity(action)?);
        self.plan_pedestrians(&cfg);
        // Events are found from everyone's positions before anyone moves.
        let event = self.first_event(&cfg, robot_vel);
        self.move_pedestrians(&cfg);
        let (elapsed, termination) = self.move_robot(&cfg, robot_vel, event);
        self.time_s += elapsed;
        self.steps += 1;
        let dist = if termination == Some(Termination::Goal) {
            0.0
        } else {
            (self.goal - self.robot).norm()
        };
        let reward = -cfg.c_time_per_s * elapsed + cfg.c_progress_per_m * (self.dist_m - dist);
        self.dist_m = dist;
        self.reward += reward;
        let termination =
            termination.or_else(|| (self.steps >= cfg.max_steps()).then_some(Termination::Timeout));
        self.done = termination;
        self.record_step(Some(action));
        Ok(StepResult {
            reward,
            termination,
        })
    }

    /// ORCA's new velocity for every pedestrian, toward its route's next waypoint, into
    /// `self.new_velocities`.
    fn plan_pedestrians(&mut self, cfg: &ScenarioConfig) {
        self.orca_agents.clear();
        let (roadmap, obstacles) = (&self.roadmap, &self.orca_obstacles);
        let scratch = &mut self.heading_scratch;
        self.orca_agents
            .extend(self.peds.iter().zip(&mut self.routes).map(|(p, route)| {
                let target = roadmap.heading((p.position, p.goal), route, obstacles, scratch);
                let to_target = target - p.position;
                let d = to_target.norm();
                // Full speed toward a waypoint; slowing into the goal itself, as always.
                let pref = if d > cfg.ped_pref_speed_mps || (target != p.goal && d > 0.0) {
                    to_target * (cfg.ped_pref_speed_mps / d)
                } else {
                    to_target
                };
                OrcaAgent {
                    position: p.position,
                    velocity: p.velocity,
                    pref_velocity: pref,
                    radius_m: cfg.ped_radius_m + cfg.orca.radius_margin_m,
                    max_speed_mps: cfg.ped_pref_speed_mps,
                }
            }));
        self.orca.new_velocities(
            &self.orca_agents,
            &self.orca_obstacles,
            &cfg.orca,
            cfg.dt_s,
            &mut self.new_velocities,
        );
    }

    /// The step's first event, from the straight-line motion of every agent: the time into
    /// the step and what it is. A collision at the same instant as arrival counts: contact is
    /// the worse reading.
    fn first_event(&self, cfg: &ScenarioConfig, robot_vel: Vec2) -> Option<(f64, Termination)> {
        let dt = cfg.dt_s;
        let reach = cfg.robot_radius_m + cfg.ped_radius_m;
        let t_goal = first_contact_s(self.robot - self.goal, robot_vel, cfg.goal_tolerance_m, dt);
        let t_hit = self
            .peds
            .iter()
            .zip(&self.new_velocities)
            .filter_map(|(p, v)| first_contact_s(self.robot - p.position, robot_vel - v, reach, dt))
            .chain(
                self.walls
                    .first_contact_s(self.robot, robot_vel, cfg.robot_radius_m, dt),
            )
            .min_by(f64::total_cmp);
        match (t_goal, t_hit) {
            (Some(g), Some(h)) if g < h => Some((g, Termination::Goal)),
            (_, Some(h)) => Some((h, Termination::Collision)),
            (Some(g), None) => Some((g, Termination::Goal)),
            (None, None) => None,
        }
    }

    /// Pedestrians take their new velocities for a whole step; one at its goal gets a new one.
    fn move_pedestrians(&mut self, cfg: &ScenarioConfig) {
        let dt = cfg.dt_s;
        for (p, &v) in self.peds.iter_mut().zip(&self.new_velocities) {
            p.velocity = v;
            p.position += v * dt;
            cfg.arena
                .reflect(&mut p.position, &mut p.velocity, cfg.ped_radius_m);
        }
        for i in 0..self.peds.len() {
            let p = &self.peds[i];
            if (p.goal - p.position).norm() < cfg.ped_goal_tolerance_m {
                self.peds[i].goal = self.sample_goal(p.goal);
                self.routes[i] = None;
            }
        }
    }

    /// The robot moves to the event, or for the whole step: the time it moved and how the
    /// episode ended, if it did.
    fn move_robot(
        &mut self,
        cfg: &ScenarioConfig,
        robot_vel: Vec2,
        event: Option<(f64, Termination)>,
    ) -> (f64, Option<Termination>) {
        match event {
            Some((t, kind)) => {
                self.robot += robot_vel * t;
                // The straight path may have crossed the wall before the contact instant.
                cfg.arena
                    .reflect(&mut self.robot, &mut robot_vel.clone(), cfg.robot_radius_m);
                (t, Some(kind))
            }
            None => {
                let mut vel = robot_vel;
                self.robot += robot_vel * cfg.dt_s;
                cfg.arena
                    .reflect(&mut self.robot, &mut vel, cfg.robot_radius_m);
                // Wall bounces bend the straight paths the swept test assumed; end-state overlap
                // is the backstop for that rare case.
                let reach = cfg.robot_radius_m + cfg.ped_radius_m;
                let overlap = self
                    .peds
                    .iter()
                    .any(|p| (p.position - self.robot).norm() < reach)
                    || self.walls.clearance_m(self.robot) < cfg.robot_radius_m;
                (cfg.dt_s, overlap.then_some(Termination::Collision))
            }
        }
    }

    fn record_step(&mut self, action: Option<usize>) {
        if self.record {
            self.trajectory.steps.push(TrajectoryStep {
                time_s: self.time_s,
                action,
                robot: self.robot,
                peds: self.peds.iter().map(|p| p.position).collect(),
            });
        }
    }

    /// The observation frame now: fixed for the episode when arena-centred, following the robot
    /// when robot-centred.
    pub fn frame(&self) -> Frame {
        match self.cfg.observation.frame {
            FrameMode::ArenaCentred => self.arena_frame,
            FrameMode::RobotCentred => Frame::looking_along(self.robot, self.goal - self.robot),
        }
    }

    /// What the renderer draws.
    pub fn scene<'a>(&self, peds: &'a mut Vec<Disc>) -> Scene<'a> {
        peds.clear();
        peds.extend(self.peds.iter().map(|p| Disc {
            centre: p.position,
            radius_m: self.cfg.ped_radius_m,
        }));
        Scene {
            frame: self.frame(),
            robot: Disc {
                centre: self.robot,
                radius_m: self.cfg.robot_radius_m,
            },
            goal: Disc {
                centre: self.goal,
                radius_m: self.cfg.goal_tolerance_m,
            },
            peds,
        }
    }

    pub fn config(&self) -> &Arc<ScenarioConfig> {
        &self.cfg
    }

    pub fn seed(&self) -> u64 {
        self.seed
    }

    pub fn robot(&self) -> Vec2 {
        self.robot
    }

    pub fn goal(&self) -> Vec2 {
        self.goal
    }

    pub fn start(&self) -> Vec2 {
        self.start
    }

    pub fn pedestrians(&self) -> &[Pedestrian] {
        &self.peds
    }

    pub fn time_s(&self) -> f64 {
        self.time_s
    }

    /// The reward accumulated since the reset (eq. 3 summed over the steps taken).
    pub fn reward(&self) -> f64 {
        self.reward
    }

    /// Progress toward the goal since the reset, as the episode's outcome reports it.
    pub fn progress_m(&self) -> f64 {
        self.cfg.full_progress_m() - self.dist_m
    }

    pub fn termination(&self) -> Option<Termination> {
        self.done
    }

    /// The trajectory recorded since the last reset (empty unless recording).
    pub fn trajectory(&self) -> &Trajectory {
        &self.trajectory
    }

    /// The episode's record, once it has ended.
    pub fn outcome(&self) -> Option<EpisodeOutcome> {
        let outcome = self.done?;
        let progress_m = self.progress_m();
        Some(EpisodeOutcome {
            seed: self.seed,
            peds: self.peds.len() as u32,
            steps: self.steps,
            time_s: self.time_s,
            reward: self.reward,
            progress_m,
            velocity_mps: if self.time_s > 0.0 {
                progress_m / self.time_s
            } else {
                0.0
            },
            outcome,
            success: outcome == Termination::Goal,
        })
    }
}

impl World {
    /// A pedestrian goal: uniform in the arena, its disc clear of every obstacle (with no
    /// obstacles, the first draw, as always). `fallback` stays the goal if none is found.
    fn sample_goal(&mut self, fallback: Vec2) -> Vec2 {
        let r = self.cfg.ped_radius_m;
        (0..SPAWN_ATTEMPTS)
            .map(|_| sample_inside(&self.cfg.arena, r, &mut self.rng))
            .find(|g| self.walls.clearance_m(*g) >= r)
            .unwrap_or(fallback)
    }

    /// Forgets every pedestrian's route: each is planned when its pedestrian first loses
    /// sight of its goal (a route depends on the goal alone, so when it is planned changes
    /// nothing; among the pillars half the goals are never hidden).
    fn plan_routes(&mut self) {
        self.routes.clear();
        self.routes.resize(self.peds.len(), None);
    }

    /// The scenario's obstacles.
    pub fn walls(&self) -> &Walls {
        &self.walls
    }
}

/// A uniform point whose disc of radius `margin_m` lies inside the arena.
fn sample_inside(arena: &Arena, margin_m: f64, rng: &mut ChaCha8Rng) -> Vec2 {
    match *arena {
        Arena::Circle { radius_m } => {
            let r = (radius_m - margin_m) * rng.random::<f64>().sqrt();
            let theta = rng.random_range(0.0..std::f64::consts::TAU);
            r * Vec2::new(theta.cos(), theta.sin())
        }
        Arena::Square { half_side_m } => {
            let h = half_side_m - margin_m;
            Vec2::new(rng.random_range(-h..=h), rng.random_range(-h..=h))
        }
    }
}
