//! The unified 100-D state-action slot layout (docs/design.md §1) and validity masks.
//!
//! Every embodiment writes its state and actions into the same 100 coordinates; the slots it
//! does not have stay zero and are masked out of attention inputs and losses.
//!
//! | slot | range | dims | meaning |
//! |---|---|---|---|
//! | [`Slot::LeftEef`] | [0, 9) | 9 | left end-effector: xyz + rot6d |
//! | [`Slot::LeftGripper`] | [9, 10) | 1 | left gripper (0 open … 1 closed) |
//! | [`Slot::RightEef`] | [10, 19) | 9 | right end-effector: xyz + rot6d |
//! | [`Slot::RightGripper`] | [19, 20) | 1 | right gripper |
//! | [`Slot::LeftArm`] | [20, 27) | 7 | left arm joints |
//! | [`Slot::RightArm`] | [27, 34) | 7 | right arm joints |
//! | [`Slot::Torso`] | [34, 38) | 4 | torso joints |
//! | [`Slot::Base`] | [38, 54) | 16 | mobile base and auxiliary motion channels |
//! | [`Slot::LeftHand`] | [54, 77) | 23 | left dexterous hand joints |
//! | [`Slot::RightHand`] | [77, 100) | 23 | right dexterous hand joints |
//!
//! Inside an end-effector slot the order is `x, y, z` then the rotation's first column then its
//! second column (see [`crate::geometry::rot6d_from_rotation`]).

use serde::{Deserialize, Serialize};
use std::fmt;
use std::ops::Range;

/// Number of coordinates of the unified state/action vector.
pub const SLOT_DIM: usize = 100;

/// One named slot of the unified layout.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Slot {
    /// Left end-effector pose: xyz + rot6d (9 dims).
    LeftEef,
    /// Left gripper opening, 0 = open, 1 = closed (1 dim).
    LeftGripper,
    /// Right end-effector pose: xyz + rot6d (9 dims).
    RightEef,
    /// Right gripper opening (1 dim).
    RightGripper,
    /// Left arm joint positions (7 dims; shorter arms mask the tail).
    LeftArm,
    /// Right arm joint positions (7 dims).
    RightArm,
    /// Torso joints (4 dims).
    Torso,
    /// Mobile base and auxiliary motion channels (16 dims).
    Base,
    /// Left dexterous hand joints (23 dims).
    LeftHand,
    /// Right dexterous hand joints (23 dims).
    RightHand,
}

/// What kind of quantity a coordinate holds; decides how geometry and normalisation treat it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ChannelKind {
    /// End-effector translation (metres).
    Position,
    /// One of the six rot6d entries of an end-effector rotation (unitless, never rescaled).
    Rot6d,
    /// Gripper opening in [0, 1].
    Gripper,
    /// A joint coordinate (radians or metres).
    Joint,
    /// A base / auxiliary motion channel (velocities or planar pose, per embodiment).
    Base,
}

impl Slot {
    /// All slots in layout order.
    pub const ALL: [Slot; 10] = [
        Slot::LeftEef,
        Slot::LeftGripper,
        Slot::RightEef,
        Slot::RightGripper,
        Slot::LeftArm,
        Slot::RightArm,
        Slot::Torso,
        Slot::Base,
        Slot::LeftHand,
        Slot::RightHand,
    ];

    /// The coordinate range of this slot inside the 100-D vector.
    ///
    /// ```
    /// use zima_core::slots::Slot;
    /// assert_eq!(Slot::RightArm.range(), 27..34);
    /// ```
    pub const fn range(self) -> Range<usize> {
        let (start, len) = match self {
            Slot::LeftEef => (0, 9),
            Slot::LeftGripper => (9, 1),
            Slot::RightEef => (10, 9),
            Slot::RightGripper => (19, 1),
            Slot::LeftArm => (20, 7),
            Slot::RightArm => (27, 7),
            Slot::Torso => (34, 4),
            Slot::Base => (38, 16),
            Slot::LeftHand => (54, 23),
            Slot::RightHand => (77, 23),
        };
        start..start + len
    }

