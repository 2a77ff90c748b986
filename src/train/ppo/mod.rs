//! Stage 1: PPO (Schulman et al. 2017) for the CNN policy, on CrowdSim, in Rust.
//!
//! Atari settings as the paper says, "except with shorter windows (16 steps) and more windows per
//! batch (64)": 64 environments step in parallel for 16 steps (one batched forward per step),
//! then 4 epochs of minibatch updates of the clipped surrogate, value loss and entropy bonus with
//! Adam, learning rate and clip range annealed linearly to zero, gradients clipped, advantages
//! (GAE(λ)) normalised per minibatch. The network is burn's (Flex CPU backend, autodiff); the
//! result is exported through [`crate::policy::build`] and checked against tract. The loss and
//! advantage maths live in [`loss`].

mod loss;

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use burn::grad_clipping::GradientClippingConfig;
use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::*;
use burn::tensor::TensorData;
use burn::tensor::activation::log_softmax;
use prost::Message;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

pub use loss::{Loss, gae, normalise, ppo_loss};

use super::TrainError;
use super::net::Net;
use crate::eval::{EvalConfig, evaluate};
use crate::policy::build::{CnnSpec, CnnWeights, ConvSpec, HeadStyle, Naming, to_onnx};
use crate::policy::contract::standard_metadata;
use crate::policy::{ActionMode, Lineage, Policy};
use crate::sim::{Env, FrameMode, PedCount, ScenarioConfig};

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
    /// Epochs over each batch (Atari: 3; 4 as in the reference runs).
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
        }
    }
}

/// Held-out evaluation seeds start here; training episodes use seeds below it.
pub const HELD_OUT_SEED_BASE: u64 = 1 << 40;

