//! Incremental maximum-likelihood scan matching: `docs/model.md` Eq. 7, the paper's
//! section II.C.
//!
//! Owns the pose estimate between scans: the motion prediction (odometry
//! increment, or constant velocity when there is no odometry), the motion
//! model's Gaussian around it, the local map of the N most recent scans at
//! their estimated poses ([`local_map`]), the search for the pose that
//! maximises scan likelihood × motion model ([`search`]), the match quality,
//! and the fallback to the prediction on a poor match (flagged, never
//! silent). It never touches the global maps m_l and m_f (the pipeline feeds
//! them with the pose chosen here), never revises a past pose (the paper's
//! stated weakness, kept), never reads a clock and never does I/O.
//!
//! One step, as `docs/model.md` lists it: (i) the last pose and local map;
//! (ii) the new odometry and scan, giving the prediction; (iii) the search
//! inside a window sized by the motion model (widened once on a poor match);
//! (iv) the scan joins the local map at the chosen pose (when the robot has
//! moved enough since the last one joined, so a robot standing still does
//! not fill the ring with copies of one view).
//!
//! Only the scan's points that some scan in the local map could have seen
//! (at the prediction, [`coverage`]) are matched: a point beyond everything
//! the local map observed would score as a contradiction at every pose,
//! and fewer of them at poses that move less, which in a corridor longer
//! than the laser's range biased every step towards standing still.

pub mod coverage;
pub mod local_map;
pub mod relocalise;
pub mod search;

use serde::Deserialize;

use crate::hal::sample::{wrap_angle, BeamStatus, LaserScan, Pose2, Stamp};
use coverage::Coverage;
use local_map::LocalMap;
use search::{Prior, SearchParams, Window};

/// Scan matcher settings. Keys carry units.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MatcherConfig {
    /// Side of a local-map cell, metres.
    pub cell_size_m: f64,
    /// N: scans in the local map. Scans join only after the robot moved
    /// (`insert_min_*`), so N is at least N × 0.1 m of travel; the default
    /// keeps the last ~100 m or more, which on the Intel benchmark is what
    /// brings the error under GMapping's (30 scans: 0.28 m; see
    /// BENCHMARKS.md), while the field's cost does not grow with N (only
    /// the window's cells are stored).
    pub local_map_scans: usize,
    /// Side of the square local map around the robot, metres.
    pub local_map_extent_m: f64,
    /// σ of the likelihood field (distance to the nearest hit), metres.
    pub field_sigma_m: f64,
    /// Beams shorter than this are not matched (the robot's own body),
    /// metres.
    pub min_range_m: f64,
    /// Beams longer than this are not matched, metres.
    pub max_range_m: f64,
    /// Matched points are thinned to at least this spacing along the scan,
    /// metres (near walls give many more returns per metre than far ones).
    pub point_spacing_m: f64,
    /// Neighbouring end points closer than this are one surface: the local
    /// map gets points along the chord between them, metres.
    pub surface_max_gap_m: f64,
    /// ...or closer than this many metres per metre of range.
    pub surface_gap_per_m: f64,
    /// ε of ln(ε + f): the floor of one point's likelihood, so a point far
    /// from anything in the local map costs at most ln(1/ε) and stops pulling.
    pub likelihood_floor: f64,
    /// Weight of the scan log-likelihood against the motion model's.
    pub likelihood_weight: f64,
    /// A scan joins the local map once the robot has moved this far since
    /// the last one that joined, metres...
    pub insert_min_travel_m: f64,
    /// ...or turned this much, degrees.
    pub insert_min_turn_deg: f64,
    /// Odometry motion model: σ of position, metres, plus...
    pub odom_sigma_xy_m: f64,
    /// ...this many metres per metre travelled.
    pub odom_sigma_xy_per_m: f64,
    /// σ of heading, degrees, plus...
    pub odom_sigma_theta_deg: f64,
    /// ...this fraction of the turn...
    pub odom_sigma_theta_per_turn: f64,
    /// ...and this many degrees per metre travelled.
    pub odom_sigma_theta_deg_per_m: f64,
    /// Constant-velocity motion model (no odometry): σ of position, metres.
    pub cv_sigma_xy_m: f64,
    /// Constant-velocity motion model: σ of heading, degrees.
    pub cv_sigma_theta_deg: f64,
    /// Search half-width in σ of the motion model.
    pub window_sigmas: f64,
    /// Bounds of the position half-width, metres.
    pub window_min_xy_m: f64,
    pub window_max_xy_m: f64,
    /// Bounds of the heading half-width, degrees.
    pub window_min_theta_deg: f64,
    pub window_max_theta_deg: f64,
    /// On a poor match, search once more with the window scaled by this
    /// (1 disables the retry).
    pub retry_window_scale: f64,
    /// Bounds of the search's angle step, degrees (chosen so the far points
    /// move about a cell per step).
    pub angle_step_min_deg: f64,
    pub angle_step_max_deg: f64,
    /// Levenberg-Marquardt iterations of the refinement.
    pub refine_iterations: usize,
    /// Below this quality (mean field value of the matched points, 0..1) a
    /// match is poor: the pose falls back to the prediction and is flagged.
    pub min_quality: f64,
    /// Fewer matchable points than this: poor.
    pub min_points: usize,
}

