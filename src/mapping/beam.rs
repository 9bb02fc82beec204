//! The mapper's hot path: one laser beam into both maps at once.
//!
//! Owns speed only. Every cell gets exactly the increment that
//! `update::laser_beam` gives it, in the same walk (the arithmetic of
//! `raywalk::walk_ray`, whose `Walk` it steps), added exactly as
//! `OccupancyGrid::add_units` adds it; `fusion`'s tests hold these paths
//! against that reference cell for cell. What is faster: the stretch of
//! free cells before the reading (most of every beam) is walked in a tight
//! loop that writes m_l and m_f through one tile of each, found once per tile
//! rather than per cell, with no per-cell closure, buffer or logarithm, and
//! asks about accepted sonar claims only where a claimed cell can be; the
//! few cells from the ramp on take the general path, with the model's
//! logarithms memoised per scan (`docs/mapping.md`, "Speed").

use super::grid::{tile_local, CellIndex, GridWriter, OccupancyGrid, TILE_SHIFT_CELLS};
use super::raywalk::{fmin, Walk};
use super::sensor_model::ReadingModel;
use super::update::UnitsMemo;

/// Cells in a tile.
const CELLS: i32 = 1 << (2 * TILE_SHIFT_CELLS);

/// One beam's reading, prepared by the caller once per beam.
pub(crate) struct Beam<'a> {
    pub cell_size_m: f64,
    pub origin: (f64, f64),
    /// Unit direction: `sin_cos` of the heading, as `laser_beam` takes it.
    pub dir: (f64, f64),
    pub model: &'a ReadingModel,
    /// N(0) of the laser.
    pub n0: f64,
    /// The model's increment at distance 0 (the free part's increment).
    pub free_units: i16,
}

/// Where along a beam (walk parameter, metres) the cells of accepted sonar
/// cones can lie; see [`integrate_beam`].
#[derive(Clone, Copy, Debug)]
pub(crate) struct ClaimRange {
    pub from: f64,
    pub to: f64,
    pub sure_from: f64,
    pub sure_to: f64,
}

impl ClaimRange {
    const NONE: ClaimRange = ClaimRange {
        from: 0.0,
        to: 0.0,
        sure_from: 0.0,
        sure_to: 0.0,
    };
}

/// The tile coordinates and arena indices of the last tiles `free_part`
/// wrote, in m_l and in m_f.
type LastTiles = ((i32, i32, usize), (i32, i32, usize));

/// The distance `laser_beam` scores the current cell at.
#[inline(always)]
fn score_distance(t_enter: f64, t_exit: f64, z: f64) -> f64 {
    if t_enter <= z && z < t_exit {
        z
    } else {
        0.5 * (t_enter + t_exit)
    }
}

/// `laser_beam`'s test for the free part (false for NaN, as there).
#[inline(always)]
fn is_free(d: f64, free_end: f64) -> bool {
    d < free_end
}

/// Adds the beam to m_l and m_f, as `laser_beam` + `add_units` per cell
/// would, except that m_f skips cells for which `claimed` is true (a cell of
/// an accepted sonar cone), and, with `protect`, free-space increments on
/// cells only the sonar holds occupied (see [`Protect`]). `check` says where along the beam (walk
/// parameter, metres) `claimed` can be true: `None` promises it is false
/// everywhere; cells whose chord lies wholly outside `[from, to]` are not
/// asked, and `claimed(c, false)` tells the closure that the chord lies
/// wholly inside `[sure_from, sure_to]` (where its own range test on the
/// cell's centre cannot fail).
/// Keeps the laser's free space out of m_f on cells that only the sonar holds
/// occupied: m_f above `fused_occ` while m_l, before this beam, is at or
/// below zero (the laser never had them occupied on balance). The laser
/// cannot see glass or a table top, so its free reading there is no
/// evidence against the sonar's (`docs/model.md`, Eq. 8). Cells the laser itself
/// marked occupied (m_l > 0) are cleared by it in both maps alike.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Protect {
    pub(crate) fused_occ: i32,
}

impl Protect {
    #[inline(always)]
    pub(crate) fn keeps(p: Option<Protect>, fused: i32, laser_before: i32) -> bool {
        p.is_some_and(|p| fused > p.fused_occ && laser_before <= 0)
    }
}

