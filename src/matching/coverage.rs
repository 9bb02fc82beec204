//! What the local map's scans observed: the region a new scan's points can
//! be compared with at all.
//!
//! The likelihood field says where the local map's scans hit something; it
//! does not say where they *looked*. A new point that falls where no scan in
//! the local map could have seen anything (beyond the range of its beams
//! that came back empty, outside its field of view) scores the likelihood
//! floor, exactly like a point that contradicts the map, although it carries
//! no information about the pose. That is not harmless: in a corridor longer
//! than the laser's range the side walls' far points are such points (the
//! earlier scans, from a little further back, ended a little nearer), and
//! every pose that moves less than the robot did puts a few more of them
//! back on the mapped walls. With nothing else constraining the pose along
//! the corridor that bias beats the motion model, scan after scan (the
//! simulator's 25 m corridor with the LMS in mm mode, 8.18 m range, came out
//! 20 % short).
//!
//! So each scan that joins the local map also leaves its view here: its
//! sensor pose and, per angular sliver between neighbouring beams, how far
//! it observed. Between two returns the sliver counts as observed out to
//! twice the largest search window behind the farther one (whether a point there
//! fits what they hit is the field's business, as before; farther back it
//! was hidden). Where a beam came back empty (or beyond the matched range)
//! the sliver is observed out to that range, and between a return and an
//! empty beam out to the return: there the view's edge is the edge of what
//! it saw, and a point is kept only a margin inside it, the search window
//! (the prediction's uncertainty), since a point nearer the edge may be
//! just beyond it at the true pose. The matcher keeps a new scan's point
//! only if some view covers it at the predicted pose, and matches the kept
//! points at every candidate pose: one set for the whole search, so which
//! points count does not itself depend on the pose being scored. With that
//! the mm-mode corridor run's error fell from 2.6 m to 0.08 m RMS.
//! This module never reads a clock and never does I/O.

use std::collections::VecDeque;
use std::f64::consts::TAU;

use super::MatcherConfig;
use crate::hal::sample::{wrap_angle, BeamStatus, LaserScan, Pose2};

/// One scan's view: where the sensor was and how far it saw per sliver.
#[derive(Clone, Debug)]
struct View {
    x_m: f64,
    y_m: f64,
    heading_rad: f64,
    /// Angle of the first beam, scanner frame, and the (positive) angle
    /// between beams.
    angle_first_rad: f64,
    increment_rad: f64,
    /// Per sliver between beams k and k + 1: how far it saw.
    reach: Vec<Reach>,
}

/// How far a view saw along one sliver, metres, in four bytes: negative
/// when the range is past a surface the local map holds (a point there may
/// be on it; such a range is always positive), rather than the edge of
/// what the view saw (never negative: a negative edge is stored as 0,
/// which covers nothing either).
#[derive(Clone, Copy, Debug)]
struct Reach(f32);

impl Reach {
    fn surface(range_m: f32) -> Reach {
        Reach(-range_m.abs())
    }

    fn edge(range_m: f32) -> Reach {
        Reach(if range_m < 0.0 { 0.0 } else { range_m })
    }

    fn range_m(self) -> f32 {
        self.0.abs()
    }

    fn is_surface(self) -> bool {
        self.0.is_sign_negative()
    }
}

impl View {
    fn covers(&self, x_m: f64, y_m: f64, margin_m: f64) -> bool {
        let (dx, dy) = (x_m - self.x_m, y_m - self.y_m);
        let bearing = wrap_angle(dy.atan2(dx) - self.heading_rad);
        let u = (bearing - self.angle_first_rad).rem_euclid(TAU) / self.increment_rad;
        let k = u.floor();
        let Some(reach) = (k >= 0.0).then(|| self.reach.get(k as usize)).flatten() else {
            return false;
        };
        let r = f64::from(reach.range_m());
        let r = if reach.is_surface() { r } else { r - margin_m };
        r > 0.0 && dx * dx + dy * dy <= r * r
    }
}

/// The views of the scans in the local map, newest last.
#[derive(Clone, Debug)]
pub struct Coverage {
    views: VecDeque<View>,
    capacity: usize,
}

impl Coverage {
    /// Views of the `capacity` most recent scans (the local map's N).
    pub fn new(capacity: usize) -> Coverage {
        Coverage {
            views: VecDeque::with_capacity(capacity.max(1) + 1),
            capacity: capacity.max(1),
        }
    }

    pub fn len(&self) -> usize {
        self.views.len()
    }

    pub fn is_empty(&self) -> bool {
        self.views.is_empty()
    }

