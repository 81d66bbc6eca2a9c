//! LeRobot v3 datasets made by the real `lerobot` package (0.4.4, `scripts/make_lerobot_dataset.py`;
//! the fixtures under `tests/fixtures/lerobot_so100_*`, AV1 and H.264 videos) read as zima
//! episodes: states, actions, instructions and every camera frame where `lerobot` wrote it.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use zima_train::data::lerobot::{self, JointFeature};
use zima_train::data::{load_episodes, TopicMap};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name)
}

struct Scratch(PathBuf);
impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}
fn scratch(tag: &str) -> Scratch {
    let d = std::env::temp_dir().join(format!("zima-lerobot-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("scratch");
    Scratch(d)
}

fn expected(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("expected.json")).expect("expected.json")).expect("json")
}

#[test]
fn the_tables_of_a_lerobot_dataset_read_as_lerobot_wrote_them() {
    let dir = fixture("lerobot_so100_av1");
    assert!(lerobot::is_dataset(&dir));
    let info = lerobot::open(&dir).expect("info");
    assert_eq!(info.codebase_version, "v3.0");
    assert_eq!(info.fps, 30.0);
    assert_eq!(info.total_episodes, 3);
    assert_eq!(info.features["observation.images.front"].codec.as_deref(), Some("av1"));
    let cams: Vec<String> = info.cameras().into_iter().map(|c| c.1).collect();
    assert_eq!(cams, ["front", "wrist"]);
    let tasks = lerobot::tasks(&info).expect("tasks");
    let want = expected(&dir);
    let eps = lerobot::episodes(&info).expect("episodes");
    assert_eq!(eps.len(), 3);
    for (e, ep) in eps.iter().enumerate() {
        assert_eq!(ep.index, e as i64);
        assert_eq!(ep.length, 24);
        assert_eq!(ep.tasks, [want["episodes"][e]["task"].as_str().expect("task")]);
        assert!(tasks.values().any(|t| t == &ep.tasks[0]));
        let seg = &ep.videos["observation.images.front"];
        assert!((seg.from - 0.8 * e as f64).abs() < 1e-9 && (seg.to - 0.8 * (e + 1) as f64).abs() < 1e-9, "{seg:?}");
    }
}

#[test]
fn a_lerobot_dataset_of_another_version_is_refused_by_name() {
    let s = scratch("v21");
    std::fs::create_dir_all(s.0.join("meta")).expect("meta");
    let info = std::fs::read_to_string(fixture("lerobot_so100_av1").join(lerobot::INFO)).expect("info");
    std::fs::write(s.0.join(lerobot::INFO), info.replace("\"v3.0\"", "\"v2.1\"")).expect("write");
    let err = lerobot::open(&s.0).expect_err("v2.1").to_string();
    assert!(err.contains("v2.1") && err.contains("v3"), "{err}");
    let err = lerobot::episode_files_in(&s.0, &TopicMap::default(), &s.0.join("cache")).expect_err("v2.1").to_string();
    assert!(err.contains("v2.1"), "{err}");
}

/// The mean of each 8×8 block per channel, rows of blocks first (as the generator script).
fn blocks(img: &zima_core::observation::Image) -> Vec<f64> {
    let (bh, bw) = (img.height / 8, img.width / 8);
    let mut out = vec![0.0; bh * bw * 3];
    for r in 0..img.height {
        for c in 0..img.width {
            for k in 0..3 {
                out[((r / 8) * bw + c / 8) * 3 + k] += img.data[(r * img.width + c) * 3 + k] as f64 / 64.0;
            }
        }
    }
    out
}

