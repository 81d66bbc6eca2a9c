//! Text encoders: the byte-level encoder's tokens, shapes, determinism, batching, checkpoints
//! and training; the precomputed-embedding table's lookups and errors.

use std::path::PathBuf;

use zima_core::model::{ModelError, TextEncoder};
use zima_core::Array;
use zima_models::engine::dtype::DType;
use zima_models::engine::io::{load_safetensors, save_safetensors};
use zima_models::engine::optim::{AdamW, AdamWConfig};
use zima_models::engine::{Cpu, Graph, Rng, Tensor};
use zima_models::text::{ByteTextConfig, ByteTextEncoder, PrecomputedText, BOS, EOS, PAD};

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("zima-text-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir.join(name)
}

fn bits(a: &Array) -> Vec<u32> {
    a.data().iter().map(|v| v.to_bits()).collect()
}

#[test]
fn tokenize_adds_bos_eos_and_truncates() {
    let enc = ByteTextEncoder::new(ByteTextConfig::tiny(), 0).expect("encoder");
    assert_eq!(enc.tokenize("ab"), vec![BOS, 97, 98, EOS]);
    assert_eq!(enc.tokenize(""), vec![BOS, EOS]);
    // multi-byte UTF-8 is tokenised byte by byte
    assert_eq!(enc.tokenize("é"), vec![BOS, 0xC3, 0xA9, EOS]);
    let long = "x".repeat(100);
    let ids = enc.tokenize(&long);
    assert_eq!(ids.len(), 64);
    assert_eq!(ids[0], BOS);
    assert_eq!(ids[63], EOS);
    assert!(ids[1..63].iter().all(|i| *i == usize::from(b'x')));
    assert_eq!(enc.tokenize(&"y".repeat(62)).len(), 64);
    let (padded, n) = enc.tokenize_padded("ab");
    assert_eq!(n, 4);
    assert_eq!(padded.len(), 64);
    assert!(padded[4..].iter().all(|i| *i == PAD));
}

#[test]
fn byte_encoder_shapes_and_layer_norm_output() {
    let enc = ByteTextEncoder::new(ByteTextConfig::tiny(), 1).expect("encoder");
    assert_eq!(enc.width(), 16);
    let e = enc.encode("open the drawer").expect("encode");
    assert_eq!(e.shape(), &[17, 16]);
    assert!(e.all_finite());
    // final LayerNorm (weight 1, bias 0 at init): every row has mean 0 and unit variance
    for row in e.data().chunks(16) {
        let mean = row.iter().sum::<f32>() / 16.0;
        let var = row.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / 16.0;
        assert!(mean.abs() < 1e-4, "{mean}");
        assert!((var - 1.0).abs() < 1e-3, "{var}");
    }
    // different instructions differ; truncation caps L at max_len
    let f = enc.encode("close the drawer").expect("encode");
    assert_ne!(e.data()[..16], f.data()[..16]);
    assert_eq!(enc.encode(&"z".repeat(500)).expect("long").shape(), &[64, 16]);
    let small = ByteTextEncoder::new(ByteTextConfig::small(), 1).expect("small");
    assert_eq!(small.encode("go").expect("encode").shape(), &[4, 256]);
}

#[test]
fn byte_encoder_is_deterministic_per_seed() {
    let a = ByteTextEncoder::new(ByteTextConfig::tiny(), 5).expect("a");
    let b = ByteTextEncoder::new(ByteTextConfig::tiny(), 5).expect("b");
    let c = ByteTextEncoder::new(ByteTextConfig::tiny(), 6).expect("c");
    let ea = a.encode("stack the blocks").expect("encode");
    assert_eq!(bits(&ea), bits(&b.encode("stack the blocks").expect("encode")));
    assert_eq!(bits(&ea), bits(&a.encode("stack the blocks").expect("again")));
    assert_ne!(bits(&ea), bits(&c.encode("stack the blocks").expect("encode")));
}

#[test]
fn byte_encoder_rejects_bad_configs() {
    for cfg in [
        ByteTextConfig { heads: 3, ..ByteTextConfig::tiny() },
        ByteTextConfig { max_len: 1, ..ByteTextConfig::tiny() },
        ByteTextConfig { width: 0, ..ByteTextConfig::tiny() },
    ] {
        let err = ByteTextEncoder::new(cfg, 0).expect_err("bad config");
        assert!(matches!(err, ModelError::Invalid { .. }), "{err}");
    }
    assert_eq!(ByteTextConfig::with_width(4096).heads, 8);
    assert_eq!(ByteTextConfig::tiny().heads, 2);
    assert_eq!(ByteTextConfig::small().heads, 4);
}

