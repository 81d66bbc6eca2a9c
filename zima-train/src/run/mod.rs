//! Run management: the files a training run leaves behind, and how to resume from them.
//!
//! A run lives in one folder ([`RunDir`]):
//!
//! ```text
//! <run>/
//!   config.json                      the run's configuration, pretty JSON (RunDir::write_config)
//!   metrics.jsonl                    one JSON object per line, each with an integer "step" (metrics)
//!   loss.png                         loss curves re-drawn from metrics.jsonl (plot)
//!   checkpoints/
//!     step_00001000.safetensors      one self-contained checkpoint per file (checkpoint)
//!     step_00002000.safetensors
//!     .step_00003000.safetensors.tmp-<pid>-<n>   a write in progress (or one a crash left behind)
//! ```
//!
//! - [`checkpoint`]: [`Checkpoint`] — step, config, named groups of parameters, opaque optimiser
//!   states, the normaliser and free-form extras in **one** safetensors file, written atomically
//!   (temporary file, `fsync`, rename, `fsync` of the folder). [`RunDir::latest_checkpoint`] and
//!   [`RunDir::load_latest`] skip a truncated or corrupt newest file (with a warning) and fall
//!   back to the previous one; [`RunDir::save_checkpoint`] keeps the last `keep` files and
//!   deletes older ones only once the new one is durable.
//! - [`metrics`]: [`MetricsLog`] appends one line per call (one `write` each, so a `SIGKILL`
//!   loses at most the line being written); [`MetricsLog::open_resume`] drops rows past the
//!   resumed step and a torn last line.
//! - [`plot`]: [`plot_losses`], a PNG line plot drawn by hand on the `image` crate.
//! - [`progress`]: [`Progress`], an `indicatif` bar (stage, step/total, loss EMA, it/s, ETA)
//!   that turns into plain periodic lines on stderr when stderr is not a terminal or
//!   `ZIMA_NO_PROGRESS` is set.
//!
//! One process writes a run folder at a time; nothing here locks it.
//!
//! Warnings (a skipped corrupt checkpoint, a dropped torn metrics line) go to stderr as
//! `zima: warning: ...` lines.

pub mod checkpoint;
pub mod metrics;
pub mod plot;
pub mod progress;

use std::path::{Path, PathBuf};

pub use checkpoint::{Checkpoint, CheckpointRef, CheckpointScan, CHECKPOINT_FORMAT};
pub use metrics::{read_metrics, series, MetricsLog};
pub use plot::{plot_losses, plot_losses_sized, plot_xy, render_losses, XyAxes};
pub use progress::{Progress, ProgressMode, ProgressOptions};

/// Everything that can go wrong in run management. Every variant names the file involved.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// File system error.
    #[error("io error on `{path}`: {source}")]
    Io {
        /// Path involved.
        path: PathBuf,
        /// Underlying error.
        #[source]
        source: std::io::Error,
    },
    /// The safetensors container itself is unreadable (truncated, garbled header, ...).
    #[error("checkpoint `{path}`: {source}")]
    Safetensors {
        /// The checkpoint file (or `<bytes>`).
        path: PathBuf,
        /// Underlying error.
        #[source]
        source: safetensors::SafeTensorError,
    },
    /// A checkpoint file parses as safetensors but is not a valid `zima.run_checkpoint.v1`
    /// (missing or malformed metadata, checksum mismatch, unexpected tensor, ...).
    #[error("checkpoint `{path}`: {msg}")]
    Checkpoint {
        /// The checkpoint file (or `<bytes>`).
        path: PathBuf,
        /// What is wrong.
        msg: String,
    },
    /// A checkpoint group does not match the [`zima_models::engine::ParamStore`] it should fill
    /// (boxed: the lists can be long).
    #[error("checkpoint `{}`: group `{}` does not match the parameters: {}", .0.path.display(), .0.group, .0.details)]
    GroupMismatch(Box<GroupMismatch>),
    /// A JSON document (config, metrics line, metadata entry) is malformed.
    #[error("`{path}`{}: {msg}", line.map(|l| format!(" line {l}")).unwrap_or_default())]
    Json {
        /// The file.
        path: PathBuf,
        /// 1-based line number, for line-oriented files.
        line: Option<usize>,
        /// What is wrong.
        msg: String,
    },
    /// An argument is invalid (group name with `/`, metrics row that is not an object, ...).
    #[error("`{path}`: {msg}")]
    Invalid {
        /// The file the call was about.
        path: PathBuf,
        /// What is wrong.
        msg: String,
    },
    /// PNG encoding failed.
    #[error("plot `{path}`: {source}")]
    Image {
        /// The PNG file.
        path: PathBuf,
        /// Underlying error.
        #[source]
        source: image::ImageError,
    },
    /// An engine error (tensor construction, parameter store update).
    #[error("`{path}`: {source}")]
    Engine {
        /// The file involved.
        path: PathBuf,
        /// Underlying error.
        #[source]
        source: zima_models::engine::EngineError,
    },
}

