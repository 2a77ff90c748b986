//! `cptrl bench engine`: each inference engine on one model at the given batch sizes, beside
//! PyPI onnxruntime driven from Python on the same file in the same run (the reference
//! users compare against), as ratios.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use prost::Message;

use cptrl_policy::build::{CnnSpec, CnnWeights, HeadStyle, to_onnx};
use cptrl_policy::contract::standard_metadata;
use cptrl_policy::{EngineKind, Lineage, Policy};

pub struct EngineBench<'a> {
    /// `paper` (random weights), `cpu` (the shipped Stage 1 model) or an ONNX file.
    pub model: &'a str,
    pub batches: &'a [usize],
    pub engines: &'a [EngineKind],
    pub seconds: f64,
    /// The Python reference script; none skips it.
    pub reference: Option<&'a Path>,
}

/// The model's bytes and a file holding them (for the Python reference).
fn model_file(model: &str) -> Result<(Vec<u8>, PathBuf)> {
    let path = match model {
        "paper" => {
            let proto = to_onnx(
                &CnnWeights::random(&CnnSpec::paper(), 0),
                HeadStyle::Gemm,
                &standard_metadata(&cptrl_sim::ScenarioConfig::default(), &Lineage::default())?,
            );
            let path =
                std::env::temp_dir().join(format!("cptrl-bench-paper-{}.onnx", std::process::id()));
            std::fs::write(&path, proto.encode_to_vec())?;
            path
        }
        "cpu" => Path::new(env!("CARGO_MANIFEST_DIR")).join("models/stage1-cpu.onnx"),
        file => PathBuf::from(file),
    };
    let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
    Ok((bytes, path))
}

/// Samples/s of `policy`'s engine at `batch`, over `seconds` after one warm-up call.
fn rate(policy: &Policy, batch: usize, seconds: f64) -> Result<f64> {
    let len: usize = policy.file.describe().observation.iter().product();
    let obs: Vec<f32> = (0..batch * len).map(|i| (i % 13) as f32 / 13.0).collect();
    policy.engine.run(&obs, batch)?;
    let (start, mut samples) = (Instant::now(), 0usize);
    while start.elapsed().as_secs_f64() < seconds {
        policy.engine.run(&obs, batch)?;
        samples += batch;
    }
    Ok(samples as f64 / start.elapsed().as_secs_f64())
}

/// The reference's samples/s per batch size.
fn reference(script: &Path, file: &Path, batches: &[usize], seconds: f64) -> Result<Vec<f64>> {
    let list: Vec<String> = batches.iter().map(|b| b.to_string()).collect();
    let out = std::process::Command::new("python3")
        .arg(script)
        .arg(file)
        .args([
            "--batch",
            &list.join(","),
            "--seconds",
            &seconds.to_string(),
        ])
        .args(["--threads", &rayon::current_num_threads().to_string()])
        .output()
        .context("running python3")?;
    if !out.status.success() {
        bail!(
            "{}: {}",
            script.display(),
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l)?;
            v["samples_per_s"].as_f64().context("no samples_per_s")
        })
        .collect()
}

pub fn run(b: EngineBench<'_>) -> Result<()> {
    let (bytes, file) = model_file(b.model)?;
    // The reference runs before and after the engines; their mean is the baseline, and the
    // two say how noisy the machine was.
    let before = match b.reference {
        Some(script) => Some(reference(script, &file, b.batches, b.seconds)?),
        None => None,
    };
    let mut rows = vec![];
    for &kind in b.engines {
        let policy = match Policy::from_bytes_with(&bytes, kind) {
            Ok(p) => p,
            Err(e) => {
                println!(
                    "{}",
                    serde_json::json!({"engine": kind.name(), "unavailable": e.to_string()})
                );
                continue;
            }
        };
        for &batch in b.batches {
            rows.push((
                policy.engine.name(),
                batch,
                rate(&policy, batch, b.seconds)?,
            ));
        }
    }
    let after = match b.reference {
        Some(script) => Some(reference(script, &file, b.batches, b.seconds)?),
        None => None,
    };
    for (engine, batch, samples_per_s) in rows {
        let k = b
            .batches
            .iter()
            .position(|&x| x == batch)
            .expect("a listed batch");
        let mut line = serde_json::json!({"model": b.model, "engine": engine, "batch": batch,
            "threads": rayon::current_num_threads(), "samples_per_s": samples_per_s});
        if let (Some(x), Some(y)) = (&before, &after) {
            let base = (x[k] + y[k]) / 2.0;
            line["onnxruntime_python_samples_per_s"] = serde_json::json!([x[k], y[k]]);
            line["ratio"] = serde_json::json!(samples_per_s / base);
        }
        println!("{line}");
    }
    if b.model == "paper" {
        let _ = std::fs::remove_file(&file);
    }
    Ok(())
}
