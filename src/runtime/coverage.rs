//! How much of a simulated building the run has mapped: the coverage measure.
//!
//! Owns the truth (the floor the robot can reach: cells whose centre is at
//! least the robot's radius from every surface of the true world, people
//! left out, flood-filled 4-connected from the start) and the share of it
//! that the fused map m_f classes as free, sampled over time, with the
//! times at which the share first reached 50, 90 and 95 %. The truth is
//! built on the map's own cells (the map frame is the start pose's frame),
//! so each truth cell is looked up as exactly one map cell. It never
//! changes a map, never reads a clock (times are arguments) and never does
//! I/O; the simulator's observer (`super::simrun`) drives it.

use serde::Serialize;

use crate::hal::sample::Pose2;
use crate::mapping::grid::{CellIndex, Occupancy, OccupancyGrid};
use crate::sim::SimWorld;

/// The most truth cells a world may have (a 200 m × 200 m floor at 0.05 m
/// would be 16 M): beyond, the flood stops and the measure is marked
/// truncated rather than allocating without bound.
pub const MAX_TRUTH_CELLS: usize = 8_000_000;

/// The most cells of the world's box the flood may look at (one byte each).
const MAX_BOX_CELLS: usize = 64_000_000;

/// The floor the robot can reach, as cells of the map: one bit a cell of
/// the world's box (half a megabyte for a 100 m × 100 m floor, where a
/// list of cells took 8 MB).
#[derive(Clone, Debug)]
pub struct ReachableSpace {
    /// Map cell of the box's first bit.
    ix0: i64,
    iy0: i64,
    /// The box's width in cells.
    w: usize,
    bits: Vec<u64>,
    /// Set bits.
    count: usize,
    cell_m: f64,
    /// The flood hit [`MAX_TRUTH_CELLS`].
    pub truncated: bool,
}

impl ReachableSpace {
    /// Flood-fills from `start` (the world pose the map frame is anchored
    /// at) over cells of `cell_m` whose centres keep `radius_m` from every
    /// static surface of `world`.
    pub fn of(world: &SimWorld, start: Pose2, radius_m: f64, cell_m: f64) -> ReachableSpace {
        let cell_m = if cell_m.is_finite() && cell_m > 0.0 {
            cell_m
        } else {
            0.05
        };
        // The world's box in the map frame, plus a metre.
        let ((x0, y0), (x1, y1)) = world.world().bounds_m();
        let inv = start.inverse();
        let corners =
            [(x0, y0), (x1, y0), (x0, y1), (x1, y1)].map(|(x, y)| inv.transform_point(x, y));
        let lo_x = corners.iter().map(|c| c.0).fold(f64::INFINITY, f64::min) - 1.0;
        let hi_x = corners
            .iter()
            .map(|c| c.0)
            .fold(f64::NEG_INFINITY, f64::max)
            + 1.0;
        let lo_y = corners.iter().map(|c| c.1).fold(f64::INFINITY, f64::min) - 1.0;
        let hi_y = corners
            .iter()
            .map(|c| c.1)
            .fold(f64::NEG_INFINITY, f64::max)
            + 1.0;
        let ix0 = (lo_x / cell_m).floor() as i64;
        let iy0 = (lo_y / cell_m).floor() as i64;
        let w = ((hi_x / cell_m).ceil() as i64 - ix0).max(1) as usize;
        let h = ((hi_y / cell_m).ceil() as i64 - iy0).max(1) as usize;
        if w.saturating_mul(h) > MAX_BOX_CELLS {
            return ReachableSpace {
                ix0,
                iy0,
                w: 0,
                bits: Vec::new(),
                count: 0,
                cell_m,
                truncated: true,
            };
        }
        // 0 unvisited, 1 reachable, 2 blocked.
        let mut seen = vec![0u8; w * h];
        let idx = |x: i64, y: i64| -> Option<usize> {
            let (dx, dy) = (x - ix0, y - iy0);
            (dx >= 0 && dy >= 0 && (dx as usize) < w && (dy as usize) < h)
                .then(|| dy as usize * w + dx as usize)
        };
        let free = |x: i64, y: i64| {
            let (mx, my) = ((x as f64 + 0.5) * cell_m, (y as f64 + 0.5) * cell_m);
            let (wx, wy) = start.transform_point(mx, my);
            world.static_clearance_m(wx, wy) >= radius_m
        };
        let mut count = 0usize;
        let mut queue = std::collections::VecDeque::new();
        let mut truncated = false;
        // The map frame's origin is the start: cell (0, 0).
        if let Some(i) = idx(0, 0) {
            if free(0, 0) {
                seen[i] = 1;
                queue.push_back((0i64, 0i64));
            }
        }
        while let Some((x, y)) = queue.pop_front() {
            if count >= MAX_TRUTH_CELLS {
                truncated = true;
                break;
            }
            count += 1;
            if let Some(i) = idx(x, y) {
                // 3: in the truth (reachable and taken off the queue).
                seen[i] = 3;
            }
            for (nx, ny) in [(x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)] {
                let Some(i) = idx(nx, ny) else { continue };
                if seen[i] != 0 {
                    continue;
                }
                if free(nx, ny) {
                    seen[i] = 1;
                    queue.push_back((nx, ny));
                } else {
                    seen[i] = 2;
                }
            }
        }
        let mut bits = vec![0u64; (w * h).div_ceil(64)];
        for (i, _) in seen.iter().enumerate().filter(|(_, &v)| v == 3) {
            bits[i / 64] |= 1 << (i % 64);
        }
        ReachableSpace {
            ix0,
            iy0,
            w,
            bits,
            count,
            cell_m,
            truncated,
        }
    }

