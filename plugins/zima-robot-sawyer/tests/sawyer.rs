//! The Sawyer plugin runs the shared conformance suite, builds from a pipeline config, and maps
//! Meta-World's observations and actions into the slots as the crate docs state.

use zima_core::config::PipelineConfig;
use zima_core::embodiment::{ActionKind, NativeChunk};
use zima_core::observation::CameraRole;
use zima_core::plugin::Registry;
use zima_core::{Embodiment, Slot};
use zima_embodiments::conformance::run_suite_cases;
use zima_embodiments::BuiltinEmbodiments;
use zima_robot_sawyer::{SawyerMetaWorld, SawyerPlugin, ACTION_SCALE, NAME};

#[test]
fn conformance_suite() {
    let e = SawyerMetaWorld::new();
    let rep = run_suite_cases(&e, 7, 32).unwrap_or_else(|err| panic!("{err}"));
    println!("{rep:?}");
    assert_eq!(e.mask().count(), 10);
    assert_eq!(e.mask().count_in(Slot::LeftEef), 9);
    assert_eq!(e.mask().count_in(Slot::LeftGripper), 1);
    assert_eq!(e.state_names(), ["hand_x", "hand_y", "hand_z", "gripper_distance"]);
    assert_eq!(e.camera_roles(), [CameraRole::Exterior1, CameraRole::Exterior2, CameraRole::Wrist]);
    assert_eq!(e.control_rate_hz(), 80.0);
    assert!(matches!(e.action_spec().dims[0], ActionKind::EefPose { coordinate: 0, delta: false, .. }));
}

#[test]
fn builds_from_config_next_to_the_builtins() {
    let reg = Registry::with_plugins(vec![Box::new(BuiltinEmbodiments), Box::new(SawyerPlugin)]).expect("registry");
    assert_eq!(reg.provider::<dyn Embodiment>(NAME), Some("zima-robot-sawyer"));
    let cfg =
        PipelineConfig::from_str_named("[embodiment]\ncomponent = \"sawyer_metaworld\"\n", "p.toml").expect("cfg");
    let e = reg.build_pipeline(&cfg).expect("pipeline").embodiment.expect("embodiment");
    assert_eq!(e.name(), NAME);
    // Unknown keys are configuration errors, not ignored.
    let bad =
        PipelineConfig::from_str_named("[embodiment]\ncomponent = \"sawyer_metaworld\"\nurdf = \"x\"\n", "p.toml")
            .expect("cfg");
    let err = reg.build_pipeline(&bad).err().expect("unknown key rejected").to_string();
    assert!(err.contains("urdf"), "{err}");
}

#[test]
fn state_layout_matches_metaworld_obs() {
    let e = SawyerMetaWorld::new();
    // obs[0:4] of a Meta-World reset: hand at (0, 0.6, 0.2), fingers open (1.0).
    let s = e.encode_state(&[0.0046, 0.6014, 0.1951, 1.0]).expect("state");
    assert!(
        (s.values[0] - 0.0046).abs() < 1e-6
            && (s.values[1] - 0.6014).abs() < 1e-6
            && (s.values[2] - 0.1951).abs() < 1e-6
    );
    // rot6d of the mocap quaternion (1, 0, 1, 0)/√2 (90° about y): columns (0, 0, -1), (0, 1, 0).
    let r6 = &s.values[3..9];
    for (a, b) in r6.iter().zip([0.0, 0.0, -1.0, 0.0, 1.0, 0.0]) {
        assert!((a - b).abs() < 1e-6, "{r6:?}");
    }
    assert_eq!(s.values[9], 0.0, "open fingers are closure 0");
    let closed = e.encode_state(&[0.0, 0.6, 0.2, 0.25]).expect("state");
    assert!((closed.values[9] - 0.75).abs() < 1e-6);
    assert!(s.values[10..].iter().all(|v| *v == 0.0));
}

#[test]
fn chunk_relative_is_the_displacement_in_the_hand_frame() {
    let e = SawyerMetaWorld::new();
    let current = [0.0, 0.6, 0.2, 1.0];
    // Two absolute targets: +1 cm in x, then +1 cm in x and -2 cm in z, closing.
    let native = NativeChunk { dim: 4, values: vec![0.01, 0.6, 0.2, 0.0, 0.01, 0.6, 0.18, 1.0] };
    let rel = e.encode_actions_relative(&native, &current).expect("relative");
    // R0 = Ry(90°): R0ᵀ (dx, dy, dz) = (-dz, dy, dx).
    let step1 = rel.step(1);
    assert!(
        (step1[0] - 0.02).abs() < 1e-6 && step1[1].abs() < 1e-6 && (step1[2] - 0.01).abs() < 1e-6,
        "{:?}",
        &step1[..3]
    );
    assert_eq!(step1[9], 1.0);
    let back = e.decode_actions_relative(&rel, &current).expect("decode");
    for (a, b) in back.values.iter().zip(&native.values) {
        assert!((a - b).abs() < 1e-6);
    }
}

#[test]
fn metaworld_delta_round_trip_as_the_harness_does_it() {
    // What tests/metaworld records and executes: target = hand + clip(a)·scale; a = (target − hand)/scale.
    let e = SawyerMetaWorld::new();
    let hand = [0.05, 0.62, 0.15, 0.8];
    let env_action = [0.5, -1.0, 0.25, 1.0];
    let target: Vec<f64> =
        (0..3).map(|i| hand[i] + env_action[i] * ACTION_SCALE).chain([(env_action[3] + 1.0) / 2.0]).collect();
    let chunk = e.encode_actions(&NativeChunk { dim: 4, values: target.clone() }, &hand).expect("encode");
    let native = e.decode_actions(&chunk, &hand).expect("decode");
    for i in 0..3 {
        let a = (native.values[i] - hand[i]) / ACTION_SCALE;
        assert!((a - env_action[i]).abs() < 1e-4, "axis {i}: {a}");
    }
    assert!((2.0 * native.values[3] - 1.0 - env_action[3]).abs() < 1e-6);
}

#[test]
fn bad_input_is_an_error() {
    let e = SawyerMetaWorld::new();
    assert!(e.encode_state(&[0.0; 3]).is_err());
    assert!(e.encode_state(&[0.0, f64::NAN, 0.0, 0.0]).is_err());
    let ok_state = [0.0, 0.6, 0.2, 1.0];
    assert!(e.encode_actions(&NativeChunk { dim: 3, values: vec![0.0; 6] }, &ok_state).is_err());
    assert!(e.encode_actions(&NativeChunk { dim: 4, values: vec![0.0; 6] }, &ok_state).is_err());
    assert!(e.encode_actions(&NativeChunk { dim: 4, values: vec![] }, &ok_state).is_err());
    assert!(e.encode_actions(&NativeChunk { dim: 4, values: vec![0.0, f64::INFINITY, 0.0, 0.0] }, &ok_state).is_err());
    assert!(e.encode_actions(&NativeChunk { dim: 4, values: vec![0.0; 4] }, &[0.0; 2]).is_err());
    // A unified vector without the Sawyer's slots cannot be decoded.
    let empty = zima_core::StateVec::zeros(zima_core::Mask::EMPTY);
    assert!(e.decode_state(&empty).is_err());
    let mut chunk = zima_core::ActionChunk::zeros(2, e.mask());
    chunk.values[0] = f32::NAN;
    assert!(e.decode_actions(&chunk, &ok_state).is_err());
}
