//! Clip sampling, augmentation, canvas packing and prefetching over a synthetic MCAP dataset
//! whose values encode their own timestamps.
//!
//! The file (`write_dataset`) holds three episodes of a two-camera arm:
//! - `front` (exterior_1, 16×12 rgb8) at 10 Hz, frame f at `start + 10 ms + f·100 ms`, pixel
//!   `(16x, 16y, f)`; `wrist` (wrist, 8×8) 3 ms after each front frame, uniform `(200, f, 100)`;
//! - joint states `j1, j2` every 20 ms from the start, positions `(ms, −ms)` with `ms` the log
//!   time in ms since `T0`; actions every 20 ms from `start + 5 ms`, values `(ms, 2·ms, 3)`;
//! - `long`: 100 frames, instructions "first task" at 0 and "second task" at 4050 ms;
//!   `short`: 20 frames, no instruction; `mid`: 60 frames, "third task" at 0 and "fourth task"
//!   at 2010 ms, exactly the time of its frame 20 (which belongs to the second segment).

mod common;

use common::{tempdir, MS, T0};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use zima_core::observation::{CameraRole, Image, Timestamp, ViewMask};
use zima_train::data::ros2::{Float64MultiArray, Header, JointState, RosImage, RosString, Time};
use zima_train::data::{
    load_episodes, load_video_episodes, AugmentConfig, ClipError, ClipSampler, ClipSpec, CropBox, Dataset, Episode,
    EpisodeWriter, JitterConfig, PackedClip, Prefetcher, TopicMap, WriterOptions,
};

const FW: usize = 16;
const FH: usize = 12;

struct EpDef {
    id: &'static str,
    start_ms: u64,
    frames: usize,
    instructions: &'static [(u64, &'static str)],
}

const EPISODES: [EpDef; 3] = [
    EpDef { id: "long", start_ms: 0, frames: 100, instructions: &[(0, "first task"), (4050, "second task")] },
    EpDef { id: "short", start_ms: 20_000, frames: 20, instructions: &[] },
    EpDef { id: "mid", start_ms: 30_000, frames: 60, instructions: &[(0, "third task"), (2010, "fourth task")] },
];

fn front_image(f: usize) -> Image {
    let mut data = Vec::with_capacity(FW * FH * 3);
    for y in 0..FH {
        for x in 0..FW {
            data.extend_from_slice(&[(16 * x) as u8, (16 * y) as u8, f as u8]);
        }
    }
    Image { width: FW, height: FH, data }
}

fn wrist_image(f: usize) -> Image {
    Image::filled(8, 8, [200, f as u8, 100])
}

fn rel_ms(t: u64) -> f64 {
    (t - T0) as f64 / MS as f64
}

enum Msg {
    Instr(String),
    Joint(JointState),
    Action(Float64MultiArray),
    Front(Image),
    Wrist(Image),
    Raw(RosImage),
}

fn topics() -> TopicMap {
    TopicMap::default().with_camera("front", CameraRole::Exterior1).with_camera("wrist", CameraRole::Wrist)
}

