//! Inference and rollout speed on the paper's network (random weights, the same graph as a
//! trained one): each engine's samples/s at batch 1 and 64 (direct, tract, and onnxruntime
//! where its library loads), the Stage 2 head applied in nalgebra, and
//! evaluation episodes/s with the share of their time spent in the engine.
//!
//! The reference for the engine numbers, measured on the same file in the same run, is
//! `python3 benches/onnxruntime_reference.py FILE` (PyPI onnxruntime): see its header.

use std::hint::black_box;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use cptrl::eval::{EpisodeJob, Rollout};
use cptrl::policy::build::{CnnSpec, CnnWeights, HeadStyle, to_onnx};
use cptrl::policy::contract::standard_metadata;
use cptrl::policy::{ActionMode, InferenceEngine, Lineage, Outputs, Policy, PolicyError};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use prost::Message;

fn paper_policy() -> Policy {
    let proto = to_onnx(
        &CnnWeights::random(&CnnSpec::paper(), 0),
        HeadStyle::Gemm,
        &standard_metadata(&cptrl::sim::ScenarioConfig::default(), &Lineage::default()).unwrap(),
    );
    let bytes = proto.encode_to_vec();
    if let Ok(path) = std::env::var("CPTRL_BENCH_WRITE_MODEL") {
        std::fs::write(path, &bytes).unwrap();
    }
    Policy::from_bytes(&bytes).unwrap()
}

/// Wraps an engine to time it, so a rollout's inference share can be reported.
struct Timed<'a>(&'a dyn InferenceEngine, std::sync::Mutex<Duration>);

impl InferenceEngine for Timed<'_> {
    fn run(&self, obs: &[f32], n: usize) -> Result<Outputs, PolicyError> {
        let t = Instant::now();
        let out = self.0.run(obs, n);
        *self.1.lock().unwrap() += t.elapsed();
        out
    }

    fn name(&self) -> &'static str {
        "timed"
    }
}

fn policy(c: &mut Criterion) {
    let policy = paper_policy();
    let mut group = c.benchmark_group("paper_net");
    let bytes = prost::Message::encode_to_vec(policy.file.proto());
    use cptrl::policy::EngineKind;
    for kind in [EngineKind::Direct, EngineKind::Tract, EngineKind::Ort] {
        // onnxruntime only where its library loads (ORT_DYLIB_PATH or a pip wheel).
        let Ok(engine) = cptrl::policy::engine(kind, &policy.file, &bytes) else {
            continue;
        };
        for batch in [1usize, 64] {
            let obs = vec![0.5f32; batch * 4 * 126 * 126];
            group.throughput(Throughput::Elements(batch as u64));
            group.bench_function(format!("{}_batch_{batch}", kind.name()), |b| {
                b.iter(|| engine.run(black_box(&obs), batch).unwrap())
            });
        }
    }
    let features = vec![0.3f32; 64 * 512];
    group.throughput(Throughput::Elements(64));
    group.bench_function("nalgebra_head_batch_64", |b| {
        b.iter(|| policy.head.logits(black_box(&features)))
    });
    group.finish();

    // One pass of 64 evaluation episodes, lockstep, with the time inside the engine.
    let timed = Timed(policy.engine.as_ref(), Default::default());
    let roll = Rollout {
        engine: &timed,
        scenario: Arc::new(policy.file.scenario().clone()),
        mode: ActionMode::Sample,
        max_envs: 64,
    };
    let jobs: Vec<EpisodeJob> = (0..64).map(|seed| EpisodeJob { head: 0, seed }).collect();
    let t = Instant::now();
    let outcomes = roll
        .run(
            std::slice::from_ref(&policy.head),
            &jobs,
            &AtomicBool::new(false),
            |_| {},
        )
        .unwrap();
    let wall = t.elapsed().as_secs_f64();
    let steps: u32 = outcomes.iter().map(|o| o.steps).sum();
    let engine = timed.1.lock().unwrap().as_secs_f64();
    println!(
        "rollout: 64 episodes, {steps} steps in {wall:.2} s: {:.1} episodes/s, {:.0} env-steps/s, {:.1} % of wall time in inference",
        64.0 / wall,
        steps as f64 / wall,
        100.0 * engine / wall
    );
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(10).measurement_time(Duration::from_secs(5));
    targets = policy
}
criterion_main!(benches);
