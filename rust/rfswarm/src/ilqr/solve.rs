//! The iLQR driver: forward rollouts, line search, regularization schedule and stopping rules.

use super::*;

/// `Σ a_i b_i` with eight independent partial sums (the forward pass's gain rows: one sum
/// would be a chain of dependent additions, four cycles each).
#[inline]
pub(super) fn dot8(a: &[f64], b: &[f64]) -> f64 {
    let mut acc = [0.0_f64; 8];
    let (ac, bc) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ar, br) = (ac.remainder(), bc.remainder());
    for (x, y) in ac.zip(bc) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    let mut s = ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
    for (x, y) in ar.iter().zip(br) {
        s += x * y;
    }
    s
}

/// Line-search step sizes 10^linspace(0, −3, 11).
pub(super) fn step_sizes() -> [f64; 11] {
    let mut s = [0.0; 11];
    for (i, v) in s.iter_mut().enumerate() {
        *v = libm::pow(10.0, -3.0 * i as f64 / 10.0);
    }
    s
}

/// Solve the RFS control problem by iLQR from the control guess `u0` (T × N·nu; empty: zeros).
pub fn solve(p: &RfsControlProblem, u0: &[f64], opt: &IlqrOptions) -> Result<IlqrSolution> {
    let (n, m, t) = (p.n_agents * p.nx, p.n_agents * p.nu, p.horizon);
    if let Some(umax) = opt.u_max {
        if !umax.is_finite() || umax <= 0.0 {
            return Err(invalid("u_max", "must be finite and > 0"));
        }
    }
    // the μ schedule must be able to rise (a zero floor or factor ≤ 1 would loop forever)
    if !(opt.mu_min.is_finite() && opt.mu_min > 0.0) {
        return Err(invalid("mu_min", "must be finite and > 0"));
    }
    if !(opt.mu_max.is_finite() && opt.mu_max >= opt.mu_min) {
        return Err(invalid("mu_max", "must be finite and >= mu_min"));
    }
    if !(opt.mu_factor.is_finite() && opt.mu_factor > 1.0) {
        return Err(invalid("mu_factor", "must be finite and > 1"));
    }
    if !(opt.mu0.is_finite() && opt.mu0 >= 0.0 && opt.mu0 <= opt.mu_max) {
        return Err(invalid("mu0", "must be finite, >= 0 and <= mu_max"));
    }
    if !u0.is_empty() && u0.len() != t * m {
        return Err(shape_err(
            "U0",
            alloc::format!("({t}, {m})"),
            alloc::format!("{} values", u0.len()),
        ));
    }
    let mut u = if u0.is_empty() {
        vec![0.0; t * m]
    } else {
        u0.to_vec()
    };
    if let Some(umax) = opt.u_max {
        // start inside the box
        for v in u.iter_mut() {
            *v = v.max(-umax).min(umax);
        }
    }
    let (mut x, mut j) = p.rollout(&u)?;
    let mut history = vec![j];
    let mut mu = opt.mu0;
    let mut dmu = 1.0;
    let mut converged = false;
    let mut iterations = 0;
    let mut xn = vec![0.0; (t + 1) * n];
    let mut un = vec![0.0; t * m];
    let mut dx = vec![0.0; n];
    {
        // the gains (T·m·n), the n×n value function, stage Hessian and Q_xx, and the trajectories
        use crate::budget::{check_f64s, count, total};
        let what = "the iLQR workspace (T·N·nu·N·nx gains and (N·nx)² matrices)";
        let need = total(
            &[
                count(&[t, m, n], what)?,
                count(&[4, n, n], what)?,
                count(&[4 * (t + 1), n + m], what)?,
            ],
            what,
        )?;
        check_f64s(need, what)?;
    }
    let mut ws = Workspace::new(p);
    // μ of the last successful backward pass at the current nominal (None once a step moved it)
    let mut mu_ok: Option<f64> = None;
    'outer: while iterations < opt.max_iter {
        crate::budget::checkpoint()?;
        iterations += 1;
        // backward pass, raising μ until Q_uu is positive definite
        let bw = loop {
            match backward(p, &x, &u, mu, opt.u_max, &mut ws)? {
                Some(b) => {
                    mu_ok = Some(mu);
                    break b;
                }
                None => {
                    dmu = (dmu * opt.mu_factor).max(opt.mu_factor);
                    mu = (mu * dmu).max(opt.mu_min);
                    if mu > opt.mu_max {
                        break 'outer;
                    }
                }
            }
        };
        // feedforward small relative to the controls: converged
        let kmax = ws.ff.iter().fold(0.0_f64, |a, v| a.max(v.abs()));
        let umax = u.iter().fold(0.0_f64, |a, v| a.max(v.abs()));
        if kmax <= opt.tol_grad * (umax + 1e-12) && iterations > 1 {
            converged = true;
            break;
        }
        // forward pass with line search
        let mut accepted = false;
        for alpha in step_sizes() {
            xn[..n].copy_from_slice(&x[..n]);
            for k in 0..t {
                for c in 0..n {
                    dx[c] = xn[k * n + c] - x[k * n + c];
                }
                for i in 0..m {
                    let mut acc = u[k * m + i] + alpha * ws.ff[k * m + i];
                    acc += dot8(&ws.gains[(k * m + i) * n..(k * m + i + 1) * n], &dx);
                    un[k * m + i] = match opt.u_max {
                        Some(umax) => acc.max(-umax).min(umax),
                        None => acc,
                    };
                }
                let (cur, next) = xn.split_at_mut((k + 1) * n);
                p.step_into(&cur[k * n..], &un[k * m..(k + 1) * m], &mut next[..n]);
            }
            let jn = p.total_cost_with(&xn, &un, &mut ws.cost)?;
            let expected = -alpha * (bw.dv1 + alpha * bw.dv2);
            let ratio = if expected > 0.0 {
                (j - jn) / expected
            } else {
                if jn < j { 1.0 } else { -1.0 }
            };
            if jn.is_finite() && ratio > opt.accept_ratio {
                let rel = (j - jn) / j.abs().max(f64::MIN_POSITIVE);
                core::mem::swap(&mut x, &mut xn);
                core::mem::swap(&mut u, &mut un);
                mu_ok = None;
                j = jn;
                history.push(j);
                accepted = true;
                // decrease μ
                dmu = (dmu / opt.mu_factor).min(1.0 / opt.mu_factor);
                mu *= dmu;
                if mu < opt.mu_min {
                    mu = 0.0;
                }
                if rel < opt.tol_cost {
                    converged = true;
                    break 'outer;
                }
                break;
            }
        }
        if !accepted {
            dmu = (dmu * opt.mu_factor).max(opt.mu_factor);
            mu = (mu * dmu).max(opt.mu_min);
            if mu > opt.mu_max {
                break;
            }
        }
        // (the next backward pass overwrites this one's gains in `ws`: one set of T gains is alive)
    }
    // gains of the final nominal trajectory without leftover regularization (μ = 0); if Q_uu is
    // not positive definite there, the μ of the last successful pass at this same trajectory if
    // there was one, else the first of μ, 10 μ, 100 μ, … (μ clamped to [μ_min, μ_max]) that is
    let mut mu_final = 0.0;
    let mut tries = 0;
    loop {
        if backward(p, &x, &u, mu_final, opt.u_max, &mut ws)?.is_some() {
            break;
        }
        tries += 1;
        mu_final = if mu_final == 0.0 {
            match mu_ok {
                Some(v) if v > 0.0 => v,
                _ => mu.max(opt.mu_min).min(opt.mu_max),
            }
        } else {
            mu_final * 10.0
        };
        if mu_final > opt.mu_max || tries > 64 {
            return Err(Error::NoConvergence {
                method: "iLQR backward pass (Q_uu not positive definite)".into(),
                iterations,
                residual: mu_final,
            });
        }
    }
    Ok(IlqrSolution {
        x,
        u,
        gains: ws.gains,
        feedforward: ws.ff,
        cost_history: history,
        iterations,
        converged,
        mu,
    })
}

