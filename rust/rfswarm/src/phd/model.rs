//! The linear-Gaussian GM-PHD model (motion, observation, survival, detection, birth, spawn) and the clutter intensity.

use super::*;

/// A spawn term of the GM-PHD model: each prior component j spawns
/// `w_β·w_j N(x; F_β m_j + d_β, F_β P_j F_βᵀ + Q_β)`.
#[derive(Debug, Clone, PartialEq)]
pub struct SpawnTerm {
    /// spawn weight `w_β ≥ 0`
    pub weight: f64,
    /// `F_β` (dx×dx, row-major)
    pub f: Vec<f64>,
    /// offset `d_β` (dx)
    pub d: Vec<f64>,
    /// `Q_β` (dx×dx, symmetric positive semidefinite)
    pub q: Vec<f64>,
}

/// The linear-Gaussian GM-PHD model.
#[derive(Debug, Clone, PartialEq)]
pub struct PhdModel {
    pub(crate) dim_x: usize,
    pub(crate) dim_z: usize,
    pub(crate) f: Vec<f64>,
    pub(crate) q: Vec<f64>,
    pub(crate) h: Vec<f64>,
    pub(crate) r: Vec<f64>,
    pub(crate) p_survival: f64,
    pub(crate) p_detection: f64,
    pub(crate) birth: GaussianMixture,
    pub(crate) spawn: Vec<SpawnTerm>,
    /// `Some(sel)` when `H` is a selection (row a is the unit row of column `sel[a]`)
    pub(crate) h_sel: Option<Vec<usize>>,
}

/// The columns `sel` of a selection matrix `h` (dz×dx: every row a single 1 and zeros), or None.
pub(super) fn selection_of(h: &[f64], dz: usize, dx: usize) -> Option<Vec<usize>> {
    (0..dz)
        .map(|a| {
            let row = &h[a * dx..(a + 1) * dx];
            let mut nz = (0..dx).filter(|&c| row[c] != 0.0);
            match (nz.next(), nz.next()) {
                (Some(c), None) if row[c] == 1.0 => Some(c),
                _ => None,
            }
        })
        .collect()
}

/// Check that `m` (d×d) is symmetric positive semidefinite (eigenvalues ≥ −1e-12·scale).
pub(crate) fn check_psd(arg: &str, index: usize, m: &[f64], d: usize) -> Result<()> {
    check_symmetric(arg, index, m, d)?;
    let a = nalgebra::DMatrix::from_row_slice(d, d, m);
    let sym = (&a + a.transpose()) * 0.5;
    let scale = sym.amax();
    let eig = nalgebra::SymmetricEigen::new(sym);
    if eig.eigenvalues.iter().all(|l| *l >= -1e-12 * scale) {
        Ok(())
    } else {
        Err(invalid(
            arg,
            format!(
                "must be symmetric positive semidefinite (matrix {index} has eigenvalue {:.3e})",
                eig.eigenvalues.min()
            ),
        ))
    }
}

pub(super) fn check_prob(arg: &str, p: f64) -> Result<()> {
    if p.is_finite() && (0.0..=1.0).contains(&p) {
        Ok(())
    } else {
        Err(invalid(
            arg,
            format!("must be a probability in [0, 1], got {p}"),
        ))
    }
}

