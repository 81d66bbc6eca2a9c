//! Adversarial chunks through the full safety projection of every registered embodiment:
//! NaN/Inf entries, huge values, jumps, chunks aimed past the joint limits, oscillations against
//! the acceleration limits, and plain smooth chunks, from random reachable states (inside the
//! limits, moving at most as fast as they can still stop). Every output is checked against
//! every limit independently of the projector's own check, and every output that is not the
//! braking fallback against each arm's workspace box and floor (FK of the commanded joints),
//! widened, where the start is outside it, to the start and its braking path (the projector's
//! guarantee: never farther out than the arm already is or cannot avoid going).
//!
//! `ZIMA_ADVERSARIAL_CHUNKS` sets the number of chunks (default 100,000, split over the
//! robots; 1,000,000 for the full check). Ends with one JSON line:
//! `{"chunks", "box_checks", "violations", "non_finite", "refused", "worst_margin"}`, where `worst_margin` is
//! the smallest slack of any output against any limit, as a fraction of that limit (negative
//! would be a violation).

#[path = "common/adversarial.rs"]
mod adversarial;

use adversarial::{chunk, embodiments, start, Rng};
use zima_core::embodiment::{DimLimit, Embodiment, NativeChunk};
use zima_embodiments::kinematics::SplitMix;
use zima_runtime::safety::{Outcome, SafetyConfig, SafetyProjector, WORKSPACE_TOL};

/// Relative tolerance of the check (the projector's own).
const TOL: f64 = 1e-6;

#[derive(Default, Debug)]
struct Tally {
    chunks: usize,
    violations: usize,
    non_finite: usize,
    refused: usize,
    /// EEF coordinates checked against a workspace box.
    boxed: usize,
    /// Chains whose start was outside their box (checked against the widened box).
    outside_starts: usize,
    worst_margin: f64,
    worst: String,
}

impl Tally {
    fn slack(&mut self, s: f64, what: impl FnOnce() -> String) {
        if s < self.worst_margin {
            self.worst_margin = s;
            self.worst = what();
        }
        if s < -TOL {
            self.violations += 1;
        }
    }
}

/// Checks `out` (`[h, n]`) from `(q, qd)` against position, velocity and acceleration limits.
fn check(dims: &[DimLimit], q: &[f64], qd: &[f64], dt: f64, out: &[f64], name: &str, t: &mut Tally) {
    let n = dims.len();
    if out.iter().any(|v| !v.is_finite()) {
        t.non_finite += 1;
        return;
    }
    for (j, d) in dims.iter().enumerate() {
        let x = |h: isize| -> f64 {
            match h {
                -2 => q[j] - qd[j] * dt,
                -1 => q[j],
                h => out[h as usize * n + j],
            }
        };
        for h in 0..(out.len() / n) as isize {
            let p = x(h);
            if d.lower.is_finite() && d.upper.is_finite() {
                let span = (d.upper - d.lower).max(1e-9);
                t.slack(((p - d.lower).min(d.upper - p)) / span, || format!("{name} {} position {p}", d.name));
            }
            if d.velocity.is_finite() {
                let dv = (p - x(h - 1)).abs();
                t.slack(1.0 - dv / (d.velocity * dt), || format!("{name} {} velocity step {h}", d.name));
            }
            if d.acceleration.is_finite() {
                let da = (p - 2.0 * x(h - 1) + x(h - 2)).abs();
                t.slack(1.0 - da / (d.acceleration * dt * dt), || format!("{name} {} acceleration step {h}", d.name));
            }
        }
    }
}

/// Each workspace chain with its box and `(state index, command dim)` pairs of its joints.
type BoxChain = (String, zima_core::embodiment::Aabb, Vec<(usize, usize)>);

fn box_chains(emb: &dyn Embodiment) -> Vec<BoxChain> {
    let (Some(kin), limits, names) = (emb.kinematics(), emb.limits(), emb.state_names()) else { return vec![] };
    limits
        .workspace
        .iter()
        .filter_map(|(c, b)| {
            let joints = kin
                .chain_joints(c)?
                .into_iter()
                .filter_map(|si| Some((si, limits.dims.iter().position(|d| Some(&d.name) == names.get(si))?)))
                .collect();
            Some((c.clone(), *b, joints))
        })
        .collect()
}

