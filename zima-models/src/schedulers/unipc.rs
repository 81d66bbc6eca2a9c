//! UniPC in its flow-prediction form: order 2, `bh2`, data (x₀) prediction, lower order at the
//! final step — diffusers' `UniPCMultistepScheduler(solver_order=2, solver_type="bh2",
//! predict_x0=True, lower_order_final=True, use_flow_sigmas=True,
//! prediction_type="flow_prediction")`.
//!
//! # Variables
//!
//! With `x_σ = α_σ x₀ + σ ε` and `α_σ = 1 − σ`, the half log-SNR is `λ_σ = ln α_σ − ln σ`
//! (increasing as σ falls; `+∞` at σ = 0). Step `k` goes from `σ_k` (`s`) to `σ_{k+1}` (`t`),
//! `h = λ_t − λ_s > 0`. The model's velocity `v_k` becomes a clean estimate
//!
//! ```text
//! m_k = x_k − σ_k v_k                                      (flow prediction → x₀)
//! ```
//!
//! In the data-prediction form the exact solution of the probability-flow ODE is
//! `x_t = (σ_t/σ_s) x_s + σ_t ∫ e^{λ} x₀(λ) dλ`; UniPC replaces `x₀(λ)` by a polynomial through
//! the stored `m`'s. Write `φ = e^{−h} − 1` (`= expm1(−h)`) and, for `bh2`, `B = expm1(−h)` too.
//!
//! # Predictor (UniP) from `σ_k` to `σ_{k+1}`
//!
//! ```text
//! order 1:  x_{k+1} = (σ_{k+1}/σ_k) x_k − α_{k+1} φ m_k
//! order 2:  x_{k+1} = (σ_{k+1}/σ_k) x_k − α_{k+1} φ m_k − α_{k+1} B · ½ · D₁,
//!           r = (λ_{k−1} − λ_k) / h,   D₁ = (m_{k−1} − m_k) / r
//! ```
//!
//! Order 1 is DDIM in x₀ form (for flow matching: the Euler step). At σ_{k+1} = 0, `φ = −1` and
//! the update is exactly `x_{k+1} = m_k`; this is evaluated directly rather than through
//! `ln 0`. The order is `min(2, k + 1, N − k)`: one at the first step (no history), and one at
//! the final step (`lower_order_final`).
//!
//! Since the final predictor returns `m_{N−1}`, which is formed from the *uncorrected* `x_{N−1}`,
//! the corrector applied at the last step does not change the result: a 2-step run equals two
//! first-order (Euler) steps on this grid, as it does in diffusers. From 3 steps on the corrector
//! and the second-order terms matter (the parity fixture's 3- and 8-step cases move by 1e-2 if
//! either is dropped).
//!
//! # Corrector (UniC), applied when `v_k` arrives (k ≥ 1)
//!
//! The predictor that produced `x_k` from `x_{k−1}` is redone with the new estimate `m_k` as an
//! extra node (order `p` = that predictor's order, `s = σ_{k−1}`, `t = σ_k`, `h = λ_k − λ_{k−1}`):
//!
//! ```text
//! x_k^c = (σ_k/σ_{k−1}) x_{k−1} − α_k φ m_{k−1} − α_k B (Σ_j ρ_j D_j + ρ_p (m_k − m_{k−1}))
//! ```
//!
//! with `p = 1`: no `D_j`, `ρ_1 = ½`; `p = 2`: `r = (λ_{k−2} − λ_{k−1})/h`,
//! `D₁ = (m_{k−2} − m_{k−1})/r`, and `(ρ₁, ρ₂)` solve `[[1, 1], [r, 1]] ρ = (b₁, b₂)` where
//! `g₁ = φ/(−h) − 1`, `b₁ = g₁/B`, `g₂ = g₁/(−h) − ½`, `b₂ = 2 g₂/B`.
//! `x_{k−1}` here is the sample the previous predictor started from (itself corrected), and `m_k`
//! is computed from the *uncorrected* `x_k`; the corrected `x_k^c` is what the next predictor
//! starts from, exactly as diffusers orders it. The corrector is not applied at σ = 0: the run
//! ends with the final predictor's `m_{N−1}`.
//!
//! # Precision and caller edits
//!
//! The run keeps `x_{k−1}` and the `m`'s in f64 and computes coefficients in f64 from the f32
//! grid (diffusers forms them in f32), writing each new sample back as f32. Because the corrector
//! rebuilds `x_k` from the stored `x_{k−1}`, an edit the caller makes to the sample between steps
//! (e.g. re-imposing a clean prefix) reaches the next step only through `m_k`.