impl Default for MatcherConfig {
    fn default() -> Self {
        MatcherConfig {
            cell_size_m: 0.05,
            local_map_scans: 1000,
            local_map_extent_m: 64.0,
            field_sigma_m: 0.1,
            min_range_m: 0.1,
            max_range_m: 30.0,
            point_spacing_m: 0.1,
            surface_max_gap_m: 0.3,
            surface_gap_per_m: 0.1,
            likelihood_floor: 0.05,
            likelihood_weight: 1.0,
            insert_min_travel_m: 0.1,
            insert_min_turn_deg: 5.0,
            odom_sigma_xy_m: 0.05,
            odom_sigma_xy_per_m: 0.2,
            odom_sigma_theta_deg: 2.0,
            odom_sigma_theta_per_turn: 0.2,
            odom_sigma_theta_deg_per_m: 5.0,
            cv_sigma_xy_m: 0.3,
            cv_sigma_theta_deg: 10.0,
            window_sigmas: 3.0,
            window_min_xy_m: 0.3,
            window_max_xy_m: 2.0,
            window_min_theta_deg: 10.0,
            window_max_theta_deg: 45.0,
            retry_window_scale: 2.0,
            angle_step_min_deg: 0.1,
            angle_step_max_deg: 1.0,
            refine_iterations: 10,
            min_quality: 0.25,
            min_points: 20,
        }
    }
}

impl MatcherConfig {
    /// What the search takes from these settings.
    pub fn search_params(&self) -> SearchParams {
        SearchParams {
            floor: self.likelihood_floor,
            likelihood_weight: self.likelihood_weight,
            angle_step_min_rad: self.angle_step_min_deg.to_radians(),
            angle_step_max_rad: self.angle_step_max_deg.to_radians(),
            refine_iterations: self.refine_iterations,
        }
    }
}

/// How a scan's pose was chosen.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MatchStatus {
    /// The search's optimum.
    Matched,
    /// The local map was empty (the first scan): the prediction.
    NoMap,
    /// Poor match (quality or points too low, also after the wider retry):
    /// the prediction, flagged.
    Poor,
}

/// Where the prediction came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PredictionSource {
    Odometry,
    ConstantVelocity,
}

/// The result of one step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MatchOutcome {
    /// The robot's estimated pose, map frame.
    pub pose: Pose2,
    /// The motion prediction the search started from.
    pub predicted: Pose2,
    pub source: PredictionSource,
    pub status: MatchStatus,
    /// Mean field value of the matched points at the search's optimum, 0..1
    /// (also reported for a poor match: it says how poor).
    pub quality: f64,
    /// Points matched, after thinning: those the local map covers.
    pub points: usize,
    /// The search's half-widths, metres and radians.
    pub window_xy_m: f64,
    pub window_theta_rad: f64,
    /// Whether the scan joined the local map.
    pub inserted: bool,
}

/// The incremental matcher: state carried from scan to scan.
#[derive(Clone, Debug)]
pub struct ScanMatcher {
    config: MatcherConfig,
    map: LocalMap,
    /// What the local map's scans observed (same ring as `map`'s).
    coverage: Coverage,
    /// Last estimate and its stamp.
    last: Option<(Stamp, Pose2)>,
    /// The estimate before that (constant velocity).
    before: Option<(Stamp, Pose2)>,
    /// Odometry at the last scan.
    last_odom: Option<Pose2>,
    /// Pose at which the last scan joined the local map.
    last_inserted: Option<Pose2>,
    points: Vec<(f64, f64)>,
    /// The points matched: those the local map covers.
    covered: Vec<(f64, f64)>,
}

impl ScanMatcher {
    pub fn new(config: MatcherConfig) -> ScanMatcher {
        let map = LocalMap::new(
            config.cell_size_m,
            config.local_map_extent_m,
            config.field_sigma_m,
            config.local_map_scans,
        );
        ScanMatcher {
            coverage: Coverage::new(config.local_map_scans),
            config,
            map,
            last: None,
            before: None,
            last_odom: None,
            last_inserted: None,
            points: Vec::new(),
            covered: Vec::new(),
        }
    }

    pub fn config(&self) -> &MatcherConfig {
        &self.config
    }

