//! Risk measures of full-episode reward and the statistics of reward distributions (paper §3,
//! §5.4–5.5). Pure maths: no I/O, no HTTP, no SQL, no neural networks, no simulator types.
//!
//! - [`cpt`]: utility, probability weighting and the CPT-value estimator (Algorithm 1);
//! - [`measures`]: mean, quantiles, CVaR, exponential utility;
//! - [`objective`]: one validated, serialisable description of what to maximise;
//! - [`sensitivity`]: each sample's influence on a measure, the weights of its policy gradient;
//! - [`stats`]: Tables 1–2, histograms, bootstrap intervals, paired comparisons;
//! - [`compare`]: evaluations side by side (shared histogram edges, pairing, quantile curves).

pub mod compare;
pub mod cpt;
pub mod frontier;
pub mod grid;
pub mod measures;
pub mod objective;
pub mod report;
pub mod sensitivity;
pub mod spread;
pub mod stats;

pub use cpt::{CptParams, Utility, Weighting};
pub use objective::{Measure, Objective, Reference, Sample};

/// Why a measure could not be computed.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum RiskError {
    #[error("no samples: at least one is needed")]
    Empty,
    #[error("samples[{index}] is {value}: every sample must be a finite number")]
    NotFinite { index: usize, value: f64 },
    #[error("invalid parameter: {0}")]
    Param(String),
    /// A parameter grid's axis whose values make no valid measure.
    #[error("{axis}: {source}")]
    Axis {
        axis: String,
        source: Box<RiskError>,
    },
}
