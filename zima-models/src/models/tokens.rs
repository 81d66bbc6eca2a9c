//! Token packing shared by the Slow and Fast DiTs: latent patches ⇄ tokens, state/action
//! tokens, RoPE positions of a [`SequenceLayout`].
//!
//! Legend: `Cz` latent channels, `F` latent frames, `Hc` canvas latent height (all views),
//! `W` latent width, `ph`×`pw` the DiT patch, `P = ph·pw`, `A = 100` unified width.
//!
//! * A video token is the patch `(c, dh, dw)` flattened channel-major — the order of a
//!   `Conv3d` weight `[D, Cz, 1, ph, pw]` flattened, so `patch_embedding.weight` reshaped to
//!   `[D, Cz·P]` is the linear of a stride = kernel convolution. Tokens are ordered
//!   `(frame, row, col)` over the whole canvas (rows of all views), as Wan flattens its grid.
//! * A state token is `values·mask ‖ mask` (`2A`); an action token is `noised values·mask ‖ mask`.
//! * Positions `(t, h, w)` for the 3-axis RoPE: video tokens use `(frame, row, col)`. Vector
//!   tokens sit at `h = w = −1` (off the image grid) and in time after their anchor: the state of
//!   a transition at the last observed frame `f₀`, its `n` actions spread over the `span` latent
//!   frames they drive, step `k` at `f₀ + (k + 1)·span / n` (**decision**: the paper does not give
//!   positions for non-video tokens). The Fast branch uses the same rule with `f₀` = its
//!   observation frame (0) and `span = K·frames_per_block`; the Slow guidance it reads is shifted
//!   so that the Slow rollout's last observed frame is at time 0 too (see [`super::slow`]), so a
//!   Fast action and the Slow action of the same step share a time position.

use zima_core::slots::Mask;

use crate::engine::error::{invalid, shape_err};
use crate::engine::{Result, Tensor};
use crate::sequence::{SegmentKind, SequenceLayout, Stream};

/// Unified slot width `A`.
pub const A: usize = zima_core::slots::SLOT_DIM;

/// Geometry of latents and patches.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PatchGeometry {
    /// Latent channels `Cz`.
    pub channels: usize,
    /// Canvas latent height `Hc`.
    pub height: usize,
    /// Latent width `W`.
    pub width: usize,
    /// Patch `[ph, pw]`.
    pub patch: [usize; 2],
}

impl PatchGeometry {
    /// Values per token `Cz·ph·pw`.
    pub fn token_dim(&self) -> usize {
        self.channels * self.patch[0] * self.patch[1]
    }

    /// Tokens per latent frame.
    pub fn tokens_per_frame(&self) -> usize {
        (self.height / self.patch[0]) * (self.width / self.patch[1])
    }

    /// Patchify frames `frames` of latents `[Cz, F, Hc, W]` (row-major `data`) into
    /// `[n_frames·tokens_per_frame, Cz·P]` tokens, appended to `out`.
    pub fn patchify(
        &self,
        data: &[f32],
        total_frames: usize,
        frames: std::ops::Range<usize>,
        out: &mut Vec<f32>,
    ) -> Result<()> {
        let (c, h, w) = (self.channels, self.height, self.width);
        let [ph, pw] = self.patch;
        if data.len() != c * total_frames * h * w || frames.end > total_frames {
            return Err(shape_err(
                "patchify",
                "latents",
                format!("[{c}, {total_frames}, {h}, {w}] holding frames {frames:?}"),
                &[data.len()],
            ));
        }
        for f in frames {
            for r in 0..h / ph {
                for q in 0..w / pw {
                    for ch in 0..c {
                        for dy in 0..ph {
                            let base = ((ch * total_frames + f) * h + r * ph + dy) * w + q * pw;
                            out.extend_from_slice(&data[base..base + pw]);
                        }
                    }
                }
            }
        }
        Ok(())
    }

    /// Inverse of [`PatchGeometry::patchify`]: tokens `[n·tokens_per_frame, Cz·P]` → latents
    /// `[Cz, n, Hc, W]`.
    pub fn unpatchify(&self, tokens: &[f32], n_frames: usize) -> Result<Vec<f32>> {
        let (c, h, w) = (self.channels, self.height, self.width);
        let [ph, pw] = self.patch;
        if tokens.len() != n_frames * self.tokens_per_frame() * self.token_dim() {
            return Err(shape_err(
                "unpatchify",
                "tokens",
                format!("[{}, {}]", n_frames * self.tokens_per_frame(), self.token_dim()),
                &[tokens.len()],
            ));
        }
        let mut out = vec![0.0; c * n_frames * h * w];
        let mut i = 0;
        for f in 0..n_frames {
            for r in 0..h / ph {
                for q in 0..w / pw {
                    for ch in 0..c {
                        for dy in 0..ph {
                            let base = ((ch * n_frames + f) * h + r * ph + dy) * w + q * pw;
                            out[base..base + pw].copy_from_slice(&tokens[i..i + pw]);
                            i += pw;
                        }
                    }
                }
            }
        }
        Ok(out)
    }
}

/// `values·mask ‖ mask` of one unified vector (`2A` values).
pub fn vector_token(values: &[f32], mask: Mask, out: &mut Vec<f32>) {
    for (i, v) in values.iter().enumerate().take(A) {
        out.push(if mask.get(i) { *v } else { 0.0 });
    }
    for i in 0..A {
        out.push(if mask.get(i) { 1.0 } else { 0.0 });
    }
}

