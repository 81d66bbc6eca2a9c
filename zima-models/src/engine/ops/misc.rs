//! adaLN modulation (shift/scale/gate), embedding lookup, sinusoidal timestep embedding and
//! masked MSE.
//!
//! Legend: `B` batch, `T` tokens, `D` width, `V` vocabulary, `F` frequency-embedding width.
//! Modulation tensors are per token (`[B, T, D]`) or shared by all tokens of a sample
//! (`[B, 1, D]`).

use super::par_rows;
use crate::engine::autodiff::{Graph, Var};
use crate::engine::error::{invalid, shape_err, Result};
use crate::engine::tensor::Tensor;

/// Check a modulation tensor against `x: [B, T, D]`; returns its token count (`T` or 1).
fn mod_tokens(op: &'static str, name: &str, m: &Tensor, b: usize, t: usize, d: usize) -> Result<usize> {
    match m.shape() {
        [mb, mt, md] if *mb == b && *md == d && (*mt == t || *mt == 1) => Ok(*mt),
        s => Err(shape_err(op, name, format!("[{b}, {t} or 1, {d}]"), s)),
    }
}

/// The gradient of a modulation tensor: `out[m] = Σ a[r]` (or `Σ a[r]·b[r]`) over the rows `r`
/// of `x: [B, T, D]` that modulation row `m` applies to — row `m` itself when the modulation is
/// per token (`mt == t`), the `t` rows of sample `m` when it is per sample (`mt == 1`). Rows of
/// `out` in parallel, each a run of contiguous slices (the same summation order as a serial
/// loop over `r`).
fn modulation_grad(out: &mut [f32], d: usize, t: usize, mt: usize, a: &[f32], b: Option<&[f32]>) {
    par_rows(out, d, |m, o| {
        let rows = if mt == t { m..m + 1 } else { m * t..(m + 1) * t };
        o.fill(0.0);
        for r in rows {
            let ar = &a[r * d..(r + 1) * d];
            match b {
                Some(b) => {
                    for ((v, x), y) in o.iter_mut().zip(ar).zip(&b[r * d..(r + 1) * d]) {
                        *v += x * y;
                    }
                }
                None => {
                    for (v, x) in o.iter_mut().zip(ar) {
                        *v += x;
                    }
                }
            }
        }
    });
}

impl Graph {
    /// adaLN modulation `x·(1 + scale) + shift`.
    ///
    /// # Shapes
    /// `x: [B, T, D]`, `shift, scale: [B, T, D]` or `[B, 1, D]` → `[B, T, D]`.
    pub fn modulate(&mut self, x: Var, shift: Var, scale: Var) -> Result<Var> {
        self.check(&[x, shift, scale])?;
        let s = self.expect_rank("modulate", "x", x, 3)?;
        let (b, t, d) = (s[0], s[1], s[2]);
        let tx = self.value(x)?.contiguous_in(self.pool());
        let tsh = self.value(shift)?.contiguous_in(self.pool());
        let tsc = self.value(scale)?.contiguous_in(self.pool());
        let mt = mod_tokens("modulate", "shift", &tsh, b, t, d)?;
        if mod_tokens("modulate", "scale", &tsc, b, t, d)? != mt {
            return Err(shape_err("modulate", "scale", format!("same shape as shift {:?}", tsh.shape()), tsc.shape()));
        }
        let mrow = move |r: usize| if mt == t { r } else { r / t };
        let mut out = self.pool().take(b * t * d);
        {
            let (xs, shs, scs) =
                (tx.as_slice().unwrap_or(&[]), tsh.as_slice().unwrap_or(&[]), tsc.as_slice().unwrap_or(&[]));
            par_rows(&mut out, d, |r, o| {
                let m = mrow(r);
                let (xr, sh, sc) = (&xs[r * d..(r + 1) * d], &shs[m * d..(m + 1) * d], &scs[m * d..(m + 1) * d]);
                for j in 0..d {
                    o[j] = xr[j] * (1.0 + sc[j]) + sh[j];
                }
            });
        }
        let y = Tensor::pooled(out, &[b, t, d], self.pool());
        self.push_op("modulate", y, &[x, shift, scale], move |ctx, g| {
            let pool = ctx.pool().clone();
            let g = g.contiguous_in(&pool);
            let gs = g.as_slice().unwrap_or(&[]);
            let (xs, scs) = (tx.as_slice().unwrap_or(&[]), tsc.as_slice().unwrap_or(&[]));
            if ctx.needs(x) {
                let mut dx = pool.take(b * t * d);
                par_rows(&mut dx, d, |r, o| {
                    let m = mrow(r);
                    let (gr, sc) = (&gs[r * d..(r + 1) * d], &scs[m * d..(m + 1) * d]);
                    for ((v, g), s) in o.iter_mut().zip(gr).zip(sc) {
                        *v = g * (1.0 + s);
                    }
                });
                ctx.accum(x, Tensor::pooled(dx, &[b, t, d], &pool))?;
            }
            let (nsh, nsc) = (ctx.needs(shift), ctx.needs(scale));
            if nsh {
                let mut dsh = pool.take(b * mt * d);
                modulation_grad(&mut dsh, d, t, mt, gs, None);
                ctx.accum(shift, Tensor::pooled(dsh, &[b, mt, d], &pool))?;
            }
            if nsc {
                let mut dsc = pool.take(b * mt * d);
                modulation_grad(&mut dsc, d, t, mt, gs, Some(xs));
                ctx.accum(scale, Tensor::pooled(dsc, &[b, mt, d], &pool))?;
            }
            Ok(())
        })
    }

