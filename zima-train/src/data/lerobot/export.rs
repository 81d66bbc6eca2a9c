//! `zima dataset export-lerobot`: zima episodes written as a LeRobot v3 dataset that `lerobot`
//! loads (`LeRobotDataset(repo_id, root=…)`).
//!
//! Every complete robot episode of the given recordings becomes one LeRobot episode, sampled
//! at a fixed `fps` (default: the first camera's mean frame rate, rounded): frame `k` lies
//! `k / fps` seconds after the episode's first instant at which every stream (joint states,
//! actions, each camera) has a value, and carries each stream's latest value at or before it
//! (0.1 ms of slack for stamps rounded from float32 seconds).
//! Written: `observation.state` (float32, the joint states' names), `action` (float32, named
//! after the joints when it has one value per joint, else `action_<i>`), one `image` feature
//! per camera (`observation.images.<camera>`, PNG bytes in the data file: no video encoder is
//! needed, and `lerobot` reads them like its own), the instruction at each frame as its task,
//! and `meta/info.json`, `meta/tasks.parquet`, `meta/episodes/…parquet`, `meta/stats.json`
//! (min, max, mean, std, count of the state and action). Values are in the embodiment's native
//! units, as zima stores them. Episodes whose joints, action size or cameras differ from the
//! first one's are left out and reported. The dataset is written to a temporary folder and
//! renamed to `out`, which must not exist.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::builder::{ListBuilder, StringBuilder};
use arrow_array::{
    ArrayRef, BinaryArray, FixedSizeListArray, Float32Array, Int64Array, LargeStringArray, RecordBatch, StringArray,
    StructArray,
};
use arrow_schema::{DataType, Field, Fields, Schema};
use parquet::arrow::ArrowWriter;
use serde::Serialize;
use serde_json::json;
use zima_core::observation::Timestamp;

use super::super::mcap_io::{encode_compressed, CompressedFormat};
use super::super::{expand_sources, load_episodes, DataError, Episode, TopicMap};

/// Settings of an export.
#[derive(Debug, Clone, Default)]
pub struct ExportOptions {
    /// Frames per second (default: the first camera's mean rate, rounded).
    pub fps: Option<f64>,
    /// `robot_type` in `meta/info.json` (default: the episodes' embodiment).
    pub robot_type: Option<String>,
}

/// What an export wrote.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ExportReport {
    /// The dataset folder.
    pub out: PathBuf,
    /// Episodes written.
    pub episodes: usize,
    /// Frames written.
    pub frames: usize,
    /// Its frame rate.
    pub fps: f64,
    /// The camera features.
    pub cameras: Vec<String>,
    /// The tasks, by task index.
    pub tasks: Vec<String>,
    /// Episodes left out, with the reason.
    pub skipped: Vec<String>,
}

/// One episode's frames, sampled.
struct Sampled {
    state: Vec<f32>,
    action: Vec<f32>,
    timestamp: Vec<f32>,
    task: Vec<i64>,
    images: Vec<Vec<Vec<u8>>>,
}

