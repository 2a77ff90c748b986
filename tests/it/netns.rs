//! Many machines on one: network namespaces joined by veth pairs to a bridge are a database
//! host (PostgreSQL), an API host and two worker hosts, each with its own address and link.
//! An evaluation and a Stage 2 job run while one worker host's processes are killed (SIGKILL),
//! then an evaluation runs while a worker host's link is cut for longer than a lease and
//! brought back. Every job finishes with exactly its episodes, equal bit for bit to one SQLite
//! server's uninterrupted run, and the cut-off worker learns its lease was lost.
//!
//! It needs root, `ip` (iproute2) and PostgreSQL's binaries, so it runs where
//! `CPTRL_NETNS_TEST` is set (CI sets it) and is skipped elsewhere.

use std::net::SocketAddr;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::{Value, json};
use sqlx::Connection;

use crate::postgres::{init_cluster, postgres_bin, reference, run};
use crate::roles::{Proc, episodes, evaluation, policy, wait_for, worker_pid};
use crate::serve::{Log, cptrl_process_in, post_json, serve_in};
use crate::service::scratch;
use crate::service_api::without_wall_times;

/// The hosts of one test: namespaces `<prefix><host>`, each with `eth0` at `10.213.<net>.<k>`
/// on a bridge that the test's own namespace joins at `.254`. Dropped, it kills what runs in
/// them and removes them.
struct Hosts {
    prefix: String,
    net: u32,
    names: Vec<&'static str>,
    postgres: Option<Child>,
}

