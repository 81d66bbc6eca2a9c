//! A complete policy from a pipeline config: images + state + instruction → native actions.
//!
//! [`PipelinePolicy`] wires the pipeline's embodiment, tokenizer, text encoder, world model
//! (Slow), action head (Fast) and scheduler with the normaliser: one [`PipelinePolicy::act`]
//! packs the camera images into the three-row canvas, encodes it, encodes the state (unified,
//! normalised), embeds the instruction (cached per prompt), runs a Slow rollout for the
//! guidance and a Fast chunk, denormalises and decodes the chunk into the robot's native
//! actions. It is also the [`ServedPolicy`] behind `zima serve`.
//!
//! Settings come from an optional `[policy]` section:
//! `view_size = [h, w]` (pixels of one canvas row; default the `small` preset's 64×64),
//! `stats` (normaliser JSON; default identity — fine for untrained smoke models only),
//! `slow_steps`, `fast_steps` (default 2), `slow_only` (serve the Slow-only baseline), `seed` (default 0: served request `n` draws its noise
//! from `seed + n`; under the executor the seeds come from the executor's own seed, which
//! closed-loop runs set to this one, and are recorded, so `zima replay` is exact), `ticks_per_action` (control ticks per model
//! action step, default 1: a chunk's steps lie at the control ticks where the training clips
//! took them, see [`action_ticks`]), `replan_ticks` (the executor's execution horizon: ticks
//! between the observations of consecutive chunks, default 1), `adapter` (a learned native ↔ unified adapter written by stage
//! `post` with `[train] adapter`, `<run>/adapter.safetensors`; relative to the config's folder
//! like `stats`).
//!
//! With an `adapter`, the embodiment's slot mapping and the global normaliser are bypassed for
//! the state and the actions (the adapter's codes are already normalised): the state is
//! [`NativeAdapter::encode_state`], the committed prefix is encoded by
//! [`NativeAdapter::encode_actions`] (relative to the current state), and the model's unified
//! chunks — the Fast head's and the Slow-only baseline's — become native actions through
//! [`NativeAdapter::decode_actions`]. The embodiment still gives the cameras and the state
//! layout; its native state/action dims must equal the adapter's (checked at start-up).
//! Construction runs one dry inference on blank inputs, so a mismatched tokenizer / model /
//! view size fails at start-up naming the component, not at the first request.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

use zima_core::array::Array;
use zima_core::config::PipelineConfig;
use zima_core::embodiment::NativeChunk;
use zima_core::model::{FastRequest, Guidance, SlowRequest};
use zima_core::normalizer::Normalizer;
use zima_core::observation::{CameraRole, CameraView, Canvas, CanvasSpec, Image, Timestamp};
use zima_core::plugin::{Pipeline, Registry};
use zima_core::vectors::{ActionChunk, StateVec};
use zima_train::train::NativeAdapter;

use crate::executor::{FastBranch, RobotObservation, RuntimeError, SlowBranch};
use crate::server::{ArraySpec, ObsValue, ServedPolicy, ServerMetadata, SpecDtype};

/// `[policy]` settings.
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicySettings {
    /// Pixel size `[h, w]` of one canvas row.
    #[serde(default = "default_view")]
    pub view_size: [usize; 2],
    /// Normaliser statistics (JSON written by `zima stats`).
    #[serde(default)]
    pub stats: Option<String>,
    /// Slow denoising steps per rollout.
    #[serde(default = "two")]
    pub slow_steps: usize,
    /// Fast denoising steps per chunk.
    #[serde(default = "two")]
    pub fast_steps: usize,
    /// Base noise seed.
    #[serde(default)]
    pub seed: u64,
    /// Control ticks per model action step (the training clips' `8K·frame_stride / H`): a
    /// chunk's `H` steps lie at the ticks where the clips took them ([`action_ticks`]: step 0 at
    /// the observation's own tick, the last `H·r` ticks later), linearly interpolated between.
    /// Default 1.
    #[serde(default = "one")]
    pub ticks_per_action: usize,
    /// Control ticks between the observations of consecutive chunks under the executor
    /// (`ExecutorConfig::replan_ticks`, the execution horizon). Default 1: replan every tick.
    #[serde(default = "one")]
    pub replan_ticks: usize,
    /// A learned native ↔ unified adapter (`adapter.safetensors` of an adapted `post` run).
    #[serde(default)]
    pub adapter: Option<String>,
    /// Serve the Slow-only baseline (`zima serve`): each response is the Slow rollout's own
    /// `H/K` actions, no Fast head (the paper's Slow-only row). Default false (Slow + Fast).
    #[serde(default)]
    pub slow_only: bool,
    /// The executor's watchdogs (`[policy.watchdog]`; see [`crate::executor::WatchdogConfig`]).
    #[serde(default)]
    pub watchdog: crate::executor::WatchdogConfig,
}

fn one() -> usize {
    1
}

