//! A LeRobot v3 dataset through the `zima` command line: `zima dataset inspect`, `zima stats`
//! and a short `zima train` on the SO-100. In CI the dataset is made by the real `lerobot`
//! package (`ZIMA_LEROBOT_PYTHON`, `zima-train/scripts/make_lerobot_dataset.py`: create, add
//! frames, save episodes, offline); elsewhere without it, the committed fixture the same
//! script wrote.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::Command;

const ROOT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/..");

struct Scratch(PathBuf);
impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// The dataset: written now by `lerobot` when its Python is given, else the fixture.
fn dataset(dir: &Path) -> PathBuf {
    match std::env::var("ZIMA_LEROBOT_PYTHON") {
        Ok(py) if !py.is_empty() => {
            let out = dir.join("so100_lerobot");
            let run = Command::new(&py)
                .arg(Path::new(ROOT).join("zima-train/scripts/make_lerobot_dataset.py"))
                .arg(&out)
                .args(["--episodes", "3", "--frames", "24"])
                .env("HF_HUB_OFFLINE", "1")
                .env("HF_LEROBOT_HOME", dir.join("hf"))
                .output()
                .expect("run the lerobot script");
            assert!(run.status.success(), "make_lerobot_dataset.py failed: {}", String::from_utf8_lossy(&run.stderr));
            out
        }
        _ => {
            assert!(
                std::env::var("CI").is_err(),
                "ZIMA_LEROBOT_PYTHON must point at a Python with lerobot (.ci/requirements-lerobot.txt) in CI"
            );
            eprintln!("ZIMA_LEROBOT_PYTHON unset: reading the committed fixture instead of a fresh lerobot dataset");
            Path::new(ROOT).join("zima-train/tests/fixtures/lerobot_so100_av1")
        }
    }
}

fn run_json(args: &[&str], cache: &Path) -> serde_json::Value {
    let out = Command::new(env!("CARGO_BIN_EXE_zima")).args(args).env("ZIMA_CACHE_DIR", cache).output().expect("zima");
    assert!(out.status.success(), "zima {args:?} failed: {}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    // `dataset inspect` prints one pretty JSON document, the others end with a JSON line
    serde_json::from_str(text.trim())
        .or_else(|_| serde_json::from_str(text.trim().lines().last().unwrap_or("")))
        .unwrap_or_else(|e| panic!("zima {args:?}: not JSON ({e}): {text}"))
}

#[test]
fn a_lerobot_dataset_is_inspected_fitted_and_trained_on() {
    let dir = Scratch(std::env::temp_dir().join(format!("zima-lerobot-cli-{}", std::process::id())));
    std::fs::create_dir_all(&dir.0).expect("dir");
    let cache = dir.0.join("cache");
    let data = dataset(&dir.0);
    let data_s = data.display().to_string();
    let deg = std::f64::consts::PI / 180.0;
    let config = dir.0.join("so100_lerobot.toml");
    std::fs::write(
        &config,
        format!(
            r#"[pipeline]
name = "so100-lerobot"

[embodiment]
component = "so100"

[tokenizer]
component = "patch"
stride = [4, 4, 4]

[text_encoder]
component = "byte-text"
preset = "tiny"

[action_head]
component = "fast-dit"
preset = "mini-px"
init = "random"
threads = 1

[topics.cameras]
front = {{ role = "exterior_1" }}
wrist = {{ role = "wrist" }}

# lerobot's so_follower with use_degrees: the arm in degrees, the gripper in percent open
[topics.lerobot.joints]
"shoulder_pan.pos" = {{ joint = "shoulder_pan", scale = {deg} }}
"shoulder_lift.pos" = {{ joint = "shoulder_lift", scale = {deg} }}
"elbow_flex.pos" = {{ joint = "elbow_flex", scale = {deg} }}
"wrist_flex.pos" = {{ joint = "wrist_flex", scale = {deg} }}
"wrist_roll.pos" = {{ joint = "wrist_roll", scale = {deg} }}
"gripper.pos" = {{ joint = "gripper", scale = 0.022, offset = -1.1 }}

[train]
stage = "fast"
steps = 3
batch = 2
threads = 1
log_every = 1
out = "run"
stats = "normalizer.json"
data = [{{ files = ["{data_s}"] }}]
clip = {{ chunks = 2, frames_per_chunk = 8, horizon = 8, view = [32, 32] }}
"#
        ),
    )
    .expect("config");
    let config_s = config.display().to_string();

    // inspect: three complete SO-100 episodes, their tasks as instructions, both cameras
    let report = run_json(&["dataset", "inspect", &data_s, "--config", &config_s], &cache);
    assert_eq!(report["ok"], true, "{report}");
    assert_eq!(report["lerobot"]["robot_type"], "so100_follower", "{report}");
    let eps = report["episodes"].as_array().expect("episodes");
    assert_eq!(eps.len(), 3, "{report}");
    assert_eq!(eps[0]["instructions"][0]["text"], "pick up the red cube", "{report}");
    assert_eq!(eps[2]["instructions"][0]["text"], "open the gripper", "{report}");
    assert_eq!(eps[0]["joints"][0], "shoulder_pan", "{report}");
    let roles: Vec<&str> =
        eps[0]["cameras"].as_array().expect("cameras").iter().filter_map(|c| c["role"].as_str()).collect();
    assert_eq!(roles, ["exterior_1", "wrist"], "{report}");

    // stats over the dataset folder through the so100 embodiment
    let norm = dir.0.join("normalizer.json");
    let stats = run_json(
        &["stats", "--config", &config_s, "--horizon", "9", "--out", &norm.display().to_string(), &data_s],
        &cache,
    );
    assert_eq!(stats["embodiment"], "so100", "{stats}");
    assert_eq!(stats["episodes"], 3, "{stats}");

    // and a short Fast-head run on it
    let summary = run_json(&["train", "--config", &config_s, "--quiet"], &cache);
    assert_eq!(summary["steps"], 3, "{summary}");
    assert!(summary["last_loss"].as_f64().is_some_and(f64::is_finite), "{summary}");
    let model = summary["model"].as_str().expect("model");
    assert!(Path::new(model).is_file() || dir.0.join(model).is_file(), "{summary}");

    // export: the episodes, in the SO-100's units, as a new LeRobot dataset
    let exported = dir.0.join("exported");
    let exported_s = exported.display().to_string();
    let report = run_json(&["dataset", "export-lerobot", &data_s, "--config", &config_s, "--out", &exported_s], &cache);
    assert_eq!(report["episodes"], 3, "{report}");
    assert_eq!(report["frames"], 72, "{report}");
    assert_eq!(report["fps"], 30.0, "{report}");
    let want: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data.join("expected.json")).expect("expected")).expect("json");
    let Ok(py) = std::env::var("ZIMA_LEROBOT_PYTHON") else { return };
    // read back by lerobot itself
    let read_back = r#"
