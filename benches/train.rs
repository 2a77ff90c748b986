//! Stage 1's training step: forward + PPO loss + backward + Adam on a minibatch of 256,
//! for the `cpu` and `paper` presets — the figure to set beside PyTorch's on the same network and
//! batch (`benches/pytorch_reference.py`, run in the same window for a ratio). Each backend the
//! build has is timed: flex always, libtorch with `--features tch` (ids `…-libtorch`), wgpu
//! with `--features wgpu` (ids `…-wgpu`).

use burn::grad_clipping::GradientClippingConfig;
use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::*;
use burn::tensor::TensorData;
use cptrl::policy::build::CnnWeights;
use cptrl::train::net::Net;
use cptrl::train::ppo::{Backend, Preset, ppo_loss, training_device};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};

const BATCH: usize = 256;

fn train_step(c: &mut Criterion) {
    // What `cptrl train` sets for itself: freed tensors are reused, not faulted in again.
    cptrl::cli::malloc::keep_freed_memory();
    let mut g = c.benchmark_group("ppo_train_step");
    g.sample_size(10);
    g.throughput(Throughput::Elements(BATCH as u64));
    let backends = [Backend::Flex, Backend::Libtorch, Backend::Wgpu];
    for (backend, preset) in backends
        .into_iter()
        .filter(|b| b.available())
        .flat_map(|b| [(b, Preset::Cpu), (b, Preset::Paper)])
    {
        let spec = preset.spec();
        let device = training_device(backend).expect("available").autodiff();
        let mut net = Net::from_weights(&CnnWeights::random(&spec, 0), &device);
        let mut optim = AdamConfig::new()
            .with_epsilon(1e-5)
            .with_grad_clipping(Some(GradientClippingConfig::Norm(0.5)))
            .init();
        let len = spec.frames * spec.height_px * spec.width_px;
        let obs: Vec<f32> = (0..BATCH * len)
            .map(|i| ((i * 7) % 13) as f32 / 13.0)
            .collect();
        let actions: Vec<i64> = (0..BATCH).map(|i| (i % spec.actions) as i64).collect();
        let old = vec![-3.5f32; BATCH];
        let adv: Vec<f32> = (0..BATCH)
            .map(|i| (i as f32 / BATCH as f32) - 0.5)
            .collect();
        let ret = vec![0.3f32; BATCH];
        let id = match backend {
            Backend::Flex => format!("{preset:?}").to_lowercase(),
            other => format!("{preset:?}-{other}").to_lowercase(),
        };
        g.bench_function(id, |b| {
            b.iter(|| {
                let x = Tensor::from_data(
                    TensorData::new(
                        obs.clone(),
                        [BATCH, spec.frames, spec.height_px, spec.width_px],
                    ),
                    &device,
                );
                let (logits, value, _) = net.forward(x);
                let loss = ppo_loss(logits, value, &actions, &old, &adv, &ret, 0.1, 1.0, 0.01)
                    .expect("float tensors");
                let grads = GradientsParams::from_grads(loss.total.backward(), &net);
                net = optim.step(2.5e-4, net.clone(), grads);
                // A GPU backend only queues the step: time it to the end.
                device.sync().expect("the step ran");
            })
        });
    }
    g.finish();
}

criterion_group!(benches, train_step);
criterion_main!(benches);
