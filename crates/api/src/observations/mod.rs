//! Decoding an act request's body straight into the engine's `f32` buffer: compact base64 (`f32`
//! little-endian or `u8` scaled by 1/255) with an explicit shape, or plain nested JSON arrays
//! (`[C][H][W]` for one observation, `[N][C][H][W]` for a batch).
//!
//! The body is parsed against the model's shape: every array's length and every value's range
//! is checked as it is read, so a request is refused at the first value past what
//! `N ≤ MAX_BATCH` observations can hold. A body up to a full batch of base64 `f32`s
//! ([`whole_limit`]) is read whole and parsed from memory; a longer one (nested arrays) is
//! parsed as it arrives, so memory is the decoded batch at most plus, for base64, the encoded
//! string. A request is complete and valid before it can join a
//! dynamic batch, so one bad request cannot fail the others.

use std::cell::RefCell;
use std::fmt;
use std::io::{self, Read};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use axum::body::{Body, Bytes, HttpBody};
use axum::http::{HeaderMap, header};
use serde::de::{self, DeserializeSeed, MapAccess, SeqAccess, Visitor};
use tokio_stream::StreamExt;

mod encoded;
mod nested;
mod numbers;
#[cfg(test)]
mod tests;

use encoded::decode_encoded;
use nested::Nested;
pub(crate) use numbers::{Numbers, Rules};

use super::ApiError;
use cptrl_policy::ActionMode;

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

/// The body limit for observations of shape `chw` ([`body_limit`]), refusing a request whose
/// declared `Content-Length` is over it before a byte is read.
pub fn checked_limit(chw: [usize; 3], headers: &HeaderMap) -> Result<usize, ApiError> {
    let limit = body_limit(chw).ok_or(ApiError::TooLarge)?;
    let declared = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    if declared.is_some_and(|n| n > limit as u64) {
        return Err(ApiError::TooLarge);
    }
    Ok(limit)
}

/// The index of the first value outside [0, 1] (NaN included), if any. A branch-free pass over
/// 64-value blocks first (it vectorises; `position` alone took a quarter of a base64 decode),
/// then the exact index only in a block that has one.
pub fn first_outside_unit(values: &[f32]) -> Option<usize> {
    let inside = |v: &f32| (0.0..=1.0).contains(v);
    values.chunks(64).enumerate().find_map(|(b, block)| {
        let all = block.iter().fold(true, |ok, v| ok & inside(v));
        (!all).then(|| b * 64 + block.iter().position(|v| !inside(v)).unwrap_or(0))
    })
}

/// The bytes of `values`, for decoding into them in place.
pub(crate) fn f32_bytes_mut(values: &mut [f32]) -> &mut [u8] {
    // SAFETY: any byte pattern is a valid f32, u8 has no alignment requirement, and the
    // length covers exactly the slice's memory.
    unsafe { std::slice::from_raw_parts_mut(values.as_mut_ptr().cast::<u8>(), size_of_val(values)) }
}

/// The bytes of `values`.
pub(crate) fn f32_bytes(values: &[f32]) -> &[u8] {
    // SAFETY: as in `f32_bytes_mut`.
    unsafe { std::slice::from_raw_parts(values.as_ptr().cast::<u8>(), size_of_val(values)) }
}

/// Reads each value's bytes, written in place, as little-endian (nothing to do on a
/// little-endian CPU: the loop compiles away).
pub(crate) fn from_le_in_place(values: &mut [f32]) {
    for v in values {
        *v = f32::from_le_bytes(v.to_ne_bytes());
    }
}

/// A pixel byte scaled to [0, 1].
#[inline(always)]
fn unit(b: u8) -> f32 {
    f32::from(b) / 255.0
}

/// Appends each pixel byte scaled to [0, 1]: `b / 255`, exactly, in either loop.
pub(crate) fn extend_unit(out: &mut Vec<f32>, bytes: &[u8]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (asked above).
        unsafe { extend_unit_avx2(out, bytes) };
        return;
    }
    out.extend(bytes.iter().map(|&b| unit(b)));
}

/// [`extend_unit`] compiled for AVX2, which divides eight at a time: 8.3 µs for a paper-net
/// observation against the default build's 16.6 (SSE2, four at a time).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn extend_unit_avx2(out: &mut Vec<f32>, bytes: &[u8]) {
    out.extend(bytes.iter().map(|&b| unit(b)));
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
/// CPU work). A body within [`whole_limit`] is parsed from memory; a longer one (nested
/// arrays only) as it arrives.
pub async fn read_act(body: Body, limit: usize, chw: [usize; 3]) -> Result<ActBody, ApiError> {
    decode_body(
        body,
        limit,
        whole_limit(chw),
        move |received| match received {
            Received::Whole(bytes) => decode_act_slice(&bytes, chw),
            Received::Streamed(mut reader) => decode_act(&mut reader, chw),
        },
    )
    .await
}

