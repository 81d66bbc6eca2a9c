//! Each training stage lowers its held-out loss on a small structured dataset (`tiny` preset);
//! the margin is one a broken gradient (or a frozen model) cannot meet.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use zima_core::array::Array;
use zima_core::observation::ViewMask;
use zima_core::slots::{Mask, Slot};
use zima_core::vectors::{ActionChunk, StateVec};
use zima_models::config::Config;
use zima_models::engine::optim::LrSchedule;
use zima_models::engine::Rng;
use zima_models::models::slow::geometry;
use zima_models::models::{FastDit, SlowDit, SlowWorldModel};
use zima_train::train::{FastSample, FastTrainConfig, FastTrainer, SlowSample, SlowTrainConfig, SlowTrainer};

fn mask() -> Mask {
    Mask::from_slot(Slot::of_index(0).unwrap())
}

/// Clip `n`: a smooth scene drifting in time; the state drives the actions linearly.
fn clip(cfg: &Config, n: u64, video_only: bool) -> SlowSample {
    let geo = geometry(cfg);
    let frames = 1 + cfg.video.chunks * cfg.video.latent_frames_per_chunk();
    let mut rng = Rng::new(100 + n);
    let base: Vec<f32> = (0..geo.channels).map(|_| rng.normal() as f32).collect();
    let drift = rng.normal() as f32 * 0.3;
    let mut lat = Vec::with_capacity(geo.channels * frames * geo.height * geo.width);
    for (c, b) in base.iter().enumerate() {
        for t in 0..frames {
            for y in 0..geo.height {
                for x in 0..geo.width {
                    lat.push(b + drift * t as f32 + 0.2 * ((y + x + c) as f32).sin());
                }
            }
        }
    }
    let latents = Array::new(vec![geo.channels, frames, geo.height, geo.width], lat).unwrap();
    let k = cfg.video.chunks;
    let na = cfg.action.horizon / k;
    let m = mask();
    let (states, actions) = if video_only {
        (None, None)
    } else {
        let mut st = Vec::new();
        let mut ac = Vec::new();
        for i in 0..k {
            let mut s = StateVec::zeros(m);
            for d in m.indices() {
                s.values[d] = base[d % base.len()] * 0.5 + 0.1 * i as f32;
            }
            let mut c = ActionChunk::zeros(na, m);
            for h in 0..na {
                for d in m.indices() {
                    c.step_mut(h)[d] = 0.5 * s.values[d] + drift * (h + 1) as f32 * 0.1;
                }
            }
            st.push(s);
            ac.push(c);
        }
        (Some(st), Some(ac))
    };
    let text = Array::new(
        vec![4, cfg.slow.text_dim],
        (0..4 * cfg.slow.text_dim).map(|i| ((i as f32) * 0.01 + n as f32).sin()).collect(),
    )
    .unwrap();
    SlowSample { latents, view_mask: ViewMask::ALL, states, actions, text }
}

/// Latent frame `t` of `[Cz, T, h, w]` latents as `[Cz, 1, h, w]`.
fn latent_frame(latents: &Array, t: usize) -> Array {
    zima_train::train::latent_frame(latents, t).unwrap()
}

fn train_slow(video_only: bool) -> (f32, f32, f32, f32) {
    let cfg = Config::tiny();
    let data: Vec<SlowSample> = (0..6).map(|n| clip(&cfg, n, video_only)).collect();
    let tc = SlowTrainConfig {
        schedule: LrSchedule::WarmupConstant { peak: 2e-3, warmup: 10 },
        video_only,
        seed: 3,
        ..Default::default()
    };
    let mut tr = SlowTrainer::new(SlowDit::new(&cfg, 1).unwrap(), tc, 1);
    let before = tr.eval(&data, 77).unwrap();
    for step in 0..150 {
        let batch: Vec<SlowSample> = (0..3).map(|i| data[(step * 3 + i) % data.len()].clone()).collect();
        let r = tr.step(&batch, step as u64).unwrap();
        assert!(r.loss.is_finite() && r.grad_norm.is_finite());
    }
    let after = tr.eval(&data, 77).unwrap();
    (before.loss_vid, after.loss_vid, before.loss_act, after.loss_act)
}

#[test]
fn stage_one_video_pretraining_lowers_the_video_loss() {
    let (b, a, ba, aa) = train_slow(true);
    assert_eq!((ba, aa), (0.0, 0.0), "video-only has no action loss");
    eprintln!("stage I video loss {b} → {a}");
    assert!(a < 0.6 * b, "video loss {b} → {a}");
}

#[test]
fn stage_two_video_action_training_lowers_both_losses() {
    let (bv, av, ba, aa) = train_slow(false);
    eprintln!("stage II video loss {bv} → {av}, action loss {ba} → {aa}");
    assert!(av < 0.6 * bv, "video loss {bv} → {av}");
    assert!(aa < 0.6 * ba, "action loss {ba} → {aa}");
}

#[test]
fn mixed_batches_of_video_only_and_action_clips_train() {
    let cfg = Config::tiny();
    let mut tr = SlowTrainer::new(SlowDit::new(&cfg, 1).unwrap(), SlowTrainConfig::default(), 1);
    let mut padded = clip(&cfg, 2, false);
    padded.view_mask = ViewMask([true, false, true]);
    let batch = vec![clip(&cfg, 0, true), clip(&cfg, 1, false), padded];
    let r = tr.step(&batch, 0).unwrap();
    assert!(r.loss > 0.0 && r.loss_act > 0.0 && r.loss_vid > 0.0);
    // a wrongly shaped clip is named
    let mut bad = clip(&cfg, 3, false);
    bad.latents = Array::new(vec![1, 1, 1, 1], vec![0.0]).unwrap();
    let e = tr.step(&[clip(&cfg, 0, false), bad], 1).unwrap_err().to_string();
    assert!(e.contains("sample 1") && e.contains("latents"), "{e}");
}