    /// Number of coordinates of this slot.
    pub const fn len(self) -> usize {
        let r = self.range();
        r.end - r.start
    }

    /// Always false: every slot has at least one coordinate (present for clippy's sake).
    pub const fn is_empty(self) -> bool {
        false
    }

    /// The snake_case name used in configs and mapping files.
    pub const fn name(self) -> &'static str {
        match self {
            Slot::LeftEef => "left_eef",
            Slot::LeftGripper => "left_gripper",
            Slot::RightEef => "right_eef",
            Slot::RightGripper => "right_gripper",
            Slot::LeftArm => "left_arm",
            Slot::RightArm => "right_arm",
            Slot::Torso => "torso",
            Slot::Base => "base",
            Slot::LeftHand => "left_hand",
            Slot::RightHand => "right_hand",
        }
    }

    /// Looks a slot up by its name (see [`Slot::name`]).
    ///
    /// ```
    /// use zima_core::slots::Slot;
    /// assert_eq!(Slot::from_name("torso"), Some(Slot::Torso));
    /// assert_eq!(Slot::from_name("tail"), None);
    /// ```
    pub fn from_name(name: &str) -> Option<Slot> {
        Slot::ALL.into_iter().find(|s| s.name() == name)
    }

    /// The slot that holds coordinate `index`, if `index < 100`.
    pub fn of_index(index: usize) -> Option<Slot> {
        Slot::ALL.into_iter().find(|s| s.range().contains(&index))
    }

    /// The kind of the coordinate at `offset` inside this slot.
    pub const fn channel_kind(self, offset: usize) -> ChannelKind {
        match self {
            Slot::LeftEef | Slot::RightEef => {
                if offset < 3 {
                    ChannelKind::Position
                } else {
                    ChannelKind::Rot6d
                }
            }
            Slot::LeftGripper | Slot::RightGripper => ChannelKind::Gripper,
            Slot::LeftArm | Slot::RightArm | Slot::Torso | Slot::LeftHand | Slot::RightHand => ChannelKind::Joint,
            Slot::Base => ChannelKind::Base,
        }
    }
}

impl fmt::Display for Slot {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The kind of every one of the 100 coordinates, in order.
pub fn channel_kinds() -> [ChannelKind; SLOT_DIM] {
    let mut kinds = [ChannelKind::Joint; SLOT_DIM];
    for slot in Slot::ALL {
        for (off, i) in slot.range().enumerate() {
            kinds[i] = slot.channel_kind(off);
        }
    }
    kinds
}

/// A human-readable name for coordinate `index`, e.g. `left_eef[3]`.
pub fn coordinate_name(index: usize) -> String {
    match Slot::of_index(index) {
        Some(slot) => format!("{}[{}]", slot.name(), index - slot.range().start),
        None => format!("out_of_range[{index}]"),
    }
}

/// Validity of each of the 100 coordinates (bit i set = coordinate i is valid).
///
/// Serialised as the sorted list of valid coordinate indices.
#[derive(Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct Mask(u128);

impl Mask {
    /// No coordinate valid.
    pub const EMPTY: Mask = Mask(0);
    /// All 100 coordinates valid.
    pub const FULL: Mask = Mask((1u128 << SLOT_DIM) - 1);

    /// Mask of the coordinates `range` (clamped to the 100-D vector).
    pub fn from_range(range: Range<usize>) -> Mask {
        let mut m = Mask::EMPTY;
        for i in range.start..range.end.min(SLOT_DIM) {
            m.set(i, true);
        }
        m
    }

    /// Mask with every coordinate of `slot` valid.
    pub fn from_slot(slot: Slot) -> Mask {
        Mask::from_range(slot.range())
    }

    /// Mask with the first `n` coordinates of `slot` valid (e.g. a 6-DoF arm in the 7-joint slot).
    pub fn from_slot_prefix(slot: Slot, n: usize) -> Mask {
        let r = slot.range();
        Mask::from_range(r.start..r.start + n.min(slot.len()))
    }

