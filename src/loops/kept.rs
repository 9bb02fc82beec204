//! The node scans and sonar sweeps as the back end keeps them for the
//! redraw and the loop search, in less memory than the samples take, and
//! given back exactly: whatever is drawn or matched from them is what the
//! samples themselves give.
//!
//! Owns [`KeptScan`], a laser scan whose ranges are stored as the whole
//! multiples of the device's unit they came as (the LMS 2xx reports
//! millimetres or centimetres: `firmware-notes/`, and its decoder turns
//! them into metres as `(units · metres per unit) as f32`), with the beam
//! status folded into the same code. A scan is stored so only when every
//! beam decodes back to the very bits it came with; any other scan (a log
//! with ranges of its own, a range cut by the pipeline) is kept as it
//! came. Either way [`KeptScan::scan`] gives back the scan exactly.
//!
//! And [`KeptReadings`], a sonar sweep placed relative to its node: each
//! reading's mount there is `rel ∘ (place ∘ mount)`, with `rel` the node's
//! view of the sweep's reference pose, `place` where the robot was at the
//! reading's stamp seen from that reference (one per stamp: the RFLEX
//! reports a few transducers at a time) and `mount` the transducer's
//! place on the robot (one per transducer, shared by every sweep). Kept
//! as those parts and composed again when asked for, it gives the very
//! bits the composed mounts had, in less than two thirds of the memory.
//! Pure data, no I/O.

use std::sync::Arc;

use crate::hal::sample::{
    BeamStatus, LaserScan, Pose2, SonarReading, SonarStatus, SonarSweep, Stamp,
};

/// Metres per unit tried, in order: the LMS 2xx's millimetre and
/// centimetre modes.
const UNITS_M: [f64; 2] = [0.001, 0.01];

/// Codes above the ranges: a beam without a valid return (its range is
/// the scan's maximum for `NoReturn`, NaN for the other two).
const CODE_NO_RETURN: u16 = u16::MAX - 2;
const CODE_DAZZLED: u16 = u16::MAX - 1;
const CODE_ERROR: u16 = u16::MAX;

/// A laser scan kept for later: see the module documentation.
#[derive(Clone, Debug, PartialEq)]
pub struct KeptScan {
    stamp: Stamp,
    mount: Pose2,
    angle_min_rad: f64,
    angle_increment_rad: f64,
    max_range_m: f32,
    beams: Beams,
}

#[derive(Clone, Debug, PartialEq)]
enum Beams {
    /// Per beam, the range in whole units (below [`CODE_NO_RETURN`]) or
    /// the code of its status.
    Units {
        metres_per_unit: f64,
        codes: Box<[u16]>,
    },
    /// As the scan came.
    Plain {
        ranges_m: Box<[f32]>,
        status: Box<[BeamStatus]>,
    },
}

impl KeptScan {
    /// The scan, kept compactly when its ranges allow (see the module
    /// documentation).
    pub fn new(scan: &LaserScan) -> KeptScan {
        let beams = UNITS_M
            .iter()
            .find_map(|&unit| units_of(scan, unit))
            .unwrap_or_else(|| Beams::Plain {
                ranges_m: scan.ranges_m.clone().into_boxed_slice(),
                status: scan.status.clone().into_boxed_slice(),
            });
        KeptScan {
            stamp: scan.stamp,
            mount: scan.mount,
            angle_min_rad: scan.angle_min_rad,
            angle_increment_rad: scan.angle_increment_rad,
            max_range_m: scan.max_range_m,
            beams,
        }
    }

    /// The scan exactly as it was given to [`KeptScan::new`].
    pub fn scan(&self) -> LaserScan {
        let (ranges_m, status) = match &self.beams {
            Beams::Units {
                metres_per_unit,
                codes,
            } => codes
                .iter()
                .map(|&c| match c {
                    CODE_NO_RETURN => (self.max_range_m, BeamStatus::NoReturn),
                    CODE_DAZZLED => (f32::NAN, BeamStatus::Dazzled),
                    CODE_ERROR => (f32::NAN, BeamStatus::Error),
                    k => (range_of(k, *metres_per_unit), BeamStatus::Valid),
                })
                .unzip(),
            Beams::Plain { ranges_m, status } => (ranges_m.to_vec(), status.to_vec()),
        };
        LaserScan {
            stamp: self.stamp,
            mount: self.mount,
            angle_min_rad: self.angle_min_rad,
            angle_increment_rad: self.angle_increment_rad,
            max_range_m: self.max_range_m,
            ranges_m,
            status,
        }
    }