impl PhdModel {
    /// Build and validate. Matrices row-major: `f`, `q` dx×dx, `h` dz×dx, `r` dz×dz.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        dim_x: usize,
        dim_z: usize,
        f: Vec<f64>,
        q: Vec<f64>,
        h: Vec<f64>,
        r: Vec<f64>,
        p_survival: f64,
        p_detection: f64,
        birth: GaussianMixture,
        mut spawn: Vec<SpawnTerm>,
    ) -> Result<Self> {
        if dim_x == 0 {
            return Err(invalid("F", "state dimension must be >= 1"));
        }
        if dim_z == 0 {
            return Err(invalid("H", "measurement dimension must be >= 1"));
        }
        let (dx, dz) = (dim_x, dim_z);
        check_len("F", &f, dx * dx, format!("({dx}, {dx})"))?;
        check_len("Q", &q, dx * dx, format!("({dx}, {dx})"))?;
        check_len("H", &h, dz * dx, format!("({dz}, {dx})"))?;
        check_len("R", &r, dz * dz, format!("({dz}, {dz})"))?;
        for (name, v) in [("F", &f), ("Q", &q), ("H", &h), ("R", &r)] {
            check_finite(name, v)?;
        }
        check_psd("Q", 0, &q, dx)?;
        check_spd("R", 0, &r, dz)?;
        check_prob("p_survival", p_survival)?;
        check_prob("p_detection", p_detection)?;
        if birth.dim() != dx {
            return Err(shape_err(
                "birth",
                format!("a mixture of dimension {dx}"),
                format!("dimension {}", birth.dim()),
            ));
        }
        for (b, s) in spawn.iter().enumerate() {
            let arg = |a: &str| -> String { format!("spawn[{b}].{a}") };
            if !(s.weight.is_finite() && s.weight >= 0.0) {
                return Err(invalid(
                    &arg("weight"),
                    format!("must be finite and >= 0, got {}", s.weight),
                ));
            }
            check_len(&arg("F"), &s.f, dx * dx, format!("({dx}, {dx})"))?;
            check_len(&arg("d"), &s.d, dx, format!("({dx},)"))?;
            check_len(&arg("Q"), &s.q, dx * dx, format!("({dx}, {dx})"))?;
            check_finite(&arg("F"), &s.f)?;
            check_finite(&arg("d"), &s.d)?;
            check_finite(&arg("Q"), &s.q)?;
            check_psd(&arg("Q"), 0, &s.q, dx)?;
        }
        // a −0.0 offset would start a predicted mean's sum that skips F's zeros with a sign the
        // dense sum (which adds their `0·m` terms) can lose: +0.0 is the same offset
        for s in spawn.iter_mut() {
            for v in s.d.iter_mut() {
                *v += 0.0;
            }
        }
        let h_sel = selection_of(&h, dz, dx);
        Ok(Self {
            dim_x,
            dim_z,
            f,
            q,
            h,
            h_sel,
            r,
            p_survival,
            p_detection,
            birth,
            spawn,
        })
    }

    /// State dimension.
    pub fn dim_x(&self) -> usize {
        self.dim_x
    }
    /// Measurement dimension.
    pub fn dim_z(&self) -> usize {
        self.dim_z
    }
    /// Survival probability.
    pub fn p_survival(&self) -> f64 {
        self.p_survival
    }
    /// Detection probability.
    pub fn p_detection(&self) -> f64 {
        self.p_detection
    }
    /// Birth intensity.
    pub fn birth(&self) -> &GaussianMixture {
        &self.birth
    }
}

/// Clutter intensity κ(z) of a scan.
#[derive(Debug, Clone, Copy)]
pub enum Clutter<'a> {
    /// the same κ ≥ 0 for every measurement (e.g. `rate / volume` for uniform clutter in a box)
    Constant(f64),
    /// κ(z_l) per measurement, M values ≥ 0
    PerMeasurement(&'a [f64]),
}

impl Clutter<'_> {
    /// Uniform clutter of `rate` points per scan over the box `[low, high]`: κ = rate / volume.
    pub fn uniform(rate: f64, low: &[f64], high: &[f64]) -> Result<Clutter<'static>> {
        Ok(Clutter::Constant(uniform_clutter(rate, low, high)?))
    }
}

/// κ of uniform clutter with `rate` expected points per scan over the box `[low, high]`.
pub fn uniform_clutter(rate: f64, low: &[f64], high: &[f64]) -> Result<f64> {
    if !(rate.is_finite() && rate >= 0.0) {
        return Err(invalid(
            "rate",
            format!("must be finite and >= 0, got {rate}"),
        ));
    }
    if low.len() != high.len() || low.is_empty() {
        return Err(shape_err(
            "high",
            format!("({},) like low", low.len()),
            format!("({},)", high.len()),
        ));
    }
    check_finite("low", low)?;
    check_finite("high", high)?;
    let mut vol = 1.0;
    for (a, b) in low.iter().zip(high) {
        if b.partial_cmp(a) != Some(core::cmp::Ordering::Greater) {
            return Err(invalid("high", "must exceed low in every coordinate"));
        }
        vol *= b - a;
    }
    let kappa = rate / vol;
    if !(vol.is_finite() && kappa.is_finite()) {
        return Err(invalid(
            "low, high",
            format!("the surveillance volume {vol:e} makes the clutter density {kappa:e} overflow"),
        ));
    }
    Ok(kappa)
}
