//! The direct engine: the contract's Conv/ReLU/Gemm family as im2col + packed matrix products
//! (AVX-512 or AVX2 kernels where the CPU has them), in pure Rust, bit-identical across batch
//! sizes, threads and CPUs (the `cptrl-kernels` crate).
//!
//! Why it exists: tract ran the paper net at 0.25–0.36× onnxruntime on this project's 2-core
//! machines (benches/README.md, "Inference engines"). A graph is taken only when it is
//! exactly that family ([`plan::read`]), and every load checks its answers against tract's on
//! random observations before it serves one (`direct_checked` in the crate root); anything else
//! runs on tract.
//!
//! Layout: the convolutions run per observation on `[H, W, C]` activations (the first reads
//! the observation as it came, `[C, H, W]`, through its window offsets) so one im2col row is
//! `kh` contiguous runs; the flatten is free (the first dense layer's rows are permuted at
//! load to read `[H, W, C]` order); the dense layers run over the whole batch. A batch of one
//! splits each large convolution's output positions over the threads; a larger batch spreads
//! its observations over them. A large dense layer splits its columns over the threads at any
//! batch, so each thread reads its share of the weights once.

pub mod plan;

use cptrl_kernels as kernels;

use std::cell::RefCell;

use rayon::prelude::*;

use self::plan::{Plan, Step, Unsupported};
use super::PolicyError;
use super::contract::ModelFile;
use super::engine::{InferenceEngine, Outputs};

/// Convolutions (at batch 1) and dense layers with fewer multiply-adds than this run on one
/// thread: below it, waking a second thread costs more than it saves.
const SPLIT_MACS: usize = 1 << 20;

thread_local! {
    /// Per-thread scratch: im2col rows, two activations and the transposed input (reused across
    /// calls and engines).
    static SCRATCH: RefCell<[Vec<f32>; 4]> =
        const { RefCell::new([Vec::new(), Vec::new(), Vec::new(), Vec::new()]) };
}

/// A model the direct engine runs.
pub struct DirectEngine {
    plan: Plan,
    threads: usize,
    kernel: kernels::Kernel,
}

impl DirectEngine {
    /// Reads `file`'s graph into a plan, or says why it is not one this engine runs.
    pub fn plan(file: &ModelFile) -> Result<Self, Unsupported> {
        let graph = file.graph()?;
        let plan = plan::read(graph, file.chw())?;
        Ok(Self {
            plan,
            threads: rayon::current_num_threads().max(1),
            kernel: kernels::Kernel::detect(),
        })
    }

    /// The convolution chain on one observation, into `out` (the chain's flat output).
    fn chain_one(&self, x: &[f32], out: &mut [f32], scratch: &mut [Vec<f32>; 4]) {
        let [col, cur, next, hwc] = scratch;
        let convs = &self.plan.convs;
        if convs.is_empty() {
            kernels::to_hwc(x, self.plan.input_chw, hwc);
            out.copy_from_slice(hwc);
            return;
        }
        // The first convolution reads the observation in its own `[C, H, W]` layout.
        for (i, conv) in convs.iter().enumerate() {
            let input: &[f32] = if i == 0 { x } else { cur };
            if i + 1 == convs.len() {
                kernels::conv_rows(self.kernel, conv, input, 0..conv.positions(), out, col);
            } else {
                next.resize(conv.out_len(), 0.0);
                kernels::conv_rows(self.kernel, conv, input, 0..conv.positions(), next, col);
                std::mem::swap(cur, next);
            }
        }
    }

    /// The chain on one observation, each large convolution's positions split over the
    /// threads.
    fn chain_split(&self, x: &[f32], out: &mut [f32]) {
        let convs = &self.plan.convs;
        if convs.is_empty() {
            let mut hwc = vec![];
            kernels::to_hwc(x, self.plan.input_chw, &mut hwc);
            out.copy_from_slice(&hwc);
            return;
        }
        let mut cur = vec![];
        for (i, conv) in convs.iter().enumerate() {
            let last = i + 1 == convs.len();
            let mut next = if last {
                vec![]
            } else {
                vec![0.0; conv.out_len()]
            };
            // The first convolution reads the observation as it came, `[C, H, W]`.
            let input: &[f32] = if i == 0 { x } else { &cur };
            let dst: &mut [f32] = if last { &mut *out } else { &mut next };
            self.conv_split(conv, input, dst);
            cur = next;
        }
    }

    fn conv_split(&self, conv: &kernels::Conv, input: &[f32], dst: &mut [f32]) {
        let positions = conv.positions();
        if conv.out_len() * conv.k() < SPLIT_MACS || self.threads == 1 {
            SCRATCH.with_borrow_mut(|s| {
                kernels::conv_rows(self.kernel, conv, input, 0..positions, dst, &mut s[0])
            });
            return;
        }
        let per = positions.div_ceil(self.threads);
        dst.par_chunks_mut(per * conv.out_c)
            .enumerate()
            .for_each(|(t, rows)| {
                let range = t * per..((t + 1) * per).min(positions);
                SCRATCH.with_borrow_mut(|s| {
                    kernels::conv_rows(self.kernel, conv, input, range, rows, &mut s[0])
                });
            });
    }

    fn step(&self, step: &Step, vals: &mut [Vec<f32>], n: usize) {
        let (input, output) = match step {
            Step::Dense(d) => (d.input, d.output),
            Step::AddBias { input, output, .. } | Step::Relu { input, output } => (*input, *output),
        };
        let mut y = std::mem::take(&mut vals[output]);
        let x = &vals[input];
        match step {
            Step::Dense(d) => {
                if self.threads > 1 && n * d.k * d.n >= SPLIT_MACS {
                    self.kernel
                        .matmul_parallel(n, x, &d.weight, &mut y, self.threads);
                } else {
                    self.kernel.matmul(n, x, &d.weight, &mut y);
                }
                kernels::bias_relu(&mut y, d.bias.as_deref(), d.relu);
            }
            Step::AddBias { bias, .. } => {
                y.copy_from_slice(x);
                kernels::bias_relu(&mut y, Some(bias), false);
            }
            Step::Relu { .. } => {
                y.copy_from_slice(x);
                kernels::bias_relu(&mut y, None, true);
            }
        }
        vals[output] = y;
    }
}

impl InferenceEngine for DirectEngine {
    fn run(&self, obs: &[f32], n: usize) -> Result<Outputs, PolicyError> {
        let len = self.plan.input_len;
        if obs.len() != n * len {
            return Err(PolicyError::Input(format!(
                "expected {n} observations of {len} values, got {} values",
                obs.len()
            )));
        }
        let mut vals: Vec<Vec<f32>> = self.plan.lens.iter().map(|l| vec![0.0; n * l]).collect();
        let flat = self.plan.lens[0];
        if n == 1 {
            self.chain_split(obs, &mut vals[0]);
        } else {
            vals[0]
                .par_chunks_mut(flat)
                .zip(obs.par_chunks(len))
                .for_each(|(out, x)| {
                    SCRATCH.with_borrow_mut(|s| self.chain_one(x, out, s));
                });
        }
        for step in &self.plan.steps {
            self.step(step, &mut vals, n);
        }
        // Copies, not moves: one value may be two outputs.
        let [logits, value, features] = self.plan.outputs.map(|id| vals[id].clone());
        Ok(Outputs {
            n,
            logits,
            value,
            features,
        })
    }

    fn name(&self) -> &'static str {
        "direct"
    }
}
