//! The typed, timestamped samples the HAL publishes and the daemon consumes.
//!
//! Owns the vocabulary shared by the drivers, the mapping core, the simulator
//! and the log replay: poses, laser scans, sonar sweeps, odometry, bumpers,
//! battery and velocity commands. Everything is in SI units (metres, radians,
//! seconds) in the robot frame (x forward, y left, angles counter-clockwise).
//! No device units ever appear here; conversion happens in each device's
//! `message` module.

use std::f64::consts::PI;
use std::time::Duration;

/// A point in time on the daemon's clock, in nanoseconds.
///
/// On the robot this is the monotonic clock since the daemon started; in a
/// simulation it is simulated time; in a log replay it is the log's own
/// timestamps (seconds since the Unix epoch fit easily: 2^63 ns is 292 years).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Stamp(pub i64);

impl Stamp {
    /// Zero on this clock.
    pub const ZERO: Stamp = Stamp(0);

    /// From seconds (rounded to the nearest nanosecond).
    pub fn from_secs_f64(secs: f64) -> Stamp {
        Stamp((secs * 1e9).round() as i64)
    }

    /// From whole microseconds.
    pub fn from_micros(us: i64) -> Stamp {
        Stamp(us.saturating_mul(1000))
    }

    /// Seconds as a float.
    pub fn as_secs_f64(self) -> f64 {
        self.0 as f64 * 1e-9
    }

    /// Nanoseconds since zero.
    pub fn as_nanos(self) -> i64 {
        self.0
    }

    /// `self + d`, saturating.
    pub fn plus(self, d: Duration) -> Stamp {
        Stamp(
            self.0
                .saturating_add(i64::try_from(d.as_nanos()).unwrap_or(i64::MAX)),
        )
    }

    /// `self - d`, saturating.
    pub fn minus(self, d: Duration) -> Stamp {
        Stamp(
            self.0
                .saturating_sub(i64::try_from(d.as_nanos()).unwrap_or(i64::MAX)),
        )
    }

    /// Time from `earlier` to `self`; zero if `earlier` is later.
    pub fn since(self, earlier: Stamp) -> Duration {
        Duration::from_nanos(u64::try_from(self.0.saturating_sub(earlier.0)).unwrap_or(0))
    }

    /// Signed seconds from `earlier` to `self`.
    pub fn secs_since(self, earlier: Stamp) -> f64 {
        (self.0.saturating_sub(earlier.0)) as f64 * 1e-9
    }
}

/// Wraps an angle into (−π, π].
pub fn wrap_angle(a: f64) -> f64 {
    if a.is_finite() && a > -PI && a <= PI {
        return a;
    }
    let mut r = a.rem_euclid(2.0 * PI);
    if r > PI {
        r -= 2.0 * PI;
    }
    r
}

/// A planar pose: position in metres, heading in radians (counter-clockwise).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Pose2 {
    /// Forward (x), metres.
    pub x_m: f64,
    /// Left (y), metres.
    pub y_m: f64,
    /// Heading, radians counter-clockwise from x.
    pub theta_rad: f64,
}

impl Pose2 {
    /// The identity pose.
    pub const IDENTITY: Pose2 = Pose2 {
        x_m: 0.0,
        y_m: 0.0,
        theta_rad: 0.0,
    };

    /// A pose from its parts.
    pub fn new(x_m: f64, y_m: f64, theta_rad: f64) -> Pose2 {
        Pose2 {
            x_m,
            y_m,
            theta_rad,
        }
    }

    /// `self ⊕ other`: `other` expressed in `self`'s frame, taken to the world.
    pub fn compose(&self, other: &Pose2) -> Pose2 {
        let (s, c) = self.theta_rad.sin_cos();
        Pose2 {
            x_m: self.x_m + c * other.x_m - s * other.y_m,
            y_m: self.y_m + s * other.x_m + c * other.y_m,
            theta_rad: wrap_angle(self.theta_rad + other.theta_rad),
        }
    }

