//! The local map of Eq. 7: the N most recent laser scans at their estimated
//! poses, as a smoothed likelihood field, kept up to date scan by scan.
//!
//! Owns a dense square window of cells that follows the robot, three grids
//! over it and the ring of scans that feeds them:
//! - `counts`: hits per fine cell, summed over the scans in the ring (so a
//!   scan can be taken out again exactly);
//! - `sum_m`: the sum of those hits' offsets from the cell centre, so each
//!   occupied cell knows where its hits are to well under a cell (a wall on
//!   a cell boundary would otherwise be moved half a cell, the same way in
//!   every scan, and the pose with it);
//! - `field`: the likelihood field at cell centres, exp(−d²/2σ²) of the
//!   distance d to the nearest occupied cell's mean hit, zero beyond 3σ. A
//!   maximum rather than a sum: a wall seen twice or from a slant is no
//!   "more likely" than a wall seen once, so the peak stays on the wall;
//! - `block` and `bound`: the coarse level for the search. `block` is the
//!   maximum of `field` over 4 × 4 fine cells, `bound` the maximum of `block`
//!   over 2 × 2 blocks, so `bound` at block (I, J) bounds `field` on every
//!   fine cell of any 4 × 4 window starting inside block (I, J). That makes
//!   the coarse search a true upper bound (branch and bound), not a guess.
//!
//! Adding a scan or dropping the oldest marks the field around the cells
//! whose hits changed as dirty, and only those are recomputed (nearest mean
//! hit, searching outwards with an early exit). When the robot nears the window's edge the window is
//! re-centred and rebuilt from the ring (rare: a quarter of the extent of
//! travel). This module never sees poses other than as given, never reads a
//! clock and never does I/O.

use std::collections::VecDeque;

/// Fine cells per coarse block side.
pub const BLOCK: i32 = 4;

/// A cell's published mean hit is moved once the running mean is this many
/// cells away from it (a quarter of a millimetre of error is not worth a
/// recompute; half a centimetre starts to be).
pub const REPUBLISH_CELLS: f32 = 0.1;

/// A field value's coarse level, 0..=255, rounded up.
#[inline]
pub fn coarse_level(v: u16) -> u8 {
    // 65535 = 255 · 257.
    (u32::from(v)).div_ceil(257) as u8
}

/// A field value's level for the exact score, 0..=255, rounded down (never
/// above the coarse bound of the same value).
#[inline]
pub fn fine_level(v: u16) -> u8 {
    (v / 257) as u8
}

/// `v.floor() as i32`, without the library call `floor` is on the
/// baseline x86-64 target (no SSE4.1 rounding instruction): the cell index
/// of every point of every pose the search tries. The same value for every
/// input, saturating like the cast.
#[inline]
pub fn floor_i32(v: f64) -> i32 {
    let t = v as i32;
    t.saturating_sub(i32::from(v < f64::from(t)))
}

/// One hit as counted: the cell and the offset from its centre, metres.
#[derive(Clone, Copy, Debug)]
struct Hit {
    cell: u32,
    dx_m: f32,
    dy_m: f32,
}

/// One scan in the ring: its points in the world. The hits they count as
/// are worked out again when the scan leaves: they depend only on the
/// window's origin, and a move of the window counts every scan again, so
/// removal undoes exactly what adding did (and the ring keeps 16 bytes a
/// point, not 28).
#[derive(Clone, Debug, Default)]
struct RingScan {
    points_m: Vec<(f64, f64)>,
}

