//! The statistics extension: per-model counts and times of `/v2` inference since the process
//! started, in Triton's shape (`inference_stats.success`, `fail`, `compute_infer`, each a
//! count and nanoseconds).

use std::collections::HashMap;
use std::time::Duration;

use parking_lot::Mutex;
use serde::Serialize;

#[derive(Clone, Copy, Default, Serialize)]
struct Timed {
    count: u64,
    ns: u64,
}

impl Timed {
    fn add(&mut self, d: Duration) {
        self.count += 1;
        self.ns = self
            .ns
            .saturating_add(d.as_nanos().min(u64::MAX as u128) as u64);
    }
}

#[derive(Clone, Copy, Default, Serialize)]
struct InferenceStats {
    success: Timed,
    fail: Timed,
    /// Time in the dynamic batcher and the engine.
    compute_infer: Timed,
}

#[derive(Clone, Copy, Default)]
struct Counters {
    last_inference_ms: i64,
    /// Observations inferred.
    inference_count: u64,
    /// Requests run.
    execution_count: u64,
    stats: InferenceStats,
}

/// One model's statistics as the extension answers them.
#[derive(Serialize)]
pub struct ModelStats {
    name: String,
    version: String,
    last_inference: i64,
    inference_count: u64,
    execution_count: u64,
    inference_stats: InferenceStats,
}

/// Counters per policy id (bounded by the policies stored: only resolved ids are counted).
#[derive(Default)]
pub struct Stats {
    by_policy: Mutex<HashMap<String, Counters>>,
}

impl Stats {
    pub fn success(&self, id: &str, n: usize, total: Duration, compute: Duration) {
        let mut all = self.by_policy.lock();
        let c = all.entry(id.to_owned()).or_default();
        c.last_inference_ms = cptrl_store::now_ms();
        c.inference_count += n as u64;
        c.execution_count += 1;
        c.stats.success.add(total);
        c.stats.compute_infer.add(compute);
    }

    pub fn failure(&self, id: &str, total: Duration) {
        let mut all = self.by_policy.lock();
        all.entry(id.to_owned()).or_default().stats.fail.add(total);
    }

    /// Policy `id`'s statistics under the model name it was asked by (zeros if never run).
    pub fn of(&self, name: &str, id: &str) -> ModelStats {
        let c = self.by_policy.lock().get(id).copied().unwrap_or_default();
        view(name.to_owned(), id.to_owned(), c)
    }

    /// Every policy run through `/v2`, by id, in id order.
    pub fn all(&self) -> Vec<ModelStats> {
        let all = self.by_policy.lock();
        let mut ids: Vec<&String> = all.keys().collect();
        ids.sort();
        ids.into_iter()
            .map(|id| view(id.clone(), id.clone(), all[id]))
            .collect()
    }
}

fn view(name: String, version: String, c: Counters) -> ModelStats {
    ModelStats {
        name,
        version,
        last_inference: c.last_inference_ms,
        inference_count: c.inference_count,
        execution_count: c.execution_count,
        inference_stats: c.stats,
    }
}
