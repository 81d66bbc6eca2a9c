//! `cargo bench -p zima-runtime --bench control_loop` — the asynchronous runtime at the
//! `small` preset: the Slow branch (2-step rollouts) refreshing concurrently with the Fast loop
//! (2-step chunks) and the 30 Hz control clock on the built-in simulator, safety projection on.
//!
//! Pipeline: `configs/small_models.toml` (random weights: timing only — a distilled model has
//! the same cost per step). 2 CPU threads (the machine's 2 cores: the Slow thread takes one,
//! Fast and control share the other). Runs `ZIMA_BENCH_SECONDS` (default 12) of one episode and
//! reports the sustained control rate, Fast latency p50/p99 (observation encoding + model +
//! decoding), the guidance refresh rate and the QP projection p99. The baseline measured in the
//! same run is the Fast chunk alone with no Slow thread competing (the ratio shows what the
//! concurrent Slow costs the Fast loop). Targets: ≥ 30 Hz, p99 ≤ 20 ms, guidance ≥ 1 Hz.
//!
//! Then every built-in robot's projection in a loop of the runtime's shape, with its workspace
//! box and floor on: from a reachable start, chunks of the loop's 17 control ticks (the
//! adversarial mix of `tests/adversarial_chunks.rs`: NaN/Inf, huge, jumps, past the limits,
//! oscillating, random, smooth), each projected from the state the previous projected chunk
//! left after its first 8 ticks; the p99 per robot and the largest (`qp_p99_ms_every_robot`).
//! Ends with one JSON line. `ZIMA_BENCH_ROBOTS_ONLY=1` runs the every-robot projections alone
//! (no control loop, no JSON line), `ZIMA_BENCH_ROBOTS_ONLY=<robot>` one robot's.
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

use std::sync::Arc;

#[path = "../tests/common/adversarial.rs"]
mod adversarial;

use zima_core::embodiment::NativeChunk;
use zima_runtime::safety::{SafetyConfig, SafetyProjector};

use zima_runtime::closed_loop::{run_episode, EpisodeSettings};
use zima_runtime::executor::{ExecutorConfig, FastBranch, SlowBranch};
use zima_runtime::policy::PipelinePolicy;

/// Ticks of a chunk and ticks executed before the next one (the loop's: 8 model steps over 17
/// ticks, a new chunk every 8).
const CHUNK_TICKS: usize = 17;
const EXECUTED_TICKS: usize = 8;

/// Per built-in robot: (name, workspace chains, projection p99 and max in ms) over `chunks`
/// chunks projected in a loop (see the module docs).
fn every_robot_qp(chunks: usize, only: Option<&str>) -> Vec<(String, usize, f64, f64)> {
    let mut out = Vec::new();
    for emb in adversarial::embodiments().into_iter().filter(|e| only.is_none_or(|o| o == e.name())) {
        let limits = emb.limits();
        let dims = limits.dims;
        let dt = 1.0 / emb.control_rate_hz();
        let mut p = SafetyProjector::for_embodiment(emb.as_ref(), &SafetyConfig { dt, ..Default::default() }).unwrap();
        let mut rng = adversarial::Rng(zima_embodiments::kinematics::SplitMix(0xc0de));
        let (mut q, mut qd) = adversarial::start(&dims, &mut rng);
        let mut times = Vec::with_capacity(chunks);
        for i in 0..chunks {
            if i % 50 == 0 {
                (q, qd) = adversarial::start(&dims, &mut rng);
            }
            let raw = NativeChunk { dim: dims.len(), values: adversarial::chunk(&dims, &q, CHUNK_TICKS, &mut rng) };
            let t0 = std::time::Instant::now();
            let res = p.project(&raw, &q, Some(&qd), Some(&q), None);
            times.push(t0.elapsed().as_secs_f64() * 1e3);
            match res {
                Ok(o) => {
                    let n = dims.len();
                    let at = |k: usize| &o.chunk.values[k * n..(k + 1) * n];
                    let (last, before) = (at(EXECUTED_TICKS - 1), at(EXECUTED_TICKS - 2));
                    qd = last.iter().zip(before).map(|(a, b)| (a - b) / dt).collect();
                    q = last.to_vec();
                }
                Err(_) => qd.iter_mut().for_each(|v| *v = 0.0),
            }
        }
        let max = times.iter().copied().fold(0.0, f64::max);
        let p99 = zima_runtime::executor::percentile(&mut times, 0.99);
        out.push((emb.name().to_string(), limits.workspace.len(), p99, max));
    }
    out
}

