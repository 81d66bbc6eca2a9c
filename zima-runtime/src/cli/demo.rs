//! `zima demo`: the main job on the built-in default.
//!
//! The whole pipeline on the built-in tabletop simulator with the DROID Franka, in one run
//! folder (`runs/demo/`): data → statistics → (with `--tokenizer vae` the causal VAE) →
//! stage I → II → III (Slow, then Fast) and the no-world-model baseline → DMD of the Slow,
//! then of the Fast head reading the distilled Slow's per-step guidance → closed-loop
//! evaluation through the asynchronous runtime with the safety projection on.
//!
//! * **data** — the scripted experts of the seen tasks recorded as MCAP episodes (`data/`), and
//!   a video set without states/actions (`data_video/`): other scenes of the seen tasks and
//!   the tasks of the video-only split, which no action data covers;
//! * **stats** — the normaliser over states and chunk-relative actions (with a round-trip check);
//! * **stages** — each stage is an ordinary `zima train` config written into the run folder
//!   (`stage*.toml`) and run by the same code, so it can be re-run or edited by hand; a stage
//!   resumes from its last checkpoint, a finished stage is skipped. The Fast head and the
//!   baseline (the same Fast DiT from random weights, no guidance, trained for the wall time
//!   of the world model's stages) train in [`CURVE_POINTS`] segments, each but the last
//!   followed by a short evaluation (skipped when a resumed run is past it): the learning
//!   curve (`learning_curve.png`);
//! * **eval** — per-task success with 95% Wilson intervals on the `seen`, `video_only` and
//!   `unseen` splits for Slow only, Slow + Fast (8 steps), the distilled policy (2 steps), the
//!   baseline and a random policy, with the scripted expert on the same scenes.
//!
//! The tokenizer is the parameter-free patch tokenizer (raw pixels; or, with `--tokenizer vae`,
//! the causal VAE trained by the demo's first stage on the robot and the video clips, as the
//! smoke does); the Fast heads see the frames through a convolutional stem alone, without their
//! patch tokens, and do not read the state ([`PERCEPTION`], [`FAST_STATE`]); both heads start
//! from random weights; the text encoder is the byte encoder with random weights (a fixed
//! feature map of the instruction).

use anyhow::Context;
use serde_json::json;
use std::path::{Path, PathBuf};
use zima_core::config::PipelineConfig;
use zima_core::embodiment::{Embodiment, NativeChunk};
use zima_core::normalizer::{FitConfig, NormalizerFitter};
use zima_core::plugin::{BuildContext, Registry};
use zima_core::vectors::DEFAULT_HORIZON;
use zima_models::engine::optim::LrSchedule;
use zima_train::data::ClipSpec;
use zima_train::train::{DataEntry, Stage, TrainSection};

/// Control ticks between chunk starts in the demo's closed loop (the execution horizon; see
/// [`crate::executor::ExecutorConfig::replan_ticks`]). A chunk spans 17 ticks; replanning at
/// every tick made the arm creep (each tick ran only a fresh chunk's first uncommitted step,
/// and a small model's first steps lag its demonstrations), replanning every 8 let the
/// policies reach their goals.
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
    /// Evaluation episodes per task (on new scenes; the smoke evaluates its training scenes).
    pub episodes: usize,
    /// Evaluation episodes run at once ([`crate::closed_loop::EpisodeSettings::workers`]).
    pub eval_workers: usize,
    /// Multiply every stage's step count (longer runs).
    pub steps_scale: f64,
    /// Only the task kinds whose names start with one of these (e.g. `reach`, `drawer`), for
    /// data and evaluation; `None`: the smoke's or the full run's own lists.
    pub tasks: Option<Vec<String>>,
    /// Scene seeds of scripted data per task (`None`: 2 for the smoke, 8 for the full run).
    pub data_seeds: Option<u64>,
    /// The models' preset (`None`: [`MODEL_PRESET`]).
    pub preset: Option<String>,
    /// The tokenizer: `vae` (the causal VAE, trained by the demo's first stage) or `patch` (the
    /// parameter-free space-to-depth tokenizer at the preset's stride; no tokenizer stage).
    /// `None`: [`TOKENIZER`].
    pub tokenizer: Option<String>,
    /// Gaussian noise on the normalised state the Fast heads (and the baseline) read in
    /// training ([`zima_train::train::FastTrainConfig::state_noise`]); `None`: [`STATE_NOISE`].
    pub state_noise: Option<f32>,
    /// How the Fast heads see the frames: `conv` (the convolutional stem on the newest frame,
    /// no patch tokens in the head's sequence) or `keypoints` (the spatial-softmax encoder and
    /// the patch tokens); `None`: [`PERCEPTION`] (the smoke: patch tokens alone).
    pub perception: Option<String>,
    /// Keypoints per view of the `keypoints` perception
    /// ([`zima_models::models::keypoints`]); `0`: none; `None`: [`KEYPOINTS`].
    pub keypoints: Option<usize>,
    /// Whether the Fast heads read the robot state ([`zima_models::config::ActionConfig::state_input`]);
    /// `None`: [`FAST_STATE`].
    pub fast_state: Option<bool>,
}

impl DemoOptions {
    /// Whether a task passes the `tasks` filter (a split prefix such as `unseen/` is ignored).
    fn keeps(&self, task: &str) -> bool {
        let kind = task.strip_prefix("unseen/").or_else(|| task.strip_prefix("video/")).unwrap_or(task);
        self.tasks.as_ref().is_none_or(|ks| ks.iter().any(|k| kind.starts_with(k.as_str())))
    }
}

/// The models' size: `mini-px` (`mini` — the `tiny` Slow with a Fast head as wide as it and
/// one block per Slow layer, 32×32 views at tokenizer stride 4, the `tiny` text encoder — on
/// the patch tokenizer's raw-pixel latents).
pub const MODEL_PRESET: &str = "mini-px";

/// The smoke's models: `mini` on the causal VAE, Fast heads that read the state and have no
/// keypoints. The smoke checks that the pipeline learns its two training scenes per task, which
/// the start pose tells apart at once; this configuration does so reliably in its short run.
pub const SMOKE_PRESET: &str = "mini";

impl DemoOptions {
    /// The models' preset of the run.
    fn preset(&self) -> &str {
        self.preset.as_deref().unwrap_or(if self.smoke { SMOKE_PRESET } else { MODEL_PRESET })
    }

