//! Loss curves as a PNG line plot, drawn by hand on the `image` crate.
//!
//! Hand-written on purpose: the plotting crates (`plotters` and friends) pull in system font
//! discovery, `freetype`/`fontconfig` or large bundled fonts; a loss plot needs none of that.
//! Text uses a tiny built-in 5×7 bitmap font (ASCII letters with one descender row for
//! g/j/p/q/y, digits and common punctuation; anything else renders as a box), scaled by an
//! integer factor.
//!
//! What is drawn: white background, title on top, a framed plot area with light grid lines at
//! the ticks, tick labels on both axes, `step` under the x axis, one colour per series
//! ([`PALETTE`], cycling) and a legend in the top-right corner of the plot area.
//!
//! Axes: x is linear over the steps present. y is **logarithmic when every value is positive
//! and max/min > 10** (a decade or more, typical of a loss that falls quickly then flattens),
//! marked `log scale` above the axis, with ticks at powers of ten (also at 2× and 5× when the
//! range spans at most about three decades, and 3× within about one); otherwise linear with
//! "nice" ticks (1, 2, 5 × 10^k). Titles too wide for the image are shrunk, then cut.
//! Non-finite points are skipped. A series with one point is drawn as a dot.
//!
//! Text scale: `max(1, round(height / 250))` for labels, one more for the title.

use std::path::Path;

use image::{ImageEncoder, Rgb, RgbImage};

use super::{io_err, Result, RunError};

/// Series colours, in order (cycled when there are more series).
pub const PALETTE: [[u8; 3]; 8] = [
    [31, 119, 180],  // blue
    [214, 39, 40],   // red
    [44, 160, 44],   // green
    [255, 127, 14],  // orange
    [148, 103, 189], // purple
    [23, 190, 207],  // cyan
    [140, 86, 75],   // brown
    [227, 119, 194], // pink
];

/// Default size of [`plot_losses`].
pub const DEFAULT_SIZE: (u32, u32) = (800, 500);

const BG: Rgb<u8> = Rgb([255, 255, 255]);
const FG: Rgb<u8> = Rgb([0, 0, 0]);
const GRID: Rgb<u8> = Rgb([225, 225, 225]);
const MUTED: Rgb<u8> = Rgb([90, 90, 90]);

/// Write a PNG of `series` (`(name, [(step, value)])`) at [`DEFAULT_SIZE`] to `path`, atomically.
pub fn plot_losses(path: impl AsRef<Path>, series: &[(&str, &[(f64, f64)])], title: &str) -> Result<()> {
    plot_losses_sized(path, series, title, DEFAULT_SIZE.0, DEFAULT_SIZE.1)
}

/// [`plot_losses`] with an explicit size in pixels (each side 1..=16384).
pub fn plot_losses_sized(
    path: impl AsRef<Path>,
    series: &[(&str, &[(f64, f64)])],
    title: &str,
    width: u32,
    height: u32,
) -> Result<()> {
    let path = path.as_ref();
    let img =
        render(series, title, width, height).map_err(|msg| RunError::Invalid { path: path.to_path_buf(), msg })?;
    write_png(path, &img, width, height)
}

/// Render the plot of [`plot_losses`] in memory.
pub fn render_losses(series: &[(&str, &[(f64, f64)])], title: &str, width: u32, height: u32) -> Result<RgbImage> {
    render(series, title, width, height).map_err(|msg| RunError::Invalid { path: "<memory>".into(), msg })
}

// ---------------------------------------------------------------------------------------------
// Axes

struct Axis {
    lo: f64,
    hi: f64,
    log: bool,
    ticks: Vec<(f64, String)>,
}

impl Axis {
    /// Position in 0..=1 along the axis.
    fn frac(&self, v: f64) -> f64 {
        if self.log {
            (v.log10() - self.lo.log10()) / (self.hi.log10() - self.lo.log10())
        } else {
            (v - self.lo) / (self.hi - self.lo)
        }
    }
}

