//! Training samples as the trainers consume them: tokenised latents, unified normalised
//! states and actions, an instruction embedding. Built from clips by the data pipeline.
//!
//! Shapes: latents `[Cz, T', Hc, W]` (a clip: `T' = 1 + K·fpb`; one observation: `T' = 1`),
//! text `[L, E]`.

use zima_core::array::Array;
use zima_core::observation::ViewMask;
use zima_core::vectors::{ActionChunk, StateVec};

use super::TrainError;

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
    /// Identity of the Slow context when it comes from a recording (a hash of file, episode
    /// and first frame): samples with one key share one Slow rollout under
    /// [`super::FastTrainConfig::guidance_reuse`]. `None`: never shared.
    pub context_key: Option<u64>,
}

/// Latent frame `t` of `[C, T, h, w]` latents as `[C, 1, h, w]`.
pub fn latent_frame(latents: &Array, t: usize) -> Result<Array, TrainError> {
    let s = latents.shape();
    if s.len() != 4 || t >= s[1] {
        return Err(TrainError::Sample { index: 0, message: format!("latents {s:?} have no frame {t}") });
    }
    let (c, frames, per) = (s[0], s[1], s[2] * s[3]);
    let mut v = Vec::with_capacity(c * per);
    for ch in 0..c {
        let off = (ch * frames + t) * per;
        v.extend_from_slice(&latents.data()[off..off + per]);
    }
    Array::new(vec![c, 1, s[2], s[3]], v).map_err(|e| TrainError::Sample { index: 0, message: e.to_string() })
}
