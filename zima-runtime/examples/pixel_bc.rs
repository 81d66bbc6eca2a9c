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
mod common;

use anyhow::{bail, ensure, Context};
use common::{label, record_expert, rollout, AHEAD, DOF};
use std::io::{BufWriter, Read, Write};
use std::process::{Command, Stdio};
use std::time::Instant;
use zima_sim_tabletop::tasks;
use zima_sim_tabletop::{SimConfig, TabletopSim};

const WIDTH: usize = DOF + 1;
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
            let mut frames = vec![];
            let cmds = record_expert(task, seed, config(), |sim| {
                let (mut x, mut v) = (vec![], vec![]);
                input(sim, id, &mut x);
                views(sim, &mut v)?;
                frames.push((x, v, sim.state()));
                Ok(())
            })?;
            for (i, (x, v, q)) in frames.iter().enumerate() {
                w.write_all(x)?;
                for y in label(q, &cmds[i..]) {
                    w.write_all(&y.to_le_bytes())?;
                }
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

fn eval(replan: usize, first: u64, program: &[String]) -> anyhow::Result<()> {
    let (prog, args) = program.split_first().context("eval needs a policy program")?;
    let mut child =
        Command::new(prog).args(args).stdin(Stdio::piped()).stdout(Stdio::piped()).spawn().context("policy program")?;
    let stdin = child.stdin.take().context("stdin")?;
    let stdout = child.stdout.take().context("stdout")?;
    let mut p = Policy { child, stdin, stdout };
    let t0 = Instant::now();
    let extra = serde_json::json!({ "replan_ticks": replan, "first_seed": first });
    common::evaluate(&tasks::seen(), first..first + 10, extra, |id, task, seed| {
        let (ok, d, _) = rollout(task, seed, config(), replan, |sim| p.chunk(sim, id))?;
        Ok((ok, d))
    })?;
    eprintln!("evaluated in {:.1} s", t0.elapsed().as_secs_f64());
    drop(p.stdin);
    let _ = p.child.wait();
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