    /// Mask from a list of valid indices; indices ≥ 100 are rejected.
    pub fn from_indices(indices: &[usize]) -> Result<Mask, MaskError> {
        let mut m = Mask::EMPTY;
        for &i in indices {
            if i >= SLOT_DIM {
                return Err(MaskError::OutOfRange(i));
            }
            m.set(i, true);
        }
        Ok(m)
    }

    /// Whether coordinate `i` is valid (false for i ≥ 100).
    pub fn get(self, i: usize) -> bool {
        i < SLOT_DIM && (self.0 >> i) & 1 == 1
    }

    /// Sets coordinate `i` (ignored for i ≥ 100).
    pub fn set(&mut self, i: usize, valid: bool) {
        if i >= SLOT_DIM {
            return;
        }
        if valid {
            self.0 |= 1u128 << i;
        } else {
            self.0 &= !(1u128 << i);
        }
    }

    /// Number of valid coordinates.
    pub fn count(self) -> usize {
        self.0.count_ones() as usize
    }

    /// Union of two masks.
    pub fn union(self, other: Mask) -> Mask {
        Mask(self.0 | other.0)
    }

    /// Intersection of two masks.
    pub fn intersection(self, other: Mask) -> Mask {
        Mask(self.0 & other.0)
    }

    /// Whether every coordinate valid in `self` is valid in `other`.
    pub fn is_subset_of(self, other: Mask) -> bool {
        self.0 & !other.0 == 0
    }

    /// Whether any coordinate of `slot` is valid.
    pub fn has_slot(self, slot: Slot) -> bool {
        self.intersection(Mask::from_slot(slot)).count() > 0
    }

    /// Number of valid coordinates inside `slot`.
    pub fn count_in(self, slot: Slot) -> usize {
        self.intersection(Mask::from_slot(slot)).count()
    }

    /// Iterator over valid indices in increasing order.
    pub fn indices(self) -> impl Iterator<Item = usize> {
        (0..SLOT_DIM).filter(move |&i| self.get(i))
    }

    /// The mask as 100 floats (1.0 valid, 0.0 masked), the form losses multiply by.
    pub fn to_f32(self) -> [f32; SLOT_DIM] {
        let mut out = [0.0; SLOT_DIM];
        for (i, o) in out.iter_mut().enumerate() {
            if self.get(i) {
                *o = 1.0;
            }
        }
        out
    }

    /// Raw bits (bit i = coordinate i).
    pub fn bits(self) -> u128 {
        self.0
    }
}

impl fmt::Debug for Mask {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Mask({} valid: ", self.count())?;
        let mut first = true;
        for slot in Slot::ALL {
            let n = self.count_in(slot);
            if n > 0 {
                if !first {
                    write!(f, ", ")?;
                }
                write!(f, "{}={}", slot.name(), n)?;
                first = false;
            }
        }
        write!(f, ")")
    }
}

impl Serialize for Mask {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let v: Vec<usize> = self.indices().collect();
        v.serialize(s)
    }
}

impl<'de> Deserialize<'de> for Mask {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let v = Vec::<usize>::deserialize(d)?;
        Mask::from_indices(&v).map_err(serde::de::Error::custom)
    }
}

/// Errors building a mask.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum MaskError {
    /// An index was not below 100.
    #[error("mask index {0} is out of range (the unified vector has {SLOT_DIM} coordinates)")]
    OutOfRange(usize),
}

/// How many coordinates of a slot an embodiment uses: all, or the first `n` (e.g. 6 of 7 arm
/// joints).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct SlotUse {
    /// The slot.
    pub slot: Slot,
    /// Coordinates used from the start of the slot (≤ `slot.len()`).
    pub used: usize,
}

impl SlotUse {
    /// Uses the whole slot.
    pub fn full(slot: Slot) -> SlotUse {
        SlotUse { slot, used: slot.len() }
    }

    /// Uses the first `n` coordinates of the slot (clamped to its length).
    pub fn prefix(slot: Slot, n: usize) -> SlotUse {
        SlotUse { slot, used: n.min(slot.len()) }
    }
}

