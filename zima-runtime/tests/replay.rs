//! `zima run --record` then `zima replay`: a recorded closed-loop run of the tiny Slow/Fast
//! pipeline re-runs exactly (every Slow rollout and Fast chunk from its recorded observation,
//! prefix and noise seed, then the safety projection), a different model does not, and a
//! non-recording is a clear error.

use std::path::{Path, PathBuf};
use std::process::Command;

fn zima(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_zima")).args(args).output().expect("run zima");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn root(p: &str) -> String {
    format!("{}/../{p}", env!("CARGO_MANIFEST_DIR"))
}

fn last_json(out: &str) -> serde_json::Value {
    serde_json::from_str(out.lines().last().expect("a line")).expect("json line")
}

fn record(dir: &Path, name: &str, extra: &[&str]) -> PathBuf {
    let file = dir.join(name);
    let cfg = root("configs/tiny_models.toml");
    let mut args = vec!["run", "--config", &cfg, "--seconds", "3", "--record", file.to_str().expect("utf8")];
    args.extend_from_slice(extra);
    let (ok, out, err) = zima(&args);
    assert!(ok, "{err}");
    let run = last_json(&out);
    assert!(run["steps"].as_u64().expect("steps") > 10, "{out}");
    file
}

#[test]
fn recorded_runs_replay_exactly_and_other_models_do_not() {
    let dir = std::env::temp_dir().join(format!("zima-replay-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let cfg = root("configs/tiny_models.toml");

    let dual = record(&dir, "dual.mcap", &[]);
    let (ok, out, err) = zima(&["replay", dual.to_str().expect("utf8"), "--config", &cfg]);
    assert!(ok, "{out}\n{err}");
    let r = last_json(&out);
    assert_eq!(r["matched"], true, "{r}");
    assert_eq!(r["branch"], "pipeline");
    assert!(r["rollouts"].as_u64().expect("rollouts") >= 1, "{r}");
    assert!(r["compared"].as_u64().expect("compared") >= 10, "{r}");
    assert_eq!(r["compared"], r["chunks"], "{r}");
    assert_eq!(r["max_raw_diff"].as_f64(), Some(0.0), "{r}");

    // The same recording against a differently initialised model: the actions differ, and the
    // command says so (non-zero exit, mismatches named).
    let other = dir.join("other.toml");
    let text = std::fs::read_to_string(&cfg).expect("config").replace(
        "component = \"slow-dit\"\npreset = \"tiny\"",
        "component = \"slow-dit\"\npreset = \"tiny\"\nseed = 7",
    );
    assert!(text.contains("seed = 7"));
    std::fs::write(&other, text).expect("write");
    let (ok, out, err) = zima(&["replay", dual.to_str().expect("utf8"), "--config", other.to_str().expect("utf8")]);
    assert!(!ok, "{out}");
    let r = last_json(&out);
    assert_eq!(r["matched"], false);
    assert!(!r["mismatches"].as_array().expect("list").is_empty());
    assert!(r["max_raw_diff"].as_f64().expect("diff") > 1e-6, "{r}");
    assert!(err.contains("do not match"), "{err}");

    // The Slow-only baseline replays too (no guidance, Slow's own actions).
    let slow = record(&dir, "slow.mcap", &["--slow-only"]);
    let (ok, out, err) = zima(&["replay", slow.to_str().expect("utf8"), "--config", &cfg]);
    assert!(ok, "{out}\n{err}");
    let r = last_json(&out);
    assert_eq!(
        (r["branch"].as_str(), r["matched"].as_bool(), r["rollouts"].as_u64()),
        (Some("slow_only"), Some(true), Some(0)),
        "{r}"
    );

    // Not a recording: one line naming the file.
    let junk = dir.join("junk.mcap");
    std::fs::write(&junk, b"not an mcap file at all").expect("write");
    let (ok, _, err) = zima(&["replay", junk.to_str().expect("utf8"), "--config", &cfg]);
    assert!(!ok && err.contains("junk.mcap") && err.trim().lines().count() == 1, "{err}");
    std::fs::remove_dir_all(&dir).ok();
}
