//! Video tokenizers: the patch tokenizer's exact inverse and layout, the causal VAE's shapes,
//! causality, checkpoints and training, and the three-view canvas mask of both.

use std::path::PathBuf;

use proptest::prelude::*;
use zima_core::model::{ModelError, Tokenizer};
use zima_core::{Array, ViewMask};
use zima_models::engine::dtype::DType;
use zima_models::engine::io::{load_safetensors, save_safetensors};
use zima_models::engine::optim::{AdamW, AdamWConfig};
use zima_models::engine::{Graph, Rng, Tensor};
use zima_models::tokenizers::{CausalVae, PatchTokenizer, VaeConfig};

type Edit<'a> = &'a dyn Fn(&mut Vec<(String, Tensor)>);

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("zima-tokenizers-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir.join(name)
}

fn random_video(shape: &[usize], seed: u64) -> Array {
    let mut rng = Rng::new(seed);
    let n: usize = shape.iter().product();
    let data = (0..n).map(|_| rng.uniform_range(-1.0, 1.0)).collect();
    Array::new(shape.to_vec(), data).expect("video")
}

fn bits(a: &Array) -> Vec<u32> {
    a.data().iter().map(|v| v.to_bits()).collect()
}

/// Element `[i0, i1, i2, i3]` of a rank-4 array.
fn at(a: &Array, i: [usize; 4]) -> f32 {
    let s = a.shape();
    a.data()[((i[0] * s[1] + i[1]) * s[2] + i[2]) * s[3] + i[3]]
}

/// Finite f32 values from raw bits: covers ±0, subnormals, huge magnitudes.
fn finite_from_bits(seed: u64, n: usize) -> Vec<f32> {
    let mut rng = Rng::new(seed);
    (0..n)
        .map(|_| loop {
            let v = f32::from_bits(rng.next_u64() as u32);
            if v.is_finite() {
                break v;
            }
        })
        .collect()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn patch_decode_inverts_encode_bit_for_bit(
        st in 1usize..5, sh in 1usize..5, sw in 1usize..5,
        n in 0usize..3, hm in 1usize..4, wm in 1usize..4, seed in any::<u64>(),
    ) {
        let tok = PatchTokenizer::new([st, sh, sw]).expect("tokenizer");
        let shape = [1 + st * n, 3, hm * sh, wm * sw];
        let numel: usize = shape.iter().product();
        let video = Array::new(shape.to_vec(), finite_from_bits(seed, numel)).expect("video");
        let z = tok.encode(&video).expect("encode");
        prop_assert_eq!(z.shape(), &[3 * st * sh * sw, 1 + n, hm, wm]);
        prop_assert_eq!(tok.latent_frames(shape[0]), 1 + n);
        let back = tok.decode(&z).expect("decode");
        prop_assert_eq!(back.shape(), video.shape());
        prop_assert_eq!(bits(&back), bits(&video));
    }
}

#[test]
fn patch_layout_follows_the_documented_formula() {
    let (st, sh, sw) = (2, 2, 3);
    let tok = PatchTokenizer::new([st, sh, sw]).expect("tokenizer");
    assert_eq!(tok.latent_channels(), 36);
    assert_eq!(tok.strides(), (2, 2, 3));
    let video = random_video(&[5, 3, 4, 6], 1);
    let z = tok.encode(&video).expect("encode");
    assert_eq!(z.shape(), &[36, 3, 2, 2]);
    for dt in 0..st {
        for ch in 0..3 {
            for dy in 0..sh {
                for dx in 0..sw {
                    let c = ((dt * 3 + ch) * sh + dy) * sw + dx;
                    for i in 0..3 {
                        let f = if i == 0 { 0 } else { 1 + (i - 1) * st + dt };
                        for y in 0..2 {
                            for x in 0..2 {
                                let want = at(&video, [f, ch, y * sh + dy, x * sw + dx]);
                                assert_eq!(at(&z, [c, i, y, x]).to_bits(), want.to_bits());
                            }
                        }
                    }
                }
            }
        }
    }
    // latent frame 0 repeats frame 0 in every temporal slot
    for c in 0..18 {
        assert_eq!(at(&z, [c, 0, 1, 1]), at(&z, [c + 18, 0, 1, 1]));
    }
}

