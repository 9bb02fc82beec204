//! The search of Eq. 7: the pose that maximises the scan's log-likelihood in
//! the local map plus the log of the motion model around the prediction.
//!
//! Owns the objective and the two stages that maximise it:
//! 1. a correlative branch and bound over (x, y, θ) inside a window: for
//!    every angle on a grid fine enough that the farthest points move about a
//!    cell per step, translations in blocks of 4 × 4 cells are scored by an
//!    upper bound (the local map's coarse `bound` grid), best first, and a
//!    block is opened (its 16 translations scored exactly on the fine field)
//!    only while its bound beats the best exact score so far. The result is
//!    the grid optimum, not a hill-climb that can stall in a local peak;
//! 2. a Levenberg-Marquardt refinement (nalgebra, 3 × 3), for sub-cell and
//!    sub-step accuracy. A point on a surface is measured across it only
//!    (point to line, along the surface normal the scan itself gives): a
//!    point on a long wall says nothing about where along the wall the robot
//!    is, and must not pretend to. Its Gauss-Newton Hessian is the scan's
//!    information matrix ([`Found::information`]): large across walls, near
//!    zero along a featureless corridor. With the motion model's Gaussian in
//!    the same objective, a direction the scan pins follows the scan and a
//!    direction it leaves free follows the prediction (docs/model.md Eq. 7: the
//!    likelihood times the motion model, now with the likelihood's own
//!    shape rather than a point-to-point bowl that is round everywhere).
//!
//! Robustness (`docs/model.md`, the paper's failure with people near the robot):
//! the per-point term is ln(ε + f) with f in [0, 1], so a point far from
//! anything in the map costs at most ln(1/ε) and has zero gradient: it stops
//! pulling instead of dragging the pose towards something wrong. This module
//! is pure: points and map in, pose out; no clock, no I/O.

use std::f64::consts::PI;

use fusemap_hal::sample::{wrap_angle, Pose2};
use nalgebra::{Matrix3, Vector3};

use super::local_map::{fine_level, LocalMap, BLOCK};

/// The motion model as the search sees it: a Gaussian around the predicted
/// pose, isotropic in position.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Prior {
    pub mean: Pose2,
    pub sigma_xy_m: f64,
    pub sigma_theta_rad: f64,
}

/// Beyond this many σ the refinement's motion model grows linearly rather
/// than quadratically (Huber): odometry that is usually good but now and
/// then slips must not drag a well-matched scan back by its usual weight.
pub const PRIOR_HUBER_SIGMAS: f64 = 2.0;

impl Prior {
    /// The refinement's robust prior at `p`: energy (−ln density, Huber in
    /// the position's and the heading's Mahalanobis distance), its descent
    /// direction and its Gauss-Newton Hessian (IRLS weights).
    fn robust_terms(&self, p: &Pose2) -> (f64, Vector3<f64>, Matrix3<f64>) {
        let k = PRIOR_HUBER_SIGMAS;
        let d = Vector3::new(
            p.x_m - self.mean.x_m,
            p.y_m - self.mean.y_m,
            wrap_angle(p.theta_rad - self.mean.theta_rad),
        );
        let huber = |r: f64| {
            if r <= k {
                (0.5 * r * r, 1.0)
            } else {
                (k * r - 0.5 * k * k, k / r)
            }
        };
        let rxy = d[0].hypot(d[1]) / self.sigma_xy_m;
        let rth = d[2].abs() / self.sigma_theta_rad;
        let (exy, wxy) = huber(rxy);
        let (eth, wth) = huber(rth);
        let ixy = wxy / (self.sigma_xy_m * self.sigma_xy_m);
        let ith = wth / (self.sigma_theta_rad * self.sigma_theta_rad);
        let h = Matrix3::from_diagonal(&Vector3::new(ixy, ixy, ith));
        (exy + eth, -(h * d), h)
    }

