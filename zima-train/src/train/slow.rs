//! Slow world-model training (SPEC §5, stages I–III): block-causal teacher forcing of all `K`
//! transitions of a clip with per-block, video/action-coupled noise.

use std::collections::BTreeMap;

use zima_models::config::Config;
use zima_models::engine::optim::{clip_grad_norm, AdamW, AdamWConfig, LrSchedule};
use zima_models::engine::{Cpu, Graph, Rng, Tensor, Var};
use zima_models::models::slow::layout_timesteps;
use zima_models::models::tokens::{vector_token, A};
use zima_models::models::{pad_text, SlowDit, SlowInputs};
use zima_models::sequence::{SegmentKind, SequenceLayout, Stream};

use super::{draw_sigma, step_rng, SlowSample, StepReport, TrainError};

/// Slow training settings.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SlowTrainConfig {
    /// Learning-rate schedule.
    pub schedule: LrSchedule,
    /// Weight of the video loss.
    pub lambda_vid: f32,
    /// Weight of the action loss.
    pub lambda_act: f32,
    /// Shift of the training σ distribution.
    pub shift: f64,
    /// Global gradient-norm clip.
    pub clip_norm: f32,
    /// AdamW weight decay.
    pub weight_decay: f32,
    /// Stage I: no state/action streams, video loss only.
    pub video_only: bool,
    /// Seed of the per-step randomness.
    pub seed: u64,
}

impl Default for SlowTrainConfig {
    fn default() -> Self {
        Self {
            schedule: LrSchedule::WarmupConstant {
                peak: 1e-4,
                warmup: 100,
            },
            lambda_vid: 1.0,
            lambda_act: 1.0,
            shift: 5.0,
            clip_norm: 1.0,
            weight_decay: 0.01,
            video_only: false,
            seed: 0,
        }
    }
}

/// Trains a [`SlowDit`].
#[derive(Debug)]
pub struct SlowTrainer {
    /// The network being trained.
    pub dit: SlowDit,
    /// Its optimiser.
    pub opt: AdamW,
    /// Settings.
    pub cfg: SlowTrainConfig,
    cpu: Cpu,
}

/// The tensors of one layout group.
struct Group {
    layout: SequenceLayout,
    inputs_video: Tensor,
    state: Option<Tensor>,
    action: Option<Tensor>,
    timesteps: Vec<f32>,
    text: Tensor,
    target_v: Tensor,
    mask_v: Tensor,
    target_a: Option<Tensor>,
    mask_a: Option<Tensor>,
}

fn bad(index: usize, message: impl Into<String>) -> TrainError {
    TrainError::Sample {
        index,
        message: message.into(),
    }
}

/// Text embeddings of a group as `[B, L, E]` (padded to `text_len`, or to the longest).
pub(crate) fn text_batch(
    texts: &[(usize, &zima_core::array::Array)],
    width: usize,
    text_len: usize,
) -> Result<Tensor, TrainError> {
    let longest = texts.iter().map(|(_, t)| t.shape()[0]).max().unwrap_or(1);
    let l = if text_len > 0 { text_len } else { longest };
    let mut data = Vec::with_capacity(texts.len() * l * width);
    for (i, t) in texts {
        let s = t.shape();
        if s.len() != 2 || s[1] != width || s[0] == 0 {
            return Err(bad(*i, format!("text has shape {s:?}, expected [L ≥ 1, {width}]")));
        }
        data.extend(pad_text(t.data(), s[0], width, l));
    }
    Ok(Tensor::from_vec(data, &[texts.len(), l, width])?)
}

impl SlowTrainer {
    /// A trainer for `dit`; `threads` CPU threads.
    pub fn new(dit: SlowDit, cfg: SlowTrainConfig, threads: usize) -> Self {
        let opt = AdamW::new(AdamWConfig {
            weight_decay: cfg.weight_decay,
            ..AdamWConfig::default()
        });
        Self {
            dit,
            opt,
            cfg,
            cpu: Cpu::new(threads),
        }
    }

    fn model_cfg(&self) -> &Config {
        self.dit.config()
    }

