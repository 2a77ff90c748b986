//! `{encoding, shape, data}`: base64 of little-endian `f32`s or of bytes scaled by 1/255.

use std::fmt;

use serde::Deserialize;
use serde::de::{self, DeserializeSeed, MapAccess, Visitor};

use super::{MAX_BATCH, Slot, fail, first_outside_unit};

#[derive(Clone, Copy, Debug, Deserialize)]
#[serde(rename_all = "snake_case")]
enum Encoding {
    F32Base64,
    U8Base64,
}

/// `{encoding, shape, data}`: the shape is checked against the model before the data is
/// decoded, and the data is decoded into floats directly when the encoding came first.
pub(super) fn decode_encoded<'de, A: MapAccess<'de>>(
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
    if let Some(i) = first_outside_unit(&values) {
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
        let bad = |e: base64_simd::Error| {
            fail::<E>(self.slot, "observations.data", format!("not base64: {e}"))
        };
        if !s.len().is_multiple_of(4) {
            return Err(fail(
                self.slot,
                "observations.data",
                "not base64: the length is not a multiple of 4",
            ));
        }
        // Whole 4-character groups decode independently: 4,096 characters (3,072 bytes, a
        // whole number of f32s) at a time, so no second copy of the data is made. SIMD
        // decoding: the scalar `base64` crate took half of a paper-net act's decode time.
        let b64 = base64_simd::STANDARD;
        let mut buf = [0u8; 3072];
        let bytes_len = s.len() / 4 * 3;
        let mut floats = Vec::new();
        let mut bytes = Vec::new();
        match self.encoding {
            Some(Encoding::F32Base64) => floats.reserve(bytes_len / 4),
            Some(Encoding::U8Base64) => floats.reserve(bytes_len),
            None => bytes.reserve(bytes_len),
        }
        for chunk in s.as_bytes().chunks(4096) {
            let k = b64
                .decode(chunk, base64_simd::Out::from_slice(&mut buf))
                .map_err(bad)?
                .len();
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
