//! What the controller knows about its surroundings: the newest laser scan and
//! sonar readings as bearings and distances from the robot's centre.
//!
//! Owns the geometry from sensor frames to the robot frame and the two ways a
//! sonar echo is used (`docs/model.md`, "Fuzzy wall follower": d_R and d_F are the
//! minimum range of laser and sonar in a sector; avoidance trusts sonar first
//! because its cone covers more). It must never do I/O, keep history, or read
//! a clock: the caller passes `now`.

use std::f64::consts::PI;
use std::time::Duration;

use fusemap_hal::sample::{BeamStatus, LaserScan, SonarReading, Stamp};

/// Half the opening of a Magellan Pro sonar's beam (30° cone, `docs/model.md`).
pub const SONAR_HALF_CONE_RAD: f64 = 15.0 * PI / 180.0;

/// How many directions one sonar echo is spread over across its cone for
/// avoidance (every 5° across 30°).
const SONAR_CONE_SAMPLES: usize = 7;

/// Where something was seen, from the robot's centre.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Polar {
    /// Bearing in the robot frame, counter-clockwise from ahead, in (−π, π].
    pub bearing_rad: f64,
    /// Distance from the robot's centre.
    pub range_m: f64,
}

impl Polar {
    fn from_xy(x_m: f64, y_m: f64) -> Polar {
        Polar {
            bearing_rad: y_m.atan2(x_m),
            range_m: x_m.hypot(y_m),
        }
    }
}

/// The newest ranges, rebuilt every control step.
#[derive(Clone, Debug, Default)]
pub struct RangeView {
    /// Laser returns (valid beams, and no-return beams at the maximum range:
    /// nothing is nearer along them).
    pub laser: Vec<Polar>,
    /// Each fresh sonar echo placed on its transducer's axis: what d_R and d_F
    /// use, so a wide cone does not claim a wall 30° off to be ahead.
    pub sonar_axis: Vec<Polar>,
    /// Each fresh sonar echo spread across its whole cone at its range: what
    /// avoidance uses, since the echo may come from anywhere in the cone.
    pub sonar_cone: Vec<Polar>,
}

impl RangeView {
    /// Refills the view from the newest data. Sonar readings older than
    /// `sonar_max_age` at `now` are left out; so are meaningless laser beams.
    pub fn fill(
        &mut self,
        laser: Option<&LaserScan>,
        sonar: &[SonarReading],
        now: Stamp,
        sonar_max_age: Duration,
    ) {
        self.laser.clear();
        self.sonar_axis.clear();
        self.sonar_cone.clear();
        if let Some(scan) = laser {
            let max = f64::from(scan.max_range_m);
            for (i, (&r, &status)) in scan.ranges_m.iter().zip(&scan.status).enumerate() {
                let range = match status {
                    BeamStatus::Valid => f64::from(r),
                    BeamStatus::NoReturn => max,
                    BeamStatus::Dazzled | BeamStatus::Error => continue,
                };
                if !range.is_finite() || range < 0.0 {
                    continue;
                }
                let a = scan.beam_angle_rad(i);
                let (x, y) = scan.mount.transform_point(range * a.cos(), range * a.sin());
                self.laser.push(Polar::from_xy(x, y));
            }
        }
        for s in sonar {
            let r = f64::from(s.range_m);
            if !r.is_finite() || r < 0.0 || now.since(s.stamp) > sonar_max_age {
                continue;
            }
            // NoEcho readings carry the window's maximum: free up to there,
            // which is what a minimum over the sector wants.
            let m = &s.mount;
            let (x, y) = m.transform_point(r, 0.0);
            self.sonar_axis.push(Polar::from_xy(x, y));
            for k in 0..SONAR_CONE_SAMPLES {
                let off = -SONAR_HALF_CONE_RAD
                    + 2.0 * SONAR_HALF_CONE_RAD * k as f64 / (SONAR_CONE_SAMPLES - 1) as f64;
                let (x, y) = m.transform_point(r * off.cos(), r * off.sin());
                self.sonar_cone.push(Polar::from_xy(x, y));
            }
        }
    }

    /// The minimum range of laser and sonar (on axis) with a bearing inside
    /// `[lo_rad, hi_rad]`: the paper's d_R and d_F. The bounds are widened
    /// by a nanoradian so a beam exactly on an edge (−20° of a 1° scan) does
    /// not drop out on rounding.
    pub fn sector_min(&self, lo_rad: f64, hi_rad: f64) -> Option<f64> {
        const EDGE_RAD: f64 = 1e-9;
        self.laser
            .iter()
            .chain(&self.sonar_axis)
            .filter(|p| p.bearing_rad >= lo_rad - EDGE_RAD && p.bearing_rad <= hi_rad + EDGE_RAD)
            .map(|p| p.range_m)
            .min_by(f64::total_cmp)
    }

