//! Dataset ingest: robot episodes from MCAP files with ROS 2 messages, video-only sources,
//! dataset statistics (the normaliser fit) and a machine-readable inspection report.
//!
//! # MCAP / ROS 2 conventions
//!
//! Files use the `ros2` profile: every channel has message encoding `cdr` and a `ros2msg`
//! schema (the concatenated message definition with `MSG:` sections). All times are MCAP
//! **log times** in nanoseconds; header stamps are decoded but not used for alignment.
//! The topic names below are the defaults of [`TopicMap`], which a pipeline config can change.
//!
//! | topic (default) | type | meaning |
//! |---|---|---|
//! | `/<camera>/image_raw` | `sensor_msgs/msg/Image` | raw frames; encodings `rgb8`, `bgr8`, `rgba8`, `bgra8`, `mono8` |
//! | `/<camera>/image_raw/compressed` | `sensor_msgs/msg/CompressedImage` | PNG or JPEG frames (detected from the bytes) |
//! | `/joint_states` | `sensor_msgs/msg/JointState` | native state: `position` (and `velocity`) per `name`; the names must stay the same in an episode |
//! | `/action` | `std_msgs/msg/Float64MultiArray` | one native action vector per message in `data`, in the embodiment's action order (`trajectory_msgs/msg/JointTrajectoryPoint` is also accepted: its `positions`; and a commanded `trajectory_msgs/msg/JointTrajectory`, a trajectory controller's command topic: its first point's positions in the joint states' order, joints it does not name at their joint-state position) |
//! | `/instruction` | `std_msgs/msg/String` | each message starts a language segment that lasts until the next instruction or the episode's end |
//! | `/episode` | `std_msgs/msg/String` | episode boundary markers, see below |
//!
//! **Cameras.** A [`TopicMap`] lists cameras by name with their [`CameraRole`] (and optionally
//! an explicit topic); with no cameras listed, every `Image`/`CompressedImage` topic is a camera
//! named after its topic (`/front/image_raw` → `front`) whose role is looked up by that name
//! (`wrist`, `head`, …).
//!
//! **Episodes.** Several episodes per file are supported (a recorder appends, and a truncated
//! file keeps its complete episodes). The `/episode` topic carries JSON objects in
//! `std_msgs/msg/String.data`:
//! `{"event":"begin","episode":"<id>","embodiment":"<name>"}` opens an episode at its log time
//! and `{"event":"end","episode":"<id>"}` closes it. An episode holds the messages whose log time
//! lies in `[begin, end]`; it is **complete** once its end marker has been read, so writers must
//! write the end marker after the episode's last message ([`EpisodeWriter::end_episode`] does,
//! and flushes the chunk). A file without an `/episode` topic is one episode spanning all its
//! messages (named after the file), complete when the file has no damage. The embodiment name
//! comes from the begin marker, else from the file's MCAP metadata record `zima` (key
//! `embodiment`).
//!
//! **Damage.** A damaged chunk (or damaged bytes) between readable chunks is read past: the
//! stretch is reported ([`DataError::Skipped`], with its bytes and the log-time window it may
//! have held) and every episode that overlaps that window is dropped as incomplete, while the
//! episodes before and after it are kept. Where no readable chunk follows (a truncated file),
//! the file is indexed up to the damage, which is reported ([`DataError::Damaged`], with the
//! byte offset) next to the complete episodes that precede it ([`EpisodeSet`]); a chunk the
//! end of the file cuts through keeps the whole messages of its written part (decompressed up
//! to the cut).
//!
//! # Modules
//! - [`cdr`]: the CDR (XCDR1) codec; [`ros2`]: the message types and schema texts.
//! - [`mcap_io`]: [`McapIndex`] (index once, random access by time) and [`EpisodeWriter`].
//! - [`rosbag2`]: rosbag2 folders (`metadata.yaml` + MCAP files), read as their files.
//! - [`lerobot`]: LeRobot v3 datasets (parquet tables + MP4 videos), read as converted episodes.
//! - [`episode`]: [`TopicMap`], [`Episode`], [`load_episodes`].
//! - [`video_only`]: [`VideoOnlySource`] (image-sequence folders and image-only MCAP files).
//! - [`stats`]: [`fit_normalizer`], the library side of `zima stats`.
//! - [`inspect`]: [`inspect_report`], the library side of `zima dataset inspect`.

pub mod augment;
pub mod cdr;
pub mod clips;
pub mod episode;
pub mod inspect;
pub mod lerobot;
pub mod mcap_io;
pub mod prefetch;
pub mod ros2;
pub mod rosbag2;
pub mod stats;
pub mod video_only;

pub use augment::{AugmentConfig, AugmentParams, CropBox, Jitter, JitterConfig, SampleRng};
pub use clips::{
    load_video_episodes, Clip, ClipError, ClipLocation, ClipSampler, ClipSpec, Dataset, PackedClip, SkippedEpisode,
};
pub use episode::{
    load_episodes, load_episodes_from_index, ActionSeries, ActionSource, CameraSpec, CameraStream, Episode, EpisodeSet,
    JointSeries, TopicMap,
};
pub use inspect::{inspect_report, inspect_report_with};
pub use mcap_io::{
    encode_compressed, ChunkCompression, CompressedFormat, EpisodeWriter, IndexOptions, McapIndex, WriterOptions,
};
pub use prefetch::Prefetcher;
pub use stats::{fit_normalizer, fit_normalizer_files, FitReport};
pub use video_only::{VideoClip, VideoOnlySource, VideoOptions};

