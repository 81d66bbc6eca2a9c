//! The simulated Franka: the `franka_droid` embodiment's URDF, FK and limits, driven by a
//! joint-position controller.
//!
//! # Native layout (from the embodiment, not redefined here)
//! - state `[8]`: `panda_joint1..7` (rad) then `panda_finger_joint1` (m, 0.04 open … 0 closed).
//! - command `[8]`: seven joint-position targets (rad) then the gripper command in `[0, 1]`
//!   (0 open … 1 closed; finger target = `0.04 · (1 − g)`).
//!
//! # Controller
//! One command per control period `dt = 1 / control_rate_hz` (15 Hz for `franka_droid`). Targets
//! are clamped to the joint limits ([`zima_core::embodiment::Limits`]), then each joint moves
//! toward its target by at most `velocity_limit · dt` (a rate-limited position controller with
//! perfect tracking below the limit; no dynamics, no acceleration limit). The gripper moves at its
//! limit velocity (normalised 5 /s = 0.2 m/s at the finger) and stops on a held object. Within a
//! period the motion is split into `substeps` equal linear pieces, and the contact rules run
//! after each piece.

use crate::error::SimError;
use crate::world::FINGER_MAX;
use nalgebra::Isometry3;
use zima_core::embodiment::{DimLimit, Embodiment};
use zima_embodiments::kinematics::Chain;
use zima_embodiments::mapping::Side;
use zima_embodiments::UrdfEmbodiment;

/// Number of arm joints.
pub const ARM_DOF: usize = 7;
/// Native state / command length.
pub const NATIVE_DIM: usize = 8;
/// The home configuration (gripper pointing down above the table).
pub const HOME: [f64; ARM_DOF] = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785];

/// Link names drawn by the renderer, in chain order.
pub const ARM_LINKS: [&str; 9] = [
    "panda_link0",
    "panda_link1",
    "panda_link2",
    "panda_link3",
    "panda_link4",
    "panda_link5",
    "panda_link6",
    "panda_link7",
    "panda_link8",
];

/// The simulated arm.
#[derive(Debug, Clone)]
pub struct Arm {
    emb: UrdfEmbodiment,
    chain: Chain,
    limits: Vec<DimLimit>,
    dt: f64,
    /// Arm joints (rad).
    pub q: [f64; ARM_DOF],
    /// Finger position (m).
    pub finger: f64,
    link_index: Vec<usize>,
    hand_index: usize,
    finger_index: [usize; 2],
}

/// Link poses the renderer needs.
#[derive(Debug, Clone)]
pub struct LinkPoses {
    /// Arm link frames, [`ARM_LINKS`] order.
    pub arm: Vec<Isometry3<f64>>,
    /// `panda_hand`.
    pub hand: Isometry3<f64>,
    /// `panda_leftfinger`, `panda_rightfinger`.
    pub fingers: [Isometry3<f64>; 2],
}

fn emb_err(e: impl std::fmt::Display) -> SimError {
    SimError::Embodiment(e.to_string())
}

impl Arm {
    /// Builds the arm from the built-in `franka_droid` embodiment.
    pub fn new() -> Result<Arm, SimError> {
        Arm::from_embodiment(zima_embodiments::builtin::builtin("franka_droid").map_err(emb_err)?)
    }

