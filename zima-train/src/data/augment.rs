//! Clip augmentation (docs/design.md §2 pre-processing): random crop, resize into the canvas row and
//! photometric jitter, all drawn from a [`SampleRng`] so a clip's augmentation is a pure
//! function of (sampler seed, clip index).
//!
//! - **Crop.** One [`CropBox`] per camera and clip, shared by every frame of that camera so the
//!   motion inside the clip stays consistent. Its side is a fraction `s ~ U(crop_scale)` of the
//!   image side (both sides scale by the same `s`, so the crop keeps the source aspect ratio;
//!   `crop_scale = (0.85, 1.0)` keeps 72–100 % of the area); its position is uniform over the
//!   places where it fits. Boxes are stored as fractions of the image, so frames of different
//!   sizes get the same relative crop. The crop is cut at whole pixels and resized bilinearly
//!   into its canvas row in one pass by [`pack_frame`], which computes exactly what
//!   [`Canvas::pack`](zima_core::Canvas::pack) computes for the cropped image (so with
//!   augmentation off, training frames equal what inference packs).
//! - **Jitter.** One [`Jitter`] per clip, shared by every camera and frame (no flicker), applied
//!   to the packed canvas rows that hold a view (padded rows are untouched), in `[0, 1]` colour
//!   units, in the fixed order brightness → contrast → saturation, clamping to `[0, 1]` after
//!   each step (the torchvision `ColorJitter` formulas):
//!   - brightness `x ← b·x`, `b ~ U(1 − B, 1 + B)`;
//!   - contrast `x ← m + c·(x − m)`, `c ~ U(1 − C, 1 + C)`, `m` = mean grey level of that
//!     camera's **first** frame of the clip after brightness (one pivot per camera and clip,
//!     so the jitter does not flicker with the content);
//!   - saturation `x ← g + s·(x − g)`, `s ~ U(1 − S, 1 + S)`, `g = 0.299 r + 0.587 g + 0.114 b`
//!     of the pixel.

use serde::{Deserialize, Serialize};
use std::borrow::Cow;
use zima_core::observation::{CanvasSpec, Image, ViewMask, CANVAS_ROWS};

/// A small counter-based random generator (SplitMix64), seeded from (seed, index, stream) so
/// any sample can be drawn independently of the others.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SampleRng(u64);

const GOLDEN: u64 = 0x9E37_79B9_7F4A_7C15;

fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl SampleRng {
    /// The generator of sample `index` of a sampler seeded with `seed`; `stream` separates
    /// independent uses of one sample (the clip choice and its augmentation use different
    /// streams, so switching augmentation off does not change which clip is drawn).
    pub fn new(seed: u64, index: u64, stream: u64) -> SampleRng {
        let a = mix(seed.wrapping_add(GOLDEN));
        let b = mix(a ^ stream.wrapping_mul(GOLDEN).wrapping_add(0x632B_E59B_D9B4_E019));
        SampleRng(mix(b ^ index.wrapping_mul(0xD1B5_4A32_D192_ED03)))
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(GOLDEN);
        mix(self.0)
    }

    /// Uniform in `[0, 1)` (53 bits).
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in `[lo, hi)` (`lo` when `hi <= lo`).
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        let u = self.next_f64();
        if hi > lo {
            lo + (hi - lo) * u
        } else {
            lo
        }
    }

    /// Uniform integer in `0..n` (0 when `n == 0`); multiply-shift, bias below 2⁻⁶⁴·n.
    pub fn below(&mut self, n: u64) -> u64 {
        ((self.next_u64() as u128 * n as u128) >> 64) as u64
    }
}

/// Photometric jitter amounts: each factor is drawn from `U(1 − amount, 1 + amount)`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct JitterConfig {
    /// Brightness amount B (default 0.2).
    pub brightness: f64,
    /// Contrast amount C (default 0.2).
    pub contrast: f64,
    /// Saturation amount S (default 0.2).
    pub saturation: f64,
}

impl Default for JitterConfig {
    fn default() -> Self {
        JitterConfig { brightness: 0.2, contrast: 0.2, saturation: 0.2 }
    }
}

impl JitterConfig {
    /// No jitter.
    pub const NONE: JitterConfig = JitterConfig { brightness: 0.0, contrast: 0.0, saturation: 0.0 };
}

