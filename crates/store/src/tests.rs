//! The store against real databases, every test once per backend: a SQLite file, and a fresh
//! database on the PostgreSQL server named by `CPTRL_TEST_POSTGRES` (an admin URL such as
//! `postgres://postgres@127.0.0.1:5432/postgres`; without it the PostgreSQL cases are skipped,
//! unless `CPTRL_REQUIRE_POSTGRES` is set, as CI sets it). Two `Store`s opened on one database
//! are two connection pools, as two processes have.

use std::sync::Arc;
use std::time::{Duration, Instant};

use cptrl_sim::{EpisodeOutcome, Termination};

use super::*;

#[derive(Clone, Copy, Debug)]
enum Backend {
    Sqlite,
    Postgres,
}

/// A new, empty database of `backend` for the test `name`.
async fn fresh(backend: Backend, name: &str) -> Location {
    let unique = format!("cptrl_store_{name}_{}", std::process::id());
    match backend {
        Backend::Sqlite => {
            let dir = std::env::temp_dir().join(&unique);
            let _ = std::fs::remove_dir_all(&dir);
            std::fs::create_dir_all(&dir).unwrap();
            Location::Sqlite(dir.join("cptrl.db"))
        }
        Backend::Postgres => Location::Postgres(
            crate::testing::fresh_postgres(&format!("store_{name}"))
                .await
                .expect("checked by the caller"),
        ),
    }
}

/// Runs the test body once on SQLite and once on PostgreSQL (when a server is configured).
macro_rules! on_both_backends {
    ($(async fn $name:ident($backend:ident: Backend) $body:block)*) => {$(
        mod $name {
            use super::*;

            async fn case($backend: Backend) $body

            #[tokio::test(flavor = "multi_thread", worker_threads = 4)]
            async fn sqlite() {
                case(Backend::Sqlite).await
            }

            #[tokio::test(flavor = "multi_thread", worker_threads = 4)]
            async fn postgres() {
                if crate::testing::postgres_admin().is_none() {
                    eprintln!("skipped: CPTRL_TEST_POSTGRES names no PostgreSQL server");
                    return;
                }
                case(Backend::Postgres).await
            }
        }
    )*};
}

fn worker(name: &str) -> WorkerId {
    WorkerId::new(name).unwrap()
}

fn terms(lease_ms: u64, max_attempts: u32) -> LeaseTerms {
    LeaseTerms {
        duration: Duration::from_millis(lease_ms),
        max_attempts,
    }
}

async fn enqueue(store: &Store, n: usize) -> Vec<i64> {
    enqueue_at(store, &vec![Priority::Normal; n]).await
}

/// One job per entry of `priorities`, in order.
async fn enqueue_at(store: &Store, priorities: &[Priority]) -> Vec<i64> {
    let mut ids = vec![];
    for (k, &priority) in priorities.iter().enumerate() {
        let params = format!("{{\"k\":{k}}}");
        let job = NewJob {
            kind: "evaluate",
            params: &params,
            policy_id: None,
            idempotency_key: None,
            request_sha256: &params,
            priority,
        };
        ids.push(store.enqueue(&job).await.unwrap().0.id);
    }
    ids
}

fn episode(k: u64) -> EpisodeOutcome {
    EpisodeOutcome {
        seed: u64::MAX - k,
        peds: 10,
        steps: k as u32,
        time_s: 0.1 * k as f64,
        reward: -1.0 / (k as f64 + 3.0),
        progress_m: 1.0 + k as f64,
        velocity_mps: 0.5,
        outcome: [
            Termination::Goal,
            Termination::Collision,
            Termination::Timeout,
        ][k as usize % 3],
        success: k.is_multiple_of(3),
    }
}

/// A policy row for evaluations to point at (its bytes are never read here).
async fn policy(store: &Store) -> String {
    insert_policy_named(store, "test").await.0.id
}

/// Inserts the one test policy under `name`: the stored row, and whether it is new.
async fn insert_policy_named(store: &Store, name: &str) -> (PolicyRow, bool) {
    insert_policy_as(store, &"ab".repeat(32), name).await
}

async fn insert_policy_as(store: &Store, id: &str, name: &str) -> (PolicyRow, bool) {
    store
        .insert_policy(&NewPolicy {
            id,
            name,
            onnx: b"onnx",
            stage: "stage1",
            objective: None,
            parent_id: None,
            job_id: None,
            info: "{}",
        })
        .await
        .unwrap()
}

