//! Flow-matching samplers (docs/design.md §7): the shifted σ schedule, Euler, and UniPC (flow prediction).
//!
//! Convention (rectified flow, as in [`zima_core::scheduler`]): `x_σ = (1 − σ) x₀ + σ ε`, the
//! model predicts `v = ε − x₀`, and sampling runs σ from ≈ 1 down to 0. Both schedulers reproduce
//! diffusers on the same model outputs (fixture `zima-models/tests/fixtures/schedulers_v1.safetensors`,
//! twin `zima-models/parity/scheduler_twin.py`):
//!
//! | name    | type               | diffusers counterpart                                    |
//! |---------|--------------------|----------------------------------------------------------|
//! | `euler` | [`EulerScheduler`] | `FlowMatchEulerDiscreteScheduler(shift=s)`               |
//! | `unipc` | [`UniPcScheduler`] | `UniPCMultistepScheduler(use_flow_sigmas=True, prediction_type="flow_prediction", flow_shift=s)`, order 2, bh2, `predict_x0`, `lower_order_final` |
//!
//! The σ grids ([`sigmas`]) are `shift(σ) = s·σ / (1 + (s − 1)·σ)` applied to an even grid; the
//! update rules are in [`euler`] and [`unipc`]. docs/design.md §7 uses 8 evaluations by default and 2 after
//! distillation; both work for any step count ≥ 1.
//!
//! # Config (`[scheduler]`, through [`SchedulersPlugin`])
//!
//! ```toml
//! [scheduler]
//! component = "unipc"   # or "euler"
//! shift = 5.0           # flow shift, finite and > 0; default 5.0 (Wan2.2 TI2V-5B / I2V-A14B)
//! steps = 8             # default evaluations for whoever drives the run; default 8
//! ```
//!
//! `steps` is accepted and validated here (≥ 1) but a [`Scheduler`] is always driven with an
//! explicit count ([`Scheduler::start`]); the command running the pipeline reads it. Any other
//! key is an error naming it.
//!
//! ```
//! use zima_core::config::ComponentParams;
//! use zima_core::plugin::{BuildContext, Registry};
//! use zima_core::scheduler::Scheduler;
//! use zima_models::schedulers::SchedulersPlugin;
//! let reg = Registry::with_plugins(vec![Box::new(SchedulersPlugin)]).unwrap();
//! assert_eq!(reg.names::<dyn Scheduler>(), ["euler", "unipc"]);
//! let table: toml::Table = toml::from_str("component = \"unipc\"\nshift = 3.0").unwrap();
//! let params = ComponentParams::new("p.toml", "scheduler", table);
//! let s = reg.build::<dyn Scheduler>(&params, &BuildContext::default()).unwrap();
//! assert_eq!(s.sigmas(2).len(), 3);
//! ```

pub mod euler;
pub mod sigmas;
pub mod unipc;

pub use euler::{EulerScheduler, EULER};
pub use sigmas::DEFAULT_SHIFT;
pub use unipc::{UniPcScheduler, UNIPC};

use zima_core::config::{ComponentParams, ConfigError};
use zima_core::plugin::{Plugin, Registry, RegistryError};
use zima_core::scheduler::Scheduler;

/// Default number of evaluations (docs/design.md §7: 8 before distillation, 2 after).
pub const DEFAULT_STEPS: usize = 8;

/// A flow shift that is not a finite positive number.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("flow shift must be finite and > 0, got {0}")]
pub struct InvalidShift(pub f64);

/// Checks that `shift` is finite and positive.
pub(crate) fn validate_shift(shift: f64) -> Result<(), InvalidShift> {
    if shift.is_finite() && shift > 0.0 {
        Ok(())
    } else {
        Err(InvalidShift(shift))
    }
}

/// The parameters both schedulers read from their config section.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SchedulerParams {
    /// Flow shift (`shift`), default [`DEFAULT_SHIFT`].
    pub shift: f64,
    /// Default evaluation count (`steps`), default [`DEFAULT_STEPS`].
    pub steps: usize,
}

impl SchedulerParams {
    /// Keys a scheduler section may hold (besides `component`).
    pub const KEYS: [&'static str; 2] = ["shift", "steps"];

    /// Reads and validates the section; errors name the file and key.
    pub fn from_params(params: &ComponentParams) -> Result<SchedulerParams, ConfigError> {
        params.check_keys(&Self::KEYS)?;
        let shift: f64 = params.get_or("shift", DEFAULT_SHIFT)?;
        validate_shift(shift).map_err(|e| params.invalid("shift", e))?;
        let steps: usize = params.get_or("steps", DEFAULT_STEPS)?;
        if steps == 0 {
            return Err(params.invalid("steps", "at least one step is needed"));
        }
        Ok(SchedulerParams { shift, steps })
    }
}

/// Registers the built-in schedulers `euler` and `unipc` (plugin name `builtin-schedulers`).
#[derive(Debug, Clone, Copy, Default)]
pub struct SchedulersPlugin;

/// Name of [`SchedulersPlugin`].
pub const PLUGIN_NAME: &str = "builtin-schedulers";

impl Plugin for SchedulersPlugin {
    fn name(&self) -> &str {
        PLUGIN_NAME
    }

