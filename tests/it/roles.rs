//! Many processes on one database: `serve` replicas (with or without workers) and `cptrl worker`
//! processes share one job queue through leases, and a killed process's job is taken over by
//! another without losing or duplicating an episode.

use std::net::SocketAddr;
use std::process::Child;
use std::time::{Duration, Instant};

use serde_json::{Value, json};

use cptrl::policy::build::HeadStyle;

use crate::fixtures::{Naming, tiny_model};
use crate::serve::{
    job, post_json, serve_process, serve_process_with, worker_process, worker_process_logged,
    worker_process_with,
};
use crate::service::{TOKEN, request, scratch};

pub(crate) fn policy(addr: SocketAddr) -> Value {
    request(addr, "GET", "/v1/policies", &[], b"").json()["items"][0]["id"].clone()
}

pub(crate) fn evaluation(policy: &Value, episodes: u32) -> Value {
    json!({ "kind": "evaluate", "policy": policy,
        "evaluation": { "episodes": episodes, "seed_base": 4000, "max_envs": 8 } })
}

pub(crate) fn wait_for(
    addr: SocketAddr,
    id: i64,
    what: &str,
    done: impl Fn(&Value) -> bool,
) -> Value {
    let t = Instant::now();
    loop {
        let j = job(addr, id);
        if done(&j) {
            return j;
        }
        assert!(t.elapsed() < Duration::from_secs(300), "{what}: {j}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Waits until job `id` is still running with at least `fraction` of it committed. The
/// status matters: progress is reported every half second, so a short job's first report
/// that passes `fraction` can already be its last, with the job over.
pub(crate) fn wait_mid_run(addr: SocketAddr, id: i64, fraction: f64) -> Value {
    wait_for(addr, id, "running, partly committed", |j| {
        assert_ne!(
            j["status"], "succeeded",
            "the job ended before it was seen mid-run: {j}"
        );
        j["status"] == "running"
            && j["progress"].as_f64().unwrap() >= fraction
            && j["worker"].is_string()
    })
}

/// Episodes in a job that must still be running when a test acts on it mid-run: several
/// seconds of work on a fast 2-core machine.
pub(crate) const LONG_JOB_EPISODES: u32 = 1200;

pub(crate) fn episodes(addr: SocketAddr, job_id: i64) -> Value {
    let e = job(addr, job_id)["result"]["evaluation"].as_i64().unwrap();
    request(
        addr,
        "GET",
        &format!("/v1/evaluations/{e}/episodes"),
        &[],
        b"",
    )
    .json()
}

/// The process id in a lease's worker name, `host:pid:start/slot`.
pub(crate) fn worker_pid(j: &Value) -> u32 {
    j["worker"]
        .as_str()
        .unwrap()
        .split(':')
        .nth(1)
        .unwrap()
        .parse()
        .unwrap()
}

/// A child process killed (SIGKILL) when dropped, so a failing test leaves none behind.
pub(crate) struct Proc(pub(crate) Child);

impl Proc {
    pub(crate) fn id(&self) -> u32 {
        self.0.id()
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

pub(crate) fn kill(p: Proc) {
    drop(p)
}

#[test]
fn an_api_only_server_queues_jobs_that_a_worker_process_runs() {
    let dir = scratch("roles-worker");
    let (api, addr) = serve_process_with(&dir, &["--workers", "0"]);
    let api = Proc(api);
    let spec = evaluation(&policy(addr), 48);
    let id = post_json(addr, "/v1/jobs", &spec)["id"].as_i64().unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    assert_eq!(job(addr, id)["status"], "queued", "no worker, no run");

    let worker = Proc(worker_process(&dir));
    let done = wait_for(addr, id, "the worker runs it", |j| {
        j["status"] == "succeeded"
    });
    assert_eq!(worker_pid(&done), worker.id());
    assert_eq!(done["attempts"], 1);
    assert_eq!(episodes(addr, id).as_array().unwrap().len(), 48);
    kill(worker);
    kill(api);
}

/// A cancel sent to an API-only replica stops the job a worker process runs through the change
/// feed, not at the worker's next lease renewal (a third of a 90 s lease: after the job would
/// have finished on its own).
#[test]
fn a_cancel_sent_to_one_process_stops_a_job_running_in_another() {
    let dir = scratch("roles-cancel");
    let (api, addr) = serve_process_with(&dir, &["--workers", "0"]);
    let api = Proc(api);
    let worker = Proc(worker_process_with(&dir, &["--lease-s", "90"]).0);
    let spec = evaluation(&policy(addr), LONG_JOB_EPISODES);
    let id = post_json(addr, "/v1/jobs", &spec)["id"].as_i64().unwrap();
    wait_mid_run(addr, id, 0.1);
    let sent = Instant::now();
    post_json(addr, &format!("/v1/jobs/{id}/cancel"), &json!({}));
    let ended = wait_for(addr, id, "ended", |j| {
        j["status"] != "running" && j["status"] != "queued"
    });
    eprintln!("cancelled across processes in {:?}", sent.elapsed());
    assert_eq!(ended["status"], "cancelled", "{ended}");
    assert!(ended["progress"].as_f64().unwrap() < 1.0, "{ended}");
    kill(worker);
    kill(api);
}

#[test]
fn two_servers_on_one_file_run_each_job_once_and_take_over_a_killed_ones_job() {
    let dir = scratch("roles-two");
    let (a, addr_a) = serve_process(&dir);
    let a = Proc(a);
    // The second imports the same shipped models: the same bytes are stored once.
    let (b, addr_b) = serve_process(&dir);
    let b = Proc(b);
    let policies = request(addr_b, "GET", "/v1/policies", &[], b"").json();
    assert_eq!(policies["items"].as_array().unwrap().len(), 1);

    // A few small jobs submitted through both: each runs exactly once, on either server.
    let small: Vec<i64> = (0..4)
        .map(|k| {
            let addr = if k % 2 == 0 { addr_a } else { addr_b };
            post_json(addr, "/v1/jobs", &evaluation(&policy(addr), 16 + k))["id"]
                .as_i64()
                .unwrap()
        })
        .collect();
    for &id in &small {
        let j = wait_for(addr_a, id, "small job", |j| j["status"] == "succeeded");
        assert_eq!(j["attempts"], 1, "{j}");
        assert_eq!(
            episodes(addr_b, id).as_array().unwrap().len() as i64,
            16 + (id - small[0])
        );
    }

    // A long one: kill -9 whichever server holds it, mid-run.
    let spec = evaluation(&policy(addr_a), LONG_JOB_EPISODES);
    let id = post_json(addr_a, "/v1/jobs", &spec)["id"].as_i64().unwrap();
    let running = wait_mid_run(addr_a, id, 0.2);
    let holder = worker_pid(&running);
    let (victim, survivor, addr) = if holder == a.id() {
        (a, b, addr_b)
    } else {
        (b, a, addr_a)
    };
    assert_eq!(victim.id(), holder);
    kill(victim);
    let done = wait_for(addr, id, "taken over", |j| j["status"] == "succeeded");
    // The victim had committed a fifth of the job: the takeover spends no attempt.
    assert_eq!(done["attempts"], 1);
    assert_eq!(worker_pid(&done), survivor.id());

    // The same evaluation again, uninterrupted, is the truth the taken-over one must equal.
    let again = post_json(addr, "/v1/jobs", &spec)["id"].as_i64().unwrap();
    wait_for(addr, again, "fresh run", |j| j["status"] == "succeeded");
    let (resumed, fresh) = (episodes(addr, id), episodes(addr, again));
    assert_eq!(
        resumed.as_array().unwrap().len(),
        LONG_JOB_EPISODES as usize
    );
    assert_eq!(resumed, fresh);
    kill(survivor);
}

#[test]
fn two_worker_processes_share_one_evaluation_and_store_what_one_alone_stores() {
    let dir = scratch("roles-chunks");
    let (api, addr) = serve_process_with(&dir, &["--workers", "0"]);
    let api = Proc(api);
    let (w1, w2) = (Proc(worker_process(&dir)), Proc(worker_process(&dir)));
    let spec = evaluation(&policy(addr), 400);
    let shared = post_json(addr, "/v1/jobs", &spec)["id"].as_i64().unwrap();
    let done = wait_for(addr, shared, "two workers", |j| j["status"] == "succeeded");
    let e = done["result"]["evaluation"].as_i64().unwrap();
    let view = request(addr, "GET", &format!("/v1/evaluations/{e}"), &[], b"").json();
    let pids: std::collections::BTreeSet<u32> = view["workers"]
        .as_array()
        .unwrap()
        .iter()
        .map(|w| {
            w.as_str()
                .unwrap()
                .split(':')
                .nth(1)
                .unwrap()
                .parse()
                .unwrap()
        })
        .collect();
    assert_eq!(
        pids,
        [w1.id(), w2.id()].into(),
        "both processes committed chunks of it: {view}"
    );
    kill(w2);

    // The same evaluation by one worker alone is the truth, bit for bit.
    let alone = post_json(addr, "/v1/jobs", &spec)["id"].as_i64().unwrap();
    wait_for(addr, alone, "one worker", |j| j["status"] == "succeeded");
    let (together, single) = (episodes(addr, shared), episodes(addr, alone));
    assert_eq!(together.as_array().unwrap().len(), 400);
    assert_eq!(together, single);
    kill(w1);
    kill(api);
}

/// The `data:` payloads of a Server-Sent Events body.
pub(crate) fn sse_data(body: &str) -> Vec<Value> {
    body.lines()
        .filter_map(|l| l.strip_prefix("data:"))
        .map(|d| serde_json::from_str(d.trim()).unwrap())
        .collect()
}

#[test]
fn replicas_follow_jobs_run_elsewhere_and_forget_policies_deleted_elsewhere() {
    let dir = scratch("roles-feed");
    let (a, addr_a) = serve_process_with(&dir, &["--workers", "0"]);
    let a = Proc(a);
    let (b, addr_b) = serve_process_with(&dir, &["--workers", "0"]);
    let b = Proc(b);
    let worker = Proc(worker_process(&dir));

    // Submitted through a, run by the worker, followed through b to its end.
    let id = post_json(addr_a, "/v1/jobs", &evaluation(&policy(addr_a), 200))["id"]
        .as_i64()
        .unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(request(addr_b, "GET", &format!("/v1/jobs/{id}/events"), &[], b"").text());
    });
    let body = rx
        .recv_timeout(Duration::from_secs(120))
        .expect("b's stream ends when the job does");
    let events = sse_data(&body);
    assert_eq!(events.last().unwrap()["status"], "succeeded", "{body}");
    let progress: Vec<f64> = events
        .iter()
        .map(|e| e["progress"].as_f64().unwrap())
        .collect();
    assert!(progress.windows(2).all(|w| w[0] <= w[1]), "{progress:?}");
    assert!(
        events
            .iter()
            .any(|e| e["status"] == "running" && e["progress"].as_f64().unwrap() > 0.0),
        "progress of a job on another process: {body}"
    );

    // A policy loaded by b (acted on), then deleted through a: b stops serving it.
    a_policy_deleted_through_one_replica_stops_being_served_by_another(addr_a, addr_b);
    drop((worker, a, b));
}

/// Sends `signal` (`-STOP`, `-CONT`) to a process.
pub(crate) fn signal(p: &Proc, signal: &str) {
    let ok = std::process::Command::new("kill")
        .args([signal, &p.id().to_string()])
        .status()
        .unwrap()
        .success();
    assert!(ok, "kill {signal}");
}

#[test]
fn a_worker_paused_past_its_lease_comes_back_to_find_every_write_refused() {
    let dir = scratch("roles-pause");
    let (api, addr) = serve_process_with(&dir, &["--workers", "0"]);
    let api = Proc(api);
    let (first, first_log) = worker_process_logged(&dir);
    let first = Proc(first);
    let spec = evaluation(&policy(addr), LONG_JOB_EPISODES);
    let id = post_json(addr, "/v1/jobs", &spec)["id"].as_i64().unwrap();
    wait_mid_run(addr, id, 0.2);

    // Frozen mid-job (as a partitioned or swapped-out machine is): its lease runs out and a
    // second worker takes the job over.
    signal(&first, "-STOP");
    let second = Proc(worker_process(&dir));
    let taken = wait_for(addr, id, "taken over", |j| {
        j["worker"].is_string() && worker_pid(j) == second.id()
    });
    assert_eq!(worker_pid(&taken), second.id(), "{taken}");
    // Back while the job still runs: the first worker's renewal and writes are refused.
    signal(&first, "-CONT");
    let done = wait_for(addr, id, "finished", |j| j["status"] == "succeeded");
    assert_eq!(worker_pid(&done), second.id());
    let t = Instant::now();
    while !first_log
        .lock()
        .unwrap()
        .iter()
        .any(|l| l.contains("lease lost"))
    {
        assert!(
            t.elapsed() < Duration::from_secs(30),
            "the paused worker never heard it lost the job: {:?}",
            first_log.lock().unwrap()
        );
        std::thread::sleep(Duration::from_millis(50));
    }

    let again = post_json(addr, "/v1/jobs", &spec)["id"].as_i64().unwrap();
    wait_for(addr, again, "fresh run", |j| j["status"] == "succeeded");
    let (resumed, fresh) = (episodes(addr, id), episodes(addr, again));
    assert_eq!(
        resumed.as_array().unwrap().len(),
        LONG_JOB_EPISODES as usize
    );
    assert_eq!(resumed, fresh);
    drop((first, second, api));
}

/// Uploads a policy through `a`, acts on it through `b` (so `b` loads it), deletes it through
/// `a`, and waits (at most 10 s) for `b` to answer 404 for it.
pub(crate) fn a_policy_deleted_through_one_replica_stops_being_served_by_another(
    addr_a: SocketAddr,
    addr_b: SocketAddr,
) {
    let bytes = tiny_model(99, Naming::PyTorch, HeadStyle::MatMulAdd);
    let auth = format!("Bearer {TOKEN}");
    let headers = [
        ("Authorization", auth.as_str()),
        ("Content-Type", "application/octet-stream"),
    ];
    let up = request(addr_a, "POST", "/v1/policies?name=other", &headers, &bytes);
    assert_eq!(up.status, 201, "{}", up.text());
    let other = up.json()["id"].as_str().unwrap().to_owned();
    let act = format!("/v1/policies/{other}/act");
    let obs = json!({ "observations": vec![vec![vec![0.5f32; 32]; 32]; 4], "mode": "greedy" });
    let json_headers = [("Content-Type", "application/json")];
    let body = obs.to_string();
    assert_eq!(
        request(addr_b, "POST", &act, &json_headers, body.as_bytes()).status,
        200
    );
    let gone = request(
        addr_a,
        "DELETE",
        &format!("/v1/policies/{other}"),
        &headers[..1],
        b"",
    );
    assert_eq!(gone.status, 204, "{}", gone.text());
    let t = Instant::now();
    while request(addr_b, "POST", &act, &json_headers, body.as_bytes()).status != 404 {
        assert!(
            t.elapsed() < Duration::from_secs(10),
            "b still serves a deleted policy"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}
