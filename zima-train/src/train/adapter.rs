//! Learned lightweight encoders/decoders for an embodiment new to the model (docs/design.md §5, stage III):
//! a per-embodiment [`NativeAdapter`] between the robot's native control space and the model's
//! unified 100-D slots, trained jointly with the Slow specialisation ([`AdaptedPost`]).
//!
//! Legend: `n` native state dims, `d` native action dims, `w` unified slots the adapter writes
//! (`slots`, e.g. the slots of the closest known robot), `B` batch, `K` transitions, `na = H/K`.
//!
//! # What is learned
//! Four affine maps on natively normalised vectors (`x̄ = (x − shift) / scale`, the statistics
//! fixed from the data when the adapter is created):
//! * `state_enc [w, n]`: native state → unified state values on `slots`;
//!   `state_dec [n, w]` back (trains the state code by reconstruction);
//! * `action_enc [w, d]`: one native action step → unified action values on `slots`;
//!   `action_dec [d, w]`: unified → native action step.
//!
//! Actions are chunk-relative in native space when `relative` (native action and state share
//! their dimension — joint-position control): `ā_h = norm(a_h − q_0)`; absolute otherwise.
//! Encoders start as the identity embedding of the first `min(n|d, w)` native dims into the
//! slots and decoders as its transpose, so `dec ∘ enc = I` before training.
//!
//! # Where it plugs in
//! At the embodiment boundary: training samples get their unified states/actions from
//! [`NativeAdapter::encode_state`] / [`NativeAdapter::encode_actions`] (instead of the URDF
//! slot mapping, which a new robot may not have), and the model's unified output chunk is
//! turned into native commands by [`NativeAdapter::decode_actions`]. The unified codes are
//! already normalised (the global [`zima_core::normalizer::Normalizer`] is bypassed for them).
//!
//! # Joint training ([`AdaptedPost::step`])
//! 1. The codes `u = sg(enc(ā))`, `s = sg(state_enc(q̄))` feed an ordinary Slow step (flow
//!    matching in unified space; frozen Slow parts as the trainer's store says). Stop-gradient:
//!    the Slow's loss cannot shrink the codes.
//! 2. The adapter step: `L = λ_nat·mse(dec(û), ā) + λ_rec·(mse(dec(enc(ā)), ā) +
//!    mse(state_dec(state_enc(q̄)), q̄))` where `û` are the Slow's clean action estimates
//!    `x_σ − σ·v̂` of that step (detached): the **native-space loss** trains the decoder to read
//!    the model's predictions into native commands, reconstruction keeps the codes informative.
//!
//! # Saving and loading
//! `<post run>/adapter.safetensors` (format `zima.native_adapter.v1`, the [`AdapterConfig`] with
//! its statistics as JSON metadata, tensors `state_enc.weight`, …), written by
//! [`NativeAdapter::save`] next to the Slow checkpoint; [`NativeAdapter::load`] restores it
//! strictly at inference, and the run checkpoint carries it as group `adapter` (with its
//! optimiser, and the config with its statistics in `extra.adapter`) for exact resume.
//!
//! # From config
//! `zima train` with `stage = "post"` and `[train] adapter = { slots = […], … }` runs
//! [`AdaptedPost`] on the datasets' native clips (keys in [`super::runner`]); a pipeline's
//! `[policy] adapter = "<run>/adapter.safetensors"` makes `zima_runtime::policy::PipelinePolicy`
//! encode states and prefixes and decode chunks through it.

use std::path::Path;

use zima_core::embodiment::NativeChunk;
use zima_core::slots::Mask;
use zima_core::vectors::{ActionChunk, StateVec};
use zima_models::engine::blocks::LinearIds;
use zima_models::engine::io::load_safetensors;
use zima_models::engine::optim::{clip_grad_norm, AdamW, AdamWConfig, LrSchedule};
use zima_models::engine::{Cpu, Graph, ParamStore, Rng, Tensor, Var};
use zima_models::models::tokens::A;

use super::{SlowSample, SlowTrainer, StepReport, TrainError};

/// Format of an adapter file.
pub const ADAPTER_FORMAT: &str = "zima.native_adapter.v1";

