//! The `Embodiment` trait: a robot's native state/action ⇄ the unified 100-D layout.
//!
//! An embodiment declares which slots it uses ([`Embodiment::slot_uses`] → its mask), its camera
//! roles, its native state layout (joint names) and native action layout ([`ActionSpec`]), and
//! its limits for the runtime's safety projection. Implementations live in `zima-embodiments`
//! (built from URDFs) and in plugin crates.
//!
//! # Shapes
//! - native state: `[S]` f64 in the order of [`Embodiment::state_names`] (joint positions,
//!   radians/metres; base pose channels where the robot has a mobile base).
//! - native action chunk: [`NativeChunk`] `[H, A]` in the order of [`Embodiment::action_spec`].
//! - unified: [`StateVec`] `[100]` + mask, [`ActionChunk`] `[H, 100]` + masks, absolute
//!   physical units; [`Embodiment::encode_actions_relative`] applies docs/design.md §1's chunk-relative
//!   transform on top.

use crate::geometry::{decode_chunk_relative, encode_chunk_relative, GeometryError, Pose};
use crate::observation::CameraRole;
use crate::slots::{mask_of, Mask, SlotUse};
use crate::vectors::{ActionChunk, StateVec};
use serde::{Deserialize, Serialize};

/// Errors of embodiment mappings.
#[derive(Debug, thiserror::Error)]
pub enum EmbodimentError {
    /// A native vector had the wrong length.
    #[error("{embodiment}: {what} has {got} values, expected {expected}")]
    Length {
        /// Embodiment name.
        embodiment: String,
        /// Which vector.
        what: &'static str,
        /// Expected length.
        expected: usize,
        /// Actual length.
        got: usize,
    },
    /// A value was NaN or infinite.
    #[error("{embodiment}: non-finite {what} at index {index}")]
    NonFinite {
        /// Embodiment name.
        embodiment: String,
        /// Which vector.
        what: &'static str,
        /// Index of the value.
        index: usize,
    },
    /// Geometry failed (e.g. a missing anchor slot).
    #[error("{0}")]
    Geometry(#[from] GeometryError),
    /// Inverse kinematics did not converge where the decoder needed it.
    #[error("{embodiment}: inverse kinematics for chain '{chain}' failed: {reason}")]
    Ik {
        /// Embodiment name.
        embodiment: String,
        /// Chain name.
        chain: String,
        /// Why.
        reason: String,
    },
    /// Anything else an implementation reports.
    #[error("{embodiment}: {message}")]
    Other {
        /// Embodiment name.
        embodiment: String,
        /// Message.
        message: String,
    },
}

/// What one native action dimension commands.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum ActionKind {
    /// Target position of a joint.
    JointPosition {
        /// Joint name.
        joint: String,
    },
    /// Target velocity of a joint.
    JointVelocity {
        /// Joint name.
        joint: String,
    },
    /// One coordinate of an end-effector pose target (`x,y,z` then rot6d) of a chain.
    EefPose {
        /// Chain name.
        chain: String,
        /// Coordinate 0..9.
        coordinate: usize,
        /// Whether the target is a delta on the current pose.
        delta: bool,
    },
    /// Gripper opening command, 0 open … 1 closed.
    Gripper {
        /// Gripper name.
        gripper: String,
    },
    /// A base / auxiliary channel (e.g. planar velocity).
    Base {
        /// Channel name.
        channel: String,
    },
}

/// The native action layout of an embodiment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionSpec {
    /// One entry per native action dimension.
    pub dims: Vec<ActionKind>,
}

impl ActionSpec {
    /// Number of native action dimensions.
    pub fn len(&self) -> usize {
        self.dims.len()
    }

    /// Whether there are no dimensions.
    pub fn is_empty(&self) -> bool {
        self.dims.is_empty()
    }
}

/// A chunk of native actions, `[H, A]` row-major.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NativeChunk {
    /// Native action dimension A.
    pub dim: usize,
    /// `H * A` values.
    pub values: Vec<f64>,
}

impl NativeChunk {
    /// Number of steps.
    pub fn horizon(&self) -> usize {
        self.values.len().checked_div(self.dim).unwrap_or(0)
    }

    /// Step `h`.
    pub fn step(&self, h: usize) -> &[f64] {
        &self.values[h * self.dim..(h + 1) * self.dim]
    }
}

/// Limits of one native action dimension (joint or gripper), for the safety projection.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DimLimit {
    /// Name of the dimension (joint or gripper).
    pub name: String,
    /// Lowest position.
    pub lower: f64,
    /// Highest position.
    pub upper: f64,
    /// Largest |velocity| (units/s).
    pub velocity: f64,
    /// Largest |acceleration| (units/s²).
    pub acceleration: f64,
}

/// An axis-aligned box in the robot's base frame (metres).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Aabb {
    /// Lower corner.
    pub min: [f64; 3],
    /// Upper corner.
    pub max: [f64; 3],
}

impl Aabb {
    /// Whether `p` lies inside (inclusive).
    pub fn contains(&self, p: [f64; 3]) -> bool {
        (0..3).all(|i| self.min[i] <= p[i] && p[i] <= self.max[i])
    }
}

/// Everything the safety projection needs to know about an embodiment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Limits {
    /// One entry per native action dimension of a position-controlled embodiment, in
    /// [`Embodiment::action_spec`] order.
    pub dims: Vec<DimLimit>,
    /// Workspace box for each end-effector chain, by chain name.
    pub workspace: Vec<(String, Aabb)>,
}

