//! The Slow branch: a block-causal joint video + action flow-matching DiT (docs/design.md §3).
//!
//! Legend: `B` batch, `T` tokens, `Tv` video tokens (context + targets), `Cz·P` values per video
//! token, `Na` action tokens, `A = 100`, `N` exported layers, `Tc` context latent frames,
//! `fpb` latent frames per block.
//!
//! * [`SlowDit`] is the trainable network: [`SlowDit::forward`] runs one pass over a
//!   [`SequenceLayout`] (a training clip with `K` teacher-forced transitions, or a rollout) and
//!   returns the predicted video velocity of every video token, the action velocity of every
//!   action token, and the per-layer video K/V of the first `N` layers.
//! * [`SlowWorldModel`] is the [`WorldModel`] plugin: a rollout denoises the next block (and its
//!   `H/K` auxiliary actions) from the observed context with any [`Scheduler`], exporting the
//!   guidance of every denoising step.
//!
//! Rollout layout (**decision**): the observed context is `c_0` (one latent frame) plus
//! `m ≥ 0` history blocks `c_1..c_m`; one transition `z_m` (+ `s_m`, `a_m`) is denoised. Video
//! and action tokens of `z_m`/`a_m` share the step's σ (coupled noise), clean tokens get σ = 0.
//! The exported guidance carries the video tokens' positions with time measured from the last
//! observed latent frame (frame `Tc − 1` → 0), the frame where the Fast branch places its
//! observation. A rollout runs the static tokens (context, state) once and only the noised
//! tokens per step ([`super::cache`]).

use std::sync::Arc;

use zima_core::array::Array;
use zima_core::model::{Guidance, LayerKv, ModelError, SlowOutput, SlowRequest, WorldModel};
use zima_core::scheduler::{sample, Scheduler};
use zima_core::vectors::ActionChunk;

use crate::config::{Config, VideoPrediction, CLEAN_SIGMA_MIN};
use crate::engine::blocks::{ForwardOps, ModulatedHead};
use crate::engine::error::invalid;
use crate::engine::{Cpu, Graph, ParamStore, Result, Rng, Rope3d, Tensor, Var};
use crate::sequence::{Segment, SegmentKind, SequenceLayout, StateAttention, Stream};

use super::tokens::{self, PatchGeometry, A};
use super::tower::{gather, DitTower, Export, TowerInputs, TowerOutput};
use super::{backend_err, cache, check_text};

/// The trainable Slow DiT: parameters and their structure.
#[derive(Clone, Debug)]
pub struct SlowDit {
    cfg: Config,
    store: ParamStore,
    tower: DitTower,
    head: ModulatedHead,
}

/// Inputs of one Slow pass (see [`TowerInputs`] for the shapes).
#[derive(Clone, Debug)]
pub struct SlowInputs<'a> {
    /// Token order.
    pub layout: &'a SequenceLayout,
    /// `[B, Tv, Cz·P]` clean context and noised target tokens, in layout order.
    pub video: Tensor,
    /// `[B, Ns, 2A]` (None in video-only mode).
    pub state: Option<Tensor>,
    /// `[B, Na, 2A]` (None in video-only mode).
    pub action: Option<Tensor>,
    /// `[B·T]` timesteps (σ·1000).
    pub timesteps: &'a [f32],
    /// `[B, L, Ct]` text features.
    pub text: Tensor,
}

/// Outputs of one Slow pass.
#[derive(Clone, Debug)]
pub struct SlowPass {
    /// `[B, Tz, Cz·P]` predicted velocity of the noised target tokens (layout order).
    pub video: Option<Var>,
    /// `[B, Na, A]` predicted action velocity.
    pub action: Option<Var>,
    /// Per exported layer: `(K, V)` of the video tokens, `[B, Tv, D]`.
    pub kv: Vec<(Var, Var)>,
    /// Final hidden states of every token `[B, T, D]` (before the heads).
    pub hidden: Var,
}

