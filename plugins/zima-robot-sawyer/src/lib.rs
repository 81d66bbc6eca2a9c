//! Meta-World's Sawyer arm as a zima embodiment plugin (`sawyer_metaworld`).
//!
//! [Meta-World](https://github.com/Farama-Foundation/Metaworld) (MuJoCo) controls the Sawyer
//! through a mocap body: the hand's orientation is fixed, the policy moves the hand in
//! Cartesian space and opens or closes the two-finger gripper. There are no joint commands, so
//! this embodiment implements [`Embodiment`] directly instead of through a URDF mapping.
//!
//! # Native state (4 values) — Meta-World's own observation layout
//! `obs[0:4]` of the 39-D Meta-World observation, in this order ([`STATE_NAMES`]):
//! `hand_x, hand_y, hand_z` (the `hand` body position in the world frame, metres) and
//! `gripper_distance` (finger separation / 0.1 m clipped to `[0, 1]`: **1 = open**, 0 = closed).
//!
//! # Native action (4 values) — the absolute end-effector target
//! `target_x, target_y, target_z` (metres, world frame) and `gripper` (closing command in
//! `[0, 1]`: 0 = open, 1 = close). The environment itself takes a *delta*:
//! `a = (dx, dy, dz, effort)` with `dx·action_scale` added to the mocap position
//! (`action_scale = 0.01 m`, `a` clipped to `[-1, 1]`) and finger effort `effort ∈ [-1, 1]`
//! (+1 closes). The harness (`tests/metaworld`) converts at every control step:
//!
//! ```text
//! recording : target = hand + clip(a[0:3], -1, 1) · 0.01      gripper = (clip(a[3]) + 1) / 2
//! execution : a[0:3] = clip((target − hand) / 0.01, -1, 1)    a[3]    = 2 · gripper − 1
//! ```
//!
//! which round-trips the expert's actions exactly. The absolute target is what the unified
//! layout stores ([`Slot::LeftEef`] is an absolute pose), it survives the training clips'
//! zero-order-hold action sampling (a delta stream would not: a clip keeps `H` of the
//! `span` actions), and docs/design.md §1's chunk-relative transform turns it into the displacement from
//! the chunk's first state, which is what the model learns.
//!
//! # Unified layout (10 of 100 coordinates)
//! - [`Slot::LeftEef`] (9): the hand position and the rot6d of its **fixed** orientation, the
//!   mocap quaternion Meta-World writes at every step, `(w, x, y, z) = (1, 0, 1, 0)/√2` (a
//!   90° turn about the world y axis: the gripper points down). Meta-World has no rotation
//!   control, so the decoder ignores the rotation a model predicts.
//! - [`Slot::LeftGripper`] (1): closure `1 − gripper_distance` for states (0 = open, like every
//!   zima gripper), the closing command for actions.
//!
//! One arm is the *left* arm by convention (DROID's Franka does the same).
//!
//! # Cameras
//! `corner` → [`CameraRole::Exterior1`] (canvas row 0), `corner2` → [`CameraRole::Exterior2`]
//! (row 1), `gripperPOV` → [`CameraRole::Wrist`] (row 2); see [`CAMERAS`].
//!
//! # Control rate
//! MuJoCo timestep 2.5 ms × `frame_skip` 5 = 12.5 ms per step: 80 Hz.
//!
//! ```
//! use zima_core::{Embodiment, Registry};
//! let reg = Registry::with_plugins(vec![Box::new(zima_robot_sawyer::SawyerPlugin)]).unwrap();
//! assert_eq!(reg.names::<dyn Embodiment>(), ["sawyer_metaworld"]);
//! let e = zima_robot_sawyer::SawyerMetaWorld::new();
//! let s = e.encode_state(&[0.0, 0.6, 0.2, 1.0]).unwrap();
//! assert_eq!(s.mask.count(), 10);
//! assert_eq!(s.values[9], 0.0); // fully open
//! ```
#![warn(missing_docs)]
#![forbid(unsafe_code)]

use nalgebra::{Quaternion, Rotation3, UnitQuaternion};
use zima_core::embodiment::{
    check_native, Aabb, ActionKind, ActionSpec, DimLimit, Embodiment, EmbodimentError, Limits, NativeChunk,
};
use zima_core::geometry::rot6d_from_rotation;
use zima_core::observation::CameraRole;
use zima_core::plugin::{Plugin, Registry, RegistryError};
use zima_core::slots::{Mask, Slot, SlotUse, SLOT_DIM};
use zima_core::vectors::{ActionChunk, StateVec};

