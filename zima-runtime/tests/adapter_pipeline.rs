//! Stage III for an embodiment new to the model, end to end: `zima train` runs a `post` stage
//! with `[train] adapter = { … }` on simulator data (the adapter file is written, its
//! native-space loss drops, a resumed run repeats the uninterrupted losses exactly, bad keys
//! are errors naming the key), then a `PipelinePolicy` built from a config naming the adapter
//! acts through it (state code, committed prefix, decoded chunks of the Slow-only and Fast
//! paths), and an adapter of other native dims is refused naming both.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::{rows, sim_data, zima, MODELS, SLOW};
use std::path::{Path, PathBuf};

use zima_core::observation::{Image, Timestamp};
use zima_runtime::policy::{PipelinePolicy, PolicyInput};

/// The adapter's codes live on slots 40..=59 (none of them the Franka's URDF mapping's), with a
/// fast adapter learning rate.
const ADAPTER: &str = "{ slots = [40, 41, 42, 43, 44, 45, 46, 47, 48, 49, 50, 51, 52, 53, 54, 55, 56, 57, 58, 59], lambda_nat = 1.0, lambda_rec = 0.5, schedule = { kind = \"constant\", lr = 1e-2 }, fit_clips = 16 }";

fn post_config(dir: &Path, name: &str, files: &[PathBuf], steps: u64, adapter: &str) -> PathBuf {
    common::stage_config(
        dir,
        name,
        SLOW,
        &format!("stage = \"post\"\nsteps = {steps}\ncheckpoint_every = 10\nseed = 5\nadapter = {adapter}"),
        files,
    )
}

