//! Poses that hold where the scan alone cannot: the laser's no-return value
//! of a CARMEN log (stated, detected, or the default), the replay of the
//! MIT CSAIL log kept in `tests/data/` that shows the matcher's behaviour
//! at its odometry glitch, and simulated runs in the
//! library's worlds with the robot's own laser (mm mode, 8.18 m: the
//! shipped config/sim.toml) on several seeds.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

use fusemap::hal::sample::Pose2;
use fusemap::io::carmen::NoReturnEvidence;
use fusemap::mapping::Occupancy;
use fusemap::replay::{self, ReplayOptions, ReplaySummary};
use fusemap::runtime::simrun::run_sim;
use fusemap::runtime::summary::RunSummary;

use crate::rig::{self, Fan, Hits, Seg};

/// A 10 × 6 m room whose east wall has a 2 m opening onto nothing: the
/// beams through it see no return.
fn open_room() -> Vec<Seg> {
    rig::walls(&[
        ((0.0, 0.0), (10.0, 0.0)),
        ((10.0, 0.0), (10.0, 2.0)),
        ((10.0, 4.0), (10.0, 6.0)),
        ((10.0, 6.0), (0.0, 6.0)),
        ((0.0, 6.0), (0.0, 0.0)),
        ((4.0, 2.5), (5.0, 2.5)),
    ])
}

/// A log of `scans` FLASER lines (181 beams) from poses along the room's
/// middle, facing the opening; beams that see nothing are written as
/// `no_return_m`; `header` goes first (PARAM lines).
fn open_room_log(dir: &Path, header: &str, no_return_m: f64, scans: usize) -> PathBuf {
    let world = open_room();
    let mut text = String::from(header);
    for k in 0..scans {
        let p = Pose2::new(2.0 + 0.05 * k as f64, 3.0, 0.0);
        let t = 100.0 + 0.2 * k as f64;
        // Every hit counts, one at the sensor too (none is: the poses are
        // inside the room); written as measured, unclamped.
        let ranges: Vec<f64> = Fan::flaser()
            .ranges(&world, &p, Hits::All, |_| true)
            .into_iter()
            .map(|r| if r.is_finite() { r } else { no_return_m })
            .collect();
        text.push_str(&rig::flaser_line(&ranges, &p, &p, t, f64::INFINITY));
        text.push('\n');
    }
    let path = dir.join("open-room.log");
    std::fs::write(&path, text).expect("write log");
    path
}

fn replay_log(log: &Path, out: &Path, max_range_m: Option<f32>) -> ReplaySummary {
    let mut opts = ReplayOptions::new(log, out);
    opts.laser_max_range_m = max_range_m;
    replay::run(&opts, &AtomicBool::new(false)).expect("replay")
}

/// Cells of the laser map that are not unknown beyond the room's open east
/// wall (x > 10.2 m): only beams through the opening reach there, and they
/// saw nothing.
fn known_beyond_the_opening(out: &Path) -> usize {
    let map = fusemap::io::mapfile::read_ros_map(&out.join("laser.yaml")).expect("laser map");
    map.centres_of(|c| c != Occupancy::Unknown)
        .iter()
        .filter(|p| p.0 > 10.2)
        .count()
}

#[test]
fn a_logs_no_return_value_is_detected_and_never_mapped_as_a_wall() {
    // 50 m: below the 80 m FLASER default, as the ACES log writes it.
    let dir = rig::scratch("poses", "detect50");
    let log = open_room_log(&dir, "", 50.0, 40);
    let out = dir.join("out");
    let s = replay_log(&log, &out, None);
    assert_eq!(s.laser_max_range_source, "detected", "{s:?}");
    assert_eq!(s.laser_max_range_m, Some(50.0));
    assert!(
        s.laser_max_range_note.contains("50 m"),
        "{}",
        s.laser_max_range_note
    );
    assert_eq!(
        known_beyond_the_opening(&out),
        0,
        "beams with no return changed the map beyond the opening"
    );

    // Without the detection the same readings are returns 50 m away, which
    // clear free space through the opening out to the usable 30 m: what
    // the detection prevents.
    let out2 = dir.join("out-forced");
    let s2 = replay_log(&log, &out2, Some(80.0));
    assert_eq!(s2.laser_max_range_source, "option");
    assert!(
        known_beyond_the_opening(&out2) > 1000,
        "a forced 80 m should clear free space through the opening"
    );
}

#[test]
fn a_param_line_states_the_max_range_and_wins_over_detection() {
    let dir = rig::scratch("poses", "param");
    let log = open_room_log(
        &dir,
        "PARAM robot_front_laser_max 8.0 nohost 0\n",
        8.191,
        20,
    );
    let out = dir.join("out");
    let s = replay_log(&log, &out, None);
    assert_eq!(s.laser_max_range_source, "param", "{s:?}");
    assert_eq!(s.laser_max_range_m, Some(8.0));
    assert!(s.laser_max_range_note.contains("robot_front_laser_max"));
}

