//! Evaluation: rolling policies out on CrowdSim, many episodes in lockstep so each step's
//! observations go through the engine as one batch, and the Table 1/2 statistics of the result.
//!
//! Every episode depends only on its seed and its head: the world is seeded by the episode seed
//! and the action sampler by a separate stream of the same seed, so results do not depend on how
//! episodes are grouped into batches or on the thread count — and two heads run on the same seed
//! (Stage 2's ± perturbations, or two models compared) see the same crowd.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use cptrl_policy::head::select;
use cptrl_policy::{ActionMode, Head, InferenceEngine, Policy, PolicyError};
use cptrl_risk::RiskError;
use cptrl_risk::stats::{Bootstrap, Episode, Summary, summarize};
use cptrl_sim::walls::ObstacleSpec;
use cptrl_sim::{
    Arena, EnvBatch, EpisodeOutcome, ObsBuf, PedCount, RobotRoute, ScenarioConfig, SimError,
};

/// Stream of an episode's action sampler, distinct from its world's.
const ACTION_STREAM: u64 = 0xac7_1075;

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error(transparent)]
    Risk(#[from] RiskError),
    #[error("cancelled")]
    Cancelled,
    #[error("invalid evaluation settings: {0}")]
    Config(String),
    /// One setting is refused; `field` is its name in the settings.
    #[error("invalid evaluation settings: {field} {detail}")]
    Setting { field: String, detail: String },
    /// An environment the rollout counted on is missing or its episode has not ended: a
    /// broken invariant of the rollout, reported instead of taking the worker down.
    #[error("environment {slot} of the batch has no finished episode")]
    Unfinished { slot: usize },
}

/// The outcome of the episode environment `slot` of `envs` has finished.
fn finished(envs: &EnvBatch, slot: usize) -> Result<EpisodeOutcome, EvalError> {
    envs.env(slot)
        .and_then(|e| e.world().outcome())
        .ok_or(EvalError::Unfinished { slot })
}

/// One episode to run: which head, which seed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EpisodeJob {
    pub head: usize,
    pub seed: u64,
}

/// How episodes are rolled out: the trunk's engine, the scenario, the action mode, and how many
/// environments step together (the inference batch).
pub struct Rollout<'a> {
    pub engine: &'a dyn InferenceEngine,
    pub scenario: Arc<ScenarioConfig>,
    pub mode: ActionMode,
    pub max_envs: usize,
}

