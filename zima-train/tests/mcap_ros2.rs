//! MCAP / ROS 2 ingest: the Python-written fixture reads with exact values; files from our
//! writer read back in Rust and (with `ZIMA_PYTHON`) in Python; missing topics and
//! inconsistent messages give errors naming file, topic and message index.

mod common;

use common::*;
use serde_json::json;
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;
use zima_core::observation::{CameraRole, Image, Timestamp};
use zima_train::data::mcap_io::{IndexMethod, IndexOptions};
use zima_train::data::ros2::{
    Float64MultiArray, Header, JointState, MultiArrayDimension, RosCompressedImage, RosImage, RosString, Time,
};
use zima_train::data::{
    encode_compressed, inspect_report, inspect_report_with, load_episodes, load_episodes_from_index, ActionSource,
    CompressedFormat, DataError, EpisodeSet, EpisodeWriter, McapIndex, TopicMap, WriterOptions,
};

fn check_fixture_set(set: &EpisodeSet) {
    assert!(set.damage.is_none(), "{:?}", set.damage);
    assert!(set.incomplete.is_empty());
    assert_eq!(set.episodes.len(), 2);
    for (e, ep) in set.episodes.iter().enumerate() {
        let s = start(e as u64);
        assert_eq!(ep.id, format!("ep{e}"));
        assert_eq!(ep.embodiment.as_deref(), Some("test_arm"));
        assert_eq!((ep.start, ep.end), (Timestamp(s), Timestamp(s + 2 * SEC)));
        assert_eq!(ep.duration_secs(), 2.0);
        // Joint states: exact values.
        assert_eq!(ep.joints.names, ["j1", "j2", "j3"]);
        assert_eq!(ep.joints.len(), 20);
        let vel = ep.joints.velocities.as_ref().expect("velocities");
        for k in 0..20 {
            assert_eq!(ep.joints.stamps[k], Timestamp(s + k as u64 * 100 * MS));
            for j in 0..3 {
                assert_eq!(ep.joints.position(k)[j], position(e, k, j), "ep{e} k{k} j{j}");
                assert_eq!(vel[k * 3 + j], velocity(k, j));
            }
        }
        // Actions.
        assert_eq!((ep.actions.dim, ep.actions.len()), (3, 20));
        for k in 0..20 {
            assert_eq!(ep.actions.stamps[k], Timestamp(s + k as u64 * 100 * MS));
            for j in 0..3 {
                assert_eq!(ep.actions.action(k)[j], action(e, k, j));
            }
        }
        // Instructions with spans.
        let ins = &ep.instructions;
        assert_eq!(ins.len(), 2);
        let [(t0, a), (t1, b)] = INSTRUCTIONS[e];
        assert_eq!(ins[0].text, a);
        assert_eq!(ins[0].span, Some((Timestamp(s + t0), Timestamp(s + t1))));
        assert_eq!(ins[1].text, b);
        assert_eq!(ins[1].span, Some((Timestamp(s + t1), Timestamp(s + 2 * SEC))));
        assert_eq!(ep.instruction_at(Timestamp(s + t1 - 1)).map(|i| i.text.as_str()), Some(a));
        assert_eq!(ep.instruction_at(Timestamp(s + t1)).map(|i| i.text.as_str()), Some(b));
        // Cameras: every frame, every pixel.
        assert_eq!(ep.cameras.len(), 2);
        let front = ep.camera("front").expect("front");
        let wrist = ep.camera("wrist").expect("wrist");
        assert_eq!((front.role, wrist.role), (CameraRole::Exterior1, CameraRole::Wrist));
        assert_eq!((front.stamps.len(), wrist.stamps.len()), (10, 10));
        for f in 0..10 {
            assert_eq!(front.stamps[f], Timestamp(s + f as u64 * 200 * MS));
            assert_eq!(wrist.stamps[f], Timestamp(s + f as u64 * 200 * MS + 100 * MS));
            let fv = ep.frame(0, f).expect("front frame");
            let wv = ep.frame(1, f).expect("wrist frame");
            // a second read comes from the frame cache: the same image
            assert_eq!(ep.frame(0, f).expect("front frame again").image, fv.image);
            assert_eq!((fv.image.width, fv.image.height, wv.image.width), (16, 16, 16));
            for y in 0..16 {
                for x in 0..16 {
                    let i = (y * 16 + x) * 3;
                    assert_eq!(fv.image.data[i..i + 3], front_pixel(e, f, x, y), "front ep{e} f{f} ({x},{y})");
                    assert_eq!(wv.image.data[i..i + 3], wrist_pixel(e, f, x, y), "wrist ep{e} f{f} ({x},{y})");
                }
            }
        }
        // Random access by time: the frame shown at t is the last at or before it.
        let v = ep.frame_at("front", Timestamp(s + 450 * MS)).expect("frame_at");
        assert_eq!(v.stamp, Timestamp(s + 400 * MS));
        assert_eq!(v.image.data[0..3], front_pixel(e, 2, 0, 0));
        let v = ep.frame_at("wrist", Timestamp(s)).expect("before first");
        assert_eq!(v.stamp, Timestamp(s + 100 * MS));
    }
}