impl PpoConfig {
    pub fn validate(&self) -> Result<(), TrainError> {
        let bad = |m: &str| Err(TrainError::Config(m.into()));
        if !(1..=4096).contains(&self.envs)
            || !(1..=4096).contains(&self.window)
            || self.epochs == 0
            || self.minibatch == 0
        {
            return bad("envs and window must be in 1..=4096, epochs and minibatch positive");
        }
        if self.minibatch > self.envs * self.window {
            return bad("minibatch must not exceed envs × window");
        }
        if !(self.lr > 0.0
            && self.clip > 0.0
            && (0.0..=1.0).contains(&self.gamma)
            && (0.0..=1.0).contains(&self.lambda))
        {
            return bad("lr and clip must be positive, gamma and lambda in [0, 1]");
        }
        // A run of no update would store an untrained network as a Stage 1 policy (any positive
        // count runs at least one update of envs × window steps).
        if self.total_steps == 0 || self.stop_at_steps == Some(0) {
            return bad(
                "total_steps and stop_at_steps must be positive: a run needs at least one update",
            );
        }
        self.scenario()
            .validate()
            .map_err(|e| TrainError::Config(e.to_string()))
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

    /// The scenario trained on: the paper's, with the preset's observation size.
    pub fn scenario(&self) -> ScenarioConfig {
        let spec = self.preset.spec();
        let mut s = ScenarioConfig {
            peds: self.peds,
            ..ScenarioConfig::default()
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

/// The resumable state of a training run. Adam's moments are not kept: a resumed run restarts
/// them (they adapt within a few dozen steps).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Checkpoint {
    pub config: PpoConfig,
    pub weights: CnnWeights,
    pub update: u64,
    pub next_seed: u64,
    pub rng: ChaCha8Rng,
    pub curve: Vec<CurvePoint>,
}

/// The policy file of `weights`, checked: tract's outputs on a few observations must match the
/// training network's (1e-4), or the export is refused.
pub fn export(
    net: &Net,
    weights: &CnnWeights,
    scenario: &ScenarioConfig,
    lineage: &Lineage,
    device: &Device,
) -> Result<Vec<u8>, TrainError> {
    let bytes = to_onnx(
        weights,
        Naming::Cptrl,
        HeadStyle::Gemm,
        &standard_metadata(scenario, lineage),
    )
    .encode_to_vec();
    let policy = Policy::from_bytes(&bytes)?;
    let s = &weights.spec;
    let len = s.frames * s.height_px * s.width_px;
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let obs: Vec<f32> = (0..3 * len).map(|_| rng.random()).collect();
    let out = policy.engine.run(&obs, 3)?;
    let (logits, value, _) = net.valid().forward(Tensor::from_data(
        TensorData::new(obs, [3, s.frames, s.height_px, s.width_px]),
        device,
    ));
    let get = |t: Tensor<2>| t.into_data().try_to_vec::<f32>().expect("float");
    let worst = get(logits)
        .iter()
        .zip(&out.logits)
        .chain(get(value).iter().zip(&out.value))
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    if worst > 1e-4 {
        return Err(TrainError::Objective(format!(
            "exported model differs from the trained network by {worst}"
        )));
    }
    Ok(bytes)
}

/// Progress after each update.
pub struct Progress<'a> {
    pub update: u64,
    pub updates: u64,
    pub point: &'a CurvePoint,
}

/// Trains (or resumes from `checkpoint`) and returns the final checkpoint; `on_update` hears
/// every update. Cancellation stops after the current update, checkpointed.
pub fn train(
    cfg: &PpoConfig,
    checkpoint: Option<&Path>,
    checkpoint_every: u64,
    cancel: &AtomicBool,
    mut on_update: impl FnMut(&Progress<'_>),
) -> Result<Checkpoint, TrainError> {
    cfg.validate()?;
    let spec = cfg.preset.spec();
    let scenario = Arc::new(cfg.scenario());
    let mut run = match checkpoint.filter(|p| p.exists()) {
        Some(p) => {
            let bytes = std::fs::read(p)
                .map_err(|e| TrainError::Checkpoint(format!("{}: {e}", p.display())))?;
            let c: Checkpoint = serde_json::from_slice(&bytes)
                .map_err(|e| TrainError::Checkpoint(format!("{}: {e}", p.display())))?;
            let norm = |c: &PpoConfig| PpoConfig {
                total_steps: 0,
                stop_at_steps: None,
                eval_every: 0,
                eval_episodes: 0,
                ..c.clone()
            };
            if norm(&c.config) != norm(cfg) {
                return Err(TrainError::Checkpoint(
                    "the checkpoint holds a run with other settings".into(),
                ));
            }
            Checkpoint {
                config: cfg.clone(),
                ..c
            }
        }
        None => Checkpoint {
            config: cfg.clone(),
            weights: CnnWeights::random(&spec, cfg.seed),
            update: 0,
            next_seed: 0,
            rng: ChaCha8Rng::seed_from_u64(cfg.seed),
            curve: vec![],
        },
    };
    let device = Device::flex().autodiff();
    let mut net = Net::from_weights(&run.weights, &device);
    let mut optim = AdamConfig::new()
        .with_epsilon(1e-5)
        .with_grad_clipping(Some(GradientClippingConfig::Norm(cfg.max_grad_norm as f32)))
        .init();
    let obs_len = scenario.observation.len();
    let (e, t_len) = (cfg.envs, cfg.window);
    let mut envs: Vec<Env> = (0..e)
        .map(|_| Env::new(Arc::clone(&scenario)))
        .collect::<Result<_, _>>()
        .map_err(crate::eval::EvalError::from)?;
    for env in &mut envs {
        env.reset(run.next_seed)
            .map_err(crate::eval::EvalError::from)?;
        run.next_seed += 1;
    }
    let (updates, run_updates) = (cfg.updates(), cfg.run_updates());
    let batch_n = e * t_len;
    let mut obs_buf = vec![0.0f32; batch_n * obs_len];
    let mut step_obs = vec![0.0f32; e * obs_len];
    while run.update < run_updates {
        if cancel.load(Ordering::Relaxed) {
            break;
        }
        let started = Instant::now();
        let mut net_time = 0.0;
        let frac = if cfg.anneal {
            1.0 - run.update as f64 / updates as f64
        } else {
            1.0
        };
        let (lr, clip) = (cfg.lr * frac, (cfg.clip * frac) as f32);
        let (mut actions, mut logps, mut values, mut rewards, mut dones) = (
            vec![0i64; batch_n],
            vec![0f32; batch_n],
            vec![0f32; batch_n],
            vec![0f32; batch_n],
            vec![false; batch_n],
        );
        let mut finished = vec![];
        let policy_net = net.valid();
        let plain = policy_net.devices()[0].clone();
        for t in 0..t_len {
            for (slot, env) in step_obs.chunks_exact_mut(obs_len).zip(&envs) {
                env.write_observation(slot);
            }
            obs_buf[t * e * obs_len..(t + 1) * e * obs_len].copy_from_slice(&step_obs);
            let t0 = Instant::now();
            let input = Tensor::<4>::from_data(
                TensorData::new(
                    step_obs.clone(),
                    [e, spec.frames, spec.height_px, spec.width_px],
                ),
                &plain,
            );
            let (logits, value, _) = policy_net.forward(input);
            let logp_all = log_softmax(logits, 1)
                .into_data()
                .try_to_vec::<f32>()
                .expect("float");
            let value = value.into_data().try_to_vec::<f32>().expect("float");
            net_time += t0.elapsed().as_secs_f64();
            let a_n = spec.actions;
            let picks: Vec<usize> = (0..e)
                .map(|i| {
                    let u: f32 = run.rng.random();
                    let row = &logp_all[i * a_n..(i + 1) * a_n];
                    let mut acc = 0.0;
                    row.iter()
                        .position(|lp| {
                            acc += lp.exp();
                            u < acc
                        })
                        .unwrap_or(a_n - 1)
                })
                .collect();
            let results: Vec<_> = envs
                .par_iter_mut()
                .zip(&picks)
                .map(|(env, &a)| env.step(a))
                .collect::<Result<_, _>>()
                .map_err(crate::eval::EvalError::from)?;
            for (i, r) in results.iter().enumerate() {
                let k = t * e + i;
                actions[k] = picks[i] as i64;
                logps[k] = logp_all[i * a_n + picks[i]];
                values[k] = value[i];
                rewards[k] = r.reward as f32;
                dones[k] = r.termination.is_some();
                if dones[k] {
                    finished.push(envs[i].world().outcome().expect("ended"));
                    envs[i]
                        .reset(run.next_seed)
                        .map_err(crate::eval::EvalError::from)?;
                    run.next_seed += 1;
                }
            }
        }
        for (slot, env) in step_obs.chunks_exact_mut(obs_len).zip(&envs) {
            env.write_observation(slot);
        }
        let t0 = Instant::now();
        let (_, last, _) = policy_net.forward(Tensor::from_data(
            TensorData::new(
                step_obs.clone(),
                [e, spec.frames, spec.height_px, spec.width_px],
            ),
            &plain,
        ));
        let last = last.into_data().try_to_vec::<f32>().expect("float");
        net_time += t0.elapsed().as_secs_f64();
        let (advantages, returns) = gae(
            &rewards,
            &values,
            &dones,
            &last,
            cfg.gamma as f32,
            cfg.lambda as f32,
        );

        let mut order: Vec<usize> = (0..batch_n).collect();
        let (mut sums, mut count) = ([0.0f64; 5], 0.0);
        let t0 = Instant::now();
        for _ in 0..cfg.epochs {
            order.shuffle(&mut run.rng);
            for mb in order.chunks(cfg.minibatch) {
                let n = mb.len();
                let mut x = Vec::with_capacity(n * obs_len);
                for &k in mb {
                    x.extend_from_slice(&obs_buf[k * obs_len..(k + 1) * obs_len]);
                }
                let pick = |v: &[f32]| mb.iter().map(|&k| v[k]).collect::<Vec<f32>>();
                let mut adv = pick(&advantages);
                normalise(&mut adv);
                let acts: Vec<i64> = mb.iter().map(|&k| actions[k]).collect();
                let (logits, value, _) = net.forward(Tensor::from_data(
                    TensorData::new(x, [n, spec.frames, spec.height_px, spec.width_px]),
                    &device,
                ));
                let loss = ppo_loss(
                    logits,
                    value,
                    &acts,
                    &pick(&logps),
                    &adv,
                    &pick(&returns),
                    clip,
                    cfg.vf_coef as f32,
                    cfg.ent_coef as f32,
                );
                let grads = GradientsParams::from_grads(loss.total.backward(), &net);
                net = optim.step(lr, net, grads);
                for (s, v) in sums.iter_mut().zip([
                    loss.policy,
                    loss.value,
                    loss.entropy,
                    loss.approx_kl,
                    loss.clip_fraction,
                ]) {
                    *s += f64::from(v);
                }
                count += 1.0;
            }
        }
        net_time += t0.elapsed().as_secs_f64();
        run.update += 1;
        let wall = started.elapsed().as_secs_f64();
        let mean = |f: &dyn Fn(&crate::sim::EpisodeOutcome) -> f64| {
            (!finished.is_empty())
                .then(|| finished.iter().map(f).sum::<f64>() / finished.len() as f64)
        };
        let mut point = CurvePoint {
            update: run.update,
            env_steps: run.update * batch_n as u64,
            episodes: finished.len(),
            mean_reward: mean(&|o| o.reward),
            success_rate: mean(&|o| f64::from(u8::from(o.success))),
            mean_length: mean(&|o| f64::from(o.steps)),
            policy_loss: sums[0] / count,
            value_loss: sums[1] / count,
            entropy: sums[2] / count,
            approx_kl: sums[3] / count,
            clip_fraction: sums[4] / count,
            lr,
            steps_per_s: batch_n as f64 / wall,
            network_share: net_time / wall,
            eval_mean_reward: None,
            eval_success_rate: None,
        };
        let last_update = run.update == run_updates || cancel.load(Ordering::Relaxed);
        if (cfg.eval_every > 0 && run.update % cfg.eval_every == 0)
            || last_update
            || run.update % checkpoint_every.max(1) == 0
        {
            run.weights = net.to_weights(&spec);
        }
        // A cancelled run skips the evaluation (it would stop at once) and goes straight to its
        // checkpoint.
        if cfg.eval_every > 0
            && (run.update % cfg.eval_every == 0 || last_update)
            && cfg.eval_episodes > 0
            && !cancel.load(Ordering::Relaxed)
        {
            let bytes = export(&net, &run.weights, &scenario, &Lineage::default(), &device)?;
            let policy = Policy::from_bytes(&bytes)?;
            let ecfg = EvalConfig {
                episodes: cfg.eval_episodes,
                peds: cfg.peds,
                seed_base: HELD_OUT_SEED_BASE,
                mode: ActionMode::Sample,
                max_envs: 64,
            };
            let s = evaluate(&policy, &ecfg, cancel, |_| {})?;
            point.eval_mean_reward = Some(s.rewards.mean.mean);
            point.eval_success_rate = Some(s.behaviour.success);
        }
        run.curve.push(point);
        if let Some(p) = checkpoint
            && (run.update % checkpoint_every.max(1) == 0 || last_update)
        {
            let json = serde_json::to_vec(&run).expect("checkpoint serialises");
            crate::fsio::write_atomic(p, &json)
                .map_err(|e| TrainError::Checkpoint(format!("{}: {e}", p.display())))?;
        }
        on_update(&Progress {
            update: run.update,
            updates: run_updates,
            point: run.curve.last().expect("pushed"),
        });
    }
    run.weights = net.to_weights(&spec);
    Ok(run)
}

/// The Stage 1 policy file of a finished (or interrupted) run.
pub fn export_run(run: &Checkpoint) -> Result<Vec<u8>, TrainError> {
    let device = Device::flex();
    let net = Net::from_weights(&run.weights, &device);
    let lineage = Lineage {
        stage: "stage1".into(),
        settings: Some(serde_json::to_value(&run.config).expect("serialises")),
        ..Lineage::default()
    };
    export(
        &net,
        &run.weights,
        &run.config.scenario(),
        &lineage,
        &device,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn burn_and_cptrl_weights_round_trip_and_agree_with_the_reference_forward() {
        let spec = Preset::Tiny.spec();
        let w = CnnWeights::random(&spec, 3);
        let device = Device::flex();
        let net = Net::from_weights(&w, &device);
        assert_eq!(net.to_weights(&spec), w);
        let obs: Vec<f32> = (0..4 * 32 * 32)
            .map(|k| ((k * 37) % 101) as f32 / 101.0)
            .collect();
        let (logits, value, _) = net.forward(Tensor::from_data(
            TensorData::new(obs.clone(), [1, 4, 32, 32]),
            &device,
        ));
        let (l_ref, v_ref, _) = w.forward(&obs);
        let l = logits.into_data().try_to_vec::<f32>().unwrap();
        assert!(l.iter().zip(&l_ref).all(|(a, b)| (a - b).abs() < 1e-4));
        assert!((value.into_data().try_to_vec::<f32>().unwrap()[0] - v_ref).abs() < 1e-4);
    }
}