fn default_view() -> [usize; 2] {
    [64, 64]
}

fn two() -> usize {
    2
}

impl PolicySettings {
    /// The executor settings that run this policy at `control_hz` with the Slow refreshed at
    /// `slow_hz` and `prefix_steps` committed steps: the execution horizon (`replan_ticks`), the
    /// seed and the watchdogs are the policy section's.
    pub fn executor(&self, control_hz: f64, slow_hz: f64, prefix_steps: usize) -> crate::executor::ExecutorConfig {
        crate::executor::ExecutorConfig {
            control_hz,
            slow_hz,
            prefix_steps,
            replan_ticks: self.replan_ticks,
            seed: self.seed,
            watchdog: self.watchdog.clone(),
        }
    }
}

impl Default for PolicySettings {
    fn default() -> Self {
        Self {
            view_size: default_view(),
            stats: None,
            slow_steps: 2,
            fast_steps: 2,
            seed: 0,
            ticks_per_action: 1,
            replan_ticks: 1,
            adapter: None,
            slow_only: false,
            watchdog: crate::executor::WatchdogConfig::default(),
        }
    }
}

/// One observation in native units.
#[derive(Debug, Clone)]
pub struct PolicyInput<'a> {
    /// Camera images by role (missing roles become padded canvas rows).
    pub images: Vec<(CameraRole, Image)>,
    /// Native state (the embodiment's `state_names` order).
    pub state: &'a [f64],
    /// The instruction.
    pub prompt: &'a str,
    /// Observation time.
    pub stamp: Timestamp,
}

/// The inference components of a pipeline (a [`Pipeline`] minus its training-only parts).
pub struct PolicyParts {
    /// Pipeline name.
    pub name: String,
    /// `[embodiment]`.
    pub embodiment: Option<Box<dyn zima_core::embodiment::Embodiment>>,
    /// `[tokenizer]`.
    pub tokenizer: Option<Box<dyn zima_core::model::Tokenizer>>,
    /// `[text_encoder]`.
    pub text_encoder: Option<Box<dyn zima_core::model::TextEncoder>>,
    /// `[world_model]`.
    pub world_model: Option<Box<dyn zima_core::model::WorldModel>>,
    /// `[action_head]`.
    pub action_head: Option<Box<dyn zima_core::model::ActionHead>>,
    /// `[scheduler]`.
    pub scheduler: Option<Box<dyn zima_core::scheduler::Scheduler>>,
}

impl From<Pipeline> for PolicyParts {
    fn from(p: Pipeline) -> Self {
        Self {
            name: p.name,
            embodiment: p.embodiment,
            tokenizer: p.tokenizer,
            text_encoder: p.text_encoder,
            world_model: p.world_model,
            action_head: p.action_head,
            scheduler: p.scheduler,
        }
    }
}

/// A pipeline ready to act.
pub struct PipelinePolicy {
    pipeline: PolicyParts,
    settings: PolicySettings,
    normalizer: Normalizer,
    adapter: Option<NativeAdapter>,
    text_cache: Mutex<Option<(String, Array)>>,
    requests: AtomicU64,
}

/// The image key of a camera role in the served observation.
pub fn image_key(role: CameraRole) -> String {
    let name = serde_json::to_value(role)
        .ok()
        .and_then(|v| v.as_str().map(String::from))
        .unwrap_or_else(|| format!("{role:?}").to_lowercase());
    format!("observation/{name}")
}

