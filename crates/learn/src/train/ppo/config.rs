//! Stage 1's settings, presets, learning curve and checkpoint: plain data, built without
//! the trainer (the service validates `train` jobs with them whatever the build).

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::train::TrainError;
use cptrl_policy::build::{CnnSpec, CnnWeights, ConvSpec};
use cptrl_sim::walls::ObstacleSpec;
use cptrl_sim::{Arena, FrameMode, PedCount, RobotRoute, ScenarioConfig};

/// Network and observation size.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    /// Paper §5.2: 126×126×4, conv 32/64/64 (kernels 12/4/3, strides 6/2/1), fc 512.
    Paper,
    /// Sized for a 2-core machine: 64×64×4, conv 16 (8, stride 4) and 32 (4, stride 2), fc 256.
    Cpu,
    /// For tests: 32×32×4, conv 8 (8, stride 4), fc 32.
    Tiny,
}

impl std::str::FromStr for Preset {
    type Err = TrainError;

    fn from_str(s: &str) -> Result<Self, TrainError> {
        match s {
            "paper" => Ok(Preset::Paper),
            "cpu" => Ok(Preset::Cpu),
            "tiny" => Ok(Preset::Tiny),
            _ => Err(TrainError::Config(format!(
                "preset {s:?}: expected paper, cpu or tiny"
            ))),
        }
    }
}

impl Preset {
    pub fn spec(&self) -> CnnSpec {
        let conv = |out_channels, kernel, stride| ConvSpec {
            out_channels,
            kernel,
            stride,
        };
        match self {
            Preset::Paper => CnnSpec::paper(),
            Preset::Cpu => CnnSpec {
                height_px: 64,
                width_px: 64,
                convs: vec![conv(16, 8, 4), conv(32, 4, 2)],
                features: 256,
                ..CnnSpec::paper()
            },
            Preset::Tiny => CnnSpec {
                height_px: 32,
                width_px: 32,
                convs: vec![conv(8, 8, 4)],
                features: 32,
                ..CnnSpec::paper()
            },
        }
    }
}

/// The burn backend the network trains on. Backends differ in the last bits of their float
/// arithmetic, so a run is bit-for-bit repeatable on one backend, not across them: a
/// checkpoint resumes on the backend it was written by.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Backend {
    /// burn's pure-Rust CPU backend, in every build.
    #[default]
    Flex,
    /// libtorch on the CPU (burn's `tch` backend): the build's `tch` feature, linked against
    /// the libtorch inside PyPI's `torch` wheel (`LIBTORCH_USE_PYTORCH=1`).
    Libtorch,
    /// A GPU through burn's wgpu backend (Vulkan, Metal, DX12 or OpenGL, the adapter wgpu prefers;
    /// `CUBECL_WGPU_DEFAULT_DEVICE` picks another): the build's `wgpu` feature.
    Wgpu,
}

impl Backend {
    /// Whether this build can train on it.
    pub fn available(self) -> bool {
        match self {
            Backend::Flex => true,
            Backend::Libtorch => cfg!(feature = "tch"),
            Backend::Wgpu => cfg!(feature = "wgpu"),
        }
    }

    /// The error for a build without it: what it is and what brings it.
    pub fn missing(self) -> TrainError {
        TrainError::Config(format!(
            "backend {self}: this build does not have it (it needs {})",
            self.needs()
        ))
    }

    /// The build feature that brings it, and what that feature needs.
    fn needs(self) -> &'static str {
        match self {
            Backend::Flex => "nothing",
            Backend::Libtorch => {
                "`--features tch`, built with LIBTORCH_USE_PYTORCH=1 beside a `pip install torch==2.9.0`"
            }
            Backend::Wgpu => "`--features wgpu`, and a GPU adapter wgpu can use when it runs",
        }
    }

    fn is_flex(&self) -> bool {
        *self == Backend::Flex
    }
}

impl std::fmt::Display for Backend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Backend::Flex => "flex",
            Backend::Libtorch => "libtorch",
            Backend::Wgpu => "wgpu",
        })
    }
}

impl std::str::FromStr for Backend {
    type Err = TrainError;

    fn from_str(s: &str) -> Result<Self, TrainError> {
        match s {
            "flex" => Ok(Backend::Flex),
            "libtorch" => Ok(Backend::Libtorch),
            "wgpu" => Ok(Backend::Wgpu),
            _ => Err(TrainError::Config(format!(
                "backend {s:?}: expected flex, libtorch or wgpu"
            ))),
        }
    }
}

