//! The MP4 camera streams of LeRobot datasets, decoded without system libraries: the container
//! by `re_mp4`, AV1 (LeRobot's default, `libsvtav1`) by `rav1d` (the Rust port of dav1d), H.264
//! by `openh264` (Cisco's C++ decoder, compiled from the source the crate bundles). Other
//! codecs (HEVC, VP9) are refused by name. A panic inside any of them on a malformed file is
//! caught and reported as that file's error.
//!
//! An episode's stretch `[from, to)` of a file is decoded from the last key frame before it;
//! each decoded picture is placed at the episode frame whose timestamp lies within half a frame
//! of its presentation time. Pictures are 8-bit 4:2:0 YUV, converted to RGB with the BT.601
//! limited-range matrix (FFmpeg's and so PyAV's default for untagged video, which is what
//! LeRobot's encoder writes).

use std::collections::HashMap;
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use zima_core::observation::Image;

use super::super::DataError;
use super::VideoSegment;

/// An opened MP4 file: its parsed boxes and the video track's samples.
pub(crate) struct Mp4File {
    path: PathBuf,
    file: File,
    /// The file's size in bytes.
    len: u64,
    codec: Codec,
    /// The codec configuration record (`av1C` / `avcC`).
    config: Vec<u8>,
    samples: Vec<re_mp4::Sample>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Codec {
    Av1,
    H264,
}

/// Opened video files of one conversion, by path (a LeRobot video file holds many episodes).
#[derive(Default)]
pub(crate) struct Videos {
    open: HashMap<PathBuf, Mp4File>,
}

impl Videos {
    /// The frames of `seg` of `video` at the episode's `timestamps` (s from its start).
    pub(crate) fn segment(
        &mut self,
        video: &Path,
        seg: &VideoSegment,
        fps: f64,
        timestamps: &[f64],
    ) -> Result<Vec<Image>, DataError> {
        // the container parser and the decoders are third-party code fed with the file's
        // bytes: a panic in them on a malformed file is that file's error, not the reader's end
        let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            if !self.open.contains_key(video) {
                let f = Mp4File::open(video)?;
                self.open.insert(video.to_path_buf(), f);
            }
            let Some(f) = self.open.get_mut(video) else {
                return Err(DataError::invalid(video, "not open"));
            };
            f.segment(seg, fps, timestamps)
        }));
        run.unwrap_or_else(|_| {
            self.open.remove(video);
            Err(DataError::invalid(video, "the MP4 parser or video decoder failed on this file (malformed video)"))
        })
    }
}

impl Mp4File {
    fn open(path: &Path) -> Result<Mp4File, DataError> {
        let bad = |m: String| DataError::invalid(path, m);
        let file = File::open(path).map_err(|e| DataError::io(path, e))?;
        let size = file.metadata().map_err(|e| DataError::io(path, e))?.len();
        let mp4 = re_mp4::Mp4::read(BufReader::new(file.try_clone().map_err(|e| DataError::io(path, e))?), size)
            .map_err(|e| bad(format!("not a readable MP4 file: {e}")))?;
        let track = mp4
            .tracks()
            .values()
            .find(|t| t.kind == Some(re_mp4::TrackKind::Video))
            .ok_or_else(|| bad("no video track".into()))?;
        let codec_name = track.codec_string(&mp4).unwrap_or_default();
        let codec = if codec_name.starts_with("av01") {
            Codec::Av1
        } else if codec_name.starts_with("avc1") || codec_name.starts_with("avc3") {
            Codec::H264
        } else {
            return Err(bad(format!(
                "video codec '{codec_name}': zima decodes AV1 (LeRobot's default) and H.264; re-encode with `lerobot`'s vcodec=\"libsvtav1\""
            )));
        };
        let config = track.raw_codec_config(&mp4).ok_or_else(|| bad("no codec configuration record".into()))?;
        let mut samples = track.samples.clone();
        samples.sort_by_key(|s| s.decode_timestamp);
        Ok(Mp4File { path: path.to_path_buf(), file, len: size, codec, config, samples })
    }

