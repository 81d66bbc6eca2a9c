//! The world: objects, fixtures and the contact rules (no physics engine).
//!
//! Frame: the robot base frame (`panda_link0`) is the world frame; the table top is the plane
//! `z = 0`; +x points away from the robot. Lengths in metres.
//!
//! # Contact rules (applied once per sub-step, in this order)
//! 1. **Held object / handle follows the gripper.** A grasped object keeps its pose relative to
//!    the TCP (`panda_grasptarget`); only its yaw is kept (objects stay upright). A grasped
//!    drawer handle drags the drawer along its axis by the TCP's displacement along that axis,
//!    clamped to `[0, DRAWER_TRAVEL]`; when the handle ends up more than [`HANDLE_SLIP`] from the
//!    TCP (pulled past a limit) the grasp slips and is released.
//! 2. **Release.** When the fingers open more than [`RELEASE_MARGIN`] beyond the held width, the
//!    object is released and *drops* to the highest supporting surface below its centre.
//! 3. **Grasp.** While the fingers close, an object (or the drawer handle) is grasped when the
//!    closing fingers reach its width along the finger axis (`f_prev ≥ w/2 > f_new`) and its
//!    centre is between the fingers in the gripper frame: `|y| ≤ f_prev` (finger axis),
//!    `|x| ≤` its half extent across the fingers `+ 0.01`, `z ∈ [−0.045, 0.02]` (along the
//!    approach axis, TCP at the fingertip centre). The fingers then stop at `w/2`.
//!    Objects wider than the full opening (0.08 m) cannot be grasped.
//! 4. **Push.** Each fingertip is a disc of radius [`FINGER_RADIUS`] whose inner face is at the
//!    finger position ([`fingertips`]), spanning heights `[z_tcp − 0.005, z_tcp + 0.045]`. A free
//!    object whose vertical span overlaps that and whose footprint circle (cube: half its side;
//!    cylinder: its radius) a fingertip overlaps *and moves into* during a horizontal TCP motion
//!    (more than [`PUSH_MIN_MOTION`] per sub-step) is displaced along the TCP's horizontal motion
//!    just far enough to end the overlap; objects resting on it move with it; it then
//!    re-settles. Objects between open fingers are not pushed. Objects do not push each other,
//!    and fixtures (targets, box, cabinet) are never pushed.
//! 5. **Resting.** Every free object rests on the highest surface under its centre: the table,
//!    the container floor (centre inside the inner walls), the container rim (centre over a
//!    wall), the cabinet top, or the top face of another object (stacking). An object whose
//!    support is grasped or no longer under it drops again.
//!
//! The arm itself does not collide with anything (the table included): the scripted experts keep
//! it clear. Everything is deterministic: no randomness after the scene is sampled.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector2, Vector3};
use serde::{Deserialize, Serialize};

/// Fingers must open this much beyond the held half-width to release (m).
pub const RELEASE_MARGIN: f64 = 0.002;
/// A grasped handle further than this from the TCP slips out (m).
pub const HANDLE_SLIP: f64 = 0.03;
/// Radius of the fingertip pusher (m).
pub const FINGER_RADIUS: f64 = 0.01;
/// Largest finger position (half the opening, m).
pub const FINGER_MAX: f64 = 0.04;
/// Drawer travel (m): the prismatic joint's range is `[0, DRAWER_TRAVEL]`.
pub const DRAWER_TRAVEL: f64 = 0.2;

/// A named colour of the palette.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Colour {
    /// Red.
    Red,
    /// Green.
    Green,
    /// Blue.
    Blue,
    /// Yellow.
    Yellow,
    /// Purple.
    Purple,
    /// Orange.
    Orange,
    /// Cyan.
    Cyan,
    /// Pink.
    Pink,
}

