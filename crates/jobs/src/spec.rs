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

/// What a job will roll out: Stage 2's training and validation episodes, the test episodes of
/// its evaluations, and PPO's environment steps.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Budget {
    pub training_episodes: u64,
    pub evaluation_episodes: u64,
    pub ppo_steps: u64,
}

impl JobSpec {
    /// The work this (validated) spec asks for. A reproduction's is left at zero: its parts are
    /// a whole experiment's, described by its config.
    pub fn budget(&self) -> Budget {
        match self {
            JobSpec::Evaluate(e) => Budget {
                evaluation_episodes: e.evaluation.episodes as u64,
                ..Budget::default()
            },
            JobSpec::Stage2(s) => Budget {
                training_episodes: s.stage2.episode_budget(),
                evaluation_episodes: s.evaluation.episodes as u64,
                ..Budget::default()
            },
            JobSpec::Sweep(s) => {
                let points = s.grid.points().map_or(0, |p| p.len()) as u64;
                Budget {
                    training_episodes: points * s.stage2.episode_budget(),
                    // Every point's child and the Stage 1 model, on the same seeds.
                    evaluation_episodes: (points + 1) * s.evaluation.episodes as u64,
                    ..Budget::default()
                }
            }
            JobSpec::Train(t) => Budget {
                ppo_steps: t.ppo.total_steps,
                ..Budget::default()
            },
            JobSpec::Reproduce(_) => Budget::default(),
        }
    }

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

    /// Checks every setting; the error names the field by its whole path (`stage2.spsa.episodes`).
    pub fn validate(&self) -> Result<(), JobError> {
        let invalid = |parent: &str, e: &dyn SettingError| JobError::Invalid {
            field: match e.field() {
                Some(f) => format!("{parent}.{f}"),
                None => parent.into(),
            },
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

/// A settings error that may name the one setting it refuses (its path below the settings).
trait SettingError: std::fmt::Display {
    fn field(&self) -> Option<&str>;
}

impl SettingError for TrainError {
    fn field(&self) -> Option<&str> {
        match self {
            TrainError::Setting { field, .. } => Some(field.as_str()),
            TrainError::Eval(e) => e.field(),
            _ => None,
        }
    }
}

impl SettingError for cptrl_learn::eval::EvalError {
    fn field(&self) -> Option<&str> {
        match self {
            cptrl_learn::eval::EvalError::Setting { field, .. } => Some(field.as_str()),
            _ => None,
        }
    }
}

impl SettingError for &str {
    fn field(&self) -> Option<&str> {
        None
    }
}

impl SettingError for cptrl_risk::RiskError {
    fn field(&self) -> Option<&str> {
        None
    }
}
