//! # zima-runtime
//!
//! The program that runs a policy: the core plugins ([`core_plugins`]), pipelines from config
//! files, and the `zima` command line over any plugin set ([`cli::app::main`]; subcommands in
//! [`cli`]). The library names no robot crate: the default binary (`src/bin/zima.rs`) adds
//! those of `plugins/`, and a robot crate can ship its own binary in a few lines.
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
pub mod robot_io;
#[cfg(feature = "ros2")]
pub mod ros2;
pub mod safety;
pub mod server;
pub mod sim;

use zima_core::plugin::{Plugin, Registry, RegistryError};

/// The plugins every zima binary starts from, in no particular order (the registry orders them
/// by their declared dependencies): the built-in embodiments, the schedulers, the models, their
/// trainers (role `trainer`) and the built-in robot I/O (`sim`, `ros2`). A
/// binary adds its robot crates' plugins to these ([`cli::app::main`]; the default `zima`
/// adds the SO-100 and Meta-World Sawyer crates).
pub fn core_plugins() -> Vec<Box<dyn Plugin>> {
    vec![
        Box::new(zima_embodiments::BuiltinEmbodiments),
        Box::new(zima_models::schedulers::SchedulersPlugin),
        Box::new(zima_models::plugin::ModelsPlugin),
        Box::new(zima_train::train::TrainersPlugin),
        Box::new(robot_io::RobotIoPlugin),
    ]
}

/// A registry holding the [`core_plugins`].
pub fn core_registry() -> Result<Registry, RegistryError> {
    Registry::with_plugins(core_plugins())
}
