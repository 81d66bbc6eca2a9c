//! Slot mapping: which joints and chains fill which of the 100 unified coordinates, and why.
//!
//! [`SlotMapping::resolve`] starts from an **automatic proposal** computed from the tree and
//! names, then applies an optional **override file** ([`Mapping`], TOML) for what cannot be
//! guessed. Each part given in the file replaces the proposed part of that kind; parts not given
//! stay proposed unless `auto = false`.
//!
//! # The automatic proposal
//! 1. *Base*: movable joints hanging from the root (only fixed or other base joints above them)
//!    whose names contain `x_axis`, `y_axis`, `z_rotation`, `root`, `base`, `odom`, `world`,
//!    `virtual` or `mobile` → base channels, in URDF order.
//! 2. *Torso*: joints named `torso`, `waist`, `spine`, `trunk` or `chest` → torso slot (≤ 4).
//! 3. *Head and legs*: joints named `head`, `neck` or `camera`, and joints named `hip`,
//!    `knee`, `ankle`, `leg`, `thigh`, `shin`, `calf`, `foot` or `toe` → ignored (not in the unified
//!    layout; a legged robot's arms and torso still map).
//! 4. *Hands*: the deepest link with ≥ 3 child branches that carry movable joints and ≥ 6
//!    movable joints below it is a palm; every non-mimic movable joint below it is a hand joint
//!    (≤ 23, URDF order).
//! 5. *Grippers*: remaining leaf movable joints named `finger`, `gripper`, `jaw`, `claw` or
//!    `grip`, grouped by parent link. The first non-mimic one drives; the others either mimic
//!    it (URDF rule) or are *coupled* (set from the same normalised opening). The gripper value
//!    is normalised to **[0, 1], 0 = open, 1 = closed**: by default `open` = the driver's upper
//!    limit and `closed` = its lower limit (Panda fingers: 0.04 m → 0, 0 m → 1). Override
//!    `open`/`closed` in the file where a robot's sign differs.
//! 6. *Arms*: from each gripper link or palm (or, failing those, from each leaf reached through
//!    ≥ 3 unclaimed movable joints, the deepest where several hang off one chain) walk up to the
//!    root; the unclaimed movable joints on the way
//!    are the arm joints (≤ 7; a 5–6 DoF arm masks the rest of its 7-joint slot). The chain runs
//!    from the link after the base joints (the root when there is no base) to the end link, or
//!    to a fixed child of it named `tcp`, `grasp`, `ee`, `tool` or `tip`. Base and torso joints
//!    on the way stay in their own slots but still move the chain.
//! 7. *Sides*: `left`/`l_`/`_l` and `right`/`r_`/`_r` in joint or link names (also a side
//!    letter glued to a body part: `LARM_ELBOW`, `RLEG_KNEE`); a single arm goes
//!    to the **left** slots (DROID convention), two arms without names go left, right in URDF
//!    order; grippers and hands take their arm's side; a lone hand takes the robot name's side
//!    (default right).
//!
//! # Override file
//! ```toml
//! name = "so100"                  # embodiment name (default: the URDF robot name)
//! control_rate_hz = 30.0
//! cameras = ["exterior_1", "wrist"]
//! action = "joint_position"       # joint_position | joint_velocity | eef_pose | eef_delta
//! decode_from = "joints"          # joints | eef (IK from the EEF slot)
//! auto = true                     # propose the parts not given here
//! ignore = ["head_pan_joint"]
//!
//! [[arms]]
//! side = "left"
//! base_link = "Base"
//! tip_link = "Fixed_Jaw_tip"
//! # joints = [...]                # default: movable joints on the path, minus torso/base
//!
//! [[grippers]]
//! side = "left"
//! joints = ["gripper"]            # driver first
//! open = 1.1                      # driver position when fully open (default: upper limit)
//! closed = 0.0                    # driver position when closed (default: lower limit)
//!
//! [[hands]]
//! side = "right"
//! joints = ["joint_0.0", "joint_1.0"]
//!
//! [torso]
//! joints = ["torso_lift_joint"]
//!
//! [base]
//! joints = ["root_x_axis_joint", "root_y_axis_joint", "root_z_rotation_joint"]
//! # or: controller = "planar_velocity", channels = ["vx", "vy", "wz"]
//!
//! [workspace.left_arm]              # the EEF box (chain base frame, m); default: the chain's reach
//! min = [-1.0, -1.0, -0.2]
//! max = [1.0, 1.0, 1.5]
//! floor = 0.0                     # the table top: the EEF stays `clearance` above it
//! clearance = 0.01                # default 0.01
//! ```

use crate::descriptor::{JointKind, RobotDescriptor};
use crate::error::EmbodimentsError;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use std::collections::BTreeMap;
use zima_core::observation::CameraRole;
use zima_core::slots::{mask_of, Mask, Slot, SlotUse};

/// Left or right.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Side {
    /// Left (slots `left_*`).
    Left,
    /// Right (slots `right_*`).
    Right,
}

impl Side {
    /// `left` / `right`.
    pub fn name(self) -> &'static str {
        match self {
            Side::Left => "left",
            Side::Right => "right",
        }
    }
    /// EEF slot.
    pub fn eef(self) -> Slot {
        if self == Side::Left {
            Slot::LeftEef
        } else {
            Slot::RightEef
        }
    }
    /// Gripper slot.
    pub fn gripper(self) -> Slot {
        if self == Side::Left {
            Slot::LeftGripper
        } else {
            Slot::RightGripper
        }
    }
    /// Arm joints slot.
    pub fn arm(self) -> Slot {
        if self == Side::Left {
            Slot::LeftArm
        } else {
            Slot::RightArm
        }
    }
    /// Hand slot.
    pub fn hand(self) -> Slot {
        if self == Side::Left {
            Slot::LeftHand
        } else {
            Slot::RightHand
        }
    }
}

/// Native action kind of the embodiment's arms.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActionMode {
    /// Joint position targets (grippers: opening in [0, 1]).
    #[default]
    JointPosition,
    /// Joint velocity commands (integrated at the control rate).
    JointVelocity,
    /// Absolute EEF pose targets (xyz + rot6d) per arm.
    EefPose,
    /// EEF pose deltas per step (translation in the base frame, rotation left-multiplied).
    EefDelta,
}

