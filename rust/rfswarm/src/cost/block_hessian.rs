//! The block-sparse Hessian of the truncated RFS cost: d×d diagonal blocks and one symmetric
//! off-diagonal block per kept f–f pair.

use super::*;

/// A symmetric J·d × J·d matrix stored as J diagonal d×d blocks plus, for each kept pair
/// (a, b) with a < b, the block `H[a, b] = H[b, a]` (symmetric itself: an f–f overlap depends on
/// the difference of the two means only, so its mixed derivative is minus the second derivative,
/// which is symmetric).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BlockHessian {
    pub(super) d: usize,
    pub(super) n: usize,
    /// diagonal blocks, J·d² values (row-major per block)
    pub(super) diag: Vec<f64>,
    /// the kept pairs (a, b), a < b, sorted
    pub(super) pairs: Vec<[u32; 2]>,
    /// the off-diagonal block of each pair, d² values each
    pub(super) blocks: Vec<f64>,
}

impl BlockHessian {
    /// Block size d.
    pub fn block_dim(&self) -> usize {
        self.d
    }
    /// Number of block rows J.
    pub fn n_block_rows(&self) -> usize {
        self.n
    }
    /// The diagonal blocks (J·d², row-major per block).
    pub fn diagonal_blocks(&self) -> &[f64] {
        &self.diag
    }
    /// The kept pairs `(a, b)`, `a < b`, in sorted order.
    pub fn pairs(&self) -> &[[u32; 2]] {
        &self.pairs
    }
    /// The off-diagonal block of each pair (d² values each, symmetric).
    pub fn pair_blocks(&self) -> &[f64] {
        &self.blocks
    }
    /// Stored blocks counting both triangles: J + 2·pairs.
    pub fn n_stored_blocks(&self) -> usize {
        self.n + 2 * self.pairs.len()
    }

    pub(super) fn reset(&mut self, n: usize, d: usize) {
        self.d = d;
        self.n = n;
        self.diag.clear();
        self.diag.resize(n * d * d, 0.0);
        self.pairs.clear();
        self.blocks.clear();
    }

    /// `y += s · H x` (x, y: J·d).
    pub fn apply_add(&self, x: &[f64], y: &mut [f64], s: f64) {
        let (d, dd) = (self.d, self.d * self.d);
        for a in 0..self.n {
            let blk = &self.diag[a * dd..(a + 1) * dd];
            let xa = &x[a * d..(a + 1) * d];
            for r in 0..d {
                let row = &blk[r * d..(r + 1) * d];
                let mut acc = 0.0;
                for c in 0..d {
                    acc += row[c] * xa[c];
                }
                y[a * d + r] += s * acc;
            }
        }
        for (p, &[a, b]) in self.pairs.iter().enumerate() {
            let (a, b) = (a as usize, b as usize);
            let blk = &self.blocks[p * dd..(p + 1) * dd];
            for r in 0..d {
                let row = &blk[r * d..(r + 1) * d];
                let (mut ya, mut yb) = (0.0, 0.0);
                for c in 0..d {
                    ya += row[c] * x[b * d + c];
                    yb += row[c] * x[a * d + c];
                }
                y[a * d + r] += s * ya;
                y[b * d + r] += s * yb;
            }
        }
    }

    /// The dense matrix, (J·d)² values row-major.
    pub fn to_dense(&self) -> Result<Vec<f64>> {
        let nd = self.n * self.d;
        let len = crate::budget::count(&[nd, nd], "Hessian (dense form of the block Hessian)")?;
        let mut h = crate::budget::try_vec(len, 0.0, "Hessian (dense form of the block Hessian)")?;
        let (d, dd) = (self.d, self.d * self.d);
        let mut put = |a: usize, b: usize, blk: &[f64]| {
            for r in 0..d {
                h[(a * d + r) * nd + b * d..(a * d + r) * nd + b * d + d]
                    .copy_from_slice(&blk[r * d..(r + 1) * d]);
            }
        };
        for a in 0..self.n {
            put(a, a, &self.diag[a * dd..(a + 1) * dd]);
        }
        for (p, &[a, b]) in self.pairs.iter().enumerate() {
            let blk = &self.blocks[p * dd..(p + 1) * dd];
            put(a as usize, b as usize, blk);
            put(b as usize, a as usize, blk);
        }
        Ok(h)
    }

    /// Block compressed sparse rows (`scipy.sparse.bsr_array((data, indices, indptr))`): block
    /// row pointers (J + 1), block column indices and the blocks (d² each, row-major), columns
    /// sorted within each block row.
    pub fn to_bsr(&self) -> (Vec<usize>, Vec<usize>, Vec<f64>) {
        let (n, dd) = (self.n, self.d * self.d);
        // entries per block row: the diagonal plus both ends of every pair
        let mut count = vec![1usize; n];
        for &[a, b] in &self.pairs {
            count[a as usize] += 1;
            count[b as usize] += 1;
        }
        let mut indptr = vec![0usize; n + 1];
        for a in 0..n {
            indptr[a + 1] = indptr[a] + count[a];
        }
        let nnz = indptr[n];
        // (column, source) per entry; source: usize::MAX for the diagonal, else the pair index
        let mut entries: Vec<(usize, usize)> = vec![(0, 0); nnz];
        let mut fill = indptr.clone();
        for a in 0..n {
            entries[fill[a]] = (a, usize::MAX);
            fill[a] += 1;
        }
        for (p, &[a, b]) in self.pairs.iter().enumerate() {
            let (a, b) = (a as usize, b as usize);
            entries[fill[a]] = (b, p);
            fill[a] += 1;
            entries[fill[b]] = (a, p);
            fill[b] += 1;
        }
        let mut indices = Vec::with_capacity(nnz);
        let mut data = Vec::with_capacity(nnz * dd);
        for a in 0..n {
            let row = &mut entries[indptr[a]..indptr[a + 1]];
            row.sort_unstable_by_key(|e| e.0);
            for &(c, src) in row.iter() {
                indices.push(c);
                if src == usize::MAX {
                    data.extend_from_slice(&self.diag[a * dd..(a + 1) * dd]);
                } else {
                    data.extend_from_slice(&self.blocks[src * dd..(src + 1) * dd]);
                }
            }
        }
        (indptr, indices, data)
    }
}
