//! The Slow branch: a block-causal joint video + action flow-matching DiT (SPEC §3).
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

use std::sync::Arc;

use zima_core::array::Array;
use zima_core::model::{Guidance, LayerKv, ModelError, SlowOutput, SlowRequest, WorldModel};
use zima_core::scheduler::{sample, Scheduler};
use zima_core::vectors::ActionChunk;

use crate::config::Config;
use crate::engine::blocks::{ForwardOps, ModulatedHead};
use crate::engine::error::invalid;
use crate::engine::{Cpu, Graph, ParamStore, Result, Rng, Rope3d, Tensor, Var};
use crate::sequence::{Segment, SegmentKind, SequenceLayout, StateAttention, Stream};

use super::tokens::{self, PatchGeometry, A};
use super::tower::{gather, DitTower, TowerInputs};
use super::{backend_err, check_text};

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
    /// `[B, Tv, Cz·P]` predicted velocity of every video token (targets are the supervised ones).
    pub video: Var,
    /// `[B, Na, A]` predicted action velocity.
    pub action: Option<Var>,
    /// Per exported layer: `(K, V)` of the video tokens, `[B, Tv, D]`.
    pub kv: Vec<(Var, Var)>,
}

impl SlowDit {
    /// A randomly initialised Slow DiT (deterministic in `seed`).
    pub fn new(cfg: &Config, seed: u64) -> Result<Self> {
        cfg.validate().map_err(|e| invalid("SlowDit::new", e.to_string()))?;
        let mut rng = Rng::new(seed);
        let mut store = ParamStore::new();
        let v = &cfg.video;
        let tower = DitTower::init(&mut store, &cfg.slow, v.latent_channels, v.patch, &mut rng)?;
        let head = ModulatedHead::init(
            &mut store,
            "head",
            cfg.slow.dim,
            tower.token_dim,
            cfg.slow.eps,
            &mut rng,
        )?;
        Ok(Self {
            cfg: cfg.clone(),
            store,
            tower,
            head,
        })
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
        if context_frames == 0 || (context_frames - 1) % fpb != 0 {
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

    /// One pass; `export` leading layers return their video K/V.
    pub fn forward<O: ForwardOps + ?Sized>(
        &self,
        g: &mut O,
        inp: &SlowInputs<'_>,
        export: usize,
    ) -> Result<SlowPass> {
        let layout = inp.layout;
        let pos = tokens::positions(layout, 0.0)?;
        let rope = Rope3d::new(&pos, self.cfg.slow.head_dim(), self.cfg.slow.rope_theta)?;
        let mask = layout
            .group_mask()
            .map_err(|e| invalid("SlowDit", e.to_string()))?
            .mask;
        let ti = TowerInputs {
            layout,
            video: Some(inp.video.clone()),
            state: inp.state.clone(),
            action: inp.action.clone(),
            timesteps: inp.timesteps,
            text: inp.text.clone(),
            rope: &rope,
            self_mask: &mask,
        };
        let out = self.tower.forward(g, &self.store, &ti, &[], export)?;
        let runs = tokens::runs(layout, Stream::is_video);
        let h = gather(g, out.h, &runs)?;
        let e = gather(g, out.e, &runs)?;
        let video = self.head.forward(g, &self.store, h, e)?;
        let action = if layout.stream_len(Stream::Action) > 0 {
            Some(self.tower.action_velocity(g, &self.store, layout, &out)?)
        } else {
            None
        };
        Ok(SlowPass {
            video,
            action,
            kv: out.kv,
        })
    }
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
        Self {
            name: name.to_string(),
            dit,
            cpu: Cpu::new(threads),
        }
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

    fn rollout(
        &self,
        req: &SlowRequest<'_>,
        scheduler: &dyn Scheduler,
    ) -> std::result::Result<SlowOutput, ModelError> {
        let cfg = &self.dit.cfg;
        let geo = self.dit.geometry();
        let shape_error = |input: &str, got: &[usize], expected: String| ModelError::Shape {
            model: self.name.clone(),
            input: input.into(),
            got: got.to_vec(),
            expected,
        };
        let cs = req.context.shape();
        if cs.len() != 4 || cs[0] != geo.channels || cs[2] != geo.height || cs[3] != geo.width {
            return Err(shape_error(
                "context",
                cs,
                format!("[{}, Tc, {}, {}]", geo.channels, geo.height, geo.width),
            ));
        }
        if !req.context.all_finite() {
            return Err(ModelError::NonFinite {
                model: self.name.clone(),
                tensor: "context".into(),
            });
        }
        let text = check_text(&self.name, req.text, cfg.slow.text_dim)?;
        let tc = cs[1];
        let view_valid: Vec<bool> = (0..cfg.video.views).map(|v| req.view_mask.get(v)).collect();
        let layout = self
            .dit
            .rollout_layout(tc, req.state.is_some(), &view_valid)
            .map_err(|e| ModelError::Invalid {
                model: self.name.clone(),
                message: e.to_string(),
            })?;
        let mut ctx_tokens = Vec::new();
        geo.patchify(req.context.data(), tc, 0..tc, &mut ctx_tokens)
            .map_err(|e| self.err(e))?;
        let tz = layout.stream_len(Stream::Target);
        let na = layout.stream_len(Stream::Action);
        let zdim = tz * geo.token_dim();
        let mut rng = Rng::new(req.seed);
        let mut x: Vec<f32> = (0..zdim + na * A).map(|_| rng.normal() as f32).collect();
        let (state_tok, mask) = match req.state {
            Some(s) => {
                if s.check_finite().is_err() {
                    return Err(ModelError::NonFinite {
                        model: self.name.clone(),
                        tensor: "state".into(),
                    });
                }
                let mut v = Vec::with_capacity(2 * A);
                tokens::vector_token(&s.values, s.mask, &mut v);
                (Some(v), s.mask)
            }
            None => (None, zima_core::slots::Mask::EMPTY),
        };
        let export = cfg.guidance_layers;
        let tv = layout.stream_len(Stream::Context) + tz;
        let mut steps_kv: Vec<Vec<LayerKv>> = Vec::new();
        let result = sample(scheduler, req.steps, &mut x, |xs, sigma| {
            let mut run = || -> Result<Vec<f32>> {
                let mut video = ctx_tokens.clone();
                video.extend_from_slice(&xs[..zdim]);
                let video = tokens::batch1(video, tv, geo.token_dim(), "video")?;
                let (state, action) = match &state_tok {
                    Some(st) => {
                        let mut a = Vec::with_capacity(na * 2 * A);
                        for k in 0..na {
                            tokens::vector_token(&xs[zdim + k * A..zdim + (k + 1) * A], mask, &mut a);
                        }
                        (
                            Some(tokens::batch1(st.clone(), 1, 2 * A, "state")?),
                            Some(tokens::batch1(a, na, 2 * A, "action")?),
                        )
                    }
                    None => (None, None),
                };
                let ts = layout_timesteps(&layout, |s, _| match s {
                    Stream::Target | Stream::Action => sigma,
                    _ => 0.0,
                });
                let mut g = Graph::no_grad(&self.cpu);
                let pass = self.dit.forward(
                    &mut g,
                    &SlowInputs {
                        layout: &layout,
                        video,
                        state,
                        action,
                        timesteps: &ts,
                        text: text.clone(),
                    },
                    export,
                )?;
                let mut layers = Vec::with_capacity(export);
                for (k, v) in &pass.kv {
                    let d = g.value(*k)?.shape()[2];
                    let arr = |t: &Tensor| {
                        Array::new(vec![tv, d], t.to_vec())
                            .map_err(|e| invalid("SlowWorldModel", e.to_string()))
                    };
                    layers.push(LayerKv {
                        k: arr(g.value(*k)?)?,
                        v: arr(g.value(*v)?)?,
                    });
                }
                steps_kv.push(layers);
                let vid = g.value(pass.video)?.to_vec();
                let dz = geo.token_dim();
                let ctx_len = tv - tz;
                let mut vel = vid[ctx_len * dz..].to_vec();
                if let Some(a) = pass.action {
                    vel.extend(g.value(a)?.to_vec());
                }
                Ok(vel)
            };
            run().map_err(|e| e.to_string())
        });
        result.map_err(|e| ModelError::Backend {
            model: self.name.clone(),
            message: e.to_string(),
        })?;
        let fpb = cfg.video.latent_frames_per_chunk();
        let video = geo.unpatchify(&x[..zdim], fpb).map_err(|e| self.err(e))?;
        let video = Array::new(vec![geo.channels, fpb, geo.height, geo.width], video)
            .map_err(|e| ModelError::Invalid {
                model: self.name.clone(),
                message: e.to_string(),
            })?;
        let actions = if na > 0 {
            let mut chunk = ActionChunk::from_flat(x[zdim..].to_vec(), mask).map_err(|e| {
                ModelError::Invalid {
                    model: self.name.clone(),
                    message: e.to_string(),
                }
            })?;
            chunk.zero_masked();
            if chunk.check_finite().is_err() {
                return Err(ModelError::NonFinite {
                    model: self.name.clone(),
                    tensor: "actions".into(),
                });
            }
            Some(chunk)
        } else {
            None
        };
        if !video.all_finite() {
            return Err(ModelError::NonFinite {
                model: self.name.clone(),
                tensor: "video".into(),
            });
        }
        let pos = tokens::positions(&layout, 0.0).map_err(|e| self.err(e))?;
        let video_idx: Vec<usize> = tokens::runs(&layout, Stream::is_video)
            .into_iter()
            .flat_map(|(s, l)| s..s + l)
            .collect();
        let valid = layout.query_valid();
        Ok(SlowOutput {
            video,
            actions,
            guidance: Arc::new(Guidance {
                model: self.name.clone(),
                steps: steps_kv,
                positions: video_idx.iter().map(|&i| pos[i]).collect(),
                valid: video_idx.iter().map(|&i| valid[i]).collect(),
                observed_at: req.observed_at,
                sequence: 0,
            }),
        })
    }
}

