//! The [`Tensor`]: f32 values in shared storage, with a shape, strides and an offset.
//!
//! Dimension legend used across the engine: `B` batch, `T` tokens (`Tq` queries, `Tk` keys),
//! `D` model width, `H` heads, `Dh` head width (`D = H·Dh`), `N = B·T` folded rows, `V` vocabulary.
//!
//! Views ([`Tensor::permute`], [`Tensor::narrow`], [`Tensor::broadcast_to`], and
//! [`Tensor::reshape`] of a contiguous tensor) share storage and cost O(rank). Kernels work on
//! contiguous row-major data and call [`Tensor::contiguous`] (a copy only when needed).
//! Broadcast views have stride 0. Storage may come from a [`BufferPool`]; dropping the last
//! reference hands the buffer back to that pool so steady-state training steps do not allocate.

use std::sync::Arc;

use super::cpu::BufferPool;
use super::error::{invalid, shape_err, Result};
use super::rng::Rng;

/// Backing memory of one or more tensors.
#[derive(Debug)]
pub(crate) struct Storage {
    pub(crate) data: Vec<f32>,
    pool: Option<Arc<BufferPool>>,
}

impl Drop for Storage {
    fn drop(&mut self) {
        if let Some(pool) = &self.pool {
            pool.give_back(std::mem::take(&mut self.data));
        }
    }
}

/// An n-dimensional f32 array (row-major strides, possibly a strided view).
#[derive(Clone, Debug)]
pub struct Tensor {
    storage: Arc<Storage>,
    shape: Vec<usize>,
    strides: Vec<usize>,
    offset: usize,
}

/// Row-major strides of a shape.
pub fn contiguous_strides(shape: &[usize]) -> Vec<usize> {
    let mut s = vec![1usize; shape.len()];
    for i in (0..shape.len().saturating_sub(1)).rev() {
        s[i] = s[i + 1] * shape[i + 1];
    }
    s
}

/// Number of elements of a shape.
pub fn numel_of(shape: &[usize]) -> usize {
    shape.iter().product()
}

/// The broadcast of two shapes (numpy rules), or `None` if they do not broadcast.
pub fn broadcast_shapes(a: &[usize], b: &[usize]) -> Option<Vec<usize>> {
    let r = a.len().max(b.len());
    let mut out = vec![0; r];
    for i in 0..r {
        let da = if i + a.len() >= r { a[i + a.len() - r] } else { 1 };
        let db = if i + b.len() >= r { b[i + b.len() - r] } else { 1 };
        out[i] = if da == db || db == 1 {
            da
        } else if da == 1 {
            db
        } else {
            return None;
        };
    }
    Some(out)
}

impl Tensor {
    /// A tensor owning `data` with `shape` (row-major). Fails if the lengths disagree.
    ///
    /// ```
    /// let t = zima_models::engine::Tensor::from_vec(vec![1.0, 2.0, 3.0, 4.0], &[2, 2]).unwrap();
    /// assert_eq!(t.shape(), &[2, 2]);
    /// ```
    pub fn from_vec(data: Vec<f32>, shape: &[usize]) -> Result<Self> {
        if data.len() != numel_of(shape) {
            return Err(shape_err(
                "Tensor::from_vec",
                "data",
                format!("{} values for shape {:?}", numel_of(shape), shape),
                &[data.len()],
            ));
        }
        Ok(Self::from_parts(data, shape, None))
    }

    /// Internal constructor: caller guarantees `data.len() == numel(shape)`.
    pub(crate) fn from_parts(data: Vec<f32>, shape: &[usize], pool: Option<Arc<BufferPool>>) -> Self {
        Self {
            storage: Arc::new(Storage { data, pool }),
            shape: shape.to_vec(),
            strides: contiguous_strides(shape),
            offset: 0,
        }
    }

    /// Internal constructor for pooled kernel outputs.
    pub(crate) fn pooled(data: Vec<f32>, shape: &[usize], pool: &Arc<BufferPool>) -> Self {
        Self::from_parts(data, shape, Some(pool.clone()))
    }

    /// All zeros.
    pub fn zeros(shape: &[usize]) -> Self {
        Self::full(shape, 0.0)
    }

    /// All ones.
    pub fn ones(shape: &[usize]) -> Self {
        Self::full(shape, 1.0)
    }

    /// Every element equal to `v`.
    pub fn full(shape: &[usize], v: f32) -> Self {
        Self::from_parts(vec![v; numel_of(shape)], shape, None)
    }

    /// A rank-0 tensor.
    pub fn scalar(v: f32) -> Self {
        Self::from_parts(vec![v], &[], None)
    }

