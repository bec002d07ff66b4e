//! A static k-d tree over points with optional per-point reach, for the two neighbour searches of
//! the GM-PHD filter:
//!
//! - gating: which measurements lie within a component's gate ball (points = measurements, no
//!   per-point reach, query radius from the component);
//! - merging: which components are within the merge threshold of the heaviest one, in each
//!   candidate's *own* metric (points = means, each with reach `r_i = sqrt(U·λ̄_i)` where `λ̄_i`
//!   bounds the largest eigenvalue of `P_i`; a node is visited only if it could hold a point whose
//!   reach covers the query). Removed points are skipped and pruned by a per-node live count.
//!
//! Both searches return a *superset* of the exact answer, filtered by the exact test in the caller,
//! so results equal the brute-force algorithms exactly (same sets, visited in index order).

use alloc::vec::Vec;

/// Points per leaf. Measured on the GM-PHD scan (one thread): 16 and 32 both ran the N = 1000
/// scan in 1.17 ms against 1.23 ms with 8 (fewer median selections in the build, shorter
/// traversals); 16 keeps leaves small for dense clusters.
const LEAF: usize = 16;

#[derive(Debug, Clone)]
struct Node {
    /// range into `perm`
    start: usize,
    end: usize,
    /// children (usize::MAX for a leaf)
    left: usize,
    right: usize,
    /// largest reach in the subtree (0 when there are no reaches)
    reach: f64,
    /// live points in the subtree
    live: usize,
}

/// A k-d tree built once over `n` points of dimension `k` (row-major `points`, n·k values).
/// [`KdTree::rebuild`] refills it for new points, keeping every buffer's capacity (a filter
/// rebuilds its two trees every scan).
#[derive(Debug, Clone, Default)]
pub struct KdTree {
    k: usize,
    points: Vec<f64>,
    reach: Vec<f64>,
    perm: Vec<usize>,
    /// position of each point's leaf node, for removal
    leaf_of: Vec<usize>,
    parent: Vec<usize>,
    nodes: Vec<Node>,
    /// node bounding boxes: `lo` then `hi`, k values each, per node
    bbox: Vec<f64>,
    removed: Vec<bool>,
    /// the loose boxes of the build, one (lo, hi) pair of k values per recursion depth
    loose: Vec<f64>,
    /// the build's selection keys
    keys: Vec<(u64, u32)>,
}

impl KdTree {
    /// Build over `points` (n·k). `reach` is empty (plain ball queries) or has n non-negative values.
    pub fn new(points: &[f64], k: usize, reach: &[f64]) -> Self {
        let mut t = KdTree::default();
        t.rebuild(points, k, reach);
        t
    }

    /// Rebuild over new `points` (as [`KdTree::new`]), reusing the storage.
    pub fn rebuild(&mut self, points: &[f64], k: usize, reach: &[f64]) {
        let n = points.len().checked_div(k).unwrap_or(0);
        self.k = k;
        self.points.clear();
        self.points.extend_from_slice(&points[..n * k]);
        self.reach.clear();
        self.reach.extend_from_slice(reach);
        self.perm.clear();
        self.perm.extend(0..n);
        self.leaf_of.clear();
        self.leaf_of.resize(n, 0);
        self.parent.clear();
        self.nodes.clear();
        self.bbox.clear();
        self.removed.clear();
        self.removed.resize(n, false);
        if n > 0 {
            // median splits: the depth is at most ⌈log2 n⌉ + 1 levels
            let depth = (usize::BITS - n.leading_zeros()) as usize + 2;
            self.loose.clear();
            self.loose.resize(2 * k * depth, 0.0);
            let (lo, hi) = self.loose.split_at_mut(k);
            lo.fill(f64::INFINITY);
            hi[..k].fill(f64::NEG_INFINITY);
            for p in 0..n {
                for a in 0..k {
                    let v = self.points[p * k + a];
                    lo[a] = lo[a].min(v);
                    hi[a] = hi[a].max(v);
                }
            }
            self.build(0, n, usize::MAX, 0);
        }
    }

