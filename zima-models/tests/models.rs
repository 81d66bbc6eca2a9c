//! Slow/Fast DiT behaviour: parameter layout vs the shape-only count, attention isolation
//! (forbidden sources change nothing bit-for-bit, allowed ones do), rollouts, RTC prefix.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use zima_core::array::Array;
use zima_core::model::{ActionHead, FastRequest, Guidance, ModelError, SlowRequest, WorldModel};
use zima_core::observation::{Timestamp, ViewMask};
use zima_core::slots::{Mask, Slot};
use zima_core::vectors::StateVec;
use zima_models::config::{fast_param_shapes, slow_param_shapes, Config};
use zima_models::engine::{Cpu, Graph, Rng, Tensor};
use zima_models::models::slow::layout_timesteps;
use zima_models::models::{FastActionHead, FastDit, FastGuidance, FastInputs, SlowDit, SlowInputs, SlowWorldModel};
use zima_models::schedulers::{EulerScheduler, UniPcScheduler};
use zima_models::sequence::{SequenceLayout, Stream};

const A: usize = 100;

fn names_shapes(store: &zima_models::engine::ParamStore) -> Vec<(String, Vec<usize>)> {
    let mut v: Vec<_> = store
        .ids()
        .map(|id| (store.name(id).unwrap().to_string(), store.value(id).unwrap().shape().to_vec()))
        .collect();
    v.sort();
    v
}

#[test]
fn constructed_models_match_the_shape_only_layout() {
    let mut with_keypoints = Config::tiny();
    with_keypoints.fast_keypoints = Some(zima_models::config::KeypointConfig::default());
    let mut with_conv = Config::mini_px();
    with_conv.fast_conv =
        Some(zima_models::config::ConvStemConfig { widths: vec![8, 16, 12], channels: 48, tokens: false });
    for cfg in [Config::tiny(), Config::small(), with_keypoints, with_conv] {
        let slow = SlowDit::new(&cfg, 1).unwrap();
        let mut want: Vec<_> = slow_param_shapes(&cfg).into_iter().map(|p| (p.name, p.shape)).collect();
        want.sort();
        assert_eq!(names_shapes(slow.store()), want, "slow {}", cfg.name);
        let fast = FastDit::new(&cfg, 1).unwrap();
        let mut want: Vec<_> = fast_param_shapes(&cfg).into_iter().map(|p| (p.name, p.shape)).collect();
        want.sort();
        assert_eq!(names_shapes(fast.store()), want, "fast {}", cfg.name);
    }
}

struct SlowCase {
    cfg: Config,
    slow: SlowDit,
    layout: SequenceLayout,
    video: Vec<f32>,
    state: Vec<f32>,
    action: Vec<f32>,
    text: Vec<f32>,
    ts: Vec<f32>,
}

fn slow_case(view_valid: [bool; 3]) -> SlowCase {
    let cfg = Config::tiny();
    let slow = SlowDit::new(&cfg, 3).unwrap();
    let layout = slow.training_layout(false, &view_valid).unwrap();
    let tv = layout.stream_len(Stream::Context) + layout.stream_len(Stream::Target);
    let dz = slow.geometry().token_dim();
    let mut rng = Rng::new(9);
    let mut randv = |n: usize| (0..n).map(|_| rng.normal() as f32).collect::<Vec<f32>>();
    let video = randv(tv * dz);
    let state = randv(layout.stream_len(Stream::State) * 2 * A);
    let action = randv(layout.stream_len(Stream::Action) * 2 * A);
    let text = randv(5 * cfg.slow.text_dim);
    let ts = layout_timesteps(&layout, |s, b| match s {
        Stream::Target | Stream::Action => 0.3 + 0.4 * b as f32,
        _ => 0.0,
    });
    SlowCase { cfg, slow, layout, video, state, action, text, ts }
}

/// Final hidden state of every token of the layout, as rows.
fn slow_outputs(c: &SlowCase) -> (Vec<Vec<f32>>, Vec<Vec<f32>>) {
    let cpu = Cpu::new(1);
    let mut g = Graph::no_grad(&cpu);
    let tv = c.video.len() / c.slow.geometry().token_dim();
    let na = c.layout.stream_len(Stream::Action);
    let ns = c.layout.stream_len(Stream::State);
    let pass = c
        .slow
        .forward(
            &mut g,
            &SlowInputs {
                layout: &c.layout,
                video: Tensor::from_vec(c.video.clone(), &[1, tv, c.slow.geometry().token_dim()]).unwrap(),
                state: Some(Tensor::from_vec(c.state.clone(), &[1, ns, 2 * A]).unwrap()),
                action: Some(Tensor::from_vec(c.action.clone(), &[1, na, 2 * A]).unwrap()),
                timesteps: &c.ts,
                text: Tensor::from_vec(c.text.clone(), &[1, 5, c.cfg.slow.text_dim]).unwrap(),
            },
            c.cfg.guidance_layers,
        )
        .unwrap();
    let h = g.value(pass.hidden).unwrap().to_vec();
    let a = g.value(pass.action.unwrap()).unwrap().to_vec();
    (h.chunks(c.cfg.slow.dim).map(|r| r.to_vec()).collect(), a.chunks(A).map(|r| r.to_vec()).collect())
}

/// `(rows in the stream's input tensor, rows in the layout)` of segment (stream, block).
fn seg_rows(layout: &SequenceLayout, stream: Stream, block: u32) -> (Vec<usize>, Vec<usize>) {
    let (mut input, mut seq) = (Vec::new(), Vec::new());
    let mut cursor = 0;
    for (n, s) in layout.segments().iter().enumerate() {
        let (a, b) = (layout.offsets()[n], layout.offsets()[n + 1]);
        let same_kind = match stream {
            Stream::Context | Stream::Target => s.stream.is_video(),
            other => s.stream == other,
        };
        if !same_kind {
            continue;
        }
        if s.stream == stream && s.block == block {
            input.extend(cursor..cursor + b - a);
            seq.extend(a..b);
        }
        cursor += b - a;
    }
    (input, seq)
}

