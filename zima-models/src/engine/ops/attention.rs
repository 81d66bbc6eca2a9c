//! Fused multi-head attention with streaming softmax (flash-style), masks, cross-source K/V.
//!
//! Legend: `B` batch, `Tq` queries, `Tk` keys/values, `H` heads, `Dh` head width, `D = H·Dh`,
//! `BQ`/`BK` tile sizes, `G` mask groups.
//!
//! * Inputs stay in the `[B, T, H·Dh]` layout that linears produce; head `h` of token `t` is the
//!   `Dh` columns at `h·Dh`, read through strided GEMM views (no transposes are materialised).
//! * Forward: for each (batch, head) and each query tile, key tiles are visited with an online
//!   softmax (running max `m`, running sum `l`); only the output and one log-sum-exp per query row
//!   are kept, so memory is O(T·D), never O(Tq·Tk).
//! * Backward recomputes the probabilities tile by tile from the saved log-sum-exp
//!   (FlashAttention-2 style), accumulating dQ, dK, dV. `K`/`V` that need no gradient (a frozen
//!   cache of another model, constants) cost no dK/dV work.
//! * Masks ([`AttnMask`]) are classified per tile once per call: empty tiles are skipped, full
//!   tiles run unmasked, only partial tiles test elements. A query row with no allowed key
//!   outputs 0 (and gets no gradient), as flash kernels do.

use std::sync::Arc;

use crate::engine::autodiff::{Graph, Var};
use crate::engine::cpu::{fast_exp, gemm, simd, MatView};
use crate::engine::error::{invalid, shape_err, Result};
use crate::engine::tensor::Tensor;
use faer::Par;

/// Attention problems below this many multiply-adds (`B·H·Tq·Tk·Dh`) run sequentially.
pub const SEQ_ATTENTION_MACS: usize = 1 << 22;

/// Query tile size.
pub const BQ: usize = 128;

/// Score elements one query run of the span path may hold: runs grow past [`BQ`] rows when the
/// key span is short (`SCORE_ROWS_BUDGET / span` rows; 256 KB of scores).
const SCORE_ROWS_BUDGET: usize = 65_536;

/// Key tile size.
pub const BK: usize = 128;

/// Which keys each query may attend to. One mask is shared by every sample of the batch
/// (per-sample padding is expressed by giving padded tokens a group that nobody attends to, or,
/// for different layouts per sample, by separate calls).
#[derive(Clone, Debug)]
pub enum AttnMask {
    /// Every query sees every key.
    None,
    /// A dense boolean matrix `allowed[q·Tk + k]` (O(Tq·Tk) memory; small problems, tests).
    Dense {
        /// Number of queries.
        tq: usize,
        /// Number of keys.
        tk: usize,
        /// `[Tq, Tk]`, row-major, `true` = may attend.
        allowed: Arc<Vec<bool>>,
    },
    /// Compact block description: each query and key has a group id and a `G×G` table says
    /// which query groups see which key groups. O(Tq + Tk + G²) memory; block-causal masks
    /// over long sequences, clean/noisy transitions and padding groups all fit it.
    Groups {
        /// Group of each query `[Tq]`.
        q_group: Arc<Vec<u32>>,
        /// Group of each key `[Tk]`.
        k_group: Arc<Vec<u32>>,
        /// Number of groups `G`.
        groups: usize,
        /// `[G, G]` row-major: `table[gq·G + gk]` = query group `gq` sees key group `gk`.
        table: Arc<Vec<bool>>,
    },
}

impl AttnMask {
    /// A dense mask; `allowed.len()` must be `tq·tk`.
    pub fn dense(allowed: Vec<bool>, tq: usize, tk: usize) -> Result<Self> {
        if allowed.len() != tq * tk {
            return Err(shape_err(
                "AttnMask::dense",
                "allowed",
                format!("{} entries ([{tq}, {tk}])", tq * tk),
                &[allowed.len()],
            ));
        }
        Ok(Self::Dense { tq, tk, allowed: Arc::new(allowed) })
    }

