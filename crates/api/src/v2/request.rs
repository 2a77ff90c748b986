//! Decoding an inference request: its JSON (the whole body, or the first
//! `Inference-Header-Content-Length` bytes under the binary tensor data extension), then the
//! raw tensor bytes that follow it.
//!
//! As for `/v1` act, the body is read as it arrives and never held whole: `data` is decoded
//! straight into `f32`s and refused at the first value past a full batch of the model's shape,
//! and binary data is read into the engine's buffer directly. The fields may come in any order,
//! so an input's datatype and shape are checked once the JSON is complete.

use std::cell::RefCell;
use std::fmt;
use std::io::Read;

use serde::Deserialize;
use serde::de::{self, DeserializeSeed, IgnoredAny, MapAccess, SeqAccess, Visitor};

use super::{Datatype, OutputName};
use crate::ApiError;
use crate::observations::{
    MAX_BATCH, Slot, extend_unit, f32_bytes_mut, fail, first_outside_unit, from_le_in_place,
};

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
            format!("the model's one input is `obs`, got {:?}", input.name),
        ));
    }
    let datatype = match input.datatype.as_deref() {
        Some("FP32") => Datatype::Fp32,
        Some("UINT8") => Datatype::Uint8,
        other => {
            return Err(ApiError::invalid(
                "inputs[0].datatype",
                format!("`obs` takes FP32 in [0, 1], or UINT8 scaled by 1/255; got {other:?}"),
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

/// The request as sent, before the model's checks.
#[derive(Default)]
struct RawRequest {
    id: Option<String>,
    model_name: Option<String>,
    model_version: Option<String>,
    parameters: RequestParameters,
    inputs: Vec<RawInput>,
    outputs: Option<Vec<RawOutput>>,
}

/// Request parameters cptrl reads; the protocol's others (and extensions') are ignored.
#[derive(Default, Deserialize)]
struct RequestParameters {
    binary_data_output: Option<bool>,
}

#[derive(Default)]
struct RawInput {
    name: Option<String>,
    datatype: Option<String>,
    shape: Option<Vec<i64>>,
    data: Option<Vec<f32>>,
    binary_data_size: Option<u64>,
}

#[derive(Default, Deserialize)]
struct InputParameters {
    binary_data_size: Option<u64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawOutput {
    name: String,
    #[serde(default)]
    parameters: OutputParameters,
}

#[derive(Default, Deserialize)]
struct OutputParameters {
    binary_data: Option<bool>,
    classification: Option<IgnoredAny>,
}

struct RequestSeed<'a> {
    /// Most values `data` may hold: a full batch of the model's shape.
    cap: usize,
    slot: Slot<'a>,
}

impl<'de> DeserializeSeed<'de> for RequestSeed<'_> {
    type Value = RawRequest;
    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<RawRequest, D::Error> {
        d.deserialize_map(self)
    }
}

impl<'de> Visitor<'de> for RequestSeed<'_> {
    type Value = RawRequest;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("an inference request: {id, parameters, inputs, outputs}")
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<RawRequest, A::Error> {
        let slot = self.slot;
        let mut r = RawRequest::default();
        let mut seen = Vec::new();
        while let Some(key) = map.next_key::<String>()? {
            if seen.contains(&key) {
                return Err(fail(slot, &key, "given twice"));
            }
            match key.as_str() {
                "id" | "model_name" | "model_version" => {
                    let v: String = map
                        .next_value()
                        .map_err(|e| fail::<A::Error>(slot, &key, e))?;
                    if v.len() > MAX_ID_BYTES {
                        return Err(fail(slot, &key, format!("at most {MAX_ID_BYTES} bytes")));
                    }
                    match key.as_str() {
                        "id" => r.id = Some(v),
                        "model_name" => r.model_name = Some(v),
                        _ => r.model_version = Some(v),
                    }
                }
                "parameters" => {
                    r.parameters = map
                        .next_value()
                        .map_err(|e| fail::<A::Error>(slot, "parameters", e))?;
                }
                "inputs" => {
                    r.inputs = map.next_value_seed(InputsSeed {
                        cap: self.cap,
                        slot,
                    })?;
                }
                "outputs" => {
                    r.outputs = Some(map.next_value_seed(OutputsSeed { slot })?);
                }
                other => {
                    return Err(fail(
                        slot,
                        other,
                        "unknown field: an inference request has `id`, `parameters`, `inputs` and `outputs` (and may name `model_name`, `model_version`)",
                    ));
                }
            }
            seen.push(key);
        }
        Ok(r)
    }
}

struct InputsSeed<'a> {
    cap: usize,
    slot: Slot<'a>,
}

impl<'de> DeserializeSeed<'de> for InputsSeed<'_> {
    type Value = Vec<RawInput>;
    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        d.deserialize_seq(self)
    }
}

impl<'de> Visitor<'de> for InputsSeed<'_> {
    type Value = Vec<RawInput>;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("an array holding one input tensor, `obs`")
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
        let mut out = Vec::new();
        while let Some(input) = seq.next_element_seed(InputSeed {
            cap: self.cap,
            slot: self.slot,
        })? {
            if !out.is_empty() {
                return Err(fail(self.slot, "inputs", "the model has one input, `obs`"));
            }
            out.push(input);
        }
        Ok(out)
    }
}

struct InputSeed<'a> {
    cap: usize,
    slot: Slot<'a>,
}

impl<'de> DeserializeSeed<'de> for InputSeed<'_> {
    type Value = RawInput;
    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<RawInput, D::Error> {
        d.deserialize_map(self)
    }
}

