//! The Fast branch: a narrow action DiT that reads the Slow video K/V cache (SPEC §4).
//!
//! Legend: `B` batch, `To` observation tokens, `H` horizon, `Tg` guidance (Slow video) tokens,
//! `Ds`/`Df` Slow/Fast widths, `Dh_s`/`Dh_f` head widths, `Nh` heads (shared), `A = 100`.
//!
//! * Sequence ([`SequenceLayout::fast`]): observation tokens `c`, one state token `s`, the `H`
//!   action tokens `a`. Action queries see `c`, `s`, every valid action (non-causal) and the
//!   guidance keys; `c` and `s` queries see only their own stream.
//! * **Width reconciliation**: in block `l` the Slow layer-`l` cache `(K_s, V_s) [Tg, Ds]`
//!   (keys after Slow's `norm_k`, before RoPE) is mapped per head into Fast's head space by the
//!   learned adapters `blocks.{l}.guidance.{k,v}.weight [Nh, Dh_f, Dh_s]`
//!   (`k_f[h] = W_k[h]·k_s[h]`), keys are then rotated with the Slow tokens' positions at Fast's
//!   head width, and appended to the block's own keys/values: one joint softmax over
//!   `[Fast tokens ; Slow tokens]`. The cache is a constant: no gradient reaches the Slow model.
//! * **Initialisation from Slow** ([`FastDit::from_slow`]): every parameter of the first `N`
//!   Slow blocks and of the shared embeddings is resampled to Fast's width by
//!   [`super::interp`]; the adapters start as the same per-head resampling operator.
//! * **RTC** (SPEC §4): the first `p` action tokens may be given clean (a committed prefix, σ = 0
//!   on those tokens); the RTC offset δ shortens the valid part of the chunk
//!   ([`FastDit::layout`] with `action_valid = H − δ`), the rest is padding nobody attends to.

use zima_core::array::Array;
use zima_core::model::{ActionHead, FastRequest, Guidance, ModelError};
use zima_core::scheduler::{sample, Scheduler};
use zima_core::vectors::ActionChunk;

use crate::config::Config;
use crate::engine::blocks::ForwardOps;
use crate::engine::error::{invalid, shape_err};
use crate::engine::{Cpu, Graph, ParamId, ParamStore, Result, Rng, Rope3d, Tensor, Var};
use crate::sequence::{FastSpec, SequenceLayout, Stream};

use super::slow::{geometry, layout_timesteps, SlowDit};
use super::tokens::{self, PatchGeometry, A};
use super::tower::{DitTower, TowerInputs, TowerOutput};
use super::{backend_err, check_text, interp};

/// The trainable Fast DiT.
#[derive(Clone, Debug)]
pub struct FastDit {
    cfg: Config,
    store: ParamStore,
    tower: DitTower,
    adapters: Vec<(ParamId, ParamId)>,
}

/// Inputs of one Fast pass.
#[derive(Clone, Debug)]
pub struct FastInputs<'a> {
    /// Token order ([`FastDit::layout`]).
    pub layout: &'a SequenceLayout,
    /// `[B, To, Cz·P]` observation latent tokens (clean).
    pub obs: Tensor,
    /// `[B, 1, 2A]` state token.
    pub state: Tensor,
    /// `[B, H, 2A]` action tokens: clean prefix, noised suffix, padding.
    pub action: Tensor,
    /// `[B·T]` timesteps (σ·1000; 0 on obs, state and the prefix).
    pub timesteps: &'a [f32],
    /// `[B, L, Ct]` text features.
    pub text: Tensor,
}

/// The Slow cache as the Fast pass consumes it.
#[derive(Clone, Debug)]
pub struct FastGuidance {
    /// Per Fast block: `(K, V)` `[B, Tg, Ds]`.
    pub layers: Vec<(Tensor, Tensor)>,
    /// `[Tg]` RoPE positions of the Slow tokens.
    pub positions: Vec<[f32; 3]>,
    /// `[Tg]` validity (padded views false).
    pub valid: Vec<bool>,
}

