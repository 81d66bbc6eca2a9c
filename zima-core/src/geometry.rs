//! Rotation and chunk-relative geometry on nalgebra (docs/design.md §1).
//!
//! - **rot6d** is the first two columns of the rotation matrix, stored column by column:
//!   `[r00, r10, r20, r01, r11, r21]`.
//! - **Back to SO(3)** by Gram–Schmidt: `b1 = a1/|a1|`, `b2 = (a2 − (b1·a2) b1)/|…|`,
//!   `b3 = b1 × b2`. This accepts any non-orthonormal network output; degenerate inputs (a zero
//!   first column, or a second column parallel to the first) fall back deterministically to the
//!   nearest axis choice instead of producing NaN. Non-finite inputs are an error.
//! - **Chunk-relative encoding** of an action chunk against the anchor state `(p0, R0, q0)` at the
//!   chunk's first frame: `Δp_h = R0⁻¹ (p_h − p0)`, `ΔR_h = R0⁻¹ R_h`, `Δq_h = q_h − q0`.
//!   [`decode_chunk_relative`] is its exact inverse (`p_h = p0 + R0 Δp_h`, `R_h = R0 ΔR_h`,
//!   `q_h = q0 + Δq_h`) and is what deployment uses to compose a predicted relative chunk with
//!   the *current* state.
//!
//! Which coordinates are relative: both end-effector poses (translation + rotation) and every
//! joint slot (left/right arm, torso, left/right hand). Grippers and the base/auxiliary channels
//! stay absolute: gripper openings are commands in [0, 1] and base channels are velocities.

use crate::slots::{ChannelKind, Slot, SLOT_DIM};
use crate::vectors::{ActionChunk, StateVec};
use nalgebra::{Matrix3, RealField, Rotation3, Vector3};

/// Errors of geometric conversions.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GeometryError {
    /// An input contained NaN or Inf.
    #[error("non-finite {what} input")]
    NonFinite {
        /// Which input.
        what: &'static str,
    },
    /// The anchor state lacks a slot the chunk uses.
    #[error("chunk uses slot {slot} but the anchor state does not have it valid")]
    AnchorMissing {
        /// The slot.
        slot: Slot,
    },
}

/// rot6d of a rotation: its first two columns, column by column.
///
/// ```
/// use nalgebra::Rotation3;
/// use zima_core::geometry::rot6d_from_rotation;
/// let r6 = rot6d_from_rotation(&Rotation3::<f64>::identity());
/// assert_eq!(r6, [1.0, 0.0, 0.0, 0.0, 1.0, 0.0]);
/// ```
pub fn rot6d_from_rotation<T: RealField + Copy>(r: &Rotation3<T>) -> [T; 6] {
    let m = r.matrix();
    [m[(0, 0)], m[(1, 0)], m[(2, 0)], m[(0, 1)], m[(1, 1)], m[(2, 1)]]
}

/// The rotation closest (in the Gram–Schmidt sense) to a possibly non-orthonormal rot6d.
///
/// Always returns a proper rotation (orthonormal, det = +1) for finite input.
pub fn rotation_from_rot6d<T: RealField + Copy>(r6: &[T; 6]) -> Result<Rotation3<T>, GeometryError> {
    if r6.iter().any(|v| !v.is_finite()) {
        return Err(GeometryError::NonFinite { what: "rot6d" });
    }
    let a1 = Vector3::new(r6[0], r6[1], r6[2]);
    let a2 = Vector3::new(r6[3], r6[4], r6[5]);
    let tiny = T::default_epsilon() * nalgebra::convert(1e3);
    let b1 = match a1.try_normalize(tiny) {
        Some(b) => b,
        // A zero first column carries no direction: use x.
        None => Vector3::x(),
    };
    let resid = a2 - b1 * b1.dot(&a2);
    let b2 = match resid.try_normalize(tiny) {
        Some(b) => b,
        // Second column parallel to (or zero like) the first: take the axis least aligned with b1
        // and orthogonalise it, so the result is still a proper rotation.
        None => {
            let ax = [Vector3::x(), Vector3::y(), Vector3::z()];
            let mut best = ax[0];
            let mut best_dot = T::max_value().unwrap_or_else(T::one);
            for a in ax {
                let d = b1.dot(&a).abs();
                if d < best_dot {
                    best_dot = d;
                    best = a;
                }
            }
            let r = best - b1 * b1.dot(&best);
            r.try_normalize(tiny).unwrap_or_else(Vector3::y)
        }
    };
    let b3 = b1.cross(&b2);
    Ok(Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[b1, b2, b3])))
}

