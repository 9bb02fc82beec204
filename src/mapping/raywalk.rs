//! Which cells a reading reaches: the exact cell walk of a ray and the cell
//! sweep of a sonar cone.
//!
//! Owns geometry only: it enumerates cells with the distances and angles the
//! sensor model needs, and never decides what value a cell gets (that is
//! `sensor_model`) nor touches a grid. The walk is Amanatides & Woo's
//! voxel traversal (1987): every cell the ray's centre line crosses, once, in
//! order, with the exact interval of ray parameter spent inside it. The cone
//! sweep scans the cone's bounding box and keeps each cell whose centre lies
//! inside the sector, so each cell is visited exactly once per reading.
//! Together they give the "cells in the sensor cone" of `docs/model.md` Eq. 2.

use super::grid::CellIndex;
use crate::hal::sample::wrap_angle;

/// Walks the cells crossed by the segment from `origin` along the unit
/// direction `dir` for `length_m` metres, in order.
///
/// `visit(cell, t_enter_m, t_exit_m)` gets the part of the segment inside the
/// cell; returning `false` stops the walk early. Degenerate input (NaN,
/// non-positive length, zero direction) visits nothing.
pub fn walk_ray<F>(
    cell_size_m: f64,
    origin: (f64, f64),
    dir: (f64, f64),
    length_m: f64,
    mut visit: F,
) where
    F: FnMut(CellIndex, f64, f64) -> bool,
{
    let Some(mut w) = Walk::new(cell_size_m, origin, dir, length_m) else {
        return;
    };
    loop {
        let t_exit = w.t_exit();
        if !visit(w.cell(), w.t_enter, t_exit) || t_exit >= length_m {
            return;
        }
        w.step();
    }
}

/// `f64::min` for the walk's operands, which are never NaN (finite or +∞,
/// and positive): one `minsd` instead of `min`'s NaN handling.
#[inline(always)]
pub(crate) fn fmin(a: f64, b: f64) -> f64 {
    if a < b {
        a
    } else {
        b
    }
}

/// Amanatides & Woo's walk as a state machine: [`walk_ray`] runs it to
/// the end through a closure, the laser's hot path (`beam.rs`) steps it by
/// hand.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Walk {
    pub(crate) ix: i32,
    pub(crate) iy: i32,
    pub(crate) step_x: i32,
    pub(crate) step_y: i32,
    pub(crate) t_max_x: f64,
    pub(crate) t_max_y: f64,
    pub(crate) t_delta_x: f64,
    pub(crate) t_delta_y: f64,
    pub(crate) t_enter: f64,
    pub(crate) length_m: f64,
}

impl Walk {
    /// The set-up; `None` where the walk would visit nothing (NaN,
    /// non-positive length or cell, zero direction).
    #[inline]
    pub(crate) fn new(
        cell_size_m: f64,
        origin: (f64, f64),
        dir: (f64, f64),
        length_m: f64,
    ) -> Option<Walk> {
        let (x0, y0) = origin;
        let (dx, dy) = dir;
        let usable = |v: f64| v > 0.0 && v.is_finite();
        let finite = x0.is_finite() && y0.is_finite() && dx.is_finite() && dy.is_finite();
        if !finite || !usable(length_m) || !usable(cell_size_m) || (dx == 0.0 && dy == 0.0) {
            return None;
        }
        let inv = 1.0 / cell_size_m;
        let (gx, gy) = (x0 * inv, y0 * inv);
        let ix = gx.floor() as i32;
        let iy = gy.floor() as i32;
        let (step_x, t_max_x, t_delta_x) = axis(gx, ix, dx, cell_size_m);
        let (step_y, t_max_y, t_delta_y) = axis(gy, iy, dy, cell_size_m);
        Some(Walk {
            ix,
            iy,
            step_x,
            step_y,
            t_max_x,
            t_max_y,
            t_delta_x,
            t_delta_y,
            t_enter: 0.0,
            length_m,
        })
    }

