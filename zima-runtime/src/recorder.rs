//! Recording a run to MCAP: every observation, instruction, command, raw and projected chunk,
//! and the timing of each Fast chunk and Slow rollout, with ROS 2 schemas where they exist, so
//! Foxglove and the Python `mcap` reader open it and zima's own dataset reader reads it back.
//!
//! | topic | type | what |
//! |---|---|---|
//! | `/joint_states` | `sensor_msgs/msg/JointState` | measured state at each tick |
//! | `/<camera>/image_raw` | `sensor_msgs/msg/Image` (`rgb8`) | every camera view |
//! | `/instruction` | `std_msgs/msg/String` | the instruction, when it changes |
//! | `/joint_command` | `trajectory_msgs/msg/JointTrajectory` | the command sent at each tick (1 point) |
//! | `/action` | `std_msgs/msg/Float64MultiArray` | the same command (what dataset readers train on) |
//! | `/zima/chunk_raw` | `trajectory_msgs/msg/JointTrajectory` | each Fast chunk as the model produced it |
//! | `/zima/chunk_projected` | `trajectory_msgs/msg/JointTrajectory` | the same chunk after the safety projection |
//! | `/zima/timing` | `std_msgs/msg/String` (JSON) | per chunk: latency, ages, outcome; per rollout: latency |
//!
//! One run is one episode (begin/end markers on `/episode`). The file is written to
//! `<path>.partial` and renamed on [`Recorder::finish`] (atomic); writing happens on the
//! recorder's own thread, fed by a bounded channel, so recording never blocks control — when
//! the channel is full, the event is counted as dropped and reported.

use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::sync::Arc;
use std::thread::JoinHandle;
use zima_core::observation::CameraView;
use zima_train::data::ros2::{
    Float64MultiArray, Header, JointState, JointTrajectory, JointTrajectoryPoint, RosString, Time,
};
use zima_train::data::{DataError, EpisodeWriter, WriterOptions};

/// One thing to record.
#[derive(Debug, Clone)]
pub enum RecordEvent {
    /// An observation at a tick.
    Observation {
        /// Log time (ns).
        t_ns: u64,
        /// Measured state.
        state: Vec<f64>,
        /// Measured velocity.
        velocity: Option<Vec<f64>>,
        /// Camera views.
        views: Arc<Vec<CameraView>>,
        /// Current instruction.
        instruction: String,
    },
    /// The command sent at a tick.
    Command {
        /// Log time (ns).
        t_ns: u64,
        /// The command.
        command: Vec<f64>,
    },
    /// A Fast chunk, raw and projected (`[H, n]` row-major each).
    Chunk {
        /// Log time (ns).
        t_ns: u64,
        /// Raw chunk from the model.
        raw: Vec<f64>,
        /// Projected chunk.
        projected: Vec<f64>,
        /// JSON timing/outcome record.
        timing: String,
    },
    /// A timing record (JSON) of a Slow rollout or anything else.
    Timing {
        /// Log time (ns).
        t_ns: u64,
        /// JSON text.
        json: String,
    },
}

/// A running recorder.
pub struct Recorder {
    tx: Option<SyncSender<RecordEvent>>,
    thread: Option<JoinHandle<Result<(PathBuf, u64), DataError>>>,
    dropped: Arc<std::sync::atomic::AtomicU64>,
}

/// What [`Recorder::finish`] reports.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordingSummary {
    /// The finished file.
    pub path: PathBuf,
    /// Events written.
    pub written: u64,
    /// Events dropped because the channel was full.
    pub dropped: u64,
}

fn stamp(t_ns: u64) -> Header {
    Header { stamp: Time::from_nanos(t_ns), frame_id: String::new() }
}

fn trajectory(names: &[String], values: &[f64], dt: f64) -> JointTrajectory {
    let n = names.len().max(1);
    let points = values
        .chunks(n)
        .enumerate()
        .map(|(i, p)| {
            let t = dt * (i + 1) as f64;
            JointTrajectoryPoint {
                positions: p.to_vec(),
                time_from_start: Time { sec: t.trunc() as i32, nanosec: (t.fract() * 1e9) as u32 },
                ..Default::default()
            }
        })
        .collect();
    JointTrajectory { header: Header::default(), joint_names: names.to_vec(), points }
}