on_both_backends! {
async fn a_reference_is_an_id_an_alias_a_name_or_an_id_prefix_in_that_order(backend: Backend) {
    let db = fresh(backend, "resolve").await;
    let store = Store::connect(&db).await.unwrap();
    let first = policy(&store).await; // "abab…ab", named "test"
    let second = format!("abababab{}", "cd".repeat(28));
    let third = "ef".repeat(32);
    insert_policy_as(&store, &second, "twin").await;
    insert_policy_as(&store, &third, "twin").await;
    let one = |id: &str| Resolved::One(id.to_owned());
    assert_eq!(store.resolve("test").await.unwrap(), one(&first));
    assert_eq!(store.resolve("ababababcd").await.unwrap(), one(&second));
    assert_eq!(store.resolve(&third[..8]).await.unwrap(), one(&third));
    // Newest first, none chosen.
    let many = |by, ids: [&str; 2]| Resolved::Many { by, ids: ids.map(str::to_owned).to_vec() };
    assert_eq!(store.resolve("twin").await.unwrap(), many(Match::Name, [&third, &second]));
    assert_eq!(store.resolve("abababab").await.unwrap(), many(Match::Prefix, [&second, &first]));
    // Too short, not lowercase hex, or nothing of that name: no match at all.
    for nothing in ["abababa", "ABABABAB", "twins", "%", "ab%"] {
        assert_eq!(store.resolve(nothing).await.unwrap(), Resolved::None, "{nothing}");
    }
    // An alias is asked before a prefix, a whole id before everything.
    store.set_alias("abababab", &third).await.unwrap();
    assert_eq!(store.resolve("abababab").await.unwrap(), one(&third));
    store.set_alias("twin", &first).await.unwrap();
    assert_eq!(store.resolve("twin").await.unwrap(), one(&first));
    let twins = store
        .list_policies(&PolicyQuery {
            limit: 10,
            name: Some("twin".into()),
            ..Default::default()
        })
        .await
        .unwrap();
    let ids: Vec<&str> = twins.iter().map(|p| p.id.as_str()).collect();
    assert_eq!(ids, [second.as_str(), third.as_str()]);
}

async fn racing_workers_on_two_pools_claim_each_job_exactly_once(backend: Backend) {
    let db = fresh(backend, "race").await;
    let a = Store::connect(&db).await.unwrap();
    let b = Store::connect(&db).await.unwrap();
    let jobs = enqueue(&a, 40).await;
    let long = terms(60_000, 3);
    let mut tasks = vec![];
    for w in 0..8 {
        let store = if w % 2 == 0 { a.clone() } else { b.clone() };
        tasks.push(tokio::spawn(async move {
            let me = worker(&format!("w{w}"));
            let mut mine = vec![];
            while let Some(job) = store.claim(&me, &long).await.unwrap() {
                assert_eq!(job.lease_owner.as_deref(), Some(me.as_str()));
                mine.push(job.id);
            }
            mine
        }));
    }
    let mut claimed = vec![];
    for t in tasks {
        claimed.extend(t.await.unwrap());
    }
    claimed.sort();
    assert_eq!(claimed, jobs, "every job once, none twice");
    for id in jobs {
        let row = a.job(id).await.unwrap().unwrap();
        assert_eq!((row.status, row.attempts), (JobStatus::Running, 1));
    }
}

async fn workers_take_normal_jobs_before_background_ones_then_the_oldest(backend: Backend) {
    let db = fresh(backend, "priority").await;
    let store = Store::connect(&db).await.unwrap();
    let (low, normal) = (Priority::Background, Priority::Normal);
    let queued = enqueue_at(&store, &[low, normal, low, normal]).await;
    let row = store.job(queued[0]).await.unwrap().unwrap();
    assert_eq!(row.priority, low.value());
    let long = terms(60_000, 3);
    let mut order = vec![];
    while let Some(job) = store.claim(&worker("w"), &long).await.unwrap() {
        order.push(job.id);
    }
    assert_eq!(order, [queued[1], queued[3], queued[0], queued[2]]);
}

async fn a_held_lease_is_not_claimed_and_an_expired_one_is_taken_over(backend: Backend) {
    let db = fresh(backend, "takeover").await;
    let store = Store::connect(&db).await.unwrap();
    let id = enqueue(&store, 1).await[0];
    let short = terms(150, 3);
    let first = store.claim(&worker("a"), &short).await.unwrap().unwrap();
    assert_eq!(first.id, id);
    assert!(first.lease_until_ms.unwrap() - first.heartbeat_ms.unwrap() >= 150);
    assert_eq!(store.claim(&worker("b"), &short).await.unwrap(), None);
    // Renewing keeps it: 3 renewals over 300 ms, each inside the 150 ms lease.
    let a = Lease {
        job_id: id,
        owner: worker("a"),
    };
    for _ in 0..3 {
        tokio::time::sleep(Duration::from_millis(100)).await;
        assert!(!store.renew(&a, &short).await.unwrap());
        assert_eq!(store.claim(&worker("b"), &short).await.unwrap(), None);
    }
    tokio::time::sleep(Duration::from_millis(200)).await;
    let second = store.claim(&worker("b"), &short).await.unwrap().unwrap();
    assert_eq!(
        (second.id, second.attempts, second.lease_owner.as_deref()),
        (id, 2, Some("b"))
    );
}

async fn a_worker_that_lost_its_lease_is_refused_every_write(backend: Backend) {
    let db = fresh(backend, "fence").await;
    let store = Store::connect(&db).await.unwrap();
    let policy = policy(&store).await;
    let id = enqueue(&store, 1).await[0];
    let short = terms(50, 3);
    store.claim(&worker("a"), &short).await.unwrap().unwrap();
    let a = Lease {
        job_id: id,
        owner: worker("a"),
    };
    let evaluation = store
        .evaluation_for_job(id, &policy, "{}", 4)
        .await
        .unwrap();
    store
        .append_episodes(&a, evaluation.id, 0, &[episode(0)])
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(120)).await;
    store.claim(&worker("b"), &terms(60_000, 3)).await.unwrap();
    let b = Lease {
        job_id: id,
        owner: worker("b"),
    };

    let lost = |r: Result<()>| matches!(r, Err(StoreError::LeaseLost { job_id }) if job_id == id);
    assert!(lost(store.renew(&a, &short).await.map(drop)));
    assert!(lost(store.set_progress(&a, 0.9, "{}").await.map(drop)));
    assert!(lost(
        store
            .append_episodes(&a, evaluation.id, 1, &[episode(1)])
            .await
    ));
    assert!(lost(store.complete_evaluation(&a, evaluation.id).await));
    assert!(lost(
        store
            .finish_job(&a, JobStatus::Succeeded, Some("{}"), None)
            .await
            .map(drop)
    ));
    assert!(lost(store.release(&a).await.map(drop)));
    assert!(lost(store.put_artefact(&a, "stage2", b"a's").await));
    assert!(lost(
        store
            .insert_evaluations(Some(&a), &[(&policy, "{}", &[episode(2)][..])])
            .await
            .map(drop)
    ));
    // Nothing of a's late writes landed; b carries on from a's committed chunk.
    assert_eq!(
        store.episodes(evaluation.id).await.unwrap(),
        vec![episode(0)]
    );
    assert_eq!(store.job(id).await.unwrap().unwrap().progress, 0.0);
    assert_eq!(store.artefact(id, "stage2").await.unwrap(), None);
    store.put_artefact(&b, "stage2", b"first").await.unwrap();
    store.put_artefact(&b, "stage2", b"b's").await.unwrap();
    assert_eq!(
        store.artefact(id, "stage2").await.unwrap().as_deref(),
        Some(&b"b's"[..])
    );
    store
        .append_episodes(&b, evaluation.id, 1, &[episode(1), episode(2), episode(3)])
        .await
        .unwrap();
    store.complete_evaluation(&b, evaluation.id).await.unwrap();
    let done = store
        .finish_job(&b, JobStatus::Succeeded, Some("{}"), None)
        .await
        .unwrap();
    assert_eq!(
        (done.status, done.progress, done.lease_owner.as_deref()),
        (JobStatus::Succeeded, 1.0, Some("b"))
    );
    // A finished job keeps no checkpoint: nothing will resume it.
    assert_eq!(store.artefact(id, "stage2").await.unwrap(), None);
    assert_eq!(
        store.episodes(evaluation.id).await.unwrap(),
        (0..4).map(episode).collect::<Vec<_>>()
    );
}