/// Geodesic angle between two rotations (radians), with the arccos argument clamped so nearly
/// identical rotations give 0 rather than NaN.
pub fn rotation_angle_between<T: RealField + Copy>(a: &Rotation3<T>, b: &Rotation3<T>) -> T {
    let rel = a.inverse() * b;
    let two: T = nalgebra::convert(2.0);
    let c = (rel.matrix().trace() - T::one()) / two;
    let c = c.clamp(-T::one(), T::one());
    c.acos()
}

/// An end-effector pose: translation and rotation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose<T: RealField + Copy> {
    /// Translation (metres).
    pub p: Vector3<T>,
    /// Rotation.
    pub r: Rotation3<T>,
}

impl<T: RealField + Copy> Pose<T> {
    /// The pose's relative form with respect to `anchor`: `(R0⁻¹ (p − p0), R0⁻¹ R)`.
    pub fn relative_to(&self, anchor: &Pose<T>) -> Pose<T> {
        let inv = anchor.r.inverse();
        Pose { p: inv * (self.p - anchor.p), r: inv * self.r }
    }

    /// Composes a relative pose with `anchor`: `(p0 + R0 Δp, R0 ΔR)` — the inverse of
    /// [`Pose::relative_to`].
    pub fn compose_on(&self, anchor: &Pose<T>) -> Pose<T> {
        Pose { p: anchor.p + anchor.r * self.p, r: anchor.r * self.r }
    }

    /// Reads a pose from 9 slot values (`xyz` + rot6d), orthonormalising the rotation.
    pub fn from_slot_values(v: &[T]) -> Result<Pose<T>, GeometryError> {
        if v.len() < 9 {
            return Err(GeometryError::NonFinite { what: "pose slot (too short)" });
        }
        if v[..3].iter().any(|x| !x.is_finite()) {
            return Err(GeometryError::NonFinite { what: "position" });
        }
        let r6 = [v[3], v[4], v[5], v[6], v[7], v[8]];
        Ok(Pose { p: Vector3::new(v[0], v[1], v[2]), r: rotation_from_rot6d(&r6)? })
    }

    /// Writes the pose into 9 slot values.
    pub fn write_slot_values(&self, out: &mut [T]) {
        out[0] = self.p.x;
        out[1] = self.p.y;
        out[2] = self.p.z;
        out[3..9].copy_from_slice(&rot6d_from_rotation(&self.r));
    }
}

/// Slots whose coordinates are a pose (translation + rot6d).
pub const POSE_SLOTS: [Slot; 2] = [Slot::LeftEef, Slot::RightEef];
/// Slots whose coordinates are joints and are encoded as `q_h − q0`.
pub const JOINT_SLOTS: [Slot; 5] = [Slot::LeftArm, Slot::RightArm, Slot::Torso, Slot::LeftHand, Slot::RightHand];

fn pose_f64(values: &[f32]) -> Result<Pose<f64>, GeometryError> {
    let v: Vec<f64> = values.iter().map(|&x| x as f64).collect();
    Pose::from_slot_values(&v)
}

fn write_pose_f32(pose: &Pose<f64>, out: &mut [f32]) {
    let mut tmp = [0.0f64; 9];
    pose.write_slot_values(&mut tmp);
    for (o, t) in out.iter_mut().zip(tmp) {
        *o = t as f32;
    }
}

/// Which transformation a chunk-relative pass applies.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Direction {
    Encode,
    Decode,
}

