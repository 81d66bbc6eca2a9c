//! Episodes from MCAP files: [`TopicMap`] (which topic plays which part), [`Episode`] (frame
//! timestamps with lazy decode, joint-state and action series, instruction segments) and
//! [`load_episodes`]. The conventions are in the [module docs](super).

use super::mcap_io::{IndexOptions, McapIndex, TopicIndex};
use super::ros2::{
    type_matches, Float64MultiArray, JointState, JointTrajectory, JointTrajectoryPoint, RosCompressedImage, RosImage,
    RosMessage, RosString,
};
use super::{role_names, DataError};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use zima_core::config::{ComponentParams, ConfigError, PipelineConfig};
use zima_core::observation::{CameraRole, CameraView, Image, Instruction, Timestamp};

/// Largest image side accepted when decoding (larger is treated as corrupt data).
pub const MAX_IMAGE_SIDE: u32 = 16384;

/// One camera of a [`TopicMap`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSpec {
    /// The camera's role (its canvas row), by its config name (`exterior_1`, `wrist`, …).
    pub role: CameraRole,
    /// Its topic; by default `/<camera>/image_raw` or `/<camera>/image_raw/compressed`,
    /// whichever the file has.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub topic: Option<String>,
}

/// Which topic plays which part (a pipeline config section, e.g. `[topics]`).
///
/// ```
/// use zima_train::data::TopicMap;
/// let t: TopicMap = toml::from_str(
///     "action = \"/cmd\"\n[cameras.front]\nrole = \"exterior_1\"\n",
/// ).unwrap();
/// assert_eq!(t.action, "/cmd");
/// assert_eq!(t.joint_states, "/joint_states");
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TopicMap {
    /// `sensor_msgs/msg/JointState` topic (default `/joint_states`).
    pub joint_states: String,
    /// Action topic (default `/action`): `std_msgs/msg/Float64MultiArray`,
    /// `trajectory_msgs/msg/JointTrajectoryPoint`, or a commanded
    /// `trajectory_msgs/msg/JointTrajectory` (a trajectory controller's command topic: its first
    /// point, in the joint states' order; joints it does not name keep their joint-state
    /// position).
    pub action: String,
    /// `std_msgs/msg/String` instruction topic (default `/instruction`).
    pub instruction: String,
    /// `std_msgs/msg/String` episode marker topic (default `/episode`).
    pub episode: String,
    /// Cameras by name. Empty: every image topic is a camera whose role is its name.
    pub cameras: BTreeMap<String, CameraSpec>,
    /// Whether a robot episode without instructions is an error (default false: an episode
    /// without instructions gets none).
    pub require_instruction: bool,
    /// Where a robot episode's actions come from (default: the `action` topic).
    pub action_source: ActionSource,
    /// With [`ActionSource::NextState`]: how many joint-state messages later the position
    /// taken as the action lies (default 1, the next message).
    pub action_lag: usize,
    /// How the features of a LeRobot dataset map to the embodiment (`[topics.lerobot]`, see
    /// [`super::lerobot`]).
    pub lerobot: super::lerobot::LeRobotFeatures,
}

/// Where a robot episode's actions come from (`[topics] action_source`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActionSource {
    /// The action topic ([`TopicMap::action`]): `Float64MultiArray`, `JointTrajectoryPoint` or
    /// `JointTrajectory`.
    #[default]
    Topic,
    /// The recorded joint states themselves, for recordings without a command topic (many
    /// teleoperation bags): the action at joint-state message `i` is the joint positions of
    /// message `i + action_lag`, in the joint-state message's joint order; the last
    /// `action_lag` messages have none. The action then lags the command the robot was given
    /// by the controller's tracking delay; `zima dataset inspect` reports the lag in seconds.
    NextState,
}

impl Default for TopicMap {
    fn default() -> Self {
        TopicMap {
            joint_states: "/joint_states".into(),
            action: "/action".into(),
            instruction: "/instruction".into(),
            episode: "/episode".into(),
            cameras: BTreeMap::new(),
            require_instruction: false,
            action_source: ActionSource::Topic,
            action_lag: 1,
            lerobot: Default::default(),
        }
    }
}

impl TopicMap {
    /// From a pipeline config section (unknown keys are rejected with their key path).
    pub fn from_params(params: &ComponentParams) -> Result<TopicMap, ConfigError> {
        params.parse()
    }

    /// The `[topics]` section of a pipeline config; the defaults without one.
    pub fn from_config(cfg: &PipelineConfig) -> Result<TopicMap, ConfigError> {
        match cfg.section("topics") {
            Some(p) => Self::from_params(&p),
            None => Ok(TopicMap::default()),
        }
    }

