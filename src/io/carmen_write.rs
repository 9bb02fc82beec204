//! CARMEN log writing: the raw sensor stream of a run as lines that
//! [`crate::io::carmen`] reads back to the same samples.
//!
//! Owns the line formatting ([`Line`], pure: no file, no clock) and a file
//! that rotates by size and is flushed on demand ([`RotatingLog`], the only
//! part with I/O; the recorder thread calls it, never a loop). What a line
//! holds is exactly what the mapping pipeline was given, so a replay of the
//! log ([`crate::replay`]) gives the run's trajectory again:
//!
//! - `ODOM x y theta tv rv accel`: each odometry report as it reached the
//!   mapping loop.
//! - `ROBOTLASER1`: the scan with its own start angle, resolution and
//!   maximum range; the robot pose is the odometry pose the pipeline used
//!   for the scan, the laser pose that ⊕ the laser's mount. A scan that had
//!   no odometry is preceded by the comment [`NO_ODOMETRY_COMMENT`].
//!   Dazzled and error beams are written as 0 (the reader's "error").
//! - `FUSEMAP_SONAR`: a sweep, with each reading's range, echo flag, mount,
//!   own stamp and the odometry pose the pipeline placed it at (`-` for
//!   none). The classic `SONAR` line has one stamp for the whole line, and a
//!   sweep's readings arrive over tens of milliseconds, so a sweep written
//!   as `SONAR` would be mapped elsewhere on replay; other CARMEN tools skip
//!   the unknown name.
//! - `PARAM name value`: the robot's settings, first in every file, with
//!   [`LOG_VERSION_PARAM`] telling the replay that the lines carry their own
//!   odometry.
//!
//! Stamps are written as exact decimal seconds with nine digits
//! ([`format_stamp`]), floats in Rust's shortest round-trip form, so the
//! reader gets the very same numbers back.

use std::fmt::Write as _;
use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::hal::sample::{BeamStatus, LaserScan, Odometry, Pose2, SonarStatus, SonarSweep, Stamp};

/// `PARAM` naming the version of this writer's conventions; a replay that
/// sees it takes each record's odometry from the record.
pub const LOG_VERSION_PARAM: &str = "fusemap_log_version";

/// The one version so far.
pub const LOG_VERSION: u32 = 1;

/// The comment line written before a scan that had no odometry.
pub const NO_ODOMETRY_COMMENT: &str = "fusemap: no odometry for the next scan";

/// The message name of a sweep with per-reading stamps and poses.
pub const STAMPED_SONAR: &str = "FUSEMAP_SONAR";

/// A stamp as exact decimal seconds (`12.000500000`, `-0.250000000`).
pub fn format_stamp(t: Stamp) -> String {
    let ns = i128::from(t.0);
    let sign = if ns < 0 { "-" } else { "" };
    let a = ns.unsigned_abs();
    format!("{sign}{}.{:09}", a / 1_000_000_000, a % 1_000_000_000)
}

/// A token without blanks (host names, parameter values).
fn token(s: &str) -> String {
    let t: String = s
        .chars()
        .map(|c| if c.is_whitespace() { '_' } else { c })
        .collect();
    if t.is_empty() {
        "-".into()
    } else {
        t
    }
}

/// Builds the lines of one log; `host` is written as every line's
/// `ipc_hostname`.
#[derive(Clone, Debug)]
pub struct Line {
    host: String,
}

impl Line {
    pub fn new(host: &str) -> Line {
        Line { host: token(host) }
    }

    fn trailer(&self, s: &mut String, stamp: Stamp) {
        let t = format_stamp(stamp);
        let _ = write!(s, " {t} {} {t}", self.host);
    }

    fn pose(s: &mut String, p: &Pose2) {
        let _ = write!(s, " {} {} {}", p.x_m, p.y_m, p.theta_rad);
    }