    /// Build the subtree over `perm[start..end]`. Its loose box (the parent's box cut at the
    /// split, used only to choose the split axis) is `loose` level `level`; the stored boxes are
    /// tight, computed at the leaves and merged upwards, so no level rescans all of its points.
    fn build(&mut self, start: usize, end: usize, parent: usize, level: usize) -> usize {
        let k = self.k;
        let id = self.nodes.len();
        self.nodes.push(Node {
            start,
            end,
            left: usize::MAX,
            right: usize::MAX,
            reach: 0.0,
            live: end - start,
        });
        self.parent.push(parent);
        self.bbox.extend(core::iter::repeat_n(f64::INFINITY, k));
        self.bbox.extend(core::iter::repeat_n(f64::NEG_INFINITY, k));
        if end - start <= LEAF {
            let mut reach = 0.0_f64;
            let (lo, hi) = self.bbox[2 * k * id..2 * k * (id + 1)].split_at_mut(k);
            for &p in &self.perm[start..end] {
                for a in 0..k {
                    let v = self.points[p * k + a];
                    lo[a] = lo[a].min(v);
                    hi[a] = hi[a].max(v);
                }
                if !self.reach.is_empty() {
                    reach = reach.max(self.reach[p]);
                }
                self.leaf_of[p] = id;
            }
            self.nodes[id].reach = reach;
            return id;
        }
        // split on the widest axis of the (loose) box, at the median
        let b = 2 * k * level;
        let mut axis = 0;
        let mut width = -1.0;
        for a in 0..k {
            let w = self.loose[b + k + a] - self.loose[b + a];
            if w > width {
                width = w;
                axis = a;
            }
        }
        let mid = start + (end - start) / 2;
        // the median by integer keys (the coordinate's total-order bits beside the index) in a
        // contiguous array: no indirect float comparisons (with them the builds' selections
        // take about 5 % of the N = 1000 scan)
        let keys = &mut self.keys;
        keys.clear();
        keys.extend(self.perm[start..end].iter().map(|&p| {
            let b = self.points[p * k + axis].to_bits();
            (if b >> 63 == 1 { !b } else { b | (1 << 63) }, p as u32)
        }));
        keys.select_nth_unstable(mid - start);
        for (slot, &(_, p)) in self.perm[start..end].iter_mut().zip(keys.iter()) {
            *slot = p as usize;
        }
        let cut = self.points[self.perm[mid] * k + axis];
        // the children's loose boxes, one after the other, at the next level
        self.loose.copy_within(b..b + 2 * k, b + 2 * k);
        self.loose[b + 2 * k + k + axis] = cut;
        let l = self.build(start, mid, id, level + 1);
        self.loose.copy_within(b..b + 2 * k, b + 2 * k);
        self.loose[b + 2 * k + axis] = cut;
        let r = self.build(mid, end, id, level + 1);
        self.nodes[id].left = l;
        self.nodes[id].right = r;
        self.nodes[id].reach = self.nodes[l].reach.max(self.nodes[r].reach);
        for a in 0..k {
            let lo_v = self.bbox[2 * k * l + a].min(self.bbox[2 * k * r + a]);
            let hi_v = self.bbox[2 * k * l + k + a].max(self.bbox[2 * k * r + k + a]);
            self.bbox[2 * k * id + a] = lo_v;
            self.bbox[2 * k * id + k + a] = hi_v;
        }
        id
    }

    /// Squared distance from `q` to the bounding box of node `id` (`K` = k, or 0: read `self.k`).
    #[inline(always)]
    fn box_dist2<const K: usize>(&self, id: usize, q: &[f64]) -> f64 {
        let k = if K > 0 { K } else { self.k };
        let lo = &self.bbox[2 * k * id..2 * k * id + k];
        let hi = &self.bbox[2 * k * id + k..2 * k * id + 2 * k];
        let q = &q[..k];
        // branchless (at most one of the two gaps is positive)
        sum_sq::<K>(k, |a| (lo[a] - q[a]).max(0.0) + (q[a] - hi[a]).max(0.0))
    }