impl SlowDit {
    /// A randomly initialised Slow DiT (deterministic in `seed`).
    pub fn new(cfg: &Config, seed: u64) -> Result<Self> {
        cfg.validate().map_err(|e| invalid("SlowDit::new", e.to_string()))?;
        let mut rng = Rng::new(seed);
        let mut store = ParamStore::new();
        let v = &cfg.video;
        let tower = DitTower::init(&mut store, &cfg.slow, v.latent_channels, v.patch, &mut rng)?;
        let head = ModulatedHead::init(&mut store, "head", cfg.slow.dim, tower.token_dim, cfg.slow.eps, &mut rng)?;
        Ok(Self { cfg: cfg.clone(), store, tower, head })
    }

    /// The configuration.
    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// The parameters.
    pub fn store(&self) -> &ParamStore {
        &self.store
    }

    /// The parameters, mutably (training, loading).
    pub fn store_mut(&mut self) -> &mut ParamStore {
        &mut self.store
    }

    /// Latent patch geometry of the canvas.
    pub fn geometry(&self) -> PatchGeometry {
        geometry(&self.cfg)
    }

    /// The training layout of a clip (`K` transitions; `video_only` drops `s`/`a`).
    pub fn training_layout(&self, video_only: bool, view_valid: &[bool]) -> Result<SequenceLayout> {
        let mut spec = self.cfg.slow_spec(video_only);
        spec.view_valid = view_valid.to_vec();
        SequenceLayout::slow(&spec).map_err(|e| invalid("SlowDit", e.to_string()))
    }

    /// The rollout layout for `context_frames = 1 + m·fpb` observed latent frames (see the
    /// module docs).
    pub fn rollout_layout(
        &self,
        context_frames: usize,
        with_actions: bool,
        view_valid: &[bool],
    ) -> Result<SequenceLayout> {
        let fpb = self.cfg.video.latent_frames_per_chunk();
        if context_frames == 0 || !(context_frames - 1).is_multiple_of(fpb) {
            return Err(invalid(
                "SlowDit::rollout_layout",
                format!("context has {context_frames} latent frames; expected 1 + m·{fpb}"),
            ));
        }
        let m = (context_frames - 1) / fpb;
        let video = |stream, block: usize, first_frame, frames| Segment {
            stream,
            block: block as u32,
            kind: SegmentKind::Video { first_frame, frames },
        };
        let mut segs = vec![video(Stream::Context, 0, 0, 1)];
        for i in 1..=m {
            segs.push(video(Stream::Context, i, 1 + (i - 1) * fpb, fpb));
        }
        segs.push(video(Stream::Target, m, context_frames, fpb));
        if with_actions {
            let na = self.cfg.action.horizon / self.cfg.video.chunks;
            segs.push(Segment {
                stream: Stream::State,
                block: m as u32,
                kind: SegmentKind::Vector { len: 1, valid: 1 },
            });
            segs.push(Segment {
                stream: Stream::Action,
                block: m as u32,
                kind: SegmentKind::Vector { len: na, valid: na },
            });
        }
        SequenceLayout::from_segments(
            crate::sequence::Branch::Slow,
            self.cfg.video.grid(),
            view_valid.to_vec(),
            StateAttention::default(),
            segs,
        )
        .map_err(|e| invalid("SlowDit::rollout_layout", e.to_string()))
    }

    /// One pass over the whole layout; `export` leading layers return their video K/V.
    pub fn forward<O: ForwardOps + ?Sized>(&self, g: &mut O, inp: &SlowInputs<'_>, export: usize) -> Result<SlowPass> {
        let layout = inp.layout;
        let pos = tokens::positions(layout, 0.0)?;
        let rope = Rope3d::new(&pos, self.cfg.slow.head_dim(), self.cfg.slow.rope_theta)?;
        let mask = layout.group_mask().map_err(|e| invalid("SlowDit", e.to_string()))?.mask;
        let ex = Export { layers: export, runs: tokens::runs(layout, Stream::is_video) };
        let (pass, _) = self.pass(g, inp, &rope, &mask, &[], &ex)?;
        Ok(pass)
    }