import json, sys
from lerobot.datasets.lerobot_dataset import LeRobotDataset
ds = LeRobotDataset("zima/exported", root=sys.argv[1], video_backend="pyav")
first = ds[0]
last = ds[len(ds) - 1]
print(json.dumps({"frames": len(ds), "episodes": ds.meta.total_episodes, "fps": ds.meta.fps,
                  "state0": first["observation.state"].tolist(), "task0": first["task"], "task_last": last["task"],
                  "image": list(first["observation.images.front"].shape), "names": ds.meta.features["observation.state"]["names"]}))
"#;
    let out =
        Command::new(&py).args(["-c", read_back, &exported_s]).env("HF_HUB_OFFLINE", "1").output().expect("python");
    assert!(out.status.success(), "lerobot cannot load the export: {}", String::from_utf8_lossy(&out.stderr));
    let got: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&out.stdout).trim().lines().last().expect("line")).expect("json");
    assert_eq!(got["frames"], 72, "{got}");
    assert_eq!(got["episodes"], 3, "{got}");
    assert_eq!(got["task0"], "pick up the red cube", "{got}");
    assert_eq!(got["task_last"], "open the gripper", "{got}");
    assert_eq!(got["image"], serde_json::json!([3, 48, 64]), "{got}");
    assert_eq!(got["names"][0], "shoulder_pan", "{got}");
    // the first state, in radians (and the gripper's native opening) as the mapping made it
    let s0: Vec<f64> =
        want["episodes"][0]["states"][0].as_array().expect("state").iter().map(|v| v.as_f64().expect("num")).collect();
    for k in 0..6 {
        let native = if k < 5 { s0[k] * deg } else { s0[k] * 0.022 - 1.1 };
        let v = got["state0"][k].as_f64().expect("num");
        assert!((v - native).abs() < 1e-5, "joint {k}: {v} against {native}");
    }
}
