//! A small fleet's bad night, on a schedule drawn from a seed: one API process and three
//! workers on a PostgreSQL server of the test's own run three evaluations and a Stage 2 job
//! while workers are killed (SIGKILL) and restarted, frozen past their lease (SIGSTOP, then
//! SIGCONT), the API process is killed and restarted, and the database restarts at once
//! (`pg_ctl restart -m immediate`: every connection dropped, as in a failover). None of these
//! faults is a job's own, so every job must succeed, and store exactly what one quiet process
//! stores for it.
//!
//! The server is the test's own so that its restarts disturb no other test. PostgreSQL runs as
//! `postgres`, so the test needs root and Debian's PostgreSQL binaries; without them it is
//! skipped, unless `CPTRL_REQUIRE_POSTGRES` is set (CI sets it), which makes that a failure.
//! `CPTRL_CHAOS_SEED` draws another schedule.

use std::net::{SocketAddr, TcpListener};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::{Value, json};

use crate::netns::stage2_spec;
use crate::postgres::{init_cluster, postgres_bin, reference, run};
use crate::roles::{Proc, episodes, evaluation, policy, signal};
use crate::serve::{job, post_json, serve_process_with, worker_process_with};
use crate::service::scratch;
use crate::service_api::without_wall_times;

/// How long a frozen worker stays frozen: past its lease (2 s, the test processes' default).
const FROZEN: Duration = Duration::from_secs(3);
/// The night's faults, shuffled by the seed, one every 0.3–1.2 s while any job runs: harsher
/// than the evening an operator saw lose two of three evaluations (5 kills, 3 freezes, 3 API
/// kills, 2 database restarts in 109 s).
const FAULTS: [Fault; 14] = {
    use Fault::*;
    [
        KillWorker,
        KillWorker,
        KillWorker,
        KillWorker,
        KillWorker,
        FreezeWorker,
        FreezeWorker,
        FreezeWorker,
        KillApi,
        KillApi,
        KillApi,
        RestartDatabase,
        RestartDatabase,
        RestartDatabase,
    ]
};
const WORKERS: usize = 3;
/// Episodes in each evaluation: enough that the jobs outlast most of the schedule.
const EPISODES: u32 = 4000;

#[derive(Clone, Copy, Debug)]
enum Fault {
    KillWorker,
    FreezeWorker,
    KillApi,
    RestartDatabase,
}

/// A PostgreSQL server on a free loopback port, its data in `dir`; stopped when dropped.
struct Server {
    bin: PathBuf,
    data: PathBuf,
    port: u16,
}

impl Server {
    /// `None` where it cannot run: not root, or no PostgreSQL binaries.
    fn start(dir: &Path) -> Option<Server> {
        let root = Command::new("id")
            .arg("-u")
            .output()
            .is_ok_and(|o| o.stdout.starts_with(b"0\n"));
        let bin = postgres_bin().filter(|_| root);
        let Some(bin) = bin else {
            assert!(
                std::env::var_os("CPTRL_REQUIRE_POSTGRES").is_none(),
                "the chaos test needs root and PostgreSQL's binaries"
            );
            eprintln!("skipped: the chaos test needs root and PostgreSQL's binaries");
            return None;
        };
        let data = init_cluster(&bin, dir);
        let port = TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let server = Server { bin, data, port };
        // pg_ctl hands the options to a shell: the folder is quoted (test folders have
        // parentheses in their names).
        let options = format!(
            "-p {port} -k '{}' -c listen_addresses=127.0.0.1",
            dir.display()
        );
        let log = dir.join("postgres.log");
        server.pg_ctl(&["-l", log.to_str().unwrap(), "-o", &options, "start"]);
        Some(server)
    }

    fn pg_ctl(&self, args: &[&str]) {
        let pg_ctl = self.bin.join("pg_ctl");
        let data = self.data.to_str().unwrap();
        let head = [
            "-u",
            "postgres",
            "--",
            pg_ctl.to_str().unwrap(),
            "-D",
            data,
            "-w",
        ];
        run("runuser", &[&head[..], args].concat());
    }

    /// Stops the server at once, as a crash would (no checkpoint, every connection cut), and
    /// starts it again with the same options.
    fn restart_immediately(&self) {
        self.pg_ctl(&["-m", "immediate", "restart"]);
    }

    fn url(&self) -> String {
        format!("postgres://postgres@127.0.0.1:{}/postgres", self.port)
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let pg_ctl = self.bin.join("pg_ctl");
        let _ = Command::new("runuser")
            .args(["-u", "postgres", "--"])
            .arg(pg_ctl)
            .args(["-D", self.data.to_str().unwrap(), "-m", "immediate", "stop"])
            .stdout(Stdio::null())
            .status();
    }
}

/// SplitMix64: the schedule's draws, the same for a seed on every machine.
struct Draws(u64);

impl Draws {
    /// The faults in an order drawn from the seed (Fisher–Yates).
    fn schedule(&mut self) -> Vec<Fault> {
        let mut faults = FAULTS.to_vec();
        for i in (1..faults.len()).rev() {
            faults.swap(i, self.below(i as u64 + 1) as usize);
        }
        faults
    }

    fn below(&mut self, n: u64) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        (z ^ (z >> 31)) % n
    }
}

