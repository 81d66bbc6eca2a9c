//! `zima dataset inspect <file.mcap>`: a machine-readable JSON report of one file.
//!
//! ```json
//! {
//!   "file": "…", "size_bytes": 1234, "profile": "ros2", "library": "…",
//!   "indexed_with": "summary" | "linear_scan", "message_count": 160,
//!   "start_ns": …, "end_ns": …, "duration_s": 12.0,
//!   "topics": [{"topic": "/joint_states", "schema": "sensor_msgs/msg/JointState",
//!               "encoding": "cdr", "count": 40, "first_ns": …, "last_ns": …, "rate_hz": 10.0}],
//!   "metadata": {"zima": {"embodiment": "…"}},
//!   "episodes": [{"id": "ep0", "embodiment": "…", "complete": true, "start_ns": …,
//!                 "end_ns": …, "duration_s": 2.0, "message_counts": {"/joint_states": 20},
//!                 "cameras": [{"name": "front", "role": "exterior_1", "topic": "…", "frames": 10}],
//!                 "joints": ["j1", …], "action_dim": 3,
//!                 "action_source": {"kind": "topic", "topic": "/action"},
//!                 "instructions": [{"text": "…", "start_ns": …, "end_ns": …,
//!                                   "start_s": 0.0, "end_s": 1.0}],
//!                 "errors": []}],
//!   "errors": ["…"], "warnings": ["…"], "ok": true
//! }
//! ```
//! Episode times `start_s`/`end_s` of instructions are relative to the episode start; an
//! episode that cannot be used still lists its instructions. `action_source` says where the
//! actions come from: `{"kind": "topic", "topic"}` or, with `[topics] action_source =
//! "next_state"`, `{"kind": "next_state", "lag_samples", "lag_s"}` (`lag_s`: the mean time
//! from a joint state to the one its action is taken from). Problems
//! (damage, missing topics, malformed messages) go into `errors` (and make `ok` false) rather
//! than failing the report; only an unreadable file is an `Err`. Configuration gaps that do
//! not make the data wrong (a camera whose role the topic map does not give: its `role` is
//! `null`) go into `warnings`.

use super::episode::{
    camera_name, episode_spans, image_kind, load_episode, load_instructions, ActionSource, CameraSpec, Episode,
    LoadKind, Span, TopicMap,
};
use super::mcap_io::{IndexMethod, McapIndex};
use super::DataError;
use serde_json::{json, Map, Value};
use std::path::Path;
use std::sync::Arc;
use zima_core::observation::{CameraRole, Instruction, Timestamp};

/// The inspection report of `path` with the default [`TopicMap`].
pub fn inspect_report(path: &Path) -> Result<Value, DataError> {
    inspect_report_with(path, &TopicMap::default())
}

/// The inspection report of `path` with the given topic map. A rosbag2 folder
/// ([`super::rosbag2`]) is reported as its files: `rosbag2` (storage, version, distribution,
/// files), `files` (each file's report), `episodes`, `errors` and `warnings` of all files
/// together (each episode names its `file`), and `ok` when every file is.
pub fn inspect_report_with(path: &Path, topics: &TopicMap) -> Result<Value, DataError> {
    if super::lerobot::is_dataset(path) {
        return lerobot_report(path, topics);
    }
    if !super::rosbag2::is_bag(path) {
        return file_report(path, topics);
    }
    let bag = super::rosbag2::open(path)?;
    let mut merged = Merged::default();
    for f in &bag.files {
        merged.add(f, topics, |_| {})?;
    }
    let summary = json!({
        "storage": bag.storage, "version": bag.version, "ros_distro": bag.ros_distro,
        "message_count": bag.message_count,
        "files": bag.files.iter().map(|f| f.display().to_string()).collect::<Vec<_>>(),
    });
    Ok(merged.report(("bag", path), ("rosbag2", summary)))
}

