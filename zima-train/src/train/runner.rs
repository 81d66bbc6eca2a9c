//! A training run of one stage from a `[train]` config section: data → samples → steps, with
//! atomic checkpoints, exact resume, metrics, a progress bar and a loss plot (`zima train`).
//!
//! Stages (docs/design.md §5–6): `tokenizer` (the causal VAE by reconstruction, [`super::tokenizer`]),
//! `video` (I, video-only Slow), `video_action` (II, Slow with states and actions), `post` (III,
//! Slow on the target robot), `fast` (III, Fast with the Slow frozen), `distill_slow` (DMD of the
//! Slow, [`super::dmd::SlowDmd`]), `distill_fast` (DMD of the Fast head, reading the guidance of
//! the Slow the config names — the distilled one — step by step). Each starts from the model
//! checkpoint the pipeline config names (the previous stage's output) and writes
//! `<out>/tokenizer.safetensors`, `<out>/slow.safetensors` or `<out>/fast.safetensors` at the
//! end.
//!
//! The sequential distillation of docs/design.md §6 is `post → distill_slow → fast (on the distilled
//! Slow) or an existing Fast → distill_fast` with `[world_model] checkpoint` naming the
//! distilled Slow: the Fast student's step `j` then consumes the guidance the distilled Slow
//! exported at its step `j` of its 2-step rollout.
//!
//! # Stage III for an embodiment new to the model: `[train] adapter = { … }`
//! With an `adapter` table, stage `post` trains the Slow specialisation jointly with a learned
//! native ↔ unified [`NativeAdapter`] ([`AdaptedPost`], see [`super::adapter`]): the samples'
//! unified states/actions come from the adapter's encoders applied to the datasets' native
//! states and actions (no URDF slot mapping, no global normaliser for them), and the run writes
//! `<out>/adapter.safetensors` next to `<out>/slow.safetensors` (the runtime's
//! `[policy] adapter` names it). Keys ([`AdapterSection`]; inline or as a `[train.adapter]` table):
//!
//! | key | meaning | default |
//! |---|---|---|
//! | `slots` | the unified coordinates (ascending, `< 100`) the codes occupy, e.g. the slots of the closest known robot | required |
//! | `relative` | actions chunk-relative to the chunk's first native state (needs native action dim = state dim, joint-position control) | `true` when the dims agree |
//! | `lambda_native` (alias `lambda_nat`) | weight of the native-space loss `mse(dec(û), ā)` | 1.0 |
//! | `lambda_rec` | weight of the encoder/decoder reconstruction terms | 1.0 |
//! | `schedule` | the adapter's learning rate (`{ kind = "constant", lr = … }`, as `slow.schedule`) | constant 1e-3 |
//! | `clip_norm` | the adapter's gradient clip | 1.0 |
//! | `fit_clips` | clips `0 … fit_clips − 1` of the sampler whose native states/actions fix the adapter's normalisation statistics | 64 |
//!
//! The metric rows add `adapter` (its loss) and `native` (the native-space part of the step),
//! the summary `adapter` (the file) and `native_before` / `native_after`: the native-space
//! error on a fixed evaluation batch (clips `0 … max(batch, 4) − 1`, fixed noise) when this
//! process started and at the end. The run checkpoint carries the adapter as group
//! `adapter` (weights + optimiser) and its config with the statistics in `extra.adapter`, so a
//! resumed run uses the same statistics and repeats the uninterrupted losses exactly. A bad key
//! or value is a [`RunnerError::Config`] naming `train.adapter.<key>`; with an `[embodiment]`
//! the data's native dims must match its state names and action spec.
//!
//! Step `n` trains on clips `n·batch … (n+1)·batch − 1` of the index-deterministic sampler, and
//! all its noise comes from `(seed, n)`: a run killed at any point and resumed from its last
//! checkpoint (weights + optimiser state + step) repeats the uninterrupted run's losses exactly.
// Errors here are cold (a run stops on the first one) and carry their file/key context inline.
#![allow(clippy::result_large_err)]

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use serde::{Deserialize, Serialize};
use zima_core::array::Array;
use zima_core::embodiment::{Embodiment, NativeChunk};
use zima_core::model::{TextEncoder, Tokenizer};
use zima_core::normalizer::Normalizer;
use zima_core::vectors::ActionChunk;
use zima_models::engine::optim::AdamW;

use crate::data::{AugmentConfig, ClipSampler, ClipSpec, PackedClip, Prefetcher};
use crate::run::{Checkpoint, MetricsLog, Progress, RunDir};

use super::tokenizer::VaeTrainConfig;
use super::trainer::{ModelTrainer, StageSetup, StageTrainer, StepData};
use super::{
    AdapterConfig, AdapterTrainConfig, DmdConfig, Ema, FastSample, FastTrainConfig, NativeClip, SlowSample,
    SlowTrainConfig,
};
use zima_core::config::ComponentParams;
use zima_models::engine::optim::LrSchedule;

/// Which stage a run trains.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    /// I: video pre-training of the Slow DiT.
    Video,
    /// II: video-action mid-training of the Slow DiT.
    VideoAction,
    /// III: Slow post-training on the target robot.
    Post,
    /// III: Fast training with the Slow frozen.
    Fast,
    /// DMD of the Fast head.
    DistillFast,
    /// DMD of the Slow world model.
    DistillSlow,
    /// The tokenizer (causal VAE) by reconstruction.
    Tokenizer,
}

impl Stage {
    /// Its name in configs and reports.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Video => "video",
            Stage::VideoAction => "video_action",
            Stage::Post => "post",
            Stage::Fast => "fast",
            Stage::DistillFast => "distill_fast",
            Stage::DistillSlow => "distill_slow",
            Stage::Tokenizer => "tokenizer",
        }
    }

    /// The config section whose component the stage trains (its trainer is registered under
    /// that component's name, [`super::trainer`]).
    pub fn trained_role(self) -> &'static str {
        match self {
            Stage::Video | Stage::VideoAction | Stage::Post | Stage::DistillSlow => "world_model",
            Stage::Fast | Stage::DistillFast => "action_head",
            Stage::Tokenizer => "tokenizer",
        }
    }

    /// Whether the stage needs an `[action_head]` Fast DiT.
    pub fn trains_fast(self) -> bool {
        matches!(self, Stage::Fast | Stage::DistillFast)
    }

    /// The clip frames the stage reads, when it reads only some of them: the Fast stages read
    /// the observation at each chunk start ([`ClipEncoder::fast_sample`]; frame 0 is also the
    /// Slow context). `None`: every frame. Pass it to
    /// [`crate::data::ClipSampler::with_frames_read`] to decode no other frame.
    pub fn frames_read(self, clip: &ClipSpec) -> Option<Vec<usize>> {
        self.trains_fast().then(|| (0..clip.chunks).map(|i| i * clip.frames_per_chunk).collect())
    }
}

