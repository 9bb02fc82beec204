//! Sensor physics and collisions in a [`World`]: what the mock laser and the
//! mock sonars measure, and whether the robot touches anything.
//!
//! Owns [`SimWorld`], the daemon's implementation of the HAL's
//! [`RangeWorld`] seam (`docs/model.md` "Sensor model"; the paper's sections III.A
//! and IV). The laser's beam stops at walls and people only: glass and low
//! obstacles are invisible to it. A sonar listens across a cone for the
//! nearest echo from walls, glass, low obstacles and people, with specular
//! reflection: a ray meeting a flat surface further than the critical angle
//! from its normal glances off and never comes back, so a sonar looking
//! along a wall reads long or hears nothing (the paper's problem). Ranges
//! carry Gaussian noise (σ_r = 0.01 + 0.015·r for the sonar) from a seeded
//! generator, so a run with the same seed and the same call order repeats.
//! People move with the injected clock, so simulated time moves them. It
//! never does I/O, never sleeps, and never advances the clock.

use std::sync::{Arc, Mutex};

use serde::Deserialize;

use super::world::{closest_point_on_segment, point_segment_distance_m, Material, World};
use crate::hal::clock::Clock;
use crate::hal::rng::Rng;
use crate::hal::sample::{wrap_angle, Pose2};
use crate::hal::world::RangeWorld;

/// The farthest [`SimWorld::distance_to_wall_on_side_m`] reports.
pub const SIDE_WALL_MAX_M: f64 = 3.0;

/// How the simulated sensors behave. All fields have the defaults of the
/// Magellan Pro's Polaroid sonars and the SICK LMS 291.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimConfig {
    /// Seed of the range noise.
    pub seed: u64,
    /// Standard deviation of the laser's range noise (the LMS 291's
    /// statistical error is about 1 cm).
    pub laser_sigma_m: f64,
    /// The laser sees nothing beyond this (also capped by the caller's).
    pub laser_max_range_m: f64,
    /// Half-angle of each sonar cone. `None`: the caller's (the mock base
    /// passes its own, 15° for the Magellan's 30° beam).
    pub sonar_half_angle_deg: Option<f64>,
    /// A sonar ray meeting a surface further than this from the surface's
    /// normal reflects away and gives no echo.
    pub sonar_critical_angle_deg: f64,
    /// Sonar range noise σ_r = base + per_m · r (`docs/model.md`: 0.01 + 0.015·r).
    pub sonar_sigma_base_m: f64,
    pub sonar_sigma_per_m: f64,
    /// The sonar hears nothing beyond this (also capped by the caller's).
    pub sonar_max_range_m: f64,
    /// Rays per degree of cone when searching it for the nearest echo.
    pub sonar_rays_per_deg: f64,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            seed: 1,
            laser_sigma_m: 0.01,
            laser_max_range_m: 80.0,
            sonar_half_angle_deg: None,
            sonar_critical_angle_deg: 60.0,
            sonar_sigma_base_m: 0.01,
            sonar_sigma_per_m: 0.015,
            sonar_max_range_m: 10.0,
            sonar_rays_per_deg: 1.0,
        }
    }
}

/// A [`SimConfig`] value out of range.
#[derive(Clone, Debug, PartialEq)]
pub struct SimConfigError {
    /// The field (`sonar_critical_angle_deg`).
    pub key: &'static str,
    pub message: String,
}

impl std::fmt::Display for SimConfigError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "simulator config: key `{}`: {}", self.key, self.message)
    }
}

impl std::error::Error for SimConfigError {}