impl Colour {
    /// Every palette colour.
    pub const ALL: [Colour; 8] = [
        Colour::Red,
        Colour::Green,
        Colour::Blue,
        Colour::Yellow,
        Colour::Purple,
        Colour::Orange,
        Colour::Cyan,
        Colour::Pink,
    ];

    /// The word used in instructions.
    pub fn name(self) -> &'static str {
        match self {
            Colour::Red => "red",
            Colour::Green => "green",
            Colour::Blue => "blue",
            Colour::Yellow => "yellow",
            Colour::Purple => "purple",
            Colour::Orange => "orange",
            Colour::Cyan => "cyan",
            Colour::Pink => "pink",
        }
    }

    /// Linear RGB in [0, 1].
    pub fn rgb(self) -> [f32; 3] {
        match self {
            Colour::Red => [0.85, 0.12, 0.10],
            Colour::Green => [0.15, 0.70, 0.20],
            Colour::Blue => [0.12, 0.25, 0.85],
            Colour::Yellow => [0.92, 0.85, 0.12],
            Colour::Purple => [0.55, 0.15, 0.70],
            Colour::Orange => [0.95, 0.50, 0.08],
            Colour::Cyan => [0.10, 0.80, 0.85],
            Colour::Pink => [0.95, 0.45, 0.70],
        }
    }
}

/// The shape of a movable object.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "shape")]
pub enum Shape {
    /// A cube of side `size`.
    Cube {
        /// Side length (m).
        size: f64,
    },
    /// An upright cylinder.
    Cylinder {
        /// Radius (m).
        radius: f64,
        /// Height (m).
        height: f64,
    },
}

impl Shape {
    /// Height (m).
    pub fn height(&self) -> f64 {
        match *self {
            Shape::Cube { size } => size,
            Shape::Cylinder { height, .. } => height,
        }
    }

    /// Radius of the footprint circle used by the push rule (m).
    pub fn footprint_radius(&self) -> f64 {
        match *self {
            Shape::Cube { size } => size / 2.0,
            Shape::Cylinder { radius, .. } => radius,
        }
    }

    /// The word used in instructions.
    pub fn noun(&self) -> &'static str {
        match self {
            Shape::Cube { .. } => "cube",
            Shape::Cylinder { .. } => "cylinder",
        }
    }

    /// Whether the horizontal point `d` (relative to the centre, world frame) is over the top face
    /// of this shape with yaw `yaw`.
    pub fn covers(&self, yaw: f64, d: Vector2<f64>) -> bool {
        match *self {
            Shape::Cube { size } => {
                let (s, c) = yaw.sin_cos();
                let lx = c * d.x + s * d.y;
                let ly = -s * d.x + c * d.y;
                lx.abs() <= size / 2.0 && ly.abs() <= size / 2.0
            }
            Shape::Cylinder { radius, .. } => d.norm() <= radius,
        }
    }

    /// Extent (full width) along the horizontal unit direction `u` for yaw `yaw`.
    pub fn width_along(&self, yaw: f64, u: Vector2<f64>) -> f64 {
        match *self {
            Shape::Cube { size } => box_width_along(size, size, yaw, u),
            Shape::Cylinder { radius, .. } => 2.0 * radius,
        }
    }
}

/// Full width of a `sx × sy` rectangle with yaw `yaw` along the unit direction `u`.
pub fn box_width_along(sx: f64, sy: f64, yaw: f64, u: Vector2<f64>) -> f64 {
    let (s, c) = yaw.sin_cos();
    let e1 = Vector2::new(c, s);
    let e2 = Vector2::new(-s, c);
    sx * u.dot(&e1).abs() + sy * u.dot(&e2).abs()
}

/// What a free object rests on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Support {
    /// The table top.
    Table,
    /// The container's floor (inside its walls).
    ContainerFloor,
    /// The container's rim (over a wall).
    ContainerRim,
    /// The drawer cabinet's top.
    Cabinet,
    /// The top face of another object (index into [`World::objects`]).
    Object(usize),
}

