//! Track a swarm with the GM-PHD filter: 20 agents drifting in Clohessy–Wiltshire relative
//! motion, 3-D position measurements with missed detections and uniform clutter, two agents
//! failing half way. Prints the estimated count and the OSPA distance to the truth.
//!
//!     cargo run --release -p rfswarm --example track_swarm
use rfswarm::testing::{Lcg, diag};
use rfswarm::{Clutter, GaussianMixture, GmPhdFilter, PhdModel, cw_discrete, ospa, phd};

fn main() -> Result<(), rfswarm::Error> {
    let (n_agents, scans, dt) = (20usize, 60usize, 10.0);
    let (a, _) = cw_discrete(0.00113, dt)?;
    let f: Vec<f64> = a.iter().flatten().copied().collect();
    // position measurements, σ = 5 cm; clutter: 5 points per scan in a 60 m box
    let mut h = vec![0.0; 18];
    for k in 0..3 {
        h[k * 6 + k] = 1.0;
    }
    let (low, high) = ([-30.0; 3], [30.0; 3]);
    let kappa = phd::uniform_clutter(5.0, &low, &high)?;
    // births anywhere in the box, a weak prior, so that new agents are picked up
    let birth = GaussianMixture::new(
        6,
        vec![0.05],
        vec![0.0; 6],
        diag(&[400.0, 400.0, 400.0, 1e-2, 1e-2, 1e-2]),
    )?;
    let model = PhdModel::new(
        6,
        3,
        f.clone(),
        diag(&[1e-6, 1e-6, 1e-6, 1e-8, 1e-8, 1e-8]),
        h.clone(),
        diag(&[0.0025; 3]),
        0.999,
        0.95,
        birth,
        vec![],
    )?;
    // the truth: agents at rest relative to the chief, spread over ±20 m
    let mut rng = Lcg(7);
    let mut truth: Vec<[f64; 6]> = (0..n_agents)
        .map(|_| core::array::from_fn(|k| if k < 3 { rng.uniform(-20.0, 20.0) } else { 0.0 }))
        .collect();
    let initial = GaussianMixture::new(
        6,
        vec![1.0; n_agents],
        truth.iter().flatten().copied().collect(),
        (0..n_agents)
            .flat_map(|_| diag(&[0.01, 0.01, 0.01, 1e-6, 1e-6, 1e-6]))
            .collect(),
    )?;
    let mut filter = GmPhdFilter::new(model, 1e-5, 4.0, 200, Some(0.9999), Some(initial))?;
    println!("scan  agents  estimated  extracted  OSPA (m)");
    for k in 0..scans {
        if k == scans / 2 {
            truth.truncate(n_agents - 2); // two agents fail
        }
        for x in truth.iter_mut() {
            *x = core::array::from_fn(|r| (0..6).map(|c| f[r * 6 + c] * x[c]).sum());
        }
        let mut z = Vec::new();
        for x in &truth {
            if rng.next() < 0.95 {
                z.extend((0..3).map(|a| x[a] + 0.05 * rng.normal()));
            }
        }
        for _ in 0..rng.below(11) {
            z.extend((0..3).map(|a| rng.uniform(low[a], high[a])));
        }
        filter.step(&z, Clutter::Constant(kappa))?;
        let est = filter.extract();
        let pos: Vec<f64> = est.chunks(6).flat_map(|e| e[..3].to_vec()).collect();
        let tru: Vec<f64> = truth.iter().flat_map(|x| x[..3].to_vec()).collect();
        let d = ospa(&pos, &tru, 3, 5.0, 2.0)?;
        if k % 5 == 4 {
            println!(
                "{k:4}  {:6}  {:9.2}  {:9}  {:8.3}",
                truth.len(),
                filter.cardinality(),
                est.len() / 6,
                d.ospa
            );
        }
    }
    Ok(())
}