use super::sigmas::unipc_flow_sigmas;
use super::{validate_shift, InvalidShift};
use zima_core::scheduler::{check_velocity, SamplerRun, Scheduler, SchedulerError};

/// Registered name of [`UniPcScheduler`].
pub const UNIPC: &str = "unipc";

/// Solver order of the multistep history.
const ORDER: usize = 2;

/// UniPC (order 2, bh2, x₀ prediction, lower order final) on the shifted flow σ grid
/// ([`unipc_flow_sigmas`]).
///
/// ```
/// use zima_core::scheduler::{sample, Scheduler};
/// use zima_models::schedulers::UniPcScheduler;
/// let s = UniPcScheduler::new(5.0).unwrap();
/// let mut x = vec![1.0f32, -2.0];
/// let target = [0.5f32, 0.25];
/// sample(&s, 8, &mut x, |xt, sigma| {
///     Ok(xt.iter().zip(&target).map(|(x, t)| (x - t) / sigma).collect())
/// })
/// .unwrap();
/// assert!((x[0] - 0.5).abs() < 1e-5 && (x[1] - 0.25).abs() < 1e-5);
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct UniPcScheduler {
    shift: f64,
}

impl UniPcScheduler {
    /// A scheduler with flow shift `shift` (finite, > 0; see
    /// [`DEFAULT_SHIFT`](super::sigmas::DEFAULT_SHIFT)).
    pub fn new(shift: f64) -> Result<UniPcScheduler, InvalidShift> {
        validate_shift(shift)?;
        Ok(UniPcScheduler { shift })
    }

    /// The flow shift.
    pub fn shift(&self) -> f64 {
        self.shift
    }
}

impl Scheduler for UniPcScheduler {
    fn name(&self) -> &str {
        UNIPC
    }

    fn sigmas(&self, steps: usize) -> Vec<f32> {
        unipc_flow_sigmas(steps, self.shift)
    }

    fn start(&self, steps: usize) -> Result<Box<dyn SamplerRun>, SchedulerError> {
        if steps == 0 {
            return Err(SchedulerError::NoSteps { scheduler: UNIPC.into() });
        }
        let sigmas = self.sigmas(steps);
        let lambdas = sigmas.iter().map(|&s| lambda(s as f64)).collect();
        Ok(Box::new(UniPcRun {
            sigmas,
            lambdas,
            done: 0,
            len: None,
            m_prev: None,
            m_prev2: None,
            last_sample: None,
            last_order: 0,
        }))
    }
}

/// `λ = ln(1 − σ) − ln σ` (+∞ at σ = 0).
fn lambda(sigma: f64) -> f64 {
    (1.0 - sigma).ln() - sigma.ln()
}

/// The bh2 step constants for a log-SNR step `h`: `(φ, B, b₁, b₂)` with `φ = B = expm1(−h)`,
/// `b₁ = (φ/(−h) − 1)/B`, `b₂ = 2 (((φ/(−h) − 1)/(−h)) − ½)/B`.
fn bh2(h: f64) -> (f64, f64, f64, f64) {
    let hh = -h;
    let phi = hh.exp_m1();
    let big_b = phi;
    let g1 = phi / hh - 1.0;
    let g2 = g1 / hh - 0.5;
    (phi, big_b, g1 / big_b, 2.0 * g2 / big_b)
}

/// A run of [`UniPcScheduler`] with its multistep history.
#[derive(Debug, Clone)]
struct UniPcRun {
    /// `[N + 1]`, decreasing, last 0.
    sigmas: Vec<f32>,
    /// `λ` of each σ, `[N + 1]`.
    lambdas: Vec<f64>,
    /// Steps taken.
    done: usize,
    /// Sample length fixed at the first step.
    len: Option<usize>,
    /// `m_{k−1}`: the previous step's x₀ estimate, `[len]`.
    m_prev: Option<Vec<f64>>,
    /// `m_{k−2}`, `[len]`.
    m_prev2: Option<Vec<f64>>,
    /// The sample the previous predictor started from (after its correction), `[len]`.
    last_sample: Option<Vec<f64>>,
    /// The previous predictor's order.
    last_order: usize,
}

impl UniPcRun {
    fn steps(&self) -> usize {
        self.sigmas.len().saturating_sub(1)
    }