/// The video-only split's guarantee: a clip without states and actions (a `video_only` data
/// entry, or stage I) reaches the video loss only — no action loss, no gradient into the
/// state/action embeddings or the action head, no action estimate.
#[test]
fn video_only_clips_never_reach_an_action_loss() {
    let cfg = Config::tiny();
    let mut tr = SlowTrainer::new(SlowDit::new(&cfg, 1).unwrap(), SlowTrainConfig::default(), 1);
    let video = vec![clip(&cfg, 0, true), clip(&cfg, 1, true)];
    let r = tr.step(&video, 0).unwrap();
    assert!(r.loss_vid > 0.0 && r.grad_norm > 0.0, "{r:?}");
    assert_eq!(r.loss_act, 0.0);
    let action_params: Vec<_> = tr
        .dit
        .store()
        .ids()
        .filter(|&id| {
            let n = tr.dit.store().name(id).unwrap();
            n.starts_with("action_") || n.starts_with("state_embedding")
        })
        .collect();
    assert!(action_params.len() >= 3);
    for &id in &action_params {
        let g = tr.dit.store().grad(id);
        assert!(g.is_none_or(|g| g.iter().all(|x| *x == 0.0)), "{} has a gradient", tr.dit.store().name(id).unwrap());
    }
    assert!(tr.estimates(&video, 1).unwrap().iter().all(|e| e.is_empty()));
    // the same clips with actions do reach them
    let acted = vec![clip(&cfg, 0, false), clip(&cfg, 1, false)];
    let r = tr.step(&acted, 1).unwrap();
    assert!(r.loss_act > 0.0);
    assert!(action_params.iter().any(|&id| tr.dit.store().grad(id).is_some_and(|g| g.iter().any(|x| *x != 0.0))));
}

/// Robot B of a two-robot batch: the test clip's coordinates plus slot 2's (a robot with more
/// joints than robot A, the other samples of the batch).
fn second_robot(mut c: SlowSample) -> SlowSample {
    let m = mask().union(Mask::from_slot(Slot::of_index(2).unwrap()));
    for s in c.states.iter_mut().flatten() {
        s.mask = m;
        for d in Slot::of_index(2).unwrap().range() {
            s.values[d] = 0.3 - 0.01 * d as f32;
        }
    }
    for a in c.actions.iter_mut().flatten() {
        a.mask = m;
        for h in 0..a.horizon() {
            for d in Slot::of_index(2).unwrap().range() {
                a.step_mut(h)[d] = 0.2 + 0.02 * (d + h) as f32;
            }
        }
    }
    c
}

/// `junk` written into every coordinate a sample's robot does not have (states and actions).
fn with_junk(mut c: SlowSample, junk: f32) -> SlowSample {
    for s in c.states.iter_mut().flatten() {
        let m = s.mask;
        (0..s.values.len()).filter(|&d| !m.get(d)).for_each(|d| s.values[d] = junk);
    }
    for a in c.actions.iter_mut().flatten() {
        let m = a.mask;
        for h in 0..a.horizon() {
            let step = a.step_mut(h);
            (0..step.len()).filter(|&d| !m.get(d)).for_each(|d| step[d] = junk);
        }
    }
    c
}

/// Two robots in one Slow batch (stage II over a mixture): each sample's slot mask keeps the
/// coordinates its robot does not have out of the loss and the gradient — junk written there
/// changes neither, bit for bit — while a change to a coordinate it has does change them.
#[test]
fn a_batch_of_two_robots_keeps_each_to_its_own_slots() {
    let cfg = Config::tiny();
    let batch = |junk: Option<f32>| -> Vec<SlowSample> {
        let b = vec![clip(&cfg, 0, false), second_robot(clip(&cfg, 1, false)), clip(&cfg, 2, false)];
        match junk {
            Some(j) => b.into_iter().map(|c| with_junk(c, j)).collect(),
            None => b,
        }
    };
    let step = |b: &[SlowSample]| {
        let mut tr = SlowTrainer::new(SlowDit::new(&cfg, 1).unwrap(), SlowTrainConfig::default(), 1);
        let r = tr.step(b, 0).unwrap();
        let grads: Vec<Vec<f32>> =
            tr.dit.store().ids().map(|id| tr.dit.store().grad(id).map(|g| g.to_vec()).unwrap_or_default()).collect();
        (r.loss, r.loss_act, grads)
    };
    let clean = step(&batch(None));
    assert!(clean.1 > 0.0);
    for junk in [1e3_f32, -7.5] {
        let got = step(&batch(Some(junk)));
        assert_eq!(got.0.to_bits(), clean.0.to_bits(), "junk {junk} reached the loss");
        assert!(got.2 == clean.2, "junk {junk} reached the gradient");
    }
    // robot B's own slot-2 coordinates do reach the action loss
    let mut moved = batch(None);
    for a in moved[1].actions.iter_mut().flatten() {
        a.step_mut(0)[Slot::of_index(2).unwrap().range().start] += 1.0;
    }
    assert_ne!(step(&moved).1.to_bits(), clean.1.to_bits(), "robot B's own coordinate does not reach the loss");
}