/// Every PPO setting, with the paper's / Atari defaults.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PpoConfig {
    pub preset: Preset,
    /// Environment steps of the schedule: the learning rate and clip range anneal to 0 over them.
    pub total_steps: u64,
    /// End the run after this many environment steps, before the schedule's end (`None`: at
    /// `total_steps`). The schedule is unchanged, so a stopped run is exactly the first part of the
    /// full one and can be extended later by raising or removing the stop.
    pub stop_at_steps: Option<u64>,
    /// Parallel environments ("windows per batch", paper: 64).
    pub envs: usize,
    /// Steps per window (paper: 16).
    pub window: usize,
    /// Epochs over each batch (Atari: 3; 4 as in the reference SB3 runs).
    pub epochs: usize,
    pub minibatch: usize,
    pub gamma: f64,
    /// GAE λ.
    pub lambda: f64,
    /// Clip range ε (Atari: 0.1), annealed with the learning rate.
    pub clip: f64,
    /// Adam step size (Atari: 2.5e-4), annealed linearly to 0.
    pub lr: f64,
    pub anneal: bool,
    /// Value-loss coefficient (Atari: 1).
    pub vf_coef: f64,
    /// Entropy bonus (Atari: 0.01).
    pub ent_coef: f64,
    /// Gradient clipping (per-parameter L2 norm, burn's clipping; SB3 clips the global norm).
    pub max_grad_norm: f64,
    /// Pedestrians in training episodes.
    pub peds: PedCount,
    /// How the observation is framed. Robot-centred by default: with the robot always at the
    /// image centre, "a pedestrian just ahead" is a fixed pixel region the fully-connected layer
    /// can read directly; arena-centred frames make it a relation between two moving blobs, and
    /// PPO on the `cpu` net settled for walking straight at the goal (see models/training).
    pub frame: FrameMode,
    pub seed: u64,
    /// Evaluate on held-out seeds every this many updates (0: never).
    pub eval_every: u64,
    pub eval_episodes: usize,
    /// The training scene where it is not the paper's: its arena, robot route and obstacles
    /// (as in `ScenarioConfig`), each left out of the JSON when not given.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub arena: Option<Arena>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub route: Option<RobotRoute>,
    #[serde(skip_serializing_if = "ObstacleSpec::is_empty")]
    pub obstacles: ObstacleSpec,
    /// Where the network trains (left out of the JSON for the default, `flex`).
    #[serde(skip_serializing_if = "Backend::is_flex")]
    pub backend: Backend,
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            preset: Preset::Cpu,
            total_steps: 2_000_000,
            stop_at_steps: None,
            envs: 64,
            window: 16,
            epochs: 4,
            minibatch: 256,
            gamma: 0.99,
            lambda: 0.95,
            clip: 0.1,
            lr: 2.5e-4,
            anneal: true,
            vf_coef: 1.0,
            ent_coef: 0.01,
            max_grad_norm: 0.5,
            peds: PedCount::Fixed(10),
            frame: FrameMode::RobotCentred,
            seed: 0,
            eval_every: 25,
            eval_episodes: 200,
            arena: None,
            route: None,
            obstacles: ObstacleSpec::default(),
            backend: Backend::Flex,
        }
    }
}

/// Held-out evaluation seeds start here; training episodes use seeds below it.
pub const HELD_OUT_SEED_BASE: u64 = 1 << 40;

impl PpoConfig {
    pub fn validate(&self) -> Result<(), TrainError> {
        let bad = |field, why: &str| Err(TrainError::setting(field, why));
        if !self.backend.available() {
            return Err(self.backend.missing());
        }
        for (field, n) in [("envs", self.envs), ("window", self.window)] {
            if !(1..=4096).contains(&n) {
                return bad(field, &format!("must be in 1..=4096, got {n}"));
            }
        }
        for (field, n) in [("epochs", self.epochs), ("minibatch", self.minibatch)] {
            if n == 0 {
                return bad(field, "must be ≥ 1, got 0");
            }
        }
        if self.minibatch > self.envs * self.window {
            return bad("minibatch", "must not exceed envs × window");
        }
        for (field, x) in [("lr", self.lr), ("clip", self.clip)] {
            if x.is_nan() || x <= 0.0 {
                return bad(field, &format!("must be positive, got {x}"));
            }
        }
        for (field, x) in [("gamma", self.gamma), ("lambda", self.lambda)] {
            if !(0.0..=1.0).contains(&x) {
                return bad(field, &format!("must be in [0, 1], got {x}"));
            }
        }
        // A run of no update would store an untrained network as a Stage 1 policy (any positive
        // count runs at least one update of envs × window steps).
        if self.total_steps == 0 {
            return bad(
                "total_steps",
                "must be ≥ 1: a run needs at least one update",
            );
        }
        if self.stop_at_steps == Some(0) {
            return bad(
                "stop_at_steps",
                "must be ≥ 1: a run needs at least one update",
            );
        }
        self.scenario().validate().map_err(TrainError::Scenario)
    }

    /// Updates in the schedule (the annealing horizon).
    pub fn updates(&self) -> u64 {
        self.total_steps.div_ceil(self.steps_per_update())
    }

