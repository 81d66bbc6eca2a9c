//! Compute engine and models.
#![warn(missing_docs)]

pub mod engine;
pub mod config;
pub mod sequence;
pub mod schedulers;
pub mod models;
pub mod tokenizers;
pub mod text;
pub mod plugin;
