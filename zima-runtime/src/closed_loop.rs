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
    /// The task's goal distance when the episode ended (metres;
    /// [`zima_sim_tabletop::tasks::goal_distance`]): how close a failure came.
    pub goal_distance: f64,
    /// The goal distance at the start (the scene's, before the policy moved).
    pub start_goal_distance: f64,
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
    /// Ticks that held the last command (missed deadlines), startup holds included.
    pub held_ticks: usize,
    /// Of `held_ticks`, those before the first command: the robot holding its start while the
    /// first chunk (and guidance) is computed.
    pub startup_held_ticks: usize,
    /// Chunks the safety projection had to replace by its fallback.
    pub fallbacks: usize,
    /// Safety projection p99 (ms).
    pub qp_p99_ms: f64,
    /// Model errors (Fast) and Slow errors seen.
    pub errors: usize,
}

/// The safety projector every run of `embodiment` uses: its limits and workspace boxes over
/// its control period.
pub fn projector_for(embodiment: &dyn Embodiment) -> Result<SafetyProjector, crate::safety::SafetyError> {
    SafetyProjector::for_embodiment(embodiment, &SafetyConfig { dt: 1.0 / embodiment.control_rate_hz(), ..Default::default() })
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
    let start_goal_distance = sim.goal_distance();
    let shared: SharedSim = Arc::new(Mutex::new(sim));
    let rate = embodiment.control_rate_hz();
    let safety = projector_for(embodiment)?;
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
        // Each scene draws its own model noise; the seeds are recorded for `zima replay`.
        ExecutorConfig { seed: settings.executor.seed.wrapping_add(seed), ..settings.executor.clone() },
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
    let (steps, goal_distance) = shared.lock().map(|s| (s.steps(), s.goal_distance())).unwrap_or((0, f64::INFINITY));
    let mut qp: Vec<f64> = report.chunks.iter().map(|c| c.projection_ms).collect();
    Ok(EpisodeResult {
        task: task.name.clone(),
        seed,
        success,
        goal_distance,
        start_goal_distance,
        steps,
        control_hz: report.control_hz(),
        fast_p50_ms: report.fast_latency_percentile(0.5),
        fast_p99_ms: report.fast_latency_percentile(0.99),
        guidance_hz: report.guidance_hz(),
        held_ticks: report.deadline_misses(),
        startup_held_ticks: report.startup_holds(),
        fallbacks: report
            .chunks
            .iter()
            .filter(|c| matches!(c.outcome, Outcome::Fallback { .. }))
            .count(),
        qp_p99_ms: percentile(&mut qp, 0.99),
        errors: report.chunks.iter().filter(|c| c.error.is_some()).count() + report.slow_errors.len(),
    })
}

/// A random policy (the baseline of the success tables): each chunk is a random walk from the
/// current state with steps of `step` (fraction of each joint's range), clipped to the limits.
pub struct RandomPolicy {
    limits: Vec<(f64, f64)>,
    horizon: usize,
    step: f64,
    seed: u64,
}

impl RandomPolicy {
    /// A random policy for `embodiment`, chunks of `horizon`, seeded (each chunk draws from
    /// this seed and the executor's chunk seed, so a recorded random run replays exactly).
    pub fn new(embodiment: &dyn Embodiment, horizon: usize, seed: u64) -> Self {
        Self {
            limits: embodiment.limits().dims.iter().map(|d| (d.lower, d.upper)).collect(),
            horizon,
            step: 0.05,
            seed: seed ^ 0x9E37_79B9_7F4A_7C15,
        }
    }
}

/// Standard normal draws from a SplitMix64 stream (Box–Muller).
struct NormalStream(u64);

impl NormalStream {
    fn uniform(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }

    fn normal(&mut self) -> f64 {
        let (u1, u2) = (self.uniform().max(1e-12), self.uniform());
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

impl FastBranch for RandomPolicy {
    fn horizon(&self) -> usize {
        self.horizon
    }

    fn label(&self) -> &str {
        "random"
    }

    fn chunk(
        &self,
        obs: &crate::executor::RobotObservation,
        _guidance: Option<&zima_core::model::Guidance>,
        prefix: &[Vec<f64>],
        seed: u64,
    ) -> Result<zima_core::embodiment::NativeChunk, String> {
        let dim = self.limits.len();
        let mut rng = NormalStream(self.seed ^ seed);
        let mut values: Vec<f64> = prefix.iter().flatten().copied().collect();
        let mut cur: Vec<f64> = prefix.last().cloned().unwrap_or_else(|| obs.state.iter().take(dim).copied().collect());
        cur.resize(dim, 0.0);
        for _ in prefix.len()..self.horizon {
            for (d, (lo, hi)) in self.limits.iter().enumerate() {
                cur[d] = (cur[d] + self.step * (hi - lo) * rng.normal()).clamp(*lo, *hi);
            }
            values.extend_from_slice(&cur);
        }
        Ok(zima_core::embodiment::NativeChunk { dim, values })
    }
}

/// Success counts of one split.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct SplitResult {
    /// Mean over tasks of the per-task success rate.
    pub task_macro_success: f64,
    /// Per task: `[successes, attempts]`.
    pub tasks: std::collections::BTreeMap<String, [usize; 2]>,
    /// Mean achieved control rate over the episodes (Hz).
    pub control_hz: f64,
    /// Mean Fast p50 latency (ms).
    pub fast_p50_ms: f64,
    /// Mean over episodes of the goal distance at the end (metres; see [`EpisodeResult`]).
    pub mean_goal_distance_m: f64,
    /// Mean over episodes of the goal distance at the start.
    pub mean_start_goal_distance_m: f64,
}

/// Runs `episodes` episodes (seeds `seed..seed+episodes`) of every task and tallies success.
#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    embodiment: &dyn Embodiment,
    slow: Option<Arc<dyn SlowBranch>>,
    fast: Arc<dyn FastBranch>,
    tasks: &[TaskSpec],
    episodes: usize,
    seed: u64,
    settings: &EpisodeSettings,
    mut on_episode: impl FnMut(&EpisodeResult),
) -> anyhow::Result<SplitResult> {
    let mut out = SplitResult::default();
    let (mut hz, mut lat, mut dist, mut start, mut n) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for task in tasks {
        let mut wins = 0;
        for e in 0..episodes {
            let r = run_episode(embodiment, slow.clone(), fast.clone(), task, seed + e as u64, settings)?;
            wins += r.success as usize;
            hz += r.control_hz;
            dist += r.goal_distance;
            start += r.start_goal_distance;
            if r.fast_p50_ms.is_finite() {
                lat += r.fast_p50_ms;
            }
            n += 1.0;
            on_episode(&r);
        }
        out.tasks.insert(task.name.clone(), [wins, episodes]);
    }
    let rates: Vec<f64> = out.tasks.values().map(|[w, a]| *w as f64 / (*a).max(1) as f64).collect();
    // (an empty split is 0, not the −0.0 an empty float sum starts from)
    out.task_macro_success = if rates.is_empty() { 0.0 } else { rates.iter().sum::<f64>() / rates.len() as f64 };
    out.control_hz = hz / f64::max(n, 1.0);
    out.fast_p50_ms = lat / f64::max(n, 1.0);
    out.mean_goal_distance_m = dist / f64::max(n, 1.0);
    out.mean_start_goal_distance_m = start / f64::max(n, 1.0);
    Ok(out)
}