/// Augmentation settings (a pipeline config section, e.g. `[data.augment]`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AugmentConfig {
    /// Whether to augment at all (default true); off: full frames, no jitter.
    pub enabled: bool,
    /// Range of the crop side as a fraction of the image side (default `(0.85, 1.0)`).
    pub crop_scale: (f64, f64),
    /// Photometric jitter amounts.
    pub jitter: JitterConfig,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        AugmentConfig { enabled: true, crop_scale: (0.85, 1.0), jitter: JitterConfig::default() }
    }
}

impl AugmentConfig {
    /// No augmentation (evaluation, deterministic tests).
    pub fn disabled() -> AugmentConfig {
        AugmentConfig { enabled: false, ..AugmentConfig::default() }
    }

    /// Checks the ranges: `0 < crop_scale.0 ≤ crop_scale.1 ≤ 1`, jitter amounts in `[0, 1]`.
    pub fn validate(&self) -> Result<(), String> {
        let (lo, hi) = self.crop_scale;
        if !(lo.is_finite() && hi.is_finite() && lo > 0.0 && lo <= hi && hi <= 1.0) {
            return Err(format!("crop_scale must satisfy 0 < lo <= hi <= 1, got ({lo}, {hi})"));
        }
        for (name, v) in [
            ("brightness", self.jitter.brightness),
            ("contrast", self.jitter.contrast),
            ("saturation", self.jitter.saturation),
        ] {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                return Err(format!("jitter {name} must be in [0, 1], got {v}"));
            }
        }
        Ok(())
    }

    /// Draws the augmentation of one clip with `cameras` cameras: one crop per camera (in
    /// camera order), then the jitter factors. Disabled: full crops and no jitter (nothing is
    /// drawn).
    pub fn draw(&self, rng: &mut SampleRng, cameras: usize) -> AugmentParams {
        if !self.enabled {
            return AugmentParams { crops: vec![CropBox::FULL; cameras], jitter: Jitter::IDENTITY };
        }
        let crops = (0..cameras)
            .map(|_| {
                let s = rng.uniform(self.crop_scale.0, self.crop_scale.1).clamp(f64::MIN_POSITIVE, 1.0);
                let left = rng.next_f64() * (1.0 - s);
                let top = rng.next_f64() * (1.0 - s);
                CropBox { left, top, width: s, height: s }
            })
            .collect();
        let j = self.jitter;
        let jitter = Jitter {
            brightness: rng.uniform(1.0 - j.brightness, 1.0 + j.brightness),
            contrast: rng.uniform(1.0 - j.contrast, 1.0 + j.contrast),
            saturation: rng.uniform(1.0 - j.saturation, 1.0 + j.saturation),
        };
        AugmentParams { crops, jitter }
    }
}

/// A crop as fractions of the image (`left + width ≤ 1`, `top + height ≤ 1`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CropBox {
    /// Left edge / image width.
    pub left: f64,
    /// Top edge / image height.
    pub top: f64,
    /// Crop width / image width.
    pub width: f64,
    /// Crop height / image height.
    pub height: f64,
}

impl CropBox {
    /// The whole image.
    pub const FULL: CropBox = CropBox { left: 0.0, top: 0.0, width: 1.0, height: 1.0 };

    /// Whether this is the whole image.
    pub fn is_full(&self) -> bool {
        *self == CropBox::FULL
    }

    /// The pixel box `(x0, y0, w, h)` of this crop in a `width × height` image: sides rounded
    /// to whole pixels (at least 1), the origin rounded and moved inside the image.
    pub fn pixels(&self, width: usize, height: usize) -> (usize, usize, usize, usize) {
        fn side(frac: f64, n: usize) -> usize {
            ((frac * n as f64).round() as usize).clamp(1, n.max(1))
        }
        let (cw, ch) = (side(self.width, width), side(self.height, height));
        let x0 = ((self.left * width as f64).round() as usize).min(width.saturating_sub(cw));
        let y0 = ((self.top * height as f64).round() as usize).min(height.saturating_sub(ch));
        (x0, y0, cw, ch)
    }

