//! Per-embodiment normalisation of unified states and actions (docs/design.md §1).
//!
//! Statistics: per coordinate, the robust bounds `lo = P_low`, `hi = P_high` (default the 1st and
//! 99th percentiles) estimated with a [`QuantileSketch`] (rank error ε, default 1e-3 — see
//! [`crate::quantile`] for the algorithm and its guarantee), fitted separately for states and
//! for (chunk-relative) actions, in bounded memory over any number of samples.
//!
//! Mapping: `y = 2 (x − lo) / (hi − lo) − 1`, so `[lo, hi] → [−1, 1]`; the inverse is
//! `x = (y + 1)/2 · (hi − lo) + lo`. Untouched (identity) coordinates: rot6d channels (already
//! unit-scale), coordinates outside the embodiment's mask, and coordinates that never had a finite
//! sample. A range narrower than [`MIN_RANGE`] is widened symmetrically to it, so constant
//! channels map to ≈0 instead of dividing by zero.
//!
//! Clipping policy ([`ClipPolicy`]): by default **no clipping** — values outside the percentile
//! range map outside [−1, 1] and the inverse is exact for every input up to f32 rounding of the
//! normalised value (arithmetic is done in f64; the round trip error is below
//! `4 · f32::EPSILON · (|x| + |lo| + |hi|)`).
//! `ClipPolicy::Clamp(c)` clamps normalised values to `[−c, c]` (useful for training targets with
//! outliers); the inverse is then exact only for inputs whose normalised value lies inside.

use crate::geometry::is_rot6d;
use crate::quantile::{QuantileSketch, DEFAULT_EPSILON};
use crate::slots::{Mask, SLOT_DIM};
use crate::vectors::{ActionChunk, StateVec};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Schema version of the normaliser JSON.
pub const NORMALIZER_SCHEMA_VERSION: u32 = 1;

/// The smallest `hi − lo` a channel is given.
pub const MIN_RANGE: f32 = 1e-4;

/// Errors of fitting, applying or loading a normaliser.
#[derive(Debug, thiserror::Error)]
pub enum NormalizerError {
    /// Percentiles outside (0, 1) or low ≥ high.
    #[error("invalid percentiles ({low}, {high}): need 0 ≤ low < high ≤ 1")]
    Percentiles {
        /// Lower percentile as a fraction.
        low: f64,
        /// Upper percentile as a fraction.
        high: f64,
    },
    /// Nothing was observed for the embodiment.
    #[error("no samples were observed for embodiment '{0}'")]
    NoSamples(String),
    /// The JSON could not be parsed.
    #[error("normaliser {place}: {message}")]
    Parse {
        /// File name or `<string>`.
        place: String,
        /// Parser message.
        message: String,
    },
    /// A schema version this build does not read.
    #[error("normaliser {place}: schema version {found}, this build reads {expected}")]
    Version {
        /// File name or `<string>`.
        place: String,
        /// Version in the file.
        found: u32,
        /// Version this build reads.
        expected: u32,
    },
    /// Wrong vector lengths or non-finite bounds in a loaded file.
    #[error("normaliser {place}: {message}")]
    Invalid {
        /// File name or `<string>`.
        place: String,
        /// What is wrong.
        message: String,
    },
    /// The normaliser is for another embodiment.
    #[error("normaliser is for embodiment '{found}', not '{expected}'")]
    Embodiment {
        /// Expected embodiment.
        expected: String,
        /// Found embodiment.
        found: String,
    },
    /// I/O failure.
    #[error("normaliser {place}: {source}")]
    Io {
        /// File name.
        place: String,
        /// The I/O error.
        source: std::io::Error,
    },
}

/// What to do with values outside the fitted range.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case", tag = "policy", content = "limit")]
pub enum ClipPolicy {
    /// No clipping: exact inverse everywhere (default).
    #[default]
    None,
    /// Clamp normalised values to `[−limit, limit]`.
    Clamp(f32),
}

/// Per-coordinate bounds of one stream (states or actions).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChannelBounds {
    /// Lower bound per coordinate (100 values).
    pub lo: Vec<f32>,
    /// Upper bound per coordinate (100 values).
    pub hi: Vec<f32>,
    /// Coordinates that are rescaled (valid, not rot6d, observed).
    pub scaled: Mask,
    /// Finite samples seen per coordinate.
    pub count: Vec<u64>,
}

