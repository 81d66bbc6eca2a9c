//! End to end: the asynchronous executor drives the tabletop simulator like a real robot, with
//! the safety projection on and the run recorded to MCAP. The Fast branch here is a planner
//! that rolls the scripted expert forward on a copy of the simulator (no learned model yet), so
//! the test checks the runtime, not a policy: tasks still succeed through RTC chunking, the
//! committed prefix, the QP projection and the control clock. The planner serves the expert's
//! command sequence (computed once on a copy of the episode) indexed by the simulator's step
//! counter, so a dropped, repeated or reordered command in the runtime shows up as a failure.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zima_core::embodiment::{Embodiment, NativeChunk};
use zima_core::model::Guidance;
use zima_runtime::executor::{Executor, ExecutorConfig, FastBranch, RobotObservation, RuntimeError};
use zima_runtime::recorder::Recorder;
use zima_runtime::safety::{SafetyConfig, SafetyProjector};
use zima_runtime::sim::{SharedSim, SimRobot};
use zima_sim_tabletop::{tasks, Expert, SimConfig, TabletopSim};

/// Chunks from the expert's command sequence, indexed by the simulator's step counter.
struct ExpertPlanner {
    sim: SharedSim,
    commands: Vec<Vec<f64>>,
    horizon: usize,
}

impl ExpertPlanner {
    fn new(sim: SharedSim, horizon: usize) -> ExpertPlanner {
        let mut copy = sim.lock().expect("lock").clone();
        let mut expert = Expert::new();
        let mut commands = Vec::new();
        for _ in 0..400 {
            let a = expert.act(&copy).expect("expert");
            let info = copy.step(&a).expect("step");
            commands.push(a);
            if info.success {
                break;
            }
        }
        assert!(copy.success(), "the expert succeeds open loop");
        ExpertPlanner { sim, commands, horizon }
    }
}

impl FastBranch for ExpertPlanner {
    fn horizon(&self) -> usize {
        self.horizon
    }
    fn chunk(
        &self,
        _obs: &RobotObservation,
        _g: Option<&Guidance>,
        prefix: &[Vec<f64>],
        _seed: u64,
    ) -> Result<NativeChunk, RuntimeError> {
        let executed = self.sim.lock().map_err(|_| RuntimeError::robot("lock"))?.steps();
        let mut values: Vec<f64> = prefix.iter().flatten().copied().collect();
        let last = self.commands.len() - 1;
        for k in prefix.len()..self.horizon {
            values.extend(&self.commands[(executed + k).min(last)]);
        }
        Ok(NativeChunk { dim: 8, values })
    }
}

