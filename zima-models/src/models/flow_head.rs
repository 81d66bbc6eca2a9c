//! A guidance-free action head: a small flow-matching transformer over the action chunk,
//! conditioned on the current state and the latest observation only (no Slow K/V cache).
//!
//! It is the second [`ActionHead`] of the model family ([`FlowActionHead`]): swapping it for the
//! Fast DiT ([`super::FastActionHead`]) is a change of pipeline configuration, not of code. It
//! keeps the Fast head's conventions exactly — unified slots, `values·mask ‖ mask` tokens, the
//! committed prefix given clean at σ = 0, per-token σ·1000 timesteps, the sampling loop
//! ([`super::fast`]'s `sample_chunks`) — so the two are interchangeable behind the trait.
//!
//! Legend: `B` batch, `H` horizon, `A = 100` unified width, `D` width, `Nh` heads, `V` canvas
//! views, `V'` valid views, `To` observation tokens of one latent frame (all views),
//! `Cz·P` values per patch token, `L` text tokens, `Ct` text width, `Tc = V' + 1 + L` context
//! tokens.
//!
//! ```text
//! view token v   = [mean of view v's To/V patch tokens (latest frame) ‖ onehot_V(v)]   [Cz·P + V]
//! context        = [obs_embedding(view tokens of valid views) ;
//!                   state_embedding(s) ; text_embedding(text)]                  [B, Tc, D]
//! x              = action_embedding(a)                                          [B, H, D]
//! e, e6          = time_embedding(σ_k·1000) per action token (0 on the prefix)   [B, H, (6,) D]
//! x              = blocks.l(x, e6, context)      l = 0..layers  (DitBlock: self-attn over the
//!                                                 H actions, cross-attn to the context, FFN)
//! v̂              = action_head(x, e)                                            [B, H, A]
//! ```
//!
//! Parameters: `obs_embedding.{weight [D, Cz·P + V], bias}` (Linear), `state_embedding.{0,2}`,
//! `text_embedding.{0,2}`, `action_embedding.{0,2}` (Linear → GELU(tanh) → Linear, as the
//! tower's), `time_embedding.{0,2}` and `time_projection.1` ([`TimeEmbedding`]),
//! `blocks.{l}.*` ([`DitBlock`], Wan names), `action_head.{modulation, head}`
//! ([`ModulatedHead`]).
//!
//! # Decisions
//! * **Only the `H` action tokens self-attend** (non-causal inside the chunk). The observation,
//!   state and language reach them through the blocks' cross-attention to a short context, so
//!   a step costs `O(H² + H·Tc)` attention instead of the Fast DiT's `O((To + 1 + H)²)` plus the
//!   guidance keys.
//! * **One context token per canvas view**: the mean of the view's patch tokens of the latest
//!   observation frame, with the view's one-hot row index appended before the Linear (a learned
//!   per-view bias: the canvas row is the camera role, docs/design.md §2). Invalid views are *dropped*
//!   from the context, so their latents influence nothing. Earlier frames of the observation
//!   are ignored (the latest one is the request's observation, docs/design.md §8).
//! * **RoPE** (self-attention only; the context carries no positions): action `k` sits at
//!   `(t, h, w) = (k + 1, −1, −1)` — after the observation at time 0 and off the image grid, as
//!   the Fast layout places its action tokens (up to the span scale, which is irrelevant here
//!   since nothing else is positioned).
//! * **Padding** (RTC offset, `action_valid < H`): padded actions are neither keys nor queries of
//!   the self-attention (a padded query sees nothing and its attention output is 0, the flash
//!   rule); cross-attention, FFN and head are per token, so padding never reaches a valid output.
//!   One `action_valid` and one view validity are shared by the batch (as the Fast layout).
//! * **Time embedding** only on the action tokens: the prefix has σ = 0, the context is clean
//!   and carries no timestep.
//! * Checkpoints: safetensors, f32, metadata `format = "zima.flow_head.v1"`, `config` (the
//!   [`FlowHeadConfig`] JSON) and `family` (the model family [`Config`] JSON); loading is strict.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use serde::{Deserialize, Serialize};
use zima_core::model::{ActionHead, FastRequest, ModelError};
use zima_core::scheduler::Scheduler;
use zima_core::vectors::ActionChunk;

