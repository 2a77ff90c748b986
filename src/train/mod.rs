//! Training: Stage 1 PPO ([`ppo`], on the burn network of [`net`]), the Stage 2 optimiser ([`spsa`]: SPSA gradients averaged over perturbations, Adam)
//! and Stage 2 of Algorithm 2 on a real policy ([`stage2`]).

pub mod net;
pub mod ppo;
pub mod spsa;
pub mod stage2;

/// What can go wrong while training.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("invalid training settings: {0}")]
    Config(String),
    #[error("the objective could not be evaluated: {0}")]
    Objective(String),
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    #[error(transparent)]
    Eval(#[from] crate::eval::EvalError),
    #[error(transparent)]
    Policy(#[from] crate::policy::PolicyError),
}
