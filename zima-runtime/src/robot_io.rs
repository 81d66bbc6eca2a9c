//! The `robot` role: the robot I/O that `zima run` drives a policy on.
//!
//! A [`RobotIo`] is registered like any component (an extension role of the
//! [`Registry`](zima_core::plugin::Registry), see [`ComponentKind`](zima_core::plugin::ComponentKind)) and chosen by name:
//! `zima run --robot <name>`, or the config's `[robot] component = "<name>"` (whose other keys
//! are the factory's parameters). It receives a [`RobotSession`] — the pipeline's embodiment,
//! its Slow and Fast branches, the executor settings and the run's limits — and runs the
//! session: it connects to (or spawns) the robot, drives it through an
//! [`Executor`](crate::executor::Executor) (control clock, safety projection, recording), stops
//! it safely and reports the run as JSON.
//!
//! Built in ([`RobotIoPlugin`], one of [`crate::core_plugins`]):
//! * `sim` — one episode of the built-in tabletop simulator (`RobotSession::task`, scene
//!   `seed`), reporting its success and goal distance.
//! * `ros2` — a ROS 2 robot through the config's `[ros2]` section (topics, QoS, domain; see
//!   [`crate::ros2`]): waits for the first `JointState`, controls until `seconds` pass or
//!   Ctrl-C (or SIGTERM), stops cleanly (the robot holds the last safe command) and finishes the recording
//!   atomically. Needs the `ros2` feature; without it the run is refused with that reason.
//!
//! A robot crate adds its own (a vendor SDK, another simulator) by registering a factory in its
//! plugin: `registry.register::<dyn RobotIo>("my-arm", |params, _| Ok(Box::new(MyArmIo::new(params)?)))`.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use serde_json::json;
use zima_core::config::PipelineConfig;
use zima_core::embodiment::Embodiment;
use zima_core::plugin::{Plugin, Registry, RegistryError};

use crate::closed_loop::{run_episode, EpisodeSettings};
use crate::error::RuntimeError;
use crate::executor::{ExecutorConfig, ExecutorReport, FastBranch, SlowBranch};

/// Robot I/O that runs a policy session (see the module docs).
pub trait RobotIo: Send + Sync {
    /// Runs `session` to its end; returns the run's JSON summary.
    fn run(&self, session: RobotSession<'_>) -> Result<serde_json::Value, RuntimeError>;
}

zima_core::extension_role!(dyn RobotIo, "robot");

/// What a [`RobotIo`] runs: the policy's parts and the run's settings.
pub struct RobotSession<'a> {
    /// The pipeline config (for sections of the robot's own, such as `[ros2]`).
    pub config: &'a PipelineConfig,
    /// The pipeline's robot.
    pub embodiment: &'a dyn Embodiment,
    /// The Slow branch (`None`: the Fast branch acts without guidance).
    pub slow: Option<Arc<dyn SlowBranch>>,
    /// The Fast branch.
    pub fast: Arc<dyn FastBranch>,
    /// Executor rates, committed prefix, replanning.
    pub executor: ExecutorConfig,
    /// A simulator's task (`None`: its default).
    pub task: Option<String>,
    /// A simulator's scene seed.
    pub seed: u64,
    /// Wall-time limit (s).
    pub seconds: f64,
    /// How long to wait for the robot's first state (s).
    pub wait_s: f64,
    /// Record the session to this MCAP file.
    pub record: Option<PathBuf>,
}

/// The built-in robot I/O: `sim` and `ros2`.
pub struct RobotIoPlugin;

impl Plugin for RobotIoPlugin {
    fn name(&self) -> &str {
        "zima-robot-io"
    }
    fn build(&self, registry: &mut Registry) -> Result<(), RegistryError> {
        registry.register::<dyn RobotIo>("sim", |_, _| Ok(Box::new(SimIo)))?;
        registry.register::<dyn RobotIo>("ros2", |_, _| Ok(Box::new(Ros2Io)))
    }
}

/// The executor's report as the JSON summary `zima run` prints.
pub fn report_json(report: &ExecutorReport) -> serde_json::Value {
    json!({
        "ticks": report.ticks.len(),
        "control_hz": report.control_hz(),
        "fast_p50_ms": report.fast_latency_percentile(0.5),
        "fast_p99_ms": report.fast_latency_percentile(0.99),
        "guidance_hz": report.guidance_hz(),
        "held_ticks": report.deadline_misses(),
        "startup_held_ticks": report.startup_holds(),
        "chunks": report.chunks.len(),
        "model_errors": report.chunks.iter().filter(|c| c.error.is_some()).count() + report.slow_errors.len(),
        "io_errors": report.io_errors.len(),
        "first_io_error": report.io_errors.first(),
        "watchdog": &report.watchdog,
    })
}

