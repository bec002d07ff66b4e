//! OSPA distance (Schuhmacher, Vo & Vo 2008) and the optimal assignment under it.
//!
//! For point sets X (m points) and Y (n points), m ≤ n, order p ≥ 1 and cutoff c > 0:
//! `OSPA = ( (min_π Σ_i d_c(x_i, y_π(i))^p + c^p (n − m)) / n )^(1/p)`, `d_c = min(d, c)`.
//! The assignment is optimal for the cost `min(d, c)^p` — the quantity OSPA sums — not for `d`
//! (assigning on `d` and then cutting is wrong for p ≠ 1). Localization and cardinality parts
//! satisfy `ospa^p = loc^p + card^p`.

use alloc::vec;
use alloc::vec::Vec;

use crate::error::{Result, check_finite, invalid, shape_err};
use crate::math::{powf, sqrt};

/// OSPA and its parts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ospa {
    /// the OSPA distance
    pub ospa: f64,
    /// localization part `(Σ d_c^p / n)^(1/p)`
    pub localization: f64,
    /// cardinality part `(c^p (n − m) / n)^(1/p)`
    pub cardinality: f64,
}

/// Minimum-cost assignment of the rows of a `rows × cols` cost matrix (row-major, rows ≤ cols)
/// to distinct columns: shortest augmenting paths with potentials (Jonker–Volgenant / Kuhn–Munkres),
/// O(rows² · cols). Returns `col[r]` for each row. Costs must be finite.
pub fn linear_sum_assignment(cost: &[f64], rows: usize, cols: usize) -> Result<Vec<usize>> {
    if rows > cols {
        return Err(invalid(
            "cost",
            alloc::format!("needs rows <= cols, got {rows} x {cols} (transpose it)"),
        ));
    }
    if cost.len() != rows * cols {
        return Err(shape_err(
            "cost",
            alloc::format!("({rows}, {cols})"),
            alloc::format!("{} values", cost.len()),
        ));
    }
    check_finite("cost", cost)?;
    // 1-based arrays as in the classic formulation; column 0 is the virtual start
    let inf = f64::INFINITY;
    let mut u = vec![0.0; rows + 1];
    let mut v = vec![0.0; cols + 1];
    let mut p = vec![0usize; cols + 1]; // p[j] = row assigned to column j (0 = none)
    let mut way = vec![0usize; cols + 1];
    let mut minv = vec![0.0; cols + 1];
    let mut used = vec![false; cols + 1];
    for i in 1..=rows {
        // one augmenting path per row, O(rows·cols) each: a stop request is seen between them
        crate::budget::checkpoint()?;
        p[0] = i;
        let mut j0 = 0usize;
        minv.fill(inf);
        used.fill(false);
        loop {
            used[j0] = true;
            let i0 = p[j0];
            let mut delta = inf;
            let mut j1 = 0usize;
            let row = &cost[(i0 - 1) * cols..i0 * cols];
            for j in 1..=cols {
                if !used[j] {
                    let cur = row[j - 1] - u[i0] - v[j];
                    if cur < minv[j] {
                        minv[j] = cur;
                        way[j] = j0;
                    }
                    if minv[j] < delta {
                        delta = minv[j];
                        j1 = j;
                    }
                }
            }
            if j1 == 0 {
                // cannot happen with finite costs and rows <= cols; refuse rather than loop
                return Err(invalid(
                    "cost",
                    "assignment failed (non-finite reduced costs)",
                ));
            }
            for j in 0..=cols {
                if used[j] {
                    u[p[j]] += delta;
                    v[j] -= delta;
                } else {
                    minv[j] -= delta;
                }
            }
            j0 = j1;
            if p[j0] == 0 {
                break;
            }
        }
        loop {
            let j1 = way[j0];
            p[j0] = p[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    let mut col = vec![0usize; rows];
    for j in 1..=cols {
        if p[j] != 0 {
            col[p[j] - 1] = j - 1;
        }
    }
    Ok(col)
}

/// OSPA between `x` (m·d, row-major) and `y` (n·d), cutoff `c > 0`, order `p ≥ 1`.
pub fn ospa(x: &[f64], y: &[f64], d: usize, c: f64, p: f64) -> Result<Ospa> {
    if !(c.is_finite() && c > 0.0) {
        return Err(invalid(
            "c",
            alloc::format!("must be finite and > 0, got {c}"),
        ));
    }
    if !(p.is_finite() && p >= 1.0) {
        return Err(invalid(
            "p",
            alloc::format!("must be finite and >= 1, got {p}"),
        ));
    }
    if d == 0 {
        return Err(invalid("X", "point dimension must be >= 1"));
    }
    if !x.len().is_multiple_of(d) {
        return Err(shape_err(
            "X",
            alloc::format!("(m, {d})"),
            alloc::format!("{} values", x.len()),
        ));
    }
    if !y.len().is_multiple_of(d) {
        return Err(shape_err(
            "Y",
            alloc::format!("(n, {d})"),
            alloc::format!("{} values", y.len()),
        ));
    }
    check_finite("X", x)?;
    check_finite("Y", y)?;
    let (mut a, mut b) = (x, y);
    if a.len() > b.len() {
        core::mem::swap(&mut a, &mut b);
    }
    let (m, n) = (a.len() / d, b.len() / d);
    if n == 0 {
        return Ok(Ospa {
            ospa: 0.0,
            localization: 0.0,
            cardinality: 0.0,
        });
    }
    let cp = powf(c, p);
    let what = "x, y (the m×n assignment costs)";
    let mut cost = crate::budget::try_vec(crate::budget::count(&[m, n], what)?, 0.0, what)?;
    for i in 0..m {
        for j in 0..n {
            let mut s = 0.0;
            for k in 0..d {
                let e = a[i * d + k] - b[j * d + k];
                s += e * e;
            }
            let dist = sqrt(s);
            cost[i * n + j] = if dist >= c { cp } else { powf(dist, p) };
        }
    }
    let col = linear_sum_assignment(&cost, m, n)?;
    let loc: f64 = (0..m).map(|i| cost[i * n + col[i]]).sum();
    let card = cp * (n - m) as f64;
    let nf = n as f64;
    let inv_p = 1.0 / p;
    Ok(Ospa {
        ospa: powf((loc + card) / nf, inv_p),
        localization: powf(loc / nf, inv_p),
        cardinality: powf(card / nf, inv_p),
    })
}

/// Greedy assignment of rows to columns by increasing cost (`nr × nc`, row-major): row i gets
/// column `out[i]`, or `None` once every column is taken. Equal costs are taken in row-major
/// order. One sort of the entries, O(nr·nc·log(nr·nc)): a warm-start heuristic (RFS control's
/// agent-to-target assignment), not a minimum-cost assignment ([`linear_sum_assignment`]).
pub fn greedy_assignment(cost: &[f64], nr: usize, nc: usize) -> Result<Vec<Option<usize>>> {
    let n = crate::budget::count(&[nr, nc], "cost")?;
    if cost.len() != n {
        return Err(crate::error::shape_err(
            "cost",
            alloc::format!("({nr}, {nc})"),
            alloc::format!("{} values", cost.len()),
        ));
    }
    crate::error::check_finite("cost", cost)?;
    let what = "the sorted entries of the cost matrix";
    crate::budget::check_alloc(crate::budget::bytes_of::<(f64, usize)>(n, what)?, what)?;
    // (cost, index) pairs sorted in place: contiguous keys, no indirect loads in the comparisons
    let mut order: Vec<(f64, usize)> = cost.iter().copied().zip(0..n).collect();
    order.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let mut out = alloc::vec![None; nr];
    let mut used_c = alloc::vec![false; nc];
    let mut left = nr.min(nc);
    for (_, flat) in order {
        if left == 0 {
            break;
        }
        let (i, j) = (flat / nc, flat % nc);
        if out[i].is_none() && !used_c[j] {
            out[i] = Some(j);
            used_c[j] = true;
            left -= 1;
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brute(cost: &[f64], rows: usize, cols: usize) -> f64 {
        // all injective maps rows -> cols
        fn rec(r: usize, rows: usize, cols: usize, cost: &[f64], used: &mut Vec<bool>) -> f64 {
            if r == rows {
                return 0.0;
            }
            let mut best = f64::INFINITY;
            for j in 0..cols {
                if !used[j] {
                    used[j] = true;
                    best = best.min(cost[r * cols + j] + rec(r + 1, rows, cols, cost, used));
                    used[j] = false;
                }
            }
            best
        }
        rec(0, rows, cols, cost, &mut vec![false; cols])
    }

    #[test]
    fn assignment_is_optimal() {
        let mut s = crate::testing::Lcg(3);
        let mut rnd = || s.next();
        for rows in 1..=6 {
            for cols in rows..=7 {
                let cost: Vec<f64> = (0..rows * cols).map(|_| (rnd() * 10.0).floor()).collect();
                let col = linear_sum_assignment(&cost, rows, cols).unwrap();
                let mut seen = vec![false; cols];
                for &c in &col {
                    assert!(!seen[c]);
                    seen[c] = true;
                }
                let got: f64 = (0..rows).map(|r| cost[r * cols + col[r]]).sum();
                assert!((got - brute(&cost, rows, cols)).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn ospa_edge_cases() {
        let e = ospa(&[], &[], 2, 5.0, 2.0).unwrap();
        assert_eq!(e.ospa, 0.0);
        let e = ospa(&[], &[1.0, 2.0], 2, 5.0, 2.0).unwrap();
        assert_eq!(e.ospa, 5.0);
        assert_eq!(e.cardinality, 5.0);
        let e = ospa(&[0.0, 0.0], &[3.0, 4.0], 2, 10.0, 1.0).unwrap();
        assert!((e.ospa - 5.0).abs() < 1e-15);
        assert!(ospa(&[0.0], &[f64::NAN], 1, 1.0, 1.0).is_err());
        assert!(ospa(&[0.0], &[1.0], 1, 0.0, 1.0).is_err());
    }
}
