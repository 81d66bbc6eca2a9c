//! Parity of the Slow and Fast DiTs (`tiny` preset) with their PyTorch twin
//! (`zima-models/parity/models_twin.py`, written from the documented rules). The twin computes
//! in float64 from the same float32 weights and inputs, so every difference below is the f32
//! error of the Rust computation.
//!
//! | what | tolerance (stated) |
//! |---|---|
//! | layout: RoPE positions, timesteps (σ·1000), patchified tokens, masks | exact |
//! | `FastDit::from_slow` vs the twin's interpolation, every parameter | `max|Δ| ≤ 1e-6·max(1, max|ref|)` |
//! | outputs (video / action velocity), exported K/V | `max|Δ| ≤ 1e-5·max(1, max|ref|)` per tensor |
//! | losses | `|Δ| ≤ 1e-5·max(1, |ref|)` |
//! | every parameter gradient | `max|Δ| ≤ 1e-4·max|ref| + 1e-8` per tensor |
//!
//! Regenerate the fixture (needs PyTorch) with
//! `python zima-models/parity/models_twin.py fixture zima-models/tests/fixtures/models_v1.safetensors`.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;

use zima_models::config::{Config, VideoPrediction};
use zima_models::engine::io::{load_safetensors, TensorFile};
use zima_models::engine::{Cpu, Graph, ParamStore, Tensor};
use zima_models::models::slow::layout_timesteps;
use zima_models::models::tokens;
use zima_models::models::{FastDit, FastGuidance, FastInputs, SlowDit, SlowInputs};
use zima_models::sequence::{SequenceLayout, Stream};

const FIXTURE_VERSION: &str = "1";
const FIXTURE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/models_v1.safetensors");

const OUT_RTOL: f32 = 1e-5;
const LOSS_RTOL: f32 = 1e-5;
const GRAD_RTOL: f32 = 1e-4;
const INIT_RTOL: f32 = 1e-6;

fn fixture() -> TensorFile {
    let f = load_safetensors(FIXTURE).expect("fixture missing");
    let v = f.metadata.get("version").cloned().unwrap_or_default();
    assert_eq!(
        v, FIXTURE_VERSION,
        "fixture version {v} != {FIXTURE_VERSION}: regenerate with `python zima-models/parity/models_twin.py fixture {FIXTURE}`"
    );
    f
}

fn prefixed(f: &TensorFile, prefix: &str) -> TensorFile {
    let tensors: BTreeMap<String, Tensor> =
        f.tensors.iter().filter_map(|(k, v)| k.strip_prefix(prefix).map(|n| (n.to_string(), v.clone()))).collect();
    TensorFile { tensors, metadata: f.metadata.clone(), source: format!("{}[{prefix}*]", f.source) }
}

fn get<'a>(f: &'a TensorFile, name: &str) -> &'a Tensor {
    f.get(name).unwrap_or_else(|e| panic!("{e}"))
}

fn max_abs(t: &Tensor) -> f32 {
    t.to_vec().iter().fold(0.0f32, |m, v| m.max(v.abs()))
}

/// Worst-case record of one comparison kind.
#[derive(Default)]
struct Worst {
    abs: f32,
    rel: f32,
    what: String,
    n: usize,
}

impl Worst {
    fn note(&mut self, name: &str, abs: f32, rel: f32) {
        self.n += 1;
        if rel >= self.rel {
            self.abs = abs;
            self.rel = rel;
            self.what = name.to_string();
        }
    }
    fn report(&self, kind: &str) {
        eprintln!(
            "{kind}: {} tensors, worst {} max|Δ| = {:e} ({:e} of its scale)",
            self.n, self.what, self.abs, self.rel
        );
    }
}

/// Assert `max|a − b| ≤ rtol·max(1, max|b|)` and record the error.
fn close_out(w: &mut Worst, name: &str, a: &Tensor, b: &Tensor, rtol: f32) {
    assert_eq!(a.shape(), b.shape(), "{name}: shape");
    let err = a.max_abs_diff(b).unwrap();
    let scale = max_abs(b).max(1.0);
    assert!(
        err <= rtol * scale,
        "{name}: max |rust − torch| = {err:e} > {rtol:e}·{scale} (first values rust {:?} torch {:?})",
        &a.to_vec()[..4.min(a.numel())],
        &b.to_vec()[..4.min(b.numel())]
    );
    w.note(name, err, err / scale);
}

