//! Fused adaLN ops of a DiT block: the modulation chunks are read straight from the shared
//! time embedding instead of being materialised.
//!
//! Legend: `B` batch, `T` tokens, `D` width, `Te` tokens of the embedding (`T`, or 1 when one
//! embedding serves every token of a sample). `e: [B, Te, 6, D]` is the projected time embedding
//! shared by every block, `m: [1, 6, D]` a block's own modulation table; chunk `c` of the
//! modulation is `e[:, :, c, :] + m[0, c, :]` (Wan's six: shift, scale, gate of the
//! self-attention, then of the FFN).
//!
//! * [`Graph::adaln_modulate`] = `layer_norm(x)·(1 + chunk[i+1]) + chunk[i]` — one pass instead of
//!   two `adaln_chunk`s, a `layer_norm` and a `modulate` (four passes and three `[B, T, D]`
//!   buffers), and one backward instead of four.
//! * [`Graph::adaln_gated_add`] = `x + chunk[i]·y` — instead of `adaln_chunk` + `gated_add`.
//!
//! The unfused sequence is the default of `ForwardOps` (the GPU device runs it); tests check the
//! two agree, values and gradients.

use super::par_rows;
use crate::engine::autodiff::{BackCtx, Graph, Var};
use crate::engine::cpu::simd;
use crate::engine::error::{invalid, shape_err, Result};
use crate::engine::tensor::Tensor;

/// Validated sizes of one fused adaLN call.
#[derive(Clone, Copy)]
struct Sizes {
    b: usize,
    t: usize,
    d: usize,
    /// Embedding tokens `Te` (`t` or 1).
    te: usize,
    /// Chunks of the embedding (6 for a DiT block).
    c: usize,
}

impl Sizes {
    /// Row of the embedding (in units of `[c, d]` blocks) that token row `r` (of `B·T`) reads.
    fn erow(&self, r: usize) -> usize {
        if self.te == self.t {
            r
        } else {
            r / self.t
        }
    }
}

impl Graph {
    fn adaln_sizes(&self, op: &'static str, x: Var, e: Var, m: Var, chunks: usize, i: usize) -> Result<Sizes> {
        self.check(&[x, e, m])?;
        let xs = self.expect_rank(op, "x", x, 3)?;
        let es = self.expect_rank(op, "e", e, 4)?;
        let (b, t, d) = (xs[0], xs[1], xs[2]);
        if d == 0 {
            return Err(shape_err(op, "x", "[B, T, D] with D > 0", &xs));
        }
        if es[0] != b || (es[1] != t && es[1] != 1) || es[3] != d {
            return Err(shape_err(op, "e", format!("[{b}, {t} or 1, C, {d}]"), &es));
        }
        let c = es[2];
        self.expect_shape(op, "modulation", m, &[1, c, d])?;
        if i + chunks > c {
            return Err(invalid(op, format!("chunks {i}..{} of {c}", i + chunks)));
        }
        Ok(Sizes { b, t, d, te: es[1], c })
    }

