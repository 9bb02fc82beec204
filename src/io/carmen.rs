//! CARMEN log reading: one message per line, plain text or gzip, streamed.
//!
//! Owns the CARMEN logger's line formats (`FLASER`, `ROBOTLASER1`,
//! `RAWLASER1`, `ODOM`, `SONAR`, `PARAM`, `#` comments, and fusemapd's
//! `FUSEMAP_SONAR`) and their conversion
//! into the shared sample types of `fusemap_hal::sample` (SI units, [`Stamp`]
//! nanoseconds), plus odometry interpolation over a track read from a log.
//! The parser ([`parse_line`]) is pure: it never touches a file or a clock, so
//! the replay, the evaluation and the tests share it. [`CarmenReader`] is the
//! thin I/O adapter around it. This module never writes anything and never
//! decides policy: a malformed line is returned as a [`LineError`] naming the
//! line, and the caller chooses to stop or skip (or sets
//! [`CarmenOptions::strict`]).
//!
//! Formats, as the CARMEN logger writes them (every line ends with
//! `ipc_timestamp ipc_hostname logger_timestamp`):
//! - `FLASER n r_1..r_n x y theta odom_x odom_y odom_theta`: `x y theta` is the
//!   laser's pose, `odom_*` the robot's odometry pose (both world frame).
//! - `RAWLASER1 type start_angle fov resolution max_range accuracy
//!   remission_mode n r_1..r_n m rem_1..rem_m`: angles in radians.
//! - `ROBOTLASER1`, as `RAWLASER1`, then `laser_x laser_y laser_theta robot_x
//!   robot_y robot_theta tv rv forward_safety side_safety turn_axis`.
//! - `ODOM x y theta tv rv accel`.
//! - `SONAR cone_angle n r_1..r_n` then `n` offsets `x y theta`.
//! - `PARAM name value` (the trailer varies between logs and is ignored).
//! - `FUSEMAP_SONAR`, fusemapd's own sweep line with a stamp and an
//!   odometry pose per reading (written by [`crate::io::carmen_write`]; other
//!   CARMEN readers skip it as an unknown message).
//!
//! The time of a record is the ipc timestamp (when the sensor's driver
//! published it), not the logger's (when it reached the disk). Timestamps are
//! parsed from the decimal text exactly ([`parse_stamp`]), so the log's
//! microseconds survive into trajectories and into the evaluation, where the
//! relation files match poses by exact timestamp.

use std::collections::BTreeMap;
use std::f64::consts::{FRAC_PI_2, PI};
use std::fmt;
use std::fs::File;
use std::io::{self, BufRead, BufReader, Read};
use std::path::Path;

use fusemap_hal::sample::wrap_angle;
use fusemap_hal::{
    BeamStatus, LaserScan, Odometry, Pose2, SonarReading, SonarStatus, SonarSweep, Stamp,
};

/// Laser max range used for `FLASER` lines when neither the options nor a
/// `PARAM robot_front_laser_max` line give one.
///
/// The SICK LMS 2xx measures up to 80 m; the classic logs write 81.83 or
/// 81.91 m for "no return", so anything at or past 80 m is no return. A log
/// whose no-return value is smaller (8.19 m from an LMS in mm mode, 50 m
/// from a log cut at 50 m) is recognised by [`NoReturnEvidence::detect`].
pub const DEFAULT_FLASER_MAX_RANGE_M: f32 = 80.0;

/// The `PARAM` that states the front laser's maximum range (the one
/// `FLASER` lines come from), metres.
pub const PARAM_FRONT_LASER_MAX: &str = "robot_front_laser_max";

/// Sonar max range when none is configured: the Magellan Pro's 30 ms echo
/// window.
pub const DEFAULT_SONAR_MAX_RANGE_M: f32 = 5.0;

/// Longest line accepted, in bytes. A 1,081-beam `ROBOTLASER1` with
/// remissions is about 20 kB; anything far beyond is garbage, and reading it
/// whole would let a hostile file exhaust memory.
pub const MAX_LINE_BYTES: usize = 1 << 20;

/// Largest declared number of beams or sonars accepted on one line.
pub const MAX_READINGS: usize = 65_536;

/// How many distinct unknown message names are counted by name; later ones
/// only go to the total, so a garbage file cannot grow the map without bound.
const MAX_UNKNOWN_NAMES: usize = 64;

/// How to read a log.
#[derive(Clone, Debug, PartialEq)]
pub struct CarmenOptions {
    /// Readings at or beyond this range are `NoReturn`. `None`: the logged
    /// `maximum_range` for `RAWLASER1`/`ROBOTLASER1`,
    /// [`DEFAULT_FLASER_MAX_RANGE_M`] for `FLASER`. `Some` overrides both.
    pub laser_max_range_m: Option<f32>,
    /// Sonar readings at or beyond this range are "no echo".
    pub sonar_max_range_m: f32,
    /// Stop after the first malformed line (it is still returned as `Err`).
    pub strict: bool,
}

impl Default for CarmenOptions {
    fn default() -> Self {
        CarmenOptions {
            laser_max_range_m: None,
            sonar_max_range_m: DEFAULT_SONAR_MAX_RANGE_M,
            strict: false,
        }
    }
}

/// Which laser message a [`LaserRecord`] came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum LaserKind {
    Flaser,
    RobotLaser1,
    RawLaser1,
}

impl LaserKind {
    /// The message name as written in the log.
    pub fn name(self) -> &'static str {
        match self {
            LaserKind::Flaser => "FLASER",
            LaserKind::RobotLaser1 => "ROBOTLASER1",
            LaserKind::RawLaser1 => "RAWLASER1",
        }
    }
}

