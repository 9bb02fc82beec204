//! Trajectory accuracy by the relation metric of Kümmerle et al. (2009), "On
//! measuring the accuracy of SLAM algorithms", Autonomous Robots 27(4).
//!
//! Owns the `.relations` format (`t1 t2 x y z roll pitch yaw` per line, the
//! reference motion δ* from the pose at t1 to the pose at t2, in the frame of
//! the first) and the metric: for each relation, the estimated poses nearest
//! in time to t1 and t2 (each within a window), δ = p(t1)⁻¹ ⊕ p(t2), the
//! translational error |δ.t − δ*.t| in metres and the rotational error
//! |wrap(δ.θ − δ*.θ)| in degrees. [`evaluate`] is pure; [`run_eval`] reads the
//! files for the CLI. This module never writes files and never prints: the
//! caller prints the [`EvalReport`].

use std::fmt;
use std::fs;
use std::path::Path;

use anyhow::{bail, Context};
use fusemap_hal::sample::wrap_angle;
use fusemap_hal::{Pose2, Stamp};

use crate::io::carmen::{parse_stamp, CarmenOptions, CarmenReader, Record};
use crate::io::lines::records;
use crate::io::tum;

/// One reference relation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Relation {
    pub t1: Stamp,
    pub t2: Stamp,
    /// Reference motion from the pose at `t1` to the pose at `t2`, in the
    /// frame of the first (z, roll and pitch are dropped: the metric is 2D).
    pub delta: Pose2,
}

/// The errors of one relation that was used.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RelationError {
    pub t1: Stamp,
    pub t2: Stamp,
    pub trans_m: f64,
    pub rot_deg: f64,
}

/// Mean and sample standard deviation of a set of values.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Stats {
    pub mean: f64,
    /// Sample standard deviation (n − 1); 0 for fewer than two values.
    pub std: f64,
}

impl Stats {
    pub fn of(values: impl Iterator<Item = f64> + Clone) -> Stats {
        let n = values.clone().count();
        if n == 0 {
            return Stats::default();
        }
        let mean = values.clone().sum::<f64>() / n as f64;
        let std = if n > 1 {
            (values.map(|v| (v - mean) * (v - mean)).sum::<f64>() / (n - 1) as f64).sqrt()
        } else {
            0.0
        };
        Stats { mean, std }
    }
}

/// The result of an evaluation.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EvalReport {
    /// Relations with an estimated pose inside the window at both ends.
    pub used: usize,
    /// Relations without.
    pub skipped: usize,
    pub window_s: f64,
    pub offset_s: f64,
    /// Translational error, metres.
    pub trans_m: Stats,
    /// Squared translational error, m².
    pub trans_sq_m2: Stats,
    /// Rotational error, degrees.
    pub rot_deg: Stats,
    /// Squared rotational error, deg².
    pub rot_sq_deg2: Stats,
    /// Per relation, in the order of the relations file.
    pub errors: Vec<RelationError>,
}

impl fmt::Display for EvalReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "relations used: {} (skipped {}: no estimated pose within {} s; offset {} s)",
            self.used, self.skipped, self.window_s, self.offset_s
        )?;
        writeln!(
            f,
            "translational error: {:.4} ± {:.4} m    squared: {:.6} ± {:.6} m²",
            self.trans_m.mean, self.trans_m.std, self.trans_sq_m2.mean, self.trans_sq_m2.std
        )?;
        write!(
            f,
            "rotational error:    {:.3} ± {:.3} deg  squared: {:.4} ± {:.4} deg²",
            self.rot_deg.mean, self.rot_deg.std, self.rot_sq_deg2.mean, self.rot_sq_deg2.std
        )
    }
}

