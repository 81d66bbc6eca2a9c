//! A dense dual active-set QP solver (Goldfarb–Idnani) for small, strictly convex problems with
//! a diagonal Hessian — the per-joint problems of the safety projection and its coupled problem
//! with the linearised workspace-box rows.
//!
//! Written by hand because the projection must finish well inside a control period: clarabel
//! (an interior-point method, the fallback of this one) spends most of a solve on setup and KKT
//! factorisations over every row, while this method starts from the unconstrained optimum (the
//! raw chunk) and adds only the few constraints that end up active — on a chunk that leaves the
//! box, the box rows of the steps outside it. Problem:
//!
//! ```text
//! minimise ½ Σ w_i (x_i − a_i)²   subject to   c_kᵀ x ≤ b_k   (k = 1..m),   w_i > 0
//! ```
//!
//! Method (Goldfarb & Idnani, 1983): keep `J = L⁻ᵀ Q` and the upper-triangular `R` of the
//! active constraints' factorisation; repeatedly take the most violated constraint, step in
//! primal and dual space, dropping constraints whose multiplier would turn negative, and update
//! `J`/`R` with Givens rotations. Every iterate is dual feasible and the objective never
//! decreases, so the method ends at the optimum or proves infeasibility. Tolerance: constraints
//! hold to `1e-9 · (1 + |b_k|)` on return.

/// Constraint rows `c_kᵀx ≤ b_k`, packed contiguously (compressed sparse rows): the solver scans
/// every row each iteration, and the projection builds thousands of rows per chunk.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Rows {
    start: Vec<usize>,
    col: Vec<usize>,
    val: Vec<f64>,
    b: Vec<f64>,
}

impl Rows {
    /// No rows, with room for `rows` rows of `nnz` non-zeros in all.
    pub fn with_capacity(rows: usize, nnz: usize) -> Rows {
        let mut start = Vec::with_capacity(rows + 1);
        start.push(0);
        Rows { start, col: Vec::with_capacity(nnz), val: Vec::with_capacity(nnz), b: Vec::with_capacity(rows) }
    }

    /// Appends the row `Σ coeffs · x ≤ b` (`(column, coefficient)` pairs).
    pub fn push(&mut self, coeffs: impl IntoIterator<Item = (usize, f64)>, b: f64) {
        if self.start.is_empty() {
            self.start.push(0);
        }
        for (j, v) in coeffs {
            self.col.push(j);
            self.val.push(v);
        }
        self.start.push(self.col.len());
        self.b.push(b);
    }

    /// Number of rows.
    pub fn len(&self) -> usize {
        self.b.len()
    }

    /// Whether there are no rows.
    pub fn is_empty(&self) -> bool {
        self.b.is_empty()
    }

    /// Row `k`'s `(column, coefficient)` pairs.
    pub fn row(&self, k: usize) -> impl Iterator<Item = (usize, f64)> + '_ {
        let (s, e) = (self.start[k], self.start[k + 1]);
        self.col[s..e].iter().copied().zip(self.val[s..e].iter().copied())
    }

    /// Row `k`'s right-hand side.
    pub fn rhs(&self, k: usize) -> f64 {
        self.b[k]
    }

    /// Whether row `k` is row `k − 1` negated (the same columns, every coefficient negated).
    fn negates_previous(&self, k: usize) -> bool {
        let (a, b, c) = (self.start[k - 1], self.start[k], self.start[k + 1]);
        b - a == c - b && (0..c - b).all(|i| self.col[a + i] == self.col[b + i] && self.val[a + i] == -self.val[b + i])
    }

    /// Whether `x` meets every row to the solver's tolerance (`1e-9 · (1 + |b_k|)`).
    pub fn satisfied_by(&self, x: &[f64]) -> bool {
        (0..self.len()).all(|k| self.dot(k, x) <= self.b[k] + 1e-9 * (1.0 + self.b[k].abs()))
    }

    #[inline]
    fn dot(&self, k: usize, x: &[f64]) -> f64 {
        let (s, e) = (self.start[k], self.start[k + 1]);
        let mut d = 0.0;
        for i in s..e {
            d += self.val[i] * x[self.col[i]];
        }
        d
    }
}

