//! The Fast head's convolutional stem: what the latest observation shows, as one feature.
//!
//! Patch tokens hand the tower raw pixels in 8×8 or 16×16 blocks; from a few dozen
//! demonstrations a transformer does not learn where a small object is in them. A small CNN
//! does — it is the perception of every image-based behaviour-cloning baseline — so the head
//! can run one over the newest frame of each view and add its feature to the state token, which
//! every action token attends to.
//!
//! Legend: `B` batch, `V` canvas views, `h × w` latent grid of one view, `Cr` latent channels
//! read (the last `Cr` of each cell), `C_i` the widths, `D` Fast width.
//!
//! ```text
//! x      = latest latent frame, view v: [Cr, h, w]    (the `patch` tokenizer's newest pixel
//!          frame when Cr = 3·sh·sw: a space-to-depth of the pixels)
//! f_0    = GELU(conv_0(x))        3×3, stride 1                       [B·V·h·w, C_0]
//! f_i    = GELU(conv_i(f_{i−1}))  3×3, stride 2, i ≥ 1                [B·V·h_i·w_i, C_i]
//! feat   = Linear(flatten of every view's last map)                   [B, 1, D]
//! tok    = Linear(f_t per cell)   (`tokens = true`)                   [B, V·h_t·w_t, D]
//!          t: the first layer whose map is the DiT token grid (h/ph × w/pw), added to the
//!          observation tokens' patch embeddings (same (view, row, column) order)
//! ```
//!
//! With the `mini-px` geometry (32×32 views, 8×8 cells of 4×4 pixels, `Cr = 48`) and the
//! default widths `[32, 64, 128]` the last map is 2×2×128 per view: the receptive field and
//! resolution of the four-layer stride-2 CNN of pixel behaviour cloning.
//!
//! # Decisions
//! * Convolutions are gathers and linears ([`super::conv`]): no new kernel, every backend.
//! * **Flatten, not pool.** The last map keeps where things are (a 2×2 or 4×4 grid per view);
//!   global pooling would discard it.
//! * **Tokens see local features too** (`tokens = true`): the global feature reaches the action
//!   tokens through the state token alone; with tokens, each observation token also carries the
//!   CNN's features of its own cells, so attention can pick *where* to look among features
//!   that already encode *what* is there.
//! * Parameters: `obs_conv.{i}.{weight [C_i, 9·C_{i−1}], bias [C_i]}` (`C_{−1} = Cr`),
//!   `obs_conv.proj.{weight [D, V·h_L·w_L·C_L], bias [D]}`, with tokens
//!   `obs_conv.tokens.{weight [D, C_t], bias [D]}`.

pub use crate::config::ConvStemConfig;
use crate::engine::blocks::ForwardOps;
use crate::engine::error::invalid;
use crate::engine::{ParamId, ParamStore, Result, Rng, Var};

use super::conv::{apply_linear, conv3x3, linear_params, out_side, LatentGrid};
use super::tokens::PatchGeometry;

/// The stem's parameters and grid.
#[derive(Clone, Debug)]
pub struct ConvStem {
    cfg: ConvStemConfig,
    grid: LatentGrid,
    layers: Vec<(ParamId, ParamId)>,
    proj: (ParamId, ParamId),
    /// With `tokens`: the layer whose map is the token grid, and its per-cell projection.
    tokens: Option<(usize, (ParamId, ParamId))>,
}

/// What the stem computes from one batch of observations.
#[derive(Clone, Copy, Debug)]
pub struct StemOutput {
    /// `[B, 1, D]`, added to the state token.
    pub feature: Var,
    /// `[B, V·h_t·w_t, D]`, added to the observation tokens (`tokens = true`).
    pub tokens: Option<Var>,
}

