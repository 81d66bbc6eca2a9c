//! wgpu forward = CPU forward, op by op and for the DiT block stack (run on lavapipe in CI:
//! `apt-get install mesa-vulkan-drivers libvulkan1`, then
//! `cargo test -p zima-models --features gpu --test engine_gpu`).
//!
//! Without an adapter the tests skip with a message, except under `CI=true`, where they fail.
//! Tolerance (stated): `|gpu − cpu| ≤ 2e-4 + 2e-4·|cpu|` per element for single ops,
//! `≤ 1e-3 + 1e-3·|cpu|` for the whole 2-layer stack.
#![cfg(feature = "gpu")]
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::type_complexity)]

use zima_models::engine::blocks::{BlockInputs, DitStack, DitStackConfig, ForwardOps};
use zima_models::engine::gpu::{GpuDevice, GpuGraph, GpuWeights};
use zima_models::engine::{AttnMask, Cpu, Graph, ParamStore, Rng, Rope3d, Tensor, Var};

fn device() -> Option<GpuDevice> {
    match GpuDevice::new() {
        Ok(d) => {
            eprintln!("gpu adapter: {}", d.info());
            Some(d)
        }
        Err(e) => {
            if std::env::var("CI").map(|v| v == "true" || v == "1").unwrap_or(false) {
                panic!("CI=true but no GPU adapter: {e}");
            }
            eprintln!("SKIPPED: no GPU adapter ({e})");
            None
        }
    }
}

fn close(name: &str, gpu: &Tensor, cpu: &Tensor, atol: f32, rtol: f32) {
    assert_eq!(gpu.shape(), cpu.shape(), "{name}: shape");
    for (i, (a, b)) in gpu.to_vec().iter().zip(cpu.to_vec()).enumerate() {
        assert!((a - b).abs() <= atol + rtol * b.abs(), "{name}[{i}]: gpu {a} vs cpu {b}");
    }
}

fn rn(shape: &[usize], seed: u64) -> Tensor {
    Tensor::randn(shape, 1.0, &mut Rng::new(seed))
}

/// Run `f` on the CPU tape and on the GPU with the same inputs and compare.
fn same(
    dev: &GpuDevice,
    name: &str,
    inputs: &[Tensor],
    f: &dyn Fn(&mut dyn ForwardOps, &[Var]) -> zima_models::engine::Result<Var>,
) {
    let cpu = Cpu::new(1);
    let mut g = Graph::no_grad(&cpu);
    let vs: Vec<Var> = inputs.iter().map(|t| g.constant("in", t.clone()).unwrap()).collect();
    let y = f(&mut g, &vs).unwrap();
    let want = g.value(y).unwrap().clone();
    let w = GpuWeights::default();
    let mut gg = GpuGraph::new(dev, &w);
    let vs: Vec<Var> = inputs.iter().map(|t| gg.constant("in", t.clone()).unwrap()).collect();
    let y = f(&mut gg, &vs).unwrap();
    close(name, &gg.value(y).unwrap(), &want, 2e-4, 2e-4);
}

