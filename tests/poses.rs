//! Poses that hold where the scan alone cannot: the laser's no-return value
//! of a CARMEN log (stated, detected, or the default), and the replays of
//! the shared benchmark logs that show the matcher's behaviour (skipped with
//! a message when `../shared/data` is absent).

use std::f64::consts::PI;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

use fusemap::hal::sample::Pose2;
use fusemap::io::carmen::NoReturnEvidence;
use fusemap::mapping::Occupancy;
use fusemap::replay::{self, ReplayOptions, ReplaySummary};

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("fusemap-poses-{}-{}", name, std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("scratch dir");
    d
}

type Seg = ((f64, f64), (f64, f64));

/// A 10 × 6 m room whose east wall has a 2 m opening onto nothing: the
/// beams through it see no return.
fn open_room() -> Vec<Seg> {
    vec![
        ((0.0, 0.0), (10.0, 0.0)),
        ((10.0, 0.0), (10.0, 2.0)),
        ((10.0, 4.0), (10.0, 6.0)),
        ((10.0, 6.0), (0.0, 6.0)),
        ((0.0, 6.0), (0.0, 0.0)),
        ((4.0, 2.5), (5.0, 2.5)),
    ]
}

fn cast(world: &[Seg], o: (f64, f64), a: f64) -> f64 {
    let d = (a.cos(), a.sin());
    let mut best = f64::INFINITY;
    for &(p, q) in world {
        let e = (q.0 - p.0, q.1 - p.1);
        let den = d.0 * e.1 - d.1 * e.0;
        if den.abs() < 1e-12 {
            continue;
        }
        let w = (p.0 - o.0, p.1 - o.1);
        let t = (w.0 * e.1 - w.1 * e.0) / den;
        let u = (w.0 * d.1 - w.1 * d.0) / den;
        if t > 1e-9 && (0.0..=1.0).contains(&u) && t < best {
            best = t;
        }
    }
    best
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
        let _ = write!(text, "FLASER 181");
        for i in 0..181 {
            let a = p.theta_rad - PI / 2.0 + (i as f64).to_radians();
            let r = cast(&world, (p.x_m, p.y_m), a);
            let r = if r.is_finite() { r } else { no_return_m };
            let _ = write!(text, " {r:.3}");
        }
        let _ = writeln!(
            text,
            " {0:.6} {1:.6} {2:.6} {0:.6} {1:.6} {2:.6} {3:.6} synth {3:.6}",
            p.x_m, p.y_m, p.theta_rad, t
        );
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
    let res = map.meta.resolution_m;
    (0..map.width * map.height)
        .filter(|i| {
            let (row, col) = (i / map.width, i % map.width);
            let x = map.meta.origin[0] + (col as f64 + 0.5) * res;
            let y = map.meta.origin[1] + ((map.height - 1 - row) as f64 + 0.5) * res;
            x > 10.2 && map.class_at(x, y) != Some(Occupancy::Unknown)
        })
        .count()
}

#[test]
fn a_logs_no_return_value_is_detected_and_never_mapped_as_a_wall() {
    // 50 m: below the 80 m FLASER default, as the ACES log writes it.
    let dir = scratch("detect50");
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
    let dir = scratch("param");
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
    let dir = scratch("classic");
    let log = open_room_log(&dir, "", 81.91, 20);
    let s = replay_log(&log, &dir.join("out"), None);
    assert_eq!(s.laser_max_range_source, "detected");
    assert_eq!(s.laser_max_range_m, Some(81.91));

    // A closed room: every beam hits something, no value repeats at the top.
    let dir = scratch("closed");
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
    let log = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/mit-csail/mit-csail.clf.gz");
    assert!(log.is_file(), "test data missing: {}", log.display());
    let dir = scratch("csail-jump");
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