    /// Normal samples with mean 0 and standard deviation `std` (deterministic given `rng`).
    pub fn randn(shape: &[usize], std: f32, rng: &mut Rng) -> Self {
        let data = (0..numel_of(shape)).map(|_| rng.normal() as f32 * std).collect();
        Self::from_parts(data, shape, None)
    }

    /// Uniform samples in `[lo, hi)`.
    pub fn rand_uniform(shape: &[usize], lo: f32, hi: f32, rng: &mut Rng) -> Self {
        let data = (0..numel_of(shape)).map(|_| rng.uniform_range(lo, hi)).collect();
        Self::from_parts(data, shape, None)
    }

    /// The shape.
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// The strides (in elements; 0 on broadcast dims).
    pub fn strides(&self) -> &[usize] {
        &self.strides
    }

    /// Number of dimensions.
    pub fn rank(&self) -> usize {
        self.shape.len()
    }

    /// Number of elements.
    pub fn numel(&self) -> usize {
        numel_of(&self.shape)
    }

    /// Size of dimension `d` (negative counts from the end), or an error naming `op`.
    pub fn dim(&self, d: isize) -> Result<usize> {
        let a = self.axis("Tensor::dim", d)?;
        Ok(self.shape[a])
    }

    /// Resolve a possibly negative axis.
    pub(crate) fn axis(&self, op: &'static str, d: isize) -> Result<usize> {
        let r = self.rank() as isize;
        let a = if d < 0 { d + r } else { d };
        if a < 0 || a >= r {
            return Err(invalid(op, format!("axis {d} out of range for rank {r}")));
        }
        Ok(a as usize)
    }

    /// True if the elements are laid out row-major without gaps.
    pub fn is_contiguous(&self) -> bool {
        let mut expect = 1usize;
        for i in (0..self.rank()).rev() {
            if self.shape[i] != 1 && self.strides[i] != expect {
                return false;
            }
            expect *= self.shape[i];
        }
        true
    }

    /// The elements as a slice if the tensor is contiguous.
    pub fn as_slice(&self) -> Option<&[f32]> {
        if self.is_contiguous() {
            self.storage.data.get(self.offset..self.offset + self.numel())
        } else {
            None
        }
    }

    /// Elements in logical (row-major) order.
    pub fn to_vec(&self) -> Vec<f32> {
        if let Some(s) = self.as_slice() {
            return s.to_vec();
        }
        let mut out = vec![0.0; self.numel()];
        self.copy_logical(&mut out);
        out
    }

    /// Writes the elements in logical order into `buf` (`numel` long): whole rows at a time
    /// when the last dimension is contiguous (views from `narrow`/`slice` along outer axes),
    /// element by element otherwise.
    fn copy_logical(&self, buf: &mut [f32]) {
        if let Some(s) = self.as_slice() {
            buf.copy_from_slice(s);
            return;
        }
        let r = self.rank();
        let data = &self.storage.data;
        if r >= 1 && self.strides[r - 1] == 1 && self.shape[r - 1] > 1 {
            let w = self.shape[r - 1];
            let outer = Tensor {
                storage: self.storage.clone(),
                shape: self.shape[..r - 1].to_vec(),
                strides: self.strides[..r - 1].to_vec(),
                offset: self.offset,
            };
            let mut row = 0;
            outer.for_each_offset(|o| {
                buf[row * w..(row + 1) * w].copy_from_slice(&data[o..o + w]);
                row += 1;
            });
        } else {
            let mut i = 0;
            self.for_each_offset(|o| {
                buf[i] = data[o];
                i += 1;
            });
        }
    }

    /// Visit storage offsets in logical order.
    fn for_each_offset(&self, mut f: impl FnMut(usize)) {
        let n = self.numel();
        if n == 0 {
            return;
        }
        let r = self.rank();
        if r == 0 {
            f(self.offset);
            return;
        }
        let mut idx = vec![0usize; r];
        let last = r - 1;
        let (ls, lst) = (self.shape[last], self.strides[last]);
        let mut base = self.offset;
        loop {
            for j in 0..ls {
                f(base + j * lst);
            }
            // increment the outer index
            let mut d = last;
            loop {
                if d == 0 {
                    return;
                }
                d -= 1;
                idx[d] += 1;
                base += self.strides[d];
                if idx[d] < self.shape[d] {
                    break;
                }
                base -= self.strides[d] * idx[d];
                idx[d] = 0;
            }
        }
    }

