//! Reading a policy graph into the direct engine's plan: a chain of convolutions (per
//! observation) followed by dense layers (per batch). Anything outside that family is
//! [`Unsupported`], and the caller falls back to tract.

use std::collections::HashMap;

use tract_onnx::pb;

use crate::contract::{INPUT, OUT_FEATURES, OUT_LOGITS, OUT_VALUE, initializer_values};
use cptrl_kernels::{Conv, ConvShape, Packed};

/// Why a graph is not one the direct engine runs (tract runs it instead).
#[derive(Debug, thiserror::Error)]
pub enum Unsupported {
    /// A node, shape or value outside the engine's family.
    #[error("{0}")]
    Graph(String),
    /// The model itself could not be read.
    #[error(transparent)]
    Model(#[from] crate::PolicyError),
}

fn unsupported(msg: impl Into<String>) -> Unsupported {
    Unsupported::Graph(msg.into())
}

/// `y = x · W (+ b) (then ReLU)` over a batch of rows.
#[derive(Clone, Debug)]
pub struct Dense {
    pub input: usize,
    pub output: usize,
    pub k: usize,
    pub n: usize,
    /// `[k, n]`, rows in the order the input value is stored.
    pub weight: Packed,
    pub bias: Option<Vec<f32>>,
    pub relu: bool,
}

/// A step over whole-batch flat values.
#[derive(Clone, Debug)]
pub enum Step {
    Dense(Dense),
    /// `y = x + b` (b broadcast over rows).
    AddBias {
        input: usize,
        output: usize,
        bias: Vec<f32>,
    },
    Relu {
        input: usize,
        output: usize,
    },
}

/// The whole graph: the per-observation convolution chain, then steps over flat values. Value
/// 0 is the chain's output (flattened); the others are numbered as the steps define them.
#[derive(Clone, Debug)]
pub struct Plan {
    pub input_len: usize,
    /// The graph's input `[C, H, W]`.
    pub input_chw: [usize; 3],
    pub convs: Vec<Conv>,
    /// Lengths of the flat values (per row).
    pub lens: Vec<usize>,
    pub steps: Vec<Step>,
    /// Values holding logits, value and features.
    pub outputs: [usize; 3],
}

/// A value while the graph is read: an activation still in the chain, or a flat one.
#[derive(Clone, Copy, Debug)]
enum Val {
    /// The output of the chain so far: `(c, h, w)`, stored `[H, W, C]`.
    Spatial(usize, usize, usize),
    /// The flattening of the chain's output; `Some((c, h, w))` when its order is `[H, W, C]`
    /// rather than ONNX's `[C, H, W]` (the next dense layer's rows are permuted to match).
    Flat(usize, Option<(usize, usize, usize)>),
}

struct Reader<'a> {
    inits: HashMap<&'a str, &'a pb::TensorProto>,
    constants: HashMap<&'a str, &'a pb::TensorProto>,
    consumers: HashMap<&'a str, usize>,
    graph_outputs: Vec<&'a str>,
    vals: HashMap<String, (Val, usize)>,
    plan: Plan,
}

fn attr<'a>(node: &'a pb::NodeProto, name: &str) -> Option<&'a pb::AttributeProto> {
    node.attribute.iter().find(|a| a.name == name)
}

fn ints_or(node: &pb::NodeProto, name: &str, default: &[i64]) -> Vec<i64> {
    attr(node, name).map_or(default.to_vec(), |a| a.ints.clone())
}

fn int_or(node: &pb::NodeProto, name: &str, default: i64) -> i64 {
    attr(node, name).map_or(default, |a| a.i)
}

fn float_or(node: &pb::NodeProto, name: &str, default: f32) -> f32 {
    attr(node, name).map_or(default, |a| a.f)
}

