//! Worst-case timing of the on-board path: one control cycle (12 in-neighbours) and one observer
//! scan at the capacity limits (100 components, 50 measurements; separated agents, and the dense
//! worst case — every pair inside every gate — with a work set of 400). Criterion's estimate, then
//! the maximum (and 99.9th percentile) over many timed runs, since flight software budgets the worst.
//! (The maximum on a shared, non-real-time machine includes OS preemption; the callgrind
//! instruction count of `benches/onboard_cycle.rs` is the repeatable measure.)
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
use criterion::{Criterion, criterion_group, criterion_main};
use std::hint::black_box;
use std::time::Instant;

use rfswarm::testing::onboard as setup;

fn max_over(runs: usize, mut f: impl FnMut()) -> (f64, f64, f64) {
    let mut t: Vec<f64> = (0..runs)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e6
        })
        .collect();
    t.sort_by(f64::total_cmp);
    (t[runs / 2], t[(runs * 999) / 1000], t[runs - 1])
}

fn bench(c: &mut Criterion) {
    let (ctl, st, av) = setup::controller();
    let own = [0.1, 0.2, -0.1, 0.0, 1e-3, 0.0];
    c.bench_function("onboard/control_12_neighbours", |b| {
        b.iter(|| black_box(ctl.control(black_box(17), &own, &st, &av).unwrap()))
    });
    let mut g = c.benchmark_group("onboard");
    g.sample_size(20);
    for (name, dense, work) in [
        ("scan_100x50_separated", false, 5151usize),
        ("scan_100x50_dense_w400", true, 400),
    ] {
        let (mut f, z, [w, m, p]) = setup::observer(dense, work);
        g.bench_function(name, |b| {
            b.iter(|| {
                f.set_intensity(&w, &m, &p).unwrap();
                black_box(f.step(&z).unwrap())
            })
        });
    }
    g.finish();
    // maxima over many runs
    let (med, p999, mx) = max_over(200_000, || {
        black_box(ctl.control(black_box(17), &own, &st, &av).unwrap());
    });
    println!(
        "control cycle (12 in-neighbours): median {med:.3} us, p99.9 {p999:.3} us, max {mx:.3} us over 200000 runs"
    );
    for (name, dense, work, runs) in [
        ("separated", false, 5151usize, 5000usize),
        ("dense, W = 400", true, 400, 300),
    ] {
        let (mut f, z, [w, m, p]) = setup::observer(dense, work);
        let (med, p999, mx) = max_over(runs, || {
            f.set_intensity(&w, &m, &p).unwrap();
            black_box(f.step(&z).unwrap());
        });
        println!(
            "observer scan 100 comps x 50 meas ({name}): median {med:.1} us, p99.9 {p999:.1} us, max {mx:.1} us over {runs} runs"
        );
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
