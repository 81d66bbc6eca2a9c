//! # zima-runtime
//!
//! The program that runs a policy: the plugin registry of everything built in
//! ([`builtin_registry`]), pipelines from config files, and the `zima` command-line tool
//! (`src/bin/zima.rs`, subcommands in [`cli`]).
//!
//! * [`executor`] — the asynchronous Slow/Fast executor with real-time chunking;
//! * [`safety`] / [`qp`] — the QP safety projection;
//! * [`policy`] — a whole pipeline as one policy (images + state + prompt → native actions);
//! * [`server`] — the openpi-protocol websocket policy server (`zima serve`);
//! * [`recorder`] — MCAP recording; `ros2` (feature) — the ROS 2 bridge;
//! * [`sim`] / [`datagen`] — the built-in simulator as a robot, expert data generation;
//! * [`error`] — [`error::RuntimeError`], what robots, policy branches and the executor return;
//! * [`closed_loop`] — policy episodes on the simulator through the executor (`zima run`).
#![warn(missing_docs)]

pub mod cli;
pub mod closed_loop;
pub mod datagen;
pub mod error;
pub mod executor;
pub mod policy;
pub mod qp;
pub mod recorder;
#[cfg(feature = "ros2")]
pub mod ros2;
pub mod safety;
pub mod server;
pub mod sim;

use zima_core::plugin::{Plugin, Registry, RegistryError};

/// Every plugin compiled into this build, in no particular order (the registry orders them by
/// their declared dependencies). The SO-100 and Meta-World Sawyer plugin crates are linked the
/// way a third party links its own robot crate into its binary.
pub fn builtin_plugins() -> Vec<Box<dyn Plugin>> {
    vec![
        Box::new(zima_embodiments::BuiltinEmbodiments),
        Box::new(zima_models::schedulers::SchedulersPlugin),
        Box::new(zima_models::plugin::ModelsPlugin),
        Box::new(zima_robot_so100::So100Plugin),
        Box::new(zima_robot_sawyer::SawyerPlugin),
    ]
}

/// A registry holding every built-in plugin.
pub fn builtin_registry() -> Result<Registry, RegistryError> {
    Registry::with_plugins(builtin_plugins())
}
