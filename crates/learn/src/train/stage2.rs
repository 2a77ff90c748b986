//! Stage 2 of Algorithm 2 on a loaded policy: freeze the trunk, re-initialise the policy head
//! (or keep Stage 1's: a warm start), and maximise a risk measure of full-episode reward (CPT, CVaR or the mean) with SPSA + Adam.
//!
//! The trunk runs in the inference engine once per environment step; the perturbed heads are
//! applied in nalgebra. All 2·M·m episodes of an update are rolled out together, so every step's
//! observations form one inference batch. The result is a new ONNX file identical to the parent
//! but for the head's initializers and the lineage metadata.

use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::TrainError;
use super::checkpoint::{self, CheckpointStore};
use super::spsa::{
    HeadInit, NoisyObjective, Probe, SpsaConfig, SpsaState, UpdateRecord, initial_head, update,
};
use crate::eval::{EpisodeJob, Rollout};
use cptrl_policy::{ActionMode, Head, Lineage, Policy};
use cptrl_risk::{Objective, Sample};
use cptrl_sim::PedCount;

/// Everything that defines a Stage 2 run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Stage2Config {
    pub objective: Objective,
    /// Updates N (the paper: 1,500).
    pub updates: u64,
    pub spsa: SpsaConfig,
    /// Where the head starts: re-initialised (the paper) or the Stage 1 head (a warm start).
    pub init: HeadInit,
    pub mode: ActionMode,
    /// Pedestrians in training episodes (the paper: 10).
    pub peds: PedCount,
    /// Seeds the head's re-initialisation and the update stream (perturbations, episode seeds).
    pub seed: u64,
    /// Environments stepped together.
    pub max_envs: usize,
    /// Write a checkpoint every this many updates.
    pub checkpoint_every: u64,
}

impl Default for Stage2Config {
    /// The paper's set-up where it gives one (CPT with the dynamic reference, 1,500 updates,
    /// 10 pedestrians); SPSA's own defaults otherwise ([`SpsaConfig::default`]).
    fn default() -> Self {
        Self {
            objective: Objective::paper_cpt(),
            updates: 1500,
            spsa: SpsaConfig::default(),
            init: HeadInit::FanIn,
            mode: ActionMode::Sample,
            peds: PedCount::Fixed(10),
            seed: 0,
            max_envs: 128,
            checkpoint_every: 10,
        }
    }
}

impl Stage2Config {
    pub fn validate(&self) -> Result<(), TrainError> {
        self.spsa.validate()?;
        if !(1..=1_000_000).contains(&self.updates) {
            return Err(TrainError::Config(format!(
                "updates must be in 1..=1000000, got {}",
                self.updates
            )));
        }
        if !(1..=4096).contains(&self.max_envs) || self.checkpoint_every == 0 {
            return Err(TrainError::Config(
                "max_envs must be in 1..=4096 and checkpoint_every positive".into(),
            ));
        }
        Ok(())
    }

    /// Two configs describe the same run when they differ at most in the number of updates
    /// (a finished run can be extended) and checkpoint cadence.
    fn same_run(&self, other: &Self) -> bool {
        let norm = |c: &Self| Self {
            updates: 0,
            checkpoint_every: 0,
            max_envs: 0,
            ..c.clone()
        };
        norm(self) == norm(other)
    }
}

/// One point of the learning curve (paper Figure 3).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CurvePoint {
    #[serde(flatten)]
    pub update: UpdateRecord,
    /// The objective near θ: the mean of the ± estimates.
    pub objective: f64,
}

/// The resumable state of a run, written as JSON.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Checkpoint {
    pub parent_sha256: String,
    pub config: Stage2Config,
    pub state: SpsaState,
    pub curve: Vec<CurvePoint>,
}

/// Progress after each update.
#[derive(Clone, Debug)]
pub struct Progress<'a> {
    pub update: u64,
    pub updates: u64,
    pub point: &'a CurvePoint,
    pub resumed_from: u64,
}

/// The risk measure of episodes rolled out with candidate heads.
struct HeadObjective<'a> {
    rollout: Rollout<'a>,
    objective: Objective,
    actions: usize,
    features: usize,
    full_progress_m: f64,
    cancel: &'a AtomicBool,
}

