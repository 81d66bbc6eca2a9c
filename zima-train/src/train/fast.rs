//! Fast action-head training (docs/design.md §4–5, stage III): Slow frozen, action-only flow matching
//! with the RTC offset (already applied to the sample) and a committed clean prefix.

use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, Mutex};

use zima_core::model::{Guidance, SlowRequest};
use zima_core::observation::Timestamp;
use zima_models::engine::optim::{clip_grad_norm, AdamW, AdamWConfig, LrSchedule};
use zima_models::engine::{Cpu, Graph, Tensor};
use zima_models::models::slow::layout_timesteps;
use zima_models::models::tokens::{vector_token, A};
use zima_models::models::{FastDit, FastGuidance, FastInputs, SlowWorldModel};
use zima_models::schedulers::UniPcScheduler;
use zima_models::sequence::Stream;

use super::slow::text_batch;
use super::{draw_sigma, step_rng, Draws, FastSample, StepReport, StepStreams, TrainError};
use crate::parallel::GradSync;

/// Fast training settings.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FastTrainConfig {
    /// Learning-rate schedule.
    pub schedule: LrSchedule,
    /// Shift of the training σ distribution (and of the Slow rollout's schedule).
    pub shift: f64,
    /// Global gradient-norm clip.
    pub clip_norm: f32,
    /// AdamW weight decay.
    pub weight_decay: f32,
    /// Longest committed prefix drawn (`p ∈ [0, max_prefix]`, at most valid − 1).
    pub max_prefix: usize,
    /// Denoising steps of the Slow rollout that supplies the guidance (one of its steps is drawn).
    pub guidance_steps: usize,
    /// Samples one Slow rollout serves (1: a fresh rollout for every sample). Above 1, the
    /// guidance of a recorded Slow context (file, episode, first frame) is kept and handed to
    /// the next `guidance_reuse − 1` samples of the same context, then rolled out anew with a
    /// new seed: the Slow's cost per sample falls by that factor. Kept entries are bounded by
    /// [`GUIDANCE_CACHE_BYTES`]; a resumed run starts with none.
    pub guidance_reuse: usize,
    /// Standard deviation of Gaussian noise added to the normalised state the head reads (0: none).
    /// Exact state values identify a training scene, so a head can replay it without looking;
    /// noise makes the state a coarse cue and leaves the scene to the observation.
    pub state_noise: f32,
    /// Fraction of the samples of a supervised step whose observation the head does not see
    /// (its frames replaced by zeros, mid-grey in the normalised pixels; 0: none; not in
    /// [`FastTrainer::eval`] nor in distillation): on those the chunk must come from the state,
    /// the instruction and the Slow's guidance, so the head learns to read the guidance.
    pub obs_dropout: f32,
    /// Seed of the per-step randomness.
    pub seed: u64,
}

impl FastTrainConfig {
    /// Checks the values a step relies on, naming the key (`train.fast.<key>`).
    pub fn validate(&self) -> Result<(), String> {
        if !(0.0..=1.0).contains(&self.obs_dropout) {
            return Err(format!("train.fast.obs_dropout must lie in [0, 1], got {}", self.obs_dropout));
        }
        Ok(())
    }
}

impl Default for FastTrainConfig {
    fn default() -> Self {
        Self {
            schedule: LrSchedule::WarmupConstant { peak: 1e-4, warmup: 100 },
            shift: 5.0,
            clip_norm: 1.0,
            weight_decay: 0.01,
            max_prefix: 8,
            guidance_steps: 2,
            guidance_reuse: 1,
            state_noise: 0.0,
            obs_dropout: 0.0,
            seed: 0,
        }
    }
}

/// The most bytes of guidance a [`FastTrainer`] keeps for reuse.
pub const GUIDANCE_CACHE_BYTES: usize = 2 << 30;

/// Guidance kept for reuse: per context key, the rollout and the samples it may still serve.
#[derive(Default)]
struct GuidanceCache {
    entries: HashMap<u64, (Arc<Guidance>, usize)>,
    bytes: usize,
}