/// A movable object (cube or cylinder).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Object {
    /// Shape and size.
    pub shape: Shape,
    /// Colour.
    pub colour: Colour,
    /// Centre (m).
    pub pos: Vector3<f64>,
    /// Rotation about +z (rad).
    pub yaw: f64,
    /// What it rests on; `None` while grasped.
    pub support: Option<Support>,
}

impl Object {
    /// Height of the bottom face.
    pub fn bottom(&self) -> f64 {
        self.pos.z - self.shape.height() / 2.0
    }

    /// Height of the top face.
    pub fn top(&self) -> f64 {
        self.pos.z + self.shape.height() / 2.0
    }

    /// Pose (position + yaw).
    pub fn pose(&self) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::from(self.pos),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.yaw),
        )
    }
}

/// A flat coloured disc on the table (a goal marker; never moves, never supports anything).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TargetDisc {
    /// Colour.
    pub colour: Colour,
    /// Centre on the table.
    pub xy: Vector2<f64>,
    /// Radius (m).
    pub radius: f64,
}

/// An open box (square, fixed) that objects can be put in.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Container {
    /// Centre on the table.
    pub xy: Vector2<f64>,
    /// Half the inner side (m).
    pub inner_half: f64,
    /// Wall thickness (m).
    pub wall: f64,
    /// Wall height (m).
    pub height: f64,
    /// Floor thickness (m): objects inside rest at this height.
    pub floor: f64,
    /// Colour of the box.
    pub colour: [f32; 3],
}

impl Container {
    /// Half the outer side.
    pub fn outer_half(&self) -> f64 {
        self.inner_half + self.wall
    }

    /// Whether a point is inside the inner walls (horizontally).
    pub fn inside(&self, p: Vector2<f64>) -> bool {
        let d = p - self.xy;
        d.x.abs() < self.inner_half && d.y.abs() < self.inner_half
    }

    /// Whether a point is over the box (walls included).
    pub fn over(&self, p: Vector2<f64>) -> bool {
        let d = p - self.xy;
        d.x.abs() <= self.outer_half() && d.y.abs() <= self.outer_half()
    }
}

/// A cabinet with one drawer on a prismatic joint. The cabinet faces the robot: the drawer slides
/// out along −x.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Drawer {
    /// Centre of the cabinet body on the table.
    pub xy: Vector2<f64>,
    /// Cabinet depth (along x), width (along y), height (m).
    pub size: [f64; 3],
    /// Joint position: how far the drawer is pulled out, in `[0, DRAWER_TRAVEL]`.
    pub opening: f64,
    /// Height of the handle bar's centre.
    pub handle_z: f64,
    /// How far the handle bar stands off the front panel (m).
    pub handle_standoff: f64,
    /// Handle bar size: along x (thickness), along y (length).
    pub handle_size: [f64; 2],
    /// Cabinet colour.
    pub colour: [f32; 3],
}

impl Drawer {
    /// x of the drawer's front panel.
    pub fn front_x(&self) -> f64 {
        self.xy.x - self.size[0] / 2.0 - self.opening
    }

    /// Centre of the handle bar.
    pub fn handle(&self) -> Vector3<f64> {
        Vector3::new(self.front_x() - self.handle_standoff, self.xy.y, self.handle_z)
    }

    /// Whether a point is over the cabinet body.
    pub fn over(&self, p: Vector2<f64>) -> bool {
        let d = p - self.xy;
        d.x.abs() <= self.size[0] / 2.0 && d.y.abs() <= self.size[1] / 2.0
    }
}

/// What the gripper holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Grasp {
    /// An object, with its pose in the TCP frame at grasp time.
    Object {
        /// Index into [`World::objects`].
        index: usize,
        /// Object pose in the TCP frame.
        relative: Isometry3<f64>,
        /// Held width (the fingers stop at half of it).
        width: f64,
    },
    /// The drawer handle.
    Handle {
        /// TCP position at grasp time.
        tcp0: Vector3<f64>,
        /// Drawer opening at grasp time.
        opening0: f64,
        /// Held width.
        width: f64,
    },
}

