//! The asynchronous Slow/Fast executor with inference-time real-time chunking (docs/design.md §8).
//!
//! Three threads share the newest observation, the newest guidance and an action queue indexed
//! by control tick:
//!
//! - **control** (the clock, at `control_hz`): reads the robot, publishes the observation,
//!   pops the action for the current tick and sends it. An empty slot (a missed deadline) or a
//!   non-finite value holds the last safe command — never a gap, never a NaN.
//! - **slow** (at `slow_hz`): newest observation → [`SlowBranch::rollout`] → guidance, swapped
//!   in atomically (`Arc`), shared read-only.
//! - **fast** (as often as it can, at most once per tick, or once per
//!   [`ExecutorConfig::replan_ticks`]): newest observation + newest guidance + the committed
//!   prefix → [`FastBranch::chunk`] → safety projection → queue. With a Slow branch, Fast
//!   starts only once the first guidance exists (until then the robot holds its start).
//!
//! **RTC.** A chunk is aligned with its observation: the control thread reads the robot at
//! tick `t` just before it sends tick `t`'s command, and the chunk Fast makes from that
//! observation has step `i` at tick `t + i` — the same alignment as a training chunk, whose step
//! 0 is the command sent at the state that anchors it. When Fast starts, the commands of ticks
//! `t … t+d−1` (`d` = `prefix_steps`, the inference delay it must cover) become *committed*:
//! tick `t`'s (already sent) and any later ones already executed come from the record of sent
//! commands, the rest from the queue; they are handed to Fast as the clean prefix and are never
//! replaced. When Fast finishes, only not-yet-executed, uncommitted ticks of the new chunk
//! overwrite the queue. (Aligning step 0 with the next tick instead, one tick after the state
//! the chunk is anchored at, had made every executed command two ticks late and a policy that
//! reproduces its demonstrations open loop move at half their speed closed loop.) The projection of a new chunk starts
//! from the end of its prefix (position and velocity of its last two steps), so the seam is
//! within the velocity/acceleration limits too.

use crate::recorder::{RecordEvent, RecordSink};
use crate::safety::{Outcome, SafetyProjector};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use zima_core::embodiment::NativeChunk;
use zima_core::model::Guidance;
use zima_core::observation::{CameraView, Timestamp};

pub use crate::error::RuntimeError;

/// What the robot reports at a control tick.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotObservation {
    /// Camera views.
    pub views: Vec<CameraView>,
    /// Native state (command-space positions for position-controlled robots).
    pub state: Vec<f64>,
    /// Measured velocity, if known.
    pub velocity: Option<Vec<f64>>,
    /// Current instruction.
    pub instruction: String,
    /// When it was read (executor clock, ns since start).
    pub stamp: Timestamp,
}

/// Robot I/O as the executor drives it.
pub trait Robot: Send {
    /// Reads the current observation (the executor sets `stamp`).
    fn observe(&mut self) -> Result<RobotObservation, RuntimeError>;
    /// Sends one command (native action dims).
    fn command(&mut self, command: &[f64]) -> Result<(), RuntimeError>;
    /// How long ago the state of the last [`Robot::observe`] was measured, for robots whose
    /// states arrive on their own (a ROS 2 `/joint_states` subscription); `None` (the default)
    /// when every observation is a fresh reading. The executor's watchdog holds the robot when
    /// it exceeds [`WatchdogConfig::max_state_age_ticks`] control periods.
    fn state_age(&self) -> Option<Duration> {
        None
    }
}

/// The Slow branch as the executor calls it.
pub trait SlowBranch: Send + Sync {
    /// Observation → guidance, drawing its noise from `seed` (the executor derives it from
    /// [`ExecutorConfig::seed`] and the rollout's sequence number; see [`slow_seed`]).
    fn rollout(&self, obs: &RobotObservation, seed: u64) -> Result<Guidance, RuntimeError>;
}

/// The Fast branch as the executor calls it.
pub trait FastBranch: Send + Sync {
    /// Chunk horizon H.
    fn horizon(&self) -> usize;
    /// What this branch is (recorded, so `zima replay` rebuilds the same branch).
    fn label(&self) -> &str {
        "custom"
    }
    /// A native chunk `[H, n]` whose first `prefix.len()` steps are `prefix`, drawing its noise
    /// from `seed` (see [`fast_seed`]).
    fn chunk(
        &self,
        obs: &RobotObservation,
        guidance: Option<&Guidance>,
        prefix: &[Vec<f64>],
        seed: u64,
    ) -> Result<NativeChunk, RuntimeError>;
    /// Precompute what [`FastBranch::chunk`] derives from `guidance` alone. The executor calls
    /// it on the Slow thread before publishing each guidance, so the first chunk with a new
    /// guidance costs no more than the others. Default: nothing.
    fn prepare_guidance(&self, guidance: &Guidance) -> Result<(), RuntimeError> {
        let _ = guidance;
        Ok(())
    }
}

