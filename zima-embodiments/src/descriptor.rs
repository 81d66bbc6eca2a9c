//! The robot descriptor: a validated kinematic tree built from a URDF with urdf-rs.
//!
//! [`RobotDescriptor::from_urdf_str`] parses and checks everything kinematics needs and names
//! the element at fault otherwise (see [`EmbodimentsError`]): exactly one root link, every joint's
//! parent/child link defined, no link with two parents, no cycles, finite numbers, non-zero axes
//! of movable joints, mimic targets that exist and are movable.
//!
//! # Conventions
//! - A link's frame is its parent's frame × joint `origin` (xyz, then rpy = Rz·Ry·Rx) × joint
//!   motion (rotation about / translation along the normalised axis), as in URDF and pybullet.
//! - *Movable* joints are revolute, continuous and prismatic; each has one coordinate, indexed
//!   by [`RobotDescriptor::movable`] order (the URDF's joint order). Fixed joints are kept in
//!   the tree (every link frame is reported) and collapsed into the neighbouring transforms by
//!   the chain compiler ([`crate::kinematics::Chain`]).
//! - Floating, planar and spherical joints are rejected ([`EmbodimentsError::UnsupportedJointType`]):
//!   model a mobile base with virtual prismatic x/y + continuous yaw joints (as the Fetch fixture
//!   does) or declare a base controller in the mapping.
//! - Mimic joints: `q = multiplier · q_target + offset`. [`RobotDescriptor::apply_mimic`] applies
//!   it; every FK entry point also accepts an independent value for every movable joint.
//! - Missing limits: a revolute joint without `<limit>` parses as `[0, 0]` in urdf-rs; we keep
//!   what the URDF says. Continuous joints get `[-∞, ∞]`. A velocity limit of 0 (common in
//!   exported CAD URDFs, e.g. SO-100) means "not given" and is replaced by
//!   [`DEFAULT_VELOCITY_REVOLUTE`] / [`DEFAULT_VELOCITY_PRISMATIC`].

use crate::error::EmbodimentsError;
use nalgebra::{Isometry3, Translation3, Unit, UnitQuaternion, Vector3};
use serde::Serialize;
use std::collections::HashMap;

/// Velocity limit (rad/s) assumed for a revolute joint whose URDF velocity is 0 or missing.
pub const DEFAULT_VELOCITY_REVOLUTE: f64 = 3.0;
/// Velocity limit (m/s) assumed for a prismatic joint whose URDF velocity is 0 or missing.
pub const DEFAULT_VELOCITY_PRISMATIC: f64 = 0.5;

/// Joint type, as far as kinematics is concerned.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum JointKind {
    /// Rotation about the axis, limited.
    Revolute,
    /// Rotation about the axis, unlimited.
    Continuous,
    /// Translation along the axis.
    Prismatic,
    /// No motion.
    Fixed,
}

impl JointKind {
    /// Whether the joint has a coordinate.
    pub fn is_movable(self) -> bool {
        !matches!(self, JointKind::Fixed)
    }

    /// Whether the joint rotates.
    pub fn is_rotational(self) -> bool {
        matches!(self, JointKind::Revolute | JointKind::Continuous)
    }
}

/// Position, velocity and effort limits of one joint.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct JointLimits {
    /// Lowest position (rad or m); `-inf` for continuous joints.
    pub lower: f64,
    /// Highest position.
    pub upper: f64,
    /// Largest |velocity| (defaults substituted for 0, see module docs).
    pub velocity: f64,
    /// Largest |effort| (as given; 0 = not given).
    pub effort: f64,
    /// Largest |acceleration| (URDF 1.2; `inf` when not given).
    pub acceleration: f64,
}

/// A mimic rule: `q = multiplier · q[joint] + offset`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MimicRule {
    /// Index (into [`RobotDescriptor::joints`]) of the joint followed.
    pub joint: usize,
    /// Multiplier (default 1).
    pub multiplier: f64,
    /// Offset (default 0).
    pub offset: f64,
}

