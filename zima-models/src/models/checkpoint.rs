//! Checkpoints: the model configuration and the weights in one safetensors file.
//!
//! * Metadata `format` names the model kind and version (`zima.slow_dit.v1`,
//!   `zima.fast_dit.v1`), `config` holds the [`Config`] as JSON; a file of another kind or
//!   without them is refused with an error naming the file.
//! * Loading is strict: a missing, unused or mis-shaped tensor is an error naming it (and the
//!   file); nothing is changed on error. Writes are atomic (temporary file + rename).
//! * [`SlowDit::load_wan`] loads a Wan2.2-layout checkpoint (one or several shards) by name and
//!   shape into the Wan part of a Slow DiT, leaving our state/action modules as initialised.

use std::collections::HashMap;
use std::path::Path;

use crate::config::Config;
use crate::engine::error::{invalid, EngineError};
use crate::engine::io::{load_safetensors, TensorFile};
use crate::engine::{dtype::DType, ParamStore, Result};

use super::{FastDit, SlowDit};

/// Format tag of Slow DiT checkpoints.
pub const SLOW_FORMAT: &str = "zima.slow_dit.v1";
/// Format tag of Fast DiT checkpoints.
pub const FAST_FORMAT: &str = "zima.fast_dit.v1";

/// Parameter-name prefixes of ours that a Wan checkpoint does not have.
pub const NON_WAN_PREFIXES: [&str; 3] = ["state_embedding.", "action_embedding.", "action_head."];

/// Write `store` with `format` and the configuration `cfg` (JSON) in the metadata, atomically,
/// as f32. Every model checkpoint of this crate (Slow, Fast, flow head, VAE, text encoder) is
/// written this way.
pub fn save_with_config<T: serde::Serialize>(path: &Path, format: &str, cfg: &T, store: &ParamStore) -> Result<()> {
    let config = serde_json::to_string(cfg).map_err(|e| invalid("checkpoint::save", format!("config: {e}")))?;
    let meta = HashMap::from([("format".to_string(), format.to_string()), ("config".to_string(), config)]);
    store.save(path, DType::F32, Some(meta))
}

/// The configuration in a parsed checkpoint's metadata, after checking its `format`; errors
/// name the file and the metadata key.
pub fn config_from<T: serde::de::DeserializeOwned>(file: &TensorFile, format: &str) -> Result<T> {
    let meta_err =
        |key: &str, msg: String| EngineError::Metadata { file: file.source.clone(), key: key.to_string(), msg };
    match file.metadata.get("format") {
        Some(f) if f == format => {}
        Some(f) => return Err(meta_err("format", format!("'{f}', expected '{format}'"))),
        None => return Err(meta_err("format", format!("missing (expected '{format}')"))),
    }
    let text = file.metadata.get("config").ok_or_else(|| meta_err("config", "missing".into()))?;
    serde_json::from_str(text).map_err(|e| meta_err("config", format!("invalid: {e}")))
}

/// [`save_with_config`] for the model family's [`Config`].
pub fn save(path: &Path, format: &str, cfg: &Config, store: &ParamStore) -> Result<()> {
    save_with_config(path, format, cfg, store)
}

/// Read a checkpoint of `format`: its configuration (validated) and tensors.
pub fn read(path: &Path, format: &str) -> Result<(Config, TensorFile)> {
    let file = load_safetensors(path)?;
    let cfg: Config = config_from(&file, format)?;
    cfg.validate().map_err(|e| invalid("checkpoint", format!("{}: config: {e}", path.display())))?;
    Ok((cfg, file))
}

impl SlowDit {
    /// Save configuration and weights to `path` (atomic).
    pub fn save(&self, path: &Path) -> Result<()> {
        save(path, SLOW_FORMAT, self.config(), self.store())
    }

    /// Load a Slow DiT checkpoint (strict).
    pub fn load(path: &Path) -> Result<Self> {
        let (cfg, file) = read(path, SLOW_FORMAT)?;
        let mut dit = Self::new(&cfg, 0)?;
        dit.store_mut().load_from(&file, false)?;
        Ok(dit)
    }

    /// Load Wan2.2-layout weights (one or several safetensors shards) by name and shape into
    /// every parameter except ours ([`NON_WAN_PREFIXES`]). A Wan tensor that is missing, of
    /// another shape, or a tensor this model has no parameter for is an error naming it.
    pub fn load_wan(&mut self, shards: &[&Path]) -> Result<()> {
        let mut merged = TensorFile {
            source: shards.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", "),
            ..TensorFile::default()
        };
        for p in shards {
            let f = load_safetensors(p)?;
            for (name, t) in f.tensors {
                if merged.tensors.insert(name.clone(), t).is_some() {
                    return Err(invalid(
                        "load_wan",
                        format!("tensor '{name}' appears in more than one shard ({})", p.display()),
                    ));
                }
            }
        }
        // stage: every Wan-named parameter must be present with its shape
        let store = self.store();
        let mut staged = Vec::new();
        for id in store.ids() {
            let name = store.name(id)?;
            if NON_WAN_PREFIXES.iter().any(|p| name.starts_with(p)) {
                continue;
            }
            let shape = store.value(id)?.shape().to_vec();
            let t = merged.get_shaped(name, &shape)?;
            t.check_finite(name, &format!("loaded from {}", merged.source))?;
            staged.push((id, t.clone()));
        }
        if let Some(extra) = merged.tensors.keys().find(|k| store.id(k).is_err()) {
            return Err(EngineError::UnexpectedTensor { file: merged.source.clone(), name: extra.clone() });
        }
        let store = self.store_mut();
        for (id, t) in staged {
            store.set_value(id, t)?;
        }
        Ok(())
    }
}

impl FastDit {
    /// Save configuration and weights to `path` (atomic).
    pub fn save(&self, path: &Path) -> Result<()> {
        save(path, FAST_FORMAT, self.config(), self.store())
    }

    /// Load a Fast DiT checkpoint (strict).
    pub fn load(path: &Path) -> Result<Self> {
        let (cfg, file) = read(path, FAST_FORMAT)?;
        let mut dit = Self::new(&cfg, 0)?;
        dit.store_mut().load_from(&file, false)?;
        Ok(dit)
    }
}