use crate::config::Config;
use crate::engine::blocks::{
    BlockInputs, DitBlock, DitBlockConfig, ForwardOps, LinearIds, Mlp, ModulatedHead, TimeEmbedding,
};
use crate::engine::dtype::DType;
use crate::engine::error::{invalid, shape_err, EngineError};
use crate::engine::io::load_safetensors;
use crate::engine::{AttnMask, Cpu, Graph, ParamStore, Result, Rng, Rope3d, Tensor, Var};

use super::backend_err;
use super::fast::{action_tokens, head_request, sample_chunks};
use super::tokens::{self, PatchGeometry, A};

/// Format tag of flow-head checkpoints.
pub const FLOW_HEAD_FORMAT: &str = "zima.flow_head.v1";

/// Sizes of a [`FlowHead`] and the geometry it reads (taken from the model family by
/// [`FlowHeadConfig::for_config`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlowHeadConfig {
    /// Width `D` (default 128).
    pub dim: usize,
    /// Attention heads `Nh` (default 4; `D/Nh` even and ≥ 6 for the 3-axis RoPE).
    pub heads: usize,
    /// Blocks (default 2).
    pub layers: usize,
    /// FFN width (default 512).
    pub ffn_dim: usize,
    /// Text feature width `Ct` (the family's Fast text width).
    pub text_dim: usize,
    /// Sinusoidal timestep width (default 128; even).
    pub freq_dim: usize,
    /// LayerNorm / RMSNorm epsilon.
    pub eps: f32,
    /// RoPE base (the family's Fast value).
    pub rope_theta: f64,
    /// Chunk horizon `H` (the family's).
    pub horizon: usize,
    /// Canvas views `V` (the family's).
    pub views: usize,
    /// Latent channels `Cz`.
    pub latent_channels: usize,
    /// Canvas latent height (all views).
    pub latent_height: usize,
    /// Latent width.
    pub latent_width: usize,
    /// DiT patch `[ph, pw]`.
    pub patch: [usize; 2],
}

impl FlowHeadConfig {
    /// The default sizes (128 wide, 4 heads, 2 layers, FFN 512, Cf 128, eps 1e-6) with the text
    /// width, RoPE base, horizon and latent geometry of the model family `family`.
    pub fn for_config(family: &Config) -> Self {
        let geo = super::slow::geometry(family);
        Self {
            dim: 128,
            heads: 4,
            layers: 2,
            ffn_dim: 512,
            text_dim: family.fast.text_dim,
            freq_dim: 128,
            eps: 1e-6,
            rope_theta: family.fast.rope_theta,
            horizon: family.action.horizon,
            views: family.video.views,
            latent_channels: geo.channels,
            latent_height: geo.height,
            latent_width: geo.width,
            patch: geo.patch,
        }
    }

    /// The latent patch geometry.
    pub fn geometry(&self) -> PatchGeometry {
        PatchGeometry {
            channels: self.latent_channels,
            height: self.latent_height,
            width: self.latent_width,
            patch: self.patch,
        }
    }

    /// Token rows of one view.
    pub fn view_rows(&self) -> usize {
        self.latent_height / (self.patch[0] * self.views).max(1)
    }

    /// Token columns of the canvas.
    pub fn cols(&self) -> usize {
        self.latent_width / self.patch[1].max(1)
    }

