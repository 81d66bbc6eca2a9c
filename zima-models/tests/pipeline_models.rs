//! The model plugin from a pipeline config: build Slow + Fast + tokenizer + text encoder and
//! run them end to end; swap the action head by editing one line; bad configs are named.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use zima_core::array::Array;
use zima_core::config::PipelineConfig;
use zima_core::model::{FastRequest, SlowRequest};
use zima_core::observation::{Timestamp, ViewMask};
use zima_core::plugin::Registry;
use zima_core::slots::{Mask, Slot};
use zima_core::vectors::StateVec;
use zima_models::plugin::ModelsPlugin;
use zima_models::schedulers::SchedulersPlugin;

fn registry() -> Registry {
    Registry::with_plugins(vec![Box::new(ModelsPlugin), Box::new(SchedulersPlugin)]).unwrap()
}

const BASE: &str = r#"
[pipeline]
name = "tiny-models"

[tokenizer]
component = "causal-vae"
preset = "tiny"
hidden = 32

[text_encoder]
component = "byte-text"
preset = "tiny"

[world_model]
component = "slow-dit"
preset = "tiny"
threads = 1

[action_head]
component = "fast-dit"
preset = "tiny"
threads = 1

[scheduler]
component = "unipc"
"#;

fn run(text: &str) -> (usize, bool) {
    let cfg = PipelineConfig::from_str_named(text, "tiny.toml").unwrap();
    let p = registry().build_pipeline(&cfg).unwrap();
    let tok = p.tokenizer.as_deref().unwrap();
    let txt = p.text_encoder.as_deref().unwrap();
    let wm = p.world_model.as_deref().unwrap();
    let head = p.action_head.as_deref().unwrap();
    let sched = p.scheduler.as_deref().unwrap();
    // one canvas frame: 3 views of 16×16
    let frame =
        Array::new(vec![1, 3, 48, 16], (0..3 * 48 * 16).map(|i| ((i % 17) as f32 / 8.0) - 1.0).collect()).unwrap();
    let lat = tok.encode_views(&frame, ViewMask::ALL).unwrap();
    let text = txt.encode("put the red block in the bowl").unwrap();
    let state = StateVec::zeros(Mask::from_slot(Slot::of_index(0).unwrap()));
    let out = wm
        .rollout(
            &SlowRequest {
                context: &lat,
                view_mask: ViewMask::ALL,
                state: Some(&state),
                text: &text,
                steps: 2,
                seed: 1,
                observed_at: Timestamp(0),
            },
            sched,
        )
        .unwrap();
    let chunk = head
        .predict(
            &FastRequest {
                observation: &lat,
                view_mask: ViewMask::ALL,
                state: &state,
                text: &text,
                guidance: Some(&out.guidance),
                prefix: &[],
                steps: 2,
                seed: 2,
            },
            sched,
        )
        .unwrap();
    assert!(chunk.check_finite().is_ok());
    (chunk.horizon(), head.uses_guidance())
}

#[test]
fn a_config_builds_a_running_slow_fast_pipeline() {
    assert_eq!(run(BASE), (8, true));
}

#[test]
fn the_action_head_swaps_by_config() {
    if !registry().names::<dyn zima_core::model::ActionHead>().contains(&"flow-head".to_string()) {
        panic!("flow-head is not registered");
    }
    let swapped = BASE.replace("component = \"fast-dit\"", "component = \"flow-head\"");
    assert_eq!(run(&swapped), (8, false));
}

