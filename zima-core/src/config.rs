//! Pipeline configuration (TOML): which component fills each role, with its parameters.
//!
//! ```toml
//! [pipeline]
//! name = "droid-tiny"
//!
//! [embodiment]
//! component = "franka_droid"      # a name some plugin registered
//!
//! [scheduler]
//! component = "unipc"
//! steps = 2                       # everything but `component` is the component's parameters
//! ```
//!
//! Role sections: `embodiment`, `tokenizer`, `text_encoder`, `world_model`, `action_head`,
//! `scheduler`, `distiller` (each optional here; the command that runs the pipeline says which it
//! needs). Any other top-level table (e.g. `[runtime]`, `[ros2]`, `[server]`) is kept for the
//! crate that reads it ([`PipelineConfig::section`]). Every error names the file, the key
//! (`section.key`) and what was expected.

use serde::de::DeserializeOwned;
use std::fmt;
use std::path::{Path, PathBuf};

/// The role sections a pipeline can fill, in build order.
pub const ROLE_SECTIONS: [&str; 7] =
    ["embodiment", "tokenizer", "text_encoder", "world_model", "action_head", "scheduler", "distiller"];

/// Errors of reading a configuration. Every variant names the file (or `<string>`).
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{file}: cannot read: {source}")]
    Io {
        /// The file.
        file: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// TOML syntax error.
    #[error("{file}:{line}:{column}: TOML syntax error: {message}")]
    Syntax {
        /// The file.
        file: String,
        /// 1-based line.
        line: usize,
        /// 1-based column.
        column: usize,
        /// Parser message.
        message: String,
    },
    /// A required key is absent.
    #[error("{file}: missing key `{key}` (expected {expected})")]
    MissingKey {
        /// The file.
        file: String,
        /// `section.key`.
        key: String,
        /// What should be there.
        expected: String,
    },
    /// A key has a value of the wrong type or shape.
    #[error("{file}: key `{key}` has the wrong type: expected {expected}, found {found}")]
    WrongType {
        /// The file.
        file: String,
        /// `section.key`.
        key: String,
        /// What was expected.
        expected: String,
        /// What was found.
        found: String,
    },
    /// A component name no plugin registered.
    #[error(
        "{file}: `{key}` = \"{name}\" is not a registered {kind}; registered: [{}]",
        registered.join(", ")
    )]
    UnknownComponent {
        /// The file.
        file: String,
        /// `section.component`.
        key: String,
        /// Role (`embodiment`, `scheduler`, …).
        kind: String,
        /// The unknown name.
        name: String,
        /// Names registered for that role.
        registered: Vec<String>,
    },
    /// A key the component does not read (likely a typo).
    #[error("{file}: unknown key `{key}`; allowed here: [{}]", allowed.join(", "))]
    UnknownKey {
        /// The file.
        file: String,
        /// `section.key`.
        key: String,
        /// Keys that are allowed.
        allowed: Vec<String>,
    },
    /// A value of the right type that is not acceptable.
    #[error("{file}: key `{key}`: {message}")]
    Invalid {
        /// The file.
        file: String,
        /// `section.key`.
        key: String,
        /// Why.
        message: String,
    },
}

fn type_name(v: &toml::Value) -> String {
    match v {
        toml::Value::String(s) => format!("string \"{s}\""),
        toml::Value::Integer(i) => format!("integer {i}"),
        toml::Value::Float(f) => format!("float {f}"),
        toml::Value::Boolean(b) => format!("boolean {b}"),
        toml::Value::Datetime(d) => format!("datetime {d}"),
        toml::Value::Array(_) => "array".into(),
        toml::Value::Table(_) => "table".into(),
    }
}

/// The parameters of one section, with enough context to name the place in errors.
#[derive(Debug, Clone, PartialEq)]
pub struct ComponentParams {
    file: String,
    section: String,
    table: toml::Table,
    dir: PathBuf,
}

impl ComponentParams {
    /// Parameters from a table (for tests and programmatic pipelines).
    pub fn new(file: &str, section: &str, table: toml::Table) -> ComponentParams {
        ComponentParams { file: file.into(), section: section.into(), table, dir: PathBuf::from(".") }
    }

