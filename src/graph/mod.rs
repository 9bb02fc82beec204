//! The sparse pose graph on SE(2) and its optimiser.
//!
//! Owns the graph's residuals and their Jacobians, the robust loss, and a
//! Levenberg–Marquardt loop over the sparse normal equations
//! ([`sparse`]). Nodes are robot poses in the map frame; an edge says "the
//! pose of `to` seen from `from` is `z`, with information Ω" (the inverse
//! of the measurement's covariance, in the frame of `from`). The first
//! node is held fixed (the map frame's gauge).
//!
//! Residual of an edge (Konolige et al.'s SPA form, as
//! `docs/loops.md` states it): the prediction h = x_i⁻¹ ∘ x_j, the error
//! e = (h_t − z_t, wrap(h_θ − z_θ)), the cost eᵀΩe. Edges marked robust
//! (loop closures) go through a Huber loss on the Mahalanobis distance
//! √(eᵀΩe), so one wrong loop pulls with a bounded force instead of
//! folding the map. Pure: poses and edges in, poses out; the caller's
//! clock is only read for the report's times.

pub mod sparse;

use std::time::{Duration, Instant};

use nalgebra::{Matrix3, Vector3};

use crate::hal::sample::{wrap_angle, Pose2};
use sparse::{BlockMatrix, Symbolic};

/// What an edge stands for (for counts and tests; the solver treats them
/// alike but for `robust`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum EdgeKind {
    /// Consecutive nodes: the scan matcher's relative pose.
    Sequential,
    /// A loop closure: a node matched against an older submap.
    Loop,
}

/// One measurement between two nodes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Edge {
    pub from: usize,
    pub to: usize,
    /// The pose of `to` in the frame of `from`.
    pub z: Pose2,
    /// Ω, in the frame of `from` (x, y, θ).
    pub information: Matrix3<f64>,
    pub kind: EdgeKind,
    /// Under the Huber loss.
    pub robust: bool,
}

impl Edge {
    /// The error e and its Jacobians with respect to `from` and `to`.
    fn linearise(&self, xi: &Pose2, xj: &Pose2) -> (Vector3<f64>, Matrix3<f64>, Matrix3<f64>) {
        let (s, c) = xi.theta_rad.sin_cos();
        let (dx, dy) = (xj.x_m - xi.x_m, xj.y_m - xi.y_m);
        let ht = (c * dx + s * dy, -s * dx + c * dy);
        let e = Vector3::new(
            ht.0 - self.z.x_m,
            ht.1 - self.z.y_m,
            wrap_angle(xj.theta_rad - xi.theta_rad - self.z.theta_rad),
        );
        let (ji, jj) = between_jacobians(xi, xj);
        (e, ji, jj)
    }

    /// The error alone.
    pub fn error(&self, xi: &Pose2, xj: &Pose2) -> Vector3<f64> {
        self.linearise(xi, xj).0
    }

    /// √(eᵀΩe) at the given poses.
    pub fn mahalanobis(&self, xi: &Pose2, xj: &Pose2) -> f64 {
        let e = self.error(xi, xj);
        (e.transpose() * self.information * e)[0].max(0.0).sqrt()
    }
}

/// The Jacobians of xi⁻¹ ∘ xj (x, y in the frame of xi, and θ) with respect
/// to xi and to xj (map frame x, y, θ).
pub fn between_jacobians(xi: &Pose2, xj: &Pose2) -> (Matrix3<f64>, Matrix3<f64>) {
    let (s, c) = xi.theta_rad.sin_cos();
    let (dx, dy) = (xj.x_m - xi.x_m, xj.y_m - xi.y_m);
    #[rustfmt::skip]
        let ji = Matrix3::new(
            -c, -s, -s * dx + c * dy,
             s, -c, -c * dx - s * dy,
            0.0, 0.0, -1.0,
        );
    #[rustfmt::skip]
        let jj = Matrix3::new(
             c,  s, 0.0,
            -s,  c, 0.0,
            0.0, 0.0, 1.0,
        );
    (ji, jj)
}

/// How hard the optimiser tries.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SolveOptions {
    pub max_iterations: usize,
    /// Huber's threshold on the Mahalanobis distance of robust edges.
    pub huber_delta: f64,
    /// Stop when an accepted step lowers the cost by less than this
    /// fraction.
    pub min_relative_decrease: f64,
}

impl Default for SolveOptions {
    fn default() -> Self {
        SolveOptions {
            max_iterations: 20,
            huber_delta: 2.0,
            min_relative_decrease: 1e-6,
        }
    }
}

