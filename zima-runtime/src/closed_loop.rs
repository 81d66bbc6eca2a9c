//! Closed-loop episodes: a policy drives the built-in tabletop simulator through the
//! asynchronous executor (Slow thread, Fast thread, control clock) with the safety projection
//! on, exactly as it would drive a robot. Used by `zima run`, `zima eval` and the control-loop
//! benchmark.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::error::RuntimeError;
use serde::Serialize;
use zima_core::embodiment::Embodiment;
use zima_sim_tabletop::{tasks::TaskSpec, SimConfig, TabletopSim};

use crate::executor::{percentile, Executor, ExecutorConfig, FastBranch, SlowBranch};
use crate::recorder::{RecordSink, Recorder};
use crate::safety::{Outcome, SafetyConfig, SafetyProjector};
use crate::sim::{ExpertBranch, SharedSim, SimRobot, Snapshots};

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
    /// Episodes [`evaluate`] runs at once, each with its own simulator and executor threads
    /// (1: one after the other). The policies' caches are keyed by content, so episodes may
    /// share one policy.
    pub workers: usize,
}

impl Default for EpisodeSettings {
    fn default() -> Self {
        Self {
            executor: ExecutorConfig::default(),
            wall_limit_s: 120.0,
            max_steps: None,
            record: None,
            sim: SimConfig::default(),
            workers: 1,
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
    SafetyProjector::for_embodiment(
        embodiment,
        &SafetyConfig { dt: 1.0 / embodiment.control_rate_hz(), ..Default::default() },
    )
}

/// The Fast branch of closed-loop episodes.
#[derive(Clone)]
pub enum FastSource {
    /// One branch for every episode (a trained policy, the random one).
    Branch(Arc<dyn FastBranch>),
    /// The scripted expert planning each chunk from its episode's simulator
    /// ([`ExpertBranch`]): chunks of `horizon` ticks, `model_steps` as in [`ExpertBranch::new`].
    Expert {
        /// Chunk length (ticks) when `model_steps` is `None`.
        horizon: usize,
        /// `(h, r)`: only the commands at a model chunk's `h` steps, `r` ticks per action.
        model_steps: Option<(usize, usize)>,
    },
}

/// Runs `task` (scene `seed`) with `slow`/`fast` through the executor.
pub fn run_episode(
    embodiment: &dyn Embodiment,
    slow: Option<Arc<dyn SlowBranch>>,
    fast: Arc<dyn FastBranch>,
    task: &TaskSpec,
    seed: u64,
    settings: &EpisodeSettings,
) -> Result<EpisodeResult, RuntimeError> {
    run_source_episode(embodiment, slow, &FastSource::Branch(fast), task, seed, settings)
}

/// [`run_episode`] with the Fast branch given by a [`FastSource`].
pub fn run_source_episode(
    embodiment: &dyn Embodiment,
    slow: Option<Arc<dyn SlowBranch>>,
    fast: &FastSource,
    task: &TaskSpec,
    seed: u64,
    settings: &EpisodeSettings,
) -> Result<EpisodeResult, RuntimeError> {
    let mut sim = TabletopSim::new(settings.sim)?;
    sim.reset(task, seed);
    let start_goal_distance = sim.goal_distance();
    let shared: SharedSim = Arc::new(Mutex::new(sim));
    let (robot, fast): (SimRobot, Arc<dyn FastBranch>) = match fast {
        FastSource::Branch(f) => (SimRobot::new(shared.clone()), f.clone()),
        FastSource::Expert { horizon, model_steps } => {
            let ring = Snapshots::default();
            (
                SimRobot::with_snapshots(shared.clone(), ring.clone()),
                Arc::new(ExpertBranch::new(ring, *horizon, *model_steps)),
            )
        }
    };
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
        robot,
        slow,
        fast,
        safety,
        // Each scene draws its own model noise; the seeds are recorded for `zima replay`.
        ExecutorConfig { seed: settings.executor.seed.wrapping_add(seed), ..settings.executor.clone() },
        sink,
    )?;
    let t0 = Instant::now();
    let mut success = false;
    let mut fault = None;
    while t0.elapsed().as_secs_f64() < settings.wall_limit_s {
        std::thread::sleep(Duration::from_millis(20));
        fault = exec.fault();
        if fault.is_some() {
            break;
        }
        let s = shared.lock().map_err(|_| RuntimeError::robot("simulator lock poisoned"))?;
        if s.success() {
            success = true;
            break;
        }
        if s.steps() >= max_steps {
            break;
        }
    }
    let (_robot, report) = exec.stop()?;
    if let Some(r) = recorder {
        r.finish()?;
    }
    if let Some(f) = fault {
        return Err(RuntimeError::Executor(format!("{}-{seed}: {f}; the robot held its start", task.name)));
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
        fallbacks: report.chunks.iter().filter(|c| matches!(c.outcome, Outcome::Fallback { .. })).count(),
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
    ) -> Result<zima_core::embodiment::NativeChunk, crate::error::RuntimeError> {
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

/// z of the two-sided 95% normal interval.
const Z95: f64 = 1.959_963_984_540_054;

/// The 95% Wilson score interval `[low, high]` of `successes` in `trials` Bernoulli trials
/// (`[0, 1]` for no trials): unlike the normal approximation it stays inside `[0, 1]` and is
/// not empty at 0 or `trials` successes, which is where small evaluations mostly land.
pub fn wilson95(successes: usize, trials: usize) -> [f64; 2] {
    if trials == 0 {
        return [0.0, 1.0];
    }
    let n = trials as f64;
    let p = successes.min(trials) as f64 / n;
    let z2 = Z95 * Z95;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = Z95 / (1.0 + z2 / n) * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    [(centre - half).max(0.0), (centre + half).min(1.0)]
}

/// Success counts of one split.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct SplitResult {
    /// Mean over tasks of the per-task success rate.
    pub task_macro_success: f64,
    /// Episodes run (all tasks).
    pub episodes: usize,
    /// Episodes that succeeded (all tasks).
    pub successes: usize,
    /// 95% Wilson interval of the split's success rate over all its episodes ([`wilson95`]);
    /// with as many episodes per task, that rate is the task-macro success.
    pub ci95: [f64; 2],
    /// Per task: `[successes, attempts]`.
    pub tasks: std::collections::BTreeMap<String, [usize; 2]>,
    /// Per task: the 95% Wilson interval of its success rate.
    pub task_ci95: std::collections::BTreeMap<String, [f64; 2]>,
    /// Mean achieved control rate over the episodes (Hz).
    pub control_hz: f64,
    /// Mean Fast p50 latency (ms).
    pub fast_p50_ms: f64,
    /// Mean over episodes of the goal distance at the end (metres; see [`EpisodeResult`]).
    pub mean_goal_distance_m: f64,
    /// Mean over episodes of the goal distance at the start.
    pub mean_start_goal_distance_m: f64,
    /// Deadline misses while running (held ticks after the first command), all episodes.
    pub held_ticks: usize,
}

impl SplitResult {
    /// Tallies finished episodes (in any order; tasks are keyed by name).
    pub fn tally<'a>(results: impl IntoIterator<Item = &'a EpisodeResult>) -> SplitResult {
        let mut out = SplitResult::default();
        let (mut hz, mut lat, mut dist, mut start, mut n) = (0.0, 0.0, 0.0, 0.0, 0usize);
        for r in results {
            let t = out.tasks.entry(r.task.clone()).or_insert([0, 0]);
            t[0] += r.success as usize;
            t[1] += 1;
            hz += r.control_hz;
            dist += r.goal_distance;
            start += r.start_goal_distance;
            if r.fast_p50_ms.is_finite() {
                lat += r.fast_p50_ms;
            }
            out.held_ticks += r.held_ticks.saturating_sub(r.startup_held_ticks);
            n += 1;
        }
        let rates: Vec<f64> = out.tasks.values().map(|[w, a]| *w as f64 / (*a).max(1) as f64).collect();
        // (an empty split is 0, not the −0.0 an empty float sum starts from)
        out.task_macro_success = if rates.is_empty() { 0.0 } else { rates.iter().sum::<f64>() / rates.len() as f64 };
        out.episodes = n;
        out.successes = out.tasks.values().map(|t| t[0]).sum();
        out.ci95 = wilson95(out.successes, n);
        out.task_ci95 = out.tasks.iter().map(|(k, [w, a])| (k.clone(), wilson95(*w, *a))).collect();
        let d = n.max(1) as f64;
        out.control_hz = hz / d;
        out.fast_p50_ms = lat / d;
        out.mean_goal_distance_m = dist / d;
        out.mean_start_goal_distance_m = start / d;
        out
    }
}

/// Where episode `e` of `task` is recorded when a split records to `record`: the first episode
/// of every task, one MCAP each, in the folder named by `record` without its extension.
fn episode_record(record: &std::path::Path, task: &TaskSpec, e: usize) -> Option<PathBuf> {
    (e == 0).then(|| record.with_extension("").join(format!("{}.mcap", task.name.replace('/', "__"))))
}

/// Runs `episodes` episodes (seeds `seed..seed+episodes`) of every task and tallies success,
/// [`EpisodeSettings::workers`] episodes at a time; `on_episode` sees each result as it ends.
#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    embodiment: &dyn Embodiment,
    slow: Option<Arc<dyn SlowBranch>>,
    fast: Arc<dyn FastBranch>,
    tasks: &[TaskSpec],
    episodes: usize,
    seed: u64,
    settings: &EpisodeSettings,
    on_episode: impl FnMut(&EpisodeResult) + Send,
) -> Result<SplitResult, RuntimeError> {
    evaluate_source(embodiment, slow, &FastSource::Branch(fast), tasks, episodes, seed, settings, on_episode)
}