/// Writes the episodes; `bogus_front` writes front frames with an unsupported encoding.
fn write_dataset(path: &Path, episodes: &[EpDef], video_only: bool, bogus_front: bool) {
    let opts = WriterOptions { chunk_size: 64 * 1024, ..Default::default() };
    let mut w = EpisodeWriter::create(path, "/episode", opts).expect("create");
    for ep in episodes {
        let s = T0 + ep.start_ms * MS;
        w.begin_episode(ep.id, "test_arm", s).expect("begin");
        let mut msgs: Vec<(u64, Msg)> = Vec::new();
        for (off, text) in ep.instructions {
            msgs.push((s + off * MS, Msg::Instr(text.to_string())));
        }
        let dur = ep.frames as u64 * 100 * MS;
        if !video_only {
            for k in 0..ep.frames as u64 * 5 {
                let t = s + k * 20 * MS;
                let ms = rel_ms(t);
                msgs.push((
                    t,
                    Msg::Joint(JointState {
                        name: vec!["j1".into(), "j2".into()],
                        position: vec![ms, -ms],
                        ..Default::default()
                    }),
                ));
                let t = t + 5 * MS;
                let ms = rel_ms(t);
                msgs.push((t, Msg::Action(Float64MultiArray { data: vec![ms, 2.0 * ms, 3.0], ..Default::default() })));
            }
        }
        for f in 0..ep.frames {
            let t = s + 10 * MS + f as u64 * 100 * MS;
            if bogus_front {
                let img = front_image(f);
                msgs.push((
                    t,
                    Msg::Raw(RosImage {
                        header: Header { stamp: Time::from_nanos(t), frame_id: "front".into() },
                        height: FH as u32,
                        width: FW as u32,
                        encoding: "bogus16".into(),
                        is_bigendian: 0,
                        step: (FW * 3) as u32,
                        data: img.data,
                    }),
                ));
            } else {
                msgs.push((t, Msg::Front(front_image(f))));
            }
            if !video_only {
                msgs.push((t + 3 * MS, Msg::Wrist(wrist_image(f))));
            }
        }
        msgs.sort_by_key(|m| m.0);
        for (t, m) in msgs {
            match m {
                Msg::Instr(data) => w.write("/instruction", t, &RosString { data }),
                Msg::Joint(j) => w.write("/joint_states", t, &j),
                Msg::Action(a) => w.write("/action", t, &a),
                Msg::Front(img) => w.write_rgb_image("/front/image_raw", t, "front", &img),
                Msg::Wrist(img) => w.write_rgb_image("/wrist/image_raw", t, "wrist", &img),
                Msg::Raw(img) => w.write("/front/image_raw", t, &img),
            }
            .expect("write");
        }
        w.end_episode(s + dur).expect("end");
    }
    w.finish().expect("finish");
}

fn dataset_file(name: &str) -> PathBuf {
    let dir = tempdir(name);
    let p = dir.join("clips.mcap");
    write_dataset(&p, &EPISODES, false, false);
    p
}

fn load(path: &Path) -> Vec<Episode> {
    let set = load_episodes(path, &topics()).expect("load");
    assert_eq!(set.episodes.len(), 3);
    set.episodes
}

fn spec(chunks: usize, stride: usize) -> ClipSpec {
    ClipSpec {
        chunks,
        frames_per_chunk: 8,
        horizon: 24,
        frame_stride: stride,
        view: [FH, FW],
        pad_value: -1.0,
        tail: 0,
    }
}

fn to_unit(u8v: f64) -> f32 {
    (u8v / 255.0 * 2.0 - 1.0) as f32
}

fn close(a: f32, b: f32) -> bool {
    (a - b).abs() < 1e-5
}

#[test]
fn types_are_thread_safe() {
    fn send_sync<T: Send + Sync>() {}
    send_sync::<ClipSampler>();
    send_sync::<PackedClip>();
    fn send<T: Send>() {}
    send::<Prefetcher>();
    send::<ClipError>();
}

