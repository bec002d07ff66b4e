use super::*;
use crate::phd::{Clutter, GmCphdFilter, GmPhdFilter};
use crate::testing::{Lcg, cv_noise, cv_transition, diag, position_selection};
use alloc::vec;
use alloc::vec::Vec;

/// 6-state CV model, 3-D position measurements, one birth component.
pub(crate) fn cv_params(
    max_components: usize,
    max_measurements: usize,
    gate: Option<f64>,
) -> ObserverParams {
    ObserverParams {
        dim_x: 6,
        dim_z: 3,
        f: cv_transition(1.0),
        q: cv_noise(0.1),
        h: position_selection(),
        r: diag(&[1.0; 3]),
        p_survival: 0.99,
        p_detection: 0.9,
        clutter_intensity: 1e-4,
        birth_weights: vec![0.05],
        birth_means: vec![0.0; 6],
        birth_covs: diag(&[100.0, 100.0, 100.0, 4.0, 4.0, 4.0]),
        prune_threshold: 1e-5,
        merge_threshold: 4.0,
        max_components,
        max_measurements,
        gate_probability: gate,
        cphd: None,
    }
}

pub(crate) fn sample_package(n_slots: usize, slot: usize, steps: usize, seed: u64) -> AgentPackage {
    let mut rng = Lcg(seed);
    let mut neighbours: Vec<usize> = (0..n_slots)
        .filter(|&j| j == slot || rng.next() < 0.4)
        .collect();
    neighbours.dedup();
    let n_in = neighbours.len();
    AgentPackage {
        slot,
        n_slots,
        dt: 10.0,
        u_max: None,
        neighbours,
        gains: (0..n_in * 18).map(|_| rng.normal() * 1e-3).collect(),
        u_nominal: (0..steps * 3).map(|_| rng.normal() * 1e-5).collect(),
        x_nominal: (0..steps * n_in * 6).map(|_| rng.normal()).collect(),
        formation: (0..(steps + 1) * n_slots * 3)
            .map(|_| rng.normal() * 5.0)
            .collect(),
        observer: cv_params(20, 30, Some(0.999)),
    }
}

#[test]
fn package_round_trip_and_every_corruption_is_an_error() {
    let p = sample_package(12, 3, 40, 1);
    let bytes = write_package(&p);
    assert_eq!(read_package(&bytes).unwrap(), p);
    // magic, version, size, checksum
    let mut b = bytes.clone();
    b[0] ^= 1;
    assert_eq!(read_package(&b), Err(Fault::PackageMagic));
    let mut b = bytes.clone();
    b[8] = 3;
    assert_eq!(read_package(&b), Err(Fault::PackageVersion));
    // a version-1 body read as version 2 lacks the cardinality fields
    let mut b = bytes.clone();
    b[8] = 2;
    assert!(read_package(&b).is_err());
    assert_eq!(
        read_package(&bytes[..bytes.len() - 1]),
        Err(Fault::PackageSize)
    );
    let mut b = bytes.clone();
    b[100] ^= 0x40;
    assert_eq!(read_package(&b), Err(Fault::PackageChecksum));
    // a NaN with a correct checksum is still refused
    let mut q = p.clone();
    q.gains[5] = f64::NAN;
    assert_eq!(read_package(&write_package(&q)), Err(Fault::NonFinite));
    let mut q = p.clone();
    q.observer.p_detection = 1.5;
    assert_eq!(read_package(&write_package(&q)), Err(Fault::PackageInvalid));
    let mut q = p.clone();
    q.neighbours = vec![0, 0, 3];
    q.gains.truncate(3 * 18);
    q.x_nominal.truncate(40 * 3 * 6);
    assert_eq!(read_package(&write_package(&q)), Err(Fault::PackageInvalid));
}

#[test]
fn cardinalized_package_round_trips_and_builds_the_cphd_observer() {
    let mut p = sample_package(12, 3, 40, 1);
    assert_eq!(
        write_package(&p)[8],
        1,
        "a PHD observer's package stays version 1"
    );
    p.observer.cphd = Some(CphdParams {
        clutter_rate: 4.0,
        max_cardinality: 40,
    });
    let bytes = write_package(&p);
    assert_eq!(bytes[8], 2);
    assert_eq!(read_package(&bytes).unwrap(), p);
    let obs = FixedPhd::from_params(&p.observer).unwrap();
    assert!(obs.is_cardinalized());
    assert_eq!(obs.cardinality_distribution().unwrap().len(), 41);
    for (rate, nmax, kappa, field) in [
        (0.0, 40, 1e-4, "observer.clutter_rate"),
        (4.0, 0, 1e-4, "observer.max_cardinality"),
        (4.0, 40, 0.0, "observer.clutter_intensity"),
    ] {
        let mut q = p.clone();
        q.observer.cphd = Some(CphdParams {
            clutter_rate: rate,
            max_cardinality: nmax,
        });
        q.observer.clutter_intensity = kappa;
        let e = check_package(&write_package(&q)).unwrap_err();
        assert_eq!((e.fault, e.field), (Fault::PackageInvalid, field));
    }
}

