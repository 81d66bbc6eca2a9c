//! The shared conformance suite every [`Embodiment`] runs (built-ins and plugin crates alike).
//!
//! [`run_suite`] checks, for `cases` random native states drawn with a seeded generator:
//! 1. **Layout**: `mask() == mask_of(slot_uses())`, non-empty; `state_names`, `action_spec`
//!    and `limits().dims` agree in length; encoded states carry exactly the mask and are zero
//!    outside it and finite inside.
//! 2. **State round trip** native → 100-D → native within `1e-4 + 1e-6·|x|` (the unified vector
//!    is f32).
//! 3. **Action round trip** native → 100-D → native for a 24-step chunk (built by decoding a
//!    smooth unified trajectory, so every action kind gets valid values), within `2e-4` (EEF
//!    and velocity dims accumulate f32 rounding); the encoded chunk honours the mask.
//! 4. **Chunk-relative round trip** (docs/design.md §1): `decode_actions_relative(encode_actions_relative(a))`
//!    ≈ `a` within `2e-4`.
//! 5. **Limits** present for every action dimension (same order, finite, `lower ≤ upper`,
//!    positive velocity and acceleration), a workspace box for every kinematic chain.
//! 6. **Kinematics** (when present): chain joints index the state; the Jacobian matches central
//!    finite differences of FK (h = 1e-6) within 1e-5.
//! 7. **Bad input** (wrong length, NaN) is an error, not a panic.
//!
//! [`check_urdf_mapping`] adds the descriptor-level checks of a [`UrdfEmbodiment`]: mask counts
//! equal the mapped joints per slot, every active slot has a stated reason.

use crate::kinematics::SplitMix;
use crate::urdf_embodiment::UrdfEmbodiment;
use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use zima_core::embodiment::{ActionKind, Embodiment, NativeChunk};
use zima_core::geometry::rotation_angle_between;
use zima_core::slots::{mask_of, Slot, SLOT_DIM};
use zima_core::vectors::{ActionChunk, StateVec};

/// What the suite measured.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SuiteReport {
    /// Cases run.
    pub cases: usize,
    /// Worst state round-trip error.
    pub state_error: f64,
    /// Worst action round-trip error.
    pub action_error: f64,
    /// Worst chunk-relative round-trip error.
    pub relative_error: f64,
    /// Worst Jacobian vs finite-difference error.
    pub jacobian_error: f64,
}

/// A failed conformance check: the embodiment, the check and what was seen.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("conformance of '{embodiment}' failed [{check}]: {message}")]
pub struct ConformanceError {
    /// Embodiment name.
    pub embodiment: String,
    /// Which check.
    pub check: &'static str,
    /// Details.
    pub message: String,
}

/// Horizon of the chunks the suite builds.
pub const SUITE_HORIZON: usize = 24;

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol + 1e-6 * a.abs().max(b.abs())
}

/// Runs the suite with 8 cases.
pub fn run_suite(e: &dyn Embodiment, seed: u64) -> Result<SuiteReport, ConformanceError> {
    run_suite_cases(e, seed, 8)
}

