//! Tasks: language instructions, scene sampling per seed, success checks, and the seen / unseen
//! splits.
//!
//! | kind | instruction | success |
//! |---|---|---|
//! | reach | "reach the {c} disc" | TCP within 3 cm (horizontally) of the disc centre and below 8 cm |
//! | push | "push the {c} {shape} to the {t} target" | object resting on the table with its centre within the target radius |
//! | place in box | "put the {c} {shape} in the box" | object free, resting on the box floor |
//! | place on target | "put the {c} {shape} on the {t} target" | object free, on the table, centre within the target radius |
//! | stack | "stack the {a} cube on the {b} cube" | cube `a` free, resting on cube `b` |
//! | open drawer | "open the drawer" | opening ≥ 0.15 m (travel 0.2 m) |
//! | close drawer | "close the drawer" | opening ≤ 0.02 m (starts at 0.12–0.2 m) |
//!
//! Scenes (per seed, from a SplitMix stream keyed by the task name and the seed): object sizes,
//! positions and yaws, 1–2 *foil* objects (real objects of other colours that the instruction
//! does not name, so the policy has to ground the words), the container or drawer placement,
//! and a small perturbation of the arm's start configuration. Visual perturbations come from a
//! separate stream, so switching them on or off never changes the physical scene.
//!
//! **Seen split** (training): unperturbed scenes, one set of object/colour/goal compositions.
//! **Video-only split** (`video/…`): other compositions, unperturbed, that training may see as
//! video only (frames and the instruction, no states or actions).
//! **Unseen split** (zero-shot evaluation): compositions that never occur in the seen split
//! (pushing cubes, cylinders into the box, cubes onto targets, reversed and new stacking pairs,
//! new colours for each role), and every unseen scene is visually perturbed (lighting,
//! table/background colour, 2 distractors, camera jitter).

use crate::error::SimError;
use crate::render::Perturbations;
use crate::world::{Colour, Container, Drawer, Object, Shape, Support, TargetDisc, World};
use nalgebra::{Vector2, Vector3};
use serde::{Deserialize, Serialize};
use zima_embodiments::kinematics::SplitMix;

/// Object shape named by an instruction.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ShapeKind {
    /// A cube.
    Cube,
    /// A cylinder.
    Cylinder,
}

impl ShapeKind {
    /// The word used in instructions.
    pub fn noun(self) -> &'static str {
        match self {
            ShapeKind::Cube => "cube",
            ShapeKind::Cylinder => "cylinder",
        }
    }
}

/// An object named by an instruction.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct ObjectRef {
    /// Its shape.
    pub shape: ShapeKind,
    /// Its colour.
    pub colour: Colour,
}

impl ObjectRef {
    /// Shortcut.
    pub const fn new(shape: ShapeKind, colour: Colour) -> ObjectRef {
        ObjectRef { shape, colour }
    }

    fn words(&self) -> String {
        format!("{} {}", self.colour.name(), self.shape.noun())
    }
}

/// What a task asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum TaskKind {
    /// Move the gripper to a disc.
    Reach {
        /// The disc's colour.
        disc: Colour,
    },
    /// Push an object onto a target disc.
    Push {
        /// The object.
        object: ObjectRef,
        /// The target's colour.
        target: Colour,
    },
    /// Pick an object and put it in the box.
    PlaceInBox {
        /// The object.
        object: ObjectRef,
    },
    /// Pick an object and put it on a target disc.
    PlaceOnTarget {
        /// The object.
        object: ObjectRef,
        /// The target's colour.
        target: Colour,
    },
    /// Put one cube on another.
    Stack {
        /// The cube to move.
        top: Colour,
        /// The cube to put it on.
        bottom: Colour,
    },
    /// Pull the drawer open.
    OpenDrawer,
    /// Push the drawer closed.
    CloseDrawer,
}

impl TaskKind {
    /// The language instruction.
    pub fn instruction(&self) -> String {
        match self {
            TaskKind::Reach { disc } => format!("reach the {} disc", disc.name()),
            TaskKind::Push { object, target } => format!("push the {} to the {} target", object.words(), target.name()),
            TaskKind::PlaceInBox { object } => format!("put the {} in the box", object.words()),
            TaskKind::PlaceOnTarget { object, target } => {
                format!("put the {} on the {} target", object.words(), target.name())
            }
            TaskKind::Stack { top, bottom } => format!("stack the {} cube on the {} cube", top.name(), bottom.name()),
            TaskKind::OpenDrawer => "open the drawer".into(),
            TaskKind::CloseDrawer => "close the drawer".into(),
        }
    }