pub(crate) fn integrate_beam<C>(
    beam: &Beam<'_>,
    memo: &mut UnitsMemo,
    laser: &mut OccupancyGrid,
    fused: &mut OccupancyGrid,
    check: Option<ClaimRange>,
    protect: Option<Protect>,
    claimed: C,
) where
    C: Fn(CellIndex, bool) -> bool,
{
    let model = beam.model;
    let Some(mut w) = Walk::new(beam.cell_size_m, beam.origin, beam.dir, model.reach_m()) else {
        return;
    };
    let free_end = model.free_end_m();
    let z = model.z_m();
    let fu = i32::from(beam.free_units);
    // The free part in the tight loop, for the usual model (see
    // `free_part`); anything else, cell by cell below.
    let mut last = None;
    if fu < 0 && free_end <= z {
        let done = match check {
            Some(range) => free_part::<true, C>(
                &mut w, free_end, z, fu, range, protect, laser, fused, &claimed, &mut last,
            ),
            None => free_part::<false, C>(
                &mut w,
                free_end,
                z,
                fu,
                ClaimRange::NONE,
                protect,
                laser,
                fused,
                &claimed,
                &mut last,
            ),
        };
        if done {
            return;
        }
    }
    // From the current cell on, cell by cell: the ramp and the obstacle
    // band, and what the tight loop leaves (an unusual model, a tile m_f
    // lacks under a claim). Writers that start with the free part's last tiles (usually the
    // tiles of the rest of the beam too).
    let (mut ml, mut mf) = match last {
        Some((l, f)) => (
            GridWriter::starting_at(laser, l),
            GridWriter::starting_at(fused, f),
        ),
        None => (GridWriter::new(laser), GridWriter::new(fused)),
    };
    loop {
        let t_exit = w.t_exit();
        let d = score_distance(w.t_enter, t_exit, z);
        let u = if d < free_end {
            beam.free_units
        } else {
            memo.units(model, d, beam.n0)
        };
        if u != 0 {
            let c = w.cell();
            let kept = u < 0 && protect.is_some() && Protect::keeps(protect, mf.get(c), ml.get(c));
            ml.add(c, u);
            let asked = check.is_some_and(|r| t_exit >= r.from && w.t_enter <= r.to);
            if !(kept || asked && claimed(c, true)) {
                mf.add(c, u);
            }
        }
        if t_exit >= w.length_m {
            return;
        }
        w.step();
    }
}