impl Hosts {
    fn new(names: &[&'static str]) -> Hosts {
        let pid = std::process::id();
        let mut hosts = Hosts {
            prefix: format!("cp{}", pid % 100_000),
            net: pid % 250,
            names: vec![],
            postgres: None,
        };
        let bridge = hosts.bridge();
        run("ip", &["link", "add", &bridge, "type", "bridge"]);
        let gateway = format!("{}/24", hosts.ip_of(254));
        run("ip", &["addr", "add", &gateway, "dev", &bridge]);
        run("ip", &["link", "set", &bridge, "up"]);
        for (k, name) in names.iter().enumerate() {
            hosts.names.push(name);
            let ns = hosts.ns(name);
            let outside = format!("{}{name}", hosts.prefix);
            run("ip", &["netns", "add", &ns]);
            run(
                "ip",
                &[
                    "link", "add", &outside, "type", "veth", "peer", "name", "eth0", "netns", &ns,
                ],
            );
            run("ip", &["link", "set", &outside, "master", &bridge, "up"]);
            let addr = format!("{}/24", hosts.ip_of(k as u32 + 1));
            for args in [
                &["addr", "add", &addr, "dev", "eth0"][..],
                &["link", "set", "eth0", "up"],
                &["link", "set", "lo", "up"],
            ] {
                run("ip", &[&["netns", "exec", &ns, "ip"][..], args].concat());
            }
        }
        hosts
    }

    fn bridge(&self) -> String {
        format!("{}br", self.prefix)
    }

    fn ns(&self, name: &str) -> String {
        format!("{}{name}", self.prefix)
    }

    fn ip_of(&self, k: u32) -> String {
        format!("10.213.{}.{k}", self.net)
    }

    fn ip(&self, name: &str) -> String {
        let k = self.names.iter().position(|n| *n == name).unwrap();
        self.ip_of(k as u32 + 1)
    }

    /// Cuts (`down`) or restores (`up`) a host's only link.
    fn link(&self, name: &str, state: &str) {
        run(
            "ip",
            &[
                "netns",
                "exec",
                &self.ns(name),
                "ip",
                "link",
                "set",
                "eth0",
                state,
            ],
        );
    }

    /// SIGKILLs every process in a host's namespace: the machine dies.
    fn kill_all(&self, name: &str) -> usize {
        let out = Command::new("ip")
            .args(["netns", "pids", &self.ns(name)])
            .output()
            .unwrap();
        let pids: Vec<String> = String::from_utf8_lossy(&out.stdout)
            .split_whitespace()
            .map(str::to_owned)
            .collect();
        for pid in &pids {
            let _ = Command::new("kill").args(["-9", pid]).status();
        }
        pids.len()
    }

    /// A fresh PostgreSQL server on host `name`, reachable from the others; returns its URL.
    fn start_postgres(&mut self, name: &str, dir: &Path) -> String {
        let bin = postgres_bin().expect("PostgreSQL's server binaries (Debian's postgresql)");
        let data = init_cluster(&bin, dir);
        let hba = data.join("pg_hba.conf");
        let mut rules = std::fs::read_to_string(&hba).unwrap();
        rules.push_str(&format!("host all all 10.213.{}.0/24 trust\n", self.net));
        std::fs::write(&hba, rules).unwrap();
        let listen = format!("listen_addresses={}", self.ip(name));
        let child = Command::new("ip")
            .args([
                "netns",
                "exec",
                &self.ns(name),
                "runuser",
                "-u",
                "postgres",
                "--",
            ])
            .arg(bin.join("postgres"))
            .args([
                "-D",
                data.to_str().unwrap(),
                "-p",
                "5432",
                "-k",
                dir.to_str().unwrap(),
            ])
            .args(["-c", &listen])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        self.postgres = Some(child);
        let admin = format!("postgres://postgres@{}:5432/postgres", self.ip(name));
        let rt = tokio::runtime::Runtime::new().unwrap();
        rt.block_on(async {
            let t = Instant::now();
            let mut conn = loop {
                match sqlx::PgConnection::connect(&admin).await {
                    Ok(c) => break c,
                    Err(e) if t.elapsed() < Duration::from_secs(60) => {
                        let _ = e;
                        tokio::time::sleep(Duration::from_millis(200)).await;
                    }
                    Err(e) => panic!("PostgreSQL on {name}: {e}"),
                }
            };
            sqlx::query("CREATE DATABASE cptrl")
                .execute(&mut conn)
                .await
                .unwrap();
        });
        format!("postgres://postgres@{}:5432/cptrl", self.ip(name))
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        for name in self.names.clone() {
            self.kill_all(name);
        }
        if let Some(mut p) = self.postgres.take() {
            let _ = p.kill();
            let _ = p.wait();
        }
        for name in &self.names {
            let _ = Command::new("ip")
                .args(["netns", "del", &self.ns(name)])
                .status();
        }
        let _ = Command::new("ip")
            .args(["link", "del", &self.bridge()])
            .status();
    }
}

/// `cptrl worker` (two workers) on host `name`, with what it logs.
fn worker_on(hosts: &Hosts, name: &str, dir: &Path, db: &str) -> (Proc, Log) {
    let ns = hosts.ns(name);
    let (child, _, log) = cptrl_process_in(
        Some(&ns),
        dir,
        "worker",
        &["--workers", "2", "--db", db],
        "job workers on database",
    );
    (Proc(child), log)
}

pub(crate) fn stage2_spec(policy: &Value) -> Value {
    json!({
        "kind": "stage2",
        "policy": policy,
        "stage2": {
            "objective": { "measure": "cpt" },
            "updates": 12,
            "checkpoint_every": 1,
            "spsa": { "perturbations": 1, "episodes": 16 },
            "max_envs": 8
        },
        "evaluation": { "episodes": 64, "seed_base": 9000, "max_envs": 8 }
    })
}

/// What one server on a SQLite file stores for each spec: (episodes, Stage 2 result).
/// Which worker host's process holds a job's lease.
fn holder<'a>(
    job: &Value,
    workers: &'a [(&'static str, Proc, Log)],
) -> &'a (&'static str, Proc, Log) {
    let pid = worker_pid(job);
    workers
        .iter()
        .find(|w| w.1.id() == pid)
        .unwrap_or_else(|| panic!("no worker host holds {job}"))
}

