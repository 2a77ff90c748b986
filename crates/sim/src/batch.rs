//! Many environments of one scenario stepped in lockstep, in parallel, writing their
//! observations straight into one caller-owned buffer: the Python vector env and
//! `cptrl bench env` run this.

use std::sync::Arc;

use rayon::prelude::*;

use super::SimError;
use super::config::ScenarioConfig;
use super::env::Env;
use super::world::{EpisodeOutcome, Termination};

/// The observation buffer of a whole batch, `[n, frames, height, width]` row-major: grey levels
/// in [0, 1] as `f32`, or the same scaled by 255 and rounded as `u8`.
pub enum ObsBuf<'a> {
    F32(&'a mut [f32]),
    U8(&'a mut [u8]),
}

impl ObsBuf<'_> {
    fn len(&self) -> usize {
        match self {
            ObsBuf::F32(b) => b.len(),
            ObsBuf::U8(b) => b.len(),
        }
    }

    /// One chunk of `len` values per environment.
    fn chunks(&mut self, len: usize) -> Vec<ObsBuf<'_>> {
        match self {
            ObsBuf::F32(b) => b.chunks_exact_mut(len).map(ObsBuf::F32).collect(),
            ObsBuf::U8(b) => b.chunks_exact_mut(len).map(ObsBuf::U8).collect(),
        }
    }
}

/// Where a batch step's per-environment results go (one entry per environment).
pub struct StepBufs<'a> {
    pub obs: ObsBuf<'a>,
    pub rewards: &'a mut [f64],
    /// Gymnasium's `terminated`: the goal or a collision ended the episode.
    pub terminated: &'a mut [bool],
    /// Gymnasium's `truncated`: the time limit ended it.
    pub truncated: &'a mut [bool],
}

/// `round(255·x)` for a grey level `x` in [0, 1], ties to even (numpy's `round`): adding 2²³
/// leaves an `f32` no fraction bits, so the sum rounds as the FPU does, and the loop vectorises
/// where `f32::round` would call libm per pixel (4× slower over a whole observation).
fn to_u8(x: f32) -> u8 {
    const NO_FRACTION: f32 = 8_388_608.0;
    ((x.clamp(0.0, 1.0) * 255.0 + NO_FRACTION) - NO_FRACTION) as u8
}

struct Slot {
    env: Env,
    /// The `f32` observation, for `u8` output.
    scratch: Vec<f32>,
    /// The episode ended on the previous step.
    done: bool,
    /// An episode was started since construction.
    started: bool,
    /// Seed of this slot's next autoreset episode.
    next_seed: u64,
}

impl Slot {
    fn write_observation(&mut self, out: ObsBuf<'_>) {
        match out {
            ObsBuf::F32(dst) => self.env.write_observation(dst),
            ObsBuf::U8(dst) => {
                self.env.write_observation(&mut self.scratch);
                for (d, &x) in dst.iter_mut().zip(&self.scratch) {
                    *d = to_u8(x);
                }
            }
        }
    }

    fn reset(&mut self, seed: u64, stride: u64, obs: ObsBuf<'_>) -> Result<(), SimError> {
        self.env.reset(seed)?;
        self.done = false;
        self.started = true;
        self.next_seed = seed.wrapping_add(stride);
        self.write_observation(obs);
        Ok(())
    }
}

/// `n` environments of one scenario. Environment `i` reset on seed `s` plays, with autoreset,
/// `s`, `s + n`, `s + 2n`, … so seeds `base + i` enumerate `base, base + 1, …` across the batch,
/// none repeated; every episode equals [`Env`]'s (and `cptrl sim run`'s) for its seed.
pub struct EnvBatch {
    slots: Vec<Slot>,
    cfg: Arc<ScenarioConfig>,
    autoreset: bool,
}

impl EnvBatch {
    /// With `autoreset`, the step after an episode ends resets that environment (its action
    /// ignored, reward 0, both flags false): gymnasium ≥ 1.0's default, "next-step" autoreset.
    /// Without, stepping an environment whose episode ended is an error.
    pub fn new(cfg: Arc<ScenarioConfig>, n: usize, autoreset: bool) -> Result<Self, SimError> {
        cfg.validate()?;
        let obs_len = cfg.observation.len();
        let slots = (0..n)
            .map(|_| {
                Ok(Slot {
                    env: Env::new(Arc::clone(&cfg))?,
                    scratch: vec![0.0; obs_len],
                    done: false,
                    started: false,
                    next_seed: 0,
                })
            })
            .collect::<Result<_, SimError>>()?;
        Ok(Self {
            slots,
            cfg,
            autoreset,
        })
    }

