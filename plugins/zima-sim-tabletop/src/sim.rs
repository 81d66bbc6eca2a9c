//! [`TabletopSim`]: reset to a task and seed, step joint-position commands, observe three views.

use crate::error::SimError;
use crate::render::{Camera, Mesh, Renderer, Visuals};
use crate::robot::{Arm, ARM_DOF, HOME, NATIVE_DIM};
use crate::tasks::{fnv1a, visual_rng, TaskKind, TaskSpec};
use crate::world::{GripperState, World, FINGER_MAX};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use zima_core::observation::{CameraRole, CameraView, Image, Timestamp};
use zima_embodiments::kinematics::SplitMix;

/// Simulator settings.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct SimConfig {
    /// Image width of every view (pixels, 1..=1024).
    pub width: usize,
    /// Image height of every view (pixels, 1..=1024).
    pub height: usize,
    /// Contact-rule sub-steps per control period (1..=64).
    pub substeps: usize,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig { width: 64, height: 64, substeps: 4 }
    }
}

impl SimConfig {
    /// Checks the ranges.
    pub fn validate(&self) -> Result<(), SimError> {
        for (key, v, max) in
            [("width", self.width, 1024), ("height", self.height, 1024), ("substeps", self.substeps, 64)]
        {
            if v == 0 || v > max {
                return Err(SimError::Config { key, message: format!("expected 1..={max}, got {v}") });
            }
        }
        Ok(())
    }
}

/// What the simulator reports each step (the executor's robot observation, minus velocity).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimObservation {
    /// `exterior_1`, `exterior_2`, `wrist` (roles Exterior1, Exterior2, Wrist), RGB8.
    pub views: Vec<CameraView>,
    /// Native state `[q1..q7, finger]` (rad, m).
    pub state: Vec<f64>,
    /// The task's instruction.
    pub instruction: String,
    /// Simulated time since reset.
    pub stamp: Timestamp,
}

/// The outcome of one control period.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct StepInfo {
    /// Control steps since reset (after this one).
    pub step: usize,
    /// Whether the task's success check holds now.
    pub success: bool,
    /// Success or the episode's step limit reached.
    pub done: bool,
    /// The step limit was reached without success.
    pub timed_out: bool,
}

/// The tabletop simulator (see the crate docs).
#[derive(Debug, Clone)]
pub struct TabletopSim {
    config: SimConfig,
    arm: Arm,
    world: World,
    task: TaskSpec,
    seed: u64,
    steps: usize,
    visuals: Visuals,
}

impl TabletopSim {
    /// A simulator with the `franka_droid` embodiment, reset to the first seen task, seed 0.
    pub fn new(config: SimConfig) -> Result<TabletopSim, SimError> {
        config.validate()?;
        let arm = Arm::new()?;
        let task = TaskSpec::new(TaskKind::Reach { disc: crate::world::Colour::Red });
        let mut sim = TabletopSim {
            config,
            arm,
            world: World::default(),
            task: task.clone(),
            seed: 0,
            steps: 0,
            visuals: Visuals::nominal(),
        };
        sim.reset(&task, 0);
        Ok(sim)
    }

    /// Starts an episode of `task` with `seed`: samples the scene, the visuals and the arm's start
    /// configuration (home ± 0.05 rad per joint, gripper open).
    pub fn reset(&mut self, task: &TaskSpec, seed: u64) {
        self.task = task.clone();
        self.seed = seed;
        self.steps = 0;
        self.world = task.sample_world(seed);
        self.world.settle_all();
        let mut vr = visual_rng(&task.kind, seed);
        self.visuals = Visuals::sample(&task.perturbations, &mut vr, &self.world);
        let mut ar = SplitMix(fnv1a("arm-start") ^ seed.rotate_left(29) ^ fnv1a(&format!("{:?}", task.kind)));
        let mut q = HOME;
        for qi in &mut q {
            *qi += ar.range(-0.05, 0.05);
        }
        self.arm.q = q;
        self.arm.finger = FINGER_MAX;
    }

    /// The current task.
    pub fn task(&self) -> &TaskSpec {
        &self.task
    }