#[test]
fn package_checks_name_the_field() {
    let p = sample_package(6, 2, 10, 3);
    let refuse = |q: &AgentPackage, field: &str| {
        let e = check_package(&write_package(q)).unwrap_err();
        assert_eq!(e.field, field, "{e}");
        assert_eq!(read_package(&write_package(q)), Err(e.fault));
        assert!(e.to_string().contains(field), "{e}");
    };
    let mut q = p.clone();
    q.observer.r = diag(&[-1.0; 3]);
    refuse(&q, "observer.R");
    let mut q = p.clone();
    q.observer.q[0] = -1.0;
    refuse(&q, "observer.Q");
    let mut q = p.clone();
    q.observer.birth_covs[1] = 0.5;
    refuse(&q, "observer.birth_covs");
    let mut q = p.clone();
    q.observer.max_measurements = 0;
    refuse(&q, "observer.max_measurements");
    let mut q = p.clone();
    q.observer.p_survival = -0.1;
    refuse(&q, "observer.p_survival");
    let mut q = p.clone();
    q.dt = 0.0;
    refuse(&q, "dt");
    let mut q = p.clone();
    q.gains[0] = f64::INFINITY;
    refuse(&q, "gains");
    let mut b = write_package(&p);
    b.truncate(b.len() - 10);
    assert_eq!(check_package(&b).unwrap_err().fault, Fault::PackageSize);
}

#[test]
fn package_reader_never_panics_on_arbitrary_bytes() {
    let good = write_package(&sample_package(6, 2, 10, 2));
    let mut rng = Lcg(99);
    for trial in 0..20_000 {
        let mut b = good.clone();
        match trial % 4 {
            0 => {
                // random bit flips, checksum repaired half of the time (reaches the body checks)
                for _ in 0..1 + rng.below(4) {
                    let i = rng.below(b.len());
                    b[i] ^= 1 << rng.below(8);
                }
                if trial % 8 == 0 {
                    let n = b.len();
                    let crc = crc32(&b[..n - 4]);
                    b[n - 4..].copy_from_slice(&crc.to_le_bytes());
                }
            }
            1 => b.truncate(rng.below(good.len())),
            2 => {
                // a random size field with a repaired checksum
                let i = HEADER_LEN + 4 * rng.below(4);
                let v = (rng.next() * u32::MAX as f64) as u32;
                b[i..i + 4].copy_from_slice(&v.to_le_bytes());
                let n = b.len();
                let crc = crc32(&b[..n - 4]);
                b[n - 4..].copy_from_slice(&crc.to_le_bytes());
            }
            _ => {
                let n = rng.below(400);
                b = (0..n).map(|_| (rng.next() * 256.0) as u8).collect();
                if n >= 16 && trial % 3 == 0 {
                    b[..8].copy_from_slice(&MAGIC);
                    b[8] = 1;
                    b[9] = 0;
                    b[12..16].copy_from_slice(&(n as u32).to_le_bytes());
                }
            }
        }
        let r = read_package(&b);
        if b == good {
            assert!(r.is_ok());
        } else if let Ok(p) = r {
            // a mutation that still parses is a valid package: it survives a round trip
            assert_eq!(read_package(&write_package(&p)), Ok(p));
        }
    }
}

