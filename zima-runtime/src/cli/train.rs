//! `zima train --config STAGE.toml`: one training stage from a pipeline config with a `[train]`
//! section (see `zima_train::train::runner`): builds the tokenizer, text encoder and embodiment
//! from the config, and the trainer of the model the stage trains from the registry's `trainer`
//! role (`zima_train::train::trainer`: the factory registered under that model's component
//! name), loads the datasets, runs or resumes the stage. `zima distill --config STAGE.toml` is
//! the same runner restricted to the DMD stages ([`distill`]).

use anyhow::Context;
use std::path::Path;
use std::sync::Arc;
use zima_core::config::PipelineConfig;
use zima_core::embodiment::Embodiment;
use zima_core::model::{TextEncoder, Tokenizer};
use zima_core::normalizer::Normalizer;
use zima_core::plugin::{BuildContext, Registry};
use zima_train::data::{ClipSampler, Dataset, TopicMap};
use zima_train::parallel::Parallel;
use zima_train::train::runner::RobotRef;
use zima_train::train::{run_stage, ModelTrainer, Stage, StageInputs, StageSummary, TrainSection};

/// Runs the stage the config describes; `progress` shows a progress bar on a terminal.
pub fn train(registry: &Registry, config: &Path, progress: bool) -> anyhow::Result<StageSummary> {
    train_budgeted(registry, config, progress, None)
}

/// [`train`] with `max_minutes` (when given) in place of the config's `[train] max_minutes`.
pub fn train_budgeted(
    registry: &Registry,
    config: &Path,
    progress: bool,
    max_minutes: Option<f64>,
) -> anyhow::Result<StageSummary> {
    run(registry, config, progress, max_minutes, Parallel::default(), |_| Ok(()))
}

/// [`train_budgeted`] as one rank of the data-parallel job `job` ([`job`]): every rank runs
/// this with the same config; rank 0 alone writes the run folder.
pub fn train_in(
    registry: &Registry,
    config: &Path,
    progress: bool,
    max_minutes: Option<f64>,
    job: Parallel,
) -> anyhow::Result<StageSummary> {
    run(registry, config, progress, max_minutes, job, |_| Ok(()))
}

/// The job this process belongs to: one of the ranks of an MPI job when an MPI launcher
/// (`mpirun`, `srun`) started it, a single process otherwise. Started by a launcher without the
/// `mpi` feature it refuses (each process would train alone into the same run folder).
pub fn job() -> anyhow::Result<Parallel> {
    if !zima_train::parallel::launched_by_mpi() {
        return Ok(Parallel::default());
    }
    #[cfg(feature = "mpi")]
    {
        let world = zima_train::parallel::mpi::MpiWorld::init().map_err(anyhow::Error::msg)?;
        let job = Parallel::new(std::sync::Arc::new(world));
        // a job that loses a rank is ended by mpirun: SIGTERM to the others (SIGKILL a second
        // later), which finds them blocked in the step's all-reduce; each names where it was
        let (progress, rank, size) = (job.progress.clone(), job.comm.rank(), job.comm.size());
        if let Err(e) = ctrlc::set_handler(move || {
            eprintln!("{}", progress.report(rank, size, "stopped by a signal"));
            std::process::exit(143);
        }) {
            eprintln!("zima: rank {rank} of {size}: no report on a signal ({e})");
        }
        Ok(job)
    }
    #[cfg(not(feature = "mpi"))]
    anyhow::bail!(
        "zima was started by an MPI launcher (mpirun / srun) but built without the `mpi` feature: each process \
         would train alone into the same run folder (build with `--features mpi`, docs/training.md)"
    )
}

/// `zima distill`: [`train`] for a config whose stage is `distill_slow` or `distill_fast`
/// (docs/design.md §6: the Slow first, then the Fast head reading the distilled Slow's per-step
/// guidance); any other stage is an error naming it.
pub fn distill(registry: &Registry, config: &Path, progress: bool) -> anyhow::Result<StageSummary> {
    run(registry, config, progress, None, Parallel::default(), |stage| {
        anyhow::ensure!(
            matches!(stage, Stage::DistillSlow | Stage::DistillFast),
            "{}: `zima distill` runs stage 'distill_slow' or 'distill_fast', but train.stage is '{}' (use `zima train` for it)",
            config.display(),
            stage.name()
        );
        Ok(())
    })
}