fn reads_every_frame_where_lerobot_wrote_it(name: &str) {
    use zima_core::observation::CameraRole;
    let dir = fixture(name);
    let s = scratch(name);
    let topics =
        TopicMap::default().with_camera("front", CameraRole::Exterior1).with_camera("wrist", CameraRole::Wrist);
    let files = lerobot::episode_files_in(&dir, &topics, &s.0).expect("convert");
    assert_eq!(files.len(), 3, "{files:?}");
    let want = expected(&dir);
    let names: Vec<String> = want["names"]
        .as_array()
        .expect("names")
        .iter()
        .map(|n| n.as_str().expect("name").trim_end_matches(".pos").to_string())
        .collect();
    for (e, f) in files.iter().enumerate() {
        let set = load_episodes(f, &topics).expect("load");
        assert_eq!(set.episodes.len(), 1);
        let ep = &set.episodes[0];
        assert_eq!(ep.joints.names, names);
        assert_eq!(ep.joints.len(), 24);
        assert_eq!(ep.actions.len(), 24);
        for i in 0..24 {
            let state: Vec<f64> = want["episodes"][e]["states"][i]
                .as_array()
                .expect("state")
                .iter()
                .map(|v| v.as_f64().expect("num"))
                .collect();
            let action: Vec<f64> = want["episodes"][e]["actions"][i]
                .as_array()
                .expect("action")
                .iter()
                .map(|v| v.as_f64().expect("num"))
                .collect();
            // float32 in the parquet table: exact as f32 (the JSON's text round-trips only to f32)
            let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
            assert_eq!(f32s(ep.joints.position(i)), f32s(&state), "episode {e} frame {i}");
            assert_eq!(f32s(ep.actions.action(i)), f32s(&action), "episode {e} frame {i}");
        }
        assert_eq!(ep.instructions.len(), 1);
        assert_eq!(ep.instructions[0].text, want["episodes"][e]["task"].as_str().expect("task"));
        assert_eq!(ep.cameras.len(), 2);
        for (c, cam) in ["front", "wrist"].into_iter().enumerate() {
            assert_eq!(ep.cameras[c].name, cam);
            assert_eq!(ep.cameras[c].stamps.len(), 24);
            let reference = |i: usize| -> Vec<f64> {
                want["episodes"][e]["blocks"][cam][i]
                    .as_array()
                    .expect("blocks")
                    .iter()
                    .map(|v| v.as_f64().expect("num"))
                    .collect()
            };
            for i in 0..24 {
                let img = ep.frame(c, i).expect("frame").image;
                assert_eq!((img.width, img.height), (64, 48));
                let got = blocks(&img);
                let err = |r: &[f64]| got.iter().zip(r).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
                // lerobot decodes through PyAV (FFmpeg), zima through rav1d / openh264, then JPEG (quality 90)
                let mine = err(&reference(i));
                assert!(mine < 8.0, "{name} episode {e} camera {cam} frame {i}: 8x8 block means differ by {mine:.1}");
                // and it is frame i, not a neighbour (where the neighbour looks different)
                for j in [i.wrapping_sub(1), i + 1] {
                    if j < 24 && err(&reference(j)) > 2.0 * mine + 8.0 {
                        continue;
                    }
                    assert!(
                        j >= 24 || mine <= err(&reference(j)),
                        "{name} episode {e} camera {cam}: frame {i} looks like frame {j}"
                    );
                }
            }
        }
    }
    // the second call reads the cache: the same files, not written again
    let stamp = std::fs::metadata(&files[0]).expect("meta").modified().expect("mtime");
    let again = lerobot::episode_files_in(&dir, &topics, &s.0).expect("cached");
    assert_eq!(again, files);
    assert_eq!(std::fs::metadata(&files[0]).expect("meta").modified().expect("mtime"), stamp);

    // another mapping is another conversion: joints renamed and scaled as the config says
    let mut mapped = topics.clone();
    mapped
        .lerobot
        .joints
        .insert("gripper.pos".into(), JointFeature::Scaled { joint: "jaw".into(), scale: 0.01, offset: -0.5 });
    let other = lerobot::episode_files_in(&dir, &mapped, &s.0).expect("convert");
    assert_ne!(other[0].parent(), files[0].parent());
    let ep = &load_episodes(&other[0], &mapped).expect("load").episodes[0];
    assert_eq!(ep.joints.names[5], "jaw");
    let g = want["episodes"][0]["states"][3][5].as_f64().expect("num");
    assert!((ep.joints.position(3)[5] - (g * 0.01 - 0.5)).abs() < 1e-9);
    let a = want["episodes"][0]["actions"][3][5].as_f64().expect("num");
    assert!((ep.actions.action(3)[5] - (a * 0.01 - 0.5)).abs() < 1e-9);
}

