//! Stage 2 of Algorithm 2 on a loaded policy: freeze the trunk, re-initialise the policy head
//! (or keep Stage 1's: a warm start), and maximise a risk measure of full-episode reward (CPT,
//! CVaR or the mean) with Adam on SPSA's gradient (the paper's) or the likelihood-ratio one.
//!
//! The trunk runs in the inference engine once per environment step; the heads are applied in
//! nalgebra. All episodes of an update are rolled out together (SPSA's 2·M·m at perturbed heads,
//! the likelihood ratio's m at θ), so every step's observations form one inference batch. Every
//! `validation.every` updates the head is scored on fixed validation seeds — neither the
//! training stream nor any test seeds — and the best iterate is the one exported. The result is
//! a new ONNX file identical to the parent but for the head's initializers and the lineage.

use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::TrainError;
use super::checkpoint::{self, CheckpointStore};
use super::score::{self, Batch, LikelihoodRatioConfig, ScoredRollout};
use super::spsa::{
    self, HeadInit, NoisyObjective, Probe, SpsaConfig, SpsaState, UpdateRecord, initial_head,
};
use crate::eval::{EpisodeJob, Rollout};
use cptrl_policy::{ActionMode, Head, Lineage, Policy};
use cptrl_risk::{Objective, Sample};
use cptrl_sim::{EpisodeOutcome, PedCount};

/// Everything that defines a Stage 2 run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Stage2Config {
    pub objective: Objective,
    /// Updates N (the paper: 1,500).
    pub updates: u64,
    /// Which gradient the updates follow.
    pub optimizer: Optimizer,
    pub spsa: SpsaConfig,
    pub likelihood_ratio: LikelihoodRatioConfig,
    /// How the exported iterate is chosen.
    pub validation: ValidationConfig,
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
            optimizer: Optimizer::Spsa,
            spsa: SpsaConfig::default(),
            likelihood_ratio: LikelihoodRatioConfig::default(),
            validation: ValidationConfig::default(),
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
    /// Episodes the run rolls out, validation included: each update's (SPSA's 2·M·m, the
    /// likelihood ratio's m) and each validation's (at the start, every `every` updates and
    /// after the last).
    pub fn episode_budget(&self) -> u64 {
        let per_update = match self.optimizer {
            Optimizer::Spsa => 2 * self.spsa.perturbations as u64 * self.spsa.episodes as u64,
            Optimizer::LikelihoodRatio => self.likelihood_ratio.episodes as u64,
        };
        let v = &self.validation;
        let validations = if v.episodes == 0 {
            0
        } else {
            let every = v.every.max(1);
            1 + self.updates / every + u64::from(!self.updates.is_multiple_of(every))
        };
        self.updates * per_update + validations * v.episodes as u64
    }

    pub fn validate(&self) -> Result<(), TrainError> {
        match self.optimizer {
            Optimizer::Spsa => self.spsa.validate()?,
            Optimizer::LikelihoodRatio => {
                self.likelihood_ratio.validate()?;
                if self.mode != ActionMode::Sample {
                    return Err(TrainError::setting(
                        "mode",
                        "must be sample with optimizer likelihood_ratio: it differentiates the sampled policy",
                    ));
                }
            }
        }
        self.validation.validate()?;
        if !(1..=1_000_000).contains(&self.updates) {
            let got = format!("must be in 1..=1000000, got {}", self.updates);
            return Err(TrainError::setting("updates", got));
        }
        if !(1..=4096).contains(&self.max_envs) {
            let got = format!("must be in 1..=4096, got {}", self.max_envs);
            return Err(TrainError::setting("max_envs", got));
        }
        if self.checkpoint_every == 0 {
            return Err(TrainError::setting(
                "checkpoint_every",
                "must be ≥ 1, got 0",
            ));
        }
        Ok(())
    }

    /// The projection box of the chosen optimiser.
    fn bounds(&self) -> (f64, f64) {
        match self.optimizer {
            Optimizer::Spsa => self.spsa.bounds,
            Optimizer::LikelihoodRatio => self.likelihood_ratio.bounds,
        }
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

/// The gradient a Stage 2 update follows.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Optimizer {
    /// Simultaneous perturbations (the paper's Algorithm 2): `spsa`'s settings.
    #[default]
    Spsa,
    /// The score-function gradient of the risk measure: `likelihood_ratio`'s settings.
    LikelihoodRatio,
}