    /// UniC: the corrected `x_k` from `x_{k−1}`, `m_{k−1}` (, `m_{k−2}`) and the new `m_k`.
    fn correct(&self, k: usize, m_k: &[f64], x_last: &[f64], m_prev: &[f64]) -> Vec<f64> {
        let sigma_t = self.sigmas[k] as f64;
        let sigma_s = self.sigmas[k - 1] as f64;
        let alpha_t = 1.0 - sigma_t;
        let h = self.lambdas[k] - self.lambdas[k - 1];
        let (phi, big_b, b1, b2) = bh2(h);
        let ratio = sigma_t / sigma_s;
        let c_m = alpha_t * phi;
        let c_b = alpha_t * big_b;
        match (self.last_order, self.m_prev2.as_deref()) {
            (2, Some(m_prev2)) if k >= 2 => {
                let r = (self.lambdas[k - 2] - self.lambdas[k - 1]) / h;
                // [[1, 1], [r, 1]] (ρ₁, ρ₂) = (b₁, b₂)
                let rho1 = (b1 - b2) / (1.0 - r);
                let rho2 = b1 - rho1;
                (0..m_k.len())
                    .map(|i| {
                        let d1 = (m_prev2[i] - m_prev[i]) / r;
                        let dt = m_k[i] - m_prev[i];
                        ratio * x_last[i] - c_m * m_prev[i] - c_b * (rho1 * d1 + rho2 * dt)
                    })
                    .collect()
            }
            _ => (0..m_k.len())
                .map(|i| {
                    let dt = m_k[i] - m_prev[i];
                    ratio * x_last[i] - c_m * m_prev[i] - c_b * (0.5 * dt)
                })
                .collect(),
        }
    }

    /// UniP from `σ_k` to `σ_{k+1}` with the given order.
    fn predict(&self, k: usize, order: usize, x: &[f64], m_k: &[f64]) -> Vec<f64> {
        let sigma_t = self.sigmas[k + 1] as f64;
        if sigma_t == 0.0 {
            return m_k.to_vec();
        }
        let sigma_s = self.sigmas[k] as f64;
        let alpha_t = 1.0 - sigma_t;
        let h = self.lambdas[k + 1] - self.lambdas[k];
        let (phi, big_b, _, _) = bh2(h);
        let ratio = sigma_t / sigma_s;
        let c_m = alpha_t * phi;
        let c_b = alpha_t * big_b;
        match (order, self.m_prev.as_deref()) {
            (2, Some(m_prev)) if k >= 1 => {
                let r = (self.lambdas[k - 1] - self.lambdas[k]) / h;
                (0..x.len())
                    .map(|i| {
                        let d1 = (m_prev[i] - m_k[i]) / r;
                        ratio * x[i] - c_m * m_k[i] - c_b * (0.5 * d1)
                    })
                    .collect()
            }
            _ => (0..x.len()).map(|i| ratio * x[i] - c_m * m_k[i]).collect(),
        }
    }
}

impl SamplerRun for UniPcRun {
    fn sigma(&self) -> Option<f32> {
        (self.done < self.steps()).then(|| self.sigmas[self.done])
    }

    fn steps_done(&self) -> usize {
        self.done
    }

    fn step(&mut self, velocity: &[f32], sample: &mut [f32]) -> Result<(), SchedulerError> {
        let k = self.done;
        let n = self.steps();
        if k >= n {
            return Err(SchedulerError::Finished { scheduler: UNIPC.into(), steps: n });
        }
        check_velocity(UNIPC, k, velocity, sample)?;
        match self.len {
            Some(len) if len != sample.len() => {
                // The history belongs to a sample of another length.
                return Err(SchedulerError::Length { scheduler: UNIPC.into(), velocity: len, sample: sample.len() });
            }
            _ => self.len = Some(sample.len()),
        }
        let sigma = self.sigmas[k] as f64;
        let m_k: Vec<f64> = sample.iter().zip(velocity).map(|(&x, &v)| x as f64 - sigma * v as f64).collect();
        let x: Vec<f64> = match (self.last_sample.as_deref(), self.m_prev.as_deref()) {
            (Some(x_last), Some(m_prev)) if k >= 1 => self.correct(k, &m_k, x_last, m_prev),
            _ => sample.iter().map(|&x| x as f64).collect(),
        };
        // lower_order_final: the last step is first order; the first has no history.
        let order = ORDER.min(n - k).min(k + 1);
        // Predictor: `m_prev` still holds m_{k−1} here.
        let next = self.predict(k, order, &x, &m_k);
        self.m_prev2 = self.m_prev.take();
        self.m_prev = Some(m_k);
        self.last_sample = Some(x);
        self.last_order = order;
        for (dst, &src) in sample.iter_mut().zip(&next) {
            *dst = src as f32;
        }
        self.done += 1;
        Ok(())
    }
}