/// Why the solver stopped without a solution.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum QpError {
    /// No point satisfies the constraints.
    #[error("infeasible: no point satisfies the constraints")]
    Infeasible,
    /// The iteration limit was reached (degenerate problem).
    #[error("no convergence within {0} iterations")]
    MaxIterations(usize),
    /// The caller's iteration budget ([`solve_within`]) ran out first.
    #[error("stopped at its budget of {0} iterations")]
    Budget(usize),
    /// Bad input (non-positive weight, non-finite data, column out of range).
    #[error("invalid problem: {0}")]
    Invalid(String),
}

/// Applies a Givens rotation to columns `c` and `c + 1` of the column-major `n × n` matrix.
fn rotate_columns(m: &mut [f64], n: usize, c: usize, cs: f64, sn: f64) {
    let (left, right) = m.split_at_mut((c + 1) * n);
    let a = &mut left[c * n..];
    let b = &mut right[..n];
    for (x, y) in a.iter_mut().zip(b.iter_mut()) {
        let (p, q) = (*x, *y);
        *x = cs * p + sn * q;
        *y = -sn * p + cs * q;
    }
}

/// Solves the problem above; returns `x`.
pub fn solve(w: &[f64], a: &[f64], rows: &Rows) -> Result<Vec<f64>, QpError> {
    solve_within(w, a, rows, usize::MAX).0
}

/// [`solve`] stopping with [`QpError::Budget`] after `budget` iterations (an iteration adds or
/// drops one row and costs `O(n²)`); returns the result and the iterations it took.
pub fn solve_within(w: &[f64], a: &[f64], rows: &Rows, budget: usize) -> (Result<Vec<f64>, QpError>, usize) {
    let mut iters = 0;
    let r = solve_counted(w, a, rows, budget, &mut iters);
    (r, iters)
}

fn solve_counted(w: &[f64], a: &[f64], rows: &Rows, budget: usize, iter: &mut usize) -> Result<Vec<f64>, QpError> {
    let n = w.len();
    if a.len() != n {
        return Err(QpError::Invalid(format!("{} weights but {} targets", n, a.len())));
    }
    if w.iter().any(|v| !(v.is_finite() && *v > 0.0)) || a.iter().any(|v| !v.is_finite()) {
        return Err(QpError::Invalid("weights must be positive and targets finite".into()));
    }
    for k in 0..rows.len() {
        if !rows.b[k].is_finite() || rows.row(k).any(|(j, c)| j >= n || !c.is_finite()) {
            return Err(QpError::Invalid(format!("row {k} is not finite or indexes past {n} columns")));
        }
    }
    // each row's violation tolerance and inverse norm, for the scan of every iteration, and
    // whether it is the negation of the row before (the two sides of one bound: the scan
    // computes their product with x once)
    let tol: Vec<f64> = rows.b.iter().map(|b| 1e-10 * (1.0 + b.abs())).collect();
    let negates: Vec<bool> = (0..rows.len()).map(|k| k > 0 && rows.negates_previous(k)).collect();
    let inv_norm: Vec<f64> =
        (0..rows.len()).map(|k| 1.0 / rows.row(k).map(|(_, c)| c * c).sum::<f64>().sqrt().max(1e-300)).collect();
    // Constraints in GI form: nᵀx ≥ β with n = −c, β = −b.
    let mut x = a.to_vec();
    // J = L⁻ᵀ (G = diag(w) = L Lᵀ), dense column-major n×n.
    let mut jm = vec![0.0; n * n];
    for i in 0..n {
        jm[i * n + i] = 1.0 / w[i].sqrt();
    }
    // R: upper triangular q×q, stored column-major in an n×n buffer.
    let mut r = vec![0.0; n * n];
    let mut active: Vec<usize> = Vec::new();
    let mut in_active = vec![false; rows.len()];
    let mut u: Vec<f64> = Vec::new();
    let mut u_plus: Vec<f64> = Vec::with_capacity(n + 1);
    let (mut d, mut z, mut rv) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
    let max_iter = 20 * (rows.len() + n) + 100;
    loop {
        let Some(p) = most_violated(rows, &x, &in_active, &tol, &inv_norm, &negates) else { return Ok(x) };
        // the constraint's normal n⁺ = −c_p, sparse
        let nz: Vec<(usize, f64)> = rows.row(p).map(|(j, c)| (j, -c)).collect();
        let beta = -rows.b[p];
        u_plus.clear();
        u_plus.extend_from_slice(&u);
        u_plus.push(0.0);
        loop {
            if *iter >= budget && budget < max_iter {
                return Err(QpError::Budget(budget));
            }
            *iter += 1;
            if *iter > max_iter {
                return Err(QpError::MaxIterations(max_iter));
            }
            let q = active.len();
            directions(&nz, &jm, &r, n, q, &mut d, &mut z, &mut rv);
            // Partial step (dual feasibility): t1 = min u⁺_j / rv_j over rv_j > 0.
            let mut t1 = f64::INFINITY;
            let mut l = usize::MAX;
            for j in 0..q {
                if rv[j] > 1e-14 {
                    let t = u_plus[j] / rv[j];
                    if t < t1 {
                        t1 = t;
                        l = j;
                    }
                }
            }
            // Full step (primal feasibility of p).
            let zn: f64 = nz.iter().map(|&(i, v)| z[i] * v).sum();
            let slack: f64 = nz.iter().map(|&(i, v)| x[i] * v).sum::<f64>() - beta; // < 0
            let t2 = if zn.abs() > 1e-14 { -slack / zn } else { f64::INFINITY };
            let t = t1.min(t2);
            if !t.is_finite() {
                return Err(QpError::Infeasible);
            }
            if t2.is_finite() {
                for i in 0..n {
                    x[i] += t * z[i];
                }
            }
            for j in 0..q {
                u_plus[j] -= t * rv[j];
            }
            u_plus[q] += t;
            if t2.is_finite() && t2 <= t1 {
                add_column(&mut d, &mut jm, &mut r, n, q);
                active.push(p);
                in_active[p] = true;
                u.clear();
                u.extend_from_slice(&u_plus);
                break;
            }
            // Partial step: drop active constraint l, restore R's triangle with Givens
            // rotations (applied to J's columns too), and try p again.
            in_active[active.remove(l)] = false;
            u_plus.remove(l);
            drop_column(&mut jm, &mut r, n, q, l);
        }
    }
}

