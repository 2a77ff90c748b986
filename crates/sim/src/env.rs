//! The environment a policy sees: a [`World`] plus its rendered, stacked pixel observation.

use std::sync::Arc;

use super::SimError;
use super::config::{FrameMode, ScenarioConfig};
use super::geom::Vec2;
use super::render::{Disc, Frame, FrameStack, Renderer, Scene};
use super::world::{StepResult, World};

/// CrowdSim with pixel observations (grayscale, `frames` stacked, oldest first).
#[derive(Debug)]
pub struct Env {
    world: World,
    renderer: Renderer,
    stack: FrameStack,
    discs: Vec<Disc>,
}

impl Env {
    pub fn new(cfg: Arc<ScenarioConfig>) -> Result<Self, SimError> {
        let world = World::new(Arc::clone(&cfg))?;
        let renderer = Renderer::for_scenario(&cfg)?;
        let stack = FrameStack::new(cfg.observation.frames, renderer.frame_len());
        let mut env = Self {
            world,
            renderer,
            stack,
            discs: Vec::new(),
        };
        env.render_reset();
        Ok(env)
    }

    /// Starts the episode of `seed` and renders its first frame into every stack slot.
    pub fn reset(&mut self, seed: u64) -> Result<(), SimError> {
        self.world.reset(seed)?;
        self.render_reset();
        Ok(())
    }

    fn render_reset(&mut self) {
        let Self {
            world,
            renderer,
            stack,
            discs,
        } = self;
        let scene = world.scene(discs);
        stack.reset(|frame| renderer.render(&scene, frame));
    }

    /// Steps the world and renders the new frame (also after the final step, so the last
    /// observation shows the collision or arrival).
    pub fn step(&mut self, action: usize) -> Result<StepResult, SimError> {
        let result = self.world.step(action)?;
        let Self {
            world,
            renderer,
            stack,
            discs,
        } = self;
        let scene = world.scene(discs);
        stack.push(|frame| renderer.render(&scene, frame));
        Ok(result)
    }

    /// Writes the observation `[frames, height, width]` into `out`.
    pub fn write_observation(&self, out: &mut [f32]) {
        self.stack.write_observation(out);
    }

    /// The newest frame, `height · width`.
    pub fn newest_frame(&self) -> &[f32] {
        self.stack.newest()
    }

    pub fn world(&self) -> &World {
        &self.world
    }

    pub fn world_mut(&mut self) -> &mut World {
        &mut self.world
    }

    pub fn config(&self) -> &Arc<ScenarioConfig> {
        self.world.config()
    }
}

/// One instant as a robot sees it, in world coordinates (m): for rendering observations outside
/// a simulated episode.
#[derive(Clone, Debug, PartialEq)]
pub struct SceneState {
    pub robot: Vec2,
    pub goal: Vec2,
    pub peds: Vec<Disc>,
}

/// Renders into `out` the observation a policy trained in `cfg` sees after `states` (oldest
/// first; with fewer than `frames` the oldest fills the earlier slots, as after a reset) and
/// returns the newest state's frame, in which the policy's actions are expressed. Arena-centred
/// frames are fixed by the start–goal direction, so they need the episode's `start`.
pub fn observe_scenes(
    cfg: &ScenarioConfig,
    start: Option<Vec2>,
    states: &[SceneState],
    out: &mut [f32],
) -> Result<Frame, SimError> {
    let frames = cfg.observation.frames;
    if states.is_empty() || states.len() > frames {
        return Err(SimError::Config(format!(
            "give 1 to {frames} scene states, got {}",
            states.len()
        )));
    }
    let frame_of = |s: &SceneState| match cfg.observation.frame {
        FrameMode::RobotCentred => Ok(Frame::looking_along(s.robot, s.goal - s.robot)),
        FrameMode::ArenaCentred => start
            .map(|st| Frame::looking_along(Vec2::zeros(), s.goal - st))
            .ok_or_else(|| {
                SimError::Config("an arena-centred model needs the episode's `start`".into())
            }),
    };
    let mut renderer = Renderer::for_scenario(cfg)?;
    let mut stack = FrameStack::new(frames, renderer.frame_len());
    let mut newest = Frame::identity();
    for (k, s) in states.iter().enumerate() {
        newest = frame_of(s)?;
        let scene = Scene {
            frame: newest,
            robot: Disc {
                centre: s.robot,
                radius_m: cfg.robot_radius_m,
            },
            goal: Disc {
                centre: s.goal,
                radius_m: cfg.goal_tolerance_m,
            },
            peds: &s.peds,
        };
        let draw = |f: &mut [f32]| renderer.render(&scene, f);
        if k == 0 {
            stack.reset(draw);
        } else {
            stack.push(draw);
        }
    }
    stack.write_observation(out);
    Ok(newest)
}
