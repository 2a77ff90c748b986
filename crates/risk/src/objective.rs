//! One validated description of "what to maximise" — the objective of Stage 2, of an evaluation
//! score, of the risk endpoint — so jobs, the API and the CLI all name measures the same way.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use super::RiskError;
use super::cpt::CptParams;
use super::measures;

/// One episode as the risk measures see it.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sample {
    /// Full-episode reward.
    pub reward: f64,
    /// Fractional progress toward the goal over the episode, `p(T)/p_max` (paper eq. 4); used by
    /// the progress-dependent reference point.
    #[serde(default)]
    pub progress_frac: f64,
    /// This sample's own reference point, for [`Reference::PerSample`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reference: Option<f64>,
}

impl Sample {
    pub fn reward(reward: f64) -> Self {
        Self {
            reward,
            progress_frac: 0.0,
            reference: None,
        }
    }
}

/// How the CPT reference point — the boundary between gains and losses — is set.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "rule", rename_all = "snake_case", deny_unknown_fields)]
pub enum Reference {
    /// The same value for every sample.
    Fixed { value: f64 },
    /// The mean reward of the batch being scored.
    BatchMean,
    /// Each sample carries its own ([`Sample::reference`]).
    PerSample,
    /// The paper's dynamic reference (eq. 4): `x_ref = p_ref + (p(T)/p_max)·t_ref_max`. With the
    /// paper's `p_ref = 0.5` and `t_ref_max = −0.3`, an episode is a gain when it beats "half the
    /// progress reward, less a time allowance that grows with the progress made".
    Progress { p_ref: f64, t_ref_max: f64 },
}

impl Reference {
    /// The paper's choice: `p_ref = 0.5`, `t_ref_max = −0.3`.
    pub const PAPER: Reference = Reference::Progress {
        p_ref: 0.5,
        t_ref_max: -0.3,
    };

    /// The reference point of every sample.
    pub fn points(&self, samples: &[Sample]) -> Result<Vec<f64>, RiskError> {
        Ok(match *self {
            Reference::Fixed { value } => vec![value; samples.len()],
            Reference::BatchMean => {
                let rewards: Vec<f64> = samples.iter().map(|s| s.reward).collect();
                vec![measures::mean(&rewards)?; samples.len()]
            }
            Reference::PerSample => samples
                .iter()
                .enumerate()
                .map(|(i, s)| {
                    s.reference.ok_or_else(|| {
                        RiskError::Param(format!("samples[{i}].reference is missing"))
                    })
                })
                .collect::<Result<_, _>>()?,
            Reference::Progress { p_ref, t_ref_max } => samples
                .iter()
                .map(|s| p_ref + s.progress_frac * t_ref_max)
                .collect(),
        })
    }

    fn validate(&self) -> Result<(), RiskError> {
        let finite = |name: &str, v: f64| {
            if v.is_finite() {
                Ok(())
            } else {
                Err(RiskError::Param(format!(
                    "reference.{name} must be finite, got {v}"
                )))
            }
        };
        match *self {
            Reference::Fixed { value } => finite("value", value),
            Reference::Progress { p_ref, t_ref_max } => {
                finite("p_ref", p_ref).and(finite("t_ref_max", t_ref_max))
            }
            Reference::BatchMean | Reference::PerSample => Ok(()),
        }
    }
}

/// A risk measure and its parameters, as written in configs and requests (unvalidated).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "measure", rename_all = "snake_case", deny_unknown_fields)]
pub enum Measure {
    /// Expected full-episode reward (the paper's AVG).
    Mean,
    /// Mean of the lowest α-fraction of outcomes (the paper trains with α = 0.25).
    Cvar { alpha: f64 },
    /// The CPT value of outcomes measured from the reference point.
    Cpt {
        #[serde(default)]
        params: CptParams,
        #[serde(default = "paper_reference")]
        reference: Reference,
    },
    /// `(1/β)·log E[exp(β·reward)]`.
    ExpUtility { beta: f64 },
}

fn paper_reference() -> Reference {
    Reference::PAPER
}

/// A validated [`Measure`]: constructing one is the only check, so holding one is proof.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "Measure", into = "Measure")]
pub struct Objective(Measure);