/// RoPE positions `[T]` of every token of `layout` (see the module docs). `action_span` is
/// the latent-frame span of an action segment in the Fast layout (Slow segments use their
/// target block).
pub fn positions(layout: &SequenceLayout, action_span: f32) -> Result<Vec<[f32; 3]>> {
    // anchor frame per block: the frame before the block's target (Slow) or the last context
    // frame (Fast), and the span of that block's target
    let mut anchor: std::collections::BTreeMap<u32, (f32, f32)> = Default::default();
    let mut last_context = 0.0f32;
    for s in layout.segments() {
        if let SegmentKind::Video { first_frame, frames } = s.kind {
            match s.stream {
                Stream::Target => {
                    anchor.insert(s.block, (first_frame as f32 - 1.0, frames as f32));
                }
                Stream::Context => {
                    last_context = last_context.max((first_frame + frames) as f32 - 1.0);
                }
                _ => {}
            }
        }
    }
    let mut out = Vec::with_capacity(layout.len());
    for t in 0..layout.len() {
        let info = layout.token(t).map_err(|e| invalid("positions", e.to_string()))?;
        if let (Some(f), Some(r), Some(c)) = (info.frame, info.row, info.col) {
            out.push([f as f32, r as f32, c as f32]);
            continue;
        }
        let (f0, span) = anchor.get(&info.block).copied().unwrap_or((last_context, action_span));
        let p = match info.stream {
            Stream::Action => {
                let seg = layout.segments().iter().find(|s| s.stream == Stream::Action && s.block == info.block);
                let n = match seg.map(|s| s.kind) {
                    Some(SegmentKind::Vector { len, .. }) => len.max(1) as f32,
                    _ => 1.0,
                };
                f0 + (info.index as f32 + 1.0) * span / n
            }
            _ => f0,
        };
        out.push([p, -1.0, -1.0]);
    }
    Ok(out)
}

/// Indices `[start, len)` runs of the tokens of `layout` whose stream satisfies `pick`, in
/// sequence order (adjacent segments merged).
pub fn runs(layout: &SequenceLayout, pick: impl Fn(Stream) -> bool) -> Vec<(usize, usize)> {
    let mut out: Vec<(usize, usize)> = Vec::new();
    for (i, s) in layout.segments().iter().enumerate() {
        if !pick(s.stream) {
            continue;
        }
        let (a, b) = (layout.offsets()[i], layout.offsets()[i + 1]);
        match out.last_mut() {
            Some((s0, l)) if *s0 + *l == a => *l += b - a,
            _ => out.push((a, b - a)),
        }
    }
    out
}

/// A `[1, n, d]` tensor from flat values, checked.
pub fn batch1(values: Vec<f32>, n: usize, d: usize, what: &str) -> Result<Tensor> {
    batch(values, 1, n, d, what)
}

/// A `[b, n, d]` tensor from flat values (`b` row-major `[n, d]` blocks), checked.
pub fn batch(values: Vec<f32>, b: usize, n: usize, d: usize, what: &str) -> Result<Tensor> {
    if values.len() != b * n * d {
        return Err(shape_err("tokens", what, format!("[{b}, {n}, {d}]"), &[values.len()]));
    }
    Tensor::from_vec(values, &[b, n, d])
}

/// `[B, …]` from `B` tensors `[1, …]` of one shape (the one tensor itself when `B = 1`).
pub fn stack(parts: &[&Tensor]) -> Result<Tensor> {
    match parts {
        [one] => Ok((*one).clone()),
        _ => Tensor::concat(parts, 0),
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::sequence::{SlowSpec, VideoGrid};

    #[test]
    fn patchify_round_trips() {
        let g = PatchGeometry { channels: 3, height: 4, width: 6, patch: [2, 2] };
        let frames = 3;
        let data: Vec<f32> = (0..3 * frames * 4 * 6).map(|i| i as f32).collect();
        let mut toks = Vec::new();
        g.patchify(&data, frames, 0..frames, &mut toks).unwrap();
        assert_eq!(toks.len(), frames * g.tokens_per_frame() * g.token_dim());
        // token 0 = channel 0 rows 0..2 cols 0..2, then channel 1 …
        assert_eq!(&toks[..4], &[0.0, 1.0, 6.0, 7.0]);
        assert_eq!(toks[4], (4 * 6 * frames) as f32);
        assert_eq!(g.unpatchify(&toks, frames).unwrap(), data);
        let mut one = Vec::new();
        g.patchify(&data, frames, 1..2, &mut one).unwrap();
        assert_eq!(one[..], toks[g.tokens_per_frame() * g.token_dim()..2 * g.tokens_per_frame() * g.token_dim()]);
    }

    #[test]
    fn positions_follow_the_rule() {
        let spec = SlowSpec::new(VideoGrid { views: 1, view_rows: 1, cols: 2 }, 2, Some(2));
        let layout = SequenceLayout::slow(&spec).unwrap();
        let p = positions(&layout, 4.0).unwrap();
        // c_0 (frame 0: 2 tokens), c_1 (frames 1-2: 4 tokens), z_0 (frames 1-2), s_0, a_0 (2)…
        assert_eq!(p[0], [0.0, 0.0, 0.0]);
        assert_eq!(p[1], [0.0, 0.0, 1.0]);
        let s0 = 6 + 4;
        assert_eq!(p[s0], [0.0, -1.0, -1.0]);
        assert_eq!(p[s0 + 1], [1.0, -1.0, -1.0]);
        assert_eq!(p[s0 + 2], [2.0, -1.0, -1.0]);
        let s1 = s0 + 3 + 4;
        assert_eq!(p[s1], [2.0, -1.0, -1.0]);
        assert_eq!(p[s1 + 2], [4.0, -1.0, -1.0]);
        let runs = runs(&layout, |s| s.is_video());
        assert_eq!(runs, vec![(0, 10), (13, 4)]);
    }
}
