//! DMD of the Slow world model (docs/design.md §6), 8 → 2 evaluations: the first half of the sequential
//! distillation (Slow first, frozen, then the Fast head reading its per-step guidance).
//!
//! The machinery (truncated rollout with one step drawn for the gradient, re-noising, the
//! normalised direction, the fake-score TTUR loop) is [`super`]'s; this module supplies the
//! Slow specifics:
//! * **What is generated**: the video targets `z_i` of every transition and their actions `a_i`,
//!   jointly, in the block-causal training layout (teacher-forced clean contexts `c_≤i`). All
//!   targets of a sample share the σ of the denoising step (as in a rollout), so transition `i`
//!   is exactly a rollout from the context `c_≤i` — the `K` transitions of a clip are `K`
//!   rollouts distilled in one pass. Transition 0 is what the deployed Slow runs from one
//!   observation.
//! * **DMD terms**: one for the video targets (over the tokens of valid views) and one for the
//!   actions (over the valid slots and steps), each with its own normalisation, unit weights,
//!   plus the supervised flow-matching anchor of the trainer (`λ_vid·L_vid + λ_act·L_act`).
//! * **Networks**: the student is a [`SlowTrainer`] (its optimiser is the generator's), the
//!   real score a frozen copy of the post-trained Slow, the fake score an online copy.

use zima_core::distill::{Branch, DistillReport, DistillSchedule, Distiller, TrainBatch};
use zima_core::model::ModelError;
use zima_models::engine::optim::{AdamW, AdamWConfig};
use zima_models::engine::{Cpu, Graph, ParamStore, Tensor, Var};
use zima_models::models::tokens::A;
use zima_models::models::SlowDit;

use super::super::slow::{slow_velocity, SlowGroup};
use super::super::{Draws, SlowSample, SlowTrainer, TrainError};
use super::{bad, distill_err, dmd_update, DmdConfig, DmdNets, DmdReport, Net, Part};

/// DMD of a Slow DiT: the student inside a [`SlowTrainer`], the frozen teacher, the fake score.
pub struct SlowDmd {
    /// The student and its optimiser.
    pub student: SlowTrainer,
    /// The real score (frozen teacher).
    pub real: SlowDit,
    /// The fake score.
    pub fake: SlowDit,
    /// The fake score's optimiser.
    pub fake_opt: AdamW,
    /// Settings.
    pub cfg: DmdConfig,
}

impl SlowDmd {
    /// Starts from a trained `student` trainer (stage III): teacher and fake score are copies.
    pub fn new(mut student: SlowTrainer, cfg: DmdConfig) -> Self {
        student.cfg.seed = cfg.seed;
        student.cfg.schedule = cfg.schedule;
        student.cfg.video_only = false;
        let real = student.dit.clone();
        let fake = student.dit.clone();
        Self { student, real, fake, fake_opt: AdamW::new(AdamWConfig::default()), cfg }
    }

    /// One generator update and `fake_updates` fake-score updates on a whole global batch
    /// (sample `i` at position `i`).
    pub fn step(&mut self, batch: &[SlowSample], step: u64) -> Result<DmdReport, TrainError> {
        let keys: Vec<u64> = (0..batch.len() as u64).collect();
        self.step_keyed(batch, &keys, step)
    }

    /// [`Self::step`], sample `i` drawing from the stream of `keys[i]`, its position in the
    /// step's global batch ([`crate::train::sample_rngs`]).
    pub fn step_keyed(&mut self, batch: &[SlowSample], keys: &[u64], step: u64) -> Result<DmdReport, TrainError> {
        let cfg = self.cfg.clone();
        let mut sync = std::mem::take(&mut self.student.sync);
        let r = dmd_update(self, &cfg, batch, keys, step, &mut sync);
        self.student.sync = sync;
        r
    }
}