    /// `layer_norm(x)·(1 + scale) + shift` with `shift = e[:, :, i] + m[0, i]` and
    /// `scale = e[:, :, i + 1] + m[0, i + 1]` (see the [module docs](self)).
    ///
    /// # Shapes
    /// `x: [B, T, D]`, `e: [B, T or 1, C, D]`, `m: [1, C, D]`, `i + 1 < C` → `[B, T, D]`.
    pub fn adaln_modulate(&mut self, x: Var, e: Var, m: Var, i: usize, eps: f32) -> Result<Var> {
        let op = "adaln_modulate";
        let sz = self.adaln_sizes(op, x, e, m, 2, i)?;
        let Sizes { b, t, d, te, c } = sz;
        let n = b * t;
        let tx = self.value(x)?.contiguous_in(self.pool());
        let tee = self.value(e)?.contiguous_in(self.pool());
        let tm = self.value(m)?.contiguous_in(self.pool());
        let (xs, es, ms) = (tx.as_slice().unwrap_or(&[]), tee.as_slice().unwrap_or(&[]), tm.as_slice().unwrap_or(&[]));
        let (msh, msc) = (&ms[i * d..(i + 1) * d], &ms[(i + 1) * d..(i + 2) * d]);
        // [mean, rstd] per row
        let mut stats = self.pool().take(2 * n);
        par_rows(&mut stats, 2, |r, st| {
            let row = &xs[r * d..(r + 1) * d];
            st[0] = simd::sum_shifted(row, 0.0, false) / d as f32;
            st[1] = 1.0 / (simd::sum_shifted(row, st[0], true) / d as f32 + eps).sqrt();
        });
        let mut out = self.pool().take(n * d);
        {
            let st = &stats;
            par_rows(&mut out, d, |r, o| {
                let row = &xs[r * d..(r + 1) * d];
                let (mean, rstd) = (st[2 * r], st[2 * r + 1]);
                let eb = sz.erow(r) * c * d;
                let (esh, esc) = (&es[eb + i * d..eb + (i + 1) * d], &es[eb + (i + 1) * d..eb + (i + 2) * d]);
                for j in 0..d {
                    o[j] = (row[j] - mean) * rstd * (1.0 + esc[j] + msc[j]) + esh[j] + msh[j];
                }
            });
        }
        let y = Tensor::pooled(out, &[b, t, d], self.pool());
        let stats = Tensor::pooled(stats, &[n, 2], self.pool());
        self.push_op(op, y, &[x, e, m], move |ctx, g| {
            let pool = ctx.pool().clone();
            let g = g.contiguous_in(&pool);
            let (gs, xs, es, ms, st) = (
                g.as_slice().unwrap_or(&[]),
                tx.as_slice().unwrap_or(&[]),
                tee.as_slice().unwrap_or(&[]),
                tm.as_slice().unwrap_or(&[]),
                stats.as_slice().unwrap_or(&[]),
            );
            let msc = &ms[(i + 1) * d..(i + 2) * d];
            let (ne, nm) = (ctx.needs(e), ctx.needs(m));
            // per-token embeddings (the rows of e's gradient are x's rows): one pass writes dx,
            // adds d shift = g and d scale = g·x̂ into e's gradient and sums both for the table
            let fused_e = te == t;
            let FusedOut { dv: dx, wv: wx, acc: accx, de: dev, we } = fused_outputs(ctx, x, e, sz)?;
            let sum_w = if nm && fused_e { 2 * d } else { 0 };
            let sums = super::par_rows2_sums(n, dx, wx, dev, we, sum_w, |r, o, erow, acc| {
                let eb = sz.erow(r) * c * d + (i + 1) * d;
                let (gr, esc) = (&gs[r * d..(r + 1) * d], &es[eb..eb + d]);
                let (xr, mean, rstd) = (&xs[r * d..(r + 1) * d], st[2 * r], st[2 * r + 1]);
                if !o.is_empty() {
                    // dx̂ = g·(1 + scale); dx = rstd·(dx̂ − mean(dx̂) − x̂·mean(dx̂·x̂))
                    let (s1, s2) = modulated_sums(gr, esc, msc, xr, mean, rstd);
                    let (m1, m2) = (s1 / d as f32, s2 / d as f32);
                    let it = o.iter_mut().zip(gr).zip(esc).zip(msc).zip(xr);
                    if accx {
                        for ((((v, g), a), b), x) in it {
                            *v += rstd * (g * (1.0 + a + b) - m1 - (x - mean) * rstd * m2);
                        }
                    } else {
                        for ((((v, g), a), b), x) in it {
                            *v = rstd * (g * (1.0 + a + b) - m1 - (x - mean) * rstd * m2);
                        }
                    }
                }
                if !erow.is_empty() {
                    let (dsh, dsc) = erow[i * d..(i + 2) * d].split_at_mut(d);
                    for (((a, s), g), x) in dsh.iter_mut().zip(dsc.iter_mut()).zip(gr).zip(xr) {
                        *a += g;
                        *s += g * (x - mean) * rstd;
                    }
                }
                if !acc.is_empty() {
                    let (dsh, dsc) = acc.split_at_mut(d);
                    for (((a, s), g), x) in dsh.iter_mut().zip(dsc.iter_mut()).zip(gr).zip(xr) {
                        *a += g;
                        *s += g * (x - mean) * rstd;
                    }
                }
            });
            if nm && fused_e {
                ctx.accum(m, Tensor::from_vec(table_grad(&sums, c, d, i, 2), &[1, c, d])?)?;
            }
            if (ne || nm) && !fused_e {
                // one embedding row per sample: [B, 2, D] sums over each sample's tokens
                let mut de = pool.take(b * te * 2 * d);
                par_rows(&mut de, 2 * d, |q, o| {
                    o.fill(0.0);
                    let (dsh, dsc) = o.split_at_mut(d);
                    for r in q * t..(q + 1) * t {
                        let (gr, xr) = (&gs[r * d..(r + 1) * d], &xs[r * d..(r + 1) * d]);
                        let (mean, rstd) = (st[2 * r], st[2 * r + 1]);
                        for (((a, s), g), x) in dsh.iter_mut().zip(dsc.iter_mut()).zip(gr).zip(xr) {
                            *a += g;
                            *s += g * (x - mean) * rstd;
                        }
                    }
                });
                if nm {
                    ctx.accum(m, Tensor::from_vec(table_grad(&de, c, d, i, 2), &[1, c, d])?)?;
                }
                if ne {
                    let de = Tensor::pooled(de, &[b, te, 2, d], &pool);
                    ctx.accum_narrow(e, &[b, te, c, d], 2, i, &de)?;
                }
            }
            Ok(())
        })
    }