impl PipelinePolicy {
    /// Builds the pipeline of `config` with `registry` and checks it with a dry run.
    pub fn from_config(registry: &Registry, config: &Path) -> Result<PipelinePolicy, RuntimeError> {
        let cfg = PipelineConfig::from_file(config).map_err(RuntimeError::policy)?;
        cfg.check_sections(&["policy", "topics", "train", "eval", "ros2", "robot", "server"])
            .map_err(RuntimeError::policy)?;
        let settings: PolicySettings = match cfg.section("policy") {
            Some(p) => p.parse().map_err(RuntimeError::policy)?,
            None => PolicySettings::default(),
        };
        let pipeline: PolicyParts = registry
            .build_pipeline(&cfg)
            .map_err(|e| RuntimeError::Policy(format!("building pipeline '{}': {e}", cfg.name)))?
            .into();
        for (part, what) in [
            (pipeline.embodiment.is_some(), "embodiment"),
            (pipeline.tokenizer.is_some(), "tokenizer"),
            (pipeline.text_encoder.is_some(), "text_encoder"),
            // without a world model the head acts without guidance (the no-world-model baseline)
            (pipeline.world_model.is_some() || !settings.slow_only, "world_model"),
            (pipeline.action_head.is_some(), "action_head"),
            (pipeline.scheduler.is_some(), "scheduler"),
        ] {
            if !part {
                return Err(RuntimeError::Policy(format!("{}: a policy needs a [{what}] section", cfg.file)));
            }
        }
        let emb_name = pipeline.embodiment.as_ref().map(|e| e.name().to_string()).unwrap_or_default();
        let normalizer = match &settings.stats {
            Some(s) => {
                let path = cfg.dir().join(s);
                let n = Normalizer::load(&path).map_err(RuntimeError::policy)?;
                n.check_embodiment(&emb_name).map_err(RuntimeError::policy)?;
                n
            }
            None => Normalizer::identity(&emb_name),
        };
        let adapter = match (&settings.adapter, pipeline.embodiment.as_deref()) {
            (Some(a), Some(emb)) => {
                let path = cfg.dir().join(a);
                let adapter = NativeAdapter::load(&path).map_err(|e| {
                    RuntimeError::Policy(format!("{}: policy.adapter '{}': {e}", cfg.file, path.display()))
                })?;
                zima_train::train::check_native_dims(adapter.config(), emb).map_err(|e| {
                    RuntimeError::Policy(format!("{}: policy.adapter '{}': {e}", cfg.file, path.display()))
                })?;
                Some(adapter)
            }
            _ => None,
        };
        let policy = PipelinePolicy {
            pipeline,
            settings,
            normalizer,
            adapter,
            text_cache: Mutex::new(None),
            requests: AtomicU64::new(0),
        };
        policy.dry_run().map_err(|e| RuntimeError::Policy(format!("{}: the pipeline does not run: {e}", cfg.file)))?;
        policy.requests.store(0, Ordering::SeqCst);
        Ok(policy)
    }

    fn dry_run(&self) -> Result<(), RuntimeError> {
        let emb = self.embodiment()?;
        let [h, w] = self.settings.view_size;
        let images = emb
            .camera_roles()
            .into_iter()
            .map(|r| Ok((r, Image::new("dry", w, h, vec![0; h * w * 3]).map_err(RuntimeError::policy)?)))
            .collect::<Result<Vec<_>, RuntimeError>>()?;
        let state = vec![0.0; emb.state_names().len()];
        self.act(&PolicyInput { images, state: &state, prompt: "dry run", stamp: Timestamp(0) })?;
        Ok(())
    }

    /// The components.
    pub fn parts(&self) -> &PolicyParts {
        &self.pipeline
    }

    /// The settings.
    pub fn settings(&self) -> &PolicySettings {
        &self.settings
    }

    fn embodiment(&self) -> Result<&dyn zima_core::embodiment::Embodiment, RuntimeError> {
        self.pipeline.embodiment.as_deref().ok_or_else(|| RuntimeError::Policy("the pipeline has no embodiment".into()))
    }

    /// Native action dimension and horizon `[H, D]`.
    pub fn action_shape(&self) -> [usize; 2] {
        let h = if self.settings.slow_only {
            self.pipeline.world_model.as_ref().map(|w| w.horizon()).unwrap_or(0)
        } else {
            self.pipeline.action_head.as_ref().map(|a| a.horizon()).unwrap_or(0)
        };
        let d = self.pipeline.embodiment.as_ref().map(|e| e.action_spec().len()).unwrap_or(0);
        [h, d]
    }

    fn text(&self, prompt: &str) -> Result<Array, RuntimeError> {
        if let Ok(guard) = self.text_cache.lock() {
            if let Some((p, a)) = guard.as_ref() {
                if p == prompt {
                    return Ok(a.clone());
                }
            }
        }
        let enc =
            self.pipeline.text_encoder.as_deref().ok_or_else(|| RuntimeError::Policy("no text encoder".into()))?;
        let a = enc.encode(prompt)?;
        if let Ok(mut guard) = self.text_cache.lock() {
            *guard = Some((prompt.to_string(), a.clone()));
        }
        Ok(a)
    }

    /// Encodes one observation: canvas latents, view mask, unified normalised state, text.
    pub fn prepare(&self, input: &PolicyInput<'_>) -> Result<Prepared, RuntimeError> {
        let p = &self.pipeline;
        let (Some(emb), Some(tok)) = (p.embodiment.as_deref(), p.tokenizer.as_deref()) else {
            return Err(RuntimeError::Policy("the pipeline lacks an embodiment or a tokenizer".into()));
        };
        let [rh, rw] = self.settings.view_size;
        let views: Vec<CameraView> = input
            .images
            .iter()
            .map(|(role, image)| CameraView {
                name: image_key(*role),
                role: *role,
                image: image.clone(),
                stamp: input.stamp,
            })
            .collect();
        let canvas = Canvas::pack(CanvasSpec { width: rw, row_height: rh, pad_value: -1.0 }, &views)
            .map_err(RuntimeError::policy)?;
        let frame = Array::new(vec![1, 3, 3 * rh, rw], canvas.pixels.clone()).map_err(RuntimeError::policy)?;
        let latents = tok.encode_views(&frame, canvas.view_mask)?;
        let state = self.encode_state(emb, input.state)?;
        Ok(Prepared { latents, view_mask: canvas.view_mask, state, text: self.text(input.prompt)?, stamp: input.stamp })
    }

