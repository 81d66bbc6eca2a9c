//! `zima train` end to end on simulator data: the Slow stages, the Fast stage and DMD run from
//! configs; a run killed with SIGKILL and resumed reproduces the uninterrupted run's losses.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

fn zima(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_zima")).args(args).output().expect("run zima");
    (out.status.success(), String::from_utf8_lossy(&out.stdout).into_owned(), String::from_utf8_lossy(&out.stderr).into_owned())
}

fn data(dir: &Path) -> Vec<PathBuf> {
    let tasks: Vec<_> = zima_sim_tabletop::tasks::seen().into_iter().filter(|t| t.name.starts_with("reach/") || t.name.starts_with("pick_place/")).take(2).collect();
    let report = zima_runtime::datagen::generate(&tasks, 0..2, &dir.join("data"), zima_sim_tabletop::SimConfig::default()).expect("datagen");
    report.files
}

const MODELS: &str = r#"
[pipeline]
name = "train-test"

[embodiment]
component = "franka_droid"

[tokenizer]
component = "causal-vae"
preset = "tiny"
hidden = 32

[text_encoder]
component = "byte-text"
preset = "tiny"
"#;

fn config(dir: &Path, name: &str, files: &[PathBuf], stage: &str, steps: u64, extra: &str) -> PathBuf {
    let list = files.iter().map(|f| format!("\"{}\"", f.display())).collect::<Vec<_>>().join(", ");
    let text = format!(
        "{MODELS}\n{extra}\n[train]\nstage = \"{stage}\"\nsteps = {steps}\nbatch = 2\ncheckpoint_every = 3\nlog_every = 1\nout = \"{name}\"\nthreads = 1\nseed = 4\ndata = [{{ files = [{list}] }}]\nclip = {{ chunks = 2, frames_per_chunk = 8, horizon = 8, view = [16, 16] }}\n"
    );
    let p = dir.join(format!("{name}.toml"));
    std::fs::write(&p, text).expect("write config");
    p
}

fn losses(run: &Path) -> Vec<(u64, f64)> {
    zima_train::run::read_metrics(run.join("metrics.jsonl"))
        .expect("metrics")
        .iter()
        .map(|r| (r["step"].as_u64().expect("step"), r["loss"].as_f64().expect("loss")))
        .collect()
}

const SLOW: &str = "[world_model]\ncomponent = \"slow-dit\"\npreset = \"tiny\"\nthreads = 1\n";

#[test]
fn stages_run_and_a_killed_run_resumes_exactly() {
    let dir = std::env::temp_dir().join(format!("zima-train-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let files = data(&dir);

    // uninterrupted Slow post-training run
    let a = config(&dir, "run_a", &files, "post", 9, SLOW);
    let (ok, out, err) = zima(&["train", "--config", a.to_str().expect("utf8"), "--quiet"]);
    assert!(ok, "{err}");
    let summary: serde_json::Value = serde_json::from_str(out.trim().lines().last().expect("line")).expect("json");
    assert_eq!(summary["stage"], "post");
    assert_eq!(summary["steps"], 9);
    assert!(summary["first_loss"].as_f64().expect("loss").is_finite());
    assert!(summary["samples_per_s"].as_f64().expect("rate") > 0.0);
    assert!(dir.join("run_a/slow.safetensors").exists() && dir.join("run_a/loss.png").exists());
    let want = losses(&dir.join("run_a"));
    assert_eq!(want.len(), 9);

    // the same run, killed after its first checkpoint, then resumed
    let b = config(&dir, "run_b", &files, "post", 9, SLOW);
    let mut child = Command::new(env!("CARGO_BIN_EXE_zima"))
        .args(["train", "--config", b.to_str().expect("utf8"), "--quiet"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("spawn");
    let ckdir = dir.join("run_b/checkpoints");
    let t0 = Instant::now();
    loop {
        let any = std::fs::read_dir(&ckdir).map(|d| d.filter_map(|e| e.ok()).any(|e| e.file_name().to_string_lossy().ends_with(".safetensors"))).unwrap_or(false);
        if any || t0.elapsed() > Duration::from_secs(120) {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().expect("SIGKILL");
    let _ = child.wait();
    let (ok, out, err) = zima(&["train", "--config", b.to_str().expect("utf8"), "--quiet"]);
    assert!(ok, "{err}");
    let summary: serde_json::Value = serde_json::from_str(out.trim().lines().last().expect("line")).expect("json");
    let resumed = summary["resumed_from"].as_u64().expect("resumed");
    assert!(resumed > 0 && resumed < 9, "the kill should land mid-run (resumed from {resumed})");
    assert_eq!(losses(&dir.join("run_b")), want, "resumed losses differ from the uninterrupted run");

    // Fast on the trained Slow, then DMD of the Fast head, from the run's models
    let slow_ck = dir.join("run_a/slow.safetensors");
    let fast_models = format!(
        "[world_model]\ncomponent = \"slow-dit\"\ncheckpoint = \"{0}\"\nthreads = 1\n\n[action_head]\ncomponent = \"fast-dit\"\nslow_checkpoint = \"{0}\"\nthreads = 1\n",
        slow_ck.display()
    );
    let f = config(&dir, "run_fast", &files, "fast", 4, &fast_models);
    let (ok, out, err) = zima(&["train", "--config", f.to_str().expect("utf8"), "--quiet"]);
    assert!(ok, "{err}");
    assert!(out.contains("\"stage\":\"fast\""), "{out}");
    let fast_ck = dir.join("run_fast/fast.safetensors");
    assert!(fast_ck.exists());
    let dmd_models = format!(
        "[world_model]\ncomponent = \"slow-dit\"\ncheckpoint = \"{}\"\nthreads = 1\n\n[action_head]\ncomponent = \"fast-dit\"\ncheckpoint = \"{}\"\nthreads = 1\n",
        slow_ck.display(),
        fast_ck.display()
    );
    let d = config(&dir, "run_dmd", &files, "distill_fast", 2, &dmd_models);
    let (ok, out, err) = zima(&["train", "--config", d.to_str().expect("utf8"), "--quiet"]);
    assert!(ok, "{err}");
    assert!(out.contains("\"stage\":\"distill_fast\""), "{out}");

    // a config error names the key
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, format!("{MODELS}\n{SLOW}\n[train]\nstage = \"warp\"\nsteps = 1\nout = \"x\"\n")).expect("write");
    let (ok, _, err) = zima(&["train", "--config", bad.to_str().expect("utf8")]);
    assert!(!ok && err.contains("train.stage"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}
