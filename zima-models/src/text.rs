//! Text encoders (the core [`TextEncoder`] trait): instruction → `[L, E]` embeddings for the
//! DiTs' cross-attention.
//!
//! Legend: `B` batch of instructions, `L` tokens of one instruction (`Lmax` the longest of a
//! batch), `E` width (`text_dim` of the model config), `H` heads, `F` MLP width, `V = 259`
//! vocabulary.
//!
//! * [`ByteTextEncoder`] — a small learned encoder over UTF-8 bytes: token + position
//!   embeddings, 2 pre-LN transformer layers (bidirectional self-attention, GELU MLP), final
//!   LayerNorm. Trainable jointly with the DiTs ([`ByteTextEncoder::encode_graph`] on a
//!   caller's [`Graph`]).
//! * [`PrecomputedText`] — a lookup table of precomputed embeddings (e.g. umT5-XXL outputs of
//!   the paper's instructions) from a safetensors file keyed by instruction.
//!
//! # Decisions (ByteTextEncoder)
//! * **Tokens**: ids `0..=255` are the UTF-8 bytes, [`BOS`] = 256, [`EOS`] = 257, [`PAD`] =
//!   258. An instruction becomes `[BOS, bytes.., EOS]`. **Truncation**: at most
//!   `max_len − 2` bytes are kept (the first ones; the cut may fall inside a multi-byte
//!   character, which is harmless at byte level), so `L ≤ max_len` and EOS is always last.
//! * `encode` returns only the real tokens (`L = bytes + 2`, no padding), which is what a
//!   cross-attention should see. In a batch ([`ByteTextEncoder::encode_graph`]) shorter
//!   instructions are padded with `PAD` to `Lmax`; padded keys are masked out of every
//!   self-attention (so real tokens match the unbatched output) and padded rows of the output
//!   are zero; the returned lengths let the caller mask them in its cross-attention.
//! * Parameter names: `token_embedding.weight [V, E]`, `position_embedding.weight
//!   [max_len, E]`, `layers.{i}.norm1/norm2.{weight,bias} [E]`,
//!   `layers.{i}.attn.{q,k,v,o}.{weight [E, E], bias [E]}`, `layers.{i}.mlp.0 (E→F)`,
//!   `layers.{i}.mlp.2 (F→E)`, `norm.{weight,bias}`. Checkpoints are safetensors (f32) with
//!   metadata `format = "zima.byte_text.v1"` and `config` = the [`ByteTextConfig`] JSON; loads
//!   are strict (missing, unused or mis-shaped keys are errors naming the key).
//! * The forward uses the CPU tape ([`Graph`]) directly rather than `ForwardOps` (it needs
//!   `embedding`, `concat` and `mul`, which the GPU forward context does not offer); text is
//!   encoded once per instruction, so the GPU gains nothing here.
//!
//! # Example
//! ```
//! use zima_core::model::TextEncoder;
//! use zima_models::text::{ByteTextConfig, ByteTextEncoder};
//! let enc = ByteTextEncoder::new(ByteTextConfig::tiny(), 7).unwrap();
//! let e = enc.encode("pick up the cup").unwrap();
//! assert_eq!(e.shape(), &[15 + 2, 16]);
//! ```

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};
use zima_core::model::{ModelError, TextEncoder};
use zima_core::Array;

use crate::engine::blocks::LinearIds;
use crate::engine::dtype::DType;
use crate::engine::error::invalid;
use crate::engine::io::{load_safetensors, save_safetensors, TensorFile};
use crate::engine::{AttnMask, Cpu, Graph, ParamId, ParamStore, Rng, Tensor, Var};
use crate::tokenizers::{model_err, tensor_to_array};

/// Beginning-of-sequence token id.
pub const BOS: usize = 256;
/// End-of-sequence token id.
pub const EOS: usize = 257;
/// Padding token id (batches only).
pub const PAD: usize = 258;
/// Vocabulary size `V`: 256 bytes + BOS, EOS, PAD.
pub const VOCAB: usize = 259;
/// Metadata value of `format` in a [`ByteTextEncoder`] checkpoint.
pub const BYTE_TEXT_FORMAT: &str = "zima.byte_text.v1";

