//! The Fast branch: a narrow action DiT that reads the Slow video K/V cache (docs/design.md §4).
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
//! * **RTC** (docs/design.md §4): the first `p` action tokens may be given clean (a committed prefix, σ = 0
//!   on those tokens); the RTC offset δ shortens the valid part of the chunk
//!   ([`FastDit::layout`] with `action_valid = H − δ`), the rest is padding nobody attends to.

use zima_core::array::Array;
use zima_core::model::{ActionHead, FastRequest, Guidance, ModelError};
use zima_core::scheduler::Scheduler;
use zima_core::vectors::ActionChunk;

use crate::config::Config;
use crate::engine::blocks::ForwardOps;
use crate::engine::error::{invalid, shape_err};
use crate::engine::{Cpu, Graph, ParamId, ParamStore, Result, Rng, Rope3d, Tensor, Var};
use crate::sequence::SequenceLayout;

use super::conv_stem::{ConvStem, ConvStemConfig};
use super::keypoints::{KeypointConfig, KeypointEncoder};
use super::slow::{geometry, SlowDit};
use super::tokens::{self, PatchGeometry, A};
use super::tower::{DitTower, Export, TowerInputs, TowerOutput};
use super::{backend_err, cache, check_text, interp};
use crate::engine::blocks::QueryRows;

/// The trainable Fast DiT.
#[derive(Clone, Debug)]
pub struct FastDit {
    cfg: Config,
    store: ParamStore,
    tower: DitTower,
    adapters: Vec<(ParamId, ParamId)>,
    keypoints: Option<KeypointEncoder>,
    conv: Option<ConvStem>,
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
        let layers = g.for_step(step).ok_or_else(|| invalid("FastGuidance", "the guidance has no steps"))?;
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
        Ok(Self { layers: out, positions: g.positions.clone(), valid })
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
        let mut fast = Self { cfg: cfg.clone(), store, tower, adapters, keypoints: None, conv: None };
        if let Some(k) = cfg.fast_keypoints {
            fast.cfg.fast_keypoints = None;
            fast.enable_keypoints(k, rng.next_u64())?;
        }
        if let Some(c) = cfg.fast_conv.clone() {
            fast.cfg.fast_conv = None;
            fast.enable_conv_stem(c, rng.next_u64())?;
        }
        Ok(fast)
    }

    /// Add the keypoint encoder ([`super::keypoints`]) with fresh weights from `seed`; the
    /// configuration records it, so checkpoints bring it back. An error if it has one.
    pub fn enable_keypoints(&mut self, k: KeypointConfig, seed: u64) -> Result<()> {
        if self.keypoints.is_some() {
            return Err(invalid("FastDit", "the keypoint encoder is already enabled"));
        }
        let mut rng = Rng::new(seed);
        let geo = self.geometry();
        let enc = KeypointEncoder::init(&mut self.store, k, &geo, self.cfg.video.views, self.cfg.fast.dim, &mut rng)?;
        self.keypoints = Some(enc);
        self.cfg.fast_keypoints = Some(k);
        Ok(())
    }

    /// Add the convolutional stem ([`super::conv_stem`]) with fresh weights from `seed`; the
    /// configuration records it, so checkpoints bring it back. An error if it has one.
    pub fn enable_conv_stem(&mut self, c: ConvStemConfig, seed: u64) -> Result<()> {
        if self.conv.is_some() {
            return Err(invalid("FastDit", "the conv stem is already enabled"));
        }
        let mut rng = Rng::new(seed);
        let geo = self.geometry();
        let stem = ConvStem::init(&mut self.store, c.clone(), &geo, self.cfg.video.views, self.cfg.fast.dim, &mut rng)?;
        self.conv = Some(stem);
        self.cfg.fast_conv = Some(c);
        Ok(())
    }

    /// The perception features of the obs tokens `[B, To, Cz·P]`: `[B, 1, D]` added to the
    /// state token (the keypoint encoder's and the conv stem's, summed; `None` without either)
    /// and `[B, To, D]` added to the obs tokens (the conv stem's per-token features, with
    /// `tokens`).
    fn obs_feature<O: ForwardOps + ?Sized>(&self, g: &mut O, obs: &Tensor) -> Result<(Option<Var>, Option<Var>)> {
        if self.keypoints.is_none() && self.conv.is_none() {
            return Ok((None, None));
        }
        let b = obs.shape().first().copied().unwrap_or(0);
        let tokens = obs.to_vec();
        let kp = match &self.keypoints {
            Some(enc) => Some(enc.forward(g, &self.store, &tokens, b)?),
            None => None,
        };
        let (cv, per_token) = match &self.conv {
            Some(stem) => {
                let out = stem.forward_all(g, &self.store, &tokens, b)?;
                (Some(out.feature), out.tokens)
            }
            None => (None, None),
        };
        let state = match (kp, cv) {
            (Some(k), Some(c)) => Some(g.add(k, c)?),
            (k, c) => k.or(c),
        };
        Ok((state, per_token))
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

    /// Whether the head reads the state token ([`crate::config::ActionConfig::state_input`]);
    /// set before training, saved with the checkpoint.
    pub fn set_state_input(&mut self, on: bool) {
        self.cfg.action.state_input = on;
    }

    /// Whether the sequence holds the observation's patch tokens
    /// ([`crate::config::ActionConfig::obs_tokens`]); set before training, saved with the
    /// checkpoint. Without them the conv stem's per-token features have nowhere to go.
    pub fn set_obs_tokens(&mut self, on: bool) -> Result<()> {
        if !on && self.cfg.fast_conv.as_ref().is_some_and(|c| c.tokens) {
            return Err(invalid("FastDit", "conv stem tokens need the observation tokens (obs_tokens = true)"));
        }
        self.cfg.action.obs_tokens = on;
        Ok(())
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
        let mut spec = self.cfg.fast_spec();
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
        let rope = Rope3d::new(&pos, c.fast.head_dim(), c.fast.rope_theta)?;
        let (extra, mask) = match guidance {
            Some(gd) => (
                self.adapt_guidance(g, gd)?.into_iter().map(Some).collect(),
                layout.fast_mask_with_guidance(&gd.valid).map_err(|e| invalid("FastDit", e.to_string()))?.mask,
            ),
            None => (Vec::new(), layout.group_mask().map_err(|e| invalid("FastDit", e.to_string()))?.mask),
        };
        let (state_extra, video_extra) = self.obs_feature(g, &inp.obs)?;
        let ti = TowerInputs {
            layout,
            video: Some(inp.obs.clone()),
            state: Some(inp.state.clone()),
            state_extra,
            video_extra,
            action: Some(inp.action.clone()),
            timesteps: inp.timesteps,
            text: inp.text.clone(),
            text_kv: None,
            rope: &rope,
            self_mask: &mask,
            queries: None,
        };
        self.tower.forward(g, &self.store, &ti, &extra, &Export::none())
    }

    /// The guidance of every Fast block in Fast's head space: keys adapted and rotated with the
    /// Slow positions, values adapted; `[B, Tg, Df]` each.
    pub fn adapt_guidance<O: ForwardOps + ?Sized>(&self, g: &mut O, gd: &FastGuidance) -> Result<Vec<(Var, Var)>> {
        let c = &self.cfg;
        if gd.layers.len() != c.fast.layers {
            return Err(invalid(
                "FastDit",
                format!("guidance has {} layers, the Fast DiT {} blocks", gd.layers.len(), c.fast.layers),
            ));
        }
        let tg = gd.positions.len();
        let dh = c.fast.head_dim();
        let grope = Rope3d::new(&gd.positions, dh, c.fast.rope_theta)?;
        let (nh, dhs) = (c.fast.heads, c.slow.head_dim());
        let mut out = Vec::with_capacity(gd.layers.len());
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
            out.push((ka, va));
        }
        Ok(out)
    }
}