#[test]
fn an_av1_lerobot_dataset_reads_every_frame_where_lerobot_wrote_it() {
    reads_every_frame_where_lerobot_wrote_it("lerobot_so100_av1");
}

#[test]
fn an_h264_lerobot_dataset_reads_every_frame_where_lerobot_wrote_it() {
    reads_every_frame_where_lerobot_wrote_it("lerobot_so100_h264");
}

#[test]
fn a_lerobot_dataset_zima_cannot_convert_still_lists_its_episodes_and_tasks() {
    // the front camera's video is missing: the inspector says so and still lists the episodes
    let s = scratch("broken");
    let copy = s.0.join("ds");
    copy_dir(&fixture("lerobot_so100_av1"), &copy);
    let video = copy.join("videos/observation.images.front/chunk-000/file-000.mp4");
    std::fs::remove_file(&video).expect("remove");
    std::env::set_var("ZIMA_CACHE_DIR", s.0.join("cache"));
    let r = zima_train::data::inspect_report(&copy).expect("report");
    assert_eq!(r["ok"], false, "{r}");
    assert_eq!(r["lerobot"]["codebase_version"], "v3.0");
    assert!(r["errors"][0].as_str().expect("error").contains("file-000.mp4"), "{r}");
    let eps = r["episodes"].as_array().expect("episodes");
    assert_eq!(eps.len(), 3);
    assert_eq!(eps[1]["instructions"][0]["text"], "push the block to the left", "{r}");
    assert_eq!(eps[1]["frames"], 24);
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).expect("mkdir");
    for e in std::fs::read_dir(from).expect("read") {
        let p = e.expect("entry").path();
        let t = to.join(p.file_name().expect("name"));
        if p.is_dir() {
            copy_dir(&p, &t);
        } else {
            std::fs::copy(&p, &t).expect("copy");
        }
    }
}

#[test]
fn episodes_exported_to_lerobot_read_back_as_they_were() {
    use zima_core::observation::CameraRole;
    let s = scratch("export");
    let topics =
        TopicMap::default().with_camera("front", CameraRole::Exterior1).with_camera("wrist", CameraRole::Wrist);
    let source =
        lerobot::episode_files_in(&fixture("lerobot_so100_h264"), &topics, &s.0.join("cache")).expect("convert");
    let out = s.0.join("exported");
    let report = lerobot::export(&source, &topics, &out, &lerobot::ExportOptions::default()).expect("export");
    assert_eq!((report.episodes, report.frames, report.fps), (3, 72, 30.0), "{report:?}");
    assert_eq!(report.tasks, ["pick up the red cube", "push the block to the left", "open the gripper"]);
    assert!(report.skipped.is_empty(), "{report:?}");
    let info = lerobot::open(&out).expect("info");
    assert_eq!(info.features["observation.images.front"].dtype, "image");
    assert_eq!(info.features["observation.state"].names.as_deref().expect("names")[0], "shoulder_pan");
    // a second export to the same folder is refused, the first left as it was
    let err =
        lerobot::export(&source, &topics, &out, &lerobot::ExportOptions::default()).expect_err("exists").to_string();
    assert!(err.contains("already exists"), "{err}");

    let back = lerobot::episode_files_in(&out, &topics, &s.0.join("cache")).expect("read back");
    assert_eq!(back.len(), 3);
    for (a, b) in source.iter().zip(&back) {
        let a = &load_episodes(a, &topics).expect("a").episodes[0];
        let b = &load_episodes(b, &topics).expect("b").episodes[0];
        assert_eq!(a.joints.names, b.joints.names);
        assert_eq!(a.joints.len(), b.joints.len());
        assert_eq!(a.instructions[0].text, b.instructions[0].text);
        for i in 0..a.joints.len() {
            let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
            assert_eq!(f32s(a.joints.position(i)), f32s(b.joints.position(i)), "frame {i}");
            assert_eq!(f32s(a.actions.action(i)), f32s(b.actions.action(i)), "frame {i}");
            for c in 0..2 {
                // PNG in the export: the frame zima had, pixel for pixel
                assert_eq!(
                    a.frame(c, i).expect("a").image.data,
                    b.frame(c, i).expect("b").image.data,
                    "frame {i} camera {c}"
                );
            }
        }
    }
}