    pub fn stamp(&self) -> Stamp {
        self.stamp
    }

    /// The same scan with another stamp.
    pub fn with_stamp(self, stamp: Stamp) -> KeptScan {
        KeptScan { stamp, ..self }
    }

    /// Number of beams.
    pub fn len(&self) -> usize {
        match &self.beams {
            Beams::Units { codes, .. } => codes.len(),
            Beams::Plain { ranges_m, .. } => ranges_m.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// True when the beams are kept as units (two bytes a beam).
    pub fn is_compact(&self) -> bool {
        matches!(self.beams, Beams::Units { .. })
    }

    /// Bytes held, roughly (the struct and its beams).
    pub fn memory_bytes(&self) -> usize {
        let beams = match &self.beams {
            Beams::Units { codes, .. } => codes.len() * 2,
            Beams::Plain { ranges_m, .. } => ranges_m.len() * 5,
        };
        std::mem::size_of::<KeptScan>() + beams
    }
}

impl From<LaserScan> for KeptScan {
    fn from(scan: LaserScan) -> KeptScan {
        KeptScan::new(&scan)
    }
}

/// Metres of `units` whole units, as the LMS decoder computes them.
#[inline]
fn range_of(units: u16, metres_per_unit: f64) -> f32 {
    (f64::from(units) * metres_per_unit) as f32
}

/// The scan's beams as codes in units of `metres_per_unit`, if every beam
/// comes back bit for bit.
fn units_of(scan: &LaserScan, metres_per_unit: f64) -> Option<Beams> {
    if scan.ranges_m.len() != scan.status.len() {
        return None;
    }
    let same = |a: f32, b: f32| a.to_bits() == b.to_bits();
    let codes = scan
        .ranges_m
        .iter()
        .zip(&scan.status)
        .map(|(&r, &s)| match s {
            BeamStatus::Valid => {
                let k = (f64::from(r) / metres_per_unit).round();
                if !(0.0..f64::from(CODE_NO_RETURN)).contains(&k) {
                    return None;
                }
                let k = k as u16;
                same(range_of(k, metres_per_unit), r).then_some(k)
            }
            BeamStatus::NoReturn => same(r, scan.max_range_m).then_some(CODE_NO_RETURN),
            BeamStatus::Dazzled => same(r, f32::NAN).then_some(CODE_DAZZLED),
            BeamStatus::Error => same(r, f32::NAN).then_some(CODE_ERROR),
        })
        .collect::<Option<Vec<u16>>>()?;
    Some(Beams::Units {
        metres_per_unit,
        codes: codes.into_boxed_slice(),
    })
}

/// The transducers' mounts on the robot, by index, as sweeps came with
/// them: what [`KeptReadings::placed`] shares between sweeps.
pub type Layout = Arc<Vec<Option<Pose2>>>;

/// A sonar sweep kept for the redraw, its readings' mounts relative to its
/// node: see the module documentation.
#[derive(Clone, Debug, PartialEq)]
pub struct KeptReadings {
    stamp: Stamp,
    form: SweepForm,
}

#[derive(Clone, Debug, PartialEq)]
enum SweepForm {
    /// As the parts the mounts are composed of.
    Placed {
        rel: Pose2,
        /// Per distinct stamp, the robot's place then.
        places: Box<[(Stamp, Pose2)]>,
        layout: Layout,
        readings: Box<[Packed]>,
    },
    /// As it came.
    Plain(Box<[SonarReading]>),
}

/// One reading of a placed sweep: eight bytes.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Packed {
    range_m: f32,
    index: u8,
    /// Index into the sweep's places.
    place: u8,
    echo: bool,
}

impl KeptReadings {
    /// A sweep whose readings' mounts are already where they are kept.
    pub fn plain(sweep: &SonarSweep) -> KeptReadings {
        KeptReadings {
            stamp: sweep.stamp,
            form: SweepForm::Plain(sweep.readings.clone().into_boxed_slice()),
        }
    }