    /// The adapter, when the policy has one.
    pub fn adapter(&self) -> Option<&NativeAdapter> {
        self.adapter.as_ref()
    }

    /// Native state → unified normalised state (the adapter's code, or the slot mapping and the
    /// normaliser).
    fn encode_state(
        &self,
        emb: &dyn zima_core::embodiment::Embodiment,
        native: &[f64],
    ) -> Result<StateVec, RuntimeError> {
        if let Some(a) = &self.adapter {
            return a.encode_state(native).map_err(RuntimeError::policy);
        }
        let mut state = emb.encode_state(native).map_err(RuntimeError::policy)?;
        self.normalizer.normalize_state(&mut state);
        Ok(state)
    }

    /// A committed native prefix (from native state `current`) → the unified normalised steps
    /// the Fast head conditions on.
    fn encode_prefix(
        &self,
        emb: &dyn zima_core::embodiment::Embodiment,
        native: &NativeChunk,
        current: &[f64],
    ) -> Result<ActionChunk, RuntimeError> {
        if let Some(a) = &self.adapter {
            return a.encode_actions(native, current).map_err(RuntimeError::policy);
        }
        let mut rel = emb.encode_actions_relative(native, current).map_err(RuntimeError::policy)?;
        self.normalizer.normalize_chunk(&mut rel);
        Ok(rel)
    }

    /// A model's unified normalised chunk → native actions from native state `current`, with
    /// the committed `prefix` steps returned exactly.
    fn decode_chunk(
        &self,
        emb: &dyn zima_core::embodiment::Embodiment,
        mut chunk: ActionChunk,
        current: &[f64],
        prefix: &[Vec<f64>],
    ) -> Result<NativeChunk, RuntimeError> {
        let mut native = match &self.adapter {
            Some(a) => a.decode_actions(&chunk, current).map_err(RuntimeError::policy)?,
            None => {
                self.normalizer.denormalize_chunk(&mut chunk);
                emb.decode_actions_relative(&chunk, current).map_err(RuntimeError::policy)?
            }
        };
        // the committed steps are returned exactly (no round trip through the unified space)
        let dim = native.dim;
        for (k, step) in prefix.iter().enumerate().take(native.horizon()) {
            if step.len() == dim {
                native.values[k * dim..(k + 1) * dim].copy_from_slice(step);
            }
        }
        if native.values.iter().any(|v| !v.is_finite()) {
            return Err(RuntimeError::Policy("the policy produced non-finite actions".into()));
        }
        Ok(native)
    }

    /// A Slow rollout from a prepared observation (noise seed `seed`): predicted latents, its
    /// auxiliary actions and the guidance.
    pub fn slow_output(&self, prep: &Prepared, seed: u64) -> Result<zima_core::model::SlowOutput, RuntimeError> {
        let p = &self.pipeline;
        let (Some(wm), Some(sched)) = (p.world_model.as_deref(), p.scheduler.as_deref()) else {
            return Err(RuntimeError::Policy("the pipeline lacks a world model or a scheduler".into()));
        };
        Ok(wm.rollout(
            &SlowRequest {
                context: &prep.latents,
                view_mask: prep.view_mask,
                state: Some(&prep.state),
                text: &prep.text,
                steps: self.settings.slow_steps,
                seed,
                observed_at: prep.stamp,
            },
            sched,
        )?)
    }

    /// The guidance of a Slow rollout from a prepared observation (noise seed `seed`).
    pub fn rollout(&self, prep: &Prepared, seed: u64) -> Result<std::sync::Arc<Guidance>, RuntimeError> {
        Ok(self.slow_output(prep, seed)?.guidance)
    }

    /// A Fast chunk in native units from a prepared observation, the guidance and the committed
    /// native prefix (its steps are returned exactly). `current` is the native state.
    pub fn chunk(
        &self,
        prep: &Prepared,
        current: &[f64],
        guidance: Option<&Guidance>,
        prefix: &[Vec<f64>],
        seed: u64,
    ) -> Result<NativeChunk, RuntimeError> {
        let p = &self.pipeline;
        let (Some(emb), Some(head), Some(sched)) =
            (p.embodiment.as_deref(), p.action_head.as_deref(), p.scheduler.as_deref())
        else {
            return Err(RuntimeError::Policy("the pipeline lacks an embodiment, an action head or a scheduler".into()));
        };
        let dim = emb.action_spec().len();
        let mut unified_prefix = Vec::with_capacity(prefix.len());
        if !prefix.is_empty() {
            if prefix.iter().any(|s| s.len() != dim) {
                return Err(RuntimeError::Policy(format!("prefix steps must have {dim} values")));
            }
            let native = NativeChunk { dim, values: prefix.iter().flatten().copied().collect() };
            let rel = self.encode_prefix(emb, &native, current)?;
            unified_prefix = (0..rel.horizon()).map(|h| rel.step_state(h)).collect();
        }
        let chunk = head.predict(
            &FastRequest {
                observation: &prep.latents,
                view_mask: prep.view_mask,
                state: &prep.state,
                text: &prep.text,
                guidance: if head.uses_guidance() { guidance } else { None },
                prefix: &unified_prefix,
                steps: self.settings.fast_steps,
                seed,
            },
            sched,
        )?;
        self.decode_chunk(emb, chunk, current, prefix)
    }