    #[inline(always)]
    fn dist2<const K: usize>(&self, p: usize, q: &[f64]) -> f64 {
        let k = if K > 0 { K } else { self.k };
        let x = &self.points[p * k..p * k + k];
        let q = &q[..k];
        sum_sq::<K>(k, |a| x[a] - q[a])
    }

    /// Indices (appended to `out`, unsorted) of live points within Euclidean distance `radius`
    /// of `q`. `stack` is scratch.
    pub fn within(&self, q: &[f64], radius: f64, out: &mut Vec<usize>, stack: &mut Vec<usize>) {
        match self.k {
            2 => self.within_k::<2>(q, radius, out, stack),
            3 => self.within_k::<3>(q, radius, out, stack),
            _ => self.within_k::<0>(q, radius, out, stack),
        }
    }

    fn within_k<const K: usize>(
        &self,
        q: &[f64],
        radius: f64,
        out: &mut Vec<usize>,
        stack: &mut Vec<usize>,
    ) {
        if self.nodes.is_empty() {
            return;
        }
        let r2 = radius * radius;
        stack.clear();
        stack.push(0);
        while let Some(id) = stack.pop() {
            let node = &self.nodes[id];
            if node.live == 0
                || self.box_dist2::<K>(id, q).partial_cmp(&r2) == Some(core::cmp::Ordering::Greater)
            {
                continue;
            }
            if node.left == usize::MAX {
                for &p in &self.perm[node.start..node.end] {
                    if !self.removed[p] && self.dist2::<K>(p, q) <= r2 {
                        out.push(p);
                    }
                }
            } else {
                stack.push(node.right);
                stack.push(node.left);
            }
        }
    }

    /// Indices (appended to `out`, unsorted) of live points `p` with `‖x_p − q‖ ≤ reach_p`.
    pub fn reaching(&self, q: &[f64], out: &mut Vec<usize>, stack: &mut Vec<usize>) {
        match self.k {
            3 => self.reaching_k::<3>(q, out, stack),
            4 => self.reaching_k::<4>(q, out, stack),
            6 => self.reaching_k::<6>(q, out, stack),
            _ => self.reaching_k::<0>(q, out, stack),
        }
    }

    fn reaching_k<const K: usize>(&self, q: &[f64], out: &mut Vec<usize>, stack: &mut Vec<usize>) {
        if self.nodes.is_empty() {
            return;
        }
        stack.clear();
        stack.push(0);
        while let Some(id) = stack.pop() {
            let node = &self.nodes[id];
            let r = node.reach;
            if node.live == 0
                || self.box_dist2::<K>(id, q).partial_cmp(&(r * r))
                    == Some(core::cmp::Ordering::Greater)
            {
                continue;
            }
            if node.left == usize::MAX {
                for &p in &self.perm[node.start..node.end] {
                    let rp = self.reach[p];
                    if !self.removed[p] && self.dist2::<K>(p, q) <= rp * rp {
                        out.push(p);
                    }
                }
            } else {
                stack.push(node.right);
                stack.push(node.left);
            }
        }
    }

    /// Mark point `p` removed (idempotent).
    pub fn remove(&mut self, p: usize) {
        if p >= self.removed.len() || self.removed[p] {
            return;
        }
        self.removed[p] = true;
        let mut id = self.leaf_of[p];
        while id != usize::MAX {
            self.nodes[id].live -= 1;
            id = self.parent[id];
        }
    }
}

