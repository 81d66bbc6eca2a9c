//! Wan-style DiT building blocks on the tape: the attention block and a small block stack.
//!
//! Legend: `B` batch, `T` tokens, `Tc` context (text) tokens, `D` width, `H` heads, `F` FFN
//! width, `Cin` input channels, `L` layers.
//!
//! Block (Wan2.2 `WanAttentionBlock` semantics; parameter names match its checkpoint keys):
//! ```text
//! e      = modulation[1,6,D] + e                         (per-token adaLN, 6 chunks)
//! x      = x + e2 · o(attn(rope(rms_q(q(h))), rope(rms_k(k(h))), v(h)))   h = LN(x)·(1+e1)+e0
//! x      = x + o(attn(rms_q(q(LN_affine(x))), rms_k(k(ctx)), v(ctx)))     (cross-attn, no gate)
//! x      = x + e5 · W2 gelu_tanh(W1 (LN(x)·(1+e4)+e3))
//! ```
//! RMSNorm on q/k normalises the full width `D` (as Wan does), before the split into heads.

use super::autodiff::{Graph, Var};
use super::error::{invalid, Result};
use super::ops::attention::AttnMask;
use super::ops::misc::timestep_embedding;
use super::ops::rope::Rope3d;
use super::param::{ParamId, ParamStore};
use super::rng::Rng;
use super::tensor::Tensor;

/// The forward ops a block needs. Implemented by the CPU tape ([`Graph`], with autodiff) and
/// by the GPU forward context (`gpu::GpuGraph`, feature `gpu`), so every block's forward is
/// written once. This is deliberately the only backend abstraction: it is used by model
/// `forward` functions, not threaded through tensor types.
pub trait ForwardOps {
    /// A parameter of `store` (the GPU side returns its resident copy).
    fn param(&mut self, store: &ParamStore, id: ParamId) -> Result<Var>;
    /// A constant input.
    fn constant(&mut self, name: &str, t: Tensor) -> Result<Var>;
    /// A constant that an earlier pass of the same model produced (a K/V cache): see
    /// [`Graph::cached`]. Default: [`ForwardOps::constant`].
    fn cached(&mut self, name: &str, t: Tensor) -> Result<Var> {
        self.constant(name, t)
    }
    /// The shape of a value.
    fn shape_of(&self, v: Var) -> Result<Vec<usize>>;
    /// See [`Graph::linear`].
    fn linear(&mut self, x: Var, w: Var, b: Option<Var>) -> Result<Var>;
    /// See [`Graph::layer_norm`].
    fn layer_norm(&mut self, x: Var, w: Option<Var>, b: Option<Var>, eps: f32) -> Result<Var>;
    /// See [`Graph::rms_norm`].
    fn rms_norm(&mut self, x: Var, w: Option<Var>, eps: f32) -> Result<Var>;
    /// See [`Graph::modulate`].
    fn modulate(&mut self, x: Var, shift: Var, scale: Var) -> Result<Var>;
    /// See [`Graph::gated_add`].
    fn gated_add(&mut self, x: Var, gate: Var, y: Var) -> Result<Var>;
    /// See [`Graph::rope`].
    fn rope(&mut self, x: Var, heads: usize, rope: &Rope3d) -> Result<Var>;
    /// See [`Graph::attention`].
    fn attention(&mut self, q: Var, k: Var, v: Var, heads: usize, mask: &AttnMask, scale: Option<f32>) -> Result<Var>;
    /// See [`Graph::add`].
    fn add(&mut self, a: Var, b: Var) -> Result<Var>;
    /// See [`Graph::sub`].
    fn sub(&mut self, a: Var, b: Var) -> Result<Var>;
    /// See [`Graph::mul`].
    fn mul(&mut self, a: Var, b: Var) -> Result<Var>;
    /// See [`Graph::narrow`].
    fn narrow(&mut self, x: Var, axis: isize, start: usize, len: usize) -> Result<Var>;
    /// See [`Graph::reshape`].
    fn reshape(&mut self, x: Var, shape: &[usize]) -> Result<Var>;
    /// See [`Graph::gelu_tanh`].
    fn gelu_tanh(&mut self, x: Var) -> Result<Var>;
    /// See [`Graph::silu`].
    fn silu(&mut self, x: Var) -> Result<Var>;
    /// See [`Graph::adaln_chunk`].
    fn adaln_chunk(&mut self, e: Var, modulation: Var, i: usize) -> Result<Var>;
    /// See [`Graph::concat`].
    fn concat(&mut self, xs: &[Var], axis: isize) -> Result<Var>;
    /// See [`Graph::embedding`].
    fn embedding(&mut self, table: Var, ids: &[usize], ids_shape: &[usize]) -> Result<Var>;
    /// Three linears of the same input (q, k, v), one by one on every device here. (The CPU
    /// tape once fused them into one `[N, 3·Dout]` GEMM; its outputs were strided column views
    /// that the norms and attention then copied, and alternating engine-bench runs measured the
    /// fused train step about 5% slower, so a device overrides this only where it measures a
    /// gain.)
    fn linear3(&mut self, x: Var, w: [Var; 3], b: [Var; 3]) -> Result<[Var; 3]> {
        Ok([self.linear(x, w[0], Some(b[0]))?, self.linear(x, w[1], Some(b[1]))?, self.linear(x, w[2], Some(b[2]))?])
    }
    /// See [`Graph::adaln_modulate`]. The default composes `adaln_chunk`, `layer_norm` and
    /// `modulate`; the CPU tape runs it as one fused op.
    fn adaln_modulate(&mut self, x: Var, e: Var, m: Var, i: usize, eps: f32) -> Result<Var> {
        let shift = self.adaln_chunk(e, m, i)?;
        let scale = self.adaln_chunk(e, m, i + 1)?;
        let n = self.layer_norm(x, None, None, eps)?;
        self.modulate(n, shift, scale)
    }
    /// See [`Graph::adaln_gated_add`]. The default composes `adaln_chunk` and `gated_add`; the
    /// CPU tape runs it as one fused op.
    fn adaln_gated_add(&mut self, x: Var, e: Var, m: Var, i: usize, y: Var) -> Result<Var> {
        let gate = self.adaln_chunk(e, m, i)?;
        self.gated_add(x, gate, y)
    }
}

