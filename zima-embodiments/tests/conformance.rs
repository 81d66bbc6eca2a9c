//! The shared conformance suite over every built-in embodiment and over every native action
//! mode, plus registry/pipeline wiring.

use zima_core::config::PipelineConfig;
use zima_core::plugin::Registry;
use zima_core::Embodiment;
use zima_embodiments::builtin::{builtin, BUILTIN_ROBOTS};
use zima_embodiments::conformance::{check_urdf_mapping, run_suite};
use zima_embodiments::mapping::{ActionMode, DecodeFrom, Mapping};
use zima_embodiments::{BuiltinEmbodiments, UrdfEmbodiment};

#[test]
fn every_builtin_passes_the_suite() {
    let expected =
        [("franka_droid", 17), ("franka_dual", 34), ("mobile_bimanual", 68), ("fetch", 21), ("allegro_right", 16)];
    for (name, count) in expected {
        let e = builtin(name).expect(name);
        assert_eq!(e.mask().count(), count, "{name}");
        check_urdf_mapping(&e).expect("mapping");
        let rep = run_suite(&e, 7).unwrap_or_else(|err| panic!("{err}"));
        println!("{name}: {rep:?}");
    }
    assert_eq!(BUILTIN_ROBOTS.len(), expected.len());
}

fn variant(name: &str, action: ActionMode, decode_from: DecodeFrom) -> UrdfEmbodiment {
    let r = BUILTIN_ROBOTS.iter().find(|r| r.name == name).expect("robot");
    let mut m = Mapping::from_toml(r.mapping, "m").expect("mapping");
    m.action = Some(action);
    m.decode_from = Some(decode_from);
    UrdfEmbodiment::from_urdf_str(r.urdf, Some(&m)).expect("build")
}

#[test]
fn every_action_mode_passes_the_suite() {
    for name in ["franka_droid", "franka_dual", "fetch"] {
        for action in [ActionMode::JointPosition, ActionMode::JointVelocity, ActionMode::EefPose, ActionMode::EefDelta]
        {
            let e = variant(name, action, DecodeFrom::Joints);
            let rep = run_suite(&e, 11).unwrap_or_else(|err| panic!("{name} {action:?}: {err}"));
            println!("{name} {action:?}: {rep:?}");
        }
    }
    // Decoding joint targets by IK from the EEF slot.
    let e = variant("franka_droid", ActionMode::JointPosition, DecodeFrom::Eef);
    run_suite(&e, 3).unwrap_or_else(|err| panic!("decode_from eef: {err}"));
}

#[test]
fn base_controller_mapping() {
    let r = BUILTIN_ROBOTS.iter().find(|r| r.name == "franka_droid").expect("robot");
    let m = Mapping::from_toml(&format!("{}\n[base]\ncontroller = \"planar_velocity\"\n", r.mapping), "m")
        .expect("mapping");
    let e = UrdfEmbodiment::from_urdf_str(r.urdf, Some(&m)).expect("build");
    assert_eq!(e.mask().count(), 20);
    assert!(e.state_names().ends_with(&["base_vx".to_string(), "base_vy".into(), "base_wz".into()]));
    run_suite(&e, 5).unwrap_or_else(|err| panic!("{err}"));
}

#[test]
fn droid_layout_and_gripper_normalisation() {
    let e = builtin("franka_droid").expect("droid");
    let names = e.state_names();
    assert_eq!(names.len(), 8);
    assert_eq!(names[7], "panda_finger_joint1");
    let mut s = vec![0.0, -0.5, 0.0, -2.0, 0.0, 1.5, 0.7, 0.04];
    assert_eq!(e.encode_state(&s).expect("enc").values[9], 0.0, "0.04 m = open = 0");
    s[7] = 0.0;
    assert_eq!(e.encode_state(&s).expect("enc").values[9], 1.0, "0 m = closed = 1");
    assert!(e.mask().indices().eq((0..10).chain(20..27)));
}

#[test]
fn registry_builds_from_a_pipeline_config() {
    let reg = Registry::with_plugins(vec![Box::new(BuiltinEmbodiments)]).expect("registry");
    assert_eq!(
        reg.names::<dyn Embodiment>(),
        ["allegro_right", "fetch", "franka_droid", "franka_dual", "mobile_bimanual"]
    );
    let cfg =
        PipelineConfig::from_str_named("[embodiment]\ncomponent = \"franka_dual\"\naction = \"eef_delta\"\n", "p.toml")
            .expect("cfg");
    let p = reg.build_pipeline(&cfg).expect("pipeline");
    let e = p.embodiment.expect("embodiment");
    assert_eq!(e.name(), "franka_dual");
    assert_eq!(e.action_spec().len(), 2 * (9 + 1));
    let cfg = PipelineConfig::from_str_named("[embodiment]\ncomponent = \"fetch\"\nurdf_path = \"x\"\n", "p.toml")
        .expect("cfg");
    let err = reg.build_pipeline(&cfg).err().expect("typo rejected").to_string();
    assert!(err.contains("embodiment.urdf_path"), "{err}");
    let cfg = PipelineConfig::from_str_named(
        "[embodiment]\ncomponent = \"fetch\"\nmapping = \"/nonexistent.toml\"\n",
        "p.toml",
    )
    .expect("cfg");
    let err = reg.build_pipeline(&cfg).err().expect("missing file").to_string();
    assert!(err.contains("embodiment.mapping"), "{err}");
}