/// The no-world-model baseline: the Fast head trained with no Slow (no guidance) learns too.
#[test]
fn fast_training_without_a_world_model_lowers_the_action_loss() {
    let cfg = Config::tiny();
    let fast = FastDit::new(&cfg, 4).unwrap();
    let data = fast_linear_data(&cfg);
    let tc = FastTrainConfig {
        schedule: LrSchedule::WarmupConstant { peak: 2e-3, warmup: 10 },
        max_prefix: 3,
        seed: 5,
        ..Default::default()
    };
    let mut tr = FastTrainer::new(fast, None, tc, 1);
    assert!(tr.guidance(&data[0], 0).unwrap().is_none());
    let before = tr.eval(&data, 9).unwrap().loss;
    for step in 0..120 {
        let batch: Vec<FastSample> = (0..3).map(|i| data[(step * 3 + i) % data.len()].clone()).collect();
        tr.step(&batch, step as u64).unwrap();
    }
    let after = tr.eval(&data, 9).unwrap().loss;
    eprintln!("guidance-free fast loss {before} → {after}");
    assert!(after < 0.6 * before, "fast loss {before} → {after}");
}

/// Fast samples whose chunk is a linear function of the state (odd samples with an RTC offset
/// of one step: the last step is padding).
fn fast_linear_data(cfg: &Config) -> Vec<FastSample> {
    let h = cfg.action.horizon;
    let m = mask();
    (0..6u64)
        .map(|n| {
            let c = clip(cfg, n, false);
            let frame = |t: usize| latent_frame(&c.latents, t);
            let st = c.states.as_ref().unwrap()[0].clone();
            let mut chunk = ActionChunk::zeros(h, m);
            for k in 0..h {
                for d in m.indices() {
                    chunk.step_mut(k)[d] = 0.5 * st.values[d] + 0.05 * k as f32;
                }
            }
            // RTC offset δ = 1 on odd samples: the last step is padding
            if n % 2 == 1 {
                chunk.step_mask[h - 1] = false;
            }
            FastSample {
                slow_context: frame(0),
                slow_state: st.clone(),
                obs: frame(1),
                view_mask: ViewMask::ALL,
                state: st,
                actions: chunk,
                text: c.text.clone(),
                context_key: None,
            }
        })
        .collect()
}

#[test]
fn fast_training_with_frozen_slow_lowers_the_action_loss() {
    let cfg = Config::tiny();
    let slow = SlowDit::new(&cfg, 1).unwrap();
    let fast = FastDit::from_slow(&slow).unwrap();

    let data = fast_linear_data(&cfg);
    let tc = FastTrainConfig {
        schedule: LrSchedule::WarmupConstant { peak: 2e-3, warmup: 10 },
        max_prefix: 3,
        seed: 5,
        ..Default::default()
    };
    let mut tr = FastTrainer::new(fast, Some(SlowWorldModel::new("slow-dit", slow, 1)), tc, 1);
    let before = tr.eval(&data, 9).unwrap().loss;
    for step in 0..120 {
        let batch: Vec<FastSample> = (0..3).map(|i| data[(step * 3 + i) % data.len()].clone()).collect();
        tr.step(&batch, step as u64).unwrap();
    }
    let after = tr.eval(&data, 9).unwrap().loss;
    eprintln!("fast loss {before} → {after}");
    assert!(after < 0.6 * before, "fast loss {before} → {after}");
}

#[test]
fn a_head_without_state_input_trains_blind_to_the_state() {
    let cfg = Config::tiny();
    let slow = SlowDit::new(&cfg, 1).unwrap();
    let data = fast_linear_data(&cfg);
    let mut moved = data.clone();
    for s in &mut moved {
        for d in s.state.mask.indices() {
            s.state.values[d] += 0.7;
        }
    }
    let loss = |on: bool, batch: &[FastSample]| {
        let mut fast = FastDit::from_slow(&slow).unwrap();
        fast.set_state_input(on);
        let tr = FastTrainer::new(fast, None, FastTrainConfig { state_noise: 0.3, ..Default::default() }, 1);
        tr.eval(batch, 9).unwrap().loss
    };
    assert_eq!(loss(false, &data), loss(false, &moved), "the state reached the loss of a head that does not read it");
    assert_ne!(loss(true, &data), loss(true, &moved));
}

/// `obs_dropout = 1`: no observation reaches a step's loss; 0.5: some do; `eval` sees every
/// observation; out of [0, 1]: refused.
#[test]
fn dropped_observations_never_reach_the_loss() {
    let cfg = Config::tiny();
    let slow = SlowDit::new(&cfg, 1).unwrap();
    let data = fast_linear_data(&cfg);
    let mut moved = data.clone();
    for s in &mut moved {
        s.obs = Array::new(s.obs.shape().to_vec(), s.obs.data().iter().map(|v| 0.5 - v).collect()).unwrap();
    }
    let trainer = |p: f32| {
        let tc = FastTrainConfig { obs_dropout: p, ..Default::default() };
        FastTrainer::new(FastDit::from_slow(&slow).unwrap(), None, tc, 1)
    };
    // the loss of a fresh trainer's first step (computed before its update)
    let loss = |p: f32, batch: &[FastSample]| trainer(p).step(batch, 0).unwrap().loss;
    assert_eq!(loss(1.0, &data), loss(1.0, &moved), "a dropped observation reached the loss");
    assert_ne!(loss(0.5, &data), loss(0.5, &moved), "no observation reached the loss at obs_dropout = 0.5");
    assert_ne!(loss(0.0, &data), loss(0.0, &moved));
    assert_eq!(
        trainer(1.0).eval(&data, 9).unwrap().loss,
        trainer(0.0).eval(&data, 9).unwrap().loss,
        "eval dropped observations"
    );
    let err = trainer(1.5).step(&data, 0).unwrap_err().to_string();
    assert!(err.contains("obs_dropout"), "{err}");
}

#[test]
fn a_step_is_a_pure_function_of_weights_batch_and_step() {
    let cfg = Config::tiny();
    let data: Vec<SlowSample> = (0..2).map(|n| clip(&cfg, n, false)).collect();
    let run = || {
        let mut tr = SlowTrainer::new(SlowDit::new(&cfg, 1).unwrap(), SlowTrainConfig::default(), 1);
        (0..3).map(|s| tr.step(&data, s).unwrap().loss).collect::<Vec<_>>()
    };
    assert_eq!(run(), run());
}

