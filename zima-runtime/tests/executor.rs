//! The executor under an artificially slow Slow branch, a failing Fast branch and NaN outputs.

#[path = "common/boxed.rs"]
mod boxed;
use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;
use zima_core::array::Array;
use zima_core::embodiment::{DimLimit, Limits, NativeChunk};
use zima_core::model::{Guidance, LayerKv};
use zima_core::observation::Timestamp;
use zima_runtime::executor::{Executor, ExecutorConfig, FastBranch, Robot, RobotObservation, RuntimeError, SlowBranch};
use zima_runtime::safety::{SafetyConfig, SafetyProjector};

/// A position-controlled robot that reaches each command exactly.
struct SimRobot {
    q: Vec<f64>,
    sent: Vec<Vec<f64>>,
}

impl Robot for SimRobot {
    fn observe(&mut self) -> Result<RobotObservation, RuntimeError> {
        Ok(RobotObservation {
            views: vec![],
            state: self.q.clone(),
            velocity: None,
            instruction: "reach".into(),
            stamp: Timestamp(0),
        })
    }
    fn command(&mut self, c: &[f64]) -> Result<(), RuntimeError> {
        self.q = c.to_vec();
        self.sent.push(c.to_vec());
        Ok(())
    }
}

struct SlowSleeper {
    delay: Duration,
}

impl SlowBranch for SlowSleeper {
    fn rollout(&self, obs: &RobotObservation, _seed: u64) -> Result<Guidance, RuntimeError> {
        std::thread::sleep(self.delay);
        let kv = Array::new(vec![1, obs.state.len()], obs.state.iter().map(|v| *v as f32).collect())
            .map_err(|e| RuntimeError::Policy(e.to_string()))?;
        Ok(Guidance {
            model: "sleeper".into(),
            steps: vec![vec![LayerKv { k: kv.clone(), v: kv }]],
            positions: vec![],
            valid: vec![],
            observed_at: obs.stamp,
            sequence: 0,
        })
    }
}

/// Moves every joint toward `goal` by `step` per tick; `mode` selects failures.
struct Reacher {
    goal: f64,
    step: f64,
    delay: Duration,
    calls: AtomicUsize,
    mode: &'static str,
}

impl FastBranch for Reacher {
    fn horizon(&self) -> usize {
        8
    }
    fn chunk(
        &self,
        obs: &RobotObservation,
        _g: Option<&Guidance>,
        prefix: &[Vec<f64>],
        _seed: u64,
    ) -> Result<NativeChunk, RuntimeError> {
        std::thread::sleep(self.delay);
        let call = self.calls.fetch_add(1, Ordering::Relaxed);
        if self.mode == "fail" && call % 2 == 1 {
            return Err(RuntimeError::Policy("model exploded".into()));
        }
        let n = obs.state.len();
        let mut values = Vec::new();
        for p in prefix {
            // A careless model may not reproduce the prefix: the executor must keep the
            // committed actions regardless.
            values.extend(p.iter().map(|v| v + 0.3));
        }
        let mut x = prefix.last().cloned().unwrap_or_else(|| obs.state.clone());
        for _ in prefix.len()..self.horizon() {
            for v in x.iter_mut() {
                *v += (self.goal - *v).clamp(-self.step, self.step);
            }
            values.extend(&x);
        }
        if self.mode == "nan" {
            for v in values[prefix.len() * n..].iter_mut().step_by(3) {
                *v = f64::NAN;
            }
        }
        Ok(NativeChunk { dim: n, values })
    }
}

fn limits() -> Limits {
    Limits {
        dims: (0..3)
            .map(|j| DimLimit { name: format!("j{j}"), lower: -1.0, upper: 1.0, velocity: 2.0, acceleration: 40.0 })
            .collect(),
        workspace: vec![],
    }
}

fn run(fast: Reacher, slow_delay: Duration, secs: f64) -> (SimRobot, zima_runtime::executor::ExecutorReport) {
    let cfg = ExecutorConfig { control_hz: 50.0, slow_hz: 10.0, ..Default::default() };
    let safety = SafetyProjector::from_limits(
        &limits(),
        &SafetyConfig { dt: 1.0 / cfg.control_hz, workspace: false, ..Default::default() },
    )
    .expect("safety");
    let robot = SimRobot { q: vec![0.0; 3], sent: vec![] };
    let exec = Executor::start(robot, Some(Arc::new(SlowSleeper { delay: slow_delay })), Arc::new(fast), safety, cfg)
        .expect("start");
    std::thread::sleep(Duration::from_secs_f64(secs));
    exec.stop().expect("stop")
}

