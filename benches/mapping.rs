//! Bench: one update of both maps (m_l and m_f) by a 361-beam laser scan and
//! a 16-reading sonar sweep at 0.05 m cells, indoors (ranges up to 8 m), in
//! a large hall (ranges up to 30 m), and in the indoor room driven round a
//! hundred times (the stored sonar readings full).
//!
//! A plain `Instant` harness (no criterion): warm-up until the tiles the
//! scenario touches exist, then time each update separately and print the
//! median, p90 and max. Run with `cargo bench --bench mapping`;
//! `MAPPING_BENCH_CASE=indoor` (or `hall`, `laps`) runs one case and
//! `MAPPING_BENCH_ITERS=n` sets the number of timed updates (2000), e.g. for
//! `valgrind --tool=callgrind`.

use std::f64::consts::PI;
use std::hint::black_box;
use std::time::{Duration, Instant};

use fusemap::hal::sample::{BeamStatus, LaserScan, Pose2, SonarSweep, Stamp};
use fusemap::mapping::update::{laser_beam, reading_model};
use fusemap::mapping::{Mapper, MapperConfig, SonarDecision};

#[path = "../src/mapping/segworld.rs"]
mod segworld;
use segworld::{rect, scan_with, sweep, Seg};

fn scan(world: &[Seg], robot: &Pose2, max_m: f32, stamp: Stamp) -> LaserScan {
    let mount = Pose2::new(0.1, 0.0, 0.0);
    scan_with(world, robot, mount, max_m, stamp, |_, t| {
        if t < f64::from(max_m) {
            (t as f32, BeamStatus::Valid)
        } else {
            (max_m, BeamStatus::NoReturn)
        }
    })
}

struct Case {
    name: &'static str,
    frames: Vec<(Pose2, LaserScan, SonarSweep)>,
    config: MapperConfig,
}

/// The indoor room: 12 m × 9 m with a low box.
fn room() -> Vec<Seg> {
    let mut world = rect(0.0, 0.0, 12.0, 9.0, true);
    world.extend(rect(5.0, 4.2, 5.4, 4.6, false));
    world
}

/// Frame `k` of the indoor loop: lap `k / 16` of an ellipse round the
/// room's middle, each lap `shrink_m` inside the last and turned `turn_deg`
/// on, so ranges reach the LMS's 8 m (mm mode) limit in places.
fn room_frame(
    world: &[Seg],
    k: u32,
    shrink_m: f64,
    turn_deg: f64,
) -> (Pose2, LaserScan, SonarSweep) {
    let lap = f64::from(k / 16);
    let a = f64::from(k % 16) * 2.0 * PI / 16.0 + lap * turn_deg.to_radians();
    let (rx, ry) = (3.5 - shrink_m * lap, 2.5 - shrink_m * lap);
    let pose = Pose2::new(6.0 + rx * a.cos(), 4.5 + ry * a.sin(), a + PI / 2.0 + 0.8);
    let t = Stamp::from_secs_f64(0.1 * f64::from(k));
    (
        pose,
        scan(world, &pose, 8.0, t),
        sweep(world, &pose, 5.0, t),
    )
}

fn indoor() -> Case {
    let world = room();
    Case {
        name: "indoor, ranges up to 8 m",
        frames: (0..16).map(|k| room_frame(&world, k, 0.0, 0.0)).collect(),
        config: MapperConfig::default(),
    }
}

/// The indoor room driven round 100 times, each lap 1.3 cm inside the
/// last and turned 0.6°: a robot that stays in one room for minutes, so
/// that the stored sonar readings fill (every pose of a lap is new to the
/// store, as a real robot's are).
fn indoor_laps() -> Case {
    let world = room();
    Case {
        name: "laps of the indoor room",
        frames: (0..1600)
            .map(|k| room_frame(&world, k, 0.013, 0.6))
            .collect(),
        config: MapperConfig::default(),
    }
}

fn hall() -> Case {
    // A 60 m × 40 m hall seen with the LMS in cm mode (80 m device range,
    // 30 m usable by the default laser model).
    let mut world = rect(0.0, 0.0, 60.0, 40.0, true);
    world.extend(rect(20.0, 19.0, 21.0, 21.0, true));
    let frames = (0..16)
        .map(|k| {
            let a = f64::from(k) * 2.0 * PI / 16.0;
            let pose = Pose2::new(30.0 + 2.0 * a.cos(), 20.0 + 2.0 * a.sin(), a);
            let t = Stamp::from_secs_f64(0.1 * f64::from(k));
            (
                pose,
                scan(&world, &pose, 80.0, t),
                sweep(&world, &pose, 5.0, t),
            )
        })
        .collect();
    Case {
        name: "hall, ranges up to 30 m",
        frames,
        config: MapperConfig::default(),
    }
}