#[test]
fn python_fixture_reads_exactly() {
    let set = load_episodes(&fixture(), &topics()).expect("fixture");
    assert_eq!(set.index.method(), IndexMethod::Summary);
    assert_eq!(set.index.profile(), "ros2");
    assert_eq!(set.index.metadata_value("zima", "dataset"), Some("ros2_small"));
    check_fixture_set(&set);
}

#[test]
fn linear_scan_gives_the_same_episodes() {
    let opts = IndexOptions { force_linear_scan: true, inline_max_bytes: 0 };
    let index = Arc::new(McapIndex::open_with(&fixture(), &opts).expect("open"));
    assert_eq!(index.method(), IndexMethod::LinearScan);
    assert_eq!(index.message_count(), 128);
    check_fixture_set(&load_episodes_from_index(index, &topics()).expect("episodes"));
}

#[test]
fn default_topic_map_needs_roles_for_unknown_camera_names() {
    let err = load_episodes(&fixture(), &TopicMap::default()).expect_err("front has no role");
    let msg = err.to_string();
    assert!(matches!(err, DataError::CameraRole { .. }), "{msg}");
    assert!(msg.contains("ros2_small.mcap") && msg.contains("/front/image_raw"), "{msg}");
}

#[test]
fn topic_map_from_pipeline_config() {
    let table: toml::Table = toml::from_str(
        "component = \"mcap\"\naction = \"/cmd\"\n[cameras.front]\nrole = \"exterior_1\"\ntopic = \"/cam0\"\n",
    )
    .expect("toml");
    let params = zima_core::ComponentParams::new("pipe.toml", "topics", table);
    let t = TopicMap::from_params(&params).expect("topics");
    assert_eq!(t.action, "/cmd");
    assert_eq!(t.cameras["front"].topic.as_deref(), Some("/cam0"));
    let bad: toml::Table = toml::from_str("acton = \"/x\"\n").expect("toml");
    let err = TopicMap::from_params(&zima_core::ComponentParams::new("pipe.toml", "topics", bad)).expect_err("typo");
    assert!(err.to_string().contains("acton"), "{err}");
}

#[test]
fn inspect_report_of_the_fixture() {
    let r = inspect_report_with(&fixture(), &topics()).expect("report");
    assert_eq!(r["ok"], json!(true), "{r:#}");
    assert_eq!(r["indexed_with"], json!("summary"));
    assert_eq!(r["message_count"], json!(128));
    assert_eq!(r["duration_s"], json!(12.0));
    let counts: BTreeMap<String, u64> = r["topics"]
        .as_array()
        .expect("topics")
        .iter()
        .map(|t| (t["topic"].as_str().unwrap_or("").to_string(), t["count"].as_u64().unwrap_or(0)))
        .collect();
    assert_eq!(counts["/joint_states"], 40);
    assert_eq!(counts["/front/image_raw"], 20);
    assert_eq!(counts["/instruction"], 4);
    let eps = r["episodes"].as_array().expect("episodes");
    assert_eq!(eps.len(), 2);
    assert_eq!(eps[1]["id"], json!("ep1"));
    assert_eq!(eps[1]["complete"], json!(true));
    assert_eq!(eps[1]["duration_s"], json!(2.0));
    assert_eq!(eps[1]["message_counts"]["/action"], json!(20));
    assert_eq!(eps[1]["instructions"][1]["text"], json!("close the drawer"));
    assert_eq!(eps[1]["instructions"][1]["start_ns"], json!(start(1) + 1200 * MS));
    assert_eq!(eps[1]["instructions"][1]["end_ns"], json!(start(1) + 2 * SEC));
    assert_eq!(eps[0]["cameras"][0]["role"], json!("exterior_1"));
    // Default topic map: the report still works; the role gap is a warning, not an error.
    let r = inspect_report(&fixture()).expect("report");
    assert_eq!(r["ok"], json!(true));
    assert!(r["warnings"][0].as_str().unwrap_or("").contains("front"));
    assert_eq!(r["episodes"][0]["cameras"][0]["role"], json!(null));
    assert_eq!(r["episodes"][0]["joints"], json!(["j1", "j2", "j3"]));
}