    /// Cells in the truth.
    pub fn len(&self) -> usize {
        self.count
    }

    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    /// The truth's cells, row by row.
    pub fn cells(&self) -> impl Iterator<Item = CellIndex> + '_ {
        let (ix0, iy0, w) = (self.ix0, self.iy0, self.w.max(1));
        self.bits.iter().enumerate().flat_map(move |(k, &word)| {
            let mut rest = word;
            std::iter::from_fn(move || {
                if rest == 0 {
                    return None;
                }
                let b = rest.trailing_zeros() as usize;
                rest &= rest - 1;
                let i = k * 64 + b;
                Some(CellIndex::new(
                    (ix0 + (i % w) as i64) as i32,
                    (iy0 + (i / w) as i64) as i32,
                ))
            })
        })
    }

    /// The truth's area, square metres.
    pub fn area_m2(&self) -> f64 {
        self.count as f64 * self.cell_m * self.cell_m
    }

    /// The share (0..1) of the truth that `fused` classes as free; 0 for an
    /// empty truth or a map of another cell size.
    pub fn known_free_share(&self, fused: &OccupancyGrid) -> f64 {
        self.known_free_share_in(fused, &Pose2::IDENTITY)
    }

    /// [`known_free_share`](Self::known_free_share) of a map in another
    /// frame: the truth's point p lies at `frame` ∘ p in `fused` (live maps
    /// redrawn in the frontend's frame, `docs/loops.md`).
    pub fn known_free_share_in(&self, fused: &OccupancyGrid, frame: &Pose2) -> f64 {
        if self.is_empty() || (fused.cell_size_m() - self.cell_m).abs() > 1e-9 {
            return 0.0;
        }
        let n = if *frame == Pose2::IDENTITY {
            self.cells()
                .filter(|&c| fused.occupancy(c) == Occupancy::Free)
                .count()
        } else {
            self.cells()
                .filter(|&c| {
                    let (x, y) = frame.transform_point(
                        (f64::from(c.ix) + 0.5) * self.cell_m,
                        (f64::from(c.iy) + 0.5) * self.cell_m,
                    );
                    fused.occupancy(fused.cell_of(x, y)) == Occupancy::Free
                })
                .count()
        };
        n as f64 / self.count as f64
    }
}

/// How far [`ReachableSpace::best_aligned`] searches: shifts within this
/// many metres and turns within this many degrees.
pub const ALIGN_SHIFT_M: f64 = 2.0;
pub const ALIGN_TURN_DEG: f64 = 6.0;

/// A rigid correction of the map: turn by `turn_rad` about the truth's
/// centroid, then shift.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Alignment {
    pub dx_m: f64,
    pub dy_m: f64,
    pub turn_deg: f64,
}

impl ReachableSpace {
    /// The truth's centroid in the map frame.
    fn centroid(&self) -> (f64, f64) {
        let n = self.count.max(1) as f64;
        let (sx, sy) = self.cells().fold((0.0, 0.0), |(sx, sy), c| {
            (sx + f64::from(c.ix), sy + f64::from(c.iy))
        });
        ((sx / n + 0.5) * self.cell_m, (sy / n + 0.5) * self.cell_m)
    }

    /// The share of the truth cells in `cells` that `fused` knows as free
    /// once the map is moved by `a` (the truth moved the other way).
    fn share_moved(
        &self,
        cells: impl Iterator<Item = CellIndex>,
        fused: &OccupancyGrid,
        a: &Alignment,
    ) -> f64 {
        let (cx, cy) = self.centroid();
        let (s, c) = (-a.turn_deg.to_radians()).sin_cos();
        let (mut n, mut all) = (0usize, 0usize);
        for cell in cells {
            all += 1;
            n += usize::from({
                let (x, y) = (
                    (f64::from(cell.ix) + 0.5) * self.cell_m - cx - a.dx_m,
                    (f64::from(cell.iy) + 0.5) * self.cell_m - cy - a.dy_m,
                );
                let (mx, my) = (c * x - s * y + cx, s * x + c * y + cy);
                fused.occupancy(fused.cell_of(mx, my)) == Occupancy::Free
            });
        }
        if all == 0 {
            return 0.0;
        }
        n as f64 / all as f64
    }

