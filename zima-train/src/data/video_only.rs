//! Video-only sources (docs/design.md §2/§3: egocentric and other clips with no state or actions, for
//! video pre-training): a folder of image sequences or MCAP files with image topics only.
//!
//! - **Image-sequence folder**: every sub-folder holding PNG/JPEG files is one clip; frames are
//!   ordered by file name (plain byte order, so zero-pad frame numbers: `000.png`, `001.png`,
//!   …) and stamped `i / fps` seconds. Image files directly in the root folder form one more
//!   clip named after the folder. Sub-folders without images are listed in
//!   [`VideoOnlySource::warnings`].
//! - **MCAP**: a `.mcap` file, or every `.mcap` file of a folder; each episode (see the
//!   [module docs](super)) × camera is one clip, stamped with log times. Other topics are
//!   ignored; cameras whose name is no [`CameraRole`] get the `egocentric` role. A damaged file
//!   keeps its complete episodes and gets a warning.

use super::episode::{compressed_to_rgb, decode_image, episodes_from_index, LoadKind, TopicMap};
use super::mcap_io::McapIndex;
use super::DataError;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use zima_core::observation::{CameraRole, CameraView, Image, Instruction, Timestamp};

/// Settings of a [`VideoOnlySource`].
#[derive(Debug, Clone, PartialEq)]
pub struct VideoOptions {
    /// Frame rate of image-sequence folders (default 30).
    pub fps: f64,
    /// Topics and camera roles for MCAP files.
    pub topics: TopicMap,
    /// Role of image-sequence clips (default egocentric).
    pub folder_role: CameraRole,
}

impl Default for VideoOptions {
    fn default() -> Self {
        VideoOptions { fps: 30.0, topics: TopicMap::default(), folder_role: CameraRole::Egocentric }
    }
}

#[derive(Debug, Clone)]
enum Frames {
    Files(Vec<PathBuf>),
    Mcap { index: Arc<McapIndex>, topic: String, first: usize },
}

/// One clip: a frame sequence with timestamps and no state or actions.
#[derive(Debug, Clone)]
pub struct VideoClip {
    /// Clip name (`<folder>` or `<file stem>/<episode>/<camera>`).
    pub name: String,
    /// Camera name.
    pub camera: String,
    /// Camera role.
    pub role: CameraRole,
    /// Frame times.
    pub stamps: Vec<Timestamp>,
    /// Instruction segments when the MCAP file has them (usually none).
    pub instructions: Vec<Instruction>,
    frames: Frames,
}

impl VideoClip {
    /// Number of frames.
    pub fn len(&self) -> usize {
        self.stamps.len()
    }

    /// Whether it has no frames.
    pub fn is_empty(&self) -> bool {
        self.stamps.is_empty()
    }

    /// Decodes frame `i`.
    pub fn frame(&self, i: usize) -> Result<Image, DataError> {
        match &self.frames {
            Frames::Files(files) => {
                let p = files.get(i).ok_or_else(|| {
                    DataError::invalid(Path::new(&self.name), format!("clip has {} frames, asked for {i}", files.len()))
                })?;
                let bytes = std::fs::read(p).map_err(|e| DataError::io(p, e))?;
                compressed_to_rgb(&bytes).map_err(|m| DataError::invalid(p, m))
            }
            Frames::Mcap { index, topic, first } => {
                if i >= self.stamps.len() {
                    return Err(DataError::msg(
                        index.path(),
                        topic,
                        first + i,
                        format!("clip has {} frames", self.stamps.len()),
                    ));
                }
                let at = first + i;
                Ok(Image::clone(&*index.cached_image(topic, at, || decode_image(index, topic, at))?))
            }
        }
    }

    /// Frame `i` as a camera view.
    pub fn view(&self, i: usize) -> Result<CameraView, DataError> {
        let image = self.frame(i)?;
        Ok(CameraView { name: self.camera.clone(), role: self.role, image, stamp: self.stamps[i] })
    }

    /// Duration in seconds (first to last frame).
    pub fn duration_secs(&self) -> f64 {
        match (self.stamps.first(), self.stamps.last()) {
            (Some(a), Some(b)) => b.seconds_since(*a),
            _ => 0.0,
        }
    }
}

