//! Merging: moment-matched groups within a Mahalanobis threshold of the heaviest component, by k-d tree or full scan.

use super::*;

/// Moment-matched merge of the components `group` (ascending indices) of a mixture stored flat
/// (`w`, `m` (·d); component i's covariance `cov(i)`, d²): writes the mean and covariance (with the spread-of-means term,
/// exactly symmetric) and returns the total weight. All-zero weights give the unweighted average.
/// `D` = d, or 0 (read `d`).
#[inline(always)]
pub(crate) fn merge_group<'a, const D: usize>(
    d: usize,
    group: &[usize],
    w: &[f64],
    m: &[f64],
    cov: impl Fn(usize) -> &'a [f64],
    mbar: &mut [f64],
    pbar: &mut [f64],
) -> f64 {
    let d = dsz::<D>(d);
    let dd = d * d;
    let (mbar, pbar) = (&mut mbar[..d], &mut pbar[..dd]);
    let wsum: f64 = group.iter().map(|&i| w[i]).sum();
    let coef = |i: usize| {
        if wsum > 0.0 {
            w[i] / wsum
        } else {
            1.0 / group.len() as f64
        }
    };
    mbar[..d].fill(0.0);
    for &i in group {
        let c = coef(i);
        for a in 0..d {
            mbar[a] += c * m[i * d + a];
        }
    }
    pbar[..dd].fill(0.0);
    for &i in group {
        let c = coef(i);
        let (mi, pi) = (&m[i * d..(i + 1) * d], &cov(i)[..dd]);
        for a in 0..d {
            let ea = mbar[a] - mi[a];
            for b in 0..d {
                pbar[a * d + b] += c * (pi[a * d + b] + ea * (mbar[b] - mi[b]));
            }
        }
    }
    for a in 0..d {
        for b in (a + 1)..d {
            let v = 0.5 * (pbar[a * d + b] + pbar[b * d + a]);
            pbar[a * d + b] = v;
            pbar[b * d + a] = v;
        }
    }
    wsum
}

/// Greedy merging (Vo & Ma, Table II) with threshold `U` on `(m_i − m_j)ᵀ P_i⁻¹ (m_i − m_j)`.
pub fn merge(mix: &GaussianMixture, threshold: f64) -> Result<GaussianMixture> {
    let mut out = GaussianMixture::empty(mix.dim());
    merge_into(mix, threshold, &mut MergeWork::default(), &mut out)?;
    Ok(out)
}

/// Scratch of one merge, kept between a filter's scans.
#[derive(Debug, Clone, Default)]
pub(super) struct MergeWork {
    pub(super) linv: Vec<f64>,
    pub(super) factored: Vec<bool>,
    pub(super) reach: Vec<f64>,
    pub(super) reach_c: Vec<f64>,
    pub(super) order: Vec<usize>,
    pub(super) keys: Vec<(u64, u32)>,
    pub(super) removed: Vec<bool>,
    pub(super) tree: KdTree,
    pub(super) cand: Vec<usize>,
    pub(super) stack: Vec<usize>,
    pub(super) group: Vec<usize>,
    pub(super) mbar: Vec<f64>,
    pub(super) pbar: Vec<f64>,
    /// the means on the tree's coordinates
    pub(super) proj: Vec<f64>,
}

/// `order` = the indices of `w` by weight descending, ties in index order (what a stable sort by
/// descending weight gives), sorted as integer keys: the weights' total-order bits, complemented,
/// beside the index (a comparison of two integers instead of two indirect float comparisons).
pub(super) fn heaviest_first(w: &[f64], keys: &mut Vec<(u64, u32)>, order: &mut Vec<usize>) {
    keys.clear();
    keys.extend(w.iter().enumerate().map(|(i, &x)| {
        // f64::total_cmp's order as an unsigned integer order
        let b = x.to_bits();
        let t = if b >> 63 == 1 { !b } else { b | (1 << 63) };
        (!t, i as u32)
    }));
    keys.sort_unstable();
    order.clear();
    order.extend(keys.iter().map(|&(_, i)| i as usize));
}