/// Exports the complete robot episodes of `files` (MCAP files, rosbag2 folders, LeRobot
/// datasets) to a new LeRobot v3 dataset at `out` (see the module docs).
pub fn export(
    files: &[PathBuf],
    topics: &TopicMap,
    out: &Path,
    options: &ExportOptions,
) -> Result<ExportReport, DataError> {
    if out.exists() {
        return Err(DataError::invalid(out, "already exists: export-lerobot writes a new dataset folder"));
    }
    let mut episodes: Vec<Episode> = Vec::new();
    let mut skipped = Vec::new();
    for f in expand_sources(files, topics)? {
        let set = load_episodes(&f, topics)?;
        skipped.extend(set.losses());
        for ep in set.episodes {
            if ep.joints.is_empty() || ep.actions.is_empty() {
                skipped.push(format!("{}: episode '{}': no joint states or actions (video only)", f.display(), ep.id));
            } else {
                episodes.push(ep);
            }
        }
    }
    let first = episodes.first().ok_or_else(|| {
        DataError::invalid(files.first().map(PathBuf::as_path).unwrap_or(out), "no complete robot episode to export")
    })?;
    let joint_names = first.joints.names.clone();
    let action_dim = first.actions.dim;
    let cameras: Vec<String> = first.cameras.iter().map(|c| c.name.clone()).collect();
    let fps = match options.fps {
        Some(f) if f.is_finite() && f > 0.0 => f,
        Some(f) => return Err(DataError::invalid(out, format!("fps must be positive, got {f}"))),
        None => camera_rate(first).ok_or_else(|| {
            DataError::invalid(
                first.path(),
                format!("episode '{}': no camera with two frames to take the rate from; give --fps", first.id),
            )
        })?,
    };
    let mut sizes: Vec<Option<(usize, usize)>> = vec![None; cameras.len()];
    let mut tasks: Vec<String> = Vec::new();
    let mut sampled = Vec::new();
    let mut kept: Vec<&Episode> = Vec::new();
    for ep in &episodes {
        let same_cams = ep.cameras.iter().map(|c| c.name.as_str()).eq(cameras.iter().map(String::as_str));
        if ep.joints.names != joint_names || ep.actions.dim != action_dim || !same_cams {
            skipped.push(format!(
                "{}: episode '{}': joints, action size or cameras differ from episode '{}' (the dataset's layout)",
                ep.path().display(),
                ep.id,
                first.id
            ));
            continue;
        }
        match sample(ep, &cameras, fps, &mut tasks, &mut sizes)? {
            Some(s) => {
                sampled.push(s);
                kept.push(ep);
            }
            None => skipped.push(format!(
                "{}: episode '{}': no instant at which every stream has a value",
                ep.path().display(),
                ep.id
            )),
        }
    }
    if sampled.is_empty() {
        return Err(DataError::invalid(out, format!("no episode to export: {}", skipped.join("; "))));
    }
    let action_names: Vec<String> = if action_dim == joint_names.len() {
        joint_names.clone()
    } else {
        (0..action_dim).map(|i| format!("action_{i}")).collect()
    };
    let cam_keys: Vec<String> = cameras.iter().map(|c| format!("observation.images.{c}")).collect();
    let tmp = out.with_file_name(format!(
        ".{}.tmp-{}",
        out.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
        std::process::id()
    ));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| DataError::io(&tmp, e))?;
    }
    let write = || -> Result<usize, DataError> {
        let frames = write_data(&tmp, &sampled, joint_names.len(), action_dim, &cam_keys)?;
        write_episodes(&tmp, &sampled, &tasks)?;
        write_tasks(&tmp, &tasks)?;
        let robot_type = options.robot_type.clone().or_else(|| kept[0].embodiment.clone());
        write_info(
            &tmp,
            fps,
            frames,
            sampled.len(),
            tasks.len(),
            robot_type,
            &joint_names,
            &action_names,
            &cam_keys,
            &sizes,
        )?;
        write_stats(&tmp, &sampled, joint_names.len(), action_dim)?;
        Ok(frames)
    };
    let frames = match write() {
        Ok(n) => n,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&tmp);
            return Err(e);
        }
    };
    std::fs::rename(&tmp, out).map_err(|e| DataError::io(out, e))?;
    Ok(ExportReport { out: out.to_path_buf(), episodes: sampled.len(), frames, fps, cameras: cam_keys, tasks, skipped })
}

/// The first camera's mean frame rate, rounded to a whole number of frames per second.
fn camera_rate(ep: &Episode) -> Option<f64> {
    let c = ep.cameras.iter().find(|c| c.stamps.len() >= 2)?;
    let span = (c.stamps.last()?.0 - c.stamps.first()?.0) as f64 * 1e-9;
    (span > 0.0).then(|| ((c.stamps.len() - 1) as f64 / span).round().max(1.0))
}

const SLACK_NS: u64 = 100_000;

/// Frames of one exported episode at most (a day at 100 fps; log times far apart would
/// otherwise ask for any amount of memory).
const MAX_FRAMES: usize = 8_640_000;