impl SimConfig {
    /// Checks every field's range; the error names the field.
    pub fn validate(&self) -> Result<(), SimConfigError> {
        let check = |key: &'static str, v: f64, lo: f64, hi: f64, what: &str| {
            if v.is_finite() && v >= lo && v <= hi {
                Ok(())
            } else {
                Err(SimConfigError {
                    key,
                    message: format!("expected {what} in [{lo}, {hi}], got {v}"),
                })
            }
        };
        check("laser_sigma_m", self.laser_sigma_m, 0.0, 1.0, "metres")?;
        check(
            "laser_max_range_m",
            self.laser_max_range_m,
            0.1,
            1000.0,
            "metres",
        )?;
        if let Some(h) = self.sonar_half_angle_deg {
            check("sonar_half_angle_deg", h, 0.1, 60.0, "degrees")?;
        }
        check(
            "sonar_critical_angle_deg",
            self.sonar_critical_angle_deg,
            0.0,
            90.0,
            "degrees",
        )?;
        check(
            "sonar_sigma_base_m",
            self.sonar_sigma_base_m,
            0.0,
            1.0,
            "metres",
        )?;
        check(
            "sonar_sigma_per_m",
            self.sonar_sigma_per_m,
            0.0,
            1.0,
            "metres per metre",
        )?;
        check(
            "sonar_max_range_m",
            self.sonar_max_range_m,
            0.1,
            100.0,
            "metres",
        )?;
        check(
            "sonar_rays_per_deg",
            self.sonar_rays_per_deg,
            0.1,
            20.0,
            "rays per degree",
        )?;
        Ok(())
    }
}

/// Which side of the robot.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Side {
    Left,
    Right,
}

/// What a ray met first.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Hit {
    range_m: f64,
    /// Angle between the ray and the surface normal, radians in [0, π/2];
    /// `None` for people (clothes scatter sound: no specular loss).
    incidence_rad: Option<f64>,
}

/// A person walking towards the robot stops when the gap between them
/// (edge to edge, along the walk) is this, and waits until the robot is
/// out of the way: people step aside or wait for a slow robot; walking
/// into one is not what they do.
pub const PERSON_KEEPS_M: f64 = 0.5;

/// How a person's walk has gone so far.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Walk {
    /// Distance along the out-and-back walk at `at_s`.
    walked_m: f64,
    at_s: f64,
    /// Waiting for the robot ahead.
    paused: bool,
}

/// A [`World`] with sensor physics, a clock for its people, and noise.
pub struct SimWorld {
    world: World,
    cfg: SimConfig,
    clock: Arc<dyn Clock>,
    rng: Mutex<Rng>,
    walks: Mutex<Vec<Walk>>,
}

impl std::fmt::Debug for SimWorld {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimWorld")
            .field("world", &self.world.name())
            .field("cfg", &self.cfg)
            .finish_non_exhaustive()
    }
}

impl SimWorld {
    /// The world measured with `cfg`'s physics; people walk on `clock`'s time.
    pub fn new(
        world: World,
        cfg: SimConfig,
        clock: Arc<dyn Clock>,
    ) -> Result<SimWorld, SimConfigError> {
        cfg.validate()?;
        let rng = Mutex::new(Rng::new(cfg.seed));
        let walks = Mutex::new(
            world
                .people()
                .iter()
                .map(|p| Walk {
                    walked_m: p.start_offset_m,
                    at_s: 0.0,
                    paused: false,
                })
                .collect(),
        );
        Ok(SimWorld {
            world,
            cfg,
            clock,
            rng,
            walks,
        })
    }

