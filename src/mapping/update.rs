//! One reading to cell increments: the laser beam walk and the sonar cone
//! sweep, each evaluated with the inverse model of `docs/model.md` Eq. 2.
//!
//! Owns the pairing of geometry (`raywalk`) with values (`sensor_model`):
//! for each cell a reading reaches it yields the log-odds increment that
//! Eq. 6 adds. It never holds a grid, so the mapper decides where increments
//! go (m_l, m_f, neither) and the property tests can inspect them directly.
//!
//! Laser: the LMS 291 beam (σ_θ = 0.5°) is narrower than a 5 cm cell out to
//! about 5.7 m, so every cell whose square the beam's centre line crosses is
//! treated as on-axis (θ = 0) and scored at the middle of its chord (the cell
//! holding the measured point at that point); a Gaussian weight across a 0.5°
//! beam would be meaningless at this resolution.
//! Sonar: every cell whose centre is inside the cone gets Eq. 2 at its own
//! distance and angle off the axis.

use super::grid::{logit, nats_to_units, CellIndex};
use super::raywalk::{sweep_cone, walk_ray, Cone};
use super::sensor_model::{MaxRangePolicy, ReadingModel, SensorModelParams};

/// How a reading was interpreted.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ReadingUse {
    /// An obstacle at the measured range.
    Hit,
    /// A maximum-range reading, used as free space only.
    FreeOnly,
    /// Not used (max range with the `Drop` policy, or a meaningless range).
    Dropped,
}

/// The model for a reading of `range_m`, or `None` when it is dropped.
pub fn reading_model(
    params: &SensorModelParams,
    cell_size_m: f64,
    range_m: f64,
    device_max_m: f64,
) -> (ReadingUse, Option<ReadingModel>) {
    if !(range_m.is_finite() && range_m > 0.0) {
        return (ReadingUse::Dropped, None);
    }
    if params.is_max_range(range_m, device_max_m) {
        let z = range_m.min(params.max_usable_range_m).min(device_max_m);
        return match params.max_range {
            MaxRangePolicy::FreeSpace if z > 0.0 => (
                ReadingUse::FreeOnly,
                Some(ReadingModel::free_only(params, z, cell_size_m)),
            ),
            _ => (ReadingUse::Dropped, None),
        };
    }
    (
        ReadingUse::Hit,
        Some(ReadingModel::hit(params, range_m, cell_size_m)),
    )
}

/// The model for a laser beam that came back with nothing: free space out to
/// `no_return_free_m` (never past the usable or the device's maximum), or
/// `None` when that is 0 (the default: such a beam changes no cell).
pub fn no_return_model(
    params: &SensorModelParams,
    cell_size_m: f64,
    device_max_m: f64,
) -> (ReadingUse, Option<ReadingModel>) {
    let z = params
        .no_return_free_m
        .min(params.max_usable_range_m)
        .min(device_max_m);
    if z > 0.0 {
        (
            ReadingUse::FreeOnly,
            Some(ReadingModel::free_only(params, z, cell_size_m)),
        )
    } else {
        (ReadingUse::Dropped, None)
    }
}

/// The increments of one laser beam from `origin` along `heading_rad`:
/// `emit(cell, units)` once per cell the beam reaches, in order from the
/// sensor, zero increments skipped.
pub fn laser_beam<F>(
    params: &SensorModelParams,
    cell_size_m: f64,
    origin: (f64, f64),
    heading_rad: f64,
    model: &ReadingModel,
    mut emit: F,
) where
    F: FnMut(CellIndex, i16),
{
    let n0 = params.n_theta(0.0);
    // Every cell before the ramp gets the same value: compute it once.
    let free_units = model.units(0.0, n0);
    let free_end = model.free_end_m();
    let z = model.z_m();
    let (s, c) = heading_rad.sin_cos();
    walk_ray(
        cell_size_m,
        origin,
        (c, s),
        model.reach_m(),
        |cell, t0, t1| {
            // The cell holding the measured point is scored at that point
            // (the beam ended there); every other cell at its chord's middle.
            let d = if t0 <= z && z < t1 {
                z
            } else {
                0.5 * (t0 + t1)
            };
            let u = if d < free_end {
                free_units
            } else {
                model.units(d, n0)
            };
            if u != 0 {
                emit(cell, u);
            }
            true
        },
    );
}