    /// `PARAM name value`, stamped at zero.
    pub fn param(&self, name: &str, value: &str) -> String {
        let mut s = format!("PARAM {} {}", token(name), token(value));
        self.trailer(&mut s, Stamp::ZERO);
        s
    }

    /// `# text`.
    pub fn comment(text: &str) -> String {
        format!("# {}", text.replace(['\n', '\r'], " "))
    }

    /// `ODOM`; acceleration is not measured and written as 0.
    pub fn odom(&self, o: &Odometry) -> String {
        let mut s = String::with_capacity(96);
        s.push_str("ODOM");
        Self::pose(&mut s, &o.pose);
        let _ = write!(s, " {} {} 0", o.v_mps, o.omega_radps);
        self.trailer(&mut s, o.stamp);
        s
    }

    /// `ROBOTLASER1` for `scan` at odometry pose `odom` (the pipeline's
    /// input), with the base's latest velocities `tv`, `rv`; without
    /// odometry the robot pose is written as the origin, and the line is
    /// preceded by [`NO_ODOMETRY_COMMENT`].
    pub fn robot_laser(&self, scan: &LaserScan, odom: Option<Pose2>, tv: f64, rv: f64) -> String {
        let n = scan.ranges_m.len();
        let mut s = String::with_capacity(64 + n * 7);
        if odom.is_none() {
            s.push_str(&Self::comment(NO_ODOMETRY_COMMENT));
            s.push('\n');
        }
        let fov = scan.angle_increment_rad * n.saturating_sub(1) as f64;
        // The max range through f64: its exact value, which the reader's f64
        // parse and cast to f32 give back bit for bit.
        let _ = write!(
            s,
            "ROBOTLASER1 0 {} {} {} {} 0 0 {n}",
            scan.angle_min_rad,
            fov,
            scan.angle_increment_rad,
            f64::from(scan.max_range_m)
        );
        for (i, r) in scan.ranges_m.iter().enumerate() {
            let st = scan.status.get(i).copied().unwrap_or(BeamStatus::Error);
            match st {
                BeamStatus::Valid if r.is_finite() && *r > 0.0 => {
                    // Quirk: the LMS's largest distance (0x1FF6: 8.182 m in
                    // mm mode) is a valid reading equal to `max_range_m`, and
                    // a CARMEN reader takes readings at the line's maximum
                    // range as no return. One f32 step below it keeps it a
                    // hit (a millionth of a millimetre off).
                    let r = r.min(scan.max_range_m.next_down());
                    let _ = write!(s, " {r}");
                }
                BeamStatus::NoReturn => {
                    let _ = write!(s, " {}", f64::from(scan.max_range_m));
                }
                _ => s.push_str(" 0"),
            }
        }
        s.push_str(" 0");
        let robot = odom.unwrap_or(Pose2::IDENTITY);
        Self::pose(&mut s, &robot.compose(&scan.mount));
        Self::pose(&mut s, &robot);
        let _ = write!(s, " {tv} {rv} 0 0 0");
        self.trailer(&mut s, scan.stamp);
        s
    }

    /// [`STAMPED_SONAR`] for `sweep`, each reading at the odometry pose in
    /// `odom` (same order; `None` or missing: `-`).
    pub fn stamped_sonar(
        &self,
        sweep: &SonarSweep,
        odom: &[Option<Pose2>],
        cone_rad: f64,
    ) -> String {
        let n = sweep.readings.len();
        let mut s = String::with_capacity(48 + n * 120);
        let _ = write!(s, "{STAMPED_SONAR} {cone_rad} {n}");
        for (i, r) in sweep.readings.iter().enumerate() {
            let echo = u8::from(r.status == SonarStatus::Echo);
            let _ = write!(s, " {} {} {echo}", r.index, r.range_m);
            Self::pose(&mut s, &r.mount);
            let _ = write!(s, " {}", format_stamp(r.stamp));
            match odom.get(i).copied().flatten() {
                Some(p) => Self::pose(&mut s, &p),
                None => s.push_str(" - - -"),
            }
        }
        self.trailer(&mut s, sweep.stamp);
        s
    }
}