/// Where joint-commanded decoders take arm joints from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DecodeFrom {
    /// The arm joint slots.
    #[default]
    Joints,
    /// The EEF slots, through damped-least-squares IK seeded at the current state.
    Eef,
}

/// `[[arms]]` of the override file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmMap {
    /// Side.
    pub side: Side,
    /// Chain base link.
    pub base_link: String,
    /// Chain tip (EEF) link.
    pub tip_link: String,
    /// Arm joints (default: movable joints on the path minus torso/base/mimic).
    pub joints: Option<Vec<String>>,
}

/// `[[grippers]]` of the override file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GripperMap {
    /// Side.
    pub side: Side,
    /// Joints, driver first.
    pub joints: Vec<String>,
    /// Driver position when open.
    pub open: Option<f64>,
    /// Driver position when closed.
    pub closed: Option<f64>,
}

/// `[[hands]]` of the override file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HandMap {
    /// Side.
    pub side: Side,
    /// Hand joints in slot order.
    pub joints: Vec<String>,
}

/// `[torso]` of the override file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TorsoMap {
    /// Torso joints in slot order (≤ 4).
    pub joints: Vec<String>,
}

/// `[base]` of the override file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BaseMap {
    /// Virtual base joints (planar x, y, yaw…) as base channels.
    pub joints: Option<Vec<String>>,
    /// A declared base controller (no joints in the URDF), e.g. `planar_velocity`.
    pub controller: Option<String>,
    /// Channel names of the controller (default `["vx", "vy", "wz"]`).
    pub channels: Option<Vec<String>>,
}

/// A workspace box in the override file, with the floor the end effector works over.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoxMap {
    /// Lower corner (m, chain base frame).
    pub min: [f64; 3],
    /// Upper corner.
    pub max: [f64; 3],
    /// Height of the surface under the robot (m, chain base frame: a table top, the ground).
    /// The end-effector point stays [`BoxMap::clearance`] above it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub floor: Option<f64>,
    /// How far above the floor the end-effector point stays (m, default
    /// [`DEFAULT_FLOOR_CLEARANCE`]: the fingertips reach below a gripper's TCP).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clearance: Option<f64>,
}

/// Default height of the end-effector point above a workspace floor (m).
pub const DEFAULT_FLOOR_CLEARANCE: f64 = 0.01;

impl BoxMap {
    /// The box the end effector must stay in: the lower z raised to `floor + clearance` when a
    /// floor is set.
    pub fn effective(&self) -> ([f64; 3], [f64; 3]) {
        let mut min = self.min;
        if let Some(f) = self.floor {
            min[2] = min[2].max(f + self.clearance.unwrap_or(DEFAULT_FLOOR_CLEARANCE));
        }
        (min, self.max)
    }
}

/// The override (mapping) file. See the module docs for an example.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Mapping {
    /// Embodiment name.
    pub name: Option<String>,
    /// Control rate (Hz), default 15.
    pub control_rate_hz: Option<f64>,
    /// Camera roles.
    pub cameras: Option<Vec<CameraRole>>,
    /// Native action mode.
    pub action: Option<ActionMode>,
    /// Decoder source for joint-commanded arms.
    pub decode_from: Option<DecodeFrom>,
    /// Propose parts not given (default true).
    pub auto: Option<bool>,
    /// Joints to leave out of the layout.
    #[serde(default)]
    pub ignore: Vec<String>,
    /// Arms (replace the proposed arms).
    pub arms: Option<Vec<ArmMap>>,
    /// Grippers (replace the proposed grippers).
    pub grippers: Option<Vec<GripperMap>>,
    /// Hands (replace the proposed hands).
    pub hands: Option<Vec<HandMap>>,
    /// Torso (replaces the proposed torso).
    pub torso: Option<TorsoMap>,
    /// Base (replaces the proposed base).
    pub base: Option<BaseMap>,
    /// Workspace boxes by chain name (`left_arm`, `right_arm`).
    #[serde(default)]
    pub workspace: BTreeMap<String, BoxMap>,
    /// The file this mapping was read from (for error messages; not a TOML key).
    #[serde(skip)]
    pub source: Option<String>,
}

impl Mapping {
    /// Parses a mapping file's TOML text; `file` names it in errors.
    pub fn from_toml(text: &str, file: &str) -> Result<Mapping, EmbodimentsError> {
        let mut m: Mapping = toml::from_str(text)
            .map_err(|e| EmbodimentsError::Mapping { file: file.into(), message: e.to_string().replace('\n', " ") })?;
        m.source = Some(file.into());
        Ok(m)
    }

    /// Reads a mapping file.
    pub fn from_file(path: &std::path::Path) -> Result<Mapping, EmbodimentsError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| EmbodimentsError::Io { path: path.display().to_string(), source })?;
        Mapping::from_toml(&text, &path.display().to_string())
    }
}

/// A resolved arm.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmAssign {
    /// Side.
    pub side: Side,
    /// Chain base link index.
    pub base_link: usize,
    /// Chain tip link index.
    pub tip_link: usize,
    /// Arm joint indices (slot order).
    pub joints: Vec<usize>,
}

/// A resolved gripper.
#[derive(Debug, Clone, PartialEq)]
pub struct GripperAssign {
    /// Side.
    pub side: Side,
    /// Driver joint index.
    pub driver: usize,
    /// Other independent joints set from the same opening: `(joint, open, closed)`.
    pub coupled: Vec<(usize, f64, f64)>,
    /// Driver position when open (→ 0).
    pub open: f64,
    /// Driver position when closed (→ 1).
    pub closed: f64,
}

impl GripperAssign {
    /// Driver position → opening in [0, 1] (0 open, 1 closed); not clamped.
    pub fn normalise(&self, q: f64) -> f64 {
        let span = self.closed - self.open;
        if span.abs() < 1e-12 {
            0.0
        } else {
            (q - self.open) / span
        }
    }
    /// Opening → driver position (the inverse of [`Self::normalise`]).
    pub fn denormalise(&self, g: f64) -> f64 {
        self.open + g * (self.closed - self.open)
    }
}

