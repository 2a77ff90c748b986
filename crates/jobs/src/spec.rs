//! What a job does, as submitted: the wire schema of each kind and its validation.

use serde::{Deserialize, Serialize};

use cptrl_learn::eval::EvalConfig;
use cptrl_learn::experiment::ReproduceConfig;
use cptrl_learn::train::TrainError;
use cptrl_learn::train::ppo::{self, PpoConfig};
use cptrl_learn::train::stage2::Stage2Config;
use cptrl_risk::grid::ObjectiveGrid;

use crate::JobError;

/// What a job does, as submitted (`kind` tags it).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum JobSpec {
    /// Roll a policy out on seeded episodes and store every outcome.
    Evaluate(EvaluateSpec),
    /// Retrain a policy's head for an objective, store the result, then evaluate it.
    Stage2(Stage2Spec),
    /// Train a Stage 1 policy with PPO and store it.
    Train(TrainSpec),
    /// The paper's experiment end to end; its models and evaluations are stored.
    Reproduce(ReproduceSpec),
    /// A Stage 2 job per point of a grid of objective parameters (and an evaluation of the
    /// Stage 1 model), all evaluated on the same seeds: the risk frontier's models.
    Sweep(SweepSpec),
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvaluateSpec {
    /// Policy id or alias (resolved to the id when the job is queued).
    pub policy: String,
    #[serde(default)]
    pub evaluation: EvalConfig,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stage2Spec {
    pub policy: String,
    /// The retrained policy's name; by default the parent's and the objective's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    #[serde(default)]
    pub stage2: Stage2Config,
    /// The evaluation of the retrained policy that follows.
    #[serde(default)]
    pub evaluation: EvalConfig,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepSpec {
    /// The Stage 1 policy every point retrains (id or alias).
    pub stage1: String,
    pub grid: ObjectiveGrid,
    /// Stage 2 settings shared by every point (its `objective` is the point's).
    #[serde(default)]
    pub stage2: Stage2Config,
    /// The evaluation of every child and of the Stage 1 model: the same seeds for all.
    #[serde(default)]
    pub evaluation: EvalConfig,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainSpec {
    #[serde(default)]
    pub ppo: PpoConfig,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReproduceSpec {
    #[serde(default)]
    pub config: ReproduceConfig,
    /// A stored Stage 1 policy to start from (id or alias); without it Stage 1 is trained.
    #[serde(default)]
    pub stage1: Option<String>,
}

impl JobSpec {
    pub fn kind(&self) -> &'static str {
        match self {
            JobSpec::Evaluate(_) => "evaluate",
            JobSpec::Stage2(_) => "stage2",
            JobSpec::Train(_) => "train",
            JobSpec::Reproduce(_) => "reproduce",
            JobSpec::Sweep(_) => "sweep",
        }
    }

    /// The policy the job reads, if any.
    pub fn policy(&self) -> Option<&str> {
        match self {
            JobSpec::Evaluate(e) => Some(&e.policy),
            JobSpec::Stage2(s) => Some(&s.policy),
            JobSpec::Train(_) => None,
            JobSpec::Reproduce(r) => r.stage1.as_deref(),
            JobSpec::Sweep(s) => Some(&s.stage1),
        }
    }

    pub(crate) fn policy_mut(&mut self) -> Option<&mut String> {
        match self {
            JobSpec::Evaluate(e) => Some(&mut e.policy),
            JobSpec::Stage2(s) => Some(&mut s.policy),
            JobSpec::Train(_) => None,
            JobSpec::Reproduce(r) => r.stage1.as_mut(),
            JobSpec::Sweep(s) => Some(&mut s.stage1),
        }
    }

    /// Checks every setting; the error names the field.
    pub fn validate(&self) -> Result<(), JobError> {
        let invalid = |field: &str, e: &dyn std::fmt::Display| JobError::Invalid {
            field: field.into(),
            detail: e.to_string(),
        };
        match self {
            JobSpec::Evaluate(e) => e
                .evaluation
                .validate()
                .map_err(|x| invalid("evaluation", &x)),
            JobSpec::Stage2(s) => {
                if s.name
                    .as_ref()
                    .is_some_and(|n| n.is_empty() || n.len() > 200)
                {
                    return Err(invalid("name", &"a policy name is 1 to 200 bytes"));
                }
                s.stage2.validate().map_err(|x| invalid("stage2", &x))?;
                s.evaluation
                    .validate()
                    .map_err(|x| invalid("evaluation", &x))
            }
            JobSpec::Train(_) | JobSpec::Reproduce(ReproduceSpec { stage1: None, .. })
                if !ppo::TRAINER_BUILT =>
            {
                Err(invalid("kind", &TrainError::NoTrainer))
            }
            JobSpec::Train(t) => t.ppo.validate().map_err(|x| invalid("ppo", &x)),
            JobSpec::Reproduce(r) => r.config.validate().map_err(|x| invalid("config", &x)),
            JobSpec::Sweep(s) => {
                s.grid.points().map_err(|x| invalid("grid", &x))?;
                s.stage2.validate().map_err(|x| invalid("stage2", &x))?;
                s.evaluation
                    .validate()
                    .map_err(|x| invalid("evaluation", &x))
            }
        }
    }
}