/// Every gradient of `store` against `{prefix}{name}`; all fixture gradients are checked.
fn check_grads(f: &TensorFile, store: &ParamStore, prefix: &str) -> Worst {
    let mut w = Worst::default();
    for id in store.ids().collect::<Vec<_>>() {
        let name = store.name(id).unwrap().to_string();
        let want = get(f, &format!("{prefix}{name}"));
        let got = store.grad_tensor(id).unwrap_or_else(|| panic!("{name}: no gradient"));
        assert_eq!(got.shape(), want.shape(), "{prefix}{name}: shape");
        let scale = max_abs(want);
        let err = got.max_abs_diff(want).unwrap();
        assert!(err <= GRAD_RTOL * scale + 1e-8, "{prefix}{name}: max |Δ| = {err:e} (max |g| {scale:e})");
        w.note(&name, err, err / scale.max(1e-12));
    }
    let in_file = f.tensors.keys().filter(|k| k.starts_with(prefix)).count();
    assert_eq!(w.n, in_file, "{prefix}*: every fixture gradient is a parameter");
    w
}

fn positions_tensor(p: &[[f32; 3]]) -> Tensor {
    Tensor::from_vec(p.iter().flatten().copied().collect(), &[p.len(), 3]).unwrap()
}

fn mask_tensor(dense: &[bool], tq: usize, tk: usize) -> Tensor {
    Tensor::from_vec(dense.iter().map(|&b| b as u8 as f32).collect(), &[tq, tk]).unwrap()
}

fn exact(name: &str, a: &Tensor, b: &Tensor) {
    assert_eq!(a.shape(), b.shape(), "{name}: shape");
    let d = a.max_abs_diff(b).unwrap();
    assert!(d == 0.0, "{name}: rust and twin differ (max |Δ| = {d:e})");
}

fn loss_close(name: &str, got: f32, want: f32) {
    assert!((got - want).abs() <= LOSS_RTOL * want.abs().max(1.0), "{name}: rust {got} vs torch {want}");
    eprintln!("{name}: rust {got} torch {want} |Δ| = {:e}", (got - want).abs());
}

fn slow_model(f: &TensorFile) -> SlowDit {
    let mut slow = SlowDit::new(&Config::tiny(), 0).unwrap();
    // strict: every parameter present with its shape, no extra keys
    slow.store_mut().load_from(&prefixed(f, "slow.w."), false).unwrap();
    slow
}

/// `[B·T]` timesteps of a layout from per-sample σ (`sigma_of(b, stream, block)`).
fn batch_timesteps(layout: &SequenceLayout, b: usize, sigma_of: impl Fn(usize, Stream, u32) -> f32) -> Vec<f32> {
    (0..b).flat_map(|i| layout_timesteps(layout, |s, blk| sigma_of(i, s, blk))).collect()
}

fn slow_inputs_check(f: &TensorFile, slow: &SlowDit, layout: &SequenceLayout) -> Vec<f32> {
    let cfg = slow.config();
    let b = 2;
    let t = layout.len();
    exact(
        "slow.layout.positions",
        &positions_tensor(&tokens::positions(layout, 0.0).unwrap()),
        get(f, "slow.layout.positions"),
    );
    let dense = layout.group_mask().unwrap().mask.to_dense(t, t);
    exact("slow.layout.mask", &mask_tensor(&dense, t, t), get(f, "slow.layout.mask"));
    // video tokens: the Rust patchify of the fixture's canvas latents
    let geo = slow.geometry();
    let lat = get(f, "slow.in.latents");
    let frames = lat.shape()[2];
    let per = lat.numel() / b;
    let mut toks = Vec::new();
    for i in 0..b {
        geo.patchify(&lat.to_vec()[i * per..(i + 1) * per], frames, 0..frames, &mut toks).unwrap();
    }
    let tv = layout.stream_len(Stream::Context) + layout.stream_len(Stream::Target);
    exact(
        "slow.in.video (patchify)",
        &Tensor::from_vec(toks, &[b, tv, geo.token_dim()]).unwrap(),
        get(f, "slow.in.video"),
    );
    // per-token timesteps from per-block σ: z_i and a_i share σ_i, clean tokens 0
    let sigma = get(f, "slow.in.sigma").to_vec();
    let k = cfg.video.chunks;
    let ts = batch_timesteps(layout, b, |i, s, blk| match s {
        Stream::Target | Stream::Action => sigma[i * k + blk as usize],
        _ => 0.0,
    });
    exact("slow.in.timesteps", &Tensor::from_vec(ts.clone(), &[b, t]).unwrap(), get(f, "slow.in.timesteps"));
    ts
}

