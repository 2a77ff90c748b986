//! Decoding an act request's body straight into the engine's `f32` buffer: compact base64 (`f32`
//! little-endian or `u8` scaled by 1/255) with an explicit shape, or plain nested JSON arrays
//! (`[C][H][W]` for one observation, `[N][C][H][W]` for a batch).
//!
//! The body is parsed as it arrives (never held whole), against the model's shape: every array's
//! length and every value's range is checked as it is read, so a request is refused at the first
//! value past what `N ≤ MAX_BATCH` observations can hold, and memory is the decoded batch at most
//! (plus, for base64, the encoded string). A request is complete and valid before it can join a
//! dynamic batch, so one bad request cannot fail the others.

use std::cell::RefCell;
use std::fmt;
use std::io::{self, Read};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use axum::body::Body;
use base64::Engine;
use serde::Deserialize;
use serde::de::{self, DeserializeSeed, MapAccess, SeqAccess, Visitor};
use tokio_stream::StreamExt;

use super::ApiError;
use crate::policy::ActionMode;

/// At most this many observations per request.
pub const MAX_BATCH: usize = 256;
/// JSON bytes allowed per value of nested arrays: the longest shortest round-trip form of an
/// `f64` in [0, 1] (`0.0039215688593685627`, 21 bytes — what numpy's `tolist()` of `f32` data
/// gives) and a separator with a space.
const NESTED_BYTES_PER_VALUE: usize = 24;
/// Room for the rest of the request (field names, mode, seed, whitespace).
const BODY_OVERHEAD_BYTES: usize = 64 << 10;
/// A body that sends nothing for this long is dropped.
const BODY_IDLE: Duration = Duration::from_secs(30);

/// The largest act body for observations of shape `chw`: what `MAX_BATCH` of them take in the
/// widest encoding (nested JSON). `None` when the shape's size overflows.
pub fn body_limit(chw: [usize; 3]) -> Option<usize> {
    let per = chw.iter().try_fold(1usize, |a, &d| a.checked_mul(d))?;
    let nested = per.checked_mul(MAX_BATCH * NESTED_BYTES_PER_VALUE)?;
    nested.checked_add(BODY_OVERHEAD_BYTES)
}

/// A decoded act request.
#[derive(Debug)]
pub struct ActBody {
    /// `n × C × H × W` values in [0, 1].
    pub obs: Vec<f32>,
    pub n: usize,
    pub mode: ActionMode,
    pub seed: Option<u64>,
}

/// Reads and decodes an act body of at most `limit` bytes off the async runtime (the parse is
/// CPU work, and the bytes are pulled from the connection as the parser needs them).
pub async fn read_act(body: Body, limit: usize, chw: [usize; 3]) -> Result<ActBody, ApiError> {
    let over = Arc::new(AtomicBool::new(false));
    let stream = body.into_data_stream().timeout(BODY_IDLE).map(|r| match r {
        Ok(chunk) => chunk.map_err(io::Error::other),
        Err(_) => Err(io::Error::new(io::ErrorKind::TimedOut, "the body stalled")),
    });
    let reader =
        tokio_util::io::SyncIoBridge::new(tokio_util::io::StreamReader::new(Box::pin(stream)));
    let flag = Arc::clone(&over);
    let decoded = tokio::task::spawn_blocking(move || {
        let capped = Capped {
            inner: io::BufReader::with_capacity(64 << 10, reader),
            left: limit as u64,
            over: flag,
        };
        decode_act(capped, chw)
    })
    .await
    .map_err(|e| ApiError::Internal(format!("act decoder: {e}")))?;
    match decoded {
        Err(_) if over.load(Ordering::SeqCst) => Err(ApiError::TooLarge),
        other => other,
    }
}

/// A reader that fails once more than `left` bytes are asked of it.
struct Capped<R> {
    inner: R,
    left: u64,
    over: Arc<AtomicBool>,
}

impl<R: Read> Read for Capped<R> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let n = self.inner.read(buf)?;
        if n as u64 > self.left {
            self.over.store(true, Ordering::SeqCst);
            return Err(io::Error::other("the body is over this route's limit"));
        }
        self.left -= n as u64;
        Ok(n)
    }
}

