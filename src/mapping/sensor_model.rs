//! The approximate inverse sensor model of `docs/model.md` Eq. 2, one parameter set
//! per sensor.
//!
//! Owns the numbers: N(θ), the range error σ_r(z), the four Δd bands, the
//! piecewise profile along the beam, the clamp to [p_min, p_max], and the
//! conversion of P(m | z, x) to a log-odds increment. It must never walk cells
//! or touch a grid (that is `raywalk` and `update`), so the same function
//! feeds the maps, the property tests and the plot in `docs/`.
//!
//! Normalisation, per sensor (`docs/model.md`, Eq. 2): both sensors use Eq. 2
//! as written, N(θ) = α / (√(2π) σ_θ) · exp(−θ² / 2σ_θ²) with σ_θ in
//! radians and α = 0.2, then P is clamped to the sensor's [p_min, p_max].
//! For the sonar (σ_θ = 15°) N(0) ≈ 0.31, so P spans 0.19 … 0.81 and the clamp
//! [0.1, 0.9] never binds: the sonar keeps the paper's soft Gaussian model.
//! For the laser (σ_θ = 0.5°) N(0) ≈ 9.1, so the clamp [0.15, 0.95] binds
//! almost everywhere and the laser model is a near-step: p_min before the
//! hit, p_max in the obstacle band, with the ramps reduced to their middle.

use serde::{Deserialize, Deserializer};

use super::grid::{logit, nats_to_units};

/// What to do with a real return at or beyond the sensor's usable maximum
/// range (a laser return past `max_usable_range_m`, a sonar with no echo
/// inside its window). A laser beam that came back with nothing at all
/// (`BeamStatus::NoReturn`) follows `no_return_free_m` instead.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MaxRangePolicy {
    /// Mark the beam free out to the maximum range, nothing occupied.
    FreeSpace,
    /// Ignore the reading.
    Drop,
}

/// Parameters of Eq. 2 for one sensor. Keys carry units.
///
/// The Δd bands are `Δd_i = max(band_sigmas[i] · σ_r(z), band_min_cells[i] ·
/// cell size)`: tied to the range error, and never thinner than the grid can
/// show.
#[derive(Clone, Debug, PartialEq)]
pub struct SensorModelParams {
    /// α of N(θ); the paper uses 0.2.
    pub alpha: f64,
    /// σ_θ, the beam-width measure of N(θ), degrees.
    pub sigma_theta_deg: f64,
    /// Half opening of the cone whose cells a reading updates, degrees (sonar;
    /// the laser is walked as a ray and ignores it).
    pub cone_half_angle_deg: f64,
    /// Constant part of σ_r(z) = sigma_r_m + sigma_r_per_m · z, metres.
    pub sigma_r_m: f64,
    /// Range-proportional part of σ_r(z), metres of error per metre of range.
    pub sigma_r_per_m: f64,
    /// Δd1 … Δd4 in multiples of σ_r(z).
    pub band_sigmas: [f64; 4],
    /// Lower bounds of Δd1 … Δd4 in cells.
    pub band_min_cells: [f64; 4],
    /// Lower clamp of P(m | z, x).
    pub p_min: f64,
    /// Upper clamp of P(m | z, x).
    pub p_max: f64,
    /// Readings at or beyond this range (or the device's own maximum, if
    /// smaller) are maximum-range readings, metres.
    pub max_usable_range_m: f64,
    /// What a maximum-range reading does.
    pub max_range: MaxRangePolicy,
    /// A laser beam with no return (the LMS codes 0x1FF7 "above maximum"
    /// and 0x1FFF "no valid measurement", or a log's no-return value) clears
    /// free space out to this distance, metres; 0: it changes no cell.
    /// Nothing came back, so nothing says how far the beam went: a dark or
    /// shiny surface a metre away gives the same code as an open hall (see
    /// `docs/mapping.md`, "Beams with no return"). Only the laser uses it.
    pub no_return_free_m: f64,
    /// A laser beam with no return takes back, along its first this many
    /// metres, what earlier returns put there: each laser-occupied cell it
    /// crosses is lowered by one free step (`p_min`), never below unknown.
    /// A surface that returned once and now lets a beam through unanswered
    /// has gone (a person who walked on), and no later return may ever pass
    /// that way to clear it when what lies behind is beyond the laser's
    /// reach. Nothing is ever made free by it (`docs/mapping.md`, "Beams with
    /// no return"); 0 switches it off. Only the laser uses it.
    pub no_return_retract_m: f64,
}

