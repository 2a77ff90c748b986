//! Decoding an inference request: its JSON (the whole body, or the first
//! `Inference-Header-Content-Length` bytes under the binary tensor data extension), then the
//! raw tensor bytes that follow it.
//!
//! As for `/v1` act, the body is read as it arrives and never held whole: `data` is decoded
//! straight into `f32`s and refused at the first value past a full batch of the model's shape,
//! and binary data is read into the engine's buffer directly. The fields may come in any order,
//! so an input's datatype and shape are checked once the JSON is complete.

use std::cell::RefCell;
use std::io::Read;

use serde::de::DeserializeSeed;

use super::{Datatype, OutputName};
use crate::ApiError;
use crate::observations::{
    MAX_BATCH, extend_unit, f32_bytes_mut, first_outside_unit, from_le_in_place,
};
use seeds::{RawInput, RawOutput, RawRequest, RequestSeed};

mod seeds;

/// Most requested outputs (the model has three; repeats are refused).
const MAX_OUTPUTS: usize = 8;
/// Most dimensions of a declared shape.
const MAX_RANK: usize = 8;
/// Longest request `id` echoed back.
pub const MAX_ID_BYTES: usize = 256;
/// How deep `data` may nest (the protocol takes flat or row-major nested arrays).
const MAX_DATA_DEPTH: usize = 5;

/// A decoded, validated inference request.
#[derive(Debug)]
pub struct InferRequest {
    pub id: Option<String>,
    /// The model (and version) the body names, as KServe's client sends them; the path decides,
    /// and the caller refuses a body that names another.
    pub model_name: Option<String>,
    pub model_version: Option<String>,
    /// `n × C × H × W` values in [0, 1].
    pub obs: Vec<f32>,
    pub n: usize,
    /// The outputs to send and whether each goes as binary data.
    pub outputs: Vec<(OutputName, bool)>,
}

/// Decodes a request for a model whose observations have shape `chw`. `header_len` is the
/// `Inference-Header-Content-Length` header: the JSON's length when binary data follows it.
pub fn decode_infer<R: Read>(
    reader: &mut R,
    header_len: Option<u64>,
    chw: [usize; 3],
) -> Result<InferRequest, ApiError> {
    let raw = match header_len {
        Some(len) => parse_json(reader.by_ref().take(len), chw)?,
        None => parse_json(&mut *reader, chw)?,
    };
    let per = chw[0] * chw[1] * chw[2];
    let mut inputs = raw.inputs.into_iter();
    let input = inputs
        .next()
        .ok_or_else(|| ApiError::invalid("inputs", "give one input, `obs`"))?;
    let (obs, n) = input_values(input, chw, per, header_len.is_some(), reader)?;
    let mut rest = [0u8; 1];
    if header_len.is_some() && reader.read(&mut rest).map_err(body_error)? != 0 {
        return Err(ApiError::invalid(
            "body",
            "bytes follow the inputs' binary data: each binary input's `binary_data_size` must count them all",
        ));
    }
    let default_binary = raw.parameters.binary_data_output.unwrap_or(false);
    let outputs = requested_outputs(raw.outputs, default_binary)?;
    Ok(InferRequest {
        id: raw.id,
        model_name: raw.model_name,
        model_version: raw.model_version,
        obs,
        n,
        outputs,
    })
}

fn body_error(e: std::io::Error) -> ApiError {
    ApiError::Body(e.to_string())
}

/// The JSON part, parsed with the model's shape at hand (to cap `data`).
fn parse_json(reader: impl Read, chw: [usize; 3]) -> Result<RawRequest, ApiError> {
    let slot = RefCell::new(None);
    let cap = MAX_BATCH * chw[0] * chw[1] * chw[2];
    let mut de = serde_json::Deserializer::from_reader(reader);
    let parsed = RequestSeed { cap, slot: &slot }
        .deserialize(&mut de)
        .and_then(|r| de.end().map(|()| r));
    match (parsed, slot.into_inner()) {
        (_, Some(e)) => Err(e),
        (Ok(r), None) => Ok(r),
        (Err(e), None) => Err(match e.classify() {
            serde_json::error::Category::Data => ApiError::invalid("body", e.to_string()),
            _ => ApiError::Body(e.to_string()),
        }),
    }
}

