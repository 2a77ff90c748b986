//! Nested JSON arrays, `[C][H][W]` or `[N][C][H][W]`, checked array by array as they are read.

use std::fmt;

use serde::de::{self, DeserializeSeed, SeqAccess, Visitor};

use super::{MAX_BATCH, Slot, fail};

/// The state of a nested-array parse.
pub(super) struct Nested<'a> {
    pub(super) chw: [usize; 3],
    /// 3 (`[C][H][W]`) or 4 (`[N][C][H][W]`): the depth of the first number.
    pub(super) rank: Option<usize>,
    /// Observations in a batch (rank 4).
    pub(super) n: usize,
    pub(super) out: Vec<f32>,
    pub(super) slot: Slot<'a>,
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
pub(super) struct Level<'s, 'a> {
    pub(super) st: &'s mut Nested<'a>,
    pub(super) depth: usize,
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
            if let Some((len, _)) = st.expected(depth)
                && count > len
            {
                return Err(fail(st.slot, FIELD, too_long(st.rank, depth, len, st.chw)));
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
