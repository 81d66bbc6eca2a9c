//! LayerNorm (with or without affine) and RMSNorm over the last axis.
//!
//! Legend: `N` rows (all leading dims folded), `D` normalised width. Forward saves one mean and
//! one reciprocal std per row (O(N)), backward recomputes the normalised row.

use super::par_rows;
use crate::engine::autodiff::{Graph, Var};
use crate::engine::cpu::simd;
use crate::engine::error::{shape_err, Result};
use crate::engine::tensor::Tensor;

impl Graph {
    fn norm_params(
        &self,
        op: &'static str,
        d: usize,
        w: Option<Var>,
        b: Option<Var>,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let get = |v: Option<Var>, name: &str| -> Result<Option<Tensor>> {
            match v {
                None => Ok(None),
                Some(v) => {
                    let t = self.value(v)?.contiguous_in(self.pool());
                    if t.shape() != [d] {
                        return Err(shape_err(op, name, format!("[{d}]"), t.shape()));
                    }
                    Ok(Some(t))
                }
            }
        };
        Ok((get(w, "weight")?, get(b, "bias")?))
    }

    /// LayerNorm over the last axis: `(x − mean)/sqrt(var + eps)·w + b` (`w`, `b` optional).
    ///
    /// # Shapes
    /// `x: [.., D]`, `w, b: [D]` → `[.., D]`.
    pub fn layer_norm(&mut self, x: Var, w: Option<Var>, b: Option<Var>, eps: f32) -> Result<Var> {
        self.norm("layer_norm", x, w, b, eps, true)
    }

    /// RMSNorm over the last axis: `x/sqrt(mean(x²) + eps)·w` (`w` optional).
    ///
    /// # Shapes
    /// `x: [.., D]`, `w: [D]` → `[.., D]`.
    pub fn rms_norm(&mut self, x: Var, w: Option<Var>, eps: f32) -> Result<Var> {
        self.norm("rms_norm", x, w, None, eps, false)
    }