/// The Fast branch as an [`ActionHead`] plugin.
///
/// The adapted guidance (per-head adapters + RoPE of the Slow tokens) depends only on the
/// guidance, which changes at the Slow rate: it is cached across chunks, keyed by a hash of the
/// guidance's content.
#[derive(Debug)]
pub struct FastActionHead {
    name: String,
    dit: FastDit,
    cpu: Cpu,
    adapted: std::sync::Mutex<Vec<AdaptedCache>>,
    adaptations: std::sync::atomic::AtomicUsize,
    passes: std::sync::atomic::AtomicUsize,
    plan: std::sync::Mutex<Option<std::sync::Arc<ChunkPlan>>>,
    text_kv: std::sync::Mutex<Option<(u64, TextKv)>>,
    noise_scale: f32,
}

/// Every block's cross-attention `(K, V)` `[1, L, Df]` of one instruction.
type TextKv = std::sync::Arc<Vec<(Tensor, Tensor)>>;

/// The cache keys' hash: a multiply–rotate mix of 64-bit words (not cryptographic; the caches
/// only need distinct inputs to give distinct keys in practice).
struct KeyHash(u64);

impl KeyHash {
    fn mix(&mut self, v: u64) {
        self.0 = (self.0.rotate_left(5) ^ v).wrapping_mul(0x517c_c1b7_2722_0a95);
    }
    /// A guidance's token layout: positions and validity.
    fn mix_layout(&mut self, g: &Guidance) {
        self.mix(g.positions.len() as u64);
        for p in &g.positions {
            self.mix(((p[0].to_bits() as u64) << 32) | p[1].to_bits() as u64);
            self.mix(p[2].to_bits() as u64);
        }
        self.mix(g.valid.len() as u64);
        for v in &g.valid {
            self.mix(*v as u64);
        }
    }
}

