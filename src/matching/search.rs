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
//! 2. a Levenberg-Marquardt refinement (nalgebra, 3 × 3) on the bilinear
//!    field, for sub-cell and sub-step accuracy.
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

impl Prior {
    /// ln of the (unnormalised) Gaussian at `p`.
    pub fn log_density(&self, p: &Pose2) -> f64 {
        let dx = (p.x_m - self.mean.x_m) / self.sigma_xy_m;
        let dy = (p.y_m - self.mean.y_m) / self.sigma_xy_m;
        let dt = wrap_angle(p.theta_rad - self.mean.theta_rad) / self.sigma_theta_rad;
        -0.5 * (dx * dx + dy * dy + dt * dt)
    }
}

/// How far the search looks around the prediction (half-widths).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Window {
    pub xy_m: f64,
    pub theta_rad: f64,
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
    /// Blocks whose 16 translations were scored exactly.
    pub blocks_opened: usize,
    pub blocks_total: usize,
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

/// The grid optimum by branch and bound, then refined.
pub fn search(
    map: &LocalMap,
    points_m: &[(f64, f64)],
    prior: &Prior,
    window: &Window,
    p: &SearchParams,
) -> Found {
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
    let prior_at = |k: i32, a: i32, b: i32| -> f64 {
        let dx = f64::from(a) * cell / prior.sigma_xy_m;
        let dy = f64::from(b) * cell / prior.sigma_xy_m;
        let dt = f64::from(k) * dtheta / prior.sigma_theta_rad;
        -0.5 * (dx * dx + dy * dy + dt * dt)
    };
    for k in -n_theta..=n_theta {
        let theta = prior.mean.theta_rad + f64::from(k) * dtheta;
        let (s, c) = theta.sin_cos();
        let ai = angles.len() as u32;
        angles.push((k, theta));
        let first = bases.len();
        for &(x, y) in points_m {
            let wx = prior.mean.x_m + c * x - s * y;
            let wy = prior.mean.y_m + s * x + c * y;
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
                let na = 0.clamp(a0, a0 + BLOCK - 1);
                let nb = 0.clamp(b0, b0 + BLOCK - 1);
                cands.push((sum + prior_at(k, na, nb) as f32, ai, a0, b0));
            }
        }
    }
    cands.sort_unstable_by(|x, y| y.0.total_cmp(&x.0));
    let mut best = (f32::NEG_INFINITY, 0u32, 0i32, 0i32);
    let mut opened = 0;
    for &(bound, ai, a0, b0) in &cands {
        if bound <= best.0 {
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
                if score > best.0 {
                    best = (score, ai, aa, bb);
                }
            }
        }
    }
    let grid_pose = Pose2::new(
        prior.mean.x_m + f64::from(best.2) * cell,
        prior.mean.y_m + f64::from(best.3) * cell,
        wrap_angle(
            angles
                .get(best.1 as usize)
                .map_or(prior.mean.theta_rad, |a| a.1),
        ),
    );
    // The grid scored each point by the centre of the cell it falls in;
    // points fall at all fractions of a cell, so that rounding has no bias
    // and the refinement can start from the grid optimum as it is.
    let start = grid_pose;
    let pose = refine(map, points_m, prior, p, start, cell, dtheta);
    Found {
        pose,
        score: objective(map, points_m, prior, p, &pose),
        quality: quality(map, points_m, &pose),
        blocks_opened: opened,
        blocks_total: cands.len(),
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

/// Levenberg-Marquardt refinement of E = w Σ (1 − f_i) + ½ Mahalanobis²
/// of the prior, f_i = exp(−d_i²/2σ²) and d_i the distance from point i to
/// its nearest mean hit: maximising the summed field is the Welsch robust
/// loss, solved as iteratively reweighted point-to-hit least squares with
/// weights f_i. Near points (f ≈ 1) carry the fit; a point far from the map
/// has a tiny weight, and none beyond 3σ, so it neither pulls nor pushes.
/// (Gauss-Newton on the field's own gradient is the wrong way round: that
/// gradient vanishes at the crest, so the points that fit best would count
/// least.) Steps that leave a two-cell, two-angle-step box around the grid
/// optimum are refused: the grid already chose the basin.
fn refine(
    map: &LocalMap,
    points_m: &[(f64, f64)],
    prior: &Prior,
    p: &SearchParams,
    start: Pose2,
    cell: f64,
    dtheta: f64,
) -> Pose2 {
    let s2 = map.sigma_m() * map.sigma_m();
    let w = p.likelihood_weight / s2;
    let energy = |pose: &Pose2| -> f64 {
        let (s, c) = pose.theta_rad.sin_cos();
        let mut e = 0.0;
        for &(x, y) in points_m {
            let (v, _, _) = map.field_smooth(pose.x_m + c * x - s * y, pose.y_m + s * x + c * y);
            e += 1.0 - v;
        }
        p.likelihood_weight * e - prior.log_density(pose)
    };
    let mut pose = start;
    let mut e = energy(&pose);
    let mut lambda = 1e-4;
    let (isx, ist) = (
        1.0 / (prior.sigma_xy_m * prior.sigma_xy_m),
        1.0 / (prior.sigma_theta_rad * prior.sigma_theta_rad),
    );
    for _ in 0..p.refine_iterations {
        let (s, c) = pose.theta_rad.sin_cos();
        // Descent direction −∂E and the Gauss-Newton Hessian.
        let mut g = Vector3::zeros();
        let mut h = Matrix3::zeros();
        for &(x, y) in points_m {
            let (qx, qy) = (c * x - s * y, s * x + c * y);
            let Some((ex, ey)) = map.nearest_hit(pose.x_m + qx, pose.y_m + qy) else {
                continue;
            };
            let f = (-0.5 * (ex * ex + ey * ey) / s2).exp();
            // Rows of ∂(point)/∂(x, y, θ).
            let jx = Vector3::new(1.0, 0.0, -qy);
            let jy = Vector3::new(0.0, 1.0, qx);
            g -= (w * f) * (jx * ex + jy * ey);
            h += (w * f) * (jx * jx.transpose() + jy * jy.transpose());
        }
        g -= Vector3::new(
            (pose.x_m - prior.mean.x_m) * isx,
            (pose.y_m - prior.mean.y_m) * isx,
            wrap_angle(pose.theta_rad - prior.mean.theta_rad) * ist,
        );
        h += Matrix3::from_diagonal(&Vector3::new(isx, isx, ist));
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
            let inside = (cand.x_m - start.x_m).abs() <= 2.0 * cell
                && (cand.y_m - start.y_m).abs() <= 2.0 * cell
                && wrap_angle(cand.theta_rad - start.theta_rad).abs() <= 2.0 * dtheta;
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
    fn search_recovers_an_offset_pose_to_sub_cell() {
        let mut map = LocalMap::new(0.05, 20.0, 0.1, 4);
        map.push_scan(room());
        let truth = Pose2::new(0.23, -0.17, 0.06);
        // The scan as seen from `truth`: world points in its frame.
        let inv = truth.inverse();
        let scan: Vec<(f64, f64)> = room()
            .iter()
            .step_by(2)
            .map(|&(x, y)| inv.transform_point(x, y))
            .collect();
        let prior = Prior {
            mean: Pose2::IDENTITY,
            sigma_xy_m: 1.0,
            sigma_theta_rad: 0.5,
        };
        let window = Window {
            xy_m: 0.5,
            theta_rad: 0.2,
        };
        let f = search(&map, &scan, &prior, &window, &params());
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
        };
        let f = search(&map, &scan, &prior, &window, &params());
        assert!(
            f.pose.x_m.abs() < 0.01 && f.pose.y_m.abs() < 0.01,
            "{:?}",
            f.pose
        );
        assert!(f.pose.theta_rad.abs() < 0.003, "{:?}", f.pose);
    }
}
