//! Block-sparse storage: symmetric state weights (`SymBlocks`) and gains (`BlockRows`), both
//! convertible from and to block compressed sparse rows (`scipy.sparse.bsr_array`).

use super::*;

/// A symmetric `n·d × n·d` matrix of `d × d` blocks: the diagonal blocks and, for each coupled
/// pair `(a, b)` with `a < b`, the block `H[a, b]` (then `H[b, a] = H[a, b]ᵀ`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SymBlocks {
    pub(super) n: usize,
    pub(super) d: usize,
    /// n·d² values, row-major per block
    pub(super) diag: Vec<f64>,
    /// coupled pairs (a, b), a < b, sorted
    pub(super) pairs: Vec<[u32; 2]>,
    /// the upper block `H[a, b]` of each pair, d² values each
    pub(super) upper: Vec<f64>,
}

/// Sorted (column, source offset) entries of one block row of a BSR matrix.
fn bsr_rows(
    arg: &str,
    n: usize,
    nnzb: usize,
    indptr: &[usize],
    indices: &[usize],
    m: usize,
) -> Result<()> {
    if indptr.len() != n + 1 || indptr[0] != 0 || indptr[n] != nnzb || indices.len() != nnzb {
        return Err(shape_err(
            arg,
            format!("block row pointers of length {} ending at {nnzb}", n + 1),
            format!(
                "{} pointers, {} column indices",
                indptr.len(),
                indices.len()
            ),
        ));
    }
    for a in 0..n {
        if indptr[a] > indptr[a + 1] {
            return Err(invalid(arg, "block row pointers are not non-decreasing"));
        }
        let row = &indices[indptr[a]..indptr[a + 1]];
        if row.iter().any(|&c| c >= m) {
            return Err(invalid(
                arg,
                format!("block column index out of range (≥ {m})"),
            ));
        }
        if row.windows(2).any(|w| w[0] >= w[1]) {
            return Err(invalid(
                arg,
                "block column indices must be sorted and unique within each block row \
                 (scipy: .sort_indices(), .sum_duplicates())",
            ));
        }
    }
    Ok(())
}

impl SymBlocks {
    /// Number of block rows.
    pub fn n_blocks(&self) -> usize {
        self.n
    }
    /// Block size d.
    pub fn block_dim(&self) -> usize {
        self.d
    }
    /// The coupled pairs `(a, b)`, `a < b`.
    pub fn pairs(&self) -> &[[u32; 2]] {
        &self.pairs
    }
    /// The diagonal blocks (n·d², row-major per block).
    pub fn diagonal_blocks(&self) -> &[f64] {
        &self.diag
    }
    /// The upper block `H[a, b]` of each pair (d² each, row-major).
    pub fn upper_blocks(&self) -> &[f64] {
        &self.upper
    }

    /// From the RFS cost's block Hessian (its pair blocks are symmetric).
    pub fn from_block_hessian(h: &BlockHessian) -> Self {
        Self {
            n: h.n_block_rows(),
            d: h.block_dim(),
            diag: h.diagonal_blocks().to_vec(),
            pairs: h.pairs().to_vec(),
            upper: h.pair_blocks().to_vec(),
        }
    }