    /// The same parameters with relative paths resolving against `dir` (the folder of the
    /// file they were read from).
    pub fn with_dir(mut self, dir: &Path) -> ComponentParams {
        self.dir = dir.to_path_buf();
        self
    }

    /// The section name.
    pub fn section(&self) -> &str {
        &self.section
    }

    /// The file the parameters came from.
    pub fn file(&self) -> &str {
        &self.file
    }

    /// Folder of the config file: relative paths in parameters resolve against it.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Resolves a path parameter relative to the config file's folder.
    pub fn resolve_path(&self, p: &str) -> PathBuf {
        let p = Path::new(p);
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            self.dir.join(p)
        }
    }

    /// The raw table (including `component`).
    pub fn table(&self) -> &toml::Table {
        &self.table
    }

    /// The table under `key` as the parameters of a nested component (a component built from
    /// another's section): same file and folder, so its relative paths resolve as this
    /// section's do, and its errors name `section.key.…`.
    pub fn sub(&self, key: &str) -> Result<ComponentParams, ConfigError> {
        let table: toml::Table = self.get(key)?;
        Ok(ComponentParams { file: self.file.clone(), section: self.key_path(key), table, dir: self.dir.clone() })
    }

    /// `section.key`, for messages.
    pub fn key_path(&self, key: &str) -> String {
        if self.section.is_empty() {
            key.to_string()
        } else {
            format!("{}.{key}", self.section)
        }
    }

    /// The `component` name of this section.
    pub fn component(&self) -> Result<&str, ConfigError> {
        match self.table.get("component") {
            Some(toml::Value::String(s)) => Ok(s),
            Some(other) => Err(self.wrong_type("component", "a component name (string)", other)),
            None => Err(ConfigError::MissingKey {
                file: self.file.clone(),
                key: self.key_path("component"),
                expected: "the name of a registered component (string)".into(),
            }),
        }
    }

    fn wrong_type(&self, key: &str, expected: &str, found: &toml::Value) -> ConfigError {
        ConfigError::WrongType {
            file: self.file.clone(),
            key: self.key_path(key),
            expected: expected.into(),
            found: type_name(found),
        }
    }

    fn convert<T: DeserializeOwned>(&self, key: &str, v: &toml::Value) -> Result<T, ConfigError> {
        v.clone().try_into::<T>().map_err(|e| ConfigError::WrongType {
            file: self.file.clone(),
            key: self.key_path(key),
            expected: format!("{} ({})", std::any::type_name::<T>(), e.message()),
            found: type_name(v),
        })
    }

    /// A required key.
    pub fn get<T: DeserializeOwned>(&self, key: &str) -> Result<T, ConfigError> {
        match self.table.get(key) {
            Some(v) => self.convert(key, v),
            None => Err(ConfigError::MissingKey {
                file: self.file.clone(),
                key: self.key_path(key),
                expected: std::any::type_name::<T>().into(),
            }),
        }
    }

    /// An optional key.
    pub fn opt<T: DeserializeOwned>(&self, key: &str) -> Result<Option<T>, ConfigError> {
        self.table.get(key).map(|v| self.convert(key, v)).transpose()
    }

    /// An optional key with a default.
    pub fn get_or<T: DeserializeOwned>(&self, key: &str, default: T) -> Result<T, ConfigError> {
        Ok(self.opt(key)?.unwrap_or(default))
    }

    /// Errors on any key outside `allowed` (and `component`).
    pub fn check_keys(&self, allowed: &[&str]) -> Result<(), ConfigError> {
        for k in self.table.keys() {
            if k != "component" && !allowed.contains(&k.as_str()) {
                return Err(ConfigError::UnknownKey {
                    file: self.file.clone(),
                    key: self.key_path(k),
                    allowed: allowed.iter().map(|s| s.to_string()).collect(),
                });
            }
        }
        Ok(())
    }

    /// Deserialises the whole section (minus `component`) into `T`; a wrong field is reported
    /// with its key path. Use `#[serde(deny_unknown_fields)]` on `T` to reject typos.
    pub fn parse<T: DeserializeOwned>(&self) -> Result<T, ConfigError> {
        let mut t = self.table.clone();
        t.remove("component");
        let value = toml::Value::Table(t);
        let mut track = serde_path_to_error::Track::new();
        let de = serde_path_to_error::Deserializer::new(value, &mut track);
        match T::deserialize(de) {
            Ok(v) => Ok(v),
            Err(e) => {
                let path = track.path().to_string();
                let key = if path == "." || path.is_empty() { self.section.clone() } else { self.key_path(&path) };
                let msg = e.message().to_string();
                if let Some(field) = msg.strip_prefix("missing field `") {
                    let field = field.trim_end_matches('`');
                    // a field of a nested table: its path inside the section
                    let field =
                        if path == "." || path.is_empty() { field.to_string() } else { format!("{path}.{field}") };
                    Err(ConfigError::MissingKey {
                        file: self.file.clone(),
                        key: self.key_path(&field),
                        expected: std::any::type_name::<T>().into(),
                    })
                } else if msg.starts_with("unknown field") {
                    Err(ConfigError::Invalid { file: self.file.clone(), key, message: msg })
                } else {
                    Err(ConfigError::WrongType {
                        file: self.file.clone(),
                        key,
                        expected: msg,
                        found: "a value of another type".into(),
                    })
                }
            }
        }
    }

    /// An [`ConfigError::Invalid`] for `key` of this section.
    pub fn invalid(&self, key: &str, message: impl fmt::Display) -> ConfigError {
        ConfigError::Invalid { file: self.file.clone(), key: self.key_path(key), message: message.to_string() }
    }
}

