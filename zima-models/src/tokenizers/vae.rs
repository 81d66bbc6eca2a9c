//! `CausalVae`: a small learned causal video autoencoder on the engine's autodiff tape.
//!
//! Legend: `B` batch, `T` pixel frames, `T' = 1 + (T − 1)/st` latent frames, `H×W` pixels,
//! `s` spatial stride (4, 8 or 16), `h = H/s`, `w = W/s`, `N = h·w` latent cells per frame,
//! `P = 3·st·s·s` values of one space-time patch, `D` hidden width, `K` causal temporal kernel
//! (latent frames seen by one mixing step), `F = 2·D` mixing MLP width, `C` latent channels.
//!
//! # Architecture
//! The engine has no convolution, so a strided space-time convolution with kernel = stride is
//! written as *patchify + linear* (the same patch layout as
//! [`PatchTokenizer`](super::PatchTokenizer): frame 0 repeated into its `st` slots, value order
//! `((dt·3 + ch)·s + dy)·s + dx`), followed by a residual **causal temporal mix**: each latent
//! frame sees itself and the `K − 1` previous latent frames of the same cell (shifted copies via
//! `narrow`/`concat`, zeros before frame 0), like a causal 1-D convolution over latent time.
//! ```text
//! encoder:  x  = patchify(video)                               [B, T', N, P]
//!           h  = gelu(encoder.patch(x))                        [B, T', N, D]
//!           u  = encoder.norm_mix(h)                           (LayerNorm, affine)
//!           h  = h + encoder.mix.1(gelu(encoder.mix.0(u_t ‖ u_{t−1} ‖ … ‖ u_{t−K+1})))
//!           z  = encoder.out(encoder.norm_out(h))              [B, T', N, C] → [B, C, T', h, w]
//! decoder:  h  = gelu(decoder.inp(z))                          [B, T', N, D]
//!           h  = h + decoder.mix.1(gelu(decoder.mix.0(… causal, as above …)))
//!           x̂  = decoder.out(decoder.norm_out(h))              [B, T', N, P]
//!           video = unpatchify(x̂)   frame 0 = mean of its st slots   [B, T, 3, H, W]
//! ```
//! `mix.0.weight` is `[F, K·D]`; its columns `k·D..(k+1)·D` act on latent frame `t − k`.
//!
//! # Decisions
//! * **Causality**: latent frame `t` depends only on pixel frames `≤ t·st` (its last frame),
//!   and decoded frames of latent frame `t` only on latents `≤ t` — tested bit for bit.
//! * **No spatial mixing**: a latent cell sees only its own `s×s` patch (receptive field = one
//!   patch). This keeps the three canvas views independent (a padded view never leaks into
//!   another view's latents) at the price of a weaker autoencoder; enough for the workstation
//!   sizes, and the `Tokenizer` trait lets a stronger VAE (Wan2.2) plug in.
//! * Parameters live in the VAE's own [`ParamStore`] under `encoder.*` / `decoder.*`;
//!   [`CausalVae::encode_graph`] / [`CausalVae::decode_graph`] run on a caller's [`Graph`] so
//!   zima-train can train with [`CausalVae::reconstruction_loss`] + `backward` + AdamW. The
//!   `Tokenizer` methods run on [`Graph::no_grad`].
//! * Checkpoints are safetensors (f32) with metadata `format = "zima.causal_vae.v1"` and
//!   `config` = the [`VaeConfig`] as JSON; loading is strict (missing, unused or mis-shaped keys
//!   are errors naming the key) and checks the config.

use std::path::Path;

use serde::{Deserialize, Serialize};
use zima_core::model::{ModelError, Tokenizer};
use zima_core::Array;

use crate::config::VideoConfig;
use crate::engine::blocks::LinearIds;

use crate::engine::error::shape_err;
use crate::engine::io::{load_safetensors, TensorFile};
use crate::engine::{Cpu, Graph, ParamId, ParamStore, Rng, Tensor, Var};

use super::{array_to_tensor, check_finite, check_latents, check_video, model_err, tensor_to_array};