impl<'de> Visitor<'de> for InputSeed<'_> {
    type Value = RawInput;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("an input tensor: {name, shape, datatype, parameters, data}")
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<RawInput, A::Error> {
        let slot = self.slot;
        let mut input = RawInput::default();
        let mut seen = Vec::new();
        while let Some(key) = map.next_key::<String>()? {
            let field = format!("inputs[0].{key}");
            if seen.contains(&key) {
                return Err(fail(slot, &field, "given twice"));
            }
            let bad = |e| fail::<A::Error>(slot, &field, e);
            match key.as_str() {
                "name" => input.name = Some(map.next_value::<ShortString>().map_err(bad)?.0),
                "datatype" => {
                    input.datatype = Some(map.next_value::<ShortString>().map_err(bad)?.0);
                }
                "shape" => input.shape = Some(map.next_value_seed(ShapeSeed { slot })?),
                "parameters" => {
                    let p: InputParameters = map.next_value().map_err(bad)?;
                    input.binary_data_size = p.binary_data_size;
                }
                "data" => {
                    let mut out = Vec::new();
                    map.next_value_seed(DataSeed {
                        cap: self.cap,
                        depth: 0,
                        out: &mut out,
                        slot,
                    })?;
                    input.data = Some(out);
                }
                other => {
                    return Err(fail(
                        slot,
                        &format!("inputs[0].{other}"),
                        "unknown field: an input has `name`, `shape`, `datatype`, `parameters` and `data`",
                    ));
                }
            }
            seen.push(key);
        }
        Ok(input)
    }
}

/// A name or datatype: refused past 64 bytes.
struct ShortString(String);

impl<'de> Deserialize<'de> for ShortString {
    fn deserialize<D: de::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        if s.len() > 64 {
            return Err(de::Error::custom("at most 64 bytes"));
        }
        Ok(ShortString(s))
    }
}

struct ShapeSeed<'a> {
    slot: Slot<'a>,
}

impl<'de> DeserializeSeed<'de> for ShapeSeed<'_> {
    type Value = Vec<i64>;
    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<Vec<i64>, D::Error> {
        d.deserialize_seq(self)
    }
}

impl<'de> Visitor<'de> for ShapeSeed<'_> {
    type Value = Vec<i64>;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("an array of dimensions")
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<i64>, A::Error> {
        let mut dims = Vec::new();
        while let Some(d) = seq
            .next_element::<i64>()
            .map_err(|e| fail::<A::Error>(self.slot, "inputs[0].shape", e))?
        {
            if dims.len() == MAX_RANK {
                return Err(fail(
                    self.slot,
                    "inputs[0].shape",
                    format!("at most {MAX_RANK} dimensions"),
                ));
            }
            dims.push(d);
        }
        Ok(dims)
    }
}

struct OutputsSeed<'a> {
    slot: Slot<'a>,
}

impl<'de> DeserializeSeed<'de> for OutputsSeed<'_> {
    type Value = Vec<RawOutput>;
    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        d.deserialize_seq(self)
    }
}

impl<'de> Visitor<'de> for OutputsSeed<'_> {
    type Value = Vec<RawOutput>;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("an array of requested outputs: {name, parameters}")
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
        let mut out = Vec::new();
        loop {
            let field = format!("outputs[{}]", out.len());
            let Some(o) = seq
                .next_element::<RawOutput>()
                .map_err(|e| fail::<A::Error>(self.slot, &field, e))?
            else {
                return Ok(out);
            };
            if out.len() == MAX_OUTPUTS {
                return Err(fail(
                    self.slot,
                    "outputs",
                    format!("at most {MAX_OUTPUTS} outputs"),
                ));
            }
            out.push(o);
        }
    }
}

/// `data`: numbers, flat or nested row-major, appended to `out` up to `cap` of them.
struct DataSeed<'s, 'a> {
    cap: usize,
    depth: usize,
    out: &'s mut Vec<f32>,
    slot: Slot<'a>,
}

const DATA: &str = "inputs[0].data";

impl<'de> DeserializeSeed<'de> for DataSeed<'_, '_> {
    type Value = ();
    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<(), D::Error> {
        d.deserialize_any(self)
    }
}

impl DataSeed<'_, '_> {
    fn leaf<E: de::Error>(self, v: f64) -> Result<(), E> {
        if self.depth == 0 {
            return Err(fail(self.slot, DATA, "must be an array of numbers"));
        }
        if self.out.len() == self.cap {
            return Err(fail(
                self.slot,
                DATA,
                format!("more values than a batch of {MAX_BATCH} observations holds"),
            ));
        }
        self.out.push(v as f32);
        Ok(())
    }
}

impl<'de> Visitor<'de> for DataSeed<'_, '_> {
    type Value = ();

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("an array of numbers (flat, or nested in row-major order)")
    }

    fn visit_f64<E: de::Error>(self, v: f64) -> Result<(), E> {
        self.leaf(v)
    }
    fn visit_u64<E: de::Error>(self, v: u64) -> Result<(), E> {
        self.leaf(v as f64)
    }
    fn visit_i64<E: de::Error>(self, v: i64) -> Result<(), E> {
        self.leaf(v as f64)
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<(), A::Error> {
        if self.depth == MAX_DATA_DEPTH {
            return Err(fail(
                self.slot,
                DATA,
                format!("arrays nest deeper than {MAX_DATA_DEPTH}"),
            ));
        }
        let (cap, depth, slot, out) = (self.cap, self.depth, self.slot, self.out);
        while seq
            .next_element_seed(DataSeed {
                cap,
                depth: depth + 1,
                out: &mut *out,
                slot,
            })?
            .is_some()
        {}
        Ok(())
    }
}