/// `Σ_a e(a)²` over `a < k` in two interleaved partial sums (a short dependency chain). The box
/// and the point distances both use it: with the same order of terms, rounding is monotone, so a
/// point's distance is never below its box's and the box test never prunes a point that passes.
#[inline(always)]
fn sum_sq<const K: usize>(k: usize, e: impl Fn(usize) -> f64) -> f64 {
    let k = if K > 0 { K } else { k };
    let (mut s0, mut s1) = (0.0, 0.0);
    let mut a = 0;
    while a + 1 < k {
        let (x, y) = (e(a), e(a + 1));
        s0 += x * x;
        s1 += y * y;
        a += 2;
    }
    if a < k {
        let x = e(a);
        s0 += x * x;
    }
    s0 + s1
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_rebuilt_tree_answers_like_a_new_one() {
        // one tree reused over point sets of varying sizes (with removals in between), as a
        // filter does every scan: no stale removal flag, reach or box may leak into the next set
        let mut s = crate::testing::Lcg(3);
        let mut t = KdTree::default();
        let (mut out, mut st) = (Vec::new(), Vec::new());
        for &n in &[300usize, 40, 0, 1, 17, 500] {
            let k = 3;
            let pts: Vec<f64> = (0..n * k).map(|_| s.next() * 20.0 - 10.0).collect();
            let reach: Vec<f64> = (0..n).map(|_| s.next() * 2.0).collect();
            t.rebuild(&pts, k, &reach);
            let mut fresh = KdTree::new(&pts, k, &reach);
            for trial in 0..30 {
                let q: Vec<f64> = (0..k).map(|_| s.next() * 20.0 - 10.0).collect();
                let rad = s.next() * 4.0;
                {
                    let (a, b) = (&t, &fresh);
                    let mut x = Vec::new();
                    out.clear();
                    a.within(&q, rad, &mut out, &mut st);
                    b.within(&q, rad, &mut x, &mut st);
                    out.sort_unstable();
                    x.sort_unstable();
                    assert_eq!(out, x);
                    out.clear();
                    x.clear();
                    a.reaching(&q, &mut out, &mut st);
                    b.reaching(&q, &mut x, &mut st);
                    out.sort_unstable();
                    x.sort_unstable();
                    assert_eq!(out, x);
                }
                if trial % 4 == 0 && n > 0 {
                    let p = (s.next() * n as f64) as usize % n;
                    t.remove(p);
                    fresh.remove(p);
                }
            }
            // after the removals, the answers are the brute-force ones over the live points
            let q = [0.0, 0.0, 0.0];
            out.clear();
            t.within(&q, 5.0, &mut out, &mut st);
            out.sort_unstable();
            let want: Vec<usize> = (0..n)
                .filter(|&p| {
                    !t.removed[p] && (0..k).map(|a| pts[p * k + a].powi(2)).sum::<f64>() <= 25.0
                })
                .collect();
            assert_eq!(out, want);
        }
    }

    #[test]
    fn queries_equal_brute_force() {
        let mut s = crate::testing::Lcg(7);
        for &(n, k) in &[(1usize, 1usize), (5, 2), (100, 3), (700, 6)] {
            let pts: Vec<f64> = (0..n * k).map(|_| s.next() * 10.0 - 5.0).collect();
            let reach: Vec<f64> = (0..n).map(|_| s.next() * 2.0).collect();
            let mut t = KdTree::new(&pts, k, &reach);
            let mut out = Vec::new();
            let mut st = Vec::new();
            for trial in 0..40 {
                let q: Vec<f64> = (0..k).map(|_| s.next() * 10.0 - 5.0).collect();
                let rad = s.next() * 3.0;
                let d2 = |p: usize| -> f64 {
                    (0..k).map(|a| (pts[p * k + a] - q[a]).powi(2)).sum::<f64>()
                };
                out.clear();
                t.within(&q, rad, &mut out, &mut st);
                out.sort_unstable();
                let want: Vec<usize> = (0..n)
                    .filter(|&p| !t.removed[p] && d2(p) <= rad * rad)
                    .collect();
                assert_eq!(out, want);
                out.clear();
                t.reaching(&q, &mut out, &mut st);
                out.sort_unstable();
                let want: Vec<usize> = (0..n)
                    .filter(|&p| !t.removed[p] && d2(p) <= reach[p] * reach[p])
                    .collect();
                assert_eq!(out, want);
                if trial % 3 == 0 {
                    t.remove((s.next() * n as f64) as usize % n);
                }
            }
        }
    }
}