    /// Gated residual `x + gate·y` (adaLN gate).
    ///
    /// # Shapes
    /// `x, y: [B, T, D]`, `gate: [B, T, D]` or `[B, 1, D]` → `[B, T, D]`.
    pub fn gated_add(&mut self, x: Var, gate: Var, y: Var) -> Result<Var> {
        self.check(&[x, gate, y])?;
        let s = self.expect_rank("gated_add", "x", x, 3)?;
        self.expect_shape("gated_add", "y", y, &s)?;
        let (b, t, d) = (s[0], s[1], s[2]);
        let tg = self.value(gate)?.contiguous_in(self.pool());
        let ty = self.value(y)?.contiguous_in(self.pool());
        let tx = self.value(x)?.contiguous_in(self.pool());
        let mt = mod_tokens("gated_add", "gate", &tg, b, t, d)?;
        let mrow = move |r: usize| if mt == t { r } else { r / t };
        let mut out = self.pool().take(b * t * d);
        {
            let (xs, gts, ys) =
                (tx.as_slice().unwrap_or(&[]), tg.as_slice().unwrap_or(&[]), ty.as_slice().unwrap_or(&[]));
            par_rows(&mut out, d, |r, o| {
                let m = mrow(r);
                for j in 0..d {
                    o[j] = xs[r * d + j] + gts[m * d + j] * ys[r * d + j];
                }
            });
        }
        let outt = Tensor::pooled(out, &[b, t, d], self.pool());
        self.push_op("gated_add", outt, &[x, gate, y], move |ctx, g| {
            let pool = ctx.pool().clone();
            let g = g.contiguous_in(&pool);
            let gs = g.as_slice().unwrap_or(&[]);
            let (gts, ys) = (tg.as_slice().unwrap_or(&[]), ty.as_slice().unwrap_or(&[]));
            ctx.accum(x, g.clone())?;
            if ctx.needs(y) {
                let mut dy = pool.take(b * t * d);
                par_rows(&mut dy, d, |r, o| {
                    let m = mrow(r);
                    let (gr, gt) = (&gs[r * d..(r + 1) * d], &gts[m * d..(m + 1) * d]);
                    for ((v, g), w) in o.iter_mut().zip(gr).zip(gt) {
                        *v = g * w;
                    }
                });
                ctx.accum(y, Tensor::pooled(dy, &[b, t, d], &pool))?;
            }
            if ctx.needs(gate) {
                let mut dg = pool.take(b * mt * d);
                modulation_grad(&mut dg, d, t, mt, gs, Some(ys));
                ctx.accum(gate, Tensor::pooled(dg, &[b, mt, d], &pool))?;
            }
            Ok(())
        })
    }