/// Executor settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExecutorConfig {
    /// Control rate (Hz).
    pub control_hz: f64,
    /// Slow refresh rate (Hz); the Slow thread never runs faster than this.
    pub slow_hz: f64,
    /// Committed prefix length `d` (ticks of inference delay Fast must cover).
    pub prefix_steps: usize,
    /// Ticks between the observations of consecutive chunks (the execution horizon; default 1:
    /// a new chunk from every tick's observation, as fast as Fast allows). With `n > 1`, a chunk
    /// starts only at an observation at least `n` ticks after the last chunk's. Capped at the
    /// Fast horizon minus `prefix_steps`, so a chunk lasts until its successor lands.
    #[serde(default = "one_tick")]
    pub replan_ticks: usize,
    /// Base noise seed: rollout `k` draws from [`slow_seed`]`(seed, k)`, the chunk started at
    /// tick `t` from [`fast_seed`]`(seed, t)`. Both are recorded, so `zima replay` can re-run
    /// every model call exactly.
    #[serde(default)]
    pub seed: u64,
    /// Limits on missing or late inputs.
    #[serde(default)]
    pub watchdog: WatchdogConfig,
}

impl Default for ExecutorConfig {
    fn default() -> ExecutorConfig {
        ExecutorConfig {
            control_hz: 30.0,
            slow_hz: 2.0,
            prefix_steps: 2,
            replan_ticks: 1,
            seed: 0,
            watchdog: WatchdogConfig::default(),
        }
    }
}

/// The executor's watchdogs: limits on missing or late inputs, past which the robot holds its
/// last safe command (the `[policy.watchdog]` table of a policy config; every key optional).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WatchdogConfig {
    /// With a Slow branch: seconds the first guidance may take. Past them the robot keeps
    /// holding its start and [`Executor::fault`] reports the failure, so the run ends with an
    /// error (0: wait forever). Default 30.
    pub first_guidance_s: f64,
    /// Control periods an observation may be missing (the robot's read failed) or old (its
    /// [`Robot::state_age`]) before the robot holds; it resumes with the next fresh state.
    /// Default 5.
    pub max_state_age_ticks: u32,
    /// Seconds of age (since its observation) past which the newest guidance is not used: Fast
    /// makes no chunk, the queued uncommitted actions are dropped and the robot holds until the
    /// Slow thread delivers again (0: no limit). Default 5.
    pub max_guidance_age_s: f64,
}

impl Default for WatchdogConfig {
    fn default() -> WatchdogConfig {
        WatchdogConfig { first_guidance_s: 30.0, max_state_age_ticks: 5, max_guidance_age_s: 5.0 }
    }
}

/// What a watchdog saw.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WatchdogKind {
    /// No first guidance within [`WatchdogConfig::first_guidance_s`] (fatal).
    NoFirstGuidance,
    /// Observations missing or old: the robot holds.
    StateStale,
    /// Fresh observations again: control resumes.
    StateFresh,
    /// The newest guidance is too old: the robot holds.
    GuidanceStale,
    /// A fresh guidance again: Fast resumes.
    GuidanceFresh,
}

/// One watchdog event of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WatchdogEvent {
    /// The control tick it happened at (the next tick to execute, for the Fast thread's).
    pub tick: u64,
    /// ms since the executor started.
    pub at_ms: f64,
    /// What happened.
    pub kind: WatchdogKind,
    /// Details.
    pub message: String,
}

fn one_tick() -> usize {
    1
}

/// SplitMix64 finaliser: decorrelates the seeds derived from one base seed.
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The noise seed of Slow rollout number `sequence` (1-based) under base seed `seed`.
pub fn slow_seed(seed: u64, sequence: u64) -> u64 {
    mix(seed ^ mix(sequence.wrapping_mul(2).wrapping_add(1)))
}

/// The noise seed of the Fast chunk started at control tick `tick` under base seed `seed`.
pub fn fast_seed(seed: u64, tick: u64) -> u64 {
    mix(seed ^ mix(tick.wrapping_mul(2).wrapping_add(2)))
}

/// One control tick's record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TickRecord {
    /// Tick index.
    pub tick: u64,
    /// The command sent.
    pub command: Vec<f64>,
    /// Whether the queue had no action for this tick (the last safe command was held).
    pub held: bool,
    /// How late the tick woke up (ms).
    pub lateness_ms: f64,
    /// Age of the newest guidance at this tick (ms since its observation), if any.
    pub guidance_age_ms: Option<f64>,
    /// When the command went out (ms since the executor started).
    #[serde(default)]
    pub at_ms: f64,
}