#[test]
fn decode_from_eef_is_a_config_key() {
    use zima_core::embodiment::NativeChunk;
    let reg = Registry::with_plugins(vec![Box::new(BuiltinEmbodiments)]).expect("registry");
    let build = |extra: &str| {
        let cfg =
            PipelineConfig::from_str_named(&format!("[embodiment]\ncomponent = \"franka_droid\"\n{extra}"), "p.toml")
                .expect("cfg");
        reg.build_pipeline(&cfg).expect("pipeline").embodiment.expect("embodiment")
    };
    let (joints, eef) = (build(""), build("decode_from = \"eef\"\n"));
    let current = vec![0.0, -0.5, 0.0, -2.0, 0.0, 1.5, 0.7, 0.04];
    let target = vec![0.05, -0.45, 0.02, -1.95, 0.01, 1.55, 0.72, 0.02];
    let native = NativeChunk { dim: 8, values: target.clone() };
    let mut chunk = joints.encode_actions(&native, &current).expect("encode");
    // corrupt the arm-joint slots (20..27): only the EEF pose still says where the hand goes
    for i in 20..27 {
        chunk.values[i] += 0.3;
    }
    let from_joints = joints.decode_actions(&chunk, &current).expect("decode joints");
    let from_eef = eef.decode_actions(&chunk, &current).expect("decode eef");
    assert!((from_joints.values[0] - target[0] - 0.3).abs() < 1e-5, "joint slots decoded as they are");
    let kin = eef.kinematics().expect("kinematics");
    let chain = kin.chains()[0].clone();
    let want = kin.fk(&chain, &target).expect("fk");
    let got = kin.fk(&chain, &from_eef.values[..8]).expect("fk");
    assert!((want.p - got.p).norm() < 1e-4, "IK of the EEF slot reaches the target: {:?} vs {:?}", got.p, want.p);
    assert!((from_eef.values[7] - target[7]).abs() < 1e-6, "gripper unchanged");
    let cfg =
        PipelineConfig::from_str_named("[embodiment]\ncomponent = \"franka_droid\"\ndecode_from = \"ik\"\n", "p.toml")
            .expect("cfg");
    let err = reg.build_pipeline(&cfg).err().expect("bad value").to_string();
    assert!(err.contains("embodiment.decode_from"), "{err}");
}

#[test]
fn joint_targets_command_each_joint_in_its_urdf_units() {
    for r in BUILTIN_ROBOTS {
        let e = builtin(r.name).expect(r.name);
        let desc = zima_embodiments::RobotDescriptor::from_urdf_str(r.urdf).expect("urdf");
        let Some(targets) = e.joint_targets() else {
            // a base controller channel is no joint: such robots are refused, not mis-sent
            assert!(e.state_names().iter().any(|n| desc.joint(n).is_none()), "{}: no joint targets", r.name);
            continue;
        };
        let limits = e.limits();
        assert_eq!(targets.len(), limits.dims.len(), "{}", r.name);
        for (t, d) in targets.iter().zip(&limits.dims) {
            let j = desc.joint(&t.joint).unwrap_or_else(|| panic!("{}: '{}' is no URDF joint", r.name, t.joint));
            let (lo, hi) = (desc.joints[j].limits.lower, desc.joints[j].limits.upper);
            // both ends of the action's safe range land inside the joint's URDF range
            for a in [d.lower, d.upper] {
                let q = t.position(a);
                assert!(
                    q >= lo - 1e-12 && q <= hi + 1e-12,
                    "{}: {} action {a} → {q} outside [{lo}, {hi}]",
                    r.name,
                    t.joint
                );
            }
        }
    }
    // The Franka hand: 0 = open commands the finger 4 cm out, 1 = closed commands 0.
    let e = builtin("franka_droid").expect("franka");
    let targets = e.joint_targets().expect("joint targets");
    let g = targets.iter().find(|t| t.joint == "panda_finger_joint1").expect("finger");
    assert_eq!((g.position(0.0), g.position(1.0)), (0.04, 0.0));
    assert_eq!(targets.iter().filter(|t| t.scale == 1.0 && t.offset == 0.0).count(), 7);
    // A velocity-controlled variant has no joint-position targets.
    assert!(variant("franka_droid", ActionMode::JointVelocity, DecodeFrom::Joints).joint_targets().is_none());
}