    /// A pass over the tokens of `inp.layout` with explicit RoPE tables, mask and extra K/V
    /// (the cached path runs the static and the dynamic tokens this way).
    pub fn pass<O: ForwardOps + ?Sized>(
        &self,
        g: &mut O,
        inp: &SlowInputs<'_>,
        rope: &Rope3d,
        mask: &crate::engine::AttnMask,
        extra: &[Option<(Var, Var)>],
        export: &Export,
    ) -> Result<(SlowPass, TowerOutput)> {
        let layout = inp.layout;
        let ti = TowerInputs {
            layout,
            video: Some(inp.video.clone()),
            state: inp.state.clone(),
            state_extra: None,
            video_extra: None,
            action: inp.action.clone(),
            timesteps: inp.timesteps,
            text: inp.text.clone(),
            text_kv: None,
            rope,
            self_mask: mask,
            queries: None,
        };
        let out = self.tower.forward(g, &self.store, &ti, extra, export)?;
        let has = |s: Stream| layout.stream_len(s) > 0;
        let video = if has(Stream::Target) {
            let runs = tokens::runs(layout, |s| s == Stream::Target);
            let h = gather(g, out.h, &runs)?;
            let e = gather(g, out.e, &runs)?;
            let y = self.head.forward(g, &self.store, h, e)?;
            Some(match self.cfg.video_prediction {
                VideoPrediction::Velocity => y,
                VideoPrediction::Clean => velocity_of_clean(g, inp, y)?,
            })
        } else {
            None
        };
        let action =
            if has(Stream::Action) { Some(self.tower.action_velocity(g, &self.store, layout, &out)?) } else { None };
        Ok((SlowPass { video, action, kv: out.kv.clone(), hidden: out.h }, out))
    }
}

/// The velocity `(x_σ − x̂) / max(σ, σ_min)` `[B, Tz, Cz·P]` of the target tokens whose clean
/// values the head predicted as `clean` ([`VideoPrediction::Clean`]); `x_σ` and `σ` are the
/// pass's noised inputs and timesteps.
fn velocity_of_clean<O: ForwardOps + ?Sized>(g: &mut O, inp: &SlowInputs<'_>, clean: Var) -> Result<Var> {
    let layout = inp.layout;
    let shape = inp.video.shape();
    let [b, tv, dz] = shape[..] else {
        return Err(invalid("SlowDit", format!("video input of shape {shape:?}, expected [B, Tv, Cz·P]")));
    };
    let t = layout.len();
    if inp.timesteps.len() != b * t {
        return Err(invalid("SlowDit", format!("{} timesteps, expected {}", inp.timesteps.len(), b * t)));
    }
    // (row among the video tokens, row in the layout) of every target token
    let (mut rows, mut vrow) = (Vec::new(), 0usize);
    for (n, seg) in layout.segments().iter().enumerate() {
        if !seg.stream.is_video() {
            continue;
        }
        let (a, e) = (layout.offsets()[n], layout.offsets()[n + 1]);
        if seg.stream == Stream::Target {
            rows.extend((0..e - a).map(|i| (vrow + i, a + i)));
        }
        vrow += e - a;
    }
    if vrow != tv {
        return Err(invalid("SlowDit", format!("{tv} video tokens given, the layout has {vrow}")));
    }
    let video = inp.video.to_vec();
    let tz = rows.len();
    let (mut scaled, mut inv) = (Vec::with_capacity(b * tz * dz), Vec::with_capacity(b * tz));
    for s in 0..b {
        for &(v, r) in &rows {
            let k = 1.0 / (inp.timesteps[s * t + r] / 1000.0).max(CLEAN_SIGMA_MIN);
            inv.push(k);
            let o = (s * tv + v) * dz;
            scaled.extend(video[o..o + dz].iter().map(|x| x * k));
        }
    }
    let scaled = g.constant("clean_xs", Tensor::from_vec(scaled, &[b, tz, dz])?)?;
    let inv = g.constant("clean_inv_sigma", Tensor::from_vec(inv, &[b, tz, 1])?)?;
    let c = g.mul(clean, inv)?;
    g.sub(scaled, c)
}

