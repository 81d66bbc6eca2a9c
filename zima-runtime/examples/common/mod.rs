//! What the tabletop reference policies (`privileged_bc`, `pixel_bc`) share: the scripted
//! expert's recordings, their chunk labels and the closed loop that runs a chunk policy without
//! the executor.
#![allow(dead_code)]

use zima_sim_tabletop::tasks::TaskSpec;
use zima_sim_tabletop::{Expert, SimConfig, TabletopSim};

/// Commands per chunk: the expert's next 16.
pub const AHEAD: usize = 16;
/// Arm joints; a command is the joints and the gripper.
pub const DOF: usize = 7;

/// Records the scripted expert on `task`/`seed` until `AHEAD` steps after its success; calls
/// `frame` with the simulator before every step. Returns the commands (an error if the expert
/// fails).
pub fn record_expert(
    task: &TaskSpec,
    seed: u64,
    config: SimConfig,
    mut frame: impl FnMut(&TabletopSim) -> anyhow::Result<()>,
) -> anyhow::Result<Vec<Vec<f64>>> {
    let mut sim = TabletopSim::new(config)?;
    sim.reset(task, seed);
    let mut expert = Expert::new();
    let mut cmds = vec![];
    let mut after = None;
    for _ in 0..task.max_steps + AHEAD {
        frame(&sim)?;
        let c = expert.act(&sim)?;
        sim.step(&c)?;
        cmds.push(c);
        if sim.success() && after.is_none() {
            after = Some(cmds.len() + AHEAD);
        }
        if after.is_some_and(|a| cmds.len() >= a) {
            return Ok(cmds);
        }
    }
    anyhow::bail!("{} seed {seed}: the expert failed", task.name)
}

/// The label of a state: the next `AHEAD` commands (joint deltas from `q`, gripper absolute);
/// past the end the last command holds.
pub fn label(q: &[f64], cmds: &[Vec<f64>]) -> Vec<f32> {
    let mut y = Vec::with_capacity(AHEAD * (DOF + 1));
    for k in 0..AHEAD {
        let c = &cmds[k.min(cmds.len() - 1)];
        y.extend((0..DOF).map(|j| (c[j] - q[j]) as f32));
        y.push(c[DOF] as f32);
    }
    y
}

/// Runs a chunk policy on `task`/`seed`: every `replan` ticks `policy` maps the simulator to a
/// chunk in the label's layout, whose first `replan` commands are applied (joints clamped to
/// their limits, the gripper to [0, 1]). Returns success, the goal distance and the simulator
/// at each replanning tick.
pub fn rollout(
    task: &TaskSpec,
    seed: u64,
    config: SimConfig,
    replan: usize,
    mut policy: impl FnMut(&TabletopSim) -> anyhow::Result<Vec<f32>>,
) -> anyhow::Result<(bool, f64, Vec<TabletopSim>)> {
    let mut sim = TabletopSim::new(config)?;
    sim.reset(task, seed);
    let limits: Vec<(f64, f64)> = sim.arm().limits().iter().map(|l| (l.lower, l.upper)).collect();
    let mut visited = vec![];
    let mut t = 0;
    while t < task.max_steps {
        visited.push(sim.clone());
        let q = sim.state();
        let y = policy(&sim)?;
        anyhow::ensure!(y.len() >= replan * (DOF + 1), "a chunk of {} values", y.len());
        for k in 0..replan {
            let mut c: Vec<f64> = (0..DOF).map(|j| q[j] + y[k * (DOF + 1) + j] as f64).collect();
            c.push((y[k * (DOF + 1) + DOF] as f64).clamp(0.0, 1.0));
            for (v, (lo, hi)) in c.iter_mut().zip(&limits) {
                *v = v.clamp(*lo, *hi);
            }
            sim.step(&c)?;
            t += 1;
            if sim.success() {
                return Ok((true, sim.goal_distance(), visited));
            }
        }
    }
    Ok((false, sim.goal_distance(), visited))
}

/// Runs `episode(task index, task, seed)` on `seeds` of every task of `split` and prints one
/// JSON line: `extra`'s keys, the task-macro success, the 95% Wilson interval, the mean goal
/// distance and per-task counts.
pub fn evaluate(
    split: &[TaskSpec],
    seeds: std::ops::Range<u64>,
    extra: serde_json::Value,
    mut episode: impl FnMut(usize, &TaskSpec, u64) -> anyhow::Result<(bool, f64)>,
) -> anyhow::Result<()> {
    let mut per_task = serde_json::Map::new();
    let (mut wins, mut eps, mut dist, mut macro_sum) = (0, 0, 0.0, 0.0);
    let per = seeds.clone().count();
    for (id, task) in split.iter().enumerate() {
        let mut k = 0;
        for seed in seeds.clone() {
            let (ok, d) = episode(id, task, seed)?;
            k += ok as usize;
            dist += d;
            eps += 1;
        }
        wins += k;
        macro_sum += k as f64 / per as f64;
        per_task.insert(task.name.clone(), serde_json::json!([k, per]));
    }
    let mut out = match extra {
        serde_json::Value::Object(m) => m,
        _ => serde_json::Map::new(),
    };
    out.insert("seen_task_macro".into(), serde_json::json!(macro_sum / split.len() as f64));
    out.insert("ci95".into(), serde_json::json!(zima_runtime::closed_loop::wilson95(wins, eps)));
    out.insert("mean_goal_distance_m".into(), serde_json::json!(dist / eps as f64));
    out.insert("tasks".into(), serde_json::Value::Object(per_task));
    println!("{}", serde_json::Value::Object(out));
    Ok(())
}
