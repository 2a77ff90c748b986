//! The PPO trainer on burn's network (cargo feature `stage1`).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use base64::Engine as _;
use burn::grad_clipping::GradientClippingConfig;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use burn::tensor::{Bytes, TensorData};
use prost::Message;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::loss::{gae, normalise, ppo_loss};
use super::rollout::{Rollout, collect_rollout};
use crate::eval::{EvalConfig, evaluate};
use crate::train::TrainError;
use crate::train::checkpoint::{self, CheckpointStore};
use crate::train::net::Net;
use cptrl_policy::build::{CnnSpec, CnnWeights, HeadStyle, to_onnx};
use cptrl_policy::contract::standard_metadata;
use cptrl_policy::{ActionMode, Lineage, Policy};
use cptrl_sim::{EnvBatch, EpisodeOutcome, ObsBuf, ScenarioConfig};

use super::config::{
    Backend, Checkpoint, CurvePoint, EpisodeTrail, HELD_OUT_SEED_BASE, PpoConfig, Progress,
};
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
        HeadStyle::Gemm,
        &standard_metadata(scenario, lineage)?,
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
    let get = |t: Tensor<2>| t.into_data().try_to_vec::<f32>();
    let (logits, value) = (get(logits)?, get(value)?);
    let worst = logits
        .iter()
        .zip(&out.logits)
        .chain(value.iter().zip(&out.value))
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    if worst > 1e-4 {
        return Err(TrainError::Objective(format!(
            "exported model differs from the trained network by {worst}"
        )));
    }
    Ok(bytes)
}