impl ForwardOps for Graph {
    fn param(&mut self, store: &ParamStore, id: ParamId) -> Result<Var> {
        Graph::param(self, store, id)
    }
    fn constant(&mut self, name: &str, t: Tensor) -> Result<Var> {
        Graph::constant(self, name, t)
    }
    fn cached(&mut self, name: &str, t: Tensor) -> Result<Var> {
        Graph::cached(self, name, t)
    }
    fn shape_of(&self, v: Var) -> Result<Vec<usize>> {
        Ok(self.value(v)?.shape().to_vec())
    }
    fn linear(&mut self, x: Var, w: Var, b: Option<Var>) -> Result<Var> {
        Graph::linear(self, x, w, b)
    }
    fn layer_norm(&mut self, x: Var, w: Option<Var>, b: Option<Var>, eps: f32) -> Result<Var> {
        Graph::layer_norm(self, x, w, b, eps)
    }
    fn rms_norm(&mut self, x: Var, w: Option<Var>, eps: f32) -> Result<Var> {
        Graph::rms_norm(self, x, w, eps)
    }
    fn modulate(&mut self, x: Var, shift: Var, scale: Var) -> Result<Var> {
        Graph::modulate(self, x, shift, scale)
    }
    fn gated_add(&mut self, x: Var, gate: Var, y: Var) -> Result<Var> {
        Graph::gated_add(self, x, gate, y)
    }
    fn rope(&mut self, x: Var, heads: usize, rope: &Rope3d) -> Result<Var> {
        Graph::rope(self, x, heads, rope)
    }
    fn attention(&mut self, q: Var, k: Var, v: Var, heads: usize, mask: &AttnMask, scale: Option<f32>) -> Result<Var> {
        Graph::attention(self, q, k, v, heads, mask, scale)
    }
    fn add(&mut self, a: Var, b: Var) -> Result<Var> {
        Graph::add(self, a, b)
    }
    fn sub(&mut self, a: Var, b: Var) -> Result<Var> {
        Graph::sub(self, a, b)
    }
    fn mul(&mut self, a: Var, b: Var) -> Result<Var> {
        Graph::mul(self, a, b)
    }
    fn narrow(&mut self, x: Var, axis: isize, start: usize, len: usize) -> Result<Var> {
        Graph::narrow(self, x, axis, start, len)
    }
    fn reshape(&mut self, x: Var, shape: &[usize]) -> Result<Var> {
        Graph::reshape(self, x, shape)
    }
    fn gelu_tanh(&mut self, x: Var) -> Result<Var> {
        Graph::gelu_tanh(self, x)
    }
    fn silu(&mut self, x: Var) -> Result<Var> {
        Graph::silu(self, x)
    }
    fn adaln_chunk(&mut self, e: Var, modulation: Var, i: usize) -> Result<Var> {
        Graph::adaln_chunk(self, e, modulation, i)
    }
    fn adaln_modulate(&mut self, x: Var, e: Var, m: Var, i: usize, eps: f32) -> Result<Var> {
        Graph::adaln_modulate(self, x, e, m, i, eps)
    }
    fn adaln_gated_add(&mut self, x: Var, e: Var, m: Var, i: usize, y: Var) -> Result<Var> {
        Graph::adaln_gated_add(self, x, e, m, i, y)
    }
    fn concat(&mut self, xs: &[Var], axis: isize) -> Result<Var> {
        Graph::concat(self, xs, axis)
    }
    fn embedding(&mut self, table: Var, ids: &[usize], ids_shape: &[usize]) -> Result<Var> {
        Graph::embedding(self, table, ids, ids_shape)
    }
}

