//! FK + Jacobian of the Panda 7-DoF chain, per call, with a same-run baseline: a naive FK that
//! rebuilds every joint's 4×4 homogeneous matrix (origin from xyz/rpy and the joint rotation)
//! on each call and multiplies them, as a first implementation would.
//!
//! Run: `cargo bench -p zima-embodiments --bench kinematics`. Prints the median of 15 batches.
use nalgebra::{Matrix4, Rotation3, Unit, Vector3};
use std::hint::black_box;
use std::time::Instant;
use zima_embodiments::kinematics::SplitMix;
use zima_embodiments::{Chain, RobotDescriptor};

fn median_ns(mut f: impl FnMut() -> f64, iters: usize) -> f64 {
    let mut v: Vec<f64> = (0..15)
        .map(|_| {
            let t = Instant::now();
            let mut acc = 0.0;
            for _ in 0..iters {
                acc += f();
            }
            black_box(acc);
            t.elapsed().as_nanos() as f64 / iters as f64
        })
        .collect();
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// One joint of the naive chain: xyz, rpy, axis, movable.
type NaiveJoint = ([f64; 3], [f64; 3], Vector3<f64>, bool);

struct Naive {
    joints: Vec<NaiveJoint>,
}

impl Naive {
    fn fk(&self, q: &[f64]) -> Matrix4<f64> {
        let mut t = Matrix4::identity();
        let mut k = 0;
        for (xyz, rpy, axis, movable) in &self.joints {
            let mut o = Rotation3::from_euler_angles(rpy[0], rpy[1], rpy[2]).to_homogeneous();
            o[(0, 3)] = xyz[0];
            o[(1, 3)] = xyz[1];
            o[(2, 3)] = xyz[2];
            t *= o;
            if *movable {
                t *= Rotation3::from_axis_angle(&Unit::new_normalize(*axis), q[k]).to_homogeneous();
                k += 1;
            }
        }
        t
    }
}

fn main() {
    let d = RobotDescriptor::from_urdf_str(include_str!("../robots/panda.urdf")).expect("panda");
    let chain = Chain::new(&d, "left_arm", "panda_link0", "panda_grasptarget").expect("chain");
    assert_eq!(chain.dof(), 7);
    let path = d.path(d.link("panda_link0").expect("l0"), d.link("panda_grasptarget").expect("tip")).expect("path");
    let naive = Naive {
        joints: path
            .iter()
            .map(|&j| {
                let jt = &d.joints[j];
                let t = jt.origin.translation.vector;
                let (r, p, y) = jt.origin.rotation.euler_angles();
                ([t.x, t.y, t.z], [r, p, y], jt.axis.into_inner(), jt.kind.is_movable())
            })
            .collect(),
    };
    let mut rng = SplitMix(9);
    let qs: Vec<Vec<f64>> = (0..64).map(|_| (0..7).map(|_| rng.range(-1.5, 1.5)).collect()).collect();
    // Same result check.
    for q in &qs {
        let a = chain.fk(q).expect("fk").to_homogeneous();
        assert!((a - naive.fk(q)).abs().max() < 1e-12);
    }
    let iters = 200_000;
    let mut i = 0;
    let fk = median_ns(
        || {
            i = (i + 1) & 63;
            chain.fk_unchecked(&qs[i]).translation.x
        },
        iters,
    );
    let mut jac = [0.0; 42];
    let fkj = median_ns(
        || {
            i = (i + 1) & 63;
            chain.fk_jacobian_into(&qs[i], &mut jac).map(|t| t.translation.x + jac[5]).unwrap_or(0.0)
        },
        iters,
    );
    let base = median_ns(
        || {
            i = (i + 1) & 63;
            naive.fk(&qs[i])[(0, 3)]
        },
        iters,
    );
    println!("panda 7-DoF chain (median of 15 batches × {iters} calls):");
    println!("  FK                      {:7.3} µs/call", fk / 1e3);
    println!("  FK + Jacobian (one pass){:7.3} µs/call   (target ≤ 3 µs; k crate: 2.6 + 1.4 µs)", fkj / 1e3);
    println!("  baseline naive 4×4 FK   {:7.3} µs/call   → FK speed-up ×{:.1}", base / 1e3, base / fk);
}
