//! TUM trajectory files: `timestamp x y z qx qy qz qw`, one pose per line.
//!
//! Owns the text format only: planar poses go out as a yaw quaternion with
//! z = 0, and come back as the yaw of whatever quaternion is read. The
//! timestamp is written from the [`Stamp`]'s integer nanoseconds with exactly
//! six decimals, never through `f64`, so a log's own microseconds survive a
//! replay and the evaluation can match them exactly. Writing always goes
//! through [`crate::io::atomic`]: a reader never sees half a trajectory. This
//! module never decides what a trajectory contains.

use std::fs;
use std::io::{self, Write};
use std::path::Path;

use anyhow::Context;
use fusemap_hal::{Pose2, Stamp};

use crate::io::atomic::write_atomic_with;
use crate::io::carmen::parse_stamp;
use crate::io::lines::records;

/// Formats a stamp as seconds with exactly six decimals, rounded to the
/// nearest microsecond (halves away from zero).
pub fn format_stamp_micros(t: Stamp) -> String {
    let ns = t.as_nanos();
    let neg = ns < 0;
    // u128 keeps i64::MIN's magnitude.
    let mag = u128::from(ns.unsigned_abs());
    let us = (mag + 500) / 1000;
    let sign = if neg && us != 0 { "-" } else { "" };
    format!("{sign}{}.{:06}", us / 1_000_000, us % 1_000_000)
}

/// Writes one pose as a TUM line (with the newline).
pub fn write_line(w: &mut dyn Write, t: Stamp, p: &Pose2) -> io::Result<()> {
    let (qz, qw) = (0.5 * p.theta_rad).sin_cos();
    writeln!(
        w,
        "{} {:.6} {:.6} 0.000000 0.000000 0.000000 {:.9} {:.9}",
        format_stamp_micros(t),
        p.x_m,
        p.y_m,
        qz,
        qw
    )
}

/// Writes a whole trajectory to `path`, atomically.
pub fn write(path: &Path, poses: &[(Stamp, Pose2)]) -> io::Result<()> {
    write_atomic_with(path, |w| {
        for (t, p) in poses {
            write_line(w, *t, p)?;
        }
        Ok(())
    })
}

/// Parses one TUM line (numbered `n` in the error): `None` for a blank line
/// or a `#` comment; otherwise eight numbers, or the error names the line.
pub fn parse_line(n: usize, line: &str) -> anyhow::Result<Option<(Stamp, Pose2)>> {
    let line = line.trim();
    if line.is_empty() || line.starts_with('#') {
        return Ok(None);
    }
    let tok: Vec<&str> = line.split_ascii_whitespace().collect();
    anyhow::ensure!(
        tok.len() == 8,
        "line {n}: expected 8 fields (timestamp x y z qx qy qz qw), found {}",
        tok.len()
    );
    pose_of(n, &tok).map(Some)
}

fn pose_of(n: usize, tok: &[&str]) -> anyhow::Result<(Stamp, Pose2)> {
    let t = parse_stamp(tok[0]).with_context(|| format!("line {n}: bad timestamp {:?}", tok[0]))?;
    let mut v = [0.0f64; 7];
    for (k, s) in tok[1..].iter().enumerate() {
        v[k] = s
            .parse::<f64>()
            .ok()
            .filter(|x| x.is_finite())
            .with_context(|| format!("line {n}: field {}: bad number {s:?}", k + 2))?;
    }
    let [x, y, _z, qx, qy, qz, qw] = v;
    // Yaw of a general quaternion (z-y-x convention); for a planar one
    // this is 2·atan2(qz, qw).
    let yaw = (2.0 * (qw * qz + qx * qy)).atan2(1.0 - 2.0 * (qy * qy + qz * qz));
    Ok((t, Pose2::new(x, y, yaw)))
}

/// Parses TUM text. Blank lines and `#` comments are skipped; any other line
/// must have eight numbers, or the error names its line number.
pub fn parse(text: &str) -> anyhow::Result<Vec<(Stamp, Pose2)>> {
    let mut out = Vec::new();
    for rec in records(text, 8, "timestamp x y z qx qy qz qw") {
        let (n, tok) = rec?;
        out.push(pose_of(n, &tok)?);
    }
    Ok(out)
}

/// Reads a TUM trajectory file.
pub fn read(path: &Path) -> anyhow::Result<Vec<(Stamp, Pose2)>> {
    let text = fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    parse(&text).with_context(|| format!("in {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stamp_formats_with_six_decimals_from_integer_nanos() {
        assert_eq!(
            format_stamp_micros(Stamp(976_052_890_244_111_000)),
            "976052890.244111"
        );
        assert_eq!(format_stamp_micros(Stamp(1_000)), "0.000001");
        assert_eq!(format_stamp_micros(Stamp(1_499)), "0.000001");
        assert_eq!(format_stamp_micros(Stamp(1_500)), "0.000002");
        assert_eq!(format_stamp_micros(Stamp(-2_500_000_000)), "-2.500000");
        assert_eq!(format_stamp_micros(Stamp(-400)), "0.000000");
    }

    #[test]
    fn line_has_yaw_quaternion() {
        let mut buf = Vec::new();
        write_line(
            &mut buf,
            Stamp(1_500_000_000),
            &Pose2::new(1.0, -2.0, std::f64::consts::PI),
        )
        .expect("write");
        let s = String::from_utf8(buf).expect("utf8");
        assert_eq!(
            s,
            "1.500000 1.000000 -2.000000 0.000000 0.000000 0.000000 1.000000000 0.000000000\n"
        );
    }

    #[test]
    fn parse_names_bad_line() {
        let e = parse("# c\n1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 x 1\n").expect_err("bad");
        assert!(format!("{e:#}").contains("line 3"), "{e:#}");
    }
}
