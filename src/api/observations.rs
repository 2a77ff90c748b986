//! Decoding posted observations: compact base64 (`f32` little-endian or `u8` scaled by 1/255) with
//! an explicit shape, or plain nested JSON arrays (`[C][H][W]` for one, `[N][C][H][W]` for a batch).

use base64::Engine;
use serde::Deserialize;

use super::ApiError;

/// At most this many observations per request.
pub const MAX_BATCH: usize = 256;

#[derive(Debug, Deserialize)]
#[serde(untagged)]
pub enum ObservationsInput {
    Encoded(Encoded),
    Nested(serde_json::Value),
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Encoded {
    encoding: Encoding,
    shape: Vec<usize>,
    data: String,
}

#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(rename_all = "snake_case")]
enum Encoding {
    F32Base64,
    U8Base64,
}

fn nested_into(
    v: &serde_json::Value,
    depth: usize,
    dims: &mut Vec<usize>,
    out: &mut Vec<f32>,
) -> Result<(), ApiError> {
    match v {
        serde_json::Value::Array(items) => {
            if dims.len() == depth {
                dims.push(items.len());
            } else if dims[depth] != items.len() {
                return Err(ApiError::invalid(
                    "observations",
                    "nested arrays are ragged: every row must have the same length",
                ));
            }
            items
                .iter()
                .try_for_each(|x| nested_into(x, depth + 1, dims, out))
        }
        serde_json::Value::Number(n) => {
            if depth != dims.len() {
                return Err(ApiError::invalid(
                    "observations",
                    "numbers and arrays are mixed at the same depth",
                ));
            }
            out.push(n.as_f64().unwrap_or(f64::NAN) as f32);
            Ok(())
        }
        _ => Err(ApiError::invalid("observations", "must hold only numbers")),
    }
}

impl ObservationsInput {
    /// The observations as `[n, C, H, W]` floats in [0, 1], and `n`.
    pub fn decode(&self, chw: [usize; 3]) -> Result<(Vec<f32>, usize), ApiError> {
        let per: usize = chw.iter().product();
        let (values, shape) = match self {
            ObservationsInput::Nested(v) => {
                let (mut dims, mut out) = (vec![], vec![]);
                nested_into(v, 0, &mut dims, &mut out)?;
                (out, dims)
            }
            ObservationsInput::Encoded(e) => {
                let bytes = base64::engine::general_purpose::STANDARD
                    .decode(&e.data)
                    .map_err(|err| {
                        ApiError::invalid("observations.data", format!("not base64: {err}"))
                    })?;
                let values: Vec<f32> = match e.encoding {
                    Encoding::F32Base64 => {
                        if bytes.len() % 4 != 0 {
                            return Err(ApiError::invalid(
                                "observations.data",
                                "f32 data must be a whole number of 4-byte floats",
                            ));
                        }
                        bytes
                            .chunks_exact(4)
                            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                            .collect()
                    }
                    Encoding::U8Base64 => bytes.iter().map(|&b| f32::from(b) / 255.0).collect(),
                };
                if values.len() != e.shape.iter().product::<usize>() {
                    return Err(ApiError::invalid(
                        "observations.shape",
                        format!(
                            "shape {:?} does not match the {} values sent",
                            e.shape,
                            values.len()
                        ),
                    ));
                }
                (values, e.shape.clone())
            }
        };
        let n = match shape.as_slice() {
            [c, h, w] if [*c, *h, *w] == chw => 1,
            [n, c, h, w] if [*c, *h, *w] == chw => *n,
            _ => {
                return Err(ApiError::invalid(
                    "observations",
                    format!(
                        "shape {shape:?} must be [C, H, W] or [N, C, H, W] with [C, H, W] = {chw:?}"
                    ),
                ));
            }
        };
        if n == 0 || n > MAX_BATCH {
            return Err(ApiError::invalid(
                "observations",
                format!("batch size must be in 1..={MAX_BATCH}, got {n}"),
            ));
        }
        if let Some(i) = values.iter().position(|v| !(0.0..=1.0).contains(v)) {
            return Err(ApiError::invalid(
                "observations",
                format!("value {} at index {i} is outside [0, 1]", values[i]),
            ));
        }
        debug_assert_eq!(values.len(), n * per);
        Ok((values, n))
    }
}