#[test]
fn batched_graph_matches_single_encodes_and_zeroes_padding() {
    let enc = ByteTextEncoder::new(ByteTextConfig::tiny(), 2).expect("encoder");
    let texts = ["put", "put the cup in the sink"];
    let cpu = Cpu::new(1);
    let mut g = Graph::no_grad(&cpu);
    let (y, lens) = enc.encode_graph(&mut g, &texts).expect("batch");
    assert_eq!(lens, vec![5, 25]);
    let t = g.value(y).expect("value").clone();
    assert_eq!(t.shape(), &[2, 25, 16]);
    let v = t.to_vec();
    for (b, text) in texts.iter().enumerate() {
        let single = enc.encode(text).expect("single");
        let l = lens[b];
        let rows = &v[b * 25 * 16..(b * 25 + l) * 16];
        for (x, s) in rows.iter().zip(single.data()) {
            assert!((x - s).abs() < 1e-5, "batched {x} vs single {s}");
        }
        assert!(v[(b * 25 + l) * 16..(b + 1) * 25 * 16].iter().all(|x| *x == 0.0));
    }
    assert!(enc.encode_graph(&mut g, &[]).is_err());
}

#[test]
fn byte_encoder_save_load_and_strict_keys() {
    let enc = ByteTextEncoder::new(ByteTextConfig::tiny(), 3).expect("encoder");
    let path = tmp("byte.safetensors");
    enc.save(&path).expect("save");
    let loaded = ByteTextEncoder::load(&path).expect("load");
    assert_eq!(loaded.config(), enc.config());
    let text = "wipe the table";
    assert_eq!(bits(&enc.encode(text).expect("a")), bits(&loaded.encode(text).expect("b")));
    let mut other = ByteTextEncoder::new(ByteTextConfig::tiny(), 77).expect("other");
    other.load_weights(&path).expect("load_weights");
    assert_eq!(bits(&enc.encode(text).expect("a")), bits(&other.encode(text).expect("c")));

    let base = load_safetensors(&path).expect("read");
    let tensors = || -> Vec<(String, Tensor)> { base.tensors.iter().map(|(k, v)| (k.clone(), v.clone())).collect() };
    let p = tmp("byte_bad.safetensors");
    let mut t = tensors();
    t.retain(|(k, _)| k != "layers.1.attn.v.bias");
    save_safetensors(&p, &t, DType::F32, Some(base.metadata.clone())).expect("write");
    let err = ByteTextEncoder::load(&p).expect_err("missing");
    assert!(err.to_string().contains("layers.1.attn.v.bias"), "{err}");

    let mut t = tensors();
    t.push(("layers.2.norm1.weight".into(), Tensor::ones(&[16])));
    save_safetensors(&p, &t, DType::F32, Some(base.metadata.clone())).expect("write");
    let err = ByteTextEncoder::load(&p).expect_err("extra");
    assert!(err.to_string().contains("layers.2.norm1.weight"), "{err}");

    let mut t = tensors();
    for (k, v) in t.iter_mut() {
        if k == "position_embedding.weight" {
            *v = Tensor::zeros(&[32, 16]);
        }
    }
    save_safetensors(&p, &t, DType::F32, Some(base.metadata.clone())).expect("write");
    let err = ByteTextEncoder::load(&p).expect_err("mis-shaped");
    assert!(err.to_string().contains("position_embedding.weight"), "{err}");

    save_safetensors(&p, &tensors(), DType::F32, None).expect("write");
    let err = ByteTextEncoder::load(&p).expect_err("no metadata");
    assert!(err.to_string().contains("format"), "{err}");
}

#[test]
fn byte_encoder_trains_jointly_backward_reaches_embeddings() {
    // regress two instructions' mean embedding onto fixed targets: loss falls over 30 steps
    let mut enc = ByteTextEncoder::new(ByteTextConfig::tiny(), 4).expect("encoder");
    let texts = ["pick", "place it here"];
    let mut rng = Rng::new(1);
    let target = Tensor::randn(&[2, 1, 16], 1.0, &mut rng);
    let cpu = Cpu::new(1);
    let mut opt = AdamW::new(AdamWConfig { weight_decay: 0.0, ..AdamWConfig::default() });
    let mut losses = vec![];
    for step in 0..30 {
        let mut g = Graph::new(&cpu);
        let (y, _) = enc.encode_graph(&mut g, &texts).expect("forward");
        let m = g.narrow(y, 1, 0, 1).expect("first token");
        let t = g.constant("target", target.clone()).expect("target");
        let loss = g.masked_mse(m, t, &Tensor::scalar(1.0)).expect("loss");
        losses.push(g.value(loss).expect("v").item().expect("item"));
        enc.store_mut().zero_grad();
        g.backward(loss, enc.store_mut()).expect("backward");
        if step == 0 {
            let id = enc.store().id("token_embedding.weight").expect("id");
            let grad = enc.store().grad(id).expect("grad");
            // BOS row got a gradient, an unused byte's row did not
            assert!(grad[BOS * 16..(BOS + 1) * 16].iter().any(|v| *v != 0.0));
            assert!(grad[usize::from(b'Q') * 16..(usize::from(b'Q') + 1) * 16].iter().all(|v| *v == 0.0));
        }
        opt.step(enc.store_mut(), 1e-2).expect("step");
    }
    assert!(losses[29] < 0.5 * losses[0], "{losses:?}");
}

