//! LeRobot v3 datasets: what `lerobot` (0.4) records and the Hugging Face hub serves, read as
//! zima episodes.
//!
//! A dataset is a folder with `meta/info.json` (features, `fps`, path templates),
//! `meta/tasks.parquet` (the task strings), `meta/episodes/chunk-*/file-*.parquet` (per episode:
//! its rows in the data files, its tasks and, per camera, its stretch of a video file),
//! `data/chunk-*/file-*.parquet` (one row per frame: the state and action vectors, `timestamp`,
//! `frame_index`, `episode_index`, `task_index`) and `videos/<camera>/chunk-*/file-*.mp4` (one
//! MP4 per camera per file, several episodes after one another). Wherever zima takes
//! recordings (`[train] data` entries, `zima stats`, `zima dataset inspect`) a dataset folder
//! stands for its episodes.
//!
//! * **Episodes.** Each LeRobot episode becomes one zima episode (named `episode_<index>`),
//!   its frames at `timestamp` seconds from its start. Its instruction is the task of its
//!   frames (`task_index` → `meta/tasks.parquet`), a new instruction where the task changes.
//! * **State and action.** The `[topics.lerobot]` table of the pipeline config names the state
//!   and action features (defaults `observation.state`, `action`) and maps their entries to the
//!   embodiment's joints: `joints = { "shoulder_pan.pos" = "shoulder_pan" }`, or with a unit
//!   change `{ joint = "gripper", scale = 0.022, offset = -1.1 }` (native = recorded · scale +
//!   offset). An entry it does not list keeps its name without a trailing `.pos`, unscaled:
//!   LeRobot's `so_follower` names its motors as the SO-100 URDF names its joints, and records
//!   degrees with `use_degrees` (`scale = 0.017453292519943295` for radians). An action whose
//!   entries map to exactly the state's joints is one target per joint and follows them by
//!   name (written as a `JointTrajectory` command); any other action vector is taken in the
//!   feature's order, which must then be the embodiment's native action order.
//! * **Cameras.** Every feature of dtype `video` or `image` is a camera named after its key
//!   without `observation.images.` (`observation.images.front` → `front`), its role looked up
//!   by that name or given under `[topics.cameras]` as for MCAP recordings. Videos in AV1
//!   (LeRobot's default) and H.264 are decoded without system libraries (`video`); `image`
//!   features are PNG bytes in the data files.
//! * **Refused, by name:** a `codebase_version` other than `v3.x` (`lerobot`'s own converter
//!   upgrades v2.1 datasets), a state or action feature that is missing or not a vector of
//!   numbers, a camera's video that does not cover its episode's frames.
//!
//! # Decisions
//! * **Converted once, then read as MCAP.** Training samples clips at random times; an MP4 can
//!   only be read from its previous key frame on, so every clip would decode a stretch of
//!   video. The dataset is instead converted to zima's own episode files once (states,
//!   actions, instructions and JPEG frames (quality 90) in one MCAP file per episode, through
//!   [`EpisodeWriter`]) and those are what every reader uses. The converted files live in a
//!   cache folder keyed by the dataset's files (paths, sizes, modification times) and the
//!   `[topics]` settings, so a changed dataset or mapping is converted again and an unchanged
//!   one never is: `$ZIMA_CACHE_DIR`, else `$XDG_CACHE_HOME/zima`, else `~/.cache/zima`, under
//!   `lerobot/<folder name>-<key>/`. A conversion is written into a temporary folder and
//!   renamed into place, so a crash never leaves a partial cache and two processes converting
//!   at once agree on one result.
//! * The parquet tables are read with arrow-rs (`parquet`, `arrow-array`). The videos are
//!   decoded by crates that need no system library (`re_mp4` and `rav1d` in Rust, `openh264`
//!   compiling Cisco's C++ decoder from its bundled source), so every build of zima reads
//!   LeRobot datasets; FFmpeg (what LeRobot decodes with) would add a
//!   system dependency to every build for the HEVC and VP9 files LeRobot does not write by
//!   default.

pub mod export;
mod video;

pub use export::{export, ExportOptions, ExportReport};

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int16Type, Int32Type, Int64Type, Int8Type, UInt32Type, UInt64Type};
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::DataType;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::mcap_io::{CompressedFormat, EpisodeWriter, WriterOptions};
use super::ros2::{
    Float64MultiArray, Header, JointState, JointTrajectory, JointTrajectoryPoint, RosCompressedImage, RosString, Time,
};
use super::{DataError, TopicMap};

/// The metadata file of a LeRobot dataset, relative to its folder.
pub const INFO: &str = "meta/info.json";

/// Bumped whenever the converted files change for the same dataset and settings.
const CONVERTER_VERSION: u32 = 1;

/// The JPEG quality of converted frames.
const JPEG_QUALITY: u8 = 90;

