//! Adversarial chunks for the safety projection, shared by `adversarial_chunks.rs` and the
//! `control_loop` bench: every registered embodiment, reachable starts, and chunks that are
//! NaN/Inf, huge, jumping, aimed past the limits, oscillating, random or smooth.
#![allow(dead_code, clippy::expect_used)]

use zima_core::embodiment::{DimLimit, Embodiment};
use zima_embodiments::kinematics::SplitMix;

/// Every registered embodiment that builds without settings.
pub fn embodiments() -> Vec<Box<dyn Embodiment>> {
    let reg = zima_runtime::core_registry().expect("registry");
    let mut out = Vec::new();
    for name in reg.names::<dyn Embodiment>() {
        let text = format!("[pipeline]\nname = \"adversarial\"\n\n[embodiment]\ncomponent = \"{name}\"\n");
        let cfg = zima_core::config::PipelineConfig::from_str_named(&text, "adversarial.toml").expect("config");
        match reg.build_pipeline(&cfg) {
            Ok(p) => out.extend(p.embodiment),
            Err(e) => eprintln!("{name}: not built without settings ({e})"),
        }
    }
    out
}

/// A uniform generator over [`SplitMix`].
pub struct Rng(pub SplitMix);

impl Rng {
    /// Uniform in [0, 1).
    pub fn u(&mut self) -> f64 {
        (self.0.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    /// Uniform in 0..n.
    pub fn pick(&mut self, n: usize) -> usize {
        (self.0.next_u64() % n.max(1) as u64) as usize
    }
}

/// A reachable start: inside the limits, with a velocity the joint can still stop from.
pub fn start(dims: &[DimLimit], rng: &mut Rng) -> (Vec<f64>, Vec<f64>) {
    let mut q = Vec::new();
    let mut qd = Vec::new();
    for d in dims {
        let (lo, hi) = (d.lower.max(-10.0), d.upper.min(10.0));
        let x = lo + (0.02 + 0.96 * rng.u()) * (hi - lo);
        let mut v = (rng.u() * 2.0 - 1.0) * d.velocity.min(1e3);
        let room = if v > 0.0 { hi - x } else { x - lo };
        let stop = v * v / (2.0 * d.acceleration);
        if stop > 0.5 * room {
            v *= (0.5 * room / stop).sqrt();
        }
        q.push(x);
        qd.push(v);
    }
    (q, qd)
}

/// One adversarial chunk of `h` steps from `q`.
pub fn chunk(dims: &[DimLimit], q: &[f64], h: usize, rng: &mut Rng) -> Vec<f64> {
    let kind = rng.pick(KINDS.len());
    chunk_of_kind(dims, q, h, kind, rng)
}

/// The kinds of [`chunk`], by index.
pub const KINDS: [&str; 7] = ["nan_inf", "huge", "jump", "past_limits", "oscillating", "random", "smooth"];

/// One chunk of kind `KINDS[kind]` (see [`chunk`]).
pub fn chunk_of_kind(dims: &[DimLimit], q: &[f64], h: usize, kind: usize, rng: &mut Rng) -> Vec<f64> {
    let n = dims.len();
    let mut v = Vec::with_capacity(h * n);
    for step in 0..h {
        for (j, d) in dims.iter().enumerate() {
            let span = (d.upper.min(10.0) - d.lower.max(-10.0)).max(1e-3);
            let smooth = q[j] + (step as f64 + 1.0) * 0.3 * d.velocity.min(10.0) / 15.0 * (rng.u() - 0.3);
            v.push(match kind {
                0 if rng.u() < 0.2 => [f64::NAN, f64::INFINITY, f64::NEG_INFINITY][rng.pick(3)],
                1 => [1e9, -1e9, 1e300, -1e300, f64::MAX][rng.pick(5)],
                2 => q[j] + if step >= h / 3 { [-1.0, 1.0][rng.pick(2)] * 3.0 * span } else { 0.0 },
                3 => {
                    if rng.u() < 0.5 {
                        d.upper + 0.5 * span
                    } else {
                        d.lower - 0.5 * span
                    }
                }
                4 => q[j] + if step % 2 == 0 { 0.2 } else { -0.2 } * span,
                5 => q[j] + (rng.u() * 2.0 - 1.0) * 2.0 * span,
                _ => smooth,
            });
        }
    }
    v
}