#[test]
fn every_forward_op_matches_cpu() {
    let Some(dev) = device() else { return };
    same(&dev, "linear", &[rn(&[2, 37, 20], 1), rn(&[19, 20], 2), rn(&[19], 3)], &|g, v| {
        g.linear(v[0], v[1], Some(v[2]))
    });
    same(&dev, "linear nobias", &[rn(&[5, 20], 1), rn(&[3, 20], 2)], &|g, v| g.linear(v[0], v[1], None));
    same(&dev, "add broadcast", &[rn(&[2, 3, 6, 4], 4), rn(&[1, 1, 6, 4], 5)], &|g, v| g.add(v[0], v[1]));
    same(&dev, "layer_norm affine", &[rn(&[3, 5, 300], 6), rn(&[300], 7), rn(&[300], 8)], &|g, v| {
        g.layer_norm(v[0], Some(v[1]), Some(v[2]), 1e-6)
    });
    same(&dev, "layer_norm", &[rn(&[4, 24], 9)], &|g, v| g.layer_norm(v[0], None, None, 1e-6));
    same(&dev, "rms_norm", &[rn(&[4, 24], 10), rn(&[24], 11)], &|g, v| g.rms_norm(v[0], Some(v[1]), 1e-6));
    same(&dev, "gelu", &[rn(&[1000], 12)], &|g, v| g.gelu_tanh(v[0]));
    same(&dev, "silu", &[rn(&[1000], 13)], &|g, v| g.silu(v[0]));
    same(&dev, "modulate", &[rn(&[2, 5, 8], 14), rn(&[2, 5, 8], 15), rn(&[2, 5, 8], 16)], &|g, v| {
        g.modulate(v[0], v[1], v[2])
    });
    same(&dev, "modulate per-sample", &[rn(&[2, 5, 8], 14), rn(&[2, 1, 8], 15), rn(&[2, 1, 8], 16)], &|g, v| {
        g.modulate(v[0], v[1], v[2])
    });
    same(&dev, "gated_add", &[rn(&[2, 5, 8], 17), rn(&[2, 1, 8], 18), rn(&[2, 5, 8], 19)], &|g, v| {
        g.gated_add(v[0], v[1], v[2])
    });
    same(&dev, "adaln_chunk", &[rn(&[2, 5, 6, 8], 28), rn(&[1, 6, 8], 29)], &|g, v| g.adaln_chunk(v[0], v[1], 3));
    same(&dev, "narrow", &[rn(&[2, 5, 6, 3], 20)], &|g, v| g.narrow(v[0], 2, 4, 1));
    let rope = Rope3d::new(&Rope3d::grid_positions(2, 3, 2), 12, 10000.0).unwrap();
    same(&dev, "rope", &[rn(&[2, 12, 24], 21)], &move |g, v| g.rope(v[0], 2, &rope));
    let qb: Vec<u32> = (0..70).map(|i| (i / 20) as u32).collect();
    let bc = AttnMask::block_causal(qb.clone(), qb).unwrap();
    same(
        &dev,
        "attention block-causal",
        &[rn(&[2, 70, 16], 22), rn(&[2, 70, 16], 23), rn(&[2, 70, 16], 24)],
        &move |g, v| g.attention(v[0], v[1], v[2], 2, &bc, None),
    );
    let mut rng = Rng::new(5);
    let dense = AttnMask::dense((0..6 * 9).map(|_| rng.uniform() < 0.5).collect(), 6, 9).unwrap();
    same(
        &dev,
        "attention dense cross-source",
        &[rn(&[2, 6, 16], 25), rn(&[2, 9, 16], 26), rn(&[2, 9, 16], 27)],
        &move |g, v| g.attention(v[0], v[1], v[2], 4, &dense, Some(0.3)),
    );
}

