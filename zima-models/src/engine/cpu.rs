//! The CPU device: faer GEMM, rayon parallelism, and a buffer pool.
//!
//! Legend: `M`, `N`, `K` are GEMM sizes (`C[M,N] = A[M,K]·B[K,N]`).
//!
//! * GEMM goes through faer with `Par::rayon(threads)`; linears fold `B·T` into `M` so faer sees
//!   large products.
//! * Elementwise kernels split rows over rayon's pool (size it once with
//!   `rayon::ThreadPoolBuilder::build_global`, e.g. 2 threads on the reference machine).
//! * A one-thread device runs its work inside [`Cpu::scope`], which marks the calling thread
//!   sequential ([`sequential`]): every kernel then stays on that thread instead of queueing
//!   tasks on the shared pool. The runtime's Slow and Fast branches each own one core this way,
//!   so a Fast chunk never waits behind Slow's tasks in rayon's queue.
//! * [`BufferPool`] recycles f32 buffers by exact length: a training step reuses the buffers that
//!   the previous step dropped, so after the first step no kernel allocates.

use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

use super::error::{invalid, Result};

/// Free lists of f32 buffers keyed by length.
#[derive(Debug, Default)]
pub struct BufferPool {
    free: Mutex<HashMap<usize, Vec<Vec<f32>>>>,
    fresh: AtomicUsize,
    reused: AtomicUsize,
    outstanding: AtomicUsize,
    peak_outstanding: AtomicUsize,
}

impl BufferPool {
    /// An empty pool.
    pub fn new() -> Self {
        Self::default()
    }

    /// A buffer of length `n` with unspecified contents (the caller overwrites every element).
    pub fn take(&self, n: usize) -> Vec<f32> {
        let now = self.outstanding.fetch_add(n * 4, Ordering::Relaxed) + n * 4;
        self.peak_outstanding.fetch_max(now, Ordering::Relaxed);
        let got = {
            let mut free = self.free.lock().unwrap_or_else(|e| e.into_inner());
            free.get_mut(&n).and_then(|v| v.pop())
        };
        match got {
            Some(b) => {
                self.reused.fetch_add(1, Ordering::Relaxed);
                b
            }
            None => {
                self.fresh.fetch_add(1, Ordering::Relaxed);
                vec![0.0; n]
            }
        }
    }

    /// A zero-filled buffer of length `n`.
    pub fn take_zeroed(&self, n: usize) -> Vec<f32> {
        let mut b = self.take(n);
        b.fill(0.0);
        b
    }

    /// Return a buffer to the pool.
    pub fn give_back(&self, b: Vec<f32>) {
        if b.is_empty() {
            return;
        }
        let _ = self
            .outstanding
            .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |v| Some(v.saturating_sub(b.len() * 4)));
        let mut free = self.free.lock().unwrap_or_else(|e| e.into_inner());
        free.entry(b.len()).or_default().push(b);
    }

    /// (fresh allocations, reuses) since creation: steady-state steps should only reuse.
    pub fn stats(&self) -> (usize, usize) {
        (self.fresh.load(Ordering::Relaxed), self.reused.load(Ordering::Relaxed))
    }

    /// Bytes handed out and not yet returned (live tensor buffers), and its high-water mark.
    pub fn outstanding_bytes(&self) -> (usize, usize) {
        (self.outstanding.load(Ordering::Relaxed), self.peak_outstanding.load(Ordering::Relaxed))
    }

    /// Reset the high-water mark of [`BufferPool::outstanding_bytes`] to the current value.
    pub fn reset_peak(&self) {
        self.peak_outstanding.store(self.outstanding.load(Ordering::Relaxed), Ordering::Relaxed);
    }

    /// Bytes currently held in free lists.
    pub fn pooled_bytes(&self) -> usize {
        let free = self.free.lock().unwrap_or_else(|e| e.into_inner());
        free.iter().map(|(n, v)| n * v.len() * 4).sum()
    }

    /// Drop every pooled buffer.
    pub fn clear(&self) {
        self.free.lock().unwrap_or_else(|e| e.into_inner()).clear();
    }
}

