//! Training clips (docs/design.md §2): [`ClipSpec`] (what a clip is), [`Dataset`] (weighted episode
//! collections), [`ClipSampler`] (a deterministic clip per index) and [`PackedClip`] (the
//! augmented three-row canvas frames with states, actions and instruction).
//!
//! # What a clip is
//!
//! With `T = 8K + 1` frames (`K` = [`ClipSpec::chunks`], 8 = [`ClipSpec::frames_per_chunk`])
//! and stride `r` = [`ClipSpec::frame_stride`]:
//!
//! - **Frames.** The episode's **first camera** (in [`Episode::cameras`] order, i.e. the
//!   [`TopicMap`] order) is the reference clock: a clip starting at its frame `i` takes its
//!   frames `i, i + r, …, i + (T−1)·r`, whose log times are the clip's frame times `t_0..t_{T−1}`.
//!   Every other camera contributes, at each `t_j`, its last frame at or before `t_j`.
//! - **Actions.** `H` = [`ClipSpec::horizon`] query times evenly spaced from the first to the
//!   last frame time, `τ_h = t_0 + ⌊(t_{T−1} − t_0)·h / (H−1)⌋` ns (`τ_0 = t_0` when `H = 1`);
//!   step `h` of the native chunk is the last action at or before `τ_h` (zero-order hold: the
//!   command in force at that time).
//! - **States.** `K + 1` native joint states, the last joint state at or before the times of
//!   frames `0, 8, 16, …, 8K`: `states[k]` for `k < K` is the state at the start of chunk `k`
//!   (`states[0]` is the clip start, the anchor of the chunk-relative action encoding) and
//!   `states[K]` the state at the clip's last frame (the outcome of the last chunk). Values are
//!   in joint-state order, or in [`Dataset::state_names`] order when that is set (the
//!   embodiment's native state order, what [`zima_core::Embodiment::encode_state`] expects).
//! - **Instruction.** The text of the instruction segment the clip lies in.
//!
//! # Valid clip starts
//!
//! A start is valid when all `(T−1)·r + 1` reference frames exist, the whole clip (first to last
//! frame time) lies inside one instruction segment `[a, b)` (the episode's last segment
//! includes its end; an episode without instructions is one segment with an empty
//! instruction, frames before an episode's first instruction belong to no segment), and every
//! other stream — each other camera and, for robot episodes, the joint states and actions — has
//! a sample at or before the clip's first frame time (so "last at or before" never has to
//! guess). The valid starts of each segment form one contiguous range; they are found once,
//! when the sampler is built. Episodes without a valid start are skipped and listed in
//! [`ClipSampler::skipped`]; a dataset without any valid start is an error
//! ([`ClipError::NoClips`]) that names every episode and why.
//!
//! # Clips that run past the end
//!
//! With [`ClipSpec::tail`] `= n > 0` a clip of the episode's last instruction segment may
//! start up to `n` reference frames closer to the segment's end than a whole clip allows (it
//! still starts inside the episode), so every recorded frame can be the clip's first — the
//! observation a policy acts from — down to the last `span − n` frames. Frames past the end
//! repeat the last one at times extrapolated with the reference camera's mean frame period;
//! the states and actions at those times are the last recorded ones (the zero-order hold above:
//! the robot stays where it ended). Episodes with too few frames for a whole clip are then
//! usable too, from `span − n` frames on.
//!
//! # Sampling
//!
//! [`ClipSampler::sample`]`(index)` depends only on the sampler's seed and `index`: a
//! counter-based generator ([`SampleRng`]) picks a dataset with probability proportional to its
//! weight, then a start uniformly among all valid starts of that dataset (so longer episodes are
//! picked more often). Any index can be drawn on any thread in any order, and a resumed run that
//! continues at the next index sees the same data. Augmentation uses its own stream of the same
//! (seed, index), so turning it off does not change which clip an index picks.
//!
//! Video-only episodes (no joint states and no actions, e.g. from [`load_video_episodes`]) give
//! clips with `states` and `actions` set to `None`.

use super::augment::{pack_frame, AugmentConfig, AugmentParams, SampleRng};
use super::episode::{episodes_from_index, load_episodes, Episode, EpisodeSet, LoadKind, TopicMap};
use super::mcap_io::{IndexOptions, McapIndex};
use super::DataError;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use zima_core::embodiment::NativeChunk;
use zima_core::observation::{CameraRole, CameraView, CanvasSpec, ObservationError, Timestamp, ViewMask, CANVAS_ROWS};

/// [`SampleRng`] stream of the clip choice (dataset and start).
pub const STREAM_CLIP: u64 = 0;
/// [`SampleRng`] stream of the augmentation.
pub const STREAM_AUGMENT: u64 = 1;