    /// The Slow branch's own (auxiliary) actions as a native chunk of `H/K` steps: the
    /// Slow-only baseline of the paper's comparison. The committed prefix is returned exactly.
    pub fn slow_chunk(
        &self,
        prep: &Prepared,
        current: &[f64],
        prefix: &[Vec<f64>],
        seed: u64,
    ) -> Result<NativeChunk, RuntimeError> {
        let emb = self.embodiment()?;
        let out = self.slow_output(prep, seed)?;
        let chunk = out.actions.ok_or_else(|| RuntimeError::Policy("the world model has no action stream".into()))?;
        self.decode_chunk(emb, chunk, current, prefix)
    }

    /// One observation → a native chunk `[H·D]` (row-major, f64): Slow rollout, then Fast.
    pub fn act(&self, input: &PolicyInput<'_>) -> Result<Vec<f64>, RuntimeError> {
        let n = self.requests.fetch_add(1, Ordering::SeqCst);
        let seed = self.settings.seed.wrapping_add(n);
        let prep = self.prepare(input)?;
        if self.settings.slow_only {
            return Ok(self.slow_chunk(&prep, input.state, &[], seed)?.values);
        }
        let guidance = match self.pipeline.world_model {
            Some(_) => Some(self.rollout(&prep, seed)?),
            None => None,
        };
        let native = self.chunk(&prep, input.state, guidance.as_deref(), &[], seed ^ 0x9e37_79b9_7f4a_7c15)?;
        Ok(native.values)
    }