/// Trains (or resumes from `checkpoint`) and returns the final checkpoint; `on_update` hears
/// every update. Cancellation stops after the current update, checkpointed.
pub fn train(
    cfg: &PpoConfig,
    checkpoint: Option<&dyn CheckpointStore>,
    checkpoint_every: u64,
    cancel: &AtomicBool,
    mut on_update: impl FnMut(&Progress<'_>),
) -> Result<Checkpoint, TrainError> {
    cfg.validate()?;
    let spec = cfg.preset.spec();
    if spec.actions > usize::from(u16::MAX) {
        return Err(TrainError::Config(
            "episode trails keep actions as u16: at most 65,535 actions".into(),
        ));
    }
    let scenario = Arc::new(cfg.scenario());
    let mut run = open_run(cfg, checkpoint, &spec)?;
    let device = training_device(cfg.backend)?.autodiff();
    let mut net = Net::from_weights(&run.weights, &device);
    let mut optim = open_optimiser(cfg, run.adam.as_deref())?;
    let setup = Setup {
        cfg,
        spec: &spec,
        device: &device,
    };
    let obs_len = scenario.observation.len();
    let mut envs = EnvBatch::new(Arc::clone(&scenario), cfg.envs, false).map_err(sim_err)?;
    start_episodes(&mut envs, &mut run, obs_len)?;
    let run_updates = cfg.run_updates();
    let batch_n = cfg.envs * cfg.window;
    while run.update < run_updates {
        if cancel.load(Ordering::Relaxed) {
            break;
        }
        let started = Instant::now();
        let (lr, clip) = step_sizes(cfg, run.update);
        let rollout = collect_rollout(&net.valid(), &mut envs, &mut run, cfg, &spec)?;
        let t0 = Instant::now();
        let (trained, losses) = learn(net, &mut optim, &rollout, (lr, clip), &setup, &mut run.rng)?;
        net = trained;
        let net_time_s = rollout.net_time_s + t0.elapsed().as_secs_f64();
        run.update += 1;
        let wall_s = started.elapsed().as_secs_f64();
        let mut point = curve_point(&run, &rollout, batch_n, losses, lr, wall_s, net_time_s);
        let last_update = run.update == run_updates || cancel.load(Ordering::Relaxed);
        let evaluate_now = cfg.eval_every > 0 && (run.update % cfg.eval_every == 0 || last_update);
        if evaluate_now || last_update || run.update % checkpoint_every.max(1) == 0 {
            run.weights = net.to_weights(&spec);
        }
        // A cancelled run skips the evaluation (it would stop at once) and goes straight to its
        // checkpoint.
        if evaluate_now && cfg.eval_episodes > 0 && !cancel.load(Ordering::Relaxed) {
            let bytes = export(&net, &run.weights, &scenario, &Lineage::default(), &device)?;
            held_out_evaluation(&Policy::from_bytes(&bytes)?, cfg, cancel, &mut point)?;
        }
        on_update(&Progress {
            update: run.update,
            updates: run_updates,
            point: &point,
        });
        run.curve.push(point);
        if let Some(p) = checkpoint
            && (run.update % checkpoint_every.max(1) == 0 || last_update)
        {
            run.adam = Some(save_adam(&optim)?);
            checkpoint::write(p, &run)?;
        }
    }
    run.weights = net.to_weights(&spec);
    run.adam = Some(save_adam(&optim)?);
    Ok(run)
}

/// Adam as PPO runs it (ε = 1e-5, the gradient's norm clipped), with `state`'s moments when
/// the run resumes.
fn open_optimiser(cfg: &PpoConfig, state: Option<&str>) -> Result<ModuleOptimizer, TrainError> {
    let optim = AdamConfig::new()
        .with_epsilon(1e-5)
        .with_grad_clipping(Some(GradientClippingConfig::Norm(cfg.max_grad_norm as f32)))
        .init();
    match state {
        Some(state) => load_adam(optim, state),
        None => Ok(optim),
    }
}

/// The learning rate and clip range of update `update`: annealed linearly to 0 over the run's
/// full budget when the run anneals.
fn step_sizes(cfg: &PpoConfig, update: u64) -> (f64, f32) {
    let frac = if cfg.anneal {
        1.0 - update as f64 / cfg.updates() as f64
    } else {
        1.0
    };
    (cfg.lr * frac, (cfg.clip * frac) as f32)
}

/// GAE's advantages and returns of `rollout`, then PPO's epochs over it ([`optimise`]).
fn learn(
    net: Net,
    optim: &mut ModuleOptimizer,
    rollout: &Rollout,
    step: (f64, f32),
    setup: &Setup<'_>,
    rng: &mut ChaCha8Rng,
) -> Result<(Net, [f64; 5]), TrainError> {
    let cfg = setup.cfg;
    let (advantages, returns) = gae(
        &rollout.rewards,
        &rollout.values,
        &rollout.dones,
        &rollout.last_values,
        cfg.gamma as f32,
        cfg.lambda as f32,
    );
    optimise(
        net,
        optim,
        rollout,
        (&advantages, &returns),
        step,
        setup,
        rng,
    )
}

/// What every minibatch of a run reads: its settings, the network's shape, the device.
struct Setup<'a> {
    cfg: &'a PpoConfig,
    spec: &'a CnnSpec,
    device: &'a Device,
}

