//! An executor run recorded to MCAP, read back by zima's dataset reader and by Python `mcap`.

use std::sync::Arc;
use std::time::Duration;
use zima_core::embodiment::{DimLimit, Limits, NativeChunk};
use zima_core::model::Guidance;
use zima_core::observation::{CameraRole, CameraView, Image, Timestamp};
use zima_runtime::executor::{Executor, ExecutorConfig, FastBranch, Robot, RobotObservation, RuntimeError};
use zima_runtime::recorder::Recorder;
use zima_runtime::safety::{SafetyConfig, SafetyProjector};
use zima_train::data::{load_episodes, TopicMap};

struct Cam {
    q: Vec<f64>,
    frame: u8,
}

impl Robot for Cam {
    fn observe(&mut self) -> Result<RobotObservation, RuntimeError> {
        self.frame = self.frame.wrapping_add(1);
        let image = Image::filled(8, 8, [self.frame, 10, 20]);
        Ok(RobotObservation {
            views: vec![CameraView { name: "wrist".into(), role: CameraRole::Wrist, image, stamp: Timestamp(0) }],
            state: self.q.clone(),
            velocity: None,
            instruction: "wave".into(),
            stamp: Timestamp(0),
        })
    }
    fn command(&mut self, c: &[f64]) -> Result<(), RuntimeError> {
        self.q = c.to_vec();
        Ok(())
    }
}

struct Wave;

impl FastBranch for Wave {
    fn horizon(&self) -> usize {
        6
    }
    fn chunk(
        &self,
        obs: &RobotObservation,
        _g: Option<&Guidance>,
        prefix: &[Vec<f64>],
        _seed: u64,
    ) -> Result<NativeChunk, RuntimeError> {
        let mut values: Vec<f64> = prefix.iter().flatten().copied().collect();
        let mut x = prefix.last().cloned().unwrap_or_else(|| obs.state.clone());
        for _ in prefix.len()..6 {
            x[0] += 0.01;
            values.extend(&x);
        }
        Ok(NativeChunk { dim: 2, values })
    }
}

#[test]
fn a_run_records_to_mcap_that_both_readers_open() {
    let dir = std::env::temp_dir().join(format!("zima-rec-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let path = dir.join("run.mcap");
    let names = vec!["a".to_string(), "b".to_string()];
    let recorder = Recorder::start(&path, "run0", "test2", names.clone(), 1.0 / 50.0).expect("recorder");
    let limits = Limits {
        dims: names
            .iter()
            .map(|n| DimLimit { name: n.clone(), lower: -1.0, upper: 1.0, velocity: 2.0, acceleration: 50.0 })
            .collect(),
        workspace: vec![],
    };
    let safety =
        SafetyProjector::from_limits(&limits, &SafetyConfig { dt: 0.02, workspace: false, ..Default::default() })
            .expect("safety");
    let cfg = ExecutorConfig { control_hz: 50.0, slow_hz: 1.0, ..Default::default() };
    let exec = Executor::start_recording(
        Cam { q: vec![0.0, 0.0], frame: 0 },
        None,
        Arc::new(Wave),
        safety,
        cfg,
        recorder.sink(),
    )
    .expect("start");
    std::thread::sleep(Duration::from_millis(600));
    let (_robot, report) = exec.stop().expect("stop");
    let summary = recorder.finish().expect("finish");
    assert_eq!(summary.path, path);
    assert_eq!(summary.dropped, 0);
    assert!(!dir.join("run.mcap.partial").exists(), "renamed into place");
    let ticks = report.ticks.len();
    assert!(ticks > 10);

    // zima's reader: one complete episode with every tick's state, frame and command.
    let set = load_episodes(&path, &TopicMap::default()).expect("read back");
    assert_eq!(set.episodes.len(), 1, "{:?}", set.warnings);
    let ep = &set.episodes[0];
    assert_eq!(ep.embodiment.as_deref(), Some("test2"));
    assert_eq!(ep.joints.stamps.len(), ticks);
    assert_eq!(ep.actions.stamps.len(), ticks);
    assert_eq!(ep.actions.dim, 2);
    for (sent, rec) in report.ticks.iter().zip(ep.actions.values.chunks(2)) {
        assert_eq!(sent.command.as_slice(), rec);
    }
    assert_eq!(ep.instructions.first().map(|i| i.text.as_str()), Some("wave"));

    // Python's reader.
    let Ok(py) = std::env::var("ZIMA_PYTHON") else {
        assert!(std::env::var("CI").is_err(), "ZIMA_PYTHON must be set in CI");
        eprintln!("skipping the Python half: set ZIMA_PYTHON");
        return;
    };
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/python/read_recording.py");
    let out = std::process::Command::new(py).arg(script).arg(&path).output().expect("python");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    assert_eq!(v["counts"]["/joint_states"].as_u64(), Some(ticks as u64));
    assert_eq!(v["counts"]["/joint_command"].as_u64(), Some(ticks as u64));
    assert_eq!(v["counts"]["/wrist/image_raw"].as_u64(), Some(ticks as u64));
    assert_eq!(v["first"]["/wrist/image_raw"], serde_json::json!([8, 8, "rgb8"]));
    assert!(v["counts"]["/zima/chunk_projected"].as_u64().unwrap_or(0) > 0);
    // the first timing record is the session's (branch, cameras, executor settings: what
    // `zima replay` rebuilds); chunk records follow
    assert!(v["first"]["/zima/timing"].as_str().unwrap_or("").contains("\"session\""), "{v}");
    assert!(
        v["counts"]["/zima/timing"].as_u64().unwrap_or(0) > v["counts"]["/zima/chunk_projected"].as_u64().unwrap_or(0),
        "{v}"
    );
    std::fs::remove_dir_all(&dir).ok();
}
