//! Batched matmul with transposes, and linear layers with bias.
//!
//! Legend: `Bt` batch of matrices, `M`, `K`, `N` GEMM sizes, `Din`/`Dout` linear widths,
//! `N = B·T` rows folded from all leading dims so faer sees one large GEMM per linear.

use crate::engine::autodiff::{Graph, Var};
use crate::engine::cpu::{gemm, gemm_tn_splitk, MatView};
use crate::engine::error::{shape_err, Result};
use crate::engine::tensor::Tensor;

impl Graph {
    /// `y = x·Wᵀ + b` over the last axis (PyTorch `nn.Linear` layout).
    ///
    /// # Shapes
    /// `x: [.., Din]`, `w: [Dout, Din]`, `b: [Dout]` → `[.., Dout]`.
    pub fn linear(&mut self, x: Var, w: Var, b: Option<Var>) -> Result<Var> {
        let mut ins = vec![x, w];
        ins.extend(b);
        self.check(&ins)?;
        let tx = self.value(x)?.contiguous_in(self.pool());
        let tw = self.value(w)?.contiguous_in(self.pool());
        if tw.rank() != 2 {
            return Err(shape_err("linear", "weight", "[Dout, Din]", tw.shape()));
        }
        let (dout, din) = (tw.shape()[0], tw.shape()[1]);
        if tx.rank() == 0 || tx.shape()[tx.rank() - 1] != din {
            return Err(shape_err("linear", "input", format!("[.., {din}] (weight is [{dout}, {din}])"), tx.shape()));
        }
        let tb = match b {
            Some(b) => {
                let t = self.value(b)?.contiguous_in(self.pool());
                if t.shape() != [dout] {
                    return Err(shape_err("linear", "bias", format!("[{dout}]"), t.shape()));
                }
                Some(t)
            }
            None => None,
        };
        let n = tx.numel() / din.max(1);
        let mut out = self.pool().take(n * dout);
        let xs = tx.as_slice().unwrap_or(&[]);
        let ws = tw.as_slice().unwrap_or(&[]);
        gemm(
            &mut out,
            n,
            dout,
            dout,
            MatView::new(xs, n, din),
            MatView::new(ws, dout, din).t(),
            false,
            1.0,
            self.cpu().par(),
        )?;
        // the bias after the product: one vectorised add per row (pre-filling the output with
        // it made a `memcpy` call per row, 5% of a Fast chunk)
        if let Some(bs) = tb.as_ref().and_then(|t| t.as_slice()) {
            super::par_rows(&mut out, dout, |_, row| {
                for (o, b) in row.iter_mut().zip(bs) {
                    *o += *b;
                }
            });
        }
        let mut oshape = tx.shape().to_vec();
        if let Some(l) = oshape.last_mut() {
            *l = dout;
        }
        let y = Tensor::pooled(out, &oshape, self.pool());
        let xshape = tx.shape().to_vec();
        self.push_op("linear", y, &ins, move |ctx, g| {
            let pool = ctx.pool().clone();
            let par = ctx.cpu().par();
            let g = g.contiguous_in(&pool);
            let gs = g.as_slice().unwrap_or(&[]);
            let xs = tx.as_slice().unwrap_or(&[]);
            let ws = tw.as_slice().unwrap_or(&[]);
            // dX = G·W and dW = Gᵀ·X straight into the gradients (added when a gradient is
            // there already: an input shared by several linears, such as q/k/v's)
            if let (Some((dx, acc)), _) = ctx.grads_mut2((x, &xshape, false), None)? {
                gemm(dx, n, din, din, MatView::new(gs, n, dout), MatView::new(ws, dout, din), acc, 1.0, par)?;
            }
            let cpu = ctx.cpu().clone();
            if let (Some((dw, acc)), _) = ctx.grads_mut2((w, &[dout, din], false), None)? {
                // the long N = B·T inner dimension split across threads
                gemm_tn_splitk(dw, gs, xs, dout, din, n, acc, &cpu)?;
            }
            if let Some(b) = b {
                if ctx.needs(b) {
                    let db = super::column_sums(n, dout, |r, acc| {
                        for (d, v) in acc.iter_mut().zip(&gs[r * dout..(r + 1) * dout]) {
                            *d += *v;
                        }
                    });
                    ctx.accum(b, Tensor::from_vec(db, &[dout])?)?;
                }
            }
            Ok(())
        })
    }