    /// Whether the run trains and uses the causal VAE (else the patch tokenizer).
    fn vae(&self) -> bool {
        self.tokenizer.as_deref().unwrap_or(if self.smoke { "vae" } else { TOKENIZER }) == "vae"
    }

    /// The `[action_head]` keys of the Fast heads' perception (conv stem or keypoints, state
    /// input). The smoke's heads read the state and see the patch tokens alone unless told
    /// otherwise (see [`SMOKE_PRESET`]).
    fn fast_head_keys(&self) -> anyhow::Result<toml::Table> {
        let state = self.fast_state.unwrap_or(self.smoke || FAST_STATE);
        let mut s = table([("state_input", state.into())]);
        let perception = self.perception.as_deref().unwrap_or(if self.smoke { "tokens" } else { PERCEPTION });
        match perception {
            "conv" => {
                // the patch tokenizer's newest pixel frame (its last 3·sh·sw channels); every
                // channel of the VAE's latents
                let [_, sh, sw] = zima_models::config::Config::preset(self.preset())?.video.stride;
                let channels = if self.vae() { 0 } else { 3 * sh * sw };
                s.extend(table([
                    ("conv_stem", ints(&CONV_STEM)),
                    ("conv_channels", int(channels)),
                    ("obs_tokens", false.into()),
                ]));
            }
            "keypoints" | "tokens" => {
                match self.keypoints.unwrap_or(if perception == "tokens" { 0 } else { KEYPOINTS }) {
                    0 => {}
                    k => {
                        s.insert("keypoints".into(), int(k));
                    }
                }
            }
            other => anyhow::bail!("unknown perception '{other}' (conv, keypoints or tokens)"),
        }
        Ok(s)
    }

    /// The batch of the Fast heads' stages (the smoke's: the run's).
    fn fast_batch(&self, batch: usize) -> usize {
        if self.smoke {
            batch
        } else {
            FAST_BATCH
        }
    }
}

/// The demo's tokenizer (see [`DemoOptions::tokenizer`]).
pub const TOKENIZER: &str = "patch";

/// The demo's state noise in Fast training (see [`DemoOptions::state_noise`]).
pub const STATE_NOISE: f32 = 0.0;

/// How the full run's Fast heads see the frames (see [`DemoOptions::perception`]): the conv
/// stem alone. On Meta-World the stem without patch tokens trains at 1.6× the samples per
/// second of the head with them and reaches 0.47 against 0.31–0.39 of ML10 train
/// (docs/results.md "Where the Fast head's limit is").
pub const PERCEPTION: &str = "conv";

/// The conv stem's widths (see [`zima_models::config::ConvStemConfig::widths`]): on 32×32
/// views at stride 4 a 2×2×128 map per view.
pub const CONV_STEM: [usize; 3] = [32, 64, 128];

/// The Fast heads' batch in the full run (the Slow stages keep the run's batch of 4): on
/// Meta-World batch 32 over 4 at the same wall time took drawer-close and button-press from
/// half the episodes to 9–10 of 10 (docs/results.md "What the Fast head needs on Meta-World").
pub const FAST_BATCH: usize = 32;

/// The weight-average decay of the full run's Fast heads (the guided head and the baseline;
/// `[train] ema`, docs/training.md "Weight averaging"): each is served as the moving average of
/// its weights.
pub const FAST_EMA: f32 = 0.999;

/// The smoke's (its 1,200 Fast steps at batch 2 average over about the last 100): served as
/// their last weights its Slow + Fast heads solved none of their 4 training scenes with
/// training seeds 1–3 and 0–2 of 4 with seed 0; as this average 1–3 of 4 in each of 13
/// evaluations over seeds 0–3 (AMD EPYC, 2026-12-25).
pub const SMOKE_EMA: f32 = 0.99;

/// The keypoints per view of the `keypoints` perception (see [`DemoOptions::keypoints`]).
pub const KEYPOINTS: usize = 16;

/// Whether the demo's Fast heads read the robot state (see [`DemoOptions::fast_state`]): they
/// do not — with the start pose in their input, heads this small recall their training scenes'
/// trajectories instead of looking where the object is.
pub const FAST_STATE: bool = false;

/// The view size of a preset (the clips' and the policies' canvas rows).
fn view_size(preset: &str) -> anyhow::Result<[usize; 2]> {
    let v = zima_models::config::Config::preset(preset)?.video;
    Ok([v.view_height, v.view_width])
}

/// The video-only split the run trains on as video and evaluates: the `--tasks` filter's, the
/// smoke's first (the green disc), or all of them.
fn video_only_tasks(opts: &DemoOptions) -> Vec<zima_sim_tabletop::tasks::TaskSpec> {
    let all = zima_sim_tabletop::tasks::video_only();
    match (&opts.tasks, opts.smoke) {
        (Some(_), _) => all.into_iter().filter(|t| opts.keeps(&t.name)).collect(),
        (None, true) => all.into_iter().take(1).collect(),
        (None, false) => all,
    }
}

/// What the training stages produced: each stage's report, and the training wall time behind
/// each policy variant.
struct Stages {
    reports: Vec<serde_json::Value>,
    /// Minutes of each stage's optimiser loop (over all its runs), by stage file name.
    minutes: std::collections::BTreeMap<String, f64>,
}

impl Stages {
    /// Minutes of training behind the stages named (those that ran).
    fn minutes_of(&self, stages: &[&str]) -> f64 {
        stages.iter().filter_map(|s| self.minutes.get(*s)).sum()
    }
}

/// The stages behind each evaluated variant (the tokenizer is shared by all).
const SLOW_ONLY_STAGES: [&str; 4] = ["tokenizer", "stage1_video", "stage2_video_action", "stage3_post"];
const SLOW_FAST_STAGES: [&str; 5] = ["tokenizer", "stage1_video", "stage2_video_action", "stage3_post", "stage3_fast"];
const DISTILLED_STAGES: [&str; 7] =
    ["tokenizer", "stage1_video", "stage2_video_action", "stage3_post", "stage3_fast", "dmd_slow", "dmd_fast"];