/// The `[train]` section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainSection {
    /// The stage.
    pub stage: Stage,
    /// Optimiser steps of the run.
    pub steps: u64,
    /// Clips per step.
    #[serde(default = "four")]
    pub batch: usize,
    /// Steps between checkpoints.
    #[serde(default = "hundred")]
    pub checkpoint_every: u64,
    /// Steps between metric rows.
    #[serde(default = "ten")]
    pub log_every: u64,
    /// Checkpoints kept.
    #[serde(default = "three")]
    pub keep: usize,
    /// Seed of data and noise.
    #[serde(default)]
    pub seed: u64,
    /// Data prefetch workers.
    #[serde(default = "one")]
    pub workers: usize,
    /// CPU threads of the trainer.
    #[serde(default = "two")]
    pub threads: usize,
    /// Run folder (relative to the config file).
    pub out: String,
    /// Normaliser statistics (JSON; relative to the config file); identity when absent.
    #[serde(default)]
    pub stats: Option<String>,
    /// Datasets.
    #[serde(default)]
    pub data: Vec<DataEntry>,
    /// Clip geometry.
    #[serde(default)]
    pub clip: ClipSpec,
    /// Augmentation.
    #[serde(default)]
    pub augment: AugmentConfig,
    /// Slow stages' settings.
    #[serde(default)]
    pub slow: SlowTrainConfig,
    /// Fast stage's settings.
    #[serde(default)]
    pub fast: FastTrainConfig,
    /// DMD settings (both distillation stages).
    #[serde(default)]
    pub dmd: DmdConfig,
    /// Tokenizer stage's settings.
    #[serde(default)]
    pub tokenizer: VaeTrainConfig,
    /// Stage `post` for a new embodiment: the learned native ↔ unified adapter (module docs).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub adapter: Option<AdapterSection>,
    /// A wall-time budget: the stage ends, with a checkpoint, once its optimiser loop has run
    /// this many minutes over all its runs (a resumed run counts the time before), even short of
    /// `steps`; a later run trains further only with a larger budget (or none). Which step the
    /// budget ends at depends on the machine, so two runs need not stop at the same step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_minutes: Option<f64>,
    /// An exponential moving average of the stage's model weights with this decay (e.g.
    /// `0.999`), written as the stage's model instead of the last weights ([`super::ema`]);
    /// absent: the last weights.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ema: Option<f32>,
}

impl TrainSection {
    /// The section with every optional key at its default (what a config that names only
    /// `stage`, `steps` and `out` reads as): a program writing configs sets the rest by field.
    pub fn new(stage: Stage, steps: u64, out: impl Into<String>) -> Self {
        Self {
            stage,
            steps,
            batch: four(),
            checkpoint_every: hundred(),
            log_every: ten(),
            keep: three(),
            seed: 0,
            workers: one(),
            threads: two(),
            out: out.into(),
            stats: None,
            data: Vec::new(),
            clip: ClipSpec::default(),
            augment: AugmentConfig::default(),
            slow: SlowTrainConfig::default(),
            fast: FastTrainConfig::default(),
            dmd: DmdConfig::default(),
            tokenizer: VaeTrainConfig::default(),
            adapter: None,
            max_minutes: None,
            ema: None,
        }
    }

    /// The section as the text of a config file's `[train]` table (and its sub-tables). A
    /// float that is exactly an `f32` is written as that `f32`'s shortest decimal (`0.01`,
    /// not `0.009999999776482582`), which reads back as the same `f32`.
    pub fn to_toml(&self) -> Result<String, RunnerError> {
        let err = |e: &dyn std::fmt::Display| RunnerError::Config(format!("[train]: {e}"));
        let mut train = toml::Value::try_from(self).map_err(|e| err(&e))?;
        shortest_floats(&mut train);
        let mut file = toml::Table::new();
        file.insert("train".into(), train);
        toml::to_string(&file).map_err(|e| err(&e))
    }
}

/// Rewrites every float of `v` that an `f32` represents exactly as that `f32`'s shortest
/// decimal (see [`TrainSection::to_toml`]).
fn shortest_floats(v: &mut toml::Value) {
    match v {
        toml::Value::Float(x) => {
            let narrow = *x as f32;
            if f64::from(narrow) == *x && narrow.is_finite() {
                if let Ok(short) = narrow.to_string().parse::<f64>() {
                    *x = short;
                }
            }
        }
        toml::Value::Array(items) => items.iter_mut().for_each(shortest_floats),
        toml::Value::Table(t) => t.iter_mut().for_each(|(_, v)| shortest_floats(v)),
        _ => {}
    }
}

/// `[train] adapter = { … }` (see the [module docs](self) for every key).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdapterSection {
    /// Unified coordinates the codes occupy (ascending, `< 100`).
    pub slots: Vec<usize>,
    /// Chunk-relative native actions; default: when native action and state dims agree.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub relative: Option<bool>,
    /// Weight of the native-space loss.
    #[serde(default = "AdapterSection::default_lambda_native", alias = "lambda_nat")]
    pub lambda_native: f32,
    /// Weight of the reconstruction terms.
    #[serde(default = "AdapterSection::default_lambda_rec")]
    pub lambda_rec: f32,
    /// The adapter's learning-rate schedule.
    #[serde(default = "AdapterSection::default_schedule")]
    pub schedule: LrSchedule,
    /// The adapter's gradient clip.
    #[serde(default = "AdapterSection::default_clip_norm")]
    pub clip_norm: f32,
    /// Clips whose native states/actions fix the normalisation statistics.
    #[serde(default = "AdapterSection::default_fit_clips")]
    pub fit_clips: usize,
}

