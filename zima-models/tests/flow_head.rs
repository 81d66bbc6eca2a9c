//! The guidance-free flow head (`models::flow_head`): plugin behaviour (prefix kept exactly,
//! guidance ignored bit-for-bit, padding and invalid views isolated, seeded determinism),
//! trainability (40 AdamW steps), checkpoints (round trip, strict load), and parity with its
//! PyTorch twin (`zima-models/parity/flow_head_twin.py`).
//!
//! | parity check | tolerance (stated) |
//! |---|---|
//! | velocity `[B, H, 100]` | `max|Δ| ≤ 1e-5·max(1, max|ref|)` |
//! | masked-MSE loss | `|Δ| ≤ 1e-5·max(1, |ref|)` |
//! | every parameter gradient | `max|Δ| ≤ 1e-4·max|ref| + 1e-8` per tensor |
//!
//! Regenerate the fixture (needs PyTorch) with
//! `python zima-models/parity/flow_head_twin.py fixture zima-models/tests/fixtures/flow_head_v1.safetensors`.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;
use std::sync::Arc;

use zima_core::array::Array;
use zima_core::model::{ActionHead, FastRequest, Guidance, LayerKv};
use zima_core::observation::{Timestamp, ViewMask};
use zima_core::slots::{Mask, Slot};
use zima_core::vectors::StateVec;
use zima_models::config::Config;
use zima_models::engine::dtype::DType;
use zima_models::engine::io::{load_safetensors, save_safetensors, TensorFile};
use zima_models::engine::optim::{AdamW, AdamWConfig};
use zima_models::engine::{Cpu, Graph, Rng, Tensor};
use zima_models::models::{FlowActionHead, FlowHead, FlowHeadConfig, FlowInputs};
use zima_models::schedulers::UniPcScheduler;

const A: usize = 100;
const FIXTURE_VERSION: &str = "1";
const FIXTURE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/flow_head_v1.safetensors");
const OUT_RTOL: f32 = 1e-5;
const LOSS_RTOL: f32 = 1e-5;
const GRAD_RTOL: f32 = 1e-4;

/// `Config::tiny()` with 32×32 views: 4 patch tokens per view (the mean is not trivial).
fn family() -> Config {
    let mut c = Config::tiny();
    c.name = "tiny-32".into();
    c.video.view_height = 32;
    c.video.view_width = 32;
    c
}

/// Small sizes for the tests (the default 128-wide head works the same, just slower).
fn small_cfg(family: &Config) -> FlowHeadConfig {
    FlowHeadConfig { dim: 32, heads: 2, layers: 2, ffn_dim: 64, freq_dim: 32, ..FlowHeadConfig::for_config(family) }
}

fn randn(shape: &[usize], seed: u64) -> Tensor {
    let mut rng = Rng::new(seed);
    let n = shape.iter().product();
    Tensor::from_vec((0..n).map(|_| rng.normal() as f32).collect(), shape).unwrap()
}

fn rand_array(shape: &[usize], seed: u64) -> Array {
    let t = randn(shape, seed);
    Array::new(shape.to_vec(), t.to_vec()).unwrap()
}

fn state() -> StateVec {
    let mut mask = Mask::from_slot(Slot::of_index(0).unwrap());
    mask = mask.union(Mask::from_slot(Slot::of_index(9).unwrap())); // + left gripper
    let mut s = StateVec::zeros(mask);
    for (i, v) in s.values.iter_mut().enumerate() {
        *v = (i as f32 * 0.37).sin();
    }
    s.zero_masked();
    s
}

fn observation(cfg: &FlowHeadConfig, frames: usize, seed: u64) -> Array {
    rand_array(&[cfg.latent_channels, frames, cfg.latent_height, cfg.latent_width], seed)
}

fn guidance() -> Guidance {
    let kv = LayerKv { k: rand_array(&[6, 32], 1), v: rand_array(&[6, 32], 2) };
    Guidance {
        model: "slow-dit".into(),
        steps: vec![vec![kv]],
        positions: (0..6).map(|i| [0.0, i as f32, 0.0]).collect(),
        valid: vec![true; 6],
        observed_at: Timestamp(3),
        sequence: 1,
    }
}

/// Random inputs of one batched pass.
#[derive(Clone)]
struct Batch {
    obs: Tensor,
    state: Tensor,
    action: Tensor,
    timesteps: Vec<f32>,
    text: Tensor,
}