    /// A contiguous tensor with the same values (shares storage when already contiguous).
    pub fn contiguous(&self) -> Tensor {
        if self.as_slice().is_some() {
            return self.clone();
        }
        Self::from_parts(self.to_vec(), &self.shape, None)
    }

    /// Contiguous copy from `pool` (shares storage when already contiguous).
    pub(crate) fn contiguous_in(&self, pool: &Arc<BufferPool>) -> Tensor {
        if self.as_slice().is_some() {
            return self.clone();
        }
        let mut buf = pool.take(self.numel());
        self.copy_logical(&mut buf);
        Self::pooled(buf, &self.shape, pool)
    }

    /// Mutable access to the elements; copies first if the storage is shared or strided.
    pub fn data_mut(&mut self) -> &mut [f32] {
        let n = self.numel();
        let unique_full = self.is_contiguous()
            && self.offset == 0
            && self.storage.data.len() == n
            && Arc::get_mut(&mut self.storage).is_some();
        if !unique_full {
            let v = self.to_vec();
            let shape = self.shape.clone();
            *self = Self::from_parts(v, &shape, None);
        }
        match Arc::get_mut(&mut self.storage) {
            Some(s) => &mut s.data[..],
            None => &mut [],
        }
    }

    /// Element at a multi-index.
    pub fn get(&self, idx: &[usize]) -> Result<f32> {
        if idx.len() != self.rank() || idx.iter().zip(&self.shape).any(|(i, s)| i >= s) {
            return Err(invalid("Tensor::get", format!("index {idx:?} out of bounds for shape {:?}", self.shape)));
        }
        let o = self.offset + idx.iter().zip(&self.strides).map(|(i, s)| i * s).sum::<usize>();
        Ok(self.storage.data[o])
    }

    /// The single value of a one-element tensor.
    pub fn item(&self) -> Result<f32> {
        if self.numel() != 1 {
            return Err(shape_err("Tensor::item", "self", "one element", &self.shape));
        }
        let idx = vec![0; self.rank()];
        self.get(&idx)
    }

    /// Same elements, new shape. A view for contiguous tensors, a copy otherwise.
    /// One dimension may be `usize::MAX` to be inferred.
    pub fn reshape(&self, shape: &[usize]) -> Result<Tensor> {
        let mut shape = shape.to_vec();
        let n = self.numel();
        if let Some(pos) = shape.iter().position(|&d| d == usize::MAX) {
            let rest: usize = shape.iter().enumerate().filter(|(i, _)| *i != pos).map(|(_, d)| *d).product();
            if rest == 0 || !n.is_multiple_of(rest) {
                return Err(shape_err("reshape", "self", format!("a shape compatible with {shape:?}"), &self.shape));
            }
            shape[pos] = n / rest;
        }
        if numel_of(&shape) != n {
            return Err(shape_err(
                "reshape",
                "self",
                format!("{} elements for {:?}", numel_of(&shape), shape),
                &self.shape,
            ));
        }
        let base = if self.is_contiguous() { self.clone() } else { self.contiguous() };
        Ok(Tensor { storage: base.storage, strides: contiguous_strides(&shape), shape, offset: base.offset })
    }

    /// Reorder dimensions (a view). `perm` must be a permutation of `0..rank`.
    pub fn permute(&self, perm: &[usize]) -> Result<Tensor> {
        let r = self.rank();
        let mut seen = vec![false; r];
        if perm.len() != r || perm.iter().any(|&p| p >= r || std::mem::replace(&mut seen[p], true)) {
            return Err(invalid("permute", format!("{perm:?} is not a permutation of 0..{r}")));
        }
        Ok(Tensor {
            storage: self.storage.clone(),
            shape: perm.iter().map(|&p| self.shape[p]).collect(),
            strides: perm.iter().map(|&p| self.strides[p]).collect(),
            offset: self.offset,
        })
    }

    /// Swap two dimensions (a view).
    pub fn transpose(&self, a: isize, b: isize) -> Result<Tensor> {
        let a = self.axis("transpose", a)?;
        let b = self.axis("transpose", b)?;
        let mut perm: Vec<usize> = (0..self.rank()).collect();
        perm.swap(a, b);
        self.permute(&perm)
    }

    /// Elements `start..start+len` along `dim` (a view).
    pub fn narrow(&self, dim: isize, start: usize, len: usize) -> Result<Tensor> {
        let d = self.axis("narrow", dim)?;
        if start + len > self.shape[d] {
            return Err(invalid(
                "narrow",
                format!("range {start}..{} exceeds dim {d} of size {}", start + len, self.shape[d]),
            ));
        }
        let mut shape = self.shape.clone();
        shape[d] = len;
        Ok(Tensor {
            storage: self.storage.clone(),
            shape,
            strides: self.strides.clone(),
            offset: self.offset + start * self.strides[d],
        })
    }