/// How a dataset's features map to an embodiment (`[topics.lerobot]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LeRobotFeatures {
    /// The state feature (default `observation.state`).
    pub state: String,
    /// The action feature (default `action`); a dataset without it has no actions (take them
    /// from the state with `[topics] action_source = "next_state"`).
    pub action: String,
    /// Entry name (in the features' `names`) → joint, with an optional unit change.
    pub joints: BTreeMap<String, JointFeature>,
}

impl Default for LeRobotFeatures {
    fn default() -> Self {
        LeRobotFeatures { state: "observation.state".into(), action: "action".into(), joints: BTreeMap::new() }
    }
}

/// Where one recorded entry goes: a joint name, or a joint with a unit change.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum JointFeature {
    /// The joint's name; the value is taken as recorded.
    Name(String),
    /// The joint's name and `native = recorded · scale + offset`.
    Scaled {
        /// The joint's name.
        joint: String,
        /// Factor (default 1).
        #[serde(default = "unit_scale")]
        scale: f64,
        /// Offset after scaling (default 0).
        #[serde(default)]
        offset: f64,
    },
}

fn unit_scale() -> f64 {
    1.0
}

impl LeRobotFeatures {
    /// The joint name, scale and offset of the recorded entry `name`.
    pub fn joint(&self, name: &str) -> (String, f64, f64) {
        match self.joints.get(name) {
            Some(JointFeature::Name(j)) => (j.clone(), 1.0, 0.0),
            Some(JointFeature::Scaled { joint, scale, offset }) => (joint.clone(), *scale, *offset),
            None => (name.strip_suffix(".pos").unwrap_or(name).to_string(), 1.0, 0.0),
        }
    }
}

/// One feature of `meta/info.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Feature {
    /// `float32`, `int64`, `video`, `image`, …
    pub dtype: String,
    /// Its shape.
    pub shape: Vec<usize>,
    /// Entry names (vectors) or axis names (images), when given.
    pub names: Option<Vec<String>>,
    /// The video codec (`video.codec`), for videos.
    pub codec: Option<String>,
}

/// What `meta/info.json` says.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DatasetInfo {
    /// The dataset folder.
    pub dir: PathBuf,
    /// `codebase_version` (`v3.0`).
    pub codebase_version: String,
    /// `robot_type`, when given.
    pub robot_type: Option<String>,
    /// Frames per second.
    pub fps: f64,
    /// Episodes in the dataset.
    pub total_episodes: u64,
    /// Frames in the dataset.
    pub total_frames: u64,
    /// The features by key.
    pub features: BTreeMap<String, Feature>,
    /// The data file template (`data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet`).
    pub data_path: String,
    /// The video file template, when the dataset has videos.
    pub video_path: Option<String>,
}

impl DatasetInfo {
    /// The camera features (`video` and `image`), in key order: `(key, camera name)`.
    pub fn cameras(&self) -> Vec<(String, String)> {
        self.features
            .iter()
            .filter(|(_, f)| f.dtype == "video" || f.dtype == "image")
            .map(|(k, _)| (k.clone(), camera_name(k)))
            .collect()
    }
}

/// `observation.images.front` → `front`; other keys with their dots as underscores.
pub fn camera_name(key: &str) -> String {
    key.strip_prefix("observation.images.")
        .or_else(|| key.strip_prefix("observation."))
        .unwrap_or(key)
        .replace('.', "_")
}

/// One episode of `meta/episodes`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeMeta {
    /// `episode_index`.
    pub index: i64,
    /// Its tasks.
    pub tasks: Vec<String>,
    /// Frames.
    pub length: u64,
    /// The data file holding its rows (`data/chunk_index`, `data/file_index`).
    pub data_file: (i64, i64),
    /// Per camera key: the video file (chunk, file) and the episode's stretch of it, seconds.
    pub videos: BTreeMap<String, VideoSegment>,
}

/// An episode's stretch of one camera's video file.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct VideoSegment {
    /// `chunk_index` of the file.
    pub chunk: i64,
    /// `file_index` of the file.
    pub file: i64,
    /// First frame's time in the file (s).
    pub from: f64,
    /// End of the stretch (s).
    pub to: f64,
}

/// Whether `path` is a LeRobot dataset folder (a directory with `meta/info.json`).
pub fn is_dataset(path: &Path) -> bool {
    path.is_dir() && path.join(INFO).is_file()
}