    /// Cuts the crop out of `image` (borrowed when it is the whole image).
    pub fn apply<'a>(&self, image: &'a Image) -> Cow<'a, Image> {
        let (x0, y0, cw, ch) = self.pixels(image.width, image.height);
        if x0 == 0 && y0 == 0 && cw == image.width && ch == image.height {
            return Cow::Borrowed(image);
        }
        let mut data = Vec::with_capacity(cw * ch * 3);
        for y in y0..y0 + ch {
            let row = (y * image.width + x0) * 3;
            data.extend_from_slice(&image.data[row..row + cw * 3]);
        }
        Cow::Owned(Image { width: cw, height: ch, data })
    }
}

/// Photometric jitter factors of one clip (1 = unchanged); see the module docs for the formulas.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Jitter {
    /// Brightness factor `b`.
    pub brightness: f64,
    /// Contrast factor `c`.
    pub contrast: f64,
    /// Saturation factor `s`.
    pub saturation: f64,
}

impl Jitter {
    /// No change.
    pub const IDENTITY: Jitter = Jitter { brightness: 1.0, contrast: 1.0, saturation: 1.0 };

    /// Whether this changes nothing.
    pub fn is_identity(&self) -> bool {
        *self == Jitter::IDENTITY
    }

    /// Jitters the rows of one packed canvas frame (`[3, 3·h, w]` in `[-1, 1]`) that `mask`
    /// marks valid. `pivots` holds each row's contrast pivot: `None` entries are filled from
    /// this frame (pass the same array for every frame of a clip, starting from `[None; 3]`).
    pub fn apply_canvas(
        &self,
        pixels: &mut [f32],
        spec: &CanvasSpec,
        mask: ViewMask,
        pivots: &mut [Option<f32>; CANVAS_ROWS],
    ) {
        if self.is_identity() {
            return;
        }
        let (w, h) = (spec.width, spec.row_height);
        let plane = CANVAS_ROWS * h * w;
        if pixels.len() < 3 * plane {
            return;
        }
        let (b, c, s) = (self.brightness as f32, self.contrast as f32, self.saturation as f32);
        let gray = |p: [f32; 3]| 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2];
        for (row, pivot) in pivots.iter_mut().enumerate() {
            if !mask.get(row) {
                continue;
            }
            let range = row * h * w..(row + 1) * h * w;
            let m = match *pivot {
                Some(m) => m,
                None if c == 1.0 => 0.0,
                None => {
                    let mut sum = 0.0f64;
                    for i in range.clone() {
                        let p = [0, 1, 2].map(|ch| (((pixels[ch * plane + i] + 1.0) * 0.5) * b).clamp(0.0, 1.0));
                        sum += gray(p) as f64;
                    }
                    let m = (sum / range.len().max(1) as f64) as f32;
                    *pivot = Some(m);
                    m
                }
            };
            for i in range {
                let mut p = [0, 1, 2].map(|ch| (((pixels[ch * plane + i] + 1.0) * 0.5) * b).clamp(0.0, 1.0));
                if c != 1.0 {
                    p = p.map(|x| (m + c * (x - m)).clamp(0.0, 1.0));
                }
                if s != 1.0 {
                    let g = gray(p);
                    p = p.map(|x| (g + s * (x - g)).clamp(0.0, 1.0));
                }
                for (ch, x) in p.into_iter().enumerate() {
                    pixels[ch * plane + i] = x * 2.0 - 1.0;
                }
            }
        }
    }
}

/// `i / 255` for every byte, the value [`Canvas::pack`](zima_core::Canvas::pack) reads.
fn unit_lut() -> &'static [f32; 256] {
    static LUT: std::sync::OnceLock<[f32; 256]> = std::sync::OnceLock::new();
    LUT.get_or_init(|| std::array::from_fn(|i| i as f32 / 255.0))
}

/// Source coordinates of one output line: `(first, second, weight of second)`, with the
/// formulas of `Canvas::pack` (pixel-centre alignment, coordinates clamped to the image).
fn taps(out: usize, src: usize) -> Vec<(usize, usize, f32)> {
    let scale = src as f32 / out as f32;
    (0..out)
        .map(|i| {
            if src == out {
                return (i, i, 0.0);
            }
            let f = ((i as f32 + 0.5) * scale - 0.5).max(0.0);
            let a = f.floor() as usize;
            (a.min(src - 1), (a + 1).min(src - 1), f - a as f32)
        })
        .collect()
}

