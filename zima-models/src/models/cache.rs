//! The static-token cache of a denoising loop (inference).
//!
//! Clean context and state tokens have σ = 0 and attend only to each other
//! ([`SequenceLayout::split_static`](crate::sequence::SequenceLayout::split_static)), so their hidden states and per-layer K/V are the same at
//! every denoising step. A sampler runs them once ([`StaticKv`]), then each step runs only the
//! dynamic tokens (noised targets/actions) with the cached keys appended after their own
//! ([`crate::engine::blocks::DitBlock::forward_ext`]) under the parent layout's mask restricted
//! to those rows and columns. The result equals the full pass up to float summation order
//! (tested).

use crate::engine::error::invalid;
use crate::engine::{AttnMask, Result, Rope3d, Tensor};

/// Per-layer cached K (rotated) and V of the static tokens, `[B, Ts, D]`.
#[derive(Clone, Debug)]
pub struct StaticKv {
    /// Per layer `(K rotated, V)`.
    pub layers: Vec<(Tensor, Tensor)>,
    /// Per layer keys before RoPE (what the guidance exports).
    pub k_pre: Vec<Tensor>,
}

/// The rows `rows` and columns `cols` of a dense `[Tq_full, tk]` mask as a dense mask.
pub fn sub_mask(full: &[bool], tk: usize, rows: &[usize], cols: &[usize]) -> Result<AttnMask> {
    let mut m = Vec::with_capacity(rows.len() * cols.len());
    for &r in rows {
        for &c in cols {
            m.push(*full.get(r * tk + c).ok_or_else(|| invalid("sub_mask", "index out of range"))?);
        }
    }
    AttnMask::dense(m, rows.len(), cols.len())
}

/// `rope` applied to keys `k [B, T, H·Dh]`.
pub fn rotate(k: &Tensor, heads: usize, rope: &Rope3d) -> Result<Tensor> {
    let s = k.shape().to_vec();
    if s.len() != 3 || s[1] != rope.tokens() || s[2] != heads * rope.head_dim() {
        return Err(invalid("rotate", format!("keys {s:?} do not fit the RoPE tables")));
    }
    let mut data = k.to_vec();
    for b in 0..s[0] {
        let n = s[1] * s[2];
        rope.apply(&mut data[b * n..(b + 1) * n], s[1], heads, 1.0);
    }
    Tensor::from_vec(data, &s)
}

/// `v[rows]`.
pub fn pick<T: Copy>(v: &[T], rows: &[usize]) -> Vec<T> {
    rows.iter().map(|&r| v[r]).collect()
}