/// Reads `meta/info.json` of the dataset `dir`; refuses versions zima does not read, naming
/// them.
pub fn open(dir: &Path) -> Result<DatasetInfo, DataError> {
    let path = dir.join(INFO);
    let text = std::fs::read_to_string(&path).map_err(|e| DataError::io(&path, e))?;
    let v: Value =
        serde_json::from_str(&text).map_err(|e| DataError::invalid(&path, format!("not readable JSON: {e}")))?;
    let invalid = |m: String| DataError::invalid(&path, m);
    let version = v["codebase_version"].as_str().ok_or_else(|| invalid("no `codebase_version`".into()))?.to_string();
    if !version.starts_with("v3.") {
        return Err(invalid(format!(
            "codebase_version '{version}': zima reads LeRobot v3 datasets (lerobot's `convert_dataset_v21_to_v30` upgrades v2.1)"
        )));
    }
    let fps =
        v["fps"].as_f64().filter(|f| f.is_finite() && *f > 0.0).ok_or_else(|| invalid("no positive `fps`".into()))?;
    let mut features = BTreeMap::new();
    for (key, f) in v["features"].as_object().ok_or_else(|| invalid("no `features`".into()))? {
        let shape = f["shape"]
            .as_array()
            .map(|s| s.iter().filter_map(Value::as_u64).map(|d| d as usize).collect())
            .unwrap_or_default();
        let names = match &f["names"] {
            Value::Array(a) => Some(a.iter().filter_map(|n| n.as_str().map(str::to_string)).collect()),
            // older writers: {"motors": [...]} or {"axes": [...]}
            Value::Object(o) => o
                .values()
                .next()
                .and_then(Value::as_array)
                .map(|a| a.iter().filter_map(|n| n.as_str().map(str::to_string)).collect()),
            _ => None,
        };
        features.insert(
            key.clone(),
            Feature {
                dtype: f["dtype"].as_str().unwrap_or("").to_string(),
                shape,
                names,
                codec: f["info"]["video.codec"].as_str().map(str::to_string),
            },
        );
    }
    Ok(DatasetInfo {
        dir: dir.to_path_buf(),
        codebase_version: version,
        robot_type: v["robot_type"].as_str().map(str::to_string),
        fps,
        total_episodes: v["total_episodes"].as_u64().unwrap_or(0),
        total_frames: v["total_frames"].as_u64().unwrap_or(0),
        features,
        data_path: v["data_path"].as_str().ok_or_else(|| invalid("no `data_path`".into()))?.to_string(),
        video_path: v["video_path"].as_str().map(str::to_string),
    })
}

/// Fills a path template (`{chunk_index:03d}`, `{file_index:03d}`, `{video_key}`).
fn fill(template: &str, chunk: i64, file: i64, video_key: &str) -> String {
    let mut out = String::with_capacity(template.len() + 8);
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let Some(close) = rest[open..].find('}') else {
            out.push_str(&rest[open..]);
            return out;
        };
        let field = &rest[open + 1..open + close];
        let (name, spec) = field.split_once(':').unwrap_or((field, ""));
        let width: usize = spec.trim_start_matches('0').trim_end_matches('d').parse().unwrap_or(0);
        match name {
            "chunk_index" => out.push_str(&format!("{chunk:0width$}")),
            "file_index" => out.push_str(&format!("{file:0width$}")),
            "episode_chunk" => out.push_str(&format!("{chunk:0width$}")),
            "video_key" => out.push_str(video_key),
            _ => out.push_str(&rest[open..open + close + 1]),
        }
        rest = &rest[open + close + 1..];
    }
    out.push_str(rest);
    out
}

/// The record batches of one parquet file.
fn read_parquet(path: &Path) -> Result<Vec<RecordBatch>, DataError> {
    let file = File::open(path).map_err(|e| DataError::io(path, e))?;
    let bad = |e: &dyn std::fmt::Display| DataError::invalid(path, format!("parquet: {e}"));
    let reader = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| bad(&e))?.build().map_err(|e| bad(&e))?;
    reader.map(|b| b.map_err(|e| bad(&e))).collect()
}

/// The parquet files under `dir` (recursively), sorted.
fn parquet_files(dir: &Path) -> Result<Vec<PathBuf>, DataError> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).map_err(|e| DataError::io(&d, e))? {
            let p = e.map_err(|e| DataError::io(&d, e))?.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x == "parquet") {
                out.push(p);
            }
        }
    }
    out.sort();
    Ok(out)
}

fn column<'a>(batch: &'a RecordBatch, name: &str, path: &Path) -> Result<&'a ArrayRef, DataError> {
    batch.column_by_name(name).ok_or_else(|| DataError::invalid(path, format!("no column '{name}'")))
}

/// Value `i` of a numeric array as f64.
fn number(a: &dyn Array, i: usize) -> Option<f64> {
    if a.is_null(i) {
        return None;
    }
    Some(match a.data_type() {
        DataType::Float64 => a.as_primitive::<Float64Type>().value(i),
        DataType::Float32 => a.as_primitive::<Float32Type>().value(i) as f64,
        DataType::Int64 => a.as_primitive::<Int64Type>().value(i) as f64,
        DataType::Int32 => a.as_primitive::<Int32Type>().value(i) as f64,
        DataType::Int16 => a.as_primitive::<Int16Type>().value(i) as f64,
        DataType::Int8 => a.as_primitive::<Int8Type>().value(i) as f64,
        DataType::UInt64 => a.as_primitive::<UInt64Type>().value(i) as f64,
        DataType::UInt32 => a.as_primitive::<UInt32Type>().value(i) as f64,
        _ => return None,
    })
}

