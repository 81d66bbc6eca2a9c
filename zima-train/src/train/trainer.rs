//! The `trainer` role: how a stage gets its trainer from the plugin registry.
//!
//! A model component that can be trained registers, next to its model role (`world_model`,
//! `action_head`, `tokenizer`), a [`ModelTrainer`] factory **under the same name**. `zima
//! train` builds the trainer of the component named in the section the stage trains
//! ([`Stage::trained_role`]: `[world_model]` for stages I–III and `distill_slow`,
//! `[action_head]` for `fast` and `distill_fast`, `[tokenizer]` for `tokenizer`), and
//! [`super::run_stage`] drives the [`StageTrainer`] it starts: data, checkpoints, exact resume,
//! the weight average, metrics and the written model are the runner's, the model's maths is the
//! trainer's. A third-party world model or action head becomes trainable from config by
//! registering one more factory ([`TrainersPlugin`] registers zima's own: `slow-dit`,
//! `fast-dit`, `causal-vae`):
//!
//! ```ignore
//! registry.register::<dyn ModelTrainer>("my-head", |params, _ctx| Ok(Box::new(MyHeadTrainer::new(params)?)))?;
//! ```
// Errors here are cold (a run stops on the first one) and carry their file/key context inline.
#![allow(clippy::result_large_err)]

use std::path::{Path, PathBuf};

use zima_core::config::{ComponentParams, ConfigError};
use zima_core::distill::Distiller;
use zima_core::plugin::{Plugin, Registry, RegistryError};
use zima_models::config::Config;
use zima_models::engine::optim::AdamW;
use zima_models::engine::ParamStore;
use zima_models::models::{FastDit, SlowDit, SlowWorldModel};
use zima_models::plugin::{build_causal_vae, build_fast_dit, build_slow_dit};
use zima_models::tokenizers::CausalVae;

use crate::data::{ClipSampler, PackedClip};
use crate::run::Checkpoint;

use super::runner::{canvas_video, fit_adapter, ClipEncoder, RunnerError, Stage, StageInputs, TrainSection};
use super::tokenizer::VaeTrainer;
use super::{
    AdaptedPost, DmdConfig, FastDmd, FastTrainConfig, FastTrainer, NativeAdapter, NativeClip, SlowDmd, SlowTrainConfig,
    SlowTrainer,
};

/// A trainable model, built by the registry from its config section: starts the trainer of a
/// stage (the role `trainer`, module docs).
pub trait ModelTrainer: Send {
    /// The stages it trains.
    fn stages(&self) -> &'static [Stage];
    /// The trainer of `setup.section`'s stage (one of [`Self::stages`]).
    fn start(self: Box<Self>, setup: &StageSetup<'_, '_>) -> Result<Box<dyn StageTrainer>, RunnerError>;
}

zima_core::extension_role!(dyn ModelTrainer, "trainer");

/// What a trainer starts from.
pub struct StageSetup<'s, 'a> {
    /// The `[train]` section.
    pub section: &'s TrainSection,
    /// The run's components and data.
    pub inputs: &'s StageInputs<'a>,
    /// The checkpoint the stage resumes from, if any (the runner loads its groups afterwards).
    pub latest: Option<&'s Checkpoint>,
}

/// What one optimiser step reads besides its clips.
pub struct StepData<'e, 'a> {
    /// Clips → samples of the model's layout.
    pub encoder: &'e ClipEncoder<'a>,
    /// The data.
    pub sampler: &'e ClipSampler,
    /// Stage I: no state or action stream.
    pub video_only: bool,
    /// Transitions per clip (`video.chunks`).
    pub chunks: usize,
    /// Frames per transition (`clip.frames_per_chunk`).
    pub frames_per_chunk: usize,
    /// The global batch (`[train] batch`, over every rank of a data-parallel job).
    pub batch: usize,
}

/// The loss of one optimiser step and its metrics row.
pub type StepResult = Result<(f32, serde_json::Value), RunnerError>;

/// The metrics row of a DMD update.
fn dmd_row(r: super::DmdReport) -> (f32, serde_json::Value) {
    (r.loss, serde_json::json!({"loss": r.loss, "anchor": r.anchor, "dmd": r.dmd, "fake": r.fake}))
}

/// What a stage writes besides its model.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StageOutputs {
    /// A second file (an adapter), when the stage trains one.
    pub adapter: Option<String>,
    /// The adapter's native-space error when this process started.
    pub native_before: Option<f32>,
    /// The same error at the end.
    pub native_after: Option<f32>,
}

