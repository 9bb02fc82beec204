//! Scan matching and log replay end to end: synthetic CARMEN logs written by
//! the test (a room of segments, scans ray-cast at known poses, odometry
//! with chosen errors) replayed through `fusemap::replay` with the ground
//! truth known; and the Intel 910-scan subset scored against its relations
//! (Kümmerle et al. 2009) under a regression bound.

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

use fusemap::hal::sample::{wrap_angle, Pose2, Stamp};
use fusemap::io::{eval, tum};
use fusemap::pipeline::{Pipeline, PipelineConfig};
use fusemap::replay::{self, ReplayOptions};

use crate::rig::{self, wall, Fan, Hits, Seg};

/// A 16 × 10 m room with an inner wall, pillars and a nook: no direction
/// along which a scan slides freely.
fn room() -> Vec<Seg> {
    let mut w: Vec<Seg> = rig::walls(&[
        ((0.0, 0.0), (16.0, 0.0)),
        ((16.0, 0.0), (16.0, 10.0)),
        ((16.0, 10.0), (0.0, 10.0)),
        ((0.0, 10.0), (0.0, 0.0)),
        ((5.0, 4.0), (11.0, 4.0)),
        ((11.0, 4.0), (11.0, 6.0)),
        ((5.0, 6.0), (8.0, 6.0)),
        ((3.0, 10.0), (3.0, 8.5)),
        ((13.0, 0.0), (13.0, 1.5)),
    ]);
    for &(cx, cy) in &[(2.0, 2.0), (14.0, 8.0), (8.0, 8.5), (14.6, 5.0)] {
        let r = 0.2;
        w.push(wall((cx - r, cy - r), (cx + r, cy - r)));
        w.push(wall((cx + r, cy - r), (cx + r, cy + r)));
        w.push(wall((cx + r, cy + r), (cx - r, cy + r)));
        w.push(wall((cx - r, cy + r), (cx - r, cy - r)));
    }
    w
}

/// Deterministic noise in [−1, 1].
struct Noise(u64);
impl Noise {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
    }
}

/// Poses around the inner wall, `step_m` apart, turning at the corners.
fn path(step_m: f64) -> Vec<Pose2> {
    let corners: [(f64, f64); 5] = [(2.5, 2.5), (13.5, 2.5), (13.5, 7.5), (2.5, 7.5), (2.5, 2.5)];
    let mut out = Vec::new();
    for w in corners.windows(2) {
        let (a, b) = (w[0], w[1]);
        let len = (b.0 - a.0).hypot(b.1 - a.1);
        let th = (b.1 - a.1).atan2(b.0 - a.0);
        let n = (len / step_m).round() as usize;
        // Turn on the spot towards the new heading, 15° per scan.
        if let Some(prev) = out.last().copied() {
            let prev: Pose2 = prev;
            let turn = wrap_angle(th - prev.theta_rad);
            let m = (turn.abs() / 15f64.to_radians()).ceil() as usize;
            for k in 1..m {
                let t = prev.theta_rad + turn * k as f64 / m as f64;
                out.push(Pose2::new(a.0, a.1, wrap_angle(t)));
            }
        }
        for k in 0..n {
            let f = k as f64 / n as f64;
            out.push(Pose2::new(a.0 + f * (b.0 - a.0), a.1 + f * (b.1 - a.1), th));
        }
    }
    out
}

/// How the synthetic log is made.
struct LogSpec {
    step_m: f64,
    /// Odometry scale error (1 = exact) and heading drift per metre, rad.
    odom_scale: f64,
    odom_drift_rad_per_m: f64,
    /// Per-step odometry noise, metres and radians (uniform half-widths).
    odom_noise_m: f64,
    odom_noise_rad: f64,
    /// Range noise, metres (uniform half-width).
    range_noise_m: f64,
    /// Moving "people": discs that walk through the room.
    people: usize,
}

impl Default for LogSpec {
    fn default() -> Self {
        LogSpec {
            step_m: 0.15,
            odom_scale: 1.0,
            odom_drift_rad_per_m: 0.0,
            odom_noise_m: 0.01,
            odom_noise_rad: 0.005,
            range_noise_m: 0.01,
            people: 0,
        }
    }
}