    pub fn len(&self) -> usize {
        self.slots.len()
    }

    pub fn is_empty(&self) -> bool {
        self.slots.is_empty()
    }

    pub fn config(&self) -> &Arc<ScenarioConfig> {
        &self.cfg
    }

    pub fn env(&self, i: usize) -> Option<&Env> {
        self.slots.get(i).map(|s| &s.env)
    }

    fn check(&self, what: &str, len: usize, per_env: usize) -> Result<(), SimError> {
        let want = self.slots.len() * per_env;
        if len == want {
            Ok(())
        } else {
            Err(SimError::Config(format!(
                "{what} has {len} values; {} environments need {want}",
                self.slots.len()
            )))
        }
    }

    /// Starts environment `i` on `seeds[i]` wherever `mask[i]` (all without a mask) and writes
    /// those environments' first observations.
    pub fn reset(
        &mut self,
        seeds: &[u64],
        mask: Option<&[bool]>,
        mut obs: ObsBuf<'_>,
    ) -> Result<(), SimError> {
        self.check("seeds", seeds.len(), 1)?;
        if let Some(m) = mask {
            self.check("mask", m.len(), 1)?;
        }
        let per = self.cfg.observation.len();
        self.check("obs", obs.len(), per)?;
        let stride = self.slots.len() as u64;
        self.slots
            .par_iter_mut()
            .zip(obs.chunks(per))
            .enumerate()
            .filter(|(i, _)| mask.is_none_or(|m| m[*i]))
            .try_for_each(|(i, (slot, chunk))| slot.reset(seeds[i], stride, chunk))
    }

    /// Resets, on their next seeds, the environments whose episode ended, writing only their
    /// first observations; returns their indices (the "same-step" autoreset of
    /// Stable-Baselines3, which resets as soon as an episode ends).
    pub fn reset_ended(&mut self, mut obs: ObsBuf<'_>) -> Result<Vec<usize>, SimError> {
        let per = self.cfg.observation.len();
        self.check("obs", obs.len(), per)?;
        let stride = self.slots.len() as u64;
        let ended = (self.slots.iter().enumerate())
            .filter(|(_, s)| s.done)
            .map(|(i, _)| i)
            .collect();
        self.slots
            .par_iter_mut()
            .zip(obs.chunks(per))
            .filter(|(slot, _)| slot.done)
            .try_for_each(|(slot, chunk)| slot.reset(slot.next_seed, stride, chunk))?;
        Ok(ended)
    }

    /// Writes the current observation of each environment where `mask[i]` (all without one).
    pub fn observe(&mut self, mask: Option<&[bool]>, mut obs: ObsBuf<'_>) -> Result<(), SimError> {
        if let Some(m) = mask {
            self.check("mask", m.len(), 1)?;
        }
        let per = self.cfg.observation.len();
        self.check("obs", obs.len(), per)?;
        self.slots
            .par_iter_mut()
            .zip(obs.chunks(per))
            .enumerate()
            .filter(|(i, _)| mask.is_none_or(|m| m[*i]))
            .for_each(|(_, (slot, chunk))| slot.write_observation(chunk));
        Ok(())
    }

    /// Records every agent's position at each step (for replays), in every environment.
    pub fn set_recording(&mut self, on: bool) {
        for s in &mut self.slots {
            s.env.world_mut().set_recording(on);
        }
    }

    /// Writes the observations of the environments `which`, one after another in that order,
    /// into `out` (`f32`): the inference batch of the episodes still running.
    pub fn observe_listed(&self, which: &[usize], out: &mut [f32]) -> Result<(), SimError> {
        let per = self.cfg.observation.len();
        if out.len() != which.len() * per {
            return Err(SimError::Config(format!(
                "obs has {} values; {} environments need {}",
                out.len(),
                which.len(),
                which.len() * per
            )));
        }
        for (chunk, &i) in out.chunks_exact_mut(per).zip(which) {
            let slot = self.slots.get(i).ok_or(SimError::NotRunning { index: i })?;
            slot.env.write_observation(chunk);
        }
        Ok(())
    }