/// A resolved hand.
#[derive(Debug, Clone, PartialEq)]
pub struct HandAssign {
    /// Side.
    pub side: Side,
    /// Joint indices (slot order).
    pub joints: Vec<usize>,
}

/// A resolved base.
#[derive(Debug, Clone, PartialEq)]
pub enum BaseAssign {
    /// No mobile base.
    None,
    /// Virtual joints as channels.
    Joints(Vec<usize>),
    /// A declared controller with named channels.
    Controller {
        /// Controller name.
        controller: String,
        /// Channels.
        channels: Vec<String>,
    },
}

/// The resolved slot mapping of a robot.
#[derive(Debug, Clone, PartialEq)]
pub struct SlotMapping {
    /// Embodiment name.
    pub name: String,
    /// Control rate (Hz).
    pub control_rate_hz: f64,
    /// Camera roles.
    pub cameras: Vec<CameraRole>,
    /// Native action mode.
    pub action: ActionMode,
    /// Decoder source.
    pub decode_from: DecodeFrom,
    /// Arms (sorted left first).
    pub arms: Vec<ArmAssign>,
    /// Grippers.
    pub grippers: Vec<GripperAssign>,
    /// Hands.
    pub hands: Vec<HandAssign>,
    /// Torso joints.
    pub torso: Vec<usize>,
    /// Base.
    pub base: BaseAssign,
    /// Movable joints left out, with the reason.
    pub ignored: Vec<(usize, String)>,
    /// Why each part was assigned: `(slot name or part, reason)`.
    pub reasons: Vec<(String, String)>,
    /// Workspace overrides by chain name.
    pub workspace: BTreeMap<String, BoxMap>,
}

fn lname(s: &str) -> String {
    s.to_lowercase()
}

fn has_any(name: &str, words: &[&str]) -> bool {
    let n = lname(name);
    words.iter().any(|w| n.contains(w))
}

/// Body parts a side letter is glued to in some robots' joint names (`LARM_…`, `RLEG_…`).
const SIDED_PARTS: [&str; 10] = ["arm", "hand", "leg", "shoulder", "elbow", "wrist", "hip", "knee", "ankle", "foot"];

/// Side hint from a name: `left`, `l_…`, `…_l`, `_l_`, a side letter glued to a body part
/// (`larm_…`) (and the same for right).
pub fn side_hint(name: &str) -> Option<Side> {
    let n = lname(name);
    let tokens: Vec<&str> = n.split(|c: char| !c.is_ascii_alphanumeric()).filter(|t| !t.is_empty()).collect();
    // `l`/`r` as a token, or glued to a body part (`LARM_ELBOW`, `rleg_knee`)
    let sided =
        |s: &str| tokens.iter().any(|t| *t == s || t.strip_prefix(s).is_some_and(|rest| SIDED_PARTS.contains(&rest)));
    let left = n.contains("left") || sided("l");
    let right = n.contains("right") || sided("r");
    match (left, right) {
        (true, false) => Some(Side::Left),
        (false, true) => Some(Side::Right),
        _ => None,
    }
}

const BASE_WORDS: [&str; 9] = ["x_axis", "y_axis", "z_rotation", "root", "base", "odom", "world", "virtual", "mobile"];
const TORSO_WORDS: [&str; 5] = ["torso", "waist", "spine", "trunk", "chest"];
const HEAD_WORDS: [&str; 3] = ["head", "neck", "camera"];
const LEG_WORDS: [&str; 9] = ["hip", "knee", "ankle", "leg", "thigh", "shin", "calf", "foot", "toe"];
const GRIPPER_WORDS: [&str; 5] = ["finger", "gripper", "jaw", "claw", "grip"];
const TCP_WORDS: [&str; 6] = ["tcp", "grasp", "ee", "tool", "tip", "eef"];
const MAX_ARM: usize = 7;

#[derive(Default)]
struct Proposal {
    arms: Vec<ArmAssign>,
    grippers: Vec<GripperAssign>,
    hands: Vec<HandAssign>,
    torso: Vec<usize>,
    base: Vec<usize>,
    ignored: Vec<(usize, String)>,
    reasons: Vec<(String, String)>,
}

fn gripper_for(
    d: &RobotDescriptor,
    side: Side,
    joints: &[usize],
    open: Option<f64>,
    closed: Option<f64>,
) -> Option<GripperAssign> {
    let driver = *joints.iter().find(|&&j| d.joints[j].mimic.is_none())?;
    let lim = d.joints[driver].limits;
    let coupled = joints
        .iter()
        .filter(|&&j| j != driver && d.joints[j].mimic.is_none())
        .map(|&j| (j, d.joints[j].limits.upper, d.joints[j].limits.lower))
        .collect();
    Some(GripperAssign { side, driver, coupled, open: open.unwrap_or(lim.upper), closed: closed.unwrap_or(lim.lower) })
}

fn names(d: &RobotDescriptor, js: &[usize]) -> String {
    js.iter().map(|&j| d.joints[j].name.as_str()).collect::<Vec<_>>().join(", ")
}

/// Step 1 of [`propose`]: movable joints with only fixed or base joints above them, named like
/// a base (at most the base slot's width), claimed; sorted.
fn claim_base(d: &RobotDescriptor, claimed: &mut [bool]) -> Vec<usize> {
    let movable = |j: usize| d.joints[j].kind.is_movable();
    let mut base = Vec::new();
    for &j in &d.topo {
        if !movable(j)
            || claimed[j]
            || !has_any(&d.joints[j].name, &BASE_WORDS)
            || has_any(&d.joints[j].name, &["wheel"])
        {
            continue;
        }
        let above_ok = d
            .path(d.root, d.joints[j].parent)
            .map(|p| p.iter().all(|&a| !movable(a) || base.contains(&a)))
            .unwrap_or(false);
        if above_ok && base.len() < Slot::Base.len() {
            base.push(j);
            claimed[j] = true;
        }
    }
    base.sort();
    base
}