fn guidance_bytes(g: &Guidance) -> usize {
    g.steps.iter().flatten().map(|kv| 4 * (kv.k.data().len() + kv.v.data().len())).sum()
}

impl GuidanceCache {
    /// The kept rollout of `key`, one use fewer (dropped at its last).
    fn take(&mut self, key: u64) -> Option<Arc<Guidance>> {
        let (g, left) = self.entries.get_mut(&key)?;
        let g = g.clone();
        *left -= 1;
        if *left == 0 {
            if let Some((old, _)) = self.entries.remove(&key) {
                self.bytes -= guidance_bytes(&old);
            }
        }
        Some(g)
    }

    /// Keeps `g` for `uses` more samples of `key`, within the byte budget.
    fn keep(&mut self, key: u64, g: &Arc<Guidance>, uses: usize) {
        let size = guidance_bytes(g);
        if uses == 0 || self.entries.contains_key(&key) || self.bytes + size > GUIDANCE_CACHE_BYTES {
            return;
        }
        self.bytes += size;
        self.entries.insert(key, (g.clone(), uses));
    }
}

/// Trains a [`FastDit`] against a frozen Slow world model, or without one.
pub struct FastTrainer {
    /// The network being trained.
    pub fast: FastDit,
    /// The frozen Slow branch (inference only; no gradient reaches it). `None`: the head is
    /// trained without guidance — the no-world-model baseline, which sees only the state, the
    /// current observation and the instruction.
    pub slow: Option<SlowWorldModel>,
    /// Its optimiser.
    pub opt: AdamW,
    /// Settings.
    pub cfg: FastTrainConfig,
    pub(crate) cpu: Cpu,
    cache: Mutex<GuidanceCache>,
    /// The gradient all-reduce over the job's ranks (one process: none).
    pub sync: GradSync,
}

/// The inputs of one layout group of Fast samples.
pub(crate) struct FastGroup {
    pub layout: zima_models::sequence::SequenceLayout,
    pub obs: Tensor,
    pub state: Tensor,
    pub text: Tensor,
    /// `[B, H, A]` clean chunks (0 beyond the valid steps).
    pub clean: Vec<f32>,
    /// `[B, H, A]` 1 where supervised: valid slot, past the prefix, before the padding.
    pub supervised: Tensor,
    pub prefix: Vec<usize>,
    /// The batch positions of the group's samples (which of the step's noise streams each reads).
    pub idx: Vec<usize>,
    pub masks: Vec<zima_core::slots::Mask>,
    /// Per sample, the Slow guidance (none without a Slow: every sample of a trainer alike).
    pub guidance: Vec<Option<Arc<Guidance>>>,
    pub valid: usize,
    pub b: usize,
    pub h: usize,
}

/// Fast velocities `[B, H, A]` of noised chunks `x [B, H, A]` (the prefix positions hold the
/// clean values) at per-sample `sigma`, each sample reading Slow step `js[s]` of its guidance.
pub(crate) fn velocity(
    dit: &FastDit,
    g: &mut Graph,
    grp: &FastGroup,
    x: &[f32],
    sigma: &[f32],
    js: &[usize],
) -> Result<zima_models::engine::Var, TrainError> {
    let (b, h) = (grp.b, grp.h);
    let mut act = Vec::with_capacity(b * h * 2 * A);
    let mut ts = Vec::with_capacity(b * grp.layout.len());
    let mut guides = Vec::with_capacity(b);
    for s in 0..b {
        for k in 0..h {
            let row = &x[(s * h + k) * A..(s * h + k + 1) * A];
            if k < grp.valid {
                vector_token(row, grp.masks[s], &mut act);
            } else {
                act.extend(std::iter::repeat_n(0.0, 2 * A));
            }
        }
        let mut t = layout_timesteps(&grp.layout, |st, _| if st == Stream::Action { sigma[s] } else { 0.0 });
        let a0 = grp.layout.offsets()[2];
        for v in t.iter_mut().skip(a0).take(grp.prefix[s]) {
            *v = 0.0;
        }
        ts.extend(t);
        if let Some(gd) = &grp.guidance[s] {
            guides.push(FastGuidance::from_guidance(gd, js[s])?);
        }
    }
    if !guides.is_empty() && guides.len() != b {
        return Err(bad(0, "a group mixes samples with and without guidance"));
    }
    let inp = FastInputs {
        layout: &grp.layout,
        obs: grp.obs.clone(),
        state: grp.state.clone(),
        action: Tensor::from_vec(act, &[b, h, 2 * A])?,
        timesteps: &ts,
        text: grp.text.clone(),
    };
    let gd = if guides.is_empty() { None } else { Some(stack_guidance(&guides)?) };
    Ok(dit.forward(g, &inp, gd.as_ref())?)
}

