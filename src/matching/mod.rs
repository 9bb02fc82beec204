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

use std::collections::VecDeque;

use serde::Deserialize;

use crate::hal::sample::{wrap_angle, BeamStatus, LaserScan, Pose2, Stamp};
use coverage::Coverage;
use local_map::LocalMap;
use nalgebra::Matrix3;
use search::{Distinct, Found, Mode, Prior, SearchParams, Window};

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
    /// Side of the square local map around the robot, metres: the largest
    /// it may be. Where the laser's own range is known
    /// ([`MatcherConfig::laser_range_m`]) the window is no larger than it
    /// takes to hold every point the matcher may use
    /// ([`MatcherConfig::local_map_side_m`]).
    pub local_map_extent_m: f64,
    /// The laser's largest valid range, metres, when the runtime knows it
    /// (the daemon from `laser.units`, a replay from the log's no-return
    /// value); not a key of the file.
    #[serde(skip)]
    pub laser_range_m: Option<f64>,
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
    /// A scan point stays out of the local map when the laser map holds
    /// its cell and the eight round it free below −this (nats): something
    /// new standing where the laser has seen through again and again, most
    /// likely a person walking, whose trail would otherwise stay in the
    /// local map for its N scans and pull later matches towards it. What
    /// stays put is taken once the laser map holds it (two or three hits).
    /// 0 keeps every point.
    pub insert_skip_free_nats: f64,
    /// Likewise, a scan point is not matched when, at the predicted pose,
    /// the laser map holds it and everything within `match_skip_free_m`
    /// free below −this (nats): the person walking next to the robot in a
    /// corridor that constrains nothing along it would otherwise set the
    /// pose along it. 0 (the default) matches every point.
    pub match_skip_free_nats: f64,
    /// The radius of that test, metres.
    pub match_skip_free_m: f64,
    /// ...and only while it leaves out at most this share of the scan's
    /// points (people are a few of them; more means the prediction is off).
    pub match_skip_free_max_share: f64,
    /// A scan point that a recent scan's beams passed by more than this
    /// (metres) was not there a moment ago: someone walking. It is neither
    /// matched nor remembered, while the last scan is at most
    /// `dynamic_max_gap_s` old and the prediction's window narrow. 0 off.
    pub dynamic_margin_m: f64,
    pub dynamic_max_gap_s: f64,
    /// The scans of this many seconds before the current one judge it, not
    /// the last alone (each at most `dynamic_max_gap_s` after the one
    /// before): someone crossing a corridor at walking pace is a tenth of a
    /// metre on from where the last scan saw them, mostly still inside
    /// their own outline, but a second before they stood clear of where
    /// they are now, and those beams went on past. 0: the last scan only.
    pub dynamic_history_s: f64,
    /// A point is news only if every beam of that scan that passed within
    /// this many metres of it went on past it (see `dynamic_margin_m`):
    /// the end of a door jamb seen edge-on a second before lies a few
    /// millimetres beside beams that went on into the room.
    pub dynamic_beside_m: f64,
    /// The beams of a matched scan that end on news (the test above) add
    /// only their free part to the maps m_l and m_f, not the obstacle at
    /// their end: someone walking leaves no trail in the maps. Something
    /// that stays (a door shut, a box put down) stops being news once the
    /// recent scans all see it (`dynamic_history_s`), and enters the maps
    /// then. False: every hit enters the maps, as the paper's Eq. 6.
    pub dynamic_maps_free_only: bool,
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

    /// Constant-velocity motion model (no odometry): σ of position, metres,
    /// plus...
    pub cv_sigma_xy_m: f64,
    /// ...this many metres per second since the last scan (the longer the
    /// gap, the less the last motion says about this one).
    pub cv_sigma_xy_m_per_s: f64,
    /// Constant-velocity motion model: σ of heading, degrees, plus...
    pub cv_sigma_theta_deg: f64,
    /// ...this many degrees per second since the last scan.
    pub cv_sigma_theta_deg_per_s: f64,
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
    /// A wide search (a weak prediction: scans seconds apart without
    /// odometry, a jumping encoder) keeps this many distinct optima of its
    /// grid (at least `window_min_xy_m` or `window_min_theta_deg` apart)
    /// and takes the one whose score, less `wide_free_penalty_nats` for
    /// each scan point it puts where the laser map has seen through again
    /// and again, is best. 1: the grid's best alone.
    pub wide_modes: usize,
    /// The price of a scan point in seen-through space, nats (0: none),
    /// weighed by `likelihood_weight` like the point's own term.
    /// In new territory the true pose puts the scan's new part where the
    /// maps know nothing, and a look-alike pose puts it over the familiar
    /// corridor behind the robot: both leave those points unexplained, and
    /// only free space tells them apart.
    pub wide_free_penalty_nats: f64,
    /// Seen through: every laser-map cell within `wide_free_radius_m` of
    /// the point below −this, nats. The radius keeps a point that lands a
    /// cell or two in front of its wall (noise, the grid's quantisation)
    /// from counting: only points out in open space do.
    pub wide_free_below_nats: f64,
    pub wide_free_radius_m: f64,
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
    /// A match whose quality is below this fraction of the running mean
    /// quality of the recent matches is poor too (0 disables): a scan that
    /// suddenly fits much worse than its predecessors was most likely put
    /// in a look-alike place, and the prediction is the better guess. (It
    /// only judges the match; it never widens the search.)
    pub min_quality_of_recent: f64,
    /// A scan point's surface normal is fitted to the scan's end points
    /// within this distance of it, metres (at least three, nearly on a
    /// line; else the point has none and is matched point to point).
    pub normal_radius_m: f64,
    /// When the odometry's prediction and the constant-velocity one (from
    /// the last estimates) are both searched, the constant-velocity pose is
    /// taken only if its match quality beats the odometry's by this much
    /// (0..1): the odometry is outvoted by a scan that clearly disagrees
    /// with it, never by noise.
    pub disagreement_margin: f64,
    /// An odometry increment faster than this (metres per second, degrees
    /// per second) is implausible for an indoor robot: a jumping encoder.
    /// Only then is the constant-velocity prediction searched as well.
    pub odom_max_speed_mps: f64,
    pub odom_max_turn_deg_per_s: f64,
}

impl Default for MatcherConfig {
    fn default() -> Self {
        MatcherConfig {
            cell_size_m: 0.05,
            local_map_scans: 1000,
            local_map_extent_m: 64.0,
            laser_range_m: None,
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
            insert_skip_free_nats: 2.0,
            // Off: measured, it helps only with a loose motion model and
            // costs the Intel log more than it gives (docs/mapping.md).
            match_skip_free_nats: 0.0,
            match_skip_free_m: 0.15,
            match_skip_free_max_share: 0.2,
            dynamic_margin_m: 0.3,
            dynamic_max_gap_s: 0.5,
            dynamic_history_s: 1.5,
            dynamic_beside_m: 0.05,
            dynamic_maps_free_only: true,
            odom_sigma_xy_m: 0.05,
            odom_sigma_xy_per_m: 0.2,
            odom_sigma_theta_deg: 2.0,
            odom_sigma_theta_per_turn: 0.2,
            odom_sigma_theta_deg_per_m: 5.0,

            cv_sigma_xy_m: 0.3,
            cv_sigma_xy_m_per_s: 0.15,
            cv_sigma_theta_deg: 10.0,
            cv_sigma_theta_deg_per_s: 8.0,
            window_sigmas: 3.0,
            window_min_xy_m: 0.3,
            window_max_xy_m: 2.0,
            window_min_theta_deg: 10.0,
            window_max_theta_deg: 180.0,
            retry_window_scale: 2.0,
            wide_modes: 4,
            wide_free_penalty_nats: 3.0,
            wide_free_below_nats: 2.0,
            wide_free_radius_m: 0.2,
            angle_step_min_deg: 0.1,
            angle_step_max_deg: 1.0,
            refine_iterations: 10,
            min_quality: 0.25,
            min_points: 20,
            min_quality_of_recent: 0.7,
            normal_radius_m: 0.2,
            disagreement_margin: 0.05,
            odom_max_speed_mps: 2.0,
            odom_max_turn_deg_per_s: 180.0,
        }
    }
}

/// Room the local map keeps beyond the matched range on each side: the
/// field's 3σ and the search's reach round a point (metres).
const LOCAL_MAP_MARGIN_M: f64 = 1.0;

