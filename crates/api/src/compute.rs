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
        let place = Waiting::take(&self.waiting).ok_or(ApiError::Busy)?;
        let permit = Arc::clone(&self.permits).acquire_owned().await;
        drop(place);
        let permit = permit.map_err(|_| ApiError::Unavailable)?;
        tokio::task::spawn_blocking(move || {
            let _held = permit;
            work()
        })
        .await
        .map_err(|e| ApiError::internal("a compute task", e))
    }
}

/// A place in the queue for a permit, given back when dropped — also when the request's future
/// is dropped while it waits (the client went away), so the count cannot leak.
struct Waiting<'a>(&'a AtomicUsize);

impl<'a> Waiting<'a> {
    fn take(count: &'a AtomicUsize) -> Option<Self> {
        count
            .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| {
                (n < MAX_WAITING).then_some(n + 1)
            })
            .ok()
            .map(|_| Self(count))
    }
}

impl Drop for Waiting<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Requests dropped while they wait (clients that went away) give their places back: after
    /// more than `MAX_WAITING` of them, the pool still takes work.
    #[tokio::test]
    async fn a_request_dropped_while_waiting_gives_its_place_back() {
        let pool = Arc::new(Compute::new(1));
        let (release, hold) = std::sync::mpsc::channel::<()>();
        let busy = {
            let pool = Arc::clone(&pool);
            tokio::spawn(async move { pool.run(move || hold.recv().ok()).await })
        };
        while pool.permits.available_permits() > 0 {
            tokio::task::yield_now().await;
        }
        for _ in 0..2 * MAX_WAITING {
            let waiter = pool.run(|| ());
            // Polled once, it takes a place and waits for the held permit; then it is dropped.
            let timed_out = tokio::time::timeout(std::time::Duration::from_millis(1), waiter).await;
            assert!(timed_out.is_err(), "it waited for the permit");
        }
        assert_eq!(pool.waiting.load(Ordering::SeqCst), 0);
        release.send(()).unwrap();
        busy.await.unwrap().unwrap();
        assert_eq!(pool.run(|| 7).await.unwrap(), 7);
    }

    /// Beyond `MAX_WAITING` waiting requests, the next is refused at once.
    #[tokio::test]
    async fn the_queue_is_bounded() {
        let pool = Compute::new(1);
        let _places: Vec<_> = (0..MAX_WAITING)
            .map(|_| Waiting::take(&pool.waiting).unwrap())
            .collect();
        assert!(matches!(pool.run(|| ()).await, Err(ApiError::Busy)));
        drop(_places);
        assert_eq!(pool.waiting.load(Ordering::SeqCst), 0);
    }
}
