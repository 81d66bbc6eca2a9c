//! Observations: camera views with roles, the three-row vertical canvas and its view mask,
//! instructions and timestamps (docs/design.md §2).
//!
//! The canvas stacks up to three views vertically, one per row; each role has a canonical row so
//! the model always sees, e.g., the head/top/first exterior camera in row 0:
//!
//! | row | roles |
//! |---|---|
//! | 0 | `head`, `top`, `exterior_1`, `egocentric` |
//! | 1 | `exterior_2`, `left_wrist` |
//! | 2 | `wrist`, `right_wrist` |
//!
//! (DROID: two exterior + wrist; AgiBot/Galaxea: head + left/right hand or wrist;
//! RoboMIND2-Franka: top + left/right wrist.) A view whose size differs from the row size is
//! resized bilinearly; a missing view leaves its row filled with the pad value and clears its bit
//! in the [`ViewMask`], which removes it from video-token attention and from the loss.

use crate::vectors::StateVec;
use serde::{Deserialize, Serialize};

/// Number of rows of the canvas.
pub const CANVAS_ROWS: usize = 3;

/// A point in time, in nanoseconds since an arbitrary epoch (ROS time for recordings).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize, Default)]
pub struct Timestamp(pub u64);

impl Timestamp {
    /// From seconds (negative and non-finite values give 0).
    pub fn from_secs_f64(s: f64) -> Timestamp {
        if s.is_finite() && s > 0.0 {
            Timestamp((s * 1e9) as u64)
        } else {
            Timestamp(0)
        }
    }

    /// As seconds.
    pub fn as_secs_f64(self) -> f64 {
        self.0 as f64 * 1e-9
    }

    /// `self − earlier` in seconds (0 when `earlier` is later).
    pub fn seconds_since(self, earlier: Timestamp) -> f64 {
        self.0.saturating_sub(earlier.0) as f64 * 1e-9
    }
}

/// The role of a camera, which fixes its canvas row.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CameraRole {
    /// Head camera (humanoids, mobile manipulators).
    Head,
    /// Fixed top-down camera.
    Top,
    /// First exterior (third-person) camera.
    #[serde(rename = "exterior_1", alias = "exterior1")]
    Exterior1,
    /// Second exterior camera.
    #[serde(rename = "exterior_2", alias = "exterior2")]
    Exterior2,
    /// Wrist camera of a single-arm robot.
    Wrist,
    /// Left wrist / left hand camera.
    LeftWrist,
    /// Right wrist / right hand camera.
    RightWrist,
    /// Human egocentric video (fills one row).
    Egocentric,
}

impl CameraRole {
    /// All roles.
    pub const ALL: [CameraRole; 8] = [
        CameraRole::Head,
        CameraRole::Top,
        CameraRole::Exterior1,
        CameraRole::Exterior2,
        CameraRole::Wrist,
        CameraRole::LeftWrist,
        CameraRole::RightWrist,
        CameraRole::Egocentric,
    ];

    /// The canonical canvas row of this role.
    pub const fn canonical_row(self) -> usize {
        match self {
            CameraRole::Head | CameraRole::Top | CameraRole::Exterior1 | CameraRole::Egocentric => 0,
            CameraRole::Exterior2 | CameraRole::LeftWrist => 1,
            CameraRole::Wrist | CameraRole::RightWrist => 2,
        }
    }

    /// The snake_case name used in configs.
    pub fn name(self) -> &'static str {
        match self {
            CameraRole::Head => "head",
            CameraRole::Top => "top",
            CameraRole::Exterior1 => "exterior_1",
            CameraRole::Exterior2 => "exterior_2",
            CameraRole::Wrist => "wrist",
            CameraRole::LeftWrist => "left_wrist",
            CameraRole::RightWrist => "right_wrist",
            CameraRole::Egocentric => "egocentric",
        }
    }

    /// Looks a role up by name.
    pub fn from_name(name: &str) -> Option<CameraRole> {
        CameraRole::ALL.into_iter().find(|r| r.name() == name)
    }
}