/// One Fast chunk's record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChunkRecord {
    /// Tick at which Fast started.
    pub start_tick: u64,
    /// Fast inference latency (ms), model only.
    pub latency_ms: f64,
    /// Safety projection time (ms).
    pub projection_ms: f64,
    /// Age of the observation used (ms).
    pub obs_age_ms: f64,
    /// Age of the guidance used (ms), if any.
    pub guidance_age_ms: Option<f64>,
    /// Sequence number of the guidance used.
    pub guidance_sequence: Option<u64>,
    /// Ticks whose actions this chunk wrote.
    pub written: usize,
    /// The safety outcome.
    pub outcome: Outcome,
    /// The model error, if Fast failed (nothing was written).
    pub error: Option<String>,
}

/// Everything measured during a run.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct ExecutorReport {
    /// Per tick.
    pub ticks: Vec<TickRecord>,
    /// Per Fast chunk.
    pub chunks: Vec<ChunkRecord>,
    /// Slow latencies (ms): each rollout, with the Fast branch's preparation of its guidance.
    pub slow_latency_ms: Vec<f64>,
    /// Slow failures (messages).
    pub slow_errors: Vec<String>,
    /// Robot I/O errors (messages).
    pub io_errors: Vec<String>,
    /// Every (tick, action) handed to Fast as committed prefix.
    pub committed: Vec<(u64, Vec<f64>)>,
    /// Watchdog events, in order.
    #[serde(default)]
    pub watchdog: Vec<WatchdogEvent>,
    /// Wall time of the run (s).
    pub seconds: f64,
}

impl ExecutorReport {
    /// Achieved control rate (Hz): ticks per second between the first and the last command
    /// (start-up before the first tick and shutdown after the last are not control time).
    pub fn control_hz(&self) -> f64 {
        match (self.ticks.first(), self.ticks.last()) {
            (Some(a), Some(b)) if self.ticks.len() > 1 && b.at_ms > a.at_ms => {
                (self.ticks.len() - 1) as f64 / ((b.at_ms - a.at_ms) / 1e3)
            }
            _ => self.ticks.len() as f64 / self.seconds.max(1e-9),
        }
    }
    /// Guidance refresh rate (Hz).
    pub fn guidance_hz(&self) -> f64 {
        self.slow_latency_ms.len() as f64 / self.seconds.max(1e-9)
    }
    /// Ticks that held the last command.
    pub fn deadline_misses(&self) -> usize {
        self.ticks.iter().filter(|t| t.held).count()
    }
    /// Of [`Self::deadline_misses`], the held ticks before the first chunk's command: the
    /// robot holding its start while the first chunk (with a Slow branch, the first guidance
    /// too) is computed. The rest are misses while running.
    pub fn startup_holds(&self) -> usize {
        self.ticks.iter().take_while(|t| t.held).count()
    }
    /// Percentile of Fast latency (ms).
    pub fn fast_latency_percentile(&self, p: f64) -> f64 {
        let mut v: Vec<f64> = self.chunks.iter().filter(|c| c.error.is_none()).map(|c| c.latency_ms).collect();
        percentile(&mut v, p)
    }
}

/// The `p` percentile (0..1) of `v` (NaN when empty).
pub fn percentile(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p.clamp(0.0, 1.0)).round() as usize]
}

#[derive(Default)]
struct Queue {
    /// tick → (action, committed)
    actions: BTreeMap<u64, (Vec<f64>, bool)>,
    /// The commands of the last [`SENT_KEPT`] executed ticks (tick → command), the start of
    /// a prefix whose observation is a tick or more old.
    sent: BTreeMap<u64, Vec<f64>>,
    /// Next tick the control thread will execute.
    next_tick: u64,
}

/// How many executed ticks' commands the queue remembers for prefixes.
const SENT_KEPT: u64 = 64;

struct Shared {
    stop: AtomicBool,
    start: Instant,
    /// The newest observation and the tick it was read at (before that tick's command).
    obs: Mutex<Option<(Arc<RobotObservation>, u64)>>,
    guidance: Mutex<Option<(Arc<Guidance>, u64)>>,
    queue: Mutex<Queue>,
    report: Mutex<ExecutorReport>,
    /// Set by the Fast thread while the newest guidance is too old: the control loop holds.
    guidance_hold: AtomicBool,
    /// A failure that ends the run (see [`Executor::fault`]).
    fault: Mutex<Option<String>>,
}

