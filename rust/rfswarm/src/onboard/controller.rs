//! Agent i's controller: its row block of the sparse gain (in-neighbour blocks only), its nominal
//! control schedule, its in-neighbours' nominal states, and its thrust limit.
//!
//! `u = ū_{s,k} − Σ_{j ∈ in(s)} F_{s j} (x_j − x̄_{j,k})`, clamped per axis to `±u_max`, where `x_s` is
//! the agent's own state and `x_j` an in-neighbour's (its nominal `x̄_{j,k}` — no correction — when
//! the neighbour is not available this cycle). Operation count per call, fixed: for each of the
//! `n_in` in-neighbours 6 subtractions and 18 multiply–adds (42 flops), plus 3 clamps; no branches
//! on data other than the availability mask and the clamp.

use alloc::vec::Vec;

use super::{AgentPackage, Fault};

/// The on-board controller of one agent.
#[derive(Debug, Clone, PartialEq)]
pub struct AgentController {
    slot: usize,
    neighbours: Vec<usize>,
    own_index: usize,
    gains: Vec<f64>,
    u_nominal: Vec<f64>,
    x_nominal: Vec<f64>,
    u_max: Option<f64>,
}

impl AgentController {
    /// Build from a validated package (allocates once).
    pub fn new(p: &AgentPackage) -> Self {
        let own_index = p.neighbours.iter().position(|&j| j == p.slot).unwrap_or(0);
        Self {
            slot: p.slot,
            neighbours: p.neighbours.clone(),
            own_index,
            gains: p.gains.clone(),
            u_nominal: p.u_nominal.clone(),
            x_nominal: p.x_nominal.clone(),
            u_max: p.u_max,
        }
    }

    /// The agent's slot.
    pub fn slot(&self) -> usize {
        self.slot
    }
    /// In-neighbour slots (ascending, including the agent's own).
    pub fn neighbours(&self) -> &[usize] {
        &self.neighbours
    }
    /// Schedule length (steps).
    pub fn horizon(&self) -> usize {
        self.u_nominal.len() / 3
    }

    /// Control at step `k` from the agent's own state and the in-neighbours' states
    /// (`states[i]` for `neighbours()[i]`; the row of the agent's own slot is ignored — `own` is
    /// used), `available[i]` false for a neighbour not observed this cycle.
    pub fn control(
        &self,
        k: usize,
        own: &[f64; 6],
        states: &[[f64; 6]],
        available: &[bool],
    ) -> Result<[f64; 3], Fault> {
        let n_in = self.neighbours.len();
        if states.len() != n_in || available.len() != n_in {
            return Err(Fault::Shape);
        }
        if k >= self.horizon() {
            return Err(Fault::StepOutOfRange);
        }
        if own.iter().any(|v| !v.is_finite()) {
            return Err(Fault::NonFinite);
        }
        let mut u = [
            self.u_nominal[3 * k],
            self.u_nominal[3 * k + 1],
            self.u_nominal[3 * k + 2],
        ];
        for i in 0..n_in {
            let xbar = &self.x_nominal[(k * n_in + i) * 6..(k * n_in + i + 1) * 6];
            let x: &[f64; 6] = if i == self.own_index {
                own
            } else if available[i] {
                if states[i].iter().any(|v| !v.is_finite()) {
                    return Err(Fault::NonFinite);
                }
                &states[i]
            } else {
                continue; // x_j = x̄_j: no correction
            };
            let mut dev = [0.0; 6];
            for c in 0..6 {
                dev[c] = x[c] - xbar[c];
            }
            let g = &self.gains[i * 18..(i + 1) * 18];
            for (r, ur) in u.iter_mut().enumerate() {
                let mut acc = 0.0;
                for c in 0..6 {
                    acc += g[r * 6 + c] * dev[c];
                }
                *ur -= acc;
            }
        }
        if let Some(m) = self.u_max {
            for ur in u.iter_mut() {
                *ur = ur.clamp(-m, m);
            }
        }
        Ok(u)
    }
}
