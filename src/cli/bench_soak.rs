//! `cptrl bench soak`: a running service under mixed load for many minutes — act requests from
//! several keep-alive clients and a stream of evaluation jobs, one after another — with a JSON
//! line a minute of what a leak shows as a slope: the server's resident memory, its open file
//! descriptors and database connections, and that minute's act latency.

use std::io::BufReader;
use std::net::{SocketAddr, TcpStream};
use std::path::Path;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};

use super::bench_act::{Request, exchange, quantile, request, rss_mb};
use cptrl_policy::{EngineKind, Policy};

pub struct SoakBench<'a> {
    pub addr: SocketAddr,
    pub policy: &'a Path,
    pub server_pid: u32,
    pub minutes: u32,
    pub clients: usize,
    pub job_episodes: u32,
    pub token: Option<&'a str>,
}

/// What the load did in the minute being measured.
#[derive(Default)]
struct Minute {
    latencies_ms: Vec<f64>,
    errors: u64,
}

pub fn run(b: SoakBench<'_>) -> Result<()> {
    if b.minutes == 0 || b.clients == 0 {
        bail!("--minutes and --clients must be at least 1");
    }
    // Only the file's shape and id are needed: the tract engine loads it cheapest.
    let p = Policy::load(b.policy, EngineKind::Tract)?;
    let (id, chw) = (p.file.sha256().to_owned(), p.file.chw());
    let obs: Vec<f32> = (0..p.file.observation_len())
        .map(|i| ((i * 7) % 13) as f32 / 13.0)
        .collect();
    let act = request("v1-u8", &id, &obs, chw)?;
    let minute = Mutex::new(Minute::default());
    let stop = AtomicBool::new(false);
    let jobs_done = AtomicU64::new(0);
    let auth = b
        .token
        .map(|t| format!("Authorization: Bearer {t}\r\n"))
        .unwrap_or_default();
    let mut rows = vec![];
    std::thread::scope(|s| -> Result<()> {
        for _ in 0..b.clients {
            s.spawn(|| act_client(b.addr, &act, &minute, &stop));
        }
        let jobs = s.spawn(|| job_stream(b.addr, &id, b.job_episodes, &auth, &stop, &jobs_done));
        let start = Instant::now();
        for m in 1..=b.minutes {
            // A job stream that stopped early (its error is returned below) ends the run.
            if jobs.is_finished() {
                break;
            }
            let due = start + Duration::from_secs(60 * u64::from(m));
            std::thread::sleep(due.saturating_duration_since(Instant::now()));
            let load = std::mem::take(&mut *lock(&minute));
            let row = sample(
                b.addr,
                b.server_pid,
                m,
                load,
                jobs_done.load(Ordering::Relaxed),
            )?;
            println!("{row}");
            rows.push(row);
        }
        stop.store(true, Ordering::SeqCst);
        jobs.join().expect("job thread")
    })?;
    println!("{}", summary(&rows));
    Ok(())
}

/// Act requests on one keep-alive connection (reconnecting when it drops) until `stop`.
fn act_client(addr: SocketAddr, act: &Request, minute: &Mutex<Minute>, stop: &AtomicBool) {
    while !stop.load(Ordering::Relaxed) {
        let Ok(stream) = TcpStream::connect(addr) else {
            lock(minute).errors += 1;
            std::thread::sleep(Duration::from_millis(100));
            continue;
        };
        let _ = stream.set_nodelay(true);
        let mut conn = BufReader::new(stream);
        while !stop.load(Ordering::Relaxed) {
            let t = Instant::now();
            match exchange(&mut conn, "POST", &act.path, &act.headers, &act.body) {
                Ok((200, _)) => lock(minute)
                    .latencies_ms
                    .push(t.elapsed().as_secs_f64() * 1e3),
                Ok(_) => lock(minute).errors += 1,
                Err(_) => {
                    lock(minute).errors += 1;
                    break;
                }
            }
        }
    }
}

/// Evaluation jobs of the policy, each on seeds of its own, one after another until `stop`.
fn job_stream(
    addr: SocketAddr,
    policy: &str,
    episodes: u32,
    auth: &str,
    stop: &AtomicBool,
    done: &AtomicU64,
) -> Result<()> {
    let mut conn = BufReader::new(TcpStream::connect(addr)?);
    for k in 0u64.. {
        if stop.load(Ordering::Relaxed) {
            return Ok(());
        }
        let spec = serde_json::json!({ "kind": "evaluate", "policy": policy,
            "evaluation": { "episodes": episodes, "seed_base": 7_000_000 + k * u64::from(episodes) } });
        let (status, body) = exchange(
            &mut conn,
            "POST",
            "/v1/jobs",
            auth,
            spec.to_string().as_bytes(),
        )?;
        if !(200..300).contains(&status) {
            bail!(
                "queueing a job: {status} {}",
                String::from_utf8_lossy(&body)
            );
        }
        let job: serde_json::Value = serde_json::from_slice(&body)?;
        let path = format!("/v1/jobs/{}", job["id"]);
        while !stop.load(Ordering::Relaxed) {
            std::thread::sleep(Duration::from_millis(500));
            let (_, body) = exchange(&mut conn, "GET", &path, "", b"")?;
            let job: serde_json::Value = serde_json::from_slice(&body)?;
            match job["status"].as_str() {
                Some("succeeded") => break,
                Some("failed" | "cancelled") => bail!("a soak job ended {}", job),
                _ => {}
            }
        }
        done.fetch_add(1, Ordering::Relaxed);
    }
    Ok(())
}