/// [`evaluate`] with the Fast branch given by a [`FastSource`].
#[allow(clippy::too_many_arguments)]
pub fn evaluate_source(
    embodiment: &dyn Embodiment,
    slow: Option<Arc<dyn SlowBranch>>,
    fast: &FastSource,
    tasks: &[TaskSpec],
    episodes: usize,
    seed: u64,
    settings: &EpisodeSettings,
    on_episode: impl FnMut(&EpisodeResult) + Send,
) -> Result<SplitResult, RuntimeError> {
    let jobs: Vec<(&TaskSpec, usize)> = tasks.iter().flat_map(|t| (0..episodes).map(move |e| (t, e))).collect();
    if let Some(dir) = settings.record.as_ref().map(|r| r.with_extension("")) {
        std::fs::create_dir_all(&dir).map_err(|e| RuntimeError::io(format!("creating {}", dir.display()), e))?;
    }
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results: Mutex<Vec<Option<Result<EpisodeResult, RuntimeError>>>> =
        Mutex::new((0..jobs.len()).map(|_| None).collect());
    let on_episode = Mutex::new(on_episode);
    let worker = || loop {
        let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let Some(&(task, e)) = jobs.get(i) else { break };
        let s = EpisodeSettings {
            record: settings.record.as_deref().and_then(|r| episode_record(r, task, e)),
            ..settings.clone()
        };
        let r = run_source_episode(embodiment, slow.clone(), fast, task, seed + e as u64, &s);
        if let (Ok(r), Ok(mut f)) = (&r, on_episode.lock()) {
            (*f)(r);
        }
        let failed = r.is_err();
        if let Ok(mut all) = results.lock() {
            all[i] = Some(r);
        }
        if failed {
            // the first error ends the evaluation: no worker starts another episode
            next.store(jobs.len(), std::sync::atomic::Ordering::Relaxed);
        }
    };
    std::thread::scope(|scope| {
        for _ in 1..settings.workers.clamp(1, jobs.len().max(1)) {
            scope.spawn(worker);
        }
        worker();
    });
    let all = results.into_inner().map_err(|_| RuntimeError::Executor("an evaluation worker panicked".into()))?;
    let mut done = Vec::with_capacity(all.len());
    for r in all.into_iter().flatten() {
        done.push(r?);
    }
    let mut out = SplitResult::tally(&done);
    // tasks with no episode still appear, with no attempts
    for t in tasks {
        out.tasks.entry(t.name.clone()).or_insert([0, 0]);
        out.task_ci95.entry(t.name.clone()).or_insert([0.0, 1.0]);
    }
    Ok(out)
}

