//! [`UrdfEmbodiment`]: an [`Embodiment`] built from a URDF and a [`SlotMapping`].
//!
//! # Native state
//! `[S]` f64, per arm (left first): its arm joints then its gripper driver joint (position in
//! rad/m); then hands (left, right), torso joints, base joints (or, for a declared base
//! controller, one entry `base_<channel>` per channel). [`Embodiment::state_names`] lists them.
//! Joints outside the mapping are held at their rest value (0 clamped into the limits); mimic
//! joints follow their target; coupled gripper joints follow the driver's opening.
//!
//! # Unified state
//! EEF slots = FK of each arm chain (xyz + rot6d, chain base frame); gripper = driver position
//! normalised to [0, 1] (0 = open, 1 = closed; not clamped, so out-of-range values round-trip);
//! arm/hand/torso/base slots = positions, in mapping order; unused tail coordinates masked.
//!
//! # Native actions ([`ActionMode`])
//! - `joint_position`: one target per state joint; grippers as openings in [0, 1].
//! - `joint_velocity`: one velocity per state joint (integrated at `1 / control_rate_hz` from the
//!   current state: `q_h = q_{h−1} + v_h dt`); grippers stay openings.
//! - `eef_pose`: per arm 9 values (xyz + rot6d, absolute, chain base frame) replacing its arm
//!   joints; the unified arm joints come from DLS IK seeded at the previous step (best effort).
//! - `eef_delta`: per arm 9 values: `p_h = p_{h−1} + Δp` (base frame), `R_h = ΔR · R_{h−1}`,
//!   starting from FK of the current state.
//!
//! Unified action chunks are absolute targets in the state layout; the trait's default
//! `encode_actions_relative` / `decode_actions_relative` apply docs/design.md §1's chunk-relative form.
//! With `decode_from = "eef"`, joint-commanded robots decode arm joints by IK of the EEF slot
//! (seeded at the previous step; best effort: a pose out of reach decodes to the joints of the
//! closest pose the damped-least-squares solve reaches, inside the joint limits — a policy's
//! target a few centimetres outside the arm's reach still moves the arm towards it, and the
//! runtime's safety projection bounds the command as usual).
//!
//! # Limits (for the runtime's safety projection)
//! One [`DimLimit`] per native action dimension: joint positions from the URDF (continuous
//! joints ±[`UNBOUNDED`]), velocity from the URDF (0 replaced by the descriptor defaults),
//! acceleration from URDF 1.2 or [`ACCEL_FACTOR`] × velocity. Velocity commands: `±velocity`.
//! Grippers: [0, 1]. EEF coordinates: the chain's workspace box for xyz, [−1, 1] for rot6d,
//! [`EEF_LINEAR_SPEED`] / [`EEF_ANGULAR_SPEED`]. Base controller channels: ±[`BASE_CHANNEL_LIMIT`].
//! Workspace boxes: from the mapping, else a reach box `±(Σ|link offsets| + prismatic travel)`
//! around the chain base.

use crate::descriptor::{JointKind, RobotDescriptor};
use crate::error::EmbodimentsError;
use crate::kinematics::{Chain, IkOptions};
use crate::mapping::{ActionMode, BaseAssign, DecodeFrom, Mapping, Side, SlotMapping};
use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use zima_core::embodiment::{
    check_native, Aabb, ActionKind, ActionSpec, DimLimit, Embodiment, EmbodimentError, JointTarget, Kinematics, Limits,
    NativeChunk,
};
use zima_core::geometry::Pose;
use zima_core::observation::CameraRole;
use zima_core::slots::{Mask, Slot, SlotUse, SLOT_DIM};
use zima_core::vectors::{ActionChunk, StateVec};

