//! Scripted experts: a waypoint plan per task, followed in Cartesian space and turned into
//! joint-position commands by the embodiment chain's damped-least-squares IK.
//!
//! The plan is made from the world state at the first call (privileged information: exact object
//! poses). The TCP keeps a top-down orientation `Rz(ψ) · R_home` (`R_home` = FK at
//! [`HOME`](crate::robot::HOME)); each control step the commanded TCP moves toward the current
//! waypoint by at most [`LINEAR_STEP`] and turns by at most [`YAW_STEP`]; IK (seeded at the
//! measured joints, no random restarts, so it stays on the current branch) gives the seven joint
//! targets, which are within the joint limits (the IK clamps) and, at these step sizes, within
//! the controller's rate limit. Grasp yaw: cubes align a face with the fingers, the handle is
//! grasped across, pushes keep the closed fingers across the push direction.

use crate::error::SimError;
use crate::robot::{ARM_DOF, HOME};
use crate::sim::TabletopSim;
use crate::tasks::{find, TaskKind};
use crate::world::{push_standoff, Shape, World};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector2, Vector3};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::f64::consts::{FRAC_PI_2, PI};
use zima_embodiments::kinematics::IkOptions;

/// Largest TCP translation per control step (m): 0.3 m/s at 15 Hz.
pub const LINEAR_STEP: f64 = 0.02;
/// Largest TCP yaw change per control step (rad).
pub const YAW_STEP: f64 = 0.1;
/// Height the gripper travels at between objects (m).
pub const TRAVEL_Z: f64 = 0.2;

/// One waypoint: go to `pos` with yaw `yaw` while commanding `grip`, then wait `wait` steps.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Waypoint {
    /// TCP position.
    pub pos: Vector3<f64>,
    /// TCP yaw ψ.
    pub yaw: f64,
    /// Gripper command (0 open … 1 closed).
    pub grip: f64,
    /// Steps to hold after arriving.
    pub wait: usize,
}

/// A scripted expert for the simulator's current task.
#[derive(Debug, Clone)]
pub struct Expert {
    plan: Option<VecDeque<Waypoint>>,
    cmd_pos: Vector3<f64>,
    cmd_yaw: f64,
    grip: f64,
    waited: usize,
    base: UnitQuaternion<f64>,
    ik: IkOptions,
}

impl Default for Expert {
    fn default() -> Self {
        Expert::new()
    }
}

/// Wraps an angle into `(-period/2, period/2]`.
fn wrap(a: f64, period: f64) -> f64 {
    let mut x = a % period;
    if x > period / 2.0 {
        x -= period;
    }
    if x <= -period / 2.0 {
        x += period;
    }
    x
}

/// TCP yaw ψ that puts the finger axis along the horizontal angle `alpha` (mod π).
/// At ψ = 0 the finger axis is world −y.
fn yaw_for_finger_axis(alpha: f64) -> f64 {
    wrap(alpha + FRAC_PI_2, PI)
}

fn grasp_yaw(shape: &Shape, yaw: f64) -> f64 {
    match shape {
        // Any face normal works: the one closest to the home yaw.
        Shape::Cube { .. } => wrap(yaw_for_finger_axis(yaw), FRAC_PI_2),
        Shape::Cylinder { .. } => 0.0,
    }
}

impl Expert {
    /// An expert that plans at its first [`Self::act`].
    pub fn new() -> Expert {
        Expert {
            plan: None,
            cmd_pos: Vector3::zeros(),
            cmd_yaw: 0.0,
            grip: 0.0,
            waited: 0,
            base: UnitQuaternion::identity(),
            ik: IkOptions {
                position_tolerance: 1e-5,
                rotation_tolerance: 1e-4,
                max_iterations: 30,
                restarts: 0,
                damping: 1e-2,
                max_step: 0.3,
            },
        }
    }

    /// Whether every waypoint has been reached.
    pub fn finished(&self) -> bool {
        self.plan.as_ref().is_some_and(|p| p.is_empty())
    }