impl AdapterSection {
    fn default_lambda_native() -> f32 {
        AdapterTrainConfig::default().lambda_native
    }
    fn default_lambda_rec() -> f32 {
        AdapterTrainConfig::default().lambda_rec
    }
    fn default_schedule() -> LrSchedule {
        AdapterTrainConfig::default().schedule
    }
    fn default_clip_norm() -> f32 {
        AdapterTrainConfig::default().clip_norm
    }
    fn default_fit_clips() -> usize {
        64
    }

    /// The joint-training settings.
    pub fn train_config(&self) -> AdapterTrainConfig {
        AdapterTrainConfig {
            lambda_native: self.lambda_native,
            lambda_rec: self.lambda_rec,
            schedule: self.schedule,
            clip_norm: self.clip_norm,
        }
    }

    /// Checks every value, naming the key (`train.adapter.<key>`).
    pub fn validate(&self) -> Result<(), RunnerError> {
        let bad = |key: &str, msg: String| Err(RunnerError::Config(format!("train.adapter.{key}: {msg}")));
        if self.slots.is_empty() {
            return bad("slots", "must name at least one unified slot".into());
        }
        if self.slots.windows(2).any(|w| w[0] >= w[1]) || self.slots.iter().any(|s| *s >= zima_core::slots::SLOT_DIM) {
            return bad(
                "slots",
                format!("must be ascending unified coordinates < {}, got {:?}", zima_core::slots::SLOT_DIM, self.slots),
            );
        }
        for (key, v, zero_ok) in [
            ("lambda_native", self.lambda_native, true),
            ("lambda_rec", self.lambda_rec, true),
            ("clip_norm", self.clip_norm, false),
        ] {
            if !v.is_finite() || v < 0.0 || (!zero_ok && v == 0.0) {
                return bad(key, format!("must be a finite number {} 0, got {v}", if zero_ok { "≥" } else { ">" }));
            }
        }
        if self.lambda_native == 0.0 && self.lambda_rec == 0.0 {
            return bad("lambda_native", "and lambda_rec are both 0: the adapter would not learn".into());
        }
        let lr = self.schedule.lr(0).max(self.schedule.lr(u64::MAX / 2));
        if !lr.is_finite() || lr < 0.0 {
            return bad("schedule", format!("needs a finite non-negative rate, got {lr}"));
        }
        if self.fit_clips == 0 {
            return bad("fit_clips", "must be > 0".into());
        }
        Ok(())
    }
}

fn one() -> usize {
    1
}
fn two() -> usize {
    2
}
fn three() -> usize {
    3
}
fn four() -> usize {
    4
}
fn ten() -> u64 {
    10
}
fn hundred() -> u64 {
    100
}

/// One dataset of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataEntry {
    /// MCAP files (relative to the config file). An entry with `*`, `?` or `[…]` is a glob
    /// pattern (e.g. `"data/*.mcap"`), expanded in sorted order by [`DataEntry::paths`].
    pub files: Vec<String>,
    /// Mixing weight.
    #[serde(default = "unit")]
    pub weight: f64,
    /// Frames only (no states/actions).
    #[serde(default)]
    pub video_only: bool,
    /// The robot that recorded these files when it is not the config's `[embodiment]` (a run
    /// over several robots): a registered embodiment's name, or the table of its parameters
    /// (`{ component = "…", … }`, as an `[embodiment]` section). Its states and actions are
    /// placed in the shared slots by it and normalised by [`DataEntry::stats`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub embodiment: Option<RobotRef>,
    /// Normaliser statistics of [`DataEntry::embodiment`] (JSON, relative to the config file);
    /// required with it when `[train] stats` is set, since two robots fill the same slots with
    /// different statistics.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stats: Option<String>,
}

/// A data entry's robot: a registered embodiment's name, or its parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum RobotRef {
    /// A registered embodiment with its default parameters.
    Name(String),
    /// An embodiment's parameters (`component` and its keys).
    Params(toml::Table),
}

impl RobotRef {
    /// The parameters to build the embodiment from (`{ component = name }` for a name).
    pub fn table(&self) -> toml::Table {
        match self {
            RobotRef::Name(n) => toml::Table::from_iter([("component".to_string(), toml::Value::String(n.clone()))]),
            RobotRef::Params(t) => t.clone(),
        }
    }
}

fn unit() -> f64 {
    1.0
}

impl DataEntry {
    /// An entry of these files at weight 1; `video_only`: frames only.
    pub fn new(files: Vec<String>, video_only: bool) -> Self {
        Self { files, weight: unit(), video_only, embodiment: None, stats: None }
    }

    /// The files of this entry, relative to `dir` (the config file's folder), with glob patterns
    /// expanded in sorted order, rosbag2 folders replaced by their MCAP files and LeRobot
    /// datasets by their converted episodes (with `topics`: [`crate::data::expand_sources`]).
    /// A pattern that matches no file, or is malformed, is an error naming it; a plain name is
    /// passed through (a missing file is reported when it is opened).
    pub fn paths(&self, dir: &std::path::Path, topics: &crate::data::TopicMap) -> Result<Vec<PathBuf>, RunnerError> {
        let out = self.matched(dir)?;
        crate::data::expand_sources(&out, topics).map_err(|e| RunnerError::Config(e.to_string()))
    }

    fn matched(&self, dir: &std::path::Path) -> Result<Vec<PathBuf>, RunnerError> {
        let mut out = Vec::new();
        for f in &self.files {
            let path = dir.join(f);
            if !f.contains(['*', '?', '[']) {
                out.push(path);
                continue;
            }
            let pattern = path.to_string_lossy().into_owned();
            let entries =
                glob::glob(&pattern).map_err(|e| RunnerError::Config(format!("data file pattern '{f}': {e}")))?;
            let mut matched = Vec::new();
            for e in entries {
                matched.push(e.map_err(|e| RunnerError::Config(format!("data file pattern '{f}': {e}")))?);
            }
            if matched.is_empty() {
                return Err(RunnerError::Config(format!(
                    "data file pattern '{f}' matches no file (in {})",
                    dir.display()
                )));
            }
            matched.sort();
            out.extend(matched);
        }
        Ok(out)
    }
}