/// Latent patch geometry of a configuration's canvas.
pub fn geometry(cfg: &Config) -> PatchGeometry {
    let v = &cfg.video;
    PatchGeometry {
        channels: v.latent_channels,
        height: v.views * v.view_height / v.stride[1],
        width: v.view_width / v.stride[2],
        patch: [v.patch[1], v.patch[2]],
    }
}

/// Per-token timesteps `[T]` of a layout: `sigma_of(stream, block)`·1000.
pub fn layout_timesteps(layout: &SequenceLayout, sigma_of: impl Fn(Stream, u32) -> f32) -> Vec<f32> {
    let mut t = Vec::with_capacity(layout.len());
    for (n, s) in layout.segments().iter().enumerate() {
        let len = layout.offsets()[n + 1] - layout.offsets()[n];
        t.extend(std::iter::repeat_n(1000.0 * sigma_of(s.stream, s.block), len));
    }
    t
}

/// The Slow branch as a [`WorldModel`] plugin (inference on the CPU).
#[derive(Debug)]
pub struct SlowWorldModel {
    name: String,
    dit: SlowDit,
    cpu: Cpu,
}

impl SlowWorldModel {
    /// Wrap a network; `threads` CPU threads for its GEMMs.
    pub fn new(name: &str, dit: SlowDit, threads: usize) -> Self {
        Self { name: name.to_string(), dit, cpu: Cpu::new(threads) }
    }

    /// The network.
    pub fn dit(&self) -> &SlowDit {
        &self.dit
    }

    fn err(&self, e: crate::engine::EngineError) -> ModelError {
        backend_err(&self.name, e)
    }
}

impl WorldModel for SlowWorldModel {
    fn name(&self) -> &str {
        &self.name
    }

    fn guidance_layers(&self) -> usize {
        self.dit.cfg.guidance_layers
    }

    fn horizon(&self) -> usize {
        self.dit.cfg.action.horizon / self.dit.cfg.video.chunks
    }

    fn rollout(&self, req: &SlowRequest<'_>, scheduler: &dyn Scheduler) -> std::result::Result<SlowOutput, ModelError> {
        let mut outs = self.cpu.scope(|| self.rollout_on_device(std::slice::from_ref(req), scheduler))?;
        outs.pop().ok_or_else(|| ModelError::Invalid {
            model: self.name.clone(),
            message: "the rollout returned no output".into(),
        })
    }

