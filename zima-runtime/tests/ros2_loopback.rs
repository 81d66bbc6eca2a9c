//! ROS 2 over real DDS in one process: a "driver" node publishes JointState, images and an
//! instruction; the zima bridge observes them and publishes JointTrajectory commands, which
//! the driver receives. Uses a test-only domain id so parallel runs do not see each other.
#![cfg(feature = "ros2")]

use std::time::{Duration, Instant};
use zima_core::observation::CameraRole;
use zima_runtime::executor::Robot;
use zima_runtime::ros2::{CameraTopic, Header, JointState, JointTrajectory, RosImage, Ros2Config, Ros2Node, Ros2Robot};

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
        cameras: vec![CameraTopic { name: "wrist".into(), role: CameraRole::Wrist, topic: "/wrist/image_raw".into() }],
        ..Default::default()
    };
    let names: Vec<String> = ["j1", "j2", "j3"].iter().map(|s| s.to_string()).collect();
    let mut robot = Ros2Robot::new(&cfg, names.clone()).expect("bridge");

    let mut driver = Ros2Node::new(domain, "driver", 5, true).expect("driver node");
    let js_pub = driver.publisher::<JointState>("/joint_states", "sensor_msgs", "JointState").expect("pub");
    let img_pub = driver.publisher::<RosImage>("/wrist/image_raw", "sensor_msgs", "Image").expect("pub");
    let txt_pub = driver.publisher::<String>("/instruction", "std_msgs", "String").expect("pub");
    let cmd_sub = driver.subscription::<JointTrajectory>("/joint_command", "trajectory_msgs", "JointTrajectory").expect("sub");

    // Joint order on the wire differs from the embodiment's: matched by name.
    let state = JointState {
        header: Header::default(),
        name: vec!["j3".into(), "j1".into(), "j2".into()],
        position: vec![0.3, 0.1, 0.2],
        velocity: vec![0.0, 0.5, 0.0],
        effort: vec![],
    };
    let image = RosImage { height: 2, width: 2, encoding: "rgb8".into(), step: 6, data: (0..12).collect(), ..Default::default() };
    let obs = wait_for("JointState through DDS", Duration::from_secs(20), || {
        let _ = js_pub.publish(state.clone());
        let _ = img_pub.publish(image.clone());
        let _ = txt_pub.publish("stack the cubes".to_string());
        robot.observe().ok().filter(|o| !o.views.is_empty() && !o.instruction.is_empty())
    });
    assert_eq!(obs.state, vec![0.1, 0.2, 0.3]);
    assert_eq!(obs.velocity, Some(vec![0.5, 0.0, 0.0]));
    assert_eq!(obs.views[0].image.data, (0..12).collect::<Vec<u8>>());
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
    assert!(err.contains("lacks joint 'j2'"), "{err}");
}
