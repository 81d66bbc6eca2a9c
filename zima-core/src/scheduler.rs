//! The `Scheduler` trait: σ schedules and sampler steps for flow matching (docs/design.md §5, §7).
//!
//! Convention (rectified flow): `x_σ = (1 − σ) x₀ + σ ε`, the model predicts the velocity
//! `v = ε − x₀`, sampling integrates from σ ≈ 1 (noise) to σ = 0 (data). A scheduler hands out a
//! stateful [`SamplerRun`] so multistep solvers (UniPC) keep their history, and so a trainer can
//! drive single steps (DMD draws one of the student's steps for the gradient).

/// Errors of a sampling run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SchedulerError {
    /// Zero steps requested.
    #[error("{scheduler}: at least one step is needed")]
    NoSteps {
        /// Scheduler name.
        scheduler: String,
    },
    /// Velocity and sample lengths differ.
    #[error("{scheduler}: velocity has {velocity} values, sample has {sample}")]
    Length {
        /// Scheduler name.
        scheduler: String,
        /// Velocity length.
        velocity: usize,
        /// Sample length.
        sample: usize,
    },
    /// `step` was called after the last step.
    #[error("{scheduler}: the run already finished its {steps} steps")]
    Finished {
        /// Scheduler name.
        scheduler: String,
        /// Steps of the run.
        steps: usize,
    },
    /// NaN/Inf in the model output.
    #[error("{scheduler}: non-finite velocity at step {step}")]
    NonFinite {
        /// Scheduler name.
        scheduler: String,
        /// Step index.
        step: usize,
    },
    /// The model evaluation failed (message of the model's error).
    #[error("model evaluation failed at step {step}: {message}")]
    Model {
        /// Step index.
        step: usize,
        /// Message.
        message: String,
    },
}

/// A σ schedule and an update rule.
pub trait Scheduler: Send + Sync {
    /// Component name.
    fn name(&self) -> &str;
    /// The σ grid for `steps` evaluations: `steps + 1` values, decreasing, the last one 0.
    fn sigmas(&self, steps: usize) -> Vec<f32>;
    /// Starts a run of `steps` evaluations.
    fn start(&self, steps: usize) -> Result<Box<dyn SamplerRun>, SchedulerError>;
}

/// One sampling run in progress.
pub trait SamplerRun: Send {
    /// σ at which the model must be evaluated next; `None` when the run is done.
    fn sigma(&self) -> Option<f32>;
    /// Number of steps already taken.
    fn steps_done(&self) -> usize;
    /// Advances `sample` (in place) with the model's velocity at [`SamplerRun::sigma`].
    fn step(&mut self, velocity: &[f32], sample: &mut [f32]) -> Result<(), SchedulerError>;
}

/// Runs a whole sampling loop: evaluates `velocity(sample, σ)` until the run is done.
pub fn sample<F>(
    scheduler: &dyn Scheduler,
    steps: usize,
    sample: &mut [f32],
    mut velocity: F,
) -> Result<(), SchedulerError>
where
    F: FnMut(&[f32], f32) -> Result<Vec<f32>, String>,
{
    let mut run = scheduler.start(steps)?;
    while let Some(sigma) = run.sigma() {
        let step = run.steps_done();
        let v = velocity(sample, sigma).map_err(|message| SchedulerError::Model { step, message })?;
        run.step(&v, sample)?;
    }
    Ok(())
}

/// Checks lengths and finiteness of a velocity (a helper for implementations).
pub fn check_velocity(scheduler: &str, step: usize, velocity: &[f32], sample: &[f32]) -> Result<(), SchedulerError> {
    if velocity.len() != sample.len() {
        return Err(SchedulerError::Length {
            scheduler: scheduler.into(),
            velocity: velocity.len(),
            sample: sample.len(),
        });
    }
    if velocity.iter().any(|v| !v.is_finite()) {
        return Err(SchedulerError::NonFinite { scheduler: scheduler.into(), step });
    }
    Ok(())
}
