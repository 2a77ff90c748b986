//! cptrl — Deep CPT-RL: crowd-navigation agents that weigh risk the way people do.
//!
//! Modules by domain (see `docs/ARCHITECTURE.md` for the map and its invariants):
//! [`sim`] is CrowdSim (ORCA pedestrians, rendering), [`cli`] the command line at the binary's edge.

pub mod cli;
pub mod eval;
pub mod fsio;
pub mod policy;
pub mod risk;
pub mod sim;
pub mod train;