impl Rollout<'_> {
    /// Runs `jobs` (in order); `on_done` hears each finished batch. Returns one outcome per job,
    /// in job order.
    pub fn run(
        &self,
        heads: &[Head],
        jobs: &[EpisodeJob],
        cancel: &AtomicBool,
        on_done: impl FnMut(&[EpisodeOutcome]),
    ) -> Result<Vec<EpisodeOutcome>, EvalError> {
        Ok(self.run_lanes(heads, jobs, cancel, on_done, false)?.0)
    }

    /// Runs `jobs` as [`Rollout::run`] does and also records every step of every episode
    /// (what the policy saw and chose, and where the episode stood before it): the
    /// likelihood-ratio gradient's raw material ([`ScoredEpisode`]).
    pub fn run_scored(
        &self,
        heads: &[Head],
        jobs: &[EpisodeJob],
        cancel: &AtomicBool,
    ) -> Result<Vec<ScoredEpisode>, EvalError> {
        if self.mode != ActionMode::Sample {
            return Err(EvalError::Config(
                "a score function needs sampled actions (mode sample)".into(),
            ));
        }
        let (outcomes, steps) = self.run_lanes(heads, jobs, cancel, |_| {}, true)?;
        Ok(outcomes
            .into_iter()
            .zip(steps)
            .map(|(outcome, steps)| ScoredEpisode { outcome, steps })
            .collect())
    }

    fn run_lanes(
        &self,
        heads: &[Head],
        jobs: &[EpisodeJob],
        cancel: &AtomicBool,
        mut on_done: impl FnMut(&[EpisodeOutcome]),
        scored: bool,
    ) -> Result<(Vec<EpisodeOutcome>, Vec<Vec<ScoredStep>>), EvalError> {
        let (scenario, max_envs) = (&self.scenario, self.max_envs);
        if max_envs == 0 {
            return Err(EvalError::Config("max_envs must be positive".into()));
        }
        if let Some(j) = jobs.iter().find(|j| j.head >= heads.len()) {
            return Err(EvalError::Config(format!(
                "episode job names head {} of {}",
                j.head,
                heads.len()
            )));
        }
        let obs_len = scenario.observation.len();
        let n_envs = max_envs.min(jobs.len()).max(1);
        let mut envs = EnvBatch::new(Arc::clone(scenario), n_envs, false)?;
        let mut lanes = vec![Lane::new(0, false); n_envs];
        let mut batch = vec![0.0f32; n_envs * obs_len];
        let mut outcomes = Vec::with_capacity(jobs.len());
        let mut steps = Vec::with_capacity(if scored { jobs.len() } else { 0 });
        for chunk in jobs.chunks(n_envs) {
            let (mut seeds, mut mask) = (vec![0; n_envs], vec![false; n_envs]);
            for (i, (job, lane)) in chunk.iter().zip(lanes.iter_mut()).enumerate() {
                (seeds[i], mask[i]) = (job.seed, true);
                *lane = Lane::new(job.seed, scored);
            }
            envs.reset(&seeds, Some(&mask), ObsBuf::F32(&mut batch))?;
            let mut alive: Vec<usize> = (0..chunk.len()).collect();
            while !alive.is_empty() {
                if cancel.load(Ordering::Relaxed) {
                    return Err(EvalError::Cancelled);
                }
                let head_of = |i: usize| &heads[chunk[i].head];
                let ended = self.step(&mut envs, &alive, &mut lanes, &mut batch, head_of)?;
                alive = alive
                    .into_iter()
                    .zip(ended)
                    .filter(|(_, e)| !e)
                    .map(|(i, _)| i)
                    .collect();
            }
            let done: Vec<EpisodeOutcome> = (0..chunk.len())
                .map(|slot| finished(&envs, slot))
                .collect::<Result<_, _>>()?;
            on_done(&done);
            outcomes.extend(done);
            if scored {
                steps.extend(
                    lanes[..chunk.len()]
                        .iter_mut()
                        .map(|l| l.steps.take().unwrap_or_default()),
                );
            }
        }
        Ok((outcomes, steps))
    }

    /// One lockstep step of the environments `alive`: their observations through the engine as
    /// one batch, each one's action from its head (`head_of(i)`) and its own sampler, then the
    /// environments stepped in parallel. Returns whether each episode ended. Evaluation and
    /// replay both step through here, so a replay is its evaluation's episode by construction.
    fn step<'h>(
        &self,
        envs: &mut EnvBatch,
        alive: &[usize],
        lanes: &mut [Lane],
        batch: &mut [f32],
        head_of: impl Fn(usize) -> &'h Head + Sync,
    ) -> Result<Vec<bool>, EvalError> {
        let n = alive.len();
        let obs = &mut batch[..n * self.scenario.observation.len()];
        envs.observe_listed(alive, obs)?;
        let out = self.engine.run(obs, n)?;
        let f = out.features.len() / n;
        let mode = self.mode;
        // Where each scored episode stands before the step: a step's baseline may use its past.
        let before: Vec<(f64, f64)> = alive
            .iter()
            .map(|&i| match (&lanes[i].steps, envs.env(i)) {
                (Some(_), Some(env)) => (env.world().reward(), env.world().progress_m()),
                _ => (0.0, 0.0),
            })
            .collect();
        Ok(envs.step_listed(alive, lanes, |k, i, lane| {
            let (head, features) = (head_of(i), &out.features[k * f..(k + 1) * f]);
            let logits = head.logits(features);
            let action = select(&logits, mode, &mut lane.rng);
            if let Some(steps) = &mut lane.steps {
                steps.push(ScoredStep {
                    features: features.to_vec(),
                    logits,
                    action,
                    reward_before: before[k].0,
                    progress_before_m: before[k].1,
                    value: out.value[k],
                });
            }
            action
        })?)
    }
}