#[test]
fn the_classic_81_91_code_is_detected_and_the_default_used_without_one() {
    let dir = rig::scratch("poses", "classic");
    let log = open_room_log(&dir, "", 81.91, 20);
    let s = replay_log(&log, &dir.join("out"), None);
    assert_eq!(s.laser_max_range_source, "detected");
    assert_eq!(s.laser_max_range_m, Some(81.91));

    // A closed room: every beam hits something, no value repeats at the top.
    let dir = rig::scratch("poses", "closed");
    let mut text = String::new();
    for k in 0..20 {
        let _ = write!(text, "FLASER 3");
        for i in 0..3 {
            let _ = write!(text, " {:.3}", 1.0 + 0.013 * (k * 3 + i) as f64);
        }
        let t = 10.0 + 0.2 * k as f64;
        let _ = writeln!(text, " 0 0 0 0 0 0 {t:.6} synth {t:.6}");
    }
    let log = dir.join("closed.log");
    std::fs::write(&log, text).expect("write log");
    let s = replay_log(&log, &dir.join("out"), None);
    assert_eq!(s.laser_max_range_source, "default", "{s:?}");
    assert_eq!(s.laser_max_range_m, Some(80.0));
}

#[test]
fn a_far_wall_seen_by_many_beams_is_not_taken_for_a_code() {
    // 1000 readings at the top value, but 600 just below it: a wall many
    // beams see at nearly the same distance, not a code.
    let ev = NoReturnEvidence {
        readings: 100_000,
        top_m: 12.0,
        top_count: 1000,
    };
    assert_eq!(ev.detect(600), None);
    assert_eq!(ev.detect(10), Some(12.0));
    // Too few, or too small a share.
    let few = NoReturnEvidence {
        top_count: 19,
        ..ev
    };
    assert_eq!(few.detect(0), None);
    let rare = NoReturnEvidence {
        readings: 1_000_000,
        top_count: 900,
        ..ev
    };
    assert_eq!(rare.detect(0), None);
}

/// The MIT CSAIL log's odometry freezes for five scans and then jumps 85.5°
/// and 0.47 m in one 0.21 s step (the scan at 1134864967.894). The scans
/// there fit well turned about 15° from the scan before (laser-only replays
/// and GMapping agree); followed, the jump would fold the rest of the map.
/// The scan must win, and the disagreement be counted.
#[test]
fn the_csail_odometry_jump_is_outvoted_by_the_scan_and_reported() {
    let log = rig::test_data("mit-csail/mit-csail.clf.gz");
    let dir = rig::scratch("poses", "csail-jump");
    let out = dir.join("out");
    let s = replay_log(&log, &out, None);
    assert!(s.odometry_disagreements >= 1, "{s:?}");
    let est = fusemap::io::tum::read(&out.join("trajectory.tum")).expect("trajectory");
    let at = |t: f64| {
        est.iter()
            .min_by(|a, b| {
                (a.0.as_secs_f64() - t)
                    .abs()
                    .total_cmp(&(b.0.as_secs_f64() - t).abs())
            })
            .map(|p| p.1)
            .expect("poses")
    };
    let (before, after) = (at(1_134_864_967.684), at(1_134_864_967.894));
    let turn = before.between(&after).theta_rad.to_degrees();
    assert!(
        turn.abs() < 40.0,
        "turned {turn:.1}° at the jump (the odometry says 85.5°)"
    );
    // And nothing later undoes it: the heading a little after follows the
    // scans, not the jump (the odometry's heading differs by about 70°).
    let later = at(1_134_864_975.0);
    assert!(
        before.between(&later).theta_rad.to_degrees().abs() < 60.0,
        "{before:?} -> {later:?}"
    );
}

/// Simulated seconds of each world run below (as `fusemapd bench sim`).
const WORLD_RUN_S: f64 = 300.0;

/// The seeds each world is run on.
const WORLD_SEEDS: [u64; 3] = [1, 2, 3];

/// One run of the library world `name` with the shipped simulator config
/// (the robot's laser in mm mode, exploring) on `seed`, for at most
/// [`WORLD_RUN_S`]: its summary and the length of the true path, metres.
fn world_run(name: &str, seed: u64) -> (RunSummary, f64) {
    let cfg = rig::sim_config();
    assert_eq!(
        cfg.laser.unit,
        fusemap::hal::lms2xx::message::Unit::Mm,
        "the simulator runs the robot's laser"
    );
    let world = rig::library_world(name);
    let dir = rig::scratch("poses", &format!("world-{name}-{seed}"));
    let opts = rig::seeded(world, WORLD_RUN_S, seed, dir.clone());
    let o = run_sim(&cfg, &opts).unwrap_or_else(|e| panic!("{name} seed {seed}: {e:#}"));
    let distance: f64 = o
        .truth
        .windows(2)
        .map(|w| {
            let d = w[0].1.between(&w[1].1);
            d.x_m.hypot(d.y_m)
        })
        .sum();
    let _ = std::fs::remove_dir_all(&dir);
    let s = o.summary.sim.as_ref().expect("sim report");
    // The run is the robot's own (the shipped config explores): it lasts
    // the full time, or ends earlier with the building explored.
    let explored = o
        .summary
        .explore
        .as_ref()
        .is_some_and(|e| e.state == "explored");
    assert!(
        s.sim_time_s >= WORLD_RUN_S - 1.0 || explored,
        "{name} seed {seed}: neither explored nor the full {WORLD_RUN_S} s: {s:?}"
    );
    assert_eq!(s.collisions, 0, "{name} seed {seed}: {s:?}");
    assert_eq!(
        o.summary.mapping.poor_matches, 0,
        "{name} seed {seed}: {:?}",
        o.summary.mapping
    );
    // The simulated odometry never slips or jumps: a disagreement would be
    // a false alarm.
    assert_eq!(
        o.summary.mapping.odometry_disagreements, 0,
        "{name} seed {seed}: {:?}",
        o.summary.mapping
    );
    (o.summary, distance)
}