impl NoisyObjective for HeadObjective<'_> {
    fn evaluate(&self, probes: &[Probe]) -> Result<Vec<f64>, TrainError> {
        let heads: Vec<Head> = probes
            .iter()
            .map(|p| Head::from_theta(self.actions, self.features, &p.theta))
            .collect();
        let jobs: Vec<EpisodeJob> = probes
            .iter()
            .enumerate()
            .flat_map(|(head, p)| p.seeds.iter().map(move |&seed| EpisodeJob { head, seed }))
            .collect();
        let outcomes = self.rollout.run(&heads, &jobs, self.cancel, |_| {})?;
        let mut values = Vec::with_capacity(probes.len());
        let mut rest = outcomes.as_slice();
        for p in probes {
            let (mine, tail) = rest.split_at(p.seeds.len());
            rest = tail;
            let samples: Vec<Sample> = mine
                .iter()
                .map(|o| Sample {
                    reward: o.reward,
                    progress_frac: o.progress_m / self.full_progress_m,
                    reference: None,
                })
                .collect();
            values.push(
                self.objective
                    .evaluate(&samples)
                    .map_err(|e| TrainError::Objective(e.to_string()))?,
            );
        }
        Ok(values)
    }
}

/// Runs (or, when `checkpoint` holds a matching run, resumes) Stage 2 on `policy`. Checkpoints
/// every `checkpoint_every` updates, at the end, and on cancellation.
pub fn run(
    policy: &Policy,
    cfg: &Stage2Config,
    checkpoint: Option<&dyn CheckpointStore>,
    cancel: &AtomicBool,
    mut on_update: impl FnMut(&Progress<'_>),
) -> Result<Checkpoint, TrainError> {
    cfg.validate()?;
    let (a, f) = (policy.file.actions, policy.file.features);
    let stored: Option<Checkpoint> = checkpoint.map(checkpoint::read).transpose()?.flatten();
    let mut run = match stored {
        Some(c) => {
            if c.parent_sha256 != policy.file.sha256 || !c.config.same_run(cfg) {
                return Err(TrainError::CheckpointMismatch(
                    "the checkpoint belongs to another policy or other settings; remove it or choose another path",
                ));
            }
            Checkpoint {
                config: cfg.clone(),
                ..c
            }
        }
        None => {
            let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
            rng.set_stream(1);
            let theta = initial_head(policy.head.theta(), f, cfg.init, &mut rng);
            Checkpoint {
                parent_sha256: policy.file.sha256.clone(),
                config: cfg.clone(),
                state: SpsaState::new(theta, cfg.spsa.bounds, cfg.seed),
                curve: vec![],
            }
        }
    };
    let resumed_from = run.state.iteration;
    let mut scenario = policy.file.scenario.clone();
    scenario.peds = cfg.peds;
    let objective = HeadObjective {
        rollout: Rollout {
            engine: policy.engine.as_ref(),
            scenario: Arc::new(scenario.clone()),
            mode: cfg.mode,
            max_envs: cfg.max_envs,
        },
        objective: cfg.objective,
        actions: a,
        features: f,
        full_progress_m: scenario.full_progress_m(),
        cancel,
    };
    while run.state.iteration < cfg.updates {
        let record = match update(&cfg.spsa, &mut run.state, &objective) {
            Ok(r) => r,
            Err(e) => {
                // The update in flight is lost, the state before it is kept.
                if let Some(p) = checkpoint {
                    checkpoint::write(p, &run)?;
                }
                return Err(e);
            }
        };
        let point = CurvePoint {
            objective: 0.5 * (record.f_plus + record.f_minus),
            update: record,
        };
        run.curve.push(point);
        let i = run.state.iteration;
        if let Some(p) = checkpoint
            && (i % cfg.checkpoint_every == 0 || i == cfg.updates)
        {
            checkpoint::write(p, &run)?;
        }
        on_update(&Progress {
            update: i,
            updates: cfg.updates,
            point: run.curve.last().expect("pushed"),
            resumed_from,
        });
    }
    Ok(run)
}

/// The retrained policy file: the parent with the optimised head and Stage 2 lineage.
pub fn export(policy: &Policy, run: &Checkpoint) -> Result<Vec<u8>, TrainError> {
    let head = Head::from_theta(policy.file.actions, policy.file.features, &run.state.theta);
    let (w, b) = head.rows();
    let lineage = Lineage {
        parent_sha256: Some(run.parent_sha256.clone()),
        objective: Some(run.config.objective),
        settings: Some(serde_json::to_value(&run.config).expect("config serialises")),
        stage: "stage2".into(),
    };
    Ok(policy.file.with_head(&w, &b, &lineage)?)
}
