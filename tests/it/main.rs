//! Integration tests: one binary, one module per area.

mod api;
mod cdp;
mod chaos;
mod cli;
mod edge;
mod fixtures;
mod netns;
mod orca_rvo2;
mod policy;
mod postgres;
#[cfg(feature = "stage1")]
mod ppo;
mod registry;
#[cfg(feature = "stage1")]
mod reproduce;
mod roles;
mod serve;
mod service;
mod service_api;
mod stage2;
mod v2;
mod world;
