//! A sparse symmetric positive definite solve for systems made of 3 × 3
//! blocks: the normal equations of an SE(2) pose graph.
//!
//! Owns the fill-reducing ordering (exact minimum degree on the block
//! graph, ties broken by index so every run orders alike), the symbolic
//! factorisation that ordering gives for free (each pivot's neighbours at
//! its elimination are the rows of its column of L), and the numeric block
//! Cholesky LLᵀ with its two triangular solves. The pattern is built once
//! per graph shape and reused for every iteration of a solve; only values
//! change. Pure: no clock, no I/O, no allocation beyond the factor.
//!
//! Why by hand: a trajectory's graph is a chain with a few loops, so the
//! factor stays small under minimum degree, and 3 × 3 blocks are what
//! nalgebra does well; `README.md` ("Loop closure") gives the measurements
//! against a general sparse crate.

use std::cmp::Reverse;
use std::collections::{BTreeSet, BinaryHeap};

use nalgebra::{Matrix3, Vector3};

/// The shape of a factor: elimination order and, per pivot, the later
/// pivots its column of L has blocks in.
#[derive(Clone, Debug)]
pub struct Symbolic {
    /// `order[p]` is the variable eliminated at position p.
    pub order: Vec<usize>,
    /// `position[v]` is where variable v is eliminated.
    pub position: Vec<usize>,
    /// Per position p, the positions q > p with a block L[q][p], ascending.
    pub rows: Vec<Vec<usize>>,
}

impl Symbolic {
    /// Orders `n` variables joined by the undirected block pairs `pairs`
    /// (i ≠ j; duplicates allowed) by minimum degree.
    pub fn analyse(n: usize, pairs: impl IntoIterator<Item = (usize, usize)>) -> Symbolic {
        let mut adj: Vec<BTreeSet<usize>> = vec![BTreeSet::new(); n];
        for (i, j) in pairs {
            if i != j && i < n && j < n {
                adj[i].insert(j);
                adj[j].insert(i);
            }
        }
        let mut heap: BinaryHeap<Reverse<(usize, usize)>> =
            (0..n).map(|v| Reverse((adj[v].len(), v))).collect();
        let mut done = vec![false; n];
        let mut order = Vec::with_capacity(n);
        let mut nbrs_at: Vec<Vec<usize>> = vec![Vec::new(); n];
        while let Some(Reverse((deg, v))) = heap.pop() {
            if done[v] || deg != adj[v].len() {
                continue;
            }
            done[v] = true;
            order.push(v);
            let nb: Vec<usize> = std::mem::take(&mut adj[v]).into_iter().collect();
            for &u in &nb {
                adj[u].remove(&v);
                for &w in &nb {
                    if w != u {
                        adj[u].insert(w);
                    }
                }
                heap.push(Reverse((adj[u].len(), u)));
            }
            nbrs_at[v] = nb;
        }
        let mut position = vec![0; n];
        for (p, &v) in order.iter().enumerate() {
            position[v] = p;
        }
        let rows = order
            .iter()
            .map(|&v| {
                let mut r: Vec<usize> = nbrs_at[v].iter().map(|&u| position[u]).collect();
                r.sort_unstable();
                r
            })
            .collect();
        Symbolic {
            order,
            position,
            rows,
        }
    }

    /// Blocks in L, the diagonal included.
    pub fn factor_blocks(&self) -> usize {
        self.rows.iter().map(|r| r.len() + 1).sum()
    }
}

/// The symmetric matrix to factor, in the symbolic's positions: diagonal
/// blocks and the blocks below it (row position > column position).
#[derive(Clone, Debug)]
pub struct BlockMatrix {
    pub diag: Vec<Matrix3<f64>>,
    /// Per column position, the blocks at the rows of `Symbolic::rows`.
    pub lower: Vec<Vec<Matrix3<f64>>>,
}