thread_local! {
    static SEQUENTIAL: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// True inside a one-thread [`Cpu::scope`] on this thread: kernels run on the calling thread.
#[inline]
pub fn sequential() -> bool {
    SEQUENTIAL.with(|s| s.get())
}

/// Restores the thread's previous [`sequential`] flag (also when the scoped work panics).
struct SequentialGuard(bool);

impl Drop for SequentialGuard {
    fn drop(&mut self) {
        SEQUENTIAL.with(|s| s.set(self.0));
    }
}

/// The CPU device: thread count for GEMM and the buffer pool. Cheap to clone.
#[derive(Clone, Debug)]
pub struct Cpu {
    pool: Arc<BufferPool>,
    threads: usize,
}

impl Default for Cpu {
    fn default() -> Self {
        Self::new(rayon::current_num_threads())
    }
}

impl Cpu {
    /// A CPU device using `threads` threads for GEMM (0 = rayon's pool size).
    pub fn new(threads: usize) -> Self {
        let threads = if threads == 0 { rayon::current_num_threads() } else { threads };
        Self { pool: Arc::new(BufferPool::new()), threads }
    }

    /// The buffer pool.
    pub fn pool(&self) -> &Arc<BufferPool> {
        &self.pool
    }

    /// Number of threads.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Run `f` on this device's threads: with one thread, every kernel `f` starts stays on the
    /// calling thread (see [`sequential`]); with more, kernels use rayon's pool as usual.
    pub fn scope<R>(&self, f: impl FnOnce() -> R) -> R {
        if self.threads > 1 {
            return f();
        }
        let _restore = SequentialGuard(SEQUENTIAL.with(|s| s.replace(true)));
        f()
    }

    /// faer parallelism for large GEMMs.
    pub fn par(&self) -> Par {
        if self.threads <= 1 {
            Par::Seq
        } else {
            Par::rayon(self.threads)
        }
    }
}

/// A read-only matrix operand over a slice: stored row-major `rows × cols` with `row_stride`,
/// used transposed when `trans` is set.
#[derive(Clone, Copy, Debug)]
pub struct MatView<'a> {
    /// Elements, starting at the first one.
    pub data: &'a [f32],
    /// Stored rows.
    pub rows: usize,
    /// Stored columns.
    pub cols: usize,
    /// Distance between stored rows.
    pub row_stride: usize,
    /// Use the transpose.
    pub trans: bool,
}

impl<'a> MatView<'a> {
    /// A dense row-major matrix.
    pub fn new(data: &'a [f32], rows: usize, cols: usize) -> Self {
        Self { data, rows, cols, row_stride: cols, trans: false }
    }

    /// With a row stride.
    pub fn strided(data: &'a [f32], rows: usize, cols: usize, row_stride: usize) -> Self {
        Self { data, rows, cols, row_stride, trans: false }
    }

    /// The transpose (a view).
    pub fn t(self) -> Self {
        Self { trans: !self.trans, ..self }
    }

    /// Logical (rows, cols).
    pub fn dims(&self) -> (usize, usize) {
        if self.trans {
            (self.cols, self.rows)
        } else {
            (self.rows, self.cols)
        }
    }

    fn fits(&self) -> bool {
        self.rows == 0 || self.cols == 0 || (self.rows - 1) * self.row_stride + self.cols <= self.data.len()
    }

    fn faer(&self) -> MatRef<'a, f32> {
        let m = MatRef::from_row_major_slice_with_stride(self.data, self.rows, self.cols, self.row_stride);
        if self.trans {
            m.transpose()
        } else {
            m
        }
    }
}