fn bad(index: usize, message: impl Into<String>) -> TrainError {
    TrainError::Sample { index, message: message.into() }
}

/// A batch-1 guidance concatenated over a group into `[B, Tg, Ds]` per layer.
fn stack_guidance(parts: &[FastGuidance]) -> Result<FastGuidance, TrainError> {
    let first = parts.first().ok_or_else(|| bad(0, "empty group"))?;
    let mut layers = Vec::with_capacity(first.layers.len());
    for l in 0..first.layers.len() {
        let ks: Vec<&Tensor> = parts.iter().map(|p| &p.layers[l].0).collect();
        let vs: Vec<&Tensor> = parts.iter().map(|p| &p.layers[l].1).collect();
        layers.push((Tensor::concat(&ks, 0)?, Tensor::concat(&vs, 0)?));
    }
    Ok(FastGuidance { layers, positions: first.positions.clone(), valid: first.valid.clone() })
}

impl FastTrainer {
    /// A trainer for `fast` reading the guidance of `slow` (`None`: no guidance); `threads` CPU
    /// threads.
    pub fn new(fast: FastDit, slow: Option<SlowWorldModel>, cfg: FastTrainConfig, threads: usize) -> Self {
        let opt = AdamW::new(AdamWConfig { weight_decay: cfg.weight_decay, ..AdamWConfig::default() });
        Self { fast, slow, opt, cfg, cpu: Cpu::new(threads), cache: Mutex::default(), sync: GradSync::default() }
    }

    /// The guidance of the frozen Slow for one sample, rolled out with noise seed `seed`
    /// ([`Self::guidance_batch`] of that sample alone); `None` without a Slow.
    pub fn guidance(&self, s: &FastSample, seed: u64) -> Result<Option<Guidance>, TrainError> {
        Ok(self.guidance_batch(std::slice::from_ref(s), &[0], &[seed])?.pop().flatten())
    }

    /// The guidance of the frozen Slow for the samples `idx` of `batch`, the sample `idx[i]`
    /// rolled out from its context with noise seed `seeds[i]`: one batched rollout per run of
    /// samples that can share one (same context length, state slots and text shape), equal to
    /// one rollout per sample up to float summation order. `None` for each without a Slow.
    pub fn guidance_batch(
        &self,
        batch: &[FastSample],
        idx: &[usize],
        seeds: &[u64],
    ) -> Result<Vec<Option<Guidance>>, TrainError> {
        Ok(self.rollouts(batch, idx, seeds)?.into_iter().map(|g| g.map(|g| (*g).clone())).collect())
    }

    /// The guidance of the samples `idx` of `batch` as training reads it: kept rollouts of the
    /// same context where [`FastTrainConfig::guidance_reuse`] allows, fresh ones (noise seed
    /// `seeds[i]`) for the rest.
    pub fn training_guidance(
        &self,
        batch: &[FastSample],
        idx: &[usize],
        seeds: &[u64],
    ) -> Result<Vec<Option<Arc<Guidance>>>, TrainError> {
        let reuse = self.cfg.guidance_reuse.max(1);
        if self.slow.is_none() || reuse == 1 {
            return self.rollouts(batch, idx, seeds);
        }
        let mut out = vec![None; idx.len()];
        let mut missing = Vec::new();
        {
            let mut cache = self.cache.lock().map_err(|_| bad(0, "the guidance cache was poisoned"))?;
            for (j, &i) in idx.iter().enumerate() {
                match batch[i].context_key.and_then(|k| cache.take(k)) {
                    Some(g) => out[j] = Some(g),
                    None => missing.push(j),
                }
            }
        }
        let mi: Vec<usize> = missing.iter().map(|&j| idx[j]).collect();
        let ms: Vec<u64> = missing.iter().map(|&j| seeds[j]).collect();
        let fresh = self.rollouts(batch, &mi, &ms)?;
        let mut cache = self.cache.lock().map_err(|_| bad(0, "the guidance cache was poisoned"))?;
        for (&j, g) in missing.iter().zip(fresh) {
            if let (Some(k), Some(g)) = (batch[idx[j]].context_key, &g) {
                cache.keep(k, g, reuse - 1);
            }
            out[j] = g;
        }
        Ok(out)
    }