/// Errors of image and canvas handling.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ObservationError {
    /// Pixel buffer length does not match the declared size.
    #[error("image '{name}': {width}x{height} RGB needs {expected} bytes, got {got}")]
    ImageSize {
        /// Camera name.
        name: String,
        /// Width.
        width: usize,
        /// Height.
        height: usize,
        /// Expected bytes.
        expected: usize,
        /// Actual bytes.
        got: usize,
    },
    /// Two views want the same canvas row.
    #[error("views '{first}' and '{second}' both map to canvas row {row}")]
    RowConflict {
        /// First view.
        first: String,
        /// Second view.
        second: String,
        /// The row.
        row: usize,
    },
    /// A zero canvas dimension.
    #[error("canvas rows must be at least 1x1 pixels, got {width}x{height}")]
    EmptyCanvas {
        /// Row width.
        width: usize,
        /// Row height.
        height: usize,
    },
}

/// An 8-bit RGB image, row-major, interleaved (`[H, W, 3]`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Image {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// `height * width * 3` bytes.
    pub data: Vec<u8>,
}

impl Image {
    /// Checks the buffer length; `name` is used in the error.
    pub fn new(name: &str, width: usize, height: usize, data: Vec<u8>) -> Result<Image, ObservationError> {
        let expected = width * height * 3;
        if data.len() != expected || width == 0 || height == 0 {
            return Err(ObservationError::ImageSize { name: name.into(), width, height, expected, got: data.len() });
        }
        Ok(Image { width, height, data })
    }

    /// A uniformly coloured image.
    pub fn filled(width: usize, height: usize, rgb: [u8; 3]) -> Image {
        let mut data = Vec::with_capacity(width * height * 3);
        for _ in 0..width * height {
            data.extend_from_slice(&rgb);
        }
        Image { width, height, data }
    }
}

/// One camera's image at a time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraView {
    /// Camera name (e.g. the ROS topic's camera).
    pub name: String,
    /// Its role.
    pub role: CameraRole,
    /// The image.
    pub image: Image,
    /// When it was captured.
    pub stamp: Timestamp,
}

/// A language instruction, optionally with the time span it covers in a recording.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Instruction {
    /// The instruction text.
    pub text: String,
    /// `[start, end)` of the segment it covers, when known.
    pub span: Option<(Timestamp, Timestamp)>,
}

/// Everything the policy sees at one control step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    /// Up to three views.
    pub views: Vec<CameraView>,
    /// The unified state (physical units).
    pub state: StateVec,
    /// The current instruction.
    pub instruction: Instruction,
    /// Time of the observation (usually the latest view or state stamp).
    pub stamp: Timestamp,
}

/// Which canvas rows hold a real view.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub struct ViewMask(pub [bool; CANVAS_ROWS]);

impl ViewMask {
    /// All three rows valid.
    pub const ALL: ViewMask = ViewMask([true; CANVAS_ROWS]);

    /// Number of valid rows.
    pub fn count(self) -> usize {
        self.0.iter().filter(|v| **v).count()
    }

    /// Whether row `r` is valid (false for r ≥ 3).
    pub fn get(self, r: usize) -> bool {
        self.0.get(r).copied().unwrap_or(false)
    }
}

/// Size of one canvas row (every view is resized to it).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CanvasSpec {
    /// Row width in pixels.
    pub width: usize,
    /// Row height in pixels.
    pub row_height: usize,
    /// Value of padded (missing) rows, in [-1, 1] units.
    pub pad_value: f32,
}

impl CanvasSpec {
    /// Total canvas height (3 rows).
    pub fn height(&self) -> usize {
        self.row_height * CANVAS_ROWS
    }
}

/// The packed three-row canvas: `[3, 3·h, w]` floats in [-1, 1] (channel-first), plus its
/// view mask.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Canvas {
    /// The layout.
    pub spec: CanvasSpec,
    /// Channel-first pixels, `3 * height * width` values.
    pub pixels: Vec<f32>,
    /// Which rows are real.
    pub view_mask: ViewMask,
}

/// `b / 255` for every byte `b`.
static UNIT: [f32; 256] = {
    let mut t = [0.0f32; 256];
    let mut b = 0;
    while b < 256 {
        t[b] = b as f32 / 255.0;
        b += 1;
    }
    t
};

