//! Lyapunov, Sylvester and Riccati solvers (SciPy's conventions and names).
//!
//! ```text
//! solve_continuous_lyapunov(a, q):  a x + x aᵀ = q
//! solve_discrete_lyapunov(a, q):    a x aᵀ − x + q = 0
//! solve_sylvester(a, b, q):         a x + x b = q
//! dlqr(A, B, Q, R) -> (K, P):       P = AᵀPA − AᵀPB (R + BᵀPB)⁻¹ BᵀPA + Q,  K = (R + BᵀPB)⁻¹BᵀPA
//! lqr(A, B, Q, R)  -> (K, P):       AᵀP + PA − PBR⁻¹BᵀP + Q = 0,           K = R⁻¹BᵀP
//! ```
//!
//! Algorithms (the fast paths are built from inverses and matrix products, faer's strength;
//! Schur forms serve only the equations they decline — see `docs/solvers.md`):
//! * continuous Lyapunov and Sylvester: the Cayley transform `c = (a − pI)⁻¹(a + pI)` to a Stein
//!   equation, solved by squared Smith doubling (three products per step; `Cayley`), with the
//!   Newton iteration for the matrix sign function of the block-triangular `[[a, −q], [0, −b]]`
//!   (Roberts 1980, norm scaling) as the fallback when the doubling declines (a very non-normal
//!   `a`). Both need the spectra of `a` and `b` both in the open left, or both in the open right
//!   half-plane — the case of every Gramian of a stabilized loop.
//! * discrete Lyapunov: squared Smith doubling `X ← X + A_k X A_kᵀ, A_k ← A_k²` for `ρ(a) < 1`;
//!   otherwise the bilinear (Cayley) transform to a continuous equation and the sign function.
//! * every other uniquely solvable equation (mixed spectra, eigenvalues on both sides of the unit
//!   circle, scales the one-parameter scaling cannot serve): Bartels–Stewart on the real Schur
//!   form (`real_schur`, quasi-triangular blocks in real arithmetic) for the Sylvester and the
//!   continuous Lyapunov equation, on a complex Schur form (`schur`) for the discrete Lyapunov
//!   equation; slower but general — the domain is SciPy's. Singular and nearly singular
//!   equations are refused (`Singular`) by a backward-error test after refinement.
//! * `dlqr`: the structure-preserving doubling algorithm (SDA, Chu, Fan & Lin 2005), quadratically
//!   convergent and free of any initial stabilizing gain.
//! * `lqr`: the sign function of the Hamiltonian (Roberts; Byers), then Newton–Kleinman steps that
//!   polish the solution to the accuracy of the Lyapunov solver.
//! * Gramian pairs: the two Lyapunov equations of a closed loop (`P` with `Aclᵀ`, `L` with `Acl`)
//!   share one iteration (one inverse, or one squaring, per step), see [`gramians_continuous`] and
//!   [`gramians_discrete`].

use alloc::vec::Vec;
use faer::linalg::solvers::DenseSolveCore;
use faer::prelude::*;
use faer::{Mat, MatRef};

use crate::error::{Error, Result, invalid, shape_err};
use real_schur::{RealLyapunov, RealSchur, RealSylvester};
use schur::{ComplexSchur, LyapunovSchur, check_separation, grown};

mod checks;
mod doubling;
mod inverse;
mod lyapunov;
mod real_schur;
mod riccati;
pub(crate) mod schur;
mod sign;
pub(crate) mod small;
mod sylvester;

pub use checks::*;
use doubling::*;
use inverse::*;
pub use lyapunov::*;
pub use riccati::*;
use sign::*;
pub use sylvester::*;

#[cfg(test)]
mod tests;
