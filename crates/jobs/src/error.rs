//! How a job fails, what its submitter is shown, and whether another attempt may succeed.

use cptrl_serving::LibraryError;
use cptrl_store::StoreError;

#[derive(Debug, thiserror::Error)]
pub enum JobError {
    #[error("{detail}")]
    Invalid { field: String, detail: String },
    #[error(transparent)]
    Library(#[from] LibraryError),
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Eval(#[from] cptrl_learn::eval::EvalError),
    #[error(transparent)]
    Train(#[from] cptrl_learn::train::TrainError),
    #[error(transparent)]
    Experiment(#[from] cptrl_learn::experiment::ExperimentError),
    /// A job's parameters, or a record it reads, did not (de)serialise.
    #[error("{what}: {source}")]
    Params {
        what: String,
        source: serde_json::Error,
    },
    #[error("stopped")]
    Stopped,
    /// The job's code panicked: a bug, and one that recurs on every attempt with the same
    /// settings, so the job fails for good.
    #[error("the job panicked: {message}")]
    Panicked { message: String },
    /// The job's thread was cancelled (the runtime shutting down): not the job's doing.
    #[error("the job's thread was cancelled: {0}")]
    Aborted(#[source] tokio::task::JoinError),
}

impl JobError {
    /// How a job's blocking thread ended without a result; a panic's message is logged here,
    /// once, with the job it came from.
    pub(crate) fn from_join(job_id: i64, e: tokio::task::JoinError) -> Self {
        match e.try_into_panic() {
            Ok(payload) => {
                let message = payload
                    .downcast_ref::<&str>()
                    .map(|m| m.to_string())
                    .or_else(|| payload.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "a panic without a message".into());
                tracing::error!(job = job_id, panic = %message, "a job panicked; it fails without a retry");
                JobError::Panicked { message }
            }
            Err(e) => JobError::Aborted(e),
        }
    }

    /// A `map_err` adaptor naming what did not (de)serialise.
    pub(crate) fn params(what: impl Into<String>) -> impl FnOnce(serde_json::Error) -> JobError {
        let what = what.into();
        move |source| JobError::Params { what, source }
    }

    /// What a job's `error` shows its submitter: the reason for failures of the job's own
    /// making (settings, training, the model), and no more than "internal error" for ours —
    /// database and file-system text stays in the log.
    pub fn public_message(&self) -> String {
        let internal = match self {
            JobError::Store(_)
            | JobError::Panicked { .. }
            | JobError::Aborted(_)
            | JobError::Params { .. } => true,
            JobError::Library(l) => {
                !matches!(l, LibraryError::Policy(_) | LibraryError::NotFound(_))
            }
            _ => false,
        };
        if internal {
            "internal error (details are in the service log)".into()
        } else {
            self.to_string()
        }
    }
}

impl JobError {
    /// Whether another attempt may succeed: the database or the worker failed, not the job.
    pub fn is_retryable(&self) -> bool {
        match self {
            JobError::Store(e) | JobError::Library(LibraryError::Store(e)) => {
                !matches!(e, StoreError::LeaseLost { .. } | StoreError::NotFound(_))
            }
            JobError::Aborted(_) | JobError::Library(LibraryError::Join(_)) => true,
            _ => false,
        }
    }

    /// This worker's lease was taken over: the job is someone else's now.
    pub fn is_lease_lost(&self) -> bool {
        matches!(
            self,
            JobError::Store(StoreError::LeaseLost { .. })
                | JobError::Library(LibraryError::Store(StoreError::LeaseLost { .. }))
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    async fn join_error(work: impl FnOnce() + Send + 'static) -> tokio::task::JoinError {
        tokio::task::spawn_blocking(work).await.unwrap_err()
    }

    /// A job that panics fails for good, with its message kept for the log; the submitter
    /// sees no more than an internal error.
    #[tokio::test]
    async fn a_panicking_job_is_not_retried() {
        for e in [
            join_error(|| panic!("index out of bounds")).await,
            join_error(|| panic!("{} out of bounds", "index")).await,
        ] {
            let e = JobError::from_join(1, e);
            assert!(!e.is_retryable(), "{e}");
            assert!(e.to_string().contains("index out of bounds"), "{e}");
            assert!(!e.public_message().contains("bounds"));
        }
    }

    /// A thread cancelled under the job (the runtime going away) is not the job's failure.
    #[tokio::test]
    async fn a_cancelled_thread_may_be_retried() {
        let task = tokio::spawn(std::future::pending::<()>());
        task.abort();
        let e = JobError::from_join(1, task.await.unwrap_err());
        assert!(e.is_retryable(), "{e}");
    }
}