/// Mean number of cells the scans' beams reach (the laser's work).
fn laser_cells_per_scan(case: &Case) -> f64 {
    let cfg = &case.config;
    let cell = cfg.grid.cell_size_m;
    let mut total = 0usize;
    for (pose, s, _) in &case.frames {
        let sensor = pose.compose(&s.mount);
        for i in 0..s.len() {
            let (_, model) = reading_model(
                &cfg.laser,
                cell,
                f64::from(s.ranges_m[i]),
                f64::from(s.max_range_m),
            );
            if let Some(m) = model {
                let h = sensor.theta_rad + s.beam_angle_rad(i);
                laser_beam(&cfg.laser, cell, (sensor.x_m, sensor.y_m), h, &m, |_, _| {
                    total += 1
                });
            }
        }
    }
    total as f64 / case.frames.len() as f64
}

fn run(case: &Case) {
    let mut mapper = Mapper::new(case.config.clone());
    let n = case.frames.len();
    let mut accepted = 0usize;
    // Warm-up: every tile the loop touches is allocated before timing.
    for (pose, s, w) in case.frames.iter().cycle().take(4 * n) {
        mapper.integrate_laser(s, pose);
        let d = mapper.integrate_sonar(w, pose, Some(s));
        accepted += d
            .iter()
            .filter(|d| matches!(d, SonarDecision::Shorter { .. }))
            .count();
    }
    let iters = std::env::var("MAPPING_BENCH_ITERS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2000);
    let mut times: Vec<Duration> = Vec::with_capacity(iters);
    let mut laser_times: Vec<Duration> = Vec::with_capacity(iters);
    let mut sonar_times: Vec<Duration> = Vec::with_capacity(iters);
    for (pose, s, w) in case.frames.iter().cycle().take(iters) {
        let t0 = Instant::now();
        mapper.integrate_laser(black_box(s), black_box(pose));
        let t1 = Instant::now();
        let d = mapper.integrate_sonar(black_box(w), black_box(pose), Some(s));
        let t2 = Instant::now();
        times.push(t2 - t0);
        laser_times.push(t1 - t0);
        sonar_times.push(t2 - t1);
        black_box(d);
    }
    times.sort();
    laser_times.sort();
    sonar_times.sort();
    let q = |f: f64| times[((times.len() - 1) as f64 * f).round() as usize];
    let median = |v: &[Duration]| v[v.len() / 2];
    let ms = |d: Duration| d.as_secs_f64() * 1e3;
    let beams: usize = case.frames.iter().map(|f| f.1.len()).sum::<usize>() / n;
    let cells = laser_cells_per_scan(case);
    let mib = (mapper.laser_map().memory_bytes() + mapper.fused_map().memory_bytes()) as f64
        / (1 << 20) as f64;
    println!(
        "{:<26} median {:.3} ms  p90 {:.3} ms  max {:.3} ms  ({iters} updates of {beams} beams + 16 sonars; \
         {:.1} accepted sonar readings per sweep; both maps {mib:.1} MiB)",
        case.name,
        ms(q(0.5)),
        ms(q(0.9)),
        ms(q(1.0)),
        accepted as f64 / (4 * n) as f64,
    );
    println!(
        "{:<26} of which laser median {:.3} ms ({cells:.0} beam-cell visits per scan, {:.1} ns each), sonar median {:.3} ms",
        "",
        ms(median(&laser_times)),
        median(&laser_times).as_secs_f64() * 1e9 / cells,
        ms(median(&sonar_times)),
    );
}

fn main() {
    // `cargo test --benches` runs this with no `--bench` flag: keep it quick.
    let quick = !std::env::args().any(|a| a == "--bench");
    if quick {
        println!("mapping bench: pass --bench (cargo bench) for figures");
        return;
    }
    // MAPPING_BENCH_CASE=indoor|hall|laps runs one case (for a profiler).
    let only = std::env::var("MAPPING_BENCH_CASE").unwrap_or_default();
    // MAPPING_BENCH_MOVING=0 also runs each case without the test that
    // holds hits in seen-free space back from m_f (`[mapping.moving]`), for
    // its price in the same sitting.
    let without_moving = std::env::var("MAPPING_BENCH_MOVING").is_ok_and(|v| v == "0");
    for case in [indoor(), hall(), indoor_laps()] {
        if only.is_empty() || case.name.starts_with(only.as_str()) {
            run(&case);
            if without_moving {
                let mut off = Case {
                    name: "  (no moving test)",
                    frames: case.frames.clone(),
                    config: case.config.clone(),
                };
                off.config.moving.free_nats = 0.0;
                run(&off);
            }
        }
    }
}
