//! Distribution-matching step distillation (DMD, docs/design.md §6), 8 → 2 evaluations, of either branch:
//! [`SlowDmd`] (video + action terms, `dmd/slow.rs`) and [`FastDmd`] (action term, each Fast step
//! reading the Slow guidance of the same Slow step, `dmd/fast.rs`); this module holds what both share:
//! the settings, the report and the generator/fake-score update.
//!
//! Legend: `B` batch; `G` the student (deployed), `D_r` the frozen real score (the teacher), `D_f`
//! the online fake score (tracks the student). A branch describes what it generates as a list of
//! [`Part`]s (`[B, …]` flat values each: the Fast chunk; the Slow video targets and actions).
//!
//! One generator update ([`dmd_update`], shared by both branches through [`DmdNets`]):
//! 1. The student samples with the truncated two-step UniPC schedule `σ_0 > σ_1 > 0`: one step
//!    `j ∈ {0, 1}` is drawn; the steps before it run without gradient; at step `j` the student's
//!    clean estimate `x_g = x_{σ_j} − σ_j·v_G(x_{σ_j})` keeps its gradient. Entries a part does
//!    not generate (the Fast committed prefix) are held at their clean values.
//! 2. `x_g` is re-noised at `σ' ~ U(σ_min, σ_max)` (0.02, 0.98), one `σ'` per sample; `D_r` and
//!    `D_f` give clean estimates `x̂_r`, `x̂_f` at it.
//! 3. Per part and sample, the DMD direction `g = (x̂_f − x̂_r) / (mean_valid |x_g − x̂_r| + ε)`
//!    (mean over the part's supervised entries) becomes a stop-gradient target:
//!    `L_dmd = ½·mse(x_g, sg(x_g − g))`, whose gradient in `x_g` is `g` (per supervised entry).
//! 4. The generator loss is the branch's supervised flow-matching anchor plus the DMD terms of
//!    every part, unit weights.
//! 5. `D_f` then takes `fake_updates` (5) plain flow-matching steps on the detached student
//!    samples (two time-scale update rule).
//!
//! The randomness of generator update `n` comes from `mix(seed, n)`: the step `j` from the
//! update's own stream, every per-sample draw (the Fast prefix, the rollout's noise, `σ'`, the
//! fake score's σ and noise) from the sample's stream keyed by its position in the global batch
//! ([`super::sample_rngs`]). A resumed run repeats the uninterrupted one, and a data-parallel
//! job ([`crate::parallel`]) draws what one process draws.

use zima_core::distill::DistillSchedule;
use zima_core::model::ModelError;
use zima_core::scheduler::Scheduler;
use zima_models::engine::optim::{clip_grad_norm, AdamW, LrSchedule};
use zima_models::engine::{Cpu, Graph, ParamStore, Rng, Tensor, Var};
use zima_models::schedulers::UniPcScheduler;

use super::{draw_sigma, step_rng, Draws, StepStreams, TrainError};
use crate::parallel::GradSync;

mod fast;
mod slow;

pub use fast::FastDmd;
pub use slow::SlowDmd;

/// DMD settings.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DmdConfig {
    /// Student steps (2).
    pub student_steps: usize,
    /// Teacher steps the student replaces (8; reported, and the reference of the evaluations).
    pub teacher_steps: usize,
    /// Fake-score updates per generator update (5).
    pub fake_updates: usize,
    /// Range of the re-noising σ'.
    pub sigma_range: (f32, f32),
    /// ε of the direction's normalisation.
    pub eps: f32,
    /// Generator learning-rate schedule.
    pub schedule: LrSchedule,
    /// Fake-score learning-rate schedule.
    pub fake_schedule: LrSchedule,
    /// Gradient clip of both.
    pub clip_norm: f32,
    /// Seed of the per-step randomness.
    pub seed: u64,
}

impl Default for DmdConfig {
    fn default() -> Self {
        Self {
            student_steps: 2,
            teacher_steps: 8,
            fake_updates: 5,
            sigma_range: (0.02, 0.98),
            eps: 1e-6,
            schedule: LrSchedule::Constant { lr: 2e-5 },
            fake_schedule: LrSchedule::Constant { lr: 2e-5 },
            clip_norm: 1.0,
            seed: 0,
        }
    }
}

