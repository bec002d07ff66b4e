//! Criterion bench of the RFS cost kernel: N = 12, 100, 300 components, 6-D, equal and general
#![allow(clippy::unwrap_used)]
//! covariances, value only and value + gradient + Hessian.
use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use rfswarm::testing::Lcg;
use rfswarm::{Derivatives, GaussianMixture, RfsCost};
use std::hint::black_box;

/// How a benchmarked call builds its cost.
type Build = fn(&GaussianMixture, &GaussianMixture) -> rfswarm::error::Result<RfsCost>;

fn mixture(rng: &mut Lcg, j: usize, equal: bool, spread: f64) -> GaussianMixture {
    let d = 6;
    let w = vec![1.0; j];
    let m: Vec<f64> = (0..j * d)
        .map(|_| spread * (2.0 * rng.next() - 1.0))
        .collect();
    let mut covs = Vec::with_capacity(j * d * d);
    for _ in 0..j {
        let s = if equal { 0.5 } else { 0.3 + 0.4 * rng.next() };
        for r in 0..d {
            for c in 0..d {
                covs.push(if r == c { s } else { 0.0 });
            }
        }
    }
    GaussianMixture::new(d, w, m, covs).unwrap()
}

fn bench(c: &mut Criterion) {
    let mut group = c.benchmark_group("rfs_cost");
    group.sample_size(20);
    for &n in &[12usize, 100, 300] {
        for &equal in &[true, false] {
            let mut rng = Lcg(42 + n as u64);
            let spread = (n as f64).cbrt() * 2.0;
            let f = mixture(&mut rng, n, equal, spread);
            let g = mixture(&mut rng, n, equal, spread);
            let label = if equal { "equal" } else { "general" };
            let nd = n * 6;
            let mut grad = vec![0.0; nd];
            let mut hess = vec![0.0; nd * nd];
            // the full call: factorizations + evaluation; and the one-shot call as `rfs_cost`
            // makes it, general covariance sums factored row by row inside the evaluation
            // instead of stored
            let builds: [(&str, Build); 2] = [
                ("full_hessian", |f, g| RfsCost::new(f, g, 1.0)),
                ("full_hessian_unfactored", |f, g| {
                    RfsCost::unfactored(f, g, 1.0, None)
                }),
            ];
            for (name, build) in builds {
                group.bench_with_input(
                    BenchmarkId::new(format!("{name}_{label}"), n),
                    &n,
                    |b, _| b.iter(|| hessian(&build(&f, &g).unwrap(), &f, &mut grad, &mut hess)),
                );
            }
            // prepared cost (what iLQR does per step): evaluation only
            let cost = RfsCost::new(&f, &g, 1.0).unwrap();
            group.bench_with_input(
                BenchmarkId::new(format!("prepared_value_{label}"), n),
                &n,
                |b, _| {
                    b.iter(|| {
                        cost.eval_into(black_box(f.means()), Derivatives::Value, &mut [], &mut [])
                            .unwrap()
                    })
                },
            );
            group.bench_with_input(
                BenchmarkId::new(format!("prepared_hessian_{label}"), n),
                &n,
                |b, _| b.iter(|| hessian(&cost, &f, &mut grad, &mut hess)),
            );
        }
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);

/// The cost's value, gradient and Hessian at f's means, into `grad` and `hess`.
fn hessian(cost: &RfsCost, f: &GaussianMixture, grad: &mut [f64], hess: &mut [f64]) -> f64 {
    cost.eval_into(black_box(f.means()), Derivatives::Hessian, grad, hess)
        .unwrap()
}