const BASELINE_STAGES: [&str; 2] = ["tokenizer", "baseline_fast"];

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
    anyhow::ensure!(
        !tasks.is_empty(),
        "--tasks {:?} names no seen task kind",
        opts.tasks.as_deref().unwrap_or_default()
    );
    let n_seeds = opts.data_seeds.unwrap_or(if opts.smoke { 2 } else { 8 });
    let seeds = opts.seed..opts.seed + n_seeds;
    // the robot section every stage and policy config of the run repeats
    let emb_section = params.table().clone();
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

    let (stats, norm_path) = fit_normalizer(emb.as_ref(), &data, &run_dir, h)?;
    // The video set: other scenes of the seen tasks, and the video-only split's tasks, which
    // no action data has (the paper's claim: what video alone teaches transfers to them).
    let video_tasks = video_only_tasks(opts);
    let mut video_set: Vec<_> = tasks.clone();
    video_set.extend(video_tasks.iter().cloned());
    let video = crate::datagen::generate_video_only(
        &video_set,
        opts.seed + 100..opts.seed + 100 + n_seeds,
        &run_dir.join("data_video"),
        zima_sim_tabletop::SimConfig::default(),
    )?;
    crate::say!(
        "  video-only set: {} episodes without states or actions ({} of them of the {} video-only tasks) → {}",
        video.episodes,
        video_tasks.len() as u64 * n_seeds,
        video_tasks.len(),
        run_dir.join("data_video").display()
    );
    let data_minutes = t0.elapsed().as_secs_f64() / 60.0;
    let ctx =
        RunCtx { registry, opts, embodiment: &emb_section, emb: emb.as_ref(), run_dir: &run_dir, norm: &norm_path };
    let mut curve = Vec::new();
    let stages = train_stages(&ctx, &data.files, &video.files, &mut |st: &Stages| {
        curve.push(curve_point(&ctx, &tasks, st)?);
        Ok(())
    })?;
    let eval = evaluate(&ctx, &tasks, &video_tasks, n_seeds, &stages)?;
    // the last point of the learning curve is the final evaluation
    let last = |v: &str| json!({"train_minutes": eval["variants"][v]["train_minutes"], "seen": eval["variants"][v]["seen"]["task_macro_success"], "ci95": eval["variants"][v]["seen"]["ci95"], "episodes": eval["variants"][v]["seen"]["episodes"]});
    curve.push(json!({"slow_fast": last("slow_fast"), "baseline": last("baseline")}));
    let curve_png = run_dir.join("learning_curve.png");
    plot_curve(&curve_png, &curve)?;
    crate::say!("  learning curve → {}", curve_png.display());
    if !PENDING.is_empty() {
        crate::say!("  not in this build yet:");
        for (stage, what) in PENDING {
            crate::say!("    {stage}: {what}");
        }
    }
    let mut summary = eval;
    if let Some(m) = summary.as_object_mut() {
        m.insert("data".into(), stats);
        m.insert("data_minutes".into(), json!(data_minutes));
        m.insert("learning_curve".into(), json!(curve));
        m.insert("stages".into(), json!(stages.reports));
        m.insert("stages_pending".into(), json!(PENDING.iter().map(|(s, _)| *s).collect::<Vec<_>>()));
        m.insert("embodiment".into(), json!(name));
    }
    Ok(summary)
}

/// Reads the demo's recordings back, cuts them into (anchor state, native chunk) pairs, fits
/// the normaliser over states and chunk-relative actions (written to
/// `run_dir/normalizer.json`) and checks the native → 100-D → normalised → native round trip;
/// returns the `data` entry of the summary and the normaliser's path.
fn fit_normalizer(
    emb: &dyn Embodiment,
    data: &crate::datagen::DatagenReport,
    run_dir: &Path,
    h: usize,
) -> anyhow::Result<(serde_json::Value, PathBuf)> {
    let name = emb.name().to_string();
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
    crate::say!(
        "  stats: {} chunks of {h} steps read back from MCAP; normaliser → {}",
        samples.len(),
        norm_path.display()
    );
    crate::say!("  normalised action values inside [-1, 1]: {:.2}% (1st/99th percentile bounds)", 100.0 * frac);
    crate::say!("  native → 100-D → relative → normalised → native round trip: max |error| = {max_err:.3e}");
    Ok((
        json!({
            "embodiment": name,
            "episodes": data.episodes,
            "expert_successes": data.successes,
            "data_files": data.files.len(),
            "chunks": samples.len(),
            "normalizer": path_str(&norm_path),
            "fraction_in_unit_range": frac,
            "round_trip_max_abs_error": max_err,
        }),
        norm_path,
    ))
}

/// The model sections of the demo's configs: the robot (`embodiment`, the built-in config's
/// section), the causal VAE (at `tokenizer`: the tokenizer stage's output; `None`:
/// random initialisation, the tokenizer stage's start, at `preset`'s geometry), random
/// byte text encoder.
fn models(embodiment: &toml::Table, tokenizer: Option<&Path>, opts: &DemoOptions) -> anyhow::Result<Doc> {
    let preset = opts.preset();
    let tok = match (opts.vae(), tokenizer) {
        (true, Some(p)) => component("causal-vae", [("checkpoint", path(p))]),
        (true, None) => component("causal-vae", [("preset", preset.into()), ("hidden", int(32))]),
        (false, _) => {
            let v = zima_models::config::Config::preset(preset)?.video;
            anyhow::ensure!(
                v.latent_channels == 3 * v.stride.iter().product::<usize>(),
                "preset '{preset}' has {} latent channels, not the patch tokenizer's 3·{:?} (use a '-px' preset or --tokenizer vae)",
                v.latent_channels,
                v.stride
            );
            component("patch", [("stride", ints(&v.stride))])
        }
    };
    Ok(Doc::default()
        .with("embodiment", embodiment.clone())
        .with("tokenizer", tok)
        .with("text_encoder", component("byte-text", [("preset", "tiny".into())])))
}

/// The tokenizer the demo's stages and policies use (written by its tokenizer stage).
fn tokenizer_path(run_dir: &Path) -> PathBuf {
    run_dir.join("tokenizer/tokenizer.safetensors")
}

fn file_names(files: &[PathBuf]) -> Vec<String> {
    files.iter().map(|f| f.display().to_string()).collect()
}

/// What every training stage of a run shares: step counts, batch, clip, the model sections.
struct StagePlan {
    /// Steps of the tokenizer, stages I–III, the Fast head and each DMD stage.
    steps: [u64; 6],
    batch: usize,
    preset: String,
    /// The `[embodiment]`, `[tokenizer]` and `[text_encoder]` sections after the tokenizer stage.
    models: Doc,
    /// The `[train]` section every stage starts from (seed, normaliser, clip, batch, logging).
    base: TrainSection,
    /// The robot recordings; the video set (frames only).
    robot_data: DataEntry,
    video_data: DataEntry,
}