fn batch(cfg: &FlowHeadConfig, b: usize, seed: u64) -> Batch {
    let geo = cfg.geometry();
    let h = cfg.horizon;
    let mut rng = Rng::new(seed + 100);
    Batch {
        obs: randn(&[b, geo.tokens_per_frame(), geo.token_dim()], seed),
        state: randn(&[b, 1, 2 * A], seed + 1),
        action: randn(&[b, h, 2 * A], seed + 2),
        timesteps: (0..b * h).map(|_| (rng.uniform() * 1000.0) as f32).collect(),
        text: randn(&[b, 3, cfg.text_dim], seed + 3),
    }
}

fn run(head: &FlowHead, bt: &Batch, view_valid: &[bool], action_valid: usize) -> Vec<f32> {
    let cpu = Cpu::new(1);
    let mut g = Graph::no_grad(&cpu);
    let inp = FlowInputs {
        obs: bt.obs.clone(),
        view_valid,
        state: bt.state.clone(),
        action: bt.action.clone(),
        timesteps: &bt.timesteps,
        action_valid,
        text: bt.text.clone(),
    };
    let v = head.forward(&mut g, &inp).unwrap();
    let out = g.value(v).unwrap();
    assert_eq!(out.shape(), &[bt.action.shape()[0], head.config().horizon, A]);
    out.to_vec()
}

/// `t` with the rows `rows` of axis 1 (`[B, T, W]`) replaced by fresh random values.
fn perturb_rows(t: &Tensor, rows: std::ops::Range<usize>, seed: u64) -> Tensor {
    let s = t.shape().to_vec();
    let mut v = t.to_vec();
    let mut rng = Rng::new(seed);
    for b in 0..s[0] {
        for r in rows.clone() {
            for x in &mut v[(b * s[1] + r) * s[2]..(b * s[1] + r + 1) * s[2]] {
                *x = 3.0 * rng.normal() as f32;
            }
        }
    }
    Tensor::from_vec(v, &s).unwrap()
}

fn rows_of(v: &[f32], b: usize, h: usize, rows: std::ops::Range<usize>) -> Vec<f32> {
    (0..b).flat_map(|i| v[(i * h + rows.start) * A..(i * h + rows.end) * A].to_vec()).collect()
}

#[test]
fn config_follows_the_family_and_is_checked() {
    let fam = Config::small();
    let c = FlowHeadConfig::for_config(&fam);
    assert_eq!((c.dim, c.heads, c.layers, c.ffn_dim, c.freq_dim), (128, 4, 2, 512, 128));
    assert_eq!(c.text_dim, fam.fast.text_dim);
    assert_eq!(c.horizon, fam.action.horizon);
    assert_eq!(c.geometry(), zima_models::models::slow::geometry(&fam));
    c.validate().unwrap();
    // serde round trip
    let back: FlowHeadConfig = serde_json::from_str(&serde_json::to_string(&c).unwrap()).unwrap();
    assert_eq!(back, c);
    // disagreeing with the family names the field
    let bad = FlowHeadConfig { horizon: 7, ..c.clone() };
    let e = FlowHead::new(&bad, &fam, 0).unwrap_err().to_string();
    assert!(e.contains("horizon"), "{e}");
    let bad = FlowHeadConfig { heads: 5, ..c };
    let e = FlowHead::new(&bad, &fam, 0).unwrap_err().to_string();
    assert!(e.contains("heads"), "{e}");
}

