//! Diagnostic: what a policy does on the tabletop simulator, next to the scripted expert.
//!
//! `cargo run --release -p zima-runtime --example policy_probe -- <policy.toml> <task> [seeds]`
//! prints, for scene seeds `0..seeds`, the TCP of each step of the policy's first chunk (FK of
//! the decoded joints) beside the expert's TCP at the same control tick.
//! `… <task> <seeds> closed <ticks>` instead runs the policy closed loop without the executor
//! (a new chunk every `ticks` control steps, each model step held 2 ticks) and prints the
//! closest horizontal distance to the first target disc and the TCP after each chunk.
#![allow(clippy::unwrap_used, missing_docs)]
use zima_runtime::policy::{PipelinePolicy, PolicyInput};
use zima_sim_tabletop::{tasks, Expert, SimConfig, TabletopSim};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let cfg = std::path::PathBuf::from(&args[1]);
    let task = tasks::by_name(&args[2]).unwrap();
    let seeds: u64 = args.get(3).map(|s| s.parse().unwrap()).unwrap_or(3);
    let reg = zima_runtime::builtin_registry().unwrap();
    let policy = PipelinePolicy::from_config(&reg, &cfg).unwrap();
    let emb = policy.parts().embodiment.as_deref().unwrap();
    let kin = emb.kinematics().unwrap();
    let chain = kin.chains()[0].clone();
    let tcp = |q: &[f64]| kin.fk(&chain, &q[..8]).unwrap().p;
    if args.get(4).map(|s| s.as_str()) == Some("closed") {
        let exec: usize = args.get(5).map(|s| s.parse().unwrap()).unwrap_or(8);
        for seed in 0..seeds {
            let mut sim = TabletopSim::new(SimConfig::default()).unwrap();
            sim.reset(&task, seed);
            let goal = sim.world().targets[0].xy;
            let mut best = f64::MAX;
            let mut ok = false;
            let mut trace = vec![];
            'ep: for _ in 0..12 {
                let obs = sim.observe().unwrap();
                let input = PolicyInput { images: obs.views.iter().map(|v| (v.role, v.image.clone())).collect(), state: &obs.state, prompt: &obs.instruction, stamp: obs.stamp };
                let chunk = policy.act(&input).unwrap();
                let steps: Vec<&[f64]> = chunk.chunks(8).collect();
                for t in 0..exec {
                    let a = steps[(t / 2).min(steps.len() - 1)];
                    let info = sim.step(a).unwrap();
                    let p = sim.tcp().translation.vector;
                    best = best.min(((p.x - goal.x).powi(2) + (p.y - goal.y).powi(2)).sqrt());
                    if info.done { ok = sim.success(); break 'ep; }
                }
                let p = sim.tcp().translation.vector;
                trace.push(format!("[{:.2} {:.2} {:.2}]", p.x, p.y, p.z));
            }
            println!("seed {seed}: success {ok}, goal ({:.3},{:.3}), closest xy {:.3}; trace {}", goal.x, goal.y, best, trace.join(" "));
        }
        return;
    }
    for seed in 0..seeds {
        let mut sim = TabletopSim::new(SimConfig::default()).unwrap();
        sim.reset(&task, seed);
        let obs = sim.observe().unwrap();
        let input = PolicyInput { images: obs.views.iter().map(|v| (v.role, v.image.clone())).collect(), state: &obs.state, prompt: &obs.instruction, stamp: obs.stamp };
        let chunk = policy.act(&input).unwrap();
        let d = 8;
        let mut ex = TabletopSim::new(SimConfig::default()).unwrap();
        ex.reset(&task, seed);
        let mut expert = Expert::new();
        let mut ex_tcp = vec![];
        for _ in 0..40 {
            let a = expert.act(&ex).unwrap();
            ex.step(&a).unwrap();
            ex_tcp.push(ex.tcp().translation.vector);
        }
        let t: Vec<String> = sim.world().targets.iter().map(|t| format!("{:?}({:.3},{:.3})", t.colour, t.xy.x, t.xy.y)).collect();
        println!("seed {seed}: '{}' targets {t:?} start tcp {:.3?}", obs.instruction, tcp(&obs.state).as_slice());
        for (k, step) in chunk.chunks(d).enumerate() {
            let p = tcp(step);
            let e = ex_tcp[(2 * (k + 1) - 1).min(ex_tcp.len() - 1)];
            println!("  k{k}: policy tcp [{:.3} {:.3} {:.3}] grip {:.2} | expert tick {} [{:.3} {:.3} {:.3}]  dq0 {:.3}", p.x, p.y, p.z, step[7], 2 * (k + 1), e.x, e.y, e.z, step[0] - obs.state[0]);
        }
        println!("  expert end tick 40 [{:.3} {:.3} {:.3}]", ex_tcp[39].x, ex_tcp[39].y, ex_tcp[39].z);
    }
}