/// Runs the suite with `cases` random states.
pub fn run_suite_cases(e: &dyn Embodiment, seed: u64, cases: usize) -> Result<SuiteReport, ConformanceError> {
    let name = e.name().to_string();
    let fail = |check: &'static str, message: String| ConformanceError { embodiment: name.clone(), check, message };
    let mut rep = SuiteReport { cases, ..Default::default() };
    // 1. layout
    let mask = e.mask();
    if mask != mask_of(&e.slot_uses()) {
        return Err(fail(
            "mask",
            format!("mask() {mask:?} differs from mask_of(slot_uses()) {:?}", mask_of(&e.slot_uses())),
        ));
    }
    if mask.count() == 0 {
        return Err(fail("mask", "no active coordinate".into()));
    }
    let names = e.state_names();
    let spec = e.action_spec();
    let limits = e.limits();
    if names.is_empty() || spec.is_empty() {
        return Err(fail("layout", format!("{} state names, {} action dims", names.len(), spec.len())));
    }
    if !(e.control_rate_hz() > 0.0 && e.control_rate_hz().is_finite()) {
        return Err(fail("layout", format!("control rate {}", e.control_rate_hz())));
    }
    check_limits(e, &fail)?;
    // State limits by name (to sample inside joint ranges).
    let range_of = |s: &str| -> (f64, f64) {
        limits
            .dims
            .iter()
            .zip(&spec.dims)
            .find(|(l, k)| l.name == s && matches!(k, ActionKind::JointPosition { .. }))
            .map(|(l, _)| (l.lower.max(-std::f64::consts::PI), l.upper.min(std::f64::consts::PI)))
            .unwrap_or((-0.5, 0.5))
    };
    let ranges: Vec<(f64, f64)> = names.iter().map(|n| range_of(n)).collect();
    let mut rng = SplitMix(seed);
    let sample = |rng: &mut SplitMix| -> Vec<f64> {
        ranges
            .iter()
            .map(|&(lo, hi)| if lo < hi { rng.range(lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo)) } else { lo })
            .collect()
    };
    // 7. bad input
    if e.encode_state(&vec![0.0; names.len() + 1]).is_ok() {
        return Err(fail("bad input", "encode_state accepted a state of the wrong length".into()));
    }
    let mut nan = sample(&mut rng);
    nan[0] = f64::NAN;
    if e.encode_state(&nan).is_ok() {
        return Err(fail("bad input", "encode_state accepted NaN".into()));
    }
    for case in 0..cases {
        let s = sample(&mut rng);
        check_state_round_trip(e, &s, case, &mut rep, &fail)?;
        // 3. actions: a smooth trajectory of states around s, as a unified chunk, decoded.
        let mut states = Vec::with_capacity(SUITE_HORIZON);
        let dir: Vec<f64> = ranges.iter().map(|&(lo, hi)| rng.range(-1.0, 1.0) * 0.004 * (hi - lo).max(0.1)).collect();
        for h in 0..SUITE_HORIZON {
            let sh: Vec<f64> = s
                .iter()
                .zip(&dir)
                .zip(&ranges)
                .map(|((x, d), &(lo, hi))| (x + d * (h + 1) as f64).clamp(lo.min(hi), hi.max(lo)))
                .collect();
            states.push(e.encode_state(&sh).map_err(|er| fail("actions", er.to_string()))?);
        }
        let unified = ActionChunk::from_states(&states).map_err(|er| fail("actions", er.to_string()))?;
        let native = e.decode_actions(&unified, &s).map_err(|er| fail("actions", er.to_string()))?;
        if native.dim != spec.len() || native.horizon() != SUITE_HORIZON {
            return Err(fail(
                "actions",
                format!(
                    "decoded chunk is {}×{}, expected {}×{}",
                    native.horizon(),
                    native.dim,
                    SUITE_HORIZON,
                    spec.len()
                ),
            ));
        }
        let enc = e.encode_actions(&native, &s).map_err(|er| fail("actions", er.to_string()))?;
        if enc.mask != mask || enc.horizon() != SUITE_HORIZON {
            return Err(fail("actions", "encoded chunk mask/horizon differs".into()));
        }
        check_chunk_masked(&enc).map_err(|m| fail("actions", m))?;
        let native2 = e.decode_actions(&enc, &s).map_err(|er| fail("actions", er.to_string()))?;
        rep.action_error = rep.action_error.max(
            compare(&native, &native2, &spec.dims)
                .map_err(|m| fail("action round trip", format!("case {case}: {m}")))?,
        );
        // 4. chunk-relative
        let rel = e.encode_actions_relative(&native, &s).map_err(|er| fail("relative", er.to_string()))?;
        check_chunk_masked(&rel).map_err(|m| fail("relative", m))?;
        let native3 = e.decode_actions_relative(&rel, &s).map_err(|er| fail("relative", er.to_string()))?;
        rep.relative_error = rep.relative_error.max(
            compare(&native, &native3, &spec.dims)
                .map_err(|m| fail("chunk-relative round trip", format!("case {case}: {m}")))?,
        );
        check_jacobians(e, &s, names.len(), &mut rep, &fail)?;
    }
    Ok(rep)
}

