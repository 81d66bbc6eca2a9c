//! `StateVec` (one 100-D state + mask) and `ActionChunk` (H × 100 actions + masks).
//!
//! Values are `f32` in the units the context says: physical units before the
//! [`Normalizer`](crate::normalizer::Normalizer), [-1, 1]-ish after it. Masked coordinates are
//! kept at zero by the constructors and by [`StateVec::zero_masked`].

use crate::slots::{Mask, Slot, SLOT_DIM};
use serde::{Deserialize, Serialize};

/// Default action horizon H (docs/design.md §2: a 24-step chunk).
pub const DEFAULT_HORIZON: usize = 24;

/// Errors of vector construction and access.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum VectorError {
    /// A flat buffer did not have the expected length.
    #[error("{what}: expected {expected} values, got {got}")]
    Length {
        /// What was being built.
        what: &'static str,
        /// Expected length.
        expected: usize,
        /// Actual length.
        got: usize,
    },
    /// A value was NaN or infinite.
    #[error("{what}: non-finite value {value} at coordinate {index}")]
    NonFinite {
        /// What was being checked.
        what: &'static str,
        /// Flat index of the bad value.
        index: usize,
        /// The value.
        value: f32,
    },
    /// A horizon of zero steps.
    #[error("an action chunk needs at least one step")]
    EmptyHorizon,
}

/// One unified state: 100 values and their validity mask.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StateVec {
    /// The 100 coordinates (masked ones are zero).
    #[serde(with = "array100")]
    pub values: [f32; SLOT_DIM],
    /// Which coordinates are valid.
    pub mask: Mask,
}

impl StateVec {
    /// All zeros with the given mask.
    pub fn zeros(mask: Mask) -> StateVec {
        StateVec { values: [0.0; SLOT_DIM], mask }
    }

    /// From 100 values; masked coordinates are set to zero.
    pub fn new(values: [f32; SLOT_DIM], mask: Mask) -> StateVec {
        let mut s = StateVec { values, mask };
        s.zero_masked();
        s
    }

    /// From a slice that must hold exactly 100 values.
    pub fn from_slice(values: &[f32], mask: Mask) -> Result<StateVec, VectorError> {
        let arr: [f32; SLOT_DIM] = values.try_into().map_err(|_| VectorError::Length {
            what: "StateVec",
            expected: SLOT_DIM,
            got: values.len(),
        })?;
        Ok(StateVec::new(arr, mask))
    }

    /// The coordinates of one slot.
    pub fn slot(&self, slot: Slot) -> &[f32] {
        &self.values[slot.range()]
    }

    /// The coordinates of one slot, mutably.
    pub fn slot_mut(&mut self, slot: Slot) -> &mut [f32] {
        &mut self.values[slot.range()]
    }

    /// Sets masked coordinates to zero.
    pub fn zero_masked(&mut self) {
        for (i, v) in self.values.iter_mut().enumerate() {
            if !self.mask.get(i) {
                *v = 0.0;
            }
        }
    }

    /// Errors on the first NaN/Inf among valid coordinates.
    pub fn check_finite(&self) -> Result<(), VectorError> {
        check_finite("StateVec", &self.values, |i| self.mask.get(i))
    }
}

/// H future actions in the unified layout, with a per-coordinate mask (what the embodiment has)
/// and a per-step mask (which steps are real; padding after an RTC offset is masked).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionChunk {
    /// Row-major `[H, 100]` values.
    pub values: Vec<f32>,
    /// Coordinate validity (shared by all steps).
    pub mask: Mask,
    /// Step validity, length H.
    pub step_mask: Vec<bool>,
}

impl ActionChunk {
    /// `horizon` zero steps, all steps valid.
    pub fn zeros(horizon: usize, mask: Mask) -> ActionChunk {
        ActionChunk { values: vec![0.0; horizon * SLOT_DIM], mask, step_mask: vec![true; horizon] }
    }

    /// From row-major `[H, 100]` values; masked coordinates are zeroed, all steps valid.
    pub fn from_flat(values: Vec<f32>, mask: Mask) -> Result<ActionChunk, VectorError> {
        if values.is_empty() {
            return Err(VectorError::EmptyHorizon);
        }
        if !values.len().is_multiple_of(SLOT_DIM) {
            return Err(VectorError::Length {
                what: "ActionChunk",
                expected: (values.len() / SLOT_DIM + 1) * SLOT_DIM,
                got: values.len(),
            });
        }
        let horizon = values.len() / SLOT_DIM;
        let mut c = ActionChunk { values, mask, step_mask: vec![true; horizon] };
        c.zero_masked();
        Ok(c)
    }