/// Step 4 of [`propose`]: hands, the deepest links with at least 3 movable branches and 6
/// movable joints below them; every joint below a palm is claimed. Per palm: the palm link and
/// its non-mimic joints (at most a hand slot's width).
fn claim_hands(d: &RobotDescriptor, claimed: &mut [bool]) -> Vec<(usize, Vec<usize>)> {
    let movable = |j: usize| d.joints[j].kind.is_movable();
    let mut palms: Vec<usize> = Vec::new();
    for li in (0..d.links.len()).rev() {
        let branches = d.links[li]
            .child_joints
            .iter()
            .filter(|&&cj| {
                (movable(cj) && !claimed[cj]) || d.movable_below(d.joints[cj].child).iter().any(|&x| !claimed[x])
            })
            .count();
        let below: Vec<usize> = d.movable_below(li).into_iter().filter(|&x| !claimed[x]).collect();
        if branches >= 3 && below.len() >= 6 && !palms.iter().any(|&p| d.path(li, p).is_some()) {
            palms.push(li);
        }
    }
    // Keep only the deepest palms (drop ancestors of other palms).
    let palms: Vec<usize> =
        palms.iter().copied().filter(|&p| !palms.iter().any(|&q| q != p && d.path(p, q).is_some())).collect();
    let mut hand_sets: Vec<(usize, Vec<usize>)> = Vec::new();
    for &p in &palms {
        let js: Vec<usize> = d
            .movable_below(p)
            .into_iter()
            .filter(|&x| !claimed[x] && d.joints[x].mimic.is_none())
            .take(Slot::LeftHand.len())
            .collect();
        for &x in &d.movable_below(p) {
            claimed[x] = true;
        }
        hand_sets.push((p, js));
    }
    hand_sets
}

/// Step 5 of [`propose`]: grippers, leaf movable joints named like fingers, grouped by their
/// parent link and claimed.
fn claim_grippers(d: &RobotDescriptor, claimed: &mut [bool]) -> BTreeMap<usize, Vec<usize>> {
    let movable = |j: usize| d.joints[j].kind.is_movable();
    let mut gripper_groups: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
    for &j in &d.topo {
        if !movable(j) || claimed[j] || !has_any(&d.joints[j].name, &GRIPPER_WORDS) {
            continue;
        }
        if d.movable_below(d.joints[j].child).iter().any(|&x| !claimed[x]) {
            continue;
        }
        gripper_groups.entry(d.joints[j].parent).or_default().push(j);
    }
    for js in gripper_groups.values() {
        for &j in js {
            claimed[j] = true;
        }
    }
    gripper_groups
}

/// The tip of an arm ending at link `end`: its first TCP-like fixed descendant, else `end`.
fn tcp_tip(d: &RobotDescriptor, end: usize) -> usize {
    let mut tip = end;
    let mut stack = vec![end];
    while let Some(l) = stack.pop() {
        for &cj in &d.links[l].child_joints {
            if d.joints[cj].kind == JointKind::Fixed {
                let c = d.joints[cj].child;
                let nm = lname(&d.links[c].name);
                if TCP_WORDS.iter().any(|w| nm.contains(w)) && !has_any(&nm, &HEAD_WORDS) && tip == end {
                    tip = c;
                }
                stack.push(c);
            }
        }
    }
    tip
}

/// Step 6 of [`propose`]: the end links arms are traced to, each with its gripper group key or
/// hand index: the grippers' and hands' links, or without either, the children of the last free
/// joint on every path that passes at least 3 unclaimed movable joints.
fn arm_ends(
    d: &RobotDescriptor,
    claimed: &[bool],
    gripper_groups: &BTreeMap<usize, Vec<usize>>,
    hand_sets: &[(usize, Vec<usize>)],
) -> Vec<(usize, Option<usize>, Option<usize>)> {
    let movable = |j: usize| d.joints[j].kind.is_movable();
    let mut ends: Vec<(usize, Option<usize>, Option<usize>)> = Vec::new(); // (end link, gripper key, hand idx)
    for &l in gripper_groups.keys() {
        ends.push((l, Some(l), None));
    }
    for (i, (p, _)) in hand_sets.iter().enumerate() {
        ends.push((*p, None, Some(i)));
    }
    if ends.is_empty() {
        // Leaves reached through >= 3 unclaimed movable joints: the child of the last movable
        // joint on the path.
        for li in 0..d.links.len() {
            if d.links[li].child_joints.iter().any(|&cj| movable(cj) && !claimed[cj])
                || !d.movable_below(li).iter().all(|&x| claimed[x])
            {
                continue;
            }
            let Some(path) = d.path(d.root, li) else { continue };
            let free: Vec<usize> = path.iter().copied().filter(|&j| movable(j) && !claimed[j]).collect();
            if free.len() >= 3 {
                if let Some(&last) = free.last() {
                    let end = d.joints[last].child;
                    if !ends.iter().any(|e| e.0 == end) {
                        ends.push((end, None, None));
                    }
                }
            }
        }
        // an end above another one is a side branch of that chain (a frame hung off the
        // forearm), not an arm of its own: the chain runs to the deepest end
        let all: Vec<usize> = ends.iter().map(|e| e.0).collect();
        ends.retain(|e| !all.iter().any(|&o| o != e.0 && d.path(e.0, o).is_some()));
    }
    ends
}

/// The movable joints no step of [`propose`] claimed, each with the reason it is left out.
fn ignore_leftovers(d: &RobotDescriptor, claimed: &[bool], ignored: &mut Vec<(usize, String)>) {
    for &j in &d.movable {
        if !claimed[j] && d.joints[j].mimic.is_none() {
            ignored.push((
                j,
                "not recognised as base, torso, arm, gripper or hand joint (map it in the mapping file)".into(),
            ));
        } else if !claimed[j] {
            ignored.push((
                j,
                format!("mimic joint following '{}'", d.joints[d.joints[j].mimic.map(|m| m.joint).unwrap_or(j)].name),
            ));
        }
    }
}

/// Why a gripper was proposed: its finger joints under link `k` (`js`), driver and range.
fn gripper_reason(d: &RobotDescriptor, k: usize, js: &[usize], g: &GripperAssign) -> String {
    let others: String = js
        .iter()
        .filter(|&&j| j != g.driver)
        .map(|&j| {
            if d.joints[j].mimic.is_some() {
                format!(", {} mimics it", d.joints[j].name)
            } else {
                format!(", {} coupled", d.joints[j].name)
            }
        })
        .collect();
    format!(
        "joints named like fingers under link '{}': driver {}{}; 0 = open (q = {}), 1 = closed (q = {})",
        d.links[k].name, d.joints[g.driver].name, others, g.open, g.closed
    )
}