impl ChannelBounds {
    fn identity() -> ChannelBounds {
        ChannelBounds {
            lo: vec![-1.0; SLOT_DIM],
            hi: vec![1.0; SLOT_DIM],
            scaled: Mask::EMPTY,
            count: vec![0; SLOT_DIM],
        }
    }

    fn validate(&self, place: &str, what: &str) -> Result<(), NormalizerError> {
        let bad = |m: String| NormalizerError::Invalid { place: place.to_string(), message: m };
        for (name, len) in [("lo", self.lo.len()), ("hi", self.hi.len()), ("count", self.count.len())] {
            if len != SLOT_DIM {
                return Err(bad(format!("{what}.{name} has {len} entries, expected {SLOT_DIM}")));
            }
        }
        for i in self.scaled.indices() {
            let (lo, hi) = (self.lo[i], self.hi[i]);
            if !lo.is_finite() || !hi.is_finite() || hi - lo < MIN_RANGE * 0.5 {
                return Err(bad(format!("{what} coordinate {i}: bad bounds [{lo}, {hi}]")));
            }
        }
        Ok(())
    }

    fn apply(&self, clip: ClipPolicy, values: &mut [f32]) {
        for (j, v) in values.iter_mut().enumerate() {
            let i = j % SLOT_DIM;
            if !self.scaled.get(i) {
                continue;
            }
            let (lo, hi) = (self.lo[i] as f64, self.hi[i] as f64);
            let mut y = 2.0 * (*v as f64 - lo) / (hi - lo) - 1.0;
            if let ClipPolicy::Clamp(c) = clip {
                let c = c.abs() as f64;
                y = y.clamp(-c, c);
            }
            *v = y as f32;
        }
    }

    fn invert(&self, values: &mut [f32]) {
        for (j, v) in values.iter_mut().enumerate() {
            let i = j % SLOT_DIM;
            if !self.scaled.get(i) {
                continue;
            }
            let (lo, hi) = (self.lo[i] as f64, self.hi[i] as f64);
            *v = ((*v as f64 + 1.0) * 0.5 * (hi - lo) + lo) as f32;
        }
    }
}

/// Fitted normalisation statistics of one embodiment, saved with checkpoints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalizer {
    /// Schema version ([`NORMALIZER_SCHEMA_VERSION`]).
    pub schema_version: u32,
    /// The embodiment these statistics belong to.
    pub embodiment: String,
    /// Lower and upper percentile as fractions (default 0.01, 0.99).
    pub percentiles: (f64, f64),
    /// Rank error of the sketches used to fit.
    pub epsilon: f64,
    /// Clipping policy of [`Normalizer::normalize_state`] / [`Normalizer::normalize_chunk`].
    pub clip: ClipPolicy,
    /// Bounds of the state stream.
    pub state: ChannelBounds,
    /// Bounds of the action stream (chunk-relative actions when training uses them).
    pub action: ChannelBounds,
}

impl Normalizer {
    /// The identity normaliser (nothing scaled) for `embodiment`.
    pub fn identity(embodiment: &str) -> Normalizer {
        Normalizer {
            schema_version: NORMALIZER_SCHEMA_VERSION,
            embodiment: embodiment.to_string(),
            percentiles: (0.01, 0.99),
            epsilon: DEFAULT_EPSILON,
            clip: ClipPolicy::None,
            state: ChannelBounds::identity(),
            action: ChannelBounds::identity(),
        }
    }

    /// Normalises a state in place (masked, rot6d and unobserved coordinates untouched).
    pub fn normalize_state(&self, s: &mut StateVec) {
        self.state.apply(self.clip, &mut s.values);
        s.zero_masked();
    }

    /// Restores physical units of a normalised state.
    pub fn denormalize_state(&self, s: &mut StateVec) {
        self.state.invert(&mut s.values);
        s.zero_masked();
    }

    /// Normalises every step of an action chunk in place.
    pub fn normalize_chunk(&self, c: &mut ActionChunk) {
        self.action.apply(self.clip, &mut c.values);
        c.zero_masked();
    }

    /// Restores physical units of a normalised action chunk.
    pub fn denormalize_chunk(&self, c: &mut ActionChunk) {
        self.action.invert(&mut c.values);
        c.zero_masked();
    }

