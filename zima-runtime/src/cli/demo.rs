//! `zima demo`: the main job on the built-in default.
//!
//! The demo is the whole pipeline — data → statistics → stage I → II → III → DMD → closed-loop
//! evaluation — and grows as the crates that own each stage land. Every stage it runs is real
//! and prints what it measured; stages whose crates are not built yet are listed as such.
//!
//! Today it runs the data side on the built-in DROID Franka: scripted smooth joint-space
//! trajectories within the robot's limits are encoded into the unified 100-D layout (FK gives
//! the end-effector pose), cut into 24-step chunk-relative action chunks, the normaliser is
//! fitted over them and saved, and every chunk is pushed back through normalise → denormalise →
//! decode to native joints to measure the round-trip error.

use anyhow::Context;
use serde_json::json;
use std::path::{Path, PathBuf};
use zima_core::config::PipelineConfig;
use zima_core::embodiment::{Embodiment, NativeChunk};
use zima_core::normalizer::{FitConfig, NormalizerFitter};
use zima_core::plugin::{BuildContext, Registry};
use zima_core::vectors::DEFAULT_HORIZON;

/// The built-in default pipeline of the demo.
pub const DEFAULT_CONFIG: &str = include_str!("../../../configs/demo.toml");

/// Options of `zima demo`.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    /// A much shorter run (CI).
    pub smoke: bool,
    /// Where the run folder goes.
    pub out: PathBuf,
    /// Seed of the scripted data.
    pub seed: u64,
}

/// Stages of the full demo that are not part of this build yet, with the issue that adds them.
const PENDING: [(&str, &str); 6] = [
    ("tokenizer", "video autoencoder training (training issue)"),
    ("stage_1", "video pre-training of the Slow DiT (models + training issues)"),
    ("stage_2", "video-action mid-training (training issue)"),
    ("stage_3", "target-robot post-training: Slow, then Fast (training issue)"),
    ("dmd", "8→2 step distillation (training issue)"),
    ("eval", "closed-loop evaluation in the tabletop simulator (demo issue)"),
];

struct Lcg(u64);

impl Lcg {
    fn uniform(&mut self) -> f64 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((self.0 >> 11) as f64 + 0.5) / ((1u64 << 53) as f64)
    }
}

/// A smooth joint trajectory: per joint a sum of two sinusoids inside 80% of the limits.
fn trajectory(emb: &dyn Embodiment, steps: usize, rng: &mut Lcg) -> Vec<Vec<f64>> {
    let lim = emb.limits();
    let params: Vec<_> = lim
        .dims
        .iter()
        .map(|d| {
            let mid = 0.5 * (d.lower + d.upper);
            let half = 0.4 * (d.upper - d.lower);
            let (a, f1, f2, p1, p2) = (rng.uniform(), rng.uniform(), rng.uniform(), rng.uniform(), rng.uniform());
            (mid, half, a, 0.02 + 0.05 * f1, 0.05 + 0.1 * f2, std::f64::consts::TAU * p1, std::f64::consts::TAU * p2)
        })
        .collect();
    (0..steps)
        .map(|t| {
            let t = t as f64;
            params
                .iter()
                .map(|&(mid, half, a, f1, f2, p1, p2)| {
                    mid + half * (a * (f1 * t + p1).sin() + (1.0 - a) * (f2 * t + p2).sin())
                })
                .collect()
        })
        .collect()
}

/// Runs the demo and returns its summary (also printed as the last JSON line by the CLI).
pub fn run(registry: &Registry, opts: &DemoOptions) -> anyhow::Result<serde_json::Value> {
    let cfg = PipelineConfig::from_str_named(DEFAULT_CONFIG, "<built-in configs/demo.toml>")?;
    let params = cfg.require("embodiment", "the robot of the demo")?;
    let emb = registry.build::<dyn Embodiment>(&params, &BuildContext::default())?;
    let name = emb.name().to_string();
    let (episodes, length) = if opts.smoke { (4, 120) } else { (64, 600) };
    let h = DEFAULT_HORIZON;
    crate::say!("zima demo: embodiment '{name}' ({} active coordinates), {episodes} scripted episodes × {length} steps", emb.mask().count());

    // Data: native trajectories → (anchor state, native chunk) pairs.
    let mut rng = Lcg(opts.seed);
    let mut samples = Vec::new();
    for _ in 0..episodes {
        let traj = trajectory(emb.as_ref(), length, &mut rng);
        for start in (0..length - h).step_by(h / 2) {
            let chunk: Vec<f64> = traj[start + 1..start + 1 + h].iter().flatten().copied().collect();
            samples.push((traj[start].clone(), NativeChunk { dim: traj[start].len(), values: chunk }));
        }
    }

    // Statistics over states and chunk-relative actions.
    let mut fitter = NormalizerFitter::new(&name, FitConfig::default())?;
    let mut relative = Vec::with_capacity(samples.len());
    for (q0, chunk) in &samples {
        let state = emb.encode_state(q0)?;
        let rel = emb.encode_actions_relative(chunk, q0)?;
        fitter.observe_state(&state);
        fitter.observe_chunk(&rel);
        relative.push(rel);
    }
    let norm = fitter.finish()?;
    let run_dir = opts.out.join("demo");
    let norm_path = run_dir.join("normalizer.json");
    norm.save(&norm_path).with_context(|| format!("writing {}", norm_path.display()))?;

    // Round trip: normalise → denormalise → compose with the state → native joints.
    let mut max_err: f64 = 0.0;
    let mut in_range = 0usize;
    let mut total = 0usize;
    for ((q0, chunk), rel) in samples.iter().zip(&relative) {
        let mut n = rel.clone();
        norm.normalize_chunk(&mut n);
        for i in norm.action.scaled.indices() {
            for step in 0..n.horizon() {
                total += 1;
                if n.step(step)[i].abs() <= 1.0 {
                    in_range += 1;
                }
            }
        }
        norm.denormalize_chunk(&mut n);
        let back = emb.decode_actions_relative(&n, q0)?;
        for (a, b) in back.values.iter().zip(&chunk.values) {
            max_err = max_err.max((a - b).abs());
        }
    }
    let frac = in_range as f64 / total.max(1) as f64;
    crate::say!("  data+stats: {} chunks of {h} steps; normaliser → {}", samples.len(), norm_path.display());
    crate::say!("  normalised action values inside [-1, 1]: {:.2}% (1st/99th percentile bounds)", 100.0 * frac);
    crate::say!("  native → 100-D → relative → normalised → native round trip: max |error| = {max_err:.3e}");
    crate::say!("  not in this build yet:");
    for (stage, what) in PENDING {
        crate::say!("    {stage}: {what}");
    }
    Ok(json!({
        "embodiment": name,
        "chunks": samples.len(),
        "normalizer": path_str(&norm_path),
        "fraction_in_unit_range": frac,
        "round_trip_max_abs_error": max_err,
        "stages_run": ["data", "stats"],
        "stages_pending": PENDING.iter().map(|(s, _)| *s).collect::<Vec<_>>(),
    }))
}

fn path_str(p: &Path) -> String {
    p.display().to_string()
}
