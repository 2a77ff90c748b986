//! `cptrl bench store`: how many episodes a second the store accepts from N concurrent writers,
//! each committing evaluation chunks exactly as a worker does — claim a chunk under its lease,
//! then store its episodes and mark it done in one fenced transaction — against SQLite or
//! PostgreSQL. The simulation is left out, so the figure is the database's ceiling: divided by
//! what one worker machine rolls out, it is the fleet the store can feed.

use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use serde_json::json;

use cptrl_sim::{EpisodeOutcome, Termination};
use cptrl_store::{
    JobStatus, Lease, LeaseTerms, Location, NewJob, NewPolicy, Priority, Store, WorkerId,
};

pub struct StoreBench<'a> {
    pub db: &'a Location,
    pub writers: &'a [usize],
    pub seconds: f64,
    pub chunk_episodes: usize,
}

/// Chunks planned per round: more than the fastest store commits in the round's time.
const CHUNKS_PER_ROUND: i64 = 40_000;

pub fn run(b: StoreBench<'_>) -> Result<()> {
    let rt = tokio::runtime::Runtime::new()?;
    rt.block_on(async {
        let store = Store::connect(b.db).await.context("opening the database")?;
        let policy = bench_policy(&store).await?;
        for &writers in b.writers {
            let line = round(&store, &policy, writers, &b).await?;
            println!("{line}");
        }
        Ok(())
    })
}

/// A policy row for the benchmark's evaluations to belong to (its bytes are not a model).
async fn bench_policy(store: &Store) -> Result<String> {
    let id = "bench-store-0000000000000000000000000000000000000000000000000000000".to_owned();
    store
        .insert_policy(&NewPolicy {
            id: &id,
            name: "bench-store",
            onnx: b"not a model",
            stage: "bench",
            objective: None,
            parent_id: None,
            job_id: None,
            info: "{}",
        })
        .await?;
    Ok(id)
}

/// One round: a job and its evaluation planned into chunks, then `writers` tasks claiming and
/// committing chunks until the time is up.
async fn round(
    store: &Store,
    policy: &str,
    writers: usize,
    b: &StoreBench<'_>,
) -> Result<serde_json::Value> {
    let terms = LeaseTerms {
        duration: Duration::from_secs(600),
        max_attempts: 1,
    };
    let owner = WorkerId::new(format!("bench/{writers}")).map_err(anyhow::Error::msg)?;
    let params = format!("{{\"bench_writers\":{writers}}}");
    let (job, _) = store
        .enqueue(&NewJob {
            kind: "evaluate",
            params: &params,
            policy_id: Some(policy),
            idempotency_key: None,
            request_sha256: "bench",
            priority: Priority::Background,
        })
        .await?;
    let claimed = store
        .claim(&owner, &terms)
        .await?
        .context("claiming the bench job")?;
    anyhow::ensure!(
        claimed.id == job.id,
        "another job was queued on this database"
    );
    let lease = Lease {
        job_id: job.id,
        owner,
    };
    let chunk = b.chunk_episodes.max(1) as i64;
    let total = chunk * CHUNKS_PER_ROUND;
    let evaluation = store
        .evaluation_for_job(job.id, policy, "{}", total)
        .await?;
    store
        .plan_chunks(&lease, evaluation.id, 0, total, chunk)
        .await?;
    let deadline = Instant::now() + Duration::from_secs_f64(b.seconds);
    let started = Instant::now();
    let tasks: Vec<_> = (0..writers)
        .map(|w| {
            let store = store.clone();
            tokio::spawn(
                async move { write_chunks(store, w, evaluation.id, deadline, terms).await },
            )
        })
        .collect();
    let mut episodes = 0usize;
    let mut chunks = 0usize;
    for t in tasks {
        let (e, c) = t.await??;
        episodes += e;
        chunks += c;
    }
    let elapsed_s = started.elapsed().as_secs_f64();
    store
        .finish_job(&lease, JobStatus::Cancelled, None, Some("bench"))
        .await?;
    Ok(json!({
        "writers": writers,
        "chunk_episodes": chunk,
        "episodes_per_s": episodes as f64 / elapsed_s,
        "chunks_per_s": chunks as f64 / elapsed_s,
        "seconds": elapsed_s,
    }))
}

/// One writer: claims and commits chunks until `deadline`; returns the episodes and chunks.
async fn write_chunks(
    store: Store,
    w: usize,
    evaluation: i64,
    deadline: Instant,
    terms: LeaseTerms,
) -> Result<(usize, usize)> {
    let me = WorkerId::new(format!("bench-writer/{w}")).map_err(anyhow::Error::msg)?;
    let (mut episodes, mut chunks) = (0, 0);
    while Instant::now() < deadline {
        let Some(claim) = store.claim_chunk(&me, &terms, Some(evaluation)).await? else {
            break;
        };
        let outcomes: Vec<EpisodeOutcome> = (0..claim.episodes)
            .map(|k| synthetic(claim.lease.first_idx + k))
            .collect();
        store.commit_chunk(&claim.lease, &outcomes).await?;
        episodes += outcomes.len();
        chunks += 1;
    }
    Ok((episodes, chunks))
}

/// An episode row of realistic width.
fn synthetic(idx: i64) -> EpisodeOutcome {
    let k = idx as f64;
    EpisodeOutcome {
        seed: idx as u64,
        peds: 10,
        steps: 120,
        time_s: 12.0 + k * 1e-6,
        reward: 0.5 - k * 1e-7,
        progress_m: 8.0,
        velocity_mps: 0.7,
        outcome: Termination::Goal,
        success: true,
    }
}