#[test]
fn precomputed_table_round_trip_and_lookup() {
    let a = Array::new(vec![3, 4], (0..12).map(|v| v as f32 * 0.5).collect()).expect("a");
    let b = Array::new(vec![5, 4], (0..20).map(|v| -(v as f32)).collect()).expect("b");
    let path = tmp("umt5.safetensors");
    PrecomputedText::write(&path, &[("pick up the cup", &a), ("open the drawer", &b)]).expect("write");
    let table = PrecomputedText::load(&path).expect("load");
    assert_eq!(table.width(), 4);
    assert_eq!(table.len(), 2);
    assert_eq!(table.instructions().collect::<Vec<_>>(), vec!["open the drawer", "pick up the cup"]);
    assert_eq!(table.encode("pick up the cup").expect("a"), a);
    assert_eq!(table.encode("open the drawer").expect("b"), b);
    let err = table.encode("close the drawer").expect_err("unknown");
    assert!(matches!(err, ModelError::Invalid { .. }), "{err}");
    let msg = err.to_string();
    assert!(msg.contains("close the drawer"), "{msg}");
    assert!(msg.contains(&path.display().to_string()), "{msg}");
    // exact match only
    assert!(table.encode("pick up the cup ").is_err());
}

#[test]
fn precomputed_table_reads_bf16_and_rejects_bad_files() {
    // bf16 (as umT5 dumps often are) widens to f32
    let p = tmp("bf16.safetensors");
    let t = Tensor::from_vec(vec![1.0, 2.0, 0.5, -4.0], &[2, 2]).expect("t");
    save_safetensors(&p, &[("go left".into(), t)], DType::BF16, None).expect("write");
    let table = PrecomputedText::load(&p).expect("bf16");
    assert_eq!(table.encode("go left").expect("e").data(), &[1.0, 2.0, 0.5, -4.0]);

    // widths disagree: the offender is named
    let a = Array::zeros(&[3, 4]);
    let b = Array::zeros(&[3, 5]);
    let p = tmp("mixed.safetensors");
    PrecomputedText::write(&p, &[("a first", &a), ("b second", &b)]).expect("write");
    match PrecomputedText::load(&p) {
        Err(ModelError::Shape { input, got, .. }) => {
            assert_eq!(input, "b second");
            assert_eq!(got, vec![3, 5]);
        }
        other => panic!("expected a Shape error, got {other:?}"),
    }
    // not [L, E]
    let p = tmp("rank3.safetensors");
    save_safetensors(&p, &[("x".into(), Tensor::zeros(&[1, 2, 3]))], DType::F32, None).expect("write");
    assert!(matches!(
        PrecomputedText::load(&p),
        Err(ModelError::Shape { input, .. }) if input == "x"
    ));
    // empty, missing file, non-finite
    let p = tmp("empty.safetensors");
    save_safetensors(&p, &[], DType::F32, None).expect("write");
    assert!(matches!(PrecomputedText::load(&p), Err(ModelError::Invalid { .. })));
    assert!(PrecomputedText::load(tmp("does-not-exist.safetensors")).is_err());
    let p = tmp("nan.safetensors");
    let t = Tensor::from_vec(vec![f32::NAN, 0.0], &[1, 2]).expect("t");
    save_safetensors(&p, &[("bad".into(), t)], DType::F32, None).expect("write");
    assert!(matches!(PrecomputedText::load(&p), Err(ModelError::NonFinite { .. })));
    // writer checks
    let e = Array::zeros(&[2, 2]);
    assert!(PrecomputedText::write(tmp("w.safetensors"), &[]).is_err());
    assert!(PrecomputedText::write(tmp("w.safetensors"), &[("d", &e), ("d", &e)]).is_err());
    assert!(PrecomputedText::write(tmp("w.safetensors"), &[("__metadata__", &e)]).is_err());
    let flat = Array::zeros(&[4]);
    assert!(PrecomputedText::write(tmp("w.safetensors"), &[("f", &flat)]).is_err());
}