/// The smoothed local map.
#[derive(Clone, Debug)]
pub struct LocalMap {
    cell_m: f64,
    /// Side of the window in fine cells (a multiple of [`BLOCK`]).
    side: i32,
    /// World cell index of the window's cell (0, 0).
    origin: (i32, i32),
    counts: Vec<u16>,
    /// Per cell, the sums of the hits' offsets from the centre, metres.
    sum_m: Vec<(f32, f32)>,
    /// Per occupied cell, the mean hit the field was last computed from
    /// (offset from the centre, metres); see [`LocalMap::count`].
    pub_m: Vec<(f32, f32)>,
    /// Field values quantised to 0..=65535 (1.0 is 65535): half the memory
    /// of f32, and fine enough that the crest has no dead zone (8 bits
    /// would leave ±9 mm of flat top at σ = 0.1 m).
    field: Vec<u16>,
    /// Coarse levels in 0..=255 (the field's top byte, rounded up so a
    /// bound stays a bound); the search turns them into log-likelihoods by a
    /// table.
    block: Vec<u8>,
    bound: Vec<u8>,
    /// Per cell, where its nearest mean hit is (offset from the cell centre,
    /// metres; NaN when none is within 3σ). The refinement measures the
    /// distance from a point to these exactly: bilinear interpolation of
    /// the field between centres flattens the crest over a whole cell and
    /// moves the optimum to a cell centre, up to half a cell off.
    near: Vec<(f32, f32)>,
    /// Kernel offsets and the least squared distance (m²) from a centre to
    /// a hit in that cell, nearest first (the recompute stops once no
    /// farther cell can hold a nearer hit).
    kernel: Vec<(i32, i32, f64)>,
    /// The same cells by rows (dy, first dx, last dx): a disc is one run of
    /// cells per row, walked in memory order where the order of the cells
    /// does not matter (publish, withdraw).
    kernel_rows: Vec<(i32, i32, i32)>,
    sigma_m: f64,
    ring: VecDeque<RingScan>,
    capacity: usize,
    /// Scratch for the dirty-cell recompute.
    dirty: Vec<u32>,
    dirty_mark: Vec<bool>,
    block_dirty: Vec<u32>,
    block_mark: Vec<bool>,
}

impl LocalMap {
    /// A map of `extent_m` × `extent_m` at `cell_m`, field width `sigma_m`,
    /// holding the `capacity` most recent scans.
    pub fn new(cell_m: f64, extent_m: f64, sigma_m: f64, capacity: usize) -> LocalMap {
        let blocks = ((extent_m / cell_m) / f64::from(BLOCK)).ceil().max(4.0) as i32;
        let side = blocks * BLOCK;
        let n = (side as usize) * (side as usize);
        let nb = (blocks as usize) * (blocks as usize);
        let radius = (3.0 * sigma_m / cell_m).ceil().max(1.0) as i32;
        let mut kernel = Vec::new();
        for dy in -radius..=radius {
            for dx in -radius..=radius {
                let d = f64::from(dx).hypot(f64::from(dy)) * cell_m;
                // Half a diagonal more: a hit within 3σ of a centre may sit
                // in a cell whose centre is a little farther.
                let half_diag = cell_m * std::f64::consts::FRAC_1_SQRT_2;
                if d <= 3.0 * sigma_m + half_diag {
                    // The nearest a hit inside that cell can be, squared.
                    kernel.push((dx, dy, (d - half_diag).max(0.0).powi(2)));
                }
            }
        }
        let mut kernel_rows: Vec<(i32, i32, i32)> = Vec::new();
        for &(dx, dy, _) in &kernel {
            match kernel_rows.iter_mut().find(|r| r.0 == dy) {
                Some(r) => {
                    r.1 = r.1.min(dx);
                    r.2 = r.2.max(dx);
                }
                None => kernel_rows.push((dy, dx, dx)),
            }
        }
        kernel_rows.sort_unstable();
        kernel.sort_by(|a, b| a.2.total_cmp(&b.2));
        LocalMap {
            cell_m,
            side,
            origin: (-side / 2, -side / 2),
            counts: vec![0; n],
            sum_m: vec![(0.0, 0.0); n],
            pub_m: vec![(0.0, 0.0); n],
            field: vec![0; n],
            block: vec![0; nb],
            bound: vec![0; nb],
            near: vec![(f32::NAN, f32::NAN); n],
            kernel,
            kernel_rows,
            sigma_m,
            ring: VecDeque::with_capacity(capacity + 1),
            capacity: capacity.max(1),
            dirty: Vec::new(),
            dirty_mark: vec![false; n],
            block_dirty: Vec::new(),
            block_mark: vec![false; nb],
        }
    }

    pub fn cell_m(&self) -> f64 {
        self.cell_m
    }

    /// Scans currently in the ring.
    pub fn len(&self) -> usize {
        self.ring.len()
    }

