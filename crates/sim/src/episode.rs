//! Running whole episodes with a controller, and the baseline controllers every learned policy
//! is compared against.

use std::str::FromStr;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::SimError;
use super::env::Env;
use super::world::EpisodeOutcome;

/// Picks the robot's action from the current state of an environment.
pub trait Controller {
    fn act(&mut self, env: &Env) -> usize;

    /// Called at every reset, with the episode's seed, so stochastic controllers replay too.
    fn reset(&mut self, _seed: u64) {}
}

/// The controllers that need no network.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Baseline {
    /// Always action 0: stand still (times out unless a pedestrian walks into it).
    Stop,
    /// Uniform random action.
    Random,
    /// Full speed along the heading closest to the goal: ignores the crowd.
    Greedy,
}

impl FromStr for Baseline {
    type Err = SimError;

    fn from_str(s: &str) -> Result<Self, SimError> {
        match s {
            "stop" => Ok(Baseline::Stop),
            "random" => Ok(Baseline::Random),
            "greedy" => Ok(Baseline::Greedy),
            _ => Err(SimError::Config(format!(
                "policy {s:?}: expected stop, random or greedy"
            ))),
        }
    }
}

/// A [`Baseline`] with the state it needs.
#[derive(Debug)]
pub struct BaselineController {
    kind: Baseline,
    rng: ChaCha8Rng,
}

impl BaselineController {
    pub fn new(kind: Baseline) -> Self {
        Self {
            kind,
            rng: ChaCha8Rng::seed_from_u64(0),
        }
    }
}

/// Stream of the random controller's generator, distinct from the world's for the same seed.
const RANDOM_POLICY_STREAM: u64 = 0x5eed_0fac;

impl Controller for BaselineController {
    fn reset(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
        self.rng.set_stream(RANDOM_POLICY_STREAM);
    }

    fn act(&mut self, env: &Env) -> usize {
        let cfg = env.config();
        match self.kind {
            Baseline::Stop => 0,
            Baseline::Random => self.rng.random_range(0..cfg.num_actions()),
            Baseline::Greedy => {
                let w = env.world();
                let dir = w.frame().to_frame(w.goal()) - w.frame().to_frame(w.robot());
                let headings = cfg.actions.headings;
                let angle = dir.y.atan2(dir.x).rem_euclid(std::f64::consts::TAU);
                let heading =
                    (angle / std::f64::consts::TAU * headings as f64).round() as usize % headings;
                // A validated config has at least one speed, so the fallback is never taken.
                let fastest = cfg
                    .actions
                    .speeds_mps
                    .iter()
                    .enumerate()
                    .max_by(|a, b| a.1.total_cmp(b.1))
                    .map_or(0, |(i, _)| i);
                1 + heading * cfg.actions.speeds_mps.len() + fastest
            }
        }
    }
}

/// Runs the episode of `seed` to its end; `on_step` sees the environment after every step.
pub fn run_episode(
    env: &mut Env,
    controller: &mut dyn Controller,
    seed: u64,
    mut on_step: impl FnMut(&Env),
) -> Result<EpisodeOutcome, SimError> {
    env.reset(seed)?;
    controller.reset(seed);
    on_step(env);
    loop {
        let action = controller.act(env);
        let step = env.step(action)?;
        on_step(env);
        if step.termination.is_some() {
            return Ok(env
                .world()
                .outcome()
                .expect("terminated episodes have an outcome"));
        }
    }
}