/// The reports of several MCAP files that stand for one source (a rosbag2 folder, a converted
/// LeRobot dataset), merged: every file's report, and the episodes (each naming its `file`),
/// errors and warnings of all of them.
#[derive(Default)]
struct Merged {
    files: Vec<Value>,
    episodes: Vec<Value>,
    errors: Vec<Value>,
    warnings: Vec<Value>,
}

impl Merged {
    /// Adds the report of `f`; `tag` adds keys of the source's own to each of its episodes.
    fn add(&mut self, f: &Path, topics: &TopicMap, tag: impl Fn(&mut Value)) -> Result<(), DataError> {
        let r = file_report(f, topics)?;
        for ep in r["episodes"].as_array().into_iter().flatten() {
            let mut ep = ep.clone();
            ep["file"] = json!(f.display().to_string());
            tag(&mut ep);
            self.episodes.push(ep);
        }
        self.errors.extend(r["errors"].as_array().into_iter().flatten().cloned());
        self.warnings.extend(r["warnings"].as_array().into_iter().flatten().cloned());
        self.files.push(r);
        Ok(())
    }

    /// `{<source key>: path, <summary key>: summary, files, episodes, errors, warnings, ok}`.
    fn report(self, (source, path): (&str, &Path), (key, summary): (&str, Value)) -> Value {
        let ok = self.errors.is_empty();
        let mut out = Map::new();
        out.insert(source.into(), json!(path.display().to_string()));
        out.insert(key.into(), summary);
        out.insert("files".into(), json!(self.files));
        out.insert("episodes".into(), json!(self.episodes));
        out.insert("errors".into(), json!(self.errors));
        out.insert("warnings".into(), json!(self.warnings));
        out.insert("ok".into(), json!(ok));
        Value::Object(out)
    }
}

/// The report of a LeRobot dataset ([`super::lerobot`]): `lerobot` (version, robot type, fps,
/// counts, features, the cache folder of its converted episodes), `files` and `episodes` of
/// the converted files as for a rosbag2 folder, each episode naming its `lerobot_episode`.
/// When the dataset cannot be converted, its episodes are listed from `meta/episodes` (index,
/// frames, tasks as `instructions`) and the reason is in `errors`.
fn lerobot_report(path: &Path, topics: &TopicMap) -> Result<Value, DataError> {
    let info = super::lerobot::open(path)?;
    let features: Map<String, Value> = info.features.iter().map(|(k, f)| (k.clone(), json!(f))).collect();
    let mut summary = json!({
        "codebase_version": info.codebase_version, "robot_type": info.robot_type, "fps": info.fps,
        "total_episodes": info.total_episodes, "total_frames": info.total_frames, "features": features,
        "cameras": info.cameras().into_iter().map(|(k, c)| json!({"feature": k, "camera": c})).collect::<Vec<_>>(),
    });
    let mut merged = Merged::default();
    match super::lerobot::episode_files(path, topics) {
        Ok(converted) => {
            if let Some(dir) = converted.first().and_then(|f| f.parent()) {
                summary["converted"] = json!(dir.display().to_string());
            }
            for f in &converted {
                let index = f
                    .file_stem()
                    .and_then(|s| s.to_str())
                    .and_then(|s| s.strip_prefix("episode_"))
                    .and_then(|s| s.parse::<i64>().ok());
                merged.add(f, topics, |ep| ep["lerobot_episode"] = json!(index))?;
            }
        }
        Err(e) => {
            merged.errors.push(json!(e.to_string()));
            // what the tables say, so an unusable dataset still shows its episodes and tasks
            if let Ok(eps) = super::lerobot::episodes(&info) {
                for ep in eps {
                    let instructions: Vec<Value> = ep.tasks.iter().map(|t| json!({"text": t})).collect();
                    merged.episodes.push(json!({
                        "id": format!("episode_{:06}", ep.index), "lerobot_episode": ep.index,
                        "frames": ep.length, "duration_s": ep.length as f64 / info.fps,
                        "instructions": instructions, "complete": false, "errors": [e.to_string()],
                    }));
                }
            }
        }
    }
    Ok(merged.report(("dataset", path), ("lerobot", summary)))
}