    /// Errors unless these statistics are for `embodiment`.
    pub fn check_embodiment(&self, embodiment: &str) -> Result<(), NormalizerError> {
        if self.embodiment == embodiment {
            Ok(())
        } else {
            Err(NormalizerError::Embodiment { expected: embodiment.to_string(), found: self.embodiment.clone() })
        }
    }

    /// Serialises to pretty JSON.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"))
    }

    /// Parses and validates JSON; `place` names the source in errors.
    pub fn from_json(text: &str, place: &str) -> Result<Normalizer, NormalizerError> {
        let value: serde_json::Value = serde_json::from_str(text)
            .map_err(|e| NormalizerError::Parse { place: place.into(), message: e.to_string() })?;
        let found = value.get("schema_version").and_then(|v| v.as_u64()).unwrap_or(0) as u32;
        if found != NORMALIZER_SCHEMA_VERSION {
            return Err(NormalizerError::Version { place: place.into(), found, expected: NORMALIZER_SCHEMA_VERSION });
        }
        let n: Normalizer = serde_json::from_value(value)
            .map_err(|e| NormalizerError::Parse { place: place.into(), message: e.to_string() })?;
        n.state.validate(place, "state")?;
        n.action.validate(place, "action")?;
        Ok(n)
    }

    /// Writes JSON atomically (temporary file in the same folder, then rename).
    pub fn save(&self, path: &Path) -> Result<(), NormalizerError> {
        crate::io::write_atomic(path, self.to_json().as_bytes())
            .map_err(|source| NormalizerError::Io { place: path.display().to_string(), source })
    }

    /// Reads and validates a JSON file.
    pub fn load(path: &Path) -> Result<Normalizer, NormalizerError> {
        let place = path.display().to_string();
        let text =
            std::fs::read_to_string(path).map_err(|source| NormalizerError::Io { place: place.clone(), source })?;
        Normalizer::from_json(&text, &place)
    }
}

/// Settings of a normaliser fit.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FitConfig {
    /// Lower percentile as a fraction (default 0.01).
    pub low: f64,
    /// Upper percentile as a fraction (default 0.99).
    pub high: f64,
    /// Sketch rank error (default 1e-3).
    pub epsilon: f64,
    /// Clipping policy stored in the result.
    pub clip: ClipPolicy,
}

impl Default for FitConfig {
    fn default() -> FitConfig {
        FitConfig { low: 0.01, high: 0.99, epsilon: DEFAULT_EPSILON, clip: ClipPolicy::None }
    }
}

/// Streaming fitter: observe states and chunks, then [`NormalizerFitter::finish`].
#[derive(Debug, Clone)]
pub struct NormalizerFitter {
    embodiment: String,
    config: FitConfig,
    state: Vec<Option<QuantileSketch>>,
    action: Vec<Option<QuantileSketch>>,
}

impl NormalizerFitter {
    /// A fitter for `embodiment`.
    pub fn new(embodiment: &str, config: FitConfig) -> Result<NormalizerFitter, NormalizerError> {
        let FitConfig { low, high, .. } = config;
        if !(low.is_finite() && high.is_finite() && 0.0 <= low && low < high && high <= 1.0) {
            return Err(NormalizerError::Percentiles { low, high });
        }
        Ok(NormalizerFitter {
            embodiment: embodiment.to_string(),
            config,
            state: vec![None; SLOT_DIM],
            action: vec![None; SLOT_DIM],
        })
    }

    fn observe(sketches: &mut [Option<QuantileSketch>], eps: f64, values: &[f32], mask: Mask) {
        for i in mask.indices() {
            if is_rot6d(i) {
                continue;
            }
            sketches[i].get_or_insert_with(|| QuantileSketch::new(eps)).insert(values[i] as f64);
        }
    }

    /// Observes one state (its valid, non-rot6d coordinates).
    pub fn observe_state(&mut self, s: &StateVec) {
        Self::observe(&mut self.state, self.config.epsilon, &s.values, s.mask);
    }

    /// Observes every valid step of an action chunk.
    pub fn observe_chunk(&mut self, c: &ActionChunk) {
        for h in 0..c.horizon() {
            if c.step_mask[h] {
                Self::observe(&mut self.action, self.config.epsilon, c.step(h), c.mask);
            }
        }
    }