#[test]
fn controller_matches_the_dense_law() {
    let p = sample_package(12, 4, 30, 3);
    let c = AgentController::new(&p);
    let mut rng = Lcg(5);
    let n_in = p.neighbours.len();
    for k in [0usize, 7, 29] {
        let own: [f64; 6] = core::array::from_fn(|_| rng.normal());
        let states: Vec<[f64; 6]> = (0..n_in)
            .map(|_| core::array::from_fn(|_| rng.normal()))
            .collect();
        let avail: Vec<bool> = (0..n_in).map(|i| i % 3 != 1).collect();
        let u = c.control(k, &own, &states, &avail).unwrap();
        let mut want = [
            p.u_nominal[3 * k],
            p.u_nominal[3 * k + 1],
            p.u_nominal[3 * k + 2],
        ];
        for (i, &j) in p.neighbours.iter().enumerate() {
            let x = if j == p.slot {
                own
            } else if avail[i] {
                states[i]
            } else {
                continue;
            };
            for r in 0..3 {
                for cc in 0..6 {
                    want[r] -= p.gains[i * 18 + r * 6 + cc]
                        * (x[cc] - p.x_nominal[(k * n_in + i) * 6 + cc]);
                }
            }
        }
        for r in 0..3 {
            assert!((u[r] - want[r]).abs() <= 1e-15 * (1.0 + want[r].abs()));
        }
    }
    assert_eq!(
        c.control(30, &[0.0; 6], &vec![[0.0; 6]; n_in], &vec![true; n_in]),
        Err(Fault::StepOutOfRange)
    );
    assert_eq!(c.control(0, &[0.0; 6], &[], &[]), Err(Fault::Shape));
    assert_eq!(
        c.control(0, &[f64::NAN; 6], &vec![[0.0; 6]; n_in], &vec![true; n_in]),
        Err(Fault::NonFinite)
    );
    // thrust limit
    let mut q = p.clone();
    q.u_max = Some(1e-7);
    let c = AgentController::new(&q);
    let u = c
        .control(3, &[100.0; 6], &vec![[50.0; 6]; n_in], &vec![true; n_in])
        .unwrap();
    assert!(u.iter().all(|v| v.abs() <= 1e-7));
}

#[test]
fn swarm_execution_equals_every_agents_controller() {
    // the swarm gain whose row blocks are the packages' gains: each agent's row of
    // `agent_controls` is its controller's control bit for bit (every neighbour available)
    let (n, steps, k) = (6usize, 4usize, 2usize);
    let pkgs: Vec<AgentPackage> = (0..n)
        .map(|s| sample_package(n, s, steps, 20 + s as u64))
        .collect();
    let mut f = vec![0.0; 3 * n * 6 * n];
    let mut xbar = vec![0.0; 6 * n];
    let mut ubar = vec![0.0; 3 * n];
    for (s, p) in pkgs.iter().enumerate() {
        for (i, &j) in p.neighbours.iter().enumerate() {
            for r in 0..3 {
                for c in 0..6 {
                    f[(3 * s + r) * 6 * n + 6 * j + c] = p.gains[i * 18 + r * 6 + c];
                }
            }
        }
        ubar[3 * s..3 * s + 3].copy_from_slice(&p.u_nominal[3 * k..3 * k + 3]);
    }
    // one nominal per slot: the packages' nominal states of slot j must agree, so take slot
    // j's own package's record of itself and write it into every package that reads j
    let mut pkgs = pkgs;
    for j in 0..n {
        let pj = &pkgs[j];
        let ij = pj.neighbours.iter().position(|&v| v == j).unwrap();
        let n_in = pj.neighbours.len();
        xbar[6 * j..6 * j + 6]
            .copy_from_slice(&pj.x_nominal[(k * n_in + ij) * 6..(k * n_in + ij + 1) * 6]);
    }
    for p in pkgs.iter_mut() {
        let n_in = p.neighbours.len();
        for (i, &j) in p.neighbours.clone().iter().enumerate() {
            p.x_nominal[(k * n_in + i) * 6..(k * n_in + i + 1) * 6]
                .copy_from_slice(&xbar[6 * j..6 * j + 6]);
        }
    }
    let mut rng = Lcg(9);
    let x: Vec<f64> = (0..6 * n).map(|_| rng.normal()).collect();
    let u = crate::onboard::agent_controls(&f, 3, 6, &x, &xbar, &ubar).unwrap();
    for (s, p) in pkgs.iter().enumerate() {
        let c = AgentController::new(p);
        let states: Vec<[f64; 6]> = p
            .neighbours
            .iter()
            .map(|&j| core::array::from_fn(|q| x[6 * j + q]))
            .collect();
        let own: [f64; 6] = core::array::from_fn(|q| x[6 * s + q]);
        let want = c
            .control(k, &own, &states, &vec![true; states.len()])
            .unwrap();
        for r in 0..3 {
            assert_eq!(
                u[3 * s + r].to_bits(),
                want[r].to_bits(),
                "agent {s} axis {r}"
            );
        }
    }
    // one agent's rows alone give that agent's control
    let s = 3;
    let rows = &f[3 * s * 6 * n..3 * (s + 1) * 6 * n];
    let one =
        crate::onboard::agent_controls(rows, 3, 6, &x, &xbar, &ubar[3 * s..3 * s + 3]).unwrap();
    assert_eq!(one, u[3 * s..3 * s + 3].to_vec());
    // shapes and non-finite input are errors
    assert!(crate::onboard::agent_controls(&f[1..], 3, 6, &x, &xbar, &ubar).is_err());
    assert!(crate::onboard::agent_controls(&f, 3, 6, &x[1..], &xbar, &ubar).is_err());
    let mut bad = f.clone();
    bad[4] = f64::NAN;
    assert!(crate::onboard::agent_controls(&bad, 3, 6, &x, &xbar, &ubar).is_err());
    // a non-finite state reaches exactly the agents that read it
    let mut xn = x.clone();
    xn[6 * 2] = f64::NAN;
    let un = crate::onboard::agent_controls(&f, 3, 6, &xn, &xbar, &ubar).unwrap();
    for (s, p) in pkgs.iter().enumerate() {
        let reads = p.neighbours.contains(&2);
        assert_eq!(un[3 * s].is_nan(), reads, "agent {s}");
    }
}