    /// ln of the (unnormalised) Gaussian at `p`.
    pub fn log_density(&self, p: &Pose2) -> f64 {
        let dx = (p.x_m - self.mean.x_m) / self.sigma_xy_m;
        let dy = (p.y_m - self.mean.y_m) / self.sigma_xy_m;
        let dt = wrap_angle(p.theta_rad - self.mean.theta_rad) / self.sigma_theta_rad;
        -0.5 * (dx * dx + dy * dy + dt * dt)
    }
}

/// How far the search looks (half-widths), around the prediction or
/// around `centre` when one is given.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Window {
    pub xy_m: f64,
    pub theta_rad: f64,
    /// Where the window is centred; `None`: the prior's mean.
    pub centre: Option<Pose2>,
}

/// Search settings taken from the matcher's config.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SearchParams {
    /// ε of ln(ε + f): the floor of a point's likelihood.
    pub floor: f64,
    /// Weight of the scan term against the motion model.
    pub likelihood_weight: f64,
    pub angle_step_min_rad: f64,
    pub angle_step_max_rad: f64,
    pub refine_iterations: usize,
}

/// What the search found.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Found {
    pub pose: Pose2,
    /// The log-likelihood objective at `pose` (bilinear field).
    pub score: f64,
    /// Mean field value of the points at `pose`, 0..1: how much of the scan
    /// the local map explains.
    pub quality: f64,
    /// The scan's information about the pose at `pose`: the Gauss-Newton
    /// Hessian of its term of the objective (x, y in metres, θ in radians;
    /// the motion model's part is not included).
    pub information: Matrix3<f64>,
    /// The pose lies on the edge of the window (within a cell or an angle
    /// step): the optimum may be outside it.
    pub at_edge: bool,
    /// Blocks whose 16 translations were scored exactly.
    pub blocks_opened: usize,
    pub blocks_total: usize,
    /// The grid's best optimum was set aside for this one by a caller that
    /// priced them ([`grid_search`]'s other optima).
    pub set_aside: bool,
}

/// Angle step: the farthest (90th percentile) point moves about one cell.
pub fn angle_step(points_m: &[(f64, f64)], cell_m: f64, p: &SearchParams) -> f64 {
    let mut r: Vec<f64> = points_m.iter().map(|&(x, y)| x.hypot(y)).collect();
    if r.is_empty() {
        return p.angle_step_max_rad;
    }
    let k = (r.len() * 9 / 10).min(r.len() - 1);
    let (_, far, _) = r.select_nth_unstable_by(k, f64::total_cmp);
    (cell_m / far.max(1e-3)).clamp(p.angle_step_min_rad, p.angle_step_max_rad)
}

/// Floor division for cell to block.
#[inline]
fn block_of(i: i32) -> i32 {
    i.div_euclid(BLOCK)
}

/// A local optimum of the grid search: its exact grid score (the scan's
/// log-likelihood on the quantised field plus the motion model's log
/// density) and its pose.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Mode {
    pub score: f64,
    pub pose: Pose2,
}

/// How many optima the grid search keeps, and how far apart two must be
/// (in position or in heading) to count as two.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Distinct {
    pub count: usize,
    pub xy_m: f64,
    pub theta_rad: f64,
}

impl Distinct {
    /// The single best pose of the window.
    pub const ONE: Distinct = Distinct {
        count: 1,
        xy_m: 0.0,
        theta_rad: 0.0,
    };
}

/// What the branch and bound found: its optima, best first, and what the
/// refinement and the report need from it.
#[derive(Clone, Debug)]
pub struct GridSearch {
    pub modes: Vec<Mode>,
    /// The angle step searched.
    pub dtheta: f64,
    blocks_opened: usize,
    blocks_total: usize,
}

/// The kept optima during the branch and bound: (score, angle index, a, b).
struct Kept {
    max: usize,
    /// Two optima closer than this (angle steps, cells) on every axis are
    /// one: the better stays.
    near_k: i32,
    near_ab: i32,
    /// Angle steps in a full turn when the window spans one (its two ends
    /// are then the same heading), else `None`.
    period_k: Option<i32>,
    list: Vec<(f32, u32, i32, i32, i32)>,
    /// The worst kept score once `max` are kept (−∞ before): a score not
    /// above it changes nothing, so the hot loop asks only this.
    floor: f32,
}

