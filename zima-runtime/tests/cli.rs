//! The `zima` binary's machine-readable outputs and its one-line errors.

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

#[test]
fn embodiment_fk_matches_the_reference_and_errors_are_one_line() {
    let reference: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(root("zima-embodiments/tests/fixtures/panda/fk_reference.json")).expect("fixture"),
    )
    .expect("json");
    let sample = &reference["samples"][3];
    let dir = std::env::temp_dir().join(format!("zima-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let joints = dir.join("joints.json");
    std::fs::write(&joints, sample["joint_positions"].to_string()).expect("write");
    let (ok, out, err) = zima(&[
        "embodiment",
        "fk",
        &root("zima-embodiments/robots/panda.urdf"),
        "--joints",
        joints.to_str().expect("utf8"),
    ]);
    assert!(ok, "{err}");
    let got: serde_json::Value = serde_json::from_str(&out).expect("fk json");
    let links = sample["link_poses"].as_object().expect("links");
    for (name, pose) in links {
        let p = &got["links"][name]["position"];
        for a in 0..3 {
            let (x, y) = (p[a].as_f64().expect("num"), pose["position"][a].as_f64().expect("num"));
            assert!((x - y).abs() < 1e-5, "{name}[{a}]: {x} vs {y}");
        }
        assert_eq!(got["links"][name]["quaternion_xyzw"].as_array().map(|q| q.len()), Some(4));
    }
    std::fs::write(&joints, "{\"panda_joint1\": \"x\"}").expect("write");
    let (ok, _, err) = zima(&[
        "embodiment",
        "fk",
        &root("zima-embodiments/robots/panda.urdf"),
        "--joints",
        joints.to_str().expect("utf8"),
    ]);
    assert!(!ok && err.trim().lines().count() == 1 && err.starts_with("zima: error:"), "{err}");
    let (ok, _, err) = zima(&["embodiment", "inspect", "/nonexistent.urdf"]);
    assert!(!ok && err.trim().lines().count() == 1 && err.contains("/nonexistent.urdf"), "{err}");
    let (ok, out, _) = zima(&["embodiment", "inspect", &root("zima-embodiments/robots/panda.urdf")]);
    assert!(ok);
    let inspect: serde_json::Value = serde_json::from_str(&out).expect("inspect json");
    assert_eq!(inspect["active_coordinates"], 17);
    assert_eq!(inspect["mask"].as_array().map(|m| m.len()), Some(17));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn check_reports_components_and_config_errors() {
    let (ok, out, err) = zima(&["check", "--config", &root("plugins/zima-robot-so100/configs/so100_pipeline.toml")]);
    assert!(ok, "{err}");
    assert!(out.contains("\"embodiment\": \"so100\""), "{out}");
    // the shipped Slow/Fast model pipeline builds every role
    let (ok, out, err) = zima(&["check", "--config", &root("configs/tiny_models.toml")]);
    assert!(ok, "{err}");
    for part in [
        "\"world_model\": \"slow-dit\"",
        "\"action_head\": \"fast-dit\"",
        "\"tokenizer\": \"causal-vae\"",
        "\"text_encoder\": \"byte-text\"",
    ] {
        assert!(out.contains(part), "{out}");
    }
    let dir = std::env::temp_dir().join(format!("zima-cli-cfg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "[embodiment]\ncomponent = \"franka_quad\"\n").expect("write");
    let (ok, _, err) = zima(&["check", "--config", bad.to_str().expect("utf8")]);
    assert!(!ok, "unknown component must fail");
    assert!(
        err.contains("bad.toml") && err.contains("`embodiment.component`") && err.contains("franka_droid"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn demo_smoke_ends_with_a_json_line() {
    // a relative --out, as the README's command uses (the stage configs must still resolve)
    let base = std::env::temp_dir().join(format!("zima-demo-{}", std::process::id()));
    std::fs::create_dir_all(&base).expect("dir");
    let demo = || {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_zima"))
            .args(["demo", "--smoke", "--out", "runs"])
            .current_dir(&base)
            .output()
            .expect("run zima");
        (
            o.status.success(),
            String::from_utf8_lossy(&o.stdout).into_owned(),
            String::from_utf8_lossy(&o.stderr).into_owned(),
        )
    };
    let out_dir = base.join("runs");
    let (ok, out, err) = demo();
    assert!(ok, "{err}");
    let last = out.trim().lines().last().expect("output");
    let v: serde_json::Value = serde_json::from_str(last).expect("json line");
    assert_eq!(v["embodiment"], "franka_droid");
    let d = &v["data"];
    assert_eq!(d["episodes"], 4);
    assert_eq!(d["expert_successes"], 4);
    assert!(d["chunks"].as_u64().expect("chunks") > 0);
    // every training stage ran and wrote its model (the tokenizer stage: when it is the VAE)
    let stages: Vec<&str> =
        v["stages"].as_array().expect("stages").iter().map(|s| s["name"].as_str().expect("name")).collect();
    let trained =
        ["stage1_video", "stage2_video_action", "stage3_post", "stage3_fast", "baseline_fast", "dmd_slow", "dmd_fast"];
    assert_eq!(stages.iter().filter(|s| **s != "tokenizer").copied().collect::<Vec<_>>(), trained, "{stages:?}");
    let baseline =
        v["stages"].as_array().expect("stages").iter().find(|s| s["name"] == "baseline_fast").expect("baseline");
    assert_eq!(baseline["budget_reached"], true, "{baseline}");
    for s in v["stages"].as_array().expect("stages") {
        assert!(s["last_loss"].as_f64().expect("loss").is_finite());
        assert!(std::path::Path::new(s["model"].as_str().expect("model")).exists());
    }
    // the machine-readable result: the three splits for every variant and the baselines
    for split in ["seen", "video_only", "unseen"] {
        assert!(v[split]["task_macro_success"].as_f64().is_some(), "{v}");
        assert!(!v[split]["tasks"].as_object().expect("tasks").is_empty());
        assert!(v["random"][split]["task_macro_success"].as_f64().is_some());
        for variant in ["slow_only", "slow_fast", "distilled", "baseline", "random", "expert"] {
            let r = &v["variants"][variant][split];
            let attempts = if split == "seen" { 2 } else { 1 };
            let t = &r["tasks"];
            assert!(t.as_object().expect("tasks").values().all(|st| st[1].as_u64() == Some(attempts)), "{t}");
            let [lo, hi] = [r["ci95"][0].as_f64().expect("ci"), r["ci95"][1].as_f64().expect("ci")];
            let p = r["task_macro_success"].as_f64().expect("rate");
            assert!(lo <= p && p <= hi && r["episodes"].as_u64().expect("episodes") > 0, "{r}");
            assert!(r["mean_goal_distance_m"].as_f64().expect("distance").is_finite(), "{r}");
        }
    }
    // the video-only split's task was recorded as video and nowhere as action data
    let video_task = v["variants"]["slow_fast"]["video_only"]["tasks"]
        .as_object()
        .expect("tasks")
        .keys()
        .next()
        .expect("task")
        .clone();
    assert!(video_task.starts_with("video/"), "{video_task}");
    let file = format!("video__{}.mcap", video_task.replace('/', "__"));
    assert!(out_dir.join("demo/data_video").join(&file).exists(), "{file}");
    let kind = video_task.trim_start_matches("video/").replace('/', "__");
    let robot_files: Vec<String> = std::fs::read_dir(out_dir.join("demo/data"))
        .expect("data")
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    assert!(robot_files.iter().all(|f| !f.contains(&kind)), "{robot_files:?}");
    // every variant names the training time behind it; the baseline had the world model's
    let minutes = |k: &str| v["variants"][k]["train_minutes"].as_f64().expect("minutes");
    assert!(minutes("slow_fast") > minutes("slow_only") && minutes("distilled") > minutes("slow_fast"), "{v}");
    assert!(minutes("baseline") > 0.0 && v["train_minutes"].as_f64().expect("total") >= minutes("distilled"));
    assert!(v["control_hz"].as_f64().expect("hz") > 10.0);
    // the learning curve ends with the final evaluation, plotted in the run folder
    let curve = v["learning_curve"].as_array().expect("curve");
    assert_eq!(
        curve.last().expect("point")["slow_fast"]["seen"],
        v["variants"]["slow_fast"]["seen"]["task_macro_success"]
    );
    assert!(out_dir.join("demo/learning_curve.png").exists());
    // The learning check: the smoke evaluates its two reach tasks on their two training scenes
    // each; the trained Slow + Fast policy must solve more of them than the random one.
    let seen = v["variants"]["slow_fast"]["seen"]["tasks"].as_object().expect("tasks");
    assert_eq!(seen.keys().collect::<Vec<_>>(), ["reach/blue_disc", "reach/red_disc"], "{v}");
    assert!(seen.values().all(|st| st[1].as_u64() == Some(2)), "{v}");
    let check = &v["learning_check"];
    assert_eq!(check["passed"], true, "{check}");
    assert!(check["successes"].as_u64() > check["random_successes"].as_u64(), "{check}");
    // a second run resumes: every stage is already complete
    let (ok, out, err) = demo();
    assert!(ok, "{err}");
    let again: serde_json::Value = serde_json::from_str(out.trim().lines().last().expect("output")).expect("json");
    for s in again["stages"].as_array().expect("stages") {
        assert_eq!(s["resumed_from"], s["steps"], "{s}");
    }
    // The recorded data reads back as complete episodes with three views.
    let files: Vec<_> = std::fs::read_dir(out_dir.join("demo/data"))
        .expect("data dir")
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .collect();
    assert_eq!(files.len(), 2);
    for f in &files {
        let set = zima_train::data::load_episodes(f, &zima_train::data::TopicMap::default()).expect("episodes");
        assert_eq!(set.episodes.len(), 2);
        assert!(set.episodes.iter().all(|e| e.cameras.len() == 3 && !e.instructions.is_empty()));
    }
    assert!(d["round_trip_max_abs_error"].as_f64().expect("err") < 1e-4);
    assert!(out_dir.join("demo/normalizer.json").exists());
    std::fs::remove_dir_all(&base).ok();
}

#[test]
fn model_info_counts_the_paper_preset_by_shape() {
    let (ok, out, err) = zima(&["model", "info", "--preset", "paper"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).expect("json");
    let slow = v["slow_params"].as_u64().expect("slow_params");
    assert!((slow as f64 - 5e9).abs() / 5e9 < 0.02, "slow {slow}");
    assert!(v["fast_params"].as_u64().expect("fast_params") > 0);
    let (ok, _, err) = zima(&["model", "info", "--preset", "huge"]);
    assert!(!ok && err.contains("huge"), "{err}");
}

#[test]
fn eval_prints_the_success_tables_with_the_random_baseline() {
    let (ok, out, err) = zima(&[
        "eval",
        "--config",
        &root("configs/tiny_models.toml"),
        "--only",
        "reach/red",
        "--episodes",
        "2",
        "--workers",
        "2",
    ]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim().lines().last().expect("line")).expect("json");
    let tasks = v["seen"]["tasks"].as_object().expect("tasks");
    assert_eq!(tasks.len(), 1, "{v}");
    assert_eq!(tasks["reach/red_disc"][1], 2);
    assert_eq!(v["seen"]["episodes"], 2);
    assert!(v["seen"]["ci95"][1].as_f64().expect("ci") > 0.0);
    assert!(v["random"]["seen"]["task_macro_success"].as_f64().is_some());
    // the expert solves the same scenes
    assert_eq!(v["expert"]["seen"]["tasks"]["reach/red_disc"], serde_json::json!([2, 2]), "{v}");
    assert!(v["unseen"]["tasks"].as_object().is_some() && v["video_only"]["tasks"].as_object().is_some());
    // random weights come from no training run
    assert!(v["train_minutes"].is_null());
    assert!(v["control_hz"].as_f64().expect("hz") > 10.0);
}

#[test]
fn eval_split_runs_one_split_and_refuses_an_unknown_one() {
    let cfg = root("configs/tiny_models.toml");
    let base = ["eval", "--config", cfg.as_str(), "--only", "reach/red", "--episodes", "1", "--workers", "1"];
    let (ok, out, err) = zima(&[&base[..], &["--split", "seen"]].concat());
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim().lines().last().expect("line")).expect("json");
    assert_eq!(v["seen"]["episodes"], 1, "{v}");
    assert!(v.get("unseen").is_none() && v.get("video_only").is_none(), "{v}");
    assert!(v["random"]["seen"]["task_macro_success"].as_f64().is_some() && v["random"].get("unseen").is_none());
    let (ok, _, err) = zima(&[&base[..], &["--split", "held_out"]].concat());
    assert!(!ok && err.contains("--split held_out") && err.contains("video_only"), "{err}");
}

#[test]
fn distill_refuses_a_non_distill_stage_naming_it() {
    let dir = std::env::temp_dir().join(format!("zima-cli-distill-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let cfg = dir.join("post.toml");
    std::fs::write(
        &cfg,
        "[embodiment]\ncomponent = \"franka_droid\"\n\n[world_model]\ncomponent = \"slow-dit\"\npreset = \"tiny\"\n\n[train]\nstage = \"post\"\nsteps = 1\nout = \"run\"\n",
    )
    .expect("write");
    let (ok, out, err) = zima(&["distill", "--config", cfg.to_str().expect("utf8"), "--quiet"]);
    assert!(!ok && out.is_empty(), "{out}");
    assert!(err.trim().lines().count() == 1 && err.starts_with("zima: error:"), "{err}");
    assert!(
        err.contains("post.toml") && err.contains("train.stage is 'post'") && err.contains("distill_slow"),
        "{err}"
    );
    assert!(!dir.join("run").exists(), "nothing may run");
    // the help explains the order of docs/design.md §6
    let (ok, help, _) = zima(&["distill", "--help"]);
    assert!(
        ok && help.contains("distill_slow") && help.contains("distill_fast") && help.contains("guidance"),
        "{help}"
    );
    std::fs::remove_dir_all(&dir).ok();
}
