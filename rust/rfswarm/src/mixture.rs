//! Gaussian mixtures `ν(x) = Σ_i w_i N(x; m_i, P_i)`: the swarm intensity and the desired formation.
//!
//! Storage is flat and row-major: `weights` (J), `means` (J·d, component-major), `covs`
//! (J·d·d, each covariance row-major). A mixture may have zero components.

use alloc::vec::Vec;
use alloc::{format, string::String};
use nalgebra::{DMatrix, DVector};

use crate::error::{Error, Result, check_finite, check_len, invalid, shape_err};
use crate::math::{LN_2PI, exp, ln};

/// Relative tolerance of the symmetry check on covariances.
pub const SYMMETRY_RTOL: f64 = 1e-10;

/// A validated Gaussian mixture.
#[derive(Debug, Clone, PartialEq)]
pub struct GaussianMixture {
    dim: usize,
    weights: Vec<f64>,
    means: Vec<f64>,
    covs: Vec<f64>,
}

/// Check that `m` (d×d row-major) is symmetric to [`SYMMETRY_RTOL`] relative to its largest entry.
pub(crate) fn check_symmetric(arg: &str, index: usize, m: &[f64], d: usize) -> Result<()> {
    let scale = m.iter().fold(0.0_f64, |a, v| a.max(v.abs()));
    for r in 0..d {
        for c in (r + 1)..d {
            if (m[r * d + c] - m[c * d + r]).abs() > SYMMETRY_RTOL * scale {
                return Err(Error::NotSymmetric {
                    arg: arg.into(),
                    index,
                });
            }
        }
    }
    Ok(())
}

/// Cholesky factor check of a symmetric matrix (d×d row-major, symmetrized). The factorization
/// runs on the stack for d ≤ 16 (this check runs on every covariance of every mixture a binding
/// receives: a heap-allocating factorization was a third of a small RFS-cost call).
pub(crate) fn check_spd(arg: &str, index: usize, m: &[f64], d: usize) -> Result<()> {
    check_symmetric(arg, index, m, d)?;
    let dd = d * d;
    let mut buf = [0.0_f64; 256];
    let mut heap = Vec::new();
    let s = crate::linalg::small::scratch(&mut buf, &mut heap, dd);
    for r in 0..d {
        for c in 0..d {
            s[r * d + c] = 0.5 * (m[r * d + c] + m[c * d + r]);
        }
    }
    match crate::linalg::small::cholesky::<0>(s, d) {
        Some(_) => Ok(()),
        None => Err(Error::NotPositiveDefinite {
            arg: arg.into(),
            index,
        }),
    }
}

impl GaussianMixture {
    /// Build and validate a mixture; `name` prefixes argument names in error messages
    /// (e.g. `"f"` gives `f.covs`; empty gives `covs`).
    pub fn new_named(
        name: &str,
        dim: usize,
        weights: Vec<f64>,
        means: Vec<f64>,
        covs: Vec<f64>,
    ) -> Result<Self> {
        let arg = |a: &str| -> String {
            if name.is_empty() {
                a.into()
            } else {
                format!("{name}.{a}")
            }
        };
        if dim == 0 {
            return Err(invalid(&arg("means"), "dimension must be >= 1"));
        }
        let j = weights.len();
        check_len(&arg("means"), &means, j * dim, format!("({j}, {dim})"))?;
        check_len(
            &arg("covs"),
            &covs,
            j * dim * dim,
            format!("({j}, {dim}, {dim})"),
        )?;
        check_finite(&arg("weights"), &weights)?;
        check_finite(&arg("means"), &means)?;
        check_finite(&arg("covs"), &covs)?;
        if let Some(i) = weights.iter().position(|w| *w < 0.0) {
            return Err(invalid(
                &arg("weights"),
                format!("weights must be >= 0 (weights[{i}] = {})", weights[i]),
            ));
        }
        let dd = dim * dim;
        let covs_arg = arg("covs");
        for i in 0..j {
            check_spd(&covs_arg, i, &covs[i * dd..(i + 1) * dd], dim)?;
        }
        Ok(Self {
            dim,
            weights,
            means,
            covs,
        })
    }