    /// Steps the environments `which` (ascending) in parallel, each with the action `act(k, i,
    /// state)` picks — `k` its position in `which`, `i` its index, `state` its entry of
    /// `states` (one per environment) — and returns whether each one's episode ended.
    pub fn step_listed<S: Send>(
        &mut self,
        which: &[usize],
        states: &mut [S],
        act: impl Fn(usize, usize, &mut S) -> usize + Sync,
    ) -> Result<Vec<bool>, SimError> {
        self.check("states", states.len(), 1)?;
        if !which.windows(2).all(|w| w[0] < w[1]) || which.last() >= Some(&self.slots.len()) {
            return Err(SimError::Config(
                "environments to step must be ascending indices of the batch".into(),
            ));
        }
        if let Some(&i) = which
            .iter()
            .find(|&&i| !self.slots[i].started || self.slots[i].done)
        {
            return Err(SimError::NotRunning { index: i });
        }
        let k_actions = self.cfg.num_actions();
        let mut live = Vec::with_capacity(which.len());
        let mut next = which.iter().peekable();
        for (i, (slot, state)) in self.slots.iter_mut().zip(states.iter_mut()).enumerate() {
            if next.peek() == Some(&&i) {
                next.next();
                live.push((live.len(), i, slot, state));
            }
        }
        live.into_par_iter()
            .map(|(k, i, slot, state)| {
                let action = act(k, i, state);
                if action >= k_actions {
                    return Err(SimError::ActionAt {
                        index: i,
                        action,
                        actions: k_actions,
                    });
                }
                let ended = slot.env.step(action)?.termination.is_some();
                slot.done = ended;
                Ok(ended)
            })
            .collect()
    }