/// `C = alpha·A·B` (or `C += alpha·A·B` when `accumulate`), `C` row-major `m × n` with `ldc`.
#[allow(clippy::too_many_arguments)]
pub fn gemm(
    c: &mut [f32],
    m: usize,
    n: usize,
    ldc: usize,
    a: MatView<'_>,
    b: MatView<'_>,
    accumulate: bool,
    alpha: f32,
    par: Par,
) -> Result<()> {
    let (am, ak) = a.dims();
    let (bk, bn) = b.dims();
    if am != m || bn != n || ak != bk || !a.fits() || !b.fits() || (m > 0 && n > 0 && (m - 1) * ldc + n > c.len()) {
        return Err(invalid(
            "gemm",
            format!("inconsistent sizes: C {m}x{n} (ldc {ldc}, len {}), A {am}x{ak}, B {bk}x{bn}", c.len()),
        ));
    }
    if m == 0 || n == 0 {
        return Ok(());
    }
    if ak == 0 {
        if !accumulate {
            for r in 0..m {
                c[r * ldc..r * ldc + n].fill(0.0);
            }
        }
        return Ok(());
    }
    // NOTE: faer 0.24.4's `MatMut::from_row_major_slice_with_stride_mut` builds a *column-major*
    // view (row stride 1) while checking row-major bounds, which writes out of bounds; build the
    // row-major view as the transpose of a column-major one instead.
    let dst = MatMut::from_column_major_slice_with_stride_mut(c, n, m, ldc).transpose_mut();
    let acc = if accumulate { Accum::Add } else { Accum::Replace };
    // small products run on the calling thread: waking the pool costs more than it saves
    let par = if m * n * ak < SEQ_GEMM_MACS { Par::Seq } else { par };
    matmul(dst, acc, a.faer(), b.faer(), alpha, par);
    Ok(())
}

/// GEMMs below this many multiply-adds run on the calling thread (≈ 0.15 ms of one core):
/// measured on the 2-core reference machine, faer's parallel hand-off costs more than it saves
/// below this size (Fast chunk 9.8 ms at 2^22 and 12 ms at 2^20, against 9.5 ms here).
pub const SEQ_GEMM_MACS: usize = 1 << 23;

/// `C (+)= alpha·Aᵀ·B` where `A` is stored `[K, M]` and `B` `[K, N]` (both row-major with
/// `K` rows): the weight-gradient GEMM `dW = Gᵀ·X`. For a long `K` and a small output faer
/// parallelises poorly, so `K` is split across the `threads` workers (sequential faer each) and
/// the partial products are summed.
#[allow(clippy::too_many_arguments)]
pub fn gemm_tn_splitk(
    c: &mut [f32],
    a: &[f32],
    b: &[f32],
    m: usize,
    n: usize,
    k: usize,
    accumulate: bool,
    cpu: &Cpu,
) -> Result<()> {
    let threads = cpu.threads().max(1);
    if threads == 1 || k < 4 * m.max(n) || a.len() < k * m || b.len() < k * n || c.len() < m * n {
        return gemm(c, m, n, n, MatView::new(a, k, m).t(), MatView::new(b, k, n), accumulate, 1.0, cpu.par());
    }
    let chunk = k.div_ceil(threads);
    let mut partials: Vec<Vec<f32>> = (1..threads).map(|_| cpu.pool().take(m * n)).collect();
    let results: Vec<Result<()>> = {
        use rayon::prelude::*;
        let mut outs: Vec<&mut [f32]> = Vec::with_capacity(threads);
        outs.push(&mut c[..m * n]);
        for p in partials.iter_mut() {
            outs.push(&mut p[..]);
        }
        outs.into_par_iter()
            .enumerate()
            .map(|(i, out)| {
                let k0 = (i * chunk).min(k);
                let k1 = ((i + 1) * chunk).min(k);
                let acc = i == 0 && accumulate;
                if k1 == k0 {
                    if !acc {
                        out.fill(0.0);
                    }
                    return Ok(());
                }
                let av = MatView::new(&a[k0 * m..k1 * m], k1 - k0, m).t();
                let bv = MatView::new(&b[k0 * n..k1 * n], k1 - k0, n);
                gemm(out, m, n, n, av, bv, acc, 1.0, Par::Seq)
            })
            .collect()
    };
    for r in results {
        r?;
    }
    for p in partials {
        for (d, v) in c.iter_mut().zip(&p) {
            *d += *v;
        }
        cpu.pool().give_back(p);
    }
    Ok(())
}

