//! Diagnostic: what a policy does on the tabletop simulator, next to the scripted expert.
//!
//! `cargo run --release -p zima-runtime --example policy_probe -- <policy.toml> <task> [seeds]`
//! prints, for scene seeds `0..seeds`, the TCP of each step of the policy's first chunk (FK of
//! the decoded joints) beside the expert's TCP at the same control tick.
//! `… <task> <seeds> closed <ticks>` instead runs the policy closed loop without the executor
//! for 60 control steps (a new chunk every `ticks` steps, its model steps spread over the ticks
//! as the runtime does, `ticks_per_action` = 2) and prints the closest horizontal distance to
//! the first target disc and the TCP after each chunk. With `PROBE_QP` set, each chunk first
//! passes the safety projection (from the measured state and last tick's velocity).
//! `… <task> <seeds> follow` asks whether the policy uses what it sees: over scene seeds
//! `1000..1000+seeds` (never recorded) it fits, per horizontal axis, the TCP at the end of the
//! first chunk (open loop) against the named disc's position, for the policy and for the
//! expert after as many ticks. A policy that follows the disc has a slope near the expert's and
//! an R² near 1; one that replays an average motion has a slope and R² near 0.
#![allow(missing_docs)]
use anyhow::{bail, Context};
use zima_runtime::policy::{PipelinePolicy, PolicyInput};
use zima_sim_tabletop::{tasks, Expert, SimConfig, SimObservation, TabletopSim};

const USAGE: &str =
    "usage: policy_probe <policy.toml> <task> [seeds] [closed <ticks> | follow [first seed, default 1000]]";

fn input(obs: &SimObservation) -> PolicyInput<'_> {
    PolicyInput {
        images: obs.views.iter().map(|v| (v.role, v.image.clone())).collect(),
        state: &obs.state,
        prompt: &obs.instruction,
        stamp: obs.stamp,
    }
}