/// Packs one frame's views into `out` (`[3, 3·row_height, width]`, overwritten): each view is
/// cropped by its [`CropBox`] and resized bilinearly into its role's canonical row, in one
/// pass and with exactly the arithmetic of [`Canvas::pack`](zima_core::Canvas::pack) applied
/// to the cropped image (so un-augmented training frames equal what inference packs); rows
/// without a view get the pad value. Returns the view mask.
///
/// Errors when two views share a row, the spec is empty or `out` has the wrong length.
pub fn pack_frame(
    views: &[zima_core::observation::CameraView],
    crops: &[CropBox],
    spec: &CanvasSpec,
    out: &mut [f32],
) -> Result<ViewMask, zima_core::observation::ObservationError> {
    use zima_core::observation::ObservationError;
    let (w, h) = (spec.width, spec.row_height);
    if w == 0 || h == 0 {
        return Err(ObservationError::EmptyCanvas { width: w, height: h });
    }
    let height = CANVAS_ROWS * h;
    if out.len() != 3 * height * w {
        return Err(ObservationError::ImageSize {
            name: "canvas".into(),
            width: w,
            height,
            expected: 3 * height * w,
            got: out.len(),
        });
    }
    let mut owner: [Option<&str>; CANVAS_ROWS] = [None; CANVAS_ROWS];
    for v in views {
        let row = v.role.canonical_row();
        if let Some(first) = owner[row] {
            return Err(ObservationError::RowConflict { first: first.to_string(), second: v.name.clone(), row });
        }
        owner[row] = Some(&v.name);
    }
    let lut = unit_lut();
    let plane = height * w;
    let mut mask = [false; CANVAS_ROWS];
    for (k, v) in views.iter().enumerate() {
        let img = &v.image;
        if img.width == 0 || img.height == 0 || img.data.len() != img.width * img.height * 3 {
            return Err(ObservationError::ImageSize {
                name: v.name.clone(),
                width: img.width,
                height: img.height,
                expected: img.width * img.height * 3,
                got: img.data.len(),
            });
        }
        let row = v.role.canonical_row();
        mask[row] = true;
        let (x0, y0, cw, ch) = crops.get(k).copied().unwrap_or(CropBox::FULL).pixels(img.width, img.height);
        let (xs, ys) = (taps(w, cw), taps(h, ch));
        let px = |x: usize, y: usize| ((y0 + y) * img.width + x0 + x) * 3;
        for (y, &(ya, yb, ty)) in ys.iter().enumerate() {
            let base = (row * h + y) * w;
            for (x, &(xa, xb, tx)) in xs.iter().enumerate() {
                let (p00, p10, p01, p11) = (px(xa, ya), px(xb, ya), px(xa, yb), px(xb, yb));
                for c in 0..3 {
                    let val = if cw == w && ch == h {
                        lut[img.data[p00 + c] as usize]
                    } else {
                        let a = lut[img.data[p00 + c] as usize] * (1.0 - tx) + lut[img.data[p10 + c] as usize] * tx;
                        let b = lut[img.data[p01 + c] as usize] * (1.0 - tx) + lut[img.data[p11 + c] as usize] * tx;
                        a * (1.0 - ty) + b * ty
                    };
                    out[c * plane + base + x] = val * 2.0 - 1.0;
                }
            }
        }
    }
    for (row, valid) in mask.iter().enumerate() {
        if !valid {
            for c in 0..3 {
                out[c * plane + row * h * w..c * plane + (row + 1) * h * w].fill(spec.pad_value);
            }
        }
    }
    Ok(ViewMask(mask))
}

