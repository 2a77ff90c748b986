//! A grid of objective parameters, as a sweep submits it: CPT's loss aversion λ, reference
//! progress `p_ref` and probability weighting crossed with each other, plus CVaR's α and the
//! exponential utility's β one by one. Each point is a validated [`Objective`].

use serde::{Deserialize, Serialize};

use super::RiskError;
use super::cpt::{CptParams, Utility, Weighting};
use super::objective::{Measure, Objective, Reference};

/// The most points one grid may expand to.
pub const MAX_POINTS: usize = 64;

/// A CPT probability weighting, by name.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WeightingName {
    /// Tversky & Kahneman (1992): η = 0.61 for gains, 0.69 for losses.
    Tk,
    /// No distortion: `w(p) = p`.
    Identity,
}

/// The grid as submitted; an empty axis takes the paper's value (λ = 2.25, `p_ref` = 0.5,
/// TK92 weights), and CPT points exist when any CPT axis is given.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ObjectiveGrid {
    pub lambda: Vec<f64>,
    pub p_ref: Vec<f64>,
    pub weighting: Vec<WeightingName>,
    pub cvar_alpha: Vec<f64>,
    pub exp_beta: Vec<f64>,
}

/// One point of the grid: the parameters that vary, and the objective they make.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GridPoint {
    /// `{"lambda": 4, "p_ref": 0.3, "weighting": "tk"}`, `{"cvar_alpha": 0.1}`, …
    pub params: serde_json::Map<String, serde_json::Value>,
    pub objective: Objective,
}

impl GridPoint {
    /// A short name: `CPT λ=4 p_ref=0.3 tk`, `CVaR_0.1`, `EXP_-1`.
    pub fn label(&self) -> String {
        let p = &self.params;
        let number = |k: &str| p.get(k).and_then(serde_json::Value::as_f64);
        match (number("lambda"), number("p_ref"), p.get("weighting")) {
            (Some(l), Some(r), Some(serde_json::Value::String(w))) => {
                format!("CPT λ={l} p_ref={r} {w}")
            }
            _ => self.objective.label(),
        }
    }
}

/// The paper's CPT (TK92's power utility, `t_ref,max = −0.3`) at one point of the CPT axes.
fn cpt_measure(lambda: f64, p_ref: f64, w: WeightingName) -> Measure {
    let (gains, losses) = match w {
        WeightingName::Tk => (Weighting::TK92_GAINS, Weighting::TK92_LOSSES),
        WeightingName::Identity => (Weighting::Identity, Weighting::Identity),
    };
    Measure::Cpt {
        params: CptParams {
            utility: Utility::Power {
                alpha: 0.88,
                beta: 0.88,
                lambda,
            },
            gains,
            losses,
        },
        reference: Reference::Progress {
            p_ref,
            t_ref_max: -0.3,
        },
    }
}

/// The point of measure `m` with its axis values `params`; an invalid measure names `axis`.
fn point(params: serde_json::Value, m: Measure, axis: &str) -> Result<GridPoint, RiskError> {
    let objective = Objective::try_from(m).map_err(|e| RiskError::Axis {
        axis: format!("grid.{axis}"),
        source: Box::new(e),
    })?;
    // Every caller passes a `json!({…})` object.
    let params = params.as_object().cloned().unwrap_or_default();
    Ok(GridPoint { params, objective })
}