/// One laser line.
#[derive(Clone, Debug, PartialEq)]
pub struct LaserRecord {
    pub kind: LaserKind,
    /// 1-based line number in the log.
    pub line: u64,
    /// The scan, stamped with the ipc timestamp. `mount` is the laser in the
    /// robot frame: from `PARAM robot_frontlaser_offset` for `FLASER` (the
    /// logged poses may be corrected and so say nothing about the mount),
    /// `robot_pose⁻¹ ⊕ laser_pose` for `ROBOTLASER1`, identity for `RAWLASER1`.
    pub scan: LaserScan,
    /// The laser's pose in the world as logged (`FLASER` `x y theta`,
    /// `ROBOTLASER1` laser pose); `None` for `RAWLASER1`. In GMapping-corrected
    /// logs this is the corrected pose.
    pub laser_pose: Option<Pose2>,
    /// The robot's odometry pose as logged (`FLASER` `odom_*`, `ROBOTLASER1`
    /// robot pose); `None` for `RAWLASER1`.
    pub odom_pose: Option<Pose2>,
    /// `ROBOTLASER1` only: translational velocity, m/s.
    pub tv_mps: Option<f64>,
    /// `ROBOTLASER1` only: rotational velocity, rad/s.
    pub rv_radps: Option<f64>,
    /// Remission values (`RAWLASER1`/`ROBOTLASER1`), unitless; often empty.
    pub remissions: Vec<f32>,
    /// When the logger wrote the line.
    pub logger_stamp: Stamp,
    pub host: String,
}

/// One `ODOM` line.
#[derive(Clone, Debug, PartialEq)]
pub struct OdomRecord {
    pub line: u64,
    /// Pose, velocities and the ipc timestamp.
    pub odometry: Odometry,
    /// Acceleration as logged, m/s².
    pub accel_mps2: f64,
    pub logger_stamp: Stamp,
    pub host: String,
}

/// One `SONAR` line.
#[derive(Clone, Debug, PartialEq)]
pub struct SonarRecord {
    pub line: u64,
    /// All readings stamped with the line's ipc timestamp; mounts from the
    /// logged offsets; readings at or past the sonar max range are `NoEcho`
    /// with `range_m` set to that max range.
    pub sweep: SonarSweep,
    /// Opening angle of each transducer's cone, radians.
    pub cone_angle_rad: f64,
    /// `FUSEMAP_SONAR` only: the odometry pose each reading was mapped at
    /// (same order as the readings); empty for `SONAR`.
    pub odometry: Vec<Option<Pose2>>,
    pub logger_stamp: Stamp,
    pub host: String,
}

/// One typed line of a CARMEN log.
#[derive(Clone, Debug, PartialEq)]
pub enum Record {
    Laser(LaserRecord),
    Odom(OdomRecord),
    Sonar(SonarRecord),
    /// `PARAM name value`.
    Param {
        line: u64,
        name: String,
        value: String,
    },
    /// A `#` line, without the `#` and surrounding blanks.
    Comment {
        line: u64,
        text: String,
    },
}

impl Record {
    /// The record's ipc timestamp, if it has one.
    pub fn stamp(&self) -> Option<Stamp> {
        match self {
            Record::Laser(l) => Some(l.scan.stamp),
            Record::Odom(o) => Some(o.odometry.stamp),
            Record::Sonar(s) => Some(s.sweep.stamp),
            Record::Param { .. } | Record::Comment { .. } => None,
        }
    }
}

/// What was wrong with a line.
#[derive(Debug)]
pub enum LineErrorKind {
    /// Reading the file failed (including a corrupt gzip stream).
    Io(io::Error),
    /// The line is not UTF-8.
    NotUtf8,
    /// The line is longer than [`MAX_LINE_BYTES`].
    TooLong { limit_bytes: usize },
    /// A field could not be parsed.
    BadField {
        message: &'static str,
        field: &'static str,
        token: String,
    },
    /// The line has the wrong number of tokens for its declared counts.
    WrongTokenCount {
        message: &'static str,
        expected: usize,
        found: usize,
    },
    /// A declared count is beyond [`MAX_READINGS`].
    TooManyReadings {
        message: &'static str,
        declared: usize,
        limit: usize,
    },
}

/// A line that could not be read, and why.
#[derive(Debug)]
pub struct LineError {
    /// 1-based line number.
    pub line: u64,
    pub kind: LineErrorKind,
}

impl fmt::Display for LineError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "line {}: ", self.line)?;
        match &self.kind {
            LineErrorKind::Io(e) => write!(f, "read error: {e}"),
            LineErrorKind::NotUtf8 => write!(f, "not valid UTF-8"),
            LineErrorKind::TooLong { limit_bytes } => {
                write!(f, "line longer than {limit_bytes} bytes")
            }
            LineErrorKind::BadField {
                message,
                field,
                token,
            } => write!(f, "{message}: field `{field}`: cannot parse {token:?}"),
            LineErrorKind::WrongTokenCount {
                message,
                expected,
                found,
            } => write!(f, "{message}: expected {expected} tokens, found {found}"),
            LineErrorKind::TooManyReadings {
                message,
                declared,
                limit,
            } => write!(f, "{message}: {declared} readings declared, limit {limit}"),
        }
    }
}

impl std::error::Error for LineError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match &self.kind {
            LineErrorKind::Io(e) => Some(e),
            _ => None,
        }
    }
}

/// Records and lines seen so far.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct CarmenCounts {
    pub lines: u64,
    pub flaser: u64,
    pub robotlaser1: u64,
    pub rawlaser1: u64,
    pub odom: u64,
    pub sonar: u64,
    pub param: u64,
    pub comment: u64,
    pub blank: u64,
    /// Lines with a message name this reader does not know (skipped).
    pub unknown: u64,
    /// Unknown lines by message name (the first few distinct names only).
    pub unknown_by_name: BTreeMap<String, u64>,
    /// Lines that gave a [`LineError`].
    pub malformed: u64,
}

