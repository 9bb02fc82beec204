//! The rigs the daemon's tests share, so that each area's module holds its
//! worlds, its runs and its assertions and nothing else: where files come
//! from and go (the repository, `tests/data/`, a fresh directory per test),
//! the built `fusemapd` binary, the shipped simulator config and seeded
//! runs of library worlds, and worlds of line segments with the ray caster
//! and the laser scans, sonar sweeps and CARMEN `FLASER` lines made from
//! them.
//!
//! A rig makes input; it never decides what a test expects. Where two
//! areas made their input differently (a hit at the ray's origin, a clamp
//! on written ranges), the difference is a parameter here, so each test's
//! generated data is what it always was.

use std::f64::consts::PI;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::Duration;

use fusemap::config::Config;
use fusemap::hal::sample::{
    BeamStatus, LaserScan, Pose2, SonarReading, SonarStatus, SonarSweep, Stamp,
};
use fusemap::runtime::simrun::{SimOptions, SIM_CONFIG_TOML};
use fusemap::sim::{SimConfig, World};

// ------------------------------------------------------------------- files

/// A path inside the repository.
pub fn repo(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(rel)
}

/// A file under `tests/data/` (origins and citations in `tests/data/SOURCE.md`).
/// The data is part of the repository, so a missing file is a broken checkout
/// and fails the test rather than letting a figure test pass by not running.
pub fn test_data(rel: &str) -> PathBuf {
    let p = repo("tests/data").join(rel);
    assert!(p.is_file(), "test data missing: {}", p.display());
    p
}