    /// Gated residual `x + gate·y` with `gate = e[:, :, i] + m[0, i]` (see the
    /// [module docs](self)).
    ///
    /// # Shapes
    /// `x, y: [B, T, D]`, `e: [B, T or 1, C, D]`, `m: [1, C, D]`, `i < C` → `[B, T, D]`.
    pub fn adaln_gated_add(&mut self, x: Var, e: Var, m: Var, i: usize, y: Var) -> Result<Var> {
        let op = "adaln_gated_add";
        let sz = self.adaln_sizes(op, x, e, m, 1, i)?;
        let Sizes { b, t, d, te, c } = sz;
        self.check(&[y])?;
        self.expect_shape(op, "y", y, &[b, t, d])?;
        let n = b * t;
        let tx = self.value(x)?.contiguous_in(self.pool());
        let ty = self.value(y)?.contiguous_in(self.pool());
        let tee = self.value(e)?.contiguous_in(self.pool());
        let tm = self.value(m)?.contiguous_in(self.pool());
        let (xs, ys, es, ms) = (
            tx.as_slice().unwrap_or(&[]),
            ty.as_slice().unwrap_or(&[]),
            tee.as_slice().unwrap_or(&[]),
            tm.as_slice().unwrap_or(&[]),
        );
        let mg = &ms[i * d..(i + 1) * d];
        let mut out = self.pool().take(n * d);
        par_rows(&mut out, d, |r, o| {
            let eb = sz.erow(r) * c * d + i * d;
            let (xr, yr, eg) = (&xs[r * d..(r + 1) * d], &ys[r * d..(r + 1) * d], &es[eb..eb + d]);
            for j in 0..d {
                o[j] = xr[j] + (eg[j] + mg[j]) * yr[j];
            }
        });
        let outt = Tensor::pooled(out, &[b, t, d], self.pool());
        self.push_op(op, outt, &[x, e, m, y], move |ctx, g| {
            let pool = ctx.pool().clone();
            let g = g.contiguous_in(&pool);
            let (gs, ys, es, ms) = (
                g.as_slice().unwrap_or(&[]),
                ty.as_slice().unwrap_or(&[]),
                tee.as_slice().unwrap_or(&[]),
                tm.as_slice().unwrap_or(&[]),
            );
            let mg = &ms[i * d..(i + 1) * d];
            ctx.accum(x, g.clone())?;
            let (ne, nm) = (ctx.needs(e), ctx.needs(m));
            // per-token embeddings: one pass writes dy, adds d gate = g·y into e's gradient and
            // sums it for the table
            let fused_e = te == t;
            let FusedOut { dv: dy, wv: wy, acc: accy, de: dev, we } = fused_outputs(ctx, y, e, sz)?;
            let sum_w = if nm && fused_e { d } else { 0 };
            let sums = super::par_rows2_sums(n, dy, wy, dev, we, sum_w, |r, o, erow, acc| {
                let eb = sz.erow(r) * c * d + i * d;
                let (gr, yr, eg) = (&gs[r * d..(r + 1) * d], &ys[r * d..(r + 1) * d], &es[eb..eb + d]);
                if !o.is_empty() {
                    let it = o.iter_mut().zip(gr).zip(eg).zip(mg);
                    if accy {
                        for (((v, g), a), b) in it {
                            *v += g * (a + b);
                        }
                    } else {
                        for (((v, g), a), b) in it {
                            *v = g * (a + b);
                        }
                    }
                }
                if !erow.is_empty() {
                    for ((a, g), y) in erow[i * d..(i + 1) * d].iter_mut().zip(gr).zip(yr) {
                        *a += g * y;
                    }
                }
                if !acc.is_empty() {
                    for ((a, g), y) in acc.iter_mut().zip(gr).zip(yr) {
                        *a += g * y;
                    }
                }
            });
            if nm && fused_e {
                ctx.accum(m, Tensor::from_vec(table_grad(&sums, c, d, i, 1), &[1, c, d])?)?;
            }
            if (ne || nm) && !fused_e {
                // d gate = g·y summed over each sample's tokens, [B, 1, D]
                let mut de = pool.take(b * te * d);
                par_rows(&mut de, d, |q, o| {
                    o.fill(0.0);
                    for r in q * t..(q + 1) * t {
                        for ((a, g), y) in o.iter_mut().zip(&gs[r * d..(r + 1) * d]).zip(&ys[r * d..(r + 1) * d]) {
                            *a += g * y;
                        }
                    }
                });
                if nm {
                    ctx.accum(m, Tensor::from_vec(table_grad(&de, c, d, i, 1), &[1, c, d])?)?;
                }
                if ne {
                    let de = Tensor::pooled(de, &[b, te, 1, d], &pool);
                    ctx.accum_narrow(e, &[b, te, c, d], 2, i, &de)?;
                }
            }
            Ok(())
        })
    }
}

