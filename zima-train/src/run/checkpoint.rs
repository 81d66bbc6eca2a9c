//! Training checkpoints: one self-contained safetensors file per step.
//!
//! # File format `zima.run_checkpoint.v1`
//!
//! A plain safetensors file (readable by any safetensors reader, e.g. Python's
//! `safetensors.safe_open`):
//!
//! | tensor name            | dtype | content                                                  |
//! |------------------------|-------|----------------------------------------------------------|
//! | `store/<group>/<name>` | F32   | parameter `<name>` of group `<group>`, bit-exact          |
//! | `optim/<name>`         | U8    | opaque optimiser state `<name>` (e.g. `AdamW::state_to_bytes`), shape `[len]` |
//!
//! Optimiser blobs are **U8 tensors**, not base64 metadata: the safetensors header is capped at
//! 100 MB and an AdamW state is twice the parameter size. (The engine's
//! `zima_models::engine::io::load_safetensors_bytes` widens floats only, so this module reads and
//! writes the container with the `safetensors` crate directly.)
//!
//! `__metadata__` (all values are strings):
//!
//! | key          | value                                                                 |
//! |--------------|-----------------------------------------------------------------------|
//! | `format`     | `zima.run_checkpoint.v1`                                              |
//! | `step`       | the step, decimal                                                     |
//! | `config`     | JSON                                                                  |
//! | `extra`      | JSON                                                                  |
//! | `normalizer` | the normaliser's JSON, verbatim; absent when there is none            |
//! | `layout`     | JSON `{"stores":[{"group":g,"tensors":[{"name":n,"crc32":c},..]},..], "optimizers":[{"name":n,"len":l,"crc32":c},..]}` |
//!
//! `layout` keeps the order of groups, tensors and optimisers (safetensors sorts its entries) and
//! a CRC-32 of every tensor's little-endian bytes, checked on load, so a bit flip inside the data
//! is caught as well as a truncation. Group and optimiser names are non-empty and contain no `/`;
//! tensor names are non-empty (they may contain `/`).
//!
//! # Files and crash safety
//!
//! [`RunDir::save_checkpoint`] writes `<run>/checkpoints/step_<N>.safetensors` (N zero-padded to
//! 8 digits, so `ls` sorts them; any digit count is accepted when reading) through
//! [`zima_core::io::write_atomic`]: temporary file `.step_<N>.safetensors.tmp-<pid>-<k>` in the
//! same folder, `fsync`, rename, `fsync` of the folder. A crash leaves either the old set of
//! files or the new one, plus at worst a temporary file, which is never mistaken for a
//! checkpoint and is removed by the next successful save. Only after the new file is durable
//! are old checkpoints pruned: the new one and the `keep - 1` newest older ones stay
//! (`keep == 0` keeps all); files with a *higher* step than the new one are left alone
//! ([`RunDir::discard_checkpoints_after`] removes them when resuming from an older step).
//!
//! Memory: writing holds the tensor bytes twice (staging + the serialised file); reading holds
//! the file plus the decoded tensors.
//!
//! [`RunDir::latest_checkpoint`] returns the newest file whose header is valid and whose length
//! matches the header (cheap: reads the header only); [`RunDir::load_latest`] fully loads the
//! newest checkpoint that passes every check (CRC included). Both skip a bad file with a
//! `zima: warning:` line on stderr and fall back to the previous one.

use std::collections::{BTreeSet, HashMap};
use std::io::Read;
use std::path::{Path, PathBuf};

use safetensors::tensor::{Metadata, TensorView};
use safetensors::{Dtype, SafeTensors};
use serde::{Deserialize, Serialize};
use zima_models::engine::{ParamStore, Tensor};

use super::{io_err, warn, GroupMismatch, Result, RunDir, RunError};

/// Value of the `format` metadata key.
pub const CHECKPOINT_FORMAT: &str = "zima.run_checkpoint.v1";

const STORE_PREFIX: &str = "store/";
const OPTIM_PREFIX: &str = "optim/";
const N_LEN: usize = 8;
const MAX_HEADER: u64 = 100_000_000;