impl FastGuidance {
    /// The cache of one Slow step of a [`Guidance`] (batch 1).
    pub fn from_guidance(g: &Guidance, step: usize) -> Result<Self> {
        let layers = g
            .for_step(step)
            .ok_or_else(|| invalid("FastGuidance", "the guidance has no steps"))?;
        let tg = g.positions.len();
        let mut out = Vec::with_capacity(layers.len());
        for (l, kv) in layers.iter().enumerate() {
            let s = kv.k.shape();
            if s.len() != 2 || s[0] != tg || kv.v.shape() != s {
                return Err(shape_err(
                    "FastGuidance",
                    &format!("layer {l} K/V"),
                    format!("[{tg}, Ds] (one row per guidance position)"),
                    s,
                ));
            }
            let t = |a: &Array| Tensor::from_vec(a.data().to_vec(), &[1, s[0], s[1]]);
            out.push((t(&kv.k)?, t(&kv.v)?));
        }
        let valid = if g.valid.is_empty() {
            vec![true; tg]
        } else if g.valid.len() == tg {
            g.valid.clone()
        } else {
            return Err(shape_err("FastGuidance", "valid", format!("[{tg}]"), &[g.valid.len()]));
        };
        Ok(Self {
            layers: out,
            positions: g.positions.clone(),
            valid,
        })
    }
}

fn plain_axes(name: &str) -> &'static [usize] {
    if name.ends_with("ffn.0.weight") || name.ends_with("ffn.0.bias") {
        &[0]
    } else if name.ends_with("ffn.2.weight") {
        &[1]
    } else {
        &[]
    }
}

impl FastDit {
    /// A randomly initialised Fast DiT.
    pub fn new(cfg: &Config, seed: u64) -> Result<Self> {
        cfg.validate().map_err(|e| invalid("FastDit::new", e.to_string()))?;
        let mut rng = Rng::new(seed);
        let mut store = ParamStore::new();
        let v = &cfg.video;
        let tower = DitTower::init(&mut store, &cfg.fast, v.latent_channels, v.patch, &mut rng)?;
        let (h, dhf, dhs) = (cfg.fast.heads, cfg.fast.head_dim(), cfg.slow.head_dim());
        let mut adapters = Vec::with_capacity(cfg.fast.layers);
        for l in 0..cfg.fast.layers {
            let mut one = |n: &str| {
                store.add(
                    &format!("blocks.{l}.guidance.{n}.weight"),
                    Tensor::randn(&[h, dhf, dhs], 1.0 / (dhs as f32).sqrt(), &mut rng),
                )
            };
            let k = one("k")?;
            let v = one("v")?;
            adapters.push((k, v));
        }
        Ok(Self {
            cfg: cfg.clone(),
            store,
            tower,
            adapters,
        })
    }

    /// A Fast DiT initialised from the first `N` blocks of `slow` (see the module docs).
    pub fn from_slow(slow: &SlowDit) -> Result<Self> {
        let cfg = slow.config().clone();
        let mut fast = Self::new(&cfg, 0)?;
        let (dhs, dhf) = (cfg.slow.head_dim(), cfg.fast.head_dim());
        let per_head = interp::matrix(dhf, dhs, 1)?;
        let ids: Vec<ParamId> = fast.store.ids().collect();
        for id in ids {
            let name = fast.store.name(id)?.to_string();
            let shape = fast.store.value(id)?.shape().to_vec();
            let value = if name.contains(".guidance.") {
                let mut v = Vec::with_capacity(shape.iter().product());
                for _ in 0..cfg.fast.heads {
                    v.extend_from_slice(&per_head);
                }
                Tensor::from_vec(v, &shape)?
            } else {
                let sid = slow.store().id(&name)?;
                interp::resample(slow.store().value(sid)?, &shape, dhs, dhf, plain_axes(&name), &name)?
            };
            fast.store.set_value(id, value)?;
        }
        Ok(fast)
    }

    /// The configuration.
    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// The parameters.
    pub fn store(&self) -> &ParamStore {
        &self.store
    }

    /// The parameters, mutably.
    pub fn store_mut(&mut self) -> &mut ParamStore {
        &mut self.store
    }