/// Sizes, slots and native statistics of a [`NativeAdapter`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdapterConfig {
    /// The embodiment it serves.
    pub embodiment: String,
    /// Native state dims `n`.
    pub state_dim: usize,
    /// Native action dims `d`.
    pub action_dim: usize,
    /// Unified coordinates written (ascending, `< 100`).
    pub slots: Vec<usize>,
    /// Actions relative to the chunk's first state (`d == n`).
    pub relative: bool,
    /// Native state normalisation `[n]` each.
    pub state_shift: Vec<f32>,
    /// Native state scale `[n]` (> 0).
    pub state_scale: Vec<f32>,
    /// Native action normalisation `[d]`.
    pub action_shift: Vec<f32>,
    /// Native action scale `[d]` (> 0).
    pub action_scale: Vec<f32>,
}

fn err(message: impl Into<String>) -> TrainError {
    TrainError::Sample { index: 0, message: format!("native adapter: {}", message.into()) }
}

/// Mean and spread (std, at least 1e-3) per dim of rows.
fn stats(rows: &[Vec<f64>], dim: usize) -> (Vec<f32>, Vec<f32>) {
    let n = rows.len().max(1) as f64;
    let mut mean = vec![0.0f64; dim];
    for r in rows {
        for (m, x) in mean.iter_mut().zip(r) {
            *m += x / n;
        }
    }
    let mut var = vec![0.0f64; dim];
    for r in rows {
        for ((v, x), m) in var.iter_mut().zip(r).zip(&mean) {
            *v += (x - m) * (x - m) / n;
        }
    }
    (mean.iter().map(|m| *m as f32).collect(), var.iter().map(|v| (v.sqrt().max(1e-3)) as f32).collect())
}

impl AdapterConfig {
    /// A config with statistics from native `(state, action chunk)` pairs (`relative` when the
    /// dimensions agree).
    pub fn from_data(
        embodiment: &str,
        slots: Vec<usize>,
        data: &[(Vec<f64>, NativeChunk)],
    ) -> Result<Self, TrainError> {
        Self::from_data_with(embodiment, slots, None, data)
    }