impl StagePlan {
    fn new(c: &RunCtx<'_>, robot: &[PathBuf], video: &[PathBuf]) -> anyhow::Result<Self> {
        let opts = c.opts;
        let scale = |n: u64| ((n as f64 * opts.steps_scale).round() as u64).max(1);
        // the smoke trains the action stages (III, Fast) longest: they decide its learning check
        let (steps, batch) = if opts.smoke {
            ([40, 10, 10, scale(800), scale(1200), 2], 2)
        } else {
            // the Fast head's 1,500 steps at batch 32 (FAST_BATCH): 48,000 samples
            ([scale(800), scale(600), scale(600), scale(1600), scale(1500), scale(240)], 4)
        };
        let [vh, vw] = view_size(opts.preset())?;
        let mut base = TrainSection::new(Stage::Video, 0, "");
        base.batch = batch;
        base.checkpoint_every = 50;
        base.log_every = 5;
        base.seed = opts.seed;
        base.stats = Some(c.norm.display().to_string());
        base.clip = ClipSpec { chunks: 2, frames_per_chunk: 8, horizon: 8, view: [vh, vw], ..ClipSpec::default() };
        Ok(Self {
            steps,
            batch,
            preset: opts.preset().to_string(),
            models: models(c.embodiment, Some(&tokenizer_path(c.run_dir)), opts)?,
            base,
            robot_data: DataEntry::new(file_names(robot), false),
            video_data: DataEntry::new(file_names(video), true),
        })
    }

    /// The `[train]` section of a stage: `stage`, `steps` and `out` on the run's base.
    fn train(&self, stage: Stage, steps: u64, out: &str, data: Vec<DataEntry>) -> TrainSection {
        TrainSection { stage, steps, out: out.to_string(), data, ..self.base.clone() }
    }

    /// The model sections with `[world_model]`: a checkpoint, or a fresh Slow of the preset.
    fn slow(&self, ck: Option<&Path>) -> Doc {
        let source = match ck {
            Some(p) => ("checkpoint", path(p)),
            None => ("preset", self.preset.as_str().into()),
        };
        self.models.clone().with("world_model", component("slow-dit", [source, ("threads", int(2))]))
    }
}

/// A stage's config file: a comment, `[pipeline]`, the model sections and `[train]`.
fn stage_text(comment: &str, name: &str, models: &Doc, train: &TrainSection) -> anyhow::Result<String> {
    Ok(format!("{}\n{}", models.render(comment, name)?, train.to_toml()?))
}

/// The sections of a config file the demo writes, in order; `toml` serialises every value
/// (strings and paths quoted and escaped by the serialiser).
#[derive(Clone, Default)]
struct Doc {
    /// Section name, an optional comment above it, its keys.
    sections: Vec<(String, Option<String>, toml::Table)>,
}

impl Doc {
    /// The document with section `name` set to `keys` (replacing one of that name).
    fn with(self, name: &str, keys: toml::Table) -> Doc {
        self.noted(name, None, keys)
    }

    /// [`Doc::with`], with a comment line above the section.
    fn noted(mut self, name: &str, note: Option<&str>, keys: toml::Table) -> Doc {
        let entry = (name.to_string(), note.map(str::to_string), keys);
        match self.sections.iter_mut().find(|(n, _, _)| n == name) {
            Some(s) => *s = entry,
            None => self.sections.push(entry),
        }
        self
    }

    /// The file's text: `# comment`, `[pipeline] name`, then every section.
    fn render(&self, comment: &str, pipeline: &str) -> anyhow::Result<String> {
        let mut out: String = comment.lines().map(|l| format!("# {l}\n")).collect();
        let head = std::iter::once(("pipeline".to_string(), None, table([("name", pipeline.into())])));
        for (name, note, keys) in head.chain(self.sections.iter().cloned()) {
            out.push('\n');
            for line in note.iter().flat_map(|n| n.lines()) {
                out.push_str(&format!("# {line}\n"));
            }
            let mut file = toml::Table::new();
            file.insert(name, toml::Value::Table(keys));
            out.push_str(&toml::to_string(&file)?);
        }
        Ok(out)
    }
}

/// A table of `pairs`.
fn table<const N: usize>(pairs: [(&str, toml::Value); N]) -> toml::Table {
    pairs.into_iter().map(|(k, v)| (k.to_string(), v)).collect()
}

/// A component section: `component = name` and `pairs`.
fn component<const N: usize>(name: &str, pairs: [(&str, toml::Value); N]) -> toml::Table {
    let mut t = table([("component", name.into())]);
    t.extend(table(pairs));
    t
}

/// A TOML integer.
fn int(n: usize) -> toml::Value {
    toml::Value::Integer(n as i64)
}

/// A TOML array of integers.
fn ints(v: &[usize]) -> toml::Value {
    toml::Value::Array(v.iter().map(|&n| int(n)).collect())
}

/// A path as a TOML string.
fn path(p: &Path) -> toml::Value {
    p.display().to_string().into()
}

/// Warmup over `warmup` steps to a constant `peak`.
fn warmup(peak: f32, warmup: u64) -> LrSchedule {
    LrSchedule::WarmupConstant { peak, warmup }
}

impl Stages {
    /// Trains the stage `name` from its config text (written to `<run_dir>/<name>.toml`) and
    /// records its report and minutes; a stage trained in segments (the learning curve) keeps
    /// its last segment's report.
    fn run(&mut self, c: &RunCtx<'_>, name: &str, text: &str) -> anyhow::Result<()> {
        let mut r = run_stage_file(c.registry, c.run_dir, name, text)?;
        self.minutes.insert(name.to_string(), r["train_seconds"].as_f64().unwrap_or(0.0) / 60.0);
        r["name"] = json!(name);
        self.reports.retain(|x| x["name"] != name);
        self.reports.push(r);
        Ok(())
    }
}