/// The registered component name.
pub const NAME: &str = "sawyer_metaworld";

/// Native state entries (Meta-World `obs[0:4]`).
pub const STATE_NAMES: [&str; 4] = ["hand_x", "hand_y", "hand_z", "gripper_distance"];

/// Meta-World camera names and the canvas role each is recorded and served under.
pub const CAMERAS: [(&str, CameraRole); 3] =
    [("corner", CameraRole::Exterior1), ("corner2", CameraRole::Exterior2), ("gripperPOV", CameraRole::Wrist)];

/// Control rate of Meta-World's environments (Hz): 2.5 ms × frame_skip 5.
pub const CONTROL_RATE_HZ: f64 = 80.0;

/// Metres the mocap moves per unit of Meta-World's delta action (`action_scale`).
pub const ACTION_SCALE: f64 = 0.01;

/// Meta-World's mocap bounds (`mocap_low`, `mocap_high`, metres): the reachable workspace.
pub const WORKSPACE: Aabb = Aabb { min: [-0.5, 0.4, 0.05], max: [0.5, 1.0, 0.5] };

/// The fixed hand orientation, Meta-World's mocap quaternion `(w, x, y, z) = (1, 0, 1, 0)/√2`.
pub fn hand_rotation() -> Rotation3<f64> {
    UnitQuaternion::from_quaternion(Quaternion::new(1.0, 0.0, 1.0, 0.0)).to_rotation_matrix()
}

/// The `sawyer_metaworld` embodiment (see the crate docs for the layouts).
#[derive(Debug, Clone)]
pub struct SawyerMetaWorld {
    rot6d: [f32; 6],
    mask: Mask,
}

impl Default for SawyerMetaWorld {
    fn default() -> Self {
        Self::new()
    }
}

impl SawyerMetaWorld {
    /// The embodiment.
    pub fn new() -> SawyerMetaWorld {
        let r = rot6d_from_rotation(&hand_rotation());
        let rot6d = [r[0] as f32, r[1] as f32, r[2] as f32, r[3] as f32, r[4] as f32, r[5] as f32];
        let mask = zima_core::slots::mask_of(&Self::uses());
        SawyerMetaWorld { rot6d, mask }
    }

    fn uses() -> Vec<SlotUse> {
        vec![SlotUse::full(Slot::LeftEef), SlotUse::full(Slot::LeftGripper)]
    }

    fn err(&self, message: impl Into<String>) -> EmbodimentError {
        EmbodimentError::Other { embodiment: NAME.into(), message: message.into() }
    }

    /// Writes `(x, y, z, gripper slot value)` into a 100-D row.
    fn write_row(&self, row: &mut [f32], p: &[f64], gripper_slot: f64) {
        let eef = Slot::LeftEef.range().start;
        for i in 0..3 {
            row[eef + i] = p[i] as f32;
        }
        row[eef + 3..eef + 9].copy_from_slice(&self.rot6d);
        row[Slot::LeftGripper.range().start] = gripper_slot as f32;
    }

    /// Reads `(x, y, z, gripper slot value)` from a 100-D row, checking the mask and finiteness.
    fn read_row(&self, row: &[f32], mask: Mask, what: &str) -> Result<[f64; 4], EmbodimentError> {
        if !self.mask.is_subset_of(mask) {
            return Err(self.err(format!("{what} lacks the left_eef / left_gripper coordinates")));
        }
        let eef = Slot::LeftEef.range().start;
        let g = Slot::LeftGripper.range().start;
        let out = [row[eef] as f64, row[eef + 1] as f64, row[eef + 2] as f64, row[g] as f64];
        if let Some(index) = out.iter().position(|v| !v.is_finite()) {
            return Err(EmbodimentError::NonFinite { embodiment: NAME.into(), what: "unified vector", index });
        }
        Ok(out)
    }
}

impl Embodiment for SawyerMetaWorld {
    fn name(&self) -> &str {
        NAME
    }

    fn slot_uses(&self) -> Vec<SlotUse> {
        Self::uses()
    }

    fn camera_roles(&self) -> Vec<CameraRole> {
        CAMERAS.iter().map(|(_, r)| *r).collect()
    }

