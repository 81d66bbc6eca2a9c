//! Compute engine and models.
#![warn(missing_docs)]

pub mod config;
pub mod engine;
pub mod models;
pub mod plugin;
pub mod schedulers;
pub mod sequence;
pub mod text;
pub mod tokenizers;
