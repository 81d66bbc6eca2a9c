//! Shifted flow-matching σ grids, built the way diffusers builds them (bit-for-bit in f32).
//!
//! # The shift
//!
//! A shift `s ≥ 0` (Wan's `flow_shift`/`sample_shift`) warps a σ in `[0, 1]` towards the noise end:
//!
//! ```text
//! shift(σ) = s·σ / (1 + (s − 1)·σ)
//! ```
//!
//! It fixes 0 and 1, is the identity for `s = 1`, and for `s > 1` spends more of the steps at
//! high noise (in log-SNR terms it is a constant offset: `λ' = λ − ln s` with `λ = ln((1−σ)/σ)`).
//!
//! # Two grids
//!
//! The two diffusers schedulers this module mirrors place their σ's differently, so each has its
//! own constructor; both return `steps + 1` values ending in an exact 0.
//!
//! * [`unipc_flow_sigmas`] (`UniPCMultistepScheduler(use_flow_sigmas=True)`): `steps + 1`
//!   points evenly spaced from 1 down to `1/T` (`T` = [`NUM_TRAIN_TIMESTEPS`]), the last one
//!   dropped, then shifted; a first σ within `1e-6` of 1 is lowered by `1e-6` (so `ln(1 − σ)`
//!   stays finite), then a final 0 is appended. Timesteps are `⌊1000·σ⌋` (integers).
//! * [`flow_match_euler_sigmas`] (`FlowMatchEulerDiscreteScheduler`): `steps` points evenly
//!   spaced, endpoints included, from `σ_max = 1` down to `σ_min = shift(1/T)` (computed in f32,
//!   as diffusers does at construction), and then shifted again, then a final 0. The shift is thus
//!   applied twice to the smallest σ; that is what diffusers does and what parity needs. With 2
//!   steps the grid is `[1, shift(shift(1/T)), 0]` (≈ `[1, 0.0244, 0]` for `s = 5`). Timesteps
//!   are `1000·σ` in f32.
//!
//! The grid arithmetic runs in f64 (as numpy does) and the σ's are then rounded to f32, so these
//! functions return exactly diffusers' `scheduler.sigmas`.

/// The number of training timesteps both diffusers schedulers default to (`num_train_timesteps`).
pub const NUM_TRAIN_TIMESTEPS: usize = 1000;

/// The shift default: Wan2.2's `sample_shift` for TI2V-5B and I2V-A14B (T2V-A14B uses 12.0;
/// Wan2.1 T2V uses 5.0, 3.0 being suggested at 480p).
pub const DEFAULT_SHIFT: f64 = 5.0;

/// `shift(σ) = s·σ / (1 + (s − 1)·σ)` in f64.
///
/// ```
/// use zima_models::schedulers::sigmas::shift_sigma;
/// assert_eq!(shift_sigma(0.5, 1.0), 0.5);
/// assert_eq!(shift_sigma(1.0, 5.0), 1.0);
/// assert!((shift_sigma(0.5, 5.0) - 5.0 / 6.0).abs() < 1e-15);
/// ```
pub fn shift_sigma(sigma: f64, shift: f64) -> f64 {
    shift * sigma / (1.0 + (shift - 1.0) * sigma)
}

/// `shift(σ)` with every operation in f32 (how diffusers' Euler scheduler builds its training σ
/// table with torch f32 tensors and Python-float coefficients).
fn shift_sigma_f32(sigma: f32, shift: f64) -> f32 {
    let a = shift as f32;
    let b = (shift - 1.0) as f32;
    a * sigma / (1.0 + b * sigma)
}

/// numpy's `linspace(start, stop, num)` (endpoint included): `start + i·step`, the last point
/// set to `stop` exactly.
fn linspace(start: f64, stop: f64, num: usize) -> Vec<f64> {
    match num {
        0 => Vec::new(),
        1 => vec![start],
        _ => {
            let step = (stop - start) / (num - 1) as f64;
            let mut v: Vec<f64> = (0..num).map(|i| i as f64 * step + start).collect();
            v[num - 1] = stop;
            v
        }
    }
}