    /// A group mask; ids must be `< groups` and `table.len() == groups²`.
    pub fn groups(q_group: Vec<u32>, k_group: Vec<u32>, groups: usize, table: Vec<bool>) -> Result<Self> {
        if table.len() != groups * groups {
            return Err(shape_err(
                "AttnMask::groups",
                "table",
                format!("{} entries ([{groups}, {groups}])", groups * groups),
                &[table.len()],
            ));
        }
        for (name, ids) in [("q_group", &q_group), ("k_group", &k_group)] {
            if let Some((i, g)) = ids.iter().enumerate().find(|(_, g)| **g as usize >= groups) {
                return Err(invalid("AttnMask::groups", format!("{name}[{i}] = {g} is not < {groups}")));
            }
        }
        Ok(Self::Groups { q_group: Arc::new(q_group), k_group: Arc::new(k_group), groups, table: Arc::new(table) })
    }

    /// Block-causal: a query in block `i` sees keys in blocks `≤ i`.
    pub fn block_causal(q_block: Vec<u32>, k_block: Vec<u32>) -> Result<Self> {
        let g = q_block.iter().chain(&k_block).copied().max().map(|m| m as usize + 1).unwrap_or(1);
        let mut table = vec![false; g * g];
        for i in 0..g {
            for j in 0..=i {
                table[i * g + j] = true;
            }
        }
        Self::groups(q_block, k_block, g, table)
    }

    /// The dense `[Tq, Tk]` expansion (tests and GPU upload of small masks).
    pub fn to_dense(&self, tq: usize, tk: usize) -> Vec<bool> {
        let mut v = vec![true; tq * tk];
        for i in 0..tq {
            for j in 0..tk {
                v[i * tk + j] = self.allowed(i, j);
            }
        }
        v
    }

    fn check(&self, tq: usize, tk: usize) -> Result<()> {
        let ok = match self {
            AttnMask::None => true,
            AttnMask::Dense { tq: a, tk: b, .. } => *a == tq && *b == tk,
            AttnMask::Groups { q_group, k_group, .. } => q_group.len() == tq && k_group.len() == tk,
        };
        if !ok {
            return Err(invalid("attention", format!("mask does not match Tq = {tq}, Tk = {tk}")));
        }
        Ok(())
    }

    /// May query `i` attend to key `j`?
    #[inline]
    pub fn allowed(&self, i: usize, j: usize) -> bool {
        match self {
            AttnMask::None => true,
            AttnMask::Dense { tk, allowed, .. } => allowed[i * tk + j],
            AttnMask::Groups { q_group, k_group, groups, table } => {
                table[q_group[i] as usize * groups + k_group[j] as usize]
            }
        }
    }
}

/// Tile classes.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Tile {
    Empty,
    Full,
    Partial,
}

impl Tile {
    /// The tile kind from whether any / all of its (query, key) pairs are allowed.
    fn classify(any: bool, all: bool) -> Tile {
        if !any {
            Tile::Empty
        } else if all {
            Tile::Full
        } else {
            Tile::Partial
        }
    }
}

/// The forward's key tile: all keys at once up to [`ONE_TILE_KEYS`] (a short problem then makes
/// one score GEMM and one value GEMM per query tile, with no running-max rescaling), else [`BK`].
fn forward_key_tile(tk: usize) -> usize {
    if tk <= ONE_TILE_KEYS {
        tk.max(1)
    } else {
        BK
    }
}

/// Keys up to which the forward scores every key in one tile (see `forward_key_tile`).
/// 1024 covers the engine bench's 536 keys, whose block-causal query groups then score only
/// their allowed key span: 10–15% faster than 128-key tiles there (`examples/attn_probe.rs`).
pub const ONE_TILE_KEYS: usize = 1024;

