//! Parameters: named tensors, a `frozen` flag, and gradients in contiguous buckets.
//!
//! Gradients of trainable parameters live in a few large `Vec<f32>` buckets (registration order,
//! each up to `bucket_floats` long); a parameter's gradient is a range of one bucket. A
//! data-parallel all-reduce (MPI/NCCL) can therefore average [`ParamStore::grad_buckets_mut`] in
//! place, bucket by bucket, without gathering copies. Frozen parameters get no gradient slot and
//! the tape never computes their gradient. `backward` *adds* into the buckets, so several
//! micro-batches accumulate until [`ParamStore::zero_grad`].

use std::collections::HashMap;

use super::error::{shape_err, EngineError, Result};
use super::tensor::Tensor;

/// Handle of a parameter in a [`ParamStore`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct ParamId(pub(crate) usize);

impl ParamId {
    /// The parameter's position in its store's registration order ([`ParamStore::ids`]).
    pub fn index(self) -> usize {
        self.0
    }
}

#[derive(Clone, Copy, Debug)]
struct Slot {
    bucket: usize,
    offset: usize,
    len: usize,
}

#[derive(Clone, Debug)]
struct Entry {
    name: String,
    value: Tensor,
    frozen: bool,
    decay: bool,
    slot: Option<Slot>,
}

/// Named parameters with their gradient buckets.
#[derive(Clone, Debug)]
pub struct ParamStore {
    entries: Vec<Entry>,
    by_name: HashMap<String, ParamId>,
    buckets: Vec<Vec<f32>>,
    bucket_floats: usize,
    layout_valid: bool,
}

impl Default for ParamStore {
    fn default() -> Self {
        Self::new()
    }
}

impl ParamStore {
    /// An empty store with 4 Mi-float (16 MiB) gradient buckets.
    pub fn new() -> Self {
        Self::with_bucket_size(1 << 22)
    }

    /// An empty store whose gradient buckets hold up to `bucket_floats` floats (a larger
    /// parameter gets a bucket of its own).
    pub fn with_bucket_size(bucket_floats: usize) -> Self {
        Self {
            entries: vec![],
            by_name: HashMap::new(),
            buckets: vec![],
            bucket_floats: bucket_floats.max(1),
            layout_valid: false,
        }
    }

    /// Register a parameter (trainable, with weight decay). Names must be unique.
    pub fn add(&mut self, name: &str, value: Tensor) -> Result<ParamId> {
        if self.by_name.contains_key(name) {
            return Err(EngineError::DuplicateParam(name.to_string()));
        }
        let id = ParamId(self.entries.len());
        self.entries.push(Entry {
            name: name.to_string(),
            value: value.contiguous(),
            frozen: false,
            decay: true,
            slot: None,
        });
        self.by_name.insert(name.to_string(), id);
        self.layout_valid = false;
        Ok(id)
    }

    /// Number of parameters.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// True when no parameter is registered.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// All ids in registration order.
    pub fn ids(&self) -> impl Iterator<Item = ParamId> {
        (0..self.entries.len()).map(ParamId)
    }

    /// Look a parameter up by name.
    pub fn id(&self, name: &str) -> Result<ParamId> {
        self.by_name.get(name).copied().ok_or_else(|| EngineError::UnknownParam(name.to_string()))
    }

    fn entry(&self, id: ParamId) -> Result<&Entry> {
        self.entries.get(id.0).ok_or_else(|| EngineError::UnknownParam(format!("#{}", id.0)))
    }

    /// The parameter's name.
    pub fn name(&self, id: ParamId) -> Result<&str> {
        Ok(&self.entry(id)?.name)
    }

    /// The parameter's value.
    pub fn value(&self, id: ParamId) -> Result<&Tensor> {
        Ok(&self.entry(id)?.value)
    }

    /// Replace a value (same shape required).
    pub fn set_value(&mut self, id: ParamId, value: Tensor) -> Result<()> {
        let e = self.entries.get_mut(id.0).ok_or_else(|| EngineError::UnknownParam(format!("#{}", id.0)))?;
        if e.value.shape() != value.shape() {
            return Err(shape_err("ParamStore::set_value", &e.name, format!("{:?}", e.value.shape()), value.shape()));
        }
        e.value = value.contiguous();
        Ok(())
    }

    /// Is the parameter frozen?
    pub fn is_frozen(&self, id: ParamId) -> Result<bool> {
        Ok(self.entry(id)?.frozen)
    }

    /// Freeze or unfreeze one parameter (re-lays out the buckets; gradients are reset).
    pub fn set_frozen(&mut self, id: ParamId, frozen: bool) -> Result<()> {
        let e = self.entries.get_mut(id.0).ok_or_else(|| EngineError::UnknownParam(format!("#{}", id.0)))?;
        if e.frozen != frozen {
            e.frozen = frozen;
            self.layout_valid = false;
        }
        Ok(())
    }

    /// Freeze (or unfreeze) every parameter whose name starts with `prefix`; returns how many.
    pub fn freeze_prefix(&mut self, prefix: &str, frozen: bool) -> usize {
        let mut n = 0;
        for e in &mut self.entries {
            if e.name.starts_with(prefix) {
                if e.frozen != frozen {
                    self.layout_valid = false;
                }
                e.frozen = frozen;
                n += 1;
            }
        }
        n
    }