fn chunk_relative(chunk: &ActionChunk, anchor: &StateVec, dir: Direction) -> Result<ActionChunk, GeometryError> {
    let mut out = chunk.clone();
    for slot in POSE_SLOTS {
        if !chunk.mask.has_slot(slot) {
            continue;
        }
        if anchor.mask.count_in(slot) < slot.len() {
            return Err(GeometryError::AnchorMissing { slot });
        }
        let a = pose_f64(anchor.slot(slot))?;
        for h in 0..chunk.horizon() {
            if !chunk.step_mask[h] {
                continue;
            }
            let x = pose_f64(&chunk.step(h)[slot.range()])?;
            let y = match dir {
                Direction::Encode => x.relative_to(&a),
                Direction::Decode => x.compose_on(&a),
            };
            write_pose_f32(&y, &mut out.step_mut(h)[slot.range()]);
        }
    }
    for slot in JOINT_SLOTS {
        for i in slot.range() {
            if !chunk.mask.get(i) {
                continue;
            }
            if !anchor.mask.get(i) {
                return Err(GeometryError::AnchorMissing { slot });
            }
            let q0 = anchor.values[i];
            for h in 0..chunk.horizon() {
                if !chunk.step_mask[h] {
                    continue;
                }
                let v = &mut out.values[h * SLOT_DIM + i];
                *v = match dir {
                    Direction::Encode => *v - q0,
                    Direction::Decode => *v + q0,
                };
            }
        }
    }
    Ok(out)
}

/// Encodes an absolute chunk relative to `anchor` (the state at the chunk's first frame).
///
/// Pose slots become `(R0⁻¹(p_h − p0), R0⁻¹R_h)`, joint slots `q_h − q0`; grippers and base
/// channels are copied. Padded steps (step mask false) are copied unchanged.
pub fn encode_chunk_relative(chunk: &ActionChunk, anchor: &StateVec) -> Result<ActionChunk, GeometryError> {
    chunk_relative(chunk, anchor, Direction::Encode)
}

/// Composes a relative chunk with the current state: the exact inverse of
/// [`encode_chunk_relative`].
pub fn decode_chunk_relative(relative: &ActionChunk, current: &StateVec) -> Result<ActionChunk, GeometryError> {
    chunk_relative(relative, current, Direction::Decode)
}

