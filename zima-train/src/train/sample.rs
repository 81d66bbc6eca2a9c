//! Training samples as the trainers consume them: tokenised latents, unified normalised
//! states and actions, an instruction embedding. Built from clips by the data pipeline.
//!
//! Shapes: latents `[Cz, T', Hc, W]` (a clip: `T' = 1 + K·fpb`; one observation: `T' = 1`),
//! text `[L, E]`.

use zima_core::array::Array;
use zima_core::observation::ViewMask;
use zima_core::vectors::{ActionChunk, StateVec};

/// One Slow training clip.
#[derive(Debug, Clone)]
pub struct SlowSample {
    /// Clean latents of the whole clip `[Cz, 1 + K·fpb, Hc, W]`.
    pub latents: Array,
    /// Which canvas rows are real.
    pub view_mask: ViewMask,
    /// `[K]` the state at the start of each transition (unified, normalised); None for video-only.
    pub states: Option<Vec<StateVec>>,
    /// `[K]` the `H/K` actions of each transition (unified, normalised, relative to the
    /// transition's state); None for video-only.
    pub actions: Option<Vec<ActionChunk>>,
    /// Instruction embedding `[L, E]`.
    pub text: Array,
}

/// One Fast training sample (the RTC offset already applied).
#[derive(Debug, Clone)]
pub struct FastSample {
    /// The observation the Slow rollout starts from `[Cz, 1, Hc, W]`.
    pub slow_context: Array,
    /// The state at that observation (unified, normalised).
    pub slow_state: StateVec,
    /// The (newer) observation at the offset δ `[Cz, 1, Hc, W]`.
    pub obs: Array,
    /// Which canvas rows are real.
    pub view_mask: ViewMask,
    /// The state at δ (unified, normalised).
    pub state: StateVec,
    /// `H` steps from δ, relative to `state`; `step_mask[k]` false for the δ padding steps.
    pub actions: ActionChunk,
    /// Instruction embedding `[L, E]`.
    pub text: Array,
}