/// Writes the log; returns its path and the true pose per scan stamp.
fn write_log(dir: &Path, spec: &LogSpec) -> (PathBuf, Vec<(Stamp, Pose2)>) {
    let world = room();
    let truth = path(spec.step_m);
    let mut noise = Noise(7);
    let mut odom = truth[0];
    let mut text = String::from("# synthetic log written by tests/replay.rs\n");
    let mut out = Vec::new();
    for (k, p) in truth.iter().enumerate() {
        if k > 0 {
            let inc = truth[k - 1].between(p);
            let d = inc.x_m.hypot(inc.y_m);
            let bad = Pose2::new(
                inc.x_m * spec.odom_scale + spec.odom_noise_m * noise.next(),
                inc.y_m * spec.odom_scale + spec.odom_noise_m * noise.next(),
                inc.theta_rad + spec.odom_drift_rad_per_m * d + spec.odom_noise_rad * noise.next(),
            );
            odom = odom.compose(&bad);
        }
        let t = 1000.0 + 0.2 * k as f64;
        let mut w = world.clone();
        for j in 0..spec.people {
            // Each person walks back and forth near the robot's path.
            let phase = 0.3 * k as f64 + j as f64 * 2.0;
            let cx = p.x_m + 1.2 * phase.cos() + 0.5;
            let cy = p.y_m + 0.8 * phase.sin();
            let r = 0.25;
            w.push(wall((cx - r, cy - r), (cx + r, cy + r)));
            w.push(wall((cx - r, cy + r), (cx + r, cy - r)));
        }
        // One FLASER line: 181 beams over 180°, the laser at the robot's
        // centre, no return written as 81.91 m (and nothing beyond it).
        let ranges: Vec<f64> = Fan::flaser()
            .ranges(&w, p, Hits::PastOrigin, |_| true)
            .into_iter()
            .map(|r| {
                if r.is_finite() {
                    r + spec.range_noise_m * noise.next()
                } else {
                    81.91
                }
            })
            .collect();
        text.push_str(&rig::flaser_line(&ranges, &odom, &odom, t, 81.91));
        text.push('\n');
        out.push((Stamp::from_secs_f64(t), *p));
    }
    let path = dir.join("synthetic.log");
    std::fs::write(&path, text).expect("write log");
    (path, out)
}

/// Largest and mean position error, and largest heading error (rad), of a
/// trajectory against the truth (same frame: the map starts at the first
/// odometry pose, which is the first true pose).
fn errors(est: &[(Stamp, Pose2)], truth: &[(Stamp, Pose2)]) -> (f64, f64, f64) {
    assert_eq!(est.len(), truth.len());
    let mut max = 0.0f64;
    let mut sum = 0.0;
    let mut rot = 0.0f64;
    // Laser-only mode starts its map frame at the identity: compare in the
    // truth's frame, aligned at the first scan.
    let align = truth[0].1.compose(&est[0].1.inverse());
    for ((t1, e), (t2, g)) in est.iter().zip(truth) {
        assert_eq!(t1, t2);
        let e = align.compose(e);
        let d = (e.x_m - g.x_m).hypot(e.y_m - g.y_m);
        max = max.max(d);
        sum += d;
        rot = rot.max(wrap_angle(e.theta_rad - g.theta_rad).abs());
    }
    (max, sum / est.len() as f64, rot)
}

fn replay_spec(
    name: &str,
    spec: &LogSpec,
    use_odometry: bool,
) -> (replay::ReplaySummary, f64, f64, f64, PathBuf) {
    let dir = rig::scratch("replay", name);
    let (log, truth) = write_log(&dir, spec);
    let out = dir.join("out");
    let mut opts = ReplayOptions::new(&log, &out);
    opts.pipeline.use_odometry = use_odometry;
    let summary = replay::run(&opts, &AtomicBool::new(false)).expect("replay");
    let est = tum::read(&out.join("trajectory.tum")).expect("trajectory");
    let (max, mean, rot) = errors(&est, &truth);
    (summary, max, mean, rot, out)
}

#[test]
fn synthetic_replay_tracks_ground_truth_within_centimetres() {
    let (s, max, mean, rot, out) = replay_spec("plain", &LogSpec::default(), true);
    assert!(max < 0.03 && mean < 0.015, "max {max} mean {mean}");
    assert!(rot < 0.015, "heading error {rot}");
    assert_eq!(s.poor_matches, 0, "{s:?}");
    assert_eq!(s.odometry, "laser_lines");
    for f in [
        "laser.pgm",
        "laser.yaml",
        "map.png",
        "trajectory.tum",
        "summary.json",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    // No sonar in the log: no fused map.
    assert!(!out.join("fused.pgm").exists());
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).expect("summary"))
            .expect("summary is JSON");
    assert_eq!(json["scans"].as_u64(), Some(s.scans));
    assert!(json["real_time_factor"].as_f64().is_some_and(|x| x > 0.0));
}