/// What a run reports at the end (the JSON line of `zima train`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StageSummary {
    /// Stage name.
    pub stage: String,
    /// Steps done in total (including before a resume).
    pub steps: u64,
    /// Step the run resumed from (0 for a fresh run).
    pub resumed_from: u64,
    /// Loss of the first step of this process.
    pub first_loss: f32,
    /// Loss of the last step.
    pub last_loss: f32,
    /// Training samples per second of this process.
    pub samples_per_s: f64,
    /// Wall time of the stage's optimiser loop over all its runs (seconds).
    pub train_seconds: f64,
    /// Whether the stage ended on its `max_minutes` budget before `steps`.
    pub budget_reached: bool,
    /// The model written at the end.
    pub model: String,
    /// The adapter written at the end (stage `post` with `adapter`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub adapter: Option<String>,
    /// With `adapter`: the native-space error `mse(dec(û), ā)` on a fixed evaluation batch
    /// (clips `0 … max(batch, 4) − 1`, fixed noise) when this process started training.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub native_before: Option<f32>,
    /// The same error at the end.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub native_after: Option<f32>,
    /// Ranks of the data-parallel job (1: one process); `samples_per_s` counts the whole
    /// job's samples.
    pub ranks: usize,
    /// With several ranks: the gradient all-reduces.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub allreduce: Option<AllreduceReport>,
}

/// Errors of a run.
#[derive(Debug, thiserror::Error)]
pub enum RunnerError {
    /// Bad configuration.
    #[error("{0}")]
    Config(String),
    /// Training failed.
    #[error("{0}")]
    Train(#[from] super::TrainError),
    /// Run files.
    #[error("{0}")]
    Run(#[from] crate::run::RunError),
    /// Data.
    #[error("{0}")]
    Clip(#[from] crate::data::ClipError),
    /// Models.
    #[error("{0}")]
    Model(#[from] zima_core::model::ModelError),
    /// Engine.
    #[error("{0}")]
    Engine(#[from] zima_models::engine::EngineError),
}

/// The components a run uses (built from the pipeline config by the caller).
pub struct StageInputs<'a> {
    /// Images → latents.
    pub tokenizer: &'a dyn Tokenizer,
    /// Instructions → embeddings.
    pub text: &'a dyn TextEncoder,
    /// The robot (required for stages with actions).
    pub embodiment: Option<&'a dyn Embodiment>,
    /// Normaliser of states and actions.
    pub normalizer: Normalizer,
    /// The further robots of a run over several ([`DataEntry::embodiment`]), each with its
    /// normaliser: a clip recorded by one of them (its dataset's embodiment name) is encoded
    /// through it, every other clip through `embodiment` and `normalizer`.
    pub robots: Vec<(&'a dyn Embodiment, Normalizer)>,
    /// The config's `[world_model]` section, when a stage reads a world model it does not
    /// train (the frozen Slow that guides a Fast head).
    pub world_model: Option<ComponentParams>,
    /// The data.
    pub sampler: Arc<ClipSampler>,
    /// Run folder.
    pub out: PathBuf,
    /// The ranks of a data-parallel job ([`crate::parallel`]; one process by default).
    pub parallel: crate::parallel::Parallel,
}

/// Packed clips → training samples.
pub struct ClipEncoder<'a> {
    tokenizer: &'a dyn Tokenizer,
    text: &'a dyn TextEncoder,
    embodiment: Option<&'a dyn Embodiment>,
    normalizer: &'a Normalizer,
    robots: &'a [(&'a dyn Embodiment, Normalizer)],
    chunks: usize,
    horizon: usize,
    cache: Mutex<HashMap<String, Array>>,
}

impl<'a> ClipEncoder<'a> {
    /// An encoder for clips of `chunks` transitions and `horizon` actions.
    pub fn new(
        tokenizer: &'a dyn Tokenizer,
        text: &'a dyn TextEncoder,
        embodiment: Option<&'a dyn Embodiment>,
        normalizer: &'a Normalizer,
        chunks: usize,
        horizon: usize,
    ) -> Self {
        Self {
            tokenizer,
            text,
            embodiment,
            normalizer,
            robots: &[],
            chunks,
            horizon,
            cache: Mutex::new(HashMap::new()),
        }
    }

    /// The same encoder reading the clips of `robots` ([`StageInputs::robots`]) through their
    /// own embodiment and normaliser.
    pub fn with_robots(mut self, robots: &'a [(&'a dyn Embodiment, Normalizer)]) -> Self {
        self.robots = robots;
        self
    }

    /// The embodiment and normaliser of a clip's robot.
    fn robot(&self, clip: &PackedClip) -> Result<(&'a dyn Embodiment, &'a Normalizer), RunnerError> {
        if let Some((e, n)) = self.robots.iter().find(|(e, _)| e.name() == clip.embodiment) {
            return Ok((*e, n));
        }
        let emb =
            self.embodiment.ok_or_else(|| RunnerError::Config("stages with actions need an [embodiment]".into()))?;
        Ok((emb, self.normalizer))
    }

    fn text(&self, s: &str) -> Result<Array, RunnerError> {
        if let Ok(c) = self.cache.lock() {
            if let Some(a) = c.get(s) {
                return Ok(a.clone());
            }
        }
        let a = self.text.encode(s)?;
        if let Ok(mut c) = self.cache.lock() {
            c.insert(s.to_string(), a.clone());
        }
        Ok(a)
    }

    fn frames(&self, clip: &PackedClip, range: std::ops::Range<usize>) -> Result<Array, RunnerError> {
        let len = clip.frames.len() / clip.num_frames.max(1);
        let data = clip.frames[range.start * len..range.end * len].to_vec();
        let (h, w) = (3 * clip.canvas.row_height, clip.canvas.width);
        let video = Array::new(vec![range.len(), 3, h, w], data)
            .map_err(|e| RunnerError::Config(format!("clip {}: {e}", clip.index)))?;
        Ok(self.tokenizer.encode_views(&video, clip.view_mask)?)
    }

    fn relative(&self, clip: &PackedClip, from: usize, to: usize, state: &[f64]) -> Result<ActionChunk, RunnerError> {
        let (emb, normalizer) = self.robot(clip)?;
        let acts =
            clip.actions.as_ref().ok_or_else(|| RunnerError::Config(format!("clip {} has no actions", clip.index)))?;
        let d = acts.dim;
        let native = NativeChunk { dim: d, values: acts.values[from * d..to * d].to_vec() };
        let mut rel = emb
            .encode_actions_relative(&native, state)
            .map_err(|e| RunnerError::Config(format!("clip {} ({}): {e}", clip.index, clip.path.display())))?;
        normalizer.normalize_chunk(&mut rel);
        Ok(rel)
    }