fn main() {
    if let Ok(only) = std::env::var("ZIMA_BENCH_ROBOTS_ONLY") {
        // the every-robot projections alone (no control loop), or one robot's: for profiling
        let only = (only != "1").then_some(only.as_str());
        for (name, chains, p99, max) in every_robot_qp(2000, only) {
            println!("  {name:<16} {chains} workspace chain(s)  QP p99 {p99:.2} ms, max {max:.2} ms");
        }
        return;
    }
    let seconds: f64 = std::env::var("ZIMA_BENCH_SECONDS").ok().and_then(|v| v.parse().ok()).unwrap_or(12.0);
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/small_models.toml");
    let reg = zima_runtime::core_registry().unwrap();
    let policy = Arc::new(PipelinePolicy::from_config(&reg, std::path::Path::new(config)).unwrap());
    let emb = policy.parts().embodiment.as_deref().unwrap();
    let task = zima_sim_tabletop::tasks::seen().into_iter().next().unwrap();
    let mut settings = EpisodeSettings {
        executor: ExecutorConfig { control_hz: 30.0, slow_hz: 2.0, ..Default::default() },
        wall_limit_s: seconds,
        max_steps: Some(usize::MAX),
        ..Default::default()
    };
    let slow: Arc<dyn SlowBranch> = policy.clone();
    let fast: Arc<dyn FastBranch> = policy.clone();
    // baseline: the Fast loop alone
    let alone = run_episode(
        emb,
        None,
        fast.clone(),
        &task,
        0,
        &EpisodeSettings { wall_limit_s: seconds / 3.0, ..settings.clone() },
    )
    .unwrap();
    settings.max_steps = Some(usize::MAX);
    let r = run_episode(emb, Some(slow), fast, &task, 0, &settings).unwrap();
    // Where a Fast chunk's time goes (no Slow competing): observation encoding vs model + decoding.
    let (encode_ms, model_ms) = {
        let mut sim = zima_sim_tabletop::TabletopSim::new(settings.sim).unwrap();
        sim.reset(&task, 0);
        let mut robot = zima_runtime::sim::SimRobot::new(Arc::new(std::sync::Mutex::new(sim)));
        let obs = zima_runtime::executor::Robot::observe(&mut robot).unwrap();
        let input = policy.robot_input(&obs);
        let guidance = policy.rollout(&policy.prepare(&input).unwrap(), 0).unwrap();
        let (mut enc, mut model) = (Vec::new(), Vec::new());
        for i in 0..30 {
            let t0 = std::time::Instant::now();
            let prep = policy.prepare(&input).unwrap();
            let t1 = std::time::Instant::now();
            policy.chunk(&prep, &obs.state, Some(&guidance), &[], i).unwrap();
            enc.push((t1 - t0).as_secs_f64() * 1e3);
            model.push(t1.elapsed().as_secs_f64() * 1e3);
        }
        (zima_runtime::executor::percentile(&mut enc, 0.5), zima_runtime::executor::percentile(&mut model, 0.5))
    };
    println!("small preset, 2 threads, {seconds:.0} s on the simulator, 30 Hz clock, Slow at ≤ 2 Hz");
    println!(
        "control {:.1} Hz (target ≥ 30), held ticks {} ({} at the start, waiting for the first guidance); Fast p50 {:.1} ms, p99 {:.1} ms (target ≤ 20; alone p99 {:.1} ms, ratio {:.2}); guidance {:.2} Hz (target ≥ 1); QP p99 {:.2} ms",
        r.control_hz,
        r.held_ticks,
        r.startup_held_ticks,
        r.fast_p50_ms,
        r.fast_p99_ms,
        alone.fast_p99_ms,
        r.fast_p99_ms / alone.fast_p99_ms,
        r.guidance_hz,
        r.qp_p99_ms
    );
    println!("a Fast chunk alone (p50): observation encoding {encode_ms:.1} ms + model and decoding {model_ms:.1} ms");
    let robots = every_robot_qp(2000, None);
    println!("every built-in robot's projection, 2000 chunks of {CHUNK_TICKS} ticks in a loop, box and floor on:");
    for (name, chains, p99, max) in &robots {
        println!("  {name:<16} {chains} workspace chain(s)  QP p99 {p99:.2} ms, max {max:.2} ms");
    }
    let every = robots.iter().map(|r| r.2).fold(r.qp_p99_ms, f64::max);
    println!(
        "{}",
        serde_json::json!({
            "control_hz": r.control_hz,
            "fast_p50_ms": r.fast_p50_ms,
            "fast_p99_ms": r.fast_p99_ms,
            "guidance_hz": r.guidance_hz,
            "qp_p99_ms": r.qp_p99_ms,
            "qp_p99_ms_every_robot": every,
            "fast_alone_p99_ms": alone.fast_p99_ms,
            "encode_p50_ms": encode_ms,
            "fast_model_p50_ms": model_ms,
            "held_ticks": r.held_ticks,
            "startup_held_ticks": r.startup_held_ticks,
            "errors": r.errors,
        })
    );
}
