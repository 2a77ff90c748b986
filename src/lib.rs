//! cptrl — Deep CPT-RL: crowd-navigation agents that weigh risk the way people do.
//!
//! Modules by domain (see `docs/ARCHITECTURE.md` for the map and its invariants): [`sim`]
//! (CrowdSim: ORCA pedestrians, rendering), [`risk`] (CPT, CVaR, statistics), [`policy`] (the ONNX
//! contract and inference), [`eval`] (lockstep rollouts), [`train`] (PPO, SPSA, Stage 2),
//! [`experiment`] (the paper's protocol end to end), [`plot`] and [`fsio`] (figures and atomic
//! files), and [`cli`], the command line at the binary's edge.

pub mod api;
pub mod cli;
pub mod eval;
pub mod experiment;
pub mod fsio;
pub mod jobs;
pub mod plot;
pub mod policy;
pub mod risk;
pub mod sim;
pub mod store;
pub mod train;