#[test]
fn patch_decodes_frame_zero_as_the_mean_of_its_slots() {
    let tok = PatchTokenizer::new([2, 1, 1]).expect("tokenizer");
    // C = 6: slot 0 holds 1.0, slot 1 holds 3.0 → frame 0 = 2.0
    let mut data = vec![0.0; 6];
    data[..3].fill(1.0);
    data[3..].fill(3.0);
    let z = Array::new(vec![6, 1, 1, 1], data).expect("latents");
    let v = tok.decode(&z).expect("decode");
    assert_eq!(v.shape(), &[1, 3, 1, 1]);
    assert_eq!(v.data(), &[2.0, 2.0, 2.0]);
}

fn expect_shape_err(r: Result<Array, ModelError>, input: &str) {
    match r {
        Err(ModelError::Shape { input: i, .. }) => assert_eq!(i, input),
        other => panic!("expected a Shape error on `{input}`, got {other:?}"),
    }
}

#[test]
fn patch_rejects_shapes_that_do_not_fit_the_strides() {
    let tok = PatchTokenizer::new([4, 8, 8]).expect("tokenizer");
    expect_shape_err(tok.encode(&Array::zeros(&[4, 3, 16, 16])), "video"); // T ≠ 1 + 4n
    expect_shape_err(tok.encode(&Array::zeros(&[0, 3, 16, 16])), "video");
    expect_shape_err(tok.encode(&Array::zeros(&[5, 3, 12, 16])), "video"); // H % 8
    expect_shape_err(tok.encode(&Array::zeros(&[5, 3, 16, 20])), "video"); // W % 8
    expect_shape_err(tok.encode(&Array::zeros(&[5, 4, 16, 16])), "video"); // channels
    expect_shape_err(tok.encode(&Array::zeros(&[5, 16, 16])), "video"); // rank
    expect_shape_err(tok.decode(&Array::zeros(&[10, 2, 2, 2])), "latents"); // C ≠ 768
    expect_shape_err(tok.decode(&Array::zeros(&[768, 0, 2, 2])), "latents");
    let err = tok.encode(&Array::zeros(&[4, 3, 16, 16])).expect_err("bad T");
    assert!(err.to_string().contains("frame count 4"), "{err}");
    let mut v = Array::zeros(&[1, 3, 8, 8]);
    v.data_mut()[5] = f32::NAN;
    assert!(matches!(tok.encode(&v), Err(ModelError::NonFinite { .. })));
    assert!(PatchTokenizer::new([0, 8, 8]).is_err());
}

/// Canvas rows of a `[T, 3, 3·row, W]` video: sets every pixel of canvas row `r` to `v`.
fn fill_view(video: &mut Array, r: usize, v: f32) {
    let s = video.shape().to_vec();
    let row = s[2] / 3;
    let (hh, ww) = (s[2], s[3]);
    for plane in video.data_mut().chunks_mut(hh * ww) {
        plane[r * row * ww..(r + 1) * row * ww].fill(v);
    }
}

/// Checks `encode_views` of `tok`: a padded view's pixels change no latent, its latents are
/// zero, and the valid views' latents equal the plain encoding.
fn check_view_mask(tok: &dyn Tokenizer, shape: &[usize]) {
    let mask = ViewMask([true, false, true]);
    let video = random_video(shape, 11);
    let mut other = video.clone();
    fill_view(&mut other, 1, 0.37);
    // the plain encoding does see the padded view (so the masked check can fail)
    assert_ne!(bits(&tok.encode(&video).expect("encode")), bits(&tok.encode(&other).expect("encode")));
    let a = tok.encode_views(&video, mask).expect("encode_views");
    let b = tok.encode_views(&other, mask).expect("encode_views");
    assert_eq!(bits(&a), bits(&b), "a padded view's pixels changed a latent");
    let plain = tok.encode(&video).expect("encode");
    let s = a.shape().to_vec();
    let rows = s[2] / 3;
    for c in 0..s[0] {
        for t in 0..s[1] {
            for y in 0..s[2] {
                for x in 0..s[3] {
                    let v = at(&a, [c, t, y, x]);
                    if y / rows == 1 {
                        assert_eq!(v, 0.0, "padded view latent not zero at {c},{t},{y},{x}");
                    } else {
                        assert_eq!(v.to_bits(), at(&plain, [c, t, y, x]).to_bits());
                    }
                }
            }
        }
    }
    let all = tok.encode_views(&video, ViewMask::ALL).expect("all views");
    assert_eq!(bits(&all), bits(&plain));
}