#[test]
fn clip_frames_states_and_actions() {
    let path = dataset_file("clips-basic");
    let eps = load(&path);
    let sampler =
        ClipSampler::new(vec![Dataset::new("arm", "test_arm", 1.0, eps)], spec(4, 1), AugmentConfig::disabled(), 7)
            .expect("sampler");
    // `short` (20 frames) cannot hold 33: skipped, named with its reason.
    assert_eq!(sampler.skipped().len(), 1, "{:?}", sampler.skipped());
    let sk = &sampler.skipped()[0];
    assert_eq!(sk.episode, "short");
    assert!(sk.reason.contains("20 frames") && sk.reason.contains("33"), "{}", sk.reason);
    assert_eq!(sk.path, path);
    // long: segment 1 starts 1..=8, segment 2 starts 41..=67; mid: segment 2 starts 20..=27.
    assert_eq!(sampler.valid_starts(0), 8 + 27 + 8);
    assert_eq!(sampler.action_dim(0), 3);
    let frame_len = 3 * 3 * FH * FW;
    for index in 0..40u64 {
        let loc = sampler.locate(index);
        let ep = sampler.episode(&loc).expect("episode");
        assert_ne!(ep.id, "short");
        let c = sampler.sample_packed(index).expect("clip");
        assert_eq!(c.index, index);
        assert_eq!((c.num_frames, c.frames.len()), (33, 33 * frame_len));
        assert_eq!(c.view_mask, ViewMask([true, false, true]));
        assert_eq!(c.dataset, "arm");
        assert_eq!(c.embodiment, "test_arm");
        assert_eq!(c.episode, ep.id);
        assert_eq!(c.start, loc.start);
        assert!(c.augment.jitter.is_identity() && c.augment.crops == vec![CropBox::FULL; 2]);
        let def = EPISODES.iter().find(|d| d.id == ep.id).expect("def");
        let s = T0 + def.start_ms * MS;
        for j in 0..33 {
            let f = loc.start + j;
            // Frame order and times on the reference camera.
            assert_eq!(loc.frames[0][j], f);
            assert_eq!(c.frame_times[j], Timestamp(s + 10 * MS + f as u64 * 100 * MS));
            // The wrist frame shown is the last one at or before: 3 ms late, so the previous one.
            assert_eq!(loc.frames[1][j], f - 1);
            assert!(close(c.at(j, 2, 0, 0), to_unit(f as f64)), "front B of frame {j}");
            assert!(close(c.at(j, 2, 5, 7), to_unit(f as f64)));
            assert!(close(c.at(j, 0, 3, 5), to_unit(80.0)), "front R encodes x");
            assert!(close(c.at(j, 1, 3, 5), to_unit(48.0)), "front G encodes y");
            assert!(close(c.at(j, 1, 2 * FH + 4, 9), to_unit((f - 1) as f64)), "wrist G = wrist frame");
            assert!(close(c.at(j, 0, 2 * FH + 4, 9), to_unit(200.0)));
            assert_eq!(c.at(j, 0, FH + 3, 3), -1.0, "padded row");
        }
        // States at frames 0, 8, …, 32: last joint sample (every 20 ms) at or before.
        let states = c.states.as_ref().expect("states");
        assert_eq!(states.len(), 5);
        assert_eq!(loc.state_times.len(), 5);
        for (k, st) in states.iter().enumerate() {
            assert_eq!(loc.state_times[k], c.frame_times[8 * k]);
            let tq = rel_ms(loc.state_times[k].0);
            assert!(st[0] <= tq + 1e-9 && st[0] > tq - 20.0, "state {k}: {} for time {tq}", st[0]);
            assert_eq!(st[1], -st[0]);
        }
        // Actions: 24 query times from the first to the last frame, last action at or before.
        let a = c.actions.as_ref().expect("actions");
        assert_eq!((a.dim, a.horizon(), c.action_dim), (3, 24, 3));
        assert_eq!(loc.action_times[0], c.frame_times[0]);
        assert_eq!(loc.action_times[23], c.frame_times[32]);
        let step = (c.frame_times[32].0 - c.frame_times[0].0) as f64 / 23.0;
        for h in 0..24 {
            let tq = loc.action_times[h].0;
            assert!(((tq - c.frame_times[0].0) as f64 - step * h as f64).abs() <= 1.0, "evenly spaced");
            let v = a.step(h);
            let tq = rel_ms(tq);
            assert!(v[0] <= tq + 1e-9 && v[0] > tq - 20.0, "action {h}: {} for time {tq}", v[0]);
            assert_eq!((v[1], v[2]), (2.0 * v[0], 3.0));
        }
        let expect = if ep.id == "mid" {
            "fourth task"
        } else if loc.start <= 8 {
            "first task"
        } else {
            "second task"
        };
        assert_eq!(c.instruction, expect);
    }
}

