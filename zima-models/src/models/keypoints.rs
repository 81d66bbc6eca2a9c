//! The Fast head's keypoint encoder: where things are in the latest observation, as numbers.
//!
//! A patch embedding hands the tower "what is in this patch"; a policy must also know *where*
//! a small object is, and learn it from a few dozen scenes. This encoder is the spatial-softmax
//! keypoint network of visuomotor policy learning (Levine et al. 2016): two 3×3 convolutions
//! over each view's latent grid, then, per output channel, a softmax over the grid's positions
//! and the expected position under it — `K` image points per view whose coordinates move with
//! what the channel responds to.
//!
//! Legend: `B` batch, `V` canvas views, `h × w` latent grid of one view, `Cz` latent channels,
//! `C1` hidden channels, `K` keypoints, `D` Fast width.
//!
//! ```text
//! x            = latest latent frame, view v: [Cr, h, w]  (zero-padded by 1 at the view's edges;
//!                its last Cr of the Cz channels, KeypointConfig::channels, all by default)
//! f1           = GELU(conv1(x))      3×3, stride 1                          [B·V·h·w, C1]
//! f2           = conv2(f1)           3×3, stride 1, zero padding            [B·V·h·w, K]
//! p[k, ·]      = softmax over the h·w positions of f2[·, k]                 [B·V, K, h·w]
//! kp[k]        = Σ_pos p[k, pos] · (x_pos, y_pos)   (coordinates in [−1, 1]) [B·V, K, 2]
//! feature      = Linear(kp of every view)                                   [B, 1, D]
//! ```
//!
//! The feature is added to the embedded state token, which every action token attends to.
//!
//! # Decisions
//! * **Convolutions as gathers and linears.** Each convolution is an im2col gather followed
//!   by one [`ForwardOps::linear`]: the first gathers from the constant latent (plain data
//!   preparation), the second with [`ForwardOps::embedding`] from `f1` plus one zero row (the
//!   padding), whose backward scatters the gradient back. No new kernel is needed, so the
//!   encoder runs wherever the tower runs.
//! * **Spatial softmax as attention.** Query `k` is the one-hot row `e_k`, the keys are `f2`'s
//!   rows and the values the positions' coordinates (padded to `K` columns): with scale 1,
//!   `softmax(e_k·f2ᵀ)·coords` is exactly the expected position of channel `k`.
//! * Every view is encoded, padded ones too (their latents are the constant pad value, so their
//!   keypoints are a constant the linear absorbs).
//! * **The newest frame alone, if asked.** A `patch` latent frame stacks `st` pixel frames;
//!   where things are *now* is in the last of them, so `channels = 3·sh·sw` reads it alone and
//!   cuts the first convolution, the encoder's cost, by `st` (the tokens keep all frames).
//! * Parameters: `obs_keypoints.conv1.{weight [C1, 9·Cr], bias [C1]}`,
//!   `obs_keypoints.conv2.{weight [K, 9·C1], bias [K]}`, `obs_keypoints.proj.{weight [D, V·2K],
//!   bias [D]}`; im2col columns are ordered (tap, channel), taps row-major over the 3×3 window.

pub use crate::config::KeypointConfig;
use crate::engine::blocks::ForwardOps;
use crate::engine::error::{invalid, shape_err};
use crate::engine::{AttnMask, ParamId, ParamStore, Result, Rng, Tensor, Var};

use super::tokens::PatchGeometry;

/// The encoder's parameters and grid.
#[derive(Clone, Debug)]
pub struct KeypointEncoder {
    cfg: KeypointConfig,
    views: usize,
    rows: usize,
    cols: usize,
    channels: usize,
    /// First channel of each cell the convolution reads (`channels − Cr`).
    first: usize,
    patch: [usize; 2],
    conv1: (ParamId, ParamId),
    conv2: (ParamId, ParamId),
    proj: (ParamId, ParamId),
}

/// Offsets of the 3×3 taps, row-major.
const TAPS: [(isize, isize); 9] = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 0), (0, 1), (1, -1), (1, 0), (1, 1)];

