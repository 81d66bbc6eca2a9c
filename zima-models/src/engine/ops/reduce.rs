//! Reductions: sum and mean over one axis or over everything; softmax over the last axis.

use super::par_rows;
use crate::engine::autodiff::{Graph, Var};
use crate::engine::cpu::fast_exp;
use crate::engine::error::Result;
use crate::engine::tensor::Tensor;

impl Graph {
    /// Sum over axis `axis` (negative counts from the end), keeping it as size 1 if `keepdim`.
    ///
    /// # Shapes
    /// `[.., A, ..]` → `[.., 1, ..]` (keepdim) or `[.., ..]`.
    pub fn sum(&mut self, x: Var, axis: isize, keepdim: bool) -> Result<Var> {
        self.reduce_axis("sum", x, axis, keepdim, 1.0)
    }

    /// Mean over axis `axis`.
    ///
    /// # Shapes
    /// as [`Graph::sum`].
    pub fn mean(&mut self, x: Var, axis: isize, keepdim: bool) -> Result<Var> {
        let n = self.value(x)?.dim(axis)?;
        self.reduce_axis("mean", x, axis, keepdim, 1.0 / n.max(1) as f32)
    }

    fn reduce_axis(&mut self, op: &'static str, x: Var, axis: isize, keepdim: bool, s: f32) -> Result<Var> {
        self.check(&[x])?;
        let tx = self.value(x)?.contiguous_in(self.pool());
        let a = tx.axis(op, axis)?;
        let shape = tx.shape().to_vec();
        let outer: usize = shape[..a].iter().product();
        let len = shape[a];
        let inner: usize = shape[a + 1..].iter().product();
        let xs = tx.as_slice().unwrap_or(&[]);
        let mut out = self.pool().take_zeroed(outer * inner);
        for o in 0..outer {
            for l in 0..len {
                let src = &xs[(o * len + l) * inner..(o * len + l + 1) * inner];
                for (d, v) in out[o * inner..(o + 1) * inner].iter_mut().zip(src) {
                    *d += *v;
                }
            }
        }
        for v in &mut out {
            *v *= s;
        }
        let mut kshape = shape.clone();
        kshape[a] = 1;
        let oshape: Vec<usize> = if keepdim {
            kshape.clone()
        } else {
            shape.iter().enumerate().filter(|(i, _)| *i != a).map(|(_, d)| *d).collect()
        };
        let t = Tensor::pooled(out, &oshape, self.pool());
        self.push_op(op, t, &[x], move |ctx, g| {
            let pool = ctx.pool().clone();
            let g = g.reshape(&kshape)?.broadcast_to(&shape)?.contiguous_in(&pool);
            let gs = g.as_slice().unwrap_or(&[]);
            let mut o = pool.take(gs.len());
            for (d, v) in o.iter_mut().zip(gs) {
                *d = v * s;
            }
            ctx.accum(x, Tensor::pooled(o, &shape, &pool))
        })
    }

    /// Sum of all elements (a rank-0 tensor).
    ///
    /// # Shapes
    /// any → `[]`.
    pub fn sum_all(&mut self, x: Var) -> Result<Var> {
        self.reduce_all("sum_all", x, false)
    }

    /// Mean of all elements (a rank-0 tensor).
    ///
    /// # Shapes
    /// any → `[]`.
    pub fn mean_all(&mut self, x: Var) -> Result<Var> {
        self.reduce_all("mean_all", x, true)
    }

    fn reduce_all(&mut self, op: &'static str, x: Var, mean: bool) -> Result<Var> {
        self.check(&[x])?;
        let tx = self.value(x)?.contiguous_in(self.pool());
        let n = tx.numel();
        let s = if mean { 1.0 / n.max(1) as f64 } else { 1.0 };
        let total: f64 = tx.as_slice().unwrap_or(&[]).iter().map(|v| *v as f64).sum::<f64>() * s;
        let shape = tx.shape().to_vec();
        self.push_op(op, Tensor::scalar(total as f32), &[x], move |ctx, g| {
            let gv = g.item()? * s as f32;
            ctx.accum(x, Tensor::full(&shape, gv))
        })
    }

    /// Softmax over the last axis (numerically stable).
    ///
    /// # Shapes
    /// `[.., C]` → `[.., C]`.
    pub fn softmax(&mut self, x: Var) -> Result<Var> {
        self.check(&[x])?;
        let tx = self.value(x)?.contiguous_in(self.pool());
        let c = tx.dim(-1)?;
        let xs = tx.as_slice().unwrap_or(&[]);
        let mut out = self.pool().take(xs.len());
        par_rows(&mut out, c, |r, row| {
            let src = &xs[r * c..(r + 1) * c];
            let m = src.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let mut s = 0.0;
            for (o, v) in row.iter_mut().zip(src) {
                *o = fast_exp(v - m);
                s += *o;
            }
            let inv = 1.0 / s;
            for o in row.iter_mut() {
                *o *= inv;
            }
        });
        let y = Tensor::pooled(out, tx.shape(), self.pool());
        let ys = y.clone();
        self.push_op("softmax", y, &[x], move |ctx, g| {
            let pool = ctx.pool().clone();
            let g = g.contiguous_in(&pool);
            let (gs, yv) = (g.as_slice().unwrap_or(&[]), ys.as_slice().unwrap_or(&[]));
            let mut o = pool.take(gs.len());
            par_rows(&mut o, c, |r, row| {
                let (gr, yr) = (&gs[r * c..(r + 1) * c], &yv[r * c..(r + 1) * c]);
                let dot: f32 = gr.iter().zip(yr).map(|(a, b)| a * b).sum();
                for j in 0..c {
                    row[j] = yr[j] * (gr[j] - dot);
                }
            });
            ctx.accum(x, Tensor::pooled(o, ys.shape(), &pool))
        })
    }
}
