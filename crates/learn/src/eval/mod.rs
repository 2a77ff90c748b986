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
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use cptrl_policy::head::select;
use cptrl_policy::{ActionMode, Head, InferenceEngine, Policy, PolicyError};
use cptrl_risk::RiskError;
use cptrl_risk::stats::{Bootstrap, Episode, Summary, summarize};
use cptrl_sim::{Env, EpisodeOutcome, PedCount, ScenarioConfig, SimError};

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
        mut on_done: impl FnMut(&[EpisodeOutcome]),
    ) -> Result<Vec<EpisodeOutcome>, EvalError> {
        let (engine, scenario, mode, max_envs) =
            (self.engine, &self.scenario, self.mode, self.max_envs);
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
        let mut envs: Vec<Env> = (0..max_envs.min(jobs.len()))
            .map(|_| Env::new(Arc::clone(scenario)))
            .collect::<Result<_, _>>()?;
        let mut rngs = vec![ChaCha8Rng::seed_from_u64(0); envs.len()];
        let mut batch = vec![0.0f32; envs.len() * obs_len];
        let mut outcomes = Vec::with_capacity(jobs.len());
        for chunk in jobs.chunks(envs.len().max(1)) {
            let envs = &mut envs[..chunk.len()];
            for ((env, rng), job) in envs.iter_mut().zip(rngs.iter_mut()).zip(chunk) {
                env.reset(job.seed)?;
                *rng = ChaCha8Rng::seed_from_u64(job.seed);
                rng.set_stream(ACTION_STREAM);
            }
            let mut alive: Vec<usize> = (0..chunk.len()).collect();
            while !alive.is_empty() {
                if cancel.load(Ordering::Relaxed) {
                    return Err(EvalError::Cancelled);
                }
                let n = alive.len();
                for (slot, &i) in batch.chunks_exact_mut(obs_len).zip(&alive) {
                    envs[i].write_observation(slot);
                }
                let out = engine.run(&batch[..n * obs_len], n)?;
                let features = out.features.len() / n;
                // Pair each live environment with its feature row, then step them in parallel.
                let mut live: Vec<(&mut Env, &mut ChaCha8Rng, &EpisodeJob, &[f32])> =
                    Vec::with_capacity(n);
                let mut k = 0;
                for (i, (env, rng)) in envs.iter_mut().zip(rngs.iter_mut()).enumerate() {
                    if alive.get(k) == Some(&i) {
                        live.push((
                            env,
                            rng,
                            &chunk[i],
                            &out.features[k * features..(k + 1) * features],
                        ));
                        k += 1;
                    }
                }
                let ended: Vec<bool> = live
                    .into_par_iter()
                    .map(|(env, rng, job, f)| {
                        let logits = heads[job.head].logits(f);
                        let action = select(&logits, mode, rng);
                        env.step(action).map(|r| r.termination.is_some())
                    })
                    .collect::<Result<_, _>>()?;
                alive = alive
                    .into_iter()
                    .zip(ended)
                    .filter(|(_, e)| !e)
                    .map(|(i, _)| i)
                    .collect();
            }
            let done: Vec<EpisodeOutcome> = envs
                .iter()
                .map(|e| {
                    e.world()
                        .outcome()
                        .expect("every episode in the chunk ended")
                })
                .collect();
            on_done(&done);
            outcomes.extend(done);
        }
        Ok(outcomes)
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
        }
    }
}

pub const MAX_EPISODES: usize = 1_000_000;

impl EvalConfig {
    pub fn validate(&self) -> Result<(), EvalError> {
        if !(1..=MAX_EPISODES).contains(&self.episodes) {
            return Err(EvalError::Config(format!(
                "episodes must be in 1..={MAX_EPISODES}, got {}",
                self.episodes
            )));
        }
        if !(1..=4096).contains(&self.max_envs) {
            return Err(EvalError::Config(format!(
                "max_envs must be in 1..=4096, got {}",
                self.max_envs
            )));
        }
        Ok(())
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

/// How `cfg` rolls `policy` out: its own scenario with `cfg`'s pedestrians and action mode.
pub fn rollout<'a>(policy: &'a Policy, cfg: &EvalConfig) -> Rollout<'a> {
    let mut scenario = policy.file.scenario.clone();
    scenario.peds = cfg.peds;
    Rollout {
        engine: policy.engine.as_ref(),
        scenario: Arc::new(scenario),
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
    let mut env = Env::new(Arc::clone(&roll.scenario))?;
    env.world_mut().set_recording(true);
    env.reset(seed)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(ACTION_STREAM);
    let mut obs = vec![0.0f32; roll.scenario.observation.len()];
    let mut frames = vec![];
    loop {
        if with_frames {
            frames.push(env.newest_frame().to_vec());
        }
        env.write_observation(&mut obs);
        let out = policy.engine.run(&obs, 1)?;
        let action = select(&policy.head.logits(&out.features), cfg.mode, &mut rng);
        if env.step(action)?.termination.is_some() {
            break;
        }
    }
    if with_frames {
        frames.push(env.newest_frame().to_vec());
    }
    let world = env.world();
    Ok(Replay {
        outcome: world.outcome().expect("the episode ended"),
        trajectory: world.trajectory().clone(),
        frames,
    })
}