impl TryFrom<Measure> for Objective {
    type Error = RiskError;

    fn try_from(m: Measure) -> Result<Self, RiskError> {
        match m {
            Measure::Mean => {}
            Measure::Cvar { alpha } if !(alpha > 0.0 && alpha <= 1.0) => {
                return Err(RiskError::Param(format!(
                    "alpha must be in (0, 1], got {alpha}"
                )));
            }
            Measure::Cvar { .. } => {}
            Measure::Cpt { params, reference } => {
                params.validate()?;
                reference.validate()?;
            }
            Measure::ExpUtility { beta } if !(beta.is_finite() && beta.abs() <= 1e3) => {
                return Err(RiskError::Param(format!(
                    "beta must be finite and |beta| <= 1000, got {beta}"
                )));
            }
            Measure::ExpUtility { .. } => {}
        }
        Ok(Objective(m))
    }
}

impl From<Objective> for Measure {
    fn from(o: Objective) -> Measure {
        o.0
    }
}

impl Objective {
    pub const MEAN: Objective = Objective(Measure::Mean);

    /// CVaR at α = 0.25, the paper's tail measure.
    pub const CVAR_25: Objective = Objective(Measure::Cvar { alpha: 0.25 });

    /// The paper's CPT objective: Tversky–Kahneman (1992) utility and weights, dynamic reference.
    pub fn paper_cpt() -> Self {
        Objective(Measure::Cpt {
            params: CptParams::default(),
            reference: Reference::PAPER,
        })
    }

    pub fn cvar(alpha: f64) -> Result<Self, RiskError> {
        Measure::Cvar { alpha }.try_into()
    }

    pub fn measure(&self) -> &Measure {
        &self.0
    }

    /// The value of the measure on `samples` (higher is better for all of them).
    pub fn evaluate(&self, samples: &[Sample]) -> Result<f64, RiskError> {
        let mut rewards: Vec<f64> = samples.iter().map(|s| s.reward).collect();
        match self.0 {
            Measure::Mean => measures::mean(&rewards),
            Measure::Cvar { alpha } => measures::cvar(&rewards, alpha),
            Measure::ExpUtility { beta } => measures::exponential_utility(&rewards, beta),
            Measure::Cpt { params, reference } => {
                for (x, r) in rewards.iter_mut().zip(reference.points(samples)?) {
                    *x -= r;
                }
                params.value_of_sorted_in_place(&mut rewards)
            }
        }
    }

    /// A short label for tables and plots: `AVG`, `CVaR_0.25`, `CPT`, `EXP_-1`.
    pub fn label(&self) -> String {
        match self.0 {
            Measure::Mean => "AVG".into(),
            Measure::Cvar { alpha } => format!("CVaR_{alpha}"),
            Measure::Cpt { .. } => "CPT".into(),
            Measure::ExpUtility { beta } => format!("EXP_{beta}"),
        }
    }
}

impl FromStr for Objective {
    type Err = RiskError;

    /// `mean` (or `avg`), `cvar:ALPHA` (`cvar` alone is α = 0.05), `cpt` (the paper's), `exp:BETA`.
    fn from_str(s: &str) -> Result<Self, RiskError> {
        let (name, arg) = match s.split_once(':') {
            Some((n, a)) => (n, Some(a)),
            None => (s, None),
        };
        let number = |a: Option<&str>, default: Option<f64>| -> Result<f64, RiskError> {
            match a {
                Some(a) => a.trim().parse().map_err(|_| {
                    RiskError::Param(format!("objective {s:?}: {a:?} is not a number"))
                }),
                None => default.ok_or_else(|| {
                    RiskError::Param(format!("objective {s:?} needs a parameter, e.g. exp:-1"))
                }),
            }
        };
        match (name.trim().to_ascii_lowercase().as_str(), arg) {
            ("mean" | "avg", None) => Ok(Objective::MEAN),
            ("cvar", a) => Objective::cvar(number(a, Some(0.05))?),
            ("cpt", None) => Ok(Objective::paper_cpt()),
            ("exp", a) => Measure::ExpUtility {
                beta: number(a, None)?,
            }
            .try_into(),
            _ => Err(RiskError::Param(format!(
                "objective {s:?}: expected mean, cvar:ALPHA, cpt or exp:BETA"
            ))),
        }
    }
}

