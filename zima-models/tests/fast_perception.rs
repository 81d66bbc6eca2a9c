//! The Fast head's perception switches: the keypoint encoder and the conv stem, alone or
//! together (they learn, they are what the cached sampler computes, they survive a checkpoint,
//! they move the chunk) and the state input (off: the chunk does not depend on the state at all).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use zima_core::array::Array;
use zima_core::model::{ActionHead, FastRequest};
use zima_core::observation::ViewMask;
use zima_core::slots::{Mask, Slot};
use zima_core::vectors::StateVec;
use zima_models::config::{Config, ConvStemConfig, KeypointConfig};
use zima_models::engine::{Cpu, Graph, Rng, Tensor};
use zima_models::models::slow::layout_timesteps;
use zima_models::models::{FastActionHead, FastDit, FastInputs, SlowDit};
use zima_models::schedulers::UniPcScheduler;
use zima_models::sequence::Stream;

const A: usize = 100;

fn state(phase: f32) -> StateVec {
    let mask = Mask::from_slot(Slot::of_index(0).unwrap());
    let mut s = StateVec::zeros(mask);
    for (i, v) in s.values.iter_mut().enumerate() {
        *v = (i as f32 * 0.37 + phase).sin();
    }
    s.zero_masked();
    s
}

fn randn(n: usize, seed: u64) -> Vec<f32> {
    let mut rng = Rng::new(seed);
    (0..n).map(|_| rng.normal() as f32).collect()
}

fn obs(cfg: &Config, seed: u64) -> Array {
    let geo = zima_models::models::slow::geometry(cfg);
    Array::new(vec![geo.channels, 1, geo.height, geo.width], randn(geo.channels * geo.height * geo.width, seed))
        .unwrap()
}

fn text(cfg: &Config) -> Array {
    Array::new(vec![3, cfg.fast.text_dim], randn(3 * cfg.fast.text_dim, 4)).unwrap()
}

const KEYPOINTS: KeypointConfig = KeypointConfig { hidden: 8, keypoints: 4, channels: 0 };

/// An unguided request without a committed prefix.
fn request<'a>(
    observation: &'a Array,
    state: &'a StateVec,
    text: &'a Array,
    steps: usize,
    seed: u64,
) -> FastRequest<'a> {
    FastRequest { observation, view_mask: ViewMask::ALL, state, text, guidance: None, prefix: &[], steps, seed }
}

fn stem() -> ConvStemConfig {
    // tiny: 2×2 cells per view, one token: the second layer's 1×1 map feeds the tokens
    ConvStemConfig { widths: vec![4, 6], channels: 0, tokens: true }
}

/// A Fast head from Slow with the keypoint encoder and/or the conv stem.
fn perceiving(keypoints: bool, conv: bool) -> FastDit {
    let slow = SlowDit::new(&Config::tiny(), 2).unwrap();
    let mut fast = FastDit::from_slow(&slow).unwrap();
    if keypoints {
        fast.enable_keypoints(KEYPOINTS, 9).unwrap();
    }
    if conv {
        fast.enable_conv_stem(stem(), 10).unwrap();
    }
    fast
}

#[test]
fn the_perception_encoders_learn_and_move_the_chunk() {
    for (keypoints, conv) in [(true, false), (false, true), (true, true)] {
        perception_learns_and_moves_the_chunk(keypoints, conv);
    }
}