/// Forward kinematics and Jacobians of an embodiment's end-effector chains.
pub trait Kinematics: Send + Sync {
    /// Chain names (e.g. `left_arm`).
    fn chains(&self) -> Vec<String>;
    /// Indices into the native state vector of the joints that drive chain `chain`.
    fn chain_joints(&self, chain: &str) -> Option<Vec<usize>>;
    /// End-effector pose of `chain` in the base frame for a native state `q`.
    fn fk(&self, chain: &str, q: &[f64]) -> Result<Pose<f64>, EmbodimentError>;
    /// Geometric Jacobian `[6, n]` (linear rows first, then angular) of `chain` with respect to
    /// its joints ([`Kinematics::chain_joints`]), row-major.
    fn jacobian(&self, chain: &str, q: &[f64]) -> Result<Vec<f64>, EmbodimentError>;
}

/// The joint one native action dim commands and the map from the action value into that
/// joint's units ([`Embodiment::joint_targets`]): `position = offset + scale · action`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JointTarget {
    /// The joint's name (as its `JointState` / URDF names it).
    pub joint: String,
    /// The joint position at action 0.
    pub offset: f64,
    /// Joint units per action unit.
    pub scale: f64,
}

impl JointTarget {
    /// An action that is the joint's position itself.
    pub fn identity(joint: &str) -> Self {
        Self { joint: joint.to_string(), offset: 0.0, scale: 1.0 }
    }

    /// The joint position action value `a` commands.
    pub fn position(&self, a: f64) -> f64 {
        self.offset + self.scale * a
    }
}

/// A robot as the rest of zima sees it.
pub trait Embodiment: Send + Sync {
    /// Unique name (e.g. `franka_droid`), also the normaliser's key.
    fn name(&self) -> &str;

    /// Slots this embodiment fills (and how many coordinates of each).
    fn slot_uses(&self) -> Vec<SlotUse>;

    /// The validity mask of its unified vectors.
    fn mask(&self) -> Mask {
        mask_of(&self.slot_uses())
    }

    /// Camera roles in the order the robot's cameras are listed.
    fn camera_roles(&self) -> Vec<CameraRole>;

    /// Control rate of the native controller (Hz).
    fn control_rate_hz(&self) -> f64;

    /// Names of the native state entries, in order.
    fn state_names(&self) -> Vec<String>;

    /// Native action layout.
    fn action_spec(&self) -> ActionSpec;

    /// Native state → unified state (physical units).
    fn encode_state(&self, native: &[f64]) -> Result<StateVec, EmbodimentError>;

    /// Unified state → native state.
    fn decode_state(&self, state: &StateVec) -> Result<Vec<f64>, EmbodimentError>;

    /// Native action chunk → unified absolute chunk; `current` is the native state at the chunk's
    /// first frame (needed for delta actions and FK).
    fn encode_actions(&self, native: &NativeChunk, current: &[f64]) -> Result<ActionChunk, EmbodimentError>;

    /// Unified absolute chunk → native actions, given the current native state (IK seeds,
    /// delta actions).
    fn decode_actions(&self, chunk: &ActionChunk, current: &[f64]) -> Result<NativeChunk, EmbodimentError>;

    /// Limits for the safety projection.
    fn limits(&self) -> Limits;

    /// What a joint-position controller is sent for each native action dim: the joint it
    /// names and the map from the action value into that joint's units (a gripper's 0–1
    /// opening to its driver joint's position). `None` when some action dim is no joint
    /// position (EEF poses, velocities, base channels). Default: every dim a
    /// [`ActionKind::JointPosition`], sent as is.
    fn joint_targets(&self) -> Option<Vec<JointTarget>> {
        self.action_spec()
            .dims
            .iter()
            .map(|d| match d {
                ActionKind::JointPosition { joint } => Some(JointTarget::identity(joint)),
                _ => None,
            })
            .collect()
    }

    /// Kinematics of its end-effector chains, when it has any.
    fn kinematics(&self) -> Option<&dyn Kinematics> {
        None
    }

    /// The same kinematics as an owned handle, for components that outlive a borrow of the
    /// embodiment (the runtime's safety projector checks the EEF workspace box on its own
    /// thread). Embodiments with kinematics should return them here too.
    fn shared_kinematics(&self) -> Option<std::sync::Arc<dyn Kinematics>> {
        None
    }

    /// Native chunk → unified chunk relative to the current state (docs/design.md §1): what training
    /// targets are.
    fn encode_actions_relative(&self, native: &NativeChunk, current: &[f64]) -> Result<ActionChunk, EmbodimentError> {
        let abs = self.encode_actions(native, current)?;
        let anchor = self.encode_state(current)?;
        Ok(encode_chunk_relative(&abs, &anchor)?)
    }

    /// Relative unified chunk (a model's output, denormalised) → native actions, composing with
    /// the current state.
    fn decode_actions_relative(&self, relative: &ActionChunk, current: &[f64]) -> Result<NativeChunk, EmbodimentError> {
        let anchor = self.encode_state(current)?;
        let abs = decode_chunk_relative(relative, &anchor)?;
        self.decode_actions(&abs, current)
    }
}

/// Checks a native vector's length and finiteness (a helper for implementations).
pub fn check_native(
    embodiment: &str,
    what: &'static str,
    values: &[f64],
    expected: usize,
) -> Result<(), EmbodimentError> {
    if values.len() != expected {
        return Err(EmbodimentError::Length { embodiment: embodiment.into(), what, expected, got: values.len() });
    }
    if let Some(index) = values.iter().position(|v| !v.is_finite()) {
        return Err(EmbodimentError::NonFinite { embodiment: embodiment.into(), what, index });
    }
    Ok(())
}
