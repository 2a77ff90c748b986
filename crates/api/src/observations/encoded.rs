//! `{encoding, shape, data}`: base64 of little-endian `f32`s or of bytes scaled by 1/255.

use std::fmt;

use serde::Deserialize;
use serde::de::{self, DeserializeSeed, MapAccess, Visitor};

use super::{MAX_BATCH, Slot, extend_unit, f32_bytes, fail, first_outside_unit, from_le_in_place};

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
                data = Some(
                    map.next_value_seed(DataSeed { encoding, slot })
                        .map_err(|e| fail::<A::Error>(slot, "observations.data", e))?,
                );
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
    let values = data.into_values(encoding, slot)?;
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
    // Scaled bytes are in [0, 1] by construction; floats are checked.
    let outside = match encoding {
        Encoding::F32Base64 => first_outside_unit(&values),
        Encoding::U8Base64 => None,
    };
    if let Some(i) = outside {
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

/// Decoded `data`: values already, or bytes waiting for an encoding named after them.
enum Data {
    Values(Vec<f32>),
    /// `len` decoded bytes, held in `f32`s' memory: an `f32_base64` encoding named after them
    /// takes them as they are.
    Bytes {
        words: Vec<f32>,
        len: usize,
    },
}

impl Data {
    fn into_values<E: de::Error>(self, encoding: Encoding, slot: Slot<'_>) -> Result<Vec<f32>, E> {
        match (self, encoding) {
            (Data::Values(v), _) => Ok(v),
            (Data::Bytes { words, len }, Encoding::F32Base64) => f32s(words, len, slot),
            (Data::Bytes { words, len }, Encoding::U8Base64) => {
                let mut values = Vec::with_capacity(len);
                extend_unit(&mut values, &f32_bytes(&words)[..len]);
                Ok(values)
            }
        }
    }
}

/// The `f32`s of `len` little-endian bytes held in `words`; refused when `len` is not a whole
/// number of them.
fn f32s<E: de::Error>(mut words: Vec<f32>, len: usize, slot: Slot<'_>) -> Result<Vec<f32>, E> {
    if !len.is_multiple_of(4) {
        return Err(fail(
            slot,
            "observations.data",
            format!("f32_base64 data is {len} bytes, not a whole number of 4-byte floats"),
        ));
    }
    words.truncate(len / 4);
    from_le_in_place(&mut words);
    Ok(words)
}

struct DataSeed<'a> {
    encoding: Option<Encoding>,
    slot: Slot<'a>,
}

impl<'de> DeserializeSeed<'de> for DataSeed<'_> {
    type Value = Data;
    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<Data, D::Error> {
        // As bytes: serde_json then skips the UTF-8 check of a string (base64's alphabet is
        // ASCII, checked by the decoder), a pass over the whole body.
        d.deserialize_bytes(self)
    }
}

impl<'de> Visitor<'de> for DataSeed<'_> {
    type Value = Data;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("a base64 string")
    }

    fn visit_str<E: de::Error>(self, s: &str) -> Result<Data, E> {
        self.visit_bytes(s.as_bytes())
    }

    fn visit_bytes<E: de::Error>(self, s: &[u8]) -> Result<Data, E> {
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
        let len = base64_simd::STANDARD.decoded_length(s).map_err(bad)?;
        let data = |e: String| fail::<E>(self.slot, "observations.data", e);
        if let Some(Encoding::U8Base64) = self.encoding {
            return decode_u8s(s, len).map(Data::Values).map_err(data);
        }
        let words = decode_words(s, len).map_err(data)?;
        Ok(match self.encoding {
            Some(_) => Data::Values(f32s(words, len, self.slot)?),
            None => Data::Bytes { words, len },
        })
    }
}

/// The `len` bytes base64 `s` decodes to (`len` from `decoded_length`), in `f32`s' memory, the
/// last word zero-padded. SIMD decoding straight into the values' memory, not zeroed first:
/// no second copy of the data and no pass to clear it (zeroing was 2.5 % of a paper-net act's
/// server time; the scalar `base64` crate had taken half of its decode time).
fn decode_words(s: &[u8], len: usize) -> Result<Vec<f32>, String> {
    let n = len.div_ceil(4);
    let mut words = Vec::<f32>::with_capacity(n);
    let spare = &mut words.spare_capacity_mut()[..n];
    if let Some(last) = spare.last_mut() {
        last.write(0.0);
    }
    // SAFETY: the `n` words are `4 n >= len` bytes, each a `MaybeUninit<u8>` (no alignment,
    // no invalid value).
    let bytes = unsafe { std::slice::from_raw_parts_mut(spare.as_mut_ptr().cast(), len) };
    let written = base64_simd::STANDARD
        .decode(s, base64_simd::Out::from_uninit_slice(bytes))
        .map_err(|e| format!("not base64: {e}"))?
        .len();
    if written != len {
        return Err(format!(
            "not base64: {written} bytes where its length says {len}"
        ));
    }
    // SAFETY: the decoder wrote the first `len` bytes (checked above) and the last word's
    // tail was zeroed before, so the `n` words are initialised.
    unsafe { words.set_len(n) };
    Ok(words)
}

/// The `len` bytes `s` decodes to, each scaled to [0, 1]: 4,096 characters (3,072 bytes) at a
/// time through a buffer that stays in L1, so the bytes are not held whole beside the values.
fn decode_u8s(s: &[u8], len: usize) -> Result<Vec<f32>, String> {
    let b64 = base64_simd::STANDARD;
    let mut buf = [0u8; 3072];
    let mut values = Vec::with_capacity(len);
    for chunk in s.chunks(4096) {
        let bytes = b64
            .decode(chunk, base64_simd::Out::from_slice(&mut buf))
            .map_err(|e| format!("not base64: {e}"))?;
        extend_unit(&mut values, bytes);
    }
    // Each chunk decodes on its own, so padding that ends one before the last is only seen
    // here: the total falls short of what the string's length and final padding say.
    if values.len() != len {
        return Err("not base64: padding inside".into());
    }
    Ok(values)
}