/// Decodes an act request from `reader` for observations of shape `chw`.
pub fn decode_act(reader: impl Read, chw: [usize; 3]) -> Result<ActBody, ApiError> {
    let slot = RefCell::new(None);
    let mut de = serde_json::Deserializer::from_reader(reader);
    let parsed = ActSeed { chw, slot: &slot }
        .deserialize(&mut de)
        .and_then(|body| de.end().map(|()| body));
    match (parsed, slot.into_inner()) {
        (_, Some(e)) => Err(e),
        (Ok(body), None) => Ok(body),
        (Err(e), None) => Err(match e.classify() {
            serde_json::error::Category::Data => ApiError::invalid("body", e.to_string()),
            _ => ApiError::Body(e.to_string()),
        }),
    }
}

type Slot<'a> = &'a RefCell<Option<ApiError>>;

/// Records the precise error (field and reason) and hands serde an error that stops the parse.
fn fail<E: de::Error>(slot: Slot<'_>, field: &str, detail: impl fmt::Display) -> E {
    let mut s = slot.borrow_mut();
    if s.is_none() {
        *s = Some(ApiError::invalid(field, detail.to_string()));
    }
    E::custom(format!("{field}: {detail}"))
}

struct ActSeed<'a> {
    chw: [usize; 3],
    slot: Slot<'a>,
}

impl<'de> DeserializeSeed<'de> for ActSeed<'_> {
    type Value = ActBody;
    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<ActBody, D::Error> {
        d.deserialize_map(self)
    }
}

impl<'de> Visitor<'de> for ActSeed<'_> {
    type Value = ActBody;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("an object with `observations` (and optionally `mode`, `seed`)")
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<ActBody, A::Error> {
        let slot = self.slot;
        let (mut obs, mut mode, mut seed) = (None, None, None);
        while let Some(key) = map.next_key::<String>()? {
            match key.as_str() {
                "observations" if obs.is_none() => {
                    obs = Some(map.next_value_seed(ObsSeed {
                        chw: self.chw,
                        slot,
                    })?);
                }
                "mode" if mode.is_none() => {
                    mode = Some(
                        map.next_value::<ActionMode>()
                            .map_err(|e| fail::<A::Error>(slot, "mode", e))?,
                    );
                }
                "seed" if seed.is_none() => {
                    seed = Some(
                        map.next_value::<Option<u64>>()
                            .map_err(|e| fail::<A::Error>(slot, "seed", e))?,
                    );
                }
                "observations" | "mode" | "seed" => {
                    return Err(fail(slot, &key, "given twice"));
                }
                other => {
                    return Err(fail(
                        slot,
                        other,
                        "unknown field: an act request has `observations`, `mode` and `seed`",
                    ));
                }
            }
        }
        let (obs, n) = obs.ok_or_else(|| fail(slot, "observations", "required"))?;
        Ok(ActBody {
            obs,
            n,
            mode: mode.unwrap_or_default(),
            seed: seed.flatten(),
        })
    }
}

/// The `observations` value: nested arrays or an encoded object.
struct ObsSeed<'a> {
    chw: [usize; 3],
    slot: Slot<'a>,
}

impl<'de> DeserializeSeed<'de> for ObsSeed<'_> {
    type Value = (Vec<f32>, usize);
    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        d.deserialize_any(self)
    }
}

impl<'de> Visitor<'de> for ObsSeed<'_> {
    type Value = (Vec<f32>, usize);

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("nested arrays [C][H][W] or [N][C][H][W], or {encoding, shape, data}")
    }

    fn visit_seq<A: SeqAccess<'de>>(self, seq: A) -> Result<Self::Value, A::Error> {
        let mut nested = Nested {
            chw: self.chw,
            rank: None,
            n: 0,
            out: Vec::new(),
            slot: self.slot,
        };
        Level {
            st: &mut nested,
            depth: 0,
        }
        .visit_seq(seq)?;
        let n = if nested.rank == Some(4) { nested.n } else { 1 };
        Ok((nested.out, n))
    }

    fn visit_map<A: MapAccess<'de>>(self, map: A) -> Result<Self::Value, A::Error> {
        decode_encoded(map, self.chw, self.slot)
    }
}

