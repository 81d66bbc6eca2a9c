//! The QP safety projection (docs/design.md §8): every outgoing chunk of joint-position commands is
//! projected onto the robot's constraints before it reaches the robot.
//!
//! # The problem
//! Variables `x[h, j]` (H steps × n dims, the embodiment's [`Limits::dims`] order). With targets
//! `a[h, j]` (the raw chunk, first clipped to the position box; non-finite entries replaced by
//! the hold position with a tiny weight), weights `w_j` and control period `dt`:
//!
//! ```text
//! minimise   ½ Σ w_j (x[h,j] − a[h,j])²
//! subject to lower_j ≤ x[h,j] ≤ upper_j                          (position, gripper range)
//!            |x[h,j] − x[h−1,j]| ≤ v_j·dt                         (velocity; x[−1] = measured q)
//!            |x[h,j] − 2x[h−1,j] + x[h−2,j]| ≤ a_j·dt²            (acceleration; x[−2] = q − q̇·dt)
//!            box_min ≤ p_c(q_ref,h) + J_c(q_ref,h)(x_h − q_ref,h) ≤ box_max   (EEF workspace,
//!                                                                  per chain c, linearised)
//! ```
//! solved by the dense dual active-set method of [`crate::qp`] (per joint where no workspace
//! row binds, coupled otherwise up to [`ACTIVE_SET_MAX_VARS`] variables), with **clarabel**
//! (interior point) for larger coupled problems and as the fallback where the active set fails
//! or its answer does not pass the check.
//!
//! # Workspace boxes
//! Where a chain has a box, in this order, each step only where the one before leaves a step
//! out of the box:
//! 1. **Pull**: each target step whose EEF is outside the box is moved back along the chunk,
//!    toward the step before it (the measured position before the first), to the last point
//!    inside the box shrunk by [`PULL_MARGIN`] (bisection, forward kinematics only); the
//!    objective is the distance to these pulled targets, so a chunk aimed out of the box stops
//!    at its wall instead of being bent along it. Steps inside the box are not moved.
//! 2. **Per joint**: the pulled targets projected onto the joint limits, joint by joint.
//! 3. **Brake before the wall**: where step 2 moved a step out of the box, the per-joint optimum
//!    up to 1, 2, 4, … steps before that step, then braking at the acceleration limits; the
//!    first that stays inside.
//! 4. **Coupled tail, then coupled chunk**: the QP with the box rows over the steps from
//!    `TAIL_BACKOFF` before the first one out (the earlier steps kept), then over the whole
//!    chunk. The box rows are linearised at the per-joint optimum and hold a box shrunk by
//!    [`WORKSPACE_MARGIN`]; after a solve, forward kinematics checks the box and, when it is
//!    violated by more than [`WORKSPACE_TOL`], the rows are re-linearised at the solution (at
//!    most [`MAX_SQP_ITERS`] solves).
//!
//! The answer is therefore the QP optimum where the pulled targets' per-joint optimum stays
//! inside the box, and a safe stop at the wall (not the optimum) where it does not. An arm
//! whose measured EEF is already outside its box has the box widened, for that chunk, to where
//! it is and to where braking carries it ([`SafetyProjector::project`]): it may come back in,
//! never go farther out.
//!
//! Fast path: when the clipped targets already satisfy every constraint, they are the optimum
//! and are returned without a solve.
//!
//! # Guarantees and fallback
//! Every returned command is finite and inside the position limits (a final clamp absorbs the
//! solver's tolerance; the velocity/acceleration rows are tightened by a relative 1e-6 so the
//! clamp cannot push them over). The output is checked against every limit; when the QP is
//! infeasible (e.g. the robot moves too fast to stop before a limit, or starts outside them),
//! fails, spends the projection's coupled work budget ([`COUPLED_WORK`]), or its output does
//! not pass the check, the documented fallback is returned instead:
//! **decelerate to hold** — every joint brakes from its measured velocity at its acceleration
//! limit to a stop, clamped to the position limits — and a [`SafetyEvent`] says why. If the
//! measured state itself is not finite, the last safe command is held; with no safe command
//! yet, [`SafetyError::NoSafeCommand`] is returned and nothing must be sent.

use crate::qp;
use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettingsBuilder, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus};
use serde::{Deserialize, Serialize};
use std::time::Instant;
use zima_core::embodiment::{Aabb, DimLimit, Embodiment, Kinematics, Limits, NativeChunk};

/// Largest FK violation of the workspace box accepted after the SQP refinements (metres).
pub const WORKSPACE_TOL: f64 = 1e-3;
/// Largest coupled problem (chunk steps × command dims) solved by the dense active set; larger
/// ones (a bimanual robot with hands: ~50 dims) go to clarabel, whose sparse factorisation does
/// not grow with the square of the variables.
pub const ACTIVE_SET_MAX_VARS: usize = 320;
/// How far inside the workspace box the linearised rows keep the end effector (metres).
pub const WORKSPACE_MARGIN: f64 = 3e-3;
/// Most QP solves per projection (1 + re-linearisations of the workspace rows).
pub const MAX_SQP_ITERS: usize = 3;
/// How far inside its box a target step is pulled back to before the solve (metres; at most a
/// tenth of the box's size on each axis): more than [`WORKSPACE_MARGIN`], so the per-joint
/// optimum of pulled targets keeps inside the box where the joint limits move it a few
/// centimetres.
pub const PULL_MARGIN: f64 = 3e-2;
/// Steps before the first one out of a box that the shrinking-horizon repair re-solves too.
const TAIL_BACKOFF: usize = 4;
/// Bisection steps of the pull-back (the segment between two steps to 2⁻⁸ of its length:
/// under half a millimetre at the fastest joint speeds).
const PULL_BISECTIONS: usize = 8;
/// Work of the coupled active-set solves of one projection, in iterations × variables² (an
/// iteration of a problem of `n` variables costs `O(n²)`): about 5 ms on the AMD EPYC this was
/// measured on. A projection that spends it without an answer brakes to a hold (the
/// fallback) rather than keep the chunk waiting: without it a dual-arm chunk of 272 coupled
/// variables took up to 90 ms (three re-linearised solves of ~600 iterations each). Counted in
/// iterations, not time, so a projection is the same on every run and every machine.
pub const COUPLED_WORK: u64 = 8_000_000;
/// Relative tightening of velocity/acceleration rows, absorbing solver tolerance.
const TIGHTEN: f64 = 1e-6;
/// Tolerance of the limit check on outputs (relative to each bound, plus 1e-9 absolute).
const CHECK_TOL: f64 = 1e-6;

/// Errors of the safety projection.
#[derive(Debug, thiserror::Error)]
pub enum SafetyError {
    /// The raw chunk's width does not match the limits.
    #[error("raw chunk has {got} dims per step, the embodiment's limits have {expected}")]
    Dims {
        /// Limit dims.
        expected: usize,
        /// Chunk dims.
        got: usize,
    },
    /// A measured vector has the wrong length.
    #[error("measured {what} has {got} values, expected {expected}")]
    Measured {
        /// Which vector.
        what: &'static str,
        /// Expected length.
        expected: usize,
        /// Actual length.
        got: usize,
    },
    /// The limits themselves are unusable (NaN, lower > upper, non-positive rates).
    #[error("limit of '{name}' is unusable: {why}")]
    BadLimit {
        /// Dim name.
        name: String,
        /// Why.
        why: String,
    },
    /// The measured state is not finite and no safe command was ever produced.
    #[error("measured state is not finite and there is no previous safe command to hold")]
    NoSafeCommand,
    /// A workspace chain's joints could not be matched to command dims.
    #[error("workspace chain '{chain}': {why}")]
    Chain {
        /// Chain.
        chain: String,
        /// Why.
        why: String,
    },
}

/// Why a projection did not return the QP's (or the fast path's) result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "event")]
pub enum SafetyEvent {
    /// The QP had no feasible point (or clarabel stopped without a solution).
    Infeasible {
        /// Solver status.
        status: String,
    },
    /// The solution failed the output check (numbers say by how much).
    CheckFailed {
        /// What was violated.
        what: String,
    },
    /// The measured state was not finite: the last safe command was held.
    HeldLast,
}

/// How a chunk was produced.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "outcome")]
pub enum Outcome {
    /// The raw chunk (after clipping) already satisfied every limit.
    Unchanged,
    /// The QP's solution.
    Projected {
        /// Number of QP solves.
        solves: usize,
    },
    /// The fallback chunk.
    Fallback {
        /// Why.
        event: SafetyEvent,
    },
}