/// Errors of clip sampling, augmentation and prefetching.
#[derive(Debug, thiserror::Error)]
pub enum ClipError {
    /// The clip spec, augmentation or sampler settings are invalid.
    #[error("invalid clip settings: {0}")]
    Config(String),
    /// An episode cannot be used as it is (embodiment mismatch, missing joint, camera rows).
    #[error("dataset '{dataset}', {}: episode '{episode}': {message}", .path.display())]
    Episode {
        /// The dataset.
        dataset: String,
        /// The episode's file.
        path: PathBuf,
        /// The episode id.
        episode: String,
        /// What is wrong.
        message: String,
    },
    /// A dataset has no valid clip start at all.
    #[error("dataset '{dataset}' has no valid clip of {frames} frames ({span} camera frames at stride {stride}): {}", skipped_list(.skipped))]
    NoClips {
        /// The dataset.
        dataset: String,
        /// Frames per clip.
        frames: usize,
        /// Frame stride.
        stride: usize,
        /// Reference-camera frames one clip spans.
        span: usize,
        /// Every episode of the dataset with the reason it has no clip.
        skipped: Vec<SkippedEpisode>,
    },
    /// Decoding or packing a clip failed.
    #[error("clip {index} (dataset '{dataset}', {}: episode '{episode}'): {source}", .path.display())]
    Decode {
        /// The clip index.
        index: u64,
        /// The dataset.
        dataset: String,
        /// The episode's file.
        path: PathBuf,
        /// The episode id.
        episode: String,
        /// The decode error (names topic and message).
        source: Box<DataError>,
    },
    /// Packing the canvas failed.
    #[error("clip {index} (dataset '{dataset}', episode '{episode}'): canvas: {source}")]
    Canvas {
        /// The clip index.
        index: u64,
        /// The dataset.
        dataset: String,
        /// The episode id.
        episode: String,
        /// The canvas error.
        source: ObservationError,
    },
    /// Loading a dataset's files failed.
    #[error(transparent)]
    Data(#[from] DataError),
    /// A prefetch worker panicked while producing clip `index`.
    #[error("prefetch worker panicked on clip {index}: {message}")]
    Panicked {
        /// The clip index.
        index: u64,
        /// The panic message.
        message: String,
    },
    /// The prefetcher cannot deliver (its workers could not start or have stopped).
    #[error("prefetcher: {0}")]
    Prefetch(String),
}

fn skipped_list(s: &[SkippedEpisode]) -> String {
    if s.is_empty() {
        return "it has no episodes".into();
    }
    s.iter().map(|e| e.to_string()).collect::<Vec<_>>().join("; ")
}

/// What a clip is (a pipeline config section, e.g. `[data.clip]`); see the module docs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ClipSpec {
    /// Temporal chunks K (default 4 → 33 frames).
    pub chunks: usize,
    /// Frames per chunk (default 8).
    pub frames_per_chunk: usize,
    /// Native action steps H over the clip's time span (default 24).
    pub horizon: usize,
    /// Frames are taken every `frame_stride` reference-camera frames (default 1).
    pub frame_stride: usize,
    /// Canvas row size `[row_height, width]` in pixels (default `[160, 256]`).
    pub view: [usize; 2],
    /// Value of padded canvas rows in `[-1, 1]` units (default −1, black).
    pub pad_value: f32,
    /// Reference frames a clip may run past the end of its episode (default 0; see "Clips
    /// that run past the end" in the module docs).
    pub tail: usize,
}

impl Default for ClipSpec {
    fn default() -> Self {
        ClipSpec {
            chunks: 4,
            frames_per_chunk: 8,
            horizon: 24,
            frame_stride: 1,
            view: [160, 256],
            pad_value: -1.0,
            tail: 0,
        }
    }
}

impl ClipSpec {
    /// Frames per clip, `frames_per_chunk · chunks + 1`.
    pub fn frames(&self) -> usize {
        self.frames_per_chunk * self.chunks + 1
    }

    /// Reference-camera frames one clip spans, `(frames − 1) · frame_stride + 1`.
    pub fn camera_span(&self) -> usize {
        (self.frames() - 1) * self.frame_stride + 1
    }

    /// Clip frame numbers of the `K + 1` states: `0, 8, …, 8K`.
    pub fn state_frames(&self) -> Vec<usize> {
        (0..=self.chunks).map(|k| k * self.frames_per_chunk).collect()
    }

    /// The canvas layout.
    pub fn canvas(&self) -> CanvasSpec {
        CanvasSpec { width: self.view[1], row_height: self.view[0], pad_value: self.pad_value }
    }

    /// Floats of one packed frame, `3 · 3·row_height · width`.
    pub fn frame_len(&self) -> usize {
        3 * CANVAS_ROWS * self.view[0] * self.view[1]
    }