/// A scalar numeric column.
fn numbers(batch: &RecordBatch, name: &str, path: &Path) -> Result<Vec<f64>, DataError> {
    let c = column(batch, name, path)?;
    (0..c.len())
        .map(|i| {
            number(c.as_ref(), i).ok_or_else(|| {
                DataError::invalid(path, format!("column '{name}' row {i}: not a number ({})", c.data_type()))
            })
        })
        .collect()
}

/// Row `i` of a list / fixed-size-list column of numbers.
fn vector(c: &dyn Array, i: usize) -> Option<Vec<f64>> {
    let values = match c.data_type() {
        DataType::FixedSizeList(..) => c.as_fixed_size_list().value(i),
        DataType::List(_) => c.as_list::<i32>().value(i),
        DataType::LargeList(_) => c.as_list::<i64>().value(i),
        _ => return number(c, i).map(|x| vec![x]),
    };
    (0..values.len()).map(|k| number(values.as_ref(), k)).collect()
}

/// Row `i` of a string or list-of-strings column.
fn strings(c: &dyn Array, i: usize) -> Vec<String> {
    if c.is_null(i) {
        return Vec::new();
    }
    match c.data_type() {
        DataType::Utf8 => vec![c.as_string::<i32>().value(i).to_string()],
        DataType::LargeUtf8 => vec![c.as_string::<i64>().value(i).to_string()],
        DataType::List(_) => {
            let v = c.as_list::<i32>().value(i);
            (0..v.len()).flat_map(|k| strings(v.as_ref(), k)).collect()
        }
        DataType::LargeList(_) => {
            let v = c.as_list::<i64>().value(i);
            (0..v.len()).flat_map(|k| strings(v.as_ref(), k)).collect()
        }
        _ => Vec::new(),
    }
}

/// `meta/tasks.parquet`: task index → task string. The string is the table's index column
/// (`__index_level_0__` as pandas writes it) or a `task` column.
pub fn tasks(info: &DatasetInfo) -> Result<BTreeMap<i64, String>, DataError> {
    let path = info.dir.join("meta/tasks.parquet");
    let mut out = BTreeMap::new();
    for b in read_parquet(&path)? {
        let idx = numbers(&b, "task_index", &path)?;
        let text = b
            .column_by_name("task")
            .or_else(|| b.column_by_name("__index_level_0__"))
            .ok_or_else(|| DataError::invalid(&path, "no task column ('task' or the index '__index_level_0__')"))?;
        for (i, k) in idx.iter().enumerate() {
            out.insert(*k as i64, strings(text.as_ref(), i).into_iter().next().unwrap_or_default());
        }
    }
    Ok(out)
}

/// `meta/episodes/*/*.parquet`, in episode order.
pub fn episodes(info: &DatasetInfo) -> Result<Vec<EpisodeMeta>, DataError> {
    let dir = info.dir.join("meta/episodes");
    let mut out = Vec::new();
    let cameras: Vec<String> =
        info.features.iter().filter(|(_, f)| f.dtype == "video").map(|(k, _)| k.clone()).collect();
    for path in parquet_files(&dir)? {
        for b in read_parquet(&path)? {
            let index = numbers(&b, "episode_index", &path)?;
            let length = numbers(&b, "length", &path)?;
            let chunk = numbers(&b, "data/chunk_index", &path)?;
            let file = numbers(&b, "data/file_index", &path)?;
            let task_col = b.column_by_name("tasks");
            let mut segs = BTreeMap::new();
            for cam in &cameras {
                let col = |what: &str| numbers(&b, &format!("videos/{cam}/{what}"), &path);
                segs.insert(
                    cam.clone(),
                    (col("chunk_index")?, col("file_index")?, col("from_timestamp")?, col("to_timestamp")?),
                );
            }
            for i in 0..b.num_rows() {
                let videos = segs
                    .iter()
                    .map(|(k, (c, f, a, z))| {
                        (k.clone(), VideoSegment { chunk: c[i] as i64, file: f[i] as i64, from: a[i], to: z[i] })
                    })
                    .collect();
                out.push(EpisodeMeta {
                    index: index[i] as i64,
                    tasks: task_col.map(|c| strings(c.as_ref(), i)).unwrap_or_default(),
                    length: length[i].max(0.0) as u64,
                    data_file: (chunk[i] as i64, file[i] as i64),
                    videos,
                });
            }
        }
    }
    out.sort_by_key(|e| e.index);
    if out.is_empty() {
        return Err(DataError::invalid(&dir, "lists no episode"));
    }
    Ok(out)
}

