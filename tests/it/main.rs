//! Integration tests: one binary, one module per area.

mod api;
mod cdp;
mod cli;
mod edge;
mod fixtures;
mod orca_rvo2;
mod policy;
mod ppo;
mod reproduce;
mod serve;
mod service;
mod service_api;
mod stage2;
mod world;
