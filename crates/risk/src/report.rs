//! A risk report of posted samples: the shape `cptrl risk` reads and the risk endpoint will serve.

use serde::{Deserialize, Serialize};

use super::RiskError;
use super::cpt::CptParams;
use super::measures::{cvar_sorted, quantile_sorted};
use super::objective::{Measure, Objective, Reference, Sample};
use super::stats::{Bins, Bootstrap, Ci, Histogram, MeanSe, histogram, quantile_ci};

/// Samples plus, optionally, a reference point and a measure to evaluate.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RiskRequest {
    /// Rewards, as numbers or as `{"reward", "progress_frac", "reference"}` objects.
    pub samples: Vec<SampleInput>,
    /// A number (fixed), an array (one per sample), `"mean"` (batch mean) or a reference rule
    /// (`{"rule": "progress", "p_ref": 0.5, "t_ref_max": -0.3}`). Given without a measure, the
    /// measure is CPT with Tversky–Kahneman (1992) parameters.
    #[serde(default)]
    pub reference: Option<ReferenceInput>,
    #[serde(default)]
    pub measure: Option<Objective>,
    #[serde(default)]
    pub bootstrap: Bootstrap,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(untagged)]
pub enum SampleInput {
    Reward(f64),
    Full(Sample),
}

#[derive(Clone, Debug, Deserialize)]
#[serde(untagged)]
pub enum ReferenceInput {
    Fixed(f64),
    PerSample(Vec<f64>),
    Named(String),
    Rule(Reference),
}

/// The report: the requested measure, and the distribution's statistics.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RiskReport {
    pub samples: usize,
    /// The requested measure's label and value (absent when none was requested).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub measure: Option<MeasureValue>,
    pub mean: MeanSe,
    pub median: f64,
    pub median_ci: Ci,
    pub q01: f64,
    pub q01_ci: Ci,
    pub cvar_05: f64,
    pub cvar_25: f64,
    /// The paper's CPT objective on the samples (progress-dependent reference from each sample's
    /// `progress_frac`, 0 when not given).
    pub cpt_paper: f64,
    pub histogram: Histogram,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MeasureValue {
    pub label: String,
    pub objective: Objective,
    pub value: f64,
}

impl RiskRequest {
    /// Applies the reference to the samples and settles the measure to evaluate.
    fn resolve(&self) -> Result<(Vec<Sample>, Option<Objective>), RiskError> {
        let mut samples: Vec<Sample> = self
            .samples
            .iter()
            .map(|s| match *s {
                SampleInput::Reward(r) => Sample::reward(r),
                SampleInput::Full(s) => s,
            })
            .collect();
        let reference = match &self.reference {
            None => None,
            Some(ReferenceInput::Fixed(v)) => Some(Reference::Fixed { value: *v }),
            Some(ReferenceInput::Named(n)) if n == "mean" => Some(Reference::BatchMean),
            Some(ReferenceInput::Named(n)) => {
                return Err(RiskError::Param(format!(
                    "reference {n:?}: expected a number, an array, \"mean\" or a rule"
                )));
            }
            Some(ReferenceInput::Rule(r)) => Some(*r),
            Some(ReferenceInput::PerSample(refs)) => {
                if refs.len() != samples.len() {
                    return Err(RiskError::Param(format!(
                        "reference has {} values for {} samples",
                        refs.len(),
                        samples.len()
                    )));
                }
                for (s, r) in samples.iter_mut().zip(refs) {
                    s.reference = Some(*r);
                }
                Some(Reference::PerSample)
            }
        };
        let measure = match (self.measure, reference) {
            (None, None) => None,
            (None, Some(reference)) => Some(
                Measure::Cpt {
                    params: CptParams::default(),
                    reference,
                }
                .try_into()?,
            ),
            (Some(o), None) => Some(o),
            (Some(o), Some(reference)) => match *o.measure() {
                Measure::Cpt { params, .. } => Some(Measure::Cpt { params, reference }.try_into()?),
                _ => {
                    return Err(RiskError::Param(
                        "reference applies to the cpt measure only".into(),
                    ));
                }
            },
        };
        Ok((samples, measure))
    }
}

/// Evaluates a request.
pub fn report(request: &RiskRequest) -> Result<RiskReport, RiskError> {
    let (samples, measure) = request.resolve()?;
    let rewards: Vec<f64> = samples.iter().map(|s| s.reward).collect();
    let mean = MeanSe::of(&rewards)?;
    let mut sorted = rewards.clone();
    sorted.sort_unstable_by(f64::total_cmp);
    let measure = match measure {
        Some(objective) => Some(MeasureValue {
            label: objective.label(),
            value: objective.evaluate(&samples)?,
            objective,
        }),
        None => None,
    };
    Ok(RiskReport {
        samples: samples.len(),
        measure,
        mean,
        median: quantile_sorted(&sorted, 0.5)?,
        median_ci: quantile_ci(&rewards, 0.5, &request.bootstrap)?,
        q01: quantile_sorted(&sorted, 0.01)?,
        q01_ci: quantile_ci(&rewards, 0.01, &request.bootstrap)?,
        cvar_05: cvar_sorted(&sorted, 0.05)?,
        cvar_25: cvar_sorted(&sorted, 0.25)?,
        cpt_paper: Objective::paper_cpt().evaluate(&samples)?,
        histogram: histogram(&rewards, &Bins::Auto)?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn req(json: &str) -> RiskRequest {
        serde_json::from_str(json).unwrap()
    }

    #[test]
    fn a_reference_without_a_measure_means_tk92_cpt() {
        let r = report(&req(r#"{"samples": [100, 0], "reference": 0}"#)).unwrap();
        let m = r.measure.unwrap();
        assert_eq!(m.label, "CPT");
        assert!((m.value - 24.2053).abs() < 5e-4);
    }

    #[test]
    fn per_sample_references_are_matched_by_position() {
        let r = report(&req(r#"{"samples": [1, 2], "reference": [1, 3], "measure": {"measure": "cpt", "params": {"utility": {"kind": "identity"}, "gains": {"kind": "identity"}, "losses": {"kind": "identity"}}}}"#)).unwrap();
        assert!((r.measure.unwrap().value - (-0.5)).abs() < 1e-15);
        assert!(
            report(&req(r#"{"samples": [1, 2], "reference": [1]}"#))
                .unwrap_err()
                .to_string()
                .contains("2 samples")
        );
        assert!(
            report(&req(
                r#"{"samples": [1], "reference": 0, "measure": {"measure": "mean"}}"#
            ))
            .is_err()
        );
    }

    #[test]
    fn the_report_carries_every_statistic() {
        let r = report(&req(r#"{"samples": [3, -1, 4, 1, -5, 9, 2, 6], "measure": {"measure": "cvar", "alpha": 0.25}}"#)).unwrap();
        assert_eq!(r.measure.unwrap().value, -3.0);
        assert_eq!(r.cvar_25, -3.0);
        assert_eq!(r.mean.mean, 2.375);
        assert_eq!(r.histogram.counts.iter().sum::<u64>(), 8);
        assert!(report(&req(r#"{"samples": []}"#)).is_err());
    }
}
