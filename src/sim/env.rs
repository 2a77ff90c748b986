//! The environment a policy sees: a [`World`] plus its rendered, stacked pixel observation.

use std::sync::Arc;

use super::SimError;
use super::config::ScenarioConfig;
use super::render::{Disc, FrameStack, Renderer};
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
        let renderer = Renderer::new(cfg.observation, cfg.arena);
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