fn slow_inputs<'a>(f: &TensorFile, layout: &'a SequenceLayout, ts: &'a [f32]) -> SlowInputs<'a> {
    SlowInputs {
        layout,
        video: get(f, "slow.in.video").clone(),
        state: Some(get(f, "slow.in.state").clone()),
        action: Some(get(f, "slow.in.action").clone()),
        timesteps: ts,
        text: get(f, "slow.in.text").clone(),
    }
}

#[test]
fn slow_forward_loss_gradients_match_torch() {
    let f = fixture();
    let cpu = Cpu::new(2);
    let mut slow = slow_model(&f);
    let layout = slow.training_layout(false, &[true; 3]).unwrap();
    let ts = slow_inputs_check(&f, &slow, &layout);
    let layers = slow.config().slow.layers;
    let mut g = Graph::new(&cpu);
    let pass = slow.forward(&mut g, &slow_inputs(&f, &layout, &ts), layers).unwrap();
    let mut w = Worst::default();
    close_out(&mut w, "slow.out.video", g.value(pass.video.unwrap()).unwrap(), get(&f, "slow.out.video"), OUT_RTOL);
    let action = pass.action.expect("action velocity");
    close_out(&mut w, "slow.out.action", g.value(action).unwrap(), get(&f, "slow.out.action"), OUT_RTOL);
    assert_eq!(pass.kv.len(), layers);
    for (l, (k, v)) in pass.kv.iter().enumerate() {
        close_out(
            &mut w,
            &format!("slow.out.k.{l}"),
            g.value(*k).unwrap(),
            get(&f, &format!("slow.out.k.{l}")),
            OUT_RTOL,
        );
        close_out(
            &mut w,
            &format!("slow.out.v.{l}"),
            g.value(*v).unwrap(),
            get(&f, &format!("slow.out.v.{l}")),
            OUT_RTOL,
        );
    }
    w.report("slow outputs + K/V");
    // loss: masked MSE on the target video tokens + masked MSE on the actions (slot mask)
    let vt = g.constant("video_target", get(&f, "slow.in.video_target").clone()).unwrap();
    let lv = g.masked_mse(pass.video.unwrap(), vt, get(&f, "slow.in.video_loss_mask")).unwrap();
    let at = g.constant("action_target", get(&f, "slow.in.action_target").clone()).unwrap();
    let la = g.masked_mse(action, at, get(&f, "slow.in.action_loss_mask")).unwrap();
    let loss = g.add(lv, la).unwrap();
    let lval = g.value(loss).unwrap().item().unwrap();
    loss_close("slow loss", lval, get(&f, "slow.out.loss").to_vec()[0]);
    slow.store_mut().zero_grad();
    g.backward(loss, slow.store_mut()).unwrap();
    check_grads(&f, slow.store(), "slow.grad.").report("slow gradients");
}

