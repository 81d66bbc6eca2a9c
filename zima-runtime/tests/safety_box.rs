//! The safety projection against a workspace box, through the public API with the Panda URDF
//! and a box of ±10 cm around a mid-range pose: a chunk aimed out of the box stops at its wall
//! (inside, and near it); an arm that starts outside its box is never taken farther out, and a
//! chunk that brings it back is followed back in.

use zima_core::embodiment::{Embodiment, NativeChunk};
use zima_embodiments::UrdfEmbodiment;

#[path = "common/boxed.rs"]
mod boxed;
use zima_runtime::safety::{Outcome, SafetyConfig, SafetyProjector, PULL_MARGIN, WORKSPACE_TOL};

const R: f64 = 0.1;
const H: usize = 24;

struct Setup {
    emb: UrdfEmbodiment,
    q0: Vec<f64>,
    p0: [f64; 3],
}

fn setup() -> Setup {
    let (emb, q0, p0) = boxed::boxed_panda(R);
    Setup { emb, q0, p0 }
}

impl Setup {
    fn tcp(&self, q: &[f64]) -> [f64; 3] {
        let kin = self.emb.kinematics().expect("kinematics");
        let p = kin.fk(&kin.chains()[0], q).expect("fk").p;
        [p.x, p.y, p.z]
    }

    /// How far `q`'s TCP lies outside the box (0 inside).
    fn outside(&self, q: &[f64]) -> f64 {
        let p = self.tcp(q);
        (0..3).map(|a| (self.p0[a] - R - p[a]).max(p[a] - self.p0[a] - R).max(0.0)).fold(0.0, f64::max)
    }

    /// A chunk from `from` moving joint `j` by `step` per control step.
    fn sweep(&self, from: &[f64], j: usize, step: f64) -> NativeChunk {
        let n = from.len();
        let mut values = Vec::with_capacity(H * n);
        for s in 1..=H {
            let mut q = from.to_vec();
            q[j] += step * s as f64;
            values.extend(q);
        }
        NativeChunk { dim: n, values }
    }

    fn projector(&self) -> SafetyProjector {
        SafetyProjector::for_embodiment(&self.emb, &SafetyConfig { dt: 1.0 / 15.0, ..Default::default() })
            .expect("projector")
    }
}

#[test]
fn a_chunk_aimed_out_of_the_box_stops_at_its_wall() {
    let s = setup();
    let mut p = s.projector();
    // the shoulder swings the TCP sideways, 1 rad over the chunk: far past the box
    let raw = s.sweep(&s.q0, 0, 0.04);
    assert!(s.outside(&raw.values[(H - 1) * 8..]) > 0.1, "the raw chunk leaves the box");
    let out = p.project(&raw, &s.q0, None, Some(&s.q0), None).expect("project");
    assert!(!matches!(out.outcome, Outcome::Fallback { .. }), "{:?}", out.outcome);
    let steps: Vec<&[f64]> = out.chunk.values.chunks(8).collect();
    for (k, q) in steps.iter().enumerate() {
        assert!(s.outside(q) <= WORKSPACE_TOL, "step {k}: {:.4} m outside", s.outside(q));
    }
    // it went as far as the wall allows (within the pull margin and the braking distance)
    let last = s.tcp(steps[H - 1]);
    let reach = (0..3).map(|a| (last[a] - s.p0[a]).abs()).fold(0.0, f64::max);
    assert!(reach >= R - PULL_MARGIN - 0.02, "stopped {reach:.3} m from the start, the wall is at {R}");
}

#[test]
fn an_arm_outside_its_box_is_never_taken_farther_out_and_may_come_back() {
    let s = setup();
    let mut q_out = s.q0.clone();
    q_out[0] += 0.35;
    let start_out = s.outside(&q_out);
    assert!(start_out > 0.02, "the start is outside the box ({start_out:.3} m)");
    // farther out: the chunk is kept no farther out than the start
    let mut p = s.projector();
    let raw = s.sweep(&q_out, 0, 0.03);
    let out = p.project(&raw, &q_out, None, Some(&q_out), None).expect("project");
    for (k, q) in out.chunk.values.chunks(8).enumerate() {
        assert!(
            s.outside(q) <= start_out + WORKSPACE_TOL,
            "step {k}: {:.4} m outside, start {start_out:.4}",
            s.outside(q)
        );
    }
    // back in: the chunk that returns to the start pose is followed into the box
    let mut p = s.projector();
    let n = q_out.len();
    let mut values = Vec::with_capacity(H * n);
    for k in 1..=H {
        let w = (k as f64 / 12.0).min(1.0);
        values.extend(q_out.iter().zip(&s.q0).map(|(a, b)| a + w * (b - a)));
    }
    let out = p.project(&NativeChunk { dim: n, values }, &q_out, None, Some(&q_out), None).expect("project");
    assert!(!matches!(out.outcome, Outcome::Fallback { .. }), "{:?}", out.outcome);
    let steps: Vec<&[f64]> = out.chunk.values.chunks(8).collect();
    for (k, w) in steps.windows(2).enumerate() {
        assert!(s.outside(w[1]) <= s.outside(w[0]).max(start_out) + WORKSPACE_TOL, "step {}", k + 1);
    }
    assert!(s.outside(steps[H - 1]) <= WORKSPACE_TOL, "ends {:.4} m outside", s.outside(steps[H - 1]));
}
