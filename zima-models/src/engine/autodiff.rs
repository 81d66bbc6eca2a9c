//! Reverse-mode autodiff on a tape.
//!
//! **Design.** A [`Graph`] is built fresh for every forward pass. Each op method (`g.linear`,
//! `g.attention`, …, defined next to its kernels in [`super::ops`]) computes its output eagerly on
//! the CPU and, if any input needs a gradient, pushes a node holding a boxed backward closure
//! that captures exactly what its backward needs (e.g. attention keeps its output and one
//! log-sum-exp per row, never the `Tq×Tk` probabilities). [`Graph::backward`] walks the tape in
//! reverse, calling each closure with the gradient of its output; closures add into their
//! inputs' gradients through [`BackCtx`], skipping inputs that need none (constants, frozen
//! parameters, cached K/V of another model). Leaf gradients of parameters go into the
//! [`ParamStore`]'s contiguous buckets; gradients of [`Graph::leaf`] inputs are returned in
//! [`Grads`].
//!
//! A tape (rather than hand-written per-layer backward) keeps every op's backward next to its
//! forward, testable on its own by finite differences, and composable into new blocks without
//! writing more backward code. `Graph::no_grad` records nothing (inference).

use std::collections::HashMap;
use std::sync::Arc;

use super::cpu::{BufferPool, Cpu};
use super::error::{invalid, shape_err, EngineError, Result};
use super::param::{ParamId, ParamStore};
use super::tensor::Tensor;

/// Handle of a value on a [`Graph`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Var(pub(crate) usize);

impl Var {
    /// Position on the tape.
    pub fn index(self) -> usize {
        self.0
    }
}

pub(crate) type BackwardFn = Box<dyn FnOnce(&mut BackCtx<'_>, Tensor) -> Result<()> + Send>;

struct Node {
    value: Tensor,
    requires_grad: bool,
    param: Option<ParamId>,
    wants_grad: bool,
    backward: Option<BackwardFn>,
    op: &'static str,
}

/// The tape of one forward pass.
pub struct Graph {
    nodes: Vec<Node>,
    cpu: Cpu,
    record: bool,
    profile: Option<Profile>,
}

/// Time spent per op (forward: time between consecutive ops, attributed to the later one;
/// backward: each closure), enabled with [`Graph::enable_profile`].
#[derive(Clone, Debug, Default)]
pub struct Profile {
    last: Option<std::time::Instant>,
    /// `(op, forward seconds, backward seconds, calls)`.
    pub rows: Vec<(&'static str, f64, f64, usize)>,
}

impl Profile {
    fn add(&mut self, op: &'static str, fwd: f64, bwd: f64) {
        match self.rows.iter_mut().find(|r| r.0 == op) {
            Some(r) => {
                r.1 += fwd;
                r.2 += bwd;
                if bwd == 0.0 {
                    r.3 += 1;
                }
            }
            None => self.rows.push((op, fwd, bwd, 1)),
        }
    }

    /// A printable table sorted by total time.
    pub fn table(&self) -> String {
        let mut rows = self.rows.clone();
        rows.sort_by(|a, b| (b.1 + b.2).total_cmp(&(a.1 + a.2)));
        let mut s = format!("{:<16} {:>10} {:>10} {:>7}\n", "op", "fwd ms", "bwd ms", "calls");
        for (op, f, b, n) in rows {
            s += &format!("{op:<16} {:>10.1} {:>10.1} {n:>7}\n", f * 1e3, b * 1e3);
        }
        s
    }
}

/// What a backward closure sees: the device and the gradient accumulators.
pub struct BackCtx<'a> {
    cpu: &'a Cpu,
    grads: &'a mut [Option<Tensor>],
    needs: &'a [bool],
}

impl BackCtx<'_> {
    /// The CPU device.
    pub fn cpu(&self) -> &Cpu {
        self.cpu
    }

    /// The buffer pool.
    pub fn pool(&self) -> &Arc<BufferPool> {
        self.cpu.pool()
    }

    /// Does `v` need a gradient?
    pub fn needs(&self, v: Var) -> bool {
        self.needs.get(v.0).copied().unwrap_or(false)
    }

    /// Add `g` to the gradient of `v` (ignored if `v` needs none).
    pub fn accum(&mut self, v: Var, g: Tensor) -> Result<()> {
        if !self.needs(v) {
            return Ok(());
        }
        let slot = self.grads.get_mut(v.0).ok_or(EngineError::UnknownVar(v.0))?;
        match slot {
            None => *slot = Some(g),
            Some(acc) => {
                if acc.shape() != g.shape() {
                    return Err(shape_err("backward", "gradient", format!("{:?}", acc.shape()), g.shape()));
                }
                let gs = g.contiguous();
                let src = gs.as_slice().unwrap_or(&[]);
                add_into(acc.data_mut(), src);
            }
        }
        Ok(())
    }
}

