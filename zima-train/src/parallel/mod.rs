//! Data-parallel training: the ranks of a job, their shards of each batch, and the gradient
//! all-reduce.
//!
//! A job of `N` ranks trains one model on one global batch of `B` clips per step: rank `r`
//! prepares clips `step·B + r·B/N … step·B + (r+1)·B/N − 1` of the sampler's stream
//! ([`shard_index`]), so the ranks read disjoint shards and together the clips a single
//! process reads. Every sample draws its noise from its own stream
//! ([`crate::train::sample_rngs`], by its position in the global batch, in one process too),
//! so a sample's loss does not depend on which rank computes it, nor on how many there are. Each rank back-propagates its shard; [`GradSync`] sums the
//! gradients over the ranks while the last backward pass of the step still runs (bucket by
//! bucket, as the pass finishes them) and divides by `N`: every rank then holds the gradient
//! of the global batch and takes the same optimiser step, so the weights stay identical on
//! every rank without being exchanged.
//!
//! The communication goes through [`Collective`]: [`Solo`] for one process, and with the
//! `mpi` feature an MPI communicator ([`mpi::MpiWorld`], rsmpi over the system's MPI library),
//! which `zima train` opens when it is started by `mpirun` or `srun` ([`launched_by_mpi`]).

use std::fmt::Debug;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use zima_models::engine::autodiff::{Graph, Var};
use zima_models::engine::param::{ParamId, ParamStore};

use crate::train::TrainError;

#[cfg(feature = "mpi")]
pub mod mpi;

/// Starts the reduction of a chunk of a [`Collective::sum_overlapped`] call.
pub trait ChunkStarter {
    /// Fills chunk `k` of the send buffer with `fill` and starts its reduction. Chunks are
    /// started in the same order on every rank.
    fn start(&mut self, k: usize, fill: &mut dyn FnMut(&mut [f32]));
    /// Lets the reductions in flight advance (called as the pass goes).
    fn progress(&mut self) {}
}

/// How a [`Collective::sum_overlapped`] call went.
#[derive(Debug, Default, Clone, Copy, PartialEq)]
pub struct Overlapped {
    /// Seconds spent waiting for the reductions after `produce` returned.
    pub wait_s: f64,
    /// Floats whose reduction had completed when `produce` returned (hidden behind it).
    pub hidden: usize,
}

/// The collective operations data-parallel training needs.
pub trait Collective: Send + Sync + Debug {
    /// This process's rank, `0 … size − 1`.
    fn rank(&self) -> usize;
    /// The number of ranks.
    fn size(&self) -> usize;
    /// Element-wise sum over the ranks, in place (blocking).
    fn sum_f64(&self, values: &mut [f64]);
    /// `value` of every rank, in rank order.
    fn gather_u64(&self, value: u64) -> Vec<u64>;
    /// Element-wise sums over the ranks of the chunks `bounds[k] … bounds[k+1]` of `send` into
    /// `recv`: `produce` starts each chunk (all of them, each once) as its data is ready, while
    /// the reductions of the chunks already started proceed; returns when every chunk is
    /// reduced.
    fn sum_overlapped(
        &self,
        send: &mut [f32],
        recv: &mut [f32],
        bounds: &[usize],
        produce: &mut dyn FnMut(&mut dyn ChunkStarter) -> Result<(), String>,
    ) -> Result<Overlapped, String>;
    /// Ends the whole job (every rank) with exit code `code`.
    fn abort(&self, code: i32) -> !;
}

/// A single process: rank 0 of 1.
#[derive(Debug, Default, Clone, Copy)]
pub struct Solo;

struct SoloStarter<'a> {
    send: &'a mut [f32],
    recv: &'a mut [f32],
    bounds: &'a [usize],
}

impl ChunkStarter for SoloStarter<'_> {
    fn start(&mut self, k: usize, fill: &mut dyn FnMut(&mut [f32])) {
        let r = self.bounds[k]..self.bounds[k + 1];
        fill(&mut self.send[r.clone()]);
        self.recv[r.clone()].copy_from_slice(&self.send[r]);
    }
}

impl Collective for Solo {
    fn rank(&self) -> usize {
        0
    }
    fn size(&self) -> usize {
        1
    }
    fn sum_f64(&self, _values: &mut [f64]) {}
    fn gather_u64(&self, value: u64) -> Vec<u64> {
        vec![value]
    }
    fn sum_overlapped(
        &self,
        send: &mut [f32],
        recv: &mut [f32],
        bounds: &[usize],
        produce: &mut dyn FnMut(&mut dyn ChunkStarter) -> Result<(), String>,
    ) -> Result<Overlapped, String> {
        produce(&mut SoloStarter { send, recv, bounds })?;
        Ok(Overlapped { wait_s: 0.0, hidden: send.len() })
    }
    fn abort(&self, code: i32) -> ! {
        std::process::exit(code)
    }
}