#[test]
fn a_tail_lets_every_frame_of_the_last_segment_start_a_clip_and_holds_the_end() {
    let path = dataset_file("clips-tail");
    let eps = load(&path);
    let tailed = ClipSpec { tail: 32, ..spec(4, 1) };
    let sampler =
        ClipSampler::new(vec![Dataset::new("arm", "test_arm", 1.0, eps)], tailed, AugmentConfig::disabled(), 3)
            .expect("sampler");
    // long: segment 1 (not the last) starts 1..=8 as without a tail, segment 2 starts 41..=99;
    // short (20 frames) is usable: 1..=19 (its frame 0 precedes the first wrist frame); mid:
    // segment 2 starts 20..=59
    assert!(sampler.skipped().is_empty(), "{:?}", sampler.skipped());
    assert_eq!(sampler.valid_starts(0), 8 + 59 + 19 + 40);
    let mut seen_last = false;
    for index in 0..2000u64 {
        let loc = sampler.locate(index);
        let ep = sampler.episode(&loc).expect("episode");
        let n = ep.cameras[0].stamps.len();
        assert!(loc.start < n);
        if loc.start + 32 < n {
            continue;
        }
        let def = EPISODES.iter().find(|d| d.id == ep.id).expect("def");
        let s = T0 + def.start_ms * MS;
        let c = sampler.sample_packed(index).expect("clip");
        for j in 0..33 {
            let f = loc.start + j;
            // frames past the end repeat the last one, at times 100 ms apart as the camera's
            assert_eq!(loc.frames[0][j], f.min(n - 1));
            assert_eq!(c.frame_times[j], Timestamp(s + 10 * MS + f as u64 * 100 * MS));
            assert!(close(c.at(j, 2, 0, 0), to_unit(f.min(n - 1) as f64)), "front B of frame {j}");
        }
        // the chunk keeps its nominal spacing; actions past the last one hold it
        let a = c.actions.as_ref().expect("actions");
        let last = rel_ms(ep.actions.stamps.last().expect("actions").0);
        for h in 0..24 {
            let tq = rel_ms(loc.action_times[h].0);
            let want = tq.min(last);
            assert!(a.step(h)[0] <= want + 1e-9 && a.step(h)[0] > want - 20.0, "action {h}: {} at {tq}", a.step(h)[0]);
        }
        let states = c.states.as_ref().expect("states");
        assert!(states[4][0] <= rel_ms(ep.joints.stamps.last().expect("joints").0) + 1e-9);
        seen_last |= loc.start == n - 1;
    }
    assert!(seen_last, "no clip started on an episode's last frame");
    // a tail as long as the clip would start clips after the episode
    let bad = ClipSpec { tail: 33, ..spec(4, 1) };
    let eps = load(&path);
    assert!(
        ClipSampler::new(vec![Dataset::new("arm", "test_arm", 1.0, eps)], bad, AugmentConfig::disabled(), 3).is_err()
    );
}

#[test]
fn stride_and_state_order() {
    let path = dataset_file("clips-stride");
    let ds = Dataset::new("arm", "test_arm", 1.0, load(&path)).with_state_names(vec!["j2".into(), "j1".into()]);
    let sampler = ClipSampler::new(vec![ds], spec(2, 2), AugmentConfig::disabled(), 3).expect("sampler");
    for index in 0..20 {
        let loc = sampler.locate(index);
        assert_eq!(loc.frames[0], (0..17).map(|j| loc.start + 2 * j).collect::<Vec<_>>());
        let c = sampler.sample_packed(index).expect("clip");
        assert!(close(c.at(16, 2, 0, 0), to_unit((loc.start + 32) as f64)));
        let states = c.states.expect("states");
        assert_eq!(states.len(), 3);
        for (k, s) in states.iter().enumerate() {
            assert_eq!(loc.state_times[k], loc.frame_times[8 * k]);
            assert!(s[0] < 0.0 && s[1] == -s[0], "reordered: j2 first");
        }
    }
    let missing = Dataset::new("arm", "test_arm", 1.0, load(&path)).with_state_names(vec!["j9".into()]);
    let err = ClipSampler::new(vec![missing], spec(2, 1), AugmentConfig::disabled(), 3).expect_err("missing joint");
    assert!(matches!(err, ClipError::Episode { .. }) && err.to_string().contains("j9"), "{err}");
}

/// The instruction segment containing `t` (index), with the last segment closed at the end.
fn segment_of(ep: &Episode, t: Timestamp) -> Option<usize> {
    if ep.instructions.is_empty() {
        return Some(usize::MAX);
    }
    ep.instructions.iter().position(|i| {
        let (a, b) = i.span.expect("span");
        a <= t && (t < b || (b == ep.end && t == b))
    })
}