/// Everything needed to resume a run at `step` (see the [module docs](self) for the file).
#[derive(Clone, Debug, Default)]
pub struct Checkpoint {
    /// The step this checkpoint was taken after (steps done so far).
    pub step: u64,
    /// The run configuration (free JSON).
    pub config: serde_json::Value,
    /// Named groups of named tensors, e.g. `("slow", slow_store.named_values())`.
    pub stores: Vec<(String, Vec<(String, Tensor)>)>,
    /// Named opaque optimiser states, e.g. `("slow", adamw.state_to_bytes()?)`.
    pub optimizers: Vec<(String, Vec<u8>)>,
    /// The normaliser as JSON, if the run has one.
    pub normalizer: Option<String>,
    /// Anything else (data-loader position, RNG seeds, best validation loss, ...).
    pub extra: serde_json::Value,
    /// Where this checkpoint was read from (`None` for one built in memory). Not written; used
    /// in error messages.
    pub source: Option<PathBuf>,
}

/// A checkpoint file found in a run: its step and path.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CheckpointRef {
    /// The step (from the file name, equal to the `step` metadata).
    pub step: u64,
    /// The file.
    pub path: PathBuf,
}

/// What [`RunDir::scan_checkpoints`] found.
#[derive(Debug, Default)]
pub struct CheckpointScan {
    /// Structurally valid checkpoints, oldest first.
    pub valid: Vec<CheckpointRef>,
    /// Files named like checkpoints that failed the structural check, with the reason.
    pub invalid: Vec<(CheckpointRef, RunError)>,
}

#[derive(Serialize, Deserialize)]
struct Layout {
    stores: Vec<LayoutGroup>,
    optimizers: Vec<LayoutBlob>,
}

#[derive(Serialize, Deserialize)]
struct LayoutGroup {
    group: String,
    tensors: Vec<LayoutTensor>,
}

#[derive(Serialize, Deserialize)]
struct LayoutTensor {
    name: String,
    crc32: u32,
}

#[derive(Serialize, Deserialize)]
struct LayoutBlob {
    name: String,
    len: usize,
    crc32: u32,
}

fn ck_err(path: &Path, msg: impl Into<String>) -> RunError {
    RunError::Checkpoint { path: path.to_path_buf(), msg: msg.into() }
}

fn f32_bytes(t: &Tensor) -> Vec<u8> {
    let owned;
    let v: &[f32] = match t.as_slice() {
        Some(s) => s,
        None => {
            owned = t.to_vec();
            &owned
        }
    };
    let mut out = Vec::with_capacity(v.len() * 4);
    for x in v {
        out.extend_from_slice(&x.to_bits().to_le_bytes());
    }
    out
}

fn check_name(path: &Path, kind: &str, name: &str, allow_slash: bool) -> Result<()> {
    if name.is_empty() || (!allow_slash && name.contains('/')) {
        return Err(RunError::Invalid {
            path: path.to_path_buf(),
            msg: format!(
                "{kind} name `{name}` must be non-empty{}",
                if allow_slash { "" } else { " and contain no `/`" }
            ),
        });
    }
    Ok(())
}

impl Checkpoint {
    /// An empty checkpoint at `step` (config and extra `null`).
    pub fn new(step: u64) -> Self {
        Self { step, ..Self::default() }
    }

    fn source_path(&self) -> PathBuf {
        self.source.clone().unwrap_or_else(|| PathBuf::from("<memory>"))
    }

    /// Add a group holding every parameter of `store` (registration order).
    pub fn add_store(&mut self, group: &str, store: &ParamStore) -> &mut Self {
        self.stores.push((group.to_string(), store.named_values()));
        self
    }

    /// Add an opaque optimiser state.
    pub fn add_optimizer(&mut self, name: &str, bytes: Vec<u8>) -> &mut Self {
        self.optimizers.push((name.to_string(), bytes));
        self
    }

    /// The tensors of a group, if present.
    pub fn group(&self, group: &str) -> Option<&[(String, Tensor)]> {
        self.stores.iter().find(|(g, _)| g == group).map(|(_, t)| t.as_slice())
    }