/// The input's values: from `data`, or read from the binary part of the body.
fn input_values(
    input: RawInput,
    chw: [usize; 3],
    per: usize,
    has_header: bool,
    reader: &mut impl Read,
) -> Result<(Vec<f32>, usize), ApiError> {
    if input.name.as_deref() != Some("obs") {
        return Err(ApiError::invalid(
            "inputs[0].name",
            match &input.name {
                Some(name) => format!("the model's one input is `obs`, got {name:?}"),
                None => "the model's one input is `obs`: give its name".into(),
            },
        ));
    }
    let datatype = match input.datatype.as_deref() {
        Some("FP32") => Datatype::Fp32,
        Some("UINT8") => Datatype::Uint8,
        other => {
            return Err(ApiError::invalid(
                "inputs[0].datatype",
                match other {
                    Some(d) => {
                        format!("`obs` takes FP32 in [0, 1], or UINT8 scaled by 1/255; got {d:?}")
                    }
                    None => {
                        "`obs` takes FP32 in [0, 1], or UINT8 scaled by 1/255: give its datatype"
                            .into()
                    }
                },
            ));
        }
    };
    let shape = input
        .shape
        .ok_or_else(|| ApiError::invalid("inputs[0].shape", "required"))?;
    let n = match shape.as_slice() {
        [n, c, h, w]
            if [*c, *h, *w] == chw.map(|d| d as i64) && (1..=MAX_BATCH as i64).contains(n) =>
        {
            *n as usize
        }
        _ => {
            return Err(ApiError::invalid(
                "inputs[0].shape",
                format!(
                    "shape {shape:?} must be [N, {}, {}, {}] with N in 1..={MAX_BATCH}",
                    chw[0], chw[1], chw[2]
                ),
            ));
        }
    };
    let values = match (input.data, input.binary_data_size) {
        (Some(v), None) => from_json(v, datatype, n * per)?,
        (None, Some(size)) => from_binary(reader, size, datatype, n * per, has_header)?,
        (Some(_), Some(_)) => {
            return Err(ApiError::invalid(
                "inputs[0].data",
                "give `data` or `parameters.binary_data_size`, not both",
            ));
        }
        (None, None) => {
            return Err(ApiError::invalid(
                "inputs[0].data",
                "required (or `parameters.binary_data_size` with the binary tensor data extension)",
            ));
        }
    };
    if let Some(i) = first_outside_unit(&values) {
        return Err(ApiError::invalid(
            "inputs[0].data",
            format!("FP32 value {} at index {i} is outside [0, 1]", values[i]),
        ));
    }
    Ok((values, n))
}

fn from_json(values: Vec<f32>, datatype: Datatype, count: usize) -> Result<Vec<f32>, ApiError> {
    if values.len() != count {
        return Err(ApiError::invalid(
            "inputs[0].data",
            format!(
                "{} values were sent where the shape holds {count}",
                values.len()
            ),
        ));
    }
    match datatype {
        Datatype::Fp32 => Ok(values),
        Datatype::Uint8 => values
            .iter()
            .enumerate()
            .map(|(i, &v)| {
                if v.fract() == 0.0 && (0.0..=255.0).contains(&v) {
                    Ok(v / 255.0)
                } else {
                    Err(ApiError::invalid(
                        "inputs[0].data",
                        format!("UINT8 value {v} at index {i} is not an integer in 0..=255"),
                    ))
                }
            })
            .collect(),
    }
}

fn from_binary(
    reader: &mut impl Read,
    size: u64,
    datatype: Datatype,
    count: usize,
    has_header: bool,
) -> Result<Vec<f32>, ApiError> {
    if !has_header {
        return Err(ApiError::invalid(
            "Inference-Header-Content-Length",
            "binary input data needs this header: the length of the JSON that precedes it",
        ));
    }
    let width = datatype.bytes();
    if size != (count * width) as u64 {
        return Err(ApiError::invalid(
            "inputs[0].parameters.binary_data_size",
            format!(
                "{size} bytes declared where the shape holds {count} {} values ({} bytes)",
                datatype.name(),
                count * width
            ),
        ));
    }
    let short = |e: std::io::Error| match e.kind() {
        std::io::ErrorKind::UnexpectedEof => ApiError::invalid(
            "inputs[0].parameters.binary_data_size",
            format!("the body ends before the {size} bytes of `obs`"),
        ),
        _ => body_error(e),
    };
    match datatype {
        Datatype::Fp32 => {
            // Little-endian f32s, read into the values' own bytes (no second buffer).
            let mut values = vec![0f32; count];
            reader
                .read_exact(f32_bytes_mut(&mut values))
                .map_err(short)?;
            from_le_in_place(&mut values);
            Ok(values)
        }
        Datatype::Uint8 => {
            let mut bytes = vec![0u8; count];
            reader.read_exact(&mut bytes).map_err(short)?;
            let mut values = Vec::with_capacity(count);
            extend_unit(&mut values, &bytes);
            Ok(values)
        }
    }
}

fn requested_outputs(
    outputs: Option<Vec<RawOutput>>,
    default_binary: bool,
) -> Result<Vec<(OutputName, bool)>, ApiError> {
    let Some(outputs) = outputs else {
        return Ok(OutputName::ALL
            .iter()
            .map(|&o| (o, default_binary))
            .collect());
    };
    let mut picked: Vec<(OutputName, bool)> = vec![];
    for (i, o) in outputs.into_iter().enumerate() {
        let field = format!("outputs[{i}].name");
        let name = OutputName::ALL
            .iter()
            .copied()
            .find(|n| n.as_str() == o.name)
            .ok_or_else(|| {
                ApiError::invalid(
                    &field,
                    format!(
                        "the model's outputs are `logits`, `value` and `features`; got {:?}",
                        o.name
                    ),
                )
            })?;
        if picked.iter().any(|(n, _)| *n == name) {
            return Err(ApiError::invalid(
                &field,
                format!("{:?} asked twice", o.name),
            ));
        }
        if o.parameters.classification.is_some() {
            return Err(ApiError::invalid(
                format!("outputs[{i}].parameters.classification"),
                "the classification extension is not supported: ask for `logits`",
            ));
        }
        picked.push((name, o.parameters.binary_data.unwrap_or(default_binary)));
    }
    Ok(picked)
}