    pub fn is_empty(&self) -> bool {
        self.ring.is_empty()
    }

    /// Side of the window, fine cells.
    pub fn side(&self) -> i32 {
        self.side
    }

    /// Fine cell (window coordinates) holding world point (x, y); may lie
    /// outside the window.
    #[inline]
    pub fn cell_of(&self, x_m: f64, y_m: f64) -> (i32, i32) {
        (
            floor_i32(x_m / self.cell_m) - self.origin.0,
            floor_i32(y_m / self.cell_m) - self.origin.1,
        )
    }

    #[inline]
    fn index(&self, ix: i32, iy: i32) -> Option<usize> {
        (ix >= 0 && iy >= 0 && ix < self.side && iy < self.side)
            .then(|| iy as usize * self.side as usize + ix as usize)
    }

    /// The field at a fine cell (window coordinates), 0..=65535; 0 outside.
    #[inline]
    pub fn field_at(&self, ix: i32, iy: i32) -> u16 {
        match self.index(ix, iy) {
            Some(i) => self.field[i],
            None => 0,
        }
    }

    /// The coarse bound at a block (window block coordinates), 0..=255; 0
    /// outside.
    #[inline]
    pub fn bound_at(&self, bx: i32, by: i32) -> u8 {
        let nb = self.side / BLOCK;
        if bx >= 0 && by >= 0 && bx < nb && by < nb {
            self.bound[by as usize * nb as usize + bx as usize]
        } else {
            0
        }
    }

    /// The field at a world point, bilinear between cell centres, with its
    /// gradient (per metre); values in 0..=1.
    pub fn field_bilinear(&self, x_m: f64, y_m: f64) -> (f64, f64, f64) {
        let u = x_m / self.cell_m - f64::from(self.origin.0) - 0.5;
        let v = y_m / self.cell_m - f64::from(self.origin.1) - 0.5;
        let (i0, j0) = (u.floor(), v.floor());
        let (fx, fy) = (u - i0, v - j0);
        let (i0, j0) = (i0 as i32, j0 as i32);
        let q = |i, j| f64::from(self.field_at(i, j)) / 65535.0;
        let (f00, f10, f01, f11) = (q(i0, j0), q(i0 + 1, j0), q(i0, j0 + 1), q(i0 + 1, j0 + 1));
        let value = f00 * (1.0 - fx) * (1.0 - fy)
            + f10 * fx * (1.0 - fy)
            + f01 * (1.0 - fx) * fy
            + f11 * fx * fy;
        let dx = ((f10 - f00) * (1.0 - fy) + (f11 - f01) * fy) / self.cell_m;
        let dy = ((f01 - f00) * (1.0 - fx) + (f11 - f10) * fx) / self.cell_m;
        (value, dx, dy)
    }

    /// Moves the window so that (x, y) is near its centre when the point is
    /// more than a quarter of the side from the centre, rebuilding from the
    /// ring. Returns true when it moved.
    pub fn recentre(&mut self, x_m: f64, y_m: f64) -> bool {
        let (ix, iy) = self.cell_of(x_m, y_m);
        let c = self.side / 2;
        if (ix - c).abs() <= self.side / 4 && (iy - c).abs() <= self.side / 4 {
            return false;
        }
        let wx = (x_m / self.cell_m).floor() as i32;
        let wy = (y_m / self.cell_m).floor() as i32;
        // Keep the origin on a block boundary so blocks stay aligned.
        self.origin = (
            (wx - c).div_euclid(BLOCK) * BLOCK,
            (wy - c).div_euclid(BLOCK) * BLOCK,
        );
        self.counts.fill(0);
        self.sum_m.fill((0.0, 0.0));
        self.pub_m.fill((0.0, 0.0));
        self.field.fill(0);
        self.block.fill(0);
        self.bound.fill(0);
        self.near.fill((f32::NAN, f32::NAN));
        let ring = std::mem::take(&mut self.ring);
        for scan in ring {
            for h in self.hits_of(&scan.points_m) {
                self.count(h, 1);
            }
            self.ring.push_back(scan);
        }
        self.flush();
        true
    }