/// One step of a scored episode: the trunk's features, the head's logits and the action drawn
/// from them, and the episode's reward and progress before the step with the model's value of
/// the state (a guess at the reward still to come).
#[derive(Clone, Debug, PartialEq)]
pub struct ScoredStep {
    pub features: Vec<f32>,
    pub logits: Vec<f32>,
    pub action: usize,
    pub reward_before: f64,
    pub progress_before_m: f64,
    pub value: f32,
}

/// An episode and its steps, in order.
#[derive(Clone, Debug, PartialEq)]
pub struct ScoredEpisode {
    pub outcome: EpisodeOutcome,
    pub steps: Vec<ScoredStep>,
}

/// What each environment of a rollout carries besides its world: its episode's action sampler
/// and, when the rollout is scored, the steps so far.
#[derive(Clone)]
struct Lane {
    rng: ChaCha8Rng,
    steps: Option<Vec<ScoredStep>>,
}

impl Lane {
    /// The sampler is the episode seed's own stream, apart from its world's.
    fn new(seed: u64, scored: bool) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(ACTION_STREAM);
        Self {
            rng,
            steps: scored.then(Vec::new),
        }
    }
}

/// The statistics' view of an episode.
pub fn stats_row(o: &EpisodeOutcome) -> Episode {
    Episode {
        reward: o.reward,
        progress_m: o.progress_m,
        time_s: o.time_s,
        velocity_mps: o.velocity_mps,
        success: o.success,
    }
}

/// An evaluation: `episodes` seeds from `seed_base`, the pedestrian count fixed or a range.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EvalConfig {
    pub episodes: usize,
    pub peds: PedCount,
    pub seed_base: u64,
    pub mode: ActionMode,
    /// Environments stepped together (the inference batch).
    pub max_envs: usize,
    /// Obstacles to evaluate among, in place of the policy's own (out of distribution for a
    /// model trained in the open arena). Left out of the JSON when empty, so an evaluation
    /// in the policy's own scenario records the same settings as always.
    #[serde(skip_serializing_if = "ObstacleSpec::is_empty")]
    pub obstacles: ObstacleSpec,
    /// The arena and the robot's route to evaluate in, in place of the policy's own (a corridor
    /// or a doorway preset brings its own); left out of the JSON when not given.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub arena: Option<Arena>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub route: Option<RobotRoute>,
}

impl Default for EvalConfig {
    /// The paper's test: 5,000 episodes with 10 pedestrians, stochastic actions.
    fn default() -> Self {
        Self {
            episodes: 5000,
            peds: PedCount::Fixed(10),
            seed_base: 1_000_000,
            mode: ActionMode::Sample,
            max_envs: 64,
            obstacles: ObstacleSpec::default(),
            arena: None,
            route: None,
        }
    }
}

pub const MAX_EPISODES: usize = 1_000_000;

impl EvalConfig {
    pub fn validate(&self) -> Result<(), EvalError> {
        if !(1..=MAX_EPISODES).contains(&self.episodes) {
            return Err(EvalError::Setting {
                field: "episodes".into(),
                detail: format!("must be in 1..={MAX_EPISODES}, got {}", self.episodes),
            });
        }
        if !(1..=4096).contains(&self.max_envs) {
            return Err(EvalError::Setting {
                field: "max_envs".into(),
                detail: format!("must be in 1..=4096, got {}", self.max_envs),
            });
        }
        Ok(())
    }

    /// The scenario an evaluation of a policy trained in `base` runs: `base` with these
    /// pedestrians, and this arena, route and obstacles where they are given.
    pub fn scenario(&self, base: &ScenarioConfig) -> ScenarioConfig {
        ScenarioConfig {
            peds: self.peds,
            ..base.in_scene(self.arena, self.route.as_ref(), &self.obstacles)
        }
    }