/// `(Σ_j u[j], Σ_j u[j]·x̂[j])` with `u = g·(1 + a + b)` and `x̂ = (x − mean)·rstd`, in 8
/// independent lanes (so it vectorises): the two row means of LayerNorm's backward.
fn modulated_sums(g: &[f32], a: &[f32], b: &[f32], x: &[f32], mean: f32, rstd: f32) -> (f32, f32) {
    const L: usize = 8;
    let n = g.len().min(a.len()).min(b.len()).min(x.len());
    let (mut s1, mut s2) = ([0.0f32; L], [0.0f32; L]);
    let full = n / L * L;
    for c in (0..full).step_by(L) {
        for l in 0..L {
            let u = g[c + l] * (1.0 + a[c + l] + b[c + l]);
            s1[l] += u;
            s2[l] += u * (x[c + l] - mean) * rstd;
        }
    }
    let (mut t1, mut t2): (f32, f32) = (s1.iter().sum(), s2.iter().sum());
    for j in full..n {
        let u = g[j] * (1.0 + a[j] + b[j]);
        t1 += u;
        t2 += u * (x[j] - mean) * rstd;
    }
    (t1, t2)
}

/// Where a fused adaLN backward writes: the gradient of its input `v` (`[B, T, D]`, rows `wv`
/// wide, 0 when `v` needs none; `acc`: add to what is there) and, with per-token embeddings,
/// the rows of the shared embedding's gradient (`we = C·D` wide, 0 when not written here).
struct FusedOut<'a> {
    dv: &'a mut [f32],
    wv: usize,
    acc: bool,
    de: &'a mut [f32],
    we: usize,
}

fn fused_outputs<'a>(ctx: &'a mut BackCtx<'_>, v: Var, e: Var, sz: Sizes) -> Result<FusedOut<'a>> {
    let Sizes { b, t, d, te, c } = sz;
    let eshape = [b, te, c, d];
    let (gv, ge) = ctx.grads_mut2((v, &[b, t, d], false), (te == t).then_some((e, &eshape[..], true)))?;
    let acc = gv.as_ref().is_some_and(|g| g.1);
    let (dv, wv) = gv.map(|g| (g.0, d)).unwrap_or((&mut [][..], 0));
    let (de, we) = ge.map(|g| (g.0, c * d)).unwrap_or((&mut [][..], 0));
    Ok(FusedOut { dv, wv, acc, de, we })
}

/// The modulation table's gradient `[C, D]` from per-row chunk gradients `de: [rows, k, D]` of
/// chunks `i..i + k` (summed over the rows; the other chunks get 0).
fn table_grad(de: &[f32], c: usize, d: usize, i: usize, k: usize) -> Vec<f32> {
    let mut dm = vec![0.0f32; c * d];
    for row in de.chunks_exact(k * d) {
        for (a, v) in dm[i * d..(i + k) * d].iter_mut().zip(row) {
            *a += *v;
        }
    }
    dm
}