/// The state of a nested-array parse.
struct Nested<'a> {
    chw: [usize; 3],
    /// 3 (`[C][H][W]`) or 4 (`[N][C][H][W]`): the depth of the first number.
    rank: Option<usize>,
    /// Observations in a batch (rank 4).
    n: usize,
    out: Vec<f32>,
    slot: Slot<'a>,
}

impl Nested<'_> {
    /// The length an array at `depth` must have, or for the batch level its maximum.
    fn expected(&self, depth: usize) -> Option<(usize, bool)> {
        match self.rank? {
            3 => Some((self.chw[depth], true)),
            _ if depth == 0 => Some((MAX_BATCH, false)),
            _ => Some((self.chw[depth - 1], true)),
        }
    }
}

/// An array (or number) at `depth` arrays deep.
struct Level<'s, 'a> {
    st: &'s mut Nested<'a>,
    depth: usize,
}

const FIELD: &str = "observations";

impl<'de> DeserializeSeed<'de> for Level<'_, '_> {
    type Value = ();
    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<(), D::Error> {
        d.deserialize_any(self)
    }
}

impl Level<'_, '_> {
    fn leaf<E: de::Error>(self, v: f64) -> Result<(), E> {
        let st = self.st;
        match st.rank {
            None if self.depth == 3 || self.depth == 4 => st.rank = Some(self.depth),
            None => {
                return Err(fail(
                    st.slot,
                    FIELD,
                    format!(
                        "nested arrays must be [C][H][W] or [N][C][H][W] with [C, H, W] = {:?}; the first number is {} arrays deep",
                        st.chw, self.depth
                    ),
                ));
            }
            Some(r) if r != self.depth => {
                return Err(fail(
                    st.slot,
                    FIELD,
                    "numbers and arrays are mixed at the same depth",
                ));
            }
            Some(_) => {}
        }
        if !(0.0..=1.0).contains(&v) {
            return Err(fail(
                st.slot,
                FIELD,
                format!("value {v} at index {} is outside [0, 1]", st.out.len()),
            ));
        }
        st.out.push(v as f32);
        Ok(())
    }
}

impl<'de> Visitor<'de> for Level<'_, '_> {
    type Value = ();

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("an array of numbers in [0, 1]")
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
        let (st, depth) = (self.st, self.depth);
        if depth >= 4 || st.rank.is_some_and(|r| depth >= r) {
            return Err(fail(st.slot, FIELD, "arrays nest deeper than [N][C][H][W]"));
        }
        let mut count = 0usize;
        while seq
            .next_element_seed(Level {
                st: &mut *st,
                depth: depth + 1,
            })?
            .is_some()
        {
            count += 1;
            // The first element fixed the rank: every later one is checked as it arrives.
            if let Some((len, _)) = st.expected(depth) {
                if count > len {
                    return Err(fail(st.slot, FIELD, too_long(st.rank, depth, len, st.chw)));
                }
            }
        }
        match st.expected(depth) {
            None => Err(fail(st.slot, FIELD, "holds an empty array")),
            Some((len, exact)) if (exact && count != len) || count == 0 => Err(fail(
                st.slot,
                FIELD,
                format!(
                    "an array {depth} deep has {count} items where the model's shape {:?} needs {len}",
                    st.chw
                ),
            )),
            Some(_) => {
                if depth == 0 {
                    st.n = count;
                }
                Ok(())
            }
        }
    }
}

fn too_long(rank: Option<usize>, depth: usize, len: usize, chw: [usize; 3]) -> String {
    if rank == Some(4) && depth == 0 {
        format!("batch size must be in 1..={MAX_BATCH}: more observations were sent")
    } else {
        format!(
            "an array {depth} deep has more than the {len} items the model's shape {chw:?} needs"
        )
    }
}

#[derive(Clone, Copy, Debug, Deserialize)]
#[serde(rename_all = "snake_case")]
enum Encoding {
    F32Base64,
    U8Base64,
}