    /// Latent patch geometry.
    pub fn geometry(&self) -> PatchGeometry {
        geometry(&self.cfg)
    }

    /// The Fast layout: one observation frame, `action_valid` leading valid actions of `H`.
    pub fn layout(&self, action_valid: usize, view_valid: &[bool]) -> Result<SequenceLayout> {
        let mut spec = FastSpec::new(self.cfg.video.grid(), self.cfg.action.horizon);
        spec.action_valid = action_valid;
        spec.view_valid = view_valid.to_vec();
        SequenceLayout::fast(&spec).map_err(|e| invalid("FastDit::layout", e.to_string()))
    }

    /// Latent frames spanned by a chunk (`K·fpb`), for action positions.
    fn action_span(&self) -> f32 {
        (self.cfg.video.chunks * self.cfg.video.latent_frames_per_chunk()) as f32
    }

    /// One pass: `[B, H, A]` action velocities.
    pub fn forward<O: ForwardOps + ?Sized>(
        &self,
        g: &mut O,
        inp: &FastInputs<'_>,
        guidance: Option<&FastGuidance>,
    ) -> Result<Var> {
        let out = self.hidden(g, inp, guidance)?;
        self.tower.action_velocity(g, &self.store, inp.layout, &out)
    }

    /// The tower pass alone (hidden states of every Fast token; used by the mask tests).
    pub fn hidden<O: ForwardOps + ?Sized>(
        &self,
        g: &mut O,
        inp: &FastInputs<'_>,
        guidance: Option<&FastGuidance>,
    ) -> Result<TowerOutput> {
        let layout = inp.layout;
        let c = &self.cfg;
        let pos = tokens::positions(layout, self.action_span())?;
        let dh = c.fast.head_dim();
        let rope = Rope3d::new(&pos, dh, c.fast.rope_theta)?;
        let mut extra = Vec::new();
        let mask = match guidance {
            Some(gd) => {
                if gd.layers.len() != c.fast.layers {
                    return Err(invalid(
                        "FastDit",
                        format!(
                            "guidance has {} layers, the Fast DiT {} blocks",
                            gd.layers.len(),
                            c.fast.layers
                        ),
                    ));
                }
                let tg = gd.positions.len();
                let grope = Rope3d::new(&gd.positions, dh, c.fast.rope_theta)?;
                let (nh, dhs) = (c.fast.heads, c.slow.head_dim());
                for (l, (k, v)) in gd.layers.iter().enumerate() {
                    let b = k.shape().first().copied().unwrap_or(0);
                    let want = [b, tg, c.slow.dim];
                    if k.shape() != want || v.shape() != want {
                        return Err(shape_err("FastDit", "guidance K/V", format!("{want:?}"), k.shape()));
                    }
                    let (wk, wv) = self.adapters[l];
                    // per head: [B, Tg, Dh_s] · W[h]ᵀ → [B, Tg, Dh_f], heads concatenated
                    let adapt = |g: &mut O, t: &Tensor, w: ParamId, name: &str| -> Result<Var> {
                        let x = g.constant(name, t.clone())?;
                        let w = g.param(&self.store, w)?;
                        let mut heads = Vec::with_capacity(nh);
                        for hh in 0..nh {
                            let xh = g.narrow(x, -1, hh * dhs, dhs)?;
                            let wh = g.narrow(w, 0, hh, 1)?;
                            let wh = g.reshape(wh, &[dh, dhs])?;
                            heads.push(g.linear(xh, wh, None)?);
                        }
                        g.concat(&heads, -1)
                    };
                    let ka = adapt(g, k, wk, "guidance_k")?;
                    let ka = g.rope(ka, nh, &grope)?;
                    let va = adapt(g, v, wv, "guidance_v")?;
                    extra.push(Some((ka, va)));
                }
                layout
                    .fast_mask_with_guidance(&gd.valid)
                    .map_err(|e| invalid("FastDit", e.to_string()))?
                    .mask
            }
            None => {
                layout
                    .group_mask()
                    .map_err(|e| invalid("FastDit", e.to_string()))?
                    .mask
            }
        };
        let ti = TowerInputs {
            layout,
            video: Some(inp.obs.clone()),
            state: Some(inp.state.clone()),
            action: Some(inp.action.clone()),
            timesteps: inp.timesteps,
            text: inp.text.clone(),
            rope: &rope,
            self_mask: &mask,
        };
        self.tower.forward(g, &self.store, &ti, &extra, 0)
    }
}

