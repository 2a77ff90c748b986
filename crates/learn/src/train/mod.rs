//! Training: Stage 1 PPO ([`ppo`], on the burn network of [`net`]), the Stage 2 optimisers ([`spsa`]: SPSA gradients averaged over perturbations, Adam; [`score`]: likelihood-ratio gradients of the risk measure)
//! and Stage 2 of Algorithm 2 on a real policy ([`stage2`]); both keep their checkpoints in a
//! [`checkpoint::CheckpointStore`].

pub mod checkpoint;
#[cfg(feature = "stage1")]
pub mod net;
pub mod ppo;
pub mod score;
pub mod spsa;
pub mod stage2;
pub mod study;

impl TrainError {
    /// Setting `field` (its path within the settings) is refused, `detail` saying why.
    pub(crate) fn setting(field: &str, detail: impl Into<String>) -> Self {
        TrainError::Setting {
            field: field.to_owned(),
            detail: detail.into(),
        }
    }

    /// This error as one of the settings found at `parent` (`stage2`): its field's path
    /// extended in front.
    pub fn within(self, parent: &str) -> Self {
        match self {
            TrainError::Setting { field, detail } => TrainError::Setting {
                field: format!("{parent}.{field}"),
                detail,
            },
            other => other,
        }
    }
}

/// What can go wrong while training.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("invalid training settings: {0}")]
    Config(String),
    /// One setting is refused; `field` is its path within the settings (`spsa.episodes`).
    #[error("invalid training settings: {field} {detail}")]
    Setting { field: String, detail: String },
    #[error("the objective could not be evaluated: {0}")]
    Objective(String),
    #[error("the objective could not be evaluated: {0}")]
    Risk(#[from] cptrl_risk::RiskError),
    /// The run's scenario does not validate.
    #[error("invalid training settings: {0}")]
    Scenario(#[from] cptrl_sim::SimError),
    /// The checkpoint's place (a file, a database row) could not be read or written.
    #[error("checkpoint {at}: {source}")]
    CheckpointIo {
        at: String,
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    #[error("checkpoint {at}: {source}")]
    CheckpointFormat {
        at: String,
        source: serde_json::Error,
    },
    #[error(
        "this build has no Stage 1 trainer: build cptrl with the cargo feature `stage1` (on by default)"
    )]
    NoTrainer,
    /// The checkpoint's optimiser state could not be written or read back.
    #[error("checkpoint: Adam's state: {source}")]
    CheckpointOptimiser {
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// The checkpoint is readable but belongs to another run.
    #[error("checkpoint: {0}")]
    CheckpointMismatch(&'static str),
    #[error(transparent)]
    Eval(#[from] crate::eval::EvalError),
    /// A tensor of the training network could not be read back as `f32`s.
    #[cfg(feature = "stage1")]
    #[error("reading the network's output: {0}")]
    Tensor(#[from] burn::tensor::DataError),
    /// The run's settings could not be written as JSON into the model's lineage.
    #[error("the run's settings as JSON: {0}")]
    Settings(#[source] serde_json::Error),
    #[error(transparent)]
    Policy(#[from] cptrl_policy::PolicyError),
}