    /// One Slow rollout per sample of `idx`, batched (see [`Self::guidance_batch`]).
    fn rollouts(
        &self,
        batch: &[FastSample],
        idx: &[usize],
        seeds: &[u64],
    ) -> Result<Vec<Option<Arc<Guidance>>>, TrainError> {
        let Some(slow) = &self.slow else { return Ok(vec![None; idx.len()]) };
        if seeds.len() != idx.len() {
            return Err(bad(0, format!("{} seeds for {} samples", seeds.len(), idx.len())));
        }
        let sched = UniPcScheduler::new(self.cfg.shift).map_err(|e| bad(0, e.to_string()))?;
        let reqs: Vec<SlowRequest> = idx
            .iter()
            .zip(seeds)
            .map(|(&i, &seed)| {
                let s = &batch[i];
                SlowRequest {
                    context: &s.slow_context,
                    view_mask: s.view_mask,
                    state: Some(&s.slow_state),
                    text: &s.text,
                    steps: self.cfg.guidance_steps.max(1),
                    seed,
                    observed_at: Timestamp(0),
                }
            })
            .collect();
        let key = |r: &SlowRequest| {
            (r.context.shape().to_vec(), r.view_mask, r.state.map(|s| s.mask), r.text.shape().to_vec())
        };
        let mut runs: Vec<(_, Vec<usize>)> = Vec::new();
        for (i, r) in reqs.iter().enumerate() {
            let k = key(r);
            match runs.iter_mut().find(|(rk, _)| *rk == k) {
                Some((_, members)) => members.push(i),
                None => runs.push((k, vec![i])),
            }
        }
        let mut out = vec![None; idx.len()];
        for (_, members) in runs {
            let part: Vec<SlowRequest> = members.iter().map(|&i| reqs[i].clone()).collect();
            let rolled = slow.rollout_group(&part, &sched)?;
            for (&i, o) in members.iter().zip(rolled) {
                out[i] = Some(o.guidance);
            }
        }
        Ok(out)
    }

    pub(crate) fn groups(&self, batch: &[FastSample]) -> Vec<Vec<usize>> {
        let mut map: BTreeMap<(u8, usize), Vec<usize>> = BTreeMap::new();
        for (i, s) in batch.iter().enumerate() {
            let bits = (0..3).fold(0u8, |a, v| a | ((s.view_mask.get(v) as u8) << v));
            let valid = s.actions.step_mask.iter().take_while(|v| **v).count();
            map.entry((bits, valid)).or_default().push(i);
        }
        map.into_values().collect()
    }