#[test]
fn patch_encode_views_ignores_and_zeroes_padded_views() {
    let tok = PatchTokenizer::new([4, 8, 8]).expect("tokenizer");
    check_view_mask(&tok, &[5, 3, 48, 16]);
    // h = 4 does not split into 3 rows
    let err = tok.encode_views(&Array::zeros(&[1, 3, 32, 8]), ViewMask::ALL).expect_err("h % 3");
    assert!(matches!(err, ModelError::Shape { .. }), "{err}");
}

#[test]
fn vae_encode_views_ignores_and_zeroes_padded_views() {
    let vae = CausalVae::new(VaeConfig::tiny(), 3).expect("vae");
    check_view_mask(&vae, &[5, 3, 48, 16]);
}

#[test]
fn vae_shapes_and_finite_round_trip() {
    let vae = CausalVae::new(VaeConfig::tiny(), 1).expect("vae");
    assert_eq!(vae.strides(), (4, 8, 8));
    assert_eq!(vae.latent_channels(), 4);
    let video = random_video(&[9, 3, 48, 16], 2);
    let z = vae.encode(&video).expect("encode");
    assert_eq!(z.shape(), &[4, 3, 6, 2]);
    assert!(z.all_finite());
    let y = vae.decode(&z).expect("decode");
    assert_eq!(y.shape(), &[9, 3, 48, 16]);
    assert!(y.all_finite());
    // a single frame
    let z1 = vae.encode(&random_video(&[1, 3, 24, 8], 3)).expect("one frame");
    assert_eq!(z1.shape(), &[4, 1, 3, 1]);
    assert_eq!(vae.decode(&z1).expect("decode").shape(), &[1, 3, 24, 8]);
    // spatial stride 16 and 16 latent channels
    let cfg = VaeConfig { spatial_stride: 16, latent_channels: 16, ..VaeConfig::tiny() };
    let vae16 = CausalVae::new(cfg, 1).expect("vae16");
    let z = vae16.encode(&random_video(&[5, 3, 48, 32], 4)).expect("encode");
    assert_eq!(z.shape(), &[16, 2, 3, 2]);
    assert_eq!(vae16.decode(&z).expect("decode").shape(), &[5, 3, 48, 32]);
}

#[test]
fn vae_rejects_bad_inputs_and_configs() {
    let vae = CausalVae::new(VaeConfig::tiny(), 1).expect("vae");
    expect_shape_err(vae.encode(&Array::zeros(&[6, 3, 16, 16])), "video");
    expect_shape_err(vae.encode(&Array::zeros(&[5, 3, 12, 16])), "video");
    expect_shape_err(vae.encode(&Array::zeros(&[5, 1, 16, 16])), "video");
    expect_shape_err(vae.decode(&Array::zeros(&[5, 2, 2, 2])), "latents");
    let mut v = Array::zeros(&[1, 3, 8, 8]);
    v.data_mut()[0] = f32::INFINITY;
    assert!(matches!(vae.encode(&v), Err(ModelError::NonFinite { .. })));
    for cfg in [
        VaeConfig { spatial_stride: 12, ..VaeConfig::tiny() },
        VaeConfig { latent_channels: 0, ..VaeConfig::tiny() },
        VaeConfig { temporal_kernel: 0, ..VaeConfig::tiny() },
    ] {
        let err = CausalVae::new(cfg, 0).expect_err("bad config");
        assert!(matches!(err, ModelError::Invalid { .. }), "{err}");
    }
}