impl Shared {
    fn now(&self) -> Timestamp {
        Timestamp(self.start.elapsed().as_nanos() as u64)
    }
    fn age_ms(&self, t: Timestamp) -> f64 {
        self.now().seconds_since(t) * 1e3
    }
    fn latest_obs(&self) -> Option<Arc<RobotObservation>> {
        self.latest_obs_tick().map(|(o, _)| o)
    }
    fn latest_obs_tick(&self) -> Option<(Arc<RobotObservation>, u64)> {
        self.obs.lock().ok().and_then(|g| g.clone())
    }
    fn latest_guidance(&self) -> Option<(Arc<Guidance>, u64)> {
        self.guidance.lock().ok().and_then(|g| g.clone())
    }
    fn record<F: FnOnce(&mut ExecutorReport)>(&self, f: F) {
        if let Ok(mut r) = self.report.lock() {
            f(&mut r);
        }
    }
    fn watchdog(&self, tick: u64, kind: WatchdogKind, message: String) {
        let at_ms = self.start.elapsed().as_secs_f64() * 1e3;
        self.record(|r| r.watchdog.push(WatchdogEvent { tick, at_ms, kind, message }));
    }
    fn next_tick(&self) -> u64 {
        self.queue.lock().map_or(0, |q| q.next_tick)
    }
    /// Drops every queued action not yet committed to a chunk's prefix.
    fn drop_uncommitted(&self) {
        if let Ok(mut q) = self.queue.lock() {
            q.actions.retain(|_, (_, committed)| *committed);
        }
    }
}

/// A running executor; [`Executor::stop`] joins its threads and returns the robot and report.
pub struct Executor<R: Robot + 'static> {
    shared: Arc<Shared>,
    control: Option<JoinHandle<R>>,
    workers: Vec<JoinHandle<()>>,
}

impl<R: Robot + 'static> Executor<R> {
    /// Starts the three threads. The first command holds the measured position until Fast
    /// delivers a chunk.
    pub fn start(
        robot: R,
        slow: Option<Arc<dyn SlowBranch>>,
        fast: Arc<dyn FastBranch>,
        safety: SafetyProjector,
        config: ExecutorConfig,
    ) -> Result<Executor<R>, RuntimeError> {
        Executor::start_recording(robot, slow, fast, safety, config, RecordSink::none())
    }

    /// [`Executor::start`], sending every observation, command, chunk and timing to `record`
    /// (see [`crate::recorder`]).
    pub fn start_recording(
        mut robot: R,
        slow: Option<Arc<dyn SlowBranch>>,
        fast: Arc<dyn FastBranch>,
        safety: SafetyProjector,
        config: ExecutorConfig,
        record: RecordSink,
    ) -> Result<Executor<R>, RuntimeError> {
        if !(config.control_hz.is_finite() && config.control_hz > 0.0) {
            return Err(RuntimeError::Settings(format!("control_hz must be positive, got {}", config.control_hz)));
        }
        let first = robot.observe()?;
        if first.state.len() != safety.dims() || first.state.iter().any(|v| !v.is_finite()) {
            return Err(RuntimeError::Settings(format!(
                "initial robot state must be {} finite values, got {:?}",
                safety.dims(),
                first.state
            )));
        }
        let shared = Arc::new(Shared {
            stop: AtomicBool::new(false),
            start: Instant::now(),
            obs: Mutex::new(None),
            guidance: Mutex::new(None),
            queue: Mutex::new(Queue::default()),
            report: Mutex::new(ExecutorReport::default()),
            guidance_hold: AtomicBool::new(false),
            fault: Mutex::new(None),
        });
        let dt = Duration::from_secs_f64(1.0 / config.control_hz);
        let mut workers = Vec::new();
        if record.active() {
            let cameras: Vec<serde_json::Value> =
                first.views.iter().map(|v| serde_json::json!({"name": v.name, "role": v.role})).collect();
            record.send(RecordEvent::Timing {
                t_ns: 0,
                json: serde_json::json!({"session": {
                    "fast": fast.label(),
                    "slow": slow.is_some(),
                    "executor": &config,
                    "cameras": cameras,
                }})
                .to_string(),
            });
        }

        // With a Slow branch, Fast waits for its first guidance: a chunk without one is not
        // what the head was trained on (the robot holds its start meanwhile).
        let needs_guidance = slow.is_some();
        if let Some(slow) = slow {
            let sh = shared.clone();
            let rec = record.clone();
            let period = Duration::from_secs_f64(1.0 / config.slow_hz.max(1e-3));
            let base_seed = config.seed;
            let fast_for_slow = fast.clone();
            workers.push(std::thread::spawn(move || slow_loop(sh, rec, slow, fast_for_slow, period, base_seed)));
        }

        {
            let sh = shared.clone();
            let rec = record.clone();
            let d = config.prefix_steps;
            // a chunk must still cover the ticks until its successor lands (`d` of latency)
            let replan = config.replan_ticks.clamp(1, fast.horizon().saturating_sub(d).max(1)) as u64;
            let base_seed = config.seed;
            let watchdog = config.watchdog.clone();
            workers.push(std::thread::spawn(move || {
                fast_loop(FastLoop { sh, rec, fast, safety, d, replan, base_seed, needs_guidance, watchdog })
            }));
        }

        let sh = shared.clone();
        let rec = record;
        let stale_ticks = config.watchdog.max_state_age_ticks;
        let control = std::thread::spawn(move || control_loop(sh, rec, robot, first.state, dt, stale_ticks));
        Ok(Executor { shared, control: Some(control), workers })
    }

    /// A failure that ends the run, once a watchdog has found one (the robot holds meanwhile):
    /// no first guidance within [`WatchdogConfig::first_guidance_s`]. Whoever drives the
    /// executor checks it, stops, and reports the error.
    pub fn fault(&self) -> Option<String> {
        self.shared.fault.lock().ok().and_then(|f| f.clone())
    }

    /// Stops every thread and returns the robot and the report.
    pub fn stop(mut self) -> Result<(R, ExecutorReport), RuntimeError> {
        self.shared.stop.store(true, Ordering::Relaxed);
        let failed = |what: &str| RuntimeError::Executor(what.into());
        let robot = self
            .control
            .take()
            .ok_or_else(|| failed("control thread already joined"))?
            .join()
            .map_err(|_| failed("control thread panicked"))?;
        for w in self.workers.drain(..) {
            w.join().map_err(|_| failed("worker thread panicked"))?;
        }
        let mut report = self.shared.report.lock().map_err(|_| failed("report lock poisoned"))?.clone();
        report.seconds = self.shared.start.elapsed().as_secs_f64();
        Ok((robot, report))
    }
}