#[test]
fn clips_never_cross_segments_and_cover_every_valid_start() {
    let path = dataset_file("clips-segments");
    let eps = load(&path);
    let sampler = ClipSampler::new(
        vec![Dataset::new("arm", "test_arm", 1.0, eps.clone())],
        spec(2, 1),
        AugmentConfig::disabled(),
        11,
    )
    .expect("sampler");
    assert!(sampler.skipped().is_empty());
    // Independent enumeration of the valid starts.
    let mut expected = BTreeSet::new();
    for (e, ep) in eps.iter().enumerate() {
        let st = &ep.cameras[0].stamps;
        let wrist0 = ep.cameras[1].stamps[0];
        for start in 0..st.len() {
            if start + 16 >= st.len() || st[start] < wrist0 || st[start] < ep.actions.stamps[0] {
                continue;
            }
            let (a, b) = (segment_of(ep, st[start]), segment_of(ep, st[start + 16]));
            if a.is_some() && a == b {
                expected.insert((e, start));
            }
        }
    }
    assert_eq!(expected.len() as u64, sampler.valid_starts(0));
    let mut seen = BTreeSet::new();
    let mut per_instruction: BTreeMap<String, usize> = BTreeMap::new();
    for index in 0..3000 {
        let loc = sampler.locate(index);
        let ep = &eps[loc.episode];
        let (first, last) = (loc.frame_times[0], loc.frame_times[16]);
        let seg = segment_of(ep, first);
        assert!(seg.is_some(), "clip {index} starts outside every segment");
        assert_eq!(seg, segment_of(ep, last), "clip {index} of '{}' crosses a segment boundary", ep.id);
        assert!(loc.segment.0 <= first && last <= loc.segment.1);
        let text = ep.instruction_at(first).map(|i| i.text.clone()).unwrap_or_default();
        assert_eq!(loc.instruction, text);
        assert!(expected.contains(&(loc.episode, loc.start)), "invalid start {loc:?}");
        seen.insert((loc.episode, loc.start));
        *per_instruction.entry(loc.instruction.clone()).or_default() += 1;
    }
    assert_eq!(seen, expected, "every valid start is drawn");
    for t in ["first task", "second task", "third task", "fourth task", ""] {
        assert!(per_instruction.get(t).copied().unwrap_or(0) > 0, "{t:?} never sampled");
    }
}

#[test]
fn dataset_mixing_follows_weights() {
    let path = dataset_file("clips-mixing");
    let eps = load(&path);
    let datasets = vec![
        Dataset::new("a", "test_arm", 1.0, eps.clone()),
        Dataset::new("b", "test_arm", 3.0, eps.clone()),
        Dataset::new("never", "test_arm", 0.0, eps),
    ];
    let sampler = ClipSampler::new(datasets, spec(2, 1), AugmentConfig::disabled(), 5).expect("sampler");
    let mut counts = [0usize; 3];
    let n = 2000;
    for index in 0..n {
        counts[sampler.locate(index).dataset] += 1;
    }
    assert_eq!(counts[2], 0);
    let expect = [n as f64 * 0.25, n as f64 * 0.75];
    let chi2: f64 = (0..2).map(|i| (counts[i] as f64 - expect[i]).powi(2) / expect[i]).sum();
    // 1 degree of freedom: p = 0.001 at 10.83.
    assert!(chi2 < 10.83, "counts {counts:?}, chi² {chi2}");
}

fn augmented(crop: (f64, f64), jitter: JitterConfig) -> AugmentConfig {
    AugmentConfig { enabled: true, crop_scale: crop, jitter }
}

#[test]
fn determinism_and_prefetch_order() {
    let path = dataset_file("clips-determinism");
    let eps = load(&path);
    let make = |seed| {
        Arc::new(
            ClipSampler::new(
                vec![Dataset::new("arm", "test_arm", 1.0, eps.clone())],
                spec(2, 1),
                AugmentConfig::default(),
                seed,
            )
            .expect("sampler"),
        )
    };
    let s = make(42);
    let a = s.sample_packed(17).expect("clip");
    assert_eq!(a, s.sample_packed(17).expect("clip"), "same index, same clip");
    assert_eq!(a, make(42).sample_packed(17).expect("clip"), "same seed, same clip");
    assert!(!a.augment.jitter.is_identity());
    let other = make(43);
    assert!((0..5).any(|i| other.locate(i) != s.locate(i)), "another seed draws other clips");
    // Augmentation has its own stream: the clip choice does not depend on it.
    let plain = ClipSampler::new(
        vec![Dataset::new("arm", "test_arm", 1.0, eps.clone())],
        spec(2, 1),
        AugmentConfig::disabled(),
        42,
    )
    .expect("sampler");
    assert_eq!(plain.locate(17), s.locate(17));

    let sequential: Vec<PackedClip> = (10..22).map(|i| s.sample_packed(i).expect("clip")).collect();
    for (workers, cap) in [(2, 3), (3, 1), (1, 2)] {
        let mut p = Prefetcher::new(s.clone(), 10, workers, cap).expect("prefetcher");
        assert_eq!(p.workers(), workers);
        for want in &sequential {
            assert_eq!(p.next_index(), want.index);
            let got = p.next().expect("clip");
            assert_eq!(&got, want, "prefetched clip {} with {workers} workers", want.index);
            assert!(p.ready() <= cap);
        }
        assert_eq!(p.next_index(), 22);
    }
    // Dropping with work in flight stops cleanly.
    let p = Prefetcher::new(s.clone(), 0, 2, 4).expect("prefetcher");
    std::thread::sleep(std::time::Duration::from_millis(20));
    drop(p);
    assert!(Prefetcher::new(s.clone(), 0, 0, 1).is_err());
    assert!(Prefetcher::new(s, 0, 1, 0).is_err());
}

