//! Meta-World smoke test: the harness in `tests/metaworld` records one scripted-expert episode
//! that `zima dataset inspect` and `zima stats` read, then drives `zima serve` (the
//! `sawyer_metaworld` tiny pipeline with random weights) through `openpi-client` for one short
//! episode and checks the harness's final JSON line.
//!
//! Needs `ZIMA_METAWORLD_PYTHON` pointing at a Python with `tests/metaworld/requirements.txt`
//! installed and a headless GL (EGL) — `.ci/run` makes one. Without it the test fails in CI
//! (`CI` set) and is skipped with a message elsewhere.

use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

const ROOT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/..");

fn python() -> Option<String> {
    match std::env::var("ZIMA_METAWORLD_PYTHON") {
        Ok(p) if !p.is_empty() => Some(p),
        _ => {
            assert!(
                std::env::var("CI").is_err(),
                "ZIMA_METAWORLD_PYTHON must point at a Python with tests/metaworld/requirements.txt in CI"
            );
            eprintln!(
                "skipping: set ZIMA_METAWORLD_PYTHON to a Python with tests/metaworld/requirements.txt installed"
            );
            None
        }
    }
}

/// Runs the harness (`python -m zima_metaworld ARGS`) and returns its last stdout line as JSON.
fn harness(py: &str, args: &[&str]) -> serde_json::Value {
    let out = Command::new(py)
        .args(["-m", "zima_metaworld"])
        .args(args)
        .current_dir(Path::new(ROOT).join("tests/metaworld"))
        .env("MUJOCO_GL", std::env::var("MUJOCO_GL").unwrap_or_else(|_| "egl".into()))
        .output()
        .expect("run the Meta-World harness");
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(out.status.success(), "zima_metaworld {args:?} failed:\n{stdout}\n{stderr}");
    let last = stdout.lines().rev().find(|l| !l.trim().is_empty()).unwrap_or_default();
    serde_json::from_str(last).unwrap_or_else(|e| panic!("last line is not JSON ({e}): {last}\n{stderr}"))
}

fn zima(args: &[&str]) -> serde_json::Value {
    let out = Command::new(env!("CARGO_BIN_EXE_zima")).args(args).output().expect("run zima");
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(out.status.success(), "zima {args:?} failed:\n{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_str(&stdout).unwrap_or_else(|e| panic!("zima {args:?}: not JSON ({e}): {stdout}"))
}

struct Scratch(PathBuf);

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

#[test]
fn metaworld_demo_is_readable_and_an_episode_runs_through_zima_serve() {
    let Some(py) = python() else { return };
    let dir = Scratch(std::env::temp_dir().join(format!("zima-metaworld-smoke-{}", std::process::id())));
    let data = dir.0.join("data");
    let data_s = data.display().to_string();

    // 1. One expert episode, recorded.
    let gen = harness(&py, &["gen", "--tasks", "reach-v3", "--episodes", "1", "--out", &data_s]);
    assert_eq!(gen["tasks"]["reach-v3"]["episodes"], 1, "{gen}");
    let file = data.join("reach-v3.mcap");
    let file_s = file.display().to_string();

    // 2. zima reads it: one complete robot episode, three cameras in their roles, the instruction.
    let report = zima(&["dataset", "inspect", &file_s]);
    assert_eq!(report["ok"], true, "{report}");
    let ep = &report["episodes"][0];
    assert_eq!(ep["embodiment"], "sawyer_metaworld", "{ep}");
    assert_eq!(ep["kind"], "robot", "{ep}");
    assert_eq!(ep["joints"], serde_json::json!(["hand_x", "hand_y", "hand_z", "gripper_distance"]), "{ep}");
    assert_eq!(ep["action_dim"], 4, "{ep}");
    let roles: Vec<&str> =
        ep["cameras"].as_array().expect("cameras").iter().filter_map(|c| c["role"].as_str()).collect();
    for role in ["exterior_1", "exterior_2", "wrist"] {
        assert!(roles.contains(&role), "camera role {role} missing: {ep}");
    }
    assert_eq!(ep["instructions"][0]["text"], "reach the goal position", "{ep}");

    // 3. The normaliser fits over it through the sawyer_metaworld embodiment.
    let config = format!("{ROOT}/configs/metaworld/serve_random.toml");
    let norm = dir.0.join("normalizer.json").display().to_string();
    let out = Command::new(env!("CARGO_BIN_EXE_zima"))
        .args(["stats", "--config", &config, "--horizon", "33", "--out", &norm, &file_s])
        .output()
        .expect("zima stats");
    assert!(out.status.success(), "zima stats failed: {}", String::from_utf8_lossy(&out.stderr));
    assert!(Path::new(&norm).exists());

    // 4. zima serve + the harness's eval over openpi-client: one 20-step episode.
    let mut child = Command::new(env!("CARGO_BIN_EXE_zima"))
        .args(["serve", "--config", &config, "--port", "0"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start zima serve");
    let mut line = String::new();
    BufReader::new(child.stdout.take().expect("stdout")).read_line(&mut line).expect("read");
    let port = line.trim().rsplit(':').next().unwrap_or("").to_string();
    if port.parse::<u16>().is_err() {
        let _ = child.kill();
        let mut err = String::new();
        if let Some(mut e) = child.stderr.take() {
            let _ = e.read_to_string(&mut err);
        }
        panic!("zima serve did not start: {line} {err}");
    }
    let result = std::panic::catch_unwind(|| {
        harness(
            &py,
            &["eval", "--port", &port, "--tasks", "reach-v3", "--episodes", "1", "--max-steps", "20", "--replan", "8"],
        )
    });
    let _ = child.kill();
    let _ = child.wait();
    let r = result.unwrap_or_else(|e| std::panic::resume_unwind(e));
    let task = &r["tasks"]["reach-v3"];
    assert_eq!(task["attempts"], 1, "{r}");
    assert!(task["successes"].as_u64().is_some_and(|s| s <= 1), "{r}");
    assert!(r["task_macro"].as_f64().is_some_and(|m| (0.0..=1.0).contains(&m)), "{r}");
    // 20 steps, a new chunk every 8: 3 requests, each with the server's own timing.
    assert_eq!(r["latency"]["requests"], 3, "{r}");
    assert!(r["mean_server_latency_ms"].as_f64().is_some_and(|ms| ms > 0.0), "{r}");
    assert_eq!(r["chunking"]["action_shape"], serde_json::json!([8, 4]), "{r}");
    assert_eq!(r["server"]["embodiment"], "sawyer_metaworld", "{r}");
}
