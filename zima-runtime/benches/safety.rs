//! Safety projection timing.
//!
//! 1. Joint limits alone: a 24×7 chunk that violates its limits, projected by the separable
//!    per-joint QPs (the default) against the single coupled QP measured in the same run.
//! 2. The workspace box on: the built-in `franka_droid` (7 joints + gripper, its table-cell box
//!    and floor), 24-step chunks from poses around home that drive the TCP out of the box or
//!    through the table; the full projection (targets pulled into the box, the per-joint QPs,
//!    braking before the wall, the coupled QP with its linearised box rows where those fail)
//!    with the dual active set (the default, clarabel as its fallback) against clarabel for
//!    every QP, in the same run.
//!
//! `cargo bench -p zima-runtime --bench safety`

use std::time::Instant;
use zima_core::embodiment::{DimLimit, Embodiment, Limits, NativeChunk};
use zima_runtime::safety::{Outcome, SafetyConfig, SafetyProjector};

fn limits() -> Limits {
    // Franka-like: ±2.9 rad, 2.2 rad/s, 10 rad/s².
    Limits {
        dims: (0..7)
            .map(|j| DimLimit { name: format!("j{j}"), lower: -2.9, upper: 2.9, velocity: 2.2, acceleration: 10.0 })
            .collect(),
        workspace: vec![],
    }
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

fn run(separable: bool, active_set: bool, chunks: &[(Vec<f64>, Vec<f64>)]) -> (f64, f64, usize) {
    let cfg = SafetyConfig { dt: 1.0 / 15.0, separable, active_set, ..Default::default() };
    let mut p = SafetyProjector::from_limits(&limits(), &cfg).expect("projector");
    let mut times = Vec::new();
    let mut projected = 0;
    for (q, raw) in chunks {
        let out = p.project(&NativeChunk { dim: 7, values: raw.clone() }, q, None, None, None).expect("project");
        if matches!(out.outcome, Outcome::Projected { .. }) {
            projected += 1;
        }
        times.push(out.micros / 1000.0);
    }
    (percentile(&mut times.clone(), 0.5), percentile(&mut times, 0.99), projected)
}

fn main() {
    let mut seed = 1u64;
    let mut u = move || {
        seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (seed >> 11) as f64 / (1u64 << 53) as f64
    };
    // Chunks that drift too fast: every joint needs projecting.
    let chunks: Vec<_> = (0..300)
        .map(|_| {
            let q: Vec<f64> = (0..7).map(|_| u() * 2.0 - 1.0).collect();
            let raw: Vec<f64> = (0..24 * 7).map(|i| q[i % 7] + (u() - 0.3) * 0.25 * (i / 7) as f64).collect();
            (q, raw)
        })
        .collect();
    let t = Instant::now();
    let (as50, as99, n_as) = run(true, true, &chunks);
    let (sep50, sep99, n_sep) = run(true, false, &chunks);
    let (cpl50, cpl99, n_cpl) = run(false, false, &chunks);
    println!(
        "24x7 chunk projection over {} chunks ({} / {} / {} needed a QP), {:.1} s",
        chunks.len(),
        n_as,
        n_sep,
        n_cpl,
        t.elapsed().as_secs_f64()
    );
    println!("  per-joint dual active set (default): p50 {as50:.3} ms, p99 {as99:.3} ms");
    println!("  per-joint clarabel QPs:              p50 {sep50:.3} ms, p99 {sep99:.3} ms");
    println!("  coupled clarabel QP (baseline):      p50 {cpl50:.3} ms, p99 {cpl99:.3} ms");
    println!("  ratio p99 default/coupled clarabel: {:.3}", as99 / cpl99);
    let ws = workspace_chunks(&mut u);
    let (ws_as, ws_cl) = (run_workspace(true, &ws), run_workspace(false, &ws));
    println!(
        "franka_droid 24x8 chunks with the workspace box on: {} chunks, {} left the box or crossed the floor",
        ws.len(),
        ws_as.3
    );
    for (name, r) in [("dual active set (default)", &ws_as), ("clarabel for every QP    ", &ws_cl)] {
        println!("  {name}: p50 {:.3} ms, p99 {:.3} ms, {} fallbacks", r.0, r.1, r.2);
    }
    println!("  ratio p99 active set/clarabel: {:.3}", ws_as.1 / ws_cl.1);
    println!(
        "{{\"qp_p50_ms\": {as50:.4}, \"qp_p99_ms\": {as99:.4}, \"clarabel_coupled_p99_ms\": {cpl99:.4}, \"clarabel_separable_p99_ms\": {sep99:.4}, \"workspace_p50_ms\": {:.4}, \"workspace_p99_ms\": {:.4}, \"workspace_clarabel_p99_ms\": {:.4}, \"workspace_chunks_outside\": {}, \"workspace_fallbacks\": {}}}",
        ws_as.0, ws_as.1, ws_cl.1, ws_as.3, ws_as.2
    );
}

/// `(measured joints, measured velocity, full native state, raw chunk)` of the built-in Franka:
/// poses around home, the arm already moving at the chunk's constant velocity (inside the
/// velocity and acceleration limits), so that only the box rows bind where the TCP leaves the
/// box (reaching far forward, sideways or down through the table).
type WsChunk = (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>);

fn workspace_chunks(u: &mut impl FnMut() -> f64) -> Vec<WsChunk> {
    const HOME: [f64; 7] = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785];
    (0..300)
        .map(|_| {
            let q: Vec<f64> = HOME.iter().map(|h| h + (u() - 0.5) * 0.3).collect();
            // per-step drift up to 0.12 rad (the limit is 2.175 rad/s × 1/15 s ≈ 0.145), biased
            // to lower and extend the arm (shoulder and elbow forward)
            let bias = [0.0, 0.06, 0.0, 0.05, 0.0, 0.0, 0.0];
            let drift: Vec<f64> = (0..7).map(|j| bias[j] + (u() - 0.5) * 0.12).collect();
            let mut raw = Vec::with_capacity(24 * 8);
            for s in 1..=24 {
                for j in 0..7 {
                    raw.push(q[j] + drift[j].clamp(-0.12, 0.12) * s as f64);
                }
                raw.push(0.5);
            }
            let mut cmd_q = q.clone();
            cmd_q.push(0.5);
            let mut qd: Vec<f64> = drift.iter().map(|d| d.clamp(-0.12, 0.12) * 15.0).collect();
            qd.push(0.0);
            let mut state = q.clone();
            state.push(0.02);
            (cmd_q, qd, state, raw)
        })
        .collect()
}

/// p50 and p99 (ms), fallbacks and how many chunks needed the box rows.
fn run_workspace(active_set: bool, chunks: &[WsChunk]) -> (f64, f64, usize, usize) {
    let emb = zima_embodiments::builtin::builtin("franka_droid").expect("franka_droid");
    let cfg = SafetyConfig { dt: 1.0 / emb.control_rate_hz(), active_set, ..Default::default() };
    let mut p = SafetyProjector::for_embodiment(&emb, &cfg).expect("projector");
    let (mut times, mut fallbacks, mut outside) = (Vec::new(), 0, 0);
    for (q, qd, state, raw) in chunks {
        let out =
            p.project(&NativeChunk { dim: 8, values: raw.clone() }, q, Some(qd), Some(state), None).expect("project");
        match out.outcome {
            Outcome::Fallback { .. } => fallbacks += 1,
            Outcome::Projected { .. } => outside += 1,
            Outcome::Unchanged => {}
        }
        times.push(out.micros / 1000.0);
    }
    (percentile(&mut times.clone(), 0.5), percentile(&mut times, 0.99), fallbacks, outside)
}
