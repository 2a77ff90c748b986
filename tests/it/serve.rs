//! `cptrl serve` as a process: it refuses to run open on a public address, survives SIGKILL
//! without losing committed work, and its browser UI renders in a real headless Chromium.

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::json;

use cptrl_learn::eval::EvalConfig;
use cptrl_learn::train::stage2::Stage2Config;

use crate::roles::episodes;
use crate::service::{TOKEN, request, scratch};

/// Starts `cptrl serve` on a free loopback port over `dir` (one worker, 2 s leases); returns
/// the child and its address.
pub fn serve_process(dir: &Path) -> (Child, SocketAddr) {
    serve_process_with(dir, &["--workers", "1"])
}

/// As [`serve_process`], with `args` added (`--workers 0` for an API-only replica).
pub fn serve_process_with(dir: &Path, args: &[&str]) -> (Child, SocketAddr) {
    serve_in(None, dir, &[&["--addr", "127.0.0.1:0"], args].concat())
}

/// `cptrl serve` with `args` (an `--addr` among them), in the network namespace `netns` if
/// given, once it is ready.
pub fn serve_in(netns: Option<&str>, dir: &Path, args: &[&str]) -> (Child, SocketAddr) {
    let (child, line, _) = cptrl_process_in(netns, dir, "serve", args, "http://");
    let addr = line
        .split("http://")
        .nth(1)
        .unwrap()
        .split_whitespace()
        .next()
        .unwrap()
        .parse()
        .unwrap();
    let t = Instant::now();
    while request(addr, "GET", "/readyz", &[], b"").status != 200 {
        assert!(t.elapsed() < Duration::from_secs(60), "not ready");
        std::thread::sleep(Duration::from_millis(20));
    }
    (child, addr)
}

/// Starts `cptrl worker` (one worker) on `dir`'s database, once it says it runs.
pub fn worker_process(dir: &Path) -> Child {
    worker_process_logged(dir).0
}

/// As [`worker_process`], with the lines it logs from then on.
pub fn worker_process_logged(dir: &Path) -> (Child, Log) {
    worker_process_with(dir, &[])
}

/// As [`worker_process_logged`], with `args` added (`--db postgres://…`).
pub fn worker_process_with(dir: &Path, args: &[&str]) -> (Child, Log) {
    let (child, _, log) = cptrl_process(
        dir,
        "worker",
        &[&["--workers", "1"], args].concat(),
        "job workers on database",
    );
    (child, log)
}

/// What a process logged after it started, collected as it comes.
pub type Log = std::sync::Arc<std::sync::Mutex<Vec<String>>>;

/// `cptrl <command>` on `dir/cptrl.db` (unless `args` name another `--db`) with 2 s leases,
/// 16-episode chunks and 50 ms polls, once its log shows a line with `ready_mark` (returned);
/// the lines after it are collected.
fn cptrl_process(
    dir: &Path,
    command: &str,
    args: &[&str],
    ready_mark: &str,
) -> (Child, String, Log) {
    cptrl_process_in(None, dir, command, args, ready_mark)
}

/// As [`cptrl_process`], run in the network namespace `netns` (`ip netns exec`, which execs
/// the binary: the child's pid is cptrl's) when given.
pub fn cptrl_process_in(
    netns: Option<&str>,
    dir: &Path,
    command: &str,
    args: &[&str],
    ready_mark: &str,
) -> (Child, String, Log) {
    let mut cmd = match netns {
        Some(ns) => {
            let mut c = Command::new("ip");
            c.args(["netns", "exec", ns, env!("CARGO_BIN_EXE_cptrl")]);
            c
        }
        None => Command::new(env!("CARGO_BIN_EXE_cptrl")),
    };
    cmd.arg(command);
    // Test-sized defaults, each unless `args` sets it.
    for (flag, value) in [
        ("--chunk-episodes", "16"),
        ("--lease-s", "2"),
        ("--poll-ms", "50"),
    ] {
        if !args.contains(&flag) {
            cmd.args([flag, value]);
        }
    }
    cmd.args(args);
    if !args.contains(&"--db") {
        cmd.arg("--db").arg(dir.join("cptrl.db"));
    }
    if command == "serve" {
        cmd.arg("--models")
            .arg(dir.join("models"))
            .env("CPTRL_TOKEN", TOKEN);
    }
    let mut child = cmd.stderr(Stdio::piped()).spawn().unwrap();
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    let line = loop {
        let line = lines
            .next()
            .unwrap_or_else(|| panic!("cptrl {command} exited before it started"))
            .unwrap();
        if line.contains(ready_mark) {
            break line;
        }
    };
    // Keep draining stderr so the process never blocks on a full pipe.
    let log = Log::default();
    let sink = std::sync::Arc::clone(&log);
    std::thread::spawn(move || lines.for_each(|l| sink.lock().unwrap().extend(l.ok())));
    (child, line, log)
}

