//! What tests, benches and examples share: a seeded generator and small fixtures. Not part of the
//! stable API.

use alloc::vec::Vec;

/// A seeded 64-bit linear congruential generator (Knuth's MMIX constants), uniform on [0, 1).
#[derive(Debug, Clone)]
pub struct Lcg(pub u64);

impl Lcg {
    /// The next value, uniform on [0, 1) with 53 random bits.
    #[allow(clippy::should_implement_trait)]
    pub fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 11) as f64) / ((1u64 << 53) as f64)
    }

    /// Standard normal by Box–Muller (one of the pair).
    pub fn normal(&mut self) -> f64 {
        let (u, v) = (self.next().max(1e-300), self.next());
        crate::math::sqrt(-2.0 * crate::math::ln(u))
            * crate::math::sin_cos(2.0 * core::f64::consts::PI * v).1
    }

    /// Uniform on {0, …, n − 1} (n ≥ 1).
    pub fn below(&mut self, n: usize) -> usize {
        ((self.next() * n as f64) as usize).min(n - 1)
    }

    /// Uniform on [−0.5, 0.5).
    pub fn centred(&mut self) -> f64 {
        self.next() - 0.5
    }

    /// Uniform on [lo, hi).
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.next()
    }

    /// `n` values uniform on [lo, hi).
    pub fn vec(&mut self, n: usize, lo: f64, hi: f64) -> Vec<f64> {
        (0..n).map(|_| self.uniform(lo, hi)).collect()
    }
}

/// `s·I` of size d×d, row-major.
pub fn eye(d: usize, s: f64) -> Vec<f64> {
    let mut m = alloc::vec![0.0; d * d];
    for k in 0..d {
        m[k * d + k] = s;
    }
    m
}

/// The d×d diagonal matrix of `v` (d = `v.len()`), row-major.
pub fn diag(v: &[f64]) -> Vec<f64> {
    let d = v.len();
    (0..d * d)
        .map(|k| if k % (d + 1) == 0 { v[k / d] } else { 0.0 })
        .collect()
}

/// The 6-state constant-velocity transition `[[I, dt·I], [0, I]]` (3-D position and velocity),
/// row-major.
pub fn cv_transition(dt: f64) -> Vec<f64> {
    let mut f = eye(6, 1.0);
    for a in 0..3 {
        f[a * 6 + a + 3] = dt;
    }
    f
}

/// The constant-velocity process noise of a unit step with acceleration intensity `q0`:
/// `q0·[[I/3, I/2], [I/2, I]]`, row-major.
pub fn cv_noise(q0: f64) -> Vec<f64> {
    let mut q = alloc::vec![0.0; 36];
    for a in 0..3 {
        q[a * 6 + a] = q0 / 3.0;
        q[a * 6 + a + 3] = q0 / 2.0;
        q[(a + 3) * 6 + a] = q0 / 2.0;
        q[(a + 3) * 6 + a + 3] = q0;
    }
    q
}

/// The 3×6 measurement matrix `[I 0]` that reads the position of a 6-state agent, row-major.
pub fn position_selection() -> Vec<f64> {
    let mut h = alloc::vec![0.0; 18];
    for a in 0..3 {
        h[a * 6 + a] = 1.0;
    }
    h
}

/// Fixtures of the on-board flight profile at its capacity limits (benches and examples).
#[allow(clippy::unwrap_used, missing_docs)]
pub mod onboard {
    use super::{Lcg, cv_transition, diag, position_selection};
    use alloc::vec;
    use alloc::vec::Vec;

    use crate::onboard::{AgentController, AgentPackage, FixedPhd, ObserverParams};

    /// An agent with 12 in-neighbours and a 240-step schedule.
    pub fn controller() -> (AgentController, Vec<[f64; 6]>, Vec<bool>) {
        let mut r = Lcg(3);
        let (n, t) = (12usize, 240usize);
        let pkg = AgentPackage {
            slot: 4,
            n_slots: n,
            dt: 10.0,
            u_max: Some(1e-3),
            neighbours: (0..n).collect(),
            gains: (0..n * 18).map(|_| r.centred() * 1e-3).collect(),
            u_nominal: (0..t * 3).map(|_| r.centred() * 1e-5).collect(),
            x_nominal: (0..t * n * 6).map(|_| r.centred()).collect(),
            formation: (0..(t + 1) * n * 3).map(|_| r.centred()).collect(),
            observer: params(100, 50, Some(0.999)),
        };
        let states = (0..n)
            .map(|_| core::array::from_fn(|_| r.centred()))
            .collect();
        (AgentController::new(&pkg), states, vec![true; n])
    }

    pub fn params(jmax: usize, mmax: usize, gate: Option<f64>) -> ObserverParams {
        ObserverParams {
            dim_x: 6,
            dim_z: 3,
            f: cv_transition(10.0),
            q: diag(&[1e-4, 1e-4, 1e-4, 1e-6, 1e-6, 1e-6]),
            h: position_selection(),
            r: diag(&[0.01; 3]),
            p_survival: 0.999,
            p_detection: 0.98,
            clutter_intensity: 1e-4,
            birth_weights: vec![0.02],
            birth_means: vec![0.0; 6],
            birth_covs: diag(&[1.0, 1.0, 1.0, 1e-4, 1e-4, 1e-4]),
            prune_threshold: 1e-5,
            merge_threshold: 4.0,
            max_components: jmax,
            max_measurements: mmax,
            gate_probability: gate,
            cphd: None,
        }
    }

    /// The observer at its capacity limits: 100 components, 50 measurements. `dense`: every
    /// component and measurement in one cluster (every pair inside every gate, the worst case of
    /// the merge), with a work set of `work` components; otherwise separated agents (the flight case).
    pub fn observer(dense: bool, work: usize) -> (FixedPhd, Vec<f64>, [Vec<f64>; 3]) {
        let mut r = Lcg(5);
        let o = params(100, 50, Some(0.999));
        let model = o.phd_model().unwrap();
        let mut f = FixedPhd::with_work_capacity(
            model,
            o.prune_threshold,
            o.merge_threshold,
            100,
            50,
            o.gate_probability,
            o.clutter_intensity,
            work,
        )
        .unwrap();
        let spread = if dense { 0.05 } else { 20.0 };
        let m: Vec<f64> = (0..100)
            .flat_map(|_| {
                let p: [f64; 6] =
                    core::array::from_fn(|k| if k < 3 { spread * r.centred() } else { 0.0 });
                p
            })
            .collect();
        let p: Vec<f64> = (0..100)
            .flat_map(|_| diag(&[0.01, 0.01, 0.01, 1e-6, 1e-6, 1e-6]))
            .collect();
        let w = vec![0.9; 100];
        f.set_intensity(&w, &m, &p).unwrap();
        let z: Vec<f64> = (0..50)
            .flat_map(|i| {
                let c: [f64; 3] = core::array::from_fn(|a| m[(2 * i) * 6 + a] + 0.05 * r.centred());
                c
            })
            .collect();
        (f, z, [w, m, p])
    }
}
