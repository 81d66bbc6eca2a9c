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

/// One joint's trajectory `x_0 … x_{H−1}` under its position, velocity and acceleration
/// bounds — the per-joint problem of the safety projection — as rows the solver never stores:
/// per step `s`, in this order,
///
/// ```text
/// x_s ≤ upper,  −x_s ≤ −lower,
/// ±(x_s − x_{s−1}) ≤ velocity,  ±(x_s − 2x_{s−1} + x_{s−2}) ≤ acceleration
/// ```
///
/// with the fixed `x_{−1}, x_{−2}` of [`Trajectory::before`] moved to the right-hand side
/// ([`Trajectory::push_step`] writes the same rows into [`Rows`]). Its scan computes the three
/// differences of a step once for its six rows, where the packed rows read each row's columns.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Trajectory {
    /// Position bounds.
    pub lower: f64,
    /// Position bounds.
    pub upper: f64,
    /// Bound on `|x_s − x_{s−1}|`.
    pub velocity: f64,
    /// Bound on `|x_s − 2x_{s−1} + x_{s−2}|`.
    pub acceleration: f64,
    /// `[x_{−1}, x_{−2}]`: the fixed positions before the first step.
    pub before: [f64; 2],
}

impl Trajectory {
    /// Row `m` (0..6) of step `s`: its `(step, coefficient)` terms (steps ≥ 0 only, at most 3)
    /// and its right-hand side.
    fn step_row(&self, s: usize, m: usize) -> ([(usize, f64); 3], usize, f64) {
        let sign = if m.is_multiple_of(2) { 1.0 } else { -1.0 };
        // the difference's coefficients on x_s, x_{s−1}, x_{s−2}
        let coef: &[f64] = match m / 2 {
            0 => &[1.0],
            1 => &[1.0, -1.0],
            _ => &[1.0, -2.0, 1.0],
        };
        let bound = match m {
            0 => self.upper,
            1 => -self.lower,
            2 | 3 => self.velocity,
            _ => self.acceleration,
        };
        let mut terms = [(0, 0.0); 3];
        let mut len = 0;
        let mut rhs = bound;
        for (back, &c) in coef.iter().enumerate() {
            if back <= s {
                terms[len] = (s - back, sign * c);
                len += 1;
            } else {
                // x_{s−back} with s − back < 0: a fixed position, moved to the right
                rhs -= sign * c * self.before[back - s - 1];
            }
        }
        (terms, len, rhs)
    }

    /// Appends step `s`'s six rows to `rows`, step `t`'s variable at column `col(t)`.
    pub fn push_step(&self, rows: &mut Rows, s: usize, col: impl Fn(usize) -> usize) {
        for m in 0..6 {
            let (terms, len, rhs) = self.step_row(s, m);
            rows.push(terms[..len].iter().map(|&(t, c)| (col(t), c)), rhs);
        }
    }

    fn check(&self) -> Result<(), QpError> {
        let all = [self.lower, self.upper, self.velocity, self.acceleration, self.before[0], self.before[1]];
        if all.iter().all(|v| v.is_finite()) {
            Ok(())
        } else {
            Err(QpError::Invalid("trajectory bounds and start must be finite".into()))
        }
    }
}

/// The rows as the solver reads them: their count, one row's normal and right-hand side, and
/// the scan for the most violated row not yet active.
trait RowSet {
    fn count(&self) -> usize;
    /// Row `k`'s `(column, coefficient)` pairs, written into `out`.
    fn normal(&self, k: usize, out: &mut Vec<(usize, f64)>);
    fn rhs(&self, k: usize) -> f64;
    /// The most violated row not in the active set (violation scaled by the row norm, beyond
    /// the tolerance `1e-10 · (1 + |b_k|)`), or `None` when `x` satisfies every row.
    fn most_violated(&self, x: &[f64], in_active: &[bool]) -> Option<usize>;
}

/// [`Rows`] with what the scan needs per row: tolerance, inverse norm, and whether the row
/// negates the one before (the two sides of one bound: the scan computes their product once).
struct Packed<'a> {
    rows: &'a Rows,
    tol: Vec<f64>,
    inv_norm: Vec<f64>,
    negates: Vec<bool>,
}