/// Runs the training stages in order; each writes its model into its own run folder.
fn train_stages(
    c: &RunCtx<'_>,
    robot: &[PathBuf],
    video: &[PathBuf],
    curve: &mut dyn FnMut(&Stages) -> anyhow::Result<()>,
) -> anyhow::Result<Stages> {
    let opts = c.opts;
    let plan = StagePlan::new(c, robot, video)?;
    let mut stages = Stages { reports: Vec::new(), minutes: Default::default() };
    let (robot_data, video_data) = (&plan.robot_data, &plan.video_data);
    // the tokenizer first: the causal VAE by reconstruction on robot and video-only clips
    if opts.vae() {
        let mut t =
            plan.train(Stage::Tokenizer, plan.steps[0], "tokenizer", vec![robot_data.clone(), video_data.clone()]);
        t.stats = None;
        t.tokenizer.schedule = warmup(2e-3, 10);
        let text = stage_text(
            "written by `zima demo`; run again with `zima train --config tokenizer.toml`",
            "demo-tokenizer",
            &models(c.embodiment, None, opts)?,
            &t,
        )?;
        stages.run(c, "tokenizer", &text)?;
    }
    // Stage I: video only; stage II: the robot data and the video set (the video-only tasks'
    // clips reach the video loss only: they have no state or action stream); stage III and
    // every later stage: the robot data.
    let slow_stages = [
        ("stage1_video", Stage::Video, plan.steps[1], vec![video_data.clone()]),
        ("stage2_video_action", Stage::VideoAction, plan.steps[2], vec![robot_data.clone(), video_data.clone()]),
        ("stage3_post", Stage::Post, plan.steps[3], vec![robot_data.clone()]),
    ];
    let mut prev: Option<PathBuf> = None;
    for (file, stage, steps, data) in slow_stages {
        let mut t = plan.train(stage, steps, file, data);
        t.slow.schedule = warmup(1e-3, 20);
        let text = stage_text(
            &format!("written by `zima demo`; run again with `zima train --config {file}.toml`"),
            &format!("demo-{}", stage.name()),
            &plan.slow(prev.as_deref()),
            &t,
        )?;
        stages.run(c, file, &text)?;
        prev = Some(c.run_dir.join(file).join("slow.safetensors"));
    }
    let slow_ck = prev.unwrap_or_default();
    train_fast_heads(c, &plan, &slow_ck, &mut stages, curve)?;
    distill(c, &plan, &slow_ck, &mut stages)?;
    Ok(stages)
}

/// The Fast head and the baseline without a world model (the same Fast DiT from random
/// weights, no guidance: state, current observation and instruction only, on the same action
/// data for the wall time the world model's stages I–III and its Fast head took), trained in
/// segments: after each but the last, `curve` evaluates both (the learning curve).
fn train_fast_heads(
    c: &RunCtx<'_>,
    plan: &StagePlan,
    slow_ck: &Path,
    stages: &mut Stages,
    curve: &mut dyn FnMut(&Stages) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    let opts = c.opts;
    let preset = &plan.preset;
    let sf = plan.steps[4];
    let head_keys = opts.fast_head_keys()?;
    // The full run's guided head starts from random weights (on Meta-World 0.35 of ML10 train
    // against 0.17 resampled from the Slow, docs/results.md "What the guided head needs on
    // Meta-World") and lets one Slow rollout serve 8 samples of its clip start; the smoke's
    // is resampled from its Slow, which learns its two scenes per task in its short run.
    let random =
        table([("preset", preset.as_str().into()), ("init", "random".into()), ("seed", int(opts.seed as usize))]);
    let head = |init: toml::Table| {
        let mut t = component("fast-dit", []);
        t.extend(init);
        t.insert("threads".into(), int(2));
        t.extend(head_keys.clone());
        t
    };
    let (init, reuse) = if opts.smoke { (table([("slow_checkpoint", path(slow_ck))]), 1) } else { (random.clone(), 8) };
    let fast_models = plan.slow(Some(slow_ck)).with("action_head", head(init));
    let baseline_models = plan.models.clone().with("action_head", head(random));
    let fast = |steps: u64, out: &str| {
        let mut t = plan.train(Stage::Fast, steps, out, vec![plan.robot_data.clone()]);
        t.batch = opts.fast_batch(plan.batch);
        t.fast.schedule = warmup(1e-3, 20);
        t.fast.max_prefix = 2;
        t.fast.state_noise = opts.state_noise.unwrap_or(STATE_NOISE);
        t.ema = Some(if opts.smoke { SMOKE_EMA } else { FAST_EMA });
        t
    };
    let points = curve_points(opts);
    for (k, f) in points.iter().enumerate() {
        let steps = ((sf as f64 * f).round() as u64).max(1);
        let mut t = fast(steps, "stage3_fast");
        t.fast.guidance_reuse = reuse;
        stages.run(
            c,
            "stage3_fast",
            &stage_text("written by `zima demo`: the Fast head", "demo-fast", &fast_models, &t)?,
        )?;
        // a run resumed past this segment has no model of it left to evaluate
        let past = stages.reports.last().and_then(|r| r["resumed_from"].as_u64()).is_some_and(|r| r > steps);
        // the budget ends it (the world model's stages' minutes): without Slow rollouts a
        // step is cheaper
        let mut t = fast(sf * 20, "baseline_fast");
        t.max_minutes = Some(stages.minutes_of(&SLOW_FAST_STAGES[1..]).max(0.05));
        let text =
            stage_text("written by `zima demo`: the no-world-model baseline", "demo-baseline", &baseline_models, &t)?;
        stages.run(c, "baseline_fast", &text)?;
        if k + 1 < points.len() && !past {
            curve(stages)?;
        }
    }
    Ok(())
}

/// docs/design.md §6, sequential: the Slow distilled 8 → 2 first, then frozen, supplying the
/// per-step guidance of its 2-step rollout to the Fast DMD.
fn distill(c: &RunCtx<'_>, plan: &StagePlan, slow_ck: &Path, stages: &mut Stages) -> anyhow::Result<()> {
    let run_dir = c.run_dir;
    let dmd = |stage: Stage, out: &str| {
        let mut t = plan.train(stage, plan.steps[5], out, vec![plan.robot_data.clone()]);
        t.checkpoint_every = 20;
        t.log_every = 2;
        t.dmd.schedule = LrSchedule::Constant { lr: 2e-4 };
        t.dmd.fake_schedule = LrSchedule::Constant { lr: 1e-3 };
        t
    };
    let t = dmd(Stage::DistillSlow, "dmd_slow");
    let models = plan.slow(Some(slow_ck));
    stages.run(c, "dmd_slow", &stage_text("written by `zima demo`: DMD of the Slow", "demo-dmd-slow", &models, &t)?)?;
    let fast_ck = run_dir.join("stage3_fast/fast.safetensors");
    let models = plan
        .slow(Some(&run_dir.join("dmd_slow/slow.safetensors")))
        .with("action_head", component("fast-dit", [("checkpoint", path(&fast_ck)), ("threads", int(2))]));
    let mut t = dmd(Stage::DistillFast, "dmd_fast");
    t.fast.max_prefix = 2;
    stages.run(c, "dmd_fast", &stage_text("written by `zima demo`: DMD of the Fast head", "demo-dmd", &models, &t)?)
}