fn expect_rank<O: ForwardOps + ?Sized>(g: &O, op: &'static str, name: &str, v: Var, r: usize) -> Result<Vec<usize>> {
    let s = g.shape_of(v)?;
    if s.len() != r {
        return Err(super::error::shape_err(op, name, format!("rank {r}"), &s));
    }
    Ok(s)
}

/// Sizes of one DiT block.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DitBlockConfig {
    /// Width `D`.
    pub dim: usize,
    /// Heads `H` (`D % H == 0`, `D/H` even for RoPE).
    pub heads: usize,
    /// FFN hidden width `F`.
    pub ffn_dim: usize,
    /// Width of the cross-attention context (`Tc` tokens of this width).
    pub context_dim: usize,
    /// Norm epsilon (Wan: 1e-6).
    pub eps: f32,
    /// LayerNorm with affine before cross-attention (Wan2.2: true).
    pub cross_attn_norm: bool,
}

/// A linear layer's parameter ids.
#[derive(Clone, Copy, Debug)]
pub struct LinearIds {
    /// `[Dout, Din]`.
    pub weight: ParamId,
    /// `[Dout]`.
    pub bias: ParamId,
}

impl LinearIds {
    /// Register `{name}.weight` and `{name}.bias` with a scaled-normal init.
    pub fn init(store: &mut ParamStore, name: &str, din: usize, dout: usize, rng: &mut Rng) -> Result<Self> {
        let w = Tensor::randn(&[dout, din], 1.0 / (din as f32).sqrt(), rng);
        let b = Tensor::randn(&[dout], 0.02, rng);
        Ok(Self { weight: store.add(&format!("{name}.weight"), w)?, bias: store.add(&format!("{name}.bias"), b)? })
    }

    /// `y = x·Wᵀ + b`.
    ///
    /// # Shapes
    /// `x: [.., Din]` → `[.., Dout]`.
    pub fn forward<O: ForwardOps + ?Sized>(&self, g: &mut O, store: &ParamStore, x: Var) -> Result<Var> {
        let w = g.param(store, self.weight)?;
        let b = g.param(store, self.bias)?;
        g.linear(x, w, Some(b))
    }
}

/// Register a norm weight of ones (`decay` off).
fn norm_weight(store: &mut ParamStore, name: &str, d: usize) -> Result<ParamId> {
    let id = store.add(name, Tensor::ones(&[d]))?;
    store.set_decay(id, false)?;
    Ok(id)
}

/// One Wan-style DiT block.
#[derive(Clone, Debug)]
pub struct DitBlock {
    /// Sizes.
    pub cfg: DitBlockConfig,
    modulation: ParamId,
    sa: [LinearIds; 4],
    sa_norm_q: ParamId,
    sa_norm_k: ParamId,
    norm3: Option<(ParamId, ParamId)>,
    ca: [LinearIds; 4],
    ca_norm_q: ParamId,
    ca_norm_k: ParamId,
    ffn0: LinearIds,
    ffn2: LinearIds,
}

/// What [`DitBlock::forward_ext`] returns.
#[derive(Clone, Copy, Debug)]
pub struct BlockOutput {
    /// The block output `[B, T, D]`.
    pub x: Var,
    /// Self-attention keys of the block's own tokens after `norm_k`, before RoPE `[B, T, D]`.
    pub k: Var,
    /// Self-attention values of the block's own tokens `[B, T, D]`.
    pub v: Var,
}

