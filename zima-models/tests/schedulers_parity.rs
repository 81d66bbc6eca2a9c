//! Parity of `zima_models::schedulers` with diffusers (fixture written by
//! `zima-models/parity/scheduler_twin.py`).
//!
//! For every case the same fake model `v_i = −0.7 x_i + 0.3 σ + 0.5 sin(3 x_i) + 0.1 cos(0.37 i)`
//! is evaluated here (f64, rounded to f32 for the `SamplerRun` API) and every per-step sample is
//! compared with diffusers' (float64 samples, float32 σ's).
//!
//! Tolerances: σ grids and timesteps must match exactly (bit-for-bit f32, exact i64); samples
//! `|rust − diffusers| ≤ 1e-5 + 1e-5·|diffusers|` at every step (the Rust run stores its sample
//! in f32 and forms UniPC's coefficients in f64 where diffusers uses f32).

use safetensors::{Dtype, SafeTensors};
use zima_core::scheduler::Scheduler;
use zima_models::schedulers::sigmas::{
    flow_match_euler_sigmas, flow_match_euler_timesteps, unipc_flow_sigmas, unipc_flow_timesteps,
};
use zima_models::schedulers::{EulerScheduler, UniPcScheduler};

const FIXTURE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/schedulers_v1.safetensors");
const FIXTURE_VERSION: &str = "1";
const REGEN: &str = "regenerate with `python zima-models/parity/scheduler_twin.py \
                     zima-models/tests/fixtures/schedulers_v1.safetensors` (needs torch, diffusers, safetensors)";
const ATOL: f64 = 1e-5;
const RTOL: f64 = 1e-5;

struct Fixture {
    bytes: Vec<u8>,
}

impl Fixture {
    fn load() -> Fixture {
        let bytes = std::fs::read(FIXTURE).unwrap_or_else(|e| panic!("{FIXTURE}: {e}; {REGEN}"));
        let (_, meta) = SafeTensors::read_metadata(&bytes).unwrap_or_else(|e| panic!("{FIXTURE}: {e}; {REGEN}"));
        let meta = meta.metadata().clone().unwrap_or_default();
        let version = meta.get("version").cloned().unwrap_or_default();
        assert_eq!(version, FIXTURE_VERSION, "fixture version {version} != {FIXTURE_VERSION}: {REGEN}");
        eprintln!(
            "fixture {FIXTURE}: diffusers {}, torch {}",
            meta.get("diffusers").map_or("?", |s| s.as_str()),
            meta.get("torch").map_or("?", |s| s.as_str())
        );
        Fixture { bytes }
    }

    fn tensor(&self, key: &str) -> (Dtype, Vec<usize>, Vec<u8>) {
        let st = SafeTensors::deserialize(&self.bytes).unwrap_or_else(|e| panic!("{e}"));
        let t = st.tensor(key).unwrap_or_else(|e| panic!("{key}: {e}; {REGEN}"));
        (t.dtype(), t.shape().to_vec(), t.data().to_vec())
    }

    fn f32s(&self, key: &str) -> Vec<f32> {
        let (dt, _, data) = self.tensor(key);
        assert_eq!(dt, Dtype::F32, "{key}");
        data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
    }

    fn f64s(&self, key: &str) -> (Vec<usize>, Vec<f64>) {
        let (dt, shape, data) = self.tensor(key);
        assert_eq!(dt, Dtype::F64, "{key}");
        let v = data
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
            .collect();
        (shape, v)
    }

    fn i64s(&self, key: &str) -> Vec<i64> {
        let (dt, _, data) = self.tensor(key);
        assert_eq!(dt, Dtype::I64, "{key}");
        data.chunks_exact(8).map(|c| i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]])).collect()
    }
}

/// The twin's fake model, element-wise with the flat index `i`.
fn fake_model(x: &[f32], sigma: f32) -> Vec<f32> {
    x.iter()
        .enumerate()
        .map(|(i, &xi)| {
            let xi = xi as f64;
            let v = -0.7 * xi + 0.3 * sigma as f64 + 0.5 * (3.0 * xi).sin() + 0.1 * (0.37 * i as f64).cos();
            v as f32
        })
        .collect()
}