/// The fleet the faults hit: its API process and workers, restarted as a supervisor would.
struct Fleet<'a> {
    dir: &'a Path,
    db: String,
    /// `None` only between a kill and the restart.
    api: Option<Proc>,
    addr: SocketAddr,
    workers: Vec<Proc>,
}

impl Fleet<'_> {
    fn start(dir: &Path, db: String) -> Fleet<'_> {
        let (api, addr) = Fleet::api(dir, &db);
        let workers = (0..WORKERS).map(|_| Fleet::worker(dir, &db)).collect();
        Fleet {
            dir,
            db,
            api: Some(api),
            addr,
            workers,
        }
    }

    fn api(dir: &Path, db: &str) -> (Proc, SocketAddr) {
        let (child, addr) = serve_process_with(dir, &["--workers", "0", "--db", db]);
        (Proc(child), addr)
    }

    fn worker(dir: &Path, db: &str) -> Proc {
        Proc(worker_process_with(dir, &["--db", db]).0)
    }

    /// Strikes worker `k`, the API process or the database with `fault`; false for a database
    /// restart where there is no server to restart (one SQLite file).
    fn strike(&mut self, fault: Fault, k: usize, server: Option<&Server>) -> bool {
        match fault {
            Fault::KillWorker => self.workers[k] = Fleet::worker(self.dir, &self.db),
            Fault::FreezeWorker => {
                signal(&self.workers[k], "-STOP");
                std::thread::sleep(FROZEN);
                signal(&self.workers[k], "-CONT");
            }
            Fault::KillApi => {
                self.api = None;
                let (api, addr) = Fleet::api(self.dir, &self.db);
                (self.api, self.addr) = (Some(api), addr);
            }
            Fault::RestartDatabase => match server {
                Some(db) => db.restart_immediately(),
                None => return false,
            },
        }
        true
    }
}

fn finished(addr: SocketAddr, ids: &[i64]) -> bool {
    ids.iter().all(|&id| {
        let s = &job(addr, id)["status"];
        s == "succeeded" || s == "failed" || s == "cancelled"
    })
}

#[test]
fn a_fleet_on_postgres_under_seeded_faults_finishes_every_job_as_one_quiet_process_does() {
    let dir = scratch("chaos-pg");
    let Some(db) = Server::start(&dir.join("pg")) else {
        return;
    };
    night(&dir, db.url(), Some(&db));
}

/// The same night for several processes on one SQLite file, less the database restarts (the
/// file has no server to restart).
#[test]
fn a_fleet_on_one_sqlite_file_under_seeded_faults_finishes_every_job_as_one_quiet_process_does() {
    let dir = scratch("chaos-sqlite");
    let file = dir.join("cptrl.db").display().to_string();
    night(&dir, file, None);
}

/// Runs the night's jobs on `db` through the seeded schedule, then checks every one against a
/// quiet run.
fn night(dir: &Path, db: String, server: Option<&Server>) {
    let seed = std::env::var("CPTRL_CHAOS_SEED").map_or(7, |s| s.parse().unwrap());
    let mut draws = Draws(seed);
    let mut fleet = Fleet::start(dir, db);
    let tiny = policy(fleet.addr);
    let eval = |seed_base: u64| {
        let mut spec = evaluation(&tiny, EPISODES);
        spec["evaluation"]["seed_base"] = json!(seed_base);
        spec
    };
    let specs = [eval(4000), eval(6000), eval(8000), stage2_spec(&tiny)];
    let ids: Vec<i64> = specs
        .iter()
        .map(|s| post_json(fleet.addr, "/v1/jobs", s)["id"].as_i64().unwrap())
        .collect();

    let t = Instant::now();
    let mut struck = vec![];
    for fault in draws.schedule() {
        if finished(fleet.addr, &ids) {
            break;
        }
        std::thread::sleep(Duration::from_millis(300 + draws.below(900)));
        let k = draws.below(WORKERS as u64) as usize;
        if fleet.strike(fault, k, server) {
            struck.push(fault);
        }
    }
    while !finished(fleet.addr, &ids) {
        assert!(t.elapsed() < Duration::from_secs(300), "jobs still running");
        std::thread::sleep(Duration::from_millis(100));
    }
    let done: Vec<Value> = ids.iter().map(|&id| job(fleet.addr, id)).collect();
    for j in &done {
        assert_eq!(
            j["status"], "succeeded",
            "after {struck:?} (seed {seed}): {j}"
        );
    }

    let truth = reference(&specs.iter().collect::<Vec<_>>());
    for ((&id, j), (episodes_truth, result_truth)) in ids.iter().zip(&done).zip(&truth) {
        assert!(
            episodes(fleet.addr, id) == *episodes_truth,
            "job {id} stored other episodes than a quiet run after {struck:?} (seed {seed})"
        );
        if j["kind"] == "stage2" {
            assert_eq!(j["result"]["policy"], result_truth["policy"]);
            assert_eq!(
                without_wall_times(&j["result"]["curve"]),
                without_wall_times(&result_truth["curve"])
            );
        }
    }
    let attempts: Vec<&Value> = done.iter().map(|j| &j["attempts"]).collect();
    eprintln!(
        "chaos (seed {seed}): {} faults in {:.0?} ({struck:?}); every job succeeded, attempts {attempts:?}",
        struck.len(),
        t.elapsed()
    );
}
