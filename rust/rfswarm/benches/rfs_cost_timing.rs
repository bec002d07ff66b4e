//! Times the one-shot RFS cost as `rfswarm.rfs_cost` makes it (`RfsCost::unfactored` with `⟨g, g⟩`
//! given, then one evaluation), for alternating A/B runs of two builds on a noisy machine:
//!
//!     cargo bench -p rfswarm --bench rfs_cost_timing --no-run   # prints the executable
//!     cp <executable> /tmp/new   # and /tmp/old from the other commit
//!     for i in $(seq 10); do /tmp/old 100 2 1; /tmp/new 100 2 1; done
//!
//! Arguments: N (components of f and of g, default 100), the derivative order (0, 1, 2; default
//! 2), seconds per run (default 5), and `equal` for equal covariances (default general: A Aᵀ +
//! 0.3 I with A uniform in [−0.5, 0.5], as in `benches/bench_rfs_cost.py`). 6-D; means uniform in
//! [−3, 3]; α = 0.5. Prints the mean time per call over the run. Set `RAYON_NUM_THREADS=1` for
//! the single-threaded kernel.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
use rfswarm::testing::Lcg;
use rfswarm::{Derivatives, GaussianMixture, RfsCost};
use std::hint::black_box;

fn mixture(rng: &mut Lcg, j: usize, equal: bool) -> GaussianMixture {
    const D: usize = 6;
    let w = vec![1.0; j];
    let m: Vec<f64> = (0..j * D).map(|_| 6.0 * rng.next() - 3.0).collect();
    let mut covs = Vec::with_capacity(j * D * D);
    for _ in 0..j {
        let a: Vec<f64> = (0..D * D).map(|_| rng.next() - 0.5).collect();
        for r in 0..D {
            for c in 0..D {
                covs.push(if equal {
                    if r == c { 0.5 } else { 0.0 }
                } else {
                    let aat: f64 = (0..D).map(|k| a[r * D + k] * a[c * D + k]).sum();
                    aat + if r == c { 0.3 } else { 0.0 }
                });
            }
        }
    }
    GaussianMixture::new(D, w, m, covs).unwrap()
}

fn main() {
    // (cargo bench passes `--bench`; only the positional arguments count)
    let args: Vec<String> = std::env::args().filter(|a| !a.starts_with("--")).collect();
    let n: usize = args.get(1).map_or(100, |s| s.parse().expect("N"));
    let deriv = match args.get(2).map(String::as_str) {
        Some("0") => Derivatives::Value,
        Some("1") => Derivatives::Gradient,
        None | Some("2") => Derivatives::Hessian,
        Some(other) => panic!("derivative order {other}: expected 0, 1 or 2"),
    };
    let secs: f64 = args.get(3).map_or(5.0, |s| s.parse().expect("seconds"));
    let equal = args.get(4).is_some_and(|s| s == "equal");
    let mut rng = Lcg(7);
    let f = mixture(&mut rng, n, equal);
    let g = mixture(&mut rng, n, equal);
    let gg = rfswarm::distance::self_inner(&g).unwrap();
    let mut grad = vec![0.0; n * 6];
    let mut hess = vec![0.0; n * 6 * n * 6];
    let start = std::time::Instant::now();
    let mut calls = 0_u32;
    while start.elapsed().as_secs_f64() < secs || calls == 0 {
        let cost = RfsCost::unfactored(&f, &g, 0.5, Some(gg)).unwrap();
        black_box(
            cost.eval_into(black_box(f.means()), deriv, &mut grad, &mut hess)
                .unwrap(),
        );
        calls += 1;
    }
    let ms = start.elapsed().as_secs_f64() / f64::from(calls) * 1e3;
    println!("{ms:.4}");
}
