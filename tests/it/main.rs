//! Integration tests: one binary, one module per area.

mod cli;
mod orca_rvo2;
mod world;
