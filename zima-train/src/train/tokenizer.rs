//! The tokenizer's own training run (stage `tokenizer`): the causal VAE
//! ([`zima_models::tokenizers::CausalVae`]) trained on the canvas clips of the datasets, so the
//! later stages can name the result as their `[tokenizer] checkpoint`.
//!
//! Legend: `B` batch, `T = 1 + K·fpb` pixel frames of a clip, `3·Hrow × W` the three-row canvas.
//!
//! # Objective
//! `L = mean((decode(encode(x)) − x)²)` over every pixel of the clip `x [B, T, 3, 3·Hrow, W]`
//! (values in `[−1, 1]`), [`CausalVae::reconstruction_loss`]. **Decision**: no KL term — the
//! `CausalVae` is a deterministic autoencoder (its encoder outputs latents, not a posterior),
//! and the DiTs consume whatever latent scale it produces; a KL term would need a variance head
//! the module does not have. Padded canvas rows are constant pixels and reconstructed like the
//! rest (the VAE has no spatial mixing, so they cannot leak into the views' latents).
//!
//! Clips of one batch must share their frame count and canvas (the clip sampler guarantees it).

use zima_core::array::Array;
use zima_models::engine::optim::{clip_grad_norm, AdamW, AdamWConfig, LrSchedule};
use zima_models::engine::{Cpu, Graph, Tensor};
use zima_models::tokenizers::CausalVae;

use super::{StepReport, TrainError};

/// Tokenizer training settings.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VaeTrainConfig {
    /// Learning-rate schedule.
    pub schedule: LrSchedule,
    /// Global gradient-norm clip.
    pub clip_norm: f32,
    /// AdamW weight decay.
    pub weight_decay: f32,
}

impl Default for VaeTrainConfig {
    fn default() -> Self {
        Self { schedule: LrSchedule::WarmupConstant { peak: 1e-3, warmup: 20 }, clip_norm: 1.0, weight_decay: 0.0 }
    }
}

/// Trains a [`CausalVae`] by reconstruction.
pub struct VaeTrainer {
    /// The autoencoder being trained.
    pub vae: CausalVae,
    /// Its optimiser.
    pub opt: AdamW,
    /// Settings.
    pub cfg: VaeTrainConfig,
    cpu: Cpu,
    /// The gradient all-reduce over the job's ranks (one process: none).
    pub sync: crate::parallel::GradSync,
}

impl VaeTrainer {
    /// A trainer for `vae`; `threads` CPU threads.
    pub fn new(vae: CausalVae, cfg: VaeTrainConfig, threads: usize) -> Self {
        let opt = AdamW::new(AdamWConfig { weight_decay: cfg.weight_decay, ..AdamWConfig::default() });
        Self { vae, opt, cfg, cpu: Cpu::new(threads), sync: crate::parallel::GradSync::default() }
    }

    /// `[B, T, 3, H, W]` of clips `[T, 3, H, W]` (all the same shape, finite).
    fn stack(clips: &[Array]) -> Result<Tensor, TrainError> {
        let first = clips.first().ok_or_else(|| TrainError::Sample { index: 0, message: "empty batch".into() })?;
        let shape = first.shape().to_vec();
        if shape.len() != 4 || shape[1] != 3 {
            return Err(TrainError::Sample { index: 0, message: format!("clip {shape:?}, expected [T, 3, H, W]") });
        }
        let mut data = Vec::with_capacity(clips.len() * first.len());
        for (i, c) in clips.iter().enumerate() {
            if c.shape() != shape.as_slice() {
                return Err(TrainError::Sample {
                    index: i,
                    message: format!("clip {:?} in a batch of {shape:?}", c.shape()),
                });
            }
            if !c.all_finite() {
                return Err(TrainError::Sample { index: i, message: "non-finite pixels".into() });
            }
            data.extend_from_slice(c.data());
        }
        let mut dims = vec![clips.len()];
        dims.extend_from_slice(&shape);
        Ok(Tensor::from_vec(data, &dims)?)
    }

    /// One optimiser step on `clips` (`[T, 3, H, W]` each).
    pub fn step(&mut self, clips: &[Array], step: u64) -> Result<StepReport, TrainError> {
        let x = Self::stack(clips)?;
        self.vae.store_mut().zero_grad();
        let mut g = Graph::new(&self.cpu);
        let xv = g.constant("video", x)?;
        let l = self.vae.reconstruction_loss(&mut g, xv)?;
        let loss = g.value(l)?.item()?;
        self.sync.backward(g, l, self.vae.store_mut(), true)?;
        let grad_norm = clip_grad_norm(self.vae.store_mut(), self.cfg.clip_norm)?;
        let lr = self.cfg.schedule.lr(step);
        self.opt.step(self.vae.store_mut(), lr)?;
        Ok(StepReport { loss, loss_vid: loss, loss_act: 0.0, grad_norm, lr })
    }

    /// The reconstruction loss on `clips` without updating.
    pub fn eval(&self, clips: &[Array]) -> Result<f32, TrainError> {
        let x = Self::stack(clips)?;
        let mut g = Graph::no_grad(&self.cpu);
        let xv = g.constant("video", x)?;
        let l = self.vae.reconstruction_loss(&mut g, xv)?;
        Ok(g.value(l)?.item()?)
    }
}
