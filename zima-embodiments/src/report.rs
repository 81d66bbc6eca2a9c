//! Machine-readable reports behind `zima embodiment fk` and `zima embodiment inspect`.
//!
//! - [`fk_report`]: `{"links": {name: {"position": [x,y,z], "quaternion_xyzw": [x,y,z,w]}}}` for
//!   every link frame, the root at the origin. Joints not listed default to 0; a mimic joint that
//!   is not listed follows its target (URDF rule), a listed one takes the listed value — so a
//!   caller can set every movable joint independently (as the pybullet fixtures do).
//! - [`inspect_report`]: the tree, the slot mapping (with reasons), the mask and the limits the
//!   safety projection enforces (per command dim, and each arm chain's workspace box and floor).

use crate::descriptor::RobotDescriptor;
use crate::error::EmbodimentsError;
use crate::mapping::{Mapping, SlotMapping, DEFAULT_FLOOR_CLEARANCE};
use crate::urdf_embodiment::{UrdfEmbodiment, ACCEL_FACTOR};
use nalgebra::Isometry3;
use serde_json::{json, Map, Value};
use std::path::Path;
use zima_core::embodiment::{Embodiment, Limits};

/// Movable coordinates from a JSON object `{joint name: position}`: unknown names, fixed joints
/// and non-numbers are errors; unlisted joints are 0 (mimic joints: follow their target).
pub fn joints_from_json(desc: &RobotDescriptor, joints_json: &str) -> Result<Vec<f64>, EmbodimentsError> {
    let bad = |message: String| EmbodimentsError::JointsJson { message };
    let v: Value = serde_json::from_str(joints_json).map_err(|e| bad(format!("not JSON: {e}")))?;
    let obj = v.as_object().ok_or_else(|| bad("expected a JSON object {joint name: position}".into()))?;
    let mut q = vec![0.0; desc.dof()];
    let mut given = vec![false; desc.dof()];
    for (name, val) in obj {
        let i = desc.movable_index(name).map_err(|_| match desc.joint(name) {
            Some(_) => bad(format!("'{name}' is a fixed joint")),
            None => bad(format!("unknown joint '{name}'")),
        })?;
        let x = val
            .as_f64()
            .filter(|x| x.is_finite())
            .ok_or_else(|| bad(format!("joint '{name}': expected a finite number, got {val}")))?;
        q[i] = x;
        given[i] = true;
    }
    desc.apply_mimic(&mut q, Some(&given));
    Ok(q)
}

/// The pose JSON `{"position": [..], "quaternion_xyzw": [..]}` of an isometry.
pub fn pose_json(p: &Isometry3<f64>) -> Value {
    let t = p.translation.vector;
    let q = p.rotation.coords; // nalgebra stores (i, j, k, w)
    json!({ "position": [t.x, t.y, t.z], "quaternion_xyzw": [q.x, q.y, q.z, q.w] })
}

/// FK of every link frame as JSON, from URDF text.
pub fn fk_report_str(urdf: &str, joints_json: &str) -> Result<Value, EmbodimentsError> {
    let desc = RobotDescriptor::from_urdf_str(urdf)?;
    let q = joints_from_json(&desc, joints_json)?;
    let poses = desc.link_poses(&q)?;
    let mut links = Map::new();
    for (l, p) in desc.links.iter().zip(&poses) {
        links.insert(l.name.clone(), pose_json(p));
    }
    Ok(json!({ "links": links }))
}

/// `zima embodiment fk <robot.urdf> --joints <positions.json>`: `joints_json` is the JSON text
/// of `{joint name: position}`.
pub fn fk_report(urdf_path: &Path, joints_json: &str) -> Result<Value, EmbodimentsError> {
    fk_report_str(&read(urdf_path)?, joints_json)
}

fn read(path: &Path) -> Result<String, EmbodimentsError> {
    std::fs::read_to_string(path).map_err(|source| EmbodimentsError::Io { path: path.display().to_string(), source })
}