pub fn post_json(addr: SocketAddr, path: &str, body: &serde_json::Value) -> serde_json::Value {
    let auth = format!("Bearer {TOKEN}");
    request(
        addr,
        "POST",
        path,
        &[
            ("Authorization", &auth),
            ("Content-Type", "application/json"),
        ],
        body.to_string().as_bytes(),
    )
    .json()
}

pub fn job(addr: SocketAddr, id: i64) -> serde_json::Value {
    request(addr, "GET", &format!("/v1/jobs/{id}"), &[], b"").json()
}

/// A fresh server says what it imported and what it queued for the shipped models, and at
/// which priority, so a user's first job waiting behind them is no mystery.
#[test]
fn a_fresh_server_says_what_it_imported_and_queued() {
    let dir = scratch("serve-startup");
    let manifest =
        r#"{"evaluations": [{"episodes": 8, "max_envs": 8}, {"episodes": 4, "max_envs": 8}]}"#;
    std::fs::write(dir.join("models").join("evaluations.json"), manifest).unwrap();
    let (mut child, _, log) = cptrl_process(
        &dir,
        "serve",
        &["--addr", "127.0.0.1:0", "--workers", "0"],
        "http://",
    );
    let t = Instant::now();
    let said = |what: &str| {
        log.lock()
            .unwrap()
            .iter()
            .find(|l| l.contains(what))
            .cloned()
    };
    while said("queued below users' jobs").is_none() {
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "{:?}",
            log.lock().unwrap()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let imported = said("shipped policies imported").unwrap();
    assert!(imported.contains(r#"imported=["tiny"]"#), "{imported}");
    let queued = said("queued below users' jobs").unwrap();
    assert!(
        queued.contains("jobs=2") && queued.contains("episodes=12"),
        "{queued}"
    );
    child.kill().unwrap();
    child.wait().unwrap();
}

#[test]
fn serve_refuses_a_public_address_without_a_token() {
    let out = Command::new(env!("CARGO_BIN_EXE_cptrl"))
        .args(["serve", "--addr", "0.0.0.0:0"])
        .env_remove("CPTRL_TOKEN")
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("CPTRL_TOKEN"));
}

#[test]
fn a_sigkilled_server_loses_no_committed_episodes() {
    let dir = scratch("serve-kill");
    let (mut child, addr) = serve_process(&dir);
    let policy = request(addr, "GET", "/v1/policies", &[], b"").json()["items"][0]["id"].clone();
    let spec = json!({ "kind": "evaluate", "policy": policy,
        // Enough episodes that the job outlives several progress reports (every 0.5 s): with
        // 300 the engine got fast enough for a report past 0.2 to come after the last episode.
        "evaluation": { "episodes": 1500, "seed_base": 9000, "max_envs": 8 } });
    let id = post_json(addr, "/v1/jobs", &spec)["id"].as_i64().unwrap();
    let t = Instant::now();
    while job(addr, id)["progress"].as_f64().unwrap() < 0.2 {
        assert!(t.elapsed() < Duration::from_secs(120), "no progress");
        std::thread::sleep(Duration::from_millis(10));
    }
    child.kill().unwrap(); // SIGKILL: no shutdown, no checkpoint on the way out
    child.wait().unwrap();

    let (mut child, addr) = serve_process(&dir);
    let t = Instant::now();
    let done = loop {
        let j = job(addr, id);
        if j["status"] == "succeeded" {
            break j;
        }
        assert!(t.elapsed() < Duration::from_secs(300), "{j}");
        std::thread::sleep(Duration::from_millis(50));
    };
    // The killed server had committed a fifth: taking the job over spends no attempt.
    assert_eq!(done["attempts"], 1);
    let health = |a: SocketAddr| {
        Command::new(env!("CARGO_BIN_EXE_cptrl"))
            .args(["healthcheck", "--addr", &a.to_string()])
            .status()
            .unwrap()
            .success()
    };
    assert!(
        health(addr),
        "the Docker HEALTHCHECK command passes on a live server"
    );
    // The same evaluation again, uninterrupted, is the truth the resumed one must equal.
    let again = post_json(addr, "/v1/jobs", &spec)["id"].as_i64().unwrap();
    let t = Instant::now();
    while job(addr, again)["status"] != "succeeded" {
        assert!(t.elapsed() < Duration::from_secs(300));
        std::thread::sleep(Duration::from_millis(50));
    }
    let (resumed, fresh) = (episodes(addr, id), episodes(addr, again));
    assert_eq!(resumed.as_array().unwrap().len(), 1500);
    assert_eq!(resumed, fresh);
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(!health(addr), "and fails once it is gone");
}

/// Debian's Chromium, or `CHROMIUM`; CI installs it (`.ci/run`), where its absence fails.
fn chromium() -> Option<String> {
    let path = std::env::var("CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".into());
    if Path::new(&path).exists() {
        return Some(path);
    }
    assert!(
        std::env::var_os("CI").is_none(),
        "CI needs Chromium at {path}"
    );
    eprintln!("skipping the browser test: no Chromium at {path} (set CHROMIUM)");
    None
}

/// Headless Chromium on `url` once its scripts ran: `--dump-dom` or `--screenshot=…`.
fn chromium_run(browser: &str, url: &str, what: &str) -> Vec<u8> {
    let profile = scratch("chromium-profile");
    let out = Command::new(browser)
        .args(crate::cdp::FLAGS)
        .arg(format!("--user-data-dir={}", profile.display()))
        .args([
            "--window-size=1280,1800",
            "--virtual-time-budget=15000",
            what,
            url,
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out.stdout
}

/// The page's DOM after its scripts ran; a screenshot of it is kept under
/// `target/tmp/ui-screenshots/` as a test artifact.
fn rendered(browser: &str, url: &str, shot: &str) -> String {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("ui-screenshots");
    std::fs::create_dir_all(&dir).unwrap();
    let png = dir.join(format!("{shot}.png"));
    chromium_run(browser, url, &format!("--screenshot={}", png.display()));
    assert!(
        std::fs::metadata(&png).unwrap().len() > 1000,
        "a screenshot of {url}"
    );
    String::from_utf8(chromium_run(browser, url, "--dump-dom")).unwrap()
}

#[test]
fn the_ui_shows_policies_evaluations_and_comparisons_in_a_real_browser() {
    let Some(browser) = chromium() else { return };
    let app = crate::service::App::start(&scratch("ui"));
    let policy = app.get("/v1/policies").json()["items"][0]["id"].clone();
    let spec = json!({ "kind": "evaluate", "policy": policy,
        "evaluation": { "episodes": 24, "seed_base": 77, "max_envs": 8 } });
    let ids: Vec<i64> = (0..2)
        .map(|_| {
            let id = app.send("POST", "/v1/jobs", &spec).json()["id"]
                .as_i64()
                .unwrap();
            app.wait_job(id, Duration::from_secs(120))["result"]["evaluation"]
                .as_i64()
                .unwrap()
        })
        .collect();
    let base = format!("http://{}", app.addr);

    let dom = rendered(&browser, &format!("{base}/#policies"), "policies");
    assert!(dom.contains("data-ready=\"policies\""), "{dom}");
    // An icon of its own, so the browser asks for no /favicon.ico (a 404 in its console).
    assert!(
        dom.contains("rel=\"icon\" href=\"data:image/svg+xml"),
        "{dom}"
    );
    assert!(dom.contains(&format!("data-policy=\"{}\"", policy.as_str().unwrap())));

    let dom = rendered(
        &browser,
        &format!("{base}/#evaluations/{}", ids[0]),
        "evaluation",
    );
    assert!(dom.contains(&format!("Evaluation {}", ids[0])), "{dom}");
    assert!(
        dom.contains("data-legend=\"replay\"") && dom.contains("pedestrians</span>"),
        "the replay says what it draws: {dom}"
    );
    let mean = app.get(&format!("/v1/evaluations/{}", ids[0])).json()["summary"]["rewards"]["mean"]
        .clone();
    let shown = format!(
        "{:.3} ± {:.3}",
        mean["mean"].as_f64().unwrap(),
        mean["se"].as_f64().unwrap()
    );
    assert!(dom.contains(&shown), "Table 1 shows {shown}: {dom}");
    assert!(dom.contains("Figure 4") && dom.contains("Figure 5") && dom.contains("<canvas"));

    let dom = rendered(
        &browser,
        &format!("{base}/#compare/{},{}", ids[0], ids[1]),
        "compare",
    );
    assert!(
        dom.contains(&format!("data-ready=\"compare/{},{}\"", ids[0], ids[1])),
        "{dom}"
    );
    assert_eq!(
        dom.matches("data-series=").count(),
        4,
        "two series in each of two histograms"
    );
    assert!(
        dom.contains("Paired reward differences"),
        "same seeds pair up: {dom}"
    );
    assert!(
        dom.contains("class=\"num best\""),
        "the best value per column is marked"
    );
    assert_eq!(
        dom.matches("data-cdf=").count(),
        4,
        "two curves in the CDF and in its tail zoom"
    );
    assert!(
        dom.contains("0.01-quantile diff") && dom.contains("CVaR 0.25 diff"),
        "the paired table has the tail's differences: {dom}"
    );
    assert!(
        dom.contains("Median [95 % CI]"),
        "Table 1 shows its intervals"
    );
    assert!(
        !dom.contains("<th data-better=\"high\">Velocity"),
        "velocity is not marked best"
    );
    // The compare page opens on the latest experiment without being told which.
    let dom = rendered(&browser, &format!("{base}/#compare"), "compare-latest");
    assert!(dom.contains("The latest experiment"), "{dom}");
    assert_eq!(dom.matches("data-cdf=").count(), 4);
    // An AVG head evaluated on those seeds joins them as the baseline, and a newer evaluation
    // on other settings (a quick check, say) does not take the page over.
    let avg = json!({ "kind": "stage2", "policy": policy, "evaluation": spec["evaluation"],
        "stage2": { "objective": { "measure": "mean" }, "updates": 1, "init": "stage1",
            "spsa": { "perturbations": 1, "episodes": 2 }, "max_envs": 8 } });
    let quick = json!({ "kind": "evaluate", "policy": policy, "evaluation": { "episodes": 4, "max_envs": 4 } });
    let mut made = vec![];
    for job in [avg, quick] {
        let id = app.send("POST", "/v1/jobs", &job).json()["id"]
            .as_i64()
            .unwrap();
        let done = app.wait_job(id, Duration::from_secs(120));
        assert_eq!(done["status"], "succeeded", "{done}");
        made.push(done["result"]["evaluation"].as_i64().unwrap());
    }
    let dom = rendered(&browser, &format!("{base}/#compare"), "compare-latest");
    let baseline = format!("AVG #{} as the baseline", made[0]);
    assert!(dom.contains(&baseline), "{baseline}: {dom}");
    assert_eq!(
        dom.matches("data-cdf=").count(),
        6,
        "the AVG head and the two evaluations"
    );

    // A sweep's frontier: Stage 1 and two CPT points in each of three charts, the
    // non-dominated ones marked; its jobs say what they do and how long they took.
    let sweep = json!({ "kind": "sweep", "stage1": policy, "grid": { "lambda": [1, 4] },
        "stage2": { "updates": 1, "init": "stage1", "spsa": { "perturbations": 1, "episodes": 2 }, "max_envs": 8 },
        "evaluation": { "episodes": 24, "seed_base": 77, "max_envs": 8, "peds": { "min": 11, "max": 15 } } });
    let sweep_id = app.send("POST", "/v1/jobs", &sweep).json()["id"]
        .as_i64()
        .unwrap();
    let made = app.wait_job(sweep_id, Duration::from_secs(120));
    let mut children = vec![made["result"]["stage1_job"].as_i64().unwrap()];
    children.extend(
        made["result"]["children"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c["job"].as_i64().unwrap()),
    );
    for child in children {
        assert_eq!(
            app.wait_job(child, Duration::from_secs(300))["status"],
            "succeeded"
        );
    }
    let dom = rendered(
        &browser,
        &format!("{base}/#frontier/job/{sweep_id}"),
        "frontier",
    );
    assert_eq!(dom.matches("data-point=").count(), 9, "{dom}");
    assert_eq!(
        dom.matches("data-label=").count(),
        9,
        "every point is labelled, hollow ones too: {dom}"
    );
    assert!(dom.contains("○ dominated"), "{dom}");
    assert!(dom.contains("data-frontier=\"true\""), "{dom}");
    assert!(dom.contains("CPT λ=4 p_ref=0.5 tk"), "{dom}");
    let dom = rendered(&browser, &format!("{base}/?live=0#jobs"), "jobs");
    assert!(
        dom.contains("from the Stage 1 head") && dom.contains("11–15 pedestrians"),
        "{dom}"
    );
    assert!(dom.contains("took ") && !dom.contains("ETA 0 s"), "{dom}");
    assert!(
        dom.contains(&format!("href=\"#frontier/job/{sweep_id}\"")),
        "{dom}"
    );

    // Live updates on: the jobs page subscribes to /v1/events, and a job queued after the page
    // showed its list reaches it through the stream alone. A page with an open stream never
    // finishes loading, so its DOM is read over the DevTools protocol instead of --dump-dom.
    let mut live = crate::cdp::Browser::start(&browser, &scratch("chromium-live"));
    let page = live.open(&format!("{base}/#jobs"));
    let dom = live.wait_for(&page, Duration::from_secs(30), |d| {
        d.contains("data-status=\"succeeded\"")
    });
    assert!(dom.contains("data-status=\"succeeded\""), "{dom}");
    let late = app.send("POST", "/v1/jobs", &spec).json()["id"]
        .as_i64()
        .unwrap();
    let shown = format!("data-job=\"{late}\"");
    let dom = live.wait_for(&page, Duration::from_secs(30), |d| d.contains(&shown));
    assert!(
        dom.contains(&shown),
        "job {late}, queued after the page loaded, is shown live: {dom}"
    );
    // ... and its progress follows it to the end without a reload.
    let done = format!("data-job=\"{late}\" data-status=\"succeeded\"");
    let dom = live.wait_for(&page, Duration::from_secs(60), |d| d.contains(&done));
    assert!(dom.contains(&done), "job {late} is shown finished: {dom}");

    // The form starts from the service's defaults, the configs' own.
    live.run(&page, "document.body.dataset.form = ['#job-episodes', '#job-peds', '#job-updates', '#job-optimizer', '#job-init'].map((s) => document.querySelector(s).value).join(' ');");
    let (evaluation, stage2) = (EvalConfig::default(), Stage2Config::default());
    let form = format!(
        "data-form=\"{} {} {} {} {}\"",
        evaluation.episodes,
        json!(evaluation.peds),
        stage2.updates,
        stage2.optimizer.name(),
        json!(stage2.init).as_str().unwrap()
    );
    let dom = live.wait_for(&page, Duration::from_secs(30), |d| d.contains("data-form="));
    assert!(dom.contains(&form), "{form}: {dom}");
    // Before submitting, it says what a job costs and warns of a short run from a
    // re-initialised head.
    live.run(&page, "document.querySelector('#job-episodes').value = 500; document.querySelector('#job-updates').value = 100; const k = document.querySelector('#job-kind'); k.value = 'stage2'; k.dispatchEvent(new Event('change', { bubbles: true }));");
    let dom = live.wait_for(&page, Duration::from_secs(30), |d| {
        d.contains("training and validation")
    });
    assert!(
        dom.contains("26,880 training and validation, 500 test")
            && dom.contains("<li>the head is re-initialised"),
        "{dom}"
    );

    // The baseline is the evaluation ticked first, not the first in the (newest first) list.
    let page = live.open(&format!("{base}/#compare/{}", ids[0]));
    live.wait_for(&page, Duration::from_secs(30), |d| {
        d.contains("data-ready=\"compare/")
    });
    let click = |id: i64| {
        format!("document.querySelector('#compare-picks input[value=\"{id}\"]').click();")
    };
    live.run(
        &page,
        &format!(
            "{}{}{}document.querySelector('#compare-go').click();",
            click(ids[0]),
            click(ids[1]),
            click(ids[0])
        ),
    );
    let vs_second = format!("#{} (95 % bootstrap CI)", ids[1]);
    let dom = live.wait_for(&page, Duration::from_secs(30), |d| d.contains(&vs_second));
    assert!(
        dom.contains(&vs_second),
        "ticked first, {} is the baseline: {dom}",
        ids[1]
    );
    assert!(dom.contains("· the baseline"), "{dom}");
}