    /// Checks that every count is at least 1 and the pad value lies in `[-1, 1]`.
    pub fn validate(&self) -> Result<(), ClipError> {
        for (name, v) in [
            ("chunks", self.chunks),
            ("frames_per_chunk", self.frames_per_chunk),
            ("horizon", self.horizon),
            ("frame_stride", self.frame_stride),
            ("view row height", self.view[0]),
            ("view width", self.view[1]),
        ] {
            if v == 0 {
                return Err(ClipError::Config(format!("clip {name} must be at least 1")));
            }
        }
        if self.tail >= self.camera_span() {
            return Err(ClipError::Config(format!(
                "clip tail {} must be below the clip's span of {} reference frames (a clip starts inside its episode)",
                self.tail,
                self.camera_span()
            )));
        }
        if !(self.pad_value.is_finite() && (-1.0..=1.0).contains(&self.pad_value)) {
            return Err(ClipError::Config(format!("pad_value must be in [-1, 1], got {}", self.pad_value)));
        }
        Ok(())
    }
}

/// A weighted collection of episodes of one embodiment.
#[derive(Debug, Clone)]
pub struct Dataset {
    /// Dataset name (in errors and on every clip).
    pub name: String,
    /// Embodiment name; episodes recorded for another embodiment are an error.
    pub embodiment: String,
    /// Sampling weight (finite, ≥ 0; the datasets' weights need not sum to 1).
    pub weight: f64,
    /// The episodes (robot or video-only).
    pub episodes: Vec<Episode>,
    /// Native state order by joint name (usually `Embodiment::state_names`); `None`: the joint
    /// states' own order.
    pub state_names: Option<Vec<String>>,
    /// Camera role overrides by camera name (default: the role the episode's [`TopicMap`] gave).
    pub camera_roles: BTreeMap<String, CameraRole>,
}

impl Dataset {
    /// A dataset over `episodes`.
    pub fn new(name: &str, embodiment: &str, weight: f64, episodes: Vec<Episode>) -> Dataset {
        Dataset {
            name: name.to_string(),
            embodiment: embodiment.to_string(),
            weight,
            episodes,
            state_names: None,
            camera_roles: BTreeMap::new(),
        }
    }

    /// Loads the complete robot episodes of `paths` ([`load_episodes`]); also returns the
    /// files' warnings (damage, incomplete episodes).
    pub fn load_files(
        name: &str,
        embodiment: &str,
        weight: f64,
        paths: &[PathBuf],
        topics: &TopicMap,
    ) -> Result<(Dataset, Vec<String>), ClipError> {
        let mut episodes = Vec::new();
        let mut warnings = Vec::new();
        for p in paths {
            let set = load_episodes(p, topics)?;
            warnings.extend(set_warnings(&set));
            episodes.extend(set.episodes);
        }
        Ok((Dataset::new(name, embodiment, weight, episodes), warnings))
    }

    /// Sets the native state order (builder style).
    pub fn with_state_names(mut self, names: Vec<String>) -> Dataset {
        self.state_names = Some(names);
        self
    }

    /// Overrides the role of camera `name` (builder style).
    pub fn with_camera_role(mut self, name: &str, role: CameraRole) -> Dataset {
        self.camera_roles.insert(name.to_string(), role);
        self
    }
}

fn set_warnings(set: &EpisodeSet) -> Vec<String> {
    let mut w = set.warnings.clone();
    w.extend(set.losses());
    w
}

/// Reads the episodes of an MCAP file as video-only episodes: cameras (and instructions, if
/// any) only; cameras whose name is no role get the `egocentric` role.
pub fn load_video_episodes(path: &Path, topics: &TopicMap) -> Result<EpisodeSet, DataError> {
    let index = Arc::new(McapIndex::open_with(path, &IndexOptions::default())?);
    episodes_from_index(index, topics, LoadKind::VideoOnly)
}

/// An episode without a valid clip, and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SkippedEpisode {
    /// The dataset.
    pub dataset: String,
    /// The episode's file.
    pub path: PathBuf,
    /// The episode id.
    pub episode: String,
    /// Why it has no clip.
    pub reason: String,
}

impl std::fmt::Display for SkippedEpisode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: episode '{}': {}", self.path.display(), self.episode, self.reason)
    }
}