    /// The default raw image topic of `camera`: `/<camera>/image_raw`.
    pub fn raw_topic(camera: &str) -> String {
        format!("/{camera}/image_raw")
    }

    /// The default compressed image topic of `camera`: `/<camera>/image_raw/compressed`.
    pub fn compressed_topic(camera: &str) -> String {
        format!("/{camera}/image_raw/compressed")
    }

    /// Adds a camera (builder style).
    pub fn with_camera(mut self, name: &str, role: CameraRole) -> TopicMap {
        self.cameras.insert(name.to_string(), CameraSpec { role, topic: None });
        self
    }

    /// Resolves the cameras of `index`: `(name, role, topic)`. With `default_role` `None`, a
    /// discovered camera whose name is no role is an error; otherwise it gets that role.
    pub(crate) fn resolve_cameras(
        &self,
        index: &McapIndex,
        default_role: Option<CameraRole>,
    ) -> Result<Vec<(String, CameraRole, String)>, DataError> {
        let path = index.path();
        let mut out = Vec::new();
        if self.cameras.is_empty() {
            for (topic, t) in index.topics() {
                if image_kind(&t.schema_name).is_none() {
                    continue;
                }
                let name = camera_name(topic);
                let role = match CameraRole::from_name(&name).or(default_role) {
                    Some(r) => r,
                    None => {
                        return Err(DataError::CameraRole {
                            path: path.to_path_buf(),
                            camera: name,
                            topic: topic.clone(),
                            roles: role_names(),
                        })
                    }
                };
                out.push((name, role, topic.clone()));
            }
        } else {
            for (name, spec) in &self.cameras {
                let candidates = match &spec.topic {
                    Some(t) => vec![t.clone()],
                    None => vec![TopicMap::raw_topic(name), TopicMap::compressed_topic(name)],
                };
                let Some(topic) = candidates.iter().find(|t| index.topic(t).is_some()) else {
                    return Err(DataError::MissingTopic {
                        path: path.to_path_buf(),
                        topic: candidates.join(" or "),
                        what: format!("camera '{name}'"),
                    });
                };
                let schema = index.topic(topic).map(|t| t.schema_name.clone()).unwrap_or_default();
                if image_kind(&schema).is_none() {
                    return Err(DataError::Schema {
                        path: path.to_path_buf(),
                        topic: topic.clone(),
                        found: schema,
                        expected: format!("{} or {}", RosImage::TYPE_NAME, RosCompressedImage::TYPE_NAME),
                    });
                }
                out.push((name.clone(), spec.role, topic.clone()));
            }
        }
        Ok(out)
    }
}

/// `/front/image_raw` → `front`, `/cam/left/image_raw/compressed` → `cam_left`.
pub(crate) fn camera_name(topic: &str) -> String {
    let t = topic.trim_end_matches("/compressed").trim_end_matches("/image_raw");
    let t = t.trim_matches('/');
    if t.is_empty() {
        topic.trim_matches('/').replace('/', "_")
    } else {
        t.replace('/', "_")
    }
}

/// Raw or compressed image topic.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ImageKind {
    /// `sensor_msgs/msg/Image`.
    Raw,
    /// `sensor_msgs/msg/CompressedImage`.
    Compressed,
}

/// The image kind of a schema name, if it is an image type.
pub fn image_kind(schema_name: &str) -> Option<ImageKind> {
    if type_matches(schema_name, RosImage::TYPE_NAME) {
        Some(ImageKind::Raw)
    } else if type_matches(schema_name, RosCompressedImage::TYPE_NAME) {
        Some(ImageKind::Compressed)
    } else {
        None
    }
}

/// Decodes message `index` of an image topic to RGB.
pub(crate) fn decode_image(index: &McapIndex, topic: &str, i: usize) -> Result<Image, DataError> {
    let path = index.path();
    let t = index.topic(topic).ok_or_else(|| DataError::MissingTopic {
        path: path.to_path_buf(),
        topic: topic.into(),
        what: "camera frames".into(),
    })?;
    let fail = |m: String| DataError::msg(path, topic, i, m);
    match image_kind(&t.schema_name) {
        Some(ImageKind::Raw) => {
            let m: RosImage = index.decode(topic, i)?;
            raw_to_rgb(&m).map_err(fail)
        }
        Some(ImageKind::Compressed) => {
            let m: RosCompressedImage = index.decode(topic, i)?;
            compressed_to_rgb(&m.data).map_err(fail)
        }
        None => Err(DataError::Schema {
            path: path.to_path_buf(),
            topic: topic.into(),
            found: t.schema_name.clone(),
            expected: format!("{} or {}", RosImage::TYPE_NAME, RosCompressedImage::TYPE_NAME),
        }),
    }
}