    fn bounds(&self, sketches: &mut [Option<QuantileSketch>]) -> ChannelBounds {
        let mut b = ChannelBounds::identity();
        for (i, sk) in sketches.iter_mut().enumerate() {
            let Some(sk) = sk else { continue };
            let (Some(lo), Some(hi)) = (sk.quantile(self.config.low), sk.quantile(self.config.high)) else {
                continue;
            };
            let (mut lo, mut hi) = (lo as f32, hi as f32);
            if hi - lo < MIN_RANGE {
                let mid = 0.5 * (lo + hi);
                lo = mid - 0.5 * MIN_RANGE;
                hi = mid + 0.5 * MIN_RANGE;
            }
            b.lo[i] = lo;
            b.hi[i] = hi;
            b.count[i] = sk.count();
            b.scaled.set(i, true);
        }
        b
    }

    /// The fitted normaliser.
    pub fn finish(mut self) -> Result<Normalizer, NormalizerError> {
        let mut st = std::mem::take(&mut self.state);
        let mut ac = std::mem::take(&mut self.action);
        let state = self.bounds(&mut st);
        let action = self.bounds(&mut ac);
        if state.count.iter().all(|&c| c == 0) && action.count.iter().all(|&c| c == 0) {
            return Err(NormalizerError::NoSamples(self.embodiment));
        }
        Ok(Normalizer {
            schema_version: NORMALIZER_SCHEMA_VERSION,
            embodiment: self.embodiment,
            percentiles: (self.config.low, self.config.high),
            epsilon: self.config.epsilon,
            clip: self.config.clip,
            state,
            action,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::slots::{mask_of, Slot, SlotUse};
    use proptest::prelude::*;

    struct Rng(u64);
    impl Rng {
        fn uniform(&mut self) -> f64 {
            self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((self.0 >> 11) as f64 + 0.5) / ((1u64 << 53) as f64)
        }
        fn normal(&mut self) -> f64 {
            let (u1, u2) = (self.uniform(), self.uniform());
            (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
        }
    }

    fn droid_mask() -> Mask {
        mask_of(&[SlotUse::full(Slot::LeftEef), SlotUse::full(Slot::LeftGripper), SlotUse::full(Slot::LeftArm)])
    }

    #[test]
    fn fit_recovers_known_percentiles() {
        // coordinate 0 ~ N(0.5, 0.2²) → P1/P99 = 0.5 ∓ 2.3263·0.2; coordinate 20 ~ U(-2, 1).
        let mut f = NormalizerFitter::new("droid", FitConfig::default()).expect("config");
        let mut rng = Rng(42);
        let n = 300_000;
        let mut col0 = Vec::with_capacity(n);
        for _ in 0..n {
            let mut s = StateVec::zeros(droid_mask());
            s.values[0] = (0.5 + 0.2 * rng.normal()) as f32;
            s.values[20] = (-2.0 + 3.0 * rng.uniform()) as f32;
            s.values[3] = 7.0; // rot6d: must stay unscaled
            col0.push(s.values[0] as f64);
            f.observe_state(&s);
        }
        let norm = f.finish().expect("fit");
        let z = 2.326_347_874;
        // Sampling error of a percentile at n=3e5 is ~0.003 here, the sketch's rank error 0.1%
        // of n moves P1 by ~0.0013: allow 0.01.
        assert!((norm.state.lo[0] as f64 - (0.5 - z * 0.2)).abs() < 0.01, "{}", norm.state.lo[0]);
        assert!((norm.state.hi[0] as f64 - (0.5 + z * 0.2)).abs() < 0.01, "{}", norm.state.hi[0]);
        assert!((norm.state.lo[20] + 1.97).abs() < 0.01 && (norm.state.hi[20] - 0.97).abs() < 0.01);
        // The estimate's rank in the data is within ε·n of the requested rank.
        col0.sort_by(f64::total_cmp);
        let rank = col0.partition_point(|&x| x < norm.state.lo[0] as f64) as f64;
        assert!((rank - 0.01 * n as f64).abs() <= 1e-3 * n as f64 + 2.0, "rank {rank}");
        assert!(!norm.state.scaled.get(3), "rot6d untouched");
        assert!(!norm.state.scaled.get(50), "masked untouched");
        assert!(norm.state.scaled.get(9), "gripper observed (constant 0 → widened)");
    }

    fn fitted() -> Normalizer {
        let mut f = NormalizerFitter::new("droid", FitConfig::default()).expect("config");
        let mut rng = Rng(3);
        for _ in 0..5000 {
            let mut s = StateVec::zeros(droid_mask());
            for i in droid_mask().indices() {
                s.values[i] = (rng.normal() * (i as f64 + 1.0)) as f32;
            }
            f.observe_state(&s);
            let mut c = ActionChunk::zeros(2, droid_mask());
            c.values[..SLOT_DIM].copy_from_slice(&s.values);
            c.step_mask[1] = false;
            f.observe_chunk(&c);
        }
        f.finish().expect("fit")
    }

    proptest! {
        #[test]
        fn normalize_inverts_exactly(vals in prop::collection::vec(-50.0f32..50.0, SLOT_DIM)) {
            let norm = fitted();
            let mut s = StateVec::from_slice(&vals, droid_mask()).expect("len");
            let orig = s.clone();
            norm.normalize_state(&mut s);
            for i in 0..SLOT_DIM {
                if !droid_mask().get(i) || is_rot6d(i) {
                    prop_assert_eq!(s.values[i], orig.values[i]);
                }
            }
            norm.denormalize_state(&mut s);
            for i in 0..SLOT_DIM {
                let scale = orig.values[i].abs() + norm.state.lo[i].abs() + norm.state.hi[i].abs();
                let tol = 4.0 * f32::EPSILON * scale.max(1.0);
                prop_assert!((s.values[i] - orig.values[i]).abs() <= tol,
                    "{}: {} vs {}", i, s.values[i], orig.values[i]);
            }
        }
    }

    #[test]
    fn range_maps_to_unit_interval_and_clamps() {
        let mut norm = fitted();
        let mut s = StateVec::zeros(droid_mask());
        s.values[0] = norm.state.lo[0];
        s.values[1] = norm.state.hi[1];
        s.values[2] = norm.state.hi[2] + 100.0;
        norm.normalize_state(&mut s);
        assert!((s.values[0] + 1.0).abs() < 1e-6 && (s.values[1] - 1.0).abs() < 1e-6);
        assert!(s.values[2] > 1.0, "no clipping by default");
        norm.clip = ClipPolicy::Clamp(1.5);
        let mut s2 = StateVec::zeros(droid_mask());
        s2.values[2] = 1e6;
        norm.normalize_state(&mut s2);
        assert_eq!(s2.values[2], 1.5);
    }

    #[test]
    fn json_round_trip_and_errors() {
        let norm = fitted();
        let json = norm.to_json();
        assert!(json.contains("\"embodiment\": \"droid\"") && json.contains("schema_version"));
        let back = Normalizer::from_json(&json, "<test>").expect("parse");
        assert_eq!(back, norm);
        assert!(back.check_embodiment("droid").is_ok());
        assert!(matches!(back.check_embodiment("aloha"), Err(NormalizerError::Embodiment { .. })));
        let v2 = json.replace("\"schema_version\": 1", "\"schema_version\": 2");
        assert!(matches!(Normalizer::from_json(&v2, "x.json"), Err(NormalizerError::Version { found: 2, .. })));
        assert!(matches!(Normalizer::from_json("{", "x.json"), Err(NormalizerError::Parse { .. })));
        let mut broken = norm.clone();
        broken.state.lo.pop();
        let err =
            Normalizer::from_json(&serde_json::to_string(&broken).expect("ser"), "b.json").expect_err("short vector");
        assert!(err.to_string().contains("state.lo has 99 entries"), "{err}");
        assert!(NormalizerFitter::new("x", FitConfig { low: 0.9, high: 0.1, ..Default::default() }).is_err());
        let empty = NormalizerFitter::new("x", FitConfig::default()).expect("cfg");
        assert!(matches!(empty.finish(), Err(NormalizerError::NoSamples(_))));
    }

    #[test]
    fn save_load_atomic() {
        let dir = std::env::temp_dir().join(format!("zima-norm-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let path = dir.join("norm.json");
        let norm = fitted();
        norm.save(&path).expect("save");
        assert_eq!(Normalizer::load(&path).expect("load"), norm);
        assert!(Normalizer::load(&dir.join("missing.json")).is_err());
        std::fs::remove_dir_all(&dir).ok();
    }
}