fn perturb(v: &mut [f32], rows: &[usize], width: usize) {
    for &r in rows {
        for x in &mut v[r * width..(r + 1) * width] {
            *x += 0.5;
        }
    }
}

fn rows_equal(a: &[Vec<f32>], b: &[Vec<f32>], rows: &[usize]) -> bool {
    rows.iter().all(|&r| a[r].iter().zip(&b[r]).all(|(x, y)| x.to_bits() == y.to_bits()))
}

#[test]
fn slow_targets_never_see_their_outcome_or_other_transitions() {
    let base = slow_case([true; 3]);
    let (h0, a0) = slow_outputs(&base);
    let dz = base.slow.geometry().token_dim();
    let l = &base.layout;
    let (z0i, z0) = seg_rows(l, Stream::Target, 0);
    let (z1i, z1) = seg_rows(l, Stream::Target, 1);
    let (c0i, c0) = seg_rows(l, Stream::Context, 0);
    let (c1i, c1) = seg_rows(l, Stream::Context, 1);
    let (a0i, act0) = seg_rows(l, Stream::Action, 0);
    let (a1i, act1) = seg_rows(l, Stream::Action, 1);
    let (_, s0) = seg_rows(l, Stream::State, 0);
    let (_, s1) = seg_rows(l, Stream::State, 1);
    assert!(!z0.is_empty() && !c1.is_empty() && !act0.is_empty());
    let a0_out: Vec<usize> = (0..a0i.len()).collect();

    // the clean outcome of transition 0 (c_1) is forbidden for z_0, a_0, s_0 and c_0
    let mut c = slow_case([true; 3]);
    perturb(&mut c.video, &c1i, dz);
    let (h, a) = slow_outputs(&c);
    for (rows, what) in [(&z0, "z_0"), (&c0, "c_0"), (&act0, "a_0"), (&s0, "s_0")] {
        assert!(rows_equal(&h0, &h, rows), "{what} saw c_1");
    }
    assert!(rows_equal(&a0, &a, &a0_out), "a_0 velocity saw c_1");
    assert!(!rows_equal(&h0, &h, &z1), "z_1 must see c_1");
    assert!(!rows_equal(&h0, &h, &s1), "s_1 must see c_1 (clean history)");

    // another transition's target / actions / state are forbidden
    let mut c = slow_case([true; 3]);
    perturb(&mut c.video, &z1i, dz);
    perturb(&mut c.action, &a1i, 2 * A);
    perturb(&mut c.state, &[1], 2 * A);
    let (h, a) = slow_outputs(&c);
    for (rows, what) in [(&z0, "z_0"), (&act0, "a_0"), (&s0, "s_0"), (&c0, "c_0"), (&c1, "c_1")] {
        assert!(rows_equal(&h0, &h, rows), "{what} saw block 1's target/actions/state");
    }
    assert!(rows_equal(&a0, &a, &a0_out));
    assert!(!rows_equal(&h0, &h, &act1) && !rows_equal(&h0, &h, &z1));
    // targets are forbidden for every context and state token
    let mut c = slow_case([true; 3]);
    perturb(&mut c.video, &z0i, dz);
    perturb(&mut c.action, &a0i, 2 * A);
    let (h, _) = slow_outputs(&c);
    for (rows, what) in [(&c0, "c_0"), (&c1, "c_1"), (&s0, "s_0"), (&s1, "s_1")] {
        assert!(rows_equal(&h0, &h, rows), "{what} saw a target");
    }
    assert!(!rows_equal(&h0, &h, &z0) && !rows_equal(&h0, &h, &act0));

    // allowed sources do influence: c_0 → z_0, c_0 → c_1, s_0 → a_0/z_0, a_0 → z_0, z_0 → a_0
    let mut c = slow_case([true; 3]);
    perturb(&mut c.video, &c0i, dz);
    let (h, _) = slow_outputs(&c);
    assert!(!rows_equal(&h0, &h, &z0) && !rows_equal(&h0, &h, &c1));
    let mut c = slow_case([true; 3]);
    perturb(&mut c.state, &[0], 2 * A);
    let (h, a) = slow_outputs(&c);
    assert!(!rows_equal(&a0, &a, &a0_out) && !rows_equal(&h0, &h, &z0));
    assert!(rows_equal(&h0, &h, &c0) && rows_equal(&h0, &h, &c1), "context saw the state");
    let mut c = slow_case([true; 3]);
    perturb(&mut c.action, &a0i, 2 * A);
    let (h, _) = slow_outputs(&c);
    assert!(!rows_equal(&h0, &h, &z0), "z_0 must see a_0");
    let mut c = slow_case([true; 3]);
    perturb(&mut c.video, &z0i, dz);
    let (_, a) = slow_outputs(&c);
    assert!(!rows_equal(&a0, &a, &a0_out), "a_0 must see z_0");
}

#[test]
fn padded_views_do_not_influence_anything() {
    let base = slow_case([true, false, true]);
    let (h0, a0) = slow_outputs(&base);
    let dz = base.slow.geometry().token_dim();
    let tokens = base.layout.tokens();
    let pad_seq: Vec<usize> = (0..tokens.len()).filter(|&t| tokens[t].view == Some(1)).collect();
    let real_seq: Vec<usize> = (0..tokens.len()).filter(|&t| tokens[t].view != Some(1)).collect();
    // video input rows of view 1
    let grid = base.cfg.video.grid();
    let per_view = grid.view_rows * grid.cols;
    let tpf = grid.tokens_per_frame();
    let tv = base.video.len() / dz;
    let pad_in: Vec<usize> = (0..tv).filter(|r| (r % tpf) / per_view == 1).collect();
    assert!(!pad_seq.is_empty() && !pad_in.is_empty());
    let mut c = slow_case([true, false, true]);
    perturb(&mut c.video, &pad_in, dz);
    let (h, a) = slow_outputs(&c);
    assert!(rows_equal(&h0, &h, &real_seq), "a padded view leaked");
    assert!(rows_equal(&a0, &a, &(0..a0.len()).collect::<Vec<_>>()));
    // and a real view does matter
    let real_in: Vec<usize> = (0..tv).filter(|r| (r % tpf) / per_view == 0).collect();
    let mut c = slow_case([true, false, true]);
    perturb(&mut c.video, &real_in, dz);
    let (_, a) = slow_outputs(&c);
    assert!(!rows_equal(&a0, &a, &(0..a0.len()).collect::<Vec<_>>()));
}

