//! Bad input gives typed errors naming the tensor, never a panic: shape mismatches, NaN inputs
//! and NaN-producing computations, missing/extra/misshaped safetensors keys, bad optimiser state.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::HashMap;

use zima_models::engine::dtype::DType;
use zima_models::engine::io::{load_safetensors_bytes, save_safetensors_bytes, save_safetensors_bytes_as};
use zima_models::engine::optim::{clip_grad_norm, AdamW, AdamWConfig, LrSchedule};
use zima_models::engine::{AttnMask, Cpu, EngineError, Graph, ParamStore, Rng, Rope3d, Tensor};

fn t(shape: &[usize]) -> Tensor {
    Tensor::randn(shape, 1.0, &mut Rng::new(1))
}

#[test]
fn shape_mismatches_name_the_tensor() {
    let cpu = Cpu::new(1);
    let mut g = Graph::new(&cpu);
    let x = g.constant("x", t(&[2, 3, 5])).unwrap();
    let w = g.constant("w", t(&[4, 6])).unwrap();
    let e = g.linear(x, w, None).unwrap_err();
    assert!(matches!(e, EngineError::Shape { op: "linear", ref tensor, .. } if tensor == "input"), "{e}");
    let w = g.constant("w", t(&[4, 5])).unwrap();
    let b = g.constant("b", t(&[3])).unwrap();
    let e = g.linear(x, w, Some(b)).unwrap_err().to_string();
    assert!(e.contains("bias") && e.contains("[4]"), "{e}");
    let y = g.constant("y", t(&[4, 3])).unwrap();
    assert!(g.add(x, y).unwrap_err().to_string().contains("rhs"));
    let q = g.constant("q", t(&[2, 7, 8])).unwrap();
    let k = g.constant("k", t(&[2, 9, 6])).unwrap();
    let e = g.attention(q, k, k, 2, &AttnMask::None, None).unwrap_err().to_string();
    assert!(e.contains("`k`"), "{e}");
    let k = g.constant("k", t(&[2, 9, 8])).unwrap();
    let e = g.attention(q, k, k, 3, &AttnMask::None, None).unwrap_err().to_string();
    assert!(e.contains("heads"), "{e}");
    let m = AttnMask::block_causal(vec![0; 5], vec![0; 9]).unwrap();
    assert!(g.attention(q, k, k, 2, &m, None).unwrap_err().to_string().contains("mask"));
    assert!(AttnMask::dense(vec![true; 3], 2, 2).is_err());
    assert!(AttnMask::groups(vec![0, 5], vec![0], 2, vec![true; 4]).unwrap_err().to_string().contains("q_group[1]"));
    let n = g.constant("n", t(&[2, 7, 8])).unwrap();
    let wn = g.constant("wn", t(&[7])).unwrap();
    assert!(g.layer_norm(n, Some(wn), None, 1e-6).unwrap_err().to_string().contains("weight"));
    let sh = g.constant("shift", t(&[2, 3, 8])).unwrap();
    assert!(g.modulate(n, sh, sh).unwrap_err().to_string().contains("shift"));
    let rope = Rope3d::new(&Rope3d::grid_positions(1, 1, 5), 4, 1e4).unwrap();
    assert!(g.rope(n, 2, &rope).is_err());
    assert!(Rope3d::new(&[[0.0; 3]], 5, 1e4).is_err());
    let tab = g.constant("table", t(&[4, 3])).unwrap();
    assert!(g.embedding(tab, &[1, 4], &[2]).unwrap_err().to_string().contains("ids[1] = 4"));
    assert!(g.matmul(x, x, false, false).is_err());
    assert!(g.reshape(x, &[7]).is_err());
    assert!(g.narrow(x, 1, 2, 5).is_err());
    assert!(g.sum(x, 3, false).is_err());
    assert!(Tensor::from_vec(vec![1.0; 5], &[2, 3]).is_err());
    assert!(t(&[2, 3]).permute(&[0, 0]).is_err());
}