    /// Evaluates in `scene`'s arena, route and obstacles, giving each only where it differs
    /// from the policy's own scenario `base` (so the record names what was changed).
    pub fn in_scene_of(self, scene: &ScenarioConfig, base: &ScenarioConfig) -> Self {
        Self {
            obstacles: scene.obstacles.clone(),
            arena: (scene.arena != base.arena).then_some(scene.arena),
            route: (scene.route != base.route).then(|| scene.route.clone()),
            ..self
        }
    }

    /// The episode seeds, the same for every model and condition.
    pub fn seeds(&self) -> impl Iterator<Item = u64> + '_ {
        (0..self.episodes as u64).map(|i| self.seed_base.wrapping_add(i))
    }
}

/// Evaluates `policy` under `cfg` in its own scenario (with `cfg.peds`); `on_chunk` receives
/// outcomes batch by batch (so they can be streamed out), then the summary is computed.
pub fn evaluate(
    policy: &Policy,
    cfg: &EvalConfig,
    cancel: &AtomicBool,
    mut on_chunk: impl FnMut(&[EpisodeOutcome]),
) -> Result<Summary, EvalError> {
    cfg.validate()?;
    let roll = rollout(policy, cfg);
    let jobs: Vec<EpisodeJob> = cfg
        .seeds()
        .map(|seed| EpisodeJob { head: 0, seed })
        .collect();
    let mut rows = Vec::with_capacity(jobs.len());
    roll.run(std::slice::from_ref(&policy.head), &jobs, cancel, |done| {
        rows.extend(done.iter().map(stats_row));
        on_chunk(done);
    })?;
    Ok(summarize(
        &rows,
        roll.scenario.full_progress_m(),
        &Bootstrap::default(),
    )?)
}

/// How `cfg` rolls `policy` out: its own scenario with `cfg`'s pedestrians (and obstacles,
/// where given) and action mode.
pub fn rollout<'a>(policy: &'a Policy, cfg: &EvalConfig) -> Rollout<'a> {
    Rollout {
        engine: policy.engine.as_ref(),
        scenario: Arc::new(cfg.scenario(policy.file.scenario())),
        mode: cfg.mode,
        max_envs: cfg.max_envs,
    }
}

/// A re-simulated episode: its outcome, every agent's position per step, and (when asked) the
/// newest observation frame at each step, as the policy saw it.
pub struct Replay {
    pub outcome: EpisodeOutcome,
    pub trajectory: cptrl_sim::Trajectory,
    /// `height · width` grey levels per step, reset frame first; empty unless asked for.
    pub frames: Vec<Vec<f32>>,
}

/// Re-simulates episode `seed` of an evaluation under `cfg`, recording every agent's position:
/// the same seed gives the same episode, bit for bit, as in the evaluation itself.
pub fn replay(
    policy: &Policy,
    cfg: &EvalConfig,
    seed: u64,
    with_frames: bool,
) -> Result<Replay, EvalError> {
    let roll = rollout(policy, cfg);
    let mut envs = EnvBatch::new(Arc::clone(&roll.scenario), 1, false)?;
    envs.set_recording(true);
    let mut obs = vec![0.0f32; roll.scenario.observation.len()];
    envs.reset(&[seed], None, ObsBuf::F32(&mut obs))?;
    let mut lanes = [Lane::new(seed, false)];
    let newest = |envs: &EnvBatch| {
        envs.env(0)
            .map(|e| e.newest_frame().to_vec())
            .ok_or(EvalError::Unfinished { slot: 0 })
    };
    let mut frames = vec![];
    loop {
        if with_frames {
            frames.push(newest(&envs)?);
        }
        if roll.step(&mut envs, &[0], &mut lanes, &mut obs, |_| &policy.head)?[0] {
            break;
        }
    }
    if with_frames {
        frames.push(newest(&envs)?);
    }
    let outcome = finished(&envs, 0)?;
    let trajectory = envs
        .env(0)
        .map(|e| e.world().trajectory().clone())
        .ok_or(EvalError::Unfinished { slot: 0 })?;
    Ok(Replay {
        outcome,
        trajectory,
        frames,
    })
}
