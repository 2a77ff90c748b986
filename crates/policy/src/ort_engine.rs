//! The onnxruntime engine, loaded at run time: from the shared library named by
//! `ORT_DYLIB_PATH`, else from the `libonnxruntime.so` of a PyPI `onnxruntime` wheel (1.31 or
//! newer) installed where Python installs packages (found by listing directories, not by
//! running Python). onnxruntime handles whole batches well, so a batch is one call,
//! parallelised by onnxruntime's own intra-op threads. Nothing is downloaded: without the
//! library this engine is simply unavailable.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use parking_lot::Mutex;

use ort::environment::Environment;
use ort::session::Session;
use ort::value::TensorRef;

use super::PolicyError;
use super::contract::{ModelFile, OUT_FEATURES, OUT_LOGITS, OUT_VALUE};
use super::engine::{InferenceEngine, Outputs};

fn err(e: impl Into<ort::Error>) -> PolicyError {
    PolicyError::Runtime {
        engine: "onnxruntime",
        cause: Box::new(e.into()),
    }
}

/// The entries of `dir` whose names start with `prefix`, sorted (none if `dir` cannot be read).
fn entries_starting(dir: &Path, prefix: &str) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return vec![];
    };
    let mut found: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with(prefix))
        })
        .collect();
    found.sort();
    found
}

/// Python prefixes where pip puts packages: a virtual environment or conda's, the user's
/// site, pyenv's versions (newest first) and the system's.
fn python_prefixes() -> Vec<PathBuf> {
    let mut prefixes: Vec<PathBuf> = ["VIRTUAL_ENV", "CONDA_PREFIX"]
        .iter()
        .filter_map(std::env::var_os)
        .map(PathBuf::from)
        .collect();
    if let Some(home) = std::env::var_os("HOME").map(PathBuf::from) {
        prefixes.push(home.join(".local"));
        prefixes.extend(
            entries_starting(&home.join(".pyenv/versions"), "")
                .into_iter()
                .rev(),
        );
    }
    prefixes.extend(["/opt/venv", "/usr/local", "/usr"].map(PathBuf::from));
    prefixes
}

/// Where the onnxruntime library is: `ORT_DYLIB_PATH`, else the first PyPI wheel's.
pub fn find_library() -> Option<PathBuf> {
    if let Some(path) = std::env::var_os("ORT_DYLIB_PATH") {
        return Some(PathBuf::from(path));
    }
    wheel_library(&python_prefixes())
}

/// The onnxruntime wheel's library under the first of `prefixes` that has one (the newest
/// Python of a prefix first).
fn wheel_library(prefixes: &[PathBuf]) -> Option<PathBuf> {
    for prefix in prefixes {
        for python in entries_starting(&prefix.join("lib"), "python3")
            .iter()
            .rev()
        {
            for packages in ["site-packages", "dist-packages"] {
                let capi = python.join(packages).join("onnxruntime/capi");
                if let Some(found) = entries_starting(&capi, "libonnxruntime.so").pop() {
                    return Some(found);
                }
            }
        }
    }
    None
}

/// Why onnxruntime is not available in this process; kept for every later call to see.
#[derive(Clone, Debug, thiserror::Error)]
pub enum OrtUnavailable {
    #[error("no libonnxruntime found: set ORT_DYLIB_PATH, or pip install onnxruntime")]
    NoLibrary,
    #[error("loading {}: {source}", path.display())]
    Load {
        path: PathBuf,
        source: std::sync::Arc<dyn std::error::Error + Send + Sync>,
    },
}

/// The process-wide onnxruntime environment, created on first use from [`find_library`].
pub fn environment() -> Result<&'static Environment, PolicyError> {
    static ENV: OnceLock<Result<Environment, OrtUnavailable>> = OnceLock::new();
    ENV.get_or_init(|| {
        let path = find_library().ok_or(OrtUnavailable::NoLibrary)?;
        let load =
            |source: std::sync::Arc<dyn std::error::Error + Send + Sync>| OrtUnavailable::Load {
                path: path.clone(),
                source,
            };
        ort::init_from(&path)
            .map_err(|e| load(std::sync::Arc::new(e)))?
            .build()
            .map_err(|e| load(std::sync::Arc::new(e)))
    })
    .as_ref()
    .map_err(|e| PolicyError::OrtUnavailable(e.clone()))
}

