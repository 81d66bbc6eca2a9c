//! Shape ops on the tape: reshape, permute, narrow (slice), concat, broadcast.
//!
//! On the tape every op materialises a contiguous result so later kernels see row-major data;
//! the zero-copy views live on [`Tensor`] itself.

use crate::engine::autodiff::{Graph, Var};
use crate::engine::error::{invalid, shape_err, Result};
use crate::engine::tensor::Tensor;

use super::elementwise::sum_to_shape;

impl Graph {
    /// Reshape (same number of elements; one dim may be `usize::MAX` to infer).
    ///
    /// # Shapes
    /// `[..]` → `shape`.
    pub fn reshape(&mut self, x: Var, shape: &[usize]) -> Result<Var> {
        self.check(&[x])?;
        let tx = self.value(x)?;
        let old = tx.shape().to_vec();
        let y = tx.contiguous_in(self.pool()).reshape(shape)?;
        self.push_op("reshape", y, &[x], move |ctx, g| ctx.accum(x, g.reshape(&old)?))
    }

    /// Permute dimensions.
    ///
    /// # Shapes
    /// `[d0, d1, ..]` → `[d_perm[0], d_perm[1], ..]`.
    pub fn permute(&mut self, x: Var, perm: &[usize]) -> Result<Var> {
        self.check(&[x])?;
        let y = self.value(x)?.permute(perm)?.contiguous_in(self.pool());
        let mut inv = vec![0; perm.len()];
        for (i, p) in perm.iter().enumerate() {
            inv[*p] = i;
        }
        self.push_op("permute", y, &[x], move |ctx, g| {
            let pool = ctx.pool().clone();
            ctx.accum(x, g.permute(&inv)?.contiguous_in(&pool))
        })
    }

    /// Elements `start..start+len` along `axis`.
    ///
    /// # Shapes
    /// `[.., A, ..]` → `[.., len, ..]`.
    pub fn narrow(&mut self, x: Var, axis: isize, start: usize, len: usize) -> Result<Var> {
        self.check(&[x])?;
        let tx = self.value(x)?;
        let a = tx.axis("narrow", axis)?;
        let shape = tx.shape().to_vec();
        let y = tx.narrow(axis, start, len)?.contiguous_in(self.pool());
        self.push_op("narrow", y, &[x], move |ctx, g| ctx.accum_narrow(x, &shape, a, start, &g))
    }

    /// Concatenate along `axis`.
    ///
    /// # Shapes
    /// `[.., A_i, ..]` → `[.., ΣA_i, ..]`.
    pub fn concat(&mut self, xs: &[Var], axis: isize) -> Result<Var> {
        self.check(xs)?;
        let ts: Vec<Tensor> = xs.iter().map(|v| self.value(*v).cloned()).collect::<Result<_>>()?;
        let refs: Vec<&Tensor> = ts.iter().collect();
        let y = Tensor::concat_in(&refs, axis, self.pool())?;
        let a = y.axis("concat", axis)?;
        let lens: Vec<usize> = ts.iter().map(|t| t.shape()[a]).collect();
        let vars = xs.to_vec();
        self.push_op("concat", y, xs, move |ctx, g| {
            let pool = ctx.pool().clone();
            let mut start = 0;
            for (v, l) in vars.iter().zip(&lens) {
                if ctx.needs(*v) {
                    ctx.accum(*v, g.narrow(a as isize, start, *l)?.contiguous_in(&pool))?;
                }
                start += l;
            }
            Ok(())
        })
    }

    /// Materialise a broadcast.
    ///
    /// # Shapes
    /// `[..]` → `shape` (numpy broadcasting).
    pub fn broadcast_to(&mut self, x: Var, shape: &[usize]) -> Result<Var> {
        self.check(&[x])?;
        let tx = self.value(x)?;
        let old = tx.shape().to_vec();
        let y = tx.broadcast_to(shape)?.contiguous_in(self.pool());
        self.push_op("broadcast_to", y, &[x], move |ctx, g| {
            let pool = ctx.pool().clone();
            ctx.accum(x, sum_to_shape(&g, &old, &pool)?)
        })
    }

    /// Error unless `v` has exactly `shape`.
    pub fn expect_shape(&self, op: &'static str, name: &str, v: Var, shape: &[usize]) -> Result<()> {
        let t = self.value(v)?;
        if t.shape() != shape {
            return Err(shape_err(op, name, format!("{shape:?}"), t.shape()));
        }
        Ok(())
    }

    /// Error unless `v` has rank `r`; returns its shape.
    pub fn expect_rank(&self, op: &'static str, name: &str, v: Var, r: usize) -> Result<Vec<usize>> {
        let t = self.value(v)?;
        if t.rank() != r {
            return Err(shape_err(op, name, format!("rank {r}"), t.shape()));
        }
        if t.numel() == 0 && r > 0 {
            return Err(invalid(op, format!("`{name}` is empty: {:?}", t.shape())));
        }
        Ok(t.shape().to_vec())
    }
}