/// Classify every (query tile, key tile of `bk` keys) pair. Cost O(Tq + Tk + tiles·g²) for
/// group masks.
fn tile_plan(mask: &AttnMask, tq: usize, tk: usize, bk: usize) -> Vec<Tile> {
    let (nq, nk) = (tq.div_ceil(BQ), tk.div_ceil(bk));
    let mut plan = vec![Tile::Full; nq * nk];
    match mask {
        AttnMask::None => {}
        AttnMask::Dense { .. } => {
            for qi in 0..nq {
                for ki in 0..nk {
                    let (mut any, mut all) = (false, true);
                    for i in qi * BQ..((qi + 1) * BQ).min(tq) {
                        for j in ki * bk..((ki + 1) * bk).min(tk) {
                            let a = mask.allowed(i, j);
                            any |= a;
                            all &= a;
                        }
                    }
                    plan[qi * nk + ki] = Tile::classify(any, all);
                }
            }
        }
        AttnMask::Groups { q_group, k_group, groups, table } => {
            let distinct = |ids: &[u32]| {
                let mut v = ids.to_vec();
                v.sort_unstable();
                v.dedup();
                v
            };
            let qsets: Vec<Vec<u32>> = (0..nq).map(|qi| distinct(&q_group[qi * BQ..((qi + 1) * BQ).min(tq)])).collect();
            let ksets: Vec<Vec<u32>> = (0..nk).map(|ki| distinct(&k_group[ki * bk..((ki + 1) * bk).min(tk)])).collect();
            for qi in 0..nq {
                for ki in 0..nk {
                    let (mut any, mut all) = (false, true);
                    for a in &qsets[qi] {
                        for b in &ksets[ki] {
                            let v = table[*a as usize * groups + *b as usize];
                            any |= v;
                            all &= v;
                        }
                    }
                    plan[qi * nk + ki] = Tile::classify(any, all);
                }
            }
        }
    }
    plan
}

/// Shared read-only description of one attention call.
struct Problem<'a> {
    q: &'a [f32],
    k: &'a [f32],
    v: &'a [f32],
    b: usize,
    tq: usize,
    tk: usize,
    heads: usize,
    dh: usize,
    scale: f32,
    mask: &'a AttnMask,
    /// Key tile size the plan was made for.
    bk: usize,
    plan: &'a [Tile],
}

impl Problem<'_> {
    fn width(&self) -> usize {
        self.heads * self.dh
    }
    /// Rows `r0..r0+n` of head `h` in batch `b` of a `[B, T, D]` buffer with `t` tokens.
    fn view<'s>(&self, data: &'s [f32], t: usize, bi: usize, h: usize, r0: usize, n: usize) -> MatView<'s> {
        let w = self.width();
        let start = (bi * t + r0) * w + h * self.dh;
        let end = start + (n - 1) * w + self.dh;
        MatView::strided(&data[start..end], n, self.dh, w)
    }
    fn apply_mask(&self, s: &mut [f32], i0: usize, mq: usize, j0: usize, nk: usize) {
        // one row of the mask at a time (the per-element `allowed` match is 4% of a Fast chunk)
        for (i, row) in s.chunks_exact_mut(nk).take(mq).enumerate() {
            match self.mask {
                AttnMask::None => {}
                AttnMask::Dense { tk, allowed, .. } => {
                    let start = (i0 + i) * tk + j0;
                    for (v, ok) in row.iter_mut().zip(&allowed[start..start + nk]) {
                        if !ok {
                            *v = f32::NEG_INFINITY;
                        }
                    }
                }
                AttnMask::Groups { q_group, k_group, groups, table } => {
                    let t = &table[q_group[i0 + i] as usize * groups..][..*groups];
                    for (v, kg) in row.iter_mut().zip(&k_group[j0..j0 + nk]) {
                        if !t[*kg as usize] {
                            *v = f32::NEG_INFINITY;
                        }
                    }
                }
            }
        }
    }
}

/// Forward for one (batch, head): returns `(out [Tq·Dh], lse [Tq])`.
fn forward_head(p: &Problem<'_>, bi: usize, h: usize) -> Result<(Vec<f32>, Vec<f32>)> {
    let (tq, tk, dh) = (p.tq, p.tk, p.dh);
    let (bk, nk_tiles) = (p.bk, tk.div_ceil(p.bk));
    let mut out = vec![0.0f32; tq * dh];
    let mut lse = vec![f32::INFINITY; tq];
    let mut s = vec![0.0f32; BQ * bk];
    let mut m = vec![0.0f32; BQ];
    let mut l = vec![0.0f32; BQ];
    for (qi, i0) in (0..tq).step_by(BQ).enumerate() {
        let mq = BQ.min(tq - i0);
        let acc = &mut out[i0 * dh..(i0 + mq) * dh];
        m[..mq].fill(f32::NEG_INFINITY);
        l[..mq].fill(0.0);
        for (ki, j0) in (0..tk).step_by(bk).enumerate() {
            let tile = p.plan[qi * nk_tiles + ki];
            if tile == Tile::Empty {
                continue;
            }
            let nk = bk.min(tk - j0);
            let st = &mut s[..mq * nk];
            gemm(
                st,
                mq,
                nk,
                nk,
                p.view(p.q, tq, bi, h, i0, mq),
                p.view(p.k, tk, bi, h, j0, nk).t(),
                false,
                p.scale,
                Par::Seq,
            )?;
            if tile == Tile::Partial {
                p.apply_mask(st, i0, mq, j0, nk);
            }
            for i in 0..mq {
                let row = &mut st[i * nk..(i + 1) * nk];
                let rmax = simd::row_max(row);
                let mnew = m[i].max(rmax);
                if mnew == f32::NEG_INFINITY {
                    row.fill(0.0);
                    continue;
                }
                let alpha = fast_exp(m[i] - mnew);
                let sum = simd::exp_shift(row, mnew);
                l[i] = l[i] * alpha + sum;
                m[i] = mnew;
                if alpha != 1.0 {
                    for a in &mut acc[i * dh..(i + 1) * dh] {
                        *a *= alpha;
                    }
                }
            }
            gemm(acc, mq, dh, dh, MatView::new(st, mq, nk), p.view(p.v, tk, bi, h, j0, nk), true, 1.0, Par::Seq)?;
        }
        for i in 0..mq {
            if l[i] > 0.0 {
                let inv = 1.0 / l[i];
                for a in &mut acc[i * dh..(i + 1) * dh] {
                    *a *= inv;
                }
                lse[i0 + i] = m[i] + l[i].ln();
            }
        }
    }
    Ok((out, lse))
}

