//! Small dense linear algebra for the solvers (ICP steps, Gauss–Newton / Levenberg–Marquardt):
//! symmetric positive (semi-)definite systems of a few dozen unknowns.

/// Solves `A x = b` for symmetric positive definite `A` (`n × n`, row-major) by Cholesky
/// factorisation, adding `damping · max(diag)` to the diagonal first (Levenberg-style
/// regularisation that keeps near-singular systems solvable). `None` if `A` is not positive
/// definite even so, or a value is not finite.
pub fn solve_spd(a: &[f64], b: &[f64], damping: f64) -> Option<Vec<f64>> {
    let (mut factor, mut x) = (a.to_vec(), b.to_vec());
    solve_spd_in_place(&mut factor, &mut x, damping).then_some(x)
}

/// [`solve_spd`] without allocating, for solves in inner loops: `a` (`n × n`, row-major, `n` the
/// length of `b`) is overwritten by its factor (lower triangle), `b` by the solution. `false`
/// (the contents then unspecified) where [`solve_spd`] gives `None`. Reads only the lower
/// triangle of `a`.
pub fn solve_spd_in_place(a: &mut [f64], b: &mut [f64], damping: f64) -> bool {
    let n = b.len();
    assert_eq!(a.len(), n * n, "solve_spd: the matrix is not n × n for n = {n}");
    // (No damping adds exact zeros: skipped.)
    if damping != 0.0 {
        let max_diag = (0..n).map(|i| a[i * n + i]).fold(0.0f64, f64::max);
        for i in 0..n {
            a[i * n + i] += damping * max_diag.max(1e-300);
        }
    }
    // In-place Cholesky, row by row: the lower triangle becomes L. The sums run over row slices
    // (no bounds checks in the inner loops), in index order.
    for j in 0..n {
        let (row_j, below) = a[j * n..].split_at_mut(n);
        let mut d = row_j[j];
        for &v in &row_j[..j] {
            d -= v * v;
        }
        if !(d > 0.0) || !d.is_finite() {
            return false;
        }
        let d = d.sqrt();
        row_j[j] = d;
        let l_j = &row_j[..j];
        // Two rows at a time: their sums are independent chains, so they overlap in the pipeline
        // and share the loads of row j (each sum still runs in index order).
        let mut pairs = below.chunks_exact_mut(2 * n);
        for pair in &mut pairs {
            let (row_a, row_b) = pair.split_at_mut(n);
            let (mut s_a, mut s_b) = (row_a[j], row_b[j]);
            for ((&l_ak, &l_bk), &l_jk) in row_a[..j].iter().zip(&row_b[..j]).zip(l_j) {
                s_a -= l_ak * l_jk;
                s_b -= l_bk * l_jk;
            }
            row_a[j] = s_a / d;
            row_b[j] = s_b / d;
        }
        for row_i in pairs.into_remainder().chunks_exact_mut(n) {
            let mut s = row_i[j];
            for (&l_ik, &l_jk) in row_i[..j].iter().zip(l_j) {
                s -= l_ik * l_jk;
            }
            row_i[j] = s / d;
        }
    }
    // L y = b, then Lᵀ x = y.
    for i in 0..n {
        let row_i = &a[i * n..i * n + i + 1];
        let mut y = b[i];
        for (&l_ik, &y_k) in row_i[..i].iter().zip(&b[..i]) {
            y -= l_ik * y_k;
        }
        b[i] = y / row_i[i];
    }
    for i in (0..n).rev() {
        let mut x = b[i];
        // Down column i of L (a plain index step: `step_by` costs twice the products).
        let mut l_ki = (i + 1) * n + i;
        for &x_k in &b[i + 1..] {
            x -= a[l_ki] * x_k;
            l_ki += n;
        }
        b[i] = x / a[i * n + i];
    }
    b.iter().all(|v| v.is_finite())
}

