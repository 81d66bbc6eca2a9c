//! Parity with the PyTorch twin (`zima-models/parity/engine_block_twin.py`): a 2-layer Wan-style
//! DiT block stack at a tiny size. Every tensor of the fixture is compared:
//!
//! | what | tolerance (stated) |
//! |---|---|
//! | output `y`, loss | `|a − b| ≤ 1e-5 + 1e-4·|b|` |
//! | every parameter gradient | `max|a − b| ≤ 1e-5 + 1e-3·max|b|` per tensor |
//! | parameters after 3 AdamW steps (clip 1.0) | `|a − b| ≤ 2e-5 + 1e-4·|b|` |
//!
//! Regenerate the fixture (needs PyTorch) with
//! `python zima-models/parity/engine_block_twin.py fixture zima-models/tests/fixtures/engine_block_v1.safetensors`.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;

use zima_models::engine::blocks::{BlockInputs, DitStack, DitStackConfig};
use zima_models::engine::io::{load_safetensors, TensorFile};
use zima_models::engine::optim::{clip_grad_norm, AdamW, AdamWConfig};
use zima_models::engine::{AttnMask, Cpu, Graph, ParamStore, Rng, Rope3d, Tensor, Var};

const FIXTURE_VERSION: &str = "1";
const FIXTURE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/engine_block_v1.safetensors");

fn fixture() -> TensorFile {
    let f = load_safetensors(FIXTURE).expect("fixture missing");
    let v = f.metadata.get("version").cloned().unwrap_or_default();
    assert_eq!(
        v, FIXTURE_VERSION,
        "fixture version {v} != {FIXTURE_VERSION}: regenerate with `python zima-models/parity/engine_block_twin.py fixture {FIXTURE}`"
    );
    f
}

fn prefixed(f: &TensorFile, prefix: &str) -> TensorFile {
    let tensors: BTreeMap<String, Tensor> =
        f.tensors.iter().filter_map(|(k, v)| k.strip_prefix(prefix).map(|n| (n.to_string(), v.clone()))).collect();
    TensorFile { tensors, metadata: f.metadata.clone(), source: format!("{}[{prefix}*]", f.source) }
}

fn close(name: &str, a: &Tensor, b: &Tensor, atol: f32, rtol: f32) -> f32 {
    assert_eq!(a.shape(), b.shape(), "{name}: shape");
    let (av, bv) = (a.to_vec(), b.to_vec());
    for (i, (x, y)) in av.iter().zip(&bv).enumerate() {
        assert!((x - y).abs() <= atol + rtol * y.abs(), "{name}[{i}]: rust {x} vs torch {y}");
    }
    a.max_abs_diff(b).unwrap_or(f32::INFINITY)
}

struct Setup {
    store: ParamStore,
    model: DitStack,
    f: TensorFile,
    rope: Rope3d,
    smask: AttnMask,
}

fn setup() -> Setup {
    let f = fixture();
    let mut store = ParamStore::new();
    let model = DitStack::init(&mut store, DitStackConfig::tiny(), &mut Rng::new(0)).unwrap();
    // strict load: every parameter present with its shape, no extra keys
    store.load_from(&prefixed(&f, "w."), false).unwrap();
    let pos = f.get("in.positions").unwrap().to_vec();
    let pos: Vec<[f32; 3]> = pos.chunks(3).map(|c| [c[0], c[1], c[2]]).collect();
    let rope = Rope3d::new(&pos, 12, 10000.0).unwrap();
    let block: Vec<u32> = f.get("in.block").unwrap().to_vec().iter().map(|v| *v as u32).collect();
    let smask = AttnMask::block_causal(block.clone(), block).unwrap();
    Setup { store, model, f, rope, smask }
}

/// The fixture's forward pass and loss on `g`: (y, loss).
fn forward_loss(s: &Setup, g: &mut Graph) -> (Var, Var) {
    let x = g.constant("x", s.f.get("in.x").unwrap().clone()).unwrap();
    let ctx = g.constant("context", s.f.get("in.context").unwrap().clone()).unwrap();
    let t = s.f.get("in.t").unwrap().to_vec();
    let cmask = AttnMask::None;
    let inp = BlockInputs { rope: &s.rope, self_mask: &s.smask, cross_mask: &cmask };
    let y = s.model.forward(g, &s.store, x, &t, ctx, &inp).unwrap();
    let target = g.constant("target", s.f.get("in.target").unwrap().clone()).unwrap();
    let loss = g.masked_mse(y, target, s.f.get("in.mask").unwrap()).unwrap();
    (y, loss)
}

/// Forward + loss + backward; returns (y, loss).
fn step(s: &mut Setup, cpu: &Cpu) -> (Tensor, f32) {
    let mut g = Graph::new(cpu);
    let (y, loss) = forward_loss(s, &mut g);
    let yv = g.value(y).unwrap().clone();
    let lv = g.value(loss).unwrap().item().unwrap();
    g.backward(loss, &mut s.store).unwrap();
    (yv, lv)
}