#[test]
fn plugin_keeps_the_prefix_ignores_guidance_and_is_seeded() {
    let fam = family();
    let cfg = small_cfg(&fam);
    let head = FlowActionHead::new("flow-head", FlowHead::new(&cfg, &fam, 5).unwrap(), 1);
    assert!(!head.uses_guidance());
    assert_eq!(head.horizon(), cfg.horizon);
    let st = state();
    let txt = rand_array(&[3, cfg.text_dim], 9);
    let obs = observation(&cfg, 2, 8);
    let prefix: Vec<StateVec> = (0..3)
        .map(|k| {
            let mut p = st.clone();
            p.values[0] = 0.1 * k as f32 - 0.05;
            p.values[9] = 0.3;
            p
        })
        .collect();
    let unipc = UniPcScheduler::new(5.0).unwrap();
    let gd = guidance();
    let req = FastRequest {
        observation: &obs,
        view_mask: ViewMask::ALL,
        state: &st,
        text: &txt,
        guidance: None,
        prefix: &prefix,
        steps: 3,
        seed: 3,
    };
    let chunk = head.predict(&req, &unipc).unwrap();
    assert_eq!(chunk.horizon(), cfg.horizon);
    for (k, p) in prefix.iter().enumerate() {
        assert_eq!(chunk.step(k), &p.values[..], "prefix step {k} not kept exactly");
    }
    assert!(chunk.check_finite().is_ok());
    for k in 0..chunk.horizon() {
        for (i, v) in chunk.step(k).iter().enumerate() {
            if !st.mask.get(i) {
                assert_eq!(*v, 0.0, "masked slot {i} of step {k}");
            }
        }
    }
    // the suffix was sampled (not the prefix repeated, not zero)
    assert!(chunk.step(cfg.horizon - 1).iter().any(|v| *v != 0.0));
    // guidance is ignored bit-for-bit
    let with = head.predict(&FastRequest { guidance: Some(&gd), ..req.clone() }, &unipc).unwrap();
    assert_eq!(with.values, chunk.values);
    // deterministic in the seed, different for another seed
    assert_eq!(head.predict(&req, &unipc).unwrap().values, chunk.values);
    let other = head.predict(&FastRequest { seed: 4, ..req.clone() }, &unipc).unwrap();
    assert_ne!(other.values, chunk.values);
    // the same network seed gives the same network; another seed another one
    let twin = FlowActionHead::new("flow-head", FlowHead::new(&cfg, &fam, 5).unwrap(), 2);
    assert_eq!(twin.predict(&req, &unipc).unwrap().values, chunk.values);
    let fresh = FlowActionHead::new("flow-head", FlowHead::new(&cfg, &fam, 6).unwrap(), 1);
    assert_ne!(fresh.predict(&req, &unipc).unwrap().values, chunk.values);
    // only the latest observation frame is read
    let mut two = obs.data().to_vec();
    let per_frame = cfg.latent_height * cfg.latent_width;
    for c in 0..cfg.latent_channels {
        for x in &mut two[c * 2 * per_frame..c * 2 * per_frame + per_frame] {
            *x += 1.0;
        }
    }
    let obs2 = Array::new(obs.shape().to_vec(), two).unwrap();
    let same = head.predict(&FastRequest { observation: &obs2, ..req.clone() }, &unipc).unwrap();
    assert_eq!(same.values, chunk.values);
    // bad inputs are errors, not panics
    let wrong = observation(&FlowHeadConfig::for_config(&Config::tiny()), 1, 1);
    assert!(head.predict(&FastRequest { observation: &wrong, ..req.clone() }, &unipc).is_err());
    let long: Vec<StateVec> = vec![st.clone(); cfg.horizon + 1];
    assert!(head.predict(&FastRequest { prefix: &long, ..req.clone() }, &unipc).is_err());
}

#[test]
fn batched_chunks_equal_one_chunk_per_request() {
    let fam = family();
    let cfg = small_cfg(&fam);
    let head = FlowActionHead::new("flow-head", FlowHead::new(&cfg, &fam, 5).unwrap(), 1);
    let unipc = UniPcScheduler::new(5.0).unwrap();
    let txts: Vec<Array> = (0..2).map(|i| rand_array(&[3, cfg.text_dim], 9 + i)).collect();
    let obs: Vec<Array> = (0..5).map(|i| observation(&cfg, 1, 20 + i)).collect();
    let states: Vec<StateVec> = (0..5)
        .map(|i| {
            let mut s = state();
            s.values[0] += 0.25 * i as f32;
            if i == 4 {
                s.values[0] = f32::NAN;
            }
            s
        })
        .collect();
    let prefix: Vec<StateVec> = vec![state(); 2];
    for pre in [&[][..], &prefix[..]] {
        let reqs: Vec<FastRequest> = (0..5)
            .map(|i| FastRequest {
                observation: &obs[i],
                // request 3 sees two views: a group of its own
                view_mask: if i == 3 { ViewMask([true, true, false]) } else { ViewMask::ALL },
                state: &states[i],
                text: &txts[i % 2],
                guidance: None,
                prefix: pre,
                steps: 3,
                seed: 30 + i as u64,
            })
            .collect();
        let before = head.passes();
        let batched = head.predict_batch(&reqs, &unipc);
        assert_eq!(batched.len(), 5);
        // two groups ({0, 1, 2} and {3}; 4 is refused before any pass), one pass per step each
        assert_eq!(head.passes() - before, 2 * 3);
        for (i, (r, b)) in reqs.iter().zip(&batched).enumerate().take(4) {
            let one = head.predict(r, &unipc).unwrap();
            let b = b.as_ref().unwrap();
            let d = one.values.iter().zip(&b.values).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max);
            assert!(d < 1e-4, "request {i}: {d}");
            for (k, p) in pre.iter().enumerate() {
                assert_eq!(b.step(k), &p.values[..]);
            }
        }
        assert!(batched[4].is_err());
        assert_ne!(batched[0].as_ref().unwrap().values, batched[1].as_ref().unwrap().values);
    }
}