impl CarmenCounts {
    /// All laser records.
    pub fn lasers(&self) -> u64 {
        self.flaser + self.robotlaser1 + self.rawlaser1
    }
}

/// What the `FLASER` readings say about the log's no-return value: the
/// largest reading and how often exactly that value occurs. A laser that
/// writes one value for "nothing came back" leaves a spike there (3.3 % of
/// the MIT CSAIL log's readings are 81.91 m); a real largest distance occurs
/// once or a few times. O(1) state, whatever the log's length.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct NoReturnEvidence {
    /// `FLASER` readings seen (all beams of all lines).
    pub readings: u64,
    /// The largest reading, metres.
    pub top_m: f32,
    /// Readings exactly equal to `top_m`.
    pub top_count: u64,
}

impl NoReturnEvidence {
    /// Fewest readings at the top value for it to count as a code.
    pub const MIN_COUNT: u64 = 20;
    /// Smallest share of all readings at the top value.
    pub const MIN_SHARE: f64 = 0.001;

    fn add(&mut self, r: f32) {
        self.readings += 1;
        if r > self.top_m {
            self.top_m = r;
            self.top_count = 1;
        } else if r == self.top_m {
            self.top_count += 1;
        }
    }

    /// Share of the readings at the top value.
    pub fn share(&self) -> f64 {
        if self.readings == 0 {
            0.0
        } else {
            self.top_count as f64 / self.readings as f64
        }
    }

    /// The no-return value, if the readings show one: at least
    /// [`Self::MIN_COUNT`] and [`Self::MIN_SHARE`] of them sit exactly at
    /// the top value, and more than twice as many as in the tenth of the
    /// range just below it (`near_below`, counted by the caller: readings in
    /// `[0.9 · top, top)`), so a wall at the far end of a hall that many
    /// beams see at nearly the same distance is not taken for a code.
    pub fn detect(&self, near_below: u64) -> Option<f32> {
        let enough = self.top_count >= Self::MIN_COUNT && self.share() >= Self::MIN_SHARE;
        (enough && self.top_count > 2 * near_below && self.top_m > 0.0).then_some(self.top_m)
    }
}

/// State carried from line to line: the counts and what `PARAM` lines said.
#[derive(Clone, Debug, Default)]
pub struct ParseState {
    pub counts: CarmenCounts,
    /// `PARAM robot_frontlaser_offset`, metres forward of the robot centre.
    pub front_laser_offset_m: f64,
    /// `PARAM robot_front_laser_max`, metres: the `FLASER` lines' maximum
    /// when the options give none.
    pub front_laser_max_m: Option<f32>,
    /// The `FLASER` readings' largest value and its count.
    pub no_return: NoReturnEvidence,
}

/// Parses an exact decimal timestamp (`976052890.244111`) into nanoseconds.
///
/// The digits are read as integers, never through `f64`, so microseconds
/// (and nanoseconds) are kept exactly; digits past the ninth decimal round
/// half away from zero. Exponent notation, which no logger writes, falls
/// back to `f64`. `None` for anything else, or past ±292 years.
pub fn parse_stamp(s: &str) -> Option<Stamp> {
    let (neg, body) = match s.as_bytes().first()? {
        b'-' => (true, &s[1..]),
        b'+' => (false, &s[1..]),
        _ => (false, s),
    };
    if body.contains(['e', 'E']) {
        let v: f64 = s.parse().ok()?;
        return (v.is_finite() && v.abs() < 9.2e9).then(|| Stamp::from_secs_f64(v));
    }
    let (int_part, frac_part) = match body.split_once('.') {
        Some((i, f)) => (i, f),
        None => (body, ""),
    };
    let all_digits = |t: &str| t.bytes().all(|b| b.is_ascii_digit());
    if (int_part.is_empty() && frac_part.is_empty())
        || !all_digits(int_part)
        || !all_digits(frac_part)
    {
        return None;
    }
    let mut ns: i64 = 0;
    for b in int_part.bytes() {
        ns = ns.checked_mul(10)?.checked_add(i64::from(b - b'0'))?;
    }
    ns = ns.checked_mul(1_000_000_000)?;
    let frac = frac_part.as_bytes();
    let mut scale = 100_000_000i64;
    for &b in frac.iter().take(9) {
        ns = ns.checked_add(i64::from(b - b'0') * scale)?;
        scale /= 10;
    }
    if frac.get(9).is_some_and(|&b| b >= b'5') {
        ns = ns.checked_add(1)?;
    }
    Some(Stamp(if neg { -ns } else { ns }))
}

/// The beam geometry CARMEN assumes for a `FLASER` line of `n` beams: the
/// first beam at −90°, 1° apart for 180/181 beams, 0.5° for 360/361, 0.25°
/// for 400/401, otherwise 180° spread over the beams (end beams included).
/// Returns (angle of beam 0, increment), radians.
pub fn flaser_geometry(n: usize) -> (f64, f64) {
    let inc = match n {
        180 | 181 => PI / 180.0,
        360 | 361 => PI / 360.0,
        400 | 401 => PI / 720.0,
        0 | 1 => 0.0,
        _ => PI / (n - 1) as f64,
    };
    (-FRAC_PI_2, inc)
}

/// Tokens of one line, with the message name for error reports.
struct Fields<'a> {
    message: &'static str,
    tokens: &'a [&'a str],
    pos: usize,
    line: u64,
}

