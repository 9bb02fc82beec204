//! Correlative matching of one scan against one submap by branch and
//! bound over precomputed maximum grids (Hess et al. 2016, as
//! `docs/loops.md` restates it), exact on its grid, then refined below a
//! cell by a parabola through the best leaf's neighbours.
//!
//! Owns the submap's match grid (hits rasterised with a Gaussian of width
//! `sigma_m`, quantised to u8), its levels (level h holds the maximum of
//! level 0 over the 2^h × 2^h box starting at each cell, each level built
//! from the one below it, along the rows then down the columns), and the
//! search. The
//! search also reports the best score found away from the optimum (the
//! "second peak"), which verification uses to refuse look-alike places.
//! Pure: points in, pose and scores out; no clock, no I/O.

use crate::hal::sample::{wrap_angle, BeamStatus, LaserScan, Pose2};

/// A submap's grid for matching: values 0..=255, cell (0, 0) at
/// `origin_m`, in the submap's own frame.
#[derive(Clone, Debug)]
pub struct MatchGrid {
    cell_m: f64,
    origin_m: (f64, f64),
    width: usize,
    height: usize,
    /// `levels[h]` padded on the low side by 2^h − 1 cells so boxes that
    /// only partly overlap the grid exist; same row stride for all.
    levels: Vec<Level>,
}

#[derive(Clone, Debug)]
struct Level {
    /// Cells of padding on the low side (2^h − 1).
    pad: i32,
    width: i32,
    height: i32,
    cells: Vec<u8>,
}

impl Level {
    #[inline]
    fn at(&self, ix: i32, iy: i32) -> u8 {
        let (x, y) = (ix + self.pad, iy + self.pad);
        if x < 0 || y < 0 || x >= self.width || y >= self.height {
            return 0;
        }
        self.cells[y as usize * self.width as usize + x as usize]
    }
}

impl MatchGrid {
    /// Rasterises `points_m` (submap frame) at `cell_m` with a Gaussian of
    /// width `sigma_m`, and builds `depth` levels (box widths 1 … 2^(depth−1)).
    /// `None` without points or when the grid would exceed `max_cells`.
    pub fn build(
        points_m: &[(f64, f64)],
        cell_m: f64,
        sigma_m: f64,
        depth: usize,
        max_cells: usize,
    ) -> Option<MatchGrid> {
        let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for &(x, y) in points_m {
            if x.is_finite() && y.is_finite() {
                x0 = x0.min(x);
                y0 = y0.min(y);
                x1 = x1.max(x);
                y1 = y1.max(y);
            }
        }
        if x0 > x1 {
            return None;
        }
        let radius = (3.0 * sigma_m / cell_m).ceil() as i32;
        let margin = f64::from(radius + 1) * cell_m;
        let origin_m = (x0 - margin, y0 - margin);
        let width = ((x1 - x0 + 2.0 * margin) / cell_m).ceil() as usize + 1;
        let height = ((y1 - y0 + 2.0 * margin) / cell_m).ceil() as usize + 1;
        if width.saturating_mul(height) > max_cells {
            return None;
        }
        let mut base = vec![0u8; width * height];
        // The Gaussian is separable: per point, one factor per column and
        // one per row of the kernel's square (2r + 1 exponentials each
        // way, not (2r + 1)² of them).
        let side = (2 * radius + 1) as usize;
        let (mut gx, mut gy) = (vec![0.0f64; side], vec![0.0f64; side]);
        let inv2s2 = 1.0 / (2.0 * sigma_m * sigma_m);
        for &(x, y) in points_m {
            if !(x.is_finite() && y.is_finite()) {
                continue;
            }
            let fx = (x - origin_m.0) / cell_m;
            let fy = (y - origin_m.1) / cell_m;
            let (cx, cy) = (fx.floor() as i32, fy.floor() as i32);
            for (i, d) in (-radius..=radius).enumerate() {
                // Distance from the cell's centre to the point, per axis.
                let ddx = (f64::from(cx + d) + 0.5 - fx) * cell_m;
                let ddy = (f64::from(cy + d) + 0.5 - fy) * cell_m;
                gx[i] = (-(ddx * ddx) * inv2s2).exp();
                gy[i] = 255.0 * (-(ddy * ddy) * inv2s2).exp();
            }
            for (j, dy) in (-radius..=radius).enumerate() {
                let iy = cy + dy;
                if iy < 0 || iy as usize >= height {
                    continue;
                }
                let row = iy as usize * width;
                for (i, dx) in (-radius..=radius).enumerate() {
                    let ix = cx + dx;
                    if ix < 0 || ix as usize >= width {
                        continue;
                    }
                    let v = (gy[j] * gx[i]) as u8;
                    let c = &mut base[row + ix as usize];
                    *c = (*c).max(v);
                }
            }
        }
        let mut levels = vec![Level {
            pad: 0,
            width: width as i32,
            height: height as i32,
            cells: base,
        }];
        for h in 1..depth.max(1) {
            let b = 1usize << h;
            let next = box_max(&levels[h - 1], width, height, b);
            levels.push(next);
        }
        Some(MatchGrid {
            cell_m,
            origin_m,
            width,
            height,
            levels,
        })
    }