/// Fast `exp` for f32 (Cephes-style range reduction, degree-6 polynomial; relative error
/// ≈ 2e-7 on [-87, 88]; exactly 0 at or below -87.3, so `exp(-inf) = 0`). Written branch-light so loops vectorise.
#[inline(always)]
pub fn fast_exp(x: f32) -> f32 {
    let x = x.clamp(-87.3, 88.3);
    // round to nearest with the 1.5·2^23 trick: `f32::round` is a libm call on baseline x86-64
    // (no SSE4.1), which would stop the loops from vectorising.
    const MAGIC: f32 = 12_582_912.0;
    let k = (x * std::f32::consts::LOG2_E + MAGIC) - MAGIC;
    let r = x - k * 0.693_359_4 + k * 2.121_944_4e-4;
    let r2 = r * r;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3_f32) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.5;
    let y = p * r2 + r + 1.0;
    // 2^k from the bits of (k + 127 + MAGIC): its low mantissa bits hold k + 127. A float→int
    // `as` cast would be a saturating conversion that LLVM does not vectorise.
    let bits = ((k + (127.0 + MAGIC)).to_bits().wrapping_sub(MAGIC.to_bits())) << 23;
    let v = y * f32::from_bits(bits);
    if x <= -87.3 {
        0.0
    } else {
        v
    }
}

/// Rows per rayon task for a row-wise kernel with rows of `width` elements.
pub(crate) fn rows_per_task(rows: usize, width: usize) -> usize {
    let target = 65_536usize; // elements per task (smaller rows run on the caller)
    (target / width.max(1)).clamp(1, rows.max(1))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vectorised_reductions_match_plain_loops() {
        for n in [0usize, 1, 7, 8, 9, 31, 128, 133] {
            let x: Vec<f32> = (0..n).map(|i| ((i * 37 % 11) as f32 - 5.0) * 0.37).collect();
            let plain: f32 = x.iter().map(|v| v - 0.5).sum();
            assert!((simd::sum_shifted(&x, 0.5, false) - plain).abs() <= 1e-4 * (1.0 + plain.abs()), "n = {n}");
            let sq: f32 = x.iter().map(|v| (v - 0.5) * (v - 0.5)).sum();
            assert!((simd::sum_shifted(&x, 0.5, true) - sq).abs() <= 1e-4 * (1.0 + sq), "n = {n}");
            let mut ok = x.clone();
            ok.extend([f32::MAX, -f32::MAX, -0.0, f32::MIN_POSITIVE / 4.0]);
            assert!(simd::all_finite(&ok), "n = {n}");
            for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
                for at in 0..ok.len() {
                    let mut y = ok.clone();
                    y[at] = bad;
                    assert!(!simd::all_finite(&y), "{bad} at {at} of {} missed", y.len());
                }
            }
        }
    }

    fn naive(a: &MatView<'_>, b: &MatView<'_>) -> Vec<f32> {
        let (m, k) = a.dims();
        let (_, n) = b.dims();
        let at = |v: &MatView<'_>, i: usize, j: usize| {
            if v.trans {
                v.data[j * v.row_stride + i]
            } else {
                v.data[i * v.row_stride + j]
            }
        };
        let mut c = vec![0.0; m * n];
        for i in 0..m {
            for j in 0..n {
                c[i * n + j] = (0..k).map(|p| at(a, i, p) * at(b, p, j)).sum();
            }
        }
        c
    }

    #[test]
    fn gemm_strided_and_transposed_match_naive() {
        let data: Vec<f32> = (0..200).map(|i| ((i * 37) % 17) as f32 - 8.0).collect();
        for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
            let a = MatView { data: &data[3..], rows: 5, cols: 4, row_stride: 9, trans: ta };
            let b = MatView {
                data: &data[50..],
                rows: if ta == tb { 4 } else { 5 },
                cols: if ta == tb { 5 } else { 4 },
                row_stride: 11,
                trans: tb,
            };
            let (m, _) = a.dims();
            let (_, n) = b.dims();
            if a.dims().1 != b.dims().0 {
                continue;
            }
            let mut c = vec![0.0; m * n];
            gemm(&mut c, m, n, n, a, b, false, 1.0, Par::Seq).unwrap_or(());
            assert_eq!(c, naive(&a, &b), "ta={ta} tb={tb}");
        }
    }

    #[test]
    fn every_simd_build_of_the_exponential_loops_matches_the_scalar_code() {
        // whichever build runs here (AVX-512, AVX2 or baseline) agrees with the plain loop,
        // remainders included
        let gelu = crate::engine::ops::elementwise::gelu_tanh_scalar;
        for n in [1usize, 7, 8, 15, 16, 17, 33, 100, 1000] {
            let x: Vec<f32> = (0..n).map(|i| ((i * 37 % 101) as f32 - 50.0) * 0.13).collect();
            let mut out = vec![0.0; n];
            simd::map1(&mut out, &x, gelu);
            for (o, v) in out.iter().zip(&x) {
                assert!((o - gelu(*v)).abs() <= 1e-6 * (1.0 + o.abs()), "gelu({v}): {o}");
            }
            let y: Vec<f32> = x.iter().map(|v| v * 0.5 + 1.0).collect();
            simd::map2(&mut out, &x, &y, |a, b| a * fast_exp(-b));
            for ((o, a), b) in out.iter().zip(&x).zip(&y) {
                assert!((o - a * fast_exp(-b)).abs() <= 1e-6 * (1.0 + o.abs()));
            }
            let mut row = x.clone();
            let sum = simd::exp_shift(&mut row, 2.0);
            let want: f64 = x.iter().map(|v| fast_exp(v - 2.0) as f64).sum();
            assert!((sum as f64 - want).abs() <= 1e-5 * want, "n {n}: {sum} vs {want}");
            for (r, v) in row.iter().zip(&x) {
                assert!((r - fast_exp(v - 2.0)).abs() <= 1e-6 * (1.0 + r.abs()));
            }
        }
    }

    #[test]
    fn fast_exp_accuracy() {
        for i in -1000..1000 {
            let x = i as f32 * 0.087;
            let (a, b) = (fast_exp(x), x.exp());
            assert!((a - b).abs() <= 3e-7 * b + 1e-38, "{x}: {a} vs {b}");
        }
        assert_eq!(fast_exp(f32::NEG_INFINITY), 0.0);
    }
}

