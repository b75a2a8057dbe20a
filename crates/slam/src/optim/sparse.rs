//! Sparse symmetric positive-definite solves for the large problems of the back end: the
//! reduced camera system of a global BA over a long sequence and the essential graph of a loop
//! closed after thousands of keyframes (a KITTI 00 map has ~2000).
//!
//! A symmetric matrix `A` (n × n) is given by its lower triangle as `(row, col, value)`
//! entries with `row ≥ col` ([`LowerTriplets`]; entries at the same position are summed); `A x
//! = b` is solved by faer's sparse Cholesky `A = L Lᵀ` (its fill-reducing ordering and
//! supernodal/simplicial choice are faer's). Dense storage of the same systems would take
//! `8 n²` bytes: 1.2 GB for the 12 000 unknowns of a 2000-keyframe global BA, where the
//! sparse factor of a trajectory's banded-plus-loops structure is a few MB.
//!
//! The callers keep their dense Cholesky below a size (small problems: the same arithmetic and
//! the same bits as before) and switch to this one above it.

use faer::linalg::solvers::Solve;
use faer::sparse::{SparseColMat, Triplet};
use faer::{Mat, Side};

/// The lower triangle of a symmetric matrix, entry by entry.
#[derive(Debug, Clone, Default)]
pub struct LowerTriplets {
    n: usize,
    entries: Vec<Triplet<usize, usize, f64>>,
}

impl LowerTriplets {
    /// An empty n × n matrix.
    pub fn new(n: usize) -> Self {
        Self {
            n,
            entries: Vec::new(),
        }
    }

    /// Order of the matrix.
    pub fn n(&self) -> usize {
        self.n
    }

    /// Reserves room for `k` more entries.
    pub fn reserve(&mut self, k: usize) {
        self.entries.reserve(k);
    }

    /// Adds `value` at (`row`, `col`); `row ≥ col` (an upper-triangle entry is mirrored).
    pub fn add(&mut self, row: usize, col: usize, value: f64) {
        let (row, col) = if row >= col { (row, col) } else { (col, row) };
        self.entries.push(Triplet::new(row, col, value));
    }

    /// Adds the k × k block `block` (column-major) at block position (`r0`, `c0`) (first row and
    /// column): only its lower triangle when the block is on the diagonal (`r0 == c0`).
    pub fn add_block(&mut self, r0: usize, c0: usize, k: usize, block: &[f64]) {
        for c in 0..k {
            for r in 0..k {
                if r0 == c0 && r < c {
                    continue;
                }
                self.entries
                    .push(Triplet::new(r0 + r, c0 + c, block[c * k + r]));
            }
        }
    }

    /// Solves `A x = b` by sparse Cholesky; `None` when `A` is not positive definite (or the
    /// solution is not finite).
    pub fn solve(&self, b: &[f64]) -> Option<Vec<f64>> {
        if b.len() != self.n {
            return None;
        }
        if self.n == 0 {
            return Some(Vec::new());
        }
        let a = SparseColMat::<usize, f64>::try_new_from_triplets(self.n, self.n, &self.entries)
            .ok()?;
        let llt = a.sp_cholesky(Side::Lower).ok()?;
        let mut x = Mat::<f64>::from_fn(self.n, 1, |r, _| b[r]);
        llt.solve_in_place(x.as_mut());
        let x: Vec<f64> = (0..self.n).map(|r| x[(r, 0)]).collect();
        x.iter().all(|v| v.is_finite()).then_some(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A random sparse SPD matrix (a chain with a few long-range links, as a trajectory with
    /// loops), checked against faer's dense Cholesky of the same matrix.
    #[test]
    fn matches_the_dense_solution_and_sums_duplicates() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (blocks, k) = (60, 6);
        let n = blocks * k;
        let mut dense = Mat::<f64>::zeros(n, n);
        let mut t = LowerTriplets::new(n);
        let mut link = |a: usize, b: usize, t: &mut LowerTriplets, dense: &mut Mat<f64>| {
            // J = random k×k, add [JᵀJ, −JᵀJ; −JᵀJ, JᵀJ] + 0.1 I on the two blocks.
            let j: Vec<f64> = (0..k * k).map(|_| rng.random_range(-1.0..1.0)).collect();
            let mut jtj = vec![0.0; k * k];
            for c in 0..k {
                for r in 0..k {
                    jtj[c * k + r] = (0..k).map(|i| j[r * k + i] * j[c * k + i]).sum::<f64>()
                        + if r == c { 0.1 } else { 0.0 };
                }
            }
            let neg: Vec<f64> = jtj.iter().map(|v| -v).collect();
            for (r0, c0, blk) in [(a, a, &jtj), (b, b, &jtj), (b.max(a), a.min(b), &neg)] {
                t.add_block(r0 * k, c0 * k, k, blk);
                for c in 0..k {
                    for r in 0..k {
                        dense[(r0 * k + r, c0 * k + c)] += blk[c * k + r];
                        if r0 != c0 {
                            dense[(c0 * k + c, r0 * k + r)] += blk[c * k + r];
                        }
                    }
                }
            }
        };
        for i in 0..blocks - 1 {
            link(i, i + 1, &mut t, &mut dense);
        }
        for (a, b) in [(0, 59), (10, 40), (5, 33)] {
            link(a, b, &mut t, &mut dense);
        }
        // A prior on block 0 makes the chain definite; added as two halves (duplicates).
        for i in 0..k {
            t.add(i, i, 0.5);
            t.add(i, i, 0.5);
            dense[(i, i)] += 1.0;
        }
        let b: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let x = t.solve(&b).expect("positive definite");
        let llt = dense.llt(Side::Lower).unwrap();
        let mut xd = Mat::<f64>::from_fn(n, 1, |r, _| b[r]);
        llt.solve_in_place(xd.as_mut());
        let err = (0..n)
            .map(|r| (x[r] - xd[(r, 0)]).abs())
            .fold(0.0, f64::max);
        let scale = (0..n).map(|r| xd[(r, 0)].abs()).fold(0.0, f64::max);
        assert!(
            err <= 1e-9 * scale.max(1.0),
            "max difference {err} (scale {scale})"
        );
    }

    #[test]
    fn an_indefinite_matrix_is_refused() {
        let mut t = LowerTriplets::new(2);
        t.add(0, 0, 1.0);
        t.add(1, 1, -1.0);
        assert!(t.solve(&[1.0, 1.0]).is_none());
        assert!(t.solve(&[1.0]).is_none(), "wrong right-hand side length");
        assert_eq!(LowerTriplets::new(0).solve(&[]), Some(Vec::new()));
    }
}
