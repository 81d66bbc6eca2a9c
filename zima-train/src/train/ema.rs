//! An exponential moving average of a stage's model weights (`[train] ema = 0.999`), the
//! Polyak average diffusion and flow policies are usually served with: the optimiser keeps
//! training the live weights at its learning rate, the run writes the average.
//!
//! After optimiser update `n` (counted from 0 over all runs of the stage, resumed runs included)
//! every trainable value moves as `v ← d·v + (1 − d)·w` with
//! `d = min(decay, (1 + n) / (10 + n))` — the warm-up that keeps the first updates from
//! anchoring the average at the random initialisation (the schedule of diffusers' `EMAModel`
//! with `use_ema_warmup = false`). Frozen parameters are not averaged: their value is the live
//! one. The average lives in checkpoints as group `ema` (the live weights stay in the model's
//! group, so a resumed run continues both), and the stage's model file holds the average.

use zima_models::engine::{ParamStore, Tensor};

use super::TrainError;

/// The moving average of one parameter store's trainable values.
#[derive(Debug, Clone)]
pub struct Ema {
    decay: f32,
    updates: u64,
    /// Per parameter id: the average, `None` for a frozen parameter.
    values: Vec<Option<Vec<f32>>>,
}

impl Ema {
    /// An average that starts at `store`'s values; `decay` in `(0, 1)`.
    pub fn new(decay: f32, store: &ParamStore) -> Result<Ema, TrainError> {
        if !(decay > 0.0 && decay < 1.0) {
            return Err(bad(format!("train.ema is a decay in (0, 1), got {decay}")));
        }
        let mut values = Vec::with_capacity(store.len());
        for id in store.ids() {
            values.push(if store.is_frozen(id)? { None } else { Some(store.value(id)?.to_vec()) });
        }
        Ok(Ema { decay, updates: 0, values })
    }

    /// Updates done so far.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// The decay update `n` uses (see the module docs).
    pub fn decay_at(&self, n: u64) -> f32 {
        let warm = (1.0 + n as f64) / (10.0 + n as f64);
        (self.decay as f64).min(warm) as f32
    }

    /// Moves the average toward `store`'s current values (one optimiser update).
    pub fn update(&mut self, store: &ParamStore) -> Result<(), TrainError> {
        self.check(store)?;
        let d = self.decay_at(self.updates);
        for (id, v) in store.ids().zip(self.values.iter_mut()) {
            let Some(v) = v else { continue };
            let w = store.value(id)?;
            match w.as_slice() {
                Some(w) => blend(v, w, d),
                None => blend(v, &w.to_vec(), d),
            }
        }
        self.updates += 1;
        Ok(())
    }

    /// A copy of `store` holding the average (frozen parameters keep their live values).
    pub fn averaged(&self, store: &ParamStore) -> Result<ParamStore, TrainError> {
        self.check(store)?;
        let mut out = store.clone();
        for (id, v) in store.ids().zip(&self.values) {
            if let Some(v) = v {
                let shape = store.value(id)?.shape().to_vec();
                out.set_value(id, Tensor::from_vec(v.clone(), &shape)?)?;
            }
        }
        Ok(out)
    }

    /// Restores a saved average (`saved`: [`Ema::averaged`]'s store, read back from a
    /// checkpoint) after `updates` updates.
    pub fn restore(&mut self, saved: &ParamStore, updates: u64) -> Result<(), TrainError> {
        self.check(saved)?;
        for (id, v) in saved.ids().zip(self.values.iter_mut()) {
            if let Some(v) = v {
                *v = saved.value(id)?.to_vec();
            }
        }
        self.updates = updates;
        Ok(())
    }

    fn check(&self, store: &ParamStore) -> Result<(), TrainError> {
        if store.len() != self.values.len() {
            return Err(bad(format!(
                "the weight average holds {} parameters, the model {}",
                self.values.len(),
                store.len()
            )));
        }
        Ok(())
    }
}

/// `v ← d·v + (1 − d)·w`.
fn blend(v: &mut [f32], w: &[f32], d: f32) {
    let e = 1.0 - d;
    for (a, &b) in v.iter_mut().zip(w) {
        *a = d * *a + e * b;
    }
}

fn bad(message: String) -> TrainError {
    TrainError::Settings(message)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn store(vals: &[f32]) -> Result<ParamStore, TrainError> {
        let mut s = ParamStore::new();
        s.add("w", Tensor::from_vec(vals.to_vec(), &[vals.len()])?)?;
        s.add("frozen", Tensor::from_vec(vec![5.0], &[1])?)?;
        let id = s.id("frozen")?;
        s.set_frozen(id, true)?;
        Ok(s)
    }

    #[test]
    fn the_average_follows_the_warm_up_schedule_and_skips_frozen_values() -> Result<(), TrainError> {
        let mut s = store(&[0.0, 1.0])?;
        let mut ema = Ema::new(0.9, &s)?;
        // update 0: d = min(0.9, 1/10) = 0.1
        let id = s.id("w")?;
        s.set_value(id, Tensor::from_vec(vec![10.0, 1.0], &[2])?)?;
        ema.update(&s)?;
        let a = ema.averaged(&s)?;
        let w = a.value(id)?.to_vec();
        assert!((w[0] - 9.0).abs() < 1e-6 && (w[1] - 1.0).abs() < 1e-6, "{w:?}");
        // update 1: d = min(0.9, 2/11)
        ema.update(&s)?;
        let d = 2.0f32 / 11.0;
        let w = ema.averaged(&s)?.value(id)?.to_vec();
        assert!((w[0] - (d * 9.0 + (1.0 - d) * 10.0)).abs() < 1e-5, "{w:?}");
        // far on the decay caps the warm-up
        assert_eq!(ema.decay_at(10_000), 0.9);
        // the frozen value is the live one
        let f = s.id("frozen")?;
        s.set_value(f, Tensor::from_vec(vec![7.0], &[1])?)?;
        assert_eq!(ema.averaged(&s)?.value(f)?.to_vec(), [7.0]);
        Ok(())
    }

    #[test]
    fn a_restored_average_continues_as_the_uninterrupted_one() -> Result<(), TrainError> {
        let mut s = store(&[1.0, -1.0])?;
        let id = s.id("w")?;
        let mut a = Ema::new(0.99, &s)?;
        for k in 0..5 {
            s.set_value(id, Tensor::from_vec(vec![k as f32, 2.0 * k as f32], &[2])?)?;
            a.update(&s)?;
        }
        let mut b = Ema::new(0.99, &s)?;
        b.restore(&a.averaged(&s)?, a.updates())?;
        s.set_value(id, Tensor::from_vec(vec![9.0, 9.0], &[2])?)?;
        a.update(&s)?;
        b.update(&s)?;
        assert_eq!(a.averaged(&s)?.value(id)?.to_vec(), b.averaged(&s)?.value(id)?.to_vec());
        Ok(())
    }

    #[test]
    fn a_decay_outside_zero_one_is_refused() -> Result<(), TrainError> {
        let s = store(&[0.0])?;
        for d in [0.0, 1.0, -0.5, f32::NAN] {
            assert!(Ema::new(d, &s).is_err(), "{d}");
        }
        Ok(())
    }
}