impl<'a> Packed<'a> {
    fn new(rows: &'a Rows, n: usize) -> Result<Packed<'a>, QpError> {
        for k in 0..rows.len() {
            if !rows.b[k].is_finite() || rows.row(k).any(|(j, c)| j >= n || !c.is_finite()) {
                return Err(QpError::Invalid(format!("row {k} is not finite or indexes past {n} columns")));
            }
        }
        Ok(Packed {
            rows,
            tol: rows.b.iter().map(|b| 1e-10 * (1.0 + b.abs())).collect(),
            inv_norm: (0..rows.len())
                .map(|k| 1.0 / rows.row(k).map(|(_, c)| c * c).sum::<f64>().sqrt().max(1e-300))
                .collect(),
            negates: (0..rows.len()).map(|k| k > 0 && rows.negates_previous(k)).collect(),
        })
    }
}

impl RowSet for Packed<'_> {
    fn count(&self) -> usize {
        self.rows.len()
    }

    fn normal(&self, k: usize, out: &mut Vec<(usize, f64)>) {
        out.clear();
        out.extend(self.rows.row(k));
    }

    fn rhs(&self, k: usize) -> f64 {
        self.rows.b[k]
    }

    fn most_violated(&self, x: &[f64], in_active: &[bool]) -> Option<usize> {
        let mut p = None;
        let mut worst = 0.0;
        let mut prev = 0.0;
        for (k, &active) in in_active.iter().enumerate() {
            let cx = if self.negates[k] { -prev } else { self.rows.dot(k, x) };
            prev = cx;
            let viol = cx - self.rows.b[k];
            if viol > self.tol[k] && !active {
                let s = viol * self.inv_norm[k];
                if s > worst {
                    worst = s;
                    p = Some(k);
                }
            }
        }
        p
    }
}

/// A [`Trajectory`] as the solver's rows (`6·h` of them, step by step), with the tolerances
/// of the first two steps' rows (whose right-hand sides carry the fixed positions).
struct Banded {
    t: Trajectory,
    h: usize,
    tol_start: [f64; 12],
}

impl Banded {
    fn new(t: Trajectory, h: usize) -> Banded {
        let tol_start = std::array::from_fn(|k| 1e-10 * (1.0 + t.step_row(k / 6, k % 6).2.abs()));
        Banded { t, h, tol_start }
    }
}

impl RowSet for Banded {
    fn count(&self) -> usize {
        6 * self.h
    }

    fn normal(&self, k: usize, out: &mut Vec<(usize, f64)>) {
        let (terms, len, _) = self.t.step_row(k / 6, k % 6);
        out.clear();
        out.extend_from_slice(&terms[..len]);
    }

    fn rhs(&self, k: usize) -> f64 {
        self.t.step_row(k / 6, k % 6).2
    }

