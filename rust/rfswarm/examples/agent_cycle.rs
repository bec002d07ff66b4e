//! An agent's on-board cycle, as flight software runs it: load the agent package the ground wrote
//! (its row block of the decentralized gain, its nominal schedule, the observer's parameters),
//! then every step observe the swarm with the fixed-capacity GM-PHD observer and compute the
//! control from the agent's own state and its in-neighbours' estimates. Here three agents hold
//! along-track slots 5 m apart (CW equilibria) with fully decentralized gains (each agent's own 3×6 block, a discrete LQR
//! gain of the CW dynamics); agent 0 starts 2 m off its slot and is flown back.
//!
//!     cargo run --release -p rfswarm --example agent_cycle
use faer::Mat;
use rfswarm::cw_discrete;
use rfswarm::linalg::dlqr;
use rfswarm::onboard::{AgentController, AgentPackage, FixedPhd, ObserverParams};
use rfswarm::onboard::{read_package, write_package};
use rfswarm::testing::{Lcg, diag, eye};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let (slots, steps, dt) = (3usize, 90usize, 10.0);
    let (a, b) = cw_discrete(0.00113, dt)?;
    let am = Mat::from_fn(6, 6, |i, j| a[i][j]);
    let bm = Mat::from_fn(6, 3, |i, j| b[i][j]);
    let q = Mat::from_fn(6, 6, |i, j| {
        if i == j {
            if i < 3 { 1.0 } else { 1e2 }
        } else {
            0.0
        }
    });
    let r = Mat::from_fn(3, 3, |i, j| if i == j { 1e6 } else { 0.0 });
    let (k, _) = dlqr(am.as_ref(), bm.as_ref(), q.as_ref(), r.as_ref())?;
    // the ground's plan: slots at rest along-track (equilibria of the CW dynamics), zero thrust
    let slot_pos = [[0.0, 0.0, 0.0], [0.0, 5.0, 0.0], [0.0, -5.0, 0.0]];
    let mut h = vec![0.0; 18];
    for a in 0..3 {
        h[a * 6 + a] = 1.0;
    }
    let pkg = AgentPackage {
        slot: 0,
        n_slots: slots,
        dt,
        u_max: Some(1e-3),
        neighbours: vec![0],
        gains: (0..18).map(|e| k[(e / 6, e % 6)]).collect(),
        u_nominal: vec![0.0; steps * 3],
        x_nominal: (0..steps)
            .flat_map(|_| {
                [
                    slot_pos[0][0],
                    slot_pos[0][1],
                    slot_pos[0][2],
                    0.0,
                    0.0,
                    0.0,
                ]
            })
            .collect(),
        formation: (0..=steps)
            .flat_map(|_| slot_pos.iter().flatten().copied())
            .collect(),
        observer: ObserverParams {
            dim_x: 6,
            dim_z: 3,
            f: a.iter().flatten().copied().collect(),
            q: diag(&[1e-6, 1e-6, 1e-6, 1e-8, 1e-8, 1e-8]),
            h,
            r: eye(3, 0.01),
            p_survival: 0.999,
            p_detection: 0.95,
            clutter_intensity: 1e-5,
            birth_weights: vec![0.02],
            birth_means: vec![0.0; 6],
            birth_covs: diag(&[100.0, 100.0, 100.0, 1e-2, 1e-2, 1e-2]),
            prune_threshold: 1e-5,
            merge_threshold: 4.0,
            max_components: 32,
            max_measurements: 16,
            gate_probability: Some(0.9999),
            cphd: None,
        },
    };
    // what the agent loads: the package bytes (versioned, CRC-checked), validated on reading
    let bytes = write_package(&pkg);
    let loaded = read_package(&bytes).map_err(|f| format!("package: {f}"))?;
    let controller = AgentController::new(&loaded);
    let mut observer = FixedPhd::from_params(&loaded.observer)?;
    // the truth: agent 0 displaced by 2 m, the others on their slots
    let mut truth: Vec<[f64; 6]> = slot_pos
        .iter()
        .map(|p| [p[0], p[1], p[2], 0.0, 0.0, 0.0])
        .collect();
    truth[0][0] += 2.0;
    let w = vec![1.0; slots];
    let m: Vec<f64> = truth.iter().flatten().copied().collect();
    let p: Vec<f64> = (0..slots)
        .flat_map(|_| diag(&[0.01, 0.01, 0.01, 1e-6, 1e-6, 1e-6]))
        .collect();
    observer
        .set_intensity(&w, &m, &p)
        .map_err(|f| format!("observer: {f}"))?;
    let mut rng = Lcg(3);
    let mut est = vec![0.0; 6 * loaded.observer.max_components];
    println!("step  |x0 - slot| (m)  observed agents  |u| (mm/s²)");
    for step in 0..steps {
        // relative navigation: noisy positions of every agent, some missed
        let mut z = Vec::new();
        for x in &truth {
            if rng.next() < 0.95 {
                z.extend((0..3).map(|a| x[a] + 0.1 * rng.normal()));
            }
        }
        observer.step(&z).map_err(|f| format!("observer: {f}"))?;
        let n_est = observer
            .extract_into(&mut est)
            .map_err(|f| format!("extract: {f}"))?;
        // the agent's own state from its navigation (here the truth); no in-neighbour but itself
        let own = truth[0];
        let u = controller
            .control(step, &own, &[own], &[true])
            .map_err(|f| format!("control: {f}"))?;
        let off: f64 = (0..3)
            .map(|a| (own[a] - slot_pos[0][a]).powi(2))
            .sum::<f64>()
            .sqrt();
        if step % 10 == 0 {
            let un = u.iter().map(|v| v * v).sum::<f64>().sqrt();
            println!("{step:4}  {off:15.3}  {n_est:15}  {:11.4}", un * 1e3);
        }
        // fly: agent 0 under its control, the others hold (zero thrust)
        for (i, x) in truth.iter_mut().enumerate() {
            let ui = if i == 0 { u } else { [0.0; 3] };
            *x = core::array::from_fn(|r| {
                (0..6).map(|c| a[r][c] * x[c]).sum::<f64>()
                    + (0..3).map(|c| b[r][c] * ui[c]).sum::<f64>()
            });
        }
    }
    Ok(())
}
