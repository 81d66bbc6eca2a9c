//! Model-side core traits: `Tokenizer`, `TextEncoder`, `WorldModel` (Slow), `ActionHead` (Fast),
//! and the guidance cache the Slow branch hands to the Fast one.
//!
//! All traits are object-safe (`Box<dyn …>` from the [`Registry`](crate::plugin::Registry)) and
//! `Send + Sync`, so the runtime can run the Slow branch on its own thread and share
//! [`Guidance`] read-only (`Arc`) with the Fast loop.
//!
//! # Shapes (legend: C latent channels, T frames, T' latent frames, H×W pixels, h×w latent
//! grid, L text tokens, E text width, N guidance layers, Tv video tokens, Dk K/V width)
//! - video in: `[T, 3, 3·Hrow, W]` canvas frames in [-1, 1] ([`crate::observation::Canvas`]).
//! - latents: `[C, T', h, w]`, with `T' = 1 + (T − 1)/st` for a causal temporal stride `st`.
//! - text embedding: `[L, E]`.
//! - guidance: per denoising step, per layer, `K, V: [Tv, Dk]`.
//! - actions: [`ActionChunk`] `[H, 100]`, normalised units.

use crate::array::Array;
use crate::observation::{Timestamp, ViewMask};
use crate::scheduler::Scheduler;
use crate::vectors::{ActionChunk, StateVec};
use std::sync::Arc;

/// Errors every model-side trait returns.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// An input had the wrong shape.
    #[error("{model}: input '{input}' has shape {got:?}, expected {expected}")]
    Shape {
        /// Model name.
        model: String,
        /// Input name.
        input: String,
        /// Actual shape.
        got: Vec<usize>,
        /// Expected shape, in words.
        expected: String,
    },
    /// NaN/Inf appeared in an input or output.
    #[error("{model}: non-finite values in '{tensor}'")]
    NonFinite {
        /// Model name.
        model: String,
        /// Tensor name.
        tensor: String,
    },
    /// The request is inconsistent with the model (e.g. guidance from another model).
    #[error("{model}: {message}")]
    Invalid {
        /// Model name.
        model: String,
        /// What is wrong.
        message: String,
    },
    /// A failure inside the compute engine or I/O.
    #[error("{model}: {message}")]
    Backend {
        /// Model name.
        model: String,
        /// Message.
        message: String,
    },
}

/// Images ⇄ video latents.
pub trait Tokenizer: Send + Sync {
    /// Component name.
    fn name(&self) -> &str;
    /// `(temporal, height, width)` strides from pixels to latents.
    fn strides(&self) -> (usize, usize, usize);
    /// Latent channels C.
    fn latent_channels(&self) -> usize;
    /// Number of latent frames for `frames` input frames (causal: first frame alone).
    fn latent_frames(&self, frames: usize) -> usize {
        let st = self.strides().0.max(1);
        if frames == 0 {
            0
        } else {
            1 + (frames - 1) / st
        }
    }
    /// Encodes `[T, 3, H, W]` frames into `[C, T', h, w]` latents.
    fn encode(&self, video: &Array) -> Result<Array, ModelError>;
    /// Decodes `[C, T', h, w]` latents back into `[T, 3, H, W]` frames.
    fn decode(&self, latents: &Array) -> Result<Array, ModelError>;
    /// Encodes a three-row canvas video and zeroes the latents of invalid views.
    ///
    /// The latent height `h` splits into [`CANVAS_ROWS`](crate::observation::CANVAS_ROWS)
    /// equal rows (row `r` = latent rows `r·h/3 .. (r+1)·h/3`, which cover exactly canvas row
    /// `r` when the tokenizer's height stride divides the view height); every latent of a row
    /// whose `views` entry is false is set to 0. A tokenizer without spatial mixing across
    /// rows (both in zima-models) then gives latents that do not depend on a padded view's
    /// pixels at all.
    ///
    /// # Shapes
    /// `video: [T, 3, 3·Hrow, W]` → `[C, T', h, w]` with `h % 3 == 0` (else
    /// [`ModelError::Shape`]).
    fn encode_views(&self, video: &Array, views: ViewMask) -> Result<Array, ModelError> {
        let mut z = self.encode(video)?;
        let rows = crate::observation::CANVAS_ROWS;
        let s = z.shape().to_vec();
        if s.len() != 4 || s[2] % rows != 0 {
            return Err(ModelError::Shape {
                model: self.name().to_string(),
                input: "latents".into(),
                got: s,
                expected: format!("[C, T', h, w] with h divisible by {rows} canvas rows"),
            });
        }
        let (hh, ww) = (s[2], s[3]);
        if z.is_empty() {
            return Ok(z);
        }
        let per_row = hh / rows;
        for plane in z.data_mut().chunks_mut(hh * ww) {
            for (y, line) in plane.chunks_mut(ww).enumerate() {
                if !views.get(y / per_row) {
                    line.fill(0.0);
                }
            }
        }
        Ok(z)
    }
}

