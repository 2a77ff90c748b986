//! The model contract: what makes an ONNX file a cptrl policy (see `docs/MODEL_CONTRACT.md`).
//! Reading validates all of it and names what is wrong; nothing here panics on hostile bytes.

use std::collections::HashMap;

use prost::Message;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use tract_onnx::pb;

use super::PolicyError;
use super::build::transpose;
use cptrl_risk::Objective;
use cptrl_sim::{RENDERER_VERSION, ScenarioConfig, renders_like};
use locate::find_head;

mod locate;

pub const INPUT: &str = "obs";
pub const OUT_LOGITS: &str = "logits";
pub const OUT_VALUE: &str = "value";
pub const OUT_FEATURES: &str = "features";

/// Metadata keys (`metadata_props`).
pub const META_CONTRACT: &str = "cptrl.contract";
pub const META_SCENARIO: &str = "cptrl.scenario";
pub const META_RENDERER: &str = "cptrl.renderer_version";
pub const META_LINEAGE: &str = "cptrl.lineage";

/// Version of this contract, written to `cptrl.contract`.
pub const CONTRACT_VERSION: u32 = 1;

/// Files above this are refused before parsing (the paper net is ~7 MB).
pub const DEFAULT_MAX_BYTES: usize = 256 << 20;

/// Operators a conforming CNN may use: what PyTorch exports for conv/linear/activation stacks
/// (including the Shape/Gather/Concat/Reshape spelling of a flatten) and input scaling.
const ALLOWED_OPS: &[&str] = &[
    "Conv",
    "Relu",
    "LeakyRelu",
    "Elu",
    "Tanh",
    "Sigmoid",
    "Flatten",
    "Reshape",
    "Gemm",
    "MatMul",
    "Add",
    "Sub",
    "Mul",
    "Div",
    "Identity",
    "Constant",
    "Shape",
    "Gather",
    "Unsqueeze",
    "Squeeze",
    "Concat",
    "Cast",
    "MaxPool",
    "AveragePool",
    "BatchNormalization",
    "Transpose",
];

/// Where the policy head's parameters sit and how they are laid out.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct HeadLocation {
    pub weight: String,
    pub bias: String,
    /// True when the weight is stored `[A, F]` (Gemm with transB = 1, PyTorch's `nn.Linear`);
    /// false for `[F, A]`.
    pub transposed: bool,
}

/// Where a model came from: written by Stage 2 (and Stage 1) into `cptrl.lineage`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Lineage {
    /// SHA-256 of the parent ONNX file, for a retrained head.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parent_sha256: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub objective: Option<Objective>,
    /// The settings that produced the model (Stage 1 or Stage 2), as JSON.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub settings: Option<serde_json::Value>,
    /// `stage1`, `stage2`, or whatever produced the file.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub stage: String,
}

/// A validated policy file: its protobuf, identity and everything a caller needs to know.
#[derive(Clone, Debug)]
pub struct ModelFile {
    proto: pb::ModelProto,
    /// Hex SHA-256 of the bytes.
    sha256: String,
    frames: usize,
    height_px: usize,
    width_px: usize,
    actions: usize,
    features: usize,
    head: HeadLocation,
    /// The scenario the model was trained for (metadata), or the paper's defaults with the
    /// model's observation size when the file does not say.
    scenario: ScenarioConfig,
    scenario_from_metadata: bool,
    lineage: Lineage,
}

/// Read access only: every field was checked together when the file was parsed, and stays
/// as checked.
impl ModelFile {
    pub fn proto(&self) -> &pb::ModelProto {
        &self.proto
    }

    /// Hex SHA-256 of the file's bytes.
    pub fn sha256(&self) -> &str {
        &self.sha256
    }

    /// The observation's shape, `[frames, height_px, width_px]`.
    pub fn chw(&self) -> [usize; 3] {
        [self.frames, self.height_px, self.width_px]
    }

    pub fn frames(&self) -> usize {
        self.frames
    }

    pub fn height_px(&self) -> usize {
        self.height_px
    }

    pub fn width_px(&self) -> usize {
        self.width_px
    }

    /// Values in one observation: `frames · height_px · width_px`.
    pub fn observation_len(&self) -> usize {
        self.frames * self.height_px * self.width_px
    }

    pub fn actions(&self) -> usize {
        self.actions
    }

    pub fn features(&self) -> usize {
        self.features
    }

    pub fn head(&self) -> &HeadLocation {
        &self.head
    }