impl Kept {
    /// The score a block's bound must beat to be opened.
    fn threshold(&self) -> f32 {
        self.floor
    }

    fn offer(&mut self, score: f32, ai: u32, k: i32, a: i32, b: i32) {
        if score <= self.floor {
            return;
        }
        let near = self.list.iter().position(|e| {
            let dk = (e.2 - k).abs();
            let dk = self.period_k.map_or(dk, |p| (dk % p).min(p - dk % p));
            dk <= self.near_k && (e.3 - a).abs() <= self.near_ab && (e.4 - b).abs() <= self.near_ab
        });
        let slot = match near {
            Some(i) => Some(i),
            None if self.list.len() < self.max => {
                self.list.push((f32::NEG_INFINITY, ai, k, a, b));
                Some(self.list.len() - 1)
            }
            None => self
                .list
                .iter()
                .enumerate()
                .min_by(|x, y| x.1 .0.total_cmp(&y.1 .0))
                .map(|(i, _)| i),
        };
        if let Some(e) = slot.and_then(|i| self.list.get_mut(i)) {
            if score > e.0 {
                *e = (score, ai, k, a, b);
            }
        }
        if self.list.len() >= self.max {
            self.floor = self.list.iter().map(|e| e.0).fold(f32::INFINITY, f32::min);
        }
    }
}

/// The grid optimum by branch and bound, then refined. `normals_m` holds
/// each point's surface normal in the robot frame, or `None` (an isolated
/// point, a corner: measured to its nearest hit in both directions); an
/// empty slice means none has one.
pub fn search(
    map: &LocalMap,
    points_m: &[(f64, f64)],
    normals_m: &[Option<(f64, f64)>],
    prior: &Prior,
    window: &Window,
    p: &SearchParams,
) -> Found {
    let grid = grid_search(map, points_m, prior, window, p, Distinct::ONE);
    let start = grid
        .modes
        .first()
        .map_or(window.centre.unwrap_or(prior.mean), |m| m.pose);
    refine_from(map, points_m, normals_m, prior, window, p, &grid, start)
}