#[test]
fn synthetic_replay_recovers_from_drifting_odometry() {
    // 8 % scale error and 6° of heading drift per metre: raw odometry ends
    // metres away after the 32 m loop.
    let spec = LogSpec {
        odom_scale: 1.08,
        odom_drift_rad_per_m: 6f64.to_radians(),
        ..LogSpec::default()
    };
    let (s, max, mean, rot, _) = replay_spec("drift", &spec, true);
    assert!(max < 0.05 && mean < 0.02, "max {max} mean {mean}");
    assert!(rot < 0.015, "heading error {rot}");
    assert_eq!(s.poor_matches, 0);
}

#[test]
fn synthetic_replay_converges_with_long_steps_between_scans() {
    // 0.7 m between scans, with noisy odometry (±10 cm, ±3° per step).
    let spec = LogSpec {
        step_m: 0.7,
        odom_noise_m: 0.1,
        odom_noise_rad: 3f64.to_radians(),
        ..LogSpec::default()
    };
    let (_, max, mean, rot, _) = replay_spec("long-steps", &spec, true);
    assert!(max < 0.05 && mean < 0.03, "max {max} mean {mean}");
    assert!(rot < 0.015, "heading error {rot}");
}

#[test]
fn synthetic_replay_ignores_people_walking_near_the_robot() {
    let spec = LogSpec {
        people: 2,
        ..LogSpec::default()
    };
    // Two 0.7 m crosses walking within 1.5 m of the robot, hiding part of
    // every scan and never in the map for long: the pose stays within about
    // a tenth of a metre (measured 0.10 m max, 0.04 m mean).
    let (s, max, mean, _, _) = replay_spec("people", &spec, true);
    assert!(max < 0.15 && mean < 0.06, "max {max} mean {mean}");
    assert_eq!(s.poor_matches, 0);
}

#[test]
fn synthetic_replay_without_odometry_uses_constant_velocity() {
    // The odometry in the log is badly wrong; laser-only mode never reads it.
    let spec = LogSpec {
        odom_scale: 1.5,
        odom_drift_rad_per_m: 0.3,
        ..LogSpec::default()
    };
    let (s, max, mean, _, _) = replay_spec("laser-only", &spec, false);
    assert!(max < 0.05 && mean < 0.02, "max {max} mean {mean}");
    assert_eq!(s.odometry, "none");
}

#[test]
fn poor_match_falls_back_to_the_prediction_and_is_flagged() {
    let world = room();
    let scan_at = |p: &Pose2, w: &[Seg], t: f64| Fan::flaser().scan(w, p, Stamp::from_secs_f64(t));
    let mut pl = Pipeline::new(PipelineConfig::default());
    let truth = path(0.15);
    for (k, p) in truth.iter().take(10).enumerate() {
        let o = pl.on_scan(&scan_at(p, &world, k as f64 * 0.2), Some(*p));
        assert!(!o.poor_match, "scan {k}");
    }
    // A scan of somewhere else entirely (a tiny closet): nothing fits.
    let closet: Vec<Seg> = rig::walls(&[
        ((-0.6, -0.5), (0.9, -0.7)),
        ((0.9, -0.7), (0.5, 0.8)),
        ((0.5, 0.8), (-0.6, -0.5)),
    ]);
    let p = truth[10];
    let local = Pose2::IDENTITY;
    let o = pl.on_scan(&scan_at(&local, &closet, 2.0), Some(p));
    assert!(o.poor_match, "quality {}", o.quality);
    assert_eq!(o.pose, o.detail.predicted);
    // The prediction is the last estimate moved by the odometry increment.
    assert!((o.pose.x_m - p.x_m).abs() < 0.02 && (o.pose.y_m - p.y_m).abs() < 0.02);
    assert_eq!(pl.stats().poor_matches, 1);
}

