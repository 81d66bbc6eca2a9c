//! Chain kinematics on nalgebra: forward kinematics, the geometric Jacobian and damped
//! least-squares IK.
//!
//! A [`Chain`] is compiled once from a [`RobotDescriptor`] path (base link → tip link): fixed
//! joints are collapsed into the next movable joint's fixed transform, so the hot path is one
//! isometry product and one axis-angle rotation per movable joint, with no allocation
//! ([`Chain::fk_jacobian_into`]).
//!
//! # Variables
//! A chain's *variables* are the distinct independent movable joints on its path (mimic joints
//! on the path contribute `multiplier ·` their target's column and are not variables).
//! [`Chain::vars`] gives each variable's movable-joint index in the descriptor.
//!
//! # Jacobian
//! Geometric, in the chain base frame, `6 × n` row-major with linear rows first:
//! revolute column `[z × (p_tip − p_j); z]`, prismatic `[z; 0]`, where `z` is the joint axis
//! and `p_j` the joint origin in the base frame.
//!
//! # Tolerances
//! - FK is exact up to f64 rounding (≈1e-15 per joint); against pybullet's float32 reference
//!   the tests hold 1e-5 m / 1e-5 rad.
//! - The Jacobian matches central finite differences of FK (h = 1e-6) within 1e-6.
//! - IK ([`Chain::ik`]) stops when the position error is < [`IkOptions::position_tolerance`]
//!   (default 1e-6 m) and the rotation error < [`IkOptions::rotation_tolerance`]
//!   (default 1e-6 rad); it fails (typed error with the residual) after
//!   [`IkOptions::max_iterations`] (default 200) per attempt and [`IkOptions::restarts`]
//!   (default 8) restarts from deterministic pseudo-random seeds inside the joint limits.

use crate::descriptor::{JointKind, RobotDescriptor};
use crate::error::EmbodimentsError;
use nalgebra::{Isometry3, Matrix6, Translation3, Unit, UnitQuaternion, Vector3, Vector6};

/// Longest supported chain (movable joints on the path).
pub const MAX_CHAIN: usize = 32;

/// One movable joint of a compiled chain.
#[derive(Debug, Clone, PartialEq)]
struct Link {
    /// Fixed transform from the previous movable joint's moved frame to this joint's frame.
    pre: Isometry3<f64>,
    axis: Unit<Vector3<f64>>,
    prismatic: bool,
    /// Variable index.
    var: usize,
    multiplier: f64,
    offset: f64,
}

/// A compiled kinematic chain from a base link to a tip link.
#[derive(Debug, Clone, PartialEq)]
pub struct Chain {
    /// Chain name.
    pub name: String,
    /// Base link name.
    pub base_link: String,
    /// Tip link name.
    pub tip_link: String,
    links: Vec<Link>,
    /// Fixed transform from the last movable joint's moved frame to the tip.
    tip: Isometry3<f64>,
    vars: Vec<usize>,
    lower: Vec<f64>,
    upper: Vec<f64>,
}

/// IK options; see the module docs for the defaults.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkOptions {
    /// Position tolerance (m).
    pub position_tolerance: f64,
    /// Rotation tolerance (rad).
    pub rotation_tolerance: f64,
    /// Iterations per attempt.
    pub max_iterations: usize,
    /// Restarts from other seeds after a failed attempt.
    pub restarts: usize,
    /// Initial damping λ (Levenberg–Marquardt style: raised on a rejected step, lowered on an
    /// accepted one).
    pub damping: f64,
    /// Largest joint step per iteration (rad or m, max-norm).
    pub max_step: f64,
}

impl Default for IkOptions {
    fn default() -> Self {
        IkOptions {
            position_tolerance: 1e-6,
            rotation_tolerance: 1e-6,
            max_iterations: 200,
            restarts: 8,
            damping: 1e-2,
            max_step: 0.5,
        }
    }
}

/// A deterministic SplitMix64 generator (IK restarts, tests, fuzzing; no `rand` dependency).
#[derive(Debug, Clone)]
pub struct SplitMix(pub u64);

impl SplitMix {
    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }
}

/// Rotation error vector `log(R_target · Rᵀ)` (axis · angle, base frame).
pub fn rotation_error(target: &UnitQuaternion<f64>, current: &UnitQuaternion<f64>) -> Vector3<f64> {
    (target * current.inverse()).scaled_axis()
}

