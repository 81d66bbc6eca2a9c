//! 3×3 convolutions over the latest observation's latent grid, as gathers and linears: the
//! shared machinery of the Fast head's perception encoders ([`super::keypoints`],
//! [`super::conv_stem`]).
//!
//! Legend: `B` batch, `V` canvas views, `h × w` latent grid of one view, `Cz` latent channels,
//! `Cr` channels read (the last `Cr` of each cell), `M = B·V` maps, `C` a layer's channels.
//!
//! ```text
//! im2col(tokens)         the 3×3 neighbourhood of every cell, zero outside its view  [M·h·w, 9·Cr]
//! conv3x3(f, stride s)   f [M·h·w, C] ‖ one zero row → gather the taps of every output cell
//!                        → [M·h'·w', 9·C] → linear                                     [M·h'·w', C']
//!                        h' = (h − 1)/s + 1 (zero padding 1), output cell (y, x) centred on (s·y, s·x)
//! ```
//!
//! # Decisions
//! * **No convolution kernel.** The first layer's im2col gathers from the constant latent (data
//!   preparation); later layers gather with [`ForwardOps::embedding`], whose backward scatters
//!   the gradient back, and multiply with one [`ForwardOps::linear`]. The encoders therefore run
//!   on every backend the towers run on, with the towers' matmuls.
//! * im2col columns are ordered (tap, channel), taps row-major over the 3×3 window; rows are
//!   ordered (map, y, x), so a reshape to `[B, V·h'·w'·C']` groups each sample's views.

use crate::engine::blocks::ForwardOps;
use crate::engine::error::{invalid, shape_err};
use crate::engine::{ParamId, ParamStore, Result, Rng, Tensor, Var};

use super::tokens::PatchGeometry;

/// Offsets of the 3×3 taps, row-major.
pub(crate) const TAPS: [(isize, isize); 9] =
    [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 0), (0, 1), (1, -1), (1, 0), (1, 1)];

/// The latest latent frame of each view as a grid of cells, read from the Fast head's
/// observation tokens.
#[derive(Clone, Debug)]
pub(crate) struct LatentGrid {
    pub views: usize,
    pub rows: usize,
    pub cols: usize,
    channels: usize,
    /// First channel of each cell read (`Cz − Cr`).
    first: usize,
    patch: [usize; 2],
}

impl LatentGrid {
    /// The grid of `views` views stacked in `geo`'s canvas, reading the last `read` channels
    /// of each cell (`0`: all); `who` names the encoder in errors.
    pub fn new(geo: &PatchGeometry, views: usize, read: usize, who: &'static str) -> Result<Self> {
        let (channels, cols, [ph, pw]) = (geo.channels, geo.width, geo.patch);
        let rows = geo.height / views.max(1);
        if views == 0
            || rows == 0
            || cols == 0
            || channels == 0
            || rows * views != geo.height
            || !rows.is_multiple_of(ph)
            || cols % pw != 0
        {
            return Err(invalid(who, format!("grid of {views} views in {geo:?}")));
        }
        if read > channels {
            return Err(invalid(who, format!("reads {read} of {channels} latent channels")));
        }
        let read = if read == 0 { channels } else { read };
        Ok(Self { views, rows, cols, channels, first: channels - read, patch: geo.patch })
    }

    /// Cells of one view.
    pub fn cells(&self) -> usize {
        self.rows * self.cols
    }

    /// Channels read per cell (`Cr`).
    pub fn read(&self) -> usize {
        self.channels - self.first
    }

    /// im2col of the latest latent frame of each of `batch` samples, read from its patch
    /// tokens `[B, To, Cz·ph·pw]` (the [`PatchGeometry::patchify`] order: tokens row-major over
    /// the canvas, values (channel, dy, dx)); returns `[B·V·h·w, 9·Cr]`, zero outside each view.
    pub fn im2col(&self, tokens: &[f32], batch: usize) -> Result<Tensor> {
        let (v, h, w, c) = (self.views, self.rows, self.cols, self.channels);
        let (c0, cr) = (self.first, self.read());
        let [ph, pw] = self.patch;
        let (tok_cols, tok_dim) = (w / pw, c * ph * pw);
        let frame = v * h * w * c;
        if tokens.len() != batch * frame {
            return Err(shape_err("LatentGrid", "obs tokens", format!("{batch}·{frame} values"), &[tokens.len()]));
        }
        let at = |f: &[f32], ch: usize, y: usize, x: usize| {
            let tok = (y / ph) * tok_cols + x / pw;
            f[tok * tok_dim + ch * ph * pw + (y % ph) * pw + x % pw]
        };
        let mut out = vec![0.0f32; batch * v * h * w * 9 * cr];
        for (row, dst) in out.chunks_exact_mut(9 * cr).enumerate() {
            let (b, cell) = (row / (v * h * w), row % (v * h * w));
            let (view, y, x) = (cell / (h * w), (cell / w) % h, cell % w);
            let f = &tokens[b * frame..(b + 1) * frame];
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
        }
        Tensor::from_vec(out, &[batch * v * h * w, 9 * cr])
    }
}