/// Why a hand was proposed: its palm `p`, finger branches and joints `js`.
fn hand_reason(d: &RobotDescriptor, p: usize, js: &[usize]) -> String {
    let movable = |j: usize| d.joints[j].kind.is_movable();
    let branches = d.links[p]
        .child_joints
        .iter()
        .filter(|&&cj| movable(cj) || !d.movable_below(d.joints[cj].child).is_empty())
        .count();
    format!(
        "palm '{}' with {} movable finger branches: {} joints ({})",
        d.links[p].name,
        branches,
        js.len(),
        names(d, js)
    )
}

/// Why an arm and its end-effector slot were proposed.
fn arm_reasons(d: &RobotDescriptor, side: Side, arm: &ArmAssign) -> [(String, String); 2] {
    let (base, tip) = (&d.links[arm.base_link].name, &d.links[arm.tip_link].name);
    let masked = if arm.joints.len() < MAX_ARM {
        format!("; coordinates {}..7 masked", arm.joints.len())
    } else {
        String::new()
    };
    [
        (
            side.arm().name().into(),
            format!("chain '{base}' → '{tip}': {} arm joints ({}){masked}", arm.joints.len(), names(d, &arm.joints)),
        ),
        (side.eef().name().into(), format!("FK of chain '{base}' → '{tip}' (xyz + rot6d in the frame of '{base}')")),
    ]
}

fn propose(d: &RobotDescriptor, ignore: &[usize]) -> Proposal {
    let n = d.joints.len();
    let movable = |j: usize| d.joints[j].kind.is_movable();
    let mut claimed = vec![false; n];
    for &j in ignore {
        claimed[j] = true;
    }
    let mut reasons = Vec::new();
    let mut ignored = Vec::new();
    let base = claim_base(d, &mut claimed);
    if !base.is_empty() {
        reasons.push((
            "base".into(),
            format!("virtual base joints hanging from the root, named like a base: {}", names(d, &base)),
        ));
    }
    // 2. torso, 3. head.
    let mut torso = Vec::new();
    for &j in &d.topo {
        if movable(j) && !claimed[j] && has_any(&d.joints[j].name, &TORSO_WORDS) && torso.len() < Slot::Torso.len() {
            torso.push(j);
            claimed[j] = true;
        }
    }
    torso.sort();
    if !torso.is_empty() {
        reasons.push(("torso".into(), format!("joints named like a torso: {}", names(d, &torso))));
    }
    for &j in &d.topo {
        if movable(j) && !claimed[j] && has_any(&d.joints[j].name, &HEAD_WORDS) {
            claimed[j] = true;
            ignored.push((j, "head/camera joint: not part of the unified layout (held where it is)".to_string()));
        } else if movable(j) && !claimed[j] && has_any(&d.joints[j].name, &LEG_WORDS) {
            claimed[j] = true;
            ignored.push((j, "leg joint: not part of the unified layout (held where it is)".to_string()));
        }
    }
    for &j in ignore {
        ignored.push((j, "listed in `ignore` of the mapping".to_string()));
    }
    let hand_sets = claim_hands(d, &mut claimed);
    let gripper_groups = claim_grippers(d, &mut claimed);
    // 6. arms from end links.
    let ends = arm_ends(d, &claimed, &gripper_groups, &hand_sets);
    let chain_base = base
        .iter()
        .copied()
        .max_by_key(|j| d.topo.iter().position(|t| t == j))
        .map(|j| d.joints[j].child)
        .unwrap_or(d.root);
    let mut arms: Vec<(ArmAssign, Option<usize>, Option<usize>)> = Vec::new();
    for (end, gkey, hidx) in ends {
        let Some(path) = d.path(d.root, end) else { continue };
        let js: Vec<usize> =
            path.iter().copied().filter(|&j| movable(j) && !claimed[j] && d.joints[j].mimic.is_none()).collect();
        let base_link = if d.path(chain_base, end).is_some() { chain_base } else { d.root };
        let tip = tcp_tip(d, end);
        if js.is_empty() {
            if let Some(h) = hidx {
                arms.push((ArmAssign { side: Side::Right, base_link, tip_link: tip, joints: vec![] }, gkey, Some(h)));
            }
            continue;
        }
        let js: Vec<usize> = js.into_iter().take(MAX_ARM).collect();
        for &j in &js {
            claimed[j] = true;
        }
        arms.push((ArmAssign { side: Side::Left, base_link, tip_link: tip, joints: js }, gkey, hidx));
    }
    // 7. sides.
    let real_arms = arms.iter().filter(|a| !a.0.joints.is_empty()).count();
    let mut next_default = Side::Left;
    let mut out_arms = Vec::new();
    let mut grippers = Vec::new();
    let mut hands = Vec::new();
    for (mut arm, gkey, hidx) in arms {
        let hint = arm
            .joints
            .iter()
            .find_map(|&j| side_hint(&d.joints[j].name))
            .or_else(|| side_hint(&d.links[arm.tip_link].name));
        let side = if arm.joints.is_empty() {
            side_hint(&d.name).or(hint).unwrap_or(Side::Right)
        } else if real_arms == 1 {
            hint.unwrap_or(Side::Left)
        } else {
            hint.unwrap_or(next_default)
        };
        if !arm.joints.is_empty() && real_arms > 1 && hint.is_none() {
            next_default = Side::Right;
        }
        arm.side = side;
        if let Some(k) = gkey {
            if let Some(g) = gripper_groups.get(&k).and_then(|js| gripper_for(d, side, js, None, None)) {
                let js = gripper_groups.get(&k).map(Vec::as_slice).unwrap_or_default();
                reasons.push((side.gripper().name().into(), gripper_reason(d, k, js, &g)));
                grippers.push(g);
            }
        }
        if let Some(h) = hidx {
            let (p, js) = &hand_sets[h];
            reasons.push((side.hand().name().into(), hand_reason(d, *p, js)));
            hands.push(HandAssign { side, joints: js.clone() });
        }
        if !arm.joints.is_empty() {
            reasons.extend(arm_reasons(d, side, &arm));
            out_arms.push(arm);
        }
    }
    ignore_leftovers(d, &claimed, &mut ignored);
    Proposal { arms: out_arms, grippers, hands, torso, base, ignored, reasons }
}