fn train(config: &Path) -> serde_json::Value {
    let (ok, out, err) = zima(&["train", "--config", config.to_str().expect("utf8"), "--quiet"]);
    assert!(ok, "{err}");
    serde_json::from_str(out.trim().lines().last().expect("line")).expect("json")
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

#[test]
fn adapted_post_trains_resumes_and_the_policy_acts_through_the_adapter() {
    let dir = std::env::temp_dir().join(format!("zima-adapter-pipeline-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let files = sim_data(&dir);

    // --- training: the adapter file, a falling native-space loss
    let steps = 150;
    let a = post_config(&dir, "run_a", &files, steps, ADAPTER);
    let summary = train(&a);
    assert_eq!(summary["stage"], "post");
    let adapter_path = dir.join("run_a/adapter.safetensors");
    assert!(adapter_path.exists() && dir.join("run_a/slow.safetensors").exists());
    assert_eq!(summary["adapter"].as_str(), adapter_path.to_str());
    let want = rows(&dir.join("run_a"));
    assert_eq!(want.len(), steps as usize);
    let native: Vec<f64> = want.iter().map(|r| r["native"].as_f64().expect("native")).collect();
    assert!(native.iter().all(|x| x.is_finite()));
    // the fixed-batch, fixed-noise native error the run reports, and the steps' own values
    let (before, after) =
        (summary["native_before"].as_f64().expect("before"), summary["native_after"].as_f64().expect("after"));
    let (early, late) = (mean(&native[..25]), mean(&native[native.len() - 25..]));
    eprintln!("native-space error on the evaluation batch {before:.4} → {after:.4}; step values, mean of the first 25 {early:.4} → last 25 {late:.4}");
    assert!(after < 0.5 * before, "the native-space error must drop: {before} → {after}");
    assert!(late < early, "the steps' native loss must drop: {early} → {late}");
    let adapter = zima_train::train::NativeAdapter::load(&adapter_path).expect("load adapter");
    let acfg = adapter.config().clone();
    assert_eq!(acfg.embodiment, "franka_droid");
    assert_eq!(acfg.slots.len(), 20);
    // the decoder learned (it starts as the transpose of the identity embedding)
    let init = zima_train::train::NativeAdapter::new(acfg.clone(), 0).expect("init");
    let dec = |a: &zima_train::train::NativeAdapter| {
        a.store()
            .named_values()
            .into_iter()
            .filter(|(n, _)| n.starts_with("action_dec"))
            .flat_map(|(_, t)| t.to_vec())
            .collect::<Vec<f32>>()
    };
    assert_ne!(dec(&init), dec(&adapter), "the action decoder must move");

    // --- exact resume: a run stopped at its step-70 checkpoint and continued repeats run_a
    let b = post_config(&dir, "run_b", &files, 70, ADAPTER);
    train(&b);
    let b = post_config(&dir, "run_b", &files, steps, ADAPTER);
    let resumed = train(&b);
    assert_eq!(resumed["resumed_from"], 70);
    let got = rows(&dir.join("run_b"));
    let key =
        |r: &serde_json::Value| (r["step"].as_u64(), r["loss"].as_f64(), r["native"].as_f64(), r["adapter"].as_f64());
    assert_eq!(
        got.iter().map(key).collect::<Vec<_>>(),
        want.iter().map(key).collect::<Vec<_>>(),
        "resumed losses differ"
    );
    let weights = |p: &Path| {
        let a = zima_train::train::NativeAdapter::load(p).expect("load adapter");
        let values: Vec<(String, Vec<f32>)> =
            a.store().named_values().into_iter().map(|(n, t)| (n, t.to_vec())).collect();
        (a.config().clone(), values)
    };
    assert!(weights(&dir.join("run_b/adapter.safetensors")) == weights(&adapter_path), "the resumed adapter differs");

    // --- bad keys and values name the key
    for (bad, key) in [
        ("{ slots = [5, 3] }", "train.adapter.slots"),
        ("{ slots = [100] }", "train.adapter.slots"),
        ("{ slots = [1, 2], lamda_nat = 1.0 }", "train.adapter"),
        ("{ slots = [1, 2], clip_norm = 0.0 }", "train.adapter.clip_norm"),
        ("{ slots = [1, 2], fit_clips = \"many\" }", "train.adapter.fit_clips"),
        ("{ relative = true }", "train.adapter.slots"),
    ] {
        let c = post_config(&dir, "run_bad", &files, 1, bad);
        let (ok, _, err) = zima(&["train", "--config", c.to_str().expect("utf8"), "--quiet"]);
        assert!(!ok && err.contains(key) && err.trim().lines().count() == 1, "{bad}: {err}");
    }

    // --- the policy acts through the adapter
    let slow_ck = dir.join("run_a/slow.safetensors");
    let policy_cfg = |name: &str, adapter: &str| {
        let p = dir.join(name);
        let text = format!(
            "{MODELS}\n[world_model]\ncomponent = \"slow-dit\"\ncheckpoint = \"{0}\"\nthreads = 1\n\n[action_head]\ncomponent = \"fast-dit\"\nslow_checkpoint = \"{0}\"\nthreads = 1\n\n[scheduler]\ncomponent = \"unipc\"\nshift = 5.0\n\n[policy]\nview_size = [16, 16]\nadapter = \"{adapter}\"\n",
            slow_ck.display()
        );
        std::fs::write(&p, text).expect("write policy config");
        p
    };
    let reg = zima_runtime::core_registry().expect("registry");
    // relative to the config's folder
    let policy =
        PipelinePolicy::from_config(&reg, &policy_cfg("policy.toml", "run_a/adapter.safetensors")).expect("policy");
    let used = policy.adapter().expect("the policy loaded the adapter");
    let (n, d) = (acfg.state_dim, acfg.action_dim);
    let state: Vec<f64> = acfg.state_shift.iter().enumerate().map(|(i, x)| *x as f64 + 0.01 * i as f64).collect();
    let images = policy
        .parts()
        .embodiment
        .as_ref()
        .expect("embodiment")
        .camera_roles()
        .into_iter()
        .map(|r| {
            (r, Image::new("cam", 16, 16, (0..16 * 16 * 3).map(|i| (i * 7 % 251) as u8).collect()).expect("image"))
        })
        .collect();
    let input = PolicyInput { images, state: &state, prompt: "reach the blue disc", stamp: Timestamp(0) };
    let prep = policy.prepare(&input).expect("prepare");
    // the state is the adapter's code (its slots, no slot mapping, no normaliser)
    let code = used.encode_state(&state).expect("code");
    assert_eq!(prep.state.mask, used.mask());
    assert_eq!(prep.state.values, code.values);
    // a committed prefix of two native steps, returned exactly
    let prefix: Vec<Vec<f64>> =
        (0..2).map(|k| state.iter().take(d).map(|q| q + 0.002 * (k + 1) as f64).collect()).collect();
    let guidance = policy.rollout(&prep, 3).expect("rollout");
    let fast = policy.chunk(&prep, &state, Some(&guidance), &prefix, 4).expect("fast chunk");
    let [h, dd] = policy.action_shape();
    assert_eq!((fast.dim, dd), (d, d));
    assert_eq!(fast.values.len(), h * d);
    assert!(fast.values.iter().all(|v| v.is_finite()));
    assert_eq!(&fast.values[..2 * d], &prefix.concat()[..], "the committed prefix must come back exactly");
    // the Slow-only path: the adapter's decoding of the Slow's own actions, prefix kept
    let slow = policy.slow_chunk(&prep, &state, &prefix, 5).expect("slow chunk");
    let unified = policy.slow_output(&prep, 5).expect("slow").actions.expect("actions");
    let mut want_slow = used.decode_actions(&unified, &state).expect("decode");
    want_slow.values[..2 * d].copy_from_slice(&prefix.concat());
    assert_eq!(slow, want_slow);
    assert!(slow.values.iter().all(|v| v.is_finite()) && slow.dim == d && slow.horizon() > 2);
    // and the adapter changes what the policy does: the same models without it act differently
    let plain_cfg = dir.join("plain.toml");
    let text = std::fs::read_to_string(dir.join("policy.toml"))
        .expect("read")
        .replace("adapter = \"run_a/adapter.safetensors\"\n", "");
    std::fs::write(&plain_cfg, text).expect("write");
    let plain = PipelinePolicy::from_config(&reg, &plain_cfg).expect("plain policy");
    let plain_slow =
        plain.slow_chunk(&plain.prepare(&input).expect("prepare"), &state, &prefix, 5).expect("plain chunk");
    assert_ne!(plain_slow.values[2 * d..], slow.values[2 * d..]);
    // one act through the served path
    let out = policy.act(&input).expect("act");
    assert_eq!(out.len(), h * d);

    // --- an adapter of other native dims is refused, naming both
    let mut other = acfg.clone();
    other.embodiment = "three_joint_arm".into();
    other.state_dim = 3;
    other.action_dim = 3;
    other.state_shift.truncate(3);
    other.state_scale.truncate(3);
    other.action_shift.truncate(3);
    other.action_scale.truncate(3);
    zima_train::train::NativeAdapter::new(other, 0)
        .expect("adapter")
        .save(dir.join("other.safetensors"))
        .expect("save");
    let e = format!(
        "{:#}",
        PipelinePolicy::from_config(&reg, &policy_cfg("other.toml", "other.safetensors")).err().expect("must fail")
    );
    assert!(
        e.contains("three_joint_arm")
            && e.contains("franka_droid")
            && e.contains("3/3")
            && e.contains(&format!("{n}/{d}")),
        "{e}"
    );
    let e = format!(
        "{:#}",
        PipelinePolicy::from_config(&reg, &policy_cfg("missing.toml", "nope.safetensors")).err().expect("must fail")
    );
    assert!(e.contains("policy.adapter") && e.contains("nope.safetensors"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}