fn scenario(rng: &mut Lcg, n_targets: usize, scans: usize) -> Vec<Vec<f64>> {
    let mut x: Vec<[f64; 6]> = (0..n_targets)
        .map(|_| {
            core::array::from_fn(|k| {
                if k < 3 {
                    rng.normal() * 5.0
                } else {
                    0.3 * rng.normal()
                }
            })
        })
        .collect();
    let mut out = Vec::new();
    for _ in 0..scans {
        let mut z = Vec::new();
        for t in x.iter_mut() {
            for a in 0..3 {
                t[a] += t[a + 3];
            }
            if rng.next() < 0.9 {
                for a in 0..3 {
                    z.push(t[a] + rng.normal());
                }
            }
        }
        for _ in 0..rng.below(6) {
            for _ in 0..3 {
                z.push(rng.next() * 200.0 - 100.0);
            }
        }
        out.push(z);
    }
    out
}

fn general(o: &ObserverParams) -> GmPhdFilter {
    let model = o.phd_model().unwrap();
    GmPhdFilter::new(
        model,
        o.prune_threshold,
        o.merge_threshold,
        o.max_components,
        o.gate_probability,
        None,
    )
    .unwrap()
}

#[test]
fn fixed_observer_equals_the_general_filter_below_capacity() {
    for (seed, gate) in [(1u64, Some(0.999)), (2, None), (3, Some(0.99))] {
        let mut rng = Lcg(seed);
        let o = cv_params(60, 40, gate);
        let mut fixed = FixedPhd::from_params(&o).unwrap();
        let mut general_filter = general(&o);
        for (k, z) in scenario(&mut rng, 8, 25).iter().enumerate() {
            let rep = fixed.step(z).unwrap();
            general_filter
                .step(z, Clutter::Constant(o.clutter_intensity))
                .unwrap();
            let g = general_filter.intensity();
            assert_eq!(rep.capacity_dropped, 0);
            assert_eq!(fixed.n_components(), g.n_components(), "scan {k}");
            let close = |a: &[f64], b: &[f64]| {
                a.iter()
                    .zip(b)
                    .all(|(x, y)| (x - y).abs() <= 1e-12 * (1.0 + y.abs()))
            };
            assert!(close(fixed.weights(), g.weights()), "weights, scan {k}");
            assert!(close(fixed.means(), g.means()), "means, scan {k}");
            assert!(close(fixed.covs(), g.covs()), "covs, scan {k}");
            assert!(
                (rep.pruned_weight - general_filter.pruned_weight()).abs()
                    <= 1e-12 * (1.0 + general_filter.pruned_weight())
            );
            let mut est = vec![0.0; 6 * 200];
            let n = fixed.extract_into(&mut est).unwrap();
            assert_eq!(&est[..6 * n], &general_filter.extract()[..]);
        }
        assert!(fixed.cardinality() > 4.0, "the filter tracks the targets");
    }
}