#[test]
fn nan_inputs_and_nan_losses_are_typed_errors() {
    let cpu = Cpu::new(1);
    let mut g = Graph::new(&cpu);
    let mut bad = t(&[2, 2]);
    bad.data_mut()[3] = f32::NAN;
    let e = g.constant("video_latents", bad).unwrap_err();
    assert!(matches!(e, EngineError::NonFinite { ref tensor, .. } if tensor == "video_latents"), "{e}");
    // a computation that produces Inf: division by zero, caught at backward with the tensor named
    let mut store = ParamStore::new();
    let a = g.constant("a", Tensor::ones(&[2])).unwrap();
    let z = g.constant("z", Tensor::zeros(&[2])).unwrap();
    let w = store.add("w", Tensor::ones(&[2])).unwrap();
    let wv = g.param(&store, w).unwrap();
    let q = g.div(a, z).unwrap();
    let q = g.mul(q, wv).unwrap();
    let l = g.sum_all(q).unwrap();
    let e = g.backward(l, &mut store).unwrap_err();
    assert!(matches!(e, EngineError::NonFinite { ref tensor, .. } if tensor == "loss"), "{e}");
    // non-finite gradients: AdamW refuses and names the parameter; clipping reports the norm
    let mut g = Graph::new(&cpu);
    let wv = g.param(&store, w).unwrap();
    let big = g.constant("big", Tensor::full(&[2], 3e38)).unwrap();
    let y = g.mul(wv, big).unwrap();
    let y = g.scale(y, 1e-38).unwrap();
    let l = g.sum_all(y).unwrap();
    g.backward(l, &mut store).unwrap();
    let mut s2 = ParamStore::new();
    let p = s2.add("p", Tensor::ones(&[1])).unwrap();
    let mut g = Graph::new(&cpu);
    let pv = g.param(&s2, p).unwrap();
    let inf = g.constant("c", Tensor::full(&[1], 3e38)).unwrap();
    let y = g.mul(pv, inf).unwrap();
    let y = g.mul(y, inf).unwrap(); // Inf forward
    let y = g.scale(y, 0.0).unwrap(); // NaN = Inf·0
    let l = g.sum_all(y).unwrap();
    assert!(g.backward(l, &mut s2).is_err());
    s2.grad_buckets_mut()[0][0] = f32::NAN;
    let e = AdamW::new(AdamWConfig::default()).step(&mut s2, 1e-3).unwrap_err().to_string();
    assert!(e.contains("grad of p"), "{e}");
    assert!(clip_grad_norm(&mut s2, 1.0).is_err());
    assert!(zima_models::engine::timestep_embedding(&[f32::NAN], 4).is_err());
}

fn model_store() -> ParamStore {
    let mut s = ParamStore::new();
    s.add("a.weight", t(&[3, 2])).unwrap();
    s.add("a.bias", t(&[3])).unwrap();
    s
}

#[test]
fn safetensors_keys_shapes_and_dtypes() {
    let src = model_store();
    let bytes = save_safetensors_bytes(&src.named_values(), None).unwrap();
    let mut dst = ParamStore::new();
    dst.add("a.weight", Tensor::zeros(&[3, 2])).unwrap();
    dst.add("a.bias", Tensor::zeros(&[3])).unwrap();
    dst.load_from(&load_safetensors_bytes(&bytes).unwrap(), false).unwrap();
    let (i, j) = (src.id("a.weight").unwrap(), dst.id("a.weight").unwrap());
    assert_eq!(src.value(i).unwrap().to_vec(), dst.value(j).unwrap().to_vec());
    // missing key
    let partial = save_safetensors_bytes(&src.named_values()[..1], None).unwrap();
    let e = dst.load_from(&load_safetensors_bytes(&partial).unwrap(), false).unwrap_err();
    assert!(matches!(e, EngineError::MissingTensor { ref name, .. } if name == "a.bias"), "{e}");
    // extra key
    let mut extra = src.named_values();
    extra.push(("b.weight".into(), t(&[1])));
    let f = load_safetensors_bytes(&save_safetensors_bytes(&extra, None).unwrap()).unwrap();
    let e = dst.load_from(&f, false).unwrap_err();
    assert!(matches!(e, EngineError::UnexpectedTensor { ref name, .. } if name == "b.weight"), "{e}");
    dst.load_from(&f, true).unwrap();
    // wrong shape
    let wrong = vec![("a.weight".to_string(), t(&[2, 3])), ("a.bias".to_string(), t(&[3]))];
    let e = dst
        .load_from(&load_safetensors_bytes(&save_safetensors_bytes(&wrong, None).unwrap()).unwrap(), false)
        .unwrap_err();
    assert!(matches!(e, EngineError::TensorShape { ref name, .. } if name == "a.weight"), "{e}");
    // NaN in a checkpoint
    let mut nan = t(&[3]);
    nan.data_mut()[0] = f32::NAN;
    let bad = vec![("a.weight".to_string(), t(&[3, 2])), ("a.bias".to_string(), nan)];
    let e = dst
        .load_from(&load_safetensors_bytes(&save_safetensors_bytes(&bad, None).unwrap()).unwrap(), false)
        .unwrap_err();
    assert!(e.to_string().contains("a.bias"), "{e}");
    // corrupt bytes
    assert!(matches!(load_safetensors_bytes(b"not a safetensors file").unwrap_err(), EngineError::Safetensors { .. }));
    // bf16 / f16 storage round trip (relative error <= 2^-8 / 2^-11)
    for (dt, tol) in [(DType::BF16, 4e-3), (DType::F16, 1e-3)] {
        let b =
            save_safetensors_bytes_as(&src.named_values(), dt, Some(HashMap::from([("version".into(), "1".into())])))
                .unwrap();
        let f = load_safetensors_bytes(&b).unwrap();
        assert_eq!(f.metadata.get("version").map(String::as_str), Some("1"));
        let got = f.get("a.weight").unwrap().to_vec();
        for (a, b) in got.iter().zip(src.value(i).unwrap().to_vec()) {
            assert!((a - b).abs() <= tol * b.abs() + 1e-6, "{dt:?}: {a} vs {b}");
        }
    }
}