/// `fusemap-{area}-{name}-{pid}` in the temporary directory, emptied of
/// an earlier run's files and not created (for runs that create their
/// output directory themselves).
pub fn out_dir(area: &str, name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("fusemap-{area}-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// [`out_dir`], created: a test's own scratch directory.
pub fn scratch(area: &str, name: &str) -> PathBuf {
    let d = out_dir(area, name);
    std::fs::create_dir_all(&d).expect("scratch dir");
    d
}

// ------------------------------------------------------------------ binary

/// The `fusemapd` binary cargo built for these tests.
pub const FUSEMAPD: &str = env!("CARGO_BIN_EXE_fusemapd");

/// A command that runs [`FUSEMAPD`].
pub fn fusemapd() -> Command {
    Command::new(FUSEMAPD)
}

/// Sends the signal `sig` (`-TERM`, `-KILL`) to `child`, as `kill` does.
pub fn kill(child: &Child, sig: &str) {
    Command::new("kill")
        .args([sig, &child.id().to_string()])
        .status()
        .expect("kill");
}

/// The files a run (`run`, `sim`) leaves in its output directory at its
/// end: both maps, the image, the trajectory and the summary.
pub const RUN_FILES: [&str; 7] = [
    "laser.pgm",
    "laser.yaml",
    "fused.pgm",
    "fused.yaml",
    "map.png",
    "trajectory.tum",
    "summary.json",
];

// --------------------------------------------------------------- simulator

/// The shipped `config/sim.toml`.
pub fn sim_config() -> Config {
    sim_config_from(SIM_CONFIG_TOML)
}

/// A simulator config from `text` (the shipped one, perhaps with lines
/// added), named as the shipped file in its errors.
pub fn sim_config_from(text: &str) -> Config {
    Config::from_toml_str(text, "config/sim.toml").expect("shipped sim config")
}

/// The library world `name` (`src/sim/worlds/`).
pub fn library_world(name: &str) -> World {
    World::from_library(name)
        .unwrap_or_else(|| panic!("{name} is in the library"))
        .unwrap_or_else(|e| panic!("{e}"))
}

/// A run of `world` for `duration_s` simulated seconds into `out`, the
/// daemon and the simulator both on `seed`.
pub fn seeded(world: World, duration_s: f64, seed: u64, out: PathBuf) -> SimOptions {
    SimOptions {
        seed,
        sim: SimConfig {
            seed,
            ..SimConfig::default()
        },
        ..SimOptions::new(world, Duration::from_secs_f64(duration_s), out)
    }
}

// ---------------------------------------------------------- segment worlds

/// A point of a world, metres.
pub type Point = (f64, f64);

/// A segment of a test's world, visible to the laser, to the sonar, or to
/// both (glass and a box below the laser's plane: sonar only).
#[derive(Clone, Copy, Debug)]
pub struct Seg {
    pub a: Point,
    pub b: Point,
    pub laser: bool,
    pub sonar: bool,
}

/// A wall both sensors see.
pub fn wall(a: Point, b: Point) -> Seg {
    Seg {
        a,
        b,
        laser: true,
        sonar: true,
    }
}

/// A surface only the sonar hears.
pub fn sonar_only(a: Point, b: Point) -> Seg {
    Seg {
        a,
        b,
        laser: false,
        sonar: true,
    }
}

/// Walls from their end points.
pub fn walls(ends: &[(Point, Point)]) -> Vec<Seg> {
    ends.iter().map(|&(a, b)| wall(a, b)).collect()
}

/// Which hits along a ray count.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Hits {
    /// Every hit, one at the ray's origin included.
    All,
    /// Only hits more than a nanometre out: a ray from a point on a wall
    /// sees past that wall.
    PastOrigin,
}

/// Distance along the unit ray from `o` along `d` to the nearest segment
/// accepted by `keep` (`fusemap::hal::world::ray_hit`, the project's one
/// ray–segment test), or `None`.
pub fn cast(
    world: &[Seg],
    o: (f64, f64),
    d: (f64, f64),
    hits: Hits,
    keep: impl Fn(&Seg) -> bool,
) -> Option<f64> {
    world
        .iter()
        .filter(|s| keep(s))
        .filter_map(|s| fusemap::hal::world::ray_hit(o, d, s.a, s.b))
        .filter(|&t| hits == Hits::All || t > 1e-9)
        .fold(None, |best: Option<f64>, t| {
            Some(best.map_or(t, |b| b.min(t)))
        })
}

/// [`cast`] over every segment at heading `angle_rad`: the distance, or
/// infinity when the ray hits nothing.
pub fn range_at(world: &[Seg], o: (f64, f64), angle_rad: f64, hits: Hits) -> f64 {
    cast(world, o, (angle_rad.cos(), angle_rad.sin()), hits, |_| true).unwrap_or(f64::INFINITY)
}

// ------------------------------------------------------------ the readings

/// The synthetic laser's reach: beams that see nothing nearer say no return.
pub const LASER_MAX_M: f32 = 8.0;
/// The synthetic sonar's reach.
pub const SONAR_MAX_M: f32 = 5.0;

/// The LMS 291 mount of the mapping tests: 0.1 m ahead of the centre.
pub fn laser_mount() -> Pose2 {
    Pose2::new(0.1, 0.0, 0.0)
}

/// A laser's fan over 180°, its first beam at −90° from the sensor's
/// heading, and how readings beyond its reach are reported.
#[derive(Clone, Copy, Debug)]
pub struct Fan {
    pub beams: usize,
    pub increment_rad: f64,
    pub mount: Pose2,
    pub max_range_m: f32,
    /// Beyond the reach: `NoReturn` at the reach (true), or a `Valid`
    /// reading clamped to it (false).
    pub flag_no_return: bool,
}

impl Fan {
    /// The LMS 291 of the mapping tests: 361 beams, ½°, [`laser_mount`],
    /// [`LASER_MAX_M`], no return flagged.
    pub fn lms_half_degree() -> Fan {
        Fan {
            beams: 361,
            increment_rad: PI / 360.0,
            mount: laser_mount(),
            max_range_m: LASER_MAX_M,
            flag_no_return: true,
        }
    }

    /// 181 beams, 1°, at the robot's centre, 80 m, every beam valid
    /// (clamped): a scan as a CARMEN log's `FLASER` line gives it.
    pub fn flaser() -> Fan {
        Fan {
            beams: 181,
            increment_rad: PI / 180.0,
            mount: Pose2::IDENTITY,
            max_range_m: 80.0,
            flag_no_return: false,
        }
    }

    /// Beam `i`'s heading from a sensor at `sensor`.
    pub fn angle(&self, sensor: &Pose2, i: usize) -> f64 {
        sensor.theta_rad - PI / 2.0 + self.increment_rad * i as f64
    }

    /// Every beam's distance from `sensor` to the nearest segment
    /// (accepted by `keep`), infinity where it hits nothing.
    pub fn ranges(
        &self,
        world: &[Seg],
        sensor: &Pose2,
        hits: Hits,
        keep: impl Fn(&Seg) -> bool,
    ) -> Vec<f64> {
        (0..self.beams)
            .map(|i| {
                let a = self.angle(sensor, i);
                cast(
                    world,
                    (sensor.x_m, sensor.y_m),
                    (a.cos(), a.sin()),
                    hits,
                    &keep,
                )
                .unwrap_or(f64::INFINITY)
            })
            .collect()
    }

    /// The scan of the laser-visible segments of `world` from `robot`.
    pub fn scan(&self, world: &[Seg], robot: &Pose2, stamp: Stamp) -> LaserScan {
        let sensor = robot.compose(&self.mount);
        let max = f64::from(self.max_range_m);
        let (ranges, status) = self
            .ranges(world, &sensor, Hits::PastOrigin, |s| s.laser)
            .into_iter()
            .map(|t| {
                if t < max {
                    (t as f32, BeamStatus::Valid)
                } else if self.flag_no_return {
                    (self.max_range_m, BeamStatus::NoReturn)
                } else {
                    (self.max_range_m, BeamStatus::Valid)
                }
            })
            .unzip();
        LaserScan {
            stamp,
            mount: self.mount,
            angle_min_rad: -PI / 2.0,
            angle_increment_rad: self.increment_rad,
            max_range_m: self.max_range_m,
            ranges_m: ranges,
            status,
        }
    }
}

/// A [`Fan::lms_half_degree`] scan of `world` from `robot`.
pub fn scan_of(world: &[Seg], robot: &Pose2, stamp: Stamp) -> LaserScan {
    Fan::lms_half_degree().scan(world, robot, stamp)
}

/// The Magellan Pro's ring: 16 transducers every 22.5°, 0.2 m from the centre.
pub fn sonar_mount(i: usize) -> Pose2 {
    let a = i as f64 * PI / 8.0;
    Pose2::new(0.2 * a.cos(), 0.2 * a.sin(), a)
}

/// A sweep: each transducer reports the nearest sonar-visible surface inside
/// its 30° cone (sampled by 31 rays), or no echo.
pub fn sweep_of(world: &[Seg], robot: &Pose2, stamp: Stamp) -> SonarSweep {
    let readings = (0..16)
        .map(|i| {
            let mount = sonar_mount(i);
            let s = robot.compose(&mount);
            let best = (0..31)
                .filter_map(|k| {
                    let a = s.theta_rad + (f64::from(k) - 15.0).to_radians();
                    cast(
                        world,
                        (s.x_m, s.y_m),
                        (a.cos(), a.sin()),
                        Hits::PastOrigin,
                        |g| g.sonar,
                    )
                })
                .fold(f64::INFINITY, f64::min);
            let (range_m, status) = if best < f64::from(SONAR_MAX_M) {
                (best as f32, SonarStatus::Echo)
            } else {
                (SONAR_MAX_M, SonarStatus::NoEcho)
            };
            SonarReading {
                stamp,
                index: i as u8,
                mount,
                range_m,
                status,
            }
        })
        .collect();
    SonarSweep { stamp, readings }
}

/// One CARMEN `FLASER` line (no new line): the ranges in metres to the
/// millimetre, each at most `clamp_m` (infinity: as given), then the laser pose, the
/// odometry and the stamp `t` as both the log's and the host's time.
pub fn flaser_line(ranges: &[f64], laser: &Pose2, odom: &Pose2, t: f64, clamp_m: f64) -> String {
    let mut s = format!("FLASER {}", ranges.len());
    for r in ranges {
        let _ = write!(s, " {:.3}", r.min(clamp_m));
    }
    let _ = write!(
        s,
        " {:.6} {:.6} {:.6} {:.6} {:.6} {:.6} {:.6} synth {:.6}",
        laser.x_m, laser.y_m, laser.theta_rad, odom.x_m, odom.y_m, odom.theta_rad, t, t
    );
    s
}