    /// Where the segment leaves the current cell.
    #[inline(always)]
    pub(crate) fn t_exit(&self) -> f64 {
        fmin(fmin(self.t_max_x, self.t_max_y), self.length_m)
    }

    /// On to the next cell.
    #[inline(always)]
    pub(crate) fn step(&mut self) {
        if self.t_max_x < self.t_max_y {
            self.ix += self.step_x;
            self.t_enter = self.t_max_x;
            self.t_max_x += self.t_delta_x;
        } else {
            self.iy += self.step_y;
            self.t_enter = self.t_max_y;
            self.t_max_y += self.t_delta_y;
        }
    }

    #[inline(always)]
    pub(crate) fn cell(&self) -> CellIndex {
        CellIndex::new(self.ix, self.iy)
    }
}

/// One axis of the walk's set-up: the step direction, the ray parameter
/// at the first cell boundary, and between boundaries; `g` is the origin in
/// cells, `i` its cell, `d` the direction's component.
#[inline]
fn axis(g: f64, i: i32, d: f64, cell_size_m: f64) -> (i32, f64, f64) {
    if d > 0.0 {
        (
            1,
            (f64::from(i) + 1.0 - g) * cell_size_m / d,
            cell_size_m / d,
        )
    } else if d < 0.0 {
        (-1, (g - f64::from(i)) * cell_size_m / -d, cell_size_m / -d)
    } else {
        (0, f64::INFINITY, f64::INFINITY)
    }
}

/// A planar sector: apex, axis heading, half opening angle, radius.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Cone {
    pub apex_x_m: f64,
    pub apex_y_m: f64,
    pub axis_rad: f64,
    /// Half the opening angle; at most just under 90° (a sonar is ~15°).
    pub half_angle_rad: f64,
    pub radius_m: f64,
}

/// A cone prepared for many point tests.
#[derive(Clone, Copy, Debug)]
pub struct ConeTest {
    apex: (f64, f64),
    axis: (f64, f64),
    tan_half: f64,
    radius_sq: f64,
    /// The outward normals of the two edges (for `sign` = 1, −1) and their
    /// lengths, as `ray_interval` uses them.
    edges: [((f64, f64), f64); 2],
}

impl ConeTest {
    pub fn new(cone: &Cone) -> ConeTest {
        let half = cone.half_angle_rad.clamp(0.0, 89.0_f64.to_radians());
        let (s, c) = cone.axis_rad.sin_cos();
        let (ax, ay) = (c, s);
        let tan_half = half.tan();
        let edge = |sign: f64| {
            let n = (-sign * ay - tan_half * ax, sign * ax - tan_half * ay);
            (n, n.0.hypot(n.1))
        };
        ConeTest {
            apex: (cone.apex_x_m, cone.apex_y_m),
            axis: (c, s),
            tan_half,
            radius_sq: cone.radius_m.max(0.0).powi(2),
            edges: [edge(1.0), edge(-1.0)],
        }
    }

    /// For a point inside the sector: its distance from the apex and its
    /// signed angle off the axis (counter-clockwise positive).
    #[inline]
    pub fn locate(&self, x_m: f64, y_m: f64) -> Option<(f64, f64)> {
        self.inside(x_m, y_m)
            .map(|(along, across, d_sq)| (d_sq.sqrt(), across.atan2(along)))
    }

