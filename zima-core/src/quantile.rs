//! A streaming quantile sketch with a deterministic rank-error bound (Greenwald–Khanna).
//!
//! Written by hand: the normaliser needs per-channel percentiles over millions of samples in
//! bounded memory, and no small, maintained crate offers a deterministic-error sketch that
//! serialises with serde and has no heavy dependencies.
//!
//! # Algorithm
//!
//! Greenwald & Khanna (SIGMOD 2001), with batched insertion. The summary is a sorted list of
//! tuples `(v, g, Δ)`: `g` is the rank gap to the previous tuple and `Δ` the rank uncertainty of
//! `v`, with the invariant `g + Δ ≤ ⌊2εn⌋`. Incoming values are buffered, sorted, and merged
//! into the summary in one pass (each new value takes `Δ = g_succ + Δ_succ − 1` from its
//! successor — 0 for a new minimum or maximum, which are therefore exact); then adjacent tuples
//! are merged while the invariant allows.
//!
//! # Error
//!
//! [`QuantileSketch::quantile`]`(φ)` returns a sample value whose rank among the `n` observed
//! values is within `ε·n` of `⌈φ·n⌉` (plus one for rounding); `φ = 0` and `φ = 1` return the
//! exact minimum and maximum. With the default `ε = 1e-3` the
//! 1st percentile of a million samples is a value whose rank lies between 9 000 and 11 000.
//! Memory is `O((1/ε)·log(ε·n))` tuples in the worst case (typically a few `1/ε`), independent
//! of `n` otherwise; the buffer adds at most `1/(2ε)` values.

use serde::{Deserialize, Serialize};

/// Default rank error ε of the normaliser's sketches.
pub const DEFAULT_EPSILON: f64 = 1e-3;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
struct Tuple {
    v: f64,
    g: u64,
    delta: u64,
}

/// A Greenwald–Khanna ε-approximate quantile summary of a stream of finite values.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct QuantileSketch {
    eps: f64,
    n: u64,
    tuples: Vec<Tuple>,
    buffer: Vec<f64>,
    rejected: u64,
}

impl QuantileSketch {
    /// A new sketch with rank error `eps` (clamped to `[1e-6, 0.5]`).
    pub fn new(eps: f64) -> QuantileSketch {
        let eps = if eps.is_finite() { eps.clamp(1e-6, 0.5) } else { DEFAULT_EPSILON };
        QuantileSketch { eps, n: 0, tuples: Vec::new(), buffer: Vec::new(), rejected: 0 }
    }

    /// The rank error ε.
    pub fn epsilon(&self) -> f64 {
        self.eps
    }

    fn buffer_cap(&self) -> usize {
        ((1.0 / (2.0 * self.eps)) as usize).clamp(64, 1 << 16)
    }

    /// Adds one value; NaN and ±Inf are counted as rejected and otherwise ignored.
    pub fn insert(&mut self, v: f64) {
        if !v.is_finite() {
            self.rejected += 1;
            return;
        }
        self.buffer.push(v);
        if self.buffer.len() >= self.buffer_cap() {
            self.flush();
        }
    }

    /// Number of finite values observed.
    pub fn count(&self) -> u64 {
        self.n + self.buffer.len() as u64
    }

    /// Number of non-finite values that were ignored.
    pub fn rejected(&self) -> u64 {
        self.rejected
    }

    /// Number of tuples held (memory use, for tests and reports).
    pub fn size(&self) -> usize {
        self.tuples.len() + self.buffer.len()
    }

    fn flush(&mut self) {
        if self.buffer.is_empty() {
            return;
        }
        self.buffer.sort_by(f64::total_cmp);
        let mut merged = Vec::with_capacity(self.tuples.len() + self.buffer.len());
        let mut old = self.tuples.iter().copied().peekable();
        for &b in &self.buffer {
            while let Some(t) = old.peek() {
                if t.v <= b {
                    merged.push(*t);
                    old.next();
                } else {
                    break;
                }
            }
            // Successor = next old tuple; none means b is the new maximum. b is the new minimum
            // when nothing precedes it.
            let delta = match old.peek() {
                Some(s) if !merged.is_empty() => (s.g + s.delta).saturating_sub(1),
                _ => 0,
            };
            merged.push(Tuple { v: b, g: 1, delta });
        }
        merged.extend(old);
        self.n += self.buffer.len() as u64;
        self.buffer.clear();
        self.tuples = merged;
        self.compress();
    }

