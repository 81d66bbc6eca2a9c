//! `metrics.jsonl`: one JSON object per line, each with an integer `"step"`.
//!
//! [`MetricsLog::log`] writes `{"step":N,...fields}` followed by `\n` with a single unbuffered
//! `write` to a file opened for appending, so every call is in the OS's hands when it returns: a
//! `SIGKILL` loses at most the line being written (which then appears torn: no trailing newline,
//! invalid JSON). Lines are not `fsync`ed one by one ([`MetricsLog::sync`] does that, e.g. next
//! to a checkpoint); a power loss may lose more.
//!
//! Readers ([`read_metrics`], [`MetricsLog::open_resume`]) ignore empty lines and drop a torn
//! **last** line; a malformed line anywhere else is an error naming the file and line.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

use serde_json::Value;

use super::{io_err, warn, Result, RunError};

/// Appends rows to a `metrics.jsonl` file.
#[derive(Debug)]
pub struct MetricsLog {
    path: PathBuf,
    file: File,
}

/// Parsed rows, and whether a torn last line was dropped.
struct Parsed {
    rows: Vec<(Value, String)>,
    torn: bool,
}

fn parse_lines(text: &str, path: &Path) -> Result<Parsed> {
    let mut rows = vec![];
    let mut torn = false;
    let segments: Vec<&str> = text.split('\n').collect();
    let last = segments.len().saturating_sub(1);
    for (i, seg) in segments.iter().enumerate() {
        let line = seg.trim_end_matches('\r');
        if line.trim().is_empty() {
            continue;
        }
        // The segment after the last '\n' is the unterminated tail (empty for a clean file).
        let unterminated = i == last;
        match serde_json::from_str::<Value>(line) {
            Ok(v @ Value::Object(_)) => rows.push((v, line.to_string())),
            Ok(_) if !unterminated => {
                return Err(RunError::Json {
                    path: path.to_path_buf(),
                    line: Some(i + 1),
                    msg: "row is not a JSON object".into(),
                })
            }
            Err(e) if !unterminated => {
                return Err(RunError::Json { path: path.to_path_buf(), line: Some(i + 1), msg: e.to_string() })
            }
            _ => torn = true,
        }
    }
    Ok(Parsed { rows, torn })
}

fn read_text(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).map_err(io_err(path))?;
    // A kill in the middle of a multi-byte character tears only the last line: decode lossily
    // and let the JSON parse reject that line.
    Ok(String::from_utf8_lossy(&bytes).into_owned())
}

/// The `step` of a row, when it is an unsigned integer.
fn row_step(row: &Value) -> Option<u64> {
    row.get("step").and_then(Value::as_u64)
}

/// Every row of a `metrics.jsonl` file, in file order. A torn last line (a writer killed
/// mid-line, or one still writing) is skipped silently; any other malformed line is an error.
pub fn read_metrics(path: impl AsRef<Path>) -> Result<Vec<Value>> {
    let path = path.as_ref();
    let parsed = parse_lines(&read_text(path)?, path)?;
    Ok(parsed.rows.into_iter().map(|(v, _)| v).collect())
}

/// `(step, value)` points of the numeric top-level field `key`, in row order; rows without an
/// integer `step` or a finite numeric `key` are skipped. Feeds [`super::plot_losses`].
pub fn series(rows: &[Value], key: &str) -> Vec<(f64, f64)> {
    rows.iter()
        .filter_map(|r| {
            let step = row_step(r)? as f64;
            let v = r.get(key)?.as_f64()?;
            v.is_finite().then_some((step, v))
        })
        .collect()
}

fn open_append(path: &Path) -> Result<File> {
    std::fs::OpenOptions::new().create(true).append(true).open(path).map_err(io_err(path))
}

fn ensure_parent(path: &Path) -> Result<()> {
    match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => std::fs::create_dir_all(d).map_err(io_err(d)),
        _ => Ok(()),
    }
}

impl MetricsLog {
    /// Start `path` afresh (an existing file is truncated).
    pub fn create(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        ensure_parent(&path)?;
        let file = File::create(&path).map_err(io_err(&path))?;
        Ok(Self { path, file })
    }

    /// Continue `path` after resuming at `step`: rows with `step > step` (written after the
    /// checkpoint being resumed) and a torn last line are removed — the kept rows are rewritten
    /// atomically if anything was dropped — then new rows are appended. Rows without an integer
    /// `step` are kept. A missing file is created.
    pub fn open_resume(path: impl AsRef<Path>, step: u64) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        ensure_parent(&path)?;
        let text = match std::fs::metadata(&path) {
            Ok(_) => read_text(&path)?,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
            Err(e) => return Err(io_err(&path)(e)),
        };
        let parsed = parse_lines(&text, &path)?;
        if parsed.torn {
            warn(&format!("`{}`: dropping a torn last line (the previous run was killed mid-write)", path.display()));
        }
        let kept: Vec<&str> = parsed
            .rows
            .iter()
            .filter(|(v, _)| row_step(v).is_none_or(|s| s <= step))
            .map(|(_, line)| line.as_str())
            .collect();
        let mut clean = String::with_capacity(text.len());
        for line in &kept {
            clean.push_str(line);
            clean.push('\n');
        }
        if clean != text {
            zima_core::io::write_atomic(&path, clean.as_bytes()).map_err(io_err(&path))?;
        }
        let file = open_append(&path)?;
        Ok(Self { path, file })
    }

    /// The file written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Append `{"step": step, ...fields}`. `fields` must be a JSON object (or `null` for a row
    /// with the step only) without a `"step"` key. Non-finite floats cannot be represented in
    /// JSON; `serde_json::json!` turns them into `null`.
    pub fn log(&mut self, step: u64, fields: &Value) -> Result<()> {
        let body = match fields {
            Value::Null => String::new(),
            Value::Object(m) => {
                if m.contains_key("step") {
                    return Err(RunError::Invalid {
                        path: self.path.clone(),
                        msg: "metrics fields must not contain `step` (it is the first argument)".into(),
                    });
                }
                let s = serde_json::to_string(fields).map_err(|e| RunError::Json {
                    path: self.path.clone(),
                    line: None,
                    msg: e.to_string(),
                })?;
                // `{...}` → `...`
                s.get(1..s.len().saturating_sub(1)).unwrap_or("").to_string()
            }
            other => {
                return Err(RunError::Invalid {
                    path: self.path.clone(),
                    msg: format!("metrics fields must be a JSON object, got `{other}`"),
                })
            }
        };
        let line =
            if body.is_empty() { format!("{{\"step\":{step}}}\n") } else { format!("{{\"step\":{step},{body}}}\n") };
        self.file.write_all(line.as_bytes()).map_err(io_err(&self.path))
    }

    /// `fsync` the file (rows logged so far survive a power loss).
    pub fn sync(&self) -> Result<()> {
        self.file.sync_data().map_err(io_err(&self.path))
    }
}
