//! Elementwise and broadcast arithmetic, GELU (tanh form), SiLU.
//!
//! Binary ops follow numpy broadcasting; the backward of a broadcast input sums the output
//! gradient over the broadcast dimensions ([`sum_to_shape`]).

use std::sync::Arc;

use super::par_flat;
use crate::engine::autodiff::{Graph, Var};
use crate::engine::cpu::{fast_exp, simd, BufferPool};
use crate::engine::error::{shape_err, Result};
use crate::engine::tensor::{broadcast_shapes, contiguous_strides, numel_of, Tensor};

/// Sum `g` down to `shape` (the inverse of broadcasting `shape` up to `g.shape()`).
pub fn sum_to_shape(g: &Tensor, shape: &[usize], pool: &Arc<BufferPool>) -> Result<Tensor> {
    if g.shape() == shape {
        return Ok(g.clone());
    }
    let gs = g.shape().to_vec();
    let r = gs.len();
    if shape.len() > r {
        return Err(shape_err("sum_to_shape", "target", format!("rank <= {r}"), shape));
    }
    let lead = r - shape.len();
    let tstr = contiguous_strides(shape);
    let mut strides = vec![0usize; r];
    for i in lead..r {
        let s = shape[i - lead];
        if s == gs[i] {
            strides[i] = tstr[i - lead];
        } else if s != 1 {
            return Err(shape_err("sum_to_shape", "target", format!("broadcastable to {gs:?}"), shape));
        }
    }
    let g = g.contiguous_in(pool);
    let src = g.as_slice().unwrap_or(&[]);
    let mut out = pool.take_zeroed(numel_of(shape));
    if !out.is_empty() && is_leading_broadcast(shape, &gs) {
        let p = out.len();
        for chunk in src.chunks(p) {
            for (o, v) in out.iter_mut().zip(chunk) {
                *o += *v;
            }
        }
        return Ok(Tensor::pooled(out, shape, pool));
    }
    if r == 0 {
        out[0] = src.first().copied().unwrap_or(0.0);
        return Ok(Tensor::pooled(out, shape, pool));
    }
    let last = gs[r - 1];
    let ls = strides[r - 1];
    let mut idx = vec![0usize; r];
    let mut base = 0usize;
    for row in src.chunks(last.max(1)) {
        if ls == 0 {
            out[base] += row.iter().sum::<f32>();
        } else {
            for (j, v) in row.iter().enumerate() {
                out[base + j * ls] += *v;
            }
        }
        // advance outer multi-index
        let mut d = r - 1;
        while d > 0 {
            d -= 1;
            idx[d] += 1;
            base += strides[d];
            if idx[d] < gs[d] {
                break;
            }
            base -= strides[d] * idx[d];
            idx[d] = 0;
        }
    }
    Ok(Tensor::pooled(out, shape, pool))
}

/// True if `small` broadcasts to `full` only by adding/expanding leading dimensions, so its
/// contiguous elements repeat with period `numel(small)`.
fn is_leading_broadcast(small: &[usize], full: &[usize]) -> bool {
    let lead = full.len() - small.len().min(full.len());
    let s: Vec<usize> = std::iter::repeat_n(1, lead).chain(small.iter().copied()).collect();
    // find the first dim where s == full and from then on all match
    match (0..full.len()).find(|&i| s[i..] == full[i..]) {
        Some(i) => s[..i].iter().all(|&d| d == 1),
        None => s.iter().all(|&d| d == 1),
    }
}

/// Apply `f` elementwise to broadcast `a`, `b`.
pub fn binary_forward(
    op: &'static str,
    a: &Tensor,
    b: &Tensor,
    pool: &Arc<BufferPool>,
    f: impl Fn(f32, f32) -> f32 + Sync + Send,
) -> Result<Tensor> {
    let shape = broadcast_shapes(a.shape(), b.shape())
        .ok_or_else(|| shape_err(op, "rhs", format!("broadcastable with lhs {:?}", a.shape()), b.shape()))?;
    let n = numel_of(&shape);
    if let (Some(x), Some(y)) = (a.as_slice(), b.as_slice()) {
        // fast paths: same shape, or one operand repeating with period = its length
        // (it broadcasts only over leading dims, e.g. [1, 1, 6, D] against [B, T, 6, D]).
        let (px, py) = (x.len(), y.len());
        if n > 0
            && px > 0
            && py > 0
            && (px == n || is_leading_broadcast(a.shape(), &shape))
            && (py == n || is_leading_broadcast(b.shape(), &shape))
        {
            let mut out = pool.take(n);
            if px == n && py == n {
                par_flat(&mut out, |s, o| {
                    let n = o.len();
                    simd::map2(o, &x[s..s + n], &y[s..s + n], &f)
                });
            } else {
                // chunk the output by the shorter period so the inner loop is a plain zip
                let p = px.min(py);
                let mut rows: Vec<&mut [f32]> = out.chunks_mut(p).collect();
                let row = |r: usize, o: &mut &mut [f32]| {
                    let s = r * p;
                    let xs = &x[s % px..s % px + o.len()];
                    let ys = &y[s % py..s % py + o.len()];
                    for ((v, a), b) in o.iter_mut().zip(xs).zip(ys) {
                        *v = f(*a, *b);
                    }
                };
                if crate::engine::cpu::sequential() {
                    rows.iter_mut().enumerate().for_each(|(r, o)| row(r, o));
                } else {
                    use rayon::prelude::*;
                    rows.par_iter_mut().enumerate().for_each(|(r, o)| row(r, o));
                }
            }
            return Ok(Tensor::pooled(out, &shape, pool));
        }
    }
    let av = a.broadcast_to(&shape)?.contiguous_in(pool);
    let bv = b.broadcast_to(&shape)?.contiguous_in(pool);
    let (x, y) = (av.as_slice().unwrap_or(&[]), bv.as_slice().unwrap_or(&[]));
    let mut out = pool.take(n);
    par_flat(&mut out, |s, o| {
        for (i, v) in o.iter_mut().enumerate() {
            *v = f(x[s + i], y[s + i]);
        }
    });
    Ok(Tensor::pooled(out, &shape, pool))
}