const NAME: &str = "byte_text";

/// Sizes of a [`ByteTextEncoder`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ByteTextConfig {
    /// Output width `E` (the model's `text_dim`).
    pub width: usize,
    /// Attention heads `H` (`E % H == 0`).
    pub heads: usize,
    /// Transformer layers (2 in the presets).
    pub layers: usize,
    /// MLP width `F`.
    pub ffn_dim: usize,
    /// Maximum tokens `L` including BOS and EOS (≥ 2; 64 in the presets).
    pub max_len: usize,
    /// LayerNorm epsilon.
    pub eps: f32,
}

impl ByteTextConfig {
    /// Width 16 (as `Config::tiny().slow.text_dim`), 2 heads, 2 layers, MLP 64, 64 tokens.
    pub fn tiny() -> Self {
        Self::with_width(16)
    }

    /// Width 256 (as `Config::small().slow.text_dim`), 4 heads, 2 layers, MLP 1024, 64 tokens.
    pub fn small() -> Self {
        Self::with_width(256)
    }

    /// Width `width`, 2 layers, MLP `4·width`, 64 tokens; heads: the most of 8, 4, 2 with a
    /// head width ≥ 64, else 2 when `width` is even, else 1 (16 → 2, 256 → 4, 4096 → 8).
    pub fn with_width(width: usize) -> Self {
        let heads = [8usize, 4, 2]
            .into_iter()
            .find(|h| width.is_multiple_of(*h) && width / h >= 64)
            .unwrap_or(if width.is_multiple_of(2) { 2 } else { 1 });
        Self { width, heads, layers: 2, ffn_dim: 4 * width, max_len: 64, eps: 1e-5 }
    }

    /// Checks every constraint, naming the field.
    pub fn validate(&self) -> Result<(), ModelError> {
        let bad = |field: &str, expected: &str, got: String| ModelError::Invalid {
            model: NAME.into(),
            message: format!("config `{field}`: expected {expected}, got {got}"),
        };
        for (k, v) in [("width", self.width), ("heads", self.heads), ("layers", self.layers), ("ffn_dim", self.ffn_dim)]
        {
            if v == 0 {
                return Err(bad(k, "a positive integer", "0".into()));
            }
        }
        if !self.width.is_multiple_of(self.heads) {
            return Err(bad("heads", &format!("a divisor of width {}", self.width), self.heads.to_string()));
        }
        if self.max_len < 2 {
            return Err(bad("max_len", "≥ 2 (BOS and EOS)", self.max_len.to_string()));
        }
        if !(self.eps.is_finite() && self.eps > 0.0) {
            return Err(bad("eps", "a positive finite number", self.eps.to_string()));
        }
        Ok(())
    }
}

#[derive(Clone, Copy, Debug)]
struct NormIds {
    weight: ParamId,
    bias: ParamId,
}

impl NormIds {
    fn init(store: &mut ParamStore, name: &str, d: usize) -> crate::engine::Result<Self> {
        let weight = store.add(&format!("{name}.weight"), Tensor::ones(&[d]))?;
        let bias = store.add(&format!("{name}.bias"), Tensor::zeros(&[d]))?;
        store.set_decay(weight, false)?;
        store.set_decay(bias, false)?;
        Ok(Self { weight, bias })
    }

    fn forward(&self, g: &mut Graph, store: &ParamStore, x: Var, eps: f32) -> crate::engine::Result<Var> {
        let w = g.param(store, self.weight)?;
        let b = g.param(store, self.bias)?;
        g.layer_norm(x, Some(w), Some(b), eps)
    }
}

/// One pre-LN transformer layer.
#[derive(Clone, Copy, Debug)]
struct TextLayer {
    norm1: NormIds,
    attn: [LinearIds; 4],
    norm2: NormIds,
    mlp0: LinearIds,
    mlp2: LinearIds,
}