#[test]
fn per_joint_actions_follow_the_states_into_the_embodiments_joint_order() {
    use zima_core::observation::CameraRole;
    use zima_train::data::{AugmentConfig, ClipSampler, ClipSpec, Dataset};
    let s = scratch("order");
    let topics =
        TopicMap::default().with_camera("front", CameraRole::Exterior1).with_camera("wrist", CameraRole::Wrist);
    let files = lerobot::episode_files_in(&fixture("lerobot_so100_av1"), &topics, &s.0).expect("convert");
    let episodes: Vec<_> = files.iter().map(|f| load_episodes(f, &topics).expect("load").episodes.remove(0)).collect();
    // one target per joint: the action is named by joint, so it is per joint
    assert!(episodes.iter().all(|e| e.actions.per_joint));
    let mut reversed = episodes[0].joints.names.clone();
    reversed.reverse();
    let ds = Dataset::new("so100", "", 1.0, episodes.clone()).with_state_names(reversed.clone());
    let spec = ClipSpec {
        chunks: 2,
        frames_per_chunk: 4,
        horizon: 4,
        frame_stride: 1,
        view: [16, 16],
        pad_value: -1.0,
        tail: 0,
    };
    let sampler = ClipSampler::new(vec![ds], spec, AugmentConfig::disabled(), 3).expect("sampler");
    for index in 0..8 {
        let clip = sampler.sample(index).expect("clip");
        let ep = &episodes[clip.location.episode];
        let states = clip.states.as_ref().expect("states");
        let actions = clip.actions.as_ref().expect("actions");
        let (si, ai) =
            (clip.location.state_indices.as_ref().expect("si"), clip.location.action_indices.as_ref().expect("ai"));
        for (k, &i) in si.iter().enumerate() {
            let want: Vec<f64> = ep.joints.position(i).iter().rev().copied().collect();
            assert_eq!(states[k], want);
        }
        for (k, &i) in ai.iter().enumerate() {
            let want: Vec<f64> = ep.actions.action(i).iter().rev().copied().collect();
            assert_eq!(&actions.values[k * 6..(k + 1) * 6], want.as_slice(), "clip {index} action {k}");
        }
    }
}

#[test]
fn a_cut_or_garbled_video_is_that_files_error() {
    let s = scratch("bad-video");
    let topics = TopicMap::default();
    for (label, damage) in [("cut", 0usize), ("garbled", 1)] {
        let copy = s.0.join(label);
        copy_dir(&fixture("lerobot_so100_av1"), &copy);
        let video = copy.join("videos/observation.images.front/chunk-000/file-000.mp4");
        let bytes = std::fs::read(&video).expect("video");
        let bad = if damage == 0 {
            bytes[..bytes.len() / 2].to_vec()
        } else {
            bytes.iter().enumerate().map(|(i, b)| if i > 64 { b ^ 0x5a } else { *b }).collect()
        };
        std::fs::write(&video, bad).expect("write");
        let err = lerobot::episode_files_in(&copy, &topics, &s.0.join("cache")).expect_err(label).to_string();
        assert!(err.contains("file-000.mp4"), "{label}: {err}");
    }
}