    fn sample_bytes(&mut self, s: &re_mp4::Sample) -> Result<Vec<u8>, DataError> {
        // a sample must lie inside the file (a corrupt size would ask for any amount of memory)
        let inside = s.offset.checked_add(s.size).is_some_and(|end| end <= self.len);
        let size = usize::try_from(s.size).ok().filter(|_| inside).ok_or_else(|| {
            DataError::invalid(
                &self.path,
                format!("sample {} ({} bytes at {}) lies outside the file", s.id, s.size, s.offset),
            )
        })?;
        let mut buf = vec![0u8; size];
        self.file.seek(SeekFrom::Start(s.offset)).map_err(|e| DataError::io(&self.path, e))?;
        self.file.read_exact(&mut buf).map_err(|e| DataError::io(&self.path, e))?;
        Ok(buf)
    }

    fn segment(&mut self, seg: &VideoSegment, fps: f64, timestamps: &[f64]) -> Result<Vec<Image>, DataError> {
        let half = 0.5 / fps;
        let pts = |s: &re_mp4::Sample| s.composition_timestamp as f64 / s.timescale.max(1) as f64;
        // the samples (in decode order) shown inside the stretch, and the key frame before them
        let shown: Vec<usize> = (0..self.samples.len())
            .filter(|&i| {
                let t = pts(&self.samples[i]);
                t >= seg.from - half && t < seg.to - half
            })
            .collect();
        let (Some(&first), Some(&last)) = (shown.iter().min(), shown.iter().max()) else {
            return Err(DataError::invalid(
                &self.path,
                format!("no frame between {:.3} and {:.3} s", seg.from, seg.to),
            ));
        };
        let start = (0..=first).rev().find(|&i| self.samples[i].is_sync).unwrap_or(0);
        let run: Vec<re_mp4::Sample> = self.samples[start..=last].to_vec();
        let decoded = match self.codec {
            Codec::Av1 => self.decode_av1(&run)?,
            Codec::H264 => self.decode_h264(&run)?,
        };
        let mut slots: Vec<Option<Image>> = vec![None; timestamps.len()];
        for (t, img) in decoded {
            let t = t - seg.from;
            let k = timestamps.partition_point(|&s| s < t - half);
            if k < timestamps.len() && (timestamps[k] - t).abs() <= half {
                slots[k] = Some(img);
            }
        }
        let missing: Vec<usize> = slots.iter().enumerate().filter(|(_, s)| s.is_none()).map(|(i, _)| i).collect();
        if let Some(m) = missing.first() {
            return Err(DataError::invalid(
                &self.path,
                format!(
                    "{} of the episode's {} frames are not in the video between {:.3} and {:.3} s (first: frame {m})",
                    missing.len(),
                    timestamps.len(),
                    seg.from,
                    seg.to
                ),
            ));
        }
        Ok(slots.into_iter().flatten().collect())
    }

    /// Decodes `run` (decode order, from a key frame): `(presentation time s, picture)`.
    fn decode_av1(&mut self, run: &[re_mp4::Sample]) -> Result<Vec<(f64, Image)>, DataError> {
        let mut dec = av1::Decoder::new().map_err(|e| DataError::invalid(&self.path, e))?;
        let mut out = Vec::new();
        for s in run {
            let bytes = self.sample_bytes(s)?;
            let t = s.composition_timestamp as f64 / s.timescale.max(1) as f64;
            dec.send(&bytes, s.composition_timestamp, |pts, img| out.push((pts, img)))
                .map_err(|e| DataError::invalid(&self.path, format!("AV1 sample at {t:.3} s: {e}")))?;
        }
        dec.drain(|pts, img| out.push((pts, img))).map_err(|e| DataError::invalid(&self.path, format!("AV1: {e}")))?;
        let scale = run.first().map(|s| s.timescale.max(1)).unwrap_or(1) as f64;
        Ok(out.into_iter().map(|(pts, img)| (pts as f64 / scale, img)).collect())
    }