    /// Builds the tensors of the samples `idx` (one layout), drawing their noise from `rng`.
    fn group(&self, batch: &[SlowSample], idx: &[usize], rng: &mut Rng) -> Result<Group, TrainError> {
        let cfg = self.model_cfg();
        let geo = self.dit.geometry();
        let dz = geo.token_dim();
        let k = cfg.video.chunks;
        let fpb = cfg.video.latent_frames_per_chunk();
        let frames = 1 + k * fpb;
        let na = cfg.action.horizon / k;
        let first = &batch[idx[0]];
        let with_actions = !self.cfg.video_only && first.states.is_some() && first.actions.is_some();
        let view_valid: Vec<bool> = (0..cfg.video.views).map(|v| first.view_mask.get(v)).collect();
        let layout = self.dit.training_layout(!with_actions, &view_valid)?;
        let b = idx.len();
        let (mut video, mut tv_target, mut states, mut acts, mut ta_target, mut ma) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut sigmas = Vec::with_capacity(b * k);
        for &i in idx {
            let s = &batch[i];
            let ls = s.latents.shape();
            if ls != [geo.channels, frames, geo.height, geo.width] {
                return Err(bad(i, format!("latents {ls:?}, expected [{}, {frames}, {}, {}]", geo.channels, geo.height, geo.width)));
            }
            if !s.latents.all_finite() {
                return Err(bad(i, "non-finite latents"));
            }
            let sig: Vec<f32> = (0..k).map(|_| draw_sigma(rng, self.cfg.shift)).collect();
            for seg in layout.segments() {
                let SegmentKind::Video { first_frame, frames: n } = seg.kind else { continue };
                let mut clean = Vec::new();
                geo.patchify(s.latents.data(), frames, first_frame..first_frame + n, &mut clean)?;
                match seg.stream {
                    Stream::Context => video.extend_from_slice(&clean),
                    _ => {
                        let sg = sig[seg.block as usize];
                        for x in clean {
                            let e = rng.normal() as f32;
                            video.push((1.0 - sg) * x + sg * e);
                            tv_target.push(e - x);
                        }
                    }
                }
            }
            if with_actions {
                let (Some(st), Some(ac)) = (&s.states, &s.actions) else {
                    return Err(bad(i, "a state/action sample batched with video-only ones"));
                };
                if st.len() != k || ac.len() != k {
                    return Err(bad(i, format!("{} states / {} action chunks, expected {k}", st.len(), ac.len())));
                }
                for (t, (state, chunk)) in st.iter().zip(ac).enumerate() {
                    if chunk.horizon() != na {
                        return Err(bad(i, format!("transition {t} has {} actions, expected {na}", chunk.horizon())));
                    }
                    if state.check_finite().is_err() || chunk.check_finite().is_err() {
                        return Err(bad(i, format!("non-finite state/actions in transition {t}")));
                    }
                    vector_token(&state.values, state.mask, &mut states);
                    let sg = sig[t];
                    for h in 0..na {
                        let a = chunk.step(h);
                        let mut noised = Vec::with_capacity(A);
                        for (d, x) in a.iter().enumerate() {
                            let e = rng.normal() as f32;
                            noised.push((1.0 - sg) * x + sg * e);
                            ta_target.push(e - x);
                            let valid = chunk.mask.get(d) && chunk.step_mask.get(h).copied().unwrap_or(true);
                            ma.push(if valid { 1.0 } else { 0.0 });
                        }
                        vector_token(&noised, chunk.mask, &mut acts);
                    }
                }
            }
            sigmas.push(sig);
        }
        let t = layout.len();
        let mut timesteps = Vec::with_capacity(b * t);
        for sig in &sigmas {
            timesteps.extend(layout_timesteps(&layout, |st, blk| match st {
                Stream::Target | Stream::Action => sig[blk as usize],
                _ => 0.0,
            }));
        }
        let tvid = layout.stream_len(Stream::Context) + layout.stream_len(Stream::Target);
        let tz = layout.stream_len(Stream::Target);
        // loss mask of the target tokens: their view validity
        let valid = layout.query_valid();
        let mut mask_rows = Vec::with_capacity(tz);
        for (n, seg) in layout.segments().iter().enumerate() {
            if seg.stream == Stream::Target {
                let rows = &valid[layout.offsets()[n]..layout.offsets()[n + 1]];
                mask_rows.extend(rows.iter().map(|v| if *v { 1.0 } else { 0.0 }));
            }
        }
        let mask_v: Vec<f32> = (0..b).flat_map(|_| mask_rows.iter().copied()).collect();
        let texts: Vec<(usize, &zima_core::array::Array)> = idx.iter().map(|&i| (i, &batch[i].text)).collect();
        let nst = layout.stream_len(Stream::State);
        let nac = layout.stream_len(Stream::Action);
        Ok(Group {
            inputs_video: Tensor::from_vec(video, &[b, tvid, dz])?,
            state: with_actions.then(|| Tensor::from_vec(states, &[b, nst, 2 * A])).transpose()?,
            action: with_actions.then(|| Tensor::from_vec(acts, &[b, nac, 2 * A])).transpose()?,
            timesteps,
            text: text_batch(&texts, cfg.slow.text_dim, cfg.text_len)?,
            target_v: Tensor::from_vec(tv_target, &[b, tz, dz])?,
            mask_v: Tensor::from_vec(mask_v, &[b, tz, 1])?,
            target_a: with_actions.then(|| Tensor::from_vec(ta_target, &[b, nac, A])).transpose()?,
            mask_a: with_actions.then(|| Tensor::from_vec(ma, &[b, nac, A])).transpose()?,
            layout,
        })
    }

