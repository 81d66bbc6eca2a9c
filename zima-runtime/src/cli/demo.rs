//! `zima demo`: the main job on the built-in default.
//!
//! The whole pipeline on the built-in tabletop simulator with the DROID Franka, in one run
//! folder (`runs/demo/`): data → statistics → the tokenizer (causal VAE) → stage I → II → III
//! (Slow, then Fast) → DMD of the Slow, then of the Fast head reading the distilled Slow's
//! per-step guidance → closed-loop evaluation through the asynchronous runtime with the safety
//! projection on.
//!
//! * **data** — the scripted experts of the seen tasks recorded as MCAP episodes
//!   (`data/`), and a video-only set of the same motions without states/actions
//!   (`data_video/`, the stage-I "human video");
//! * **stats** — the normaliser over states and chunk-relative actions (with a round-trip check);
//! * **stages** — each stage is an ordinary `zima train` config written into the run folder
//!   (`stage*.toml`) and run by the same code, so it can be re-run or edited by hand; a stage
//!   resumes from its last checkpoint, a finished stage is skipped;
//! * **eval** — per-task success on the seen and the unseen split for the Slow-only baseline,
//!   Slow + Fast (8 steps), the distilled policy (2 steps) and a random policy.
//!
//! The tokenizer is the causal VAE trained by the demo's first stage (`tokenizer/`, on the robot
//! and the video-only clips) and named by every later stage; the text encoder is the byte
//! encoder with random weights (a fixed feature map of the instruction).

use anyhow::Context;
use serde_json::json;
use std::path::{Path, PathBuf};
use zima_core::config::PipelineConfig;
use zima_core::embodiment::{Embodiment, NativeChunk};
use zima_core::normalizer::{FitConfig, NormalizerFitter};
use zima_core::plugin::{BuildContext, Registry};
use zima_core::vectors::DEFAULT_HORIZON;

/// Control ticks between chunk starts in the demo's closed loop (the execution horizon; see
/// [`ExecutorConfig::replan_ticks`]). A chunk spans 17 ticks; replanning at every tick made the
/// arm creep (each tick ran only a fresh chunk's first uncommitted step, and a small model's
/// first steps lag its demonstrations), replanning every 8 let the policies reach their goals.
pub const REPLAN_TICKS: usize = 8;

/// The built-in default pipeline of the demo.
pub const DEFAULT_CONFIG: &str = include_str!("../../../configs/demo.toml");

/// Options of `zima demo`.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    /// A much shorter run (CI): the two reach tasks, two scenes each, evaluated on those
    /// training scenes — a check that the pipeline learns (the trained policy must beat the
    /// random one there), not of generalisation.
    pub smoke: bool,
    /// Where the run folder goes.
    pub out: PathBuf,
    /// Seed of the scripted data.
    pub seed: u64,
    /// Evaluation episodes per task (default 1; the smoke run uses 1).
    pub episodes: usize,
    /// Multiply every stage's step count (longer runs).
    pub steps_scale: f64,
    /// Only the task kinds whose names start with one of these (e.g. `reach`, `drawer`), for
    /// data and evaluation; `None`: the smoke's or the full run's own lists.
    pub tasks: Option<Vec<String>>,
    /// Scene seeds of scripted data per task (`None`: 2 for the smoke, 8 for the full run).
    pub data_seeds: Option<u64>,
}

impl DemoOptions {
    /// Whether a task passes the `tasks` filter (a split prefix such as `unseen/` is ignored).
    fn keeps(&self, task: &str) -> bool {
        let kind = task.strip_prefix("unseen/").unwrap_or(task);
        self.tasks.as_ref().is_none_or(|ks| ks.iter().any(|k| kind.starts_with(k.as_str())))
    }
}

/// The models' size: `mini` (the `tiny` Slow with a Fast head as wide as it and one block per
/// Slow layer, 32×32 views at tokenizer stride 4; the text encoder is the `tiny` one, the same
/// width).
pub const MODEL_PRESET: &str = "mini";

/// The view size of [`MODEL_PRESET`] (the clips' and the policies' canvas rows).
fn view_size() -> anyhow::Result<[usize; 2]> {
    let v = zima_models::config::Config::preset(MODEL_PRESET)?.video;
    Ok([v.view_height, v.view_width])
}

