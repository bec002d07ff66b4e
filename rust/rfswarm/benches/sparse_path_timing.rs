//! Times the sparse-LQR γ path of `benches/bench_solvers.py`'s CW swarm (or, with `--mass-spring`,
//! Lin et al.'s mass–spring path of `benches/mass_spring.py`) from Rust alone, by both methods side
//! by side, and for alternating A/B runs of two builds on a noisy machine:
//!
//!     cargo bench -p rfswarm --bench sparse_path_timing --no-run   # prints the executable
//!     cp <executable> /tmp/new   # and /tmp/old from the other commit
//!     for i in $(seq 3); do /tmp/old; /tmp/new; done
//!
//! Arguments: the number of agents (default 12: 72 states, 36 inputs), the number of γ values
//! (default 20) and of runs (default 1). The problem is the benchmark's: identical CW agents
//! (mean motion 0.00113 rad/s, zero-order hold at 10 s), `Q = L ⊗ I₆ + 10⁻² I` with `L` the
//! complete graph's Laplacian, `R = I`, `B2 = I`, default options, and γ = `J_c/(m n)` times
//! `logspace(−7, −2)`. The mass–spring path: N masses (the first argument, default 50), continuous
//! time, `Q = I`, `R = 10 I`, B2 = B, weighted ℓ1, γ log-spaced from 1e-4 to 1e-1 (default 50
//! values). Prints per run and method the time, the iterations and polishing steps summed over
//! the path, the nnz of every gain and the largest relative difference of J between the methods.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
use faer::Mat;
use rfswarm::sparse_lqr::{LqrProblem, Method, SparseLqrOptions, Time, sparse_lqr};

fn arg(k: usize, default: usize) -> usize {
    std::env::args()
        .filter(|a| !a.starts_with("--"))
        .nth(k)
        .map(|s| s.parse().expect("arguments are positive integers"))
        .unwrap_or(default)
}

fn cw(agents: usize, n_gammas: usize) -> (LqrProblem, Vec<f64>) {
    let (a1, b1) = rfswarm::cw_discrete(0.00113, 10.0).unwrap();
    let (n, m) = (6 * agents, 3 * agents);
    let a = Mat::from_fn(n, n, |i, j| {
        if i / 6 == j / 6 {
            a1[i % 6][j % 6]
        } else {
            0.0
        }
    });
    let b = Mat::from_fn(n, m, |i, j| {
        if i / 6 == j / 3 {
            b1[i % 6][j % 3]
        } else {
            0.0
        }
    });
    let q = Mat::from_fn(n, n, |i, j| {
        let lap = if i / 6 == j / 6 {
            agents as f64 - 1.0
        } else {
            -1.0
        };
        (if i % 6 == j % 6 { lap } else { 0.0 }) + if i == j { 1e-2 } else { 0.0 }
    });
    let r = Mat::<f64>::identity(m, m);
    let prob = LqrProblem::new(
        a.as_ref(),
        b.as_ref(),
        q.as_ref(),
        r.as_ref(),
        None,
        Time::Discrete,
    )
    .unwrap();
    let j_c = prob
        .cost(prob.optimal_gain().unwrap().as_ref())
        .unwrap()
        .unwrap();
    let gammas = (0..n_gammas)
        .map(|k| {
            let e = -7.0 + 5.0 * k as f64 / (n_gammas.max(2) - 1) as f64;
            j_c / (m * n) as f64 * 10f64.powf(e)
        })
        .collect();
    (prob, gammas)
}

fn mass_spring(masses: usize, n_gammas: usize) -> (LqrProblem, Vec<f64>) {
    let nm = masses;
    let a = Mat::from_fn(2 * nm, 2 * nm, |i, j| {
        if i < nm {
            if j == i + nm { 1.0 } else { 0.0 }
        } else {
            let r = i - nm;
            if j == r {
                -2.0
            } else if j + 1 == r || j == r + 1 {
                1.0
            } else {
                0.0
            }
        }
    });
    let b = Mat::from_fn(2 * nm, nm, |i, j| if i == j + nm { 1.0 } else { 0.0 });
    let q = Mat::<f64>::identity(2 * nm, 2 * nm);
    let r = Mat::<f64>::identity(nm, nm) * 10.0;
    let prob = LqrProblem::new(
        a.as_ref(),
        b.as_ref(),
        q.as_ref(),
        r.as_ref(),
        Some(b.as_ref()),
        Time::Continuous,
    )
    .unwrap();
    let gammas = (0..n_gammas)
        .map(|k| 10f64.powf(-4.0 + 3.0 * k as f64 / (n_gammas.max(2) - 1) as f64))
        .collect();
    (prob, gammas)
}

fn main() {
    let ms = std::env::args().any(|a| a == "--mass-spring");
    let (size, n_gammas, runs) = if ms {
        (arg(1, 50), arg(2, 50), arg(3, 1))
    } else {
        (arg(1, 12), arg(2, 20), arg(3, 1))
    };
    let (prob, gammas) = if ms {
        mass_spring(size, n_gammas)
    } else {
        cw(size, n_gammas)
    };
    for _ in 0..runs {
        let mut js = Vec::new();
        for method in [Method::Admm, Method::Newton] {
            let opt = SparseLqrOptions {
                method,
                penalty: if std::env::args().any(|a| a == "--l1") {
                    rfswarm::sparse_lqr::Penalty::L1
                } else {
                    rfswarm::sparse_lqr::Penalty::WeightedL1
                },
                tol: std::env::var("NEWTON_TOL")
                    .ok()
                    .and_then(|v| v.parse().ok())
                    .unwrap_or(1e-6),
                polish: std::env::var("NO_POLISH").is_err(),
                ..SparseLqrOptions::default()
            };
            let t = std::time::Instant::now();
            let path = sparse_lqr(&prob, &gammas, None, &opt).unwrap();
            let secs = t.elapsed().as_secs_f64();
            let nnz: Vec<usize> = path.gains.iter().map(|g| g.nnz).collect();
            let its: usize = path.gains.iter().map(|g| g.iterations).sum();
            let polish: usize = path.gains.iter().map(|g| g.polish_iterations).sum();
            let conv = path.gains.iter().filter(|g| g.converged).count();
            println!(
                "{method:?}: {secs:.3} s  steps {its}  polishing steps {polish}  converged {conv}/{}  nnz {nnz:?}",
                path.gains.len()
            );
            js.push(path.gains.iter().map(|g| g.j).collect::<Vec<_>>());
        }
        let worst = js[0]
            .iter()
            .zip(&js[1])
            .map(|(a, b)| ((a - b) / a).abs())
            .fold(0.0, f64::max);
        println!("largest relative difference of J: {worst:.2e}");
    }
}
