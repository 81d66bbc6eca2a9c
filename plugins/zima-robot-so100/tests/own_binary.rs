//! The crate's own binary (`examples/zima-so100.rs`, built by `cargo test` with the tests):
//! the runtime's command line with this crate's plugin, outside the default binary's list.

use std::path::PathBuf;
use std::process::Command;

/// `target/<profile>/examples/zima-so100`, next to this test's own executable.
fn binary() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable");
    let profile = exe.parent().and_then(|deps| deps.parent()).expect("target/<profile>");
    let bin = profile.join("examples").join(format!("zima-so100{}", std::env::consts::EXE_SUFFIX));
    assert!(bin.exists(), "{} was not built (cargo test builds the crate's examples)", bin.display());
    bin
}

fn run(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(binary()).args(args).output().expect("run zima-so100");
    (out.status.success(), String::from_utf8_lossy(&out.stdout).into(), String::from_utf8_lossy(&out.stderr).into())
}

#[test]
fn its_own_binary_lists_the_plugin_and_checks_its_pipeline() {
    let (ok, out, err) = run(&["plugins"]);
    assert!(ok, "{err}");
    let report: serde_json::Value = serde_json::from_str(&out).expect("plugins json");
    let text = report.to_string();
    assert!(text.contains("zima-robot-so100") && text.contains("so100"), "{report:#}");
    // the default binary's other robot crate is not in this one
    assert!(!text.contains("sawyer_metaworld"), "{report:#}");
    let cfg = format!("{}/configs/so100_pipeline.toml", env!("CARGO_MANIFEST_DIR"));
    let (ok, out, err) = run(&["check", "--config", &cfg]);
    assert!(ok, "{err}");
    assert!(out.contains("\"embodiment\": \"so100\""), "{out}");
    // a robot it does not link is a clear error, not a crash
    let bad = std::env::temp_dir().join(format!("zima-so100-sawyer-{}.toml", std::process::id()));
    std::fs::write(&bad, "[embodiment]\ncomponent = \"sawyer_metaworld\"\n").expect("write");
    let (ok, _, err) = run(&["check", "--config", bad.to_str().expect("utf8")]);
    assert!(!ok && err.starts_with("zima: error:") && err.contains("sawyer_metaworld"), "{err}");
    std::fs::remove_file(&bad).ok();
}