#[test]
fn executor_drives_the_simulator_to_success_with_safety_and_recording() {
    let emb = zima_embodiments::builtin::builtin("franka_droid").expect("franka");
    let dir = std::env::temp_dir().join(format!("zima-e2e-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    // One task of each kind the seen split has (reach, push, pick-and-place, stack, drawer).
    let mut kinds = std::collections::BTreeSet::new();
    let chosen: Vec<_> = tasks::seen()
        .into_iter()
        .filter(|t| kinds.insert(t.name.split('/').next().unwrap_or("").to_string()))
        .collect();
    assert!(chosen.len() >= 4, "{:?}", kinds);
    let mut successes = 0;
    let episodes = chosen.len();
    for (seed, task) in chosen.iter().enumerate() {
        let seed = seed as u64;
        let mut sim = TabletopSim::new(SimConfig::default()).expect("sim");
        sim.reset(task, seed);
        let shared: SharedSim = Arc::new(Mutex::new(sim));
        let rate = emb.control_rate_hz();
        let safety = SafetyProjector::for_embodiment(&emb, &SafetyConfig { dt: 1.0 / rate, ..Default::default() })
            .expect("safety");
        let path = dir.join(format!("ep{seed}.mcap"));
        let rec =
            Recorder::start(&path, &format!("ep{seed}"), emb.name(), emb.state_names(), 1.0 / rate).expect("recorder");
        // Run faster than real time (the simulator has no clock): 60 Hz control.
        let cfg = ExecutorConfig { control_hz: 60.0, slow_hz: 1.0, ..Default::default() };
        let planner = Arc::new(ExpertPlanner::new(shared.clone(), 16));
        let exec = Executor::start_recording(SimRobot::new(shared.clone()), None, planner, safety, cfg, rec.sink())
            .expect("start");
        let t0 = Instant::now();
        let mut done = false;
        while t0.elapsed() < Duration::from_secs(20) {
            std::thread::sleep(Duration::from_millis(50));
            if shared.lock().expect("lock").success() {
                done = true;
                break;
            }
        }
        let (_robot, report) = exec.stop().expect("stop");
        let fallbacks = report
            .chunks
            .iter()
            .filter(|c| matches!(c.outcome, zima_runtime::safety::Outcome::Fallback { .. }))
            .count();
        eprintln!(
            "{} seed {seed}: success {done}, ticks {}, held {}, chunks {}, fallbacks {fallbacks}, fast p50 {:.1} ms, sim steps {}",
            task.name,
            report.ticks.len(),
            report.deadline_misses(),
            report.chunks.len(),
            report.fast_latency_percentile(0.5),
            shared.lock().expect("lock").steps()
        );
        if let Some(c) =
            report.chunks.iter().find(|c| matches!(c.outcome, zima_runtime::safety::Outcome::Fallback { .. }))
        {
            eprintln!("  first fallback: {:?}", c.outcome);
        }
        let summary = rec.finish().expect("recording");
        assert!(summary.written > 0);
        assert!(report.io_errors.is_empty(), "{:?}", report.io_errors.first());
        assert!(
            report.chunks.iter().all(|c| c.error.is_none()),
            "{:?}",
            report.chunks.iter().find(|c| c.error.is_some())
        );
        let set = zima_train::data::load_episodes(&path, &zima_train::data::TopicMap::default()).expect("read back");
        assert_eq!(set.episodes.len(), 1);
        assert_eq!(set.episodes[0].cameras.len(), 3, "three views recorded");
        if done {
            successes += 1;
        }
    }
    assert_eq!(successes, episodes, "the expert through the async runtime should succeed");
    std::fs::remove_dir_all(&dir).ok();
}

/// A world model that never delivers (its weights are gone).
struct BrokenSlow;

impl zima_runtime::executor::SlowBranch for BrokenSlow {
    fn rollout(&self, _obs: &RobotObservation, _seed: u64) -> Result<Guidance, RuntimeError> {
        std::thread::sleep(Duration::from_millis(20));
        Err(RuntimeError::Policy("slow.safetensors: no such file".into()))
    }
}

/// An episode of the simulator whose Slow branch never delivers a first guidance ends, at the
/// watchdog's limit, with an error naming the Slow failure; the arm never left its start.
#[test]
fn a_simulator_episode_without_a_first_guidance_ends_with_an_error_at_the_limit() {
    use zima_runtime::closed_loop::{run_episode, EpisodeSettings};
    use zima_runtime::executor::WatchdogConfig;
    let emb = zima_embodiments::builtin::builtin("franka_droid").expect("franka");
    let task = tasks::seen().into_iter().next().expect("task");
    let mut sim = TabletopSim::new(SimConfig::default()).expect("sim");
    sim.reset(&task, 0);
    let planner = Arc::new(ExpertPlanner::new(Arc::new(Mutex::new(sim)), 16));
    let settings = EpisodeSettings {
        executor: ExecutorConfig {
            control_hz: 60.0,
            watchdog: WatchdogConfig { first_guidance_s: 0.5, ..Default::default() },
            ..Default::default()
        },
        wall_limit_s: 20.0,
        ..Default::default()
    };
    let t0 = Instant::now();
    let err = run_episode(&emb, Some(Arc::new(BrokenSlow)), planner, &task, 0, &settings).expect_err("a fault");
    let text = err.to_string();
    assert!(text.contains("no guidance from the Slow branch within 0.5 s"), "{text}");
    assert!(text.contains("slow.safetensors: no such file"), "{text}");
    assert!(t0.elapsed() < Duration::from_secs(5), "ended only after {:?}", t0.elapsed());
}

/// The scripted expert as a chunked policy (`FastSource::Expert`): each chunk planned on the
/// snapshot of its own observation, kept only at a model chunk's 8 steps over 17 ticks and
/// interpolated as a trained head's chunks are, re-planned every 8 ticks with a committed
/// prefix and the safety projection on. One scene of every seen task kind succeeds: the
/// execution path a trained head's chunks take does not by itself cost success.
#[test]
fn the_expert_chunked_as_a_policy_succeeds_through_the_executor() {
    use zima_runtime::closed_loop::{evaluate_source, EpisodeSettings, FastSource};
    let emb = zima_embodiments::builtin::builtin("franka_droid").expect("franka");
    let mut kinds = std::collections::BTreeSet::new();
    let chosen: Vec<_> = tasks::seen()
        .into_iter()
        .filter(|t| kinds.insert(t.name.split('/').next().unwrap_or("").to_string()))
        .collect();
    let settings = EpisodeSettings {
        executor: ExecutorConfig { control_hz: 60.0, slow_hz: 1.0, replan_ticks: 8, ..Default::default() },
        wall_limit_s: 30.0,
        workers: 2,
        ..Default::default()
    };
    let fast = FastSource::Expert { horizon: 0, model_steps: Some((8, 2)) };
    let r = evaluate_source(&emb, None, &fast, &chosen, 1, 3, &settings, |e| {
        eprintln!("{} seed {}: success {} in {} steps, fallbacks {}", e.task, e.seed, e.success, e.steps, e.fallbacks)
    })
    .expect("episodes");
    assert_eq!(r.episodes, chosen.len());
    assert_eq!(r.successes, chosen.len(), "{:?}", r.tasks);
}
