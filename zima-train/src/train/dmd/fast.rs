//! DMD of the Fast action head ([`FastDmd`]): the action term, each student step reading the
//! guidance of the same step of the frozen Slow's rollout.

use zima_core::distill::{Branch, DistillReport, DistillSchedule, Distiller, TrainBatch};
use zima_core::model::ModelError;
use zima_models::engine::optim::{AdamW, AdamWConfig};
use zima_models::engine::{Cpu, Graph, ParamStore, Var};
use zima_models::models::tokens::A;
use zima_models::models::FastDit;

use super::super::fast::{velocity, FastGroup};
use super::super::{Draws, FastSample, FastTrainer, TrainError};
use super::{bad, distill_err, dmd_update, DmdConfig, DmdNets, DmdReport, Net, Part};

/// DMD of a Fast head: the student inside a [`FastTrainer`] (with the frozen — possibly
/// distilled — Slow that supplies the guidance), the frozen teacher and the online fake score.
///
/// Fast step `j` of the student's rollout reads the guidance the Slow exported at its step `j`
/// (the Slow rollout runs `student_steps` steps too), as docs/design.md §6 prescribes; with a distilled
/// Slow in the trainer this is the guidance of the distilled 2-step rollout that is deployed.
pub struct FastDmd {
    /// The student and its optimiser (its `slow` supplies the guidance).
    pub student: FastTrainer,
    /// The real score (frozen teacher).
    pub real: FastDit,
    /// The fake score.
    pub fake: FastDit,
    /// The fake score's optimiser.
    pub fake_opt: AdamW,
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
        Self { student, real, fake, fake_opt: AdamW::new(AdamWConfig::default()), cfg }
    }

    /// One generator update and `fake_updates` fake-score updates on a whole global batch
    /// (sample `i` at position `i`).
    pub fn step(&mut self, batch: &[FastSample], step: u64) -> Result<DmdReport, TrainError> {
        let keys: Vec<u64> = (0..batch.len() as u64).collect();
        self.step_keyed(batch, &keys, step)
    }

    /// [`Self::step`], sample `i` drawing from the stream of `keys[i]`, its position in the
    /// step's global batch ([`crate::train::sample_rngs`]).
    pub fn step_keyed(&mut self, batch: &[FastSample], keys: &[u64], step: u64) -> Result<DmdReport, TrainError> {
        let cfg = self.cfg.clone();
        let mut sync = std::mem::take(&mut self.student.sync);
        let r = dmd_update(self, &cfg, batch, keys, step, &mut sync);
        self.student.sync = sync;
        r
    }
}

impl DmdNets for FastDmd {
    type Sample = FastSample;
    type Group = (FastGroup, Vec<Part>);

    fn groups(&self, batch: &[FastSample]) -> Vec<Vec<usize>> {
        self.student.groups(batch)
    }

    fn build(&self, batch: &[FastSample], idx: &[usize], draws: &mut Draws<'_>) -> Result<Self::Group, TrainError> {
        let grp = self.student.build_group(batch, idx, draws, false)?;
        let mut generated = vec![false; grp.b * grp.h * A];
        for s in 0..grp.b {
            for k in grp.prefix[s]..grp.valid {
                for d in 0..A {
                    generated[(s * grp.h + k) * A + d] = true;
                }
            }
        }
        let part = Part {
            shape: vec![grp.b, grp.h, A],
            clean: grp.clean.clone(),
            generated,
            supervised: grp.supervised.clone(),
        };
        Ok((grp, vec![part]))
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
        step: usize,
    ) -> Result<Vec<Var>, TrainError> {
        let dit = match net {
            Net::Student => &self.student.fast,
            Net::Real => &self.real,
            Net::Fake => &self.fake,
        };
        let x = x.first().ok_or_else(|| bad("the Fast group has no part"))?;
        // Fast step j reads Slow step j of the guidance
        Ok(vec![velocity(dit, g, &grp.0, x, sigma, &vec![step; grp.0.b])?])
    }

    fn anchor(&self, g: &mut Graph, grp: &Self::Group, draws: &mut Draws<'_>) -> Result<(Var, f32), TrainError> {
        self.student.supervised_loss(&self.student.fast, g, &grp.0, draws)
    }

    fn train_parts(&mut self, net: Net) -> Result<(&mut ParamStore, &mut AdamW), TrainError> {
        match net {
            Net::Student => Ok((self.student.fast.store_mut(), &mut self.student.opt)),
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

impl Distiller for FastDmd {
    fn name(&self) -> &str {
        "dmd-fast"
    }

    fn branch(&self) -> Branch {
        Branch::Fast
    }

    fn schedule(&self) -> DistillSchedule {
        self.cfg.distill_schedule()
    }

    /// Each clip of the batch becomes the Fast sample of its first transition (δ = 0): Slow
    /// context and Fast observation are the clip's first latent frame.
    fn update(&mut self, batch: &TrainBatch) -> Result<DistillReport, ModelError> {
        let samples = batch
            .samples
            .iter()
            .enumerate()
            .map(|(i, s)| fast_sample_of(i, s, self.student.fast.config().action.horizon))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| distill_err("dmd-fast", e))?;
        let step = self.student.opt.steps();
        let r = self.step(&samples, step).map_err(|e| distill_err("dmd-fast", e))?;
        Ok(DistillReport { step: step + 1, generator_loss: r.loss, fake_score_loss: r.fake })
    }
}

/// The Fast sample (δ = 0) of a unified training sample: the first latent frame as context and
/// observation, the first state, the chunk of all transitions concatenated.
fn fast_sample_of(i: usize, s: &zima_core::distill::TrainSample, horizon: usize) -> Result<FastSample, TrainError> {
    let e = |m: String| TrainError::Sample { index: i, message: m };
    let st = s.states.first().ok_or_else(|| e("a Fast sample needs states".into()))?;
    let first = super::super::sample::latent_frame(&s.latents, 0).map_err(|m| e(m.to_string()))?;
    let mask = st.mask;
    let mut chunk = zima_core::vectors::ActionChunk::zeros(horizon, mask);
    let mut k = 0;
    for c in &s.actions {
        for h in 0..c.horizon() {
            if k < horizon {
                chunk.step_mut(k).copy_from_slice(c.step(h));
                k += 1;
            }
        }
    }
    if k < horizon {
        return Err(e(format!("{k} actions, expected {horizon}")));
    }
    Ok(FastSample {
        slow_context: first.clone(),
        slow_state: st.clone(),
        obs: first,
        view_mask: s.view_mask,
        state: st.clone(),
        actions: chunk,
        text: s.text.clone(),
        context_key: None,
    })
}
