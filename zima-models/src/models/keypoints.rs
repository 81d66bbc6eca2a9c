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
//! * **Convolutions as gathers and linears** ([`super::conv`]): no new kernel, so the encoder
//!   runs wherever the tower runs.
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
use crate::engine::error::invalid;
use crate::engine::{AttnMask, ParamId, ParamStore, Result, Rng, Tensor, Var};

use super::conv::{apply_linear, conv3x3, linear_params, LatentGrid};
use super::tokens::PatchGeometry;

/// The encoder's parameters and grid.
#[derive(Clone, Debug)]
pub struct KeypointEncoder {
    cfg: KeypointConfig,
    grid: LatentGrid,
    conv1: (ParamId, ParamId),
    conv2: (ParamId, ParamId),
    proj: (ParamId, ParamId),
}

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
        let grid = LatentGrid::new(geo, views, cfg.channels, "KeypointEncoder")?;
        let conv1 = linear_params(store, "obs_keypoints.conv1", cfg.hidden, 9 * grid.read(), rng)?;
        let conv2 = linear_params(store, "obs_keypoints.conv2", cfg.keypoints, 9 * cfg.hidden, rng)?;
        let proj = linear_params(store, "obs_keypoints.proj", dim, views * 2 * cfg.keypoints, rng)?;
        Ok(Self { cfg, grid, conv1, conv2, proj })
    }

    /// im2col of the latest latent frame ([`LatentGrid::im2col`]): `[B·V·h·w, 9·Cr]`.
    pub fn im2col(&self, tokens: &[f32], batch: usize) -> Result<Tensor> {
        self.grid.im2col(tokens, batch)
    }

    /// Cell centres in `[−1, 1]`, `[h·w, K]` (x, y in the first two columns, zeros after).
    fn coords(&self) -> Vec<f32> {
        let (h, w, k) = (self.grid.rows, self.grid.cols, self.cfg.keypoints);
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
        let (k, c1, cells, views) = (self.cfg.keypoints, self.cfg.hidden, self.grid.cells(), self.grid.views);
        let cols = g.constant("keypoints_im2col", self.im2col(tokens, batch)?)?;
        let f1 = apply_linear(g, store, cols, self.conv1)?;
        let f1 = g.gelu_tanh(f1)?;
        let maps = (batch * views, self.grid.rows, self.grid.cols);
        let f2 = conv3x3(g, store, f1, c1, maps, 1, self.conv2, "keypoints_pad")?;
        let keys = g.reshape(f2, &[batch * views, cells, k])?;
        let eye: Vec<f32> = (0..k * k).map(|i| if i / k == i % k { 1.0 } else { 0.0 }).collect();
        let mut q = Vec::with_capacity(batch * views * k * k);
        let mut vals = Vec::with_capacity(batch * views * cells * k);
        let coords = self.coords();
        for _ in 0..batch * views {
            q.extend_from_slice(&eye);
            vals.extend_from_slice(&coords);
        }
        let q = g.constant("keypoints_query", Tensor::from_vec(q, &[batch * views, k, k])?)?;
        let vals = g.constant("keypoints_coords", Tensor::from_vec(vals, &[batch * views, cells, k])?)?;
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
        let kp = g.reshape(kp, &[batch, 1, self.grid.views * 2 * self.cfg.keypoints])?;
        apply_linear(g, store, kp, self.proj)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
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
        let ids = crate::models::conv::tap_ids(2, 4, 6, 1);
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