#[test]
fn padded_actions_do_not_reach_valid_outputs() {
    let fam = family();
    let cfg = small_cfg(&fam);
    let head = FlowHead::new(&cfg, &fam, 1).unwrap();
    let (b, h, valid) = (2, cfg.horizon, 5);
    let vv = [true; 3];
    let bt = batch(&cfg, b, 10);
    let base = run(&head, &bt, &vv, valid);
    // padded action values changed: valid rows identical bit-for-bit
    let mut other = Batch { action: perturb_rows(&bt.action, valid..h, 77), ..bt };
    let out = run(&head, &other, &vv, valid);
    assert_eq!(rows_of(&out, b, h, 0..valid), rows_of(&base, b, h, 0..valid));
    // padded timesteps changed too
    for i in 0..b {
        for k in valid..h {
            other.timesteps[i * h + k] = 999.0 - k as f32;
        }
    }
    let out = run(&head, &other, &vv, valid);
    assert_eq!(rows_of(&out, b, h, 0..valid), rows_of(&base, b, h, 0..valid));
    // a valid action does influence the others (non-causal chunk)
    let moved = Batch { action: perturb_rows(&other.action, valid - 1..valid, 78), ..other };
    let out = run(&head, &moved, &vv, valid);
    assert_ne!(rows_of(&out, b, h, 0..1), rows_of(&base, b, h, 0..1));
    // action_valid out of range is an error
    assert!(head
        .forward(
            &mut Graph::no_grad(&Cpu::new(1)),
            &FlowInputs {
                obs: moved.obs.clone(),
                view_valid: &vv,
                state: moved.state.clone(),
                action: moved.action.clone(),
                timesteps: &moved.timesteps,
                action_valid: h + 1,
                text: moved.text.clone(),
            }
        )
        .is_err());
}

#[test]
fn an_invalid_view_influences_nothing() {
    let fam = family();
    let cfg = small_cfg(&fam);
    let head = FlowHead::new(&cfg, &fam, 2).unwrap();
    let per_view = cfg.view_rows() * cfg.cols();
    assert_eq!(per_view, 4);
    let bt = batch(&cfg, 2, 20);
    let vv = [true, false, true];
    let base = run(&head, &bt, &vv, cfg.horizon);
    let bt2 = bt.clone();
    let other = Batch { obs: perturb_rows(&bt.obs, per_view..2 * per_view, 5), ..bt };
    assert_eq!(run(&head, &other, &vv, cfg.horizon), base);
    // … while the same view counts once it is valid, and a valid view's latents count
    assert_ne!(run(&head, &other, &[true; 3], cfg.horizon), run(&head, &bt2, &[true; 3], cfg.horizon));
    let moved = Batch { obs: perturb_rows(&other.obs, 0..per_view, 6), ..other };
    assert_ne!(run(&head, &moved, &vv, cfg.horizon), base);
    // through the plugin: the view mask drops the row
    let plugin = FlowActionHead::new("flow-head", head, 1);
    let st = state();
    let txt = rand_array(&[3, cfg.text_dim], 9);
    let obs = observation(&cfg, 1, 8);
    let mut data = obs.data().to_vec();
    let row0 = cfg.latent_height / cfg.views; // latent rows of a view
    for c in 0..cfg.latent_channels {
        for r in row0..2 * row0 {
            for x in &mut data[(c * cfg.latent_height + r) * cfg.latent_width..][..cfg.latent_width] {
                *x = -*x + 2.0;
            }
        }
    }
    let obs2 = Array::new(obs.shape().to_vec(), data).unwrap();
    let unipc = UniPcScheduler::new(5.0).unwrap();
    let req = FastRequest {
        observation: &obs,
        view_mask: ViewMask([true, false, true]),
        state: &st,
        text: &txt,
        guidance: None,
        prefix: &[],
        steps: 2,
        seed: 1,
    };
    let a = plugin.predict(&req, &unipc).unwrap();
    let b = plugin.predict(&FastRequest { observation: &obs2, ..req.clone() }, &unipc).unwrap();
    assert_eq!(a.values, b.values);
    let c =
        plugin.predict(&FastRequest { observation: &obs2, view_mask: ViewMask::ALL, ..req.clone() }, &unipc).unwrap();
    let d = plugin.predict(&FastRequest { view_mask: ViewMask::ALL, ..req }, &unipc).unwrap();
    assert_ne!(c.values, d.values);
}

