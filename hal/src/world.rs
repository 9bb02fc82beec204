//! What the mock devices measure: a world the simulator can ray-cast.
//!
//! Owns the [`RangeWorld`] seam between the mocks and whatever world model
//! feeds them (the daemon's simulator implements it with materials and
//! sonar physics), plus [`WallWorld`], a plain set of segments that is enough
//! for the HAL's own tests. Never does I/O.

use crate::sample::Pose2;

/// Ranges as the sensors would see them, from poses in the world frame.
pub trait RangeWorld: Send + Sync {
    /// The echo a sonar at `sensor` (pointing along its heading) hears inside
    /// a cone of `half_angle_rad`; `None` if nothing within `max_range_m`.
    fn sonar_range_m(&self, sensor: &Pose2, half_angle_rad: f64, max_range_m: f64) -> Option<f64>;

    /// What a laser beam from `origin` at world angle `angle_rad` hits;
    /// `None` if nothing within `max_range_m`.
    fn laser_range_m(&self, origin: (f64, f64), angle_rad: f64, max_range_m: f64) -> Option<f64>;

    /// Whether a round robot of `radius_m` may move its centre from `from`
    /// to `to`: false when that would push it into something (a base
    /// against a wall stops, it does not pass through). Moving out of a
    /// contact is always allowed. The default, for worlds without solid
    /// things: always.
    fn can_move(&self, _from: (f64, f64), _to: (f64, f64), _radius_m: f64) -> bool {
        true
    }
}

/// Where a simulated robot really is: the base mock knows, the laser mock
/// asks (so both sensors see the world from the same true pose).
pub trait PoseSource: Send + Sync {
    /// The robot's pose in the world frame now.
    fn true_pose(&self) -> Pose2;
}

/// A robot that never moves.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct FixedPose(pub Pose2);

impl PoseSource for FixedPose {
    fn true_pose(&self) -> Pose2 {
        self.0
    }
}

/// A line segment with what sees it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Segment {
    /// One end, world frame, metres.
    pub a: (f64, f64),
    /// The other end.
    pub b: (f64, f64),
    /// The laser sees it (false for glass).
    pub laser_visible: bool,
    /// The sonar hears it (false for thin rails or open mesh).
    pub sonar_visible: bool,
}

impl Segment {
    /// A wall: seen by both sensors.
    pub fn wall(a: (f64, f64), b: (f64, f64)) -> Segment {
        Segment {
            a,
            b,
            laser_visible: true,
            sonar_visible: true,
        }
    }
}

/// Distance along the ray `origin + t·(cos, sin)` to the segment, if hit.
pub fn ray_segment(origin: (f64, f64), angle_rad: f64, s: &Segment) -> Option<f64> {
    ray_hit(origin, (angle_rad.cos(), angle_rad.sin()), s.a, s.b)
}

/// Distance `t ≥ 0` along the ray `origin + t·dir` (`dir` a unit vector)
/// to the segment from `a` to `b`, ends included; `None` when the ray runs
/// parallel to it or misses. The one ray–segment test of the project: the
/// mock devices' world, the simulator's sensors and the tests' worlds use it.
pub fn ray_hit(origin: (f64, f64), dir: (f64, f64), a: (f64, f64), b: (f64, f64)) -> Option<f64> {
    let (t, u) = line_crossing(origin, dir, a, b)?;
    (t >= 0.0 && (0.0..=1.0).contains(&u)).then_some(t)
}

/// Where the line `origin + t·dir` meets the line `a + u·(b − a)`, as
/// `(t, u)`; `None` when the two run parallel. The arithmetic under
/// [`ray_hit`], for callers with other bounds on `t` and `u`.
pub fn line_crossing(
    origin: (f64, f64),
    dir: (f64, f64),
    a: (f64, f64),
    b: (f64, f64),
) -> Option<(f64, f64)> {
    let (dx, dy) = dir;
    let (ex, ey) = (b.0 - a.0, b.1 - a.1);
    let denom = dx * ey - dy * ex;
    if denom.abs() < 1e-12 {
        return None;
    }
    let (wx, wy) = (a.0 - origin.0, a.1 - origin.1);
    let t = (wx * ey - wy * ex) / denom;
    let u = (wx * dy - wy * dx) / denom;
    Some((t, u))
}