    /// From block compressed sparse rows of `d × d` blocks (`indptr`: n + 1 block row
    /// pointers; `indices`: sorted block columns per row; `data`: the blocks, d² each,
    /// row-major). The matrix must be square and symmetric to `1e-10` relative to its largest
    /// entry (a missing mirror block counts as zero), every diagonal block present and finite.
    pub fn from_bsr(
        arg: &str,
        d: usize,
        indptr: &[usize],
        indices: &[usize],
        data: &[f64],
    ) -> Result<Self> {
        if d == 0 || indptr.is_empty() {
            return Err(shape_err(
                arg,
                "a non-empty matrix of d×d blocks, d ≥ 1",
                "empty",
            ));
        }
        let n = indptr.len() - 1;
        let dd = d * d;
        let nnzb = indices.len();
        if data.len() != nnzb * dd {
            return Err(shape_err(
                arg,
                format!("{nnzb} blocks of {d}×{d}"),
                format!("{} values", data.len()),
            ));
        }
        bsr_rows(arg, n, nnzb, indptr, indices, n)?;
        check_finite(arg, data)?;
        let scale = data.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let tol = 1e-10 * scale;
        let mut diag = crate::budget::try_vec(n * dd, 0.0, "the diagonal blocks")?;
        let mut have_diag = vec![false; n];
        // upper entries (a, b, offset) and lower ones keyed by their mirror (b, a, offset)
        let mut up: Vec<(u32, u32, usize)> = Vec::new();
        let mut lo: Vec<(u32, u32, usize)> = Vec::new();
        for a in 0..n {
            for p in indptr[a]..indptr[a + 1] {
                let b = indices[p];
                match a.cmp(&b) {
                    core::cmp::Ordering::Equal => {
                        diag[a * dd..(a + 1) * dd].copy_from_slice(&data[p * dd..(p + 1) * dd]);
                        have_diag[a] = true;
                    }
                    core::cmp::Ordering::Less => up.push((a as u32, b as u32, p)),
                    core::cmp::Ordering::Greater => lo.push((b as u32, a as u32, p)),
                }
            }
        }
        if let Some(a) = have_diag.iter().position(|h| !h) {
            return Err(invalid(arg, format!("diagonal block {a} is missing")));
        }
        for a in 0..n {
            let blk = &diag[a * dd..(a + 1) * dd];
            for r in 0..d {
                for c in 0..r {
                    if (blk[r * d + c] - blk[c * d + r]).abs() > tol {
                        return Err(Error::NotSymmetric {
                            arg: arg.into(),
                            index: 0,
                        });
                    }
                }
            }
        }
        lo.sort_unstable();
        // upper is sorted already (rows ascending, columns sorted within a row)
        let mut pairs = Vec::with_capacity(up.len().max(lo.len()));
        let mut upper = Vec::with_capacity(up.len().max(lo.len()) * dd);
        let (mut i, mut j) = (0, 0);
        let zero = vec![0.0; dd];
        while i < up.len() || j < lo.len() {
            let ku = up.get(i).map(|e| (e.0, e.1));
            let kl = lo.get(j).map(|e| (e.0, e.1));
            let (key, u_off, l_off) = match (ku, kl) {
                (Some(x), Some(y)) if x == y => {
                    i += 1;
                    j += 1;
                    (x, Some(up[i - 1].2), Some(lo[j - 1].2))
                }
                (Some(x), Some(y)) if x < y => {
                    i += 1;
                    (x, Some(up[i - 1].2), None)
                }
                (Some(x), None) => {
                    i += 1;
                    (x, Some(up[i - 1].2), None)
                }
                (_, Some(y)) => {
                    j += 1;
                    (y, None, Some(lo[j - 1].2))
                }
                (None, None) => break,
            };
            let ub = u_off.map_or(&zero[..], |p| &data[p * dd..(p + 1) * dd]);
            let lb = l_off.map_or(&zero[..], |p| &data[p * dd..(p + 1) * dd]);
            // H[b, a] must be H[a, b]ᵀ
            for r in 0..d {
                for c in 0..d {
                    if (ub[r * d + c] - lb[c * d + r]).abs() > tol {
                        return Err(Error::NotSymmetric {
                            arg: arg.into(),
                            index: 0,
                        });
                    }
                }
            }
            if ub.iter().all(|v| *v == 0.0) {
                continue; // an explicit zero pair: no coupling
            }
            pairs.push([key.0, key.1]);
            upper.extend_from_slice(ub);
        }
        Ok(Self {
            n,
            d,
            diag,
            pairs,
            upper,
        })
    }

    /// Block compressed sparse rows: `(indptr, indices, data)`, columns sorted in each row.
    pub fn to_bsr(&self) -> (Vec<usize>, Vec<usize>, Vec<f64>) {
        let (n, d, dd) = (self.n, self.d, self.d * self.d);
        let adj = self.adjacency();
        let mut indptr = Vec::with_capacity(n + 1);
        indptr.push(0);
        let mut indices = Vec::new();
        let mut data = Vec::new();
        for a in 0..n {
            let mut row: Vec<(usize, usize, bool)> = adj[a]
                .iter()
                .map(|&(b, p)| (b as usize, p as usize, a < b as usize))
                .collect();
            row.push((a, usize::MAX, true));
            row.sort_unstable();
            for (b, p, is_upper) in row {
                indices.push(b);
                if p == usize::MAX {
                    data.extend_from_slice(&self.diag[a * dd..(a + 1) * dd]);
                } else if is_upper {
                    data.extend_from_slice(&self.upper[p * dd..(p + 1) * dd]);
                } else {
                    let u = &self.upper[p * dd..(p + 1) * dd];
                    for r in 0..d {
                        for c in 0..d {
                            data.push(u[c * d + r]);
                        }
                    }
                }
            }
            indptr.push(indices.len());
        }
        (indptr, indices, data)
    }

    /// For each block row, its coupled rows and the pair index: `adj[a] = [(b, p), ...]`,
    /// sorted by b.
    pub fn adjacency(&self) -> Vec<Vec<(u32, u32)>> {
        let mut adj = vec![Vec::new(); self.n];
        for (p, &[a, b]) in self.pairs.iter().enumerate() {
            adj[a as usize].push((b, p as u32));
            adj[b as usize].push((a, p as u32));
        }
        for row in &mut adj {
            row.sort_unstable();
        }
        adj
    }