impl<'a> Fields<'a> {
    fn err(&self, kind: LineErrorKind) -> LineError {
        LineError {
            line: self.line,
            kind,
        }
    }

    /// The next token; `_field` names it at the call site.
    fn next_token(&mut self, _field: &'static str) -> Result<&'a str, LineError> {
        let t = self.tokens.get(self.pos).copied().ok_or_else(|| {
            // Truncated line: report the token count we needed at least.
            self.err(LineErrorKind::WrongTokenCount {
                message: self.message,
                expected: self.pos + 1,
                found: self.tokens.len(),
            })
        })?;
        self.pos += 1;
        Ok(t)
    }

    fn bad(&self, field: &'static str, token: &str) -> LineError {
        self.err(LineErrorKind::BadField {
            message: self.message,
            field,
            token: token.to_string(),
        })
    }

    fn f64(&mut self, field: &'static str) -> Result<f64, LineError> {
        let t = self.next_token(field)?;
        match t.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(self.bad(field, t)),
        }
    }

    fn f32(&mut self, field: &'static str) -> Result<f32, LineError> {
        let t = self.next_token(field)?;
        // NaN is allowed through here: a range of "nan" is a beam error, not
        // a broken line.
        t.parse::<f32>().map_err(|_| self.bad(field, t))
    }

    fn pose(
        &mut self,
        fx: &'static str,
        fy: &'static str,
        ft: &'static str,
    ) -> Result<Pose2, LineError> {
        Ok(Pose2::new(self.f64(fx)?, self.f64(fy)?, self.f64(ft)?))
    }

    /// A declared count, checked against the limit and against the tokens
    /// that remain (`per_item` tokens each, `after` more after them), so a
    /// hostile count never causes a large allocation.
    fn count(
        &mut self,
        field: &'static str,
        per_item: usize,
        after: usize,
    ) -> Result<usize, LineError> {
        let t = self.next_token(field)?;
        let n: usize = t.parse().map_err(|_| self.bad(field, t))?;
        if n > MAX_READINGS {
            return Err(self.err(LineErrorKind::TooManyReadings {
                message: self.message,
                declared: n,
                limit: MAX_READINGS,
            }));
        }
        let needed = self.pos + n * per_item + after;
        if self.tokens.len() < needed {
            return Err(self.err(LineErrorKind::WrongTokenCount {
                message: self.message,
                expected: needed,
                found: self.tokens.len(),
            }));
        }
        Ok(n)
    }

    fn stamp(&mut self, field: &'static str) -> Result<Stamp, LineError> {
        let t = self.next_token(field)?;
        parse_stamp(t).ok_or_else(|| self.bad(field, t))
    }

    /// The common trailer, then a check that nothing is left over.
    fn trailer(&mut self) -> Result<(Stamp, String, Stamp), LineError> {
        let ipc = self.stamp("ipc_timestamp")?;
        let host = self.next_token("ipc_hostname")?.to_string();
        let logger = self.stamp("logger_timestamp")?;
        if self.pos != self.tokens.len() {
            return Err(self.err(LineErrorKind::WrongTokenCount {
                message: self.message,
                expected: self.pos,
                found: self.tokens.len(),
            }));
        }
        Ok((ipc, host, logger))
    }
}

/// Range and status of one beam under a max range.
fn beam(r: f32, max_range_m: f32) -> (f32, BeamStatus) {
    if r.is_nan() || r <= 0.0 {
        // Quirk: some loggers write 0 (or nan) for a failed measurement;
        // it is neither an obstacle at the sensor nor free space.
        (f32::NAN, BeamStatus::Error)
    } else if r >= max_range_m {
        (max_range_m, BeamStatus::NoReturn)
    } else {
        (r, BeamStatus::Valid)
    }
}

/// Re-reads `scan` with `max_range_m` as its no-return value: valid
/// readings at or beyond it become `NoReturn` (at that range), and so do
/// the ones already there. For a value found after the lines were parsed
/// ([`NoReturnEvidence::detect`]); readings in error stay so.
pub fn apply_max_range(scan: &mut LaserScan, max_range_m: f32) {
    for (r, st) in scan.ranges_m.iter_mut().zip(scan.status.iter_mut()) {
        match *st {
            BeamStatus::Valid if *r >= max_range_m => {
                *st = BeamStatus::NoReturn;
                *r = max_range_m;
            }
            BeamStatus::NoReturn => *r = max_range_m,
            _ => {}
        }
    }
    scan.max_range_m = max_range_m;
}

fn make_scan(
    stamp: Stamp,
    mount: Pose2,
    angle_min_rad: f64,
    angle_increment_rad: f64,
    max_range_m: f32,
    raw: &[f32],
) -> LaserScan {
    let (ranges_m, status) = raw.iter().map(|&r| beam(r, max_range_m)).unzip();
    LaserScan {
        stamp,
        mount,
        angle_min_rad,
        angle_increment_rad,
        max_range_m,
        ranges_m,
        status,
    }
}

fn parse_flaser(
    f: &mut Fields<'_>,
    opts: &CarmenOptions,
    state: &mut ParseState,
) -> Result<LaserRecord, LineError> {
    let n = f.count("num_readings", 1, 9)?;
    let raw = (0..n)
        .map(|_| f.f32("range"))
        .collect::<Result<Vec<_>, _>>()?;
    let laser_pose = f.pose("x", "y", "theta")?;
    let odom_pose = f.pose("odom_x", "odom_y", "odom_theta")?;
    let (stamp, host, logger_stamp) = f.trailer()?;
    // Only whole, well-formed lines count as evidence.
    for &r in &raw {
        state.no_return.add(r);
    }
    let (a0, inc) = flaser_geometry(n);
    let max = opts
        .laser_max_range_m
        .or(state.front_laser_max_m)
        .unwrap_or(DEFAULT_FLASER_MAX_RANGE_M);
    let mount = Pose2::new(state.front_laser_offset_m, 0.0, 0.0);
    Ok(LaserRecord {
        kind: LaserKind::Flaser,
        line: f.line,
        scan: make_scan(stamp, mount, a0, inc, max, &raw),
        laser_pose: Some(laser_pose),
        odom_pose: Some(odom_pose),
        tv_mps: None,
        rv_radps: None,
        remissions: Vec::new(),
        logger_stamp,
        host,
    })
}