/// A model in onnxruntime.
pub struct OrtEngine {
    session: Mutex<Session>,
    chw: [usize; 3],
    actions: usize,
    features: usize,
}

impl OrtEngine {
    /// Loads a validated model with `threads` intra-op threads.
    pub fn new(file: &ModelFile, bytes: &[u8], threads: usize) -> Result<Self, PolicyError> {
        // Batch sizes vary per call: a memory pattern planned for one is waste for the next,
        // and the CPU arena keeps the largest batch's buffers for good (605 MB under 256
        // clients on the paper net). Plain allocations keep the footprint to what runs now.
        let cpu = ort::ep::CPU::default().with_arena_allocator(false).build();
        let session = Session::builder(environment()?)
            .map_err(err)?
            .with_intra_threads(threads)
            .map_err(err)?
            .with_memory_pattern(false)
            .map_err(err)?
            .with_execution_providers([cpu])
            .map_err(err)?
            .commit_from_memory(bytes)
            .map_err(err)?;
        Ok(Self {
            session: Mutex::new(session),
            chw: file.chw(),
            actions: file.actions(),
            features: file.features(),
        })
    }
}

impl InferenceEngine for OrtEngine {
    fn run(&self, obs: &[f32], n: usize) -> Result<Outputs, PolicyError> {
        let [c, h, w] = self.chw;
        if obs.len() != n * c * h * w {
            return Err(PolicyError::Input(format!(
                "expected {n} observations of {} values, got {}",
                c * h * w,
                obs.len()
            )));
        }
        // A view of the caller's buffer: a paper-net batch of 64 is 16 MB not copied per call.
        let input = TensorRef::from_array_view(([n, c, h, w], obs)).map_err(err)?;
        let mut session = self.session.lock();
        let out = session.run(ort::inputs!["obs" => input]).map_err(err)?;
        let take = |name: &str, per: usize| -> Result<Vec<f32>, PolicyError> {
            let (_, data) = out[name].try_extract_tensor::<f32>().map_err(err)?;
            if data.len() != n * per {
                return Err(PolicyError::Engine(format!(
                    "output {name} has {} values, expected {}",
                    data.len(),
                    n * per
                )));
            }
            Ok(data.to_vec())
        };
        Ok(Outputs {
            n,
            logits: take(OUT_LOGITS, self.actions)?,
            value: take(OUT_VALUE, 1)?,
            features: take(OUT_FEATURES, self.features)?,
        })
    }

    fn name(&self) -> &'static str {
        "onnxruntime"
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A wheel laid out as pip lays it out is found under its prefix, the newest Python's first;
    /// a prefix without one is passed over.
    #[test]
    fn the_wheels_library_is_found_by_path() {
        let root = std::env::temp_dir().join(format!("cptrl-ort-find-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let capi = |python: &str, packages: &str| {
            root.join("venv/lib")
                .join(python)
                .join(packages)
                .join("onnxruntime/capi")
        };
        for (python, packages) in [
            ("python3.10", "site-packages"),
            ("python3.11", "dist-packages"),
        ] {
            std::fs::create_dir_all(capi(python, packages)).unwrap();
            std::fs::write(capi(python, packages).join("libonnxruntime.so.1.32.0"), b"").unwrap();
        }
        std::fs::create_dir_all(root.join("empty/lib/python3.12/site-packages")).unwrap();
        let prefixes = [root.join("empty"), root.join("venv")];
        let want = capi("python3.11", "dist-packages").join("libonnxruntime.so.1.32.0");
        assert_eq!(wheel_library(&prefixes), Some(want));
        assert_eq!(wheel_library(&prefixes[..1]), None);
        std::fs::remove_dir_all(&root).unwrap();
    }
}
