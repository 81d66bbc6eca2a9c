//! [`Collective`] over MPI (rsmpi): the world communicator of an `mpirun` / `srun` job.
//!
//! MPI is initialised with `MPI_THREAD_SERIALIZED` (the training thread makes every call; the
//! data workers and the compute pool never do) and finalised when the [`MpiWorld`] is dropped.
//! The gradient chunks are reduced by non-blocking `MPI_Iallreduce` calls, started in the
//! same order on every rank, into a separate receive buffer (rsmpi exposes no `MPI_IN_PLACE`).

use std::sync::Mutex;
use std::time::Instant;

use mpi::collective::SystemOperation;
use mpi::environment::Universe;
use mpi::request::{LocalScope, Request};
use mpi::topology::{Communicator, SimpleCommunicator};
use mpi::traits::*;
use mpi::Threading;

use super::{ChunkStarter, Collective, Overlapped};

/// The world communicator of an MPI job.
pub struct MpiWorld {
    world: SimpleCommunicator,
    /// Serialises the calls (the threading level is `SERIALIZED`).
    lock: Mutex<()>,
    // finalises MPI when dropped: declared last so the communicator goes first
    _universe: Universe,
}

impl std::fmt::Debug for MpiWorld {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MpiWorld").field("rank", &self.world.rank()).field("size", &self.world.size()).finish()
    }
}

// SAFETY: the communicator is a handle of the MPI library, initialised at
// `MPI_THREAD_SERIALIZED`; every call through `MpiWorld` holds `lock`, so no two threads call
// MPI at once, which is what that level requires.
unsafe impl Send for MpiWorld {}
// SAFETY: as above.
unsafe impl Sync for MpiWorld {}

impl MpiWorld {
    /// Initialises MPI (once per process).
    pub fn init() -> Result<MpiWorld, String> {
        let (universe, level) = mpi::initialize_with_threading(Threading::Serialized)
            .ok_or_else(|| "MPI was already initialised in this process".to_string())?;
        if level < Threading::Serialized {
            return Err(format!("the MPI library offers thread level {level:?}, zima needs Serialized"));
        }
        Ok(MpiWorld { world: universe.world(), lock: Mutex::new(()), _universe: universe })
    }

    fn guard(&self) -> std::sync::MutexGuard<'_, ()> {
        self.lock.lock().unwrap_or_else(|e| e.into_inner())
    }
}

struct MpiStarter<'a, 'b> {
    world: &'b SimpleCommunicator,
    scope: &'b LocalScope<'a>,
    parts: Vec<Option<(&'a mut [f32], &'a mut [f32])>>,
    /// Reductions in flight and their floats.
    requests: Vec<(Request<'a, [f32], &'b LocalScope<'a>>, usize)>,
    /// Floats whose reduction has completed.
    done: usize,
}

impl<'a, 'b> ChunkStarter for MpiStarter<'a, 'b> {
    fn start(&mut self, k: usize, fill: &mut dyn FnMut(&mut [f32])) {
        let Some((send, recv)) = self.parts.get_mut(k).and_then(Option::take) else { return };
        fill(send);
        let send: &'a [f32] = send;
        let n = send.len();
        self.requests.push((self.world.immediate_all_reduce_into(self.scope, send, recv, SystemOperation::sum()), n));
        self.progress();
    }

    /// `MPI_Test` on every reduction in flight: Open MPI advances non-blocking collectives
    /// only inside MPI calls, so the pass calls this as it goes.
    fn progress(&mut self) {
        for (r, n) in std::mem::take(&mut self.requests) {
            match r.test() {
                Ok(_) => self.done += n,
                Err(r) => self.requests.push((r, n)),
            }
        }
    }
}

impl Collective for MpiWorld {
    fn rank(&self) -> usize {
        self.world.rank() as usize
    }
    fn size(&self) -> usize {
        self.world.size() as usize
    }
    fn sum_f64(&self, values: &mut [f64]) {
        let _g = self.guard();
        let send = values.to_vec();
        self.world.all_reduce_into(&send[..], values, SystemOperation::sum());
    }
    fn gather_u64(&self, value: u64) -> Vec<u64> {
        let _g = self.guard();
        let mut out = vec![0u64; self.size()];
        self.world.all_gather_into(&value, &mut out[..]);
        out
    }
    fn sum_overlapped(
        &self,
        send: &mut [f32],
        recv: &mut [f32],
        bounds: &[usize],
        produce: &mut dyn FnMut(&mut dyn ChunkStarter) -> Result<(), String>,
    ) -> Result<Overlapped, String> {
        let _g = self.guard();
        if bounds.first() != Some(&0) || bounds.last() != Some(&send.len()) || send.len() != recv.len() {
            return Err(format!("chunk bounds {bounds:?} for buffers of {} and {} floats", send.len(), recv.len()));
        }
        // the buffers cut into the chunks
        let mut parts = Vec::with_capacity(bounds.len().saturating_sub(1));
        let (mut s, mut r) = (send, recv);
        for w in bounds.windows(2) {
            let (a, b) = s.split_at_mut(w[1] - w[0]);
            let (c, d) = r.split_at_mut(w[1] - w[0]);
            parts.push(Some((a, c)));
            s = b;
            r = d;
        }
        let world = &self.world;
        mpi::request::scope(|scope| {
            let mut starter = MpiStarter { world, scope, parts, requests: Vec::new(), done: 0 };
            let produced = produce(&mut starter);
            // a chunk `produce` left unstarted is started with what its buffer holds, so
            // that every rank issues the same reductions
            for k in 0..starter.parts.len() {
                starter.start(k, &mut |_| {});
            }
            starter.progress();
            let hidden = starter.done;
            let t = Instant::now();
            for (q, _) in starter.requests.drain(..) {
                q.wait();
            }
            produced.map(|()| Overlapped { wait_s: t.elapsed().as_secs_f64(), hidden })
        })
    }
    fn abort(&self, code: i32) -> ! {
        self.world.abort(code)
    }
}