/// The scripted expert on the same scenes as [`evaluate`] (the reference row of the success
/// tables): it reads the simulator's world state, so it runs without the executor, rendering or
/// a wall clock, one episode after the other.
pub fn evaluate_expert(
    tasks: &[TaskSpec],
    episodes: usize,
    seed: u64,
    sim: SimConfig,
) -> Result<SplitResult, RuntimeError> {
    let mut s = TabletopSim::new(sim)?;
    let mut done = Vec::with_capacity(tasks.len() * episodes);
    for task in tasks {
        for e in 0..episodes {
            let scene = seed + e as u64;
            s.reset(task, scene);
            let start_goal_distance = s.goal_distance();
            let r = zima_sim_tabletop::run_episode(&mut s, task, scene)?;
            done.push(EpisodeResult {
                task: task.name.clone(),
                seed: scene,
                success: r.success,
                goal_distance: s.goal_distance(),
                start_goal_distance,
                steps: r.steps,
                control_hz: 0.0,
                fast_p50_ms: f64::NAN,
                fast_p99_ms: f64::NAN,
                guidance_hz: 0.0,
                held_ticks: 0,
                startup_held_ticks: 0,
                fallbacks: 0,
                qp_p99_ms: 0.0,
                errors: 0,
            });
        }
    }
    Ok(SplitResult::tally(&done))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_matches_reference_values() {
        // reference values: statsmodels 0.15 `proportion_confint(k, n, method="wilson")`
        let close = |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).abs() < 1e-4 && (a[1] - b[1]).abs() < 1e-4;
        assert!(close(wilson95(0, 10), [0.0, 0.277_53]), "{:?}", wilson95(0, 10));
        assert!(close(wilson95(10, 10), [0.722_47, 1.0]), "{:?}", wilson95(10, 10));
        assert!(close(wilson95(5, 10), [0.236_59, 0.763_41]), "{:?}", wilson95(5, 10));
        assert!(close(wilson95(1, 4), [0.045_59, 0.699_37]), "{:?}", wilson95(1, 4));
        assert!(close(wilson95(66, 110), [0.506_57, 0.686_68]), "{:?}", wilson95(66, 110));
        assert_eq!(wilson95(0, 0), [0.0, 1.0]);
        // more successes than trials are clamped, never outside [0, 1]
        assert_eq!(wilson95(12, 10), wilson95(10, 10));
        for n in 1..40 {
            for k in 0..=n {
                let [lo, hi] = wilson95(k, n);
                let p = k as f64 / n as f64;
                assert!(0.0 <= lo && lo <= p + 1e-12 && p <= hi + 1e-12 && hi <= 1.0, "{k}/{n}: {lo} {hi}");
            }
        }
    }

    fn ep(task: &str, success: bool, d: f64) -> EpisodeResult {
        EpisodeResult {
            task: task.into(),
            seed: 0,
            success,
            goal_distance: d,
            start_goal_distance: 2.0 * d,
            steps: 10,
            control_hz: 60.0,
            fast_p50_ms: f64::NAN,
            fast_p99_ms: f64::NAN,
            guidance_hz: 0.0,
            held_ticks: 3,
            startup_held_ticks: 2,
            fallbacks: 0,
            qp_p99_ms: 0.0,
            errors: 0,
        }
    }

    #[test]
    fn a_split_tallies_per_task_and_pools_its_interval() {
        let eps = [ep("a", true, 0.1), ep("a", false, 0.3), ep("b", false, 0.2), ep("b", false, 0.2)];
        let r = SplitResult::tally(&eps);
        assert_eq!(r.tasks["a"], [1, 2]);
        assert_eq!(r.tasks["b"], [0, 2]);
        assert_eq!((r.episodes, r.successes), (4, 1));
        assert!((r.task_macro_success - 0.25).abs() < 1e-12);
        assert_eq!(r.ci95, wilson95(1, 4));
        assert_eq!(r.task_ci95["b"], wilson95(0, 2));
        assert!((r.mean_goal_distance_m - 0.2).abs() < 1e-12);
        assert!((r.mean_start_goal_distance_m - 0.4).abs() < 1e-12);
        // NaN latencies (no Fast chunk) do not poison the mean; startup holds are not misses
        assert_eq!(r.fast_p50_ms, 0.0);
        assert_eq!(r.held_ticks, 4);
        let empty = SplitResult::tally(&[]);
        assert_eq!((empty.task_macro_success, empty.episodes, empty.ci95), (0.0, 0, [0.0, 1.0]));
    }
}