/// The most violated constraint not in the active set (violation scaled by the row norm), or
/// `None` when `x` satisfies every row to the tolerance. A row that `negates` the one before
/// reuses its product with `x`.
fn most_violated(
    rows: &Rows,
    x: &[f64],
    in_active: &[bool],
    tol: &[f64],
    inv_norm: &[f64],
    negates: &[bool],
) -> Option<usize> {
    let mut p = None;
    let mut worst = 0.0;
    let mut prev = 0.0;
    for k in 0..rows.len() {
        let cx = if negates[k] { -prev } else { rows.dot(k, x) };
        prev = cx;
        let viol = cx - rows.b[k];
        if viol > tol[k] && !in_active[k] {
            let s = viol * inv_norm[k];
            if s > worst {
                worst = s;
                p = Some(k);
            }
        }
    }
    p
}

/// The step directions of constraint normal `nz` (sparse) with `q` active constraints:
/// `d = Jᵀ n⁺`, the primal direction `z = Σ_{c ≥ q} d_c J_c` and the dual one `rv = R⁻¹ d[..q]`.
#[allow(clippy::too_many_arguments)]
fn directions(
    nz: &[(usize, f64)],
    jm: &[f64],
    r: &[f64],
    n: usize,
    q: usize,
    d: &mut [f64],
    z: &mut [f64],
    rv: &mut [f64],
) {
    for (dc, col) in d.iter_mut().zip(jm.chunks_exact(n)) {
        *dc = nz.iter().map(|&(i, v)| col[i] * v).sum();
    }
    z.iter_mut().for_each(|v| *v = 0.0);
    for (&dc, col) in d[q..].iter().zip(jm[q * n..].chunks_exact(n)) {
        if dc != 0.0 {
            for (zi, ji) in z.iter_mut().zip(col) {
                *zi += dc * ji;
            }
        }
    }
    for i in (0..q).rev() {
        let mut s = d[i];
        for k in i + 1..q {
            s -= r[k * n + i] * rv[k];
        }
        let diag = r[i * n + i];
        rv[i] = if diag.abs() > 1e-300 { s / diag } else { 0.0 };
    }
}

/// Full step: the constraint becomes active column `q`. Rotates `d[q..]` into `d[q]` (and J's
/// columns alike) and stores `d[..=q]` as R's new column.
fn add_column(d: &mut [f64], jm: &mut [f64], r: &mut [f64], n: usize, q: usize) {
    for c in (q + 1..n).rev() {
        let (a0, b0) = (d[c - 1], d[c]);
        if b0 == 0.0 {
            continue;
        }
        let h = (a0 * a0 + b0 * b0).sqrt();
        let (cs, sn) = (a0 / h, b0 / h);
        d[c - 1] = h;
        d[c] = 0.0;
        rotate_columns(jm, n, c - 1, cs, sn);
    }
    for i in 0..=q {
        r[q * n + i] = d[i];
    }
}