/// The trainer of one stage, driven by [`super::run_stage`].
pub trait StageTrainer {
    /// The model config written into checkpoints, whose `video.chunks` and `action.horizon` fix
    /// the samples' layout.
    fn model_config(&self) -> Config;
    /// The checkpoint groups `(group, weights, optimiser)`; the **first** is the model the stage
    /// writes (and the one a weight average covers).
    fn groups(&mut self) -> Vec<(&'static str, &mut ParamStore, &mut AdamW)>;
    /// One optimiser step on `clips`: the loss and the metrics row.
    fn step(&mut self, clips: &[PackedClip], data: &StepData<'_, '_>, step: u64) -> StepResult;
    /// Writes the trained model into the run folder `dir`; returns its path.
    fn save_model(&self, dir: &Path) -> Result<PathBuf, RunnerError>;
    /// Adds what a resumed run needs besides the groups to a checkpoint's `extra`.
    fn checkpoint_extra(&self, _extra: &mut serde_json::Value) -> Result<(), RunnerError> {
        Ok(())
    }
    /// Before the first step of this process.
    fn begin(&mut self, _data: &StepData<'_, '_>, _section: &TrainSection) -> Result<(), RunnerError> {
        Ok(())
    }
    /// After the model is written (the weight average applied): the stage's other outputs.
    fn finish(&mut self, _dir: &Path, _section: &TrainSection) -> Result<StageOutputs, RunnerError> {
        Ok(StageOutputs::default())
    }
}

fn config_err(e: ConfigError) -> RunnerError {
    RunnerError::Config(e.to_string())
}

fn json_row(v: impl serde::Serialize) -> Result<serde_json::Value, RunnerError> {
    serde_json::to_value(v).map_err(|e| RunnerError::Config(e.to_string()))
}

/// Writes a model with `write` and returns its path.
fn save<E: Into<RunnerError>>(p: PathBuf, write: impl FnOnce(&Path) -> Result<(), E>) -> Result<PathBuf, RunnerError> {
    write(&p).map_err(Into::into)?;
    Ok(p)
}

/// The DMD settings of a distillation stage: `[train] dmd`, checked, with the stage's seed.
fn stage_dmd(section: &TrainSection) -> Result<DmdConfig, RunnerError> {
    section.dmd.validate()?;
    Ok(DmdConfig { seed: section.seed, ..section.dmd.clone() })
}

/// The trainer of the `slow-dit` world model: stages I–III (`post` with an adapter too) and its
/// DMD.
pub struct SlowDitModel(pub SlowDit);

impl ModelTrainer for SlowDitModel {
    fn stages(&self) -> &'static [Stage] {
        &[Stage::Video, Stage::VideoAction, Stage::Post, Stage::DistillSlow]
    }

    fn start(self: Box<Self>, setup: &StageSetup<'_, '_>) -> Result<Box<dyn StageTrainer>, RunnerError> {
        let section = setup.section;
        let mut cfg = section.slow.clone();
        cfg.video_only = section.stage == Stage::Video;
        cfg.seed = section.seed;
        let (chunks, horizon) = (self.0.config().video.chunks, self.0.config().action.horizon);
        let mut slow = SlowTrainer::new(self.0, cfg, section.threads);
        slow.sync = setup.inputs.parallel.grad_sync();
        Ok(match (section.stage, &section.adapter) {
            (Stage::Post, Some(a)) => {
                // a resumed run keeps the statistics it started with
                let resumed = setup.latest.and_then(|ck| ck.extra.get("adapter")).cloned();
                let acfg = match resumed {
                    Some(v) => serde_json::from_value(v)
                        .map_err(|e| RunnerError::Config(format!("the checkpoint's extra.adapter: {e}")))?,
                    None => fit_adapter(a, setup.inputs, chunks, horizon)?,
                };
                let mut t = AdaptedPost::new(slow, NativeAdapter::new(acfg, section.seed)?, a.train_config());
                t.sync = setup.inputs.parallel.grad_sync();
                Box::new(AdaptedStage { t, eval: None })
            }
            (Stage::DistillSlow, _) => Box::new(SlowDmd::new(slow, stage_dmd(section)?)),
            _ => Box::new(slow),
        })
    }
}

/// The trainer of the `fast-dit` action head: stage `fast` (guided by the config's frozen
/// `[world_model]` slow-dit, or without guidance when it names none) and its DMD.
pub struct FastDitModel(pub FastDit);