    fn plan(world: &World, kind: &TaskKind, start: Vector3<f64>) -> VecDeque<Waypoint> {
        let mut p = VecDeque::new();
        let wp = |pos: Vector3<f64>, yaw: f64, grip: f64, wait: usize| Waypoint { pos, yaw, grip, wait };
        let lift = |v: Vector3<f64>, z: f64| Vector3::new(v.x, v.y, z);
        let start_up = Vector3::new(start.x, start.y, start.z.max(TRAVEL_Z));
        match *kind {
            TaskKind::Reach { disc } => {
                if let Some(t) = world.target(disc) {
                    let at = Vector3::new(t.xy.x, t.xy.y, 0.05);
                    p.push_back(wp(lift(at, 0.15), 0.0, 0.0, 0));
                    p.push_back(wp(at, 0.0, 0.0, 3));
                }
            }
            TaskKind::Push { object, target } => {
                if let (Some(i), Some(t)) = (find(world, &object), world.target(target)) {
                    let o = &world.objects[i];
                    let c = Vector2::new(o.pos.x, o.pos.y);
                    let d = t.xy - c;
                    let m = d.try_normalize(1e-9).unwrap_or_else(Vector2::x);
                    let yaw = wrap(m.y.atan2(m.x), PI);
                    let r = o.shape.footprint_radius();
                    let s = c - m * (r + crate::world::FINGER_RADIUS + 0.04);
                    let e = t.xy - m * push_standoff(r);
                    let z = 0.015;
                    p.push_back(wp(Vector3::new(s.x, s.y, 0.12), yaw, 1.0, 0));
                    p.push_back(wp(Vector3::new(s.x, s.y, z), yaw, 1.0, 0));
                    p.push_back(wp(Vector3::new(e.x, e.y, z), yaw, 1.0, 0));
                    p.push_back(wp(Vector3::new(e.x, e.y, 0.12), yaw, 1.0, 0));
                }
            }
            TaskKind::PlaceInBox { object } | TaskKind::PlaceOnTarget { object, .. } => {
                let dest = match *kind {
                    TaskKind::PlaceInBox { .. } => world.container.as_ref().map(|c| (c.xy, c.floor)),
                    TaskKind::PlaceOnTarget { target, .. } => world.target(target).map(|t| (t.xy, 0.0)),
                    _ => None,
                };
                if let (Some(i), Some((xy, surface))) = (find(world, &object), dest) {
                    Self::pick(&mut p, world, i, start_up);
                    let h = world.objects[i].shape.height();
                    Self::place(&mut p, Vector3::new(xy.x, xy.y, surface + h / 2.0 + 0.012));
                }
            }
            TaskKind::Stack { top, bottom } => {
                if let (Some(a), Some(b)) = (world.find(top, "cube"), world.find(bottom, "cube")) {
                    Self::pick(&mut p, world, a, start_up);
                    let ob = &world.objects[b];
                    let h = world.objects[a].shape.height();
                    Self::place(&mut p, Vector3::new(ob.pos.x, ob.pos.y, ob.top() + h / 2.0 + 0.012));
                }
            }
            TaskKind::OpenDrawer | TaskKind::CloseDrawer => {
                if let Some(d) = &world.drawer {
                    let h = d.handle();
                    let yaw = yaw_for_finger_axis(0.0);
                    let goal = if matches!(kind, TaskKind::OpenDrawer) { 0.18 } else { 0.0 };
                    let end = Vector3::new(h.x - (goal - d.opening), h.y, h.z);
                    p.push_back(wp(lift(h, 0.16), yaw, 0.5, 0));
                    p.push_back(wp(h, yaw, 0.5, 0));
                    p.push_back(wp(h, yaw, 1.0, 4));
                    p.push_back(wp(end, yaw, 1.0, 1));
                    p.push_back(wp(end, yaw, 0.0, 3));
                    p.push_back(wp(lift(end, 0.16), yaw, 0.0, 0));
                }
            }
        }
        p
    }

    fn pick(p: &mut VecDeque<Waypoint>, world: &World, i: usize, _start: Vector3<f64>) {
        let o = &world.objects[i];
        let yaw = grasp_yaw(&o.shape, o.yaw);
        p.push_back(Waypoint { pos: Vector3::new(o.pos.x, o.pos.y, o.top() + 0.1), yaw, grip: 0.0, wait: 0 });
        p.push_back(Waypoint { pos: o.pos, yaw, grip: 0.0, wait: 0 });
        p.push_back(Waypoint { pos: o.pos, yaw, grip: 1.0, wait: 4 });
        p.push_back(Waypoint { pos: Vector3::new(o.pos.x, o.pos.y, TRAVEL_Z), yaw, grip: 1.0, wait: 0 });
    }

