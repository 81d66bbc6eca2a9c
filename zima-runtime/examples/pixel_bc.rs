//! Reference: how far a plain pixel behaviour-cloning policy gets on the tabletop.
//!
//! The yardstick for the tabletop's trained heads that shares nothing with them but the
//! simulator and the scripted demonstrations: a CNN in PyTorch (`pixel_bc.py` beside this file)
//! trained by regression on the rendered views and the task id to the expert's next 16 commands
//! (joint deltas from the current joints, the gripper absolute), as the state-based reference
//! (`privileged_bc`) is.
//!
//! * `cargo run --release -p zima-runtime --example pixel_bc -- dump <scenes per task> <out>`
//!   records the scripted expert on seeds `0..scenes` of every seen task (as `zima demo`
//!   records them) and writes every control step as one fixed-size record: the task id (u8),
//!   the state (8 × f32: joints, finger), the label (16 × 8 × f32) and the three 64×64 RGB views
//!   (`exterior_1`, `exterior_2`, `wrist`; u8), after a header of five little-endian u32
//!   (`b"ZPBC"`, tasks, view size, commands ahead, command width).
//! * `… -- eval <replan ticks> <first seed> <program> [args…]` runs the policy closed loop on 10
//!   scenes of every seen task (seeds `first..first + 10`; 1000 for new scenes): `program` is started once and answers, for every
//!   request on its stdin (a record without its label), the 16 × 8 f32 of a chunk on its stdout;
//!   a new chunk every `replan` ticks, no executor. It prints one JSON line (task-macro success,
//!   the 95% Wilson interval, the mean goal distance, per-task counts).
#![allow(missing_docs)]
use anyhow::{bail, ensure, Context};
use std::io::{BufWriter, Read, Write};
use std::process::{Command, Stdio};
use std::time::Instant;
use zima_sim_tabletop::tasks::{self, TaskSpec};
use zima_sim_tabletop::{Expert, SimConfig, TabletopSim};

const AHEAD: usize = 16;
const WIDTH: usize = 8;
const VIEW: usize = 64;

fn input(sim: &TabletopSim, task: usize, out: &mut Vec<u8>) {
    out.push(task as u8);
    for v in sim.state() {
        out.extend((v as f32).to_le_bytes());
    }
}

fn views(sim: &TabletopSim, out: &mut Vec<u8>) -> anyhow::Result<()> {
    for v in sim.render_views()? {
        ensure!(v.image.width == VIEW && v.image.height == VIEW, "views are {}x{}", v.image.width, v.image.height);
        out.extend(&v.image.data);
    }
    Ok(())
}

fn label(q: &[f64], cmds: &[Vec<f64>], out: &mut Vec<u8>) {
    for k in 0..AHEAD {
        let c = &cmds[k.min(cmds.len() - 1)];
        for j in 0..WIDTH - 1 {
            out.extend(((c[j] - q[j]) as f32).to_le_bytes());
        }
        out.extend((c[WIDTH - 1] as f32).to_le_bytes());
    }
}

fn config() -> SimConfig {
    SimConfig { width: VIEW, height: VIEW, ..SimConfig::default() }
}