    fn build(&self, registry: &mut Registry) -> Result<(), RegistryError> {
        registry.register::<dyn Scheduler>(EULER, |params, _ctx| {
            let p = SchedulerParams::from_params(params)?;
            let s = EulerScheduler::new(p.shift).map_err(|e| params.invalid("shift", e))?;
            Ok(Box::new(s))
        })?;
        registry.register::<dyn Scheduler>(UNIPC, |params, _ctx| {
            let p = SchedulerParams::from_params(params)?;
            let s = UniPcScheduler::new(p.shift).map_err(|e| params.invalid("shift", e))?;
            Ok(Box::new(s))
        })?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use zima_core::plugin::BuildContext;
    use zima_core::scheduler::{sample, SchedulerError};

    fn registry() -> Registry {
        match Registry::with_plugins(vec![Box::new(SchedulersPlugin)]) {
            Ok(r) => r,
            Err(e) => panic!("{e}"),
        }
    }

    fn build(text: &str) -> Result<Box<dyn Scheduler>, ConfigError> {
        let table: toml::Table = match toml::from_str(text) {
            Ok(t) => t,
            Err(e) => panic!("{e}"),
        };
        registry().build::<dyn Scheduler>(&ComponentParams::new("p.toml", "scheduler", table), &BuildContext::default())
    }

    fn schedulers() -> Vec<Box<dyn Scheduler>> {
        vec![
            Box::new(EulerScheduler::new(5.0).unwrap_or_else(|e| panic!("{e}"))),
            Box::new(UniPcScheduler::new(5.0).unwrap_or_else(|e| panic!("{e}"))),
            Box::new(EulerScheduler::new(1.0).unwrap_or_else(|e| panic!("{e}"))),
            Box::new(UniPcScheduler::new(1.0).unwrap_or_else(|e| panic!("{e}"))),
        ]
    }

    #[test]
    fn plugin_registers_both() {
        let reg = registry();
        assert_eq!(reg.names::<dyn Scheduler>(), ["euler", "unipc"]);
        assert_eq!(reg.provider::<dyn Scheduler>("unipc"), Some(PLUGIN_NAME));
        for name in ["euler", "unipc"] {
            let s = build(&format!("component = \"{name}\"")).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(s.name(), name);
            // default shift 5
            let want = if name == "euler" {
                sigmas::flow_match_euler_sigmas(8, 5.0)
            } else {
                sigmas::unipc_flow_sigmas(8, 5.0)
            };
            assert_eq!(s.sigmas(8), want);
        }
        let s = build("component = \"euler\"\nshift = 1.0\nsteps = 2").unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(s.sigmas(2), vec![1.0, 0.001, 0.0]);
    }

    #[test]
    fn config_errors_name_the_key() {
        let msg = |r: Result<Box<dyn Scheduler>, ConfigError>| match r {
            Ok(_) => panic!("expected an error"),
            Err(e) => e.to_string(),
        };
        let m = msg(build("component = \"unipc\"\nshfit = 5.0"));
        assert!(m.contains("p.toml") && m.contains("`scheduler.shfit`") && m.contains("shift"), "{m}");
        let m = msg(build("component = \"euler\"\nshift = \"five\""));
        assert!(m.contains("`scheduler.shift`") && m.contains("wrong type"), "{m}");
        let m = msg(build("component = \"euler\"\nshift = -1.0"));
        assert!(m.contains("`scheduler.shift`") && m.contains("> 0"), "{m}");
        let m = msg(build("component = \"unipc\"\nshift = nan"));
        assert!(m.contains("`scheduler.shift`"), "{m}");
        let m = msg(build("component = \"unipc\"\nsteps = 0"));
        assert!(m.contains("`scheduler.steps`"), "{m}");
        let m = msg(build("component = \"unipc\"\nsteps = -2"));
        assert!(m.contains("`scheduler.steps`"), "{m}");
        // an integer shift is accepted as a float
        assert!(build("component = \"unipc\"\nshift = 3").is_ok());
    }

    #[test]
    fn invalid_shift_is_rejected_by_constructors() {
        for s in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(EulerScheduler::new(s).is_err());
            assert!(UniPcScheduler::new(s).is_err());
        }
    }