/// Metadata value of `format` in a VAE checkpoint.
pub const VAE_FORMAT: &str = "zima.causal_vae.v1";

/// Sizes of a [`CausalVae`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VaeConfig {
    /// Temporal stride `st` (4 in the presets; any value ≥ 1 works).
    pub temporal_stride: usize,
    /// Spatial stride `s` in both directions: 4, 8 or 16.
    pub spatial_stride: usize,
    /// Latent channels `C`.
    pub latent_channels: usize,
    /// Hidden width `D` of the per-patch MLPs.
    pub hidden: usize,
    /// Causal temporal kernel `K ≥ 1` (latent frames seen by one mixing step).
    pub temporal_kernel: usize,
    /// LayerNorm epsilon.
    pub eps: f32,
}

impl VaeConfig {
    /// Test-sized: stride 4×8×8, 4 latent channels (as `Config::tiny`), hidden 32, K = 2.
    pub fn tiny() -> Self {
        Self { temporal_stride: 4, spatial_stride: 8, latent_channels: 4, hidden: 32, temporal_kernel: 2, eps: 1e-6 }
    }

    /// Workstation-sized: stride 4×8×8, 16 latent channels (as `Config::small`), hidden 256,
    /// K = 3 (≈ 1.46M parameters).
    pub fn small() -> Self {
        Self { temporal_stride: 4, spatial_stride: 8, latent_channels: 16, hidden: 256, temporal_kernel: 3, eps: 1e-6 }
    }

    /// The strides and latent channels of a model's [`VideoConfig`] with the given hidden
    /// width and `K = 3`. Errors unless the spatial strides are equal and 4, 8 or 16.
    pub fn for_video(video: &VideoConfig, hidden: usize) -> Result<Self, ModelError> {
        let [st, sh, sw] = video.stride;
        if sh != sw {
            return Err(ModelError::Invalid {
                model: "causal_vae".into(),
                message: format!("video.stride: height and width strides must agree, got {sh}×{sw}"),
            });
        }
        let cfg = Self {
            temporal_stride: st,
            spatial_stride: sh,
            latent_channels: video.latent_channels,
            hidden,
            temporal_kernel: 3,
            eps: 1e-6,
        };
        cfg.validate()?;
        Ok(cfg)
    }

    /// Values of one space-time patch `P = 3·st·s·s`.
    pub fn patch_values(&self) -> usize {
        3 * self.temporal_stride * self.spatial_stride * self.spatial_stride
    }

    /// Checks every constraint, naming the field.
    pub fn validate(&self) -> Result<(), ModelError> {
        let bad = |field: &str, expected: &str, got: String| ModelError::Invalid {
            model: "causal_vae".into(),
            message: format!("config `{field}`: expected {expected}, got {got}"),
        };
        for (k, v) in [
            ("temporal_stride", self.temporal_stride),
            ("latent_channels", self.latent_channels),
            ("hidden", self.hidden),
            ("temporal_kernel", self.temporal_kernel),
        ] {
            if v == 0 {
                return Err(bad(k, "a positive integer", "0".into()));
            }
        }
        if ![4, 8, 16].contains(&self.spatial_stride) {
            return Err(bad("spatial_stride", "4, 8 or 16", self.spatial_stride.to_string()));
        }
        if !(self.eps.is_finite() && self.eps > 0.0) {
            return Err(bad("eps", "a positive finite number", self.eps.to_string()));
        }
        Ok(())
    }
}

/// LayerNorm parameters `(weight [D], bias [D])`.
#[derive(Clone, Copy, Debug)]
struct NormIds {
    weight: ParamId,
    bias: ParamId,
}

impl NormIds {
    fn init(store: &mut ParamStore, name: &str, d: usize) -> crate::engine::Result<Self> {
        let weight = store.add(&format!("{name}.weight"), Tensor::ones(&[d]))?;
        let bias = store.add(&format!("{name}.bias"), Tensor::zeros(&[d]))?;
        store.set_decay(weight, false)?;
        store.set_decay(bias, false)?;
        Ok(Self { weight, bias })
    }

