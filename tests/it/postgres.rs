//! The service on PostgreSQL: API replicas and worker processes on one server database, as on
//! several machines. Each test makes a fresh database on the server named by
//! `CPTRL_TEST_POSTGRES` (an admin URL); without one the tests are skipped, unless
//! `CPTRL_REQUIRE_POSTGRES` is set (CI sets both). The truth for every stored episode is the
//! same job run by one server on a SQLite file.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use serde_json::Value;

use crate::roles::{
    LONG_JOB_EPISODES, Proc, a_policy_deleted_through_one_replica_stops_being_served_by_another,
    episodes, evaluation, kill, policy, sse_data, wait_for, wait_mid_run, worker_pid,
};
use crate::serve::{post_json, serve_process, serve_process_with, worker_process_with};
use crate::service::{request, scratch};

/// A new, empty database on the test server, or `None` when no server is configured.
pub fn fresh_postgres(name: &str) -> Option<String> {
    let url = tokio::runtime::Runtime::new()
        .unwrap()
        .block_on(cptrl::store::testing::fresh_postgres(&format!("it_{name}")));
    if url.is_none() {
        eprintln!("skipped: CPTRL_TEST_POSTGRES names no PostgreSQL server");
    }
    url
}

/// What one server on a SQLite file stores for each of `specs`, run one after another: each
/// job's episodes and its result.
pub fn reference(specs: &[&Value]) -> Vec<(Value, Value)> {
    let dir = scratch("pg-reference");
    let (server, addr) = serve_process(&dir);
    let server = Proc(server);
    let out = specs
        .iter()
        .map(|spec| {
            let id = post_json(addr, "/v1/jobs", spec)["id"].as_i64().unwrap();
            let job = wait_for(addr, id, "the reference run", |j| {
                j["status"] == "succeeded"
            });
            (episodes(addr, id), job["result"].clone())
        })
        .collect();
    kill(server);
    out
}

/// Runs `program args` and asserts it succeeded.
pub fn run(program: &str, args: &[&str]) {
    let status = Command::new(program)
        .args(args)
        .stdout(Stdio::null())
        .status()
        .unwrap_or_else(|e| panic!("{program}: {e}"));
    assert!(status.success(), "{program} {args:?}: {status}");
}

/// The newest PostgreSQL installed from Debian's packages: its `bin` folder, if there is one.
pub fn postgres_bin() -> Option<PathBuf> {
    let mut dirs: Vec<PathBuf> = std::fs::read_dir("/usr/lib/postgresql")
        .ok()?
        .filter_map(|e| Some(e.ok()?.path().join("bin")))
        .filter(|p| p.join("postgres").exists())
        .collect();
    dirs.sort();
    dirs.pop()
}

/// A new database cluster in `dir/pgdata` with trust authentication, owned by `postgres` (the
/// server refuses to run as root): its data folder.
pub fn init_cluster(bin: &Path, dir: &Path) -> PathBuf {
    let data = dir.join("pgdata");
    std::fs::create_dir_all(dir).unwrap();
    run("chown", &["postgres", dir.to_str().unwrap()]);
    run(
        "runuser",
        &[
            "-u",
            "postgres",
            "--",
            bin.join("initdb").to_str().unwrap(),
            "-D",
            data.to_str().unwrap(),
            "-A",
            "trust",
            "-U",
            "postgres",
        ],
    );
    data
}

#[test]
fn replicas_and_workers_on_postgres_share_jobs_take_over_a_killed_worker_and_follow_changes() {
    let Some(db) = fresh_postgres("replicas") else {
        return;
    };
    let dir = scratch("pg-replicas");
    let on_db = ["--db", db.as_str()];
    let (a, addr_a) = serve_process_with(&dir, &[&["--workers", "0"][..], &on_db].concat());
    let a = Proc(a);
    let (b, addr_b) = serve_process_with(&dir, &[&["--workers", "0"][..], &on_db].concat());
    let b = Proc(b);
    let first = Proc(worker_process_with(&dir, &on_db).0);

    // Queued through a, run by the worker, followed to its end through b's event stream.
    let spec = evaluation(&policy(addr_a), LONG_JOB_EPISODES);
    let id = post_json(addr_a, "/v1/jobs", &spec)["id"].as_i64().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(request(addr_b, "GET", &format!("/v1/jobs/{id}/events"), &[], b"").text());
    });
    // Killed (SIGKILL) with part of the evaluation committed: a second worker takes the job
    // over once the lease runs out on the server's clock, and finishes it.
    let running = wait_mid_run(addr_b, id, 0.25);
    assert_eq!(worker_pid(&running), first.id());
    kill(first);
    let second = Proc(worker_process_with(&dir, &on_db).0);
    let done = wait_for(addr_b, id, "taken over", |j| j["status"] == "succeeded");
    assert_eq!(worker_pid(&done), second.id(), "{done}");
    // The killed worker had committed work: its takeover spends no attempt.
    assert_eq!(done["attempts"], 1, "{done}");
    let body = rx
        .recv_timeout(Duration::from_secs(120))
        .expect("b's stream ends when the job does");
    let events = sse_data(&body);
    assert_eq!(events.last().unwrap()["status"], "succeeded", "{body}");
    assert!(events.iter().any(|e| e["status"] == "running"), "{body}");
    // Nothing lost, nothing twice: the episodes one SQLite server stores, bit for bit.
    assert_eq!(episodes(addr_a, id), reference(&[&spec])[0].0);

    // A policy acted on through b and deleted through a: b stops serving it (the deletion is
    // announced to b's feed by NOTIFY).
    a_policy_deleted_through_one_replica_stops_being_served_by_another(addr_a, addr_b);
    drop((second, a, b));
}
