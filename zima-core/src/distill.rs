//! The `Distiller` trait: turns a many-step teacher into a few-step student (docs/design.md §6, DMD).
//!
//! A distiller owns its student, frozen real-score (teacher copy) and online fake-score networks;
//! the training crate feeds it batches. One [`Distiller::update`] is one generator update
//! together with the fake-score updates the schedule asks for before it.

use crate::array::Array;
use crate::model::ModelError;
use crate::observation::ViewMask;
use crate::vectors::{ActionChunk, StateVec};
use serde::{Deserialize, Serialize};

/// Which branch a distiller works on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Branch {
    /// The Slow world model (video + action DMD terms).
    Slow,
    /// The Fast action head (action DMD term, per-step Slow guidance).
    Fast,
}

/// Step counts and update ratio of a distillation run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct DistillSchedule {
    /// Evaluations of the teacher (8 in the paper).
    pub teacher_steps: usize,
    /// Evaluations of the student (2 in the paper).
    pub student_steps: usize,
    /// Fake-score updates per generator update (5 in the paper).
    pub fake_updates_per_generator: usize,
}

impl Default for DistillSchedule {
    fn default() -> DistillSchedule {
        DistillSchedule { teacher_steps: 8, student_steps: 2, fake_updates_per_generator: 5 }
    }
}

/// One training sample in the unified vocabulary.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainSample {
    /// Embodiment name (selects the normaliser and encoders).
    pub embodiment: String,
    /// Video latents `[C, T', h, w]` of the clip.
    pub latents: Array,
    /// Which canvas rows are real.
    pub view_mask: ViewMask,
    /// Normalised state at the start of each of the K chunks (empty for video-only clips).
    pub states: Vec<StateVec>,
    /// Normalised chunk-relative actions of each chunk (empty for video-only clips).
    pub actions: Vec<ActionChunk>,
    /// Text embedding `[L, E]`.
    pub text: Array,
}

/// A batch of samples.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TrainBatch {
    /// The samples.
    pub samples: Vec<TrainSample>,
}

/// Losses of one distillation update.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DistillReport {
    /// Generator updates done so far.
    pub step: u64,
    /// Generator loss (anchor + DMD terms).
    pub generator_loss: f32,
    /// Mean fake-score loss of this update's fake-score steps.
    pub fake_score_loss: f32,
}

/// A step-distillation method.
pub trait Distiller: Send {
    /// Component name.
    fn name(&self) -> &str;
    /// The branch it distils.
    fn branch(&self) -> Branch;
    /// Step counts and update ratio.
    fn schedule(&self) -> DistillSchedule;
    /// One generator update (with its fake-score updates) on `batch`.
    fn update(&mut self, batch: &TrainBatch) -> Result<DistillReport, ModelError>;
}