#[test]
fn gpu_only_ops_match_cpu() {
    let Some(dev) = device() else { return };
    let cpu = Cpu::new(1);
    let w = GpuWeights::default();
    let (a, b) = (rn(&[3, 4, 5], 30), rn(&[3, 5, 2], 31));
    for (ta, tb) in [(false, false), (true, true)] {
        let (a, b) = (
            if ta { a.transpose(1, 2).unwrap().contiguous() } else { a.clone() },
            if tb { b.transpose(1, 2).unwrap().contiguous() } else { b.clone() },
        );
        let mut g = Graph::no_grad(&cpu);
        let (x, y) = (g.constant("a", a.clone()).unwrap(), g.constant("b", b.clone()).unwrap());
        let want = g.matmul(x, y, ta, tb).unwrap();
        let mut gg = GpuGraph::new(&dev, &w);
        let (x, y) = (gg.constant("a", a).unwrap(), gg.constant("b", b).unwrap());
        let got = gg.matmul(x, y, ta, tb).unwrap();
        close("matmul", &gg.value(got).unwrap(), g.value(want).unwrap(), 2e-4, 2e-4);
    }
    let x = rn(&[4, 7], 32);
    let y = rn(&[4, 7], 33);
    let mut g = Graph::no_grad(&cpu);
    let mut gg = GpuGraph::new(&dev, &w);
    let (cx, cy) = (g.constant("x", x.clone()).unwrap(), g.constant("y", y.clone()).unwrap());
    let (gx, gy) = (gg.constant("x", x.clone()).unwrap(), gg.constant("y", y.clone()).unwrap());
    let pairs = [
        ("softmax", g.softmax(cx).unwrap(), gg.softmax(gx).unwrap()),
        ("sub", g.sub(cx, cy).unwrap(), gg.sub(gx, gy).unwrap()),
        ("mul", g.mul(cx, cy).unwrap(), gg.mul(gx, gy).unwrap()),
        ("div", g.div(cx, cy).unwrap(), gg.div(gx, gy).unwrap()),
        ("affine", g.affine_scalar(cx, 2.0, -1.0).unwrap(), gg.affine_scalar(gx, 2.0, -1.0).unwrap()),
        ("sum", g.sum(cx, 1, false).unwrap(), gg.reduce(gx, 1, false).unwrap()),
        ("mean", g.mean(cx, 0, false).unwrap(), gg.reduce(gx, 0, true).unwrap()),
        ("embedding", g.embedding(cx, &[3, 0, 3], &[3]).unwrap(), gg.embedding(gx, &[3, 0, 3], &[3]).unwrap()),
    ];
    for (name, c, gv) in pairs {
        close(name, &gg.value(gv).unwrap(), g.value(c).unwrap(), 2e-4, 2e-4);
    }
    let mut m = Tensor::ones(&[4, 1]);
    m.data_mut()[2] = 0.0;
    let cl = g.masked_mse(cx, cy, &m).unwrap();
    let gl = gg.masked_mse(gx, gy, &m).unwrap();
    close("masked_mse", &gg.value(gl).unwrap().reshape(&[]).unwrap(), g.value(cl).unwrap(), 2e-4, 2e-4);
    let ts = [0.0f32, 1.5, 999.0];
    let want = zima_models::engine::timestep_embedding(&ts, 16).unwrap();
    let te = gg.timestep_embedding(&ts, 16).unwrap();
    close("timestep", &gg.value(te).unwrap(), &want, 2e-4, 2e-4);
}

#[test]
fn dit_stack_forward_matches_cpu() {
    let Some(dev) = device() else { return };
    let cfg = DitStackConfig::tiny();
    let mut store = ParamStore::new();
    let model = DitStack::init(&mut store, cfg, &mut Rng::new(3)).unwrap();
    let (b, t, tc) = (2, 16, 5);
    let mut pos = Rope3d::grid_positions(3, 2, 2);
    pos.extend((0..4).map(|i| [3.0, 0.0, i as f32]));
    let rope = Rope3d::new(&pos, 12, 10000.0).unwrap();
    let blocks: Vec<u32> = (0..t).map(|i| if i < 12 { (i / 4) as u32 } else { 2 }).collect();
    let smask = AttnMask::block_causal(blocks.clone(), blocks).unwrap();
    let cmask = AttnMask::None;
    let inp = BlockInputs { rope: &rope, self_mask: &smask, cross_mask: &cmask };
    let mut rng = Rng::new(9);
    let x = Tensor::randn(&[b, t, cfg.in_dim], 1.0, &mut rng);
    let ctx = Tensor::randn(&[b, tc, cfg.block.context_dim], 1.0, &mut rng);
    let ts: Vec<f32> = (0..b * t).map(|_| rng.uniform_range(0.0, 1000.0)).collect();
    let cpu = Cpu::new(1);
    let mut g = Graph::no_grad(&cpu);
    let (xv, cv) = (g.constant("x", x.clone()).unwrap(), g.constant("ctx", ctx.clone()).unwrap());
    let y = model.forward(&mut g, &store, xv, &ts, cv, &inp).unwrap();
    let want = g.value(y).unwrap().clone();
    let weights = GpuWeights::upload(&dev, &store).unwrap();
    let mut gg = GpuGraph::new(&dev, &weights);
    let (xv, cv) = (gg.constant("x", x).unwrap(), gg.constant("ctx", ctx).unwrap());
    let y = model.forward(&mut gg, &store, xv, &ts, cv, &inp).unwrap();
    close("dit stack", &gg.value(y).unwrap(), &want, 1e-3, 1e-3);
}