/// The checks of a resolved assignment: slot capacities, one arm, gripper and hand per side, no
/// joint twice, finite distinct gripper ranges. Returns which part uses each joint.
fn validate_assignment(
    d: &RobotDescriptor,
    arms: &[ArmAssign],
    grippers: &[GripperAssign],
    hands: &[HandAssign],
    torso: &[usize],
    base: &BaseAssign,
    err: &dyn Fn(String) -> EmbodimentsError,
) -> Result<BTreeMap<usize, String>, EmbodimentsError> {
    let mut used: BTreeMap<usize, String> = BTreeMap::new();
    let mut claim = |j: usize, what: String| -> Result<(), EmbodimentsError> {
        if let Some(prev) = used.insert(j, what.clone()) {
            return Err(err(format!("joint '{}' is assigned twice: {prev} and {what}", d.joints[j].name)));
        }
        Ok(())
    };
    for a in arms {
        if a.joints.len() > MAX_ARM {
            return Err(err(format!("{} has {} joints; the slot holds 7", a.side.arm().name(), a.joints.len())));
        }
        for &j in &a.joints {
            claim(j, a.side.arm().name().into())?;
        }
    }
    for g in grippers {
        claim(g.driver, g.side.gripper().name().into())?;
        for &(j, _, _) in &g.coupled {
            claim(j, g.side.gripper().name().into())?;
        }
    }
    for h in hands {
        if h.joints.len() > Slot::LeftHand.len() {
            return Err(err(format!("{} has {} joints; the slot holds 23", h.side.hand().name(), h.joints.len())));
        }
        for &j in &h.joints {
            claim(j, h.side.hand().name().into())?;
        }
    }
    if torso.len() > Slot::Torso.len() {
        return Err(err(format!("torso has {} joints; the slot holds 4", torso.len())));
    }
    for &j in torso {
        claim(j, "torso".into())?;
    }
    match base {
        BaseAssign::Joints(js) => {
            if js.len() > Slot::Base.len() {
                return Err(err(format!("base has {} channels; the slot holds 16", js.len())));
            }
            for &j in js {
                claim(j, "base".into())?;
            }
        }
        BaseAssign::Controller { channels, .. } if channels.len() > Slot::Base.len() || channels.is_empty() => {
            return Err(err(format!("base controller has {} channels; the slot holds 1..=16", channels.len())));
        }
        _ => {}
    }
    for (what, list) in [
        ("arms", arms.iter().map(|a| a.side).collect::<Vec<_>>()),
        ("grippers", grippers.iter().map(|g| g.side).collect()),
        ("hands", hands.iter().map(|h| h.side).collect()),
    ] {
        let mut l = list.clone();
        l.sort();
        l.dedup();
        if l.len() != list.len() {
            return Err(err(format!("two {what} on the same side")));
        }
    }
    for g in grippers {
        if !g.open.is_finite() || !g.closed.is_finite() || (g.open - g.closed).abs() < 1e-12 {
            return Err(err(format!(
                "{}: open ({}) and closed ({}) must be finite and differ",
                g.side.gripper().name(),
                g.open,
                g.closed
            )));
        }
    }
    Ok(used)
}

/// The movable joints no part uses: those the proposal ignored (with its reasons), then the
/// rest as mimic joints or unmapped.
fn unused_joints(
    d: &RobotDescriptor,
    proposed: &[(usize, String)],
    used: &BTreeMap<usize, String>,
) -> Vec<(usize, String)> {
    let mut ignored: Vec<(usize, String)> = proposed.iter().filter(|(j, _)| !used.contains_key(j)).cloned().collect();
    for &j in &d.movable {
        if !used.contains_key(&j) && !ignored.iter().any(|(i, _)| *i == j) {
            ignored.push((
                j,
                match d.joints[j].mimic {
                    Some(m) => format!("mimic joint: follows '{}'", d.joints[m.joint].name),
                    None => "not mapped".into(),
                },
            ));
        }
    }
    ignored
}

/// Arm `i` of a mapping file: its chain, its joints (given, or the chain's movable non-mimic
/// joints outside the torso and the base) and the reasons for its arm and end-effector slots.
#[allow(clippy::too_many_arguments)]
fn explicit_arm(
    d: &RobotDescriptor,
    i: usize,
    a: &ArmMap,
    torso: &[usize],
    base: &BaseAssign,
    joint: &dyn Fn(&str, &str) -> Result<usize, EmbodimentsError>,
    link: &dyn Fn(&str, &str) -> Result<usize, EmbodimentsError>,
    err: &dyn Fn(String) -> EmbodimentsError,
) -> Result<(ArmAssign, [(String, String); 2]), EmbodimentsError> {
    let key = format!("arms[{i}]");
    let b = link(&a.base_link, &format!("{key}.base_link"))?;
    let t = link(&a.tip_link, &format!("{key}.tip_link"))?;
    let path = d
        .path(b, t)
        .ok_or_else(|| err(format!("`{key}`: tip link '{}' is not below base link '{}'", a.tip_link, a.base_link)))?;
    let js: Vec<usize> = match &a.joints {
        Some(js) => js.iter().map(|n| joint(n, &format!("{key}.joints"))).collect::<Result<_, _>>()?,
        None => path
            .iter()
            .copied()
            .filter(|&j| {
                d.joints[j].kind.is_movable()
                    && d.joints[j].mimic.is_none()
                    && !torso.contains(&j)
                    && !matches!(base, BaseAssign::Joints(bj) if bj.contains(&j))
            })
            .collect(),
    };
    for &j in &js {
        if !path.contains(&j) {
            return Err(err(format!(
                "`{key}.joints`: '{}' is not on the chain '{}' → '{}'",
                d.joints[j].name, a.base_link, a.tip_link
            )));
        }
    }
    let why = [
        (
            a.side.arm().name().into(),
            format!("mapping file: chain '{}' → '{}': {}", a.base_link, a.tip_link, names(d, &js)),
        ),
        (a.side.eef().name().into(), format!("mapping file: FK of chain '{}' → '{}'", a.base_link, a.tip_link)),
    ];
    Ok((ArmAssign { side: a.side, base_link: b, tip_link: t, joints: js }, why))
}