impl KeypointEncoder {
    /// Register the parameters: `views` views of `rows × cols` latent cells of `channels`
    /// channels each, feature width `dim`.
    pub fn init(
        store: &mut ParamStore,
        cfg: KeypointConfig,
        geo: &PatchGeometry,
        views: usize,
        dim: usize,
        rng: &mut Rng,
    ) -> Result<Self> {
        cfg.validate().map_err(|e| invalid("KeypointEncoder", e))?;
        let (channels, cols, [ph, pw]) = (geo.channels, geo.width, geo.patch);
        let rows = geo.height / views.max(1);
        if views == 0
            || rows == 0
            || cols == 0
            || channels == 0
            || rows * views != geo.height
            || rows % ph != 0
            || cols % pw != 0
        {
            return Err(invalid("KeypointEncoder", format!("grid of {views} views in {geo:?}")));
        }
        let mut lin = |name: &str, out: usize, inp: usize, rng: &mut Rng| -> Result<(ParamId, ParamId)> {
            let w = store.add(
                &format!("obs_keypoints.{name}.weight"),
                Tensor::randn(&[out, inp], 1.0 / (inp as f32).sqrt(), rng),
            )?;
            let b = store.add(&format!("obs_keypoints.{name}.bias"), Tensor::zeros(&[out]))?;
            Ok((w, b))
        };
        if cfg.channels > channels {
            return Err(invalid("KeypointEncoder", format!("reads {} of {channels} latent channels", cfg.channels)));
        }
        let read = if cfg.channels == 0 { channels } else { cfg.channels };
        let conv1 = lin("conv1", cfg.hidden, 9 * read, rng)?;
        let conv2 = lin("conv2", cfg.keypoints, 9 * cfg.hidden, rng)?;
        let proj = lin("proj", dim, views * 2 * cfg.keypoints, rng)?;
        Ok(Self { cfg, views, rows, cols, channels, first: channels - read, patch: geo.patch, conv1, conv2, proj })
    }

    /// Cells of one view.
    fn cells(&self) -> usize {
        self.rows * self.cols
    }

    /// im2col of the latest latent frame of each of `batch` samples, read from its patch
    /// tokens `[B, To, Cz·ph·pw]` (the [`PatchGeometry::patchify`] order: tokens row-major over
    /// the canvas, values (channel, dy, dx)); returns `[B·V·h·w, 9·Cr]` (the last `Cr` channels
    /// of each cell), zero outside each view.
    pub fn im2col(&self, tokens: &[f32], batch: usize) -> Result<Tensor> {
        let (v, h, w, c) = (self.views, self.rows, self.cols, self.channels);
        let (c0, cr) = (self.first, self.channels - self.first);
        let [ph, pw] = self.patch;
        let (tok_cols, tok_dim) = (w / pw, c * ph * pw);
        let frame = v * h * w * c;
        if tokens.len() != batch * frame {
            return Err(shape_err("KeypointEncoder", "obs tokens", format!("{batch}·{frame} values"), &[tokens.len()]));
        }
        let at = |f: &[f32], ch: usize, y: usize, x: usize| {
            let tok = (y / ph) * tok_cols + x / pw;
            f[tok * tok_dim + ch * ph * pw + (y % ph) * pw + x % pw]
        };
        let mut out = vec![0.0f32; batch * v * h * w * 9 * cr];
        let mut row = 0usize;
        for b in 0..batch {
            let f = &tokens[b * frame..(b + 1) * frame];
            for view in 0..v {
                for y in 0..h {
                    for x in 0..w {
                        let dst = &mut out[row * 9 * cr..(row + 1) * 9 * cr];
                        for (t, (dy, dx)) in TAPS.iter().enumerate() {
                            let (yy, xx) = (y as isize + dy, x as isize + dx);
                            if yy < 0 || xx < 0 || yy >= h as isize || xx >= w as isize {
                                continue;
                            }
                            let yy = view * h + yy as usize;
                            for ch in 0..cr {
                                dst[t * cr + ch] = at(f, c0 + ch, yy, xx as usize);
                            }
                        }
                        row += 1;
                    }
                }
            }
        }
        Tensor::from_vec(out, &[batch * v * h * w, 9 * cr])
    }

    /// Gather ids of the second convolution: for every cell its 9 neighbours' rows of
    /// `f1 [N, C1]`, or `N` (the appended zero row) outside the view.
    fn neighbour_ids(&self, batch: usize) -> Vec<usize> {
        let (v, h, w) = (self.views, self.rows, self.cols);
        let n = batch * v * h * w;
        let mut ids = Vec::with_capacity(n * 9);
        for bv in 0..batch * v {
            for y in 0..h {
                for x in 0..w {
                    for (dy, dx) in TAPS {
                        let (yy, xx) = (y as isize + dy, x as isize + dx);
                        ids.push(if yy < 0 || xx < 0 || yy >= h as isize || xx >= w as isize {
                            n
                        } else {
                            (bv * h + yy as usize) * w + xx as usize
                        });
                    }
                }
            }
        }
        ids
    }

    /// Cell centres in `[−1, 1]`, `[h·w, K]` (x, y in the first two columns, zeros after).
    fn coords(&self) -> Vec<f32> {
        let (h, w, k) = (self.rows, self.cols, self.cfg.keypoints);
        let mut c = vec![0.0f32; h * w * k];
        for y in 0..h {
            for x in 0..w {
                let i = (y * w + x) * k;
                c[i] = (2.0 * x as f32 + 1.0) / w as f32 - 1.0;
                c[i + 1] = (2.0 * y as f32 + 1.0) / h as f32 - 1.0;
            }
        }
        c
    }

