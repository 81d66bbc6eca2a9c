//! The training loops of docs/design.md §5: flow matching for the Slow world model (stages I–III) and
//! for the Fast action head (Slow frozen, RTC offset + committed prefix).
//!
//! Legend: `B` batch, `K` transitions of a clip, `fpb` latent frames per block, `Cz` latent
//! channels, `H` action horizon, `na = H/K` actions per transition, `A = 100`.
//!
//! # Flow matching (docs/design.md §5)
//! `x_σ = (1 − σ)·x + σ·ε`, target velocity `v = ε − x`, masked MSE. The noise level of a
//! training block is `σ = s·u / (1 + (s − 1)·u)` with `u ~ U(0, 1)` and the sampler's shift `s`
//! (**decision**: the same shifted distribution the σ schedule uses at inference, so training
//! spends its effort where sampling does).
//! * **Slow** ([`slow::SlowTrainer`]): every transition `i` of a clip draws its own `σ_i`, shared
//!   by its video target `z_i` and its actions `a_i` (coupled noise); the block-causal layout
//!   teacher-forces all `K` transitions in one pass. Loss `λ_vid·L_vid + λ_act·L_act`: `L_vid`
//!   over the target tokens of valid views, `L_act` over valid action slots. Stage I
//!   (`video_only`) drops the state/action streams and `L_act`.
//! * **Fast** ([`fast::FastTrainer`]): the Slow DiT is frozen and supplies the guidance (its
//!   per-layer video K/V from a rollout on the sample's context, one of its denoising steps
//!   drawn at random); the sample's chunk is already shifted by the RTC offset δ (the last δ
//!   steps are padding); a prefix of `p ∈ [0, max_prefix]` steps is given clean (σ = 0) and only
//!   the suffix is noised and supervised.
//!
//! Batches mix samples of different view validity or padding: they are grouped by layout and
//! the groups' gradients accumulated (each weighted by its share of the batch).
//!
//! * **DMD** (docs/design.md §6, [`dmd`]): [`dmd::SlowDmd`] distils the Slow world model 8 → 2
//!   evaluations (video + action terms), then [`dmd::FastDmd`] the Fast head reading the
//!   (distilled) Slow's guidance step by step; one shared generator/fake-score loop, both
//!   [`zima_core::distill::Distiller`]s.
//!
//! * **New embodiments** ([`adapter`]): stage III with a learned native ↔ unified adapter
//!   (`[train] adapter = { … }` of stage `post`, [`runner`]; `[policy] adapter` at runtime).
//! * **Tokenizer** ([`tokenizer::VaeTrainer`]): the causal VAE by reconstruction.
//!
//! All randomness of step `n` comes from `mix(seed, n)`, each sample from its own stream keyed
//! by its position in the step's global batch ([`sample_rngs`], [`Draws`]), so a run resumed
//! from a checkpoint at step `n` draws exactly what the uninterrupted run drew, and a sample
//! draws the same in one process as on whichever rank of a data-parallel job
//! ([`crate::parallel`]) trains it.

pub mod adapter;
pub mod dmd;
pub mod ema;
pub mod fast;
pub mod runner;
pub mod sample;
pub mod slow;
pub mod tokenizer;
pub mod trainer;

pub use adapter::{AdaptedPost, AdaptedReport, AdapterConfig, AdapterTrainConfig, NativeAdapter, NativeClip};
pub use dmd::{DmdConfig, DmdReport, FastDmd, SlowDmd};
pub use ema::Ema;
pub use fast::{FastTrainConfig, FastTrainer};
pub use runner::{
    check_native_dims, run_stage, AdapterSection, ClipEncoder, DataEntry, Stage, StageInputs, StageSummary,
    TrainSection,
};
pub use sample::{latent_frame, FastSample, SlowSample};
pub use slow::{SlowTrainConfig, SlowTrainer};
pub use tokenizer::{VaeTrainConfig, VaeTrainer};
pub use trainer::{ModelTrainer, StageOutputs, StageSetup, StageTrainer, StepData, StepResult, TrainersPlugin};

use zima_models::engine::Rng;