/// Stand-in for an unbounded position limit in [`DimLimit`] (JSON has no infinity).
pub const UNBOUNDED: f64 = 1.0e6;
/// Acceleration limit = this × velocity limit when the URDF gives none (1/s).
pub const ACCEL_FACTOR: f64 = 10.0;
/// Default EEF linear speed limit (m/s).
pub const EEF_LINEAR_SPEED: f64 = 1.0;
/// Default EEF rot6d-coordinate rate limit (1/s).
pub const EEF_ANGULAR_SPEED: f64 = 3.0;
/// Default |value| bound of a base controller channel (m/s or rad/s).
pub const BASE_CHANNEL_LIMIT: f64 = 1.0;

/// Where a native state entry lives in the unified vector.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Target {
    /// A joint position (movable index) at a coordinate.
    Joint { movable: usize, coord: usize },
    /// A gripper driver (gripper index) at a coordinate.
    Gripper { gripper: usize, coord: usize },
    /// A base controller channel at a coordinate.
    Channel { coord: usize },
}

impl Target {
    fn coord(self) -> usize {
        match self {
            Target::Joint { coord, .. } | Target::Gripper { coord, .. } | Target::Channel { coord } => coord,
        }
    }
}

/// One native action dimension.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Dim {
    /// Position-like: the state entry's target (gripper: opening).
    Position { state: usize },
    /// Velocity of a state entry.
    Velocity { state: usize },
    /// EEF coordinate of arm `arm`.
    Eef { arm: usize, coord: usize },
}

/// An arm chain with its state wiring.
#[derive(Debug, Clone)]
struct ArmChain {
    side: Side,
    chain: Chain,
    /// Chain variable → native state index (None: held at rest).
    var_state: Vec<Option<usize>>,
    /// Chain variable is one of this arm's joints (IK moves it).
    free: Vec<bool>,
}

/// A robot built from a URDF descriptor and a slot mapping. See the module docs.
#[derive(Debug, Clone)]
pub struct UrdfEmbodiment {
    desc: RobotDescriptor,
    map: SlotMapping,
    arms: Vec<ArmChain>,
    targets: Vec<Target>,
    state_names: Vec<String>,
    dims: Vec<Dim>,
    rest: Vec<f64>,
    ik: IkOptions,
    mask: Mask,
}

fn err(name: &str, e: EmbodimentsError) -> EmbodimentError {
    e.into_embodiment(name)
}

impl UrdfEmbodiment {
    /// From URDF text and an optional mapping.
    pub fn from_urdf_str(urdf: &str, mapping: Option<&Mapping>) -> Result<UrdfEmbodiment, EmbodimentsError> {
        let desc = RobotDescriptor::from_urdf_str(urdf)?;
        let map = SlotMapping::resolve(&desc, mapping)?;
        UrdfEmbodiment::new(desc, map)
    }

    /// From a URDF file and an optional mapping file.
    pub fn from_files(
        urdf: &std::path::Path,
        mapping: Option<&std::path::Path>,
    ) -> Result<UrdfEmbodiment, EmbodimentsError> {
        let desc = RobotDescriptor::from_urdf_file(urdf)?;
        let m = mapping.map(Mapping::from_file).transpose()?;
        let map = SlotMapping::resolve(&desc, m.as_ref())?;
        UrdfEmbodiment::new(desc, map)
    }