impl Chain {
    /// Compiles the chain `base_link → tip_link` of `desc`.
    pub fn new(desc: &RobotDescriptor, name: &str, base_link: &str, tip_link: &str) -> Result<Chain, EmbodimentsError> {
        let bad = |message: String| EmbodimentsError::BadChain { chain: name.into(), message };
        let b = desc.link(base_link).ok_or_else(|| bad(format!("unknown base link '{base_link}'")))?;
        let t = desc.link(tip_link).ok_or_else(|| bad(format!("unknown tip link '{tip_link}'")))?;
        let path = desc.path(b, t).ok_or_else(|| bad(format!("tip '{tip_link}' is not below base '{base_link}'")))?;
        let mut links = Vec::new();
        let mut vars: Vec<usize> = Vec::new();
        let mut pre = Isometry3::identity();
        for &ji in &path {
            let j = &desc.joints[ji];
            pre *= j.origin;
            if j.kind == JointKind::Fixed {
                continue;
            }
            let (src, multiplier, offset) = match j.mimic {
                Some(m) => (m.joint, m.multiplier, m.offset),
                None => (ji, 1.0, 0.0),
            };
            let mi = desc.joints[src]
                .movable_index
                .ok_or_else(|| bad(format!("joint '{}' has no coordinate", desc.joints[src].name)))?;
            let var = match vars.iter().position(|&v| v == mi) {
                Some(v) => v,
                None => {
                    vars.push(mi);
                    vars.len() - 1
                }
            };
            links.push(Link { pre, axis: j.axis, prismatic: j.kind == JointKind::Prismatic, var, multiplier, offset });
            pre = Isometry3::identity();
        }
        if links.len() > MAX_CHAIN {
            return Err(bad(format!("{} movable joints; at most {MAX_CHAIN} are supported", links.len())));
        }
        let lower = vars.iter().map(|&m| desc.joints[desc.movable[m]].limits.lower).collect();
        let upper = vars.iter().map(|&m| desc.joints[desc.movable[m]].limits.upper).collect();
        Ok(Chain {
            name: name.into(),
            base_link: base_link.into(),
            tip_link: tip_link.into(),
            links,
            tip: pre,
            vars,
            lower,
            upper,
        })
    }

    /// Movable-joint indices (in the descriptor) of the chain's variables.
    pub fn vars(&self) -> &[usize] {
        &self.vars
    }

    /// Number of variables.
    pub fn dof(&self) -> usize {
        self.vars.len()
    }

    /// Lower/upper limits of the variables.
    pub fn limits(&self) -> (&[f64], &[f64]) {
        (&self.lower, &self.upper)
    }

    #[inline]
    fn motion(l: &Link, qv: f64) -> Isometry3<f64> {
        let q = l.multiplier * qv + l.offset;
        if l.prismatic {
            Isometry3::from_parts(Translation3::from(l.axis.into_inner() * q), UnitQuaternion::identity())
        } else {
            Isometry3::from_parts(Translation3::identity(), UnitQuaternion::from_axis_angle(&l.axis, q))
        }
    }

    fn check(&self, q: &[f64]) -> Result<(), EmbodimentsError> {
        if q.len() != self.dof() {
            return Err(EmbodimentsError::Length { what: "chain variables", expected: self.dof(), got: q.len() });
        }
        Ok(())
    }

    /// Tip pose in the base frame for chain variables `q` (length [`Self::dof`]).
    pub fn fk(&self, q: &[f64]) -> Result<Isometry3<f64>, EmbodimentsError> {
        self.check(q)?;
        Ok(self.fk_unchecked(q))
    }

    /// [`Self::fk`] without the length check (panics on a short `q`; for hot loops).
    #[inline]
    pub fn fk_unchecked(&self, q: &[f64]) -> Isometry3<f64> {
        let mut t = Isometry3::identity();
        for l in &self.links {
            t = t * l.pre * Self::motion(l, q[l.var]);
        }
        t * self.tip
    }