#[test]
fn control_keeps_rate_with_a_slow_slow_branch_and_committed_actions_never_change() {
    let fast =
        Reacher { goal: 0.8, step: 0.02, delay: Duration::from_millis(4), calls: AtomicUsize::new(0), mode: "ok" };
    let (robot, report) = run(fast, Duration::from_millis(400), 2.0);
    // Control continued at rate while each Slow rollout took 400 ms (8× the control period).
    assert!(report.control_hz() > 40.0, "control at {} Hz", report.control_hz());
    assert!(report.guidance_hz() > 0.5 && report.guidance_hz() < 3.0, "guidance {} Hz", report.guidance_hz());
    // Guidance age is reported and reflects the slow branch (≥ its latency once it exists).
    let ages: Vec<f64> = report.ticks.iter().filter_map(|t| t.guidance_age_ms).collect();
    assert!(!ages.is_empty(), "guidance age reported");
    assert!(
        ages.iter().cloned().fold(0.0, f64::max) >= 400.0,
        "max guidance age {:?}",
        ages.iter().cloned().fold(0.0, f64::max)
    );
    // Every committed action was executed exactly as committed.
    let executed: HashMap<u64, Vec<f64>> = report.ticks.iter().map(|t| (t.tick, t.command.clone())).collect();
    assert!(report.committed.len() > 20, "committed {}", report.committed.len());
    for (tick, action) in &report.committed {
        if let Some(done) = executed.get(tick) {
            assert_eq!(done, action, "committed action at tick {tick} changed");
        }
    }
    // It reached the goal, within limits, and never sent NaN.
    assert!(robot.q.iter().all(|v| (v - 0.8).abs() < 1e-6), "final {:?}", robot.q);
    for w in robot.sent.windows(2) {
        for (a, b) in w[0].iter().zip(&w[1]) {
            assert!((b - a).abs() <= 2.0 / 50.0 * (1.0 + 1e-6) + 1e-9, "velocity limit");
        }
    }
    assert!(report.chunks.iter().any(|c| c.guidance_sequence.is_some()), "fast used guidance");
    assert!(report.fast_latency_percentile(0.5) >= 4.0);
}

#[test]
fn failing_or_nan_fast_holds_safe_commands() {
    let fast =
        Reacher { goal: 0.5, step: 0.01, delay: Duration::from_millis(2), calls: AtomicUsize::new(0), mode: "fail" };
    let (robot, report) = run(fast, Duration::from_millis(50), 0.8);
    assert!(report.chunks.iter().any(|c| c.error.as_deref() == Some("policy: model exploded")));
    assert!(robot.sent.iter().flatten().all(|v| v.is_finite()));
    assert!(robot.q[0] > 0.05, "still made progress: {:?}", robot.q);

    let fast =
        Reacher { goal: 0.5, step: 0.01, delay: Duration::from_millis(2), calls: AtomicUsize::new(0), mode: "nan" };
    let (robot, report) = run(fast, Duration::from_millis(50), 0.8);
    assert!(robot.sent.iter().flatten().all(|v| v.is_finite() && v.abs() <= 1.0), "NaN never reaches the robot");
    assert!(report.ticks.len() > 30);
}

