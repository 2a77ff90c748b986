//! The `cptrl` binary as a user runs it.

use std::io::Write;
use std::process::{Command, Stdio};

fn cptrl() -> Command {
    Command::new(env!("CARGO_BIN_EXE_cptrl"))
}

/// Runs `cptrl args` with `input` on its stdin; returns what it did.
fn with_stdin(args: &[&str], input: &str) -> std::process::Output {
    let mut child = cptrl()
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(input.as_bytes())
        .unwrap();
    child.wait_with_output().unwrap()
}

/// Runs `cmd`, asserting success (with its stderr on failure), and returns its stdout.
#[track_caller]
fn succeed(cmd: &mut Command) -> Vec<u8> {
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out.stdout
}

#[test]
fn sim_run_prints_the_outcome_and_writes_pictures_and_trajectories() {
    let dir = tempdir();
    let (png, traj) = (dir.join("ep.png"), dir.join("traj.json"));
    let out = cptrl()
        .args([
            "sim", "run", "--seed", "5", "--peds", "11-15", "--policy", "greedy", "--render",
        ])
        .arg(&png)
        .arg("--trajectory")
        .arg(&traj)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let outcome: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!((11..=15).contains(&outcome["peds"].as_u64().unwrap()));
    let steps = outcome["steps"].as_u64().unwrap() as usize;
    let t: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&traj).unwrap()).unwrap();
    assert_eq!(
        t["steps"].as_array().unwrap().len(),
        steps + 1,
        "reset plus one entry per step"
    );
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
}

#[test]
fn bad_arguments_exit_non_zero_with_a_message() {
    let out = cptrl()
        .args(["sim", "run", "--peds", "15-11"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("15-11"));
    let dir = tempdir();
    let cfg = dir.join("bad.json");
    std::fs::write(&cfg, r#"{"dt_s": 0}"#).unwrap();
    let out = cptrl()
        .args(["sim", "run", "--config"])
        .arg(&cfg)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("dt_s"));
}

#[test]
fn orca_replay_reads_states_and_prints_velocities() {
    let case = r#"{"agents": [{"position": [0, 0], "velocity": [0, 0], "pref_velocity": [3, 4], "radius_m": 0.3, "max_speed_mps": 1}]}"#;
    let out = with_stdin(&["orca", "replay"], &format!("{case}\n{case}\n"));
    assert!(out.status.success());
    let lines: Vec<serde_json::Value> = String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 2);
    let v = &lines[0]["velocities"][0];
    assert!(
        (v[0].as_f64().unwrap() - 0.6).abs() < 1e-6 && (v[1].as_f64().unwrap() - 0.8).abs() < 1e-6
    );
}