    fn most_violated(&self, x: &[f64], in_active: &[bool]) -> Option<usize> {
        let t = &self.t;
        let (mut p, mut worst) = (usize::MAX, 0.0);
        let (mut x1, mut x2) = (t.before[0], t.before[1]);
        // the rows' inverse norms: a difference over fewer free steps has fewer terms
        const INV: [[f64; 3]; 3] = [
            [1.0, 1.0, 1.0],
            [1.0, std::f64::consts::FRAC_1_SQRT_2, std::f64::consts::FRAC_1_SQRT_2],
            [1.0, 0.447_213_595_499_958, 0.408_248_290_463_863],
        ];
        let mid = 0.5 * (t.upper + t.lower);
        let bound = [0.5 * (t.upper - t.lower), t.velocity, t.acceleration];
        // the tolerance 1e-10 · (1 + |b_k|) of each row from step 2 on (no fixed positions in
        // its right-hand side), by kind and side
        let tol = [
            [1e-10 * (1.0 + t.upper.abs()), 1e-10 * (1.0 + t.lower.abs())],
            [1e-10 * (1.0 + t.velocity.abs()); 2],
            [1e-10 * (1.0 + t.acceleration.abs()); 2],
        ];
        for (s, &xs) in x.iter().enumerate() {
            // the position, velocity and acceleration at step s about their bounds' centres
            // (the fixed positions included: the rows' right-hand sides carry their share, so
            // a row's violation is ±e − bound either way); of a bound's two rows only the one
            // on e's side can be violated
            let e = [xs - mid, xs - x1, xs - 2.0 * x1 + x2];
            for kind in 0..3 {
                let viol = e[kind].abs() - bound[kind];
                let side = usize::from(e[kind] < 0.0);
                let k = 6 * s + 2 * kind + side;
                let tol = if s < 2 { self.tol_start[k] } else { tol[kind][side] };
                let v = if viol > tol && !in_active[k] { viol * INV[kind][s.min(2)] } else { 0.0 };
                if v > worst {
                    worst = v;
                    p = k;
                }
            }
            (x2, x1) = (x1, xs);
        }
        (p != usize::MAX).then_some(p)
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
    let r = Packed::new(rows, w.len()).and_then(|p| solve_counted(w, a, &p, budget, &mut iters));
    (r, iters)
}

/// [`solve`] over the rows of one joint's trajectory (`w.len()` steps): the same method and
/// optimum as [`solve`] on the rows [`Trajectory::push_step`] writes.
pub fn solve_trajectory(w: &[f64], a: &[f64], t: &Trajectory) -> Result<Vec<f64>, QpError> {
    t.check()?;
    solve_counted(w, a, &Banded::new(*t, w.len()), usize::MAX, &mut 0)
}

fn solve_counted(
    w: &[f64],
    a: &[f64],
    rows: &impl RowSet,
    budget: usize,
    iter: &mut usize,
) -> Result<Vec<f64>, QpError> {
    let n = w.len();
    if a.len() != n {
        return Err(QpError::Invalid(format!("{} weights but {} targets", n, a.len())));
    }
    if w.iter().any(|v| !(v.is_finite() && *v > 0.0)) || a.iter().any(|v| !v.is_finite()) {
        return Err(QpError::Invalid("weights must be positive and targets finite".into()));
    }
    let m = rows.count();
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
    let mut in_active = vec![false; m];
    let mut u: Vec<f64> = Vec::new();
    let mut u_plus: Vec<f64> = Vec::with_capacity(n + 1);
    let (mut d, mut z, mut rv) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
    let mut nz: Vec<(usize, f64)> = Vec::new();
    let max_iter = 20 * (m + n) + 100;
    loop {
        let Some(p) = rows.most_violated(&x, &in_active) else { return Ok(x) };
        // the constraint's normal n⁺ = −c_p, sparse
        rows.normal(p, &mut nz);
        nz.iter_mut().for_each(|t| t.1 = -t.1);
        let beta = -rows.rhs(p);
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
    // back substitution by columns: each solved entry updates the ones above it at once (R's
    // column i is contiguous), not a dot product along a row of R per entry
    rv[..q].copy_from_slice(&d[..q]);
    for i in (0..q).rev() {
        let diag = r[i * n + i];
        let v = if diag.abs() > 1e-300 { rv[i] / diag } else { 0.0 };
        rv[i] = v;
        if v != 0.0 {
            for (x, c) in rv[..i].iter_mut().zip(&r[i * n..i * n + i]) {
                *x -= c * v;
            }
        }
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
    r.copy_within((l + 1) * n..q * n, l * n);
    r[(q - 1) * n..q * n].iter_mut().for_each(|v| *v = 0.0);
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
    fn a_trajectory_solves_as_its_packed_rows_do() {
        // random joints (bounds, start, targets past every limit) against the same rows packed
        let mut seed = 0x9e37_79b9_7f4a_7c15_u64;
        let mut u = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut infeasible = 0;
        for case in 0..400 {
            let h = 1 + case % 20;
            let (lower, upper) = (-1.0 - u(), 1.0 + u());
            let (velocity, acceleration) = (0.01 + 0.3 * u(), 0.002 + 0.1 * u());
            // a start inside the box, moving at up to 1.3 times the velocity bound
            let x1 = u() * 2.0 - 1.0;
            let t = Trajectory {
                lower,
                upper,
                velocity,
                acceleration,
                before: [x1, x1 - (u() * 2.0 - 1.0) * 1.3 * velocity],
            };
            let a: Vec<f64> = (0..h).map(|_| (u() * 2.0 - 1.0) * 3.0).collect();
            let w: Vec<f64> = (0..h).map(|_| if u() < 0.1 { 1e-3 } else { 1.0 }).collect();
            let mut rows = Rows::default();
            for s in 0..h {
                t.push_step(&mut rows, s, |t| t);
            }
            assert_eq!(rows.len(), 6 * h);
            match (solve(&w, &a, &rows), solve_trajectory(&w, &a, &t)) {
                (Ok(x), Ok(y)) => {
                    assert!(rows.satisfied_by(&y), "case {case}: {y:?}");
                    let gap = x.iter().zip(&y).map(|(p, q)| (p - q).abs()).fold(0.0, f64::max);
                    assert!(gap < 1e-8, "case {case}: {gap:e}");
                }
                (Err(QpError::Infeasible), Err(QpError::Infeasible)) => infeasible += 1,
                (x, y) => panic!("case {case}: packed {x:?}, trajectory {y:?}"),
            }
        }
        // a start moving faster than its bound allows is among the cases, most are feasible
        assert!(infeasible > 0 && infeasible < 200, "{infeasible} of 400 infeasible");
        let bad = Trajectory { lower: -1.0, upper: 1.0, velocity: f64::NAN, acceleration: 1.0, before: [0.0, 0.0] };
        assert!(matches!(solve_trajectory(&[1.0], &[0.0], &bad), Err(QpError::Invalid(_))));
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
