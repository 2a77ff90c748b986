//! The request's JSON as a streaming serde visitor: `data` decoded straight into `f32`s with
//! the batch cap enforced value by value, every other field bounded as it is read.

use std::fmt;

use serde::Deserialize;
use serde::de::{self, DeserializeSeed, IgnoredAny, MapAccess, SeqAccess, Visitor};

use super::{MAX_DATA_DEPTH, MAX_ID_BYTES, MAX_OUTPUTS, MAX_RANK};
use crate::observations::{MAX_BATCH, Numbers, Rules, Slot, fail};

/// The request as sent, before the model's checks.
#[derive(Default)]
pub(super) struct RawRequest {
    pub(super) id: Option<String>,
    pub(super) model_name: Option<String>,
    pub(super) model_version: Option<String>,
    pub(super) parameters: RequestParameters,
    pub(super) inputs: Vec<RawInput>,
    pub(super) outputs: Option<Vec<RawOutput>>,
}

/// Request parameters cptrl reads; the protocol's others (and extensions') are ignored.
#[derive(Default, Deserialize)]
pub(super) struct RequestParameters {
    pub(super) binary_data_output: Option<bool>,
}

#[derive(Default)]
pub(super) struct RawInput {
    pub(super) name: Option<String>,
    pub(super) datatype: Option<String>,
    pub(super) shape: Option<Vec<i64>>,
    pub(super) data: Option<Vec<f32>>,
    pub(super) binary_data_size: Option<u64>,
}

#[derive(Default, Deserialize)]
struct InputParameters {
    binary_data_size: Option<u64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawOutput {
    pub(super) name: String,
    #[serde(default)]
    pub(super) parameters: OutputParameters,
}

#[derive(Default, Deserialize)]
pub(super) struct OutputParameters {
    pub(super) binary_data: Option<bool>,
    pub(super) classification: Option<IgnoredAny>,
}

pub(super) struct RequestSeed<'a> {
    /// Most values `data` may hold: a full batch of the model's shape.
    pub(super) cap: usize,
    pub(super) slot: Slot<'a>,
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
                    let mut data = Data {
                        cap: self.cap,
                        out: Vec::new(),
                    };
                    map.next_value_seed(Numbers::new(&mut data, slot))?;
                    input.data = Some(data.out);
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
struct Data {
    cap: usize,
    out: Vec<f32>,
}

impl Rules for Data {
    const FIELD: &'static str = "inputs[0].data";
    const EXPECTING: &'static str = "an array of numbers (flat, or nested in row-major order)";

    fn open(&mut self, depth: usize) -> Result<(), String> {
        if depth == MAX_DATA_DEPTH {
            return Err(format!("arrays nest deeper than {MAX_DATA_DEPTH}"));
        }
        Ok(())
    }

    fn number(&mut self, depth: usize, v: f64) -> Result<(), String> {
        if depth == 0 {
            return Err("must be an array of numbers".into());
        }
        if self.out.len() == self.cap {
            return Err(format!(
                "more values than a batch of {MAX_BATCH} observations holds"
            ));
        }
        self.out.push(v as f32);
        Ok(())
    }

    fn count(&mut self, _depth: usize, _count: usize, _closed: bool) -> Result<(), String> {
        Ok(())
    }
}
