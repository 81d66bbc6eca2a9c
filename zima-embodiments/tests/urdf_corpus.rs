//! Every URDF of the `example-robot-data` package (69 files: arms, hands, quadrupeds, humanoids,
//! mobile manipulators, aerial robots) loads, and forward kinematics of random configurations
//! matches Pinocchio's, link by link; each gets an automatic slot mapping. The files are read from the installed package
//! (BSD-3-Clause; each robot description keeps its own licence there), not copied here.
//!
//! Needs `ZIMA_PIN_PYTHON`: a Python with `pin` and `example-robot-data` (`.ci/run` installs
//! them from `.ci/requirements-pin.txt`); with `CI` set it fails without one.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;
use std::process::Command;
use zima_embodiments::RobotDescriptor;

const POSITION_TOL: f64 = 1e-6;
const ROTATION_TOL: f64 = 1e-6;

#[test]
fn every_example_robot_data_urdf_loads_and_its_fk_matches_pinocchio() {
    let Some(python) = std::env::var("ZIMA_PIN_PYTHON").ok().filter(|s| !s.is_empty()) else {
        if std::env::var("CI").is_ok() {
            panic!("CI is set but ZIMA_PIN_PYTHON is not: point it at a python with pin and example-robot-data");
        }
        eprintln!("skipping the URDF corpus: set ZIMA_PIN_PYTHON to a python with pin and example-robot-data");
        return;
    };
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/python/pin_fk.py");
    let out = Command::new(&python).arg(&script).args(["--samples", "3", "--seed", "7"]).output().expect("run python");
    assert!(out.status.success(), "pin_fk.py: {}", String::from_utf8_lossy(&out.stderr));
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).expect("pin_fk.py json");
    let root = PathBuf::from(r["robots"].as_str().expect("robots folder"));
    let files = r["files"].as_object().expect("files");
    assert!(files.len() >= 60, "only {} URDFs in example-robot-data", files.len());
    let (mut loaded_files, mut compared_links, mut mapped_coordinates) = (0, 0, 0);
    for (rel, f) in files {
        let path = root.join(rel);
        let loaded = RobotDescriptor::from_urdf_file(&path);
        if let Some(e) = f.get("pin_error") {
            // what the reference refuses is refused here too (ur3.urdf: a robot without a name)
            assert!(loaded.is_err(), "{rel}: Pinocchio refuses it ({e}) but it loaded");
            continue;
        }
        let desc = loaded.unwrap_or_else(|e| panic!("{rel}: does not load: {e}"));
        // the automatic slot mapping is proposed for every robot (legs and heads left out)
        let mapping = zima_embodiments::SlotMapping::resolve(&desc, None)
            .unwrap_or_else(|e| panic!("{rel}: no automatic slot mapping: {e}"));
        mapped_coordinates += mapping.mask().count();
        loaded_files += 1;
        for s in f["samples"].as_array().expect("samples") {
            let ours = zima_embodiments::fk_report(&path, &s["joints"].to_string())
                .unwrap_or_else(|e| panic!("{rel}: fk: {e}"));
            for (link, reference) in s["links"].as_object().expect("links") {
                assert!(desc.link(link).is_some(), "{rel}: Pinocchio's link '{link}' is not a link here");
                let o = &ours["links"][link.as_str()];
                let num = |v: &serde_json::Value| v.as_f64().expect("number");
                let p: Vec<f64> = o["position"].as_array().expect("position").iter().map(num).collect();
                let q: Vec<f64> = o["quaternion_xyzw"].as_array().expect("quaternion").iter().map(num).collect();
                let want: Vec<f64> = reference.as_array().expect("pose").iter().map(num).collect();
                let dp = p.iter().zip(&want[..3]).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
                // q and −q are the same rotation
                let dot: f64 = q.iter().zip(&want[3..]).map(|(a, b)| a * b).sum();
                assert!(dp < POSITION_TOL, "{rel}: link '{link}' is {dp:e} m from Pinocchio's");
                assert!(1.0 - dot.abs() < ROTATION_TOL, "{rel}: link '{link}' rotation differs (|q·q'| = {dot})");
                compared_links += 1;
            }
        }
    }
    println!(
        "{loaded_files} URDFs loaded and mapped ({mapped_coordinates} unified coordinates), {compared_links} link poses equal to Pinocchio's"
    );
    assert!(loaded_files >= 60 && compared_links > 1000, "{loaded_files} files, {compared_links} links");
}