    /// Check every constraint; the error names the field.
    pub fn validate(&self) -> Result<()> {
        let bad = |k: &str, why: String| invalid("FlowHeadConfig", format!("`{k}`: {why}"));
        for (k, v) in [
            ("dim", self.dim),
            ("heads", self.heads),
            ("layers", self.layers),
            ("ffn_dim", self.ffn_dim),
            ("text_dim", self.text_dim),
            ("freq_dim", self.freq_dim),
            ("horizon", self.horizon),
            ("views", self.views),
            ("latent_channels", self.latent_channels),
            ("latent_height", self.latent_height),
            ("latent_width", self.latent_width),
            ("patch[0]", self.patch[0]),
            ("patch[1]", self.patch[1]),
        ] {
            if v == 0 {
                return Err(bad(k, "expected a positive integer, got 0".into()));
            }
        }
        let hd = self.dim / self.heads;
        if !self.dim.is_multiple_of(self.heads) || !hd.is_multiple_of(2) || hd < 6 {
            return Err(bad(
                "heads",
                format!("dim {} must split into {} heads of even width ≥ 6", self.dim, self.heads),
            ));
        }
        if !self.freq_dim.is_multiple_of(2) {
            return Err(bad("freq_dim", format!("expected an even number, got {}", self.freq_dim)));
        }
        if !(self.eps > 0.0 && self.eps.is_finite()) {
            return Err(bad("eps", format!("expected a finite value > 0, got {}", self.eps)));
        }
        if !(self.rope_theta > 1.0 && self.rope_theta.is_finite()) {
            return Err(bad("rope_theta", format!("expected a finite value > 1, got {}", self.rope_theta)));
        }
        if !self.latent_height.is_multiple_of(self.patch[0] * self.views) {
            return Err(bad(
                "latent_height",
                format!(
                    "expected a multiple of patch[0]·views = {}, got {}",
                    self.patch[0] * self.views,
                    self.latent_height
                ),
            ));
        }
        if !self.latent_width.is_multiple_of(self.patch[1]) {
            return Err(bad(
                "latent_width",
                format!("expected a multiple of patch[1] = {}, got {}", self.patch[1], self.latent_width),
            ));
        }
        Ok(())
    }

    /// The fields that must agree with the model family, as `(name, ours, family's)`.
    fn family_mismatch(&self, family: &Config) -> Option<(&'static str, String, String)> {
        let f = Self::for_config(family);
        let pairs: [(&'static str, String, String); 8] = [
            ("text_dim", self.text_dim.to_string(), f.text_dim.to_string()),
            ("horizon", self.horizon.to_string(), f.horizon.to_string()),
            ("views", self.views.to_string(), f.views.to_string()),
            ("latent_channels", self.latent_channels.to_string(), f.latent_channels.to_string()),
            ("latent_height", self.latent_height.to_string(), f.latent_height.to_string()),
            ("latent_width", self.latent_width.to_string(), f.latent_width.to_string()),
            ("patch", format!("{:?}", self.patch), format!("{:?}", f.patch)),
            ("rope_theta", self.rope_theta.to_string(), f.rope_theta.to_string()),
        ];
        pairs.into_iter().find(|(_, a, b)| a != b)
    }
}

/// Inputs of one [`FlowHead`] pass (one validity shared by the batch).
#[derive(Clone, Debug)]
pub struct FlowInputs<'a> {
    /// `[B, To, Cz·P]` patch tokens of the latest observation frame (canvas order, as
    /// [`PatchGeometry::patchify`] writes them).
    pub obs: Tensor,
    /// `[V]` which canvas views are real (invalid ones are dropped from the context).
    pub view_valid: &'a [bool],
    /// `[B, 1, 2A]` state token (`values·mask ‖ mask`).
    pub state: Tensor,
    /// `[B, H, 2A]` action tokens: clean prefix, noised suffix, padding.
    pub action: Tensor,
    /// `[B·H]` per-action timesteps (σ·1000; 0 on the prefix).
    pub timesteps: &'a [f32],
    /// Leading valid actions (`H − δ` under an RTC offset δ); the rest is padding.
    pub action_valid: usize,
    /// `[B, L, Ct]` text features.
    pub text: Tensor,
}

/// The trainable flow head (see the module docs).
#[derive(Clone, Debug)]
pub struct FlowHead {
    cfg: FlowHeadConfig,
    family: Config,
    store: ParamStore,
    obs: LinearIds,
    state: Mlp,
    text: Mlp,
    action: Mlp,
    time: TimeEmbedding,
    blocks: Vec<DitBlock>,
    head: ModulatedHead,
    rope: Arc<Rope3d>,
}