/// Decodes a `sensor_msgs/msg/Image` (rgb8, bgr8, rgba8, bgra8, mono8) to RGB, with size and
/// length checks.
pub fn raw_to_rgb(m: &RosImage) -> Result<Image, String> {
    let (w, h) = (m.width, m.height);
    if w == 0 || h == 0 || w > MAX_IMAGE_SIDE || h > MAX_IMAGE_SIDE {
        return Err(format!("image size {w}x{h} is outside 1..={MAX_IMAGE_SIDE}"));
    }
    let (ch, order): (usize, [usize; 3]) = match m.encoding.as_str() {
        "rgb8" => (3, [0, 1, 2]),
        "bgr8" => (3, [2, 1, 0]),
        "rgba8" => (4, [0, 1, 2]),
        "bgra8" => (4, [2, 1, 0]),
        "mono8" | "8UC1" => (1, [0, 0, 0]),
        other => return Err(format!("unsupported image encoding '{other}' (rgb8, bgr8, rgba8, bgra8, mono8)")),
    };
    let (w, h, step) = (w as usize, h as usize, m.step as usize);
    if step < w * ch {
        return Err(format!("step {step} is smaller than width {w} × {ch} bytes"));
    }
    let need = step * (h - 1) + w * ch;
    if m.data.len() < need {
        return Err(format!("{}x{} {} needs {need} bytes of data, got {}", w, h, m.encoding, m.data.len()));
    }
    let mut data = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        let row = &m.data[y * step..y * step + w * ch];
        for px in row.chunks_exact(ch) {
            data.extend_from_slice(&[px[order[0]], px[order[1]], px[order[2]]]);
        }
    }
    Ok(Image { width: w, height: h, data })
}

/// Decodes PNG or JPEG bytes (format from the magic bytes) to RGB, with size limits.
pub fn compressed_to_rgb(bytes: &[u8]) -> Result<Image, String> {
    let format = if bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
        image::ImageFormat::Png
    } else if bytes.starts_with(&[0xFF, 0xD8]) {
        image::ImageFormat::Jpeg
    } else {
        return Err("compressed image is neither PNG nor JPEG".into());
    };
    let mut reader = image::ImageReader::with_format(std::io::Cursor::new(bytes), format);
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_IMAGE_SIDE);
    limits.max_image_height = Some(MAX_IMAGE_SIDE);
    limits.max_alloc = Some(1 << 28);
    reader.limits(limits);
    let img = reader.decode().map_err(|e| format!("{format:?} decode: {e}"))?.to_rgb8();
    let (w, h) = (img.width() as usize, img.height() as usize);
    Ok(Image { width: w, height: h, data: img.into_raw() })
}

/// One camera's frames inside an episode (decoded on demand).
#[derive(Debug, Clone)]
pub struct CameraStream {
    /// Camera name.
    pub name: String,
    /// Its role.
    pub role: CameraRole,
    /// Its topic.
    pub topic: String,
    /// Raw or compressed.
    pub kind: ImageKind,
    /// Frame log times.
    pub stamps: Vec<Timestamp>,
    first: usize,
}

/// Joint states of an episode: `[N, J]` positions (and velocities when every message has them).
#[derive(Debug, Clone, PartialEq)]
pub struct JointSeries {
    /// Joint names (the same in every message).
    pub names: Vec<String>,
    /// Log times, `[N]`.
    pub stamps: Vec<Timestamp>,
    /// Row-major `[N, J]` positions.
    pub positions: Vec<f64>,
    /// Row-major `[N, J]` velocities, when every message carried them.
    pub velocities: Option<Vec<f64>>,
}

impl JointSeries {
    /// Number of samples N.
    pub fn len(&self) -> usize {
        self.stamps.len()
    }

    /// Whether there are no samples.
    pub fn is_empty(&self) -> bool {
        self.stamps.is_empty()
    }

    /// Positions of sample `i` (`[J]`); panics if `i >= len()` (an index bug).
    pub fn position(&self, i: usize) -> &[f64] {
        let j = self.names.len();
        &self.positions[i * j..(i + 1) * j]
    }

    /// Index of the last sample at or before `t`, else 0 (the first) — `None` when empty.
    pub fn index_at(&self, t: Timestamp) -> Option<usize> {
        if self.stamps.is_empty() {
            return None;
        }
        Some(self.stamps.partition_point(|s| *s <= t).saturating_sub(1))
    }
}

/// Native actions of an episode: `[N, A]`.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionSeries {
    /// Action dimension A.
    pub dim: usize,
    /// Log times, `[N]`.
    pub stamps: Vec<Timestamp>,
    /// Row-major `[N, A]` values.
    pub values: Vec<f64>,
    /// Whether each action holds the joint states' joints in the joint-state message's order
    /// (actions from the next state or from a commanded `JointTrajectory`): a dataset whose
    /// embodiment lists its joints in another order reorders them with the states. Otherwise
    /// (`Float64MultiArray`, `JointTrajectoryPoint`) the vector is in the embodiment's native
    /// action order as recorded.
    pub per_joint: bool,
}

