//! Compute engine and models.
#![warn(missing_docs)]

pub mod engine;
