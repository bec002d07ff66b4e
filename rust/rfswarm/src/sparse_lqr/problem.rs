//! The LQR problem of sparse LQR: J(F), its gradient and the closed-loop Gramians, in both time forms.

use super::*;

/// `(J, ∇J, P, L)` at a gain.
pub type CostGrad = (f64, Mat<f64>, Mat<f64>, Mat<f64>);

/// A linear-quadratic problem `J(F) = trace(B2ᵀ P(F) B2)` for the feedback `u = −F x`.
#[derive(Debug, Clone)]
pub struct LqrProblem {
    pub(super) a: Mat<f64>,
    pub(super) b: Mat<f64>,
    pub(super) q: Mat<f64>,
    pub(super) r: Mat<f64>,
    /// `B2 B2ᵀ` (B2 itself is needed only through it)
    pub(super) b2b2t: Mat<f64>,
    pub(super) time: Time,
}

impl LqrProblem {
    /// Validate and build. `b2 = None` means `I_n`.
    pub fn new(
        a: MatRef<'_, f64>,
        b: MatRef<'_, f64>,
        q: MatRef<'_, f64>,
        r: MatRef<'_, f64>,
        b2: Option<MatRef<'_, f64>>,
        time: Time,
    ) -> Result<Self> {
        let (n, _m) = check_lqr_shapes(a, b, q, r)?;
        // the problem's matrices, both Gramians, the ADMM iterates and the solvers' scratch
        crate::linalg::check_workspace("A", 30, n)?;
        if r.llt(Side::Lower).is_err() {
            return Err(Error::NotPositiveDefinite {
                arg: "R".into(),
                index: 0,
            });
        }
        let b2 = match b2 {
            Some(b2) => {
                if b2.nrows() != n {
                    return Err(shape_err(
                        "B2",
                        alloc::format!("({n}, p)"),
                        alloc::format!("({}, {})", b2.nrows(), b2.ncols()),
                    ));
                }
                check_finite_mat("B2", b2)?;
                b2.to_owned()
            }
            None => Mat::identity(n, n),
        };
        let b2b2t = &b2 * b2.transpose();
        Ok(Self {
            a: a.to_owned(),
            b: b.to_owned(),
            q: q.to_owned(),
            r: r.to_owned(),
            b2b2t,
            time,
        })
    }

    /// State dimension n.
    pub fn n(&self) -> usize {
        self.a.nrows()
    }
    /// Input dimension m.
    pub fn m(&self) -> usize {
        self.b.ncols()
    }

    pub(super) fn check_f(&self, f: MatRef<'_, f64>, arg: &str) -> Result<()> {
        if f.nrows() != self.m() || f.ncols() != self.n() {
            return Err(shape_err(
                arg,
                alloc::format!("({}, {})", self.m(), self.n()),
                alloc::format!("({}, {})", f.nrows(), f.ncols()),
            ));
        }
        check_finite_mat(arg, f)
    }

    pub(super) fn closed_loop(&self, f: MatRef<'_, f64>) -> Mat<f64> {
        &self.a - &self.b * f
    }

    /// Stability margin of `A − BF`: `1 − ρ` (discrete) or `−max Re λ` (continuous).
    pub fn stability_margin(&self, f: MatRef<'_, f64>) -> Result<f64> {
        let acl = self.closed_loop(f);
        Ok(match self.time {
            Time::Discrete => 1.0 - spectral_radius(acl.as_ref())?,
            Time::Continuous => -spectral_abscissa(acl.as_ref())?,
        })
    }

    /// Gramians `(P, L)` at F; `Err(NotStabilizing)` if F does not stabilize.
    pub fn gramians(&self, f: MatRef<'_, f64>) -> Result<(Mat<f64>, Mat<f64>)> {
        let acl = self.closed_loop(f);
        let qp = &self.q + f.transpose() * &self.r * f;
        match self.time {
            Time::Discrete => gramians_discrete(acl.as_ref(), qp.as_ref(), self.b2b2t.as_ref()),
            Time::Continuous => gramians_continuous(acl.as_ref(), qp.as_ref(), self.b2b2t.as_ref()),
        }
    }

