//! The SO-100 crate's own `zima`: the runtime's whole command line over the core plugins and
//! this crate's `so100` embodiment — all a robot crate needs to ship a binary. Build it with
//! `cargo build --release -p zima-robot-so100 --example zima-so100`; it runs every `zima`
//! command (`zima-so100 plugins`, `check`, `train`, `serve`, `run`, …).

use std::process::ExitCode;

fn main() -> ExitCode {
    let mut plugins = zima_runtime::core_plugins();
    plugins.push(Box::new(zima_robot_so100::So100Plugin));
    zima_runtime::cli::app::main(plugins)
}