/// Mahalanobis radius of a target's "well" in [`assignment_warm_start`]: an agent whose final
/// state lies further from its target has not reached it (its overlap is below e^{−9/2} ≈ 1 % of
/// the peak).
pub const WELL_RADIUS: f64 = 3.0;

/// The assignment warm start of RFS control: agent i's single-component RFS problem against the
/// desired component `assign[i]` alone (`usize::MAX`: none, zero controls), solved by iLQR with
/// `opt`, for every agent (in parallel); returns the stacked controls, T × N·nu. Each
/// single-agent problem is well conditioned where the swarm problem from zero controls is not
/// (far from the formation the L2² term of narrow Gaussians has a vanishing gradient); the RFS
/// cost itself is assignment-free, this only picks the basin the swarm solve starts in.
///
/// An agent whose solve ends outside its target's well ([`WELL_RADIUS`]) — the quadratic term
/// `α w_i w_j` of one target is too weak to pay the thrust of reaching a distant, rotating one —
/// is solved again with the quadratic weight `α W / w_j` (W the formation's total weight: the
/// pull toward the formation it feels in the swarm problem), and the closer of the two kept.
#[allow(clippy::too_many_arguments)]
pub fn assignment_warm_start(
    a: &[f64],
    b: &[f64],
    r: &[f64],
    q: &[f64],
    initial: &GaussianMixture,
    desired: &[GaussianMixture],
    alpha: f64,
    l2_weight: f64,
    terminal_weight: f64,
    propagate_covariance: bool,
    assign: &[usize],
    opt: &IlqrOptions,
) -> Result<Vec<f64>> {
    let (d, na) = (initial.dim(), initial.n_components());
    if assign.len() != na {
        return Err(shape_err(
            "assign",
            alloc::format!("{na} entries"),
            alloc::format!("{}", assign.len()),
        ));
    }
    let jg = desired.first().map_or(0, |g| g.n_components());
    if desired.iter().any(|g| g.n_components() != jg) {
        return Err(invalid(
            "desired",
            "the number of components must not change with k",
        ));
    }
    if let Some(&j) = assign.iter().find(|&&j| j != usize::MAX && j >= jg) {
        return Err(invalid(
            "assign",
            alloc::format!("index {j} is out of range for {jg} desired components"),
        ));
    }
    if b.is_empty() || !b.len().is_multiple_of(d) {
        return Err(shape_err(
            "B",
            alloc::format!("({d}, nu)"),
            alloc::format!("{} values", b.len()),
        ));
    }
    let nu = b.len() / d;
    let t = desired.len().saturating_sub(1);
    let w_total: f64 = desired.last().map_or(0.0, |g| g.weights().iter().sum());
    let one = |m: &GaussianMixture, i: usize| {
        GaussianMixture::from_parts_unchecked(
            d,
            alloc::vec![m.weights()[i]],
            m.mean(i).to_vec(),
            m.cov(i).to_vec(),
        )
    };
    let per_agent = crate::par::par_map(na, na * t * 4096, 1 << 16, |i| -> Result<Vec<f64>> {
        let j = assign[i];
        if j == usize::MAX {
            return Ok(vec![0.0; t * nu]);
        }
        let init = one(initial, i);
        let des: Vec<GaussianMixture> = desired.iter().map(|g| one(g, j)).collect();
        let solve_with = |alpha_sub: f64| -> Result<(Vec<f64>, f64)> {
            let sub = RfsControlProblem::new(
                a,
                b,
                r,
                q,
                &init,
                &des,
                alpha_sub,
                l2_weight,
                terminal_weight,
                propagate_covariance,
            )?;
            let sol = solve(&sub, &[], opt)?;
            // the Mahalanobis distance of the final state from the target under P_T + Q_T
            let pt = if propagate_covariance {
                let mut f = init.clone();
                for _ in 0..t {
                    f = f.propagate(a, &[], &[], q)?;
                }
                f.cov(0).to_vec()
            } else {
                init.cov(0).to_vec()
            };
            let mut s: Vec<f64> = pt.iter().zip(des[t].cov(0)).map(|(x, y)| x + y).collect();
            let mut work = vec![0.0; d * d];
            let diff: Vec<f64> = (0..d)
                .map(|k| sol.x[t * d + k] - des[t].mean(0)[k])
                .collect();
            let r2 = match crate::linalg::small::spd_inverse::<0>(&mut s, d, &mut work) {
                Some(_) => {
                    let mut sd = vec![0.0; d];
                    crate::linalg::small::matvec::<0>(&s, &diff, &mut sd, d);
                    crate::linalg::small::dot::<0>(&diff, &sd, d)
                }
                None => f64::INFINITY,
            };
            Ok((sol.u, r2))
        };
        let (u, r2) = solve_with(alpha)?;
        if r2 <= WELL_RADIUS * WELL_RADIUS || alpha == 0.0 {
            return Ok(u);
        }
        // outside the target's well at the end: the quadratic term alone (weight α·w_i·w_j) was
        // too weak to pay for reaching it; re-solve with the pull the agent feels in the swarm
        // problem (α·w_i·W toward the formation, W the formation's total weight)
        let (u2, r2b) =
            solve_with(alpha * w_total / desired[t].weights()[j].max(f64::MIN_POSITIVE))?;
        Ok(if r2b < r2 { u2 } else { u })
    });
    let mut u = vec![0.0; t * na * nu];
    for (i, ui) in per_agent.into_iter().enumerate() {
        let ui = ui?;
        for k in 0..t {
            u[(k * na + i) * nu..(k * na + i + 1) * nu].copy_from_slice(&ui[k * nu..(k + 1) * nu]);
        }
    }
    Ok(u)
}