impl MatcherConfig {
    /// The local map's side, metres. The window re-centres once the robot
    /// is a quarter of the side from its centre, so a side of four times
    /// the longest matched beam (plus a margin) holds every point any scan
    /// in it can bring: no larger window changes what is matched, and at
    /// the Magellan's 8.18 m (mm mode) it is about 37 m where 64 m would
    /// take three times the memory. `local_map_extent_m` when the laser's
    /// range is not known or is longer.
    pub fn local_map_side_m(&self) -> f64 {
        match self.laser_range_m {
            Some(r) if r.is_finite() && r > 0.0 => {
                let matched = r.min(self.max_range_m);
                self.local_map_extent_m
                    .min(4.0 * (matched + LOCAL_MAP_MARGIN_M))
            }
            _ => self.local_map_extent_m,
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

/// How well the scan pinned the pose: the weakest direction of its
/// information matrix (θ counted as metres at a 1 m lever arm).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Constraint {
    /// σ of the scan alone along its weakest direction, metres: 1/√λ_min of
    /// the information matrix. Millimetres in a room; metres or more along
    /// a corridor whose walls are all the scan sees.
    pub weakest_sigma_m: f64,
    /// That direction (x, y, θ·1 m), unit length, map frame.
    pub weakest_axis: [f64; 3],
    /// How much of the pose along that direction came from the scan rather
    /// than the motion model, 0..1: λ / (λ + the motion model's information
    /// along it). Below one half the motion model carried the estimate.
    pub scan_share: f64,
}

impl Constraint {
    /// No information at all (no match): the motion model carries it all.
    pub const NONE: Constraint = Constraint {
        weakest_sigma_m: f64::INFINITY,
        weakest_axis: [0.0; 3],
        scan_share: 0.0,
    };

    /// From the scan's information matrix and the motion model's σ.
    pub fn of(information: &Matrix3<f64>, sigma_xy_m: f64, sigma_theta_rad: f64) -> Constraint {
        let eig = information.symmetric_eigen();
        let (k, &lambda) = eig
            .eigenvalues
            .iter()
            .enumerate()
            .min_by(|a, b| a.1.total_cmp(b.1))
            .unwrap_or((0, &0.0));
        let v = eig.eigenvectors.column(k);
        let lambda = lambda.max(0.0);
        let prior = (v[0] * v[0] + v[1] * v[1]) / (sigma_xy_m * sigma_xy_m)
            + v[2] * v[2] / (sigma_theta_rad * sigma_theta_rad);
        let share = if lambda + prior > 0.0 {
            lambda / (lambda + prior)
        } else {
            0.0
        };
        Constraint {
            weakest_sigma_m: if lambda > 0.0 {
                1.0 / lambda.sqrt()
            } else {
                f64::INFINITY
            },
            weakest_axis: [v[0], v[1], v[2]],
            scan_share: share,
        }
    }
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
    /// The search's half-widths, metres and radians (the last one searched).
    pub window_xy_m: f64,
    pub window_theta_rad: f64,
    /// The scan's information about the pose (x, y, θ), without the motion
    /// model; zero when there was no match.
    pub information: Matrix3<f64>,
    /// How well the scan pinned the pose.
    pub constraint: Constraint,
    /// The scan disagreed with the odometry: its pose lies outside the
    /// window the odometry's motion model allowed (found by a wider search,
    /// or around the constant-velocity prediction when that explained the
    /// scan clearly better). The scan was trusted.
    pub disagreement: bool,
    /// The prediction the chosen pose was searched around (differs from
    /// `source` when the constant-velocity one outvoted the odometry).
    pub chosen: PredictionSource,
    /// Whether the scan joined the local map.
    pub inserted: bool,
    /// A wide search set its grid's best pose aside for another optimum:
    /// the best put scan points where the laser map has seen through
    /// (`wide_free_*`), a look-alike place.
    pub lookalike_set_aside: bool,
}

/// The points a search matched and their normals (reused buffers).
type CoveredBuf = (Vec<(f64, f64)>, Vec<Option<(f64, f64)>>);

/// `seen_free(x, y, radius_m, below_nats)`: whether the laser map holds
/// every cell within `radius_m` of (x, y) below `below_nats`.
type SeenFree<'a> = &'a dyn Fn(f64, f64, f64, f64) -> bool;

/// A prediction and its motion model.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Prediction {
    pose: Pose2,
    source: PredictionSource,
    sigma_xy_m: f64,
    sigma_theta_rad: f64,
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
    /// Pose at which the last scan joined the local map, and the odometry
    /// then.
    last_inserted: Option<Pose2>,
    last_inserted_odom: Option<Pose2>,
    points: Vec<(f64, f64)>,
    normals: Vec<Option<(f64, f64)>>,
    /// The points matched: those the local map covers, and their normals.
    covered: Vec<(f64, f64)>,
    covered_normals: Vec<Option<(f64, f64)>>,
    /// Running mean quality of the accepted matches.
    recent_quality: Option<f64>,
    /// The recent scans as their laser saw them, oldest first, for
    /// [`LastView::saw_through`] (`dynamic_history_s`).
    views: VecDeque<LastView>,
    /// Per beam of the last scan: whether it ended on news (see
    /// [`ScanMatcher::news_beams`]).
    news_beams: Vec<bool>,
}

/// Weight of one match in [`ScanMatcher`]'s running mean quality.
const RECENT_QUALITY_WEIGHT: f64 = 0.1;

impl ScanMatcher {
    pub fn new(config: MatcherConfig) -> ScanMatcher {
        let map = LocalMap::new(
            config.cell_size_m,
            config.local_map_side_m(),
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
            last_inserted_odom: None,
            points: Vec::new(),
            normals: Vec::new(),
            covered: Vec::new(),
            covered_normals: Vec::new(),
            recent_quality: None,
            views: VecDeque::new(),
            news_beams: Vec::new(),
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
        self.last_inserted_odom = None;
    }

    /// The search window a motion model allows (its σ times
    /// `window_sigmas`, within the configured bounds).
    fn window_of(&self, pred: &Prediction) -> Window {
        let cfg = &self.config;
        Window {
            xy_m: (cfg.window_sigmas * pred.sigma_xy_m)
                .clamp(cfg.window_min_xy_m, cfg.window_max_xy_m),
            theta_rad: (cfg.window_sigmas * pred.sigma_theta_rad).clamp(
                cfg.window_min_theta_deg.to_radians(),
                cfg.window_max_theta_deg.to_radians(),
            ),
            centre: None,
        }
    }

    /// The points of `points` (and their normals) that some view of the
    /// local map covers when the scan is placed at `at`, `margin_m` inside
    /// the edges of what the views saw.
    fn cover(
        &self,
        at: &Pose2,
        margin_m: f64,
        points: &[(f64, f64)],
        normals: &[Option<(f64, f64)>],
        out: &mut Vec<(f64, f64)>,
        out_normals: &mut Vec<Option<(f64, f64)>>,
    ) {
        out.clear();
        out_normals.clear();
        for (&(x, y), &n) in points.iter().zip(normals) {
            let (wx, wy) = at.transform_point(x, y);
            if self.coverage.covers(wx, wy, margin_m) {
                out.push((x, y));
                out_normals.push(n);
            }
        }
    }

    /// One search around `pred` inside `window`. A narrow window (the
    /// prediction is good) matches the points covered at the prediction,
    /// the window inside the views' edges. A wide one cannot: which points
    /// a view covers depends on where the scan is, and at a prediction a
    /// metre off the test drops points that would fit at the true pose
    /// (and keeps some that would not), which can make a look-alike place
    /// win. There the basin is found with every point, then the pose with
    /// the points covered there, in a small window around it.
    fn search_once(
        &self,
        pred: &Prediction,
        window: &Window,
        points: &[(f64, f64)],
        normals: &[Option<(f64, f64)>],
        buf: &mut CoveredBuf,
        seen_free: SeenFree,
    ) -> Option<Found> {
        let cfg = &self.config;
        let prior = Prior {
            mean: pred.pose,
            sigma_xy_m: pred.sigma_xy_m,
            sigma_theta_rad: pred.sigma_theta_rad,
        };
        let params = cfg.search_params();
        let narrow = Window {
            xy_m: cfg.window_min_xy_m,
            theta_rad: cfg.window_min_theta_deg.to_radians(),
            centre: None,
        };
        let (pts, nrm) = buf;
        if !self.is_wide(window) {
            self.cover(&pred.pose, window.xy_m, points, normals, pts, nrm);
            return (pts.len() >= cfg.min_points)
                .then(|| search::search(&self.map, pts, nrm, &prior, window, &params));
        }
        if points.len() < cfg.min_points {
            return None;
        }
        let basin = self.wide_basin(&prior, window, points, normals, seen_free);
        self.cover(&basin.pose, narrow.xy_m, points, normals, pts, nrm);
        if pts.len() < cfg.min_points {
            return None;
        }
        let around = Window {
            centre: Some(basin.pose),
            ..narrow
        };
        let mut found = search::search(&self.map, pts, nrm, &prior, &around, &params);
        found.at_edge = basin.at_edge;
        found.set_aside = basin.set_aside;
        Some(found)
    }

    /// The match again without the points the recent scans `v` saw through
    /// at the matched pose (`test`), in the narrowest
    /// window round it, the motion model as before; kept unless it is poor.
    /// Nothing changes when no point is news, or more than a third is (then
    /// the pose, not the world, is what is off).
    #[allow(clippy::too_many_arguments)]
    fn without_news(
        &self,
        v: &VecDeque<LastView>,
        test: NewsTest,
        pred: &Prediction,
        points: &[(f64, f64)],
        normals: &[Option<(f64, f64)>],
        buf: &mut CoveredBuf,
        outcome: &mut MatchOutcome,
    ) {
        let cfg = &self.config;
        let at = outcome.pose;
        let keep: Vec<bool> = points
            .iter()
            .map(|&(x, y)| {
                let (wx, wy) = at.transform_point(x, y);
                !saw_through_any(v, wx, wy, test)
            })
            .collect();
        let gone = keep.iter().filter(|k| !**k).count();
        if gone == 0 || (gone as f64) > DYNAMIC_MAX_SHARE * keep.len() as f64 {
            return;
        }
        let (pts, nrm): (Vec<_>, Vec<_>) = points
            .iter()
            .zip(normals)
            .zip(&keep)
            .filter(|(_, k)| **k)
            .map(|((p, n), _)| (*p, *n))
            .unzip();
        let window = Window {
            xy_m: cfg.window_min_xy_m,
            theta_rad: cfg.window_min_theta_deg.to_radians(),
            centre: Some(at),
        };
        self.cover(&at, window.xy_m, &pts, &nrm, &mut buf.0, &mut buf.1);
        if buf.0.len() < cfg.min_points {
            return;
        }
        let prior = Prior {
            mean: pred.pose,
            sigma_xy_m: pred.sigma_xy_m,
            sigma_theta_rad: pred.sigma_theta_rad,
        };
        // Refined from the pose found with them: a few points left out do
        // not move the basin, and a second grid search would double the
        // match's cost wherever someone walks.
        let found = search::polish(
            &self.map,
            &buf.0,
            &buf.1,
            &prior,
            &window,
            &cfg.search_params(),
            at,
        );
        if found.quality < cfg.min_quality {
            return;
        }
        outcome.pose = found.pose;
        outcome.quality = found.quality;
        outcome.points = buf.0.len();
        outcome.information = found.information;
        outcome.constraint =
            Constraint::of(&found.information, pred.sigma_xy_m, pred.sigma_theta_rad);
    }

    /// Whether `window` is wide: more than twice the narrowest on an axis
    /// (the prediction is weak).
    fn is_wide(&self, window: &Window) -> bool {
        let cfg = &self.config;
        window.xy_m > 2.0 * cfg.window_min_xy_m
            || window.theta_rad > 2.0 * cfg.window_min_theta_deg.to_radians()
    }

    /// The basin of a wide search: the grid's distinct optima
    /// (`wide_modes`), each priced for the scan points it puts in space the
    /// laser map has seen through (`wide_free_*`), the best refined. A
    /// scan taken as the robot enters new territory explains only its old
    /// part at the true pose; turned onto the corridor behind, it may
    /// explain as much, but there its new part lies where the laser has
    /// looked through many times, which the local map of hits alone cannot
    /// see.
    fn wide_basin(
        &self,
        prior: &Prior,
        window: &Window,
        points: &[(f64, f64)],
        normals: &[Option<(f64, f64)>],
        seen_free: SeenFree,
    ) -> Found {
        let cfg = &self.config;
        let params = cfg.search_params();
        let best = search::search(&self.map, points, normals, prior, window, &params);
        if cfg.wide_modes <= 1 || cfg.wide_free_penalty_nats <= 0.0 {
            return best;
        }
        let below = -cfg.wide_free_below_nats;
        let seen = |pose: &Pose2| {
            points
                .iter()
                .filter(|&&(x, y)| {
                    let (wx, wy) = pose.transform_point(x, y);
                    seen_free(wx, wy, cfg.wide_free_radius_m, below)
                })
                .count()
        };
        // The other optima are looked for only when the best puts scan
        // points in seen-through space: most wide searches find a pose
        // that contradicts nothing, and pay nothing more.
        if seen(&best.pose) == 0 {
            return best;
        }
        let distinct = Distinct {
            count: cfg.wide_modes,
            xy_m: cfg.window_min_xy_m,
            theta_rad: cfg.window_min_theta_deg.to_radians(),
        };
        let grid = search::grid_search(&self.map, points, prior, window, &params, distinct);
        // A point's price weighs like its own likelihood term in the score.
        let price = cfg.likelihood_weight * cfg.wide_free_penalty_nats;
        let priced = |m: &Mode| m.score - price * seen(&m.pose) as f64;
        let mut ranked: Vec<(f64, usize)> = grid
            .modes
            .iter()
            .enumerate()
            .map(|(i, m)| (priced(m), i))
            .collect();
        ranked.sort_by(|a, b| b.0.total_cmp(&a.0));
        match ranked.first() {
            // The grid's own best wins even priced: keep its refinement.
            Some(&(_, 0)) | None => best,
            Some(&(_, i)) => {
                let mut f = search::refine_from(
                    &self.map,
                    points,
                    normals,
                    prior,
                    window,
                    &params,
                    &grid,
                    grid.modes[i].pose,
                );
                f.set_aside = true;
                f
            }
        }
    }

    /// Searches around `pred` inside `window`, once more with the window
    /// widened (`retry_window_scale`) when the match is poor or its optimum
    /// lies on the window's edge (the true pose may be just outside). The
    /// better of the two by match quality, with the window searched last
    /// and the number of points matched; `None` when too few points could
    /// be matched.
    fn search_around(
        &self,
        pred: &Prediction,
        window: Window,
        points: &[(f64, f64)],
        normals: &[Option<(f64, f64)>],
        buf: &mut CoveredBuf,
        seen_free: SeenFree,
    ) -> Option<(Found, Window, usize)> {
        let cfg = &self.config;
        let found = self.search_once(pred, &window, points, normals, buf, seen_free);
        let first = found.map(|f| (f, window, buf.0.len()));
        let poor = self.config.min_quality;
        let retry = first.is_none_or(|(f, _, _)| f.quality < poor || f.at_edge);
        if !retry || cfg.retry_window_scale <= 1.0 {
            return first;
        }
        let wider = Window {
            xy_m: (window.xy_m * cfg.retry_window_scale).min(cfg.window_max_xy_m),
            theta_rad: (window.theta_rad * cfg.retry_window_scale)
                .min(cfg.window_max_theta_deg.to_radians()),
            centre: None,
        };
        if wider == window {
            return first;
        }
        let Some(second) = self.search_once(pred, &wider, points, normals, buf, seen_free) else {
            return first;
        };
        let second = (second, wider, buf.0.len());
        Some(match first {
            // Widened because the optimum sat on the edge: the wider
            // search's optimum stands unless it explains the scan worse.
            Some(f) if f.0.at_edge && second.0.quality + 1e-9 < f.0.quality => f,
            Some(f) if !f.0.at_edge && second.0.quality <= f.0.quality => f,
            _ => second,
        })
    }

    /// One step of Eq. 7 for `scan`; `odom` is the odometry pose at the
    /// scan's stamp, if there is one.
    pub fn step(&mut self, scan: &LaserScan, odom: Option<Pose2>) -> MatchOutcome {
        self.step_with(scan, odom, |_, _, _, _| false)
    }

    /// [`step`](Self::step), with `seen_free(x, y, radius_m, below_nats)`
    /// telling whether the laser map holds every cell within `radius_m` of
    /// (x, y) below `below_nats`: points of the scan in such places are not
    /// matched (`match_skip_free_*`) or not remembered in the local map
    /// (`insert_skip_free_nats`).
    pub fn step_with<F>(
        &mut self,
        scan: &LaserScan,
        odom: Option<Pose2>,
        seen_free: F,
    ) -> MatchOutcome
    where
        F: Fn(f64, f64, f64, f64) -> bool,
    {
        let pred = self.predict(scan.stamp, odom);
        let cv = (pred.source == PredictionSource::Odometry)
            .then(|| self.predict(scan.stamp, None))
            .filter(|_| self.before.is_some());
        let jumped = self.odometry_jumped(scan.stamp, odom);
        self.last_odom = odom;
        let mut points = std::mem::take(&mut self.points);
        let mut normals = std::mem::take(&mut self.normals);
        scan_points_with_normals(scan, &self.config, &mut points, &mut normals);
        if self.config.match_skip_free_nats > 0.0 && !self.map.is_empty() && !jumped {
            // At the predicted pose, so the place tested is within the
            // prediction's error of the point's: `match_skip_free_m` must
            // exceed it, or a wall point predicted in front of its wall
            // would be taken for something new. Hence never when the
            // odometry jumped, nor when much of the scan would go: then
            // the prediction is what is wrong, not the world.
            let (r, below) = (
                self.config.match_skip_free_m,
                -self.config.match_skip_free_nats,
            );
            let keep: Vec<bool> = points
                .iter()
                .map(|&(x, y)| {
                    let (wx, wy) = pred.pose.transform_point(x, y);
                    !seen_free(wx, wy, r, below)
                })
                .collect();
            let gone = keep.iter().filter(|k| !**k).count();
            if (gone as f64) <= self.config.match_skip_free_max_share * keep.len() as f64 {
                let mut k = keep.iter();
                points.retain(|_| k.next().copied().unwrap_or(true));
                let mut k = keep.iter();
                normals.retain(|_| k.next().copied().unwrap_or(true));
            }
        }
        // Points where the recent scans' beams went on past them: something
        // that was not there a moment ago, a person walking. Judged at the
        // matched pose (at the prediction, a frozen encoder would make the
        // scan's true disagreement look like news and take it away), only
        // while the last scan is that recent and the prediction narrow.
        let mut views = std::mem::take(&mut self.views);
        if views
            .back()
            .is_none_or(|v| scan.stamp.secs_since(v.stamp) > self.config.dynamic_max_gap_s)
        {
            views.clear();
        }
        while views.len() > 1
            && views
                .front()
                .is_some_and(|v| scan.stamp.secs_since(v.stamp) > self.config.dynamic_history_s)
        {
            views.pop_front();
        }
        let news = NewsTest {
            margin_m: self.config.dynamic_margin_m,
            beside_m: self.config.dynamic_beside_m,
        };
        let moving = (news.margin_m > 0.0
            && !jumped
            && !views.is_empty()
            && !self.is_wide(&self.window_of(&pred)))
        .then_some(&views);
        let window = self.window_of(&pred);
        let mut buf = (
            std::mem::take(&mut self.covered),
            std::mem::take(&mut self.covered_normals),
        );
        let mut outcome = MatchOutcome {
            pose: pred.pose,
            predicted: pred.pose,
            source: pred.source,
            status: MatchStatus::NoMap,
            quality: 0.0,
            points: 0,
            window_xy_m: window.xy_m,
            window_theta_rad: window.theta_rad,
            information: Matrix3::zeros(),
            constraint: Constraint::NONE,
            disagreement: false,
            chosen: pred.source,
            inserted: false,
            lookalike_set_aside: false,
        };
        if !self.map.is_empty() {
            self.map.recentre(pred.pose.x_m, pred.pose.y_m);
            let mut best = self
                .search_around(&pred, window, &points, &normals, &mut buf, &seen_free)
                .map(|h| (h, pred));
            // The odometry may be wrong (a wheel slipping, a frozen or
            // jumping encoder): when even the widened search around it
            // found no good match, or found the optimum on the window's
            // edge, and the constant-velocity prediction lies outside the
            // window the odometry allowed (so that search did not already
            // cover it), search around the constant-velocity prediction too
            // and let the scan decide. Where the two predictions agree a
            // poor match is the scan's fault (people, a new room), and a
            // second search would only add a chance of a look-alike place.
            // Poor: below the floor, or well below the recent matches.
            let poor = self.config.min_quality.max(
                self.recent_quality
                    .map_or(0.0, |q| q * self.config.min_quality_of_recent),
            );
            let doubtful = best
                .as_ref()
                .is_none_or(|(h, _)| h.0.quality < poor || h.0.at_edge);
            let apart = |cv: &Prediction| {
                let d = pred.pose.between(&cv.pose);
                d.x_m.abs().max(d.y_m.abs()) > window.xy_m || d.theta_rad.abs() > window.theta_rad
            };
            if let Some(cv) = cv.filter(|cv| doubtful && jumped && apart(cv)) {
                if let Some(alt) = self.search_around(
                    &cv,
                    self.window_of(&cv),
                    &points,
                    &normals,
                    &mut buf,
                    &seen_free,
                ) {
                    let beats = best.as_ref().is_none_or(|(h, _)| {
                        alt.0.quality > h.0.quality + self.config.disagreement_margin
                    });
                    if alt.0.quality >= poor && beats {
                        best = Some((alt, cv));
                    }
                }
            }
            match best {
                None => outcome.status = MatchStatus::Poor,
                Some(((found, searched, n), chosen)) => {
                    outcome.points = n;
                    outcome.window_xy_m = searched.xy_m;
                    outcome.window_theta_rad = searched.theta_rad;
                    outcome.quality = found.quality;
                    outcome.chosen = chosen.source;
                    outcome.lookalike_set_aside = found.set_aside;
                    // Well below the recent matches says the prediction is
                    // the better guess; a constant-velocity guess over
                    // seconds (a wide window) is not, so there only the
                    // floor makes a match poor.
                    let guess_weak = chosen.source == PredictionSource::ConstantVelocity
                        && self.is_wide(&self.window_of(&chosen));
                    let poor = if guess_weak {
                        self.config.min_quality
                    } else {
                        poor
                    };
                    if found.quality < poor {
                        outcome.status = MatchStatus::Poor;
                    } else {
                        let q = self.recent_quality.get_or_insert(found.quality);
                        *q += RECENT_QUALITY_WEIGHT * (found.quality - *q);
                        outcome.pose = found.pose;
                        outcome.status = MatchStatus::Matched;
                        outcome.information = found.information;
                        outcome.constraint = Constraint::of(
                            &found.information,
                            chosen.sigma_xy_m,
                            chosen.sigma_theta_rad,
                        );
                        // Outside what the odometry allowed: the scan
                        // outvoted it.
                        if pred.source == PredictionSource::Odometry {
                            let d = pred.pose.between(&found.pose);
                            outcome.disagreement = d.x_m.abs().max(d.y_m.abs()) > window.xy_m
                                || d.theta_rad.abs() > window.theta_rad;
                        }
                    }
                }
            }
        }
        if let (Some(v), MatchStatus::Matched) = (moving, outcome.status) {
            self.without_news(v, news, &pred, &points, &normals, &mut buf, &mut outcome);
        }
        self.news_beams.clear();
        if let (Some(v), MatchStatus::Matched, true) =
            (moving, outcome.status, self.config.dynamic_maps_free_only)
        {
            news_beams(
                scan,
                &outcome.pose,
                v,
                news,
                &seen_free,
                &mut self.news_beams,
            );
        }
        let cfg = &self.config;
        let pose = outcome.pose;
        // Whether the robot moved enough for the scan to join the local
        // map: by the estimate, or by the odometry. The odometry's own
        // count matters where the estimate is wrong in a way that holds it
        // still: were the map to wait for the estimate, it would keep the
        // old view and the estimate would stay pinned to it.
        let far = |d: Pose2| {
            d.x_m.hypot(d.y_m) >= cfg.insert_min_travel_m
                || d.theta_rad.abs() >= cfg.insert_min_turn_deg.to_radians()
        };
        let moved = self.last_inserted.is_none_or(|p| far(p.between(&pose)))
            || matches!((self.last_inserted_odom, odom), (Some(a), Some(b)) if far(a.between(&b)));
        if moved && !points.is_empty() {
            let mut world = surface_points(scan, cfg, &pose);
            if cfg.insert_skip_free_nats > 0.0 {
                let below = -cfg.insert_skip_free_nats;
                world.retain(|&(x, y)| !seen_free(x, y, cfg.cell_size_m, below));
            }
            // News stays out of the local map also where the re-match
            // stood down: a scan placed wrongly would otherwise write its
            // contradiction of the last scan into it (docs/mapping.md).
            if let Some(v) = moving {
                world.retain(|&(x, y)| !saw_through_any(v, x, y, news));
            }
            self.map.recentre(pose.x_m, pose.y_m);
            // The ring keeps the points for 1000 scans: no spare capacity.
            world.shrink_to_fit();
            self.map.push_scan(world);
            self.coverage.push(scan, &pose, cfg);
            self.last_inserted = Some(pose);
            self.last_inserted_odom = odom;
            outcome.inserted = true;
        }
        // A scan not matched stands at the prediction: its beams would
        // judge the next scan from a pose that may be wrong.
        if matches!(outcome.status, MatchStatus::Matched | MatchStatus::NoMap) {
            // Across an odometry jump only the scan after it judges the
            // next: the views before may disagree with it for real.
            if jumped {
                views.clear();
            }
            // The last scan always judges the next; before it, views at
            // least a share of the history apart, so a fast laser keeps as
            // long a history as a slow one in as many views.
            let spacing = self.config.dynamic_history_s / (DYNAMIC_MAX_VIEWS - 1) as f64;
            if let [.., a, b] = views.make_contiguous() {
                if b.stamp.secs_since(a.stamp) < spacing {
                    views.pop_back();
                }
            }
            if views.len() >= DYNAMIC_MAX_VIEWS {
                views.pop_front();
            }
            views.push_back(LastView::of(scan, &pose));
        } else {
            views.clear();
        }
        self.views = views;
        self.before = self.last;
        self.last = Some((scan.stamp, pose));
        self.points = points;
        self.normals = normals;
        (self.covered, self.covered_normals) = buf;
        outcome
    }

    /// Per beam of the last scan stepped: true where it ended on news, a
    /// point that the recent scans' beams went on past (someone walking);
    /// empty when the scan was not judged (no recent views, a jump, a wide
    /// search, no match, or `dynamic_maps_free_only` off). Such a beam adds
    /// only its free part to the maps.
    pub fn news_beams(&self) -> &[bool] {
        &self.news_beams
    }

    /// Whether the odometry's increment since the last scan is faster than
    /// any the robot can drive (`odom_max_speed_mps`,
    /// `odom_max_turn_deg_per_s`).
    fn odometry_jumped(&self, stamp: Stamp, odom: Option<Pose2>) -> bool {
        let (Some((t1, _)), Some(o0), Some(o1)) = (self.last, self.last_odom, odom) else {
            return false;
        };
        let dt = stamp.secs_since(t1).max(1e-3);
        let inc = o0.between(&o1);
        inc.x_m.hypot(inc.y_m) / dt > self.config.odom_max_speed_mps
            || inc.theta_rad.abs().to_degrees() / dt > self.config.odom_max_turn_deg_per_s
    }

    /// The prediction and its motion model: the odometry increment when
    /// there is one, else constant velocity (the last estimated motion,
    /// scaled to this interval, with a σ that grows with the interval).
    fn predict(&self, stamp: Stamp, odom: Option<Pose2>) -> Prediction {
        let cfg = &self.config;
        let Some((t1, p1)) = self.last else {
            return Prediction {
                pose: odom.unwrap_or(Pose2::IDENTITY),
                source: PredictionSource::Odometry,
                sigma_xy_m: cfg.cv_sigma_xy_m,
                sigma_theta_rad: cfg.cv_sigma_theta_deg.to_radians(),
            };
        };
        if let (Some(o0), Some(o1)) = (self.last_odom, odom) {
            let inc = o0.between(&o1);
            let d = inc.x_m.hypot(inc.y_m);
            let sxy = cfg.odom_sigma_xy_m + cfg.odom_sigma_xy_per_m * d;
            let sth = cfg.odom_sigma_theta_deg.to_radians()
                + cfg.odom_sigma_theta_per_turn * inc.theta_rad.abs()
                + cfg.odom_sigma_theta_deg_per_m.to_radians() * d;
            return Prediction {
                pose: p1.compose(&inc),
                source: PredictionSource::Odometry,
                sigma_xy_m: sxy,
                sigma_theta_rad: sth,
            };
        }
        // Constant velocity: the last increment, scaled to this interval.
        let dt = stamp.secs_since(t1).max(0.0);
        let inc = match self.before {
            Some((t0, p0)) if t1 > t0 => {
                let r = (dt / t1.secs_since(t0)).clamp(0.0, 1.0);
                let d = p0.between(&p1);
                Pose2::new(d.x_m * r, d.y_m * r, wrap_angle(d.theta_rad * r))
            }
            _ => Pose2::IDENTITY,
        };
        let sxy = cfg.cv_sigma_xy_m + cfg.cv_sigma_xy_m_per_s * dt;
        let sth = (cfg.cv_sigma_theta_deg + cfg.cv_sigma_theta_deg_per_s * dt).to_radians();
        Prediction {
            pose: p1.compose(&inc),
            source: PredictionSource::ConstantVelocity,
            sigma_xy_m: sxy,
            sigma_theta_rad: sth,
        }
    }
}

/// Scan points that the last scan's beams passed (by more than the
/// margin) are not matched nor remembered, unless more than this share of
/// the scan would go.
const DYNAMIC_MAX_SHARE: f64 = 1.0 / 3.0;

/// Most views kept for [`saw_through_any`]: the last scan's and, before it,
/// scans at least 1/15 of `dynamic_history_s` apart.
const DYNAMIC_MAX_VIEWS: usize = 16;

/// Most beams on each side of a point [`LastView::saw_through`] looks at.
const MAX_BESIDE_BEAMS: i64 = 60;

/// How a scan point is judged news: seen through by more than `margin_m`
/// by every beam within `beside_m` of it.
#[derive(Clone, Copy, Debug)]
struct NewsTest {
    margin_m: f64,
    beside_m: f64,
}

/// Whether any of `views` saw through (x, y) (`test`).
fn saw_through_any(views: &VecDeque<LastView>, x: f64, y: f64, test: NewsTest) -> bool {
    views
        .iter()
        .any(|v| v.saw_through(x, y, test.margin_m, test.beside_m))
}

/// Marks in `out` (one flag per beam of `scan`) the valid beams whose end,
/// seen from `pose`, one of `views` saw through (`test`). Only ends in a
/// cell the laser map holds below zero are asked (`seen_free`, as for
/// [`ScanMatcher::step_with`]): a view's beam that went on past the point
/// passed that cell, while a wall's cell is held occupied, and one cell's
/// look-up spares most beams the test against every view.
fn news_beams<F>(
    scan: &LaserScan,
    pose: &Pose2,
    views: &VecDeque<LastView>,
    test: NewsTest,
    seen_free: &F,
    out: &mut Vec<bool>,
) where
    F: Fn(f64, f64, f64, f64) -> bool,
{
    out.clear();
    let laser = pose.compose(&scan.mount);
    out.extend(
        scan.ranges_m
            .iter()
            .zip(&scan.status)
            .enumerate()
            .map(|(i, (&r, &st))| {
                let r = f64::from(r);
                if st != BeamStatus::Valid || !(r.is_finite() && r > 0.0) {
                    return false;
                }
                let (s, c) = scan.beam_angle_rad(i).sin_cos();
                let (x, y) = laser.transform_point(r * c, r * s);
                seen_free(x, y, 0.0, 0.0) && saw_through_any(views, x, y, test)
            }),
    );
    // Much of the scan news: more likely the pose than people (as for
    // matching, `DYNAMIC_MAX_SHARE`); the maps take the scan whole.
    let news = out.iter().filter(|&&b| b).count();
    let valid = scan
        .status
        .iter()
        .filter(|&&s| s == BeamStatus::Valid)
        .count();
    if news == 0 || news as f64 > DYNAMIC_MAX_SHARE * valid as f64 {
        out.clear();
    }
}

/// A beam with no return saw through at least to this short of the
/// laser's reach: near the reach a wall answers one scan and not the next,
/// and a point there is no news.
const NO_RETURN_SHORT_M: f32 = 1.0;

/// A recent scan as its laser saw it: where the laser stood and how far
/// each beam went.
#[derive(Clone, Debug)]
struct LastView {
    stamp: Stamp,
    /// The map frame as the laser saw it: the inverse of the laser's pose
    /// (taken once: every point of the next scans is judged from it).
    to_laser: Pose2,
    angle_min_rad: f64,
    angle_increment_rad: f64,
    /// Per beam: the range of a return; a metre short of the reach for no
    /// return; 0 for a beam that says nothing (dazzled, an error).
    reach_m: Vec<f32>,
}

impl LastView {
    fn of(scan: &LaserScan, pose: &Pose2) -> LastView {
        let reach_m = scan
            .ranges_m
            .iter()
            .zip(&scan.status)
            .map(|(&r, &st)| match st {
                BeamStatus::Valid => r,
                BeamStatus::NoReturn => (scan.max_range_m - NO_RETURN_SHORT_M).max(0.0),
                BeamStatus::Dazzled | BeamStatus::Error => 0.0,
            })
            .collect();
        LastView {
            stamp: scan.stamp,
            to_laser: pose.compose(&scan.mount).inverse(),
            angle_min_rad: scan.angle_min_rad,
            angle_increment_rad: scan.angle_increment_rad,
            reach_m,
        }
    }