impl TextLayer {
    fn init(store: &mut ParamStore, prefix: &str, cfg: &ByteTextConfig, rng: &mut Rng) -> crate::engine::Result<Self> {
        let e = cfg.width;
        let mut lin = |store: &mut ParamStore, n: &str, din: usize, dout: usize| {
            LinearIds::init(store, &format!("{prefix}.{n}"), din, dout, rng)
        };
        let norm1 = NormIds::init(store, &format!("{prefix}.norm1"), e)?;
        let attn = [
            lin(store, "attn.q", e, e)?,
            lin(store, "attn.k", e, e)?,
            lin(store, "attn.v", e, e)?,
            lin(store, "attn.o", e, e)?,
        ];
        let norm2 = NormIds::init(store, &format!("{prefix}.norm2"), e)?;
        let mlp0 = lin(store, "mlp.0", e, cfg.ffn_dim)?;
        let mlp2 = lin(store, "mlp.2", cfg.ffn_dim, e)?;
        Ok(Self { norm1, attn, norm2, mlp0, mlp2 })
    }

    /// `x + o(attn(LN1 x))`, then `x + mlp.2(gelu(mlp.0(LN2 x)))`.
    ///
    /// # Shapes
    /// `x: [B, Lmax, E]`, `masks`: one key mask per sample (`None` = no padding) → `[B, Lmax, E]`.
    fn forward(
        &self,
        g: &mut Graph,
        store: &ParamStore,
        x: Var,
        cfg: &ByteTextConfig,
        masks: Option<&[AttnMask]>,
    ) -> crate::engine::Result<Var> {
        let h = self.norm1.forward(g, store, x, cfg.eps)?;
        let q = self.attn[0].forward(g, store, h)?;
        let k = self.attn[1].forward(g, store, h)?;
        let v = self.attn[2].forward(g, store, h)?;
        let a = match masks {
            None => g.attention(q, k, v, cfg.heads, &AttnMask::None, None)?,
            Some(masks) => {
                let mut outs = Vec::with_capacity(masks.len());
                for (b, m) in masks.iter().enumerate() {
                    let qb = g.narrow(q, 0, b, 1)?;
                    let kb = g.narrow(k, 0, b, 1)?;
                    let vb = g.narrow(v, 0, b, 1)?;
                    outs.push(g.attention(qb, kb, vb, cfg.heads, m, None)?);
                }
                g.concat(&outs, 0)?
            }
        };
        let y = self.attn[3].forward(g, store, a)?;
        let x = g.add(x, y)?;
        let h = self.norm2.forward(g, store, x, cfg.eps)?;
        let f = self.mlp0.forward(g, store, h)?;
        let f = g.gelu_tanh(f)?;
        let f = self.mlp2.forward(g, store, f)?;
        g.add(x, f)
    }
}

/// A small learned byte-level text encoder (see the [module docs](self)).
#[derive(Debug)]
pub struct ByteTextEncoder {
    cfg: ByteTextConfig,
    store: ParamStore,
    token_embedding: ParamId,
    position_embedding: ParamId,
    layers: Vec<TextLayer>,
    norm: NormIds,
    cpu: Cpu,
}

impl ByteTextEncoder {
    /// An encoder with freshly initialised parameters (deterministic for a given `seed`).
    pub fn new(cfg: ByteTextConfig, seed: u64) -> Result<Self, ModelError> {
        cfg.validate()?;
        let e = |e| model_err(NAME, e);
        let mut store = ParamStore::new();
        let mut rng = Rng::new(seed);
        let w = cfg.width;
        let token_embedding =
            store.add("token_embedding.weight", Tensor::randn(&[VOCAB, w], 0.02, &mut rng)).map_err(e)?;
        let position_embedding =
            store.add("position_embedding.weight", Tensor::randn(&[cfg.max_len, w], 0.02, &mut rng)).map_err(e)?;
        let layers = (0..cfg.layers)
            .map(|i| TextLayer::init(&mut store, &format!("layers.{i}"), &cfg, &mut rng))
            .collect::<crate::engine::Result<Vec<_>>>()
            .map_err(e)?;
        let norm = NormIds::init(&mut store, "norm", w).map_err(e)?;
        Ok(Self { cfg, store, token_embedding, position_embedding, layers, norm, cpu: Cpu::default() })
    }