    /// Requests that can share a batch (see [`SlowWorldModel::rollout_group`]) are rolled out
    /// together; a group that fails is rolled out one by one (so each request gets its own
    /// error).
    fn rollout_batch(
        &self,
        reqs: &[SlowRequest<'_>],
        scheduler: &dyn Scheduler,
    ) -> Vec<std::result::Result<SlowOutput, ModelError>> {
        let keys = reqs
            .iter()
            .map(|r| {
                Ok((r.context.shape().to_vec(), r.view_mask, r.state.map(|s| s.mask), r.steps, r.text.shape().to_vec()))
            })
            .collect();
        super::answer_in_groups(
            keys,
            |members| {
                let group: Vec<SlowRequest<'_>> = members.iter().map(|&i| reqs[i].clone()).collect();
                self.rollout_group(&group, scheduler)
            },
            |i| self.rollout(&reqs[i], scheduler),
        )
    }
}

impl SlowWorldModel {
    /// Rollouts of several requests as one batch: the same outputs as one
    /// [`WorldModel::rollout`] per request (up to float summation order, tested), with every
    /// network pass run once over the batch. The requests share the context shape, the view
    /// mask, the state's presence and slot mask, the text shape and the step count; their
    /// contexts, states, texts and seeds may differ (requests that do not are refused:
    /// [`WorldModel::rollout_batch`] groups mixed requests first).
    pub fn rollout_group(
        &self,
        reqs: &[SlowRequest<'_>],
        scheduler: &dyn Scheduler,
    ) -> std::result::Result<Vec<SlowOutput>, ModelError> {
        self.cpu.scope(|| self.rollout_on_device(reqs, scheduler))
    }

    /// [`Self::rollout_group`] inside the device's [`Cpu::scope`].
    fn rollout_on_device(
        &self,
        reqs: &[SlowRequest<'_>],
        scheduler: &dyn Scheduler,
    ) -> std::result::Result<Vec<SlowOutput>, ModelError> {
        let Some(first) = reqs.first() else { return Ok(Vec::new()) };
        let cfg = &self.dit.cfg;
        let geo = self.dit.geometry();
        let invalid_err = |m: String| ModelError::Invalid { model: self.name.clone(), message: m };
        let mut texts = Vec::with_capacity(reqs.len());
        for (i, req) in reqs.iter().enumerate() {
            self.check_request(req, &geo)?;
            let same_state = match (req.state, first.state) {
                (Some(a), Some(b)) => a.mask == b.mask,
                (None, None) => true,
                _ => false,
            };
            if req.context.shape() != first.context.shape()
                || req.view_mask != first.view_mask
                || req.steps != first.steps
                || !same_state
            {
                return Err(invalid_err(format!(
                    "batched request {i} differs from request 0 in context shape, view mask, state slots or steps"
                )));
            }
            let text = check_text(&self.name, req.text, cfg.slow.text_dim, cfg.text_len)?;
            if texts.first().is_some_and(|t: &Tensor| t.shape() != text.shape()) {
                return Err(invalid_err(format!("batched request {i}: text of another length")));
            }
            texts.push(text);
        }
        let text = Tensor::concat(&texts.iter().collect::<Vec<_>>(), 0).map_err(|e| self.err(e))?;
        let view_valid: Vec<bool> = (0..cfg.video.views).map(|v| first.view_mask.get(v)).collect();
        let layout = self
            .dit
            .rollout_layout(first.context.shape()[1], first.state.is_some(), &view_valid)
            .map_err(|e| invalid_err(e.to_string()))?;
        let mut roll = Rollout::new(&self.dit, &self.cpu, &layout, reqs, text).map_err(|e| self.err(e))?;
        let mut x = roll.initial_noise(reqs);
        let result =
            sample(scheduler, first.steps, &mut x, |xs, sigma| roll.step(xs, sigma).map_err(|e| e.to_string()));
        result.map_err(|e| ModelError::Backend { model: self.name.clone(), message: e.to_string() })?;
        roll.finish(&self.name, &x, reqs)
    }

    /// The checks of one request: context shape, finite inputs.
    fn check_request(&self, req: &SlowRequest<'_>, geo: &PatchGeometry) -> std::result::Result<(), ModelError> {
        let cs = req.context.shape();
        if cs.len() != 4 || cs[0] != geo.channels || cs[2] != geo.height || cs[3] != geo.width {
            return Err(ModelError::Shape {
                model: self.name.clone(),
                input: "context".into(),
                got: cs.to_vec(),
                expected: format!("[{}, Tc, {}, {}]", geo.channels, geo.height, geo.width),
            });
        }
        let non_finite = |t: &str| ModelError::NonFinite { model: self.name.clone(), tensor: t.into() };
        if !req.context.all_finite() {
            return Err(non_finite("context"));
        }
        if let Some(s) = req.state {
            if s.check_finite().is_err() {
                return Err(non_finite("state"));
            }
        }
        Ok(())
    }
}

/// One cached rollout of a batch of `B` requests: the static pass once, then dynamic passes
/// per step. The sampled state is `B` per-request vectors back to back, each its target video
/// tokens then its actions.
struct Rollout<'a> {
    dit: &'a SlowDit,
    cpu: &'a Cpu,
    layout: &'a SequenceLayout,
    geo: PatchGeometry,
    text: Tensor,
    dynamic: crate::sequence::SubLayout,
    /// Mask of the dynamic rows over `[dynamic ; static]` keys.
    mask: crate::engine::AttnMask,
    rope: Rope3d,
    cache: cache::StaticKv,
    /// Static video K/V per exported layer (`[B, Tcv, D]`).
    static_video: Vec<(Tensor, Tensor)>,
    mask_bits: zima_core::slots::Mask,
    b: usize,
    tz: usize,
    na: usize,
    /// Per step, per exported layer, `(K, V)` `[B, Tv, D]`.
    steps_kv: Vec<Vec<(Tensor, Tensor)>>,
}

impl<'a> Rollout<'a> {
    fn new(
        dit: &'a SlowDit,
        cpu: &'a Cpu,
        layout: &'a SequenceLayout,
        reqs: &[SlowRequest<'_>],
        text: Tensor,
    ) -> Result<Self> {
        let cfg = &dit.cfg;
        let geo = dit.geometry();
        let b = reqs.len();
        let (st, dy) = layout.split_static().map_err(|e| invalid("SlowWorldModel", e.to_string()))?;
        let pos = tokens::positions(layout, 0.0)?;
        let t = layout.len();
        let dense = layout.group_mask().map_err(|e| invalid("SlowWorldModel", e.to_string()))?.mask.to_dense(t, t);
        let (dh, theta) = (cfg.slow.head_dim(), cfg.slow.rope_theta);
        // static pass: clean context (+ state), every layer's K/V kept
        let tcv = st.layout.stream_len(Stream::Context);
        let mut ctx_tokens = Vec::new();
        let mut state_tokens = Vec::new();
        for req in reqs {
            let tc = req.context.shape()[1];
            geo.patchify(req.context.data(), tc, 0..tc, &mut ctx_tokens)?;
            if let Some(s) = req.state {
                tokens::vector_token(&s.values, s.mask, &mut state_tokens);
            }
        }
        let mask_bits = reqs[0].state.map(|s| s.mask).unwrap_or(zima_core::slots::Mask::EMPTY);
        let state = match reqs[0].state {
            Some(_) => Some(Tensor::from_vec(state_tokens, &[b, 1, 2 * A])?),
            None => None,
        };
        let srope = Rope3d::new(&cache::pick(&pos, &st.rows), dh, theta)?;
        let smask = cache::sub_mask(&dense, t, &st.rows, &st.rows)?;
        let ts = vec![0.0; b * st.rows.len()];
        let mut g = Graph::no_grad(cpu);
        let inp = SlowInputs {
            layout: &st.layout,
            video: Tensor::from_vec(ctx_tokens, &[b, tcv, geo.token_dim()])?,
            state,
            action: None,
            timesteps: &ts,
            text: text.clone(),
        };
        let export = Export { layers: cfg.slow.layers, runs: vec![(0, st.rows.len())] };
        let (pass, _) = dit.pass(&mut g, &inp, &srope, &smask, &[], &export)?;
        let video_runs = tokens::runs(&st.layout, Stream::is_video);
        let mut layers = Vec::with_capacity(cfg.slow.layers);
        let mut k_pre = Vec::with_capacity(cfg.slow.layers);
        let mut static_video = Vec::new();
        for (l, (k, v)) in pass.kv.iter().enumerate() {
            let (k, v) = (g.value(*k)?.clone(), g.value(*v)?.clone());
            if l < cfg.guidance_layers {
                let pick_rows = |x: &Tensor| -> Result<Tensor> {
                    let parts = video_runs.iter().map(|&(s0, n)| x.narrow(1, s0, n)).collect::<Result<Vec<_>>>()?;
                    Tensor::concat(&parts.iter().collect::<Vec<_>>(), 1)
                };
                static_video.push((pick_rows(&k)?, pick_rows(&v)?));
            }
            layers.push((cache::rotate(&k, cfg.slow.heads, &srope)?, v));
            k_pre.push(k);
        }
        let mut cols = dy.rows.clone();
        cols.extend_from_slice(&st.rows);
        let mask = cache::sub_mask(&dense, t, &dy.rows, &cols)?;
        let rope = Rope3d::new(&cache::pick(&pos, &dy.rows), dh, theta)?;
        Ok(Self {
            dit,
            cpu,
            layout,
            geo,
            text,
            b,
            tz: dy.layout.stream_len(Stream::Target),
            na: dy.layout.stream_len(Stream::Action),
            dynamic: dy,
            mask,
            rope,
            cache: cache::StaticKv { layers, k_pre },
            static_video,
            mask_bits,
            steps_kv: Vec::new(),
        })
    }

    /// Values of one request's part of the sampled state.
    fn per_request(&self) -> usize {
        self.tz * self.geo.token_dim() + self.na * A
    }

    /// Each request's initial noise, from its own seed.
    fn initial_noise(&self, reqs: &[SlowRequest<'_>]) -> Vec<f32> {
        let n = self.per_request();
        let mut x = Vec::with_capacity(reqs.len() * n);
        for req in reqs {
            let mut rng = Rng::new(req.seed);
            x.extend((0..n).map(|_| rng.normal() as f32));
        }
        x
    }

    fn step(&mut self, xs: &[f32], sigma: f32) -> Result<Vec<f32>> {
        let cfg = &self.dit.cfg;
        let (b, n) = (self.b, self.per_request());
        let zdim = self.tz * self.geo.token_dim();
        let mut video = Vec::with_capacity(b * zdim);
        let mut a = Vec::with_capacity(b * self.na * 2 * A);
        for x in xs.chunks_exact(n) {
            video.extend_from_slice(&x[..zdim]);
            for k in 0..self.na {
                tokens::vector_token(&x[zdim + k * A..zdim + (k + 1) * A], self.mask_bits, &mut a);
            }
        }
        let video = Tensor::from_vec(video, &[b, self.tz, self.geo.token_dim()])?;
        let action = if self.na > 0 { Some(Tensor::from_vec(a, &[b, self.na, 2 * A])?) } else { None };
        let ts = vec![1000.0 * sigma; b * self.dynamic.rows.len()];
        let mut g = Graph::no_grad(self.cpu);
        let extra = self
            .cache
            .layers
            .iter()
            .map(|(k, v)| Ok(Some((g.cached("cache_k", k.clone())?, g.cached("cache_v", v.clone())?))))
            .collect::<Result<Vec<_>>>()?;
        let inp = SlowInputs {
            layout: &self.dynamic.layout,
            video,
            state: None,
            action,
            timesteps: &ts,
            text: self.text.clone(),
        };
        let export = Export { layers: cfg.guidance_layers, runs: tokens::runs(&self.dynamic.layout, Stream::is_video) };
        let (pass, _) = self.dit.pass(&mut g, &inp, &self.rope, &self.mask, &extra, &export)?;
        let mut layers = Vec::with_capacity(cfg.guidance_layers);
        for ((k, v), (sk, sv)) in pass.kv.iter().zip(&self.static_video) {
            layers.push((Tensor::concat(&[sk, g.value(*k)?], 1)?, Tensor::concat(&[sv, g.value(*v)?], 1)?));
        }
        self.steps_kv.push(layers);
        let vid = match pass.video {
            Some(v) => g.value(v)?.to_vec(),
            None => return Err(invalid("SlowWorldModel", "the rollout has no target tokens")),
        };
        let act = match pass.action {
            Some(a) => g.value(a)?.to_vec(),
            None => Vec::new(),
        };
        let per_act = self.na * A;
        if vid.len() != b * zdim || act.len() != b * per_act {
            return Err(invalid("SlowWorldModel", "the pass returned velocities of another size"));
        }
        let mut vel = Vec::with_capacity(b * n);
        for s in 0..b {
            vel.extend_from_slice(&vid[s * zdim..(s + 1) * zdim]);
            vel.extend_from_slice(&act[s * per_act..(s + 1) * per_act]);
        }
        Ok(vel)
    }

    fn finish(
        self,
        name: &str,
        x: &[f32],
        reqs: &[SlowRequest<'_>],
    ) -> std::result::Result<Vec<SlowOutput>, ModelError> {
        let cfg = &self.dit.cfg;
        let invalid_err = |m: String| ModelError::Invalid { model: name.into(), message: m };
        let zdim = self.tz * self.geo.token_dim();
        let fpb = cfg.video.latent_frames_per_chunk();
        let layout = self.layout;
        let pos = tokens::positions(layout, 0.0).map_err(|e| backend_err(name, e))?;
        // exported order: static video tokens, then dynamic video tokens
        let (st, dy) = layout.split_static().map_err(|e| invalid_err(e.to_string()))?;
        let mut rows = Vec::new();
        for part in [&st, &dy] {
            for (s0, n) in tokens::runs(&part.layout, Stream::is_video) {
                rows.extend(part.rows[s0..s0 + n].iter().copied());
            }
        }
        let valid = cache::pick(&layout.query_valid(), &rows);
        // time relative to the last observed frame, which is where the Fast branch puts its
        // (newest) observation: the same physical frame then has the same RoPE time in both
        let last_observed = (reqs[0].context.shape()[1] - 1) as f32;
        let positions: Vec<[f32; 3]> =
            cache::pick(&pos, &rows).into_iter().map(|[t, r, c]| [t - last_observed, r, c]).collect();
        // per step and layer, the batch's K/V as host rows, split per request below
        let host = |t: &Tensor| -> std::result::Result<(Vec<usize>, Vec<f32>), ModelError> {
            let s = t.shape().to_vec();
            if s.len() != 3 || s[0] != self.b {
                return Err(invalid_err(format!("guidance K/V {s:?}, expected [{}, Tv, D]", self.b)));
            }
            Ok((s, t.to_vec()))
        };
        let mut steps_host = Vec::with_capacity(self.steps_kv.len());
        for layers in &self.steps_kv {
            let mut out = Vec::with_capacity(layers.len());
            for (k, v) in layers {
                out.push((host(k)?, host(v)?));
            }
            steps_host.push(out);
        }
        let n = self.per_request();
        let mut outs = Vec::with_capacity(reqs.len());
        for (i, (req, xi)) in reqs.iter().zip(x.chunks_exact(n)).enumerate() {
            let video = self.geo.unpatchify(&xi[..zdim], fpb).map_err(|e| backend_err(name, e))?;
            let video = Array::new(vec![self.geo.channels, fpb, self.geo.height, self.geo.width], video)
                .map_err(|e| invalid_err(e.to_string()))?;
            if !video.all_finite() {
                return Err(ModelError::NonFinite { model: name.into(), tensor: "video".into() });
            }
            let actions = if self.na > 0 {
                let mut chunk = ActionChunk::from_flat(xi[zdim..].to_vec(), self.mask_bits)
                    .map_err(|e| invalid_err(e.to_string()))?;
                chunk.zero_masked();
                if chunk.check_finite().is_err() {
                    return Err(ModelError::NonFinite { model: name.into(), tensor: "actions".into() });
                }
                Some(chunk)
            } else {
                None
            };
            let one = |(s, d): &(Vec<usize>, Vec<f32>)| {
                let m = s[1] * s[2];
                Array::new(vec![s[1], s[2]], d[i * m..(i + 1) * m].to_vec()).map_err(|e| invalid_err(e.to_string()))
            };
            let mut steps = Vec::with_capacity(steps_host.len());
            for layers in &steps_host {
                let mut kvs = Vec::with_capacity(layers.len());
                for (k, v) in layers {
                    kvs.push(LayerKv { k: one(k)?, v: one(v)? });
                }
                steps.push(kvs);
            }
            outs.push(SlowOutput {
                video,
                actions,
                guidance: Arc::new(Guidance {
                    model: name.into(),
                    steps,
                    positions: positions.clone(),
                    valid: valid.clone(),
                    observed_at: req.observed_at,
                    sequence: 0,
                }),
            });
        }
        Ok(outs)
    }
}