/// The branch and bound alone: the best `distinct.count` optima of the grid
/// inside `window`, each the best of its neighbourhood, best first. With
/// one kept it is the plain branch and bound; with more, a block is opened
/// while its bound beats the worst kept optimum, so the best optimum is the
/// same and the others are the best places elsewhere in the window.
pub fn grid_search(
    map: &LocalMap,
    points_m: &[(f64, f64)],
    prior: &Prior,
    window: &Window,
    p: &SearchParams,
    distinct: Distinct,
) -> GridSearch {
    let cell = map.cell_m();
    // ln(ε + v/255), weighted, for every quantised field value.
    let mut lut = [0f32; 256];
    for (v, l) in lut.iter_mut().enumerate() {
        *l = (p.likelihood_weight * (p.floor + v as f64 / 255.0).ln()) as f32;
    }
    let dtheta = angle_step(points_m, cell, p);
    let n_theta = (window.theta_rad.min(PI) / dtheta).ceil() as i32;
    let m = (window.xy_m / cell).ceil().max(1.0) as i32;
    let starts: Vec<i32> = (0..)
        .map(|k| -m + k * BLOCK)
        .take_while(|&a| a <= m)
        .collect();
    let n_pts = points_m.len();
    let mut bases: Vec<(i32, i32)> = Vec::with_capacity((2 * n_theta as usize + 1) * n_pts);
    let mut angles = Vec::with_capacity(2 * n_theta as usize + 1);
    // (bound, angle index, a0, b0)
    let mut cands: Vec<(f32, u32, i32, i32)> = Vec::new();
    let c0 = window.centre.unwrap_or(prior.mean);
    // The prior's mean relative to the window's centre, in cells and steps.
    let (ma, mb) = (
        (prior.mean.x_m - c0.x_m) / cell,
        (prior.mean.y_m - c0.y_m) / cell,
    );
    let mk = wrap_angle(prior.mean.theta_rad - c0.theta_rad) / dtheta;
    let prior_at = |k: i32, a: i32, b: i32| -> f64 {
        let dx = (f64::from(a) - ma) * cell / prior.sigma_xy_m;
        let dy = (f64::from(b) - mb) * cell / prior.sigma_xy_m;
        let dt = (f64::from(k) - mk) * dtheta / prior.sigma_theta_rad;
        -0.5 * (dx * dx + dy * dy + dt * dt)
    };
    let nearest = |x: f64, lo: i32| (x.round() as i32).clamp(lo, lo + BLOCK - 1);
    for k in -n_theta..=n_theta {
        let theta = c0.theta_rad + f64::from(k) * dtheta;
        let (s, c) = theta.sin_cos();
        let ai = angles.len() as u32;
        angles.push((k, theta));
        let first = bases.len();
        for &(x, y) in points_m {
            let wx = c0.x_m + c * x - s * y;
            let wy = c0.y_m + s * x + c * y;
            bases.push(map.cell_of(wx, wy));
        }
        let b = &bases[first..];
        for &a0 in &starts {
            for &b0 in &starts {
                let mut sum = 0f32;
                for &(bx, by) in b {
                    sum += lut[usize::from(map.bound_at(block_of(bx + a0), block_of(by + b0)))];
                }
                // The prior's best over the block: its translation nearest
                // the prediction.
                let na = nearest(ma, a0);
                let nb = nearest(mb, b0);
                cands.push((sum + prior_at(k, na, nb) as f32, ai, a0, b0));
            }
        }
    }
    cands.sort_unstable_by(|x, y| y.0.total_cmp(&x.0));
    let mut kept = Kept {
        max: distinct.count.max(1),
        near_k: (distinct.theta_rad / dtheta).ceil() as i32,
        near_ab: (distinct.xy_m / cell).ceil() as i32,
        period_k: (f64::from(2 * n_theta + 1) * dtheta >= 2.0 * PI)
            .then(|| (2.0 * PI / dtheta).round() as i32),
        list: Vec::new(),
        floor: f32::NEG_INFINITY,
    };
    let mut opened = 0;
    for &(bound, ai, a0, b0) in &cands {
        if bound <= kept.threshold() {
            break;
        }
        opened += 1;
        let b = &bases[ai as usize * n_pts..(ai as usize + 1) * n_pts];
        let k = angles[ai as usize].0;
        for sb in 0..BLOCK {
            let bb = b0 + sb;
            if bb > m {
                break;
            }
            for sa in 0..BLOCK {
                let aa = a0 + sa;
                if aa > m {
                    break;
                }
                let mut sum = 0f32;
                for &(bx, by) in b {
                    sum += lut[usize::from(fine_level(map.field_at(bx + aa, by + bb)))];
                }
                let score = sum + prior_at(k, aa, bb) as f32;
                kept.offer(score, ai, k, aa, bb);
            }
        }
    }
    kept.list.sort_by(|x, y| y.0.total_cmp(&x.0));
    let modes = kept
        .list
        .iter()
        .map(|&(score, ai, _, a, b)| Mode {
            score: f64::from(score),
            pose: Pose2::new(
                c0.x_m + f64::from(a) * cell,
                c0.y_m + f64::from(b) * cell,
                wrap_angle(angles.get(ai as usize).map_or(c0.theta_rad, |a| a.1)),
            ),
        })
        .collect();
    GridSearch {
        modes,
        dtheta,
        blocks_opened: opened,
        blocks_total: cands.len(),
    }
}

/// The refinement alone from `start` (no grid search): for a pose already
/// in its basin, with a few of the points it was found with left out.
pub fn polish(
    map: &LocalMap,
    points_m: &[(f64, f64)],
    normals_m: &[Option<(f64, f64)>],
    prior: &Prior,
    window: &Window,
    p: &SearchParams,
    start: Pose2,
) -> Found {
    let grid = GridSearch {
        modes: Vec::new(),
        dtheta: angle_step(points_m, map.cell_m(), p),
        blocks_opened: 0,
        blocks_total: 0,
    };
    refine_from(map, points_m, normals_m, prior, window, p, &grid, start)
}

