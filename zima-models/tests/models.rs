//! Slow/Fast DiT behaviour: parameter layout vs the shape-only count, attention isolation
//! (forbidden sources change nothing bit-for-bit, allowed ones do), rollouts, RTC prefix.

use zima_core::array::Array;
use zima_core::model::{ActionHead, FastRequest, SlowRequest, WorldModel};
use zima_core::observation::{Timestamp, ViewMask};
use zima_core::slots::{Mask, Slot};
use zima_core::vectors::StateVec;
use zima_models::config::{fast_param_shapes, slow_param_shapes, Config};
use zima_models::engine::{Cpu, Graph, Rng, Tensor};
use zima_models::models::slow::layout_timesteps;
use zima_models::models::{
    FastActionHead, FastDit, FastGuidance, FastInputs, SlowDit, SlowInputs, SlowWorldModel,
};
use zima_models::schedulers::{EulerScheduler, UniPcScheduler};
use zima_models::sequence::{SequenceLayout, Stream};

const A: usize = 100;

fn names_shapes(store: &zima_models::engine::ParamStore) -> Vec<(String, Vec<usize>)> {
    let mut v: Vec<_> = store
        .ids()
        .map(|id| {
            (
                store.name(id).unwrap().to_string(),
                store.value(id).unwrap().shape().to_vec(),
            )
        })
        .collect();
    v.sort();
    v
}

#[test]
fn constructed_models_match_the_shape_only_layout() {
    for cfg in [Config::tiny(), Config::small()] {
        let slow = SlowDit::new(&cfg, 1).unwrap();
        let mut want: Vec<_> = slow_param_shapes(&cfg)
            .into_iter()
            .map(|p| (p.name, p.shape))
            .collect();
        want.sort();
        assert_eq!(names_shapes(slow.store()), want, "slow {}", cfg.name);
        let fast = FastDit::new(&cfg, 1).unwrap();
        let mut want: Vec<_> = fast_param_shapes(&cfg)
            .into_iter()
            .map(|p| (p.name, p.shape))
            .collect();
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
    SlowCase {
        cfg,
        slow,
        layout,
        video,
        state,
        action,
        text,
        ts,
    }
}

/// Hidden outputs per token: video velocity rows then action rows, as `[token] -> values`.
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
    let v = g.value(pass.video).unwrap().to_vec();
    let a = g.value(pass.action.unwrap()).unwrap().to_vec();
    let dz = c.slow.geometry().token_dim();
    (
        v.chunks(dz).map(|r| r.to_vec()).collect(),
        a.chunks(A).map(|r| r.to_vec()).collect(),
    )
}