/// The Slow thread: a rollout from the newest observation every `period` (at most), its
/// guidance prepared by the Fast branch and published as the newest one.
fn slow_loop(
    sh: Arc<Shared>,
    rec: RecordSink,
    slow: Arc<dyn SlowBranch>,
    fast_for_slow: Arc<dyn FastBranch>,
    period: Duration,
    base_seed: u64,
) {
    let mut seq = 0u64;
    while !sh.stop.load(Ordering::Relaxed) {
        let t0 = Instant::now();
        let Some(obs) = sh.latest_obs() else {
            std::thread::sleep(Duration::from_millis(1));
            continue;
        };
        let seed = slow_seed(base_seed, seq + 1);
        match slow.rollout(&obs, seed) {
            Ok(mut g) => {
                seq += 1;
                g.sequence = seq;
                g.observed_at = obs.stamp;
                if let Err(e) = fast_for_slow.prepare_guidance(&g) {
                    sh.record(|r| r.slow_errors.push(format!("preparing the guidance for Fast: {e}")));
                }
                if let Ok(mut slot) = sh.guidance.lock() {
                    *slot = Some((Arc::new(g), seq));
                }
                let ms = t0.elapsed().as_secs_f64() * 1e3;
                sh.record(|r| r.slow_latency_ms.push(ms));
                rec.send(RecordEvent::Timing {
                    t_ns: sh.now().0,
                    json: serde_json::json!({"slow_rollout": {"sequence": seq, "latency_ms": ms, "seed": seed, "obs_t_ns": obs.stamp.0}}).to_string(),
                });
            }
            Err(e) => sh.record(|r| r.slow_errors.push(e.to_string())),
        }
        if let Some(rest) = period.checked_sub(t0.elapsed()) {
            sleep_unless_stopped(&sh.stop, rest);
        }
    }
}

/// What the Fast thread owns.
struct FastLoop {
    sh: Arc<Shared>,
    rec: RecordSink,
    fast: Arc<dyn FastBranch>,
    safety: SafetyProjector,
    /// Committed prefix length.
    d: usize,
    /// Ticks between the observations of consecutive chunks.
    replan: u64,
    base_seed: u64,
    /// Wait for the first guidance before the first chunk.
    needs_guidance: bool,
    watchdog: WatchdogConfig,
}