fn text(cfg: &Config) -> Array {
    let mut rng = Rng::new(4);
    Array::new(vec![3, cfg.slow.text_dim], (0..3 * cfg.slow.text_dim).map(|_| rng.normal() as f32).collect()).unwrap()
}

fn state() -> StateVec {
    let mask = Mask::from_slot(Slot::of_index(0).unwrap());
    let mut s = StateVec::zeros(mask);
    for (i, v) in s.values.iter_mut().enumerate() {
        *v = (i as f32 * 0.37).sin();
    }
    s.zero_masked();
    s
}

fn latents(cfg: &Config, frames: usize, seed: u64) -> Array {
    let geo = zima_models::models::slow::geometry(cfg);
    let n = geo.channels * frames * geo.height * geo.width;
    let mut rng = Rng::new(seed);
    Array::new(vec![geo.channels, frames, geo.height, geo.width], (0..n).map(|_| rng.normal() as f32).collect())
        .unwrap()
}

/// The largest absolute difference of two equal-length slices.
fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

#[test]
fn batched_rollouts_equal_one_rollout_per_request() {
    let cfg = Config::tiny();
    let slow = SlowWorldModel::new("slow-dit", SlowDit::new(&cfg, 5).unwrap(), 1);
    let unipc = UniPcScheduler::new(5.0).unwrap();
    let txt = text(&cfg);
    let mut other_txt = txt.clone();
    other_txt.data_mut()[0] += 1.0;
    let states: Vec<StateVec> = (0..3)
        .map(|i| {
            let mut s = state();
            s.values[0] += 0.3 * i as f32;
            s
        })
        .collect();
    // history context (3 latent frames) and a one-frame context; with and without state
    for frames in [1, 1 + cfg.video.latent_frames_per_chunk()] {
        let ctxs: Vec<Array> = (0..3).map(|i| latents(&cfg, frames, 20 + i)).collect();
        for with_state in [true, false] {
            let reqs: Vec<SlowRequest> = (0..3)
                .map(|i| SlowRequest {
                    context: &ctxs[i],
                    view_mask: ViewMask::ALL,
                    state: with_state.then(|| &states[i]),
                    text: if i == 1 { &other_txt } else { &txt },
                    steps: 2,
                    seed: 40 + i as u64,
                    observed_at: Timestamp(i as u64),
                })
                .collect();
            let batched = slow.rollout_group(&reqs, &unipc).unwrap();
            assert_eq!(batched.len(), 3);
            for (req, b) in reqs.iter().zip(&batched) {
                let one = slow.rollout(req, &unipc).unwrap();
                assert!(max_diff(one.video.data(), b.video.data()) < 1e-4, "video");
                match (&one.actions, &b.actions) {
                    (Some(x), Some(y)) => assert!(max_diff(&x.values, &y.values) < 1e-4, "actions"),
                    (None, None) => {}
                    _ => panic!("actions present in one rollout only"),
                }
                let (g1, gb) = (&one.guidance, &b.guidance);
                assert_eq!(g1.positions, gb.positions);
                assert_eq!(g1.valid, gb.valid);
                assert_eq!(g1.observed_at, gb.observed_at);
                assert_eq!(g1.steps.len(), gb.steps.len());
                for (s1, sb) in g1.steps.iter().zip(&gb.steps) {
                    for (l1, lb) in s1.iter().zip(sb) {
                        assert_eq!(l1.k.shape(), lb.k.shape());
                        assert!(max_diff(l1.k.data(), lb.k.data()) < 1e-4, "guidance K");
                        assert!(max_diff(l1.v.data(), lb.v.data()) < 1e-4, "guidance V");
                    }
                }
            }
            // the requests differ, and so do their rollouts
            assert!(max_diff(batched[0].video.data(), batched[1].video.data()) > 1e-3);
        }
    }
    // requests that cannot share a batch are refused, not mixed
    let (c1, c3) = (latents(&cfg, 1, 1), latents(&cfg, 1 + cfg.video.latent_frames_per_chunk(), 2));
    let st = state();
    let req = |c| SlowRequest {
        context: c,
        view_mask: ViewMask::ALL,
        state: Some(&st),
        text: &txt,
        steps: 2,
        seed: 1,
        observed_at: Timestamp(0),
    };
    assert!(slow.rollout_group(&[req(&c1), req(&c3)], &unipc).is_err());
    assert!(slow.rollout_group(&[req(&c1), SlowRequest { steps: 3, ..req(&c1) }], &unipc).is_err());
    assert!(slow.rollout_group(&[], &unipc).unwrap().is_empty());
}

