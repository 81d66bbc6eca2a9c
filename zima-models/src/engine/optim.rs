//! AdamW, global-norm gradient clipping, learning-rate schedules, optimiser state save/load.
//!
//! AdamW follows PyTorch's `torch.optim.AdamW` exactly (decoupled decay `p ← p·(1 − lr·wd)`,
//! bias-corrected moments, `eps` added after the square root). Moment buffers are laid out like
//! the gradient buckets (one `Vec` per trainable parameter, in registration order).

use std::collections::HashMap;

use rayon::prelude::*;

use super::error::{EngineError, Result};
use super::io::{load_safetensors_bytes, save_safetensors_bytes};
use super::param::ParamStore;
use super::tensor::Tensor;

/// AdamW hyper-parameters.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AdamWConfig {
    /// Learning rate (the schedule's value overrides it per step when used).
    pub lr: f32,
    /// First-moment decay.
    pub beta1: f32,
    /// Second-moment decay.
    pub beta2: f32,
    /// Denominator epsilon.
    pub eps: f32,
    /// Decoupled weight decay.
    pub weight_decay: f32,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self { lr: 1e-4, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.01 }
    }
}

/// The AdamW optimiser state.
#[derive(Debug)]
pub struct AdamW {
    /// Hyper-parameters.
    pub cfg: AdamWConfig,
    step: u64,
    m: HashMap<String, Vec<f32>>,
    v: HashMap<String, Vec<f32>>,
}

impl AdamW {
    /// A fresh optimiser.
    pub fn new(cfg: AdamWConfig) -> Self {
        Self { cfg, step: 0, m: HashMap::new(), v: HashMap::new() }
    }

    /// Steps taken so far.
    pub fn steps(&self) -> u64 {
        self.step
    }

    /// One update of every trainable parameter with learning rate `lr` using the gradients in
    /// `store`. Fails (before changing anything) if a gradient is NaN/Inf, naming the parameter.
    pub fn step(&mut self, store: &mut ParamStore, lr: f32) -> Result<()> {
        let ids: Vec<_> = store.ids().filter(|id| !store.is_frozen(*id).unwrap_or(true)).collect();
        for id in &ids {
            if let Some(g) = store.grad(*id) {
                if super::cpu::simd::all_finite(g) {
                    continue;
                }
                if let Some(i) = g.iter().position(|v| !v.is_finite()) {
                    return Err(EngineError::NonFinite {
                        tensor: format!("grad of {}", store.name(*id)?),
                        context: format!("AdamW step, flat index {i}"),
                    });
                }
            }
        }
        self.step += 1;
        let c = self.cfg;
        let t = self.step as i32;
        let bc1 = 1.0 - (c.beta1 as f64).powi(t);
        let bc2 = 1.0 - (c.beta2 as f64).powi(t);
        let step_size = (lr as f64 / bc1) as f32;
        let bc2_sqrt = bc2.sqrt() as f32;
        for id in ids {
            let name = store.name(id)?.to_string();
            let decay = store.decays(id)?;
            let n = store.value(id)?.numel();
            let m = self.m.entry(name.clone()).or_insert_with(|| vec![0.0; n]);
            let v = self.v.entry(name.clone()).or_insert_with(|| vec![0.0; n]);
            if m.len() != n || v.len() != n {
                return Err(EngineError::Metadata {
                    file: "<optimizer>".into(),
                    key: name,
                    msg: "moment size differs from parameter".into(),
                });
            }
            let Some((p, g)) = store.value_and_grad_mut(id) else {
                continue;
            };
            let wd = if decay { 1.0 - lr * c.weight_decay } else { 1.0 };
            const CH: usize = 1 << 15;
            p.par_chunks_mut(CH).zip(m.par_chunks_mut(CH)).zip(v.par_chunks_mut(CH)).zip(g.par_chunks(CH)).for_each(
                |(((p, m), v), g)| {
                    // zipped (no per-index bounds checks), so the update vectorises
                    for (((p, m), v), g) in p.iter_mut().zip(m.iter_mut()).zip(v.iter_mut()).zip(g) {
                        *p *= wd;
                        *m = c.beta1 * *m + (1.0 - c.beta1) * g;
                        *v = c.beta2 * *v + (1.0 - c.beta2) * g * g;
                        let denom = v.sqrt() / bc2_sqrt + c.eps;
                        *p -= step_size * *m / denom;
                    }
                },
            );
        }
        Ok(())
    }

    /// Serialise the state (moments per parameter, step, hyper-parameters) as safetensors bytes.
    pub fn state_to_bytes(&self) -> Result<Vec<u8>> {
        let mut tensors = Vec::new();
        let mut names: Vec<&String> = self.m.keys().collect();
        names.sort();
        for n in names {
            let (Some(m), Some(v)) = (self.m.get(n), self.v.get(n)) else {
                continue;
            };
            tensors.push((format!("m.{n}"), Tensor::from_vec(m.clone(), &[m.len()])?));
            tensors.push((format!("v.{n}"), Tensor::from_vec(v.clone(), &[v.len()])?));
        }
        let mut meta = HashMap::new();
        meta.insert("format".to_string(), "zima-adamw-v1".to_string());
        meta.insert("step".to_string(), self.step.to_string());
        meta.insert("config".to_string(), serde_json::to_string(&self.cfg).unwrap_or_default());
        save_safetensors_bytes(&tensors, Some(meta))
    }