/// A fixed flow-matching batch: clean chunk `x`, noise `ε`, per-sample σ, prefix `p` clean.
struct FmBatch {
    data: Batch,
    target: Tensor,
    mask: Tensor,
}

fn flow_matching_batch(cfg: &FlowHeadConfig, b: usize, p: usize) -> FmBatch {
    let h = cfg.horizon;
    let st = state();
    let mut rng = Rng::new(42);
    let mut action = Vec::with_capacity(b * h * 2 * A);
    let mut target = Vec::with_capacity(b * h * A);
    let mut mask = Vec::with_capacity(b * h * A);
    let mut ts = Vec::with_capacity(b * h);
    for i in 0..b {
        let sigma = 0.1 + 0.8 * (i as f32 + 0.5) / b as f32;
        for k in 0..h {
            let s = if k < p { 0.0 } else { sigma };
            ts.push(1000.0 * s);
            let mut noised = vec![0.0; A];
            for (j, n) in noised.iter_mut().enumerate() {
                // a smooth clean trajectory per sample
                let x = ((k as f32 + 1.0) * 0.3 + j as f32 * 0.1 + i as f32).sin();
                let e = rng.normal() as f32;
                *n = (1.0 - s) * x + s * e;
                target.push(e - x);
                mask.push(if k >= p && st.mask.get(j) { 1.0 } else { 0.0 });
            }
            zima_models::models::tokens::vector_token(&noised, st.mask, &mut action);
        }
    }
    let mut bt = batch(cfg, b, 50);
    bt.action = Tensor::from_vec(action, &[b, h, 2 * A]).unwrap();
    bt.timesteps = ts;
    let mut state_tok = Vec::new();
    for _ in 0..b {
        zima_models::models::tokens::vector_token(&st.values, st.mask, &mut state_tok);
    }
    bt.state = Tensor::from_vec(state_tok, &[b, 1, 2 * A]).unwrap();
    FmBatch {
        data: bt,
        target: Tensor::from_vec(target, &[b, h, A]).unwrap(),
        mask: Tensor::from_vec(mask, &[b, h, A]).unwrap(),
    }
}

#[test]
fn forty_adamw_steps_reduce_the_flow_matching_loss() {
    let fam = family();
    let cfg = small_cfg(&fam);
    let mut head = FlowHead::new(&cfg, &fam, 3).unwrap();
    let fm = flow_matching_batch(&cfg, 4, 2);
    let cpu = Cpu::new(2);
    let mut opt = AdamW::new(AdamWConfig { lr: 2e-3, ..AdamWConfig::default() });
    let vv = [true, true, false];
    let mut losses = Vec::new();
    for _ in 0..40 {
        head.store_mut().zero_grad();
        let mut g = Graph::new(&cpu);
        let inp = FlowInputs {
            obs: fm.data.obs.clone(),
            view_valid: &vv,
            state: fm.data.state.clone(),
            action: fm.data.action.clone(),
            timesteps: &fm.data.timesteps,
            action_valid: cfg.horizon,
            text: fm.data.text.clone(),
        };
        let v = head.forward(&mut g, &inp).unwrap();
        let t = g.constant("target", fm.target.clone()).unwrap();
        let loss = g.masked_mse(v, t, &fm.mask).unwrap();
        losses.push(g.value(loss).unwrap().item().unwrap());
        g.backward(loss, head.store_mut()).unwrap();
        opt.step(head.store_mut(), 2e-3).unwrap();
    }
    let (first, last) = (losses[0], *losses.last().unwrap());
    eprintln!("flow-matching loss: {first:.4} → {last:.4}");
    assert!(losses.iter().all(|l| l.is_finite()));
    assert!(last < 0.5 * first, "loss {first} → {last} did not drop clearly: {losses:?}");
}