    /// From a descriptor and a resolved mapping.
    pub fn new(desc: RobotDescriptor, map: SlotMapping) -> Result<UrdfEmbodiment, EmbodimentsError> {
        let mut targets = Vec::new();
        let mut state_names = Vec::new();
        let mv = |j: usize| {
            desc.joints[j]
                .movable_index
                .ok_or_else(|| EmbodimentsError::Unknown { kind: "movable joint", name: desc.joints[j].name.clone() })
        };
        for a in &map.arms {
            for (k, &j) in a.joints.iter().enumerate() {
                targets.push(Target::Joint { movable: mv(j)?, coord: a.side.arm().range().start + k });
                state_names.push(desc.joints[j].name.clone());
            }
            if let Some(gi) = map.grippers.iter().position(|g| g.side == a.side) {
                let g = &map.grippers[gi];
                targets.push(Target::Gripper { gripper: gi, coord: a.side.gripper().range().start });
                state_names.push(desc.joints[g.driver].name.clone());
            }
        }
        // Grippers on a side without an arm.
        for (gi, g) in map.grippers.iter().enumerate() {
            if !map.arms.iter().any(|a| a.side == g.side) {
                targets.push(Target::Gripper { gripper: gi, coord: g.side.gripper().range().start });
                state_names.push(desc.joints[g.driver].name.clone());
            }
        }
        for h in &map.hands {
            for (k, &j) in h.joints.iter().enumerate() {
                targets.push(Target::Joint { movable: mv(j)?, coord: h.side.hand().range().start + k });
                state_names.push(desc.joints[j].name.clone());
            }
        }
        for (k, &j) in map.torso.iter().enumerate() {
            targets.push(Target::Joint { movable: mv(j)?, coord: Slot::Torso.range().start + k });
            state_names.push(desc.joints[j].name.clone());
        }
        match &map.base {
            BaseAssign::Joints(js) => {
                for (k, &j) in js.iter().enumerate() {
                    targets.push(Target::Joint { movable: mv(j)?, coord: Slot::Base.range().start + k });
                    state_names.push(desc.joints[j].name.clone());
                }
            }
            BaseAssign::Controller { channels, .. } => {
                for (k, c) in channels.iter().enumerate() {
                    targets.push(Target::Channel { coord: Slot::Base.range().start + k });
                    state_names.push(format!("base_{c}"));
                }
            }
            BaseAssign::None => {}
        }
        let mut arms = Vec::new();
        for a in &map.arms {
            let name = format!("{}_arm", a.side.name());
            let chain = Chain::new(&desc, &name, &desc.links[a.base_link].name, &desc.links[a.tip_link].name)?;
            let var_state = chain
                .vars()
                .iter()
                .map(|&m| targets.iter().position(|t| matches!(t, Target::Joint { movable, .. } if *movable == m)))
                .collect();
            let free = chain
                .vars()
                .iter()
                .map(|&m| a.joints.iter().any(|&j| desc.joints[j].movable_index == Some(m)))
                .collect();
            arms.push(ArmChain { side: a.side, chain, var_state, free });
        }
        let mut dims = Vec::new();
        let eef_mode = matches!(map.action, ActionMode::EefPose | ActionMode::EefDelta);
        let arm_state: Vec<usize> = (0..targets.len())
            .filter(|&i| matches!(targets[i], Target::Joint { coord, .. } if Slot::LeftArm.range().contains(&coord) || Slot::RightArm.range().contains(&coord)))
            .collect();
        for (i, t) in targets.iter().enumerate() {
            if eef_mode && arm_state.contains(&i) {
                // The first arm joint of an arm stands for its 9 EEF dims.
                let coord = t.coord();
                let side = if Slot::LeftArm.range().contains(&coord) { Side::Left } else { Side::Right };
                if coord == side.arm().range().start {
                    let ai = arms.iter().position(|a| a.side == side).ok_or_else(|| EmbodimentsError::BadChain {
                        chain: side.name().into(),
                        message: "no chain".into(),
                    })?;
                    for c in 0..9 {
                        dims.push(Dim::Eef { arm: ai, coord: c });
                    }
                }
                continue;
            }
            let velocity = map.action == ActionMode::JointVelocity && matches!(t, Target::Joint { .. });
            dims.push(if velocity { Dim::Velocity { state: i } } else { Dim::Position { state: i } });
        }
        let rest = desc
            .movable
            .iter()
            .map(|&j| {
                let l = desc.joints[j].limits;
                0.0f64.clamp(l.lower.min(l.upper), l.upper.max(l.lower))
            })
            .collect();
        let mask = map.mask();
        Ok(UrdfEmbodiment { desc, map, arms, targets, state_names, dims, rest, ik: IkOptions::default(), mask })
    }