/// Tokens per reading of a [`STAMPED_SONAR`] line: index, range, echo,
/// mount (3), stamp, odometry pose (3).
pub const STAMPED_SONAR_TOKENS_PER_READING: usize = 10;

/// How a [`RotatingLog`] names and bounds its files.
#[derive(Clone, Debug, PartialEq)]
pub struct RotationPolicy {
    /// A new file is started once the current one holds this many bytes.
    pub max_file_bytes: u64,
}

/// A log split into files of bounded size, `part-000.clf`, `part-001.clf`, …
/// in one directory; each file starts with the same header lines, so each
/// can be read alone, and the parts in name order are the whole run.
pub struct RotatingLog {
    dir: PathBuf,
    header: Vec<String>,
    policy: RotationPolicy,
    part: u32,
    file: BufWriter<File>,
    written: u64,
    /// Bytes written in all parts.
    pub total_bytes: u64,
}

impl RotatingLog {
    /// Creates `dir` (which must not hold a log already) and its first part.
    pub fn create(
        dir: &Path,
        header: Vec<String>,
        policy: RotationPolicy,
    ) -> io::Result<RotatingLog> {
        std::fs::create_dir_all(dir)?;
        let file = Self::open_part(dir, 0)?;
        let mut log = RotatingLog {
            dir: dir.to_path_buf(),
            header,
            policy,
            part: 0,
            file,
            written: 0,
            total_bytes: 0,
        };
        log.write_header()?;
        Ok(log)
    }

    /// The name of part `n`.
    pub fn part_name(n: u32) -> String {
        format!("part-{n:03}.clf")
    }

    fn open_part(dir: &Path, n: u32) -> io::Result<BufWriter<File>> {
        let f = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(dir.join(Self::part_name(n)))?;
        Ok(BufWriter::with_capacity(256 * 1024, f))
    }

    fn write_header(&mut self) -> io::Result<()> {
        let header = std::mem::take(&mut self.header);
        let r = header.iter().try_for_each(|l| self.raw(l));
        self.header = header;
        r
    }

    fn raw(&mut self, line: &str) -> io::Result<()> {
        self.file.write_all(line.as_bytes())?;
        self.file.write_all(b"\n")?;
        let n = line.len() as u64 + 1;
        self.written += n;
        self.total_bytes += n;
        Ok(())
    }

    /// Appends one line (or lines joined by `\n`), starting a new part
    /// first when the current one is full.
    pub fn write_line(&mut self, line: &str) -> io::Result<()> {
        if self.written >= self.policy.max_file_bytes {
            self.rotate()?;
        }
        self.raw(line)
    }

    fn rotate(&mut self) -> io::Result<()> {
        self.sync()?;
        self.part += 1;
        self.file = Self::open_part(&self.dir, self.part)?;
        self.written = 0;
        self.write_header()
    }

    /// Parts started so far.
    pub fn parts(&self) -> u32 {
        self.part + 1
    }

    /// Hands what is buffered to the kernel and asks it onto the disk: what
    /// a killed (or powered-off) run keeps.
    pub fn sync(&mut self) -> io::Result<()> {
        self.file.flush()?;
        self.file.get_ref().sync_data()
    }
}

/// The next free `run-NNNN` directory in `root` (one per run, so a
/// restarted daemon never appends to an old run's log).
pub fn next_run_dir(root: &Path) -> io::Result<PathBuf> {
    std::fs::create_dir_all(root)?;
    let mut highest = 0u32;
    for e in std::fs::read_dir(root)? {
        let name = e?.file_name();
        if let Some(n) = name
            .to_str()
            .and_then(|s| s.strip_prefix("run-"))
            .and_then(|s| s.parse::<u32>().ok())
        {
            highest = highest.max(n);
        }
    }
    Ok(root.join(format!("run-{:04}", highest.saturating_add(1))))
}