/// The executor's projection keeps the end effector inside the embodiment's workspace box
/// (linearised through the Jacobian, checked by FK): a Franka whose mapping gives a ±4 cm box
/// around the start pose, driven by a Fast branch that swings every joint far away.
#[test]
fn commands_keep_the_eef_inside_the_workspace_box() {
    use zima_core::embodiment::Embodiment;
    let r = 0.04;
    // the built-in's own box replaced by a small one around the start
    let (emb, q0, p0) = boxed::boxed_panda(r);
    let kin = emb.kinematics().expect("kinematics");
    let chain = kin.chains()[0].clone();
    let cfg = ExecutorConfig { control_hz: 30.0, slow_hz: 1.0, ..Default::default() };
    let safety =
        SafetyProjector::for_embodiment(&emb, &SafetyConfig { dt: 1.0 / 15.0, ..Default::default() }).expect("safety");
    let robot = SimRobot { q: q0.clone(), sent: vec![] };
    let fast =
        Reacher { goal: 1.2, step: 0.05, delay: Duration::from_millis(1), calls: AtomicUsize::new(0), mode: "ok" };
    let exec = Executor::start(robot, None, Arc::new(fast), safety, cfg).expect("start");
    std::thread::sleep(Duration::from_millis(2500));
    let (robot, report) = exec.stop().expect("stop");
    assert!(report.chunks.len() > 10, "{} chunks", report.chunks.len());
    let mut moved = 0.0f64;
    for c in &robot.sent {
        let p = kin.fk(&chain, c).expect("fk").p;
        for (a, (v, c0)) in [(p.x, p0[0]), (p.y, p0[1]), (p.z, p0[2])].into_iter().enumerate() {
            assert!((v - c0).abs() <= r + 2e-3, "axis {a}: EEF at {v:.4}, box centre {c0:.4} ± {r}");
            moved = moved.max((v - c0).abs());
        }
    }
    // It did push against the box (the projection was binding, not idle).
    assert!(moved > 0.5 * r, "the EEF moved only {moved:.4} m");
}

/// A robot whose state is a clock: `0.01 ×` the commands it has received.
struct Clock {
    sent: Vec<Vec<f64>>,
}

impl Robot for Clock {
    fn observe(&mut self) -> Result<RobotObservation, RuntimeError> {
        Ok(RobotObservation {
            views: vec![],
            state: vec![self.sent.len() as f64 * 0.01, 0.0, 0.0],
            velocity: None,
            instruction: String::new(),
            stamp: Timestamp(0),
        })
    }
    fn command(&mut self, c: &[f64]) -> Result<(), RuntimeError> {
        self.sent.push(c.to_vec());
        Ok(())
    }
}

/// Plans step `i` of a chunk for "the observation's clock + i ticks".
struct TickPlanner;

impl FastBranch for TickPlanner {
    fn horizon(&self) -> usize {
        8
    }
    fn chunk(
        &self,
        obs: &RobotObservation,
        _g: Option<&Guidance>,
        prefix: &[Vec<f64>],
        _seed: u64,
    ) -> Result<NativeChunk, RuntimeError> {
        let mut values: Vec<f64> = prefix.iter().flatten().copied().collect();
        for i in prefix.len()..self.horizon() {
            values.extend([obs.state[0] + i as f64 * 0.01, 0.0, 0.0]);
        }
        Ok(NativeChunk { dim: 3, values })
    }
}

#[test]
fn chunk_steps_run_at_the_ticks_they_were_planned_for() {
    // Step i of a chunk made from the observation read at tick t is tick t + i's command (as in
    // training, where step 0 is the command sent at the anchoring state). Aligning step 0 with
    // the next tick instead would make every command one tick late here.
    let cfg = ExecutorConfig { control_hz: 50.0, slow_hz: 1.0, ..Default::default() };
    // (limits loose enough that a held tick's catch-up is never projected)
    let loose = Limits {
        dims: (0..3)
            .map(|j| DimLimit { name: format!("j{j}"), lower: -10.0, upper: 10.0, velocity: 20.0, acceleration: 1e4 })
            .collect(),
        workspace: vec![],
    };
    let safety = SafetyProjector::from_limits(
        &loose,
        &SafetyConfig { dt: 1.0 / cfg.control_hz, workspace: false, ..Default::default() },
    )
    .expect("safety");
    let exec = Executor::start(Clock { sent: vec![] }, None, Arc::new(TickPlanner), safety, cfg).expect("start");
    std::thread::sleep(Duration::from_millis(800));
    let (robot, report) = exec.stop().expect("stop");
    let planned: Vec<_> = report.ticks.iter().filter(|t| !t.held && t.tick > 3).collect();
    assert!(planned.len() > 20, "{} planned ticks", planned.len());
    for t in planned {
        assert!(
            (t.command[0] - t.tick as f64 * 0.01).abs() < 1e-9,
            "tick {} ran the command planned for {:.2}",
            t.tick,
            t.command[0] / 0.01
        );
    }
    // the committed prefix starts with the command already sent at the observation's tick
    let sent: HashMap<u64, Vec<f64>> = robot.sent.iter().enumerate().map(|(k, c)| (k as u64, c.clone())).collect();
    for (tick, action) in &report.committed {
        if let Some(done) = sent.get(tick) {
            assert_eq!(done, action, "committed action at tick {tick} changed");
        }
    }
}