    /// [`AdapterConfig::from_data`] with the action convention chosen: `relative = Some(r)`
    /// forces it (relative needs `d == n`), `None` picks relative when the dimensions agree.
    pub fn from_data_with(
        embodiment: &str,
        slots: Vec<usize>,
        relative: Option<bool>,
        data: &[(Vec<f64>, NativeChunk)],
    ) -> Result<Self, TrainError> {
        let (q0, c0) = data.first().ok_or_else(|| err("no data to fit the statistics"))?;
        let (n, d) = (q0.len(), c0.dim);
        let relative = relative.unwrap_or(n == d);
        if relative && n != d {
            return Err(err(format!("relative actions need the native action dim ({d}) to equal the state dim ({n})")));
        }
        let states: Vec<Vec<f64>> = data.iter().map(|(q, _)| q.clone()).collect();
        let mut acts = Vec::new();
        for (q, c) in data {
            if q.len() != n || c.dim != d || c.dim == 0 || c.values.len() % c.dim != 0 {
                return Err(err(format!("inconsistent native sizes (state {}, action dim {})", q.len(), c.dim)));
            }
            for step in c.values.chunks(d) {
                acts.push(step.iter().enumerate().map(|(i, a)| if relative { a - q[i] } else { *a }).collect());
            }
        }
        let (state_shift, state_scale) = stats(&states, n);
        let (action_shift, action_scale) = stats(&acts, d);
        let cfg = Self {
            embodiment: embodiment.into(),
            state_dim: n,
            action_dim: d,
            slots,
            relative,
            state_shift,
            state_scale,
            action_shift,
            action_scale,
        };
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks every constraint, naming the field.
    pub fn validate(&self) -> Result<(), TrainError> {
        if self.state_dim == 0 || self.action_dim == 0 || self.slots.is_empty() {
            return Err(err("state_dim, action_dim and slots must be non-empty"));
        }
        if self.slots.windows(2).any(|w| w[0] >= w[1]) || self.slots.iter().any(|s| *s >= A) {
            return Err(err(format!("slots must be ascending unified coordinates < {A}, got {:?}", self.slots)));
        }
        if self.relative && self.state_dim != self.action_dim {
            return Err(err("relative actions need action_dim == state_dim"));
        }
        for (name, v, len) in [
            ("state_shift", &self.state_shift, self.state_dim),
            ("state_scale", &self.state_scale, self.state_dim),
            ("action_shift", &self.action_shift, self.action_dim),
            ("action_scale", &self.action_scale, self.action_dim),
        ] {
            if v.len() != len || v.iter().any(|x| !x.is_finite()) {
                return Err(err(format!("{name} must hold {len} finite values")));
            }
        }
        if self.state_scale.iter().chain(&self.action_scale).any(|s| *s <= 0.0) {
            return Err(err("scales must be positive"));
        }
        Ok(())
    }
}

/// The learned native ↔ unified maps of one embodiment (see the [module docs](self)).
#[derive(Debug, Clone)]
pub struct NativeAdapter {
    cfg: AdapterConfig,
    store: ParamStore,
    state_enc: LinearIds,
    state_dec: LinearIds,
    action_enc: LinearIds,
    action_dec: LinearIds,
}

/// Identity embedding `[out, in]` (1 on the diagonal).
fn eye(out: usize, inp: usize) -> Tensor {
    let mut v = vec![0.0f32; out * inp];
    for i in 0..out.min(inp) {
        v[i * inp + i] = 1.0;
    }
    Tensor::from_vec(v, &[out, inp]).unwrap_or_else(|_| Tensor::zeros(&[out, inp]))
}

impl NativeAdapter {
    /// A fresh adapter (encoders: identity embedding; decoders: its transpose; zero biases).
    pub fn new(cfg: AdapterConfig, seed: u64) -> Result<Self, TrainError> {
        cfg.validate()?;
        let mut store = ParamStore::new();
        let mut rng = Rng::new(seed);
        let (n, d, w) = (cfg.state_dim, cfg.action_dim, cfg.slots.len());
        let state_enc = LinearIds::init(&mut store, "state_enc", n, w, &mut rng)?;
        let state_dec = LinearIds::init(&mut store, "state_dec", w, n, &mut rng)?;
        let action_enc = LinearIds::init(&mut store, "action_enc", d, w, &mut rng)?;
        let action_dec = LinearIds::init(&mut store, "action_dec", w, d, &mut rng)?;
        for (l, o, i) in [(state_enc, w, n), (state_dec, n, w), (action_enc, w, d), (action_dec, d, w)] {
            store.set_value(l.weight, eye(o, i))?;
            store.set_value(l.bias, Tensor::zeros(&[o]))?;
        }
        Ok(Self { cfg, store, state_enc, state_dec, action_enc, action_dec })
    }

    /// The config.
    pub fn config(&self) -> &AdapterConfig {
        &self.cfg
    }

    /// The parameters.
    pub fn store(&self) -> &ParamStore {
        &self.store
    }

    /// The parameters, mutably.
    pub fn store_mut(&mut self) -> &mut ParamStore {
        &mut self.store
    }

    /// The unified validity mask of its codes.
    pub fn mask(&self) -> Mask {
        Mask::from_indices(&self.cfg.slots).unwrap_or(Mask::EMPTY)
    }

    fn check(&self, what: &str, v: &[f64], len: usize) -> Result<(), TrainError> {
        if v.len() != len || v.iter().any(|x| !x.is_finite()) {
            return Err(err(format!("{what} has {} values (expected {len} finite)", v.len())));
        }
        Ok(())
    }

    /// `q̄ = (q − shift) / scale`.
    pub fn norm_state(&self, q: &[f64]) -> Result<Vec<f32>, TrainError> {
        self.check("native state", q, self.cfg.state_dim)?;
        Ok(q.iter().enumerate().map(|(i, x)| (*x as f32 - self.cfg.state_shift[i]) / self.cfg.state_scale[i]).collect())
    }

    /// `[H·d]` normalised (relative) native actions of a chunk.
    pub fn norm_actions(&self, chunk: &NativeChunk, q: &[f64]) -> Result<Vec<f32>, TrainError> {
        let d = self.cfg.action_dim;
        if chunk.dim != d || !chunk.values.len().is_multiple_of(d) || chunk.values.iter().any(|x| !x.is_finite()) {
            return Err(err(format!(
                "native chunk of dim {} ({} values), expected dim {d}",
                chunk.dim,
                chunk.values.len()
            )));
        }
        self.check("native state", q, self.cfg.state_dim)?;
        Ok(chunk
            .values
            .iter()
            .enumerate()
            .map(|(i, a)| {
                let k = i % d;
                let x = if self.cfg.relative { a - q[k] } else { *a };
                (x as f32 - self.cfg.action_shift[k]) / self.cfg.action_scale[k]
            })
            .collect())
    }

