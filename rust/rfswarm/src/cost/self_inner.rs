//! The self-inner product of the desired mixture, the constant term of the L2 cost.

use super::*;

/// Index of the pair (i, j), i ≤ j, in the row-major upper triangle (with diagonal) of J×J.
#[inline(always)]
pub(super) fn tri(i: usize, j: usize, n: usize) -> usize {
    // row i starts after Σ_{k<i} (n − k) = i·n − i(i−1)/2 entries
    let skipped = if i == 0 { 0 } else { i * (i - 1) / 2 };
    i * n - skipped + (j - i)
}

/// `⟨g, g⟩ = Σ_ij w_i w_j N(m_i; m_j, P_i + P_j)` and its logarithm (computed in log space).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SelfInner {
    /// ⟨g, g⟩
    pub value: f64,
    /// ln ⟨g, g⟩ (−∞ for an empty or zero-weight mixture)
    pub log: f64,
}

/// The self inner product `⟨g, g⟩` of a mixture (the f-independent term of the L2² distance).
pub fn self_inner(g: &GaussianMixture) -> Result<SelfInner> {
    let d = g.dim();
    let jg = g.n_components();
    let g_eq = g.has_equal_covariances();
    let mut work = vec![0.0; d * d];
    // row by row (memory O(J), not O(J²)), each row's terms exponentiated in one vectorized
    // pass relative to the row's largest term, and the rows combined as a running log-sum-exp
    // (m, sum): Σ eᵗ = eᵐ·sum
    let mut terms = Vec::with_capacity(jg);
    let mut inv = Vec::new();
    let mut lnn = Vec::new();
    let mut diff = vec![0.0; d];
    let mut s = vec![0.0; d];
    let lnw: Vec<f64> = g.weights().iter().map(|&w| ln(w)).collect();
    let (mut m, mut sum) = (f64::NEG_INFINITY, 0.0);
    for i in 0..jg {
        // a row is O(J) pairs: a stop request is seen between rows
        crate::budget::checkpoint()?;
        terms.clear();
        for j in i..jg {
            if !g_eq || inv.is_empty() {
                inv.clear();
                lnn.clear();
                factor_sum(g.cov(i), g.cov(j), d, &mut work, &mut inv, &mut lnn)?;
            }
            for k in 0..d {
                diff[k] = g.mean(i)[k] - g.mean(j)[k];
            }
            matvec::<0>(&inv, &diff, &mut s, d);
            let q = dot::<0>(&s, &diff, d);
            let lw = lnw[i] + lnw[j] + lnn[0] - 0.5 * q;
            terms.push(if i == j {
                lw
            } else {
                lw + core::f64::consts::LN_2
            });
        }
        let mr = terms.iter().fold(f64::NEG_INFINITY, |a, &b| a.max(b));
        if mr == f64::NEG_INFINITY {
            continue;
        }
        for t in terms.iter_mut() {
            *t -= mr;
        }
        exp_in_place::<false>(&mut terms);
        let sr: f64 = terms.iter().sum();
        if mr > m {
            sum = sum * exp(m - mr) + sr;
            m = mr;
        } else {
            sum += sr * exp(mr - m);
        }
    }
    if m == f64::NEG_INFINITY {
        return Ok(SelfInner {
            value: 0.0,
            log: f64::NEG_INFINITY,
        });
    }
    Ok(SelfInner {
        value: exp(m) * sum,
        log: m + ln(sum),
    })
}