    /// Steps environment `i` with `actions[i]` (all checked before any moves) and writes its
    /// observation, reward and flags; returns the outcome of each episode that ended.
    pub fn step(
        &mut self,
        actions: &[usize],
        out: StepBufs<'_>,
    ) -> Result<Vec<Option<EpisodeOutcome>>, SimError> {
        let StepBufs {
            mut obs,
            rewards,
            terminated,
            truncated,
        } = out;
        self.check("actions", actions.len(), 1)?;
        self.check("rewards", rewards.len(), 1)?;
        self.check("terminated", terminated.len(), 1)?;
        self.check("truncated", truncated.len(), 1)?;
        let per = self.cfg.observation.len();
        self.check("obs", obs.len(), per)?;
        let k = self.cfg.num_actions();
        if let Some((i, &a)) = actions.iter().enumerate().find(|(_, a)| **a >= k) {
            return Err(SimError::ActionAt {
                index: i,
                action: a,
                actions: k,
            });
        }
        let autoreset = self.autoreset;
        if let Some(i) = (self.slots.iter()).position(|s| !s.started || (s.done && !autoreset)) {
            return Err(SimError::NotRunning { index: i });
        }
        let stride = self.slots.len() as u64;
        self.slots
            .par_iter_mut()
            .zip(obs.chunks(per))
            .zip(rewards.par_iter_mut())
            .zip(terminated.par_iter_mut().zip(truncated.par_iter_mut()))
            .zip(actions.par_iter())
            .map(|((((slot, obs), reward), (term, trunc)), &action)| {
                if slot.done {
                    // Autoreset: this step starts the slot's next episode.
                    (*reward, *term, *trunc) = (0.0, false, false);
                    slot.reset(slot.next_seed, stride, obs)?;
                    return Ok(None);
                }
                let result = slot.env.step(action)?;
                *reward = result.reward;
                *term = matches!(
                    result.termination,
                    Some(Termination::Goal | Termination::Collision)
                );
                *trunc = result.termination == Some(Termination::Timeout);
                slot.write_observation(obs);
                slot.done = result.termination.is_some();
                Ok(slot.env.world().outcome().filter(|_| slot.done))
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> Arc<ScenarioConfig> {
        let mut cfg = ScenarioConfig::default();
        cfg.observation.width_px = 24;
        cfg.observation.height_px = 24;
        Arc::new(cfg)
    }

    /// Rewards of the episode of `seed` under `actions(step)`, stepped by one `Env`.
    fn single(cfg: &Arc<ScenarioConfig>, seed: u64, actions: impl Fn(usize) -> usize) -> Vec<f64> {
        let mut env = Env::new(Arc::clone(cfg)).unwrap();
        env.reset(seed).unwrap();
        let mut rewards = vec![];
        for t in 0.. {
            let r = env.step(actions(t)).unwrap();
            rewards.push(r.reward);
            if r.termination.is_some() {
                break;
            }
        }
        rewards
    }

    #[test]
    fn a_batch_plays_each_envs_seeds_exactly_as_one_env_does_with_next_step_autoreset() {
        let (n, cfg) = (3, small());
        let mut batch = EnvBatch::new(Arc::clone(&cfg), n, true).unwrap();
        let len = cfg.observation.len();
        let mut obs = vec![0f32; n * len];
        batch
            .reset(&[10, 11, 12], None, ObsBuf::F32(&mut obs))
            .unwrap();
        let action = |t: usize, i: usize| (7 * t + 3 * i) % 33;
        let (mut rewards, mut term, mut trunc) = (vec![0.0; n], vec![false; n], vec![false; n]);
        let mut played: Vec<Vec<Vec<f64>>> = vec![vec![vec![]]; n];
        let mut starts = vec![vec![0usize]; n];
        let mut ended_before = vec![false; n];
        for t in 0..250 {
            let actions: Vec<usize> = (0..n).map(|i| action(t, i)).collect();
            let bufs = StepBufs {
                obs: ObsBuf::F32(&mut obs),
                rewards: &mut rewards,
                terminated: &mut term,
                truncated: &mut trunc,
            };
            let outcomes = batch.step(&actions, bufs).unwrap();
            for i in 0..n {
                if ended_before[i] {
                    assert_eq!((rewards[i], term[i], trunc[i]), (0.0, false, false));
                    played[i].push(vec![]);
                    starts[i].push(t + 1);
                } else {
                    played[i].last_mut().unwrap().push(rewards[i]);
                }
                ended_before[i] = term[i] || trunc[i];
                assert_eq!(outcomes[i].is_some(), ended_before[i]);
            }
        }
        for i in 0..n {
            // Every finished episode: seed 10 + i + k·n, the same rewards as one Env gives.
            let finished = played[i].len() - usize::from(!ended_before[i]);
            assert!(finished >= 1, "env {i} finished no episode");
            for k in 0..finished {
                let seed = (10 + i + k * n) as u64;
                let t0 = starts[i][k];
                assert_eq!(
                    played[i][k],
                    single(&cfg, seed, |t| action(t0 + t, i)),
                    "env {i} episode {k}"
                );
            }
        }
    }

    #[test]
    fn bad_actions_and_unstarted_envs_are_refused_before_anything_moves() {
        let cfg = small();
        let len = cfg.observation.len();
        let mut batch = EnvBatch::new(Arc::clone(&cfg), 2, false).unwrap();
        let mut obs = vec![0u8; 2 * len];
        let (mut r, mut a, mut b) = (vec![0.0; 2], vec![false; 2], vec![false; 2]);
        let mut step = |batch: &mut EnvBatch, actions: &[usize]| {
            let bufs = StepBufs {
                obs: ObsBuf::U8(&mut obs),
                rewards: &mut r,
                terminated: &mut a,
                truncated: &mut b,
            };
            batch.step(actions, bufs)
        };
        assert!(matches!(
            step(&mut batch, &[0, 0]),
            Err(SimError::NotRunning { index: 0 })
        ));
        let mut first = vec![0u8; 2 * len];
        batch.reset(&[1, 2], None, ObsBuf::U8(&mut first)).unwrap();
        let before = batch.env(1).unwrap().world().robot();
        let e = step(&mut batch, &[1, 33]).unwrap_err();
        assert!(
            matches!(
                e,
                SimError::ActionAt {
                    index: 1,
                    action: 33,
                    actions: 33
                }
            ),
            "{e}"
        );
        assert_eq!(batch.env(1).unwrap().world().robot(), before);
        assert!(step(&mut batch, &[1]).is_err());
    }
}