    /// Decodes `run` (decode order, from a key frame): `(presentation time s, picture)`. The
    /// decoder returns pictures in presentation order, so the `i`-th picture is the `i`-th
    /// earliest presentation time of the samples decoded.
    fn decode_h264(&mut self, run: &[re_mp4::Sample]) -> Result<Vec<(f64, Image)>, DataError> {
        use openh264::formats::YUVSource;
        let (length_size, mut prefix) =
            avcc_parameter_sets(&self.config).map_err(|e| DataError::invalid(&self.path, e))?;
        // no flush after each picture (OpenH264 then errs on streams with reordering): the
        // pictures still held come out with `flush_remaining` at the end
        let config = openh264::decoder::DecoderConfig::new().flush_after_decode(openh264::decoder::Flush::NoFlush);
        let mut dec = openh264::decoder::Decoder::with_api_config(openh264::OpenH264API::from_source(), config)
            .map_err(|e| DataError::invalid(&self.path, format!("H.264 decoder: {e}")))?;
        let mut pictures = Vec::new();
        let to_image = |y: &dyn YUVSource| -> Image {
            let (w, h) = y.dimensions();
            let (sy, su, sv) = y.strides();
            yuv420_to_rgb(w, h, y.y(), sy, y.u(), su, y.v(), sv)
        };
        for s in run {
            let bytes = self.sample_bytes(s)?;
            let mut annexb = std::mem::take(&mut prefix);
            avcc_to_annexb(&bytes, length_size, &mut annexb).map_err(|e| DataError::invalid(&self.path, e))?;
            match dec.decode(&annexb) {
                Ok(Some(yuv)) => pictures.push(to_image(&yuv)),
                Ok(None) => {}
                Err(e) => return Err(DataError::invalid(&self.path, format!("H.264 sample {}: {e}", s.id))),
            }
        }
        for yuv in dec.flush_remaining().map_err(|e| DataError::invalid(&self.path, format!("H.264: {e}")))? {
            pictures.push(to_image(&yuv));
        }
        let mut times: Vec<f64> =
            run.iter().map(|s| s.composition_timestamp as f64 / s.timescale.max(1) as f64).collect();
        times.sort_by(f64::total_cmp);
        if pictures.len() != times.len() {
            return Err(DataError::invalid(
                &self.path,
                format!("H.264: {} pictures from {} samples", pictures.len(), times.len()),
            ));
        }
        Ok(times.into_iter().zip(pictures).collect())
    }
}

/// The NAL length size and the SPS/PPS (Annex B, with start codes) of an `avcC` record.
fn avcc_parameter_sets(c: &[u8]) -> Result<(usize, Vec<u8>), String> {
    let bad = || "malformed avcC record".to_string();
    if c.len() < 7 || c[0] != 1 {
        return Err(bad());
    }
    let length_size = (c[4] & 3) as usize + 1;
    let mut out = Vec::new();
    let mut at = 5;
    for kind in 0..2 {
        let count = if kind == 0 {
            (*c.get(at).ok_or_else(bad)? & 0x1f) as usize
        } else {
            *c.get(at).ok_or_else(bad)? as usize
        };
        at += 1;
        for _ in 0..count {
            let len = u16::from_be_bytes([*c.get(at).ok_or_else(bad)?, *c.get(at + 1).ok_or_else(bad)?]) as usize;
            at += 2;
            out.extend_from_slice(&[0, 0, 0, 1]);
            out.extend_from_slice(c.get(at..at + len).ok_or_else(bad)?);
            at += len;
        }
    }
    Ok((length_size, out))
}

/// Appends the length-prefixed NAL units of an MP4 sample to `out` with Annex B start codes.
fn avcc_to_annexb(sample: &[u8], length_size: usize, out: &mut Vec<u8>) -> Result<(), String> {
    let mut at = 0;
    while at < sample.len() {
        let head = sample.get(at..at + length_size).ok_or("a truncated NAL length")?;
        let len = head.iter().fold(0usize, |a, &b| (a << 8) | b as usize);
        at += length_size;
        let nal = sample.get(at..at + len).ok_or("a NAL unit past the sample's end")?;
        out.extend_from_slice(&[0, 0, 0, 1]);
        out.extend_from_slice(nal);
        at += len;
    }
    Ok(())
}

/// 8-bit 4:2:0 YUV (BT.601, limited range) → RGB.
#[allow(clippy::too_many_arguments)]
fn yuv420_to_rgb(w: usize, h: usize, y: &[u8], sy: usize, u: &[u8], su: usize, v: &[u8], sv: usize) -> Image {
    let mut data = vec![0u8; w * h * 3];
    for r in 0..h {
        for c in 0..w {
            let yy = (y.get(r * sy + c).copied().unwrap_or(16) as i32 - 16) * 298;
            let uu = u.get((r / 2) * su + c / 2).copied().unwrap_or(128) as i32 - 128;
            let vv = v.get((r / 2) * sv + c / 2).copied().unwrap_or(128) as i32 - 128;
            let px = &mut data[(r * w + c) * 3..(r * w + c) * 3 + 3];
            px[0] = ((yy + 409 * vv + 128) >> 8).clamp(0, 255) as u8;
            px[1] = ((yy - 100 * uu - 208 * vv + 128) >> 8).clamp(0, 255) as u8;
            px[2] = ((yy + 516 * uu + 128) >> 8).clamp(0, 255) as u8;
        }
    }
    Image { width: w, height: h, data }
}