/// One episode of the built-in tabletop simulator.
pub struct SimIo;

impl RobotIo for SimIo {
    fn run(&self, s: RobotSession<'_>) -> Result<serde_json::Value, RuntimeError> {
        let task = match &s.task {
            Some(t) => zima_sim_tabletop::tasks::by_name(t)?,
            None => zima_sim_tabletop::tasks::seen()
                .into_iter()
                .next()
                .ok_or_else(|| RuntimeError::robot("the simulator has no tasks"))?,
        };
        let settings =
            EpisodeSettings { executor: s.executor, wall_limit_s: s.seconds, record: s.record, ..Default::default() };
        let result = run_episode(s.embodiment, s.slow, s.fast, &task, s.seed, &settings)?;
        serde_json::to_value(&result).map_err(RuntimeError::policy)
    }
}

/// Set by Ctrl-C or SIGTERM: a ROS 2 session stops at its next check.
static INTERRUPTED: AtomicBool = AtomicBool::new(false);

/// A ROS 2 robot through the config's `[ros2]` section.
pub struct Ros2Io;

#[cfg(feature = "ros2")]
impl RobotIo for Ros2Io {
    fn run(&self, s: RobotSession<'_>) -> Result<serde_json::Value, RuntimeError> {
        use crate::closed_loop::projector_for;
        use crate::executor::Executor;
        use crate::recorder::{RecordSink, Recorder};
        use crate::ros2::{Ros2Config, Ros2Robot};
        use std::time::{Duration, Instant};

        let emb = s.embodiment;
        let ros: Ros2Config = match s.config.section("ros2") {
            Some(sec) => sec.parse().map_err(RuntimeError::policy)?,
            None => Ros2Config::default(),
        };
        let names = emb.state_names();
        let targets = emb.joint_targets().ok_or_else(|| {
            RuntimeError::robot(format!(
                "embodiment '{}' has action dims that are no joint positions (EEF poses, velocities or base \
                 channels): a ROS 2 JointTrajectory cannot carry them",
                emb.name()
            ))
        })?;
        let mut robot = Ros2Robot::new(&ros, names.clone(), targets).map_err(|e| RuntimeError::robot(e.to_string()))?;
        let t0 = Instant::now();
        while !robot.has_state() {
            if t0.elapsed().as_secs_f64() > s.wait_s {
                return Err(RuntimeError::robot(format!(
                    "no sensor_msgs/JointState on '{}' (domain {}) within {} s",
                    ros.joint_states, ros.domain_id, s.wait_s
                )));
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = ctrlc::set_handler(|| INTERRUPTED.store(true, Ordering::SeqCst));
        let safety = projector_for(emb)?;
        let recorder = match &s.record {
            Some(p) => Some(Recorder::start(p, "ros2-run", emb.name(), names, 1.0 / emb.control_rate_hz())?),
            None => None,
        };
        let sink = recorder.as_ref().map(|r| r.sink()).unwrap_or_else(RecordSink::none);
        let exec = Executor::start_recording(robot, s.slow, s.fast, safety, s.executor, sink)?;
        let start = Instant::now();
        let mut fault = None;
        while start.elapsed().as_secs_f64() < s.seconds && !INTERRUPTED.load(Ordering::SeqCst) {
            fault = exec.fault();
            if fault.is_some() {
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let (_robot, report) = exec.stop()?;
        if let Some(f) = fault {
            if let Some(r) = recorder {
                r.finish()?;
            }
            return Err(RuntimeError::Executor(format!("{f}; the robot held its start, the run stopped")));
        }
        let recording = match recorder {
            Some(r) => Some(r.finish()?),
            None => None,
        };
        let mut out = report_json(&report);
        out["robot"] = json!("ros2");
        out["interrupted"] = json!(INTERRUPTED.load(Ordering::SeqCst));
        out["recording"] =
            json!(recording.map(|r| json!({"path": r.path, "written": r.written, "dropped": r.dropped})));
        Ok(out)
    }
}

#[cfg(not(feature = "ros2"))]
impl RobotIo for Ros2Io {
    fn run(&self, _s: RobotSession<'_>) -> Result<serde_json::Value, RuntimeError> {
        let _ = &INTERRUPTED;
        Err(RuntimeError::robot(
            "this zima was built without the `ros2` feature (cargo build -p zima-runtime --features ros2)",
        ))
    }
}