/// For a group mask: each query group's allowed key span `[lo, hi)` and whether every key in
/// it is allowed (`None`: the group sees no key). O(G·Tk).
fn group_spans(k_group: &[u32], groups: usize, table: &[bool]) -> Vec<Option<(usize, usize, bool)>> {
    (0..groups)
        .map(|g| {
            let row = &table[g * groups..(g + 1) * groups];
            let lo = k_group.iter().position(|kg| row[*kg as usize])?;
            let hi = k_group.len() - k_group.iter().rev().position(|kg| row[*kg as usize]).unwrap_or(0);
            let full = k_group[lo..hi].iter().all(|kg| row[*kg as usize]);
            Some((lo, hi, full))
        })
        .collect()
}

/// Forward for one (batch, head) under a group mask (or none: `q_group` `None`, one group) with
/// all keys in one tile: the queries go in runs of one group (≤ [`BQ`] rows, more when the span
/// is short), each scored against its group's key span only. A Fast
/// chunk's observation rows see only their own 48 of 217 keys, so this halves its first step's
/// attention work. Same `(out, lse)` as [`forward_head`].
fn forward_head_spans(
    p: &Problem<'_>,
    bi: usize,
    h: usize,
    q_group: Option<&[u32]>,
    spans: &[Option<(usize, usize, bool)>],
) -> Result<(Vec<f32>, Vec<f32>)> {
    let (tq, dh) = (p.tq, p.dh);
    let group = |i: usize| q_group.map_or(0, |g| g[i]);
    let mut out = vec![0.0f32; tq * dh];
    let mut lse = vec![f32::INFINITY; tq];
    let mut s = Vec::new();
    let mut inv = Vec::new();
    let mut i0 = 0;
    while i0 < tq {
        let gq = group(i0);
        let span = spans.get(gq as usize).copied().flatten();
        // runs of BQ rows, longer when the span is short (a cross-attention's 16 text keys:
        // a few large GEMMs instead of many tiny ones)
        let max_rows = span.map_or(BQ, |(lo, hi, _)| (SCORE_ROWS_BUDGET / (hi - lo).max(1)).max(BQ));
        let mut i1 = i0 + 1;
        while i1 < tq && group(i1) == gq && i1 - i0 < max_rows {
            i1 += 1;
        }
        let mq = i1 - i0;
        if let Some((lo, hi, full)) = span {
            let nk = hi - lo;
            s.resize(mq * nk, 0.0);
            let st = &mut s[..mq * nk];
            gemm(
                st,
                mq,
                nk,
                nk,
                p.view(p.q, tq, bi, h, i0, mq),
                p.view(p.k, p.tk, bi, h, lo, nk).t(),
                false,
                p.scale,
                Par::Seq,
            )?;
            if !full {
                p.apply_mask(st, i0, mq, lo, nk);
            }
            inv.clear();
            inv.resize(mq, 0.0);
            for i in 0..mq {
                let row = &mut st[i * nk..(i + 1) * nk];
                let m = simd::row_max(row);
                if m == f32::NEG_INFINITY {
                    row.fill(0.0);
                    continue;
                }
                let sum = simd::exp_shift(row, m);
                inv[i] = 1.0 / sum;
                lse[i0 + i] = m + sum.ln();
            }
            let acc = &mut out[i0 * dh..i1 * dh];
            gemm(acc, mq, dh, dh, MatView::new(st, mq, nk), p.view(p.v, p.tk, bi, h, lo, nk), false, 1.0, Par::Seq)?;
            for (row, f) in acc.chunks_exact_mut(dh).zip(&inv) {
                for a in row {
                    *a *= f;
                }
            }
        }
        i0 = i1;
    }
    Ok((out, lse))
}