    /// The inputs of one layout group (no noise drawn yet): observation/state/text tensors,
    /// the clean chunks, the supervision masks, per-sample prefixes and guidance. `hide`: the
    /// observations of a fraction [`FastTrainConfig::obs_dropout`] of the samples are zeroed.
    /// Sample `batch[i]` draws from `draws.at(i)`.
    pub(crate) fn build_group(
        &self,
        batch: &[FastSample],
        idx: &[usize],
        draws: &mut Draws<'_>,
        hide: bool,
    ) -> Result<FastGroup, TrainError> {
        let cfg = self.fast.config();
        let geo = self.fast.geometry();
        let dz = geo.token_dim();
        let h = cfg.action.horizon;
        let first = &batch[idx[0]];
        let valid = first.actions.step_mask.iter().take_while(|v| **v).count();
        if valid == 0 {
            return Err(bad(idx[0], "no valid action step"));
        }
        let view_valid: Vec<bool> = (0..cfg.video.views).map(|v| first.view_mask.get(v)).collect();
        let layout = self.fast.layout(valid, &view_valid)?;
        let b = idx.len();
        self.cfg.validate().map_err(TrainError::Settings)?;
        let dropout = if hide { self.cfg.obs_dropout } else { 0.0 };
        let (mut obs, mut state, mut clean, mut slots) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let (mut prefix, mut seeds, mut masks) = (Vec::new(), Vec::new(), Vec::new());
        for &i in idx {
            let s = &batch[i];
            let rng = draws.at(i).ok_or_else(|| bad(i, "no noise stream"))?;
            let os = s.obs.shape();
            if os != [geo.channels, 1, geo.height, geo.width] {
                return Err(bad(
                    i,
                    format!("observation {os:?}, expected [{}, 1, {}, {}]", geo.channels, geo.height, geo.width),
                ));
            }
            if s.actions.horizon() != h {
                return Err(bad(i, format!("{} actions, expected {h}", s.actions.horizon())));
            }
            if s.actions.check_finite().is_err() || s.state.check_finite().is_err() || !s.obs.all_finite() {
                return Err(bad(i, "non-finite input"));
            }
            let at = obs.len();
            geo.patchify(s.obs.data(), 1, 0..1, &mut obs)?;
            // drawn only where enabled, so runs without it keep their random stream
            if dropout > 0.0 && rng.uniform() < f64::from(dropout) {
                obs[at..].iter_mut().for_each(|v| *v = 0.0);
            }
            if !cfg.action.state_input {
                state.resize(state.len() + 2 * A, 0.0);
            } else if self.cfg.state_noise > 0.0 {
                let mut noisy = s.state.values;
                for d in s.state.mask.indices() {
                    noisy[d] += self.cfg.state_noise * rng.normal() as f32;
                }
                vector_token(&noisy, s.state.mask, &mut state);
            } else {
                vector_token(&s.state.values, s.state.mask, &mut state);
            }
            let p = rng.below((self.cfg.max_prefix.min(valid - 1) + 1) as u64) as usize;
            // each sample weighs the same whatever its prefix: its supervised entries weigh
            // 1/count (the loss is the mean over samples of their own mean), so a batch split
            // over ranks averages to the whole batch's loss
            let count = (valid - p) * s.actions.mask.indices().count();
            let weight = 1.0 / count.max(1) as f32;
            for k in 0..h {
                for (d, x) in s.actions.step(k).iter().enumerate() {
                    clean.push(if k < valid { *x } else { 0.0 });
                    slots.push(if k >= p && k < valid && s.actions.mask.get(d) { weight } else { 0.0 });
                }
            }
            prefix.push(p);
            masks.push(s.actions.mask);
            seeds.push(rng.next_u64());
        }
        let guidance = self.training_guidance(batch, idx, &seeds)?;
        let to = geo.tokens_per_frame();
        let texts: Vec<(usize, &zima_core::array::Array)> = idx.iter().map(|&i| (i, &batch[i].text)).collect();
        Ok(FastGroup {
            obs: Tensor::from_vec(obs, &[b, to, dz])?,
            state: Tensor::from_vec(state, &[b, 1, 2 * A])?,
            text: text_batch(&texts, cfg.fast.text_dim, cfg.text_len)?,
            clean,
            supervised: Tensor::from_vec(slots, &[b, h, A])?,
            prefix,
            idx: idx.to_vec(),
            masks,
            guidance,
            valid,
            layout,
            b,
            h,
        })
    }