/// Runtime SIMD dispatch for the elementwise hot loops. The loop bodies are ordinary Rust that
/// LLVM vectorises; compiling them inside `#[target_feature(enable = "avx2,fma")]` functions lets
/// the same code use 8-wide AVX2+FMA when the CPU has it, although the crate is built for
/// baseline x86-64 (SSE2). The exponential-heavy loops (`map1`, `map2`, `exp_shift`: GELU, SiLU,
/// softmax) also have 16-wide AVX-512 builds, chosen first when the CPU has AVX-512F/VL/DQ/BW.
pub mod simd {
    #[inline(always)]
    fn map1_body(out: &mut [f32], x: &[f32], f: &impl Fn(f32) -> f32) {
        for (o, v) in out.iter_mut().zip(x) {
            *o = f(*v);
        }
    }

    #[inline(always)]
    fn map2_body(out: &mut [f32], x: &[f32], y: &[f32], f: &impl Fn(f32, f32) -> f32) {
        for ((o, a), b) in out.iter_mut().zip(x).zip(y) {
            *o = f(*a, *b);
        }
    }

    #[inline(always)]
    fn exp_shift_body(row: &mut [f32], m: f32) -> f32 {
        exp_shift_lanes::<8>(row, m)
    }

    #[inline(always)]
    fn exp_shift_lanes<const N: usize>(row: &mut [f32], m: f32) -> f32 {
        // N independent partial sums (one vector): a single running sum is a loop-carried
        // dependency that keeps LLVM from vectorising the exponentials at all
        let mut acc = [0.0f32; N];
        let mut chunks = row.chunks_exact_mut(N);
        for c in &mut chunks {
            for (a, v) in acc.iter_mut().zip(c.iter_mut()) {
                *v = super::fast_exp(*v - m);
                *a += *v;
            }
        }
        let mut s = 0.0f32;
        for v in chunks.into_remainder() {
            *v = super::fast_exp(*v - m);
            s += *v;
        }
        acc.iter().sum::<f32>() + s
    }

    #[inline(always)]
    fn max_body(row: &[f32]) -> f32 {
        // 8 independent lanes with a plain compare so LLVM emits packed max instructions
        let mut acc = [f32::NEG_INFINITY; 8];
        let chunks = row.chunks_exact(8);
        let rest = chunks.remainder();
        for c in chunks {
            for (a, v) in acc.iter_mut().zip(c) {
                *a = if *v > *a { *v } else { *a };
            }
        }
        let mut m = f32::NEG_INFINITY;
        for v in acc.iter().chain(rest) {
            m = if *v > m { *v } else { m };
        }
        m
    }