#[test]
fn mixed_rollouts_through_the_trait_equal_one_rollout_per_request() {
    let cfg = Config::tiny();
    let slow = SlowWorldModel::new("slow-dit", SlowDit::new(&cfg, 5).unwrap(), 1);
    let wm: &dyn WorldModel = &slow;
    let unipc = UniPcScheduler::new(5.0).unwrap();
    let (txt, st) = (text(&cfg), state());
    let mut bad = state();
    bad.values[0] = f32::NAN;
    let ctxs: Vec<Array> = (0..4).map(|i| latents(&cfg, 1, 30 + i)).collect();
    let req = |i: usize| SlowRequest {
        context: &ctxs[i],
        view_mask: ViewMask::ALL,
        state: Some(&st),
        text: &txt,
        steps: 2,
        seed: 50 + i as u64,
        observed_at: Timestamp(i as u64),
    };
    // two that share a batch, one with another step count, one that is refused
    let reqs = vec![req(0), SlowRequest { steps: 3, ..req(1) }, req(2), SlowRequest { state: Some(&bad), ..req(3) }];
    let batched = wm.rollout_batch(&reqs, &unipc);
    assert_eq!(batched.len(), 4);
    for (r, b) in reqs.iter().zip(&batched).take(3) {
        let one = wm.rollout(r, &unipc).unwrap();
        let b = b.as_ref().unwrap();
        assert!(max_diff(one.video.data(), b.video.data()) < 1e-4);
        assert_eq!(one.guidance.steps.len(), b.guidance.steps.len());
    }
    assert!(matches!(batched[3], Err(ModelError::NonFinite { .. })), "{:?}", batched[3].as_ref().err());
    assert!(wm.rollout_batch(&[], &unipc).is_empty());
}

#[test]
fn batched_chunks_equal_one_chunk_per_request() {
    let cfg = Config::tiny();
    let slow = SlowWorldModel::new("slow-dit", SlowDit::new(&cfg, 5).unwrap(), 1);
    let fast = FastActionHead::new("fast-dit", FastDit::from_slow(slow.dit()).unwrap(), 1);
    let head: &dyn ActionHead = &fast;
    let unipc = UniPcScheduler::new(5.0).unwrap();
    let txt = text(&cfg);
    let mut other_txt = txt.clone();
    other_txt.data_mut()[0] += 1.0;
    let two_views = ViewMask([true, false, true]);
    let states: Vec<StateVec> = (0..5)
        .map(|i| {
            let mut s = state();
            s.values[0] += 0.3 * i as f32;
            if i == 4 {
                s.values[1] = f32::INFINITY;
            }
            s
        })
        .collect();
    let obs: Vec<Array> = (0..5).map(|i| latents(&cfg, 1, 60 + i)).collect();
    // each request its own rollout; request 3 sees two views (another layout: its own group)
    let guidance: Vec<std::sync::Arc<Guidance>> = (0..5)
        .map(|i| {
            let req = SlowRequest {
                context: &obs[i],
                view_mask: if i == 3 { two_views } else { ViewMask::ALL },
                state: Some(&states[0]),
                text: &txt,
                steps: 2,
                seed: 70 + i as u64,
                observed_at: Timestamp(i as u64),
            };
            slow.rollout(&req, &unipc).unwrap().guidance
        })
        .collect();
    let prefix: Vec<StateVec> = (0..2)
        .map(|k| {
            let mut p = state();
            p.values[0] = 0.2 * k as f32 - 0.1;
            p
        })
        .collect();
    for pre in [&[][..], &prefix[..]] {
        let reqs: Vec<FastRequest> = (0..5)
            .map(|i| FastRequest {
                observation: &obs[i],
                view_mask: if i == 3 { two_views } else { ViewMask::ALL },
                state: &states[i],
                text: if i == 1 { &other_txt } else { &txt },
                guidance: Some(&guidance[i]),
                prefix: pre,
                steps: 2,
                seed: 80 + i as u64,
            })
            .collect();
        let before = fast.passes();
        let batched = head.predict_batch(&reqs, &unipc);
        assert_eq!(batched.len(), 5);
        // two groups ({0, 1, 2} and {3}; 4 is refused before any pass), one pass per step each
        assert_eq!(fast.passes() - before, 2 * 2);
        for (i, (r, b)) in reqs.iter().zip(&batched).enumerate().take(4) {
            let one = head.predict(r, &unipc).unwrap();
            let b = b.as_ref().unwrap();
            assert!(max_diff(&one.values, &b.values) < 1e-4, "request {i}: {}", max_diff(&one.values, &b.values));
            for (k, p) in pre.iter().enumerate() {
                assert_eq!(b.step(k), &p.values[..], "request {i}: prefix step {k} not kept exactly");
            }
        }
        // the bad request gets its own error; the others differ from each other
        assert!(matches!(batched[4], Err(ModelError::NonFinite { .. })), "{:?}", batched[4].as_ref().err());
        let (c0, c2) = (batched[0].as_ref().unwrap(), batched[2].as_ref().unwrap());
        assert!(max_diff(&c0.values, &c2.values) > 1e-3);
    }
    assert!(head.predict_batch(&[], &unipc).is_empty());
}

#[test]
fn noise_scale_zero_gives_one_chunk_per_input_whatever_the_seed() {
    let cfg = Config::tiny();
    let slow = SlowWorldModel::new("slow-dit", SlowDit::new(&cfg, 5).unwrap(), 1);
    let dit = || FastDit::from_slow(slow.dit()).unwrap();
    let unipc = UniPcScheduler::new(5.0).unwrap();
    let (txt, st, obs) = (text(&cfg), state(), latents(&cfg, 1, 8));
    let req = |seed| FastRequest {
        observation: &obs,
        view_mask: ViewMask::ALL,
        state: &st,
        text: &txt,
        guidance: None,
        prefix: &[],
        steps: 2,
        seed,
    };
    let cold = FastActionHead::new("fast-dit", dit(), 1).with_noise_scale(0.0).unwrap();
    let (a, b) = (cold.predict(&req(1), &unipc).unwrap(), cold.predict(&req(2), &unipc).unwrap());
    assert_eq!(a.values, b.values, "scale 0: the seed must not matter");
    let warm = FastActionHead::new("fast-dit", dit(), 1);
    let (c, d) = (warm.predict(&req(1), &unipc).unwrap(), warm.predict(&req(2), &unipc).unwrap());
    assert_ne!(c.values, d.values, "scale 1: the seed draws the chunk");
    assert_ne!(a.values, c.values);
    for bad in [-0.1, 1.5, f32::NAN] {
        assert!(FastActionHead::new("fast-dit", dit(), 1).with_noise_scale(bad).is_err(), "{bad}");
    }
}

