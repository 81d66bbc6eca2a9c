//! The plugin runs the same conformance suite as the built-ins, is built from a pipeline
//! config, and its FK matches the pybullet reference.

use zima_core::config::PipelineConfig;
use zima_core::plugin::Registry;
use zima_core::Embodiment;
use zima_embodiments::conformance::{check_urdf_mapping, run_suite};
use zima_embodiments::mapping::ActionMode;
use zima_embodiments::BuiltinEmbodiments;
use zima_robot_so100::{so100, So100Plugin};

#[test]
fn conformance_suite() {
    let e = so100().expect("so100");
    check_urdf_mapping(&e).expect("mapping");
    let rep = run_suite(&e, 42).unwrap_or_else(|err| panic!("{err}"));
    println!("{rep:?}");
    // 5 arm joints + 2 masked, EEF 9, gripper 1.
    assert_eq!(e.mask().count(), 15);
    assert_eq!(e.mask().count_in(zima_core::Slot::LeftArm), 5);
    assert_eq!(e.state_names(), ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper"]);
}

#[test]
fn every_action_mode() {
    let reg = Registry::with_plugins(vec![Box::new(So100Plugin)]).expect("registry");
    for action in ["joint_position", "joint_velocity", "eef_pose", "eef_delta"] {
        let cfg = PipelineConfig::from_str_named(
            &format!("[embodiment]\ncomponent = \"so100\"\naction = \"{action}\"\n"),
            "p.toml",
        )
        .expect("cfg");
        let e = reg.build_pipeline(&cfg).expect("pipeline").embodiment.expect("embodiment");
        run_suite(e.as_ref(), 5).unwrap_or_else(|err| panic!("{action}: {err}"));
    }
    let _ = ActionMode::EefPose;
}

#[test]
fn pipeline_config_with_builtins() {
    let cfg = PipelineConfig::from_file(std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/configs/so100_pipeline.toml"
    )))
    .expect("config");
    let reg = Registry::with_plugins(vec![Box::new(BuiltinEmbodiments), Box::new(So100Plugin)]).expect("registry");
    assert_eq!(reg.provider::<dyn Embodiment>("so100"), Some("zima-robot-so100"));
    let p = reg.build_pipeline(&cfg).expect("pipeline");
    let e = p.embodiment.expect("embodiment");
    assert_eq!(e.name(), "so100");
    assert_eq!(e.control_rate_hz(), 30.0);
    // Gripper: 1.1 rad = open = 0, -1.1 rad = closed = 1.
    let s = e.encode_state(&[0.0, 0.0, 0.0, 0.0, 0.0, -1.1]).expect("enc");
    assert!((s.values[9] - 1.0).abs() < 1e-6);
}

#[test]
fn fk_matches_reference() {
    let reference: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../zima-embodiments/tests/fixtures/so100/fk_reference.json"
        ))
        .expect("reference"),
    )
    .expect("json");
    for s in reference["samples"].as_array().expect("samples") {
        let joints = serde_json::to_string(&s["joint_positions"]).expect("ser");
        let r = zima_embodiments::report::fk_report_str(zima_robot_so100::URDF, &joints).expect("fk");
        for (link, pose) in s["link_poses"].as_object().expect("poses") {
            for i in 0..3 {
                let (a, b) =
                    (r["links"][link]["position"][i].as_f64().expect("a"), pose["position"][i].as_f64().expect("b"));
                assert!((a - b).abs() < 1e-5, "{link}");
            }
        }
    }
}