impl FlowHead {
    /// A randomly initialised head of sizes `cfg` for the model family `family` (the geometry
    /// fields of `cfg` must agree with it; the error names the first that does not).
    pub fn new(cfg: &FlowHeadConfig, family: &Config, seed: u64) -> Result<Self> {
        cfg.validate()?;
        family.validate().map_err(|e| invalid("FlowHead::new", e.to_string()))?;
        if let Some((k, ours, theirs)) = cfg.family_mismatch(family) {
            return Err(invalid(
                "FlowHead::new",
                format!("config `{k}` = {ours} but the model family '{}' has {theirs}", family.name),
            ));
        }
        let mut rng = Rng::new(seed);
        let mut store = ParamStore::new();
        let d = cfg.dim;
        let geo = cfg.geometry();
        let obs = LinearIds::init(&mut store, "obs_embedding", geo.token_dim() + cfg.views, d, &mut rng)?;
        let state = Mlp::init(&mut store, "state_embedding", 2 * A, d, &mut rng)?;
        let text = Mlp::init(&mut store, "text_embedding", cfg.text_dim, d, &mut rng)?;
        let action = Mlp::init(&mut store, "action_embedding", 2 * A, d, &mut rng)?;
        let time = TimeEmbedding::init(&mut store, d, cfg.freq_dim, &mut rng)?;
        let bc = DitBlockConfig {
            dim: d,
            heads: cfg.heads,
            ffn_dim: cfg.ffn_dim,
            context_dim: d,
            eps: cfg.eps,
            cross_attn_norm: true,
        };
        let blocks = (0..cfg.layers)
            .map(|l| DitBlock::init(&mut store, &format!("blocks.{l}"), bc, &mut rng))
            .collect::<Result<Vec<_>>>()?;
        let head = ModulatedHead::init(&mut store, "action_head", d, A, cfg.eps, &mut rng)?;
        let pos: Vec<[f32; 3]> = (0..cfg.horizon).map(|k| [(k + 1) as f32, -1.0, -1.0]).collect();
        let rope = Arc::new(Rope3d::new(&pos, d / cfg.heads, cfg.rope_theta)?);
        Ok(Self { cfg: cfg.clone(), family: family.clone(), store, obs, state, text, action, time, blocks, head, rope })
    }

    /// The sizes.
    pub fn config(&self) -> &FlowHeadConfig {
        &self.cfg
    }

    /// The model family it was built for.
    pub fn family(&self) -> &Config {
        &self.family
    }

    /// The parameters.
    pub fn store(&self) -> &ParamStore {
        &self.store
    }

    /// The parameters, mutably.
    pub fn store_mut(&mut self) -> &mut ParamStore {
        &mut self.store
    }

    /// RoPE positions of the `H` action tokens: `(k + 1, −1, −1)`.
    pub fn positions(&self) -> Vec<[f32; 3]> {
        (0..self.cfg.horizon).map(|k| [(k + 1) as f32, -1.0, -1.0]).collect()
    }

    /// The self-attention mask for `action_valid` leading valid actions: valid actions see
    /// every valid action; padding is neither key nor query.
    pub fn self_mask(&self, action_valid: usize) -> Result<AttnMask> {
        let h = self.cfg.horizon;
        if action_valid == 0 || action_valid > h {
            return Err(invalid("FlowHead", format!("action_valid {action_valid} is not in 1..={h}")));
        }
        if action_valid == h {
            return Ok(AttnMask::None);
        }
        let groups: Vec<u32> = (0..h).map(|k| u32::from(k >= action_valid)).collect();
        AttnMask::groups(groups.clone(), groups, 2, vec![true, false, false, false])
    }