/// The generated parts of a Slow group: video targets (and actions).
fn slow_parts(grp: &SlowGroup) -> Result<Vec<Part>, TrainError> {
    let (b, tz, dz) = (grp.b, grp.tz(), grp.dz);
    let mv = grp.mask_v.to_vec();
    let sup: Vec<f32> = mv.iter().flat_map(|m| std::iter::repeat_n(*m, dz)).collect();
    let clean = grp.clean_targets();
    let mut parts = vec![Part {
        shape: vec![b, tz, dz],
        generated: vec![true; clean.len()],
        clean,
        supervised: Tensor::from_vec(sup, &[b, tz, dz])?,
    }];
    if let (Some(a), Some(ma)) = (&grp.clean_actions, &grp.mask_a) {
        parts.push(Part {
            shape: vec![b, grp.na_tokens, A],
            clean: a.clone(),
            generated: vec![true; a.len()],
            supervised: ma.clone(),
        });
    }
    Ok(parts)
}

impl DmdNets for SlowDmd {
    type Sample = SlowSample;
    type Group = (SlowGroup, Vec<Part>);

    fn groups(&self, batch: &[SlowSample]) -> Vec<Vec<usize>> {
        self.student.groups(batch)
    }

    fn build(&self, batch: &[SlowSample], idx: &[usize], _draws: &mut Draws<'_>) -> Result<Self::Group, TrainError> {
        let grp = self.student.clean_group(batch, idx)?;
        let parts = slow_parts(&grp)?;
        Ok((grp, parts))
    }

    fn parts<'g>(&self, grp: &'g Self::Group) -> &'g [Part] {
        &grp.1
    }

    fn len(&self, grp: &Self::Group) -> usize {
        grp.0.b
    }

    fn velocity(
        &self,
        net: Net,
        g: &mut Graph,
        grp: &Self::Group,
        x: &[Vec<f32>],
        sigma: &[f32],
        _step: usize,
    ) -> Result<Vec<Var>, TrainError> {
        let dit = match net {
            Net::Student => &self.student.dit,
            Net::Real => &self.real,
            Net::Fake => &self.fake,
        };
        let xz = x.first().ok_or_else(|| bad("the Slow group has no video part"))?;
        let (pv, pa) = slow_velocity(dit, g, &grp.0, xz, x.get(1).map(|v| v.as_slice()), &|s, _| sigma[s])?;
        let mut out = vec![pv];
        if x.len() > 1 {
            out.push(pa.ok_or_else(|| bad("the Slow pass returned no actions"))?);
        }
        Ok(out)
    }

    fn anchor(&self, g: &mut Graph, grp: &Self::Group, draws: &mut Draws<'_>) -> Result<(Var, f32), TrainError> {
        let (l, _, _) = self.student.group_loss(&self.student.dit, g, &grp.0, draws)?;
        let v = g.value(l)?.item()?;
        Ok((l, v))
    }

    fn train_parts(&mut self, net: Net) -> Result<(&mut ParamStore, &mut AdamW), TrainError> {
        match net {
            Net::Student => Ok((self.student.dit.store_mut(), &mut self.student.opt)),
            Net::Fake => Ok((self.fake.store_mut(), &mut self.fake_opt)),
            Net::Real => Err(bad("the real score is frozen")),
        }
    }

    fn shift(&self) -> f64 {
        self.student.cfg.shift
    }

    fn cpu(&self) -> &Cpu {
        &self.student.cpu
    }
}

impl Distiller for SlowDmd {
    fn name(&self) -> &str {
        "dmd-slow"
    }

    fn branch(&self) -> Branch {
        Branch::Slow
    }

    fn schedule(&self) -> DistillSchedule {
        self.cfg.distill_schedule()
    }

    fn update(&mut self, batch: &TrainBatch) -> Result<DistillReport, ModelError> {
        let samples: Vec<SlowSample> = batch
            .samples
            .iter()
            .map(|s| SlowSample {
                latents: s.latents.clone(),
                view_mask: s.view_mask,
                states: (!s.states.is_empty()).then(|| s.states.clone()),
                actions: (!s.actions.is_empty()).then(|| s.actions.clone()),
                text: s.text.clone(),
            })
            .collect();
        let step = self.student.opt.steps();
        let r = self.step(&samples, step).map_err(|e| distill_err("dmd-slow", e))?;
        Ok(DistillReport { step: step + 1, generator_loss: r.loss, fake_score_loss: r.fake })
    }
}