async fn a_job_whose_workers_keep_vanishing_fails_after_its_last_attempt(backend: Backend) {
    let db = fresh(backend, "attempts").await;
    let store = Store::connect(&db).await.unwrap();
    let id = enqueue(&store, 1).await[0];
    let t = terms(30, 2);
    for w in ["a", "b"] {
        assert_eq!(store.claim(&worker(w), &t).await.unwrap().unwrap().id, id);
        tokio::time::sleep(Duration::from_millis(60)).await;
    }
    assert_eq!(store.claim(&worker("c"), &t).await.unwrap(), None);
    let reaped = store.reap_expired(&t).await.unwrap();
    assert_eq!(reaped.len(), 1);
    assert_eq!(reaped[0].status, JobStatus::Failed);
    assert_eq!(
        reaped[0].error.as_deref(),
        Some("gave up after 2 attempts: each worker stopped renewing its lease")
    );
    assert!(store.reap_expired(&t).await.unwrap().is_empty());
}

async fn a_retry_waits_its_backoff_and_neither_it_nor_a_release_costs_an_attempt(backend: Backend) {
    let db = fresh(backend, "retry").await;
    let store = Store::connect(&db).await.unwrap();
    let id = enqueue(&store, 1).await[0];
    let t = terms(60_000, 2);
    let a = Lease {
        job_id: id,
        owner: worker("a"),
    };
    store.claim(&a.owner, &t).await.unwrap().unwrap();
    let released = store.release(&a).await.unwrap();
    assert_eq!((released.status, released.attempts), (JobStatus::Queued, 0));

    // Infrastructure failures, more of them than the job has attempts: each waits its backoff
    // and spends nothing.
    for round in 0..3 {
        let claimed = store.claim(&a.owner, &t).await.unwrap().unwrap();
        assert_eq!(claimed.attempts, 1, "round {round}");
        let queued = store
            .retry_later(&a, Duration::from_millis(300), "database busy")
            .await
            .unwrap();
        assert_eq!((queued.status, queued.attempts), (JobStatus::Queued, 0));
        assert_eq!(queued.last_error.as_deref(), Some("database busy"));
        assert_eq!(store.claim(&worker("b"), &t).await.unwrap(), None);
        tokio::time::sleep(Duration::from_millis(350)).await;
    }
    assert_eq!(store.claim(&a.owner, &t).await.unwrap().unwrap().attempts, 1);
}

