//! Criterion bench of one GM-PHD scan (predict + gated update + prune/merge/cap) at N = 1000 and
//! N = 5000 targets: 6-state constant velocity, 3-D position measurements, p_d 0.98, p_s 0.99,
//! 10 clutter points per scan, gate probability 0.9999, one posterior component per target and
//! 100 birth components. Also the same scan without gating, at N = 1000, and the cardinalized
//! filter's scan (GM-CPHD, max_cardinality = 2N + 50) beside the PHD's at N = 100 and 1000.
#![allow(clippy::unwrap_used)]
use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use rfswarm::testing::{Lcg, cv_noise, cv_transition, diag, position_selection};
use rfswarm::{Clutter, GaussianMixture, GmCphdFilter, GmPhdFilter, PhdModel};
use std::hint::black_box;

fn setup(n: usize, gate: Option<f64>) -> (GmPhdFilter, Vec<f64>) {
    let mut rng = Lcg(42);
    let (f, q, h) = (cv_transition(1.0), cv_noise(0.1), position_selection());
    let r = diag(&[1.0; 3]);
    let p0 = diag(&[4.0, 4.0, 4.0, 1.0, 1.0, 1.0]);
    let pos = |rng: &mut Lcg| -> Vec<f64> {
        (0..6)
            .map(|k| {
                if k < 3 {
                    2000.0 * rng.next() - 1000.0
                } else {
                    rng.normal()
                }
            })
            .collect()
    };
    let nb = 100;
    let bm: Vec<f64> = (0..nb).flat_map(|_| pos(&mut rng)).collect();
    let birth = GaussianMixture::new(
        6,
        vec![0.01; nb],
        bm,
        (0..nb)
            .flat_map(|_| diag(&[100.0, 100.0, 100.0, 4.0, 4.0, 4.0]))
            .collect(),
    )
    .unwrap();
    let model = PhdModel::new(6, 3, f.clone(), q, h, r, 0.99, 0.98, birth, vec![]).unwrap();
    let x: Vec<f64> = (0..n).flat_map(|_| pos(&mut rng)).collect();
    let init = GaussianMixture::new(
        6,
        vec![1.0; n],
        x.clone(),
        (0..n).flat_map(|_| p0.clone()).collect(),
    )
    .unwrap();
    let filt = GmPhdFilter::new(model, 1e-5, 4.0, 2 * n + 200, gate, Some(init)).unwrap();
    // measurements of the predicted truth, 98% detected, plus 10 clutter points
    let mut z = Vec::new();
    for i in 0..n {
        if rng.next() < 0.98 {
            for a in 0..3 {
                z.push(x[i * 6 + a] + x[i * 6 + a + 3] + rng.normal());
            }
        }
    }
    for _ in 0..10 {
        for _ in 0..3 {
            z.push(2200.0 * rng.next() - 1100.0);
        }
    }
    (filt, z)
}

fn bench(c: &mut Criterion) {
    let mut group = c.benchmark_group("phd_scan");
    group.sample_size(10);
    let kappa = Clutter::Constant(10.0 / 2200f64.powi(3));
    for &(n, gate) in &[
        (1000usize, Some(0.9999)),
        (5000, Some(0.9999)),
        (1000, None),
    ] {
        let (filt, z) = setup(n, gate);
        let name = if gate.is_some() { "gated" } else { "no_gate" };
        group.bench_with_input(BenchmarkId::new(name, n), &n, |b, _| {
            b.iter(|| {
                let mut f = filt.clone();
                f.step(black_box(&z), kappa).unwrap();
                black_box(f.cardinality())
            })
        });
    }
    group.finish();
    // the CPHD against the PHD on the same scans (10 clutter points per scan: clutter_rate 10)
    let mut group = c.benchmark_group("cphd_scan");
    group.sample_size(10);
    for &n in &[100usize, 1000] {
        let (filt, z) = setup(n, Some(0.9999));
        let cphd = GmCphdFilter::new(
            filt.model().clone(),
            10.0,
            2 * n + 50,
            1e-5,
            4.0,
            2 * n + 200,
            Some(0.9999),
            Some(filt.intensity().clone()),
            None,
        )
        .unwrap();
        group.bench_with_input(BenchmarkId::new("phd", n), &n, |b, _| {
            b.iter(|| {
                let mut f = filt.clone();
                f.step(black_box(&z), kappa).unwrap();
                black_box(f.cardinality())
            })
        });
        group.bench_with_input(BenchmarkId::new("cphd", n), &n, |b, _| {
            b.iter(|| {
                let mut f = cphd.clone();
                f.step(black_box(&z), kappa).unwrap();
                black_box(f.cardinality())
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
