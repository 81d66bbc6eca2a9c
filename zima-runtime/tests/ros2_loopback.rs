//! ROS 2 over real DDS in one process: a "driver" node publishes JointState, images and an
//! instruction; the zima bridge observes them and publishes JointTrajectory commands, which
//! the driver receives. Uses a test-only domain id so parallel runs do not see each other.
#![cfg(feature = "ros2")]

use std::time::{Duration, Instant};
use zima_core::embodiment::JointTarget;
use zima_core::observation::CameraRole;
use zima_runtime::executor::{Robot, RuntimeError};
use zima_runtime::ros2::{
    CameraTopic, Header, JointState, JointTrajectory, Ros2Config, Ros2Node, Ros2Robot, RosCompressedImage, RosImage,
};

fn wait_for<T>(what: &str, timeout: Duration, mut f: impl FnMut() -> Option<T>) -> T {
    let t0 = Instant::now();
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(t0.elapsed() < timeout, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn joint_states_in_commands_out_over_dds() {
    let domain = 100 + (std::process::id() % 100) as u16;
    let cfg = Ros2Config {
        domain_id: domain,
        cameras: vec![
            CameraTopic {
                name: "wrist".into(),
                role: CameraRole::Wrist,
                topic: "/wrist/image_raw".into(),
                compressed: false,
            },
            CameraTopic {
                name: "ext".into(),
                role: CameraRole::Exterior1,
                topic: "/ext/image_raw/compressed".into(),
                compressed: true,
            },
        ],
        ..Default::default()
    };
    let names: Vec<String> = ["j1", "j2", "j3"].iter().map(|s| s.to_string()).collect();
    let targets = names.iter().map(|n| JointTarget::identity(n)).collect();
    let mut robot = Ros2Robot::new(&cfg, names.clone(), targets).expect("bridge");

    let mut driver = Ros2Node::new(domain, "driver", 5, true).expect("driver node");
    let js_pub = driver.publisher::<JointState>("/joint_states", "sensor_msgs", "JointState").expect("pub");
    let img_pub = driver.publisher::<RosImage>("/wrist/image_raw", "sensor_msgs", "Image").expect("pub");
    let png_pub = driver
        .publisher::<RosCompressedImage>("/ext/image_raw/compressed", "sensor_msgs", "CompressedImage")
        .expect("pub");
    let txt_pub = driver.publisher::<String>("/instruction", "std_msgs", "String").expect("pub");
    let cmd_sub =
        driver.subscription::<JointTrajectory>("/joint_command", "trajectory_msgs", "JointTrajectory").expect("sub");
    let ext_pixels: Vec<u8> = (0..12).map(|v| 200 - v).collect();
    let png = zima_train::data::encode_compressed(
        &zima_core::observation::Image { width: 2, height: 2, data: ext_pixels.clone() },
        zima_train::data::CompressedFormat::Png,
    )
    .expect("png");
    let compressed = RosCompressedImage { format: "png".into(), data: png, ..Default::default() };

    // Joint order on the wire differs from the embodiment's: matched by name.
    let state = JointState {
        header: Header::default(),
        name: vec!["j3".into(), "j1".into(), "j2".into()],
        position: vec![0.3, 0.1, 0.2],
        velocity: vec![0.0, 0.5, 0.0],
        effort: vec![],
    };
    let image = RosImage {
        height: 2,
        width: 2,
        encoding: "rgb8".into(),
        step: 6,
        data: (0..12).collect(),
        ..Default::default()
    };
    let obs = wait_for("JointState through DDS", Duration::from_secs(20), || {
        let _ = js_pub.publish(state.clone());
        let _ = img_pub.publish(image.clone());
        let _ = png_pub.publish(compressed.clone());
        let _ = txt_pub.publish("stack the cubes".to_string());
        robot.observe().ok().filter(|o| o.views.len() == 2 && !o.instruction.is_empty())
    });
    assert_eq!(obs.state, vec![0.1, 0.2, 0.3]);
    assert_eq!(obs.velocity, Some(vec![0.5, 0.0, 0.0]));
    assert_eq!(obs.views[0].image.data, (0..12).collect::<Vec<u8>>());
    assert_eq!(
        (obs.views[1].role, &obs.views[1].image.data),
        (CameraRole::Exterior1, &ext_pixels),
        "CompressedImage decoded"
    );
    assert_eq!(obs.instruction, "stack the cubes");

    let cmd = wait_for("JointTrajectory through DDS", Duration::from_secs(20), || {
        robot.command(&[0.11, 0.22, 0.33]).expect("publish");
        cmd_sub.take().ok().flatten().map(|(m, _)| m)
    });
    assert_eq!(cmd.joint_names, names);
    assert_eq!(cmd.points[0].positions, vec![0.11, 0.22, 0.33]);
    assert!(robot.command(&[f64::NAN, 0.0, 0.0]).is_err(), "NaN never published");

    // A state lacking a joint is an error naming it.
    let partial = JointState { name: vec!["j1".into()], position: vec![0.0], ..Default::default() };
    let err = wait_for("partial state", Duration::from_secs(20), || {
        let _ = js_pub.publish(partial.clone());
        robot.observe().err()
    });
    assert!(matches!(&err, RuntimeError::Robot(m) if m.contains("lacks joint 'j2'")), "{err}");
}

/// `zima run --robot ros2` against a position-controlled "robot" on the other side of DDS: the
/// driver here publishes the Franka's joint states, three camera images and an instruction,
/// and follows every command it receives. The run controls at rate, every command is finite
/// and inside the joint limits, and its recording replays exactly.
#[test]
fn zima_run_drives_a_ros2_robot_and_its_recording_replays() {
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::{Arc, Mutex};
    use zima_core::embodiment::Embodiment;

    let root = |p: &str| format!("{}/../{p}", env!("CARGO_MANIFEST_DIR"));
    let tiny = root("configs/tiny_models.toml");
    let reg = zima_runtime::core_registry().expect("registry");
    let policy = zima_runtime::policy::PipelinePolicy::from_config(&reg, std::path::Path::new(&tiny)).expect("policy");
    let emb: &dyn Embodiment = policy.parts().embodiment.as_deref().expect("embodiment");
    let names = emb.state_names();
    let roles = emb.camera_roles();
    // the robot's own description: every joint's range in its URDF units
    let urdf = zima_embodiments::RobotDescriptor::from_urdf_file(std::path::Path::new(&format!(
        "{}/../zima-embodiments/robots/panda.urdf",
        env!("CARGO_MANIFEST_DIR")
    )))
    .expect("panda.urdf");
    let range = |joint: &str| {
        let j = urdf.joint(joint).unwrap_or_else(|| panic!("'{joint}' is no joint of panda.urdf"));
        (urdf.joints[j].limits.lower, urdf.joints[j].limits.upper)
    };

    let domain = 200 + (std::process::id() % 30) as u16;
    let dir = std::env::temp_dir().join(format!("zima-ros2-run-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let mut cfg = std::fs::read_to_string(&tiny).expect("config");
    cfg.push_str(&format!("\n[ros2]\ndomain_id = {domain}\nnode = \"zima_under_test\"\n"));
    for (i, role) in roles.iter().enumerate() {
        let role = serde_json::to_value(role).expect("role");
        cfg.push_str(&format!("\n[[ros2.cameras]]\nname = \"cam{i}\"\nrole = {role}\ntopic = \"/cam{i}/image_raw\"\n"));
    }
    let cfg_path = dir.join("ros2_tiny.toml");
    std::fs::write(&cfg_path, cfg).expect("write config");
    let rec = dir.join("ros2_run.mcap");

    // The driver: state follows the last command (a perfect position controller).
    let mut driver = Ros2Node::new(domain, "driver", 5, true).expect("driver node");
    let js_pub = driver.publisher::<JointState>("/joint_states", "sensor_msgs", "JointState").expect("pub");
    let img_pubs: Vec<_> = (0..roles.len())
        .map(|i| driver.publisher::<RosImage>(&format!("/cam{i}/image_raw"), "sensor_msgs", "Image").expect("pub"))
        .collect();
    let txt_pub = driver.publisher::<String>("/instruction", "std_msgs", "String").expect("pub");
    let cmd_sub =
        driver.subscription::<JointTrajectory>("/joint_command", "trajectory_msgs", "JointTrajectory").expect("sub");
    let q: Vec<f64> = names.iter().map(|n| 0.5 * (range(n).0 + range(n).1)).collect();
    let state = Arc::new(Mutex::new(q));
    let commands = Arc::new(Mutex::new(Vec::<JointTrajectory>::new()));
    let stop = Arc::new(AtomicBool::new(false));
    let driver_thread = {
        let (state, commands, stop, names) = (state.clone(), commands.clone(), stop.clone(), names.clone());
        std::thread::spawn(move || {
            let mut k = 0u8;
            while !stop.load(Ordering::Relaxed) {
                while let Ok(Some((m, _))) = cmd_sub.take() {
                    if let Some(p) = m.points.first() {
                        // a position controller: each named joint goes where it is sent
                        let mut s = state.lock().expect("state");
                        for (j, v) in m.joint_names.iter().zip(&p.positions) {
                            if let Some(i) = names.iter().position(|n| n == j) {
                                s[i] = *v;
                            }
                        }
                    }
                    commands.lock().expect("commands").push(m);
                }
                let position = state.lock().expect("state").clone();
                let _ = js_pub.publish(JointState {
                    header: Header::default(),
                    name: names.clone(),
                    position,
                    velocity: vec![],
                    effort: vec![],
                });
                for (i, p) in img_pubs.iter().enumerate() {
                    let data: Vec<u8> = (0..16 * 16 * 3)
                        .map(|j| (j as u8).wrapping_mul(7).wrapping_add(k).wrapping_add(40 * i as u8))
                        .collect();
                    let _ = p.publish(RosImage {
                        height: 16,
                        width: 16,
                        encoding: "rgb8".into(),
                        step: 48,
                        data,
                        ..Default::default()
                    });
                }
                let _ = txt_pub.publish("reach the red disc".to_string());
                k = k.wrapping_add(1);
                std::thread::sleep(Duration::from_millis(20));
            }
        })
    };

    let out = std::process::Command::new(env!("CARGO_BIN_EXE_zima"))
        .args([
            "run",
            "--robot",
            "ros2",
            "--config",
            cfg_path.to_str().expect("utf8"),
            "--seconds",
            "4",
            "--wait",
            "30",
            "--record",
            rec.to_str().expect("utf8"),
        ])
        .output()
        .expect("zima run");
    stop.store(true, Ordering::Relaxed);
    driver_thread.join().expect("driver");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_str(stdout.lines().last().expect("line")).expect("json");
    assert_eq!(report["robot"], "ros2");
    assert!(report["control_hz"].as_f64().expect("hz") > 20.0, "{report}");
    assert!(report["chunks"].as_u64().expect("chunks") > 5, "{report}");
    assert_eq!(report["model_errors"], 0, "{report}");

    let commands = commands.lock().expect("commands");
    assert!(commands.len() > 30, "only {} commands arrived over DDS", commands.len());
    let mut gripper_seen = false;
    for c in commands.iter() {
        assert_eq!(c.joint_names.len(), c.points[0].positions.len());
        for (j, v) in c.joint_names.iter().zip(&c.points[0].positions) {
            // in the named joint's URDF units and range (the gripper: its driver finger, metres)
            let (lo, hi) = range(j);
            assert!(
                v.is_finite() && *v >= lo - 1e-9 && *v <= hi + 1e-9,
                "{j} = {v} outside its URDF range [{lo}, {hi}]"
            );
            gripper_seen |= j == "panda_finger_joint1";
        }
    }
    assert!(gripper_seen, "no command named the gripper's driver joint");

    let replay = std::process::Command::new(env!("CARGO_BIN_EXE_zima"))
        .args(["replay", rec.to_str().expect("utf8"), "--config", cfg_path.to_str().expect("utf8")])
        .output()
        .expect("zima replay");
    let stdout = String::from_utf8_lossy(&replay.stdout);
    assert!(replay.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&replay.stderr));
    let r: serde_json::Value = serde_json::from_str(stdout.lines().last().expect("line")).expect("json");
    assert_eq!(r["matched"], true, "{r}");
    assert!(r["rollouts"].as_u64().expect("rollouts") >= 1, "{r}");
    std::fs::remove_dir_all(&dir).ok();
}