/// Parses a `.relations` file's text. Blank and `#` lines are skipped.
pub fn parse_relations(text: &str) -> anyhow::Result<Vec<Relation>> {
    let mut out = Vec::new();
    for rec in records(text, 8, "t1 t2 x y z roll pitch yaw") {
        let (n, tok) = rec?;
        let stamp = |k: usize| {
            parse_stamp(tok[k]).with_context(|| format!("line {n}: bad timestamp {:?}", tok[k]))
        };
        let num = |k: usize| {
            tok[k]
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .with_context(|| format!("line {n}: field {}: bad number {:?}", k + 1, tok[k]))
        };
        out.push(Relation {
            t1: stamp(0)?,
            t2: stamp(1)?,
            delta: Pose2::new(num(2)?, num(3)?, num(7)?),
        });
        // z, roll and pitch must still be numbers, or the line is not a relation.
        num(4)?;
        num(5)?;
        num(6)?;
    }
    Ok(out)
}

/// Reads a `.relations` file.
pub fn read_relations(path: &Path) -> anyhow::Result<Vec<Relation>> {
    let text = fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    parse_relations(&text).with_context(|| format!("in {}", path.display()))
}

/// The pose nearest in time to `t`, if within `window_ns`. `traj` is sorted.
fn nearest(traj: &[(Stamp, Pose2)], t: Stamp, window_ns: i64) -> Option<Pose2> {
    let i = traj.partition_point(|s| s.0 < t);
    let after = traj.get(i);
    let before = i.checked_sub(1).and_then(|j| traj.get(j));
    let best = match (before, after) {
        (Some(b), Some(a)) => {
            if t.0.saturating_sub(b.0 .0) <= a.0 .0.saturating_sub(t.0) {
                b
            } else {
                a
            }
        }
        (Some(b), None) => b,
        (None, Some(a)) => a,
        (None, None) => return None,
    };
    (best.0 .0.abs_diff(t.0) <= window_ns.unsigned_abs()).then_some(best.1)
}

/// Scores a trajectory against relations. `offset_s` is added to the
/// relation times before matching (for a trajectory on another clock);
/// `window_s` is how far the nearest pose may be from each relation time.
pub fn evaluate(
    trajectory: &[(Stamp, Pose2)],
    relations: &[Relation],
    window_s: f64,
    offset_s: f64,
) -> EvalReport {
    let mut traj = trajectory.to_vec();
    traj.sort_by_key(|s| s.0);
    let window_ns = Stamp::from_secs_f64(window_s.max(0.0)).as_nanos();
    let offset_ns = Stamp::from_secs_f64(offset_s).as_nanos();
    let mut errors = Vec::new();
    for r in relations {
        let t1 = Stamp(r.t1.0.saturating_add(offset_ns));
        let t2 = Stamp(r.t2.0.saturating_add(offset_ns));
        let (Some(p1), Some(p2)) = (nearest(&traj, t1, window_ns), nearest(&traj, t2, window_ns))
        else {
            continue;
        };
        let d = p1.between(&p2);
        let trans_m = (d.x_m - r.delta.x_m).hypot(d.y_m - r.delta.y_m);
        let rot_deg = wrap_angle(d.theta_rad - r.delta.theta_rad)
            .abs()
            .to_degrees();
        errors.push(RelationError {
            t1: r.t1,
            t2: r.t2,
            trans_m,
            rot_deg,
        });
    }
    let e = &errors;
    EvalReport {
        used: e.len(),
        skipped: relations.len() - e.len(),
        window_s,
        offset_s,
        trans_m: Stats::of(e.iter().map(|x| x.trans_m)),
        trans_sq_m2: Stats::of(e.iter().map(|x| x.trans_m * x.trans_m)),
        rot_deg: Stats::of(e.iter().map(|x| x.rot_deg)),
        rot_sq_deg2: Stats::of(e.iter().map(|x| x.rot_deg * x.rot_deg)),
        errors,
    }
}