    fn state(&self, clip: &PackedClip, native: &[f64]) -> Result<zima_core::vectors::StateVec, RunnerError> {
        let (emb, normalizer) = self.robot(clip)?;
        let mut s = emb
            .encode_state(native)
            .map_err(|e| RunnerError::Config(format!("clip {} ({}): {e}", clip.index, clip.path.display())))?;
        normalizer.normalize_state(&mut s);
        Ok(s)
    }

    /// A Slow clip (video-only when the clip has no states/actions or `video_only`).
    pub fn slow_sample(&self, clip: &PackedClip, video_only: bool) -> Result<SlowSample, RunnerError> {
        let latents = self.frames(clip, 0..clip.num_frames)?;
        let text = self.text(&clip.instruction)?;
        let (states, actions) = match (&clip.states, &clip.actions, video_only) {
            (Some(st), Some(_), false) => {
                let na = self.horizon / self.chunks.max(1);
                let mut ss = Vec::with_capacity(self.chunks);
                let mut aa = Vec::with_capacity(self.chunks);
                for i in 0..self.chunks {
                    let native = st
                        .get(i)
                        .ok_or_else(|| RunnerError::Config(format!("clip {}: {} states", clip.index, st.len())))?;
                    ss.push(self.state(clip, native)?);
                    aa.push(self.relative(clip, i * na, (i + 1) * na, native)?);
                }
                (Some(ss), Some(aa))
            }
            _ => (None, None),
        };
        Ok(SlowSample { latents, view_mask: clip.view_mask, states, actions, text })
    }

    /// A native clip for [`AdaptedPost`]: latents, text, the `K` native chunk-start states and
    /// their `H/K`-step native chunks (no embodiment mapping, no normaliser).
    pub fn native_clip(&self, clip: &PackedClip) -> Result<NativeClip, RunnerError> {
        let (states, actions) = native_steps(
            clip.index,
            &clip.path,
            clip.states.as_deref(),
            clip.actions.as_ref(),
            self.chunks,
            self.horizon,
        )?;
        Ok(NativeClip {
            latents: self.frames(clip, 0..clip.num_frames)?,
            view_mask: clip.view_mask,
            states,
            actions,
            text: self.text(&clip.instruction)?,
        })
    }

    /// A Fast sample at transition `i` of a clip: observation and state at the start of
    /// transition `i` (RTC offset δ = i·H/K), the chunk from there padded to H; the Slow
    /// context is the clip's first frame.
    pub fn fast_sample(&self, clip: &PackedClip, i: usize, frames_per_chunk: usize) -> Result<FastSample, RunnerError> {
        let st =
            clip.states.as_ref().ok_or_else(|| RunnerError::Config(format!("clip {} has no states", clip.index)))?;
        let na = self.horizon / self.chunks.max(1);
        let i = i.min(self.chunks - 1);
        let delta = i * na;
        let f = i * frames_per_chunk;
        let native =
            st.get(i).ok_or_else(|| RunnerError::Config(format!("clip {}: {} states", clip.index, st.len())))?;
        let mut chunk = self.relative(clip, delta, self.horizon, native)?;
        // pad to H: the δ padded steps are masked out
        let valid = chunk.horizon();
        let mut padded = ActionChunk::zeros(self.horizon, chunk.mask);
        padded.values[..chunk.values.len()].copy_from_slice(&chunk.values);
        for k in valid..self.horizon {
            padded.step_mask[k] = false;
        }
        chunk = padded;
        Ok(FastSample {
            slow_context: self.frames(clip, 0..1)?,
            slow_state: self.state(clip, &st[0])?,
            obs: self.frames(clip, f..f + 1)?,
            view_mask: clip.view_mask,
            state: self.state(clip, native)?,
            actions: chunk,
            text: self.text(&clip.instruction)?,
            context_key: Some(context_key(clip)),
        })
    }
}

/// The identity of a clip's first frame (file, episode, frame index): what the Fast samples of
/// one Slow context share.
fn context_key(clip: &PackedClip) -> u64 {
    use std::hash::{Hash, Hasher};
    let mut h = std::collections::hash_map::DefaultHasher::new();
    (&clip.path, &clip.episode, clip.start).hash(&mut h);
    h.finish()
}

/// The `K` chunk-start native states of a clip and their `horizon / K`-step native chunks.
fn native_steps(
    index: u64,
    path: &std::path::Path,
    states: Option<&[Vec<f64>]>,
    actions: Option<&NativeChunk>,
    chunks: usize,
    horizon: usize,
) -> Result<(Vec<Vec<f64>>, Vec<NativeChunk>), RunnerError> {
    let (Some(st), Some(acts)) = (states, actions) else {
        return Err(RunnerError::Config(format!(
            "clip {index} ({}) has no states/actions: train.adapter trains on robot data, not video-only data",
            path.display()
        )));
    };
    let na = horizon / chunks.max(1);
    let d = acts.dim;
    if st.len() < chunks || d == 0 || acts.values.len() < chunks * na * d {
        return Err(RunnerError::Config(format!(
            "clip {index} ({}): {} states and {} action values of dim {d}, expected {chunks} states and {chunks}×{na} actions",
            path.display(),
            st.len(),
            acts.values.len()
        )));
    }
    let chunked = (0..chunks)
        .map(|i| NativeChunk { dim: d, values: acts.values[i * na * d..(i + 1) * na * d].to_vec() })
        .collect();
    Ok((st[..chunks].to_vec(), chunked))
}

/// A fresh adapter for stage `post`: its statistics from clips `0 … fit_clips − 1` of the
/// sampler; with an embodiment, the native dims must match it.
pub(super) fn fit_adapter(
    a: &AdapterSection,
    inputs: &StageInputs<'_>,
    chunks: usize,
    horizon: usize,
) -> Result<AdapterConfig, RunnerError> {
    let mut pairs = Vec::new();
    for i in 0..a.fit_clips as u64 {
        let clip = inputs.sampler.sample(i)?;
        let (states, actions) =
            native_steps(i, &clip.path, clip.states.as_deref(), clip.actions.as_ref(), chunks, horizon)?;
        pairs.extend(states.into_iter().zip(actions));
    }
    let name = inputs.embodiment.map(|e| e.name().to_string()).unwrap_or_else(|| "native".into());
    let cfg = AdapterConfig::from_data_with(&name, a.slots.clone(), a.relative, &pairs).map_err(|e| {
        RunnerError::Config(format!("train.adapter{}: {e}", if a.relative.is_some() { ".relative" } else { "" }))
    })?;
    if let Some(emb) = inputs.embodiment {
        check_native_dims(&cfg, emb).map_err(|e| RunnerError::Config(format!("train.adapter: {e}")))?;
    }
    Ok(cfg)
}