/// One joint of the tree.
#[derive(Debug, Clone, PartialEq)]
pub struct JointInfo {
    /// Joint name.
    pub name: String,
    /// Type.
    pub kind: JointKind,
    /// Parent link index.
    pub parent: usize,
    /// Child link index.
    pub child: usize,
    /// Fixed transform parent frame → joint frame (the `<origin>`).
    pub origin: Isometry3<f64>,
    /// Unit axis in the joint frame (x for fixed joints without an axis).
    pub axis: Unit<Vector3<f64>>,
    /// Limits.
    pub limits: JointLimits,
    /// Mimic rule, if any.
    pub mimic: Option<MimicRule>,
    /// Index among movable joints, `None` for fixed joints.
    pub movable_index: Option<usize>,
}

impl JointInfo {
    /// The joint's motion for coordinate `q`: rotation `q` about the axis or translation `q`
    /// along it.
    #[inline]
    pub fn motion(&self, q: f64) -> Isometry3<f64> {
        match self.kind {
            JointKind::Revolute | JointKind::Continuous => {
                Isometry3::from_parts(Translation3::identity(), UnitQuaternion::from_axis_angle(&self.axis, q))
            }
            JointKind::Prismatic => {
                Isometry3::from_parts(Translation3::from(self.axis.into_inner() * q), UnitQuaternion::identity())
            }
            JointKind::Fixed => Isometry3::identity(),
        }
    }
}

/// One link of the tree.
#[derive(Debug, Clone, PartialEq)]
pub struct LinkInfo {
    /// Link name.
    pub name: String,
    /// The joint whose child this link is (`None` for the root).
    pub parent_joint: Option<usize>,
    /// Joints whose parent this link is.
    pub child_joints: Vec<usize>,
}

/// A validated kinematic tree.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotDescriptor {
    /// Robot name from `<robot name>`.
    pub name: String,
    /// Links in URDF order.
    pub links: Vec<LinkInfo>,
    /// Joints in URDF order.
    pub joints: Vec<JointInfo>,
    /// Index of the root link.
    pub root: usize,
    /// Joint indices of the movable joints (their order defines the movable coordinate index).
    pub movable: Vec<usize>,
    /// Joint indices in topological order (every joint after the joint of its parent link).
    pub topo: Vec<usize>,
    /// What the URDF left out and was given its default (`zima embodiment inspect` lists them).
    pub warnings: Vec<String>,
    link_index: HashMap<String, usize>,
    joint_index: HashMap<String, usize>,
}

fn finite3(element: String, attribute: &str, v: [f64; 3]) -> Result<Vector3<f64>, EmbodimentsError> {
    if v.iter().all(|x| x.is_finite()) {
        Ok(Vector3::from(v))
    } else {
        Err(EmbodimentsError::BadNumber { element, attribute: attribute.into(), value: format!("{v:?}") })
    }
}

/// The links of `robot`, without their joints yet, and their index by name.
fn read_links(robot: &urdf_rs::Robot) -> Result<(Vec<LinkInfo>, HashMap<String, usize>), EmbodimentsError> {
    let mut link_index = HashMap::new();
    let mut links = Vec::with_capacity(robot.links.len());
    for l in &robot.links {
        if link_index.insert(l.name.clone(), links.len()).is_some() {
            return Err(EmbodimentsError::Duplicate { kind: "link", name: l.name.clone() });
        }
        links.push(LinkInfo { name: l.name.clone(), parent_joint: None, child_joints: Vec::new() });
    }
    if links.is_empty() {
        return Err(EmbodimentsError::Roots { roots: Vec::new() });
    }
    Ok((links, link_index))
}