    /// The scenario the model was trained for (metadata), or the paper's defaults with the
    /// model's observation size when the file does not say.
    pub fn scenario(&self) -> &ScenarioConfig {
        &self.scenario
    }

    pub fn scenario_from_metadata(&self) -> bool {
        self.scenario_from_metadata
    }

    pub fn lineage(&self) -> &Lineage {
        &self.lineage
    }
}

/// What a caller of a policy needs to know, without the model itself.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Description {
    /// Observation shape `[frames, height_px, width_px]`, grey levels in [0, 1].
    pub observation: [usize; 3],
    pub actions: usize,
    pub features: usize,
    pub lineage: Lineage,
    pub scenario: ScenarioConfig,
}

impl ModelFile {
    pub fn describe(&self) -> Description {
        Description {
            observation: [self.frames, self.height_px, self.width_px],
            actions: self.actions,
            features: self.features,
            lineage: self.lineage.clone(),
            scenario: self.scenario.clone(),
        }
    }
}

/// The model's scenario (from its metadata, or the paper's defaults at the input's size),
/// whether the metadata gave it, and its lineage — each checked against the graph.
fn read_metadata(
    proto: &pb::ModelProto,
    chw: &[usize],
    actions: usize,
) -> Result<(ScenarioConfig, bool, Lineage), PolicyError> {
    let meta: HashMap<&str, &str> = proto
        .metadata_props
        .iter()
        .map(|p| (p.key.as_str(), p.value.as_str()))
        .collect();
    let (mut scenario, from_meta) = match meta.get(META_SCENARIO) {
        Some(json) => (
            serde_json::from_str::<ScenarioConfig>(json).map_err(|source| {
                PolicyError::Metadata {
                    key: META_SCENARIO,
                    source,
                }
            })?,
            true,
        ),
        None => (ScenarioConfig::default(), false),
    };
    let o = &mut scenario.observation;
    if from_meta {
        if (o.frames, o.height_px, o.width_px) != (chw[0], chw[1], chw[2]) {
            return Err(bad(format!(
                "metadata {META_SCENARIO} says observations are {}x{}x{}, the input is {}x{}x{}",
                o.frames, o.height_px, o.width_px, chw[0], chw[1], chw[2]
            )));
        }
    } else {
        (o.frames, o.height_px, o.width_px) = (chw[0], chw[1], chw[2]);
    }
    scenario
        .validate()
        .map_err(|source| PolicyError::Scenario {
            key: META_SCENARIO,
            source,
        })?;
    if scenario.num_actions() != actions {
        return Err(bad(format!(
            "output {OUT_LOGITS:?} has {actions} actions, the scenario's action set has {}",
            scenario.num_actions()
        )));
    }
    if let Some(v) = meta.get(META_RENDERER)
        && !v
            .parse::<u32>()
            .is_ok_and(|version| renders_like(version, &scenario))
    {
        return Err(bad(format!(
            "metadata {META_RENDERER} is {v}; this cptrl renders version {RENDERER_VERSION}"
        )));
    }
    let lineage = match meta.get(META_LINEAGE) {
        Some(json) => serde_json::from_str(json).map_err(|source| PolicyError::Metadata {
            key: META_LINEAGE,
            source,
        })?,
        None => Lineage::default(),
    };
    Ok((scenario, from_meta, lineage))
}

fn bad(msg: impl Into<String>) -> PolicyError {
    PolicyError::Contract(msg.into())
}

/// The dimensions of a float tensor value: `None` for a symbolic (or missing) dimension.
fn float_dims(v: &pb::ValueInfoProto) -> Result<Vec<Option<i64>>, PolicyError> {
    use pb::tensor_shape_proto::dimension::Value;
    let Some(pb::TypeProto {
        value: Some(pb::type_proto::Value::TensorType(t)),
        ..
    }) = &v.r#type
    else {
        return Err(bad(format!("{:?} has no tensor type", v.name)));
    };
    if t.elem_type != pb::tensor_proto::DataType::Float as i32 {
        return Err(bad(format!(
            "{:?} must be float32, found element type {}",
            v.name, t.elem_type
        )));
    }
    let shape = t
        .shape
        .as_ref()
        .ok_or_else(|| bad(format!("{:?} has no shape", v.name)))?;
    Ok(shape
        .dim
        .iter()
        .map(|d| match d.value {
            Some(Value::DimValue(n)) => Some(n),
            _ => None,
        })
        .collect())
}