/// The two sensors whose defaults [`SensorModelParams`] knows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Sensor {
    Laser,
    Sonar,
}

impl SensorModelParams {
    /// SICK LMS 291: σ_θ 0.5°, σ_r about 5 cm; returns past 30 m clear free
    /// space out to 30 m, beams with no return make nothing free but take
    /// back what the laser saw along them.
    pub fn laser() -> SensorModelParams {
        Self::defaults(Sensor::Laser)
    }

    /// Polaroid sonar of the Magellan Pro: 30° beam, so σ_θ = 15°;
    /// σ_r = 0.01 + 0.015·r. A sonar with no echo says little (specular
    /// surfaces swallow echoes), so it is dropped.
    pub fn sonar() -> SensorModelParams {
        Self::defaults(Sensor::Sonar)
    }

    /// Each parameter's laser and sonar values side by side.
    fn defaults(sensor: Sensor) -> SensorModelParams {
        let laser = sensor == Sensor::Laser;
        // (laser, sonar)
        let pick = |l: f64, s: f64| if laser { l } else { s };
        SensorModelParams {
            alpha: 0.2,
            sigma_theta_deg: pick(0.5, 15.0),
            cone_half_angle_deg: pick(0.25, 15.0),
            sigma_r_m: pick(0.05, 0.01),
            sigma_r_per_m: pick(0.0, 0.015),
            // Laser: the clamp turns the Δd1 ramp into a step at its
            // middle, Δd2 + Δd1/2 before the reading: 2.5 cm here, half a
            // cell, so the free cell in front of a wall stays free; Δd3
            // (obstacle thickness) is the full σ_r behind the reading.
            // Sonar: Δd3 = Δd2 = σ_r, not Fig. 1's 2 · Δd2 with a 2σ_r fade:
            // what lies behind a sonar's surface stays unknown, so the
            // occupied band is not carved from behind and its thickness is
            // what m_f shows (`docs/mapping.md`, "Sonar in m_f").
            band_sigmas: if laser {
                [0.5, 0.25, 1.0, 0.25]
            } else {
                [2.0, 1.0, 1.0, 1.0]
            },
            band_min_cells: if laser {
                [0.5, 0.25, 0.5, 0.25]
            } else {
                [1.0, 0.5, 1.0, 1.0]
            },
            p_min: pick(0.15, 0.1),
            p_max: pick(0.95, 0.9),
            max_usable_range_m: pick(30.0, 5.0),
            max_range: if laser {
                MaxRangePolicy::FreeSpace
            } else {
                MaxRangePolicy::Drop
            },
            no_return_free_m: 0.0,
            // As far as the laser measures (the device's maximum bounds it:
            // 8.18 m in mm mode): it answers from any ordinary surface in
            // that reach, and a person last seen near its edge must go too.
            // The sonar has no such reading.
            no_return_retract_m: pick(30.0, 0.0),
        }
    }

    /// σ_r(z), metres.
    pub fn sigma_r_at(&self, z_m: f64) -> f64 {
        self.sigma_r_m + self.sigma_r_per_m * z_m.max(0.0)
    }

    /// The four Δd bands for a reading of `z_m` on a grid of `cell_size_m`.
    pub fn bands(&self, z_m: f64, cell_size_m: f64) -> Bands {
        let s = self.sigma_r_at(z_m);
        let d = |i: usize| {
            (self.band_sigmas[i] * s)
                .max(self.band_min_cells[i] * cell_size_m)
                .max(1e-6)
        };
        Bands {
            d1_m: d(0),
            d2_m: d(1),
            d3_m: d(2),
            d4_m: d(3),
        }
    }