fn arg<T: std::str::FromStr>(args: &[String], i: usize, name: &str, default: T) -> anyhow::Result<T> {
    match args.get(i) {
        Some(s) => s.parse().map_err(|_| anyhow::anyhow!("{name} must be a number, got '{s}' ({USAGE})")),
        None => Ok(default),
    }
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let (Some(cfg), Some(task)) = (args.get(1), args.get(2)) else { bail!(USAGE) };
    let task = tasks::by_name(task)?;
    let seeds: u64 = arg(&args, 3, "seeds", 3)?;
    let reg = zima_runtime::core_registry()?;
    let policy = PipelinePolicy::from_config(&reg, std::path::Path::new(cfg))?;
    let emb = policy.parts().embodiment.as_deref().context("the policy has no embodiment")?;
    let kin = emb.kinematics().context("the embodiment has no kinematics")?;
    let chain = kin.chains().first().cloned().context("the embodiment has no chain")?;
    let d = emb.action_spec().len().max(1);
    let tcp = |q: &[f64]| kin.fk(&chain, q).map(|p| p.p);
    if args.get(4).map(|s| s.as_str()) == Some("follow") {
        let (mut goals, mut pol, mut exp, mut others) = (vec![], vec![], vec![], vec![]);
        let first: u64 = arg(&args, 5, "first seed", 1000)?;
        for seed in first..first + seeds {
            let mut sim = TabletopSim::new(SimConfig::default())?;
            sim.reset(&task, seed);
            let goal = sim
                .world()
                .targets
                .first()
                .map(|t| t.xy)
                .context("follow mode needs a task with a target disc (reach, push, place on target)")?;
            let obs = sim.observe()?;
            let chunk = policy.act(&input(&obs))?;
            let last = chunk.chunks(d).last().context("empty chunk")?;
            let ticks = zima_runtime::policy::action_ticks(chunk.len() / d, 2).last().copied().unwrap_or(0);
            let mut expert = Expert::new();
            for _ in 0..ticks {
                let a = expert.act(&sim)?;
                sim.step(&a)?;
            }
            let e = sim.tcp().translation.vector;
            goals.push([goal.x, goal.y]);
            // the nearest other disc (a distractor), if any
            let other = sim.world().targets.get(1).map(|t| t.xy).unwrap_or(goal);
            others.push([other.x, other.y]);
            let p = tcp(last)?;
            pol.push([p.x, p.y]);
            exp.push([e.x, e.y]);
        }
        // least squares y = a + b·x and its R²
        let fit = |x: &[f64], y: &[f64]| {
            let n = x.len() as f64;
            let (mx, my) = (x.iter().sum::<f64>() / n, y.iter().sum::<f64>() / n);
            let sxy: f64 = x.iter().zip(y).map(|(a, b)| (a - mx) * (b - my)).sum();
            let sxx: f64 = x.iter().map(|a| (a - mx).powi(2)).sum();
            let syy: f64 = y.iter().map(|b| (b - my).powi(2)).sum();
            let b = sxy / sxx.max(1e-12);
            (b, if syy > 0.0 { sxy * sxy / (sxx * syy).max(1e-24) } else { 0.0 })
        };
        for (axis, i) in [("x", 0), ("y", 1)] {
            let g: Vec<f64> = goals.iter().map(|v| v[i]).collect();
            let (bp, rp) = fit(&g, &pol.iter().map(|v| v[i]).collect::<Vec<_>>());
            let (be, re) = fit(&g, &exp.iter().map(|v| v[i]).collect::<Vec<_>>());
            let o: Vec<f64> = others.iter().map(|v| v[i]).collect();
            let (bo, ro) = fit(&o, &pol.iter().map(|v| v[i]).collect::<Vec<_>>());
            println!("{axis}: policy slope {bp:.3} R² {rp:.3} | expert slope {be:.3} R² {re:.3} | policy against the other disc: slope {bo:.3} R² {ro:.3} ({} scenes)", g.len());
        }
        return Ok(());
    }
    if args.get(4).map(|s| s.as_str()) == Some("closed") {
        let exec: usize = arg(&args, 5, "ticks", 8)?;
        for seed in 0..seeds {
            let mut sim = TabletopSim::new(SimConfig::default())?;
            sim.reset(&task, seed);
            let goal = sim
                .world()
                .targets
                .first()
                .map(|t| t.xy)
                .context("closed mode needs a task with a target disc (reach, push, place on target)")?;
            let mut best = f64::MAX;
            let mut ok = false;
            let mut trace = vec![];
            let mut prev_state = sim.observe()?.state;
            'ep: for _ in 0..60usize.div_ceil(exec) {
                let obs = sim.observe()?;
                let chunk = policy.act(&input(&obs))?;
                let h = chunk.len() / d;
                let ticks =
                    zima_runtime::policy::spread_over_ticks(&chunk, d, &zima_runtime::policy::action_ticks(h, 2));
                let ticks = if std::env::var("PROBE_QP").is_ok() {
                    let mut safety = zima_runtime::closed_loop::projector_for(emb)?;
                    let qd: Vec<f64> = obs.state.iter().zip(&prev_state).map(|(a, b)| (a - b) / safety.dt()).collect();
                    let raw = zima_core::embodiment::NativeChunk { dim: d, values: ticks.clone() };
                    let pr = safety.project(&raw, &obs.state[..d], Some(&qd[..d]), Some(&obs.state), None)?;
                    let dev = pr.chunk.values.iter().zip(&ticks).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
                    eprintln!("qp {:?} max change {dev:.3}", pr.outcome);
                    pr.chunk.values
                } else {
                    ticks
                };
                let steps: Vec<&[f64]> = ticks.chunks(d).collect();
                if steps.is_empty() {
                    bail!("the policy returned an empty chunk");
                }
                for t in 0..exec {
                    if t + 1 == exec {
                        prev_state = sim.observe()?.state;
                    }
                    let info = sim.step(steps[t.min(steps.len() - 1)])?;
                    let p = sim.tcp().translation.vector;
                    best = best.min(((p.x - goal.x).powi(2) + (p.y - goal.y).powi(2)).sqrt());
                    if info.done {
                        ok = sim.success();
                        break 'ep;
                    }
                }
                let p = sim.tcp().translation.vector;
                trace.push(format!("[{:.2} {:.2} {:.2}]", p.x, p.y, p.z));
            }
            println!(
                "seed {seed}: success {ok}, goal ({:.3},{:.3}), closest xy {:.3}; trace {}",
                goal.x,
                goal.y,
                best,
                trace.join(" ")
            );
        }
        return Ok(());
    }
    for seed in 0..seeds {
        let mut sim = TabletopSim::new(SimConfig::default())?;
        sim.reset(&task, seed);
        let obs = sim.observe()?;
        let chunk = policy.act(&input(&obs))?;
        let mut ex = TabletopSim::new(SimConfig::default())?;
        ex.reset(&task, seed);
        let mut expert = Expert::new();
        let mut ex_tcp = vec![];
        for _ in 0..40 {
            let a = expert.act(&ex)?;
            ex.step(&a)?;
            ex_tcp.push(ex.tcp().translation.vector);
        }
        let t: Vec<String> =
            sim.world().targets.iter().map(|t| format!("{:?}({:.3},{:.3})", t.colour, t.xy.x, t.xy.y)).collect();
        let start = tcp(&obs.state)?;
        println!(
            "seed {seed}: '{}' targets {t:?} start tcp [{:.3} {:.3} {:.3}]",
            obs.instruction, start.x, start.y, start.z
        );
        for (k, step) in chunk.chunks(d).enumerate() {
            let p = tcp(step)?;
            let e = ex_tcp[(2 * k + 1).min(ex_tcp.len() - 1)];
            let grip = step.last().copied().unwrap_or(f64::NAN);
            println!(
                "  k{k}: policy tcp [{:.3} {:.3} {:.3}] grip {grip:.2} | expert tick {} [{:.3} {:.3} {:.3}]  dq0 {:.3}",
                p.x,
                p.y,
                p.z,
                2 * (k + 1),
                e.x,
                e.y,
                e.z,
                step[0] - obs.state[0]
            );
        }
        let e = ex_tcp[ex_tcp.len() - 1];
        println!("  expert end tick 40 [{:.3} {:.3} {:.3}]", e.x, e.y, e.z);
    }
    Ok(())
}