#[test]
fn a_fast_step_on_a_batch_averages_the_losses_of_its_halves() {
    // each sample draws from the stream of its batch position and weighs the same whatever its
    // committed prefix: the loss of a batch is the mean of its halves' (what a data-parallel job
    // of two ranks averages)
    let cfg = Config::tiny();
    let data = fast_data(&cfg, 0..4);
    let tc = FastTrainConfig { max_prefix: 6, seed: 5, ..Default::default() };
    let fresh = || FastTrainer::new(FastDit::new(&cfg, 4).unwrap(), None, tc.clone(), 1);
    for step in [0u64, 7, 19] {
        let whole = fresh().step_keyed(&data, &[0, 1, 2, 3], step).unwrap().loss;
        let a = fresh().step_keyed(&data[..2], &[0, 1], step).unwrap().loss;
        let b = fresh().step_keyed(&data[2..], &[2, 3], step).unwrap().loss;
        let half = 0.5 * (a + b);
        assert!((whole - half).abs() <= 1e-5 * whole, "step {step}: batch {whole}, halves {a} and {b}");
    }
    // a noise key past any global batch is an error, not a panic or a huge allocation
    let e = fresh().step_keyed(&data[..1], &[u64::MAX], 0).unwrap_err().to_string();
    assert!(e.contains("noise key"), "{e}");
}

/// Fast samples whose actions are bimodal given the observation (pairs of samples share the
/// observation, a hidden coin adds ±0.8):
/// few-step sampling of such a flow lands between the modes, which is what distillation fixes.
fn fast_data(cfg: &Config, range: std::ops::Range<u64>) -> Vec<FastSample> {
    let h = cfg.action.horizon;
    let m = mask();
    range
        .map(|n| {
            let c = clip(cfg, n / 2, false);
            let frame = |t: usize| latent_frame(&c.latents, t);
            let st = c.states.as_ref().unwrap()[0].clone();
            let mut chunk = ActionChunk::zeros(h, m);
            for k in 0..h {
                for d in m.indices() {
                    let coin = if n % 2 == 0 { 0.8 } else { -0.8 };
                    chunk.step_mut(k)[d] = 0.3 * st.values[d] + coin + 0.05 * k as f32;
                }
            }
            FastSample {
                slow_context: frame(0),
                slow_state: st.clone(),
                obs: frame(1),
                view_mask: ViewMask::ALL,
                state: st,
                actions: chunk,
                text: c.text.clone(),
                context_key: None,
            }
        })
        .collect()
}

/// Mean squared distance (valid dims) of a head's 2-step chunks from the teacher's 8-step
/// chunks for the same noise seeds and guidance.
fn distance_to_teacher(student: &FastDit, teacher: &FastDit, tr: &FastTrainer, held: &[FastSample]) -> f32 {
    use zima_core::model::{ActionHead, FastRequest};
    use zima_models::models::FastActionHead;
    use zima_models::schedulers::UniPcScheduler;
    let sched = UniPcScheduler::new(5.0).unwrap();
    let s = FastActionHead::new("student", student.clone(), 1);
    let t = FastActionHead::new("teacher", teacher.clone(), 1);
    let mut acc = 0.0;
    let mut n = 0.0;
    for (i, smp) in held.iter().enumerate() {
        let gd = tr.guidance(smp, 1000 + i as u64).unwrap().expect("a Slow gives guidance");
        for seed in 0..4u64 {
            let req = |steps| FastRequest {
                observation: &smp.obs,
                view_mask: smp.view_mask,
                state: &smp.state,
                text: &smp.text,
                guidance: Some(&gd),
                prefix: &[],
                steps,
                seed,
            };
            let a = s.predict(&req(2), &sched).unwrap();
            let b = t.predict(&req(8), &sched).unwrap();
            for k in 0..a.horizon() {
                for d in smp.state.mask.indices() {
                    let e = a.step(k)[d] - b.step(k)[d];
                    acc += e * e;
                    n += 1.0;
                }
            }
        }
    }
    acc / n
}

#[test]
fn dmd_two_step_student_beats_the_undistilled_model_at_two_steps() {
    use zima_train::train::{DmdConfig, FastDmd};
    let cfg = Config::tiny();
    let slow = SlowDit::new(&cfg, 1).unwrap();
    let data = fast_data(&cfg, 0..8);
    let held = fast_data(&cfg, 20..22);
    let tc = FastTrainConfig {
        schedule: LrSchedule::WarmupConstant { peak: 2e-3, warmup: 10 },
        max_prefix: 0,
        seed: 5,
        ..Default::default()
    };
    let mut tr =
        FastTrainer::new(FastDit::from_slow(&slow).unwrap(), Some(SlowWorldModel::new("slow-dit", slow, 1)), tc, 1);
    for step in 0..400u64 {
        let batch: Vec<FastSample> = (0..4).map(|i| data[((step * 4 + i) % 8) as usize].clone()).collect();
        tr.step(&batch, step).unwrap();
    }
    let teacher = tr.fast.clone();
    let before = distance_to_teacher(&teacher, &teacher, &tr, &held);
    let mut dmd = FastDmd::new(
        tr,
        DmdConfig {
            schedule: LrSchedule::Constant { lr: 2e-4 },
            fake_schedule: LrSchedule::Constant { lr: 1e-3 },
            seed: 8,
            ..Default::default()
        },
    );
    for step in 0..80u64 {
        let batch: Vec<FastSample> = (0..4).map(|i| data[((step * 4 + i) % 8) as usize].clone()).collect();
        let r = dmd.step(&batch, step).unwrap();
        assert!(r.loss.is_finite() && r.fake.is_finite());
    }
    let after = distance_to_teacher(&dmd.student.fast, &teacher, &dmd.student, &held);
    eprintln!("2-step distance to the 8-step teacher: undistilled {before}, distilled {after}");
    assert!(after < 0.9 * before, "distilled {after} vs undistilled {before}");
}