#[test]
fn gpu_rejects_bad_shapes() {
    let Some(dev) = device() else { return };
    let w = GpuWeights::default();
    let mut gg = GpuGraph::new(&dev, &w);
    let x = gg.constant("x", rn(&[2, 3], 1)).unwrap();
    let wt = gg.constant("w", rn(&[4, 5], 2)).unwrap();
    let e = gg.linear(x, wt, None).unwrap_err().to_string();
    assert!(e.contains("input"), "{e}");
}

#[test]
fn keypoint_encoder_forward_matches_cpu() {
    use zima_models::config::KeypointConfig;
    use zima_models::models::keypoints::KeypointEncoder;
    use zima_models::models::tokens::PatchGeometry;
    let Some(dev) = device() else { return };
    let geo = PatchGeometry { channels: 4, height: 12, width: 4, patch: [2, 2] };
    let mut store = ParamStore::new();
    let enc = KeypointEncoder::init(
        &mut store,
        KeypointConfig { hidden: 8, keypoints: 4, channels: 0 },
        &geo,
        3,
        16,
        &mut Rng::new(5),
    )
    .unwrap();
    let b = 2;
    let tokens = rn(&[b * 4 * 12 * 4], 7).to_vec();
    let cpu = Cpu::new(1);
    let mut g = Graph::no_grad(&cpu);
    let y = enc.forward(&mut g, &store, &tokens, b).unwrap();
    let want = g.value(y).unwrap().clone();
    let weights = GpuWeights::upload(&dev, &store).unwrap();
    let mut gg = GpuGraph::new(&dev, &weights);
    let y = enc.forward(&mut gg, &store, &tokens, b).unwrap();
    close("keypoint encoder", &gg.value(y).unwrap(), &want, 1e-3, 1e-3);
}

#[test]
fn conv_stem_forward_matches_cpu() {
    use zima_models::config::ConvStemConfig;
    use zima_models::models::conv_stem::ConvStem;
    use zima_models::models::tokens::PatchGeometry;
    let Some(dev) = device() else { return };
    let geo = PatchGeometry { channels: 4, height: 12, width: 4, patch: [2, 2] };
    let mut store = ParamStore::new();
    let enc = ConvStem::init(
        &mut store,
        ConvStemConfig { widths: vec![6, 8, 5], channels: 2, tokens: true },
        &geo,
        3,
        16,
        &mut Rng::new(5),
    )
    .unwrap();
    let b = 2;
    let tokens = rn(&[b * 4 * 12 * 4], 7).to_vec();
    let cpu = Cpu::new(1);
    let mut g = Graph::no_grad(&cpu);
    let y = enc.forward_all(&mut g, &store, &tokens, b).unwrap();
    let want = g.value(y.feature).unwrap().clone();
    let want_tokens = g.value(y.tokens.unwrap()).unwrap().clone();
    let weights = GpuWeights::upload(&dev, &store).unwrap();
    let mut gg = GpuGraph::new(&dev, &weights);
    let y = enc.forward_all(&mut gg, &store, &tokens, b).unwrap();
    close("conv stem", &gg.value(y.feature).unwrap(), &want, 1e-3, 1e-3);
    close("conv stem tokens", &gg.value(y.tokens.unwrap()).unwrap(), &want_tokens, 1e-3, 1e-3);
}