    /// The points a local planner must keep clear of: every laser return,
    /// and the cone of each sonar echo the laser does not explain (nearer
    /// by `unexplained_m` than every laser return within the cone's
    /// bearings: glass, a table below the laser's plane). An echo the laser
    /// explains adds nothing: the laser already placed that obstacle to
    /// half a degree, where the cone would smear it over 30° and close
    /// every door the robot fits through (the selective rule of docs/model.md,
    /// Eq. 8, applied to avoidance). Appends to `out`.
    pub fn obstacles(&self, unexplained_m: f64, out: &mut Vec<Polar>) {
        out.extend_from_slice(&self.laser);
        for (k, axis) in self.sonar_axis.iter().enumerate() {
            let Some(cone) = self
                .sonar_cone
                .get(k * SONAR_CONE_SAMPLES..(k + 1) * SONAR_CONE_SAMPLES)
            else {
                continue;
            };
            let (lo, hi) = cone
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
                    (lo.min(p.bearing_rad), hi.max(p.bearing_rad))
                });
            // A cone across the back (bearings wrapping at ±π) is tested
            // on both sides of the wrap.
            let wraps = hi - lo > PI;
            let inside = |b: f64| {
                if wraps {
                    b >= hi || b <= lo
                } else {
                    b >= lo && b <= hi
                }
            };
            let laser_min = self
                .laser
                .iter()
                .filter(|p| inside(p.bearing_rad))
                .map(|p| p.range_m)
                .fold(f64::INFINITY, f64::min);
            if axis.range_m + unexplained_m < laser_min {
                out.extend_from_slice(cone);
            }
        }
    }

    /// The nearest thing all around (laser, and sonar across its cone).
    pub fn nearest(&self) -> Option<Polar> {
        self.laser
            .iter()
            .chain(&self.sonar_cone)
            .copied()
            .min_by(|a, b| a.range_m.total_cmp(&b.range_m))
    }

    /// The nearest thing (laser, sonar across its cone) with `|bearing| <=
    /// half_width_rad` around `centre_rad`.
    pub fn nearest_within(&self, centre_rad: f64, half_width_rad: f64) -> Option<Polar> {
        self.laser
            .iter()
            .chain(&self.sonar_cone)
            .filter(|p| {
                fusemap_hal::sample::wrap_angle(p.bearing_rad - centre_rad).abs() <= half_width_rad
            })
            .copied()
            .min_by(|a, b| a.range_m.total_cmp(&b.range_m))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fusemap_hal::sample::{Pose2, SonarStatus};

    fn scan(mount: Pose2, ranges: Vec<f32>, status: Vec<BeamStatus>) -> LaserScan {
        let n = ranges.len();
        LaserScan {
            stamp: Stamp::ZERO,
            mount,
            angle_min_rad: -PI / 2.0,
            angle_increment_rad: PI / (n - 1) as f64,
            max_range_m: 8.0,
            ranges_m: ranges,
            status,
        }
    }

    #[test]
    fn laser_beams_are_moved_to_the_robot_centre_and_bad_beams_dropped() {
        // Three beams: right, ahead, left, scanner 0.1 m ahead of the centre.
        let s = scan(
            Pose2::new(0.1, 0.0, 0.0),
            vec![1.0, 2.0, f32::NAN],
            vec![BeamStatus::Valid, BeamStatus::Valid, BeamStatus::Dazzled],
        );
        let mut v = RangeView::default();
        v.fill(Some(&s), &[], Stamp::ZERO, Duration::from_secs(1));
        assert_eq!(v.laser.len(), 2);
        assert!((v.laser[0].range_m - 1.0f64.hypot(0.1)).abs() < 1e-9);
        assert!((v.laser[0].bearing_rad - (-1.0f64).atan2(0.1)).abs() < 1e-9);
        assert!((v.laser[1].range_m - 2.1).abs() < 1e-9);
        assert!(v.laser[1].bearing_rad.abs() < 1e-9);
    }

    #[test]
    fn sonar_counts_on_axis_for_sectors_and_across_its_cone_for_avoidance() {
        // A sonar at the right side of the ring, looking right, echo at 0.6 m.
        let reading = SonarReading {
            stamp: Stamp::from_secs_f64(1.0),
            index: 15,
            mount: Pose2::new(0.0, -0.2, -PI / 2.0),
            range_m: 0.6,
            status: SonarStatus::Echo,
        };
        let mut v = RangeView::default();
        let now = Stamp::from_secs_f64(1.1);
        v.fill(None, &[reading], now, Duration::from_millis(500));
        let d_r = v.sector_min(-90f64.to_radians(), -70f64.to_radians());
        assert!((d_r.expect("on axis") - 0.8).abs() < 1e-6);
        // On axis it is not at −80° from the centre, across the cone it is.
        assert_eq!(v.sector_min(-82f64.to_radians(), -78f64.to_radians()), None);
        let near = v.nearest_within(-80f64.to_radians(), 2f64.to_radians());
        assert!(near.is_some());
        assert!(v.nearest().expect("cone").range_m < 0.8 + 1e-9);
        // The same reading, too old, is left out.
        v.fill(
            None,
            &[reading],
            Stamp::from_secs_f64(2.0),
            Duration::from_millis(500),
        );
        assert!(v.nearest().is_none());
    }
}