/// Minimises `½ xᵀ H x + gᵀ x` subject to `lo ≤ x ≤ hi` (elementwise; `lo ≤ 0 ≤ hi`, so `x = 0`
/// is feasible), for symmetric positive semi-definite `H` (`n × n`, row-major) with `damping` as
/// in [`solve_spd`]: the box-limited step of a linearised least-squares solver.
///
/// Projected Newton with an active set: variables at a bound whose gradient pushes outward are
/// held there, Newton's step is taken on the others and projected into the box, halved until the
/// objective decreases. A convex problem of a few dozen unknowns settles in a few rounds; at most
/// `4n + 8` are run. Returns `x` (zeros where no step decreased the objective).
pub fn box_qp(h: &[f64], g: &[f64], lo: &[f64], hi: &[f64], damping: f64) -> Vec<f64> {
    let n = g.len();
    assert!(h.len() == n * n && lo.len() == n && hi.len() == n, "box_qp: shapes do not agree for n = {n}");
    let objective = |x: &[f64]| -> f64 {
        (0..n).map(|i| x[i] * (g[i] + 0.5 * (0..n).map(|j| h[i * n + j] * x[j]).sum::<f64>())).sum()
    };
    let mut x: Vec<f64> = (0..n).map(|i| 0.0f64.clamp(lo[i], hi[i])).collect();
    let mut value = objective(&x);
    for _round in 0..4 * n + 8 {
        let gradient: Vec<f64> = (0..n).map(|i| g[i] + (0..n).map(|j| h[i * n + j] * x[j]).sum::<f64>()).collect();
        let free: Vec<usize> = (0..n)
            .filter(|&i| !((x[i] <= lo[i] && gradient[i] > 0.0) || (x[i] >= hi[i] && gradient[i] < 0.0)))
            .collect();
        if free.is_empty() {
            break;
        }
        let m = free.len();
        let mut reduced = vec![0.0; m * m];
        for (a, &i) in free.iter().enumerate() {
            for (b, &j) in free.iter().enumerate() {
                reduced[a * m + b] = h[i * n + j];
            }
        }
        let rhs: Vec<f64> = free.iter().map(|&i| -gradient[i]).collect();
        let Some(step) = solve_spd(&reduced, &rhs, damping.max(1e-12)) else { break };
        let mut alpha = 1.0;
        let mut improved = false;
        for _halving in 0..30 {
            let mut trial = x.clone();
            for (a, &i) in free.iter().enumerate() {
                trial[i] = (x[i] + alpha * step[a]).clamp(lo[i], hi[i]);
            }
            let trial_value = objective(&trial);
            if trial_value < value {
                let moved = trial.iter().zip(&x).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
                x = trial;
                value = trial_value;
                improved = moved > 1e-15;
                break;
            }
            alpha *= 0.5;
        }
        if !improved {
            break;
        }
    }
    x
}

/// Eigen-decomposition of a symmetric `n × n` matrix (row-major) by cyclic Jacobi rotations:
/// `(eigenvalues, eigenvectors)` with eigenvector `k` in column `k` of the row-major result,
/// sorted by decreasing eigenvalue. Accurate to rounding for the small matrices used here.
pub fn symmetric_eigen(a: &[f64], n: usize) -> (Vec<f64>, Vec<f64>) {
    let mut a = a.to_vec();
    let mut v = vec![0.0; n * n];
    for i in 0..n {
        v[i * n + i] = 1.0;
    }
    for _sweep in 0..100 {
        let off: f64 = (0..n)
            .flat_map(|i| (0..n).filter(move |&j| j != i).map(move |j| (i, j)))
            .map(|(i, j)| a[i * n + j].powi(2))
            .sum();
        let scale: f64 = a.iter().map(|x| x * x).sum::<f64>().max(1e-300);
        if off <= 1e-30 * scale {
            break;
        }
        for p in 0..n {
            for q in p + 1..n {
                let apq = a[p * n + q];
                if apq.abs() < 1e-300 {
                    continue;
                }
                let theta = 0.5 * (a[q * n + q] - a[p * n + p]) / apq;
                let t = if theta == 0.0 { 1.0 } else { theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt()) };
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for k in 0..n {
                    let (akp, akq) = (a[k * n + p], a[k * n + q]);
                    a[k * n + p] = c * akp - s * akq;
                    a[k * n + q] = s * akp + c * akq;
                }
                for k in 0..n {
                    let (apk, aqk) = (a[p * n + k], a[q * n + k]);
                    a[p * n + k] = c * apk - s * aqk;
                    a[q * n + k] = s * apk + c * aqk;
                }
                for k in 0..n {
                    let (vkp, vkq) = (v[k * n + p], v[k * n + q]);
                    v[k * n + p] = c * vkp - s * vkq;
                    v[k * n + q] = s * vkp + c * vkq;
                }
            }
        }
    }
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&x, &y| a[y * n + y].total_cmp(&a[x * n + x]));
    let values = order.iter().map(|&k| a[k * n + k]).collect();
    let mut vectors = vec![0.0; n * n];
    for (column, &k) in order.iter().enumerate() {
        for row in 0..n {
            vectors[row * n + column] = v[row * n + k];
        }
    }
    (values, vectors)
}