impl Recorder {
    /// Starts recording episode `episode` of `embodiment` (native joint names `names`, control
    /// period `dt` s) to `path`.
    pub fn start(
        path: &Path,
        episode: &str,
        embodiment: &str,
        names: Vec<String>,
        dt: f64,
    ) -> Result<Recorder, DataError> {
        let mut w = EpisodeWriter::create(path, "/episode", WriterOptions::default())?;
        w.begin_episode(episode, embodiment, 0)?;
        let (tx, rx): (SyncSender<RecordEvent>, Receiver<RecordEvent>) = sync_channel(1024);
        let thread = std::thread::spawn(move || -> Result<(PathBuf, u64), DataError> {
            let mut written = 0u64;
            let mut last_instruction = String::new();
            let mut last_t = 0u64;
            for ev in rx {
                match ev {
                    RecordEvent::Observation { t_ns, state, velocity, views, instruction } => {
                        let js = JointState {
                            header: stamp(t_ns),
                            name: names.clone(),
                            position: state,
                            velocity: velocity.unwrap_or_default(),
                            effort: vec![],
                        };
                        w.write("/joint_states", t_ns, &js)?;
                        for v in views.iter() {
                            w.write_rgb_image(&format!("/{}/image_raw", v.name), t_ns, &v.name, &v.image)?;
                        }
                        if instruction != last_instruction {
                            w.write("/instruction", t_ns, &RosString { data: instruction.clone() })?;
                            last_instruction = instruction;
                        }
                        last_t = last_t.max(t_ns);
                    }
                    RecordEvent::Command { t_ns, command } => {
                        w.write("/joint_command", t_ns, &trajectory(&names, &command, dt))?;
                        w.write("/action", t_ns, &Float64MultiArray { data: command, ..Default::default() })?;
                        last_t = last_t.max(t_ns);
                    }
                    RecordEvent::Chunk { t_ns, raw, projected, timing } => {
                        w.write("/zima/chunk_raw", t_ns, &trajectory(&names, &raw, dt))?;
                        w.write("/zima/chunk_projected", t_ns, &trajectory(&names, &projected, dt))?;
                        w.write("/zima/timing", t_ns, &RosString { data: timing })?;
                        last_t = last_t.max(t_ns);
                    }
                    RecordEvent::Timing { t_ns, json } => {
                        w.write("/zima/timing", t_ns, &RosString { data: json })?;
                        last_t = last_t.max(t_ns);
                    }
                }
                written += 1;
            }
            w.end_episode(last_t + 1)?;
            Ok((w.finish()?, written))
        });
        Ok(Recorder { tx: Some(tx), thread: Some(thread), dropped: Arc::new(Default::default()) })
    }

    /// A cheap handle for the threads that record.
    pub fn sink(&self) -> RecordSink {
        RecordSink { tx: self.tx.clone(), dropped: self.dropped.clone() }
    }

    /// Ends the episode, writes the summary and renames the file into place.
    pub fn finish(mut self) -> Result<RecordingSummary, DataError> {
        self.tx.take();
        let handle = self
            .thread
            .take()
            .ok_or_else(|| DataError::Invalid { path: PathBuf::new(), message: "recorder already finished".into() })?;
        let (path, written) = handle
            .join()
            .map_err(|_| DataError::Invalid { path: PathBuf::new(), message: "recorder thread panicked".into() })??;
        Ok(RecordingSummary { path, written, dropped: self.dropped.load(std::sync::atomic::Ordering::Relaxed) })
    }
}

/// Where threads send [`RecordEvent`]s; never blocks.
#[derive(Clone)]
pub struct RecordSink {
    tx: Option<SyncSender<RecordEvent>>,
    dropped: Arc<std::sync::atomic::AtomicU64>,
}

impl RecordSink {
    /// A sink that records nothing.
    pub fn none() -> RecordSink {
        RecordSink { tx: None, dropped: Arc::new(Default::default()) }
    }

    /// Sends an event (dropped and counted when the recorder is behind).
    pub fn send(&self, ev: RecordEvent) {
        if let Some(tx) = &self.tx {
            match tx.try_send(ev) {
                Ok(()) => {}
                Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => {
                    self.dropped.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                }
            }
        }
    }

    /// Whether anything is recorded.
    pub fn active(&self) -> bool {
        self.tx.is_some()
    }
}