    pub fn cell_m(&self) -> f64 {
        self.cell_m
    }

    /// Cells of level 0.
    pub fn cells(&self) -> usize {
        self.width * self.height
    }

    /// Bytes held by all levels.
    pub fn memory_bytes(&self) -> usize {
        self.levels.iter().map(|l| l.cells.len()).sum()
    }

    /// Mean level-0 value (0..1) of `points_m` (robot frame) at `pose`
    /// (submap frame), bilinear.
    pub fn score_at(&self, points_m: &[(f64, f64)], pose: &Pose2) -> f64 {
        if points_m.is_empty() {
            return 0.0;
        }
        let (s, c) = pose.theta_rad.sin_cos();
        let sum: f64 = points_m
            .iter()
            .map(|&(x, y)| self.bilinear(pose.x_m + c * x - s * y, pose.y_m + s * x + c * y))
            .sum();
        sum / points_m.len() as f64 / 255.0
    }

    /// Level-0 value (0..1) of the cell holding (x, y), submap frame.
    fn value_at(&self, x: f64, y: f64) -> f64 {
        let ix = ((x - self.origin_m.0) / self.cell_m).floor() as i32;
        let iy = ((y - self.origin_m.1) / self.cell_m).floor() as i32;
        f64::from(self.levels[0].at(ix, iy)) / 255.0
    }

    /// Free-space check of a match: how many of `scan`'s beams, cast from
    /// the robot at `pose` (submap frame), pass *through* something the
    /// submap saw (enter a cell of value ≥ `wall`, then leave it for one
    /// below `wall / 2`) more than `margin_m` before their own end; and how
    /// many beams were cast. A right match has almost none: what the submap
    /// saw as a wall stops the beam there. A look-alike place shifted along
    /// a corridor or into the room next door sends beams through the
    /// walls the submap saw beyond (its ends, the far side of a door),
    /// which the score, counting only the scan's own hits, cannot see.
    /// A beam that runs along a wall into its end never leaves the wall,
    /// so grazing beams are not counted. Beams with no return are cast to
    /// `max_free_m`; invalid ones not at all.
    pub fn crossings(
        &self,
        scan: &LaserScan,
        pose: &Pose2,
        margin_m: f64,
        wall: f64,
        max_free_m: f64,
    ) -> (usize, usize) {
        let origin = pose.compose(&scan.mount);
        let step = self.cell_m;
        let (mut crossed, mut cast) = (0, 0);
        for (i, (&r, st)) in scan.ranges_m.iter().zip(&scan.status).enumerate() {
            let r = match st {
                BeamStatus::Valid if r.is_finite() && r > 0.0 => f64::from(r),
                BeamStatus::NoReturn => max_free_m.min(f64::from(scan.max_range_m)),
                _ => continue,
            };
            let end = r - margin_m;
            if end <= step {
                continue;
            }
            cast += 1;
            let a = origin.theta_rad + scan.beam_angle_rad(i);
            let (dy, dx) = a.sin_cos();
            let mut inside = false;
            let mut d = step;
            while d < end {
                let v = self.value_at(origin.x_m + dx * d, origin.y_m + dy * d);
                if v >= wall {
                    inside = true;
                } else if inside && v < wall / 2.0 {
                    crossed += 1;
                    break;
                }
                d += step;
            }
        }
        (crossed, cast)
    }

    fn bilinear(&self, x: f64, y: f64) -> f64 {
        let fx = (x - self.origin_m.0) / self.cell_m - 0.5;
        let fy = (y - self.origin_m.1) / self.cell_m - 0.5;
        let (ix, iy) = (fx.floor(), fy.floor());
        let (ax, ay) = (fx - ix, fy - iy);
        let (ix, iy) = (ix as i32, iy as i32);
        let l = &self.levels[0];
        let v = |dx: i32, dy: i32| f64::from(l.at(ix + dx, iy + dy));
        (1.0 - ay) * ((1.0 - ax) * v(0, 0) + ax * v(1, 0))
            + ay * ((1.0 - ax) * v(0, 1) + ax * v(1, 1))
    }
}