/// Reads `graph` (already validated by the contract for an input `[N, c, h, w]`).
pub fn read(graph: &pb::GraphProto, chw: [usize; 3]) -> Result<Plan, Unsupported> {
    let mut consumers: HashMap<&str, usize> = HashMap::new();
    for node in &graph.node {
        for i in &node.input {
            *consumers.entry(i.as_str()).or_default() += 1;
        }
    }
    let mut r = Reader {
        inits: graph
            .initializer
            .iter()
            .map(|t| (t.name.as_str(), t))
            .collect(),
        constants: HashMap::new(),
        consumers,
        graph_outputs: graph.output.iter().map(|o| o.name.as_str()).collect(),
        vals: HashMap::new(),
        plan: Plan {
            input_len: chw.iter().product(),
            input_chw: chw,
            convs: vec![],
            lens: vec![],
            steps: vec![],
            outputs: [0; 3],
        },
    };
    r.vals
        .insert(INPUT.to_string(), (Val::Spatial(chw[0], chw[1], chw[2]), 0));
    let mut i = 0;
    while i < graph.node.len() {
        let node = &graph.node[i];
        let next_relu = graph.node.get(i + 1).filter(|n| r.fuses_relu(node, n));
        // A fused ReLU is skipped: its output is the fused node's.
        i += if r.node(node, next_relu)? { 2 } else { 1 };
    }
    for (k, name) in [OUT_LOGITS, OUT_VALUE, OUT_FEATURES]
        .into_iter()
        .enumerate()
    {
        match r.vals.get(name) {
            Some((Val::Flat(..), id)) => r.plan.outputs[k] = *id,
            _ => return Err(unsupported(format!("output {name:?} is not a flat value"))),
        }
    }
    if r.plan.lens.is_empty() {
        return Err(unsupported("no dense layer"));
    }
    Ok(r.plan)
}

impl<'a> Reader<'a> {
    /// Whether `next` is a ReLU of `node`'s only output that nothing else reads.
    fn fuses_relu(&self, node: &pb::NodeProto, next: &pb::NodeProto) -> bool {
        next.op_type == "Relu"
            && node.output.len() == 1
            && next.input.len() == 1
            && next.output.len() == 1
            && next.input[0] == node.output[0]
            && self.consumers.get(node.output[0].as_str()) == Some(&1)
            && !self.graph_outputs.contains(&node.output[0].as_str())
            && matches!(node.op_type.as_str(), "Conv" | "Gemm" | "MatMul")
    }

    fn get(&self, name: &str) -> Result<(Val, usize), Unsupported> {
        self.vals
            .get(name)
            .copied()
            .ok_or_else(|| unsupported(format!("value {name:?} is not computed by the chain")))
    }

    fn weights(&self, name: &str) -> Result<(Vec<usize>, Vec<f32>), Unsupported> {
        let t = self
            .inits
            .get(name)
            .or_else(|| self.constants.get(name))
            .ok_or_else(|| unsupported(format!("{name:?} is not a constant")))?;
        let dims = t
            .dims
            .iter()
            .map(|&d| usize::try_from(d).map_err(|_| unsupported("negative dimension")))
            .collect::<Result<_, _>>()?;
        let values = initializer_values(t)?;
        Ok((dims, values))
    }

    fn flat(&mut self, name: &str, len: usize, perm: Option<(usize, usize, usize)>) -> usize {
        let id = self.plan.lens.len();
        self.plan.lens.push(len);
        self.vals
            .insert(name.to_string(), (Val::Flat(len, perm), id));
        id
    }