#[test]
fn slow_predicting_clean_targets_matches_torch() {
    let f = fixture();
    let cpu = Cpu::new(2);
    let mut cfg = Config::tiny();
    cfg.video_prediction = VideoPrediction::Clean;
    let mut slow = SlowDit::new(&cfg, 0).unwrap();
    slow.store_mut().load_from(&prefixed(&f, "slow.w."), false).unwrap();
    let layout = slow.training_layout(false, &[true; 3]).unwrap();
    let ts = slow_inputs_check(&f, &slow, &layout);
    let mut g = Graph::new(&cpu);
    let pass = slow.forward(&mut g, &slow_inputs(&f, &layout, &ts), 0).unwrap();
    let video = pass.video.unwrap();
    let mut w = Worst::default();
    close_out(&mut w, "slow.clean.out.video", g.value(video).unwrap(), get(&f, "slow.clean.out.video"), OUT_RTOL);
    w.report("slow clean-prediction velocity");
    let vt = g.constant("video_target", get(&f, "slow.in.video_target").clone()).unwrap();
    let lv = g.masked_mse(video, vt, get(&f, "slow.in.video_loss_mask")).unwrap();
    let at = g.constant("action_target", get(&f, "slow.in.action_target").clone()).unwrap();
    let la = g.masked_mse(pass.action.unwrap(), at, get(&f, "slow.in.action_loss_mask")).unwrap();
    let loss = g.add(lv, la).unwrap();
    loss_close("slow clean loss", g.value(loss).unwrap().item().unwrap(), get(&f, "slow.clean.out.loss").to_vec()[0]);
    slow.store_mut().zero_grad();
    g.backward(loss, slow.store_mut()).unwrap();
    check_grads(&f, slow.store(), "slow.clean.grad.").report("slow clean-prediction gradients");
}

#[test]
fn slow_with_a_padded_view_matches_torch() {
    let f = fixture();
    let cpu = Cpu::new(2);
    let slow = slow_model(&f);
    let layout = slow.training_layout(false, &[true, false, true]).unwrap();
    let t = layout.len();
    let dense = layout.group_mask().unwrap().mask.to_dense(t, t);
    exact("slow.pad.layout.mask", &mask_tensor(&dense, t, t), get(&f, "slow.pad.layout.mask"));
    // the loss mask of the twin = the target video tokens that are valid queries
    let valid = layout.query_valid();
    let runs = tokens::runs(&layout, |s| s == Stream::Target);
    let vmask: Vec<f32> = runs.iter().flat_map(|&(s, l)| s..s + l).map(|i| valid[i] as u8 as f32).collect();
    let tv = vmask.len();
    let vmask: Vec<f32> = vmask.iter().cycle().take(2 * tv).copied().collect();
    let vmask = Tensor::from_vec(vmask, &[2, tv, 1]).unwrap();
    exact("slow.pad.in.video_loss_mask", &vmask, get(&f, "slow.pad.in.video_loss_mask"));
    let ts = get(&f, "slow.in.timesteps").to_vec();
    let mut g = Graph::no_grad(&cpu);
    let pass = slow.forward(&mut g, &slow_inputs(&f, &layout, &ts), 1).unwrap();
    let mut w = Worst::default();
    close_out(
        &mut w,
        "slow.pad.out.video",
        g.value(pass.video.unwrap()).unwrap(),
        get(&f, "slow.pad.out.video"),
        OUT_RTOL,
    );
    let action = pass.action.unwrap();
    close_out(&mut w, "slow.pad.out.action", g.value(action).unwrap(), get(&f, "slow.pad.out.action"), OUT_RTOL);
    close_out(&mut w, "slow.pad.out.k.0", g.value(pass.kv[0].0).unwrap(), get(&f, "slow.pad.out.k.0"), OUT_RTOL);
    w.report("slow (view 1 padded) outputs");
    let vt = g.constant("video_target", get(&f, "slow.in.video_target").clone()).unwrap();
    let lv = g.masked_mse(pass.video.unwrap(), vt, &vmask).unwrap();
    let at = g.constant("action_target", get(&f, "slow.in.action_target").clone()).unwrap();
    let la = g.masked_mse(action, at, get(&f, "slow.in.action_loss_mask")).unwrap();
    let loss = g.add(lv, la).unwrap();
    loss_close(
        "slow (padded view) loss",
        g.value(loss).unwrap().item().unwrap(),
        get(&f, "slow.pad.out.loss").to_vec()[0],
    );
}