#[test]
fn rollout_and_fast_chunk_end_to_end() {
    let cfg = Config::tiny();
    let slow = SlowWorldModel::new("slow-dit", SlowDit::new(&cfg, 5).unwrap(), 1);
    let fast_dit = FastDit::from_slow(slow.dit()).unwrap();
    let fast = FastActionHead::new("fast-dit", fast_dit, 1);
    let txt = text(&cfg);
    let st = state();
    let ctx = latents(&cfg, 1, 7);
    let unipc = UniPcScheduler::new(5.0).unwrap();
    let req = SlowRequest {
        context: &ctx,
        view_mask: ViewMask::ALL,
        state: Some(&st),
        text: &txt,
        steps: 2,
        seed: 11,
        observed_at: Timestamp(5),
    };
    let out = slow.rollout(&req, &unipc).unwrap();
    let fpb = cfg.video.latent_frames_per_chunk();
    assert_eq!(out.video.shape()[1], fpb);
    let g = &out.guidance;
    assert_eq!(g.steps.len(), 2);
    assert_eq!(g.layers(), cfg.guidance_layers);
    let tv = (1 + fpb) * cfg.video.grid().tokens_per_frame();
    assert_eq!(g.positions.len(), tv);
    assert_eq!(g.steps[0][0].k.shape(), &[tv, cfg.slow.dim]);
    let acts = out.actions.clone().unwrap();
    assert_eq!(acts.horizon(), cfg.action.horizon / cfg.video.chunks);
    // deterministic in the seed, different for another seed
    let again = slow.rollout(&req, &unipc).unwrap();
    assert_eq!(again.video, out.video);
    let other = slow.rollout(&SlowRequest { seed: 12, ..req.clone() }, &unipc).unwrap();
    assert_ne!(other.video, out.video);
    // video-only rollout
    let vo = slow.rollout(&SlowRequest { state: None, ..req.clone() }, &unipc).unwrap();
    assert!(vo.actions.is_none());

    // Fast with the guidance and a committed prefix
    let prefix: Vec<StateVec> = (0..2)
        .map(|k| {
            let mut p = st.clone();
            p.values[0] = 0.1 * k as f32;
            p
        })
        .collect();
    let obs = latents(&cfg, 1, 8);
    let freq = FastRequest {
        observation: &obs,
        view_mask: ViewMask::ALL,
        state: &st,
        text: &txt,
        guidance: Some(g),
        prefix: &prefix,
        steps: 2,
        seed: 3,
    };
    let chunk = fast.predict(&freq, &unipc).unwrap();
    assert_eq!(chunk.horizon(), cfg.action.horizon);
    for (k, p) in prefix.iter().enumerate() {
        assert_eq!(chunk.step(k), &p.values[..], "prefix step {k} not kept");
    }
    assert!(chunk.check_finite().is_ok());
    // masked slots are zero
    for h in 0..chunk.horizon() {
        for (i, v) in chunk.step(h).iter().enumerate() {
            if !st.mask.get(i) {
                assert_eq!(*v, 0.0);
            }
        }
    }
    // guidance matters; the scheduler choice too
    let without = fast.predict(&FastRequest { guidance: None, ..freq.clone() }, &unipc).unwrap();
    assert_ne!(without.values, chunk.values);
    let euler = EulerScheduler::new(5.0).unwrap();
    let e = fast.predict(&freq, &euler).unwrap();
    assert_ne!(e.values, chunk.values);
    // guidance of another shape is rejected with an error, not a panic
    let mut bad = (**g).clone();
    bad.positions.pop();
    assert!(fast.predict(&FastRequest { guidance: Some(&bad), ..freq.clone() }, &unipc).is_err());
    // wrong observation shape
    let wrong = latents(&Config::small(), 1, 1);
    assert!(fast.predict(&FastRequest { observation: &wrong, ..freq.clone() }, &unipc).is_err());
}

#[test]
fn a_prepared_guidance_is_ready_and_the_current_one_stays_cached() {
    let cfg = Config::tiny();
    let slow = SlowWorldModel::new("slow-dit", SlowDit::new(&cfg, 5).unwrap(), 1);
    let fast = FastActionHead::new("fast-dit", FastDit::from_slow(slow.dit()).unwrap(), 1);
    let fresh = FastActionHead::new("fast-dit", FastDit::from_slow(slow.dit()).unwrap(), 1);
    let (txt, st, ctx, obs) = (text(&cfg), state(), latents(&cfg, 1, 7), latents(&cfg, 1, 8));
    let unipc = UniPcScheduler::new(5.0).unwrap();
    let rollout = |seed: u64| {
        let req = SlowRequest {
            context: &ctx,
            view_mask: ViewMask::ALL,
            state: Some(&st),
            text: &txt,
            steps: 2,
            seed,
            observed_at: Timestamp(seed),
        };
        slow.rollout(&req, &unipc).unwrap().guidance
    };
    let (g1, g2) = (rollout(11), rollout(12));
    fn req<'a>(obs: &'a Array, st: &'a StateVec, txt: &'a Array, g: &'a Guidance) -> FastRequest<'a> {
        FastRequest {
            observation: obs,
            view_mask: ViewMask::ALL,
            state: st,
            text: txt,
            guidance: Some(g),
            prefix: &[],
            steps: 2,
            seed: 3,
        }
    }
    let req = |g| req(&obs, &st, &txt, g);
    let c1 = fast.predict(&req(&g1), &unipc).unwrap();
    let after_first = fast.adaptations();
    assert!(after_first >= 1);
    // the Slow thread prepares the next guidance: both Slow steps, once
    fast.prepare_guidance(&g2).unwrap();
    assert_eq!(fast.adaptations(), after_first + g2.steps.len());
    // chunks with either guidance now compute nothing more, and equal a fresh head's
    assert_eq!(fast.predict(&req(&g1), &unipc).unwrap().values, c1.values);
    let c2 = fast.predict(&req(&g2), &unipc).unwrap();
    assert_eq!(fast.adaptations(), after_first + g2.steps.len());
    assert_eq!(c2.values, fresh.predict(&req(&g2), &unipc).unwrap().values);
    assert_ne!(c2.values, c1.values);
    // a guidance the head cannot read is refused by the preparation too
    let mut bad = (*g2).clone();
    bad.steps[0].pop();
    bad.steps[1].pop();
    assert!(fast.prepare_guidance(&bad).is_err());
}