impl ModelTrainer for FastDitModel {
    fn stages(&self) -> &'static [Stage] {
        &[Stage::Fast, Stage::DistillFast]
    }

    fn start(self: Box<Self>, setup: &StageSetup<'_, '_>) -> Result<Box<dyn StageTrainer>, RunnerError> {
        let section = setup.section;
        let frozen = match (&setup.inputs.world_model, section.stage) {
            (Some(p), _) => {
                let c = p.component().map_err(config_err)?;
                if c != "slow-dit" {
                    return Err(RunnerError::Config(format!(
                        "{}: the fast-dit trainer reads the guidance of a `slow-dit` [world_model], this config's is '{c}'",
                        p.file()
                    )));
                }
                Some(SlowWorldModel::new("slow-dit", build_slow_dit(p).map_err(config_err)?, 1))
            }
            (None, Stage::DistillFast) => {
                return Err(RunnerError::Config("stage 'distill_fast' needs a [world_model] slow-dit".into()))
            }
            (None, _) => None,
        };
        let mut cfg = section.fast.clone();
        cfg.seed = section.seed;
        cfg.validate().map_err(RunnerError::Config)?;
        let mut tr = FastTrainer::new(self.0, frozen, cfg, section.threads);
        tr.sync = setup.inputs.parallel.grad_sync();
        if section.stage == Stage::DistillFast {
            return Ok(Box::new(FastDmd::new(tr, stage_dmd(section)?)));
        }
        Ok(Box::new(tr))
    }
}

/// The trainer of the `causal-vae` tokenizer: stage `tokenizer` (reconstruction).
pub struct CausalVaeModel(pub CausalVae);

impl ModelTrainer for CausalVaeModel {
    fn stages(&self) -> &'static [Stage] {
        &[Stage::Tokenizer]
    }

    fn start(self: Box<Self>, setup: &StageSetup<'_, '_>) -> Result<Box<dyn StageTrainer>, RunnerError> {
        let mut t = VaeTrainer::new(self.0, setup.section.tokenizer.clone(), setup.section.threads);
        t.sync = setup.inputs.parallel.grad_sync();
        Ok(Box::new(t))
    }
}

/// The noise keys of a batch: each clip's position in its step's global batch (the sampler
/// index modulo the batch: the same on whichever rank trains it).
fn keys(clips: &[PackedClip], data: &StepData<'_, '_>) -> Vec<u64> {
    clips.iter().map(|c| c.index % data.batch.max(1) as u64).collect()
}

/// A Fast sample of each clip: clip `i` uses transition `i mod chunks`.
fn fast_batch(clips: &[PackedClip], data: &StepData<'_, '_>) -> Result<Vec<super::FastSample>, RunnerError> {
    clips
        .iter()
        .map(|c| data.encoder.fast_sample(c, (c.index % data.chunks as u64) as usize, data.frames_per_chunk))
        .collect()
}

impl StageTrainer for SlowTrainer {
    fn model_config(&self) -> Config {
        self.dit.config().clone()
    }
    fn groups(&mut self) -> Vec<(&'static str, &mut ParamStore, &mut AdamW)> {
        vec![("slow", self.dit.store_mut(), &mut self.opt)]
    }
    fn step(&mut self, clips: &[PackedClip], data: &StepData<'_, '_>, step: u64) -> StepResult {
        let batch =
            clips.iter().map(|c| data.encoder.slow_sample(c, data.video_only)).collect::<Result<Vec<_>, _>>()?;
        let r = self.step_with_estimates(&batch, &keys(clips, data), step)?.0;
        Ok((r.loss, json_row(r)?))
    }
    fn save_model(&self, dir: &Path) -> Result<PathBuf, RunnerError> {
        save(dir.join("slow.safetensors"), |p| self.dit.save(p))
    }
}

/// Stage `post` with an adapter, with the adapter's native-space evaluation batch.
struct AdaptedStage {
    t: AdaptedPost,
    /// The fixed evaluation clips and their error before training.
    eval: Option<(Vec<NativeClip>, f32)>,
}

/// Noise of the adapter's native-space evaluation (before and after training: the same draws).
const NATIVE_EVAL_SEED: u64 = 0x6e61_7469_7665;