    #[test]
    fn two_and_eight_steps_run_to_sigma_zero() {
        for s in schedulers() {
            for steps in [2usize, 8] {
                let mut run = s.start(steps).unwrap_or_else(|e| panic!("{e}"));
                let grid = s.sigmas(steps);
                let mut x = vec![0.3f32, -1.2, 2.0];
                let mut seen = Vec::new();
                while let Some(sigma) = run.sigma() {
                    assert_eq!(run.steps_done(), seen.len());
                    seen.push(sigma);
                    let v: Vec<f32> = x.iter().map(|&xi| 0.5 * xi - 0.1).collect();
                    run.step(&v, &mut x).unwrap_or_else(|e| panic!("{e}"));
                }
                assert_eq!(seen, grid[..steps].to_vec(), "{}", s.name());
                assert_eq!(run.steps_done(), steps);
                assert!(x.iter().all(|v| v.is_finite()));
            }
        }
    }

    #[test]
    fn step_after_the_end_is_finished() {
        for s in schedulers() {
            let mut run = s.start(2).unwrap_or_else(|e| panic!("{e}"));
            let mut x = vec![1.0f32; 4];
            for _ in 0..2 {
                run.step(&[0.1; 4], &mut x).unwrap_or_else(|e| panic!("{e}"));
            }
            assert_eq!(run.sigma(), None);
            let before = x.clone();
            let err = run.step(&[0.1; 4], &mut x);
            assert_eq!(err, Err(SchedulerError::Finished { scheduler: s.name().into(), steps: 2 }));
            assert_eq!(x, before, "a refused step must not touch the sample");
        }
    }

    #[test]
    fn zero_steps_bad_lengths_and_non_finite_velocity_are_errors() {
        for s in schedulers() {
            assert!(matches!(s.start(0), Err(SchedulerError::NoSteps { .. })));
            let mut run = s.start(8).unwrap_or_else(|e| panic!("{e}"));
            let mut x = vec![1.0f32; 3];
            assert!(matches!(run.step(&[0.0; 2], &mut x), Err(SchedulerError::Length { .. })));
            for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
                let err = run.step(&[0.0, bad, 0.0], &mut x);
                assert_eq!(err, Err(SchedulerError::NonFinite { scheduler: s.name().into(), step: 0 }));
            }
            assert_eq!(x, vec![1.0; 3]);
            assert_eq!(run.steps_done(), 0);
            // a good step, then a non-finite one at step 1
            run.step(&[0.1; 3], &mut x).unwrap_or_else(|e| panic!("{e}"));
            let err = run.step(&[f32::NAN; 3], &mut x);
            assert_eq!(err, Err(SchedulerError::NonFinite { scheduler: s.name().into(), step: 1 }));
        }
    }

    #[test]
    fn unipc_rejects_a_sample_that_changes_length() {
        let s = UniPcScheduler::new(5.0).unwrap_or_else(|e| panic!("{e}"));
        let mut run = s.start(4).unwrap_or_else(|e| panic!("{e}"));
        let mut x = vec![1.0f32; 3];
        run.step(&[0.1; 3], &mut x).unwrap_or_else(|e| panic!("{e}"));
        let mut y = vec![1.0f32; 2];
        assert!(matches!(run.step(&[0.1; 2], &mut y), Err(SchedulerError::Length { velocity: 3, sample: 2, .. })));
    }

    #[test]
    fn point_mass_velocity_lands_on_the_point() {
        // The exact velocity field of a point mass at x0: v(x, σ) = (x − x0)/σ.
        let x0 = [0.75f32, -0.5, 0.0, 2.0];
        for s in schedulers() {
            for steps in [1usize, 2, 8] {
                let mut x = vec![1.5f32, 0.2, -1.0, -3.0];
                sample(s.as_ref(), steps, &mut x, |xt, sigma| {
                    Ok(xt.iter().zip(&x0).map(|(x, t)| (x - t) / sigma).collect())
                })
                .unwrap_or_else(|e| panic!("{e}"));
                for (a, b) in x.iter().zip(&x0) {
                    assert!((a - b).abs() < 1e-5, "{} {steps} steps: {x:?} vs {x0:?}", s.name());
                }
            }
        }
    }

    #[test]
    fn model_errors_carry_the_step() {
        let s = UniPcScheduler::new(5.0).unwrap_or_else(|e| panic!("{e}"));
        let mut x = vec![0.0f32; 2];
        let mut calls = 0;
        let err = sample(&s, 8, &mut x, |xt, _| {
            calls += 1;
            if calls == 3 {
                Err("boom".into())
            } else {
                Ok(vec![0.0; xt.len()])
            }
        });
        assert_eq!(err, Err(SchedulerError::Model { step: 2, message: "boom".into() }));
    }
}