#[test]
fn optimizer_state_round_trip_and_schedules() {
    let cpu = Cpu::new(1);
    let mut store = model_store();
    let mut opt = AdamW::new(AdamWConfig { lr: 1e-2, ..Default::default() });
    let run = |store: &mut ParamStore, opt: &mut AdamW| {
        store.zero_grad();
        let mut g = Graph::new(&cpu);
        let x = g.constant("x", t(&[4, 2])).unwrap();
        let w = g.param_named(store, "a.weight").unwrap();
        let b = g.param_named(store, "a.bias").unwrap();
        let y = g.linear(x, w, Some(b)).unwrap();
        let y = g.gelu_tanh(y).unwrap();
        let l = g.mean_all(y).unwrap();
        g.backward(l, store).unwrap();
        opt.step(store, 1e-2).unwrap();
    };
    run(&mut store, &mut opt);
    run(&mut store, &mut opt);
    let bytes = opt.state_to_bytes().unwrap();
    let mut restored = AdamW::load_state_bytes(&bytes, &store).unwrap();
    assert_eq!(restored.steps(), 2);
    let mut store2 = model_store();
    for id in store.ids() {
        store2.set_value(id, store.value(id).unwrap().clone()).unwrap();
    }
    run(&mut store, &mut opt);
    run(&mut store2, &mut restored);
    for id in store.ids() {
        assert_eq!(store.value(id).unwrap().to_vec(), store2.value(id).unwrap().to_vec());
    }
    // state for a different model is rejected, naming the key
    let mut other = ParamStore::new();
    other.add("a.weight", t(&[3, 2])).unwrap();
    let e = AdamW::load_state_bytes(&bytes, &other).unwrap_err().to_string();
    assert!(e.contains("a.bias"), "{e}");
    // schedules
    let s = LrSchedule::WarmupCosine { peak: 1e-4, min_lr: 0.0, warmup: 100, total: 1100 };
    assert!((s.lr(0) - 1e-6).abs() < 1e-12);
    assert!((s.lr(99) - 1e-4).abs() < 1e-12);
    assert!((s.lr(600) - 5e-5).abs() < 1e-9);
    assert!(s.lr(5000).abs() < 1e-12);
    let c = LrSchedule::WarmupConstant { peak: 2.0, warmup: 4 };
    assert_eq!((c.lr(1), c.lr(10)), (1.0, 2.0));
}

#[test]
fn clipping_matches_definition_and_buckets_are_contiguous() {
    let mut store = ParamStore::with_bucket_size(4);
    let a = store.add("a", Tensor::ones(&[3])).unwrap();
    let b = store.add("b", Tensor::ones(&[2])).unwrap();
    let c = store.add("c", Tensor::ones(&[6])).unwrap();
    store.zero_grad();
    // buckets: [a(3)], [b(2)], [c(6)] since capacity is 4 floats and c is larger
    assert_eq!(store.grad_buckets().iter().map(|b| b.len()).collect::<Vec<_>>(), vec![3, 2, 6]);
    for bk in store.grad_buckets_mut() {
        bk.fill(2.0);
    }
    let n = clip_grad_norm(&mut store, 1.0).unwrap();
    assert!((n - (11.0f32 * 4.0).sqrt()).abs() < 1e-5);
    let after: f32 = store.grad_buckets().iter().flatten().map(|v| v * v).sum::<f32>().sqrt();
    assert!((after - 1.0).abs() < 1e-4);
    assert!(store.grad(a).is_some() && store.grad(b).is_some() && store.grad(c).is_some());
    store.set_frozen(b, true).unwrap();
    store.zero_grad();
    assert!(store.grad(b).is_none());
    assert_eq!(store.grad_buckets().iter().map(|b| b.len()).sum::<usize>(), 9);
}

#[test]
fn pool_makes_steady_state_allocation_free() {
    let cpu = Cpu::new(1);
    let mut store = model_store();
    let step = |store: &mut ParamStore| {
        store.zero_grad();
        let mut g = Graph::new(&cpu);
        let x = g.constant("x", t(&[64, 2])).unwrap();
        let w = g.param_named(store, "a.weight").unwrap();
        let y = g.linear(x, w, None).unwrap();
        let y = g.silu(y).unwrap();
        let l = g.mean_all(y).unwrap();
        g.backward(l, store).unwrap();
    };
    step(&mut store);
    step(&mut store);
    let (fresh, _) = cpu.pool().stats();
    for _ in 0..3 {
        step(&mut store);
    }
    assert_eq!(cpu.pool().stats().0, fresh, "steady-state steps allocated new buffers");
}

#[test]
fn device_choice_parses_from_config() {
    use zima_models::engine::Device;
    #[derive(serde::Deserialize)]
    struct Cfg {
        device: Device,
    }
    let c: Cfg = serde_json::from_str(r#"{"device": "wgpu"}"#).unwrap();
    assert_eq!(c.device, Device::Wgpu);
    assert_eq!("cpu".parse::<Device>().unwrap(), Device::Cpu);
    assert!("tpu".parse::<Device>().unwrap_err().to_string().contains("tpu"));
    assert!(serde_json::from_str::<Cfg>(r#"{"device": "tpu"}"#).is_err());
}