/// A limit a chunk breaks, or why its workspace could not be evaluated
/// ([`SafetyProjector::check`]; its text is [`SafetyEvent::CheckFailed`]'s).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Violation {
    /// A position outside the joint's range (or not finite).
    #[error("step {step} {name}: position {value} outside [{lower}, {upper}]")]
    Position {
        /// Chunk step.
        step: usize,
        /// Dim name.
        name: String,
        /// The commanded position.
        value: f64,
        /// Lower limit.
        lower: f64,
        /// Upper limit.
        upper: f64,
    },
    /// A velocity above the joint's limit.
    #[error("step {step} {name}: velocity {value} > {limit}")]
    Velocity {
        /// Chunk step.
        step: usize,
        /// Dim name.
        name: String,
        /// The commanded speed.
        value: f64,
        /// Its limit.
        limit: f64,
    },
    /// An acceleration above the joint's limit.
    #[error("step {step} {name}: acceleration {value} > {limit}")]
    Acceleration {
        /// Chunk step.
        step: usize,
        /// Dim name.
        name: String,
        /// The commanded acceleration's magnitude.
        value: f64,
        /// Its limit.
        limit: f64,
    },
    /// An end effector outside its workspace box.
    #[error("step {step} chain {chain}: EEF axis {axis} at {value:.4} outside [{lower}, {upper}]")]
    Workspace {
        /// Chunk step.
        step: usize,
        /// Chain name.
        chain: String,
        /// Axis (0 x, 1 y, 2 z).
        axis: usize,
        /// The end effector's coordinate.
        value: f64,
        /// Box minimum on that axis.
        lower: f64,
        /// Box maximum.
        upper: f64,
    },
    /// The chain's kinematics failed (forward kinematics or its Jacobian).
    #[error("kinematics of chain {chain}: {message}")]
    Kinematics {
        /// Chain name.
        chain: String,
        /// What failed.
        message: String,
    },
}

/// Why a QP solve gave no solution (its text is [`SafetyEvent::Infeasible`]'s).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
enum SolveError {
    /// The active-set solver failed.
    #[error(transparent)]
    ActiveSet(#[from] qp::QpError),
    /// clarabel failed to set up or stopped without a solution.
    #[error("clarabel: {0}")]
    Clarabel(String),
    /// The workspace rows could not be linearised.
    #[error(transparent)]
    Rows(#[from] Violation),
}

/// A projected chunk.
#[derive(Debug, Clone, PartialEq)]
pub struct Projection {
    /// The safe commands, `[H, n]`.
    pub chunk: NativeChunk,
    /// How they were produced.
    pub outcome: Outcome,
    /// Wall time of the projection (µs).
    pub micros: f64,
    /// Largest change from the clipped raw target.
    pub max_change: f64,
}

/// Settings of the projector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SafetyConfig {
    /// Control period (s).
    pub dt: f64,
    /// Per-dim objective weights (default 1).
    pub weights: Option<Vec<f64>>,
    /// Enforce the workspace boxes of [`Limits::workspace`].
    pub workspace: bool,
    /// Without workspace rows, solve one small QP per joint (the same optimum as the coupled
    /// QP, since nothing else couples the joints) and skip joints that are already safe.
    pub separable: bool,
    /// Solve the per-joint problems with the dense dual active-set method ([`crate::qp`]),
    /// falling back to clarabel when it fails; `false` uses clarabel for everything.
    pub active_set: bool,
}

impl Default for SafetyConfig {
    fn default() -> SafetyConfig {
        SafetyConfig { dt: 1.0 / 15.0, weights: None, workspace: true, separable: true, active_set: true }
    }
}

/// A workspace chain resolved to command dims.
struct Chain {
    name: String,
    aabb: Aabb,
    /// For each chain joint: (index in the native state, index in the command dims).
    joints: Vec<(usize, usize)>,
}

/// Chains that share command dims (a connected component), and their dims.
#[derive(Debug, Clone, PartialEq)]
struct Part {
    /// Indices into the projector's chains.
    chains: Vec<usize>,
    /// Their command dims, sorted.
    dims: Vec<usize>,
}

impl Part {
    /// The connected components of `chains` under "share a command dim".
    fn of_chains(chains: &[Chain]) -> Vec<Part> {
        let mut parts: Vec<Part> = Vec::new();
        for (k, c) in chains.iter().enumerate() {
            let dims: Vec<usize> = c.joints.iter().map(|&(_, ci)| ci).collect();
            let mut merged = Part { chains: vec![k], dims };
            let mut i = 0;
            while i < parts.len() {
                if parts[i].dims.iter().any(|d| merged.dims.contains(d)) {
                    let other = parts.swap_remove(i);
                    merged.chains.extend(other.chains);
                    merged.dims.extend(other.dims);
                } else {
                    i += 1;
                }
            }
            merged.chains.sort_unstable();
            merged.dims.sort_unstable();
            merged.dims.dedup();
            parts.push(merged);
        }
        parts.sort_by_key(|p| p.chains[0]);
        parts
    }
}

/// Projects chunks onto an embodiment's limits; keeps the last safe command.
pub struct SafetyProjector {
    dims: Vec<DimLimit>,
    weights: Vec<f64>,
    dt: f64,
    chains: Vec<Chain>,
    /// The chains grouped by the command dims they share: no box row involves a dim of two
    /// parts, or a dim of none.
    parts: Vec<Part>,
    separable: bool,
    solver: Solver,
    last_safe: Option<Vec<f64>>,
    /// The embodiment's kinematics (owned), used for the workspace rows when a caller passes
    /// the full state but no kinematics of its own.
    kinematics: Option<std::sync::Arc<dyn Kinematics>>,
    /// What is left of [`COUPLED_WORK`] in the projection running now.
    work_left: std::sync::atomic::AtomicU64,
}

fn check_limits(dims: &[DimLimit]) -> Result<(), SafetyError> {
    for d in dims {
        let bad = |why: &str| SafetyError::BadLimit { name: d.name.clone(), why: why.into() };
        if ![d.lower, d.upper, d.velocity, d.acceleration].iter().all(|v| v.is_finite()) {
            return Err(bad("non-finite value"));
        }
        if d.lower > d.upper {
            return Err(bad("lower > upper"));
        }
        if d.velocity <= 0.0 || d.acceleration <= 0.0 {
            return Err(bad("velocity and acceleration limits must be positive"));
        }
    }
    Ok(())
}

impl SafetyProjector {
    /// A projector for explicit limits (no workspace chains).
    pub fn from_limits(limits: &Limits, config: &SafetyConfig) -> Result<SafetyProjector, SafetyError> {
        check_limits(&limits.dims)?;
        let n = limits.dims.len();
        let weights = match &config.weights {
            Some(w) if w.len() == n && w.iter().all(|x| x.is_finite() && *x > 0.0) => w.clone(),
            Some(w) => {
                return Err(SafetyError::BadLimit {
                    name: "weights".into(),
                    why: format!("need {n} positive finite weights, got {}", w.len()),
                })
            }
            None => vec![1.0; n],
        };
        if !(config.dt.is_finite() && config.dt > 0.0) {
            return Err(SafetyError::BadLimit { name: "dt".into(), why: "must be positive".into() });
        }
        Ok(SafetyProjector {
            dims: limits.dims.clone(),
            weights,
            dt: config.dt,
            chains: Vec::new(),
            parts: Vec::new(),
            separable: config.separable,
            solver: if config.active_set { Solver::ActiveSet } else { Solver::Clarabel },
            last_safe: None,
            kinematics: None,
            work_left: std::sync::atomic::AtomicU64::new(COUPLED_WORK),
        })
    }

    /// A projector for an embodiment: its limits and, when enabled, its workspace boxes
    /// (chain joints matched to command dims by name).
    pub fn for_embodiment(emb: &dyn Embodiment, config: &SafetyConfig) -> Result<SafetyProjector, SafetyError> {
        let limits = emb.limits();
        let mut p = SafetyProjector::from_limits(&limits, config)?;
        if !config.workspace {
            return Ok(p);
        }
        let Some(kin) = emb.kinematics() else { return Ok(p) };
        let names = emb.state_names();
        for (chain, aabb) in &limits.workspace {
            let err = |why: String| SafetyError::Chain { chain: chain.clone(), why };
            let idx = kin.chain_joints(chain).ok_or_else(|| err("unknown chain".into()))?;
            let mut joints = Vec::new();
            for si in idx {
                let name = names.get(si).ok_or_else(|| err(format!("state index {si} out of range")))?;
                let ci = p
                    .dims
                    .iter()
                    .position(|d| &d.name == name)
                    .ok_or_else(|| err(format!("joint '{name}' is not a command dim")))?;
                joints.push((si, ci));
            }
            p.chains.push(Chain { name: chain.clone(), aabb: *aabb, joints });
        }
        p.parts = Part::of_chains(&p.chains);
        if !p.chains.is_empty() {
            p.kinematics = emb.shared_kinematics();
        }
        Ok(p)
    }

    /// The control period the limits are applied over (s).
    pub fn dt(&self) -> f64 {
        self.dt
    }

    /// Number of command dims.
    pub fn dims(&self) -> usize {
        self.dims.len()
    }