/// Identity of a text-feature tensor (its shape and every value).
fn text_key(t: &Tensor) -> u64 {
    let mut h = KeyHash(0x2545_f491_4f6c_dd1d);
    for d in t.shape() {
        h.mix(*d as u64);
    }
    for x in t.as_slice().unwrap_or(&[]) {
        h.mix(x.to_bits() as u64);
    }
    h.0
}

/// Per layer `(K rotated, V)` `[1, Tg, Df]` of one Slow step, adapted to Fast's head space.
type AdaptedStep = std::sync::Arc<Vec<(Tensor, Tensor)>>;

/// Adapted guidance of one [`Guidance`], per Slow step (computed on first use).
#[derive(Debug, Clone)]
struct AdaptedCache {
    key: u64,
    steps: Vec<Option<AdaptedStep>>,
}

/// Identity of a guidance for the adapted-guidance cache: its header (model, sequence,
/// observation time, sizes, token positions/validity) and 64 evenly strided values of every
/// exported K and V. A new rollout changes every value, so this distinguishes guidances without
/// hashing all of them (0.3 ms per chunk at `small`); a [`Guidance`] is immutable once shared.
fn guidance_key(g: &Guidance) -> u64 {
    let mut h = KeyHash(0xcbf2_9ce4_8422_2325);
    for b in g.model.bytes() {
        h.mix(b as u64);
    }
    h.mix(g.sequence);
    h.mix(g.observed_at.0);
    h.mix(g.steps.len() as u64);
    h.mix_layout(g);
    for step in &g.steps {
        for kv in step {
            for a in [&kv.k, &kv.v] {
                let d = a.data();
                h.mix(d.len() as u64);
                let stride = (d.len() / 64).max(1);
                for x in d.iter().step_by(stride) {
                    h.mix(x.to_bits() as u64);
                }
            }
        }
    }
    h.0
}

impl FastActionHead {
    /// Wrap a network; `threads` CPU threads.
    pub fn new(name: &str, dit: FastDit, threads: usize) -> Self {
        Self {
            name: name.to_string(),
            dit,
            cpu: Cpu::new(threads),
            adapted: std::sync::Mutex::new(Vec::new()),
            adaptations: std::sync::atomic::AtomicUsize::new(0),
            passes: std::sync::atomic::AtomicUsize::new(0),
            plan: std::sync::Mutex::new(None),
            text_kv: std::sync::Mutex::new(None),
            noise_scale: 1.0,
        }
    }

    /// The head with its sampler's initial noise scaled by `scale` (the sampling temperature;
    /// 1: the training distribution, 0: every chunk integrated from the noise mean, a
    /// deterministic chunk per input). A scale that is not finite or not in [0, 1] is refused.
    pub fn with_noise_scale(mut self, scale: f32) -> Result<Self> {
        if !(scale.is_finite() && (0.0..=1.0).contains(&scale)) {
            return Err(invalid("FastActionHead", format!("noise_scale must be in [0, 1], got {scale}")));
        }
        self.noise_scale = scale;
        Ok(self)
    }

    /// The network.
    pub fn dit(&self) -> &FastDit {
        &self.dit
    }

