//! `cptrl bench stage2`: the signal-to-noise of Stage 2's gradient estimators, and their cost,
//! side by side at one head ([`cptrl_learn::train::study`]).

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

use anyhow::{Context, Result, bail};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use cptrl_learn::train::score::Baseline;
use cptrl_learn::train::spsa::{HeadInit, initial_head};
use cptrl_learn::train::stage2::{Optimizer, Stage2Config};
use cptrl_learn::train::study::{Estimator, Study, gradient_study};
use cptrl_policy::{EngineKind, Policy};
use cptrl_risk::Objective;

#[derive(Debug, clap::Args)]
pub struct Stage2Bench {
    /// The Stage 1 policy (ONNX) whose trunk the heads sit on.
    #[arg(long)]
    policy: PathBuf,
    /// Comma-separated objectives (mean, cvar:ALPHA, cpt, exp:BETA).
    #[arg(long, default_value = "mean,cvar:0.25,cpt", value_delimiter = ',')]
    objectives: Vec<Objective>,
    /// The head studied: stage1 (the policy's own, where a warm start begins) or fan_in (a
    /// re-initialised one, where the paper's Stage 2 begins).
    #[arg(long, default_value = "stage1")]
    init: HeadInit,
    /// Comma-separated estimators: `spsa:M:m` or `lr:m`.
    #[arg(
        long,
        default_value = "spsa:4:32,lr:32,lr:128,lr:512",
        value_delimiter = ','
    )]
    estimators: Vec<String>,
    /// Independent estimates of each estimator.
    #[arg(long, default_value_t = 8)]
    estimates: usize,
    /// Episodes of the likelihood-ratio reference gradient (two halves on disjoint seeds).
    #[arg(long, default_value_t = 4096)]
    reference_episodes: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, env = "CPTRL_ENGINE", default_value = "auto")]
    engine: EngineKind,
}

fn parse_estimator(s: &str) -> Result<Estimator> {
    let parts: Vec<&str> = s.split(':').collect();
    let n = |i: usize| -> Result<usize> {
        parts[i]
            .parse()
            .with_context(|| format!("estimator {s:?}: {:?} is not a whole number", parts[i]))
    };
    Ok(match (parts[0], parts.len()) {
        ("spsa", 3) => Estimator {
            optimizer: Optimizer::Spsa,
            baseline: Baseline::None,
            perturbations: n(1)?,
            episodes: n(2)?,
        },
        (lr @ ("lr" | "lrv"), 2) => Estimator {
            optimizer: Optimizer::LikelihoodRatio,
            baseline: if lr == "lr" {
                Baseline::None
            } else {
                Baseline::Value
            },
            perturbations: 0,
            episodes: n(1)?,
        },
        _ => bail!("estimator {s:?}: expected spsa:M:m, lr:m or lrv:m"),
    })
}

pub(super) fn run(b: Stage2Bench) -> Result<()> {
    let estimators: Vec<Estimator> = b
        .estimators
        .iter()
        .map(|s| parse_estimator(s))
        .collect::<Result<_>>()?;
    if estimators
        .iter()
        .any(|e| e.episodes < 2 || (e.optimizer == Optimizer::Spsa && e.perturbations == 0))
    {
        bail!("every estimator needs m ≥ 2 episodes (and SPSA M ≥ 1 perturbations)");
    }
    let policy = Policy::load(&b.policy, b.engine)?;
    let mut rng = ChaCha8Rng::seed_from_u64(b.seed);
    let theta = initial_head(
        policy.head.theta(),
        policy.file.features(),
        b.init,
        &mut rng,
    );
    let study = Study {
        theta: &theta,
        objectives: &b.objectives,
        estimators: &estimators,
        estimates: b.estimates,
        reference_episodes: b.reference_episodes,
        seed: b.seed,
    };
    gradient_study(
        &policy,
        &Stage2Config::default(),
        &study,
        &AtomicBool::new(false),
        |row| {
            println!(
                "{}",
                serde_json::json!({ "init": b.init.name(), "row": row })
            )
        },
    )?;
    Ok(())
}
