//! Storage dtypes: weights may be kept as bf16/f16 (via `half`) and are widened to f32 for compute.

use half::{bf16, f16};

use super::error::{shape_err, Result};
use super::tensor::{numel_of, Tensor};

/// A storage element type.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DType {
    /// 32-bit float.
    F32,
    /// IEEE half.
    F16,
    /// bfloat16.
    BF16,
}

/// A tensor stored compactly (bf16/f16 weights); convert with [`CompactTensor::to_f32`].
#[derive(Clone, Debug)]
pub struct CompactTensor {
    shape: Vec<usize>,
    data: CompactData,
}

#[derive(Clone, Debug)]
enum CompactData {
    F32(Vec<f32>),
    F16(Vec<f16>),
    BF16(Vec<bf16>),
}

impl CompactTensor {
    /// Round `t` to `dtype`.
    pub fn from_f32(t: &Tensor, dtype: DType) -> Self {
        let v = t.to_vec();
        let data = match dtype {
            DType::F32 => CompactData::F32(v),
            DType::F16 => CompactData::F16(v.iter().map(|x| f16::from_f32(*x)).collect()),
            DType::BF16 => CompactData::BF16(v.iter().map(|x| bf16::from_f32(*x)).collect()),
        };
        Self { shape: t.shape().to_vec(), data }
    }

    /// From raw little-endian bytes of `dtype`.
    pub fn from_le_bytes(bytes: &[u8], shape: &[usize], dtype: DType) -> Result<Self> {
        let n = numel_of(shape);
        let width = match dtype {
            DType::F32 => 4,
            _ => 2,
        };
        if bytes.len() != n * width {
            return Err(shape_err(
                "CompactTensor::from_le_bytes",
                "bytes",
                format!("{} bytes for {shape:?}", n * width),
                &[bytes.len()],
            ));
        }
        let data = match dtype {
            DType::F32 => {
                CompactData::F32(bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
            }
            DType::F16 => CompactData::F16(bytes.chunks_exact(2).map(|c| f16::from_le_bytes([c[0], c[1]])).collect()),
            DType::BF16 => {
                CompactData::BF16(bytes.chunks_exact(2).map(|c| bf16::from_le_bytes([c[0], c[1]])).collect())
            }
        };
        Ok(Self { shape: shape.to_vec(), data })
    }

    /// The storage dtype.
    pub fn dtype(&self) -> DType {
        match self.data {
            CompactData::F32(_) => DType::F32,
            CompactData::F16(_) => DType::F16,
            CompactData::BF16(_) => DType::BF16,
        }
    }

    /// The shape.
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// Bytes used by the elements.
    pub fn nbytes(&self) -> usize {
        match &self.data {
            CompactData::F32(v) => v.len() * 4,
            CompactData::F16(v) => v.len() * 2,
            CompactData::BF16(v) => v.len() * 2,
        }
    }

    /// Little-endian bytes.
    pub fn to_le_bytes(&self) -> Vec<u8> {
        match &self.data {
            CompactData::F32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            CompactData::F16(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            CompactData::BF16(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        }
    }

    /// Widen to an f32 tensor.
    pub fn to_f32(&self) -> Tensor {
        let v: Vec<f32> = match &self.data {
            CompactData::F32(v) => v.clone(),
            CompactData::F16(v) => v.iter().map(|x| x.to_f32()).collect(),
            CompactData::BF16(v) => v.iter().map(|x| x.to_f32()).collect(),
        };
        Tensor::from_parts(v, &self.shape, None)
    }
}