async fn a_takeover_of_a_job_that_progressed_spends_no_attempt(backend: Backend) {
    let db = fresh(backend, "progressed").await;
    let store = Store::connect(&db).await.unwrap();
    let id = enqueue(&store, 1).await[0];
    let t = terms(30, 2);
    let lease = |w: &str| Lease {
        job_id: id,
        owner: worker(w),
    };
    // Each worker commits a little more, then vanishes: three takeovers on two attempts.
    for (k, w) in ["a", "b", "c", "d"].into_iter().enumerate() {
        let claimed = store.claim(&worker(w), &t).await.unwrap().unwrap();
        assert_eq!(claimed.attempts, 1, "worker {w}");
        store
            .set_progress(&lease(w), 0.2 * (k + 1) as f64, "{}")
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(60)).await;
        assert!(store.reap_expired(&t).await.unwrap().is_empty());
    }
    // Then two that commit nothing: the second of them is the last attempt, and then it fails.
    for w in ["e", "f"] {
        store.claim(&worker(w), &t).await.unwrap().unwrap();
        tokio::time::sleep(Duration::from_millis(60)).await;
    }
    assert_eq!(store.claim(&worker("g"), &t).await.unwrap(), None);
    let reaped = store.reap_expired(&t).await.unwrap();
    assert_eq!(reaped.len(), 1);
    assert_eq!((reaped[0].status, reaped[0].attempts), (JobStatus::Failed, 2));
}