    /// The sizes.
    pub fn config(&self) -> &ByteTextConfig {
        &self.cfg
    }

    /// The parameters.
    pub fn store(&self) -> &ParamStore {
        &self.store
    }

    /// The parameters, mutably (optimiser steps, freezing).
    pub fn store_mut(&mut self) -> &mut ParamStore {
        &mut self.store
    }

    /// Token ids `[BOS, bytes.., EOS]`, truncated to at most `max_len` ids (see the module docs).
    pub fn tokenize(&self, text: &str) -> Vec<usize> {
        let keep = self.cfg.max_len.saturating_sub(2);
        let mut ids = Vec::with_capacity(keep.min(text.len()) + 2);
        ids.push(BOS);
        ids.extend(text.bytes().take(keep).map(usize::from));
        ids.push(EOS);
        ids
    }

    /// [`ByteTextEncoder::tokenize`] padded with [`PAD`] to exactly `max_len` ids; also returns
    /// the number of real ids.
    pub fn tokenize_padded(&self, text: &str) -> (Vec<usize>, usize) {
        let mut ids = self.tokenize(text);
        let n = ids.len();
        ids.resize(self.cfg.max_len, PAD);
        (ids, n)
    }

    /// Encodes a batch of instructions on `g` (records the tape when `g` does).
    ///
    /// Returns the embeddings and each instruction's token count `L_b`; rows `≥ L_b` of sample
    /// `b` are zero.
    ///
    /// # Shapes
    /// `texts: B` strings → `[B, Lmax, E]`, `Lmax = max_b L_b ≤ max_len`.
    pub fn encode_graph(&self, g: &mut Graph, texts: &[&str]) -> crate::engine::Result<(Var, Vec<usize>)> {
        if texts.is_empty() {
            return Err(invalid("ByteTextEncoder::encode_graph", "no instructions"));
        }
        let toks: Vec<Vec<usize>> = texts.iter().map(|t| self.tokenize(t)).collect();
        let lens: Vec<usize> = toks.iter().map(Vec::len).collect();
        let lmax = lens.iter().copied().max().unwrap_or(2);
        let b = texts.len();
        let mut ids = Vec::with_capacity(b * lmax);
        for t in &toks {
            ids.extend_from_slice(t);
            ids.extend(std::iter::repeat_n(PAD, lmax - t.len()));
        }
        let tok = g.param(&self.store, self.token_embedding)?;
        let x = g.embedding(tok, &ids, &[b, lmax])?; // [B, Lmax, E]
        let pos = g.param(&self.store, self.position_embedding)?;
        let positions: Vec<usize> = (0..lmax).collect();
        let p = g.embedding(pos, &positions, &[lmax])?; // [Lmax, E]
        let mut x = g.add(x, p)?;
        let padded = lens.iter().any(|l| *l < lmax);
        let masks = if padded {
            let m = lens
                .iter()
                .map(|&l| {
                    let allowed = (0..lmax * lmax).map(|i| i % lmax < l).collect();
                    AttnMask::dense(allowed, lmax, lmax)
                })
                .collect::<crate::engine::Result<Vec<_>>>()?;
            Some(m)
        } else {
            None
        };
        for layer in &self.layers {
            x = layer.forward(g, &self.store, x, &self.cfg, masks.as_deref())?;
        }
        let mut y = self.norm.forward(g, &self.store, x, self.cfg.eps)?;
        if padded {
            let valid: Vec<f32> =
                lens.iter().flat_map(|&l| (0..lmax).map(move |i| if i < l { 1.0 } else { 0.0 })).collect();
            let m = g.constant("text_valid", Tensor::from_vec(valid, &[b, lmax, 1])?)?;
            y = g.mul(y, m)?;
        }
        Ok((y, lens))
    }