    pub fn world(&self) -> &World {
        &self.world
    }

    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }

    /// The clock's time in seconds: what the people's walks are measured in.
    pub fn now_s(&self) -> f64 {
        self.clock.now().as_secs_f64()
    }

    /// Each person's centre and radius at time `t_s`: `(x_m, y_m, radius_m)`.
    /// People walk on from where [`update_people`](Self::update_people)
    /// last left them (paused ones stand); without updates they walk their
    /// paths without a pause.
    pub fn people_at(&self, t_s: f64) -> Vec<(f64, f64, f64)> {
        let walks = self.walks.lock().unwrap_or_else(|e| e.into_inner());
        self.world
            .people()
            .iter()
            .zip(walks.iter())
            .map(|(p, w)| {
                // A time before the last update (or NaN) sees the person
                // where the update left them.
                let walked = if !w.paused && t_s > w.at_s {
                    w.walked_m + p.speed_mps * (t_s - w.at_s)
                } else {
                    w.walked_m
                };
                let ((x, y), _) = p.walked_to(walked);
                (x, y, p.radius_m)
            })
            .collect()
    }

    /// Moves the people on to `t_s` and decides who waits: a person with
    /// the robot (a disc of `robot_radius_m` at `robot`) ahead in their
    /// lane, nearer than [`PERSON_KEEPS_M`] edge to edge, stops until it is
    /// not. The simulator's observer calls this every sample with the true
    /// pose; the sensors then see the people where this left them.
    pub fn update_people(&self, t_s: f64, robot: (f64, f64), robot_radius_m: f64) {
        let mut walks = self.walks.lock().unwrap_or_else(|e| e.into_inner());
        for (p, w) in self.world.people().iter().zip(walks.iter_mut()) {
            if t_s > w.at_s {
                if !w.paused {
                    w.walked_m += p.speed_mps * (t_s - w.at_s);
                }
                w.at_s = t_s;
            }
            let ((x, y), (dx, dy)) = p.walked_to(w.walked_m);
            let (rx, ry) = (robot.0 - x, robot.1 - y);
            let along = rx * dx + ry * dy;
            let across = (rx * dy - ry * dx).abs();
            let reach = p.radius_m + robot_radius_m;
            w.paused = along > 0.0 && along < reach + PERSON_KEEPS_M && across < reach + 0.1;
        }
    }

    /// How many people are waiting for the robot now.
    pub fn people_waiting(&self) -> usize {
        let walks = self.walks.lock().unwrap_or_else(|e| e.into_inner());
        walks.iter().filter(|w| w.paused).count()
    }

    fn gaussian(&self) -> f64 {
        // A poisoned lock only means another thread panicked mid-draw; the
        // generator's state is still a valid state.
        let mut rng = self.rng.lock().unwrap_or_else(|e| e.into_inner());
        rng.gaussian()
    }

    /// The first thing a ray meets: surfaces whose material passes `sees`,
    /// and the people at `t_s`.
    fn cast(
        &self,
        origin: (f64, f64),
        angle_rad: f64,
        max_range_m: f64,
        sees: fn(Material) -> bool,
        people: &[(f64, f64, f64)],
    ) -> Option<Hit> {
        let d = (angle_rad.cos(), angle_rad.sin());
        let mut best: Option<Hit> = None;
        let mut keep = |h: Hit| {
            if h.range_m <= max_range_m && best.is_none_or(|b| h.range_m < b.range_m) {
                best = Some(h);
            }
        };
        for s in self.world.surfaces().iter().filter(|s| sees(s.material)) {
            if let Some(h) = ray_segment_hit(origin, d, s.a_m, s.b_m) {
                keep(h);
            }
        }
        for &(cx, cy, r) in people {
            if let Some(t) = ray_circle(origin, d, (cx, cy), r) {
                keep(Hit {
                    range_m: t,
                    incidence_rad: None,
                });
            }
        }
        best
    }

    /// The laser's range without noise (ground truth).
    pub fn laser_true_range_m(
        &self,
        origin: (f64, f64),
        angle_rad: f64,
        max_range_m: f64,
    ) -> Option<f64> {
        let max = max_range_m.min(self.cfg.laser_max_range_m);
        let people = self.people_at(self.now_s());
        self.cast(origin, angle_rad, max, Material::laser_visible, &people)
            .map(|h| h.range_m)
    }

    /// The sonar's nearest echo without noise: the cone is searched ray by
    /// ray (at the centres of equal sub-angles, so the rim, where the beam
    /// has no energy, is never a ray); a ray echoes from the first thing it
    /// meets unless that is a surface beyond the critical angle.
    pub fn sonar_true_range_m(
        &self,
        sensor: &Pose2,
        half_angle_rad: f64,
        max_range_m: f64,
    ) -> Option<f64> {
        let half = self
            .cfg
            .sonar_half_angle_deg
            .map_or(half_angle_rad, f64::to_radians)
            .max(0.0);
        let max = max_range_m.min(self.cfg.sonar_max_range_m);
        let critical = self.cfg.sonar_critical_angle_deg.to_radians();
        let n = ((2.0 * half.to_degrees() * self.cfg.sonar_rays_per_deg).ceil() as usize).max(1);
        let people = self.people_at(self.now_s());
        let origin = (sensor.x_m, sensor.y_m);
        (0..n)
            .filter_map(|i| {
                let a = sensor.theta_rad - half + 2.0 * half * (i as f64 + 0.5) / n as f64;
                let h = self.cast(origin, a, max, Material::sonar_visible, &people)?;
                match h.incidence_rad {
                    Some(inc) if inc > critical => None,
                    _ => Some(h.range_m),
                }
            })
            .min_by(f64::total_cmp)
    }

    /// True when a disc of `radius_m` at the pose's position touches a
    /// surface of any material, is inside a solid box, or overlaps a person
    /// (at the clock's time).
    pub fn collides(&self, pose: &Pose2, radius_m: f64) -> bool {
        self.clearance_m(pose.x_m, pose.y_m) < radius_m
    }

    /// Distance from the point to the nearest surface (any material) or
    /// person's edge at the clock's time; zero inside a solid box or a
    /// person; infinite in an empty world.
    pub fn clearance_m(&self, x_m: f64, y_m: f64) -> f64 {
        if self.world.solids().iter().any(|s| s.contains(x_m, y_m)) {
            return 0.0;
        }
        let p = (x_m, y_m);
        let walls = self
            .world
            .surfaces()
            .iter()
            .map(|s| point_segment_distance_m(p, s.a_m, s.b_m));
        let people = self
            .people_at(self.now_s())
            .into_iter()
            .map(|(cx, cy, r)| ((x_m - cx).hypot(y_m - cy) - r).max(0.0));
        walls.chain(people).fold(f64::INFINITY, f64::min)
    }

    /// Distance from the point to the nearest surface (any material), zero
    /// inside a solid box; people are left out. What the building leaves
    /// free whoever walks in it: the coverage measure's reachable space.
    pub fn static_clearance_m(&self, x_m: f64, y_m: f64) -> f64 {
        if self.world.solids().iter().any(|s| s.contains(x_m, y_m)) {
            return 0.0;
        }
        self.world
            .surfaces()
            .iter()
            .map(|s| point_segment_distance_m((x_m, y_m), s.a_m, s.b_m))
            .fold(f64::INFINITY, f64::min)
    }

    /// The perpendicular distance from the pose to the nearest static surface
    /// (wall, glass or low obstacle; not people) on that side: the nearest
    /// point of any surface whose bearing from the heading is within 45° of
    /// −90° (right) or +90° (left). Unlike a single ray at −90° this does not
    /// grow when the heading wobbles along a straight wall. `None` when
    /// nothing is within [`SIDE_WALL_MAX_M`]. For the daemon's "distance to
    /// the right wall while following" summary.
    pub fn distance_to_wall_on_side_m(&self, pose: &Pose2, side: Side) -> Option<f64> {
        let target = match side {
            Side::Right => -std::f64::consts::FRAC_PI_2,
            Side::Left => std::f64::consts::FRAC_PI_2,
        };
        let sector = std::f64::consts::FRAC_PI_4;
        let p = (pose.x_m, pose.y_m);
        self.world
            .surfaces()
            .iter()
            .filter_map(|s| {
                let (q, _) = closest_point_on_segment(p, s.a_m, s.b_m);
                let d = (q.0 - p.0).hypot(q.1 - p.1);
                // On the surface itself the bearing means nothing.
                if !(1e-9..=SIDE_WALL_MAX_M).contains(&d) {
                    return None;
                }
                let bearing = wrap_angle((q.1 - p.1).atan2(q.0 - p.0) - pose.theta_rad);
                (wrap_angle(bearing - target).abs() <= sector).then_some(d)
            })
            .min_by(f64::total_cmp)
    }
}