fn build_err(text: &str) -> String {
    let cfg = PipelineConfig::from_str_named(text, "bad.toml").unwrap();
    match registry().build_pipeline(&cfg) {
        Ok(_) => panic!("built a bad config"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn the_slow_video_prediction_comes_from_its_section() {
    let clean = BASE.replace(
        "preset = \"tiny\"\nthreads = 1\n\n[action_head]",
        "preset = \"tiny\"\nthreads = 1\nvideo_prediction = \"clean\"\n\n[action_head]",
    );
    assert_eq!(run(&clean), (8, true));
    let e = build_err(&clean.replace("\"clean\"", "\"epsilon\""));
    assert!(e.contains("world_model.video_prediction") && e.contains("epsilon"), "{e}");
    // a checkpoint carries its parameterisation: a section that names the other one is refused
    let dir = std::env::temp_dir().join(format!("zima-vpred-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut cfg = zima_models::config::Config::tiny();
    cfg.video_prediction = zima_models::config::VideoPrediction::Clean;
    let ck = dir.join("slow.safetensors");
    zima_models::models::SlowDit::new(&cfg, 3).unwrap().save(&ck).unwrap();
    let section = format!("checkpoint = \"{}\"\nthreads = 1", ck.display());
    let with_ck =
        BASE.replace("preset = \"tiny\"\nthreads = 1\n\n[action_head]", &format!("{section}\n\n[action_head]"));
    assert_eq!(run(&with_ck), (8, true));
    let e = build_err(&with_ck.replace(&section, &format!("{section}\nvideo_prediction = \"velocity\"")));
    assert!(e.contains("world_model.video_prediction") && e.contains("checkpoint"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_model_configs_are_named() {
    let e =
        build_err(&BASE.replace(
            "preset = \"tiny\"\nthreads = 1\n\n[action_head]",
            "preset = \"huge\"\nthreads = 1\n\n[action_head]",
        ));
    assert!(e.contains("world_model.preset") && e.contains("huge"), "{e}");
    let e = build_err(&BASE.replace(
        "preset = \"tiny\"\nthreads = 1\n\n[action_head]",
        "preset = \"paper\"\nthreads = 1\n\n[action_head]",
    ));
    assert!(e.contains("checkpoint"), "{e}");
    // a Fast head of another size than the world model's guidance
    let e = build_err(
        &BASE.replace("component = \"fast-dit\"\npreset = \"tiny\"", "component = \"fast-dit\"\npreset = \"small\""),
    );
    assert!(e.contains("guidance layers"), "{e}");
    let e = build_err(&BASE.replace("threads = 1\n\n[action_head]", "threads = 1\nlayers = 3\n\n[action_head]"));
    assert!(e.contains("world_model.layers"), "{e}");
    let e = build_err(&BASE.replace(
        "component = \"fast-dit\"\npreset = \"tiny\"",
        "component = \"fast-dit\"\npreset = \"tiny\"\ncheckpoint = \"nowhere.safetensors\"",
    ));
    assert!(e.contains("action_head.checkpoint") && e.contains("nowhere.safetensors"), "{e}");
}

#[test]
fn the_fast_heads_perception_comes_from_its_section() {
    let head = "component = \"fast-dit\"\npreset = \"tiny\"\nthreads = 1";
    let with = |keys: &str| BASE.replace(head, &format!("{head}\n{keys}"));
    assert_eq!(run(&with("conv_stem = [4, 6]\nkeypoints = 3")), (8, true));
    assert_eq!(run(&with("conv_stem = [4, 6]\nconv_tokens = true")), (8, true));
    let e = build_err(&with("conv_tokens = true"));
    assert!(e.contains("conv_tokens") && e.contains("conv_stem"), "{e}");
    // tiny's 2×2 cells per view never shrink to its 1×1 token grid in one stride-1 layer
    let e = build_err(&with("conv_stem = [4]\nconv_tokens = true"));
    assert!(e.contains("token grid"), "{e}");
    let e = build_err(&with("conv_channels = 2"));
    assert!(e.contains("conv_channels") && e.contains("conv_stem"), "{e}");
    let e = build_err(&with("conv_stem = []"));
    assert!(e.contains("conv_stem"), "{e}");
    let e = build_err(&with("keypoint_channels = 2"));
    assert!(e.contains("keypoint_channels") && e.contains("keypoints"), "{e}");
}