impl Optimizer {
    pub const NAMES: &'static str = "spsa or likelihood_ratio";

    pub fn name(self) -> &'static str {
        match self {
            Self::Spsa => "spsa",
            Self::LikelihoodRatio => "likelihood_ratio",
        }
    }
}

impl std::str::FromStr for Optimizer {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        [Self::Spsa, Self::LikelihoodRatio]
            .into_iter()
            .find(|o| o.name() == s)
            .ok_or_else(|| format!("unknown optimizer {s:?}: expected {}", Self::NAMES))
    }
}

/// Where validation seeds start: far from evaluations' test seeds (1,000,000 on), PPO's held-out
/// ones (2⁴⁰ on) and the random 64-bit training seeds' likely draws.
pub const VALIDATION_SEED_BASE: u64 = 3 << 40;

/// How a run picks the iterate it exports: the head is scored under the run's own objective on
/// `episodes` fixed seeds at the start, every `every` updates and after the last, and the best
/// score wins (`episodes` 0: no validation, the last iterate is exported).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ValidationConfig {
    pub every: u64,
    pub episodes: usize,
    pub seed_base: u64,
}

impl Default for ValidationConfig {
    /// 256 episodes every 25 updates: a tenth of the likelihood ratio's episodes, and enough to
    /// rank heads whose objective differs by a few hundredths.
    fn default() -> Self {
        Self {
            every: 25,
            episodes: 256,
            seed_base: VALIDATION_SEED_BASE,
        }
    }
}

impl ValidationConfig {
    fn validate(&self) -> Result<(), TrainError> {
        if self.episodes > 100_000 {
            let got = format!("must be at most 100000, got {}", self.episodes);
            return Err(TrainError::setting("validation.episodes", got));
        }
        if self.episodes > 0 && self.every == 0 {
            let why = "must be ≥ 1 where validation.episodes is, got 0";
            return Err(TrainError::setting("validation.every", why));
        }
        Ok(())
    }

    /// Whether the head after update `i` of `updates` is scored.
    fn due(&self, i: u64, updates: u64) -> bool {
        self.episodes > 0 && (i.is_multiple_of(self.every) || i == updates)
    }

    fn seeds(&self) -> Vec<u64> {
        (0..self.episodes as u64)
            .map(|k| self.seed_base.wrapping_add(k))
            .collect()
    }
}

/// The best iterate validation has seen.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Best {
    /// Updates done when it was scored (0: the starting head).
    pub update: u64,
    pub validation: f64,
    pub theta: Vec<f64>,
}

/// One point of the learning curve (paper Figure 3).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CurvePoint {
    #[serde(flatten)]
    pub update: UpdateRecord,
    /// The objective near θ on this update's training episodes: the mean of SPSA's ±
    /// estimates, or the likelihood ratio's estimate at θ.
    pub objective: f64,
    /// The objective on the validation seeds after this update, where it was scored.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub validation: Option<f64>,
}

/// The resumable state of a run, written as JSON.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Checkpoint {
    pub parent_sha256: String,
    pub config: Stage2Config,
    pub state: SpsaState,
    pub curve: Vec<CurvePoint>,
    /// The starting head's validation score.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub start_validation: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub best: Option<Best>,
}

impl Checkpoint {
    /// The head to export: the best validated iterate, or the last one without validation.
    pub fn selected_theta(&self) -> &[f64] {
        self.best.as_ref().map_or(&self.state.theta, |b| &b.theta)
    }

    /// Records a validation score of the current head.
    fn validated(&mut self, value: f64) {
        if self.best.as_ref().is_none_or(|b| value > b.validation) {
            self.best = Some(Best {
                update: self.state.iteration,
                validation: value,
                theta: self.state.theta.clone(),
            });
        }
    }
}

/// Progress after each update.
#[derive(Clone, Debug)]
pub struct Progress<'a> {
    pub update: u64,
    pub updates: u64,
    pub point: &'a CurvePoint,
    pub resumed_from: u64,
}