/// The base a mapping file's `[base]` names (joints or a velocity controller) and why.
fn explicit_base(
    d: &RobotDescriptor,
    b: &BaseMap,
    joint: &dyn Fn(&str, &str) -> Result<usize, EmbodimentsError>,
    err: &dyn Fn(String) -> EmbodimentsError,
) -> Result<(BaseAssign, String), EmbodimentsError> {
    match (&b.joints, &b.controller) {
        (Some(js), None) => {
            let js: Vec<usize> = js.iter().map(|n| joint(n, "base.joints")).collect::<Result<_, _>>()?;
            let why = format!("mapping file: base joints {}", names(d, &js));
            Ok((BaseAssign::Joints(js), why))
        }
        (None, Some(c)) => {
            let channels = b.channels.clone().unwrap_or_else(|| vec!["vx".into(), "vy".into(), "wz".into()]);
            let why = format!("mapping file: base controller '{c}' with channels {}", channels.join(", "));
            Ok((BaseAssign::Controller { controller: c.clone(), channels }, why))
        }
        _ => Err(err("`base`: give exactly one of `joints` or `controller`".into())),
    }
}

/// Gripper `i` of a mapping file's `[[grippers]]` and why.
fn explicit_gripper(
    d: &RobotDescriptor,
    i: usize,
    g: &GripperMap,
    joint: &dyn Fn(&str, &str) -> Result<usize, EmbodimentsError>,
    err: &dyn Fn(String) -> EmbodimentsError,
) -> Result<(GripperAssign, String), EmbodimentsError> {
    let key = format!("grippers[{i}].joints");
    let js: Vec<usize> = g.joints.iter().map(|n| joint(n, &key)).collect::<Result<_, _>>()?;
    let ga = gripper_for(d, g.side, &js, g.open, g.closed)
        .ok_or_else(|| err(format!("`{key}`: needs at least one non-mimic joint")))?;
    let why = format!(
        "mapping file: driver {}; 0 = open (q = {}), 1 = closed (q = {})",
        d.joints[ga.driver].name, ga.open, ga.closed
    );
    Ok((ga, why))
}

/// A mapping file's control rate (default 15 Hz) and action mode, checked: a positive rate,
/// finite workspace boxes, an EEF mode only with an arm chain.
fn check_settings(
    m: &Mapping,
    has_arm: bool,
    err: &dyn Fn(String) -> EmbodimentsError,
) -> Result<(f64, ActionMode), EmbodimentsError> {
    let control_rate_hz = m.control_rate_hz.unwrap_or(15.0);
    if !(control_rate_hz.is_finite() && control_rate_hz > 0.0) {
        return Err(err(format!("`control_rate_hz` must be positive, got {control_rate_hz}")));
    }
    for (k, b) in &m.workspace {
        if !(0..3).all(|i| b.min[i].is_finite() && b.max[i].is_finite() && b.min[i] <= b.max[i]) {
            return Err(err(format!("`workspace.{k}`: min must be ≤ max and finite")));
        }
        if b.floor.is_some_and(|f| !f.is_finite()) || b.clearance.is_some_and(|c| !(c.is_finite() && c >= 0.0)) {
            return Err(err(format!("`workspace.{k}`: floor must be finite and clearance finite and ≥ 0")));
        }
        let (lo, hi) = b.effective();
        if lo[2] > hi[2] {
            return Err(err(format!(
                "`workspace.{k}`: floor + clearance ({}) is above the box's top ({})",
                lo[2], hi[2]
            )));
        }
    }
    let action = m.action.unwrap_or_default();
    if matches!(action, ActionMode::EefPose | ActionMode::EefDelta) && !has_arm {
        return Err(err("`action` is an EEF mode but the robot has no arm chain".into()));
    }
    Ok((control_rate_hz, action))
}