fn nice_step(range: f64, target: usize) -> f64 {
    let raw = range / target.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let norm = raw / mag;
    let nice = if norm < 1.5 {
        1.0
    } else if norm < 3.0 {
        2.0
    } else if norm < 7.0 {
        5.0
    } else {
        10.0
    };
    nice * mag
}

/// A number for a tick label: plain with as many decimals as `step` needs, `k`/`M` suffixes for
/// large round numbers, scientific notation for very large or very small ones.
fn fmt_num(v: f64, step: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    let a = v.abs();
    if !(1e-4..1e9).contains(&a) {
        return fmt_sci(v);
    }
    if a >= 1e4 {
        for (div, suffix) in [(1e6, "M"), (1e3, "k")] {
            if a >= div {
                let q = v / div;
                let decimals = (0..=2).find(|d| {
                    let p = 10f64.powi(*d);
                    ((q * p).round() - q * p).abs() < 1e-6
                });
                if let Some(d) = decimals {
                    return format!("{:.*}{suffix}", d as usize, q);
                }
            }
        }
    }
    let decimals = if step > 0.0 { (-step.log10().floor()).clamp(0.0, 6.0) as usize } else { 2 };
    format!("{v:.decimals$}")
}

fn fmt_sci(v: f64) -> String {
    let e = v.abs().log10().floor() as i32;
    let m = v / 10f64.powi(e);
    if (m.round() - m).abs() < 1e-6 {
        format!("{}e{e}", m.round() as i64)
    } else {
        format!("{m:.1}e{e}")
    }
}

fn linear_axis(mut lo: f64, mut hi: f64, pad: bool, target: usize) -> Axis {
    if hi - lo <= f64::EPSILON * hi.abs().max(1.0) {
        let d = if lo == 0.0 { 1.0 } else { lo.abs() * 0.1 };
        lo -= d;
        hi += d;
    } else if pad {
        let d = (hi - lo) * 0.05;
        lo -= d;
        hi += d;
    }
    let step = nice_step(hi - lo, target);
    let mut ticks = vec![];
    let mut t = (lo / step).ceil() * step;
    while t <= hi + step * 1e-9 {
        // Avoid "-0" and float fuzz like 0.30000000000000004.
        let v = if (t / step).round() == 0.0 { 0.0 } else { t };
        ticks.push((v, fmt_num(v, step)));
        t += step;
    }
    // One style per axis: once a label reads `10k`, `2000` reads `2k`.
    if ticks.iter().any(|(v, _)| (1e4..1e9).contains(&v.abs())) {
        for (v, label) in &mut ticks {
            if (1e3..1e4).contains(&v.abs()) {
                let q = *v / 1e3;
                if let Some(d) = (0..=2).find(|d| {
                    let p = 10f64.powi(*d);
                    ((q * p).round() - q * p).abs() < 1e-6
                }) {
                    *label = format!("{:.*}k", d as usize, q);
                }
            }
        }
    }
    Axis { lo, hi, log: false, ticks }
}

fn log_axis(lo: f64, hi: f64) -> Axis {
    let (l0, l1) = (lo.log10(), hi.log10());
    let pad = (l1 - l0) * 0.05;
    let (l0, l1) = (l0 - pad, l1 + pad);
    let (lo, hi) = (10f64.powf(l0), 10f64.powf(l1));
    let decades = l1 - l0;
    let every = ((decades / 8.0).ceil() as i32).max(1);
    let mut ticks = vec![];
    let mut k = l0.floor() as i32;
    while k as f64 <= l1.ceil() {
        let base = 10f64.powi(k);
        let mults: &[f64] = if decades <= 1.3 {
            &[1.0, 2.0, 3.0, 5.0]
        } else if decades <= 3.2 {
            &[1.0, 2.0, 5.0]
        } else {
            &[1.0]
        };
        for &m in mults {
            let v = base * m;
            if v >= lo && v <= hi && (m != 1.0 || k.rem_euclid(every) == 0) {
                let label = if (-3..=4).contains(&k) { fmt_num(v, base) } else { fmt_sci(v) };
                ticks.push((v, label));
            }
        }
        k += 1;
    }
    Axis { lo, hi, log: true, ticks }
}