/// The inspection report of one MCAP file.
fn file_report(path: &Path, topics: &TopicMap) -> Result<Value, DataError> {
    let index = Arc::new(McapIndex::open(path)?);
    let mut errors: Vec<String> = Vec::new();
    let mut warnings: Vec<String> = Vec::new();
    errors.extend(index.damage().iter().chain(&index.skipped()).map(|d| d.to_string()));
    errors.extend(index.notes().iter().cloned());
    let topic_list = topic_report(&index);
    let mut metadata = Map::new();
    for (name, m) in index.metadata() {
        metadata.insert(name.clone(), json!(m));
    }
    let (start, end) = index.time_range().map(|(a, b)| (Some(a), Some(b))).unwrap_or((None, None));
    let duration = match (start, end) {
        (Some(a), Some(b)) => (b - a) as f64 * 1e-9,
        _ => 0.0,
    };
    let mut episodes = Vec::new();
    match episode_spans(&index, topics) {
        Err(e) => errors.push(e.to_string()),
        Ok(spans) => {
            for sp in spans {
                let (mut v, ep_errors, ep_warnings) = episode_report(&index, topics, &sp);
                for e in &ep_errors {
                    if !errors.contains(e) {
                        errors.push(e.clone());
                    }
                }
                for w in &ep_warnings {
                    if !warnings.contains(w) {
                        warnings.push(w.clone());
                    }
                }
                v["errors"] = json!(ep_errors);
                v["warnings"] = json!(ep_warnings);
                episodes.push(v);
            }
        }
    }
    Ok(json!({
        "file": index.path().display().to_string(),
        "size_bytes": index.size(),
        "profile": index.profile(),
        "library": index.library(),
        "indexed_with": match index.method() { IndexMethod::Summary => "summary", IndexMethod::LinearScan => "linear_scan" },
        "message_count": index.message_count(),
        "start_ns": start, "end_ns": end, "duration_s": duration,
        "topics": topic_list,
        "metadata": metadata,
        "episodes": episodes,
        "errors": errors,
        "warnings": warnings,
        "ok": errors.is_empty(),
    }))
}

/// Per topic: schema, encoding, count, first and last stamp, rate (from the median interval,
/// so gaps between episodes do not distort it).
fn topic_report(index: &McapIndex) -> Vec<Value> {
    index
        .topics()
        .values()
        .map(|t| {
            let first = t.entries().first().map(|e| e.log_time);
            let last = t.entries().last().map(|e| e.log_time);
            let mut dts: Vec<u64> = t.entries().windows(2).map(|w| w[1].log_time - w[0].log_time).collect();
            dts.sort_unstable();
            let rate = dts.get(dts.len() / 2).filter(|&&d| d > 0).map(|&d| 1e9 / d as f64);
            json!({
                "topic": t.topic, "schema": t.schema_name, "encoding": t.message_encoding,
                "count": t.len(), "first_ns": first, "last_ns": last, "rate_hz": rate,
            })
        })
        .collect()
}