    /// Adds a scan's points (world frame), dropping the oldest scan when the
    /// ring is full.
    pub fn push_scan(&mut self, points_m: Vec<(f64, f64)>) {
        if self.ring.len() >= self.capacity {
            if let Some(old) = self.ring.pop_front() {
                for h in self.hits_of(&old.points_m) {
                    self.count(h, -1);
                }
            }
        }
        let hits = self.hits_of(&points_m);
        for &h in &hits {
            self.count(h, 1);
        }
        self.ring.push_back(RingScan { points_m });
        self.flush();
    }

    /// The hits of world points that fall inside the window.
    fn hits_of(&self, points_m: &[(f64, f64)]) -> Vec<Hit> {
        let c = self.cell_m;
        points_m
            .iter()
            .filter_map(|&(x, y)| {
                let (ix, iy) = self.cell_of(x, y);
                let i = self.index(ix, iy)?;
                let cx = (f64::from(ix + self.origin.0) + 0.5) * c;
                let cy = (f64::from(iy + self.origin.1) + 0.5) * c;
                Some(Hit {
                    cell: i as u32,
                    dx_m: (x - cx) as f32,
                    dy_m: (y - cy) as f32,
                })
            })
            .collect()
    }

    /// Adds (`sign` 1) or removes (−1) one hit. The field only follows a
    /// cell's *published* mean hit: published when the cell gains its first
    /// hit (the field around it rises at once), withdrawn when it loses its
    /// last (only the cells whose nearest hit it was are recomputed), and
    /// republished when the running mean has drifted more than
    /// [`REPUBLISH_CELLS`] of a cell. Most hits land in cells that already
    /// have some and change nothing, which keeps a scan's update cheap.
    fn count(&mut self, h: Hit, sign: i32) {
        let i = h.cell as usize;
        let was = self.counts[i];
        let (sx, sy) = &mut self.sum_m[i];
        if sign > 0 {
            self.counts[i] = was.saturating_add(1);
            *sx += h.dx_m;
            *sy += h.dy_m;
        } else {
            self.counts[i] = was.saturating_sub(1);
            *sx -= h.dx_m;
            *sy -= h.dy_m;
        }
        let now = self.counts[i];
        if now == 0 {
            // No drift of rounding left behind in an empty cell.
            self.sum_m[i] = (0.0, 0.0);
            if was > 0 {
                self.withdraw(i);
            }
            return;
        }
        let inv = 1.0 / f32::from(now);
        let mean = (self.sum_m[i].0 * inv, self.sum_m[i].1 * inv);
        if was == 0 {
            self.publish(i, mean);
            return;
        }
        let (px, py) = self.pub_m[i];
        let tol = REPUBLISH_CELLS * self.cell_m as f32;
        if (mean.0 - px).powi(2) + (mean.1 - py).powi(2) > tol * tol {
            self.publish(i, mean);
        }
    }

    /// Marks for recomputation the cells whose nearest hit is cell `i`'s.
    fn withdraw(&mut self, i: usize) {
        let side = self.side;
        let c = self.cell_m as f32;
        let half = 0.5 * c + 1e-4;
        let (ix, iy) = (i as i32 % side, i as i32 / side);
        for r in 0..self.kernel_rows.len() {
            let (dy, dx0, dx1) = self.kernel_rows[r];
            let y = iy + dy;
            let (x0, x1) = ((ix + dx0).max(0), (ix + dx1).min(side - 1));
            if y < 0 || y >= side || x0 > x1 {
                continue;
            }
            let row = y as usize * side as usize;
            for x in x0..=x1 {
                let j = row + x as usize;
                let (ox, oy) = self.near[j];
                if ox.is_nan() || self.dirty_mark[j] {
                    continue;
                }
                // j's nearest hit relative to i's centre: inside cell i?
                let (rx, ry) = ((x - ix) as f32 * c + ox, dy as f32 * c + oy);
                if rx.abs() <= half && ry.abs() <= half {
                    self.dirty_mark[j] = true;
                    self.dirty.push(j as u32);
                }
            }
        }
    }

