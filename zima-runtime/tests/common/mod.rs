//! Shared by the `zima train` integration tests: the binary, simulator data and the tiny
//! pipeline sections their stage configs start from.
#![allow(dead_code, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::Command;

/// Runs the `zima` binary: (success, stdout, stderr).
pub fn zima(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_zima")).args(args).output().expect("run zima");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Scripted-expert episodes of two seen tasks (reach, pick & place) × 2 seeds under `dir/data`.
pub fn sim_data(dir: &Path) -> Vec<PathBuf> {
    let tasks: Vec<_> = zima_sim_tabletop::tasks::seen()
        .into_iter()
        .filter(|t| t.name.starts_with("reach/") || t.name.starts_with("pick_place/"))
        .take(2)
        .collect();
    let report =
        zima_runtime::datagen::generate(&tasks, 0..2, &dir.join("data"), zima_sim_tabletop::SimConfig::default())
            .expect("datagen");
    report.files
}

/// The Franka, the tiny causal VAE and the byte text encoder.
pub const MODELS: &str = r#"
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

/// A fresh tiny Slow DiT.
pub const SLOW: &str = "[world_model]\ncomponent = \"slow-dit\"\npreset = \"tiny\"\nthreads = 1\n";

/// Writes `dir/<name>.toml`: [`MODELS`], `models` (the model sections), then `[train]` with
/// `out = name`, the `train` lines and those every test stage shares (batch 2, one thread, a
/// row per step, the K = 2 clip of 16×16 views with 8 actions over `files`).
pub fn stage_config(dir: &Path, name: &str, models: &str, train: &str, files: &[PathBuf]) -> PathBuf {
    let list = files.iter().map(|f| format!("\"{}\"", f.display())).collect::<Vec<_>>().join(", ");
    let text = format!(
        "{MODELS}\n{models}\n[train]\nout = \"{name}\"\n{train}\nbatch = 2\nthreads = 1\nlog_every = 1\ndata = [{{ files = [{list}] }}]\nclip = {{ chunks = 2, frames_per_chunk = 8, horizon = 8, view = [16, 16] }}\n"
    );
    let p = dir.join(format!("{name}.toml"));
    std::fs::write(&p, text).expect("write config");
    p
}

/// The metric rows of a run folder.
pub fn rows(run: &Path) -> Vec<serde_json::Value> {
    zima_train::run::read_metrics(run.join("metrics.jsonl")).expect("metrics")
}

/// `zima train --quiet --config config` started in the background and killed with SIGKILL as
/// soon as its run folder `run` holds a checkpoint (or after two minutes).
pub fn kill_at_first_checkpoint(config: &Path, run: &Path) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_zima"))
        .args(["train", "--config", config.to_str().expect("utf8"), "--quiet"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("spawn");
    let ckdir = run.join("checkpoints");
    let t0 = std::time::Instant::now();
    loop {
        let any = std::fs::read_dir(&ckdir)
            .map(|d| d.filter_map(|e| e.ok()).any(|e| e.file_name().to_string_lossy().ends_with(".safetensors")))
            .unwrap_or(false);
        if any || t0.elapsed() > std::time::Duration::from_secs(120) {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    child.kill().expect("SIGKILL");
    let _ = child.wait();
}

/// The (step, loss) rows of a run folder.
pub fn losses(run: &Path) -> Vec<(u64, f64)> {
    rows(run).iter().map(|r| (r["step"].as_u64().expect("step"), r["loss"].as_f64().expect("loss"))).collect()
}

/// `zima serve --config config --port 0 extra…` started, and the port it prints (it panics with
/// the server's stderr when none comes).
pub fn serve(config: &str, extra: &[&str]) -> (std::process::Child, String) {
    use std::io::{BufRead, Read};
    let mut child = Command::new(env!("CARGO_BIN_EXE_zima"))
        .args(["serve", "--config", config, "--port", "0"])
        .args(extra)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("start zima serve");
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().expect("stdout")).read_line(&mut line).expect("read");
    let port = line.trim().rsplit(':').next().unwrap_or("").to_string();
    if port.parse::<u16>().is_err() {
        let _ = child.kill();
        let mut err = String::new();
        if let Some(mut e) = child.stderr.take() {
            let _ = e.read_to_string(&mut err);
        }
        panic!("zima serve did not start: {line} {err}");
    }
    (child, port)
}