    /// Episode length limit (control steps at 15 Hz).
    pub fn max_steps(&self) -> usize {
        match self {
            TaskKind::Reach { .. } => 60,
            TaskKind::Push { .. } => 150,
            TaskKind::PlaceInBox { .. } | TaskKind::PlaceOnTarget { .. } | TaskKind::Stack { .. } => 180,
            TaskKind::OpenDrawer | TaskKind::CloseDrawer => 150,
        }
    }

    /// Colours the scene must not reuse for foils.
    fn named_colours(&self) -> Vec<Colour> {
        match *self {
            TaskKind::Reach { disc } => vec![disc],
            TaskKind::Push { object, target } | TaskKind::PlaceOnTarget { object, target } => {
                vec![object.colour, target]
            }
            TaskKind::PlaceInBox { object } => vec![object.colour],
            TaskKind::Stack { top, bottom } => vec![top, bottom],
            TaskKind::OpenDrawer | TaskKind::CloseDrawer => vec![],
        }
    }
}

/// A concrete task: what to do, how the scene looks, how long an episode may last.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct TaskSpec {
    /// Unique name (snake_case, e.g. `pick_place/red_cube/box`).
    pub name: String,
    /// What to do.
    pub kind: TaskKind,
    /// Visual perturbations.
    pub perturbations: Perturbations,
    /// Number of foil objects (real, not named by the instruction); at most [`MAX_FOILS`] are
    /// placed.
    pub foils: usize,
    /// Episode length limit (control steps).
    pub max_steps: usize,
}

impl TaskSpec {
    /// A task with the default episode limit, 2 foils, no perturbations.
    pub fn new(kind: TaskKind) -> TaskSpec {
        TaskSpec {
            name: default_name(&kind),
            kind,
            perturbations: Perturbations::default(),
            foils: 2,
            max_steps: kind.max_steps(),
        }
    }

    /// The same task with perturbations.
    pub fn perturbed(mut self, p: Perturbations) -> TaskSpec {
        self.perturbations = p;
        self
    }

    /// The instruction.
    pub fn instruction(&self) -> String {
        self.kind.instruction()
    }

    /// Samples the physical scene for `seed` (independent of the perturbations).
    pub fn sample_world(&self, seed: u64) -> World {
        sample_world(&self.kind, self.foils, seed)
    }

    /// Whether the world state satisfies the task (`tcp`: gripper position).
    pub fn success(&self, world: &World, tcp: &Vector3<f64>) -> bool {
        success(&self.kind, world, tcp)
    }

    /// How far the world is from the task's goal (see [`goal_distance`]).
    pub fn goal_distance(&self, world: &World, tcp: &Vector3<f64>) -> f64 {
        goal_distance(&self.kind, world, tcp)
    }
}

fn default_name(kind: &TaskKind) -> String {
    let o = |r: &ObjectRef| format!("{}_{}", r.colour.name(), r.shape.noun());
    match kind {
        TaskKind::Reach { disc } => format!("reach/{}_disc", disc.name()),
        TaskKind::Push { object, target } => format!("push/{}/{}_target", o(object), target.name()),
        TaskKind::PlaceInBox { object } => format!("pick_place/{}/box", o(object)),
        TaskKind::PlaceOnTarget { object, target } => format!("pick_place/{}/{}_target", o(object), target.name()),
        TaskKind::Stack { top, bottom } => format!("stack/{}_cube/{}_cube", top.name(), bottom.name()),
        TaskKind::OpenDrawer => "drawer/open".into(),
        TaskKind::CloseDrawer => "drawer/close".into(),
    }
}

use Colour::*;
use ShapeKind::{Cube, Cylinder};

