//! Writing contract-conforming ONNX CNNs from weights: the exporter of trained networks and the
//! maker of test fixtures (the repository downloads no models). Also a plain reference forward
//! pass, an implementation independent of any engine, to check exports and engines against.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tract_onnx::pb;

use super::contract::{INPUT, OUT_FEATURES, OUT_LOGITS, OUT_VALUE};

/// One convolution layer: `out_channels` filters of `kernel × kernel`, stride `stride`, no padding,
/// followed by a ReLU.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ConvSpec {
    pub out_channels: usize,
    pub kernel: usize,
    pub stride: usize,
}

/// The Atari-style network of paper §5.2: convolutions with ReLUs, a rectified fully connected
/// layer (`features`), a policy head (`logits`) and a value head.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct CnnSpec {
    pub frames: usize,
    pub height_px: usize,
    pub width_px: usize,
    pub convs: Vec<ConvSpec>,
    pub features: usize,
    pub actions: usize,
}

impl CnnSpec {
    /// Paper §5.2: 126×126×4 input, convolutions 32/64/64 with kernels 12/4/3 and strides
    /// 6/2/1, a 512-unit layer, 33 actions.
    pub fn paper() -> Self {
        Self {
            frames: 4,
            height_px: 126,
            width_px: 126,
            convs: vec![
                ConvSpec {
                    out_channels: 32,
                    kernel: 12,
                    stride: 6,
                },
                ConvSpec {
                    out_channels: 64,
                    kernel: 4,
                    stride: 2,
                },
                ConvSpec {
                    out_channels: 64,
                    kernel: 3,
                    stride: 1,
                },
            ],
            features: 512,
            actions: 33,
        }
    }

    /// `(channels, height, width)` after each convolution.
    pub fn conv_shapes(&self) -> Vec<(usize, usize, usize)> {
        let (mut h, mut w) = (self.height_px, self.width_px);
        let mut shapes = vec![];
        for conv in &self.convs {
            assert!(
                h >= conv.kernel && w >= conv.kernel,
                "input too small for the kernel"
            );
            (h, w) = (
                (h - conv.kernel) / conv.stride + 1,
                (w - conv.kernel) / conv.stride + 1,
            );
            shapes.push((conv.out_channels, h, w));
        }
        shapes
    }

    /// Inputs of the fully connected layer.
    pub fn flat_len(&self) -> usize {
        self.conv_shapes()
            .last()
            .map(|&(c, h, w)| c * h * w)
            .unwrap_or(self.frames * self.height_px * self.width_px)
    }
}

/// A weight tensor: shape and row-major values.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Param {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

impl Param {
    /// The transpose of a matrix `[rows, cols]`.
    pub fn transposed(&self) -> Param {
        let (r, c) = (self.shape[0], self.shape[1]);
        Param {
            shape: vec![c, r],
            data: transpose(&self.data, r, c),
        }
    }
}

/// Transposes a row-major `rows × cols` matrix into a row-major `cols × rows` one.
pub fn transpose(data: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    (0..rows * cols)
        .map(|k| data[(k % rows) * cols + k / rows])
        .collect()
}

/// All parameters, in PyTorch's layouts: conv `[out, in, k, k]`, linear `[out, in]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CnnWeights {
    pub spec: CnnSpec,
    /// Per convolution: weight and bias.
    pub convs: Vec<(Param, Param)>,
    pub fc: (Param, Param),
    pub policy: (Param, Param),
    pub value: (Param, Param),
}

fn uniform(shape: Vec<usize>, bound: f32, rng: &mut ChaCha8Rng) -> Param {
    let n = shape.iter().product();
    Param {
        shape,
        data: (0..n).map(|_| rng.random_range(-bound..=bound)).collect(),
    }
}

impl CnnWeights {
    /// PyTorch's default initialisation: `Uniform(±1/√fan_in)` for weights and biases.
    pub fn random(spec: &CnnSpec, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut in_c = spec.frames;
        let mut convs = vec![];
        for conv in &spec.convs {
            let fan_in = in_c * conv.kernel * conv.kernel;
            let b = 1.0 / (fan_in as f32).sqrt();
            convs.push((
                uniform(
                    vec![conv.out_channels, in_c, conv.kernel, conv.kernel],
                    b,
                    &mut rng,
                ),
                uniform(vec![conv.out_channels], b, &mut rng),
            ));
            in_c = conv.out_channels;
        }
        let linear = |out: usize, inp: usize, rng: &mut ChaCha8Rng| {
            let b = 1.0 / (inp as f32).sqrt();
            (uniform(vec![out, inp], b, rng), uniform(vec![out], b, rng))
        };
        let fc = linear(spec.features, spec.flat_len(), &mut rng);
        let policy = linear(spec.actions, spec.features, &mut rng);
        let value = linear(1, spec.features, &mut rng);
        Self {
            spec: spec.clone(),
            convs,
            fc,
            policy,
            value,
        }
    }