/// Gradients for one (batch, head): `(dq [Tq·Dh], dk [Tk·Dh], dv [Tk·Dh])` (empty when unneeded).
#[allow(clippy::too_many_arguments)]
fn backward_head(
    p: &Problem<'_>,
    o: &[f32],
    go: &[f32],
    lse: &[f32],
    bi: usize,
    h: usize,
    need_q: bool,
    need_kv: bool,
) -> Result<(Vec<f32>, Vec<f32>, Vec<f32>)> {
    let (tq, tk, dh, w) = (p.tq, p.tk, p.dh, p.width());
    let nk_tiles = tk.div_ceil(BK);
    // D_i = rowsum(dO ∘ O)
    let mut dvec = vec![0.0f32; tq];
    for (i, dv) in dvec.iter_mut().enumerate() {
        let off = (bi * tq + i) * w + h * dh;
        *dv = o[off..off + dh].iter().zip(&go[off..off + dh]).map(|(a, b)| a * b).sum();
    }
    let mut dq = if need_q { vec![0.0f32; tq * dh] } else { vec![] };
    let (mut dk, mut dv) = if need_kv { (vec![0.0f32; tk * dh], vec![0.0f32; tk * dh]) } else { (vec![], vec![]) };
    // with no mask every tile is full, so query tiles grow past BQ rows when the keys are few
    // (a cross-attention's 16 text keys: a few large GEMMs instead of many tiny ones)
    let kt = BK.min(tk.max(1));
    let bq = match p.mask {
        AttnMask::None => (SCORE_ROWS_BUDGET / kt).max(BQ),
        _ => BQ,
    };
    let mut s = vec![0.0f32; bq.min(tq.max(1)) * kt];
    let mut dp = vec![0.0f32; bq.min(tq.max(1)) * kt];
    let lse_b = &lse[bi * p.heads * tq + h * tq..bi * p.heads * tq + (h + 1) * tq];
    for (ki, j0) in (0..tk).step_by(BK).enumerate() {
        let nk = BK.min(tk - j0);
        for (qi, i0) in (0..tq).step_by(bq).enumerate() {
            let tile = match p.mask {
                AttnMask::None => Tile::Full,
                _ => p.plan[qi * nk_tiles + ki],
            };
            if tile == Tile::Empty {
                continue;
            }
            let mq = bq.min(tq - i0);
            let st = &mut s[..mq * nk];
            let qv = p.view(p.q, tq, bi, h, i0, mq);
            let kv = p.view(p.k, tk, bi, h, j0, nk);
            let vv = p.view(p.v, tk, bi, h, j0, nk);
            let gov = p.view(go, tq, bi, h, i0, mq);
            gemm(st, mq, nk, nk, qv, kv.t(), false, p.scale, Par::Seq)?;
            if tile == Tile::Partial {
                p.apply_mask(st, i0, mq, j0, nk);
            }
            for i in 0..mq {
                let li = lse_b[i0 + i];
                let row = &mut st[i * nk..(i + 1) * nk];
                if li.is_finite() {
                    simd::exp_shift(row, li);
                } else {
                    row.fill(0.0);
                }
            }
            if need_kv {
                gemm(
                    &mut dv[j0 * dh..(j0 + nk) * dh],
                    nk,
                    dh,
                    dh,
                    MatView::new(st, mq, nk).t(),
                    gov,
                    true,
                    1.0,
                    Par::Seq,
                )?;
            }
            let dpt = &mut dp[..mq * nk];
            gemm(dpt, mq, nk, nk, gov, vv.t(), false, 1.0, Par::Seq)?;
            for i in 0..mq {
                let di = dvec[i0 + i];
                let (pr, dr) = (&st[i * nk..(i + 1) * nk], &mut dpt[i * nk..(i + 1) * nk]);
                for (d, p) in dr.iter_mut().zip(pr) {
                    *d = *p * (*d - di);
                }
            }
            if need_q {
                gemm(
                    &mut dq[i0 * dh..(i0 + mq) * dh],
                    mq,
                    dh,
                    dh,
                    MatView::new(dpt, mq, nk),
                    kv,
                    true,
                    p.scale,
                    Par::Seq,
                )?;
            }
            if need_kv {
                gemm(
                    &mut dk[j0 * dh..(j0 + nk) * dh],
                    nk,
                    dh,
                    dh,
                    MatView::new(dpt, mq, nk).t(),
                    qv,
                    true,
                    p.scale,
                    Par::Seq,
                )?;
            }
        }
    }
    Ok((dq, dk, dv))
}