/// Partial step: active column `l` of `q` leaves. Shifts R's later columns left and restores
/// its triangle with Givens rotations, applied to J's columns too.
fn drop_column(jm: &mut [f64], r: &mut [f64], n: usize, q: usize, l: usize) {
    for c in l..q - 1 {
        for i in 0..n {
            r[c * n + i] = r[(c + 1) * n + i];
        }
    }
    for i in 0..n {
        r[(q - 1) * n + i] = 0.0;
    }
    for i in l..q - 1 {
        // Zero R[i+1, i] using R[i, i].
        let (a0, b0) = (r[i * n + i], r[i * n + i + 1]);
        if b0 == 0.0 {
            continue;
        }
        let h = (a0 * a0 + b0 * b0).sqrt();
        let (cs, sn) = (a0 / h, b0 / h);
        for c in i..q - 1 {
            let (ra, rb) = (r[c * n + i], r[c * n + i + 1]);
            r[c * n + i] = cs * ra + sn * rb;
            r[c * n + i + 1] = -sn * ra + cs * rb;
        }
        rotate_columns(jm, n, i, cs, sn);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(coeffs: &[(usize, f64)], b: f64) -> (Vec<(usize, f64)>, f64) {
        (coeffs.to_vec(), b)
    }

    fn rows(list: &[(Vec<(usize, f64)>, f64)]) -> Rows {
        let mut r = Rows::default();
        for (c, b) in list {
            r.push(c.iter().copied(), *b);
        }
        r
    }

    #[test]
    fn box_projection_is_clipping() {
        let list = vec![row(&[(0, 1.0)], 1.0), row(&[(0, -1.0)], 1.0), row(&[(1, 1.0)], 1.0), row(&[(1, -1.0)], 1.0)];
        let x = solve(&[1.0, 2.0], &[3.0, -0.5], &rows(&list)).expect("solve");
        assert!((x[0] - 1.0).abs() < 1e-12 && (x[1] + 0.5).abs() < 1e-12, "{x:?}");
    }

    #[test]
    fn coupled_constraint_matches_the_closed_form() {
        // min (x0−2)² + (x1−2)² s.t. x0 + x1 ≤ 1 → (0.5, 0.5)
        let x = solve(&[1.0, 1.0], &[2.0, 2.0], &rows(&[row(&[(0, 1.0), (1, 1.0)], 1.0)])).expect("solve");
        assert!((x[0] - 0.5).abs() < 1e-12 && (x[1] - 0.5).abs() < 1e-12, "{x:?}");
        // Weighted: min 1(x0−2)² + 3(x1−2)² s.t. x0 + x1 ≤ 1 → x0 = 2 − 3/4·3, x1 = 2 − 3/4
        let x = solve(&[1.0, 3.0], &[2.0, 2.0], &rows(&[row(&[(0, 1.0), (1, 1.0)], 1.0)])).expect("solve");
        assert!((x[0] + 0.25).abs() < 1e-12 && (x[1] - 1.25).abs() < 1e-12, "{x:?}");
    }

    #[test]
    fn dependent_and_redundant_constraints() {
        // x0 ≤ 1 twice, 2x0 ≤ 2, and x0 ≥ 0.5.
        let list = vec![row(&[(0, 1.0)], 1.0), row(&[(0, 1.0)], 1.0), row(&[(0, 2.0)], 2.0), row(&[(0, -1.0)], -0.5)];
        let x = solve(&[1.0], &[5.0], &rows(&list)).expect("solve");
        assert!((x[0] - 1.0).abs() < 1e-12, "{x:?}");
        // Infeasible: x0 ≤ 0 and x0 ≥ 1.
        let list = vec![row(&[(0, 1.0)], 0.0), row(&[(0, -1.0)], -1.0)];
        assert_eq!(solve(&[1.0], &[0.0], &rows(&list)), Err(QpError::Infeasible));
        assert!(matches!(solve(&[0.0], &[0.0], &Rows::default()), Err(QpError::Invalid(_))));
        assert!(matches!(solve(&[1.0], &[0.0], &rows(&[row(&[(3, 1.0)], 0.0)])), Err(QpError::Invalid(_))));
    }
}
