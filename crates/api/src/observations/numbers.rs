//! Numbers in nested JSON arrays, read as they stream: the one visitor behind `/v1`'s nested
//! observations and `/v2`'s `data`. Each caller brings its [`Rules`] — the depth its numbers sit
//! at, how long each array may be, which values it takes — and a broken rule stops the parse at
//! that value, so memory is only what the rules let through.

use std::fmt;

use serde::de::{self, DeserializeSeed, SeqAccess, Visitor};

use super::{Slot, fail};

/// What a nested-array field accepts. Each check returns the reason a value or an array is
/// refused; the visitor names [`Rules::FIELD`] with it.
pub(crate) trait Rules {
    /// The request field the arrays are.
    const FIELD: &'static str;
    /// What the field holds, for serde's type errors.
    const EXPECTING: &'static str;
    /// Whether an array may open `depth` arrays deep (0: the field itself).
    fn open(&mut self, depth: usize) -> Result<(), String>;
    /// Takes a number found `depth` arrays deep.
    fn number(&mut self, depth: usize, v: f64) -> Result<(), String>;
    /// Checks the array at `depth` once it holds `count` elements, and again when it closes.
    fn count(&mut self, depth: usize, count: usize, closed: bool) -> Result<(), String>;
}

/// The value `depth` arrays deep in a field read by `R`'s rules.
pub(crate) struct Numbers<'s, 'a, R> {
    rules: &'s mut R,
    depth: usize,
    slot: Slot<'a>,
}

impl<'s, 'a, R: Rules> Numbers<'s, 'a, R> {
    /// The field's outermost value.
    pub(crate) fn new(rules: &'s mut R, slot: Slot<'a>) -> Self {
        Self {
            rules,
            depth: 0,
            slot,
        }
    }

    fn check<E: de::Error>(slot: Slot<'_>, checked: Result<(), String>) -> Result<(), E> {
        checked.map_err(|reason| fail(slot, R::FIELD, reason))
    }

    fn number<E: de::Error>(self, v: f64) -> Result<(), E> {
        Self::check(self.slot, self.rules.number(self.depth, v))
    }
}

impl<'de, R: Rules> DeserializeSeed<'de> for Numbers<'_, '_, R> {
    type Value = ();
    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<(), D::Error> {
        d.deserialize_any(self)
    }
}

impl<'de, R: Rules> Visitor<'de> for Numbers<'_, '_, R> {
    type Value = ();

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str(R::EXPECTING)
    }

    fn visit_f64<E: de::Error>(self, v: f64) -> Result<(), E> {
        self.number(v)
    }
    fn visit_u64<E: de::Error>(self, v: u64) -> Result<(), E> {
        self.number(v as f64)
    }
    fn visit_i64<E: de::Error>(self, v: i64) -> Result<(), E> {
        self.number(v as f64)
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<(), A::Error> {
        let (rules, depth, slot) = (self.rules, self.depth, self.slot);
        Self::check(slot, rules.open(depth))?;
        let mut count = 0usize;
        while seq
            .next_element_seed(Numbers {
                rules: &mut *rules,
                depth: depth + 1,
                slot,
            })?
            .is_some()
        {
            count += 1;
            Self::check(slot, rules.count(depth, count, false))?;
        }
        Self::check(slot, rules.count(depth, count, true))
    }
}
