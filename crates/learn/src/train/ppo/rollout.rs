//! Stage 1's experience: every environment stepped `window` times by the current network,
//! episodes that end restarted on the run's next seeds.

use std::time::Instant;

use burn::prelude::*;
use burn::tensor::TensorData;
use burn::tensor::activation::log_softmax;
use rand::Rng;

use super::config::{Checkpoint, EpisodeTrail, PpoConfig};
use super::trainer::sim_err;
use crate::train::TrainError;
use crate::train::net::Net;
use cptrl_policy::build::CnnSpec;
use cptrl_sim::{EnvBatch, EpisodeOutcome, ObsBuf, StepBufs};

/// One update's experience, `envs × window` steps flattened step-major (`k = t·envs + i`).
pub(super) struct Rollout {
    pub(super) obs: Vec<f32>,
    pub(super) actions: Vec<i64>,
    pub(super) logps: Vec<f32>,
    pub(super) values: Vec<f32>,
    pub(super) rewards: Vec<f32>,
    pub(super) dones: Vec<bool>,
    /// The critic's values of the observations after the last step (GAE's bootstrap).
    pub(super) last_values: Vec<f32>,
    /// Episodes that ended during the rollout.
    pub(super) finished: Vec<EpisodeOutcome>,
    /// Seconds spent in the network's forward passes.
    pub(super) net_time_s: f64,
}

impl Rollout {
    fn new(steps: usize, obs_len: usize) -> Self {
        Self {
            obs: vec![0.0; steps * obs_len],
            actions: vec![0; steps],
            logps: vec![0.0; steps],
            values: vec![0.0; steps],
            rewards: vec![0.0; steps],
            dones: vec![false; steps],
            last_values: vec![],
            finished: vec![],
            net_time_s: 0.0,
        }
    }
}

/// Steps every environment `cfg.window` times with actions sampled from `policy_net` (one
/// batched forward per step, the draws from `run.rng`), resetting ended episodes on the run's
/// next seeds (in environment order) before the next step.
pub(super) fn collect_rollout(
    policy_net: &Net,
    envs: &mut EnvBatch,
    run: &mut Checkpoint,
    cfg: &PpoConfig,
    spec: &CnnSpec,
) -> Result<Rollout, TrainError> {
    let (e, t_len, a_n) = (envs.len(), cfg.window, spec.actions);
    let obs_len = spec.frames * spec.height_px * spec.width_px;
    let batch_n = e * t_len;
    let mut r = Rollout::new(batch_n, obs_len);
    let plain = policy_net.devices()[0].clone();
    // The current observations: written here once, then kept current by each step (and by the
    // resets of ended episodes), so no step reads them twice.
    let mut step_obs = vec![0.0f32; e * obs_len];
    envs.observe(None, ObsBuf::F32(&mut step_obs))
        .map_err(sim_err)?;
    let (mut rewards, mut terminated, mut truncated) =
        (vec![0.0; e], vec![false; e], vec![false; e]);
    let forward = |step_obs: &[f32], net_time_s: &mut f64| {
        let t0 = Instant::now();
        let input = Tensor::<4>::from_data(
            TensorData::new(
                step_obs.to_vec(),
                [e, spec.frames, spec.height_px, spec.width_px],
            ),
            &plain,
        );
        let out = policy_net.forward(input);
        *net_time_s += t0.elapsed().as_secs_f64();
        out
    };
    for t in 0..t_len {
        let (logits, value, _) = forward(&step_obs, &mut r.net_time_s);
        r.obs[t * e * obs_len..(t + 1) * e * obs_len].copy_from_slice(&step_obs);
        let t0 = Instant::now();
        let logp_all = log_softmax(logits, 1).into_data().try_to_vec::<f32>()?;
        let value = value.into_data().try_to_vec::<f32>()?;
        r.net_time_s += t0.elapsed().as_secs_f64();
        let picks: Vec<usize> = (0..e)
            .map(|i| sample(&logp_all[i * a_n..(i + 1) * a_n], run.rng.random()))
            .collect();
        let bufs = StepBufs {
            obs: ObsBuf::F32(&mut step_obs),
            rewards: &mut rewards,
            terminated: &mut terminated,
            truncated: &mut truncated,
        };
        let outcomes = envs.step(&picks, bufs).map_err(sim_err)?;
        let mut seeds = vec![0; e];
        for (i, outcome) in outcomes.into_iter().enumerate() {
            let k = t * e + i;
            r.actions[k] = picks[i] as i64;
            // Below the network's action count, which `train` checked fits.
            run.episodes[i].actions.push(picks[i] as u16);
            r.logps[k] = logp_all[i * a_n + picks[i]];
            r.values[k] = value[i];
            r.rewards[k] = rewards[i] as f32;
            r.dones[k] = terminated[i] || truncated[i];
            if let Some(o) = outcome {
                r.finished.push(o);
                seeds[i] = next_episode(run, i);
            }
        }
        let ended: Vec<bool> = r.dones[t * e..(t + 1) * e].to_vec();
        if ended.contains(&true) {
            envs.reset(&seeds, Some(&ended), ObsBuf::F32(&mut step_obs))
                .map_err(sim_err)?;
        }
    }
    let (_, last, _) = forward(&step_obs, &mut r.net_time_s);
    r.last_values = last.into_data().try_to_vec::<f32>()?;
    Ok(r)
}

/// Environment `i`'s episode ended: its trail starts over on the run's next seed, returned.
fn next_episode(run: &mut Checkpoint, i: usize) -> u64 {
    let seed = run.next_seed;
    run.episodes[i] = EpisodeTrail {
        seed,
        actions: vec![],
    };
    run.next_seed += 1;
    seed
}

/// The action whose cumulative probability first exceeds `u` (uniform in [0, 1)).
fn sample(logp: &[f32], u: f32) -> usize {
    let mut acc = 0.0;
    logp.iter()
        .position(|lp| {
            acc += lp.exp();
            u < acc
        })
        .unwrap_or(logp.len() - 1)
}
