//! Serving policies: the process's one model registry ([`library`]: contract checks before the
//! store, loaded policies kept within a memory bound) and the dynamic batcher in front of each
//! loaded model ([`batch`]). The only async code around a model; `cptrl-policy` stays
//! synchronous.

pub mod batch;
pub mod library;

pub use batch::{BatchConfig, Batcher, ServeError, Served};
pub use library::{DEFAULT_REGISTRY_BYTES, Library, LibraryError};