impl Canvas {
    /// Packs views into their canonical rows (bilinear resize to the row size, `[0, 255]` → `[-1, 1]`).
    ///
    /// Errors when two views share a row or the spec is empty.
    pub fn pack(spec: CanvasSpec, views: &[CameraView]) -> Result<Canvas, ObservationError> {
        if spec.width == 0 || spec.row_height == 0 {
            return Err(ObservationError::EmptyCanvas { width: spec.width, height: spec.row_height });
        }
        let mut owner: [Option<&str>; CANVAS_ROWS] = [None; CANVAS_ROWS];
        for v in views {
            let row = v.role.canonical_row();
            if let Some(first) = owner[row] {
                return Err(ObservationError::RowConflict { first: first.to_string(), second: v.name.clone(), row });
            }
            owner[row] = Some(&v.name);
        }
        let (w, h) = (spec.width, spec.row_height);
        let height = spec.height();
        let mut pixels = vec![spec.pad_value; 3 * height * w];
        let mut mask = [false; CANVAS_ROWS];
        for v in views {
            let row = v.role.canonical_row();
            mask[row] = true;
            let img = &v.image;
            let (iw, ih) = (img.width, img.height);
            let same = iw == w && ih == h;
            // bilinear taps per output column and row: (first, second, weight of the second),
            // at pixel centres, clamped at the far edge (the same size samples pixels as they are)
            let taps = |n_out: usize, n_in: usize| -> Vec<(usize, usize, f32)> {
                let s = n_in as f32 / n_out as f32;
                (0..n_out)
                    .map(|o| {
                        if same {
                            return (o, o, 0.0);
                        }
                        let f = ((o as f32 + 0.5) * s - 0.5).max(0.0);
                        let i0 = f.floor() as usize;
                        (i0.min(n_in - 1), (i0 + 1).min(n_in - 1), f - i0 as f32)
                    })
                    .collect()
            };
            let (xt, yt) = (taps(w, iw), taps(h, ih));
            for (y, &(y0, y1, ty)) in yt.iter().enumerate() {
                let r0 = &img.data[y0 * iw * 3..(y0 + 1) * iw * 3];
                let r1 = &img.data[y1 * iw * 3..(y1 + 1) * iw * 3];
                for c in 0..3 {
                    let start = (c * height + row * h + y) * w;
                    for (o, &(x0, x1, tx)) in pixels[start..start + w].iter_mut().zip(&xt) {
                        let val = if same {
                            UNIT[r0[x0 * 3 + c] as usize]
                        } else {
                            let a = UNIT[r0[x0 * 3 + c] as usize] * (1.0 - tx) + UNIT[r0[x1 * 3 + c] as usize] * tx;
                            let b = UNIT[r1[x0 * 3 + c] as usize] * (1.0 - tx) + UNIT[r1[x1 * 3 + c] as usize] * tx;
                            a * (1.0 - ty) + b * ty
                        };
                        *o = val * 2.0 - 1.0;
                    }
                }
            }
        }
        Ok(Canvas { spec, pixels, view_mask: ViewMask(mask) })
    }

