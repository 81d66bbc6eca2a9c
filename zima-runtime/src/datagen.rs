//! Expert demonstrations from the built-in tabletop simulator, recorded as MCAP episodes with
//! the topics the dataset reader expects (`zima_train::data`): `/joint_states`,
//! `/<camera>/image_raw` for `exterior_1`, `exterior_2`, `wrist` (camera names are role names,
//! so the reader assigns canvas rows without a mapping), `/instruction`, `/action`
//! (`Float64MultiArray`: the joint-position command of that step) and `/episode` markers.
//! One file per task, one episode per seed; written atomically. After the task first succeeds
//! the expert goes on for [`POST_SUCCESS_STEPS`] more steps (it finishes its plan and holds
//! still), so the data also shows what to do once the goal is reached — without them every
//! clip ends in motion and a policy learns never to stop.

use std::path::{Path, PathBuf};
use zima_core::embodiment::Embodiment;

use crate::error::RuntimeError;
use zima_sim_tabletop::{Expert, SimConfig, TabletopSim, TaskSpec};
use zima_train::data::ros2::{Float64MultiArray, Header, JointState, RosString, Time};
use zima_train::data::{EpisodeWriter, WriterOptions};

/// What a generation run produced.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct DatagenReport {
    /// Files written.
    pub files: Vec<PathBuf>,
    /// Episodes recorded.
    pub episodes: usize,
    /// Episodes whose expert succeeded (the others are recorded too, marked in the log).
    pub successes: usize,
    /// Control steps recorded.
    pub steps: usize,
}

/// Control steps recorded after an episode's first success (one 16-step clip chunk).
pub const POST_SUCCESS_STEPS: usize = 16;

/// Records `seeds` expert episodes of every task in `tasks` under `out`.
pub fn generate(
    tasks: &[TaskSpec],
    seeds: std::ops::Range<u64>,
    out: &Path,
    config: SimConfig,
) -> Result<DatagenReport, RuntimeError> {
    record(tasks, seeds, out, config, true)
}

/// A video-only set for stage I: the same scripted motions recorded as camera frames and the
/// instruction only (no joint states, no actions — like egocentric human video), one MCAP file
/// per task named `video__<task>.mcap`.
pub fn generate_video_only(
    tasks: &[TaskSpec],
    seeds: std::ops::Range<u64>,
    out: &Path,
    config: SimConfig,
) -> Result<DatagenReport, RuntimeError> {
    record(tasks, seeds, out, config, false)
}

fn record(
    tasks: &[TaskSpec],
    seeds: std::ops::Range<u64>,
    out: &Path,
    config: SimConfig,
    robot: bool,
) -> Result<DatagenReport, RuntimeError> {
    std::fs::create_dir_all(out).map_err(|e| RuntimeError::io(format!("creating {}", out.display()), e))?;
    let mut sim = TabletopSim::new(config)?;
    let mut report = DatagenReport { files: vec![], episodes: 0, successes: 0, steps: 0 };
    let names: Vec<String> = sim.arm().embodiment().state_names();
    let period_ns = (1e9 / sim.arm().embodiment().control_rate_hz()) as u64;
    for task in tasks {
        let prefix = if robot { "" } else { "video__" };
        let path = out.join(format!("{prefix}{}.mcap", task.name.replace('/', "__")));
        let mut w = EpisodeWriter::create(&path, "/episode", WriterOptions::default())?;
        let mut t = 0u64;
        for seed in seeds.clone() {
            sim.reset(task, seed);
            let mut expert = Expert::new();
            w.begin_episode(&format!("{}#{seed}", task.name), "franka_droid", t)?;
            let mut instruction_written = false;
            let limit = task.max_steps;
            let mut succeeded_at: Option<usize> = None;
            for step in 0..limit + POST_SUCCESS_STEPS {
                let obs = sim.observe()?;
                let stamp = Header { stamp: Time::from_nanos(t), frame_id: String::new() };
                if robot {
                    w.write(
                        "/joint_states",
                        t,
                        &JointState {
                            header: stamp,
                            name: names.clone(),
                            position: obs.state.clone(),
                            velocity: vec![],
                            effort: vec![],
                        },
                    )?;
                }
                for v in &obs.views {
                    w.write_rgb_image(&format!("/{}/image_raw", v.name), t, &v.name, &v.image)?;
                }
                if !instruction_written {
                    w.write("/instruction", t, &RosString { data: obs.instruction.clone() })?;
                    instruction_written = true;
                }
                let action = expert.act(&sim)?;
                if robot {
                    w.write("/action", t, &Float64MultiArray { data: action.clone(), ..Default::default() })?;
                }
                let info = sim.step(&action)?;
                report.steps += 1;
                t += period_ns;
                if info.success && succeeded_at.is_none() {
                    succeeded_at = Some(step);
                }
                let stop = match succeeded_at {
                    Some(at) => step >= at + POST_SUCCESS_STEPS,
                    None => step + 1 >= limit,
                };
                if stop {
                    break;
                }
            }
            report.episodes += 1;
            if succeeded_at.is_some() {
                report.successes += 1;
            }
            w.end_episode(t)?;
            t += period_ns;
        }
        report.files.push(w.finish()?);
    }
    Ok(report)
}
