//! Distribution-matching step distillation (DMD, SPEC §6) of the Fast action head, 8 → 2
//! evaluations.
//!
//! Legend: `B` batch, `H` horizon, `A = 100`; `G` the student (deployed), `D_r` the frozen real
//! score (the teacher), `D_f` the online fake score (tracks the student).
//!
//! One generator update ([`FastDmd::step`]):
//! 1. The student samples with the truncated two-step UniPC schedule `σ_0 > σ_1 > 0`: one step
//!    `j ∈ {0, 1}` is drawn; the steps before it run without gradient; at step `j` the student's
//!    clean estimate `x_g = x_{σ_j} − σ_j·v_G(x_{σ_j})` keeps its gradient. Fast step `j` reads the
//!    Slow guidance of Slow step `j` (the Slow rollout runs two steps too).
//! 2. `x_g` is re-noised at `σ' ~ U(σ_min, σ_max)` (0.02, 0.98); `D_r` and `D_f` give clean
//!    estimates `x̂_r`, `x̂_f` at it.
//! 3. The DMD direction `g = (x̂_f − x̂_r) / (mean_valid |x_g − x̂_r| + ε)` (per sample, over the
//!    supervised dims) becomes a stop-gradient target: `L_dmd = ½·mse(x_g, sg(x_g − g))`, whose
//!    gradient in `x_g` is `g`.
//! 4. The generator loss is the supervised flow-matching anchor plus `L_dmd` (unit weights).
//! 5. `D_f` then takes `fake_updates` (5) plain flow-matching steps on the detached student
//!    samples (two time-scale update rule).
//!
//! The committed prefix and the RTC padding are handled as in [`super::fast`]: prefix steps are
//! clean inputs, only the supervised dims enter the losses and the normalisation.

use zima_core::scheduler::Scheduler;
use zima_models::engine::optim::{clip_grad_norm, AdamW, AdamWConfig, LrSchedule};
use zima_models::engine::{Graph, Rng, Tensor};
use zima_models::models::tokens::A;
use zima_models::models::FastDit;
use zima_models::schedulers::UniPcScheduler;

use super::fast::{velocity, FastGroup};
use super::{draw_sigma, step_rng, FastSample, FastTrainer, TrainError};

/// DMD settings.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DmdConfig {
    /// Student steps (2).
    pub student_steps: usize,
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

/// The losses of one DMD update.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct DmdReport {
    /// Generator loss (anchor + DMD).
    pub loss: f32,
    /// Supervised anchor part.
    pub anchor: f32,
    /// DMD part.
    pub dmd: f32,
    /// Mean fake-score loss of the update's `fake_updates` steps.
    pub fake: f32,
}

/// DMD of a Fast head: the student inside a [`FastTrainer`] (with the frozen Slow that supplies
/// the guidance), the frozen teacher and the online fake score.
pub struct FastDmd {
    /// The student and its optimiser (its `slow` supplies the guidance).
    pub student: FastTrainer,
    /// The real score (frozen teacher).
    pub real: FastDit,
    /// The fake score.
    pub fake: FastDit,
    fake_opt: AdamW,
    /// Settings.
    pub cfg: DmdConfig,
}

impl FastDmd {
    /// Starts from a trained `student` trainer: teacher and fake score are copies of its network.
    pub fn new(mut student: FastTrainer, cfg: DmdConfig) -> Self {
        student.cfg.guidance_steps = cfg.student_steps;
        student.cfg.seed = cfg.seed;
        student.cfg.schedule = cfg.schedule;
        let real = student.fast.clone();
        let fake = student.fast.clone();
        Self {
            student,
            real,
            fake,
            fake_opt: AdamW::new(AdamWConfig::default()),
            cfg,
        }
    }

    /// The student's truncated rollout up to step `j`: `(x at σ_j, σ_j)`.
    fn rollout_to(
        &self,
        grp: &FastGroup,
        j: usize,
        rng: &mut Rng,
    ) -> Result<(Vec<f32>, f32), TrainError> {
        let sched = UniPcScheduler::new(self.student.cfg.shift).map_err(|e| bad(e.to_string()))?;
        let sigmas = sched.sigmas(self.cfg.student_steps);
        let mut x = grp.clean.clone();
        for s in 0..grp.b {
            for k in grp.prefix[s]..grp.valid {
                for d in 0..A {
                    x[(s * grp.h + k) * A + d] = rng.normal() as f32;
                }
            }
        }
        let mut run = sched.start(self.cfg.student_steps).map_err(|e| bad(e.to_string()))?;
        for step in 0..j {
            let sigma = run.sigma().ok_or_else(|| bad("the schedule ended early"))?;
            let mut g = Graph::no_grad(&self.student.cpu);
            let v = velocity(&self.student.fast, &mut g, grp, &x, &vec![sigma; grp.b], &vec![step; grp.b])?;
            let v = g.value(v)?.to_vec();
            run.step(&v, &mut x).map_err(|e| bad(e.to_string()))?;
            restore_prefix(&mut x, grp);
        }
        Ok((x, sigmas.get(j).copied().unwrap_or(0.0)))
    }