    /// Pixel value at channel `c`, canvas row `y` (0..3h), column `x`.
    pub fn at(&self, c: usize, y: usize, x: usize) -> f32 {
        self.pixels[(c * self.spec.height() + y) * self.spec.width + x]
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// The per-pixel definition [`Canvas::pack`] implements with precomputed taps.
    impl Image {
        /// Pixel `(x, y)` channel `c` as a float in [0, 1] (coordinates clamped).
        fn sample(&self, x: usize, y: usize, c: usize) -> f32 {
            let x = x.min(self.width - 1);
            let y = y.min(self.height - 1);
            self.data[(y * self.width + x) * 3 + c] as f32 / 255.0
        }

        /// Bilinear sample at continuous pixel-centre coordinates.
        fn bilinear(&self, fx: f32, fy: f32, c: usize) -> f32 {
            let fx = fx.max(0.0);
            let fy = fy.max(0.0);
            let (x0, y0) = (fx.floor() as usize, fy.floor() as usize);
            let (tx, ty) = (fx - x0 as f32, fy - y0 as f32);
            let a = self.sample(x0, y0, c) * (1.0 - tx) + self.sample(x0 + 1, y0, c) * tx;
            let b = self.sample(x0, y0 + 1, c) * (1.0 - tx) + self.sample(x0 + 1, y0 + 1, c) * tx;
            a * (1.0 - ty) + b * ty
        }
    }

    #[test]
    fn pack_equals_per_pixel_bilinear_sampling() {
        let mut seed = 7u32;
        let mut byte = || {
            seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (seed >> 24) as u8
        };
        for (iw, ih) in [(8, 4), (13, 7), (5, 3), (40, 21)] {
            let data: Vec<u8> = (0..iw * ih * 3).map(|_| byte()).collect();
            let img = Image::new("cam", iw, ih, data).unwrap();
            let views =
                [CameraView { name: "cam".into(), role: CameraRole::Wrist, image: img.clone(), stamp: Timestamp(0) }];
            let c = Canvas::pack(SPEC, &views).unwrap();
            let row = CameraRole::Wrist.canonical_row();
            let (w, h) = (SPEC.width, SPEC.row_height);
            let (sx, sy) = (iw as f32 / w as f32, ih as f32 / h as f32);
            for ch in 0..3 {
                for y in 0..h {
                    for x in 0..w {
                        let unit = if iw == w && ih == h {
                            img.sample(x, y, ch)
                        } else {
                            img.bilinear((x as f32 + 0.5) * sx - 0.5, (y as f32 + 0.5) * sy - 0.5, ch)
                        };
                        let want = unit * 2.0 - 1.0;
                        assert_eq!(c.at(ch, row * h + y, x), want, "{iw}×{ih} c{ch} ({x}, {y})");
                    }
                }
            }
        }
    }

    fn view(name: &str, role: CameraRole, w: usize, h: usize, rgb: [u8; 3]) -> CameraView {
        CameraView { name: name.into(), role, image: Image::filled(w, h, rgb), stamp: Timestamp(0) }
    }

    const SPEC: CanvasSpec = CanvasSpec { width: 8, row_height: 4, pad_value: -1.0 };

    #[test]
    fn one_view() {
        let c = Canvas::pack(SPEC, &[view("wrist", CameraRole::Wrist, 8, 4, [255, 0, 255])]).expect("pack");
        assert_eq!(c.view_mask, ViewMask([false, false, true]));
        assert_eq!(c.pixels.len(), 3 * 12 * 8);
        assert_eq!(c.at(0, 9, 3), 1.0);
        assert_eq!(c.at(1, 9, 3), -1.0);
        assert_eq!(c.at(0, 0, 0), -1.0, "padded row");
    }

    #[test]
    fn two_views_with_resize() {
        let c = Canvas::pack(
            SPEC,
            &[
                view("head", CameraRole::Head, 16, 8, [255, 255, 255]),
                view("lw", CameraRole::LeftWrist, 3, 5, [0, 0, 0]),
            ],
        )
        .expect("pack");
        assert_eq!(c.view_mask, ViewMask([true, true, false]));
        assert_eq!(c.view_mask.count(), 2);
        assert!((c.at(2, 2, 5) - 1.0).abs() < 1e-6);
        assert!((c.at(2, 5, 5) + 1.0).abs() < 1e-6);
        assert_eq!(c.at(2, 10, 5), -1.0);
    }

    #[test]
    fn three_views_and_conflicts() {
        let views = [
            view("e1", CameraRole::Exterior1, 8, 4, [10, 10, 10]),
            view("e2", CameraRole::Exterior2, 8, 4, [20, 20, 20]),
            view("w", CameraRole::Wrist, 8, 4, [30, 30, 30]),
        ];
        let c = Canvas::pack(SPEC, &views).expect("pack");
        assert_eq!(c.view_mask, ViewMask::ALL);
        for (row, v) in [(0, 10.0f32), (1, 20.0), (2, 30.0)] {
            assert!((c.at(0, row * 4 + 1, 1) - (v / 255.0 * 2.0 - 1.0)).abs() < 1e-6);
        }
        let err =
            Canvas::pack(SPEC, &[views[0].clone(), view("top", CameraRole::Top, 8, 4, [0; 3])]).expect_err("conflict");
        assert_eq!(err, ObservationError::RowConflict { first: "e1".into(), second: "top".into(), row: 0 });
        assert!(Canvas::pack(CanvasSpec { width: 0, row_height: 1, pad_value: 0.0 }, &[]).is_err());
        assert!(Image::new("cam", 2, 2, vec![0; 11]).is_err());
    }

    #[test]
    fn roles_and_time() {
        for r in CameraRole::ALL {
            assert_eq!(CameraRole::from_name(r.name()), Some(r));
            assert_eq!(serde_json::to_string(&r).expect("ser"), format!("\"{}\"", r.name()));
            assert!(r.canonical_row() < CANVAS_ROWS);
        }
        assert_eq!(Timestamp::from_secs_f64(1.5).0, 1_500_000_000);
        assert_eq!(Timestamp::from_secs_f64(f64::NAN).0, 0);
        assert_eq!(Timestamp(3_000_000_000).seconds_since(Timestamp(1_000_000_000)), 2.0);
    }
}