    /// `y = H x` (x, y: n·d).
    pub fn apply(&self, x: &[f64], y: &mut [f64]) {
        let (d, dd) = (self.d, self.d * self.d);
        for a in 0..self.n {
            gemv(
                &self.diag[a * dd..(a + 1) * dd],
                &x[a * d..(a + 1) * d],
                &mut y[a * d..(a + 1) * d],
                d,
                d,
                false,
            );
        }
        for (p, &[a, b]) in self.pairs.iter().enumerate() {
            let (a, b) = (a as usize, b as usize);
            let u = &self.upper[p * dd..(p + 1) * dd];
            let (xa, xb) = (&x[a * d..(a + 1) * d], &x[b * d..(b + 1) * d]);
            let mut ya = vec![0.0; d];
            let mut yb = vec![0.0; d];
            gemv(u, xb, &mut ya, d, d, false);
            gemv_t(u, xa, &mut yb, d, d);
            for r in 0..d {
                y[a * d + r] += ya[r];
                y[b * d + r] += yb[r];
            }
        }
    }

    /// A lower bound on the smallest eigenvalue by block Gershgorin discs:
    /// `min_a λ_min(H_aa) − Σ_{b ≠ a} ‖H_ab‖_F` (the Frobenius norm bounds the spectral one).
    pub fn gershgorin_lower_bound(&self) -> Result<f64> {
        let (d, dd) = (self.d, self.d * self.d);
        let mut off = vec![0.0; self.n];
        for (p, &[a, b]) in self.pairs.iter().enumerate() {
            let f = self.upper[p * dd..(p + 1) * dd]
                .iter()
                .map(|v| v * v)
                .sum::<f64>();
            let f = crate::math::sqrt(f);
            off[a as usize] += f;
            off[b as usize] += f;
        }
        let mut lo = f64::INFINITY;
        for a in 0..self.n {
            let (w, _) = sym_eig(&self.diag[a * dd..(a + 1) * dd], d)?;
            lo = lo.min(w[0] - off[a]);
        }
        Ok(lo)
    }

    /// The dense principal submatrix on the sorted block rows `rows` (`(|rows|·d)²` values).
    pub(super) fn principal(&self, rows: &[u32], adj: &[Vec<(u32, u32)>], out: &mut Vec<f64>) {
        let (d, dd) = (self.d, self.d * self.d);
        let m = rows.len();
        let nd = m * d;
        out.clear();
        out.resize(nd * nd, 0.0);
        for (ia, &a) in rows.iter().enumerate() {
            let a = a as usize;
            let blk = &self.diag[a * dd..(a + 1) * dd];
            for r in 0..d {
                out[(ia * d + r) * nd + ia * d..(ia * d + r) * nd + ia * d + d]
                    .copy_from_slice(&blk[r * d..(r + 1) * d]);
            }
            for &(b, p) in &adj[a] {
                let Ok(ib) = rows.binary_search(&b) else {
                    continue;
                };
                let u = &self.upper[p as usize * dd..(p as usize + 1) * dd];
                let transpose = (b as usize) < a; // H[a, b] = upper(b, a)ᵀ
                for r in 0..d {
                    for c in 0..d {
                        let v = if transpose {
                            u[c * d + r]
                        } else {
                            u[r * d + c]
                        };
                        out[(ia * d + r) * nd + ib * d + c] = v;
                    }
                }
            }
        }
    }
}

/// A gain of `n` block rows of `nu × nx` blocks over `m` block columns, in block compressed
/// sparse rows: row i's blocks `F_ij` for `j` in `indices[indptr[i]..indptr[i + 1]]` (sorted).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BlockRows {
    pub(super) nu: usize,
    pub(super) nx: usize,
    pub(super) m: usize,
    pub(super) indptr: Vec<usize>,
    pub(super) indices: Vec<usize>,
    pub(super) data: Vec<f64>,
}