    /// Publishes cell `i`'s mean hit at `mean` (offset from its centre),
    /// first or moved, in one pass: every cell around takes it when it is
    /// nearer than the cell's own nearest hit; a cell whose nearest hit was
    /// `i`'s earlier mean and that the move takes farther is recomputed at
    /// the flush (one it brings nearer keeps it: nothing else can be nearer
    /// than before). For a cell's first hit no cell has `i` as its nearest,
    /// so that part does nothing.
    fn publish(&mut self, i: usize, mean: (f32, f32)) {
        self.pub_m[i] = mean;
        let side = self.side;
        let c = self.cell_m;
        let cf = c as f32;
        let half = 0.5 * cf + 1e-4;
        let s2 = self.sigma_m * self.sigma_m;
        let (ix, iy) = (i as i32 % side, i as i32 / side);
        for r in 0..self.kernel_rows.len() {
            let (dy, dx0, dx1) = self.kernel_rows[r];
            let y = iy + dy;
            let (x0, x1) = ((ix + dx0).max(0), (ix + dx1).min(side - 1));
            if y < 0 || y >= side || x0 > x1 {
                continue;
            }
            let row = y as usize * side as usize;
            let ey = f64::from(mean.1) - f64::from(dy) * c;
            for x in x0..=x1 {
                let j = row + x as usize;
                let ex = f64::from(mean.0) - f64::from(x - ix) * c;
                let d2 = ex * ex + ey * ey;
                let (ox, oy) = self.near[j];
                let (current, was_i) = if ox.is_nan() {
                    (f64::INFINITY, false)
                } else {
                    let (rx, ry) = ((x - ix) as f32 * cf + ox, dy as f32 * cf + oy);
                    (
                        f64::from(ox).powi(2) + f64::from(oy).powi(2),
                        rx.abs() <= half && ry.abs() <= half,
                    )
                };
                if was_i && !(d2 < current && d2 <= 9.0 * s2) {
                    if !self.dirty_mark[j] {
                        self.dirty_mark[j] = true;
                        self.dirty.push(j as u32);
                    }
                    continue;
                }
                if d2 > 9.0 * s2 || d2 >= current {
                    continue;
                }
                self.near[j] = (ex as f32, ey as f32);
                let v = (-0.5 * d2 / s2).exp();
                let q = (v * 65535.0).round() as u16;
                if self.field[j] != q {
                    self.field[j] = q;
                    self.mark_block(x, y);
                }
            }
        }
    }

    /// The field value at a cell centre from the hits around it, and where
    /// the nearest mean hit is.
    fn field_value(&self, ix: i32, iy: i32) -> (u16, (f32, f32)) {
        let c = self.cell_m;
        let mut best2 = f64::INFINITY;
        let mut at = (f32::NAN, f32::NAN);
        for &(dx, dy, lower2) in &self.kernel {
            // Offsets come nearest first; no farther cell can hold a hit
            // nearer than its own lower bound.
            if lower2 > best2 {
                break;
            }
            let Some(n) = self.index(ix + dx, iy + dy) else {
                continue;
            };
            let k = self.counts[n];
            if k == 0 {
                continue;
            }
            let (px, py) = self.pub_m[n];
            let mx = f64::from(dx) * c + f64::from(px);
            let my = f64::from(dy) * c + f64::from(py);
            let d2 = mx * mx + my * my;
            if d2 < best2 {
                best2 = d2;
                at = (mx as f32, my as f32);
            }
        }
        let s2 = self.sigma_m * self.sigma_m;
        if best2 > 9.0 * s2 {
            return (0, (f32::NAN, f32::NAN));
        }
        let v = (-0.5 * best2 / s2).exp();
        ((v * 65535.0).round() as u16, at)
    }

    /// The vector from the nearest mean hit known to the 2 × 2 cells around
    /// a world point to the point, metres; `None` beyond 3σ.
    pub fn nearest_hit(&self, x_m: f64, y_m: f64) -> Option<(f64, f64)> {
        let s2 = self.sigma_m * self.sigma_m;
        self.nearest(x_m, y_m)
            .filter(|b| b.0 <= 9.0 * s2)
            .map(|b| (b.1, b.2))
    }

    /// σ of the field, metres.
    pub fn sigma_m(&self) -> f64 {
        self.sigma_m
    }