    /// Projects `raw` given the measured command-space position `q` (and velocity `qd`, zero if
    /// unknown). `state` is the full native state for FK (needed only with workspace chains).
    ///
    /// A chain whose measured EEF is already outside its box (moved there by hand, or carried
    /// past a wall by a braking fallback) has its box widened, for this chunk, to where the EEF
    /// is and to where braking from the measured velocity at the acceleration limits carries it:
    /// the chunk may bring it back in, never take it farther out than it already is or cannot
    /// avoid going. A chain inside its box keeps its box.
    pub fn project(
        &mut self,
        raw: &NativeChunk,
        q: &[f64],
        qd: Option<&[f64]>,
        state: Option<&[f64]>,
        kin: Option<&dyn Kinematics>,
    ) -> Result<Projection, SafetyError> {
        let owned = self.kinematics.clone();
        let saved: Vec<Aabb> = self.chains.iter().map(|c| c.aabb).collect();
        let n = self.dims.len();
        if let (Some(kin), Some(state)) = (kin.or(owned.as_deref()), state) {
            if !self.chains.is_empty() && q.len() == n && q.iter().all(|x| x.is_finite()) {
                let tcp = |c: &Chain, step: &[f64]| {
                    kin.fk(&c.name, &Self::full_state(c, step, state))
                        .ok()
                        .map(|pose| [pose.p[0], pose.p[1], pose.p[2]])
                        .filter(|p| p.iter().all(|v| v.is_finite()))
                };
                let outside = |c: &Chain, p: &[f64; 3]| {
                    (0..3).any(|a| p[a] < c.aabb.min[a] - WORKSPACE_TOL || p[a] > c.aabb.max[a] + WORKSPACE_TOL)
                };
                let mut brake = None;
                for i in 0..self.chains.len() {
                    let Some(p) = tcp(&self.chains[i], q) else { continue };
                    if !outside(&self.chains[i], &p) {
                        continue;
                    }
                    // outside already: where it is and where braking carries it are allowed
                    let path = brake.get_or_insert_with(|| {
                        let zeros = vec![0.0; n];
                        let v = qd.filter(|v| v.len() == n && v.iter().all(|x| x.is_finite())).unwrap_or(&zeros);
                        self.decelerate(q, v, raw.horizon())
                    });
                    let mut reach = vec![p];
                    reach.extend(path.chunks_exact(n.max(1)).filter_map(|step| tcp(&self.chains[i], step)));
                    let c = &mut self.chains[i];
                    for p in reach {
                        for (a, v) in p.into_iter().enumerate() {
                            c.aabb.min[a] = c.aabb.min[a].min(v);
                            c.aabb.max[a] = c.aabb.max[a].max(v);
                        }
                    }
                }
            }
        }
        let out = self.project_within(raw, q, qd, state, kin);
        for (c, b) in self.chains.iter_mut().zip(saved) {
            c.aabb = b;
        }
        out
    }

    fn project_within(
        &mut self,
        raw: &NativeChunk,
        q: &[f64],
        qd: Option<&[f64]>,
        state: Option<&[f64]>,
        kin: Option<&dyn Kinematics>,
    ) -> Result<Projection, SafetyError> {
        let t0 = Instant::now();
        self.work_left.store(COUPLED_WORK, std::sync::atomic::Ordering::Relaxed);
        let n = self.dims.len();
        if raw.dim != n || !raw.values.len().is_multiple_of(n.max(1)) {
            return Err(SafetyError::Dims { expected: n, got: raw.dim });
        }
        if q.len() != n {
            return Err(SafetyError::Measured { what: "position", expected: n, got: q.len() });
        }
        let zeros = vec![0.0; n];
        let qd = qd.unwrap_or(&zeros);
        if qd.len() != n {
            return Err(SafetyError::Measured { what: "velocity", expected: n, got: qd.len() });
        }
        let h = raw.horizon();
        if !q.iter().chain(qd).all(|v| v.is_finite()) {
            let last = self.last_safe.clone().ok_or(SafetyError::NoSafeCommand)?;
            let values: Vec<f64> = (0..h).flat_map(|_| last.iter().copied()).collect();
            return Ok(self.finish(t0, values, raw, Outcome::Fallback { event: SafetyEvent::HeldLast }, n));
        }
        // Targets: clipped to the box; non-finite → hold position (tiny weight).
        let hold: Vec<f64> = (0..n).map(|j| q[j].clamp(self.dims[j].lower, self.dims[j].upper)).collect();
        let mut target = vec![0.0; h * n];
        let mut weight = vec![0.0; h * n];
        for s in 0..h {
            for j in 0..n {
                let a = raw.values[s * n + j];
                let d = &self.dims[j];
                let (t, w) = if a.is_finite() {
                    (a.clamp(d.lower, d.upper), self.weights[j])
                } else {
                    (hold[j], 1e-3 * self.weights[j])
                };
                target[s * n + j] = t;
                weight[s * n + j] = w;
            }
        }
        let state_vec = state.map(<[f64]>::to_vec);
        let owned = self.kinematics.clone();
        let kin = kin.or(owned.as_deref());
        let use_ws = !self.chains.is_empty() && kin.is_some() && state_vec.is_some();
        let ws_ok = |this: &Self, x: &[f64]| -> Result<(), Violation> {
            if !use_ws {
                return Ok(());
            }
            this.workspace_violation(x, kin, state_vec.as_deref())
        };
        if self.check(&target, q, qd).is_ok() && ws_ok(self, &target).is_ok() {
            return Ok(self.finish(t0, target.clone(), raw, Outcome::Unchanged, n));
        }
        // Targets that leave a workspace box are first pulled back along the chunk onto the
        // box (shrunk by PULL_MARGIN): the per-joint optimum of pulled targets mostly stays
        // inside, so the coupled problem is solved only where the joint limits move it out.
        if use_ws {
            if let (Some(kin), Some(state)) = (kin, state_vec.as_deref()) {
                self.pull_into_boxes(&mut target, &hold, kin, state);
            }
        }
        // The box rows are linearised first at the per-joint optimum where there is one: it
        // already meets the joint limits and lies nearer the coupled optimum than the raw targets.
        let mut lin = target.clone();
        // The per-joint optimum, once there is one: the dims of no chain keep it in the coupled
        // problem too (they appear in no box row, so that problem separates for them exactly).
        let mut base: Option<Vec<f64>> = None;
        if self.separable {
            let p = self.project_separable(t0, raw, &target, &weight, q, qd);
            // Without workspace rows, or when the per-joint optimum already lies inside every
            // workspace box (then it is also the optimum with the box rows), this is the answer.
            if !use_ws || (matches!(p.outcome, Outcome::Projected { .. }) && ws_ok(self, &p.chunk.values).is_ok()) {
                return Ok(p);
            }
            if matches!(p.outcome, Outcome::Projected { .. } | Outcome::Unchanged) {
                lin = p.chunk.values;
                base = Some(lin.clone());
                if let (Some(kin), Some(state), Err(Violation::Workspace { step, .. })) =
                    (kin, state_vec.as_deref(), ws_ok(self, &lin))
                {
                    // Brake before the wall: the per-joint optimum up to a few steps before the
                    // first one out of the box, then a stop at the acceleration limits.
                    if let Some(x) = self.brake_before_wall(&lin, step, q, qd, kin, state) {
                        return Ok(self.finish(t0, x, raw, Outcome::Projected { solves: 0 }, n));
                    }
                    // Shrinking-horizon repair: those steps (less TAIL_BACKOFF, room to turn)
                    // kept, only the rest solved coupled, from the state they end in.
                    let start = step.saturating_sub(TAIL_BACKOFF);
                    if start > 0 {
                        if let Some(x) = self.solve_tail(&lin, start, &target, &weight, q, qd, kin, state) {
                            return Ok(self.finish(t0, x, raw, Outcome::Projected { solves: 1 }, n));
                        }
                    }
                }
            }
        }
        let mut solves = 0;
        let mut event = None;
        let mut result = None;
        while solves < MAX_SQP_ITERS {
            solves += 1;
            let ws = if use_ws { Some((lin.as_slice(), kin, state_vec.as_deref())) } else { None };
            let base = if use_ws { base.as_deref() } else { None };
            // The active set first (it adds only the few rows that end up active), clarabel
            // where it stops without an answer or its answer does not pass the check. Its
            // infeasibility is a proof (a dual method: the dual grows without bound), kept.
            let vars = self.coupled_vars(target.len(), base.is_some());
            let solver = if vars <= ACTIVE_SET_MAX_VARS { self.solver } else { Solver::Clarabel };
            let clamped = |r: Result<Vec<f64>, SolveError>| {
                r.map(|mut x| {
                    self.clamp_box(&mut x);
                    x
                })
            };
            let solve = |solver| self.solve_coupled(base, &target, &weight, q, qd, ws, solver);
            let mut solved = clamped(solve(solver));
            let mut checked = None;
            if solver == Solver::ActiveSet {
                let retry = match &solved {
                    Ok(x) => checked.insert(self.check(x, q, qd)).is_err(),
                    // infeasibility is proven; a spent budget brakes rather than wait longer
                    Err(SolveError::ActiveSet(qp::QpError::Infeasible | qp::QpError::Budget(_))) => false,
                    Err(_) => true,
                };
                if retry {
                    solved = clamped(solve(Solver::Clarabel));
                    checked = None;
                }
            }
            match solved {
                Ok(x) => {
                    if let Err(v) = checked.unwrap_or_else(|| self.check(&x, q, qd)) {
                        event = Some(SafetyEvent::CheckFailed { what: v.to_string() });
                        break;
                    }
                    match ws_ok(self, &x) {
                        Ok(()) => {
                            result = Some(x);
                            break;
                        }
                        Err(v) => {
                            event = Some(SafetyEvent::CheckFailed { what: v.to_string() });
                            lin = x;
                        }
                    }
                }
                Err(e) => {
                    event = Some(SafetyEvent::Infeasible { status: e.to_string() });
                    break;
                }
            }
        }
        match result {
            Some(x) => Ok(self.finish(t0, x, raw, Outcome::Projected { solves }, n)),
            None => {
                let fb = self.decelerate(q, qd, h);
                let event = event.unwrap_or(SafetyEvent::CheckFailed { what: "no solution".into() });
                Ok(self.finish(t0, fb, raw, Outcome::Fallback { event }, n))
            }
        }
    }