impl Grasp {
    /// The held width (m).
    pub fn width(&self) -> f64 {
        match *self {
            Grasp::Object { width, .. } | Grasp::Handle { width, .. } => width,
        }
    }
}

/// Gripper pose and finger position, as the rules see it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GripperState {
    /// TCP pose (`panda_grasptarget`): z = approach axis, y = finger axis.
    pub tcp: Isometry3<f64>,
    /// Finger position (half the opening, m).
    pub finger: f64,
}

impl GripperState {
    /// The finger axis projected onto the table plane (unit; +x when degenerate).
    pub fn finger_axis_xy(&self) -> Vector2<f64> {
        let y = self.tcp.rotation * Vector3::y();
        let v = Vector2::new(y.x, y.y);
        let n = v.norm();
        if n > 1e-9 {
            v / n
        } else {
            Vector2::x()
        }
    }
}

/// Everything the rules act on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct World {
    /// Movable objects.
    pub objects: Vec<Object>,
    /// Goal discs.
    pub targets: Vec<TargetDisc>,
    /// The open box, when the scene has one.
    pub container: Option<Container>,
    /// The drawer cabinet, when the scene has one.
    pub drawer: Option<Drawer>,
    /// What the gripper holds.
    pub grasp: Option<Grasp>,
}

fn yaw_of(r: &UnitQuaternion<f64>) -> f64 {
    let x = r * Vector3::x();
    x.y.atan2(x.x)
}

fn xy(v: &Vector3<f64>) -> Vector2<f64> {
    Vector2::new(v.x, v.y)
}

impl World {
    /// Index of the first object with this colour and noun.
    pub fn find(&self, colour: Colour, noun: &str) -> Option<usize> {
        self.objects.iter().position(|o| o.colour == colour && o.shape.noun() == noun)
    }

    /// The goal disc with this colour.
    pub fn target(&self, colour: Colour) -> Option<&TargetDisc> {
        self.targets.iter().find(|t| t.colour == colour)
    }

    /// Index of the held object, if any.
    pub fn held_object(&self) -> Option<usize> {
        match self.grasp {
            Some(Grasp::Object { index, .. }) => Some(index),
            _ => None,
        }
    }

    /// Whether object `i` rests, directly or through a stack, on object `j`.
    fn rests_on(&self, i: usize, j: usize) -> bool {
        let mut cur = i;
        for _ in 0..self.objects.len() {
            match self.objects[cur].support {
                Some(Support::Object(k)) if k == j => return true,
                Some(Support::Object(k)) if k < self.objects.len() => cur = k,
                _ => return false,
            }
        }
        false
    }

    /// The highest support under object `i`'s centre that is not above its current bottom.
    fn support_under(&self, i: usize) -> (Support, f64) {
        let o = &self.objects[i];
        let p = xy(&o.pos);
        let bottom = o.bottom() + 1e-6;
        let mut best = (Support::Table, 0.0);
        if let Some(c) = &self.container {
            if c.inside(p) {
                best = (Support::ContainerFloor, c.floor);
            } else if c.over(p) && c.height <= bottom {
                best = (Support::ContainerRim, c.height);
            }
        }
        if let Some(d) = &self.drawer {
            if d.over(p) && d.size[2] <= bottom && d.size[2] > best.1 {
                best = (Support::Cabinet, d.size[2]);
            }
        }
        for (j, q) in self.objects.iter().enumerate() {
            if j == i || q.support.is_none() || self.rests_on(j, i) {
                continue;
            }
            let top = q.top();
            if top <= bottom && top > best.1 && q.shape.covers(q.yaw, p - xy(&q.pos)) {
                best = (Support::Object(j), top);
            }
        }
        best
    }