    /// Batched matmul `C = op(A)·op(B)` with `op` = transpose when `ta` / `tb`.
    ///
    /// # Shapes
    /// `a: [Bt, M, K]` (`[Bt, K, M]` if `ta`) or rank 2 (shared by the batch);
    /// `b: [Bt, K, N]` (`[Bt, N, K]` if `tb`) or rank 2 → `[Bt, M, N]` (rank 2 if both are).
    pub fn matmul(&mut self, a: Var, b: Var, ta: bool, tb: bool) -> Result<Var> {
        self.check(&[a, b])?;
        let tav = self.value(a)?.contiguous_in(self.pool());
        let tbv = self.value(b)?.contiguous_in(self.pool());
        let split = |t: &Tensor, name: &str| -> Result<(Option<usize>, usize, usize)> {
            match t.shape() {
                [r, c] => Ok((None, *r, *c)),
                [bt, r, c] => Ok((Some(*bt), *r, *c)),
                s => Err(shape_err("matmul", name, "rank 2 or 3", s)),
            }
        };
        let (ba, ar, ac) = split(&tav, "a")?;
        let (bb, br, bc) = split(&tbv, "b")?;
        let (m, k) = if ta { (ac, ar) } else { (ar, ac) };
        let (k2, nn) = if tb { (bc, br) } else { (br, bc) };
        if k != k2 {
            return Err(shape_err("matmul", "b", format!("inner size {k} (from a {:?})", tav.shape()), tbv.shape()));
        }
        let bt = match (ba, bb) {
            (Some(x), Some(y)) if x != y => {
                return Err(shape_err("matmul", "b", format!("batch {x} (from a)"), tbv.shape()));
            }
            (Some(x), _) | (None, Some(x)) => Some(x),
            (None, None) => None,
        };
        let nb = bt.unwrap_or(1);
        let (asz, bsz) = (ar * ac, br * bc);
        let (astep, bstep) = (if ba.is_some() { asz } else { 0 }, if bb.is_some() { bsz } else { 0 });
        let mut out = self.pool().take(nb * m * nn);
        {
            let (xs, ys) = (tav.as_slice().unwrap_or(&[]), tbv.as_slice().unwrap_or(&[]));
            for i in 0..nb {
                let av = MatView::new(&xs[i * astep..i * astep + asz], ar, ac);
                let bv = MatView::new(&ys[i * bstep..i * bstep + bsz], br, bc);
                let av = if ta { av.t() } else { av };
                let bv = if tb { bv.t() } else { bv };
                gemm(&mut out[i * m * nn..(i + 1) * m * nn], m, nn, nn, av, bv, false, 1.0, self.cpu().par())?;
            }
        }
        let oshape: Vec<usize> = match bt {
            Some(x) => vec![x, m, nn],
            None => vec![m, nn],
        };
        let y = Tensor::pooled(out, &oshape, self.pool());
        self.push_op("matmul", y, &[a, b], move |ctx, g| {
            let pool = ctx.pool().clone();
            let par = ctx.cpu().par();
            let g = g.contiguous_in(&pool);
            let gs = g.as_slice().unwrap_or(&[]);
            let (xs, ys) = (tav.as_slice().unwrap_or(&[]), tbv.as_slice().unwrap_or(&[]));
            let gv = |i: usize| MatView::new(&gs[i * m * nn..(i + 1) * m * nn], m, nn);
            let opa = |i: usize| {
                let v = MatView::new(&xs[i * astep..i * astep + asz], ar, ac);
                if ta {
                    v.t()
                } else {
                    v
                }
            };
            let opb = |i: usize| {
                let v = MatView::new(&ys[i * bstep..i * bstep + bsz], br, bc);
                if tb {
                    v.t()
                } else {
                    v
                }
            };
            if ctx.needs(a) {
                let mut da = pool.take_zeroed(tav.numel());
                for i in 0..nb {
                    let dst = &mut da[i * astep..i * astep + asz];
                    if ta {
                        // A stored [K, M]: dA = op(B)·dCᵀ
                        gemm(dst, k, m, m, opb(i), gv(i).t(), true, 1.0, par)?;
                    } else {
                        gemm(dst, m, k, k, gv(i), opb(i).t(), true, 1.0, par)?;
                    }
                }
                ctx.accum(a, Tensor::pooled(da, tav.shape(), &pool))?;
            }
            if ctx.needs(b) {
                let mut db = pool.take_zeroed(tbv.numel());
                for i in 0..nb {
                    let dst = &mut db[i * bstep..i * bstep + bsz];
                    if tb {
                        // B stored [N, K]: dB = dCᵀ·op(A)
                        gemm(dst, nn, k, k, gv(i).t(), opa(i), true, 1.0, par)?;
                    } else {
                        gemm(dst, k, nn, nn, opa(i).t(), gv(i), true, 1.0, par)?;
                    }
                }
                ctx.accum(b, Tensor::pooled(db, tbv.shape(), &pool))?;
            }
            Ok(())
        })
    }
}