    /// The descriptor.
    pub fn descriptor(&self) -> &RobotDescriptor {
        &self.desc
    }

    /// The resolved slot mapping.
    pub fn mapping(&self) -> &SlotMapping {
        &self.map
    }

    /// Renames the embodiment (the registry name).
    pub fn with_name(mut self, name: &str) -> UrdfEmbodiment {
        self.map.name = name.into();
        self
    }

    /// Sets camera roles.
    pub fn with_cameras(mut self, cameras: Vec<CameraRole>) -> UrdfEmbodiment {
        self.map.cameras = cameras;
        self
    }

    /// The compiled chain of arm `side`.
    pub fn chain(&self, side: Side) -> Option<&Chain> {
        self.arms.iter().find(|a| a.side == side).map(|a| &a.chain)
    }

    /// Full movable-joint vector for a native state (rest values, mapping, coupling, mimic).
    pub fn full_joints(&self, native: &[f64]) -> Vec<f64> {
        let mut q = self.rest.clone();
        for (i, t) in self.targets.iter().enumerate() {
            let v = native.get(i).copied().unwrap_or(0.0);
            match *t {
                Target::Joint { movable, .. } => q[movable] = v,
                Target::Gripper { gripper, .. } => {
                    let g = &self.map.grippers[gripper];
                    if let Some(m) = self.desc.joints[g.driver].movable_index {
                        q[m] = v;
                    }
                    let open = g.normalise(v);
                    for &(j, o, c) in &g.coupled {
                        if let Some(m) = self.desc.joints[j].movable_index {
                            q[m] = o + open * (c - o);
                        }
                    }
                }
                Target::Channel { .. } => {}
            }
        }
        self.desc.apply_mimic(&mut q, None);
        q
    }

    fn chain_vars(&self, arm: &ArmChain, full: &[f64]) -> Vec<f64> {
        arm.chain.vars().iter().map(|&m| full[m]).collect()
    }

    /// EEF pose of each arm for a native state.
    fn eef_poses(&self, native: &[f64]) -> Vec<Isometry3<f64>> {
        let full = self.full_joints(native);
        self.arms.iter().map(|a| a.chain.fk_unchecked(&self.chain_vars(a, &full))).collect()
    }

    /// Unified values (f64) of a native state.
    fn unify(&self, native: &[f64]) -> [f64; SLOT_DIM] {
        let mut out = [0.0; SLOT_DIM];
        for (i, t) in self.targets.iter().enumerate() {
            out[t.coord()] = match *t {
                Target::Gripper { gripper, .. } => self.map.grippers[gripper].normalise(native[i]),
                _ => native[i],
            };
        }
        for (a, pose) in self.arms.iter().zip(self.eef_poses(native)) {
            write_pose(&pose, &mut out[a.side.eef().range()]);
        }
        out
    }

    fn to_state(&self, v: &[f64; SLOT_DIM]) -> StateVec {
        let mut vals = [0.0f32; SLOT_DIM];
        for (o, x) in vals.iter_mut().zip(v) {
            *o = *x as f32;
        }
        StateVec::new(vals, self.mask)
    }

    /// Native state from unified values (EEF slots ignored: they are derived).
    fn native_of(&self, v: &[f32]) -> Vec<f64> {
        self.targets
            .iter()
            .map(|t| {
                let x = v[t.coord()] as f64;
                match *t {
                    Target::Gripper { gripper, .. } => self.map.grippers[gripper].denormalise(x),
                    _ => x,
                }
            })
            .collect()
    }

    fn dt(&self) -> f64 {
        1.0 / self.map.control_rate_hz
    }