    /// The loss of one group on `g`: `(total, video, action)`.
    fn group_loss(&self, g: &mut Graph, gr: &Group) -> Result<(Var, f32, f32), TrainError> {
        let pass = self.dit.forward(
            g,
            &SlowInputs {
                layout: &gr.layout,
                video: gr.inputs_video.clone(),
                state: gr.state.clone(),
                action: gr.action.clone(),
                timesteps: &gr.timesteps,
                text: gr.text.clone(),
            },
            0,
        )?;
        let Some(pv) = pass.video else {
            return Err(bad(0, "the training layout has no target tokens"));
        };
        let tv = g.constant("target_v", gr.target_v.clone())?;
        let lv = g.masked_mse(pv, tv, &gr.mask_v)?;
        let lv_val = g.value(lv)?.item()?;
        let mut loss = g.scale(lv, self.cfg.lambda_vid)?;
        let mut la_val = 0.0;
        if let (Some(pa), Some(ta), Some(ma)) = (pass.action, &gr.target_a, &gr.mask_a) {
            let ta = g.constant("target_a", ta.clone())?;
            let la = g.masked_mse(pa, ta, ma)?;
            la_val = g.value(la)?.item()?;
            let la = g.scale(la, self.cfg.lambda_act)?;
            loss = g.add(loss, la)?;
        }
        Ok((loss, lv_val, la_val))
    }

    /// Samples grouped by layout (view validity, action streams present), in batch order.
    fn groups(&self, batch: &[SlowSample]) -> Vec<Vec<usize>> {
        let mut map: BTreeMap<(u8, bool), Vec<usize>> = BTreeMap::new();
        for (i, s) in batch.iter().enumerate() {
            let bits = (0..3).fold(0u8, |a, v| a | ((s.view_mask.get(v) as u8) << v));
            let acts = !self.cfg.video_only && s.states.is_some() && s.actions.is_some();
            map.entry((bits, acts)).or_default().push(i);
        }
        map.into_values().collect()
    }

    /// One optimiser step on `batch` (the randomness of step `step`).
    pub fn step(&mut self, batch: &[SlowSample], step: u64) -> Result<StepReport, TrainError> {
        if batch.is_empty() {
            return Err(bad(0, "empty batch"));
        }
        let mut rng = step_rng(self.cfg.seed, step);
        self.dit.store_mut().zero_grad();
        let (mut loss, mut lv, mut la) = (0.0f32, 0.0f32, 0.0f32);
        for idx in self.groups(batch) {
            let w = idx.len() as f32 / batch.len() as f32;
            let gr = self.group(batch, &idx, &mut rng)?;
            let mut g = Graph::new(&self.cpu);
            let (l, v, a) = self.group_loss(&mut g, &gr)?;
            let l = g.scale(l, w)?;
            loss += g.value(l)?.item()?;
            lv += w * v;
            la += w * a;
            g.backward(l, self.dit.store_mut())?;
        }
        let grad_norm = clip_grad_norm(self.dit.store_mut(), self.cfg.clip_norm)?;
        let lr = self.cfg.schedule.lr(step);
        self.opt.step(self.dit.store_mut(), lr)?;
        Ok(StepReport {
            loss,
            loss_vid: lv,
            loss_act: la,
            grad_norm,
            lr,
        })
    }

    /// The loss on `batch` without updating (held-out evaluation; noise of `seed`).
    pub fn eval(&self, batch: &[SlowSample], seed: u64) -> Result<StepReport, TrainError> {
        let mut rng = step_rng(seed, u64::MAX);
        let (mut loss, mut lv, mut la) = (0.0f32, 0.0f32, 0.0f32);
        for idx in self.groups(batch) {
            let w = idx.len() as f32 / batch.len().max(1) as f32;
            let gr = self.group(batch, &idx, &mut rng)?;
            let mut g = Graph::no_grad(&self.cpu);
            let (l, v, a) = self.group_loss(&mut g, &gr)?;
            loss += w * g.value(l)?.item()?;
            lv += w * v;
            la += w * a;
        }
        Ok(StepReport {
            loss,
            loss_vid: lv,
            loss_act: la,
            grad_norm: 0.0,
            lr: 0.0,
        })
    }
}
