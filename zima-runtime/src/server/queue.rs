//! The inference queue of the policy server: connections hand their decoded observations to a
//! fixed pool of workers, in arrival order; a worker takes every request waiting (up to
//! `max_batch`) into one [`ServedPolicy::infer_batch`] call.
//!
//! Connections are many and mostly waiting on the network; inference is CPU-bound. Keeping the
//! two apart lets hundreds of clients stay connected while only `workers` forward passes run at
//! once, and lets a policy that batches serve a whole queue in one pass.

use super::{ObsValue, ServedPolicy};
use crate::error::RuntimeError;
use std::collections::BTreeMap;
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender, SyncSender};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// What a worker sends back for one request.
#[derive(Debug)]
pub(crate) struct Answer {
    /// The policy's actions, or why it failed.
    pub actions: Result<Vec<f32>, RuntimeError>,
    /// Time spent waiting for a worker (ms).
    pub queue_ms: f64,
    /// Time of the `infer_batch` call that answered it (ms).
    pub infer_ms: f64,
    /// Requests answered by that call.
    pub batch: usize,
}

struct Job {
    obs: BTreeMap<String, ObsValue>,
    queued: Instant,
    reply: SyncSender<Answer>,
}

/// The sending side, shared by every connection.
#[derive(Clone)]
pub(crate) struct InferenceQueue {
    tx: Sender<Job>,
}

impl InferenceQueue {
    /// Starts `workers` worker threads; they end when every clone of the queue is dropped.
    pub(crate) fn start(policy: Arc<dyn ServedPolicy>, workers: usize, max_batch: usize) -> InferenceQueue {
        let (tx, rx) = mpsc::channel::<Job>();
        let rx = Arc::new(Mutex::new(rx));
        for i in 0..workers.max(1) {
            let (p, r) = (policy.clone(), rx.clone());
            let spawned = std::thread::Builder::new()
                .name(format!("zima-serve-{i}"))
                .spawn(move || worker(p.as_ref(), &r, max_batch.max(1)));
            if let Err(e) = spawned {
                eprintln!("zima serve: could not start inference worker {i}: {e}");
            }
        }
        InferenceQueue { tx }
    }

    /// Queues one request and waits for its answer.
    pub(crate) fn infer(&self, obs: BTreeMap<String, ObsValue>) -> Answer {
        let (reply, answer) = mpsc::sync_channel(1);
        let lost = || Answer {
            actions: Err(RuntimeError::Policy("the inference workers have stopped".into())),
            queue_ms: 0.0,
            infer_ms: 0.0,
            batch: 0,
        };
        if self.tx.send(Job { obs, queued: Instant::now(), reply }).is_err() {
            return lost();
        }
        answer.recv().unwrap_or_else(|_| lost())
    }
}

/// Takes the next request (waiting for it), then every request already queued up to
/// `max_batch`, answers them with one `infer_batch` call, and repeats until the queue closes.
fn worker(policy: &dyn ServedPolicy, rx: &Mutex<Receiver<Job>>, max_batch: usize) {
    loop {
        let mut jobs = Vec::new();
        {
            let Ok(rx) = rx.lock() else { return };
            match rx.recv_timeout(Duration::from_millis(200)) {
                Ok(j) => jobs.push(j),
                Err(RecvTimeoutError::Timeout) => continue,
                Err(RecvTimeoutError::Disconnected) => return,
            }
            while jobs.len() < max_batch {
                match rx.try_recv() {
                    Ok(j) => jobs.push(j),
                    Err(_) => break,
                }
            }
        }
        let start = Instant::now();
        let inputs: Vec<&BTreeMap<String, ObsValue>> = jobs.iter().map(|j| &j.obs).collect();
        // A panicking policy answers its batch with an error; the worker keeps serving.
        let results = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| policy.infer_batch(&inputs)))
            .unwrap_or_else(|_| Vec::new());
        let infer_ms = start.elapsed().as_secs_f64() * 1e3;
        let batch = jobs.len();
        let mut results = results.into_iter();
        for job in jobs {
            let actions =
                results.next().unwrap_or_else(|| Err(RuntimeError::Policy("the policy failed on this request".into())));
            let queue_ms = start.saturating_duration_since(job.queued).as_secs_f64() * 1e3;
            let _ = job.reply.send(Answer { actions, queue_ms, infer_ms, batch });
        }
    }
}
