//! The DiT tower both branches share: embeddings of every stream, the Wan blocks, the action
//! head. The Slow DiT adds the video head; the Fast DiT adds the guidance adapters.
//!
//! Legend: `B` batch, `T` tokens of the layout, `Tv`/`Ns`/`Na` video/state/action tokens,
//! `L` text tokens, `Ct` text width, `D` width, `Cz·P` values per video token, `A = 100`.
//!
//! Parameter names are those of [`crate::config`] (Wan2.2 keys plus ours), so the shape-only
//! count and a constructed model agree name by name (tested).

use crate::config::DitConfig;
use crate::engine::blocks::{
    BlockInputs, Cross, DitBlock, DitBlockConfig, ForwardOps, Mlp, ModulatedHead, QueryRows, TimeEmbedding,
};
use crate::engine::error::shape_err;
use crate::engine::{AttnMask, ParamId, ParamStore, Result, Rng, Rope3d, Tensor, Var};
use crate::sequence::{SequenceLayout, Stream};

use super::tokens::A;

/// Parameter ids of a tower.
#[derive(Clone, Debug)]
pub struct DitTower {
    /// Sizes.
    pub cfg: DitConfig,
    /// Values per video token `Cz·P`.
    pub token_dim: usize,
    patch_w: ParamId,
    patch_b: ParamId,
    text: Mlp,
    time: TimeEmbedding,
    /// The blocks.
    pub blocks: Vec<DitBlock>,
    state: Mlp,
    action: Mlp,
    action_head: ModulatedHead,
}

/// The inputs of one tower pass (one layout shared by the batch).
#[derive(Clone, Debug)]
pub struct TowerInputs<'a> {
    /// Token order, blocks, validity.
    pub layout: &'a SequenceLayout,
    /// `[B, Tv, Cz·P]` video tokens of the layout's video segments, in layout order.
    pub video: Option<Tensor>,
    /// `[B, Ns, 2A]` state tokens (values·mask ‖ mask).
    pub state: Option<Tensor>,
    /// `[B, Ns, D]` added to the embedded state tokens (the Fast head's keypoint feature).
    pub state_extra: Option<Var>,
    /// `[B, Tv, D]` added to the embedded video tokens (the Fast head's per-token conv features).
    pub video_extra: Option<Var>,
    /// `[B, Na, 2A]` action tokens (noised values·mask ‖ mask).
    pub action: Option<Tensor>,
    /// `[B·T]` per-token timesteps (σ·1000; 0 for clean tokens).
    pub timesteps: &'a [f32],
    /// `[B, L, Ct]` text features (before `text_embedding`).
    pub text: Tensor,
    /// Every block's cross-attention K/V of `text`, as [`DitTower::text_kv`] computed them
    /// (then the text is not embedded again); `None`: computed in the pass.
    pub text_kv: Option<&'a [(Tensor, Tensor)]>,
    /// RoPE tables of the `T` tokens.
    pub rope: &'a Rope3d,
    /// Self-attention mask over `[T, T + Te]` (Te extra keys per layer, if any).
    pub self_mask: &'a AttnMask,
    /// Only these rows' final states are wanted: the last block computes just them (see
    /// [`QueryRows`]) and [`TowerOutput::h`] holds them alone. `None`: every row.
    pub queries: Option<QueryRows<'a>>,
}

/// Which K/V a tower pass returns.
#[derive(Clone, Debug, Default)]
pub struct Export {
    /// Leading layers that export.
    pub layers: usize,
    /// Token runs `(start, len)` whose K/V are exported (concatenated in order).
    pub runs: Vec<(usize, usize)>,
}

impl Export {
    /// Nothing exported.
    pub fn none() -> Self {
        Self::default()
    }
}

/// What a tower pass returns.
#[derive(Clone, Debug)]
pub struct TowerOutput {
    /// Final hidden states `[B, T, D]` (`[B, Tq, D]` of [`TowerInputs::queries`] when set).
    pub h: Var,
    /// The runs `h` holds when it is not every row ([`TowerInputs::queries`]).
    pub h_runs: Option<Vec<(usize, usize)>>,
    /// Time embedding `[B, T, D]` (for the heads).
    pub e: Var,
    /// For each exporting layer: keys (after `norm_k`, before RoPE) and values of the exported
    /// runs, `[B, Te, D]` each.
    pub kv: Vec<(Var, Var)>,
}

