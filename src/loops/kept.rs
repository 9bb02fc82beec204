//! The node scans as the back end keeps them for the redraw and the loop
//! search: two bytes a beam where the scan allows it, instead of five.
//!
//! Owns [`KeptScan`], a laser scan whose ranges are stored as the whole
//! multiples of the device's unit they came as (the LMS 2xx reports
//! millimetres or centimetres: `firmware-notes/`, and its decoder turns
//! them into metres as `(units · metres per unit) as f32`), with the beam
//! status folded into the same code. A scan is stored so only when every
//! beam decodes back to the very bits it came with; any other scan (a log
//! with ranges of its own, a range cut by the pipeline) is kept as it
//! came. Either way [`KeptScan::scan`] gives back the scan exactly, so
//! whatever is drawn or matched from it is what the scan itself gives.
//! Pure data, no I/O.

use crate::hal::sample::{BeamStatus, LaserScan, Pose2, Stamp};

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
}