    /// The episode's seed.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The settings.
    pub fn config(&self) -> &SimConfig {
        &self.config
    }

    /// The world state (objects, fixtures, grasp).
    pub fn world(&self) -> &World {
        &self.world
    }

    /// The arm (embodiment, chain, joints).
    pub fn arm(&self) -> &Arm {
        &self.arm
    }

    /// The resolved visuals of this episode.
    pub fn visuals(&self) -> &Visuals {
        &self.visuals
    }

    /// Control steps since reset.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Native state `[q1..q7, finger]`.
    pub fn state(&self) -> Vec<f64> {
        self.arm.state()
    }

    /// TCP pose (`panda_grasptarget` by FK of the embodiment's chain).
    pub fn tcp(&self) -> Isometry3<f64> {
        self.arm.tcp()
    }

    /// Whether the task's success check holds now.
    pub fn success(&self) -> bool {
        self.task.success(&self.world, &self.arm.tcp().translation.vector)
    }

    /// How far the world is from the task's goal now ([`crate::tasks::goal_distance`], metres).
    pub fn goal_distance(&self) -> f64 {
        self.task.goal_distance(&self.world, &self.arm.tcp().translation.vector)
    }

    /// Applies one control period of `command` (`[q1..q7 targets, gripper 0..1]`).
    ///
    /// Errors (and changes nothing) on a wrong length or a non-finite value.
    pub fn step(&mut self, command: &[f64]) -> Result<StepInfo, SimError> {
        Arm::check_command(command)?;
        let (q1, f1) = self.arm.period_target(command);
        let q0 = self.arm.q;
        let f0 = self.arm.finger;
        let n = self.config.substeps.max(1);
        let mut prev = GripperState { tcp: self.arm.tcp_of(&q0), finger: f0 };
        for s in 1..=n {
            let a = s as f64 / n as f64;
            let mut q = [0.0; ARM_DOF];
            for i in 0..ARM_DOF {
                q[i] = q0[i] + (q1[i] - q0[i]) * a;
            }
            let want = GripperState { tcp: self.arm.tcp_of(&q), finger: f0 + (f1 - f0) * a };
            let finger = self.world.update(&prev, &want);
            prev = GripperState { tcp: want.tcp, finger };
        }
        self.arm.q = q1;
        self.arm.finger = prev.finger;
        self.steps += 1;
        let success = self.success();
        let limit = self.steps >= self.task.max_steps;
        Ok(StepInfo { step: self.steps, success, done: success || limit, timed_out: limit && !success })
    }

    /// [`Self::step`] without the report (the shape of the runtime's `Robot::command`).
    pub fn command(&mut self, command: &[f64]) -> Result<(), SimError> {
        self.step(command).map(|_| ())
    }

    /// Simulated time since reset.
    pub fn stamp(&self) -> Timestamp {
        Timestamp::from_secs_f64(self.steps as f64 * self.arm.dt())
    }

    /// Renders the three views and reads the state.
    pub fn observe(&self) -> Result<SimObservation, SimError> {
        Ok(SimObservation {
            views: self.render_views()?,
            state: self.state(),
            instruction: self.task.instruction(),
            stamp: self.stamp(),
        })
    }

