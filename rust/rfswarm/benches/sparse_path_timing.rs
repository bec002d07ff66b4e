//! Times the sparse-LQR γ path of `benches/bench_solvers.py`'s CW swarm from Rust alone, for
//! alternating A/B runs of two builds on a noisy machine:
//!
//!     cargo bench -p rfswarm --bench sparse_path_timing --no-run   # prints the executable
//!     cp <executable> /tmp/new   # and /tmp/old from the other commit
//!     for i in $(seq 3); do /tmp/old; /tmp/new; done
//!
//! Arguments: the number of agents (default 12: 72 states, 36 inputs), the number of γ values
//! (default 20) and of runs (default 1). The problem is the benchmark's: identical CW agents
//! (mean motion 0.00113 rad/s, zero-order hold at 10 s), `Q = L ⊗ I₆ + 10⁻² I` with `L` the
//! complete graph's Laplacian, `R = I`, `B2 = I`, default options, and γ = `J_c/(m n)` times
//! `logspace(−7, −2)`. Prints per run the time, the ADMM and polishing steps summed over the
//! path, the nnz of every gain and the last gain's J (to compare two builds' results too).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
use faer::Mat;
use rfswarm::sparse_lqr::{LqrProblem, SparseLqrOptions, Time, sparse_lqr};

fn arg(k: usize, default: usize) -> usize {
    std::env::args()
        .filter(|a| !a.starts_with("--"))
        .nth(k)
        .map(|s| s.parse().expect("arguments are positive integers"))
        .unwrap_or(default)
}

fn main() {
    let (agents, n_gammas, runs) = (arg(1, 12), arg(2, 20), arg(3, 1));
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
    let gammas: Vec<f64> = (0..n_gammas)
        .map(|k| {
            let e = -7.0 + 5.0 * k as f64 / (n_gammas.max(2) - 1) as f64;
            j_c / (m * n) as f64 * 10f64.powf(e)
        })
        .collect();
    let opt = SparseLqrOptions::default();
    for _ in 0..runs {
        let t = std::time::Instant::now();
        let path = sparse_lqr(&prob, &gammas, None, &opt).unwrap();
        let secs = t.elapsed().as_secs_f64();
        let nnz: Vec<usize> = path.gains.iter().map(|g| g.nnz).collect();
        let admm: usize = path.gains.iter().map(|g| g.iterations).sum();
        let polish: usize = path.gains.iter().map(|g| g.polish_iterations).sum();
        let j_last = path.gains.last().map_or(f64::NAN, |g| g.j);
        println!(
            "{secs:.3} s  ADMM steps {admm}  polishing steps {polish}  nnz {nnz:?}  J(last) {j_last:.12e}"
        );
    }
}