/// What the writer test writes, plus its expectation for `read_back.py`.
struct Written {
    expect: Vec<serde_json::Value>,
}

fn rgb(e: usize, f: usize, w: usize, h: usize) -> Image {
    let mut data = Vec::new();
    for y in 0..h {
        for x in 0..w {
            data.extend_from_slice(&[(x * 20 + f) as u8, (y * 30 + e) as u8, (x * y + 7 * f) as u8]);
        }
    }
    Image { width: w, height: h, data }
}

fn write_dataset(path: &Path, episodes: usize, bgr: bool) -> Written {
    let topics = TopicMap::default();
    let mut w = EpisodeWriter::create(path, &topics.episode, WriterOptions { chunk_size: 2048, ..Default::default() })
        .expect("create");
    let mut expect = Vec::new();
    let mut meta = BTreeMap::new();
    meta.insert("embodiment".to_string(), "test_arm".to_string());
    w.write_metadata("zima", meta).expect("meta");
    for e in 0..episodes {
        let s = T0 + e as u64 * 5 * SEC;
        w.begin_episode(&format!("run{e}"), "test_arm", s).expect("begin");
        let begin = json!({"event": "begin", "episode": format!("run{e}"), "embodiment": "test_arm"}).to_string();
        expect.push(
            json!({"topic": "/episode", "log_time": s, "type": "std_msgs/msg/String", "fields": {"data": begin}}),
        );
        let text = format!("task {e}");
        w.write("/instruction", s, &RosString { data: text.clone() }).expect("instr");
        expect.push(
            json!({"topic": "/instruction", "log_time": s, "type": "std_msgs/msg/String", "fields": {"data": text}}),
        );
        for k in 0..8usize {
            let t = s + k as u64 * 50 * MS;
            let js = JointState {
                header: Header { stamp: Time::from_nanos(t), frame_id: "base".into() },
                name: vec!["j1".into(), "j2".into(), "j3".into()],
                position: (0..3).map(|j| position(e, k, j)).collect(),
                velocity: (0..3).map(|j| velocity(k, j)).collect(),
                effort: vec![],
            };
            w.write("/joint_states", t, &js).expect("js");
            expect.push(json!({"topic": "/joint_states", "log_time": t, "type": "sensor_msgs/msg/JointState",
                "fields": {"name": js.name, "position": js.position, "velocity": js.velocity, "effort": [],
                           "stamp_ns": t, "frame_id": "base"}}));
            let a = Float64MultiArray {
                dim: vec![MultiArrayDimension { label: "joints".into(), size: 3, stride: 3 }],
                data_offset: 0,
                data: (0..3).map(|j| action(e, k, j)).collect(),
            };
            w.write("/action", t, &a).expect("action");
            expect.push(json!({"topic": "/action", "log_time": t, "type": "std_msgs/msg/Float64MultiArray",
                "fields": {"data": a.data, "dim": [["joints", 3, 3]], "data_offset": 0}}));
            if k % 2 == 0 {
                let f = k / 2;
                let img = rgb(e, f, 12, 10);
                let raw = if bgr {
                    let mut data = img.data.clone();
                    for px in data.chunks_exact_mut(3) {
                        px.swap(0, 2);
                    }
                    RosImage {
                        header: Header { stamp: Time::from_nanos(t), frame_id: "front".into() },
                        height: 10,
                        width: 12,
                        encoding: "bgr8".into(),
                        is_bigendian: 0,
                        step: 36,
                        data,
                    }
                } else {
                    RosImage {
                        header: Header { stamp: Time::from_nanos(t), frame_id: "front".into() },
                        height: 10,
                        width: 12,
                        encoding: "rgb8".into(),
                        is_bigendian: 0,
                        step: 36,
                        data: img.data.clone(),
                    }
                };
                w.write("/head/image_raw", t, &raw).expect("raw");
                expect.push(json!({"topic": "/head/image_raw", "log_time": t, "type": "sensor_msgs/msg/Image",
                    "fields": {"height": 10, "width": 12, "encoding": raw.encoding, "step": 36,
                               "data_len": raw.data.len(), "data_sum": raw.data.iter().map(|&b| b as u64).sum::<u64>(),
                               "data_head": raw.data[..12].to_vec(), "stamp_ns": t}}));
                let png = encode_compressed(&img, CompressedFormat::Png).expect("png");
                let msg = RosCompressedImage {
                    header: Header { stamp: Time::from_nanos(t + MS), frame_id: "wrist".into() },
                    format: "png".into(),
                    data: png.clone(),
                };
                w.write("/wrist/image_raw/compressed", t + MS, &msg).expect("png msg");
                expect.push(json!({"topic": "/wrist/image_raw/compressed", "log_time": t + MS,
                    "type": "sensor_msgs/msg/CompressedImage",
                    "fields": {"format": "png", "data_len": png.len(), "data_sum": png.iter().map(|&b| b as u64).sum::<u64>(),
                               "data_head": png[..8].to_vec(), "stamp_ns": t + MS}}));
            }
        }
        let end = s + SEC;
        w.end_episode(end).expect("end");
        let endm = json!({"event": "end", "episode": format!("run{e}")}).to_string();
        expect.push(
            json!({"topic": "/episode", "log_time": end, "type": "std_msgs/msg/String", "fields": {"data": endm}}),
        );
    }
    let out = w.finish().expect("finish");
    assert_eq!(out, path);
    Written { expect }
}