/// What `RAWLASER1` and `ROBOTLASER1` share: everything up to the remissions.
struct LaserHead {
    start_angle_rad: f64,
    increment_rad: f64,
    max_range_m: f32,
    ranges_m: Vec<f32>,
    remissions: Vec<f32>,
}

fn parse_laser_head(f: &mut Fields<'_>, robot: bool) -> Result<LaserHead, LineError> {
    let _laser_type = f.next_token("laser_type")?;
    let start = f.f64("start_angle")?;
    let _fov = f.f64("field_of_view")?;
    let res = f.f64("angular_resolution")?;
    // Finite, unlike a range reading: a NaN max would make every beam valid.
    let max = f.f64("maximum_range")? as f32;
    let _accuracy = f.f64("accuracy")?;
    let _mode = f.next_token("remission_mode")?;
    // After the ranges: the remission count, then (robot) 11 fields, then 3.
    let tail = if robot { 1 + 11 + 3 } else { 1 + 3 };
    let n = f.count("num_readings", 1, tail)?;
    let raw = (0..n)
        .map(|_| f.f32("range"))
        .collect::<Result<Vec<_>, _>>()?;
    let m = f.count("num_remissions", 1, tail - 1)?;
    let rem = (0..m)
        .map(|_| f.f32("remission"))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(LaserHead {
        start_angle_rad: start,
        increment_rad: res,
        max_range_m: max,
        ranges_m: raw,
        remissions: rem,
    })
}

fn parse_rawlaser(
    f: &mut Fields<'_>,
    opts: &CarmenOptions,
    robot: bool,
) -> Result<LaserRecord, LineError> {
    let head = parse_laser_head(f, robot)?;
    let (laser_pose, odom_pose, tv, rv) = if robot {
        let lp = f.pose("laser_pose_x", "laser_pose_y", "laser_pose_theta")?;
        let rp = f.pose("robot_pose_x", "robot_pose_y", "robot_pose_theta")?;
        let tv = f.f64("laser_tv")?;
        let rv = f.f64("laser_rv")?;
        let _ = f.f64("forward_safety_dist")?;
        let _ = f.f64("side_safety_dist")?;
        let _ = f.f64("turn_axis")?;
        (Some(lp), Some(rp), Some(tv), Some(rv))
    } else {
        (None, None, None, None)
    };
    let (stamp, host, logger_stamp) = f.trailer()?;
    let max = opts.laser_max_range_m.unwrap_or(head.max_range_m);
    let mount = match (odom_pose, laser_pose) {
        (Some(rp), Some(lp)) => {
            let m = rp.between(&lp);
            Pose2::new(m.x_m, m.y_m, wrap_angle(m.theta_rad))
        }
        _ => Pose2::IDENTITY,
    };
    Ok(LaserRecord {
        kind: if robot {
            LaserKind::RobotLaser1
        } else {
            LaserKind::RawLaser1
        },
        line: f.line,
        scan: make_scan(
            stamp,
            mount,
            head.start_angle_rad,
            head.increment_rad,
            max,
            &head.ranges_m,
        ),
        laser_pose,
        odom_pose,
        tv_mps: tv,
        rv_radps: rv,
        remissions: head.remissions,
        logger_stamp,
        host,
    })
}

fn parse_odom(f: &mut Fields<'_>) -> Result<OdomRecord, LineError> {
    let pose = f.pose("x", "y", "theta")?;
    let tv = f.f64("tv")?;
    let rv = f.f64("rv")?;
    let accel = f.f64("accel")?;
    let (stamp, host, logger_stamp) = f.trailer()?;
    Ok(OdomRecord {
        line: f.line,
        odometry: Odometry {
            stamp,
            pose,
            v_mps: tv,
            omega_radps: rv,
        },
        accel_mps2: accel,
        logger_stamp,
        host,
    })
}

fn parse_sonar(f: &mut Fields<'_>, opts: &CarmenOptions) -> Result<SonarRecord, LineError> {
    let cone = f.f64("cone_angle")?;
    let n = f.count("num_sonars", 4, 3)?;
    if n > usize::from(u8::MAX) + 1 {
        return Err(f.err(LineErrorKind::TooManyReadings {
            message: f.message,
            declared: n,
            limit: usize::from(u8::MAX) + 1,
        }));
    }
    let ranges = (0..n)
        .map(|_| f.f32("sonar_reading"))
        .collect::<Result<Vec<_>, _>>()?;
    let mounts = (0..n)
        .map(|_| f.pose("sonar_offset_x", "sonar_offset_y", "sonar_offset_theta"))
        .collect::<Result<Vec<_>, _>>()?;
    let (stamp, host, logger_stamp) = f.trailer()?;
    let max = opts.sonar_max_range_m;
    let readings = ranges
        .iter()
        .zip(mounts)
        .enumerate()
        .map(|(i, (&r, mount))| {
            let echo = r.is_finite() && r < max;
            SonarReading {
                stamp,
                // n <= 256 was checked above, so i fits.
                index: u8::try_from(i).unwrap_or(u8::MAX),
                mount,
                range_m: if echo { r } else { max },
                status: if echo {
                    SonarStatus::Echo
                } else {
                    SonarStatus::NoEcho
                },
            }
        })
        .collect();
    Ok(SonarRecord {
        line: f.line,
        sweep: SonarSweep { stamp, readings },
        cone_angle_rad: cone,
        odometry: Vec::new(),
        logger_stamp,
        host,
    })
}

