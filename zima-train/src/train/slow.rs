//! Slow world-model training (docs/design.md §5, stages I–III): block-causal teacher forcing of all `K`
//! transitions of a clip with per-block, video/action-coupled noise.

use std::collections::BTreeMap;

use zima_models::config::Config;
use zima_models::engine::optim::{clip_grad_norm, AdamW, AdamWConfig, LrSchedule};
use zima_models::engine::{Cpu, Graph, Tensor, Var};
use zima_models::models::slow::layout_timesteps;
use zima_models::models::tokens::{vector_token, A};
use zima_models::models::{pad_text, SlowDit, SlowInputs};
use zima_models::sequence::{SegmentKind, SequenceLayout, Stream};

use super::{draw_sigma, step_rng, Draws, SlowSample, StepReport, StepStreams, TrainError};
use crate::parallel::GradSync;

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
            schedule: LrSchedule::WarmupConstant { peak: 1e-4, warmup: 100 },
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
    pub(crate) cpu: Cpu,
    /// The gradient all-reduce over the job's ranks (one process: none).
    pub sync: GradSync,
}

/// The clean inputs of one layout group (no noise drawn): what the flow-matching loss, the
/// DMD rollout and the fake score all start from.
pub(crate) struct SlowGroup {
    pub layout: SequenceLayout,
    pub b: usize,
    /// The batch positions of the group's samples (which of the step's noise streams each reads).
    pub idx: Vec<usize>,
    /// `[B, Tv, Cz·P]` clean video tokens (context and targets) in layout order.
    pub clean_video: Vec<f32>,
    /// Rows (within `Tv`) and blocks of the target tokens, in layout order.
    pub target_rows: Vec<(usize, u32)>,
    pub tv: usize,
    pub dz: usize,
    /// `[B, Ns, 2A]` state tokens.
    pub state: Option<Tensor>,
    /// `[B·Na·A]` clean actions; their per-sample slot masks and per-token blocks.
    pub clean_actions: Option<Vec<f32>>,
    pub action_masks: Vec<zima_core::slots::Mask>,
    pub action_blocks: Vec<u32>,
    pub na_tokens: usize,
    /// `[B, Tz, 1]` view validity of the target tokens.
    pub mask_v: Tensor,
    /// `[B, Na, A]` valid action slots and steps.
    pub mask_a: Option<Tensor>,
    pub text: Tensor,
}

impl SlowGroup {
    /// Target tokens per sample.
    pub fn tz(&self) -> usize {
        self.target_rows.len()
    }

    /// `[B·Tz·Cz·P]` clean target tokens.
    pub fn clean_targets(&self) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.b * self.tz() * self.dz);
        for s in 0..self.b {
            for &(r, _) in &self.target_rows {
                let o = (s * self.tv + r) * self.dz;
                out.extend_from_slice(&self.clean_video[o..o + self.dz]);
            }
        }
        out
    }

    /// Per-token σ of sample `s` for every target token / action token: `sigma(s, block)`.
    fn timesteps(&self, sigma: &dyn Fn(usize, u32) -> f32) -> Vec<f32> {
        let mut ts = Vec::with_capacity(self.b * self.layout.len());
        for s in 0..self.b {
            ts.extend(layout_timesteps(&self.layout, |st, blk| match st {
                Stream::Target | Stream::Action => sigma(s, blk),
                _ => 0.0,
            }));
        }
        ts
    }

    /// The Slow inputs with noised targets `xz [B·Tz·Cz·P]` and actions `xa [B·Na·A]`.
    fn inputs<'a>(
        &'a self,
        xz: &[f32],
        xa: Option<&[f32]>,
        timesteps: &'a [f32],
    ) -> Result<SlowInputs<'a>, TrainError> {
        let tz = self.tz();
        if xz.len() != self.b * tz * self.dz {
            return Err(bad(0, format!("{} target values, expected {}", xz.len(), self.b * tz * self.dz)));
        }
        let mut video = self.clean_video.clone();
        for s in 0..self.b {
            for (n, &(r, _)) in self.target_rows.iter().enumerate() {
                let o = (s * self.tv + r) * self.dz;
                let i = (s * tz + n) * self.dz;
                video[o..o + self.dz].copy_from_slice(&xz[i..i + self.dz]);
            }
        }
        let action = match (xa, self.clean_actions.is_some()) {
            (Some(xa), true) => {
                if xa.len() != self.b * self.na_tokens * A {
                    return Err(bad(
                        0,
                        format!("{} action values, expected {}", xa.len(), self.b * self.na_tokens * A),
                    ));
                }
                let mut acts = Vec::with_capacity(self.b * self.na_tokens * 2 * A);
                for s in 0..self.b {
                    for k in 0..self.na_tokens {
                        let o = (s * self.na_tokens + k) * A;
                        vector_token(&xa[o..o + A], self.action_masks[s], &mut acts);
                    }
                }
                Some(Tensor::from_vec(acts, &[self.b, self.na_tokens, 2 * A])?)
            }
            (None, false) => None,
            _ => return Err(bad(0, "actions given to a video-only group or missing")),
        };
        Ok(SlowInputs {
            layout: &self.layout,
            video: Tensor::from_vec(video, &[self.b, self.tv, self.dz])?,
            state: self.state.clone(),
            action,
            timesteps,
            text: self.text.clone(),
        })
    }
}

