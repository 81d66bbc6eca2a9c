//! Flow-matching Euler (diffusers' `FlowMatchEulerDiscreteScheduler`, deterministic).
//!
//! # Update
//!
//! On the grid `σ_0 > σ_1 > … > σ_N = 0` of [`flow_match_euler_sigmas`], with the model's
//! velocity `v_k = v(x_k, σ_k)` (an estimate of `ε − x₀`, i.e. of `dx/dσ` along the straight
//! path `x_σ = (1 − σ) x₀ + σ ε`), one explicit Euler step of the probability-flow ODE is
//!
//! ```text
//! x_{k+1} = x_k + (σ_{k+1} − σ_k) · v_k
//! ```
//!
//! The step size `σ_{k+1} − σ_k` (negative) is formed in f32 from the f32 grid and the update runs
//! in f32, as diffusers does after upcasting the sample. The last step lands on σ = 0, where
//! `x_N = x_{N−1} − σ_{N−1} v_{N−1}` is exactly the model's clean estimate at `σ_{N−1}`.

use super::sigmas::flow_match_euler_sigmas;
use super::{validate_shift, InvalidShift};
use zima_core::scheduler::{check_velocity, SamplerRun, Scheduler, SchedulerError};

/// Registered name of [`EulerScheduler`].
pub const EULER: &str = "euler";

/// Flow-matching Euler with a shifted σ grid ([`flow_match_euler_sigmas`]).
///
/// ```
/// use zima_core::scheduler::{sample, Scheduler};
/// use zima_models::schedulers::EulerScheduler;
/// let s = EulerScheduler::new(5.0).unwrap();
/// // The exact velocity field of a point mass at 0.25 carries any start to it.
/// let mut x = vec![1.0f32];
/// sample(&s, 2, &mut x, |xt, sigma| Ok(vec![(xt[0] - 0.25) / sigma])).unwrap();
/// assert!((x[0] - 0.25).abs() < 1e-6);
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct EulerScheduler {
    shift: f64,
}

impl EulerScheduler {
    /// A scheduler with flow shift `shift` (finite, > 0; see
    /// [`DEFAULT_SHIFT`](super::sigmas::DEFAULT_SHIFT)).
    pub fn new(shift: f64) -> Result<EulerScheduler, InvalidShift> {
        validate_shift(shift)?;
        Ok(EulerScheduler { shift })
    }

    /// The flow shift.
    pub fn shift(&self) -> f64 {
        self.shift
    }
}

impl Scheduler for EulerScheduler {
    fn name(&self) -> &str {
        EULER
    }

    fn sigmas(&self, steps: usize) -> Vec<f32> {
        flow_match_euler_sigmas(steps, self.shift)
    }

    fn start(&self, steps: usize) -> Result<Box<dyn SamplerRun>, SchedulerError> {
        if steps == 0 {
            return Err(SchedulerError::NoSteps { scheduler: EULER.into() });
        }
        Ok(Box::new(EulerRun { sigmas: self.sigmas(steps), done: 0 }))
    }
}

/// A run of [`EulerScheduler`]: the grid and the number of steps taken (no other state).
#[derive(Debug, Clone)]
struct EulerRun {
    /// `[N + 1]`, decreasing, last 0.
    sigmas: Vec<f32>,
    done: usize,
}

impl EulerRun {
    fn steps(&self) -> usize {
        self.sigmas.len().saturating_sub(1)
    }
}

impl SamplerRun for EulerRun {
    fn sigma(&self) -> Option<f32> {
        (self.done < self.steps()).then(|| self.sigmas[self.done])
    }

    fn steps_done(&self) -> usize {
        self.done
    }

    fn step(&mut self, velocity: &[f32], sample: &mut [f32]) -> Result<(), SchedulerError> {
        let k = self.done;
        if k >= self.steps() {
            return Err(SchedulerError::Finished { scheduler: EULER.into(), steps: self.steps() });
        }
        check_velocity(EULER, k, velocity, sample)?;
        let dt = self.sigmas[k + 1] - self.sigmas[k];
        for (x, v) in sample.iter_mut().zip(velocity) {
            *x += dt * v;
        }
        self.done += 1;
        Ok(())
    }
}