/// The seen (training) split.
pub fn seen() -> Vec<TaskSpec> {
    [
        TaskKind::Reach { disc: Red },
        TaskKind::Reach { disc: Blue },
        TaskKind::Push { object: ObjectRef::new(Cylinder, Green), target: Red },
        TaskKind::Push { object: ObjectRef::new(Cylinder, Blue), target: Yellow },
        TaskKind::PlaceInBox { object: ObjectRef::new(Cube, Red) },
        TaskKind::PlaceInBox { object: ObjectRef::new(Cube, Green) },
        TaskKind::PlaceOnTarget { object: ObjectRef::new(Cylinder, Yellow), target: Blue },
        TaskKind::Stack { top: Yellow, bottom: Purple },
        TaskKind::Stack { top: Red, bottom: Blue },
        TaskKind::OpenDrawer,
        TaskKind::CloseDrawer,
    ]
    .into_iter()
    .map(TaskSpec::new)
    .collect()
}

/// The unseen (zero-shot) split: new compositions, perturbed scenes.
pub fn unseen() -> Vec<TaskSpec> {
    [
        TaskKind::Reach { disc: Orange },
        TaskKind::Push { object: ObjectRef::new(Cube, Blue), target: Green },
        TaskKind::Push { object: ObjectRef::new(Cylinder, Purple), target: Orange },
        TaskKind::PlaceInBox { object: ObjectRef::new(Cylinder, Blue) },
        TaskKind::PlaceOnTarget { object: ObjectRef::new(Cube, Purple), target: Green },
        TaskKind::Stack { top: Blue, bottom: Red },
        TaskKind::Stack { top: Orange, bottom: Green },
        TaskKind::OpenDrawer,
        TaskKind::CloseDrawer,
    ]
    .into_iter()
    .map(|k| {
        let mut t = TaskSpec::new(k).perturbed(Perturbations::all(2));
        t.name = format!("unseen/{}", t.name);
        t
    })
    .collect()
}

/// The video-only split: tasks a policy may see as video (frames and the instruction, no
/// states, no actions) but never as action data — new compositions of the seen kinds, on
/// unperturbed scenes like the seen split's. Evaluating on them measures what a world model
/// pre-trained on video transfers to tasks without action data (docs/design.md §5, stage I).
pub fn video_only() -> Vec<TaskSpec> {
    [
        TaskKind::Reach { disc: Green },
        TaskKind::Push { object: ObjectRef::new(Cylinder, Yellow), target: Green },
        TaskKind::PlaceInBox { object: ObjectRef::new(Cube, Yellow) },
        TaskKind::PlaceOnTarget { object: ObjectRef::new(Cylinder, Green), target: Red },
        TaskKind::Stack { top: Purple, bottom: Yellow },
    ]
    .into_iter()
    .map(|k| {
        let mut t = TaskSpec::new(k);
        t.name = format!("video/{}", t.name);
        t
    })
    .collect()
}

/// Every task of the three splits (seen, video-only, unseen).
pub fn all() -> Vec<TaskSpec> {
    let mut v = seen();
    v.extend(video_only());
    v.extend(unseen());
    v
}

/// Looks a task up by name in the three splits.
pub fn by_name(name: &str) -> Result<TaskSpec, SimError> {
    let all = all();
    all.iter()
        .find(|t| t.name == name)
        .cloned()
        .ok_or_else(|| SimError::UnknownTask { name: name.into(), known: all.iter().map(|t| t.name.clone()).collect() })
}