impl RangeWorld for SimWorld {
    fn sonar_range_m(&self, sensor: &Pose2, half_angle_rad: f64, max_range_m: f64) -> Option<f64> {
        let max = max_range_m.min(self.cfg.sonar_max_range_m);
        let r = self.sonar_true_range_m(sensor, half_angle_rad, max)?;
        let sigma = self.cfg.sonar_sigma_base_m + self.cfg.sonar_sigma_per_m * r;
        let noisy = (r + sigma * self.gaussian()).max(0.0);
        (noisy <= max).then_some(noisy)
    }

    fn laser_range_m(&self, origin: (f64, f64), angle_rad: f64, max_range_m: f64) -> Option<f64> {
        let max = max_range_m.min(self.cfg.laser_max_range_m);
        let r = self.laser_true_range_m(origin, angle_rad, max)?;
        let noisy = (r + self.cfg.laser_sigma_m * self.gaussian()).max(0.0);
        (noisy <= max).then_some(noisy)
    }

    /// A move that ends in contact (walls, glass, low obstacles, people)
    /// and nearer to it than the robot started is refused.
    fn can_move(&self, from: (f64, f64), to: (f64, f64), radius_m: f64) -> bool {
        let after = self.clearance_m(to.0, to.1);
        after >= radius_m || after >= self.clearance_m(from.0, from.1)
    }
}

