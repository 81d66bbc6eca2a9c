//! Jacobian vs finite differences of FK, and the IK round trip (random reachable pose → IK →
//! FK within 1e-4 m / 1e-4 rad) for every arm chain of the fixture and built-in robots.

use zima_embodiments::kinematics::{pose_error, Chain, IkOptions, SplitMix};
use zima_embodiments::mapping::SlotMapping;
use zima_embodiments::RobotDescriptor;

fn chains() -> Vec<(String, Chain)> {
    let dir = env!("CARGO_MANIFEST_DIR");
    let mut out = Vec::new();
    for robot in ["panda", "fetch", "so100", "franka_dual", "mobile_bimanual"] {
        let text = std::fs::read_to_string(format!("{dir}/robots/{robot}.urdf")).expect("urdf");
        let d = RobotDescriptor::from_urdf_str(&text).expect("parse");
        let m = SlotMapping::resolve(&d, None).expect("map");
        for a in &m.arms {
            let c = Chain::new(&d, a.side.arm().name(), &d.links[a.base_link].name, &d.links[a.tip_link].name)
                .expect("chain");
            out.push((format!("{robot}/{}", c.name), c));
        }
    }
    out
}

fn random_q(c: &Chain, rng: &mut SplitMix) -> Vec<f64> {
    let (lo, hi) = c.limits();
    lo.iter().zip(hi).map(|(&l, &h)| rng.range(l.max(-3.0), h.min(3.0))).collect()
}

#[test]
fn jacobian_matches_finite_differences() {
    let mut rng = SplitMix(1);
    for (name, c) in chains() {
        for _ in 0..20 {
            let q = random_q(&c, &mut rng);
            let j = c.jacobian(&q).expect("jac");
            let n = c.dof();
            let h = 1e-6;
            for k in 0..n {
                let (mut qp, mut qm) = (q.clone(), q.clone());
                qp[k] += h;
                qm[k] -= h;
                let (tp, tm) = (c.fk(&qp).expect("fk"), c.fk(&qm).expect("fk"));
                let lin = (tp.translation.vector - tm.translation.vector) / (2.0 * h);
                let r = (tp.rotation * tm.rotation.inverse()).to_rotation_matrix().into_inner();
                let ang = nalgebra::Vector3::new(r[(2, 1)] - r[(1, 2)], r[(0, 2)] - r[(2, 0)], r[(1, 0)] - r[(0, 1)])
                    / (4.0 * h);
                for row in 0..3 {
                    assert!((j[row * n + k] - lin[row]).abs() < 1e-6, "{name} linear row {row} col {k}");
                    assert!((j[(row + 3) * n + k] - ang[row]).abs() < 1e-6, "{name} angular row {row} col {k}");
                }
            }
        }
    }
}

#[test]
fn ik_round_trip() {
    let mut rng = SplitMix(2);
    let opts = IkOptions::default();
    for (name, c) in chains() {
        let (mut solved, trials) = (0, 25);
        let mut worst: (f64, f64) = (0.0, 0.0);
        for _ in 0..trials {
            let q_true = random_q(&c, &mut rng);
            let target = c.fk(&q_true).expect("fk");
            // Seed: a perturbation of the true configuration (what a decoder has: the current
            // state), plus the solver's own restarts.
            let seed: Vec<f64> = q_true.iter().map(|x| x + rng.range(-0.3, 0.3)).collect();
            match c.ik(&target, &seed, None, &opts) {
                Ok(q) => {
                    let (ep, er) = pose_error(&target, &c.fk(&q).expect("fk"));
                    assert!(ep < 1e-4 && er < 1e-4, "{name}: {ep} m {er} rad");
                    worst = (worst.0.max(ep), worst.1.max(er));
                    solved += 1;
                }
                Err(e) => println!("{name}: {e}"),
            }
        }
        println!("{name}: {solved}/{trials} solved, worst {:.1e} m / {:.1e} rad", worst.0, worst.1);
        assert_eq!(solved, trials, "{name}: every reachable pose must be solved");
    }
}

#[test]
fn ik_from_a_far_seed() {
    // From the zero/clamped seed (no knowledge of the current state) the restarts must still
    // reach almost every reachable Panda pose. Joint limits make some poses hard to reach from
    // far away; 32 restarts here (the default 8 suffices when seeded near the solution).
    let (_, c) = chains().into_iter().next().expect("panda");
    let mut rng = SplitMix(3);
    let mut ok = 0;
    for _ in 0..20 {
        let target = c.fk(&random_q(&c, &mut rng)).expect("fk");
        let opts = IkOptions { restarts: 32, ..IkOptions::default() };
        if c.ik(&target, &vec![0.0; c.dof()], None, &opts).is_ok() {
            ok += 1;
        }
    }
    println!("far seeds: {ok}/20");
    assert!(ok >= 18, "{ok}/20");
}