/// Whether an adapter's native dims match an embodiment's (the message names both).
pub fn check_native_dims(cfg: &AdapterConfig, emb: &dyn Embodiment) -> Result<(), String> {
    let (n, d) = (emb.state_names().len(), emb.action_spec().len());
    if cfg.state_dim != n || cfg.action_dim != d {
        return Err(format!(
            "the adapter (embodiment '{}') has native state/action dims {}/{}, the embodiment '{}' has {n}/{d}",
            cfg.embodiment,
            cfg.state_dim,
            cfg.action_dim,
            emb.name()
        ));
    }
    Ok(())
}

/// Runs (or resumes) one stage with the trainer `model` starts ([`super::trainer`]);
/// `progress` selects how progress is shown.
pub fn run_stage(
    section: &TrainSection,
    inputs: StageInputs<'_>,
    model: Box<dyn ModelTrainer>,
    progress: bool,
) -> Result<StageSummary, RunnerError> {
    let stage = section.stage;
    if section.batch == 0 || section.steps == 0 {
        return Err(RunnerError::Config("train.batch and train.steps must be > 0".into()));
    }
    if !model.stages().contains(&stage) {
        let names: Vec<&str> = model.stages().iter().map(|s| s.name()).collect();
        return Err(RunnerError::Config(format!(
            "the [{}] component trains stages {names:?}, not '{}'",
            stage.trained_role(),
            stage.name()
        )));
    }
    validate_adapter(section)?;
    let par = inputs.parallel.clone();
    let (rank, ranks) = (par.comm.rank(), par.comm.size());
    let lead = rank == 0;
    if !section.batch.is_multiple_of(ranks) {
        return Err(RunnerError::Config(format!(
            "train.batch = {} is not a multiple of the job's {ranks} ranks (each takes an equal share)",
            section.batch
        )));
    }
    if ranks > 1 {
        agree(&par, "the config", config_hash(section, &inputs))?;
    }
    let run = if lead {
        let run = RunDir::create_or_open(&inputs.out)?;
        run.write_config(&serde_json::to_value(section).map_err(|e| RunnerError::Config(e.to_string()))?)?;
        par.comm.gather_u64(0);
        run
    } else {
        // the run folder exists once rank 0 has made it
        par.comm.gather_u64(0);
        RunDir::create_or_open(&inputs.out)?
    };
    let latest = run.load_latest()?;
    if ranks > 1 {
        agree(
            &par,
            "the checkpoint to resume from (every rank reads the run folder)",
            latest.as_ref().map_or(0, |c| c.step),
        )?;
    }
    let mut trainer = model.start(&StageSetup { section, inputs: &inputs, latest: latest.as_ref() })?;
    let cfg = trainer.model_config();
    let (start, prior_s) = match &latest {
        Some(ck) if lead => resume(trainer.as_mut(), &run, ck)?,
        Some(ck) => load_checkpoint(trainer.as_mut(), ck)?,
        None => (0, 0.0),
    };
    let mut ema = section.ema.map(|decay| start_ema(trainer.as_mut(), decay, latest.as_ref())).transpose()?;
    // rows are logged by step index; the checkpoint at `start` covers rows 0..start−1 (a row
    // the killed run wrote for step `start` is dropped, it is redone)
    let mut metrics = match (lead, start) {
        (false, _) => None,
        (true, 0) => Some(MetricsLog::create(run.metrics_path())?),
        (true, _) => Some(run.metrics(Some(start - 1))?),
    };
    let encoder = ClipEncoder::new(
        inputs.tokenizer,
        inputs.text,
        inputs.embodiment,
        &inputs.normalizer,
        cfg.video.chunks,
        cfg.action.horizon,
    )
    .with_robots(&inputs.robots);
    let data = StepData {
        encoder: &encoder,
        sampler: &inputs.sampler,
        video_only: stage == Stage::Video,
        chunks: cfg.video.chunks,
        frames_per_chunk: section.clip.frames_per_chunk,
        batch: section.batch,
    };
    let local = section.batch / ranks;
    let mut prefetch = Prefetcher::sharded(
        inputs.sampler.clone(),
        start * local as u64,
        section.workers.max(1),
        2 * local,
        (section.batch, rank, ranks),
    )?;
    let mut bar = progress_bar(stage, section.steps, progress && lead);
    bar.set_position(start);
    let t0 = Instant::now();
    let (mut first, mut last) = (f32::NAN, f32::NAN);
    trainer.begin(&data, section)?;
    let budget_s = budget_seconds(section.max_minutes)?;
    // a budget already spent by the runs before ends the stage where they left it
    let mut budget_reached = budget_s.is_some_and(|b| prior_s >= b) && start < section.steps;
    let mut done_steps = start;
    par.progress.start(stage.name(), start);
    for step in start..section.steps {
        if budget_reached {
            break;
        }
        par.progress.step(step);
        let mut clips = Vec::with_capacity(local);
        for _ in 0..local {
            clips.push(prefetch.next()?);
        }
        let (loss, mut row) = match trainer.step(&clips, &data, step) {
            Ok(r) => r,
            Err(e) if ranks > 1 => {
                eprintln!("zima: rank {rank} of {ranks}: stage '{}' failed at step {step}: {e}", stage.name());
                return Err(e);
            }
            Err(e) => return Err(e),
        };
        let loss = if ranks > 1 { mean_over_ranks(&par, loss, &mut row) } else { loss };
        if let Some(e) = &mut ema {
            e.update(model_store(trainer.as_mut())?)?;
        }
        if first.is_nan() {
            first = loss;
        }
        last = loss;
        bar.step(step + 1, Some(loss as f64));
        if let Some(m) = &mut metrics {
            if step % section.log_every.max(1) == 0 || step + 1 == section.steps {
                m.log(step, &row)?;
            }
        }
        let done = step + 1;
        done_steps = done;
        let trained_s = prior_s + t0.elapsed().as_secs_f64();
        budget_reached = budget_s.is_some_and(|b| trained_s >= b) && done < section.steps;
        if ranks > 1 && budget_s.is_some() {
            // rank 0's clock decides, so that every rank stops at the same step
            let mut flag = [if lead && budget_reached { 1.0 } else { 0.0 }];
            par.comm.sum_f64(&mut flag);
            budget_reached = flag[0] > 0.0;
        }
        if done % section.checkpoint_every.max(1) == 0 || done == section.steps || budget_reached {
            if lead {
                let ck = stage_checkpoint(done, &cfg, &inputs.normalizer, trained_s, budget_reached)?;
                save_checkpoint(trainer.as_mut(), ema.as_ref(), &run, ck, section.keep)?;
                if ranks > 1 {
                    // where a job that loses a rank can resume from
                    eprintln!("zima: rank 0 of {ranks}: checkpoint at step {done}");
                }
            }
            par.progress.checkpoint(done);
        }
    }
    bar.finish();
    let this_run_s = t0.elapsed().as_secs_f64();
    let allreduce = (ranks > 1).then(|| allreduce_report(&par, trainer.as_mut())).transpose()?;
    if !lead {
        return Ok(StageSummary {
            stage: stage.name().to_string(),
            steps: done_steps,
            resumed_from: start,
            first_loss: first,
            last_loss: last,
            samples_per_s: (done_steps.saturating_sub(start) as usize * section.batch) as f64 / this_run_s.max(1e-9),
            train_seconds: prior_s + this_run_s,
            budget_reached,
            model: String::new(),
            adapter: None,
            native_before: None,
            native_after: None,
            ranks,
            allreduce,
        });
    }
    let _ = run.plot_metrics(&["loss"], &format!("{} loss", stage.name()));
    // the average becomes the model: written, and what an adapter's evaluation below sees
    if let Some(e) = &ema {
        let store = model_store(trainer.as_mut())?;
        *store = e.averaged(store)?;
    }
    let model = trainer.save_model(run.root())?;
    let outputs = trainer.finish(run.root(), section)?;
    let done = done_steps.saturating_sub(start);
    Ok(StageSummary {
        stage: stage.name().to_string(),
        steps: done_steps,
        resumed_from: start,
        first_loss: first,
        last_loss: last,
        samples_per_s: (done as usize * section.batch) as f64 / this_run_s.max(1e-9),
        train_seconds: if done > 0 { prior_s + this_run_s } else { prior_s },
        budget_reached,
        model: model.display().to_string(),
        adapter: outputs.adapter,
        native_before: outputs.native_before,
        native_after: outputs.native_after,
        ranks,
        allreduce,
    })
}