/// Stages of the full demo that are not part of this build yet.
const PENDING: [(&str, &str); 0] = [];

/// Runs the demo and returns its summary (also printed as the last JSON line by the CLI).
pub fn run(registry: &Registry, opts: &DemoOptions) -> anyhow::Result<serde_json::Value> {
    let cfg = PipelineConfig::from_str_named(DEFAULT_CONFIG, "<built-in configs/demo.toml>")?;
    let params = cfg.require("embodiment", "the robot of the demo")?;
    let emb = registry.build::<dyn Embodiment>(&params, &BuildContext::default())?;
    let name = emb.name().to_string();
    let all_tasks = zima_sim_tabletop::tasks::seen();
    // Smoke: the two reach tasks (the instruction names the disc); full: every seen task.
    let smoke: Vec<_> = all_tasks.iter().filter(|t| t.name.starts_with("reach/")).cloned().collect();
    let tasks: Vec<_> = match (&opts.tasks, opts.smoke) {
        (Some(_), _) => all_tasks.iter().filter(|t| opts.keeps(&t.name)).cloned().collect(),
        (None, true) => smoke,
        (None, false) => all_tasks.clone(),
    };
    anyhow::ensure!(!tasks.is_empty(), "--tasks {:?} names no seen task kind", opts.tasks.as_deref().unwrap_or_default());
    let n_seeds = opts.data_seeds.unwrap_or(if opts.smoke { 2 } else { 8 });
    let seeds = opts.seed..opts.seed + n_seeds;
    // the robot section every stage and policy config of the run repeats
    let emb_section = format!("[embodiment]\n{}", toml::to_string(params.table())?);
    let h = DEFAULT_HORIZON;
    // absolute: the stage configs written into the run folder name files by path
    std::fs::create_dir_all(opts.out.join("demo")).with_context(|| format!("creating {}", opts.out.display()))?;
    let run_dir = std::path::absolute(opts.out.join("demo"))?;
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
    let stats = json!({
        "embodiment": name,
        "episodes": data.episodes,
        "expert_successes": data.successes,
        "data_files": data.files.len(),
        "chunks": samples.len(),
        "normalizer": path_str(&norm_path),
        "fraction_in_unit_range": frac,
        "round_trip_max_abs_error": max_err,
    });
    let video = crate::datagen::generate_video_only(&tasks, opts.seed + 100..opts.seed + 100 + n_seeds, &run_dir.join("data_video"), zima_sim_tabletop::SimConfig::default())?;
    crate::say!("  video-only set: {} episodes without states or actions → {}", video.episodes, run_dir.join("data_video").display());
    let stages = train_stages(registry, opts, &emb_section, &run_dir, &data.files, &video.files, &norm_path)?;
    let eval = evaluate(registry, opts, &emb_section, &run_dir, &norm_path, emb.as_ref(), &tasks, n_seeds)?;
    if !PENDING.is_empty() {
        crate::say!("  not in this build yet:");
        for (stage, what) in PENDING {
            crate::say!("    {stage}: {what}");
        }
    }
    let mut summary = eval;
    if let Some(m) = summary.as_object_mut() {
        m.insert("data".into(), stats);
        m.insert("stages".into(), stages);
        m.insert("stages_pending".into(), json!(PENDING.iter().map(|(s, _)| *s).collect::<Vec<_>>()));
        m.insert("embodiment".into(), json!(name));
    }
    Ok(summary)
}

/// The model sections of the demo's configs: the robot (`embodiment`, the built-in config's
/// section), the causal VAE (at `tokenizer`: the tokenizer stage's output; `None`:
/// random initialisation, the tokenizer stage's start, at [`MODEL_PRESET`]'s geometry), random
/// byte text encoder.
fn models(embodiment: &str, tokenizer: Option<&Path>) -> String {
    let vae = match tokenizer {
        Some(p) => format!("checkpoint = \"{}\"", p.display()),
        None => format!("preset = \"{MODEL_PRESET}\"\nhidden = 32"),
    };
    format!("{embodiment}\n[tokenizer]\ncomponent = \"causal-vae\"\n{vae}\n\n[text_encoder]\ncomponent = \"byte-text\"\npreset = \"tiny\"\n")
}