    /// Solves IK for arm `ai` to `target`, writing the arm joints into `state` (seeded from it).
    fn ik_into(
        &self,
        ai: usize,
        target: &Isometry3<f64>,
        state: &mut [f64],
        strict: bool,
    ) -> Result<(), EmbodimentsError> {
        let a = &self.arms[ai];
        let full = self.full_joints(state);
        let seed = self.chain_vars(a, &full);
        let q = if strict {
            a.chain.ik(target, &seed, Some(&a.free), &self.ik)?
        } else {
            // following a trajectory: stay on the seed's branch (no restarts)
            a.chain.ik_near(target, &seed, Some(&a.free), &self.ik)?.0
        };
        for (k, s) in a.var_state.iter().enumerate() {
            if let (Some(s), true) = (s, a.free[k]) {
                state[*s] = q[k];
            }
        }
        Ok(())
    }

    fn workspace_box(&self, a: &ArmChain) -> Aabb {
        if let Some(b) = self.map.workspace.get(&a.chain.name) {
            let (min, max) = b.effective();
            return Aabb { min, max };
        }
        let (Some(b), Some(t)) = (self.desc.link(&a.chain.base_link), self.desc.link(&a.chain.tip_link)) else {
            return Aabb { min: [-UNBOUNDED; 3], max: [UNBOUNDED; 3] };
        };
        let mut reach = 0.1;
        for &j in self.desc.path(b, t).unwrap_or_default().iter() {
            let jt = &self.desc.joints[j];
            reach += jt.origin.translation.vector.norm();
            if jt.kind == JointKind::Prismatic {
                reach += jt.limits.upper.abs().max(jt.limits.lower.abs()).min(UNBOUNDED);
            }
        }
        Aabb { min: [-reach; 3], max: [reach; 3] }
    }

    fn joint_limit(&self, name: &str, movable: usize, velocity_cmd: bool) -> DimLimit {
        let l = self.desc.joints[self.desc.movable[movable]].limits;
        let acc = if l.acceleration.is_finite() { l.acceleration } else { ACCEL_FACTOR * l.velocity };
        if velocity_cmd {
            DimLimit {
                name: name.into(),
                lower: -l.velocity,
                upper: l.velocity,
                velocity: acc,
                acceleration: ACCEL_FACTOR * acc,
            }
        } else {
            DimLimit {
                name: name.into(),
                lower: l.lower.max(-UNBOUNDED),
                upper: l.upper.min(UNBOUNDED),
                velocity: l.velocity,
                acceleration: acc,
            }
        }
    }
}

fn write_pose(p: &Isometry3<f64>, out: &mut [f64]) {
    let pose = Pose { p: p.translation.vector, r: p.rotation.to_rotation_matrix() };
    pose.write_slot_values(out);
}

fn read_pose(v: &[f64]) -> Result<Isometry3<f64>, EmbodimentsError> {
    let p = Pose::from_slot_values(v)
        .map_err(|e| EmbodimentsError::BadChain { chain: "eef".into(), message: e.to_string() })?;
    Ok(Isometry3::from_parts(Translation3::from(p.p), UnitQuaternion::from_rotation_matrix(&p.r)))
}

impl Kinematics for UrdfEmbodiment {
    fn chains(&self) -> Vec<String> {
        self.arms.iter().map(|a| a.chain.name.clone()).collect()
    }

    fn chain_joints(&self, chain: &str) -> Option<Vec<usize>> {
        let a = self.arms.iter().find(|a| a.chain.name == chain)?;
        Some(a.var_state.iter().flatten().copied().collect())
    }

    fn fk(&self, chain: &str, q: &[f64]) -> Result<Pose<f64>, EmbodimentError> {
        check_native(self.name(), "native state", q, self.targets.len())?;
        let a = self
            .arms
            .iter()
            .find(|a| a.chain.name == chain)
            .ok_or_else(|| err(self.name(), EmbodimentsError::Unknown { kind: "chain", name: chain.into() }))?;
        let full = self.full_joints(q);
        let t = a.chain.fk_unchecked(&self.chain_vars(a, &full));
        Ok(Pose { p: t.translation.vector, r: t.rotation.to_rotation_matrix() })
    }

