//! The model family (SPEC §3–4): the Slow world-model DiT, the Fast action DiT, a guidance-free
//! flow head, and their plugin wrappers.
//!
//! * [`tokens`] — latent patches ⇄ tokens, state/action tokens, RoPE positions.
//! * [`tower`] — the DiT tower both branches share (embeddings, Wan blocks, action head).
//! * [`slow`] — [`SlowDit`] (trainable) and [`SlowWorldModel`] (the `WorldModel` plugin).
//! * [`fast`] — [`FastDit`] and [`FastActionHead`] (the `ActionHead` plugin reading the Slow
//!   cache); [`interp`] is the channel interpolation that initialises Fast from Slow.

pub mod cache;
pub mod checkpoint;
pub mod fast;
pub mod flow_head;
pub mod interp;
pub mod slow;
pub mod tokens;
pub mod tower;

pub use fast::{FastActionHead, FastDit, FastGuidance, FastInputs};
pub use flow_head::{FlowHead, FlowHeadConfig, FlowActionHead, FlowInputs};
pub use slow::{SlowDit, SlowInputs, SlowPass, SlowWorldModel};

use zima_core::array::Array;
use zima_core::model::ModelError;

use crate::engine::{EngineError, Tensor};

/// An engine error as a model error of `model`.
pub(crate) fn backend_err(model: &str, e: EngineError) -> ModelError {
    ModelError::Backend {
        model: model.into(),
        message: e.to_string(),
    }
}

/// A `[L, E]` text embedding as a `[1, L, E]` tensor, checked.
pub(crate) fn check_text(model: &str, text: &Array, width: usize) -> Result<Tensor, ModelError> {
    let s = text.shape();
    if s.len() != 2 || s[1] != width || s[0] == 0 {
        return Err(ModelError::Shape {
            model: model.into(),
            input: "text".into(),
            got: s.to_vec(),
            expected: format!("[L ≥ 1, {width}]"),
        });
    }
    if !text.all_finite() {
        return Err(ModelError::NonFinite {
            model: model.into(),
            tensor: "text".into(),
        });
    }
    Tensor::from_vec(text.data().to_vec(), &[1, s[0], s[1]]).map_err(|e| backend_err(model, e))
}