impl BackCtx<'_> {
    /// The gradient buffers of two different vars at once, for kernels that write both in one
    /// pass. Each request is `(v, shape, zeroed)` (the second is optional). The answer for a
    /// request is `None` when `v` needs no gradient (or was not asked for), else
    /// `(buffer, accumulate)`: `accumulate` is true when `v` had a gradient (add to it), false
    /// when the buffer is fresh. A fresh buffer is zero-filled when `zeroed` (for kernels that
    /// add into part of it), else left as the pool gives it (the kernel overwrites it all).
    #[allow(clippy::type_complexity)]
    pub fn grads_mut2(
        &mut self,
        a: (Var, &[usize], bool),
        b: Option<(Var, &[usize], bool)>,
    ) -> Result<(Option<(&mut [f32], bool)>, Option<(&mut [f32], bool)>)> {
        if let Some(b) = &b {
            if a.0 == b.0 {
                if self.needs(a.0) {
                    return Err(invalid("backward", format!("var {} asked for twice", a.0 .0)));
                }
                return Ok((None, None));
            }
        }
        let fa = self.prepare_grad(a.0, a.1, a.2)?;
        let Some(b) = b else {
            let ga = match (fa, self.grads.get_mut(a.0 .0).and_then(|s| s.as_mut())) {
                (Some(fresh), Some(t)) => Some((t.data_mut(), !fresh)),
                _ => None,
            };
            return Ok((ga, None));
        };
        let fb = self.prepare_grad(b.0, b.1, b.2)?;
        // two distinct slots: split between them (lo < hi)
        let (lo, hi, swap) = if a.0 .0 < b.0 .0 { (a.0 .0, b.0 .0, false) } else { (b.0 .0, a.0 .0, true) };
        let (head, tail) = self.grads.split_at_mut(hi.min(self.grads.len()));
        let first = head.get_mut(lo).and_then(|s| s.as_mut()).map(|t| t.data_mut());
        let second = tail.first_mut().and_then(|s| s.as_mut()).map(|t| t.data_mut());
        let (ga, gb) = if swap { (second, first) } else { (first, second) };
        Ok((ga.zip(fa).map(|(g, f)| (g, !f)), gb.zip(fb).map(|(g, f)| (g, !f))))
    }

    /// Makes sure `v`'s gradient slot holds a `shape` tensor when `v` needs one; `Some(true)`
    /// when it was created here (fresh), `Some(false)` when it existed, `None` when no gradient.
    fn prepare_grad(&mut self, v: Var, shape: &[usize], zeroed: bool) -> Result<Option<bool>> {
        if !self.needs(v) {
            return Ok(None);
        }
        let pool = self.cpu.pool().clone();
        let slot = self.grads.get_mut(v.0).ok_or(EngineError::UnknownVar(v.0))?;
        match slot {
            Some(acc) if acc.shape() != shape => {
                Err(shape_err("backward", "gradient", format!("{shape:?}"), acc.shape()))
            }
            Some(_) => Ok(Some(false)),
            None => {
                let n = shape.iter().product();
                let buf = if zeroed { pool.take_zeroed(n) } else { pool.take(n) };
                *slot = Some(Tensor::pooled(buf, shape, &pool));
                Ok(Some(true))
            }
        }
    }
}