/// Slow clips whose actions are bimodal given the context: pairs share the clip (context,
/// state, video), a hidden coin adds ±0.8 to every action.
fn slow_bimodal(cfg: &Config, range: std::ops::Range<u64>) -> Vec<SlowSample> {
    range
        .map(|n| {
            let mut c = clip(cfg, n / 2, false);
            let coin = if n % 2 == 0 { 0.8 } else { -0.8 };
            for chunk in c.actions.as_mut().unwrap() {
                for h in 0..chunk.horizon() {
                    for d in chunk.mask.indices() {
                        chunk.step_mut(h)[d] += coin;
                    }
                }
            }
            c
        })
        .collect()
}

/// Mean squared distance (valid dims) of a Slow's 2-step rollout actions from the teacher's
/// 8-step actions, same context, state and noise seeds (the deployed rollout path).
fn slow_distance_to_teacher(student: &SlowDit, teacher: &SlowDit, held: &[SlowSample]) -> f32 {
    use zima_core::model::{SlowRequest, WorldModel};
    use zima_core::observation::Timestamp;
    use zima_models::schedulers::UniPcScheduler;
    let sched = UniPcScheduler::new(5.0).unwrap();
    let s = SlowWorldModel::new("student", student.clone(), 1);
    let t = SlowWorldModel::new("teacher", teacher.clone(), 1);
    let (mut acc, mut n) = (0.0, 0.0);
    for smp in held {
        let ctx = latent_frame(&smp.latents, 0);
        let st = &smp.states.as_ref().unwrap()[0];
        for seed in 0..4u64 {
            let req = |steps| SlowRequest {
                context: &ctx,
                view_mask: smp.view_mask,
                state: Some(st),
                text: &smp.text,
                steps,
                seed,
                observed_at: Timestamp(0),
            };
            let a = s.rollout(&req(2), &sched).unwrap().actions.unwrap();
            let b = t.rollout(&req(8), &sched).unwrap().actions.unwrap();
            for k in 0..a.horizon() {
                for d in st.mask.indices() {
                    let e = a.step(k)[d] - b.step(k)[d];
                    acc += e * e;
                    n += 1.0;
                }
            }
        }
    }
    acc / n
}

#[test]
fn slow_dmd_two_step_student_beats_the_undistilled_slow_at_two_steps() {
    use zima_train::train::{DmdConfig, SlowDmd};
    let cfg = Config::tiny();
    let data = slow_bimodal(&cfg, 0..8);
    let held = slow_bimodal(&cfg, 20..24);
    let tc = SlowTrainConfig {
        schedule: LrSchedule::WarmupConstant { peak: 2e-3, warmup: 10 },
        // this teacher's 2-step error falls to 0.55–0.64 of its start over DMD seeds 8–11; the
        // margin depends on the teacher (0.57–1.1 over teacher seeds 3–8)
        seed: 5,
        ..Default::default()
    };
    let mut tr = SlowTrainer::new(SlowDit::new(&cfg, 1).unwrap(), tc, 1);
    let t0 = std::time::Instant::now();
    for step in 0..300u64 {
        let batch: Vec<SlowSample> = (0..4).map(|i| data[((step * 4 + i) % 8) as usize].clone()).collect();
        tr.step(&batch, step).unwrap();
    }
    let teacher = tr.dit.clone();
    let before = slow_distance_to_teacher(&teacher, &teacher, &held);
    let t1 = std::time::Instant::now();
    let mut dmd = SlowDmd::new(
        tr,
        DmdConfig {
            schedule: LrSchedule::Constant { lr: 2e-4 },
            fake_schedule: LrSchedule::Constant { lr: 1e-3 },
            seed: 8,
            ..Default::default()
        },
    );
    let mut first = None;
    let mut last = None;
    for step in 0..80u64 {
        let batch: Vec<SlowSample> = (0..4).map(|i| data[((step * 4 + i) % 8) as usize].clone()).collect();
        let r = dmd.step(&batch, step).unwrap();
        assert!(r.loss.is_finite() && r.fake.is_finite() && r.dmd.is_finite());
        first.get_or_insert(r);
        last = Some(r);
    }
    let after = slow_distance_to_teacher(&dmd.student.dit, &teacher, &held);
    eprintln!(
        "Slow 2-step action error vs the 8-step teacher: undistilled {before}, distilled {after} (teacher {:.1} s, DMD {:.1} s; first {:?}, last {:?})",
        (t1 - t0).as_secs_f64(),
        t1.elapsed().as_secs_f64(),
        first.unwrap(),
        last.unwrap()
    );
    assert!(after < 0.9 * before, "distilled {after} vs undistilled {before}");
    // the teacher is untouched
    for ((na, a), (_, b)) in dmd.real.store().named_values().iter().zip(teacher.store().named_values().iter()) {
        assert_eq!(a.to_vec(), b.to_vec(), "{na}");
    }
}

