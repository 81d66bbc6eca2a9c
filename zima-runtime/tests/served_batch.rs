//! A policy server's queued requests answered as one batch: `PipelinePolicy::infer_batch`
//! gives each request the actions `infer` gives it alone (the same noise seeds, up to the
//! rounding of a batched pass), for the Slow/Fast pipeline, its Slow-only baseline and the
//! guidance-free flow head; a malformed request gets its own error.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use zima_runtime::policy::PipelinePolicy;
use zima_runtime::server::{ObsValue, ServedPolicy};

fn root(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(rel)
}

/// Client `i`'s observation: every camera the metadata names, the state, a prompt.
fn observation(policy: &PipelinePolicy, i: usize) -> BTreeMap<String, ObsValue> {
    let meta = policy.metadata();
    let mut obs = BTreeMap::new();
    for (key, spec) in &meta.observation_spec {
        let n: usize = spec.shape.iter().product();
        let value = match key.as_str() {
            "prompt" => ObsValue::Str(
                if i.is_multiple_of(2) { "put the red block in the bowl" } else { "open the drawer" }.into(),
            ),
            "observation/state" => ObsValue::F32 {
                shape: spec.shape.clone(),
                data: (0..n).map(|k| 0.1 * ((i + k) as f32).sin()).collect(),
            },
            _ => ObsValue::U8 {
                shape: spec.shape.clone(),
                data: (0..n).map(|k| ((k * 7 + i * 31) % 256) as u8).collect(),
            },
        };
        obs.insert(key.clone(), value);
    }
    obs
}

fn check(config: &Path) {
    let reg = zima_runtime::core_registry().unwrap();
    let alone = PipelinePolicy::from_config(&reg, config).unwrap();
    let queued = PipelinePolicy::from_config(&reg, config).unwrap();
    let mut obs: Vec<BTreeMap<String, ObsValue>> = (0..5).map(|i| observation(&alone, i)).collect();
    // request 3 is malformed (its state is not float32)
    obs[3].insert("observation/state".into(), ObsValue::Str("nope".into()));
    let one_by_one: Vec<_> = obs.iter().map(|o| alone.infer(o)).collect();
    let batch = queued.infer_batch(&obs.iter().collect::<Vec<_>>());
    assert_eq!(batch.len(), obs.len());
    for (i, (a, b)) in one_by_one.iter().zip(&batch).enumerate() {
        match (a, b) {
            (Ok(a), Ok(b)) => {
                assert_eq!(a.len(), b.len());
                let d = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max);
                assert!(d < 1e-3, "{}: request {i} differs by {d}", config.display());
                assert!(b.iter().all(|v| v.is_finite()));
            }
            (Err(_), Err(e)) => assert_eq!(i, 3, "{}: request {i}: {e}", config.display()),
            _ => panic!("{}: request {i} answered differently: {a:?} vs {b:?}", config.display()),
        }
    }
    let (a0, a1) = (batch[0].as_ref().unwrap(), batch[1].as_ref().unwrap());
    assert_ne!(a0, a1, "different observations, the same actions");
}

fn variant(dir: &Path, name: &str, edit: impl Fn(String) -> String) -> PathBuf {
    let text = edit(std::fs::read_to_string(root("configs/tiny_models.toml")).unwrap());
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn queued_requests_answered_as_one_batch_equal_one_by_one() {
    let dir = std::env::temp_dir().join(format!("zima-served-batch-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    check(&root("configs/tiny_models.toml"));
    let slow_only =
        variant(&dir, "slow_only.toml", |t| t.replace("fast_steps = 2", "fast_steps = 2\nslow_only = true"));
    check(&slow_only);
    let flow = variant(&dir, "flow.toml", |t| {
        let t = t.replace(
            "component = \"fast-dit\"\npreset = \"tiny\"\ninit = \"from_slow\"",
            "component = \"flow-head\"\npreset = \"tiny\"",
        );
        assert!(t.contains("flow-head"));
        t
    });
    check(&flow);
    std::fs::remove_dir_all(&dir).ok();
}