#[test]
fn checkpoint_round_trip_and_strict_load() {
    let fam = family();
    let cfg = small_cfg(&fam);
    let dir = std::env::temp_dir().join(format!("zima-flow-head-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("flow.safetensors");
    let head = FlowHead::new(&cfg, &fam, 11).unwrap();
    head.save(&path).unwrap();
    let loaded = FlowHead::load(&path).unwrap();
    assert_eq!(loaded.config(), &cfg);
    assert_eq!(loaded.family(), &fam);
    let bt = batch(&cfg, 2, 30);
    assert_eq!(run(&loaded, &bt, &[true; 3], 6), run(&head, &bt, &[true; 3], 6));
    // the plugin predicts the same chunk
    let st = state();
    let txt = rand_array(&[3, cfg.text_dim], 9);
    let obs = observation(&cfg, 1, 8);
    let req = FastRequest {
        observation: &obs,
        view_mask: ViewMask::ALL,
        state: &st,
        text: &txt,
        guidance: None,
        prefix: &[],
        steps: 2,
        seed: 7,
    };
    let unipc = UniPcScheduler::new(5.0).unwrap();
    let a = FlowActionHead::new("a", head, 1).predict(&req, &unipc).unwrap();
    let b = FlowActionHead::new("b", loaded, 1).predict(&req, &unipc).unwrap();
    assert_eq!(a.values, b.values);

    // a missing key fails naming it
    let file = load_safetensors(&path).unwrap();
    let missing = "blocks.1.cross_attn.k.weight";
    let kept: Vec<(String, Tensor)> =
        file.tensors.iter().filter(|(k, _)| k.as_str() != missing).map(|(k, v)| (k.clone(), v.clone())).collect();
    let bad = dir.join("missing.safetensors");
    save_safetensors(&bad, &kept, DType::F32, Some(file.metadata.clone())).unwrap();
    let e = FlowHead::load(&bad).unwrap_err().to_string();
    assert!(e.contains(missing), "{e}");
    // an extra key fails naming it
    let mut extra = kept.clone();
    extra.push((missing.into(), file.get(missing).unwrap().clone()));
    extra.push(("blocks.9.ffn.0.weight".into(), Tensor::zeros(&[2, 2])));
    let bad = dir.join("extra.safetensors");
    save_safetensors(&bad, &extra, DType::F32, Some(file.metadata.clone())).unwrap();
    let e = FlowHead::load(&bad).unwrap_err().to_string();
    assert!(e.contains("blocks.9.ffn.0.weight"), "{e}");
    // another format is refused, naming it
    let mut meta = file.metadata.clone();
    meta.insert("format".into(), "zima.fast_dit.v1".into());
    let bad = dir.join("format.safetensors");
    let all: Vec<(String, Tensor)> = file.tensors.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    save_safetensors(&bad, &all, DType::F32, Some(meta)).unwrap();
    let e = FlowHead::load(&bad).unwrap_err().to_string();
    assert!(e.contains("format") && e.contains("zima.fast_dit.v1"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

// ----------------------------------------------------------------------------- parity

fn fixture() -> TensorFile {
    let f = load_safetensors(FIXTURE).expect("fixture missing");
    let v = f.metadata.get("version").cloned().unwrap_or_default();
    assert_eq!(
        v, FIXTURE_VERSION,
        "fixture version {v} != {FIXTURE_VERSION}: regenerate with `python zima-models/parity/flow_head_twin.py fixture {FIXTURE}`"
    );
    f
}

fn get<'a>(f: &'a TensorFile, name: &str) -> &'a Tensor {
    f.get(name).unwrap_or_else(|e| panic!("{e}"))
}

fn max_abs(t: &Tensor) -> f32 {
    t.to_vec().iter().fold(0.0f32, |m, v| m.max(v.abs()))
}

#[test]
fn forward_loss_and_gradients_match_torch() {
    let f = fixture();
    let cfg: FlowHeadConfig = serde_json::from_str(&f.metadata["config"]).unwrap();
    let case: serde_json::Value = serde_json::from_str(&f.metadata["case"]).unwrap();
    let fam = family();
    assert_eq!(
        cfg,
        FlowHeadConfig { dim: 16, heads: 2, layers: 2, ffn_dim: 32, freq_dim: 16, ..FlowHeadConfig::for_config(&fam) }
    );
    let mut head = FlowHead::new(&cfg, &fam, 0).unwrap();
    // strict: every parameter present with its shape, no extra keys
    let weights = TensorFile {
        tensors: f
            .tensors
            .iter()
            .filter_map(|(k, v)| k.strip_prefix("w.").map(|n| (n.to_string(), v.clone())))
            .collect::<BTreeMap<_, _>>(),
        metadata: Default::default(),
        source: format!("{FIXTURE}[w.*]"),
    };
    head.store_mut().load_from(&weights, false).unwrap();
    let view_valid: Vec<bool> = case["view_valid"].as_array().unwrap().iter().map(|v| v.as_bool().unwrap()).collect();
    let action_valid = case["action_valid"].as_u64().unwrap() as usize;
    let ts = get(&f, "in.timesteps").to_vec();
    let cpu = Cpu::new(2);
    let mut g = Graph::new(&cpu);
    let inp = FlowInputs {
        obs: get(&f, "in.obs").clone(),
        view_valid: &view_valid,
        state: get(&f, "in.state").clone(),
        action: get(&f, "in.action").clone(),
        timesteps: &ts,
        action_valid,
        text: get(&f, "in.text").clone(),
    };
    let v = head.forward(&mut g, &inp).unwrap();
    let want = get(&f, "out.velocity");
    let got = g.value(v).unwrap().clone();
    assert_eq!(got.shape(), want.shape());
    let err = got.max_abs_diff(want).unwrap();
    let scale = max_abs(want).max(1.0);
    assert!(err <= OUT_RTOL * scale, "velocity: max |Δ| = {err:e} > {OUT_RTOL:e}·{scale}");
    eprintln!("velocity: max |Δ| = {err:e} ({:e} of its scale)", err / scale);
    let t = g.constant("target", get(&f, "in.target").clone()).unwrap();
    let loss = g.masked_mse(v, t, get(&f, "in.loss_mask")).unwrap();
    let l = g.value(loss).unwrap().item().unwrap();
    let lw = get(&f, "out.loss").to_vec()[0];
    assert!((l - lw).abs() <= LOSS_RTOL * lw.abs().max(1.0), "loss: rust {l} vs torch {lw}");
    eprintln!("loss: rust {l} torch {lw} |Δ| = {:e}", (l - lw).abs());
    head.store_mut().zero_grad();
    g.backward(loss, head.store_mut()).unwrap();
    let store = head.store();
    let (mut n, mut worst, mut worst_name) = (0, 0.0f32, String::new());
    for id in store.ids().collect::<Vec<_>>() {
        let name = store.name(id).unwrap().to_string();
        let want = get(&f, &format!("grad.{name}"));
        let got = store.grad_tensor(id).unwrap_or_else(|| panic!("{name}: no gradient"));
        assert_eq!(got.shape(), want.shape(), "grad.{name}: shape");
        let scale = max_abs(want);
        let err = got.max_abs_diff(want).unwrap();
        assert!(err <= GRAD_RTOL * scale + 1e-8, "grad.{name}: max |Δ| = {err:e} (max |g| {scale:e})");
        let rel = err / scale.max(1e-12);
        if rel >= worst {
            worst = rel;
            worst_name = name;
        }
        n += 1;
    }
    let in_file = f.tensors.keys().filter(|k| k.starts_with("grad.")).count();
    assert_eq!(n, in_file, "every fixture gradient is a parameter");
    eprintln!("gradients: {n} tensors, worst {worst_name} at {worst:e} of its scale");
}

/// The plugin wiring itself: `Arc<dyn ActionHead>` holds either head.
#[test]
fn is_an_action_head_object() {
    let fam = family();
    let head: Arc<dyn ActionHead> =
        Arc::new(FlowActionHead::new("flow-head", FlowHead::new(&small_cfg(&fam), &fam, 0).unwrap(), 1));
    assert_eq!(head.name(), "flow-head");
    assert!(!head.uses_guidance());
}