/// True for coordinates that the normaliser must leave unscaled (rot6d).
pub fn is_rot6d(index: usize) -> bool {
    Slot::of_index(index).map(|s| s.channel_kind(index - s.range().start) == ChannelKind::Rot6d).unwrap_or(false)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::slots::{mask_of, Mask, SlotUse};
    use nalgebra::Unit;
    use proptest::prelude::*;

    fn rot_strategy() -> impl Strategy<Value = Rotation3<f64>> {
        (prop::array::uniform3(-1.0f64..1.0), -std::f64::consts::PI..std::f64::consts::PI).prop_filter_map(
            "axis",
            |(a, ang)| {
                let v = Vector3::new(a[0], a[1], a[2]);
                (v.norm() > 1e-3).then(|| Rotation3::from_axis_angle(&Unit::new_normalize(v), ang))
            },
        )
    }

    fn assert_proper<T: RealField + Copy>(r: &Rotation3<T>, tol: T) {
        let m = r.matrix();
        let e = (m.transpose() * m - Matrix3::identity()).abs().max();
        assert!(e < tol, "not orthonormal: {e}");
        assert!((m.determinant() - T::one()).abs() < tol, "det != 1");
    }

    proptest! {
        #[test]
        fn rot6d_round_trip_f64(r in rot_strategy()) {
            let back = rotation_from_rot6d(&rot6d_from_rotation(&r)).expect("finite");
            let err = (back.matrix() - r.matrix()).abs().max();
            prop_assert!(err < 1e-6, "err {}", err);
        }

        #[test]
        fn rot6d_round_trip_f32(r in rot_strategy()) {
            let r32: Rotation3<f32> = nalgebra::convert(r);
            let back = rotation_from_rot6d(&rot6d_from_rotation(&r32)).expect("finite");
            let err = (back.matrix() - r32.matrix()).abs().max();
            prop_assert!(err < 1e-4, "err {}", err);
        }

        #[test]
        fn gram_schmidt_gives_proper_rotation(
            r in rot_strategy(),
            noise in prop::array::uniform6(-0.3f64..0.3),
            scale in 0.2f64..5.0,
        ) {
            let mut r6 = rot6d_from_rotation(&r);
            for (x, n) in r6.iter_mut().zip(noise) { *x = *x * scale + n; }
            let q = rotation_from_rot6d(&r6).expect("finite");
            assert_proper(&q, 1e-9);
            // First column keeps the direction of the (perturbed) first input column.
            let a1 = Vector3::new(r6[0], r6[1], r6[2]).normalize();
            prop_assert!((q.matrix().column(0) - a1).norm() < 1e-9);
        }

        #[test]
        fn pose_relative_round_trip(
            ra in rot_strategy(), rb in rot_strategy(),
            pa in prop::array::uniform3(-2.0f64..2.0), pb in prop::array::uniform3(-2.0f64..2.0),
        ) {
            let a = Pose { p: Vector3::from(pa), r: ra };
            let b = Pose { p: Vector3::from(pb), r: rb };
            let back = b.relative_to(&a).compose_on(&a);
            prop_assert!((back.p - b.p).norm() < 1e-12);
            prop_assert!(rotation_angle_between(&back.r, &b.r) < 1e-6);
        }

        #[test]
        fn chunk_relative_round_trip(
            rots in prop::collection::vec(rot_strategy(), 5),
            pos in prop::collection::vec(prop::array::uniform3(-1.0f64..1.0), 5),
            joints in prop::collection::vec(-3.0f32..3.0, 5 * 7 + 7),
            grip in prop::collection::vec(0.0f32..1.0, 5),
        ) {
            let mask = mask_of(&[
                SlotUse::full(Slot::LeftEef),
                SlotUse::full(Slot::LeftGripper),
                SlotUse::full(Slot::LeftArm),
            ]);
            let mut states = Vec::new();
            for k in 0..5 {
                let mut s = StateVec::zeros(mask);
                let pose = Pose { p: Vector3::from(pos[k]), r: rots[k] };
                let mut v = [0.0f64; 9];
                pose.write_slot_values(&mut v);
                for (o, x) in s.slot_mut(Slot::LeftEef).iter_mut().zip(v) { *o = x as f32; }
                s.values[9] = grip[k];
                s.slot_mut(Slot::LeftArm).copy_from_slice(&joints[k * 7..k * 7 + 7]);
                states.push(s);
            }
            let anchor = states[0].clone();
            let chunk = ActionChunk::from_states(&states[1..]).expect("chunk");
            let rel = encode_chunk_relative(&chunk, &anchor).expect("enc");
            // Gripper absolute, joints as deltas.
            prop_assert_eq!(rel.step(0)[9], chunk.step(0)[9]);
            prop_assert!((rel.step(1)[20] - (chunk.step(1)[20] - anchor.values[20])).abs() < 1e-6);
            let back = decode_chunk_relative(&rel, &anchor).expect("dec");
            for (x, y) in back.values.iter().zip(&chunk.values) {
                prop_assert!((x - y).abs() < 2e-5, "{} vs {}", x, y);
            }
        }
    }

    #[test]
    fn degenerate_rot6d_still_proper() {
        for r6 in [
            [0.0f64; 6],
            [1.0, 0.0, 0.0, 2.0, 0.0, 0.0],
            [0.0, 0.0, 1e-300, 0.0, 0.0, 1.0],
            [0.0, 0.0, 3.0, 0.0, 0.0, -1.0],
        ] {
            let r = rotation_from_rot6d(&r6).expect("finite");
            assert_proper(&r, 1e-12);
        }
        assert!(rotation_from_rot6d(&[f64::NAN, 0.0, 0.0, 0.0, 1.0, 0.0]).is_err());
        assert!(rotation_from_rot6d(&[f32::INFINITY, 0.0, 0.0, 0.0, 1.0, 0.0]).is_err());
    }

    #[test]
    fn anchor_must_have_the_slots() {
        let chunk = ActionChunk::zeros(3, Mask::from_slot(Slot::RightEef));
        let anchor = StateVec::zeros(Mask::from_slot(Slot::LeftEef));
        assert_eq!(encode_chunk_relative(&chunk, &anchor), Err(GeometryError::AnchorMissing { slot: Slot::RightEef }));
        assert!(is_rot6d(5) && !is_rot6d(2) && is_rot6d(18) && !is_rot6d(19) && !is_rot6d(100));
    }

    #[test]
    fn angle_between_identical_is_zero() {
        let r = Rotation3::<f32>::from_euler_angles(0.3, -0.2, 1.1);
        assert_eq!(rotation_angle_between(&r, &r), 0.0);
    }
}