/// The refinement of a grid optimum `start` of `grid` (sub-cell, sub-step),
/// with the scan's information and the report.
#[allow(clippy::too_many_arguments)]
pub fn refine_from(
    map: &LocalMap,
    points_m: &[(f64, f64)],
    normals_m: &[Option<(f64, f64)>],
    prior: &Prior,
    window: &Window,
    p: &SearchParams,
    grid: &GridSearch,
    start: Pose2,
) -> Found {
    let cell = map.cell_m();
    let c0 = window.centre.unwrap_or(prior.mean);
    // The grid scored each point by the centre of the cell it falls in;
    // points fall at all fractions of a cell, so that rounding has no bias
    // and the refinement can start from the grid optimum as it is.
    let normal = |i: usize| normals_m.get(i).copied().flatten();
    let pose = refine(map, points_m, &normal, prior, p, start, window);
    let (_, information) = linearise(map, points_m, &normal, p, &pose);
    let dx = pose.x_m - c0.x_m;
    let dy = pose.y_m - c0.y_m;
    let dt = wrap_angle(pose.theta_rad - c0.theta_rad);
    let at_edge = dx.abs().max(dy.abs()) >= window.xy_m - cell
        || (window.theta_rad < PI && dt.abs() >= window.theta_rad - grid.dtheta);
    Found {
        pose,
        score: objective(map, points_m, prior, p, &pose),
        quality: quality(map, points_m, &pose),
        information,
        at_edge,
        blocks_opened: grid.blocks_opened,
        blocks_total: grid.blocks_total,
        set_aside: false,
    }
}

/// The objective on the bilinear field.
pub fn objective(
    map: &LocalMap,
    points_m: &[(f64, f64)],
    prior: &Prior,
    p: &SearchParams,
    pose: &Pose2,
) -> f64 {
    let (s, c) = pose.theta_rad.sin_cos();
    let mut sum = 0.0;
    for &(x, y) in points_m {
        let (v, _, _) = map.field_smooth(pose.x_m + c * x - s * y, pose.y_m + s * x + c * y);
        sum += (p.floor + v).ln();
    }
    p.likelihood_weight * sum + prior.log_density(pose)
}

/// Mean bilinear field value of the points at `pose`.
pub fn quality(map: &LocalMap, points_m: &[(f64, f64)], pose: &Pose2) -> f64 {
    if points_m.is_empty() {
        return 0.0;
    }
    let (s, c) = pose.theta_rad.sin_cos();
    let sum: f64 = points_m
        .iter()
        .map(|&(x, y)| {
            map.field_smooth(pose.x_m + c * x - s * y, pose.y_m + s * x + c * y)
                .0
        })
        .sum();
    sum / points_m.len() as f64
}

/// One point's residual at a pose: across its surface when it has a normal
/// (point to line), else to its nearest mean hit in both directions (point
/// to point). `None` when no hit is within 3σ (the point neither pulls nor
/// pushes). Returns the residual rows (one or two) with their Jacobians
/// with respect to (x, y, θ).
fn residual(
    map: &LocalMap,
    p: (f64, f64),
    normal: Option<(f64, f64)>,
    pose: &Pose2,
    (s, c): (f64, f64),
) -> Option<[(f64, Vector3<f64>); 2]> {
    let (qx, qy) = (c * p.0 - s * p.1, s * p.0 + c * p.1);
    let (ex, ey) = map.nearest_hit(pose.x_m + qx, pose.y_m + qy)?;
    // Rows of ∂(point)/∂(x, y, θ).
    let jx = Vector3::new(1.0, 0.0, -qy);
    let jy = Vector3::new(0.0, 1.0, qx);
    Some(match normal {
        Some((nx, ny)) => {
            // The normal turns with the scan; its own derivative times the
            // residual is second order and left out.
            let (wx, wy) = (c * nx - s * ny, s * nx + c * ny);
            [
                (wx * ex + wy * ey, jx * wx + jy * wy),
                (0.0, Vector3::zeros()),
            ]
        }
        None => [(ex, jx), (ey, jy)],
    })
}