    /// The local map (for tests and displays).
    pub fn local_map(&self) -> &LocalMap {
        &self.map
    }

    /// Sets the pose the next prediction starts from (the map frame's
    /// origin when called before the first scan).
    pub fn set_initial_pose(&mut self, stamp: Stamp, pose: Pose2) {
        self.last = Some((stamp, pose));
        self.before = None;
    }

    /// Puts a map made before (the occupied cells of a checkpoint's m_l,
    /// world frame) into the local map as its oldest scan, seen from
    /// everywhere within `radius_m` of `centre`: after a resume the next
    /// scans match against the old walls as well as against the new scans,
    /// so the new map stays on the old one. It leaves the ring like any
    /// scan once N newer ones have joined.
    pub fn seed(&mut self, points_m: Vec<(f64, f64)>, centre: &Pose2, radius_m: f64) {
        if points_m.is_empty() {
            return;
        }
        self.map.recentre(centre.x_m, centre.y_m);
        self.map.push_scan(points_m);
        self.coverage.push_disc(centre.x_m, centre.y_m, radius_m);
        self.last_inserted = None;
    }

    /// One step of Eq. 7 for `scan`; `odom` is the odometry pose at the
    /// scan's stamp, if there is one.
    pub fn step(&mut self, scan: &LaserScan, odom: Option<Pose2>) -> MatchOutcome {
        let cfg = &self.config;
        let (predicted, source, sigma_xy, sigma_theta) = self.predict(scan.stamp, odom);
        self.last_odom = odom;
        let mut points = std::mem::take(&mut self.points);
        scan_points(scan, cfg, &mut points);
        let window = Window {
            xy_m: (cfg.window_sigmas * sigma_xy).clamp(cfg.window_min_xy_m, cfg.window_max_xy_m),
            theta_rad: (cfg.window_sigmas * sigma_theta).clamp(
                cfg.window_min_theta_deg.to_radians(),
                cfg.window_max_theta_deg.to_radians(),
            ),
        };
        let mut covered = std::mem::take(&mut self.covered);
        covered.clear();
        covered.extend(points.iter().copied().filter(|&(x, y)| {
            let (wx, wy) = predicted.transform_point(x, y);
            self.coverage.covers(wx, wy, window.xy_m)
        }));
        let prior = Prior {
            mean: predicted,
            sigma_xy_m: sigma_xy,
            sigma_theta_rad: sigma_theta,
        };
        let params = cfg.search_params();
        let mut outcome = MatchOutcome {
            pose: predicted,
            predicted,
            source,
            status: MatchStatus::NoMap,
            quality: 0.0,
            points: covered.len(),
            window_xy_m: window.xy_m,
            window_theta_rad: window.theta_rad,
            inserted: false,
        };
        if !self.map.is_empty() {
            self.map.recentre(predicted.x_m, predicted.y_m);
            let enough = covered.len() >= cfg.min_points;
            let mut found =
                enough.then(|| search::search(&self.map, &covered, &prior, &window, &params));
            let poor = |q: f64| !enough || q < cfg.min_quality;
            if found.is_some_and(|f| poor(f.quality)) && cfg.retry_window_scale > 1.0 {
                let wide = Window {
                    xy_m: (window.xy_m * cfg.retry_window_scale).min(cfg.window_max_xy_m),
                    theta_rad: (window.theta_rad * cfg.retry_window_scale)
                        .min(cfg.window_max_theta_deg.to_radians()),
                };
                if wide != window {
                    let retry = search::search(&self.map, &covered, &prior, &wide, &params);
                    outcome.window_xy_m = wide.xy_m;
                    outcome.window_theta_rad = wide.theta_rad;
                    if found.is_none_or(|f| retry.quality > f.quality) {
                        found = Some(retry);
                    }
                }
            }
            match found {
                Some(f) if !poor(f.quality) => {
                    outcome.pose = f.pose;
                    outcome.quality = f.quality;
                    outcome.status = MatchStatus::Matched;
                }
                Some(f) => {
                    outcome.quality = f.quality;
                    outcome.status = MatchStatus::Poor;
                }
                None => outcome.status = MatchStatus::Poor,
            }
        }
        let pose = outcome.pose;
        let moved = self.last_inserted.is_none_or(|p| {
            let d = p.between(&pose);
            d.x_m.hypot(d.y_m) >= cfg.insert_min_travel_m
                || d.theta_rad.abs() >= cfg.insert_min_turn_deg.to_radians()
        });
        if moved && !points.is_empty() {
            let world = surface_points(scan, cfg, &pose);
            self.map.recentre(pose.x_m, pose.y_m);
            self.map.push_scan(world);
            self.coverage.push(scan, &pose, cfg);
            self.last_inserted = Some(pose);
            outcome.inserted = true;
        }
        self.before = self.last;
        self.last = Some((scan.stamp, pose));
        self.points = points;
        self.covered = covered;
        outcome
    }