/// One episode's report (without its `errors` and `warnings` keys), its errors and its warnings.
fn episode_report(index: &Arc<McapIndex>, topics: &TopicMap, sp: &Span) -> (Value, Vec<String>, Vec<String>) {
    let counts: Map<String, Value> =
        index.topics().values().map(|t| (t.topic.clone(), json!(t.range_inclusive(sp.start, sp.end).len()))).collect();
    let mut ep_errors = Vec::new();
    let mut ep_warnings: Vec<String> = Vec::new();
    if !sp.complete {
        ep_errors.push(format!(
            "episode '{}' is incomplete: no end marker before the damage or file end, or part of it in a damaged stretch",
            sp.id
        ));
    }
    let mut v = json!({
        "id": sp.id, "embodiment": sp.embodiment, "complete": sp.complete,
        "start_ns": sp.start, "end_ns": sp.end, "duration_s": (sp.end - sp.start) as f64 * 1e-9,
        "message_counts": counts,
    });
    let has_state = index.topic(&topics.joint_states).is_some()
        || (topics.action_source == ActionSource::Topic && index.topic(&topics.action).is_some());
    let kind = if has_state { LoadKind::Robot } else { LoadKind::VideoOnly };
    let mut unresolved: Vec<String> = Vec::new();
    let loaded = match load_episode(index, topics, sp, kind) {
        // Cameras without a known role should not hide the rest of the report: list
        // every image topic, unknown roles shown as null.
        Err(e @ DataError::CameraRole { .. }) => {
            ep_warnings.push(e.to_string());
            let mut t = topics.clone();
            t.cameras.clear();
            for (topic, ti) in index.topics() {
                if image_kind(&ti.schema_name).is_some() {
                    let name = camera_name(topic);
                    let role = CameraRole::from_name(&name).unwrap_or_else(|| {
                        unresolved.push(name.clone());
                        CameraRole::Egocentric
                    });
                    t.cameras.insert(name, CameraSpec { role, topic: Some(topic.clone()) });
                }
            }
            load_episode(index, &t, sp, kind)
        }
        other => other,
    };
    match loaded {
        Ok(ep) => {
            v["kind"] = json!(if kind == LoadKind::Robot { "robot" } else { "video_only" });
            v["cameras"] = ep
                .cameras
                .iter()
                .map(|c| json!({"name": c.name, "role": (!unresolved.contains(&c.name)).then(|| c.role.name()), "topic": c.topic, "kind": c.kind, "frames": c.stamps.len()}))
                .collect();
            v["joints"] = json!(ep.joints.names);
            v["joint_samples"] = json!(ep.joints.len());
            v["action_dim"] = json!(ep.actions.dim);
            v["actions"] = json!(ep.actions.len());
            if kind == LoadKind::Robot {
                v["action_source"] = action_source(topics, &ep);
            }
            v["instructions"] = instructions(&ep.instructions, ep.start);
        }
        Err(e) => {
            ep_errors.push(e.to_string());
            // the instructions of an unusable episode are still listed when they can be read
            match load_instructions(index, topics, sp, false) {
                Ok(ins) => v["instructions"] = instructions(&ins, Timestamp(sp.start)),
                Err(e) => ep_errors.push(e.to_string()),
            }
        }
    }
    (v, ep_errors, ep_warnings)
}

/// Instruction segments as JSON, their `start_s`/`end_s` relative to `start`.
fn instructions(ins: &[Instruction], start: Timestamp) -> Value {
    ins.iter()
        .map(|i| {
            let (a, b) = i.span.unwrap_or_default();
            json!({
                "text": i.text, "start_ns": a.0, "end_ns": b.0,
                "start_s": a.seconds_since(start), "end_s": b.seconds_since(start),
            })
        })
        .collect()
}

/// Where the episode's actions came from; for actions from later joint states, the lag.
fn action_source(topics: &TopicMap, ep: &Episode) -> Value {
    match topics.action_source {
        ActionSource::Topic => json!({"kind": "topic", "topic": topics.action}),
        ActionSource::NextState => {
            let lag = topics.action_lag;
            let s = &ep.joints.stamps;
            let gaps: Vec<f64> = (0..s.len().saturating_sub(lag)).map(|i| s[i + lag].seconds_since(s[i])).collect();
            let lag_s = (!gaps.is_empty()).then(|| gaps.iter().sum::<f64>() / gaps.len() as f64);
            json!({"kind": "next_state", "lag_samples": lag, "lag_s": lag_s})
        }
    }
}