/// `FUSEMAP_SONAR cone n [index range echo x y theta stamp ox oy otheta]×n`
/// then the trailer: a sweep as fusemapd records it
/// ([`crate::io::carmen_write`]), each reading with its own stamp, its
/// status as written (no max range applies) and the odometry pose it was
/// mapped at (`-` three times for none).
fn parse_stamped_sonar(f: &mut Fields<'_>) -> Result<SonarRecord, LineError> {
    let cone = f.f64("cone_angle")?;
    let n = f.count("num_sonars", 10, 3)?;
    if n > usize::from(u8::MAX) + 1 {
        return Err(f.err(LineErrorKind::TooManyReadings {
            message: f.message,
            declared: n,
            limit: usize::from(u8::MAX) + 1,
        }));
    }
    let mut readings = Vec::with_capacity(n);
    let mut odometry = Vec::with_capacity(n);
    for _ in 0..n {
        let t = f.next_token("sonar_index")?;
        let index: u8 = t.parse().map_err(|_| f.bad("sonar_index", t))?;
        let range_m = f.f32("sonar_reading")?;
        let t = f.next_token("sonar_echo")?;
        let status = match t {
            "1" => SonarStatus::Echo,
            "0" => SonarStatus::NoEcho,
            _ => return Err(f.bad("sonar_echo", t)),
        };
        let mount = f.pose("sonar_offset_x", "sonar_offset_y", "sonar_offset_theta")?;
        let stamp = f.stamp("sonar_stamp")?;
        let at = if f.tokens.get(f.pos) == Some(&"-") {
            for _ in 0..3 {
                let t = f.next_token("sonar_odom")?;
                if t != "-" {
                    return Err(f.bad("sonar_odom", t));
                }
            }
            None
        } else {
            Some(f.pose("sonar_odom_x", "sonar_odom_y", "sonar_odom_theta")?)
        };
        readings.push(SonarReading {
            stamp,
            index,
            mount,
            range_m,
            status,
        });
        odometry.push(at);
    }
    let (stamp, host, logger_stamp) = f.trailer()?;
    Ok(SonarRecord {
        line: f.line,
        sweep: SonarSweep { stamp, readings },
        cone_angle_rad: cone,
        odometry,
        logger_stamp,
        host,
    })
}

/// Parses one line (without its newline). `Ok(None)` for blank lines and
/// unknown messages, which are counted in `state` and skipped.
///
/// Pure: the same line and state always give the same result.
pub fn parse_line(
    text: &str,
    line: u64,
    opts: &CarmenOptions,
    state: &mut ParseState,
) -> Result<Option<Record>, LineError> {
    state.counts.lines += 1;
    let result = parse_line_inner(text, line, opts, state);
    if result.is_err() {
        state.counts.malformed += 1;
    }
    result
}

fn parse_line_inner(
    text: &str,
    line: u64,
    opts: &CarmenOptions,
    state: &mut ParseState,
) -> Result<Option<Record>, LineError> {
    let trimmed = text.trim();
    if trimmed.is_empty() {
        state.counts.blank += 1;
        return Ok(None);
    }
    if let Some(rest) = trimmed.strip_prefix('#') {
        state.counts.comment += 1;
        return Ok(Some(Record::Comment {
            line,
            text: rest.trim().to_string(),
        }));
    }
    let tokens: Vec<&str> = trimmed.split_ascii_whitespace().collect();
    let name = tokens.first().copied().unwrap_or_default();
    let message: &'static str = match name {
        "FLASER" => "FLASER",
        "ROBOTLASER1" => "ROBOTLASER1",
        "RAWLASER1" => "RAWLASER1",
        "ODOM" => "ODOM",
        "SONAR" => "SONAR",
        "FUSEMAP_SONAR" => "FUSEMAP_SONAR",
        "PARAM" => "PARAM",
        _ => {
            let c = &mut state.counts;
            c.unknown += 1;
            if let Some(n) = c.unknown_by_name.get_mut(name) {
                *n += 1;
            } else if c.unknown_by_name.len() < MAX_UNKNOWN_NAMES {
                c.unknown_by_name.insert(name.to_string(), 1);
            }
            return Ok(None);
        }
    };
    let mut f = Fields {
        message,
        tokens: &tokens,
        pos: 1,
        line,
    };
    let record = match message {
        "FLASER" => {
            let r = parse_flaser(&mut f, opts, state)?;
            state.counts.flaser += 1;
            Record::Laser(r)
        }
        "ROBOTLASER1" => {
            let r = parse_rawlaser(&mut f, opts, true)?;
            state.counts.robotlaser1 += 1;
            Record::Laser(r)
        }
        "RAWLASER1" => {
            let r = parse_rawlaser(&mut f, opts, false)?;
            state.counts.rawlaser1 += 1;
            Record::Laser(r)
        }
        "ODOM" => {
            let r = parse_odom(&mut f)?;
            state.counts.odom += 1;
            Record::Odom(r)
        }
        "SONAR" => {
            let r = parse_sonar(&mut f, opts)?;
            state.counts.sonar += 1;
            Record::Sonar(r)
        }
        "FUSEMAP_SONAR" => {
            let r = parse_stamped_sonar(&mut f)?;
            state.counts.sonar += 1;
            Record::Sonar(r)
        }
        _ => {
            let name = f.next_token("param_name")?.to_string();
            let value = f.next_token("param_value")?.to_string();
            if name == "robot_frontlaser_offset" {
                state.front_laser_offset_m = value
                    .parse::<f64>()
                    .map_err(|_| f.bad("param_value", &value))?;
            }
            if name == PARAM_FRONT_LASER_MAX {
                let m = value
                    .parse::<f32>()
                    .ok()
                    .filter(|m| m.is_finite() && *m > 0.0)
                    .ok_or_else(|| f.bad("param_value", &value))?;
                state.front_laser_max_m = Some(m);
            }
            state.counts.param += 1;
            Record::Param { line, name, value }
        }
    };
    Ok(Some(record))
}