/// Apply `f` elementwise.
pub fn unary_forward(x: &Tensor, pool: &Arc<BufferPool>, f: impl Fn(f32) -> f32 + Sync + Send) -> Tensor {
    let xv = x.contiguous_in(pool);
    let xs = xv.as_slice().unwrap_or(&[]);
    let mut out = pool.take(xs.len());
    par_flat(&mut out, |s, o| {
        let n = o.len();
        simd::map1(o, &xs[s..s + n], &f)
    });
    Tensor::pooled(out, x.shape(), pool)
}

const GELU_C: f32 = 0.797_884_6; // sqrt(2/pi)
const GELU_A: f32 = 0.044_715;

/// `tanh` through [`fast_exp`] (vectorises; abs error ≲ 1e-7).
#[inline(always)]
pub fn fast_tanh(u: f32) -> f32 {
    let e = fast_exp(-2.0 * u.abs());
    let t = (1.0 - e) / (1.0 + e);
    t.copysign(u)
}

/// GELU, tanh approximation (PyTorch `approximate="tanh"`).
#[inline(always)]
pub fn gelu_tanh_scalar(x: f32) -> f32 {
    // ½·(1 + tanh u) = σ(2u): one exponential and one division, no sign juggling
    x / (1.0 + fast_exp(-2.0 * GELU_C * (x + GELU_A * x * x * x)))
}

/// d/dx of [`gelu_tanh_scalar`].
#[inline(always)]
pub fn gelu_tanh_grad(x: f32) -> f32 {
    let t = fast_tanh(GELU_C * (x + GELU_A * x * x * x));
    0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * GELU_C * (1.0 + 3.0 * GELU_A * x * x)
}

/// Logistic sigmoid.
#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + fast_exp(-x))
}

impl Graph {
    fn binary(
        &mut self,
        op: &'static str,
        a: Var,
        b: Var,
        f: impl Fn(f32, f32) -> f32 + Sync + Send,
        grads: impl Fn(f32, f32, f32) -> (f32, f32) + Copy + Send + Sync + 'static,
    ) -> Result<Var> {
        self.check(&[a, b])?;
        let (ta, tb) = (self.value(a)?.clone(), self.value(b)?.clone());
        let out = binary_forward(op, &ta, &tb, self.pool(), f)?;
        let shape = out.shape().to_vec();
        let linear = match op {
            "add" => Some(1.0f32),
            "sub" => Some(-1.0f32),
            _ => None,
        };
        self.push_op(op, out, &[a, b], move |ctx, g| {
            let pool = ctx.pool().clone();
            if let Some(cb) = linear {
                // d(a ± b): the output gradient itself, summed over broadcast dims
                if ctx.needs(a) {
                    ctx.accum(a, sum_to_shape(&g, ta.shape(), &pool)?)?;
                }
                if ctx.needs(b) {
                    let gb = sum_to_shape(&g, tb.shape(), &pool)?;
                    let gb = if cb == 1.0 { gb } else { unary_forward(&gb, &pool, move |v| v * cb) };
                    ctx.accum(b, gb)?;
                }
                return Ok(());
            }
            let av = ta.broadcast_to(&shape)?.contiguous_in(&pool);
            let bv = tb.broadcast_to(&shape)?.contiguous_in(&pool);
            let (x, y) = (av.as_slice().unwrap_or(&[]), bv.as_slice().unwrap_or(&[]));
            let gc = g.contiguous_in(&pool);
            let gs = gc.as_slice().unwrap_or(&[]);
            let (na, nb) = (ctx.needs(a), ctx.needs(b));
            let mut ga = pool.take(gs.len());
            let mut gb = pool.take(gs.len());
            if na {
                par_flat(&mut ga, |s0, ch| {
                    for (((v, a), b), g) in ch.iter_mut().zip(&x[s0..]).zip(&y[s0..]).zip(&gs[s0..]) {
                        *v = grads(*a, *b, *g).0;
                    }
                });
            }
            if nb {
                par_flat(&mut gb, |s0, ch| {
                    for (((v, a), b), g) in ch.iter_mut().zip(&x[s0..]).zip(&y[s0..]).zip(&gs[s0..]) {
                        *v = grads(*a, *b, *g).1;
                    }
                });
            }
            if na {
                let t = Tensor::pooled(ga, &shape, &pool);
                ctx.accum(a, sum_to_shape(&t, ta.shape(), &pool)?)?;
            } else {
                pool.give_back(ga);
            }
            if nb {
                let t = Tensor::pooled(gb, &shape, &pool);
                ctx.accum(b, sum_to_shape(&t, tb.shape(), &pool)?)?;
            } else {
                pool.give_back(gb);
            }
            Ok(())
        })
    }

