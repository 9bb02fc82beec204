//! Finding the robot again in a map it made before (resuming a checkpoint).
//!
//! Owns the search for the robot's pose in a loaded laser map around the
//! last pose the checkpoint holds: the loaded map's occupied cells become
//! one local map ([`LocalMap`], the same likelihood field the scan matcher
//! uses), and each new scan is matched into it by the matcher's own branch
//! and bound search ([`search::search`]) over a wide window (the robot may
//! have been pushed a little while the daemon was down), with a flat prior
//! so the map decides, not the old pose. A pose is accepted when the scan's
//! mean likelihood there reaches a threshold; after a few scans without one
//! the caller maps on from the last pose, flagged. Pure: no clock, no I/O.

use super::local_map::LocalMap;
use super::search::{self, Prior, Window};
use super::{scan_points, MatcherConfig};
use crate::hal::sample::{LaserScan, Pose2};

/// Settings of the relocalisation after a resume.
#[derive(Clone, Debug, PartialEq)]
pub struct RelocaliseConfig {
    /// Search half-width around the last pose, metres and degrees.
    pub window_xy_m: f64,
    pub window_theta_deg: f64,
    /// Accept a pose whose mean likelihood (0..1) is at least this...
    pub min_score: f64,
    /// ...from at least this many scan points.
    pub min_points: usize,
    /// Scans tried before mapping on from the last pose, flagged.
    pub attempts: usize,
}

impl Default for RelocaliseConfig {
    fn default() -> Self {
        RelocaliseConfig {
            window_xy_m: 1.5,
            window_theta_deg: 45.0,
            min_score: 0.5,
            min_points: 20,
            attempts: 5,
        }
    }
}

/// Where the resumed run found the robot.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Relocalisation {
    /// The pose mapping goes on from (the last loaded pose when not
    /// accepted).
    pub pose: Pose2,
    /// The best candidate's mean likelihood, 0..1.
    pub score: f64,
    pub accepted: bool,
    /// Scans it took.
    pub attempts: usize,
}

/// A search for the robot in a loaded map, one scan at a time.
#[derive(Debug)]
pub struct Relocaliser {
    anchor: Pose2,
    config: RelocaliseConfig,
    matcher: MatcherConfig,
    map: LocalMap,
    /// The loaded map's occupied cells near the anchor, for
    /// [`Relocaliser::seed`].
    near: Vec<(f64, f64)>,
    points: Vec<(f64, f64)>,
    tried: usize,
    best: Option<(f64, Pose2)>,
}

impl Relocaliser {
    /// A search around `anchor` in the map whose occupied cells have their
    /// centres at `occupied_m` (map frame). The field covers what a scan
    /// from anywhere in the window can reach; cells farther away are left
    /// out.
    pub fn new(
        occupied_m: &[(f64, f64)],
        anchor: Pose2,
        config: RelocaliseConfig,
        matcher: &MatcherConfig,
    ) -> Relocaliser {
        let reach = matcher.max_range_m + config.window_xy_m + 1.0;
        let extent = (2.0 * reach).min(matcher.local_map_extent_m.max(2.0 * config.window_xy_m));
        let mut map = LocalMap::new(matcher.cell_size_m, extent, matcher.field_sigma_m, 1);
        map.recentre(anchor.x_m, anchor.y_m);
        let near: Vec<(f64, f64)> = occupied_m
            .iter()
            .copied()
            .filter(|&(x, y)| (x - anchor.x_m).hypot(y - anchor.y_m) <= reach)
            .collect();
        if !near.is_empty() {
            map.push_scan(near.clone());
        }
        Relocaliser {
            anchor,
            config,
            matcher: matcher.clone(),
            map,
            near,
            points: Vec::new(),
            tried: 0,
            best: None,
        }
    }

    /// The pose the search is centred on.
    pub fn anchor(&self) -> Pose2 {
        self.anchor
    }

    /// The loaded map's occupied cells near the anchor, and how far from
    /// it they reach: what [`super::ScanMatcher::seed`] takes once the
    /// robot is found.
    pub fn into_seed(self) -> (Vec<(f64, f64)>, f64) {
        let reach = self.matcher.max_range_m + self.config.window_xy_m + 1.0;
        (self.near, reach)
    }