    /// Writes the parameters (f32) and the config to a safetensors file.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), ModelError> {
        crate::models::checkpoint::save_with_config(path.as_ref(), BYTE_TEXT_FORMAT, &self.cfg, &self.store)
            .map_err(|e| model_err(NAME, e))
    }

    /// Reads an encoder written by [`ByteTextEncoder::save`]: the config from the metadata,
    /// every parameter strictly by name and shape.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, ModelError> {
        let file = load_safetensors(path).map_err(|e| model_err(NAME, e))?;
        Self::from_file(&file)
    }

    /// An encoder from an already parsed safetensors file (see [`ByteTextEncoder::load`]).
    pub fn from_file(file: &TensorFile) -> Result<Self, ModelError> {
        let cfg = read_config(file)?;
        let mut enc = Self::new(cfg, 0)?;
        enc.store.load_from(file, false).map_err(|e| model_err(NAME, e))?;
        Ok(enc)
    }

    /// Replaces the parameters with a file's; the file's config must equal this one. Nothing
    /// changes on error.
    pub fn load_weights(&mut self, path: impl AsRef<Path>) -> Result<(), ModelError> {
        let file = load_safetensors(path).map_err(|e| model_err(NAME, e))?;
        let cfg = read_config(&file)?;
        if cfg != self.cfg {
            return Err(ModelError::Invalid {
                model: NAME.into(),
                message: format!(
                    "safetensors `{}`: config {cfg:?} differs from this encoder's {:?}",
                    file.source, self.cfg
                ),
            });
        }
        self.store.load_from(&file, false).map_err(|e| model_err(NAME, e))
    }
}

/// The [`ByteTextConfig`] in a checkpoint's metadata (format checked, validated).
fn read_config(file: &TensorFile) -> Result<ByteTextConfig, ModelError> {
    let cfg: ByteTextConfig =
        crate::models::checkpoint::config_from(file, BYTE_TEXT_FORMAT).map_err(|e| model_err(NAME, e))?;
    cfg.validate()?;
    Ok(cfg)
}

impl TextEncoder for ByteTextEncoder {
    fn name(&self) -> &str {
        NAME
    }

    fn width(&self) -> usize {
        self.cfg.width
    }

    /// # Shapes
    /// `text` → `[L, E]`, `L = min(bytes, max_len − 2) + 2`.
    fn encode(&self, text: &str) -> Result<Array, ModelError> {
        let e = |e| model_err(NAME, e);
        let mut g = Graph::no_grad(&self.cpu);
        let (y, lens) = self.encode_graph(&mut g, &[text]).map_err(e)?;
        let l = lens.first().copied().unwrap_or(0);
        let t = g.value(y).map_err(e)?.reshape(&[l, self.cfg.width]).map_err(e)?;
        let out = tensor_to_array(NAME, &t)?;
        if !out.all_finite() {
            return Err(ModelError::NonFinite { model: NAME.into(), tensor: "text embedding (output)".into() });
        }
        Ok(out)
    }
}

const PRECOMPUTED: &str = "precomputed_text";

/// Precomputed instruction embeddings (e.g. umT5 outputs) looked up by exact instruction text.
///
/// The file is a safetensors file whose tensor names are the instruction strings, each
/// `[L, E]` (`L` may differ per instruction, `E` must not); any dtype the engine reads (F32,
/// F16, BF16, F64) is widened to f32. Lookup is by exact string (no trimming or case folding).
#[derive(Clone, Debug)]
pub struct PrecomputedText {
    table: BTreeMap<String, Array>,
    width: usize,
    source: String,
}

impl PrecomputedText {
    /// Loads a table (errors as [`PrecomputedText::from_file`]).
    pub fn load(path: impl AsRef<Path>) -> Result<Self, ModelError> {
        let file = load_safetensors(path).map_err(|e| model_err(PRECOMPUTED, e))?;
        Self::from_file(file)
    }