/// Where a block's cross-attention keys/values come from.
#[derive(Clone, Copy, Debug)]
pub enum Cross {
    /// Projected from the context `[B, Tc, C]` in the block ([`DitBlock::cross_kv`]).
    Context(Var),
    /// Given, as [`DitBlock::cross_kv`] returned them for the same context (a cache: the text
    /// of a prompt is the same for every step of a rollout and every chunk of an episode).
    Cached {
        /// Keys after `norm_k` `[B, Tc, D]`.
        k: Var,
        /// Values `[B, Tc, D]`.
        v: Var,
    },
}

/// Rows of a block's input whose outputs are wanted (the others only give keys and values):
/// the block then computes queries, attention, cross-attention and FFN for these rows alone,
/// and its output holds just them, in run order. Used for the last block of a pass whose other
/// rows' final states nobody reads (a Fast chunk's first step: only the action rows).
#[derive(Clone, Copy, Debug)]
pub struct QueryRows<'a> {
    /// Token runs `(start, len)` of the wanted rows.
    pub runs: &'a [(usize, usize)],
    /// RoPE tables of those rows.
    pub rope: &'a Rope3d,
    /// Self-attention mask of those rows over every key.
    pub self_mask: &'a AttnMask,
}

/// Rows `runs` of `x [B, T, …]` concatenated along tokens.
pub fn gather_rows<O: ForwardOps + ?Sized>(g: &mut O, x: Var, runs: &[(usize, usize)]) -> Result<Var> {
    let parts = runs.iter().map(|&(s, l)| g.narrow(x, 1, s, l)).collect::<Result<Vec<_>>>()?;
    match parts.len() {
        0 => Err(super::error::shape_err("gather_rows", "runs", "at least one run", &[0])),
        1 => Ok(parts[0]),
        _ => g.concat(&parts, 1),
    }
}

/// Masks and positions shared by every block of a forward pass.
#[derive(Clone, Debug)]
pub struct BlockInputs<'a> {
    /// RoPE tables for the `T` tokens.
    pub rope: &'a Rope3d,
    /// Self-attention mask `[T, T]` (e.g. block-causal).
    pub self_mask: &'a AttnMask,
    /// Cross-attention mask `[T, Tc]`.
    pub cross_mask: &'a AttnMask,
}

impl DitBlock {
    /// Register the block's parameters under `prefix` (e.g. `blocks.0`).
    pub fn init(store: &mut ParamStore, prefix: &str, cfg: DitBlockConfig, rng: &mut Rng) -> Result<Self> {
        let d = cfg.dim;
        if cfg.heads == 0 || !d.is_multiple_of(cfg.heads) || !(d / cfg.heads).is_multiple_of(2) {
            return Err(invalid(
                "DitBlock::init",
                format!("dim {d} must split into {} heads of even width", cfg.heads),
            ));
        }
        let modulation =
            store.add(&format!("{prefix}.modulation"), Tensor::randn(&[1, 6, d], 1.0 / (d as f32).sqrt(), rng))?;
        let mut lin = |store: &mut ParamStore, n: &str, din: usize, dout: usize| {
            LinearIds::init(store, &format!("{prefix}.{n}"), din, dout, rng)
        };
        let sa = [
            lin(store, "self_attn.q", d, d)?,
            lin(store, "self_attn.k", d, d)?,
            lin(store, "self_attn.v", d, d)?,
            lin(store, "self_attn.o", d, d)?,
        ];
        let sa_norm_q = norm_weight(store, &format!("{prefix}.self_attn.norm_q.weight"), d)?;
        let sa_norm_k = norm_weight(store, &format!("{prefix}.self_attn.norm_k.weight"), d)?;
        let norm3 = if cfg.cross_attn_norm {
            let w = norm_weight(store, &format!("{prefix}.norm3.weight"), d)?;
            let b = store.add(&format!("{prefix}.norm3.bias"), Tensor::zeros(&[d]))?;
            store.set_decay(b, false)?;
            Some((w, b))
        } else {
            None
        };
        let c = cfg.context_dim;
        let mut lin = |store: &mut ParamStore, n: &str, din: usize, dout: usize| {
            LinearIds::init(store, &format!("{prefix}.{n}"), din, dout, rng)
        };
        let ca = [
            lin(store, "cross_attn.q", d, d)?,
            lin(store, "cross_attn.k", c, d)?,
            lin(store, "cross_attn.v", c, d)?,
            lin(store, "cross_attn.o", d, d)?,
        ];
        let ca_norm_q = norm_weight(store, &format!("{prefix}.cross_attn.norm_q.weight"), d)?;
        let ca_norm_k = norm_weight(store, &format!("{prefix}.cross_attn.norm_k.weight"), d)?;
        let ffn0 = lin(store, "ffn.0", d, cfg.ffn_dim)?;
        let ffn2 = lin(store, "ffn.2", cfg.ffn_dim, d)?;
        Ok(Self { cfg, modulation, sa, sa_norm_q, sa_norm_k, norm3, ca, ca_norm_q, ca_norm_k, ffn0, ffn2 })
    }

