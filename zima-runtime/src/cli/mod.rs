//! Subcommands of the `zima` binary. Each returns `anyhow::Result<serde_json::Value>` or prints
//! its own output; `main` turns errors into one line on stderr and a non-zero exit code.

pub mod app;
pub mod demo;
pub mod eval;
pub mod pipeline;
pub mod replay;
pub mod run;
pub mod train;

/// Prints one line to stdout; a closed pipe (e.g. `zima … | head`) ends the process quietly
/// instead of panicking.
pub fn print_line(line: &str) {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    if writeln!(out, "{line}").and_then(|_| out.flush()).is_err() {
        std::process::exit(0);
    }
}

/// `print_line` with `format!` arguments.
#[macro_export]
macro_rules! say {
    ($($arg:tt)*) => { $crate::cli::print_line(&format!($($arg)*)) };
}