    /// Tries one scan; `Some` when done (accepted, or out of attempts).
    pub fn attempt(&mut self, scan: &LaserScan) -> Option<Relocalisation> {
        self.tried += 1;
        let last_try = self.tried >= self.config.attempts.max(1);
        scan_points(scan, &self.matcher, &mut self.points);
        if self.points.len() >= self.config.min_points && !self.map.is_empty() {
            let window = Window {
                xy_m: self.config.window_xy_m,
                theta_rad: self.config.window_theta_deg.to_radians(),
                centre: None,
            };
            // Nearly flat: the map decides. The faint pull towards the last
            // pose only breaks ties in symmetric rooms.
            let prior = Prior {
                mean: self.anchor,
                sigma_xy_m: 10.0 * window.xy_m.max(0.1),
                sigma_theta_rad: 10.0 * window.theta_rad.max(0.1),
            };
            let found = search::search(
                &self.map,
                &self.points,
                &[],
                &prior,
                &window,
                &self.matcher.search_params(),
            );
            if self.best.is_none_or(|b| found.quality > b.0) {
                self.best = Some((found.quality, found.pose));
            }
            if found.quality >= self.config.min_score {
                return Some(Relocalisation {
                    pose: found.pose,
                    score: found.quality,
                    accepted: true,
                    attempts: self.tried,
                });
            }
        }
        last_try.then(|| Relocalisation {
            pose: self.anchor,
            score: self.best.map_or(0.0, |b| b.0),
            accepted: false,
            attempts: self.tried,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hal::sample::{BeamStatus, Stamp};

    /// A 6 m × 4 m room with a pillar, as occupied cell centres every 5 cm.
    fn room() -> Vec<(f64, f64)> {
        let mut pts = Vec::new();
        let mut seg = |a: (f64, f64), b: (f64, f64)| {
            let n = ((b.0 - a.0).hypot(b.1 - a.1) / 0.05).ceil() as usize;
            for k in 0..=n {
                let f = k as f64 / n as f64;
                pts.push((a.0 + f * (b.0 - a.0), a.1 + f * (b.1 - a.1)));
            }
        };
        seg((0.0, 0.0), (6.0, 0.0));
        seg((6.0, 0.0), (6.0, 4.0));
        seg((6.0, 4.0), (0.0, 4.0));
        seg((0.0, 4.0), (0.0, 0.0));
        seg((4.0, 1.0), (4.3, 1.0));
        seg((4.3, 1.0), (4.3, 1.3));
        pts
    }

    /// The room's occupied cells as a 5 cm map file keeps them: centres.
    fn room_cells() -> Vec<(f64, f64)> {
        let mut cells: Vec<(i64, i64)> = room()
            .iter()
            .map(|&(x, y)| ((x / 0.05).floor() as i64, (y / 0.05).floor() as i64))
            .collect();
        cells.sort();
        cells.dedup();
        cells
            .iter()
            .map(|&(i, j)| ((i as f64 + 0.5) * 0.05, (j as f64 + 0.5) * 0.05))
            .collect()
    }

    /// A 360-beam scan of the room (and pillar) from `at`, by ray casting
    /// against the segments.
    fn scan_from(at: Pose2) -> LaserScan {
        let segs = [
            ((0.0, 0.0), (6.0, 0.0)),
            ((6.0, 0.0), (6.0, 4.0)),
            ((6.0, 4.0), (0.0, 4.0)),
            ((0.0, 4.0), (0.0, 0.0)),
            ((4.0, 1.0), (4.3, 1.0)),
            ((4.3, 1.0), (4.3, 1.3)),
        ];
        let n = 360;
        let inc = std::f64::consts::TAU / n as f64;
        let mut ranges = Vec::new();
        for i in 0..n {
            let a = at.theta_rad - std::f64::consts::PI + inc * i as f64;
            let (dx, dy) = (a.cos(), a.sin());
            let mut best = f64::INFINITY;
            for &((x1, y1), (x2, y2)) in &segs {
                let (ex, ey) = (x2 - x1, y2 - y1);
                let den = dx * ey - dy * ex;
                if den.abs() < 1e-12 {
                    continue;
                }
                let (wx, wy) = (x1 - at.x_m, y1 - at.y_m);
                let t = (wx * ey - wy * ex) / den;
                let u = (wx * dy - wy * dx) / den;
                if t > 0.0 && (0.0..=1.0).contains(&u) {
                    best = best.min(t);
                }
            }
            ranges.push(best as f32);
        }
        LaserScan {
            stamp: Stamp::ZERO,
            mount: Pose2::IDENTITY,
            angle_min_rad: -std::f64::consts::PI,
            angle_increment_rad: inc,
            max_range_m: 8.0,
            status: vec![BeamStatus::Valid; n],
            ranges_m: ranges,
        }
    }

    #[test]
    fn finds_a_robot_moved_within_the_window() {
        let truth = Pose2::new(2.0, 2.2, 0.3);
        let anchor = Pose2::new(2.8, 1.6, -0.2);
        // The map as a map file keeps it: occupied cell centres, walls on
        // cell edges (the worst case: every wall off by half a cell).
        let mut r = Relocaliser::new(
            &room_cells(),
            anchor,
            RelocaliseConfig::default(),
            &MatcherConfig::default(),
        );
        let got = r.attempt(&scan_from(truth)).expect("found at once");
        assert!(got.accepted, "{got:?}");
        let d = truth.between(&got.pose);
        assert!(d.x_m.hypot(d.y_m) < 0.05, "{got:?}");
        assert!(d.theta_rad.abs() < 1f64.to_radians(), "{got:?}");
    }

    #[test]
    fn a_scan_from_elsewhere_is_not_accepted_and_the_anchor_is_kept() {
        // The robot is in the room, but the checkpoint says 3 m away from
        // where it is: outside the window, nothing fits well.
        let truth = Pose2::new(1.0, 1.0, 0.0);
        let anchor = Pose2::new(5.0, 3.0, 2.0);
        let cfg = RelocaliseConfig {
            attempts: 2,
            ..RelocaliseConfig::default()
        };
        let mut r = Relocaliser::new(&room(), anchor, cfg, &MatcherConfig::default());
        assert!(r.attempt(&scan_from(truth)).is_none(), "one more try left");
        let got = r.attempt(&scan_from(truth)).expect("out of attempts");
        assert!(!got.accepted, "{got:?}");
        assert_eq!(got.pose, anchor);
        assert_eq!(got.attempts, 2);
    }
}