/// A trajectory scored against reference poses (absolute trajectory
/// error): the rigid 2D motion (rotation and translation, no scale) that
/// brings the estimate's positions nearest the reference's in the least
/// squares sense (Horn's closed form, in the plane), then the distance of
/// each pose from its reference.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct AbsoluteReport {
    /// Estimated poses with a reference pose within the window.
    pub used: usize,
    /// Estimated poses without.
    pub skipped: usize,
    pub window_s: f64,
    /// Root mean square of the position errors after alignment, metres.
    pub rms_m: f64,
    pub max_m: f64,
    /// Root mean square of the heading errors after alignment, degrees.
    pub heading_rms_deg: f64,
    /// The alignment's rotation, degrees (the estimate's frame is its own).
    pub rotation_deg: f64,
}

impl fmt::Display for AbsoluteReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "poses used: {} (skipped {}: no reference pose within {} s); aligned by a rotation of {:.1} deg",
            self.used, self.skipped, self.window_s, self.rotation_deg
        )?;
        write!(
            f,
            "absolute error: rms {:.3} m, max {:.3} m, heading rms {:.2} deg",
            self.rms_m, self.max_m, self.heading_rms_deg
        )
    }
}

/// Scores `trajectory` against the poses of `reference`, each estimated
/// pose paired with the reference pose nearest in time (within `window_s`).
pub fn absolute_error(
    trajectory: &[(Stamp, Pose2)],
    reference: &[(Stamp, Pose2)],
    window_s: f64,
) -> AbsoluteReport {
    let mut refs = reference.to_vec();
    refs.sort_by_key(|s| s.0);
    let window_ns = Stamp::from_secs_f64(window_s.max(0.0)).as_nanos();
    let pairs: Vec<(Pose2, Pose2)> = trajectory
        .iter()
        .filter_map(|&(t, p)| nearest(&refs, t, window_ns).map(|r| (p, r)))
        .collect();
    let mut report = AbsoluteReport {
        used: pairs.len(),
        skipped: trajectory.len() - pairs.len(),
        window_s,
        ..AbsoluteReport::default()
    };
    if pairs.is_empty() {
        return report;
    }
    let n = pairs.len() as f64;
    let (mut ax, mut ay, mut bx, mut by) = (0.0, 0.0, 0.0, 0.0);
    for (a, b) in &pairs {
        ax += a.x_m / n;
        ay += a.y_m / n;
        bx += b.x_m / n;
        by += b.y_m / n;
    }
    let (mut dot, mut cross) = (0.0, 0.0);
    for (a, b) in &pairs {
        let (u, v) = ((a.x_m - ax, a.y_m - ay), (b.x_m - bx, b.y_m - by));
        dot += u.0 * v.0 + u.1 * v.1;
        cross += u.0 * v.1 - u.1 * v.0;
    }
    let angle = cross.atan2(dot);
    let (s, c) = angle.sin_cos();
    let (mut sq, mut max, mut hsq) = (0.0f64, 0.0f64, 0.0f64);
    for (a, b) in &pairs {
        let (u, v) = (a.x_m - ax, a.y_m - ay);
        let e = (bx + c * u - s * v - b.x_m).hypot(by + s * u + c * v - b.y_m);
        sq += e * e;
        max = max.max(e);
        let h = wrap_angle(a.theta_rad + angle - b.theta_rad).to_degrees();
        hsq += h * h;
    }
    report.rms_m = (sq / n).sqrt();
    report.max_m = max;
    report.heading_rms_deg = (hsq / n).sqrt();
    report.rotation_deg = angle.to_degrees();
    report
}

/// The CLI's `eval --absolute`: both files hold poses (TUM or CARMEN log).
pub fn run_absolute(
    trajectory: &Path,
    reference: &Path,
    window_s: f64,
) -> anyhow::Result<AbsoluteReport> {
    if !(window_s.is_finite() && window_s >= 0.0) {
        bail!("window must be a non-negative number of seconds, got {window_s}");
    }
    let traj = read_trajectory(trajectory)?;
    let refs = read_trajectory(reference)?;
    let r = absolute_error(&traj, &refs, window_s);
    if r.used == 0 {
        bail!(
            "no pose of {} has a pose of {} within {window_s} s",
            trajectory.display(),
            reference.display()
        );
    }
    Ok(r)
}