    /// Without workspace rows the QP separates by joint: each joint is an H-variable QP, and a
    /// joint whose targets already satisfy its limits is its own optimum (no solve).
    fn project_separable(
        &mut self,
        t0: Instant,
        raw: &NativeChunk,
        target: &[f64],
        weight: &[f64],
        q: &[f64],
        qd: &[f64],
    ) -> Projection {
        let n = self.dims.len();
        let h = target.len() / n;
        let mut x = target.to_vec();
        let mut solves = 0;
        let mut failure = None;
        for j in 0..n {
            let dims = &self.dims[j..j + 1];
            let tj: Vec<f64> = (0..h).map(|s| target[s * n + j]).collect();
            if Self::check_dims(dims, self.dt, &tj, &q[j..j + 1], &qd[j..j + 1]).is_ok() {
                continue;
            }
            let wj: Vec<f64> = (0..h).map(|s| weight[s * n + j]).collect();
            solves += 1;
            let (qj, qdj) = (&q[j..j + 1], &qd[j..j + 1]);
            // the active set over the joint's rows as a trajectory (no rows stored), clarabel
            // where it fails or its answer does not pass the check
            let first = match self.solver {
                Solver::ActiveSet => {
                    qp::solve_trajectory(&wj, &tj, &self.trajectory(&dims[0], q[j], qd[j])).map_err(SolveError::from)
                }
                Solver::Clarabel => self.solve(dims, None, &tj, &wj, qj, qdj, None, Solver::Clarabel),
            };
            let solved = match first {
                Ok(xj)
                    if self.solver == Solver::ActiveSet && Self::check_dims(dims, self.dt, &xj, qj, qdj).is_err() =>
                {
                    self.solve(dims, None, &tj, &wj, qj, qdj, None, Solver::Clarabel)
                }
                Err(_) if self.solver == Solver::ActiveSet => {
                    self.solve(dims, None, &tj, &wj, qj, qdj, None, Solver::Clarabel)
                }
                other => other,
            };
            match solved {
                Ok(xj) => {
                    for s in 0..h {
                        x[s * n + j] = xj[s];
                    }
                }
                Err(status) => {
                    failure = Some(SafetyEvent::Infeasible { status: format!("{}: {status}", self.dims[j].name) });
                    break;
                }
            }
        }
        if failure.is_none() {
            self.clamp_box(&mut x);
            match self.check(&x, q, qd) {
                Ok(()) => return self.finish(t0, x, raw, Outcome::Projected { solves }, n),
                Err(v) => failure = Some(SafetyEvent::CheckFailed { what: v.to_string() }),
            }
        }
        let fb = self.decelerate(q, qd, h);
        let event = failure.unwrap_or(SafetyEvent::CheckFailed { what: "no solution".into() });
        self.finish(t0, fb, raw, Outcome::Fallback { event }, n)
    }

    fn finish(&mut self, t0: Instant, values: Vec<f64>, raw: &NativeChunk, outcome: Outcome, n: usize) -> Projection {
        let max_change = values
            .iter()
            .zip(&raw.values)
            .map(|(x, a)| if a.is_finite() { (x - a).abs() } else { 0.0 })
            .fold(0.0, f64::max);
        if values.len() >= n && n > 0 {
            self.last_safe = Some(values[..n].to_vec());
        }
        Projection {
            chunk: NativeChunk { dim: n, values },
            outcome,
            micros: t0.elapsed().as_secs_f64() * 1e6,
            max_change,
        }
    }

    fn clamp_box(&self, x: &mut [f64]) {
        let n = self.dims.len();
        for (i, v) in x.iter_mut().enumerate() {
            let d = &self.dims[i % n];
            *v = if v.is_finite() { v.clamp(d.lower, d.upper) } else { f64::NAN };
        }
    }

    /// Checks position, velocity and acceleration limits of `x` from `(q, qd)`.
    pub fn check(&self, x: &[f64], q: &[f64], qd: &[f64]) -> Result<(), Violation> {
        Self::check_dims(&self.dims, self.dt, x, q, qd)
    }

    fn check_dims(dims: &[DimLimit], dt: f64, x: &[f64], q: &[f64], qd: &[f64]) -> Result<(), Violation> {
        let n = dims.len();
        let h = x.len() / n.max(1);
        let tol = |b: f64| b * CHECK_TOL + 1e-9;
        for s in 0..h {
            for (j, d) in dims.iter().enumerate() {
                let v = x[s * n + j];
                if !v.is_finite() || v < d.lower || v > d.upper {
                    return Err(Violation::Position {
                        step: s,
                        name: d.name.clone(),
                        value: v,
                        lower: d.lower,
                        upper: d.upper,
                    });
                }
                let prev = if s == 0 { q[j] } else { x[(s - 1) * n + j] };
                let prev2 = match s {
                    0 => q[j] - qd[j] * dt,
                    1 => q[j],
                    _ => x[(s - 2) * n + j],
                };
                let vb = d.velocity * dt;
                if (v - prev).abs() > vb + tol(vb) {
                    return Err(Violation::Velocity {
                        step: s,
                        name: d.name.clone(),
                        value: (v - prev).abs() / dt,
                        limit: d.velocity,
                    });
                }
                let ab = d.acceleration * dt * dt;
                let acc = v - 2.0 * prev + prev2;
                if acc.abs() > ab + tol(ab) {
                    return Err(Violation::Acceleration {
                        step: s,
                        name: d.name.clone(),
                        value: acc.abs() / (dt * dt),
                        limit: d.acceleration,
                    });
                }
            }
        }
        Ok(())
    }

    /// `lin` (the per-joint optimum) up to a step before `first_out` (its first step out of a
    /// box), then braking at the acceleration limits ([`Self::decelerate`]) from the state that
    /// step leaves: braking 1, 2, 4, … steps early, from the start at the latest; the first that
    /// passes every check. `None` when none does.
    fn brake_before_wall(
        &self,
        lin: &[f64],
        first_out: usize,
        q: &[f64],
        qd: &[f64],
        kin: &dyn Kinematics,
        state: &[f64],
    ) -> Option<Vec<f64>> {
        let n = self.dims.len();
        let h = lin.len() / n.max(1);
        let mut early = 1;
        loop {
            let b = first_out.saturating_sub(early).min(h);
            let (qb, qdb): (&[f64], Vec<f64>) = match b {
                0 => (q, qd.to_vec()),
                _ => {
                    let last = &lin[(b - 1) * n..b * n];
                    let before = if b >= 2 { &lin[(b - 2) * n..(b - 1) * n] } else { q };
                    (last, last.iter().zip(before).map(|(a, c)| (a - c) / self.dt).collect())
                }
            };
            let mut x = lin[..b * n].to_vec();
            x.extend(self.decelerate(qb, &qdb, h - b));
            // the steps before `b` are the per-joint optimum's, inside every box
            if self.check(&x, q, qd).is_ok() && self.workspace_violation_from(&x, b, Some(kin), Some(state)).is_ok() {
                return Some(x);
            }
            if b == 0 {
                return None;
            }
            early *= 2;
        }
    }

    /// The coupled problem over the steps `start..` of `lin` (the per-joint optimum), from the
    /// state its earlier steps end in; the whole chunk when it passes every check, `None`
    /// otherwise (the caller then solves the whole chunk).
    #[allow(clippy::too_many_arguments)]
    fn solve_tail(
        &self,
        lin: &[f64],
        start: usize,
        target: &[f64],
        weight: &[f64],
        q: &[f64],
        qd: &[f64],
        kin: &dyn Kinematics,
        state: &[f64],
    ) -> Option<Vec<f64>> {
        let n = self.dims.len();
        let q0 = &lin[(start - 1) * n..start * n];
        let before = if start >= 2 { &lin[(start - 2) * n..(start - 1) * n] } else { q };
        let qd0: Vec<f64> = q0.iter().zip(before).map(|(a, b)| (a - b) / self.dt).collect();
        let mut lin_tail = lin[start * n..].to_vec();
        for _ in 0..MAX_SQP_ITERS {
            let ws = Some((lin_tail.as_slice(), Some(kin), Some(state)));
            let tail_target = &target[start * n..];
            let tail_weight = &weight[start * n..];
            // `lin` is the per-joint optimum: its tail is the per-joint optimum from the state
            // its earlier steps end in, so the dims of no chain keep it
            let tail_base = &lin[start * n..];
            let vars = self.coupled_vars(tail_target.len(), true);
            let solver = if vars <= ACTIVE_SET_MAX_VARS { self.solver } else { Solver::Clarabel };
            let mut x = self.solve_coupled(Some(tail_base), tail_target, tail_weight, q0, &qd0, ws, solver).ok()?;
            self.clamp_box(&mut x);
            let mut full = lin[..start * n].to_vec();
            full.extend_from_slice(&x);
            self.check(&full, q, qd).ok()?;
            match self.workspace_violation(&full, Some(kin), Some(state)) {
                Ok(()) => return Some(full),
                Err(_) => lin_tail = x,
            }
        }
        None
    }