/// Checks `[N, d1, …]` with N symbolic and the rest fixed positive; returns the fixed dims.
fn batch_shape(v: &pb::ValueInfoProto, rank: usize) -> Result<Vec<usize>, PolicyError> {
    let dims = float_dims(v)?;
    if dims.len() != rank {
        return Err(bad(format!(
            "{:?} must have rank {rank}, found {}",
            v.name,
            dims.len()
        )));
    }
    if let Some(n) = dims[0] {
        return Err(bad(format!(
            "{:?} has a fixed batch size {n}: the batch dimension must be symbolic",
            v.name
        )));
    }
    dims[1..]
        .iter()
        .enumerate()
        .map(|(i, d)| match d {
            Some(n) if *n > 0 && *n <= 1 << 20 => Ok(*n as usize),
            _ => Err(bad(format!(
                "{:?} dimension {} must be a fixed positive size",
                v.name,
                i + 1
            ))),
        })
        .collect()
}

/// The values of a float initializer (`float_data` or little-endian `raw_data`).
pub fn initializer_values(t: &pb::TensorProto) -> Result<Vec<f32>, PolicyError> {
    if t.data_type != pb::tensor_proto::DataType::Float as i32 {
        return Err(bad(format!("initializer {:?} must be float32", t.name)));
    }
    // Declared dimensions are untrusted: negative ones or a product past i64 are refused.
    let n = t
        .dims
        .iter()
        .try_fold(
            1i64,
            |acc, &d| if d < 0 { None } else { acc.checked_mul(d) },
        )
        .ok_or_else(|| {
            bad(format!(
                "initializer {:?} has an impossible shape {:?}",
                t.name, t.dims
            ))
        })?;
    let values: Vec<f32> = if !t.raw_data.is_empty() {
        if !t.raw_data.len().is_multiple_of(4) {
            return Err(bad(format!(
                "initializer {:?} has {} raw bytes, not whole floats",
                t.name,
                t.raw_data.len()
            )));
        }
        t.raw_data
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect()
    } else {
        t.float_data.clone()
    };
    if values.len() as i64 != n {
        return Err(bad(format!(
            "initializer {:?} holds {} values for shape {:?}",
            t.name,
            values.len(),
            t.dims
        )));
    }
    Ok(values)
}

fn attr_int(node: &pb::NodeProto, name: &str, default: i64) -> i64 {
    node.attribute
        .iter()
        .find(|a| a.name == name)
        .map_or(default, |a| a.i)
}

fn attr_float(node: &pb::NodeProto, name: &str, default: f32) -> f32 {
    node.attribute
        .iter()
        .find(|a| a.name == name)
        .map_or(default, |a| a.f)
}

impl ModelFile {
    /// Parses and validates `bytes` (at most `max_bytes`).
    pub fn parse(bytes: &[u8], max_bytes: usize) -> Result<Self, PolicyError> {
        if bytes.len() > max_bytes {
            return Err(PolicyError::TooLarge {
                bytes: bytes.len(),
                limit: max_bytes,
            });
        }
        let proto = pb::ModelProto::decode(bytes).map_err(PolicyError::NotOnnx)?;
        let sha256 = hex(&Sha256::digest(bytes));
        Self::from_proto(proto, sha256)
    }

    fn from_proto(proto: pb::ModelProto, sha256: String) -> Result<Self, PolicyError> {
        let graph = proto
            .graph
            .as_ref()
            .ok_or_else(|| bad("not an ONNX model: no graph"))?;
        if graph.node.is_empty() {
            return Err(bad("the graph has no nodes"));
        }
        let inits: HashMap<&str, &pb::TensorProto> = graph
            .initializer
            .iter()
            .map(|t| (t.name.as_str(), t))
            .collect();
        let input = graph
            .input
            .iter()
            .find(|i| i.name == INPUT)
            .ok_or_else(|| bad(format!("missing input {INPUT:?} (float32 [N, C, H, W])")))?;
        let chw = batch_shape(input, 4)?;
        let output = |name: &str| {
            graph
                .output
                .iter()
                .find(|o| o.name == name)
                .ok_or_else(|| bad(format!("missing output {name:?}")))
        };
        let actions = batch_shape(output(OUT_LOGITS)?, 2)?[0];
        let value = batch_shape(output(OUT_VALUE)?, 2)?[0];
        if value != 1 {
            return Err(bad(format!(
                "output {OUT_VALUE:?} must be [N, 1], found [N, {value}]"
            )));
        }
        let features = batch_shape(output(OUT_FEATURES)?, 2)?[0];
        if let Some(n) = graph
            .node
            .iter()
            .find(|n| !n.domain.is_empty() || !ALLOWED_OPS.contains(&n.op_type.as_str()))
        {
            return Err(bad(format!(
                "unsupported op {:?} (node {:?}); allowed: {}",
                n.op_type,
                n.name,
                ALLOWED_OPS.join(", ")
            )));
        }
        let head = find_head(graph, &inits, actions, features)?;

        let (scenario, from_meta, lineage) = read_metadata(&proto, &chw, actions)?;
        let file = Self {
            sha256,
            frames: chw[0],
            height_px: chw[1],
            width_px: chw[2],
            actions,
            features,
            head,
            scenario,
            scenario_from_metadata: from_meta,
            lineage,
            proto,
        };
        // The head must be readable: Stage 2 and the nalgebra head depend on it.
        file.head_params()?;
        Ok(file)
    }

