//! The model family (docs/design.md §3–4): the Slow world-model DiT, the Fast action DiT, a guidance-free
//! flow head, and their plugin wrappers.
//!
//! * [`tokens`] — latent patches ⇄ tokens, state/action tokens, RoPE positions.
//! * [`tower`] — the DiT tower both branches share (embeddings, Wan blocks, action head).
//! * [`slow`] — [`SlowDit`] (trainable) and [`SlowWorldModel`] (the `WorldModel` plugin).
//! * [`fast`] — [`FastDit`] and [`FastActionHead`] (the `ActionHead` plugin reading the Slow
//!   cache); [`interp`] is the channel interpolation that initialises Fast from Slow.
//! * [`keypoints`] — the Fast head's optional spatial-softmax keypoint encoder; [`conv_stem`]
//!   its optional CNN over the latest observation; [`conv`] the gathered convolutions both use.

pub mod cache;
pub mod checkpoint;
pub(crate) mod conv;
pub mod conv_stem;
pub mod fast;
pub mod flow_head;
pub mod interp;
pub mod keypoints;
pub mod slow;
pub mod tokens;
pub mod tower;

pub use fast::{FastActionHead, FastDit, FastGuidance, FastInputs};
pub use flow_head::{FlowActionHead, FlowHead, FlowHeadConfig, FlowInputs};
pub use slow::{SlowDit, SlowInputs, SlowPass, SlowWorldModel};

use zima_core::array::Array;
use zima_core::model::ModelError;

use crate::engine::{EngineError, Tensor};

/// An engine error as a model error of `model`.
pub(crate) fn backend_err(model: &str, e: EngineError) -> ModelError {
    ModelError::Backend { model: model.into(), message: e.to_string() }
}

/// A `[L, E]` text embedding as a `[1, L', E]` tensor, checked; zero-padded or truncated to
/// `text_len` tokens when it is non-zero ([`crate::config::Config::text_len`]).
pub(crate) fn check_text(model: &str, text: &Array, width: usize, text_len: usize) -> Result<Tensor, ModelError> {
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
        return Err(ModelError::NonFinite { model: model.into(), tensor: "text".into() });
    }
    let data = pad_text(text.data(), s[0], width, text_len);
    let l = data.len() / width;
    Tensor::from_vec(data, &[1, l, width]).map_err(|e| backend_err(model, e))
}

/// `[L, E]` values zero-padded / truncated to `text_len` rows (unchanged when 0).
pub fn pad_text(values: &[f32], rows: usize, width: usize, text_len: usize) -> Vec<f32> {
    if text_len == 0 {
        return values[..rows * width].to_vec();
    }
    let keep = rows.min(text_len);
    let mut out = values[..keep * width].to_vec();
    out.resize(text_len * width, 0.0);
    out
}

/// Each request prepared (checked, tokenised) and its group key for [`answer_in_groups`]: the
/// prepared requests (`None` where preparing failed) and the keys (that failure as the key).
pub(crate) fn prepare_keyed<Q, R, K>(
    reqs: &[Q],
    mut prepare: impl FnMut(&Q) -> Result<R, ModelError>,
    key: impl Fn(&R, &Q) -> K,
) -> (Vec<Option<R>>, Vec<Result<K, ModelError>>) {
    let mut prepared = Vec::with_capacity(reqs.len());
    let mut keys = Vec::with_capacity(reqs.len());
    for q in reqs {
        match prepare(q) {
            Ok(r) => {
                keys.push(Ok(key(&r, q)));
                prepared.push(Some(r));
            }
            Err(e) => {
                keys.push(Err(e));
                prepared.push(None);
            }
        }
    }
    (prepared, keys)
}

/// Answers requests of a batch in groups that can share a pass: `keys[i]` is request `i`'s
/// group key (`Err`: the request is refused with that error). Each group (in order of first
/// arrival) of several requests goes to `batch(members)`, which returns one result per member
/// or fails as a whole; a single request, and every member of a group whose batch failed, goes
/// to `one(i)` (so each request gets its own answer or error). Returns one result per request.
pub(crate) fn answer_in_groups<K: PartialEq, T>(
    keys: Vec<Result<K, ModelError>>,
    mut batch: impl FnMut(&[usize]) -> Result<Vec<T>, ModelError>,
    mut one: impl FnMut(usize) -> Result<T, ModelError>,
) -> Vec<Result<T, ModelError>> {
    let mut out: Vec<Option<Result<T, ModelError>>> = keys.iter().map(|_| None).collect();
    let mut groups: Vec<(K, Vec<usize>)> = Vec::new();
    for (i, key) in keys.into_iter().enumerate() {
        match key {
            Err(e) => out[i] = Some(Err(e)),
            Ok(k) => match groups.iter_mut().find(|(g, _)| *g == k) {
                Some((_, members)) => members.push(i),
                None => groups.push((k, vec![i])),
            },
        }
    }
    for (_, members) in groups {
        match (members.len() > 1).then(|| batch(&members)) {
            Some(Ok(results)) if results.len() == members.len() => {
                for (&i, r) in members.iter().zip(results) {
                    out[i] = Some(Ok(r));
                }
            }
            _ => {
                for &i in &members {
                    out[i] = Some(one(i));
                }
            }
        }
    }
    out.into_iter()
        .map(|r| {
            r.unwrap_or_else(|| {
                Err(ModelError::Invalid { model: String::new(), message: "request not answered".into() })
            })
        })
        .collect()
}