/// Side letters are read as tokens (`l_elbow`) and glued to a body part (`LARM_ELBOW`), not
/// inside other words (`roll`, `link`).
#[test]
fn side_hints_read_side_letters_glued_to_body_parts() {
    use zima_embodiments::mapping::{side_hint, Side};
    for (name, want) in [
        ("l_elbow", Some(Side::Left)),
        ("arm_right_3_joint", Some(Side::Right)),
        ("LARM_ELBOW", Some(Side::Left)),
        ("RLEG_KNEE", Some(Side::Right)),
        ("rshoulder_pitch", Some(Side::Right)),
        ("wrist_roll_link", None),
        ("rarmature", None),
        ("larm_rarm", None),
    ] {
        assert_eq!(side_hint(name), want, "{name}");
    }
}

/// Every built-in robot with an arm states its own workspace box and the floor it works over,
/// and `inspect` reports them with every command dim's limits (by name, without a URDF path).
#[test]
fn every_builtin_arm_states_its_box_and_floor() {
    for r in BUILTIN_ROBOTS.iter() {
        let e = builtin(r.name).expect("builtin");
        let limits = e.limits();
        let report = zima_embodiments::inspect_report(std::path::Path::new(r.name), None).expect("inspect by name");
        let ws = &report["limits"]["workspace"];
        for (chain, b) in &limits.workspace {
            let entry = &ws[chain.as_str()];
            assert_eq!(entry["source"], "mapping", "{}: {chain} has no stated box: {entry}", r.name);
            let floor = entry["floor"].as_f64().unwrap_or_else(|| panic!("{}: {chain} has no floor", r.name));
            assert!(
                b.min[2] >= floor + 0.01 - 1e-12,
                "{}: {chain}: the box bottom {} is below the floor",
                r.name,
                b.min[2]
            );
            assert_eq!(entry["min"][2].as_f64(), Some(b.min[2]));
        }
        let dims = report["limits"]["dims"].as_array().expect("dims");
        assert_eq!(dims.len(), limits.dims.len(), "{}", r.name);
        for d in dims {
            assert!(d["acceleration"].as_f64().is_some_and(|a| a > 0.0), "{}: {d}", r.name);
            assert!(d["acceleration_source"].as_str().is_some(), "{}: {d}", r.name);
        }
    }
    // the Franka's box is its table cell, 1 cm above the table
    let franka = builtin("franka_droid").expect("franka").limits();
    assert_eq!(franka.workspace[0].1.min, [0.15, -0.55, 0.01]);
}

#[test]
fn a_mapping_sets_the_box_and_floor_and_bad_ones_are_refused() {
    let r = &BUILTIN_ROBOTS[0];
    let with = |extra: &str| {
        let text = format!("{}\n{extra}", r.mapping.split("[workspace.left_arm]").next().unwrap_or(r.mapping));
        Mapping::from_toml(&text, "m.toml").and_then(|m| UrdfEmbodiment::from_urdf_str(r.urdf, Some(&m)))
    };
    let e =
        with("[workspace.left_arm]\nmin = [0.2, -0.3, -0.1]\nmax = [0.7, 0.3, 0.6]\nfloor = 0.05\nclearance = 0.02\n")
            .expect("a box with a floor");
    assert_eq!(e.limits().workspace[0].1.min, [0.2, -0.3, 0.07]);
    let e = with("[workspace.left_arm]\nmin = [0.2, -0.3, 0.1]\nmax = [0.7, 0.3, 0.6]\nfloor = 0.0\n")
        .expect("box above floor");
    assert_eq!(e.limits().workspace[0].1.min[2], 0.1, "a box bottom above the floor stays");
    for (bad, why) in [
        ("[workspace.left_arm]\nmin = [0.2, -0.3, -0.1]\nmax = [0.7, 0.3, 0.6]\nfloor = 0.7\n", "above the box's top"),
        ("[workspace.left_arm]\nmin = [0.2, -0.3, -0.1]\nmax = [0.7, 0.3, 0.6]\nclearance = -0.1\n", "clearance"),
        ("[workspace.right_arm]\nmin = [0.2, -0.3, -0.1]\nmax = [0.7, 0.3, 0.6]\n", "names no arm chain"),
        ("[workspace.left_arm]\nmin = [0.2, -0.3, -0.1]\nmax = [0.7, 0.3, 0.6]\nfloor = nan\n", "floor must be finite"),
    ] {
        let e = with(bad).map(|_| ()).expect_err(bad).to_string();
        assert!(e.contains(why), "{bad}: {e}");
    }
}