/// The frames of one episode from the data files.
#[derive(Debug, Default)]
struct Rows {
    frame: Vec<i64>,
    timestamp: Vec<f64>,
    task: Vec<i64>,
    state: Vec<Vec<f64>>,
    action: Vec<Vec<f64>>,
    /// Camera key → encoded image bytes per frame (`image` features).
    images: BTreeMap<String, Vec<Vec<u8>>>,
}

/// Reads every data file once; rows grouped by episode index, in frame order.
fn read_rows(info: &DatasetInfo, map: &LeRobotFeatures, eps: &[EpisodeMeta]) -> Result<BTreeMap<i64, Rows>, DataError> {
    let mut files: Vec<(i64, i64)> = eps.iter().map(|e| e.data_file).collect();
    files.sort();
    files.dedup();
    let image_keys: Vec<&String> = info.features.iter().filter(|(_, f)| f.dtype == "image").map(|(k, _)| k).collect();
    let has_action = info.features.contains_key(&map.action);
    let mut out: BTreeMap<i64, Rows> = BTreeMap::new();
    for (chunk, file) in files {
        let path = info.dir.join(fill(&info.data_path, chunk, file, ""));
        for b in read_parquet(&path)? {
            let ep = numbers(&b, "episode_index", &path)?;
            let frame = numbers(&b, "frame_index", &path)?;
            let ts = numbers(&b, "timestamp", &path)?;
            let task = match b.column_by_name("task_index") {
                Some(_) => numbers(&b, "task_index", &path)?,
                None => vec![0.0; b.num_rows()],
            };
            let state = column(&b, &map.state, &path)?;
            let action = if has_action { Some(column(&b, &map.action, &path)?) } else { None };
            for i in 0..b.num_rows() {
                let rows = out.entry(ep[i] as i64).or_default();
                rows.frame.push(frame[i] as i64);
                rows.timestamp.push(ts[i]);
                rows.task.push(task[i] as i64);
                let vec_of = |c: &ArrayRef, what: &str| {
                    vector(c.as_ref(), i).ok_or_else(|| {
                        DataError::invalid(
                            &path,
                            format!("feature '{what}' row {i}: not a vector of numbers ({})", c.data_type()),
                        )
                    })
                };
                rows.state.push(vec_of(state, &map.state)?);
                if let Some(a) = action {
                    rows.action.push(vec_of(a, &map.action)?);
                }
                for key in &image_keys {
                    let c = column(&b, key, &path)?;
                    let bytes = image_bytes(c.as_ref(), i)
                        .ok_or_else(|| DataError::invalid(&path, format!("image feature '{key}' row {i}: no bytes")))?;
                    rows.images.entry((*key).clone()).or_default().push(bytes);
                }
            }
        }
    }
    for rows in out.values_mut() {
        let mut order: Vec<usize> = (0..rows.frame.len()).collect();
        order.sort_by_key(|&i| rows.frame[i]);
        if order.iter().enumerate().any(|(k, &i)| k != i) {
            permute(&mut rows.frame, &order);
            permute(&mut rows.timestamp, &order);
            permute(&mut rows.task, &order);
            permute(&mut rows.state, &order);
            permute(&mut rows.action, &order);
            for v in rows.images.values_mut() {
                permute(v, &order);
            }
        }
    }
    Ok(out)
}

/// `v` reordered: element `k` becomes the old `v[order[k]]` (a shorter `v` keeps what it has).
fn permute<T>(v: &mut Vec<T>, order: &[usize]) {
    let mut old: Vec<Option<T>> = std::mem::take(v).into_iter().map(Some).collect();
    *v = order.iter().filter_map(|&i| old.get_mut(i).and_then(Option::take)).collect();
}

/// The encoded bytes of an `image` feature's row: a struct `{bytes, path}` or plain binary.
fn image_bytes(c: &dyn Array, i: usize) -> Option<Vec<u8>> {
    if c.is_null(i) {
        return None;
    }
    match c.data_type() {
        DataType::Struct(_) => {
            let s = c.as_struct();
            let bytes = s.column_by_name("bytes")?;
            image_bytes(bytes.as_ref(), i)
        }
        DataType::Binary => Some(c.as_binary::<i32>().value(i).to_vec()),
        DataType::LargeBinary => Some(c.as_binary::<i64>().value(i).to_vec()),
        _ => None,
    }
}

/// The episode files of the dataset `dir` converted to MCAP for `topics`: from the cache when
/// it holds them, else converted now (see the module docs).
pub fn episode_files(dir: &Path, topics: &TopicMap) -> Result<Vec<PathBuf>, DataError> {
    episode_files_in(dir, topics, &cache_root())
}