impl BackCtx<'_> {
    /// Add `g` into the slice `start..start+len` along `axis` of the gradient of `v` (shape
    /// `full`), creating a zero gradient first if needed: the backward of `narrow`, without a
    /// full-size temporary per slice.
    pub fn accum_narrow(&mut self, v: Var, full: &[usize], axis: usize, start: usize, g: &Tensor) -> Result<()> {
        if !self.needs(v) {
            return Ok(());
        }
        let pool = self.cpu.pool().clone();
        let slot = self.grads.get_mut(v.0).ok_or(EngineError::UnknownVar(v.0))?;
        if slot.is_none() {
            *slot = Some(Tensor::pooled(pool.take_zeroed(full.iter().product()), full, &pool));
        }
        let Some(acc) = slot.as_mut() else {
            return Ok(());
        };
        if acc.shape() != full {
            return Err(shape_err("backward", "gradient", format!("{full:?}"), acc.shape()));
        }
        let len = g.shape().get(axis).copied().unwrap_or(0);
        let outer: usize = full[..axis].iter().product();
        let inner: usize = full[axis + 1..].iter().product();
        let gc = g.contiguous_in(&pool);
        let gs = gc.as_slice().unwrap_or(&[]);
        let dst = acc.data_mut();
        for i in 0..outer {
            let d0 = (i * full[axis] + start) * inner;
            let s0 = i * len * inner;
            add_into(&mut dst[d0..d0 + len * inner], &gs[s0..s0 + len * inner]);
        }
        Ok(())
    }
}

/// `dst += src` elementwise, in parallel chunks when long (gradient accumulation).
fn add_into(dst: &mut [f32], src: &[f32]) {
    use rayon::prelude::*;
    const CH: usize = 1 << 16;
    if dst.len() <= CH || crate::engine::cpu::sequential() {
        for (a, b) in dst.iter_mut().zip(src) {
            *a += *b;
        }
        return;
    }
    dst.par_chunks_mut(CH).zip(src.par_chunks(CH)).for_each(|(d, s)| {
        for (a, b) in d.iter_mut().zip(s) {
            *a += *b;
        }
    });
}

/// Gradients of the [`Graph::leaf`] inputs after [`Graph::backward`].
#[derive(Debug, Default)]
pub struct Grads {
    grads: Vec<Option<Tensor>>,
}

impl Grads {
    /// The gradient of a leaf (`None` if it was not a leaf or got no gradient).
    pub fn get(&self, v: Var) -> Option<&Tensor> {
        self.grads.get(v.0).and_then(|g| g.as_ref())
    }
}

impl Graph {
    /// A recording tape on `cpu`.
    pub fn new(cpu: &Cpu) -> Self {
        Self { nodes: Vec::with_capacity(1024), cpu: cpu.clone(), record: true, profile: None }
    }

    /// Start recording per-op times (see [`Profile`]).
    pub fn enable_profile(&mut self) {
        self.profile = Some(Profile { last: Some(std::time::Instant::now()), rows: vec![] });
    }

    /// The profile so far (forward part; [`Graph::backward_profiled`] adds the backward part).
    pub fn profile(&self) -> Option<&Profile> {
        self.profile.as_ref()
    }

    /// A tape that records nothing (inference): ops only compute values.
    pub fn no_grad(cpu: &Cpu) -> Self {
        Self { nodes: Vec::with_capacity(1024), cpu: cpu.clone(), record: false, profile: None }
    }

    /// The CPU device.
    pub fn cpu(&self) -> &Cpu {
        &self.cpu
    }

    /// The buffer pool.
    pub fn pool(&self) -> &Arc<BufferPool> {
        self.cpu.pool()
    }

    /// Number of values on the tape.
    pub fn len(&self) -> usize {
        self.nodes.len()
    }

    /// True when the tape is empty.
    pub fn is_empty(&self) -> bool {
        self.nodes.is_empty()
    }

    /// The value of `v`.
    pub fn value(&self, v: Var) -> Result<&Tensor> {
        self.nodes.get(v.0).map(|n| &n.value).ok_or(EngineError::UnknownVar(v.0))
    }