/// The single-process communicator.
pub fn solo() -> Arc<dyn Collective> {
    Arc::new(Solo)
}

/// Whether this process was started by an MPI launcher (`mpirun` / `mpiexec` of Open MPI or
/// MPICH, or Slurm's `srun` with PMI/PMIx), read from the variables they set.
pub fn launched_by_mpi() -> bool {
    ["OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "PMIX_RANK", "MPI_LOCALNRANKS"].iter().any(|v| std::env::var_os(v).is_some())
}

/// The sampler index of the `i`-th clip rank `rank` of `size` prepares, for a global batch of
/// `batch` clips per step: rank `r` takes positions `r·b … (r+1)·b − 1` of each step's batch
/// (`b = batch / size`).
pub fn shard_index(i: u64, batch: u64, rank: u64, size: u64) -> u64 {
    let b = (batch / size.max(1)).max(1);
    (i / b) * batch + rank * b + i % b
}

/// What a rank's gradient all-reduces cost, summed over a run.
#[derive(Debug, Default, Clone, Copy, PartialEq, serde::Serialize)]
pub struct SyncStats {
    /// Reductions (one per optimiser update).
    pub reduces: u64,
    /// Floats reduced.
    pub floats: u64,
    /// Seconds from the start of each backward pass whose gradients were reduced to the end of
    /// its reduction (the pass and the communication together).
    pub pass_s: f64,
    /// Seconds spent waiting for the reductions after the pass ended (the communication not
    /// hidden behind the pass, and the wait for slower ranks).
    pub wait_s: f64,
    /// Floats whose reduction had completed when the pass ended.
    pub hidden_floats: u64,
}

/// Where this rank's training stands: the stage, the step it is in and the last checkpoint
/// (rank 0's), readable from another thread — what a rank stopped by a signal reports
/// ([`JobProgress::report`]; a rank blocked in a collective of a job that lost a rank is
/// stopped by `mpirun` this way).
#[derive(Debug, Default)]
pub struct JobProgress {
    stage: Mutex<String>,
    step: AtomicU64,
    checkpoint: AtomicU64,
}

impl JobProgress {
    /// A stage starts at step `step` (resumed from the checkpoint of `step` steps when > 0).
    pub fn start(&self, stage: &str, step: u64) {
        *self.stage.lock().unwrap_or_else(|e| e.into_inner()) = stage.to_string();
        self.step.store(step, Ordering::SeqCst);
        self.checkpoint.store(step, Ordering::SeqCst);
    }

    /// Step `step` (0-based) begins.
    pub fn step(&self, step: u64) {
        self.step.store(step, Ordering::SeqCst);
    }

    /// A checkpoint of `steps` completed steps was written.
    pub fn checkpoint(&self, steps: u64) {
        self.checkpoint.store(steps, Ordering::SeqCst);
    }

    /// `zima: rank r of N: <why> in stage 's' during step k (last checkpoint: step c)`.
    pub fn report(&self, rank: usize, size: usize, why: &str) -> String {
        let stage = self.stage.lock().unwrap_or_else(|e| e.into_inner()).clone();
        let (step, ck) = (self.step.load(Ordering::SeqCst), self.checkpoint.load(Ordering::SeqCst));
        let ck = if ck == 0 { "none yet".to_string() } else { format!("step {ck}") };
        if stage.is_empty() {
            format!("zima: rank {rank} of {size}: {why} before its stage started")
        } else {
            format!("zima: rank {rank} of {size}: {why} in stage '{stage}' during step {step} (last checkpoint: {ck})")
        }
    }
}

/// The job a stage trains in: its communicator, what its reductions cost and where it stands.
#[derive(Debug, Clone)]
pub struct Parallel {
    /// The ranks.
    pub comm: Arc<dyn Collective>,
    /// Summed over every [`GradSync`] made by [`Parallel::grad_sync`].
    pub stats: Arc<Mutex<SyncStats>>,
    /// The stage and step this rank is in.
    pub progress: Arc<JobProgress>,
}

impl Default for Parallel {
    fn default() -> Self {
        Parallel::new(solo())
    }
}

impl Parallel {
    /// The job of `comm`'s ranks.
    pub fn new(comm: Arc<dyn Collective>) -> Self {
        Parallel { comm, stats: Arc::default(), progress: Arc::default() }
    }

    /// A gradient reducer over the job's ranks, counting into [`Parallel::stats`].
    pub fn grad_sync(&self) -> GradSync {
        GradSync { comm: self.comm.clone(), send: Vec::new(), recv: Vec::new(), stats: self.stats.clone() }
    }

    /// What the reductions have cost so far.
    pub fn stats(&self) -> SyncStats {
        *self.stats.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Seconds one blocking all-reduce of `floats` floats takes (the mean of `repeats`, every
    /// rank taking part): what a reduction not overlapped with the pass would cost.
    pub fn time_reduce(&self, floats: usize, repeats: usize) -> Result<f64, TrainError> {
        let n = floats.max(1);
        let step = chunk_floats(n);
        let mut bounds: Vec<usize> = (0..n).step_by(step).collect();
        bounds.push(n);
        let (mut send, mut recv) = (vec![0.0f32; n], vec![0.0f32; n]);
        let t = Instant::now();
        for _ in 0..repeats.max(1) {
            self.comm
                .sum_overlapped(&mut send, &mut recv, &bounds, &mut |st| {
                    for k in (0..bounds.len() - 1).rev() {
                        st.start(k, &mut |_| {});
                    }
                    Ok(())
                })
                .map_err(|e| TrainError::Settings(format!("all-reduce: {e}")))?;
        }
        Ok(t.elapsed().as_secs_f64() / repeats.max(1) as f64)
    }
}

/// The gradient all-reduce of one parameter store ([`GradSync::backward`]).
#[derive(Debug, Clone)]
pub struct GradSync {
    comm: Arc<dyn Collective>,
    send: Vec<f32>,
    recv: Vec<f32>,
    stats: Arc<Mutex<SyncStats>>,
}

impl Default for GradSync {
    fn default() -> Self {
        Parallel::default().grad_sync()
    }
}

/// Chunk size of the reduction: about 16 chunks per store, between 16 Ki and 4 Mi floats.
fn chunk_floats(total: usize) -> usize {
    (total / 16).clamp(1 << 14, 1 << 22)
}

impl GradSync {
    /// The communicator.
    pub fn comm(&self) -> &Arc<dyn Collective> {
        &self.comm
    }

    /// Replaces `store`'s gradients by their mean over the ranks, without a backward pass
    /// (for an update whose last pass had nothing to back-propagate).
    pub fn reduce(&mut self, store: &mut ParamStore) -> Result<(), TrainError> {
        if self.comm.size() <= 1 {
            return Ok(());
        }
        self.run(None, store)
    }

    /// Back-propagates `loss` of graph `g` into `store`'s gradients. On the step's `last` pass
    /// (the one after which the optimiser steps) with several ranks, the gradients are summed
    /// over the ranks as the pass finishes them and divided by the number of ranks: on return
    /// every rank holds the mean of the ranks' accumulated gradients.
    pub fn backward(&mut self, g: Graph, loss: Var, store: &mut ParamStore, last: bool) -> Result<(), TrainError> {
        if !last || self.comm.size() <= 1 {
            g.backward(loss, store)?;
            return Ok(());
        }
        self.run(Some((g, loss)), store)
    }

    /// The reduction, overlapped with the pass `pass` when there is one.
    fn run(&mut self, pass: Option<(Graph, Var)>, store: &mut ParamStore) -> Result<(), TrainError> {
        let t0 = Instant::now();
        // the flat layout of the store's gradient buckets, and each parameter's flat range
        let sizes: Vec<usize> = store.grad_buckets_mut().iter().map(|b| b.len()).collect();
        let mut base = Vec::with_capacity(sizes.len());
        let mut total = 0usize;
        for s in &sizes {
            base.push(total);
            total += s;
        }
        let ids: Vec<ParamId> = store.ids().collect();
        let mut flat: Vec<Option<std::ops::Range<usize>>> = Vec::with_capacity(ids.len());
        for id in &ids {
            flat.push(store.grad_range(*id).map(|(b, r)| base[b] + r.start..base[b] + r.end));
        }
        let step = chunk_floats(total);
        let mut bounds: Vec<usize> = (0..total).step_by(step).collect();
        bounds.push(total);
        let chunks = bounds.len() - 1;
        // parameters not yet finished per chunk
        let mut pending = vec![0usize; chunks];
        let chunks_of = |r: &std::ops::Range<usize>| {
            let first = r.start / step;
            let last = (r.end.max(r.start + 1) - 1) / step;
            first..=last.min(chunks.saturating_sub(1))
        };
        for r in flat.iter().flatten().filter(|r| !r.is_empty()) {
            for k in chunks_of(r) {
                pending[k] += 1;
            }
        }
        self.send.resize(total, 0.0);
        self.recv.resize(total, 0.0);
        let copy = |st: &ParamStore, r: std::ops::Range<usize>, dst: &mut [f32]| {
            for (b, buf) in st.grad_buckets().iter().enumerate() {
                let (lo, hi) = (base[b].max(r.start), (base[b] + buf.len()).min(r.end));
                if lo < hi {
                    dst[lo - r.start..hi - r.start].copy_from_slice(&buf[lo - base[b]..hi - base[b]]);
                }
            }
        };
        let mut graph = pass;
        let mut failed = None;
        let bounds_ref = &bounds;
        let done = self
            .comm
            .clone()
            .sum_overlapped(&mut self.send, &mut self.recv, &bounds, &mut |starter| {
                // chunks start in descending order (the pass finishes the last parameters first)
                let mut next = chunks;
                let start_ready = |starter: &mut dyn ChunkStarter,
                                   st: &ParamStore,
                                   pending: &[usize],
                                   next: &mut usize,
                                   all: bool| {
                    while *next > 0 && (all || pending[*next - 1] == 0) {
                        let k = *next - 1;
                        starter.start(k, &mut |dst| copy(st, bounds_ref[k]..bounds_ref[k + 1], dst));
                        *next = k;
                    }
                };
                let r = match graph.take() {
                    Some((g, loss)) => g
                        .backward_observed(loss, store, &mut |id, st| {
                            if let Some(Some(r)) = flat.get(id.index()) {
                                if !r.is_empty() {
                                    for k in chunks_of(r) {
                                        pending[k] -= 1;
                                    }
                                }
                            }
                            start_ready(&mut *starter, st, &pending, &mut next, false);
                            starter.progress();
                        })
                        .map(|_| ()),
                    None => Ok(()),
                };
                // every chunk is started, also when the pass failed (the other ranks wait for it)
                start_ready(&mut *starter, store, &pending, &mut next, true);
                if let Err(e) = r {
                    failed = Some(e);
                }
                Ok(())
            })
            .map_err(|e| TrainError::Settings(format!("gradient all-reduce: {e}")))?;
        if let Some(e) = failed {
            return Err(e.into());
        }
        let inv = 1.0 / self.comm.size() as f32;
        for (b, buf) in store.grad_buckets_mut().iter_mut().enumerate() {
            for (d, s) in buf.iter_mut().zip(&self.recv[base[b]..base[b] + sizes[b]]) {
                *d = *s * inv;
            }
        }
        let mut st = self.stats.lock().unwrap_or_else(|e| e.into_inner());
        st.reduces += 1;
        st.floats += total as u64;
        st.pass_s += t0.elapsed().as_secs_f64();
        st.wait_s += done.wait_s;
        st.hidden_floats += done.hidden as u64;
        Ok(())
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn the_shards_of_a_step_are_disjoint_and_are_the_single_process_clips() {
        for (batch, size) in [(8u64, 1u64), (8, 2), (12, 3), (32, 4), (6, 6)] {
            let b = batch / size;
            for step in 0..5u64 {
                let mut all: Vec<u64> = (0..size)
                    .flat_map(|r| (step * b..(step + 1) * b).map(move |i| shard_index(i, batch, r, size)))
                    .collect();
                all.sort_unstable();
                let single: Vec<u64> = (step * batch..(step + 1) * batch).collect();
                assert_eq!(all, single, "batch {batch}, {size} ranks, step {step}");
            }
        }
    }

    #[test]
    fn a_rank_names_its_stage_step_and_last_checkpoint() {
        let p = JobProgress::default();
        assert_eq!(p.report(1, 2, "stopped"), "zima: rank 1 of 2: stopped before its stage started");
        p.start("fast", 0);
        p.step(3);
        let none = "zima: rank 0 of 2: stopped in stage 'fast' during step 3 (last checkpoint: none yet)";
        assert_eq!(p.report(0, 2, "stopped"), none);
        p.checkpoint(5);
        p.step(7);
        assert!(p.report(0, 2, "stopped").ends_with("during step 7 (last checkpoint: step 5)"));
        // a resumed stage starts from its checkpoint
        p.start("video", 40);
        assert!(p.report(0, 4, "stopped").ends_with("in stage 'video' during step 40 (last checkpoint: step 40)"));
    }

    #[test]
    fn one_process_keeps_its_gradients() {
        use zima_models::engine::{Cpu, Tensor};
        let mut store = ParamStore::new();
        let w = store.add("w", Tensor::from_vec(vec![1.0, 2.0, 3.0], &[3]).unwrap()).unwrap();
        let mut sync = GradSync::default();
        let cpu = Cpu::new(1);
        let mut g = Graph::new(&cpu);
        let v = g.param(&store, w).unwrap();
        let sq = g.mul(v, v).unwrap();
        let l = g.sum_all(sq).unwrap();
        store.zero_grad();
        sync.backward(g, l, &mut store, true).unwrap();
        assert_eq!(store.grad(w).unwrap(), &[2.0, 4.0, 6.0]);
        sync.reduce(&mut store).unwrap();
        assert_eq!(store.grad(w).unwrap(), &[2.0, 4.0, 6.0]);
    }
}