    /// The sweep `sweep` (mounts on the robot) kept with reading i's mount
    /// `rel ∘ (places[i] ∘ mount)`. Each mount must be the one `layout`
    /// holds for its transducer (a new transducer is added to it, a copy
    /// if others share it); a sweep where one is not, or whose places are
    /// too many, is kept composed, as [`KeptReadings::plain`] keeps it.
    pub fn placed(
        sweep: &SonarSweep,
        places: &[Pose2],
        rel: &Pose2,
        layout: &mut Layout,
    ) -> KeptReadings {
        let composed = || {
            let mut s = sweep.clone();
            for (r, p) in s.readings.iter_mut().zip(places) {
                r.mount = rel.compose(&p.compose(&r.mount));
            }
            KeptReadings::plain(&s)
        };
        if places.len() != sweep.readings.len() {
            return composed();
        }
        let same = |a: &Pose2, b: &Pose2| {
            a.x_m.to_bits() == b.x_m.to_bits()
                && a.y_m.to_bits() == b.y_m.to_bits()
                && a.theta_rad.to_bits() == b.theta_rad.to_bits()
        };
        let mut distinct: Vec<(Stamp, Pose2)> = Vec::new();
        let mut packed = Vec::with_capacity(sweep.readings.len());
        for (r, p) in sweep.readings.iter().zip(places) {
            let i = usize::from(r.index);
            match layout.get(i).copied().flatten() {
                Some(m) if same(&m, &r.mount) => {}
                Some(_) => return composed(),
                None => {
                    let l = Arc::make_mut(layout);
                    if l.len() <= i {
                        l.resize(i + 1, None);
                    }
                    l[i] = Some(r.mount);
                }
            }
            let place = match distinct
                .iter()
                .position(|(t, q)| *t == r.stamp && same(q, p))
            {
                Some(k) => k,
                None => {
                    distinct.push((r.stamp, *p));
                    distinct.len() - 1
                }
            };
            let Ok(place) = u8::try_from(place) else {
                return composed();
            };
            packed.push(Packed {
                range_m: r.range_m,
                index: r.index,
                place,
                echo: r.status == SonarStatus::Echo,
            });
        }
        KeptReadings {
            stamp: sweep.stamp,
            form: SweepForm::Placed {
                rel: *rel,
                places: distinct.into_boxed_slice(),
                layout: layout.clone(),
                readings: packed.into_boxed_slice(),
            },
        }
    }

    /// The sweep with its readings' mounts relative to the node, as they
    /// were composed.
    pub fn sweep(&self) -> SonarSweep {
        let readings = match &self.form {
            SweepForm::Plain(r) => r.to_vec(),
            SweepForm::Placed {
                rel,
                places,
                layout,
                readings,
            } => readings
                .iter()
                .map(|p| {
                    let (stamp, place) = places[usize::from(p.place)];
                    let mount = layout
                        .get(usize::from(p.index))
                        .copied()
                        .flatten()
                        .unwrap_or_default();
                    SonarReading {
                        stamp,
                        index: p.index,
                        mount: rel.compose(&place.compose(&mount)),
                        range_m: p.range_m,
                        status: if p.echo {
                            SonarStatus::Echo
                        } else {
                            SonarStatus::NoEcho
                        },
                    }
                })
                .collect(),
        };
        SonarSweep {
            stamp: self.stamp,
            readings,
        }
    }

