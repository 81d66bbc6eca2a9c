//! A training run of one stage from a `[train]` config section: data → samples → steps, with
//! atomic checkpoints, exact resume, metrics, a progress bar and a loss plot (`zima train`).
//!
//! Stages (SPEC §5–6): `video` (I, video-only Slow), `video_action` (II, Slow with states and
//! actions), `post` (III, Slow on the target robot), `fast` (III, Fast with the Slow frozen),
//! `distill_fast` (DMD of the Fast head). Each starts from the model checkpoint the pipeline
//! config names (the previous stage's output) and writes `<out>/slow.safetensors` or
//! `<out>/fast.safetensors` at the end.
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
use zima_models::models::{FastDit, SlowDit, SlowWorldModel};

use crate::data::{AugmentConfig, ClipSampler, ClipSpec, PackedClip, Prefetcher};
use crate::run::{Checkpoint, MetricsLog, Progress, RunDir};

use super::{
    DmdConfig, FastDmd, FastSample, FastTrainConfig, FastTrainer, SlowSample, SlowTrainConfig,
    SlowTrainer,
};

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
        }
    }

    fn trains_fast(self) -> bool {
        matches!(self, Stage::Fast | Stage::DistillFast)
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
    /// DMD settings.
    #[serde(default)]
    pub dmd: DmdConfig,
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
    /// MCAP files (relative to the config file).
    pub files: Vec<String>,
    /// Mixing weight.
    #[serde(default = "unit")]
    pub weight: f64,
    /// Frames only (no states/actions).
    #[serde(default)]
    pub video_only: bool,
}

fn unit() -> f64 {
    1.0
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
    /// The model written at the end.
    pub model: String,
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
    /// The Slow DiT (trained, or frozen for the Fast stages).
    pub slow: SlowDit,
    /// The Fast DiT (Fast stages).
    pub fast: Option<FastDit>,
    /// The data.
    pub sampler: Arc<ClipSampler>,
    /// Run folder.
    pub out: PathBuf,
}

/// Packed clips → training samples.
pub struct ClipEncoder<'a> {
    tokenizer: &'a dyn Tokenizer,
    text: &'a dyn TextEncoder,
    embodiment: Option<&'a dyn Embodiment>,
    normalizer: &'a Normalizer,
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
            chunks,
            horizon,
            cache: Mutex::new(HashMap::new()),
        }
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
        let emb = self.embodiment.ok_or_else(|| RunnerError::Config("stages with actions need an [embodiment]".into()))?;
        let acts = clip.actions.as_ref().ok_or_else(|| RunnerError::Config(format!("clip {} has no actions", clip.index)))?;
        let d = acts.dim;
        let native = NativeChunk {
            dim: d,
            values: acts.values[from * d..to * d].to_vec(),
        };
        let mut rel = emb
            .encode_actions_relative(&native, state)
            .map_err(|e| RunnerError::Config(format!("clip {} ({}): {e}", clip.index, clip.path.display())))?;
        self.normalizer.normalize_chunk(&mut rel);
        Ok(rel)
    }

    fn state(&self, clip: &PackedClip, native: &[f64]) -> Result<zima_core::vectors::StateVec, RunnerError> {
        let emb = self.embodiment.ok_or_else(|| RunnerError::Config("stages with actions need an [embodiment]".into()))?;
        let mut s = emb
            .encode_state(native)
            .map_err(|e| RunnerError::Config(format!("clip {} ({}): {e}", clip.index, clip.path.display())))?;
        self.normalizer.normalize_state(&mut s);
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
                    let native = st.get(i).ok_or_else(|| RunnerError::Config(format!("clip {}: {} states", clip.index, st.len())))?;
                    ss.push(self.state(clip, native)?);
                    aa.push(self.relative(clip, i * na, (i + 1) * na, native)?);
                }
                (Some(ss), Some(aa))
            }
            _ => (None, None),
        };
        Ok(SlowSample {
            latents,
            view_mask: clip.view_mask,
            states,
            actions,
            text,
        })
    }

    /// A Fast sample at transition `i` of a clip: observation and state at the start of
    /// transition `i` (RTC offset δ = i·H/K), the chunk from there padded to H; the Slow
    /// context is the clip's first frame.
    pub fn fast_sample(&self, clip: &PackedClip, i: usize, frames_per_chunk: usize) -> Result<FastSample, RunnerError> {
        let st = clip.states.as_ref().ok_or_else(|| RunnerError::Config(format!("clip {} has no states", clip.index)))?;
        let na = self.horizon / self.chunks.max(1);
        let i = i.min(self.chunks - 1);
        let delta = i * na;
        let f = i * frames_per_chunk;
        let native = st.get(i).ok_or_else(|| RunnerError::Config(format!("clip {}: {} states", clip.index, st.len())))?;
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
        })
    }
}

