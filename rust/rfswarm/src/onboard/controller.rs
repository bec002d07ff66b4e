//! Agent i's controller: its row block of the sparse gain (in-neighbour blocks only), its nominal
//! control schedule, its in-neighbours' nominal states, and its thrust limit.
//!
//! `u = ū_{s,k} − Σ_{j ∈ in(s)} F_{s j} (x_j − x̄_{j,k})`, clamped per axis to `±u_max`, where `x_s` is
//! the agent's own state and `x_j` an in-neighbour's (its nominal `x̄_{j,k}` — no correction — when
//! the neighbour is not available this cycle). Operation count per call, fixed: for each of the
//! `n_in` in-neighbours 6 subtractions and 18 multiply–adds (42 flops), plus 3 clamps; no branches
//! on data other than the availability mask and the clamp.

use alloc::format;
use alloc::vec::Vec;

use crate::error::{check_finite, shape_err};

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
            subtract_block(&mut u, &self.gains[i * 18..(i + 1) * 18], x, xbar, 6);
        }
        if let Some(m) = self.u_max {
            for ur in u.iter_mut() {
                *ur = ur.clamp(-m, m);
            }
        }
        Ok(u)
    }
}

/// The law's one kernel: `u ← u − G (x − x̄)` for one gain block `G` (`u.len()` × `nx`,
/// row-major): each row's sum `Σ_c G_rc (x_c − x̄_c)` in column order, then subtracted.
#[inline(always)]
pub(crate) fn subtract_block(u: &mut [f64], g: &[f64], x: &[f64], xbar: &[f64], nx: usize) {
    for (r, ur) in u.iter_mut().enumerate() {
        let mut acc = 0.0;
        for c in 0..nx {
            acc += g[r * nx + c] * (x[c] - xbar[c]);
        }
        *ur -= acc;
    }
}

/// Per-agent execution of a swarm gain: for each of the `k` agents whose row blocks `f` holds
/// (`k·nu` rows of the swarm gain, `N·nx` columns), `u_i = ū_i − Σ_{j: F_ij ≠ 0} F_ij (x_j − x̄_j)`
/// with the same kernel as [`AgentController::control`]: agent i reads only the states of its
/// in-neighbours (the non-zero blocks of its rows). `x`, `xbar`: the swarm state and its nominal
/// (N·nx); `ubar`: the agents' nominal controls (k·nu). Returns the k·nu controls; a non-finite
/// entry of `x` or `xbar` reaches only the controls of the agents that read it.
pub fn agent_controls(
    f: &[f64],
    nu: usize,
    nx: usize,
    x: &[f64],
    xbar: &[f64],
    ubar: &[f64],
) -> crate::Result<Vec<f64>> {
    if nu == 0 || nx == 0 {
        return Err(shape_err(
            "F",
            "nu, nx >= 1",
            format!("nu = {nu}, nx = {nx}"),
        ));
    }
    let n = x.len();
    if n == 0 || !n.is_multiple_of(nx) {
        return Err(shape_err(
            "x",
            format!("N·{nx} values"),
            format!("{n} values"),
        ));
    }
    if xbar.len() != n {
        return Err(shape_err(
            "xbar",
            format!("({n},) like x"),
            format!("({},)", xbar.len()),
        ));
    }
    if ubar.is_empty() || !ubar.len().is_multiple_of(nu) {
        return Err(shape_err(
            "ubar",
            format!("k·{nu} values"),
            format!("{} values", ubar.len()),
        ));
    }
    let rows = ubar.len();
    if f.len() != rows * n {
        return Err(shape_err(
            "F",
            format!("({rows}, {n})"),
            format!("{} values", f.len()),
        ));
    }
    check_finite("F", f)?;
    check_finite("ubar", ubar)?;
    // states are not checked: agent i reads only its in-neighbours', so a non-finite state
    // reaches the controls of exactly the agents that read it (a fault in one agent's navigation
    // does not stop the others)
    let n_agents = n / nx;
    let mut u = ubar.to_vec();
    let mut block = Vec::with_capacity(nu * nx);
    for (i, ui) in u.chunks_exact_mut(nu).enumerate() {
        let rows_i = &f[i * nu * n..(i + 1) * nu * n];
        for j in 0..n_agents {
            block.clear();
            for r in 0..nu {
                block.extend_from_slice(&rows_i[r * n + j * nx..r * n + (j + 1) * nx]);
            }
            if block.iter().all(|v| *v == 0.0) {
                continue; // not an in-neighbour: its state is not read
            }
            let (xj, xbj) = (&x[j * nx..(j + 1) * nx], &xbar[j * nx..(j + 1) * nx]);
            subtract_block(ui, &block, xj, xbj, nx);
        }
    }
    Ok(u)
}