// ---------------------------------------------------------------------------------------------
// Drawing

struct Canvas {
    img: RgbImage,
}

impl Canvas {
    fn put(&mut self, x: i64, y: i64, c: Rgb<u8>) {
        if x >= 0 && y >= 0 && (x as u32) < self.img.width() && (y as u32) < self.img.height() {
            self.img.put_pixel(x as u32, y as u32, c);
        }
    }

    fn fill(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, c: Rgb<u8>) {
        for y in y0.min(y1)..=y0.max(y1) {
            for x in x0.min(x1)..=x0.max(x1) {
                self.put(x, y, c);
            }
        }
    }

    /// A line of thickness `w`, pixels outside `clip` (x0, y0, x1, y1) skipped.
    fn line(&mut self, a: (f64, f64), b: (f64, f64), w: i64, c: Rgb<u8>, clip: (i64, i64, i64, i64)) {
        let (dx, dy) = (b.0 - a.0, b.1 - a.1);
        let n = dx.abs().max(dy.abs()).ceil().max(1.0) as i64;
        let h0 = -(w - 1) / 2;
        for i in 0..=n {
            let t = i as f64 / n as f64;
            let x = (a.0 + dx * t).round() as i64;
            let y = (a.1 + dy * t).round() as i64;
            for oy in h0..h0 + w {
                for ox in h0..h0 + w {
                    let (px, py) = (x + ox, y + oy);
                    if px >= clip.0 && px <= clip.2 && py >= clip.1 && py <= clip.3 {
                        self.put(px, py, c);
                    }
                }
            }
        }
    }

    fn text(&mut self, s: &str, x: i64, y: i64, scale: i64, c: Rgb<u8>) {
        let mut cx = x;
        for ch in s.chars() {
            let g = glyph8(ch);
            for (row, bits) in g.iter().enumerate() {
                for col in 0..5 {
                    if bits & (0x10 >> col) != 0 {
                        let px = cx + col * scale;
                        let py = y + row as i64 * scale;
                        self.fill(px, py, px + scale - 1, py + scale - 1, c);
                    }
                }
            }
            cx += 6 * scale;
        }
    }
}

fn text_w(s: &str, scale: i64) -> i64 {
    let n = s.chars().count() as i64;
    if n == 0 {
        0
    } else {
        (6 * n - 1) * scale
    }
}

const GLYPH_H: i64 = 7;

/// Axes of a plot other than a loss curve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct XyAxes<'a> {
    /// The x axis's label.
    pub x_label: &'a str,
    /// A fixed linear y range (`None`: the loss-plot rule of the [module docs](self)).
    pub y_range: Option<(f64, f64)>,
}

const LOSS_AXES: XyAxes<'static> = XyAxes { x_label: "step", y_range: None };

/// Write a PNG of `series` (`(name, [(x, y)])`) at [`DEFAULT_SIZE`] with the given axes (e.g.
/// success rate against training minutes, y fixed to `[0, 1]`), atomically.
pub fn plot_xy(path: impl AsRef<Path>, series: &[(&str, &[(f64, f64)])], title: &str, axes: XyAxes<'_>) -> Result<()> {
    let path = path.as_ref();
    let (width, height) = DEFAULT_SIZE;
    let img = render_with(series, title, axes, width, height)
        .map_err(|msg| RunError::Invalid { path: path.to_path_buf(), msg })?;
    write_png(path, &img, width, height)
}

fn write_png(path: &Path, img: &RgbImage, width: u32, height: u32) -> Result<()> {
    let mut png = Vec::new();
    image::codecs::png::PngEncoder::new(&mut png)
        .write_image(img.as_raw(), width, height, image::ExtendedColorType::Rgb8)
        .map_err(|source| RunError::Image { path: path.to_path_buf(), source })?;
    zima_core::io::write_atomic(path, &png).map_err(io_err(path))
}

