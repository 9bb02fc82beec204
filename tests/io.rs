//! CARMEN log reading, TUM trajectories and the relation metric, against
//! hand-written lines (values worked by hand) and the published Intel figures
//! (Kümmerle et al. 2009; `tests/data/SOURCE.md`).

use std::f64::consts::{FRAC_PI_2, FRAC_PI_4, PI};
use std::io::{Read, Write};
use std::path::Path;

use fusemap::hal::{BeamStatus, Pose2, SonarStatus, Stamp};
use fusemap::io::carmen::{
    CarmenOptions, CarmenReader, LaserKind, LineErrorKind, OdomSource, OdometryTrack, Record,
};
use fusemap::io::{eval, tum};

use crate::rig;

fn read_all(text: &str, opts: &CarmenOptions) -> (Vec<Record>, CarmenReader) {
    let mut r = CarmenReader::from_reader(std::io::Cursor::new(text.as_bytes().to_vec()), opts)
        .expect("open");
    let recs = r
        .by_ref()
        .map(|x| x.expect("well-formed log"))
        .collect::<Vec<_>>();
    (recs, r)
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

const SAMPLE: &str = "\
# CARMEN Logfile
PARAM robot_frontlaser_offset 0.12 nohost 0
FLASER 5 1.00 2.50 81.83 0.00 3.25 1.0 2.0 0.5 1.1 2.1 0.6 976052890.244111 intel 976052890.300000
ROBOTLASER1 0 -1.5 3.0 0.017453 81.9 0.01 0 3 1.000 81.900 2.000 2 0.5 0.7 1.0 2.1 1.5707963267948966 1.0 2.0 1.5707963267948966 0.3 0.1 0.5 0.2 0.0 100.5 b21 100.6
RAWLASER1 0 -1.5 3.0 0.017453 8.0 0.01 0 2 7.99 8.00 0 101.25 b21 101.26
ODOM 1.5 -0.5 3.0 0.2 -0.1 0.05 100.000001 b21 100.5

NEFF 15
SONAR 0.2618 3 0.50 5.00 6.20 0.1 0.0 0.0 0.0 0.1 1.25 -0.1 0.0 -1.25 200.25 magellan 200.3
TRUEPOS 0 0 0 0 0 0 1 h 1
NEFF 14.8
";

#[test]
fn sample_lines_of_each_type_parse_to_hand_checked_values() {
    let (recs, reader) = read_all(SAMPLE, &CarmenOptions::default());
    assert_eq!(recs.len(), 7, "{recs:#?}");

    assert!(matches!(&recs[0], Record::Comment { line: 1, text } if text == "CARMEN Logfile"));
    assert!(
        matches!(&recs[1], Record::Param { line: 2, name, value } if name == "robot_frontlaser_offset" && value == "0.12")
    );

    // FLASER: 5 beams spread over 180°, so 45° apart from −90°.
    let Record::Laser(fl) = &recs[2] else {
        panic!("not a laser: {:?}", recs[2])
    };
    assert_eq!(fl.kind, LaserKind::Flaser);
    assert_eq!(fl.line, 3);
    assert_eq!(
        fl.scan.stamp,
        Stamp(976_052_890_244_111_000),
        "ipc timestamp"
    );
    assert_eq!(fl.logger_stamp, Stamp(976_052_890_300_000_000));
    assert_eq!(fl.host, "intel");
    assert!(close(fl.scan.angle_min_rad, -FRAC_PI_2, 1e-15));
    assert!(close(fl.scan.angle_increment_rad, FRAC_PI_4, 1e-15));
    assert!(close(fl.scan.beam_angle_rad(2), 0.0, 1e-15));
    assert_eq!(fl.scan.max_range_m, 80.0);
    assert_eq!(
        fl.scan.status,
        vec![
            BeamStatus::Valid,
            BeamStatus::Valid,
            BeamStatus::NoReturn,
            BeamStatus::Error,
            BeamStatus::Valid
        ]
    );
    assert_eq!(fl.scan.ranges_m[..3], [1.0, 2.5, 80.0]);
    assert!(fl.scan.ranges_m[3].is_nan());
    assert_eq!(fl.scan.ranges_m[4], 3.25);
    assert_eq!(fl.laser_pose, Some(Pose2::new(1.0, 2.0, 0.5)));
    assert_eq!(fl.odom_pose, Some(Pose2::new(1.1, 2.1, 0.6)));
    // The mount comes from the PARAM line before it.
    assert_eq!(fl.scan.mount, Pose2::new(0.12, 0.0, 0.0));

    // ROBOTLASER1: robot at (1, 2) facing +y, laser at (1, 2.1): 0.1 m ahead.
    let Record::Laser(rl) = &recs[3] else {
        panic!("not a laser: {:?}", recs[3])
    };
    assert_eq!(rl.kind, LaserKind::RobotLaser1);
    assert_eq!(rl.scan.stamp, Stamp(100_500_000_000));
    assert!(close(rl.scan.angle_min_rad, -1.5, 1e-12));
    assert!(close(rl.scan.angle_increment_rad, 0.017453, 1e-12));
    assert!(close(f64::from(rl.scan.max_range_m), 81.9, 1e-5));
    assert_eq!(
        rl.scan.status,
        vec![BeamStatus::Valid, BeamStatus::NoReturn, BeamStatus::Valid]
    );
    assert_eq!(rl.remissions, vec![0.5, 0.7]);
    let m = rl.scan.mount;
    assert!(
        close(m.x_m, 0.1, 1e-12) && close(m.y_m, 0.0, 1e-12) && close(m.theta_rad, 0.0, 1e-12),
        "{m:?}"
    );
    assert_eq!(rl.odom_pose, Some(Pose2::new(1.0, 2.0, FRAC_PI_2)));
    assert_eq!((rl.tv_mps, rl.rv_radps), (Some(0.3), Some(0.1)));

    // RAWLASER1: its own max range of 8 m, no poses.
    let Record::Laser(raw) = &recs[4] else {
        panic!("not a laser: {:?}", recs[4])
    };
    assert_eq!(raw.kind, LaserKind::RawLaser1);
    assert_eq!(raw.scan.stamp, Stamp(101_250_000_000));
    assert_eq!(
        raw.scan.status,
        vec![BeamStatus::Valid, BeamStatus::NoReturn]
    );
    assert_eq!(raw.laser_pose, None);
    assert_eq!(raw.scan.mount, Pose2::IDENTITY);

    let Record::Odom(od) = &recs[5] else {
        panic!("not odometry: {:?}", recs[5])
    };
    assert_eq!(od.line, 6);
    assert_eq!(od.odometry.stamp, Stamp(100_000_001_000));
    assert_eq!(od.odometry.pose, Pose2::new(1.5, -0.5, 3.0));
    assert_eq!((od.odometry.v_mps, od.odometry.omega_radps), (0.2, -0.1));
    assert_eq!(od.accel_mps2, 0.05);

    // SONAR: 5.00 is at the 5 m default max range, 6.20 past it: no echo.
    let Record::Sonar(so) = &recs[6] else {
        panic!("not sonar: {:?}", recs[6])
    };
    assert_eq!(so.line, 9);
    assert_eq!(so.sweep.stamp, Stamp(200_250_000_000));
    assert!(close(so.cone_angle_rad, 0.2618, 1e-12));
    let r = &so.sweep.readings;
    assert_eq!(r.len(), 3);
    assert_eq!(
        (r[0].index, r[0].range_m, r[0].status),
        (0, 0.5, SonarStatus::Echo)
    );
    assert_eq!((r[1].range_m, r[1].status), (5.0, SonarStatus::NoEcho));
    assert_eq!(
        (r[2].index, r[2].range_m, r[2].status),
        (2, 5.0, SonarStatus::NoEcho)
    );
    assert_eq!(r[1].mount, Pose2::new(0.0, 0.1, 1.25));
    assert!(r.iter().all(|x| x.stamp == so.sweep.stamp));

    let c = reader.counts();
    assert_eq!(c.lines, 11);
    assert_eq!(
        (c.flaser, c.robotlaser1, c.rawlaser1, c.odom, c.sonar),
        (1, 1, 1, 1, 1)
    );
    assert_eq!((c.param, c.comment, c.blank, c.malformed), (1, 1, 1, 0));
    assert_eq!(c.unknown, 3, "two NEFF and one TRUEPOS");
    assert_eq!(c.unknown_by_name.get("NEFF"), Some(&2));
    assert_eq!(c.unknown_by_name.get("TRUEPOS"), Some(&1));
}

#[test]
fn configured_max_ranges_override_the_defaults() {
    let opts = CarmenOptions {
        laser_max_range_m: Some(2.0),
        sonar_max_range_m: 0.4,
        strict: false,
    };
    let (recs, _) = read_all(SAMPLE, &opts);
    let Record::Laser(fl) = &recs[2] else {
        panic!("not a laser")
    };
    // 2.50, 81.83 and 3.25 are all past 2 m now.
    assert_eq!(
        fl.scan.status,
        vec![
            BeamStatus::Valid,
            BeamStatus::NoReturn,
            BeamStatus::NoReturn,
            BeamStatus::Error,
            BeamStatus::NoReturn
        ]
    );
    assert_eq!(fl.scan.ranges_m[1], 2.0);
    // The override wins over RAWLASER1's logged 8 m as well.
    let Record::Laser(raw) = &recs[4] else {
        panic!("not a laser")
    };
    assert_eq!(raw.scan.max_range_m, 2.0);
    assert_eq!(raw.scan.status, vec![BeamStatus::NoReturn; 2]);
    let Record::Sonar(so) = &recs[6] else {
        panic!("not sonar")
    };
    assert!(so
        .sweep
        .readings
        .iter()
        .all(|r| r.status == SonarStatus::NoEcho && r.range_m == 0.4));
}

const BAD: &str = "\
ODOM 0 0 0 0 0 0 1.0 h 1.0
ODOM 1 0 0 0 0 0 2.0 h 2.0
FLASER 3 1.0 2.0
ODOM 2 0 zero 0 0 0 3.0 h 3.0
ODOM 3 0 0 0 0 0 4.0 h 4.0 extra
ODOM 4 0 0 0 0 0 5.0 h 5.0
";

#[test]
fn malformed_lines_name_their_line_and_reading_goes_on() {
    let r = CarmenReader::from_reader(
        std::io::Cursor::new(BAD.as_bytes().to_vec()),
        &CarmenOptions::default(),
    )
    .expect("open");
    let items: Vec<_> = r.collect();
    assert_eq!(items.len(), 6);
    let errs: Vec<_> = items.iter().filter_map(|x| x.as_ref().err()).collect();
    assert_eq!(
        errs.iter().map(|e| e.line).collect::<Vec<_>>(),
        vec![3, 4, 5]
    );
    // Truncated FLASER: 3 readings need 1 + 1 + 3 + 9 = 14 tokens.
    assert!(
        matches!(
            errs[0].kind,
            LineErrorKind::WrongTokenCount {
                message: "FLASER",
                expected: 14,
                found: 4
            }
        ),
        "{}",
        errs[0]
    );
    let msg = errs[1].to_string();
    assert!(
        msg.starts_with("line 4:") && msg.contains("theta") && msg.contains("zero"),
        "{msg}"
    );
    assert!(errs[2].to_string().starts_with("line 5: ODOM: expected"));
    assert!(matches!(&items[5], Ok(Record::Odom(o)) if o.line == 6));
}

#[test]
fn strict_reading_stops_at_the_first_malformed_line() {
    let opts = CarmenOptions {
        strict: true,
        ..CarmenOptions::default()
    };
    let mut r = CarmenReader::from_reader(std::io::Cursor::new(BAD.as_bytes().to_vec()), &opts)
        .expect("open");
    let items: Vec<_> = r.by_ref().collect();
    assert_eq!(items.len(), 3);
    assert!(items[0].is_ok() && items[1].is_ok());
    assert_eq!(items[2].as_ref().err().map(|e| e.line), Some(3));
    assert_eq!(r.counts().malformed, 1);
    assert_eq!(r.counts().odom, 2);
}

#[test]
fn non_utf8_and_overlong_lines_are_errors_not_panics() {
    let mut bytes = b"ODOM 0 0 0 0 0 0 1.0 h 1.0\nFLASER \xff\xfe\n".to_vec();
    bytes.extend(std::iter::repeat_n(
        b'7',
        fusemap::io::carmen::MAX_LINE_BYTES + 10,
    ));
    bytes.extend(b"\nODOM 1 0 0 0 0 0 2.0 h 2.0\n");
    let r = CarmenReader::from_reader(std::io::Cursor::new(bytes), &CarmenOptions::default())
        .expect("open");
    let items: Vec<_> = r.collect();
    assert_eq!(items.len(), 4);
    assert!(matches!(
        items[1].as_ref().err().map(|e| (e.line, &e.kind)),
        Some((2, LineErrorKind::NotUtf8))
    ));
    assert!(matches!(
        items[2].as_ref().err().map(|e| (e.line, &e.kind)),
        Some((3, LineErrorKind::TooLong { .. }))
    ));
    assert!(matches!(&items[3], Ok(Record::Odom(o)) if o.line == 4));
}

#[test]
fn gzip_log_reads_the_same_as_plain() {
    let d = rig::scratch("io", "gz");
    let gz_path = d.join("sample.log.gz");
    let mut enc = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    enc.write_all(SAMPLE.as_bytes()).expect("compress");
    std::fs::write(&gz_path, enc.finish().expect("finish")).expect("write gz");
    let plain_path = d.join("sample.log");
    std::fs::write(&plain_path, SAMPLE).expect("write plain");

    let opts = CarmenOptions::default();
    let from_gz: Vec<_> = CarmenReader::open(&gz_path, &opts)
        .expect("open gz")
        .map(|r| r.expect("record"))
        .collect();
    let from_plain: Vec<_> = CarmenReader::open(&plain_path, &opts)
        .expect("open plain")
        .map(|r| r.expect("record"))
        .collect();
    assert_eq!(from_gz.len(), 7);
    // NaN ranges make PartialEq fail on equal scans; compare the debug text.
    assert_eq!(format!("{from_gz:?}"), format!("{from_plain:?}"));
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn tum_round_trip_keeps_the_logs_microseconds() {
    let d = rig::scratch("io", "tum");
    let p = d.join("trajectory.tum");
    let traj = vec![
        (
            Stamp(976_052_890_244_111_000),
            Pose2::new(0.600266, -0.0320327, -0.354665),
        ),
        (Stamp(976_052_890_244_112_000), Pose2::new(-12.5, 3.0, 3.1)),
        (Stamp(1_134_864_629_901_234_000), Pose2::new(0.0, 0.0, -3.1)),
    ];
    tum::write(&p, &traj).expect("write");
    let text = std::fs::read_to_string(&p).expect("read text");
    let first = text.lines().next().expect("a line");
    assert!(
        first.starts_with("976052890.244111 0.600266 -0.032033 0.000000 "),
        "{first}"
    );
    let back = tum::read(&p).expect("read");
    assert_eq!(back.len(), 3);
    for ((t0, p0), (t1, p1)) in traj.iter().zip(&back) {
        assert_eq!(t0, t1, "timestamps exact to the microsecond");
        assert!(close(p0.x_m, p1.x_m, 1e-6) && close(p0.y_m, p1.y_m, 1e-6));
        assert!(
            fusemap::hal::sample::wrap_angle(p0.theta_rad - p1.theta_rad).abs() < 1e-8,
            "{p0:?} {p1:?}"
        );
    }
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn odometry_interpolates_linearly_and_along_the_short_arc() {
    let s = |ms: i64| Stamp(ms * 1_000_000);
    let deg = |d: f64| d.to_radians();
    let track = OdometryTrack::new(vec![
        (s(2000), Pose2::new(2.0, 4.0, deg(-170.0))),
        (s(0), Pose2::new(0.0, 0.0, deg(170.0))),
        (s(3000), Pose2::new(2.0, 4.0, deg(-170.0))),
    ]);
    assert_eq!(track.len(), 3, "sorted, out-of-order sample kept");
    // Halfway: (1, 2), and 180° (the short way through ±180°, not 0°).
    let p = track.at(s(1000)).expect("inside");
    assert!(close(p.x_m, 1.0, 1e-12) && close(p.y_m, 2.0, 1e-12));
    assert!(close(p.theta_rad.abs(), PI, 1e-12), "{p:?}");
    let p = track.at(s(500)).expect("inside");
    assert!(close(p.x_m, 0.5, 1e-12) && close(p.y_m, 1.0, 1e-12));
    assert!(close(p.theta_rad, deg(175.0), 1e-12), "{p:?}");
    let p = track.at(s(1500)).expect("inside");
    assert!(close(p.theta_rad, deg(-175.0), 1e-12), "{p:?}");
    assert_eq!(track.at(s(2000)), Some(Pose2::new(2.0, 4.0, deg(-170.0))));
    assert_eq!(track.at(s(-1)), None);
    assert_eq!(track.at(s(3001)), None);
}

#[test]
fn odometry_track_picks_odom_lines_or_laser_poses() {
    let (recs, _) = read_all(SAMPLE, &CarmenOptions::default());
    let auto = OdometryTrack::from_records(&recs, OdomSource::Auto);
    assert_eq!(
        auto.samples(),
        &[(Stamp(100_000_001_000), Pose2::new(1.5, -0.5, 3.0))]
    );
    let lasers = OdometryTrack::from_records(&recs, OdomSource::LaserLines);
    assert_eq!(
        lasers.samples(),
        &[
            (Stamp(100_500_000_000), Pose2::new(1.0, 2.0, FRAC_PI_2)),
            (Stamp(976_052_890_244_111_000), Pose2::new(1.1, 2.1, 0.6)),
        ]
    );
    let (no_odom, _) = read_all(
        "FLASER 1 1.0 0 0 0 5 6 0.25 10.0 h 10.0\nFLASER 1 1.0 0 0 0 7 6 0.5 11.0 h 11.0\n",
        &CarmenOptions::default(),
    );
    let t = OdometryTrack::from_records(&no_odom, OdomSource::Auto);
    let p = t.at(Stamp(10_500_000_000)).expect("inside");
    assert!(close(p.x_m, 6.0, 1e-12) && close(p.theta_rad, 0.375, 1e-12));
}

/// The scans of the Intel 910-scan subset JSON, as (stamp, pose), written to
/// a TUM file so the evaluation goes through the same path as the CLI.
fn intel_json_to_tum(json_gz: &Path, out: &Path) -> usize {
    let mut text = String::new();
    flate2::read::GzDecoder::new(std::fs::File::open(json_gz).expect("open json"))
        .read_to_string(&mut text)
        .expect("gunzip json");
    let v: serde_json::Value = serde_json::from_str(&text).expect("json");
    let map = v["map"].as_object().expect("a \"map\" object");
    let mut traj: Vec<(Stamp, Pose2)> = map
        .iter()
        .map(|(k, p)| {
            let num = |f: &str| p[f].as_f64().unwrap_or_else(|| panic!("{k}: no {f}"));
            (
                fusemap::io::carmen::parse_stamp(k).expect("epoch key"),
                Pose2::new(num("x"), num("y"), num("theta")),
            )
        })
        .collect();
    traj.sort_by_key(|s| s.0);
    tum::write(out, &traj).expect("write tum");
    traj.len()
}

#[test]
fn gmapping_corrected_intel_subset_scores_the_published_figure() {
    let d = rig::scratch("io", "intel-corrected");
    let tum_path = d.join("corrected.tum");
    let n = intel_json_to_tum(
        &rig::test_data("intel/intel_subset910_corrected.json.gz"),
        &tum_path,
    );
    assert_eq!(n, 910);
    let relations = rig::test_data("intel/intel.relations");
    // The figure stated with the data (`tests/data/SOURCE.md`): 0.036 ±
    // 0.027 m and 0.42 ± 0.46° on the 90 relations whose timestamps are
    // exactly those of subset scans. A window of zero is that exact match.
    let exact = eval::run_eval(&tum_path, &relations, 0.0, 0.0).expect("eval");
    println!("corrected, exact:\n{exact}");
    assert_eq!((exact.used, exact.skipped), (90, 2984 - 90), "{exact}");
    assert!(close(exact.trans_m.mean, 0.036, 0.0005), "{exact}");
    assert!(close(exact.trans_m.std, 0.027, 0.0005), "{exact}");
    assert!(close(exact.rot_deg.mean, 0.42, 0.005), "{exact}");
    assert!(close(exact.rot_deg.std, 0.46, 0.005), "{exact}");
    // A 1 ms window also takes 8 relations whose times lie 0.76-1.00 ms from
    // a subset scan (scans of the full log that are not in the subset):
    // measured 0.0362 ± 0.0262 m, 0.553 ± 0.848° on 98.
    let ms = eval::run_eval(&tum_path, &relations, 0.001, 0.0).expect("eval");
    println!("corrected, 1 ms window:\n{ms}");
    assert_eq!(ms.used, 98, "{ms}");
    assert!(close(ms.trans_m.mean, 0.0362, 0.00005), "{ms}");
    assert!(close(ms.rot_deg.mean, 0.553, 0.0005), "{ms}");
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn raw_odometry_intel_subset_through_the_carmen_reader_scores_3_3_m() {
    let clf = rig::test_data("intel/intel-subset910-raw.clf.gz");
    let mut reader = CarmenReader::open(&clf, &CarmenOptions::default()).expect("open clf");
    let scans: Vec<_> = reader
        .by_ref()
        .filter_map(|r| match r.expect("well-formed") {
            Record::Laser(l) => Some(l),
            _ => None,
        })
        .collect();
    let c = reader.counts();
    assert_eq!(
        (c.flaser, c.comment, c.unknown, c.malformed),
        (910, 4, 0, 0)
    );
    assert!(scans.iter().all(|s| s.scan.len() == 180));
    // The subset's no-return value 81.83 m is past the default 80 m.
    let no_return: usize = scans
        .iter()
        .map(|s| {
            s.scan
                .status
                .iter()
                .filter(|&&b| b == BeamStatus::NoReturn)
                .count()
        })
        .sum();
    assert_eq!(no_return, 4172);

    let relations = rig::test_data("intel/intel.relations");
    let exact = eval::run_eval(&clf, &relations, 0.0, 0.0).expect("eval");
    println!("raw odometry, exact:\n{exact}");
    let ms = eval::run_eval(&clf, &relations, 0.001, 0.0).expect("eval");
    println!("raw odometry, 1 ms window:\n{ms}");
    // Raw odometry scores about 3.3 m. Measured: 3.3077 ± 7.4210 m,
    // 17.154 ± 34.857° on the 90 exact relations; 3.2642 ± 7.2037 m on 98
    // with the 1 ms window. Raw odometry is a fixed input, so these are regression bounds.
    assert_eq!(exact.used, 90, "{exact}");
    assert!(close(exact.trans_m.mean, 3.308, 0.0005), "{exact}");
    assert!(close(exact.trans_m.std, 7.421, 0.0005), "{exact}");
    assert!(close(exact.rot_deg.mean, 17.15, 0.005), "{exact}");
    assert_eq!(ms.used, 98, "{ms}");
    assert!(close(ms.trans_m.mean, 3.264, 0.0005), "{ms}");
}

#[test]
fn classic_logs_parse_without_malformed_lines() {
    // GMapping-corrected Intel log: NEFF lines are unknown and counted.
    let path = rig::test_data("intel/intel-corrected.log.gz");
    let mut r = CarmenReader::open(&path, &CarmenOptions::default()).expect("open");
    let mut odom = 0usize;
    for rec in r.by_ref() {
        if let Record::Odom(_) = rec.expect("well-formed") {
            odom += 1;
        }
    }
    let c = r.counts();
    assert_eq!(
        (c.flaser, c.odom, c.param, c.malformed),
        (910, 14_541, 2, 0)
    );
    assert_eq!(odom, 14_541);
    assert_eq!(c.unknown_by_name.get("NEFF"), Some(&910));
    assert_eq!(c.unknown, 910);

    // MIT CSAIL raw log: 361 beams at 0.5°, 81.91 m for no return.
    let path = rig::test_data("mit-csail/mit-csail.clf.gz");
    let mut r = CarmenReader::open(&path, &CarmenOptions::default()).expect("open");
    let first = r
        .by_ref()
        .find_map(|rec| match rec.expect("well-formed") {
            Record::Laser(l) => Some(l),
            _ => None,
        })
        .expect("a scan");
    assert_eq!(first.scan.len(), 361);
    assert!(close(first.scan.beam_angle_rad(360), FRAC_PI_2, 1e-12));
    assert_eq!(first.scan.status[24], BeamStatus::NoReturn, "81.91");
    assert_eq!(first.scan.stamp, Stamp(1_134_864_629_895_182_000));
    let rest = r.by_ref().filter(|x| x.is_ok()).count();
    let c = r.counts();
    assert_eq!((c.flaser, c.comment, c.malformed), (1988, 3, 0));
    assert_eq!(rest, 1987);
}

mod garbage {
    use super::*;
    use proptest::prelude::*;

    fn line() -> impl Strategy<Value = String> {
        prop_oneof![
            "(FLASER|ODOM|SONAR|RAWLASER1|ROBOTLASER1|PARAM|NEFF|#)( [-0-9.e]{1,4}){0,24}",
            any::<String>().prop_map(|s| s.replace('\n', " ")),
        ]
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(200))]

        /// Garbage never panics, and every line is accounted for exactly once.
        #[test]
        fn arbitrary_lines_never_panic_and_are_all_counted(
            lines in proptest::collection::vec(line(), 0..20)
        ) {
            let n = lines.len() as u64;
            let text = lines.join("\n");
            let mut r = CarmenReader::from_reader(
                std::io::Cursor::new(text.into_bytes()),
                &CarmenOptions::default(),
            )
            .expect("open");
            let items = r.by_ref().count() as u64;
            let c = r.counts();
            let ok = c.lasers() + c.odom + c.sonar + c.param + c.comment;
            prop_assert_eq!(items, ok + c.malformed);
            prop_assert_eq!(c.lines, ok + c.malformed + c.unknown + c.blank);
            // join() drops a trailing empty line; a final empty line never reaches the reader.
            prop_assert!(c.lines <= n && c.lines + 1 >= n);
        }
    }
}