/// Token indices (within the video / action streams) of each layout segment.
fn stream_rows(layout: &SequenceLayout, stream: Stream, block: u32) -> Vec<usize> {
    let mut rows = Vec::new();
    let mut cursor = 0;
    for (n, s) in layout.segments().iter().enumerate() {
        let len = layout.offsets()[n + 1] - layout.offsets()[n];
        let same_kind = match stream {
            Stream::Context | Stream::Target => s.stream.is_video(),
            other => s.stream == other,
        };
        if !same_kind {
            continue;
        }
        if s.stream == stream && s.block == block {
            rows.extend(cursor..cursor + len);
        }
        cursor += len;
    }
    rows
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
    let (v0, a0) = slow_outputs(&base);
    let dz = base.slow.geometry().token_dim();
    let z0 = stream_rows(&base.layout, Stream::Target, 0);
    let z1 = stream_rows(&base.layout, Stream::Target, 1);
    let c0 = stream_rows(&base.layout, Stream::Context, 0);
    let c1 = stream_rows(&base.layout, Stream::Context, 1);
    let act0 = stream_rows(&base.layout, Stream::Action, 0);
    let act1 = stream_rows(&base.layout, Stream::Action, 1);
    assert!(!z0.is_empty() && !c1.is_empty() && !act0.is_empty());

    // the clean outcome of transition 0 (c_1) is forbidden for z_0, a_0 and c_0
    let mut c = slow_case([true; 3]);
    perturb(&mut c.video, &c1, dz);
    let (v, a) = slow_outputs(&c);
    assert!(rows_equal(&v0, &v, &z0), "z_0 saw c_1");
    assert!(rows_equal(&v0, &v, &c0), "c_0 saw c_1");
    assert!(rows_equal(&a0, &a, &act0), "a_0 saw c_1");
    assert!(!rows_equal(&v0, &v, &z1), "z_1 must see c_1");

    // another transition's target / actions / state are forbidden
    let mut c = slow_case([true; 3]);
    perturb(&mut c.video, &z1, dz);
    perturb(&mut c.action, &act1, 2 * A);
    perturb(&mut c.state, &[1], 2 * A);
    let (v, a) = slow_outputs(&c);
    assert!(rows_equal(&v0, &v, &z0), "z_0 saw block 1");
    assert!(rows_equal(&a0, &a, &act0), "a_0 saw block 1");
    assert!(rows_equal(&v0, &v, &c0) && rows_equal(&v0, &v, &c1), "context saw targets");

    // allowed sources do influence: c_0 → z_0, s_0 → a_0, a_0 → z_0, z_0 → a_0
    let mut c = slow_case([true; 3]);
    perturb(&mut c.video, &c0, dz);
    let (v, _) = slow_outputs(&c);
    assert!(!rows_equal(&v0, &v, &z0));
    let mut c = slow_case([true; 3]);
    perturb(&mut c.state, &[0], 2 * A);
    let (v, a) = slow_outputs(&c);
    assert!(!rows_equal(&a0, &a, &act0) && !rows_equal(&v0, &v, &z0));
    assert!(rows_equal(&v0, &v, &c0), "context saw the state");
    let mut c = slow_case([true; 3]);
    perturb(&mut c.action, &act0, 2 * A);
    let (v, _) = slow_outputs(&c);
    assert!(!rows_equal(&v0, &v, &z0), "z_0 must see a_0");
    let mut c = slow_case([true; 3]);
    perturb(&mut c.video, &z0, dz);
    let (_, a) = slow_outputs(&c);
    assert!(!rows_equal(&a0, &a, &act0), "a_0 must see z_0");
}

#[test]
fn padded_views_do_not_influence_anything() {
    let base = slow_case([true, false, true]);
    let (v0, a0) = slow_outputs(&base);
    let dz = base.slow.geometry().token_dim();
    // tokens of view 1 in the video stream
    let grid = base.cfg.video.grid();
    let tpf = grid.tokens_per_frame();
    let per_view = grid.view_rows * grid.cols;
    let mut pad_rows = Vec::new();
    let mut real_rows = Vec::new();
    let tv = base.video.len() / dz;
    for r in 0..tv {
        let view = (r % tpf) / per_view;
        if view == 1 {
            pad_rows.push(r);
        } else {
            real_rows.push(r);
        }
    }
    let mut c = slow_case([true, false, true]);
    perturb(&mut c.video, &pad_rows, dz);
    let (v, a) = slow_outputs(&c);
    assert!(rows_equal(&v0, &v, &real_rows));
    assert!(rows_equal(&a0, &a, &(0..a0.len()).collect::<Vec<_>>()));
}

fn text(cfg: &Config) -> Array {
    let mut rng = Rng::new(4);
    Array::new(
        vec![3, cfg.slow.text_dim],
        (0..3 * cfg.slow.text_dim).map(|_| rng.normal() as f32).collect(),
    )
    .unwrap()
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
    Array::new(
        vec![geo.channels, frames, geo.height, geo.width],
        (0..n).map(|_| rng.normal() as f32).collect(),
    )
    .unwrap()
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

/// Fast hidden states of every token as rows.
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
    (
        hv.chunks(cfg.fast.dim).map(|r| r.to_vec()).collect(),
        av.chunks(A).map(|r| r.to_vec()).collect(),
    )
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