/// Instruction text → `[L, E]` embeddings for cross-attention.
pub trait TextEncoder: Send + Sync {
    /// Component name.
    fn name(&self) -> &str;
    /// Embedding width E.
    fn width(&self) -> usize;
    /// Embeds one instruction.
    fn encode(&self, text: &str) -> Result<Array, ModelError>;
}

/// Per-layer K/V of the Slow branch's video tokens at one denoising step.
#[derive(Debug, Clone, PartialEq)]
pub struct LayerKv {
    /// Keys `[Tv, Dk]` (the producer documents the form; zima's Slow DiT exports them after
    /// the layer's k-norm and before RoPE, with [`Guidance::positions`]).
    pub k: Array,
    /// Values `[Tv, Dk]`.
    pub v: Array,
}

/// The guidance cache: what the Slow branch exports for the Fast branch (docs/design.md §3, §8).
///
/// `steps[j][l]` is layer `l`'s video K/V at Slow denoising step `j` (DMD's Fast distillation
/// feeds Fast step j from Slow step j; deployment uses the last step by default).
#[derive(Debug, Clone, PartialEq)]
pub struct Guidance {
    /// Name of the model that produced it (checked by the consumer).
    pub model: String,
    /// Per step, per layer K/V.
    pub steps: Vec<Vec<LayerKv>>,
    /// `[Tv]` positions `(frame, row, col)` of the exported tokens in the producer's sequence
    /// (the consumer applies its own rotary embedding with them); empty when not positional.
    pub positions: Vec<[f32; 3]>,
    /// `[Tv]` which exported tokens are real (false for padded canvas views); empty = all.
    pub valid: Vec<bool>,
    /// Time of the observation the rollout started from.
    pub observed_at: Timestamp,
    /// Sequence number of the rollout (monotonic per runtime).
    pub sequence: u64,
}

impl Guidance {
    /// Number of exported layers (0 when empty).
    pub fn layers(&self) -> usize {
        self.steps.first().map(Vec::len).unwrap_or(0)
    }

    /// The K/V to use at Fast step `j`: Slow step `j`, or the last one if Slow ran fewer steps.
    pub fn for_step(&self, j: usize) -> Option<&[LayerKv]> {
        let n = self.steps.len();
        if n == 0 {
            None
        } else {
            Some(&self.steps[j.min(n - 1)])
        }
    }
}

/// What the Slow branch gets for one rollout.
#[derive(Debug, Clone)]
pub struct SlowRequest<'a> {
    /// Clean context latents of the observed frames `[C, Tc, h, w]`.
    pub context: &'a Array,
    /// Which canvas rows are real.
    pub view_mask: ViewMask,
    /// The current state, normalised (None in video-only mode).
    pub state: Option<&'a StateVec>,
    /// Text embedding `[L, E]`.
    pub text: &'a Array,
    /// Number of denoising evaluations.
    pub steps: usize,
    /// Seed of the initial noise (rollouts are deterministic given it).
    pub seed: u64,
    /// Observation time (copied into the guidance).
    pub observed_at: Timestamp,
}

