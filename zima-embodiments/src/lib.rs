//! # zima-embodiments — robots from URDFs
//!
//! A user adds a robot by pointing at its URDF and writing a short mapping file:
//!
//! - [`descriptor`]: urdf-rs → a validated kinematic tree ([`RobotDescriptor`]); malformed URDFs
//!   give a typed [`EmbodimentsError`] naming the joint or link, never a panic.
//! - [`mapping`]: the automatic slot proposal (arms, grippers, hands, torso, base) plus a TOML
//!   override file ([`Mapping`]) → [`SlotMapping`]: which of the 100 coordinates are active and
//!   why.
//! - [`kinematics`]: FK, geometric Jacobian and damped-least-squares IK per chain
//!   ([`Chain`]); tolerances in its docs.
//! - [`urdf_embodiment`]: [`UrdfEmbodiment`], the `zima_core` [`Embodiment`](zima_core::Embodiment)
//!   (native ⇄ unified 100-D, chunk-relative actions, limits for the safety projection).
//! - [`builtin`]: [`BuiltinEmbodiments`], the plugin registering `franka_droid`, `franka_dual`,
//!   `mobile_bimanual`, `fetch`, `allegro_right`; [`builtin::register_urdf_embodiment`] is what a
//!   third-party robot crate calls.
//! - [`conformance`]: the suite every embodiment runs.
//! - [`report`]: the JSON behind `zima embodiment fk` / `zima embodiment inspect`
//!   ([`fk_report`], [`inspect_report`]).
//! - [`fuzzing`]: the URDF fuzz body and mutator.
//!
//! ```
//! use zima_core::Embodiment;
//! let droid = zima_embodiments::builtin::builtin("franka_droid").unwrap();
//! assert_eq!(droid.mask().count(), 17);
//! ```
#![warn(missing_docs)]
#![forbid(unsafe_code)]

pub mod builtin;
pub mod conformance;
pub mod descriptor;
pub mod error;
pub mod fuzzing;
pub mod kinematics;
pub mod mapping;
pub mod report;
pub mod urdf_embodiment;
mod xmlscan;

pub use builtin::BuiltinEmbodiments;
pub use descriptor::RobotDescriptor;
pub use error::EmbodimentsError;
pub use kinematics::Chain;
pub use mapping::{Mapping, SlotMapping};
pub use report::{fk_report, inspect_report};
pub use urdf_embodiment::UrdfEmbodiment;