    /// The view tokens `[B, V', Cz·P + V]` of the valid views: per view the mean of its patch
    /// tokens, then its one-hot row index. `None` when no view is valid.
    pub fn view_tokens(&self, obs: &Tensor, view_valid: &[bool]) -> Result<Option<Tensor>> {
        let c = &self.cfg;
        let geo = c.geometry();
        let (to, td) = (geo.tokens_per_frame(), geo.token_dim());
        let s = obs.shape();
        if s.len() != 3 || s[1] != to || s[2] != td {
            return Err(shape_err("FlowHead", "obs", format!("[B, {to}, {td}]"), s));
        }
        if view_valid.len() != c.views {
            return Err(shape_err("FlowHead", "view_valid", format!("[{}]", c.views), &[view_valid.len()]));
        }
        let valid: Vec<usize> = (0..c.views).filter(|v| view_valid[*v]).collect();
        if valid.is_empty() {
            return Ok(None);
        }
        let b = s[0];
        let data = obs.to_vec();
        let per_view = c.view_rows() * c.cols();
        let width = td + c.views;
        let mut out = Vec::with_capacity(b * valid.len() * width);
        let mut acc = vec![0.0f64; td];
        for i in 0..b {
            for &v in &valid {
                acc.iter_mut().for_each(|a| *a = 0.0);
                // the rows of view v are the tokens [v·per_view, (v+1)·per_view) of the frame
                let first = (i * to + v * per_view) * td;
                for tok in data[first..first + per_view * td].chunks_exact(td) {
                    for (a, x) in acc.iter_mut().zip(tok) {
                        *a += f64::from(*x);
                    }
                }
                out.extend(acc.iter().map(|a| (*a / per_view as f64) as f32));
                out.extend((0..c.views).map(|u| if u == v { 1.0 } else { 0.0 }));
            }
        }
        Ok(Some(Tensor::from_vec(out, &[b, valid.len(), width])?))
    }

    /// One pass: `[B, H, A]` velocities of the action tokens.
    pub fn forward<O: ForwardOps + ?Sized>(&self, g: &mut O, inp: &FlowInputs<'_>) -> Result<Var> {
        let c = &self.cfg;
        let (h, d) = (c.horizon, c.dim);
        let b = inp.action.shape().first().copied().unwrap_or(0);
        let want = |n: usize, w: usize| format!("[{b}, {n}, {w}]");
        if inp.action.shape() != [b, h, 2 * A] || b == 0 {
            return Err(shape_err("FlowHead", "action", want(h, 2 * A), inp.action.shape()));
        }
        if inp.state.shape() != [b, 1, 2 * A] {
            return Err(shape_err("FlowHead", "state", want(1, 2 * A), inp.state.shape()));
        }
        let ts = inp.text.shape();
        if ts.len() != 3 || ts[0] != b || ts[1] == 0 || ts[2] != c.text_dim {
            return Err(shape_err("FlowHead", "text", format!("[{b}, L ≥ 1, {}]", c.text_dim), ts));
        }
        if inp.obs.shape().first() != Some(&b) {
            return Err(shape_err("FlowHead", "obs", format!("[{b}, To, Cz·P]"), inp.obs.shape()));
        }
        if inp.timesteps.len() != b * h {
            return Err(shape_err("FlowHead", "timesteps", format!("[{b}·{h}]"), &[inp.timesteps.len()]));
        }
        let self_mask = self.self_mask(inp.action_valid)?;
        // the context: valid views, the state, the text
        let st = &self.store;
        let mut ctx = Vec::with_capacity(3);
        if let Some(vt) = self.view_tokens(&inp.obs, inp.view_valid)? {
            let vt = g.constant("view_tokens", vt)?;
            ctx.push(self.obs.forward(g, st, vt)?);
        }
        let s = g.constant("state", inp.state.clone())?;
        ctx.push(self.state.forward(g, st, s)?);
        let t = g.constant("text", inp.text.clone())?;
        ctx.push(self.text.forward(g, st, t)?);
        let ctx = g.concat(&ctx, 1)?;
        // the action tokens
        let a = g.constant("action", inp.action.clone())?;
        let mut x = self.action.forward(g, st, a)?;
        let (e, e6) = self.time.forward(g, st, inp.timesteps, b, h)?;
        let bi = BlockInputs { rope: &self.rope, self_mask: &self_mask, cross_mask: &AttnMask::None };
        for blk in &self.blocks {
            x = blk.forward(g, st, x, e6, ctx, &bi)?;
        }
        debug_assert_eq!(g.shape_of(x).ok(), Some(vec![b, h, d]));
        self.head.forward(g, st, x, e)
    }