    fn jacobian(&self, chain: &str, q: &[f64]) -> Result<Vec<f64>, EmbodimentError> {
        check_native(self.name(), "native state", q, self.targets.len())?;
        let a = self
            .arms
            .iter()
            .find(|a| a.chain.name == chain)
            .ok_or_else(|| err(self.name(), EmbodimentsError::Unknown { kind: "chain", name: chain.into() }))?;
        let full = self.full_joints(q);
        let j = a.chain.jacobian(&self.chain_vars(a, &full)).map_err(|e| err(self.name(), e))?;
        let n = a.chain.dof();
        let cols: Vec<usize> = (0..n).filter(|&k| a.var_state[k].is_some()).collect();
        let mut out = Vec::with_capacity(6 * cols.len());
        for r in 0..6 {
            for &c in &cols {
                out.push(j[r * n + c]);
            }
        }
        Ok(out)
    }
}

impl Embodiment for UrdfEmbodiment {
    fn name(&self) -> &str {
        &self.map.name
    }

    fn slot_uses(&self) -> Vec<SlotUse> {
        self.map.slot_uses()
    }

    fn mask(&self) -> Mask {
        self.mask
    }

    fn camera_roles(&self) -> Vec<CameraRole> {
        self.map.cameras.clone()
    }

    fn control_rate_hz(&self) -> f64 {
        self.map.control_rate_hz
    }

    fn state_names(&self) -> Vec<String> {
        self.state_names.clone()
    }

    fn action_spec(&self) -> ActionSpec {
        let delta = self.map.action == ActionMode::EefDelta;
        let dims = self
            .dims
            .iter()
            .map(|d| match *d {
                Dim::Eef { arm, coord } => {
                    ActionKind::EefPose { chain: self.arms[arm].chain.name.clone(), coordinate: coord, delta }
                }
                Dim::Velocity { state } => ActionKind::JointVelocity { joint: self.state_names[state].clone() },
                Dim::Position { state } => match self.targets[state] {
                    Target::Gripper { gripper, .. } => {
                        ActionKind::Gripper { gripper: self.map.grippers[gripper].side.gripper().name().into() }
                    }
                    Target::Channel { .. } => ActionKind::Base { channel: self.state_names[state].clone() },
                    Target::Joint { .. } => ActionKind::JointPosition { joint: self.state_names[state].clone() },
                },
            })
            .collect();
        ActionSpec { dims }
    }

    fn encode_state(&self, native: &[f64]) -> Result<StateVec, EmbodimentError> {
        check_native(self.name(), "native state", native, self.targets.len())?;
        Ok(self.to_state(&self.unify(native)))
    }

    fn decode_state(&self, state: &StateVec) -> Result<Vec<f64>, EmbodimentError> {
        state.check_finite().map_err(|e| err(self.name(), EmbodimentsError::JointsJson { message: e.to_string() }))?;
        Ok(self.native_of(&state.values))
    }