    /// Several observations at once (a server's queued requests): one native chunk per input,
    /// in order, as [`PipelinePolicy::act`] gives them one after the other (the same noise
    /// seeds; equal up to the rounding of a batched pass). The Slow rollouts run as one
    /// [`WorldModel::rollout_batch`] and the Fast chunks as one [`ActionHead::predict_batch`],
    /// so a model that batches evaluates each denoising step of all of them in one pass.
    ///
    /// [`WorldModel::rollout_batch`]: zima_core::model::WorldModel::rollout_batch
    /// [`ActionHead::predict_batch`]: zima_core::model::ActionHead::predict_batch
    pub fn act_batch(&self, inputs: &[PolicyInput<'_>]) -> Vec<Result<Vec<f64>, RuntimeError>> {
        let seeds: Vec<u64> = inputs
            .iter()
            .map(|_| self.settings.seed.wrapping_add(self.requests.fetch_add(1, Ordering::SeqCst)))
            .collect();
        let mut out: Vec<Option<Result<Vec<f64>, RuntimeError>>> = inputs.iter().map(|_| None).collect();
        let mut ready: Vec<(usize, Prepared)> = Vec::with_capacity(inputs.len());
        for (i, input) in inputs.iter().enumerate() {
            match self.prepare(input) {
                Ok(p) => ready.push((i, p)),
                Err(e) => out[i] = Some(Err(e)),
            }
        }
        let p = &self.pipeline;
        // the Slow rollouts, batched
        let mut guidance: Vec<Option<std::sync::Arc<Guidance>>> = ready.iter().map(|_| None).collect();
        if let Some(wm) = p.world_model.as_deref() {
            let Some(sched) = p.scheduler.as_deref() else {
                return fill(out, || RuntimeError::Policy("the pipeline lacks a scheduler".into()));
            };
            let reqs: Vec<SlowRequest<'_>> = ready
                .iter()
                .map(|(i, prep)| SlowRequest {
                    context: &prep.latents,
                    view_mask: prep.view_mask,
                    state: Some(&prep.state),
                    text: &prep.text,
                    steps: self.settings.slow_steps,
                    seed: seeds[*i],
                    observed_at: prep.stamp,
                })
                .collect();
            for (k, r) in wm.rollout_batch(&reqs, sched).into_iter().enumerate() {
                let i = ready[k].0;
                match r {
                    Err(e) => out[i] = Some(Err(e.into())),
                    Ok(o) if self.settings.slow_only => {
                        out[i] = Some(match (self.embodiment(), o.actions) {
                            (Ok(emb), Some(chunk)) => {
                                self.decode_chunk(emb, chunk, inputs[i].state, &[]).map(|n| n.values)
                            }
                            (Err(e), _) => Err(e),
                            (_, None) => Err(RuntimeError::Policy("the world model has no action stream".into())),
                        })
                    }
                    Ok(o) => guidance[k] = Some(o.guidance),
                }
            }
        } else if self.settings.slow_only {
            return fill(out, || RuntimeError::Policy("the pipeline lacks a world model or a scheduler".into()));
        }
        // the Fast chunks, batched
        let (Ok(emb), Some(head), Some(sched)) = (self.embodiment(), p.action_head.as_deref(), p.scheduler.as_deref())
        else {
            return fill(out, || {
                RuntimeError::Policy("the pipeline lacks an embodiment, an action head or a scheduler".into())
            });
        };
        let fast: Vec<usize> = (0..ready.len()).filter(|&k| out[ready[k].0].is_none()).collect();
        let reqs: Vec<FastRequest<'_>> = fast
            .iter()
            .map(|&k| {
                let (i, prep) = &ready[k];
                FastRequest {
                    observation: &prep.latents,
                    view_mask: prep.view_mask,
                    state: &prep.state,
                    text: &prep.text,
                    guidance: if head.uses_guidance() { guidance[k].as_deref() } else { None },
                    prefix: &[],
                    steps: self.settings.fast_steps,
                    seed: seeds[*i] ^ 0x9e37_79b9_7f4a_7c15,
                }
            })
            .collect();
        for (&k, r) in fast.iter().zip(head.predict_batch(&reqs, sched)) {
            let i = ready[k].0;
            out[i] = Some(
                r.map_err(RuntimeError::from)
                    .and_then(|chunk| self.decode_chunk(emb, chunk, inputs[i].state, &[]).map(|n| n.values)),
            );
        }
        fill(out, || RuntimeError::Policy("request not answered".into()))
    }

    /// Actions per training clip, `H`: the Fast head's horizon (its chunk is a whole clip's
    /// actions); without an action head, the world model's (its chunk is then taken as a clip).
    fn clip_horizon(&self) -> usize {
        let p = &self.pipeline;
        p.action_head.as_ref().map(|a| a.horizon()).or_else(|| p.world_model.as_ref().map(|w| w.horizon())).unwrap_or(0)
    }

    /// The control tick of each model step of a chunk, relative to the tick of its observation
    /// (see [`action_ticks`]).
    fn step_ticks(&self) -> Vec<usize> {
        action_ticks(self.clip_horizon(), self.settings.ticks_per_action.max(1))
    }

    /// Ticks covered by a chunk of `steps` model steps: its last step's tick + 1.
    fn tick_horizon(&self, steps: usize) -> usize {
        let at = self.step_ticks();
        match steps.checked_sub(1) {
            Some(last) => at.get(last).map_or(0, |t| t + 1),
            None => 0,
        }
    }

    /// The model-step prefix of a committed tick prefix: the committed commands at the ticks
    /// of the model's steps.
    fn model_prefix(&self, ticks: &[Vec<f64>]) -> Vec<Vec<f64>> {
        self.step_ticks().into_iter().take_while(|&t| t < ticks.len()).map(|t| ticks[t].clone()).collect()
    }

    /// A model-step chunk spread over control ticks (see [`action_ticks`]); the committed
    /// ticks are returned exactly.
    fn to_ticks(&self, native: NativeChunk, prefix: &[Vec<f64>]) -> NativeChunk {
        let d = native.dim;
        let mut values = spread_over_ticks(&native.values, d, &self.step_ticks());
        for (k, tick) in prefix.iter().enumerate() {
            if tick.len() == d && (k + 1) * d <= values.len() {
                values[k * d..(k + 1) * d].copy_from_slice(tick);
            }
        }
        NativeChunk { dim: d, values }
    }

    /// The policy input of a robot observation.
    pub fn robot_input<'a>(&self, obs: &'a RobotObservation) -> PolicyInput<'a> {
        PolicyInput {
            images: obs.views.iter().map(|v| (v.role, v.image.clone())).collect(),
            state: &obs.state,
            prompt: &obs.instruction,
            stamp: obs.stamp,
        }
    }
}

/// The control tick of each of a clip's `h` action steps, relative to the tick of the
/// observation that anchors the clip, with `r` = [`PolicySettings::ticks_per_action`].
///
/// A training clip (zima-train's `clips`) takes its `H` actions at `H` query times evenly
/// spaced from its first to its last frame, a span of `H·r` control ticks, so step `i` is the
/// command of tick `⌊H·r·i / (H−1)⌋`: for `H = 8`, `r = 2` the ticks 0, 2, 4, 6, 9, 11, 13, 16.
/// Step 0 is the command sent at the anchoring observation's own tick.
pub fn action_ticks(h: usize, r: usize) -> Vec<usize> {
    if h <= 1 {
        return vec![0; h];
    }
    let span = h * r;
    (0..h).map(|i| span * i / (h - 1)).collect()
}