impl ActionSeries {
    /// Number of actions N.
    pub fn len(&self) -> usize {
        self.stamps.len()
    }

    /// Whether there are no actions.
    pub fn is_empty(&self) -> bool {
        self.stamps.is_empty()
    }

    /// Action `i` (`[A]`); panics if `i >= len()` (an index bug).
    pub fn action(&self, i: usize) -> &[f64] {
        &self.values[i * self.dim..(i + 1) * self.dim]
    }
}

/// One episode of an MCAP file.
#[derive(Debug, Clone)]
pub struct Episode {
    /// Episode id (from the begin marker, or the file stem).
    pub id: String,
    /// Embodiment name, when the file says.
    pub embodiment: Option<String>,
    /// Begin time.
    pub start: Timestamp,
    /// End time.
    pub end: Timestamp,
    /// Cameras in [`TopicMap`] order.
    pub cameras: Vec<CameraStream>,
    /// Joint states (empty for video-only episodes).
    pub joints: JointSeries,
    /// Native actions (empty for video-only episodes).
    pub actions: ActionSeries,
    /// Instruction segments with their `[start, end)` spans.
    pub instructions: Vec<Instruction>,
    index: Arc<McapIndex>,
}

impl Episode {
    /// The file it came from.
    pub fn path(&self) -> &Path {
        self.index.path()
    }

    /// The file's index (shared by its episodes).
    pub fn index(&self) -> &Arc<McapIndex> {
        &self.index
    }

    /// Duration in seconds.
    pub fn duration_secs(&self) -> f64 {
        self.end.seconds_since(self.start)
    }

    /// The camera named `name`.
    pub fn camera(&self, name: &str) -> Option<&CameraStream> {
        self.cameras.iter().find(|c| c.name == name)
    }

    /// Decodes frame `i` of camera number `camera` (reads one message from the file).
    pub fn frame(&self, camera: usize, i: usize) -> Result<CameraView, DataError> {
        let c = self.cameras.get(camera).ok_or_else(|| DataError::Episode {
            path: self.path().to_path_buf(),
            episode: self.id.clone(),
            message: format!("no camera number {camera} (has {})", self.cameras.len()),
        })?;
        let stamp = *c.stamps.get(i).ok_or_else(|| {
            DataError::msg(self.path(), &c.topic, i, format!("episode '{}' has {} frames", self.id, c.stamps.len()))
        })?;
        let at = c.first + i;
        let image = self.index.cached_image(&c.topic, at, || decode_image(&self.index, &c.topic, at))?;
        Ok(CameraView { name: c.name.clone(), role: c.role, image: Image::clone(&image), stamp })
    }

    /// The frame of camera `name` shown at time `t`: the last one at or before `t` (or the first
    /// when `t` precedes it). Binary search on the index; no scan.
    pub fn frame_at(&self, name: &str, t: Timestamp) -> Result<CameraView, DataError> {
        let (n, c) =
            self.cameras.iter().enumerate().find(|(_, c)| c.name == name).ok_or_else(|| DataError::Episode {
                path: self.path().to_path_buf(),
                episode: self.id.clone(),
                message: format!("no camera '{name}'"),
            })?;
        let i = c.stamps.partition_point(|s| *s <= t).saturating_sub(1);
        self.frame(n, i)
    }

    /// The instruction whose segment contains `t`.
    pub fn instruction_at(&self, t: Timestamp) -> Option<&Instruction> {
        self.instructions
            .iter()
            .find(|i| matches!(i.span, Some((a, b)) if a <= t && (t < b || b == self.end && t == b)))
    }
}

/// The episodes of one file plus what went wrong.
#[derive(Debug)]
pub struct EpisodeSet {
    /// The file.
    pub path: PathBuf,
    /// The complete episodes, in time order.
    pub episodes: Vec<Episode>,
    /// Ids of episodes that were begun but not ended before the damage / file end (dropped).
    pub incomplete: Vec<String>,
    /// The damage that stopped reading, if any ([`DataError::Damaged`]).
    pub damage: Option<DataError>,
    /// Damaged stretches read past ([`DataError::Skipped`]); the episodes they may have cut
    /// are in `incomplete`.
    pub skipped: Vec<DataError>,
    /// Notes about the file that are no damage of its data (e.g. an unusable summary or a
    /// missing end magic, after which the data section was scanned instead), naming the file.
    pub warnings: Vec<String>,
    /// The index (for inspection and further random access).
    pub index: Arc<McapIndex>,
}

