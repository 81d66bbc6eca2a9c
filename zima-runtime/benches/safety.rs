//! Safety projection timing: a 24×7 chunk that violates its limits, projected by the separable
//! per-joint QPs (the default) against the single coupled QP measured in the same run.
//!
//! `cargo bench -p zima-runtime --bench safety`

use std::time::Instant;
use zima_core::embodiment::{DimLimit, Limits, NativeChunk};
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
    println!("{{\"qp_p50_ms\": {as50:.4}, \"qp_p99_ms\": {as99:.4}, \"clarabel_coupled_p99_ms\": {cpl99:.4}, \"clarabel_separable_p99_ms\": {sep99:.4}}}");
}