    /// N(θ) of Eq. 2 (θ in radians off the beam axis).
    pub fn n_theta(&self, theta_rad: f64) -> f64 {
        self.gaussian().at(theta_rad)
    }

    /// N(θ) with its constants worked out once (the same operations on the
    /// same values as `n_theta`, so the same results).
    pub(crate) fn gaussian(&self) -> Gaussian {
        let s = self.sigma_theta_deg.to_radians().max(1e-9);
        Gaussian {
            peak: self.alpha / ((2.0 * std::f64::consts::PI).sqrt() * s),
            two_var: 2.0 * s * s,
        }
    }

    /// P(m | z, x) of Eq. 2 for a cell at distance `d_m` and angle `theta_rad`
    /// off the axis, reading `z_m`, clamped to [p_min, p_max]. 0.5 where the
    /// model says nothing (beyond the obstacle band).
    pub fn probability(&self, d_m: f64, theta_rad: f64, z_m: f64, cell_size_m: f64) -> f64 {
        ReadingModel::hit(self, z_m, cell_size_m).probability(d_m, self.n_theta(theta_rad))
    }

    /// True when a reading of `range_m` from a device whose own maximum is
    /// `device_max_m` must be treated as a maximum-range reading.
    pub fn is_max_range(&self, range_m: f64, device_max_m: f64) -> bool {
        let limit = self.max_usable_range_m.min(device_max_m);
        // NaN compares false everywhere: count it as maximum range too.
        range_m >= limit || range_m.is_nan()
    }
}

/// N(θ) = peak · exp(−θ² / two_var), prepared by
/// [`SensorModelParams::gaussian`].
#[derive(Clone, Copy, Debug)]
pub(crate) struct Gaussian {
    peak: f64,
    two_var: f64,
}

impl Gaussian {
    #[inline]
    pub(crate) fn at(&self, theta_rad: f64) -> f64 {
        self.peak * (-theta_rad * theta_rad / self.two_var).exp()
    }
}

/// The band widths of Eq. 2, metres.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Bands {
    /// Ramp from free to occupied.
    pub d1_m: f64,
    /// Occupied band before the reading.
    pub d2_m: f64,
    /// Occupied band after the reading (obstacle thickness), Δd3 > Δd2.
    pub d3_m: f64,
    /// Ramp from occupied back to the prior.
    pub d4_m: f64,
}

/// Eq. 2 prepared for one reading: the profile along the beam, times N(θ).
#[derive(Clone, Copy, Debug)]
pub struct ReadingModel {
    z_m: f64,
    free_only: bool,
    bands: Bands,
    /// Below this distance the profile is −1 (free).
    free_end_m: f64,
    /// At and beyond this distance the reading says nothing.
    reach_m: f64,
    p_min: f64,
    p_max: f64,
}

impl ReadingModel {
    /// An ordinary reading: an obstacle at `z_m`.
    pub fn hit(params: &SensorModelParams, z_m: f64, cell_size_m: f64) -> ReadingModel {
        let bands = params.bands(z_m, cell_size_m);
        ReadingModel {
            z_m,
            free_only: false,
            bands,
            free_end_m: z_m - bands.d1_m - bands.d2_m,
            reach_m: z_m + bands.d3_m + bands.d4_m,
            p_min: params.p_min,
            p_max: params.p_max,
        }
    }

    /// A maximum-range reading: free out to `z_m`, nothing occupied.
    pub fn free_only(params: &SensorModelParams, z_m: f64, cell_size_m: f64) -> ReadingModel {
        ReadingModel {
            z_m,
            free_only: true,
            bands: params.bands(z_m, cell_size_m),
            free_end_m: z_m,
            reach_m: z_m,
            p_min: params.p_min,
            p_max: params.p_max,
        }
    }