    fn forward(&self, g: &mut Graph, store: &ParamStore, x: Var, eps: f32) -> crate::engine::Result<Var> {
        let w = g.param(store, self.weight)?;
        let b = g.param(store, self.bias)?;
        g.layer_norm(x, Some(w), Some(b), eps)
    }
}

/// The residual causal temporal mixing block (`{prefix}.norm_mix`, `{prefix}.mix.{0,2}`).
#[derive(Clone, Copy, Debug)]
struct CausalMix {
    norm: NormIds,
    mix0: LinearIds,
    mix1: LinearIds,
}

impl CausalMix {
    fn init(store: &mut ParamStore, prefix: &str, d: usize, k: usize, rng: &mut Rng) -> crate::engine::Result<Self> {
        Ok(Self {
            norm: NormIds::init(store, &format!("{prefix}.norm_mix"), d)?,
            mix0: LinearIds::init(store, &format!("{prefix}.mix.0"), k * d, 2 * d, rng)?,
            mix1: LinearIds::init(store, &format!("{prefix}.mix.1"), 2 * d, d, rng)?,
        })
    }

    /// `h + mix.1(gelu(mix.0(u_t ‖ … ‖ u_{t−K+1})))`, `u = LN(h)`.
    ///
    /// # Shapes
    /// `h: [B, T', N, D]` → `[B, T', N, D]`.
    fn forward(&self, g: &mut Graph, store: &ParamStore, h: Var, k: usize, eps: f32) -> crate::engine::Result<Var> {
        let s = g.value(h)?.shape().to_vec();
        let (b, tl, n, d) = (s[0], s[1], s[2], s[3]);
        let u = self.norm.forward(g, store, h, eps)?;
        let mut parts = Vec::with_capacity(k);
        for lag in 0..k {
            let part = if lag == 0 {
                u
            } else if lag >= tl {
                g.constant("causal_pad", Tensor::zeros(&[b, tl, n, d]))?
            } else {
                let pad = g.constant("causal_pad", Tensor::zeros(&[b, lag, n, d]))?;
                let past = g.narrow(u, 1, 0, tl - lag)?;
                g.concat(&[pad, past], 1)?
            };
            parts.push(part);
        }
        let m = if k == 1 { u } else { g.concat(&parts, -1)? };
        let m = self.mix0.forward(g, store, m)?;
        let m = g.gelu_tanh(m)?;
        let m = self.mix1.forward(g, store, m)?;
        g.add(h, m)
    }
}

/// A small learned causal video autoencoder (see the [module docs](self)).
#[derive(Debug)]
pub struct CausalVae {
    cfg: VaeConfig,
    store: ParamStore,
    enc_patch: LinearIds,
    enc_mix: CausalMix,
    enc_norm_out: NormIds,
    enc_out: LinearIds,
    dec_inp: LinearIds,
    dec_mix: CausalMix,
    dec_norm_out: NormIds,
    dec_out: LinearIds,
    cpu: Cpu,
    name: String,
}

const NAME: &str = "causal_vae";

impl CausalVae {
    /// A VAE with freshly initialised parameters (deterministic for a given `seed`).
    pub fn new(cfg: VaeConfig, seed: u64) -> Result<Self, ModelError> {
        cfg.validate()?;
        let mut store = ParamStore::new();
        let mut rng = Rng::new(seed);
        let (d, c, p, k) = (cfg.hidden, cfg.latent_channels, cfg.patch_values(), cfg.temporal_kernel);
        let e = |e| model_err(NAME, e);
        let enc_patch = LinearIds::init(&mut store, "encoder.patch", p, d, &mut rng).map_err(e)?;
        let enc_mix = CausalMix::init(&mut store, "encoder", d, k, &mut rng).map_err(e)?;
        let enc_norm_out = NormIds::init(&mut store, "encoder.norm_out", d).map_err(e)?;
        let enc_out = LinearIds::init(&mut store, "encoder.out", d, c, &mut rng).map_err(e)?;
        let dec_inp = LinearIds::init(&mut store, "decoder.inp", c, d, &mut rng).map_err(e)?;
        let dec_mix = CausalMix::init(&mut store, "decoder", d, k, &mut rng).map_err(e)?;
        let dec_norm_out = NormIds::init(&mut store, "decoder.norm_out", d).map_err(e)?;
        let dec_out = LinearIds::init(&mut store, "decoder.out", d, p, &mut rng).map_err(e)?;
        Ok(Self {
            cfg,
            store,
            enc_patch,
            enc_mix,
            enc_norm_out,
            enc_out,
            dec_inp,
            dec_mix,
            dec_norm_out,
            dec_out,
            cpu: Cpu::default(),
            name: NAME.to_string(),
        })
    }