/// The median of the finite entries of `values` (the mean of the middle two for an even count);
/// NaN if none is finite.
pub fn median(mut values: Vec<f64>) -> f64 {
    values.retain(|v| v.is_finite());
    if values.is_empty() {
        return f64::NAN;
    }
    values.sort_by(f64::total_cmp);
    let n = values.len();
    if n % 2 == 1 { values[n / 2] } else { 0.5 * (values[n / 2 - 1] + values[n / 2]) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_qp_meets_the_optimality_conditions() {
        // Separable: the unconstrained optimum (2, -0.5) clipped into [-1, 1]².
        let x = box_qp(&[1.0, 0.0, 0.0, 1.0], &[-2.0, 0.5], &[-1.0, -1.0], &[1.0, 1.0], 0.0);
        assert!((x[0] - 1.0).abs() < 1e-12 && (x[1] + 0.5).abs() < 1e-9, "{x:?}");
        // Coupled random problems (JᵀJ of a tall J): at the result, a variable strictly inside its
        // bounds has zero gradient, one at a bound a gradient pointing outward (KKT).
        let mut rng = crate::rng::Rng::new(9);
        for n in [3usize, 8, 22] {
            for _ in 0..20 {
                let rows = 2 * n;
                let j: Vec<f64> = (0..rows * n).map(|_| rng.normal()).collect();
                let h: Vec<f64> =
                    (0..n * n).map(|e| (0..rows).map(|r| j[r * n + e / n] * j[r * n + e % n]).sum()).collect();
                let g: Vec<f64> = (0..n).map(|_| 3.0 * rng.normal()).collect();
                let lo: Vec<f64> = (0..n).map(|_| -0.5 * rng.next_f64()).collect();
                let hi: Vec<f64> = (0..n).map(|_| 0.5 * rng.next_f64()).collect();
                let x = box_qp(&h, &g, &lo, &hi, 0.0);
                for i in 0..n {
                    let gradient = g[i] + (0..n).map(|k| h[i * n + k] * x[k]).sum::<f64>();
                    assert!(x[i] >= lo[i] && x[i] <= hi[i]);
                    let scale = 1e-6 * (1.0 + g.iter().map(|v| v.abs()).fold(0.0, f64::max));
                    if x[i] > lo[i] + 1e-12 && x[i] < hi[i] - 1e-12 {
                        assert!(gradient.abs() < scale, "n {n}, free {i}: gradient {gradient}");
                    } else if x[i] <= lo[i] + 1e-12 {
                        assert!(gradient > -scale, "n {n}, at lower {i}: gradient {gradient}");
                    } else {
                        assert!(gradient < scale, "n {n}, at upper {i}: gradient {gradient}");
                    }
                }
            }
        }
    }

    #[test]
    fn cholesky_solves_and_refuses_indefinite() {
        let a = [4.0, 1.0, 0.5, 1.0, 3.0, 0.2, 0.5, 0.2, 2.0];
        let x = [1.0, -2.0, 0.5];
        let b: Vec<f64> = (0..3).map(|i| (0..3).map(|j| a[i * 3 + j] * x[j]).sum()).collect();
        let solved = solve_spd(&a, &b, 0.0).unwrap();
        for (s, e) in solved.iter().zip(x) {
            assert!((s - e).abs() < 1e-12);
        }
        assert!(solve_spd(&[1.0, 2.0, 2.0, 1.0], &[1.0, 1.0], 0.0).is_none());
        assert_eq!(solve_spd(&[4.0], &[2.0], 0.0), Some(vec![0.5]));
        // A random SPD system of the simulator's size (M Mᵀ + I), solved in place.
        let n = 22;
        let mut rng = crate::rng::Rng::new(4);
        let m: Vec<f64> = (0..n * n).map(|_| rng.normal()).collect();
        let mut big: Vec<f64> = (0..n * n)
            .map(|e| (0..n).map(|k| m[(e / n) * n + k] * m[(e % n) * n + k]).sum::<f64>() + f64::from(e / n == e % n))
            .collect();
        let x: Vec<f64> = (0..n).map(|_| rng.normal()).collect();
        let mut b: Vec<f64> = (0..n).map(|i| (0..n).map(|j| big[i * n + j] * x[j]).sum()).collect();
        // Only the lower triangle is read (the simulator assembles no more): NaN above it.
        let mut lower = big.clone();
        for r in 0..n {
            for c in r + 1..n {
                lower[r * n + c] = f64::NAN;
            }
        }
        let mut b_lower = b.clone();
        assert!(solve_spd_in_place(&mut big, &mut b, 0.0));
        assert!(b.iter().zip(&x).all(|(s, e)| (s - e).abs() < 1e-9), "{b:?} vs {x:?}");
        assert!(solve_spd_in_place(&mut lower, &mut b_lower, 0.0));
        assert_eq!(b_lower, b);
        let (values, vectors) = symmetric_eigen(&a, 3);
        for k in 0..3 {
            let v: Vec<f64> = (0..3).map(|r| vectors[r * 3 + k]).collect();
            for i in 0..3 {
                let av: f64 = (0..3).map(|j| a[i * 3 + j] * v[j]).sum();
                assert!((av - values[k] * v[i]).abs() < 1e-12);
            }
        }
        assert!(values[0] >= values[1] && values[1] >= values[2]);
    }

    /// Random symmetric matrices of every size the engine uses (3 for covariances, 4 for Horn's
    /// rotation fit) and larger, with repeated eigenvalues among them: `A v = λ v` for every
    /// pair, the vectors orthonormal, the values sorted and summing to the trace.
    #[test]
    fn symmetric_eigen_residuals_vanish_on_random_matrices() {
        let mut rng = crate::rng::Rng::new(17);
        for n in 1..=8usize {
            for trial in 0..40 {
                // Q diag(λ) Qᵀ with a random orthonormal Q (Gram–Schmidt) and, every other trial,
                // a repeated eigenvalue.
                let mut q: Vec<Vec<f64>> = Vec::new();
                while q.len() < n {
                    let mut v: Vec<f64> = (0..n).map(|_| rng.normal()).collect();
                    for u in &q {
                        let d: f64 = v.iter().zip(u).map(|(a, b)| a * b).sum();
                        v.iter_mut().zip(u).for_each(|(a, b)| *a -= d * b);
                    }
                    let norm = v.iter().map(|a| a * a).sum::<f64>().sqrt();
                    if norm > 1e-6 {
                        q.push(v.into_iter().map(|a| a / norm).collect());
                    }
                }
                let mut lambda: Vec<f64> = (0..n).map(|_| 5.0 * rng.normal()).collect();
                if trial % 2 == 1 && n > 1 {
                    lambda[1] = lambda[0];
                }
                let a: Vec<f64> =
                    (0..n * n).map(|e| (0..n).map(|k| lambda[k] * q[k][e / n] * q[k][e % n]).sum()).collect();
                let (values, vectors) = symmetric_eigen(&a, n);
                let scale = 1e-10 * (1.0 + lambda.iter().map(|l| l.abs()).fold(0.0, f64::max));
                for k in 0..n {
                    for i in 0..n {
                        let av: f64 = (0..n).map(|j| a[i * n + j] * vectors[j * n + k]).sum();
                        assert!((av - values[k] * vectors[i * n + k]).abs() < scale, "n {n} trial {trial}: residual");
                    }
                    for l in 0..n {
                        let dot: f64 = (0..n).map(|r| vectors[r * n + k] * vectors[r * n + l]).sum();
                        assert!((dot - f64::from(k == l)).abs() < 1e-9, "n {n} trial {trial}: not orthonormal");
                    }
                }
                assert!(values.windows(2).all(|w| w[0] >= w[1]), "sorted: {values:?}");
                let trace: f64 = (0..n).map(|i| a[i * n + i]).sum();
                assert!((values.iter().sum::<f64>() - trace).abs() < scale * n as f64);
            }
        }
    }
}