/// A dataset of video-only clips.
#[derive(Debug, Clone)]
pub struct VideoOnlySource {
    /// The folder or file it was opened from.
    pub root: PathBuf,
    /// The clips, in name order.
    pub clips: Vec<VideoClip>,
    /// Things skipped (empty folders, damaged files' lost tails).
    pub warnings: Vec<String>,
}

fn is_image(p: &Path) -> bool {
    matches!(
        p.extension().and_then(|e| e.to_str()).map(|e| e.to_ascii_lowercase()).as_deref(),
        Some("png" | "jpg" | "jpeg")
    )
}

fn is_mcap(p: &Path) -> bool {
    p.extension().and_then(|e| e.to_str()).map(|e| e.eq_ignore_ascii_case("mcap")).unwrap_or(false)
}

fn sorted_entries(dir: &Path) -> Result<Vec<PathBuf>, DataError> {
    let mut v = Vec::new();
    for e in std::fs::read_dir(dir).map_err(|e| DataError::io(dir, e))? {
        v.push(e.map_err(|e| DataError::io(dir, e))?.path());
    }
    v.sort();
    Ok(v)
}

impl VideoOnlySource {
    /// Opens a folder (image sequences and/or `.mcap` files) or one `.mcap` file.
    pub fn open(path: &Path, options: &VideoOptions) -> Result<VideoOnlySource, DataError> {
        if !(options.fps.is_finite() && options.fps > 0.0) {
            return Err(DataError::invalid(path, format!("fps must be positive, got {}", options.fps)));
        }
        let mut src = VideoOnlySource { root: path.to_path_buf(), clips: Vec::new(), warnings: Vec::new() };
        if path.is_file() {
            src.add_mcap(path, options)?;
        } else {
            let entries = sorted_entries(path)?;
            let root_images: Vec<PathBuf> = entries.iter().filter(|p| p.is_file() && is_image(p)).cloned().collect();
            if !root_images.is_empty() {
                src.add_folder_clip(path, root_images, options);
            }
            for p in &entries {
                if p.is_dir() {
                    let images: Vec<PathBuf> =
                        sorted_entries(p)?.into_iter().filter(|f| f.is_file() && is_image(f)).collect();
                    if images.is_empty() {
                        src.warnings.push(format!("{}: no PNG/JPEG frames, skipped", p.display()));
                    } else {
                        src.add_folder_clip(p, images, options);
                    }
                } else if is_mcap(p) {
                    src.add_mcap(p, options)?;
                }
            }
        }
        if src.clips.is_empty() {
            return Err(DataError::invalid(
                path,
                "no video clips found (image-sequence folders or .mcap files with image topics)",
            ));
        }
        Ok(src)
    }

    fn add_folder_clip(&mut self, dir: &Path, files: Vec<PathBuf>, options: &VideoOptions) {
        let name =
            dir.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| dir.display().to_string());
        let stamps = (0..files.len()).map(|i| Timestamp::from_secs_f64(i as f64 / options.fps)).collect();
        self.clips.push(VideoClip {
            name: name.clone(),
            camera: name,
            role: options.folder_role,
            stamps,
            instructions: Vec::new(),
            frames: Frames::Files(files),
        });
    }

    fn add_mcap(&mut self, path: &Path, options: &VideoOptions) -> Result<(), DataError> {
        let index = Arc::new(McapIndex::open(path)?);
        let set = episodes_from_index(index.clone(), &options.topics, LoadKind::VideoOnly)?;
        self.warnings.extend(set.losses());
        let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        for ep in &set.episodes {
            for c in &ep.cameras {
                let first = index.topic(&c.topic).map(|t| t.first_at_or_after(ep.start.0)).unwrap_or(0);
                self.clips.push(VideoClip {
                    name: format!("{stem}/{}/{}", ep.id, c.name),
                    camera: c.name.clone(),
                    role: c.role,
                    stamps: c.stamps.clone(),
                    instructions: ep.instructions.clone(),
                    frames: Frames::Mcap { index: index.clone(), topic: c.topic.clone(), first },
                });
            }
        }
        Ok(())
    }

    /// Number of clips.
    pub fn len(&self) -> usize {
        self.clips.len()
    }

    /// Whether there are no clips.
    pub fn is_empty(&self) -> bool {
        self.clips.is_empty()
    }
}