    /// Restore a state written by [`AdamW::state_to_bytes`]; moment sizes are checked against
    /// `store` (unknown parameter names are an error).
    pub fn load_state_bytes(bytes: &[u8], store: &ParamStore) -> Result<Self> {
        let file = load_safetensors_bytes(bytes)?;
        let meta = |k: &str| -> Result<String> {
            file.metadata.get(k).cloned().ok_or_else(|| EngineError::Metadata {
                file: "<optimizer>".into(),
                key: k.into(),
                msg: "missing".into(),
            })
        };
        if meta("format")? != "zima-adamw-v1" {
            return Err(EngineError::Metadata {
                file: "<optimizer>".into(),
                key: "format".into(),
                msg: "expected zima-adamw-v1".into(),
            });
        }
        let step: u64 = meta("step")?.parse().map_err(|_| EngineError::Metadata {
            file: "<optimizer>".into(),
            key: "step".into(),
            msg: "not an integer".into(),
        })?;
        let cfg: AdamWConfig = serde_json::from_str(&meta("config")?).map_err(|e| EngineError::Metadata {
            file: "<optimizer>".into(),
            key: "config".into(),
            msg: e.to_string(),
        })?;
        let mut opt = AdamW { cfg, step, m: HashMap::new(), v: HashMap::new() };
        for (key, t) in file.tensors {
            let (kind, name) = match key.split_once('.') {
                Some(x) => x,
                None => return Err(EngineError::UnexpectedTensor { file: "<optimizer>".into(), name: key }),
            };
            let id = store
                .id(name)
                .map_err(|_| EngineError::UnexpectedTensor { file: "<optimizer>".into(), name: key.clone() })?;
            let n = store.value(id)?.numel();
            if t.numel() != n {
                return Err(EngineError::TensorShape {
                    file: "<optimizer>".into(),
                    name: key.clone(),
                    expected: vec![n],
                    got: t.shape().to_vec(),
                });
            }
            match kind {
                "m" => opt.m.insert(name.to_string(), t.to_vec()),
                "v" => opt.v.insert(name.to_string(), t.to_vec()),
                _ => return Err(EngineError::UnexpectedTensor { file: "<optimizer>".into(), name: key }),
            };
        }
        Ok(opt)
    }
}

/// Global L2 norm of all trainable gradients (computed in f64).
pub fn grad_global_norm(store: &ParamStore) -> f32 {
    use rayon::prelude::*;
    // fixed chunks summed in parallel, then in chunk order: the same f64 result for any thread
    // count; 8 lanes per chunk so the squares vectorise
    const CH: usize = 1 << 15;
    let chunks: Vec<&[f32]> = store.grad_buckets().iter().flat_map(|b| b.chunks(CH)).collect();
    let partial: Vec<f64> = chunks
        .par_iter()
        .map(|c| {
            let mut acc = [0.0f64; 8];
            let mut it = c.chunks_exact(8);
            for v in &mut it {
                for (a, x) in acc.iter_mut().zip(v) {
                    *a += (*x as f64) * (*x as f64);
                }
            }
            let tail: f64 = it.remainder().iter().map(|x| (*x as f64) * (*x as f64)).sum();
            acc.iter().sum::<f64>() + tail
        })
        .collect();
    partial.iter().sum::<f64>().sqrt() as f32
}

/// Clip gradients to global norm `max_norm` (PyTorch `clip_grad_norm_`: scale by
/// `max_norm / (norm + 1e-6)` when that is below 1). Returns the norm before clipping; a
/// non-finite norm is an error.
pub fn clip_grad_norm(store: &mut ParamStore, max_norm: f32) -> Result<f32> {
    let n = grad_global_norm(store);
    if !n.is_finite() {
        return Err(EngineError::NonFinite {
            tensor: "gradients".into(),
            context: "clip_grad_norm: global norm".into(),
        });
    }
    let coef = max_norm / (n + 1e-6);
    if coef < 1.0 {
        store.scale_grads(coef);
    }
    Ok(n)
}

/// Learning-rate schedules.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum LrSchedule {
    /// A fixed rate.
    Constant {
        /// The rate.
        lr: f32,
    },
    /// Linear warmup from 0 to `peak` over `warmup` steps, then constant.
    WarmupConstant {
        /// Rate after warmup.
        peak: f32,
        /// Warmup steps.
        warmup: u64,
    },
    /// Linear warmup, then cosine decay to `min_lr` at `total` steps (held there after).
    WarmupCosine {
        /// Rate after warmup.
        peak: f32,
        /// Final rate.
        min_lr: f32,
        /// Warmup steps.
        warmup: u64,
        /// Total steps.
        total: u64,
    },
}

impl LrSchedule {
    /// Rate for the 0-based step `step`.
    ///
    /// ```
    /// use zima_models::engine::optim::LrSchedule;
    /// let s = LrSchedule::WarmupCosine { peak: 1.0, min_lr: 0.0, warmup: 10, total: 110 };
    /// assert!((s.lr(4) - 0.5).abs() < 1e-6);
    /// assert!((s.lr(60) - 0.5).abs() < 1e-6);
    /// ```
    pub fn lr(&self, step: u64) -> f32 {
        let warm = |peak: f32, warmup: u64| -> Option<f32> {
            (step < warmup).then(|| peak * (step + 1) as f32 / warmup as f32)
        };
        match *self {
            LrSchedule::Constant { lr } => lr,
            LrSchedule::WarmupConstant { peak, warmup } => warm(peak, warmup).unwrap_or(peak),
            LrSchedule::WarmupCosine { peak, min_lr, warmup, total } => {
                if let Some(v) = warm(peak, warmup) {
                    return v;
                }
                let span = total.saturating_sub(warmup).max(1) as f32;
                let p = ((step - warmup) as f32 / span).min(1.0);
                min_lr + 0.5 * (peak - min_lr) * (1.0 + (std::f32::consts::PI * p).cos())
            }
        }
    }
}