    /// A table from a parsed file. Errors: no tensors ([`ModelError::Invalid`]), a tensor not
    /// `[L, E]` with `L, E > 0`, or whose `E` differs from the first (by name order) tensor's
    /// ([`ModelError::Shape`] naming the instruction), non-finite values
    /// ([`ModelError::NonFinite`]).
    pub fn from_file(file: TensorFile) -> Result<Self, ModelError> {
        let source = file.source.clone();
        let mut table = BTreeMap::new();
        let mut width: Option<(usize, String)> = None;
        for (name, t) in file.tensors {
            let s = t.shape().to_vec();
            let expected = match &width {
                Some((e, first)) => format!("[L, {e}] (the width of `{first}`) in `{source}`"),
                None => format!("[L, E] with L, E > 0 in `{source}`"),
            };
            let ok = s.len() == 2 && s[0] > 0 && s[1] > 0 && width.as_ref().is_none_or(|(e, _)| *e == s[1]);
            if !ok {
                return Err(ModelError::Shape { model: PRECOMPUTED.into(), input: name, got: s, expected });
            }
            if width.is_none() {
                width = Some((s[1], name.clone()));
            }
            let a = tensor_to_array(PRECOMPUTED, &t)?;
            if !a.all_finite() {
                return Err(ModelError::NonFinite {
                    model: PRECOMPUTED.into(),
                    tensor: format!("{name} (in `{source}`)"),
                });
            }
            table.insert(name, a);
        }
        let Some((width, _)) = width else {
            return Err(ModelError::Invalid {
                model: PRECOMPUTED.into(),
                message: format!("safetensors `{source}` holds no instruction embeddings"),
            });
        };
        Ok(Self { table, width, source })
    }

    /// Writes `(instruction, [L, E])` entries as f32 to a safetensors file this type loads
    /// (a helper for tests and for exporting embeddings). Errors on an empty list, a duplicate
    /// or reserved (`__metadata__`) instruction, or a non-`[L, E]` array.
    pub fn write(path: impl AsRef<Path>, entries: &[(&str, &Array)]) -> Result<(), ModelError> {
        let invalid_entry = |message: String| ModelError::Invalid { model: PRECOMPUTED.into(), message };
        if entries.is_empty() {
            return Err(invalid_entry("no entries to write".into()));
        }
        let mut seen = std::collections::BTreeSet::new();
        let mut tensors = Vec::with_capacity(entries.len());
        for (name, a) in entries {
            if *name == "__metadata__" {
                return Err(invalid_entry("`__metadata__` is reserved by safetensors".into()));
            }
            if !seen.insert(*name) {
                return Err(invalid_entry(format!("duplicate instruction `{name}`")));
            }
            if a.shape().len() != 2 {
                return Err(ModelError::Shape {
                    model: PRECOMPUTED.into(),
                    input: name.to_string(),
                    got: a.shape().to_vec(),
                    expected: "[L, E]".into(),
                });
            }
            let t = Tensor::from_vec(a.data().to_vec(), a.shape()).map_err(|e| model_err(PRECOMPUTED, e))?;
            tensors.push((name.to_string(), t));
        }
        save_safetensors(path, &tensors, DType::F32, None).map_err(|e| model_err(PRECOMPUTED, e))
    }

    /// The instructions in the table (sorted).
    pub fn instructions(&self) -> impl Iterator<Item = &str> {
        self.table.keys().map(String::as_str)
    }

    /// Number of instructions.
    pub fn len(&self) -> usize {
        self.table.len()
    }

    /// Whether the table is empty (never true for a loaded table).
    pub fn is_empty(&self) -> bool {
        self.table.is_empty()
    }

    /// Where the table came from.
    pub fn source(&self) -> &str {
        &self.source
    }
}

impl TextEncoder for PrecomputedText {
    fn name(&self) -> &str {
        PRECOMPUTED
    }

    fn width(&self) -> usize {
        self.width
    }

    /// The stored `[L, E]` embedding; an unknown instruction is [`ModelError::Invalid`] naming
    /// it and the file.
    fn encode(&self, text: &str) -> Result<Array, ModelError> {
        self.table.get(text).cloned().ok_or_else(|| ModelError::Invalid {
            model: PRECOMPUTED.into(),
            message: format!(
                "instruction {text:?} has no precomputed embedding in `{}` ({} known)",
                self.source,
                self.table.len()
            ),
        })
    }
}