/// What a solve did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SolveReport {
    pub iterations: usize,
    pub initial_cost: f64,
    pub final_cost: f64,
    /// Blocks of the factor (diagonal included): the fill.
    pub factor_blocks: usize,
    pub analyse_time: Duration,
    pub total_time: Duration,
    /// A pivot was not positive definite (a node without a constraint):
    /// the poses are left as they were.
    pub failed: bool,
}

/// The cost of one edge under its loss, and the weight IRLS gives it.
fn robust_cost(edge: &Edge, e: &Vector3<f64>, delta: f64) -> (f64, f64) {
    let s2 = (e.transpose() * edge.information * e)[0].max(0.0);
    if !edge.robust || s2 <= delta * delta {
        (s2, 1.0)
    } else {
        let s = s2.sqrt();
        (2.0 * delta * s - delta * delta, delta / s)
    }
}

/// The total cost of `edges` at `poses`.
pub fn total_cost(poses: &[Pose2], edges: &[Edge], delta: f64) -> f64 {
    edges
        .iter()
        .filter(|e| e.from < poses.len() && e.to < poses.len())
        .map(|e| robust_cost(e, &e.error(&poses[e.from], &poses[e.to]), delta).0)
        .sum()
}

/// Optimises `poses` (node 0 fixed) under `edges` by Levenberg–Marquardt.
/// Edges naming a node beyond `poses` are ignored. The poses change only
/// by accepted steps: an error leaves them as they were.
pub fn optimise(poses: &mut [Pose2], edges: &[Edge], opts: &SolveOptions) -> SolveReport {
    let t0 = Instant::now();
    let n = poses.len();
    let mut report = SolveReport::default();
    if n < 2 {
        return report;
    }
    let edges: Vec<&Edge> = edges
        .iter()
        .filter(|e| e.from < n && e.to < n && e.from != e.to)
        .collect();
    if !connected(n, edges.iter().map(|e| (e.from, e.to))) {
        report.failed = true;
        report.total_time = t0.elapsed();
        return report;
    }
    // Variables are nodes 1..n (index v = node − 1).
    let var = |node: usize| node.checked_sub(1);
    let pairs = edges
        .iter()
        .filter_map(|e| Some((var(e.from)?, var(e.to)?)));
    let sym = Symbolic::analyse(n - 1, pairs);
    report.analyse_time = t0.elapsed();
    report.factor_blocks = sym.factor_blocks();
    let delta = opts.huber_delta;
    let mut cost = total_cost(poses, &edges.iter().map(|e| **e).collect::<Vec<_>>(), delta);
    report.initial_cost = cost;
    report.final_cost = cost;
    let mut lambda = 1e-4;
    let mut h = BlockMatrix::zeros(&sym);
    let mut g = vec![Vector3::zeros(); n - 1];
    let mut trial = poses.to_vec();
    for _ in 0..opts.max_iterations {
        // Gauss-Newton system at the current poses (IRLS weights).
        h.clear();
        g.iter_mut().for_each(|v| *v = Vector3::zeros());
        for e in &edges {
            let (err, ji, jj) = e.linearise(&poses[e.from], &poses[e.to]);
            let (_, w) = robust_cost(e, &err, delta);
            let om = e.information * w;
            let (vi, vj) = (var(e.from), var(e.to));
            if let Some(i) = vi {
                h.add(&sym, i, i, &(ji.transpose() * om * ji));
                g[i] += ji.transpose() * om * err;
            }
            if let Some(j) = vj {
                h.add(&sym, j, j, &(jj.transpose() * om * jj));
                g[j] += jj.transpose() * om * err;
            }
            if let (Some(i), Some(j)) = (vi, vj) {
                h.add(&sym, i, j, &(ji.transpose() * om * jj));
            }
        }
        let neg_g: Vec<Vector3<f64>> = g.iter().map(|v| -v).collect();
        let mut accepted = false;
        for _ in 0..8 {
            let mut damped = h.clone();
            for d in &mut damped.diag {
                for k in 0..3 {
                    d[(k, k)] += lambda * d[(k, k)].max(1e-9);
                }
            }
            let Ok(step) = sparse::solve(&sym, &mut damped, &neg_g) else {
                report.failed = true;
                report.total_time = t0.elapsed();
                return report;
            };
            trial.copy_from_slice(poses);
            for (v, d) in step.iter().enumerate() {
                let p = &mut trial[v + 1];
                *p = Pose2::new(p.x_m + d[0], p.y_m + d[1], wrap_angle(p.theta_rad + d[2]));
            }
            let c = edges
                .iter()
                .map(|e| robust_cost(e, &e.error(&trial[e.from], &trial[e.to]), delta).0)
                .sum::<f64>();
            if c < cost {
                let decrease = (cost - c) / cost.max(1e-300);
                poses.copy_from_slice(&trial);
                cost = c;
                lambda = (lambda * 0.1).max(1e-9);
                accepted = decrease >= opts.min_relative_decrease;
                if !accepted {
                    report.iterations += 1;
                }
                break;
            }
            lambda *= 10.0;
        }
        if !accepted {
            break;
        }
        report.iterations += 1;
    }
    report.final_cost = cost;
    report.total_time = t0.elapsed();
    report
}