/// The scan term's robust energy E_s = w Σ (1 − exp(−r²/2σ²)) over the
/// residual rows (w per row for a point with no hit near), its descent
/// direction and its Gauss-Newton Hessian (IRLS weights exp(−r²/2σ²)), at
/// `pose`. The Hessian is the scan's information about the pose.
fn linearise(
    map: &LocalMap,
    points_m: &[(f64, f64)],
    normal: &dyn Fn(usize) -> Option<(f64, f64)>,
    p: &SearchParams,
    pose: &Pose2,
) -> ((f64, Vector3<f64>), Matrix3<f64>) {
    let s2 = map.sigma_m() * map.sigma_m();
    let w = p.likelihood_weight;
    let sc = pose.theta_rad.sin_cos();
    let mut e = 0.0;
    let mut g = Vector3::zeros();
    let mut h = Matrix3::zeros();
    for (i, &pt) in points_m.iter().enumerate() {
        let n = normal(i);
        let rows = if n.is_some() { 1 } else { 2 };
        let Some(res) = residual(map, pt, n, pose, sc) else {
            e += w * rows as f64;
            continue;
        };
        for &(r, ref j) in &res[..rows] {
            let f = (-0.5 * r * r / s2).exp();
            e += w * (1.0 - f);
            let k = w * f / s2;
            g -= j * (k * r);
            h += (j * j.transpose()) * k;
        }
    }
    ((e, g), h)
}