/// One joint: its kind, links, origin, axis and checked limits (no mimic rule yet).
fn read_joint(j: &urdf_rs::Joint, link_index: &HashMap<String, usize>) -> Result<JointInfo, EmbodimentsError> {
    let kind = match j.joint_type {
        urdf_rs::JointType::Revolute => JointKind::Revolute,
        urdf_rs::JointType::Continuous => JointKind::Continuous,
        urdf_rs::JointType::Prismatic => JointKind::Prismatic,
        urdf_rs::JointType::Fixed => JointKind::Fixed,
        ref other => {
            let kind = format!("{other:?}").to_lowercase();
            return Err(EmbodimentsError::UnsupportedJointType { joint: j.name.clone(), kind });
        }
    };
    let find = |role: &'static str, name: &str| {
        link_index.get(name).copied().ok_or_else(|| EmbodimentsError::MissingLink {
            joint: j.name.clone(),
            role,
            link: name.to_string(),
        })
    };
    let parent = find("parent", &j.parent.link)?;
    let child = find("child", &j.child.link)?;
    let el = |e: &str| format!("joint '{}' <{e}>", j.name);
    let xyz = finite3(el("origin"), "xyz", j.origin.xyz.0)?;
    let rpy = finite3(el("origin"), "rpy", j.origin.rpy.0)?;
    let axis_v = finite3(el("axis"), "xyz", j.axis.xyz.0)?;
    let axis = match Unit::try_new(axis_v, 1e-12) {
        Some(a) => a,
        None if kind.is_movable() => return Err(EmbodimentsError::ZeroAxis { joint: j.name.clone() }),
        None => Vector3::x_axis(),
    };
    Ok(JointInfo {
        name: j.name.clone(),
        kind,
        parent,
        child,
        origin: origin_isometry(xyz, rpy),
        axis,
        limits: read_limits(j, kind)?,
        mimic: None,
        movable_index: None,
    })
}

/// The checked `<limit>` of joint `j` of kind `kind`: no NaN, `lower ≤ upper` when movable,
/// no negative velocity or effort; a velocity of 0 or ∞ becomes the kind's default.
fn read_limits(j: &urdf_rs::Joint, kind: JointKind) -> Result<JointLimits, EmbodimentsError> {
    let l = &j.limit;
    for (name, v) in [("lower", l.lower), ("upper", l.upper), ("effort", l.effort), ("velocity", l.velocity)] {
        if v.is_nan() {
            return Err(EmbodimentsError::BadNumber {
                element: format!("joint '{}' <limit>", j.name),
                attribute: name.into(),
                value: v.to_string(),
            });
        }
    }
    let (lower, upper) = match kind {
        JointKind::Continuous => (f64::NEG_INFINITY, f64::INFINITY),
        _ => (l.lower, l.upper),
    };
    if kind.is_movable() && lower > upper {
        return Err(EmbodimentsError::BadLimit {
            joint: j.name.clone(),
            message: format!("lower {lower} > upper {upper}"),
        });
    }
    if l.velocity < 0.0 || l.effort < 0.0 {
        return Err(EmbodimentsError::BadLimit {
            joint: j.name.clone(),
            message: format!("negative velocity {} or effort {}", l.velocity, l.effort),
        });
    }
    let velocity = if l.velocity > 0.0 && l.velocity.is_finite() {
        l.velocity
    } else if kind == JointKind::Prismatic {
        DEFAULT_VELOCITY_PRISMATIC
    } else {
        DEFAULT_VELOCITY_REVOLUTE
    };
    let acceleration = if l.acceleration.is_nan() { f64::INFINITY } else { l.acceleration.abs() };
    Ok(JointLimits { lower, upper, velocity, effort: l.effort, acceleration })
}

/// Mimic rules, a second pass (targets may come later in the file): a movable joint gets
/// the rule of the movable joint its chain ends at.
fn apply_mimics(
    robot: &urdf_rs::Robot,
    joint_index: &HashMap<String, usize>,
    joints: &mut [JointInfo],
) -> Result<Vec<String>, EmbodimentsError> {
    let mut warnings = Vec::new();
    for ji in 0..robot.joints.len() {
        if let Some(m) = &robot.joints[ji].mimic {
            if !joint_index.contains_key(&m.joint) {
                // urdfdom, pybullet and Pinocchio load such a file: the joint moves on its own
                warnings.push(format!(
                    "joint '{}' mimics '{}', which does not exist: it is an independent joint",
                    robot.joints[ji].name, m.joint
                ));
            }
        }
        if let Some(rule) = resolve_mimic(robot, joint_index, ji)? {
            if !joints[rule.joint].kind.is_movable() {
                let j = &robot.joints[ji];
                let target = robot.joints[rule.joint].name.clone();
                return Err(EmbodimentsError::BadMimic {
                    joint: j.name.clone(),
                    target,
                    why: "is not a movable joint",
                });
            }
            if joints[ji].kind.is_movable() {
                joints[ji].mimic = Some(rule);
            }
        }
    }
    Ok(warnings)
}