    /// Build and validate a mixture (error messages name `weights`, `means`, `covs`).
    pub fn new(dim: usize, weights: Vec<f64>, means: Vec<f64>, covs: Vec<f64>) -> Result<Self> {
        Self::new_named("", dim, weights, means, covs)
    }

    /// Build without validation. The caller guarantees finite values, non-negative weights and
    /// SPD covariances of consistent sizes (used internally on data produced by the core).
    pub(crate) fn from_parts_unchecked(
        dim: usize,
        weights: Vec<f64>,
        means: Vec<f64>,
        covs: Vec<f64>,
    ) -> Self {
        Self {
            dim,
            weights,
            means,
            covs,
        }
    }

    /// An empty mixture of dimension `dim` (a reusable buffer for the `_into` kernels).
    pub(crate) fn empty(dim: usize) -> Self {
        Self::from_parts_unchecked(dim, Vec::new(), Vec::new(), Vec::new())
    }

    /// The storage, for kernels that refill a mixture in place (keeping its capacity): the
    /// caller sets the dimension and leaves consistent, valid contents.
    pub(crate) fn parts_mut(
        &mut self,
    ) -> (&mut usize, &mut Vec<f64>, &mut Vec<f64>, &mut Vec<f64>) {
        (
            &mut self.dim,
            &mut self.weights,
            &mut self.means,
            &mut self.covs,
        )
    }

    /// State dimension d.
    pub fn dim(&self) -> usize {
        self.dim
    }
    /// Number of components J.
    pub fn n_components(&self) -> usize {
        self.weights.len()
    }
    /// Weights (J).
    pub fn weights(&self) -> &[f64] {
        &self.weights
    }
    /// Means (J·d, row-major).
    pub fn means(&self) -> &[f64] {
        &self.means
    }
    /// Covariances (J·d·d, row-major).
    pub fn covs(&self) -> &[f64] {
        &self.covs
    }
    /// Mean of component i.
    pub fn mean(&self, i: usize) -> &[f64] {
        &self.means[i * self.dim..(i + 1) * self.dim]
    }
    /// Covariance of component i.
    pub fn cov(&self, i: usize) -> &[f64] {
        let dd = self.dim * self.dim;
        &self.covs[i * dd..(i + 1) * dd]
    }
    /// Total weight Σ w_i (the expected number of agents of an intensity).
    pub fn total_weight(&self) -> f64 {
        self.weights.iter().sum()
    }
    /// Replace the means (same shape), keeping weights and covariances.
    pub fn set_means(&mut self, means: &[f64]) -> Result<()> {
        let j = self.n_components();
        check_len("means", means, j * self.dim, format!("({j}, {})", self.dim))?;
        check_finite("means", means)?;
        self.means.copy_from_slice(means);
        Ok(())
    }

    /// True when every component has exactly the same covariance (bitwise), which enables the
    /// single-factorization fast path of the RFS cost.
    pub fn has_equal_covariances(&self) -> bool {
        let dd = self.dim * self.dim;
        self.n_components() <= 1 || self.covs.chunks_exact(dd).all(|c| c == &self.covs[..dd])
    }