/// A safe wrapper of rav1d's C API: one decoder, single-threaded.
mod av1 {
    use rav1d::include::dav1d::data::Dav1dData;
    use rav1d::include::dav1d::dav1d::{Dav1dContext, Dav1dSettings};
    use rav1d::include::dav1d::headers::DAV1D_PIXEL_LAYOUT_I420;
    use rav1d::include::dav1d::picture::Dav1dPicture;
    use rav1d::src::lib::{
        dav1d_close, dav1d_data_create, dav1d_data_unref, dav1d_default_settings, dav1d_get_picture, dav1d_open,
        dav1d_picture_unref, dav1d_send_data,
    };
    use std::mem::MaybeUninit;
    use std::ptr::NonNull;
    use zima_core::observation::Image;

    const EAGAIN: i32 = -(libc::EAGAIN);

    pub(super) struct Decoder {
        ctx: Option<Dav1dContext>,
    }

    impl Drop for Decoder {
        fn drop(&mut self) {
            // SAFETY: `ctx` came from `dav1d_open` and is closed only here, once.
            unsafe { dav1d_close(NonNull::new(&mut self.ctx)) };
        }
    }

    impl Decoder {
        pub(super) fn new() -> Result<Decoder, String> {
            let mut s = MaybeUninit::<Dav1dSettings>::uninit();
            // SAFETY: `dav1d_default_settings` writes every field of the settings it is given.
            let mut s = unsafe {
                dav1d_default_settings(NonNull::new_unchecked(s.as_mut_ptr()));
                s.assume_init()
            };
            s.n_threads = 1;
            s.max_frame_delay = 1;
            let mut ctx: Option<Dav1dContext> = None;
            // SAFETY: both pointers are valid for the call; `dav1d_open` writes `ctx`.
            let r = unsafe { dav1d_open(NonNull::new(&mut ctx), NonNull::new(&mut s)) };
            if r.0 < 0 || ctx.is_none() {
                return Err(format!("AV1 decoder: error {}", r.0));
            }
            Ok(Decoder { ctx })
        }

        /// Sends one sample (`pts` travels with it) and hands every picture that is ready to
        /// `emit`.
        pub(super) fn send(&mut self, bytes: &[u8], pts: i64, mut emit: impl FnMut(i64, Image)) -> Result<(), String> {
            let mut data = Dav1dData::default();
            // SAFETY: `data` is valid to write; the returned buffer has `bytes.len()` bytes.
            let buf = unsafe { dav1d_data_create(NonNull::new(&mut data), bytes.len()) };
            if buf.is_null() {
                return Err("out of memory".into());
            }
            // SAFETY: `buf` points at `bytes.len()` writable bytes owned by `data`.
            unsafe { std::ptr::copy_nonoverlapping(bytes.as_ptr(), buf, bytes.len()) };
            data.m.timestamp = pts;
            while data.sz > 0 {
                // SAFETY: `ctx` is open; `data` is a valid `Dav1dData` from `dav1d_data_create`.
                let r = unsafe { dav1d_send_data(self.ctx, NonNull::new(&mut data)) };
                if r.0 < 0 && r.0 != EAGAIN {
                    // SAFETY: `data` is still ours to release.
                    unsafe { dav1d_data_unref(NonNull::new(&mut data)) };
                    return Err(format!("error {}", r.0));
                }
                self.pictures(&mut emit)?;
            }
            Ok(())
        }

        /// Hands every picture still inside the decoder to `emit`.
        pub(super) fn drain(&mut self, mut emit: impl FnMut(i64, Image)) -> Result<(), String> {
            self.pictures(&mut emit)
        }