/// Model steps (`values`, row-major `[n, d]`) at control ticks `at` (ascending; the first `n`
/// are used) → one command per tick from tick 0 to the last step's tick, linear between
/// consecutive steps (each step exactly at its own tick).
pub fn spread_over_ticks(values: &[f64], d: usize, at: &[usize]) -> Vec<f64> {
    let steps: Vec<&[f64]> = values.chunks_exact(d.max(1)).collect();
    let n = steps.len().min(at.len());
    let Some(last) = n.checked_sub(1) else { return Vec::new() };
    let mut out = Vec::with_capacity((at[last] + 1) * d);
    out.extend_from_slice(steps[0]);
    for i in 1..n {
        let (t0, t1) = (at[i - 1], at[i]);
        for t in t0 + 1..=t1 {
            let w = (t - t0) as f64 / (t1 - t0) as f64;
            out.extend(steps[i - 1].iter().zip(steps[i]).map(|(a, b)| a + w * (b - a)));
        }
    }
    out
}

/// An encoded observation.
#[derive(Debug, Clone)]
pub struct Prepared {
    /// Canvas latents `[C, 1, h, w]`.
    pub latents: Array,
    /// Which canvas rows are real.
    pub view_mask: zima_core::observation::ViewMask,
    /// Unified normalised state.
    pub state: zima_core::vectors::StateVec,
    /// Instruction embedding.
    pub text: Array,
    /// Observation time.
    pub stamp: Timestamp,
}

/// The Slow branch of the executor: one rollout per refresh, its noise from the executor's seed.
impl SlowBranch for PipelinePolicy {
    fn rollout(&self, obs: &RobotObservation, seed: u64) -> Result<Guidance, RuntimeError> {
        let prep = self.prepare(&self.robot_input(obs))?;
        let g = PipelinePolicy::rollout(self, &prep, seed)?;
        Ok((*g).clone())
    }
}

/// The Fast branch of the executor.
impl FastBranch for PipelinePolicy {
    fn horizon(&self) -> usize {
        let h = self.pipeline.action_head.as_ref().map(|a| a.horizon()).unwrap_or(0);
        self.tick_horizon(h)
    }

    fn prepare_guidance(&self, guidance: &Guidance) -> Result<(), RuntimeError> {
        match self.pipeline.action_head.as_deref() {
            Some(head) if head.uses_guidance() => Ok(head.prepare_guidance(guidance)?),
            _ => Ok(()),
        }
    }

    fn label(&self) -> &str {
        "pipeline"
    }

    fn chunk(
        &self,
        obs: &RobotObservation,
        guidance: Option<&Guidance>,
        prefix: &[Vec<f64>],
        seed: u64,
    ) -> Result<NativeChunk, RuntimeError> {
        let prep = self.prepare(&self.robot_input(obs))?;
        let steps = self.model_prefix(prefix);
        let native = PipelinePolicy::chunk(self, &prep, &obs.state, guidance, &steps, seed)?;
        Ok(self.to_ticks(native, prefix))
    }
}

impl ServedPolicy for PipelinePolicy {
    fn metadata(&self) -> ServerMetadata {
        let [h, w] = self.settings.view_size;
        let mut spec = BTreeMap::new();
        let (roles, state_len, name) = match self.pipeline.embodiment.as_deref() {
            Some(e) => (e.camera_roles(), e.state_names().len(), e.name().to_string()),
            None => (Vec::new(), 0, String::new()),
        };
        for role in roles {
            spec.insert(image_key(role), ArraySpec { shape: vec![h, w, 3], dtype: SpecDtype::Uint8 });
        }
        spec.insert("observation/state".into(), ArraySpec { shape: vec![state_len], dtype: SpecDtype::Float32 });
        spec.insert("prompt".into(), ArraySpec { shape: vec![], dtype: SpecDtype::Str });
        ServerMetadata {
            observation_spec: spec,
            action_shape: self.action_shape(),
            embodiment: name,
            policy: self.pipeline.name.clone(),
        }
    }

    fn infer(&self, obs: &BTreeMap<String, ObsValue>) -> Result<Vec<f32>, RuntimeError> {
        let (images, state, prompt) = self.served_input(obs)?;
        let out = self.act(&PolicyInput { images, state: &state, prompt: &prompt, stamp: Timestamp(0) })?;
        Ok(out.into_iter().map(|v| v as f32).collect())
    }

    /// The queued requests as one [`PipelinePolicy::act_batch`].
    fn infer_batch(&self, obs: &[&BTreeMap<String, ObsValue>]) -> Vec<Result<Vec<f32>, RuntimeError>> {
        let decoded: Vec<Result<ServedInput, RuntimeError>> = obs.iter().map(|o| self.served_input(o)).collect();
        let answers = {
            let inputs: Vec<PolicyInput<'_>> = decoded
                .iter()
                .filter_map(|d| d.as_ref().ok())
                .map(|(images, state, prompt)| PolicyInput {
                    images: images.clone(),
                    state,
                    prompt,
                    stamp: Timestamp(0),
                })
                .collect();
            self.act_batch(&inputs)
        };
        let mut answers = answers.into_iter();
        let mut out = Vec::with_capacity(obs.len());
        for d in decoded {
            out.push(match d {
                Err(e) => Err(e),
                Ok(_) => answers
                    .next()
                    .unwrap_or_else(|| Err(RuntimeError::Policy("request not answered".into())))
                    .map(|v| v.into_iter().map(|x| x as f32).collect()),
            });
        }
        out
    }
}

