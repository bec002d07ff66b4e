//! GM-PHD prediction: survival, birth and spawning, with congruences specialized for sparse and selection structure.

use super::*;

/// `out = A X Aᵀ + (Q + Qᵀ)/2` (all d×d row-major), exactly symmetric (the upper triangle is
/// computed and mirrored); `tmp` d×d scratch.
#[inline(always)]
pub(crate) fn congruence<const D: usize>(
    a: &[f64],
    x: &[f64],
    q: &[f64],
    out: &mut [f64],
    tmp: &mut [f64],
    d: usize,
) {
    let d = dsz::<D>(d);
    let (a, x, q) = (&a[..d * d], &x[..d * d], &q[..d * d]);
    let (out, tmp) = (&mut out[..d * d], &mut tmp[..d * d]);
    for r in 0..d {
        for c in 0..d {
            let mut s = 0.0;
            for k in 0..d {
                s += a[r * d + k] * x[k * d + c];
            }
            tmp[r * d + c] = s;
        }
    }
    for r in 0..d {
        for c in r..d {
            let mut s = 0.0;
            for k in 0..d {
                s += tmp[r * d + k] * a[c * d + k];
            }
            let v = s + 0.5 * (q[r * d + c] + q[c * d + r]);
            out[r * d + c] = v;
            out[c * d + r] = v;
        }
    }
}

/// The non-zero entries of a dx×dx row-major matrix, row by row: `(col, value)` in increasing
/// column order, row r's at `entries[start[r]..start[r + 1]]`.
pub(super) struct RowNonzeros {
    pub(super) start: Vec<usize>,
    pub(super) entries: Vec<(usize, f64)>,
}

impl RowNonzeros {
    pub(super) fn of(a: &[f64], d: usize) -> Self {
        let mut start = Vec::with_capacity(d + 1);
        let mut entries = Vec::new();
        start.push(0);
        for r in 0..d {
            entries.extend(
                (0..d)
                    .filter(|&c| a[r * d + c] != 0.0)
                    .map(|c| (c, a[r * d + c])),
            );
            start.push(entries.len());
        }
        Self { start, entries }
    }
    #[inline(always)]
    pub(super) fn row(&self, r: usize) -> &[(usize, f64)] {
        &self.entries[self.start[r]..self.start[r + 1]]
    }
}

/// [`congruence`] skipping the zero entries of `a` (`nz`, its non-zeros): the same sums of the
/// same products in the same order, less the terms `0·x` (which add ±0 and change nothing for
/// finite `x`), so the result has the same bits. A constant-velocity `F` has 9 non-zeros of 36:
/// about a quarter of the multiply-adds.
#[inline(always)]
pub(super) fn congruence_sparse<const D: usize>(
    nz: &RowNonzeros,
    x: &[f64],
    q: &[f64],
    out: &mut [f64],
    tmp: &mut [f64],
    d: usize,
) {
    let d = dsz::<D>(d);
    let (x, q) = (&x[..d * d], &q[..d * d]);
    let (out, tmp) = (&mut out[..d * d], &mut tmp[..d * d]);
    for r in 0..d {
        let row = &mut tmp[r * d..(r + 1) * d];
        row.fill(0.0);
        for &(k, v) in nz.row(r) {
            let xk = &x[k * d..(k + 1) * d];
            for c in 0..d {
                row[c] += v * xk[c];
            }
        }
    }
    for r in 0..d {
        for c in r..d {
            let mut s = 0.0;
            for &(k, v) in nz.row(c) {
                s += tmp[r * d + k] * v;
            }
            let v = s + 0.5 * (q[r * d + c] + q[c * d + r]);
            out[r * d + c] = v;
            out[c * d + r] = v;
        }
    }
}