#[test]
fn chunks_start_every_replan_ticks_and_still_run_on_time() {
    // An execution horizon of 5 ticks: chunk starts are at least 5 apart, never more than the
    // horizon minus the prefix (8 − 2), and every planned tick still runs its own command.
    let cfg = ExecutorConfig { control_hz: 50.0, slow_hz: 1.0, replan_ticks: 5, ..Default::default() };
    let loose = Limits {
        dims: (0..3)
            .map(|j| DimLimit { name: format!("j{j}"), lower: -10.0, upper: 10.0, velocity: 20.0, acceleration: 1e4 })
            .collect(),
        workspace: vec![],
    };
    let safety = SafetyProjector::from_limits(
        &loose,
        &SafetyConfig { dt: 1.0 / cfg.control_hz, workspace: false, ..Default::default() },
    )
    .expect("safety");
    let exec =
        Executor::start(Clock { sent: vec![] }, None, Arc::new(TickPlanner), safety, cfg.clone()).expect("start");
    std::thread::sleep(Duration::from_millis(800));
    let (_robot, report) = exec.stop().expect("stop");
    let starts: Vec<u64> = report.chunks.iter().map(|c| c.start_tick).collect();
    assert!(starts.len() > 4, "{starts:?}");
    for w in starts.windows(2) {
        assert!(w[1] - w[0] >= 5, "chunks started at {starts:?}");
    }
    let planned: Vec<_> = report.ticks.iter().filter(|t| !t.held && t.tick > 3).collect();
    assert!(planned.len() > 20, "{} planned ticks", planned.len());
    for t in planned {
        assert!(
            (t.command[0] - t.tick as f64 * 0.01).abs() < 1e-9,
            "tick {} ran the command planned for {:.2}",
            t.tick,
            t.command[0] / 0.01
        );
    }
    // an execution horizon longer than a chunk is capped: chunks still follow each other
    let cfg = ExecutorConfig { replan_ticks: 100, ..cfg };
    let safety = SafetyProjector::from_limits(
        &loose,
        &SafetyConfig { dt: 1.0 / cfg.control_hz, workspace: false, ..Default::default() },
    )
    .expect("safety");
    let exec = Executor::start(Clock { sent: vec![] }, None, Arc::new(TickPlanner), safety, cfg).expect("start");
    std::thread::sleep(Duration::from_millis(600));
    let (_robot, report) = exec.stop().expect("stop");
    let starts: Vec<u64> = report.chunks.iter().map(|c| c.start_tick).collect();
    assert!(starts.len() > 3 && starts.windows(2).all(|w| w[1] - w[0] <= 6 + 1), "chunks started at {starts:?}");
}

/// Counts the chunks asked for without guidance, and which guidances were prepared where.
#[derive(Default)]
struct GuidanceSpy {
    without: AtomicUsize,
    with: AtomicUsize,
    /// `(sequence, thread)` of each `prepare_guidance`.
    prepared: std::sync::Mutex<Vec<(u64, std::thread::ThreadId)>>,
    /// Chunks whose guidance had not been prepared, and the threads chunks ran on.
    unprepared: AtomicUsize,
    chunk_threads: std::sync::Mutex<Vec<std::thread::ThreadId>>,
}