/// `{encoding, shape, data}`: the shape is checked against the model before the data is
/// decoded, and the data is decoded into floats directly when the encoding came first.
fn decode_encoded<'de, A: MapAccess<'de>>(
    mut map: A,
    chw: [usize; 3],
    slot: Slot<'_>,
) -> Result<(Vec<f32>, usize), A::Error> {
    let (mut encoding, mut shape, mut data) = (None::<Encoding>, None::<Vec<u64>>, None::<Data>);
    while let Some(key) = map.next_key::<String>()? {
        match key.as_str() {
            "encoding" if encoding.is_none() => {
                encoding = Some(
                    map.next_value()
                        .map_err(|e| fail::<A::Error>(slot, "observations.encoding", e))?,
                );
            }
            "shape" if shape.is_none() => {
                let s: Vec<u64> = map
                    .next_value()
                    .map_err(|e| fail::<A::Error>(slot, "observations.shape", e))?;
                shape = Some(s);
            }
            "data" if data.is_none() => {
                data = Some(map.next_value_seed(DataSeed { encoding, slot })?);
            }
            other => {
                return Err(fail(
                    slot,
                    &format!("observations.{other}"),
                    "unknown or repeated field: encoded observations have `encoding`, `shape` and `data`",
                ));
            }
        }
    }
    let encoding = encoding.ok_or_else(|| fail(slot, "observations.encoding", "required"))?;
    let shape = shape.ok_or_else(|| fail(slot, "observations.shape", "required"))?;
    let data = data.ok_or_else(|| fail(slot, "observations.data", "required"))?;
    let n = match shape.as_slice() {
        [c, h, w] if same(chw, [*c, *h, *w]) => 1,
        [n, c, h, w] if same(chw, [*c, *h, *w]) && (1..=MAX_BATCH as u64).contains(n) => {
            *n as usize
        }
        _ => {
            return Err(fail(
                slot,
                "observations.shape",
                format!(
                    "shape {shape:?} must be [C, H, W] or [N, C, H, W] with [C, H, W] = {chw:?} and N in 1..={MAX_BATCH}"
                ),
            ));
        }
    };
    let per = chw[0] * chw[1] * chw[2];
    let values = data.into_values(encoding);
    if values.len() != n * per {
        return Err(fail(
            slot,
            "observations.shape",
            format!(
                "shape {shape:?} does not match the {} values sent",
                values.len()
            ),
        ));
    }
    if let Some(i) = values.iter().position(|v| !(0.0..=1.0).contains(v)) {
        return Err(fail(
            slot,
            "observations.data",
            format!("value {} at index {i} is outside [0, 1]", values[i]),
        ));
    }
    Ok((values, n))
}

fn same(chw: [usize; 3], given: [u64; 3]) -> bool {
    chw.iter().zip(given).all(|(&a, b)| a as u64 == b)
}

/// Decoded `data`: floats already, or bytes waiting for an encoding that came after them.
enum Data {
    Floats(Vec<f32>),
    Bytes(Vec<u8>),
}

impl Data {
    fn into_values(self, encoding: Encoding) -> Vec<f32> {
        match self {
            Data::Floats(v) => v,
            Data::Bytes(b) => {
                let mut out = Vec::new();
                push_values(encoding, &b, &mut out);
                out
            }
        }
    }
}

/// Appends the values `bytes` encode; a trailing partial `f32` is dropped (the length check
/// that follows refuses it).
fn push_values(encoding: Encoding, bytes: &[u8], out: &mut Vec<f32>) {
    match encoding {
        Encoding::F32Base64 => out.extend(
            bytes
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
        ),
        Encoding::U8Base64 => out.extend(bytes.iter().map(|&b| f32::from(b) / 255.0)),
    }
}

struct DataSeed<'a> {
    encoding: Option<Encoding>,
    slot: Slot<'a>,
}

impl<'de> DeserializeSeed<'de> for DataSeed<'_> {
    type Value = Data;
    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<Data, D::Error> {
        d.deserialize_str(self)
    }
}