    /// How many adapted guidance steps this head has computed (its cache misses; diagnostics).
    pub fn adaptations(&self) -> usize {
        self.adaptations.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// How many tower passes this head has run (one per denoising step of a chunk or of a
    /// batch of chunks; diagnostics).
    pub fn passes(&self) -> usize {
        self.passes.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// The cross-attention K/V of an instruction's features `[1, L, Ct]`, from the cache (the
    /// last instruction seen) or computed.
    fn text_kv(&self, text: &Tensor) -> Result<TextKv> {
        let key = text_key(&text.contiguous());
        let mut guard =
            self.text_kv.lock().map_err(|_| invalid("FastActionHead", "the text cache lock is poisoned"))?;
        if let Some((k, kv)) = guard.as_ref() {
            if *k == key {
                return Ok(kv.clone());
            }
        }
        let mut g = Graph::no_grad(&self.cpu);
        let vars = self.dit.tower.text_kv(&mut g, &self.dit.store, text)?;
        let kv = std::sync::Arc::new(
            vars.into_iter()
                .map(|(k, v)| Ok((g.value(k)?.clone(), g.value(v)?.clone())))
                .collect::<Result<Vec<_>>>()?,
        );
        *guard = Some((key, kv.clone()));
        Ok(kv)
    }

    /// The adapted guidance of Slow step `j` of `gd`, from the cache or computed. The cache
    /// keeps the two newest guidances (the one Fast runs on and the one the Slow thread is
    /// preparing, [`ActionHead::prepare_guidance`]); the work runs outside the lock, so a
    /// preparation never blocks a chunk.
    fn adapted(&self, gd: &Guidance, key: u64, j: usize) -> Result<AdaptedStep> {
        let lock = || self.adapted.lock().map_err(|_| invalid("FastActionHead", "the guidance cache lock is poisoned"));
        {
            let guard = lock()?;
            if let Some(Some(a)) = guard.iter().find(|c| c.key == key).and_then(|c| c.steps.get(j)) {
                return Ok(a.clone());
            }
        }
        let fg = FastGuidance::from_guidance(gd, j)?;
        self.adaptations.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let mut g = Graph::no_grad(&self.cpu);
        let vars = self.dit.adapt_guidance(&mut g, &fg)?;
        let mut layers = Vec::with_capacity(vars.len());
        for (k, v) in vars {
            layers.push((g.value(k)?.clone(), g.value(v)?.clone()));
        }
        let a = std::sync::Arc::new(layers);
        let mut guard = lock()?;
        let pos = match guard.iter().position(|c| c.key == key) {
            Some(p) => p,
            None => {
                if guard.len() >= 2 {
                    guard.remove(0);
                }
                guard.push(AdaptedCache { key, steps: vec![None; gd.steps.len()] });
                guard.len() - 1
            }
        };
        if let Some(slot) = guard[pos].steps.get_mut(j) {
            *slot = Some(a.clone());
        }
        Ok(a)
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
    text_len: usize,
    horizon: usize,
    state_input: bool,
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
    let non_finite = |t: &str| ModelError::NonFinite { model: name.into(), tensor: t.into() };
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
    geo.patchify(req.observation.data(), t, t - 1..t, &mut obs).map_err(|e| backend_err(name, e))?;
    let mut state = Vec::with_capacity(2 * A);
    if state_input {
        tokens::vector_token(&req.state.values, req.state.mask, &mut state);
    } else {
        state.resize(2 * A, 0.0);
    }
    Ok(HeadRequest {
        obs,
        obs_tokens: geo.tokens_per_frame(),
        state,
        text: check_text(name, req.text, text_dim, text_len)?,
        mask: req.state.mask,
        prefix,
    })
}

/// Integrate the suffixes of `B` chunks of one prefix length with `scheduler`, each with its
/// own noise seed and its own sampler run (so each is integrated exactly as it would be alone;
/// the prefixes are held fixed):
/// `velocity(step, samples_of_full_chunks, σ)` returns the `[B, H, A]` velocities of all of them
/// from one batched pass. Any failure fails the whole batch (callers fall back to one by one).
#[allow(clippy::too_many_arguments)]
pub(crate) fn sample_chunks(
    name: &str,
    scheduler: &dyn Scheduler,
    steps: usize,
    seeds: &[u64],
    noise_scale: f32,
    horizon: usize,
    hrs: &[&HeadRequest],
    mut velocity: impl FnMut(usize, &[Vec<f32>], f32) -> Result<Vec<f32>>,
) -> std::result::Result<Vec<ActionChunk>, ModelError> {
    let backend = |message: String| ModelError::Backend { model: name.into(), message };
    let p = hrs.first().map_or(0, |hr| hr.prefix.len() / A);
    if seeds.len() != hrs.len() || hrs.iter().any(|hr| hr.prefix.len() != p * A) {
        return Err(ModelError::Invalid {
            model: name.into(),
            message: "a batch needs one seed per request and one prefix length".into(),
        });
    }
    let n = (horizon - p) * A;
    let mut xs: Vec<Vec<f32>> = seeds
        .iter()
        .map(|&seed| {
            let mut rng = Rng::new(seed);
            (0..n).map(|_| noise_scale * rng.normal() as f32).collect()
        })
        .collect();
    let mut runs = Vec::with_capacity(hrs.len());
    for _ in hrs {
        runs.push(scheduler.start(steps).map_err(|e| backend(e.to_string()))?);
    }
    let mut step = 0usize;
    while let Some(sigma) = runs.first().and_then(|r| r.sigma()) {
        if runs.iter().any(|r| r.sigma() != Some(sigma)) {
            return Err(backend("the batch's sampler runs disagree on σ".into()));
        }
        let fulls: Vec<Vec<f32>> = hrs
            .iter()
            .zip(&xs)
            .map(|(hr, x)| {
                let mut full = hr.prefix.clone();
                full.extend_from_slice(x);
                full
            })
            .collect();
        let v = velocity(step, &fulls, sigma).map_err(|e| {
            backend(zima_core::scheduler::SchedulerError::Model { step, message: e.to_string() }.to_string())
        })?;
        if v.len() != hrs.len() * horizon * A {
            return Err(backend(format!("velocity has {} values, expected {}", v.len(), hrs.len() * horizon * A)));
        }
        for ((run, x), vb) in runs.iter_mut().zip(xs.iter_mut()).zip(v.chunks_exact(horizon * A)) {
            run.step(&vb[p * A..], x).map_err(|e| backend(e.to_string()))?;
        }
        step += 1;
    }
    let mut out = Vec::with_capacity(hrs.len());
    for (hr, x) in hrs.iter().zip(xs) {
        let mut full = hr.prefix.clone();
        full.extend_from_slice(&x);
        let mut chunk = ActionChunk::from_flat(full, hr.mask)
            .map_err(|e| ModelError::Invalid { model: name.into(), message: e.to_string() })?;
        chunk.zero_masked();
        if chunk.check_finite().is_err() {
            return Err(ModelError::NonFinite { model: name.into(), tensor: "actions".into() });
        }
        out.push(chunk);
    }
    Ok(out)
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
        self.cpu.scope(|| self.predict_on_device(req, scheduler))
    }

    fn predict_batch(
        &self,
        requests: &[FastRequest<'_>],
        scheduler: &dyn Scheduler,
    ) -> Vec<std::result::Result<ActionChunk, ModelError>> {
        self.cpu.scope(|| self.predict_batch_on_device(requests, scheduler))
    }

    fn prepare_guidance(&self, guidance: &Guidance) -> std::result::Result<(), ModelError> {
        self.check_layers(guidance)?;
        let key = guidance_key(guidance);
        self.cpu.scope(|| {
            for j in 0..guidance.steps.len() {
                self.adapted(guidance, key, j).map_err(|e| backend_err(&self.name, e))?;
            }
            Ok(())
        })
    }
}

impl FastActionHead {
    /// A guidance must export one K/V per layer the head reads.
    fn check_layers(&self, gd: &Guidance) -> std::result::Result<(), ModelError> {
        let want = self.dit.cfg.guidance_layers;
        if gd.layers() != want {
            return Err(ModelError::Invalid {
                model: self.name.clone(),
                message: format!("guidance from '{}' has {} layers, expected {want}", gd.model, gd.layers()),
            });
        }
        Ok(())
    }

    /// [`ActionHead::predict`] inside the device's [`Cpu::scope`].
    fn predict_on_device(
        &self,
        req: &FastRequest<'_>,
        scheduler: &dyn Scheduler,
    ) -> std::result::Result<ActionChunk, ModelError> {
        let one = self.chunk_request(req)?;
        let plan = self.plan(&one.view_valid, req.guidance).map_err(|e| backend_err(&self.name, e))?;
        let mut chunks = self.sample_batch(&[&one], &[req], &plan, scheduler)?;
        chunks.pop().ok_or_else(|| backend_err(&self.name, invalid("FastActionHead", "no chunk sampled")))
    }

    /// A request checked and tokenised, with its view validity.
    fn chunk_request(&self, req: &FastRequest<'_>) -> std::result::Result<ChunkRequest, ModelError> {
        let cfg = &self.dit.cfg;
        let geo = self.dit.geometry();
        let hr = head_request(
            &self.name,
            req,
            &geo,
            cfg.fast.text_dim,
            cfg.text_len,
            cfg.action.horizon,
            cfg.action.state_input,
        )?;
        if let Some(gd) = req.guidance {
            self.check_layers(gd)?;
        }
        let view_valid = (0..cfg.video.views).map(|v| req.view_mask.get(v)).collect();
        Ok(ChunkRequest { hr, view_valid })
    }

    /// [`ActionHead::predict_batch`] inside the device's [`Cpu::scope`]: requests that share a
    /// layout (view validity, guidance token layout), a step count and a prefix length are
    /// sampled together, one batched tower pass per step; a batch that fails is answered one
    /// by one (so each request gets its own error).
    fn predict_batch_on_device(
        &self,
        reqs: &[FastRequest<'_>],
        scheduler: &dyn Scheduler,
    ) -> Vec<std::result::Result<ActionChunk, ModelError>> {
        let (prepared, keys) = super::prepare_keyed(
            reqs,
            |r| self.chunk_request(r),
            |cr, r| (plan_key(&cr.view_valid, r.guidance), r.steps, cr.hr.prefix.len(), cr.hr.text.shape().to_vec()),
        );
        super::answer_in_groups(
            keys,
            |members| {
                let batch: Vec<&ChunkRequest> = members.iter().filter_map(|&i| prepared[i].as_ref()).collect();
                let breqs: Vec<&FastRequest<'_>> = members.iter().map(|&i| &reqs[i]).collect();
                let first = &reqs[members[0]];
                let plan = self
                    .plan(&batch.first().map(|c| c.view_valid.clone()).unwrap_or_default(), first.guidance)
                    .map_err(|e| backend_err(&self.name, e))?;
                self.sample_batch(&batch, &breqs, &plan, scheduler)
            },
            |i| self.predict_on_device(&reqs[i], scheduler),
        )
    }

    /// Sample the chunks of `batch` (one plan, step count and prefix length) together.
    fn sample_batch(
        &self,
        batch: &[&ChunkRequest],
        reqs: &[&FastRequest<'_>],
        plan: &ChunkPlan,
        scheduler: &dyn Scheduler,
    ) -> std::result::Result<Vec<ActionChunk>, ModelError> {
        let be = |e| backend_err(&self.name, e);
        let h = self.dit.cfg.action.horizon;
        let hrs: Vec<&HeadRequest> = batch.iter().map(|c| &c.hr).collect();
        let p = hrs.first().map_or(0, |hr| hr.prefix.len() / A);
        let text_kv = self.batch_text_kv(&hrs).map_err(be)?;
        let guidance: Vec<Option<(&Guidance, u64)>> =
            reqs.iter().map(|r| r.guidance.map(|g| (g, guidance_key(g)))).collect();
        let seeds: Vec<u64> = reqs.iter().map(|r| r.seed).collect();
        let steps = reqs.first().map_or(0, |r| r.steps);
        let mut chunk = FastChunk { head: self, hrs: &hrs, text_kv: &text_kv, guidance, plan, static_kv: None };
        sample_chunks(&self.name, scheduler, steps, &seeds, self.noise_scale, h, &hrs, |step, fulls, sigma| {
            chunk.step(step, fulls, sigma, p)
        })
    }

    /// Every block's text K/V of a batch, `[B, L, D]` per block (the cached one when `B = 1`).
    fn batch_text_kv(&self, hrs: &[&HeadRequest]) -> Result<TextKv> {
        let per: Vec<TextKv> = hrs.iter().map(|hr| self.text_kv(&hr.text)).collect::<Result<_>>()?;
        match per.as_slice() {
            [one] => Ok(one.clone()),
            _ => {
                let layers = per.first().map_or(0, |kv| kv.len());
                let mut kv = Vec::with_capacity(layers);
                for l in 0..layers {
                    let ks: Vec<&Tensor> = per.iter().map(|t| &t[l].0).collect();
                    let vs: Vec<&Tensor> = per.iter().map(|t| &t[l].1).collect();
                    kv.push((tokens::stack(&ks)?, tokens::stack(&vs)?));
                }
                Ok(std::sync::Arc::new(kv))
            }
        }
    }
}

/// A checked, tokenised request of a batch.
struct ChunkRequest {
    hr: HeadRequest,
    view_valid: Vec<bool>,
}

/// Everything about a chunk that depends only on the layout (view validity) and the guidance
/// token positions/validity: RoPE tables, masks, the static/dynamic split. Cached across chunks.
#[derive(Debug)]
struct ChunkPlan {
    key: u64,
    layout: SequenceLayout,
    dynamic: crate::sequence::SubLayout,
    static_rows: Vec<usize>,
    full_rope: Rope3d,
    static_rope: Rope3d,
    dynamic_rope: Rope3d,
    full_mask: crate::engine::AttnMask,
    dynamic_mask: crate::engine::AttnMask,
    /// The action rows of the full layout (the dynamic rows, as runs) …
    action_runs: Vec<(usize, usize)>,
    /// … and their mask over the first step's keys (every row, then the guidance).
    action_mask: crate::engine::AttnMask,
}

/// Key of a plan: view validity and the guidance's token positions/validity.
fn plan_key(view_valid: &[bool], g: Option<&Guidance>) -> u64 {
    let mut h = KeyHash(0x9e37_79b9_7f4a_7c15);
    for v in view_valid {
        h.mix(*v as u64);
    }
    match g {
        None => h.mix(u64::MAX),
        Some(g) => h.mix_layout(g),
    }
    h.0
}

impl FastActionHead {
    /// The cached plan for this view validity and guidance layout, or a new one.
    fn plan(&self, view_valid: &[bool], guidance: Option<&Guidance>) -> Result<std::sync::Arc<ChunkPlan>> {
        let key = plan_key(view_valid, guidance);
        {
            let guard = self.plan.lock().map_err(|_| invalid("FastActionHead", "the plan cache lock is poisoned"))?;
            if let Some(p) = guard.as_ref().filter(|p| p.key == key) {
                return Ok(p.clone());
            }
        }
        let dit = &self.dit;
        let c = &dit.cfg;
        let layout = dit.layout(c.action.horizon, view_valid)?;
        let (st, dy) = layout.split_static().map_err(|e| invalid("FastActionHead", e.to_string()))?;
        let pos = tokens::positions(&layout, dit.action_span())?;
        let t = layout.len();
        let group = match guidance {
            Some(gd) => {
                let valid = if gd.valid.is_empty() { vec![true; gd.positions.len()] } else { gd.valid.clone() };
                layout.fast_mask_with_guidance(&valid)
            }
            None => layout.group_mask(),
        }
        .map_err(|e| invalid("FastActionHead", e.to_string()))?;
        let tk = t + guidance.map(|g| g.positions.len()).unwrap_or(0);
        let dense = group.mask.to_dense(t, tk);
        let (dh, theta) = (c.fast.head_dim(), c.fast.rope_theta);
        let mut cols = dy.rows.clone();
        cols.extend_from_slice(&st.rows);
        cols.extend(t..tk);
        let plan = std::sync::Arc::new(ChunkPlan {
            key,
            full_rope: Rope3d::new(&pos, dh, theta)?,
            static_rope: Rope3d::new(&cache::pick(&pos, &st.rows), dh, theta)?,
            dynamic_rope: Rope3d::new(&cache::pick(&pos, &dy.rows), dh, theta)?,
            full_mask: group.mask,
            dynamic_mask: cache::sub_mask(&dense, tk, &dy.rows, &cols)?,
            action_runs: row_runs(&dy.rows),
            action_mask: cache::sub_mask(&dense, tk, &dy.rows, &(0..tk).collect::<Vec<_>>())?,
            dynamic: dy,
            static_rows: st.rows,
            layout,
        });
        if let Ok(mut guard) = self.plan.lock() {
            *guard = Some(plan.clone());
        }
        Ok(plan)
    }
}

/// Consecutive `rows` as runs `(start, len)`.
fn row_runs(rows: &[usize]) -> Vec<(usize, usize)> {
    let mut runs: Vec<(usize, usize)> = Vec::new();
    for &r in rows {
        match runs.last_mut() {
            Some((s, l)) if *s + *l == r => *l += 1,
            _ => runs.push((r, 1)),
        }
    }
    runs
}

/// The chunks of a batch being sampled (one plan). The first step runs the whole sequence
/// (obs, state, actions; guidance keys appended) and keeps the per-layer K/V of the static
/// obs/state tokens; later steps run only the action tokens against
/// `[actions ; cached obs/state ; guidance]` keys.
struct FastChunk<'a> {
    head: &'a FastActionHead,
    hrs: &'a [&'a HeadRequest],
    text_kv: &'a [(Tensor, Tensor)],
    /// Per request: its guidance and cache key (all present or all absent: one plan).
    guidance: Vec<Option<(&'a Guidance, u64)>>,
    plan: &'a ChunkPlan,
    static_kv: Option<Vec<(Tensor, Tensor)>>,
}

impl FastChunk<'_> {
    /// `[B, H, A]` velocities of the batch's full chunks `fulls` at `sigma`.
    fn step(&mut self, step: usize, fulls: &[Vec<f32>], sigma: f32, prefix: usize) -> Result<Vec<f32>> {
        let dit = &self.head.dit;
        let c = &dit.cfg;
        let h = c.action.horizon;
        let b = self.hrs.len();
        self.head.passes.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        // per layer, the batch's adapted guidance of this step `[B, Tg, Df]`
        let mut per = Vec::with_capacity(b);
        for (gd, key) in self.guidance.iter().flatten() {
            let j = step.min(gd.steps.len().saturating_sub(1));
            per.push(self.head.adapted(gd, *key, j)?);
        }
        let adapted: Option<Vec<(Tensor, Tensor)>> = match per.as_slice() {
            [] => None,
            [one] => Some(one.as_ref().clone()),
            _ => Some(
                (0..per[0].len())
                    .map(|l| {
                        let ks: Vec<&Tensor> = per.iter().map(|a| &a[l].0).collect();
                        let vs: Vec<&Tensor> = per.iter().map(|a| &a[l].1).collect();
                        Ok((tokens::stack(&ks)?, tokens::stack(&vs)?))
                    })
                    .collect::<Result<_>>()?,
            ),
        };
        let mut g = Graph::no_grad(&self.head.cpu);
        let mut flat = Vec::with_capacity(b * h * 2 * A);
        for (full, hr) in fulls.iter().zip(self.hrs) {
            flat.extend(action_tokens(full, hr.mask));
        }
        let action = tokens::batch(flat, b, h, 2 * A, "action")?;
        let text = tokens::stack(&self.hrs.iter().map(|hr| &hr.text).collect::<Vec<_>>())?;
        let Some(static_kv) = &self.static_kv else {
            // first step: the whole sequence, keeping the obs/state K/V
            let extra = match &adapted {
                Some(a) => a
                    .iter()
                    .map(|(k, v)| Ok(Some((g.cached("guidance_k", k.clone())?, g.cached("guidance_v", v.clone())?))))
                    .collect::<Result<Vec<_>>>()?,
                None => Vec::new(),
            };
            let t = self.plan.layout.len();
            let mut ts1 = vec![0.0; t];
            let a0 = self.plan.dynamic.rows[0];
            for (i, v) in ts1.iter_mut().enumerate().skip(a0 + prefix) {
                if i < a0 + h {
                    *v = 1000.0 * sigma;
                }
            }
            let ts = ts1.repeat(b);
            let tokens_per = self.hrs.first().map_or(0, |hr| hr.obs_tokens);
            let obs_flat: Vec<f32> = self.hrs.iter().flat_map(|hr| hr.obs.iter().copied()).collect();
            let obs = tokens::batch(obs_flat, b, tokens_per, dit.geometry().token_dim(), "obs")?;
            let state_flat: Vec<f32> = self.hrs.iter().flat_map(|hr| hr.state.iter().copied()).collect();
            let (state_extra, video_extra) = dit.obs_feature(&mut g, &obs)?;
            let ti = TowerInputs {
                layout: &self.plan.layout,
                video: Some(obs),
                state: Some(tokens::batch(state_flat, b, 1, 2 * A, "state")?),
                state_extra,
                video_extra,
                action: Some(action),
                timesteps: &ts,
                text,
                text_kv: Some(self.text_kv),
                rope: &self.plan.full_rope,
                self_mask: &self.plan.full_mask,
                // the static rows' last-block outputs are never read: only their K/V
                queries: Some(QueryRows {
                    runs: &self.plan.action_runs,
                    rope: &self.plan.dynamic_rope,
                    self_mask: &self.plan.action_mask,
                }),
            };
            let export = Export {
                layers: c.fast.layers,
                runs: tokens::runs(&self.plan.layout, |s| {
                    matches!(s, crate::sequence::Stream::Context | crate::sequence::Stream::State)
                }),
            };
            let out = dit.tower.forward(&mut g, &dit.store, &ti, &extra, &export)?;
            let mut kv = Vec::with_capacity(out.kv.len());
            for (k, v) in &out.kv {
                kv.push((cache::rotate(g.value(*k)?, c.fast.heads, &self.plan.static_rope)?, g.value(*v)?.clone()));
            }
            debug_assert_eq!(kv.first().map(|x| x.0.shape()[1]), Some(self.plan.static_rows.len()));
            self.static_kv = Some(kv);
            let v = dit.tower.action_velocity(&mut g, &dit.store, &self.plan.layout, &out)?;
            return Ok(g.value(v)?.to_vec());
        };
        // later steps: the action tokens only
        let mut extra = Vec::with_capacity(static_kv.len());
        for (l, (sk, sv)) in static_kv.iter().enumerate() {
            let (k, v) = match adapted.as_ref().and_then(|a| a.get(l)) {
                Some((gk, gv)) => (Tensor::concat(&[sk, gk], 1)?, Tensor::concat(&[sv, gv], 1)?),
                None => (sk.clone(), sv.clone()),
            };
            extra.push(Some((g.cached("cache_k", k)?, g.cached("cache_v", v)?)));
        }
        let mut ts1 = vec![1000.0 * sigma; h];
        for t in ts1.iter_mut().take(prefix) {
            *t = 0.0;
        }
        let ts = ts1.repeat(b);
        let ti = TowerInputs {
            layout: &self.plan.dynamic.layout,
            video: None,
            state: None,
            state_extra: None,
            video_extra: None,
            action: Some(action),
            timesteps: &ts,
            text,
            text_kv: Some(self.text_kv),
            rope: &self.plan.dynamic_rope,
            self_mask: &self.plan.dynamic_mask,
            queries: None,
        };
        let out = dit.tower.forward(&mut g, &dit.store, &ti, &extra, &Export::none())?;
        let v = dit.tower.action_velocity(&mut g, &dit.store, &self.plan.dynamic.layout, &out)?;
        Ok(g.value(v)?.to_vec())
    }
}
