//! Subcommands of the `zima` binary. Each returns `anyhow::Result<serde_json::Value>` or prints
//! its own output; `main` turns errors into one line on stderr and a non-zero exit code.

pub mod demo;
pub mod pipeline;