    /// Run the block.
    ///
    /// # Shapes
    /// `x: [B, T, D]`, `e: [B, T, 6, D]` (or `[B, 1, 6, D]`), `context: [B, Tc, C]` → `[B, T, D]`.
    pub fn forward<O: ForwardOps + ?Sized>(
        &self,
        g: &mut O,
        store: &ParamStore,
        x: Var,
        e: Var,
        context: Var,
        inp: &BlockInputs<'_>,
    ) -> Result<Var> {
        Ok(self.forward_ext(g, store, x, e, Cross::Context(context), inp, None, None)?.x)
    }

    /// The cross-attention keys (after `norm_k`) and values of a context.
    ///
    /// # Shapes
    /// `context: [B, Tc, C]` → `([B, Tc, D], [B, Tc, D])`.
    pub fn cross_kv<O: ForwardOps + ?Sized>(&self, g: &mut O, store: &ParamStore, context: Var) -> Result<(Var, Var)> {
        let k = self.ca[1].forward(g, store, context)?;
        let wk = g.param(store, self.ca_norm_k)?;
        let k = g.rms_norm(k, Some(wk), self.cfg.eps)?;
        let v = self.ca[2].forward(g, store, context)?;
        Ok((k, v))
    }

    /// Run the block with optional extra self-attention keys/values and return its own K/V.
    ///
    /// `extra` (already in this block's head space, keys already rotated) is appended after the
    /// block's own keys: the self-attention mask must then cover `T + Te` keys. This is how the
    /// Fast branch reads the Slow guidance cache inside its self-attention, and how a rollout
    /// reuses a cached clean context.
    ///
    /// # Shapes
    /// as [`DitBlock::forward`]; `extra: ([B, Te, D], [B, Te, D])`. The returned
    /// [`BlockOutput::k`]/[`BlockOutput::v`] are `[B, T, D]`: keys after `norm_k` and before RoPE,
    /// values as projected.
    #[allow(clippy::too_many_arguments)]
    pub fn forward_ext<O: ForwardOps + ?Sized>(
        &self,
        g: &mut O,
        store: &ParamStore,
        x: Var,
        e: Var,
        cross: Cross,
        inp: &BlockInputs<'_>,
        extra: Option<(Var, Var)>,
        queries: Option<&QueryRows<'_>>,
    ) -> Result<BlockOutput> {
        let (d, h, eps) = (self.cfg.dim, self.cfg.heads, self.cfg.eps);
        let xs = expect_rank(g, "DitBlock", "x", x, 3)?;
        let es = expect_rank(g, "DitBlock", "e", e, 4)?;
        if es[0] != xs[0] || (es[1] != xs[1] && es[1] != 1) || es[2] != 6 || es[3] != d || xs[2] != d {
            return Err(super::error::shape_err("DitBlock", "e", format!("[{}, {} or 1, 6, {d}]", xs[0], xs[1]), &es));
        }
        let m = g.param(store, self.modulation)?;
        // self-attention
        let hmod = g.adaln_modulate(x, e, m, 0, eps)?;
        let mut ws = [x; 3];
        let mut bs = [x; 3];
        for i in 0..3 {
            ws[i] = g.param(store, self.sa[i].weight)?;
            bs[i] = g.param(store, self.sa[i].bias)?;
        }
        let [q, k, v] = g.linear3(hmod, ws, bs)?;
        let wq = g.param(store, self.sa_norm_q)?;
        let q = g.rms_norm(q, Some(wq), eps)?;
        let wk = g.param(store, self.sa_norm_k)?;
        let k = g.rms_norm(k, Some(wk), eps)?;
        let (k_pre, v_own) = (k, v);
        // from here on, only the wanted rows (every row by default)
        let (x, e, q, q_rope, self_mask) = match queries {
            None => (x, e, q, inp.rope, inp.self_mask),
            Some(qr) => {
                if !matches!(inp.cross_mask, AttnMask::None) {
                    return Err(invalid("DitBlock", "query rows need an unmasked cross-attention"));
                }
                let rows = |g: &mut O, v: Var| gather_rows(g, v, qr.runs);
                // per-token modulation (a `[B, 1, …]` one broadcasts to any rows)
                let e = if es[1] != 1 { rows(g, e)? } else { e };
                (rows(g, x)?, e, rows(g, q)?, qr.rope, qr.self_mask)
            }
        };
        let q = g.rope(q, h, q_rope)?;
        let k = g.rope(k, h, inp.rope)?;
        let (k, v) = match extra {
            Some((ke, ve)) => (g.concat(&[k, ke], 1)?, g.concat(&[v, ve], 1)?),
            None => (k, v),
        };
        let a = g.attention(q, k, v, h, self_mask, None)?;
        let y = self.sa[3].forward(g, store, a)?;
        let x = g.adaln_gated_add(x, e, m, 2, y)?;
        // cross-attention
        let c = match self.norm3 {
            Some((w, b)) => {
                let w = g.param(store, w)?;
                let b = g.param(store, b)?;
                g.layer_norm(x, Some(w), Some(b), eps)?
            }
            None => x,
        };
        let q = self.ca[0].forward(g, store, c)?;
        let wq = g.param(store, self.ca_norm_q)?;
        let q = g.rms_norm(q, Some(wq), eps)?;
        let (k, v) = match cross {
            Cross::Context(context) => self.cross_kv(g, store, context)?,
            Cross::Cached { k, v } => (k, v),
        };
        let a = g.attention(q, k, v, h, inp.cross_mask, None)?;
        let y = self.ca[3].forward(g, store, a)?;
        let x = g.add(x, y)?;
        // FFN
        let hmod = g.adaln_modulate(x, e, m, 3, eps)?;
        let f = self.ffn0.forward(g, store, hmod)?;
        let f = g.gelu_tanh(f)?;
        let f = self.ffn2.forward(g, store, f)?;
        let x = g.adaln_gated_add(x, e, m, 5, f)?;
        Ok(BlockOutput { x, k: k_pre, v: v_own })
    }