fn run_stage_file(registry: &Registry, run_dir: &Path, name: &str, text: &str) -> anyhow::Result<serde_json::Value> {
    let path = run_dir.join(format!("{name}.toml"));
    std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
    let t0 = std::time::Instant::now();
    let r = crate::cli::train::train(registry, &path, true)
        .with_context(|| format!("stage {name} ({})", path.display()))?;
    crate::say!(
        "  {name}: {} steps (resumed from {}{}), loss {:.4} → {:.4}, {:.1} samples/s, {:.1} s ({:.1} s of training in all) → {}",
        r.steps,
        r.resumed_from,
        if r.budget_reached { "; ended on its time budget" } else { "" },
        r.first_loss,
        r.last_loss,
        r.samples_per_s,
        t0.elapsed().as_secs_f64(),
        r.train_seconds,
        r.model
    );
    Ok(serde_json::to_value(&r)?)
}

/// What the evaluation of a run needs: the registry, the options, the robot (its config
/// section and the built embodiment), the run folder and the normaliser.
struct RunCtx<'a> {
    registry: &'a Registry,
    opts: &'a DemoOptions,
    embodiment: &'a toml::Table,
    emb: &'a dyn Embodiment,
    run_dir: &'a Path,
    norm: &'a Path,
}

/// Writes the policy configs of the run folder (`policy_<name>.toml`) and builds them.
struct PolicyMaker<'a> {
    registry: &'a Registry,
    opts: &'a DemoOptions,
    run_dir: &'a Path,
    norm: &'a Path,
    models: Doc,
    view: [usize; 2],
}

impl<'a> PolicyMaker<'a> {
    fn new(c: &RunCtx<'a>) -> anyhow::Result<Self> {
        Ok(Self {
            registry: c.registry,
            opts: c.opts,
            run_dir: c.run_dir,
            norm: c.norm,
            models: models(c.embodiment, Some(&tokenizer_path(c.run_dir)), c.opts)?,
            view: view_size(c.opts.preset())?,
        })
    }

    /// The policy `name`: the Slow at `slow` (`None`: no world model, the head acts without
    /// guidance) and the Fast head at `fast`, sampled in `steps` steps.
    fn make(
        &self,
        name: &str,
        slow: Option<&Path>,
        fast: &Path,
        steps: usize,
    ) -> anyhow::Result<std::sync::Arc<crate::policy::PipelinePolicy>> {
        let [vh, vw] = self.view;
        let mut doc = self.models.clone();
        if let Some(p) = slow {
            doc = doc.with("world_model", component("slow-dit", [("checkpoint", path(p)), ("threads", int(1))]));
        }
        let policy = table([
            ("view_size", ints(&[vh, vw])),
            ("stats", path(self.norm)),
            ("slow_steps", int(2)),
            ("fast_steps", int(steps)),
            ("seed", int(self.opts.seed as usize)),
            ("ticks_per_action", int(2)),
            ("replan_ticks", int(REPLAN_TICKS)),
        ]);
        let note = format!(
            "a training clip spreads its 8 actions over 16 control steps (ticks_per_action); a new chunk every \
             {REPLAN_TICKS} ticks, each executing about half of its 17"
        );
        let text = doc
            .with("action_head", component("fast-dit", [("checkpoint", path(fast)), ("threads", int(1))]))
            .with("scheduler", component("unipc", []))
            .noted("policy", Some(&note), policy)
            .render(
                if slow.is_some() {
                    "written by `zima demo`"
                } else {
                    "written by `zima demo`; no [world_model]: the head acts without guidance"
                },
                &format!("demo-{name}"),
            )?;
        let path = self.run_dir.join(format!("policy_{name}.toml"));
        std::fs::write(&path, text)?;
        Ok(std::sync::Arc::new(crate::policy::PipelinePolicy::from_config(self.registry, &path)?))
    }

    /// The post-trained Slow with the Fast head (8 steps).
    fn slow_fast(&self) -> anyhow::Result<std::sync::Arc<crate::policy::PipelinePolicy>> {
        self.make(
            "slow_fast",
            Some(&self.run_dir.join("stage3_post/slow.safetensors")),
            &self.run_dir.join("stage3_fast/fast.safetensors"),
            8,
        )
    }

    /// The no-world-model baseline (8 steps).
    fn baseline(&self) -> anyhow::Result<std::sync::Arc<crate::policy::PipelinePolicy>> {
        self.make("baseline", None, &self.run_dir.join("baseline_fast/fast.safetensors"), 8)
    }
}

/// The fractions of the Fast head's steps (and of the world model's training time, for the
/// baseline) at which the learning curve is measured; the last is the whole run.
fn curve_points(opts: &DemoOptions) -> Vec<f64> {
    let n = if opts.smoke { 1 } else { CURVE_POINTS };
    (1..=n).map(|k| k as f64 / n as f64).collect()
}

/// Points of the learning curve of the full run (the last one is the final evaluation).
pub const CURVE_POINTS: usize = 3;

/// Episodes per seen task at an intermediate point of the learning curve.
pub const CURVE_EPISODES: usize = 3;

/// The settings of the demo's closed-loop episodes.
fn episode_settings(opts: &DemoOptions) -> crate::closed_loop::EpisodeSettings {
    crate::closed_loop::EpisodeSettings {
        executor: crate::executor::ExecutorConfig {
            control_hz: 60.0,
            slow_hz: 4.0,
            prefix_steps: 2,
            replan_ticks: REPLAN_TICKS,
            seed: opts.seed,
            ..Default::default()
        },
        max_steps: opts.smoke.then_some(60),
        wall_limit_s: 120.0,
        workers: opts.eval_workers.max(1),
        ..Default::default()
    }
}