#[test]
fn orca_circle_completes() {
    // Small symmetric circles deadlock in the middle, in RVO2 as here; 100 agents on 60 m do not.
    let out = cptrl()
        .args(["orca", "circle", "-n", "100", "--radius", "60"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let last = String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .last()
        .unwrap()
        .to_owned();
    let last: serde_json::Value = serde_json::from_str(&last).unwrap();
    // Every agent ends within its 1.5 m radius of the antipode of where it started (the
    // example computes in f32, so its start and goal differ from these f64 ones by ~1e-5 m).
    for (i, p) in last["positions"].as_array().unwrap().iter().enumerate() {
        let a = i as f64 * std::f64::consts::TAU / 100.0;
        let (gx, gy) = (-60.0 * a.cos(), -60.0 * a.sin());
        let d =
            ((p[0].as_f64().unwrap() - gx).powi(2) + (p[1].as_f64().unwrap() - gy).powi(2)).sqrt();
        assert!(d <= 1.5 + 1e-4, "agent {i} is {d} m from its goal");
    }
}

/// A fresh directory under the target dir (kept for inspection; cargo clean removes it).
fn tempdir() -> std::path::PathBuf {
    static N: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!(
        "cli-{}-{}",
        std::process::id(),
        N.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
    ));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn risk_reports_measures_of_piped_samples() {
    let out = with_stdin(
        &["risk", "--measure", "cvar:0.25"],
        "3\n-1\n4\n1\n-5\n9\n2\n6\n",
    );
    assert!(out.status.success());
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    // Hand-worked: the lowest quarter of (−5, −1, 1, 2, 3, 4, 6, 9) is (−5, −1).
    assert_eq!(r["measure"]["value"], -3.0);
    assert_eq!(r["mean"]["mean"], 2.375);

    let out = with_stdin(&["risk"], r#"{"samples": [100, -100], "reference": 0}"#);
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    // Tversky & Kahneman (1992): (100, ½; −100, ½) ≈ −34.5743.
    assert!((r["measure"]["value"].as_f64().unwrap() + 34.5743).abs() < 5e-4);

    let out = with_stdin(&["risk"], "1\nnot-a-number\n");
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("line 2"));
}

/// The whole two-stage workflow from the command line, tiny: train, inspect, retrain the head,
/// evaluate the child.
#[test]
fn train_then_stage2_then_evaluate() {
    let dir = tempdir();
    let (stage1, stage2) = (dir.join("s1.onnx"), dir.join("s2.onnx"));
    succeed(
        cptrl()
            .args(["train", "--preset", "tiny", "--steps", "512", "--out"])
            .arg(&stage1),
    );
    assert!(dir.join("s1.onnx.curve.jsonl").exists());
    let info: serde_json::Value =
        serde_json::from_slice(&succeed(cptrl().args(["policy", "inspect"]).arg(&stage1))).unwrap();
    assert_eq!(info["lineage"]["stage"], "stage1");
    let args = [
        "stage2",
        "--objective",
        "cvar:0.25",
        "--updates",
        "2",
        "--perturbations",
        "2",
        "--episodes",
        "3",
        "--policy",
    ];
    succeed(cptrl().args(args).arg(&stage1).arg("--out").arg(&stage2));
    let out = succeed(
        cptrl()
            .args(["evaluate", "--episodes", "6", "--peds", "11-15", "--policy"])
            .arg(&stage2),
    );
    let report: serde_json::Value = serde_json::from_slice(&out).unwrap();
    assert_eq!(report["summary"]["rewards"]["episodes"], 6);
    let info: serde_json::Value =
        serde_json::from_slice(&succeed(cptrl().args(["policy", "inspect"]).arg(&stage2))).unwrap();
    assert_eq!(info["lineage"]["stage"], "stage2");
    assert_eq!(info["lineage"]["objective"]["alpha"], 0.25);
}

/// `cptrl evaluate --obstacles-from` runs the shipped model among a preset's obstacles, on the
/// same seeds, and says so in its report; obstacles that do not fit are refused by name.
#[test]
fn evaluate_among_a_presets_obstacles() {
    let root = env!("CARGO_MANIFEST_DIR");
    let model = format!("{root}/models/stage1-cpu.onnx");
    let run = |extra: &[&str]| {
        let mut cmd = cptrl();
        cmd.args([
            "evaluate",
            "--episodes",
            "8",
            "--seed-base",
            "5",
            "--policy",
            &model,
        ]);
        cmd.args(extra).output().unwrap()
    };
    let open = run(&[]);
    let pillars = format!("{root}/configs/scenarios/pillars.json");
    let among = run(&["--obstacles-from", &pillars]);
    assert!(
        among.status.success(),
        "{}",
        String::from_utf8_lossy(&among.stderr)
    );
    let report = |o: &std::process::Output| -> serde_json::Value {
        serde_json::from_slice(&o.stdout).unwrap()
    };
    let (open, among) = (report(&open), report(&among));
    assert_eq!(among["config"]["obstacles"].as_array().unwrap().len(), 9);
    assert!(open["config"].get("obstacles").is_none());
    assert_ne!(open["summary"], among["summary"]);

    // The corridor brings its arena and route along with its walls.
    let corridor = format!("{root}/configs/scenarios/corridor.json");
    let along = report(&run(&["--scene-from", &corridor]));
    assert_eq!(along["config"]["route"]["kind"], "across", "{along}");
    assert_eq!(along["config"]["arena"]["shape"], "square", "{along}");

    let dir = tempdir();
    let bad = dir.join("bad.json");
    std::fs::write(
        &bad,
        r#"{"obstacles": [[[4.9, -0.2], [5.3, -0.2], [5.3, 0.2]]]}"#,
    )
    .unwrap();
    let refused = run(&["--obstacles-from", bad.to_str().unwrap()]);
    assert!(!refused.status.success());
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(err.contains("obstacle 0"), "{err}");
}

/// `train --init-from` starts from the given run's network: with a learning rate too small to
/// move any f32 weight, the run ends with the source's weights bit for bit, where the same run
/// without it ends with its own random initialisation's.
#[test]
fn train_init_from_starts_from_the_given_network() {
    let dir = tempdir();
    let train = |out: &str, extra: &[&str]| {
        let out = dir.join(out);
        succeed(
            cptrl()
                .args(["train", "--preset", "tiny", "--steps", "512", "--out"])
                .arg(&out)
                .args(extra),
        );
        let text = std::fs::read_to_string(format!("{}.checkpoint.json", out.display())).unwrap();
        serde_json::from_str::<serde_json::Value>(&text).unwrap()["weights"].clone()
    };
    let source = train("a.onnx", &[]);
    let still = dir.join("still.json");
    std::fs::write(&still, r#"{"lr": 1e-30, "eval_every": 0}"#).unwrap();
    let still = still.to_str().unwrap();
    let from = format!("{}/a.onnx.checkpoint.json", dir.display());
    let tuned = train("b.onnx", &["--config", still, "--init-from", &from]);
    assert_eq!(tuned, source);
    let fresh = train("c.onnx", &["--config", still]);
    assert_ne!(fresh, source);
}

/// `cptrl stage2` killed with SIGKILL mid-run and started again ends with the same file, byte
/// for byte, as a run never stopped — for SPSA and the likelihood ratio, validation included.
#[test]
fn a_sigkilled_stage2_resumes_to_the_same_bytes_with_either_optimiser() {
    use crate::fixtures::{Naming, tiny_model};
    use cptrl::policy::build::HeadStyle;
    let dir = tempdir();
    let policy = dir.join("tiny.onnx");
    std::fs::write(&policy, tiny_model(7, Naming::PyTorch, HeadStyle::Gemm)).unwrap();
    for (optimizer, extra) in [
        ("spsa", ["--perturbations", "2", "--episodes", "4"]),
        ("likelihood_ratio", ["--episodes", "8", "--lr", "0.05"]),
    ] {
        let run = |out: &std::path::Path| {
            let mut c = cptrl();
            c.args([
                "stage2",
                "--objective",
                "cpt",
                "--optimizer",
                optimizer,
                "--updates",
                "80",
            ])
            .args([
                "--peds",
                "0",
                "--checkpoint-every",
                "1",
                "--validation-every",
                "20",
            ])
            .args(["--validation-episodes", "16"])
            .args(extra)
            .arg("--policy")
            .arg(&policy)
            .arg("--out")
            .arg(out)
            .stdout(Stdio::null())
            .stderr(Stdio::null());
            c
        };
        let (straight, killed) = (
            dir.join(format!("{optimizer}-a.onnx")),
            dir.join(format!("{optimizer}-b.onnx")),
        );
        assert!(run(&straight).status().unwrap().success());
        let mut child = run(&killed).spawn().unwrap();
        let checkpoint = dir.join(format!("{optimizer}-b.onnx.checkpoint.json"));
        let t = std::time::Instant::now();
        let done = |p: &std::path::Path| -> u64 {
            std::fs::read(p)
                .ok()
                .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
                .and_then(|v| v["state"]["iteration"].as_u64())
                .unwrap_or(0)
        };
        while done(&checkpoint) < 20 {
            assert!(
                t.elapsed() < std::time::Duration::from_secs(120),
                "no progress"
            );
            std::thread::sleep(std::time::Duration::from_millis(2));
        }
        child.kill().unwrap(); // SIGKILL: no checkpoint on the way out
        child.wait().unwrap();
        let at = done(&checkpoint);
        assert!(
            !killed.exists() && at < 80,
            "{optimizer}: the run ended before the kill"
        );
        assert!(run(&killed).status().unwrap().success());
        assert_eq!(
            std::fs::read(&killed).unwrap(),
            std::fs::read(&straight).unwrap(),
            "{optimizer}: killed at update {at} and resumed, the file differs"
        );
    }
}