    /// Tip pose and the `6 × dof` geometric Jacobian (row-major, written into `jac`, which must
    /// hold `6 · dof` values). No allocation.
    pub fn fk_jacobian_into(&self, q: &[f64], jac: &mut [f64]) -> Result<Isometry3<f64>, EmbodimentsError> {
        self.check(q)?;
        let n = self.dof();
        if jac.len() != 6 * n {
            return Err(EmbodimentsError::Length { what: "Jacobian buffer", expected: 6 * n, got: jac.len() });
        }
        let mut axes = [Vector3::zeros(); MAX_CHAIN];
        let mut origins = [Vector3::zeros(); MAX_CHAIN];
        let mut t = Isometry3::identity();
        for (i, l) in self.links.iter().enumerate() {
            t *= l.pre;
            axes[i] = t.rotation * l.axis.into_inner();
            origins[i] = t.translation.vector;
            t *= Self::motion(l, q[l.var]);
        }
        let tip = t * self.tip;
        let p = tip.translation.vector;
        jac.iter_mut().for_each(|x| *x = 0.0);
        for (i, l) in self.links.iter().enumerate() {
            let z = axes[i];
            let (lin, ang) = if l.prismatic { (z, Vector3::zeros()) } else { (z.cross(&(p - origins[i])), z) };
            let c = l.var;
            for r in 0..3 {
                jac[r * n + c] += l.multiplier * lin[r];
                jac[(r + 3) * n + c] += l.multiplier * ang[r];
            }
        }
        Ok(tip)
    }

    /// The `6 × dof` geometric Jacobian, row-major.
    pub fn jacobian(&self, q: &[f64]) -> Result<Vec<f64>, EmbodimentsError> {
        let mut j = vec![0.0; 6 * self.dof()];
        self.fk_jacobian_into(q, &mut j)?;
        Ok(j)
    }

    fn clamp(&self, q: &mut [f64]) {
        for (i, x) in q.iter_mut().enumerate() {
            *x = x.clamp(self.lower[i], self.upper[i]);
        }
    }

    /// Damped least-squares IK: variables that put the tip at `target`, starting from `seed`.
    /// `free[i] = false` holds variable `i` at its seed value (e.g. a torso joint on an arm
    /// chain). Iterates `Δq = Jᵀ (J Jᵀ + λ² I)⁻¹ e` (6 × 6 Cholesky solve) with
    /// Levenberg–Marquardt damping and joint-limit clamping; restarts from deterministic seeds.
    pub fn ik(
        &self,
        target: &Isometry3<f64>,
        seed: &[f64],
        free: Option<&[bool]>,
        opts: &IkOptions,
    ) -> Result<Vec<f64>, EmbodimentsError> {
        let n = self.dof();
        let free = &self.ik_free(seed, free)?;
        let mut rng = SplitMix(0x5EED ^ n as u64);
        let mut best: (f64, f64, Vec<f64>) = (f64::INFINITY, f64::INFINITY, seed.to_vec());
        let mut iterations = 0;
        for attempt in 0..=opts.restarts {
            let mut q = seed.to_vec();
            if attempt > 0 {
                for i in 0..n {
                    if free[i] {
                        let (lo, hi) =
                            (self.lower[i].max(-std::f64::consts::PI), self.upper[i].min(std::f64::consts::PI));
                        q[i] = if lo < hi { rng.range(lo, hi) } else { lo };
                    }
                }
            }
            self.clamp(&mut q);
            let (ep, er, qs, it) = self.ik_attempt(target, q, free, opts);
            iterations += it;
            if ep < opts.position_tolerance && er < opts.rotation_tolerance {
                return Ok(qs);
            }
            if ep + er < best.0 + best.1 {
                best = (ep, er, qs);
            }
        }
        Err(EmbodimentsError::IkFailed {
            chain: self.name.clone(),
            position_error: best.0,
            rotation_error: best.1,
            iterations,
        })
    }

    /// Like [`Self::ik`] (restarts included), but when every attempt fails it returns the seeded
    /// attempt's end point with its errors ([`Self::ik_near`]) instead of an error.
    pub fn ik_best_effort(
        &self,
        target: &Isometry3<f64>,
        seed: &[f64],
        free: Option<&[bool]>,
        opts: &IkOptions,
    ) -> Result<(Vec<f64>, f64, f64), EmbodimentsError> {
        match self.ik(target, seed, free, opts) {
            Ok(q) => {
                let t = self.fk(&q)?;
                let (ep, er) = pose_error(target, &t);
                Ok((q, ep, er))
            }
            // the first attempt's end point (cheap and deterministic)
            Err(EmbodimentsError::IkFailed { .. }) => self.ik_near(target, seed, free, opts),
            Err(e) => Err(e),
        }
    }

    /// One damped least-squares descent from `seed`, no restarts: the end point and its
    /// position/rotation errors, converged or not. For following a trajectory (decoding a chunk
    /// of predicted poses step by step): a restart from another seed can land on another branch
    /// of a redundant arm's solutions, a jump of several radians between consecutive steps,
    /// where this stays next to the seed and, for a pose out of reach, stops at the closest
    /// point the descent finds.
    pub fn ik_near(
        &self,
        target: &Isometry3<f64>,
        seed: &[f64],
        free: Option<&[bool]>,
        opts: &IkOptions,
    ) -> Result<(Vec<f64>, f64, f64), EmbodimentsError> {
        let free = self.ik_free(seed, free)?;
        let mut q = seed.to_vec();
        self.clamp(&mut q);
        let (ep, er, q, _) = self.ik_attempt(target, q, &free, opts);
        Ok((q, ep, er))
    }