    /// Adds the view of `scan` taken at robot pose `pose`, dropping the
    /// oldest when full. Valid beams in the matched range count as returns.
    /// Between two returns the view reaches twice the largest search window
    /// past the farther one: a point there at the prediction may be on what
    /// they hit, off by the errors of the view's pose and of the prediction,
    /// up to a window each (the field judges it); farther, it is something
    /// that was hidden. Between a return and a beam that saw
    /// nothing it reaches the return (the surface ended there, or went on
    /// unseen), between two empty beams their range: edges of what was
    /// seen, which [`Coverage::covers`] keeps a margin inside.
    pub fn push(&mut self, scan: &LaserScan, pose: &Pose2, cfg: &MatcherConfig) {
        // Per beam: observed free out to this range, and whether it ended
        // on a return that the local map holds.
        let device_max = f64::from(scan.max_range_m).min(cfg.max_range_m);
        let beams: Vec<(f64, bool)> = scan
            .ranges_m
            .iter()
            .zip(&scan.status)
            .map(|(&r, &st)| {
                let r = f64::from(r);
                match st {
                    BeamStatus::Valid if r.is_finite() && r > cfg.max_range_m => {
                        (cfg.max_range_m, false)
                    }
                    BeamStatus::Valid if r.is_finite() && r >= cfg.min_range_m => (r, true),
                    BeamStatus::NoReturn => (device_max, false),
                    _ => (0.0, false),
                }
            })
            .collect();
        let edge = |r: f64| Reach::edge(r as f32);
        let mut reach: Vec<Reach> = beams
            .windows(2)
            .map(|w| match (w[0], w[1]) {
                ((a, true), (b, true)) => {
                    Reach::surface((a.max(b) + 2.0 * cfg.window_max_xy_m) as f32)
                }
                ((a, true), _) | (_, (a, true)) => edge(a),
                ((a, false), (b, false)) => edge(a.min(b)),
            })
            .collect();
        let sensor = pose.compose(&scan.mount);
        let mut first = scan.angle_min_rad;
        let mut inc = scan.angle_increment_rad;
        if inc < 0.0 {
            first += inc * (scan.len().saturating_sub(1)) as f64;
            inc = -inc;
            reach.reverse();
        }
        if inc <= 0.0 || !inc.is_finite() {
            reach.clear();
        }
        if self.views.len() >= self.capacity {
            self.views.pop_front();
        }
        self.views.push_back(View {
            x_m: sensor.x_m,
            y_m: sensor.y_m,
            heading_rad: sensor.theta_rad,
            angle_first_rad: first,
            increment_rad: inc,
            reach,
        });
    }

    /// Adds a view that saw everything within `radius_m` of (x, y): a map
    /// loaded from a checkpoint, whose points may be compared anywhere
    /// near where it was made.
    pub fn push_disc(&mut self, x_m: f64, y_m: f64, radius_m: f64) {
        const SLIVERS: usize = 360;
        if self.views.len() >= self.capacity {
            self.views.pop_front();
        }
        self.views.push_back(View {
            x_m,
            y_m,
            heading_rad: 0.0,
            angle_first_rad: -std::f64::consts::PI,
            increment_rad: TAU / SLIVERS as f64,
            reach: vec![Reach::surface(radius_m as f32); SLIVERS],
        });
    }

    /// Whether some view saw world point (x, y), `margin_m` (the
    /// prediction's uncertainty) inside the edge of what it saw: a point
    /// nearer the edge than that may be just outside, where nothing was
    /// seen. Newest first, as the newest usually does.
    pub fn covers(&self, x_m: f64, y_m: f64, margin_m: f64) -> bool {
        self.views
            .iter()
            .rev()
            .any(|v| v.covers(x_m, y_m, margin_m))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hal::sample::Stamp;

    /// A 180° scan at 1° of `n` beams, all `status` at `range`.
    fn scan(range: f32, status: BeamStatus) -> LaserScan {
        let n = 181;
        LaserScan {
            stamp: Stamp::ZERO,
            mount: Pose2::IDENTITY,
            angle_min_rad: -std::f64::consts::FRAC_PI_2,
            angle_increment_rad: 1f64.to_radians(),
            max_range_m: 8.0,
            ranges_m: vec![range; n],
            status: vec![status; n],
        }
    }

    #[test]
    fn empty_beams_cover_out_to_their_range_and_returns_beyond() {
        let cfg = MatcherConfig::default();
        let mut c = Coverage::new(2);
        c.push(&scan(8.0, BeamStatus::NoReturn), &Pose2::IDENTITY, &cfg);
        assert!(c.covers(7.9, 0.0, 0.0) && c.covers(0.2, 7.85, 0.0));
        assert!(!c.covers(8.1, 0.0, 0.0), "beyond the range");
        assert!(!c.covers(-1.0, 0.0, 0.0), "behind the scanner");
        c.push(
            &scan(3.0, BeamStatus::Valid),
            &Pose2::new(10.0, 0.0, 0.0),
            &cfg,
        );
        assert!(c.covers(14.5, 1.0, 0.0), "just behind a return");
        assert!(!c.covers(20.0, 1.0, 0.0), "hidden by the return");
        assert!(c.covers(7.9, 0.0, 0.0), "the older view still counts");
        assert!(!c.covers(7.9, 0.0, 0.3), "too near the edge of what it saw");
        c.push(&scan(f32::NAN, BeamStatus::Error), &Pose2::IDENTITY, &cfg);
        assert!(!c.covers(7.9, 0.0, 0.0), "dropped with the oldest scan");
    }

    #[test]
    fn a_return_next_to_an_empty_beam_covers_only_to_its_range() {
        let mut s = scan(8.0, BeamStatus::NoReturn);
        s.ranges_m[90] = 5.0;
        s.status[90] = BeamStatus::Valid;
        let cfg = MatcherConfig::default();
        let mut c = Coverage::new(1);
        c.push(&s, &Pose2::IDENTITY, &cfg);
        let a = 0.5f64.to_radians();
        assert!(c.covers(4.95 * a.cos(), 4.95 * a.sin(), 0.0));
        assert!(!c.covers(5.1 * a.cos(), 5.1 * a.sin(), 0.0));
    }

    #[test]
    fn behind_returns_the_view_reaches_the_largest_window() {
        // A post at 3 m in front of a wall at 6 m.
        let mut s = scan(6.0, BeamStatus::Valid);
        s.ranges_m[91] = 3.0;
        let cfg = MatcherConfig::default();
        let mut c = Coverage::new(1);
        c.push(&s, &Pose2::IDENTITY, &cfg);
        let b = 1.5f64.to_radians();
        let r = 6.0 + 2.0 * cfg.window_max_xy_m;
        assert!(c.covers((r - 0.1) * b.cos(), (r - 0.1) * b.sin(), 0.3));
        assert!(!c.covers((r + 0.1) * b.cos(), (r + 0.1) * b.sin(), 0.3));
    }
}