    /// An optimiser state, if present.
    pub fn optimizer(&self, name: &str) -> Option<&[u8]> {
        self.optimizers.iter().find(|(n, _)| n == name).map(|(_, b)| b.as_slice())
    }

    /// Fill every parameter of `store` from group `group`, strictly: the group must hold exactly
    /// the store's parameter names, with the store's shapes and finite values. On mismatch the
    /// error ([`RunError::GroupMismatch`], details in [`GroupMismatch`]) lists every missing, extra, mis-shaped and
    /// non-finite tensor, and the store is left unchanged. Frozen flags, weight-decay flags and
    /// gradients are untouched.
    pub fn load_group_into(&self, group: &str, store: &mut ParamStore) -> Result<()> {
        let path = self.source_path();
        let tensors = self.group(group).ok_or_else(|| {
            RunError::GroupMismatch(Box::new(GroupMismatch {
                path: path.clone(),
                group: group.to_string(),
                missing: vec![],
                extra: vec![],
                mis_shaped: vec![],
                non_finite: vec![],
                details: format!(
                    "no such group (groups: {:?})",
                    self.stores.iter().map(|(g, _)| g.as_str()).collect::<Vec<_>>()
                ),
            }))
        })?;
        let by_name: HashMap<&str, &Tensor> = tensors.iter().map(|(n, t)| (n.as_str(), t)).collect();
        let mut missing = vec![];
        let mut mis_shaped = vec![];
        let mut non_finite = vec![];
        let mut staged = Vec::with_capacity(store.len());
        let mut known = BTreeSet::new();
        for id in store.ids() {
            let engine = |source| RunError::Engine { path: path.clone(), source };
            let name = store.name(id).map_err(engine)?.to_string();
            let want = store.value(id).map_err(engine)?.shape().to_vec();
            known.insert(name.clone());
            match by_name.get(name.as_str()) {
                None => missing.push(name),
                Some(t) if t.shape() != want.as_slice() => mis_shaped.push((name, want, t.shape().to_vec())),
                Some(t) if t.find_non_finite().is_some() => non_finite.push(name),
                Some(t) => staged.push((id, (*t).clone())),
            }
        }
        let extra: Vec<String> = tensors.iter().filter(|(n, _)| !known.contains(n)).map(|(n, _)| n.clone()).collect();
        if !(missing.is_empty() && extra.is_empty() && mis_shaped.is_empty() && non_finite.is_empty()) {
            let mut parts = vec![];
            if !missing.is_empty() {
                parts.push(format!("missing {missing:?}"));
            }
            if !extra.is_empty() {
                parts.push(format!("unexpected {extra:?}"));
            }
            for (n, want, got) in &mis_shaped {
                parts.push(format!("`{n}` has shape {got:?}, expected {want:?}"));
            }
            if !non_finite.is_empty() {
                parts.push(format!("non-finite values in {non_finite:?}"));
            }
            return Err(RunError::GroupMismatch(Box::new(GroupMismatch {
                path,
                group: group.to_string(),
                details: parts.join("; "),
                missing,
                extra,
                mis_shaped,
                non_finite,
            })));
        }
        for (id, t) in staged {
            store.set_value(id, t).map_err(|source| RunError::Engine { path: path.clone(), source })?;
        }
        Ok(())
    }

