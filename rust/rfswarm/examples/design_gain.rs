//! Design a decentralized RFS gain, as `rfswarm.decentralize` does, from Rust alone: four agents
//! birthed near the chief steer by iLQR into a square formation 3 m across (Clohessy–Wiltshire
//! dynamics, L2² + α·quadratic RFS cost); the cost is quadratized at the formation (its Hessian,
//! projected to positive semidefinite), and the discrete sparse-LQR γ path by ADMM turns the
//! centralized gain into sparser ones, down to a block-diagonal (fully decentralized) gain.
//!
//!     cargo run --release -p rfswarm --example design_gain
use faer::{Mat, Side};
use rfswarm::ilqr::{IlqrOptions, RfsControlProblem, solve};
use rfswarm::sparse_lqr::{LqrProblem, Penalty, SparseLqrOptions, Time, sparse_lqr};
use rfswarm::testing::{Lcg, eye};
use rfswarm::{Derivatives, GaussianMixture, cw_discrete};

fn main() -> Result<(), rfswarm::Error> {
    let (n, steps, dt) = (4usize, 60usize, 10.0);
    let (a, b) = cw_discrete(0.00113, dt)?;
    let (af, bf): (Vec<f64>, Vec<f64>) = (
        a.iter().flatten().copied().collect(),
        b.iter().flatten().copied().collect(),
    );
    let r = eye(3, 1e9); // control weight per agent, (m/s²)⁻²: accelerations are ~10⁻⁵ m/s²
    let cov = rfswarm::testing::diag(&[0.25, 0.25, 0.25, 2.5e-5, 2.5e-5, 2.5e-5]); // σ = 0.5 m, 5 mm/s
    let covs: Vec<f64> = (0..n).flat_map(|_| cov.clone()).collect();
    let mut rng = Lcg(1);
    let x0: Vec<f64> = (0..n)
        .flat_map(|_| {
            let p: [f64; 6] =
                core::array::from_fn(|k| if k < 3 { rng.uniform(-1.0, 1.0) } else { 0.0 });
            p
        })
        .collect();
    let initial = GaussianMixture::new(6, vec![1.0; n], x0, covs.clone())?;
    let square: Vec<f64> = [(1.5, 0.0), (0.0, 1.5), (-1.5, 0.0), (0.0, -1.5)]
        .iter()
        .flat_map(|&(x, y)| [x, y, 0.0, 0.0, 0.0, 0.0])
        .collect();
    let goal = GaussianMixture::new(6, vec![1.0; n], square, covs)?;
    let desired = vec![goal.clone(); steps + 1];
    let problem = RfsControlProblem::new(
        &af, &bf, &r, &[0.0; 36], &initial, &desired, 1.0, 1.0, 1.0, false,
    )?;
    let sol = solve(&problem, &[], &IlqrOptions::default())?;
    println!(
        "iLQR: {} iterations, converged {}, cost {:.6e} -> {:.6e}",
        sol.iterations,
        sol.converged,
        sol.cost_history[0],
        sol.cost_history[sol.cost_history.len() - 1]
    );

    // quadratize at the formation: Q = ½ ∇²D projected to PSD, R̄ = I_N ⊗ R
    let k_d = steps / 2;
    let m_d = &sol.x[k_d * 6 * n..(k_d + 1) * 6 * n];
    let h = problem
        .stage_cost(k_d)
        .eval(m_d, Derivatives::Hessian)?
        .hess;
    let ns = 6 * n;
    let hm = Mat::from_fn(ns, ns, |i, j| 0.5 * (h[i * ns + j] + h[j * ns + i]));
    let evd = hm
        .self_adjoint_eigen(Side::Lower)
        .map_err(|_| rfswarm::Error::NoConvergence {
            method: "eigendecomposition of the cost Hessian".into(),
            iterations: 0,
            residual: f64::NAN,
        })?;
    let (v, s) = (evd.U(), evd.S().column_vector());
    let q = Mat::from_fn(ns, ns, |i, j| {
        0.5 * (0..ns)
            .map(|k| v[(i, k)] * s[k].max(0.0) * v[(j, k)])
            .sum::<f64>()
    });
    let a_s = Mat::from_fn(
        ns,
        ns,
        |i, j| if i / 6 == j / 6 { a[i % 6][j % 6] } else { 0.0 },
    );
    let b_s = Mat::from_fn(ns, 3 * n, |i, j| {
        if i / 6 == j / 3 { b[i % 6][j % 3] } else { 0.0 }
    });
    let r_s = Mat::from_fn(3 * n, 3 * n, |i, j| {
        if i / 3 == j / 3 {
            r[(i % 3) * 3 + j % 3]
        } else {
            0.0
        }
    });
    let lqr = LqrProblem::new(
        a_s.as_ref(),
        b_s.as_ref(),
        q.as_ref(),
        r_s.as_ref(),
        None,
        Time::Discrete,
    )?;

    // the centralized optimum sets the scales: ADMM's ρ relative to J_c/‖F_c‖², tolerances
    // relative to max |F_c|, γ relative to J_c / nnz(F_c)
    let central = sparse_lqr(&lqr, &[], None, &SparseLqrOptions::default())?;
    let f_c = &central.f_c;
    let entries: Vec<f64> = (0..f_c.nrows())
        .flat_map(|i| (0..f_c.ncols()).map(move |j| (i, j)))
        .map(|(i, j)| f_c[(i, j)])
        .collect();
    let nnz_c = entries.iter().filter(|v| **v != 0.0).count();
    let fmax = entries.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
    let fro2: f64 = entries.iter().map(|v| v * v).sum();
    // the γ path: weighted ℓ1 on agent blocks (3×6), warm-started, polished
    let opt = SparseLqrOptions {
        time: Time::Discrete,
        penalty: Penalty::WeightedL1,
        block: Some((3, 6)),
        rho: 10.0 * central.j_c / fro2,
        eps: 1e-4 * fmax,
        reweight_eps: 1e-3 * fmax,
        ..Default::default()
    };
    let scale = central.j_c / nnz_c as f64;
    let gammas: Vec<f64> = (0..8)
        .map(|k| scale * 10f64.powf(-6.0 + k as f64))
        .collect();
    let path = sparse_lqr(&lqr, &gammas, Some(f_c.as_ref()), &opt)?;
    println!("J_c = {:.6e}, nnz(F_c) = {nnz_c}", path.j_c);
    println!("       gamma   nnz  agent blocks   loss (J - J_c)/J_c   converged");
    for g in &path.gains {
        println!(
            "{:12.3e}  {:4}  {:12}   {:18.3e}   {}",
            g.gamma, g.nnz, g.nnz_blocks, g.loss, g.converged
        );
    }
    Ok(())
}