    /// Whether AdamW applies weight decay to this parameter (default true).
    pub fn decays(&self, id: ParamId) -> Result<bool> {
        Ok(self.entry(id)?.decay)
    }

    /// Enable or disable weight decay for one parameter (e.g. norms and biases).
    pub fn set_decay(&mut self, id: ParamId, decay: bool) -> Result<()> {
        let e = self.entries.get_mut(id.0).ok_or_else(|| EngineError::UnknownParam(format!("#{}", id.0)))?;
        e.decay = decay;
        Ok(())
    }

    /// Total number of trainable scalars.
    pub fn trainable_numel(&self) -> usize {
        self.entries.iter().filter(|e| !e.frozen).map(|e| e.value.numel()).sum()
    }

    /// Lay the gradient buckets out (after registering / freezing). Zeroes all gradients.
    pub fn layout_grads(&mut self) {
        let mut sizes: Vec<usize> = vec![];
        for e in &mut self.entries {
            e.slot = None;
            if e.frozen {
                continue;
            }
            let len = e.value.numel();
            let fits = sizes.last().map(|&s| s + len <= self.bucket_floats).unwrap_or(false);
            if !fits {
                sizes.push(0);
            }
            let bucket = sizes.len() - 1;
            e.slot = Some(Slot { bucket, offset: sizes[bucket], len });
            sizes[bucket] += len;
        }
        self.buckets = sizes.into_iter().map(|s| vec![0.0; s]).collect();
        self.layout_valid = true;
    }

    fn ensure_layout(&mut self) {
        if !self.layout_valid {
            self.layout_grads();
        }
    }

    /// Set every gradient to zero.
    pub fn zero_grad(&mut self) {
        self.ensure_layout();
        for b in &mut self.buckets {
            b.fill(0.0);
        }
    }

    /// Add `grad` into the parameter's gradient slot (no-op for frozen parameters).
    pub(crate) fn accumulate_grad(&mut self, id: ParamId, grad: &Tensor) -> Result<()> {
        self.ensure_layout();
        let e = self.entries.get(id.0).ok_or_else(|| EngineError::UnknownParam(format!("#{}", id.0)))?;
        let Some(slot) = e.slot else { return Ok(()) };
        if grad.shape() != e.value.shape() {
            return Err(shape_err(
                "backward",
                &e.name,
                format!("gradient of shape {:?}", e.value.shape()),
                grad.shape(),
            ));
        }
        let g = grad.contiguous();
        let src = g.as_slice().unwrap_or(&[]);
        let dst = &mut self.buckets[slot.bucket][slot.offset..slot.offset + slot.len];
        for (d, s) in dst.iter_mut().zip(src) {
            *d += *s;
        }
        Ok(())
    }

    /// The gradient of a parameter (`None` when frozen).
    pub fn grad(&self, id: ParamId) -> Option<&[f32]> {
        let e = self.entries.get(id.0)?;
        let s = e.slot?;
        if !self.layout_valid {
            return None;
        }
        self.buckets.get(s.bucket).map(|b| &b[s.offset..s.offset + s.len])
    }

    /// Where a parameter's gradient lives: `(bucket, range in that bucket)` of
    /// [`ParamStore::grad_buckets`] (`None` when frozen).
    pub fn grad_range(&mut self, id: ParamId) -> Option<(usize, std::ops::Range<usize>)> {
        self.ensure_layout();
        let s = self.entries.get(id.0)?.slot?;
        Some((s.bucket, s.offset..s.offset + s.len))
    }

    /// The gradient as a tensor of the parameter's shape (`None` when frozen).
    pub fn grad_tensor(&self, id: ParamId) -> Option<Tensor> {
        let shape = self.entries.get(id.0)?.value.shape().to_vec();
        Tensor::from_vec(self.grad(id)?.to_vec(), &shape).ok()
    }

    /// The value (mutable) and the gradient of one trainable parameter at once (optimisers).
    pub(crate) fn value_and_grad_mut(&mut self, id: ParamId) -> Option<(&mut [f32], &[f32])> {
        if !self.layout_valid {
            return None;
        }
        let e = self.entries.get_mut(id.0)?;
        let s = e.slot?;
        let g = self.buckets.get(s.bucket).map(|b| &b[s.offset..s.offset + s.len])?;
        Some((e.value.data_mut(), g))
    }

    /// The gradient buckets, for an in-place all-reduce.
    pub fn grad_buckets_mut(&mut self) -> &mut [Vec<f32>] {
        self.ensure_layout();
        &mut self.buckets
    }

    /// The gradient buckets, read-only.
    pub fn grad_buckets(&self) -> &[Vec<f32>] {
        &self.buckets
    }

    /// Multiply every gradient by `s` (e.g. `1/world_size` after an all-reduce sum, or
    /// `1/micro_batches` after accumulation).
    pub fn scale_grads(&mut self, s: f32) {
        use rayon::prelude::*;
        for b in &mut self.buckets {
            b.par_chunks_mut(1 << 15).for_each(|c| c.iter_mut().for_each(|v| *v *= s));
        }
    }

    /// `(name, value)` of every parameter, in registration order.
    pub fn named_values(&self) -> Vec<(String, Tensor)> {
        self.entries.iter().map(|e| (e.name.clone(), e.value.clone())).collect()
    }
}
