//! Nested JSON arrays, `[C][H][W]` or `[N][C][H][W]`, checked array by array as they are read.

use super::MAX_BATCH;
use super::numbers::Rules;

/// The state of a nested-array parse.
pub(super) struct Nested {
    pub(super) chw: [usize; 3],
    /// 3 (`[C][H][W]`) or 4 (`[N][C][H][W]`): the depth of the first number.
    pub(super) rank: Option<usize>,
    /// Observations in a batch (rank 4).
    pub(super) n: usize,
    pub(super) out: Vec<f32>,
}

impl Nested {
    pub(super) fn new(chw: [usize; 3]) -> Self {
        Self {
            chw,
            rank: None,
            n: 0,
            out: Vec::new(),
        }
    }

    /// The length an array at `depth` must have, or for the batch level its maximum.
    fn expected(&self, depth: usize) -> Option<(usize, bool)> {
        match self.rank? {
            3 => Some((self.chw[depth], true)),
            _ if depth == 0 => Some((MAX_BATCH, false)),
            _ => Some((self.chw[depth - 1], true)),
        }
    }
}

impl Rules for Nested {
    const FIELD: &'static str = "observations";
    const EXPECTING: &'static str = "an array of numbers in [0, 1]";

    fn open(&mut self, depth: usize) -> Result<(), String> {
        if depth >= 4 || self.rank.is_some_and(|r| depth >= r) {
            return Err("arrays nest deeper than [N][C][H][W]".into());
        }
        Ok(())
    }

    fn number(&mut self, depth: usize, v: f64) -> Result<(), String> {
        match self.rank {
            None if depth == 3 || depth == 4 => self.rank = Some(depth),
            None => {
                return Err(format!(
                    "nested arrays must be [C][H][W] or [N][C][H][W] with [C, H, W] = {:?}; the first number is {depth} arrays deep",
                    self.chw
                ));
            }
            Some(r) if r != depth => {
                return Err("numbers and arrays are mixed at the same depth".into());
            }
            Some(_) => {}
        }
        if !(0.0..=1.0).contains(&v) {
            let at = self.out.len();
            return Err(format!("value {v} at index {at} is outside [0, 1]"));
        }
        self.out.push(v as f32);
        Ok(())
    }

    fn count(&mut self, depth: usize, count: usize, closed: bool) -> Result<(), String> {
        // The first element fixed the rank: every later one is checked as it arrives.
        let expected = self.expected(depth);
        if !closed {
            return match expected {
                Some((len, _)) if count > len => Err(too_long(self.rank, depth, len, self.chw)),
                _ => Ok(()),
            };
        }
        match expected {
            None => Err("holds an empty array".into()),
            Some((len, exact)) if (exact && count != len) || count == 0 => Err(format!(
                "an array {depth} deep has {count} items where the model's shape {:?} needs {len}",
                self.chw
            )),
            Some(_) => {
                if depth == 0 {
                    self.n = count;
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