fn sample(
    ep: &Episode,
    cameras: &[String],
    fps: f64,
    tasks: &mut Vec<String>,
    sizes: &mut [Option<(usize, usize)>],
) -> Result<Option<Sampled>, DataError> {
    let firsts = std::iter::once(ep.joints.stamps.first())
        .chain(std::iter::once(ep.actions.stamps.first()))
        .chain(ep.cameras.iter().map(|c| c.stamps.first()));
    let mut start = 0u64;
    for f in firsts {
        match f {
            Some(t) => start = start.max(t.0),
            None => return Ok(None),
        }
    }
    let end = ep.joints.stamps.last().map(|t| t.0).unwrap_or(0).min(ep.actions.stamps.last().map(|t| t.0).unwrap_or(0));
    if end < start {
        return Ok(None);
    }
    let period = 1e9 / fps;
    let n = ((end - start + SLACK_NS) as f64 / period).floor() as usize + 1;
    if n > MAX_FRAMES {
        return Err(DataError::invalid(
            ep.path(),
            format!(
                "episode '{}': {n} frames at {fps} fps (more than {MAX_FRAMES}: check its log times or --fps)",
                ep.id
            ),
        ));
    }
    let mut s = Sampled {
        state: Vec::with_capacity(n * ep.joints.names.len()),
        action: Vec::with_capacity(n * ep.actions.dim),
        timestamp: Vec::with_capacity(n),
        task: Vec::with_capacity(n),
        images: vec![Vec::with_capacity(n); cameras.len()],
    };
    for k in 0..n {
        // 0.1 ms of slack: recorded stamps rounded from float32 seconds (LeRobot's own) may lie
        // a few microseconds after the instant they stand for
        let t = Timestamp(start + (k as f64 * period).round() as u64 + SLACK_NS);
        let j = ep.joints.index_at(t).unwrap_or(0);
        s.state.extend(ep.joints.position(j).iter().map(|&v| v as f32));
        let a = ep.actions.stamps.partition_point(|x| *x <= t).saturating_sub(1);
        s.action.extend(ep.actions.action(a).iter().map(|&v| v as f32));
        s.timestamp.push((k as f64 / fps) as f32);
        let text = ep.instruction_at(t).or(ep.instructions.first()).map(|i| i.text.clone()).unwrap_or_default();
        let idx = match tasks.iter().position(|x| *x == text) {
            Some(i) => i,
            None => {
                tasks.push(text);
                tasks.len() - 1
            }
        };
        s.task.push(idx as i64);
        for (c, name) in cameras.iter().enumerate() {
            let img = ep.frame_at(name, t)?.image;
            match sizes[c] {
                None => sizes[c] = Some((img.height, img.width)),
                Some((h, w)) if (h, w) != (img.height, img.width) => {
                    return Err(DataError::invalid(
                        ep.path(),
                        format!(
                            "episode '{}' camera '{name}': {}x{} frames, the dataset's are {w}x{h}",
                            ep.id, img.width, img.height
                        ),
                    ))
                }
                Some(_) => {}
            }
            let png = encode_compressed(&img, CompressedFormat::Png).map_err(|e| DataError::invalid(ep.path(), e))?;
            s.images[c].push(png);
        }
    }
    Ok(Some(s))
}

fn fixed_list(values: Vec<f32>, dim: usize) -> Result<ArrayRef, String> {
    let field = Arc::new(Field::new("element", DataType::Float32, true));
    let dim = i32::try_from(dim).map_err(|_| "vector too long".to_string())?;
    FixedSizeListArray::try_new(field, dim, Arc::new(Float32Array::from(values)), None)
        .map(|a| Arc::new(a) as ArrayRef)
        .map_err(|e| e.to_string())
}

fn image_struct(images: Vec<Vec<u8>>) -> ArrayRef {
    let bytes: BinaryArray = images.iter().map(|b| Some(b.as_slice())).collect();
    let paths: StringArray = images.iter().map(|_| None::<&str>).collect();
    Arc::new(StructArray::from(vec![
        (Arc::new(Field::new("bytes", DataType::Binary, true)), Arc::new(bytes) as ArrayRef),
        (Arc::new(Field::new("path", DataType::Utf8, true)), Arc::new(paths) as ArrayRef),
    ]))
}

fn write_parquet(path: &Path, batch: &RecordBatch) -> Result<(), DataError> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
    }
    let file = File::create(path).map_err(|e| DataError::io(path, e))?;
    let bad = |e: parquet::errors::ParquetError| DataError::invalid(path, format!("parquet: {e}"));
    let mut w = ArrowWriter::try_new(file, batch.schema(), None).map_err(bad)?;
    w.write(batch).map_err(bad)?;
    w.close().map_err(bad)?;
    Ok(())
}

fn batch(
    path: &Path,
    columns: Vec<(&str, ArrayRef)>,
    metadata: Option<(&str, String)>,
) -> Result<RecordBatch, DataError> {
    let fields: Vec<Field> = columns.iter().map(|(n, a)| Field::new(*n, a.data_type().clone(), true)).collect();
    let mut schema = Schema::new(Fields::from(fields));
    if let Some((k, v)) = metadata {
        schema = schema.with_metadata(std::collections::HashMap::from([(k.to_string(), v)]));
    }
    RecordBatch::try_new(Arc::new(schema), columns.into_iter().map(|(_, a)| a).collect())
        .map_err(|e| DataError::invalid(path, format!("arrow: {e}")))
}