    fn norm(
        &mut self,
        op: &'static str,
        x: Var,
        w: Option<Var>,
        b: Option<Var>,
        eps: f32,
        center: bool,
    ) -> Result<Var> {
        let mut ins = vec![x];
        ins.extend(w);
        ins.extend(b);
        self.check(&ins)?;
        let tx = self.value(x)?.contiguous_in(self.pool());
        if tx.rank() == 0 || tx.numel() == 0 {
            return Err(shape_err(op, "input", "[.., D] with D > 0", tx.shape()));
        }
        let d = tx.shape()[tx.rank() - 1];
        let (tw, tb) = self.norm_params(op, d, w, b)?;
        let n = tx.numel() / d;
        let xs = tx.as_slice().unwrap_or(&[]);
        // stats: [mean, rstd] per row
        let mut stats = self.pool().take(2 * n);
        par_rows(&mut stats, 2, |r, st| {
            let row = &xs[r * d..(r + 1) * d];
            let mean = if center { simd::sum_shifted(row, 0.0, false) / d as f32 } else { 0.0 };
            let var = simd::sum_shifted(row, mean, true) / d as f32;
            st[0] = mean;
            st[1] = 1.0 / (var + eps).sqrt();
        });
        let mut out = self.pool().take(n * d);
        {
            let ws = tw.as_ref().and_then(|t| t.as_slice());
            let bs = tb.as_ref().and_then(|t| t.as_slice());
            let st = &stats;
            // one loop per affine form, so each is a plain vectorisable map
            par_rows(&mut out, d, |r, o| {
                let row = &xs[r * d..(r + 1) * d];
                let (mean, rstd) = (st[2 * r], st[2 * r + 1]);
                match (ws, bs) {
                    (Some(ws), Some(bs)) => {
                        for (((o, x), w), b) in o.iter_mut().zip(row).zip(ws).zip(bs) {
                            *o = (x - mean) * rstd * w + b;
                        }
                    }
                    (Some(ws), None) => {
                        for ((o, x), w) in o.iter_mut().zip(row).zip(ws) {
                            *o = (x - mean) * rstd * w;
                        }
                    }
                    (None, Some(bs)) => {
                        for ((o, x), b) in o.iter_mut().zip(row).zip(bs) {
                            *o = (x - mean) * rstd + b;
                        }
                    }
                    (None, None) => {
                        for (o, x) in o.iter_mut().zip(row) {
                            *o = (x - mean) * rstd;
                        }
                    }
                }
            });
        }
        let y = Tensor::pooled(out, tx.shape(), self.pool());
        let stats = Tensor::pooled(stats, &[n, 2], self.pool());
        self.push_op(op, y, &ins, move |ctx, g| {
            let pool = ctx.pool().clone();
            let g = g.contiguous_in(&pool);
            let gs = g.as_slice().unwrap_or(&[]);
            let xs = tx.as_slice().unwrap_or(&[]);
            let st = stats.as_slice().unwrap_or(&[]);
            let ws = tw.as_ref().and_then(|t| t.as_slice());
            if ctx.needs(x) {
                let mut dx = pool.take(n * d);
                par_rows(&mut dx, d, |r, o| {
                    let (xr, gr) = (&xs[r * d..(r + 1) * d], &gs[r * d..(r + 1) * d]);
                    let (mean, rstd) = (st[2 * r], st[2 * r + 1]);
                    let (s1, s2) = backward_row_sums(gr, xr, ws, mean, rstd);
                    let (m1, m2) = (if center { s1 / d as f32 } else { 0.0 }, s2 / d as f32);
                    // (one loop per case: a per-element weight branch kept it scalar)
                    match ws {
                        Some(w) => {
                            for (((v, x), g), w) in o.iter_mut().zip(xr).zip(gr).zip(w) {
                                *v = rstd * (g * w - m1 - (x - mean) * rstd * m2);
                            }
                        }
                        None => {
                            for ((v, x), g) in o.iter_mut().zip(xr).zip(gr) {
                                *v = rstd * (g - m1 - (x - mean) * rstd * m2);
                            }
                        }
                    }
                });
                ctx.accum(x, Tensor::pooled(dx, tx.shape(), &pool))?;
            }
            if let Some(w) = w.filter(|w| ctx.needs(*w)) {
                let dw = super::column_sums(n, d, |r, acc| {
                    let (xr, gr) = (&xs[r * d..(r + 1) * d], &gs[r * d..(r + 1) * d]);
                    let (mean, rstd) = (st[2 * r], st[2 * r + 1]);
                    for ((a, g), x) in acc.iter_mut().zip(gr).zip(xr) {
                        *a += g * (x - mean) * rstd;
                    }
                });
                ctx.accum(w, Tensor::from_vec(dw, &[d])?)?;
            }
            if let Some(b) = b.filter(|b| ctx.needs(*b)) {
                let db = super::column_sums(n, d, |r, acc| {
                    for (a, v) in acc.iter_mut().zip(&gs[r * d..(r + 1) * d]) {
                        *a += *v;
                    }
                });
                ctx.accum(b, Tensor::from_vec(db, &[d])?)?;
            }
            Ok(())
        })
    }
}

/// `(Σ dx̂, Σ dx̂·x̂)` over one row of the normalisation backward (`dx̂ = g·w`, or `g` without a
/// weight; `x̂ = (x − mean)·rstd`), in 8 independent lanes so the sums vectorise (a single f32
/// accumulator is a serial dependency chain), as the forward's reductions do.
fn backward_row_sums(gr: &[f32], xr: &[f32], ws: Option<&[f32]>, mean: f32, rstd: f32) -> (f32, f32) {
    const L: usize = 8;
    let (mut a1, mut a2) = ([0.0f32; L], [0.0f32; L]);
    let full = gr.len().min(xr.len()) / L * L;
    let ones = [1.0f32; L];
    for c in (0..full).step_by(L) {
        let (g, x) = (&gr[c..c + L], &xr[c..c + L]);
        let w = ws.map_or(&ones[..], |w| &w[c..c + L]);
        for l in 0..L {
            let xh = (x[l] - mean) * rstd;
            let dxh = g[l] * w[l];
            a1[l] += dxh;
            a2[l] += dxh * xh;
        }
    }
    let (mut s1, mut s2) = (a1.iter().sum::<f32>(), a2.iter().sum::<f32>());
    for j in full..gr.len().min(xr.len()) {
        let xh = (xr[j] - mean) * rstd;
        let dxh = gr[j] * ws.map_or(1.0, |w| w[j]);
        s1 += dxh;
        s2 += dxh * xh;
    }
    (s1, s2)
}