    /// J(F) = trace(B2ᵀ P B2) = trace((Q + FᵀRF) L); `None` when F is not stabilizing.
    pub fn cost(&self, f: MatRef<'_, f64>) -> Result<Option<f64>> {
        // J = trace((Q + FᵀRF) L): one Lyapunov equation (L), not both Gramians
        let acl = self.closed_loop(f);
        let qp = &self.q + f.transpose() * &self.r * f;
        let l = match self.time {
            Time::Discrete => {
                crate::linalg::solve_discrete_lyapunov_stable(acl.as_ref(), self.b2b2t.as_ref())
            }
            Time::Continuous => {
                crate::linalg::solve_continuous_lyapunov_stable(acl.as_ref(), self.b2b2t.as_ref())
            }
        };
        match l {
            Ok(l) => Ok(Some(inner(&qp, &l))),
            Err(Error::NotStabilizing { .. }) | Err(Error::Singular { .. }) => Ok(None),
            Err(e) => Err(e),
        }
    }

    /// [`LqrProblem::cost_grad`], or `None` when F is not stabilizing: the line searches' trial.
    /// A trial costs both Gramians (one shared squaring sequence: 5 products per doubling step
    /// against 3 for `L` alone), and an accepted one — the usual case for the Newton-like
    /// Anderson–Moore step — is then not solved again for its gradient (8 products per step).
    pub fn cost_grad_if_stabilizing(&self, f: MatRef<'_, f64>) -> Result<Option<CostGrad>> {
        match self.cost_grad(f) {
            Ok(cg) => Ok(Some(cg)),
            Err(Error::NotStabilizing { .. }) | Err(Error::Singular { .. }) => Ok(None),
            Err(e) => Err(e),
        }
    }

    /// `(J, ∇J, P, L)` at a stabilizing F.
    pub fn cost_grad(&self, f: MatRef<'_, f64>) -> Result<CostGrad> {
        let (p, l) = self.gramians(f)?;
        // trace(B2ᵀ P B2) = ⟨P, B2 B2ᵀ⟩: O(n²), not two products (B2 = I by default)
        let j = inner(&p, &self.b2b2t);
        let g = match self.time {
            Time::Discrete => {
                let btp = self.b.transpose() * &p;
                ((&self.r + &btp * &self.b) * f - &btp * &self.a) * &l * 2.0
            }
            Time::Continuous => (&self.r * f - self.b.transpose() * &p) * &l * 2.0,
        };
        Ok((j, g, p, l))
    }

    /// The centralized optimum (LQR gain).
    pub fn optimal_gain(&self) -> Result<Mat<f64>> {
        let solve = match self.time {
            Time::Discrete => dlqr,
            Time::Continuous => lqr,
        };
        let (k, _) = solve(
            self.a.as_ref(),
            self.b.as_ref(),
            self.q.as_ref(),
            self.r.as_ref(),
        )?;
        Ok(k)
    }

    /// `M` of the Anderson–Moore operator `D ↦ M D L`: `R + BᵀPB` (discrete) or `R` (continuous).
    pub(super) fn model_metric(&self, p: &Mat<f64>) -> Mat<f64> {
        match self.time {
            Time::Discrete => &self.r + self.b.transpose() * p * &self.b,
            Time::Continuous => self.r.clone(),
        }
    }

    /// `M` and `C` of the Anderson–Moore stationarity condition `M F̄ L = C` (with P, L fixed).
    pub(super) fn am_terms(&self, p: &Mat<f64>, l: &Mat<f64>) -> (Mat<f64>, Mat<f64>) {
        match self.time {
            Time::Discrete => {
                let btp = self.b.transpose() * p;
                (&self.r + &btp * &self.b, &btp * &self.a * l)
            }
            Time::Continuous => (self.r.clone(), self.b.transpose() * p * l),
        }
    }
}
