//! # zima-core — the vocabulary every zima crate speaks
//!
//! - [`slots`]: the unified 100-D state-action layout (docs/design.md §1), [`slots::Mask`].
//! - [`vectors`]: [`StateVec`] and [`ActionChunk`] (H × 100, H = 24 by default).
//! - [`geometry`]: rot6d ⇄ SO(3) (Gram–Schmidt), chunk-relative encoding and its inverse.
//! - [`normalizer`] / [`quantile`]: robust-percentile normalisation fitted in bounded memory.
//! - [`observation`]: camera views with roles, the three-row canvas and its view mask.
//! - Core traits: [`Embodiment`], [`Tokenizer`], [`TextEncoder`], [`WorldModel`],
//!   [`ActionHead`], [`Scheduler`], [`Distiller`] — object-safe, so a config picks them.
//! - [`plugin`] / [`config`]: plugins register named factories; a TOML pipeline config names
//!   the components to build.
//!
//! The crate depends only on nalgebra, serde, serde_json, toml and thiserror, so other Rust
//! robotics projects can reuse it without pulling in the compute engine.
#![warn(missing_docs)]
#![forbid(unsafe_code)]

pub mod array;
pub mod config;
pub mod distill;
pub mod embodiment;
pub mod geometry;
pub mod io;
pub mod model;
pub mod normalizer;
pub mod observation;
pub mod plugin;
pub mod quantile;
pub mod scheduler;
pub mod slots;
pub mod vectors;

pub use array::Array;
pub use config::{ComponentParams, ConfigError, PipelineConfig};
pub use distill::Distiller;
pub use embodiment::{Embodiment, EmbodimentError};
pub use model::{ActionHead, Guidance, ModelError, TextEncoder, Tokenizer, WorldModel};
pub use normalizer::Normalizer;
pub use observation::{CameraRole, Canvas, Observation, Timestamp, ViewMask};
pub use plugin::{Pipeline, Plugin, Registry};
pub use scheduler::Scheduler;
pub use slots::{Mask, Slot, SLOT_DIM};
pub use vectors::{ActionChunk, StateVec, DEFAULT_HORIZON};