    /// Whether every chain's EEF at the command step `x_step` lies inside its box shrunk by
    /// `margin` (a kinematics failure counts as outside).
    fn inside_boxes(&self, x_step: &[f64], kin: &dyn Kinematics, state: &[f64], margin: f64) -> bool {
        self.chains.iter().all(|c| {
            let full = Self::full_state(c, x_step, state);
            kin.fk(&c.name, &full).is_ok_and(|pose| {
                (0..3).all(|a| {
                    let m = margin.min(0.1 * (c.aabb.max[a] - c.aabb.min[a]));
                    pose.p[a] >= c.aabb.min[a] + m && pose.p[a] <= c.aabb.max[a] - m
                })
            })
        })
    }

    /// Pulls each step of `target` whose EEF leaves a box back toward the step before it (the
    /// held position `hold` before the first), by bisection on the segment between them, to
    /// the last point inside the box shrunk by [`PULL_MARGIN`]; where the step before is itself
    /// within that margin of a wall, the step stays where the one before is. Steps inside the
    /// box are not moved, however near a wall.
    fn pull_into_boxes(&self, target: &mut [f64], hold: &[f64], kin: &dyn Kinematics, state: &[f64]) {
        let n = self.dims.len();
        let mut prev = hold.to_vec();
        for s in 0..target.len() / n {
            let step = &mut target[s * n..(s + 1) * n];
            if !self.inside_boxes(step, kin, state, 0.0) {
                let (mut lo, mut hi) = (0.0f64, 1.0f64);
                let mut point = vec![0.0; n];
                for _ in 0..PULL_BISECTIONS {
                    let mid = 0.5 * (lo + hi);
                    for j in 0..n {
                        point[j] = prev[j] + mid * (step[j] - prev[j]);
                    }
                    if self.inside_boxes(&point, kin, state, PULL_MARGIN) {
                        lo = mid;
                    } else {
                        hi = mid;
                    }
                }
                for j in 0..n {
                    step[j] = prev[j] + lo * (step[j] - prev[j]);
                }
            }
            prev.copy_from_slice(step);
        }
    }

    fn full_state(chain: &Chain, x_step: &[f64], state: &[f64]) -> Vec<f64> {
        let mut s = state.to_vec();
        for &(si, ci) in &chain.joints {
            if si < s.len() {
                s[si] = x_step[ci];
            }
        }
        s
    }

    fn workspace_violation(
        &self,
        x: &[f64],
        kin: Option<&dyn Kinematics>,
        state: Option<&[f64]>,
    ) -> Result<(), Violation> {
        self.workspace_violation_from(x, 0, kin, state)
    }

    /// [`Self::workspace_violation`] of the steps `from..` of `x`.
    fn workspace_violation_from(
        &self,
        x: &[f64],
        from: usize,
        kin: Option<&dyn Kinematics>,
        state: Option<&[f64]>,
    ) -> Result<(), Violation> {
        let (Some(kin), Some(state)) = (kin, state) else { return Ok(()) };
        let n = self.dims.len();
        for s in from..x.len() / n {
            for c in &self.chains {
                let full = Self::full_state(c, &x[s * n..(s + 1) * n], state);
                let pose = kin.fk(&c.name, &full).map_err(|e| kinematics(c, e))?;
                for a in 0..3 {
                    let p = pose.p[a];
                    if p < c.aabb.min[a] - WORKSPACE_TOL || p > c.aabb.max[a] + WORKSPACE_TOL {
                        return Err(Violation::Workspace {
                            step: s,
                            chain: c.name.clone(),
                            axis: a,
                            value: p,
                            lower: c.aabb.min[a],
                            upper: c.aabb.max[a],
                        });
                    }
                }
            }
        }
        Ok(())
    }

    /// Variables of the largest coupled problem over `vars` targets (chunk steps × command
    /// dims): one part's when the dims keep a per-joint optimum outside it (`reduced`).
    fn coupled_vars(&self, vars: usize, reduced: bool) -> usize {
        let n = self.dims.len().max(1);
        match self.parts.iter().map(|p| p.dims.len()).max() {
            Some(m) if reduced => vars / n * m,
            _ => vars,
        }
    }

    /// The coupled problem: every dim's limits and the box rows linearised at `ws`. With `base`
    /// (the per-joint optimum of the same targets and start), it is solved part by part (the
    /// chains that share dims, [`Part`]) and every dim of no part keeps `base`: a box row
    /// involves the dims of one part, and the objective and joint limits one dim each, so the
    /// problem separates into the parts and the dims of none, whose optimum is their per-joint
    /// one. A part whose rows `base` already meets keeps `base` too (it is the optimum of the
    /// part without its box rows). A bimanual robot's hands and base (35 of its 50 dims) and a dual
    /// arm's second arm leave the solve this way; an active-set iteration costs `O(variables²)`.
    #[allow(clippy::too_many_arguments)]
    fn solve_coupled(
        &self,
        base: Option<&[f64]>,
        target: &[f64],
        weight: &[f64],
        q: &[f64],
        qd: &[f64],
        ws: Option<Linearisation<'_>>,
        solver: Solver,
    ) -> Result<Vec<f64>, SolveError> {
        let n = self.dims.len();
        let Some(base) = base.filter(|b| b.len() == target.len() && n > 0 && !self.parts.is_empty()) else {
            return self.solve(&self.dims, None, target, weight, q, qd, ws, solver);
        };
        let h = target.len() / n;
        let mut out = base.to_vec();
        for part in &self.parts {
            let cols = &part.dims;
            let gather =
                |v: &[f64]| -> Vec<f64> { (0..h).flat_map(|s| cols.iter().map(move |&j| v[s * n + j])).collect() };
            let dims: Vec<DimLimit> = cols.iter().map(|&j| self.dims[j].clone()).collect();
            let (qs, qds): (Vec<f64>, Vec<f64>) = cols.iter().map(|&j| (q[j], qd[j])).unzip();
            let rows = self.rows(&dims, Some(part), h, &qs, &qds, ws)?;
            let at_base = gather(base);
            if rows.satisfied_by(&at_base) {
                continue;
            }
            let x = self.solve_rows(&rows, &gather(target), &gather(weight), ws.is_some(), solver)?;
            for s in 0..h {
                for (k, &j) in cols.iter().enumerate() {
                    out[s * n + j] = x[s * cols.len() + k];
                }
            }
        }
        Ok(out)
    }

    /// Builds the QP over `dims` (the dims of `part`, every dim when `None`) and solves it with
    /// `solver`; returns the solution or why it failed.
    #[allow(clippy::too_many_arguments)]
    fn solve(
        &self,
        dims: &[DimLimit],
        part: Option<&Part>,
        target: &[f64],
        weight: &[f64],
        q: &[f64],
        qd: &[f64],
        ws: Option<Linearisation<'_>>,
        solver: Solver,
    ) -> Result<Vec<f64>, SolveError> {
        let rows = self.rows(dims, part, target.len() / dims.len().max(1), q, qd, ws)?;
        self.solve_rows(&rows, target, weight, ws.is_some(), solver)
    }

    /// Solves `min ½ Σ weight (x − target)²` over `rows` with `solver`; `coupled`: the rows hold
    /// box rows, and an active-set solve draws on the projection's work budget.
    fn solve_rows(
        &self,
        rows: &qp::Rows,
        target: &[f64],
        weight: &[f64],
        coupled: bool,
        solver: Solver,
    ) -> Result<Vec<f64>, SolveError> {
        match solver {
            // the coupled problems (with workspace rows) draw on the projection's work budget
            Solver::ActiveSet if coupled => {
                use std::sync::atomic::Ordering::Relaxed;
                let per = (target.len() as u64).pow(2).max(1);
                let left = self.work_left.load(Relaxed);
                let (x, iters) = qp::solve_within(weight, target, rows, (left / per) as usize);
                self.work_left.store(left.saturating_sub(iters as u64 * per), Relaxed);
                Ok(x?)
            }
            Solver::ActiveSet => Ok(qp::solve(weight, target, rows)?),
            Solver::Clarabel => solve_clarabel(rows, target, weight),
        }
    }

    /// One dim's rows over the chunk (see the module docs): its position box, its velocity and
    /// acceleration bounds per control period (tightened by [`TIGHTEN`]) and the measured
    /// position and velocity before the first step (`x[−1] = q`, `x[−2] = q − q̇·dt`).
    fn trajectory(&self, d: &DimLimit, q: f64, qd: f64) -> qp::Trajectory {
        let dt = self.dt;
        qp::Trajectory {
            lower: d.lower,
            upper: d.upper,
            velocity: d.velocity * dt * (1.0 - TIGHTEN),
            acceleration: d.acceleration * dt * dt * (1.0 - TIGHTEN),
            before: [q, q - qd * dt],
        }
    }

