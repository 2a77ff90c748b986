//! The service's CPU pool for request work: statistics, bootstrap intervals, comparisons, scene
//! rendering and replays run here, on blocking threads behind a semaphore — never on tokio's
//! workers, which must stay free to answer `/livez` and to move bytes. Job workers have their
//! own threads; this pool bounds what requests can take beside them.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use tokio::sync::Semaphore;

use super::ApiError;

/// Requests that may wait for a permit at once; beyond it a request is answered 503 at once,
/// so a flood queues no unbounded work.
const MAX_WAITING: usize = 64;

pub struct Compute {
    permits: Arc<Semaphore>,
    waiting: AtomicUsize,
}

impl Compute {
    /// A pool running `threads` tasks at a time.
    pub fn new(threads: usize) -> Self {
        Self {
            permits: Arc::new(Semaphore::new(threads.max(1))),
            waiting: AtomicUsize::new(0),
        }
    }

    /// The default size: half the cores (at least one), leaving the rest to the runtime and the
    /// job workers.
    pub fn default_threads() -> usize {
        std::thread::available_parallelism().map_or(1, |n| (n.get() / 2).max(1))
    }

    /// Runs `work` on the pool once a permit is free.
    pub async fn run<T, F>(&self, work: F) -> Result<T, ApiError>
    where
        T: Send + 'static,
        F: FnOnce() -> T + Send + 'static,
    {
        if self.waiting.fetch_add(1, Ordering::SeqCst) >= MAX_WAITING {
            self.waiting.fetch_sub(1, Ordering::SeqCst);
            return Err(ApiError::Busy);
        }
        let permit = Arc::clone(&self.permits).acquire_owned().await;
        self.waiting.fetch_sub(1, Ordering::SeqCst);
        let permit = permit.map_err(|_| ApiError::Unavailable)?;
        tokio::task::spawn_blocking(move || {
            let _held = permit;
            work()
        })
        .await
        .map_err(|e| ApiError::Internal(format!("compute task: {e}")))
    }
}
