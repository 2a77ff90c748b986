//! CrowdSim: a robot crosses a closed arena among ORCA pedestrians that cannot see it
//! (paper §5.1). Pure simulation — it knows nothing of networks, storage or HTTP.
//!
//! Data flow: a [`ScenarioConfig`] and a seed make a [`World`] (spawn); each
//! [`World::step`] moves the pedestrians by [`orca`], the robot by its action, detects goal and
//! collision by swept tests ([`geom`]) and returns the reward; [`Env`] adds the rendered,
//! stacked observation ([`render`]); [`episode`] runs whole episodes into [`EpisodeOutcome`]s.

pub mod batch;
pub mod config;
pub mod env;
pub mod episode;
pub mod geom;
pub mod orca;
pub mod picture;
pub mod render;
pub mod roadmap;
pub mod walls;
pub mod world;

pub use batch::{EnvBatch, ObsBuf, StepBufs};
pub use config::{
    ActionSet, FrameMode, Intensities, ObservationConfig, PedCount, RobotRoute, ScenarioConfig,
};
pub use env::{Env, SceneState, observe_scenes};
pub use episode::{Baseline, BaselineController, Controller, run_episode};
pub use geom::{Arena, Vec2};
pub use orca::{Obstacles, Orca, OrcaAgent, OrcaParams, Rvo2Example};
pub use render::{Disc, Frame, FrameStack, RENDERER_VERSION, Renderer, Scene, renders_like};
pub use world::{EpisodeOutcome, Pedestrian, StepResult, Termination, Trajectory, World};

/// What can go wrong in the simulator.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("invalid scenario: {0}")]
    Config(String),
    #[error(
        "could not place pedestrians without overlap: placed {placed} of {wanted}; the arena is too crowded"
    )]
    Crowded { placed: usize, wanted: usize },
    #[error("action {action} is out of range: the action set has {actions} actions (0..{actions})")]
    Action { action: usize, actions: usize },
    #[error("the episode is over; reset before stepping")]
    EpisodeOver,
    #[error(
        "actions[{index}] = {action} is out of range: the action set has {actions} actions (0..{actions})"
    )]
    ActionAt {
        index: usize,
        action: usize,
        actions: usize,
    },
    #[error("environment {index}: no episode is running; call reset() first")]
    NotRunning { index: usize },
    #[error("obstacle {polygon} {reason}")]
    Obstacle {
        polygon: usize,
        reason: &'static str,
    },
    #[error("image encoding failed: {0}")]
    Image(#[from] png::EncodingError),
}