    /// The stretch [t_a, t_b] of the segment from `origin` along the unit
    /// `dir` for `length_m` that lies within `margin_m` of the sector (its
    /// two edges and its disc each pushed out by the margin), or `None`.
    /// A cell whose centre is in the sector and which the segment crosses has
    /// its chord inside the stretch when the margin is half the cell diagonal.
    pub fn ray_interval(
        &self,
        origin: (f64, f64),
        dir: (f64, f64),
        length_m: f64,
        margin_m: f64,
    ) -> Option<(f64, f64)> {
        let (mut lo, mut hi) = (0.0_f64, length_m);
        // Edge half-planes: ±across − tan_half · along ≤ margin · |n|.
        for &(n, norm) in &self.edges {
            let f0 =
                (origin.0 - self.apex.0) * n.0 + (origin.1 - self.apex.1) * n.1 - margin_m * norm;
            let fd = dir.0 * n.0 + dir.1 * n.1;
            if fd.abs() < 1e-15 {
                if f0 > 0.0 {
                    return None;
                }
            } else if fd > 0.0 {
                hi = hi.min(-f0 / fd);
            } else {
                lo = lo.max(-f0 / fd);
            }
        }
        // Disc of radius r + margin around the apex.
        let r = self.radius_sq.sqrt() + margin_m;
        let (wx, wy) = (origin.0 - self.apex.0, origin.1 - self.apex.1);
        let b = wx * dir.0 + wy * dir.1;
        let c = wx * wx + wy * wy - r * r;
        let disc = b * b - c;
        if disc < 0.0 {
            return None;
        }
        let q = disc.sqrt();
        lo = lo.max(-b - q);
        hi = hi.min(-b + q);
        (lo <= hi).then_some((lo, hi))
    }

    /// True when the point is inside the sector: `locate(..).is_some()`
    /// without the square root and the arctangent.
    #[inline]
    pub fn contains(&self, x_m: f64, y_m: f64) -> bool {
        self.inside(x_m, y_m).is_some()
    }

    /// For a point inside the sector, its distance from the apex (as
    /// `locate` gives it, without the angle).
    #[inline]
    pub fn distance(&self, x_m: f64, y_m: f64) -> Option<f64> {
        self.inside(x_m, y_m).map(|(_, _, d_sq)| d_sq.sqrt())
    }

    /// `locate`'s tests; for a point inside, its distance along the axis,
    /// across it, and its squared distance from the apex.
    #[inline(always)]
    fn inside(&self, x_m: f64, y_m: f64) -> Option<(f64, f64, f64)> {
        let (vx, vy) = (x_m - self.apex.0, y_m - self.apex.1);
        let along = vx * self.axis.0 + vy * self.axis.1;
        if along <= 0.0 {
            return None;
        }
        let across = vy * self.axis.0 - vx * self.axis.1;
        if across.abs() > self.tan_half * along {
            return None;
        }
        let d_sq = vx * vx + vy * vy;
        if d_sq > self.radius_sq {
            return None;
        }
        Some((along, across, d_sq))
    }
}

/// Visits every cell whose centre lies inside the cone, once each:
/// `visit(cell, distance_m, angle_off_axis_rad)` for the cell's centre.
pub fn sweep_cone<F>(cell_size_m: f64, cone: &Cone, mut visit: F)
where
    F: FnMut(CellIndex, f64, f64),
{
    sweep_cone_box(cell_size_m, cone, |c, at| {
        if let Some((d, theta)) = at() {
            visit(c, d, theta);
        }
    });
}

