//! A world of segments and the sensor readings a robot in it takes, for the
//! mapping core's tests (`fusion`) and the mapping bench: one file compiled
//! into both (the unit tests as `mapping::segworld`, `benches/mapping.rs`
//! by its path), so it names only public items of `fusemap_hal`.
//!
//! The rays are exact (`fusemap_hal::world::ray_hit`); no noise, no
//! specular sonar: what each caller adds on top is its own.

use std::f64::consts::PI;

use fusemap_hal::sample::{
    BeamStatus, LaserScan, Pose2, SonarReading, SonarStatus, SonarSweep, Stamp,
};

/// A segment; `laser` false: seen by sonar only (glass, a low box).
pub struct Seg {
    pub a: (f64, f64),
    pub b: (f64, f64),
    pub laser: bool,
}

/// Distance along the ray from `o` along `d` to the nearest segment the
/// laser sees (with `sonar`, every segment); infinite when none.
pub fn cast(world: &[Seg], o: (f64, f64), d: (f64, f64), sonar: bool) -> f64 {
    world
        .iter()
        .filter(|s| sonar || s.laser)
        .filter_map(|s| fusemap_hal::world::ray_hit(o, d, s.a, s.b))
        .filter(|&t| t > 1e-9)
        .fold(f64::INFINITY, f64::min)
}

/// The four sides of the axis-aligned rectangle from `(x0, y0)` to
/// `(x1, y1)`.
pub fn rect(x0: f64, y0: f64, x1: f64, y1: f64, laser: bool) -> Vec<Seg> {
    let c = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)];
    (0..4)
        .map(|i| Seg {
            a: c[i],
            b: c[(i + 1) % 4],
            laser,
        })
        .collect()
}

/// A 361-beam scan over 180° (0.5° apart) by the laser at `mount` on
/// `robot`: beam `i` reads `reading(i, t)`, `t` the distance its ray meets
/// the nearest segment the laser sees at (infinite when none).
pub fn scan_with(
    world: &[Seg],
    robot: &Pose2,
    mount: Pose2,
    max_m: f32,
    stamp: Stamp,
    reading: impl Fn(usize, f64) -> (f32, BeamStatus),
) -> LaserScan {
    let s = robot.compose(&mount);
    let (n, a0, inc) = (361, -PI / 2.0, PI / 360.0);
    let (ranges_m, status) = (0..n)
        .map(|i| {
            let a = s.theta_rad + a0 + inc * i as f64;
            reading(i, cast(world, (s.x_m, s.y_m), (a.cos(), a.sin()), false))
        })
        .unzip();
    LaserScan {
        stamp,
        mount,
        angle_min_rad: a0,
        angle_increment_rad: inc,
        max_range_m: max_m,
        ranges_m,
        status,
    }
}

/// The ring of 16 sonars at `robot`: each reading the nearest of 31 rays a
/// degree apart across its cone, `echo(origin, direction)` the distance a
/// ray's sound comes back from (if it does); no echo within `max_m` reads
/// `max_m`.
pub fn ring_sweep(
    robot: &Pose2,
    max_m: f32,
    stamp: Stamp,
    echo: impl Fn((f64, f64), (f64, f64)) -> Option<f64>,
) -> SonarSweep {
    let readings = (0..16u8)
        .map(|i| {
            let a = f64::from(i) * PI / 8.0;
            let mount = Pose2::new(0.2 * a.cos(), 0.2 * a.sin(), a);
            let s = robot.compose(&mount);
            let best = (0..31)
                .filter_map(|k| {
                    let b = s.theta_rad + f64::from(k - 15).to_radians();
                    echo((s.x_m, s.y_m), (b.cos(), b.sin()))
                })
                .fold(f64::INFINITY, f64::min);
            let (range_m, status) = if best < f64::from(max_m) {
                (best as f32, SonarStatus::Echo)
            } else {
                (max_m, SonarStatus::NoEcho)
            };
            SonarReading {
                stamp,
                index: i,
                mount,
                range_m,
                status,
            }
        })
        .collect();
    SonarSweep { stamp, readings }
}

/// [`ring_sweep`] hearing the nearest segment of every ray.
pub fn sweep(world: &[Seg], robot: &Pose2, max_m: f32, stamp: Stamp) -> SonarSweep {
    ring_sweep(robot, max_m, stamp, |o, d| Some(cast(world, o, d, true)))
}