    /// Run on `threads` CPU threads (one: every kernel on the calling thread, see
    /// [`Cpu::scope`]); the default is rayon's pool.
    pub fn set_threads(&mut self, threads: usize) {
        self.cpu = Cpu::new(threads);
    }

    /// The sizes.
    pub fn config(&self) -> &VaeConfig {
        &self.cfg
    }

    /// The parameters (`encoder.*`, `decoder.*`).
    pub fn store(&self) -> &ParamStore {
        &self.store
    }

    /// The parameters, mutably (optimiser steps, freezing).
    pub fn store_mut(&mut self) -> &mut ParamStore {
        &mut self.store
    }

    /// The CPU device the `Tokenizer` methods run on.
    pub fn cpu(&self) -> &Cpu {
        &self.cpu
    }

    /// Latent frames `T'` of a video of `frames = 1 + st·n` frames.
    fn latent_len(&self, frames: usize) -> usize {
        1 + (frames - 1) / self.cfg.temporal_stride
    }

    /// Encodes a batch of videos on `g` (records the tape when `g` does).
    ///
    /// # Shapes
    /// `video: [B, T, 3, H, W]` (`T = 1 + st·n`, `H`, `W` multiples of `s`) →
    /// `[B, C, T', h, w]`.
    pub fn encode_graph(&self, g: &mut Graph, video: Var) -> crate::engine::Result<Var> {
        let (st, s) = (self.cfg.temporal_stride, self.cfg.spatial_stride);
        let vs = g.value(video)?.shape().to_vec();
        let ok = vs.len() == 5
            && vs[0] > 0
            && vs[1] > 0
            && (vs[1] - 1) % st == 0
            && vs[2] == 3
            && vs[3] > 0
            && vs[4] > 0
            && vs[3] % s == 0
            && vs[4] % s == 0;
        if !ok {
            return Err(shape_err(
                "CausalVae::encode_graph",
                "video",
                format!("[B, T, 3, H, W] with T = 1 + {st}·n and H, W multiples of {s}"),
                &vs,
            ));
        }
        let (b, t, hh, ww) = (vs[0], vs[1], vs[3], vs[4]);
        let (tl, hl, wl) = (self.latent_len(t), hh / s, ww / s);
        let (n, p, c) = (hl * wl, self.cfg.patch_values(), self.cfg.latent_channels);
        // patchify: frame 0 repeated into its st slots, then [B, T', N, P]
        let f0 = g.narrow(video, 1, 0, 1)?;
        let mut frames = vec![f0; st];
        if t > 1 {
            frames.push(g.narrow(video, 1, 1, t - 1)?);
        }
        let all = g.concat(&frames, 1)?; // [B, T'·st, 3, H, W]
        let x = g.reshape(all, &[b, tl, st, 3, hl, s, wl, s])?;
        let x = g.permute(x, &[0, 1, 4, 6, 2, 3, 5, 7])?; // [B, T', h, w, st, 3, s, s]
        let x = g.reshape(x, &[b, tl, n, p])?;
        // per-patch MLP + causal temporal mix
        let h = self.enc_patch.forward(g, &self.store, x)?;
        let h = g.gelu_tanh(h)?;
        let h = self.enc_mix.forward(g, &self.store, h, self.cfg.temporal_kernel, self.cfg.eps)?;
        let h = self.enc_norm_out.forward(g, &self.store, h, self.cfg.eps)?;
        let z = self.enc_out.forward(g, &self.store, h)?; // [B, T', N, C]
        let z = g.reshape(z, &[b, tl, hl, wl, c])?;
        g.permute(z, &[0, 4, 1, 2, 3])
    }