    /// Serialise to the bytes of a `zima.run_checkpoint.v1` safetensors file.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        self.serialize(&self.source_path())
    }

    /// [`Checkpoint::to_bytes`], errors naming `path`.
    fn serialize(&self, path: &Path) -> Result<Vec<u8>> {
        let path = path.to_path_buf();
        let mut owned: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = vec![];
        let mut layout = Layout { stores: vec![], optimizers: vec![] };
        let mut seen_groups = BTreeSet::new();
        for (group, tensors) in &self.stores {
            check_name(&path, "group", group, false)?;
            if !seen_groups.insert(group.as_str()) {
                return Err(RunError::Invalid { path, msg: format!("duplicate group `{group}`") });
            }
            let mut seen = BTreeSet::new();
            let mut lg = LayoutGroup { group: group.clone(), tensors: vec![] };
            for (name, t) in tensors {
                check_name(&path, "tensor", name, true)?;
                if !seen.insert(name.as_str()) {
                    return Err(RunError::Invalid {
                        path,
                        msg: format!("duplicate tensor `{name}` in group `{group}`"),
                    });
                }
                let bytes = f32_bytes(t);
                lg.tensors.push(LayoutTensor { name: name.clone(), crc32: crc32fast::hash(&bytes) });
                owned.push((format!("{STORE_PREFIX}{group}/{name}"), Dtype::F32, t.shape().to_vec(), bytes));
            }
            layout.stores.push(lg);
        }
        let mut seen_opt = BTreeSet::new();
        for (name, bytes) in &self.optimizers {
            check_name(&path, "optimizer", name, false)?;
            if !seen_opt.insert(name.as_str()) {
                return Err(RunError::Invalid { path, msg: format!("duplicate optimizer `{name}`") });
            }
            layout.optimizers.push(LayoutBlob { name: name.clone(), len: bytes.len(), crc32: crc32fast::hash(bytes) });
            owned.push((format!("{OPTIM_PREFIX}{name}"), Dtype::U8, vec![bytes.len()], bytes.clone()));
        }
        if let Some(n) = &self.normalizer {
            serde_json::from_str::<serde_json::Value>(n).map_err(|e| RunError::Json {
                path: path.clone(),
                line: None,
                msg: format!("normalizer is not valid JSON: {e}"),
            })?;
        }
        let json = |v: &dyn ToJson, what: &str| -> Result<String> {
            v.to_json().map_err(|e| RunError::Json { path: path.clone(), line: None, msg: format!("{what}: {e}") })
        };
        let mut meta = HashMap::new();
        meta.insert("format".to_string(), CHECKPOINT_FORMAT.to_string());
        meta.insert("step".to_string(), self.step.to_string());
        meta.insert("config".to_string(), json(&self.config, "config")?);
        meta.insert("extra".to_string(), json(&self.extra, "extra")?);
        meta.insert("layout".to_string(), json(&layout, "layout")?);
        if let Some(n) = &self.normalizer {
            meta.insert("normalizer".to_string(), n.clone());
        }
        let views = owned
            .iter()
            .map(|(n, d, s, b)| TensorView::new(*d, s.clone(), b).map(|v| (n.clone(), v)))
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(|source| RunError::Safetensors { path: path.clone(), source })?;
        safetensors::serialize(views, Some(meta)).map_err(|source| RunError::Safetensors { path, source })
    }

    /// Parse a `zima.run_checkpoint.v1` file's bytes; `source` names it in errors and becomes
    /// [`Checkpoint::source`]. Every check is done: format, metadata, layout against the
    /// tensors present (nothing missing, nothing extra), dtypes, and the CRC of every tensor.
    pub fn from_bytes(bytes: &[u8], source: impl AsRef<Path>) -> Result<Self> {
        let path = source.as_ref();
        let st = SafeTensors::deserialize(bytes)
            .map_err(|source| RunError::Safetensors { path: path.to_path_buf(), source })?;
        let (_, header) = SafeTensors::read_metadata(bytes)
            .map_err(|source| RunError::Safetensors { path: path.to_path_buf(), source })?;
        let meta = header.metadata().clone().unwrap_or_default();
        let step = check_meta(&meta, path)?;
        let get = |k: &str| -> Result<&String> {
            meta.get(k).ok_or_else(|| ck_err(path, format!("metadata `{k}` is missing")))
        };
        let parse_json = |k: &str| -> Result<serde_json::Value> {
            serde_json::from_str(get(k)?).map_err(|e| RunError::Json {
                path: path.to_path_buf(),
                line: None,
                msg: format!("metadata `{k}`: {e}"),
            })
        };
        let config = parse_json("config")?;
        let extra = parse_json("extra")?;
        let layout: Layout = serde_json::from_str(get("layout")?).map_err(|e| RunError::Json {
            path: path.to_path_buf(),
            line: None,
            msg: format!("metadata `layout`: {e}"),
        })?;
        let normalizer = meta.get("normalizer").cloned();

        let mut expected: BTreeSet<String> = BTreeSet::new();
        let tensor = |name: &str, dtype: Dtype| -> Result<TensorView<'_>> {
            let v =
                st.tensor(name).map_err(|_| ck_err(path, format!("tensor `{name}` listed in layout is missing")))?;
            if v.dtype() != dtype {
                return Err(ck_err(path, format!("tensor `{name}` has dtype {:?}, expected {dtype:?}", v.dtype())));
            }
            Ok(v)
        };
        let mut stores = Vec::with_capacity(layout.stores.len());
        for g in &layout.stores {
            let mut tensors = Vec::with_capacity(g.tensors.len());
            for lt in &g.tensors {
                let key = format!("{STORE_PREFIX}{}/{}", g.group, lt.name);
                let v = tensor(&key, Dtype::F32)?;
                if crc32fast::hash(v.data()) != lt.crc32 {
                    return Err(ck_err(path, format!("tensor `{key}`: CRC-32 mismatch (corrupt data)")));
                }
                let data: Vec<f32> = v
                    .data()
                    .chunks_exact(4)
                    .map(|c| f32::from_bits(u32::from_le_bytes([c[0], c[1], c[2], c[3]])))
                    .collect();
                let t = Tensor::from_vec(data, v.shape())
                    .map_err(|source| RunError::Engine { path: path.to_path_buf(), source })?;
                tensors.push((lt.name.clone(), t));
                expected.insert(key);
            }
            stores.push((g.group.clone(), tensors));
        }
        let mut optimizers = Vec::with_capacity(layout.optimizers.len());
        for lb in &layout.optimizers {
            let key = format!("{OPTIM_PREFIX}{}", lb.name);
            let v = tensor(&key, Dtype::U8)?;
            if v.data().len() != lb.len || crc32fast::hash(v.data()) != lb.crc32 {
                return Err(ck_err(path, format!("optimizer blob `{key}`: length or CRC-32 mismatch (corrupt data)")));
            }
            optimizers.push((lb.name.clone(), v.data().to_vec()));
            expected.insert(key);
        }
        if let Some(extra_name) = st.names().into_iter().find(|n| !expected.contains(*n)) {
            return Err(ck_err(path, format!("tensor `{extra_name}` is not listed in the layout metadata")));
        }
        Ok(Self { step, config, stores, optimizers, normalizer, extra, source: Some(path.to_path_buf()) })
    }

    /// Read and fully check a checkpoint file.
    pub fn read(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(io_err(path))?;
        Self::from_bytes(&bytes, path)
    }

    /// Write to `path` atomically (temporary file, `fsync`, rename).
    pub fn write(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let bytes = self.serialize(path)?;
        zima_core::io::write_atomic(path, &bytes).map_err(io_err(path))
    }
}

