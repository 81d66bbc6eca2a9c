//! Background clip preparation: [`Prefetcher`] runs [`ClipSampler::sample_packed`] on worker
//! threads and hands the clips out in index order.
//!
//! Workers claim indices in increasing order; finished clips wait in a reorder buffer until
//! every earlier index has been handed out, so the output is `start, start + 1, …` whatever the
//! workers' timing, and equals sequential sampling (clips depend only on (seed, index)).
//! Memory is bounded: a worker only claims index `i` while `i < next + queue_capacity`
//! (`next` = the index the consumer waits for), so at most `queue_capacity` clips are being
//! prepared or waiting. A failed clip is handed out in its place as an `Err` (the prefetcher
//! goes on with the next index; a worker panic becomes [`ClipError::Panicked`]). Dropping the
//! prefetcher stops the workers (each finishes the clip it is preparing) and joins them.

use super::clips::{ClipError, ClipSampler, PackedClip};
use std::collections::BTreeMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;

struct State {
    /// Next index a worker will claim.
    claim: u64,
    /// Next index the consumer takes.
    next: u64,
    /// Finished clips by index.
    ready: BTreeMap<u64, Result<PackedClip, ClipError>>,
    shutdown: bool,
    alive: usize,
}

struct Shared {
    state: Mutex<State>,
    /// Signalled when a clip is ready or a worker exits.
    ready: Condvar,
    /// Signalled when the consumer takes a clip or on shutdown.
    space: Condvar,
    capacity: u64,
    /// `(batch, rank, size)`: position `i` is the sampler's clip
    /// [`crate::parallel::shard_index`]`(i, batch, rank, size)` (None: clip `i`).
    shard: Option<(u64, u64, u64)>,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, State> {
        // Nothing panics while holding the lock; a poisoned lock still holds consistent state.
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// Decrements the live-worker count when a worker exits, however it exits.
struct AliveGuard(Arc<Shared>);

impl Drop for AliveGuard {
    fn drop(&mut self) {
        let mut st = self.0.lock();
        st.alive = st.alive.saturating_sub(1);
        drop(st);
        self.0.ready.notify_all();
    }
}

/// Prepares clips on background threads and returns them in index order (see the module docs).
pub struct Prefetcher {
    shared: Arc<Shared>,
    workers: Vec<JoinHandle<()>>,
    next: u64,
}

impl std::fmt::Debug for Prefetcher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Prefetcher")
            .field("next", &self.next)
            .field("workers", &self.workers.len())
            .field("capacity", &self.shared.capacity)
            .finish()
    }
}

fn panic_message(p: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = p.downcast_ref::<&str>() {
        (*s).to_string()
    } else if let Some(s) = p.downcast_ref::<String>() {
        s.clone()
    } else {
        "non-string panic payload".into()
    }
}

fn worker(shared: Arc<Shared>, sampler: Arc<ClipSampler>) {
    let _guard = AliveGuard(shared.clone());
    loop {
        let index = {
            let mut st = shared.lock();
            loop {
                if st.shutdown {
                    return;
                }
                if st.claim < st.next.saturating_add(shared.capacity) {
                    break;
                }
                st = shared.space.wait(st).unwrap_or_else(|e| e.into_inner());
            }
            let i = st.claim;
            st.claim += 1;
            i
        };
        let clip = shared.shard.map_or(index, |(b, r, n)| crate::parallel::shard_index(index, b, r, n));
        let result = catch_unwind(AssertUnwindSafe(|| sampler.sample_packed(clip)))
            .unwrap_or_else(|p| Err(ClipError::Panicked { index: clip, message: panic_message(p.as_ref()) }));
        let mut st = shared.lock();
        st.ready.insert(index, result);
        drop(st);
        shared.ready.notify_all();
    }
}

impl Prefetcher {
    /// Starts `workers` threads preparing clips `start_index, start_index + 1, …` with at most
    /// `queue_capacity` clips in preparation or waiting (use at least `workers`).
    ///
    /// Errors when `workers` or `queue_capacity` is 0 or a thread cannot be spawned.
    pub fn new(
        sampler: Arc<ClipSampler>,
        start_index: u64,
        workers: usize,
        queue_capacity: usize,
    ) -> Result<Prefetcher, ClipError> {
        Self::start(sampler, start_index, workers, queue_capacity, None)
    }