/// The level of boxes `b` cells wide (a power of two) from the level of
/// boxes `b / 2` wide: cell (x', y') holds the largest base cell of the box
/// ending there (x' − b + 1 ..= x', the same in y; outside the base, 0).
/// A box of `b` ending at x' is the larger of the two half boxes ending at
/// x' and at x' − b/2: two sequential passes, along the rows and then down
/// the columns.
fn box_max(prev: &Level, width: usize, height: usize, b: usize) -> Level {
    let s = b / 2;
    let pad = b - 1;
    let (w2, h2) = (width + pad, height + pad);
    let (pw, ph) = (prev.width as usize, prev.height as usize);
    debug_assert!(pw + s == w2 && ph + s == h2);
    let mut rows = vec![0u8; w2 * ph];
    for y in 0..ph {
        let src = &prev.cells[y * pw..(y + 1) * pw];
        let dst = &mut rows[y * w2..(y + 1) * w2];
        dst[..pw].copy_from_slice(src);
        for (d, &v) in dst[s..].iter_mut().zip(src) {
            *d = (*d).max(v);
        }
    }
    let mut cells = vec![0u8; w2 * h2];
    cells[..w2 * ph].copy_from_slice(&rows);
    for y in s..h2 {
        let src = &rows[(y - s) * w2..(y - s + 1) * w2];
        for (d, &v) in cells[y * w2..(y + 1) * w2].iter_mut().zip(src) {
            *d = (*d).max(v);
        }
    }
    Level {
        pad: pad as i32,
        width: w2 as i32,
        height: h2 as i32,
        cells,
    }
}

/// Where to look: half-widths around a predicted pose (submap frame).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SearchWindow {
    pub xy_m: f64,
    pub theta_rad: f64,
}

/// What the search found.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Match {
    /// The refined pose (submap frame).
    pub pose: Pose2,
    /// Mean grid value of the points at the best leaf, 0..1.
    pub score: f64,
    /// The best leaf's score among poses at least the exclusion distance
    /// from the best (0 when none is above the floor).
    pub second_score: f64,
    /// Curvature of the score at the optimum (−∂²score per m², per m², per
    /// rad²), from the parabola fits: how sharply the match is pinned.
    pub curvature: (f64, f64, f64),
    /// Leaves and inner nodes scored.
    pub nodes_scored: usize,
}

/// One candidate of the tree.
#[derive(Clone, Copy, Debug)]
struct Node {
    angle: usize,
    x: i32,
    y: i32,
    height: usize,
    score: u32,
}

/// Range beyond which points may move more than a cell per angle step
/// (the grid's Gaussian still scores them): far points would otherwise
/// make the step, and the count of angles, scale with the longest beam.
const ANGLE_STEP_RANGE_M: f64 = 8.0;

/// The angle step that moves the far points (the 90th percentile, at most
/// [`ANGLE_STEP_RANGE_M`]) about one cell.
pub fn angle_step(points_m: &[(f64, f64)], cell_m: f64) -> f64 {
    let mut r: Vec<f64> = points_m.iter().map(|&(x, y)| x.hypot(y)).collect();
    let far = if r.is_empty() {
        3.0 * cell_m
    } else {
        let k = (r.len() * 9 / 10).min(r.len() - 1);
        let (_, v, _) = r.select_nth_unstable_by(k, f64::total_cmp);
        v.clamp(3.0 * cell_m, ANGLE_STEP_RANGE_M)
    };
    let r = (1.0 - cell_m * cell_m / (2.0 * far * far)).clamp(-1.0, 1.0);
    (r.acos() * 0.999).max(1e-4)
}

