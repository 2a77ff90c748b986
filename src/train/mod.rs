//! Training: the Stage 2 optimiser ([`spsa`]: SPSA gradients averaged over perturbations, Adam).

pub mod spsa;

/// What can go wrong while training.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("invalid training settings: {0}")]
    Config(String),
}