const DATA_FILE: &str = "data/chunk-000/file-000.parquet";
const EPISODES_FILE: &str = "meta/episodes/chunk-000/file-000.parquet";

fn write_data(
    dir: &Path,
    eps: &[Sampled],
    state_dim: usize,
    action_dim: usize,
    cam_keys: &[String],
) -> Result<usize, DataError> {
    let path = dir.join(DATA_FILE);
    let bad = |e: String| DataError::invalid(&path, e);
    let (mut state, mut action, mut ts, mut frame, mut episode, mut index, mut task) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut images: Vec<Vec<Vec<u8>>> = vec![Vec::new(); cam_keys.len()];
    for (e, s) in eps.iter().enumerate() {
        state.extend_from_slice(&s.state);
        action.extend_from_slice(&s.action);
        ts.extend_from_slice(&s.timestamp);
        task.extend_from_slice(&s.task);
        for k in 0..s.timestamp.len() {
            frame.push(k as i64);
            episode.push(e as i64);
            index.push(index.len() as i64);
        }
        for (c, imgs) in s.images.iter().enumerate() {
            images[c].extend(imgs.iter().cloned());
        }
    }
    let frames = ts.len();
    let mut columns: Vec<(&str, ArrayRef)> = vec![
        ("observation.state", fixed_list(state, state_dim).map_err(bad)?),
        ("action", fixed_list(action, action_dim).map_err(bad)?),
    ];
    for (key, imgs) in cam_keys.iter().zip(images) {
        columns.push((key.as_str(), image_struct(imgs)));
    }
    columns.push(("timestamp", Arc::new(Float32Array::from(ts))));
    columns.push(("frame_index", Arc::new(Int64Array::from(frame))));
    columns.push(("episode_index", Arc::new(Int64Array::from(episode))));
    columns.push(("index", Arc::new(Int64Array::from(index))));
    columns.push(("task_index", Arc::new(Int64Array::from(task))));
    write_parquet(&path, &batch(&path, columns, None)?)?;
    Ok(frames)
}

fn write_episodes(dir: &Path, eps: &[Sampled], tasks: &[String]) -> Result<(), DataError> {
    let path = dir.join(EPISODES_FILE);
    let n = eps.len();
    let mut task_lists = ListBuilder::new(StringBuilder::new());
    let (mut from, mut to, mut length) = (Vec::with_capacity(n), Vec::with_capacity(n), Vec::with_capacity(n));
    let mut at = 0i64;
    for s in eps {
        let mut seen: Vec<i64> = Vec::new();
        for t in &s.task {
            if !seen.contains(t) {
                seen.push(*t);
            }
        }
        for t in seen {
            task_lists.values().append_value(&tasks[t as usize]);
        }
        task_lists.append(true);
        let len = s.timestamp.len() as i64;
        from.push(at);
        to.push(at + len);
        length.push(len);
        at += len;
    }
    let zeros = || Arc::new(Int64Array::from(vec![0i64; n])) as ArrayRef;
    let columns: Vec<(&str, ArrayRef)> = vec![
        ("episode_index", Arc::new(Int64Array::from((0..n as i64).collect::<Vec<_>>()))),
        ("tasks", Arc::new(task_lists.finish())),
        ("length", Arc::new(Int64Array::from(length))),
        ("data/chunk_index", zeros()),
        ("data/file_index", zeros()),
        ("dataset_from_index", Arc::new(Int64Array::from(from))),
        ("dataset_to_index", Arc::new(Int64Array::from(to))),
        ("meta/episodes/chunk_index", zeros()),
        ("meta/episodes/file_index", zeros()),
    ];
    write_parquet(&path, &batch(&path, columns, None)?)
}