/// Best pose of `points_m` (robot frame) in `grid` within `window` of
/// `predicted`, with its score above `min_score` (0..1), plus the best
/// score of poses at least `exclusion_m` away (in position) from it.
/// `None` when no pose scores above `min_score`.
pub fn search(
    grid: &MatchGrid,
    points_m: &[(f64, f64)],
    predicted: &Pose2,
    window: &SearchWindow,
    min_score: f64,
    exclusion_m: f64,
) -> Option<Match> {
    if points_m.is_empty() {
        return None;
    }
    let cell = grid.cell_m;
    let dtheta = angle_step(points_m, cell);
    let n_theta = (window.theta_rad / dtheta).ceil() as i32;
    let w = (window.xy_m / cell).ceil() as i32;
    let depth = grid.levels.len();
    // Per angle, the points' cells relative to the prediction's cell.
    let (px0, py0) = (
        ((predicted.x_m - grid.origin_m.0) / cell).floor() as i32,
        ((predicted.y_m - grid.origin_m.1) / cell).floor() as i32,
    );
    let frac = (
        (predicted.x_m - grid.origin_m.0) / cell - f64::from(px0),
        (predicted.y_m - grid.origin_m.1) / cell - f64::from(py0),
    );
    let mut angles = Vec::new();
    let mut cells: Vec<Vec<(i32, i32)>> = Vec::new();
    for k in -n_theta..=n_theta {
        let th = predicted.theta_rad + f64::from(k) * dtheta;
        let (s, c) = th.sin_cos();
        angles.push(th);
        cells.push(
            points_m
                .iter()
                .map(|&(x, y)| {
                    let fx = frac.0 + (c * x - s * y) / cell;
                    let fy = frac.1 + (s * x + c * y) / cell;
                    (px0 + fx.floor() as i32, py0 + fy.floor() as i32)
                })
                .collect(),
        );
    }
    let n_pts = points_m.len() as u32;
    let min_sum = (min_score * 255.0 * f64::from(n_pts)).ceil() as u32;
    let mut scored = 0usize;
    let score = |n: &Node, scored: &mut usize| -> u32 {
        *scored += 1;
        let l = &grid.levels[n.height];
        cells[n.angle]
            .iter()
            .map(|&(cx, cy)| u32::from(l.at(cx + n.x, cy + n.y)))
            .sum()
    };
    // Roots on a lattice of the top level's box width.
    let top = depth - 1;
    let step = 1i32 << top;
    let mut roots = Vec::new();
    for a in 0..angles.len() {
        let mut x = -w;
        while x <= w {
            let mut y = -w;
            while y <= w {
                let mut n = Node {
                    angle: a,
                    x,
                    y,
                    height: top,
                    score: 0,
                };
                n.score = score(&n, &mut scored);
                roots.push(n);
                y += step;
            }
            x += step;
        }
    }
    let best = branch(&mut roots, min_sum, w, None, &score, &mut scored)?;
    // The best elsewhere: the same search with the leaves near the best
    // left out (a node is left out when its whole box is within reach).
    let excl_cells = exclusion_m / cell;
    let excluded = (best.x, best.y, excl_cells);
    let floor = (0.3 * 255.0 * f64::from(n_pts)) as u32;
    let mut roots2: Vec<Node> = roots.clone();
    let second = branch(&mut roots2, floor, w, Some(excluded), &score, &mut scored);
    // Sub-cell refinement: a parabola per axis through the best leaf and
    // its neighbours, on the bilinear score.
    let leaf_pose = |dx: f64, dy: f64, a: f64| {
        Pose2::new(
            predicted.x_m + (f64::from(best.x) + dx) * cell,
            predicted.y_m + (f64::from(best.y) + dy) * cell,
            wrap_angle(angles[best.angle] + a * dtheta),
        )
    };
    let f = |dx: f64, dy: f64, a: f64| grid.score_at(points_m, &leaf_pose(dx, dy, a));
    let f0 = f(0.0, 0.0, 0.0);
    let fit = |m: f64, p: f64| -> (f64, f64) {
        // Offset of the vertex in steps and the curvature per step².
        let c2 = m + p - 2.0 * f0;
        if c2 < -1e-12 {
            (((m - p) / (2.0 * c2)).clamp(-0.5, 0.5), -c2)
        } else {
            (0.0, 0.0)
        }
    };
    let (ox, cx) = fit(f(-1.0, 0.0, 0.0), f(1.0, 0.0, 0.0));
    let (oy, cy) = fit(f(0.0, -1.0, 0.0), f(0.0, 1.0, 0.0));
    let (ot, ct) = fit(f(0.0, 0.0, -1.0), f(0.0, 0.0, 1.0));
    let refined = leaf_pose(ox, oy, ot);
    let pose = if grid.score_at(points_m, &refined) >= f0 {
        refined
    } else {
        leaf_pose(0.0, 0.0, 0.0)
    };
    Some(Match {
        pose,
        score: f64::from(best.score) / (255.0 * f64::from(n_pts)),
        second_score: second.map_or(0.0, |s| f64::from(s.score) / (255.0 * f64::from(n_pts))),
        curvature: (
            cx / (cell * cell),
            cy / (cell * cell),
            ct / (dtheta * dtheta),
        ),
        nodes_scored: scored,
    })
}