/// [`episode_files`] with the cache under `root` instead of [`cache_root`].
pub fn episode_files_in(dir: &Path, topics: &TopicMap, root: &Path) -> Result<Vec<PathBuf>, DataError> {
    let info = open(dir)?;
    let key = cache_key(&info, topics)?;
    let name = dir.canonicalize().ok().and_then(|d| d.file_name().map(|n| n.to_string_lossy().into_owned()));
    let target = root.join("lerobot").join(format!("{}-{key:016x}", name.unwrap_or_else(|| "dataset".into())));
    if let Some(files) = cached(&target) {
        return Ok(files);
    }
    let parent = target.parent().unwrap_or(&target).to_path_buf();
    std::fs::create_dir_all(&parent).map_err(|e| DataError::io(&parent, e))?;
    let tmp = parent.join(format!(
        ".{}.tmp-{}",
        target.file_name().map(|n| n.to_string_lossy()).unwrap_or_default(),
        std::process::id()
    ));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| DataError::io(&tmp, e))?;
    }
    let result = convert(&info, topics, &tmp);
    let names = match result {
        Ok(n) => n,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&tmp);
            return Err(e);
        }
    };
    let done = serde_json::json!({"dataset": dir.display().to_string(), "files": names});
    std::fs::write(tmp.join(DONE), done.to_string()).map_err(|e| DataError::io(&tmp, e))?;
    if std::fs::rename(&tmp, &target).is_err() {
        // another process finished first: use its result
        let _ = std::fs::remove_dir_all(&tmp);
    }
    cached(&target)
        .ok_or_else(|| DataError::invalid(&target, "the converted dataset is not in the cache after converting"))
}

const DONE: &str = "converted.json";

fn cached(dir: &Path) -> Option<Vec<PathBuf>> {
    let text = std::fs::read_to_string(dir.join(DONE)).ok()?;
    let v: Value = serde_json::from_str(&text).ok()?;
    let files: Vec<PathBuf> = v["files"].as_array()?.iter().filter_map(Value::as_str).map(|f| dir.join(f)).collect();
    files.iter().all(|f| f.is_file()).then_some(files)
}

/// `$ZIMA_CACHE_DIR`, `$XDG_CACHE_HOME/zima`, `~/.cache/zima`, else the temporary folder's
/// `zima-cache`.
pub fn cache_root() -> PathBuf {
    let var = |k: &str| std::env::var_os(k).filter(|v| !v.is_empty()).map(PathBuf::from);
    var("ZIMA_CACHE_DIR")
        .or_else(|| var("XDG_CACHE_HOME").map(|d| d.join("zima")))
        .or_else(|| var("HOME").map(|d| d.join(".cache").join("zima")))
        .unwrap_or_else(|| std::env::temp_dir().join("zima-cache"))
}

/// FNV-1a over the dataset's files (relative path, size, modification time), `info.json`
/// and the topic settings.
fn cache_key(info: &DatasetInfo, topics: &TopicMap) -> Result<u64, DataError> {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |bytes: &[u8]| {
        for b in bytes {
            h ^= *b as u64;
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
    };
    eat(&CONVERTER_VERSION.to_le_bytes());
    eat(serde_json::to_string(topics).unwrap_or_default().as_bytes());
    let mut files = Vec::new();
    let mut stack = vec![info.dir.join("meta"), info.dir.join("data"), info.dir.join("videos")];
    while let Some(d) = stack.pop() {
        let Ok(rd) = std::fs::read_dir(&d) else { continue };
        for e in rd {
            let p = e.map_err(|e| DataError::io(&d, e))?.path();
            if p.is_dir() {
                stack.push(p);
            } else {
                files.push(p);
            }
        }
    }
    files.sort();
    for f in files {
        let m = std::fs::metadata(&f).map_err(|e| DataError::io(&f, e))?;
        let rel = f.strip_prefix(&info.dir).unwrap_or(&f);
        eat(rel.to_string_lossy().as_bytes());
        eat(&m.len().to_le_bytes());
        let mtime = m.modified().ok().and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok()).map(|d| d.as_nanos());
        eat(&mtime.unwrap_or(0).to_le_bytes());
    }
    Ok(h)
}