/// Output side of a 3×3 convolution of stride `stride` with zero padding 1 over `n` cells.
pub(crate) fn out_side(n: usize, stride: usize) -> usize {
    (n.max(1) - 1) / stride.max(1) + 1
}

/// Gather ids of a 3×3 convolution of stride `stride` (zero padding 1) over `maps` maps of
/// `h × w` rows of a table `[maps·h·w, C]`: for every output cell its 9 taps' rows, or
/// `maps·h·w` (the appended zero row) outside the map.
pub(crate) fn tap_ids(maps: usize, h: usize, w: usize, stride: usize) -> Vec<usize> {
    let (oh, ow) = (out_side(h, stride), out_side(w, stride));
    let zero = maps * h * w;
    let mut ids = Vec::with_capacity(maps * oh * ow * 9);
    for m in 0..maps {
        for y in 0..oh {
            for x in 0..ow {
                for (dy, dx) in TAPS {
                    let (yy, xx) = ((y * stride) as isize + dy, (x * stride) as isize + dx);
                    ids.push(if yy < 0 || xx < 0 || yy >= h as isize || xx >= w as isize {
                        zero
                    } else {
                        (m * h + yy as usize) * w + xx as usize
                    });
                }
            }
        }
    }
    ids
}

/// A linear layer's parameters `{name}.weight [out, inp]` (scaled normal) and `{name}.bias`
/// (zero).
pub(crate) fn linear_params(
    store: &mut ParamStore,
    name: &str,
    out: usize,
    inp: usize,
    rng: &mut Rng,
) -> Result<(ParamId, ParamId)> {
    let w = store.add(&format!("{name}.weight"), Tensor::randn(&[out, inp], 1.0 / (inp as f32).sqrt(), rng))?;
    let b = store.add(&format!("{name}.bias"), Tensor::zeros(&[out]))?;
    Ok((w, b))
}

/// `x·Wᵀ + b` with the parameters `(W, b)` of [`linear_params`].
pub(crate) fn apply_linear<O: ForwardOps + ?Sized>(
    g: &mut O,
    store: &ParamStore,
    x: Var,
    (w, b): (ParamId, ParamId),
) -> Result<Var> {
    let (w, b) = (g.param(store, w)?, g.param(store, b)?);
    g.linear(x, w, Some(b))
}

/// A gathered 3×3 convolution (see the module docs): `f [maps·h·w, c]` → `[maps·h'·w', C']`
/// with the weights `(w [C', 9·c], b [C'])`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn conv3x3<O: ForwardOps + ?Sized>(
    g: &mut O,
    store: &ParamStore,
    f: Var,
    c: usize,
    (maps, h, w): (usize, usize, usize),
    stride: usize,
    weights: (ParamId, ParamId),
    name: &str,
) -> Result<Var> {
    let zero = g.constant(name, Tensor::zeros(&[1, c]))?;
    let table = g.concat(&[f, zero], 0)?;
    let ids = tap_ids(maps, h, w, stride);
    let n = ids.len() / 9;
    let taps = g.embedding(table, &ids, &[n, 9])?;
    let taps = g.reshape(taps, &[n, 9 * c])?;
    apply_linear(g, store, taps, weights)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strided_taps_are_centred_on_every_second_cell_and_pad_with_the_zero_row() {
        // one 4×5 map at stride 2: a 2×3 output grid
        let ids = tap_ids(1, 4, 5, 2);
        assert_eq!(ids.len(), 2 * 3 * 9);
        let z = 20;
        // output (0, 0): centre (0, 0) — its top row and left column are padding
        assert_eq!(&ids[0..9], &[z, z, z, z, 0, 1, z, 5, 6]);
        // output (1, 2): centre (2, 4) — its right column is padding
        assert_eq!(&ids[5 * 9..6 * 9], &[8, 9, z, 13, 14, z, 18, 19, z]);
        assert_eq!((out_side(4, 2), out_side(5, 2), out_side(8, 2), out_side(1, 2)), (2, 3, 4, 1));
        // stride 1 on a second map offsets its rows and keeps the grid
        let ids = tap_ids(2, 2, 2, 1);
        assert_eq!(ids.len(), 2 * 4 * 9);
        assert_eq!(&ids[4 * 9..4 * 9 + 9], &[8, 8, 8, 8, 4, 5, 8, 6, 7]);
    }
}