    fn place(p: &mut VecDeque<Waypoint>, at: Vector3<f64>) {
        let yaw = p.back().map_or(0.0, |w| w.yaw);
        p.push_back(Waypoint { pos: Vector3::new(at.x, at.y, TRAVEL_Z), yaw, grip: 1.0, wait: 0 });
        p.push_back(Waypoint { pos: at, yaw, grip: 1.0, wait: 0 });
        p.push_back(Waypoint { pos: at, yaw, grip: 0.0, wait: 3 });
        p.push_back(Waypoint { pos: Vector3::new(at.x, at.y, at.z + 0.1), yaw, grip: 0.0, wait: 0 });
    }

    /// The next joint-position command `[q1..q7, gripper]` for the simulator's current state.
    pub fn act(&mut self, sim: &TabletopSim) -> Result<Vec<f64>, SimError> {
        let arm = sim.arm();
        if self.plan.is_none() {
            let home = arm.tcp_of(&HOME);
            self.base = home.rotation;
            let tcp = arm.tcp();
            self.cmd_pos = tcp.translation.vector;
            // Current yaw relative to the base orientation.
            let rel = tcp.rotation * self.base.inverse();
            let x = rel * Vector3::x();
            self.cmd_yaw = x.y.atan2(x.x);
            self.grip = 0.0;
            self.plan = Some(Self::plan(sim.world(), &sim.task().kind, self.cmd_pos));
        }
        let plan = self.plan.get_or_insert_with(VecDeque::new);
        if let Some(w) = plan.front().copied() {
            self.grip = w.grip;
            let d = w.pos - self.cmd_pos;
            let n = d.norm();
            self.cmd_pos = if n <= LINEAR_STEP { w.pos } else { self.cmd_pos + d * (LINEAR_STEP / n) };
            let dy = wrap(w.yaw - self.cmd_yaw, 2.0 * PI);
            self.cmd_yaw += dy.clamp(-YAW_STEP, YAW_STEP);
            if n <= LINEAR_STEP && dy.abs() <= YAW_STEP {
                self.cmd_yaw = w.yaw;
                if self.waited >= w.wait {
                    plan.pop_front();
                    self.waited = 0;
                } else {
                    self.waited += 1;
                }
            }
        }
        let target = Isometry3::from_parts(
            Translation3::from(self.cmd_pos),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.cmd_yaw) * self.base,
        );
        let seed: Vec<f64> = arm.q.to_vec();
        let (q, _, _) = arm
            .chain()
            .ik_best_effort(&target, &seed, None, &self.ik)
            .map_err(|e| SimError::Embodiment(e.to_string()))?;
        let mut cmd = Vec::with_capacity(ARM_DOF + 1);
        cmd.extend_from_slice(&q[..ARM_DOF.min(q.len())]);
        cmd.push(self.grip);
        Ok(cmd)
    }
}

/// The result of one expert episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct EpisodeOutcome {
    /// Whether the task succeeded before the step limit.
    pub success: bool,
    /// Control steps taken.
    pub steps: usize,
}

/// Resets `sim` to `task`/`seed` and runs the expert until success or the step limit (no
/// rendering).
pub fn run_episode(
    sim: &mut TabletopSim,
    task: &crate::tasks::TaskSpec,
    seed: u64,
) -> Result<EpisodeOutcome, SimError> {
    sim.reset(task, seed);
    let mut expert = Expert::new();
    loop {
        let cmd = expert.act(sim)?;
        let info = sim.step(&cmd)?;
        if info.done {
            return Ok(EpisodeOutcome { success: info.success, steps: info.step });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn yaw_helpers() {
        assert!((wrap(3.0 * PI / 2.0, PI) - FRAC_PI_2).abs() < 1e-12);
        assert!((wrap(-FRAC_PI_2, PI) - FRAC_PI_2).abs() < 1e-12);
        assert!(grasp_yaw(&Shape::Cube { size: 0.04 }, 0.3).abs() <= std::f64::consts::FRAC_PI_4 + 1e-12);
    }
}