/// Converts every episode of `info` into `out/episode_<index>.mcap`; returns the file names.
pub fn convert(info: &DatasetInfo, topics: &TopicMap, out: &Path) -> Result<Vec<String>, DataError> {
    let layout = Layout::of(info, &topics.lerobot)?;
    let task_names = tasks(info)?;
    let eps = episodes(info)?;
    let rows = read_rows(info, &topics.lerobot, &eps)?;
    let mut videos = video::Videos::default();
    std::fs::create_dir_all(out).map_err(|e| DataError::io(out, e))?;
    let mut names = Vec::with_capacity(eps.len());
    for ep in &eps {
        let Some(r) = rows.get(&ep.index) else {
            return Err(DataError::invalid(&info.dir, format!("episode {} has no rows in its data file", ep.index)));
        };
        let name = format!("episode_{:06}.mcap", ep.index);
        let mut w = EpisodeWriter::create(&out.join(&name), &topics.episode, WriterOptions::default())?;
        let mut meta = BTreeMap::new();
        meta.insert("dataset".to_string(), info.dir.display().to_string());
        meta.insert("episode_index".to_string(), ep.index.to_string());
        meta.insert("robot_type".to_string(), info.robot_type.clone().unwrap_or_default());
        w.write_metadata("lerobot", meta)?;
        // instructions: one where the task changes
        let mut last_task = None;
        for (i, task) in r.task.iter().enumerate() {
            if last_task != Some(*task) {
                let text = task_names.get(task).cloned().or_else(|| ep.tasks.first().cloned()).unwrap_or_default();
                w.write(&topics.instruction, t_ns(r.timestamp[i]), &RosString { data: text })?;
                last_task = Some(*task);
            }
        }
        layout.write_joints(&mut w, topics, r)?;
        for (key, cam) in &layout.cameras {
            let topic = topics
                .cameras
                .get(cam)
                .and_then(|c| c.topic.clone())
                .unwrap_or_else(|| TopicMap::compressed_topic(cam));
            let frames = camera_frames(info, ep, r, key, &mut videos)?;
            for (i, data) in frames.into_iter().enumerate() {
                let t = t_ns(r.timestamp[i]);
                let format = if data.starts_with(&[0x89, b'P', b'N', b'G']) { "png" } else { "jpeg" };
                let msg = RosCompressedImage {
                    header: Header { stamp: Time::from_nanos(t), frame_id: cam.clone() },
                    format: format.into(),
                    data,
                };
                w.write(&topic, t, &msg)?;
            }
        }
        w.finish()?;
        names.push(name);
    }
    Ok(names)
}

/// Seconds from the episode start → log time (ns).
fn t_ns(ts: f64) -> u64 {
    (ts.max(0.0) * 1e9).round() as u64
}

/// How a dataset's state and action entries become joint states and actions.
struct Layout {
    info_path: PathBuf,
    /// The state's joints with their unit change.
    joints: Vec<(String, f64, f64)>,
    /// The action's entries with theirs (no action feature: `None`).
    action: Option<Vec<(String, f64, f64)>>,
    /// Whether the action names exactly the state's joints: one target per joint, written as
    /// a `JointTrajectory` so that it follows the joints by name.
    per_joint: bool,
    /// The camera features: `(key, camera name)`.
    cameras: Vec<(String, String)>,
}

impl Layout {
    fn of(info: &DatasetInfo, map: &LeRobotFeatures) -> Result<Layout, DataError> {
        let info_path = info.dir.join(INFO);
        let state_feature = info.features.get(&map.state).ok_or_else(|| {
            DataError::invalid(&info_path, format!("no state feature '{}' ([topics.lerobot] state)", map.state))
        })?;
        let joints: Vec<_> = entry_names(state_feature, &map.state, &info_path)?.iter().map(|n| map.joint(n)).collect();
        let action: Option<Vec<_>> = match info.features.get(&map.action) {
            Some(f) => Some(entry_names(f, &map.action, &info_path)?.iter().map(|n| map.joint(n)).collect()),
            None => None,
        };
        let sorted = |v: &[(String, f64, f64)]| {
            let mut n: Vec<String> = v.iter().map(|j| j.0.clone()).collect();
            n.sort();
            n
        };
        let per_joint = action.as_ref().is_some_and(|a| !a.is_empty() && sorted(a) == sorted(&joints));
        Ok(Layout { info_path, joints, action, per_joint, cameras: info.cameras() })
    }

    /// The joint states and actions of one episode's rows.
    fn write_joints(&self, w: &mut EpisodeWriter, topics: &TopicMap, r: &Rows) -> Result<(), DataError> {
        let map = &topics.lerobot;
        let joint_names: Vec<String> = self.joints.iter().map(|j| j.0.clone()).collect();
        for (i, s) in r.state.iter().enumerate() {
            let t = t_ns(r.timestamp[i]);
            let msg = JointState {
                header: Header { stamp: Time::from_nanos(t), frame_id: String::new() },
                name: joint_names.clone(),
                position: scaled(s, &self.joints, &self.info_path, &map.state, i)?,
                velocity: Vec::new(),
                effort: Vec::new(),
            };
            w.write(&topics.joint_states, t, &msg)?;
            let (Some(a), Some(m)) = (r.action.get(i), &self.action) else { continue };
            let data = scaled(a, m, &self.info_path, &map.action, i)?;
            if self.per_joint {
                let point = JointTrajectoryPoint {
                    positions: data,
                    velocities: Vec::new(),
                    accelerations: Vec::new(),
                    effort: Vec::new(),
                    time_from_start: Time::from_nanos(0),
                };
                let msg = JointTrajectory {
                    header: Header { stamp: Time::from_nanos(t), frame_id: String::new() },
                    joint_names: m.iter().map(|j| j.0.clone()).collect(),
                    points: vec![point],
                };
                w.write(&topics.action, t, &msg)?;
            } else {
                w.write(&topics.action, t, &Float64MultiArray { dim: Vec::new(), data_offset: 0, data })?;
            }
        }
        Ok(())
    }
}