/// Fast hidden states of every token as rows.
#[allow(clippy::too_many_arguments)]
fn fast_hidden(
    fast: &FastDit,
    layout: &SequenceLayout,
    obs: &[f32],
    st: &[f32],
    act: &[f32],
    ts: &[f32],
    txt: &[f32],
    guidance: Option<&FastGuidance>,
) -> (Vec<Vec<f32>>, Vec<Vec<f32>>) {
    let cfg = fast.config();
    let cpu = Cpu::new(1);
    let mut g = Graph::no_grad(&cpu);
    let dz = fast.geometry().token_dim();
    let h = cfg.action.horizon;
    let inp = FastInputs {
        layout,
        obs: Tensor::from_vec(obs.to_vec(), &[1, obs.len() / dz, dz]).unwrap(),
        state: Tensor::from_vec(st.to_vec(), &[1, 1, 2 * A]).unwrap(),
        action: Tensor::from_vec(act.to_vec(), &[1, h, 2 * A]).unwrap(),
        timesteps: ts,
        text: Tensor::from_vec(txt.to_vec(), &[1, 3, cfg.fast.text_dim]).unwrap(),
    };
    let out = fast.hidden(&mut g, &inp, guidance).unwrap();
    let hv = g.value(out.h).unwrap().to_vec();
    let v = fast.forward(&mut g, &inp, guidance).unwrap();
    let av = g.value(v).unwrap().to_vec();
    (hv.chunks(cfg.fast.dim).map(|r| r.to_vec()).collect(), av.chunks(A).map(|r| r.to_vec()).collect())
}

#[test]
fn fast_queries_attend_only_where_allowed() {
    let cfg = Config::tiny();
    let slow = SlowDit::new(&cfg, 2).unwrap();
    let fast = FastDit::from_slow(&slow).unwrap();
    let h = cfg.action.horizon;
    let valid = h - 2; // RTC offset δ = 2: the last two actions are padding
    let layout = fast.layout(valid, &[true; 3]).unwrap();
    let dz = fast.geometry().token_dim();
    let to = cfg.video.grid().tokens_per_frame();
    let mut rng = Rng::new(1);
    let mut randv = |n: usize| (0..n).map(|_| rng.normal() as f32).collect::<Vec<f32>>();
    let obs = randv(to * dz);
    let st = randv(2 * A);
    let act = randv(h * 2 * A);
    let txt = randv(3 * cfg.fast.text_dim);
    let tg = 2 * to;
    let gd = FastGuidance {
        layers: (0..cfg.fast.layers)
            .map(|_| {
                (
                    Tensor::from_vec(randv(tg * cfg.slow.dim), &[1, tg, cfg.slow.dim]).unwrap(),
                    Tensor::from_vec(randv(tg * cfg.slow.dim), &[1, tg, cfg.slow.dim]).unwrap(),
                )
            })
            .collect(),
        positions: (0..tg).map(|i| [(i / to) as f32, (i % to / 2) as f32, (i % 2) as f32]).collect(),
        valid: (0..tg).map(|i| i < tg - 3).collect(),
    };
    let ts = layout_timesteps(&layout, |s, _| if s == Stream::Action { 0.6 } else { 0.0 });
    let (h0, a0) = fast_hidden(&fast, &layout, &obs, &st, &act, &ts, &txt, Some(&gd));
    let obs_rows: Vec<usize> = (0..to).collect();
    let state_row = vec![to];
    let act_valid: Vec<usize> = (0..valid).collect();

    // actions and guidance never reach obs/state queries
    let mut act2 = act.clone();
    perturb(&mut act2, &(0..h).collect::<Vec<_>>(), 2 * A);
    let mut gd2 = gd.clone();
    for (k, v) in &mut gd2.layers {
        *k = Tensor::from_vec(k.to_vec().iter().map(|x| x + 1.0).collect(), k.shape()).unwrap();
        *v = Tensor::from_vec(v.to_vec().iter().map(|x| x + 1.0).collect(), v.shape()).unwrap();
    }
    let (h1, a1) = fast_hidden(&fast, &layout, &obs, &st, &act2, &ts, &txt, Some(&gd2));
    assert!(rows_equal(&h0, &h1, &obs_rows), "obs queries saw actions or guidance");
    assert!(rows_equal(&h0, &h1, &state_row), "state query saw actions or guidance");
    assert!(!rows_equal(&a0, &a1, &act_valid));
    // the state does not reach obs queries, and obs does not reach the state query
    let mut st2 = st.clone();
    perturb(&mut st2, &[0], 2 * A);
    let (h1, a1) = fast_hidden(&fast, &layout, &obs, &st2, &act, &ts, &txt, Some(&gd));
    assert!(rows_equal(&h0, &h1, &obs_rows));
    assert!(!rows_equal(&a0, &a1, &act_valid), "actions must see the state");
    let mut obs2 = obs.clone();
    perturb(&mut obs2, &obs_rows, dz);
    let (h1, a1) = fast_hidden(&fast, &layout, &obs2, &st, &act, &ts, &txt, Some(&gd));
    assert!(rows_equal(&h0, &h1, &state_row));
    assert!(!rows_equal(&a0, &a1, &act_valid), "actions must see the observation");
    // padded actions (RTC offset) and invalid guidance tokens influence nothing
    let mut act3 = act.clone();
    perturb(&mut act3, &[h - 1, h - 2], 2 * A);
    let mut gd3 = gd.clone();
    for (k, _) in &mut gd3.layers {
        let mut kv = k.to_vec();
        for x in &mut kv[(tg - 3) * cfg.slow.dim..] {
            *x += 3.0;
        }
        *k = Tensor::from_vec(kv, k.shape()).unwrap();
    }
    let (h1, a1) = fast_hidden(&fast, &layout, &obs, &st, &act3, &ts, &txt, Some(&gd3));
    assert!(rows_equal(&a0, &a1, &act_valid), "padding or invalid guidance leaked");
    assert!(rows_equal(&h0, &h1, &obs_rows));
    // the guidance does reach action queries; other actions too (non-causal)
    let mut gd4 = gd.clone();
    let (k, _) = &mut gd4.layers[0];
    *k = Tensor::from_vec(k.to_vec().iter().map(|x| x * 1.5).collect(), k.shape()).unwrap();
    let (_, a1) = fast_hidden(&fast, &layout, &obs, &st, &act, &ts, &txt, Some(&gd4));
    assert!(!rows_equal(&a0, &a1, &[0]), "action 0 must see the guidance");
    let mut act5 = act.clone();
    perturb(&mut act5, &[valid - 1], 2 * A);
    let (_, a1) = fast_hidden(&fast, &layout, &obs, &st, &act5, &ts, &txt, Some(&gd));
    assert!(!rows_equal(&a0, &a1, &[0]), "action 0 must see the last valid action");
}