    /// Decodes a batch of latents on `g`.
    ///
    /// # Shapes
    /// `z: [B, C, T', h, w]` → `[B, 1 + (T' − 1)·st, 3, h·s, w·s]`.
    pub fn decode_graph(&self, g: &mut Graph, z: Var) -> crate::engine::Result<Var> {
        let (st, s, c) = (self.cfg.temporal_stride, self.cfg.spatial_stride, self.cfg.latent_channels);
        let zs = g.value(z)?.shape().to_vec();
        if zs.len() != 5 || zs[1] != c || zs.contains(&0) {
            return Err(shape_err(
                "CausalVae::decode_graph",
                "latents",
                format!("[B, {c}, T', h, w] with every dim > 0"),
                &zs,
            ));
        }
        let (b, tl, hl, wl) = (zs[0], zs[2], zs[3], zs[4]);
        let n = hl * wl;
        let x = g.permute(z, &[0, 2, 3, 4, 1])?; // [B, T', h, w, C]
        let x = g.reshape(x, &[b, tl, n, c])?;
        let h = self.dec_inp.forward(g, &self.store, x)?;
        let h = g.gelu_tanh(h)?;
        let h = self.dec_mix.forward(g, &self.store, h, self.cfg.temporal_kernel, self.cfg.eps)?;
        let h = self.dec_norm_out.forward(g, &self.store, h, self.cfg.eps)?;
        let y = self.dec_out.forward(g, &self.store, h)?; // [B, T', N, P]
                                                          // unpatchify
        let y = g.reshape(y, &[b, tl, hl, wl, st, 3, s, s])?;
        let first = g.narrow(y, 1, 0, 1)?;
        let first = g.mean(first, 4, true)?; // [B, 1, h, w, 1, 3, s, s]
        let first = g.permute(first, &[0, 1, 4, 5, 2, 6, 3, 7])?;
        let first = g.reshape(first, &[b, 1, 3, hl * s, wl * s])?;
        if tl == 1 {
            return Ok(first);
        }
        let rest = g.narrow(y, 1, 1, tl - 1)?;
        let rest = g.permute(rest, &[0, 1, 4, 5, 2, 6, 3, 7])?; // [B, T'−1, st, 3, h, s, w, s]
        let rest = g.reshape(rest, &[b, (tl - 1) * st, 3, hl * s, wl * s])?;
        g.concat(&[first, rest], 1)
    }

    /// Mean squared reconstruction error `mean((decode(encode(x)) − x)²)`, a scalar on `g`.
    ///
    /// # Shapes
    /// `video: [B, T, 3, H, W]` → `[]`.
    pub fn reconstruction_loss(&self, g: &mut Graph, video: Var) -> crate::engine::Result<Var> {
        let z = self.encode_graph(g, video)?;
        let y = self.decode_graph(g, z)?;
        g.masked_mse(y, video, &Tensor::scalar(1.0))
    }

    /// Writes the parameters (f32) and the config to a safetensors file.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), ModelError> {
        crate::models::checkpoint::save_with_config(path.as_ref(), VAE_FORMAT, &self.cfg, &self.store)
            .map_err(|e| model_err(&self.name, e))
    }

    /// Reads a VAE from a safetensors file written by [`CausalVae::save`]: the config from the
    /// metadata, every parameter strictly by name and shape.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, ModelError> {
        let file = load_safetensors(path).map_err(|e| model_err(NAME, e))?;
        Self::from_file(&file)
    }

    /// A VAE from an already parsed safetensors file (see [`CausalVae::load`]).
    pub fn from_file(file: &TensorFile) -> Result<Self, ModelError> {
        let cfg = read_config(file)?;
        let mut vae = Self::new(cfg, 0)?;
        vae.store.load_from(file, false).map_err(|e| model_err(NAME, e))?;
        Ok(vae)
    }

    /// Replaces this VAE's parameters with a file's; the file's config must equal this one.
    /// Nothing changes on error.
    pub fn load_weights(&mut self, path: impl AsRef<Path>) -> Result<(), ModelError> {
        let file = load_safetensors(path).map_err(|e| model_err(NAME, e))?;
        let cfg = read_config(&file)?;
        if cfg != self.cfg {
            return Err(ModelError::Invalid {
                model: self.name.clone(),
                message: format!(
                    "safetensors `{}`: config {cfg:?} differs from this VAE's {:?}",
                    file.source, self.cfg
                ),
            });
        }
        self.store.load_from(&file, false).map_err(|e| model_err(&self.name, e))
    }
}

