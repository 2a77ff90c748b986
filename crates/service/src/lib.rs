//! The service: the job queue and its workers ([`jobs`]) and the HTTP API with its UI ([`api`]).
//! The only crate that speaks HTTP; it reaches the database only through `cptrl-store`.

pub mod api;
pub mod jobs;
