//! Ops: forward kernels, backward kernels and the [`Graph`](super::Graph) methods that record them.
//!
//! One file per family. Every graph op validates shapes first and returns a typed error naming
//! the op and the argument; kernels after validation cannot fail on input.

pub mod adaln;
pub mod attention;
pub mod elementwise;
pub mod matmul;
pub mod misc;
pub mod norm;
pub mod reduce;
pub mod rope;
pub mod shape;

use rayon::prelude::*;

use super::cpu::{rows_per_task, sequential};

/// Run `f(row_index, row)` over the rows (`width` elements each) of `out`, in parallel.
pub(crate) fn par_rows(out: &mut [f32], width: usize, f: impl Fn(usize, &mut [f32]) + Sync + Send) {
    if width == 0 || out.is_empty() {
        return;
    }
    let rows = out.len() / width;
    let per = rows_per_task(rows, width);
    if rows <= per || sequential() {
        for (r, row) in out.chunks_mut(width).enumerate() {
            f(r, row);
        }
        return;
    }
    out.par_chunks_mut(per * width).enumerate().for_each(|(c, chunk)| {
        for (j, row) in chunk.chunks_mut(width).enumerate() {
            f(c * per + j, row);
        }
    });
}

/// `[f(0), …, f(n − 1)]`, the tasks spread over rayon's pool unless this thread is
/// [`sequential`] (then in order on the calling thread).
pub(crate) fn map_tasks<T: Send>(n: usize, f: impl Fn(usize) -> T + Sync + Send) -> Vec<T> {
    if sequential() {
        (0..n).map(f).collect()
    } else {
        (0..n).into_par_iter().map(f).collect()
    }
}

/// Run `f(chunk_start, chunk)` over large flat chunks of `out`, in parallel.
pub(crate) fn par_flat(out: &mut [f32], f: impl Fn(usize, &mut [f32]) + Sync + Send) {
    const CH: usize = 32_768;
    if out.len() <= CH || sequential() {
        f(0, out);
        return;
    }
    out.par_chunks_mut(CH).enumerate().for_each(|(c, chunk)| f(c * CH, chunk));
}

/// One row-parallel pass over `n` rows writing row `r` of `a` (width `wa`) and of `b` (width
/// `wb`; `b` may be empty with `wb == 0`) and adding into a `sum_w`-wide accumulator:
/// `f(r, a_row, b_row, acc)`. Rows go in fixed blocks of 256 and the block accumulators are
/// summed in block order, so the sum is the same for any thread count (as [`column_sums`]).
/// A fused backward uses it to write an input's gradient, a shared embedding's gradient rows
/// and a parameter's gradient (the accumulator) from one read of the upstream gradient.
pub(crate) fn par_rows2_sums(
    n: usize,
    a: &mut [f32],
    wa: usize,
    b: &mut [f32],
    wb: usize,
    sum_w: usize,
    f: impl Fn(usize, &mut [f32], &mut [f32], &mut [f32]) + Sync + Send,
) -> Vec<f32> {
    const BLOCK: usize = 256;
    let nb = n.div_ceil(BLOCK);
    let mut a_blocks: Vec<&mut [f32]> = Vec::with_capacity(nb);
    let mut b_blocks: Vec<&mut [f32]> = Vec::with_capacity(nb);
    // the callers size both outputs `n · width` (an internal invariant, not input)
    let (mut ra, mut rb) = (&mut a[..n * wa], &mut b[..n * wb]);
    for k in 0..nb {
        let rows = BLOCK.min(n - k * BLOCK);
        let (ha, ta) = std::mem::take(&mut ra).split_at_mut(rows * wa);
        let (hb, tb) = std::mem::take(&mut rb).split_at_mut(rows * wb);
        a_blocks.push(ha);
        b_blocks.push(hb);
        (ra, rb) = (ta, tb);
    }
    let run = |k: usize, ab: &mut [f32], bb: &mut [f32]| {
        let mut acc = vec![0.0f32; sum_w];
        let rows = BLOCK.min(n - k * BLOCK);
        for j in 0..rows {
            let ar = if wa > 0 { &mut ab[j * wa..(j + 1) * wa] } else { &mut [][..] };
            let br = if wb > 0 { &mut bb[j * wb..(j + 1) * wb] } else { &mut [][..] };
            f(k * BLOCK + j, ar, br, &mut acc);
        }
        acc
    };
    let blocks: Vec<Vec<f32>> = if nb <= 1 || sequential() {
        a_blocks.into_iter().zip(b_blocks).enumerate().map(|(k, (ab, bb))| run(k, ab, bb)).collect()
    } else {
        a_blocks.into_par_iter().zip(b_blocks).enumerate().map(|(k, (ab, bb))| run(k, ab, bb)).collect()
    };
    let mut out = vec![0.0f32; sum_w];
    for b in &blocks {
        for (o, v) in out.iter_mut().zip(b) {
            *o += v;
        }
    }
    out
}

/// `Σ_r row(r)` over `n` rows of width `d`, where `add(r, acc)` adds row `r` into `acc`: blocks
/// of rows summed on the worker threads, the block sums then added in block order (a weight's
/// or bias's gradient, reduced over every token).
pub(crate) fn column_sums(n: usize, d: usize, add: impl Fn(usize, &mut [f32]) + Sync + Send) -> Vec<f32> {
    par_rows2_sums(n, &mut [], 0, &mut [], 0, d, |r, _, _, acc| add(r, acc))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_output_rows_and_block_sums_match_a_plain_loop() {
        // 1000 rows: four blocks, the last one short; widths 3 and 5, sums 2 wide
        let n = 1000;
        let f = |r: usize, a: &mut [f32], b: &mut [f32], acc: &mut [f32]| {
            for (j, v) in a.iter_mut().enumerate() {
                *v = (r * 3 + j) as f32;
            }
            for (j, v) in b.iter_mut().enumerate() {
                *v += (r + j) as f32 * 0.5;
            }
            acc[0] += r as f32;
            acc[1] += 1.0;
        };
        let (mut a, mut b) = (vec![-1.0f32; n * 3], vec![1.0f32; n * 5]);
        let sums = par_rows2_sums(n, &mut a, 3, &mut b, 5, 2, f);
        for r in 0..n {
            for j in 0..3 {
                assert_eq!(a[r * 3 + j], (r * 3 + j) as f32);
            }
            for j in 0..5 {
                assert_eq!(b[r * 5 + j], 1.0 + (r + j) as f32 * 0.5);
            }
        }
        assert_eq!(sums, vec![(n * (n - 1) / 2) as f32, n as f32]);
        // an absent second output, and the same sums on one thread (block order fixed)
        let mut a1 = vec![0.0f32; n * 3];
        let seq = crate::engine::cpu::Cpu::new(1);
        let s1 = seq.scope(|| par_rows2_sums(n, &mut a1, 3, &mut [], 0, 2, f));
        assert_eq!(s1, sums);
        assert_eq!(a1, a);
        assert_eq!(column_sums(n, 1, |r, acc| acc[0] += r as f32), vec![(n * (n - 1) / 2) as f32]);
    }
}