    /// The best share over rigid corrections of the map within
    /// [`ALIGN_SHIFT_M`] and [`ALIGN_TURN_DEG`] (coarse to fine, on a
    /// sample of the truth first): how much of the building is mapped,
    /// whatever a pose error early in the run did to the map's placement.
    /// A map split by a pose jump counts only its better-placed part.
    pub fn best_aligned(&self, fused: &OccupancyGrid) -> (f64, Alignment) {
        if self.is_empty() || (fused.cell_size_m() - self.cell_m).abs() > 1e-9 {
            return (0.0, Alignment::default());
        }
        let every = (self.count / 3000).max(1);
        let sample: Vec<CellIndex> = self.cells().step_by(every).collect();
        let mut best = (
            self.share_moved(sample.iter().copied(), fused, &Alignment::default()),
            Alignment::default(),
        );
        let search = |around: Alignment,
                      step_m: f64,
                      shifts: i32,
                      step_deg: f64,
                      turns: i32,
                      best: &mut (f64, Alignment)| {
            for i in -shifts..=shifts {
                for j in -shifts..=shifts {
                    for k in -turns..=turns {
                        let a = Alignment {
                            dx_m: around.dx_m + f64::from(i) * step_m,
                            dy_m: around.dy_m + f64::from(j) * step_m,
                            turn_deg: around.turn_deg + f64::from(k) * step_deg,
                        };
                        let share = self.share_moved(sample.iter().copied(), fused, &a);
                        if share > best.0 {
                            *best = (share, a);
                        }
                    }
                }
            }
        };
        let coarse = (ALIGN_SHIFT_M / 0.2).round() as i32;
        search(
            Alignment::default(),
            0.2,
            coarse,
            1.5,
            (ALIGN_TURN_DEG / 1.5).round() as i32,
            &mut best,
        );
        search(best.1, 0.05, 3, 0.5, 2, &mut best);
        let a = best.1;
        (self.share_moved(self.cells(), fused, &a), a)
    }
}

/// Coverage over a run, for the summary.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct CoverageReport {
    /// The reachable floor (the truth), square metres.
    pub reachable_m2: f64,
    /// The truth in cells.
    pub reachable_cells: u64,
    /// The truth was cut at its cell limit.
    pub truncated: bool,
    /// Share of the truth known free at the end, percent.
    pub final_pct: f64,
    /// Simulated seconds from the first sample until the share first
    /// reached 50, 90 and 95 %; `None`: never.
    pub t50_s: Option<f64>,
    pub t90_s: Option<f64>,
    pub t95_s: Option<f64>,
    /// (seconds, percent) every [`SERIES_PERIOD_S`] and at the end.
    pub series: Vec<(f64, f64)>,
    /// Share of the truth known free at the end once the map is placed on
    /// the world as well as it fits (rigidly, within 2 m and 6°): how much
    /// of the building was explored, a pose error apart. Percent.
    pub aligned_pct: f64,
    /// The correction that gave it.
    pub alignment: Alignment,
}

/// How often the over-time series keeps a point.
pub const SERIES_PERIOD_S: f64 = 10.0;

/// The coverage measure of one run: the truth and what was seen of it.
#[derive(Clone, Debug)]
pub struct CoverageTrack {
    space: ReachableSpace,
    report: CoverageReport,
    next_series_s: f64,
    last: Option<(f64, f64)>,
}

impl CoverageTrack {
    pub fn new(space: ReachableSpace) -> CoverageTrack {
        let report = CoverageReport {
            reachable_m2: space.area_m2(),
            reachable_cells: space.len() as u64,
            truncated: space.truncated,
            ..CoverageReport::default()
        };
        CoverageTrack {
            space,
            report,
            next_series_s: 0.0,
            last: None,
        }
    }

    /// One look at the map `t_s` seconds into the run.
    pub fn sample(&mut self, t_s: f64, fused: &OccupancyGrid, frame: &Pose2) {
        let pct = 100.0 * self.space.known_free_share_in(fused, frame);
        let r = &mut self.report;
        for (mark, slot) in [
            (50.0, &mut r.t50_s),
            (90.0, &mut r.t90_s),
            (95.0, &mut r.t95_s),
        ] {
            if slot.is_none() && pct >= mark {
                *slot = Some(t_s);
            }
        }
        r.final_pct = pct;
        if t_s >= self.next_series_s {
            r.series.push((t_s, pct));
            self.next_series_s = t_s + SERIES_PERIOD_S;
            self.last = None;
        } else {
            self.last = Some((t_s, pct));
        }
    }

