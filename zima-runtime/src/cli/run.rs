//! `zima run`: a pipeline's policy driving a robot through the asynchronous executor (Slow
//! thread, Fast thread, control clock, safety projection, optional MCAP recording).
//!
//! Two robots: the built-in tabletop simulator (`--robot sim`, one task episode) and a ROS 2
//! robot (`--robot ros2`, the `[ros2]` section of the config: topics, QoS, domain; see
//! [`crate::ros2`]). On ROS 2 the run waits for the first `JointState`, then controls until
//! `--seconds` pass or Ctrl-C, stops cleanly (the robot holds the last safe command) and
//! finishes the recording atomically.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use serde_json::json;
use zima_core::plugin::Registry;

use crate::closed_loop::{projector_for, run_episode, EpisodeSettings};
use crate::executor::{Executor, ExecutorConfig, ExecutorReport, FastBranch, SlowBranch};
use crate::policy::{PipelinePolicy, SlowOnly};

/// Which robot `zima run` drives.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum RobotKind {
    /// The built-in tabletop simulator.
    Sim,
    /// A ROS 2 robot (the config's `[ros2]` section).
    Ros2,
}

/// `zima run` options.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Pipeline config.
    pub config: PathBuf,
    /// Robot.
    pub robot: RobotKind,
    /// Simulator task (default the first seen task).
    pub task: Option<String>,
    /// Simulator scene seed.
    pub seed: u64,
    /// Executor rates, prefix (its seed is the policy's).
    pub control_hz: f64,
    /// Slow refresh rate.
    pub slow_hz: f64,
    /// Committed prefix (ticks).
    pub prefix: usize,
    /// Wall-time limit (s).
    pub seconds: f64,
    /// How long to wait for the first ROS 2 joint state (s).
    pub wait_s: f64,
    /// Record to this MCAP file.
    pub record: Option<PathBuf>,
    /// The Slow-only baseline instead of Slow+Fast.
    pub slow_only: bool,
}

/// Set by Ctrl-C: the ROS 2 loop stops at the next check.
static INTERRUPTED: AtomicBool = AtomicBool::new(false);

fn branches(policy: &Arc<PipelinePolicy>, slow_only: bool) -> (Option<Arc<dyn SlowBranch>>, Arc<dyn FastBranch>) {
    if slow_only {
        (None, Arc::new(SlowOnly(policy.clone())))
    } else {
        (Some(policy.clone()), policy.clone())
    }
}

fn report_json(report: &ExecutorReport) -> serde_json::Value {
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
    })
}

/// Runs the policy of `opts.config` on the chosen robot; returns the JSON summary.
pub fn run(registry: &Registry, opts: &RunOptions) -> anyhow::Result<serde_json::Value> {
    let policy = Arc::new(PipelinePolicy::from_config(registry, &opts.config)?);
    let emb = policy.parts().embodiment.as_deref().context("the config has no embodiment")?;
    let executor = policy.settings().executor(opts.control_hz, opts.slow_hz, opts.prefix);
    let (slow, fast) = branches(&policy, opts.slow_only);
    match opts.robot {
        RobotKind::Sim => {
            let task = match &opts.task {
                Some(t) => zima_sim_tabletop::tasks::by_name(t)?,
                None => zima_sim_tabletop::tasks::seen().into_iter().next().context("no tasks")?,
            };
            let settings = EpisodeSettings {
                executor,
                wall_limit_s: opts.seconds,
                record: opts.record.clone(),
                ..Default::default()
            };
            let result = run_episode(emb, slow, fast, &task, opts.seed, &settings)?;
            Ok(serde_json::to_value(&result)?)
        }
        RobotKind::Ros2 => run_ros2(emb, slow, fast, executor, opts),
    }
}

#[cfg(feature = "ros2")]
fn run_ros2(
    emb: &dyn zima_core::embodiment::Embodiment,
    slow: Option<Arc<dyn SlowBranch>>,
    fast: Arc<dyn FastBranch>,
    executor: ExecutorConfig,
    opts: &RunOptions,
) -> anyhow::Result<serde_json::Value> {
    use crate::recorder::{RecordSink, Recorder};
    use crate::ros2::{Ros2Config, Ros2Robot};

    let cfg = zima_core::config::PipelineConfig::from_file(&opts.config)?;
    let ros: Ros2Config = match cfg.section("ros2") {
        Some(s) => s.parse()?,
        None => Ros2Config::default(),
    };
    let names = emb.state_names();
    let targets = emb.joint_targets().ok_or_else(|| {
        anyhow::anyhow!(
            "embodiment '{}' has action dims that are no joint positions (EEF poses, velocities or base channels): \
             a ROS 2 JointTrajectory cannot carry them",
            emb.name()
        )
    })?;
    let mut robot = Ros2Robot::new(&ros, names.clone(), targets)?;
    let t0 = Instant::now();
    while !robot.has_state() {
        if t0.elapsed().as_secs_f64() > opts.wait_s {
            anyhow::bail!(
                "no sensor_msgs/JointState on '{}' (domain {}) within {} s",
                ros.joint_states,
                ros.domain_id,
                opts.wait_s
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = ctrlc::set_handler(|| INTERRUPTED.store(true, Ordering::SeqCst));
    let safety = projector_for(emb)?;
    let recorder = match &opts.record {
        Some(p) => Some(Recorder::start(p, "ros2-run", emb.name(), names, 1.0 / emb.control_rate_hz())?),
        None => None,
    };
    let sink = recorder.as_ref().map(|r| r.sink()).unwrap_or_else(RecordSink::none);
    let exec = Executor::start_recording(robot, slow, fast, safety, executor, sink)?;
    let start = Instant::now();
    while start.elapsed().as_secs_f64() < opts.seconds && !INTERRUPTED.load(Ordering::SeqCst) {
        std::thread::sleep(Duration::from_millis(20));
    }
    let (_robot, report) = exec.stop()?;
    let recording = match recorder {
        Some(r) => Some(r.finish()?),
        None => None,
    };
    let mut out = report_json(&report);
    out["robot"] = json!("ros2");
    out["interrupted"] = json!(INTERRUPTED.load(Ordering::SeqCst));
    out["recording"] = json!(recording.map(|r| json!({"path": r.path, "written": r.written, "dropped": r.dropped})));
    Ok(out)
}

#[cfg(not(feature = "ros2"))]
fn run_ros2(
    _emb: &dyn zima_core::embodiment::Embodiment,
    _slow: Option<Arc<dyn SlowBranch>>,
    _fast: Arc<dyn FastBranch>,
    _executor: ExecutorConfig,
    _opts: &RunOptions,
) -> anyhow::Result<serde_json::Value> {
    let _ = (report_json as fn(&ExecutorReport) -> serde_json::Value, &INTERRUPTED);
    anyhow::bail!("this zima was built without the `ros2` feature (cargo build -p zima-runtime --features ros2)")
}