/// The Fast thread: commits the prefix, makes a chunk from the newest observation and guidance,
/// projects it and writes its not-yet-executed, uncommitted steps into the queue.
fn fast_loop(state: FastLoop) {
    let FastLoop { sh, rec, fast, mut safety, d, replan, base_seed, needs_guidance, watchdog } = state;
    let mut last_tick = u64::MAX;
    while !sh.stop.load(Ordering::Relaxed) {
        if needs_guidance && !guidance_usable(&sh, &watchdog) {
            std::thread::sleep(Duration::from_millis(1));
            continue;
        }
        let Some((obs, t)) = sh.latest_obs_tick() else {
            std::thread::sleep(Duration::from_millis(1));
            continue;
        };
        if last_tick != u64::MAX && t < last_tick.saturating_add(replan) {
            std::thread::sleep(Duration::from_micros(200));
            continue;
        }
        let Some(prefix) = commit_prefix(&sh, t, d) else { return };
        let start_tick = t;
        last_tick = start_tick;
        let committed: Vec<(u64, Vec<f64>)> =
            prefix.iter().enumerate().map(|(i, a)| (start_tick + i as u64, a.clone())).collect();
        sh.record(|r| r.committed.extend(committed));
        let guidance = sh.latest_guidance();
        let obs_age_ms = sh.age_ms(obs.stamp);
        let t0 = Instant::now();
        let seed = fast_seed(base_seed, start_tick);
        let result = fast.chunk(&obs, guidance.as_ref().map(|(g, _)| g.as_ref()), &prefix, seed);
        let latency_ms = t0.elapsed().as_secs_f64() * 1e3;
        let g_age = guidance.as_ref().map(|(g, _)| sh.age_ms(g.observed_at));
        let g_seq = guidance.as_ref().map(|(_, s)| *s);
        let entry = |projection_ms: f64, written: usize, outcome: Outcome, error: Option<String>| ChunkRecord {
            start_tick,
            latency_ms,
            projection_ms,
            obs_age_ms,
            guidance_age_ms: g_age,
            guidance_sequence: g_seq,
            written,
            outcome,
            error,
        };
        // a chunk that cannot be used changes nothing in the queue; its record says why
        let refused = |error: String| sh.record(|r| r.chunks.push(entry(0.0, 0, Outcome::Unchanged, Some(error))));
        let chunk = match result {
            Ok(c) if c.dim == safety.dims() && c.horizon() > prefix.len() => c,
            Ok(c) => {
                refused(format!("chunk of {}×{} does not extend the {}-step prefix", c.horizon(), c.dim, prefix.len()));
                continue;
            }
            Err(e) => {
                refused(e.to_string());
                std::thread::sleep(Duration::from_millis(1));
                continue;
            }
        };
        let (suffix, projected) = project_suffix(&mut safety, &chunk, &prefix, &obs);
        let projected = match projected {
            Ok(pr) => pr,
            Err(e) => {
                refused(e.to_string());
                continue;
            }
        };
        let written = write_suffix(&sh, start_tick + prefix.len() as u64, chunk.dim, &projected.chunk.values);
        let record_entry = entry(projected.micros / 1e3, written, projected.outcome, None);
        if rec.active() {
            rec.send(RecordEvent::Chunk {
                t_ns: sh.now().0,
                raw: suffix.values.clone(),
                projected: projected.chunk.values.clone(),
                timing: serde_json::json!({
                    "fast_chunk": &record_entry,
                    "seed": seed,
                    "obs_t_ns": obs.stamp.0,
                    "prefix": &prefix,
                })
                .to_string(),
            });
        }
        sh.record(|r| r.chunks.push(record_entry));
    }
}

/// The guidance watchdogs, run by the Fast thread before each chunk: whether there is a
/// guidance young enough to use. Past [`WatchdogConfig::first_guidance_s`] without one it
/// records the fault; when the newest guidance gets older than
/// [`WatchdogConfig::max_guidance_age_s`] it makes the control loop hold and drops the queued
/// uncommitted actions, until a fresh guidance lands.
fn guidance_usable(sh: &Shared, watchdog: &WatchdogConfig) -> bool {
    let Some((g, seq)) = sh.latest_guidance() else {
        let waited = sh.start.elapsed().as_secs_f64();
        let limit = watchdog.first_guidance_s;
        let faulted = sh.fault.lock().map_or(true, |f| f.is_some());
        if limit > 0.0 && waited > limit && !faulted {
            let last_error = sh.report.lock().ok().and_then(|r| r.slow_errors.last().cloned());
            let message = format!(
                "no guidance from the Slow branch within {limit} s{}",
                last_error.map(|e| format!(" (last Slow error: {e})")).unwrap_or_default()
            );
            if let Ok(mut f) = sh.fault.lock() {
                *f = Some(message.clone());
            }
            sh.watchdog(sh.next_tick(), WatchdogKind::NoFirstGuidance, message);
        }
        return false;
    };
    let age_s = sh.age_ms(g.observed_at) / 1e3;
    let limit = watchdog.max_guidance_age_s;
    let stale = limit > 0.0 && age_s > limit;
    let holding = sh.guidance_hold.load(Ordering::Relaxed);
    if stale && !holding {
        sh.guidance_hold.store(true, Ordering::Relaxed);
        sh.drop_uncommitted();
        sh.watchdog(
            sh.next_tick(),
            WatchdogKind::GuidanceStale,
            format!("guidance {seq} is {age_s:.2} s old (limit {limit} s): holding"),
        );
    } else if !stale && holding {
        sh.guidance_hold.store(false, Ordering::Relaxed);
        sh.watchdog(
            sh.next_tick(),
            WatchdogKind::GuidanceFresh,
            format!("guidance {seq} is {age_s:.2} s old: resuming"),
        );
    }
    !stale
}