/// Link each joint's parent and child links; the one root link, or why there is not one.
fn link_tree(links: &mut [LinkInfo], joints: &[JointInfo]) -> Result<usize, EmbodimentsError> {
    for (ji, j) in joints.iter().enumerate() {
        let (p, c) = (j.parent, j.child);
        if let Some(first) = links[c].parent_joint {
            return Err(EmbodimentsError::MultipleParents {
                link: links[c].name.clone(),
                first: joints[first].name.clone(),
                second: j.name.clone(),
            });
        }
        links[c].parent_joint = Some(ji);
        links[p].child_joints.push(ji);
    }
    let roots: Vec<usize> = (0..links.len()).filter(|&i| links[i].parent_joint.is_none()).collect();
    match roots.as_slice() {
        [root] => Ok(*root),
        // No parentless link at all means every link is on a cycle.
        [] => {
            let j = &joints[0];
            Err(EmbodimentsError::Cycle { link: links[j.child].name.clone(), joint: j.name.clone() })
        }
        _ => Err(EmbodimentsError::Roots { roots: roots.iter().map(|&i| links[i].name.clone()).collect() }),
    }
}

/// Joints in topological order by a walk from the root; a link reached twice or not at all
/// lies on a cycle.
fn topological_order(links: &[LinkInfo], joints: &[JointInfo], root: usize) -> Result<Vec<usize>, EmbodimentsError> {
    let cycle = |ji: usize| EmbodimentsError::Cycle {
        link: links[joints[ji].child].name.clone(),
        joint: joints[ji].name.clone(),
    };
    let mut topo = Vec::with_capacity(joints.len());
    let mut queue = vec![root];
    let mut seen = vec![false; links.len()];
    seen[root] = true;
    while let Some(l) = queue.pop() {
        for &ji in &links[l].child_joints {
            let c = joints[ji].child;
            if seen[c] {
                return Err(cycle(ji));
            }
            seen[c] = true;
            topo.push(ji);
            queue.push(c);
        }
    }
    match (0..joints.len()).find(|&ji| !seen[joints[ji].child]) {
        Some(ji) => Err(cycle(ji)),
        None => Ok(topo),
    }
}

/// The mimic rule of joint `ji` against the joint its chain of `<mimic>` elements ends at (a
/// joint that mimics none): `a` mimics `b` mimics `c` gives
/// `q_a = m_ab·(m_bc·q_c + o_bc) + o_ab`. A chain ends at a joint whose target does not exist
/// (that joint is independent: [`apply_mimics`] warns). `None` when `ji` mimics nothing; an
/// error for a joint that mimics itself, a cycle (naming its joints) or a multiplier/offset
/// that is not finite.
fn resolve_mimic(
    robot: &urdf_rs::Robot,
    joint_index: &HashMap<String, usize>,
    ji: usize,
) -> Result<Option<MimicRule>, EmbodimentsError> {
    let (mut multiplier, mut offset) = (1.0, 0.0);
    let mut chain = vec![ji];
    let mut cur = ji;
    while let Some(m) = &robot.joints[cur].mimic {
        let j = &robot.joints[cur];
        let bad = |why| EmbodimentsError::BadMimic { joint: j.name.clone(), target: m.joint.clone(), why };
        let Some(&target) = joint_index.get(&m.joint) else { break };
        if target == cur {
            return Err(bad("is itself"));
        }
        if let Some(at) = chain.iter().position(|&c| c == target) {
            let mut joints: Vec<String> = chain[at..].iter().map(|&c| robot.joints[c].name.clone()).collect();
            joints.push(robot.joints[target].name.clone());
            return Err(EmbodimentsError::MimicCycle { joints });
        }
        let (mm, mo) = (m.multiplier.unwrap_or(1.0), m.offset.unwrap_or(0.0));
        if !mm.is_finite() || !mo.is_finite() {
            return Err(EmbodimentsError::BadNumber {
                element: format!("joint '{}' <mimic>", j.name),
                attribute: "multiplier/offset".into(),
                value: format!("{mm} / {mo}"),
            });
        }
        // q_ji = multiplier·q_cur + offset and q_cur = mm·q_target + mo
        offset += multiplier * mo;
        multiplier *= mm;
        chain.push(target);
        cur = target;
    }
    Ok((cur != ji).then_some(MimicRule { joint: cur, multiplier, offset }))
}

