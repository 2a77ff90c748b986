//! Small conforming (and deliberately broken) ONNX policies, built in the test: the repository
//! downloads no models.

use cptrl::policy::Lineage;
use std::collections::HashMap;

use cptrl::policy::build::{CnnSpec, CnnWeights, ConvSpec, HeadStyle, to_onnx};
use cptrl::policy::contract::standard_metadata;
use cptrl::sim::ScenarioConfig;
use prost::Message;

/// A 4×32×32 CNN with 33 actions: big enough to have every layer kind, small enough for tests.
pub fn tiny_spec() -> CnnSpec {
    CnnSpec {
        frames: 4,
        height_px: 32,
        width_px: 32,
        convs: vec![
            ConvSpec {
                out_channels: 8,
                kernel: 8,
                stride: 4,
            },
            ConvSpec {
                out_channels: 16,
                kernel: 3,
                stride: 2,
            },
        ],
        features: 32,
        actions: 33,
    }
}

/// The paper's scenario with 32×32 observations.
pub fn tiny_scenario() -> ScenarioConfig {
    let mut s = ScenarioConfig::default();
    s.observation.height_px = 32;
    s.observation.width_px = 32;
    s
}

pub fn tiny_weights(seed: u64) -> CnnWeights {
    CnnWeights::random(&tiny_spec(), seed)
}

/// How a test model names its graph: cptrl's exporter, or as `torch.onnx.export` names the same
/// network (the loader must not depend on names).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Naming {
    Cptrl,
    /// `/trunk/trunk.0/Conv`, `/trunk/trunk.0/Conv_output_0`, `onnx::Conv_11`, producer `pytorch`.
    PyTorch,
}

/// A conforming model's bytes.
pub fn tiny_model(seed: u64, naming: Naming, head: HeadStyle) -> Vec<u8> {
    let mut proto = to_onnx(
        &tiny_weights(seed),
        head,
        &standard_metadata(&tiny_scenario(), &Lineage::default()).unwrap(),
    );
    if naming == Naming::PyTorch {
        pytorch_names(&mut proto);
    }
    proto.encode_to_vec()
}

/// Renames cptrl's exported graph the way `torch.onnx.export` names the same `nn.Sequential`
/// trunk and `nn.Linear` heads: node `/trunk/trunk.{k}/Conv`, value `…/Conv_output_0`, and
/// initializers `onnx::{Op}_{n}` numbered in order from 11.
pub fn pytorch_names(model: &mut tract_onnx::pb::ModelProto) {
    let graph = model.graph.as_mut().expect("a graph");
    let mut values: HashMap<String, String> = HashMap::new();
    for (n, init) in graph.initializer.iter().enumerate() {
        let op = if init.name.starts_with("conv") {
            "Conv"
        } else {
            "Gemm"
        };
        values.insert(init.name.clone(), format!("onnx::{op}_{}", 11 + n));
    }
    let torch_node = |name: &str| -> (String, String) {
        let (node, value) = match name {
            "flatten" => ("/Flatten".to_string(), "/Flatten_output_0".to_string()),
            "fc" => ("/fc/Gemm".into(), "/fc/Gemm_output_0".into()),
            "fc_relu" => ("/Relu".into(), String::new()),
            "head" => ("/policy/Gemm".into(), String::new()),
            "head_mm" => ("/policy/MatMul".into(), "/policy/MatMul_output_0".into()),
            "head_add" => ("/policy/Add".into(), String::new()),
            "value" => ("/value/Gemm".into(), String::new()),
            other => {
                let (op, i) = if let Some(i) = other.strip_prefix("conv") {
                    ("Conv", 2 * i.parse::<usize>().expect("convK"))
                } else {
                    let i = other.strip_prefix("relu").expect("reluK");
                    ("Relu", 2 * i.parse::<usize>().expect("reluK") + 1)
                };
                let node = format!("/trunk/trunk.{i}/{op}");
                (node.clone(), format!("{node}_output_0"))
            }
        };
        (node, value)
    };
    for node in &mut graph.node {
        let (torch_node_name, torch_value) = torch_node(&node.name);
        if !torch_value.is_empty() {
            for out in &node.output {
                values.insert(out.clone(), torch_value.clone());
            }
        }
        node.name = torch_node_name;
    }
    let rename = |v: &mut String| {
        if let Some(t) = values.get(v.as_str()) {
            *v = t.clone();
        }
    };
    for node in &mut graph.node {
        node.input
            .iter_mut()
            .chain(node.output.iter_mut())
            .for_each(rename);
    }
    graph
        .initializer
        .iter_mut()
        .for_each(|i| rename(&mut i.name));
    model.producer_name = "pytorch".into();
}

/// A conforming model's protobuf, to break on purpose.
pub fn tiny_proto(seed: u64) -> tract_onnx::pb::ModelProto {
    to_onnx(
        &tiny_weights(seed),
        HeadStyle::Gemm,
        &standard_metadata(&tiny_scenario(), &Lineage::default()).unwrap(),
    )
}
