//! Dynamic batching, as in Triton: concurrent inference requests for one policy are gathered —
//! up to `max_batch` observations, or until the first has waited `max_delay` (by default none:
//! what queued while the engine was busy) — and run as one engine call, so throughput grows
//! with load while a lone request waits at most `max_delay`.
//! Results are those of separate calls: engines compute each observation independently of its
//! batch (tested in `tests/it/policy.rs`).

use std::sync::Arc;
use std::time::Duration;

use tokio::sync::{mpsc, oneshot};

use super::{InferenceEngine, Outputs, PolicyError};

/// How requests are gathered.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BatchConfig {
    /// Observations per engine call at most (a larger single request runs alone).
    pub max_batch: usize,
    /// How long the first request of a batch waits for company.
    pub max_delay: Duration,
}

impl Default for BatchConfig {
    /// 64 observations, no added delay: requests that arrive while the engine is busy with a
    /// batch form the next one, so a lone request pays nothing and a loaded server still batches.
    fn default() -> Self {
        Self {
            max_batch: 64,
            max_delay: Duration::ZERO,
        }
    }
}

struct Request {
    obs: Vec<f32>,
    n: usize,
    reply: oneshot::Sender<Result<Outputs, PolicyError>>,
}

/// The gatherer of one engine; cheap to share. Dropping every handle stops its task.
pub struct Batcher {
    tx: mpsc::Sender<Request>,
}

impl Batcher {
    /// Spawns the gathering task on the current tokio runtime; `on_batch` hears each engine
    /// call's observation count (for metrics).
    pub fn new(
        engine: Arc<dyn InferenceEngine>,
        cfg: BatchConfig,
        on_batch: impl Fn(usize) + Send + Sync + 'static,
    ) -> Self {
        let (tx, rx) = mpsc::channel(1024);
        tokio::spawn(gather(engine, cfg, rx, on_batch));
        Self { tx }
    }

    /// Runs `n` observations, batched with whatever else is waiting.
    pub async fn run(&self, obs: Vec<f32>, n: usize) -> Result<Outputs, PolicyError> {
        let (reply, answer) = oneshot::channel();
        self.tx
            .send(Request { obs, n, reply })
            .await
            .map_err(|_| PolicyError::Engine("the batcher stopped".into()))?;
        answer
            .await
            .map_err(|_| PolicyError::Engine("the batcher dropped the request".into()))?
    }
}

async fn gather(
    engine: Arc<dyn InferenceEngine>,
    cfg: BatchConfig,
    mut rx: mpsc::Receiver<Request>,
    on_batch: impl Fn(usize) + Send + Sync + 'static,
) {
    let mut pending: Option<Request> = None;
    // The concatenation of a batch of several, kept from one batch to the next: a paper-net
    // batch of 64 is 16 MB, and allocated afresh per batch it churned the heap that one
    // malloc arena shares with every body in flight.
    let mut joined: Vec<f32> = Vec::new();
    loop {
        let first = match pending.take() {
            Some(r) => r,
            None => match rx.recv().await {
                Some(r) => r,
                None => return,
            },
        };
        let deadline = tokio::time::Instant::now() + cfg.max_delay;
        let mut total = first.n;
        let mut batch = vec![first];
        while total < cfg.max_batch {
            let next = if cfg.max_delay.is_zero() {
                // Only what is already waiting.
                match rx.try_recv() {
                    Ok(r) => Ok(Some(r)),
                    Err(_) => break,
                }
            } else {
                tokio::time::timeout_at(deadline, rx.recv()).await
            };
            match next {
                Ok(Some(r)) if total + r.n <= cfg.max_batch => {
                    total += r.n;
                    batch.push(r);
                }
                // Too big to join: it opens the next batch.
                Ok(Some(r)) => {
                    pending = Some(r);
                    break;
                }
                Ok(None) | Err(_) => break,
            }
        }
        on_batch(total);
        let engine = Arc::clone(&engine);
        // A lone request's buffer goes to the engine as it is; a batch is one concatenation.
        let (obs, kept) = match &mut batch[..] {
            [one] => (std::mem::take(&mut one.obs), false),
            many => {
                let mut all = std::mem::take(&mut joined);
                all.clear();
                // Copied slice by slice (a per-value `flat_map` took 6 % of a loaded server).
                many.iter().for_each(|r| all.extend_from_slice(&r.obs));
                (all, true)
            }
        };
        let ran = tokio::task::spawn_blocking(move || {
            let result = engine.run(&obs, total);
            (obs, result)
        })
        .await;
        let result = match ran {
            Ok((obs, result)) => {
                if kept {
                    joined = obs;
                }
                result
            }
            Err(e) => Err(PolicyError::Engine(e.to_string())),
        };
        match result {
            Ok(out) if batch.len() == 1 => {
                if let Some(one) = batch.pop() {
                    let _ = one.reply.send(Ok(out));
                }
            }
            Ok(out) => {
                let (a, f) = (out.logits.len() / total, out.features.len() / total);
                let mut at = 0;
                for r in batch {
                    let part = Outputs {
                        n: r.n,
                        logits: out.logits[at * a..(at + r.n) * a].to_vec(),
                        value: out.value[at..at + r.n].to_vec(),
                        features: out.features[at * f..(at + r.n) * f].to_vec(),
                    };
                    at += r.n;
                    let _ = r.reply.send(Ok(part));
                }
            }
            Err(e) => {
                let msg = e.to_string();
                for r in batch {
                    let _ = r.reply.send(Err(PolicyError::Engine(msg.clone())));
                }
            }
        }
    }
}