/// Commits the prefix of a chunk observed at tick `t`: the commands of ticks `t … t+d−1`,
/// sent (from the record of sent commands) or queued (marked committed, never replaced), up to
/// the first tick that has none. `None` when the queue's lock is poisoned.
fn commit_prefix(sh: &Shared, t: u64, d: usize) -> Option<Vec<Vec<f64>>> {
    let mut q = sh.queue.lock().ok()?;
    let next = q.next_tick;
    let mut prefix = Vec::new();
    for k in t..t + d as u64 {
        let a = if k < next {
            q.sent.get(&k).cloned()
        } else {
            q.actions.get_mut(&k).map(|(a, committed)| {
                *committed = true;
                a.clone()
            })
        };
        match a {
            Some(a) => prefix.push(a),
            None => break,
        }
    }
    Some(prefix)
}

/// Writes the steps of `values` (`n` per tick, the first at tick `first_tick`) into the queue,
/// except for ticks already executed and committed ones; returns how many it wrote.
fn write_suffix(sh: &Shared, first_tick: u64, n: usize, values: &[f64]) -> usize {
    let Ok(mut q) = sh.queue.lock() else { return 0 };
    let next = q.next_tick;
    let mut written = 0;
    for (i, step) in values.chunks(n.max(1)).enumerate() {
        let tick = first_tick + i as u64;
        if tick < next {
            continue; // already executed
        }
        match q.actions.get(&tick) {
            Some((_, true)) => continue, // committed: never replaced
            _ => {
                q.actions.insert(tick, (step.to_vec(), false));
                written += 1;
            }
        }
    }
    written
}

/// The control thread: every `dt`, reads the robot, publishes the observation, sends the
/// queued action of the tick (or holds the last safe command); returns the robot when stopped.
/// It holds while observations are missing or older than `max_stale` ticks (publishing none of
/// them) and while the Fast thread's guidance watchdog says so.
fn control_loop<R: Robot>(
    sh: Arc<Shared>,
    rec: RecordSink,
    mut robot: R,
    start_state: Vec<f64>,
    dt: Duration,
    max_stale: u32,
) -> R {
    let mut last_safe = start_state;
    let mut deadline = Instant::now();
    let mut tick = 0u64;
    let mut stale = StateWatch::new(dt, max_stale);
    while !sh.stop.load(Ordering::Relaxed) {
        let now = Instant::now();
        if now < deadline {
            std::thread::sleep(deadline - now);
        }
        let lateness_ms = Instant::now().saturating_duration_since(deadline).as_secs_f64() * 1e3;
        let observed = match robot.observe() {
            Ok(mut o) => {
                o.stamp = sh.now();
                if rec.active() {
                    rec.send(RecordEvent::Observation {
                        t_ns: o.stamp.0,
                        state: o.state.clone(),
                        velocity: o.velocity.clone(),
                        views: Arc::new(o.views.clone()),
                        instruction: o.instruction.clone(),
                    });
                }
                Some(o)
            }
            Err(e) => {
                sh.record(|r| r.io_errors.push(e.to_string()));
                None
            }
        };
        let state_hold = stale.update(&sh, tick, observed.is_some(), robot.state_age());
        let observed = if state_hold { None } else { observed };
        let hold = state_hold || sh.guidance_hold.load(Ordering::Relaxed);
        let mut queue = sh.queue.lock().ok();
        let action = queue.as_mut().and_then(|q| {
            q.next_tick = tick + 1;
            let a = q.actions.remove(&tick).map(|(a, _)| a);
            // Drop anything older (cannot be executed any more).
            let stale: Vec<u64> = q.actions.range(..tick).map(|(k, _)| *k).collect();
            for k in stale {
                q.actions.remove(&k);
            }
            a
        });
        let (command, held) = match action {
            Some(a) if !hold && a.len() == last_safe.len() && a.iter().all(|v| v.is_finite()) => (a, false),
            _ => (last_safe.clone(), true),
        };
        if let Some(q) = queue.as_mut() {
            q.sent.insert(tick, command.clone());
            if tick >= SENT_KEPT {
                q.sent.remove(&(tick - SENT_KEPT));
            }
        }
        drop(queue);
        // Published once this tick's command is decided, so a prefix starting at this
        // tick always finds it.
        if let (Some(o), Ok(mut slot)) = (observed, sh.obs.lock()) {
            *slot = Some((Arc::new(o), tick));
        }
        if let Err(e) = robot.command(&command) {
            sh.record(|r| r.io_errors.push(e.to_string()));
        }
        rec.send(RecordEvent::Command { t_ns: sh.now().0, command: command.clone() });
        last_safe = command.clone();
        let g_age = sh.latest_guidance().map(|(g, _)| sh.age_ms(g.observed_at));
        let at_ms = sh.start.elapsed().as_secs_f64() * 1e3;
        sh.record(|r| r.ticks.push(TickRecord { tick, command, held, lateness_ms, guidance_age_ms: g_age, at_ms }));
        tick += 1;
        deadline += dt;
        // After a long stall, do not try to catch up with a burst of ticks.
        if Instant::now() > deadline + dt * 4 {
            deadline = Instant::now();
        }
    }
    robot
}

