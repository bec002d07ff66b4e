//! Free functions: the RFS cost, the L2 distance and the Cauchy-Schwarz divergence of two mixtures.

use super::*;

/// The RFS cost `D(f, g)` (L2² + α·quadratic) and its derivatives w.r.t. the means of `f`.
pub fn rfs_cost(
    f: &GaussianMixture,
    g: &GaussianMixture,
    alpha: f64,
    deriv: Derivatives,
) -> Result<CostValue> {
    RfsCost::unfactored(f, g, alpha, None)?.eval(f.means(), deriv)
}

/// The L2² distance `∫ (f − g)²` (the RFS cost with α = 0).
pub fn l2_distance(
    f: &GaussianMixture,
    g: &GaussianMixture,
    deriv: Derivatives,
) -> Result<CostValue> {
    rfs_cost(f, g, 0.0, deriv)
}

/// The Cauchy–Schwarz divergence and its derivatives w.r.t. the means of `f`.
pub fn cs_divergence(
    f: &GaussianMixture,
    g: &GaussianMixture,
    deriv: Derivatives,
) -> Result<CostValue> {
    RfsCost::new(f, g, 0.0)?.cs_divergence(f.means(), deriv)
}