/// The largest body that is read whole before it is parsed: a full batch in the widest
/// compact encoding (base64 of `f32`s). The base64 string is held whole in either path (serde
/// hands a string's visitor all of it), so reading such a body whole costs no more memory,
/// and serde_json parses from memory several times faster than from a reader (it scans a
/// string in bulk instead of byte by byte: that was 60 % of a paper-net act's server CPU).
/// Nested arrays longer than this are parsed as they arrive, holding only their floats.
pub fn whole_limit(chw: [usize; 3]) -> usize {
    let per = chw.iter().fold(1usize, |a, &d| a.saturating_mul(d));
    per.saturating_mul(4)
        .div_ceil(3)
        .saturating_mul(4 * MAX_BATCH)
        .saturating_add(BODY_OVERHEAD_BYTES)
}

/// The reader a streamed body is decoded from: buffered over the capped body, so a parser
/// that reads byte by byte is served from the buffer (a concrete type: a `dyn Read` per byte
/// made the base64 act path 2.5× slower).
pub type BodyReader = io::BufReader<Capped<Box<dyn Read + Send>>>;

/// A request body as its decoder gets it.
pub enum Received {
    /// The whole body: it ended within the route's `whole_max` bytes.
    Whole(Vec<u8>),
    /// A longer body: the bytes read so far, then the rest as it arrives.
    Streamed(BodyReader),
}

type DataStream = std::pin::Pin<Box<dyn tokio_stream::Stream<Item = io::Result<Bytes>> + Send>>;

/// Reads `body` (at most `limit` bytes, refused as [`ApiError::TooLarge`] past it; dropped
/// when it stalls for [`BODY_IDLE`]) and runs `decode` on it on a blocking thread: whole when
/// it ends within `whole_max` bytes, streamed otherwise.
pub async fn decode_body<T: Send + 'static>(
    body: Body,
    limit: usize,
    whole_max: usize,
    decode: impl FnOnce(Received) -> Result<T, ApiError> + Send + 'static,
) -> Result<T, ApiError> {
    let whole_max = whole_max.min(limit);
    let expected = usize::try_from(HttpBody::size_hint(&body).lower()).unwrap_or(usize::MAX);
    let mut head = Vec::with_capacity(expected.min(whole_max + 1));
    let mut stream: DataStream =
        Box::pin(body.into_data_stream().timeout(BODY_IDLE).map(|r| match r {
            Ok(chunk) => chunk.map_err(io::Error::other),
            Err(_) => Err(io::Error::new(io::ErrorKind::TimedOut, "the body stalled")),
        }));
    let ended = loop {
        match stream.next().await {
            None => break true,
            Some(Err(e)) => return Err(ApiError::Body(e.to_string())),
            Some(Ok(chunk)) => {
                if head.len() + chunk.len() > limit {
                    return Err(ApiError::TooLarge);
                }
                head.extend_from_slice(&chunk);
                if head.len() > whole_max {
                    break false;
                }
            }
        }
    };
    let over = Arc::new(AtomicBool::new(false));
    let flag = Arc::clone(&over);
    let decoded = tokio::task::spawn_blocking(move || {
        if ended {
            return decode(Received::Whole(head));
        }
        let rest = tokio_util::io::SyncIoBridge::new(tokio_util::io::StreamReader::new(stream));
        let capped = Capped {
            inner: Box::new(io::Cursor::new(head).chain(rest)) as Box<dyn Read + Send>,
            left: limit as u64,
            over: flag,
        };
        decode(Received::Streamed(io::BufReader::with_capacity(
            64 << 10,
            capped,
        )))
    })
    .await
    .map_err(|e| ApiError::internal("the body decoder", e))?;
    match decoded {
        Err(_) if over.load(Ordering::SeqCst) => Err(ApiError::TooLarge),
        other => other,
    }
}

/// A reader that fails once more than `left` bytes are asked of it.
pub struct Capped<R> {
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
    decode_act_with(serde_json::Deserializer::from_reader(reader), chw)
}

/// Decodes an act request held whole in `bytes`: the same as [`decode_act`], faster.
pub fn decode_act_slice(bytes: &[u8], chw: [usize; 3]) -> Result<ActBody, ApiError> {
    decode_act_with(serde_json::Deserializer::from_slice(bytes), chw)
}

fn decode_act_with<'de, R: serde_json::de::Read<'de>>(
    mut de: serde_json::Deserializer<R>,
    chw: [usize; 3],
) -> Result<ActBody, ApiError> {
    let slot = RefCell::new(None);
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

pub(crate) type Slot<'a> = &'a RefCell<Option<ApiError>>;

/// Records the precise error (field and reason) and hands serde an error that stops the parse.
pub(crate) fn fail<E: de::Error>(slot: Slot<'_>, field: &str, detail: impl fmt::Display) -> E {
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
        let mut nested = Nested::new(self.chw);
        Numbers::new(&mut nested, self.slot).visit_seq(seq)?;
        let n = if nested.rank == Some(4) { nested.n } else { 1 };
        Ok((nested.out, n))
    }

    fn visit_map<A: MapAccess<'de>>(self, map: A) -> Result<Self::Value, A::Error> {
        decode_encoded(map, self.chw, self.slot)
    }
}