    fn control_rate_hz(&self) -> f64 {
        CONTROL_RATE_HZ
    }

    fn state_names(&self) -> Vec<String> {
        STATE_NAMES.iter().map(|s| s.to_string()).collect()
    }

    fn action_spec(&self) -> ActionSpec {
        let mut dims: Vec<ActionKind> =
            (0..3).map(|coordinate| ActionKind::EefPose { chain: "hand".into(), coordinate, delta: false }).collect();
        dims.push(ActionKind::Gripper { gripper: "gripper".into() });
        ActionSpec { dims }
    }

    fn encode_state(&self, native: &[f64]) -> Result<StateVec, EmbodimentError> {
        check_native(NAME, "state", native, STATE_NAMES.len())?;
        let mut s = StateVec::zeros(self.mask);
        self.write_row(&mut s.values, &native[0..3], 1.0 - native[3]);
        Ok(s)
    }

    fn decode_state(&self, state: &StateVec) -> Result<Vec<f64>, EmbodimentError> {
        let [x, y, z, closure] = self.read_row(&state.values, state.mask, "state")?;
        Ok(vec![x, y, z, 1.0 - closure])
    }

    fn encode_actions(&self, native: &NativeChunk, current: &[f64]) -> Result<ActionChunk, EmbodimentError> {
        check_native(NAME, "current state", current, STATE_NAMES.len())?;
        if native.dim != 4 {
            return Err(EmbodimentError::Length {
                embodiment: NAME.into(),
                what: "action dimension",
                expected: 4,
                got: native.dim,
            });
        }
        let h = native.horizon();
        if h == 0 || native.values.len() != h * 4 {
            return Err(
                self.err(format!("action chunk has {} values, not a positive multiple of 4", native.values.len()))
            );
        }
        check_native(NAME, "action chunk", &native.values, h * 4)?;
        let mut c = ActionChunk::zeros(h, self.mask);
        for k in 0..h {
            let a = native.step(k);
            self.write_row(&mut c.values[k * SLOT_DIM..(k + 1) * SLOT_DIM], &a[0..3], a[3]);
        }
        Ok(c)
    }

    fn decode_actions(&self, chunk: &ActionChunk, current: &[f64]) -> Result<NativeChunk, EmbodimentError> {
        check_native(NAME, "current state", current, STATE_NAMES.len())?;
        let h = chunk.horizon();
        if h == 0 || chunk.values.len() != h * SLOT_DIM {
            return Err(
                self.err(format!("unified chunk has {} values, not a positive multiple of 100", chunk.values.len()))
            );
        }
        let mut values = Vec::with_capacity(h * 4);
        for k in 0..h {
            values.extend_from_slice(&self.read_row(chunk.step(k), chunk.mask, "action chunk")?);
        }
        Ok(NativeChunk { dim: 4, values })
    }

    fn limits(&self) -> Limits {
        // One action step moves the mocap at most `ACTION_SCALE` per axis: 0.8 m/s at 80 Hz,
        // reached within one step (64 m/s²).
        let v = ACTION_SCALE * CONTROL_RATE_HZ;
        let mut dims: Vec<DimLimit> = ["target_x", "target_y", "target_z"]
            .iter()
            .enumerate()
            .map(|(i, n)| DimLimit {
                name: n.to_string(),
                lower: WORKSPACE.min[i],
                upper: WORKSPACE.max[i],
                velocity: v,
                acceleration: v * CONTROL_RATE_HZ,
            })
            .collect();
        // The gripper command may jump from open to closed in one step.
        dims.push(DimLimit {
            name: "gripper".into(),
            lower: 0.0,
            upper: 1.0,
            velocity: CONTROL_RATE_HZ,
            acceleration: CONTROL_RATE_HZ * CONTROL_RATE_HZ,
        });
        Limits { dims, workspace: vec![("hand".into(), WORKSPACE)] }
    }
}

/// Registers the embodiment `sawyer_metaworld` (no configuration keys).
pub struct SawyerPlugin;

impl Plugin for SawyerPlugin {
    fn name(&self) -> &str {
        "zima-robot-sawyer"
    }

    fn build(&self, registry: &mut Registry) -> Result<(), RegistryError> {
        registry.register::<dyn Embodiment>(NAME, |params, _ctx| {
            params.check_keys(&[])?;
            Ok(Box::new(SawyerMetaWorld::new()) as Box<dyn Embodiment>)
        })
    }
}