#[test]
fn fast_step_j_reads_the_guidance_slow_exported_at_its_step_j() {
    use zima_core::model::{ActionHead, FastRequest};
    use zima_models::models::FastActionHead;
    use zima_models::schedulers::UniPcScheduler;
    use zima_train::train::{DmdConfig, FastDmd};
    let cfg = Config::tiny();
    let slow = SlowDit::new(&cfg, 1).unwrap();
    let smp = fast_data(&cfg, 0..1).remove(0);
    let tr = FastTrainer::new(
        FastDit::from_slow(&slow).unwrap(),
        Some(SlowWorldModel::new("slow-dit", slow, 1)),
        FastTrainConfig { guidance_steps: 8, ..Default::default() },
        1,
    );
    let head = FastActionHead::new("fast", tr.fast.clone(), 1);
    // DMD rolls the Slow out with the student's step count: one guidance per step
    let dmd = FastDmd::new(tr, DmdConfig::default());
    let gd = dmd.student.guidance(&smp, 3).unwrap().expect("a Slow gives guidance");
    assert_eq!(gd.steps.len(), 2, "one exported guidance per Slow step");
    assert_ne!(gd.steps[0][0].k.data(), gd.steps[1][0].k.data(), "the two Slow steps export different K/V");
    let sched = UniPcScheduler::new(5.0).unwrap();
    let chunk = |g: &zima_core::model::Guidance| {
        let req = FastRequest {
            observation: &smp.obs,
            view_mask: smp.view_mask,
            state: &smp.state,
            text: &smp.text,
            guidance: Some(g),
            prefix: &[],
            steps: 2,
            seed: 1,
        };
        head.predict(&req, &sched).unwrap().values
    };
    let base = chunk(&gd);
    // replacing either step's guidance changes the 2-step chunk: step 0 reads Slow step 0,
    // step 1 reads Slow step 1 (not only the final one)
    let mut only_last = gd.clone();
    only_last.steps[0] = gd.steps[1].clone();
    let mut only_first = gd.clone();
    only_first.steps[1] = gd.steps[0].clone();
    assert_ne!(chunk(&only_last), base, "Fast step 0 must read Slow step 0");
    assert_ne!(chunk(&only_first), base, "Fast step 1 must read Slow step 1");
}

#[test]
fn reused_guidance_serves_its_context_the_set_number_of_times_then_rolls_out_anew() {
    use std::sync::Arc;
    let cfg = Config::tiny();
    let slow = SlowDit::new(&cfg, 1).unwrap();
    let trainer = |reuse: usize| {
        FastTrainer::new(
            FastDit::from_slow(&slow).unwrap(),
            Some(SlowWorldModel::new("slow-dit", slow.clone(), 1)),
            FastTrainConfig { guidance_reuse: reuse, ..Default::default() },
            1,
        )
    };
    let mut data = fast_data(&cfg, 0..3);
    data[0].context_key = Some(7);
    data[1].context_key = Some(7); // another sample of the same Slow context
    data[2].context_key = None;
    let tr = trainer(3);
    let one = |i: usize, seed: u64| tr.training_guidance(&data, &[i], &[seed]).unwrap().remove(0).unwrap();
    let fresh = |i: usize, seed: u64| tr.guidance_batch(&data, &[i], &[seed]).unwrap().remove(0).unwrap();
    // equal up to float summation order (a rollout may reuse cached plans)
    let close = |a: &zima_core::model::Guidance, b: &zima_core::model::Guidance| {
        a.steps.iter().flatten().zip(b.steps.iter().flatten()).all(|(x, y)| {
            [(&x.k, &y.k), (&x.v, &y.v)]
                .iter()
                .all(|(p, q)| p.data().iter().zip(q.data()).all(|(u, v)| (u - v).abs() < 1e-4))
        })
    };
    let g1 = one(0, 10);
    assert!(close(&g1, &fresh(0, 10)), "a miss is the rollout of the sample's own seed");
    assert!(Arc::ptr_eq(&one(0, 11), &g1), "second use: kept");
    assert!(Arc::ptr_eq(&one(1, 12), &g1), "third use, by another sample of the context: kept");
    let g4 = one(0, 13);
    assert!(!Arc::ptr_eq(&g4, &g1), "after 3 uses the context is rolled out anew");
    assert!(close(&g4, &fresh(0, 13)));
    assert!(!close(&g4, &g1), "with the new seed");
    // no context key: never shared
    let n1 = one(2, 20);
    let n2 = one(2, 21);
    assert!(!Arc::ptr_eq(&n1, &n2));
    assert!(close(&n2, &fresh(2, 21)));
    // reuse 1 (the default): every sample its own rollout
    let tr1 = trainer(1);
    let a = tr1.training_guidance(&data, &[0, 1], &[30, 31]).unwrap();
    let b = tr1.training_guidance(&data, &[0, 1], &[32, 33]).unwrap();
    let a0 = a[0].as_ref().unwrap();
    assert!(close(a0, tr1.guidance_batch(&data, &[0], &[30]).unwrap()[0].as_ref().unwrap()));
    assert!(!close(a0, b[0].as_ref().unwrap()));
}

#[test]
fn tokenizer_training_lowers_the_reconstruction_loss() {
    use zima_models::tokenizers::{CausalVae, VaeConfig};
    use zima_train::train::{VaeTrainConfig, VaeTrainer};
    // smooth moving canvases [T = 5, 3, 48, 16] in [-1, 1]
    let video = |n: u64| {
        let mut rng = Rng::new(500 + n);
        let (fx, fy, ph, speed) = (
            0.2 + 0.3 * rng.uniform() as f32,
            0.1 + 0.3 * rng.uniform() as f32,
            rng.uniform() as f32 * 6.0,
            0.3 * rng.normal() as f32,
        );
        let mut v = Vec::with_capacity(5 * 3 * 48 * 16);
        for t in 0..5 {
            for c in 0..3 {
                for y in 0..48 {
                    for x in 0..16 {
                        let a = fx * x as f32 + fy * y as f32 + ph + speed * t as f32 + c as f32;
                        v.push(0.8 * a.sin());
                    }
                }
            }
        }
        Array::new(vec![5, 3, 48, 16], v).unwrap()
    };
    let data: Vec<Array> = (0..8).map(video).collect();
    let held: Vec<Array> = (20..24).map(video).collect();
    let mut tr = VaeTrainer::new(CausalVae::new(VaeConfig::tiny(), 2).unwrap(), VaeTrainConfig::default(), 1);
    let before = tr.eval(&held).unwrap();
    for step in 0..300u64 {
        let batch: Vec<Array> = (0..4).map(|i| data[((step * 4 + i) % 8) as usize].clone()).collect();
        let r = tr.step(&batch, step).unwrap();
        assert!(r.loss.is_finite() && r.grad_norm.is_finite());
    }
    let after = tr.eval(&held).unwrap();
    eprintln!("tokenizer held-out reconstruction loss {before} → {after}");
    assert!(after < 0.5 * before, "reconstruction {before} → {after}");
    // a mixed-shape batch is a typed error
    let e = tr
        .step(&[data[0].clone(), Array::new(vec![1, 3, 48, 16], vec![0.0; 3 * 48 * 16]).unwrap()], 300)
        .unwrap_err()
        .to_string();
    assert!(e.contains("sample 1"), "{e}");
}