    /// As [`Prefetcher::new`] for rank `rank` of a data-parallel job of `size` ranks sharing a
    /// global batch of `batch` clips per step: position `i` (from `start_position`) is the
    /// sampler's clip [`crate::parallel::shard_index`]`(i, batch, rank, size)`, so the ranks
    /// prepare disjoint shards that together are the single process's clips. Errors unless
    /// `size` divides `batch` and `rank < size`.
    pub fn sharded(
        sampler: Arc<ClipSampler>,
        start_position: u64,
        workers: usize,
        queue_capacity: usize,
        (batch, rank, size): (usize, usize, usize),
    ) -> Result<Prefetcher, ClipError> {
        if size == 0 || rank >= size || !batch.is_multiple_of(size) || batch == 0 {
            return Err(ClipError::Config(format!(
                "rank {rank} of {size} cannot take an equal share of a batch of {batch} clips"
            )));
        }
        Self::start(sampler, start_position, workers, queue_capacity, Some((batch as u64, rank as u64, size as u64)))
    }

    fn start(
        sampler: Arc<ClipSampler>,
        start_index: u64,
        workers: usize,
        queue_capacity: usize,
        shard: Option<(u64, u64, u64)>,
    ) -> Result<Prefetcher, ClipError> {
        if workers == 0 {
            return Err(ClipError::Config("the prefetcher needs at least 1 worker".into()));
        }
        if queue_capacity == 0 {
            return Err(ClipError::Config("the prefetch queue capacity must be at least 1".into()));
        }
        let shared = Arc::new(Shared {
            state: Mutex::new(State {
                claim: start_index,
                next: start_index,
                ready: BTreeMap::new(),
                shutdown: false,
                alive: workers,
            }),
            ready: Condvar::new(),
            space: Condvar::new(),
            capacity: queue_capacity as u64,
            shard,
        });
        let mut p = Prefetcher { shared: shared.clone(), workers: Vec::with_capacity(workers), next: start_index };
        for i in 0..workers {
            let (sh, sa) = (shared.clone(), sampler.clone());
            match std::thread::Builder::new().name(format!("zima-prefetch-{i}")).spawn(move || worker(sh, sa)) {
                Ok(h) => p.workers.push(h),
                Err(e) => {
                    // Workers that never started are not alive; `p` drops and joins the others.
                    let mut st = shared.lock();
                    st.alive = st.alive.saturating_sub(workers - i);
                    drop(st);
                    return Err(ClipError::Prefetch(format!("cannot spawn worker {i}: {e}")));
                }
            }
        }
        Ok(p)
    }

    /// The next clip (index [`Prefetcher::next_index`]), waiting for it if needed. A clip that
    /// failed is returned as its error; the following call moves on to the next index.
    #[allow(clippy::should_implement_trait)]
    pub fn next(&mut self) -> Result<PackedClip, ClipError> {
        let mut st = self.shared.lock();
        loop {
            let want = st.next;
            if let Some(r) = st.ready.remove(&want) {
                st.next += 1;
                self.next = st.next;
                drop(st);
                self.shared.space.notify_all();
                return r;
            }
            if st.alive == 0 {
                return Err(ClipError::Prefetch(format!("all workers have stopped before clip {want}")));
            }
            st = self.shared.ready.wait(st).unwrap_or_else(|e| e.into_inner());
        }
    }

    /// The index the next [`Prefetcher::next`] call returns (to save for resuming).
    pub fn next_index(&self) -> u64 {
        self.next
    }

    /// Number of worker threads.
    pub fn workers(&self) -> usize {
        self.workers.len()
    }

    /// Clips finished and waiting (at most the queue capacity).
    pub fn ready(&self) -> usize {
        self.shared.lock().ready.len()
    }
}

impl Drop for Prefetcher {
    fn drop(&mut self) {
        self.shared.lock().shutdown = true;
        self.shared.space.notify_all();
        self.shared.ready.notify_all();
        for h in self.workers.drain(..) {
            let _ = h.join();
        }
    }
}
