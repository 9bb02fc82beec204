//! Mapping core: occupancy grids, the inverse sensor models, and the
//! selective fusion of laser and sonar (`docs/model.md`: "Sensor model", "Bayesian
//! update", "Two maps and selective fusion"; the paper's sections II.A, II.B
//! and III.B).
//!
//! Owns everything between a timestamped sample at a known pose and the two
//! maps: m_l (laser only, for scan matching) and m_f (fused, for navigation).
//! It must never do I/O, read a clock, or block: map files are written by
//! `crate::io::mapfile`, poses come from the caller. Pieces, from the bottom:
//!
//! - [`grid`]: tiled log-odds grid (Eq. 6 as a sum), classes, bounded to an
//!   extent (`[mapping.grid] max_extent_m`) it never allocates beyond.
//! - [`raywalk`]: which cells a beam or a cone reaches.
//! - [`sensor_model`]: Eq. 2 with its per-sensor parameters.
//! - [`update`]: one reading to per-cell increments.
//! - [`fusion`]: [`Mapper`], the two maps and Eq. 8.
//! - `arcs`: the sonar readings and arcs m_f keeps to resolve each arc
//!   against the others (`docs/mapping.md`, "Sonar in m_f").

mod arcs;
mod beam;
pub mod fusion;
pub mod grid;
pub mod raywalk;
#[cfg(test)]
pub(crate) mod segworld;
pub mod sensor_model;
pub mod update;

pub use fusion::{
    FusionParams, FusionRule, MapLayer, Mapper, MapperConfig, MapperStats, OutsideViewSonar,
    SonarDecision,
};
pub use grid::{CellIndex, CellRect, GridParams, Occupancy, OccupancyGrid};
pub use sensor_model::{MaxRangePolicy, SensorModelParams};