    /// The inverse transform: `p.inverse().compose(&p)` is the identity.
    pub fn inverse(&self) -> Pose2 {
        let (s, c) = self.theta_rad.sin_cos();
        Pose2 {
            x_m: -(c * self.x_m + s * self.y_m),
            y_m: s * self.x_m - c * self.y_m,
            theta_rad: wrap_angle(-self.theta_rad),
        }
    }

    /// The pose a fraction `f` of the way from `self` to `other`: linear in
    /// x and y, along the shorter arc in θ (`f` = 0 gives `self`, 1 gives
    /// `other`; outside 0..1 it extrapolates the same way).
    pub fn lerp(&self, other: &Pose2, f: f64) -> Pose2 {
        let dth = wrap_angle(other.theta_rad - self.theta_rad);
        Pose2 {
            x_m: self.x_m + f * (other.x_m - self.x_m),
            y_m: self.y_m + f * (other.y_m - self.y_m),
            theta_rad: wrap_angle(self.theta_rad + f * dth),
        }
    }

    /// `self⁻¹ ⊕ other`: where `other` lies as seen from `self`.
    pub fn between(&self, other: &Pose2) -> Pose2 {
        self.inverse().compose(other)
    }

    /// A point given in this pose's frame, in the parent frame.
    pub fn transform_point(&self, x: f64, y: f64) -> (f64, f64) {
        let (s, c) = self.theta_rad.sin_cos();
        (self.x_m + c * x - s * y, self.y_m + s * x + c * y)
    }
}

/// What one laser beam measured.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum BeamStatus {
    /// A valid return; `range_m` is the distance.
    Valid,
    /// No return inside the measuring range (free space out to the max range).
    NoReturn,
    /// The receiver was dazzled (bright light); the range means nothing.
    Dazzled,
    /// The device flagged a measurement error; the range means nothing.
    Error,
}

/// One laser scan, beams counter-clockwise from the first (right-most) one.
#[derive(Clone, Debug, PartialEq)]
pub struct LaserScan {
    /// When the scan was measured (not when it finished arriving).
    pub stamp: Stamp,
    /// The scanner's pose in the robot frame.
    pub mount: Pose2,
    /// Angle of beam 0 in the scanner frame (x forward, counter-clockwise).
    pub angle_min_rad: f64,
    /// Angle between consecutive beams.
    pub angle_increment_rad: f64,
    /// The largest range the scanner can report as valid in its current mode.
    pub max_range_m: f32,
    /// Range per beam in metres. Meaningful only where `status` is `Valid`;
    /// for `NoReturn` it is `max_range_m`, otherwise NaN.
    pub ranges_m: Vec<f32>,
    /// What each beam measured; same length as `ranges_m`.
    pub status: Vec<BeamStatus>,
}

impl LaserScan {
    /// Angle of beam `i` in the scanner frame.
    pub fn beam_angle_rad(&self, i: usize) -> f64 {
        self.angle_min_rad + self.angle_increment_rad * i as f64
    }

    /// Number of beams.
    pub fn len(&self) -> usize {
        self.ranges_m.len()
    }

    /// True when the scan has no beams.
    pub fn is_empty(&self) -> bool {
        self.ranges_m.is_empty()
    }
}

/// Whether a sonar transducer heard an echo.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum SonarStatus {
    /// An echo at `range_m`.
    Echo,
    /// Nothing came back inside the echo window.
    NoEcho,
}

/// One sonar reading.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SonarReading {
    /// When this transducer's echo was reported.
    pub stamp: Stamp,
    /// Index of the transducer (0..16 on the Magellan Pro, Player's order).
    pub index: u8,
    /// The transducer's pose in the robot frame.
    pub mount: Pose2,
    /// Range in metres; for `NoEcho` it is the echo window's maximum range.
    pub range_m: f32,
    /// Whether an echo came back.
    pub status: SonarStatus,
}