/// Where a clip lies and which samples it takes (no pixels decoded).
#[derive(Debug, Clone, PartialEq)]
pub struct ClipLocation {
    /// The clip index.
    pub index: u64,
    /// Dataset number (sampler order).
    pub dataset: usize,
    /// Episode number inside the dataset.
    pub episode: usize,
    /// First reference-camera frame.
    pub start: usize,
    /// Frame index per camera and clip frame, `[C][T]`.
    pub frames: Vec<Vec<usize>>,
    /// Reference-camera frame times, `[T]`.
    pub frame_times: Vec<Timestamp>,
    /// Times of the `K + 1` states (frames 0, 8, …, 8K).
    pub state_times: Vec<Timestamp>,
    /// Joint-state sample of each state time (robot episodes).
    pub state_indices: Option<Vec<usize>>,
    /// The `H` action query times `τ_h`.
    pub action_times: Vec<Timestamp>,
    /// Action sample of each query time (robot episodes).
    pub action_indices: Option<Vec<usize>>,
    /// The instruction segment `[a, b)` the clip lies in.
    pub segment: (Timestamp, Timestamp),
    /// The segment's instruction (empty when the episode has none).
    pub instruction: String,
}

/// A decoded, not yet augmented clip.
#[derive(Debug, Clone, PartialEq)]
pub struct Clip {
    /// Where it lies.
    pub location: ClipLocation,
    /// Dataset name.
    pub dataset: String,
    /// Embodiment name.
    pub embodiment: String,
    /// The episode's file.
    pub path: PathBuf,
    /// The episode id.
    pub episode: String,
    /// Views per clip frame, `[T][C]` in camera order (roles after the dataset's overrides).
    pub views: Vec<Vec<CameraView>>,
    /// `K + 1` native states `[K+1][J]` (see the module docs); `None` for video-only clips.
    pub states: Option<Vec<Vec<f64>>>,
    /// The `[H, A]` native action chunk; `None` for video-only clips.
    pub actions: Option<NativeChunk>,
    /// The instruction (empty when the episode has none).
    pub instruction: String,
}

/// An augmented clip packed into three-row canvas frames: what a training step consumes.
#[derive(Debug, Clone, PartialEq)]
pub struct PackedClip {
    /// The clip index.
    pub index: u64,
    /// Dataset name.
    pub dataset: String,
    /// Embodiment name.
    pub embodiment: String,
    /// The episode's file.
    pub path: PathBuf,
    /// The episode id.
    pub episode: String,
    /// First reference-camera frame in the episode.
    pub start: usize,
    /// Frames T.
    pub num_frames: usize,
    /// The canvas layout of every frame.
    pub canvas: CanvasSpec,
    /// Row-major `[T, 3, 3·row_height, width]` floats in `[-1, 1]` (channel-first per frame).
    pub frames: Vec<f32>,
    /// Which canvas rows hold a view (the same for every frame).
    pub view_mask: ViewMask,
    /// Reference-camera frame times, `[T]`.
    pub frame_times: Vec<Timestamp>,
    /// `K + 1` native states `[K+1][J]`: chunk starts 0..K−1, then the last frame; `None` for
    /// video-only clips.
    pub states: Option<Vec<Vec<f64>>>,
    /// The `[H, A]` native action chunk; `None` for video-only clips.
    pub actions: Option<NativeChunk>,
    /// Native action dimension A (0 for video-only clips).
    pub action_dim: usize,
    /// The instruction (empty when the episode has none).
    pub instruction: String,
    /// The augmentation that was applied.
    pub augment: AugmentParams,
}

impl PackedClip {
    /// Frame `t` as `[3, 3·row_height, width]` floats.
    pub fn frame(&self, t: usize) -> &[f32] {
        let n = 3 * self.canvas.height() * self.canvas.width;
        &self.frames[t * n..(t + 1) * n]
    }

    /// Pixel of frame `t`, channel `c`, canvas row `y` (0..3·row_height), column `x`.
    pub fn at(&self, t: usize, c: usize, y: usize, x: usize) -> f32 {
        let (h, w) = (self.canvas.height(), self.canvas.width);
        self.frames[((t * 3 + c) * h + y) * w + x]
    }
}

#[derive(Debug, Clone)]
struct StartRange {
    lo: usize,
    hi: usize,
    /// One past the segment's last reference frame: clip frames from here on are the tail.
    end: usize,
    segment: (Timestamp, Timestamp),
    instruction: Option<usize>,
}

impl StartRange {
    fn len(&self) -> u64 {
        (self.hi - self.lo) as u64
    }
}

#[derive(Debug, Clone)]
struct EpisodePlan {
    ranges: Vec<StartRange>,
    roles: Vec<CameraRole>,
    joint_order: Option<Vec<usize>>,
    robot: bool,
}

#[derive(Debug, Clone)]
struct DatasetPlan {
    data: Dataset,
    episodes: Vec<EpisodePlan>,
    /// `cum[e]` = valid starts of episodes `0..=e`.
    cum: Vec<u64>,
    total: u64,
    action_dim: usize,
}