/// One intermediate point of the learning curve: Slow + Fast and the baseline as trained so
/// far, [`CURVE_EPISODES`] new scenes per seen task each.
fn curve_point(
    c: &RunCtx<'_>,
    tasks: &[zima_sim_tabletop::tasks::TaskSpec],
    stages: &Stages,
) -> anyhow::Result<serde_json::Value> {
    let (opts, emb) = (c.opts, c.emb);
    let maker = PolicyMaker::new(c)?;
    let settings = episode_settings(opts);
    let (dual, base) = (maker.slow_fast()?, maker.baseline()?);
    let slow: std::sync::Arc<dyn crate::executor::SlowBranch> = dual.clone();
    let sf = crate::closed_loop::evaluate(
        emb,
        Some(slow),
        dual,
        tasks,
        CURVE_EPISODES,
        opts.seed + 1000,
        &settings,
        |_| {},
    )?;
    let bl = crate::closed_loop::evaluate(emb, None, base, tasks, CURVE_EPISODES, opts.seed + 1000, &settings, |_| {})?;
    let point = json!({
        "slow_fast": {"train_minutes": stages.minutes_of(&SLOW_FAST_STAGES), "seen": sf.task_macro_success, "ci95": sf.ci95, "episodes": sf.episodes},
        "baseline": {"train_minutes": stages.minutes_of(&BASELINE_STAGES), "seen": bl.task_macro_success, "ci95": bl.ci95, "episodes": bl.episodes},
    });
    crate::say!(
        "  learning curve: Slow + Fast {:.2} after {:.1} min, baseline {:.2} after {:.1} min (seen, {} episodes each)",
        sf.task_macro_success,
        point["slow_fast"]["train_minutes"].as_f64().unwrap_or(0.0),
        bl.task_macro_success,
        point["baseline"]["train_minutes"].as_f64().unwrap_or(0.0),
        sf.episodes
    );
    Ok(point)
}

/// The learning curve's PNG (`learning_curve.png`: seen success against training minutes).
fn plot_curve(path: &Path, points: &[serde_json::Value]) -> anyhow::Result<()> {
    let series = |k: &str| -> Vec<(f64, f64)> {
        points.iter().filter_map(|p| Some((p[k]["train_minutes"].as_f64()?, p[k]["seen"].as_f64()?))).collect()
    };
    let (a, b) = (series("slow_fast"), series("baseline"));
    zima_train::run::plot_xy(
        path,
        &[("Slow + Fast", &a), ("no world model", &b)],
        "seen tasks, new scenes: task-macro success",
        zima_train::run::XyAxes { x_label: "training minutes", y_range: Some((0.0, 1.0)) },
    )?;
    Ok(())
}