    fn encode_actions(&self, native: &NativeChunk, current: &[f64]) -> Result<ActionChunk, EmbodimentError> {
        check_native(self.name(), "native state", current, self.targets.len())?;
        let a = self.dims.len();
        if native.dim != a || native.values.is_empty() || !native.values.len().is_multiple_of(a.max(1)) {
            return Err(EmbodimentError::Length {
                embodiment: self.name().into(),
                what: "native action chunk",
                expected: a,
                got: native.dim,
            });
        }
        check_native(self.name(), "native action chunk", &native.values, native.values.len())?;
        let h_n = native.horizon();
        let mut chunk = ActionChunk::zeros(h_n, self.mask);
        let mut prev = current.to_vec();
        let mut prev_pose = self.eef_poses(current);
        let dt = self.dt();
        for h in 0..h_n {
            let step = native.step(h);
            let mut s = prev.clone();
            let mut eef_vals: Vec<[f64; 9]> = vec![[0.0; 9]; self.arms.len()];
            for (k, d) in self.dims.iter().enumerate() {
                match *d {
                    Dim::Position { state } => {
                        s[state] = match self.targets[state] {
                            Target::Gripper { gripper, .. } => self.map.grippers[gripper].denormalise(step[k]),
                            _ => step[k],
                        }
                    }
                    Dim::Velocity { state } => s[state] = prev[state] + step[k] * dt,
                    Dim::Eef { arm, coord } => eef_vals[arm][coord] = step[k],
                }
            }
            let mut poses = Vec::new();
            if matches!(self.map.action, ActionMode::EefPose | ActionMode::EefDelta) {
                for (ai, v) in eef_vals.iter().enumerate() {
                    let cmd = read_pose(v).map_err(|e| err(self.name(), e))?;
                    let target = if self.map.action == ActionMode::EefDelta {
                        Isometry3::from_parts(
                            Translation3::from(prev_pose[ai].translation.vector + cmd.translation.vector),
                            cmd.rotation * prev_pose[ai].rotation,
                        )
                    } else {
                        cmd
                    };
                    self.ik_into(ai, &target, &mut s, false).map_err(|e| err(self.name(), e))?;
                    poses.push(target);
                }
            }
            let mut u = self.unify(&s);
            for (ai, p) in poses.iter().enumerate() {
                write_pose(p, &mut u[self.arms[ai].side.eef().range()]);
            }
            if !poses.is_empty() {
                prev_pose = poses;
            }
            for (o, x) in chunk.step_mut(h).iter_mut().zip(u) {
                *o = x as f32;
            }
            prev = s;
        }
        chunk.zero_masked();
        Ok(chunk)
    }

    fn decode_actions(&self, chunk: &ActionChunk, current: &[f64]) -> Result<NativeChunk, EmbodimentError> {
        check_native(self.name(), "native state", current, self.targets.len())?;
        if chunk.values.len() != chunk.horizon() * SLOT_DIM {
            return Err(EmbodimentError::Length {
                embodiment: self.name().into(),
                what: "action chunk",
                expected: chunk.horizon() * SLOT_DIM,
                got: chunk.values.len(),
            });
        }
        chunk.check_finite().map_err(|e| err(self.name(), EmbodimentsError::JointsJson { message: e.to_string() }))?;
        let a = self.dims.len();
        let mut out = Vec::with_capacity(chunk.horizon() * a);
        let mut prev = current.to_vec();
        let mut prev_pose = self.eef_poses(current);
        let dt = self.dt();
        let ik_decode = self.map.decode_from == DecodeFrom::Eef
            && matches!(self.map.action, ActionMode::JointPosition | ActionMode::JointVelocity);
        for h in 0..chunk.horizon() {
            let step = chunk.step(h);
            let mut s = self.native_of(step);
            let mut poses = Vec::with_capacity(self.arms.len());
            for ai in 0..self.arms.len() {
                let r = self.arms[ai].side.eef().range();
                let v: Vec<f64> = step[r].iter().map(|&x| x as f64).collect();
                poses.push(read_pose(&v).map_err(|e| err(self.name(), e))?);
            }
            if ik_decode && chunk.step_mask.get(h).copied().unwrap_or(false) {
                for (ai, p) in poses.iter().enumerate() {
                    let mut seeded = prev.clone();
                    // best effort: a predicted pose slightly out of reach gives the closest reachable one
                    self.ik_into(ai, p, &mut seeded, false).map_err(|e| err(self.name(), e))?;
                    let arm = &self.arms[ai];
                    for (k, st) in arm.var_state.iter().enumerate() {
                        if let (Some(st), true) = (st, arm.free[k]) {
                            s[*st] = seeded[*st];
                        }
                    }
                }
            }
            for d in &self.dims {
                out.push(match *d {
                    Dim::Position { state } => match self.targets[state] {
                        Target::Gripper { coord, .. } => step[coord] as f64,
                        _ => s[state],
                    },
                    Dim::Velocity { state } => (s[state] - prev[state]) / dt,
                    Dim::Eef { arm, coord } => {
                        let p = if self.map.action == ActionMode::EefDelta {
                            Isometry3::from_parts(
                                Translation3::from(poses[arm].translation.vector - prev_pose[arm].translation.vector),
                                poses[arm].rotation * prev_pose[arm].rotation.inverse(),
                            )
                        } else {
                            poses[arm]
                        };
                        let mut v = [0.0; 9];
                        write_pose(&p, &mut v);
                        v[coord]
                    }
                });
            }
            prev = s;
            prev_pose = poses;
        }
        Ok(NativeChunk { dim: a, values: out })
    }

