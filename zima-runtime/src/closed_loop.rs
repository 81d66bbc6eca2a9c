//! Closed-loop episodes: a policy drives the built-in tabletop simulator through the
//! asynchronous executor (Slow thread, Fast thread, control clock) with the safety projection
//! on, exactly as it would drive a robot. Used by `zima run`, `zima eval` and the control-loop
//! benchmark.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use serde::Serialize;
use zima_core::embodiment::Embodiment;
use zima_sim_tabletop::{tasks::TaskSpec, SimConfig, TabletopSim};

use crate::executor::{percentile, Executor, ExecutorConfig, FastBranch, SlowBranch};
use crate::recorder::{RecordSink, Recorder};
use crate::safety::{Outcome, SafetyConfig, SafetyProjector};
use crate::sim::{SharedSim, SimRobot};

/// How an episode runs.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeSettings {
    /// Executor rates and prefix.
    pub executor: ExecutorConfig,
    /// Stop after this much wall time even if the task is not done (s).
    pub wall_limit_s: f64,
    /// Stop after this many simulator steps (default: the task's own limit).
    pub max_steps: Option<usize>,
    /// Record the episode to this MCAP file.
    pub record: Option<PathBuf>,
    /// Simulator settings (render size etc.).
    pub sim: SimConfig,
}

impl Default for EpisodeSettings {
    fn default() -> Self {
        Self {
            executor: ExecutorConfig::default(),
            wall_limit_s: 120.0,
            max_steps: None,
            record: None,
            sim: SimConfig::default(),
        }
    }
}

/// What one episode measured.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeResult {
    /// Task name.
    pub task: String,
    /// Seed of the scene.
    pub seed: u64,
    /// Whether the task's success check held at the end.
    pub success: bool,
    /// Simulator steps executed.
    pub steps: usize,
    /// Achieved control rate (Hz).
    pub control_hz: f64,
    /// Fast latency p50 / p99 (ms).
    pub fast_p50_ms: f64,
    /// Fast latency p99 (ms).
    pub fast_p99_ms: f64,
    /// Guidance refreshes per second.
    pub guidance_hz: f64,
    /// Ticks that held the last command (missed deadlines).
    pub held_ticks: usize,
    /// Chunks the safety projection had to replace by its fallback.
    pub fallbacks: usize,
    /// Safety projection p99 (ms).
    pub qp_p99_ms: f64,
    /// Model errors (Fast) and Slow errors seen.
    pub errors: usize,
}

/// Runs `task` (scene `seed`) with `slow`/`fast` through the executor.
pub fn run_episode(
    embodiment: &dyn Embodiment,
    slow: Option<Arc<dyn SlowBranch>>,
    fast: Arc<dyn FastBranch>,
    task: &TaskSpec,
    seed: u64,
    settings: &EpisodeSettings,
) -> anyhow::Result<EpisodeResult> {
    let mut sim = TabletopSim::new(settings.sim).context("simulator")?;
    sim.reset(task, seed);
    let shared: SharedSim = Arc::new(Mutex::new(sim));
    let rate = embodiment.control_rate_hz();
    let safety = SafetyProjector::for_embodiment(
        embodiment,
        &SafetyConfig {
            dt: 1.0 / rate,
            ..Default::default()
        },
    )?;
    let recorder = match &settings.record {
        Some(p) => Some(Recorder::start(
            p.as_path(),
            &format!("{}-{seed}", task.name),
            embodiment.name(),
            embodiment.state_names(),
            1.0 / rate,
        )?),
        None => None,
    };
    let sink = recorder.as_ref().map(|r| r.sink()).unwrap_or_else(RecordSink::none);
    let max_steps = settings.max_steps.unwrap_or(task.max_steps);
    let exec = Executor::start_recording(
        SimRobot::new(shared.clone()),
        slow,
        fast,
        safety,
        settings.executor.clone(),
        sink,
    )
    .map_err(|e| anyhow::anyhow!(e))?;
    let t0 = Instant::now();
    let mut success = false;
    while t0.elapsed().as_secs_f64() < settings.wall_limit_s {
        std::thread::sleep(Duration::from_millis(20));
        let s = shared.lock().map_err(|_| anyhow::anyhow!("simulator lock poisoned"))?;
        if s.success() {
            success = true;
            break;
        }
        if s.steps() >= max_steps {
            break;
        }
    }
    let (_robot, report) = exec.stop().map_err(|e| anyhow::anyhow!(e))?;
    if let Some(r) = recorder {
        r.finish()?;
    }
    let steps = shared.lock().map(|s| s.steps()).unwrap_or(0);
    let mut qp: Vec<f64> = report.chunks.iter().map(|c| c.projection_ms).collect();
    Ok(EpisodeResult {
        task: task.name.clone(),
        seed,
        success,
        steps,
        control_hz: report.control_hz(),
        fast_p50_ms: report.fast_latency_percentile(0.5),
        fast_p99_ms: report.fast_latency_percentile(0.99),
        guidance_hz: report.guidance_hz(),
        held_ticks: report.deadline_misses(),
        fallbacks: report
            .chunks
            .iter()
            .filter(|c| matches!(c.outcome, Outcome::Fallback { .. }))
            .count(),
        qp_p99_ms: percentile(&mut qp, 0.99),
        errors: report.chunks.iter().filter(|c| c.error.is_some()).count() + report.slow_errors.len(),
    })
}