    /// One affine map on rows `[N, in]` → `[N, out]` values (no gradient).
    fn apply(&self, l: LinearIds, rows: Vec<f32>, inp: usize) -> Result<Vec<f32>, TrainError> {
        let n = rows.len() / inp.max(1);
        let cpu = Cpu::new(1);
        let mut g = Graph::no_grad(&cpu);
        let x = g.constant("adapter_in", Tensor::from_vec(rows, &[n, inp])?)?;
        let y = l.forward(&mut g, &self.store, x)?;
        Ok(g.value(y)?.to_vec())
    }

    fn scatter(&self, codes: &[f32]) -> [f32; A] {
        let mut v = [0.0f32; A];
        for (s, c) in self.cfg.slots.iter().zip(codes) {
            v[*s] = *c;
        }
        v
    }

    /// Native state → unified state on the adapter's slots.
    pub fn encode_state(&self, q: &[f64]) -> Result<StateVec, TrainError> {
        let codes = self.apply(self.state_enc, self.norm_state(q)?, self.cfg.state_dim)?;
        let mut s = StateVec::zeros(self.mask());
        s.values = self.scatter(&codes);
        Ok(s)
    }

    /// Native chunk (starting at native state `q`) → unified relative chunk on the slots.
    pub fn encode_actions(&self, chunk: &NativeChunk, q: &[f64]) -> Result<ActionChunk, TrainError> {
        let d = self.cfg.action_dim;
        let bar = self.norm_actions(chunk, q)?;
        let h = bar.len() / d;
        let codes = self.apply(self.action_enc, bar, d)?;
        let w = self.cfg.slots.len();
        let mut out = ActionChunk::zeros(h, self.mask());
        for k in 0..h {
            out.step_mut(k).copy_from_slice(&self.scatter(&codes[k * w..(k + 1) * w]));
        }
        Ok(out)
    }

    /// Unified chunk (a model's output) → native actions, composed with the native state `q`.
    pub fn decode_actions(&self, chunk: &ActionChunk, q: &[f64]) -> Result<NativeChunk, TrainError> {
        self.check("native state", q, self.cfg.state_dim)?;
        if chunk.check_finite().is_err() {
            return Err(err("non-finite unified chunk"));
        }
        let w = self.cfg.slots.len();
        let d = self.cfg.action_dim;
        let rows: Vec<f32> =
            (0..chunk.horizon()).flat_map(|k| self.cfg.slots.iter().map(move |s| chunk.step(k)[*s])).collect();
        let bar = self.apply(self.action_dec, rows, w)?;
        let values = bar
            .iter()
            .enumerate()
            .map(|(i, x)| {
                let k = i % d;
                let a = (x * self.cfg.action_scale[k] + self.cfg.action_shift[k]) as f64;
                if self.cfg.relative {
                    a + q[k]
                } else {
                    a
                }
            })
            .collect();
        Ok(NativeChunk { dim: d, values })
    }

    /// The adapter loss on `g` (see the module docs): `λ_nat·mse(dec(û), ā) + λ_rec·(…)`;
    /// `states [N, n]`, `actions [M, d]` normalised native rows, `estimates [M, w]` the Slow's
    /// clean action estimates on the slots. Returns `(loss, native part)`.
    pub fn loss(
        &self,
        g: &mut Graph,
        states: Tensor,
        actions: Tensor,
        estimates: Tensor,
        lambda_nat: f32,
        lambda_rec: f32,
    ) -> Result<(Var, f32), TrainError> {
        let one = Tensor::scalar(1.0);
        let q = g.constant("native_states", states)?;
        let a = g.constant("native_actions", actions)?;
        let u = g.constant("slow_estimates", estimates)?;
        let dec_u = self.action_dec.forward(g, &self.store, u)?;
        let l_nat = g.masked_mse(dec_u, a, &one)?;
        let nat = g.value(l_nat)?.item()?;
        let code = self.action_enc.forward(g, &self.store, a)?;
        let rec_a = self.action_dec.forward(g, &self.store, code)?;
        let l_ra = g.masked_mse(rec_a, a, &one)?;
        let scode = self.state_enc.forward(g, &self.store, q)?;
        let rec_s = self.state_dec.forward(g, &self.store, scode)?;
        let l_rs = g.masked_mse(rec_s, q, &one)?;
        let rec = g.add(l_ra, l_rs)?;
        let rec = g.scale(rec, lambda_rec)?;
        let l = g.scale(l_nat, lambda_nat)?;
        Ok((g.add(l, rec)?, nat))
    }