/// [`merge`] into `out` (storage reused) with scratch `work`.
pub(super) fn merge_into(
    mix: &GaussianMixture,
    threshold: f64,
    work: &mut MergeWork,
    out: &mut GaussianMixture,
) -> Result<()> {
    let dd = mix.dim() * mix.dim();
    let covs = mix.covs();
    let view = MergeView {
        d: mix.dim(),
        w: mix.weights(),
        m: mix.means(),
        cid: None,
        n_cov: mix.n_components(),
        cov: |c: usize| &covs[c * dd..(c + 1) * dd],
    };
    merge_view(&view, threshold, work, out)
}

/// The components to merge: weights `w`, means `m` (n·d) and covariances given by id — component
/// k has covariance `cov(cid[k])` (`cid` None: `cov(k)`), so components that share one (an updated
/// intensity's detection terms of one predicted component) are not copied and are factored once.
pub(super) struct MergeView<'a, C: Fn(usize) -> &'a [f64]> {
    pub(super) d: usize,
    pub(super) w: &'a [f64],
    pub(super) m: &'a [f64],
    pub(super) cid: Option<&'a [u32]>,
    pub(super) n_cov: usize,
    pub(super) cov: C,
}

impl<'a, C: Fn(usize) -> &'a [f64]> MergeView<'a, C> {
    #[inline(always)]
    pub(super) fn id(&self, k: usize) -> usize {
        self.cid.map_or(k, |c| c[k] as usize)
    }
}

/// Greedy merging of a [`MergeView`] into `out`. Each covariance's factor `L⁻¹` is computed the
/// first time a candidate needs it (the heaviest component of a group needs none), so a component
/// that is never tested against a heavier one is never factored.
pub(super) fn merge_view<'a, C: Fn(usize) -> &'a [f64]>(
    v: &MergeView<'a, C>,
    threshold: f64,
    work: &mut MergeWork,
    out: &mut GaussianMixture,
) -> Result<()> {
    match v.d {
        6 => merge_view_d::<6, C>(v, threshold, work, out),
        4 => merge_view_d::<4, C>(v, threshold, work, out),
        2 => merge_view_d::<2, C>(v, threshold, work, out),
        _ => merge_view_d::<0, C>(v, threshold, work, out),
    }
}