    fn joint_targets(&self) -> Option<Vec<JointTarget>> {
        self.dims
            .iter()
            .map(|d| match *d {
                Dim::Position { state } => match self.targets[state] {
                    Target::Joint { .. } => Some(JointTarget::identity(&self.state_names[state])),
                    Target::Gripper { gripper, .. } => {
                        let g = &self.map.grippers[gripper];
                        Some(JointTarget {
                            joint: self.desc.joints[g.driver].name.clone(),
                            offset: g.open,
                            scale: g.closed - g.open,
                        })
                    }
                    Target::Channel { .. } => None,
                },
                Dim::Velocity { .. } | Dim::Eef { .. } => None,
            })
            .collect()
    }

    fn limits(&self) -> Limits {
        let mut dims = Vec::with_capacity(self.dims.len());
        for d in &self.dims {
            dims.push(match *d {
                Dim::Position { state } | Dim::Velocity { state } => {
                    let name = &self.state_names[state];
                    match self.targets[state] {
                        Target::Joint { movable, .. } => {
                            self.joint_limit(name, movable, matches!(d, Dim::Velocity { .. }))
                        }
                        Target::Gripper { gripper, .. } => {
                            let g = &self.map.grippers[gripper];
                            let v = self.desc.joints[g.driver].limits.velocity / (g.closed - g.open).abs().max(1e-9);
                            DimLimit {
                                name: g.side.gripper().name().into(),
                                lower: 0.0,
                                upper: 1.0,
                                velocity: v,
                                acceleration: ACCEL_FACTOR * v,
                            }
                        }
                        Target::Channel { .. } => DimLimit {
                            name: name.clone(),
                            lower: -BASE_CHANNEL_LIMIT,
                            upper: BASE_CHANNEL_LIMIT,
                            velocity: BASE_CHANNEL_LIMIT * ACCEL_FACTOR,
                            acceleration: BASE_CHANNEL_LIMIT * ACCEL_FACTOR * ACCEL_FACTOR,
                        },
                    }
                }
                Dim::Eef { arm, coord } => {
                    let a = &self.arms[arm];
                    let name = format!("{}[{coord}]", a.chain.name);
                    if coord < 3 {
                        let b = self.workspace_box(a);
                        DimLimit {
                            name,
                            lower: b.min[coord],
                            upper: b.max[coord],
                            velocity: EEF_LINEAR_SPEED,
                            acceleration: ACCEL_FACTOR * EEF_LINEAR_SPEED,
                        }
                    } else {
                        DimLimit {
                            name,
                            lower: -1.0,
                            upper: 1.0,
                            velocity: EEF_ANGULAR_SPEED,
                            acceleration: ACCEL_FACTOR * EEF_ANGULAR_SPEED,
                        }
                    }
                }
            });
        }
        let workspace = self.arms.iter().map(|a| (a.chain.name.clone(), self.workspace_box(a))).collect();
        Limits { dims, workspace }
    }

    fn kinematics(&self) -> Option<&dyn Kinematics> {
        if self.arms.is_empty() {
            None
        } else {
            Some(self)
        }
    }

    fn shared_kinematics(&self) -> Option<std::sync::Arc<dyn Kinematics>> {
        if self.arms.is_empty() {
            None
        } else {
            Some(std::sync::Arc::new(self.clone()))
        }
    }
}