    /// Drops object `i` onto the highest surface below it (rule 5).
    pub fn settle(&mut self, i: usize) {
        if i >= self.objects.len() {
            return;
        }
        let (s, z) = self.support_under(i);
        let o = &mut self.objects[i];
        o.pos.z = z + o.shape.height() / 2.0;
        o.support = Some(s);
    }

    /// Re-settles every free object whose support is gone (lowest first, so stacks fall in order).
    pub fn settle_all(&mut self) {
        let mut order: Vec<usize> = (0..self.objects.len()).filter(|&i| self.objects[i].support.is_some()).collect();
        order.sort_by(|&a, &b| self.objects[a].pos.z.total_cmp(&self.objects[b].pos.z).then(a.cmp(&b)));
        for i in order {
            let needs = match self.objects[i].support {
                Some(Support::Object(j)) => {
                    j >= self.objects.len()
                        || self.objects[j].support.is_none()
                        || !self.objects[j]
                            .shape
                            .covers(self.objects[j].yaw, xy(&self.objects[i].pos) - xy(&self.objects[j].pos))
                        || (self.objects[j].top() - self.objects[i].bottom()).abs() > 1e-6
                }
                Some(Support::ContainerFloor) | Some(Support::ContainerRim) => {
                    self.container.as_ref().is_none_or(|c| !c.over(xy(&self.objects[i].pos)))
                }
                Some(Support::Cabinet) => self.drawer.as_ref().is_none_or(|d| !d.over(xy(&self.objects[i].pos))),
                Some(Support::Table) | None => false,
            };
            if needs {
                self.settle(i);
            }
        }
    }

    /// Applies the contact rules for one sub-step in which the gripper moves from `prev` to
    /// `next` (with `next.finger` the finger position the controller wants). Returns the finger
    /// position after contact (the fingers stop on a held object).
    pub fn update(&mut self, prev: &GripperState, next: &GripperState) -> f64 {
        let mut finger = next.finger.clamp(0.0, FINGER_MAX);
        // 1-2: follow / release.
        if let Some(g) = self.grasp.clone() {
            let half = g.width() / 2.0;
            if finger > half + RELEASE_MARGIN {
                self.grasp = None;
                if let Grasp::Object { index, .. } = g {
                    if index < self.objects.len() {
                        self.objects[index].support = Some(Support::Table);
                        self.settle(index);
                    }
                }
            } else {
                finger = finger.max(half);
                match g {
                    Grasp::Object { index, relative, .. } => {
                        if let Some(o) = self.objects.get_mut(index) {
                            let pose = next.tcp * relative;
                            o.pos = pose.translation.vector;
                            o.yaw = yaw_of(&pose.rotation);
                        }
                    }
                    Grasp::Handle { tcp0, opening0, .. } => {
                        if let Some(d) = &mut self.drawer {
                            // Pulling toward −x opens.
                            d.opening = (opening0 + (tcp0.x - next.tcp.translation.vector.x)).clamp(0.0, DRAWER_TRAVEL);
                            if (d.handle() - next.tcp.translation.vector).norm() > HANDLE_SLIP {
                                self.grasp = None;
                            }
                        }
                    }
                }
            }
        }
        // 3: grasp.
        if self.grasp.is_none() && finger < prev.finger {
            finger = self.try_grasp(prev.finger, finger, next);
        }
        // 4: push.
        self.push(prev, next, finger);
        // 5: resting.
        self.settle_all();
        finger
    }