impl EpisodeSet {
    /// What was lost, one line each: the damage that stopped reading, the stretches read past,
    /// the incomplete episodes dropped; every line names the file.
    pub fn losses(&self) -> Vec<String> {
        let mut out: Vec<String> = self.damage.iter().chain(&self.skipped).map(|d| d.to_string()).collect();
        if !self.incomplete.is_empty() {
            out.push(format!("{}: incomplete episodes skipped: {}", self.path.display(), self.incomplete.join(", ")));
        }
        out
    }
}

/// An episode's time span as found from the markers.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Span {
    pub id: String,
    pub embodiment: Option<String>,
    pub start: u64,
    pub end: u64,
    pub complete: bool,
}

#[derive(Deserialize)]
struct Marker {
    event: String,
    episode: String,
    #[serde(default)]
    embodiment: Option<String>,
}

/// Finds the episodes of `index` from the marker topic (or the whole file).
pub(crate) fn episode_spans(index: &McapIndex, topics: &TopicMap) -> Result<Vec<Span>, DataError> {
    let path = index.path();
    let file_embodiment = index.metadata_value("zima", "embodiment").map(str::to_string);
    let Some(t) = index.topic(&topics.episode) else {
        let Some((start, end)) = index.time_range() else { return Ok(Vec::new()) };
        let id = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "episode".into());
        let complete = index.damage().is_none() && index.lost_windows().is_empty();
        return Ok(vec![Span { id, embodiment: file_embodiment, start, end, complete }]);
    };
    check_schema(index, t, &[RosString::TYPE_NAME])?;
    let last_time = index.time_range().map(|r| r.1).unwrap_or(0);
    // Markers and messages of a skipped stretch may be lost: an episode overlapping one of its
    // windows is incomplete, and a marker sequence broken across one is no error.
    let lost = index.lost_windows();
    let lost_between = |from: u64, to: u64| lost.iter().any(|&(a, b)| a < to && b > from);
    let lost_span = |id: String, t: u64| Span { id, embodiment: None, start: t, end: t, complete: false };
    let mut spans = Vec::new();
    let mut open: Option<Span> = None;
    for (i, e) in t.entries().iter().enumerate() {
        let s: RosString = index.decode(&topics.episode, i)?;
        let m: Marker = serde_json::from_str(&s.data).map_err(|err| {
            DataError::msg(
                path,
                &topics.episode,
                i,
                format!("episode marker is not {{\"event\",\"episode\"}} JSON: {err}"),
            )
        })?;
        match m.event.as_str() {
            "begin" => {
                if let Some(prev) = open.take() {
                    if lost_between(prev.start, e.log_time) {
                        // its end marker was in a skipped stretch
                        spans.push(prev);
                    } else {
                        return Err(DataError::msg(
                            path,
                            &topics.episode,
                            i,
                            format!("episode '{}' begins while '{}' is still open", m.episode, prev.id),
                        ));
                    }
                }
                open = Some(Span {
                    id: m.episode,
                    embodiment: m.embodiment.or_else(|| file_embodiment.clone()),
                    start: e.log_time,
                    end: e.log_time,
                    complete: false,
                });
            }
            "end" => match open.take() {
                Some(mut sp) if sp.id == m.episode => {
                    sp.end = e.log_time;
                    sp.complete = true;
                    spans.push(sp);
                }
                Some(sp) if lost_between(sp.start, e.log_time) => {
                    // the end of `sp` and the begin of this one were in a skipped stretch
                    spans.push(sp);
                    spans.push(lost_span(m.episode, e.log_time));
                }
                Some(sp) => {
                    return Err(DataError::msg(
                        path,
                        &topics.episode,
                        i,
                        format!("end of episode '{}' while '{}' is open", m.episode, sp.id),
                    ))
                }
                None if lost_between(spans.last().map_or(0, |p: &Span| p.end), e.log_time) => {
                    spans.push(lost_span(m.episode, e.log_time));
                }
                None => {
                    return Err(DataError::msg(
                        path,
                        &topics.episode,
                        i,
                        format!("end of episode '{}' that was never begun", m.episode),
                    ))
                }
            },
            other => {
                return Err(DataError::msg(
                    path,
                    &topics.episode,
                    i,
                    format!("unknown marker event '{other}' (begin, end)"),
                ))
            }
        }
    }
    if let Some(mut sp) = open {
        sp.end = last_time.max(sp.start);
        spans.push(sp);
    }
    for sp in &mut spans {
        if lost_between(sp.start, sp.end) {
            sp.complete = false;
        }
    }
    Ok(spans)
}