/// The [`VaeConfig`] in a checkpoint's metadata (format checked, validated).
fn read_config(file: &TensorFile) -> Result<VaeConfig, ModelError> {
    let cfg: VaeConfig = crate::models::checkpoint::config_from(file, VAE_FORMAT).map_err(|e| model_err(NAME, e))?;
    cfg.validate()?;
    Ok(cfg)
}

impl Tokenizer for CausalVae {
    fn name(&self) -> &str {
        &self.name
    }

    fn strides(&self) -> (usize, usize, usize) {
        let s = self.cfg.spatial_stride;
        (self.cfg.temporal_stride, s, s)
    }

    fn latent_channels(&self) -> usize {
        self.cfg.latent_channels
    }

    /// # Shapes
    /// `video: [T, 3, H, W]` → `[C, T', h, w]`.
    fn encode(&self, video: &Array) -> Result<Array, ModelError> {
        self.cpu.scope(|| self.encode_on_device(video))
    }

    /// # Shapes
    /// `latents: [C, T', h, w]` → `[1 + (T' − 1)·st, 3, h·s, w·s]`.
    fn decode(&self, latents: &Array) -> Result<Array, ModelError> {
        self.cpu.scope(|| self.decode_on_device(latents))
    }
}

impl CausalVae {
    /// [`Tokenizer::encode`] inside the device's [`Cpu::scope`].
    fn encode_on_device(&self, video: &Array) -> Result<Array, ModelError> {
        let (t, hh, ww) = check_video(&self.name, video.shape(), self.strides())?;
        check_finite(&self.name, "video", video)?;
        let e = |e| model_err(NAME, e);
        let x = array_to_tensor(&self.name, video)?.reshape(&[1, t, 3, hh, ww]).map_err(e)?;
        let mut g = Graph::no_grad(&self.cpu);
        let xv = g.constant("video", x).map_err(e)?;
        let z = self.encode_graph(&mut g, xv).map_err(e)?;
        let s = self.cfg.spatial_stride;
        let shape = [self.cfg.latent_channels, self.latent_len(t), hh / s, ww / s];
        let z = g.value(z).map_err(e)?.reshape(&shape).map_err(e)?;
        let out = tensor_to_array(&self.name, &z)?;
        check_finite(&self.name, "latents (output)", &out)?;
        Ok(out)
    }

    /// [`Tokenizer::decode`] inside the device's [`Cpu::scope`].
    fn decode_on_device(&self, latents: &Array) -> Result<Array, ModelError> {
        let c = self.cfg.latent_channels;
        let (tl, hl, wl) = check_latents(&self.name, latents.shape(), c)?;
        check_finite(&self.name, "latents", latents)?;
        let e = |e| model_err(NAME, e);
        let z = array_to_tensor(&self.name, latents)?.reshape(&[1, c, tl, hl, wl]).map_err(e)?;
        let mut g = Graph::no_grad(&self.cpu);
        let zv = g.constant("latents", z).map_err(e)?;
        let y = self.decode_graph(&mut g, zv).map_err(e)?;
        let (st, s) = (self.cfg.temporal_stride, self.cfg.spatial_stride);
        let shape = [1 + (tl - 1) * st, 3, hl * s, wl * s];
        let y = g.value(y).map_err(e)?.reshape(&shape).map_err(e)?;
        let out = tensor_to_array(&self.name, &y)?;
        check_finite(&self.name, "video (output)", &out)?;
        Ok(out)
    }
}