    /// One adaLN chunk: `e[:, :, i, :] + modulation[0, i, :]` (Wan's `(modulation + e).chunk(6)`
    /// without materialising the sum of all chunks).
    ///
    /// # Shapes
    /// `e: [B, T, C, D]` (`T` may be 1), `modulation: [1, C, D]` → `[B, T, D]`.
    pub fn adaln_chunk(&mut self, e: Var, modulation: Var, i: usize) -> Result<Var> {
        self.check(&[e, modulation])?;
        let es = self.expect_rank("adaln_chunk", "e", e, 4)?;
        let (b, t, c, d) = (es[0], es[1], es[2], es[3]);
        self.expect_shape("adaln_chunk", "modulation", modulation, &[1, c, d])?;
        if i >= c {
            return Err(invalid("adaln_chunk", format!("chunk {i} of {c}")));
        }
        let te = self.value(e)?.contiguous_in(self.pool());
        let tm = self.value(modulation)?.contiguous_in(self.pool());
        let mut out = self.pool().take(b * t * d);
        {
            let (es, ms) = (te.as_slice().unwrap_or(&[]), tm.as_slice().unwrap_or(&[]));
            let mrow = &ms[i * d..(i + 1) * d];
            par_rows(&mut out, d, |r, o| {
                let src = &es[(r * c + i) * d..(r * c + i + 1) * d];
                for ((v, a), m) in o.iter_mut().zip(src).zip(mrow) {
                    *v = a + m;
                }
            });
        }
        let y = Tensor::pooled(out, &[b, t, d], self.pool());
        self.push_op("adaln_chunk", y, &[e, modulation], move |ctx, g| {
            let g3 = g.reshape(&[b, t, 1, d])?;
            ctx.accum_narrow(e, &[b, t, c, d], 2, i, &g3)?;
            if ctx.needs(modulation) {
                let gs = g.contiguous();
                let mut dm = vec![0.0f32; c * d];
                for row in gs.as_slice().unwrap_or(&[]).chunks(d) {
                    for (a, v) in dm[i * d..(i + 1) * d].iter_mut().zip(row) {
                        *a += *v;
                    }
                }
                ctx.accum(modulation, Tensor::from_vec(dm, &[1, c, d])?)?;
            }
            Ok(())
        })
    }

    /// Embedding lookup: rows `ids` of `table`. Ids out of range are an error.
    ///
    /// # Shapes
    /// `table: [V, D]`, `ids: ids_shape` (flattened `ids.len()`) → `[ids_shape.., D]`.
    pub fn embedding(&mut self, table: Var, ids: &[usize], ids_shape: &[usize]) -> Result<Var> {
        self.check(&[table])?;
        let s = self.expect_rank("embedding", "table", table, 2)?;
        let (v, d) = (s[0], s[1]);
        if ids_shape.iter().product::<usize>() != ids.len() {
            return Err(shape_err(
                "embedding",
                "ids",
                format!("{} ids for shape {ids_shape:?}", ids_shape.iter().product::<usize>()),
                &[ids.len()],
            ));
        }
        if let Some((i, bad)) = ids.iter().enumerate().find(|(_, id)| **id >= v) {
            return Err(invalid("embedding", format!("ids[{i}] = {bad} out of range for a table of {v} rows")));
        }
        let tt = self.value(table)?.contiguous_in(self.pool());
        let ts = tt.as_slice().unwrap_or(&[]);
        let mut out = self.pool().take(ids.len() * d);
        for (o, id) in out.chunks_mut(d).zip(ids) {
            o.copy_from_slice(&ts[id * d..(id + 1) * d]);
        }
        let mut oshape = ids_shape.to_vec();
        oshape.push(d);
        let y = Tensor::pooled(out, &oshape, self.pool());
        let ids = ids.to_vec();
        self.push_op("embedding", y, &[table], move |ctx, g| {
            let pool = ctx.pool().clone();
            let g = g.contiguous_in(&pool);
            let gs = g.as_slice().unwrap_or(&[]);
            let mut dt = pool.take_zeroed(v * d);
            for (gr, id) in gs.chunks(d).zip(&ids) {
                for (a, b) in dt[id * d..(id + 1) * d].iter_mut().zip(gr) {
                    *a += *b;
                }
            }
            ctx.accum(table, Tensor::pooled(dt, &[v, d], &pool))
        })
    }

