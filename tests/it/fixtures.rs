//! Small conforming (and deliberately broken) ONNX policies, built in the test: the repository
//! downloads no models.

use cptrl::policy::Lineage;
use cptrl::policy::build::{CnnSpec, CnnWeights, ConvSpec, HeadStyle, Naming, to_onnx};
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

/// A conforming model's bytes.
pub fn tiny_model(seed: u64, naming: Naming, head: HeadStyle) -> Vec<u8> {
    to_onnx(
        &tiny_weights(seed),
        naming,
        head,
        &standard_metadata(&tiny_scenario(), &Lineage::default()),
    )
    .encode_to_vec()
}

/// A conforming model's protobuf, to break on purpose.
pub fn tiny_proto(seed: u64) -> tract_onnx::pb::ModelProto {
    to_onnx(
        &tiny_weights(seed),
        Naming::Cptrl,
        HeadStyle::Gemm,
        &standard_metadata(&tiny_scenario(), &Lineage::default()),
    )
}