fn render(
    series: &[(&str, &[(f64, f64)])],
    title: &str,
    width: u32,
    height: u32,
) -> std::result::Result<RgbImage, String> {
    render_with(series, title, LOSS_AXES, width, height)
}

fn render_with(
    series: &[(&str, &[(f64, f64)])],
    title: &str,
    axes: XyAxes<'_>,
    width: u32,
    height: u32,
) -> std::result::Result<RgbImage, String> {
    if width == 0 || height == 0 || width > 16384 || height > 16384 {
        return Err(format!("plot size {width}x{height} is out of range (each side 1..=16384)"));
    }
    let mut cv = Canvas { img: RgbImage::from_pixel(width, height, BG) };
    let (w, h) = (width as i64, height as i64);
    let s = ((height as f64 / 250.0).round() as i64).max(1);
    let ts = s + 1;

    let (clean, range) = finite_series(series);
    let any = range.is_some();
    let (xmin, xmax, ymin, ymax) = range.unwrap_or((0.0, 1.0, 0.0, 1.0));
    let xa = linear_axis(xmin, xmax, false, 6);
    let ya = match axes.y_range {
        Some((lo, hi)) if lo.is_finite() && hi.is_finite() && hi > lo => {
            linear_axis(lo.min(ymin), hi.max(ymax), false, 5)
        }
        _ if ymin > 0.0 && ymax / ymin > 10.0 => log_axis(ymin, ymax),
        _ => linear_axis(ymin, ymax, true, 5),
    };

    // Layout.
    let title_h = if title.is_empty() { 0 } else { GLYPH_H * ts + 6 * s };
    let label_w = ya.ticks.iter().map(|(_, l)| text_w(l, s)).max().unwrap_or(0);
    let left = label_w + 8 * s;
    let right = w - 12 * s.max(1);
    let top = 6 * s + title_h + if ya.log { GLYPH_H * s + 4 * s } else { 0 };
    let bottom = h - (2 * GLYPH_H * s + 10 * s);
    if !title.is_empty() {
        cv.title(title, w, s, ts);
    }
    if right - left < 10 || bottom - top < 10 {
        return Ok(cv.img);
    }
    let (pw, ph) = ((right - left) as f64, (bottom - top) as f64);
    let px = |x: f64| left as f64 + xa.frac(x) * pw;
    let py = |y: f64| bottom as f64 - ya.frac(y) * ph;

    // Grid, ticks and labels.
    let tick = 4 * s;
    for (v, label) in &xa.ticks {
        let x = px(*v).round() as i64;
        cv.fill(x, top + 1, x, bottom - 1, GRID);
        cv.fill(x, bottom, x, bottom + tick, FG);
        let lw = text_w(label, s);
        cv.text(label, x - lw / 2, bottom + tick + 2 * s, s, FG);
    }
    for (v, label) in &ya.ticks {
        let y = py(*v).round() as i64;
        cv.fill(left + 1, y, right - 1, y, GRID);
        cv.fill(left - tick, y, left, y, FG);
        let lw = text_w(label, s);
        cv.text(label, left - tick - 2 * s - lw, y - GLYPH_H * s / 2, s, FG);
    }
    let xl = axes.x_label;
    cv.text(xl, left + (right - left - text_w(xl, s)) / 2, h - GLYPH_H * s - 3 * s, s, MUTED);
    if ya.log {
        cv.text("log scale", left, top - GLYPH_H * s - 3 * s, s, MUTED);
    }

    // Curves.
    let lw = s.max(2);
    let clip = (left + 1, top + 1, right - 1, bottom - 1);
    for (i, (_, pts)) in clean.iter().enumerate() {
        let c = Rgb(PALETTE[i % PALETTE.len()]);
        let mapped: Vec<(f64, f64)> = pts.iter().map(|&(x, y)| (px(x), py(y))).collect();
        if mapped.len() == 1 {
            let (x, y) = mapped[0];
            let r = lw + 1;
            cv.fill(x as i64 - r, y as i64 - r, x as i64 + r, y as i64 + r, c);
        }
        for seg in mapped.windows(2) {
            cv.line(seg[0], seg[1], lw, c, clip);
        }
    }

    // Frame (drawn after the curves so they never cover it).
    cv.fill(left, top, right, top, FG);
    cv.fill(left, bottom, right, bottom, FG);
    cv.fill(left, top, left, bottom, FG);
    cv.fill(right, top, right, bottom, FG);

    let named: Vec<(usize, &str)> =
        clean.iter().enumerate().map(|(i, (n, _))| (i, *n)).filter(|(_, n)| !n.is_empty()).collect();
    if !named.is_empty() {
        cv.legend(&named, (left, top, right), s, lw);
    }
    if !any {
        let msg = "no data";
        cv.text(msg, left + (right - left - text_w(msg, s)) / 2, top + (bottom - top) / 2, s, MUTED);
    }
    Ok(cv.img)
}