    /// Reads one node; true when it absorbed the ReLU `relu` that follows it.
    fn node(
        &mut self,
        node: &'a pb::NodeProto,
        relu: Option<&pb::NodeProto>,
    ) -> Result<bool, Unsupported> {
        let inputs = match node.op_type.as_str() {
            "Conv" | "Gemm" | "MatMul" | "Add" => 2,
            "Identity" | "Flatten" | "Relu" => 1,
            _ => 0,
        };
        // The reader indexes inputs and outputs directly: arity is checked here, once.
        if node.input.len() < inputs || node.output.is_empty() {
            return Err(unsupported(format!(
                "op {} with {} inputs and {} outputs",
                node.op_type,
                node.input.len(),
                node.output.len()
            )));
        }
        let out = |k: usize| node.output.get(k).map(String::as_str).unwrap_or("");
        let relu_out = relu.map(|n| n.output[0].as_str());
        match node.op_type.as_str() {
            "Constant" => {
                let t = attr(node, "value")
                    .and_then(|a| a.t.as_ref())
                    .ok_or_else(|| unsupported("Constant without a tensor value"))?;
                self.constants.insert(out(0), t);
                Ok(false)
            }
            "Identity" => {
                let v = self.get(&node.input[0])?;
                self.vals.insert(out(0).to_string(), v);
                Ok(false)
            }
            "Conv" => {
                self.conv(node, relu_out.unwrap_or(out(0)), relu.is_some())?;
                Ok(relu.is_some())
            }
            "Flatten" => {
                if int_or(node, "axis", 1) != 1 {
                    return Err(unsupported("Flatten with axis other than 1"));
                }
                match self.get(&node.input[0])? {
                    (Val::Spatial(c, h, w), id) => {
                        if !self.plan.lens.is_empty() || id != self.plan.convs.len() {
                            return Err(unsupported("a flatten off the chain"));
                        }
                        self.flat(out(0), c * h * w, Some((c, h, w)));
                    }
                    (v @ Val::Flat(..), id) => {
                        self.vals.insert(out(0).to_string(), (v, id));
                    }
                }
                Ok(false)
            }
            "Gemm" | "MatMul" => {
                self.dense(node, relu_out.unwrap_or(out(0)), relu.is_some())?;
                Ok(relu.is_some())
            }
            "Add" => {
                self.add_bias(node)?;
                Ok(false)
            }
            "Relu" => {
                let (v, input) = self.flat_input(&node.input[0])?;
                let Val::Flat(len, perm) = v else {
                    unreachable!()
                };
                let output = self.flat(out(0), len, perm);
                self.plan.steps.push(Step::Relu { input, output });
                Ok(false)
            }
            op => Err(unsupported(format!("op {op}"))),
        }
    }

    fn flat_input(&self, name: &str) -> Result<(Val, usize), Unsupported> {
        match self.get(name)? {
            v @ (Val::Flat(..), _) => Ok(v),
            _ => Err(unsupported(format!(
                "{name:?} is used before it is flattened"
            ))),
        }
    }

    fn conv(&mut self, node: &pb::NodeProto, out: &str, relu: bool) -> Result<(), Unsupported> {
        let (Val::Spatial(c, h, w), id) = self.get(&node.input[0])? else {
            return Err(unsupported("a convolution after the flatten"));
        };
        // The chain runs each convolution on the one before: no branches.
        if id != self.plan.convs.len() {
            return Err(unsupported("a convolution off the chain"));
        }
        let (dims, wt) = self.weights(&node.input[1])?;
        let [oc, ic, kh, kw] = dims[..] else {
            return Err(unsupported("convolution weight is not 4-d"));
        };
        let strides = ints_or(node, "strides", &[1, 1]);
        let pads_zero = ints_or(node, "pads", &[0, 0, 0, 0]).iter().all(|&p| p == 0);
        let dil_one = ints_or(node, "dilations", &[1, 1]).iter().all(|&d| d == 1);
        let auto_pad = attr(node, "auto_pad").map_or(&b"NOTSET"[..], |a| &a.s[..]);
        if ic != c || int_or(node, "group", 1) != 1 || !pads_zero || !dil_one {
            return Err(unsupported("a padded, dilated or grouped convolution"));
        }
        if !matches!(auto_pad, b"NOTSET" | b"VALID") || strides.len() != 2 {
            return Err(unsupported("convolution auto_pad or strides"));
        }
        let (sh, sw) = (strides[0] as usize, strides[1] as usize);
        if sh == 0 || sw == 0 || kh == 0 || kw == 0 || kh > h || kw > w {
            return Err(unsupported("convolution geometry"));
        }
        let bias = match node.input.get(2).filter(|s| !s.is_empty()) {
            Some(b) => self.weights(b)?.1,
            None => vec![0.0; oc],
        };
        if bias.len() != oc {
            return Err(unsupported("convolution bias length"));
        }
        let k = ic * kh * kw;
        let mut weight = vec![0.0f32; k * oc];
        for o in 0..oc {
            for ci in 0..ic {
                for di in 0..kh {
                    for dj in 0..kw {
                        let row = (di * kw + dj) * ic + ci;
                        weight[row * oc + o] = wt[((o * ic + ci) * kh + di) * kw + dj];
                    }
                }
            }
        }
        let shape = ConvShape {
            in_chw: [c, h, w],
            out_c: oc,
            kernel: [kh, kw],
            stride: [sh, sw],
        };
        // The first convolution reads the observation (the chain's input) as it came.
        let input_hwc = !self.plan.convs.is_empty();
        let conv = Conv::new(shape, Packed::new(&weight, k, oc), bias, relu, input_hwc)
            .ok_or_else(|| unsupported("an input over 2³² values"))?;
        let val = Val::Spatial(oc, conv.out_h, conv.out_w);
        self.plan.convs.push(conv);
        self.vals
            .insert(out.to_string(), (val, self.plan.convs.len()));
        Ok(())
    }