    /// Writes the adapter (config with statistics in the metadata).
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), TrainError> {
        zima_models::models::checkpoint::save_with_config(path.as_ref(), ADAPTER_FORMAT, &self.cfg, &self.store)?;
        Ok(())
    }

    /// Reads an adapter written by [`NativeAdapter::save`] (strict: every tensor by name/shape).
    pub fn load(path: impl AsRef<Path>) -> Result<Self, TrainError> {
        let file = load_safetensors(path)?;
        let cfg: AdapterConfig = zima_models::models::checkpoint::config_from(&file, ADAPTER_FORMAT)?;
        let mut a = Self::new(cfg, 0)?;
        a.store.load_from(&file, false)?;
        Ok(a)
    }
}

/// One native training clip of the new embodiment: `K` native states at the transitions'
/// starts and their `na`-step native chunks, with the clip's latents and text.
#[derive(Debug, Clone)]
pub struct NativeClip {
    /// Latents `[Cz, 1 + K·fpb, Hc, W]`.
    pub latents: zima_core::array::Array,
    /// Canvas rows.
    pub view_mask: zima_core::observation::ViewMask,
    /// `[K]` native states.
    pub states: Vec<Vec<f64>>,
    /// `[K]` native chunks of `na` steps.
    pub actions: Vec<NativeChunk>,
    /// Instruction embedding.
    pub text: zima_core::array::Array,
}

/// Adapter settings of stage III.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdapterTrainConfig {
    /// Weight of the native-space loss.
    pub lambda_native: f32,
    /// Weight of the reconstruction terms.
    pub lambda_rec: f32,
    /// Learning-rate schedule.
    pub schedule: LrSchedule,
    /// Gradient clip.
    pub clip_norm: f32,
}

impl Default for AdapterTrainConfig {
    fn default() -> Self {
        Self { lambda_native: 1.0, lambda_rec: 1.0, schedule: LrSchedule::Constant { lr: 1e-3 }, clip_norm: 1.0 }
    }
}

/// The report of one joint step.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct AdaptedReport {
    /// The Slow step.
    pub slow: StepReport,
    /// Adapter loss.
    pub adapter: f32,
    /// Its native-space part `mse(dec(û), ā)`.
    pub native: f32,
}

/// Stage III for a new embodiment: the Slow specialisation and its adapter, trained jointly.
pub struct AdaptedPost {
    /// The Slow trainer (freeze parts in its store to keep them fixed).
    pub slow: SlowTrainer,
    /// The adapter.
    pub adapter: NativeAdapter,
    /// Its optimiser.
    pub opt: AdamW,
    /// Settings.
    pub cfg: AdapterTrainConfig,
    cpu: Cpu,
    /// The adapter's gradient all-reduce over the job's ranks (the Slow's is `slow.sync`).
    pub sync: crate::parallel::GradSync,
}

impl AdaptedPost {
    /// Joint training of `slow` and `adapter`.
    pub fn new(slow: SlowTrainer, adapter: NativeAdapter, cfg: AdapterTrainConfig) -> Self {
        Self {
            slow,
            adapter,
            opt: AdamW::new(AdamWConfig { weight_decay: 0.0, ..AdamWConfig::default() }),
            cfg,
            cpu: Cpu::new(1),
            sync: crate::parallel::GradSync::default(),
        }
    }