/// The state watchdog of the control loop: counts the ticks since the last fresh observation.
struct StateWatch {
    dt: Duration,
    max_stale: u32,
    missing: u32,
    holding: bool,
}

impl StateWatch {
    fn new(dt: Duration, max_stale: u32) -> StateWatch {
        StateWatch { dt, max_stale, missing: 0, holding: false }
    }

    /// Whether this tick must hold: the observation failed (`observed` false) for more than
    /// `max_stale` ticks in a row, or the robot's state is older than `max_stale` periods.
    fn update(&mut self, sh: &Shared, tick: u64, observed: bool, age: Option<Duration>) -> bool {
        let limit = self.dt * self.max_stale.max(1);
        let old = age.filter(|a| *a > limit);
        self.missing = if observed && old.is_none() { 0 } else { self.missing.saturating_add(1) };
        let hold = old.is_some() || self.missing > self.max_stale;
        if hold != self.holding {
            self.holding = hold;
            let (kind, message) = match (hold, old) {
                (true, Some(a)) => (
                    WatchdogKind::StateStale,
                    format!(
                        "robot state is {:.0} ms old (limit {:.0} ms): holding",
                        a.as_secs_f64() * 1e3,
                        limit.as_secs_f64() * 1e3
                    ),
                ),
                (true, None) => {
                    (WatchdogKind::StateStale, format!("no observation for {} ticks: holding", self.missing))
                }
                (false, _) => (WatchdogKind::StateFresh, "fresh robot state: resuming".to_string()),
            };
            if hold {
                sh.drop_uncommitted();
            }
            sh.watchdog(tick, kind, message);
        }
        hold
    }
}

impl<R: Robot + 'static> Drop for Executor<R> {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
    }
}

/// The safety projection of a new chunk's uncommitted suffix, starting from the end of its
/// committed prefix (position, and velocity over the projector's period, of its last two
/// steps) or from the measured state when there is no prefix; joint limits, velocity and
/// acceleration limits, and the embodiment's EEF workspace boxes when the projector has its
/// kinematics ([`SafetyProjector::for_embodiment`]). Returns the raw suffix and the
/// projection; the executor and `zima replay` share it.
pub fn project_suffix(
    safety: &mut SafetyProjector,
    chunk: &NativeChunk,
    prefix: &[Vec<f64>],
    obs: &RobotObservation,
) -> (NativeChunk, Result<crate::safety::Projection, crate::safety::SafetyError>) {
    let n = chunk.dim;
    let p = prefix.len().min(chunk.horizon());
    let (q0, qd0) = match p {
        0 => (obs.state.clone(), obs.velocity.clone().unwrap_or_else(|| vec![0.0; n])),
        1 => (prefix[0].clone(), vec![0.0; n]),
        _ => {
            let (a, b) = (&prefix[p - 2], &prefix[p - 1]);
            let dt = safety.dt();
            (b.clone(), a.iter().zip(b).map(|(x, y)| (y - x) / dt).collect())
        }
    };
    let suffix = NativeChunk { dim: n, values: chunk.values[p * n..].to_vec() };
    // The measured state completes the chain joints for FK (the EEF workspace boxes).
    let projected = safety.project(&suffix, &q0, Some(&qd0), Some(&obs.state), None);
    (suffix, projected)
}

fn sleep_unless_stopped(stop: &AtomicBool, total: Duration) {
    let until = Instant::now() + total;
    while !stop.load(Ordering::Relaxed) {
        let now = Instant::now();
        if now >= until {
            break;
        }
        std::thread::sleep((until - now).min(Duration::from_millis(5)));
    }
}