    fn try_grasp(&mut self, f_prev: f64, f_new: f64, g: &GripperState) -> f64 {
        let u = g.finger_axis_xy();
        let v = Vector2::new(-u.y, u.x);
        let inv = g.tcp.inverse();
        // (distance to finger axis centre, candidate, width)
        let mut best: Option<(f64, Option<usize>, f64)> = None;
        let mut consider = |centre: Vector3<f64>, width: f64, across: f64, who: Option<usize>| {
            let l = inv * nalgebra::Point3::from(centre);
            let half = width / 2.0;
            let ok = width <= 2.0 * FINGER_MAX
                && f_prev >= half
                && f_new < half
                && l.y.abs() <= f_prev
                && l.x.abs() <= across / 2.0 + 0.01
                && (-0.045..=0.02).contains(&l.z);
            if ok {
                let d = l.coords.norm();
                if best.as_ref().is_none_or(|b| d < b.0) {
                    best = Some((d, who, width));
                }
            }
        };
        for (i, o) in self.objects.iter().enumerate() {
            if o.support.is_some() {
                consider(o.pos, o.shape.width_along(o.yaw, u), o.shape.width_along(o.yaw, v), Some(i));
            }
        }
        if let Some(d) = &self.drawer {
            let (sx, sy) = (d.handle_size[0], d.handle_size[1]);
            consider(d.handle(), box_width_along(sx, sy, 0.0, u), box_width_along(sx, sy, 0.0, v), None);
        }
        let Some((_, who, width)) = best else { return f_new };
        match who {
            Some(index) => {
                let relative = g.tcp.inverse() * self.objects[index].pose();
                self.objects[index].support = None;
                self.grasp = Some(Grasp::Object { index, relative, width });
            }
            None => {
                let opening0 = self.drawer.as_ref().map_or(0.0, |d| d.opening);
                self.grasp = Some(Grasp::Handle { tcp0: g.tcp.translation.vector, opening0, width });
            }
        }
        width / 2.0
    }

    fn push(&mut self, prev: &GripperState, next: &GripperState, finger: f64) {
        let p0 = xy(&prev.tcp.translation.vector);
        let p1 = xy(&next.tcp.translation.vector);
        let motion = p1 - p0;
        let len = motion.norm();
        if len < PUSH_MIN_MOTION {
            return;
        }
        let m = motion / len;
        let z = next.tcp.translation.vector.z;
        let (zlo, zhi) = (z - 0.005, z + 0.045);
        let tips_prev = fingertips(prev, prev.finger);
        let tips = fingertips(next, finger);
        let held = self.held_object();
        for i in 0..self.objects.len() {
            let o = &self.objects[i];
            if Some(i) == held || o.support.is_none() || o.top() < zlo || o.bottom() > zhi {
                continue;
            }
            let c = xy(&o.pos);
            let r = o.shape.footprint_radius() + FINGER_RADIUS;
            let mut shift: f64 = 0.0;
            for (t, tp) in tips.iter().zip(&tips_prev) {
                let v = c - t;
                // Only what a fingertip overlaps and moves into (not what it leaves).
                if v.norm() >= r || v.norm() > (c - tp).norm() + 1e-12 {
                    continue;
                }
                // Smallest s ≥ 0 with |v + s m| = r.
                let b = v.dot(&m);
                let s = -b + (b * b - v.norm_squared() + r * r).max(0.0).sqrt();
                shift = shift.max(s);
            }
            if shift <= 0.0 {
                continue;
            }
            let d = m * shift;
            let movers: Vec<usize> = (0..self.objects.len()).filter(|&k| k == i || self.rests_on(k, i)).collect();
            for k in movers {
                self.objects[k].pos.x += d.x;
                self.objects[k].pos.y += d.y;
            }
            self.settle(i);
        }
    }
}

/// Horizontal motion per sub-step below which nothing is pushed (IK jitter), m.
pub const PUSH_MIN_MOTION: f64 = 1e-5;

/// Centres of the two fingertip discs: `tcp ± u (finger + FINGER_RADIUS)` (inner faces at the
/// finger position).
pub fn fingertips(g: &GripperState, finger: f64) -> [Vector2<f64>; 2] {
    let u = g.finger_axis_xy();
    let c = xy(&g.tcp.translation.vector);
    let o = finger + FINGER_RADIUS;
    [c + u * o, c - u * o]
}