    fn compress(&mut self) {
        let cap = (2.0 * self.eps * self.n as f64).floor() as u64;
        if self.tuples.len() < 3 {
            return;
        }
        // Right to left: fold tuple i into i+1 while the invariant allows; the first (minimum)
        // and last (maximum) tuples are kept.
        let mut out: Vec<Tuple> = Vec::with_capacity(self.tuples.len());
        let last = self.tuples.len() - 1;
        out.push(self.tuples[last]);
        for i in (1..last).rev() {
            let t = self.tuples[i];
            let head = out.last_mut().expect("out holds the last tuple");
            if t.g + head.g + head.delta <= cap {
                head.g += t.g;
            } else {
                out.push(t);
            }
        }
        out.push(self.tuples[0]);
        out.reverse();
        self.tuples = out;
    }

    /// An ε-approximate φ-quantile (φ clamped to [0, 1]); `None` when no value was observed.
    ///
    /// ```
    /// use zima_core::quantile::QuantileSketch;
    /// let mut s = QuantileSketch::new(1e-3);
    /// for i in 0..10_000 { s.insert(i as f64); }
    /// let p99 = s.quantile(0.99).unwrap();
    /// assert!((p99 - 9_899.0).abs() <= 11.0);
    /// ```
    pub fn quantile(&mut self, phi: f64) -> Option<f64> {
        self.flush();
        let n = self.n;
        if n == 0 {
            return None;
        }
        let phi = if phi.is_finite() { phi.clamp(0.0, 1.0) } else { 0.5 };
        // The extremes are kept exactly (never merged away).
        if phi == 0.0 {
            return self.tuples.first().map(|t| t.v);
        }
        if phi == 1.0 {
            return self.tuples.last().map(|t| t.v);
        }
        let r = ((phi * n as f64).ceil() as u64).clamp(1, n) as f64;
        let bound = self.eps * n as f64;
        let mut rmin = 0u64;
        let mut prev = self.tuples[0].v;
        for t in &self.tuples {
            rmin += t.g;
            if (rmin + t.delta) as f64 > r + bound {
                return Some(prev);
            }
            prev = t.v;
        }
        Some(prev)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lcg(seed: &mut u64) -> f64 {
        *seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((*seed >> 11) as f64) / ((1u64 << 53) as f64)
    }

    fn check_rank_error(data: &[f64], eps: f64) {
        let mut s = QuantileSketch::new(eps);
        for &x in data {
            s.insert(x);
        }
        let mut sorted = data.to_vec();
        sorted.sort_by(f64::total_cmp);
        let n = data.len() as f64;
        for phi in [0.0, 0.001, 0.01, 0.05, 0.25, 0.5, 0.75, 0.95, 0.99, 0.999, 1.0] {
            let q = s.quantile(phi).expect("non-empty");
            let r = (phi * n).ceil().clamp(1.0, n);
            // The ranks q occupies in the data (ties give a range).
            let lo = sorted.partition_point(|&x| x < q) as f64 + 1.0;
            let hi = sorted.partition_point(|&x| x <= q) as f64;
            let err = if r < lo {
                lo - r
            } else if r > hi {
                r - hi
            } else {
                0.0
            };
            assert!(err <= eps * n + 1.0, "phi {phi}: rank error {err} > {}", eps * n);
        }
        assert_eq!(s.quantile(0.0), sorted.first().copied(), "min exact");
        assert_eq!(s.quantile(1.0), sorted.last().copied(), "max exact");
    }

    #[test]
    fn rank_error_uniform_and_sorted_streams() {
        let mut seed = 7;
        let uni: Vec<f64> = (0..200_000).map(|_| lcg(&mut seed)).collect();
        check_rank_error(&uni, 1e-3);
        let asc: Vec<f64> = (0..100_000).map(|i| i as f64).collect();
        check_rank_error(&asc, 1e-3);
        let desc: Vec<f64> = (0..100_000).rev().map(|i| i as f64).collect();
        check_rank_error(&desc, 5e-3);
        let ties: Vec<f64> = (0..50_000).map(|i| (i % 7) as f64).collect();
        check_rank_error(&ties, 1e-3);
    }

    #[test]
    fn memory_is_bounded() {
        let mut s = QuantileSketch::new(1e-3);
        let mut seed = 1;
        for _ in 0..1_000_000 {
            s.insert(lcg(&mut seed));
        }
        s.quantile(0.5);
        assert!(s.size() < 20_000, "size {}", s.size());
    }

    #[test]
    fn empty_and_non_finite() {
        let mut s = QuantileSketch::new(0.01);
        assert_eq!(s.quantile(0.5), None);
        s.insert(f64::NAN);
        s.insert(f64::INFINITY);
        assert_eq!(s.rejected(), 2);
        assert_eq!(s.quantile(0.5), None);
        s.insert(3.0);
        assert_eq!(s.quantile(0.5), Some(3.0));
        assert_eq!(s.quantile(f64::NAN), Some(3.0));
    }
}