/// Draws clips from weighted datasets, deterministically per index (see the module docs).
#[derive(Debug, Clone)]
pub struct ClipSampler {
    datasets: Vec<DatasetPlan>,
    weight_cum: Vec<f64>,
    spec: ClipSpec,
    augment: AugmentConfig,
    seed: u64,
    skipped: Vec<SkippedEpisode>,
    /// When set, only these clip frames are decoded and packed (see
    /// [`ClipSampler::with_frames_read`]).
    frames_read: Option<Vec<bool>>,
}

/// Times of the reference frames `nominal`: their stamps up to `end` (exclusive), and past it
/// the last stamp plus the camera's mean frame period per frame.
fn tail_times(stamps: &[Timestamp], nominal: &[usize], end: usize) -> Vec<Timestamp> {
    let last = stamps[end - 1].0;
    let period = if end > 1 { (last - stamps[0].0) / (end as u64 - 1) } else { 0 };
    nominal
        .iter()
        .map(|&i| if i < end { stamps[i] } else { Timestamp(last + (i - (end - 1)) as u64 * period) })
        .collect()
}

fn last_at_or_before(stamps: &[Timestamp], t: Timestamp) -> usize {
    stamps.partition_point(|s| *s <= t).saturating_sub(1)
}

/// The valid start ranges of one episode, or why it has none.
fn valid_starts(ep: &Episode, spec: &ClipSpec, robot: bool) -> Result<Vec<StartRange>, String> {
    let Some(reference) = ep.cameras.first() else { return Err("the episode has no cameras".into()) };
    let n = reference.stamps.len();
    let span = spec.camera_span();
    if n + spec.tail < span {
        return Err(format!(
            "{n} frames on camera '{}', a clip of {} frames at stride {} with a tail of {} needs {}",
            reference.name,
            spec.frames(),
            spec.frame_stride,
            spec.tail,
            span - spec.tail
        ));
    }
    let mut required = Timestamp(0);
    for c in &ep.cameras[1..] {
        let Some(first) = c.stamps.first() else { return Err(format!("camera '{}' has no frames", c.name)) };
        required = required.max(*first);
    }
    if robot {
        for s in [ep.joints.stamps.first(), ep.actions.stamps.first()].into_iter().flatten() {
            required = required.max(*s);
        }
    }
    let mut segments = Vec::new();
    if ep.instructions.is_empty() {
        segments.push((ep.start, ep.end, true, None));
    } else {
        for (k, ins) in ep.instructions.iter().enumerate() {
            match ins.span {
                Some((a, b)) => segments.push((a, b, b >= ep.end, Some(k))),
                None => segments.push((ep.start, ep.end, true, Some(k))),
            }
        }
    }
    let st = &reference.stamps;
    let mut ranges = Vec::new();
    let mut longest = 0;
    for (a, b, inclusive, instruction) in segments {
        let from = a.max(required);
        let lo = st.partition_point(|s| *s < from);
        let end = if inclusive { st.partition_point(|s| *s <= b) } else { st.partition_point(|s| *s < b) };
        longest = longest.max(end.saturating_sub(lo));
        // only the episode's last segment may run past its end (nothing follows it)
        let tail = if inclusive { spec.tail } else { 0 };
        if end + tail >= lo + span && end > lo {
            ranges.push(StartRange { lo, hi: end + tail + 1 - span, end, segment: (a, b), instruction });
        }
    }
    if ranges.is_empty() {
        let what = if ep.instructions.is_empty() { "the episode" } else { "its longest instruction segment" };
        return Err(format!(
            "a clip needs {span} consecutive frames of camera '{}' inside one instruction segment, after the first \
             sample of every other stream; {what} holds {longest}",
            reference.name
        ));
    }
    Ok(ranges)
}