/// [`merge_view`] for `D` = d (or 0: any d).
pub(super) fn merge_view_d<'a, const D: usize, C: Fn(usize) -> &'a [f64]>(
    v: &MergeView<'a, C>,
    threshold: f64,
    work: &mut MergeWork,
    out: &mut GaussianMixture,
) -> Result<()> {
    if threshold.is_nan() || threshold < 0.0 {
        return Err(invalid(
            "merge_threshold",
            format!("must be >= 0, got {threshold}"),
        ));
    }
    let d = dsz::<D>(v.d);
    let dd = d * d;
    let n = v.w.len();
    let MergeWork {
        linv,
        factored,
        reach,
        reach_c,
        order,
        keys,
        removed,
        tree,
        cand,
        stack,
        group,
        mbar,
        pbar,
        proj,
    } = work;
    let use_tree = n >= TREE_MERGE_MIN && threshold.is_finite();
    // The tree indexes the means on at most three coordinates `sub`, those over which they are
    // the most spread (for a constant-velocity state, the positions). A candidate i in the
    // group of the heaviest j has (m_i − m_j)ᵀ P_i⁻¹ (m_i − m_j) ≤ U, so its marginal distance on
    // `sub` is ≤ U too and its offset there is at most `sqrt(U λ_max(P_i[sub, sub]))`, bounded by
    // the reach `sqrt(U · min(tr, max row sum))` of that block, widened by 10⁻⁶ against rounding:
    // a superset of the group, which the exact test filters (a six-coordinate tree over all of
    // the state costs about twice as much to build and to query). The widening covers
    // the exact test's own rounding, a relative error of about d·ε·κ(P_i) in the computed
    // distance, for κ(P_i) up to about 10⁹: a candidate the computed test accepts is then not
    // cut by the tree.
    let k_tree = d.min(3);
    let mut sub = [0usize; 3];
    if use_tree {
        let mut spread = [(0.0_f64, 0usize); 64];
        let spread = &mut spread[..d.min(64)];
        for (a, sa) in spread.iter_mut().enumerate() {
            let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
            for i in 0..n {
                let x = v.m[i * d + a];
                lo = lo.min(x);
                hi = hi.max(x);
            }
            *sa = (hi - lo, a);
        }
        // widest first, ties by coordinate
        spread.sort_unstable_by(|x, y| y.0.total_cmp(&x.0).then(x.1.cmp(&y.1)));
        for (t, s) in sub.iter_mut().zip(spread.iter()).take(k_tree) {
            *t = s.1;
        }
        sub[..k_tree].sort_unstable();
    }
    let sub = &sub[..k_tree];
    // the reach of every covariance, then of every component (for the tree only)
    reach_c.clear();
    reach.clear();
    if use_tree {
        reach_c.extend((0..v.n_cov).map(|c| {
            let p = &(v.cov)(c)[..dd];
            let mut bound = 0.0_f64;
            let mut tr = 0.0;
            for &a in sub {
                tr += p[a * d + a];
                bound = bound.max(sub.iter().map(|&b| p[a * d + b].abs()).sum());
            }
            sqrt(threshold * bound.min(tr)) * (1.0 + 1e-6)
        }));
        reach.extend((0..n).map(|k| reach_c[v.id(k)]));
    }
    // read only once written (`factored`): no zero fill
    linv.resize(v.n_cov * dd, 0.0);
    factored.clear();
    factored.resize(v.n_cov, false);
    // heaviest first; ties in index order (the stable order, by an explicit tie-break)
    heaviest_first(v.w, keys, order);
    removed.clear();
    removed.resize(n, false);
    if use_tree {
        proj.clear();
        for i in 0..n {
            proj.extend(sub.iter().map(|&a| v.m[i * d + a]));
        }
        tree.rebuild(proj, k_tree, reach);
    }
    mbar.clear();
    mbar.resize(d, 0.0);
    pbar.clear();
    pbar.resize(dd, 0.0);
    let (dim, w_out, m_out, p_out) = out.parts_mut();
    *dim = d;
    w_out.clear();
    m_out.clear();
    p_out.clear();
    let mut lbuf = [0.0; 64];
    let mut lheap = Vec::new();
    let l = crate::linalg::small::scratch(&mut lbuf, &mut lheap, dd);
    for &jh in order.iter() {
        if removed[jh] {
            continue;
        }
        let mj = &v.m[jh * d..(jh + 1) * d];
        cand.clear();
        if use_tree {
            tree.reaching(&proj[jh * k_tree..(jh + 1) * k_tree], cand, stack);
        } else {
            cand.extend((0..n).filter(|&i| !removed[i]));
        }
        group.clear();
        for &i in cand.iter() {
            if i == jh {
                group.push(i);
                continue;
            }
            let c = v.id(i);
            let li = &mut linv[c * dd..(c + 1) * dd];
            if !factored[c] {
                l.copy_from_slice(&(v.cov)(c)[..dd]);
                let ok = cholesky::<D>(l, d).map(|_| lower_inverse::<D>(l, d, li));
                ok.ok_or_else(|| Error::NotPositiveDefinite {
                    arg: "intensity.covs".into(),
                    index: i,
                })?;
                factored[c] = true;
            }
            let mi = &v.m[i * d..(i + 1) * d];
            let acc = mahal2::<D>(mi, mj, li, d);
            if acc <= threshold {
                group.push(i);
            }
        }
        group.sort_unstable();
        let wsum = merge_group::<D>(d, group, v.w, v.m, |k| (v.cov)(v.id(k)), mbar, pbar);
        for &i in group.iter() {
            removed[i] = true;
            if use_tree {
                tree.remove(i);
            }
        }
        w_out.push(wsum);
        m_out.extend_from_slice(mbar);
        p_out.extend_from_slice(pbar);
    }
    Ok(())
}
