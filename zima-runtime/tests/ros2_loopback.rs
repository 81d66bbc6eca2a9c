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
/// `zima run --robot ros2` on the tiny models: its config (the tiny pipeline with a `[ros2]`
/// section on `domain` and one raw camera topic `/cam<i>/image_raw` per camera role), the
/// robot's joint names and its URDF (every joint's range in its own units).
struct RunSetup {
    dir: std::path::PathBuf,
    cfg_path: std::path::PathBuf,
    names: Vec<String>,
    cameras: usize,
    urdf: zima_embodiments::RobotDescriptor,
}

impl RunSetup {
    fn new(tag: &str, domain: u16) -> RunSetup {
        use zima_core::embodiment::Embodiment;
        let root = |p: &str| format!("{}/../{p}", env!("CARGO_MANIFEST_DIR"));
        let tiny = root("configs/tiny_models.toml");
        let reg = zima_runtime::core_registry().expect("registry");
        let policy =
            zima_runtime::policy::PipelinePolicy::from_config(&reg, std::path::Path::new(&tiny)).expect("policy");
        let emb: &dyn Embodiment = policy.parts().embodiment.as_deref().expect("embodiment");
        let names = emb.state_names();
        let roles = emb.camera_roles();
        let urdf = zima_embodiments::RobotDescriptor::from_urdf_file(std::path::Path::new(&root(
            "zima-embodiments/robots/panda.urdf",
        )))
        .expect("panda.urdf");
        let dir = std::env::temp_dir().join(format!("zima-ros2-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let mut cfg = std::fs::read_to_string(&tiny).expect("config");
        cfg.push_str(&format!("\n[ros2]\ndomain_id = {domain}\nnode = \"zima_under_test\"\n"));
        for (i, role) in roles.iter().enumerate() {
            let role = serde_json::to_value(role).expect("role");
            cfg.push_str(&format!(
                "\n[[ros2.cameras]]\nname = \"cam{i}\"\nrole = {role}\ntopic = \"/cam{i}/image_raw\"\n"
            ));
        }
        let cfg_path = dir.join("ros2_tiny.toml");
        std::fs::write(&cfg_path, cfg).expect("write config");
        RunSetup { dir, cfg_path, names, cameras: roles.len(), urdf }
    }

    /// `zima run --robot ros2` on this setup's config for `seconds`, waiting up to 30 s for
    /// the first joint state, with `extra` arguments.
    fn zima_run(&self, seconds: u32, extra: &[&str]) -> std::process::Output {
        let (cfg, secs) = (self.cfg_path.to_str().expect("utf8"), seconds.to_string());
        let mut args = vec!["run", "--robot", "ros2", "--config", cfg, "--seconds", secs.as_str(), "--wait", "30"];
        args.extend_from_slice(extra);
        std::process::Command::new(env!("CARGO_BIN_EXE_zima")).args(&args).output().expect("zima run")
    }

    /// The URDF range of `joint`.
    fn range(&self, joint: &str) -> (f64, f64) {
        let j = self.urdf.joint(joint).unwrap_or_else(|| panic!("'{joint}' is no joint of panda.urdf"));
        (self.urdf.joints[j].limits.lower, self.urdf.joints[j].limits.upper)
    }

    /// The middle of every joint's range.
    fn middle(&self) -> Vec<f64> {
        self.names.iter().map(|n| 0.5 * (self.range(n).0 + self.range(n).1)).collect()
    }

    /// Every commanded position is finite and inside its named joint's URDF range, in its units
    /// (the gripper: its driver finger, metres), and the gripper's driver joint is commanded.
    fn check_commands<'a>(&self, commands: impl IntoIterator<Item = (&'a [String], &'a [f64])>) {
        let mut gripper_seen = false;
        for (names, positions) in commands {
            assert_eq!(names.len(), positions.len());
            for (j, v) in names.iter().zip(positions) {
                let (lo, hi) = self.range(j);
                assert!(
                    v.is_finite() && *v >= lo - 1e-9 && *v <= hi + 1e-9,
                    "{j} = {v} outside its URDF range [{lo}, {hi}]"
                );
                gripper_seen |= j == "panda_finger_joint1";
            }
        }
        assert!(gripper_seen, "no command named the gripper's driver joint");
    }
}

/// The peer robot of a `zima run` test: publishes the setup's joint states (following the last
/// command, a perfect position controller), one image per camera and an instruction at 50 Hz,
/// and keeps every command it receives with its arrival time. With `states_for`, it stops
/// publishing joint states after that long (cameras and commands go on).
struct Driver {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    commands: std::sync::Arc<std::sync::Mutex<Vec<(Instant, JointTrajectory)>>>,
    thread: std::thread::JoinHandle<()>,
    started: Instant,
}

impl Driver {
    fn start(setup: &RunSetup, domain: u16, states_for: Option<Duration>) -> Driver {
        use std::sync::atomic::{AtomicBool, Ordering};
        use std::sync::{Arc, Mutex};
        let names = setup.names.clone();
        let mut node = Ros2Node::new(domain, "driver", 5, true).expect("driver node");
        let js_pub = node.publisher::<JointState>("/joint_states", "sensor_msgs", "JointState").expect("pub");
        let img_pubs: Vec<_> = (0..setup.cameras)
            .map(|i| node.publisher::<RosImage>(&format!("/cam{i}/image_raw"), "sensor_msgs", "Image").expect("pub"))
            .collect();
        let txt_pub = node.publisher::<String>("/instruction", "std_msgs", "String").expect("pub");
        let cmd_sub =
            node.subscription::<JointTrajectory>("/joint_command", "trajectory_msgs", "JointTrajectory").expect("sub");
        let mut state = setup.middle();
        let commands = Arc::new(Mutex::new(Vec::new()));
        let stop = Arc::new(AtomicBool::new(false));
        let (c, st) = (commands.clone(), stop.clone());
        let thread = std::thread::spawn(move || {
            let _node = node;
            let (t0, mut k) = (Instant::now(), 0u8);
            while !st.load(Ordering::Relaxed) {
                while let Ok(Some((m, _))) = cmd_sub.take() {
                    if let Some(p) = m.points.first() {
                        for (j, v) in m.joint_names.iter().zip(&p.positions) {
                            if let Some(i) = names.iter().position(|n| n == j) {
                                state[i] = *v;
                            }
                        }
                    }
                    c.lock().expect("commands").push((Instant::now(), m));
                }
                if states_for.is_none_or(|d| t0.elapsed() < d) {
                    let _ = js_pub.publish(JointState {
                        header: Header::default(),
                        name: names.clone(),
                        position: state.clone(),
                        velocity: vec![],
                        effort: vec![],
                    });
                }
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
        });
        Driver { stop, commands, thread, started: Instant::now() }
    }

    /// Stops the driver; the commands it received, with their arrival times.
    fn finish(self) -> Vec<(Instant, JointTrajectory)> {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        self.thread.join().expect("driver");
        std::mem::take(&mut *self.commands.lock().expect("commands"))
    }
}

/// When `/joint_states` stop while the cameras go on, `zima run` holds the robot: the watchdog
/// reports the stale state, and every command from then on repeats one position.
#[test]
fn zima_run_holds_the_robot_when_joint_states_stop() {
    let domain = 40 + (std::process::id() % 50) as u16;
    let setup = RunSetup::new("stale", domain);
    let states_for = Duration::from_secs(4);
    let driver = Driver::start(&setup, domain, Some(states_for));
    let started = driver.started;
    let out = setup.zima_run(7, &[]);
    let commands = driver.finish();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_str(stdout.lines().last().expect("line")).expect("json");
    let events = report["watchdog"].as_array().expect("watchdog events");
    assert!(events.iter().any(|e| e["kind"] == "state_stale"), "{report}");
    // After the last state, the watchdog's limit (5 control periods) and DDS delivery: held.
    let quiet = started + states_for + Duration::from_millis(800);
    let late: Vec<&[f64]> =
        commands.iter().filter(|(t, _)| *t > quiet).map(|(_, c)| c.points[0].positions.as_slice()).collect();
    assert!(late.len() > 10, "the robot was not commanded to hold: {} late commands", late.len());
    assert!(late.iter().all(|c| c == &late[0]), "commands moved without joint states");
    setup.check_commands(commands.iter().map(|(_, c)| (c.joint_names.as_slice(), c.points[0].positions.as_slice())));
    std::fs::remove_dir_all(&setup.dir).ok();
}

#[test]
fn zima_run_drives_a_ros2_robot_and_its_recording_replays() {
    let domain = 200 + (std::process::id() % 30) as u16;
    let setup = RunSetup::new("run", domain);
    let (cfg_path, dir) = (setup.cfg_path.clone(), setup.dir.clone());
    let rec = dir.join("ros2_run.mcap");

    let driver = Driver::start(&setup, domain, None);
    let out = setup.zima_run(4, &["--record", rec.to_str().expect("utf8")]);
    let commands = driver.finish();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_str(stdout.lines().last().expect("line")).expect("json");
    assert_eq!(report["robot"], "ros2");
    assert!(report["control_hz"].as_f64().expect("hz") > 20.0, "{report}");
    assert!(report["chunks"].as_u64().expect("chunks") > 5, "{report}");
    assert_eq!(report["model_errors"], 0, "{report}");

    assert!(commands.len() > 30, "only {} commands arrived over DDS", commands.len());
    setup.check_commands(commands.iter().map(|(_, c)| (c.joint_names.as_slice(), c.points[0].positions.as_slice())));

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

/// `zima run --robot ros2` driving a robot on another DDS implementation: Eclipse Cyclone DDS
/// through its Python binding (`tests/python/cyclone_robot.py`, needs `ZIMA_PYTHON` with
/// `cyclonedds`), speaking ROS 2's wire names and types. Both run inside a network namespace of
/// their own (`unshare`, loopback up with multicast and a 224.0.0.0/4 route), so discovery
/// never leaves it. The robot must receive ≥ 30 commands per second, every value finite and
/// inside its joint's URDF range in its units.
#[test]
fn a_cyclone_dds_robot_is_driven_in_joint_units_inside_a_network_namespace() {
    let Some(python) = std::env::var("ZIMA_PYTHON").ok().filter(|s| !s.is_empty()) else {
        assert!(std::env::var("CI").is_err(), "CI is set but ZIMA_PYTHON is not (a python with cyclonedds)");
        eprintln!("skipping: set ZIMA_PYTHON to a python with `cyclonedds`");
        return;
    };
    let has_dds = std::process::Command::new(&python).args(["-c", "import cyclonedds.domain"]).status();
    if !has_dds.is_ok_and(|s| s.success()) {
        assert!(std::env::var("CI").is_err(), "CI is set but {python} has no `cyclonedds`");
        eprintln!("skipping: {python} has no `cyclonedds`");
        return;
    }
    let setup = RunSetup::new("cyclone", 7);
    let peer = format!("{}/tests/python/cyclone_robot.py", env!("CARGO_MANIFEST_DIR"));
    let joints = serde_json::to_string(&setup.names).expect("names");
    let start = serde_json::to_string(&setup.middle()).expect("start");
    let peer_out = setup.dir.join("peer.json");
    let script = format!(
        "set -u\n\
         ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo || exit 90\n\
         '{python}' '{peer}' --domain 7 --joints '{joints}' --start '{start}' --cameras {cams} > '{out}' &\n\
         P=$!\n\
         '{zima}' run --robot ros2 --config '{cfg}' --seconds 4 --wait 30 --control-hz 50\n\
         R=$?\n\
         kill -TERM $P; wait $P\n\
         exit $R\n",
        cams = setup.cameras,
        out = peer_out.display(),
        zima = env!("CARGO_BIN_EXE_zima"),
        cfg = setup.cfg_path.display(),
    );
    // a network namespace of our own (a user namespace too, so no privilege is needed)
    let out = std::process::Command::new("unshare")
        .args(["--map-root-user", "--net", "bash", "-c", &script])
        .output()
        .expect("unshare");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "status {:?}\n{stdout}\n{stderr}", out.status);
    let report: serde_json::Value = serde_json::from_str(stdout.lines().last().expect("line")).expect("json");
    assert_eq!(
        (&report["robot"], &report["model_errors"]),
        (&serde_json::json!("ros2"), &serde_json::json!(0)),
        "{report}"
    );

    let peer: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&peer_out).expect("peer output")).expect("peer json");
    let commands = peer["commands"].as_array().expect("commands");
    assert!(commands.len() > 60, "the Cyclone DDS robot received {} commands", commands.len());
    let t = |c: &serde_json::Value| c["t"].as_f64().expect("t");
    let rate = (commands.len() - 1) as f64 / (t(&commands[commands.len() - 1]) - t(&commands[0]));
    assert!(rate >= 30.0, "commands at {rate:.1} Hz");
    let parsed: Vec<(Vec<String>, Vec<f64>)> = commands
        .iter()
        .map(|c| {
            let names = c["names"].as_array().expect("names").iter().map(|n| n.as_str().expect("name").to_string());
            let pos = c["positions"].as_array().expect("positions").iter().map(|v| v.as_f64().unwrap_or(f64::NAN));
            (names.collect(), pos.collect())
        })
        .collect();
    assert!(parsed.iter().all(|(n, _)| n == &setup.names), "every command names the robot's joints");
    setup.check_commands(parsed.iter().map(|(n, p)| (n.as_slice(), p.as_slice())));
    std::fs::remove_dir_all(&setup.dir).ok();
}