async fn a_retried_job_keeps_its_checkpoints_and_gets_a_fresh_budget(backend: Backend) {
    let db = fresh(backend, "retry_job").await;
    let store = Store::connect(&db).await.unwrap();
    let ids = enqueue(&store, 2).await;
    let t = terms(60_000, 2);
    let lease = |id: i64| Lease {
        job_id: id,
        owner: worker("a"),
    };
    // One fails with a checkpoint written; retried, it is queued as new, checkpoint kept.
    store.claim(&worker("a"), &t).await.unwrap().unwrap();
    store.put_artefact(&lease(ids[0]), "stage2", b"state").await.unwrap();
    let failed = store
        .finish_job(&lease(ids[0]), JobStatus::Failed, None, Some("diverged"))
        .await
        .unwrap();
    assert_eq!(failed.status, JobStatus::Failed);
    let retried = store.retry_job(ids[0]).await.unwrap();
    assert_eq!(
        (retried.status, retried.attempts, retried.error, retried.finished_ms),
        (JobStatus::Queued, 0, None, None)
    );
    let again = store.claim(&worker("a"), &t).await.unwrap().unwrap();
    assert_eq!((again.id, again.attempts), (ids[0], 1));
    let checkpoint = store.artefact(ids[0], "stage2").await.unwrap();
    assert_eq!(checkpoint.as_deref(), Some(&b"state"[..]));
    // Running and succeeded jobs are not retried; success drops the checkpoint.
    assert!(matches!(store.retry_job(ids[0]).await, Err(StoreError::Conflict(_))));
    store
        .finish_job(&lease(ids[0]), JobStatus::Succeeded, Some("{}"), None)
        .await
        .unwrap();
    assert_eq!(store.artefact(ids[0], "stage2").await.unwrap(), None);
    assert!(matches!(store.retry_job(ids[0]).await, Err(StoreError::Conflict(_))));
    // A job cancelled while queued is retried without its cancellation.
    store.request_cancel(ids[1]).await.unwrap();
    let retried = store.retry_job(ids[1]).await.unwrap();
    assert_eq!(retried.status, JobStatus::Queued);
    assert!(!retried.cancel_requested);
    assert_eq!(store.claim(&worker("b"), &t).await.unwrap().unwrap().id, ids[1]);
    assert!(matches!(store.retry_job(1 << 40).await, Err(StoreError::NotFound(_))));
}

async fn episodes_round_trip_through_multi_row_inserts(backend: Backend) {
    let db = fresh(backend, "bulk").await;
    let store = Arc::new(Store::connect(&db).await.unwrap());
    let policy = policy(&store).await;
    // 1,300 crosses two statement boundaries (512 rows each); seeds near u64::MAX keep their
    // top bit through SQL's i64.
    let episodes: Vec<EpisodeOutcome> = (0..1300).map(episode).collect();
    let ids = store
        .insert_evaluations(None, &[(&policy, "{}", &episodes), (&policy, "{}", &[])])
        .await
        .unwrap();
    assert_eq!(store.episodes(ids[0]).await.unwrap(), episodes);
    assert!(store.episodes(ids[1]).await.unwrap().is_empty());
    let row = store.evaluation(ids[0]).await.unwrap().unwrap();
    assert_eq!((row.episodes_done, row.complete), (1300, true));
    // Evaluations are deleted with their policy only when the deletion says so.
    match store.delete_policy(&policy, Cascade::None).await {
        Err(StoreError::Conflict(m)) => assert!(m.contains("2 evaluation(s) of 1300 episodes"), "{m}"),
        other => panic!("{other:?}"),
    }
    assert_eq!(store.episodes(ids[0]).await.unwrap().len(), 1300);
    store.delete_policy(&policy, Cascade::Evaluations).await.unwrap();
    assert_eq!(store.evaluation(ids[0]).await.unwrap(), None);
    assert!(store.episodes(ids[0]).await.unwrap().is_empty());
}

async fn the_change_feed_records_state_and_progress_but_not_renewals(backend: Backend) {
    let db = fresh(backend, "changes").await;
    let store = Store::connect(&db).await.unwrap();
    let start = store.latest_change().await.unwrap();
    let policy = policy(&store).await;
    let id = enqueue(&store, 1).await[0];
    let t = terms(60_000, 3);
    store.claim(&worker("a"), &t).await.unwrap().unwrap();
    let a = Lease {
        job_id: id,
        owner: worker("a"),
    };
    store.renew(&a, &t).await.unwrap();
    store.set_progress(&a, 0.5, "{}").await.unwrap();
    store.set_alias("prod", &policy).await.unwrap();
    store.delete_alias("prod").await.unwrap();
    store.delete_policy(&policy, Cascade::None).await.unwrap();
    let kinds: Vec<ChangeKind> = store
        .changes_since(start, 100)
        .await
        .unwrap()
        .into_iter()
        .map(|c| c.kind)
        .collect();
    assert_eq!(
        kinds,
        vec![
            ChangeKind::Job(id), // queued
            ChangeKind::Job(id), // claimed: running
            ChangeKind::Job(id), // progress (the renewal before it is not a change)
            ChangeKind::Alias("prod".into()),
            ChangeKind::Alias("prod".into()),
            ChangeKind::PolicyDeleted(policy),
        ]
    );
    let all = store.changes_since(start, 100).await.unwrap();
    assert!(all.windows(2).all(|w| w[0].rev < w[1].rev));
    assert_eq!(store.changes_since(all[2].rev, 2).await.unwrap(), all[3..5]);
    assert_eq!(
        store
            .prune_changes(Duration::from_secs(3600))
            .await
            .unwrap(),
        0
    );
    tokio::time::sleep(Duration::from_millis(20)).await;
    assert_eq!(
        store.prune_changes(Duration::from_millis(1)).await.unwrap(),
        all.len() as u64
    );
}