    #[inline(always)]
    fn sum_body(row: &[f32], shift: f32, square: bool) -> f32 {
        // 8 independent partial sums (a single running sum is a loop-carried dependency that
        // keeps LLVM from vectorising the reduction)
        let mut acc = [0.0f32; 8];
        let chunks = row.chunks_exact(8);
        let rest = chunks.remainder();
        for c in chunks {
            for (a, v) in acc.iter_mut().zip(c) {
                let d = *v - shift;
                *a += if square { d * d } else { d };
            }
        }
        let mut s = 0.0f32;
        for v in rest {
            let d = *v - shift;
            s += if square { d * d } else { d };
        }
        acc.iter().sum::<f32>() + s
    }

    #[inline(always)]
    fn finite_body(x: &[f32]) -> bool {
        // x·0 is ±0 for a finite x and NaN for ±∞ or NaN; no early exit, so it vectorises
        let mut acc = [0.0f32; 8];
        let chunks = x.chunks_exact(8);
        let rest = chunks.remainder();
        for c in chunks {
            for (a, v) in acc.iter_mut().zip(c) {
                *a += *v * 0.0;
            }
        }
        acc.iter().chain(rest).all(|v| *v * 0.0 == 0.0)
    }

    #[cfg(target_arch = "x86_64")]
    mod x86 {
        #[target_feature(enable = "avx2,fma")]
        pub(super) unsafe fn finite_256(x: &[f32]) -> bool {
            super::finite_body(x)
        }
        #[target_feature(enable = "avx2,fma")]
        pub(super) unsafe fn sum_256(row: &[f32], shift: f32, square: bool) -> f32 {
            super::sum_body(row, shift, square)
        }
        #[target_feature(enable = "avx2,fma")]
        pub(super) unsafe fn max_256(row: &[f32]) -> f32 {
            super::max_body(row)
        }
        #[target_feature(enable = "avx2,fma")]
        pub(super) unsafe fn map1_256(out: &mut [f32], x: &[f32], f: &impl Fn(f32) -> f32) {
            super::map1_body(out, x, f)
        }
        #[target_feature(enable = "avx2,fma")]
        pub(super) unsafe fn map2_256(out: &mut [f32], x: &[f32], y: &[f32], f: &impl Fn(f32, f32) -> f32) {
            super::map2_body(out, x, y, f)
        }
        #[target_feature(enable = "avx2,fma")]
        pub(super) unsafe fn exp_256(row: &mut [f32], m: f32) -> f32 {
            super::exp_shift_body(row, m)
        }
        // 16-wide builds of the exponential-heavy loops (GELU, SiLU, softmax): the same code,
        // twice the lanes of the AVX2 build on CPUs with AVX-512F.
        #[target_feature(enable = "avx512f,avx512vl,avx512dq,avx512bw,fma")]
        pub(super) unsafe fn map1_512(out: &mut [f32], x: &[f32], f: &impl Fn(f32) -> f32) {
            super::map1_body(out, x, f)
        }
        #[target_feature(enable = "avx512f,avx512vl,avx512dq,avx512bw,fma")]
        pub(super) unsafe fn map2_512(out: &mut [f32], x: &[f32], y: &[f32], f: &impl Fn(f32, f32) -> f32) {
            super::map2_body(out, x, y, f)
        }
        #[target_feature(enable = "avx512f,avx512vl,avx512dq,avx512bw,fma")]
        pub(super) unsafe fn exp_512(row: &mut [f32], m: f32) -> f32 {
            super::exp_shift_lanes::<16>(row, m)
        }
    }

    /// The widest build of the loops this CPU runs (detected once).
    #[derive(Clone, Copy, PartialEq, Eq, Debug)]
    pub enum Level {
        /// Baseline x86-64 / other targets: the plain loops.
        Base,
        /// AVX2 + FMA: the 8-wide builds.
        Avx2,
        /// AVX-512F/VL/DQ/BW (+ AVX2, FMA): also the 16-wide builds of the exponential loops.
        Avx512,
    }