impl DitTower {
    /// Register the tower's parameters (blocks `0..cfg.layers`).
    pub fn init(
        store: &mut ParamStore,
        cfg: &DitConfig,
        latent_channels: usize,
        patch: [usize; 3],
        rng: &mut Rng,
    ) -> Result<Self> {
        let d = cfg.dim;
        let token_dim = latent_channels * patch.iter().product::<usize>();
        let patch_w = store.add(
            "patch_embedding.weight",
            Tensor::randn(&[d, latent_channels, patch[0], patch[1], patch[2]], 1.0 / (token_dim as f32).sqrt(), rng),
        )?;
        let patch_b = store.add("patch_embedding.bias", Tensor::randn(&[d], 0.02, rng))?;
        let text = Mlp::init(store, "text_embedding", cfg.text_dim, d, rng)?;
        let time = TimeEmbedding::init(store, d, cfg.freq_dim, rng)?;
        let bc = DitBlockConfig {
            dim: d,
            heads: cfg.heads,
            ffn_dim: cfg.ffn_dim,
            context_dim: d,
            eps: cfg.eps,
            cross_attn_norm: true,
        };
        let blocks = (0..cfg.layers)
            .map(|i| DitBlock::init(store, &format!("blocks.{i}"), bc, rng))
            .collect::<Result<Vec<_>>>()?;
        let state = Mlp::init(store, "state_embedding", 2 * A, d, rng)?;
        let action = Mlp::init(store, "action_embedding", 2 * A, d, rng)?;
        let action_head = ModulatedHead::init(store, "action_head", d, A, cfg.eps, rng)?;
        Ok(Self { cfg: cfg.clone(), token_dim, patch_w, patch_b, text, time, blocks, state, action, action_head })
    }