/// Streams the records of a CARMEN log, plain or gzip (detected by the gzip
/// magic bytes, not the file name).
///
/// Yields `Err` for each malformed line and goes on with the next one, unless
/// [`CarmenOptions::strict`] is set, when it ends after the first error. A read
/// error always ends it.
pub struct CarmenReader {
    input: Box<dyn BufRead + Send>,
    opts: CarmenOptions,
    state: ParseState,
    line: u64,
    buf: Vec<u8>,
    done: bool,
}

impl CarmenReader {
    /// Opens a log file.
    pub fn open(path: &Path, opts: &CarmenOptions) -> io::Result<CarmenReader> {
        let file = File::open(path)?;
        CarmenReader::from_reader(file, opts)
    }

    /// Reads a log from any byte source (a file, a slice in a test).
    pub fn from_reader<R: Read + Send + 'static>(
        input: R,
        opts: &CarmenOptions,
    ) -> io::Result<CarmenReader> {
        let mut buffered = BufReader::with_capacity(64 * 1024, input);
        let gz = buffered.fill_buf()?.starts_with(&[0x1f, 0x8b]);
        let input: Box<dyn BufRead + Send> = if gz {
            Box::new(BufReader::with_capacity(
                64 * 1024,
                flate2::bufread::MultiGzDecoder::new(buffered),
            ))
        } else {
            Box::new(buffered)
        };
        Ok(CarmenReader {
            input,
            opts: opts.clone(),
            state: ParseState::default(),
            line: 0,
            buf: Vec::with_capacity(4096),
            done: false,
        })
    }

    /// Counts of what has been read so far.
    pub fn counts(&self) -> &CarmenCounts {
        &self.state.counts
    }

    /// What the lines so far said: counts, `PARAM` values, the `FLASER`
    /// readings' no-return evidence.
    pub fn state(&self) -> &ParseState {
        &self.state
    }

    /// Number of the last line read (1-based; 0 before the first).
    pub fn line(&self) -> u64 {
        self.line
    }

    /// Reads one raw line into `buf`, keeping at most [`MAX_LINE_BYTES`].
    /// `Ok(false)` at the end of input. An over-long line sets `too_long`,
    /// and the rest of it is read and dropped so the next line starts clean.
    fn read_raw_line(&mut self, too_long: &mut bool) -> io::Result<bool> {
        self.buf.clear();
        *too_long = false;
        let limit = (MAX_LINE_BYTES + 1) as u64;
        let n = (&mut self.input)
            .take(limit)
            .read_until(b'\n', &mut self.buf)?;
        if n == 0 {
            return Ok(false);
        }
        if self.buf.last() != Some(&b'\n') && self.buf.len() > MAX_LINE_BYTES {
            *too_long = true;
            // Skip the rest of the line without keeping it.
            loop {
                let chunk = self.input.fill_buf()?;
                if chunk.is_empty() {
                    break;
                }
                match chunk.iter().position(|&b| b == b'\n') {
                    Some(i) => {
                        self.input.consume(i + 1);
                        break;
                    }
                    None => {
                        let len = chunk.len();
                        self.input.consume(len);
                    }
                }
            }
        }
        Ok(true)
    }

    fn fail(&mut self, kind: LineErrorKind) -> LineError {
        self.state.counts.lines += 1;
        self.state.counts.malformed += 1;
        LineError {
            line: self.line,
            kind,
        }
    }
}

impl Iterator for CarmenReader {
    type Item = Result<Record, LineError>;

    fn next(&mut self) -> Option<Self::Item> {
        while !self.done {
            let mut too_long = false;
            match self.read_raw_line(&mut too_long) {
                Ok(false) => {
                    self.done = true;
                    return None;
                }
                Ok(true) => {}
                Err(e) => {
                    self.done = true;
                    self.line += 1;
                    return Some(Err(self.fail(LineErrorKind::Io(e))));
                }
            }
            self.line += 1;
            if too_long {
                self.done = self.opts.strict;
                return Some(Err(self.fail(LineErrorKind::TooLong {
                    limit_bytes: MAX_LINE_BYTES,
                })));
            }
            let Ok(text) = std::str::from_utf8(&self.buf) else {
                self.done = self.opts.strict;
                return Some(Err(self.fail(LineErrorKind::NotUtf8)));
            };
            match parse_line(text, self.line, &self.opts, &mut self.state) {
                Ok(Some(r)) => return Some(Ok(r)),
                Ok(None) => continue,
                Err(e) => {
                    self.done = self.opts.strict;
                    return Some(Err(e));
                }
            }
        }
        None
    }
}

/// Where an [`OdometryTrack`] takes its poses from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OdomSource {
    /// `ODOM` lines.
    OdomLines,
    /// The odometry pose of each laser line.
    LaserLines,
    /// `ODOM` lines if the log has any, else the laser lines.
    Auto,
}

/// Odometry poses over time, for interpolation at scan times.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct OdometryTrack {
    /// Sorted by time; equal stamps keep the first sample.
    samples: Vec<(Stamp, Pose2)>,
}