/// The tokenizer the demo's stages and policies use (written by its tokenizer stage).
fn tokenizer_path(run_dir: &Path) -> PathBuf {
    run_dir.join("tokenizer/tokenizer.safetensors")
}

fn quoted(files: &[PathBuf]) -> String {
    files.iter().map(|f| format!("\"{}\"", f.display())).collect::<Vec<_>>().join(", ")
}

/// Runs the training stages in order; each writes its model into its own run folder.
fn train_stages(
    registry: &Registry,
    opts: &DemoOptions,
    embodiment: &str,
    run_dir: &Path,
    robot: &[PathBuf],
    video: &[PathBuf],
    norm: &Path,
) -> anyhow::Result<serde_json::Value> {
    let scale = |n: u64| ((n as f64 * opts.steps_scale).round() as u64).max(1);
    // the smoke trains the action stages (III, Fast) longest: they decide its learning check
    let (st, s1, s2, s3, sf, sd, batch) = if opts.smoke { (40, 10, 10, scale(800), scale(1200), 2, 2) } else { (scale(800), scale(1200), scale(1200), scale(3200), scale(4800), scale(240), 4) };
    let slow = |ck: Option<&Path>| match ck {
        Some(p) => format!("[world_model]\ncomponent = \"slow-dit\"\ncheckpoint = \"{}\"\nthreads = 2\n", p.display()),
        None => format!("[world_model]\ncomponent = \"slow-dit\"\npreset = \"{MODEL_PRESET}\"\nthreads = 2\n"),
    };
    let [vh, vw] = view_size()?;
    let clip = format!("clip = {{ chunks = 2, frames_per_chunk = 8, horizon = 8, view = [{vh}, {vw}] }}");
    let mut reports = Vec::new();
    // the tokenizer first: the causal VAE by reconstruction on robot and video-only clips
    let text = format!(
        "# written by `zima demo`; run again with `zima train --config tokenizer.toml`\n[pipeline]\nname = \"demo-tokenizer\"\n\n{}\n[train]\nstage = \"tokenizer\"\nsteps = {st}\nbatch = {batch}\ncheckpoint_every = 50\nlog_every = 5\nout = \"tokenizer\"\nseed = {}\ntokenizer = {{ schedule = {{ kind = \"warmup_constant\", peak = 2e-3, warmup = 10 }} }}\ndata = [{{ files = [{}] }}, {{ files = [{}], video_only = true }}]\n{clip}\n",
        models(embodiment, None),
        opts.seed,
        quoted(robot),
        quoted(video)
    );
    reports.push(run_stage_file(registry, run_dir, "tokenizer", &text)?);
    let models = models(embodiment, Some(&tokenizer_path(run_dir)));
    let models = models.as_str();
    let mut prev: Option<PathBuf> = None;
    let slow_stages: [(&str, &str, u64, &[PathBuf], bool); 3] =
        [("stage1_video", "video", s1, video, true), ("stage2_video_action", "video_action", s2, robot, false), ("stage3_post", "post", s3, robot, false)];
    for (file, stage, steps, files, vo) in slow_stages {
        let text = format!(
            "# written by `zima demo`; run again with `zima train --config {file}.toml`\n[pipeline]\nname = \"demo-{stage}\"\n\n{models}\n{}\n[train]\nstage = \"{stage}\"\nsteps = {steps}\nbatch = {batch}\ncheckpoint_every = 50\nlog_every = 5\nout = \"{file}\"\nstats = \"{}\"\nseed = {}\nslow = {{ schedule = {{ kind = \"warmup_constant\", peak = 1e-3, warmup = 20 }} }}\ndata = [{{ files = [{}], video_only = {vo} }}]\n{clip}\n",
            slow(prev.as_deref()),
            norm.display(),
            opts.seed,
            quoted(files)
        );
        reports.push(run_stage_file(registry, run_dir, file, &text)?);
        prev = Some(run_dir.join(file).join("slow.safetensors"));
    }
    let slow_ck = prev.unwrap_or_default();
    let fast_models = format!(
        "{}\n[action_head]\ncomponent = \"fast-dit\"\nslow_checkpoint = \"{}\"\nthreads = 2\n",
        slow(Some(&slow_ck)),
        slow_ck.display()
    );
    let text = format!(
        "[pipeline]\nname = \"demo-fast\"\n\n{models}\n{fast_models}\n[train]\nstage = \"fast\"\nsteps = {sf}\nbatch = {batch}\ncheckpoint_every = 50\nlog_every = 5\nout = \"stage3_fast\"\nstats = \"{}\"\nseed = {}\nfast = {{ schedule = {{ kind = \"warmup_constant\", peak = 1e-3, warmup = 20 }}, max_prefix = 2 }}\ndata = [{{ files = [{}] }}]\n{clip}\n",
        norm.display(),
        opts.seed,
        quoted(robot)
    );
    reports.push(run_stage_file(registry, run_dir, "stage3_fast", &text)?);
    // SPEC §6, sequential: the Slow distilled 8 → 2 first …
    let text = format!(
        "[pipeline]\nname = \"demo-dmd-slow\"\n\n{models}\n{}\n[train]\nstage = \"distill_slow\"\nsteps = {sd}\nbatch = {batch}\ncheckpoint_every = 20\nlog_every = 2\nout = \"dmd_slow\"\nstats = \"{}\"\nseed = {}\ndmd = {{ schedule = {{ kind = \"constant\", lr = 2e-4 }}, fake_schedule = {{ kind = \"constant\", lr = 1e-3 }} }}\ndata = [{{ files = [{}] }}]\n{clip}\n",
        slow(Some(&slow_ck)),
        norm.display(),
        opts.seed,
        quoted(robot)
    );
    reports.push(run_stage_file(registry, run_dir, "dmd_slow", &text)?);
    // … then frozen, supplying the per-step guidance of its 2-step rollout to the Fast DMD
    let fast_ck = run_dir.join("stage3_fast/fast.safetensors");
    let dmd_models = format!(
        "{}\n[action_head]\ncomponent = \"fast-dit\"\ncheckpoint = \"{}\"\nthreads = 2\n",
        slow(Some(&run_dir.join("dmd_slow/slow.safetensors"))),
        fast_ck.display()
    );
    let text = format!(
        "[pipeline]\nname = \"demo-dmd\"\n\n{models}\n{dmd_models}\n[train]\nstage = \"distill_fast\"\nsteps = {sd}\nbatch = {batch}\ncheckpoint_every = 20\nlog_every = 2\nout = \"dmd_fast\"\nstats = \"{}\"\nseed = {}\nfast = {{ max_prefix = 2 }}\ndmd = {{ schedule = {{ kind = \"constant\", lr = 2e-4 }}, fake_schedule = {{ kind = \"constant\", lr = 1e-3 }} }}\ndata = [{{ files = [{}] }}]\n{clip}\n",
        norm.display(),
        opts.seed,
        quoted(robot)
    );
    reports.push(run_stage_file(registry, run_dir, "dmd_fast", &text)?);
    Ok(json!(reports))
}