/// What the Slow branch returns.
#[derive(Debug, Clone)]
pub struct SlowOutput {
    /// Predicted future latents `[C, Tf, h, w]`.
    pub video: Array,
    /// Auxiliary action prediction (normalised, relative), when the action stream is active.
    pub actions: Option<ActionChunk>,
    /// The exported K/V guidance.
    pub guidance: Arc<Guidance>,
}

/// The Slow branch: a world model that imagines the future and exports guidance.
pub trait WorldModel: Send + Sync {
    /// Component name.
    fn name(&self) -> &str;
    /// Number of layers whose video K/V are exported.
    fn guidance_layers(&self) -> usize;
    /// Action horizon H of its auxiliary action stream (0 for video-only models).
    fn horizon(&self) -> usize;
    /// Denoises the next chunk from context with `scheduler` and exports the guidance.
    fn rollout(&self, request: &SlowRequest<'_>, scheduler: &dyn Scheduler) -> Result<SlowOutput, ModelError>;
    /// Several rollouts at once (requests from different clients, e.g. a policy server's
    /// queue), one result per request, in order. Each is the rollout [`WorldModel::rollout`]
    /// gives for that request alone, up to the rounding of a batched pass. The default runs
    /// them one by one; a model that can evaluate them in one batched forward pass overrides it.
    fn rollout_batch(
        &self,
        requests: &[SlowRequest<'_>],
        scheduler: &dyn Scheduler,
    ) -> Vec<Result<SlowOutput, ModelError>> {
        requests.iter().map(|r| self.rollout(r, scheduler)).collect()
    }
}

/// What the Fast branch gets for one action chunk.
#[derive(Debug, Clone)]
pub struct FastRequest<'a> {
    /// Latest observation latents `[C, 1, h, w]` (or more frames).
    pub observation: &'a Array,
    /// Which canvas rows are real.
    pub view_mask: ViewMask,
    /// The current state, normalised.
    pub state: &'a StateVec,
    /// Text embedding `[L, E]`.
    pub text: &'a Array,
    /// The newest guidance, when the head uses it.
    pub guidance: Option<&'a Guidance>,
    /// The committed prefix: the first `p` steps of the chunk, given clean (normalised,
    /// relative to `state`). Empty for none.
    pub prefix: &'a [StateVec],
    /// Number of denoising evaluations.
    pub steps: usize,
    /// Seed of the initial noise.
    pub seed: u64,
}

/// The Fast branch: an action chunk from the latest observation, state, prefix and guidance.
pub trait ActionHead: Send + Sync {
    /// Component name.
    fn name(&self) -> &str;
    /// Chunk horizon H.
    fn horizon(&self) -> usize;
    /// Whether it reads Slow guidance (false for guidance-free heads).
    fn uses_guidance(&self) -> bool;
    /// Predicts a horizon-H chunk whose first `prefix.len()` steps equal the prefix.
    fn predict(&self, request: &FastRequest<'_>, scheduler: &dyn Scheduler) -> Result<ActionChunk, ModelError>;
    /// Several chunks at once (requests from different clients, e.g. a policy server's queue),
    /// one result per request, in order. Each is the chunk [`ActionHead::predict`] gives for
    /// that request alone, up to the rounding of a batched pass. The default answers them one
    /// by one; a head that can evaluate them in one batched forward pass overrides it.
    fn predict_batch(
        &self,
        requests: &[FastRequest<'_>],
        scheduler: &dyn Scheduler,
    ) -> Vec<Result<ActionChunk, ModelError>> {
        requests.iter().map(|r| self.predict(r, scheduler)).collect()
    }
    /// Precompute what the head derives from a guidance alone (e.g. its adapted K/V), so that
    /// [`ActionHead::predict`] with this guidance finds it ready. The runtime calls this on the
    /// Slow thread as each guidance is produced, off the control path. Default: nothing.
    fn prepare_guidance(&self, guidance: &Guidance) -> Result<(), ModelError> {
        let _ = guidance;
        Ok(())
    }
}