/// Levenberg-Marquardt refinement of E = E_s + the prior's robust energy
/// ([`linearise`] for E_s, [`Prior::robust_terms`]): maximising the summed likelihood is the Welsch
/// robust loss, solved as iteratively reweighted least squares. Near points
/// carry the fit; a point far from the map has a tiny weight, and none
/// beyond 3σ, so it neither pulls nor pushes. (Gauss-Newton on the field's
/// own gradient is the wrong way round: that gradient vanishes at the crest,
/// so the points that fit best would count least.) Along a direction the
/// scan does not constrain the prior alone moves the pose, so the result
/// follows the prediction there. Steps that leave the search window are
/// refused: the window is what the motion model allows.
fn refine(
    map: &LocalMap,
    points_m: &[(f64, f64)],
    normal: &dyn Fn(usize) -> Option<(f64, f64)>,
    prior: &Prior,
    p: &SearchParams,
    start: Pose2,
    window: &Window,
) -> Pose2 {
    let c0 = window.centre.unwrap_or(prior.mean);
    let energy = |pose: &Pose2| -> f64 {
        let ((e, _), _) = linearise(map, points_m, normal, p, pose);
        e + prior.robust_terms(pose).0
    };
    let mut pose = start;
    let mut e = energy(&pose);
    let mut lambda = 1e-4;
    for _ in 0..p.refine_iterations {
        let ((_, mut g), mut h) = linearise(map, points_m, normal, p, &pose);
        let (_, pg, ph) = prior.robust_terms(&pose);
        g += pg;
        h += ph;
        let mut improved = false;
        for _ in 0..6 {
            let mut damped = h;
            for i in 0..3 {
                damped[(i, i)] += lambda * h[(i, i)].max(1e-9);
            }
            let Some(step) = damped.lu().solve(&g) else {
                lambda *= 10.0;
                continue;
            };
            let cand = Pose2::new(
                pose.x_m + step[0],
                pose.y_m + step[1],
                wrap_angle(pose.theta_rad + step[2]),
            );
            let inside = (cand.x_m - c0.x_m).abs() <= window.xy_m
                && (cand.y_m - c0.y_m).abs() <= window.xy_m
                && wrap_angle(cand.theta_rad - c0.theta_rad).abs() <= window.theta_rad.min(PI);
            let ce = if inside { energy(&cand) } else { f64::INFINITY };
            if ce <= e {
                let moved = step[0].hypot(step[1]) + step[2].abs();
                pose = cand;
                e = ce;
                lambda = (lambda * 0.1).max(1e-7);
                improved = moved > 1e-6;
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    pose
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> SearchParams {
        SearchParams {
            floor: 0.05,
            likelihood_weight: 1.0,
            angle_step_min_rad: 0.1f64.to_radians(),
            angle_step_max_rad: 1f64.to_radians(),
            refine_iterations: 20,
        }
    }

    /// An L-shaped corner plus a post: constrains x, y and θ.
    fn room() -> Vec<(f64, f64)> {
        let mut pts = Vec::new();
        for k in 0..120 {
            pts.push((-2.0 + 0.05 * k as f64, 2.0));
            pts.push((3.0, -2.0 + 0.05 * k as f64));
        }
        for k in 0..10 {
            pts.push((-1.0 + 0.02 * k as f64, -1.5));
        }
        pts
    }

    #[test]
    fn kept_optima_at_either_end_of_a_full_turn_are_one() {
        // 72 steps of 5 deg: k = -36 and k = 36 are both 180 deg.
        let kept = |period_k| {
            let mut kept = Kept {
                max: 2,
                near_k: 2,
                near_ab: 2,
                period_k,
                list: Vec::new(),
                floor: f32::NEG_INFINITY,
            };
            kept.offer(5.0, 0, -36, 0, 0);
            kept.offer(4.0, 1, 35, 1, 0);
            kept.offer(3.0, 2, 0, 0, 0);
            kept.list
        };
        let full = kept(Some(72));
        assert_eq!(full.len(), 2, "{full:?}");
        assert_eq!((full[0].0, full[0].2), (5.0, -36));
        assert_eq!((full[1].0, full[1].2), (3.0, 0));
        // A window short of a full turn: its ends are different headings.
        assert_eq!(
            kept(None).iter().map(|e| e.2).collect::<Vec<_>>(),
            [-36, 35]
        );
    }

    #[test]
    fn search_recovers_an_offset_pose_to_sub_cell() {
        let mut map = LocalMap::new(0.05, 20.0, 0.1, 4);
        map.push_scan(room());
        let truth = Pose2::new(0.23, -0.17, 0.06);
        // The scan as seen from `truth`: world points in its frame.
        let scan = crate::testkit::seen_from(&room(), &truth, 2);
        let prior = Prior {
            mean: Pose2::IDENTITY,
            sigma_xy_m: 1.0,
            sigma_theta_rad: 0.5,
        };
        let window = Window {
            xy_m: 0.5,
            theta_rad: 0.2,
            centre: None,
        };
        let f = search(&map, &scan, &[], &prior, &window, &params());
        assert!((f.pose.x_m - truth.x_m).abs() < 0.01, "{:?}", f.pose);
        assert!((f.pose.y_m - truth.y_m).abs() < 0.01, "{:?}", f.pose);
        assert!(
            (f.pose.theta_rad - truth.theta_rad).abs() < 0.003,
            "{:?}",
            f.pose
        );
        assert!(f.quality > 0.8, "quality {}", f.quality);
        assert!(f.blocks_opened < f.blocks_total / 4, "{f:?}");
    }

    #[test]
    fn points_far_from_the_map_do_not_move_the_pose() {
        let mut map = LocalMap::new(0.05, 20.0, 0.1, 4);
        map.push_scan(room());
        let mut scan = room();
        // A "person": a dense blob of points the map has never seen.
        for k in 0..60 {
            let a = k as f64 * 0.1;
            scan.push((0.8 + 0.2 * a.cos(), 0.5 + 0.2 * a.sin()));
        }
        let prior = Prior {
            mean: Pose2::new(0.1, 0.1, 0.02),
            sigma_xy_m: 1.0,
            sigma_theta_rad: 0.5,
        };
        let window = Window {
            xy_m: 0.4,
            theta_rad: 0.1,
            centre: None,
        };
        let f = search(&map, &scan, &[], &prior, &window, &params());
        assert!(
            f.pose.x_m.abs() < 0.01 && f.pose.y_m.abs() < 0.01,
            "{:?}",
            f.pose
        );
        assert!(f.pose.theta_rad.abs() < 0.003, "{:?}", f.pose);
    }
}