fn run_stage_file(registry: &Registry, run_dir: &Path, name: &str, text: &str) -> anyhow::Result<serde_json::Value> {
    let path = run_dir.join(format!("{name}.toml"));
    std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
    let t0 = std::time::Instant::now();
    let r = crate::cli::train::train(registry, &path, true).with_context(|| format!("stage {name} ({})", path.display()))?;
    crate::say!(
        "  {name}: {} steps (resumed from {}), loss {:.4} → {:.4}, {:.1} samples/s, {:.1} s → {}",
        r.steps,
        r.resumed_from,
        r.first_loss,
        r.last_loss,
        r.samples_per_s,
        t0.elapsed().as_secs_f64(),
        r.model
    );
    Ok(serde_json::to_value(&r)?)
}

/// Closed-loop success of every policy variant on the seen and unseen splits (the smoke: the
/// training tasks on their `n_seeds` training scenes, and the first unseen task), with the
/// smoke's learning check.
#[allow(clippy::too_many_arguments)]
fn evaluate(
    registry: &Registry,
    opts: &DemoOptions,
    embodiment: &str,
    run_dir: &Path,
    norm: &Path,
    emb: &dyn Embodiment,
    trained: &[zima_sim_tabletop::tasks::TaskSpec],
    n_seeds: u64,
) -> anyhow::Result<serde_json::Value> {
    use crate::closed_loop::{evaluate as eval_split, EpisodeSettings, RandomPolicy};
    use crate::executor::{ExecutorConfig, FastBranch, SlowBranch};
    use crate::policy::{PipelinePolicy, SlowOnly};
    use std::sync::Arc;
    let pick = |all: Vec<zima_sim_tabletop::tasks::TaskSpec>, n: usize| -> Vec<_> {
        if opts.tasks.is_some() {
            return all.into_iter().filter(|t| opts.keeps(&t.name)).collect();
        }
        let mut kinds = std::collections::BTreeSet::new();
        let mut out: Vec<_> = all.iter().filter(|t| kinds.insert(t.name.split('/').next().unwrap_or("").to_string())).cloned().collect();
        out.truncate(n);
        if !opts.smoke {
            return all;
        }
        out
    };
    let seen = if opts.smoke { trained.to_vec() } else { pick(zima_sim_tabletop::tasks::seen(), 2) };
    let unseen = pick(zima_sim_tabletop::tasks::unseen(), 1);
    // the smoke's seen split is its training scenes; every other split has new scenes
    let (seen_seed, seen_episodes) = if opts.smoke { (opts.seed, n_seeds as usize) } else { (opts.seed + 1000, opts.episodes.max(1)) };
    let settings = EpisodeSettings {
        executor: ExecutorConfig { control_hz: 60.0, slow_hz: 4.0, prefix_steps: 2, replan_ticks: REPLAN_TICKS, seed: opts.seed },
        max_steps: opts.smoke.then_some(60),
        wall_limit_s: 120.0,
        record: Some(run_dir.join("eval_rollouts.mcap")),
        ..Default::default()
    };
    let slow_ck = run_dir.join("stage3_post/slow.safetensors");
    let models = models(embodiment, Some(&tokenizer_path(run_dir)));
    let [vh, vw] = view_size()?;
    let policy_config = |name: &str, slow: &Path, fast: &Path, steps: usize| -> anyhow::Result<Arc<PipelinePolicy>> {
        let text = format!(
            "[pipeline]\nname = \"demo-{name}\"\n\n{models}\n[world_model]\ncomponent = \"slow-dit\"\ncheckpoint = \"{}\"\nthreads = 1\n\n[action_head]\ncomponent = \"fast-dit\"\ncheckpoint = \"{}\"\nthreads = 1\n\n[scheduler]\ncomponent = \"unipc\"\n\n[policy]\nview_size = [{vh}, {vw}]\nstats = \"{}\"\nslow_steps = 2\nfast_steps = {steps}\nseed = {}\n# a training clip spreads its 8 actions over 16 control steps\nticks_per_action = 2\n# a new chunk every {REPLAN_TICKS} ticks (each executes about half of its 17)\nreplan_ticks = {REPLAN_TICKS}\n",
            slow.display(),
            fast.display(),
            norm.display(),
            opts.seed
        );
        let path = run_dir.join(format!("policy_{name}.toml"));
        std::fs::write(&path, text)?;
        Ok(Arc::new(PipelinePolicy::from_config(registry, &path)?))
    };
    let dual = policy_config("slow_fast", &slow_ck, &run_dir.join("stage3_fast/fast.safetensors"), 8)?;
    // the distilled policy: the distilled Slow (2 steps) and the Fast head distilled on its guidance
    let distilled = policy_config("distilled", &run_dir.join("dmd_slow/slow.safetensors"), &run_dir.join("dmd_fast/fast.safetensors"), 2)?;
    let horizon = dual.parts().action_head.as_ref().map(|h| h.horizon()).unwrap_or(8);
    type Variant = (&'static str, Option<Arc<dyn SlowBranch>>, Arc<dyn FastBranch>);
    let variants: Vec<Variant> = vec![
        ("slow_only", None, Arc::new(SlowOnly(dual.clone()))),
        ("slow_fast", Some(dual.clone()), dual.clone()),
        ("distilled", Some(distilled.clone()), distilled.clone()),
        ("random", None, Arc::new(RandomPolicy::new(emb, horizon, opts.seed))),
    ];
    let mut results = serde_json::Map::new();
    // the per-episode rollouts go to one MCAP per variant and split
    for (name, slow, fast) in variants {
        let mut per = serde_json::Map::new();
        for (split, tasks) in [("seen", &seen), ("unseen", &unseen)] {
            let s = EpisodeSettings { record: Some(run_dir.join(format!("eval_{name}_{split}.mcap"))), ..settings.clone() };
            let t0 = std::time::Instant::now();
            let (seed, episodes) = if split == "seen" { (seen_seed, seen_episodes) } else { (opts.seed + 1000, opts.episodes.max(1)) };
            let r = eval_split(emb, slow.clone(), fast.clone(), tasks, episodes, seed, &s, |_| {})?;
            crate::say!(
                "  eval {name:<10} {split:<6}: task-macro success {:.2} over {} tasks, mean goal distance {:.3} m ({:.0} Hz control, Fast p50 {:.1} ms, {:.0} s)",
                r.task_macro_success,
                r.tasks.len(),
                r.mean_goal_distance_m,
                r.control_hz,
                r.fast_p50_ms,
                t0.elapsed().as_secs_f64()
            );
            per.insert(split.to_string(), serde_json::to_value(&r)?);
        }
        results.insert(name.to_string(), serde_json::Value::Object(per));
    }
    let take = |v: &str, s: &str| results.get(v).and_then(|x| x.get(s)).cloned().unwrap_or(serde_json::Value::Null);
    let control = results.get("distilled").and_then(|x| x.get("seen")).and_then(|x| x.get("control_hz")).cloned().unwrap_or(json!(0.0));
    let check = learning_check(&take("slow_fast", "seen"), &take("random", "seen"));
    if opts.smoke {
        crate::say!(
            "  learning check (Slow + Fast against random on the training scenes): {} successes against {}, mean goal distance {:.3} m against {:.3} m (from {:.3} m) → {}",
            check["successes"],
            check["random_successes"],
            check["goal_distance_m"].as_f64().unwrap_or(f64::NAN),
            check["random_goal_distance_m"].as_f64().unwrap_or(f64::NAN),
            check["start_goal_distance_m"].as_f64().unwrap_or(f64::NAN),
            if check["passed"] == true { "passed" } else { "FAILED" }
        );
    }
    Ok(json!({
        "learning_check": check,
        "seen": take("distilled", "seen"),
        "unseen": take("distilled", "unseen"),
        "random": {"seen": take("random", "seen"), "unseen": take("random", "unseen")},
        "control_hz": control,
        "variants": results,
    }))
}

/// Whether a policy's split result beats a random policy's: more successes, or as many, a
/// smaller mean goal distance at the end of the episodes than random's, and at most three
/// quarters of the distance the episodes started at (the policy went towards the goals, where
/// a random walk drifts away).
fn learning_check(policy: &serde_json::Value, random: &serde_json::Value) -> serde_json::Value {
    let wins = |v: &serde_json::Value| -> u64 {
        v["tasks"].as_object().map(|t| t.values().filter_map(|c| c[0].as_u64()).sum()).unwrap_or(0)
    };
    let dist = |v: &serde_json::Value| v["mean_goal_distance_m"].as_f64().unwrap_or(f64::INFINITY);
    let (w, rw, d, rd) = (wins(policy), wins(random), dist(policy), dist(random));
    let d0 = policy["mean_start_goal_distance_m"].as_f64().unwrap_or(0.0);
    let passed = w > rw || (w == rw && d < rd && d <= 0.75 * d0);
    json!({"policy": "slow_fast", "successes": w, "random_successes": rw, "goal_distance_m": d, "random_goal_distance_m": rd, "start_goal_distance_m": d0, "passed": passed})
}

fn path_str(p: &Path) -> String {
    p.display().to_string()
}