impl SlotMapping {
    /// Resolves the mapping: the automatic proposal, with the parts given in `mapping`
    /// replacing the proposed ones. Validates every name and slot capacity.
    pub fn resolve(d: &RobotDescriptor, mapping: Option<&Mapping>) -> Result<SlotMapping, EmbodimentsError> {
        let default = Mapping::default();
        let m = mapping.unwrap_or(&default);
        let file = m.source.clone().unwrap_or_else(|| "<automatic proposal>".to_string());
        let err = |message: String| EmbodimentsError::Mapping { file: file.clone(), message };
        let joint = |name: &str, key: &str| -> Result<usize, EmbodimentsError> {
            let j = d.joint(name).ok_or_else(|| err(format!("`{key}`: unknown joint '{name}'")))?;
            if !d.joints[j].kind.is_movable() {
                return Err(err(format!("`{key}`: joint '{name}' is fixed")));
            }
            Ok(j)
        };
        let link = |name: &str, key: &str| d.link(name).ok_or_else(|| err(format!("`{key}`: unknown link '{name}'")));
        let ignore: Vec<usize> = m.ignore.iter().map(|n| joint(n, "ignore")).collect::<Result<_, _>>()?;
        let auto = m.auto.unwrap_or(true);
        let mut p = if auto {
            propose(d, &ignore)
        } else {
            let ignored = ignore.iter().map(|&j| (j, "listed in `ignore`".into())).collect();
            Proposal { ignored, ..Proposal::default() }
        };
        let base = match &m.base {
            Some(b) => {
                let (base, why) = explicit_base(d, b, &joint, &err)?;
                p.reasons.retain(|r| r.0 != "base");
                p.reasons.push(("base".into(), why));
                base
            }
            None if !p.base.is_empty() => BaseAssign::Joints(p.base.clone()),
            None => BaseAssign::None,
        };
        let mut torso = p.torso.clone();
        if let Some(t) = &m.torso {
            torso = t.joints.iter().map(|n| joint(n, "torso.joints")).collect::<Result<_, _>>()?;
            p.reasons.retain(|r| r.0 != "torso");
            p.reasons.push(("torso".into(), format!("mapping file: {}", names(d, &torso))));
        }
        let mut arms = p.arms.clone();
        if let Some(am) = &m.arms {
            arms.clear();
            p.reasons.retain(|r| !r.0.ends_with("_arm") && !r.0.ends_with("_eef"));
            for (i, a) in am.iter().enumerate() {
                let (arm, why) = explicit_arm(d, i, a, &torso, &base, &joint, &link, &err)?;
                p.reasons.extend(why);
                arms.push(arm);
            }
        }
        let mut grippers = p.grippers.clone();
        if let Some(gm) = &m.grippers {
            grippers.clear();
            p.reasons.retain(|r| !r.0.ends_with("_gripper"));
            for (i, g) in gm.iter().enumerate() {
                let (ga, why) = explicit_gripper(d, i, g, &joint, &err)?;
                p.reasons.push((g.side.gripper().name().into(), why));
                grippers.push(ga);
            }
        }
        let mut hands = p.hands.clone();
        if let Some(hm) = &m.hands {
            hands.clear();
            p.reasons.retain(|r| !r.0.ends_with("_hand"));
            for (i, h) in hm.iter().enumerate() {
                let js: Vec<usize> =
                    h.joints.iter().map(|n| joint(n, &format!("hands[{i}].joints"))).collect::<Result<_, _>>()?;
                p.reasons.push((h.side.hand().name().into(), format!("mapping file: {} joints", js.len())));
                hands.push(HandAssign { side: h.side, joints: js });
            }
        }
        let used = validate_assignment(d, &arms, &grippers, &hands, &torso, &base, &err)?;
        arms.sort_by_key(|a| a.side);
        grippers.sort_by_key(|g| g.side);
        hands.sort_by_key(|h| h.side);
        let ignored = unused_joints(d, &p.ignored, &used);
        let (control_rate_hz, action) = check_settings(m, !arms.is_empty(), &err)?;
        if let Some(k) = m.workspace.keys().find(|k| !arms.iter().any(|a| **k == format!("{}_arm", a.side.name()))) {
            let chains: Vec<String> = arms.iter().map(|a| format!("{}_arm", a.side.name())).collect();
            return Err(err(format!("`workspace.{k}` names no arm chain of this robot (chains: {chains:?})")));
        }
        Ok(SlotMapping {
            name: m.name.clone().unwrap_or_else(|| d.name.clone()),
            control_rate_hz,
            cameras: m.cameras.clone().unwrap_or_default(),
            action,
            decode_from: m.decode_from.unwrap_or_default(),
            arms,
            grippers,
            hands,
            torso,
            base,
            ignored,
            reasons: p.reasons,
            workspace: m.workspace.clone(),
        })
    }

    /// The slots used (and how many coordinates of each).
    pub fn slot_uses(&self) -> Vec<SlotUse> {
        let mut u = Vec::new();
        for a in &self.arms {
            u.push(SlotUse::full(a.side.eef()));
            u.push(SlotUse::prefix(a.side.arm(), a.joints.len()));
        }
        for g in &self.grippers {
            u.push(SlotUse::full(g.side.gripper()));
        }
        for h in &self.hands {
            u.push(SlotUse::prefix(h.side.hand(), h.joints.len()));
        }
        if !self.torso.is_empty() {
            u.push(SlotUse::prefix(Slot::Torso, self.torso.len()));
        }
        match &self.base {
            BaseAssign::Joints(js) if !js.is_empty() => u.push(SlotUse::prefix(Slot::Base, js.len())),
            BaseAssign::Controller { channels, .. } => u.push(SlotUse::prefix(Slot::Base, channels.len())),
            _ => {}
        }
        u.sort_by_key(|s| s.slot);
        u
    }

    /// The validity mask.
    pub fn mask(&self) -> Mask {
        mask_of(&self.slot_uses())
    }

    /// The mapping as JSON: per slot, what fills each coordinate, and why.
    pub fn to_json(&self, d: &RobotDescriptor) -> Value {
        let jn = |j: &usize| d.joints[*j].name.clone();
        let mut slots = serde_json::Map::new();
        for a in &self.arms {
            slots.insert(a.side.eef().name().into(), json!({"range": range(a.side.eef()), "chain": {"base_link": d.links[a.base_link].name, "tip_link": d.links[a.tip_link].name}, "coordinates": ["x","y","z","r00","r10","r20","r01","r11","r21"]}));
            slots.insert(a.side.arm().name().into(), json!({"range": range(a.side.arm()), "joints": a.joints.iter().map(jn).collect::<Vec<_>>(), "masked": 7 - a.joints.len()}));
        }
        for g in &self.grippers {
            slots.insert(g.side.gripper().name().into(), json!({"range": range(g.side.gripper()), "driver": jn(&g.driver), "coupled": g.coupled.iter().map(|c| jn(&c.0)).collect::<Vec<_>>(), "open": g.open, "closed": g.closed, "normalisation": "0 = open, 1 = closed"}));
        }
        for h in &self.hands {
            slots.insert(
                h.side.hand().name().into(),
                json!({"range": range(h.side.hand()), "joints": h.joints.iter().map(jn).collect::<Vec<_>>()}),
            );
        }
        if !self.torso.is_empty() {
            slots.insert(
                "torso".into(),
                json!({"range": range(Slot::Torso), "joints": self.torso.iter().map(jn).collect::<Vec<_>>()}),
            );
        }
        match &self.base {
            BaseAssign::Joints(js) => {
                slots.insert(
                    "base".into(),
                    json!({"range": range(Slot::Base), "joints": js.iter().map(jn).collect::<Vec<_>>()}),
                );
            }
            BaseAssign::Controller { controller, channels } => {
                slots.insert(
                    "base".into(),
                    json!({"range": range(Slot::Base), "controller": controller, "channels": channels}),
                );
            }
            BaseAssign::None => {}
        }
        json!({
            "name": self.name,
            "action": self.action,
            "decode_from": self.decode_from,
            "control_rate_hz": self.control_rate_hz,
            "cameras": self.cameras,
            "slots": slots,
            "ignored": self.ignored.iter().map(|(j, why)| json!({"joint": jn(j), "why": why})).collect::<Vec<_>>(),
            "reasons": self.reasons.iter().map(|(s, why)| json!({"slot": s, "why": why})).collect::<Vec<_>>(),
        })
    }
}

fn range(s: Slot) -> [usize; 2] {
    let r = s.range();
    [r.start, r.end]
}