fn check_schema(index: &McapIndex, t: &TopicIndex, accepted: &[&str]) -> Result<(), DataError> {
    if accepted.iter().any(|a| type_matches(&t.schema_name, a)) {
        Ok(())
    } else {
        Err(DataError::Schema {
            path: index.path().to_path_buf(),
            topic: t.topic.clone(),
            found: t.schema_name.clone(),
            expected: accepted.join(" or "),
        })
    }
}

/// What an episode load needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum LoadKind {
    /// Joint states and actions are required.
    Robot,
    /// Only cameras; unknown camera names get the egocentric role.
    VideoOnly,
}

/// Builds an [`Episode`] for `span`.
pub(crate) fn load_episode(
    index: &Arc<McapIndex>,
    topics: &TopicMap,
    span: &Span,
    kind: LoadKind,
) -> Result<Episode, DataError> {
    let path = index.path();
    let default_role = (kind == LoadKind::VideoOnly).then_some(CameraRole::Egocentric);
    let mut cameras = Vec::new();
    for (name, role, topic) in topics.resolve_cameras(index, default_role)? {
        let Some(t) = index.topic(&topic) else { continue };
        let r = t.range_inclusive(span.start, span.end);
        let kind = image_kind(&t.schema_name).unwrap_or(ImageKind::Raw);
        cameras.push(CameraStream {
            name,
            role,
            topic,
            kind,
            stamps: t.entries()[r.clone()].iter().map(|e| Timestamp(e.log_time)).collect(),
            first: r.start,
        });
    }
    let mut ep = Episode {
        id: span.id.clone(),
        embodiment: span.embodiment.clone(),
        start: Timestamp(span.start),
        end: Timestamp(span.end),
        cameras,
        joints: JointSeries { names: Vec::new(), stamps: Vec::new(), positions: Vec::new(), velocities: None },
        actions: ActionSeries { dim: 0, stamps: Vec::new(), values: Vec::new(), per_joint: false },
        instructions: Vec::new(),
        index: index.clone(),
    };
    if kind == LoadKind::VideoOnly {
        if ep.cameras.is_empty() {
            return Err(DataError::MissingTopic {
                path: path.to_path_buf(),
                topic: "/<camera>/image_raw[/compressed]".into(),
                what: "video-only clips need at least one image topic".into(),
            });
        }
        ep.instructions = load_instructions(index, topics, span, false)?;
        return Ok(ep);
    }
    ep.joints = load_joints(index, &topics.joint_states, span)?;
    ep.actions = match topics.action_source {
        ActionSource::Topic => load_actions(index, &topics.action, span, &ep.joints)?,
        ActionSource::NextState => actions_from_states(path, span, &ep.joints, topics.action_lag)?,
    };
    ep.instructions = load_instructions(index, topics, span, topics.require_instruction)?;
    Ok(ep)
}

fn required<'a>(index: &'a McapIndex, topic: &str, what: &str) -> Result<&'a TopicIndex, DataError> {
    index.topic(topic).ok_or_else(|| DataError::MissingTopic {
        path: index.path().to_path_buf(),
        topic: topic.to_string(),
        what: what.to_string(),
    })
}

fn check_finite(path: &Path, topic: &str, i: usize, what: &str, v: &[f64]) -> Result<(), DataError> {
    match v.iter().position(|x| !x.is_finite()) {
        Some(k) => Err(DataError::msg(path, topic, i, format!("{what}[{k}] is not finite ({})", v[k]))),
        None => Ok(()),
    }
}

fn load_joints(index: &McapIndex, topic: &str, span: &Span) -> Result<JointSeries, DataError> {
    let path = index.path();
    let t = required(index, topic, "joint states (sensor_msgs/msg/JointState)")?;
    check_schema(index, t, &[JointState::TYPE_NAME])?;
    let r = t.range_inclusive(span.start, span.end);
    if r.is_empty() {
        return Err(DataError::Episode {
            path: path.to_path_buf(),
            episode: span.id.clone(),
            message: format!("no messages on '{topic}' inside the episode"),
        });
    }
    let mut s =
        JointSeries { names: Vec::new(), stamps: Vec::new(), positions: Vec::new(), velocities: Some(Vec::new()) };
    for i in r {
        let m: JointState = index.decode(topic, i)?;
        let n = m.name.len();
        if s.stamps.is_empty() {
            if n == 0 {
                return Err(DataError::msg(path, topic, i, "joint state without joint names"));
            }
            s.names = m.name.clone();
        } else if m.name != s.names {
            return Err(DataError::msg(
                path,
                topic,
                i,
                format!("joint names {:?} differ from the episode's first message {:?}", m.name, s.names),
            ));
        }
        if m.position.len() != n {
            return Err(DataError::msg(path, topic, i, format!("{n} joint names but {} positions", m.position.len())));
        }
        if !m.velocity.is_empty() && m.velocity.len() != n {
            return Err(DataError::msg(path, topic, i, format!("{n} joint names but {} velocities", m.velocity.len())));
        }
        if !m.effort.is_empty() && m.effort.len() != n {
            return Err(DataError::msg(path, topic, i, format!("{n} joint names but {} efforts", m.effort.len())));
        }
        check_finite(path, topic, i, "position", &m.position)?;
        s.stamps.push(Timestamp(t.entries()[i].log_time));
        s.positions.extend_from_slice(&m.position);
        if m.velocity.is_empty() {
            s.velocities = None;
        } else if let Some(v) = s.velocities.as_mut() {
            v.extend_from_slice(&m.velocity);
        }
    }
    Ok(s)
}