/// Refuses to go on unless every rank has the same `value` of `what`, naming the ranks that
/// differ from rank 0.
fn agree(par: &crate::parallel::Parallel, what: &str, value: u64) -> Result<(), RunnerError> {
    let all = par.comm.gather_u64(value);
    let differ: Vec<usize> = (0..all.len()).filter(|&r| all[r] != all[0]).collect();
    if differ.is_empty() {
        return Ok(());
    }
    Err(RunnerError::Config(format!(
        "the ranks disagree on {what}: ranks {differ:?} differ from rank 0 ({:?} against {:#x})",
        differ.iter().map(|&r| format!("{:#x}", all[r])).collect::<Vec<_>>(),
        all[0]
    )))
}

/// What every rank must share: the stage's settings and the data it samples.
fn config_hash(section: &TrainSection, inputs: &StageInputs<'_>) -> u64 {
    use std::hash::{Hash, Hasher};
    let mut h = std::collections::hash_map::DefaultHasher::new();
    serde_json::to_string(section).unwrap_or_default().hash(&mut h);
    let sa = &inputs.sampler;
    (sa.seed(), sa.num_datasets()).hash(&mut h);
    for i in 0..sa.num_datasets() {
        sa.valid_starts(i).hash(&mut h);
        sa.dataset(i).map(|d| d.episodes.len()).hash(&mut h);
    }
    inputs.normalizer.to_json().hash(&mut h);
    h.finish()
}

/// The loss and every number of the metrics row averaged over the ranks (each rank's are
/// of its shard); the row's fields are the same on every rank.
fn mean_over_ranks(par: &crate::parallel::Parallel, loss: f32, row: &mut serde_json::Value) -> f32 {
    fn leaves<'a>(v: &'a mut serde_json::Value, out: &mut Vec<&'a mut serde_json::Value>) {
        match v {
            serde_json::Value::Number(_) => out.push(v),
            serde_json::Value::Object(m) => m.values_mut().for_each(|x| leaves(x, out)),
            serde_json::Value::Array(a) => a.iter_mut().for_each(|x| leaves(x, out)),
            _ => {}
        }
    }
    let mut nums = Vec::new();
    leaves(row, &mut nums);
    let mut vals: Vec<f64> = nums.iter().map(|v| v.as_f64().unwrap_or(0.0)).collect();
    vals.push(f64::from(loss));
    par.comm.sum_f64(&mut vals);
    let n = par.comm.size() as f64;
    for (v, s) in nums.into_iter().zip(&vals) {
        if let Some(x) = serde_json::Number::from_f64(s / n) {
            *v = serde_json::Value::Number(x);
        }
    }
    (vals[vals.len() - 1] / n) as f32
}

/// The stage's all-reduce figures: what the reductions cost, and the share of the gradient
/// whose reduction had completed before the backward pass ended.
fn allreduce_report(
    par: &crate::parallel::Parallel,
    trainer: &mut dyn StageTrainer,
) -> Result<AllreduceReport, RunnerError> {
    let st = par.stats();
    let floats: usize = trainer
        .groups()
        .iter_mut()
        .map(|(_, s, _)| s.grad_buckets().iter().map(Vec::len).sum::<usize>())
        .max()
        .unwrap_or(0);
    let blocking_s = par.time_reduce(floats, 5)?;
    let reduces = st.reduces.max(1) as f64;
    Ok(AllreduceReport {
        reduces: st.reduces,
        floats_per_reduce: st.floats / st.reduces.max(1),
        blocking_ms: blocking_s * 1e3,
        wait_ms: st.wait_s / reduces * 1e3,
        overlap: st.hidden_floats as f64 / st.floats.max(1) as f64,
    })
}