/// How far behind a target point the TCP stops so that a closed-gripper push along a line
/// leaves an object of footprint radius `r` centred on it.
pub fn push_standoff(r: f64) -> f64 {
    let rr = r + FINGER_RADIUS;
    (rr * rr - FINGER_RADIUS * FINGER_RADIUS).max(0.0).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn down_tcp(x: f64, y: f64, z: f64) -> Isometry3<f64> {
        // z down, y along world −y (the Panda's home orientation).
        let r = UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(
            nalgebra::Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0),
        ));
        Isometry3::from_parts(Translation3::new(x, y, z), r)
    }

    fn g(x: f64, y: f64, z: f64, f: f64) -> GripperState {
        GripperState { tcp: down_tcp(x, y, z), finger: f }
    }

    fn cube(x: f64, y: f64, c: Colour) -> Object {
        Object {
            shape: Shape::Cube { size: 0.04 },
            colour: c,
            pos: Vector3::new(x, y, 0.02),
            yaw: 0.0,
            support: Some(Support::Table),
        }
    }

    #[test]
    fn grasp_carry_release_drop() {
        let mut w = World { objects: vec![cube(0.5, 0.0, Colour::Red)], ..Default::default() };
        // Closing far away grasps nothing.
        let f = w.update(&g(0.4, 0.0, 0.02, 0.04), &g(0.4, 0.0, 0.02, 0.0));
        assert_eq!(f, 0.0);
        assert!(w.grasp.is_none());
        // Closing around the cube grasps it; the fingers stop at half its width.
        let f = w.update(&g(0.5, 0.0, 0.02, 0.04), &g(0.5, 0.0, 0.02, 0.01));
        assert!((f - 0.02).abs() < 1e-12);
        assert_eq!(w.held_object(), Some(0));
        // Carried: keeps its pose relative to the TCP.
        let f = w.update(&g(0.5, 0.0, 0.02, f), &g(0.55, 0.1, 0.2, 0.0));
        assert!((f - 0.02).abs() < 1e-12);
        assert!((w.objects[0].pos - Vector3::new(0.55, 0.1, 0.2)).norm() < 1e-9);
        // Released: drops to the table.
        w.update(&g(0.55, 0.1, 0.2, f), &g(0.55, 0.1, 0.2, 0.04));
        assert!(w.grasp.is_none());
        assert_eq!(w.objects[0].support, Some(Support::Table));
        assert!((w.objects[0].pos.z - 0.02).abs() < 1e-12);
    }

    #[test]
    fn closed_fingers_do_not_grasp_and_offset_objects_are_missed() {
        let mut w = World { objects: vec![cube(0.5, 0.0, Colour::Red)], ..Default::default() };
        // Fingers already narrower than the cube: no grasp.
        w.update(&g(0.5, 0.0, 0.02, 0.015), &g(0.5, 0.0, 0.02, 0.0));
        assert!(w.grasp.is_none());
        // Too high above it.
        w.update(&g(0.5, 0.0, 0.12, 0.04), &g(0.5, 0.0, 0.12, 0.0));
        assert!(w.grasp.is_none());
        // Off to the side across the fingers.
        w.update(&g(0.55, 0.0, 0.02, 0.04), &g(0.55, 0.0, 0.02, 0.0));
        assert!(w.grasp.is_none());
    }

    #[test]
    fn stacking_and_container() {
        let mut w = World {
            objects: vec![cube(0.5, 0.0, Colour::Red), cube(0.6, 0.1, Colour::Blue)],
            container: Some(Container {
                xy: Vector2::new(0.4, -0.2),
                inner_half: 0.06,
                wall: 0.01,
                height: 0.05,
                floor: 0.01,
                colour: [0.5; 3],
            }),
            ..Default::default()
        };
        let f = w.update(&g(0.6, 0.1, 0.02, 0.04), &g(0.6, 0.1, 0.02, 0.0));
        w.update(&g(0.6, 0.1, 0.02, f), &g(0.505, 0.005, 0.07, f));
        w.update(&g(0.505, 0.005, 0.07, f), &g(0.505, 0.005, 0.07, 0.04));
        assert_eq!(w.objects[1].support, Some(Support::Object(0)));
        assert!((w.objects[1].pos.z - 0.06).abs() < 1e-12);
        // Taking the bottom one away makes the top one fall to the table.
        let f = w.update(&g(0.5, 0.0, 0.02, 0.04), &g(0.5, 0.0, 0.02, 0.0));
        assert_eq!(w.held_object(), Some(0));
        assert_eq!(w.objects[1].support, Some(Support::Table));
        assert!((w.objects[1].pos.z - 0.02).abs() < 1e-12);
        // Into the box: rests on its floor.
        w.update(&g(0.5, 0.0, 0.02, f), &g(0.4, -0.2, 0.1, f));
        w.update(&g(0.4, -0.2, 0.1, f), &g(0.4, -0.2, 0.1, 0.04));
        assert_eq!(w.objects[0].support, Some(Support::ContainerFloor));
        assert!((w.objects[0].pos.z - 0.03).abs() < 1e-12);
    }

    #[test]
    fn push_moves_along_motion() {
        let mut w = World { objects: vec![cube(0.5, 0.0, Colour::Red)], ..Default::default() };
        // Fingers closed, sweeping +x at table height into the cube.
        let mut x = 0.4;
        while x < 0.55 {
            w.update(&g(x, 0.0, 0.015, 0.0), &g(x + 0.005, 0.0, 0.015, 0.0));
            x += 0.005;
        }
        let o = &w.objects[0];
        assert!(o.pos.y.abs() < 1e-12, "pushed along the motion only");
        assert!((o.pos.x - (x + push_standoff(0.02))).abs() < 1e-6, "{}", o.pos.x);
        // Above the object: no push.
        let before = w.objects[0].pos;
        w.update(&g(o.pos.x - 0.05, 0.0, 0.1, 0.0), &g(o.pos.x + 0.05, 0.0, 0.1, 0.0));
        assert_eq!(w.objects[0].pos, before);
    }

    #[test]
    fn drawer_pull_and_slip() {
        let mut w = World {
            drawer: Some(Drawer {
                xy: Vector2::new(0.65, 0.0),
                size: [0.16, 0.24, 0.1],
                opening: 0.0,
                handle_z: 0.06,
                handle_standoff: 0.035,
                handle_size: [0.016, 0.08],
                colour: [0.6; 3],
            }),
            ..Default::default()
        };
        let h = w.drawer.as_ref().map(|d| d.handle()).unwrap_or_default();
        // Fingers across x: rotate the TCP 90° about z.
        let rot = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2);
        let at = |x: f64, f: f64| GripperState {
            tcp: Isometry3::from_parts(Translation3::new(x, h.y, h.z), rot * down_tcp(0.0, 0.0, 0.0).rotation),
            finger: f,
        };
        let f = w.update(&at(h.x, 0.02), &at(h.x, 0.0));
        assert!(matches!(w.grasp, Some(Grasp::Handle { .. })));
        assert!((f - 0.008).abs() < 1e-12);
        w.update(&at(h.x, f), &at(h.x - 0.15, f));
        assert!((w.drawer.as_ref().map_or(0.0, |d| d.opening) - 0.15).abs() < 1e-12);
        // Pulling past the travel limit slips.
        w.update(&at(h.x - 0.15, f), &at(h.x - 0.3, f));
        assert!(w.grasp.is_none());
        assert!((w.drawer.as_ref().map_or(0.0, |d| d.opening) - DRAWER_TRAVEL).abs() < 1e-12);
    }
}