/// One camera's encoded frames for an episode's rows: the `image` feature's bytes, or its
/// video stretch decoded and JPEG-encoded.
fn camera_frames(
    info: &DatasetInfo,
    ep: &EpisodeMeta,
    r: &Rows,
    key: &str,
    videos: &mut video::Videos,
) -> Result<Vec<Vec<u8>>, DataError> {
    let frames: Vec<Vec<u8>> = match info.features.get(key).map(|f| f.dtype.as_str()) {
        Some("image") => r.images.get(key).cloned().unwrap_or_default(),
        _ => {
            let seg = ep.videos.get(key).ok_or_else(|| {
                DataError::invalid(&info.dir, format!("episode {}: no video stretch for '{key}'", ep.index))
            })?;
            let template = info.video_path.as_deref().ok_or_else(|| {
                DataError::invalid(&info.dir.join(INFO), format!("'{key}' is a video but there is no `video_path`"))
            })?;
            let video = info.dir.join(fill(template, seg.chunk, seg.file, key));
            let images = videos.segment(&video, seg, info.fps, &r.timestamp)?;
            images
                .iter()
                .map(|img| super::mcap_io::encode_compressed(img, CompressedFormat::Jpeg(JPEG_QUALITY)))
                .collect::<Result<_, _>>()
                .map_err(|e| DataError::invalid(&video, e))?
        }
    };
    if frames.len() != r.timestamp.len() {
        return Err(DataError::invalid(
            &info.dir,
            format!("episode {} camera '{key}': {} images for {} frames", ep.index, frames.len(), r.timestamp.len()),
        ));
    }
    Ok(frames)
}

fn entry_names(f: &Feature, key: &str, path: &Path) -> Result<Vec<String>, DataError> {
    let dim = f.shape.iter().product::<usize>();
    match &f.names {
        Some(n) if n.len() == dim => Ok(n.clone()),
        Some(n) => Err(DataError::invalid(path, format!("feature '{key}' has {} names for {dim} values", n.len()))),
        None => Ok((0..dim).map(|i| format!("{key}.{i}")).collect()),
    }
}

fn scaled(v: &[f64], map: &[(String, f64, f64)], path: &Path, key: &str, row: usize) -> Result<Vec<f64>, DataError> {
    if v.len() != map.len() {
        return Err(DataError::invalid(
            path,
            format!("feature '{key}' frame {row}: {} values, info.json names {}", v.len(), map.len()),
        ));
    }
    Ok(v.iter().zip(map).map(|(x, (_, s, o))| x * s + o).collect())
}

/// `paths` with every LeRobot dataset folder replaced by its converted episode files (see
/// [`episode_files`]); other paths unchanged.
pub fn expand(paths: &[PathBuf], topics: &TopicMap) -> Result<Vec<PathBuf>, DataError> {
    let mut out = Vec::with_capacity(paths.len());
    for p in paths {
        if is_dataset(p) {
            out.extend(episode_files(p, topics)?);
        } else {
            out.push(p.clone());
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn path_templates_fill_like_python_format() {
        assert_eq!(
            fill("data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet", 2, 17, ""),
            "data/chunk-002/file-017.parquet"
        );
        assert_eq!(
            fill(
                "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
                0,
                1,
                "observation.images.front"
            ),
            "videos/observation.images.front/chunk-000/file-001.mp4"
        );
        assert_eq!(fill("a/{unknown}/b", 0, 0, ""), "a/{unknown}/b");
    }

    #[test]
    fn entries_map_by_name_with_units() {
        let mut f = LeRobotFeatures::default();
        assert_eq!(f.joint("shoulder_pan.pos"), ("shoulder_pan".into(), 1.0, 0.0));
        f.joints
            .insert("gripper.pos".into(), JointFeature::Scaled { joint: "gripper".into(), scale: 0.5, offset: -1.0 });
        f.joints.insert("x".into(), JointFeature::Name("y".into()));
        assert_eq!(f.joint("gripper.pos"), ("gripper".into(), 0.5, -1.0));
        assert_eq!(f.joint("x"), ("y".into(), 1.0, 0.0));
        let t: LeRobotFeatures =
            toml::from_str("joints = { a = \"b\", \"c.pos\" = { joint = \"c\", scale = 2.0 } }").expect("parse");
        assert_eq!(t.joint("c.pos"), ("c".into(), 2.0, 0.0));
        assert_eq!(t.state, "observation.state");
    }

    #[test]
    fn camera_keys_name_cameras() {
        assert_eq!(camera_name("observation.images.front"), "front");
        assert_eq!(camera_name("observation.images.cam.left"), "cam_left");
        assert_eq!(camera_name("observation.image"), "image");
    }
}