/// `meta/tasks.parquet` as pandas writes a DataFrame indexed by the task string (what
/// `lerobot` reads back with `pd.read_parquet`).
fn write_tasks(dir: &Path, tasks: &[String]) -> Result<(), DataError> {
    let path = dir.join("meta/tasks.parquet");
    let pandas = json!({
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
            {"name": null, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
        ],
        "attributes": {},
        "creator": {"library": "zima-train", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.0.0"
    });
    let columns: Vec<(&str, ArrayRef)> = vec![
        ("task_index", Arc::new(Int64Array::from((0..tasks.len() as i64).collect::<Vec<_>>()))),
        ("__index_level_0__", Arc::new(LargeStringArray::from(tasks.to_vec()))),
    ];
    write_parquet(&path, &batch(&path, columns, Some(("pandas", pandas.to_string())))?)
}

#[allow(clippy::too_many_arguments)]
fn write_info(
    dir: &Path,
    fps: f64,
    frames: usize,
    episodes: usize,
    tasks: usize,
    robot_type: Option<String>,
    state_names: &[String],
    action_names: &[String],
    cam_keys: &[String],
    sizes: &[Option<(usize, usize)>],
) -> Result<(), DataError> {
    let scalar = |dtype: &str| json!({"dtype": dtype, "shape": [1], "names": null});
    let mut features = serde_json::Map::new();
    features.insert(
        "observation.state".into(),
        json!({"dtype": "float32", "shape": [state_names.len()], "names": state_names}),
    );
    features.insert("action".into(), json!({"dtype": "float32", "shape": [action_names.len()], "names": action_names}));
    for (key, size) in cam_keys.iter().zip(sizes) {
        let (h, w) = size.unwrap_or((0, 0));
        features.insert(
            key.clone(),
            json!({"dtype": "image", "shape": [h, w, 3], "names": ["height", "width", "channels"]}),
        );
    }
    features.insert("timestamp".into(), scalar("float32"));
    for k in ["frame_index", "episode_index", "index", "task_index"] {
        features.insert(k.into(), scalar("int64"));
    }
    // lerobot keeps fps an integer where it is one
    let fps_value = if fps.fract() == 0.0 { json!(fps as i64) } else { json!(fps) };
    let info = json!({
        "codebase_version": "v3.0",
        "robot_type": robot_type,
        "total_episodes": episodes,
        "total_frames": frames,
        "total_tasks": tasks,
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": fps_value,
        "splits": {"train": format!("0:{episodes}")},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": null,
        "features": features,
    });
    let path = dir.join(super::INFO);
    let text = serde_json::to_string_pretty(&info).map_err(|e| DataError::invalid(&path, e.to_string()))?;
    std::fs::write(&path, text).map_err(|e| DataError::io(&path, e))
}

fn write_stats(dir: &Path, eps: &[Sampled], state_dim: usize, action_dim: usize) -> Result<(), DataError> {
    fn stats(rows: Vec<&[f32]>, dim: usize) -> serde_json::Value {
        let n = rows.len().max(1) as f64;
        let (mut min, mut max, mut sum, mut sq) =
            (vec![f64::INFINITY; dim], vec![f64::NEG_INFINITY; dim], vec![0.0; dim], vec![0.0; dim]);
        for r in &rows {
            for (k, &v) in r.iter().enumerate() {
                let v = v as f64;
                min[k] = min[k].min(v);
                max[k] = max[k].max(v);
                sum[k] += v;
                sq[k] += v * v;
            }
        }
        let mean: Vec<f64> = sum.iter().map(|s| s / n).collect();
        let std: Vec<f64> = sq.iter().zip(&mean).map(|(q, m)| (q / n - m * m).max(0.0).sqrt()).collect();
        json!({"min": min, "max": max, "mean": mean, "std": std, "count": [rows.len()]})
    }
    let states: Vec<&[f32]> = eps.iter().flat_map(|s| s.state.chunks(state_dim)).collect();
    let actions: Vec<&[f32]> = eps.iter().flat_map(|s| s.action.chunks(action_dim)).collect();
    let v = json!({"observation.state": stats(states, state_dim), "action": stats(actions, action_dim)});
    let path = dir.join("meta/stats.json");
    std::fs::write(&path, v.to_string()).map_err(|e| DataError::io(&path, e))
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_episode_table_lists_each_task_once_in_order() {
        let s = super::Sampled {
            state: vec![],
            action: vec![],
            timestamp: vec![0.0; 3],
            task: vec![1, 1, 0],
            images: vec![],
        };
        let dir = std::env::temp_dir().join(format!("zima-export-unit-{}", std::process::id()));
        super::write_episodes(&dir, &[s], &["a".into(), "b".into()]).expect("write");
        let batches = super::super::read_parquet(&dir.join(super::EPISODES_FILE)).expect("read");
        let tasks = super::super::strings(batches[0].column_by_name("tasks").expect("tasks").as_ref(), 0);
        assert_eq!(tasks, ["b", "a"]);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