/// What an action topic is needed for (the message of a missing one).
const ACTIONS_NEEDED: &str = "actions (std_msgs/msg/Float64MultiArray, trajectory_msgs/msg/JointTrajectoryPoint or \
                              trajectory_msgs/msg/JointTrajectory; \
                              without a command topic, `[topics] action_source = \"next_state\"` takes them from the \
                              joint states)";

/// [`ActionSource::NextState`]: the action at joint state `i` is the position at `i + lag`.
fn actions_from_states(path: &Path, span: &Span, joints: &JointSeries, lag: usize) -> Result<ActionSeries, DataError> {
    if lag == 0 {
        return Err(DataError::Invalid {
            path: path.to_path_buf(),
            message: "`action_lag` must be at least 1 (an action is a later joint state)".into(),
        });
    }
    let n = joints.len();
    if n <= lag {
        return Err(DataError::Episode {
            path: path.to_path_buf(),
            episode: span.id.clone(),
            message: format!("{n} joint states: actions from the joint state {lag} later need more"),
        });
    }
    let dim = joints.names.len();
    Ok(ActionSeries {
        dim,
        stamps: joints.stamps[..n - lag].to_vec(),
        values: joints.positions[lag * dim..].to_vec(),
        per_joint: true,
    })
}

/// The action of a commanded `JointTrajectory` at log time `t`, in the joint states' order: the
/// positions of its first point (the target a trajectory controller is sent) for the joints it
/// names; a joint it does not name (a gripper driven by another controller) keeps its
/// joint-state position at `t`. A command naming none of the joints is an error.
fn trajectory_command(m: &JointTrajectory, joints: &JointSeries, t: u64) -> Result<Vec<f64>, String> {
    let point = m.points.first().ok_or("a JointTrajectory without points")?;
    if point.positions.len() != m.joint_names.len() {
        return Err(format!("{} joint names but {} positions", m.joint_names.len(), point.positions.len()));
    }
    if !joints.names.iter().any(|j| m.joint_names.contains(j)) {
        return Err(format!(
            "the command names none of the joint states' joints {:?} (it names {:?})",
            joints.names, m.joint_names
        ));
    }
    let k = joints.stamps.partition_point(|s| s.0 <= t).saturating_sub(1);
    let state = joints.position(k.min(joints.len().saturating_sub(1)));
    Ok(joints
        .names
        .iter()
        .enumerate()
        .map(|(j, name)| match m.joint_names.iter().position(|n| n == name) {
            Some(c) => point.positions[c],
            None => state.get(j).copied().unwrap_or(0.0),
        })
        .collect())
}

fn load_actions(index: &McapIndex, topic: &str, span: &Span, joints: &JointSeries) -> Result<ActionSeries, DataError> {
    let path = index.path();
    let t = required(index, topic, ACTIONS_NEEDED)?;
    check_schema(
        index,
        t,
        &[Float64MultiArray::TYPE_NAME, JointTrajectoryPoint::TYPE_NAME, JointTrajectory::TYPE_NAME],
    )?;
    let is_point = type_matches(&t.schema_name, JointTrajectoryPoint::TYPE_NAME);
    let is_trajectory = type_matches(&t.schema_name, JointTrajectory::TYPE_NAME);
    let r = t.range_inclusive(span.start, span.end);
    if r.is_empty() {
        return Err(DataError::Episode {
            path: path.to_path_buf(),
            episode: span.id.clone(),
            message: format!("no messages on '{topic}' inside the episode"),
        });
    }
    let mut s = ActionSeries { dim: 0, stamps: Vec::new(), values: Vec::new(), per_joint: is_trajectory };
    for i in r {
        let v = if is_point {
            index.decode::<JointTrajectoryPoint>(topic, i)?.positions
        } else if is_trajectory {
            let m: JointTrajectory = index.decode(topic, i)?;
            trajectory_command(&m, joints, t.entries()[i].log_time).map_err(|e| DataError::msg(path, topic, i, e))?
        } else {
            let m: Float64MultiArray = index.decode(topic, i)?;
            if !m.dim.is_empty() {
                let prod = m.dim.iter().try_fold(1usize, |a, d| a.checked_mul(d.size as usize));
                let offset = m.data_offset as usize;
                if prod.and_then(|p| p.checked_add(offset)) != Some(m.data.len()) {
                    return Err(DataError::msg(
                        path,
                        topic,
                        i,
                        format!(
                            "layout sizes {:?} (+offset {offset}) do not match {} values",
                            m.dim.iter().map(|d| d.size).collect::<Vec<_>>(),
                            m.data.len()
                        ),
                    ));
                }
                m.data[offset..].to_vec()
            } else {
                m.data
            }
        };
        if s.stamps.is_empty() {
            if v.is_empty() {
                return Err(DataError::msg(path, topic, i, "empty action vector"));
            }
            s.dim = v.len();
        } else if v.len() != s.dim {
            return Err(DataError::msg(
                path,
                topic,
                i,
                format!("action has {} values, the episode's first had {}", v.len(), s.dim),
            ));
        }
        check_finite(path, topic, i, "action", &v)?;
        s.stamps.push(Timestamp(t.entries()[i].log_time));
        s.values.extend_from_slice(&v);
    }
    Ok(s)
}