    /// `a + b` with broadcasting.
    ///
    /// # Shapes
    /// `a`, `b` broadcastable → broadcast shape.
    pub fn add(&mut self, a: Var, b: Var) -> Result<Var> {
        self.binary("add", a, b, |x, y| x + y, |_, _, g| (g, g))
    }

    /// `a - b` with broadcasting.
    ///
    /// # Shapes
    /// `a`, `b` broadcastable → broadcast shape.
    pub fn sub(&mut self, a: Var, b: Var) -> Result<Var> {
        self.binary("sub", a, b, |x, y| x - y, |_, _, g| (g, -g))
    }

    /// `a * b` with broadcasting.
    ///
    /// # Shapes
    /// `a`, `b` broadcastable → broadcast shape.
    pub fn mul(&mut self, a: Var, b: Var) -> Result<Var> {
        self.binary("mul", a, b, |x, y| x * y, |x, y, g| (g * y, g * x))
    }

    /// `a / b` with broadcasting (a zero in `b` gives ±Inf, caught by finite checks).
    ///
    /// # Shapes
    /// `a`, `b` broadcastable → broadcast shape.
    pub fn div(&mut self, a: Var, b: Var) -> Result<Var> {
        self.binary("div", a, b, |x, y| x / y, |x, y, g| (g / y, -g * x / (y * y)))
    }

    fn unary<F, DF>(&mut self, op: &'static str, x: Var, f: F, df: DF) -> Result<Var>
    where
        F: Fn(f32) -> f32 + Copy + Send + Sync + 'static,
        DF: Fn(f32) -> f32 + Copy + Send + Sync + 'static,
    {
        self.check(&[x])?;
        let tx = self.value(x)?.clone();
        let out = unary_forward(&tx, self.pool(), f);
        self.push_op(op, out, &[x], move |ctx, g| {
            let pool = ctx.pool().clone();
            let xv = tx.contiguous_in(&pool);
            let xs = xv.as_slice().unwrap_or(&[]);
            let gc = g.contiguous_in(&pool);
            let gs = gc.as_slice().unwrap_or(&[]);
            let mut o = pool.take(xs.len());
            par_flat(&mut o, |s, ch| {
                let n = ch.len();
                simd::map2(ch, &gs[s..s + n], &xs[s..s + n], |g, x| g * df(x))
            });
            ctx.accum(x, Tensor::pooled(o, tx.shape(), &pool))
        })
    }

    /// GELU with the tanh approximation.
    ///
    /// # Shapes
    /// any → same.
    pub fn gelu_tanh(&mut self, x: Var) -> Result<Var> {
        self.unary("gelu_tanh", x, gelu_tanh_scalar, gelu_tanh_grad)
    }

    /// SiLU `x·σ(x)`.
    ///
    /// # Shapes
    /// any → same.
    pub fn silu(&mut self, x: Var) -> Result<Var> {
        self.unary(
            "silu",
            x,
            |v| v * sigmoid(v),
            |v| {
                let s = sigmoid(v);
                s * (1.0 + v * (1.0 - s))
            },
        )
    }

    /// `x * s + c` for scalars `s`, `c`.
    ///
    /// # Shapes
    /// any → same.
    pub fn affine_scalar(&mut self, x: Var, s: f32, c: f32) -> Result<Var> {
        self.check(&[x])?;
        let tx = self.value(x)?.clone();
        let out = unary_forward(&tx, self.pool(), move |v| v * s + c);
        self.push_op("affine_scalar", out, &[x], move |ctx, g| {
            let pool = ctx.pool().clone();
            ctx.accum(x, unary_forward(&g, &pool, move |v| v * s))
        })
    }

    /// `x * s`.
    ///
    /// # Shapes
    /// any → same.
    pub fn scale(&mut self, x: Var, s: f32) -> Result<Var> {
        self.affine_scalar(x, s, 0.0)
    }
}