    /// The tower pass. `extra[l]` are extra keys/values for block `l` (already in its head
    /// space, keys rotated); `export.layers` leading layers return the K/V of the token runs
    /// `export.runs`.
    pub fn forward<O: ForwardOps + ?Sized>(
        &self,
        g: &mut O,
        store: &ParamStore,
        inp: &TowerInputs<'_>,
        extra: &[Option<(Var, Var)>],
        export: &Export,
    ) -> Result<TowerOutput> {
        let layout = inp.layout;
        let t_all = layout.len();
        let b = inp.text.shape().first().copied().unwrap_or(0);
        if inp.text.shape().len() != 3 || inp.text.shape()[2] != self.cfg.text_dim {
            return Err(shape_err("DitTower", "text", format!("[B, L, {}]", self.cfg.text_dim), inp.text.shape()));
        }
        if inp.timesteps.len() != b * t_all {
            return Err(shape_err("DitTower", "timesteps", format!("[{b}·{t_all}]"), &[inp.timesteps.len()]));
        }
        // embed each stream
        let video_len = layout.stream_len(Stream::Context) + layout.stream_len(Stream::Target);
        let embed = |g: &mut O, t: &Option<Tensor>, n: usize, width: usize, name: &str| -> Result<Option<Var>> {
            if n == 0 {
                return Ok(None);
            }
            let Some(t) = t else {
                return Err(shape_err("DitTower", name, format!("[{b}, {n}, {width}]"), &[0]));
            };
            if t.shape() != [b, n, width] {
                return Err(shape_err("DitTower", name, format!("[{b}, {n}, {width}]"), t.shape()));
            }
            Ok(Some(g.constant(name, t.clone())?))
        };
        let video = embed(g, &inp.video, video_len, self.token_dim, "video")?;
        let video = match video {
            Some(v) => {
                let w = g.param(store, self.patch_w)?;
                let w = g.reshape(w, &[self.cfg.dim, self.token_dim])?;
                let bias = g.param(store, self.patch_b)?;
                let v = g.linear(v, w, Some(bias))?;
                Some(match inp.video_extra {
                    Some(x) => g.add(v, x)?,
                    None => v,
                })
            }
            None => None,
        };
        let n_state = layout.stream_len(Stream::State);
        let state = match embed(g, &inp.state, n_state, 2 * A, "state")? {
            Some(v) => {
                let s = self.state.forward(g, store, v)?;
                Some(match inp.state_extra {
                    Some(x) => g.add(s, x)?,
                    None => s,
                })
            }
            None => None,
        };
        let n_action = layout.stream_len(Stream::Action);
        let action = match embed(g, &inp.action, n_action, 2 * A, "action")? {
            Some(v) => Some(self.action.forward(g, store, v)?),
            None => None,
        };
        // assemble in layout order
        let mut parts = Vec::with_capacity(layout.segments().len());
        let mut cursor = [0usize; 3];
        for (n, seg) in layout.segments().iter().enumerate() {
            let len = layout.offsets()[n + 1] - layout.offsets()[n];
            let (src, c) = match seg.stream {
                Stream::Context | Stream::Target => (video, 0),
                Stream::State => (state, 1),
                Stream::Action => (action, 2),
            };
            let Some(src) = src else {
                return Err(shape_err("DitTower", "stream", "present", &[0]));
            };
            parts.push(g.narrow(src, 1, cursor[c], len)?);
            cursor[c] += len;
        }
        let mut x = if parts.len() == 1 { parts[0] } else { g.concat(&parts, 1)? };
        let cross: Vec<Cross> = match inp.text_kv {
            Some(kv) if kv.len() == self.blocks.len() => kv
                .iter()
                .map(|(k, v)| {
                    Ok(Cross::Cached { k: g.cached("text_k", k.clone())?, v: g.cached("text_v", v.clone())? })
                })
                .collect::<Result<_>>()?,
            Some(kv) => {
                return Err(shape_err("DitTower", "text_kv", format!("{} blocks", self.blocks.len()), &[kv.len()]));
            }
            None => {
                let text = g.constant("text", inp.text.clone())?;
                let ctx = self.text.forward(g, store, text)?;
                vec![Cross::Context(ctx); self.blocks.len()]
            }
        };
        let (e, e6) = self.time.forward(g, store, inp.timesteps, b, t_all)?;
        let bi = BlockInputs { rope: inp.rope, self_mask: inp.self_mask, cross_mask: &AttnMask::None };
        let mut kv = Vec::with_capacity(export.layers);
        let last = self.blocks.len().saturating_sub(1);
        for (l, blk) in self.blocks.iter().enumerate() {
            let ex = extra.get(l).copied().flatten();
            let queries = if l == last { inp.queries.as_ref() } else { None };
            let out = blk.forward_ext(g, store, x, e6, cross[l], &bi, ex, queries)?;
            if l < export.layers && !export.runs.is_empty() {
                let k = gather(g, out.k, &export.runs)?;
                let v = gather(g, out.v, &export.runs)?;
                kv.push((k, v));
            }
            x = out.x;
        }
        let h_runs = inp.queries.as_ref().filter(|_| !self.blocks.is_empty()).map(|q| q.runs.to_vec());
        Ok(TowerOutput { h: x, h_runs, e, kv })
    }

    /// Every block's cross-attention keys/values of `text` `[B, L, Ct]` (the text embedding,
    /// then each block's projections): pass them as [`TowerInputs::text_kv`] to reuse them.
    pub fn text_kv<O: ForwardOps + ?Sized>(
        &self,
        g: &mut O,
        store: &ParamStore,
        text: &Tensor,
    ) -> Result<Vec<(Var, Var)>> {
        if text.shape().len() != 3 || text.shape()[2] != self.cfg.text_dim {
            return Err(shape_err("DitTower", "text", format!("[B, L, {}]", self.cfg.text_dim), text.shape()));
        }
        let t = g.constant("text", text.clone())?;
        let ctx = self.text.forward(g, store, t)?;
        self.blocks.iter().map(|b| b.cross_kv(g, store, ctx)).collect()
    }

    /// The action head on the action rows of a tower output: `[B, Na, A]` velocities.
    pub fn action_velocity<O: ForwardOps + ?Sized>(
        &self,
        g: &mut O,
        store: &ParamStore,
        layout: &SequenceLayout,
        out: &TowerOutput,
    ) -> Result<Var> {
        let runs = super::tokens::runs(layout, |s| s == Stream::Action);
        let h = match &out.h_runs {
            None => gather(g, out.h, &runs)?,
            Some(r) if *r == runs => out.h,
            Some(_) => return Err(shape_err("DitTower", "h", "the action rows (queries set to other rows)", &[])),
        };
        let e = gather(g, out.e, &runs)?;
        self.action_head.forward(g, store, h, e)
    }
}

/// Rows `runs` of `x [B, T, D]` concatenated along tokens.
pub use crate::engine::blocks::gather_rows as gather;
