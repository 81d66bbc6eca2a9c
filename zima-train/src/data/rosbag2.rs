//! rosbag2 folders: what `ros2 bag record -s mcap` writes, read as the MCAP files they hold.
//!
//! A rosbag2 recording is a folder with a `metadata.yaml` and one or more storage files. With
//! the MCAP storage plugin each file is an ordinary `ros2`-profile MCAP file that the rest of
//! [`crate::data`] reads; this module finds them. Wherever zima takes recordings (`[train]
//! data` entries, `zima stats`, `zima dataset inspect`) a bag folder stands for its files, in
//! the order `metadata.yaml` lists them.
//!
//! * **Files.** `rosbag2_bagfile_information.relative_file_paths` (else `files[].path`), each
//!   relative to the folder; a listed file that is missing is an error naming it.
//! * **Episodes.** Each file is read on its own: a file without `/episode` markers is one
//!   episode (see [`crate::data`]), so a recording split into several files by
//!   `--max-bag-size`/`--max-bag-duration` is several episodes, cut where the files are; with
//!   markers, an episode is whole only inside one file.
//! * **Refused, by name:** a storage other than `mcap` (`sqlite3`: `ros2 bag convert` writes
//!   an MCAP copy) and rosbag2's own compression (`compression_mode` `file` or `message`:
//!   `ros2 bag decompress`, or record with the MCAP plugin's chunk compression instead, which
//!   zima reads).
//!
//! # Decisions
//! * `metadata.yaml` is read with `yaml-rust2` (a maintained pure-Rust YAML 1.2 parser); only
//!   the keys above are read, so the other keys of any rosbag2 version pass through.

use std::path::{Path, PathBuf};

use yaml_rust2::{Yaml, YamlLoader};

use super::DataError;

/// The metadata file of a rosbag2 folder.
pub const METADATA: &str = "metadata.yaml";

/// What a rosbag2 folder's `metadata.yaml` says about its storage.
#[derive(Debug, Clone, PartialEq)]
pub struct BagInfo {
    /// The folder.
    pub dir: PathBuf,
    /// The bag format version (`version`).
    pub version: Option<i64>,
    /// The storage plugin (`storage_identifier`).
    pub storage: String,
    /// The storage files, in the listed order.
    pub files: Vec<PathBuf>,
    /// Messages in all files (`message_count`).
    pub message_count: Option<i64>,
    /// The ROS distribution that wrote it (`ros_distro`).
    pub ros_distro: Option<String>,
}

/// Whether `path` is a rosbag2 folder (a directory with a `metadata.yaml`).
pub fn is_bag(path: &Path) -> bool {
    path.is_dir() && path.join(METADATA).is_file()
}

/// Reads the `metadata.yaml` of the rosbag2 folder `dir`; refuses what zima cannot read (see
/// the module docs), naming it.
pub fn open(dir: &Path) -> Result<BagInfo, DataError> {
    let meta = dir.join(METADATA);
    let text = std::fs::read_to_string(&meta).map_err(|e| DataError::io(&meta, e))?;
    let invalid = |message: String| DataError::Invalid { path: meta.clone(), message };
    let docs = YamlLoader::load_from_str(&text).map_err(|e| invalid(format!("not readable YAML: {e}")))?;
    let info = docs
        .first()
        .map(|d| &d["rosbag2_bagfile_information"])
        .filter(|i| !i.is_badvalue())
        .ok_or_else(|| invalid("no `rosbag2_bagfile_information` mapping: not a rosbag2 metadata file".into()))?;
    let storage =
        info["storage_identifier"].as_str().ok_or_else(|| invalid("no `storage_identifier`".into()))?.to_string();
    if storage != "mcap" {
        return Err(invalid(format!(
            "storage '{storage}': zima reads rosbag2 folders in the `mcap` storage (`ros2 bag convert` writes an MCAP copy)"
        )));
    }
    let mode = info["compression_mode"].as_str().unwrap_or("").to_ascii_lowercase();
    if !(mode.is_empty() || mode == "none") {
        return Err(invalid(format!(
            "compression_mode '{mode}' ({}): rosbag2's own compression is not read (`ros2 bag decompress`, or record with the MCAP plugin's chunk compression)",
            info["compression_format"].as_str().unwrap_or("?")
        )));
    }
    let listed: Vec<&str> = match info["relative_file_paths"].as_vec() {
        Some(v) => v.iter().filter_map(Yaml::as_str).collect(),
        None => {
            info["files"].as_vec().map(|v| v.iter().filter_map(|f| f["path"].as_str()).collect()).unwrap_or_default()
        }
    };
    if listed.is_empty() {
        return Err(invalid("lists no storage file (`relative_file_paths`)".into()));
    }
    let mut files = Vec::with_capacity(listed.len());
    for name in listed {
        // rosbag2 writes names relative to the folder; older versions prefix the folder's name
        let direct = dir.join(name);
        let file = match (direct.is_file(), Path::new(name).file_name()) {
            (true, _) => direct,
            (false, Some(base)) if dir.join(base).is_file() => dir.join(base),
            _ => return Err(invalid(format!("lists '{name}', which is not in {}", dir.display()))),
        };
        files.push(file);
    }
    Ok(BagInfo {
        dir: dir.to_path_buf(),
        version: info["version"].as_i64(),
        storage,
        files,
        message_count: info["message_count"].as_i64(),
        ros_distro: info["ros_distro"].as_str().map(str::to_string),
    })
}

/// `paths` with every rosbag2 folder replaced by its storage files (in order); other paths
/// unchanged.
pub fn expand(paths: &[PathBuf]) -> Result<Vec<PathBuf>, DataError> {
    let mut out = Vec::with_capacity(paths.len());
    for p in paths {
        if is_bag(p) {
            out.extend(open(p)?.files);
        } else {
            out.push(p.clone());
        }
    }
    Ok(out)
}