/// A parsed pipeline configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct PipelineConfig {
    /// The file (or `<string>`).
    pub file: String,
    /// Pipeline name (`[pipeline] name`), default the file stem.
    pub name: String,
    root: toml::Table,
    dir: PathBuf,
}

impl PipelineConfig {
    /// Reads and parses a TOML file.
    pub fn from_file(path: &Path) -> Result<PipelineConfig, ConfigError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io { file: file.clone(), source })?;
        let mut cfg = PipelineConfig::from_str_named(&text, &file)?;
        cfg.dir = path.parent().map(Path::to_path_buf).unwrap_or_else(|| PathBuf::from("."));
        if cfg.name.is_empty() {
            cfg.name = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        }
        Ok(cfg)
    }

    /// Parses TOML text; `file` names it in errors.
    pub fn from_str_named(text: &str, file: &str) -> Result<PipelineConfig, ConfigError> {
        let root: toml::Table = toml::from_str(text).map_err(|e| {
            let (line, column) = e.span().map(|s| line_col(text, s.start)).unwrap_or((1, 1));
            ConfigError::Syntax { file: file.into(), line, column, message: e.message().to_string() }
        })?;
        for (k, v) in &root {
            if !v.is_table() {
                return Err(ConfigError::WrongType {
                    file: file.into(),
                    key: k.clone(),
                    expected: "a table (a [section])".into(),
                    found: type_name(v),
                });
            }
        }
        let mut cfg = PipelineConfig { file: file.into(), name: String::new(), root, dir: PathBuf::from(".") };
        if let Some(p) = cfg.section("pipeline") {
            p.check_keys(&["name", "description"])?;
            cfg.name = p.get_or("name", String::new())?;
        }
        Ok(cfg)
    }

    /// Folder of the config file.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The parameters of a top-level section, if present.
    pub fn section(&self, name: &str) -> Option<ComponentParams> {
        match self.root.get(name) {
            Some(toml::Value::Table(t)) => Some(ComponentParams {
                file: self.file.clone(),
                section: name.into(),
                table: t.clone(),
                dir: self.dir.clone(),
            }),
            _ => None,
        }
    }

    /// A section the caller requires; missing → [`ConfigError::MissingKey`].
    pub fn require(&self, name: &str, expected: &str) -> Result<ComponentParams, ConfigError> {
        self.section(name).ok_or_else(|| ConfigError::MissingKey {
            file: self.file.clone(),
            key: name.into(),
            expected: expected.into(),
        })
    }

    /// Names of all top-level sections.
    pub fn sections(&self) -> Vec<String> {
        self.root.keys().cloned().collect()
    }

    /// Errors on top-level sections that are neither roles nor listed in `extra`.
    pub fn check_sections(&self, extra: &[&str]) -> Result<(), ConfigError> {
        for k in self.root.keys() {
            if k != "pipeline" && !ROLE_SECTIONS.contains(&k.as_str()) && !extra.contains(&k.as_str()) {
                let mut allowed: Vec<String> = ["pipeline"]
                    .iter()
                    .chain(ROLE_SECTIONS.iter())
                    .chain(extra.iter())
                    .map(|s| s.to_string())
                    .collect();
                allowed.dedup();
                return Err(ConfigError::UnknownKey { file: self.file.clone(), key: k.clone(), allowed });
            }
        }
        Ok(())
    }
}

fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let before = &text[..offset.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let column = before.rsplit('\n').next().map(|l| l.chars().count()).unwrap_or(0) + 1;
    (line, column)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn typed_getters_name_the_key() {
        let cfg = PipelineConfig::from_str_named(
            "[scheduler]\ncomponent = \"euler\"\nsteps = \"two\"\nshift = 3.0\n",
            "p.toml",
        )
        .expect("parse");
        let s = cfg.section("scheduler").expect("section");
        assert_eq!(s.component().expect("name"), "euler");
        assert_eq!(s.get::<f64>("shift").expect("shift"), 3.0);
        let err = s.get::<usize>("steps").expect_err("wrong type");
        let msg = err.to_string();
        assert!(msg.starts_with("p.toml: key `scheduler.steps` has the wrong type"), "{msg}");
        assert!(msg.contains("string \"two\""), "{msg}");
        let err = s.get::<usize>("order").expect_err("missing");
        assert!(matches!(err, ConfigError::MissingKey { ref key, .. } if key == "scheduler.order"));
        assert_eq!(s.get_or("order", 2usize).expect("default"), 2);
        assert!(
            matches!(s.check_keys(&["steps"]), Err(ConfigError::UnknownKey { ref key, .. }) if key == "scheduler.shift")
        );
    }

    #[test]
    fn syntax_errors_have_line_and_column() {
        let err = PipelineConfig::from_str_named("[a]\nx = 1\ny = = 2\n", "bad.toml").expect_err("syntax");
        match err {
            ConfigError::Syntax { line, file, .. } => {
                assert_eq!(line, 3);
                assert_eq!(file, "bad.toml");
            }
            other => panic!("unexpected {other}"),
        }
        let err = PipelineConfig::from_str_named("x = 1\n", "f.toml").expect_err("not a table");
        assert!(err.to_string().contains("key `x`"), "{err}");
    }

    #[test]
    fn parse_whole_section_reports_field() {
        #[derive(serde::Deserialize, Debug)]
        #[serde(deny_unknown_fields)]
        #[allow(dead_code)]
        struct P {
            steps: usize,
            inner: Inner,
        }
        #[derive(serde::Deserialize, Debug)]
        #[allow(dead_code)]
        struct Inner {
            width: usize,
        }
        let cfg = PipelineConfig::from_str_named("[m]\ncomponent=\"x\"\nsteps = 3\ninner = { width = -1 }\n", "m.toml")
            .expect("parse");
        let err = cfg.section("m").expect("m").parse::<P>().expect_err("bad width");
        assert!(err.to_string().contains("`m.inner.width`"), "{err}");
        let cfg = PipelineConfig::from_str_named("[m]\ninner = { width = 1 }\n", "m.toml").expect("parse");
        let err = cfg.section("m").expect("m").parse::<P>().expect_err("missing");
        assert!(matches!(err, ConfigError::MissingKey { ref key, .. } if key == "m.steps"), "{err}");
        // a missing field of a nested table is named by its full path
        let cfg = PipelineConfig::from_str_named("[m]\nsteps = 3\ninner = {}\n", "m.toml").expect("parse");
        let err = cfg.section("m").expect("m").parse::<P>().expect_err("missing");
        assert!(matches!(err, ConfigError::MissingKey { ref key, .. } if key == "m.inner.width"), "{err}");
    }
}