    /// Masked mean squared error: `Σ m·(p − t)² / Σ m` (0 when the mask is all zero).
    /// The mask is a constant; `target` gets a gradient if it needs one.
    ///
    /// # Shapes
    /// `pred, target: [..]` (same shape), `mask`: broadcastable to it (e.g. `[B, T, 1]`) → `[]`.
    pub fn masked_mse(&mut self, pred: Var, target: Var, mask: &Tensor) -> Result<Var> {
        self.check(&[pred, target])?;
        let tp = self.value(pred)?.contiguous_in(self.pool());
        let tt = self.value(target)?.contiguous_in(self.pool());
        if tp.shape() != tt.shape() {
            return Err(shape_err("masked_mse", "target", format!("{:?} (pred)", tp.shape()), tt.shape()));
        }
        let tm = mask
            .broadcast_to(tp.shape())
            .map_err(|_| shape_err("masked_mse", "mask", format!("broadcastable to {:?}", tp.shape()), mask.shape()))?
            .contiguous_in(self.pool());
        mask.check_finite("mask", "masked_mse")?;
        let (ps, ts, ms) = (tp.as_slice().unwrap_or(&[]), tt.as_slice().unwrap_or(&[]), tm.as_slice().unwrap_or(&[]));
        let denom: f64 = ms.iter().map(|m| *m as f64).sum();
        let num: f64 = ps.iter().zip(ts).zip(ms).map(|((p, t), m)| *m as f64 * ((p - t) as f64).powi(2)).sum();
        let loss = if denom > 0.0 { num / denom } else { 0.0 };
        let shape = tp.shape().to_vec();
        self.push_op("masked_mse", Tensor::scalar(loss as f32), &[pred, target], move |ctx, g| {
            let pool = ctx.pool().clone();
            let gv = g.item()?;
            let c = if denom > 0.0 { (2.0 * gv as f64 / denom) as f32 } else { 0.0 };
            let (ps, ts, ms) =
                (tp.as_slice().unwrap_or(&[]), tt.as_slice().unwrap_or(&[]), tm.as_slice().unwrap_or(&[]));
            let mut dp = pool.take(ps.len());
            for i in 0..ps.len() {
                dp[i] = c * ms[i] * (ps[i] - ts[i]);
            }
            if ctx.needs(target) {
                let dt: Vec<f32> = dp.iter().map(|v| -v).collect();
                ctx.accum(target, Tensor::from_vec(dt, &shape)?)?;
            }
            ctx.accum(pred, Tensor::pooled(dp, &shape, &pool))
        })
    }
}

/// Sinusoidal timestep embedding (Wan / DiT convention: `[cos(t·f_i) | sin(t·f_i)]` with
/// `f_i = 10000^(−i/half)`), computed in f64 and rounded to f32. Not differentiable in `t`
/// (timesteps are data).
///
/// # Shapes
/// `t: [N]` → `[N, dim]` (`dim` even).
pub fn timestep_embedding(t: &[f32], dim: usize) -> Result<Tensor> {
    if dim == 0 || !dim.is_multiple_of(2) {
        return Err(invalid("timestep_embedding", format!("dim must be even and > 0, got {dim}")));
    }
    if let Some(i) = t.iter().position(|v| !v.is_finite()) {
        return Err(crate::engine::error::EngineError::NonFinite {
            tensor: "t".into(),
            context: format!("timestep_embedding, index {i}"),
        });
    }
    let half = dim / 2;
    let freqs: Vec<f64> = (0..half).map(|i| 10000f64.powf(-(i as f64) / half as f64)).collect();
    let mut out: Vec<f32> = Vec::with_capacity(t.len() * dim);
    for (n, &tv) in t.iter().enumerate() {
        // tokens of one block share their timestep: reuse the previous row
        if n > 0 && t[n - 1].to_bits() == tv.to_bits() {
            let start = out.len() - dim;
            out.extend_from_within(start..);
            continue;
        }
        let tv = tv as f64;
        out.extend(freqs.iter().map(|f| (tv * f).cos() as f32));
        out.extend(freqs.iter().map(|f| (tv * f).sin() as f32));
    }
    Tensor::from_vec(out, &[t.len(), dim])
}