    fn dense(&mut self, node: &pb::NodeProto, out: &str, relu: bool) -> Result<(), Unsupported> {
        let (Val::Flat(k, perm), input) = self.flat_input(&node.input[0])? else {
            unreachable!()
        };
        let (dims, wt) = self.weights(&node.input[1])?;
        let gemm = node.op_type == "Gemm";
        let trans_b = gemm && int_or(node, "transB", 0) == 1;
        if gemm
            && (int_or(node, "transA", 0) != 0
                || float_or(node, "alpha", 1.0) != 1.0
                || float_or(node, "beta", 1.0) != 1.0)
        {
            return Err(unsupported("Gemm with transA, alpha or beta"));
        }
        let [r, c] = dims[..] else {
            return Err(unsupported("dense weight is not 2-d"));
        };
        let n = if trans_b { r } else { c };
        if (if trans_b { c } else { r }) != k {
            return Err(unsupported("dense weight does not match its input"));
        }
        // Row `q` of ours reads the input's `q`-th stored value, ONNX's `src(q)`-th.
        let src = |q: usize| match perm {
            Some((ch, h, w)) => (q % ch) * h * w + q / ch,
            None => q,
        };
        let mut weight = vec![0.0f32; k * n];
        for q in 0..k {
            let s = src(q);
            for o in 0..n {
                weight[q * n + o] = if trans_b {
                    wt[o * k + s]
                } else {
                    wt[s * n + o]
                };
            }
        }
        let bias = match node.input.get(2).filter(|s| gemm && !s.is_empty()) {
            Some(b) => {
                let (_, v) = self.weights(b)?;
                if v.len() != n {
                    return Err(unsupported("Gemm bias is not one value per output"));
                }
                Some(v)
            }
            None => None,
        };
        let output = self.flat(out, n, None);
        self.plan.steps.push(Step::Dense(Dense {
            input,
            output,
            k,
            n,
            weight: Packed::new(&weight, k, n),
            bias,
            relu,
        }));
        Ok(())
    }

    fn add_bias(&mut self, node: &pb::NodeProto) -> Result<(), Unsupported> {
        let (a, b) = (&node.input[0], &node.input[1]);
        let (x, c) = if self.vals.contains_key(a.as_str()) {
            (a, b)
        } else {
            (b, a)
        };
        let (Val::Flat(len, None), input) = self.flat_input(x)? else {
            return Err(unsupported("Add on a permuted flatten"));
        };
        let (dims, bias) = self.weights(c)?;
        if bias.len() != len || dims.iter().rev().skip(1).any(|&d| d != 1) {
            return Err(unsupported("Add of something other than a bias row"));
        }
        let output = self.flat(&node.output[0], len, None);
        self.plan.steps.push(Step::AddBias {
            input,
            output,
            bias,
        });
        Ok(())
    }
}