    /// The keypoints `[B·V, K, 2]` of `frames` (patch tokens as in [`Self::im2col`]).
    pub fn keypoints<O: ForwardOps + ?Sized>(
        &self,
        g: &mut O,
        store: &ParamStore,
        tokens: &[f32],
        batch: usize,
    ) -> Result<Var> {
        let (k, c1, cells) = (self.cfg.keypoints, self.cfg.hidden, self.cells());
        let n = batch * self.views * cells;
        let cols = g.constant("keypoints_im2col", self.im2col(tokens, batch)?)?;
        let (w1, b1) = (g.param(store, self.conv1.0)?, g.param(store, self.conv1.1)?);
        let f1 = g.linear(cols, w1, Some(b1))?;
        let f1 = g.gelu_tanh(f1)?;
        let zero = g.constant("keypoints_pad", Tensor::zeros(&[1, c1]))?;
        let table = g.concat(&[f1, zero], 0)?;
        let ids = self.neighbour_ids(batch);
        let f1n = g.embedding(table, &ids, &[n, 9])?;
        let f1n = g.reshape(f1n, &[n, 9 * c1])?;
        let (w2, b2) = (g.param(store, self.conv2.0)?, g.param(store, self.conv2.1)?);
        let f2 = g.linear(f1n, w2, Some(b2))?;
        let keys = g.reshape(f2, &[batch * self.views, cells, k])?;
        let eye: Vec<f32> = (0..k * k).map(|i| if i / k == i % k { 1.0 } else { 0.0 }).collect();
        let mut q = Vec::with_capacity(batch * self.views * k * k);
        let mut vals = Vec::with_capacity(batch * self.views * cells * k);
        let coords = self.coords();
        for _ in 0..batch * self.views {
            q.extend_from_slice(&eye);
            vals.extend_from_slice(&coords);
        }
        let q = g.constant("keypoints_query", Tensor::from_vec(q, &[batch * self.views, k, k])?)?;
        let vals = g.constant("keypoints_coords", Tensor::from_vec(vals, &[batch * self.views, cells, k])?)?;
        let p = g.attention(q, keys, vals, 1, &AttnMask::None, Some(1.0))?;
        g.narrow(p, -1, 0, 2)
    }

