//! Stage 1: PPO (Schulman et al. 2017) for the CNN policy, on CrowdSim, in Rust.
//!
//! Atari settings as the paper says, "except with shorter windows (16 steps) and more windows per
//! batch (64)": 64 environments step in parallel for 16 steps (one batched forward per step),
//! then 4 epochs of minibatch updates of the clipped surrogate, value loss and entropy bonus with
//! Adam, learning rate and clip range annealed linearly to zero, gradients clipped, advantages
//! (GAE(λ)) normalised per minibatch. The network is burn's, with autodiff, on Flex, libtorch
//! (feature `tch`) or a GPU (feature `wgpu`) ([`Backend`]); the result is exported through
//! [`cptrl_policy::build`] and checked against tract. The loss and advantage maths live in
//! [`loss`].

mod config;
#[cfg(feature = "stage1")]
mod loss;
#[cfg(feature = "stage1")]
mod rollout;
#[cfg(feature = "stage1")]
mod trainer;

pub use config::{
    Backend, Checkpoint, CurvePoint, EpisodeTrail, HELD_OUT_SEED_BASE, PpoConfig, Preset, Progress,
};
#[cfg(feature = "stage1")]
pub use loss::{Loss, gae, normalise, ppo_loss};
#[cfg(feature = "stage1")]
pub use trainer::{export, export_run, train, training_device};
#[cfg(not(feature = "stage1"))]
pub use without_trainer::{export_run, train};

/// Whether this build has the trainer (cargo feature `stage1`, on by default): callers refuse
/// Stage 1 work up front when it does not.
pub const TRAINER_BUILT: bool = cfg!(feature = "stage1");

/// A build without burn: the same entry points, each refusing with [`TrainError::NoTrainer`].
#[cfg(not(feature = "stage1"))]
mod without_trainer {
    use std::sync::atomic::AtomicBool;

    use super::{Checkpoint, PpoConfig, Progress};
    use crate::train::TrainError;

    pub fn train(
        _cfg: &PpoConfig,
        _checkpoint: Option<&dyn crate::train::checkpoint::CheckpointStore>,
        _checkpoint_every: u64,
        _cancel: &AtomicBool,
        _on_update: impl FnMut(&Progress<'_>),
    ) -> Result<Checkpoint, TrainError> {
        Err(TrainError::NoTrainer)
    }

    pub fn export_run(_run: &Checkpoint) -> Result<Vec<u8>, TrainError> {
        Err(TrainError::NoTrainer)
    }
}