    /// See [`Level`].
    pub fn level() -> Level {
        static LEVEL: std::sync::OnceLock<Level> = std::sync::OnceLock::new();
        *LEVEL.get_or_init(|| {
            #[cfg(target_arch = "x86_64")]
            {
                let avx2 = std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma");
                let avx512 = std::is_x86_feature_detected!("avx512f")
                    && std::is_x86_feature_detected!("avx512vl")
                    && std::is_x86_feature_detected!("avx512dq")
                    && std::is_x86_feature_detected!("avx512bw");
                if avx2 && avx512 {
                    return Level::Avx512;
                }
                if avx2 {
                    return Level::Avx2;
                }
            }
            Level::Base
        })
    }

    /// `out[i] = f(x[i])`.
    #[inline]
    pub fn map1(out: &mut [f32], x: &[f32], f: impl Fn(f32) -> f32) {
        #[cfg(target_arch = "x86_64")]
        {
            match level() {
                // SAFETY: `level` found AVX-512F/VL/DQ/BW, AVX2 and FMA on this CPU.
                Level::Avx512 => return unsafe { x86::map1_512(out, x, &f) },
                // SAFETY: `level` found AVX2 and FMA on this CPU.
                Level::Avx2 => return unsafe { x86::map1_256(out, x, &f) },
                Level::Base => {}
            }
        }
        map1_body(out, x, &f)
    }

    /// `out[i] = f(x[i], y[i])`.
    #[inline]
    pub fn map2(out: &mut [f32], x: &[f32], y: &[f32], f: impl Fn(f32, f32) -> f32) {
        #[cfg(target_arch = "x86_64")]
        {
            match level() {
                // SAFETY: `level` found AVX-512F/VL/DQ/BW, AVX2 and FMA on this CPU.
                Level::Avx512 => return unsafe { x86::map2_512(out, x, y, &f) },
                // SAFETY: `level` found AVX2 and FMA on this CPU.
                Level::Avx2 => return unsafe { x86::map2_256(out, x, y, &f) },
                Level::Base => {}
            }
        }
        map2_body(out, x, y, &f)
    }

    /// `Σ (row[i] − shift)` (`square = false`) or `Σ (row[i] − shift)²` (`square = true`), in
    /// eight interleaved partial sums (the order differs from a left-to-right sum by rounding).
    #[inline]
    pub fn sum_shifted(row: &[f32], shift: f32, square: bool) -> f32 {
        #[cfg(target_arch = "x86_64")]
        {
            if level() != Level::Base {
                // SAFETY: `level` found AVX2 and FMA on this CPU (every level above `Base`).
                return unsafe { x86::sum_256(row, shift, square) };
            }
        }
        sum_body(row, shift, square)
    }

    /// Whether every element is finite (no NaN, no ±∞).
    #[inline]
    pub fn all_finite(x: &[f32]) -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            if level() != Level::Base {
                // SAFETY: `level` found AVX2 and FMA on this CPU (every level above `Base`).
                return unsafe { x86::finite_256(x) };
            }
        }
        finite_body(x)
    }

    /// Largest element (−∞ for an empty row; NaNs are skipped).
    #[inline]
    pub fn row_max(row: &[f32]) -> f32 {
        #[cfg(target_arch = "x86_64")]
        {
            if level() != Level::Base {
                // SAFETY: `level` found AVX2 and FMA on this CPU (every level above `Base`).
                return unsafe { x86::max_256(row) };
            }
        }
        max_body(row)
    }

    /// `row[i] = exp(row[i] − m)`; returns the sum.
    #[inline]
    pub fn exp_shift(row: &mut [f32], m: f32) -> f32 {
        #[cfg(target_arch = "x86_64")]
        {
            match level() {
                // SAFETY: `level` found AVX-512F/VL/DQ/BW, AVX2 and FMA on this CPU.
                Level::Avx512 => return unsafe { x86::exp_512(row, m) },
                // SAFETY: `level` found AVX2 and FMA on this CPU.
                Level::Avx2 => return unsafe { x86::exp_256(row, m) },
                Level::Base => {}
            }
        }
        exp_shift_body(row, m)
    }
}