impl DmdConfig {
    /// Checks the settings (a typed error naming the field, never a panic later).
    pub fn validate(&self) -> Result<(), TrainError> {
        let (lo, hi) = self.sigma_range;
        if self.student_steps == 0 {
            return Err(bad("dmd.student_steps must be ≥ 1"));
        }
        if !(lo.is_finite() && hi.is_finite() && 0.0 < lo && lo < hi && hi < 1.0) {
            return Err(bad(format!("dmd.sigma_range must satisfy 0 < lo < hi < 1, got ({lo}, {hi})")));
        }
        if !(self.eps.is_finite() && self.eps > 0.0) {
            return Err(bad(format!("dmd.eps must be a positive number, got {}", self.eps)));
        }
        Ok(())
    }

    /// The schedule in the vocabulary of [`Distiller`].
    pub fn distill_schedule(&self) -> DistillSchedule {
        DistillSchedule {
            teacher_steps: self.teacher_steps,
            student_steps: self.student_steps,
            fake_updates_per_generator: self.fake_updates,
        }
    }
}

/// The losses of one DMD update.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct DmdReport {
    /// Generator loss (anchor + DMD).
    pub loss: f32,
    /// Supervised anchor part.
    pub anchor: f32,
    /// DMD part (sum over the generated parts).
    pub dmd: f32,
    /// Mean fake-score loss of the update's `fake_updates` steps.
    pub fake: f32,
}

/// One generated quantity of a DMD group: `numel = B·per_sample` values.
#[derive(Debug, Clone)]
pub(crate) struct Part {
    /// The prediction's shape (`[B, …]`).
    pub shape: Vec<usize>,
    /// Clean values (the data; the held values of entries not generated).
    pub clean: Vec<f32>,
    /// Entries the sampler generates (noised); the others stay clean.
    pub generated: Vec<bool>,
    /// 1 where supervised (the losses and the direction's normalisation), same shape.
    pub supervised: Tensor,
}

impl Part {
    fn per_sample(&self) -> usize {
        self.clean.len() / self.shape.first().copied().unwrap_or(1).max(1)
    }
}

/// Which of the three networks a call uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Net {
    /// The student `G`.
    Student,
    /// The real score `D_r` (frozen teacher).
    Real,
    /// The fake score `D_f`.
    Fake,
}