    /// Write the checkpoint (f32 safetensors, metadata `format`, `config`, `family`) atomically.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        let json = |what: &str, r: serde_json::Result<String>| {
            r.map_err(|e| invalid("FlowHead::save", format!("{what}: {e}")))
        };
        let meta = HashMap::from([
            ("format".to_string(), FLOW_HEAD_FORMAT.to_string()),
            ("config".to_string(), json("config", serde_json::to_string(&self.cfg))?),
            ("family".to_string(), json("family", serde_json::to_string(&self.family))?),
        ]);
        self.store.save(path, DType::F32, Some(meta))
    }

    /// Read a checkpoint written by [`FlowHead::save`], strictly: a wrong or missing `format`,
    /// a missing, extra or mis-shaped tensor is an error naming the file and the key.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let file = load_safetensors(path.as_ref())?;
        let meta_err =
            |key: &str, msg: String| EngineError::Metadata { file: file.source.clone(), key: key.to_string(), msg };
        match file.metadata.get("format") {
            Some(f) if f == FLOW_HEAD_FORMAT => {}
            Some(f) => return Err(meta_err("format", format!("'{f}', expected '{FLOW_HEAD_FORMAT}'"))),
            None => return Err(meta_err("format", format!("absent, expected '{FLOW_HEAD_FORMAT}'"))),
        }
        let text = |key: &str| file.metadata.get(key).ok_or_else(|| meta_err(key, "absent".into()));
        let cfg: FlowHeadConfig =
            serde_json::from_str(text("config")?).map_err(|e| meta_err("config", e.to_string()))?;
        let family = Config::from_json(text("family")?).map_err(|e| meta_err("family", e.to_string()))?;
        let mut head = Self::new(&cfg, &family, 0)?;
        head.store.load_from(&file, false)?;
        Ok(head)
    }
}

/// The flow head as an [`ActionHead`] plugin: no guidance (`req.guidance` is ignored), the Fast
/// head's sampling loop (prefix kept exactly, σ = 0 on it).
#[derive(Debug)]
pub struct FlowActionHead {
    name: String,
    head: FlowHead,
    cpu: Cpu,
    passes: std::sync::atomic::AtomicUsize,
}

impl FlowActionHead {
    /// Wrap a network; `threads` CPU threads.
    pub fn new(name: &str, head: FlowHead, threads: usize) -> Self {
        Self { name: name.to_string(), head, cpu: Cpu::new(threads), passes: std::sync::atomic::AtomicUsize::new(0) }
    }

    /// The network.
    pub fn head(&self) -> &FlowHead {
        &self.head
    }

    /// How many network passes this head has run (one per denoising step of a chunk or of a
    /// batch of chunks; diagnostics).
    pub fn passes(&self) -> usize {
        self.passes.load(std::sync::atomic::Ordering::Relaxed)
    }
}

impl ActionHead for FlowActionHead {
    fn name(&self) -> &str {
        &self.name
    }

    fn horizon(&self) -> usize {
        self.head.cfg.horizon
    }

    fn uses_guidance(&self) -> bool {
        false
    }

    fn predict(
        &self,
        req: &FastRequest<'_>,
        scheduler: &dyn Scheduler,
    ) -> std::result::Result<ActionChunk, ModelError> {
        let one = self.flow_request(req)?;
        let mut chunks = self.sample_batch(&[&one], &[req], scheduler)?;
        chunks.pop().ok_or_else(|| backend_err(&self.name, invalid("FlowActionHead", "no chunk sampled")))
    }