async fn policies_aliases_and_idempotency_keys_behave_alike(backend: Backend) {
    let db = fresh(backend, "policies").await;
    let store = Store::connect(&db).await.unwrap();
    let id = policy(&store).await;
    let (again, new) = insert_policy_named(&store, "renamed").await;
    assert_eq!((again.name.as_str(), new), ("test", false));
    assert_eq!(store.policy_onnx(&id).await.unwrap().as_deref(), Some(&b"onnx"[..]));
    let listed = store
        .list_policies(&PolicyQuery {
            after: 0,
            limit: 10,
            parent_id: Some("nobody".into()),
            ..Default::default()
        })
        .await
        .unwrap();
    assert!(listed.is_empty());
    // Byte order, as SQLite sorts: upper case before lower.
    for name in ["b", "B", "a"] {
        store.set_alias(name, &id).await.unwrap();
    }
    let names: Vec<String> = store.aliases().await.unwrap().into_iter().map(|a| a.name).collect();
    assert_eq!(names, ["B", "a", "b"]);
    assert_eq!(store.resolve("a").await.unwrap(), Resolved::One(id.clone()));
    assert_eq!(store.resolve(&id).await.unwrap(), Resolved::One(id.clone()));
    assert!(matches!(store.delete_policy(&id, Cascade::Evaluations).await, Err(StoreError::Conflict(_))));
    for name in ["a", "b", "B"] {
        assert!(store.delete_alias(name).await.unwrap());
    }
    assert!(!store.delete_alias("a").await.unwrap());

    let job = |params: &'static str| NewJob {
        kind: "evaluate",
        params,
        policy_id: Some(&id),
        idempotency_key: Some("k1"),
        request_sha256: params,
        priority: Priority::Normal,
    };
    let (first, created) = store.enqueue(&job("{\"a\":1}")).await.unwrap();
    let (same, created_again) = store.enqueue(&job("{\"a\":1}")).await.unwrap();
    assert_eq!((created, created_again, same.id), (true, false, first.id));
    assert!(matches!(
        store.enqueue(&job("{\"a\":2}")).await,
        Err(StoreError::KeyReused { .. })
    ));
    let cancelled = store.request_cancel(first.id).await.unwrap();
    assert_eq!((cancelled.status, cancelled.cancel_requested), (JobStatus::Cancelled, true));
    assert_eq!(store.count_jobs(JobStatus::Cancelled).await.unwrap(), 1);
    let page = store.list_jobs(0, 10, Some(JobStatus::Cancelled)).await.unwrap();
    assert_eq!(page.iter().map(|j| j.id).collect::<Vec<_>>(), [first.id]);
    assert!(store.list_jobs(first.id, 10, None).await.unwrap().is_empty());
    store.delete_policy(&id, Cascade::None).await.unwrap();
    assert_eq!(store.policy(&id).await.unwrap(), None);
    assert!(matches!(store.delete_policy(&id, Cascade::None).await, Err(StoreError::NotFound(_))));
}

async fn a_change_made_by_another_pool_wakes_the_feed(backend: Backend) {
    let db = fresh(backend, "signal").await;
    let (follower, writer) = (
        Store::connect(&db).await.unwrap(),
        Store::connect(&db).await.unwrap(),
    );
    let mut signal = follower.change_signal().await.unwrap();
    let start = follower.latest_change().await.unwrap();
    let id = enqueue(&writer, 1).await[0];
    let began = Instant::now();
    // PostgreSQL announces the change (the wait ends long before its 30 s bound); SQLite has
    // no announcements, and the feed finds the change on its next read after a short wait.
    let bound = match backend {
        Backend::Postgres => Duration::from_secs(30),
        Backend::Sqlite => Duration::from_millis(50),
    };
    signal.wait(bound).await;
    assert_eq!(signal.is_notified(), matches!(backend, Backend::Postgres));
    if signal.is_notified() {
        assert!(began.elapsed() < Duration::from_secs(10), "{:?}", began.elapsed());
    }
    let seen = follower.changes_since(start, 10).await.unwrap();
    assert_eq!(seen.first().map(|c| c.kind.clone()), Some(ChangeKind::Job(id)));
}
}