    /// Updates this run performs: the schedule's, or fewer when `stop_at_steps` ends it early.
    pub fn run_updates(&self) -> u64 {
        self.stop_at_steps.map_or(self.updates(), |s| {
            s.div_ceil(self.steps_per_update()).min(self.updates())
        })
    }

    /// Environment steps per update.
    pub fn steps_per_update(&self) -> u64 {
        (self.envs * self.window) as u64
    }

    /// The scenario trained on: the paper's, with the preset's observation size (in the
    /// configured scene, when one is given).
    pub fn scenario(&self) -> ScenarioConfig {
        let spec = self.preset.spec();
        let mut s = ScenarioConfig {
            peds: self.peds,
            ..ScenarioConfig::default().in_scene(self.arena, self.route.as_ref(), &self.obstacles)
        };
        s.observation.height_px = spec.height_px;
        s.observation.width_px = spec.width_px;
        s.observation.frames = spec.frames;
        s.observation.frame = self.frame;
        s
    }
}

/// One point of the learning curve (paper Figure 2).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CurvePoint {
    pub update: u64,
    pub env_steps: u64,
    /// Episodes that finished during this update's rollout, and their statistics.
    pub episodes: usize,
    pub mean_reward: Option<f64>,
    pub success_rate: Option<f64>,
    pub mean_length: Option<f64>,
    pub policy_loss: f64,
    pub value_loss: f64,
    pub entropy: f64,
    pub approx_kl: f64,
    pub clip_fraction: f64,
    pub lr: f64,
    pub steps_per_s: f64,
    /// Share of the update's wall time in the network (forward and backward) rather than the
    /// environment.
    pub network_share: f64,
    /// Held-out evaluation (greedy-free: the stochastic policy), when one ran this update.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eval_mean_reward: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eval_success_rate: Option<f64>,
}

/// The resumable state of a training run: everything an update reads, so a run resumed from
/// it makes the updates the uninterrupted run makes, bit for bit.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Checkpoint {
    pub config: PpoConfig,
    pub weights: CnnWeights,
    pub update: u64,
    pub next_seed: u64,
    pub rng: ChaCha8Rng,
    pub curve: Vec<CurvePoint>,
    /// Adam's state (burn's optimiser record as burnpack bytes, base64). Absent before the
    /// first update, and in checkpoints written before it was kept: those resume with fresh
    /// moments.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub adam: Option<String>,
    /// Each environment's episode in progress, in environment order. Empty before the first
    /// update and in older checkpoints: those resume with new episodes.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub episodes: Vec<EpisodeTrail>,
}

/// An episode in progress as the seed it started on and the actions taken since: the
/// simulator is a pure function of both, so replaying them restores the episode exactly.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct EpisodeTrail {
    pub seed: u64,
    pub actions: Vec<u16>,
}

impl Checkpoint {
    /// A run of `cfg` that has not made an update yet, starting from `weights` (a fresh
    /// network's, or another run's to fine-tune); refused when they are not of `cfg`'s network.
    pub fn fresh(cfg: &PpoConfig, weights: CnnWeights) -> Result<Self, TrainError> {
        if weights.spec != cfg.preset.spec() {
            return Err(TrainError::Config(format!(
                "the initial weights are of another network than the {:?} preset's",
                cfg.preset
            )));
        }
        Ok(Self {
            config: cfg.clone(),
            weights,
            update: 0,
            next_seed: 0,
            rng: ChaCha8Rng::seed_from_u64(cfg.seed),
            curve: vec![],
            adam: None,
            episodes: vec![],
        })
    }
}

/// Progress after each update.
pub struct Progress<'a> {
    pub update: u64,
    pub updates: u64,
    pub point: &'a CurvePoint,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every backend's name parses back to it, and one this build lacks is refused by
    /// `validate` with its name and the feature that brings it.
    #[test]
    fn backends_round_trip_and_a_missing_one_names_its_feature() {
        for b in [Backend::Flex, Backend::Libtorch, Backend::Wgpu] {
            assert_eq!(b.to_string().parse::<Backend>().unwrap(), b);
            let cfg = PpoConfig {
                backend: b,
                ..PpoConfig::default()
            };
            match (b.available(), cfg.validate()) {
                (true, r) => assert!(r.is_ok(), "{b}: {r:?}"),
                (false, Err(TrainError::Config(m))) => {
                    let feature = if b == Backend::Libtorch {
                        "tch"
                    } else {
                        "wgpu"
                    };
                    assert!(m.contains(&format!("backend {b}")), "{m}");
                    assert!(m.contains(&format!("--features {feature}")), "{m}");
                }
                (false, r) => panic!("{b}: {r:?}"),
            }
        }
        assert!("cuda".parse::<Backend>().is_err());
    }
}