/// The share of the scans the summary counts as weakly constrained.
fn weak_share(s: &RunSummary) -> f64 {
    s.mapping.weakly_constrained_scans as f64 / s.mapping.scans.max(1) as f64
}

/// The default world (corridor, lab, glass door) with the robot's laser:
/// the corridor's far end is out of its reach, so along the corridor the
/// odometry carries the estimate. The target, RMS < 0.03 m and max
/// < 0.10 m on every seed; measured exploring 0.007-0.010 m and 0.013-0.018 m
/// on seeds 1-3 (`fusemapd bench sim --worlds default --seeds 1-3 --duration
/// 600`), following the wall for 300 s 0.006-0.009 m and 0.014-0.021 m. With the
/// matcher's default motion model, which gave a barely constraining scan
/// as much say as the odometry, 0.015-0.059 m and up to 0.124 m.
#[test]
fn the_default_world_with_the_robots_laser_holds_within_centimetres() {
    for seed in WORLD_SEEDS {
        let (summary, _) = world_run("default", seed);
        let s = summary.sim.as_ref().expect("sim report");
        assert!(
            s.trajectory_rms_m < 0.03 && s.trajectory_max_m < 0.10,
            "seed {seed}: rms {:.3} m, max {:.3} m",
            s.trajectory_rms_m,
            s.trajectory_max_m
        );
        // Walls in every direction nearly everywhere: about 2 % of the
        // scans are weakly constrained (the doorway, the corridor's ends).
        let w = weak_share(&summary);
        assert!(w < 0.10, "seed {seed}: {w:.3} weakly constrained");
    }
}

/// A run of a long corridor world on `seed`, held to the target for
/// long corridors: more than 40 m driven, trajectory RMS under 0.2 % of it.
fn corridor_run(name: &str, seed: u64) -> RunSummary {
    let (summary, distance) = world_run(name, seed);
    let s = summary.sim.as_ref().expect("sim report");
    assert!(distance > 40.0, "{name} seed {seed}: drove {distance:.1} m");
    let pct = 100.0 * s.trajectory_rms_m / distance;
    assert!(
        pct < 0.2,
        "{name} seed {seed}: rms {:.3} m = {pct:.3} % of {distance:.1} m",
        s.trajectory_rms_m
    );
    summary
}

/// A featureless 30 m corridor with a wall at its end, laser in mm mode:
/// until the end wall comes within 8.18 m nothing along the corridor is seen,
/// and the summary says so (weakly constrained scans, and σ of the scan alone
/// along its weakest direction of 0.9 m at the 90th percentile). The target for
/// long corridors, RMS < 0.2 % of the distance driven; measured exploring
/// 0.01-0.02 % (0.005-0.008 m over 43 m) on seeds 1-3, following the wall
/// 0.05-0.08 % (0.10-0.11 % with the default motion model).
#[test]
fn the_featureless_corridor_with_the_robots_laser_follows_the_odometry_along_it() {
    for seed in WORLD_SEEDS {
        let summary = corridor_run("featureless-corridor", seed);
        // About half of the scans see nothing along it (measured 0.50).
        let m = &summary.mapping;
        assert!(weak_share(&summary) > 0.3, "seed {seed}: {m:?}");
        assert!(m.weakest_sigma_p90_m > 0.5, "seed {seed}: {m:?}");
    }
}

/// A corridor of 40 m and more whose end returns nothing to the laser (the
/// issue's first failure: the estimate stayed at the start while the robot
/// drove 8 m). The target, RMS < 0.2 % of the distance driven on every seed;
/// measured exploring 0.03-0.08 % (0.022-0.066 m over 83-86 m) on seeds
/// 1-3, following the wall 0.15-0.18 % (0.68-0.81 % with the default motion
/// model).
#[test]
fn the_open_ended_corridor_with_the_robots_laser_stays_within_its_target() {
    for seed in WORLD_SEEDS {
        let summary = corridor_run("long-corridor-open", seed);
        // Some scans are reported weakly constrained: about 1 % exploring
        // down the corridor's middle, where the door recesses of both walls
        // are in reach (a fifth following the right wall at 0.8 m, which
        // sees the far wall's recesses only at a grazing angle).
        let m = &summary.mapping;
        assert!(m.weakly_constrained_scans > 0, "seed {seed}: {m:?}");
    }
}