    /// True for a maximum-range reading (free out to its range, nothing
    /// occupied).
    pub fn is_free_only(&self) -> bool {
        self.free_only
    }

    /// Distance beyond which no cell is changed, metres.
    pub fn reach_m(&self) -> f64 {
        self.reach_m
    }

    /// Distance below which a cell is in the free part, metres.
    pub fn free_end_m(&self) -> f64 {
        self.free_end_m
    }

    /// The reading's range, metres.
    pub fn z_m(&self) -> f64 {
        self.z_m
    }

    /// The piecewise profile of Eq. 2 without N(θ): −1 free, +1 occupied,
    /// linear ramps between, 0 where the reading says nothing.
    pub fn profile(&self, d_m: f64) -> f64 {
        let b = &self.bands;
        let z = self.z_m;
        if d_m < 0.0 || d_m >= self.reach_m {
            0.0
        } else if d_m < self.free_end_m {
            -1.0
        } else if self.free_only {
            0.0
        } else if d_m < z - b.d2_m {
            1.0 + 2.0 * (d_m - (z - b.d2_m)) / b.d1_m
        } else if d_m < z + b.d3_m {
            1.0
        } else {
            1.0 - (d_m - (z + b.d3_m)) / b.d4_m
        }
    }

    /// P(m | z, x) = P(m) + profile · N(θ), with P(m) = 0.5, clamped.
    pub fn probability(&self, d_m: f64, n_theta: f64) -> f64 {
        let s = self.profile(d_m);
        if s == 0.0 {
            return 0.5;
        }
        (0.5 + s * n_theta).clamp(self.p_min, self.p_max)
    }

    /// The log-odds increment of a cell, in grid units (Eq. 6 with l_0 = 0).
    pub fn units(&self, d_m: f64, n_theta: f64) -> i16 {
        let p = self.probability(d_m, n_theta);
        if p == 0.5 {
            0
        } else {
            nats_to_units(logit(p))
        }
    }
}

/// The same fields as [`SensorModelParams`], each optional, so a TOML table
/// that sets a few keys keeps the right sensor's defaults for the rest.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SensorModelPatch {
    alpha: Option<f64>,
    sigma_theta_deg: Option<f64>,
    cone_half_angle_deg: Option<f64>,
    sigma_r_m: Option<f64>,
    sigma_r_per_m: Option<f64>,
    band_sigmas: Option<[f64; 4]>,
    band_min_cells: Option<[f64; 4]>,
    p_min: Option<f64>,
    p_max: Option<f64>,
    max_usable_range_m: Option<f64>,
    max_range: Option<MaxRangePolicy>,
    no_return_free_m: Option<f64>,
    no_return_retract_m: Option<f64>,
}

impl SensorModelPatch {
    fn apply(self, mut p: SensorModelParams) -> SensorModelParams {
        macro_rules! set {
            ($($f:ident),*) => { $( if let Some(v) = self.$f { p.$f = v; } )* };
        }
        set!(
            alpha,
            sigma_theta_deg,
            cone_half_angle_deg,
            sigma_r_m,
            sigma_r_per_m,
            band_sigmas,
            band_min_cells,
            p_min,
            p_max,
            max_usable_range_m,
            max_range,
            no_return_free_m,
            no_return_retract_m
        );
        p
    }
}

/// Deserialises a partial table onto [`SensorModelParams::laser`].
pub fn deserialize_laser<'de, D: Deserializer<'de>>(d: D) -> Result<SensorModelParams, D::Error> {
    SensorModelPatch::deserialize(d).map(|p| p.apply(SensorModelParams::laser()))
}