impl ObjectiveGrid {
    /// Every point, CPT's crossed axes first (λ outermost), then CVaR's, then the exponential
    /// utility's; refused when empty, over [`MAX_POINTS`], or when a value is out of its range
    /// (the error names the axis).
    pub fn points(&self) -> Result<Vec<GridPoint>, RiskError> {
        let cpt_axes =
            !(self.lambda.is_empty() && self.p_ref.is_empty() && self.weighting.is_empty());
        let or = |v: &[f64], d: f64| if v.is_empty() { vec![d] } else { v.to_vec() };
        let (lambdas, refs) = (or(&self.lambda, 2.25), or(&self.p_ref, 0.5));
        let weights = if self.weighting.is_empty() {
            vec![WeightingName::Tk]
        } else {
            self.weighting.clone()
        };
        let cpt = if cpt_axes {
            lambdas.len() * refs.len() * weights.len()
        } else {
            0
        };
        let total = cpt + self.cvar_alpha.len() + self.exp_beta.len();
        if total == 0 || total > MAX_POINTS {
            return Err(RiskError::Param(format!(
                "grid: 1 to {MAX_POINTS} points (the CPT axes multiply), got {total}"
            )));
        }
        let mut out = Vec::with_capacity(total);
        for &lambda in if cpt_axes { &lambdas[..] } else { &[] } {
            for &p_ref in &refs {
                for &w in &weights {
                    let m = cpt_measure(lambda, p_ref, w);
                    let params =
                        serde_json::json!({ "lambda": lambda, "p_ref": p_ref, "weighting": w });
                    if !(0.0..=1.0).contains(&p_ref) {
                        return Err(RiskError::Param(format!(
                            "grid.p_ref: must be in [0, 1], got {p_ref}"
                        )));
                    }
                    out.push(point(params, m, "lambda")?);
                }
            }
        }
        for &alpha in &self.cvar_alpha {
            out.push(point(
                serde_json::json!({ "cvar_alpha": alpha }),
                Measure::Cvar { alpha },
                "cvar_alpha",
            )?);
        }
        for &beta in &self.exp_beta {
            out.push(point(
                serde_json::json!({ "exp_beta": beta }),
                Measure::ExpUtility { beta },
                "exp_beta",
            )?);
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_sweep_grid_expands_to_eighteen_cpt_points_in_order() {
        let grid: ObjectiveGrid = serde_json::from_value(serde_json::json!({
            "lambda": [1, 2.25, 4], "p_ref": [0.3, 0.5, 0.7], "weighting": ["tk", "identity"]
        }))
        .unwrap();
        let points = grid.points().unwrap();
        assert_eq!(points.len(), 18);
        assert_eq!(
            serde_json::Value::Object(points[1].params.clone()),
            serde_json::json!({"lambda": 1.0, "p_ref": 0.3, "weighting": "identity"})
        );
        // The paper's point is on the grid, and is the paper's objective exactly.
        let paper = points
            .iter()
            .find(|p| {
                p.params["lambda"] == 2.25
                    && p.params["p_ref"] == 0.5
                    && p.params["weighting"] == "tk"
            })
            .unwrap();
        assert_eq!(paper.objective, Objective::paper_cpt());
        assert_eq!(paper.label(), "CPT λ=2.25 p_ref=0.5 tk");
    }

    #[test]
    fn cvar_and_exp_points_and_bad_grids() {
        let grid = ObjectiveGrid {
            cvar_alpha: vec![0.1, 0.25],
            exp_beta: vec![-1.0],
            ..Default::default()
        };
        let points = grid.points().unwrap();
        assert_eq!(points.len(), 3);
        assert_eq!(points[1].objective, Objective::cvar(0.25).unwrap());
        assert_eq!(points[1].label(), "CVaR_0.25");
        let err = |g: ObjectiveGrid| g.points().unwrap_err().to_string();
        assert!(err(ObjectiveGrid::default()).contains("1 to 64 points"));
        assert!(
            err(ObjectiveGrid {
                lambda: (1..=65).map(f64::from).collect(),
                ..Default::default()
            })
            .contains("got 65")
        );
        assert!(
            err(ObjectiveGrid {
                lambda: vec![-1.0],
                ..Default::default()
            })
            .contains("grid.lambda")
        );
        assert!(
            err(ObjectiveGrid {
                p_ref: vec![1.5],
                ..Default::default()
            })
            .contains("grid.p_ref")
        );
        assert!(
            err(ObjectiveGrid {
                cvar_alpha: vec![0.0],
                ..Default::default()
            })
            .contains("grid.cvar_alpha")
        );
    }
}