    /// The feature `[B, 1, D]` added to the state token, from the obs tokens `[B, To, Cz·P]`.
    pub fn forward<O: ForwardOps + ?Sized>(
        &self,
        g: &mut O,
        store: &ParamStore,
        tokens: &[f32],
        batch: usize,
    ) -> Result<Var> {
        let kp = self.keypoints(g, store, tokens, batch)?;
        let kp = g.reshape(kp, &[batch, 1, self.views * 2 * self.cfg.keypoints])?;
        let (w, b) = (g.param(store, self.proj.0)?, g.param(store, self.proj.1)?);
        g.linear(kp, w, Some(b))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::{Cpu, Graph};

    // 2 views of 4×6 cells, 2 channels, 2×2 patches
    fn geo() -> PatchGeometry {
        PatchGeometry { channels: 2, height: 8, width: 6, patch: [2, 2] }
    }

    fn encoder(store: &mut ParamStore) -> KeypointEncoder {
        let mut rng = Rng::new(3);
        KeypointEncoder::init(store, KeypointConfig { hidden: 4, keypoints: 3, channels: 0 }, &geo(), 2, 8, &mut rng)
            .unwrap()
    }

    fn tokens(frame: &[f32]) -> Vec<f32> {
        let mut out = Vec::new();
        geo().patchify(frame, 1, 0..1, &mut out).unwrap();
        out
    }

    #[test]
    fn im2col_gathers_each_views_own_neighbours() {
        let mut store = ParamStore::new();
        let e = encoder(&mut store);
        // frame value = 1000·channel + 10·canvas row + column + 1
        let (v, h, w, c) = (2, 4, 6, 2);
        let mut f = vec![0.0f32; c * v * h * w];
        for ch in 0..c {
            for r in 0..v * h {
                for x in 0..w {
                    f[(ch * v * h + r) * w + x] = (1000 * ch + 10 * r + x) as f32 + 1.0;
                }
            }
        }
        let t = e.im2col(&tokens(&f), 1).unwrap();
        assert_eq!(t.shape(), &[v * h * w, 9 * c]);
        let d = t.to_vec();
        // view 1, cell (0, 0): its top row and left column are outside the view (zero), not
        // the last row of view 0
        let row = h * w;
        let taps = &d[row * 9 * c..(row + 1) * 9 * c];
        assert_eq!(&taps[0..3 * c], &[0.0; 6]);
        assert_eq!(&taps[3 * c..4 * c], &[0.0; 2]);
        // centre tap (4): canvas row 4, column 0, both channels
        assert_eq!(&taps[4 * c..5 * c], &[41.0, 1041.0]);
        // tap (1, 1) → canvas row 5, column 1
        assert_eq!(&taps[8 * c..9 * c], &[52.0, 1052.0]);
        // view 0, cell (3, 5) (bottom right): below and right are outside
        let row = 3 * w + 5;
        let taps = &d[row * 9 * c..(row + 1) * 9 * c];
        assert_eq!(&taps[0..c], &[25.0, 1025.0]);
        assert_eq!(&taps[8 * c..9 * c], &[0.0, 0.0]);
    }

    #[test]
    fn im2col_reads_only_the_last_channels_when_asked() {
        let mut store = ParamStore::new();
        let last = KeypointConfig { hidden: 4, keypoints: 3, channels: 1 };
        let e = KeypointEncoder::init(&mut store, last, &geo(), 2, 8, &mut Rng::new(3)).unwrap();
        let (v, h, w, c) = (2, 4, 6, 2);
        let f: Vec<f32> = (0..c * v * h * w).map(|i| i as f32 + 1.0).collect();
        let t = e.im2col(&tokens(&f), 1).unwrap();
        assert_eq!(t.shape(), &[v * h * w, 9]);
        assert_eq!(store.value(e.conv1.0).unwrap().shape(), &[4, 9]);
        // view 1, cell (0, 0): the centre tap is canvas row 4, column 0 of channel 1 alone
        assert_eq!(t.to_vec()[h * w * 9 + 4], f[(v * h + 4) * w]);
        let all = KeypointConfig { channels: 3, ..last };
        assert!(KeypointEncoder::init(&mut ParamStore::new(), all, &geo(), 2, 8, &mut Rng::new(3)).is_err());
    }

    #[test]
    fn a_keypoint_is_the_expected_position_under_its_softmax() {
        let mut store = ParamStore::new();
        let e = encoder(&mut store);
        let cpu = Cpu::new(1);
        let mut g = Graph::no_grad(&cpu);
        let (cells, n) = (24, 48);
        let f: Vec<f32> = (0..2 * n).map(|i| ((i * 7919) % 13) as f32 / 13.0).collect();
        let toks = tokens(&f);
        let kp = e.keypoints(&mut g, &store, &toks, 1).unwrap();
        let kp = g.value(kp).unwrap().to_vec();
        assert_eq!(kp.len(), 2 * 3 * 2);
        // f1, f2 and the softmax expectation by hand
        let cols_v = e.im2col(&toks, 1).unwrap().to_vec();
        let val = |id: ParamId| store.value(id).unwrap().to_vec();
        let (w1, b1, w2, b2) = (val(e.conv1.0), val(e.conv1.1), val(e.conv2.0), val(e.conv2.1));
        let gelu = |x: f32| 0.5 * x * (1.0 + (0.797_884_6 * (x + 0.044715 * x * x * x)).tanh());
        let f1: Vec<Vec<f32>> = (0..n)
            .map(|r| {
                (0..4)
                    .map(|o| gelu(b1[o] + (0..18).map(|i| w1[o * 18 + i] * cols_v[r * 18 + i]).sum::<f32>()))
                    .collect()
            })
            .collect();
        let ids = e.neighbour_ids(1);
        for view in 0..2 {
            for kk in 0..3 {
                let logits: Vec<f32> = (0..cells)
                    .map(|cell| {
                        let r = view * cells + cell;
                        b2[kk]
                            + (0..9)
                                .map(|t| {
                                    let id = ids[r * 9 + t];
                                    (0..4)
                                        .map(|ch| w2[kk * 36 + t * 4 + ch] * if id == n { 0.0 } else { f1[id][ch] })
                                        .sum::<f32>()
                                })
                                .sum::<f32>()
                    })
                    .collect();
                let m = logits.iter().cloned().fold(f32::MIN, f32::max);
                let z: f32 = logits.iter().map(|l| (l - m).exp()).sum();
                let (mut ex, mut ey) = (0.0, 0.0);
                for (cell, l) in logits.iter().enumerate() {
                    let p = (l - m).exp() / z;
                    ex += p * ((2 * (cell % 6) + 1) as f32 / 6.0 - 1.0);
                    ey += p * ((2 * (cell / 6) + 1) as f32 / 4.0 - 1.0);
                }
                let got = &kp[(view * 3 + kk) * 2..(view * 3 + kk) * 2 + 2];
                assert!(
                    (got[0] - ex).abs() < 1e-5 && (got[1] - ey).abs() < 1e-5,
                    "view {view} k {kk}: {got:?} vs ({ex}, {ey})"
                );
            }
        }
    }
}