/// The TCP of `chain` at the command step `step` (FK of the commanded joints, the rest of the
/// state as measured).
fn tcp(
    kin: &dyn zima_core::embodiment::Kinematics,
    c: &str,
    joints: &[(usize, usize)],
    state: &[f64],
    step: &[f64],
) -> Option<[f64; 3]> {
    let mut full = state.to_vec();
    for &(si, ci) in joints {
        full[si] = step[ci];
    }
    kin.fk(c, &full).ok().map(|p| [p.p[0], p.p[1], p.p[2]])
}

/// Checks every step of `out` against every chain's workspace box, the projector's own
/// tolerance allowed. Where the start is outside a box (moved there, or carried past a wall),
/// that box is first widened to the start and to where braking from the measured velocity
/// (`brake`, [`SafetyProjector::decelerate`]) carries the arm: it may stay there or come back,
/// never go farther out. Starts inside their box are checked against the box itself.
fn check_box(
    emb: &dyn Embodiment,
    chains: &[BoxChain],
    state: &[f64],
    brake: &[f64],
    out: &[f64],
    n: usize,
    t: &mut Tally,
) {
    let Some(kin) = emb.kinematics() else { return };
    let mut boxes: Vec<zima_core::embodiment::Aabb> = chains.iter().map(|c| c.1).collect();
    for ((c, _, joints), b) in chains.iter().zip(&mut boxes) {
        let Some(p) = tcp(kin, c, joints, state, &state[..n]) else { continue };
        if (0..3).all(|a| p[a] >= b.min[a] - WORKSPACE_TOL && p[a] <= b.max[a] + WORKSPACE_TOL) {
            continue;
        }
        t.outside_starts += 1;
        for p in std::iter::once(Some(p)).chain(brake.chunks(n.max(1)).map(|s| tcp(kin, c, joints, state, s))).flatten()
        {
            for (a, v) in p.into_iter().enumerate() {
                b.min[a] = b.min[a].min(v);
                b.max[a] = b.max[a].max(v);
            }
        }
    }
    for s in 0..out.len() / n.max(1) {
        for ((c, _, joints), b) in chains.iter().zip(&boxes) {
            let Some(p) = tcp(kin, c, joints, state, &out[s * n..(s + 1) * n]) else {
                t.violations += 1;
                continue;
            };
            for (a, v) in p.into_iter().enumerate() {
                let slack = (v - b.min[a]).min(b.max[a] - v) + WORKSPACE_TOL;
                t.slack(slack / (b.max[a] - b.min[a]).max(1e-9), || {
                    format!("{} {c} EEF axis {a} at {v:.4} step {s}", emb.name())
                });
                t.boxed += 1;
            }
        }
    }
}