fn plan_dataset(data: Dataset, spec: &ClipSpec, skipped: &mut Vec<SkippedEpisode>) -> Result<DatasetPlan, ClipError> {
    let mut episodes = Vec::with_capacity(data.episodes.len());
    let mut cum = Vec::with_capacity(data.episodes.len());
    let mut total = 0u64;
    let mut action_dim: Option<(usize, String)> = None;
    let mut mine = Vec::new();
    for ep in &data.episodes {
        let fail = |message: String| ClipError::Episode {
            dataset: data.name.clone(),
            path: ep.path().to_path_buf(),
            episode: ep.id.clone(),
            message,
        };
        if let Some(e) = &ep.embodiment {
            if *e != data.embodiment {
                return Err(fail(format!("recorded for embodiment '{e}', the dataset is '{}'", data.embodiment)));
            }
        }
        let robot = match (ep.joints.is_empty(), ep.actions.is_empty()) {
            (true, true) => false,
            (false, false) => true,
            (true, false) => return Err(fail("has actions but no joint states".into())),
            (false, true) => return Err(fail("has joint states but no actions".into())),
        };
        if robot {
            match &action_dim {
                None => action_dim = Some((ep.actions.dim, ep.id.clone())),
                Some((d, first)) if *d != ep.actions.dim => {
                    return Err(fail(format!(
                        "actions have {} values, episode '{first}' of the dataset has {d}",
                        ep.actions.dim
                    )))
                }
                Some(_) => {}
            }
        }
        let joint_order = match (&data.state_names, robot) {
            (Some(names), true) => Some(
                names
                    .iter()
                    .map(|n| {
                        ep.joints.names.iter().position(|m| m == n).ok_or_else(|| {
                            fail(format!("joint '{n}' is not among the joint states {:?}", ep.joints.names))
                        })
                    })
                    .collect::<Result<Vec<_>, _>>()?,
            ),
            _ => None,
        };
        let roles: Vec<CameraRole> =
            ep.cameras.iter().map(|c| data.camera_roles.get(&c.name).copied().unwrap_or(c.role)).collect();
        let mut owner: [Option<&str>; CANVAS_ROWS] = [None; CANVAS_ROWS];
        for (c, role) in ep.cameras.iter().zip(&roles) {
            let row = role.canonical_row();
            if let Some(first) = owner[row] {
                return Err(fail(format!(
                    "cameras '{first}' and '{}' both map to canvas row {row}; give one of them another role \
                     (Dataset::with_camera_role)",
                    c.name
                )));
            }
            owner[row] = Some(&c.name);
        }
        let ranges = match valid_starts(ep, spec, robot) {
            Ok(r) => r,
            Err(reason) => {
                mine.push(SkippedEpisode {
                    dataset: data.name.clone(),
                    path: ep.path().to_path_buf(),
                    episode: ep.id.clone(),
                    reason,
                });
                Vec::new()
            }
        };
        total += ranges.iter().map(StartRange::len).sum::<u64>();
        cum.push(total);
        episodes.push(EpisodePlan { ranges, roles, joint_order, robot });
    }
    if total == 0 {
        return Err(ClipError::NoClips {
            dataset: data.name.clone(),
            frames: spec.frames(),
            stride: spec.frame_stride,
            span: spec.camera_span(),
            skipped: mine,
        });
    }
    skipped.extend(mine);
    let action_dim = action_dim.map(|a| a.0).unwrap_or(0);
    Ok(DatasetPlan { data, episodes, cum, total, action_dim })
}

impl ClipSampler {
    /// Builds the sampler: checks the settings and every episode, and finds the valid clip
    /// starts once.
    ///
    /// Errors: invalid spec or augmentation, no datasets, a weight that is negative or not
    /// finite, all weights zero, an episode that cannot be used ([`ClipError::Episode`]), or a
    /// dataset without any valid clip ([`ClipError::NoClips`]).
    pub fn new(
        datasets: Vec<Dataset>,
        spec: ClipSpec,
        augment: AugmentConfig,
        seed: u64,
    ) -> Result<ClipSampler, ClipError> {
        spec.validate()?;
        augment.validate().map_err(ClipError::Config)?;
        if datasets.is_empty() {
            return Err(ClipError::Config("no datasets to sample from".into()));
        }
        let mut weight_cum = Vec::with_capacity(datasets.len());
        let mut sum = 0.0;
        for d in &datasets {
            if !(d.weight.is_finite() && d.weight >= 0.0) {
                return Err(ClipError::Config(format!(
                    "dataset '{}' has weight {}, expected a finite value >= 0",
                    d.name, d.weight
                )));
            }
            sum += d.weight;
            weight_cum.push(sum);
        }
        if sum <= 0.0 {
            return Err(ClipError::Config("every dataset has weight 0".into()));
        }
        let mut skipped = Vec::new();
        let mut plans = Vec::with_capacity(datasets.len());
        for d in datasets {
            plans.push(plan_dataset(d, &spec, &mut skipped)?);
        }
        Ok(ClipSampler { datasets: plans, weight_cum, spec, augment, seed, skipped, frames_read: None })
    }

    /// A sampler that decodes and packs only clip frames `frames` (indices into the clip's
    /// [`ClipSpec::frames`]) and frame 0, which fixes the clip's contrast jitter; every other
    /// frame of a [`PackedClip`] holds the pad value and is not read from the file. For stages
    /// that read a few frames of each clip (the Fast head reads the chunk starts): their
    /// frames, states, actions and augmentation are those of the full sampler bit for bit, at
    /// a fraction of the image decoding.
    ///
    /// Errors: an index outside the clip.
    pub fn with_frames_read(mut self, frames: &[usize]) -> Result<ClipSampler, ClipError> {
        let t = self.spec.frames();
        let mut read = vec![false; t];
        read[0] = true;
        for &f in frames {
            *read
                .get_mut(f)
                .ok_or_else(|| ClipError::Config(format!("frames_read: frame {f} outside a clip of {t} frames")))? =
                true;
        }
        self.frames_read = Some(read);
        Ok(self)
    }