/// The tree as JSON: root, links (with parent joint) and joints (type, parent, child, axis,
/// origin, limits, mimic).
pub fn tree_json(desc: &RobotDescriptor) -> Value {
    let lim = |x: f64| if x.is_finite() { json!(x) } else { Value::Null };
    let joints: Vec<Value> = desc
        .joints
        .iter()
        .map(|j| {
            json!({
                "name": j.name,
                "type": j.kind,
                "parent": desc.links[j.parent].name,
                "child": desc.links[j.child].name,
                "axis": [j.axis.x, j.axis.y, j.axis.z],
                "origin": pose_json(&j.origin),
                "limits": if j.kind.is_movable() { json!({
                    "lower": lim(j.limits.lower), "upper": lim(j.limits.upper),
                    "velocity": lim(j.limits.velocity), "effort": lim(j.limits.effort),
                }) } else { Value::Null },
                "mimic": j.mimic.map(|m| json!({
                    "joint": desc.joints[m.joint].name, "multiplier": m.multiplier, "offset": m.offset,
                })),
            })
        })
        .collect();
    let links: Vec<Value> = desc
        .links
        .iter()
        .map(|l| json!({ "name": l.name, "parent_joint": l.parent_joint.map(|j| desc.joints[j].name.clone()) }))
        .collect();
    json!({
        "robot": desc.name,
        "root": desc.links[desc.root].name,
        "dof": desc.dof(),
        "movable_joints": desc.movable_names(),
        "links": links,
        "joints": joints,
    })
}

/// Inspect report from URDF text and optional mapping TOML text.
pub fn inspect_report_str(urdf: &str, mapping_toml: Option<(&str, &str)>) -> Result<Value, EmbodimentsError> {
    let desc = RobotDescriptor::from_urdf_str(urdf)?;
    let mapping = match mapping_toml {
        Some((text, file)) => Some(Mapping::from_toml(text, file)?),
        None => None,
    };
    let sm = SlotMapping::resolve(&desc, mapping.as_ref())?;
    let limits = UrdfEmbodiment::new(desc.clone(), sm.clone())?.limits();
    Ok(json!({
        "tree": tree_json(&desc),
        "mapping": sm.to_json(&desc),
        "mask": sm.mask(),
        "active_coordinates": sm.mask().count(),
        "limits": limits_json(&desc, &sm, &limits),
        "warnings": desc.warnings,
    }))
}

/// The limits the safety projection enforces: per command dim (position range, velocity,
/// acceleration and where the acceleration comes from) and per arm chain the workspace box of
/// the end effector (the floor, when set, already raises its lower z) and the floor itself.
pub fn limits_json(desc: &RobotDescriptor, sm: &SlotMapping, limits: &Limits) -> Value {
    let dims: Vec<Value> = limits
        .dims
        .iter()
        .map(|d| {
            let urdf_acc = desc.joint(&d.name).is_some_and(|j| desc.joints[j].limits.acceleration.is_finite());
            let source = if urdf_acc { "urdf".to_string() } else { format!("default: {ACCEL_FACTOR} × velocity") };
            json!({
                "name": d.name, "lower": d.lower, "upper": d.upper,
                "velocity": d.velocity, "acceleration": d.acceleration, "acceleration_source": source,
            })
        })
        .collect();
    let mut workspace = Map::new();
    for (chain, b) in &limits.workspace {
        let given = sm.workspace.get(chain);
        workspace.insert(
            chain.clone(),
            json!({
                "min": b.min, "max": b.max,
                "source": if given.is_some() { "mapping" } else { "default: the chain's reach" },
                "floor": given.and_then(|g| g.floor),
                "clearance": given.and_then(|g| g.floor.map(|_| g.clearance.unwrap_or(DEFAULT_FLOOR_CLEARANCE))),
            }),
        );
    }
    json!({ "dims": dims, "workspace": workspace })
}

/// `zima embodiment inspect <robot.urdf | built-in name> [--mapping m.toml]`: the tree, the slot
/// mapping (what went where and why), the mask (sorted list of active coordinates) and the
/// limits as JSON. A built-in's name (`franka_droid`, …) stands for its URDF and, without
/// `--mapping`, its mapping file.
pub fn inspect_report(urdf_path: &Path, mapping: Option<&Path>) -> Result<Value, EmbodimentsError> {
    let builtin =
        crate::builtin::BUILTIN_ROBOTS.iter().find(|r| !urdf_path.exists() && urdf_path.as_os_str() == r.name);
    if let (Some(r), None) = (builtin, mapping) {
        return inspect_report_str(r.urdf, Some((r.mapping, &format!("{}.toml (built in)", r.name))));
    }
    let urdf = match builtin {
        Some(r) => r.urdf.to_string(),
        None => read(urdf_path)?,
    };
    match mapping {
        Some(m) => {
            let text = read(m)?;
            inspect_report_str(&urdf, Some((&text, &m.display().to_string())))
        }
        None => inspect_report_str(&urdf, None),
    }
}