/// The parts of a log directory in order (`part-*.clf`, by name).
pub fn parts_of(dir: &Path) -> io::Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("part-") && n.ends_with(".clf"))
        })
        .collect();
    v.sort();
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::carmen::{parse_line, parse_stamp, CarmenOptions, ParseState, Record};

    #[test]
    fn stamps_round_trip_exactly() {
        for ns in [
            0i64,
            1,
            999_999_999,
            1_000_000_000,
            12_000_500_000,
            -250_000_000,
            -1,
        ] {
            let s = format_stamp(Stamp(ns));
            assert_eq!(parse_stamp(&s), Some(Stamp(ns)), "{s}");
        }
        assert_eq!(format_stamp(Stamp(12_000_500_000)), "12.000500000");
        assert_eq!(format_stamp(Stamp(-250_000_000)), "-0.250000000");
    }

    fn parse(line: &str) -> Record {
        let mut st = ParseState::default();
        let mut last = None;
        for (i, l) in line.lines().enumerate() {
            last = parse_line(l, i as u64 + 1, &CarmenOptions::default(), &mut st).expect("parses");
        }
        last.expect("a record")
    }

    #[test]
    fn a_valid_reading_at_the_maximum_range_reads_back_as_a_hit() {
        // 0x1FF6 in mm mode: the largest distance the LMS measures.
        let scan = LaserScan {
            stamp: Stamp(1_000),
            mount: Pose2::IDENTITY,
            angle_min_rad: -0.01,
            angle_increment_rad: 0.01,
            max_range_m: 8.182,
            ranges_m: vec![8.182, 8.182, 4.0],
            status: vec![BeamStatus::Valid, BeamStatus::NoReturn, BeamStatus::Valid],
        };
        let text = Line::new("r").robot_laser(&scan, None, 0.0, 0.0);
        let Record::Laser(l) = parse(&text) else {
            panic!("not a laser line: {text}")
        };
        assert_eq!(l.scan.status, scan.status, "{text}");
        assert!((l.scan.ranges_m[0] - 8.182).abs() < 1e-5, "{text}");
        assert_eq!(l.scan.max_range_m, 8.182);
    }

    #[test]
    fn robot_laser_reads_back_as_the_same_scan() {
        let scan = LaserScan {
            stamp: Stamp(3_141_592_653),
            mount: Pose2::new(0.12, -0.01, 0.02),
            angle_min_rad: -std::f64::consts::FRAC_PI_2,
            angle_increment_rad: std::f64::consts::PI / 360.0,
            max_range_m: 81.91,
            ranges_m: vec![1.234, 81.91, f32::NAN, 0.3],
            status: vec![
                BeamStatus::Valid,
                BeamStatus::NoReturn,
                BeamStatus::Error,
                BeamStatus::Valid,
            ],
        };
        let odom = Pose2::new(3.5, -2.25, 1.0);
        let text = Line::new("robot one").robot_laser(&scan, Some(odom), 0.3, -0.1);
        let Record::Laser(l) = parse(&text) else {
            panic!("not a laser line: {text}")
        };
        let got = &l.scan;
        assert_eq!(got.stamp, scan.stamp);
        assert_eq!(got.angle_min_rad, scan.angle_min_rad);
        assert_eq!(got.angle_increment_rad, scan.angle_increment_rad);
        assert_eq!(got.max_range_m, scan.max_range_m);
        assert_eq!(got.status, scan.status);
        assert_eq!(got.ranges_m[0], 1.234);
        assert_eq!(got.ranges_m[1], 81.91);
        assert_eq!(got.ranges_m[3], 0.3);
        assert_eq!(l.odom_pose, Some(odom));
        for (a, b) in [
            (got.mount.x_m, scan.mount.x_m),
            (got.mount.y_m, scan.mount.y_m),
            (got.mount.theta_rad, scan.mount.theta_rad),
        ] {
            assert!((a - b).abs() < 1e-12, "{a} {b}");
        }
        assert_eq!(l.host, "robot_one");
    }

    #[test]
    fn scan_without_odometry_is_marked_by_the_comment_before_it() {
        let scan = LaserScan {
            stamp: Stamp(1),
            mount: Pose2::IDENTITY,
            angle_min_rad: 0.0,
            angle_increment_rad: 0.1,
            max_range_m: 8.0,
            ranges_m: vec![1.0],
            status: vec![BeamStatus::Valid],
        };
        let text = Line::new("h").robot_laser(&scan, None, 0.0, 0.0);
        let first = text.lines().next().expect("two lines");
        assert_eq!(first, format!("# {NO_ODOMETRY_COMMENT}"));
    }

    #[test]
    fn odom_and_param_read_back() {
        let o = Odometry {
            stamp: Stamp(7_000_000_001),
            pose: Pose2::new(1.5, 2.5, -0.5),
            v_mps: 0.25,
            omega_radps: -0.125,
        };
        let Record::Odom(r) = parse(&Line::new("h").odom(&o)) else {
            panic!("not odometry")
        };
        assert_eq!(r.odometry, o);
        let Record::Param { name, value, .. } = parse(&Line::new("h").param("robot_name", "a b"))
        else {
            panic!("not a param")
        };
        assert_eq!((name.as_str(), value.as_str()), ("robot_name", "a_b"));
    }

    #[test]
    fn stamped_sonar_reads_back_with_each_readings_stamp_status_and_pose() {
        use crate::hal::sample::SonarReading;
        let reading = |i: u8, t: i64, r: f32, st| SonarReading {
            stamp: Stamp(t),
            index: i,
            mount: Pose2::new(0.1 * f64::from(i), -0.05, 0.3 * f64::from(i)),
            range_m: r,
            status: st,
        };
        let sweep = SonarSweep {
            stamp: Stamp(2_000_000_000),
            readings: vec![
                reading(0, 1_960_000_000, 1.25, SonarStatus::Echo),
                reading(3, 1_990_000_000, 5.0, SonarStatus::NoEcho),
                reading(7, 2_000_000_000, 0.4, SonarStatus::Echo),
            ],
        };
        let odom = [
            Some(Pose2::new(1.0, 2.0, 0.5)),
            None,
            Some(Pose2::new(1.01, 2.0, 0.51)),
        ];
        let text = Line::new("h").stamped_sonar(&sweep, &odom, 0.26);
        let Record::Sonar(r) = parse(&text) else {
            panic!("not sonar: {text}")
        };
        assert_eq!(r.sweep, sweep);
        assert_eq!(r.odometry, odom.to_vec());
        assert_eq!(r.cone_angle_rad, 0.26);
    }

    #[test]
    fn rotation_starts_a_new_part_with_the_header_once_full() {
        let dir = std::env::temp_dir().join(format!("fusemap-rotate-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let header = vec!["PARAM a 1 0.000000000 h 0.000000000".to_string()];
        let mut log = RotatingLog::create(
            &dir,
            header.clone(),
            RotationPolicy {
                max_file_bytes: 100,
            },
        )
        .expect("create");
        for i in 0..10 {
            log.write_line(&format!("# line {i:02} of some length to fill"))
                .expect("write");
        }
        log.sync().expect("sync");
        let parts = parts_of(&dir).expect("parts");
        assert!(parts.len() >= 3, "{parts:?}");
        let mut lines = 0;
        for p in &parts {
            let text = std::fs::read_to_string(p).expect("read");
            assert!(text.starts_with(&header[0]), "{}", p.display());
            assert!(text.len() < 100 + 40 + header[0].len(), "{}", text.len());
            lines += text.lines().filter(|l| l.starts_with("# line")).count();
        }
        assert_eq!(lines, 10);
        assert_eq!(log.parts() as usize, parts.len());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