#[test]
fn malformed_line_is_skipped_and_counted_or_stops_a_strict_replay() {
    let dir = rig::scratch("replay", "malformed");
    let (log, _) = write_log(
        &dir,
        &LogSpec {
            step_m: 1.0,
            ..LogSpec::default()
        },
    );
    let mut text = std::fs::read_to_string(&log).expect("log");
    // Line 3 of the file: a truncated FLASER; plus an unknown message.
    let mut lines: Vec<&str> = text.lines().collect();
    lines.insert(2, "FLASER 181 1.0 2.0");
    lines.insert(3, "NEFF 1 2 3");
    text = lines.join("\n");
    std::fs::write(&log, text).expect("write");
    let out = dir.join("out");
    let s = replay::run(&ReplayOptions::new(&log, &out), &AtomicBool::new(false)).expect("lenient");
    assert_eq!(s.malformed_lines, 1);
    assert_eq!(s.unknown_lines, 1);
    assert!(s.malformed[0].starts_with("line 3:"), "{:?}", s.malformed);
    let strict_out = dir.join("strict-out");
    let mut opts = ReplayOptions::new(&log, &strict_out);
    opts.strict = true;
    let err = replay::run(&opts, &AtomicBool::new(false)).expect_err("strict stops");
    let msg = format!("{err:#}");
    assert!(msg.contains("line 3"), "{msg}");
    assert!(msg.contains("nothing written"), "{msg}");
    assert!(!strict_out.exists());
}

#[test]
fn stop_request_still_writes_outputs() {
    let dir = rig::scratch("replay", "stop");
    let (log, _) = write_log(&dir, &LogSpec::default());
    let out = dir.join("out");
    let s = replay::run(&ReplayOptions::new(&log, &out), &AtomicBool::new(true)).expect("replay");
    assert!(s.interrupted);
    assert_eq!(s.scans, 0);
    assert!(out.join("summary.json").is_file() && out.join("trajectory.tum").is_file());
}

/// Regression bound on the Intel 910-scan subset with raw odometry: measured
/// 0.0202 ± 0.0172 m and 0.360 ± 0.315° (0.0200 m and 0.352° before wide
/// searches priced their look-alikes, 0.0191 m and 0.311° before scan
/// points in seen-free places stayed out of the local map, 0.0205 m before
/// the scan's information was fused with the motion model; the replay is
/// deterministic; the command is in BENCHMARKS.md), bound 0.030 m and 0.5°. Scored with window 0: the 90 relations whose timestamps are
/// exactly scans of the subset, the set on which GMapping scores 0.036 m (a
/// 0.001 s window would add 8 relations of scans outside the subset).
#[test]
fn intel_subset_replay_stays_under_its_regression_bound() {
    let dir = rig::scratch("replay", "intel");
    let out = dir.join("out");
    let log = rig::test_data("intel/intel-subset910-raw.clf.gz");
    let s = replay::run(&ReplayOptions::new(&log, &out), &AtomicBool::new(false)).expect("replay");
    assert_eq!(s.scans, 910);
    let est = tum::read(&out.join("trajectory.tum")).expect("trajectory");
    let rels = eval::read_relations(&rig::test_data("intel/intel.relations")).expect("relations");
    let r = eval::evaluate(&est, &rels, 0.0, 0.0);
    assert_eq!(r.used, 90);
    assert!(
        r.trans_m.mean < 0.030,
        "translational error {} m",
        r.trans_m.mean
    );
    assert!(
        r.rot_deg.mean < 0.5,
        "rotational error {} deg",
        r.rot_deg.mean
    );
}

/// ACES (tests/data/SOURCE.md): 440 scans thinned to one about every metre
/// or 2-4 s, turns of up to 78° between two, replayed laser only, so the
/// prediction is a constant-velocity guess over seconds. Scored against the
/// log's own GMapping-corrected poses after a rigid alignment; the bound is
/// the target (0.3 m). Measured 0.090 m RMS, 0.24 m max
/// (BENCHMARKS.md); before the wide search priced its look-alikes, 36 m.
#[test]
fn aces_laser_only_follows_the_logs_own_poses() {
    let dir = rig::scratch("replay", "aces");
    let out = dir.join("out");
    let log = rig::test_data("aces/aces-corrected.log.gz");
    let mut opts = ReplayOptions::new(&log, &out);
    opts.pipeline.use_odometry = false;
    let s = replay::run(&opts, &AtomicBool::new(false)).expect("replay");
    assert_eq!(s.scans, 440);
    let est = tum::read(&out.join("trajectory.tum")).expect("trajectory");
    let reference = eval::read_trajectory(&log).expect("the log's poses");
    let r = eval::absolute_error(&est, &reference, 0.001);
    assert_eq!(r.used, 440);
    assert!(r.rms_m < 0.3, "{r:?}");
}