    /// Stacks states into a chunk (one step each); the mask is the first state's.
    pub fn from_states(states: &[StateVec]) -> Result<ActionChunk, VectorError> {
        let first = states.first().ok_or(VectorError::EmptyHorizon)?;
        let mut c = ActionChunk::zeros(states.len(), first.mask);
        for (h, s) in states.iter().enumerate() {
            c.step_mut(h).copy_from_slice(&s.values);
        }
        c.zero_masked();
        Ok(c)
    }

    /// Number of steps H.
    pub fn horizon(&self) -> usize {
        self.step_mask.len()
    }

    /// Step `h` as 100 values. Panics if `h >= H` (an index bug, not an input error).
    pub fn step(&self, h: usize) -> &[f32] {
        &self.values[h * SLOT_DIM..(h + 1) * SLOT_DIM]
    }

    /// Step `h`, mutably.
    pub fn step_mut(&mut self, h: usize) -> &mut [f32] {
        &mut self.values[h * SLOT_DIM..(h + 1) * SLOT_DIM]
    }

    /// Step `h` as a [`StateVec`] with the chunk's coordinate mask.
    pub fn step_state(&self, h: usize) -> StateVec {
        let mut s = StateVec::zeros(self.mask);
        s.values.copy_from_slice(self.step(h));
        s
    }

    /// Sets masked coordinates of every step to zero.
    pub fn zero_masked(&mut self) {
        for row in self.values.chunks_mut(SLOT_DIM) {
            for (i, v) in row.iter_mut().enumerate() {
                if !self.mask.get(i) {
                    *v = 0.0;
                }
            }
        }
    }

    /// Errors on the first NaN/Inf among valid coordinates of valid steps.
    pub fn check_finite(&self) -> Result<(), VectorError> {
        check_finite("ActionChunk", &self.values, |i| {
            self.mask.get(i % SLOT_DIM) && self.step_mask.get(i / SLOT_DIM).copied().unwrap_or(false)
        })
    }

    /// The loss weight of every value (`[H, 100]`): 1 where both the coordinate and the step are
    /// valid, else 0.
    pub fn loss_weights(&self) -> Vec<f32> {
        let coord = self.mask.to_f32();
        let mut w = Vec::with_capacity(self.values.len());
        for &step_valid in &self.step_mask {
            for &c in &coord {
                w.push(if step_valid { c } else { 0.0 });
            }
        }
        w
    }
}

fn check_finite(what: &'static str, values: &[f32], valid: impl Fn(usize) -> bool) -> Result<(), VectorError> {
    for (index, &value) in values.iter().enumerate() {
        if valid(index) && !value.is_finite() {
            return Err(VectorError::NonFinite { what, index, value });
        }
    }
    Ok(())
}

/// serde for `[f32; 100]` (serde derives only arrays up to 32).
mod array100 {
    use super::SLOT_DIM;
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &[f32; SLOT_DIM], s: S) -> Result<S::Ok, S::Error> {
        s.collect_seq(v.iter())
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<[f32; SLOT_DIM], D::Error> {
        let v = Vec::<f32>::deserialize(d)?;
        let n = v.len();
        v.try_into().map_err(|_| serde::de::Error::custom(format!("expected {SLOT_DIM} values, got {n}")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn masked_coordinates_are_zeroed() {
        let mask = Mask::from_slot(Slot::LeftGripper);
        let s = StateVec::new([1.0; SLOT_DIM], mask);
        assert_eq!(s.values[9], 1.0);
        assert_eq!(s.values.iter().sum::<f32>(), 1.0);
        let mut bad = s.clone();
        bad.values[9] = f32::NAN;
        assert!(matches!(bad.check_finite(), Err(VectorError::NonFinite { index: 9, .. })));
        bad.values[9] = 0.0;
        bad.values[50] = f32::INFINITY; // masked: ignored
        assert!(bad.check_finite().is_ok());
    }

    #[test]
    fn chunk_shapes_and_weights() {
        assert_eq!(
            ActionChunk::from_flat(vec![0.0; 150], Mask::FULL),
            Err(VectorError::Length { what: "ActionChunk", expected: 200, got: 150 })
        );
        assert_eq!(ActionChunk::from_flat(vec![], Mask::FULL), Err(VectorError::EmptyHorizon));
        let mut c = ActionChunk::zeros(DEFAULT_HORIZON, Mask::from_slot(Slot::Torso));
        c.step_mask[23] = false;
        let w = c.loss_weights();
        assert_eq!(w.len(), 2400);
        assert_eq!(w.iter().sum::<f32>(), 4.0 * 23.0);
        let json = serde_json::to_string(&c.step_state(0)).expect("ser");
        let back: StateVec = serde_json::from_str(&json).expect("de");
        assert_eq!(back, c.step_state(0));
    }
}
