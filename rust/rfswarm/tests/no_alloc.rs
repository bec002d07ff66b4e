//! Zero heap allocations on the on-board path after set-up: 1,000 control cycles, 1,000
//! observer scans and 1,000 scans of the cardinalized observer under a counting global allocator (this binary has no test harness, so nothing
//! else allocates while the counter is armed).
#![allow(clippy::unwrap_used, clippy::panic)]
// a counting global allocator is the one place this project needs `unsafe`
#![allow(unsafe_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use rfswarm::onboard::{
    AgentController, AgentPackage, FixedPhd, ObserverParams, read_package, write_package,
};

struct Counting;
static ARMED: AtomicBool = AtomicBool::new(false);
static COUNT: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if ARMED.load(Ordering::SeqCst) {
            COUNT.fetch_add(1, Ordering::SeqCst);
        }
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        if ARMED.load(Ordering::SeqCst) {
            COUNT.fetch_add(1, Ordering::SeqCst);
        }
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

use rfswarm::testing::{Lcg, cv_transition, diag, position_selection};

fn main() {
    // a 12-in-neighbour agent, 1000-step schedule, observer for 100 components / 50 measurements
    let n_slots = 12;
    let steps = 1000;
    let mut seed = Lcg(1);
    let mut rnd = move || seed.next() - 0.5;
    let pkg = AgentPackage {
        slot: 5,
        n_slots,
        dt: 10.0,
        u_max: Some(1e-3),
        neighbours: (0..n_slots).collect(),
        gains: (0..n_slots * 18).map(|_| rnd() * 1e-3).collect(),
        u_nominal: (0..steps * 3).map(|_| rnd() * 1e-5).collect(),
        x_nominal: (0..steps * n_slots * 6).map(|_| rnd()).collect(),
        formation: (0..(steps + 1) * n_slots * 3).map(|_| rnd()).collect(),
        observer: ObserverParams {
            dim_x: 6,
            dim_z: 3,
            f: cv_transition(1.0),
            q: diag(&[0.01, 0.01, 0.01, 0.1, 0.1, 0.1]),
            h: position_selection(),
            r: diag(&[1.0; 3]),
            p_survival: 0.99,
            p_detection: 0.95,
            clutter_intensity: 1e-5,
            birth_weights: vec![0.05; 2],
            birth_means: vec![0.0; 12],
            birth_covs: [
                diag(&[100.0, 100.0, 100.0, 4.0, 4.0, 4.0]),
                diag(&[50.0, 50.0, 50.0, 1.0, 1.0, 1.0]),
            ]
            .concat(),
            prune_threshold: 1e-5,
            merge_threshold: 4.0,
            max_components: 100,
            max_measurements: 50,
            gate_probability: Some(0.999),
            cphd: None,
        },
    };
    let bytes = write_package(&pkg);
    let pkg = read_package(&bytes).unwrap();
    let ctl = AgentController::new(&pkg);
    let mut obs = FixedPhd::from_params(&pkg.observer).unwrap();
    let mut cphd = FixedPhd::from_params(&pkg.observer)
        .unwrap()
        .with_cardinality(5.0, 120)
        .unwrap();
    // inputs prepared before arming
    let states: Vec<[f64; 6]> = (0..n_slots)
        .map(|_| core::array::from_fn(|_| rnd()))
        .collect();
    let avail: Vec<bool> = (0..n_slots).map(|i| i % 4 != 0).collect();
    let scans: Vec<Vec<f64>> = (0..1000)
        .map(|k| {
            let m = 20 + k % 31; // up to 50 measurements
            (0..m * 3).map(|i| (i % 7) as f64 * 3.0 + rnd()).collect()
        })
        .collect();
    let mut est = vec![0.0; 600 * 6];
    let own = [0.1, -0.2, 0.05, 0.0, 0.001, 0.0];

    ARMED.store(true, Ordering::SeqCst);
    let mut acc = 0.0;
    for k in 0..1000 {
        let u = ctl.control(k, &own, &states, &avail).unwrap();
        acc += u[0];
    }
    let mut comps = 0;
    for z in &scans {
        let rep = obs.step(z).unwrap();
        comps += rep.components;
        let n = obs.extract_into(&mut est).unwrap();
        acc += n as f64;
        acc += obs.evaluate(&[0.0; 6]).unwrap();
    }
    let mut card_comps = 0;
    for z in &scans {
        let rep = cphd.step(z).unwrap();
        card_comps += rep.components;
        let n = cphd.extract_into(&mut est).unwrap();
        acc += n as f64 + cphd.cardinality();
    }
    ARMED.store(false, Ordering::SeqCst);
    let count = COUNT.load(Ordering::SeqCst);
    println!(
        "allocations during 1000 control cycles, 1000 observer scans and 1000 cardinalized scans: {count} (checksum {acc:.3e}, {comps} + {card_comps} component-scans)"
    );
    assert!(
        card_comps > 1000,
        "the cardinalized observer did hold components"
    );
    if count != 0 {
        panic!("the on-board path allocated {count} times");
    }
    assert!(comps > 1000, "the observer did hold components");
}