    /// The constraint rows `row·x ≤ b` of the projection (see the module docs) over `dims`: the
    /// dims of `part` and the box rows of its chains, or every dim and chain when `None`. A
    /// linearisation `ws` is over every dim.
    fn rows(
        &self,
        dims: &[DimLimit],
        part: Option<&Part>,
        h: usize,
        q: &[f64],
        qd: &[f64],
        ws: Option<Linearisation<'_>>,
    ) -> Result<qp::Rows, Violation> {
        let n = dims.len();
        let nv = h * n;
        // Rows as sparse (col, value) lists with a right-hand side: row·x ≤ b.
        let mut rows = qp::Rows::with_capacity(nv * 6, nv * 12);
        let traj: Vec<qp::Trajectory> = dims.iter().enumerate().map(|(j, d)| self.trajectory(d, q[j], qd[j])).collect();
        for s in 0..h {
            for (j, t) in traj.iter().enumerate() {
                t.push_step(&mut rows, s, |t| t * n + j);
            }
        }
        if let Some((lin, Some(kin), Some(state))) = ws {
            let nf = self.dims.len();
            // a chain dim's column in this problem (a part's dims are sorted)
            let col = |c: &Chain, ci: usize| match part {
                None => Ok(ci),
                Some(p) => p.dims.binary_search(&ci).map_err(|_| kinematics(c, "a chain joint outside its part")),
            };
            let chains: Vec<&Chain> = match part {
                None => self.chains.iter().collect(),
                Some(p) => p.chains.iter().filter_map(|&k| self.chains.get(k)).collect(),
            };
            for s in 0..h {
                for &c in &chains {
                    let full = Self::full_state(c, &lin[s * nf..(s + 1) * nf], state);
                    let pose = kin.fk(&c.name, &full).map_err(|e| kinematics(c, e))?;
                    let jac = kin.jacobian(&c.name, &full).map_err(|e| kinematics(c, e))?;
                    let nj = c.joints.len();
                    if jac.len() != 6 * nj {
                        return Err(kinematics(c, format!("jacobian has {} entries, expected {}", jac.len(), 6 * nj)));
                    }
                    for a in 0..3 {
                        // p + J (x − x_lin) ≤ max  and  ≥ min
                        let mut lhs = Vec::with_capacity(nj);
                        let mut jx = 0.0;
                        for (k, &(_, ci)) in c.joints.iter().enumerate() {
                            let jv = jac[a * nj + k];
                            lhs.push((s * n + col(c, ci)?, jv));
                            jx += jv * lin[s * nf + ci];
                        }
                        // the rows hold a box shrunk by a margin that absorbs the linearisation
                        // error, so the FK check against the true box passes in fewer solves
                        let m = WORKSPACE_MARGIN.min(0.25 * (c.aabb.max[a] - c.aabb.min[a]));
                        rows.push(lhs.iter().copied(), c.aabb.max[a] - m - pose.p[a] + jx);
                        rows.push(lhs.iter().map(|&(i, v)| (i, -v)), -(c.aabb.min[a] + m - pose.p[a] + jx));
                    }
                }
            }
        }
        Ok(rows)
    }
}

/// A kinematics failure of `chain`.
fn kinematics(chain: &Chain, e: impl std::fmt::Display) -> Violation {
    Violation::Kinematics { chain: chain.name.clone(), message: e.to_string() }
}

/// Workspace linearisation point: `(x_lin [H, n], kinematics, full native state)`.
type Linearisation<'a> = (&'a [f64], Option<&'a dyn Kinematics>, Option<&'a [f64]>);

/// Which QP solver a projection uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Solver {
    /// The dense dual active-set method of [`crate::qp`] (small per-joint problems).
    ActiveSet,
    /// clarabel's interior-point method (coupled problems; fallback of the active set).
    Clarabel,
}

/// Solves `min ½ Σ w (x − t)²` s.t. `rows` with clarabel.
fn solve_clarabel(rows: &qp::Rows, target: &[f64], weight: &[f64]) -> Result<Vec<f64>, SolveError> {
    {
        let nv = target.len();
        let m = rows.len();
        // CSC of A (m × nv).
        let mut cols: Vec<Vec<(usize, f64)>> = vec![Vec::new(); nv];
        for r in 0..m {
            for (c, v) in rows.row(r) {
                cols[c].push((r, v));
            }
        }
        let mut colptr = Vec::with_capacity(nv + 1);
        let mut rowval = Vec::new();
        let mut nzval = Vec::new();
        colptr.push(0);
        for col in &cols {
            for &(r, v) in col {
                rowval.push(r);
                nzval.push(v);
            }
            colptr.push(rowval.len());
        }
        let a = CscMatrix::new(m, nv, colptr, rowval, nzval);
        let b: Vec<f64> = (0..m).map(|r| rows.rhs(r)).collect();
        let p = CscMatrix::new(nv, nv, (0..=nv).collect(), (0..nv).collect(), weight.to_vec());
        let lin_q: Vec<f64> = target.iter().zip(weight).map(|(t, w)| -t * w).collect();
        let settings = DefaultSettingsBuilder::default()
            .verbose(false)
            .max_iter(50)
            .tol_gap_abs(1e-7)
            .tol_gap_rel(1e-7)
            .tol_feas(1e-8)
            .equilibrate_enable(false)
            .iterative_refinement_enable(false)
            .build()
            .map_err(|e| SolveError::Clarabel(format!("settings: {e:?}")))?;
        let cones = [NonnegativeConeT(m)];
        let mut solver = DefaultSolver::new(&p, &lin_q, &a, &b, &cones, settings)
            .map_err(|e| SolveError::Clarabel(format!("setup: {e:?}")))?;
        solver.solve();
        match solver.solution.status {
            SolverStatus::Solved | SolverStatus::AlmostSolved => Ok(solver.solution.x.clone()),
            other => Err(SolveError::Clarabel(format!("{other:?}"))),
        }
    }
}