#[test]
fn forward_loss_gradients_and_adamw_match_torch() {
    let cpu = Cpu::new(2);
    let mut s = setup();
    s.store.zero_grad();
    let (y, loss) = step(&mut s, &cpu);
    let ey = close("out.y", &y, s.f.get("out.y").unwrap(), 1e-5, 1e-4);
    eprintln!("max |Δy| = {ey:e}");
    let tl = s.f.get("out.loss").unwrap().to_vec()[0];
    assert!((loss - tl).abs() <= 1e-5 + 1e-4 * tl.abs(), "loss {loss} vs torch {tl}");
    let mut checked = 0;
    let mut worst = 0.0f32;
    for id in s.store.ids().collect::<Vec<_>>() {
        let name = s.store.name(id).unwrap().to_string();
        let want = s.f.get(&format!("grad.{name}")).unwrap();
        let got = s.store.grad_tensor(id).unwrap();
        let scale = want.to_vec().iter().fold(0.0f32, |m, v| m.max(v.abs()));
        let err = got.max_abs_diff(want).unwrap();
        assert!(err <= 1e-5 + 1e-3 * scale, "grad.{name}: max err {err} (max |g| {scale})");
        worst = worst.max(err / scale.max(1e-12));
        checked += 1;
    }
    assert_eq!(checked, s.f.tensors.keys().filter(|k| k.starts_with("grad.")).count());
    eprintln!("loss rust {loss} torch {tl}; worst relative grad error {worst:e} over {checked} tensors");
    // 3 AdamW steps with clipping, recomputing the gradient each step (torch recipe)
    let mut opt = AdamW::new(AdamWConfig { lr: 1e-3, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.01 });
    for _ in 0..3 {
        s.store.zero_grad();
        step(&mut s, &cpu);
        clip_grad_norm(&mut s.store, 1.0).unwrap();
        opt.step(&mut s.store, 1e-3).unwrap();
    }
    let mut worst = 0.0f32;
    for id in s.store.ids().collect::<Vec<_>>() {
        let name = s.store.name(id).unwrap().to_string();
        let e = close(
            &format!("step3.{name}"),
            s.store.value(id).unwrap(),
            s.f.get(&format!("step3.{name}")).unwrap(),
            2e-5,
            1e-4,
        );
        worst = worst.max(e);
    }
    eprintln!("after 3 AdamW steps: max |Δp| = {worst:e}");
}

#[test]
fn gradient_accumulation_and_freezing() {
    let cpu = Cpu::new(1);
    let mut s = setup();
    s.store.zero_grad();
    step(&mut s, &cpu);
    let once: Vec<f32> = s.store.grad_buckets().iter().flatten().copied().collect();
    step(&mut s, &cpu);
    let twice: Vec<f32> = s.store.grad_buckets().iter().flatten().copied().collect();
    for (a, b) in once.iter().zip(&twice) {
        assert!((2.0 * a - b).abs() <= 1e-5 + 1e-5 * b.abs());
    }
    // freezing the first block: no slot, no gradient, others unchanged
    let n = s.store.freeze_prefix("blocks.0.", true);
    assert!(n > 0);
    s.store.zero_grad();
    step(&mut s, &cpu);
    for id in s.store.ids().collect::<Vec<_>>() {
        let name = s.store.name(id).unwrap().to_string();
        if name.starts_with("blocks.0.") {
            assert!(s.store.grad(id).is_none(), "{name} is frozen but has a gradient");
        } else {
            let want = s.f.get(&format!("grad.{name}")).unwrap();
            let got = s.store.grad_tensor(id).unwrap();
            let scale = want.to_vec().iter().fold(0.0f32, |m, v| m.max(v.abs()));
            assert!(got.max_abs_diff(want).unwrap() <= 1e-5 + 1e-3 * scale, "{name}");
        }
    }
    let total: usize = s.store.grad_buckets().iter().map(|b| b.len()).sum();
    assert_eq!(total, s.store.trainable_numel());
}

/// `backward_observed` reports every trainable parameter once, and at that moment its
/// gradient is already the one the finished pass leaves (what lets an all-reduce start on it).
#[test]
fn an_observed_backward_reports_each_parameter_once_with_its_final_gradient() {
    let cpu = Cpu::new(1);
    let mut s = setup();
    s.store.zero_grad();
    let mut g = Graph::new(&cpu);
    let (_, loss) = forward_loss(&s, &mut g);
    let mut seen: Vec<(zima_models::engine::ParamId, Vec<f32>)> = Vec::new();
    g.backward_observed(loss, &mut s.store, &mut |id, st| seen.push((id, st.grad(id).unwrap().to_vec()))).unwrap();
    let mut ids: Vec<usize> = seen.iter().map(|(id, _)| id.index()).collect();
    ids.sort_unstable();
    ids.dedup();
    assert_eq!(ids.len(), seen.len(), "a parameter was reported twice");
    assert_eq!(ids.len(), s.store.len(), "every parameter of the stack reaches the loss");
    for (id, at_report) in &seen {
        assert_eq!(at_report.as_slice(), s.store.grad(*id).unwrap(), "{}", s.store.name(*id).unwrap());
    }
    // the pass accumulates what a plain backward does
    let observed: Vec<f32> = s.store.grad_buckets().iter().flatten().copied().collect();
    s.store.zero_grad();
    step(&mut s, &cpu);
    let plain: Vec<f32> = s.store.grad_buckets().iter().flatten().copied().collect();
    assert_eq!(observed, plain);
}
