//! `Array`: a small owned, row-major `f32` n-d array — the currency the core traits exchange.
//!
//! The compute engine (zima-models) has its own device tensors; `Array` is the host-side,
//! dependency-free form that crosses crate boundaries (video frames, latents, text embeddings,
//! K/V caches), so `zima-core` stays light.

use serde::{Deserialize, Serialize};

/// Errors of array construction and reshaping.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ArrayError {
    /// Data length does not match the product of the shape.
    #[error("{what}: shape {shape:?} needs {expected} values, got {got}")]
    Shape {
        /// Which array.
        what: String,
        /// The shape.
        shape: Vec<usize>,
        /// Product of the shape.
        expected: usize,
        /// Data length.
        got: usize,
    },
    /// Shapes of two arrays that must agree do not.
    #[error("{what}: expected shape {expected:?}, got {got:?}")]
    Mismatch {
        /// Which array.
        what: String,
        /// Expected shape.
        expected: Vec<usize>,
        /// Actual shape.
        got: Vec<usize>,
    },
}

/// A row-major `f32` array with a shape.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Array {
    shape: Vec<usize>,
    data: Vec<f32>,
}

impl Array {
    /// From a shape and row-major data; errors when the lengths disagree.
    pub fn new(shape: Vec<usize>, data: Vec<f32>) -> Result<Array, ArrayError> {
        let expected: usize = shape.iter().product();
        if expected != data.len() {
            return Err(ArrayError::Shape { what: "Array::new".into(), shape, expected, got: data.len() });
        }
        Ok(Array { shape, data })
    }

    /// Zeros of a shape.
    pub fn zeros(shape: &[usize]) -> Array {
        Array { shape: shape.to_vec(), data: vec![0.0; shape.iter().product()] }
    }

    /// The shape.
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// Row-major data.
    pub fn data(&self) -> &[f32] {
        &self.data
    }

    /// Row-major data, mutably.
    pub fn data_mut(&mut self) -> &mut [f32] {
        &mut self.data
    }

    /// Consumes the array, returning its data.
    pub fn into_data(self) -> Vec<f32> {
        self.data
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.data.len()
    }

    /// Whether the array has no elements.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// The same data under a new shape with the same element count.
    pub fn reshape(self, shape: &[usize]) -> Result<Array, ArrayError> {
        Array::new(shape.to_vec(), self.data)
    }

    /// Errors unless the shape equals `expected` (`what` names the array in the error).
    pub fn expect_shape(&self, what: &str, expected: &[usize]) -> Result<(), ArrayError> {
        if self.shape == expected {
            Ok(())
        } else {
            Err(ArrayError::Mismatch { what: what.into(), expected: expected.to_vec(), got: self.shape.clone() })
        }
    }

    /// True when every element is finite.
    pub fn all_finite(&self) -> bool {
        self.data.iter().all(|v| v.is_finite())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shapes_are_checked() {
        assert!(Array::new(vec![2, 3], vec![0.0; 5]).is_err());
        let a = Array::new(vec![2, 3], vec![1.0; 6]).expect("ok");
        assert_eq!(a.len(), 6);
        let b = a.clone().reshape(&[3, 2]).expect("reshape");
        assert_eq!(b.shape(), &[3, 2]);
        assert!(a.clone().reshape(&[4]).is_err());
        assert!(a.expect_shape("a", &[2, 3]).is_ok());
        assert!(a.expect_shape("a", &[3, 2]).expect_err("mismatch").to_string().contains("a: expected"));
    }
}