#[test]
fn fast_training_step_reaches_adapters_and_never_the_cache() {
    let cfg = Config::tiny();
    let slow = SlowDit::new(&cfg, 2).unwrap();
    let mut fast = FastDit::from_slow(&slow).unwrap();
    let layout = fast.layout(cfg.action.horizon, &[true; 3]).unwrap();
    let dz = fast.geometry().token_dim();
    let to = cfg.video.grid().tokens_per_frame();
    let h = cfg.action.horizon;
    let mut rng = Rng::new(1);
    let mut randv = |n: usize| (0..n).map(|_| rng.normal() as f32).collect::<Vec<f32>>();
    let tg = to;
    let gd = FastGuidance {
        layers: vec![(
            Tensor::from_vec(randv(tg * cfg.slow.dim), &[1, tg, cfg.slow.dim]).unwrap(),
            Tensor::from_vec(randv(tg * cfg.slow.dim), &[1, tg, cfg.slow.dim]).unwrap(),
        )],
        positions: (0..tg).map(|i| [0.0, (i / 2) as f32, (i % 2) as f32]).collect(),
        valid: vec![true; tg],
    };
    let ts = layout_timesteps(&layout, |s, _| if s == Stream::Action { 0.6 } else { 0.0 });
    let inp = FastInputs {
        layout: &layout,
        obs: Tensor::from_vec(randv(to * dz), &[1, to, dz]).unwrap(),
        state: Tensor::from_vec(randv(2 * A), &[1, 1, 2 * A]).unwrap(),
        action: Tensor::from_vec(randv(h * 2 * A), &[1, h, 2 * A]).unwrap(),
        timesteps: &ts,
        text: Tensor::from_vec(randv(3 * cfg.fast.text_dim), &[1, 3, cfg.fast.text_dim]).unwrap(),
    };
    let target = Tensor::from_vec(randv(h * A), &[1, h, A]).unwrap();
    let cpu = Cpu::new(1);
    let mut g = Graph::new(&cpu);
    let v = fast.forward(&mut g, &inp, Some(&gd)).unwrap();
    let t = g.constant("target", target).unwrap();
    let loss = g.masked_mse(v, t, &Tensor::ones(&[1, h, A])).unwrap();
    let store = fast.store_mut();
    g.backward(loss, store).unwrap();
    let gk = store.grad(store.id("blocks.0.guidance.k.weight").unwrap()).unwrap();
    assert!(gk.iter().any(|x| *x != 0.0), "no gradient reached the key adapter");
    let gp = store.grad(store.id("patch_embedding.weight").unwrap()).unwrap();
    assert!(gp.iter().any(|x| *x != 0.0));
}