#[test]
fn hosts_that_die_or_are_cut_off_lose_nothing_and_change_no_result() {
    if std::env::var_os("CPTRL_NETNS_TEST").is_none() {
        eprintln!("skipped: set CPTRL_NETNS_TEST (needs root, iproute2 and PostgreSQL)");
        return;
    }
    let dir = scratch("netns");
    let mut hosts = Hosts::new(&["db", "api", "w1", "w2"]);
    let db = hosts.start_postgres("db", &dir.join("pg"));
    let api_addr = format!("{}:0", hosts.ip("api"));
    let (api, addr): (Child, SocketAddr) = serve_in(
        Some(&hosts.ns("api")),
        &dir,
        &["--addr", &api_addr, "--workers", "0", "--db", &db],
    );
    let _api = Proc(api);
    let mut workers: Vec<(&'static str, Proc, Log)> = ["w1", "w2"]
        .into_iter()
        .map(|h| {
            let (p, log) = worker_on(&hosts, h, &dir, &db);
            (h, p, log)
        })
        .collect();
    let tiny = policy(addr);
    let (eval_1, retrain, eval_2) = (
        evaluation(&tiny, 1500),
        stage2_spec(&tiny),
        json!({ "kind": "evaluate", "policy": tiny,
            "evaluation": { "episodes": 1500, "seed_base": 6000, "max_envs": 8 } }),
    );
    let (mut kills, mut partitions) = (0, 0);

    // A worker host dies mid-evaluation (with the Stage 2 job running beside it).
    let e1 = post_json(addr, "/v1/jobs", &eval_1)["id"].as_i64().unwrap();
    let s = post_json(addr, "/v1/jobs", &retrain)["id"]
        .as_i64()
        .unwrap();
    let running = wait_for(addr, e1, "a fifth done", |j| {
        j["progress"].as_f64().unwrap() > 0.2
    });
    let dead = holder(&running, &workers).0;
    assert!(hosts.kill_all(dead) >= 1);
    kills += 1;
    let done_1 = wait_for(addr, e1, "taken over", |j| j["status"] == "succeeded");
    // The killed host had committed work: its takeover spends no attempt.
    assert_eq!(done_1["attempts"], 1, "{done_1}");
    let done_s = wait_for(addr, s, "Stage 2 finished", |j| j["status"] == "succeeded");
    // The host comes back (its processes restarted, as a supervisor would).
    let k = workers.iter().position(|w| w.0 == dead).unwrap();
    let (p, log) = worker_on(&hosts, dead, &dir, &db);
    workers[k] = (dead, p, log);

    // A worker host's link is cut for longer than a lease, then restored.
    let e2 = post_json(addr, "/v1/jobs", &eval_2)["id"].as_i64().unwrap();
    let running = wait_for(addr, e2, "a fifth done", |j| {
        j["progress"].as_f64().unwrap() > 0.2
    });
    let (cut, _, cut_log) = holder(&running, &workers);
    hosts.link(cut, "down");
    partitions += 1;
    let cut_pid = worker_pid(&running);
    let taken = wait_for(addr, e2, "taken over", |j| {
        j["worker"].is_string() && worker_pid(j) != cut_pid
    });
    assert_ne!(holder(&taken, &workers).0, *cut, "{taken}");
    std::thread::sleep(Duration::from_secs(3));
    hosts.link(cut, "up");
    let done_2 = wait_for(addr, e2, "finished", |j| j["status"] == "succeeded");
    assert_ne!(holder(&done_2, &workers).0, *cut);
    let t = Instant::now();
    // Its writes after the link came back were refused by the store (or it gave the job up on
    // its own when its renewals went unanswered for a whole lease).
    let refused = |l: &String| l.contains("lease lost") || l.contains("no longer holds");
    while !cut_log.lock().unwrap().iter().any(refused) {
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "the cut-off worker never learnt it lost the job: {:?}",
            cut_log.lock().unwrap()
        );
        std::thread::sleep(Duration::from_millis(100));
    }

    // Nothing lost, nothing twice, nothing different from one uninterrupted process.
    let truth = reference(&[&eval_1, &retrain, &eval_2]);
    assert_eq!(episodes(addr, e1), truth[0].0);
    assert_eq!(episodes(addr, e2), truth[2].0);
    assert_eq!(episodes(addr, s), truth[1].0);
    assert_eq!(done_s["result"]["policy"], truth[1].1["policy"]);
    assert_eq!(
        without_wall_times(&done_s["result"]["curve"]),
        without_wall_times(&truth[1].1["curve"])
    );
    let stored: usize = [e1, s, e2]
        .iter()
        .map(|&id| episodes(addr, id).as_array().unwrap().len())
        .sum();
    eprintln!(
        "chaos: 3 jobs, {stored} episodes, {kills} host killed, {partitions} link cut, 0 lost"
    );
}