    /// The model's graph (a validated file has one).
    pub fn graph(&self) -> Result<&pb::GraphProto, PolicyError> {
        self.proto
            .graph
            .as_ref()
            .ok_or_else(|| bad("not an ONNX model: no graph"))
    }

    /// The head's weight `[A, F]` (row-major, whatever the file's layout) and bias `[A]`.
    pub fn head_params(&self) -> Result<(Vec<f32>, Vec<f32>), PolicyError> {
        let graph = self.graph()?;
        let find = |name: &str| {
            graph
                .initializer
                .iter()
                .find(|t| t.name == name)
                .ok_or_else(|| bad(format!("no initializer {name:?}")))
        };
        let w = initializer_values(find(&self.head.weight)?)?;
        let b = initializer_values(find(&self.head.bias)?)?;
        let (a, f) = (self.actions, self.features);
        let w = if self.head.transposed {
            w
        } else {
            transpose(&w, f, a)
        };
        Ok((w, b))
    }

    /// A new file identical but for the head parameters (`weight` `[A, F]` row-major, `bias`
    /// `[A]`) and the lineage metadata. Returns its bytes.
    pub fn with_head(
        &self,
        weight: &[f32],
        bias: &[f32],
        lineage: &Lineage,
    ) -> Result<Vec<u8>, PolicyError> {
        let (a, f) = (self.actions, self.features);
        if weight.len() != a * f || bias.len() != a {
            return Err(bad(format!(
                "head must be {a}x{f} plus {a} biases, got {} and {}",
                weight.len(),
                bias.len()
            )));
        }
        let stored = if self.head.transposed {
            weight.to_vec()
        } else {
            transpose(weight, a, f)
        };
        let mut proto = self.proto.clone();
        let graph = proto
            .graph
            .as_mut()
            .ok_or_else(|| bad("not an ONNX model: no graph"))?;
        for t in &mut graph.initializer {
            let values = if t.name == self.head.weight {
                &stored
            } else if t.name == self.head.bias {
                bias
            } else {
                continue;
            };
            t.float_data.clear();
            t.raw_data = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        }
        let lineage = serde_json::to_string(lineage).map_err(|source| PolicyError::Metadata {
            key: META_LINEAGE,
            source,
        })?;
        set_meta(&mut proto, META_LINEAGE, lineage);
        set_meta(&mut proto, META_CONTRACT, CONTRACT_VERSION.to_string());
        Ok(proto.encode_to_vec())
    }
}

/// Sets (or replaces) one `metadata_props` entry.
pub fn set_meta(proto: &mut pb::ModelProto, key: &str, value: String) {
    match proto.metadata_props.iter_mut().find(|p| p.key == key) {
        Some(p) => p.value = value,
        None => proto.metadata_props.push(pb::StringStringEntryProto {
            key: key.into(),
            value,
        }),
    }
}

/// The standard metadata of a cptrl model for `scenario`.
pub fn standard_metadata(
    scenario: &ScenarioConfig,
    lineage: &Lineage,
) -> Result<Vec<(String, String)>, PolicyError> {
    let json = |key: &'static str, value: Result<String, serde_json::Error>| {
        value.map_err(|source| PolicyError::Metadata { key, source })
    };
    Ok(vec![
        (META_CONTRACT.into(), CONTRACT_VERSION.to_string()),
        (
            META_SCENARIO.into(),
            json(META_SCENARIO, serde_json::to_string(scenario))?,
        ),
        (META_RENDERER.into(), RENDERER_VERSION.to_string()),
        (
            META_LINEAGE.into(),
            json(META_LINEAGE, serde_json::to_string(lineage))?,
        ),
    ])
}

pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}