fn scheduler(kind: &str, shift: f64) -> Box<dyn Scheduler> {
    match kind {
        "euler" => Box::new(EulerScheduler::new(shift).unwrap_or_else(|e| panic!("{e}"))),
        _ => Box::new(UniPcScheduler::new(shift).unwrap_or_else(|e| panic!("{e}"))),
    }
}

/// `(name, steps, shift)` of the trajectory cases the twin writes for each scheduler.
const CASES: [(&str, usize, f64); 7] = [
    ("n2_s1", 2, 1.0),
    ("n2_s5", 2, 5.0),
    ("n8_s1", 8, 1.0),
    ("n8_s5", 8, 5.0),
    ("n8_s5_cube", 8, 5.0),
    ("n1_s5", 1, 5.0),
    ("n3_s3", 3, 3.0),
];

#[test]
fn sigma_grids_and_timesteps_match_diffusers_exactly() {
    let f = Fixture::load();
    let mut checked = 0;
    for steps in [1usize, 2, 4, 8, 50] {
        for shift in [1.0f64, 3.0, 5.0, 12.0] {
            let key = format!("sched/euler/n{steps}/s{shift}");
            assert_eq!(flow_match_euler_sigmas(steps, shift), f.f32s(&format!("{key}.sigmas")), "{key}");
            assert_eq!(flow_match_euler_timesteps(steps, shift), f.f32s(&format!("{key}.timesteps")), "{key}");
            assert_eq!(scheduler("euler", shift).sigmas(steps), f.f32s(&format!("{key}.sigmas")), "{key}");
            let key = format!("sched/unipc/n{steps}/s{shift}");
            assert_eq!(unipc_flow_sigmas(steps, shift), f.f32s(&format!("{key}.sigmas")), "{key}");
            assert_eq!(unipc_flow_timesteps(steps, shift), f.i64s(&format!("{key}.timesteps")), "{key}");
            assert_eq!(scheduler("unipc", shift).sigmas(steps), f.f32s(&format!("{key}.sigmas")), "{key}");
            checked += 2;
        }
    }
    eprintln!("{checked} σ grids and timestep arrays identical to diffusers");
}

#[test]
fn trajectories_match_diffusers() {
    let f = Fixture::load();
    let mut worst_overall = 0.0f64;
    for kind in ["euler", "unipc"] {
        for (name, steps, shift) in CASES {
            let key = format!("{kind}/{name}");
            let sched = scheduler(kind, shift);
            assert_eq!(sched.sigmas(steps), f.f32s(&format!("{key}.sigmas")), "{key} sigmas");
            let (shape, xs) = f.f64s(&format!("{key}.x"));
            let (vshape, vs) = f.f64s(&format!("{key}.v"));
            assert_eq!(shape[0], steps + 1, "{key}");
            assert_eq!(vshape[0], steps, "{key}");
            let n: usize = shape[1..].iter().product();
            let mut x: Vec<f32> = xs[..n].iter().map(|&v| v as f32).collect();
            let mut run = sched.start(steps).unwrap_or_else(|e| panic!("{e}"));
            let (mut worst_x, mut worst_v) = (0.0f64, 0.0f64);
            for k in 0..steps {
                let sigma = run.sigma().unwrap_or_else(|| panic!("{key}: run ended at step {k}"));
                let v = fake_model(&x, sigma);
                for (a, b) in v.iter().zip(&vs[k * n..(k + 1) * n]) {
                    worst_v = worst_v.max((*a as f64 - b).abs());
                }
                run.step(&v, &mut x).unwrap_or_else(|e| panic!("{key}: {e}"));
                let want = &xs[(k + 1) * n..(k + 2) * n];
                for (i, (a, b)) in x.iter().zip(want).enumerate() {
                    let err = (*a as f64 - b).abs();
                    worst_x = worst_x.max(err);
                    assert!(
                        err <= ATOL + RTOL * b.abs(),
                        "{key} step {k} element {i}: rust {a} vs diffusers {b} (|Δ| = {err:.3e})"
                    );
                }
            }
            assert!(run.sigma().is_none(), "{key}: run should be done");
            eprintln!("{key:>18}: max |Δx| = {worst_x:.2e} over {steps} steps, max |Δv| = {worst_v:.2e}");
            worst_overall = worst_overall.max(worst_x);
        }
    }
    eprintln!("max |Δx| over all cases: {worst_overall:.2e} (tolerance {ATOL:e} + {RTOL:e}·|x|)");
}