/// Depth-first branch and bound: the best leaf above `threshold` under
/// `nodes` (consumed), or `None`. With `excluded` = (x, y, r) leaves
/// within r cells of (x, y) do not count, and nodes whose box lies wholly
/// within it are not opened.
fn branch(
    nodes: &mut [Node],
    threshold: u32,
    w: i32,
    excluded: Option<(i32, i32, f64)>,
    score: &dyn Fn(&Node, &mut usize) -> u32,
    scored: &mut usize,
) -> Option<Node> {
    nodes.sort_unstable_by(|a, b| b.score.cmp(&a.score).then(a.angle.cmp(&b.angle)));
    let mut best: Option<Node> = None;
    let mut thr = threshold;
    for n in nodes.iter() {
        if n.score <= thr {
            break;
        }
        let size = 1i32 << n.height;
        if let Some((ex, ey, r)) = excluded {
            // The box's farthest corner from the excluded centre.
            let fx = (f64::from(n.x - ex))
                .abs()
                .max(f64::from(n.x + size - 1 - ex).abs());
            let fy = (f64::from(n.y - ey))
                .abs()
                .max(f64::from(n.y + size - 1 - ey).abs());
            if fx.hypot(fy) < r {
                continue;
            }
        }
        if n.height == 0 {
            best = Some(*n);
            thr = n.score;
            continue;
        }
        let half = size / 2;
        let mut kids = Vec::with_capacity(4);
        for (dx, dy) in [(0, 0), (half, 0), (0, half), (half, half)] {
            let (x, y) = (n.x + dx, n.y + dy);
            if x > w || y > w {
                continue;
            }
            let mut k = Node {
                angle: n.angle,
                x,
                y,
                height: n.height - 1,
                score: 0,
            };
            k.score = score(&k, scored);
            kids.push(k);
        }
        if let Some(b) = branch(&mut kids, thr, w, excluded, score, scored) {
            if b.score > thr {
                thr = b.score;
                best = Some(b);
            }
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An L-shaped room with a post: pins x, y and θ.
    fn room() -> Vec<(f64, f64)> {
        let mut pts = Vec::new();
        for k in 0..160 {
            pts.push((-4.0 + 0.05 * k as f64, 3.0));
            pts.push((4.0, -3.0 + 0.0375 * k as f64));
            pts.push((-4.0, -3.0 + 0.02 * k as f64));
        }
        for k in 0..12 {
            pts.push((1.0 + 0.03 * k as f64, -1.5));
        }
        pts
    }

    /// A corridor 2 m wide from x = 0 to a closed end at x = 10, as
    /// points every 5 cm, and a scan (181 beams over 180°, ranges cast by
    /// hand against those three walls) from (x, 0) facing the end.
    fn dead_end() -> Vec<(f64, f64)> {
        let mut pts = Vec::new();
        for k in 0..=200 {
            pts.push((0.05 * k as f64, 1.0));
            pts.push((0.05 * k as f64, -1.0));
        }
        for k in 1..40 {
            pts.push((10.0, -1.0 + 0.05 * k as f64));
        }
        pts
    }

    fn scan_from(x: f64) -> LaserScan {
        let n = 181;
        let (mut ranges, mut status) = (Vec::new(), Vec::new());
        for i in 0..n {
            let a = -std::f64::consts::FRAC_PI_2 + std::f64::consts::PI * i as f64 / 180.0;
            let (s, c) = a.sin_cos();
            // The side walls at |y| = 1, the end at x = 10.
            let side = if s.abs() > 1e-9 {
                1.0 / s.abs()
            } else {
                f64::INFINITY
            };
            let end = if c > 1e-9 {
                (10.0 - x) / c
            } else {
                f64::INFINITY
            };
            ranges.push(side.min(end) as f32);
            status.push(BeamStatus::Valid);
        }
        LaserScan {
            stamp: crate::hal::sample::Stamp::ZERO,
            mount: Pose2::IDENTITY,
            angle_min_rad: -std::f64::consts::FRAC_PI_2,
            angle_increment_rad: std::f64::consts::PI / 180.0,
            max_range_m: 80.0,
            ranges_m: ranges,
            status,
        }
    }

    #[test]
    fn beams_of_a_scan_shifted_along_a_corridor_cross_its_end_wall() {
        let g = MatchGrid::build(&dead_end(), 0.05, 0.05, 1, 1 << 22).expect("grid");
        let scan = scan_from(3.0);
        // Where it was taken: no beam passes through a wall, not even the
        // ones grazing the side walls.
        let (crossed, cast) = g.crossings(&scan, &Pose2::new(3.0, 0.0, 0.0), 0.15, 0.5, 20.0);
        assert_eq!(cast, 181);
        assert_eq!(crossed, 0);
        // Shifted 1 m down the corridor (what the side walls alone allow):
        // the beams towards the end now run through it.
        let (crossed, _) = g.crossings(&scan, &Pose2::new(4.0, 0.0, 0.0), 0.15, 0.5, 20.0);
        assert!(crossed >= 10, "{crossed} of {cast}");
        // Shifted back instead, the scan's end lies short of the wall: no
        // beam of the scan crosses anything (the reverse check's case).
        let (crossed, _) = g.crossings(&scan, &Pose2::new(2.0, 0.0, 0.0), 0.15, 0.5, 20.0);
        assert_eq!(crossed, 0);
    }

    #[test]
    fn box_levels_bound_every_window_below_them() {
        let g = MatchGrid::build(&room(), 0.05, 0.05, 6, 1 << 22).expect("grid");
        let l0 = &g.levels[0];
        for h in 1..6 {
            let l = &g.levels[h];
            let b = 1 << h;
            for y in (-b..l0.height).step_by(3) {
                for x in (-b..l0.width).step_by(3) {
                    let mut m = 0u8;
                    for dy in 0..b {
                        for dx in 0..b {
                            m = m.max(l0.at(x + dx, y + dy));
                        }
                    }
                    assert_eq!(l.at(x, y), m, "level {h} at ({x}, {y})");
                }
            }
        }
    }

    #[test]
    fn search_finds_an_offset_scan_far_from_the_prediction() {
        let g = MatchGrid::build(&room(), 0.05, 0.05, 6, 1 << 22).expect("grid");
        let truth = Pose2::new(1.12, -0.63, 0.21);
        // Every other point: all three walls and the post.
        let scan = crate::testkit::seen_from(&room(), &truth, 2);
        let w = SearchWindow {
            xy_m: 2.0,
            theta_rad: 0.35,
        };
        let m = search(&g, &scan, &Pose2::IDENTITY, &w, 0.5, 0.5).expect("found");
        assert!((m.pose.x_m - truth.x_m).abs() < 0.02, "{m:?}");
        assert!((m.pose.y_m - truth.y_m).abs() < 0.02, "{m:?}");
        assert!((m.pose.theta_rad - truth.theta_rad).abs() < 0.01, "{m:?}");
        assert!(m.score > 0.8 && m.second_score < m.score - 0.2, "{m:?}");
        // Exhaustive would score (2·40+1)² × angles leaves; far fewer here.
        assert!(m.nodes_scored < 81 * 81 * 20, "{m:?}");
    }

    #[test]
    fn a_corridor_has_a_second_peak_as_good_as_the_first() {
        // Two long parallel walls: nothing pins the position along them.
        let mut pts = Vec::new();
        for k in 0..400 {
            pts.push((-10.0 + 0.05 * k as f64, 1.0));
            pts.push((-10.0 + 0.05 * k as f64, -1.0));
        }
        let g = MatchGrid::build(&pts, 0.05, 0.05, 6, 1 << 22).expect("grid");
        let scan: Vec<(f64, f64)> = pts
            .iter()
            .filter(|p| p.0.abs() < 6.0)
            .step_by(2)
            .copied()
            .collect();
        let w = SearchWindow {
            xy_m: 2.0,
            theta_rad: 0.1,
        };
        let m = search(&g, &scan, &Pose2::IDENTITY, &w, 0.5, 0.5).expect("found");
        assert!(m.second_score > m.score - 0.05, "{m:?}");
    }

    #[test]
    fn nothing_above_the_floor_is_none() {
        let g = MatchGrid::build(&room(), 0.05, 0.05, 5, 1 << 22).expect("grid");
        let far: Vec<(f64, f64)> = (0..50).map(|k| (30.0 + k as f64 * 0.1, 30.0)).collect();
        let w = SearchWindow {
            xy_m: 1.0,
            theta_rad: 0.1,
        };
        assert!(search(&g, &far, &Pose2::IDENTITY, &w, 0.3, 0.5).is_none());
    }
}