/// What DMD needs from a branch: its batches, its three networks and their velocity.
pub(crate) trait DmdNets {
    /// A training sample.
    type Sample;
    /// The prepared inputs of one layout group.
    type Group;
    /// Samples grouped by layout.
    fn groups(&self, batch: &[Self::Sample]) -> Vec<Vec<usize>>;
    /// The clean inputs of one group (draws its non-noise randomness, e.g. the Fast prefix;
    /// sample `batch[i]` from `draws.at(i)`).
    fn build(&self, batch: &[Self::Sample], idx: &[usize], draws: &mut Draws<'_>) -> Result<Self::Group, TrainError>;
    /// What the group generates.
    fn parts<'g>(&self, grp: &'g Self::Group) -> &'g [Part];
    /// Samples in the group.
    fn len(&self, grp: &Self::Group) -> usize;
    /// Velocities (one `Var` per part, the part's shape) of `net` at the per-sample `sigma`,
    /// at denoising step `step` of the student's schedule.
    fn velocity(
        &self,
        net: Net,
        g: &mut Graph,
        grp: &Self::Group,
        x: &[Vec<f32>],
        sigma: &[f32],
        step: usize,
    ) -> Result<Vec<Var>, TrainError>;
    /// The student's supervised flow-matching loss on the group: `(loss, value)`.
    fn anchor(&self, g: &mut Graph, grp: &Self::Group, draws: &mut Draws<'_>) -> Result<(Var, f32), TrainError>;
    /// A network's parameters and optimiser (`Real` has none: it is frozen).
    fn train_parts(&mut self, net: Net) -> Result<(&mut ParamStore, &mut AdamW), TrainError>;
    /// Shift of the σ schedule and of the fake score's training σ.
    fn shift(&self) -> f64;
    /// The CPU the graphs run on.
    fn cpu(&self) -> &Cpu;
}

/// The flat values of `x`'s parts with the non-generated entries reset to clean.
fn hold(parts: &[Part], x: &mut [Vec<f32>]) {
    for (p, xs) in parts.iter().zip(x.iter_mut()) {
        for ((v, c), gen) in xs.iter_mut().zip(&p.clean).zip(&p.generated) {
            if !gen {
                *v = *c;
            }
        }
    }
}

/// The stream of sample `s` of a group whose samples sit at batch positions `idx`.
fn stream<'d>(draws: &'d mut Draws<'_>, idx: &[usize], s: usize) -> Result<&'d mut Rng, TrainError> {
    let i = idx.get(s).copied().ok_or_else(|| bad(format!("group sample {s} of {}", idx.len())))?;
    draws.at(i).ok_or_else(|| bad(format!("no noise stream for batch position {i}")))
}

/// One value per sample of a group (`idx`), each drawn from its sample's stream.
fn per_sample<T>(draws: &mut Draws<'_>, idx: &[usize], mut f: impl FnMut(&mut Rng) -> T) -> Result<Vec<T>, TrainError> {
    (0..idx.len()).map(|s| Ok(f(stream(draws, idx, s)?))).collect()
}

/// `x_σ = (1 − σ_s)·x + σ_s·ε` on the generated entries (σ per sample; sample `s`'s noise from
/// its stream), the clean value elsewhere; with `target` also the flow-matching target `ε − x`
/// (0 elsewhere).
fn noise_parts(
    parts: &[Part],
    x: &[Vec<f32>],
    sigma: &[f32],
    (draws, idx): (&mut Draws<'_>, &[usize]),
    mut target: Option<&mut Vec<Vec<f32>>>,
) -> Result<Vec<Vec<f32>>, TrainError> {
    let mut out = Vec::with_capacity(parts.len());
    for (pi, (p, xs)) in parts.iter().zip(x).enumerate() {
        let per = p.per_sample().max(1);
        let mut v = p.clean.clone();
        let mut t = vec![0.0f32; v.len()];
        for (s, &sg) in sigma.iter().enumerate().take(v.len().div_ceil(per)) {
            let rng = stream(draws, idx, s)?;
            for i in s * per..((s + 1) * per).min(v.len()) {
                if p.generated[i] {
                    let e = rng.normal() as f32;
                    v[i] = (1.0 - sg) * xs[i] + sg * e;
                    t[i] = e - xs[i];
                }
            }
        }
        if let Some(tg) = target.as_deref_mut() {
            if let Some(slot) = tg.get_mut(pi) {
                *slot = t;
            }
        }
        out.push(v);
    }
    Ok(out)
}

/// Clean estimates `x − σ·v` (σ per sample) of a network's velocity values.
fn clean_estimate(x: &[f32], v: &[f32], sigma: &[f32], per: usize) -> Vec<f32> {
    (0..x.len()).map(|i| x[i] - sigma[i / per.max(1)] * v[i]).collect()
}

/// The student's truncated rollout up to step `j`: the parts at `σ_j`, and `σ_j`.
fn rollout_to<N: DmdNets>(
    nets: &N,
    cfg: &DmdConfig,
    grp: &N::Group,
    j: usize,
    (draws, idx): (&mut Draws<'_>, &[usize]),
) -> Result<(Vec<Vec<f32>>, f32), TrainError> {
    let sched = UniPcScheduler::new(nets.shift()).map_err(|e| bad(e.to_string()))?;
    let sigmas = sched.sigmas(cfg.student_steps);
    let parts = nets.parts(grp);
    let b = nets.len(grp);
    let mut x = Vec::with_capacity(parts.len());
    for p in parts {
        let per = p.per_sample().max(1);
        let mut xs = p.clean.clone();
        for (s, sample) in xs.chunks_mut(per).enumerate() {
            let rng = stream(draws, idx, s)?;
            for (v, gen) in sample.iter_mut().zip(&p.generated[s * per..]) {
                if *gen {
                    *v = rng.normal() as f32;
                }
            }
        }
        x.push(xs);
    }
    let mut run = sched.start(cfg.student_steps).map_err(|e| bad(e.to_string()))?;
    for step in 0..j {
        let sigma = run.sigma().ok_or_else(|| bad("the schedule ended early"))?;
        let mut g = Graph::no_grad(nets.cpu());
        let vs = nets.velocity(Net::Student, &mut g, grp, &x, &vec![sigma; b], step)?;
        let mut flat_v = Vec::new();
        for v in vs {
            flat_v.extend(g.value(v)?.to_vec());
        }
        let mut flat_x: Vec<f32> = x.iter().flatten().copied().collect();
        run.step(&flat_v, &mut flat_x).map_err(|e| bad(e.to_string()))?;
        let mut off = 0;
        for xs in x.iter_mut() {
            let n = xs.len();
            xs.copy_from_slice(&flat_x[off..off + n]);
            off += n;
        }
        hold(parts, &mut x);
    }
    Ok((x, sigmas.get(j).copied().unwrap_or(0.0)))
}

/// Salt of the stream that draws each update's student step `j`.
const STEP_SALT: u64 = 0x646d_645f_7374_6570;

/// A detached student sample kept for the fake-score updates.
struct FakeItem<G> {
    grp: G,
    idx: Vec<usize>,
    x: Vec<Vec<f32>>,
    step: usize,
    w: f32,
}

/// One generator update and `fake_updates` fake-score updates (see the module docs).
pub(crate) fn dmd_update<N: DmdNets>(
    nets: &mut N,
    cfg: &DmdConfig,
    batch: &[N::Sample],
    keys: &[u64],
    step: u64,
    sync: &mut GradSync,
) -> Result<DmdReport, TrainError> {
    if batch.is_empty() {
        return Err(bad("empty batch"));
    }
    if keys.len() != batch.len() {
        return Err(bad(format!("{} noise keys for {} samples", keys.len(), batch.len())));
    }
    cfg.validate()?;
    // the step j from the update's own stream (the same on every rank), the rest per sample
    let j = step_rng(cfg.seed ^ STEP_SALT, step).below(cfg.student_steps.max(1) as u64) as usize;
    let mut streams = StepStreams::new(cfg.seed, step, keys)?;
    let mut draws = streams.draws();
    nets.train_parts(Net::Student)?.0.zero_grad();
    let (mut loss, mut anchor_sum, mut dmd_sum) = (0.0f32, 0.0f32, 0.0f32);
    let mut fakes: Vec<FakeItem<N::Group>> = Vec::new();
    let groups = nets.groups(batch);
    let n_groups = groups.len();
    for (gi, idx) in groups.into_iter().enumerate() {
        let w = idx.len() as f32 / batch.len() as f32;
        let grp = nets.build(batch, &idx, &mut draws)?;
        let b = nets.len(&grp);
        let (xj, sj) = rollout_to(nets, cfg, &grp, j, (&mut draws, &idx))?;
        let parts = nets.parts(&grp);
        // the student's clean estimate with gradient
        let mut g = Graph::new(nets.cpu());
        let vs = nets.velocity(Net::Student, &mut g, &grp, &xj, &vec![sj; b], j)?;
        let mut xg = Vec::with_capacity(parts.len());
        let mut xg_val = Vec::with_capacity(parts.len());
        for ((p, v), x) in parts.iter().zip(vs).zip(&xj) {
            let xc = g.constant("x_j", Tensor::from_vec(x.clone(), &p.shape)?)?;
            let sv = g.scale(v, sj)?;
            let e = g.sub(xc, sv)?;
            xg_val.push(g.value(e)?.to_vec());
            xg.push(e);
        }
        // re-noise and score with the real and fake networks
        let (lo, hi) = cfg.sigma_range;
        let sig = per_sample(&mut draws, &idx, |r| lo + (hi - lo) * r.uniform() as f32)?;
        let xr = noise_parts(parts, &xg_val, &sig, (&mut draws, &idx), None)?;
        let estimate = |net: Net| -> Result<Vec<Vec<f32>>, TrainError> {
            let mut g = Graph::no_grad(nets.cpu());
            let vs = nets.velocity(net, &mut g, &grp, &xr, &sig, j)?;
            let mut out = Vec::with_capacity(vs.len());
            for ((v, x), p) in vs.into_iter().zip(&xr).zip(parts) {
                out.push(clean_estimate(x, &g.value(v)?.to_vec(), &sig, p.per_sample()));
            }
            Ok(out)
        };
        let x_real = estimate(Net::Real)?;
        let x_fake = estimate(Net::Fake)?;
        let mut total = None;
        let mut ld_val = 0.0f32;
        for (pi, p) in parts.iter().enumerate() {
            let target = dmd_target(p, &xg_val[pi], &x_real[pi], &x_fake[pi], cfg.eps);
            let t = g.constant("dmd_target", Tensor::from_vec(target, &p.shape)?)?;
            let ld = g.masked_mse(xg[pi], t, &p.supervised)?;
            let ld = g.scale(ld, 0.5)?;
            ld_val += g.value(ld)?.item()?;
            total = Some(match total {
                None => ld,
                Some(acc) => g.add(acc, ld)?,
            });
        }
        let (la, la_val) = nets.anchor(&mut g, &grp, &mut draws)?;
        let total = match total {
            Some(t) => g.add(la, t)?,
            None => la,
        };
        let total = g.scale(total, w)?;
        loss += g.value(total)?.item()?;
        anchor_sum += w * la_val;
        dmd_sum += w * ld_val;
        sync.backward(g, total, nets.train_parts(Net::Student)?.0, gi + 1 == n_groups)?;
        fakes.push(FakeItem { grp, idx, x: xg_val, step: j, w });
    }
    {
        let (store, opt) = nets.train_parts(Net::Student)?;
        clip_grad_norm(store, cfg.clip_norm)?;
        opt.step(store, cfg.schedule.lr(step))?;
    }
    // the fake score tracks the (detached) student samples
    let mut fake_sum = 0.0f32;
    for u in 0..cfg.fake_updates {
        nets.train_parts(Net::Fake)?.0.zero_grad();
        for (fi, item) in fakes.iter().enumerate() {
            let last = fi + 1 == fakes.len();
            let parts = nets.parts(&item.grp);
            let sig = per_sample(&mut draws, &item.idx, |r| draw_sigma(r, nets.shift()))?;
            let mut targets = vec![Vec::new(); parts.len()];
            let x = noise_parts(parts, &item.x, &sig, (&mut draws, &item.idx), Some(&mut targets))?;
            let mut g = Graph::new(nets.cpu());
            let vs = nets.velocity(Net::Fake, &mut g, &item.grp, &x, &sig, item.step)?;
            let mut l = None;
            for ((v, t), p) in vs.into_iter().zip(targets).zip(parts) {
                let t = g.constant("fake_target", Tensor::from_vec(t, &p.shape)?)?;
                let lp = g.masked_mse(v, t, &p.supervised)?;
                l = Some(match l {
                    None => lp,
                    Some(acc) => g.add(acc, lp)?,
                });
            }
            let Some(l) = l else {
                if last {
                    sync.reduce(nets.train_parts(Net::Fake)?.0)?;
                }
                continue;
            };
            let l = g.scale(l, item.w)?;
            fake_sum += g.value(l)?.item()?;
            sync.backward(g, l, nets.train_parts(Net::Fake)?.0, last)?;
        }
        let (store, opt) = nets.train_parts(Net::Fake)?;
        clip_grad_norm(store, cfg.clip_norm)?;
        opt.step(store, cfg.fake_schedule.lr(step * cfg.fake_updates as u64 + u as u64))?;
    }
    let report = DmdReport { loss, anchor: anchor_sum, dmd: dmd_sum, fake: fake_sum / cfg.fake_updates.max(1) as f32 };
    if !(report.loss.is_finite() && report.fake.is_finite()) {
        return Err(bad(format!("non-finite DMD losses {report:?}")));
    }
    Ok(report)
}

/// `x_g − (x̂_f − x̂_r) / (mean_valid |x_g − x̂_r| + ε)`, normalised per sample over the part's
/// supervised entries.
fn dmd_target(p: &Part, xg: &[f32], x_real: &[f32], x_fake: &[f32], eps: f32) -> Vec<f32> {
    let sup = p.supervised.to_vec();
    let per = p.per_sample().max(1);
    let mut target = xg.to_vec();
    for s in 0..xg.len() / per {
        let range = s * per..(s + 1) * per;
        let (mut n, mut acc) = (0.0f32, 0.0f32);
        for i in range.clone() {
            if sup[i] > 0.0 {
                n += 1.0;
                acc += (xg[i] - x_real[i]).abs();
            }
        }
        let norm = acc / n.max(1.0) + eps;
        for i in range {
            target[i] = xg[i] - (x_fake[i] - x_real[i]) / norm;
        }
    }
    target
}

/// A training error as the [`Distiller`](zima_core::distill::Distiller) trait reports it.
pub(crate) fn distill_err(name: &str, e: TrainError) -> ModelError {
    ModelError::Invalid { model: name.into(), message: e.to_string() }
}

pub(crate) fn bad(message: impl Into<String>) -> TrainError {
    TrainError::Sample { index: 0, message: message.into() }
}