#[test]
fn vae_is_deterministic_per_seed() {
    let video = random_video(&[5, 3, 24, 8], 5);
    let a = CausalVae::new(VaeConfig::tiny(), 9).expect("a");
    let b = CausalVae::new(VaeConfig::tiny(), 9).expect("b");
    let c = CausalVae::new(VaeConfig::tiny(), 10).expect("c");
    let za = a.encode(&video).expect("encode");
    assert_eq!(bits(&za), bits(&b.encode(&video).expect("encode")));
    assert_ne!(bits(&za), bits(&c.encode(&video).expect("encode")));
}

#[test]
fn vae_encoder_and_decoder_are_causal() {
    let vae = CausalVae::new(VaeConfig::tiny(), 4).expect("vae");
    let st = 4;
    let video = random_video(&[13, 3, 24, 16], 6);
    let z = vae.encode(&video).expect("encode");
    let tl = z.shape()[1];
    assert_eq!(tl, 4);
    let plane = 3 * 24 * 16;
    for f in [0usize, 3, 4, 5, 8, 11] {
        let mut other = video.clone();
        let mut rng = Rng::new(f as u64);
        for v in &mut other.data_mut()[(f + 1) * plane..] {
            *v = rng.uniform_range(-1.0, 1.0);
        }
        let zo = vae.encode(&other).expect("encode");
        let (s, zs) = (z.shape(), zo.data());
        for c in 0..s[0] {
            for t in 0..tl {
                let off = (c * tl + t) * s[2] * s[3];
                let same = z.data()[off..off + s[2] * s[3]] == zs[off..off + s[2] * s[3]];
                if t * st <= f {
                    assert!(same, "latent frame {t} changed when frames > {f} changed");
                } else if t == f / st + 1 && c == 0 {
                    assert!(!same, "latent frame {t} did not see frame {}", t * st);
                }
            }
        }
    }
    // decoder: frames of latent frames ≤ i depend only on latents ≤ i
    let y = vae.decode(&z).expect("decode");
    for i in 0..tl - 1 {
        let mut zo = z.clone();
        let (c, hw) = (z.shape()[0], z.shape()[2] * z.shape()[3]);
        for ci in 0..c {
            let start = (ci * tl + i + 1) * hw;
            for v in &mut zo.data_mut()[start..(ci + 1) * tl * hw] {
                *v += 0.5;
            }
        }
        let yo = vae.decode(&zo).expect("decode");
        let keep = (1 + i * st) * plane;
        assert_eq!(y.data()[..keep], yo.data()[..keep], "decoded frames ≤ {} changed", i * st);
        assert_ne!(y.data()[keep..], yo.data()[keep..]);
    }
}

#[test]
fn vae_save_load_gives_identical_outputs() {
    let vae = CausalVae::new(VaeConfig::tiny(), 21).expect("vae");
    let path = tmp("vae.safetensors");
    vae.save(&path).expect("save");
    let loaded = CausalVae::load(&path).expect("load");
    assert_eq!(loaded.config(), vae.config());
    let video = random_video(&[5, 3, 24, 16], 7);
    let z = vae.encode(&video).expect("encode");
    assert_eq!(bits(&z), bits(&loaded.encode(&video).expect("encode")));
    assert_eq!(bits(&vae.decode(&z).expect("decode")), bits(&loaded.decode(&z).expect("decode")));
    // load_weights into a differently seeded VAE of the same config
    let mut other = CausalVae::new(VaeConfig::tiny(), 99).expect("other");
    assert_ne!(bits(&other.encode(&video).expect("encode")), bits(&z));
    other.load_weights(&path).expect("load_weights");
    assert_eq!(bits(&other.encode(&video).expect("encode")), bits(&z));
    // ... but not into one with another config
    let mut small = CausalVae::new(VaeConfig::small(), 0).expect("small");
    let err = small.load_weights(&path).expect_err("config mismatch");
    assert!(err.to_string().contains("config"), "{err}");
}