/// The risk measure of episodes rolled out with candidate heads, in the run's training scenario.
pub(crate) struct HeadObjective<'a> {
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
            values.push(
                self.objective
                    .evaluate(&self.samples(mine))
                    .map_err(TrainError::Risk)?,
            );
        }
        Ok(values)
    }
}

impl ScoredRollout for HeadObjective<'_> {
    fn rollout(&self, theta: &[f64], seeds: &[u64]) -> Result<Batch, TrainError> {
        let head = self.head(theta);
        let jobs: Vec<EpisodeJob> = seeds
            .iter()
            .map(|&seed| EpisodeJob { head: 0, seed })
            .collect();
        let episodes = self
            .rollout
            .run_scored(std::slice::from_ref(&head), &jobs, self.cancel)?;
        Ok(Batch {
            episodes,
            full_progress_m: self.full_progress_m,
        })
    }
}

impl<'a> HeadObjective<'a> {
    pub(crate) fn new(policy: &'a Policy, cfg: &Stage2Config, cancel: &'a AtomicBool) -> Self {
        let mut scenario = policy.file.scenario().clone();
        scenario.peds = cfg.peds;
        Self {
            full_progress_m: scenario.full_progress_m(),
            rollout: Rollout {
                engine: policy.engine.as_ref(),
                scenario: Arc::new(scenario),
                mode: cfg.mode,
                max_envs: cfg.max_envs,
            },
            objective: cfg.objective,
            actions: policy.file.actions(),
            features: policy.file.features(),
            cancel,
        }
    }

    /// The head of parameters `theta`.
    pub(crate) fn head(&self, theta: &[f64]) -> Head {
        Head::from_theta(self.actions, self.features, theta)
    }

    /// The risk measures' view of episodes.
    fn samples(&self, outcomes: &[EpisodeOutcome]) -> Vec<Sample> {
        outcomes
            .iter()
            .map(|o| score::sample(o, self.full_progress_m))
            .collect()
    }