    /// The parameter ids in a fixed order (for GPU upload).
    pub fn param_ids(&self) -> Vec<ParamId> {
        let mut v = vec![self.modulation];
        for l in &self.sa {
            v.extend([l.weight, l.bias]);
        }
        v.extend([self.sa_norm_q, self.sa_norm_k]);
        if let Some((w, b)) = self.norm3 {
            v.extend([w, b]);
        }
        for l in &self.ca {
            v.extend([l.weight, l.bias]);
        }
        v.extend([self.ca_norm_q, self.ca_norm_k, self.ffn0.weight, self.ffn0.bias, self.ffn2.weight, self.ffn2.bias]);
        v
    }
}

/// Sizes of a [`DitStack`].
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DitStackConfig {
    /// Input/output channels `Cin` per token.
    pub in_dim: usize,
    /// Block sizes (width, heads, FFN, context width, eps).
    pub block: DitBlockConfig,
    /// Number of blocks `L`.
    pub layers: usize,
    /// Sinusoidal timestep-embedding width.
    pub freq_dim: usize,
}

impl DitStackConfig {
    /// The tiny size of the parity fixture.
    pub fn tiny() -> Self {
        Self {
            in_dim: 8,
            block: DitBlockConfig { dim: 24, heads: 2, ffn_dim: 48, context_dim: 24, eps: 1e-6, cross_attn_norm: true },
            layers: 2,
            freq_dim: 16,
        }
    }

    /// The benchmark reference: width 384, 6 heads, 8 layers, MLP ratio 4.
    pub fn bench() -> Self {
        Self {
            in_dim: 48,
            block: DitBlockConfig {
                dim: 384,
                heads: 6,
                ffn_dim: 1536,
                context_dim: 384,
                eps: 1e-6,
                cross_attn_norm: true,
            },
            layers: 8,
            freq_dim: 256,
        }
    }
}

/// Wan's timestep path: sinusoidal embedding → `time_embedding` (Linear, SiLU, Linear) → `e`,
/// and `time_projection` (SiLU, Linear) → the 6 adaLN vectors `e6`.
#[derive(Clone, Debug)]
pub struct TimeEmbedding {
    /// Width `D`.
    pub dim: usize,
    /// Sinusoidal width `Cf`.
    pub freq_dim: usize,
    time0: LinearIds,
    time2: LinearIds,
    proj: LinearIds,
}