/// A served observation decoded: camera images, native state, prompt.
type ServedInput = (Vec<(CameraRole, Image)>, Vec<f64>, String);

/// `Some` results as they are, `None` (unanswered) as `err()`.
fn fill<T>(out: Vec<Option<Result<T, RuntimeError>>>, err: impl Fn() -> RuntimeError) -> Vec<Result<T, RuntimeError>> {
    out.into_iter().map(|r| r.unwrap_or_else(|| Err(err()))).collect()
}

impl PipelinePolicy {
    /// A served observation's images, state and prompt, checked.
    fn served_input(&self, obs: &BTreeMap<String, ObsValue>) -> Result<ServedInput, RuntimeError> {
        let emb = self.embodiment()?;
        let mut images = Vec::new();
        for role in emb.camera_roles() {
            let key = image_key(role);
            match obs.get(&key) {
                Some(ObsValue::U8 { shape, data }) if shape.len() == 3 && shape[2] == 3 => {
                    let img = Image::new(&key, shape[1], shape[0], data.clone()).map_err(RuntimeError::policy)?;
                    images.push((role, img));
                }
                Some(_) => return Err(RuntimeError::Policy(format!("'{key}' must be a uint8 [H, W, 3] image"))),
                None => {} // a missing camera is a padded canvas row
            }
        }
        let state: Vec<f64> = match obs.get("observation/state") {
            Some(ObsValue::F32 { data, .. }) => data.iter().map(|v| *v as f64).collect(),
            _ => return Err(RuntimeError::Policy("'observation/state' (float32) is required".into())),
        };
        let prompt = match obs.get("prompt") {
            Some(ObsValue::Str(s)) => s.clone(),
            _ => String::new(),
        };
        Ok((images, state, prompt))
    }
}

/// The Slow-only baseline as the executor's Fast branch: every chunk is the Slow branch's own
/// `H/K` actions (no Fast head, no guidance).
pub struct SlowOnly(pub std::sync::Arc<PipelinePolicy>);

impl FastBranch for SlowOnly {
    fn horizon(&self) -> usize {
        let h = self.0.pipeline.world_model.as_ref().map(|w| w.horizon()).unwrap_or(0);
        self.0.tick_horizon(h)
    }

    fn label(&self) -> &str {
        "slow_only"
    }

    fn chunk(
        &self,
        obs: &RobotObservation,
        _guidance: Option<&Guidance>,
        prefix: &[Vec<f64>],
        seed: u64,
    ) -> Result<NativeChunk, RuntimeError> {
        let prep = self.0.prepare(&self.0.robot_input(obs))?;
        let steps = self.0.model_prefix(prefix);
        let native = self.0.slow_chunk(&prep, &obs.state, &steps, seed)?;
        Ok(self.0.to_ticks(native, prefix))
    }
}

#[cfg(test)]
mod tests {
    use super::{action_ticks, spread_over_ticks};

    #[test]
    fn action_ticks_are_the_clips_query_times() {
        // 8 actions over the 16 control ticks of a clip (zima-train: τ_h = ⌊16·h/7⌋)
        assert_eq!(action_ticks(8, 2), vec![0, 2, 4, 6, 9, 11, 13, 16]);
        assert_eq!(action_ticks(4, 1), vec![0, 1, 2, 4]);
        assert_eq!(action_ticks(1, 2), vec![0]);
        assert!(action_ticks(0, 2).is_empty());
    }

    #[test]
    fn spread_puts_each_step_at_its_tick_and_interpolates_between() {
        // two dims, steps at ticks 0, 2, 5
        let values = [0.0, 10.0, 2.0, 12.0, 8.0, 18.0];
        let out = spread_over_ticks(&values, 2, &[0, 2, 5]);
        let want = [0.0, 10.0, 1.0, 11.0, 2.0, 12.0, 4.0, 14.0, 6.0, 16.0, 8.0, 18.0];
        assert_eq!(out.len(), want.len());
        for (a, b) in out.iter().zip(want) {
            assert!((a - b).abs() < 1e-12, "{out:?}");
        }
        // fewer steps than ticks given: only the first steps' ticks are covered
        assert_eq!(spread_over_ticks(&values[..4], 2, &[0, 2, 5]).len(), 6);
        assert!(spread_over_ticks(&[], 2, &[0, 2]).is_empty());
    }
}