    /// Broadcast to `shape` (a view with stride 0 on expanded dims).
    pub fn broadcast_to(&self, shape: &[usize]) -> Result<Tensor> {
        let r = shape.len();
        if r < self.rank() {
            return Err(shape_err("broadcast_to", "self", format!("broadcastable to {shape:?}"), &self.shape));
        }
        let lead = r - self.rank();
        let mut strides = vec![0usize; r];
        for i in 0..r {
            if i >= lead {
                let (s, st) = (self.shape[i - lead], self.strides[i - lead]);
                if s == shape[i] {
                    strides[i] = st;
                } else if s == 1 {
                    strides[i] = 0;
                } else {
                    return Err(shape_err("broadcast_to", "self", format!("broadcastable to {shape:?}"), &self.shape));
                }
            }
        }
        Ok(Tensor { storage: self.storage.clone(), shape: shape.to_vec(), strides, offset: self.offset })
    }

    /// Concatenate along `dim` (a copy). All other dims must agree.
    pub fn concat(tensors: &[&Tensor], dim: isize) -> Result<Tensor> {
        Self::concat_impl(tensors, dim, None)
    }

    /// [`Tensor::concat`] into a buffer of `pool` (graph ops).
    pub(crate) fn concat_in(tensors: &[&Tensor], dim: isize, pool: &Arc<BufferPool>) -> Result<Tensor> {
        Self::concat_impl(tensors, dim, Some(pool))
    }

    fn concat_impl(tensors: &[&Tensor], dim: isize, pool: Option<&Arc<BufferPool>>) -> Result<Tensor> {
        let Some(first) = tensors.first() else {
            return Err(invalid("concat", "no tensors"));
        };
        let d = first.axis("concat", dim)?;
        let mut shape = first.shape.clone();
        shape[d] = 0;
        for (i, t) in tensors.iter().enumerate() {
            let ok = t.rank() == first.rank()
                && t.shape.iter().zip(&first.shape).enumerate().all(|(j, (a, b))| j == d || a == b);
            if !ok {
                return Err(shape_err(
                    "concat",
                    &format!("tensors[{i}]"),
                    format!("matching {:?} except dim {d}", first.shape),
                    &t.shape,
                ));
            }
            shape[d] += t.shape[d];
        }
        let outer: usize = shape[..d].iter().product();
        let total = numel_of(&shape);
        let mut out = match pool {
            Some(p) => p.take(total),
            None => vec![0.0; total],
        };
        // contiguous parts are read in place; only strided views are copied first
        let parts: Vec<std::borrow::Cow<'_, [f32]>> = tensors
            .iter()
            .map(|t| match t.as_slice() {
                Some(s) => std::borrow::Cow::Borrowed(s),
                None => std::borrow::Cow::Owned(t.to_vec()),
            })
            .collect();
        let mut at = 0;
        for o in 0..outer {
            for (t, p) in tensors.iter().zip(&parts) {
                let inner: usize = t.shape[d..].iter().product();
                out[at..at + inner].copy_from_slice(&p[o * inner..(o + 1) * inner]);
                at += inner;
            }
        }
        Ok(Self::from_parts(out, &shape, pool.cloned()))
    }

    /// First non-finite element, if any (index in logical order).
    pub fn find_non_finite(&self) -> Option<usize> {
        match self.as_slice() {
            // contiguous: a vectorised scan first (the common, all-finite case), no copy
            Some(s) if super::cpu::simd::all_finite(s) => None,
            Some(s) => s.iter().position(|v| !v.is_finite()),
            None => self.to_vec().iter().position(|v| !v.is_finite()),
        }
    }

    /// Error naming `name` if any element is NaN or infinite.
    pub fn check_finite(&self, name: &str, context: &str) -> Result<()> {
        match self.find_non_finite() {
            None => Ok(()),
            Some(i) => Err(super::error::EngineError::NonFinite {
                tensor: name.to_string(),
                context: format!("{context}; first at flat index {i}"),
            }),
        }
    }

    /// Largest absolute elementwise difference to `other` (shapes must match).
    pub fn max_abs_diff(&self, other: &Tensor) -> Result<f32> {
        if self.shape != other.shape {
            return Err(shape_err("max_abs_diff", "other", format!("{:?}", self.shape), &other.shape));
        }
        Ok(self.to_vec().iter().zip(other.to_vec()).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max))
    }
}