/// Native clips of a robot the model has never seen: 3 joints in degrees-like units, joint
/// position control (actions relative to the state after the adapter), latents from `clip`.
fn native_clips(cfg: &Config, range: std::ops::Range<u64>) -> Vec<zima_train::train::NativeClip> {
    use zima_core::embodiment::NativeChunk;
    let k = cfg.video.chunks;
    let na = cfg.action.horizon / k;
    range
        .map(|n| {
            let c = clip(cfg, n, true);
            let mut rng = Rng::new(900 + n);
            let q0: Vec<f64> = (0..3).map(|_| 30.0 * rng.normal() + 10.0).collect();
            let mut states = Vec::new();
            let mut actions = Vec::new();
            for i in 0..k {
                let q: Vec<f64> = q0.iter().enumerate().map(|(j, x)| x + 2.0 * (i * (j + 1)) as f64).collect();
                let mut v = Vec::with_capacity(na * 3);
                for h in 0..na {
                    for j in 0..3 {
                        v.push(q[j] + 0.2 * q[(j + 1) % 3] * (h + 1) as f64 / na as f64 + 3.0);
                    }
                }
                states.push(q);
                actions.push(NativeChunk { dim: 3, values: v });
            }
            zima_train::train::NativeClip { latents: c.latents, view_mask: c.view_mask, states, actions, text: c.text }
        })
        .collect()
}