impl TimeEmbedding {
    /// Register `time_embedding.{0,2}` and `time_projection.1`.
    pub fn init(store: &mut ParamStore, dim: usize, freq_dim: usize, rng: &mut Rng) -> Result<Self> {
        Ok(Self {
            dim,
            freq_dim,
            time0: LinearIds::init(store, "time_embedding.0", freq_dim, dim, rng)?,
            time2: LinearIds::init(store, "time_embedding.2", dim, dim, rng)?,
            proj: LinearIds::init(store, "time_projection.1", dim, 6 * dim, rng)?,
        })
    }

    /// Per-token adaLN inputs: `(e [B, T, D], e6 [B, T, 6, D])` from timesteps `t [B·T]`
    /// (Wan's scale: σ·1000).
    pub fn forward<O: ForwardOps + ?Sized>(
        &self,
        g: &mut O,
        store: &ParamStore,
        t: &[f32],
        b: usize,
        tt: usize,
    ) -> Result<(Var, Var)> {
        if t.len() != b * tt {
            return Err(super::error::shape_err("TimeEmbedding", "t", format!("[{b}, {tt}]"), &[t.len()]));
        }
        // tokens share few distinct timesteps (one per block): run the MLP on the distinct
        // values and gather the rows (exact; the gather's backward sums the gradients)
        let mut distinct: Vec<f32> = Vec::new();
        let mut index = std::collections::HashMap::new();
        let ids: Vec<usize> = t
            .iter()
            .map(|v| {
                *index.entry(v.to_bits()).or_insert_with(|| {
                    distinct.push(*v);
                    distinct.len() - 1
                })
            })
            .collect();
        if distinct.len() * 2 > t.len() {
            let sin = timestep_embedding(t, self.freq_dim)?.reshape(&[b, tt, self.freq_dim])?;
            let sin = g.constant("timestep_embedding", sin)?;
            let (e, e6) = self.mlp(g, store, sin)?;
            let e6 = g.reshape(e6, &[b, tt, 6, self.dim])?;
            return Ok((e, e6));
        }
        let sin = timestep_embedding(&distinct, self.freq_dim)?;
        let sin = g.constant("timestep_embedding", sin)?;
        let (e, e6) = self.mlp(g, store, sin)?;
        let e = g.embedding(e, &ids, &[b, tt])?;
        let e6 = g.embedding(e6, &ids, &[b, tt])?;
        let e6 = g.reshape(e6, &[b, tt, 6, self.dim])?;
        Ok((e, e6))
    }

    fn mlp<O: ForwardOps + ?Sized>(&self, g: &mut O, store: &ParamStore, sin: Var) -> Result<(Var, Var)> {
        let e = self.time0.forward(g, store, sin)?;
        let e = g.silu(e)?;
        let e = self.time2.forward(g, store, e)?;
        let s = g.silu(e)?;
        let e6 = self.proj.forward(g, store, s)?;
        Ok((e, e6))
    }
}

/// Wan's output head: `Linear(LN(x)·(1 + m1 + e) + m0 + e)` with a learned `[1, 2, D]`
/// modulation added to the time embedding `e` (`{prefix}.modulation`, `{prefix}.head`).
#[derive(Clone, Debug)]
pub struct ModulatedHead {
    dim: usize,
    eps: f32,
    modulation: ParamId,
    head: LinearIds,
}

impl ModulatedHead {
    /// Register `{prefix}.modulation [1, 2, D]` and `{prefix}.head` (D → `out`).
    pub fn init(store: &mut ParamStore, prefix: &str, dim: usize, out: usize, eps: f32, rng: &mut Rng) -> Result<Self> {
        let modulation =
            store.add(&format!("{prefix}.modulation"), Tensor::randn(&[1, 2, dim], 1.0 / (dim as f32).sqrt(), rng))?;
        let head = LinearIds::init(store, &format!("{prefix}.head"), dim, out, rng)?;
        Ok(Self { dim, eps, modulation, head })
    }