fn perception_learns_and_moves_the_chunk(keypoints: bool, conv: bool) {
    let mut fast = perceiving(keypoints, conv);
    let cfg = fast.config().clone();
    assert!(fast.enable_keypoints(KeypointConfig::default(), 1).is_err() == keypoints, "enabled twice");
    assert!(fast.enable_conv_stem(ConvStemConfig::default(), 1).is_err() == conv, "enabled twice");
    let mut fast = perceiving(keypoints, conv);
    let layout = fast.layout(cfg.action.horizon, &[true; 3]).unwrap();
    let dz = fast.geometry().token_dim();
    let to = cfg.video.grid().tokens_per_frame();
    let h = cfg.action.horizon;
    let ts = layout_timesteps(&layout, |s, _| if s == Stream::Action { 0.6 } else { 0.0 });
    let inp = FastInputs {
        layout: &layout,
        obs: Tensor::from_vec(randn(to * dz, 1), &[1, to, dz]).unwrap(),
        state: Tensor::from_vec(randn(2 * A, 2), &[1, 1, 2 * A]).unwrap(),
        action: Tensor::from_vec(randn(h * 2 * A, 3), &[1, h, 2 * A]).unwrap(),
        timesteps: &ts,
        text: Tensor::from_vec(randn(3 * cfg.fast.text_dim, 4), &[1, 3, cfg.fast.text_dim]).unwrap(),
    };
    let cpu = Cpu::new(1);
    let mut g = Graph::new(&cpu);
    let v = fast.forward(&mut g, &inp, None).unwrap();
    let t = g.constant("target", Tensor::from_vec(randn(h * A, 5), &[1, h, A]).unwrap()).unwrap();
    let loss = g.masked_mse(v, t, &Tensor::ones(&[1, h, A])).unwrap();
    let store = fast.store_mut();
    g.backward(loss, store).unwrap();
    let mut names = Vec::new();
    if keypoints {
        names.extend(["obs_keypoints.conv1.weight", "obs_keypoints.conv2.weight", "obs_keypoints.proj.weight"]);
    }
    if conv {
        names.extend(["obs_conv.0.weight", "obs_conv.1.weight", "obs_conv.proj.weight", "obs_conv.tokens.weight"]);
    }
    for name in names {
        let gr = store.grad(store.id(name).unwrap()).unwrap();
        assert!(gr.iter().any(|x| *x != 0.0), "no gradient reached {name}");
    }

    // the head: a checkpoint brings the encoder back, and the chunk is the same
    let dir = std::env::temp_dir().join(format!("zima-kp-{}-{keypoints}-{conv}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("fast.safetensors");
    fast.save(&path).unwrap();
    let loaded = FastDit::load(&path).unwrap();
    assert_eq!(loaded.config().fast_keypoints, keypoints.then_some(KEYPOINTS));
    assert_eq!(loaded.config().fast_conv, conv.then(stem));
    let _ = std::fs::remove_dir_all(&dir);
    let (a, b) = (FastActionHead::new("fast-dit", fast, 1), FastActionHead::new("fast-dit", loaded, 1));
    let (o, st, txt) = (obs(&cfg, 8), state(0.0), text(&cfg));
    let sched = UniPcScheduler::new(5.0).unwrap();
    let req = request(&o, &st, &txt, 2, 3);
    let chunk = a.predict(&req, &sched).unwrap();
    assert_eq!(b.predict(&req, &sched).unwrap(), chunk);
    // another observation moves the chunk
    let o2 = obs(&cfg, 18);
    let other = a.predict(&FastRequest { observation: &o2, ..req.clone() }, &sched).unwrap();
    assert_ne!(other, chunk);
}

#[test]
fn cached_sampling_with_keypoints_and_conv_stem_equals_the_full_pass() {
    cached_sampling_equals_the_full_pass(perceiving(true, true));
}

#[test]
fn without_patch_tokens_the_stem_alone_moves_the_chunk() {
    let slow = SlowDit::new(&Config::tiny(), 2).unwrap();
    let mut fast = FastDit::from_slow(&slow).unwrap();
    fast.enable_conv_stem(ConvStemConfig { tokens: false, ..stem() }, 10).unwrap();
    fast.set_obs_tokens(false).unwrap();
    let cfg = fast.config().clone();
    // the state token and the actions only
    assert_eq!(fast.layout(cfg.action.horizon, &[true; 3]).unwrap().len(), 1 + cfg.action.horizon);
    let head = FastActionHead::new("fast-dit", fast.clone(), 1);
    let (st, txt) = (state(0.0), text(&cfg));
    let sched = UniPcScheduler::new(5.0).unwrap();
    let (o1, o2) = (obs(&cfg, 8), obs(&cfg, 18));
    let req = |o| request(o, &st, &txt, 2, 3);
    assert_ne!(head.predict(&req(&o1), &sched).unwrap(), head.predict(&req(&o2), &sched).unwrap());
    // saved and loaded without them; conv tokens need them
    let dir = std::env::temp_dir().join(format!("zima-noobs-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("fast.safetensors");
    fast.save(&path).unwrap();
    assert!(!FastDit::load(&path).unwrap().config().action.obs_tokens);
    let _ = std::fs::remove_dir_all(&dir);
    let mut with_tokens = perceiving(false, true);
    assert!(with_tokens.set_obs_tokens(false).is_err());
    cached_sampling_equals_the_full_pass(fast);
}

fn cached_sampling_equals_the_full_pass(fast_dit: FastDit) {
    use zima_core::scheduler::sample;
    let cfg = fast_dit.config().clone();
    let head = FastActionHead::new("fast-dit", fast_dit.clone(), 1);
    let (o, st, txt) = (obs(&cfg, 8), state(0.0), text(&cfg));
    let sched = UniPcScheduler::new(5.0).unwrap();
    let req = request(&o, &st, &txt, 3, 4);
    let chunk = head.predict(&req, &sched).unwrap();
    let h = cfg.action.horizon;
    let layout = fast_dit.layout(h, &[true; 3]).unwrap();
    let geo = fast_dit.geometry();
    let dz = geo.token_dim();
    let mut obs_tok = Vec::new();
    geo.patchify(o.data(), 1, 0..1, &mut obs_tok).unwrap();
    let mut rng = Rng::new(4);
    let mut x: Vec<f32> = (0..h * A).map(|_| rng.normal() as f32).collect();
    let cpu = Cpu::new(1);
    sample(&sched, 3, &mut x, |xs, sigma| {
        let mut a = Vec::new();
        for s in xs.chunks(A) {
            zima_models::models::tokens::vector_token(s, st.mask, &mut a);
        }
        let mut st_tok = Vec::new();
        zima_models::models::tokens::vector_token(&st.values, st.mask, &mut st_tok);
        let ts = layout_timesteps(&layout, |s, _| if s == Stream::Action { sigma } else { 0.0 });
        let mut g = Graph::no_grad(&cpu);
        let inp = FastInputs {
            layout: &layout,
            obs: Tensor::from_vec(obs_tok.clone(), &[1, obs_tok.len() / dz, dz]).unwrap(),
            state: Tensor::from_vec(st_tok, &[1, 1, 2 * A]).unwrap(),
            action: Tensor::from_vec(a, &[1, h, 2 * A]).unwrap(),
            timesteps: &ts,
            text: Tensor::from_vec(
                zima_models::models::pad_text(txt.data(), 3, cfg.fast.text_dim, cfg.text_len),
                &[1, cfg.text_len, cfg.fast.text_dim],
            )
            .unwrap(),
        };
        let v = fast_dit.forward(&mut g, &inp, None).unwrap();
        Ok(g.value(v).unwrap().to_vec())
    })
    .unwrap();
    for k in 0..h {
        for i in st.mask.indices() {
            let d = (chunk.step(k)[i] - x[k * A + i]).abs();
            assert!(d < 1e-4, "step {k} slot {i} differs by {d}");
        }
    }
}

#[test]
fn without_state_input_the_chunk_ignores_the_state() {
    let slow = SlowDit::new(&Config::tiny(), 2).unwrap();
    let cfg = slow.config().clone();
    let (o, txt) = (obs(&cfg, 8), text(&cfg));
    let (s1, s2) = (state(0.0), state(1.3));
    let sched = UniPcScheduler::new(5.0).unwrap();
    let chunks = |on: bool| {
        let mut dit = FastDit::from_slow(&slow).unwrap();
        dit.set_state_input(on);
        let head = FastActionHead::new("fast-dit", dit, 1);
        let req = |s| request(&o, s, &txt, 2, 3);
        (head.predict(&req(&s1), &sched).unwrap(), head.predict(&req(&s2), &sched).unwrap())
    };
    let (a, b) = chunks(false);
    assert_eq!(a, b, "the state reached a head that does not read it");
    let (a, b) = chunks(true);
    assert_ne!(a, b);
}