/// Deserialises a partial table onto [`SensorModelParams::sonar`].
pub fn deserialize_sonar<'de, D: Deserializer<'de>>(d: D) -> Result<SensorModelParams, D::Error> {
    SensorModelPatch::deserialize(d).map(|p| p.apply(SensorModelParams::sonar()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sonar_peak_matches_the_paper_value_and_stays_inside_the_clamp() {
        let s = SensorModelParams::sonar();
        // α / (√(2π) σ_θ) with σ_θ = 15° = 0.2618 rad.
        assert!((s.n_theta(0.0) - 0.3048).abs() < 1e-3);
        let free = s.probability(1.0, 0.0, 3.0, 0.05);
        let occ = s.probability(3.0, 0.0, 3.0, 0.05);
        assert!((free - (0.5 - 0.3048)).abs() < 1e-3, "free {free}");
        assert!((occ - (0.5 + 0.3048)).abs() < 1e-3, "occupied {occ}");
        // Off axis the update is weaker.
        assert!(s.probability(3.0, 0.2, 3.0, 0.05) < occ);
    }

    #[test]
    fn profile_follows_the_five_pieces_of_eq_2() {
        let mut s = SensorModelParams::sonar();
        s.band_min_cells = [0.0; 4];
        // Fig. 1's shape, Δd3 = 2 · Δd2.
        s.band_sigmas = [2.0, 1.0, 2.0, 2.0];
        // σ_r(3) = 0.055: Δd1 = 0.11, Δd2 = 0.055, Δd3 = 0.11, Δd4 = 0.11.
        let m = ReadingModel::hit(&s, 3.0, 0.05);
        let cases = [
            (2.0, -1.0),
            (3.0 - 0.055 - 0.11, -1.0),
            (3.0 - 0.055 - 0.055, 0.0),
            (3.0 - 0.055, 1.0),
            (3.0, 1.0),
            (3.0 + 0.11 - 1e-9, 1.0),
            (3.0 + 0.11 + 0.055, 0.5),
            (3.0 + 0.22 + 1e-9, 0.0),
            (5.0, 0.0),
        ];
        for (d, want) in cases {
            let got = m.profile(d);
            assert!(
                (got - want).abs() < 1e-6,
                "profile({d}) = {got}, want {want}"
            );
        }
    }

    #[test]
    fn laser_model_is_clamped_to_its_bounds() {
        let l = SensorModelParams::laser();
        assert!(l.n_theta(0.0) > 9.0);
        assert_eq!(l.probability(1.0, 0.0, 4.0, 0.05), 0.15);
        assert_eq!(l.probability(4.0, 0.0, 4.0, 0.05), 0.95);
        assert_eq!(l.probability(4.5, 0.0, 4.0, 0.05), 0.5);
    }

    #[test]
    fn bands_never_get_thinner_than_the_cell_floor() {
        let l = SensorModelParams::laser();
        let b = l.bands(1.0, 0.2);
        assert!((b.d1_m - 0.1).abs() < 1e-12 && (b.d2_m - 0.05).abs() < 1e-12);
        let b = l.bands(1.0, 0.01);
        assert!((b.d1_m - 0.025).abs() < 1e-12 && (b.d3_m - 0.05).abs() < 1e-12);
    }

    #[test]
    fn partial_table_keeps_the_sensors_own_defaults() {
        #[derive(Deserialize)]
        struct Both {
            #[serde(deserialize_with = "deserialize_laser")]
            laser: SensorModelParams,
            #[serde(deserialize_with = "deserialize_sonar")]
            sonar: SensorModelParams,
        }
        let b: Both = toml::from_str(
            "[laser]\nsigma_r_m = 0.03\n[sonar]\nsigma_theta_deg = 12.0\nmax_range = \"free_space\"\n",
        )
        .expect("parse");
        let mut want_l = SensorModelParams::laser();
        want_l.sigma_r_m = 0.03;
        let mut want_s = SensorModelParams::sonar();
        want_s.sigma_theta_deg = 12.0;
        want_s.max_range = MaxRangePolicy::FreeSpace;
        assert_eq!(b.laser, want_l);
        assert_eq!(b.sonar, want_s);
        let bad: Result<Both, _> = toml::from_str("[laser]\nsigma_r = 0.03\n[sonar]\n");
        assert!(bad.is_err(), "a key without its unit must be refused");
    }
}