/// The sonar readings gathered since the last sweep was published.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SonarSweep {
    /// When the newest reading arrived.
    pub stamp: Stamp,
    /// The readings, at most one per transducer.
    pub readings: Vec<SonarReading>,
}

/// Integrated wheel odometry.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Odometry {
    /// When the odometry report arrived.
    pub stamp: Stamp,
    /// Pose in the odometry frame (starts at the identity when the driver starts).
    pub pose: Pose2,
    /// Translational velocity reported by the base.
    pub v_mps: f64,
    /// Rotational velocity reported by the base (counter-clockwise positive).
    pub omega_radps: f64,
}

/// Bumper contacts: bit `i` set means bumper `i` is pressed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Bumpers {
    /// When the bumper report arrived.
    pub stamp: Stamp,
    /// Bit `i` set: bumper `i` is pressed.
    pub pressed: u16,
}

impl Bumpers {
    /// True when any bumper is pressed.
    pub fn any(&self) -> bool {
        self.pressed != 0
    }
}

/// Battery voltage and brake state from the base's system status.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct BatteryState {
    /// When the status report arrived.
    pub stamp: Stamp,
    /// Battery voltage, volts.
    pub volts: f32,
    /// True while the motors are braked (unpowered).
    pub brake_engaged: bool,
}

/// A velocity command for the base.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct VelocityCommand {
    /// Forward speed, metres per second.
    pub v_mps: f64,
    /// Turn rate, radians per second, counter-clockwise positive.
    pub omega_radps: f64,
}

impl VelocityCommand {
    /// Zero velocity.
    pub const STOP: VelocityCommand = VelocityCommand {
        v_mps: 0.0,
        omega_radps: 0.0,
    };
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lerp_runs_straight_in_position_and_along_the_shorter_arc_in_heading() {
        let a = Pose2::new(1.0, 2.0, 3.0);
        let b = Pose2::new(3.0, -2.0, -3.0);
        assert_eq!(a.lerp(&b, 0.0), a);
        let end = a.lerp(&b, 1.0);
        assert!((end.x_m - 3.0).abs() < 1e-12 && (end.y_m + 2.0).abs() < 1e-12);
        assert!((wrap_angle(end.theta_rad - b.theta_rad)).abs() < 1e-12);
        let mid = a.lerp(&b, 0.5);
        assert!((mid.x_m - 2.0).abs() < 1e-12 && mid.y_m.abs() < 1e-12);
        // From 3 rad to -3 rad the shorter way passes through π.
        assert!((mid.theta_rad.abs() - PI).abs() < 1e-9, "{}", mid.theta_rad);
    }

    #[test]
    fn wrap_angle_maps_into_half_open_interval() {
        assert!((wrap_angle(3.0 * PI) - PI).abs() < 1e-12);
        assert!((wrap_angle(-PI) - PI).abs() < 1e-12);
        assert!((wrap_angle(-0.5) + 0.5).abs() < 1e-12);
        assert!((wrap_angle(7.0) - (7.0 - 2.0 * PI)).abs() < 1e-12);
    }

    #[test]
    fn pose_inverse_composes_to_identity() {
        let p = Pose2::new(1.5, -2.0, 0.7);
        let q = p.inverse().compose(&p);
        assert!(q.x_m.abs() < 1e-12 && q.y_m.abs() < 1e-12 && q.theta_rad.abs() < 1e-12);
        let r = Pose2::new(0.3, 0.1, -0.2);
        let back = p.between(&p.compose(&r));
        assert!((back.x_m - r.x_m).abs() < 1e-12);
        assert!((back.y_m - r.y_m).abs() < 1e-12);
        assert!((back.theta_rad - r.theta_rad).abs() < 1e-12);
    }

    #[test]
    fn stamp_round_trips_seconds_to_the_microsecond() {
        let s = Stamp::from_secs_f64(1_134_864_629.901_234);
        assert_eq!((s.as_nanos() + 500) / 1000, 1_134_864_629_901_234);
    }
}