    /// The reference forward pass of one observation `[C, H, W]`: `(logits, value, features)`.
    /// Plain loops, no engine: the independent answer exports are checked against.
    pub fn forward(&self, obs: &[f32]) -> (Vec<f32>, f32, Vec<f32>) {
        let s = &self.spec;
        let (mut x, mut c, mut h, mut w) = (obs.to_vec(), s.frames, s.height_px, s.width_px);
        for (conv, (wt, bias)) in s.convs.iter().zip(&self.convs) {
            let (oc, k, st) = (conv.out_channels, conv.kernel, conv.stride);
            let (oh, ow) = ((h - k) / st + 1, (w - k) / st + 1);
            let mut y = vec![0.0f32; oc * oh * ow];
            for o in 0..oc {
                for i in 0..oh {
                    for j in 0..ow {
                        let mut acc = bias.data[o];
                        for ci in 0..c {
                            for di in 0..k {
                                for dj in 0..k {
                                    acc += wt.data[((o * c + ci) * k + di) * k + dj]
                                        * x[(ci * h + i * st + di) * w + j * st + dj];
                                }
                            }
                        }
                        y[(o * oh + i) * ow + j] = acc.max(0.0);
                    }
                }
            }
            (x, c, h, w) = (y, oc, oh, ow);
        }
        let linear = |p: &(Param, Param), input: &[f32]| -> Vec<f32> {
            let (out, inp) = (p.0.shape[0], p.0.shape[1]);
            (0..out)
                .map(|o| {
                    p.1.data[o]
                        + (0..inp)
                            .map(|i| p.0.data[o * inp + i] * input[i])
                            .sum::<f32>()
                })
                .collect()
        };
        let features: Vec<f32> = linear(&self.fc, &x)
            .into_iter()
            .map(|v| v.max(0.0))
            .collect();
        (
            linear(&self.policy, &features),
            linear(&self.value, &features)[0],
            features,
        )
    }
}

/// How the policy head is written.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HeadStyle {
    /// `Gemm(features, W[A, F], b, transB = 1)`, as PyTorch exports `nn.Linear`.
    Gemm,
    /// `Add(MatMul(features, W[F, A]), b)`.
    MatMulAdd,
}

fn tensor(name: &str, p: &Param) -> pb::TensorProto {
    pb::TensorProto {
        name: name.into(),
        dims: p.shape.iter().map(|&d| d as i64).collect(),
        data_type: pb::tensor_proto::DataType::Float as i32,
        raw_data: p.data.iter().flat_map(|v| v.to_le_bytes()).collect(),
        ..Default::default()
    }
}

fn ints(name: &str, v: &[i64]) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: pb::attribute_proto::AttributeType::Ints as i32,
        ints: v.to_vec(),
        ..Default::default()
    }
}

fn int(name: &str, v: i64) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: pb::attribute_proto::AttributeType::Int as i32,
        i: v,
        ..Default::default()
    }
}

fn node(
    name: String,
    op: &str,
    inputs: &[&str],
    outputs: &[&str],
    attrs: Vec<pb::AttributeProto>,
) -> pb::NodeProto {
    pb::NodeProto {
        name,
        op_type: op.into(),
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: outputs.iter().map(|s| s.to_string()).collect(),
        attribute: attrs,
        ..Default::default()
    }
}