    /// Whether clip frame `t` is decoded (every frame unless [`ClipSampler::with_frames_read`]).
    pub fn reads_frame(&self, t: usize) -> bool {
        self.frames_read.as_ref().is_none_or(|r| r.get(t).copied().unwrap_or(false))
    }

    /// The clip spec.
    pub fn spec(&self) -> &ClipSpec {
        &self.spec
    }

    /// The augmentation settings.
    pub fn augment(&self) -> &AugmentConfig {
        &self.augment
    }

    /// The seed.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// Number of datasets.
    pub fn num_datasets(&self) -> usize {
        self.datasets.len()
    }

    /// Dataset number `i` (sampler order); `None` when out of range.
    pub fn dataset(&self, i: usize) -> Option<&Dataset> {
        self.datasets.get(i).map(|d| &d.data)
    }

    /// Number of valid clip starts of dataset `i` (0 when out of range).
    pub fn valid_starts(&self, i: usize) -> u64 {
        self.datasets.get(i).map(|d| d.total).unwrap_or(0)
    }

    /// The episodes without a valid clip (in datasets that have clips elsewhere).
    pub fn skipped(&self) -> &[SkippedEpisode] {
        &self.skipped
    }

    /// The episode a location refers to.
    pub fn episode(&self, loc: &ClipLocation) -> Option<&Episode> {
        self.datasets.get(loc.dataset).and_then(|d| d.data.episodes.get(loc.episode))
    }

    /// Where clip `index` lies (cheap: no decoding). Depends only on (seed, index).
    pub fn locate(&self, index: u64) -> ClipLocation {
        let mut rng = SampleRng::new(self.seed, index, STREAM_CLIP);
        let total_w = self.weight_cum.last().copied().unwrap_or(0.0);
        let u = rng.next_f64() * total_w;
        let di = self.weight_cum.partition_point(|c| *c <= u).min(self.datasets.len() - 1);
        let d = &self.datasets[di];
        let k = rng.below(d.total);
        let ei = d.cum.partition_point(|c| *c <= k).min(d.episodes.len() - 1);
        let mut offset = k - if ei > 0 { d.cum[ei - 1] } else { 0 };
        let plan = &d.episodes[ei];
        let mut range = &plan.ranges[0];
        for r in &plan.ranges {
            range = r;
            if offset < r.len() {
                break;
            }
            offset -= r.len();
        }
        let start = range.lo + offset as usize;
        let ep = &d.data.episodes[ei];
        let spec = &self.spec;
        let t = spec.frames();
        let nominal: Vec<usize> = (0..t).map(|j| start + j * spec.frame_stride).collect();
        let reference: Vec<usize> = nominal.iter().map(|&i| i.min(range.end - 1)).collect();
        let frame_times = tail_times(&ep.cameras[0].stamps, &nominal, range.end);
        let frames = ep
            .cameras
            .iter()
            .enumerate()
            .map(|(ci, c)| {
                if ci == 0 {
                    reference.clone()
                } else {
                    frame_times.iter().map(|&ft| last_at_or_before(&c.stamps, ft)).collect()
                }
            })
            .collect();
        let state_times: Vec<Timestamp> = spec.state_frames().into_iter().map(|f| frame_times[f]).collect();
        let (t0, t1) = (frame_times[0].0, frame_times[t - 1].0);
        let h = spec.horizon;
        let action_times: Vec<Timestamp> = (0..h)
            .map(|s| {
                if h == 1 {
                    Timestamp(t0)
                } else {
                    Timestamp(t0 + ((t1 - t0) as u128 * s as u128 / (h - 1) as u128) as u64)
                }
            })
            .collect();
        let state_indices =
            plan.robot.then(|| state_times.iter().map(|&st| last_at_or_before(&ep.joints.stamps, st)).collect());
        let action_indices =
            plan.robot.then(|| action_times.iter().map(|&at| last_at_or_before(&ep.actions.stamps, at)).collect());
        let instruction =
            range.instruction.and_then(|k| ep.instructions.get(k)).map(|i| i.text.clone()).unwrap_or_default();
        ClipLocation {
            index,
            dataset: di,
            episode: ei,
            start,
            frames,
            frame_times,
            state_times,
            state_indices,
            action_times,
            action_indices,
            segment: range.segment,
            instruction,
        }
    }