    /// The prediction and the motion model's σ (position, heading).
    fn predict(&self, stamp: Stamp, odom: Option<Pose2>) -> (Pose2, PredictionSource, f64, f64) {
        let cfg = &self.config;
        let Some((t1, p1)) = self.last else {
            return (
                odom.unwrap_or(Pose2::IDENTITY),
                PredictionSource::Odometry,
                cfg.cv_sigma_xy_m,
                cfg.cv_sigma_theta_deg.to_radians(),
            );
        };
        if let (Some(o0), Some(o1)) = (self.last_odom, odom) {
            let inc = o0.between(&o1);
            let d = inc.x_m.hypot(inc.y_m);
            let sxy = cfg.odom_sigma_xy_m + cfg.odom_sigma_xy_per_m * d;
            let sth = cfg.odom_sigma_theta_deg.to_radians()
                + cfg.odom_sigma_theta_per_turn * inc.theta_rad.abs()
                + cfg.odom_sigma_theta_deg_per_m.to_radians() * d;
            return (p1.compose(&inc), PredictionSource::Odometry, sxy, sth);
        }
        // Constant velocity: the last increment, scaled to this interval.
        let inc = match self.before {
            Some((t0, p0)) if t1 > t0 => {
                let r = (stamp.secs_since(t1) / t1.secs_since(t0)).clamp(0.0, 3.0);
                let d = p0.between(&p1);
                Pose2::new(d.x_m * r, d.y_m * r, wrap_angle(d.theta_rad * r))
            }
            _ => Pose2::IDENTITY,
        };
        (
            p1.compose(&inc),
            PredictionSource::ConstantVelocity,
            cfg.cv_sigma_xy_m,
            cfg.cv_sigma_theta_deg.to_radians(),
        )
    }
}

/// What the scan adds to the local map, world frame: its end points and,
/// between neighbouring beams whose end points are close (the same
/// surface), points every cell along the chord. The field is then the
/// distance to the surface rather than to the beams' end points: with
/// points alone it dips between them, and a new scan's points, which fall
/// elsewhere along the wall, pull the pose along it.
fn surface_points(scan: &LaserScan, cfg: &MatcherConfig, pose: &Pose2) -> Vec<(f64, f64)> {
    let robot = pose;
    let mut out = Vec::new();
    let mut last: Option<(f64, f64)> = None;
    let step = cfg.cell_size_m;
    for (i, (&r, &st)) in scan.ranges_m.iter().zip(&scan.status).enumerate() {
        let r = f64::from(r);
        if st != BeamStatus::Valid
            || !(r.is_finite() && r >= cfg.min_range_m && r <= cfg.max_range_m)
        {
            last = None;
            continue;
        }
        let (s, c) = scan.beam_angle_rad(i).sin_cos();
        let (lx, ly) = scan.mount.transform_point(r * c, r * s);
        let p = robot.transform_point(lx, ly);
        if let Some(q) = last {
            let gap = (p.0 - q.0).hypot(p.1 - q.1);
            // A wall seen at a slant has its end points r·δ/sin(incidence)
            // apart; up to `surface_gap_per_m` of the range they still count
            // as one surface (about 10° incidence at 1° beams).
            if gap <= cfg.surface_max_gap_m.max(cfg.surface_gap_per_m * r) {
                let n = (gap / step).floor() as usize;
                for k in 1..=n {
                    let f = k as f64 / (n + 1) as f64;
                    out.push((q.0 + f * (p.0 - q.0), q.1 + f * (p.1 - q.1)));
                }
            }
        }
        out.push(p);
        last = Some(p);
    }
    out
}

/// The scan's matchable end points in the robot frame, thinned along the
/// scan.
pub(crate) fn scan_points(scan: &LaserScan, cfg: &MatcherConfig, out: &mut Vec<(f64, f64)>) {
    out.clear();
    let min_gap2 = cfg.point_spacing_m * cfg.point_spacing_m;
    let mut last: Option<(f64, f64)> = None;
    for (i, (&r, &st)) in scan.ranges_m.iter().zip(&scan.status).enumerate() {
        if st != BeamStatus::Valid {
            continue;
        }
        let r = f64::from(r);
        if !(r.is_finite() && r >= cfg.min_range_m && r <= cfg.max_range_m) {
            continue;
        }
        let (s, c) = scan.beam_angle_rad(i).sin_cos();
        let p = scan.mount.transform_point(r * c, r * s);
        if let Some(q) = last {
            if (p.0 - q.0).powi(2) + (p.1 - q.1).powi(2) < min_gap2 {
                continue;
            }
        }
        last = Some(p);
        out.push(p);
    }
}
