//! cptrl — Deep CPT-RL: crowd-navigation agents that weigh risk the way people do.
//!
//! This crate is the binary's edge ([`cli`]) and the umbrella over the workspace's layers (see
//! `docs/ARCHITECTURE.md`), re-exported under their module names: [`sim`] (CrowdSim),
//! [`risk`] (CPT, CVaR, statistics), [`policy`] (the ONNX contract and inference), the learning
//! modules of `cptrl-learn` ([`eval`], [`train`], [`experiment`], [`plot`], [`fsio`]), [`store`]
//! (SQL) and the service's [`jobs`] and [`api`].

pub mod cli;

pub use cptrl_learn::{eval, experiment, fsio, plot, train};
pub use cptrl_policy as policy;
pub use cptrl_risk as risk;
pub use cptrl_service::{api, jobs};
pub use cptrl_sim as sim;
pub use cptrl_store as store;
