//! Events: what subscribers hear of a job's changes, made by this process or, through the
//! database's change feed, by another one; the feed also evicts policies deleted elsewhere.

use std::sync::Arc;
use std::sync::atomic::Ordering;

use cptrl_store::{ChangeKind, JobRow, JobStatus};

use super::{FEED_BACKSTOP, FEED_BATCH, FEED_KEEP, FEED_POLL, Queue, SENT_REMEMBERED, event};

impl Queue {
    /// Tells subscribers of a job's new state, once: the same state again (heard from the
    /// change feed after this process wrote it) is not repeated.
    pub(crate) fn emit(&self, job: &JobRow) {
        let e = event(job);
        {
            let mut sent = self.sent.lock();
            if sent.get(&e.id) == Some(&e) {
                return;
            }
            if sent.len() >= SENT_REMEMBERED {
                sent.clear();
            }
            sent.insert(e.id, e.clone());
        }
        // No subscribers is not an error.
        let _ = self.events.send(e);
    }

    /// Follows the database's change feed until the queue stops: job changes made by other
    /// processes become events here, and a policy deleted through another process leaves
    /// this one's cache.
    pub(crate) async fn follow_changes(self: Arc<Self>) {
        let store = self.library.store().clone();
        let mut rev = match store.latest_change().await {
            Ok(r) => r,
            Err(e) => {
                tracing::error!(error = %e, "change feed: finding where to start");
                0
            }
        };
        let mut signal = match store.change_signal().await {
            Ok(s) => s,
            Err(e) => {
                tracing::warn!(error = %e, "change feed: listening failed; polling instead");
                cptrl_store::ChangeSignal::polling()
            }
        };
        // Announced changes (PostgreSQL's NOTIFY) wake the feed at once; the poll behind them
        // is a backstop for a listening connection being re-established.
        let wait = if signal.is_notified() {
            FEED_BACKSTOP
        } else {
            FEED_POLL
        };
        let mut last_prune = tokio::time::Instant::now();
        while !self.stopping.load(Ordering::SeqCst) {
            signal.wait(wait).await;
            match store.changes_since(rev, FEED_BATCH).await {
                Ok(changes) => {
                    for c in changes {
                        rev = c.rev;
                        self.apply(c.kind).await;
                    }
                }
                Err(e) => tracing::warn!(error = %e, "change feed: reading changes"),
            }
            if last_prune.elapsed() >= FEED_KEEP / 10 {
                last_prune = tokio::time::Instant::now();
                if let Err(e) = store.prune_changes(FEED_KEEP).await {
                    tracing::warn!(error = %e, "change feed: pruning");
                }
            }
        }
    }

    async fn apply(&self, change: ChangeKind) {
        match change {
            ChangeKind::Job(id) => match self.library.store().job(id).await {
                Ok(Some(row)) => {
                    // A job queued through another process: an idle worker here may take it
                    // now rather than at its next poll.
                    if row.status == JobStatus::Queued {
                        self.wake.notify_one();
                    }
                    // A cancel asked through another process: this process's worker (or
                    // helper) running the job hears it now, not at its next lease renewal.
                    if row.cancel_requested && row.status == JobStatus::Running {
                        self.stop_running(row.id);
                    }
                    self.emit(&row)
                }
                Ok(None) => {}
                Err(e) => tracing::warn!(job = id, error = %e, "change feed: reading a job"),
            },
            ChangeKind::PolicyDeleted(id) => self.library.forget(&id),
            // Aliases are resolved in the database on every request: nothing is cached.
            ChangeKind::Alias(_) => {}
        }
    }
}