impl ConvStem {
    /// Register the parameters for `views` views of `geo`'s canvas, feature width `dim`.
    pub fn init(
        store: &mut ParamStore,
        cfg: ConvStemConfig,
        geo: &PatchGeometry,
        views: usize,
        dim: usize,
        rng: &mut Rng,
    ) -> Result<Self> {
        cfg.validate().map_err(|e| invalid("ConvStem", e))?;
        let grid = LatentGrid::new(geo, views, cfg.channels, "ConvStem")?;
        let mut layers = Vec::with_capacity(cfg.widths.len());
        let mut inp = grid.read();
        for (i, &c) in cfg.widths.iter().enumerate() {
            layers.push(linear_params(store, &format!("obs_conv.{i}"), c, 9 * inp, rng)?);
            inp = c;
        }
        let flat = views * Self::last_cells(&cfg, grid.rows, grid.cols) * inp;
        let proj = linear_params(store, "obs_conv.proj", dim, flat, rng)?;
        let tokens = match cfg.tokens {
            false => None,
            true => {
                let want = (grid.rows / geo.patch[0], grid.cols / geo.patch[1]);
                let layer = Self::sides(&cfg, grid.rows, grid.cols).position(|s| s == want).ok_or_else(|| {
                    invalid(
                        "ConvStem",
                        format!(
                            "tokens: no layer's map is the {}×{} token grid (cells {}×{}, widths {:?})",
                            want.0, want.1, grid.rows, grid.cols, cfg.widths
                        ),
                    )
                })?;
                Some((layer, linear_params(store, "obs_conv.tokens", dim, cfg.widths[layer], rng)?))
            }
        };
        Ok(Self { cfg, grid, layers, proj, tokens })
    }

