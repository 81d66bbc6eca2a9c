//! Video tokenizers: pixels `[T, 3, H, W]` ⇄ latents `[C, T', h, w]` (the core
//! [`Tokenizer`](zima_core::model::Tokenizer) trait).
//!
//! Legend: `T` pixel frames, `T' = 1 + (T − 1)/st` latent frames, `H×W` canvas pixels
//! (`H = 3·Hrow`, three views stacked vertically), `h = H/sh`, `w = W/sw` latent grid,
//! `st, sh, sw` strides, `C` latent channels, `P = 3·st·sh·sw` values of one space-time patch,
//! `N = h·w` latent cells of one frame, `B` batch.
//!
//! * [`PatchTokenizer`] — parameter-free space-to-depth, `C = P`, with an exact inverse. The
//!   reference tokenizer of tests and a baseline for the learned one.
//! * [`CausalVae`] — a small learned causal video autoencoder (patch MLP + causal temporal
//!   mixing) on the engine's autodiff [`Graph`](crate::engine::Graph), trainable by zima-train.
//!
//! # Shared decisions
//! * **Causal temporal layout** (as Wan2.2's VAE): latent frame 0 encodes pixel frame 0 alone;
//!   latent frame `i ≥ 1` encodes pixel frames `1 + (i−1)·st ..= i·st`. The first frame fills
//!   all `st` temporal slots of its patch (**repeated**), so every latent frame has the same
//!   layout. Decoding frame 0 takes the **mean** of its `st` slots (the least-squares inverse
//!   of repetition; computed in f64 it is exact on repeated slots).
//! * **Patch value order**: `p = ((dt·3 + ch)·sh + dy)·sw + dx` (temporal slot outermost, then
//!   colour channel, then row, then column inside the patch).
//! * Frame counts must be `1 + st·n` and sizes multiples of the strides; anything else is a
//!   [`ModelError::Shape`] naming the input (frames are never silently dropped or padded).
//!   Non-finite pixels or latents are [`ModelError::NonFinite`].
//! * Neither tokenizer mixes information across latent cells spatially, so a latent cell only
//!   depends on its own `sh×sw` pixel patch: with view rows that are multiples of `sh`, a padded
//!   view cannot leak into another view's latents, and
//!   [`Tokenizer::encode_views`](zima_core::model::Tokenizer::encode_views) zeroes its own.

pub mod patch;
pub mod vae;

pub use patch::PatchTokenizer;
pub use vae::{CausalVae, VaeConfig};

use zima_core::model::ModelError;
use zima_core::Array;

use crate::engine::{EngineError, Tensor};

/// Maps an engine error to the model-side error of component `model`: shape errors stay
/// [`ModelError::Shape`], non-finite values [`ModelError::NonFinite`], checkpoint key/shape/
/// metadata problems become [`ModelError::Invalid`] (message naming the key and file), the rest
/// [`ModelError::Backend`].
pub(crate) fn model_err(model: &str, e: EngineError) -> ModelError {
    match e {
        EngineError::Shape { op, tensor, expected, got } => {
            ModelError::Shape { model: model.to_string(), input: format!("{op}: {tensor}"), got, expected }
        }
        EngineError::NonFinite { tensor, context } => {
            ModelError::NonFinite { model: model.to_string(), tensor: format!("{tensor} ({context})") }
        }
        e @ (EngineError::MissingTensor { .. }
        | EngineError::UnexpectedTensor { .. }
        | EngineError::TensorShape { .. }
        | EngineError::UnsupportedDType { .. }
        | EngineError::Metadata { .. }) => ModelError::Invalid { model: model.to_string(), message: e.to_string() },
        e => ModelError::Backend { model: model.to_string(), message: e.to_string() },
    }
}

/// A [`ModelError::Shape`] for input `input` of `model`.
pub(crate) fn shape_error(model: &str, input: &str, got: &[usize], expected: impl Into<String>) -> ModelError {
    ModelError::Shape {
        model: model.to_string(),
        input: input.to_string(),
        got: got.to_vec(),
        expected: expected.into(),
    }
}

/// Host array → engine tensor (same shape, same row-major data).
pub(crate) fn array_to_tensor(model: &str, a: &Array) -> Result<Tensor, ModelError> {
    Tensor::from_vec(a.data().to_vec(), a.shape()).map_err(|e| model_err(model, e))
}

/// Engine tensor → host array.
pub(crate) fn tensor_to_array(model: &str, t: &Tensor) -> Result<Array, ModelError> {
    Array::new(t.shape().to_vec(), t.to_vec())
        .map_err(|e| ModelError::Backend { model: model.to_string(), message: e.to_string() })
}

/// Errors with [`ModelError::NonFinite`] naming `tensor` if `a` holds NaN/Inf.
pub(crate) fn check_finite(model: &str, tensor: &str, a: &Array) -> Result<(), ModelError> {
    if a.all_finite() {
        Ok(())
    } else {
        Err(ModelError::NonFinite { model: model.to_string(), tensor: tensor.to_string() })
    }
}

/// Validates a pixel video `[T, 3, H, W]` against strides `(st, sh, sw)`; returns `(T, H, W)`.
///
/// Requires `T = 1 + st·n` (`n ≥ 0`), `H % sh == 0`, `W % sw == 0`, `H, W > 0`, finite values.
pub(crate) fn check_video(
    model: &str,
    shape: &[usize],
    (st, sh, sw): (usize, usize, usize),
) -> Result<(usize, usize, usize), ModelError> {
    let want = || format!("[T, 3, H, W] with T = 1 + {st}·n, H a multiple of {sh}, W a multiple of {sw}");
    if shape.len() != 4 || shape[1] != 3 {
        return Err(shape_error(model, "video", shape, want()));
    }
    let (t, h, w) = (shape[0], shape[2], shape[3]);
    if t == 0 || (t - 1) % st != 0 {
        return Err(shape_error(
            model,
            "video",
            shape,
            format!("{} (frame count {t} does not fit the causal stride {st})", want()),
        ));
    }
    if h == 0 || w == 0 || h % sh != 0 || w % sw != 0 {
        return Err(shape_error(model, "video", shape, format!("{} (size {h}×{w} does not fit the strides)", want())));
    }
    Ok((t, h, w))
}

/// Validates latents `[C, T', h, w]` with `C == channels`; returns `(T', h, w)`.
pub(crate) fn check_latents(
    model: &str,
    shape: &[usize],
    channels: usize,
) -> Result<(usize, usize, usize), ModelError> {
    if shape.len() != 4 || shape[0] != channels || shape[1..].contains(&0) {
        return Err(shape_error(model, "latents", shape, format!("[{channels}, T', h, w] with T', h, w > 0")));
    }
    Ok((shape[1], shape[2], shape[3]))
}