/// Closed-loop success of every policy variant and baseline on the three splits — `seen` (the
/// trained tasks on new scenes; the smoke: on its training scenes), `video_only` (tasks the
/// training saw as video only) and `unseen` (no data at all) — with the scripted expert on the
/// same scenes, and the smoke's learning check.
fn evaluate(
    c: &RunCtx<'_>,
    trained: &[zima_sim_tabletop::tasks::TaskSpec],
    video_tasks: &[zima_sim_tabletop::tasks::TaskSpec],
    n_seeds: u64,
    stages: &Stages,
) -> anyhow::Result<serde_json::Value> {
    let (opts, emb, run_dir) = (c.opts, c.emb, c.run_dir);
    use crate::closed_loop::{evaluate as eval_split, evaluate_expert, EpisodeSettings, RandomPolicy};
    use crate::executor::{FastBranch, SlowBranch};
    use crate::policy::SlowOnly;
    use std::sync::Arc;
    let unseen: Vec<_> = match (&opts.tasks, opts.smoke) {
        (Some(_), _) => zima_sim_tabletop::tasks::unseen().into_iter().filter(|t| opts.keeps(&t.name)).collect(),
        (None, true) => zima_sim_tabletop::tasks::unseen().into_iter().take(1).collect(),
        (None, false) => zima_sim_tabletop::tasks::unseen(),
    };
    // (seed, episodes) per split: the smoke's seen split is its training scenes; every other
    // split has new scenes (seeds 1000+, never recorded)
    let new_scenes = (opts.seed + 1000, opts.episodes.max(1));
    let (seen_scenes, other_scenes) =
        if opts.smoke { ((opts.seed, n_seeds as usize), (opts.seed + 1000, 1)) } else { (new_scenes, new_scenes) };
    let splits: [(&str, &[zima_sim_tabletop::tasks::TaskSpec], (u64, usize)); 3] =
        [("seen", trained, seen_scenes), ("video_only", video_tasks, other_scenes), ("unseen", &unseen, other_scenes)];
    let settings = episode_settings(opts);
    let maker = PolicyMaker::new(c)?;
    let dual = maker.slow_fast()?;
    // the distilled policy: the distilled Slow (2 steps) and the Fast head distilled on its guidance
    let distilled = maker.make(
        "distilled",
        Some(&run_dir.join("dmd_slow/slow.safetensors")),
        &run_dir.join("dmd_fast/fast.safetensors"),
        2,
    )?;
    let baseline = maker.baseline()?;
    let horizon = dual.parts().action_head.as_ref().map(|h| h.horizon()).unwrap_or(8);
    type Variant = (&'static str, Option<Arc<dyn SlowBranch>>, Arc<dyn FastBranch>, f64);
    let variants: Vec<Variant> = vec![
        ("slow_only", None, Arc::new(SlowOnly(dual.clone())), stages.minutes_of(&SLOW_ONLY_STAGES)),
        ("slow_fast", Some(dual.clone()), dual.clone(), stages.minutes_of(&SLOW_FAST_STAGES)),
        ("distilled", Some(distilled.clone()), distilled.clone(), stages.minutes_of(&DISTILLED_STAGES)),
        ("baseline", None, baseline.clone(), stages.minutes_of(&BASELINE_STAGES)),
        ("random", None, Arc::new(RandomPolicy::new(emb, horizon, opts.seed)), 0.0),
    ];
    let t_eval = std::time::Instant::now();
    let mut results = serde_json::Map::new();
    let report = |name: &str, split: &str, r: &crate::closed_loop::SplitResult, secs: f64| {
        crate::say!(
            "  eval {name:<10} {split:<10}: task-macro success {:.2} [{:.2}, {:.2}] over {} tasks ({} of {} episodes), mean goal distance {:.3} m ({:.0} Hz control, Fast p50 {:.1} ms, {} held ticks, {:.0} s)",
            r.task_macro_success,
            r.ci95[0],
            r.ci95[1],
            r.tasks.len(),
            r.successes,
            r.episodes,
            r.mean_goal_distance_m,
            r.control_hz,
            r.fast_p50_ms,
            r.held_ticks,
            secs
        );
    };
    // the scripted expert on the same scenes, without the runtime
    let mut expert = serde_json::Map::new();
    for (split, tasks, (seed, episodes)) in &splits {
        let t0 = std::time::Instant::now();
        let r = evaluate_expert(tasks, *episodes, *seed, zima_sim_tabletop::SimConfig::default())?;
        report("expert", split, &r, t0.elapsed().as_secs_f64());
        expert.insert(split.to_string(), serde_json::to_value(&r)?);
    }
    results.insert("expert".into(), serde_json::Value::Object(expert));
    // the first episode of every task goes to an MCAP per variant and split
    for (name, slow, fast, minutes) in variants {
        let mut per = serde_json::Map::new();
        for (split, tasks, (seed, episodes)) in &splits {
            let s =
                EpisodeSettings { record: Some(run_dir.join(format!("eval_{name}_{split}.mcap"))), ..settings.clone() };
            let t0 = std::time::Instant::now();
            let r = eval_split(emb, slow.clone(), fast.clone(), tasks, *episodes, *seed, &s, |_| {})?;
            report(name, split, &r, t0.elapsed().as_secs_f64());
            per.insert(split.to_string(), serde_json::to_value(&r)?);
        }
        per.insert("train_minutes".into(), json!(minutes));
        results.insert(name.to_string(), serde_json::Value::Object(per));
    }
    let take = |v: &str, s: &str| results.get(v).and_then(|x| x.get(s)).cloned().unwrap_or(serde_json::Value::Null);
    let control = results
        .get("distilled")
        .and_then(|x| x.get("seen"))
        .and_then(|x| x.get("control_hz"))
        .cloned()
        .unwrap_or(json!(0.0));
    let check = learning_check(&take("slow_fast", "seen"), &take("random", "seen"));
    if opts.smoke {
        crate::say!(
            "  learning check (Slow + Fast against random on the training scenes): {} successes against {} → {}",
            check["successes"],
            check["random_successes"],
            if check["passed"] == true { "passed" } else { "FAILED" }
        );
    }
    Ok(json!({
        "learning_check": check,
        "seen": take("distilled", "seen"),
        "video_only": take("distilled", "video_only"),
        "unseen": take("distilled", "unseen"),
        "random": {"seen": take("random", "seen"), "video_only": take("random", "video_only"), "unseen": take("random", "unseen")},
        "control_hz": control,
        "train_minutes": stages.minutes.values().sum::<f64>(),
        "eval_minutes": t_eval.elapsed().as_secs_f64() / 60.0,
        "variants": results,
    }))
}

/// Whether a policy's split result beats a random policy's: strictly more successes (a
/// smaller goal distance alone does not count).
fn learning_check(policy: &serde_json::Value, random: &serde_json::Value) -> serde_json::Value {
    let wins = |v: &serde_json::Value| -> u64 { v["successes"].as_u64().unwrap_or(0) };
    let dist = |v: &serde_json::Value| v["mean_goal_distance_m"].as_f64().unwrap_or(f64::INFINITY);
    let (w, rw) = (wins(policy), wins(random));
    json!({"policy": "slow_fast", "successes": w, "random_successes": rw, "goal_distance_m": dist(policy), "random_goal_distance_m": dist(random), "start_goal_distance_m": policy["mean_start_goal_distance_m"], "passed": w > rw})
}

fn path_str(p: &Path) -> String {
    p.display().to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_written_config_keeps_every_path_and_section_as_built() -> anyhow::Result<()> {
        // a path a hand-written TOML string would break: a quote, a backslash, a newline
        let odd = Path::new("/tmp/a \"b\"\\c\nd/slow.safetensors");
        let doc = Doc::default()
            .with("embodiment", component("so100", []))
            .with("world_model", component("slow-dit", [("checkpoint", path(odd)), ("threads", int(2))]))
            .noted("policy", Some("two lines\nof note"), table([("view_size", ints(&[32, 32]))]))
            .with("embodiment", component("sawyer_metaworld", []));
        let text = doc.render("a comment", "demo-x")?;
        let parsed: toml::Table = text.parse()?;
        assert_eq!(parsed["pipeline"]["name"].as_str(), Some("demo-x"));
        assert_eq!(parsed["world_model"]["checkpoint"].as_str(), Some(odd.display().to_string().as_str()));
        assert_eq!(parsed["embodiment"]["component"].as_str(), Some("sawyer_metaworld"), "replaced, not repeated");
        assert_eq!(parsed["policy"]["view_size"].as_array().map(Vec::len), Some(2));
        let order: Vec<&str> = text.lines().filter(|l| l.starts_with('[')).collect();
        assert_eq!(order, ["[pipeline]", "[embodiment]", "[world_model]", "[policy]"]);
        Ok(())
    }

    fn options(perception: &str, keypoints: Option<usize>) -> DemoOptions {
        DemoOptions {
            smoke: false,
            out: PathBuf::from("runs"),
            seed: 0,
            episodes: 1,
            eval_workers: 1,
            steps_scale: 1.0,
            tasks: None,
            data_seeds: None,
            preset: None,
            tokenizer: None,
            state_noise: None,
            perception: Some(perception.into()),
            keypoints,
            fast_state: None,
        }
    }

    #[test]
    fn the_fast_heads_perception_keys_are_typed_values() -> anyhow::Result<()> {
        let opts = options("conv", None);
        let keys = opts.fast_head_keys()?;
        assert_eq!(keys["obs_tokens"].as_bool(), Some(false));
        assert_eq!(keys["conv_stem"].as_array().map(Vec::len), Some(CONV_STEM.len()));
        assert!(keys["conv_channels"].as_integer().is_some_and(|c| c > 0));
        let opts = options("keypoints", Some(16));
        assert_eq!(opts.fast_head_keys()?["keypoints"].as_integer(), Some(16));
        let opts = options("nope", None);
        assert!(opts.fast_head_keys().is_err());
        Ok(())
    }
}