#[test]
fn crop_is_the_same_for_every_frame_of_a_camera() {
    let path = dataset_file("clips-crop");
    let eps = load(&path);
    let cropped = ClipSampler::new(
        vec![Dataset::new("arm", "test_arm", 1.0, eps.clone())],
        spec(2, 1),
        augmented((0.5, 0.7), JitterConfig::NONE),
        9,
    )
    .expect("sampler");
    let plain =
        ClipSampler::new(vec![Dataset::new("arm", "test_arm", 1.0, eps)], spec(2, 1), AugmentConfig::disabled(), 9)
            .expect("sampler");
    for index in 0..6 {
        let c = cropped.sample_packed(index).expect("clip");
        let p = plain.sample_packed(index).expect("clip");
        assert_eq!(c.start, p.start);
        assert_eq!(c.augment.crops.len(), 2);
        let crop = c.augment.crops[0];
        assert!(
            crop.width >= 0.5 && crop.width < 0.7 && crop.left + crop.width <= 1.0 && crop.top + crop.height <= 1.0
        );
        assert!(c.augment.jitter.is_identity());
        // R and G encode the pixel position: identical in every frame iff the crop is shared.
        let mut differs_from_full = false;
        for y in 0..FH {
            for x in 0..FW {
                for ch in 0..2 {
                    let v0 = c.at(0, ch, y, x);
                    for j in 1..c.num_frames {
                        assert_eq!(c.at(j, ch, y, x), v0, "clip {index} frame {j} ({x},{y}) channel {ch}");
                    }
                    differs_from_full |= (v0 - p.at(0, ch, y, x)).abs() > 1e-3;
                }
                // B encodes the frame number: it still follows the frames.
                for j in 0..c.num_frames {
                    assert!(close(c.at(j, 2, y, x), to_unit((c.start + j) as f64)));
                }
            }
        }
        assert!(differs_from_full, "the crop changed the picture");
        // The crop spans a smaller x range than the full frame.
        let span = |clip: &PackedClip| clip.at(0, 0, 0, FW - 1) - clip.at(0, 0, 0, 0);
        assert!(span(&c) < span(&p));
    }
}

#[test]
fn jitter_changes_pixels_only_within_bounds() {
    let path = dataset_file("clips-jitter");
    let eps = load(&path);
    let brightness = 0.3;
    let jit = ClipSampler::new(
        vec![Dataset::new("arm", "test_arm", 1.0, eps.clone())],
        spec(2, 1),
        augmented((1.0, 1.0), JitterConfig { brightness, contrast: 0.0, saturation: 0.0 }),
        21,
    )
    .expect("sampler");
    let plain = ClipSampler::new(
        vec![Dataset::new("arm", "test_arm", 1.0, eps.clone())],
        spec(2, 1),
        AugmentConfig::disabled(),
        21,
    )
    .expect("sampler");
    let plane = 3 * FH * FW;
    let mut changed = 0usize;
    for index in 0..6 {
        let c = jit.sample_packed(index).expect("clip");
        let p = plain.sample_packed(index).expect("clip");
        assert_eq!(c.augment.crops, vec![CropBox::FULL; 2]);
        let b = c.augment.jitter.brightness;
        assert!((1.0 - brightness..=1.0 + brightness).contains(&b), "factor {b}");
        assert_eq!((c.augment.jitter.contrast, c.augment.jitter.saturation), (1.0, 1.0));
        for (i, (&x, &y)) in c.frames.iter().zip(&p.frames).enumerate() {
            let row = (i % plane) / (FH * FW);
            if row == 1 {
                assert_eq!(x, y, "padded row untouched");
                continue;
            }
            let want = (((y + 1.0) * 0.5) as f64 * b).clamp(0.0, 1.0) * 2.0 - 1.0;
            assert!((x as f64 - want).abs() < 1e-5, "pixel {i}: {x} vs {want}");
            assert!((x - y).abs() as f64 <= 2.0 * brightness + 1e-6);
            changed += usize::from((x - y).abs() > 1e-4);
        }
    }
    assert!(changed > 0, "jitter changed something");
    // Everything at once stays in range; padded rows stay padded.
    let all = ClipSampler::new(
        vec![Dataset::new("arm", "test_arm", 1.0, eps)],
        spec(2, 1),
        augmented((0.85, 1.0), JitterConfig { brightness: 0.5, contrast: 0.5, saturation: 0.5 }),
        21,
    )
    .expect("sampler");
    for index in 0..6 {
        let c = all.sample_packed(index).expect("clip");
        assert_eq!(c.view_mask, ViewMask([true, false, true]));
        for (i, &x) in c.frames.iter().enumerate() {
            assert!(x.is_finite() && (-1.0..=1.0).contains(&x), "pixel {i} = {x}");
            if (i % plane) / (FH * FW) == 1 {
                assert_eq!(x, -1.0);
            }
        }
    }
}