/// The report of one optimiser step.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct StepReport {
    /// Total loss.
    pub loss: f32,
    /// Video part (0 when absent).
    pub loss_vid: f32,
    /// Action part (0 when absent).
    pub loss_act: f32,
    /// Global gradient norm before clipping.
    pub grad_norm: f32,
    /// Learning rate used.
    pub lr: f32,
}

/// Training errors.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// The compute engine failed.
    #[error("{0}")]
    Engine(#[from] zima_models::engine::EngineError),
    /// A sample does not fit the model.
    #[error("training sample {index}: {message}")]
    Sample {
        /// Sample index in the batch.
        index: usize,
        /// What is wrong.
        message: String,
    },
    /// A model call failed.
    #[error("{0}")]
    Model(#[from] zima_core::model::ModelError),
    /// A training setting that cannot run.
    #[error("{0}")]
    Settings(String),
}

/// The generator of step `step` of a run seeded with `seed`.
pub fn step_rng(seed: u64, step: u64) -> Rng {
    let mut z = seed ^ step.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    Rng::new(z ^ (z >> 31))
}

/// The noise streams of the samples at positions `keys` of step `step`'s global batch: stream
/// `k` is the `k`-th seed drawn from the step's generator, so what a sample draws does not
/// depend on the other samples of its shard nor on which rank of a data-parallel job
/// ([`crate::parallel`]) trains it.
///
/// Errors for a key at or past [`MAX_BATCH_POSITION`].
pub fn sample_rngs(seed: u64, step: u64, keys: &[u64]) -> Result<Vec<Rng>, TrainError> {
    if let Some((i, k)) = keys.iter().enumerate().find(|(_, k)| **k >= MAX_BATCH_POSITION) {
        return Err(TrainError::Sample {
            index: i,
            message: format!("noise key {k}: a position in the global batch must be below {MAX_BATCH_POSITION}"),
        });
    }
    let n = keys.iter().max().map_or(0, |m| *m as usize + 1);
    let mut r = step_rng(seed, step);
    let all: Vec<u64> = (0..n).map(|_| r.next_u64()).collect();
    Ok(keys.iter().map(|&k| Rng::new(all[k as usize])).collect())
}

/// The largest global batch whose positions [`sample_rngs`] keys (2²⁰ samples per step).
pub const MAX_BATCH_POSITION: u64 = 1 << 20;

/// Where samples draw their randomness: training steps draw sample `i` from its own stream
/// ([`StepStreams`], keyed by its position in the step's global batch), so that a step draws
/// the same in one process as over the ranks of a data-parallel job ([`crate::parallel`]);
/// evaluation draws every sample from one stream, in batch order.
pub enum Draws<'a> {
    /// Every sample from this stream, in order.
    Shared(&'a mut Rng),
    /// Sample `i` from stream `i`.
    Each(&'a mut [Rng]),
}

impl Draws<'_> {
    /// The stream of batch position `i` (`None` past the streams of [`Draws::Each`]).
    pub fn at(&mut self, i: usize) -> Option<&mut Rng> {
        match self {
            Draws::Shared(r) => Some(&mut **r),
            Draws::Each(v) => v.get_mut(i),
        }
    }
}

/// The noise streams of one training step: one per sample, keyed by the sample's position in
/// the step's global batch ([`sample_rngs`]); [`StepStreams::draws`] hands them out.
pub struct StepStreams {
    each: Vec<Rng>,
}

impl StepStreams {
    /// The streams of step `step` for samples at global batch positions `keys`.
    pub fn new(seed: u64, step: u64, keys: &[u64]) -> Result<Self, TrainError> {
        Ok(StepStreams { each: sample_rngs(seed, step, keys)? })
    }

    /// Where the step's samples draw from.
    pub fn draws(&mut self) -> Draws<'_> {
        Draws::Each(&mut self.each)
    }
}

/// A training σ from the shifted distribution (see the module docs).
pub fn draw_sigma(rng: &mut Rng, shift: f64) -> f32 {
    let u = rng.uniform();
    (shift * u / (1.0 + (shift - 1.0) * u)) as f32
}