/// The Fast branch as an [`ActionHead`] plugin.
#[derive(Debug)]
pub struct FastActionHead {
    name: String,
    dit: FastDit,
    cpu: Cpu,
}

impl FastActionHead {
    /// Wrap a network; `threads` CPU threads.
    pub fn new(name: &str, dit: FastDit, threads: usize) -> Self {
        Self {
            name: name.to_string(),
            dit,
            cpu: Cpu::new(threads),
        }
    }

    /// The network.
    pub fn dit(&self) -> &FastDit {
        &self.dit
    }
}

/// Observation tokens, state token and action mask of a request (shared by the heads).
pub(crate) struct HeadRequest {
    pub obs: Vec<f32>,
    pub obs_tokens: usize,
    pub state: Vec<f32>,
    pub text: Tensor,
    pub mask: zima_core::slots::Mask,
    pub prefix: Vec<f32>,
}

pub(crate) fn head_request(
    name: &str,
    req: &FastRequest<'_>,
    geo: &PatchGeometry,
    text_dim: usize,
    horizon: usize,
) -> std::result::Result<HeadRequest, ModelError> {
    let os = req.observation.shape();
    if os.len() != 4 || os[0] != geo.channels || os[2] != geo.height || os[3] != geo.width || os[1] == 0 {
        return Err(ModelError::Shape {
            model: name.into(),
            input: "observation".into(),
            got: os.to_vec(),
            expected: format!("[{}, T ≥ 1, {}, {}]", geo.channels, geo.height, geo.width),
        });
    }
    let non_finite = |t: &str| ModelError::NonFinite {
        model: name.into(),
        tensor: t.into(),
    };
    if !req.observation.all_finite() {
        return Err(non_finite("observation"));
    }
    if req.state.check_finite().is_err() {
        return Err(non_finite("state"));
    }
    if req.prefix.len() > horizon {
        return Err(ModelError::Invalid {
            model: name.into(),
            message: format!("prefix of {} steps exceeds the horizon {horizon}", req.prefix.len()),
        });
    }
    let mut prefix = Vec::with_capacity(req.prefix.len() * A);
    for (i, p) in req.prefix.iter().enumerate() {
        if p.check_finite().is_err() {
            return Err(non_finite(&format!("prefix[{i}]")));
        }
        prefix.extend_from_slice(&p.values);
    }
    // the latest observation frame
    let t = os[1];
    let mut obs = Vec::new();
    geo.patchify(req.observation.data(), t, t - 1..t, &mut obs)
        .map_err(|e| backend_err(name, e))?;
    let mut state = Vec::with_capacity(2 * A);
    tokens::vector_token(&req.state.values, req.state.mask, &mut state);
    Ok(HeadRequest {
        obs,
        obs_tokens: geo.tokens_per_frame(),
        state,
        text: check_text(name, req.text, text_dim)?,
        mask: req.state.mask,
        prefix,
    })
}