/// Reads an estimated trajectory: a TUM file, or a CARMEN log (plain or gzip)
/// whose laser lines' logged laser poses are the estimate (as in
/// GMapping-corrected logs). Told apart by content: a TUM line starts with a
/// number, a CARMEN line with a message name.
pub fn read_trajectory(path: &Path) -> anyhow::Result<Vec<(Stamp, Pose2)>> {
    let bytes = fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let gz = bytes.starts_with(&[0x1f, 0x8b]);
    let is_tum = !gz && {
        let text = String::from_utf8_lossy(&bytes);
        text.lines()
            .map(str::trim)
            .find(|l| !l.is_empty() && !l.starts_with('#'))
            .and_then(|l| l.split_ascii_whitespace().next())
            .is_some_and(|t| parse_stamp(t).is_some())
    };
    if is_tum {
        let text =
            String::from_utf8(bytes).with_context(|| format!("{}: not UTF-8", path.display()))?;
        return tum::parse(&text).with_context(|| format!("in {}", path.display()));
    }
    let reader = CarmenReader::from_reader(std::io::Cursor::new(bytes), &CarmenOptions::default())
        .with_context(|| format!("opening {}", path.display()))?;
    let mut poses = Vec::new();
    for rec in reader {
        let rec = rec.with_context(|| format!("in {}", path.display()))?;
        if let Record::Laser(l) = rec {
            if let Some(p) = l.laser_pose {
                poses.push((l.scan.stamp, p));
            }
        }
    }
    if poses.is_empty() {
        bail!("{}: no laser poses in this CARMEN log", path.display());
    }
    Ok(poses)
}

