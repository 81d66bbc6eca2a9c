//! 3-axis rotary position embedding (Wan-style time/height/width split of the head dim).
//!
//! Legend: `B` batch, `T` tokens, `H` heads, `Dh` head width, `C = Dh/2` rotated pairs.
//! The `C` pairs `(x[2i], x[2i+1])` are split into `C − 2⌊C/3⌋` time pairs, then `⌊C/3⌋`
//! height pairs and `⌊C/3⌋` width pairs. Pair `j` of an axis with `c_a` pairs rotates by
//! `pos_axis · θ^(−j/c_a)` (θ = 10000), the same frequencies as Wan's `rope_params`.
//! Angles are computed in f64, the rotation in f32.

use std::sync::Arc;

use super::par_rows;
use crate::engine::autodiff::{Graph, Var};
use crate::engine::error::{invalid, shape_err, Result};
use crate::engine::tensor::Tensor;

/// Precomputed cos/sin tables for a token sequence with (time, height, width) positions.
#[derive(Clone, Debug)]
pub struct Rope3d {
    // shared: a graph op keeps the tables for its backward without copying them
    cos: Arc<[f32]>,
    sin: Arc<[f32]>,
    tokens: usize,
    head_dim: usize,
}

impl Rope3d {
    /// Tables for `positions[t] = [f, h, w]` and an even `head_dim`.
    pub fn new(positions: &[[f32; 3]], head_dim: usize, theta: f64) -> Result<Self> {
        if head_dim == 0 || !head_dim.is_multiple_of(2) {
            return Err(invalid("Rope3d::new", format!("head_dim must be even and > 0, got {head_dim}")));
        }
        if let Some(i) = positions.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
            return Err(crate::engine::error::EngineError::NonFinite {
                tensor: "positions".into(),
                context: format!("Rope3d::new, token {i}"),
            });
        }
        let c = head_dim / 2;
        let split = [c - 2 * (c / 3), c / 3, c / 3];
        let mut axis_of = Vec::with_capacity(c);
        let mut freq = Vec::with_capacity(c);
        for (a, &ca) in split.iter().enumerate() {
            for j in 0..ca {
                axis_of.push(a);
                freq.push(theta.powf(-(j as f64) / ca as f64));
            }
        }
        let mut cos = Vec::with_capacity(positions.len() * c);
        let mut sin = Vec::with_capacity(positions.len() * c);
        for p in positions {
            for j in 0..c {
                let ang = p[axis_of[j]] as f64 * freq[j];
                cos.push(ang.cos() as f32);
                sin.push(ang.sin() as f32);
            }
        }
        Ok(Self { cos: cos.into(), sin: sin.into(), tokens: positions.len(), head_dim })
    }

    /// Positions of an `f × h × w` grid in row-major order (Wan's video token order).
    pub fn grid_positions(f: usize, h: usize, w: usize) -> Vec<[f32; 3]> {
        let mut v = Vec::with_capacity(f * h * w);
        for a in 0..f {
            for b in 0..h {
                for c in 0..w {
                    v.push([a as f32, b as f32, c as f32]);
                }
            }
        }
        v
    }

    /// Number of tokens.
    pub fn tokens(&self) -> usize {
        self.tokens
    }

    /// Head width.
    pub fn head_dim(&self) -> usize {
        self.head_dim
    }

    /// cos table `[T, C]`.
    pub fn cos(&self) -> &[f32] {
        &self.cos
    }

    /// sin table `[T, C]`.
    pub fn sin(&self) -> &[f32] {
        &self.sin
    }

    /// Rotate rows of `x: [B·T, H·Dh]` in place by `sign · angle`.
    pub(crate) fn apply(&self, data: &mut [f32], t: usize, heads: usize, sign: f32) {
        par_rows(data, heads * self.head_dim, |r, row| {
            let (cs, sn) = self.tables(r % t);
            for hd in row.chunks_exact_mut(self.head_dim) {
                for ((p, co), si) in hd.chunks_exact_mut(2).zip(cs).zip(sn) {
                    let (a, b, si) = (p[0], p[1], sign * si);
                    p[0] = a * co - b * si;
                    p[1] = a * si + b * co;
                }
            }
        });
    }

    /// `out = x` rotated by `sign · angle` (rows of `[B·T, H·Dh]`): one pass, no copy first.
    pub(crate) fn apply_from(&self, out: &mut [f32], x: &[f32], t: usize, heads: usize, sign: f32) {
        let width = heads * self.head_dim;
        par_rows(out, width, |r, row| {
            let (cs, sn) = self.tables(r % t);
            let src = &x[r * width..(r + 1) * width];
            for (hd, sh) in row.chunks_exact_mut(self.head_dim).zip(src.chunks_exact(self.head_dim)) {
                for (((p, q), co), si) in hd.chunks_exact_mut(2).zip(sh.chunks_exact(2)).zip(cs).zip(sn) {
                    let (a, b, si) = (q[0], q[1], sign * si);
                    p[0] = a * co - b * si;
                    p[1] = a * si + b * co;
                }
            }
        });
    }

    /// The cos and sin rows of token `tok`.
    fn tables(&self, tok: usize) -> (&[f32], &[f32]) {
        let c = self.head_dim / 2;
        (&self.cos[tok * c..(tok + 1) * c], &self.sin[tok * c..(tok + 1) * c])
    }
}

impl Graph {
    /// Apply 3-axis RoPE to every head of `x`.
    ///
    /// # Shapes
    /// `x: [B, T, H·Dh]` with `T = rope.tokens()`, `Dh = rope.head_dim()` → `[B, T, H·Dh]`.
    pub fn rope(&mut self, x: Var, heads: usize, rope: &Rope3d) -> Result<Var> {
        self.check(&[x])?;
        let s = self.expect_rank("rope", "x", x, 3)?;
        let (t, w) = (s[1], s[2]);
        if t != rope.tokens || heads == 0 || w != heads * rope.head_dim {
            return Err(shape_err("rope", "x", format!("[B, {}, {heads}·{}]", rope.tokens, rope.head_dim), &s));
        }
        let tx = self.value(x)?.contiguous_in(self.pool());
        let mut out = self.pool().take(tx.numel());
        rope.apply_from(&mut out, tx.as_slice().unwrap_or(&[]), t, heads, 1.0);
        let y = Tensor::pooled(out, &s, self.pool());
        let rope = rope.clone();
        self.push_op("rope", y, &[x], move |ctx, g| {
            let pool = ctx.pool().clone();
            let mut d = pool.take(g.numel());
            rope.apply_from(&mut d, g.contiguous_in(&pool).as_slice().unwrap_or(&[]), t, heads, -1.0);
            ctx.accum(x, Tensor::pooled(d, &s, &pool))
        })
    }
}
