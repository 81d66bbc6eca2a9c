//! Meta-World smoke test: the harness in `tests/metaworld` records one scripted-expert episode
//! that `zima dataset inspect` and `zima stats` read, then drives `zima serve` (the
//! `sawyer_metaworld` tiny pipeline with random weights) through `openpi-client` for one short
//! episode and checks the harness's final JSON line.
//!
//! Needs `ZIMA_METAWORLD_PYTHON` pointing at a Python with `tests/metaworld/requirements.txt`
//! installed and a headless GL (EGL) — `.ci/run` makes one. Without it the test fails in CI
//! (`CI` set) and is skipped with a message elsewhere.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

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

/// One reach-v3 episode of `max_steps` by the harness's eval against `zima serve --config
/// config` (a new chunk every 8 steps): the harness's final JSON line.
fn served_episode(py: &str, config: &str, max_steps: u32) -> serde_json::Value {
    let (mut child, port) = common::serve(config, &[]);
    let steps = max_steps.to_string();
    let result = std::panic::catch_unwind(|| {
        harness(
            py,
            &[
                "eval",
                "--port",
                &port,
                "--tasks",
                "reach-v3",
                "--episodes",
                "1",
                "--max-steps",
                &steps,
                "--replan",
                "8",
            ],
        )
    });
    let _ = child.kill();
    let _ = child.wait();
    result.unwrap_or_else(|e| std::panic::resume_unwind(e))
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
    let r = served_episode(&py, &config, 20);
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

/// The tiny pipeline sections of a test stage or policy: `robot`'s embodiment, the tiny causal
/// VAE and byte text encoder, the tiny Slow (from `slow`, else fresh).
fn tiny(robot: &str, slow: Option<&Path>) -> String {
    let ck =
        slow.map(|p| format!("checkpoint = \"{}\"\n", p.display())).unwrap_or_else(|| "preset = \"tiny\"\n".into());
    format!(
        "[pipeline]\nname = \"two-robots\"\n\n[embodiment]\ncomponent = \"{robot}\"\n\n[tokenizer]\ncomponent = \"causal-vae\"\npreset = \"tiny\"\nhidden = 32\n\n[text_encoder]\ncomponent = \"byte-text\"\npreset = \"tiny\"\n\n[world_model]\ncomponent = \"slow-dit\"\n{ck}threads = 1\n"
    )
}

fn list(files: &[PathBuf]) -> String {
    files.iter().map(|f| format!("\"{}\"", f.display())).collect::<Vec<_>>().join(", ")
}

/// Two robots in one world model: stage II over the Sawyer's recording and the tabletop
/// Franka's, each placed in the slots by its own embodiment and normalised by its own
/// statistics; killed after its first checkpoint and resumed it gives the uninterrupted run's
/// losses; stage III post-trains each robot from its checkpoint, and each robot's own pipeline
/// config serves the result (the Sawyer through `zima serve` and the harness, the Franka on
/// the tabletop simulator through `zima run`).
#[test]
fn a_world_model_trained_on_two_robots_post_trains_and_serves_each() {
    let Some(py) = python() else { return };
    let dir = Scratch(std::env::temp_dir().join(format!("zima-two-robots-{}", std::process::id())));
    let d = &dir.0;
    let gen =
        harness(&py, &["gen", "--tasks", "reach-v3", "--episodes", "1", "--out", &d.join("mw").display().to_string()]);
    assert_eq!(gen["tasks"]["reach-v3"]["episodes"], 1, "{gen}");
    let sawyer = vec![d.join("mw/reach-v3.mcap")];
    let franka = common::sim_data(d);
    // each robot's normaliser, through its own embodiment
    for (robot, files, out) in [("sawyer_metaworld", &sawyer, "sawyer.json"), ("franka_droid", &franka, "franka.json")]
    {
        let cfg = d.join(format!("stats_{robot}.toml"));
        std::fs::write(&cfg, tiny(robot, None)).expect("write");
        let mut args = vec!["stats".to_string(), "--config".into(), cfg.display().to_string(), "--horizon".into()];
        args.extend(["17".into(), "--out".into(), d.join(out).display().to_string()]);
        args.extend(files.iter().map(|f| f.display().to_string()));
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let (ok, _, err) = common::zima(&args);
        assert!(ok, "zima stats ({robot}): {err}");
    }
    let stage = |name: &str, robot: &str, slow: Option<&Path>, stage: &str, steps: u64, data: &str| {
        let p = d.join(format!("{name}.toml"));
        let stats = if robot == "sawyer_metaworld" { "sawyer.json" } else { "franka.json" };
        let text = format!(
            "{}\n[train]\nstage = \"{stage}\"\nsteps = {steps}\ncheckpoint_every = 2\nbatch = 2\nthreads = 1\nlog_every = 1\nseed = 3\nout = \"{name}\"\nstats = \"{stats}\"\ndata = [{data}]\nclip = {{ chunks = 2, frames_per_chunk = 8, horizon = 8, view = [16, 16] }}\n",
            tiny(robot, slow)
        );
        std::fs::write(&p, text).expect("write config");
        p
    };
    let train = |cfg: &Path| {
        let (ok, out, err) = common::zima(&["train", "--config", cfg.to_str().expect("utf8"), "--quiet"]);
        assert!(ok, "zima train {}: {err}", cfg.display());
        out
    };
    let both = format!(
        "{{ files = [{}] }}, {{ files = [{}], embodiment = \"franka_droid\", stats = \"franka.json\" }}",
        list(&sawyer),
        list(&franka)
    );
    // stage II on both robots, uninterrupted and killed after its first checkpoint
    let whole = stage("mixed", "sawyer_metaworld", None, "video_action", 6, &both);
    train(&whole);
    let want = common::losses(&d.join("mixed"));
    assert_eq!(want.len(), 6);
    assert!(want.iter().all(|(_, l)| l.is_finite()), "{want:?}");
    let killed = stage("mixed_killed", "sawyer_metaworld", None, "video_action", 6, &both);
    common::kill_at_first_checkpoint(&killed, &d.join("mixed_killed"));
    train(&killed);
    assert_eq!(common::losses(&d.join("mixed_killed")), want, "the resumed two-robot run's losses differ");

    // a second robot without its statistics, or with another robot's, is refused by name
    let unnormalised =
        format!("{{ files = [{}] }}, {{ files = [{}], embodiment = \"franka_droid\" }}", list(&sawyer), list(&franka));
    let (ok, _, err) = common::zima(&[
        "train",
        "--config",
        stage("bad1", "sawyer_metaworld", None, "video_action", 1, &unnormalised).to_str().expect("utf8"),
    ]);
    assert!(!ok && err.contains("data[1]") && err.contains("stats"), "{err}");
    let own = format!("{{ files = [{}], embodiment = \"sawyer_metaworld\", stats = \"sawyer.json\" }}", list(&sawyer));
    let (ok, _, err) = common::zima(&[
        "train",
        "--config",
        stage("bad0", "sawyer_metaworld", None, "video_action", 1, &own).to_str().expect("utf8"),
    ]);
    assert!(!ok && err.contains("data[0]") && err.contains("own robot"), "{err}");
    let wrong = both.replace("franka.json", "sawyer.json");
    let (ok, _, err) = common::zima(&[
        "train",
        "--config",
        stage("bad2", "sawyer_metaworld", None, "video_action", 1, &wrong).to_str().expect("utf8"),
    ]);
    assert!(!ok && err.contains("sawyer_metaworld") && err.contains("franka_droid"), "{err}");

    // stage III per robot from the two-robot checkpoint
    let shared = d.join("mixed/slow.safetensors");
    train(&stage(
        "post_sawyer",
        "sawyer_metaworld",
        Some(&shared),
        "post",
        2,
        &format!("{{ files = [{}] }}", list(&sawyer)),
    ));
    train(&stage(
        "post_franka",
        "franka_droid",
        Some(&shared),
        "post",
        2,
        &format!("{{ files = [{}] }}", list(&franka)),
    ));

    // each robot's policy through its own pipeline config
    let policy = |robot: &str, run: &str, stats: &str| {
        let p = d.join(format!("policy_{robot}.toml"));
        let text = format!(
            "{}\n[action_head]\ncomponent = \"fast-dit\"\npreset = \"tiny\"\ninit = \"from_slow\"\nthreads = 1\n\n[scheduler]\ncomponent = \"unipc\"\nshift = 5.0\n\n[policy]\nview_size = [16, 16]\nstats = \"{stats}\"\nslow_steps = 2\nfast_steps = 2\n",
            tiny(robot, Some(&d.join(run).join("slow.safetensors")))
        );
        std::fs::write(&p, text).expect("write policy");
        p.display().to_string()
    };
    let r = served_episode(&py, &policy("sawyer_metaworld", "post_sawyer", "sawyer.json"), 16);
    assert_eq!(r["tasks"]["reach-v3"]["attempts"], 1, "{r}");
    assert_eq!(r["server"]["embodiment"], "sawyer_metaworld", "{r}");
    let franka_policy = policy("franka_droid", "post_franka", "franka.json");
    let (ok, out, err) = common::zima(&["run", "--config", &franka_policy, "--robot", "sim", "--seconds", "4"]);
    assert!(ok, "zima run (franka_droid): {err}");
    let run: serde_json::Value = serde_json::from_str(out.trim().lines().last().unwrap_or_default()).expect("json");
    assert!(run["steps"].as_u64().is_some_and(|s| s > 0), "{run}");
}