/// A world of segments, no sonar physics beyond the nearest echo in the cone.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct WallWorld {
    /// The segments, in no particular order.
    pub segments: Vec<Segment>,
}

impl WallWorld {
    /// An empty axis-aligned room of `w × h` metres centred on the origin.
    pub fn room(w: f64, h: f64) -> WallWorld {
        let (x, y) = (w / 2.0, h / 2.0);
        WallWorld {
            segments: vec![
                Segment::wall((-x, -y), (x, -y)),
                Segment::wall((x, -y), (x, y)),
                Segment::wall((x, y), (-x, y)),
                Segment::wall((-x, y), (-x, -y)),
            ],
        }
    }

    /// The mocks' default: a 10 m × 8 m room with a pillar off-centre.
    pub fn default_room() -> WallWorld {
        let mut w = WallWorld::room(10.0, 8.0);
        let (cx, cy, r) = (2.5, 1.5, 0.25);
        let corners = [
            (cx - r, cy - r),
            (cx + r, cy - r),
            (cx + r, cy + r),
            (cx - r, cy + r),
        ];
        for i in 0..4 {
            w.segments
                .push(Segment::wall(corners[i], corners[(i + 1) % 4]));
        }
        w
    }

    fn cast(&self, origin: (f64, f64), angle: f64, max: f64, sonar: bool) -> Option<f64> {
        self.segments
            .iter()
            .filter(|s| {
                if sonar {
                    s.sonar_visible
                } else {
                    s.laser_visible
                }
            })
            .filter_map(|s| ray_segment(origin, angle, s))
            .filter(|&t| t <= max)
            .min_by(f64::total_cmp)
    }
}

impl RangeWorld for WallWorld {
    fn sonar_range_m(&self, sensor: &Pose2, half_angle_rad: f64, max_range_m: f64) -> Option<f64> {
        // The nearest echo anywhere in the cone, sampled every ~1°.
        let n = ((2.0 * half_angle_rad).to_degrees().ceil() as usize).max(1);
        (0..=n)
            .filter_map(|i| {
                let a =
                    sensor.theta_rad - half_angle_rad + 2.0 * half_angle_rad * i as f64 / n as f64;
                self.cast((sensor.x_m, sensor.y_m), a, max_range_m, true)
            })
            .min_by(f64::total_cmp)
    }

    fn laser_range_m(&self, origin: (f64, f64), angle_rad: f64, max_range_m: f64) -> Option<f64> {
        self.cast(origin, angle_rad, max_range_m, false)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rays_hit_the_nearest_wall_and_sonar_sees_the_cone() {
        let w = WallWorld::room(10.0, 8.0);
        let r = w.laser_range_m((0.0, 0.0), 0.0, 30.0).expect("hit");
        assert!((r - 5.0).abs() < 1e-9);
        assert_eq!(w.laser_range_m((0.0, 0.0), 0.0, 4.0), None);
        // A sonar 1 m from a wall, turned 10° away, still hears it (15° cone).
        let s = Pose2::new(4.0, 0.0, 10f64.to_radians());
        let r = w.sonar_range_m(&s, 15f64.to_radians(), 5.0).expect("echo");
        assert!(r < 1.02 && r > 0.99, "{r}");
    }

    #[test]
    fn glass_is_invisible_to_the_laser_only() {
        let mut w = WallWorld::room(10.0, 8.0);
        w.segments.push(Segment {
            a: (1.0, -1.0),
            b: (1.0, 1.0),
            laser_visible: false,
            sonar_visible: true,
        });
        assert!((w.laser_range_m((0.0, 0.0), 0.0, 30.0).expect("wall") - 5.0).abs() < 1e-9);
        let s = Pose2::new(0.0, 0.0, 0.0);
        assert!((w.sonar_range_m(&s, 0.2, 5.0).expect("glass") - 1.0).abs() < 1e-3);
    }
}