/// Details of [`RunError::GroupMismatch`].
#[derive(Debug)]
pub struct GroupMismatch {
    /// The checkpoint file (`<memory>` for one never written).
    pub path: PathBuf,
    /// The group name.
    pub group: String,
    /// Tensors the store needs that the group lacks.
    pub missing: Vec<String>,
    /// Tensors in the group that the store does not have.
    pub extra: Vec<String>,
    /// `(name, store shape, checkpoint shape)` of mis-shaped tensors.
    pub mis_shaped: Vec<(String, Vec<usize>, Vec<usize>)>,
    /// Tensors holding NaN or infinity.
    pub non_finite: Vec<String>,
    /// All of the above, in words.
    pub details: String,
}

/// Result alias of run management.
pub type Result<T> = std::result::Result<T, RunError>;

pub(crate) fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> RunError + '_ {
    move |source| RunError::Io { path: path.to_path_buf(), source }
}

pub(crate) fn warn(msg: &str) {
    eprintln!("zima: warning: {msg}");
}

/// A run folder (see the [module docs](self) for the layout).
#[derive(Clone, Debug)]
pub struct RunDir {
    root: PathBuf,
}

impl RunDir {
    /// Name of the checkpoint folder inside a run.
    pub const CHECKPOINTS: &'static str = "checkpoints";
    /// Name of the metrics file inside a run.
    pub const METRICS: &'static str = "metrics.jsonl";
    /// Name of the loss plot inside a run.
    pub const LOSS_PLOT: &'static str = "loss.png";
    /// Name of the configuration file inside a run.
    pub const CONFIG: &'static str = "config.json";

    /// Open the run folder at `path`, creating it and `checkpoints/` when absent. Existing
    /// files are left untouched (resuming is the caller's decision).
    pub fn create_or_open(path: impl AsRef<Path>) -> Result<Self> {
        let root = path.as_ref().to_path_buf();
        let ck = root.join(Self::CHECKPOINTS);
        std::fs::create_dir_all(&ck).map_err(io_err(&ck))?;
        Ok(Self { root })
    }

    /// The run folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// `<run>/checkpoints`.
    pub fn checkpoints_dir(&self) -> PathBuf {
        self.root.join(Self::CHECKPOINTS)
    }

    /// `<run>/metrics.jsonl`.
    pub fn metrics_path(&self) -> PathBuf {
        self.root.join(Self::METRICS)
    }

    /// `<run>/loss.png`.
    pub fn loss_plot_path(&self) -> PathBuf {
        self.root.join(Self::LOSS_PLOT)
    }

    /// `<run>/config.json`.
    pub fn config_path(&self) -> PathBuf {
        self.root.join(Self::CONFIG)
    }

    /// Write `config.json` (pretty JSON, atomically).
    pub fn write_config(&self, config: &serde_json::Value) -> Result<()> {
        let path = self.config_path();
        let mut text = serde_json::to_string_pretty(config).map_err(|e| RunError::Json {
            path: path.clone(),
            line: None,
            msg: e.to_string(),
        })?;
        text.push('\n');
        zima_core::io::write_atomic(&path, text.as_bytes()).map_err(io_err(&path))
    }

    /// Read `config.json`; `None` when the run has none yet.
    pub fn read_config(&self) -> Result<Option<serde_json::Value>> {
        let path = self.config_path();
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(io_err(&path)(e)),
        };
        serde_json::from_str(&text).map(Some).map_err(|e| RunError::Json {
            path,
            line: Some(e.line()),
            msg: e.to_string(),
        })
    }

    /// Open `metrics.jsonl` for writing: `None` starts it afresh (truncating), `Some(step)`
    /// resumes after `step` (see [`MetricsLog::open_resume`]).
    pub fn metrics(&self, resume_from: Option<u64>) -> Result<MetricsLog> {
        match resume_from {
            None => MetricsLog::create(self.metrics_path()),
            Some(step) => MetricsLog::open_resume(self.metrics_path(), step),
        }
    }

    /// Re-draw `loss.png` from `metrics.jsonl`: one curve per key in `keys` (rows without the
    /// key are skipped), x = `step`.
    pub fn plot_metrics(&self, keys: &[&str], title: &str) -> Result<()> {
        let rows = read_metrics(self.metrics_path())?;
        let data: Vec<(&str, Vec<(f64, f64)>)> = keys.iter().map(|k| (*k, series(&rows, k))).collect();
        let refs: Vec<(&str, &[(f64, f64)])> = data.iter().map(|(k, v)| (*k, v.as_slice())).collect();
        plot_losses(self.loss_plot_path(), &refs, title)
    }
}