/// The free part of a beam from the walk's current cell on: every cell the
/// walk reaches while `laser_beam` would score it below `free_end` gets `fu`
/// in m_l, and in m_f unless `CHECK` and `claimed`. For the usual model only:
/// a free part that adds a negative increment (so only the lower clamp can
/// bind) and ends before the reading (`free_end ≤ z`). Then a cell is free
/// exactly when the middle of its chord is before `free_end` and its chord
/// ends by `z` (past that it holds the reading and is scored there, at
/// `z ≥ free_end`). The walk keeps the cell's index inside its tile and the
/// steps left to the tile's edges, so a cell costs the step, two compares
/// and two clamped adds; tiles are found once per stretch of the walk inside
/// one tile. True when the walk ended in the free part; otherwise the walk
/// stands at the first cell the caller must take cell by cell.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn free_part<const CHECK: bool, C>(
    w: &mut Walk,
    free_end: f64,
    z: f64,
    fu: i32,
    range: ClaimRange,
    protect: Option<Protect>,
    laser: &mut OccupancyGrid,
    fused: &mut OccupancyGrid,
    claimed: &C,
    last: &mut Option<LastTiles>,
) -> bool
where
    C: Fn(CellIndex, bool) -> bool,
{
    let (lo, _) = laser.clamp_units();
    let (flo, _) = fused.clamp_units();
    // Without protection no cell is kept: a threshold no value exceeds.
    let focc = protect.map_or(i32::MAX, |p| p.fused_occ);
    let mut t_enter = w.t_enter;
    let length_m = w.length_m;
    let mut x = TileAxis::new(w.ix, w.step_x, w.t_max_x, w.t_delta_x, w.step_x);
    let mut y = TileAxis::new(
        w.iy,
        w.step_y,
        w.t_max_y,
        w.t_delta_y,
        w.step_y << TILE_SHIFT_CELLS,
    );
    let done = 'tiles: loop {
        let mut t_exit = fmin(fmin(x.t_max, y.t_max), length_m);
        if !(is_free(0.5 * (t_enter + t_exit), free_end) && t_exit <= z) {
            break 'tiles false;
        }
        let (ix, iy) = (x.i, y.i);
        let (tx, ty) = (ix >> TILE_SHIFT_CELLS, iy >> TILE_SHIFT_CELLS);
        if CHECK && !fused.has_tile(tx, ty) {
            // m_f may skip every cell here: leave its allocation to the
            // cell-by-cell path, as `add_units` would do it.
            break 'tiles false;
        }
        let (il, tl) = laser.tile_mut(tx, ty);
        let (if_, tf) = fused.tile_mut(tx, ty);
        *last = Some(((tx, ty, il), (tx, ty, if_)));
        x.enter_tile();
        y.enter_tile();
        let mut k = tile_local(ix, iy) as i32;
        loop {
            let kk = (k & (CELLS - 1)) as usize;
            let (l_old, f_old) = (i32::from(tl[kk]), i32::from(tf[kk]));
            // A cell only the sonar holds occupied keeps its m_f value (a
            // select, not a branch: the walk's own branch is the costly one).
            let kept = f_old > focc && l_old <= 0;
            tl[kk] = (l_old + fu).max(lo) as i16;
            let f_new = if kept { f_old } else { (f_old + fu).max(flo) };
            let asked = CHECK && t_exit >= range.from && t_enter <= range.to;
            if asked {
                let test_range = !(t_enter >= range.sure_from && t_exit <= range.sure_to);
                if !kept && !claimed(CellIndex::new(x.i, y.i), test_range) {
                    tf[kk] = f_new as i16;
                }
            } else {
                tf[kk] = f_new as i16;
            }
            // The end of the walk can only come where t_exit ≥ free_end
            // (free_end ≤ z ≤ length).
            if !is_free(t_exit, free_end) && t_exit >= length_m {
                break 'tiles true;
            }
            if x.t_max < y.t_max {
                if x.step(&mut t_enter, &mut k) {
                    continue 'tiles;
                }
            } else if y.step(&mut t_enter, &mut k) {
                continue 'tiles;
            }
            // A cell that ends before free_end is free (its chord's middle
            // is before it, and it ends before z and the segment's end):
            // one compare. Otherwise the exact test.
            t_exit = fmin(x.t_max, y.t_max);
            if !is_free(t_exit, free_end) {
                t_exit = fmin(t_exit, length_m);
                if !(is_free(0.5 * (t_enter + t_exit), free_end) && t_exit <= z) {
                    break 'tiles false;
                }
            }
        }
    };
    w.ix = x.i;
    w.iy = y.i;
    w.t_max_x = x.t_max;
    w.t_max_y = y.t_max;
    w.t_enter = t_enter;
    done
}

/// One axis of the walk inside [`free_part`]: the cell index along it and
/// its step, where the ray crosses the axis's next cell boundary and how far
/// apart the boundaries are, what a step adds to the cell's index in its
/// tile, and the steps left before the walk leaves the tile along it.
#[derive(Clone, Copy)]
struct TileAxis {
    i: i32,
    step: i32,
    t_max: f64,
    t_delta: f64,
    dk: i32,
    left: i32,
}

impl TileAxis {
    #[inline(always)]
    fn new(i: i32, step: i32, t_max: f64, t_delta: f64, dk: i32) -> TileAxis {
        TileAxis {
            i,
            step,
            t_max,
            t_delta,
            dk,
            left: 0,
        }
    }

    /// Counts the steps left before the walk leaves the tile it is in now
    /// (a zero step never leaves: `i32::MAX`).
    #[inline(always)]
    fn enter_tile(&mut self) {
        let side = 1i32 << TILE_SHIFT_CELLS;
        let mask = side - 1;
        self.left = match self.step {
            1 => side - (self.i & mask),
            -1 => (self.i & mask) + 1,
            _ => i32::MAX,
        };
    }

    /// One step along this axis: into the next cell, entered at the
    /// boundary crossed (`t_enter`), `k` its index in the tile; true when
    /// the step leaves the tile.
    #[inline(always)]
    fn step(&mut self, t_enter: &mut f64, k: &mut i32) -> bool {
        self.i += self.step;
        *t_enter = self.t_max;
        self.t_max += self.t_delta;
        *k += self.dk;
        self.left -= 1;
        self.left == 0
    }
}