impl BlockRows {
    /// Checked from its parts (`arg` names the gain in errors); `m` block columns.
    pub fn from_bsr(
        arg: &str,
        nu: usize,
        nx: usize,
        m: usize,
        indptr: Vec<usize>,
        indices: Vec<usize>,
        data: Vec<f64>,
    ) -> Result<Self> {
        if nu == 0 || nx == 0 || indptr.is_empty() {
            return Err(shape_err(
                arg,
                "blocks of nu×nx, nu, nx ≥ 1, and ≥ 1 block row",
                "empty",
            ));
        }
        let n = indptr.len() - 1;
        let nnzb = indices.len();
        if data.len() != nnzb * nu * nx {
            return Err(shape_err(
                arg,
                format!("{nnzb} blocks of {nu}×{nx}"),
                format!("{} values", data.len()),
            ));
        }
        bsr_rows(arg, n, nnzb, &indptr, &indices, m)?;
        check_finite(arg, &data)?;
        Ok(Self {
            nu,
            nx,
            m,
            indptr,
            indices,
            data,
        })
    }
    /// Number of block rows (agents whose controls the gain computes).
    pub fn n_rows(&self) -> usize {
        self.indptr.len() - 1
    }
    /// Number of block columns (agents whose states it reads).
    pub fn n_cols(&self) -> usize {
        self.m
    }
    /// `(nu, nx)`.
    pub fn block_shape(&self) -> (usize, usize) {
        (self.nu, self.nx)
    }
    /// Block row pointers, block column indices and blocks (nu·nx each, row-major).
    pub fn parts(&self) -> (&[usize], &[usize], &[f64]) {
        (&self.indptr, &self.indices, &self.data)
    }
    /// Entries that are not zero.
    pub fn nnz(&self) -> usize {
        self.data.iter().filter(|v| **v != 0.0).count()
    }
    /// Whether every stored block off the diagonal is zero (a decentralized gain).
    pub fn is_block_diagonal(&self) -> bool {
        let bs = self.nu * self.nx;
        (0..self.n_rows()).all(|i| {
            (self.indptr[i]..self.indptr[i + 1]).all(|p| {
                self.indices[p] == i || self.data[p * bs..(p + 1) * bs].iter().all(|v| *v == 0.0)
            })
        })
    }
    /// Row i's blocks: `(columns, blocks)`.
    pub(super) fn row(&self, i: usize) -> (&[usize], &[f64]) {
        let bs = self.nu * self.nx;
        let (s, e) = (self.indptr[i], self.indptr[i + 1]);
        (&self.indices[s..e], &self.data[s * bs..e * bs])
    }
    /// `y = F x` (x: m·nx, y: n·nu).
    pub fn apply(&self, x: &[f64], y: &mut [f64]) {
        let (nu, nx) = (self.nu, self.nx);
        for i in 0..self.n_rows() {
            let yi = &mut y[i * nu..(i + 1) * nu];
            yi.fill(0.0);
            let (cols, blocks) = self.row(i);
            for (q, &j) in cols.iter().enumerate() {
                gemv(
                    &blocks[q * nu * nx..(q + 1) * nu * nx],
                    &x[j * nx..(j + 1) * nx],
                    yi,
                    nu,
                    nx,
                    true,
                );
            }
        }
    }
    /// `y = Fᵀ v` (v: n·nu, y: m·nx).
    pub fn apply_transpose(&self, v: &[f64], y: &mut [f64]) {
        let (nu, nx) = (self.nu, self.nx);
        y.fill(0.0);
        for i in 0..self.n_rows() {
            let vi = &v[i * nu..(i + 1) * nu];
            let (cols, blocks) = self.row(i);
            for (q, &j) in cols.iter().enumerate() {
                gemv_t(
                    &blocks[q * nu * nx..(q + 1) * nu * nx],
                    vi,
                    &mut y[j * nx..(j + 1) * nx],
                    nu,
                    nx,
                );
            }
        }
    }
}

/// `y (+)= M x` for a row-major `r × c` block (`add`: accumulate, else overwrite).
pub(super) fn gemv(m: &[f64], x: &[f64], y: &mut [f64], r: usize, c: usize, add: bool) {
    for i in 0..r {
        let row = &m[i * c..(i + 1) * c];
        let mut acc = 0.0;
        for k in 0..c {
            acc += row[k] * x[k];
        }
        if add {
            y[i] += acc;
        } else {
            y[i] = acc;
        }
    }
}

/// `y += Mᵀ v` for a row-major `r × c` block.
pub(super) fn gemv_t(m: &[f64], v: &[f64], y: &mut [f64], r: usize, c: usize) {
    for i in 0..r {
        let row = &m[i * c..(i + 1) * c];
        for k in 0..c {
            y[k] += row[k] * v[i];
        }
    }
}

/// Eigenvalues (ascending) and eigenvectors (columns, row-major d×d) of a symmetric block.
pub(super) fn sym_eig(m: &[f64], d: usize) -> Result<(Vec<f64>, Vec<f64>)> {
    let a = Mat::<f64>::from_fn(d, d, |i, j| 0.5 * (m[i * d + j] + m[j * d + i]));
    let e = a
        .self_adjoint_eigen(faer::Side::Lower)
        .map_err(|_| Error::NoConvergence {
            method: "symmetric eigendecomposition of a block".into(),
            iterations: 0,
            residual: f64::NAN,
        })?;
    let w: Vec<f64> = (0..d).map(|i| e.S()[i]).collect();
    let u = e.U();
    let mut v = vec![0.0; d * d];
    for i in 0..d {
        for j in 0..d {
            v[i * d + j] = u[(i, j)];
        }
    }
    Ok((w, v))
}