/// Slow velocities `(video [B, Tz, Cz·P], action [B, Na, A])` of `dit` at noised targets `xz`
/// and actions `xa`, with `sigma(sample, block)` on the noised tokens.
pub(crate) fn slow_velocity(
    dit: &SlowDit,
    g: &mut Graph,
    grp: &SlowGroup,
    xz: &[f32],
    xa: Option<&[f32]>,
    sigma: &dyn Fn(usize, u32) -> f32,
) -> Result<(Var, Option<Var>), TrainError> {
    let ts = grp.timesteps(sigma);
    let inp = grp.inputs(xz, xa, &ts)?;
    let pass = dit.forward(g, &inp, 0)?;
    let Some(pv) = pass.video else {
        return Err(bad(0, "the training layout has no target tokens"));
    };
    Ok((pv, pass.action))
}

fn bad(index: usize, message: impl Into<String>) -> TrainError {
    TrainError::Sample { index, message: message.into() }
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

/// A group's loss estimates: the loss to differentiate, its value, the action part, and the
/// per-sample losses when asked for.
type LossEstimates = (Var, f32, f32, Option<Vec<f32>>);

impl SlowTrainer {
    /// A trainer for `dit`; `threads` CPU threads.
    pub fn new(dit: SlowDit, cfg: SlowTrainConfig, threads: usize) -> Self {
        let opt = AdamW::new(AdamWConfig { weight_decay: cfg.weight_decay, ..AdamWConfig::default() });
        Self { dit, opt, cfg, cpu: Cpu::new(threads), sync: GradSync::default() }
    }

    fn model_cfg(&self) -> &Config {
        self.dit.config()
    }

    /// The clean inputs of the samples `idx` (one layout).
    pub(crate) fn clean_group(&self, batch: &[SlowSample], idx: &[usize]) -> Result<SlowGroup, TrainError> {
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
        let (mut video, mut states, mut acts, mut ma) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut action_masks = Vec::with_capacity(b);
        let mut target_rows = Vec::new();
        let mut row = 0usize;
        for seg in layout.segments() {
            let SegmentKind::Video { frames: n, .. } = seg.kind else { continue };
            let len = n * geo.tokens_per_frame();
            if seg.stream == Stream::Target {
                target_rows.extend((row..row + len).map(|r| (r, seg.block)));
            }
            row += len;
        }
        let tv = row;
        for &i in idx {
            let s = &batch[i];
            let ls = s.latents.shape();
            if ls != [geo.channels, frames, geo.height, geo.width] {
                return Err(bad(
                    i,
                    format!("latents {ls:?}, expected [{}, {frames}, {}, {}]", geo.channels, geo.height, geo.width),
                ));
            }
            if !s.latents.all_finite() {
                return Err(bad(i, "non-finite latents"));
            }
            for seg in layout.segments() {
                let SegmentKind::Video { first_frame, frames: n } = seg.kind else { continue };
                geo.patchify(s.latents.data(), frames, first_frame..first_frame + n, &mut video)?;
            }
            if with_actions {
                let (Some(st), Some(ac)) = (&s.states, &s.actions) else {
                    return Err(bad(i, "a state/action sample batched with video-only ones"));
                };
                if st.len() != k || ac.len() != k {
                    return Err(bad(i, format!("{} states / {} action chunks, expected {k}", st.len(), ac.len())));
                }
                action_masks.push(ac[0].mask);
                for (t, (state, chunk)) in st.iter().zip(ac).enumerate() {
                    if chunk.horizon() != na {
                        return Err(bad(i, format!("transition {t} has {} actions, expected {na}", chunk.horizon())));
                    }
                    if state.check_finite().is_err() || chunk.check_finite().is_err() {
                        return Err(bad(i, format!("non-finite state/actions in transition {t}")));
                    }
                    vector_token(&state.values, state.mask, &mut states);
                    for h in 0..na {
                        acts.extend_from_slice(chunk.step(h));
                        for d in 0..A {
                            let valid = chunk.mask.get(d) && chunk.step_mask.get(h).copied().unwrap_or(true);
                            ma.push(if valid { 1.0 } else { 0.0 });
                        }
                    }
                }
            }
        }
        if video.len() != b * tv * dz {
            return Err(bad(idx[0], format!("{} video values, expected {}", video.len(), b * tv * dz)));
        }
        // loss mask of the target tokens: their view validity
        let valid = layout.query_valid();
        let mut mask_rows = Vec::new();
        for (n, seg) in layout.segments().iter().enumerate() {
            if seg.stream == Stream::Target {
                let rows = &valid[layout.offsets()[n]..layout.offsets()[n + 1]];
                mask_rows.extend(rows.iter().map(|v| if *v { 1.0 } else { 0.0 }));
            }
        }
        let tz = target_rows.len();
        let mask_v: Vec<f32> = (0..b).flat_map(|_| mask_rows.iter().copied()).collect();
        let texts: Vec<(usize, &zima_core::array::Array)> = idx.iter().map(|&i| (i, &batch[i].text)).collect();
        let nst = layout.stream_len(Stream::State);
        let nac = layout.stream_len(Stream::Action);
        let mut action_blocks = Vec::with_capacity(nac);
        for seg in layout.segments() {
            if seg.stream == Stream::Action {
                if let SegmentKind::Vector { len, .. } = seg.kind {
                    action_blocks.extend(std::iter::repeat_n(seg.block, len));
                }
            }
        }
        Ok(SlowGroup {
            b,
            idx: idx.to_vec(),
            clean_video: video,
            target_rows,
            tv,
            dz,
            state: with_actions.then(|| Tensor::from_vec(states, &[b, nst, 2 * A])).transpose()?,
            clean_actions: with_actions.then_some(acts),
            action_masks,
            action_blocks,
            na_tokens: if with_actions { nac } else { 0 },
            mask_v: Tensor::from_vec(mask_v, &[b, tz, 1])?,
            mask_a: with_actions.then(|| Tensor::from_vec(ma, &[b, nac, A])).transpose()?,
            text: text_batch(&texts, cfg.slow.text_dim, cfg.text_len)?,
            layout,
        })
    }

    /// The flow-matching loss of a group on `g` for `dit` (noise from `rng`): per-block σ shared
    /// by a transition's video target and its actions; `(total, video, action)`.
    pub(crate) fn group_loss(
        &self,
        dit: &SlowDit,
        g: &mut Graph,
        gr: &SlowGroup,
        draws: &mut Draws<'_>,
    ) -> Result<(Var, f32, f32), TrainError> {
        let (l, v, a, _) = self.group_loss_estimates(dit, g, gr, draws)?;
        Ok((l, v, a))
    }

    /// [`Self::group_loss`] and the clean action estimates `x_σ − σ·v̂` `[B·Na·A]` of the pass
    /// (None for video-only groups).
    fn group_loss_estimates(
        &self,
        dit: &SlowDit,
        g: &mut Graph,
        gr: &SlowGroup,
        draws: &mut Draws<'_>,
    ) -> Result<LossEstimates, TrainError> {
        if let Some(&i) = gr.idx.iter().find(|&&i| draws.at(i).is_none()) {
            return Err(TrainError::Sample { index: i, message: "no noise stream".into() });
        }
        let k = self.model_cfg().video.chunks;
        let sig: Vec<Vec<f32>> = gr
            .idx
            .iter()
            .map(|&i| (0..k).filter_map(|_| draws.at(i).map(|r| draw_sigma(r, self.cfg.shift))).collect())
            .collect();
        let sigma_of = |s: usize, blk: u32| sig[s].get(blk as usize).copied().unwrap_or(0.0);
        let idx = &gr.idx;
        let noise = |clean: &[f32], per: usize, block_of: &dyn Fn(usize) -> u32, draws: &mut Draws<'_>| {
            let (mut x, mut t) = (Vec::with_capacity(clean.len()), Vec::with_capacity(clean.len()));
            for (i, c) in clean.iter().enumerate() {
                let s = i / per.max(1);
                let sg = sigma_of(s, block_of(i % per.max(1)));
                let e = draws.at(idx[s]).map_or(0.0, |r| r.normal() as f32);
                x.push((1.0 - sg) * c + sg * e);
                t.push(e - c);
            }
            (x, t)
        };
        let dz = gr.dz;
        let (xz, tvz) = noise(&gr.clean_targets(), gr.tz() * dz, &|i| gr.target_rows[i / dz].1, draws);
        let xa = gr.clean_actions.as_ref().map(|a| noise(a, gr.na_tokens * A, &|i| gr.action_blocks[i / A], draws));
        let (pv, pa) = slow_velocity(dit, g, gr, &xz, xa.as_ref().map(|(x, _)| x.as_slice()), &sigma_of)?;
        let tv = g.constant("target_v", Tensor::from_vec(tvz, &[gr.b, gr.tz(), dz])?)?;
        let lv = g.masked_mse(pv, tv, &gr.mask_v)?;
        let lv_val = g.value(lv)?.item()?;
        let mut loss = g.scale(lv, self.cfg.lambda_vid)?;
        let mut la_val = 0.0;
        let mut estimates = None;
        if let (Some(pa), Some((xs, ta)), Some(ma)) = (pa, xa, &gr.mask_a) {
            let v = g.value(pa)?.to_vec();
            let per = gr.na_tokens * A;
            estimates = Some(
                (0..v.len())
                    .map(|i| xs[i] - sigma_of(i / per.max(1), gr.action_blocks[(i % per.max(1)) / A]) * v[i])
                    .collect(),
            );
            let ta = g.constant("target_a", Tensor::from_vec(ta, &[gr.b, gr.na_tokens, A])?)?;
            let la = g.masked_mse(pa, ta, ma)?;
            la_val = g.value(la)?.item()?;
            let la = g.scale(la, self.cfg.lambda_act)?;
            loss = g.add(loss, la)?;
        }
        Ok((loss, lv_val, la_val, estimates))
    }

    /// Samples grouped by layout (view validity, action streams present), in batch order.
    pub(crate) fn groups(&self, batch: &[SlowSample]) -> Vec<Vec<usize>> {
        let mut map: BTreeMap<(u8, bool), Vec<usize>> = BTreeMap::new();
        for (i, s) in batch.iter().enumerate() {
            let bits = (0..3).fold(0u8, |a, v| a | ((s.view_mask.get(v) as u8) << v));
            let acts = !self.cfg.video_only && s.states.is_some() && s.actions.is_some();
            map.entry((bits, acts)).or_default().push(i);
        }
        map.into_values().collect()
    }

    /// One optimiser step on `batch` (the randomness of step `step`,
    /// [`Self::step_with_estimates`]).
    pub fn step(&mut self, batch: &[SlowSample], step: u64) -> Result<StepReport, TrainError> {
        let keys: Vec<u64> = (0..batch.len() as u64).collect();
        Ok(self.step_with_estimates(batch, &keys, step)?.0)
    }

    /// The clean action estimates `[K·na·A]` per sample of the loss pass on `batch` (noise of
    /// `seed`), without updating (empty for video-only samples).
    pub fn estimates(&self, batch: &[SlowSample], seed: u64) -> Result<Vec<Vec<f32>>, TrainError> {
        let mut rng = step_rng(seed, u64::MAX);
        let mut draws = Draws::Shared(&mut rng);
        let mut out = vec![Vec::new(); batch.len()];
        for idx in self.groups(batch) {
            let gr = self.clean_group(batch, &idx)?;
            let mut g = Graph::no_grad(&self.cpu);
            let (_, _, _, e) = self.group_loss_estimates(&self.dit, &mut g, &gr, &mut draws)?;
            scatter_estimates(&mut out, &idx, e);
        }
        Ok(out)
    }

    /// [`Self::step`], also returning the pass's clean action estimates per sample (what the
    /// adapter's native-space loss reads, [`super::adapter`]).
    /// Sample `i` draws its noise from the stream of `keys[i]` (its position in the step's
    /// global batch, [`super::sample_rngs`]): the same in one process as on whichever rank of a
    /// data-parallel job trains it.
    pub fn step_with_estimates(
        &mut self,
        batch: &[SlowSample],
        keys: &[u64],
        step: u64,
    ) -> Result<(StepReport, Vec<Vec<f32>>), TrainError> {
        if batch.is_empty() {
            return Err(bad(0, "empty batch"));
        }
        if keys.len() != batch.len() {
            return Err(bad(0, format!("{} noise keys for {} samples", keys.len(), batch.len())));
        }
        let mut streams = StepStreams::new(self.cfg.seed, step, keys)?;
        let mut draws = streams.draws();
        self.dit.store_mut().zero_grad();
        let (mut loss, mut lv, mut la) = (0.0f32, 0.0f32, 0.0f32);
        let mut est = vec![Vec::new(); batch.len()];
        let groups = self.groups(batch);
        let n = groups.len();
        for (j, idx) in groups.into_iter().enumerate() {
            let w = idx.len() as f32 / batch.len() as f32;
            let gr = self.clean_group(batch, &idx)?;
            let mut g = Graph::new(&self.cpu);
            let (l, v, a, e) = self.group_loss_estimates(&self.dit, &mut g, &gr, &mut draws)?;
            scatter_estimates(&mut est, &idx, e);
            let l = g.scale(l, w)?;
            loss += g.value(l)?.item()?;
            lv += w * v;
            la += w * a;
            self.sync.backward(g, l, self.dit.store_mut(), j + 1 == n)?;
        }
        let grad_norm = clip_grad_norm(self.dit.store_mut(), self.cfg.clip_norm)?;
        let lr = self.cfg.schedule.lr(step);
        self.opt.step(self.dit.store_mut(), lr)?;
        let report = StepReport { loss, loss_vid: lv, loss_act: la, grad_norm, lr };
        Ok((report, est))
    }

    /// The loss on `batch` without updating (held-out evaluation; noise of `seed`).
    pub fn eval(&self, batch: &[SlowSample], seed: u64) -> Result<StepReport, TrainError> {
        let mut rng = step_rng(seed, u64::MAX);
        let mut draws = Draws::Shared(&mut rng);
        let (mut loss, mut lv, mut la) = (0.0f32, 0.0f32, 0.0f32);
        for idx in self.groups(batch) {
            let w = idx.len() as f32 / batch.len().max(1) as f32;
            let gr = self.clean_group(batch, &idx)?;
            let mut g = Graph::no_grad(&self.cpu);
            let (l, v, a) = self.group_loss(&self.dit, &mut g, &gr, &mut draws)?;
            loss += w * g.value(l)?.item()?;
            lv += w * v;
            la += w * a;
        }
        Ok(StepReport { loss, loss_vid: lv, loss_act: la, grad_norm: 0.0, lr: 0.0 })
    }
}

/// Per-sample slices of a group's `[B·Na·A]` estimates into `out` (batch order).
fn scatter_estimates(out: &mut [Vec<f32>], idx: &[usize], e: Option<Vec<f32>>) {
    let Some(e) = e else { return };
    let per = e.len() / idx.len().max(1);
    for (s, &i) in idx.iter().enumerate() {
        out[i] = e[s * per..(s + 1) * per].to_vec();
    }
}