/// A float tensor value with a symbolic batch dimension `N` and the given other dimensions.
pub fn value_info(name: &str, dims: &[usize]) -> pb::ValueInfoProto {
    use pb::tensor_shape_proto::{Dimension, dimension::Value};
    let mut dim = vec![Dimension {
        value: Some(Value::DimParam("N".into())),
        ..Default::default()
    }];
    dim.extend(dims.iter().map(|&d| Dimension {
        value: Some(Value::DimValue(d as i64)),
        ..Default::default()
    }));
    pb::ValueInfoProto {
        name: name.into(),
        r#type: Some(pb::TypeProto {
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                elem_type: pb::tensor_proto::DataType::Float as i32,
                shape: Some(pb::TensorShapeProto { dim }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

/// The ONNX model of `weights`, with `metadata` as its `metadata_props`. Nodes, values and
/// initializers get cptrl's plain names (`conv0`, `conv0.weight`, `head.weight`, …); the
/// graph's structure is what `torch.onnx.export` writes for the same network.
pub fn to_onnx(
    weights: &CnnWeights,
    head: HeadStyle,
    metadata: &[(String, String)],
) -> pb::ModelProto {
    let s = &weights.spec;
    let mut parts = Parts::default();
    let x = parts.convs(weights);
    parts.dense(weights, &x);
    parts.policy_head(weights, head);
    parts.value_head(weights);
    pb::ModelProto {
        ir_version: 8,
        producer_name: "cptrl".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        opset_import: vec![pb::OperatorSetIdProto {
            domain: String::new(),
            version: 17,
        }],
        metadata_props: metadata
            .iter()
            .map(|(k, v)| pb::StringStringEntryProto {
                key: k.clone(),
                value: v.clone(),
            })
            .collect(),
        graph: Some(pb::GraphProto {
            name: "cptrl_cnn".into(),
            node: parts.nodes,
            initializer: parts.inits,
            input: vec![value_info(INPUT, &[s.frames, s.height_px, s.width_px])],
            output: vec![
                value_info(OUT_LOGITS, &[s.actions]),
                value_info(OUT_VALUE, &[1]),
                value_info(OUT_FEATURES, &[s.features]),
            ],
            ..Default::default()
        }),
        ..Default::default()
    }
}

/// A graph's nodes and initializers, in the order `to_onnx` writes them.
#[derive(Default)]
struct Parts {
    nodes: Vec<pb::NodeProto>,
    inits: Vec<pb::TensorProto>,
}

impl Parts {
    /// Each convolution and its ReLU from the input on; the last ReLU's output name.
    fn convs(&mut self, weights: &CnnWeights) -> String {
        let mut x = INPUT.to_string();
        for (i, ((wt, b), conv)) in weights.convs.iter().zip(&weights.spec.convs).enumerate() {
            let (wn, bn) = (format!("conv{i}.weight"), format!("conv{i}.bias"));
            self.inits.push(tensor(&wn, wt));
            self.inits.push(tensor(&bn, b));
            let (conv_out, relu_out) = (format!("conv{i}"), format!("relu{i}"));
            let k = conv.kernel as i64;
            let st = conv.stride as i64;
            self.nodes.push(node(
                conv_out.clone(),
                "Conv",
                &[&x, &wn, &bn],
                &[&conv_out],
                vec![
                    ints("kernel_shape", &[k, k]),
                    ints("strides", &[st, st]),
                    ints("pads", &[0, 0, 0, 0]),
                    ints("dilations", &[1, 1]),
                    int("group", 1),
                ],
            ));
            self.nodes.push(node(
                relu_out.clone(),
                "Relu",
                &[&conv_out],
                &[&relu_out],
                vec![],
            ));
            x = relu_out;
        }
        x
    }

    /// Flatten `x`, then the fully connected layer and its ReLU: the features.
    fn dense(&mut self, weights: &CnnWeights, x: &str) {
        self.nodes.push(node(
            "flatten".into(),
            "Flatten",
            &[x],
            &["flat"],
            vec![int("axis", 1)],
        ));
        self.inits.push(tensor("fc.weight", &weights.fc.0));
        self.inits.push(tensor("fc.bias", &weights.fc.1));
        self.nodes.push(node(
            "fc".into(),
            "Gemm",
            &["flat", "fc.weight", "fc.bias"],
            &["fc"],
            vec![int("transB", 1)],
        ));
        self.nodes.push(node(
            "fc_relu".into(),
            "Relu",
            &["fc"],
            &[OUT_FEATURES],
            vec![],
        ));
    }

    /// The logits from the features, as one `Gemm` or as `MatMul` + `Add`.
    fn policy_head(&mut self, weights: &CnnWeights, head: HeadStyle) {
        match head {
            HeadStyle::Gemm => {
                self.inits.push(tensor("head.weight", &weights.policy.0));
                self.inits.push(tensor("head.bias", &weights.policy.1));
                self.nodes.push(node(
                    "head".into(),
                    "Gemm",
                    &[OUT_FEATURES, "head.weight", "head.bias"],
                    &[OUT_LOGITS],
                    vec![int("transB", 1)],
                ));
            }
            HeadStyle::MatMulAdd => {
                self.inits
                    .push(tensor("head.weight", &weights.policy.0.transposed()));
                self.inits.push(tensor("head.bias", &weights.policy.1));
                self.nodes.push(node(
                    "head_mm".into(),
                    "MatMul",
                    &[OUT_FEATURES, "head.weight"],
                    &["head_mm"],
                    vec![],
                ));
                self.nodes.push(node(
                    "head_add".into(),
                    "Add",
                    &["head_mm", "head.bias"],
                    &[OUT_LOGITS],
                    vec![],
                ));
            }
        }
    }

    fn value_head(&mut self, weights: &CnnWeights) {
        self.inits.push(tensor("value.weight", &weights.value.0));
        self.inits.push(tensor("value.bias", &weights.value.1));
        self.nodes.push(node(
            "value".into(),
            "Gemm",
            &[OUT_FEATURES, "value.weight", "value.bias"],
            &[OUT_VALUE],
            vec![int("transB", 1)],
        ));
    }
}
