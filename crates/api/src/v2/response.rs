//! Encoding an inference response: JSON tensors, or under the binary tensor data extension a
//! JSON header (its length in `Inference-Header-Content-Length`) followed by the raw
//! little-endian bytes of the outputs asked for as binary, in the order they are listed.

use serde::Serialize;

use super::OutputName;

/// One output tensor's values, `[n, width]`.
pub struct Tensor {
    pub name: OutputName,
    pub width: usize,
    pub values: Vec<f32>,
    pub binary: bool,
}

#[derive(Serialize)]
struct Header<'a> {
    model_name: &'a str,
    model_version: &'a str,
    #[serde(skip_serializing_if = "Option::is_none")]
    id: Option<&'a str>,
    outputs: Vec<OutputHeader<'a>>,
}

#[derive(Serialize)]
struct OutputHeader<'a> {
    name: &'static str,
    datatype: &'static str,
    shape: [usize; 2],
    #[serde(skip_serializing_if = "Option::is_none")]
    parameters: Option<BinaryParameters>,
    #[serde(skip_serializing_if = "Option::is_none")]
    data: Option<&'a [f32]>,
}

#[derive(Serialize)]
struct BinaryParameters {
    binary_data_size: usize,
}

/// An encoded response: the body, and the JSON header's length when binary data follows it.
pub struct Encoded {
    pub body: Vec<u8>,
    pub header_len: Option<usize>,
}

pub fn encode(
    model_name: &str,
    model_version: &str,
    id: Option<&str>,
    n: usize,
    tensors: &[Tensor],
) -> Encoded {
    let outputs = tensors
        .iter()
        .map(|t| OutputHeader {
            name: t.name.as_str(),
            datatype: "FP32",
            shape: [n, t.width],
            parameters: t.binary.then(|| BinaryParameters {
                binary_data_size: size_of_val(t.values.as_slice()),
            }),
            data: (!t.binary).then_some(t.values.as_slice()),
        })
        .collect();
    let header = Header {
        model_name,
        model_version,
        id,
        outputs,
    };
    // Serialising plain structs of strings and finite-or-not floats cannot fail (serde_json
    // writes a non-finite float as null).
    let mut body = serde_json::to_vec(&header).unwrap_or_default();
    if !tensors.iter().any(|t| t.binary) {
        return Encoded {
            body,
            header_len: None,
        };
    }
    let header_len = body.len();
    for t in tensors.iter().filter(|t| t.binary) {
        body.extend(t.values.iter().flat_map(|v| v.to_le_bytes()));
    }
    Encoded {
        body,
        header_len: Some(header_len),
    }
}