/// Integrate the suffix of a chunk with `scheduler`; `velocity(step, sample_of_full_chunk, σ)`
/// returns the `[H, A]` velocity. The prefix is held fixed. Returns the finished chunk.
pub(crate) fn sample_chunk(
    name: &str,
    scheduler: &dyn Scheduler,
    steps: usize,
    seed: u64,
    horizon: usize,
    hr: &HeadRequest,
    mut velocity: impl FnMut(usize, &[f32], f32) -> Result<Vec<f32>>,
) -> std::result::Result<ActionChunk, ModelError> {
    let p = hr.prefix.len() / A;
    let mut rng = Rng::new(seed);
    let mut x: Vec<f32> = (0..(horizon - p) * A).map(|_| rng.normal() as f32).collect();
    let mut step = 0usize;
    let res = sample(scheduler, steps, &mut x, |xs, sigma| {
        let mut full = hr.prefix.clone();
        full.extend_from_slice(xs);
        let v = velocity(step, &full, sigma).map_err(|e| e.to_string())?;
        step += 1;
        Ok(v[p * A..].to_vec())
    });
    res.map_err(|e| ModelError::Backend {
        model: name.into(),
        message: e.to_string(),
    })?;
    let mut full = hr.prefix.clone();
    full.extend_from_slice(&x);
    let mut chunk = ActionChunk::from_flat(full, hr.mask).map_err(|e| ModelError::Invalid {
        model: name.into(),
        message: e.to_string(),
    })?;
    chunk.zero_masked();
    if chunk.check_finite().is_err() {
        return Err(ModelError::NonFinite {
            model: name.into(),
            tensor: "actions".into(),
        });
    }
    Ok(chunk)
}

/// Action tokens `[H, 2A]` of a full chunk under `mask`.
pub(crate) fn action_tokens(full: &[f32], mask: zima_core::slots::Mask) -> Vec<f32> {
    let mut a = Vec::with_capacity(full.len() * 2);
    for step in full.chunks(A) {
        tokens::vector_token(step, mask, &mut a);
    }
    a
}

impl ActionHead for FastActionHead {
    fn name(&self) -> &str {
        &self.name
    }

    fn horizon(&self) -> usize {
        self.dit.cfg.action.horizon
    }

    fn uses_guidance(&self) -> bool {
        true
    }

    fn predict(
        &self,
        req: &FastRequest<'_>,
        scheduler: &dyn Scheduler,
    ) -> std::result::Result<ActionChunk, ModelError> {
        let cfg = &self.dit.cfg;
        let h = cfg.action.horizon;
        let geo = self.dit.geometry();
        let hr = head_request(&self.name, req, &geo, cfg.fast.text_dim, h)?;
        let p = hr.prefix.len() / A;
        let view_valid: Vec<bool> = (0..cfg.video.views).map(|v| req.view_mask.get(v)).collect();
        let layout = self.dit.layout(h, &view_valid).map_err(|e| backend_err(&self.name, e))?;
        if let Some(gd) = req.guidance {
            if gd.layers() != cfg.guidance_layers {
                return Err(ModelError::Invalid {
                    model: self.name.clone(),
                    message: format!(
                        "guidance from '{}' has {} layers, expected {}",
                        gd.model,
                        gd.layers(),
                        cfg.guidance_layers
                    ),
                });
            }
        }
        let mut cached: Option<(usize, FastGuidance)> = None;
        sample_chunk(&self.name, scheduler, req.steps, req.seed, h, &hr, |step, full, sigma| {
            let guidance = match req.guidance {
                Some(gd) => {
                    let j = step.min(gd.steps.len().saturating_sub(1));
                    if cached.as_ref().map(|c| c.0) != Some(j) {
                        cached = Some((j, FastGuidance::from_guidance(gd, j)?));
                    }
                    cached.as_ref().map(|c| &c.1)
                }
                None => None,
            };
            let ts = layout_timesteps(&layout, |s, _| if s == Stream::Action { sigma } else { 0.0 });
            let mut ts = ts;
            let a0 = layout.offsets()[2];
            for t in ts.iter_mut().skip(a0).take(p) {
                *t = 0.0;
            }
            let mut g = Graph::no_grad(&self.cpu);
            let inp = FastInputs {
                layout: &layout,
                obs: tokens::batch1(hr.obs.clone(), hr.obs_tokens, geo.token_dim(), "obs")?,
                state: tokens::batch1(hr.state.clone(), 1, 2 * A, "state")?,
                action: tokens::batch1(action_tokens(full, hr.mask), h, 2 * A, "action")?,
                timesteps: &ts,
                text: hr.text.clone(),
            };
            let v = self.dit.forward(&mut g, &inp, guidance)?;
            Ok(g.value(v)?.to_vec())
        })
    }
}