/// PPO's epochs over one rollout: its steps in a fresh shuffled order each epoch, one Adam
/// step per minibatch (advantages normalised within it). Returns the network and the mean
/// over minibatches of the loss's parts: policy, value, entropy, approximate KL, clip fraction.
fn optimise(
    mut net: Net,
    optim: &mut ModuleOptimizer,
    rollout: &Rollout,
    (advantages, returns): (&[f32], &[f32]),
    (lr, clip): (f64, f32),
    setup: &Setup<'_>,
    rng: &mut ChaCha8Rng,
) -> Result<(Net, [f64; 5]), TrainError> {
    let Setup { cfg, spec, device } = *setup;
    let obs_len = spec.frames * spec.height_px * spec.width_px;
    let mut order: Vec<usize> = (0..rollout.actions.len()).collect();
    let (mut sums, mut count) = ([0.0f64; 5], 0.0);
    for _ in 0..cfg.epochs {
        order.shuffle(rng);
        for mb in order.chunks(cfg.minibatch) {
            let n = mb.len();
            let mut x = Vec::with_capacity(n * obs_len);
            for &k in mb {
                x.extend_from_slice(&rollout.obs[k * obs_len..(k + 1) * obs_len]);
            }
            let pick = |v: &[f32]| mb.iter().map(|&k| v[k]).collect::<Vec<f32>>();
            let mut adv = pick(advantages);
            normalise(&mut adv);
            let acts: Vec<i64> = mb.iter().map(|&k| rollout.actions[k]).collect();
            let (logits, value, _) = net.forward(Tensor::from_data(
                TensorData::new(x, [n, spec.frames, spec.height_px, spec.width_px]),
                device,
            ));
            let loss = ppo_loss(
                logits,
                value,
                &acts,
                &pick(&rollout.logps),
                &adv,
                &pick(returns),
                clip,
                cfg.vf_coef as f32,
                cfg.ent_coef as f32,
            )?;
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
    Ok((net, sums.map(|s| s / count)))
}

/// The device of `backend`, or why this build has none.
pub fn training_device(backend: Backend) -> Result<Device, TrainError> {
    Ok(match backend {
        Backend::Flex => Device::flex(),
        #[cfg(feature = "tch")]
        // burn marks its libtorch backend deprecated in favour of CubeCL's; it is the one that
        // links the same libtorch as PyTorch, which is the point of offering it.
        #[allow(deprecated)]
        Backend::Libtorch => Device::libtorch(),
        #[cfg(feature = "wgpu")]
        Backend::Wgpu => wgpu_device()?,
        #[allow(unreachable_patterns)] // every backend may be built in
        other => return Err(other.missing()),
    })
}

/// wgpu's preferred adapter, checked by one small tensor: wgpu panics where the machine has
/// none, and a run (a `train` job among them) gets an error instead.
#[cfg(feature = "wgpu")]
fn wgpu_device() -> Result<Device, TrainError> {
    let device = Device::wgpu(burn::tensor::DeviceKind::DefaultDevice);
    let probe = device.clone();
    std::panic::catch_unwind(move || Tensor::<1>::zeros([1], &probe).into_data())
        .map(|_| device)
        .map_err(|_| {
            TrainError::Config(
                "backend wgpu: no adapter wgpu can use on this machine (Vulkan, Metal, DX12 or \
                 OpenGL; without a GPU, Mesa's lavapipe serves: Debian's mesa-vulkan-drivers)"
                    .into(),
            )
        })
}

/// Adam's state as the checkpoint keeps it: burn's optimiser record (keyed by the network's
/// positional parameter ids, see [`Net::from_weights`]) as burnpack bytes, in base64.
fn save_adam(optim: &ModuleOptimizer) -> Result<String, TrainError> {
    let bytes = optim.into_bytes().map_err(adam_err)?;
    Ok(base64::engine::general_purpose::STANDARD.encode(&*bytes))
}

/// `optim` holding the state [`save_adam`] wrote.
fn load_adam(optim: ModuleOptimizer, state: &str) -> Result<ModuleOptimizer, TrainError> {
    let bytes = base64::engine::general_purpose::STANDARD
        .decode(state)
        .map_err(adam_err)?;
    optim
        .from_bytes(Bytes::from_bytes_vec(bytes))
        .map_err(adam_err)
}

fn adam_err(e: impl std::error::Error + Send + Sync + 'static) -> TrainError {
    TrainError::CheckpointOptimiser {
        source: Box::new(e),
    }
}

/// Starts every environment: a resumed run (one trail per environment) on each trail's seed,
/// replaying its actions, so the episodes go on where the checkpoint left them; a new run on
/// the run's next seeds, which episodes take in order (the first `envs` now, then one per ended
/// episode).
fn start_episodes(
    envs: &mut EnvBatch,
    run: &mut Checkpoint,
    obs_len: usize,
) -> Result<(), TrainError> {
    let n = envs.len();
    if run.episodes.len() != n {
        run.episodes = (run.next_seed..run.next_seed + n as u64)
            .map(|seed| EpisodeTrail {
                seed,
                actions: vec![],
            })
            .collect();
        run.next_seed += n as u64;
    }
    let seeds: Vec<u64> = run.episodes.iter().map(|t| t.seed).collect();
    let mut first_obs = vec![0.0f32; n * obs_len];
    envs.reset(&seeds, None, ObsBuf::F32(&mut first_obs))
        .map_err(sim_err)?;
    let trails = &run.episodes;
    let longest = trails.iter().map(|t| t.actions.len()).max().unwrap_or(0);
    let mut no_state = vec![(); n];
    for t in 0..longest {
        let which: Vec<usize> = (0..n).filter(|&i| trails[i].actions.len() > t).collect();
        let ended = envs
            .step_listed(&which, &mut no_state, |_, i, _| {
                usize::from(trails[i].actions[t])
            })
            .map_err(sim_err)?;
        // A trail's episode was running after its last action, or it would have been replaced.
        if ended.contains(&true) {
            return Err(TrainError::CheckpointMismatch(
                "an episode in progress ends before its recorded actions do (another simulator?)",
            ));
        }
    }
    Ok(())
}

/// The run `checkpoint` holds (with `cfg`'s budget and evaluation settings, which may change
/// between sessions), or a fresh one; a checkpoint of other settings is refused.
fn open_run(
    cfg: &PpoConfig,
    checkpoint: Option<&dyn CheckpointStore>,
    spec: &CnnSpec,
) -> Result<Checkpoint, TrainError> {
    let stored: Option<Checkpoint> = checkpoint.map(checkpoint::read).transpose()?.flatten();
    let Some(c) = stored else {
        return Checkpoint::fresh(cfg, CnnWeights::random(spec, cfg.seed));
    };
    let norm = |c: &PpoConfig| PpoConfig {
        total_steps: 0,
        stop_at_steps: None,
        eval_every: 0,
        eval_episodes: 0,
        ..c.clone()
    };
    if norm(&c.config) != norm(cfg) {
        return Err(TrainError::CheckpointMismatch(
            "the checkpoint holds a run with other settings",
        ));
    }
    Ok(Checkpoint {
        config: cfg.clone(),
        ..c
    })
}

pub(super) fn sim_err(e: cptrl_sim::SimError) -> TrainError {
    crate::eval::EvalError::from(e).into()
}

/// The learning curve's point of the update just made (losses averaged over its minibatches).
fn curve_point(
    run: &Checkpoint,
    rollout: &Rollout,
    batch_n: usize,
    [policy_loss, value_loss, entropy, approx_kl, clip_fraction]: [f64; 5],
    lr: f64,
    wall_s: f64,
    net_time_s: f64,
) -> CurvePoint {
    let finished = &rollout.finished;
    let mean = |f: &dyn Fn(&EpisodeOutcome) -> f64| {
        (!finished.is_empty()).then(|| finished.iter().map(f).sum::<f64>() / finished.len() as f64)
    };
    CurvePoint {
        update: run.update,
        env_steps: run.update * batch_n as u64,
        episodes: finished.len(),
        mean_reward: mean(&|o| o.reward),
        success_rate: mean(&|o| f64::from(u8::from(o.success))),
        mean_length: mean(&|o| f64::from(o.steps)),
        policy_loss,
        value_loss,
        entropy,
        approx_kl,
        clip_fraction,
        lr,
        steps_per_s: batch_n as f64 / wall_s,
        network_share: net_time_s / wall_s,
        eval_mean_reward: None,
        eval_success_rate: None,
    }
}

/// The stochastic policy's mean reward and success on the held-out seeds, into `point`.
fn held_out_evaluation(
    policy: &Policy,
    cfg: &PpoConfig,
    cancel: &AtomicBool,
    point: &mut CurvePoint,
) -> Result<(), TrainError> {
    let ecfg = EvalConfig {
        episodes: cfg.eval_episodes,
        peds: cfg.peds,
        seed_base: HELD_OUT_SEED_BASE,
        mode: ActionMode::Sample,
        max_envs: 64,
        ..EvalConfig::default()
    };
    let s = evaluate(policy, &ecfg, cancel, |_| {})?;
    point.eval_mean_reward = Some(s.rewards.mean.mean);
    point.eval_success_rate = Some(s.behaviour.success);
    Ok(())
}

/// The Stage 1 policy file of a finished (or interrupted) run.
pub fn export_run(run: &Checkpoint) -> Result<Vec<u8>, TrainError> {
    let device = Device::flex();
    let net = Net::from_weights(&run.weights, &device);
    let lineage = Lineage {
        stage: "stage1".into(),
        settings: Some(serde_json::to_value(&run.config).map_err(TrainError::Settings)?),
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
    use crate::train::ppo::Preset;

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