/// Check `format` and parse `step`.
fn check_meta(meta: &HashMap<String, String>, path: &Path) -> Result<u64> {
    match meta.get("format") {
        Some(f) if f == CHECKPOINT_FORMAT => {}
        Some(f) => return Err(ck_err(path, format!("metadata `format` is `{f}`, expected `{CHECKPOINT_FORMAT}`"))),
        None => return Err(ck_err(path, "metadata `format` is missing")),
    }
    meta.get("step")
        .ok_or_else(|| ck_err(path, "metadata `step` is missing"))?
        .parse()
        .map_err(|_| ck_err(path, "metadata `step` is not an unsigned integer"))
}

/// Cheap structural check: header parses, offsets are contiguous, the file length is exactly
/// header + data, `format` is ours and `step` matches `expect_step`. Reads the header only.
fn check_structure(path: &Path, expect_step: u64) -> Result<()> {
    let mut f = std::fs::File::open(path).map_err(io_err(path))?;
    let len = f.metadata().map_err(io_err(path))?.len();
    let mut n_buf = [0u8; N_LEN];
    f.read_exact(&mut n_buf).map_err(|_| ck_err(path, format!("file is {len} bytes, too short for a header")))?;
    let n = u64::from_le_bytes(n_buf);
    if n > MAX_HEADER || n + N_LEN as u64 > len {
        return Err(ck_err(
            path,
            format!("header length {n} does not fit the file ({len} bytes): truncated or corrupt"),
        ));
    }
    let mut header = vec![0u8; n as usize];
    f.read_exact(&mut header).map_err(io_err(path))?;
    let meta: Metadata = serde_json::from_slice(&header)
        .map_err(|e| ck_err(path, format!("header is not valid safetensors JSON: {e}")))?;
    let data_end = meta.tensors().values().map(|i| i.data_offsets.1).max().unwrap_or(0) as u64;
    if N_LEN as u64 + n + data_end != len {
        return Err(ck_err(
            path,
            format!(
                "file is {len} bytes but its header describes {} bytes: truncated or corrupt",
                N_LEN as u64 + n + data_end
            ),
        ));
    }
    let step = check_meta(&meta.metadata().clone().unwrap_or_default(), path)?;
    if step != expect_step {
        return Err(ck_err(path, format!("metadata step {step} does not match the file name (step {expect_step})")));
    }
    Ok(())
}

