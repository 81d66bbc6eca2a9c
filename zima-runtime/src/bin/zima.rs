//! `zima` — one binary for everything: data, training, evaluation, serving, robots.
//!
//! The default binary: the runtime's command line ([`zima_runtime::cli::app`]) over this
//! repository's plugin group. Run `zima --help` or `zima <command> --help` for what each
//! command does.

use std::process::ExitCode;
use zima_core::plugin::Plugin;

/// The default binary's plugins: the runtime's core (embodiments, schedulers, models) and the
/// robot crates of `plugins/` — the SO-100 arm and Meta-World's Sawyer — linked the way a third
/// party links its own robot crate into its own binary.
fn plugins() -> Vec<Box<dyn Plugin>> {
    let mut p = zima_runtime::core_plugins();
    p.push(Box::new(zima_robot_so100::So100Plugin));
    p.push(Box::new(zima_robot_sawyer::SawyerPlugin));
    p
}

fn main() -> ExitCode {
    zima_runtime::cli::app::main(plugins())
}