/// `ReadingModel::units` with the last two probabilities remembered: the
/// laser's clamp makes nearly every cell past the free part take p_min or
/// p_max, so the logarithm is computed a few times per scan, not per cell.
/// Same function, same result.
#[derive(Clone, Copy, Debug)]
pub(crate) struct UnitsMemo {
    p: [f64; 2],
    u: [i16; 2],
}

impl Default for UnitsMemo {
    fn default() -> Self {
        // 0.5 is the prior: its increment is 0, as `units` gives.
        UnitsMemo {
            p: [0.5, 0.5],
            u: [0, 0],
        }
    }
}

impl UnitsMemo {
    #[inline]
    pub(crate) fn units(&mut self, model: &ReadingModel, d_m: f64, n_theta: f64) -> i16 {
        let p = model.probability(d_m, n_theta);
        if p == self.p[0] {
            return self.u[0];
        }
        if p == self.p[1] {
            self.p.swap(0, 1);
            self.u.swap(0, 1);
            return self.u[0];
        }
        let u = if p == 0.5 { 0 } else { nats_to_units(logit(p)) };
        self.p = [p, self.p[0]];
        self.u = [u, self.u[0]];
        u
    }
}

/// The cone a sonar reading updates.
pub fn sonar_cone(
    params: &SensorModelParams,
    apex: (f64, f64),
    axis_rad: f64,
    model: &ReadingModel,
) -> Cone {
    Cone {
        apex_x_m: apex.0,
        apex_y_m: apex.1,
        axis_rad,
        half_angle_rad: params.cone_half_angle_deg.to_radians(),
        radius_m: model.reach_m(),
    }
}

/// The increments of one sonar reading: `emit(cell, units)` once per cell of
/// the cone with a non-zero increment.
pub fn sonar_reading<F>(
    params: &SensorModelParams,
    cell_size_m: f64,
    cone: &Cone,
    model: &ReadingModel,
    mut emit: F,
) where
    F: FnMut(CellIndex, i16),
{
    let n = params.gaussian();
    sweep_cone(cell_size_m, cone, |cell, d, theta| {
        let u = model.units(d, n.at(theta));
        if u != 0 {
            emit(cell, u);
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn laser_beam_frees_before_the_hit_and_marks_the_hit_cell() {
        let p = SensorModelParams::laser();
        let (_, m) = reading_model(&p, 0.05, 1.013, 80.0);
        let m = m.expect("a hit");
        let mut cells = Vec::new();
        laser_beam(&p, 0.05, (0.0, 0.0), 0.0, &m, |c, u| cells.push((c, u)));
        // The hit point x = 1.013 lies in cell 20.
        let hit = cells.iter().find(|(c, _)| c.ix == 20).expect("hit cell");
        assert!(hit.1 > 0, "hit cell {hit:?}");
        assert!(cells.iter().filter(|(c, _)| c.ix < 18).all(|(_, u)| *u < 0));
        assert!(cells.iter().all(|(c, _)| c.ix <= 21 && c.iy == 0));
    }

    #[test]
    fn hit_just_inside_a_cell_boundary_still_marks_that_cell() {
        // Found by the beam property test: the chord's middle of the hit cell
        // fell in the ramp, so the cell holding the measured point stayed
        // below occupied. The hit cell is now scored at the reading itself.
        let p = SensorModelParams::laser();
        let z = 1.0498;
        let m = reading_model(&p, 0.05, z, 80.0).1.expect("a hit");
        let mut hit = None;
        laser_beam(&p, 0.05, (0.0, 0.0), 0.0, &m, |c, u| {
            if c.ix == 20 {
                hit = Some(u);
            }
        });
        assert!(hit.is_some_and(|u| u > 2000), "hit cell got {hit:?}");
    }

    #[test]
    fn max_range_is_free_only_or_dropped_by_policy() {
        let mut p = SensorModelParams::laser();
        let (u, m) = reading_model(&p, 0.05, 8.0, 8.0);
        assert_eq!(u, ReadingUse::FreeOnly);
        let mut n_pos = 0;
        laser_beam(&p, 0.05, (0.0, 0.0), 1.0, &m.expect("model"), |_, u| {
            n_pos += usize::from(u > 0);
        });
        assert_eq!(n_pos, 0);
        p.max_range = MaxRangePolicy::Drop;
        assert_eq!(reading_model(&p, 0.05, 8.0, 8.0).0, ReadingUse::Dropped);
        assert_eq!(
            reading_model(&p, 0.05, f64::NAN, 8.0).0,
            ReadingUse::Dropped
        );
    }
}