fn dump(scenes: u64, path: &str) -> anyhow::Result<()> {
    let seen = tasks::seen();
    let mut w = BufWriter::new(std::fs::File::create(path).with_context(|| path.to_string())?);
    for v in [u32::from_le_bytes(*b"ZPBC"), seen.len() as u32, VIEW as u32, AHEAD as u32, WIDTH as u32] {
        w.write_all(&v.to_le_bytes())?;
    }
    let (t0, mut records) = (Instant::now(), 0usize);
    for (id, task) in seen.iter().enumerate() {
        for seed in 0..scenes {
            let mut sim = TabletopSim::new(config())?;
            sim.reset(task, seed);
            let mut expert = Expert::new();
            let (mut frames, mut cmds) = (vec![], vec![]);
            let mut after = None;
            for _ in 0..task.max_steps + AHEAD {
                let (mut x, mut v) = (vec![], vec![]);
                input(&sim, id, &mut x);
                views(&sim, &mut v)?;
                frames.push((x, v, sim.state()));
                let c = expert.act(&sim)?;
                sim.step(&c)?;
                cmds.push(c);
                if sim.success() && after.is_none() {
                    after = Some(cmds.len() + AHEAD);
                }
                if after.is_some_and(|a| cmds.len() >= a) {
                    break;
                }
            }
            ensure!(after.is_some(), "{} seed {seed}: the expert failed", task.name);
            for (i, (x, v, q)) in frames.iter().enumerate() {
                let mut y = vec![];
                label(q, &cmds[i..], &mut y);
                w.write_all(x)?;
                w.write_all(&y)?;
                w.write_all(v)?;
                records += 1;
            }
        }
    }
    w.flush()?;
    eprintln!(
        "{records} records from {} episodes in {:.1} s",
        scenes as usize * seen.len(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

struct Policy {
    child: std::process::Child,
    stdin: std::process::ChildStdin,
    stdout: std::process::ChildStdout,
}

impl Policy {
    fn chunk(&mut self, sim: &TabletopSim, task: usize) -> anyhow::Result<Vec<f32>> {
        let mut req = vec![];
        input(sim, task, &mut req);
        views(sim, &mut req)?;
        self.stdin.write_all(&req)?;
        self.stdin.flush()?;
        let mut buf = vec![0u8; AHEAD * WIDTH * 4];
        self.stdout.read_exact(&mut buf).context("the policy program stopped answering")?;
        let y: Vec<f32> = buf.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
        ensure!(y.iter().all(|v| v.is_finite()), "the policy answered a non-finite chunk");
        Ok(y)
    }
}

fn rollout(p: &mut Policy, task: &TaskSpec, id: usize, seed: u64, replan: usize) -> anyhow::Result<(bool, f64)> {
    let mut sim = TabletopSim::new(config())?;
    sim.reset(task, seed);
    let limits: Vec<(f64, f64)> = sim.arm().limits().iter().map(|l| (l.lower, l.upper)).collect();
    let mut t = 0;
    while t < task.max_steps {
        let q = sim.state();
        let y = p.chunk(&sim, id)?;
        for k in 0..replan {
            let mut c: Vec<f64> = (0..WIDTH - 1).map(|j| q[j] + y[k * WIDTH + j] as f64).collect();
            c.push((y[k * WIDTH + WIDTH - 1] as f64).clamp(0.0, 1.0));
            for (v, (lo, hi)) in c.iter_mut().zip(&limits) {
                *v = v.clamp(*lo, *hi);
            }
            sim.step(&c)?;
            t += 1;
            if sim.success() {
                return Ok((true, sim.goal_distance()));
            }
        }
    }
    Ok((false, sim.goal_distance()))
}

fn eval(replan: usize, first: u64, program: &[String]) -> anyhow::Result<()> {
    let (prog, args) = program.split_first().context("eval needs a policy program")?;
    let mut child =
        Command::new(prog).args(args).stdin(Stdio::piped()).stdout(Stdio::piped()).spawn().context("policy program")?;
    let stdin = child.stdin.take().context("stdin")?;
    let stdout = child.stdout.take().context("stdout")?;
    let mut p = Policy { child, stdin, stdout };
    let seen = tasks::seen();
    let mut per_task = serde_json::Map::new();
    let (mut wins, mut eps, mut dist, mut macro_sum) = (0, 0, 0.0, 0.0);
    let t0 = Instant::now();
    for (id, task) in seen.iter().enumerate() {
        let mut k = 0;
        for seed in first..first + 10 {
            let (ok, d) = rollout(&mut p, task, id, seed, replan)?;
            k += ok as usize;
            dist += d;
            eps += 1;
        }
        wins += k;
        macro_sum += k as f64 / 10.0;
        per_task.insert(task.name.clone(), serde_json::json!([k, 10]));
    }
    drop(p.stdin);
    let _ = p.child.wait();
    println!(
        "{}",
        serde_json::json!({
            "replan_ticks": replan, "first_seed": first, "seen_task_macro": macro_sum / seen.len() as f64,
            "ci95": zima_runtime::closed_loop::wilson95(wins, eps), "mean_goal_distance_m": dist / eps as f64,
            "eval_seconds": t0.elapsed().as_secs_f64(), "tasks": per_task,
        })
    );
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match args.first().map(String::as_str) {
        Some("dump") if args.len() == 3 => dump(args[1].parse().context("scenes")?, &args[2]),
        Some("eval") if args.len() >= 4 => {
            eval(args[1].parse::<usize>().context("replan")?.clamp(1, AHEAD), args[2].parse().context("first seed")?, &args[3..])
        }
        _ => bail!("usage: pixel_bc dump <scenes per task> <out> | pixel_bc eval <replan ticks> <first seed> <program> [args…]"),
    }
}