    /// The supervised flow-matching loss of a group: `(loss, value)`.
    pub(crate) fn supervised_loss(
        &self,
        dit: &FastDit,
        g: &mut Graph,
        grp: &FastGroup,
        draws: &mut Draws<'_>,
    ) -> Result<(zima_models::engine::Var, f32), TrainError> {
        let (b, h) = (grp.b, grp.h);
        let mut x = grp.clean.clone();
        let mut target = vec![0.0f32; b * h * A];
        let mut sigma = Vec::with_capacity(b);
        for s in 0..b {
            let rng = draws.at(grp.idx[s]).ok_or_else(|| bad(grp.idx[s], "no noise stream"))?;
            let sg = draw_sigma(rng, self.cfg.shift);
            sigma.push(sg);
            for k in grp.prefix[s]..grp.valid {
                for d in 0..A {
                    let i = (s * h + k) * A + d;
                    let e = rng.normal() as f32;
                    target[i] = e - x[i];
                    x[i] = (1.0 - sg) * x[i] + sg * e;
                }
            }
        }
        let mut js = Vec::with_capacity(grp.guidance.len());
        for (gd, &i) in grp.guidance.iter().zip(&grp.idx) {
            let rng = draws.at(i).ok_or_else(|| bad(i, "no noise stream"))?;
            js.push(gd.as_ref().map_or(0, |gd| rng.below(gd.steps.len().max(1) as u64) as usize));
        }
        let v = velocity(dit, g, grp, &x, &sigma, &js)?;
        let t = g.constant("target", Tensor::from_vec(target, &[b, h, A])?)?;
        let loss = g.masked_mse(v, t, &grp.supervised)?;
        let value = g.value(loss)?.item()?;
        Ok((loss, value))
    }

    /// One optimiser step on a whole global batch (sample `i` at position `i`).
    pub fn step(&mut self, batch: &[FastSample], step: u64) -> Result<StepReport, TrainError> {
        let keys: Vec<u64> = (0..batch.len() as u64).collect();
        self.step_keyed(batch, &keys, step)
    }

    /// One optimiser step, sample `i` drawing its noise from the stream of `keys[i]` (its
    /// position in the step's global batch, [`super::sample_rngs`]), so that it draws the same
    /// in one process as on whichever rank of a data-parallel job trains it.
    pub fn step_keyed(&mut self, batch: &[FastSample], keys: &[u64], step: u64) -> Result<StepReport, TrainError> {
        if batch.is_empty() {
            return Err(bad(0, "empty batch"));
        }
        if keys.len() != batch.len() {
            return Err(bad(0, format!("{} noise keys for {} samples", keys.len(), batch.len())));
        }
        let mut streams = StepStreams::new(self.cfg.seed, step, keys)?;
        let mut draws = streams.draws();
        self.fast.store_mut().zero_grad();
        let mut total = 0.0f32;
        let groups = self.groups(batch);
        let n = groups.len();
        for (j, idx) in groups.into_iter().enumerate() {
            let w = idx.len() as f32 / batch.len() as f32;
            let grp = self.build_group(batch, &idx, &mut draws, true)?;
            let mut g = Graph::new(&self.cpu);
            let (l, v) = self.supervised_loss(&self.fast, &mut g, &grp, &mut draws)?;
            total += w * v;
            let l = g.scale(l, w)?;
            self.sync.backward(g, l, self.fast.store_mut(), j + 1 == n)?;
        }
        let grad_norm = clip_grad_norm(self.fast.store_mut(), self.cfg.clip_norm)?;
        let lr = self.cfg.schedule.lr(step);
        self.opt.step(self.fast.store_mut(), lr)?;
        Ok(StepReport { loss: total, loss_vid: 0.0, loss_act: total, grad_norm, lr })
    }

    /// The loss on `batch` without updating (noise of `seed`).
    pub fn eval(&self, batch: &[FastSample], seed: u64) -> Result<StepReport, TrainError> {
        let mut rng = step_rng(seed, u64::MAX);
        let mut draws = Draws::Shared(&mut rng);
        let mut total = 0.0f32;
        for idx in self.groups(batch) {
            let w = idx.len() as f32 / batch.len().max(1) as f32;
            let grp = self.build_group(batch, &idx, &mut draws, false)?;
            let mut g = Graph::no_grad(&self.cpu);
            let (_, v) = self.supervised_loss(&self.fast, &mut g, &grp, &mut draws)?;
            total += w * v;
        }
        Ok(StepReport { loss: total, loss_vid: 0.0, loss_act: total, grad_norm: 0.0, lr: 0.0 })
    }
}