impl BlockMatrix {
    /// All zero, in the pattern of `s`.
    pub fn zeros(s: &Symbolic) -> BlockMatrix {
        BlockMatrix {
            diag: vec![Matrix3::zeros(); s.rows.len()],
            lower: s
                .rows
                .iter()
                .map(|r| vec![Matrix3::zeros(); r.len()])
                .collect(),
        }
    }

    pub fn clear(&mut self) {
        self.diag.iter_mut().for_each(|d| *d = Matrix3::zeros());
        for c in &mut self.lower {
            c.iter_mut().for_each(|b| *b = Matrix3::zeros());
        }
    }

    /// Adds `block` at variables (i, j) of the symmetric matrix (and so
    /// its transpose at (j, i)). Returns false if (i, j) is not in the
    /// pattern (a bug of the caller: the pair was not analysed).
    pub fn add(&mut self, s: &Symbolic, i: usize, j: usize, block: &Matrix3<f64>) -> bool {
        let (pi, pj) = (s.position[i], s.position[j]);
        if pi == pj {
            self.diag[pi] += block;
            return true;
        }
        // Stored at (row, col) with row > col: block at (pi, pj) if pi > pj,
        // else its transpose.
        let (row, col, b) = if pi > pj {
            (pi, pj, *block)
        } else {
            (pj, pi, block.transpose())
        };
        match s.rows[col].binary_search(&row) {
            Ok(k) => {
                self.lower[col][k] += b;
                true
            }
            Err(_) => false,
        }
    }
}

/// Why a factorisation failed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct NotPositiveDefinite {
    /// The variable whose pivot block was not positive definite.
    pub variable: usize,
}

/// Factors `a` in place into L (right-looking block Cholesky) and solves
/// `a x = b` for x (variables' order, not positions). `a` holds L after.
pub fn solve(
    s: &Symbolic,
    a: &mut BlockMatrix,
    b: &[Vector3<f64>],
) -> Result<Vec<Vector3<f64>>, NotPositiveDefinite> {
    let n = s.rows.len();
    // L's diagonal blocks and the inverses of their transposes.
    let mut linv_t: Vec<Matrix3<f64>> = Vec::with_capacity(n);
    for p in 0..n {
        let chol = nalgebra::Cholesky::new(a.diag[p]).ok_or(NotPositiveDefinite {
            variable: s.order[p],
        })?;
        let l = chol.l();
        let inv = l.try_inverse().ok_or(NotPositiveDefinite {
            variable: s.order[p],
        })?;
        a.diag[p] = l;
        let it = inv.transpose();
        // L[q][p] = A[q][p] · L_pp⁻ᵀ
        for blk in &mut a.lower[p] {
            *blk *= it;
        }
        linv_t.push(it);
        // Schur update of the trailing matrix: A[q][r] -= L[q][p] L[r][p]ᵀ
        // for q ≥ r in rows[p].
        let (head, tail) = a.lower.split_at_mut(p + 1);
        let col = &head[p];
        let rows = &s.rows[p];
        for (kr, &r) in rows.iter().enumerate() {
            let lr_t = col[kr].transpose();
            a.diag[r] -= col[kr] * lr_t;
            let target_rows = &s.rows[r];
            let target = &mut tail[r - p - 1];
            let mut cursor = 0;
            for (kq, &q) in rows.iter().enumerate().skip(kr + 1) {
                // rows are ascending, so the search can resume where the
                // last one stopped.
                match target_rows[cursor..].binary_search(&q) {
                    Ok(off) => {
                        cursor += off;
                        target[cursor] -= col[kq] * lr_t;
                    }
                    Err(_) => unreachable_fill(),
                }
            }
        }
    }
    // Forward: L y = b (positions).
    let mut y: Vec<Vector3<f64>> = (0..n).map(|p| b[s.order[p]]).collect();
    for p in 0..n {
        let yp = linv_t[p].transpose() * y[p];
        y[p] = yp;
        for (k, &q) in s.rows[p].iter().enumerate() {
            y[q] -= a.lower[p][k] * yp;
        }
    }
    // Backward: Lᵀ x = y.
    for p in (0..n).rev() {
        let mut v = y[p];
        for (k, &q) in s.rows[p].iter().enumerate() {
            v -= a.lower[p][k].transpose() * y[q];
        }
        y[p] = linv_t[p] * v;
    }
    let mut x = vec![Vector3::zeros(); n];
    for p in 0..n {
        x[s.order[p]] = y[p];
    }
    Ok(x)
}