/// Loads the config, checks its stage with `allow`, runs it.
fn run(
    registry: &Registry,
    config: &Path,
    progress: bool,
    max_minutes: Option<f64>,
    parallel: Parallel,
    allow: impl Fn(Stage) -> anyhow::Result<()>,
) -> anyhow::Result<StageSummary> {
    let lead = parallel.comm.rank() == 0;
    let cfg = PipelineConfig::from_file(config)?;
    cfg.check_sections(&["train", "policy", "topics", "eval"])?;
    let mut section: TrainSection = cfg.require("train", "what to train")?.parse()?;
    if max_minutes.is_some() {
        section.max_minutes = max_minutes;
    }
    allow(section.stage)?;
    let ctx = BuildContext::default();
    let tokenizer = registry.build::<dyn Tokenizer>(&cfg.require("tokenizer", "images → latents")?, &ctx)?;
    let text = registry.build::<dyn TextEncoder>(&cfg.require("text_encoder", "instructions → embeddings")?, &ctx)?;
    let embodiment = match cfg.section("embodiment") {
        Some(p) => Some(registry.build::<dyn Embodiment>(&p, &ctx)?),
        None => None,
    };
    // the trainer registered under the name of the component the stage trains
    let role = section.stage.trained_role();
    let model_params = cfg.require(role, "the model the stage trains")?;
    let model = registry.build::<dyn ModelTrainer>(&model_params, &ctx).with_context(|| {
        format!(
            "{}: stage '{}' trains the [{role}] component through its trainer (registered trainers: {})",
            cfg.file,
            section.stage.name(),
            registry.names::<dyn ModelTrainer>().join(", ")
        )
    })?;
    // a stage training an action head reads the config's world model, if any, frozen (stage
    // `fast` without one trains the head without guidance: the baseline)
    let world_model = match role {
        "action_head" => cfg.section("world_model"),
        _ => None,
    };
    let emb_name = embodiment.as_ref().map(|e| e.name().to_string()).unwrap_or_default();
    let normalizer = match &section.stats {
        Some(s) => {
            let n = Normalizer::load(&cfg.dir().join(s))?;
            n.check_embodiment(&emb_name)?;
            n
        }
        None => Normalizer::identity(&emb_name),
    };
    let topics = TopicMap::from_config(&cfg)?;
    // the further robots of a run over several, each built once with its normaliser
    let mut robots: Vec<(Box<dyn Embodiment>, Normalizer, Option<String>)> = Vec::new();
    let mut datasets = Vec::new();
    for (i, d) in section.data.iter().enumerate() {
        let name = format!("data[{i}]");
        let files = d.paths(cfg.dir(), &topics).with_context(|| format!("{}: [train] {name}", cfg.file))?;
        let robot = match &d.embodiment {
            Some(r) => Some(entry_robot(
                registry,
                &cfg,
                &section,
                &ctx,
                (&name, &emb_name),
                r,
                d.stats.as_deref(),
                &mut robots,
            )?),
            None => {
                anyhow::ensure!(
                    d.stats.is_none(),
                    "{}: [train] {name} sets `stats` without `embodiment` (the config's robot reads [train] stats)",
                    cfg.file
                );
                None
            }
        };
        let (ds_emb, emb): (String, Option<&dyn Embodiment>) = match robot {
            Some(k) => (robots[k].0.name().to_string(), Some(robots[k].0.as_ref())),
            None => (emb_name.clone(), embodiment.as_deref()),
        };
        let ds = if d.video_only {
            let mut eps = Vec::new();
            for f in &files {
                eps.extend(zima_train::data::load_video_episodes(f, &topics)?.episodes);
            }
            Dataset::new(&name, &ds_emb, d.weight, eps)
        } else {
            let (ds, warnings) = Dataset::load_files(&name, &ds_emb, d.weight, &files, &topics)?;
            for w in warnings {
                eprintln!("zima: warning: {w}");
            }
            match emb {
                Some(e) => ds.with_state_names(e.state_names()),
                None => ds,
            }
        };
        datasets.push(ds);
    }
    anyhow::ensure!(!datasets.is_empty(), "{}: [train] names no data", cfg.file);
    let mut sampler = ClipSampler::new(datasets, section.clip, section.augment, section.seed)
        .with_context(|| format!("{}: the datasets of [train]", cfg.file))?;
    // the Fast stages read a few frames of each clip: decode no other
    if let Some(frames) = section.stage.frames_read(sampler.spec()) {
        sampler = sampler
            .with_frames_read(&frames)
            .with_context(|| format!("{}: the frames stage '{}' reads", cfg.file, section.stage.name()))?;
    }
    let sampler = Arc::new(sampler);
    let inputs = StageInputs {
        tokenizer: tokenizer.as_ref(),
        text: text.as_ref(),
        embodiment: embodiment.as_deref(),
        normalizer,
        robots: robots.iter().map(|(e, n, _)| (e.as_ref(), n.clone())).collect(),
        world_model,
        sampler,
        out: cfg.dir().join(&section.out),
        parallel,
    };
    let out = inputs.out.clone();
    let summary = run_stage(&section, inputs, model, progress && lead)?;
    if !lead {
        return Ok(summary);
    }
    // The training time behind the stage's model: its own, and that of every stage whose model
    // it started from (each counted once: a union of run folders).
    let mut lineage = lineage(&cfg);
    lineage.insert(run_key(&out), summary.train_seconds);
    let text = serde_json::json!({
        "summary": summary,
        "lineage_seconds": lineage,
        "train_minutes_total": lineage.values().sum::<f64>() / 60.0,
    });
    let path = out.join(LINEAGE_FILE);
    std::fs::write(&path, serde_json::to_string_pretty(&text)?)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(summary)
}