#[test]
fn post_training_with_a_native_adapter_lowers_the_native_error_and_round_trips() {
    use zima_train::train::{AdaptedPost, AdapterConfig, AdapterTrainConfig, NativeAdapter};
    let cfg = Config::tiny();
    let data = native_clips(&cfg, 0..6);
    let held = native_clips(&cfg, 30..33);
    let pairs: Vec<_> = data.iter().flat_map(|c| c.states.iter().cloned().zip(c.actions.iter().cloned())).collect();
    let acfg = AdapterConfig::from_data("three_joint_arm", vec![20, 21, 22], &pairs).unwrap();
    assert!(acfg.relative);
    let adapter = NativeAdapter::new(acfg, 0).unwrap();
    let tc = SlowTrainConfig {
        schedule: LrSchedule::WarmupConstant { peak: 2e-3, warmup: 10 },
        seed: 3,
        ..Default::default()
    };
    let mut slow = SlowTrainer::new(SlowDit::new(&cfg, 1).unwrap(), tc, 1);
    // frozen model parts as configured: the first block stays fixed
    assert!(slow.dit.store_mut().freeze_prefix("blocks.0.", true) > 0);
    let frozen_before: Vec<f32> = slow
        .dit
        .store()
        .named_values()
        .iter()
        .filter(|(n, _)| n.starts_with("blocks.0."))
        .flat_map(|(_, t)| t.to_vec())
        .collect();
    let mut post = AdaptedPost::new(
        slow,
        adapter,
        AdapterTrainConfig { schedule: LrSchedule::Constant { lr: 2e-3 }, ..Default::default() },
    );
    // the native error on the training clips, fixed evaluation noise (as the stage tests do)
    let before = post.eval_native(&data, 7).unwrap();
    for step in 0..150u64 {
        let batch: Vec<_> = (0..3).map(|i| data[((step * 3 + i) % 6) as usize].clone()).collect();
        let r = post.step(&batch, step).unwrap();
        assert!(r.adapter.is_finite() && r.slow.loss.is_finite());
    }
    let after = post.eval_native(&data, 7).unwrap();
    eprintln!("native-space action error of the adapted Slow {before} → {after}");
    assert!(after < 0.5 * before, "native error {before} → {after}");
    let frozen_after: Vec<f32> = post
        .slow
        .dit
        .store()
        .named_values()
        .iter()
        .filter(|(n, _)| n.starts_with("blocks.0."))
        .flat_map(|(_, t)| t.to_vec())
        .collect();
    assert_eq!(frozen_before, frozen_after, "frozen Slow parts must not move");
    // the adapter moved away from its identity start
    let id = NativeAdapter::new(post.adapter.config().clone(), 0).unwrap();
    let moved: Vec<String> = id
        .store()
        .named_values()
        .iter()
        .zip(post.adapter.store().named_values())
        .filter(|(a, b)| a.1.to_vec() != b.1.to_vec())
        .map(|(a, _)| a.0.clone())
        .collect();
    assert!(
        moved.iter().any(|n| n.starts_with("action_dec")),
        "the decoder must learn from the native-space loss: moved {moved:?}"
    );
    // save / load round trip: the same codes and the same native commands
    let dir = std::env::temp_dir().join(format!("zima-adapter-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("adapter.safetensors");
    post.adapter.save(&path).unwrap();
    let back = NativeAdapter::load(&path).unwrap();
    let (q, c) = (&held[0].states[0], &held[0].actions[0]);
    assert_eq!(back.encode_state(q).unwrap().values, post.adapter.encode_state(q).unwrap().values);
    let u = post.adapter.encode_actions(c, q).unwrap();
    assert_eq!(back.decode_actions(&u, q).unwrap().values, post.adapter.decode_actions(&u, q).unwrap().values);
    // decode ∘ encode reconstructs native commands
    let rt = back.decode_actions(&u, q).unwrap();
    let worst = rt.values.iter().zip(&c.values).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
    assert!(worst < 1.0, "native round trip error {worst}");
    // bad input is a typed error
    assert!(back.encode_state(&[1.0, f64::NAN, 0.0]).is_err());
    assert!(back.encode_state(&[1.0]).is_err());
    std::fs::write(&path, b"not a safetensors file").unwrap();
    assert!(NativeAdapter::load(&path).is_err());
    std::fs::remove_dir_all(&dir).ok();
}

/// `TrainSection::new` is what a config naming only `stage`, `steps` and `out` reads as, and a
/// section written by `to_toml` reads back field for field (the demo writes its stages so).
#[test]
fn a_train_section_written_by_a_program_reads_back_as_written() {
    use zima_train::train::{DataEntry, Stage, TrainSection};
    #[derive(serde::Deserialize)]
    struct File {
        train: TrainSection,
    }
    let minimal: File = toml::from_str("[train]\nstage = \"fast\"\nsteps = 7\nout = \"x\"\n").unwrap();
    assert_eq!(minimal.train, TrainSection::new(Stage::Fast, 7, "x"));
    let mut t = TrainSection::new(Stage::Post, 12, "run");
    t.batch = 32;
    t.stats = Some("normalizer.json".into());
    t.data = vec![DataEntry::new(vec!["a.mcap".into()], false), DataEntry::new(vec!["v/*.mcap".into()], true)];
    t.clip.chunks = 2;
    t.fast.schedule = LrSchedule::WarmupConstant { peak: 1e-3, warmup: 20 };
    t.dmd.fake_schedule = LrSchedule::Constant { lr: 2e-4 };
    t.max_minutes = Some(1.5);
    let text = t.to_toml().unwrap();
    let back: File = toml::from_str(&text).unwrap();
    assert_eq!(back.train, t, "{text}");
    // f32 settings in their shortest decimals
    assert!(text.contains("peak = 0.001\n") && text.contains("weight_decay = 0.01\n"), "{text}");
    assert_ne!(back.train, TrainSection::new(Stage::Post, 12, "run"));
}

#[test]
fn the_dmd_distillers_are_built_from_a_distiller_section_and_distil() {
    use zima_core::distill::{Branch, Distiller, TrainBatch, TrainSample};
    use zima_core::plugin::Registry;
    let reg = Registry::with_plugins(vec![
        Box::new(zima_models::plugin::ModelsPlugin),
        Box::new(zima_train::train::TrainersPlugin),
    ])
    .unwrap();
    let cfg = Config::tiny();
    let batch = TrainBatch {
        samples: (0..2)
            .map(|n| {
                let c = clip(&cfg, n, false);
                TrainSample {
                    embodiment: "test".into(),
                    latents: c.latents,
                    view_mask: c.view_mask,
                    states: c.states.unwrap(),
                    actions: c.actions.unwrap(),
                    text: c.text,
                }
            })
            .collect(),
    };
    let build = |section: &str| -> Result<Box<dyn Distiller>, String> {
        let text = format!("[distiller]\n{section}");
        let pc = zima_core::config::PipelineConfig::from_str_named(&text, "<test>").map_err(|e| e.to_string())?;
        let p = pc.require("distiller", "a distiller").map_err(|e| e.to_string())?;
        reg.build::<dyn Distiller>(&p, &zima_core::plugin::BuildContext::default()).map_err(|e| e.to_string())
    };
    let slow = "{ component = \"slow-dit\", preset = \"tiny\" }";
    let cases = [
        (format!("component = \"dmd-slow\"\nstudent = {slow}\ndmd = {{ fake_updates = 1 }}\n"), Branch::Slow),
        (
            format!(
                "component = \"dmd-fast\"\nstudent = {{ component = \"fast-dit\", preset = \"tiny\", init = \"random\" }}\nworld_model = {slow}\ndmd = {{ fake_updates = 1 }}\n"
            ),
            Branch::Fast,
        ),
    ];
    for (section, branch) in cases {
        let mut d = build(&section).unwrap();
        assert_eq!(d.branch(), branch);
        assert_eq!((d.schedule().student_steps, d.schedule().fake_updates_per_generator), (2, 1));
        for want in 1..=2 {
            let r = d.update(&batch).unwrap();
            assert_eq!(r.step, want);
            assert!(r.generator_loss.is_finite() && r.fake_score_loss.is_finite(), "{r:?}");
        }
    }
    // bad settings are refused with the key named
    let e =
        build(&format!("component = \"dmd-slow\"\nstudent = {slow}\ndmd = {{ student_steps = 0 }}\n")).err().unwrap();
    assert!(e.contains("distiller.dmd"), "{e}");
    let e =
        build("component = \"dmd-fast\"\nstudent = { component = \"fast-dit\", preset = \"tiny\" }\n").err().unwrap();
    assert!(e.contains("world_model"), "{e}");
    let e = build(&format!("component = \"dmd-slow\"\nstudent = {slow}\nsteps = 3\n")).err().unwrap();
    assert!(e.contains("steps"), "{e}");
    assert_eq!(reg.names::<dyn Distiller>(), ["dmd-fast", "dmd-slow"]);
}
