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
    for c in 0..geo.channels {
        for t in 0..frames {
            for y in 0..geo.height {
                for x in 0..geo.width {
                    lat.push(base[c] + drift * t as f32 + 0.2 * ((y + x + c) as f32).sin());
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
    let text = Array::new(vec![4, cfg.slow.text_dim], (0..4 * cfg.slow.text_dim).map(|i| ((i as f32) * 0.01 + n as f32).sin()).collect()).unwrap();
    SlowSample { latents, view_mask: ViewMask::ALL, states, actions, text }
}

/// Latent frame `t` of `[Cz, T, h, w]` latents as `[Cz, 1, h, w]`.
fn latent_frame(latents: &Array, t: usize) -> Array {
    let s = latents.shape();
    let (c, frames, per) = (s[0], s[1], s[2] * s[3]);
    let mut v = Vec::with_capacity(c * per);
    for ch in 0..c {
        let off = (ch * frames + t) * per;
        v.extend_from_slice(&latents.data()[off..off + per]);
    }
    Array::new(vec![c, 1, s[2], s[3]], v).unwrap()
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
        let batch: Vec<SlowSample> = (0..3).map(|i| data[((step * 3 + i) % data.len()) as usize].clone()).collect();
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

#[test]
fn fast_training_with_frozen_slow_lowers_the_action_loss() {
    let cfg = Config::tiny();
    let slow = SlowDit::new(&cfg, 1).unwrap();
    let fast = FastDit::from_slow(&slow).unwrap();

    let h = cfg.action.horizon;
    let m = mask();
    let data: Vec<FastSample> = (0..6u64)
        .map(|n| {
            let c = clip(&cfg, n, false);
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
            FastSample { slow_context: frame(0), slow_state: st.clone(), obs: frame(1), view_mask: ViewMask::ALL, state: st, actions: chunk, text: c.text.clone() }
        })
        .collect();
    let tc = FastTrainConfig {
        schedule: LrSchedule::WarmupConstant { peak: 2e-3, warmup: 10 },
        max_prefix: 3,
        seed: 5,
        ..Default::default()
    };
    let mut tr = FastTrainer::new(fast, SlowWorldModel::new("slow-dit", slow, 1), tc, 1);
    let before = tr.eval(&data, 9).unwrap().loss;
    for step in 0..120 {
        let batch: Vec<FastSample> = (0..3).map(|i| data[((step * 3 + i) % data.len()) as usize].clone()).collect();
        tr.step(&batch, step as u64).unwrap();
    }
    let after = tr.eval(&data, 9).unwrap().loss;
    eprintln!("fast loss {before} → {after}");
    assert!(after < 0.6 * before, "fast loss {before} → {after}");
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
            FastSample { slow_context: frame(0), slow_state: st.clone(), obs: frame(1), view_mask: ViewMask::ALL, state: st, actions: chunk, text: c.text.clone() }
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
        let gd = tr.guidance(smp, 1000 + i as u64).unwrap();
        for seed in 0..4u64 {
            let req = |steps| FastRequest { observation: &smp.obs, view_mask: smp.view_mask, state: &smp.state, text: &smp.text, guidance: Some(&gd), prefix: &[], steps, seed };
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
    let tc = FastTrainConfig { schedule: LrSchedule::WarmupConstant { peak: 2e-3, warmup: 10 }, max_prefix: 0, seed: 5, ..Default::default() };
    let mut tr = FastTrainer::new(FastDit::from_slow(&slow).unwrap(), SlowWorldModel::new("slow-dit", slow, 1), tc, 1);
    for step in 0..400u64 {
        let batch: Vec<FastSample> = (0..4).map(|i| data[((step * 4 + i) % 8) as usize].clone()).collect();
        tr.step(&batch, step).unwrap();
    }
    let teacher = tr.fast.clone();
    let before = distance_to_teacher(&teacher, &teacher, &tr, &held);
    let mut dmd = FastDmd::new(tr, DmdConfig { schedule: LrSchedule::Constant { lr: 2e-4 }, fake_schedule: LrSchedule::Constant { lr: 1e-3 }, seed: 8, ..Default::default() });
    for step in 0..80u64 {
        let batch: Vec<FastSample> = (0..4).map(|i| data[((step * 4 + i) % 8) as usize].clone()).collect();
        let r = dmd.step(&batch, step).unwrap();
        assert!(r.loss.is_finite() && r.fake.is_finite());
    }
    let after = distance_to_teacher(&dmd.student.fast, &teacher, &dmd.student, &held);
    eprintln!("2-step distance to the 8-step teacher: undistilled {before}, distilled {after}");
    assert!(after < 0.9 * before, "distilled {after} vs undistilled {before}");
}
