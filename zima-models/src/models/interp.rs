//! Channel interpolation: how the Fast DiT is initialised from the wider Slow DiT (docs/design.md §4).
//!
//! Every axis whose size differs between a Slow and a Fast parameter of the same name is
//! resampled by **linear interpolation with aligned end points** (`align_corners = true`):
//! Fast channel `i` of `n_f` reads Slow position `x = i·(n_s − 1)/(n_f − 1)` and mixes its two
//! neighbours. The operator is a matrix `M [n_f, n_s]`, applied as `W_f = M_out · W_s · M_inᵀ`
//! (and along any other differing axis).
//!
//! Axes with head structure are resampled **per head segment**: the model width `D = H·Dh`
//! (and the 6·D of `time_projection`, the 2·D / 6·D of modulations) is treated as `H·m`
//! segments of `Dh` channels, each mapped to `Dh_f` channels on its own, so Fast head `h` is
//! initialised from Slow head `h` (Fast keeps Slow's head count) and no head mixes into
//! another. The FFN hidden axis (`ffn.0` rows, `ffn.2` columns) is one segment. Values are not
//! rescaled (LayerNorm/RMSNorm after every width change absorbs the magnitude).
//!
//! The per-head guidance adapter `[H, Dh_f, Dh_s]` is initialised with the same per-head
//! operator, so at initialisation the adapted Slow K/V equal the Slow K/V resampled exactly as
//! Fast's own keys were.

use crate::engine::error::{invalid, shape_err};
use crate::engine::{Result, Tensor};

/// The `[n_f, n_s]` interpolation matrix of `segments` independent blocks (row-major).
pub fn matrix(n_f: usize, n_s: usize, segments: usize) -> Result<Vec<f32>> {
    if segments == 0 || !n_f.is_multiple_of(segments) || !n_s.is_multiple_of(segments) {
        return Err(invalid("interp::matrix", format!("{n_s} → {n_f} channels do not split into {segments} segments")));
    }
    let (bf, bs) = (n_f / segments, n_s / segments);
    let mut m = vec![0.0f32; n_f * n_s];
    for sgm in 0..segments {
        for i in 0..bf {
            let x = if bf == 1 { 0.0 } else { i as f64 * (bs - 1) as f64 / (bf - 1) as f64 };
            let j0 = (x.floor() as usize).min(bs - 1);
            let frac = (x - j0 as f64) as f32;
            let row = (sgm * bf + i) * n_s + sgm * bs;
            m[row + j0] += 1.0 - frac;
            if frac > 0.0 && j0 + 1 < bs {
                m[row + j0 + 1] += frac;
            }
        }
    }
    Ok(m)
}

/// Resample `t` along `axis` with `m [n_f, n_s]`.
pub fn along(t: &Tensor, axis: usize, m: &[f32], n_f: usize) -> Result<Tensor> {
    let s = t.shape().to_vec();
    if axis >= s.len() || m.len() != n_f * s[axis] {
        return Err(shape_err(
            "interp::along",
            "t",
            format!("an axis {axis} of {} channels", m.len() / n_f.max(1)),
            &s,
        ));
    }
    let n_s = s[axis];
    let outer: usize = s[..axis].iter().product();
    let inner: usize = s[axis + 1..].iter().product();
    let src = t.to_vec();
    // the operator is sparse (≤ 2 entries per row): keep the non-zeros only
    let nz: Vec<Vec<(usize, f32)>> =
        (0..n_f).map(|i| (0..n_s).filter(|&j| m[i * n_s + j] != 0.0).map(|j| (j, m[i * n_s + j])).collect()).collect();
    let mut out = vec![0.0f32; outer * n_f * inner];
    for o in 0..outer {
        for (i, row_nz) in nz.iter().enumerate() {
            let dst = &mut out[(o * n_f + i) * inner..(o * n_f + i + 1) * inner];
            for &(j, w) in row_nz {
                let row = &src[(o * n_s + j) * inner..(o * n_s + j + 1) * inner];
                for (d, v) in dst.iter_mut().zip(row) {
                    *d += w * v;
                }
            }
        }
    }
    let mut shape = s;
    shape[axis] = n_f;
    Tensor::from_vec(out, &shape)
}

/// Resample a Slow parameter to a Fast shape. `plain_axes` are resampled as one segment (the
/// FFN hidden axis); every other differing axis in segments of the Slow head width `dh_s`.
pub fn resample(
    slow: &Tensor,
    fast_shape: &[usize],
    dh_s: usize,
    dh_f: usize,
    plain_axes: &[usize],
    name: &str,
) -> Result<Tensor> {
    let s = slow.shape().to_vec();
    if s.len() != fast_shape.len() {
        return Err(shape_err("interp::resample", name, format!("rank {}", fast_shape.len()), &s));
    }
    let mut t = slow.clone();
    for (axis, (&ns, &nf)) in s.iter().zip(fast_shape).enumerate() {
        if ns == nf {
            continue;
        }
        let segments = if plain_axes.contains(&axis) {
            1
        } else {
            if ns % dh_s != 0 || nf != (ns / dh_s) * dh_f {
                return Err(invalid(
                    "interp::resample",
                    format!(
                        "{name}: axis {axis} has {ns} Slow and {nf} Fast channels, not a multiple \
                         of the head widths {dh_s} / {dh_f}"
                    ),
                ));
            }
            ns / dh_s
        };
        let m = matrix(nf, ns, segments)?;
        t = along(&t, axis, &m, nf)?;
    }
    Ok(t)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn matrix_keeps_end_points_and_linear_ramps() {
        let m = matrix(3, 5, 1).unwrap();
        // rows: x = 0, 2, 4
        assert_eq!(m, vec![1., 0., 0., 0., 0., 0., 0., 1., 0., 0., 0., 0., 0., 0., 1.]);
        let m = matrix(4, 8, 2).unwrap();
        // each segment maps 4 → 2: x = 0, 3
        let ramp: Vec<f32> = (0..8).map(|i| i as f32).collect();
        let t = Tensor::from_vec(ramp, &[8]).unwrap();
        let r = along(&t, 0, &m, 4).unwrap().to_vec();
        assert_eq!(r, vec![0.0, 3.0, 4.0, 7.0]);
        // a linear ramp is reproduced exactly by non-grid points too
        let m = matrix(3, 4, 1).unwrap();
        let t = Tensor::from_vec(vec![0.0, 1.0, 2.0, 3.0], &[4]).unwrap();
        let r = along(&t, 0, &m, 3).unwrap().to_vec();
        assert!((r[1] - 1.5).abs() < 1e-6);
    }

    #[test]
    fn resample_rejects_non_head_multiples() {
        let t = Tensor::zeros(&[6, 4]);
        assert!(resample(&t, &[3, 4], 4, 2, &[], "w").is_err());
        assert_eq!(resample(&t, &[3, 4], 2, 1, &[], "w").unwrap().shape(), &[3, 4]);
        assert_eq!(resample(&t, &[5, 4], 2, 1, &[0], "w").unwrap().shape(), &[5, 4]);
    }
}