#[test]
fn errors_for_datasets_without_clips_and_bad_settings() {
    let path = dataset_file("clips-errors");
    let eps = load(&path);
    let ds = |w: f64| Dataset::new("arm", "test_arm", w, eps.clone());
    // 65 frames fit in no segment of any episode.
    let err = ClipSampler::new(vec![ds(1.0)], spec(8, 1), AugmentConfig::disabled(), 0).expect_err("no clip");
    let msg = err.to_string();
    assert!(matches!(&err, ClipError::NoClips { skipped, .. } if skipped.len() == 3), "{msg}");
    for needle in ["dataset 'arm'", "65 frames", "clips.mcap", "'long'", "'short'", "'mid'", "holds 59"] {
        assert!(msg.contains(needle), "{needle:?} missing from: {msg}");
    }
    let empty = ClipSampler::new(
        vec![Dataset::new("e", "test_arm", 1.0, Vec::new())],
        spec(2, 1),
        AugmentConfig::disabled(),
        0,
    );
    assert!(empty.expect_err("empty").to_string().contains("no episodes"));
    let cfg = |r: Result<ClipSampler, ClipError>| matches!(r, Err(ClipError::Config(_)));
    assert!(cfg(ClipSampler::new(vec![ds(-1.0)], spec(2, 1), AugmentConfig::disabled(), 0)));
    assert!(cfg(ClipSampler::new(vec![ds(f64::NAN)], spec(2, 1), AugmentConfig::disabled(), 0)));
    assert!(cfg(ClipSampler::new(vec![ds(0.0)], spec(2, 1), AugmentConfig::disabled(), 0)));
    assert!(cfg(ClipSampler::new(Vec::new(), spec(2, 1), AugmentConfig::disabled(), 0)));
    assert!(cfg(ClipSampler::new(vec![ds(1.0)], spec(0, 1), AugmentConfig::disabled(), 0)));
    assert!(cfg(ClipSampler::new(vec![ds(1.0)], spec(2, 0), AugmentConfig::disabled(), 0)));
    assert!(cfg(ClipSampler::new(vec![ds(1.0)], spec(2, 1), augmented((0.0, 1.0), JitterConfig::NONE), 0)));
    // Two cameras on one canvas row.
    let conflict = ds(1.0).with_camera_role("wrist", CameraRole::Top);
    let err = ClipSampler::new(vec![conflict], spec(2, 1), AugmentConfig::disabled(), 0).expect_err("row conflict");
    assert!(err.to_string().contains("canvas row 0"), "{err}");
    // The role override moves a camera to another row.
    let moved = ds(1.0).with_camera_role("wrist", CameraRole::LeftWrist);
    let s = ClipSampler::new(vec![moved], spec(2, 1), AugmentConfig::disabled(), 0).expect("sampler");
    assert_eq!(s.sample_packed(0).expect("clip").view_mask, ViewMask([true, true, false]));
    // Another embodiment's episodes.
    let other = Dataset::new("arm", "other_arm", 1.0, eps.clone());
    let err = ClipSampler::new(vec![other], spec(2, 1), AugmentConfig::disabled(), 0).expect_err("embodiment");
    assert!(err.to_string().contains("test_arm") && err.to_string().contains("other_arm"), "{err}");
}