/// The index in `robots` of data entry `name`'s robot `r` (built and its normaliser loaded on
/// first use): a robot named by two entries is one robot, with one normaliser. Its `stats`
/// are required when `[train] stats` is set (two robots fill the same slots with different
/// statistics); without either it is normalised by the identity, as the config's robot is.
/// The config's own robot (`own`) is refused: its entries leave `embodiment` out.
#[allow(clippy::too_many_arguments)]
fn entry_robot(
    registry: &Registry,
    cfg: &PipelineConfig,
    section: &TrainSection,
    ctx: &BuildContext,
    (name, own): (&str, &str),
    r: &RobotRef,
    stats: Option<&str>,
    robots: &mut Vec<(Box<dyn Embodiment>, Normalizer, Option<String>)>,
) -> anyhow::Result<usize> {
    let params = zima_core::config::ComponentParams::new(&cfg.file, &format!("train.{name}.embodiment"), r.table())
        .with_dir(cfg.dir());
    let emb = registry.build::<dyn Embodiment>(&params, ctx)?;
    anyhow::ensure!(
        emb.name() != own,
        "{}: [train] {name} names the config's own robot '{own}' as its `embodiment`: leave it out (the entry then \
         reads [embodiment] and [train] stats)",
        cfg.file
    );
    if let Some(k) = robots.iter().position(|(e, _, _)| e.name() == emb.name()) {
        anyhow::ensure!(
            robots[k].2.as_deref() == stats,
            "{}: [train] {name}: the robot '{}' is named by another entry with other `stats` ({:?} here, {:?} there)",
            cfg.file,
            emb.name(),
            stats,
            robots[k].2
        );
        return Ok(k);
    }
    let normalizer = match stats {
        Some(s) => {
            let place = || format!("{}: [train] {name}.stats", cfg.file);
            let n = Normalizer::load(&cfg.dir().join(s)).with_context(place)?;
            n.check_embodiment(emb.name()).with_context(place)?;
            n
        }
        None => {
            anyhow::ensure!(
                section.stats.is_none(),
                "{}: [train] {name} records the robot '{}': give its normaliser with `stats` ([train] stats \
                 normalises the config's robot only)",
                cfg.file,
                emb.name()
            );
            Normalizer::identity(emb.name())
        }
    };
    robots.push((emb, normalizer, stats.map(str::to_string)));
    Ok(robots.len() - 1)
}

/// The file a stage writes into its run folder: its summary and the training seconds of every
/// run folder behind its model (`lineage_seconds`, keyed by folder).
pub const LINEAGE_FILE: &str = "training_time.json";

fn run_key(dir: &Path) -> String {
    std::fs::canonicalize(dir).unwrap_or_else(|_| dir.to_path_buf()).display().to_string()
}

/// The training seconds of every run folder behind the checkpoints a config names
/// (`[tokenizer]`, `[world_model]` and `[action_head]` `checkpoint`s, the Fast head's
/// `slow_checkpoint`), read from the [`LINEAGE_FILE`] next to each; checkpoints without one
/// (not written by `zima train`) contribute nothing.
pub fn lineage(cfg: &PipelineConfig) -> std::collections::BTreeMap<String, f64> {
    let mut out = std::collections::BTreeMap::new();
    for (section, key) in [
        ("tokenizer", "checkpoint"),
        ("world_model", "checkpoint"),
        ("action_head", "checkpoint"),
        ("action_head", "slow_checkpoint"),
    ] {
        let Some(p) = cfg.section(section).and_then(|s| s.opt::<String>(key).ok().flatten()) else { continue };
        let Some(dir) = cfg.dir().join(p).parent().map(Path::to_path_buf) else { continue };
        let Ok(text) = std::fs::read_to_string(dir.join(LINEAGE_FILE)) else { continue };
        let Ok(v) = serde_json::from_str::<serde_json::Value>(&text) else { continue };
        if let Some(m) = v["lineage_seconds"].as_object() {
            for (k, s) in m {
                if let Some(s) = s.as_f64() {
                    out.insert(k.clone(), s);
                }
            }
        }
    }
    out
}