    /// The Slow sample of a native clip through the current adapter (codes detached).
    pub fn slow_sample(&self, clip: &NativeClip) -> Result<SlowSample, TrainError> {
        let mut states = Vec::with_capacity(clip.states.len());
        let mut actions = Vec::with_capacity(clip.actions.len());
        for (q, c) in clip.states.iter().zip(&clip.actions) {
            states.push(self.adapter.encode_state(q)?);
            actions.push(self.adapter.encode_actions(c, q)?);
        }
        Ok(SlowSample {
            latents: clip.latents.clone(),
            view_mask: clip.view_mask,
            states: Some(states),
            actions: Some(actions),
            text: clip.text.clone(),
        })
    }

    /// One joint step: the Slow on the adapter's codes, then the adapter on the Slow's clean
    /// action estimates (native-space loss) and its reconstructions.
    pub fn step(&mut self, batch: &[NativeClip], step: u64) -> Result<AdaptedReport, TrainError> {
        let keys: Vec<u64> = (0..batch.len() as u64).collect();
        self.step_keyed(batch, &keys, step)
    }

    /// [`Self::step`], clip `i` drawing the noise of `keys[i]` ([`SlowTrainer::step_with_estimates`]).
    pub fn step_keyed(&mut self, batch: &[NativeClip], keys: &[u64], step: u64) -> Result<AdaptedReport, TrainError> {
        let samples = batch.iter().map(|c| self.slow_sample(c)).collect::<Result<Vec<_>, _>>()?;
        let (slow, estimates) = self.slow.step_with_estimates(&samples, keys, step)?;
        let (loss, native) = self.adapter_step(batch, &estimates, step)?;
        Ok(AdaptedReport { slow, adapter: loss, native })
    }

    /// The adapter's loss tensors for a batch: native state rows, action rows and the Slow's
    /// estimates on the slots (one row per action step, in clip order).
    fn rows(&self, batch: &[NativeClip], estimates: &[Vec<f32>]) -> Result<(Tensor, Tensor, Tensor), TrainError> {
        let cfg = self.adapter.config();
        let (n, d, w) = (cfg.state_dim, cfg.action_dim, cfg.slots.len());
        let (mut qs, mut acts, mut est) = (Vec::new(), Vec::new(), Vec::new());
        for (clip, e) in batch.iter().zip(estimates) {
            let mut steps = 0;
            for (q, c) in clip.states.iter().zip(&clip.actions) {
                qs.extend(self.adapter.norm_state(q)?);
                let bar = self.adapter.norm_actions(c, q)?;
                steps += bar.len() / d;
                acts.extend(bar);
            }
            if e.len() != steps * A {
                return Err(err(format!("{} estimate values for {steps} action steps", e.len())));
            }
            for row in e.chunks(A) {
                est.extend(cfg.slots.iter().map(|s| row[*s]));
            }
        }
        let m = acts.len() / d;
        Ok((
            Tensor::from_vec(qs.clone(), &[qs.len() / n, n])?,
            Tensor::from_vec(acts, &[m, d])?,
            Tensor::from_vec(est, &[m, w])?,
        ))
    }

    fn adapter_step(
        &mut self,
        batch: &[NativeClip],
        estimates: &[Vec<f32>],
        step: u64,
    ) -> Result<(f32, f32), TrainError> {
        let (q, a, u) = self.rows(batch, estimates)?;
        self.adapter.store_mut().zero_grad();
        let mut g = Graph::new(&self.cpu);
        let (l, native) = self.adapter.loss(&mut g, q, a, u, self.cfg.lambda_native, self.cfg.lambda_rec)?;
        let loss = g.value(l)?.item()?;
        self.sync.backward(g, l, self.adapter.store_mut(), true)?;
        clip_grad_norm(self.adapter.store_mut(), self.cfg.clip_norm)?;
        self.opt.step(self.adapter.store_mut(), self.cfg.schedule.lr(step))?;
        Ok((loss, native))
    }

    /// The native-space error `mse(dec(û), ā)` on `batch` without updating (noise of `seed`).
    pub fn eval_native(&self, batch: &[NativeClip], seed: u64) -> Result<f32, TrainError> {
        let samples = batch.iter().map(|c| self.slow_sample(c)).collect::<Result<Vec<_>, _>>()?;
        let estimates = self.slow.estimates(&samples, seed)?;
        let (q, a, u) = self.rows(batch, &estimates)?;
        let mut g = Graph::no_grad(&self.cpu);
        let (_, native) = self.adapter.loss(&mut g, q, a, u, 1.0, 0.0)?;
        Ok(native)
    }
}