/// The UniPC (flow sigmas) grid: `steps + 1` f32 values, decreasing, the last one 0.
///
/// ```
/// use zima_models::schedulers::sigmas::unipc_flow_sigmas;
/// let s = unipc_flow_sigmas(2, 1.0);
/// assert_eq!(s, vec![(1.0f64 - 1e-6) as f32, 0.5005, 0.0]);
/// ```
pub fn unipc_flow_sigmas(steps: usize, shift: f64) -> Vec<f32> {
    let mut out: Vec<f32> = unipc_flow_sigmas_f64(steps, shift).iter().map(|&s| s as f32).collect();
    out.push(0.0);
    out
}

/// The UniPC grid before the final 0 and before rounding to f32 (`steps` values).
fn unipc_flow_sigmas_f64(steps: usize, shift: f64) -> Vec<f64> {
    let t = NUM_TRAIN_TIMESTEPS as f64;
    let mut grid = linspace(1.0, 1.0 / t, steps + 1);
    grid.truncate(steps);
    let mut sig: Vec<f64> = grid.into_iter().map(|s| shift_sigma(s, shift)).collect();
    if let Some(first) = sig.first_mut() {
        if (*first - 1.0).abs() < 1e-6 {
            *first -= 1e-6;
        }
    }
    sig
}

/// The UniPC timesteps: `⌊T·σ⌋` of the f64 σ's (diffusers casts to int64), `steps` values.
///
/// ```
/// use zima_models::schedulers::sigmas::unipc_flow_timesteps;
/// assert_eq!(unipc_flow_timesteps(2, 5.0), vec![999, 833]);
/// ```
pub fn unipc_flow_timesteps(steps: usize, shift: f64) -> Vec<i64> {
    let t = NUM_TRAIN_TIMESTEPS as f64;
    unipc_flow_sigmas_f64(steps, shift).iter().map(|&s| (s * t) as i64).collect()
}

/// The FlowMatchEuler grid: `steps + 1` f32 values, decreasing, the last one 0.
///
/// ```
/// use zima_models::schedulers::sigmas::flow_match_euler_sigmas;
/// let s = flow_match_euler_sigmas(2, 1.0);
/// assert_eq!(s, vec![1.0, 0.001, 0.0]);
/// ```
pub fn flow_match_euler_sigmas(steps: usize, shift: f64) -> Vec<f32> {
    let t = NUM_TRAIN_TIMESTEPS as f64;
    // Training σ table ends at 1/T (an f32 quotient), shifted in f32; σ_max = shift(1) = 1.
    let train_min = 1.0f32 / NUM_TRAIN_TIMESTEPS as f32;
    let sigma_min = shift_sigma_f32(train_min, shift) as f64;
    let sigma_max = shift_sigma_f32(1.0, shift) as f64;
    let mut out: Vec<f32> =
        linspace(sigma_max * t, sigma_min * t, steps).into_iter().map(|ts| shift_sigma(ts / t, shift) as f32).collect();
    out.push(0.0);
    out
}

/// The FlowMatchEuler timesteps: `T·σ` in f32, `steps` values.
///
/// ```
/// use zima_models::schedulers::sigmas::flow_match_euler_timesteps;
/// assert_eq!(flow_match_euler_timesteps(2, 1.0), vec![1000.0, 1.0]);
/// ```
pub fn flow_match_euler_timesteps(steps: usize, shift: f64) -> Vec<f32> {
    let s = flow_match_euler_sigmas(steps, shift);
    s[..steps].iter().map(|&x| x * NUM_TRAIN_TIMESTEPS as f32).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grids_decrease_to_zero() {
        for shift in [1.0, 3.0, 5.0, 12.0] {
            for steps in [1usize, 2, 8, 50] {
                for g in [unipc_flow_sigmas(steps, shift), flow_match_euler_sigmas(steps, shift)] {
                    assert_eq!(g.len(), steps + 1);
                    assert_eq!(g[steps], 0.0);
                    assert!(g.windows(2).all(|w| w[0] > w[1]), "{g:?}");
                    assert!(g[0] <= 1.0);
                }
            }
        }
    }

    #[test]
    fn shift_fixes_endpoints() {
        for s in [0.5, 1.0, 5.0, 12.0] {
            assert_eq!(shift_sigma(0.0, s), 0.0);
            assert_eq!(shift_sigma(1.0, s), 1.0);
        }
    }

    #[test]
    fn zero_steps_give_only_the_final_zero() {
        assert_eq!(unipc_flow_sigmas(0, 5.0), vec![0.0]);
        assert_eq!(flow_match_euler_sigmas(0, 5.0), vec![0.0]);
        assert!(unipc_flow_timesteps(0, 5.0).is_empty());
    }
}