    /// Checks an IK seed and returns the free mask (`None`: every variable free).
    fn ik_free(&self, seed: &[f64], free: Option<&[bool]>) -> Result<Vec<bool>, EmbodimentsError> {
        self.check(seed)?;
        let n = self.dof();
        let free = free.map_or_else(|| vec![true; n], <[bool]>::to_vec);
        if free.len() != n {
            return Err(EmbodimentsError::Length { what: "IK free mask", expected: n, got: free.len() });
        }
        Ok(free)
    }

    fn ik_attempt(
        &self,
        target: &Isometry3<f64>,
        mut q: Vec<f64>,
        free: &[bool],
        opts: &IkOptions,
    ) -> (f64, f64, Vec<f64>, usize) {
        let n = self.dof();
        let mut jac = vec![0.0; 6 * n];
        let mut lambda = opts.damping;
        let err_of = |t: &Isometry3<f64>| -> Vector6<f64> {
            let ep = target.translation.vector - t.translation.vector;
            let er = rotation_error(&target.rotation, &t.rotation);
            Vector6::new(ep.x, ep.y, ep.z, er.x, er.y, er.z)
        };
        let Ok(mut t) = self.fk_jacobian_into(&q, &mut jac) else { return (f64::INFINITY, f64::INFINITY, q, 0) };
        let mut e = err_of(&t);
        let mut cost = e.norm_squared();
        let mut qn = q.clone();
        for it in 0..opts.max_iterations {
            let ep = e.fixed_rows::<3>(0).norm();
            let er = e.fixed_rows::<3>(3).norm();
            if ep < opts.position_tolerance && er < opts.rotation_tolerance {
                return (ep, er, q, it);
            }
            // A = J Jᵀ + λ² I over the free columns.
            let mut a = Matrix6::<f64>::zeros();
            for r in 0..6 {
                for c in 0..6 {
                    let mut s = 0.0;
                    for k in 0..n {
                        if free[k] {
                            s += jac[r * n + k] * jac[c * n + k];
                        }
                    }
                    a[(r, c)] = s;
                }
            }
            let mut accepted = false;
            for _ in 0..12 {
                let mut ad = a;
                for d in 0..6 {
                    ad[(d, d)] += lambda * lambda;
                }
                let Some(ch) = ad.cholesky() else {
                    lambda *= 10.0;
                    continue;
                };
                let y = ch.solve(&e);
                // Δq = Jᵀ y, limited in max-norm.
                let mut dq = [0.0; MAX_CHAIN];
                let mut mx: f64 = 0.0;
                for k in 0..n {
                    if free[k] {
                        dq[k] = (0..6).map(|r| jac[r * n + k] * y[r]).sum();
                        mx = mx.max(dq[k].abs());
                    }
                }
                let scale = if mx > opts.max_step { opts.max_step / mx } else { 1.0 };
                for k in 0..n {
                    qn[k] = q[k] + scale * dq[k];
                }
                self.clamp(&mut qn);
                let tn = self.fk_unchecked(&qn);
                let en = err_of(&tn);
                let cn = en.norm_squared();
                if cn < cost {
                    q.copy_from_slice(&qn);
                    t = tn;
                    e = en;
                    cost = cn;
                    lambda = (lambda * 0.3).max(1e-9);
                    accepted = true;
                    break;
                }
                lambda *= 4.0;
            }
            if !accepted {
                let ep = e.fixed_rows::<3>(0).norm();
                let er = e.fixed_rows::<3>(3).norm();
                return (ep, er, q, it);
            }
            if self.fk_jacobian_into(&q, &mut jac).is_err() {
                break;
            }
            let _ = &t;
        }
        let ep = e.fixed_rows::<3>(0).norm();
        let er = e.fixed_rows::<3>(3).norm();
        (ep, er, q, opts.max_iterations)
    }
}

/// Position (m) and rotation (rad) distance between two poses.
pub fn pose_error(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    let ep = (a.translation.vector - b.translation.vector).norm();
    let er = rotation_error(&a.rotation, &b.rotation).norm();
    (ep, er)
}
