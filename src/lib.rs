//! cptrl — Deep CPT-RL: crowd-navigation agents that weigh risk the way people do.
//!
//! This crate is the binary: its edge ([`cli`]), the service's composition root ([`service`]),
//! and the umbrella over the workspace's crates (see `docs/ARCHITECTURE.md`), re-exported under
//! their module names: [`sim`] (CrowdSim), [`risk`] (CPT, CVaR, statistics), [`policy`] (the
//! ONNX contract and inference), the learning modules of `cptrl-learn` ([`eval`], [`train`],
//! [`experiment`], [`plot`], [`fsio`]), [`store`] (SQL), [`serving`] (the model registry and
//! batcher), [`jobs`] (the job queue) and [`api`] (HTTP).

pub mod cli;
pub mod service;

pub use cptrl_api as api;
pub use cptrl_jobs as jobs;
pub use cptrl_learn::{eval, experiment, fsio, plot, train};
pub use cptrl_policy as policy;
pub use cptrl_risk as risk;
pub use cptrl_serving as serving;
pub use cptrl_sim as sim;
pub use cptrl_store as store;