/// The mask of an embodiment's active slot set.
///
/// ```
/// use zima_core::slots::{mask_of, Slot, SlotUse};
/// // DROID: one Franka — left EEF, left gripper and 7 left arm joints.
/// let droid = mask_of(&[
///     SlotUse::full(Slot::LeftEef),
///     SlotUse::full(Slot::LeftGripper),
///     SlotUse::full(Slot::LeftArm),
/// ]);
/// assert_eq!(droid.count(), 17);
/// ```
pub fn mask_of(uses: &[SlotUse]) -> Mask {
    uses.iter().fold(Mask::EMPTY, |m, u| m.union(Mask::from_slot_prefix(u.slot, u.used)))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// docs/design.md §1's table, written out by hand: (name, start, len).
    const LAYOUT_TABLE: [(&str, usize, usize); 10] = [
        ("left_eef", 0, 9),
        ("left_gripper", 9, 1),
        ("right_eef", 10, 9),
        ("right_gripper", 19, 1),
        ("left_arm", 20, 7),
        ("right_arm", 27, 7),
        ("torso", 34, 4),
        ("base", 38, 16),
        ("left_hand", 54, 23),
        ("right_hand", 77, 23),
    ];

    #[test]
    fn slot_table_matches_spec() {
        assert_eq!(Slot::ALL.len(), LAYOUT_TABLE.len());
        let mut next = 0;
        for (slot, (name, start, len)) in Slot::ALL.iter().zip(LAYOUT_TABLE) {
            assert_eq!(slot.name(), name);
            assert_eq!(slot.range(), start..start + len, "{name}");
            assert_eq!(slot.len(), len);
            assert_eq!(slot.range().start, next, "slots are contiguous");
            assert_eq!(Slot::from_name(name), Some(*slot));
            next = slot.range().end;
        }
        assert_eq!(next, SLOT_DIM);
        assert_eq!(SLOT_DIM, 100);
        assert_eq!(Mask::FULL.count(), 100);
    }

    #[test]
    fn every_index_has_one_slot() {
        for i in 0..SLOT_DIM {
            let s = Slot::of_index(i).expect("covered");
            assert!(s.range().contains(&i));
        }
        assert_eq!(Slot::of_index(100), None);
        assert_eq!(coordinate_name(13), "right_eef[3]");
    }

    #[test]
    fn channel_kinds_by_slot() {
        let k = channel_kinds();
        assert_eq!(k[0], ChannelKind::Position);
        assert_eq!(k[3], ChannelKind::Rot6d);
        assert_eq!(k[8], ChannelKind::Rot6d);
        assert_eq!(k[9], ChannelKind::Gripper);
        assert_eq!(k[12], ChannelKind::Position);
        assert_eq!(k[13], ChannelKind::Rot6d);
        assert_eq!(k[20], ChannelKind::Joint);
        assert_eq!(k[40], ChannelKind::Base);
        assert_eq!(k[99], ChannelKind::Joint);
        assert_eq!(k.iter().filter(|c| **c == ChannelKind::Rot6d).count(), 12);
    }

    #[test]
    fn mask_ops_and_serde() {
        let m = mask_of(&[SlotUse::prefix(Slot::RightArm, 6), SlotUse::full(Slot::RightGripper)]);
        assert_eq!(m.count(), 7);
        assert!(m.get(27) && m.get(32) && !m.get(33) && m.get(19));
        assert_eq!(m.count_in(Slot::RightArm), 6);
        let json = serde_json::to_string(&m).expect("serialise");
        assert_eq!(json, "[19,27,28,29,30,31,32]");
        let back: Mask = serde_json::from_str(&json).expect("parse");
        assert_eq!(back, m);
        assert!(serde_json::from_str::<Mask>("[100]").is_err());
        assert_eq!(Mask::from_indices(&[5, 200]), Err(MaskError::OutOfRange(200)));
        let mut m2 = m;
        m2.set(500, true);
        assert_eq!(m2, m);
        assert!(m.is_subset_of(Mask::FULL));
    }
}