/// One minute's line: the server's resources now and the minute's act latency.
fn sample(
    addr: SocketAddr,
    pid: u32,
    minute: u32,
    mut load: Minute,
    jobs_done: u64,
) -> Result<serde_json::Value> {
    let fds = std::fs::read_dir(format!("/proc/{pid}/fd"))
        .with_context(|| format!("the server's open files (/proc/{pid}/fd)"))?
        .count();
    let mut conn = BufReader::new(TcpStream::connect(addr)?);
    let (_, metrics) = exchange(&mut conn, "GET", "/metrics", "", b"")?;
    let gauge = |name: &str| -> Option<f64> {
        String::from_utf8_lossy(&metrics)
            .lines()
            .find_map(|l| l.strip_prefix(name)?.trim().parse().ok())
    };
    load.latencies_ms.sort_by(f64::total_cmp);
    let lat = &load.latencies_ms;
    let q = |p: f64| quantile(lat, p);
    Ok(serde_json::json!({
        "minute": minute,
        "act_requests": lat.len(),
        "act_errors": load.errors,
        "act_p50_ms": q(0.5),
        "act_p99_ms": q(0.99),
        "jobs_finished": jobs_done,
        "rss_mb": rss_mb(pid),
        "open_fds": fds,
        "db_connections": gauge("cptrl_db_connections{state=\"open\"}"),
    }))
}

/// The run's slopes per minute (least squares over the minutes after the first, which holds
/// the warm-up) and the last minute's p99 against the first's.
fn summary(rows: &[serde_json::Value]) -> serde_json::Value {
    let slope = |key: &str| -> Option<f64> {
        let pts: Vec<(f64, f64)> = rows
            .iter()
            .skip(1)
            .filter_map(|r| Some((r["minute"].as_f64()?, r[key].as_f64()?)))
            .collect();
        let n = pts.len() as f64;
        if pts.len() < 2 {
            return None;
        }
        let (mx, my) = (
            pts.iter().map(|p| p.0).sum::<f64>() / n,
            pts.iter().map(|p| p.1).sum::<f64>() / n,
        );
        let sxx: f64 = pts.iter().map(|p| (p.0 - mx).powi(2)).sum();
        let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
        Some(sxy / sxx)
    };
    let p99 = |r: Option<&serde_json::Value>| r.and_then(|r| r["act_p99_ms"].as_f64());
    serde_json::json!({
        "minutes": rows.len(),
        "rss_mb_per_minute": slope("rss_mb"),
        "open_fds_per_minute": slope("open_fds"),
        "db_connections_per_minute": slope("db_connections"),
        "act_p99_last_over_first": p99(rows.last()).zip(p99(rows.first())).map(|(l, f)| l / f),
    })
}

/// The minute's record; a client thread that panicked holding it left nothing half-written.
fn lock(m: &Mutex<Minute>) -> std::sync::MutexGuard<'_, Minute> {
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

#[cfg(test)]
mod tests {
    use super::summary;

    /// A resource that grows by a fixed amount a minute has that slope; the first minute (the
    /// warm-up, here far off the line) does not count.
    #[test]
    fn the_summary_reads_a_leak_as_its_slope_per_minute() {
        let rows: Vec<serde_json::Value> = (1..=6)
            .map(|m| {
                let rss = if m == 1 {
                    10.0
                } else {
                    100.0 + 2.5 * f64::from(m)
                };
                serde_json::json!({ "minute": m, "rss_mb": rss, "open_fds": 40,
                    "db_connections": 4.0, "act_p99_ms": f64::from(m) })
            })
            .collect();
        let s = summary(&rows);
        assert!(
            (s["rss_mb_per_minute"].as_f64().unwrap() - 2.5).abs() < 1e-12,
            "{s}"
        );
        assert_eq!(s["open_fds_per_minute"].as_f64(), Some(0.0));
        assert_eq!(s["act_p99_last_over_first"].as_f64(), Some(6.0));
    }
}
