//! `PatchTokenizer`: parameter-free space-to-depth with a causal temporal layout and an exact
//! inverse.
//!
//! Legend: `T` pixel frames, `T' = 1 + (T − 1)/st` latent frames, `H×W` pixels, `h = H/sh`,
//! `w = W/sw`, `C = 3·st·sh·sw` latent channels.
//!
//! ```text
//! z[c, i, y, x] = video[f, ch, y·sh + dy, x·sw + dx]
//!     c = ((dt·3 + ch)·sh + dy)·sw + dx
//!     f = 0                      for i = 0  (frame 0 repeated in all st slots)
//!     f = 1 + (i − 1)·st + dt    for i ≥ 1
//! ```
//! Decoding inverts this; frame 0 is the mean of its `st` slots, summed in f64, so
//! `decode(encode(x)) == x` bit for bit (an f64 sum of `st` copies of an f32 is exact, and so is
//! its division by `st`). See the [module docs](super) for the shared decisions.
//!
//! # Example
//! ```
//! use zima_core::{model::Tokenizer, Array};
//! use zima_models::tokenizers::PatchTokenizer;
//! let tok = PatchTokenizer::new([2, 2, 2]).unwrap();
//! let video = Array::new(vec![3, 3, 6, 4], (0..216).map(|v| v as f32).collect()).unwrap();
//! let z = tok.encode(&video).unwrap();
//! assert_eq!(z.shape(), &[24, 2, 3, 2]);
//! assert_eq!(tok.decode(&z).unwrap(), video);
//! ```

use zima_core::model::{ModelError, Tokenizer};
use zima_core::Array;

use super::{check_finite, check_latents, check_video};

/// Space-to-depth tokenizer with strides `(st, sh, sw)` and `C = 3·st·sh·sw` channels.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PatchTokenizer {
    stride: [usize; 3],
    name: String,
}

impl PatchTokenizer {
    /// A tokenizer with strides `[st, sh, sw]` (all ≥ 1, else [`ModelError::Invalid`]).
    pub fn new(stride: [usize; 3]) -> Result<Self, ModelError> {
        if stride.contains(&0) {
            return Err(ModelError::Invalid {
                model: "patch".into(),
                message: format!("strides must be positive, got {stride:?}"),
            });
        }
        Ok(Self { stride, name: format!("patch{}x{}x{}", stride[0], stride[1], stride[2]) })
    }

    /// The latent shape `[C, T', h, w]` of a video of shape `[T, 3, H, W]` (errors as
    /// [`Tokenizer::encode`]).
    pub fn latent_shape(&self, video_shape: &[usize]) -> Result<[usize; 4], ModelError> {
        let [st, sh, sw] = self.stride;
        let (t, h, w) = check_video(&self.name, video_shape, (st, sh, sw))?;
        Ok([self.channels(), 1 + (t - 1) / st, h / sh, w / sw])
    }

    fn channels(&self) -> usize {
        let [st, sh, sw] = self.stride;
        3 * st * sh * sw
    }
}

impl Tokenizer for PatchTokenizer {
    fn name(&self) -> &str {
        &self.name
    }

    fn strides(&self) -> (usize, usize, usize) {
        (self.stride[0], self.stride[1], self.stride[2])
    }

    fn latent_channels(&self) -> usize {
        self.channels()
    }

    /// # Shapes
    /// `video: [T, 3, H, W]` (`T = 1 + st·n`, `H % sh == 0`, `W % sw == 0`) → `[C, T', h, w]`.
    fn encode(&self, video: &Array) -> Result<Array, ModelError> {
        let [c, tl, hl, wl] = self.latent_shape(video.shape())?;
        check_finite(&self.name, "video", video)?;
        let [st, sh, sw] = self.stride;
        let (hh, ww) = (hl * sh, wl * sw);
        let src = video.data();
        let mut out = vec![0.0f32; c * tl * hl * wl];
        for dt in 0..st {
            for ch in 0..3 {
                for dy in 0..sh {
                    for dx in 0..sw {
                        let ci = ((dt * 3 + ch) * sh + dy) * sw + dx;
                        for i in 0..tl {
                            let f = if i == 0 { 0 } else { 1 + (i - 1) * st + dt };
                            let plane = &src[(f * 3 + ch) * hh * ww..(f * 3 + ch + 1) * hh * ww];
                            let dst = &mut out[(ci * tl + i) * hl * wl..(ci * tl + i + 1) * hl * wl];
                            for y in 0..hl {
                                let row = &plane[(y * sh + dy) * ww..(y * sh + dy + 1) * ww];
                                for x in 0..wl {
                                    dst[y * wl + x] = row[x * sw + dx];
                                }
                            }
                        }
                    }
                }
            }
        }
        Array::new(vec![c, tl, hl, wl], out)
            .map_err(|e| ModelError::Backend { model: self.name.clone(), message: e.to_string() })
    }

    /// # Shapes
    /// `latents: [C, T', h, w]` → `[1 + (T' − 1)·st, 3, h·sh, w·sw]`.
    fn decode(&self, latents: &Array) -> Result<Array, ModelError> {
        let (tl, hl, wl) = check_latents(&self.name, latents.shape(), self.channels())?;
        check_finite(&self.name, "latents", latents)?;
        let [st, sh, sw] = self.stride;
        let (t, hh, ww) = (1 + (tl - 1) * st, hl * sh, wl * sw);
        let src = latents.data();
        let mut out = vec![0.0f32; t * 3 * hh * ww];
        let lat = |ci: usize, i: usize, y: usize, x: usize| src[((ci * tl + i) * hl + y) * wl + x];
        for ch in 0..3 {
            for dy in 0..sh {
                for dx in 0..sw {
                    for y in 0..hl {
                        for x in 0..wl {
                            let (py, px) = (y * sh + dy, x * sw + dx);
                            // frame 0: mean of its st repeated slots (exact in f64; the
                            // sum starts from slot 0 so that −0.0 keeps its sign)
                            let mut acc = lat((ch * sh + dy) * sw + dx, 0, y, x) as f64;
                            for dt in 1..st {
                                acc += lat(((dt * 3 + ch) * sh + dy) * sw + dx, 0, y, x) as f64;
                            }
                            out[(ch * hh + py) * ww + px] = (acc / st as f64) as f32;
                            for f in 1..t {
                                let (i, dt) = (1 + (f - 1) / st, (f - 1) % st);
                                let ci = ((dt * 3 + ch) * sh + dy) * sw + dx;
                                out[((f * 3 + ch) * hh + py) * ww + px] = lat(ci, i, y, x);
                            }
                        }
                    }
                }
            }
        }
        Array::new(vec![t, 3, hh, ww], out)
            .map_err(|e| ModelError::Backend { model: self.name.clone(), message: e.to_string() })
    }
}
