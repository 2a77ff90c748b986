//! Dynamic batching, as in Triton: concurrent inference requests for one policy are gathered —
//! up to `max_batch` observations, or until the first has waited `max_delay` (by default none:
//! what queued while the engine was busy) — and run as one engine call, so throughput grows
//! with load while a lone request waits at most `max_delay`.
//! Results are those of separate calls: engines compute each observation independently of its
//! batch (tested in `tests/it/policy.rs`).

use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::{mpsc, oneshot};

use cptrl_policy::{InferenceEngine, Outputs, PolicyError};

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
    arrived: Instant,
    reply: oneshot::Sender<Result<Served, ServeError>>,
}

/// Why a batched request got no outputs. One engine failure answers every request of its
/// batch, so the cause is shared, not copied into each.
#[derive(Clone, Debug, thiserror::Error)]
pub enum ServeError {
    #[error("the batcher stopped")]
    Stopped,
    #[error(transparent)]
    Engine(Arc<PolicyError>),
    #[error("the engine's thread: {0}")]
    Thread(Arc<tokio::task::JoinError>),
}

/// A request's outputs and where its time went: waiting for its batch's engine call, and the
/// call itself (shared by every request of the batch).
#[derive(Clone, Debug)]
pub struct Served {
    pub outputs: Outputs,
    pub queue: Duration,
    pub engine: Duration,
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
    pub async fn run(&self, obs: Vec<f32>, n: usize) -> Result<Served, ServeError> {
        let (reply, answer) = oneshot::channel();
        let arrived = Instant::now();
        self.tx
            .send(Request {
                obs,
                n,
                arrived,
                reply,
            })
            .await
            .map_err(|_| ServeError::Stopped)?;
        answer.await.map_err(|_| ServeError::Stopped)?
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
    // batch of 64 is 16 MB, 4,096 pages to fault in when allocated afresh (onnxruntime served
    // 11–17 % more requests/s at 256 clients with it kept).
    let mut joined: Vec<f32> = Vec::new();
    loop {
        let first = match pending.take() {
            Some(r) => r,
            None => match rx.recv().await {
                Some(r) => r,
                None => return,
            },
        };
        let (mut batch, total) = collect(first, &mut rx, &mut pending, cfg).await;
        on_batch(total);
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
        let called = Instant::now();
        let (obs, result, engine_time) = call(Arc::clone(&engine), obs, total).await;
        if kept && let Some(obs) = obs {
            joined = obs;
        }
        answer(batch, total, result, called, engine_time);
    }
}

/// Gathers the requests that join `first`: what is waiting (or arrives within `max_delay`), up
/// to `max_batch` observations; one too big to join is left in `pending` to open the next batch.
async fn collect(
    first: Request,
    rx: &mut mpsc::Receiver<Request>,
    pending: &mut Option<Request>,
    cfg: BatchConfig,
) -> (Vec<Request>, usize) {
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
            Ok(Some(r)) => {
                *pending = Some(r);
                break;
            }
            Ok(None) | Err(_) => break,
        }
    }
    (batch, total)
}

/// One engine call on a blocking thread: the buffer back (to be reused), the result, and how
/// long the engine took.
async fn call(
    engine: Arc<dyn InferenceEngine>,
    obs: Vec<f32>,
    total: usize,
) -> (Option<Vec<f32>>, Result<Outputs, ServeError>, Duration) {
    let ran = tokio::task::spawn_blocking(move || {
        let t = Instant::now();
        let result = engine.run(&obs, total);
        (obs, result, t.elapsed())
    })
    .await;
    match ran {
        Ok((obs, result, took)) => (
            Some(obs),
            result.map_err(|e| ServeError::Engine(Arc::new(e))),
            took,
        ),
        Err(e) => (None, Err(ServeError::Thread(Arc::new(e))), Duration::ZERO),
    }
}