#[test]
fn cached_sampling_equals_the_full_pass() {
    use zima_core::scheduler::sample;
    let cfg = Config::tiny();
    let dit = SlowDit::new(&cfg, 5).unwrap();
    let slow = SlowWorldModel::new("slow-dit", dit.clone(), 1);
    let fast_dit = FastDit::from_slow(&dit).unwrap();
    let fast = FastActionHead::new("fast-dit", fast_dit.clone(), 1);
    let txt = text(&cfg);
    let st = state();
    let fpb = cfg.video.latent_frames_per_chunk();
    let ctx = latents(&cfg, 1 + fpb, 7); // c_0 plus one history block
    let sched = UniPcScheduler::new(5.0).unwrap();
    let req = SlowRequest {
        context: &ctx,
        view_mask: ViewMask([true, true, false]),
        state: Some(&st),
        text: &txt,
        steps: 3,
        seed: 11,
        observed_at: Timestamp(0),
    };
    let out = slow.rollout(&req, &sched).unwrap();

    // the same rollout with full passes
    let geo = dit.geometry();
    let layout = dit.rollout_layout(1 + fpb, true, &[true, true, false]).unwrap();
    let tz = layout.stream_len(Stream::Target);
    let na = layout.stream_len(Stream::Action);
    let dz = geo.token_dim();
    let mut rng = Rng::new(11);
    let mut x: Vec<f32> = (0..tz * dz + na * A).map(|_| rng.normal() as f32).collect();
    let mut ctx_tok = Vec::new();
    geo.patchify(ctx.data(), 1 + fpb, 0..1 + fpb, &mut ctx_tok).unwrap();
    let tv = layout.stream_len(Stream::Context) + tz;
    let cpu = Cpu::new(1);
    let mut last_k = Vec::new();
    sample(&sched, 3, &mut x, |xs, sigma| {
        let mut video = ctx_tok.clone();
        video.extend_from_slice(&xs[..tz * dz]);
        let mut st_tok = Vec::new();
        zima_models::models::tokens::vector_token(&st.values, st.mask, &mut st_tok);
        let mut a = Vec::new();
        for k in 0..na {
            zima_models::models::tokens::vector_token(&xs[tz * dz + k * A..tz * dz + (k + 1) * A], st.mask, &mut a);
        }
        let ts =
            layout_timesteps(&layout, |s, _| if matches!(s, Stream::Target | Stream::Action) { sigma } else { 0.0 });
        let mut g = Graph::no_grad(&cpu);
        let pass = dit
            .forward(
                &mut g,
                &SlowInputs {
                    layout: &layout,
                    video: Tensor::from_vec(video, &[1, tv, dz]).unwrap(),
                    state: Some(Tensor::from_vec(st_tok, &[1, 1, 2 * A]).unwrap()),
                    action: Some(Tensor::from_vec(a, &[1, na, 2 * A]).unwrap()),
                    timesteps: &ts,
                    text: Tensor::from_vec(
                        zima_models::models::pad_text(txt.data(), 3, cfg.slow.text_dim, cfg.text_len),
                        &[1, cfg.text_len, cfg.slow.text_dim],
                    )
                    .unwrap(),
                },
                cfg.guidance_layers,
            )
            .unwrap();
        last_k = g.value(pass.kv[0].0).unwrap().to_vec();
        let mut v = g.value(pass.video.unwrap()).unwrap().to_vec();
        v.extend(g.value(pass.action.unwrap()).unwrap().to_vec());
        Ok(v)
    })
    .unwrap();
    let video_full = geo.unpatchify(&x[..tz * dz], fpb).unwrap();
    let diff = video_full.iter().zip(out.video.data()).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(diff < 1e-4, "cached Slow rollout differs from the full pass by {diff}");
    let acts = out.actions.unwrap();
    for k in 0..na {
        for i in st.mask.indices() {
            let d = (acts.step(k)[i] - x[tz * dz + k * A + i]).abs();
            assert!(d < 1e-4, "action {k} slot {i} differs by {d}");
        }
    }
    let gk = out.guidance.steps[2][0].k.data();
    let kd = gk.iter().zip(&last_k).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(kd < 1e-4, "exported K differ by {kd}");

    // Fast: cached chunk vs full passes, with a prefix and the guidance
    let prefix = vec![st.clone()];
    let obs = latents(&cfg, 1, 8);
    let freq = FastRequest {
        observation: &obs,
        view_mask: ViewMask([true, true, false]),
        state: &st,
        text: &txt,
        guidance: Some(&out.guidance),
        prefix: &prefix,
        steps: 3,
        seed: 4,
    };
    let chunk = fast.predict(&freq, &sched).unwrap();
    let h = cfg.action.horizon;
    let flayout = fast_dit.layout(h, &[true, true, false]).unwrap();
    let mut rng = Rng::new(4);
    let mut x: Vec<f32> = (0..(h - 1) * A).map(|_| rng.normal() as f32).collect();
    let mut obs_tok = Vec::new();
    geo.patchify(obs.data(), 1, 0..1, &mut obs_tok).unwrap();
    let mut step = 0;
    sample(&sched, 3, &mut x, |xs, sigma| {
        let gd = FastGuidance::from_guidance(&out.guidance, step).unwrap();
        step += 1;
        let mut full = st.values.to_vec();
        full.extend_from_slice(xs);
        let mut a = Vec::new();
        for s in full.chunks(A) {
            zima_models::models::tokens::vector_token(s, st.mask, &mut a);
        }
        let mut st_tok = Vec::new();
        zima_models::models::tokens::vector_token(&st.values, st.mask, &mut st_tok);
        let mut ts = layout_timesteps(&flayout, |s, _| if s == Stream::Action { sigma } else { 0.0 });
        let a0 = flayout.offsets()[2];
        ts[a0] = 0.0;
        let mut g = Graph::no_grad(&cpu);
        let inp = FastInputs {
            layout: &flayout,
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
        let v = fast_dit.forward(&mut g, &inp, Some(&gd)).unwrap();
        Ok(g.value(v).unwrap().to_vec()[A..].to_vec())
    })
    .unwrap();
    for k in 1..h {
        for i in st.mask.indices() {
            let d = (chunk.step(k)[i] - x[(k - 1) * A + i]).abs();
            assert!(d < 1e-4, "Fast step {k} slot {i} differs by {d}");
        }
    }
    // the head keeps the instruction's cross-attention K/V: a new instruction is not served
    // the previous one's, and the first one again gives the same chunk bit for bit
    let other_txt = Array::new(txt.shape().to_vec(), txt.data().iter().map(|v| -v).collect()).unwrap();
    let other = fast.predict(&FastRequest { text: &other_txt, ..freq.clone() }, &sched).unwrap();
    let moved = (1..h)
        .flat_map(|k| st.mask.indices().map(move |i| (k, i)))
        .map(|(k, i)| (other.step(k)[i] - chunk.step(k)[i]).abs())
        .fold(0.0f32, f32::max);
    assert!(moved > 1e-5, "another instruction gave the same chunk (max difference {moved})");
    let again = fast.predict(&freq, &sched).unwrap();
    assert_eq!(again, chunk, "the same request after another instruction changed the chunk");
}