impl FastBranch for GuidanceSpy {
    fn horizon(&self) -> usize {
        8
    }
    fn prepare_guidance(&self, g: &Guidance) -> Result<(), RuntimeError> {
        self.prepared
            .lock()
            .map_err(|e| RuntimeError::Policy(e.to_string()))?
            .push((g.sequence, std::thread::current().id()));
        Ok(())
    }
    fn chunk(
        &self,
        obs: &RobotObservation,
        g: Option<&Guidance>,
        prefix: &[Vec<f64>],
        _seed: u64,
    ) -> Result<NativeChunk, RuntimeError> {
        let counter = if g.is_some() { &self.with } else { &self.without };
        counter.fetch_add(1, Ordering::Relaxed);
        if let Some(g) = g {
            if !self
                .prepared
                .lock()
                .map_err(|e| RuntimeError::Policy(e.to_string()))?
                .iter()
                .any(|(s, _)| *s == g.sequence)
            {
                self.unprepared.fetch_add(1, Ordering::Relaxed);
            }
        }
        self.chunk_threads.lock().map_err(|e| RuntimeError::Policy(e.to_string()))?.push(std::thread::current().id());
        let mut values: Vec<f64> = prefix.iter().flatten().copied().collect();
        for _ in prefix.len()..self.horizon() {
            values.extend(obs.state.iter().map(|v| v + 0.01));
        }
        Ok(NativeChunk { dim: obs.state.len(), values })
    }
}

/// Runs a [`GuidanceSpy`] for `secs` at 50 Hz from q = 0.1, the Slow rollout taking `slow_delay`.
fn run_spy(
    slow_delay: Duration,
    secs: Duration,
) -> (Arc<GuidanceSpy>, SimRobot, zima_runtime::executor::ExecutorReport) {
    let cfg = ExecutorConfig { control_hz: 50.0, slow_hz: 10.0, ..Default::default() };
    let safety = SafetyProjector::from_limits(
        &limits(),
        &SafetyConfig { dt: 1.0 / cfg.control_hz, workspace: false, ..Default::default() },
    )
    .expect("safety");
    let robot = SimRobot { q: vec![0.1; 3], sent: vec![] };
    let spy = Arc::new(GuidanceSpy::default());
    let exec = Executor::start(robot, Some(Arc::new(SlowSleeper { delay: slow_delay })), spy.clone(), safety, cfg)
        .expect("start");
    std::thread::sleep(secs);
    let (robot, report) = exec.stop().expect("stop");
    (spy, robot, report)
}

#[test]
fn fast_waits_for_the_first_guidance_while_the_robot_holds() {
    // The first rollout takes 300 ms: until it lands, no chunk is made (a Fast head without
    // guidance is outside what it was trained on) and the robot holds its start.
    let (spy, robot, report) = run_spy(Duration::from_millis(300), Duration::from_millis(900));
    assert_eq!(spy.without.load(Ordering::Relaxed), 0, "chunks made without guidance");
    assert!(spy.with.load(Ordering::Relaxed) > 5, "{} chunks with guidance", spy.with.load(Ordering::Relaxed));
    // the first ticks (well inside the first rollout's 300 ms) held the start exactly
    for t in report.ticks.iter().take(8) {
        assert!(
            t.command.iter().all(|v| (v - 0.1).abs() < 1e-12),
            "tick {} sent {:?} before any guidance",
            t.tick,
            t.command
        );
    }
    assert!(robot.q[0] > 0.1, "moved once guidance came: {:?}", robot.q);
    // those holds are counted as startup holds, apart from any miss while running
    let (startup, all) = (report.startup_holds(), report.deadline_misses());
    assert!(startup >= 8 && startup <= all, "startup holds {startup}, all holds {all}");
    assert!(!report.ticks[startup].held, "the tick after the startup holds ran a command");
}

#[test]
fn each_guidance_is_prepared_on_the_slow_thread_before_fast_reads_it() {
    // Fast derives per-guidance state (its adapted K/V); the Slow thread does that work before
    // it publishes a guidance, so the first chunk with it costs no more than the others.
    let (spy, _robot, report) = run_spy(Duration::from_millis(30), Duration::from_millis(700));
    let prepared = spy.prepared.lock().expect("lock").clone();
    assert!(prepared.len() >= 3, "{} guidances prepared", prepared.len());
    assert_eq!(prepared.len(), report.slow_latency_ms.len(), "one preparation per rollout");
    assert!(report.slow_errors.is_empty(), "{:?}", report.slow_errors);
    assert!(spy.with.load(Ordering::Relaxed) > 5);
    assert_eq!(spy.unprepared.load(Ordering::Relaxed), 0, "a chunk read a guidance before its preparation");
    let chunk_threads = spy.chunk_threads.lock().expect("lock").clone();
    for (seq, thread) in &prepared {
        assert!(!chunk_threads.contains(thread), "guidance {seq} was prepared on the Fast thread");
    }
}