    /// Whether the beam towards (x, y), its two neighbours and every beam
    /// that passed within `beside_m` of the point all went on past it by
    /// more than `margin_m` (the neighbours too, so an edge the beam grid
    /// straddles is not taken for news; and those beside it, so a surface
    /// this view saw edge-on, whose points lie a few millimetres beside
    /// its beams at a short range, is not either).
    fn saw_through(&self, x: f64, y: f64, margin_m: f64, beside_m: f64) -> bool {
        let (lx, ly) = self.to_laser.transform_point(x, y);
        let r = lx.hypot(ly);
        let k = round_half_away((ly.atan2(lx) - self.angle_min_rad) / self.angle_increment_rad);
        // A degenerate increment (0, tiny, NaN) or a bearing outside the
        // scan: no beam went there.
        if !(k.is_finite() && (0.0..self.reach_m.len() as f64).contains(&k)) {
            return false;
        }
        let k = k as i64;
        let past = |j: i64| {
            usize::try_from(j)
                .ok()
                .and_then(|j| self.reach_m.get(j))
                .is_some_and(|&reach| f64::from(reach) > r + margin_m)
        };
        // The beam towards the point first: for a point on a surface this
        // view saw too (most points) it ended there, and the beams beside
        // it need not be worked out.
        if !past(k) {
            return false;
        }
        // Beams within `beside_m` of the point: its angle seen from here,
        // at least one beam each side (NaN or infinite: the cap).
        let side = (beside_m.max(0.0).atan2(r) / self.angle_increment_rad.abs()).ceil();
        let side = if side.is_finite() {
            side.clamp(1.0, MAX_BESIDE_BEAMS as f64) as i64
        } else {
            MAX_BESIDE_BEAMS
        };
        (k - side..=k + side).all(past)
    }
}

/// `v.round()` (half away from zero), without the library call `round` is
/// on the baseline x86-64 target: the beam index of every point judged
/// against every recent view. The same value for every input.
#[inline]
fn round_half_away(v: f64) -> f64 {
    let a = v.abs();
    // NaN, infinities and values with no fraction left are their own.
    if a.is_nan() || a >= 4_503_599_627_370_496.0 {
        return v;
    }
    let t = (a as u64) as f64;
    // Exact: t ≤ a < t + 1.
    let r = if a - t >= 0.5 { t + 1.0 } else { t };
    r.copysign(v)
}

/// What the scan adds to the local map, world frame: its end points and,
/// between neighbouring beams whose end points are close (the same
/// surface), points every cell along the chord. The field is then the
/// distance to the surface rather than to the beams' end points: with
/// points alone it dips between them, and a new scan's points, which fall
/// elsewhere along the wall, pull the pose along it.
pub(crate) fn surface_points(
    scan: &LaserScan,
    cfg: &MatcherConfig,
    pose: &Pose2,
) -> Vec<(f64, f64)> {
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

/// Largest flatness (smaller over larger eigenvalue of the neighbourhood's
/// scatter) for which a neighbourhood counts as a line...
const MAX_FLATNESS: f64 = 0.05;

/// ...and largest spread across that line (root of the smaller eigenvalue),
/// metres: the LMS's own range noise is about 1 cm; a corner's points,
/// fitted as one line, lie several centimetres off it. Such a normal,
/// tilted between the two walls, would claim a constraint neither wall
/// gives.
const MAX_SPREAD_M: f64 = 0.015;

/// Most beams looked at on each side of a point for its normal.
const NORMAL_MAX_BEAMS: usize = 30;

/// [`scan_points`] with each point's surface normal (robot frame), fitted
/// to the end points of the neighbouring beams on the same surface within
/// `normal_radius_m` (or two and a half beam spacings at that range, if
/// more): `None` where fewer than three lie there or they are not nearly on
/// a line (an isolated post, a corner), so the point is matched point to
/// point.
pub(crate) fn scan_points_with_normals(
    scan: &LaserScan,
    cfg: &MatcherConfig,
    out: &mut Vec<(f64, f64)>,
    normals: &mut Vec<Option<(f64, f64)>>,
) {
    let ends: Vec<Option<(f64, f64)>> = scan
        .ranges_m
        .iter()
        .zip(&scan.status)
        .enumerate()
        .map(|(i, (&r, &st))| {
            let r = f64::from(r);
            (st == BeamStatus::Valid
                && r.is_finite()
                && r >= cfg.min_range_m
                && r <= cfg.max_range_m)
                .then(|| {
                    let (s, c) = scan.beam_angle_rad(i).sin_cos();
                    scan.mount.transform_point(r * c, r * s)
                })
        })
        .collect();
    let mut kept = Vec::new();
    thin(&ends, cfg, &mut kept);
    out.clear();
    normals.clear();
    for &i in &kept {
        let Some(p) = ends[i] else { continue };
        let range = f64::from(scan.ranges_m[i]);
        let gap = cfg.surface_max_gap_m.max(cfg.surface_gap_per_m * range);
        // Distances compared squared: this runs for every point of every
        // scan, and `hypot` is slow.
        let gap2 = gap * gap;
        let d2 = |q: &(f64, f64), r: &(f64, f64)| (q.0 - r.0).powi(2) + (q.1 - r.1).powi(2);
        // The neighbours on the same surface: chained beam by beam while
        // consecutive end points stay within the surface gap. A wall seen at
        // a slant has its end points far apart, so the radius grows with the
        // spacing to the nearest of them (at least two more fit in).
        let chain = |dir: i64| {
            let mut prev = p;
            let mut found = Vec::new();
            for k in 1..=NORMAL_MAX_BEAMS as i64 {
                let j = i as i64 + dir * k;
                let Some(Some(q)) = usize::try_from(j).ok().and_then(|j| ends.get(j)) else {
                    break;
                };
                if d2(q, &prev) > gap2 {
                    break;
                }
                found.push(*q);
                prev = *q;
            }
            found
        };
        let (left, right) = (chain(-1), chain(1));
        let nearest = left
            .first()
            .into_iter()
            .chain(right.first())
            .map(|q| d2(q, &p))
            .fold(f64::INFINITY, f64::min)
            .sqrt();
        let radius = cfg.normal_radius_m.max(2.2 * nearest.min(gap));
        let radius2 = radius * radius;
        let (mut n, mut sx, mut sy, mut sxx, mut sxy, mut syy) = (1.0, p.0, p.1, 0.0, 0.0, 0.0);
        sxx += p.0 * p.0;
        sxy += p.0 * p.1;
        syy += p.1 * p.1;
        for side in [&left, &right] {
            for q in side.iter().take_while(|q| d2(q, &p) <= radius2) {
                n += 1.0;
                sx += q.0;
                sy += q.1;
                sxx += q.0 * q.0;
                sxy += q.0 * q.1;
                syy += q.1 * q.1;
            }
        }
        out.push(p);
        normals.push(
            (n >= 3.0)
                .then(|| {
                    let (mx, my) = (sx / n, sy / n);
                    let a = sxx / n - mx * mx;
                    let b = sxy / n - mx * my;
                    let c = syy / n - my * my;
                    let half = 0.5 * (a + c);
                    let r = (0.25 * (a - c) * (a - c) + b * b).sqrt();
                    let (big, small) = (half + r, (half - r).max(0.0));
                    (big > 0.0
                        && small <= MAX_FLATNESS * big
                        && small <= MAX_SPREAD_M * MAX_SPREAD_M)
                        .then(|| {
                            let phi = 0.5 * (2.0 * b).atan2(a - c);
                            (-phi.sin(), phi.cos())
                        })
                })
                .flatten(),
        );
    }
}

/// Indices of the end points kept by thinning to `point_spacing_m`.
fn thin(ends: &[Option<(f64, f64)>], cfg: &MatcherConfig, kept: &mut Vec<usize>) {
    let min_gap2 = cfg.point_spacing_m * cfg.point_spacing_m;
    let mut last: Option<(f64, f64)> = None;
    for (i, e) in ends.iter().enumerate() {
        let Some(p) = *e else { continue };
        if let Some(q) = last {
            if (p.0 - q.0).powi(2) + (p.1 - q.1).powi(2) < min_gap2 {
                continue;
            }
        }
        last = Some(p);
        kept.push(i);
    }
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

#[cfg(test)]
mod round_tests {
    use super::round_half_away;

    #[test]
    fn rounding_half_away_from_zero_is_the_librarys() {
        let mut v: Vec<f64> = vec![
            0.0,
            -0.0,
            0.5,
            -0.5,
            1.5,
            2.5,
            -2.5,
            0.49999999999999994,
            -0.49999999999999994,
            4_503_599_627_370_495.5,
            4_503_599_627_370_497.0,
            1e300,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::MIN_POSITIVE,
        ];
        let mut x = 0.123_456_789_f64;
        for _ in 0..10_000 {
            x = (x * 7919.0 + 0.37).rem_euclid(1000.0);
            v.push(x - 500.0);
            v.push((x * 2.0).round() / 2.0 - 250.0);
        }
        for &a in &v {
            assert_eq!(round_half_away(a).to_bits(), a.round().to_bits(), "{a:e}");
        }
        assert!(round_half_away(f64::NAN).is_nan());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mapping::segworld::{rect, scan_with, Seg};

    /// A scan from `p` of a 6 m × 4 m room, with a 0.4 m wide person
    /// standing across x = 1.5 when `person`.
    fn scan(p: &Pose2, person: bool, t: f64) -> LaserScan {
        let mut world = rect(-2.0, -2.0, 4.0, 2.0, true);
        if person {
            world.push(Seg {
                a: (1.5, -0.2),
                b: (1.5, 0.2),
                laser: true,
            });
        }
        let stamp = Stamp::from_secs_f64(t);
        scan_with(&world, p, Pose2::IDENTITY, 30.0, stamp, |_, r| {
            (r as f32, BeamStatus::Valid)
        })
    }

    /// Where the laser map says it has seen through, in [`run`].
    #[derive(Clone, Copy, PartialEq)]
    enum Seen {
        Nowhere,
        ThePerson,
        Everywhere,
    }

    /// The second scan's outcome and whether the local map then holds a
    /// hit at the person's place, with `seen_free` saying the laser map
    /// has seen through `seen`.
    fn run(seen: Seen) -> (MatchOutcome, bool) {
        // The person stepped in where the first scan saw through: the rule
        // for such news (`dynamic_margin_m`, its own test) would take the
        // person out before this one is asked.
        let mut m = ScanMatcher::new(MatcherConfig {
            match_skip_free_nats: 1.0,
            dynamic_margin_m: 0.0,
            ..MatcherConfig::default()
        });
        let p0 = Pose2::IDENTITY;
        m.step(&scan(&p0, false, 0.0), Some(p0));
        let p1 = Pose2::new(0.2, 0.0, 0.0);
        let seen_free = |x: f64, y: f64, r: f64, _below: f64| match seen {
            Seen::Nowhere => false,
            Seen::ThePerson => (x - 1.5).abs() < 0.3 - r && y.abs() < 0.5,
            Seen::Everywhere => true,
        };
        let out = m.step_with(&scan(&p1, true, 0.2), Some(p1), seen_free);
        assert!(out.inserted, "the scan joins the local map: {out:?}");
        let held = m
            .local_map()
            .nearest_hit(1.5, 0.0)
            .is_some_and(|(dx, dy)| dx.hypot(dy) < 0.05);
        (out, held)
    }

    #[test]
    fn points_where_the_laser_map_has_seen_through_are_neither_matched_nor_remembered() {
        let (all, held_all) = run(Seen::Nowhere);
        let (some, held_some) = run(Seen::ThePerson);
        assert!(held_all, "without the rule the person joins the local map");
        assert!(!held_some, "the person's points joined the local map");
        assert!(
            some.points < all.points,
            "the person's points were matched: {} of {}",
            some.points,
            all.points
        );
        // The walls are matched the same either way.
        assert_eq!(some.status, MatchStatus::Matched);
        assert!(
            some.pose.between(&all.pose).x_m.abs() < 0.02,
            "{:?} {:?}",
            some.pose,
            all.pose
        );
    }

    #[test]
    fn a_scan_mostly_where_the_laser_map_has_seen_through_is_matched_whole() {
        // Then the prediction is what is wrong (odometry that slipped), not
        // the world: leaving those points out would leave it wrong.
        let (all, _) = run(Seen::Nowhere);
        let (most, _) = run(Seen::Everywhere);
        assert_eq!(most.points, all.points);
        assert_eq!(most.status, MatchStatus::Matched);
    }

    /// A person who stepped in front of the robot since the last scan
    /// (0.2 s ago), where that scan's beams went on to the far wall: with
    /// the rule the person's points are neither matched nor remembered;
    /// without it they are. A scan a second later is not compared.
    #[test]
    fn a_person_where_the_last_scan_saw_through_is_neither_matched_nor_remembered() {
        let run = |margin: f64, t1: f64| {
            let mut m = ScanMatcher::new(MatcherConfig {
                dynamic_margin_m: margin,
                ..MatcherConfig::default()
            });
            let p0 = Pose2::IDENTITY;
            m.step_with(&scan(&p0, false, 0.0), Some(p0), |_, _, _, _| false);
            let p1 = Pose2::new(0.2, 0.0, 0.0);
            let out = m.step_with(&scan(&p1, true, t1), Some(p1), |_, _, _, _| false);
            let held = m
                .local_map()
                .nearest_hit(1.5, 0.0)
                .is_some_and(|(dx, dy)| dx.hypot(dy) < 0.05);
            (out, held)
        };
        let (with, held_with) = run(0.3, 0.2);
        let (without, held_without) = run(0.0, 0.2);
        let (late, held_late) = run(0.3, 1.2);
        assert!(
            held_without && held_late,
            "without the rule the person is remembered"
        );
        assert!(!held_with, "the person joined the local map");
        assert!(
            with.points < without.points,
            "{} of {}",
            with.points,
            without.points
        );
        assert_eq!(late.points, without.points);
        assert_eq!(with.status, MatchStatus::Matched);
        assert!(with.pose.between(&without.pose).x_m.abs() < 0.02);
    }

    /// The beams that end on the person are flagged for the maps (only
    /// those: the walls' are not), and none are without the rule or when
    /// the person was there all along.
    #[test]
    fn the_beams_on_someone_new_are_flagged_for_the_maps() {
        let run = |cfg: MatcherConfig, first_has_person: bool| {
            let mut m = ScanMatcher::new(cfg);
            let p0 = Pose2::IDENTITY;
            // The laser map has seen through where the person stands.
            let free = |x: f64, y: f64, _: f64, _: f64| (x - 1.5).abs() < 0.3 && y.abs() < 0.5;
            m.step_with(&scan(&p0, first_has_person, 0.0), Some(p0), free);
            let p1 = Pose2::new(0.2, 0.0, 0.0);
            let sc = scan(&p1, true, 0.2);
            let out = m.step_with(&sc, Some(p1), free);
            assert_eq!(out.status, MatchStatus::Matched);
            let flagged: Vec<usize> = (0..m.news_beams().len())
                .filter(|&i| m.news_beams()[i])
                .collect();
            (sc, out.pose, flagged)
        };
        let (sc, pose, flagged) = run(MatcherConfig::default(), false);
        assert!(!flagged.is_empty(), "the person's beams");
        let laser = pose.compose(&sc.mount);
        for &i in &flagged {
            let r = f64::from(sc.ranges_m[i]);
            let (s, c) = sc.beam_angle_rad(i).sin_cos();
            let (x, y) = laser.transform_point(r * c, r * s);
            // The person stands at x = 1.5 (see `scan`), nowhere near a wall.
            assert!(
                (x - 1.5).abs() < 0.1 && y.abs() < 0.5,
                "beam {i} at ({x:.2}, {y:.2})"
            );
        }
        let off = MatcherConfig {
            dynamic_maps_free_only: false,
            ..MatcherConfig::default()
        };
        assert!(run(off, false).2.is_empty(), "off: nothing flagged");
        assert!(
            run(MatcherConfig::default(), true).2.is_empty(),
            "there all along"
        );
    }

    /// The 6 m × 4 m room of [`scan`] from `p` at `t`, with a 0.4 m wide
    /// person across x = 1.5 centred at y = `person_y` when given.
    fn scan_crossing(p: &Pose2, person_y: Option<f64>, t: f64) -> LaserScan {
        let mut world = rect(-2.0, -2.0, 4.0, 2.0, true);
        if let Some(y) = person_y {
            world.push(Seg {
                a: (1.5, y - 0.2),
                b: (1.5, y + 0.2),
                laser: true,
            });
        }
        scan_with(
            &world,
            p,
            Pose2::IDENTITY,
            30.0,
            Stamp::from_secs_f64(t),
            |_, r| (r as f32, BeamStatus::Valid),
        )
    }

    /// Someone crossing in front of the robot at 0.5 m/s is a tenth of a
    /// metre on from where the last scan saw them, so the last scan alone
    /// takes only their leading edge for news and the rest joins the local
    /// map; the scans of the last 1.5 s saw through where they are now, so
    /// with them none of the person joins.
    #[test]
    fn someone_crossing_is_news_to_the_scans_of_the_last_seconds() {
        let run = |history_s: f64| {
            let mut m = ScanMatcher::new(MatcherConfig {
                dynamic_history_s: history_s,
                ..MatcherConfig::default()
            });
            let mut last_y = 0.0;
            for k in 0..6 {
                let t = 0.2 * f64::from(k);
                let p = Pose2::new(0.1 * f64::from(k), 0.0, 0.0);
                // In from the first scan on, where the one before saw through.
                let y = (k > 0).then(|| -0.6 + 0.5 * t);
                last_y = y.unwrap_or(0.0);
                let out = m.step_with(&scan_crossing(&p, y, t), Some(p), |_, _, _, _| false);
                assert_eq!(
                    out.status,
                    if k == 0 {
                        MatchStatus::NoMap
                    } else {
                        MatchStatus::Matched
                    }
                );
                assert!(out.pose.between(&p).x_m.abs() < 0.02, "{k}: {out:?}");
            }
            m.local_map()
                .nearest_hit(1.5, last_y)
                .is_some_and(|(dx, dy)| dx.hypot(dy) < 0.05)
        };
        assert!(
            run(0.0),
            "with the last scan alone the person is remembered"
        );
        assert!(!run(1.5), "the person joined the local map");
    }

    /// A door jamb this view saw edge-on from close by: the beams up to its
    /// end stop at 0.4 m, those past it go on into the room. A point on the
    /// jamb's end face a beam or two past that edge (pose error, the other
    /// viewpoint) is not news once the beams within `beside_m` count; a
    /// point out in the open where every beam near it went on still is.
    #[test]
    fn a_surface_seen_edge_on_is_not_news_beside_its_edge() {
        let inc = std::f64::consts::PI / 360.0;
        let edge = 200;
        let v = LastView {
            stamp: Stamp::from_secs_f64(0.0),
            to_laser: Pose2::IDENTITY,
            angle_min_rad: -std::f64::consts::FRAC_PI_2,
            angle_increment_rad: inc,
            reach_m: (0..361).map(|k| if k < edge { 0.4 } else { 6.0 }).collect(),
        };
        // Two beams past the edge, 0.4 m out.
        let a = -std::f64::consts::FRAC_PI_2 + inc * f64::from(edge + 2);
        let (x, y) = (0.4 * a.cos(), 0.4 * a.sin());
        assert!(
            v.saw_through(x, y, 0.3, 0.0),
            "the three beams alone call it news"
        );
        assert!(!v.saw_through(x, y, 0.3, 0.05));
        // 2 m out, 30 beams past the edge: news either way.
        let a = -std::f64::consts::FRAC_PI_2 + inc * f64::from(edge + 30);
        assert!(v.saw_through(2.0 * a.cos(), 2.0 * a.sin(), 0.3, 0.05));
    }

    /// A scan with a degenerate beam spacing (0, tiny, NaN) says no beam
    /// went anywhere, and never overflows the beam index.
    #[test]
    fn a_last_view_with_a_degenerate_beam_spacing_saw_through_nothing() {
        for inc in [0.0, 1e-30, -1e-30, f64::NAN, f64::INFINITY] {
            let v = LastView {
                stamp: Stamp::from_secs_f64(0.0),
                to_laser: Pose2::IDENTITY,
                angle_min_rad: -1.5,
                angle_increment_rad: inc,
                reach_m: vec![30.0; 361],
            };
            assert!(!v.saw_through(1.0, 0.5, 0.3, 0.05), "{inc}");
        }
        let ok = LastView {
            stamp: Stamp::from_secs_f64(0.0),
            to_laser: Pose2::IDENTITY,
            angle_min_rad: -std::f64::consts::FRAC_PI_2,
            angle_increment_rad: std::f64::consts::PI / 360.0,
            reach_m: vec![30.0; 361],
        };
        assert!(ok.saw_through(1.0, 0.5, 0.3, 0.05));
        // Behind the scanner: outside its beams.
        assert!(!ok.saw_through(-1.0, 0.0, 0.3, 0.05));
    }

    /// A scan of the square room 6 m across around the origin, taken from
    /// its centre facing +x, through a 1 m door in the east wall onto a
    /// wall 3 m beyond; and the matcher that knows the room with the door
    /// shut (its four walls seeded), last placed at the centre facing 80°,
    /// 5 s ago, without odometry. The room looks the same turned by 90°, so
    /// the scan fits facing 0° (the truth) and facing 90° (nearer the
    /// prediction) equally, but facing 90° the door's far wall lands at
    /// y = 6, north of the room.
    fn turned_room(cfg: MatcherConfig) -> (ScanMatcher, LaserScan) {
        let mut world = vec![
            Seg {
                a: (3.0, -3.0),
                b: (3.0, -0.5),
                laser: true,
            },
            Seg {
                a: (3.0, 0.5),
                b: (3.0, 3.0),
                laser: true,
            },
            Seg {
                a: (6.0, -3.0),
                b: (6.0, 3.0),
                laser: true,
            },
        ];
        world.extend(
            rect(-3.0, -3.0, 3.0, 3.0, true)
                .into_iter()
                .enumerate()
                // All but the east wall (side 1 of `rect`).
                .filter(|(i, _)| *i != 1)
                .map(|(_, s)| s),
        );
        let scan = scan_with(
            &world,
            &Pose2::IDENTITY,
            Pose2::IDENTITY,
            30.0,
            Stamp::from_secs_f64(5.0),
            |_, r| (r as f32, BeamStatus::Valid),
        );
        let mut walls = Vec::new();
        for k in 0..=120 {
            let t = -3.0 + 0.05 * f64::from(k);
            walls.extend([(3.0, t), (-3.0, t), (t, 3.0), (t, -3.0)]);
        }
        let mut m = ScanMatcher::new(cfg);
        m.seed(walls, &Pose2::IDENTITY, 10.0);
        m.set_initial_pose(
            Stamp::from_secs_f64(0.0),
            Pose2::new(0.0, 0.0, 80f64.to_radians()),
        );
        (m, scan)
    }

    #[test]
    fn a_wide_search_sets_aside_a_look_alike_that_puts_the_scan_where_the_laser_saw_through() {
        // North of the room the laser map has seen through, again and again.
        let seen_free = |_x: f64, y: f64, r: f64, _below: f64| y - r > 3.3;
        let (mut m, scan) = turned_room(MatcherConfig::default());
        let out = m.step_with(&scan, None, seen_free);
        assert_eq!(out.status, MatchStatus::Matched, "{out:?}");
        assert!(out.lookalike_set_aside, "{out:?}");
        assert!(out.pose.theta_rad.to_degrees().abs() < 2.0, "{out:?}");
        assert!(out.pose.x_m.hypot(out.pose.y_m) < 0.1, "{out:?}");

        // Without the price, or with nowhere seen through, the pose nearer
        // the prediction wins: the look-alike.
        let one = MatcherConfig {
            wide_modes: 1,
            ..MatcherConfig::default()
        };
        let (mut m, scan) = turned_room(one);
        let out = m.step_with(&scan, None, seen_free);
        assert!(
            (out.pose.theta_rad.to_degrees() - 90.0).abs() < 2.0,
            "{out:?}"
        );
        let (mut m, scan) = turned_room(MatcherConfig::default());
        let out = m.step_with(&scan, None, |_, _, _, _| false);
        assert!(!out.lookalike_set_aside);
        assert!(
            (out.pose.theta_rad.to_degrees() - 90.0).abs() < 2.0,
            "{out:?}"
        );
    }
}