    /// The map side after each layer (stride 1 first, 2 after).
    fn sides(cfg: &ConvStemConfig, rows: usize, cols: usize) -> impl Iterator<Item = (usize, usize)> + '_ {
        (0..cfg.widths.len()).scan((rows, cols), |s, i| {
            if i > 0 {
                *s = (out_side(s.0, 2), out_side(s.1, 2));
            }
            Some(*s)
        })
    }

    /// Cells of one view's last map (stride 1 first, 2 after).
    fn last_cells(cfg: &ConvStemConfig, rows: usize, cols: usize) -> usize {
        let (mut h, mut w) = (rows, cols);
        for _ in 1..cfg.widths.len() {
            (h, w) = (out_side(h, 2), out_side(w, 2));
        }
        h * w
    }

    /// The feature `[B, 1, D]` added to the state token, from the obs tokens `[B, To, Cz·P]`.
    pub fn forward<O: ForwardOps + ?Sized>(
        &self,
        g: &mut O,
        store: &ParamStore,
        tokens: &[f32],
        batch: usize,
    ) -> Result<Var> {
        Ok(self.forward_all(g, store, tokens, batch)?.feature)
    }

    /// The feature and, with `tokens`, the per-token features ([`StemOutput`]).
    pub fn forward_all<O: ForwardOps + ?Sized>(
        &self,
        g: &mut O,
        store: &ParamStore,
        tokens: &[f32],
        batch: usize,
    ) -> Result<StemOutput> {
        let maps = batch * self.grid.views;
        let (mut h, mut w) = (self.grid.rows, self.grid.cols);
        let first = self.layers.first().copied().ok_or_else(|| invalid("ConvStem", "no layers"))?;
        let cols = g.constant("conv_stem_im2col", self.grid.im2col(tokens, batch)?)?;
        let f = apply_linear(g, store, cols, first)?;
        let mut f = g.gelu_tanh(f)?;
        let mut per_token = None;
        for i in 0..self.layers.len() {
            if i > 0 {
                let y = conv3x3(g, store, f, self.cfg.widths[i - 1], (maps, h, w), 2, self.layers[i], "conv_stem_pad")?;
                (h, w) = (out_side(h, 2), out_side(w, 2));
                f = g.gelu_tanh(y)?;
            }
            if let Some((layer, weights)) = self.tokens.filter(|(l, _)| *l == i) {
                // rows (sample, view, y, x) = the observation tokens' canvas order
                let cells = g.reshape(f, &[batch, self.grid.views * h * w, self.cfg.widths[layer]])?;
                per_token = Some(apply_linear(g, store, cells, weights)?);
            }
        }
        let last = self.cfg.widths.last().copied().unwrap_or(0);
        let flat = g.reshape(f, &[batch, 1, self.grid.views * h * w * last])?;
        Ok(StemOutput { feature: apply_linear(g, store, flat, self.proj)?, tokens: per_token })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::engine::{Cpu, Graph};

    // 2 views of 4×4 cells, 2 channels, 2×2 patches
    fn geo() -> PatchGeometry {
        PatchGeometry { channels: 2, height: 8, width: 4, patch: [2, 2] }
    }

    #[test]
    fn the_stem_equals_its_convolutions_written_out() {
        let mut store = ParamStore::new();
        let cfg = ConvStemConfig { widths: vec![3, 2], channels: 1, tokens: false };
        let stem = ConvStem::init(&mut store, cfg, &geo(), 2, 5, &mut Rng::new(4)).unwrap();
        // last map: 2×2 per view, 2 channels → proj reads 2·4·2
        assert_eq!(store.value(stem.proj.0).unwrap().shape(), &[5, 16]);
        let n = 2 * 8 * 4;
        let frame: Vec<f32> = (0..n).map(|i| ((i * 37) % 11) as f32 / 11.0 - 0.4).collect();
        let mut toks = Vec::new();
        geo().patchify(&frame, 1, 0..1, &mut toks).unwrap();
        let cpu = Cpu::new(1);
        let mut g = Graph::no_grad(&cpu);
        let out = stem.forward(&mut g, &store, &toks, 1).unwrap();
        let got = g.value(out).unwrap().to_vec();
        // by hand: channel 1 of the frame (the last one), per view a 4×4 map
        let val = |id: ParamId| store.value(id).unwrap().to_vec();
        let gelu = |x: f32| 0.5 * x * (1.0 + (0.797_884_6 * (x + 0.044715 * x * x * x)).tanh());
        let x = |v: usize, y: isize, xx: isize| -> f32 {
            if y < 0 || xx < 0 || y >= 4 || xx >= 4 {
                0.0
            } else {
                frame[n / 2 + (v * 4 + y as usize) * 4 + xx as usize]
            }
        };
        let (w0, b0, w1, b1) =
            (val(stem.layers[0].0), val(stem.layers[0].1), val(stem.layers[1].0), val(stem.layers[1].1));
        let taps = crate::models::conv::TAPS;
        let mut flat = Vec::new();
        for v in 0..2 {
            let f0 = |y: isize, xx: isize, o: usize| -> f32 {
                if y < 0 || xx < 0 || y >= 4 || xx >= 4 {
                    return 0.0;
                }
                gelu(
                    b0[o]
                        + taps
                            .iter()
                            .enumerate()
                            .map(|(t, (dy, dx))| w0[o * 9 + t] * x(v, y + dy, xx + dx))
                            .sum::<f32>(),
                )
            };
            for oy in 0..2isize {
                for ox in 0..2isize {
                    for o in 0..2 {
                        let s: f32 = taps
                            .iter()
                            .enumerate()
                            .map(|(t, (dy, dx))| {
                                (0..3).map(|c| w1[o * 27 + t * 3 + c] * f0(2 * oy + dy, 2 * ox + dx, c)).sum::<f32>()
                            })
                            .sum();
                        flat.push(gelu(b1[o] + s));
                    }
                }
            }
        }
        let (wp, bp) = (val(stem.proj.0), val(stem.proj.1));
        for (o, g) in got.iter().enumerate() {
            let want = bp[o] + (0..16).map(|i| wp[o * 16 + i] * flat[i]).sum::<f32>();
            assert!((g - want).abs() < 1e-5, "feature {o}: {g} vs {want}");
        }
    }

    #[test]
    fn a_stem_without_layers_or_reading_too_many_channels_is_refused() {
        let none = ConvStemConfig { widths: vec![], channels: 0, tokens: false };
        assert!(ConvStem::init(&mut ParamStore::new(), none, &geo(), 2, 5, &mut Rng::new(0)).is_err());
        let wide = ConvStemConfig { widths: vec![4], channels: 3, tokens: false };
        assert!(ConvStem::init(&mut ParamStore::new(), wide, &geo(), 2, 5, &mut Rng::new(0)).is_err());
        // 4×4 cells of 2×2 patches: a 2×2 token grid; one stride-1 layer never reaches it
        let off_grid = ConvStemConfig { widths: vec![4], channels: 1, tokens: true };
        let e = ConvStem::init(&mut ParamStore::new(), off_grid, &geo(), 2, 5, &mut Rng::new(0)).unwrap_err();
        assert!(e.to_string().contains("token grid"), "{e}");
    }
}