pub(crate) fn load_instructions(
    index: &McapIndex,
    topics: &TopicMap,
    span: &Span,
    require: bool,
) -> Result<Vec<Instruction>, DataError> {
    let topic = &topics.instruction;
    let Some(t) = index.topic(topic) else {
        if require {
            return Err(DataError::MissingTopic {
                path: index.path().to_path_buf(),
                topic: topic.clone(),
                what: "instructions (std_msgs/msg/String); set require_instruction = false to allow none".into(),
            });
        }
        return Ok(Vec::new());
    };
    check_schema(index, t, &[RosString::TYPE_NAME])?;
    let r = t.range_inclusive(span.start, span.end);
    let mut texts = Vec::new();
    for i in r {
        let s: RosString = index.decode(topic, i)?;
        texts.push((t.entries()[i].log_time, s.data));
    }
    if texts.is_empty() && require {
        return Err(DataError::Episode {
            path: index.path().to_path_buf(),
            episode: span.id.clone(),
            message: format!("no instruction on '{topic}' inside the episode"),
        });
    }
    let mut out = Vec::with_capacity(texts.len());
    for k in 0..texts.len() {
        let start = texts[k].0;
        let end = texts.get(k + 1).map(|x| x.0).unwrap_or(span.end);
        out.push(Instruction { text: std::mem::take(&mut texts[k].1), span: Some((Timestamp(start), Timestamp(end))) });
    }
    Ok(out)
}

/// Reads the robot episodes of one MCAP file.
///
/// Returns the complete episodes before any damage, the ids of the incomplete ones and the
/// damage itself; errors when the file cannot be read at all, when a required topic is missing
/// or a message is malformed (naming file, topic and message index).
pub fn load_episodes(path: &Path, topics: &TopicMap) -> Result<EpisodeSet, DataError> {
    let index = Arc::new(McapIndex::open_with(path, &IndexOptions::default())?);
    episodes_from_index(index, topics, LoadKind::Robot)
}

/// Like [`load_episodes`] over an existing index (e.g. [`McapIndex::from_bytes`]).
pub fn load_episodes_from_index(index: Arc<McapIndex>, topics: &TopicMap) -> Result<EpisodeSet, DataError> {
    episodes_from_index(index, topics, LoadKind::Robot)
}

pub(crate) fn episodes_from_index(
    index: Arc<McapIndex>,
    topics: &TopicMap,
    kind: LoadKind,
) -> Result<EpisodeSet, DataError> {
    let spans = episode_spans(&index, topics)?;
    let mut set = EpisodeSet {
        path: index.path().to_path_buf(),
        episodes: Vec::new(),
        incomplete: Vec::new(),
        damage: index.damage(),
        skipped: index.skipped(),
        warnings: index.notes().to_vec(),
        index: index.clone(),
    };
    if kind == LoadKind::Robot && set.damage.is_none() && set.skipped.is_empty() {
        // Missing required topics are reported even for a file without episodes (a damaged
        // file may have lost them with the damage: then only its complete episodes count).
        required(&index, &topics.joint_states, "joint states (sensor_msgs/msg/JointState)")?;
        if topics.action_source == ActionSource::Topic {
            required(&index, &topics.action, ACTIONS_NEEDED)?;
        }
    }
    for sp in &spans {
        if sp.complete {
            set.episodes.push(load_episode(&index, topics, sp, kind)?);
        } else {
            set.incomplete.push(sp.id.clone());
        }
    }
    Ok(set)
}