/// The augmentation drawn for one clip.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AugmentParams {
    /// One crop per camera, in the episode's camera order.
    pub crops: Vec<CropBox>,
    /// The clip's jitter.
    pub jitter: Jitter,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rng_is_counter_based() {
        let mut a = SampleRng::new(1, 5, 0);
        let mut b = SampleRng::new(1, 5, 0);
        assert_eq!(a.next_u64(), b.next_u64());
        assert_ne!(SampleRng::new(1, 5, 0).next_u64(), SampleRng::new(1, 6, 0).next_u64());
        assert_ne!(SampleRng::new(1, 5, 0).next_u64(), SampleRng::new(1, 5, 1).next_u64());
        assert_ne!(SampleRng::new(2, 5, 0).next_u64(), SampleRng::new(1, 5, 0).next_u64());
        let mut r = SampleRng::new(9, 9, 9);
        for _ in 0..1000 {
            let x = r.next_f64();
            assert!((0.0..1.0).contains(&x));
            assert!(r.below(7) < 7);
        }
        assert_eq!(r.below(0), 0);
    }

    #[test]
    fn crop_pixels() {
        let c = CropBox { left: 0.1, top: 0.0, width: 0.5, height: 0.5 };
        assert_eq!(c.pixels(20, 10), (2, 0, 10, 5));
        assert_eq!(CropBox::FULL.pixels(7, 3), (0, 0, 7, 3));
        let img = Image::filled(4, 4, [1, 2, 3]);
        assert!(matches!(CropBox::FULL.apply(&img), Cow::Borrowed(_)));
        let out = CropBox { left: 0.5, top: 0.5, width: 0.5, height: 0.5 }.apply(&img);
        assert_eq!((out.width, out.height, out.data.len()), (2, 2, 12));
    }

    #[test]
    fn pack_frame_matches_canvas_pack_of_the_crop() {
        use zima_core::observation::{CameraRole, CameraView, Canvas, Timestamp};
        let pattern = |w: usize, h: usize, seed: usize| {
            let data = (0..w * h * 3).map(|i| ((i * 37 + seed * 11) % 251) as u8).collect();
            Image { width: w, height: h, data }
        };
        let view = |name: &str, role, image| CameraView { name: name.into(), role, image, stamp: Timestamp(0) };
        let spec = CanvasSpec { width: 16, row_height: 12, pad_value: -0.5 };
        let crops = [
            CropBox::FULL,
            CropBox { left: 0.1, top: 0.2, width: 0.6, height: 0.6 },
            CropBox { left: 0.0, top: 0.5, width: 0.5, height: 0.5 },
        ];
        for (sizes, crop_set) in [
            ([(16, 12), (8, 8), (40, 30)], [0, 0, 0]),
            ([(16, 12), (8, 8), (40, 30)], [1, 2, 1]),
            ([(32, 24), (5, 3), (16, 12)], [2, 0, 1]),
        ] {
            let views = [
                view("a", CameraRole::Head, pattern(sizes[0].0, sizes[0].1, 1)),
                view("b", CameraRole::LeftWrist, pattern(sizes[1].0, sizes[1].1, 2)),
                view("c", CameraRole::RightWrist, pattern(sizes[2].0, sizes[2].1, 3)),
            ];
            let cs: Vec<CropBox> = crop_set.iter().map(|&i| crops[i]).collect();
            for n in [3, 1] {
                let mut out = vec![0.0; 3 * 36 * 16];
                let mask = pack_frame(&views[..n], &cs, &spec, &mut out).expect("pack");
                let cropped: Vec<CameraView> = views[..n]
                    .iter()
                    .zip(&cs)
                    .map(|(v, c)| CameraView { image: c.apply(&v.image).into_owned(), ..v.clone() })
                    .collect();
                let want = Canvas::pack(spec, &cropped).expect("canvas");
                assert_eq!(mask, want.view_mask);
                assert_eq!(out, want.pixels, "sizes {sizes:?} crops {crop_set:?} views {n}");
            }
        }
        let mut out = vec![0.0; 3 * 36 * 16];
        let dup = [view("a", CameraRole::Head, pattern(4, 4, 0)), view("b", CameraRole::Top, pattern(4, 4, 0))];
        assert!(pack_frame(&dup, &[], &spec, &mut out).is_err());
        assert!(pack_frame(&[], &[], &spec, &mut out[1..]).is_err());
    }

    #[test]
    fn config_validation() {
        assert!(AugmentConfig::default().validate().is_ok());
        assert!(AugmentConfig { crop_scale: (0.0, 1.0), ..Default::default() }.validate().is_err());
        assert!(AugmentConfig { crop_scale: (0.9, 0.8), ..Default::default() }.validate().is_err());
        let bad =
            AugmentConfig { jitter: JitterConfig { brightness: 1.5, ..Default::default() }, ..Default::default() };
        assert!(bad.validate().is_err());
        let p = AugmentConfig::disabled().draw(&mut SampleRng::new(0, 0, 0), 2);
        assert_eq!(p.crops, vec![CropBox::FULL; 2]);
        assert!(p.jitter.is_identity());
    }
}