    /// One generator update and `fake_updates` fake-score updates.
    pub fn step(&mut self, batch: &[FastSample], step: u64) -> Result<DmdReport, TrainError> {
        if batch.is_empty() {
            return Err(bad("empty batch"));
        }
        let mut rng = step_rng(self.cfg.seed, step);
        self.student.fast.store_mut().zero_grad();
        let (mut loss, mut anchor_sum, mut dmd_sum) = (0.0f32, 0.0f32, 0.0f32);
        let mut fakes: Vec<(FastGroup, Vec<f32>, usize, f32)> = Vec::new();
        for idx in self.student.groups(batch) {
            let w = idx.len() as f32 / batch.len() as f32;
            let grp = self.student.build_group(batch, &idx, &mut rng)?;
            let j = rng.below(self.cfg.student_steps.max(1) as u64) as usize;
            let (xj, sj) = self.rollout_to(&grp, j, &mut rng)?;
            // the student's clean estimate with gradient
            let mut g = Graph::new(&self.student.cpu);
            let v = velocity(&self.student.fast, &mut g, &grp, &xj, &vec![sj; grp.b], &vec![j; grp.b])?;
            let xc = g.constant("x_j", Tensor::from_vec(xj.clone(), &[grp.b, grp.h, A])?)?;
            let sv = g.scale(v, sj)?;
            let xg = g.sub(xc, sv)?;
            let xg_val = g.value(xg)?.to_vec();
            // re-noise and score with the real and fake networks
            let (lo, hi) = self.cfg.sigma_range;
            let mut xr = grp.clean.clone();
            let mut sig = Vec::with_capacity(grp.b);
            for s in 0..grp.b {
                let sp = lo + (hi - lo) * rng.uniform() as f32;
                sig.push(sp);
                for k in grp.prefix[s]..grp.valid {
                    for d in 0..A {
                        let i = (s * grp.h + k) * A + d;
                        xr[i] = (1.0 - sp) * xg_val[i] + sp * rng.normal() as f32;
                    }
                }
            }
            let js = vec![j; grp.b];
            let clean_est = |dit: &FastDit| -> Result<Vec<f32>, TrainError> {
                let mut g = Graph::no_grad(&self.student.cpu);
                let v = velocity(dit, &mut g, &grp, &xr, &sig, &js)?;
                let v = g.value(v)?.to_vec();
                Ok((0..v.len()).map(|i| xr[i] - sig[i / (grp.h * A)] * v[i]).collect())
            };
            let x_real = clean_est(&self.real)?;
            let x_fake = clean_est(&self.fake)?;
            let sup = grp.supervised.to_vec();
            let mut target = xg_val.clone();
            let per = grp.h * A;
            for s in 0..grp.b {
                let range = s * per..(s + 1) * per;
                let (mut n, mut acc) = (0.0f32, 0.0f32);
                for i in range.clone() {
                    if sup[i] > 0.0 {
                        n += 1.0;
                        acc += (xg_val[i] - x_real[i]).abs();
                    }
                }
                let norm = acc / n.max(1.0) + self.cfg.eps;
                for i in range {
                    target[i] = xg_val[i] - (x_fake[i] - x_real[i]) / norm;
                }
            }
            let t = g.constant("dmd_target", Tensor::from_vec(target, &[grp.b, grp.h, A])?)?;
            let ld = g.masked_mse(xg, t, &grp.supervised)?;
            let ld = g.scale(ld, 0.5)?;
            let (la, la_val) = self.student.supervised_loss(&self.student.fast, &mut g, &grp, &mut rng)?;
            let ld_val = g.value(ld)?.item()?;
            let total = g.add(la, ld)?;
            let total = g.scale(total, w)?;
            loss += g.value(total)?.item()?;
            anchor_sum += w * la_val;
            dmd_sum += w * ld_val;
            g.backward(total, self.student.fast.store_mut())?;
            fakes.push((grp, xg_val, j, w));
        }
        clip_grad_norm(self.student.fast.store_mut(), self.cfg.clip_norm)?;
        let lr = self.cfg.schedule.lr(step);
        self.student.opt.step(self.student.fast.store_mut(), lr)?;
        // the fake score tracks the (detached) student samples
        let mut fake_sum = 0.0f32;
        for u in 0..self.cfg.fake_updates {
            self.fake.store_mut().zero_grad();
            for (grp, xs, j, w) in &fakes {
                let mut x = grp.clean.clone();
                let mut target = vec![0.0f32; x.len()];
                let mut sig = Vec::with_capacity(grp.b);
                for s in 0..grp.b {
                    let sg = draw_sigma(&mut rng, self.student.cfg.shift);
                    sig.push(sg);
                    for k in grp.prefix[s]..grp.valid {
                        for d in 0..A {
                            let i = (s * grp.h + k) * A + d;
                            let e = rng.normal() as f32;
                            target[i] = e - xs[i];
                            x[i] = (1.0 - sg) * xs[i] + sg * e;
                        }
                    }
                }
                let mut g = Graph::new(&self.student.cpu);
                let v = velocity(&self.fake, &mut g, grp, &x, &sig, &vec![*j; grp.b])?;
                let t = g.constant("fake_target", Tensor::from_vec(target, &[grp.b, grp.h, A])?)?;
                let l = g.masked_mse(v, t, &grp.supervised)?;
                let l = g.scale(l, *w)?;
                fake_sum += g.value(l)?.item()?;
                g.backward(l, self.fake.store_mut())?;
            }
            clip_grad_norm(self.fake.store_mut(), self.cfg.clip_norm)?;
            let flr = self.cfg.fake_schedule.lr(step * self.cfg.fake_updates as u64 + u as u64);
            self.fake_opt.step(self.fake.store_mut(), flr)?;
        }
        Ok(DmdReport {
            loss,
            anchor: anchor_sum,
            dmd: dmd_sum,
            fake: fake_sum / self.cfg.fake_updates.max(1) as f32,
        })
    }
}

fn restore_prefix(x: &mut [f32], grp: &FastGroup) {
    for s in 0..grp.b {
        for k in 0..grp.prefix[s] {
            for d in 0..A {
                let i = (s * grp.h + k) * A + d;
                x[i] = grp.clean[i];
            }
        }
    }
}

fn bad(message: impl Into<String>) -> TrainError {
    TrainError::Sample {
        index: 0,
        message: message.into(),
    }
}
