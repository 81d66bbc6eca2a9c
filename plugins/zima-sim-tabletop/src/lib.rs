//! # zima-sim-tabletop — a deterministic tabletop simulator
//!
//! An environment / robot-I/O plugin that the runtime drives like a real robot: the built-in
//! `franka_droid` embodiment (Panda URDF, FK and limits from `zima-embodiments`) on a table with
//! cubes, cylinders, goal discs, an open box and a drawer cabinet; simple documented contact
//! rules instead of a physics engine ([`world`]); joint-position control at the embodiment's
//! rate ([`robot`]); a hand-written software rasteriser producing two exterior views and a wrist
//! view ([`render`]); language tasks with success checks, scripted experts and seen / unseen
//! splits ([`tasks`], [`expert`]).
//!
//! ```
//! use zima_sim_tabletop::{tasks, Expert, SimConfig, TabletopSim};
//! let mut sim = TabletopSim::new(SimConfig::default()).unwrap();
//! let task = &tasks::seen()[0];
//! sim.reset(task, 7);
//! let obs = sim.observe().unwrap();
//! assert_eq!(obs.views.len(), 3);
//! assert_eq!(obs.state.len(), 8);
//! let mut expert = Expert::new();
//! let mut info = sim.step(&expert.act(&sim).unwrap()).unwrap();
//! while !info.done {
//!     info = sim.step(&expert.act(&sim).unwrap()).unwrap();
//! }
//! assert!(info.success);
//! ```
//!
//! The runtime's `Robot` trait (`observe` / `command`) maps onto [`TabletopSim::observe`] and
//! [`TabletopSim::command`]; this crate does not depend on `zima-runtime`.
#![warn(missing_docs)]
#![forbid(unsafe_code)]

pub mod error;
pub mod expert;
pub mod render;
pub mod robot;
pub mod sim;
pub mod tasks;
pub mod world;

pub use error::SimError;
pub use expert::{run_episode, EpisodeOutcome, Expert};
pub use render::{Perturbations, Visuals};
pub use sim::{SimConfig, SimObservation, StepInfo, TabletopSim};
pub use tasks::{TaskKind, TaskSpec};

use zima_core::plugin::{Plugin, Registry, RegistryError};

/// The simulator as a plugin (name `tabletop-sim`).
///
/// The core registry has no role for environments, so `build` registers nothing; the plugin
/// exists so a pipeline can list the simulator among its plugins, and the runtime constructs a
/// [`TabletopSim`] directly as its robot I/O (closed-loop evaluation, dataset generation). It
/// depends on the `builtin-embodiments` plugin, whose `franka_droid` it simulates.
pub struct TabletopPlugin;

impl Plugin for TabletopPlugin {
    fn name(&self) -> &str {
        "tabletop-sim"
    }

    fn dependencies(&self) -> Vec<String> {
        vec!["builtin-embodiments".into()]
    }

    fn build(&self, _registry: &mut Registry) -> Result<(), RegistryError> {
        Ok(())
    }
}