    /// The objective of `theta` on `seeds`.
    pub(crate) fn validation(&self, theta: &[f64], seeds: &[u64]) -> Result<f64, TrainError> {
        let probe = Probe {
            theta: theta.to_vec(),
            seeds: seeds.to_vec(),
        };
        Ok(self.evaluate(std::slice::from_ref(&probe))?[0])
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
    let mut run = open_run(policy, cfg, checkpoint)?;
    let resumed_from = run.state.iteration;
    let objective = HeadObjective::new(policy, cfg, cancel);
    let validation_seeds = cfg.validation.seeds();
    // Whatever fails keeps what was done: the state before the update in flight, and every
    // validation already scored (a missing one is scored on resume: it depends on θ alone).
    let stop = |run: &Checkpoint, e: TrainError| -> Result<Checkpoint, TrainError> {
        if let Some(p) = checkpoint {
            checkpoint::write(p, run)?;
        }
        Err(e)
    };
    loop {
        if let Err(e) = validate_pending(&mut run, cfg, &objective, &validation_seeds) {
            return stop(&run, e);
        }
        if run.state.iteration >= cfg.updates {
            break;
        }
        let record = match update(cfg, &mut run.state, &objective) {
            Ok(r) => r,
            Err(e) => return stop(&run, e),
        };
        run.curve.push(CurvePoint {
            objective: 0.5 * (record.f_plus + record.f_minus),
            update: record,
            validation: None,
        });
        if let Err(e) = validate_pending(&mut run, cfg, &objective, &validation_seeds) {
            return stop(&run, e);
        }
        let i = run.state.iteration;
        if let Some(p) = checkpoint
            && (i % cfg.checkpoint_every == 0 || i == cfg.updates)
        {
            checkpoint::write(p, &run)?;
        }
        if let Some(point) = run.curve.last() {
            on_update(&Progress {
                update: i,
                updates: cfg.updates,
                point,
                resumed_from,
            });
        }
    }
    Ok(run)
}

/// The run `checkpoint` holds for this policy and these settings, or a fresh one with its
/// initial head; a checkpoint of another policy or other settings is refused.
fn open_run(
    policy: &Policy,
    cfg: &Stage2Config,
    checkpoint: Option<&dyn CheckpointStore>,
) -> Result<Checkpoint, TrainError> {
    let stored: Option<Checkpoint> = checkpoint.map(checkpoint::read).transpose()?.flatten();
    if let Some(c) = stored {
        if c.parent_sha256 != policy.file.sha256() || !c.config.same_run(cfg) {
            return Err(TrainError::CheckpointMismatch(
                "the checkpoint belongs to another policy or other settings; remove it or choose another path",
            ));
        }
        return Ok(Checkpoint {
            config: cfg.clone(),
            ..c
        });
    }
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    rng.set_stream(1);
    let theta = initial_head(
        policy.head.theta(),
        policy.file.features(),
        cfg.init,
        &mut rng,
    );
    Ok(Checkpoint {
        parent_sha256: policy.file.sha256().to_string(),
        config: cfg.clone(),
        state: SpsaState::new(theta, cfg.bounds(), cfg.seed),
        curve: vec![],
        start_validation: None,
        best: None,
    })
}

/// One update by the run's optimiser.
fn update(
    cfg: &Stage2Config,
    state: &mut SpsaState,
    objective: &HeadObjective<'_>,
) -> Result<UpdateRecord, TrainError> {
    match cfg.optimizer {
        Optimizer::Spsa => spsa::update(&cfg.spsa, state, objective),
        Optimizer::LikelihoodRatio => score::update(
            &cfg.likelihood_ratio,
            &cfg.objective,
            (objective.actions, objective.features),
            state,
            objective,
        ),
    }
}

/// Scores the current head on the validation seeds if it is due and not scored yet.
fn validate_pending(
    run: &mut Checkpoint,
    cfg: &Stage2Config,
    objective: &HeadObjective<'_>,
    seeds: &[u64],
) -> Result<(), TrainError> {
    let i = run.state.iteration;
    if !cfg.validation.due(i, cfg.updates) {
        return Ok(());
    }
    let pending = match run.curve.last() {
        Some(last) => last.update.iteration == i && last.validation.is_none(),
        None => run.start_validation.is_none(),
    };
    if !pending {
        return Ok(());
    }
    let value = objective.validation(&run.state.theta, seeds)?;
    match run.curve.last_mut() {
        Some(last) => last.validation = Some(value),
        None => run.start_validation = Some(value),
    }
    run.validated(value);
    Ok(())
}

/// The retrained policy file: the parent with the optimised head and Stage 2 lineage.
pub fn export(policy: &Policy, run: &Checkpoint) -> Result<Vec<u8>, TrainError> {
    let head = Head::from_theta(
        policy.file.actions(),
        policy.file.features(),
        run.selected_theta(),
    );
    let (w, b) = head.rows();
    let lineage = Lineage {
        parent_sha256: Some(run.parent_sha256.clone()),
        objective: Some(run.config.objective),
        settings: Some(serde_json::to_value(&run.config).map_err(TrainError::Settings)?),
        stage: "stage2".into(),
    };
    Ok(policy.file.with_head(&w, &b, &lineage)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Worked by hand. SPSA's defaults, 100 updates, 256 validation episodes every 25: 100 ×
    /// (2 × 4 × 32) = 25,600 training episodes and 5 validations (start, 25, 50, 75, 100) of
    /// 256. Every 30 of 100 scores at the start, 30, 60, 90 and after the last: 5 again. The
    /// likelihood ratio at m = 128 without validation: 100 × 128.
    #[test]
    fn the_episode_budget_counts_updates_and_validations() {
        let mut cfg = Stage2Config {
            updates: 100,
            validation: ValidationConfig {
                every: 25,
                episodes: 256,
                ..ValidationConfig::default()
            },
            ..Stage2Config::default()
        };
        assert_eq!(cfg.episode_budget(), 25_600 + 5 * 256);
        cfg.validation.every = 30;
        assert_eq!(cfg.episode_budget(), 25_600 + 5 * 256);
        cfg.validation.episodes = 0;
        cfg.optimizer = Optimizer::LikelihoodRatio;
        cfg.likelihood_ratio.episodes = 128;
        assert_eq!(cfg.episode_budget(), 12_800);
    }
}