/// The CLI's `eval`: reads both files and scores the trajectory.
pub fn run_eval(
    trajectory: &Path,
    relations: &Path,
    window_s: f64,
    offset_s: f64,
) -> anyhow::Result<EvalReport> {
    if !(window_s.is_finite() && window_s >= 0.0) {
        bail!("window must be a non-negative number of seconds, got {window_s}");
    }
    if !offset_s.is_finite() {
        bail!("offset must be a finite number of seconds, got {offset_s}");
    }
    let traj = read_trajectory(trajectory)?;
    let rels = read_relations(relations)?;
    Ok(evaluate(&traj, &rels, window_s, offset_s))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_use_sample_standard_deviation() {
        let s = Stats::of([1.0, 2.0, 3.0, 4.0].into_iter());
        assert!((s.mean - 2.5).abs() < 1e-12);
        // Σ(x−2.5)² = 5, / 3.
        assert!((s.std - (5.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert_eq!(
            Stats::of([7.0].into_iter()),
            Stats {
                mean: 7.0,
                std: 0.0
            }
        );
    }

    #[test]
    fn exact_trajectory_scores_zero_and_misses_are_skipped() {
        let s = |t: i64| Stamp(t * 1_000_000_000);
        let traj = vec![
            (s(1), Pose2::new(0.0, 0.0, 0.0)),
            (s(2), Pose2::new(1.0, 0.0, std::f64::consts::FRAC_PI_2)),
            (s(3), Pose2::new(1.0, 1.0, std::f64::consts::PI)),
        ];
        let rels = vec![
            // From pose 2, pose 3 is 1 m ahead and turned 90° left.
            Relation {
                t1: s(2),
                t2: s(3),
                delta: Pose2::new(1.0, 0.0, std::f64::consts::FRAC_PI_2),
            },
            // A reference that is 0.3 m and 10° off.
            Relation {
                t1: s(1),
                t2: s(2),
                delta: Pose2::new(1.0, 0.3, std::f64::consts::FRAC_PI_2 + 10f64.to_radians()),
            },
            Relation {
                t1: s(3),
                t2: s(9),
                delta: Pose2::IDENTITY,
            },
        ];
        let r = evaluate(&traj, &rels, 0.001, 0.0);
        assert_eq!((r.used, r.skipped), (2, 1));
        assert!(r.errors[0].trans_m < 1e-12 && r.errors[0].rot_deg < 1e-9);
        assert!((r.errors[1].trans_m - 0.3).abs() < 1e-12);
        assert!((r.errors[1].rot_deg - 10.0).abs() < 1e-9);
        // The offset is added to the relation times: 3 s and 4 s, moved by
        // −1 s, land on the poses of the first relation.
        let late = [Relation {
            t1: s(3),
            t2: s(4),
            ..rels[0]
        }];
        assert_eq!(evaluate(&traj, &late, 0.001, 0.0).used, 0);
        let r = evaluate(&traj, &late, 0.001, -1.0);
        assert_eq!(r.used, 1);
        assert!(r.errors[0].trans_m < 1e-12 && r.errors[0].rot_deg < 1e-9);
    }

    #[test]
    fn nearest_respects_the_window() {
        let traj = vec![
            (Stamp(1_000), Pose2::IDENTITY),
            (Stamp(3_000), Pose2::new(1.0, 0.0, 0.0)),
        ];
        assert_eq!(
            nearest(&traj, Stamp(2_900), 100),
            Some(Pose2::new(1.0, 0.0, 0.0))
        );
        assert_eq!(nearest(&traj, Stamp(2_000), 999), None);
        assert_eq!(nearest(&traj, Stamp(2_000), 1_000), Some(Pose2::IDENTITY));
        assert_eq!(nearest(&[], Stamp(0), 1_000), None);
    }

    #[test]
    fn a_rotated_and_shifted_copy_scores_zero_and_a_bent_one_its_bend() {
        let s = |t: i64| Stamp(t * 1_000_000_000);
        // An L: 4 m along x, then 3 m along y.
        let truth: Vec<(Stamp, Pose2)> = (0..8)
            .map(|k| {
                let (x, y, th) = if k <= 4 {
                    (f64::from(k), 0.0, 0.0)
                } else {
                    (4.0, f64::from(k - 4), std::f64::consts::FRAC_PI_2)
                };
                (s(k.into()), Pose2::new(x, y, th))
            })
            .collect();
        // The same path in a frame turned 30° and moved (5, -2).
        let frame = Pose2::new(5.0, -2.0, 30f64.to_radians());
        let copy: Vec<_> = truth.iter().map(|&(t, p)| (t, frame.compose(&p))).collect();
        let r = absolute_error(&copy, &truth, 0.001);
        assert_eq!((r.used, r.skipped), (8, 0));
        assert!(r.rms_m < 1e-9 && r.heading_rms_deg < 1e-9, "{r:?}");
        assert!((r.rotation_deg + 30.0).abs() < 1e-9, "{r:?}");
        // The last pose 0.8 m off: after the best fit the error is spread,
        // its square sum no more than the one point's 0.64 m².
        let mut bent = copy.clone();
        bent[7].1 = frame.compose(&Pose2::new(4.8, 3.0, std::f64::consts::FRAC_PI_2));
        let r = absolute_error(&bent, &truth, 0.001);
        assert!(
            r.rms_m > 0.05 && r.rms_m * r.rms_m * 8.0 <= 0.64 + 1e-9,
            "{r:?}"
        );
        assert!(r.max_m < 0.8 && r.max_m > 0.4, "{r:?}");
        // No reference within the window: nothing used.
        let late: Vec<_> = truth
            .iter()
            .map(|&(t, p)| (Stamp(t.0 + 500_000_000), p))
            .collect();
        assert_eq!(absolute_error(&copy, &late, 0.1).used, 0);
    }
}