/// Answers every request of `batch` with its rows of `result` (or the shared failure), and
/// its time: waiting until the engine was `called`, and the engine's.
fn answer(
    mut batch: Vec<Request>,
    total: usize,
    result: Result<Outputs, ServeError>,
    called: Instant,
    engine: Duration,
) {
    let served = |r: &Request, outputs| Served {
        outputs,
        queue: called.saturating_duration_since(r.arrived),
        engine,
    };
    match result {
        Ok(out) if batch.len() == 1 => {
            if let Some(one) = batch.pop() {
                let answer = served(&one, out);
                let _ = one.reply.send(Ok(answer));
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
                let answer = served(&r, part);
                let _ = r.reply.send(Ok(answer));
            }
        }
        Err(e) => {
            for r in batch {
                let _ = r.reply.send(Err(e.clone()));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use parking_lot::Mutex;

    /// Observations of three values; each row's outputs are its sum and first value, its
    /// maximum, and twice its sum, computed row by row. It records every call's input.
    #[derive(Default)]
    struct Rows {
        calls: Mutex<Vec<Vec<f32>>>,
    }

    impl InferenceEngine for Rows {
        fn run(&self, obs: &[f32], n: usize) -> Result<Outputs, PolicyError> {
            if obs.len() != 3 * n {
                return Err(PolicyError::Input(format!(
                    "{} values for {n} rows",
                    obs.len()
                )));
            }
            self.calls.lock().push(obs.to_vec());
            let rows = || obs.chunks_exact(3);
            Ok(Outputs {
                n,
                logits: rows().flat_map(|r| [r.iter().sum(), r[0]]).collect(),
                value: rows()
                    .map(|r| r.iter().copied().fold(f32::MIN, f32::max))
                    .collect(),
                features: rows().map(|r| 2.0 * r.iter().sum::<f32>()).collect(),
            })
        }

        fn name(&self) -> &'static str {
            "rows"
        }
    }

    /// A batch of three requests, then a smaller one of two: each request gets its own rows'
    /// answers, and the second batch's input is its own rows alone (the buffer kept from the
    /// first holds nothing of it).
    #[tokio::test]
    async fn consecutive_batches_answer_each_request_with_its_own_rows() {
        let engine = Arc::new(Rows::default());
        let cfg = BatchConfig {
            max_batch: 64,
            max_delay: Duration::from_millis(200),
        };
        let batcher = Arc::new(Batcher::new(engine.clone(), cfg, |_| {}));
        let ask = |rows: Vec<f32>| {
            let batcher = Arc::clone(&batcher);
            tokio::spawn(async move {
                let n = rows.len() / 3;
                batcher.run(rows, n).await
            })
        };
        let first = [
            vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
            vec![7.0, 8.0, 9.0],
            vec![-1.0, 0.5, 2.0],
        ];
        let second = [vec![10.0, 20.0, 30.0], vec![0.0, -3.0, 1.0]];
        for requests in [&first[..], &second[..]] {
            // All sent before any is awaited: they meet in the batcher's 200 ms window.
            let pending: Vec<_> = requests.iter().cloned().map(ask).collect();
            let mut answers = Vec::new();
            for p in pending {
                answers.push(p.await.unwrap().unwrap());
            }
            // The first waited out the 200 ms window; one engine call served them all.
            let longest = answers.iter().map(|a| a.queue).max().unwrap();
            assert!(longest >= cfg.max_delay, "{longest:?}");
            assert!(answers.iter().all(|a| a.engine == answers[0].engine));
            for (rows, got) in requests.iter().zip(&answers) {
                let got = &got.outputs;
                let want = engine.run(rows, rows.len() / 3).unwrap();
                assert_eq!(
                    (got.n, &got.logits, &got.value),
                    (want.n, &want.logits, &want.value)
                );
                assert_eq!(got.features, want.features);
            }
        }
        // The recorded calls: each batch, then the reference runs of its requests.
        let calls = engine.calls.lock();
        let sorted = |v: &[f32]| {
            let mut v = v.to_vec();
            v.sort_by(f32::total_cmp);
            v
        };
        assert_eq!(calls.len(), 7, "one call per batch: {calls:?}");
        assert_eq!(sorted(&calls[0]), sorted(&first.concat()));
        assert_eq!(
            sorted(&calls[4]),
            sorted(&second.concat()),
            "the second batch is its two requests' rows alone"
        );
    }
}