/// `xyz` + `rpy` (URDF: fixed-axis roll, pitch, yaw = Rz·Ry·Rx) → isometry.
pub fn origin_isometry(xyz: Vector3<f64>, rpy: Vector3<f64>) -> Isometry3<f64> {
    Isometry3::from_parts(Translation3::from(xyz), UnitQuaternion::from_euler_angles(rpy.x, rpy.y, rpy.z))
}

impl RobotDescriptor {
    /// Reads and parses a URDF file.
    pub fn from_urdf_file(path: &std::path::Path) -> Result<RobotDescriptor, EmbodimentsError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| EmbodimentsError::Io { path: path.display().to_string(), source })?;
        RobotDescriptor::from_urdf_str(&text)
    }

    /// Parses URDF text (see the module docs for what is checked). Never panics.
    pub fn from_urdf_str(text: &str) -> Result<RobotDescriptor, EmbodimentsError> {
        if text.trim().is_empty() {
            return Err(EmbodimentsError::EmptyUrdf);
        }
        crate::xmlscan::diagnose(text)?;
        let text = crate::xmlscan::strip_appearance(text);
        let (text, warnings) = crate::xmlscan::fill_limit_defaults(&text);
        // urdf-rs should not panic, but it sits on two XML parsers; a panic there must not
        // cross our API (the fuzz target exercises this path).
        let parsed = std::panic::catch_unwind(|| urdf_rs::read_from_string(&text));
        let robot = match parsed {
            Ok(Ok(r)) => r,
            Ok(Err(e)) => return Err(EmbodimentsError::Urdf { message: e.to_string() }),
            Err(_) => return Err(EmbodimentsError::Urdf { message: "the XML parser panicked".into() }),
        };
        let mut desc = RobotDescriptor::from_urdf(&robot)?;
        desc.warnings.splice(0..0, warnings);
        Ok(desc)
    }

    /// Builds the descriptor from a parsed urdf-rs robot.
    pub fn from_urdf(robot: &urdf_rs::Robot) -> Result<RobotDescriptor, EmbodimentsError> {
        let (mut links, link_index) = read_links(robot)?;
        let mut joint_index = HashMap::new();
        let mut joints = Vec::with_capacity(robot.joints.len());
        for (ji, j) in robot.joints.iter().enumerate() {
            if joint_index.insert(j.name.clone(), ji).is_some() {
                return Err(EmbodimentsError::Duplicate { kind: "joint", name: j.name.clone() });
            }
            joints.push(read_joint(j, &link_index)?);
        }
        let warnings = apply_mimics(robot, &joint_index, &mut joints)?;
        let root = link_tree(&mut links, &joints)?;
        let topo = topological_order(&links, &joints, root)?;
        let mut movable = Vec::new();
        for (ji, j) in joints.iter_mut().enumerate() {
            if j.kind.is_movable() {
                j.movable_index = Some(movable.len());
                movable.push(ji);
            }
        }
        Ok(RobotDescriptor {
            name: robot.name.clone(),
            links,
            joints,
            root,
            movable,
            topo,
            warnings,
            link_index,
            joint_index,
        })
    }

    /// Index of link `name`.
    pub fn link(&self, name: &str) -> Option<usize> {
        self.link_index.get(name).copied()
    }

    /// Index of joint `name`.
    pub fn joint(&self, name: &str) -> Option<usize> {
        self.joint_index.get(name).copied()
    }

    /// Movable coordinate index of joint `name` (errors if unknown or fixed).
    pub fn movable_index(&self, name: &str) -> Result<usize, EmbodimentsError> {
        self.joint(name)
            .and_then(|j| self.joints[j].movable_index)
            .ok_or_else(|| EmbodimentsError::Unknown { kind: "movable joint", name: name.into() })
    }

    /// Number of movable coordinates.
    pub fn dof(&self) -> usize {
        self.movable.len()
    }

    /// Names of the movable joints, in coordinate order.
    pub fn movable_names(&self) -> Vec<String> {
        self.movable.iter().map(|&j| self.joints[j].name.clone()).collect()
    }

    /// Overwrites every mimic joint's coordinate with `multiplier · q_target + offset`, except
    /// where `keep[i]` is true (a value given explicitly). `q` has [`Self::dof`] entries.
    pub fn apply_mimic(&self, q: &mut [f64], keep: Option<&[bool]>) {
        for &ji in &self.movable {
            let j = &self.joints[ji];
            let (Some(m), Some(i)) = (j.mimic, j.movable_index) else { continue };
            if keep.and_then(|k| k.get(i)).copied().unwrap_or(false) {
                continue;
            }
            let Some(t) = self.joints[m.joint].movable_index else { continue };
            if let (Some(&qt), true) = (q.get(t), i < q.len()) {
                q[i] = m.multiplier * qt + m.offset;
            }
        }
    }

    /// World (root-frame) pose of every link for movable coordinates `q` (used as given: apply
    /// [`Self::apply_mimic`] first to enforce mimic rules). Errors if `q.len() != dof()`.
    pub fn link_poses(&self, q: &[f64]) -> Result<Vec<Isometry3<f64>>, EmbodimentsError> {
        if q.len() != self.dof() {
            return Err(EmbodimentsError::Length {
                what: "movable joint positions",
                expected: self.dof(),
                got: q.len(),
            });
        }
        let mut poses = vec![Isometry3::identity(); self.links.len()];
        for &ji in &self.topo {
            let j = &self.joints[ji];
            let qj = j.movable_index.map(|i| q[i]).unwrap_or(0.0);
            poses[j.child] = poses[j.parent] * j.origin * j.motion(qj);
        }
        Ok(poses)
    }

    /// Joint indices on the path from link `base` down to link `tip` (in base → tip order), or
    /// `None` when `tip` is not below (or equal to) `base`.
    pub fn path(&self, base: usize, tip: usize) -> Option<Vec<usize>> {
        let mut path = Vec::new();
        let mut l = tip;
        while l != base {
            let j = self.links.get(l)?.parent_joint?;
            path.push(j);
            l = self.joints[j].parent;
            if path.len() > self.joints.len() {
                return None;
            }
        }
        path.reverse();
        Some(path)
    }

    /// Movable joints in the subtree below link `link` (joint indices, URDF order).
    pub fn movable_below(&self, link: usize) -> Vec<usize> {
        let mut out = Vec::new();
        let mut stack = vec![link];
        while let Some(l) = stack.pop() {
            for &ji in &self.links[l].child_joints {
                if self.joints[ji].kind.is_movable() {
                    out.push(ji);
                }
                stack.push(self.joints[ji].child);
            }
        }
        out.sort_unstable();
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const TWO: &str = r#"<robot name="two">
      <link name="base"/><link name="l1"/><link name="l2"/>
      <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/>
        <origin xyz="0 0 1" rpy="0 0 0"/><axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
      <joint name="j2" type="prismatic"><parent link="l1"/><child link="l2"/>
        <origin xyz="1 0 0"/><axis xyz="1 0 0"/><limit lower="0" upper="1" effort="1" velocity="1"/>
        <mimic joint="j1" multiplier="2" offset="0.5"/></joint>
    </robot>"#;

    #[test]
    fn parses_tree_and_mimic() {
        let d = RobotDescriptor::from_urdf_str(TWO).expect("parse");
        assert_eq!(d.dof(), 2);
        assert_eq!(d.links[d.root].name, "base");
        let mut q = vec![0.25, 0.0];
        d.apply_mimic(&mut q, None);
        assert_eq!(q[1], 1.0);
        let poses = d.link_poses(&q).expect("fk");
        let l2 = poses[d.link("l2").expect("l2")];
        // j1 rotates 0.25 about z, then l2 sits at 1 + 1.0 along the rotated x.
        assert!((l2.translation.vector - Vector3::new(2.0 * 0.25f64.cos(), 2.0 * 0.25f64.sin(), 1.0)).norm() < 1e-12);
    }

    /// base →j1 (revolute) l1 →j2 (prismatic, mimics j1) l2 →j3 (prismatic, mimics j2) l3.
    const CHAIN: &str = r#"<robot name="chain">
      <link name="base"/><link name="l1"/><link name="l2"/><link name="l3"/>
      <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/>
        <axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
      <joint name="j2" type="prismatic"><parent link="l1"/><child link="l2"/>
        <axis xyz="1 0 0"/><limit lower="0" upper="1" effort="1" velocity="1"/>
        <mimic joint="j1" multiplier="2" offset="0.5"/></joint>
      <joint name="j3" type="prismatic"><parent link="l2"/><child link="l3"/>
        <axis xyz="1 0 0"/><limit lower="0" upper="1"/>
        <mimic joint="j2" multiplier="-3" offset="0.25"/></joint>
    </robot>"#;

    #[test]
    fn mimic_chains_resolve_to_the_joint_they_end_at() {
        let d = RobotDescriptor::from_urdf_str(CHAIN).expect("a chain of mimic joints loads");
        let j3 = &d.joints[d.joint("j3").expect("j3")];
        let rule = j3.mimic.expect("j3 mimics");
        // q3 = −3·(2·q1 + 0.5) + 0.25 = −6·q1 − 1.25
        assert_eq!(d.joints[rule.joint].name, "j1");
        assert_eq!((rule.multiplier, rule.offset), (-6.0, -1.25));
        let mut q = vec![0.1, 0.0, 0.0];
        d.apply_mimic(&mut q, None);
        let (q2, q3) = (2.0 * 0.1 + 0.5, -3.0 * (2.0 * 0.1 + 0.5) + 0.25);
        assert!((q[1] - q2).abs() < 1e-12 && (q[2] - q3).abs() < 1e-12, "{q:?}");
        // j3's <limit> has no velocity or effort: defaults, and a warning naming it
        assert_eq!(j3.limits.velocity, DEFAULT_VELOCITY_PRISMATIC);
        assert_eq!(d.warnings.len(), 1, "{:?}", d.warnings);
        assert!(d.warnings[0].contains("'j3'"));
        // j1 mimicking j3 closes a cycle: refused, naming its joints
        let cyclic = CHAIN.replace(
            r#"<limit lower="-1" upper="1" effort="1" velocity="1"/></joint>"#,
            r#"<limit lower="-1" upper="1" effort="1" velocity="1"/><mimic joint="j3"/></joint>"#,
        );
        match RobotDescriptor::from_urdf_str(&cyclic) {
            Err(EmbodimentsError::MimicCycle { joints }) => {
                assert_eq!(joints.first(), joints.last());
                for j in ["j1", "j2", "j3"] {
                    assert!(joints.iter().any(|n| n == j), "{joints:?}");
                }
            }
            other => panic!("expected a mimic cycle, got {other:?}"),
        }
    }

    #[test]
    fn malformed_is_typed() {
        let e = RobotDescriptor::from_urdf_str(&TWO.replace("<child link=\"l2\"/>", "<child link=\"l9\"/>"));
        assert!(
            matches!(e, Err(EmbodimentsError::MissingLink { ref joint, role: "child", .. }) if joint == "j2"),
            "{e:?}"
        );
        let e = RobotDescriptor::from_urdf_str(&TWO.replace("mimic joint=\"j1\"", "mimic joint=\"j2\""));
        assert!(matches!(e, Err(EmbodimentsError::BadMimic { ref joint, .. }) if joint == "j2"), "{e:?}");
        let e = RobotDescriptor::from_urdf_str("  \n");
        assert!(matches!(e, Err(EmbodimentsError::EmptyUrdf)));
    }
}