/// A Slow branch that fails (`broken`), or answers once and then stalls until `release`.
struct StallingSlow {
    broken: bool,
    calls: AtomicUsize,
    release: Arc<std::sync::atomic::AtomicBool>,
}

impl SlowBranch for StallingSlow {
    fn rollout(&self, obs: &RobotObservation, seed: u64) -> Result<Guidance, RuntimeError> {
        if self.broken {
            std::thread::sleep(Duration::from_millis(20));
            return Err(RuntimeError::Policy("world model weights missing".into()));
        }
        if self.calls.fetch_add(1, Ordering::SeqCst) > 0 {
            while !self.release.load(Ordering::SeqCst) {
                std::thread::sleep(Duration::from_millis(5));
            }
        }
        SlowSleeper { delay: Duration::ZERO }.rollout(obs, seed)
    }
}

/// A robot whose readings can go missing (`observe` fails) or stale (`state_age`) on demand.
struct FlakyRobot {
    inner: SimRobot,
    fail: Arc<std::sync::atomic::AtomicBool>,
    stale: Arc<std::sync::atomic::AtomicBool>,
}

impl Robot for FlakyRobot {
    fn observe(&mut self) -> Result<RobotObservation, RuntimeError> {
        if self.fail.load(Ordering::SeqCst) {
            return Err(RuntimeError::Robot("joint state read timed out".into()));
        }
        self.inner.observe()
    }
    fn command(&mut self, c: &[f64]) -> Result<(), RuntimeError> {
        self.inner.command(c)
    }
    fn state_age(&self) -> Option<Duration> {
        Some(if self.stale.load(Ordering::SeqCst) { Duration::from_secs(1) } else { Duration::ZERO })
    }
}

fn watched(watchdog: zima_runtime::executor::WatchdogConfig) -> (ExecutorConfig, SafetyProjector) {
    let cfg = ExecutorConfig { control_hz: 50.0, slow_hz: 20.0, watchdog, ..Default::default() };
    let safety = SafetyProjector::from_limits(
        &limits(),
        &SafetyConfig { dt: 1.0 / cfg.control_hz, workspace: false, ..Default::default() },
    )
    .expect("safety");
    (cfg, safety)
}

fn reacher() -> Arc<Reacher> {
    Arc::new(Reacher {
        goal: 0.9,
        step: 0.005,
        delay: Duration::from_millis(1),
        calls: AtomicUsize::new(0),
        mode: "ok",
    })
}

/// The ticks from `from` on, as (held, command).
fn ticks_from(report: &zima_runtime::executor::ExecutorReport, from: u64) -> Vec<(bool, Vec<f64>)> {
    report.ticks.iter().filter(|t| t.tick >= from).map(|t| (t.held, t.command.clone())).collect()
}

#[test]
fn no_first_guidance_within_the_limit_is_a_fault_while_the_robot_holds_its_start() {
    use zima_runtime::executor::{WatchdogConfig, WatchdogKind};
    let (cfg, safety) = watched(WatchdogConfig { first_guidance_s: 0.3, ..Default::default() });
    let slow = StallingSlow { broken: true, calls: AtomicUsize::new(0), release: Default::default() };
    let robot = SimRobot { q: vec![0.1, 0.2, 0.3], sent: vec![] };
    let exec = Executor::start(robot, Some(Arc::new(slow)), reacher(), safety, cfg).expect("start");
    std::thread::sleep(Duration::from_millis(150));
    assert_eq!(exec.fault(), None, "no fault before the limit");
    let t0 = std::time::Instant::now();
    let fault = loop {
        if let Some(f) = exec.fault() {
            break f;
        }
        assert!(t0.elapsed() < Duration::from_secs(3), "no fault after the limit");
        std::thread::sleep(Duration::from_millis(10));
    };
    assert!(fault.contains("no guidance from the Slow branch within 0.3 s"), "{fault}");
    assert!(fault.contains("world model weights missing"), "the Slow error is named: {fault}");
    let (robot, report) = exec.stop().expect("stop");
    assert!(robot.sent.iter().all(|c| c == &vec![0.1, 0.2, 0.3]), "the robot held its start");
    assert_eq!(report.watchdog.iter().filter(|e| e.kind == WatchdogKind::NoFirstGuidance).count(), 1);
}