#[test]
fn cardinalized_fixed_observer_equals_the_general_cphd_filter() {
    for (seed, gate) in [(4u64, Some(0.999)), (5, None)] {
        let mut rng = Lcg(seed);
        let o = cv_params(60, 40, gate);
        let (lambda, nmax) = (3.0, 30);
        let mut fixed = FixedPhd::from_params(&o)
            .unwrap()
            .with_cardinality(lambda, nmax)
            .unwrap();
        let mut general_filter = GmCphdFilter::new(
            o.phd_model().unwrap(),
            lambda,
            nmax,
            o.prune_threshold,
            o.merge_threshold,
            o.max_components,
            o.gate_probability,
            None,
            None,
        )
        .unwrap();
        let close = |a: &[f64], b: &[f64]| {
            a.len() == b.len()
                && a.iter()
                    .zip(b)
                    .all(|(x, y)| (x - y).abs() <= 1e-10 * (1.0 + y.abs()))
        };
        for (k, z) in scenario(&mut rng, 8, 25).iter().enumerate() {
            let rep = fixed.step(z).unwrap();
            general_filter
                .step(z, Clutter::Constant(o.clutter_intensity))
                .unwrap();
            let g = general_filter.intensity();
            assert_eq!(rep.capacity_dropped, 0);
            assert_eq!(fixed.n_components(), g.n_components(), "scan {k}");
            assert!(close(fixed.weights(), g.weights()), "weights, scan {k}");
            assert!(close(fixed.means(), g.means()), "means, scan {k}");
            assert!(close(fixed.covs(), g.covs()), "covs, scan {k}");
            let pf = fixed.cardinality_distribution().unwrap();
            assert!(
                close(pf, general_filter.cardinality_distribution()),
                "cardinality, scan {k}"
            );
            assert_eq!(fixed.cardinality_map(), general_filter.cardinality_map());
            let mut est = vec![0.0; 6 * 200];
            let n = fixed.extract_into(&mut est).unwrap();
            assert_eq!(&est[..6 * n], &general_filter.extract()[..], "scan {k}");
        }
        assert!(
            fixed.cardinality_map() >= 5,
            "the filter tracks the targets"
        );
    }
    // refusals
    let o = cv_params(10, 10, None);
    assert!(
        FixedPhd::from_params(&o)
            .unwrap()
            .with_cardinality(0.0, 5)
            .is_err()
    );
    assert!(
        FixedPhd::from_params(&o)
            .unwrap()
            .with_cardinality(1.0, 0)
            .is_err()
    );
    let mut f = FixedPhd::from_params(&o)
        .unwrap()
        .with_cardinality(1.0, 3)
        .unwrap();
    assert_eq!(f.set_cardinality(&[0.5, 0.5]), Err(Fault::Shape));
    assert_eq!(
        f.set_cardinality(&[0.5, 0.4, 0.0, 0.0]),
        Err(Fault::Cardinality)
    );
    assert_eq!(
        f.set_intensity(&[2.0, 2.0], &[0.0; 12], &diag(&[1.0; 6]).repeat(2)),
        Err(Fault::Cardinality)
    );
    let mut o0 = cv_params(10, 10, None);
    o0.clutter_intensity = 0.0;
    assert!(
        FixedPhd::from_params(&o0)
            .unwrap()
            .with_cardinality(1.0, 5)
            .is_err()
    );
}

#[test]
fn fixed_observer_degrades_as_documented_and_never_panics() {
    // tiny work set: overflow counted, the heaviest kept
    let o = cv_params(10, 5, None);
    let model = o.phd_model().unwrap();
    let mut f = FixedPhd::with_work_capacity(model, 1e-5, 4.0, 10, 5, None, 1e-4, 4).unwrap();
    let mut rng = Lcg(7);
    for z in scenario(&mut rng, 6, 10) {
        let rep = f.step(&z).unwrap();
        assert!(f.n_components() <= 4);
        assert!(rep.measurements_used <= 5);
        assert_eq!(
            rep.measurements_used + rep.measurements_dropped,
            z.len() / 3
        );
    }
    // arbitrary finite and non-finite inputs: Ok or Err, never a panic; Err leaves the state
    let mut f = FixedPhd::from_params(&cv_params(30, 20, Some(0.999))).unwrap();
    for trial in 0..3000 {
        let m = rng.below(25);
        let mut z: Vec<f64> = (0..m * 3)
            .map(|_| match rng.below(10) {
                0 => f64::NAN,
                1 => f64::INFINITY,
                2 => 1e300,
                3 => -1e-300,
                _ => rng.normal() * 50.0,
            })
            .collect();
        if trial % 7 == 0 {
            z.push(1.0); // not a multiple of dz
        }
        let before = (f.weights().to_vec(), f.means().to_vec());
        match f.step(&z) {
            Ok(r) => assert!(r.components <= f.max_components()),
            Err(_) => assert_eq!((f.weights().to_vec(), f.means().to_vec()), before),
        }
        assert!(f.weights().iter().all(|w| w.is_finite()));
    }
    assert_eq!(f.evaluate(&[0.0; 5]), Err(Fault::Shape));
    assert!(f.evaluate(&[0.0; 6]).unwrap().is_finite());
}