/// Scatter per-head `[T·Dh]` blocks (task order `b·H + h`) into a `[B, T, H·Dh]` buffer.
fn scatter(dst: &mut [f32], parts: &[Vec<f32>], t: usize, heads: usize, dh: usize) {
    let w = heads * dh;
    for (task, part) in parts.iter().enumerate() {
        if part.is_empty() {
            continue;
        }
        let (bi, h) = (task / heads, task % heads);
        for i in 0..t {
            let off = (bi * t + i) * w + h * dh;
            dst[off..off + dh].copy_from_slice(&part[i * dh..(i + 1) * dh]);
        }
    }
}

/// Run the fused attention forward on raw `[B, T, H·Dh]` slices (used by the graph op and the
/// benchmarks). Returns `(out [B·Tq·D], lse [B·H·Tq])`.
#[allow(clippy::too_many_arguments)]
pub fn attention_forward(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    b: usize,
    tq: usize,
    tk: usize,
    heads: usize,
    dh: usize,
    scale: f32,
    mask: &AttnMask,
) -> Result<(Vec<f32>, Vec<f32>)> {
    let w = heads * dh;
    if q.len() != b * tq * w || k.len() != b * tk * w || v.len() != b * tk * w {
        return Err(invalid("attention_forward", "slice lengths do not match [B, T, H·Dh]"));
    }
    mask.check(tq, tk)?;
    let bk = forward_key_tile(tk);
    // one key tile: under a group mask, query runs against their group's key span; with no
    // mask, one group that sees every key (no tile plan either way)
    let spans = match mask {
        AttnMask::Groups { k_group, groups, table, .. } if bk == tk => Some(group_spans(k_group, *groups, table)),
        AttnMask::None if bk == tk && tk > 0 => Some(vec![Some((0, tk, true))]),
        _ => None,
    };
    let plan = if spans.is_some() { Vec::new() } else { tile_plan(mask, tq, tk, bk) };
    let p = Problem { q, k, v, b, tq, tk, heads, dh, scale, mask, bk, plan: &plan };
    // small problems (one Fast step) run on the calling thread: waking rayon costs more
    let head = |task: usize| match (mask, &spans) {
        (AttnMask::Groups { q_group, .. }, Some(sp)) => {
            forward_head_spans(&p, task / heads, task % heads, Some(q_group), sp)
        }
        (AttnMask::None, Some(sp)) => forward_head_spans(&p, task / heads, task % heads, None, sp),
        _ => forward_head(&p, task / heads, task % heads),
    };
    let results: Vec<(Vec<f32>, Vec<f32>)> = if b * heads * tq * tk * dh < SEQ_ATTENTION_MACS {
        (0..b * heads).map(head).collect::<Result<_>>()?
    } else {
        super::map_tasks(b * heads, head).into_iter().collect::<Result<_>>()?
    };
    let mut out = vec![0.0f32; b * tq * w];
    let mut lse = Vec::with_capacity(b * heads * tq);
    let mut outs = Vec::with_capacity(results.len());
    for (o, l) in results {
        outs.push(o);
        lse.extend_from_slice(&l);
    }
    scatter(&mut out, &outs, tq, heads, dh);
    let _ = p.b;
    Ok((out, lse))
}

