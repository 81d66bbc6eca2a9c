//! `zima train` end to end on simulator data: the Slow stages, the Fast stage and DMD run from
//! configs; a run killed with SIGKILL and resumed reproduces the uninterrupted run's losses.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::{losses, sim_data as data, zima, MODELS, SLOW};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

fn config(dir: &Path, name: &str, files: &[PathBuf], stage: &str, steps: u64, extra: &str) -> PathBuf {
    common::stage_config(
        dir,
        name,
        extra,
        &format!("stage = \"{stage}\"\nsteps = {steps}\ncheckpoint_every = 3\nseed = 4"),
        files,
    )
}

/// The Fast stage of a tiny randomly initialised head, `train` its `[train]` keys.
const TINY_HEAD: &str = "[action_head]\ncomponent = \"fast-dit\"\npreset = \"tiny\"\ninit = \"random\"\nthreads = 1\n";

/// A fresh temporary folder `zima-train-<tag>-<pid>` with simulator data in it.
fn workdir(tag: &str) -> (PathBuf, Vec<PathBuf>) {
    let dir = std::env::temp_dir().join(format!("zima-train-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let files = data(&dir);
    (dir, files)
}

/// `zima train --quiet` on `config` in the background, its output discarded.
fn spawn_train(config: &Path) -> std::process::Child {
    Command::new(env!("CARGO_BIN_EXE_zima"))
        .args(["train", "--config", config.to_str().expect("utf8"), "--quiet"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("spawn")
}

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
    common::kill_at_first_checkpoint(&b, &dir.join("run_b"));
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
    std::fs::write(&bad, format!("{MODELS}\n{SLOW}\n[train]\nstage = \"warp\"\nsteps = 1\nout = \"x\"\n"))
        .expect("write");
    let (ok, _, err) = zima(&["train", "--config", bad.to_str().expect("utf8")]);
    assert!(!ok && err.contains("train.stage"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_weight_average_is_the_model_a_stage_writes_and_resumes_with_the_run() {
    let (dir, files) = workdir("ema");
    let cfg = |name: &str, steps: u64, ema: &str| {
        common::stage_config(
            &dir,
            name,
            TINY_HEAD,
            &format!("stage = \"fast\"\nsteps = {steps}\ncheckpoint_every = 3\nseed = 4\n{ema}"),
            &files,
        )
    };
    let train = |p: &Path| {
        let (ok, _, err) = zima(&["train", "--config", p.to_str().expect("utf8"), "--quiet"]);
        assert!(ok, "{err}");
    };
    train(&cfg("ema_a", 6, "ema = 0.9"));
    // the same run in two: 3 steps, then resumed to 6
    train(&cfg("ema_b", 3, "ema = 0.9"));
    train(&cfg("ema_b", 6, "ema = 0.9"));
    train(&cfg("plain", 6, ""));
    let model = |run: &str| -> std::collections::BTreeMap<String, Vec<f32>> {
        let f = zima_models::engine::io::load_safetensors(dir.join(run).join("fast.safetensors")).expect("model");
        f.tensors.iter().map(|(n, t)| (n.clone(), t.to_vec())).collect()
    };
    assert!(model("ema_a") == model("ema_b"), "the resumed average differs from the uninterrupted one");
    assert!(model("ema_a") != model("plain"), "the average is the written model, not the last weights");
    // the last checkpoint keeps the live weights (its `fast` group: the run without an average
    // writes exactly those) beside the average (its `ema` group: the written model)
    let ck = zima_train::run::RunDir::create_or_open(dir.join("ema_a")).expect("run").load_latest().expect("ck");
    let ck = ck.expect("a checkpoint");
    let written = zima_models::engine::io::load_safetensors(dir.join("ema_a/fast.safetensors")).expect("load");
    let plain = zima_models::engine::io::load_safetensors(dir.join("plain/fast.safetensors")).expect("load");
    let group = |g: &str| -> std::collections::BTreeMap<String, Vec<f32>> {
        ck.group(g).expect("group").iter().map(|(n, t)| (n.clone(), t.to_vec())).collect()
    };
    let (avg, live) = (group("ema"), group("fast"));
    let mut differ = 0;
    for (name, t) in &written.tensors {
        let want = avg.get(name).unwrap_or_else(|| panic!("{name} is not in the checkpoint's average"));
        assert_eq!(&t.to_vec(), want, "{name}");
        assert_eq!(plain.tensors[name].to_vec(), live[name], "{name}: the live weights of both runs agree");
        differ += usize::from(live[name] != *want);
    }
    assert!(differ > 0, "every averaged tensor equals its live weights");
    std::fs::remove_dir_all(&dir).ok();
}

/// SIGKILL at random moments of a short stage (start-up, steps, checkpoint writes), resuming
/// after each: the finished run has the uninterrupted run's losses, step for step.
/// `ZIMA_KILL_POINTS` sets the number of kills (default 20).
#[test]
fn a_stage_killed_at_random_moments_resumes_to_the_uninterrupted_losses() {
    let (dir, files) = workdir("kills");
    let cfg = |name: &str| {
        common::stage_config(
            &dir,
            name,
            TINY_HEAD,
            "stage = \"fast\"\nsteps = 300\ncheckpoint_every = 7\nseed = 7",
            &files,
        )
    };
    let (a, b) = (cfg("whole"), cfg("killed"));
    let t0 = Instant::now();
    let (ok, _, err) = zima(&["train", "--config", a.to_str().expect("utf8"), "--quiet"]);
    assert!(ok, "{err}");
    let total = t0.elapsed();
    let want = losses(&dir.join("whole"));
    assert_eq!(want.len(), 300);
    let points: usize = std::env::var("ZIMA_KILL_POINTS").ok().and_then(|v| v.parse().ok()).unwrap_or(20);
    let mut seed = 0x9e37_79b9_7f4a_7c15u64 ^ u64::from(std::process::id());
    let (mut kills, mut mid_run, mut finished) = (0, 0, false);
    let ckdir = dir.join("killed/checkpoints");
    let checkpoints = || std::fs::read_dir(&ckdir).map(|d| d.count()).unwrap_or(0);
    for _ in 0..points {
        seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        // spread so that the kills, together, cover about one uninterrupted run
        let at = total.mul_f64(2.0 / points as f64 * (seed >> 11) as f64 / (1u64 << 53) as f64);
        let mut child = spawn_train(&b);
        std::thread::sleep(at);
        if child.try_wait().expect("wait").is_some() {
            finished = true;
            break;
        }
        let before = checkpoints();
        child.kill().expect("SIGKILL");
        let _ = child.wait();
        kills += 1;
        mid_run += usize::from(before > 0);
    }
    let (ok, _, err) = zima(&["train", "--config", b.to_str().expect("utf8"), "--quiet"]);
    assert!(ok, "resuming after {kills} kills: {err}");
    assert!(finished || mid_run > 0, "no kill landed after a checkpoint ({kills} kills)");
    eprintln!("{kills} kills, {mid_run} after a checkpoint, finished early: {finished}");
    assert_eq!(losses(&dir.join("killed")), want, "after {kills} kills the losses differ from the uninterrupted run");
    std::fs::remove_dir_all(&dir).ok();
}

/// Whether this process may make a mount namespace and mount a tmpfs in it (root in CI).
fn can_mount_tmpfs() -> bool {
    Command::new("unshare")
        .args(["-m", "--propagation", "private", "sh", "-c", "mount -t tmpfs -o size=1m tmpfs /mnt && umount /mnt"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

/// The checkpoint files of a run folder: name → bytes.
fn checkpoint_files(run: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    std::fs::read_dir(run.join("checkpoints"))
        .expect("checkpoints")
        .flatten()
        .map(|e| (e.file_name().to_string_lossy().into_owned(), std::fs::read(e.path()).expect("read")))
        .collect()
}

/// A full disk: the run folder of a stage that has a checkpoint is put on a tmpfs (in a mount
/// namespace of its own) filled to 16 KB of free space, and the stage resumed there. It ends
/// with a non-zero exit and an error naming the write and the full device; the checkpoint it
/// resumed from is byte for byte intact, no temporary file is left beside it, and resumed on a
/// good disk the stage ends with the uninterrupted run's losses.
#[test]
fn a_full_disk_ends_the_stage_with_a_clear_error_and_keeps_the_checkpoint() {
    if !can_mount_tmpfs() {
        assert!(std::env::var_os("CI").is_none(), "CI must be able to mount a tmpfs in a mount namespace");
        eprintln!("skipped: no mount namespace with tmpfs here (needs root)");
        return;
    }
    let (dir, files) = workdir("diskfull");
    let cfg = |name: &str, steps: u64| {
        common::stage_config(
            &dir,
            name,
            TINY_HEAD,
            &format!("stage = \"fast\"\nsteps = {steps}\ncheckpoint_every = 3\nseed = 5"),
            &files,
        )
    };
    let train = |p: &Path| zima(&["train", "--config", p.to_str().expect("utf8"), "--quiet"]);
    let whole = cfg("whole", 40);
    let (ok, _, err) = train(&whole);
    assert!(ok, "{err}");
    // the run to resume: 6 steps, checkpoints at 3 and 6
    let (ok, _, err) = train(&cfg("full", 6));
    assert!(ok, "{err}");
    let run = dir.join("full");
    let before = checkpoint_files(&run);
    assert!(before.keys().any(|k| k.contains("step_")), "no checkpoint written: {:?}", before.keys());
    let longer = cfg("full", 40);
    let out = dir.join("namespace");
    std::fs::create_dir_all(out.join("after")).expect("dir");
    let script = r#"set -e
D="$1"; CFG="$2"; OUT="$3"; ZIMA="$4"
cp -a "$D" "$OUT/before"
mount -t tmpfs -o size=64m tmpfs "$D"
cp -a "$OUT/before/." "$D/"
dd if=/dev/zero of="$D/filler" bs=65536 2>/dev/null || true
truncate -s -16K "$D/filler"
set +e
"$ZIMA" train --config "$CFG" --quiet 2> "$OUT/stderr"
echo $? > "$OUT/rc"
rm -f "$D/filler"
cp -a "$D/." "$OUT/after/"
umount "$D"
"#;
    let status = Command::new("unshare")
        .args(["-m", "--propagation", "private", "sh", "-c", script, "sh"])
        .args([run.as_os_str(), longer.as_os_str(), out.as_os_str()])
        .arg(env!("CARGO_BIN_EXE_zima"))
        .status()
        .expect("unshare");
    assert!(status.success(), "the namespace script failed: {status}");
    let rc: i32 = std::fs::read_to_string(out.join("rc")).expect("rc").trim().parse().expect("rc number");
    let stderr = std::fs::read_to_string(out.join("stderr")).expect("stderr");
    assert_ne!(rc, 0, "the stage succeeded on a full disk: {stderr}");
    assert!(stderr.contains("No space left on device"), "the error does not name the full disk: {stderr}");
    assert!(stderr.contains(run.to_str().expect("utf8")), "the error does not name the run folder: {stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    let after = checkpoint_files(&out.join("after"));
    for (name, bytes) in &before {
        assert_eq!(after.get(name), Some(bytes), "{name} changed on the full disk");
    }
    let left: Vec<&String> = after.keys().filter(|k| k.contains(".tmp-")).collect();
    assert!(left.is_empty(), "temporary files left: {left:?}");
    // the run folder as the full disk left it, resumed on a good disk
    std::fs::remove_dir_all(&run).expect("rm");
    std::fs::rename(out.join("after"), &run).expect("mv");
    let (ok, _, err) = train(&longer);
    assert!(ok, "resuming after the full disk: {err}");
    assert_eq!(losses(&run), losses(&dir.join("whole")), "the resumed run's losses differ from the uninterrupted run");
    eprintln!("full disk: exit {rc}, {}", stderr.lines().last().unwrap_or(""));
    std::fs::remove_dir_all(&dir).ok();
}