/// The elimination graph holds every pair the update touches, so a
/// missing block cannot happen; in release builds it is skipped.
#[inline]
fn unreachable_fill() {
    debug_assert!(false, "fill block missing from the symbolic pattern");
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A random SPD block system on a chain with a few long links,
    /// checked against nalgebra's dense Cholesky.
    #[test]
    fn sparse_solve_matches_a_dense_solve() {
        let n = 40;
        let mut pairs: Vec<(usize, usize)> = (1..n).map(|i| (i - 1, i)).collect();
        pairs.extend([(0, 39), (5, 30), (10, 20), (12, 33)]);
        let s = Symbolic::analyse(n, pairs.iter().copied());
        let mut a = BlockMatrix::zeros(&s);
        let mut dense = nalgebra::DMatrix::<f64>::zeros(3 * n, 3 * n);
        let mut seed = 7u64;
        let mut rnd = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 11) as f64 / (1u64 << 53) as f64) - 0.5
        };
        for &(i, j) in &pairs {
            // J = [A, B] per pair: JᵀJ is PSD; the identity makes it PD.
            let ja = Matrix3::from_fn(|_, _| rnd());
            let jb = Matrix3::from_fn(|_, _| rnd());
            let blocks = [
                (i, i, ja.transpose() * ja),
                (j, j, jb.transpose() * jb),
                (i, j, ja.transpose() * jb),
            ];
            for (r, c, m) in blocks {
                assert!(a.add(&s, r, c, &m));
                let mut view = dense.view_mut((3 * r, 3 * c), (3, 3));
                view += m;
                if r != c {
                    let mut t = dense.view_mut((3 * c, 3 * r), (3, 3));
                    t += m.transpose();
                }
            }
        }
        for v in 0..n {
            assert!(a.add(&s, v, v, &Matrix3::identity()));
            let mut view = dense.view_mut((3 * v, 3 * v), (3, 3));
            view += Matrix3::<f64>::identity();
        }
        let b: Vec<Vector3<f64>> = (0..n).map(|_| Vector3::new(rnd(), rnd(), rnd())).collect();
        let bd = nalgebra::DVector::from_iterator(3 * n, b.iter().flat_map(|v| v.iter().copied()));
        let xd = dense.cholesky().expect("dense SPD").solve(&bd);
        let x = solve(&s, &mut a, &b).expect("sparse SPD");
        for v in 0..n {
            for k in 0..3 {
                assert!((x[v][k] - xd[3 * v + k]).abs() < 1e-9, "{v} {k}");
            }
        }
    }

    #[test]
    fn a_chain_orders_without_fill() {
        let s = Symbolic::analyse(100, (1..100).map(|i| (i - 1, i)));
        assert_eq!(s.factor_blocks(), 100 + 99);
    }

    #[test]
    fn an_indefinite_pivot_is_reported_not_panicked() {
        let s = Symbolic::analyse(2, [(0, 1)]);
        let mut a = BlockMatrix::zeros(&s);
        a.add(&s, 0, 0, &Matrix3::identity());
        a.add(&s, 1, 1, &(-Matrix3::identity()));
        let r = solve(&s, &mut a, &[Vector3::zeros(); 2]);
        assert_eq!(r, Err(NotPositiveDefinite { variable: 1 }));
    }
}