    /// The field at a world point from the exact distance to the nearest
    /// mean hit known to the 2 × 2 cells around it, with its gradient (per
    /// metre); values in 0..=1, 0 beyond 3σ.
    pub fn field_smooth(&self, x_m: f64, y_m: f64) -> (f64, f64, f64) {
        let s2 = self.sigma_m * self.sigma_m;
        match self.nearest(x_m, y_m) {
            Some((d2, ex, ey)) if d2 <= 9.0 * s2 => {
                let f = (-0.5 * d2 / s2).exp();
                (f, -f * ex / s2, -f * ey / s2)
            }
            _ => (0.0, 0.0, 0.0),
        }
    }

    /// The nearest mean hit known to the 2 × 2 cells around a world point:
    /// the squared distance and the vector from the hit to the point,
    /// metres (the first of equals, in the cells' order).
    fn nearest(&self, x_m: f64, y_m: f64) -> Option<(f64, f64, f64)> {
        let c = self.cell_m;
        let u = x_m / c - f64::from(self.origin.0) - 0.5;
        let v = y_m / c - f64::from(self.origin.1) - 0.5;
        let (i0, j0) = (floor_i32(u), floor_i32(v));
        let mut best: Option<(f64, f64, f64)> = None;
        for (i, j) in [(i0, j0), (i0 + 1, j0), (i0, j0 + 1), (i0 + 1, j0 + 1)] {
            let Some(k) = self.index(i, j) else { continue };
            let (ox, oy) = self.near[k];
            if ox.is_nan() {
                continue;
            }
            // Point minus hit, metres.
            let ex = (u - f64::from(i)) * c - f64::from(ox);
            let ey = (v - f64::from(j)) * c - f64::from(oy);
            let d2 = ex * ex + ey * ey;
            if best.is_none_or(|b| d2 < b.0) {
                best = Some((d2, ex, ey));
            }
        }
        best
    }

    fn mark_block(&mut self, ix: i32, iy: i32) {
        let nb = self.side / BLOCK;
        let b = (iy / BLOCK) as usize * nb as usize + (ix / BLOCK) as usize;
        if !self.block_mark[b] {
            self.block_mark[b] = true;
            self.block_dirty.push(b as u32);
        }
    }

    /// Recomputes dirty field cells, then the blocks and bounds they touch.
    fn flush(&mut self) {
        let side = self.side;
        let dirty = std::mem::take(&mut self.dirty);
        for &j in &dirty {
            let j = j as usize;
            self.dirty_mark[j] = false;
            let (ix, iy) = (j as i32 % side, j as i32 / side);
            let (v, at) = self.field_value(ix, iy);
            self.near[j] = at;
            if v != self.field[j] {
                self.field[j] = v;
                self.mark_block(ix, iy);
            }
        }
        self.dirty = dirty;
        self.dirty.clear();
        let nb = side / BLOCK;
        let blocks = std::mem::take(&mut self.block_dirty);
        for &b in &blocks {
            let b = b as usize;
            self.block_mark[b] = false;
            let (bx, by) = (b as i32 % nb, b as i32 / nb);
            let mut m = 0u16;
            for y in by * BLOCK..(by + 1) * BLOCK {
                let row = y as usize * side as usize;
                for x in bx * BLOCK..(bx + 1) * BLOCK {
                    m = m.max(self.field[row + x as usize]);
                }
            }
            self.block[b] = coarse_level(m);
        }
        // A block's value reaches the bounds of itself and the three blocks
        // below and left of it.
        for &b in &blocks {
            let (bx, by) = (b as i32 % nb, b as i32 / nb);
            for (ox, oy) in [(0, 0), (-1, 0), (0, -1), (-1, -1)] {
                let (qx, qy) = (bx + ox, by + oy);
                if qx < 0 || qy < 0 {
                    continue;
                }
                let mut m = 0u8;
                for (px, py) in [(qx, qy), (qx + 1, qy), (qx, qy + 1), (qx + 1, qy + 1)] {
                    if px < nb && py < nb {
                        m = m.max(self.block[py as usize * nb as usize + px as usize]);
                    }
                }
                self.bound[qy as usize * nb as usize + qx as usize] = m;
            }
        }
        self.block_dirty = blocks;
        self.block_dirty.clear();
    }

