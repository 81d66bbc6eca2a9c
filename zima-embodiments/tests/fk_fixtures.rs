//! FK of every fixture robot against pybullet's reference poses (1e-5 m, 1e-5 rad), through
//! both the descriptor API and the `fk_report` JSON the CLI prints.

use nalgebra::{Quaternion, UnitQuaternion};
use serde_json::Value;
use zima_embodiments::report::fk_report_str;
use zima_embodiments::RobotDescriptor;

/// The built-in robots' URDFs, and the Koch v1.1 follower arm as mani-skill ships it (its
/// `<limit>`s have no `velocity`: pybullet and MuJoCo load it, urdfdom and Pinocchio refuse it).
const ROBOTS: [&str; 5] = ["panda", "fetch", "so100", "allegro_right", "koch"];

fn urdf_path(robot: &str) -> String {
    let dir = env!("CARGO_MANIFEST_DIR");
    match robot {
        "koch" => format!("{dir}/tests/fixtures/koch/follower_arm_v1.1.urdf"),
        _ => format!("{dir}/robots/{robot}.urdf"),
    }
}

fn load(robot: &str) -> (String, Value) {
    let dir = env!("CARGO_MANIFEST_DIR");
    let urdf = std::fs::read_to_string(urdf_path(robot)).expect("urdf");
    let reference =
        std::fs::read_to_string(format!("{dir}/tests/fixtures/{robot}/fk_reference.json")).expect("reference");
    (urdf, serde_json::from_str(&reference).expect("json"))
}

fn quat(v: &Value) -> UnitQuaternion<f64> {
    let a: Vec<f64> = v.as_array().expect("q").iter().map(|x| x.as_f64().expect("f")).collect();
    UnitQuaternion::from_quaternion(Quaternion::new(a[3], a[0], a[1], a[2]))
}

fn vec3(v: &Value) -> [f64; 3] {
    let a: Vec<f64> = v.as_array().expect("p").iter().map(|x| x.as_f64().expect("f")).collect();
    [a[0], a[1], a[2]]
}

#[test]
fn fk_matches_pybullet_reference() {
    for robot in ROBOTS {
        let (urdf, reference) = load(robot);
        let desc = RobotDescriptor::from_urdf_str(&urdf).expect("parse");
        assert_eq!(desc.links[desc.root].name, reference["base_link"].as_str().expect("base"), "{robot}");
        let samples = reference["samples"].as_array().expect("samples");
        assert_eq!(samples.len(), 32);
        let (mut worst_p, mut worst_r, mut checked) = (0.0f64, 0.0f64, 0usize);
        for s in samples {
            let joints = serde_json::to_string(&s["joint_positions"]).expect("ser");
            let report = fk_report_str(&urdf, &joints).expect("fk");
            let root = &report["links"][reference["base_link"].as_str().expect("b")];
            assert_eq!(vec3(&root["position"]), [0.0; 3]);
            for (link, pose) in s["link_poses"].as_object().expect("poses") {
                let got = &report["links"][link];
                assert!(!got.is_null(), "{robot}: link {link} missing from the report");
                let (p, q) = (vec3(&got["position"]), quat(&got["quaternion_xyzw"]));
                let (pr, qr) = (vec3(&pose["position"]), quat(&pose["quaternion_xyzw"]));
                let dp = (0..3).map(|i| (p[i] - pr[i]).abs()).fold(0.0, f64::max);
                let dr = q.angle_to(&qr);
                worst_p = worst_p.max(dp);
                worst_r = worst_r.max(dr);
                assert!(
                    dp < 1e-5 && dr < 1e-5,
                    "{robot} link {link}: position error {dp:.2e} m, rotation error {dr:.2e} rad"
                );
                checked += 1;
            }
        }
        println!("{robot}: {checked} link poses, worst {worst_p:.2e} m / {worst_r:.2e} rad");
    }
}

#[test]
fn a_urdf_whose_limits_have_no_velocity_loads_with_the_default_and_a_warning() {
    let (urdf, _) = load("koch");
    let desc = RobotDescriptor::from_urdf_str(&urdf).expect("koch loads");
    let j = &desc.joints[desc.joint("joint_1").expect("joint_1")];
    assert!(j.limits.velocity > 0.0 && j.limits.velocity.is_finite());
    assert!(desc.warnings.iter().any(|w| w.contains("joint_1") && w.contains("velocity")), "{:?}", desc.warnings);
}