/// FNV-1a of a string (stable across platforms and releases).
pub fn fnv1a(s: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in s.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// The physics stream for a task kind and seed.
pub fn physics_rng(kind: &TaskKind, seed: u64) -> SplitMix {
    SplitMix(fnv1a(&default_name(kind)) ^ seed.wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

/// The visuals stream for a task kind and seed (never used by the physics).
pub fn visual_rng(kind: &TaskKind, seed: u64) -> SplitMix {
    SplitMix(fnv1a(&default_name(kind)).rotate_left(17) ^ seed.wrapping_mul(0xD1B5_4A32_D192_ED03) ^ 0x0B5E_55ED)
}

/// Most foils a scene gets.
pub const MAX_FOILS: usize = 4;

/// Workspace region where objects are placed.
const X_RANGE: (f64, f64) = (0.38, 0.62);
const Y_RANGE: (f64, f64) = (-0.22, 0.22);

struct Placer {
    taken: Vec<(Vector2<f64>, f64)>,
}

impl Placer {
    fn free(&self, p: Vector2<f64>, r: f64) -> bool {
        self.taken.iter().all(|(q, rq)| (p - q).norm() > r + rq + 0.03)
    }

    /// Rejection-samples a free spot; falls back to the least crowded of the tries.
    fn place(&mut self, rng: &mut SplitMix, r: f64, x: (f64, f64), y: (f64, f64)) -> Vector2<f64> {
        let mut best = (f64::NEG_INFINITY, Vector2::new(x.0, y.0));
        for _ in 0..200 {
            let p = Vector2::new(rng.range(x.0, x.1), rng.range(y.0, y.1));
            if self.free(p, r) {
                self.taken.push((p, r));
                return p;
            }
            let clear = self.taken.iter().map(|(q, rq)| (p - q).norm() - r - rq).fold(f64::INFINITY, f64::min);
            if clear > best.0 {
                best = (clear, p);
            }
        }
        self.taken.push((best.1, r));
        best.1
    }
}

fn object(rng: &mut SplitMix, shape: ShapeKind, colour: Colour, xy: Vector2<f64>) -> Object {
    let s = match shape {
        ShapeKind::Cube => Shape::Cube { size: rng.range(0.04, 0.05) },
        ShapeKind::Cylinder => Shape::Cylinder { radius: rng.range(0.018, 0.024), height: rng.range(0.045, 0.06) },
    };
    let yaw = rng.range(-std::f64::consts::FRAC_PI_4, std::f64::consts::FRAC_PI_4);
    Object { shape: s, colour, pos: Vector3::new(xy.x, xy.y, s.height() / 2.0), yaw, support: Some(Support::Table) }
}

fn target(rng: &mut SplitMix, colour: Colour, xy: Vector2<f64>) -> TargetDisc {
    let _ = rng.unit();
    TargetDisc { colour, xy, radius: 0.04 }
}

/// Samples the physical scene of a task kind (see the module docs).
pub fn sample_world(kind: &TaskKind, foils: usize, seed: u64) -> World {
    let mut rng = physics_rng(kind, seed);
    let mut w = World::default();
    let mut pl = Placer { taken: Vec::new() };
    // Keep-out zone for foils along a push path.
    let mut path: Option<(Vector2<f64>, Vector2<f64>)> = None;
    match *kind {
        TaskKind::Reach { disc } => {
            let p = pl.place(&mut rng, 0.045, X_RANGE, Y_RANGE);
            w.targets.push(target(&mut rng, disc, p));
            // A second, unnamed disc so the colour matters.
            let other = pick_colour(&mut rng, &kind.named_colours());
            let q = pl.place(&mut rng, 0.045, X_RANGE, Y_RANGE);
            w.targets.push(target(&mut rng, other, q));
        }
        TaskKind::Push { object: o, target: t } => {
            // Target, then the object 12–20 cm away with a reachable approach point behind it.
            let mut tp = Vector2::new(0.5, 0.0);
            let mut op = Vector2::new(0.5, 0.15);
            for _ in 0..200 {
                tp = Vector2::new(rng.range(0.42, 0.6), rng.range(-0.18, 0.18));
                let a = rng.range(-std::f64::consts::PI, std::f64::consts::PI);
                let d = rng.range(0.12, 0.2);
                op = tp + Vector2::new(a.cos(), a.sin()) * d;
                let start = op + (op - tp).normalize() * 0.09;
                let inside =
                    |p: Vector2<f64>, m: f64| p.x > X_RANGE.0 - m && p.x < X_RANGE.1 + m && p.y.abs() < Y_RANGE.1 + m;
                if inside(op, 0.0) && inside(start, 0.06) {
                    break;
                }
            }
            pl.taken.push((tp, 0.04));
            w.targets.push(target(&mut rng, t, tp));
            let obj = object(&mut rng, o.shape, o.colour, op);
            pl.taken.push((op, obj.shape.footprint_radius()));
            w.objects.push(obj);
            path = Some((op + (op - tp).normalize() * 0.09, tp));
        }
        TaskKind::PlaceInBox { object: o } => {
            let c = pl.place(&mut rng, 0.11, X_RANGE, Y_RANGE);
            w.container = Some(Container {
                xy: c,
                inner_half: 0.065,
                wall: 0.008,
                height: 0.05,
                floor: 0.008,
                colour: [0.62, 0.58, 0.50],
            });
            let p = pl.place(&mut rng, 0.025, X_RANGE, Y_RANGE);
            w.objects.push(object(&mut rng, o.shape, o.colour, p));
        }
        TaskKind::PlaceOnTarget { object: o, target: t } => {
            let tp = pl.place(&mut rng, 0.04, X_RANGE, Y_RANGE);
            w.targets.push(target(&mut rng, t, tp));
            let p = pl.place(&mut rng, 0.025, X_RANGE, Y_RANGE);
            w.objects.push(object(&mut rng, o.shape, o.colour, p));
        }
        TaskKind::Stack { top, bottom } => {
            let p = pl.place(&mut rng, 0.03, X_RANGE, Y_RANGE);
            w.objects.push(object(&mut rng, ShapeKind::Cube, top, p));
            let q = pl.place(&mut rng, 0.03, X_RANGE, Y_RANGE);
            w.objects.push(object(&mut rng, ShapeKind::Cube, bottom, q));
        }
        TaskKind::OpenDrawer | TaskKind::CloseDrawer => {
            let xy = Vector2::new(rng.range(0.62, 0.68), rng.range(-0.15, 0.15));
            let opening =
                if matches!(kind, TaskKind::OpenDrawer) { rng.range(0.0, 0.03) } else { rng.range(0.12, 0.2) };
            w.drawer = Some(Drawer {
                xy,
                size: [0.16, 0.24, 0.1],
                opening,
                handle_z: 0.06,
                handle_standoff: 0.035,
                handle_size: [0.016, 0.08],
                colour: [0.72, 0.60, 0.45],
            });
            // Cabinet plus the pull-out zone in front of it.
            pl.taken.push((Vector2::new(xy.x - 0.1, xy.y), 0.2));
        }
    }
    let named = kind.named_colours();
    let mut used = named.clone();
    for _ in 0..foils.min(MAX_FOILS) {
        let colour = pick_colour(&mut rng, &used);
        used.push(colour);
        let shape = if rng.unit() < 0.5 { ShapeKind::Cube } else { ShapeKind::Cylinder };
        let mut p = Vector2::zeros();
        for _ in 0..50 {
            p = pl.place(&mut rng, 0.025, (0.33, 0.68), (-0.28, 0.28));
            let clear = match path {
                Some((a, b)) => seg_dist(p, a, b) > 0.08,
                None => true,
            };
            if clear {
                break;
            }
            pl.taken.pop();
        }
        if path.is_some_and(|(a, b)| seg_dist(p, a, b) <= 0.08) {
            continue;
        }
        if !pl.taken.iter().any(|(q, _)| *q == p) {
            pl.taken.push((p, 0.025));
        }
        w.objects.push(object(&mut rng, shape, colour, p));
    }
    w
}

fn seg_dist(p: Vector2<f64>, a: Vector2<f64>, b: Vector2<f64>) -> f64 {
    let ab = b - a;
    let l2 = ab.norm_squared();
    let t = if l2 > 0.0 { ((p - a).dot(&ab) / l2).clamp(0.0, 1.0) } else { 0.0 };
    (p - (a + ab * t)).norm()
}

fn pick_colour(rng: &mut SplitMix, avoid: &[Colour]) -> Colour {
    let choices: Vec<Colour> = Colour::ALL.iter().copied().filter(|c| !avoid.contains(c)).collect();
    if choices.is_empty() {
        return Colour::Cyan;
    }
    choices[(rng.next_u64() % choices.len() as u64) as usize]
}

/// Index of the object an [`ObjectRef`] names.
pub fn find(world: &World, r: &ObjectRef) -> Option<usize> {
    world.find(r.colour, r.shape.noun())
}

/// The success check of a task kind (see the module docs).
pub fn success(kind: &TaskKind, w: &World, tcp: &Vector3<f64>) -> bool {
    let on_target = |i: usize, t: Colour| {
        let (Some(o), Some(t)) = (w.objects.get(i), w.target(t)) else { return false };
        o.support == Some(Support::Table) && (Vector2::new(o.pos.x, o.pos.y) - t.xy).norm() < t.radius
    };
    match *kind {
        TaskKind::Reach { disc } => {
            w.target(disc).is_some_and(|t| (Vector2::new(tcp.x, tcp.y) - t.xy).norm() < 0.03 && tcp.z < 0.08)
        }
        TaskKind::Push { object, target } | TaskKind::PlaceOnTarget { object, target } => {
            find(w, &object).is_some_and(|i| on_target(i, target))
        }
        TaskKind::PlaceInBox { object } => {
            find(w, &object).is_some_and(|i| w.objects[i].support == Some(Support::ContainerFloor))
        }
        TaskKind::Stack { top, bottom } => match (w.find(top, "cube"), w.find(bottom, "cube")) {
            (Some(a), Some(b)) => w.objects[a].support == Some(Support::Object(b)),
            _ => false,
        },
        TaskKind::OpenDrawer => w.drawer.as_ref().is_some_and(|d| d.opening >= 0.15),
        TaskKind::CloseDrawer => w.drawer.as_ref().is_some_and(|d| d.opening <= 0.02),
    }
}

/// A graded measure of progress (metres; 0 at the goal, `inf` when a named thing is missing),
/// for diagnosing policies that come close without succeeding. Reach: the TCP's distance to
/// the disc's centre, counting height only above the success check's 8 cm. Push and place on
/// a target: the object's horizontal distance to the target's centre. Box: the object's
/// horizontal distance to the box's centre. Stack: the top cube's horizontal distance to the
/// bottom cube. Drawer: how far the opening is from the success threshold.
pub fn goal_distance(kind: &TaskKind, w: &World, tcp: &Vector3<f64>) -> f64 {
    let flat = |a: &Vector3<f64>, b: Vector2<f64>| (Vector2::new(a.x, a.y) - b).norm();
    let object = |r: &ObjectRef| find(w, r).and_then(|i| w.objects.get(i));
    let d = match *kind {
        TaskKind::Reach { disc } => w.target(disc).map(|t| flat(tcp, t.xy).hypot((tcp.z - 0.08).max(0.0))),
        TaskKind::Push { object: o, target } | TaskKind::PlaceOnTarget { object: o, target } => {
            object(&o).zip(w.target(target)).map(|(o, t)| flat(&o.pos, t.xy))
        }
        TaskKind::PlaceInBox { object: o } => object(&o).zip(w.container.as_ref()).map(|(o, c)| flat(&o.pos, c.xy)),
        TaskKind::Stack { top, bottom } => match (w.find(top, "cube"), w.find(bottom, "cube")) {
            (Some(a), Some(b)) => Some(flat(&w.objects[a].pos, Vector2::new(w.objects[b].pos.x, w.objects[b].pos.y))),
            _ => None,
        },
        TaskKind::OpenDrawer => w.drawer.as_ref().map(|d| (0.15 - d.opening).max(0.0)),
        TaskKind::CloseDrawer => w.drawer.as_ref().map(|d| (d.opening - 0.02).max(0.0)),
    };
    d.unwrap_or(f64::INFINITY)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splits_are_disjoint_and_named_uniquely() {
        let s = seen();
        let u = unseen();
        for t in &u {
            assert!(!s.iter().any(|x| x.kind == t.kind && x.perturbations == t.perturbations), "{}", t.name);
            assert_ne!(t.perturbations, Perturbations::default());
        }
        // the video-only split shares no task kind with the other two
        for t in &video_only() {
            assert!(t.name.starts_with("video/"), "{}", t.name);
            assert!(!s.iter().chain(&u).any(|x| x.kind == t.kind), "{}", t.name);
        }
        let mut names: Vec<String> = all().into_iter().map(|t| t.name).collect();
        let n = names.len();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), n);
        assert!(by_name("drawer/open").is_ok());
        assert!(matches!(by_name("nope"), Err(SimError::UnknownTask { .. })));
    }

    #[test]
    fn instructions_read_well() {
        assert_eq!(
            TaskKind::Stack { top: Yellow, bottom: Purple }.instruction(),
            "stack the yellow cube on the purple cube"
        );
        assert_eq!(
            TaskKind::PlaceInBox { object: ObjectRef::new(Cube, Red) }.instruction(),
            "put the red cube in the box"
        );
        assert_eq!(
            TaskKind::Push { object: ObjectRef::new(Cylinder, Blue), target: Green }.instruction(),
            "push the blue cylinder to the green target"
        );
    }

    #[test]
    fn scenes_are_deterministic_and_vary() {
        for t in all() {
            let a = t.sample_world(3);
            assert_eq!(a, t.sample_world(3));
            assert_ne!(a, t.sample_world(4), "{}", t.name);
        }
    }
}