/// `step_<digits>.safetensors` → the step.
fn parse_checkpoint_name(name: &str) -> Option<u64> {
    let digits = name.strip_prefix("step_")?.strip_suffix(".safetensors")?;
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

fn is_checkpoint_temp(name: &str) -> bool {
    name.starts_with(".step_") && name.contains(".safetensors.tmp-")
}

impl RunDir {
    /// `<run>/checkpoints/step_<N>.safetensors` (N zero-padded to 8 digits).
    pub fn checkpoint_path(&self, step: u64) -> PathBuf {
        self.checkpoints_dir().join(format!("step_{step:08}.safetensors"))
    }

    /// Every file named like a checkpoint, oldest step first, unchecked. Temporary files of
    /// unfinished writes are not listed. When two names give the same step (`step_7` and
    /// `step_00000007`), the canonical zero-padded one is listed.
    pub fn checkpoints(&self) -> Result<Vec<CheckpointRef>> {
        let dir = self.checkpoints_dir();
        let rd = match std::fs::read_dir(&dir) {
            Ok(rd) => rd,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(vec![]),
            Err(e) => return Err(io_err(&dir)(e)),
        };
        let mut out: Vec<CheckpointRef> = vec![];
        for entry in rd {
            let entry = entry.map_err(io_err(&dir))?;
            let name = entry.file_name();
            let Some(step) = name.to_str().and_then(parse_checkpoint_name) else {
                continue;
            };
            let path = entry.path();
            if !path.is_file() {
                continue;
            }
            out.push(CheckpointRef { step, path });
        }
        out.sort_by(|a, b| a.step.cmp(&b.step).then_with(|| a.path.cmp(&b.path)));
        let canonical: Vec<PathBuf> = out.iter().map(|c| self.checkpoint_path(c.step)).collect();
        let mut dedup: Vec<CheckpointRef> = Vec::with_capacity(out.len());
        for (c, canon) in out.into_iter().zip(canonical) {
            match dedup.last_mut() {
                Some(last) if last.step == c.step => {
                    if c.path == canon {
                        *last = c;
                    }
                }
                _ => dedup.push(c),
            }
        }
        Ok(dedup)
    }

    /// Every checkpoint file, split into structurally valid ones and the others (with the
    /// reason). Reads headers only.
    pub fn scan_checkpoints(&self) -> Result<CheckpointScan> {
        let mut scan = CheckpointScan::default();
        for c in self.checkpoints()? {
            match check_structure(&c.path, c.step) {
                Ok(()) => scan.valid.push(c),
                Err(e) => scan.invalid.push((c, e)),
            }
        }
        Ok(scan)
    }

    /// The newest structurally valid checkpoint (header parses, length matches, format and
    /// step agree with the name), or `None`. Newer invalid files — a truncated write, say — are
    /// skipped with a warning on stderr. Only the header of each candidate is read; use
    /// [`RunDir::load_latest`] to also verify the data.
    pub fn latest_checkpoint(&self) -> Result<Option<CheckpointRef>> {
        for c in self.checkpoints()?.into_iter().rev() {
            match check_structure(&c.path, c.step) {
                Ok(()) => return Ok(Some(c)),
                Err(e) => warn(&format!("skipping checkpoint: {e}")),
            }
        }
        Ok(None)
    }

    /// Load the newest checkpoint that passes every check (structure, metadata, CRC of every
    /// tensor), or `None` when there is none. Bad newer files are skipped with a warning.
    /// An I/O error other than a failed read of a candidate (e.g. the folder is unreadable) is
    /// returned.
    pub fn load_latest(&self) -> Result<Option<Checkpoint>> {
        for c in self.checkpoints()?.into_iter().rev() {
            let loaded = check_structure(&c.path, c.step).and_then(|()| Checkpoint::read(&c.path));
            match loaded {
                Ok(ck) if ck.step == c.step => return Ok(Some(ck)),
                Ok(ck) => warn(&format!(
                    "skipping checkpoint `{}`: metadata step {} does not match the file name",
                    c.path.display(),
                    ck.step
                )),
                Err(e) => warn(&format!("skipping checkpoint: {e}")),
            }
        }
        Ok(None)
    }

    /// Write `ckpt` to [`RunDir::checkpoint_path`]`(ckpt.step)` atomically (replacing a file of
    /// the same step), then — once it is durable — delete the temporary files of interrupted
    /// writes and prune: the new file and the `keep - 1` newest checkpoints *older* than it are
    /// kept, older ones deleted (`keep == 0` keeps everything). Checkpoints with a higher step
    /// than `ckpt.step` are never touched here (see [`RunDir::discard_checkpoints_after`]).
    /// Returns the new file's path.
    pub fn save_checkpoint(&self, ckpt: &Checkpoint, keep: usize) -> Result<PathBuf> {
        let path = self.checkpoint_path(ckpt.step);
        ckpt.write(&path)?;
        self.prune(ckpt.step, keep)?;
        Ok(path)
    }

    fn prune(&self, just_written: u64, keep: usize) -> Result<()> {
        let dir = self.checkpoints_dir();
        let rd = std::fs::read_dir(&dir).map_err(io_err(&dir))?;
        for entry in rd {
            let entry = entry.map_err(io_err(&dir))?;
            if entry.file_name().to_str().is_some_and(is_checkpoint_temp) {
                let p = entry.path();
                std::fs::remove_file(&p).map_err(io_err(&p))?;
            }
        }
        if keep == 0 {
            return Ok(());
        }
        // `checkpoints()` is oldest first: keep the newest `keep - 1` older than the new one.
        let older: Vec<CheckpointRef> = self.checkpoints()?.into_iter().filter(|c| c.step < just_written).collect();
        let n_delete = older.len().saturating_sub(keep - 1);
        for c in older.into_iter().take(n_delete) {
            std::fs::remove_file(&c.path).map_err(io_err(&c.path))?;
        }
        Ok(())
    }

    /// Delete every checkpoint with a step above `step`; returns the deleted paths. Call this
    /// when resuming from an older checkpoint on purpose (or after the newer ones were found
    /// corrupt), so that a later crash does not resume from the abandoned future.
    /// [`RunDir::save_checkpoint`] never deletes checkpoints newer than the one it writes.
    pub fn discard_checkpoints_after(&self, step: u64) -> Result<Vec<PathBuf>> {
        let mut out = vec![];
        for c in self.checkpoints()?.into_iter().filter(|c| c.step > step) {
            std::fs::remove_file(&c.path).map_err(io_err(&c.path))?;
            out.push(c.path);
        }
        Ok(out)
    }
}

/// Object-safe JSON serialisation, so one closure serves several types.
trait ToJson {
    fn to_json(&self) -> serde_json::Result<String>;
}

impl<T: Serialize> ToJson for T {
    fn to_json(&self) -> serde_json::Result<String> {
        serde_json::to_string(self)
    }
}
