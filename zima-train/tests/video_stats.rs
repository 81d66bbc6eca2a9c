//! Video-only sources and the normaliser fit (`zima stats`).

mod common;

use common::*;
use std::path::Path;
use zima_core::embodiment::{check_native, ActionKind, ActionSpec, DimLimit, EmbodimentError, Limits, NativeChunk};
use zima_core::normalizer::FitConfig;
use zima_core::observation::{CameraRole, Image, Timestamp};
use zima_core::slots::{Slot, SlotUse};
use zima_core::{ActionChunk, Embodiment, Normalizer, StateVec};
use zima_train::data::{
    encode_compressed, fit_normalizer, fit_normalizer_files, load_episodes, CompressedFormat, DataError, EpisodeWriter,
    TopicMap, VideoOnlySource, VideoOptions, WriterOptions,
};

fn img(seed: usize, w: usize, h: usize) -> Image {
    let data = (0..w * h * 3).map(|i| ((i * 7 + seed * 31) % 251) as u8).collect();
    Image { width: w, height: h, data }
}

#[test]
fn video_only_folder_of_image_sequences() {
    let dir = tempdir("video-folder");
    std::fs::create_dir_all(dir.join("clip_a")).expect("a");
    std::fs::create_dir_all(dir.join("clip_b")).expect("b");
    std::fs::create_dir_all(dir.join("empty")).expect("empty");
    // Written out of order: frames are sorted by file name.
    for i in [3usize, 0, 2, 1] {
        let png = encode_compressed(&img(i, 8, 6), CompressedFormat::Png).expect("png");
        std::fs::write(dir.join(format!("clip_a/{i:03}.png")), png).expect("write");
    }
    for i in 0..2usize {
        let jpg = encode_compressed(&img(i, 16, 8), CompressedFormat::Jpeg(90)).expect("jpg");
        std::fs::write(dir.join(format!("clip_b/f{i}.jpg")), jpg).expect("write");
    }
    std::fs::write(dir.join("clip_b/notes.txt"), "ignored").expect("txt");
    let src = VideoOnlySource::open(&dir, &VideoOptions { fps: 10.0, ..Default::default() }).expect("open");
    assert_eq!(src.len(), 2);
    assert!(src.warnings.iter().any(|w| w.contains("empty")), "{:?}", src.warnings);
    let a = &src.clips[0];
    assert_eq!((a.name.as_str(), a.len(), a.role), ("clip_a", 4, CameraRole::Egocentric));
    assert_eq!(a.stamps[3], Timestamp::from_secs_f64(0.3));
    for i in 0..4 {
        assert_eq!(a.frame(i).expect("frame"), img(i, 8, 6), "frame {i}");
    }
    let b = &src.clips[1];
    let f = b.view(1).expect("jpeg");
    assert_eq!((f.image.width, f.image.height, f.name.as_str()), (16, 8, "clip_b"));
    assert!(b.frame(2).is_err());
    assert!(VideoOnlySource::open(&dir.join("empty"), &VideoOptions::default()).is_err());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn video_only_mcap_with_image_topics_only() {
    let dir = tempdir("video-mcap");
    let p = dir.join("ego.mcap");
    let mut w = EpisodeWriter::create(&p, "/episode", WriterOptions::default()).expect("create");
    for i in 0..5usize {
        w.write_rgb_image("/ego/image_raw", T0 + i as u64 * 33 * MS, "ego", &img(i, 10, 4)).expect("img");
    }
    w.finish().expect("finish");
    let src = VideoOnlySource::open(&p, &VideoOptions::default()).expect("open");
    assert_eq!(src.len(), 1);
    let c = &src.clips[0];
    assert_eq!(
        (c.name.as_str(), c.camera.as_str(), c.role, c.len()),
        ("ego/ego/ego", "ego", CameraRole::Egocentric, 5)
    );
    assert!((c.duration_secs() - 0.132).abs() < 1e-9);
    for i in 0..5 {
        assert_eq!(c.frame(i).expect("frame"), img(i, 10, 4));
    }
    // The same file is no robot episode.
    let err = load_episodes(&p, &TopicMap::default()).expect_err("no joint states");
    assert!(err.to_string().contains("/joint_states"), "{err}");
    // The robot fixture also serves as a video source: episodes × cameras.
    let src = VideoOnlySource::open(&fixture(), &VideoOptions::default()).expect("fixture");
    assert_eq!(src.len(), 4);
    assert_eq!(src.clips[1].name, "ros2_small/ep0/wrist");
    assert_eq!(src.clips[1].frame(3).expect("wrist").data[0..3], wrist_pixel(0, 3, 0, 0));
    assert_eq!(src.clips[2].frame(0).expect("front ep1").data[0..3], front_pixel(1, 0, 0, 0));
    std::fs::remove_dir_all(&dir).ok();
}

/// A 3-joint arm in the left-arm slot; actions are absolute joint targets.
struct TestArm;

impl Embodiment for TestArm {
    fn name(&self) -> &str {
        "test_arm"
    }
    fn slot_uses(&self) -> Vec<SlotUse> {
        vec![SlotUse::prefix(Slot::LeftArm, 3)]
    }
    fn camera_roles(&self) -> Vec<CameraRole> {
        vec![CameraRole::Exterior1, CameraRole::Wrist]
    }
    fn control_rate_hz(&self) -> f64 {
        10.0
    }
    fn state_names(&self) -> Vec<String> {
        // Deliberately not the file's order: the fit maps by name.
        vec!["j3".into(), "j1".into(), "j2".into()]
    }
    fn action_spec(&self) -> ActionSpec {
        // The file's action order (j1, j2, j3), unlike the state order.
        let dims = ["j1", "j2", "j3"].into_iter().map(|j| ActionKind::JointPosition { joint: j.into() }).collect();
        ActionSpec { dims }
    }
    fn encode_state(&self, native: &[f64]) -> Result<StateVec, EmbodimentError> {
        check_native(self.name(), "state", native, 3)?;
        let mut s = StateVec::zeros(self.mask());
        for (i, v) in native.iter().enumerate() {
            s.values[Slot::LeftArm.range().start + i] = *v as f32;
        }
        Ok(s)
    }
    fn decode_state(&self, state: &StateVec) -> Result<Vec<f64>, EmbodimentError> {
        Ok(state.slot(Slot::LeftArm)[..3].iter().map(|&v| v as f64).collect())
    }
    fn encode_actions(&self, native: &NativeChunk, _current: &[f64]) -> Result<ActionChunk, EmbodimentError> {
        // Action i commands joint `action_spec[i]`, stored at that joint's state coordinate.
        let names = self.state_names();
        let coord: Vec<usize> = self
            .action_spec()
            .dims
            .iter()
            .map(|d| match d {
                ActionKind::JointPosition { joint } => names.iter().position(|n| n == joint).unwrap_or(0),
                _ => 0,
            })
            .collect();
        let mut c = ActionChunk::zeros(native.horizon(), self.mask());
        for h in 0..native.horizon() {
            for (i, v) in native.step(h).iter().enumerate() {
                c.step_mut(h)[Slot::LeftArm.range().start + coord[i]] = *v as f32;
            }
        }
        Ok(c)
    }
    fn decode_actions(&self, chunk: &ActionChunk, _current: &[f64]) -> Result<NativeChunk, EmbodimentError> {
        let mut values = Vec::new();
        for h in 0..chunk.horizon() {
            values.extend(chunk.step(h)[20..23].iter().map(|&v| v as f64));
        }
        Ok(NativeChunk { dim: 3, values })
    }
    fn limits(&self) -> Limits {
        let dims = self
            .state_names()
            .into_iter()
            .map(|name| DimLimit { name, lower: -3.0, upper: 3.0, velocity: 1.0, acceleration: 5.0 })
            .collect();
        Limits { dims, workspace: vec![] }
    }
}

#[test]
fn fit_normalizer_over_the_fixture() {
    let set = load_episodes(&fixture(), &common::topics()).expect("fixture");
    let cfg = FitConfig { low: 0.0, high: 1.0, ..Default::default() };
    let norm = fit_normalizer(&set.episodes, &TestArm, 4, cfg).expect("fit");
    assert_eq!(norm.embodiment, "test_arm");
    // Native state order is [j3, j1, j2] → coordinates 20, 21, 22.
    // j1 = e + 0.01 k over e ∈ {0, 1}, k ∈ 0..20: min 0, max 1.19; j3 = j1 + 0.2.
    let (lo, hi) = (&norm.state.lo, &norm.state.hi);
    assert!((lo[21] - 0.0).abs() < 1e-6 && (hi[21] - 1.19).abs() < 1e-6, "{} {}", lo[21], hi[21]);
    assert!((lo[20] - 0.2).abs() < 1e-6 && (hi[20] - 1.39).abs() < 1e-6, "{} {}", lo[20], hi[20]);
    assert_eq!(norm.state.count[21], 40);
    assert!(!norm.state.scaled.get(23) && !norm.state.scaled.get(0));
    // Relative actions: action(k + h) − state(k) = 0.01 (h + 1) for h ∈ 0..4, every joint.
    for i in 20..23 {
        let (lo, hi) = (norm.action.lo[i], norm.action.hi[i]);
        assert!((lo - 0.01).abs() < 1e-6 && (hi - 0.04).abs() < 1e-6, "coordinate {i}: [{lo}, {hi}]");
    }
    assert_eq!(norm.action.count[20], 2 * 17 * 4);
    // Saved and loaded (what `zima stats` writes).
    let dir = tempdir("stats");
    let p = dir.join("norm.json");
    norm.save(&p).expect("save");
    assert_eq!(Normalizer::load(&p).expect("load"), norm);
    // The file-level entry point.
    let report = fit_normalizer_files(&[fixture()], &common::topics(), &TestArm, 4, cfg).expect("files");
    assert_eq!((report.episodes, report.states, report.chunks), (2, 40, 34));
    assert_eq!(report.normalizer, norm);
    std::fs::remove_dir_all(&dir).ok();
}

struct OtherArm;

impl Embodiment for OtherArm {
    fn name(&self) -> &str {
        "other_arm"
    }
    fn slot_uses(&self) -> Vec<SlotUse> {
        TestArm.slot_uses()
    }
    fn camera_roles(&self) -> Vec<CameraRole> {
        vec![]
    }
    fn control_rate_hz(&self) -> f64 {
        10.0
    }
    fn state_names(&self) -> Vec<String> {
        vec!["j1".into(), "elbow".into(), "j2".into()]
    }
    fn action_spec(&self) -> ActionSpec {
        TestArm.action_spec()
    }
    fn encode_state(&self, native: &[f64]) -> Result<StateVec, EmbodimentError> {
        TestArm.encode_state(native)
    }
    fn decode_state(&self, state: &StateVec) -> Result<Vec<f64>, EmbodimentError> {
        TestArm.decode_state(state)
    }
    fn encode_actions(&self, native: &NativeChunk, current: &[f64]) -> Result<ActionChunk, EmbodimentError> {
        TestArm.encode_actions(native, current)
    }
    fn decode_actions(&self, chunk: &ActionChunk, current: &[f64]) -> Result<NativeChunk, EmbodimentError> {
        TestArm.decode_actions(chunk, current)
    }
    fn limits(&self) -> Limits {
        TestArm.limits()
    }
}

#[test]
fn fit_errors_name_file_and_episode() {
    let set = load_episodes(&fixture(), &common::topics()).expect("fixture");
    let err = fit_normalizer(&set.episodes, &OtherArm, 4, FitConfig::default()).expect_err("embodiment");
    let msg = err.to_string();
    assert!(matches!(err, DataError::Episode { .. }));
    assert!(msg.contains("ros2_small.mcap") && msg.contains("ep0") && msg.contains("'test_arm'"), "{msg}");
    let mut eps = set.episodes.clone();
    eps[0].embodiment = None;
    let err = fit_normalizer(&eps, &OtherArm, 4, FitConfig::default()).expect_err("joint");
    assert!(err.to_string().contains("joint 'elbow'"), "{err}");
    let none: Vec<zima_train::data::Episode> = vec![];
    assert!(fit_normalizer(&none, &TestArm, 4, FitConfig::default()).is_err());
    assert!(fit_normalizer(&set.episodes, &TestArm, 0, FitConfig::default()).is_err());
    let _ = Path::new("");
}
