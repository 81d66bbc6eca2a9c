//! safetensors load/save of named tensors: dtype conversion (F32/F16/BF16/F64 → f32 on load,
//! F32/F16/BF16 on save), strict key and shape checks against a [`ParamStore`].

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};

use super::dtype::{CompactTensor, DType};
use super::error::{EngineError, Result};
use super::param::ParamStore;
use super::tensor::Tensor;

/// Tensors and metadata read from a safetensors file (all widened to f32).
#[derive(Debug, Default)]
pub struct TensorFile {
    /// Tensors by name.
    pub tensors: BTreeMap<String, Tensor>,
    /// The `__metadata__` string map.
    pub metadata: HashMap<String, String>,
    /// Where it came from (for error messages).
    pub source: String,
}

impl TensorFile {
    /// A tensor by name, or [`EngineError::MissingTensor`].
    pub fn get(&self, name: &str) -> Result<&Tensor> {
        self.tensors
            .get(name)
            .ok_or_else(|| EngineError::MissingTensor { file: self.source.clone(), name: name.to_string() })
    }

    /// A tensor by name with a shape check.
    pub fn get_shaped(&self, name: &str, shape: &[usize]) -> Result<&Tensor> {
        let t = self.get(name)?;
        if t.shape() != shape {
            return Err(EngineError::TensorShape {
                file: self.source.clone(),
                name: name.into(),
                expected: shape.to_vec(),
                got: t.shape().to_vec(),
            });
        }
        Ok(t)
    }
}

fn st_err(file: &str) -> impl Fn(safetensors::SafeTensorError) -> EngineError + '_ {
    move |source| EngineError::Safetensors { file: file.to_string(), source }
}

fn parse(bytes: &[u8], source: &str) -> Result<TensorFile> {
    let st = SafeTensors::deserialize(bytes).map_err(st_err(source))?;
    let (_, meta) = SafeTensors::read_metadata(bytes).map_err(st_err(source))?;
    let mut out = TensorFile {
        source: source.to_string(),
        metadata: meta.metadata().clone().unwrap_or_default(),
        ..Default::default()
    };
    for (name, view) in st.iter() {
        let shape = view.shape().to_vec();
        let data = view.data();
        let t = match view.dtype() {
            Dtype::F32 => CompactTensor::from_le_bytes(data, &shape, DType::F32)?.to_f32(),
            Dtype::F16 => CompactTensor::from_le_bytes(data, &shape, DType::F16)?.to_f32(),
            Dtype::BF16 => CompactTensor::from_le_bytes(data, &shape, DType::BF16)?.to_f32(),
            Dtype::F64 => {
                let v: Vec<f32> = data
                    .chunks_exact(8)
                    .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f32)
                    .collect();
                Tensor::from_vec(v, &shape)?
            }
            other => {
                return Err(EngineError::UnsupportedDType {
                    file: source.to_string(),
                    name: name.to_string(),
                    dtype: format!("{other:?}"),
                })
            }
        };
        out.tensors.insert(name.to_string(), t);
    }
    Ok(out)
}

/// Parse safetensors bytes.
pub fn load_safetensors_bytes(bytes: &[u8]) -> Result<TensorFile> {
    parse(bytes, "<bytes>")
}

/// Read a safetensors file.
pub fn load_safetensors(path: impl AsRef<Path>) -> Result<TensorFile> {
    let p = path.as_ref();
    let bytes = std::fs::read(p).map_err(|source| EngineError::Io { path: p.display().to_string(), source })?;
    parse(&bytes, &p.display().to_string())
}

/// Serialise named f32 tensors (stored as f32) with optional metadata.
pub fn save_safetensors_bytes(
    tensors: &[(String, Tensor)],
    metadata: Option<HashMap<String, String>>,
) -> Result<Vec<u8>> {
    save_safetensors_bytes_as(tensors, DType::F32, metadata)
}

/// Serialise named tensors converted to `dtype`.
pub fn save_safetensors_bytes_as(
    tensors: &[(String, Tensor)],
    dtype: DType,
    metadata: Option<HashMap<String, String>>,
) -> Result<Vec<u8>> {
    let compact: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(n, t)| (n.clone(), t.shape().to_vec(), CompactTensor::from_f32(t, dtype).to_le_bytes()))
        .collect();
    let st_dtype = match dtype {
        DType::F32 => Dtype::F32,
        DType::F16 => Dtype::F16,
        DType::BF16 => Dtype::BF16,
    };
    let views: Vec<(String, TensorView<'_>)> = compact
        .iter()
        .map(|(n, s, b)| TensorView::new(st_dtype, s.clone(), b).map(|v| (n.clone(), v)).map_err(st_err("<bytes>")))
        .collect::<Result<_>>()?;
    safetensors::serialize(views, metadata).map_err(st_err("<bytes>"))
}

/// Write named tensors to `path` as `dtype`, atomically (a temporary file in the same folder,
/// synced, then renamed: a crash leaves the old file or the new one, never a torn one).
pub fn save_safetensors(
    path: impl AsRef<Path>,
    tensors: &[(String, Tensor)],
    dtype: DType,
    metadata: Option<HashMap<String, String>>,
) -> Result<()> {
    let p = path.as_ref();
    let bytes = save_safetensors_bytes_as(tensors, dtype, metadata)?;
    zima_core::io::write_atomic(p, &bytes).map_err(|source| EngineError::Io { path: p.display().to_string(), source })
}

impl ParamStore {
    /// Load every parameter's value from `file`, strictly: a missing key, an extra key (unless
    /// `allow_extra`) or a wrong shape is an error naming the tensor. Nothing changes on error.
    pub fn load_from(&mut self, file: &TensorFile, allow_extra: bool) -> Result<()> {
        let mut staged = Vec::with_capacity(self.len());
        for id in self.ids() {
            let name = self.name(id)?;
            let want = self.value(id)?.shape().to_vec();
            let t = file.get_shaped(name, &want)?;
            t.check_finite(name, &format!("loaded from {}", file.source))?;
            staged.push((id, t.clone()));
        }
        if !allow_extra {
            if let Some(extra) = file.tensors.keys().find(|k| self.id(k).is_err()) {
                return Err(EngineError::UnexpectedTensor { file: file.source.clone(), name: extra.clone() });
            }
        }
        for (id, t) in staged {
            self.set_value(id, t)?;
        }
        Ok(())
    }

    /// Save every parameter to `path` as `dtype`.
    pub fn save(&self, path: impl AsRef<Path>, dtype: DType, metadata: Option<HashMap<String, String>>) -> Result<()> {
        save_safetensors(path, &self.named_values(), dtype, metadata)
    }
}