impl Graph {
    /// Multi-head attention `softmax(Q·Kᵀ·scale + mask)·V`, fused and streaming.
    ///
    /// `k`/`v` may come from another source (text context, a cached K/V of another model); if
    /// they are constants or frozen, no gradient is computed for them. `scale` defaults to
    /// `1/sqrt(Dh)`.
    ///
    /// # Shapes
    /// `q: [B, Tq, H·Dh]`, `k, v: [B, Tk, H·Dh]` → `[B, Tq, H·Dh]`.
    pub fn attention(
        &mut self,
        q: Var,
        k: Var,
        v: Var,
        heads: usize,
        mask: &AttnMask,
        scale: Option<f32>,
    ) -> Result<Var> {
        self.check(&[q, k, v])?;
        let sq = self.expect_rank("attention", "q", q, 3)?;
        let sk = self.expect_rank("attention", "k", k, 3)?;
        let (b, tq, w) = (sq[0], sq[1], sq[2]);
        if heads == 0 || w % heads != 0 || (w / heads) == 0 {
            return Err(invalid("attention", format!("width {w} is not divisible into {heads} heads")));
        }
        let dh = w / heads;
        if sk[0] != b || sk[2] != w {
            return Err(shape_err("attention", "k", format!("[{b}, Tk, {w}]"), &sk));
        }
        let tk = sk[1];
        self.expect_shape("attention", "v", v, &sk)?;
        let scale = scale.unwrap_or(1.0 / (dh as f32).sqrt());
        let tqv = self.value(q)?.contiguous_in(self.pool());
        let tkv = self.value(k)?.contiguous_in(self.pool());
        let tvv = self.value(v)?.contiguous_in(self.pool());
        let (qs, ks, vs) =
            (tqv.as_slice().unwrap_or(&[]), tkv.as_slice().unwrap_or(&[]), tvv.as_slice().unwrap_or(&[]));
        let (out, lse) = attention_forward(qs, ks, vs, b, tq, tk, heads, dh, scale, mask)?;
        let mut pooled = self.pool().take(out.len());
        pooled.copy_from_slice(&out);
        let y = Tensor::pooled(pooled, &[b, tq, w], self.pool());
        let lse = {
            let mut l = self.pool().take(lse.len());
            l.copy_from_slice(&lse);
            Tensor::pooled(l, &[b * heads * tq], self.pool())
        };
        let ysaved = y.clone();
        let mask = mask.clone();
        self.push_op("attention", y, &[q, k, v], move |ctx, g| {
            let pool = ctx.pool().clone();
            let g = g.contiguous_in(&pool);
            let gs = g.as_slice().unwrap_or(&[]);
            let (qs, ks, vs) =
                (tqv.as_slice().unwrap_or(&[]), tkv.as_slice().unwrap_or(&[]), tvv.as_slice().unwrap_or(&[]));
            let os = ysaved.as_slice().unwrap_or(&[]);
            let plan = tile_plan(&mask, tq, tk, BK);
            let p = Problem { q: qs, k: ks, v: vs, b, tq, tk, heads, dh, scale, mask: &mask, bk: BK, plan: &plan };
            let (need_q, need_kv) = (ctx.needs(q), ctx.needs(k) || ctx.needs(v));
            let lse = lse.as_slice().unwrap_or(&[]);
            let res: Vec<(Vec<f32>, Vec<f32>, Vec<f32>)> = super::map_tasks(b * heads, |task| {
                backward_head(&p, os, gs, lse, task / heads, task % heads, need_q, need_kv)
            })
            .into_iter()
            .collect::<Result<_>>()?;
            let mut parts_q = Vec::with_capacity(res.len());
            let mut parts_k = Vec::with_capacity(res.len());
            let mut parts_v = Vec::with_capacity(res.len());
            for (a, bk, c) in res {
                parts_q.push(a);
                parts_k.push(bk);
                parts_v.push(c);
            }
            if need_q {
                let mut dq = pool.take(b * tq * w);
                scatter(&mut dq, &parts_q, tq, heads, dh);
                ctx.accum(q, Tensor::pooled(dq, &[b, tq, w], &pool))?;
            }
            if need_kv {
                let mut dk = pool.take(b * tk * w);
                scatter(&mut dk, &parts_k, tk, heads, dh);
                ctx.accum(k, Tensor::pooled(dk, &[b, tk, w], &pool))?;
                let mut dv = pool.take(b * tk * w);
                scatter(&mut dv, &parts_v, tk, heads, dh);
                ctx.accum(v, Tensor::pooled(dv, &[b, tk, w], &pool))?;
            }
            Ok(())
        })
    }
}