    /// Builds the arm from a Panda embodiment with the `franka_droid` layout.
    pub fn from_embodiment(emb: UrdfEmbodiment) -> Result<Arm, SimError> {
        let chain = emb.chain(Side::Left).ok_or_else(|| emb_err("no left arm chain"))?.clone();
        if chain.dof() != ARM_DOF || emb.state_names().len() != NATIVE_DIM || emb.action_spec().len() != NATIVE_DIM {
            return Err(emb_err(format!(
                "expected a 7-joint arm with an 8-D state and action, got chain dof {}, state {}, action {}",
                chain.dof(),
                emb.state_names().len(),
                emb.action_spec().len()
            )));
        }
        let limits = emb.limits().dims;
        if limits.len() != NATIVE_DIM {
            return Err(emb_err("limits do not cover the 8 action dims"));
        }
        let rate = emb.control_rate_hz();
        if !(rate.is_finite() && rate > 0.0) {
            return Err(emb_err(format!("control rate {rate} Hz")));
        }
        let desc = emb.descriptor();
        let find = |n: &str| desc.link(n).ok_or_else(|| emb_err(format!("URDF has no link '{n}'")));
        let link_index = ARM_LINKS.iter().map(|n| find(n)).collect::<Result<Vec<_>, _>>()?;
        let hand_index = find("panda_hand")?;
        let finger_index = [find("panda_leftfinger")?, find("panda_rightfinger")?];
        Ok(Arm {
            chain,
            limits,
            dt: 1.0 / rate,
            q: HOME,
            finger: FINGER_MAX,
            link_index,
            hand_index,
            finger_index,
            emb,
        })
    }

    /// The embodiment (state names, action spec, limits, kinematics).
    pub fn embodiment(&self) -> &UrdfEmbodiment {
        &self.emb
    }

    /// The arm chain (`panda_link0 → panda_grasptarget`), for IK.
    pub fn chain(&self) -> &Chain {
        &self.chain
    }

    /// The control period (s).
    pub fn dt(&self) -> f64 {
        self.dt
    }

    /// Limits of the 8 command dims.
    pub fn limits(&self) -> &[DimLimit] {
        &self.limits
    }

    /// Native state `[q1..q7, finger]`.
    pub fn state(&self) -> Vec<f64> {
        let mut s = self.q.to_vec();
        s.push(self.finger);
        s
    }

    /// TCP pose for arm joints `q`.
    pub fn tcp_of(&self, q: &[f64; ARM_DOF]) -> Isometry3<f64> {
        self.chain.fk_unchecked(q)
    }

    /// Current TCP pose.
    pub fn tcp(&self) -> Isometry3<f64> {
        self.tcp_of(&self.q)
    }

    /// Validates a command: length and finiteness.
    pub fn check_command(command: &[f64]) -> Result<(), SimError> {
        if command.len() != NATIVE_DIM {
            return Err(SimError::CommandLength { expected: NATIVE_DIM, got: command.len() });
        }
        if let Some(index) = command.iter().position(|v| !v.is_finite()) {
            return Err(SimError::NonFinite { index });
        }
        Ok(())
    }

    /// Where the controller puts the joints and the (unblocked) finger after one period for a
    /// validated command.
    pub fn period_target(&self, command: &[f64]) -> ([f64; ARM_DOF], f64) {
        let mut q = self.q;
        for (i, qi) in q.iter_mut().enumerate() {
            let l = &self.limits[i];
            let target = command[i].clamp(l.lower, l.upper);
            let max = l.velocity * self.dt;
            *qi += (target - *qi).clamp(-max, max);
        }
        let g = &self.limits[ARM_DOF];
        let grip = command[ARM_DOF].clamp(g.lower.max(0.0), g.upper.min(1.0));
        let f_target = FINGER_MAX * (1.0 - grip);
        let max = g.velocity * FINGER_MAX * self.dt;
        let finger = self.finger + (f_target - self.finger).clamp(-max, max);
        (q, finger)
    }

    /// Link poses for rendering.
    pub fn link_poses(&self) -> Result<LinkPoses, SimError> {
        let full = self.emb.full_joints(&self.state());
        let poses = self.emb.descriptor().link_poses(&full).map_err(emb_err)?;
        let get = |i: usize| poses.get(i).copied().ok_or_else(|| emb_err("link index out of range"));
        Ok(LinkPoses {
            arm: self.link_index.iter().map(|&i| get(i)).collect::<Result<Vec<_>, _>>()?,
            hand: get(self.hand_index)?,
            fingers: [get(self.finger_index[0])?, get(self.finger_index[1])?],
        })
    }
}