    /// Requests that share a view validity, a step count, a prefix length and a text shape are
    /// sampled together, one batched pass per step; a batch that fails is answered one by one
    /// (so each request gets its own error).
    fn predict_batch(
        &self,
        requests: &[FastRequest<'_>],
        scheduler: &dyn Scheduler,
    ) -> Vec<std::result::Result<ActionChunk, ModelError>> {
        let (prepared, keys) = super::prepare_keyed(
            requests,
            |r| self.flow_request(r),
            |fr, r| (fr.view_valid.clone(), r.steps, fr.hr.prefix.len(), fr.hr.text.shape().to_vec()),
        );
        super::answer_in_groups(
            keys,
            |members| {
                let batch: Vec<&FlowRequest> = members.iter().filter_map(|&i| prepared[i].as_ref()).collect();
                let reqs: Vec<&FastRequest<'_>> = members.iter().map(|&i| &requests[i]).collect();
                self.sample_batch(&batch, &reqs, scheduler)
            },
            |i| self.predict(&requests[i], scheduler),
        )
    }
}

/// A checked, tokenised request.
struct FlowRequest {
    hr: super::fast::HeadRequest,
    view_valid: Vec<bool>,
}

impl FlowActionHead {
    fn flow_request(&self, req: &FastRequest<'_>) -> std::result::Result<FlowRequest, ModelError> {
        let c = &self.head.cfg;
        let hr =
            head_request(&self.name, req, &c.geometry(), c.text_dim, self.head.family().text_len, c.horizon, true)?;
        let view_valid = (0..c.views).map(|v| req.view_mask.get(v)).collect();
        Ok(FlowRequest { hr, view_valid })
    }

    /// Sample the chunks of `batch` (one view validity, step count and prefix length) together.
    fn sample_batch(
        &self,
        batch: &[&FlowRequest],
        reqs: &[&FastRequest<'_>],
        scheduler: &dyn Scheduler,
    ) -> std::result::Result<Vec<ActionChunk>, ModelError> {
        let c = &self.head.cfg;
        let h = c.horizon;
        let b = batch.len();
        let geo = c.geometry();
        let hrs: Vec<&super::fast::HeadRequest> = batch.iter().map(|f| &f.hr).collect();
        let p = hrs.first().map_or(0, |hr| hr.prefix.len() / A);
        let view_valid = batch.first().map(|f| f.view_valid.clone()).unwrap_or_default();
        let be = |e| backend_err(&self.name, e);
        let tokens_per = hrs.first().map_or(0, |hr| hr.obs_tokens);
        let obs_flat: Vec<f32> = hrs.iter().flat_map(|hr| hr.obs.iter().copied()).collect();
        let obs = tokens::batch(obs_flat, b, tokens_per, geo.token_dim(), "obs").map_err(be)?;
        let state_flat: Vec<f32> = hrs.iter().flat_map(|hr| hr.state.iter().copied()).collect();
        let state = tokens::batch(state_flat, b, 1, 2 * A, "state").map_err(be)?;
        let text = tokens::stack(&hrs.iter().map(|hr| &hr.text).collect::<Vec<_>>()).map_err(be)?;
        let seeds: Vec<u64> = reqs.iter().map(|r| r.seed).collect();
        let steps = reqs.first().map_or(0, |r| r.steps);
        let ts1: Vec<f32> = (0..h).map(|k| if k < p { 0.0 } else { 1000.0 }).collect();
        // every model pass runs in the sampling loop: inside the device's scope (one thread:
        // every kernel on this thread, as the Fast DiT head does)
        self.cpu.scope(|| {
            sample_chunks(&self.name, scheduler, steps, &seeds, 1.0, h, &hrs, |_, fulls, sigma| {
                let mut flat = Vec::with_capacity(b * h * 2 * A);
                for (full, hr) in fulls.iter().zip(&hrs) {
                    flat.extend(action_tokens(full, hr.mask));
                }
                let action = tokens::batch(flat, b, h, 2 * A, "action")?;
                let ts: Vec<f32> = ts1.iter().map(|t| t * sigma).collect::<Vec<_>>().repeat(b);
                let inp = FlowInputs {
                    obs: obs.clone(),
                    view_valid: &view_valid,
                    state: state.clone(),
                    action,
                    timesteps: &ts,
                    action_valid: h,
                    text: text.clone(),
                };
                self.passes.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                let mut g = Graph::no_grad(&self.cpu);
                let v = self.head.forward(&mut g, &inp)?;
                Ok(g.value(v)?.to_vec())
            })
        })
    }
}