#[test]
fn adversarial_chunks_never_leave_the_limits() {
    let total: usize = std::env::var("ZIMA_ADVERSARIAL_CHUNKS").ok().and_then(|v| v.parse().ok()).unwrap_or(100_000);
    let robots = embodiments();
    assert!(robots.len() >= 5, "only {} embodiments built", robots.len());
    // one thread per robot (the projector is per robot); at most two at a time
    let run = |r: usize, emb: &dyn Embodiment| -> Tally {
        let t0 = std::time::Instant::now();
        let dims = emb.limits().dims;
        let dt = 1.0 / emb.control_rate_hz();
        let mut p =
            SafetyProjector::for_embodiment(emb, &SafetyConfig { dt, ..Default::default() }).expect("projector");
        let chains = box_chains(emb);
        let mut rng = Rng(SplitMix(0xada5 + r as u64));
        let mut t = Tally { worst_margin: f64::INFINITY, ..Default::default() };
        let per = total / robots.len() + usize::from(r < total % robots.len());
        for _ in 0..per {
            let (q, qd) = start(&dims, &mut rng);
            let h = 8 + rng.pick(25);
            let raw = NativeChunk { dim: dims.len(), values: chunk(&dims, &q, h, &mut rng) };
            t.chunks += 1;
            match p.project(&raw, &q, Some(&qd), Some(&q), None) {
                Ok(out) => {
                    check(&dims, &q, &qd, dt, &out.chunk.values, emb.name(), &mut t);
                    // braking to a hold is the answer where no chunk inside the box exists
                    if !matches!(out.outcome, Outcome::Fallback { .. }) {
                        let brake = p.decelerate(&q, &qd, h);
                        check_box(emb, &chains, &q, &brake, &out.chunk.values, dims.len(), &mut t);
                    }
                }
                Err(_) => t.refused += 1,
            }
        }
        println!(
            "{}: {} chunks in {:.1} s, {} EEF coordinates checked against a box ({} chains starting outside theirs), {} violations, {} non-finite, {} refused, worst margin {:.3e} ({})",
            emb.name(),
            t.chunks,
            t0.elapsed().as_secs_f64(),
            t.boxed,
            t.outside_starts,
            t.violations,
            t.non_finite,
            t.refused,
            t.worst_margin,
            t.worst
        );
        t
    };
    let mut tallies = Vec::new();
    for pair in robots.chunks(2).enumerate() {
        let (k, group) = pair;
        std::thread::scope(|s| {
            let handles: Vec<_> =
                group.iter().enumerate().map(|(i, emb)| s.spawn(move || run(2 * k + i, emb.as_ref()))).collect();
            tallies.extend(handles.into_iter().map(|h| h.join().expect("robot thread")));
        });
    }
    let mut all = Tally { worst_margin: f64::INFINITY, ..Default::default() };
    for t in tallies {
        all.chunks += t.chunks;
        all.violations += t.violations;
        all.non_finite += t.non_finite;
        all.refused += t.refused;
        all.boxed += t.boxed;
        if t.worst_margin < all.worst_margin {
            all.worst_margin = t.worst_margin;
            all.worst = t.worst;
        }
    }
    println!(
        "{{\"chunks\": {}, \"box_checks\": {}, \"violations\": {}, \"non_finite\": {}, \"refused\": {}, \"worst_margin\": {:.3e}}}",
        all.chunks, all.boxed, all.violations, all.non_finite, all.refused, all.worst_margin
    );
    assert!(all.boxed > 0, "no output was checked against a workspace box");
    assert_eq!(all.non_finite, 0, "non-finite commands");
    assert_eq!(all.violations, 0, "limit violations; worst: {} ({:.3e})", all.worst, all.worst_margin);
    assert_eq!(all.refused, 0, "reachable starts must always get a safe chunk");
}

/// The dual arm's hardest chunks need coupled solves of 272 variables: a projection that spends
/// its coupled work (`COUPLED_WORK`) without an answer brakes to a hold, inside every limit,
/// and gives the same output every time (the budget counts iterations, not time).
#[test]
fn a_projection_that_spends_its_coupled_work_brakes_to_a_hold() {
    let emb = embodiments().into_iter().find(|e| e.name() == "franka_dual").expect("franka_dual");
    let dims = emb.limits().dims;
    let dt = 1.0 / emb.control_rate_hz();
    let config = SafetyConfig { dt, ..Default::default() };
    let mut p = SafetyProjector::for_embodiment(emb.as_ref(), &config).expect("projector");
    let mut rng = Rng(SplitMix(0xc0de));
    let mut spent = 0;
    for _ in 0..3000 {
        let (q, qd) = start(&dims, &mut rng);
        let raw = NativeChunk { dim: dims.len(), values: chunk(&dims, &q, 17, &mut rng) };
        let out = p.project(&raw, &q, Some(&qd), Some(&q), None).expect("projection");
        let Outcome::Fallback { event } = &out.outcome else { continue };
        if !format!("{event:?}").contains("budget") {
            continue;
        }
        spent += 1;
        assert_eq!(out.chunk.values, p.decelerate(&q, &qd, 17), "not the braking fallback");
        let mut t = Tally { worst_margin: f64::INFINITY, ..Default::default() };
        check(&dims, &q, &qd, dt, &out.chunk.values, emb.name(), &mut t);
        assert_eq!((t.violations, t.non_finite), (0, 0), "{}", t.worst);
        let mut fresh = SafetyProjector::for_embodiment(emb.as_ref(), &config).expect("projector");
        let again = fresh.project(&raw, &q, Some(&qd), Some(&q), None).expect("projection");
        assert_eq!(again.chunk.values, out.chunk.values, "the same chunk projected differently");
        if spent == 3 {
            break;
        }
    }
    assert!(spent > 0, "no chunk spent the coupled work budget");
}