    /// The scene as triangles (table, fixtures, objects, distractors, robot).
    pub fn scene_mesh(&self) -> Result<Mesh, SimError> {
        let mut m = Mesh::default();
        let v = &self.visuals;
        m.add_aabb([-0.35, -0.75, -0.04], [1.15, 0.75, 0.0], v.table);
        for t in &self.world.targets {
            m.add_cylinder(Vector3::new(t.xy.x, t.xy.y, 0.0015), t.radius, 0.002, t.colour.rgb());
        }
        if let Some(c) = &self.world.container {
            let (x, y, o, i) = (c.xy.x, c.xy.y, c.outer_half(), c.inner_half);
            let col = c.colour;
            let dark = [col[0] * 0.8, col[1] * 0.8, col[2] * 0.8];
            m.add_aabb([x - i, y - i, 0.0], [x + i, y + i, c.floor], dark);
            m.add_aabb([x - o, y - o, 0.0], [x + o, y - i, c.height], col);
            m.add_aabb([x - o, y + i, 0.0], [x + o, y + o, c.height], col);
            m.add_aabb([x - o, y - i, 0.0], [x - i, y + i, c.height], col);
            m.add_aabb([x + i, y - i, 0.0], [x + o, y + i, c.height], col);
        }
        if let Some(d) = &self.world.drawer {
            let (x, y) = (d.xy.x, d.xy.y);
            let [dx, dy, dz] = d.size;
            let col = d.colour;
            m.add_aabb([x - dx / 2.0, y - dy / 2.0, 0.0], [x + dx / 2.0, y + dy / 2.0, dz], col);
            let f = d.front_x();
            let tray = [col[0] * 0.85, col[1] * 0.85, col[2] * 0.85];
            // The tray (visible once pulled out) and the front panel.
            m.add_aabb([f, y - dy / 2.0 + 0.02, 0.015], [f + dx - 0.01, y + dy / 2.0 - 0.02, dz - 0.02], tray);
            m.add_aabb(
                [f - 0.012, y - dy / 2.0 + 0.01, 0.008],
                [f, y + dy / 2.0 - 0.01, dz - 0.008],
                [col[0] * 0.9, col[1] * 0.75, col[2] * 0.6],
            );
            let h = d.handle();
            let metal = [0.25, 0.25, 0.28];
            let (hx, hy) = (d.handle_size[0] / 2.0, d.handle_size[1] / 2.0);
            m.add_aabb([h.x - hx, h.y - hy, h.z - 0.008], [h.x + hx, h.y + hy, h.z + 0.008], metal);
            for sy in [-1.0, 1.0] {
                let yy = h.y + sy * (hy - 0.006);
                m.add_aabb([h.x, yy - 0.005, h.z - 0.005], [f - 0.012, yy + 0.005, h.z + 0.005], metal);
            }
        }
        for o in self.world.objects.iter().chain(&v.distractors) {
            m.add_object(o);
        }
        let links = self.arm.link_poses()?;
        let white = [0.92, 0.92, 0.94];
        let grey = [0.35, 0.36, 0.40];
        m.add_box(
            &Isometry3::from_parts(Translation3::new(-0.02, 0.0, 0.06), UnitQuaternion::identity()),
            [0.09, 0.08, 0.06],
            grey,
        );
        for w in links.arm.windows(2) {
            m.add_segment(w[0].translation.vector, w[1].translation.vector, 0.075, white);
        }
        for l in &links.arm[1..] {
            m.add_box(l, [0.045, 0.045, 0.045], grey);
        }
        m.add_box(&(links.hand * Translation3::new(0.0, 0.0, 0.03)), [0.025, 0.095, 0.028], white);
        for f in &links.fingers {
            m.add_box(&(f * Translation3::new(0.0, 0.009, 0.027)), [0.01, 0.009, 0.027], grey);
        }
        Ok(m)
    }

    /// The three cameras of the current frame (exterior 1, exterior 2, wrist).
    pub fn cameras(&self) -> Result<[Camera; 3], SimError> {
        let links = self.arm.link_poses()?;
        Ok([self.visuals.exterior[0], self.visuals.exterior[1], Camera::wrist(&links.hand)])
    }

    /// Renders `exterior_1`, `exterior_2`, `wrist`.
    pub fn render_views(&self) -> Result<Vec<CameraView>, SimError> {
        let mesh = self.scene_mesh()?;
        let cams = self.cameras()?;
        let mut r = Renderer::new();
        let roles = [CameraRole::Exterior1, CameraRole::Exterior2, CameraRole::Wrist];
        let stamp = self.stamp();
        Ok(cams
            .iter()
            .zip(roles)
            .map(|(cam, role)| {
                let image: Image = r.render(
                    &mesh,
                    cam,
                    &self.visuals.light,
                    self.visuals.background,
                    self.config.width,
                    self.config.height,
                );
                CameraView { name: role.name().into(), role, image, stamp }
            })
            .collect())
    }

    /// Length of native state and command vectors.
    pub const fn native_dim() -> usize {
        NATIVE_DIM
    }
}