    /// Propagate through linear dynamics: `m' = A m + B u_i`, `P' = A P Aᵀ + Q`.
    ///
    /// `a` is d×d, `b` is d×du (or empty with `u` empty), `u` is J×du, or du values applied to every
    /// component, or empty for no input; `q` is d×d (PSD, symmetric) or empty for none.
    pub fn propagate(&self, a: &[f64], b: &[f64], u: &[f64], q: &[f64]) -> Result<Self> {
        let d = self.dim;
        let j = self.n_components();
        check_len("A", a, d * d, format!("({d}, {d})"))?;
        check_finite("A", a)?;
        let du = if b.is_empty() {
            if !u.is_empty() {
                return Err(invalid("u", "a control input needs B"));
            }
            0
        } else {
            if !b.len().is_multiple_of(d) {
                return Err(shape_err(
                    "B",
                    format!("({d}, du)"),
                    format!("{} values", b.len()),
                ));
            }
            b.len() / d
        };
        check_finite("B", b)?;
        let per_comp = if u.is_empty() {
            None
        } else if u.len() == du {
            Some(false)
        } else if u.len() == j * du {
            Some(true)
        } else {
            return Err(shape_err(
                "u",
                format!("({j}, {du}) or ({du},)"),
                format!("{} values", u.len()),
            ));
        };
        check_finite("u", u)?;
        if !q.is_empty() {
            check_len("Q", q, d * d, format!("({d}, {d})"))?;
            check_finite("Q", q)?;
            check_symmetric("Q", 0, q, d)?;
            let qm = DMatrix::from_row_slice(d, d, q);
            let ev = qm.symmetric_eigenvalues();
            let scale = ev.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
            if ev.iter().any(|v| *v < -1e-12 * scale.max(1e-300)) {
                return Err(invalid("Q", "process noise must be positive semidefinite"));
            }
        }
        let am = DMatrix::from_row_slice(d, d, a);
        let mut means = Vec::with_capacity(j * d);
        let mut covs = Vec::with_capacity(j * d * d);
        for i in 0..j {
            let m = DVector::from_column_slice(self.mean(i));
            let mut mn = &am * m;
            if let Some(pc) = per_comp {
                let ui = if pc { &u[i * du..(i + 1) * du] } else { u };
                for r in 0..d {
                    let mut acc = 0.0;
                    for c in 0..du {
                        acc += b[r * du + c] * ui[c];
                    }
                    mn[r] += acc;
                }
            }
            means.extend(mn.iter());
            let p = DMatrix::from_row_slice(d, d, self.cov(i));
            let mut pn = &am * p * am.transpose();
            if !q.is_empty() {
                pn += DMatrix::from_row_slice(d, d, q);
            }
            // exact symmetry of the result
            let pn = (&pn + pn.transpose()) * 0.5;
            for r in 0..d {
                for c in 0..d {
                    covs.push(pn[(r, c)]);
                }
            }
        }
        check_finite("A", &means)?;
        let out = Self::from_parts_unchecked(d, self.weights.clone(), means, covs);
        for i in 0..j {
            check_spd("covs", i, out.cov(i), d)?;
        }
        Ok(out)
    }

    /// Evaluate the intensity at `points` (M×d row-major); returns M values.
    pub fn evaluate(&self, points: &[f64]) -> Result<Vec<f64>> {
        let d = self.dim;
        if !points.len().is_multiple_of(d) {
            return Err(shape_err(
                "points",
                format!("(M, {d})"),
                format!("{} values", points.len()),
            ));
        }
        check_finite("points", points)?;
        let m = points.len() / d;
        let mut out = alloc::vec![0.0; m];
        let mut diff = DVector::zeros(d);
        for i in 0..self.n_components() {
            // one component over every point per pass: a stop request is seen between components
            crate::budget::checkpoint()?;
            let p = DMatrix::from_row_slice(d, d, self.cov(i));
            let ch = p.cholesky().ok_or(Error::NotPositiveDefinite {
                arg: "covs".into(),
                index: i,
            })?;
            let l = ch.l();
            let logdet: f64 = 2.0 * l.diagonal().iter().map(|v| ln(*v)).sum::<f64>();
            let lognorm = ln(self.weights[i]) - 0.5 * (d as f64 * LN_2PI + logdet);
            let mu = self.mean(i);
            for (k, o) in out.iter_mut().enumerate() {
                for r in 0..d {
                    diff[r] = points[k * d + r] - mu[r];
                }
                let y = l
                    .solve_lower_triangular(&diff)
                    .unwrap_or_else(|| DVector::zeros(d));
                *o += exp(lognorm - 0.5 * y.norm_squared());
            }
        }
        Ok(out)
    }
}
