//! `cargo run --release -p zima-runtime --example latency_probe` — 12 s of the asynchronous
//! runtime at `small` (random weights) on the simulator, Slow at 2 Hz: the Fast latency of the
//! chunks that were the first to read a new guidance, against the others, and the Slow thread's
//! latency (rollout + the Fast head's preparation of the guidance).
#![allow(clippy::unwrap_used, missing_docs)]
use std::sync::Arc;
use zima_runtime::executor::{Executor, ExecutorConfig, FastBranch, SlowBranch};
fn main() {
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/small_models.toml");
    let reg = zima_runtime::core_registry().unwrap();
    let policy =
        Arc::new(zima_runtime::policy::PipelinePolicy::from_config(&reg, std::path::Path::new(config)).unwrap());
    let emb = policy.parts().embodiment.as_deref().unwrap();
    let task = zima_sim_tabletop::tasks::seen().into_iter().next().unwrap();
    let mut sim = zima_sim_tabletop::TabletopSim::new(Default::default()).unwrap();
    sim.reset(&task, 0);
    let shared = Arc::new(std::sync::Mutex::new(sim));
    let safety = zima_runtime::closed_loop::projector_for(emb).unwrap();
    let slow: Arc<dyn SlowBranch> = policy.clone();
    let fast: Arc<dyn FastBranch> = policy.clone();
    let exec = Executor::start(
        zima_runtime::sim::SimRobot::new(shared),
        Some(slow),
        fast,
        safety,
        ExecutorConfig { control_hz: 30.0, slow_hz: 2.0, ..Default::default() },
    )
    .unwrap();
    std::thread::sleep(std::time::Duration::from_secs(12));
    let (_r, report) = exec.stop().unwrap();
    let mut prev = None;
    let (mut fresh, mut same) = (Vec::new(), Vec::new());
    for c in &report.chunks {
        if prev != c.guidance_sequence {
            fresh.push(c.latency_ms)
        } else {
            same.push(c.latency_ms)
        }
        prev = c.guidance_sequence;
    }
    let st = |v: &mut Vec<f64>| {
        v.sort_by(|a, b| a.total_cmp(b));
        if v.is_empty() {
            return String::new();
        }
        format!(
            "n {} p50 {:.1} p90 {:.1} p99 {:.1} max {:.1}",
            v.len(),
            v[v.len() / 2],
            v[v.len() * 9 / 10],
            v[(v.len() - 1) * 99 / 100],
            v[v.len() - 1]
        )
    };
    println!("new guidance: {}", st(&mut fresh));
    println!("same guidance: {}", st(&mut same));
    let mut sl = report.slow_latency_ms.clone();
    println!("slow (rollout + guidance preparation): {}", st(&mut sl));
}