    /// The op that produced `v`.
    pub fn op_name(&self, v: Var) -> Result<&'static str> {
        self.nodes.get(v.0).map(|n| n.op).ok_or(EngineError::UnknownVar(v.0))
    }

    /// Does `v` carry a gradient?
    pub fn requires_grad(&self, v: Var) -> bool {
        self.nodes.get(v.0).map(|n| n.requires_grad).unwrap_or(false)
    }

    /// A constant input (no gradient). Fails, naming `name`, if it holds NaN/Inf.
    pub fn constant(&mut self, name: &str, t: Tensor) -> Result<Var> {
        t.check_finite(name, "graph input")?;
        Ok(self.push_leaf(t, false, None, "constant"))
    }

    /// A constant that an earlier pass of the same model produced (a K/V cache reused across
    /// denoising steps or chunks). Unlike [`Graph::constant`] it is not scanned for NaN/Inf:
    /// it was computed from checked inputs, and a non-finite value in it would still reach the
    /// pass's output, which the models check before returning it.
    pub fn cached(&mut self, name: &str, t: Tensor) -> Result<Var> {
        let _ = name; // named like the constants, for symmetry with [`Graph::constant`]
        Ok(self.push_leaf(t, false, None, "constant"))
    }

    /// An input whose gradient [`Graph::backward`] returns in [`Grads`].
    pub fn leaf(&mut self, name: &str, t: Tensor) -> Result<Var> {
        t.check_finite(name, "graph input")?;
        let rg = self.record;
        Ok(self.push_leaf(t, rg, None, "leaf"))
    }

    /// A parameter of `store`; it gets a gradient unless frozen.
    pub fn param(&mut self, store: &ParamStore, id: ParamId) -> Result<Var> {
        let t = store.value(id)?.clone();
        let rg = self.record && !store.is_frozen(id)?;
        Ok(self.push_leaf(t, rg, Some(id), "param"))
    }

    /// A parameter by name.
    pub fn param_named(&mut self, store: &ParamStore, name: &str) -> Result<Var> {
        let id = store.id(name)?;
        self.param(store, id)
    }

    fn push_leaf(&mut self, value: Tensor, requires_grad: bool, param: Option<ParamId>, op: &'static str) -> Var {
        self.nodes.push(Node {
            value,
            requires_grad,
            param,
            wants_grad: param.is_none() && requires_grad,
            backward: None,
            op,
        });
        Var(self.nodes.len() - 1)
    }

    /// Check that every `v` exists; returns whether any needs a gradient.
    pub(crate) fn check(&self, vars: &[Var]) -> Result<bool> {
        let mut any = false;
        for v in vars {
            let n = self.nodes.get(v.0).ok_or(EngineError::UnknownVar(v.0))?;
            any |= n.requires_grad;
        }
        Ok(any && self.record)
    }

    /// Push an op result. `backward` is kept only if an input needs a gradient.
    pub(crate) fn push_op(
        &mut self,
        op: &'static str,
        value: Tensor,
        inputs: &[Var],
        backward: impl FnOnce(&mut BackCtx<'_>, Tensor) -> Result<()> + Send + 'static,
    ) -> Result<Var> {
        let rg = self.check(inputs)?;
        if let Some(p) = &mut self.profile {
            let now = std::time::Instant::now();
            let dt = p.last.map(|l| (now - l).as_secs_f64()).unwrap_or(0.0);
            p.add(op, dt, 0.0);
            p.last = Some(now);
        }
        let bw: Option<BackwardFn> = if rg { Some(Box::new(backward)) } else { None };
        self.nodes.push(Node { value, requires_grad: rg, param: None, wants_grad: false, backward: bw, op });
        Ok(Var(self.nodes.len() - 1))
    }

    /// Backpropagate from a scalar `loss`: parameter gradients are *added* to `store`'s buckets,
    /// leaf gradients are returned. Consumes the tape. Fails if the loss is not finite.
    pub fn backward(self, loss: Var, store: &mut ParamStore) -> Result<Grads> {
        let lv = self.value(loss)?.clone();
        if lv.numel() != 1 {
            return Err(shape_err("backward", "loss", "a single element", lv.shape()));
        }
        lv.check_finite("loss", "backward")?;
        let seed = Tensor::full(lv.shape(), 1.0);
        self.backward_with_seed(loss, seed, store)
    }

    /// Backpropagate a given output gradient `seed` (same shape as `out`).
    pub fn backward_with_seed(self, out: Var, seed: Tensor, store: &mut ParamStore) -> Result<Grads> {
        self.backward_profiled(out, seed, store).map(|r| r.0)
    }

    /// As [`Graph::backward_with_seed`], also returning the [`Profile`] when enabled.
    pub fn backward_profiled(self, out: Var, seed: Tensor, store: &mut ParamStore) -> Result<(Grads, Option<Profile>)> {
        self.backward_inner(out, seed, store, None)
    }

    /// As [`Graph::backward`], calling `done(id, store)` as soon as parameter `id`'s gradient
    /// from this graph is complete in `store` (after its last use's contribution is added), in
    /// the order the pass finishes them: what lets a data-parallel all-reduce start on the
    /// first gradients while the pass computes the rest. Parameters the loss does not reach
    /// are not reported.
    pub fn backward_observed(self, loss: Var, store: &mut ParamStore, done: &mut ParamDone<'_>) -> Result<Grads> {
        let lv = self.value(loss)?.clone();
        if lv.numel() != 1 {
            return Err(shape_err("backward", "loss", "a single element", lv.shape()));
        }
        lv.check_finite("loss", "backward")?;
        let seed = Tensor::full(lv.shape(), 1.0);
        self.backward_inner(loss, seed, store, Some(done)).map(|r| r.0)
    }

    fn backward_inner(
        self,
        out: Var,
        seed: Tensor,
        store: &mut ParamStore,
        mut done: Option<&mut ParamDone<'_>>,
    ) -> Result<(Grads, Option<Profile>)> {
        let mut profile = self.profile.clone();
        let ov = self.value(out)?;
        if ov.shape() != seed.shape() {
            return Err(shape_err("backward", "seed", format!("{:?}", ov.shape()), seed.shape()));
        }
        let n = self.nodes.len();
        let needs: Vec<bool> = self.nodes.iter().map(|n| n.requires_grad).collect();
        let mut grads: Vec<Option<Tensor>> = vec![None; n];
        let mut leaf_grads: Vec<Option<Tensor>> = vec![None; n];
        if !needs[out.0] {
            return Ok((Grads { grads: leaf_grads }, profile));
        }
        grads[out.0] = Some(seed);
        // uses of each parameter not yet back-propagated (only counted when observed)
        let mut pending: HashMap<ParamId, usize> = HashMap::new();
        if done.is_some() {
            for n in &self.nodes[..=out.0] {
                if let (Some(pid), true) = (n.param, n.requires_grad) {
                    *pending.entry(pid).or_default() += 1;
                }
            }
        }
        let cpu = self.cpu.clone();
        let mut nodes = self.nodes;
        for i in (0..=out.0).rev() {
            let Some(g) = grads[i].take() else {
                // a use the loss does not reach still counts as finished
                if let (Some(d), Some(pid)) = (done.as_mut(), nodes[i].param) {
                    finish_use(&mut pending, pid, store, &mut **d);
                }
                continue;
            };
            let node = &mut nodes[i];
            if let Some(pid) = node.param {
                store.accumulate_grad(pid, &g)?;
                if let Some(d) = done.as_mut() {
                    finish_use(&mut pending, pid, store, &mut **d);
                }
            } else if node.wants_grad {
                leaf_grads[i] = Some(g);
            } else if let Some(bw) = node.backward.take() {
                // free the forward value early: closures captured what they need
                node.value = Tensor::scalar(0.0);
                let mut ctx = BackCtx { cpu: &cpu, grads: &mut grads[..i], needs: &needs[..i] };
                let t0 = std::time::Instant::now();
                bw(&mut ctx, g)?;
                if let Some(p) = &mut profile {
                    p.add(node.op, 0.0, t0.elapsed().as_secs_f64());
                }
            }
        }
        Ok((Grads { grads: leaf_grads }, profile))
    }
}

/// What [`Graph::backward_observed`] calls when a parameter's gradient is complete.
pub type ParamDone<'a> = dyn FnMut(ParamId, &ParamStore) + 'a;

/// One use of `pid` back-propagated: reports the parameter once its last use is.
fn finish_use(pending: &mut HashMap<ParamId, usize>, pid: ParamId, store: &ParamStore, done: &mut ParamDone<'_>) {
    if let Some(n) = pending.get_mut(&pid) {
        *n -= 1;
        if *n == 0 {
            pending.remove(&pid);
            done(pid, store);
        }
    }
}