impl StageTrainer for AdaptedStage {
    fn model_config(&self) -> Config {
        self.t.slow.dit.config().clone()
    }
    fn groups(&mut self) -> Vec<(&'static str, &mut ParamStore, &mut AdamW)> {
        vec![
            ("slow", self.t.slow.dit.store_mut(), &mut self.t.slow.opt),
            ("adapter", self.t.adapter.store_mut(), &mut self.t.opt),
        ]
    }
    fn step(&mut self, clips: &[PackedClip], data: &StepData<'_, '_>, step: u64) -> StepResult {
        let batch = clips.iter().map(|c| data.encoder.native_clip(c)).collect::<Result<Vec<_>, _>>()?;
        let r = self.t.step_keyed(&batch, &keys(clips, data), step)?;
        let s = r.slow;
        Ok((
            s.loss,
            serde_json::json!({"loss": s.loss, "loss_vid": s.loss_vid, "loss_act": s.loss_act, "grad_norm": s.grad_norm, "lr": s.lr, "adapter": r.adapter, "native": r.native}),
        ))
    }
    fn save_model(&self, dir: &Path) -> Result<PathBuf, RunnerError> {
        save(dir.join("slow.safetensors"), |p| self.t.slow.dit.save(p))
    }
    fn checkpoint_extra(&self, extra: &mut serde_json::Value) -> Result<(), RunnerError> {
        extra["adapter"] = json_row(self.t.adapter.config())?;
        Ok(())
    }
    /// The native-space error on clips `0 … max(batch, 4) − 1` with fixed noise.
    fn begin(&mut self, data: &StepData<'_, '_>, section: &TrainSection) -> Result<(), RunnerError> {
        let clips = (0..section.batch.max(4) as u64)
            .map(|i| data.encoder.native_clip(&data.sampler.sample_packed(i)?))
            .collect::<Result<Vec<_>, RunnerError>>()?;
        let before = self.t.eval_native(&clips, section.seed ^ NATIVE_EVAL_SEED)?;
        self.eval = Some((clips, before));
        Ok(())
    }
    fn finish(&mut self, dir: &Path, section: &TrainSection) -> Result<StageOutputs, RunnerError> {
        let Some((clips, before)) = &self.eval else { return Ok(StageOutputs::default()) };
        let after = self.t.eval_native(clips, section.seed ^ NATIVE_EVAL_SEED)?;
        let path = save(dir.join("adapter.safetensors"), |p| self.t.adapter.save(p))?;
        Ok(StageOutputs {
            adapter: Some(path.display().to_string()),
            native_before: Some(*before),
            native_after: Some(after),
        })
    }
}

impl StageTrainer for SlowDmd {
    fn model_config(&self) -> Config {
        self.student.dit.config().clone()
    }
    fn groups(&mut self) -> Vec<(&'static str, &mut ParamStore, &mut AdamW)> {
        vec![
            ("slow", self.student.dit.store_mut(), &mut self.student.opt),
            ("fake", self.fake.store_mut(), &mut self.fake_opt),
        ]
    }
    fn step(&mut self, clips: &[PackedClip], data: &StepData<'_, '_>, step: u64) -> StepResult {
        let batch = clips.iter().map(|c| data.encoder.slow_sample(c, false)).collect::<Result<Vec<_>, _>>()?;
        Ok(dmd_row(self.step_keyed(&batch, &keys(clips, data), step)?))
    }
    fn save_model(&self, dir: &Path) -> Result<PathBuf, RunnerError> {
        save(dir.join("slow.safetensors"), |p| self.student.dit.save(p))
    }
}

impl StageTrainer for FastTrainer {
    /// The frozen Slow's config when the head reads one (the clips are laid out for it).
    fn model_config(&self) -> Config {
        self.slow.as_ref().map(|s| s.dit().config()).unwrap_or(self.fast.config()).clone()
    }
    fn groups(&mut self) -> Vec<(&'static str, &mut ParamStore, &mut AdamW)> {
        vec![("fast", self.fast.store_mut(), &mut self.opt)]
    }
    fn step(&mut self, clips: &[PackedClip], data: &StepData<'_, '_>, step: u64) -> StepResult {
        let r = self.step_keyed(&fast_batch(clips, data)?, &keys(clips, data), step)?;
        Ok((r.loss, serde_json::json!({"loss": r.loss, "grad_norm": r.grad_norm, "lr": r.lr})))
    }
    fn save_model(&self, dir: &Path) -> Result<PathBuf, RunnerError> {
        save(dir.join("fast.safetensors"), |p| self.fast.save(p))
    }
}

impl StageTrainer for FastDmd {
    fn model_config(&self) -> Config {
        StageTrainer::model_config(&self.student)
    }
    fn groups(&mut self) -> Vec<(&'static str, &mut ParamStore, &mut AdamW)> {
        vec![
            ("fast", self.student.fast.store_mut(), &mut self.student.opt),
            ("fake", self.fake.store_mut(), &mut self.fake_opt),
        ]
    }
    fn step(&mut self, clips: &[PackedClip], data: &StepData<'_, '_>, step: u64) -> StepResult {
        Ok(dmd_row(FastDmd::step_keyed(self, &fast_batch(clips, data)?, &keys(clips, data), step)?))
    }
    fn save_model(&self, dir: &Path) -> Result<PathBuf, RunnerError> {
        save(dir.join("fast.safetensors"), |p| self.student.fast.save(p))
    }
}

