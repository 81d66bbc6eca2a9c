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
    out.par_chunks_mut(per * width)
        .enumerate()
        .for_each(|(c, chunk)| {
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
    out.par_chunks_mut(CH)
        .enumerate()
        .for_each(|(c, chunk)| f(c * CH, chunk));
}

/// `Σ_r row(r)` over `n` rows of width `d`, where `add(r, acc)` adds row `r` into `acc`: blocks
/// of rows summed on the worker threads, the block sums then added in block order (a weight's
/// or bias's gradient, reduced over every token).
pub(crate) fn column_sums(n: usize, d: usize, add: impl Fn(usize, &mut [f32]) + Sync + Send) -> Vec<f32> {
    const BLOCK: usize = 256;
    let blocks: Vec<Vec<f32>> = map_tasks(n.div_ceil(BLOCK), |k| {
        let mut acc = vec![0.0f32; d];
        for r in k * BLOCK..((k + 1) * BLOCK).min(n) {
            add(r, &mut acc);
        }
        acc
    });
    let mut out = vec![0.0f32; d];
    for b in &blocks {
        for (o, v) in out.iter_mut().zip(b) {
            *o += v;
        }
    }
    out
}
