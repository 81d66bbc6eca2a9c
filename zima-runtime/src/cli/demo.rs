//! `zima demo`: the main job on the built-in default.
//!
//! The demo is the whole pipeline — data → statistics → stage I → II → III → DMD → closed-loop
//! evaluation — and grows as the crates that own each stage land. Every stage it runs is real
//! and prints what it measured; stages whose crates are not built yet are listed as such.
//!
//! Today it runs the data side on the built-in tabletop simulator with the DROID Franka: the
//! scripted experts of the seen tasks are recorded as MCAP episodes (`runs/demo/data/`), the
//! episodes are read back by the dataset reader, the normaliser is fitted over their states and
//! 24-step chunk-relative action chunks and saved, and every chunk is pushed back through
//! normalise → denormalise → decode to native joints to measure the round-trip error.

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

/// Runs the demo and returns its summary (also printed as the last JSON line by the CLI).
pub fn run(registry: &Registry, opts: &DemoOptions) -> anyhow::Result<serde_json::Value> {
    let cfg = PipelineConfig::from_str_named(DEFAULT_CONFIG, "<built-in configs/demo.toml>")?;
    let params = cfg.require("embodiment", "the robot of the demo")?;
    let emb = registry.build::<dyn Embodiment>(&params, &BuildContext::default())?;
    let name = emb.name().to_string();
    let all_tasks = zima_sim_tabletop::tasks::seen();
    // Smoke: one short and one long task kind; full: every seen task.
    let smoke: Vec<_> = ["reach/", "pick_place/"]
        .iter()
        .filter_map(|kind| all_tasks.iter().find(|t| t.name.starts_with(kind)).cloned())
        .collect();
    let (tasks, n_seeds) = if opts.smoke { (smoke, 2) } else { (all_tasks.clone(), 8) };
    let seeds = opts.seed..opts.seed + n_seeds;
    let h = DEFAULT_HORIZON;
    let run_dir = opts.out.join("demo");
    let data_dir = run_dir.join("data");
    crate::say!(
        "zima demo: embodiment '{name}' ({} active coordinates); data: {} seen tasks × {} seeds of scripted experts in the tabletop simulator",
        emb.mask().count(),
        tasks.len(),
        seeds.end - seeds.start
    );
    let t0 = std::time::Instant::now();
    let data = crate::datagen::generate(&tasks, seeds, &data_dir, zima_sim_tabletop::SimConfig::default())?;
    crate::say!(
        "  data: {} episodes ({} expert successes), {} steps, 3 views each, {} MCAP files in {:.1} s → {}",
        data.episodes,
        data.successes,
        data.steps,
        data.files.len(),
        t0.elapsed().as_secs_f64(),
        data_dir.display()
    );

    // Read the episodes back and cut them into (anchor state, native chunk) pairs.
    let topics = zima_train::data::TopicMap::default();
    let mut samples = Vec::new();
    for f in &data.files {
        let set = zima_train::data::load_episodes(f, &topics)?;
        for ep in &set.episodes {
            let n = ep.joints.names.len();
            let states: Vec<&[f64]> = ep.joints.positions.chunks(n).collect();
            let d = ep.actions.dim;
            let actions: Vec<&[f64]> = ep.actions.values.chunks(d).collect();
            if states.len() <= h || actions.len() < states.len() {
                continue;
            }
            for start in (0..states.len() - h).step_by(h / 2) {
                let chunk: Vec<f64> = actions[start..start + h].iter().flat_map(|a| a.iter().copied()).collect();
                samples.push((states[start].to_vec(), NativeChunk { dim: d, values: chunk }));
            }
        }
    }
    anyhow::ensure!(!samples.is_empty(), "no episode was long enough for a {h}-step chunk");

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
    crate::say!("  stats: {} chunks of {h} steps read back from MCAP; normaliser → {}", samples.len(), norm_path.display());
    crate::say!("  normalised action values inside [-1, 1]: {:.2}% (1st/99th percentile bounds)", 100.0 * frac);
    crate::say!("  native → 100-D → relative → normalised → native round trip: max |error| = {max_err:.3e}");
    crate::say!("  not in this build yet:");
    for (stage, what) in PENDING {
        crate::say!("    {stage}: {what}");
    }
    Ok(json!({
        "embodiment": name,
        "episodes": data.episodes,
        "expert_successes": data.successes,
        "data_files": data.files.len(),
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
