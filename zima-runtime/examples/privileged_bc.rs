//! Diagnostic: how far imitation gets on the tabletop when perception is solved.
//!
//! `cargo run --release -p zima-runtime --example privileged_bc -- [scenes per task] [minutes]
//! [replan ticks] [dagger rounds] [blind]` records the scripted expert on `scenes` scenes of every seen
//! task (seeds `0..scenes`, as `zima demo` records them), trains a small MLP by regression on
//! **privileged features** — the joints, the TCP, the exact positions of the named object and
//! of its goal, whether something is grasped, the drawer's opening and a one-hot task id — to
//! the expert's next 16 commands (joint deltas from the current joints, the gripper absolute),
//! and runs it closed loop (a new chunk every `replan` ticks, no executor) on 10 new scenes per
//! seen task (seeds 1000+). Each DAgger round runs the policy on the training scenes, labels
//! every visited state with a fresh expert's rollout from a copy of the simulator, adds them
//! and retrains (a fresh plan from a mid-episode state, so its labels can disagree with the
//! demonstrations). `blind` zeroes the object, goal, grasp and drawer features: the same MLP
//! knowing only the joints, the TCP and the task. It prints one JSON line per evaluation.
//!
//! The features read the simulator's world state, so this is no policy a robot could run: it
//! separates what the views make hard (finding the objects) from what the tasks make hard
//! (the motion that follows from known object positions) at the demo's amount of data.
#![allow(missing_docs)]
mod common;

use anyhow::Context;
use common::{label, record_expert, rollout, AHEAD};
use nalgebra::DMatrix;
use std::time::Instant;
use zima_sim_tabletop::tasks::{self, TaskKind};
use zima_sim_tabletop::{Expert, SimConfig, TabletopSim};

/// Whether the features hide the objects (`blind`: the object, goal, grasp and drawer features
/// are zero), set once from the command line.
static BLIND: std::sync::OnceLock<bool> = std::sync::OnceLock::new();

fn features(sim: &TabletopSim, task_id: usize, n_tasks: usize) -> Vec<f32> {
    let mut f = all_features(sim, task_id, n_tasks);
    if BLIND.get().copied().unwrap_or(false) {
        for v in &mut f[11..11 + 10] {
            *v = 0.0;
        }
    }
    f
}

fn all_features(sim: &TabletopSim, task_id: usize, n_tasks: usize) -> Vec<f32> {
    let w = sim.world();
    let s = sim.state();
    let tcp = sim.tcp().translation.vector;
    let mut f: Vec<f32> = s.iter().map(|&v| v as f32).collect();
    f.extend([tcp.x, tcp.y, tcp.z].map(|v| v as f32));
    let obj = |r: &tasks::ObjectRef| tasks::find(w, r).map(|i| &w.objects[i]);
    let disc = |c| w.targets.iter().find(|t| t.colour == c).map(|t| [t.xy.x, t.xy.y, 0.0]);
    let none = [0.0; 3];
    let (a, yaw, b) = match sim.task().kind {
        TaskKind::Reach { disc: c } => {
            let d = disc(c).unwrap_or(none);
            (d, 0.0, d)
        }
        TaskKind::Push { object, target } | TaskKind::PlaceOnTarget { object, target } => {
            let o = obj(&object);
            (o.map_or(none, |o| [o.pos.x, o.pos.y, o.pos.z]), o.map_or(0.0, |o| o.yaw), disc(target).unwrap_or(none))
        }
        TaskKind::PlaceInBox { object } => {
            let o = obj(&object);
            let c = w.container.as_ref().map_or(none, |c| [c.xy.x, c.xy.y, c.floor]);
            (o.map_or(none, |o| [o.pos.x, o.pos.y, o.pos.z]), o.map_or(0.0, |o| o.yaw), c)
        }
        TaskKind::Stack { top, bottom } => {
            let find = |c| w.objects.iter().find(|o| o.colour == c && o.shape.noun() == "cube");
            let (t, b) = (find(top), find(bottom));
            (
                t.map_or(none, |o| [o.pos.x, o.pos.y, o.pos.z]),
                t.map_or(0.0, |o| o.yaw),
                b.map_or(none, |o| [o.pos.x, o.pos.y, o.pos.z]),
            )
        }
        TaskKind::OpenDrawer | TaskKind::CloseDrawer => {
            let h = w.drawer.as_ref().map_or(none, |d| {
                let h = d.handle();
                [h.x, h.y, h.z]
            });
            (h, 0.0, h)
        }
    };
    f.extend(a.map(|v| v as f32));
    f.extend([(4.0 * yaw).sin() as f32, (4.0 * yaw).cos() as f32]);
    f.extend(b.map(|v| v as f32));
    f.push(if w.grasp.is_some() { 1.0 } else { 0.0 });
    f.push(w.drawer.as_ref().map_or(0.0, |d| d.opening as f32));
    f.extend((0..n_tasks).map(|i| if i == task_id { 1.0 } else { 0.0 }));
    f
}