fn check_written(set: &EpisodeSet, episodes: usize) {
    assert!(set.damage.is_none(), "{:?}", set.damage);
    assert_eq!(set.episodes.len(), episodes);
    for (e, ep) in set.episodes.iter().enumerate() {
        assert_eq!(ep.id, format!("run{e}"));
        assert_eq!(ep.joints.len(), 8);
        assert_eq!(ep.joints.position(7), [position(e, 7, 0), position(e, 7, 1), position(e, 7, 2)]);
        assert_eq!(ep.actions.action(3), [action(e, 3, 0), action(e, 3, 1), action(e, 3, 2)]);
        assert_eq!(ep.instructions.len(), 1);
        assert_eq!(ep.instructions[0].text, format!("task {e}"));
        assert_eq!(ep.cameras.len(), 2);
        for f in 0..4 {
            let head = ep.frame_at("head", ep.cameras[0].stamps[f]).expect("head");
            assert_eq!(head.role, CameraRole::Head);
            assert_eq!(head.image, rgb(e, f, 12, 10), "head ep{e} f{f}");
            assert_eq!(ep.frame(1, f).expect("wrist").image, rgb(e, f, 12, 10));
        }
    }
}

#[test]
fn writer_round_trip_in_rust_including_bgr8() {
    let dir = tempdir("writer-rt");
    let p = dir.join("rt.mcap");
    write_dataset(&p, 3, true);
    assert!(!dir.join("rt.mcap.partial").exists());
    let set = load_episodes(&p, &TopicMap::default()).expect("read back");
    assert_eq!(set.index.method(), IndexMethod::Summary);
    check_written(&set, 3);
    let r = inspect_report(&p).expect("inspect");
    assert_eq!(r["ok"], json!(true), "{r:#}");
    assert_eq!(r["episodes"].as_array().map(|a| a.len()), Some(3));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn writer_output_reads_in_python() {
    let python = std::env::var("ZIMA_PYTHON").ok().filter(|s| !s.is_empty());
    let Some(python) = python else {
        if std::env::var_os("CI").is_some() {
            panic!("CI is set but ZIMA_PYTHON is not: point it at a python with `mcap` and `mcap-ros2-support`");
        }
        eprintln!("skipping the Python read-back: set ZIMA_PYTHON to a python with mcap + mcap-ros2-support");
        return;
    };
    let dir = tempdir("writer-py");
    let p = dir.join("ours.mcap");
    let written = write_dataset(&p, 2, false);
    let expect = json!({"messages": written.expect, "metadata": {"zima": {"embodiment": "test_arm"}}});
    let ep = dir.join("expect.json");
    std::fs::write(&ep, serde_json::to_string(&expect).expect("json")).expect("write expect");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/read_back.py");
    let out = std::process::Command::new(&python).arg(&script).arg(&p).arg(&ep).output().expect("run python");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "read_back.py failed ({}):\n{stdout}\n{stderr}", out.status);
    let summary: serde_json::Value = serde_json::from_str(&stdout).expect("summary json");
    assert_eq!(summary["messages"], json!(expect["messages"].as_array().map(|a| a.len())));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn missing_topics_are_named() {
    let dir = tempdir("missing");
    let p = dir.join("no_action.mcap");
    let mut w = EpisodeWriter::create(&p, "/episode", WriterOptions::default()).expect("create");
    w.begin_episode("a", "test_arm", T0).expect("begin");
    let js = JointState { name: vec!["j1".into()], position: vec![0.0], ..Default::default() };
    w.write("/joint_states", T0 + 1, &js).expect("js");
    w.end_episode(T0 + 2).expect("end");
    w.finish().expect("finish");
    let err = load_episodes(&p, &TopicMap::default()).expect_err("no /action");
    let msg = err.to_string();
    assert!(matches!(&err, DataError::MissingTopic { topic, .. } if topic == "/action"), "{msg}");
    assert!(msg.contains("no_action.mcap") && msg.contains("'/action'"), "{msg}");
    // Instructions required but absent.
    let a = Float64MultiArray { data: vec![1.0], ..Default::default() };
    let p2 = dir.join("no_instr.mcap");
    let mut w = EpisodeWriter::create(&p2, "/episode", WriterOptions::default()).expect("create");
    w.write("/joint_states", T0, &js).expect("js");
    w.write("/action", T0, &a).expect("a");
    w.finish().expect("finish");
    let t = TopicMap { require_instruction: true, ..TopicMap::default() };
    let err = load_episodes(&p2, &t).expect_err("no instruction");
    assert!(err.to_string().contains("'/instruction' is missing"), "{err}");
    // A camera listed in the topic map but absent.
    let t = TopicMap::default().with_camera("left", CameraRole::LeftWrist);
    let err = load_episodes(&p2, &t).expect_err("no camera");
    assert!(err.to_string().contains("/left/image_raw or /left/image_raw/compressed"), "{err}");
    // Without markers the file is one episode named after it.
    let set = load_episodes(&p2, &TopicMap::default()).expect("one episode");
    assert_eq!(set.episodes.len(), 1);
    assert_eq!(set.episodes[0].id, "no_instr");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn mismatched_lengths_name_topic_and_message_index() {
    let dir = tempdir("mismatch");
    let write = |name: &str, bad_js: usize, bad_action: Option<usize>| {
        let p = dir.join(name);
        let mut w = EpisodeWriter::create(&p, "/episode", WriterOptions::default()).expect("create");
        w.begin_episode("a", "test_arm", T0).expect("begin");
        for k in 0..10 {
            let t = T0 + 1 + k as u64 * MS;
            let n = if k == bad_js { 2 } else { 3 };
            let js = JointState {
                name: vec!["j1".into(), "j2".into(), "j3".into()],
                position: vec![0.5; n],
                ..Default::default()
            };
            w.write("/joint_states", t, &js).expect("js");
            let m = if Some(k) == bad_action { 4 } else { 3 };
            w.write("/action", t, &Float64MultiArray { data: vec![0.0; m], ..Default::default() }).expect("a");
        }
        w.end_episode(T0 + SEC).expect("end");
        w.finish().expect("finish")
    };
    let p = write("names.mcap", 5, None);
    let err = load_episodes(&p, &TopicMap::default()).expect_err("mismatch");
    let msg = err.to_string();
    assert!(matches!(&err, DataError::Message { topic, index: 5, .. } if topic == "/joint_states"), "{msg}");
    assert!(msg.contains("names.mcap") && msg.contains("3 joint names but 2 positions"), "{msg}");
    let p = write("actions.mcap", 99, Some(7));
    let err = load_episodes(&p, &TopicMap::default()).expect_err("action dim");
    assert!(matches!(&err, DataError::Message { topic, index: 7, .. } if topic == "/action"), "{err}");
    // inspect reports it instead of failing.
    let r = inspect_report(&p).expect("report");
    assert_eq!(r["ok"], json!(false));
    assert!(r["errors"][0].as_str().unwrap_or("").contains("message 7"), "{r:#}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn writer_misuse_is_an_error() {
    let dir = tempdir("misuse");
    let p = dir.join("m.mcap");
    let mut w = EpisodeWriter::create(&p, "/episode", WriterOptions::default()).expect("create");
    assert!(w.end_episode(T0).is_err());
    w.begin_episode("a", "x", T0).expect("begin");
    assert!(w.begin_episode("b", "x", T0).is_err());
    w.write("/t", T0, &RosString { data: "x".into() }).expect("string");
    assert!(w.write("/t", T0, &Float64MultiArray::default()).is_err());
    assert!(w.finish().is_err(), "open episode");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn crash_after_an_ended_episode_keeps_it() {
    let dir = tempdir("crash");
    let p = dir.join("rec.mcap");
    let mut w = EpisodeWriter::create(&p, "/episode", WriterOptions::default()).expect("create");
    let js = |v: f64| JointState { name: vec!["j1".into()], position: vec![v], ..Default::default() };
    let a = Float64MultiArray { data: vec![1.0], ..Default::default() };
    w.begin_episode("ep0", "test_arm", T0).expect("begin");
    for k in 0..5 {
        w.write("/joint_states", T0 + k * MS, &js(k as f64)).expect("js");
        w.write("/action", T0 + k * MS, &a).expect("a");
    }
    w.end_episode(T0 + 10 * MS).expect("end flushes");
    w.begin_episode("ep1", "test_arm", T0 + SEC).expect("begin");
    w.write("/joint_states", T0 + SEC, &js(9.0)).expect("js");
    // "Crash": copy what is on disk now.
    let partial = dir.join("rec.mcap.partial");
    let crashed = dir.join("crashed.mcap");
    std::fs::copy(&partial, &crashed).expect("copy");
    drop(w);
    assert!(!p.exists(), "an unfinished writer never produces the final name");
    let set = load_episodes(&crashed, &TopicMap::default()).expect("crashed");
    assert_eq!(set.episodes.len(), 1);
    assert_eq!(set.episodes[0].joints.len(), 5);
    assert!(set.damage.as_ref().map(|d| d.to_string().contains("crashed.mcap")).unwrap_or(false), "{:?}", set.damage);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn lz4_and_uncompressed_chunks_read_back() {
    use zima_train::data::ChunkCompression;
    let dir = tempdir("compression");
    for (name, compression) in [("lz4.mcap", ChunkCompression::Lz4), ("none.mcap", ChunkCompression::None)] {
        let p = dir.join(name);
        let mut w =
            EpisodeWriter::create(&p, "/episode", WriterOptions { chunk_size: 512, compression }).expect("create");
        w.begin_episode("e", "test_arm", T0).expect("begin");
        for k in 0..20u64 {
            let js = JointState { name: vec!["j1".into()], position: vec![k as f64], ..Default::default() };
            w.write("/joint_states", T0 + k * MS, &js).expect("js");
            w.write("/action", T0 + k * MS, &Float64MultiArray { data: vec![k as f64], ..Default::default() })
                .expect("a");
            w.write_rgb_image("/head/image_raw", T0 + k * MS, "head", &rgb(0, k as usize, 4, 4)).expect("img");
        }
        w.end_episode(T0 + SEC).expect("end");
        w.finish().expect("finish");
        for linear in [false, true] {
            let opts = IndexOptions { force_linear_scan: linear, ..Default::default() };
            let index = Arc::new(McapIndex::open_with(&p, &opts).expect("open"));
            let set = load_episodes_from_index(index, &TopicMap::default()).expect("load");
            let ep = &set.episodes[0];
            assert_eq!(ep.joints.position(19), [19.0]);
            assert_eq!(ep.frame(0, 13).expect("frame").image, rgb(0, 13, 4, 4), "{name}");
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn actions_from_the_next_joint_state_without_an_action_topic() {
    // The fixture's recorded action at k is the joint position at k + 1: with the action topic
    // pointed nowhere, actions taken from the next joint state must give them back exactly.
    let next = TopicMap { action: "/no_such_topic".into(), action_source: ActionSource::NextState, ..topics() };
    let set = load_episodes(&fixture(), &next).expect("next-state actions");
    let recorded = load_episodes(&fixture(), &topics()).expect("fixture");
    assert_eq!(set.episodes.len(), 2);
    for (ep, rec) in set.episodes.iter().zip(&recorded.episodes) {
        assert_eq!((ep.actions.dim, ep.actions.len()), (3, 19));
        for k in 0..19 {
            assert_eq!(ep.actions.stamps[k], rec.actions.stamps[k]);
            assert_eq!(ep.actions.action(k), rec.actions.action(k), "{} k{k}", ep.id);
        }
        assert_eq!(ep.instructions.len(), 2);
    }
    // The default source names the missing topic and the way out.
    let missing = TopicMap { action: "/no_such_topic".into(), ..topics() };
    let err = load_episodes(&fixture(), &missing).expect_err("no action topic");
    assert!(err.to_string().contains("action_source = \"next_state\""), "{err}");
    // Inspection: unusable episodes still list their instructions; next_state states its lag.
    let r = inspect_report_with(&fixture(), &missing).expect("report");
    assert_eq!(r["ok"], json!(false));
    assert_eq!(r["episodes"][1]["instructions"][1]["text"], json!("close the drawer"));
    assert_eq!(r["episodes"][1]["instructions"][1]["start_ns"], json!(start(1) + 1200 * MS));
    let r = inspect_report_with(&fixture(), &next).expect("report");
    assert_eq!(r["ok"], json!(true), "{r:#}");
    let src = &r["episodes"][0]["action_source"];
    assert_eq!((&src["kind"], &src["lag_samples"]), (&json!("next_state"), &json!(1)));
    assert!((src["lag_s"].as_f64().expect("lag_s") - 0.1).abs() < 1e-9, "{src}");
    assert_eq!(r["episodes"][0]["actions"], json!(19));
    let r = inspect_report_with(&fixture(), &topics()).expect("report");
    assert_eq!(r["episodes"][0]["action_source"], json!({"kind": "topic", "topic": "/action"}));
    // A lag of 0 is refused; a lag past every joint state names the episode.
    let zero = TopicMap { action_lag: 0, ..next.clone() };
    assert!(load_episodes(&fixture(), &zero).expect_err("lag 0").to_string().contains("action_lag"));
    let long = TopicMap { action_lag: 20, ..next };
    let err = load_episodes(&fixture(), &long).expect_err("lag 20");
    assert!(err.to_string().contains("ep0") && err.to_string().contains("20 joint states"), "{err}");
}

#[test]
fn a_trajectory_controllers_command_topic_is_an_action_source() {
    use zima_train::data::ros2::{JointTrajectory, JointTrajectoryPoint};
    let dir = tempdir("trajectory");
    let p = dir.join("traj.mcap");
    let mut w = EpisodeWriter::create(&p, "/episode", WriterOptions::default()).expect("create");
    let names = ["j1", "j2", "finger"];
    w.begin_episode("e", "test_arm", T0).expect("begin");
    for k in 0..10u64 {
        let t = T0 + k * 10 * MS;
        let js = JointState {
            name: names.iter().map(|s| s.to_string()).collect(),
            position: vec![k as f64, 10.0 + k as f64, 0.01 * k as f64],
            ..Default::default()
        };
        w.write("/joint_states", t, &js).expect("js");
        // the arm controller names its joints in its own order and not the gripper
        let cmd = JointTrajectory {
            joint_names: vec!["j2".into(), "j1".into()],
            points: vec![JointTrajectoryPoint {
                positions: vec![20.0 + k as f64, 5.0 + k as f64],
                ..Default::default()
            }],
            ..Default::default()
        };
        w.write("/arm_controller/joint_trajectory", t + MS, &cmd).expect("cmd");
    }
    w.end_episode(T0 + SEC).expect("end");
    w.finish().expect("finish");
    let map = TopicMap { action: "/arm_controller/joint_trajectory".into(), ..TopicMap::default() };
    let set = load_episodes(&p, &map).expect("trajectory actions");
    let a = &set.episodes[0].actions;
    assert_eq!((a.dim, a.len()), (3, 10));
    for k in 0..10 {
        // (j1, j2) from the command, the finger at its joint state at the command's time
        assert_eq!(a.action(k), [5.0 + k as f64, 20.0 + k as f64, 0.01 * k as f64], "k{k}");
    }
    // a command naming none of the joints is refused, naming the topic and message
    let mut w = EpisodeWriter::create(&dir.join("other.mcap"), "/episode", WriterOptions::default()).expect("create");
    w.begin_episode("e", "test_arm", T0).expect("begin");
    let js = JointState { name: vec!["j1".into()], position: vec![0.0], ..Default::default() };
    w.write("/joint_states", T0, &js).expect("js");
    let cmd = JointTrajectory {
        joint_names: vec!["wheel".into()],
        points: vec![JointTrajectoryPoint { positions: vec![1.0], ..Default::default() }],
        ..Default::default()
    };
    w.write("/arm_controller/joint_trajectory", T0, &cmd).expect("cmd");
    w.end_episode(T0 + SEC).expect("end");
    let other = w.finish().expect("finish");
    let err = load_episodes(&other, &map).expect_err("no named joint");
    assert!(err.to_string().contains("names none of") && err.to_string().contains("joint_trajectory"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// A rosbag2 folder written by the Python `rosbags` package (`scripts/make_rosbag2_fixture.py`):
/// `metadata.yaml` + one MCAP file, no action topic, no episode markers.
fn bag(name: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name)
}

#[test]
fn a_rosbag2_folder_reads_as_its_mcap_files() {
    use zima_train::data::rosbag2;
    let dir = bag("ros2_bag");
    assert!(rosbag2::is_bag(&dir) && !rosbag2::is_bag(&fixture()));
    let info = rosbag2::open(&dir).expect("metadata.yaml");
    assert_eq!((info.storage.as_str(), info.version, info.message_count), ("mcap", Some(9), Some(31)));
    assert_eq!(info.files, vec![dir.join("ros2_bag.mcap")]);
    assert_eq!(rosbag2::expand(&[fixture(), dir.clone()]).expect("expand"), vec![fixture(), dir.join("ros2_bag.mcap")]);
    // the file is one episode; its actions are the next joint states
    let topics = TopicMap { action_source: ActionSource::NextState, ..TopicMap::default() }
        .with_camera("front", CameraRole::Exterior1);
    let set = load_episodes(&info.files[0], &topics).expect("episodes");
    assert_eq!(set.episodes.len(), 1);
    let ep = &set.episodes[0];
    assert_eq!(
        (ep.joints.names.clone(), ep.joints.len(), ep.actions.len()),
        (vec!["j1".into(), "j2".into(), "j3".into()], 20, 19)
    );
    for k in 0..19 {
        for j in 0..3 {
            assert_eq!(ep.joints.position(k)[j], 0.01 * k as f64 + 0.1 * j as f64, "k{k} j{j}");
            assert_eq!(ep.actions.action(k)[j], 0.01 * (k + 1) as f64 + 0.1 * j as f64, "k{k} j{j}");
        }
    }
    assert_eq!(ep.instructions.len(), 1);
    assert_eq!(ep.instructions[0].text, "wipe the table");
    let front = ep.camera("front").expect("front");
    assert_eq!(front.stamps.len(), 10);
    for f in 0..10 {
        let v = ep.frame(0, f).expect("frame");
        assert_eq!((v.image.width, v.image.height), (16, 16));
        for (x, y) in [(0, 0), (3, 7), (15, 15)] {
            let i = 3 * (16 * y + x);
            let want = [((16 * x + f) % 256) as u8, ((16 * y) % 256) as u8, ((x + y + 10 * f) % 256) as u8];
            assert_eq!(v.image.data[i..i + 3], want, "f{f} ({x},{y})");
        }
    }
    // inspection of the folder: its files, their episodes (naming the file), the instruction
    let r = inspect_report_with(&dir, &topics).expect("report");
    assert_eq!(r["ok"], json!(true), "{r:#}");
    assert_eq!(r["rosbag2"]["storage"], json!("mcap"));
    assert_eq!(r["files"].as_array().map(Vec::len), Some(1));
    assert_eq!(r["episodes"][0]["instructions"][0]["text"], json!("wipe the table"));
    assert_eq!(r["episodes"][0]["file"], json!(dir.join("ros2_bag.mcap").display().to_string()));
    assert_eq!(r["episodes"][0]["action_source"]["kind"], json!("next_state"));
    // without an action source the folder's report is not ok, and still lists the instruction
    let r =
        inspect_report_with(&dir, &TopicMap::default().with_camera("front", CameraRole::Exterior1)).expect("report");
    assert_eq!(r["ok"], json!(false));
    assert_eq!(r["episodes"][0]["instructions"][0]["text"], json!("wipe the table"));
}

#[test]
fn a_rosbag2_folder_zima_cannot_read_is_refused_by_name() {
    use zima_train::data::rosbag2;
    // the SQLite storage, written by `rosbags`
    let err = rosbag2::open(&bag("ros2_bag_sqlite3")).expect_err("sqlite3");
    assert!(err.to_string().contains("storage 'sqlite3'") && err.to_string().contains("ros2 bag convert"), "{err}");
    let err = inspect_report(&bag("ros2_bag_sqlite3")).expect_err("sqlite3 inspect");
    assert!(err.to_string().contains("sqlite3"), "{err}");
    // rosbag2's own compression, a listed file that is missing, and a file that is not YAML
    let dir = tempdir("rosbag2-refused");
    let meta = std::fs::read_to_string(bag("ros2_bag").join("metadata.yaml")).expect("metadata");
    std::fs::copy(bag("ros2_bag").join("ros2_bag.mcap"), dir.join("ros2_bag.mcap")).expect("copy");
    let cases = [
        (
            meta.replace("compression_mode: ''", "compression_mode: FILE")
                .replace("compression_format: ''", "compression_format: zstd"),
            "compression_mode 'file' (zstd)",
        ),
        (meta.replace("- ros2_bag.mcap", "- ros2_bag_1.mcap"), "lists 'ros2_bag_1.mcap'"),
        ("rosbag2_bagfile_information: [unclosed".to_string(), "not readable YAML"),
        ("other: 1\n".to_string(), "not a rosbag2 metadata file"),
    ];
    for (text, want) in cases {
        std::fs::write(dir.join("metadata.yaml"), &text).expect("write");
        let err = rosbag2::open(&dir).expect_err(want);
        assert!(err.to_string().contains(want), "{want}: {err}");
        assert!(err.to_string().contains("metadata.yaml"), "{err}");
    }
}