/// How a data-parallel stage's gradient all-reduces went ([`StageSummary::allreduce`]).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AllreduceReport {
    /// Reductions (one per optimiser update).
    pub reduces: u64,
    /// Floats per reduction.
    pub floats_per_reduce: u64,
    /// One blocking all-reduce of those floats, timed after the stage (ms).
    pub blocking_ms: f64,
    /// Mean wait for the reductions after the backward pass ended (ms): the communication not
    /// hidden, and the wait for a slower rank's pass.
    pub wait_ms: f64,
    /// The share of the reduced floats whose all-reduce had completed when the backward pass
    /// that produced them ended (hidden behind the pass).
    pub overlap: f64,
}

/// `train.adapter` only on stage `post`, with valid keys.
fn validate_adapter(section: &TrainSection) -> Result<(), RunnerError> {
    let Some(a) = &section.adapter else { return Ok(()) };
    if section.stage != Stage::Post {
        return Err(RunnerError::Config(format!(
            "train.adapter: only stage 'post' trains an adapter, this config's stage is '{}'",
            section.stage.name()
        )));
    }
    a.validate()
}

/// The stage's progress bar (silent unless `progress`).
fn progress_bar(stage: Stage, steps: u64, progress: bool) -> Progress {
    if progress {
        Progress::new(stage.name(), steps)
    } else {
        Progress::with_options(
            stage.name(),
            steps,
            crate::run::ProgressOptions { mode: crate::run::ProgressMode::Silent, ..Default::default() },
        )
    }
}

/// `train.max_minutes` in seconds (an error unless positive and finite).
fn budget_seconds(max_minutes: Option<f64>) -> Result<Option<f64>, RunnerError> {
    match max_minutes {
        Some(m) if !(m.is_finite() && m > 0.0) => {
            Err(RunnerError::Config(format!("train.max_minutes must be a positive number of minutes, got {m}")))
        }
        m => Ok(m.map(|m| m * 60.0)),
    }
}

/// Loads the checkpoint `ck` into the trainer's groups (weights and optimiser states) and drops
/// the run's later checkpoints; returns the step and the training seconds it was saved at.
fn resume(trainer: &mut dyn StageTrainer, run: &RunDir, ck: &Checkpoint) -> Result<(u64, f64), RunnerError> {
    let r = load_checkpoint(trainer, ck)?;
    run.discard_checkpoints_after(ck.step)?;
    Ok(r)
}

/// Loads the checkpoint `ck` into the trainer's groups (weights and optimiser states); returns
/// the step and the training seconds it was saved at.
fn load_checkpoint(trainer: &mut dyn StageTrainer, ck: &Checkpoint) -> Result<(u64, f64), RunnerError> {
    let prior_s = ck.extra.get("train_seconds").and_then(|v| v.as_f64()).unwrap_or(0.0);
    for (group, store, opt) in trainer.groups() {
        ck.load_group_into(group, store)?;
        if let Some(b) = ck.optimizer(group) {
            *opt = AdamW::load_state_bytes(b, store)?;
        }
    }
    Ok((ck.step, prior_s))
}

/// A checkpoint at `step` with the model config, the normaliser and the training time (the
/// trainer's groups are added by [`save_checkpoint`]).
fn stage_checkpoint(
    step: u64,
    cfg: &zima_models::config::Config,
    normalizer: &Normalizer,
    trained_s: f64,
    budget_reached: bool,
) -> Result<Checkpoint, RunnerError> {
    let mut ck = Checkpoint::new(step);
    ck.config = serde_json::to_value(cfg).map_err(|e| RunnerError::Config(e.to_string()))?;
    ck.normalizer = Some(normalizer.to_json());
    ck.extra = serde_json::json!({ "train_seconds": trained_s, "budget_reached": budget_reached });
    Ok(ck)
}

/// The store of the model a stage writes (the first of the trainer's groups).
fn model_store(trainer: &mut dyn StageTrainer) -> Result<&mut zima_models::engine::ParamStore, RunnerError> {
    trainer.groups().into_iter().next().map(|(_, s, _)| s).ok_or_else(|| RunnerError::Config("no model".into()))
}

/// Checkpoint group of the weight average ([`super::ema`]).
const EMA_GROUP: &str = "ema";

/// The weight average of a stage: restored from `latest` when it holds one, else starting at
/// the model's current weights (a fresh run, or a run resumed from checkpoints without one).
fn start_ema(trainer: &mut dyn StageTrainer, decay: f32, latest: Option<&Checkpoint>) -> Result<Ema, RunnerError> {
    let store = model_store(trainer)?;
    let mut ema = Ema::new(decay, store)?;
    if let Some(ck) = latest.filter(|ck| ck.group(EMA_GROUP).is_some()) {
        let mut saved = store.clone();
        ck.load_group_into(EMA_GROUP, &mut saved)?;
        let updates = ck.extra.get("ema_updates").and_then(|v| v.as_u64()).unwrap_or(ck.step);
        ema.restore(&saved, updates)?;
    }
    Ok(ema)
}

/// Completes `ck` with the trainer's groups (the weight average's, an adapter's
/// configuration) and saves it, keeping the newest `keep`.
fn save_checkpoint(
    trainer: &mut dyn StageTrainer,
    ema: Option<&Ema>,
    run: &RunDir,
    mut ck: Checkpoint,
    keep: usize,
) -> Result<(), RunnerError> {
    trainer.checkpoint_extra(&mut ck.extra)?;
    if let Some(e) = ema {
        ck.add_store(EMA_GROUP, &e.averaged(model_store(trainer)?)?);
        ck.extra["ema_updates"] = serde_json::json!(e.updates());
    }
    for (group, store, opt) in trainer.groups() {
        ck.add_store(group, store);
        ck.add_optimizer(group, opt.state_to_bytes()?);
    }
    run.save_checkpoint(&ck, keep)?;
    Ok(())
}

/// A clip's canvas frames as `[T, 3, 3·Hrow, W]` (the tokenizer stage's input).
pub(super) fn canvas_video(clip: &PackedClip) -> Result<Array, RunnerError> {
    let (h, w) = (3 * clip.canvas.row_height, clip.canvas.width);
    Array::new(vec![clip.num_frames, 3, h, w], clip.frames.clone())
        .map_err(|e| RunnerError::Config(format!("clip {}: {e}", clip.index)))
}