    /// Readings in the sweep.
    pub fn len(&self) -> usize {
        match &self.form {
            SweepForm::Plain(r) => r.len(),
            SweepForm::Placed { readings, .. } => readings.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// True when kept as parts.
    pub fn is_placed(&self) -> bool {
        matches!(self.form, SweepForm::Placed { .. })
    }

    /// Bytes held, roughly (the layout, shared, not counted).
    pub fn memory_bytes(&self) -> usize {
        std::mem::size_of::<KeptReadings>()
            + match &self.form {
                SweepForm::Plain(r) => r.len() * std::mem::size_of::<SonarReading>(),
                SweepForm::Placed {
                    places, readings, ..
                } => {
                    places.len() * std::mem::size_of::<(Stamp, Pose2)>()
                        + readings.len() * std::mem::size_of::<Packed>()
                }
            }
    }
}

impl From<SonarSweep> for KeptReadings {
    fn from(sweep: SonarSweep) -> KeptReadings {
        KeptReadings::plain(&sweep)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scan_of(ranges_m: Vec<f32>, status: Vec<BeamStatus>) -> LaserScan {
        LaserScan {
            stamp: Stamp(42),
            mount: Pose2::new(0.1, -0.02, 0.003),
            angle_min_rad: -std::f64::consts::FRAC_PI_2,
            angle_increment_rad: std::f64::consts::PI / 180.0,
            max_range_m: (8191.0f64 * 0.001) as f32,
            ranges_m,
            status,
        }
    }

    fn bits(s: &LaserScan) -> Vec<u32> {
        s.ranges_m.iter().map(|r| r.to_bits()).collect()
    }

    #[test]
    fn a_scan_in_millimetres_comes_back_bit_for_bit_from_two_bytes_a_beam() {
        // Every millimetre value the LMS reports in its 8 m mode, decoded
        // as its decoder does, and each kind of beam without a return.
        let max = (8191.0f64 * 0.001) as f32;
        let mut ranges: Vec<f32> = (0..8183u16).map(|k| range_of(k, 0.001)).collect();
        let mut status = vec![BeamStatus::Valid; ranges.len()];
        ranges.extend([max, f32::NAN, f32::NAN]);
        status.extend([BeamStatus::NoReturn, BeamStatus::Dazzled, BeamStatus::Error]);
        let s = scan_of(ranges, status);
        let k = KeptScan::new(&s);
        assert!(k.is_compact());
        assert_eq!(k.len(), s.len());
        let back = k.scan();
        assert_eq!(bits(&back), bits(&s));
        assert_eq!(back.status, s.status);
        assert_eq!(
            (back.stamp, back.mount, back.max_range_m),
            (s.stamp, s.mount, s.max_range_m)
        );
        assert_eq!(
            (back.angle_min_rad, back.angle_increment_rad),
            (s.angle_min_rad, s.angle_increment_rad)
        );
        assert!(k.memory_bytes() < s.len() * 5 / 2 + 200);
    }

    #[test]
    fn a_scan_in_centimetres_is_kept_compact_too() {
        let ranges: Vec<f32> = (0..361u16).map(|k| range_of(k * 20, 0.01)).collect();
        let s = scan_of(ranges, vec![BeamStatus::Valid; 361]);
        let k = KeptScan::new(&s);
        assert!(k.is_compact());
        assert_eq!(bits(&k.scan()), bits(&s));
    }

    #[test]
    fn ranges_of_no_unit_are_kept_as_they_came() {
        // A range off the millimetre grid, a negative zero, a no-return
        // beam whose range is not the maximum, a NaN of another payload:
        // each alone keeps the scan as it came, and it comes back exactly.
        let odd_nan = f32::from_bits(f32::NAN.to_bits() | 1);
        let cases = [
            (1.0005f32, BeamStatus::Valid),
            (-0.0, BeamStatus::Valid),
            (3.0, BeamStatus::NoReturn),
            (odd_nan, BeamStatus::Error),
            (f32::NAN, BeamStatus::Valid),
            (1e6, BeamStatus::Valid),
        ];
        for (r, st) in cases {
            let s = scan_of(
                vec![1.0, r, 2.5],
                vec![BeamStatus::Valid, st, BeamStatus::Valid],
            );
            let k = KeptScan::new(&s);
            assert!(!k.is_compact(), "{r} {st:?}");
            let back = k.scan();
            assert_eq!(bits(&back), bits(&s), "{r} {st:?}");
            assert_eq!(back.status, s.status);
        }
        // Ranges and status of different lengths: kept as they came.
        let mut s = scan_of(vec![1.0, 2.0], vec![BeamStatus::Valid]);
        assert_eq!(KeptScan::new(&s).scan(), s);
        s.status.clear();
        s.ranges_m.clear();
        assert!(KeptScan::new(&s).is_empty());
    }

    /// Sixteen transducers round the robot, reported two at a time.
    fn sixteen(stamp0: i64) -> SonarSweep {
        SonarSweep {
            stamp: Stamp(stamp0 + 7_000_000),
            readings: (0..16u8)
                .map(|i| {
                    let a = f64::from(i) * std::f64::consts::PI / 8.0 - 1.3;
                    SonarReading {
                        stamp: Stamp(stamp0 + i64::from(i / 2) * 1_000_000),
                        index: i,
                        mount: Pose2::new(0.2 * a.cos(), 0.2 * a.sin(), a),
                        range_m: 0.3 + f32::from(i) * 0.37,
                        status: if i % 5 == 0 {
                            SonarStatus::NoEcho
                        } else {
                            SonarStatus::Echo
                        },
                    }
                })
                .collect(),
        }
    }

    fn pose_bits(p: &Pose2) -> [u64; 3] {
        [p.x_m.to_bits(), p.y_m.to_bits(), p.theta_rad.to_bits()]
    }

    #[test]
    fn a_placed_sweep_gives_the_mounts_composed_bit_for_bit_in_less_memory() {
        let mut layout = Layout::default();
        let rel = Pose2::new(0.731, -0.0123, 0.31);
        let mut kept = Vec::new();
        for k in 0..3i64 {
            let s = sixteen(k * 100_000_000);
            // Where the robot was at each reading's stamp (one place per
            // stamp, as the pipeline computes it).
            let places: Vec<Pose2> = s
                .readings
                .iter()
                .map(|r| {
                    let t = r.stamp.0 as f64 * 1e-9;
                    Pose2::new(0.013 * t + 1e-3, -0.0021 * t, 0.017 * t - 0.2)
                })
                .collect();
            let p = KeptReadings::placed(&s, &places, &rel, &mut layout);
            assert!(p.is_placed());
            assert_eq!(p.len(), 16);
            let back = p.sweep();
            assert_eq!(back.stamp, s.stamp);
            for ((b, r), place) in back.readings.iter().zip(&s.readings).zip(&places) {
                let want = rel.compose(&place.compose(&r.mount));
                assert_eq!(pose_bits(&b.mount), pose_bits(&want));
                assert_eq!(
                    (b.stamp, b.index, b.range_m.to_bits(), b.status),
                    (r.stamp, r.index, r.range_m.to_bits(), r.status)
                );
            }
            assert!(p.memory_bytes() * 3 < KeptReadings::plain(&s).memory_bytes() * 2);
            kept.push(p);
        }
        // One layout for all of them.
        assert_eq!(Arc::strong_count(&layout), 4);
    }

    #[test]
    fn a_sweep_with_a_mount_of_its_own_is_kept_composed() {
        let mut layout = Layout::default();
        let s = sixteen(0);
        let places = vec![Pose2::new(0.5, 0.25, 0.125); 16];
        let rel = Pose2::new(0.1, 0.2, 0.3);
        assert!(KeptReadings::placed(&s, &places, &rel, &mut layout).is_placed());
        let mut moved = s.clone();
        moved.readings[3].mount.x_m += 1e-9;
        let k = KeptReadings::placed(&moved, &places, &rel, &mut layout);
        assert!(!k.is_placed());
        let back = k.sweep();
        let want = rel.compose(&places[3].compose(&moved.readings[3].mount));
        assert_eq!(pose_bits(&back.readings[3].mount), pose_bits(&want));
        // Places missing: composed from those there are.
        assert!(!KeptReadings::placed(&s, &places[..4], &rel, &mut layout).is_placed());
        // A plain sweep comes back as it came.
        assert_eq!(KeptReadings::plain(&s).sweep(), s);
    }
}