/// Check 5: one finite, ordered limit per action dim, named after the joint or gripper the dim
/// commands, and a workspace box for every kinematic chain.
fn check_limits(
    e: &dyn Embodiment,
    fail: &dyn Fn(&'static str, String) -> ConformanceError,
) -> Result<(), ConformanceError> {
    let spec = e.action_spec();
    let limits = e.limits();
    if limits.dims.len() != spec.len() {
        return Err(fail("limits", format!("{} limit entries for {} action dims", limits.dims.len(), spec.len())));
    }
    for (i, (l, k)) in limits.dims.iter().zip(&spec.dims).enumerate() {
        let ok = [l.lower, l.upper, l.velocity, l.acceleration].iter().all(|x| x.is_finite())
            && l.lower <= l.upper
            && l.velocity > 0.0
            && l.acceleration > 0.0;
        if !ok {
            return Err(fail("limits", format!("action dim {i} ({k:?}): bad limit {l:?}")));
        }
        let expected = match k {
            ActionKind::JointPosition { joint } | ActionKind::JointVelocity { joint } => Some(joint.clone()),
            ActionKind::Gripper { gripper } => Some(gripper.clone()),
            _ => None,
        };
        if let Some(n) = expected {
            if l.name != n {
                return Err(fail(
                    "limits",
                    format!("action dim {i}: limit named '{}' but the dim commands '{n}'", l.name),
                ));
            }
        }
    }
    if let Some(k) = e.kinematics() {
        for c in k.chains() {
            if !limits.workspace.iter().any(|(n, _)| *n == c) {
                return Err(fail("limits", format!("no workspace box for chain '{c}'")));
            }
        }
    }
    Ok(())
}

/// Check 6 at state `s`: every chain's joints exist and its analytic Jacobian matches central
/// finite differences of its forward kinematics (the largest error goes into `rep`).
fn check_jacobians(
    e: &dyn Embodiment,
    s: &[f64],
    state_len: usize,
    rep: &mut SuiteReport,
    fail: &dyn Fn(&'static str, String) -> ConformanceError,
) -> Result<(), ConformanceError> {
    if let Some(k) = e.kinematics() {
        for c in k.chains() {
            let joints = k.chain_joints(&c).ok_or_else(|| fail("kinematics", format!("chain '{c}' has no joints")))?;
            if joints.iter().any(|&j| j >= state_len) {
                return Err(fail("kinematics", format!("chain '{c}' joint index out of range")));
            }
            let jac = k.jacobian(&c, s).map_err(|er| fail("kinematics", er.to_string()))?;
            let n = joints.len();
            if jac.len() != 6 * n {
                return Err(fail("kinematics", format!("Jacobian has {} values, expected {}", jac.len(), 6 * n)));
            }
            let h = 1e-6;
            for (col, &j) in joints.iter().enumerate() {
                let mut qp = s.to_vec();
                let mut qm = s.to_vec();
                qp[j] += h;
                qm[j] -= h;
                let (pp, pm) = (
                    k.fk(&c, &qp).map_err(|er| fail("kinematics", er.to_string()))?,
                    k.fk(&c, &qm).map_err(|er| fail("kinematics", er.to_string()))?,
                );
                let lin = (pp.p - pm.p) / (2.0 * h);
                // Small-angle log of the relative rotation: vee((R − Rᵀ)/2), accurate to
                // O(θ³); acos-based axis-angle loses digits at θ ≈ 1e-6.
                let rel = (pp.r * pm.r.inverse()).into_inner();
                let ang = nalgebra::Vector3::new(
                    rel[(2, 1)] - rel[(1, 2)],
                    rel[(0, 2)] - rel[(2, 0)],
                    rel[(1, 0)] - rel[(0, 1)],
                ) / (4.0 * h);
                for r in 0..3 {
                    let el = (jac[r * n + col] - lin[r]).abs();
                    let ea = (jac[(r + 3) * n + col] - ang[r]).abs();
                    rep.jacobian_error = rep.jacobian_error.max(el.max(ea));
                    if el.max(ea) > 1e-5 {
                        return Err(fail(
                            "jacobian",
                            format!(
                                "chain '{c}' column {col} row {r}: analytic vs finite difference differ by {:.2e}",
                                el.max(ea)
                            ),
                        ));
                    }
                }
            }
        }
    }
    Ok(())
}

/// Checks 1 and 2 at state `s`: the unified state has the embodiment's mask, zeros outside it,
/// finite values inside, and decodes back to `s` (the largest error goes into `rep`).
fn check_state_round_trip(
    e: &dyn Embodiment,
    s: &[f64],
    case: usize,
    rep: &mut SuiteReport,
    fail: &dyn Fn(&'static str, String) -> ConformanceError,
) -> Result<(), ConformanceError> {
    let (mask, names) = (e.mask(), e.state_names());
    let u = e.encode_state(s).map_err(|er| fail("state", er.to_string()))?;
    if u.mask != mask {
        return Err(fail("state", "encoded state mask differs from mask()".into()));
    }
    for i in 0..SLOT_DIM {
        if !mask.get(i) && u.values[i] != 0.0 {
            return Err(fail("state", format!("masked coordinate {i} is {}", u.values[i])));
        }
        if mask.get(i) && !u.values[i].is_finite() {
            return Err(fail("state", format!("coordinate {i} is not finite")));
        }
    }
    let back = e.decode_state(&u).map_err(|er| fail("state", er.to_string()))?;
    if back.len() != s.len() {
        return Err(fail("state", format!("decoded {} values, expected {}", back.len(), s.len())));
    }
    for (i, (a, b)) in s.iter().zip(&back).enumerate() {
        rep.state_error = rep.state_error.max((a - b).abs());
        if !close(*a, *b, 1e-4) {
            return Err(fail("state round trip", format!("case {case}: '{}' {a} → {b}", names[i])));
        }
    }
    Ok(())
}

fn check_chunk_masked(c: &ActionChunk) -> Result<(), String> {
    for h in 0..c.horizon() {
        for (i, v) in c.step(h).iter().enumerate() {
            if !c.mask.get(i) && *v != 0.0 {
                return Err(format!("step {h}: masked coordinate {i} is {v}"));
            }
            if c.mask.get(i) && !v.is_finite() {
                return Err(format!("step {h}: coordinate {i} is not finite"));
            }
        }
    }
    Ok(())
}

/// Compares two native chunks; EEF dims are compared as poses (a rot6d sign-free check).
fn compare(a: &NativeChunk, b: &NativeChunk, dims: &[ActionKind]) -> Result<f64, String> {
    if a.dim != b.dim || a.values.len() != b.values.len() {
        return Err(format!("shapes differ: {}×{} vs {}×{}", a.horizon(), a.dim, b.horizon(), b.dim));
    }
    let mut worst: f64 = 0.0;
    for h in 0..a.horizon() {
        let (x, y) = (a.step(h), b.step(h));
        let mut k = 0;
        while k < dims.len() {
            if let ActionKind::EefPose { coordinate: 0, .. } = dims[k] {
                if k + 9 <= dims.len() {
                    let (pa, pb) = (pose9(&x[k..k + 9])?, pose9(&y[k..k + 9])?);
                    let ep = (pa.translation.vector - pb.translation.vector).norm();
                    let er =
                        rotation_angle_between(&pa.rotation.to_rotation_matrix(), &pb.rotation.to_rotation_matrix());
                    worst = worst.max(ep).max(er);
                    if ep > 2e-4 || er > 2e-4 {
                        return Err(format!("step {h}: EEF dims {k}..{}: {ep:.2e} m, {er:.2e} rad", k + 9));
                    }
                    k += 9;
                    continue;
                }
            }
            worst = worst.max((x[k] - y[k]).abs());
            if !close(x[k], y[k], 2e-4) {
                return Err(format!("step {h}, dim {k} ({:?}): {} vs {}", dims[k], x[k], y[k]));
            }
            k += 1;
        }
    }
    Ok(worst)
}

fn pose9(v: &[f64]) -> Result<Isometry3<f64>, String> {
    let p = zima_core::geometry::Pose::from_slot_values(v).map_err(|e| e.to_string())?;
    Ok(Isometry3::from_parts(Translation3::from(p.p), UnitQuaternion::from_rotation_matrix(&p.r)))
}

/// Descriptor-level checks of a URDF embodiment: the mask matches the mapped joints per slot
/// and every active slot has a reason.
pub fn check_urdf_mapping(e: &UrdfEmbodiment) -> Result<(), ConformanceError> {
    let m = e.mapping();
    let fail = |message: String| ConformanceError { embodiment: e.name().into(), check: "mapping", message };
    let mask = e.mask();
    for a in &m.arms {
        if mask.count_in(a.side.arm()) != a.joints.len() || mask.count_in(a.side.eef()) != 9 {
            return Err(fail(format!(
                "{}: mask has {} joints, mapping {}",
                a.side.arm(),
                mask.count_in(a.side.arm()),
                a.joints.len()
            )));
        }
    }
    for g in &m.grippers {
        if mask.count_in(g.side.gripper()) != 1 {
            return Err(fail(format!("{} not in the mask", g.side.gripper())));
        }
    }
    for h in &m.hands {
        if mask.count_in(h.side.hand()) != h.joints.len() {
            return Err(fail(format!(
                "{}: mask {} vs {} joints",
                h.side.hand(),
                mask.count_in(h.side.hand()),
                h.joints.len()
            )));
        }
    }
    if mask.count_in(Slot::Torso) != m.torso.len() {
        return Err(fail("torso count differs".into()));
    }
    let state_count: usize = e.state_names().len();
    let mapped = m.arms.iter().map(|a| a.joints.len()).sum::<usize>()
        + m.grippers.len()
        + m.hands.iter().map(|h| h.joints.len()).sum::<usize>()
        + m.torso.len()
        + mask.count_in(Slot::Base);
    if state_count != mapped {
        return Err(fail(format!("{state_count} state entries but {mapped} mapped joints/channels")));
    }
    for s in Slot::ALL {
        if mask.has_slot(s) && !m.reasons.iter().any(|(n, _)| n == s.name()) {
            return Err(fail(format!("slot {s} is active but the mapping gives no reason")));
        }
    }
    // Every active coordinate is finite for a zero state.
    let st: StateVec = e.encode_state(&vec![0.0; state_count]).map_err(|er| fail(er.to_string()))?;
    st.check_finite().map_err(|er| fail(er.to_string()))?;
    Ok(())
}