impl<'de> Visitor<'de> for DataSeed<'_> {
    type Value = Data;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("a base64 string")
    }

    fn visit_str<E: de::Error>(self, s: &str) -> Result<Data, E> {
        let b64 = base64::engine::general_purpose::STANDARD;
        let bad = |e: base64::DecodeSliceError| {
            fail::<E>(self.slot, "observations.data", format!("not base64: {e}"))
        };
        if s.len() % 4 != 0 {
            return Err(fail(
                self.slot,
                "observations.data",
                "not base64: the length is not a multiple of 4",
            ));
        }
        // Whole 4-character groups decode independently: 4,096 characters (3,072 bytes, a
        // whole number of f32s) at a time, so no second copy of the data is made.
        let mut buf = [0u8; 3072];
        let mut floats = Vec::new();
        let mut bytes = Vec::new();
        for chunk in s.as_bytes().chunks(4096) {
            let k = b64.decode_slice(chunk, &mut buf).map_err(bad)?;
            match self.encoding {
                Some(enc) => push_values(enc, &buf[..k], &mut floats),
                None => bytes.extend_from_slice(&buf[..k]),
            }
            if k % 4 != 0 && chunk.len() == 4096 {
                // Only the last chunk may end inside a float (padding).
                return Err(fail(
                    self.slot,
                    "observations.data",
                    "not base64: padding inside",
                ));
            }
        }
        Ok(match self.encoding {
            Some(_) => Data::Floats(floats),
            None => Data::Bytes(bytes),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const CHW: [usize; 3] = [2, 2, 3];

    fn decode(body: &str) -> Result<ActBody, ApiError> {
        decode_act(body.as_bytes(), CHW)
    }

    fn field(r: Result<ActBody, ApiError>) -> String {
        match r {
            Err(ApiError::Invalid { field, .. }) => field,
            other => panic!("expected a 422, got {other:?}"),
        }
    }

    #[test]
    fn one_observation_and_a_batch_decode_in_order() {
        let one = "[[[0, 0.1, 0.2], [0.3, 0.4, 0.5]], [[0.6, 0.7, 0.8], [0.9, 1, 1.0]]]";
        let b = decode(&format!(r#"{{"observations": {one}, "seed": 3}}"#)).unwrap();
        assert_eq!((b.n, b.seed, b.obs.len()), (1, Some(3), 12));
        assert_eq!(b.obs[4], 0.4f32);
        let b = decode(&format!(
            r#"{{"mode": "greedy", "observations": [{one}, {one}]}}"#
        ))
        .unwrap();
        assert_eq!((b.n, b.mode, b.obs.len()), (2, ActionMode::Greedy, 24));
        assert_eq!(b.obs[12 + 11], 1.0);
    }

    /// Regression: a number before arrays at the same depth was accepted, and only a
    /// `debug_assert` checked the total.
    #[test]
    fn ragged_mixed_and_misshaped_arrays_are_refused_naming_observations() {
        for bad in [
            "[0.5, [[0, 0, 0], [0, 0, 0]], [[0, 0, 0], [0, 0, 0]]]",
            "[[[0, 0, 0], [0, 0, 0]], [[0, 0, 0], [0, 0]]]",
            "[[[0, 0, 0], [0, 0, 0]], [[0, 0, 0], [0, 0, 0, 0]]]",
            "[[[0, 0, 0], [0, 0, 0]]]",
            "[[[[0, 0, 0], [0, 0, 0]], [[0, 0, 0], [0, 0, 0]]], 0.5]",
            "[[[0, 0, 0], [0, 0, 0]], [[0, 0, 0], [0, 0, [1]]]]",
            "[0, 0, 0]",
            "[]",
            "[[[0, 0, 0], [0, 0, 0]], [[0, 0, 0], [0, 0, 2]]]",
        ] {
            let r = decode(&format!(r#"{{"observations": {bad}}}"#));
            assert_eq!(field(r), "observations", "{bad}");
        }
    }

    #[test]
    fn a_batch_over_the_maximum_is_refused_as_it_arrives() {
        let one = "[[[0,0,0],[0,0,0]],[[0,0,0],[0,0,0]]]";
        let many = vec![one; MAX_BATCH + 1].join(",");
        let r = decode(&format!(r#"{{"observations": [{many}]}}"#));
        assert_eq!(field(r), "observations");
        let ok = vec![one; MAX_BATCH].join(",");
        assert_eq!(
            decode(&format!(r#"{{"observations": [{ok}]}}"#)).unwrap().n,
            MAX_BATCH
        );
    }

    #[test]
    fn encoded_observations_decode_whatever_the_field_order() {
        let b64 = base64::engine::general_purpose::STANDARD;
        let values: Vec<f32> = (0..24).map(|k| k as f32 / 24.0).collect();
        let data = b64.encode(
            values
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect::<Vec<u8>>(),
        );
        for body in [
            format!(
                r#"{{"observations": {{"encoding": "f32_base64", "shape": [2, 2, 2, 3], "data": "{data}"}}}}"#
            ),
            format!(
                r#"{{"observations": {{"data": "{data}", "shape": [2, 2, 2, 3], "encoding": "f32_base64"}}}}"#
            ),
        ] {
            let b = decode(&body).unwrap();
            assert_eq!((b.n, b.obs.clone()), (2, values.clone()));
        }
        let u8s = b64.encode([0u8, 51, 102, 153, 204, 255, 0, 0, 0, 0, 0, 255]);
        let b = decode(&format!(
            r#"{{"observations": {{"encoding": "u8_base64", "shape": [2, 2, 3], "data": "{u8s}"}}}}"#
        ))
        .unwrap();
        assert_eq!(b.obs[1], 0.2);
        assert_eq!(b.obs[11], 1.0);
    }

    #[test]
    fn bad_encoded_observations_name_their_field() {
        let cases = [
            (
                r#"{"encoding": "f32_base64", "shape": [2, 2, 3], "data": "AAAAAA=="}"#,
                "observations.shape",
            ),
            (
                r#"{"encoding": "f32_base64", "shape": [18446744073709551615, 2, 2, 3], "data": ""}"#,
                "observations.shape",
            ),
            (
                r#"{"encoding": "f32_base64", "shape": [4611686018427387904, 4611686018427387904, 2], "data": ""}"#,
                "observations.shape",
            ),
            (
                r#"{"encoding": "f32_base64", "shape": [2, 2, 3], "data": "!!!!"}"#,
                "observations.data",
            ),
            (
                r#"{"encoding": "f16", "shape": [2, 2, 3], "data": ""}"#,
                "observations.encoding",
            ),
            (
                r#"{"shape": [2, 2, 3], "data": ""}"#,
                "observations.encoding",
            ),
            (
                r#"{"encoding": "u8_base64", "shape": [2, 2, 3], "data": "", "x": 1}"#,
                "observations.x",
            ),
        ];
        for (obs, want) in cases {
            let r = decode(&format!(r#"{{"observations": {obs}}}"#));
            assert_eq!(field(r), want, "{obs}");
        }
        // NaN as f32 bits is outside [0, 1].
        let b64 = base64::engine::general_purpose::STANDARD;
        let nan = b64.encode(f32::NAN.to_le_bytes().repeat(12));
        let r = decode(&format!(
            r#"{{"observations": {{"encoding": "f32_base64", "shape": [2, 2, 3], "data": "{nan}"}}}}"#
        ));
        assert_eq!(field(r), "observations.data");
    }

    #[test]
    fn other_fields_are_checked_and_broken_json_is_a_400() {
        let one = "[[[0,0,0],[0,0,0]],[[0,0,0],[0,0,0]]]";
        assert_eq!(
            field(decode(&format!(
                r#"{{"observations": {one}, "mode": "best"}}"#
            ))),
            "mode"
        );
        assert_eq!(
            field(decode(&format!(r#"{{"observations": {one}, "seed": -1}}"#))),
            "seed"
        );
        assert_eq!(
            field(decode(&format!(r#"{{"observations": {one}, "x": 1}}"#))),
            "x"
        );
        assert_eq!(field(decode(r#"{"mode": "greedy"}"#)), "observations");
        assert!(matches!(
            decode(r#"{"observations": [[[0"#),
            Err(ApiError::Body(_))
        ));
    }

    #[test]
    fn the_body_limit_covers_a_full_batch_in_every_encoding() {
        let chw = [4, 64, 64];
        let limit = body_limit(chw).unwrap();
        let per = 4 * 64 * 64;
        assert!(limit >= MAX_BATCH * per * 21);
        assert!(limit >= MAX_BATCH * per * 4 * 4 / 3 + 200);
        assert_eq!(body_limit([usize::MAX, 2, 1]), None);
    }
}