/// True when every node of `0..n` is joined to node 0 through `pairs`
/// (otherwise part of the graph has no gauge and no solution).
fn connected(n: usize, pairs: impl Iterator<Item = (usize, usize)>) -> bool {
    let mut parent: Vec<usize> = (0..n).collect();
    fn root(p: &mut [usize], mut v: usize) -> usize {
        while p[v] != v {
            p[v] = p[p[v]];
            v = p[v];
        }
        v
    }
    for (a, b) in pairs {
        let (ra, rb) = (root(&mut parent, a), root(&mut parent, b));
        parent[ra.max(rb)] = ra.min(rb);
    }
    (0..n).all(|v| root(&mut parent, v) == 0)
}

/// Optimises, then drops the robust edge that the solution contradicts
/// most, if its Mahalanobis distance exceeds `reject_mahalanobis`, and
/// solves again, at most `max_rejections` times: the Huber loss bounds a
/// wrong loop's pull, this removes it. Returns the report of the last
/// solve and the indices (into `edges`) of the edges dropped.
pub fn optimise_rejecting(
    poses: &mut [Pose2],
    edges: &[Edge],
    opts: &SolveOptions,
    reject_mahalanobis: f64,
    max_rejections: usize,
) -> (SolveReport, Vec<usize>) {
    let start = poses.to_vec();
    let mut dropped: Vec<usize> = Vec::new();
    let mut total = Duration::ZERO;
    loop {
        let active: Vec<Edge> = edges
            .iter()
            .enumerate()
            .filter(|(i, _)| !dropped.contains(i))
            .map(|(_, e)| *e)
            .collect();
        let mut r = optimise(poses, &active, opts);
        total += r.total_time;
        r.total_time = total;
        let worst = edges
            .iter()
            .enumerate()
            .filter(|(i, e)| e.robust && !dropped.contains(i))
            .filter(|(_, e)| e.from < poses.len() && e.to < poses.len())
            .map(|(i, e)| (i, e.mahalanobis(&poses[e.from], &poses[e.to])))
            .max_by(|a, b| a.1.total_cmp(&b.1));
        match worst {
            Some((i, m))
                if m > reject_mahalanobis && dropped.len() < max_rejections && !r.failed =>
            {
                dropped.push(i);
                // Start again from where the graph was: the wrong edge
                // has bent the solution.
                poses.copy_from_slice(&start);
            }
            _ => return (r, dropped),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn info(sxy: f64, sth: f64) -> Matrix3<f64> {
        Matrix3::from_diagonal(&Vector3::new(
            1.0 / (sxy * sxy),
            1.0 / (sxy * sxy),
            1.0 / (sth * sth),
        ))
    }

    /// A square loop driven with a heading bias: the chain alone drifts,
    /// one loop edge back to the start pulls every pose onto the truth.
    fn square(n_side: usize) -> (Vec<Pose2>, Vec<Pose2>, Vec<Edge>) {
        let mut truth = vec![Pose2::IDENTITY];
        for k in 1..4 * n_side {
            let last = truth[k - 1];
            let turn = if k % n_side == 0 {
                std::f64::consts::FRAC_PI_2
            } else {
                0.0
            };
            truth.push(last.compose(&Pose2::new(0.5, 0.0, turn)));
        }
        let mut edges = Vec::new();
        let mut drifted = vec![Pose2::IDENTITY];
        for k in 1..truth.len() {
            let z = truth[k - 1].between(&truth[k]);
            // The frontend's measurement is biased: 1 % long, 0.3° left.
            let meas = Pose2::new(z.x_m * 1.01, z.y_m, z.theta_rad + 0.3f64.to_radians());
            drifted.push(drifted[k - 1].compose(&meas));
            edges.push(Edge {
                from: k - 1,
                to: k,
                z: meas,
                information: info(0.02, 0.01),
                kind: EdgeKind::Sequential,
                robust: false,
            });
        }
        let last = truth.len() - 1;
        edges.push(Edge {
            from: 0,
            to: last,
            z: truth[0].between(&truth[last]),
            information: info(0.01, 0.005),
            kind: EdgeKind::Loop,
            robust: true,
        });
        (truth, drifted, edges)
    }

    #[test]
    fn a_loop_edge_pulls_a_drifted_square_back_onto_itself() {
        let (truth, mut poses, edges) = square(20);
        let last = poses.len() - 1;
        let before = (poses[last].x_m - truth[last].x_m).hypot(poses[last].y_m - truth[last].y_m);
        assert!(before > 0.5, "the chain must drift: {before}");
        let r = optimise(&mut poses, &edges, &SolveOptions::default());
        assert!(!r.failed && r.final_cost < r.initial_cost / 10.0, "{r:?}");
        let after = (poses[last].x_m - truth[last].x_m).hypot(poses[last].y_m - truth[last].y_m);
        assert!(after < 0.03, "end error {after} m after closing ({r:?})");
        // Every pose, not just the end: the error is spread along the loop.
        let worst = truth
            .iter()
            .zip(&poses)
            .map(|(t, p)| (t.x_m - p.x_m).hypot(t.y_m - p.y_m))
            .fold(0.0, f64::max);
        assert!(worst < 0.25, "worst {worst} m");
    }

    #[test]
    fn one_wrong_loop_among_right_ones_does_not_fold_the_map() {
        let (truth, mut poses, mut edges) = square(20);
        let last = poses.len() - 1;
        // Two more right loops (node 10 seen from node 70 area) ...
        for &(a, b) in &[(1usize, last - 1), (2, last - 2)] {
            edges.push(Edge {
                from: a,
                to: b,
                z: truth[a].between(&truth[b]),
                information: info(0.01, 0.005),
                kind: EdgeKind::Loop,
                robust: true,
            });
        }
        // ... and one 3 m off, as a look-alike corridor would give.
        edges.push(Edge {
            from: 20,
            to: 60,
            z: truth[20]
                .between(&truth[60])
                .compose(&Pose2::new(3.0, 0.0, 0.0)),
            information: info(0.01, 0.005),
            kind: EdgeKind::Loop,
            robust: true,
        });
        let mut without = poses.clone();
        optimise(
            &mut without,
            &edges[..edges.len() - 1],
            &SolveOptions::default(),
        );
        let mut plain = poses.clone();
        let mut plain_edges = edges.clone();
        plain_edges.iter_mut().for_each(|e| e.robust = false);
        let (_, dropped) = optimise_rejecting(&mut poses, &edges, &SolveOptions::default(), 4.0, 3);
        assert_eq!(
            dropped,
            vec![edges.len() - 1],
            "only the wrong loop is dropped"
        );
        optimise(&mut plain, &plain_edges, &SolveOptions::default());
        let err = |ps: &[Pose2]| {
            truth
                .iter()
                .zip(ps)
                .map(|(t, p)| (t.x_m - p.x_m).hypot(t.y_m - p.y_m))
                .fold(0.0, f64::max)
        };
        let (robust, squared) = (err(&poses), err(&plain));
        assert!(
            robust < squared / 4.0,
            "robust {robust} m, squared {squared} m"
        );
        // Exactly the map without the wrong loop.
        let same = poses
            .iter()
            .zip(&without)
            .map(|(a, b)| (a.x_m - b.x_m).hypot(a.y_m - b.y_m))
            .fold(0.0, f64::max);
        assert!(
            same < 1e-6,
            "{same} m from the graph without the wrong loop"
        );
    }

    #[test]
    fn a_node_without_constraints_fails_cleanly() {
        let mut poses = vec![Pose2::IDENTITY, Pose2::new(1.0, 0.0, 0.0), Pose2::IDENTITY];
        let edges = [Edge {
            from: 0,
            to: 1,
            z: Pose2::new(1.0, 0.0, 0.0),
            information: info(0.1, 0.1),
            kind: EdgeKind::Sequential,
            robust: false,
        }];
        let before = poses.clone();
        let r = optimise(&mut poses, &edges, &SolveOptions::default());
        assert!(r.failed);
        assert_eq!(poses, before);
    }
}