/// The expert's commands from a copy of `sim` (a fresh plan from its current world).
fn expert_rollout(sim: &TabletopSim, expert: Option<&Expert>) -> anyhow::Result<Vec<Vec<f64>>> {
    let mut s = sim.clone();
    let mut e = expert.cloned().unwrap_or_default();
    let mut out = Vec::with_capacity(AHEAD);
    for _ in 0..AHEAD {
        let c = e.act(&s)?;
        s.step(&c)?;
        out.push(c);
    }
    Ok(out)
}

struct Mlp {
    w: Vec<DMatrix<f32>>,
    b: Vec<DMatrix<f32>>,
    m: Vec<DMatrix<f32>>,
    v: Vec<DMatrix<f32>>,
    t: i32,
}

struct Rng(zima_embodiments::kinematics::SplitMix);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0.next_u64()
    }
    fn uniform(&mut self) -> f32 {
        (self.next() >> 40) as f32 / (1u64 << 24) as f32
    }
}

impl Mlp {
    fn new(sizes: &[usize], rng: &mut Rng) -> Mlp {
        let mut w = vec![];
        let mut b = vec![];
        for p in sizes.windows(2) {
            let s = (6.0 / p[0] as f32).sqrt();
            w.push(DMatrix::from_fn(p[0], p[1], |_, _| (rng.uniform() * 2.0 - 1.0) * s));
            b.push(DMatrix::zeros(1, p[1]));
        }
        let mut params: Vec<DMatrix<f32>> = w.iter().chain(&b).map(|x| DMatrix::zeros(x.nrows(), x.ncols())).collect();
        let v = params.clone();
        let m = std::mem::take(&mut params);
        Mlp { w, b, m, v, t: 0 }
    }

    fn forward(&self, x: &DMatrix<f32>) -> Vec<DMatrix<f32>> {
        let mut acts = vec![x.clone()];
        for (i, (w, b)) in self.w.iter().zip(&self.b).enumerate() {
            let mut h = acts.last().map(|a| a * w).unwrap_or_default();
            for mut r in h.row_iter_mut() {
                r += b;
            }
            if i + 1 < self.w.len() {
                h.apply(|v| *v = v.max(0.0));
            }
            acts.push(h);
        }
        acts
    }

    fn step(&mut self, x: &DMatrix<f32>, y: &DMatrix<f32>, lr: f32) -> f32 {
        let acts = self.forward(x);
        let out = acts.last().cloned().unwrap_or_default();
        let n = (y.nrows() * y.ncols()) as f32;
        let diff = &out - y;
        let loss = diff.norm_squared() / n;
        let mut d = diff * (2.0 / n);
        let layers = self.w.len();
        let mut grads_w = vec![DMatrix::zeros(0, 0); layers];
        let mut grads_b = vec![DMatrix::zeros(0, 0); layers];
        for i in (0..layers).rev() {
            grads_w[i] = acts[i].transpose() * &d;
            grads_b[i] = DMatrix::from_fn(1, d.ncols(), |_, c| d.column(c).sum());
            if i > 0 {
                let mut dh = &d * self.w[i].transpose();
                dh.zip_apply(&acts[i], |g, a| {
                    if a <= 0.0 {
                        *g = 0.0
                    }
                });
                d = dh;
            }
        }
        self.t += 1;
        let (b1, b2, eps) = (0.9f32, 0.999f32, 1e-8f32);
        let (c1, c2) = (1.0 - b1.powi(self.t), 1.0 - b2.powi(self.t));
        let grads: Vec<DMatrix<f32>> = grads_w.into_iter().chain(grads_b).collect();
        for (k, g) in grads.iter().enumerate() {
            let p = if k < layers { &mut self.w[k] } else { &mut self.b[k - layers] };
            self.m[k] = &self.m[k] * b1 + g * (1.0 - b1);
            self.v[k] = &self.v[k] * b2 + g.component_mul(g) * (1.0 - b2);
            let (m, v) = (&self.m[k], &self.v[k]);
            p.zip_zip_apply(m, v, |p, m, v| *p -= lr * (m / c1) / ((v / c2).sqrt() + eps));
        }
        loss
    }
}

struct Data {
    x: Vec<Vec<f32>>,
    y: Vec<Vec<f32>>,
}

struct Norm {
    mx: Vec<f32>,
    sx: Vec<f32>,
    my: Vec<f32>,
    sy: Vec<f32>,
}