#[test]
fn video_only_clips_have_no_states_or_actions() {
    let dir = tempdir("clips-video");
    let p = dir.join("video.mcap");
    write_dataset(&p, &EPISODES[..1], true, false);
    let set = load_video_episodes(&p, &TopicMap::default()).expect("load");
    assert_eq!(set.episodes.len(), 1);
    assert_eq!(set.episodes[0].cameras[0].role, CameraRole::Egocentric);
    let s = ClipSampler::new(
        vec![Dataset::new("ego", "human", 1.0, set.episodes)],
        spec(1, 1),
        AugmentConfig::default(),
        1,
    );
    // The episode is recorded as `test_arm`.
    assert!(s.is_err());
    let set = load_video_episodes(&p, &TopicMap::default()).expect("load");
    let s = ClipSampler::new(
        vec![Dataset::new("ego", "test_arm", 1.0, set.episodes)],
        spec(1, 1),
        AugmentConfig::default(),
        1,
    )
    .expect("sampler");
    for index in 0..5 {
        let c = s.sample_packed(index).expect("clip");
        assert_eq!(c.num_frames, 9);
        assert!(c.states.is_none() && c.actions.is_none());
        assert_eq!(c.action_dim, 0);
        assert_eq!(c.view_mask, ViewMask([true, false, false]));
        assert!(!c.instruction.is_empty());
    }
}

#[test]
fn decode_errors_propagate_through_the_prefetcher() {
    let dir = tempdir("clips-bogus");
    let p = dir.join("bogus.mcap");
    write_dataset(&p, &EPISODES[..1], false, true);
    let set = load_episodes(&p, &topics()).expect("load: frames decode lazily");
    let s = Arc::new(
        ClipSampler::new(
            vec![Dataset::new("bad", "test_arm", 1.0, set.episodes)],
            spec(1, 1),
            AugmentConfig::disabled(),
            1,
        )
        .expect("sampler"),
    );
    let err = s.sample(0).expect_err("bogus encoding");
    assert!(matches!(err, ClipError::Decode { index: 0, .. }), "{err}");
    let msg = err.to_string();
    assert!(msg.contains("bogus16") && msg.contains("/front/image_raw") && msg.contains("bogus.mcap"), "{msg}");
    let mut pf = Prefetcher::new(s, 0, 2, 2).expect("prefetcher");
    for i in 0..4 {
        assert_eq!(pf.next_index(), i);
        assert!(matches!(pf.next(), Err(ClipError::Decode { index, .. }) if index == i));
    }
}

#[test]
fn frames_read_decodes_only_those_frames_and_changes_nothing_else() {
    let path = dataset_file("clips-frames-read");
    let eps = load(&path);
    let make = || {
        ClipSampler::new(
            vec![Dataset::new("arm", "test_arm", 1.0, eps.clone())],
            spec(2, 1),
            AugmentConfig::default(),
            42,
        )
        .expect("sampler")
    };
    let full = make();
    let spec = *full.spec();
    let read = zima_train::train::Stage::Fast.frames_read(&spec).expect("the Fast stage reads some frames");
    assert_eq!(read, vec![0, 8], "the chunk starts");
    assert_eq!(zima_train::train::Stage::Post.frames_read(&spec), None, "the Slow reads every frame");
    // frame 0 is read even when not asked for (it fixes the contrast pivots)
    let few = make().with_frames_read(&[8]).expect("frames");
    assert!(few.reads_frame(0) && few.reads_frame(8) && !few.reads_frame(1) && !few.reads_frame(16));
    assert!(full.reads_frame(16));
    let mut jittered = 0;
    for index in 0..8 {
        let a = full.sample_packed(index).expect("clip");
        let b = few.sample_packed(index).expect("clip");
        assert_eq!(
            (a.start, a.num_frames, &a.states, &a.actions, &a.augment, a.view_mask, &a.instruction, &a.frame_times),
            (b.start, b.num_frames, &b.states, &b.actions, &b.augment, b.view_mask, &b.instruction, &b.frame_times),
            "clip {index}"
        );
        jittered += usize::from(!a.augment.jitter.is_identity());
        for t in 0..a.num_frames {
            if t == 0 || t == 8 {
                assert_eq!(a.frame(t), b.frame(t), "clip {index}: read frame {t} is bit-identical");
            } else {
                assert!(b.frame(t).iter().all(|v| *v == -1.0), "clip {index}: frame {t} is not read, so it is padding");
            }
        }
    }
    assert!(jittered > 0, "the comparison covers augmented clips");
    assert!(make().with_frames_read(&[17]).is_err(), "a clip of 17 frames has no frame 17");
}