impl SafetyProjector {
    /// The fallback: brake every joint at its acceleration limit to a stop, clamped to the box.
    pub fn decelerate(&self, q: &[f64], qd: &[f64], h: usize) -> Vec<f64> {
        let n = self.dims.len();
        let mut out = vec![0.0; h * n];
        for (j, d) in self.dims.iter().enumerate() {
            let mut x = q[j];
            let mut v = qd[j].clamp(-d.velocity, d.velocity);
            for s in 0..h {
                let dv = d.acceleration * self.dt * (1.0 - TIGHTEN);
                v = if v.abs() <= dv { 0.0 } else { v - dv * v.signum() };
                x += v * self.dt;
                x = x.clamp(d.lower, d.upper);
                out[s * n + j] = x;
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{DMatrix, DVector};

    fn limits(n: usize) -> Limits {
        Limits {
            dims: (0..n)
                .map(|j| DimLimit {
                    name: format!("j{j}"),
                    lower: -1.0 - 0.1 * j as f64,
                    upper: 1.0 + 0.2 * j as f64,
                    velocity: 1.5,
                    acceleration: 8.0,
                })
                .collect(),
            workspace: vec![],
        }
    }

    struct Rng(u64);
    impl Rng {
        fn u(&mut self) -> f64 {
            self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((self.0 >> 11) as f64) / ((1u64 << 53) as f64)
        }
        fn range(&mut self, lo: f64, hi: f64) -> f64 {
            lo + (hi - lo) * self.u()
        }
    }

    /// An independent dense ADMM solve (OSQP-style) of the same QP for comparison.
    fn admm(p: &SafetyProjector, target: &[f64], q: &[f64], qd: &[f64]) -> Vec<f64> {
        let n = p.dims.len();
        let h = target.len() / n;
        let nv = h * n;
        // Constraints l ≤ A x ≤ u, written densely.
        let mut a_rows: Vec<Vec<f64>> = Vec::new();
        let mut lo = Vec::new();
        let mut up = Vec::new();
        for s in 0..h {
            for (j, d) in p.dims.iter().enumerate() {
                let i = s * n + j;
                let mut r = vec![0.0; nv];
                r[i] = 1.0;
                a_rows.push(r);
                lo.push(d.lower);
                up.push(d.upper);
                let vb = d.velocity * p.dt;
                let mut r = vec![0.0; nv];
                r[i] = 1.0;
                let c = if s == 0 {
                    q[j]
                } else {
                    r[i - n] = -1.0;
                    0.0
                };
                a_rows.push(r);
                lo.push(c - vb);
                up.push(c + vb);
                let ab = d.acceleration * p.dt * p.dt;
                let mut r = vec![0.0; nv];
                r[i] = 1.0;
                let c = match s {
                    0 => 2.0 * q[j] - (q[j] - qd[j] * p.dt),
                    1 => {
                        r[i - n] = -2.0;
                        -q[j]
                    }
                    _ => {
                        r[i - n] = -2.0;
                        r[i - 2 * n] = 1.0;
                        0.0
                    }
                };
                a_rows.push(r);
                lo.push(c - ab);
                up.push(c + ab);
            }
        }
        let m = a_rows.len();
        let a = DMatrix::from_fn(m, nv, |r, c| a_rows[r][c]);
        let (rho, sigma) = (10.0, 1e-6);
        let kkt = DMatrix::identity(nv, nv) * (1.0 + sigma) + a.transpose() * &a * rho;
        let chol = kkt.cholesky().expect("spd");
        let t = DVector::from_column_slice(target);
        let mut x = t.clone();
        let mut z = &a * &x;
        let mut y = DVector::zeros(m);
        for _ in 0..20000 {
            let rhs = &t + &x * sigma + a.transpose() * (&z * rho - &y);
            x = chol.solve(&rhs);
            let ax = &a * &x;
            let zn = DVector::from_fn(m, |r, _| (ax[r] + y[r] / rho).clamp(lo[r], up[r]));
            y += (&ax - &zn) * rho;
            z = zn;
        }
        x.as_slice().to_vec()
    }

    #[test]
    fn equals_an_independent_qp_solve_on_feasible_cases() {
        let lim = limits(2);
        let mut p = SafetyProjector::from_limits(&lim, &SafetyConfig { dt: 0.1, ..Default::default() }).expect("p");
        let mut rng = Rng(5);
        let mut compared = 0;
        for _ in 0..20 {
            let q: Vec<f64> = (0..2).map(|_| rng.range(-0.5, 0.5)).collect();
            let raw: Vec<f64> = (0..8 * 2).map(|_| rng.range(-2.0, 2.0)).collect();
            let out = p.project(&NativeChunk { dim: 2, values: raw.clone() }, &q, None, None, None).expect("project");
            if !matches!(out.outcome, Outcome::Projected { .. }) {
                continue;
            }
            let target: Vec<f64> =
                raw.iter().enumerate().map(|(i, a)| a.clamp(lim.dims[i % 2].lower, lim.dims[i % 2].upper)).collect();
            let reference = admm(&p, &target, &q, &[0.0, 0.0]);
            for (a, b) in out.chunk.values.iter().zip(&reference) {
                assert!((a - b).abs() < 1e-4, "clarabel {a} vs ADMM {b}");
            }
            compared += 1;
        }
        assert!(compared >= 10, "only {compared} cases needed the QP");
    }

    #[test]
    fn parts_are_the_chains_that_share_dims() {
        let chain = |dims: &[usize]| Chain {
            name: String::new(),
            aabb: Aabb { min: [0.0; 3], max: [1.0; 3] },
            joints: dims.iter().map(|&d| (d, d)).collect(),
        };
        let parts = Part::of_chains(&[chain(&[0, 1, 2]), chain(&[4, 3]), chain(&[5, 2]), chain(&[6]), chain(&[3, 7])]);
        assert_eq!(
            parts,
            vec![
                Part { chains: vec![0, 2], dims: vec![0, 1, 2, 5] },
                Part { chains: vec![1, 4], dims: vec![3, 4, 7] },
                Part { chains: vec![3], dims: vec![6] },
            ]
        );
        assert!(Part::of_chains(&[]).is_empty());
    }

    #[test]
    fn the_coupled_problem_solved_part_by_part_equals_the_whole() {
        // Each robot's boxes shrunk to 4 cm around its end effectors, chunks that drift out of
        // them and drive the dims of no chain past their limits: the coupled problem solved part
        // by part (the dims of no chain kept at their per-joint optimum) has the objective of the
        // whole problem solved over every dim. mobile_bimanual: its two arms share
        // the torso (one part of 15 dims), its hands' 32 and its base's 3 are in no chain;
        // franka_dual: two arms, two parts.
        for (robot, parts, chain_dims) in [("mobile_bimanual", 1, 15), ("franka_dual", 2, 14), ("franka_droid", 1, 7)] {
            let emb = zima_embodiments::builtin::builtin(robot).expect(robot);
            let mut p = SafetyProjector::for_embodiment(&emb, &SafetyConfig::default()).expect("projector");
            let kin = emb.kinematics().expect("kinematics");
            let (h, n) = (8, p.dims.len());
            let in_part: Vec<usize> = p.parts.iter().flat_map(|part| part.dims.clone()).collect();
            assert_eq!((p.parts.len(), in_part.len()), (parts, chain_dims), "{robot}: parts and their dims");
            let mut rng = Rng(11);
            let mut binding = 0;
            for case in 0..8 {
                let q: Vec<f64> = p.dims.iter().map(|d| d.lower + (d.upper - d.lower) * rng.range(0.3, 0.7)).collect();
                let qd = vec![0.0; n];
                let mut state = vec![0.0; emb.state_names().len()];
                for c in &p.chains {
                    for &(si, ci) in &c.joints {
                        state[si] = q[ci];
                    }
                }
                let boxes: Vec<Aabb> = p
                    .chains
                    .iter()
                    .map(|c| {
                        let pose = kin.fk(&c.name, &SafetyProjector::full_state(c, &q, &state)).expect("fk");
                        Aabb { min: [0, 1, 2].map(|a| pose.p[a] - 0.02), max: [0, 1, 2].map(|a| pose.p[a] + 0.02) }
                    })
                    .collect();
                for (c, b) in p.chains.iter_mut().zip(boxes) {
                    c.aabb = b;
                }
                let drift: Vec<f64> = p.dims.iter().map(|d| rng.range(-0.4, 0.4) * d.velocity * p.dt).collect();
                let mut target = vec![0.0; h * n];
                for s in 0..h {
                    for (j, d) in p.dims.iter().enumerate() {
                        let t = if in_part.contains(&j) {
                            q[j] + drift[j] * (s + 1) as f64
                        } else {
                            rng.range(d.lower, d.upper)
                        };
                        target[s * n + j] = t.clamp(d.lower, d.upper);
                    }
                }
                let weight = vec![1.0; h * n];
                let raw = NativeChunk { dim: n, values: target.clone() };
                let sep = p.project_separable(Instant::now(), &raw, &target, &weight, &q, &qd);
                assert!(
                    matches!(sep.outcome, Outcome::Projected { .. } | Outcome::Unchanged),
                    "{robot} case {case}: {:?}",
                    sep.outcome
                );
                let base = sep.chunk.values;
                let ws = Some((base.as_slice(), Some(kin), Some(state.as_slice())));
                p.work_left.store(COUPLED_WORK, std::sync::atomic::Ordering::Relaxed);
                let parted = p.solve_coupled(Some(&base), &target, &weight, &q, &qd, ws, Solver::ActiveSet);
                // the whole problem by the same method over every dim, without a work budget
                p.work_left.store(u64::MAX, std::sync::atomic::Ordering::Relaxed);
                let whole = p.solve(&p.dims, None, &target, &weight, &q, &qd, ws, Solver::ActiveSet);
                let (parted, whole) = match (parted, whole) {
                    (Ok(a), Ok(b)) => (a, b),
                    // rows linearised far from the start can leave no point inside the box
                    (
                        Err(SolveError::ActiveSet(qp::QpError::Infeasible)),
                        Err(SolveError::ActiveSet(qp::QpError::Infeasible)),
                    ) => {
                        continue;
                    }
                    (a, b) => panic!("{robot} case {case}: parts {a:?}, whole {b:?}"),
                };
                p.check(&parted, &q, &qd).expect("inside the joint limits");
                for s in 0..h {
                    for j in (0..n).filter(|j| !in_part.contains(j)) {
                        assert_eq!(
                            parted[s * n + j],
                            base[s * n + j],
                            "{robot} case {case}: dim {j} of no chain moved"
                        );
                    }
                }
                let obj = |x: &[f64]| -> f64 { x.iter().zip(&target).map(|(x, t)| 0.5 * (x - t) * (x - t)).sum() };
                let (fp, fw, fb) = (obj(&parted), obj(&whole), obj(&base));
                assert!(
                    (fp - fw).abs() <= 1e-6 * (1.0 + fw),
                    "{robot} case {case}: objective {fp} (parts) vs {fw} (whole)"
                );
                let bound = (2.0 * ((fp - fw).abs() + 1e-6 * (1.0 + fw))).sqrt() + 1e-5;
                for (i, (x, y)) in parted.iter().zip(&whole).enumerate() {
                    assert!((x - y).abs() <= bound, "{robot} case {case}, value {i}: {x} vs {y} (bound {bound})");
                }
                if fp > fb + 1e-6 {
                    binding += 1;
                }
            }
            assert!(binding >= 4, "{robot}: only {binding} of 8 cases bound a box row");
        }
    }

    #[test]
    fn active_set_equals_clarabel_on_coupled_workspace_problems() {
        // The built-in Franka with its table-cell box and floor: chunks from poses around home
        // that lower and extend the arm at a constant velocity, so the linearised box rows bind.
        let emb = zima_embodiments::builtin::builtin("franka_droid").expect("franka_droid");
        let p = SafetyProjector::for_embodiment(&emb, &SafetyConfig::default()).expect("projector");
        let kin = emb.kinematics().expect("kinematics");
        let home = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785];
        let bias = [0.0, 0.06, 0.0, 0.05, 0.0, 0.0, 0.0];
        let (h, n) = (24, p.dims.len());
        let mut rng = Rng(5);
        let mut binding = 0;
        for case in 0..60 {
            let mut q: Vec<f64> = home.iter().map(|v| v + rng.range(-0.15, 0.15)).collect();
            let drift: Vec<f64> = bias.iter().map(|b| b + rng.range(-0.06, 0.06)).collect();
            let mut qd: Vec<f64> = drift.iter().map(|d| d / p.dt).collect();
            let mut state = q.clone();
            state.push(0.02);
            q.push(0.5);
            qd.push(0.0);
            let mut target = vec![0.0; h * n];
            for s in 0..h {
                for (j, d) in p.dims.iter().enumerate() {
                    let t = if j < 7 { q[j] + drift[j] * (s + 1) as f64 } else { 0.5 };
                    target[s * n + j] = t.clamp(d.lower, d.upper);
                }
            }
            let weight = vec![1.0; h * n];
            let ws = Some((target.as_slice(), Some(kin), Some(state.as_slice())));
            // each case a projection's coupled work budget of its own
            p.work_left.store(COUPLED_WORK, std::sync::atomic::Ordering::Relaxed);
            let a = p.solve(&p.dims, None, &target, &weight, &q, &qd, ws, Solver::ActiveSet);
            let c = p.solve(&p.dims, None, &target, &weight, &q, &qd, ws, Solver::Clarabel);
            match (a, c) {
                (Ok(a), Ok(c)) => {
                    let obj = |x: &[f64]| -> f64 { x.iter().zip(&target).map(|(x, t)| 0.5 * (x - t) * (x - t)).sum() };
                    let (fa, fc) = (obj(&a), obj(&c));
                    p.check(&a, &q, &qd).expect("active-set solution inside the joint limits");
                    assert!(fa <= fc + 1e-7 * (1.0 + fc), "case {case}: objective {fa} > clarabel {fc}");
                    let bound = (2.0 * ((fc - fa).max(0.0) + 1e-7 * (1.0 + fc))).sqrt() + 1e-6;
                    for (x, y) in a.iter().zip(&c) {
                        assert!((x - y).abs() <= bound, "case {case}: active set {x} vs clarabel {y} (bound {bound})");
                    }
                    if fa > 1e-6 {
                        binding += 1;
                    }
                }
                (Err(_), Err(_)) => {}
                (a, c) => panic!("case {case}: solvers disagree on feasibility: {a:?} vs {c:?}"),
            }
        }
        assert!(binding >= 20, "only {binding} of 60 chunks met the box");
    }

    #[test]
    fn active_set_equals_clarabel_on_per_joint_problems() {
        let lim = limits(1);
        let p = SafetyProjector::from_limits(&lim, &SafetyConfig { dt: 1.0 / 15.0, ..Default::default() }).expect("p");
        let mut rng = Rng(21);
        let (mut solved, mut infeasible) = (0, 0);
        for case in 0..400 {
            let h = 24;
            let q = [rng.range(-1.2, 1.2)];
            let qd = [rng.range(-2.0, 2.0)];
            let target: Vec<f64> =
                (0..h).map(|s| (q[0] + rng.range(-0.4, 0.4) * s as f64 * 0.3).clamp(-1.0, 1.0)).collect();
            let weight: Vec<f64> = (0..h).map(|_| if case % 7 == 0 { rng.range(1e-3, 2.0) } else { 1.0 }).collect();
            let a = p.solve(&lim.dims, None, &target, &weight, &q, &qd, None, Solver::ActiveSet);
            let c = p.solve(&lim.dims, None, &target, &weight, &q, &qd, None, Solver::Clarabel);
            match (a, c) {
                (Ok(a), Ok(c)) => {
                    // Same optimum: the active-set solution is feasible, no worse than
                    // clarabel's (interior point, tolerance 1e-7), and equal to it within 1e-4.
                    SafetyProjector::check_dims(&lim.dims, p.dt, &a, &q, &qd).expect("active-set solution feasible");
                    let obj = |x: &[f64]| -> f64 {
                        x.iter().zip(&target).zip(&weight).map(|((x, t), w)| 0.5 * w * (x - t) * (x - t)).sum()
                    };
                    let (fa, fc) = (obj(&a), obj(&c));
                    assert!(fa <= fc + 1e-7 * (1.0 + fc), "case {case}: objective {fa} > clarabel {fc}");
                    // Strong convexity: ‖c − a‖² ≤ 2 (f(c) − f(a)) / w_min when a is optimal.
                    let wmin = weight.iter().cloned().fold(f64::INFINITY, f64::min);
                    let bound = (2.0 * ((fc - fa).max(0.0) + 1e-7 * (1.0 + fc)) / wmin).sqrt() + 1e-6;
                    for (x, y) in a.iter().zip(&c) {
                        assert!((x - y).abs() <= bound, "case {case}: active set {x} vs clarabel {y} (bound {bound})");
                    }
                    solved += 1;
                }
                (Err(_), Err(_)) => infeasible += 1,
                (a, c) => panic!("case {case}: solvers disagree on feasibility: {a:?} vs {c:?}"),
            }
        }
        assert!(solved > 200 && infeasible > 0, "solved {solved}, infeasible {infeasible}");
    }

    #[test]
    fn never_outside_limits_over_random_and_adversarial_chunks() {
        let lim = limits(7);
        let mut p =
            SafetyProjector::from_limits(&lim, &SafetyConfig { dt: 1.0 / 15.0, ..Default::default() }).expect("p");
        let mut rng = Rng(11);
        let cases = std::env::var("ZIMA_SAFETY_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(100_000);
        let mut fallbacks = 0;
        let specials = [f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 1e300, -1e300, 0.0];
        for case in 0..cases {
            let h = 24;
            let q: Vec<f64> = (0..7)
                .map(|j| {
                    let d = &lim.dims[j];
                    if case % 17 == 0 {
                        rng.range(d.lower - 0.5, d.upper + 0.5)
                    } else {
                        rng.range(d.lower, d.upper)
                    }
                })
                .collect();
            let qd: Vec<f64> =
                (0..7).map(|_| if case % 5 == 0 { rng.range(-3.0, 3.0) } else { rng.range(-0.5, 0.5) }).collect();
            let raw: Vec<f64> = (0..h * 7)
                .map(|i| match case % 4 {
                    0 => specials[(rng.u() * specials.len() as f64) as usize % specials.len()],
                    1 => rng.range(-1e6, 1e6),
                    _ => q[i % 7] + rng.range(-0.3, 0.3) * (i / 7) as f64 * 0.2,
                })
                .collect();
            let out = p.project(&NativeChunk { dim: 7, values: raw }, &q, Some(&qd), None, None).expect("project");
            for (i, v) in out.chunk.values.iter().enumerate() {
                let d = &lim.dims[i % 7];
                assert!(v.is_finite() && *v >= d.lower && *v <= d.upper, "case {case}: {v} outside {d:?}");
            }
            // Outside the box by more than one step's travel: no feasible chunk exists.
            let dt = 1.0 / 15.0;
            let hopeless =
                q.iter().zip(&lim.dims).any(|(x, d)| *x < d.lower - d.velocity * dt || *x > d.upper + d.velocity * dt);
            match &out.outcome {
                Outcome::Fallback { .. } => fallbacks += 1,
                _ => p.check(&out.chunk.values, &q, &qd).expect("QP output within every limit"),
            }
            if hopeless {
                assert!(
                    matches!(out.outcome, Outcome::Fallback { .. }),
                    "case {case}: infeasible start must fall back"
                );
            }
        }
        assert!(fallbacks > 0 && fallbacks < cases, "fallbacks {fallbacks}");
    }

    #[test]
    fn unchanged_when_already_safe_and_holds_last_on_bad_state() {
        let lim = limits(2);
        let mut p = SafetyProjector::from_limits(&lim, &SafetyConfig { dt: 0.1, ..Default::default() }).expect("p");
        let q = [0.1, 0.2];
        assert!(matches!(
            p.project(&NativeChunk { dim: 2, values: vec![0.0; 4] }, &[f64::NAN, 0.0], None, None, None),
            Err(SafetyError::NoSafeCommand)
        ));
        let raw = NativeChunk { dim: 2, values: vec![0.1, 0.2, 0.11, 0.21] };
        let out = p.project(&raw, &q, None, None, None).expect("ok");
        assert_eq!(out.outcome, Outcome::Unchanged);
        assert_eq!(out.chunk.values, raw.values);
        let out = p.project(&raw, &[f64::NAN, 0.0], None, None, None).expect("held");
        assert_eq!(out.outcome, Outcome::Fallback { event: SafetyEvent::HeldLast });
        assert_eq!(out.chunk.values, vec![0.1, 0.2, 0.1, 0.2]);
        assert!(matches!(
            p.project(&NativeChunk { dim: 3, values: vec![0.0; 3] }, &q, None, None, None),
            Err(SafetyError::Dims { .. })
        ));
        let mut bad = lim.clone();
        bad.dims[0].velocity = f64::NAN;
        assert!(SafetyProjector::from_limits(&bad, &SafetyConfig::default()).is_err());
    }
}