impl StageTrainer for VaeTrainer {
    /// The VAE has no DiT config: the checkpoints carry the `tiny` preset's.
    fn model_config(&self) -> Config {
        Config::tiny()
    }
    fn groups(&mut self) -> Vec<(&'static str, &mut ParamStore, &mut AdamW)> {
        vec![("tokenizer", self.vae.store_mut(), &mut self.opt)]
    }
    fn step(&mut self, clips: &[PackedClip], _data: &StepData<'_, '_>, step: u64) -> StepResult {
        let batch = clips.iter().map(canvas_video).collect::<Result<Vec<_>, _>>()?;
        let r = VaeTrainer::step(self, &batch, step)?;
        Ok((r.loss, serde_json::json!({"loss": r.loss, "grad_norm": r.grad_norm, "lr": r.lr})))
    }
    fn save_model(&self, dir: &Path) -> Result<PathBuf, RunnerError> {
        save(dir.join("tokenizer.safetensors"), |p| self.vae.save(p))
    }
}

/// The `dmd` table (every key optional, [`DmdConfig`]) and `threads` of a `[distiller]` section.
fn dmd_settings(p: &ComponentParams) -> Result<(DmdConfig, usize), ConfigError> {
    let dmd: DmdConfig = p.opt("dmd")?.unwrap_or_default();
    dmd.validate().map_err(|e| p.invalid("dmd", e))?;
    Ok((dmd, p.get_or("threads", 1usize)?))
}

/// Registers the trainers of zima's own models under their components' names: `slow-dit`,
/// `fast-dit`, `causal-vae` (role `trainer`), and the DMD distillers (role `distiller`, the
/// core [`Distiller`] trait, for programs that feed them batches themselves): `dmd-slow`
/// distils the `student` slow-dit section, `dmd-fast` the `student` fast-dit section reading
/// the guidance of the frozen `world_model` slow-dit section:
///
/// ```toml
/// [distiller]
/// component = "dmd-fast"
/// student = { component = "fast-dit", checkpoint = "runs/demo/stage3_fast/fast.safetensors" }
/// world_model = { component = "slow-dit", checkpoint = "runs/demo/dmd_slow/slow.safetensors" }
/// dmd = { student_steps = 2, teacher_steps = 8, fake_updates = 5 }
/// ```
///
/// `zima distill` runs the same distillers as stages `distill_slow` / `distill_fast`.
pub struct TrainersPlugin;

impl Plugin for TrainersPlugin {
    fn name(&self) -> &str {
        "zima-train"
    }

    fn dependencies(&self) -> Vec<String> {
        vec![zima_models::plugin::PLUGIN_NAME.into()]
    }

    fn build(&self, registry: &mut Registry) -> Result<(), RegistryError> {
        registry.register::<dyn ModelTrainer>("slow-dit", |p: &ComponentParams, _ctx| {
            Ok(Box::new(SlowDitModel(build_slow_dit(p)?)))
        })?;
        registry
            .register::<dyn ModelTrainer>("fast-dit", |p, ctx| Ok(Box::new(FastDitModel(build_fast_dit(p, ctx)?))))?;
        registry
            .register::<dyn ModelTrainer>("causal-vae", |p, _ctx| Ok(Box::new(CausalVaeModel(build_causal_vae(p)?))))?;
        registry.register::<dyn Distiller>("dmd-slow", |p, _ctx| {
            p.check_keys(&["component", "student", "threads", "dmd"])?;
            let (dmd, threads) = dmd_settings(p)?;
            let student = build_slow_dit(&p.sub("student")?)?;
            Ok(Box::new(SlowDmd::new(SlowTrainer::new(student, SlowTrainConfig::default(), threads), dmd)))
        })?;
        registry.register::<dyn Distiller>("dmd-fast", |p, ctx| {
            p.check_keys(&["component", "student", "world_model", "threads", "dmd"])?;
            let (dmd, threads) = dmd_settings(p)?;
            let student = build_fast_dit(&p.sub("student")?, ctx)?;
            let slow = SlowWorldModel::new("slow-dit", build_slow_dit(&p.sub("world_model")?)?, 1);
            Ok(Box::new(FastDmd::new(FastTrainer::new(student, Some(slow), FastTrainConfig::default(), threads), dmd)))
        })?;
        Ok(())
    }
}