impl fmt::Display for Objective {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.label())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn objectives_parse_from_the_command_line() {
        assert_eq!("mean".parse::<Objective>().unwrap(), Objective::MEAN);
        // The constant is the validated measure it names.
        assert_eq!(
            "cvar:0.25".parse::<Objective>().unwrap(),
            Objective::CVAR_25
        );
        assert_eq!(
            "cvar:0.25".parse::<Objective>().unwrap(),
            Objective::cvar(0.25).unwrap()
        );
        assert_eq!(
            "cvar".parse::<Objective>().unwrap(),
            Objective::cvar(0.05).unwrap()
        );
        assert_eq!("cpt".parse::<Objective>().unwrap(), Objective::paper_cpt());
        assert!(
            "cvar:1.5"
                .parse::<Objective>()
                .unwrap_err()
                .to_string()
                .contains("alpha")
        );
        assert!("median".parse::<Objective>().is_err());
        assert!("exp".parse::<Objective>().is_err());
    }

    #[test]
    fn json_objectives_are_validated_on_the_way_in() {
        let o: Objective = serde_json::from_str(r#"{"measure": "cvar", "alpha": 0.25}"#).unwrap();
        assert_eq!(o.label(), "CVaR_0.25");
        let e = serde_json::from_str::<Objective>(r#"{"measure": "cvar", "alpha": 0}"#)
            .unwrap_err()
            .to_string();
        assert!(e.contains("alpha"), "{e}");
        let e = serde_json::from_str::<Objective>(
            r#"{"measure": "cpt", "params": {"gains": {"kind": "tversky_kahneman", "eta": 0.1}}}"#,
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("monotone"), "{e}");
        let o: Objective = serde_json::from_str(r#"{"measure": "cpt"}"#).unwrap();
        assert_eq!(o, Objective::paper_cpt());
        let back: Objective = serde_json::from_str(&serde_json::to_string(&o).unwrap()).unwrap();
        assert_eq!(back, o);
    }

    /// The paper's reference by hand: an episode that made 60 % progress is measured against
    /// 0.5 − 0.6·0.3 = 0.32.
    #[test]
    fn the_dynamic_reference_follows_progress() {
        let s = [Sample {
            reward: 0.4,
            progress_frac: 0.6,
            reference: None,
        }];
        let p = Reference::PAPER.points(&s).unwrap();
        assert!((p[0] - 0.32).abs() < 1e-15);
        // One sample, a gain of 0.08: CPT value 0.08^0.88 (w⁺(1) − w⁺(0) = 1).
        let v = Objective::paper_cpt().evaluate(&s).unwrap();
        assert!((v - 0.08f64.powf(0.88)).abs() < 1e-12, "{v}");
    }

    #[test]
    fn per_sample_references_must_be_given() {
        let o: Objective = Measure::Cpt {
            params: CptParams::IDENTITY,
            reference: Reference::PerSample,
        }
        .try_into()
        .unwrap();
        assert!(
            o.evaluate(&[Sample::reward(1.0)])
                .unwrap_err()
                .to_string()
                .contains("samples[0].reference")
        );
        let s = [
            Sample {
                reward: 1.0,
                progress_frac: 0.0,
                reference: Some(0.25),
            },
            Sample {
                reward: -1.0,
                progress_frac: 0.0,
                reference: Some(-0.75),
            },
        ];
        // Identity CPT of the differences 0.75 and −0.25 is their mean.
        assert!((o.evaluate(&s).unwrap() - 0.25).abs() < 1e-15);
    }

    /// CPT with identity utility and weights against the batch mean is exactly zero: the mean of
    /// the deviations from the mean.
    #[test]
    fn identity_cpt_about_the_batch_mean_is_zero() {
        let o: Objective = Measure::Cpt {
            params: CptParams::IDENTITY,
            reference: Reference::BatchMean,
        }
        .try_into()
        .unwrap();
        let s: Vec<Sample> = [0.3, -0.1, 0.7, 0.25]
            .iter()
            .map(|&r| Sample::reward(r))
            .collect();
        assert!(o.evaluate(&s).unwrap().abs() < 1e-15);
    }
}