#[test]
fn a_stalled_slow_thread_makes_the_robot_hold_past_the_guidance_age_limit_then_resume() {
    use zima_runtime::executor::{WatchdogConfig, WatchdogKind};
    let (cfg, safety) = watched(WatchdogConfig { max_guidance_age_s: 0.3, ..Default::default() });
    let release = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let slow = StallingSlow { broken: false, calls: AtomicUsize::new(0), release: release.clone() };
    let robot = SimRobot { q: vec![0.0; 3], sent: vec![] };
    let exec = Executor::start(robot, Some(Arc::new(slow)), reacher(), safety, cfg).expect("start");
    std::thread::sleep(Duration::from_millis(900));
    release.store(true, Ordering::SeqCst);
    std::thread::sleep(Duration::from_millis(400));
    let (_robot, report) = exec.stop().expect("stop");
    let stale = report.watchdog.iter().find(|e| e.kind == WatchdogKind::GuidanceStale).expect("stale event");
    let fresh = report.watchdog.iter().find(|e| e.kind == WatchdogKind::GuidanceFresh).expect("fresh event");
    assert!(stale.at_ms > 250.0 && stale.at_ms < 600.0, "{stale:?}");
    assert!(fresh.tick > stale.tick + 10, "{stale:?} {fresh:?}");
    // Moving before the stall, held (one command, repeated) from the event to the recovery,
    // moving again after it.
    let before = ticks_from(&report, 0);
    assert!(before.iter().take_while(|(_, c)| c[0] < 0.01).count() < before.len(), "never moved");
    let window: Vec<_> =
        ticks_from(&report, stale.tick + 1).into_iter().take((fresh.tick - stale.tick - 1) as usize).collect();
    assert!(window.iter().all(|(held, c)| *held && c == &window[0].1), "not held while stale: {window:?}");
    let after = ticks_from(&report, fresh.tick + 5);
    assert!(after.iter().any(|(held, _)| !held), "never resumed");
    assert!(after.last().map(|(_, c)| c[0]) > Some(window[0].1[0]), "no progress after resuming");
}

#[test]
fn missing_or_stale_robot_states_hold_the_robot_until_fresh_ones_arrive() {
    use zima_runtime::executor::{WatchdogConfig, WatchdogKind};
    for mode in ["fail", "stale"] {
        let (cfg, safety) = watched(WatchdogConfig { max_state_age_ticks: 3, ..Default::default() });
        let (fail, stale) =
            (Arc::new(std::sync::atomic::AtomicBool::new(false)), Arc::new(std::sync::atomic::AtomicBool::new(false)));
        let robot =
            FlakyRobot { inner: SimRobot { q: vec![0.0; 3], sent: vec![] }, fail: fail.clone(), stale: stale.clone() };
        let exec = Executor::start(robot, None, reacher(), safety, cfg).expect("start");
        std::thread::sleep(Duration::from_millis(300));
        let flag: &std::sync::atomic::AtomicBool = if mode == "fail" { &fail } else { &stale };
        flag.store(true, Ordering::SeqCst);
        std::thread::sleep(Duration::from_millis(400));
        flag.store(false, Ordering::SeqCst);
        std::thread::sleep(Duration::from_millis(300));
        let (robot, report) = exec.stop().expect("stop");
        let kinds: Vec<WatchdogKind> = report.watchdog.iter().map(|e| e.kind).collect();
        assert_eq!(kinds, vec![WatchdogKind::StateStale, WatchdogKind::StateFresh], "{mode}: {:?}", report.watchdog);
        let (hold, resume) = (report.watchdog[0].tick, report.watchdog[1].tick);
        assert!(resume > hold + 10, "{mode}: {:?}", report.watchdog);
        let window: Vec<_> = ticks_from(&report, hold).into_iter().take((resume - hold) as usize).collect();
        assert!(window.iter().all(|(held, c)| *held && c == &window[0].1), "{mode}: moved without a state: {window:?}");
        assert!(robot.inner.q[0] > window[0].1[0], "{mode}: no progress after the states came back");
    }
}