#[test]
fn fast_from_slow_forward_loss_gradients_match_torch() {
    let f = fixture();
    let cpu = Cpu::new(2);
    let slow = slow_model(&f);
    let cfg = slow.config().clone();
    // initialisation from Slow: every parameter, against the twin's interpolation
    let mut fast = FastDit::from_slow(&slow).unwrap();
    let mut w = Worst::default();
    for id in fast.store().ids().collect::<Vec<_>>() {
        let name = fast.store().name(id).unwrap().to_string();
        close_out(&mut w, &name, fast.store().value(id).unwrap(), get(&f, &format!("fast.init.{name}")), INIT_RTOL);
    }
    assert_eq!(w.n, f.tensors.keys().filter(|k| k.starts_with("fast.init.")).count());
    w.report("FastDit::from_slow");
    // run on exactly the twin's (f32-rounded) initial weights
    fast.store_mut().load_from(&prefixed(&f, "fast.init."), false).unwrap();
    // layout: prefix p = 2 clean, RTC offset δ = 1 (last action padded)
    let (b, h, p, delta) = (2usize, cfg.action.horizon, 2usize, 1usize);
    let layout = fast.layout(h - delta, &[true; 3]).unwrap();
    let t = layout.len();
    let span = (cfg.video.chunks * cfg.video.latent_frames_per_chunk()) as f32;
    exact(
        "fast.layout.positions",
        &positions_tensor(&tokens::positions(&layout, span).unwrap()),
        get(&f, "fast.layout.positions"),
    );
    // guidance: the Slow fixture's exported layer-l K/V of the training layout's video tokens
    let slow_layout = slow.training_layout(false, &[true; 3]).unwrap();
    let spos = tokens::positions(&slow_layout, 0.0).unwrap();
    let gpos: Vec<[f32; 3]> =
        tokens::runs(&slow_layout, Stream::is_video).into_iter().flat_map(|(s, l)| s..s + l).map(|i| spos[i]).collect();
    exact("fast.guidance.positions", &positions_tensor(&gpos), get(&f, "fast.guidance.positions"));
    let gvalid = slow_layout.video_token_validity();
    exact(
        "fast.guidance.valid",
        &Tensor::from_vec(gvalid.iter().map(|&v| v as u8 as f32).collect(), &[gvalid.len()]).unwrap(),
        get(&f, "fast.guidance.valid"),
    );
    let tk = t + gvalid.len();
    let dense = layout.fast_mask_with_guidance(&gvalid).unwrap().mask.to_dense(t, tk);
    exact("fast.layout.mask", &mask_tensor(&dense, t, tk), get(&f, "fast.layout.mask"));
    let guidance = FastGuidance {
        layers: (0..cfg.guidance_layers)
            .map(|l| (get(&f, &format!("slow.out.k.{l}")).clone(), get(&f, &format!("slow.out.v.{l}")).clone()))
            .collect(),
        positions: gpos,
        valid: gvalid,
    };
    // timesteps: σ on the action tokens but 0 on the clean prefix, obs and state
    let sigma = get(&f, "fast.in.sigma").to_vec();
    let mut ts = batch_timesteps(&layout, b, |i, s, _| if s == Stream::Action { sigma[i] } else { 0.0 });
    let a0 = layout.offsets()[2];
    for i in 0..b {
        for v in &mut ts[i * t + a0..i * t + a0 + p] {
            *v = 0.0;
        }
    }
    exact("fast.in.timesteps", &Tensor::from_vec(ts.clone(), &[b, t]).unwrap(), get(&f, "fast.in.timesteps"));
    let inp = FastInputs {
        layout: &layout,
        obs: get(&f, "fast.in.obs").clone(),
        state: get(&f, "fast.in.state").clone(),
        action: get(&f, "fast.in.action").clone(),
        timesteps: &ts,
        text: get(&f, "fast.in.text").clone(),
    };
    let mut g = Graph::new(&cpu);
    let vel = fast.forward(&mut g, &inp, Some(&guidance)).unwrap();
    let mut w = Worst::default();
    close_out(&mut w, "fast.out.action", g.value(vel).unwrap(), get(&f, "fast.out.action"), OUT_RTOL);
    w.report("fast output");
    let target = g.constant("target", get(&f, "fast.in.target").clone()).unwrap();
    let loss = g.masked_mse(vel, target, get(&f, "fast.in.loss_mask")).unwrap();
    loss_close("fast loss", g.value(loss).unwrap().item().unwrap(), get(&f, "fast.out.loss").to_vec()[0]);
    fast.store_mut().zero_grad();
    g.backward(loss, fast.store_mut()).unwrap();
    check_grads(&f, fast.store(), "fast.grad.").report("fast gradients (incl. guidance adapters)");
}
