//! `zima run`: a pipeline's policy driving a robot through the asynchronous executor (Slow
//! thread, Fast thread, control clock, safety projection, optional MCAP recording).
//!
//! The robot I/O is a registered `robot` component ([`crate::robot_io`]): `--robot <name>`, or
//! the config's `[robot]` section (`component` and the factory's own keys), else `sim`.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use zima_core::config::{ComponentParams, PipelineConfig};
use zima_core::plugin::{BuildContext, Registry};

use crate::executor::{FastBranch, SlowBranch};
use crate::policy::{PipelinePolicy, SlowOnly};
use crate::robot_io::{RobotIo, RobotSession};

/// `zima run` options.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Pipeline config.
    pub config: PathBuf,
    /// The robot I/O's registered name (`None`: the config's `[robot]`, else `sim`).
    pub robot: Option<String>,
    /// Simulator task (default the first seen task).
    pub task: Option<String>,
    /// Simulator scene seed.
    pub seed: u64,
    /// Executor rates, prefix (its seed is the policy's).
    pub control_hz: f64,
    /// Slow refresh rate.
    pub slow_hz: f64,
    /// Committed prefix (ticks).
    pub prefix: usize,
    /// Wall-time limit (s).
    pub seconds: f64,
    /// How long to wait for the robot's first state (s).
    pub wait_s: f64,
    /// Record to this MCAP file.
    pub record: Option<PathBuf>,
    /// The Slow-only baseline instead of Slow+Fast.
    pub slow_only: bool,
}

fn branches(policy: &Arc<PipelinePolicy>, slow_only: bool) -> (Option<Arc<dyn SlowBranch>>, Arc<dyn FastBranch>) {
    if slow_only {
        (None, Arc::new(SlowOnly(policy.clone())))
    } else {
        (Some(policy.clone()), policy.clone())
    }
}

/// The `[robot]` parameters of a run: the config's section when it names `robot` (or no name
/// is given), else a section holding only `component = robot` (default `sim`).
pub fn robot_params(cfg: &PipelineConfig, robot: Option<&str>) -> anyhow::Result<ComponentParams> {
    if let Some(p) = cfg.section("robot") {
        if robot.is_none() || robot == Some(p.component()?) {
            return Ok(p);
        }
    }
    let mut t = toml::Table::new();
    t.insert("component".into(), robot.unwrap_or("sim").into());
    Ok(ComponentParams::new(&cfg.file, "robot", t))
}

/// Runs the policy of `opts.config` on the chosen robot; returns the JSON summary.
pub fn run(registry: &Registry, opts: &RunOptions) -> anyhow::Result<serde_json::Value> {
    let policy = Arc::new(PipelinePolicy::from_config(registry, &opts.config)?);
    let emb = policy.parts().embodiment.as_deref().context("the config has no embodiment")?;
    let cfg = PipelineConfig::from_file(&opts.config)?;
    let params = robot_params(&cfg, opts.robot.as_deref())?;
    let ctx = BuildContext { embodiment: Some(emb), ..BuildContext::default() };
    let io = registry.build::<dyn RobotIo>(&params, &ctx)?;
    let (slow, fast) = branches(&policy, opts.slow_only);
    let session = RobotSession {
        config: &cfg,
        embodiment: emb,
        slow,
        fast,
        executor: policy.settings().executor(opts.control_hz, opts.slow_hz, opts.prefix),
        task: opts.task.clone(),
        seed: opts.seed,
        seconds: opts.seconds,
        wait_s: opts.wait_s,
        record: opts.record.clone(),
    };
    Ok(io.run(session)?)
}