/// Offers every cell of the cone's bounding box, row by row:
/// `visit(cell, at)`, where `at()` locates the cell's centre in the cone
/// (`None`: outside it). A caller with a cheaper test of its own makes it
/// first and calls `at` only for the cells that pass.
pub fn sweep_cone_box<F>(cell_size_m: f64, cone: &Cone, mut visit: F)
where
    F: FnMut(CellIndex, &dyn Fn() -> Option<(f64, f64)>),
{
    let usable = |v: f64| v > 0.0 && v.is_finite();
    let finite =
        cone.apex_x_m.is_finite() && cone.apex_y_m.is_finite() && cone.axis_rad.is_finite();
    if !finite || !usable(cell_size_m) || !usable(cone.radius_m) {
        return;
    }
    let test = ConeTest::new(cone);
    let half = cone.half_angle_rad.clamp(0.0, 89.0_f64.to_radians());
    // Bounding box: the apex, both arc ends, and any axis-aligned extreme of
    // the arc that falls inside the opening.
    let (ax, ay, r) = (cone.apex_x_m, cone.apex_y_m, cone.radius_m);
    let (mut x_lo, mut x_hi, mut y_lo, mut y_hi) = (ax, ax, ay, ay);
    let mut include = |a: f64| {
        let (s, c) = a.sin_cos();
        x_lo = x_lo.min(ax + r * c);
        x_hi = x_hi.max(ax + r * c);
        y_lo = y_lo.min(ay + r * s);
        y_hi = y_hi.max(ay + r * s);
    };
    include(cone.axis_rad - half);
    include(cone.axis_rad + half);
    for k in -4..=4 {
        let a = f64::from(k) * std::f64::consts::FRAC_PI_2;
        let off = wrap_angle(a - cone.axis_rad);
        if off.abs() <= half {
            include(a);
        }
    }
    let inv = 1.0 / cell_size_m;
    let (ix0, ix1) = ((x_lo * inv).floor() as i32, (x_hi * inv).floor() as i32);
    let (iy0, iy1) = ((y_lo * inv).floor() as i32, (y_hi * inv).floor() as i32);
    for iy in iy0..=iy1 {
        let cy = (f64::from(iy) + 0.5) * cell_size_m;
        for ix in ix0..=ix1 {
            let cx = (f64::from(ix) + 0.5) * cell_size_m;
            visit(CellIndex::new(ix, iy), &|| test.locate(cx, cy));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashSet;

    #[test]
    fn axis_aligned_ray_visits_consecutive_cells_with_exact_intervals() {
        let mut seen = Vec::new();
        walk_ray(0.1, (0.05, 0.05), (1.0, 0.0), 0.42, |c, t0, t1| {
            seen.push((c, t0, t1));
            true
        });
        let ix: Vec<i32> = seen.iter().map(|s| s.0.ix).collect();
        assert_eq!(ix, vec![0, 1, 2, 3, 4]);
        assert!(seen.iter().all(|s| s.0.iy == 0));
        assert!((seen[0].2 - 0.05).abs() < 1e-12);
        assert!((seen[4].1 - 0.35).abs() < 1e-12 && (seen[4].2 - 0.42).abs() < 1e-12);
    }

    #[test]
    fn diagonal_ray_in_negative_direction_steps_one_axis_at_a_time() {
        let mut cells = Vec::new();
        let (s, c) = (-2.5_f64).sin_cos();
        walk_ray(0.05, (0.013, -0.021), (c, s), 1.0, |cell, t0, t1| {
            assert!(t1 >= t0);
            cells.push(cell);
            true
        });
        for w in cells.windows(2) {
            let step = (w[1].ix - w[0].ix).abs() + (w[1].iy - w[0].iy).abs();
            assert_eq!(step, 1, "{:?} -> {:?}", w[0], w[1]);
        }
        let unique: HashSet<_> = cells.iter().collect();
        assert_eq!(unique.len(), cells.len());
    }

    #[test]
    fn cone_sweep_visits_each_cell_once_and_only_inside() {
        let cone = Cone {
            apex_x_m: 0.31,
            apex_y_m: -0.2,
            axis_rad: 2.0,
            half_angle_rad: 15f64.to_radians(),
            radius_m: 2.0,
        };
        let mut seen = HashSet::new();
        sweep_cone(0.05, &cone, |c, d, theta| {
            assert!(seen.insert(c), "visited twice: {c:?}");
            assert!(d <= 2.0 && theta.abs() <= 15f64.to_radians() + 1e-9);
        });
        // Sector area / cell area: 0.5 · r² · 2h / s².
        let expected = 0.5 * 4.0 * (30f64.to_radians()) / 0.0025;
        let n = seen.len() as f64;
        assert!(
            (n - expected).abs() / expected < 0.05,
            "{n} cells vs {expected}"
        );
    }
}