/// Each series with its non-finite points dropped, and the range `(xmin, xmax, ymin, ymax)`
/// of what is left (`None`: no finite point at all).
#[allow(clippy::type_complexity)]
fn finite_series<'a>(
    series: &[(&'a str, &[(f64, f64)])],
) -> (Vec<(&'a str, Vec<(f64, f64)>)>, Option<(f64, f64, f64, f64)>) {
    let clean: Vec<(&str, Vec<(f64, f64)>)> = series
        .iter()
        .map(|(n, pts)| (*n, pts.iter().copied().filter(|(x, y)| x.is_finite() && y.is_finite()).collect()))
        .collect();
    let range = clean.iter().flat_map(|(_, p)| p.iter()).fold(None, |r, &(x, y)| {
        let (x0, x1, y0, y1) = r.unwrap_or((x, x, y, y));
        Some((x0.min(x), x1.max(x), y0.min(y), y1.max(y)))
    });
    (clean, range)
}

impl Canvas {
    /// The title centred at the top of a `w`-wide image; too wide, at the label scale `s`
    /// instead of `ts`, then cut with "..".
    fn title(&mut self, title: &str, w: i64, s: i64, ts: i64) {
        let ts = if text_w(title, ts) > w - 4 { s } else { ts };
        let fit = ((w - 4 + ts) / (6 * ts)).max(0) as usize;
        let t: String = if title.chars().count() > fit {
            let mut t: String = title.chars().take(fit.saturating_sub(2)).collect();
            t.push_str("..");
            t
        } else {
            title.to_string()
        };
        let tx = ((w - text_w(&t, ts)) / 2).max(2);
        self.text(&t, tx, 6 * s, ts, FG);
    }

    /// The legend box in the top right corner of the plot area `(left, top, right)`: a swatch
    /// of line width `lw` and the name of each `(series index, name)`; left out if it does not fit.
    fn legend(&mut self, named: &[(usize, &str)], (left, top, right): (i64, i64, i64), s: i64, lw: i64) {
        let row_h = GLYPH_H * s + 4 * s;
        let swatch = 14 * s;
        let inner_w = named.iter().map(|(_, n)| text_w(n, s)).max().unwrap_or(0) + swatch + 4 * s;
        let box_w = inner_w + 8 * s;
        let box_h = named.len() as i64 * row_h + 4 * s;
        let bx1 = right - 6 * s;
        let bx0 = bx1 - box_w;
        let by0 = top + 6 * s;
        if bx0 <= left {
            return;
        }
        self.fill(bx0, by0, bx1, by0 + box_h, BG);
        self.fill(bx0, by0, bx1, by0, MUTED);
        self.fill(bx0, by0 + box_h, bx1, by0 + box_h, MUTED);
        self.fill(bx0, by0, bx0, by0 + box_h, MUTED);
        self.fill(bx1, by0, bx1, by0 + box_h, MUTED);
        for (row, (i, name)) in named.iter().enumerate() {
            let c = Rgb(PALETTE[i % PALETTE.len()]);
            let y = by0 + 4 * s + row as i64 * row_h;
            let mid = y + GLYPH_H * s / 2;
            self.fill(bx0 + 4 * s, mid - lw / 2, bx0 + 4 * s + swatch, mid + (lw - 1) / 2, c);
            self.text(name, bx0 + 8 * s + swatch, y, s, FG);
        }
    }
}

// ---------------------------------------------------------------------------------------------
// 5×7 bitmap font: seven rows per glyph, bit 4 = leftmost column, plus an eighth descender row
// used by g, j, p, q and y (it hangs into the line gap).

fn glyph8(c: char) -> [u8; 8] {
    match c {
        'g' => [0x00, 0x00, 0x0F, 0x11, 0x11, 0x0F, 0x01, 0x0E],
        'j' => [0x02, 0x00, 0x06, 0x02, 0x02, 0x02, 0x12, 0x0C],
        'p' => [0x00, 0x00, 0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10],
        'q' => [0x00, 0x00, 0x0F, 0x11, 0x11, 0x0F, 0x01, 0x01],
        'y' => [0x00, 0x00, 0x11, 0x11, 0x11, 0x0F, 0x01, 0x0E],
        c => {
            let g = glyph(c);
            [g[0], g[1], g[2], g[3], g[4], g[5], g[6], 0]
        }
    }
}

fn glyph(c: char) -> [u8; 7] {
    match c {
        ' ' => [0, 0, 0, 0, 0, 0, 0],
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        'A' => [0x0E, 0x11, 0x11, 0x11, 0x1F, 0x11, 0x11],
        'B' => [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E],
        'C' => [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E],
        'D' => [0x1C, 0x12, 0x11, 0x11, 0x11, 0x12, 0x1C],
        'E' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F],
        'F' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10],
        'G' => [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F],
        'H' => [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'I' => [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
        'J' => [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C],
        'K' => [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11],
        'L' => [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F],
        'M' => [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11],
        'N' => [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11],
        'O' => [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'P' => [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10],
        'Q' => [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D],
        'R' => [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11],
        'S' => [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E],
        'T' => [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        'U' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'V' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04],
        'W' => [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A],
        'X' => [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11],
        'Y' => [0x11, 0x11, 0x11, 0x0A, 0x04, 0x04, 0x04],
        'Z' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F],
        'a' => [0x00, 0x00, 0x0E, 0x01, 0x0F, 0x11, 0x0F],
        'b' => [0x10, 0x10, 0x16, 0x19, 0x11, 0x11, 0x1E],
        'c' => [0x00, 0x00, 0x0E, 0x10, 0x10, 0x11, 0x0E],
        'd' => [0x01, 0x01, 0x0D, 0x13, 0x11, 0x11, 0x0F],
        'e' => [0x00, 0x00, 0x0E, 0x11, 0x1F, 0x10, 0x0E],
        'f' => [0x06, 0x09, 0x08, 0x1C, 0x08, 0x08, 0x08],
        'h' => [0x10, 0x10, 0x16, 0x19, 0x11, 0x11, 0x11],
        'i' => [0x04, 0x00, 0x0C, 0x04, 0x04, 0x04, 0x0E],
        'k' => [0x10, 0x10, 0x12, 0x14, 0x18, 0x14, 0x12],
        'l' => [0x0C, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
        'm' => [0x00, 0x00, 0x1A, 0x15, 0x15, 0x11, 0x11],
        'n' => [0x00, 0x00, 0x16, 0x19, 0x11, 0x11, 0x11],
        'o' => [0x00, 0x00, 0x0E, 0x11, 0x11, 0x11, 0x0E],
        'r' => [0x00, 0x00, 0x16, 0x19, 0x10, 0x10, 0x10],
        's' => [0x00, 0x00, 0x0E, 0x10, 0x0E, 0x01, 0x1E],
        't' => [0x08, 0x08, 0x1C, 0x08, 0x08, 0x09, 0x06],
        'u' => [0x00, 0x00, 0x11, 0x11, 0x11, 0x13, 0x0D],
        'v' => [0x00, 0x00, 0x11, 0x11, 0x11, 0x0A, 0x04],
        'w' => [0x00, 0x00, 0x11, 0x11, 0x15, 0x15, 0x0A],
        'x' => [0x00, 0x00, 0x11, 0x0A, 0x04, 0x0A, 0x11],
        'z' => [0x00, 0x00, 0x1F, 0x02, 0x04, 0x08, 0x1F],
        '.' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x0C, 0x0C],
        ',' => [0x00, 0x00, 0x00, 0x00, 0x0C, 0x04, 0x08],
        ':' => [0x00, 0x0C, 0x0C, 0x00, 0x0C, 0x0C, 0x00],
        ';' => [0x00, 0x0C, 0x0C, 0x00, 0x0C, 0x04, 0x08],
        '-' => [0x00, 0x00, 0x00, 0x1F, 0x00, 0x00, 0x00],
        '+' => [0x00, 0x04, 0x04, 0x1F, 0x04, 0x04, 0x00],
        '_' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x1F],
        '=' => [0x00, 0x00, 0x1F, 0x00, 0x1F, 0x00, 0x00],
        '/' => [0x00, 0x01, 0x02, 0x04, 0x08, 0x10, 0x00],
        '\\' => [0x00, 0x10, 0x08, 0x04, 0x02, 0x01, 0x00],
        '(' => [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02],
        ')' => [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08],
        '[' => [0x0E, 0x08, 0x08, 0x08, 0x08, 0x08, 0x0E],
        ']' => [0x0E, 0x02, 0x02, 0x02, 0x02, 0x02, 0x0E],
        '<' => [0x02, 0x04, 0x08, 0x10, 0x08, 0x04, 0x02],
        '>' => [0x08, 0x04, 0x02, 0x01, 0x02, 0x04, 0x08],
        '%' => [0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03],
        '#' => [0x0A, 0x0A, 0x1F, 0x0A, 0x1F, 0x0A, 0x0A],
        '*' => [0x00, 0x04, 0x15, 0x0E, 0x15, 0x04, 0x00],
        '!' => [0x04, 0x04, 0x04, 0x04, 0x00, 0x00, 0x04],
        '?' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x00, 0x04],
        '\'' => [0x0C, 0x04, 0x08, 0x00, 0x00, 0x00, 0x00],
        '"' => [0x0A, 0x0A, 0x0A, 0x00, 0x00, 0x00, 0x00],
        '|' => [0x04, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        '@' => [0x0E, 0x11, 0x01, 0x0D, 0x15, 0x15, 0x0E],
        '&' => [0x0C, 0x12, 0x14, 0x08, 0x15, 0x12, 0x0D],
        '^' => [0x04, 0x0A, 0x11, 0x00, 0x00, 0x00, 0x00],
        '~' => [0x00, 0x00, 0x08, 0x15, 0x02, 0x00, 0x00],
        _ => [0x1F, 0x11, 0x11, 0x11, 0x11, 0x11, 0x1F],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tick_labels() {
        assert_eq!(fmt_num(0.25, 0.05), "0.25");
        assert_eq!(fmt_num(150000.0, 50000.0), "150k");
        assert_eq!(fmt_num(2_500_000.0, 500_000.0), "2.5M");
        assert_eq!(fmt_num(3.0, 1.0), "3");
        assert_eq!(fmt_sci(1e-5), "1e-5");
        let ax = linear_axis(0.0, 1000.0, false, 6);
        assert_eq!(ax.ticks.first().map(|t| t.1.as_str()), Some("0"));
        assert_eq!(ax.ticks.last().map(|t| t.1.as_str()), Some("1000"));
        let lg = log_axis(0.01, 10.0);
        let labels: Vec<&str> = lg.ticks.iter().map(|t| t.1.as_str()).collect();
        assert!(labels.contains(&"0.01") && labels.contains(&"0.1") && labels.contains(&"1"));
    }
}