#[test]
fn vae_load_is_strict_and_names_the_key() {
    let vae = CausalVae::new(VaeConfig::tiny(), 21).expect("vae");
    let path = tmp("vae_strict.safetensors");
    vae.save(&path).expect("save");
    let base = load_safetensors(&path).expect("read");
    let write = |name: &str, edit: Edit<'_>| -> PathBuf {
        let mut tensors: Vec<(String, Tensor)> = base.tensors.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        edit(&mut tensors);
        let p = tmp(name);
        save_safetensors(&p, &tensors, DType::F32, Some(base.metadata.clone())).expect("write");
        p
    };
    let missing = write("missing.safetensors", &|t| t.retain(|(k, _)| k != "decoder.mix.0.weight"));
    let err = CausalVae::load(&missing).expect_err("missing");
    assert!(err.to_string().contains("decoder.mix.0.weight"), "{err}");
    assert!(err.to_string().contains("missing"), "{err}");

    let extra = write("extra.safetensors", &|t| t.push(("encoder.surplus".into(), Tensor::zeros(&[2]))));
    let err = CausalVae::load(&extra).expect_err("extra");
    assert!(err.to_string().contains("encoder.surplus"), "{err}");

    let misshaped = write("misshaped.safetensors", &|t| {
        for (k, v) in t.iter_mut() {
            if k == "encoder.out.weight" {
                *v = Tensor::zeros(&[3, 32]);
            }
        }
    });
    let err = CausalVae::load(&misshaped).expect_err("mis-shaped");
    assert!(err.to_string().contains("encoder.out.weight"), "{err}");
    assert!(matches!(err, ModelError::Invalid { .. }), "{err}");

    // metadata: no config, or another format
    let tensors: Vec<(String, Tensor)> = base.tensors.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    let p = tmp("nometa.safetensors");
    save_safetensors(&p, &tensors, DType::F32, None).expect("write");
    let err = CausalVae::load(&p).expect_err("no metadata");
    assert!(err.to_string().contains("format"), "{err}");
    let mut meta = base.metadata.clone();
    meta.insert("config".into(), "{\"temporal_stride\": 4}".into());
    save_safetensors(&p, &tensors, DType::F32, Some(meta)).expect("write");
    let err = CausalVae::load(&p).expect_err("bad config");
    assert!(err.to_string().contains("config"), "{err}");
}

#[test]
fn vae_trains_loss_decreases_over_30_adamw_steps() {
    let mut vae = CausalVae::new(VaeConfig::tiny(), 5).expect("vae");
    // a smooth clip (learnable structure): a moving gradient
    let (t, h, w) = (5, 24, 16);
    let mut data = Vec::with_capacity(t * 3 * h * w);
    for f in 0..t {
        for c in 0..3 {
            for y in 0..h {
                for x in 0..w {
                    let v = ((x + f) as f32 * 0.3 + y as f32 * 0.1 + c as f32).sin();
                    data.push(v);
                }
            }
        }
    }
    let clip = Tensor::from_vec(data, &[1, t, 3, h, w]).expect("clip");
    let mut opt = AdamW::new(AdamWConfig { lr: 3e-3, weight_decay: 0.0, ..AdamWConfig::default() });
    let mut losses = vec![];
    for _ in 0..30 {
        let cpu = vae.cpu().clone();
        let mut g = Graph::new(&cpu);
        let x = g.constant("clip", clip.clone()).expect("constant");
        let loss = vae.reconstruction_loss(&mut g, x).expect("loss");
        losses.push(g.value(loss).expect("value").item().expect("item"));
        vae.store_mut().zero_grad();
        g.backward(loss, vae.store_mut()).expect("backward");
        opt.step(vae.store_mut(), 3e-3).expect("step");
    }
    let (first, last) = (losses[0], losses[29]);
    assert!(losses.iter().all(|l| l.is_finite()));
    assert!(last < 0.5 * first, "loss {first} → {last}: {losses:?}");
}