    /// The report, the last sample closing the series.
    pub fn report(&self) -> CoverageReport {
        let mut r = self.report.clone();
        if let Some(last) = self.last {
            r.series.push(last);
        }
        r
    }

    /// The report with the aligned share of the final map.
    pub fn final_report(&self, fused: &OccupancyGrid) -> CoverageReport {
        let mut r = self.report();
        let (share, a) = self.space.best_aligned(fused);
        r.aligned_pct = 100.0 * share;
        r.alignment = a;
        r
    }

    pub fn space(&self) -> &ReachableSpace {
        &self.space
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hal::clock::Clock;
    use crate::hal::sample::Stamp;
    use crate::mapping::grid::GridParams;
    use crate::sim::{SimConfig, World};
    use std::sync::Arc;

    struct Frozen;
    impl Clock for Frozen {
        fn now(&self) -> Stamp {
            Stamp::ZERO
        }
    }

    /// A 4 m × 2 m box with the start at (1, 1) facing east.
    fn boxed() -> SimWorld {
        let w = World::from_toml_str(
            "[start]\nx_m = 1\ny_m = 1\n[[polyline]]\nclosed = true\npoints = [[0, 0], [4, 0], [4, 2], [0, 2]]\n",
            "test",
        )
        .expect("world");
        SimWorld::new(w, SimConfig::default(), Arc::new(Frozen)).expect("sim")
    }

    #[test]
    fn the_truth_is_the_floor_a_disc_of_the_robots_radius_reaches() {
        let sim = boxed();
        let start = sim.world().start();
        let s = ReachableSpace::of(&sim, start, 0.2, 0.05);
        // (4 − 0.4) × (2 − 0.4) = 5.76 m², to within a row of cells round.
        let a = s.area_m2();
        assert!((a - 5.76).abs() < 0.3, "{a}");
        assert!(!s.truncated);
        // Nothing mapped: nothing covered; all of it free: all covered.
        let mut g = OccupancyGrid::new(&GridParams::default());
        assert_eq!(s.known_free_share(&g), 0.0);
        for c in s.cells() {
            g.add_log_odds(c, -3.0);
        }
        assert!((s.known_free_share(&g) - 1.0).abs() < 1e-12);
        assert_eq!(s.cells().count(), s.len());
    }

    #[test]
    fn the_track_records_when_each_share_was_first_reached() {
        let sim = boxed();
        let s = ReachableSpace::of(&sim, sim.world().start(), 0.2, 0.05);
        let cells: Vec<CellIndex> = s.cells().collect();
        let mut t = CoverageTrack::new(s);
        let mut g = OccupancyGrid::new(&GridParams::default());
        t.sample(0.0, &g, &Pose2::IDENTITY);
        let half = cells.len() * 6 / 10;
        for c in &cells[..half] {
            g.add_log_odds(*c, -3.0);
        }
        t.sample(1.0, &g, &Pose2::IDENTITY);
        for c in &cells[half..] {
            g.add_log_odds(*c, -3.0);
        }
        t.sample(2.5, &g, &Pose2::IDENTITY);
        let r = t.report();
        assert_eq!(r.t50_s, Some(1.0));
        assert_eq!(r.t90_s, Some(2.5));
        assert_eq!(r.t95_s, Some(2.5));
        assert!((r.final_pct - 100.0).abs() < 1e-9);
        assert_eq!(r.series.first(), Some(&(0.0, 0.0)));
        assert_eq!(r.series.last().map(|p| p.0), Some(2.5));
    }

    #[test]
    fn a_map_placed_half_a_metre_off_is_found_by_the_alignment() {
        let sim = boxed();
        let s = ReachableSpace::of(&sim, sim.world().start(), 0.2, 0.05);
        let mut g = OccupancyGrid::new(&GridParams::default());
        // The truth drawn 0.5 m east, 0.25 m north of where it is.
        for c in s.cells() {
            g.add_log_odds(CellIndex::new(c.ix + 10, c.iy + 5), -3.0);
        }
        let placed = s.known_free_share(&g);
        assert!(placed < 0.8, "{placed}");
        let (share, a) = s.best_aligned(&g);
        assert!((share - 1.0).abs() < 1e-9, "{share} with {a:?}");
        // The map is moved back by what it was drawn off (a turn of half a
        // degree about the middle of so small a box moves no cell).
        assert!(
            (a.dx_m + 0.5).abs() < 1e-9 && (a.dy_m + 0.25).abs() < 1e-9 && a.turn_deg.abs() <= 0.5,
            "{a:?}"
        );
    }
}