enum Trainer {
    Slow(Box<SlowTrainer>),
    Fast(Box<FastTrainer>),
    Dmd(Box<FastDmd>),
}

/// Runs (or resumes) one stage; `progress` selects how progress is shown.
pub fn run_stage(section: &TrainSection, inputs: StageInputs<'_>, progress: bool) -> Result<StageSummary, RunnerError> {
    let stage = section.stage;
    if section.batch == 0 || section.steps == 0 {
        return Err(RunnerError::Config("train.batch and train.steps must be > 0".into()));
    }
    let run = RunDir::create_or_open(&inputs.out)?;
    run.write_config(&serde_json::to_value(section).map_err(|e| RunnerError::Config(e.to_string()))?)?;
    let cfg = inputs.slow.config().clone();
    let video_only = stage == Stage::Video;
    let mut slow_cfg = section.slow.clone();
    slow_cfg.video_only = video_only;
    slow_cfg.seed = section.seed;
    let mut fast_cfg = section.fast.clone();
    fast_cfg.seed = section.seed;
    let mut trainer = match stage {
        Stage::Video | Stage::VideoAction | Stage::Post => {
            Trainer::Slow(Box::new(SlowTrainer::new(inputs.slow.clone(), slow_cfg, section.threads)))
        }
        Stage::Fast | Stage::DistillFast => {
            let fast = inputs
                .fast
                .clone()
                .ok_or_else(|| RunnerError::Config(format!("stage '{}' needs an [action_head] fast-dit", stage.name())))?;
            let frozen = SlowWorldModel::new("slow-dit", inputs.slow.clone(), 1);
            let tr = FastTrainer::new(fast, frozen, fast_cfg, section.threads);
            if stage == Stage::DistillFast {
                let mut dmd = section.dmd.clone();
                dmd.seed = section.seed;
                Trainer::Dmd(Box::new(FastDmd::new(tr, dmd)))
            } else {
                Trainer::Fast(Box::new(tr))
            }
        }
    };
    // resume
    let mut start = 0u64;
    if let Some(ck) = run.load_latest()? {
        start = ck.step;
        match &mut trainer {
            Trainer::Slow(t) => {
                ck.load_group_into("slow", t.dit.store_mut())?;
                if let Some(b) = ck.optimizer("slow") {
                    t.opt = AdamW::load_state_bytes(b, t.dit.store())?;
                }
            }
            Trainer::Fast(t) => {
                ck.load_group_into("fast", t.fast.store_mut())?;
                if let Some(b) = ck.optimizer("fast") {
                    t.opt = AdamW::load_state_bytes(b, t.fast.store())?;
                }
            }
            Trainer::Dmd(d) => {
                ck.load_group_into("fast", d.student.fast.store_mut())?;
                ck.load_group_into("fake", d.fake.store_mut())?;
                if let Some(b) = ck.optimizer("fast") {
                    d.student.opt = AdamW::load_state_bytes(b, d.student.fast.store())?;
                }
            }
        }
        run.discard_checkpoints_after(start)?;
    }
    // rows are logged by step index; the checkpoint at `start` covers rows 0..start−1 (a row
    // the killed run wrote for step `start` is dropped, it is redone)
    let mut metrics = if start > 0 { run.metrics(Some(start - 1))? } else { MetricsLog::create(run.metrics_path())? };
    let encoder = ClipEncoder::new(
        inputs.tokenizer,
        inputs.text,
        inputs.embodiment,
        &inputs.normalizer,
        cfg.video.chunks,
        cfg.action.horizon,
    );
    let mut prefetch = Prefetcher::new(inputs.sampler.clone(), start * section.batch as u64, section.workers.max(1), 2 * section.batch)?;
    let mut bar = Progress::new(stage.name(), section.steps);
    if !progress {
        bar = Progress::with_options(
            stage.name(),
            section.steps,
            crate::run::ProgressOptions {
                mode: crate::run::ProgressMode::Silent,
                ..Default::default()
            },
        );
    }
    bar.set_position(start);
    let t0 = Instant::now();
    let (mut first, mut last) = (f32::NAN, f32::NAN);
    let fpb = section.clip.frames_per_chunk;
    for step in start..section.steps {
        let mut clips = Vec::with_capacity(section.batch);
        for _ in 0..section.batch {
            clips.push(prefetch.next()?);
        }
        let (loss, row) = match &mut trainer {
            Trainer::Slow(t) => {
                let batch = clips
                    .iter()
                    .map(|c| encoder.slow_sample(c, video_only))
                    .collect::<Result<Vec<_>, _>>()?;
                let r = t.step(&batch, step)?;
                (r.loss, serde_json::json!({"loss": r.loss, "loss_vid": r.loss_vid, "loss_act": r.loss_act, "grad_norm": r.grad_norm, "lr": r.lr}))
            }
            Trainer::Fast(t) => {
                let batch = clips
                    .iter()
                    .map(|c| encoder.fast_sample(c, (c.index % cfg.video.chunks as u64) as usize, fpb))
                    .collect::<Result<Vec<_>, _>>()?;
                let r = t.step(&batch, step)?;
                (r.loss, serde_json::json!({"loss": r.loss, "grad_norm": r.grad_norm, "lr": r.lr}))
            }
            Trainer::Dmd(d) => {
                let batch = clips
                    .iter()
                    .map(|c| encoder.fast_sample(c, (c.index % cfg.video.chunks as u64) as usize, fpb))
                    .collect::<Result<Vec<_>, _>>()?;
                let r = d.step(&batch, step)?;
                (r.loss, serde_json::json!({"loss": r.loss, "anchor": r.anchor, "dmd": r.dmd, "fake": r.fake}))
            }
        };
        if first.is_nan() {
            first = loss;
        }
        last = loss;
        bar.step(step + 1, Some(loss as f64));
        if step % section.log_every.max(1) == 0 || step + 1 == section.steps {
            metrics.log(step, &row)?;
        }
        let done = step + 1;
        if done % section.checkpoint_every.max(1) == 0 || done == section.steps {
            let mut ck = Checkpoint::new(done);
            ck.config = serde_json::to_value(&cfg).map_err(|e| RunnerError::Config(e.to_string()))?;
            ck.normalizer = Some(inputs.normalizer.to_json());
            match &trainer {
                Trainer::Slow(t) => {
                    ck.add_store("slow", t.dit.store());
                    ck.add_optimizer("slow", t.opt.state_to_bytes()?);
                }
                Trainer::Fast(t) => {
                    ck.add_store("fast", t.fast.store());
                    ck.add_optimizer("fast", t.opt.state_to_bytes()?);
                }
                Trainer::Dmd(d) => {
                    ck.add_store("fast", d.student.fast.store());
                    ck.add_store("fake", d.fake.store());
                    ck.add_optimizer("fast", d.student.opt.state_to_bytes()?);
                }
            }
            run.save_checkpoint(&ck, section.keep)?;
        }
    }
    bar.finish();
    let _ = run.plot_metrics(&["loss"], &format!("{} loss", stage.name()));
    let model = if stage.trains_fast() {
        let p = run.root().join("fast.safetensors");
        match &trainer {
            Trainer::Fast(t) => t.fast.save(&p)?,
            Trainer::Dmd(d) => d.student.fast.save(&p)?,
            Trainer::Slow(_) => {}
        }
        p
    } else {
        let p = run.root().join("slow.safetensors");
        if let Trainer::Slow(t) = &trainer {
            t.dit.save(&p)?;
        }
        p
    };
    let done = section.steps.saturating_sub(start);
    Ok(StageSummary {
        stage: stage.name().to_string(),
        steps: section.steps,
        resumed_from: start,
        first_loss: first,
        last_loss: last,
        samples_per_s: (done as usize * section.batch) as f64 / t0.elapsed().as_secs_f64().max(1e-9),
        model: model.display().to_string(),
    })
}