/// Where the ray `o + t·d` (unit `d`) crosses the segment `a`–`b`, with the
/// angle between the ray and the segment's normal.
fn ray_segment_hit(o: (f64, f64), d: (f64, f64), a: (f64, f64), b: (f64, f64)) -> Option<Hit> {
    let (ex, ey) = (b.0 - a.0, b.1 - a.1);
    let denom = d.0 * ey - d.1 * ex;
    if denom.abs() < 1e-12 {
        // Parallel: a ray along a wall does not hit it face-on.
        return None;
    }
    let (wx, wy) = (a.0 - o.0, a.1 - o.1);
    let t = (wx * ey - wy * ex) / denom;
    let u = (wx * d.1 - wy * d.0) / denom;
    if t < 0.0 || !(0.0..=1.0).contains(&u) {
        return None;
    }
    let len = ex.hypot(ey);
    // |d · n| with n the unit normal (−ey, ex)/len, which is |denom|/len.
    let cos_inc = (denom.abs() / len).min(1.0);
    Some(Hit {
        range_m: t,
        incidence_rad: Some(cos_inc.acos()),
    })
}

/// Where the ray `o + t·d` (unit `d`) first meets the circle; 0 from inside.
fn ray_circle(o: (f64, f64), d: (f64, f64), c: (f64, f64), r: f64) -> Option<f64> {
    let (fx, fy) = (o.0 - c.0, o.1 - c.1);
    let c2 = fx * fx + fy * fy - r * r;
    if c2 <= 0.0 {
        return Some(0.0);
    }
    let b = fx * d.0 + fy * d.1;
    let disc = b * b - c2;
    if disc < 0.0 {
        return None;
    }
    let t = -b - disc.sqrt();
    (t >= 0.0).then_some(t)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hal::sample::Stamp;
    use std::sync::atomic::{AtomicI64, Ordering};

    /// A clock the test sets by hand.
    #[derive(Default)]
    struct ManualClock(AtomicI64);

    impl ManualClock {
        fn set_s(&self, s: f64) {
            self.0
                .store(Stamp::from_secs_f64(s).as_nanos(), Ordering::SeqCst);
        }
    }

    impl Clock for ManualClock {
        fn now(&self) -> Stamp {
            Stamp(self.0.load(Ordering::SeqCst))
        }
    }

    fn sim(text: &str, cfg: SimConfig) -> (SimWorld, Arc<ManualClock>) {
        let w = World::from_toml_str(text, "test").expect("valid world");
        let clock = Arc::new(ManualClock::default());
        (
            SimWorld::new(w, cfg, clock.clone()).expect("valid config"),
            clock,
        )
    }

    fn quiet() -> SimConfig {
        SimConfig {
            laser_sigma_m: 0.0,
            sonar_sigma_base_m: 0.0,
            sonar_sigma_per_m: 0.0,
            ..SimConfig::default()
        }
    }

    /// One surface of `material` across the x axis at x = 2, from y = −5 to 5,
    /// and nothing else.
    fn single(material: &str) -> String {
        format!(
            "[start]\nx_m = 0\ny_m = 0\n[[wall]]\nfrom = [2, -5]\nto = [2, 5]\nmaterial = \"{material}\"\n"
        )
    }

    const HALF: f64 = 0.261_799_387_799_149_4; // 15°

    #[test]
    fn laser_sees_walls_but_not_glass_or_low_obstacles() {
        let (w, _) = sim(&single("wall"), quiet());
        let r = w.laser_range_m((0.0, 0.0), 0.0, 30.0).expect("wall");
        assert!((r - 2.0).abs() < 1e-9, "{r}");
        for m in ["glass", "low"] {
            let (w, _) = sim(&single(m), quiet());
            assert_eq!(w.laser_range_m((0.0, 0.0), 0.0, 30.0), None, "{m}");
        }
    }

    #[test]
    fn sonar_hears_walls_glass_and_low_obstacles() {
        for m in ["wall", "glass", "low"] {
            let (w, _) = sim(&single(m), quiet());
            let r = w
                .sonar_range_m(&Pose2::new(0.0, 0.0, 0.0), HALF, 10.0)
                .expect(m);
            assert!((r - 2.0).abs() < 1e-3, "{m}: {r}");
        }
    }

    #[test]
    fn laser_passes_glass_to_the_wall_behind() {
        let text = format!("{}[[wall]]\nfrom = [5, -5]\nto = [5, 5]\n", single("glass"));
        let (w, _) = sim(&text, quiet());
        let r = w.laser_range_m((0.0, 0.0), 0.0, 30.0).expect("wall behind");
        assert!((r - 5.0).abs() < 1e-9, "{r}");
        let s = w
            .sonar_range_m(&Pose2::new(0.0, 0.0, 0.0), HALF, 10.0)
            .expect("glass");
        assert!((s - 2.0).abs() < 1e-3, "{s}");
    }

    #[test]
    fn sonar_at_grazing_incidence_hears_nothing_but_near_normal_reads_true_range() {
        // Wall along y = 1 (normal along y). A sonar heading 15° has its
        // axis 75° from the normal: every ray of its cone is 60°..90° off.
        let text = "[start]\nx_m = 0\ny_m = 0\n[[wall]]\nfrom = [-50, 1]\nto = [50, 1]\n";
        let (w, _) = sim(text, SimConfig::default());
        let grazing = Pose2::new(0.0, 0.0, 15f64.to_radians());
        for _ in 0..20 {
            assert_eq!(w.sonar_range_m(&grazing, HALF, 10.0), None);
        }
        // Axis 10° from the normal: the nearest echoing ray is the one
        // closest to the normal, 1 m away.
        let near_normal = Pose2::new(0.0, 0.0, 80f64.to_radians());
        for _ in 0..20 {
            let r = w.sonar_range_m(&near_normal, HALF, 10.0).expect("echo");
            // σ_r at 1 m is 0.025 m: allow 4σ.
            assert!((r - 1.0).abs() < 0.1, "{r}");
        }
        let exact = w
            .sonar_true_range_m(&near_normal, HALF, 10.0)
            .expect("echo");
        assert!((exact - 1.0).abs() < 1e-3, "{exact}");
        // The laser has no specular loss: it reads the wall along the beam.
        let l = w
            .laser_true_range_m((0.0, 0.0), 15f64.to_radians(), 30.0)
            .expect("hit");
        assert!((l - 1.0 / 15f64.to_radians().sin()).abs() < 1e-9, "{l}");
    }

    #[test]
    fn sonar_along_a_corridor_reads_long_off_the_far_wall() {
        // Side walls at y = ±1 are grazing; the end wall at x = 6 is face-on.
        let text = "[start]\nx_m = 0\ny_m = 0\n[[polyline]]\npoints = [[-1, -1], [6, -1], [6, 1], [-1, 1]]\n";
        let (w, _) = sim(text, quiet());
        let r = w
            .sonar_range_m(&Pose2::new(0.0, 0.0, 0.0), HALF, 10.0)
            .expect("end wall");
        assert!((r - 6.0).abs() < 0.05, "{r}");
    }

    #[test]
    fn sonar_noise_grows_with_range_and_is_reproducible() {
        let text = "[start]\nx_m = 0\ny_m = 0\n[[wall]]\nfrom = [4, -5]\nto = [4, 5]\n";
        let (a, _) = sim(text, SimConfig::default());
        let (b, _) = sim(text, SimConfig::default());
        let s = Pose2::new(0.0, 0.0, 0.0);
        let xs: Vec<f64> = (0..2000)
            .map(|_| a.sonar_range_m(&s, HALF, 10.0).expect("echo"))
            .collect();
        let ys: Vec<f64> = (0..2000)
            .map(|_| b.sonar_range_m(&s, HALF, 10.0).expect("echo"))
            .collect();
        assert_eq!(xs, ys);
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        let sd = (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / xs.len() as f64).sqrt();
        let expected = 0.01 + 0.015 * 4.0;
        assert!((mean - 4.0).abs() < 0.01, "{mean}");
        assert!((sd - expected).abs() < 0.1 * expected, "{sd} vs {expected}");
    }

    #[test]
    fn max_range_caps_both_sensors() {
        let (w, _) = sim(&single("wall"), quiet());
        assert_eq!(w.laser_range_m((0.0, 0.0), 0.0, 1.5), None);
        assert_eq!(w.sonar_range_m(&Pose2::new(0.0, 0.0, 0.0), HALF, 1.5), None);
        let cfg = SimConfig {
            laser_max_range_m: 1.0,
            ..quiet()
        };
        let (w, _) = sim(&single("wall"), cfg);
        assert_eq!(w.laser_range_m((0.0, 0.0), 0.0, 30.0), None);
    }

    const WALKER: &str = r#"
[start]
x_m = 0
y_m = 0
[[wall]]
from = [10, -5]
to = [10, 5]
[[person]]
radius_m = 0.25
speed_mps = 1.0
path = [[3, 0], [7, 0]]
"#;

    #[test]
    fn people_move_with_the_clock_and_both_sensors_see_them() {
        let (w, clock) = sim(WALKER, quiet());
        let s = Pose2::new(0.0, 0.0, 0.0);
        clock.set_s(0.0);
        let l0 = w.laser_range_m((0.0, 0.0), 0.0, 30.0).expect("person");
        let s0 = w.sonar_range_m(&s, HALF, 10.0).expect("person");
        assert!((l0 - 2.75).abs() < 1e-9, "{l0}");
        assert!((s0 - 2.75).abs() < 0.01, "{s0}");
        clock.set_s(2.0);
        let l2 = w.laser_range_m((0.0, 0.0), 0.0, 30.0).expect("person");
        assert!((l2 - 4.75).abs() < 1e-9, "{l2}");
        // At 4 s the person is at the far end (7, 0), at 6 s back at (5, 0).
        clock.set_s(6.0);
        let l6 = w.laser_range_m((0.0, 0.0), 0.0, 30.0).expect("person");
        assert!((l6 - 4.75).abs() < 1e-9, "{l6}");
        // A beam that misses the person reaches the wall.
        let miss = w.laser_range_m((0.0, 0.0), 0.3, 30.0).expect("wall");
        assert!((miss - 10.0 / 0.3f64.cos()).abs() < 1e-6, "{miss}");
        assert!(w.collides(&Pose2::new(5.3, 0.0, 0.0), 0.2));
        clock.set_s(0.0);
        assert!(!w.collides(&Pose2::new(5.3, 0.0, 0.0), 0.2));
    }

    #[test]
    fn a_person_with_the_robot_ahead_waits_and_walks_on_once_it_is_out_of_the_way() {
        let (w, clock) = sim(WALKER, quiet());
        // The walker starts at (3, 0) heading +x at 1 m/s; the robot stands
        // at (4.5, 0): 1.5 m ahead, gap 1.05 m.
        w.update_people(0.0, (4.5, 0.0), 0.2);
        assert_eq!(w.people_waiting(), 0);
        // Half a second on, the gap is 0.55 m: still walking; at 0.6 s it
        // is 0.45 m: waiting.
        w.update_people(0.5, (4.5, 0.0), 0.2);
        assert_eq!(w.people_waiting(), 0);
        w.update_people(0.6, (4.5, 0.0), 0.2);
        assert_eq!(w.people_waiting(), 1);
        clock.set_s(5.0);
        w.update_people(5.0, (4.5, 0.0), 0.2);
        let (x, _, _) = w.people_at(5.0)[0];
        assert!((x - 3.6).abs() < 1e-9, "stands where it stopped: {x}");
        assert!(!w.collides(&Pose2::new(4.5, 0.0, 0.0), 0.2));
        // The robot moves aside by a metre: the walk goes on.
        w.update_people(5.05, (4.5, 1.0), 0.2);
        assert_eq!(w.people_waiting(), 0);
        let (x, _, _) = w.people_at(6.05)[0];
        assert!((x - 4.6).abs() < 1e-6, "{x}");
        // A robot behind the walker does not stop it.
        let (w, _) = sim(WALKER, quiet());
        w.update_people(0.0, (2.6, 0.0), 0.2);
        assert_eq!(w.people_waiting(), 0);
    }

    #[test]
    fn collisions_count_every_material_and_box_interiors() {
        let text = r#"
[start]
x_m = 0
y_m = 0
[[wall]]
from = [0, 2]
to = [4, 2]
material = "glass"
[[rect]]
min = [1, -3]
max = [3, -1]
material = "low"
"#;
        let (w, _) = sim(text, quiet());
        let r = 0.203;
        assert!(!w.collides(&Pose2::new(2.0, 0.0, 0.0), r));
        assert!(w.collides(&Pose2::new(2.0, 1.85, 0.0), r), "glass");
        assert!(w.collides(&Pose2::new(2.0, -0.85, 0.0), r), "table edge");
        assert!(
            w.collides(&Pose2::new(2.0, -2.0, 0.0), r),
            "inside the table"
        );
        assert_eq!(w.clearance_m(2.0, -2.0), 0.0);
        assert!((w.clearance_m(2.0, 0.0) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn side_distance_is_perpendicular_and_bounded() {
        let text = "[start]\nx_m = 0\ny_m = 0\n[[wall]]\nfrom = [-50, 0]\nto = [50, 0]\n[[wall]]\nfrom = [-50, 2.5]\nto = [50, 2.5]\n";
        let (w, _) = sim(text, quiet());
        let p = Pose2::new(0.0, 0.8, 0.0);
        let r = w
            .distance_to_wall_on_side_m(&p, Side::Right)
            .expect("right");
        assert!((r - 0.8).abs() < 1e-12, "{r}");
        let l = w.distance_to_wall_on_side_m(&p, Side::Left).expect("left");
        assert!((l - 1.7).abs() < 1e-12, "{l}");
        // A 10° wobble does not change the perpendicular distance.
        let wob = Pose2::new(0.0, 0.8, 10f64.to_radians());
        let r = w
            .distance_to_wall_on_side_m(&wob, Side::Right)
            .expect("right");
        assert!((r - 0.8).abs() < 1e-12, "{r}");
        // Farther than 3 m: none.
        let far = Pose2::new(0.0, -3.5, 0.0);
        assert_eq!(w.distance_to_wall_on_side_m(&far, Side::Left), None);
    }

    #[test]
    fn config_validation_names_the_field() {
        let bad = SimConfig {
            sonar_critical_angle_deg: 95.0,
            ..SimConfig::default()
        };
        let e = bad.validate().expect_err("out of range");
        assert_eq!(e.key, "sonar_critical_angle_deg");
        let parsed: SimConfig =
            toml::from_str("sonar_critical_angle_deg = 65.0\nseed = 9\n").expect("toml");
        assert_eq!(parsed.seed, 9);
        assert_eq!(parsed.laser_sigma_m, SimConfig::default().laser_sigma_m);
        assert!(toml::from_str::<SimConfig>("sonar_cone = 1").is_err());
    }

    #[test]
    fn sim_world_is_shareable_across_threads() {
        fn assert_send_sync<T: Send + Sync>() {}
        assert_send_sync::<SimWorld>();
        let (w, _) = sim(&single("wall"), quiet());
        let shared: Arc<dyn RangeWorld> = Arc::new(w);
        assert!(shared.laser_range_m((0.0, 0.0), 0.0, 30.0).is_some());
    }
}