    /// # Shapes
    /// `h: [B, T, D]`, `e: [B, T, D]` → `[B, T, out]`.
    pub fn forward<O: ForwardOps + ?Sized>(&self, g: &mut O, store: &ParamStore, h: Var, e: Var) -> Result<Var> {
        let s = expect_rank(g, "ModulatedHead", "h", h, 3)?;
        let (b, tt, d) = (s[0], s[1], self.dim);
        let hm = g.param(store, self.modulation)?;
        let hm = g.reshape(hm, &[1, 1, 2, d])?;
        let e4 = g.reshape(e, &[b, tt, 1, d])?;
        let em = g.add(hm, e4)?;
        let shift = g.narrow(em, 2, 0, 1)?;
        let shift = g.reshape(shift, &[b, tt, d])?;
        let scale = g.narrow(em, 2, 1, 1)?;
        let scale = g.reshape(scale, &[b, tt, d])?;
        let n = g.layer_norm(h, None, None, self.eps)?;
        let n = g.modulate(n, shift, scale)?;
        self.head.forward(g, store, n)
    }
}

/// Two linears with a tanh-GELU between (`{prefix}.0`, `{prefix}.2`, as Wan's
/// `text_embedding`).
#[derive(Clone, Debug)]
pub struct Mlp {
    l0: LinearIds,
    l2: LinearIds,
}

impl Mlp {
    /// Register `{prefix}.0` (din → dout) and `{prefix}.2` (dout → dout).
    pub fn init(store: &mut ParamStore, prefix: &str, din: usize, dout: usize, rng: &mut Rng) -> Result<Self> {
        Ok(Self {
            l0: LinearIds::init(store, &format!("{prefix}.0"), din, dout, rng)?,
            l2: LinearIds::init(store, &format!("{prefix}.2"), dout, dout, rng)?,
        })
    }

    /// `x: [.., din]` → `[.., dout]`.
    pub fn forward<O: ForwardOps + ?Sized>(&self, g: &mut O, store: &ParamStore, x: Var) -> Result<Var> {
        let h = self.l0.forward(g, store, x)?;
        let h = g.gelu_tanh(h)?;
        self.l2.forward(g, store, h)
    }
}

/// A stack of DiT blocks with Wan's embeddings and head: patch embedding (a linear here),
/// per-token timestep embedding → adaLN projection, `L` blocks, modulated head.
#[derive(Clone, Debug)]
pub struct DitStack {
    /// Sizes.
    pub cfg: DitStackConfig,
    patch: LinearIds,
    time: TimeEmbedding,
    /// The blocks.
    pub blocks: Vec<DitBlock>,
    head: ModulatedHead,
}

impl DitStack {
    /// Register all parameters (names as in Wan checkpoints).
    pub fn init(store: &mut ParamStore, cfg: DitStackConfig, rng: &mut Rng) -> Result<Self> {
        let d = cfg.block.dim;
        let patch = LinearIds::init(store, "patch_embedding", cfg.in_dim, d, rng)?;
        let time = TimeEmbedding::init(store, d, cfg.freq_dim, rng)?;
        let blocks = (0..cfg.layers)
            .map(|i| DitBlock::init(store, &format!("blocks.{i}"), cfg.block, rng))
            .collect::<Result<Vec<_>>>()?;
        let head = ModulatedHead::init(store, "head", d, cfg.in_dim, cfg.block.eps, rng)?;
        Ok(Self { cfg, patch, time, blocks, head })
    }

    /// Per-token adaLN inputs: `(e_emb [B, T, D], e6 [B, T, 6, D])` from timesteps `t [B, T]`.
    pub fn time_inputs<O: ForwardOps + ?Sized>(
        &self,
        g: &mut O,
        store: &ParamStore,
        t: &[f32],
        b: usize,
        tt: usize,
    ) -> Result<(Var, Var)> {
        self.time.forward(g, store, t, b, tt)
    }

    /// Full forward.
    ///
    /// # Shapes
    /// `x: [B, T, Cin]`, `t: [B·T]` per-token timesteps, `context: [B, Tc, C]` → `[B, T, Cin]`.
    pub fn forward<O: ForwardOps + ?Sized>(
        &self,
        g: &mut O,
        store: &ParamStore,
        x: Var,
        t: &[f32],
        context: Var,
        inp: &BlockInputs<'_>,
    ) -> Result<Var> {
        let s = expect_rank(g, "DitStack", "x", x, 3)?;
        let (b, tt) = (s[0], s[1]);
        let (e, e6) = self.time_inputs(g, store, t, b, tt)?;
        let mut h = self.patch.forward(g, store, x)?;
        for blk in &self.blocks {
            h = blk.forward(g, store, h, e6, context, inp)?;
        }
        self.head.forward(g, store, h, e)
    }
}