use std::path::{Path, PathBuf};
use zima_core::observation::CameraRole;

/// `paths` with every folder that stands for recordings replaced by its MCAP files: a rosbag2
/// folder by its storage files ([`rosbag2`]), a LeRobot dataset by its converted episodes
/// ([`lerobot`], which uses `topics`); other paths unchanged.
pub fn expand_sources(paths: &[PathBuf], topics: &TopicMap) -> Result<Vec<PathBuf>, DataError> {
    lerobot::expand(&rosbag2::expand(paths)?, topics)
}

/// Errors of dataset ingest. Each names the file and, where one is involved, the topic and the
/// message index (0-based, in log-time order on that topic).
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// The file could not be opened, read or written.
    #[error("{}: {source}", .path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file is not an MCAP file at all (bad magic, empty, unreadable header).
    #[error("{}: not a readable MCAP file: {message}", .path.display())]
    NotMcap {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The file is truncated or corrupt from `offset` on; what came before was kept.
    #[error("{}: damaged at byte {offset} of {size} (truncated or corrupt): {message}; the {kept} messages before it were kept", .path.display())]
    Damaged {
        /// The file.
        path: PathBuf,
        /// Byte offset of the first damaged record (the end of the last good one).
        offset: u64,
        /// File size.
        size: u64,
        /// The reader's message.
        message: String,
        /// Messages indexed before the damage.
        kept: u64,
    },
    /// Bytes `offset..end` are damaged and were read past: the messages before and after them
    /// are kept, those of `window` may be lost.
    #[error("{}: damaged bytes {offset}..{end} skipped ({message}); messages of {window} may be lost, the rest was read", .path.display())]
    Skipped {
        /// The file.
        path: PathBuf,
        /// First damaged byte.
        offset: u64,
        /// Where reading resumed (the next readable chunk).
        end: u64,
        /// The reader's message.
        message: String,
        /// The log-time window the stretch may have held.
        window: String,
    },
    /// A required topic is absent.
    #[error("{}: topic '{topic}' is missing ({what})", .path.display())]
    MissingTopic {
        /// The file.
        path: PathBuf,
        /// The topic (or the topics tried, separated by ` or `).
        topic: String,
        /// What it was needed for.
        what: String,
    },
    /// A topic has a schema other than the one its role needs.
    #[error("{}: topic '{topic}' has schema '{found}', expected {expected}", .path.display())]
    Schema {
        /// The file.
        path: PathBuf,
        /// The topic.
        topic: String,
        /// The schema name found.
        found: String,
        /// The accepted schema names.
        expected: String,
    },
    /// One message could not be decoded or is inconsistent (e.g. joint names vs positions).
    #[error("{}: topic '{topic}' message {index}: {message}", .path.display())]
    Message {
        /// The file.
        path: PathBuf,
        /// The topic.
        topic: String,
        /// Index of the message on its topic (log-time order).
        index: usize,
        /// What is wrong.
        message: String,
    },
    /// An episode-level problem (markers out of order, embodiment mismatch, …).
    #[error("{}: episode '{episode}': {message}", .path.display())]
    Episode {
        /// The file.
        path: PathBuf,
        /// The episode id.
        episode: String,
        /// What is wrong.
        message: String,
    },
    /// A camera without a role.
    #[error("{}: camera '{camera}' (topic '{topic}') has no role: list it under [topics.cameras] with one of {roles}", .path.display())]
    CameraRole {
        /// The file.
        path: PathBuf,
        /// The camera name.
        camera: String,
        /// Its topic.
        topic: String,
        /// The role names.
        roles: String,
    },
    /// Mapping through the embodiment failed.
    #[error("{}: episode '{episode}': {source}", .path.display())]
    Embodiment {
        /// The file.
        path: PathBuf,
        /// The episode id.
        episode: String,
        /// The embodiment's error.
        source: zima_core::EmbodimentError,
    },
    /// Fitting or saving the normaliser failed.
    #[error("{0}")]
    Normalizer(#[from] zima_core::normalizer::NormalizerError),
    /// The request itself is invalid (empty dataset, bad options, writer misuse).
    #[error("{}: {message}", .path.display())]
    Invalid {
        /// The file or folder.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

impl DataError {
    /// The file the error is about, when it names one.
    pub fn path(&self) -> Option<&Path> {
        match self {
            DataError::Io { path, .. }
            | DataError::NotMcap { path, .. }
            | DataError::Damaged { path, .. }
            | DataError::Skipped { path, .. }
            | DataError::MissingTopic { path, .. }
            | DataError::Schema { path, .. }
            | DataError::Message { path, .. }
            | DataError::Episode { path, .. }
            | DataError::CameraRole { path, .. }
            | DataError::Embodiment { path, .. }
            | DataError::Invalid { path, .. } => Some(path),
            DataError::Normalizer(_) => None,
        }
    }

    pub(crate) fn io(path: &Path, source: std::io::Error) -> DataError {
        DataError::Io { path: path.to_path_buf(), source }
    }

    pub(crate) fn invalid(path: &Path, message: impl Into<String>) -> DataError {
        DataError::Invalid { path: path.to_path_buf(), message: message.into() }
    }

    pub(crate) fn msg(path: &Path, topic: &str, index: usize, message: impl Into<String>) -> DataError {
        DataError::Message { path: path.to_path_buf(), topic: topic.to_string(), index, message: message.into() }
    }
}

pub(crate) fn role_names() -> String {
    CameraRole::ALL.iter().map(|r| r.name()).collect::<Vec<_>>().join(", ")
}