fn stats(rows: &[Vec<f32>]) -> (Vec<f32>, Vec<f32>) {
    let d = rows[0].len();
    let n = rows.len() as f32;
    let m: Vec<f32> = (0..d).map(|j| rows.iter().map(|r| r[j]).sum::<f32>() / n).collect();
    let s: Vec<f32> =
        (0..d).map(|j| (rows.iter().map(|r| (r[j] - m[j]).powi(2)).sum::<f32>() / n).sqrt().max(1e-3)).collect();
    (m, s)
}

fn train(data: &Data, minutes: f64, seed: u64) -> (Mlp, Norm) {
    let (mx, sx) = stats(&data.x);
    let (my, sy) = stats(&data.y);
    let (dx, dy) = (mx.len(), my.len());
    let mut rng = Rng(zima_embodiments::kinematics::SplitMix(seed));
    let mut net = Mlp::new(&[dx, 512, 512, dy], &mut rng);
    let batch = 256;
    let t0 = Instant::now();
    let mut step = 0usize;
    let mut loss = 0.0;
    while t0.elapsed().as_secs_f64() < minutes * 60.0 {
        let idx: Vec<usize> = (0..batch).map(|_| (rng.next() % data.x.len() as u64) as usize).collect();
        let x = DMatrix::from_fn(batch, dx, |r, c| (data.x[idx[r]][c] - mx[c]) / sx[c]);
        let y = DMatrix::from_fn(batch, dy, |r, c| (data.y[idx[r]][c] - my[c]) / sy[c]);
        let frac = t0.elapsed().as_secs_f64() / (minutes * 60.0);
        let lr = 1e-3 * (0.5 * (1.0 + (std::f64::consts::PI * frac).cos())) as f32 + 1e-5;
        loss = net.step(&x, &y, lr);
        step += 1;
    }
    eprintln!("  trained {step} steps at batch {batch} on {} samples, loss {loss:.4}", data.x.len());
    (net, Norm { mx, sx, my, sy })
}

fn predict(net: &Mlp, norm: &Norm, f: &[f32]) -> Vec<f32> {
    let x = DMatrix::from_fn(1, f.len(), |_, c| (f[c] - norm.mx[c]) / norm.sx[c]);
    let out = net.forward(&x).pop().unwrap_or_default();
    (0..out.ncols()).map(|c| out[(0, c)] * norm.sy[c] + norm.my[c]).collect()
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let num = |i: usize, d: f64| args.get(i).and_then(|s| s.parse::<f64>().ok()).unwrap_or(d);
    let scenes = num(1, 8.0) as u64;
    let minutes = num(2, 3.0);
    let replan = (num(3, 8.0) as usize).clamp(1, AHEAD);
    let rounds = num(4, 0.0) as usize;
    BLIND.get_or_init(|| args.get(5).is_some_and(|s| s == "blind"));
    let seen = tasks::seen();
    let n = seen.len();
    let mut data = Data { x: vec![], y: vec![] };
    let t0 = Instant::now();
    for (id, task) in seen.iter().enumerate() {
        for seed in 0..scenes {
            let mut states = vec![];
            let cmds = record_expert(task, seed, SimConfig::default(), |sim| {
                states.push((features(sim, id, n), sim.state()));
                Ok(())
            })?;
            for (i, (f, q)) in states.iter().enumerate() {
                data.x.push(f.clone());
                data.y.push(label(q, &cmds[i..]));
            }
        }
    }
    eprintln!("{} samples from {} episodes in {:.1} s", data.x.len(), scenes as usize * n, t0.elapsed().as_secs_f64());
    for round in 0..=rounds {
        let (net, norm) = train(&data, minutes, round as u64 + 1);
        let (net, norm) = (&net, &norm);
        let policy = |id: usize| {
            move |sim: &TabletopSim| -> anyhow::Result<Vec<f32>> { Ok(predict(net, norm, &features(sim, id, n))) }
        };
        let extra = serde_json::json!({
            "scenes_per_task": scenes, "train_minutes": minutes, "replan_ticks": replan, "dagger_round": round,
            "samples": data.x.len(), "blind": BLIND.get().copied().unwrap_or(false),
        });
        common::evaluate(&seen, 1000..1010, extra, |id, task, seed| {
            let (ok, d, _) = rollout(task, seed, SimConfig::default(), replan, policy(id))?;
            Ok((ok, d))
        })?;
        if round == rounds {
            break;
        }
        // DAgger: the policy's own states on the training scenes, labelled by the expert
        let before = data.x.len();
        for (id, task) in seen.iter().enumerate() {
            for seed in 0..scenes {
                let (_, _, visited) = rollout(task, seed, SimConfig::default(), replan, policy(id))?;
                for s in visited {
                    let cmds = expert_rollout(&s, None).with_context(|| format!("{} seed {seed}", task.name))?;
                    data.x.push(features(&s, id, n));
                    data.y.push(label(&s.state(), &cmds));
                }
            }
        }
        eprintln!("  DAgger round {}: {} new samples", round + 1, data.x.len() - before);
    }
    Ok(())
}