/// Affine image of every prior component into `means`/`covs` (J·dx, J·dx²), with the zero
/// entries of `fm` skipped (the same bits as the dense products, see [`congruence_sparse`]).
pub(super) fn affine_all<const D: usize>(
    prior: &GaussianMixture,
    fm: &[f64],
    off: Option<&[f64]>,
    q: &[f64],
    means: &mut [f64],
    covs: &mut [f64],
) -> Result<()> {
    let dx = dsz::<D>(prior.dim());
    let dd = dx * dx;
    let (pm, pp) = (prior.means(), prior.covs());
    let nz = RowNonzeros::of(fm, dx);
    let nz = &nz;
    for_chunks2(
        means,
        dx,
        covs,
        dd,
        prior.n_components() * dd * dx,
        |first, mc, cc| {
            let (mut buf, mut heap) = ([0.0; 64], Vec::new());
            let tmp = crate::linalg::small::scratch(&mut buf, &mut heap, dd);
            for (k, (mo, co)) in mc.chunks_mut(dx).zip(cc.chunks_mut(dd)).enumerate() {
                let i = first + k;
                let mi = &pm[i * dx..(i + 1) * dx];
                for r in 0..dx {
                    let mut s = off.map_or(0.0, |o| o[r]);
                    for &(c, v) in nz.row(r) {
                        s += v * mi[c];
                    }
                    mo[r] = s;
                }
                congruence_sparse::<D>(nz, &pp[i * dd..(i + 1) * dd], q, co, tmp, dx);
            }
            Ok(())
        },
    )
}

/// The GM-PHD prediction (births, spawns, survivors — in that order).
pub fn predict(prior: &GaussianMixture, model: &PhdModel) -> Result<GaussianMixture> {
    predict_with_input(prior, model, None)
}

/// The GM-PHD prediction with a known input per prior component: `offsets` (J·dx) is added to
/// the survivors' predicted means, `m_j' = F m_j + offset_j` (e.g. `B u_j` for a controlled agent
/// whose command is known). Births and spawns are unaffected.
pub fn predict_with_input(
    prior: &GaussianMixture,
    model: &PhdModel,
    offsets: Option<&[f64]>,
) -> Result<GaussianMixture> {
    let mut out = GaussianMixture::empty(model.dim_x);
    predict_into(prior, model, offsets, &mut out)?;
    Ok(out)
}

/// [`predict_with_input`] into `out` (its storage reused).
pub(super) fn predict_into(
    prior: &GaussianMixture,
    model: &PhdModel,
    offsets: Option<&[f64]>,
    out: &mut GaussianMixture,
) -> Result<()> {
    let dx = model.dim_x;
    if prior.dim() != dx {
        return Err(shape_err(
            "intensity",
            format!("a mixture of dimension {dx}"),
            format!("dimension {}", prior.dim()),
        ));
    }
    let j = prior.n_components();
    if let Some(o) = offsets {
        check_len("offsets", o, j * dx, format!("({j}, {dx})"))?;
        check_finite("offsets", o)?;
    }
    let nb = model.birth.n_components();
    let dd = dx * dx;
    let blocks = model.spawn.len() + 1;
    let total = nb + blocks * j;
    let (dim, w, m, p) = out.parts_mut();
    *dim = dx;
    w.clear();
    w.extend_from_slice(model.birth.weights());
    // every entry is written below: resizing keeps old values instead of zero-filling
    m.resize(total * dx, 0.0);
    p.resize(total * dd, 0.0);
    m[..nb * dx].copy_from_slice(model.birth.means());
    p[..nb * dd].copy_from_slice(model.birth.covs());
    let terms = model
        .spawn
        .iter()
        .map(|s| (&s.f[..], Some(&s.d[..]), &s.q[..], s.weight))
        .chain(core::iter::once((
            &model.f[..],
            None,
            &model.q[..],
            model.p_survival,
        )));
    for (b, (fm, off, q, scale)) in terms.enumerate() {
        let o = nb + b * j;
        let (mb, pb) = (&mut m[o * dx..(o + j) * dx], &mut p[o * dd..(o + j) * dd]);
        match dx {
            2 => affine_all::<2>(prior, fm, off, q, mb, pb)?,
            4 => affine_all::<4>(prior, fm, off, q, mb, pb)?,
            6 => affine_all::<6>(prior, fm, off, q, mb, pb)?,
            _ => affine_all::<0>(prior, fm, off, q, mb, pb)?,
        }
        w.extend(prior.weights().iter().map(|wi| scale * wi));
    }
    if let Some(o) = offsets {
        let surv = &mut m[(nb + model.spawn.len() * j) * dx..];
        for (a, b) in surv.iter_mut().zip(o) {
            *a += b;
        }
    }
    Ok(())
}