    /// Decodes clip `index` (no augmentation). Depends only on (seed, index).
    pub fn sample(&self, index: u64) -> Result<Clip, ClipError> {
        let location = self.locate(index);
        let d = &self.datasets[location.dataset];
        let ep = &d.data.episodes[location.episode];
        let plan = &d.episodes[location.episode];
        let decode_err = |source: DataError| ClipError::Decode {
            index,
            dataset: d.data.name.clone(),
            path: ep.path().to_path_buf(),
            episode: ep.id.clone(),
            source: Box::new(source),
        };
        let t = location.frame_times.len();
        let mut views: Vec<Vec<CameraView>> = (0..t).map(|_| Vec::with_capacity(ep.cameras.len())).collect();
        for (ci, indices) in location.frames.iter().enumerate() {
            // A slower camera repeats a frame: decode it once and copy it.
            let mut j = 0;
            while j < indices.len() {
                if !self.reads_frame(j) {
                    j += 1;
                    continue;
                }
                let fi = indices[j];
                let mut view = ep.frame(ci, fi).map_err(decode_err)?;
                view.role = plan.roles[ci];
                let mut k = j + 1;
                while k < indices.len() && indices[k] == fi && self.reads_frame(k) {
                    views[k].push(view.clone());
                    k += 1;
                }
                views[j].push(view);
                j = k;
            }
        }
        let states = location.state_indices.as_ref().map(|idx| {
            idx.iter()
                .map(|&i| {
                    let row = ep.joints.position(i);
                    match &plan.joint_order {
                        Some(order) => order.iter().map(|&k| row[k]).collect(),
                        None => row.to_vec(),
                    }
                })
                .collect()
        });
        // actions per joint (next state, a JointTrajectory command) follow the states' reordering
        let action_order = plan.joint_order.as_ref().filter(|o| ep.actions.per_joint && o.len() == ep.actions.dim);
        let actions = location.action_indices.as_ref().map(|idx| NativeChunk {
            dim: ep.actions.dim,
            values: idx
                .iter()
                .flat_map(|&i| {
                    let row = ep.actions.action(i);
                    match action_order {
                        Some(order) => order.iter().map(|&k| row[k]).collect::<Vec<f64>>(),
                        None => row.to_vec(),
                    }
                })
                .collect(),
        });
        Ok(Clip {
            instruction: location.instruction.clone(),
            location,
            dataset: d.data.name.clone(),
            embodiment: d.data.embodiment.clone(),
            path: ep.path().to_path_buf(),
            episode: ep.id.clone(),
            views,
            states,
            actions,
        })
    }

    /// Augments a decoded clip (parameters from its index's augmentation stream) and packs
    /// every frame into the three-row canvas.
    pub fn pack(&self, clip: Clip) -> Result<PackedClip, ClipError> {
        let index = clip.location.index;
        // (the largest frame: with `with_frames_read` the unread frames have no views)
        let cameras = clip.views.iter().map(Vec::len).max().unwrap_or(0);
        let params = self.augment.draw(&mut SampleRng::new(self.seed, index, STREAM_AUGMENT), cameras);
        let canvas = self.spec.canvas();
        let t = clip.views.len();
        let n = self.spec.frame_len();
        let mut frames = vec![0.0f32; t * n];
        let mut view_mask = ViewMask::default();
        let mut pivots = [None; CANVAS_ROWS];
        for (views, out) in clip.views.iter().zip(frames.chunks_exact_mut(n)) {
            if views.is_empty() && cameras > 0 {
                // a frame the sampler does not read (`with_frames_read`)
                out.fill(canvas.pad_value);
                continue;
            }
            view_mask = pack_frame(views, &params.crops, &canvas, out).map_err(|source| ClipError::Canvas {
                index,
                dataset: clip.dataset.clone(),
                episode: clip.episode.clone(),
                source,
            })?;
            params.jitter.apply_canvas(out, &canvas, view_mask, &mut pivots);
        }
        let action_dim = clip.actions.as_ref().map(|a| a.dim).unwrap_or(0);
        Ok(PackedClip {
            index,
            dataset: clip.dataset,
            embodiment: clip.embodiment,
            path: clip.path,
            episode: clip.episode,
            start: clip.location.start,
            num_frames: t,
            canvas,
            frames,
            view_mask,
            frame_times: clip.location.frame_times,
            states: clip.states,
            actions: clip.actions,
            action_dim,
            instruction: clip.instruction,
            augment: params,
        })
    }

    /// Samples, decodes, augments and packs clip `index` ([`ClipSampler::sample`] then
    /// [`ClipSampler::pack`]).
    pub fn sample_packed(&self, index: u64) -> Result<PackedClip, ClipError> {
        self.pack(self.sample(index)?)
    }

    /// The native action dimension of dataset `i` (0 for video-only datasets or out of range).
    pub fn action_dim(&self, i: usize) -> usize {
        self.datasets.get(i).map(|d| d.action_dim).unwrap_or(0)
    }
}