impl OdometryTrack {
    /// A track from samples in any order (some logs have a few out of order).
    pub fn new(mut samples: Vec<(Stamp, Pose2)>) -> OdometryTrack {
        samples.sort_by_key(|s| s.0);
        samples.dedup_by_key(|s| s.0);
        OdometryTrack { samples }
    }

    /// The track from records of a log.
    pub fn from_records<'a, I>(records: I, source: OdomSource) -> OdometryTrack
    where
        I: IntoIterator<Item = &'a Record>,
        I::IntoIter: Clone,
    {
        let records = records.into_iter();
        let source = match source {
            OdomSource::Auto if records.clone().any(|r| matches!(r, Record::Odom(_))) => {
                OdomSource::OdomLines
            }
            OdomSource::Auto => OdomSource::LaserLines,
            s => s,
        };
        let samples = records
            .filter_map(|r| match (r, source) {
                (Record::Odom(o), OdomSource::OdomLines) => {
                    Some((o.odometry.stamp, o.odometry.pose))
                }
                (Record::Laser(l), OdomSource::LaserLines) => {
                    l.odom_pose.map(|p| (l.scan.stamp, p))
                }
                _ => None,
            })
            .collect();
        OdometryTrack::new(samples)
    }

    /// The samples, sorted by time.
    pub fn samples(&self) -> &[(Stamp, Pose2)] {
        &self.samples
    }

    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// The pose at `t`: linear in x and y, along the shorter arc in theta,
    /// between the samples around `t`. `None` outside the track's time span
    /// (extrapolating odometry would invent motion).
    pub fn at(&self, t: Stamp) -> Option<Pose2> {
        let i = self.samples.partition_point(|s| s.0 < t);
        let (t1, p1) = *self.samples.get(i)?;
        if t1 == t {
            return Some(p1);
        }
        let (t0, p0) = *self.samples.get(i.checked_sub(1)?)?;
        // Stamps as integers keep the fraction exact even for epoch times;
        // as i128, two stamps up to ±292 years apart (all `parse_stamp`
        // gives) subtract without overflow.
        let a = (i128::from(t.0) - i128::from(t0.0)) as f64
            / (i128::from(t1.0) - i128::from(t0.0)) as f64;
        let dtheta = wrap_angle(p1.theta_rad - p0.theta_rad);
        Some(Pose2::new(
            p0.x_m + a * (p1.x_m - p0.x_m),
            p0.y_m + a * (p1.y_m - p0.y_m),
            wrap_angle(p0.theta_rad + a * dtheta),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parse_stamp_keeps_microseconds_exactly() {
        assert_eq!(
            parse_stamp("976052890.244111"),
            Some(Stamp(976_052_890_244_111_000))
        );
        assert_eq!(parse_stamp("32.9068"), Some(Stamp(32_906_800_000)));
        assert_eq!(parse_stamp("0"), Some(Stamp(0)));
        assert_eq!(parse_stamp(".5"), Some(Stamp(500_000_000)));
        assert_eq!(parse_stamp("-1.25"), Some(Stamp(-1_250_000_000)));
        // The tenth decimal rounds.
        assert_eq!(parse_stamp("1.0000000015"), Some(Stamp(1_000_000_002)));
        assert_eq!(parse_stamp("1.0000000014"), Some(Stamp(1_000_000_001)));
        assert_eq!(parse_stamp("1e3"), Some(Stamp(1_000_000_000_000)));
        for bad in ["", ".", "-", "1.2.3", "abc", "1,5", "12a", "99999999999999"] {
            assert_eq!(parse_stamp(bad), None, "{bad:?}");
        }
    }

    #[test]
    fn flaser_geometry_follows_carmen_beam_counts() {
        let (a0, inc) = flaser_geometry(180);
        assert_eq!(a0, -FRAC_PI_2);
        assert!((inc - 1f64.to_radians()).abs() < 1e-15);
        let (_, inc) = flaser_geometry(361);
        assert!((inc - 0.5f64.to_radians()).abs() < 1e-15);
        // Unlisted counts spread 180° with both ends included.
        let (_, inc) = flaser_geometry(91);
        assert!((inc - 2f64.to_radians()).abs() < 1e-15);
    }

    #[test]
    fn beam_classifies_no_return_and_errors() {
        assert_eq!(beam(81.83, 80.0), (80.0, BeamStatus::NoReturn));
        assert_eq!(beam(80.0, 80.0), (80.0, BeamStatus::NoReturn));
        assert_eq!(beam(79.99, 80.0), (79.99, BeamStatus::Valid));
        assert_eq!(beam(0.0, 80.0).1, BeamStatus::Error);
        assert!(beam(0.0, 80.0).0.is_nan());
    }

    #[test]
    fn truncated_line_reports_needed_token_count() {
        let mut st = ParseState::default();
        let e =
            parse_line("ODOM 1 2 3", 4, &CarmenOptions::default(), &mut st).expect_err("truncated");
        assert_eq!(e.line, 4);
        assert!(
            matches!(
                e.kind,
                LineErrorKind::WrongTokenCount {
                    message: "ODOM",
                    found: 4,
                    ..
                }
            ),
            "{e}"
        );
        assert_eq!(st.counts.malformed, 1);
    }

    #[test]
    fn hostile_count_is_rejected_before_allocating() {
        let mut st = ParseState::default();
        let e = parse_line(
            "FLASER 4000000000 1 2 3",
            1,
            &CarmenOptions::default(),
            &mut st,
        )
        .expect_err("hostile");
        assert!(
            matches!(e.kind, LineErrorKind::TooManyReadings { .. }),
            "{e}"
        );
    }
}