        fn pictures(&mut self, emit: &mut impl FnMut(i64, Image)) -> Result<(), String> {
            loop {
                let mut pic = MaybeUninit::<Dav1dPicture>::zeroed();
                // SAFETY: `ctx` is open; `pic` is valid to write (every field of a zeroed
                // picture is a valid value: `None` pointers and zero numbers).
                let r = unsafe { dav1d_get_picture(self.ctx, NonNull::new(pic.as_mut_ptr())) };
                // SAFETY: `dav1d_get_picture` wrote the picture (a default one on error).
                let mut pic = unsafe { pic.assume_init() };
                if r.0 == EAGAIN {
                    return Ok(());
                }
                if r.0 < 0 {
                    return Err(format!("error {}", r.0));
                }
                let image = to_rgb(&pic);
                let pts = pic.m.timestamp;
                // SAFETY: `pic` holds a reference from `dav1d_get_picture`, released once here.
                unsafe { dav1d_picture_unref(NonNull::new(&mut pic)) };
                emit(pts, image?);
            }
        }
    }

    fn to_rgb(pic: &Dav1dPicture) -> Result<Image, String> {
        let (w, h) = (pic.p.w.max(0) as usize, pic.p.h.max(0) as usize);
        if w == 0 || h == 0 {
            return Err(format!("a {w}x{h} picture"));
        }
        if pic.p.bpc != 8 || pic.p.layout != DAV1D_PIXEL_LAYOUT_I420 {
            return Err(format!("{}-bit pictures in layout {}: zima reads 8-bit 4:2:0 video", pic.p.bpc, pic.p.layout));
        }
        let (Some(y), Some(u), Some(v)) = (pic.data[0], pic.data[1], pic.data[2]) else {
            return Err("a picture without planes".into());
        };
        let (sy, suv) = (pic.stride[0].max(0) as usize, pic.stride[1].max(0) as usize);
        if sy < w || suv < w.div_ceil(2) {
            return Err(format!("strides {sy}/{suv} below the picture's width {w}"));
        }
        let (ch, cw) = (h.div_ceil(2), w.div_ceil(2));
        // SAFETY: dav1d's planes hold `h` rows of `stride[0]` bytes (luma) and `ceil(h/2)` rows
        // of `stride[1]` bytes (each chroma plane of a 4:2:0 picture), alive while `pic` is.
        let (y, u, v) = unsafe {
            (
                std::slice::from_raw_parts(y.as_ptr() as *const u8, sy * (h - 1) + w),
                std::slice::from_raw_parts(u.as_ptr() as *const u8, suv * (ch - 1) + cw),
                std::slice::from_raw_parts(v.as_ptr() as *const u8, suv * (ch - 1) + cw),
            )
        };
        Ok(super::yuv420_to_rgb(w, h, y, sy, u, suv, v, suv))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn avcc_records_and_samples_become_annex_b() {
        // version 1, profile/compat/level, 4-byte lengths, one SPS (2 bytes), one PPS (1 byte)
        let rec = [1, 0x64, 0, 0x1f, 0xff, 0xe1, 0, 2, 0x67, 0xaa, 1, 0, 1, 0x68];
        let (n, ps) = avcc_parameter_sets(&rec).expect("record");
        assert_eq!(n, 4);
        assert_eq!(ps, [0, 0, 0, 1, 0x67, 0xaa, 0, 0, 0, 1, 0x68]);
        let mut out = Vec::new();
        avcc_to_annexb(&[0, 0, 0, 2, 0x65, 1, 0, 0, 0, 1, 0x41], 4, &mut out).expect("sample");
        assert_eq!(out, [0, 0, 0, 1, 0x65, 1, 0, 0, 0, 1, 0x41]);
        assert!(avcc_to_annexb(&[0, 0, 0, 9, 1], 4, &mut out).is_err());
        assert!(avcc_parameter_sets(&[1, 2]).is_err());
    }

    #[test]
    fn bt601_limited_range_maps_black_white_and_red() {
        let px = |y: u8, u: u8, v: u8| yuv420_to_rgb(1, 1, &[y], 1, &[u], 1, &[v], 1).data;
        assert_eq!(px(16, 128, 128), [0, 0, 0]);
        assert_eq!(px(235, 128, 128), [255, 255, 255]);
        let red = px(81, 90, 240);
        assert!(red[0] > 250 && red[1] < 5 && red[2] < 5, "{red:?}");
    }
}