    /// Recomputes everything from the counts (tests compare the incremental
    /// grids with this).
    #[cfg(test)]
    fn rebuilt(&self) -> LocalMap {
        let mut m = self.clone();
        m.field.fill(0);
        m.block.fill(0);
        m.bound.fill(0);
        for j in 0..m.field.len() {
            let (ix, iy) = (j as i32 % m.side, j as i32 / m.side);
            (m.field[j], m.near[j]) = m.field_value(ix, iy);
        }
        for b in 0..m.block.len() {
            m.block_mark[b] = true;
            m.block_dirty.push(b as u32);
        }
        m.flush();
        m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A row of points at cell centres (0.05 m cells).
    fn wall(x0: f64, y: f64, n: usize) -> Vec<(f64, f64)> {
        (0..n)
            .map(|k| (x0 + 0.025 + 0.05 * k as f64, y + 0.025))
            .collect()
    }

    #[test]
    fn field_is_symmetric_across_a_wall_in_x_and_in_y() {
        let mut m = LocalMap::new(0.05, 20.0, 0.1, 3);
        let mut pts: Vec<(f64, f64)> = (0..100).map(|k| (5.013, 0.013 + 0.05 * k as f64)).collect();
        pts.extend((0..100).map(|k| (0.013 + 0.05 * k as f64, 7.013)));
        m.push_scan(pts);
        for (x, y, ex, ey) in [(5.013, 2.0, 0.03, 0.0), (2.0, 7.013, 0.0, 0.03)] {
            let (on, _, _) = m.field_smooth(x, y);
            let (a, _, _) = m.field_smooth(x + ex, y + ey);
            let (b, _, _) = m.field_smooth(x - ex, y - ey);
            assert!(on > 0.99 && (a - b).abs() < 0.01, "{x} {y}: {on} {a} {b}");
        }
    }

    #[test]
    fn field_follows_hits_inside_their_cell() {
        let mut m = LocalMap::new(0.05, 10.0, 0.1, 3);
        // A wall on a cell boundary: the field's crest must be on the
        // boundary, not half a cell off.
        m.push_scan((0..40).map(|k| (-1.0 + 0.05 * k as f64, 1.0)).collect());
        let (above, _, _) = m.field_bilinear(0.0, 1.03);
        let (below, _, _) = m.field_bilinear(0.0, 0.97);
        assert!((above - below).abs() < 0.01, "{above} {below}");
        let (on, _, g) = m.field_bilinear(0.0, 1.0);
        assert!(on > 0.9 && g.abs() < 0.5, "{on} {g}");
        // The exact field has its crest on the hits, with a gradient that
        // points back to them from either side.
        let (on, _, g) = m.field_smooth(0.0, 1.0);
        assert!(on > 0.999 && g.abs() < 0.1, "{on} {g}");
        let (a, _, ga) = m.field_smooth(0.0, 1.01);
        let (b, _, gb) = m.field_smooth(0.0, 0.99);
        assert!(
            (a - b).abs() < 1e-3 && ga < 0.0 && gb > 0.0,
            "{a} {b} {ga} {gb}"
        );
    }

    #[test]
    fn field_peaks_on_points_and_falls_off_with_distance() {
        let mut m = LocalMap::new(0.05, 10.0, 0.1, 3);
        m.push_scan(wall(-1.0, 1.0, 40));
        let (ix, iy) = m.cell_of(0.0, 1.0);
        assert_eq!(m.field_at(ix, iy), 65535);
        let far = f64::from(m.field_at(ix, iy - 4)) / 65535.0;
        assert!((far - (-0.5f64 * 4.0).exp()).abs() < 0.003);
        assert_eq!(m.field_at(ix, iy - 7), 0);
        let (v, _, gy) = m.field_bilinear(0.0, 0.9);
        assert!(v > 0.3 && v < 0.9 && gy > 0.0, "v {v} gy {gy}");
    }

    #[test]
    fn dropping_the_oldest_scan_matches_a_rebuild() {
        let mut m = LocalMap::new(0.05, 10.0, 0.1, 2);
        m.push_scan(wall(-1.0, 1.0, 40));
        m.push_scan(wall(-1.0, -1.0, 40));
        m.push_scan(wall(-1.0, 1.1, 40));
        // The first wall is gone, its neighbour at 1.1 m remains.
        let (ix, iy) = m.cell_of(0.0, 1.0);
        assert!(m.field_at(ix, iy) < 65535 && m.field_at(ix, iy) > 32768);
        let r = m.rebuilt();
        assert_eq!(m.field, r.field);
        assert_eq!(m.block, r.block);
        assert_eq!(m.bound, r.bound);
    }

    #[test]
    fn floor_i32_is_the_floor_cast() {
        for v in [
            0.0,
            -0.0,
            0.5,
            -0.5,
            1.0,
            -1.0,
            2.999_999,
            -2.000_001,
            1e-300,
            -1e-300,
            2_147_483_646.5,
            2_147_483_647.0,
            3e9,
            -2_147_483_647.5,
            -2_147_483_648.0,
            -3e9,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NAN,
        ] {
            assert_eq!(floor_i32(v), v.floor() as i32, "{v}");
        }
    }

    #[test]
    fn moving_mean_hits_keep_the_field_a_rebuild_would_give() {
        // Walls seen again and again with a few centimetres of noise: the
        // cells' mean hits wander, are republished, and the oldest scans
        // leave the ring; after every scan the field is what the published
        // means give when recomputed from scratch.
        let mut m = LocalMap::new(0.05, 10.0, 0.1, 3);
        let mut seed = 0x2545_f491_u64;
        let mut noise = || {
            seed = seed.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
            ((seed >> 33) as f64 / f64::from(1u32 << 31) - 0.5) * 0.04
        };
        let mut moved = 0;
        for scan in 0..12 {
            let mut pts = Vec::new();
            for k in 0..60 {
                let t = -1.5 + 0.05 * f64::from(k);
                pts.push((t + noise(), 1.0 + noise()));
                pts.push((0.7 + noise(), t + noise()));
                // A wall that turns a little each scan: cells along it gain
                // and lose their hits.
                pts.push((t + noise(), -1.2 + 0.01 * f64::from(scan) * t + noise()));
            }
            let before = m.pub_m.clone();
            let had: Vec<bool> = m.counts.iter().map(|&c| c > 0).collect();
            m.push_scan(pts);
            moved += (0..m.pub_m.len())
                .filter(|&i| had[i] && m.counts[i] > 0 && m.pub_m[i] != before[i])
                .count();
            let r = m.rebuilt();
            assert_eq!(m.field, r.field, "scan {scan}");
            assert_eq!(m.block, r.block, "scan {scan}");
            assert_eq!(m.bound, r.bound, "scan {scan}");
        }
        assert!(moved > 100, "only {moved} mean hits were republished");
    }

    #[test]
    fn bound_dominates_field_over_every_four_by_four_window() {
        let mut m = LocalMap::new(0.05, 4.0, 0.1, 4);
        m.push_scan(vec![(0.33, 0.12), (-0.71, 0.4), (0.0, -0.9)]);
        m.push_scan(wall(-1.5, 0.7, 30));
        for by in 0..m.side / BLOCK {
            for bx in 0..m.side / BLOCK {
                let b = m.bound_at(bx, by);
                for sy in 0..BLOCK {
                    for sx in 0..BLOCK {
                        for oy in 0..BLOCK {
                            for ox in 0..BLOCK {
                                let f = m.field_at(bx * BLOCK + sx + ox, by * BLOCK + sy + oy);
                                assert!(coarse_level(f) <= b, "block ({bx},{by})");
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn recentring_keeps_the_points_that_still_fit() {
        let mut m = LocalMap::new(0.05, 8.0, 0.1, 4);
        m.push_scan(wall(1.0, 1.0, 20));
        assert!(m.recentre(3.5, 0.0));
        let (ix, iy) = m.cell_of(1.5, 1.0);
        assert_eq!(m.field_at(ix, iy), 65535);
        assert_eq!(m.field, m.rebuilt().field);
        assert!(!m.recentre(3.6, 0.1));
    }
}
