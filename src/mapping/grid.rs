//! The log-odds occupancy grid: tiled, allocated on first touch, bounded.
//!
//! Owns cell storage, the world-to-cell convention, clamping of log-odds and
//! the free / occupied / unknown classification. It must never know about
//! sensors or fusion: callers hand it log-odds increments and it adds them
//! (the Bayes update of `docs/model.md` Eq. 6 written as a log-odds sum with the
//! prior P(m) = 0.5, i.e. l_0 = 0). No I/O.
//!
//! Cell (ix, iy) covers the world square [ix·s, (ix+1)·s) × [iy·s, (iy+1)·s)
//! for cell size s, so world (0, 0) is a cell corner and negative indices are
//! ordinary. Cells live in 64 × 64 tiles; a dense, growable index of tiles
//! (not a hash map) keeps a lookup to two shifts, a subtraction and an array
//! read, which the ray walk needs at a few nanoseconds per cell.
//!
//! Log-odds are stored as `i16` fixed point, [`UNITS_PER_NAT`] units per nat.
//! Integer addition is exactly associative and commutative, so the order in
//! which readings arrive cannot change the map (as long as no clamp binds),
//! and a 100 m × 100 m building at 0.05 m is 4 M cells = 8 MiB per map.
//!
//! The grid grows only inside its extent ([`GridParams::max_extent_m`]: the
//! square of that half-width around world (0, 0), rounded out to whole
//! tiles). A write beyond it is refused and counted
//! ([`OccupancyGrid::refused_writes`]), never allocated: the tile index is a
//! dense rectangle, so one absurd pose (1e5 m in a corrupt log) would
//! otherwise ask for gigabytes. The index is at most
//! (2 · max_extent_m / cell_size_m / 64)² slots of 4 bytes, and the cells
//! only what was touched.

use serde::Deserialize;

/// Log-odds fixed point: this many `i16` units per nat (natural-log unit).
pub const UNITS_PER_NAT: f64 = 1024.0;

/// log2 of the tile side in cells.
const TILE_SHIFT: u32 = 6;
/// Tile side in cells.
pub const TILE_SIDE: usize = 1 << TILE_SHIFT;
const TILE_MASK: i32 = (TILE_SIDE as i32) - 1;
/// Cells in one tile.
pub const TILE_CELLS: usize = TILE_SIDE * TILE_SIDE;
/// Marks an index slot with no tile behind it.
const NO_TILE: u32 = u32::MAX;
/// The arena index handed out for a tile beyond the extent: no tile has it,
/// so every `cells.get(SINK)` is `None` and the write goes nowhere.
const SINK: usize = usize::MAX;

/// Grid settings. Keys carry units; the defaults are 5 cm cells, log-odds
/// clamped to ±4 nats (`docs/model.md`, "Bayesian update") and the ROS
/// map_server thresholds (so the classes here and in a loaded PGM agree).
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GridParams {
    /// Side of one square cell, metres.
    pub cell_size_m: f64,
    /// Lower clamp of a cell's log-odds, nats. Finite so free space can be
    /// re-occupied (a door closes) after a bounded number of hits.
    pub log_odds_min: f64,
    /// Upper clamp of a cell's log-odds, nats.
    pub log_odds_max: f64,
    /// A cell is occupied when its probability is above this.
    pub occupied_threshold: f64,
    /// A cell is free when its probability is below this.
    pub free_threshold: f64,
    /// Half-width of the square the map may cover, centred on world (0, 0)
    /// (the odometry frame's origin), metres. Cells beyond are never
    /// stored: writes there are refused and counted.
    pub max_extent_m: f64,
}

impl Default for GridParams {
    fn default() -> Self {
        GridParams {
            cell_size_m: 0.05,
            log_odds_min: -4.0,
            log_odds_max: 4.0,
            occupied_threshold: 0.65,
            free_threshold: 0.196,
            max_extent_m: DEFAULT_MAX_EXTENT_M,
        }
    }
}

/// Default [`GridParams::max_extent_m`]: a 2 km square, larger than any
/// building or campus log we replay, with a tile index of 2.4 MiB at
/// 0.05 m cells.
pub const DEFAULT_MAX_EXTENT_M: f64 = 1000.0;

/// The largest extent any cell size can be given: cell indices are `i32`,
/// and this keeps them a factor of 4 inside at the smallest cell (1 mm).
pub const MAX_EXTENT_LIMIT_M: f64 = 500_000.0;

/// Integer coordinates of one cell.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct CellIndex {
    pub ix: i32,
    pub iy: i32,
}

impl CellIndex {
    pub const fn new(ix: i32, iy: i32) -> CellIndex {
        CellIndex { ix, iy }
    }
}

/// An inclusive rectangle of cells.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CellRect {
    pub min: CellIndex,
    pub max: CellIndex,
}

impl CellRect {
    /// Width in cells.
    pub fn width(&self) -> usize {
        (i64::from(self.max.ix) - i64::from(self.min.ix) + 1).max(0) as usize
    }

    /// Height in cells.
    pub fn height(&self) -> usize {
        (i64::from(self.max.iy) - i64::from(self.min.iy) + 1).max(0) as usize
    }

    /// True when `c` lies inside.
    pub fn contains(&self, c: CellIndex) -> bool {
        c.ix >= self.min.ix && c.ix <= self.max.ix && c.iy >= self.min.iy && c.iy <= self.max.iy
    }

    /// The smallest rectangle holding both.
    pub fn union(&self, other: &CellRect) -> CellRect {
        CellRect {
            min: CellIndex::new(self.min.ix.min(other.min.ix), self.min.iy.min(other.min.iy)),
            max: CellIndex::new(self.max.ix.max(other.max.ix), self.max.iy.max(other.max.iy)),
        }
    }
}

/// What a cell is believed to be.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Occupancy {
    Free,
    Occupied,
    Unknown,
}

/// Log-odds of a probability, in nats.
pub fn logit(p: f64) -> f64 {
    (p / (1.0 - p)).ln()
}

/// Probability of a log-odds value in nats.
pub fn probability_of(log_odds: f64) -> f64 {
    1.0 / (1.0 + (-log_odds).exp())
}

/// Nats to fixed-point units, rounded and saturated to `i16`.
pub fn nats_to_units(nats: f64) -> i16 {
    let u = nats * UNITS_PER_NAT;
    if u.is_nan() {
        return 0;
    }
    // Saturate, then round half away from zero as `f64::round` does (the
    // same result in the other order: the bounds are integers), without the
    // libm call that `round` is on baseline x86-64. |c| ≤ 2^15, so the
    // truncation and the fraction are exact.
    let c = u.clamp(f64::from(i16::MIN), f64::from(i16::MAX));
    let t = c as i32;
    let frac = c - f64::from(t);
    // Without branches: the fraction is unpredictable.
    (t + i32::from(frac >= 0.5) - i32::from(frac <= -0.5)) as i16
}

/// Tile coordinate of a cell coordinate.
pub(crate) const TILE_SHIFT_CELLS: u32 = TILE_SHIFT;

/// Index of cell (ix, iy) inside its tile.
#[inline(always)]
pub(crate) fn tile_local(ix: i32, iy: i32) -> usize {
    (((iy & TILE_MASK) as usize) << TILE_SHIFT) | (ix & TILE_MASK) as usize
}

/// Write access to one grid that remembers the tile of the last write, for
/// walks that touch cells in tile-sized stretches (a laser beam, a cone row).
/// Each [`add`](Self::add) is exactly [`OccupancyGrid::add_units`].
pub(crate) struct GridWriter<'a> {
    grid: &'a mut OccupancyGrid,
    /// Tile coordinates of `tile`; `i32::MIN` (no tile can have it) at first.
    tx: i32,
    ty: i32,
    /// Arena index of that tile.
    tile: usize,
    lo: i32,
    hi: i32,
}

impl<'a> GridWriter<'a> {
    pub(crate) fn new(grid: &'a mut OccupancyGrid) -> GridWriter<'a> {
        let (lo, hi) = (i32::from(grid.min_units), i32::from(grid.max_units));
        GridWriter {
            grid,
            tx: i32::MIN,
            ty: i32::MIN,
            tile: 0,
            lo,
            hi,
        }
    }

    /// A writer whose cached tile is (tx, ty) at arena index `tile`, as
    /// `tile_mut` gave it.
    pub(crate) fn starting_at(
        grid: &'a mut OccupancyGrid,
        (tx, ty, tile): (i32, i32, usize),
    ) -> GridWriter<'a> {
        let mut w = GridWriter::new(grid);
        if w.grid.cells.get(tile).is_some() {
            (w.tx, w.ty, w.tile) = (tx, ty, tile);
        }
        w
    }

    /// The cell's value now (0 for a cell never written).
    #[inline]
    pub(crate) fn get(&mut self, c: CellIndex) -> i32 {
        let (tx, ty) = (c.ix >> TILE_SHIFT, c.iy >> TILE_SHIFT);
        if tx != self.tx || ty != self.ty {
            if !self.grid.has_tile(tx, ty) {
                return 0;
            }
            self.tile = self.grid.tile_for_write(tx, ty);
            self.tx = tx;
            self.ty = ty;
        }
        self.grid
            .cells
            .get(self.tile)
            .map_or(0, |tile| i32::from(tile[OccupancyGrid::local(c)]))
    }

    /// Adds `delta` (non-zero: the caller skips zero increments, as
    /// `add_units` does) to cell `c`, clamped.
    #[inline(always)]
    pub(crate) fn add(&mut self, c: CellIndex, delta: i16) {
        let (tx, ty) = (c.ix >> TILE_SHIFT, c.iy >> TILE_SHIFT);
        if tx != self.tx || ty != self.ty {
            self.tile = self.grid.tile_for_write(tx, ty);
            self.tx = tx;
            self.ty = ty;
        }
        if let Some(tile) = self.grid.cells.get_mut(self.tile) {
            let v = &mut tile[OccupancyGrid::local(c)];
            *v = (i32::from(*v) + i32::from(delta)).clamp(self.lo, self.hi) as i16;
        }
    }
}

/// Read access to one grid that remembers the tile of the last read (the
/// reading counterpart of [`GridWriter`]); the same values as
/// [`OccupancyGrid::units`].
pub(crate) struct GridReader<'a> {
    grid: &'a OccupancyGrid,
    tx: i32,
    ty: i32,
    /// Arena index of tile (tx, ty), or `None` when it has no cells.
    tile: Option<usize>,
}

impl<'a> GridReader<'a> {
    pub(crate) fn new(grid: &'a OccupancyGrid) -> GridReader<'a> {
        GridReader {
            grid,
            tx: i32::MIN,
            ty: i32::MIN,
            tile: None,
        }
    }

    #[inline]
    pub(crate) fn occupancy(&mut self, c: CellIndex) -> Occupancy {
        let u = self.units(c);
        self.grid.classify_units(u)
    }

    /// The cell's log-odds in units (0 where nothing was written).
    #[inline]
    pub(crate) fn units(&mut self, c: CellIndex) -> i16 {
        let (tx, ty) = (c.ix >> TILE_SHIFT, c.iy >> TILE_SHIFT);
        if tx != self.tx || ty != self.ty {
            self.tile = self
                .grid
                .slot(tx, ty)
                .map(|s| self.grid.index[s])
                .filter(|&t| t != NO_TILE)
                .map(|t| t as usize);
            self.tx = tx;
            self.ty = ty;
        }
        match self.tile.and_then(|t| self.grid.cells.get(t)) {
            Some(tile) => tile[OccupancyGrid::local(c)],
            None => 0,
        }
    }
}

/// A log-odds grid that grows as it is touched.
#[derive(Clone, Debug)]
pub struct OccupancyGrid {
    params: GridParams,
    inv_cell: f64,
    min_units: i16,
    max_units: i16,
    /// Occupied iff units > this (probability above the threshold).
    occupied_above_units: i32,
    /// Free iff units < this (probability below the threshold).
    free_below_units: i32,
    /// Tile t's cells, row-major.
    cells: Vec<[i16; TILE_CELLS]>,
    /// Dense index over the tile rectangle [origin, origin + w) × [.., + h).
    index: Vec<u32>,
    index_origin_tx: i32,
    index_origin_ty: i32,
    index_w: usize,
    index_h: usize,
    /// Tile coordinates (both axes) the extent allows, inclusive.
    tile_lo: i32,
    tile_hi: i32,
    /// A scratch tile for callers that write through a tile slice beyond
    /// the extent (see [`OccupancyGrid::tile_mut`]); zeroed on every hand-out,
    /// never indexed, so nothing written there is ever read back as a map.
    sink: Box<[i16; TILE_CELLS]>,
    refused: u64,
    /// Tile coordinates of each arena tile.
    coords: Vec<(i32, i32)>,
    /// Per arena tile: handed out for writing since the last
    /// [`take_changes`](Self::take_changes), and the list of those tiles.
    dirty: Vec<bool>,
    dirty_list: Vec<u32>,
}

/// The tiles of a grid written since the previous delta, copied: what a
/// mirror of the grid (the writer thread's) needs to catch up, without
/// copying the whole grid.
#[derive(Clone, Debug, Default)]
pub struct GridDelta {
    tiles: Vec<(i32, i32, Box<[i16; TILE_CELLS]>)>,
}

impl GridDelta {
    /// Tiles in the delta.
    pub fn len(&self) -> usize {
        self.tiles.len()
    }

    pub fn is_empty(&self) -> bool {
        self.tiles.is_empty()
    }

    /// Adds a delta taken after this one: its copy of a tile replaces this
    /// one's, so applying the sum equals applying both in order.
    pub fn absorb(&mut self, later: GridDelta) {
        let mut at: std::collections::HashMap<(i32, i32), usize> = self
            .tiles
            .iter()
            .enumerate()
            .map(|(i, (x, y, _))| ((*x, *y), i))
            .collect();
        for t in later.tiles {
            match at.get(&(t.0, t.1)) {
                Some(&i) => self.tiles[i] = t,
                None => {
                    at.insert((t.0, t.1), self.tiles.len());
                    self.tiles.push(t);
                }
            }
        }
    }
}

impl OccupancyGrid {
    /// An empty grid (every cell unknown, no memory for cells yet).
    ///
    /// Nonsensical parameters are repaired rather than refused here (config
    /// validation belongs to the daemon's config layer): a non-positive or
    /// non-finite cell size becomes the default, inverted clamps are swapped,
    /// a non-positive or non-finite extent becomes the default and a larger
    /// one than [`MAX_EXTENT_LIMIT_M`] (or than `i32` cell indices hold at
    /// this cell size) is cut to it.
    pub fn new(params: &GridParams) -> OccupancyGrid {
        let mut params = params.clone();
        if !(params.cell_size_m.is_finite() && params.cell_size_m > 0.0) {
            params.cell_size_m = GridParams::default().cell_size_m;
        }
        if !(params.max_extent_m.is_finite() && params.max_extent_m > 0.0) {
            params.max_extent_m = DEFAULT_MAX_EXTENT_M;
        }
        let index_limit_m = f64::from(1u32 << 29) * params.cell_size_m;
        params.max_extent_m = params
            .max_extent_m
            .min(MAX_EXTENT_LIMIT_M)
            .min(index_limit_m);
        // Whole tiles: the tile holding the extent's edge cells is allowed.
        let edge = (params.max_extent_m / params.cell_size_m).floor() as i32;
        let (tile_lo, tile_hi) = ((-edge - 1) >> TILE_SHIFT, edge >> TILE_SHIFT);
        if params.log_odds_min > params.log_odds_max {
            std::mem::swap(&mut params.log_odds_min, &mut params.log_odds_max);
        }
        let min_units = nats_to_units(params.log_odds_min.min(0.0));
        let max_units = nats_to_units(params.log_odds_max.max(0.0));
        let occ = logit(params.occupied_threshold.clamp(1e-6, 1.0 - 1e-6)) * UNITS_PER_NAT;
        let free = logit(params.free_threshold.clamp(1e-6, 1.0 - 1e-6)) * UNITS_PER_NAT;
        OccupancyGrid {
            inv_cell: 1.0 / params.cell_size_m,
            min_units,
            max_units,
            occupied_above_units: occ.floor() as i32,
            free_below_units: free.ceil() as i32,
            params,
            cells: Vec::new(),
            index: Vec::new(),
            index_origin_tx: 0,
            index_origin_ty: 0,
            index_w: 0,
            index_h: 0,
            tile_lo,
            tile_hi,
            sink: Box::new([0; TILE_CELLS]),
            refused: 0,
            coords: Vec::new(),
            dirty: Vec::new(),
            dirty_list: Vec::new(),
        }
    }

    /// Copies of the tiles written since the last call (every tile, the
    /// first time), and forgets that they were written.
    pub fn take_changes(&mut self) -> GridDelta {
        let tiles = self
            .dirty_list
            .iter()
            .filter_map(|&t| {
                let t = t as usize;
                let (tx, ty) = *self.coords.get(t)?;
                Some((tx, ty, Box::new(*self.cells.get(t)?)))
            })
            .collect();
        self.forget_changes();
        GridDelta { tiles }
    }

    /// Brings a mirror of another grid (made with the same parameters) up
    /// to date with a delta taken from it. The mirror's own change list is
    /// left empty.
    pub fn apply(&mut self, delta: &GridDelta) {
        for (tx, ty, cells) in &delta.tiles {
            let t = self.tile_for_write(*tx, *ty);
            if let Some(c) = self.cells.get_mut(t) {
                *c = **cells;
            }
        }
        self.forget_changes();
    }

    /// Takes the place of `old` for whoever mirrors it (a map redrawn at
    /// corrected poses replacing the live one): every tile `old` stores is
    /// stored here too (unknown where this grid has nothing), and every
    /// tile counts as changed for the next [`take_changes`](Self::take_changes),
    /// so a mirror brought up to date holds this grid exactly.
    pub fn supersede(&mut self, old: &OccupancyGrid) {
        for &(tx, ty) in &old.coords {
            self.tile_for_write(tx, ty);
        }
        for t in 0..self.coords.len() {
            self.mark(t);
        }
    }

    fn forget_changes(&mut self) {
        for &t in &self.dirty_list {
            if let Some(d) = self.dirty.get_mut(t as usize) {
                *d = false;
            }
        }
        self.dirty_list.clear();
    }

    /// True when cell `c` lies inside the grid's extent (its tile may be
    /// stored).
    #[inline]
    pub fn in_extent(&self, c: CellIndex) -> bool {
        self.tile_in_extent(c.ix >> TILE_SHIFT, c.iy >> TILE_SHIFT)
    }

    #[inline]
    fn tile_in_extent(&self, tx: i32, ty: i32) -> bool {
        (self.tile_lo..=self.tile_hi).contains(&tx) && (self.tile_lo..=self.tile_hi).contains(&ty)
    }

    /// True when something within `reach_m` of world point (x, y) can lie
    /// inside the extent: a reading taken there may touch the map. False for
    /// non-finite input. Callers that walk cells from a pose (which must
    /// stay inside `i32` cell indices) check this first.
    pub fn within_reach(&self, x_m: f64, y_m: f64, reach_m: f64) -> bool {
        let r = self.extent_cells();
        let s = self.params.cell_size_m;
        let reach = reach_m.max(0.0);
        let lo = f64::from(r.min.ix) * s - reach;
        let hi = f64::from(r.max.ix + 1) * s + reach;
        (lo..=hi).contains(&x_m) && (lo..=hi).contains(&y_m)
    }

    /// The cells the grid may store, inclusive (the extent rounded out to
    /// whole tiles).
    pub fn extent_cells(&self) -> CellRect {
        let lo = self.tile_lo << TILE_SHIFT;
        let hi = ((self.tile_hi + 1) << TILE_SHIFT) - 1;
        CellRect {
            min: CellIndex::new(lo, lo),
            max: CellIndex::new(hi, hi),
        }
    }

    /// Writes refused because they lay beyond the extent: one per cell
    /// for [`add_units`](Self::add_units), one per stretch of cells inside
    /// one tile for the runs and walks.
    pub fn refused_writes(&self) -> u64 {
        self.refused
    }

    /// The (repaired) parameters in use.
    pub fn params(&self) -> &GridParams {
        &self.params
    }

    /// Side of one cell, metres.
    pub fn cell_size_m(&self) -> f64 {
        self.params.cell_size_m
    }

    /// The cell holding world point (x, y).
    pub fn cell_of(&self, x_m: f64, y_m: f64) -> CellIndex {
        CellIndex::new(
            (x_m * self.inv_cell).floor() as i32,
            (y_m * self.inv_cell).floor() as i32,
        )
    }

    /// World coordinates of a cell's centre.
    pub fn cell_center(&self, c: CellIndex) -> (f64, f64) {
        let s = self.params.cell_size_m;
        ((f64::from(c.ix) + 0.5) * s, (f64::from(c.iy) + 0.5) * s)
    }

    #[inline]
    fn slot(&self, tx: i32, ty: i32) -> Option<usize> {
        let lx = i64::from(tx) - i64::from(self.index_origin_tx);
        let ly = i64::from(ty) - i64::from(self.index_origin_ty);
        if lx < 0 || ly < 0 || lx >= self.index_w as i64 || ly >= self.index_h as i64 {
            return None;
        }
        Some(ly as usize * self.index_w + lx as usize)
    }

    #[inline]
    fn local(c: CellIndex) -> usize {
        (((c.iy & TILE_MASK) as usize) << TILE_SHIFT) | (c.ix & TILE_MASK) as usize
    }

    /// The raw fixed-point log-odds of a cell (0 when never touched).
    #[inline]
    pub fn units(&self, c: CellIndex) -> i16 {
        match self.slot(c.ix >> TILE_SHIFT, c.iy >> TILE_SHIFT) {
            Some(s) => match self.index[s] {
                NO_TILE => 0,
                t => self.cells[t as usize][Self::local(c)],
            },
            None => 0,
        }
    }

    /// Log-odds of a cell in nats.
    pub fn log_odds(&self, c: CellIndex) -> f64 {
        f64::from(self.units(c)) / UNITS_PER_NAT
    }

    /// Occupancy probability of a cell (0.5 when unknown).
    pub fn probability(&self, c: CellIndex) -> f64 {
        probability_of(self.log_odds(c))
    }

    /// Whether the cell holding (x, y) and those within `radius_m` of it
    /// (a square of cells) all hold less than `below_nats` (negative: free
    /// that firmly).
    pub fn seen_free_around(&self, x_m: f64, y_m: f64, radius_m: f64, below_nats: f64) -> bool {
        let r = (radius_m.max(0.0) / self.cell_size_m()).ceil().min(64.0) as i32;
        let c = self.cell_of(x_m, y_m);
        let limit = nats_to_units(below_nats);
        (-r..=r)
            .all(|dy| (-r..=r).all(|dx| self.units(CellIndex::new(c.ix + dx, c.iy + dy)) < limit))
    }

    /// Class of a raw fixed-point value under this grid's thresholds.
    pub fn classify_units(&self, units: i16) -> Occupancy {
        let u = i32::from(units);
        if u > self.occupied_above_units {
            Occupancy::Occupied
        } else if u < self.free_below_units {
            Occupancy::Free
        } else {
            Occupancy::Unknown
        }
    }

    /// Values above this are `Occupied`.
    pub(crate) fn occupied_above_units(&self) -> i32 {
        self.occupied_above_units
    }

    /// Class of a cell under the configured thresholds.
    pub fn occupancy(&self, c: CellIndex) -> Occupancy {
        self.classify_units(self.units(c))
    }

    /// Adds a log-odds increment (fixed-point units) to a cell, clamped.
    #[inline]
    pub fn add_units(&mut self, c: CellIndex, delta: i16) {
        if delta == 0 {
            return;
        }
        let t = self.tile_for_write(c.ix >> TILE_SHIFT, c.iy >> TILE_SHIFT);
        let (lo, hi) = (i32::from(self.min_units), i32::from(self.max_units));
        if let Some(tile) = self.cells.get_mut(t) {
            let v = &mut tile[Self::local(c)];
            *v = (i32::from(*v) + i32::from(delta)).clamp(lo, hi) as i16;
        }
    }

    /// Adds a run of increments, as [`add_units`](Self::add_units) would one
    /// by one. A ray's cells come in tile-sized stretches, so the tile found
    /// for one cell is reused for the next: this is the hot path of a scan.
    pub fn add_units_run(&mut self, run: &[(CellIndex, i16)]) {
        let (lo, hi) = (i32::from(self.min_units), i32::from(self.max_units));
        let mut cached: Option<(i32, i32, usize)> = None;
        for &(c, delta) in run {
            if delta == 0 {
                continue;
            }
            let (tx, ty) = (c.ix >> TILE_SHIFT, c.iy >> TILE_SHIFT);
            let t = match cached {
                Some((cx, cy, t)) if cx == tx && cy == ty => t,
                _ => {
                    let t = self.tile_for_write(tx, ty);
                    cached = Some((tx, ty, t));
                    t
                }
            };
            if let Some(tile) = self.cells.get_mut(t) {
                let v = &mut tile[Self::local(c)];
                *v = (i32::from(*v) + i32::from(delta)).clamp(lo, hi) as i16;
            }
        }
    }

    /// Adds a log-odds increment in nats (quantised to units first).
    pub fn add_log_odds(&mut self, c: CellIndex, nats: f64) {
        self.add_units(c, nats_to_units(nats));
    }

    /// The cells of tile (tx, ty), allocated if new, row-major: cell
    /// (ix, iy) of the tile is at [`tile_local`]`(ix, iy)`.
    /// With the tile's arena index (for [`GridWriter::starting_at`]).
    /// Beyond the extent: a zeroed scratch tile that no read ever sees.
    #[inline]
    pub(crate) fn tile_mut(&mut self, tx: i32, ty: i32) -> (usize, &mut [i16; TILE_CELLS]) {
        let t = self.tile_for_write(tx, ty);
        match self.cells.get_mut(t) {
            Some(tile) => (t, tile),
            None => {
                self.sink.fill(0);
                (SINK, &mut self.sink)
            }
        }
    }

    /// True when tile (tx, ty) has been allocated.
    #[inline]
    pub(crate) fn has_tile(&self, tx: i32, ty: i32) -> bool {
        self.slot(tx, ty).is_some_and(|s| self.index[s] != NO_TILE)
    }

    /// The clamp bounds of a cell's units, as `i32`.
    #[inline]
    pub(crate) fn clamp_units(&self) -> (i32, i32) {
        (i32::from(self.min_units), i32::from(self.max_units))
    }

    /// The arena index of tile (tx, ty), allocated (and the index grown)
    /// if new; [`SINK`] (counted) beyond the extent. The common case, an
    /// existing tile, is inlined.
    #[inline]
    fn tile_for_write(&mut self, tx: i32, ty: i32) -> usize {
        if let Some(&t) = self.slot(tx, ty).and_then(|s| self.index.get(s)) {
            if t != NO_TILE {
                let t = t as usize;
                self.mark(t);
                return t;
            }
        }
        let t = self.tile_for_write_new(tx, ty);
        self.mark(t);
        t
    }

    /// Notes that tile `t` may be written (for [`take_changes`](Self::take_changes)).
    #[inline]
    fn mark(&mut self, t: usize) {
        if let Some(d) = self.dirty.get_mut(t) {
            if !*d {
                *d = true;
                self.dirty_list.push(t as u32);
            }
        }
    }

    #[cold]
    #[inline(never)]
    fn tile_for_write_new(&mut self, tx: i32, ty: i32) -> usize {
        if !self.tile_in_extent(tx, ty) {
            self.refused = self.refused.saturating_add(1);
            return SINK;
        }
        let slot = match self.slot(tx, ty) {
            Some(s) => s,
            None => {
                self.grow_index(tx, ty);
                // After growing, the tile is inside by construction; refuse
                // the write in the impossible other case.
                match self.slot(tx, ty) {
                    Some(s) => s,
                    None => {
                        self.refused = self.refused.saturating_add(1);
                        return SINK;
                    }
                }
            }
        };
        match self.index[slot] {
            NO_TILE => {
                let t = self.push_tile(tx, ty);
                self.index[slot] = t as u32;
                t
            }
            t => t as usize,
        }
    }

    fn push_tile(&mut self, tx: i32, ty: i32) -> usize {
        let t = self.tile_count();
        if self.cells.len() == self.cells.capacity() {
            // Grow by a quarter (at least 16 tiles): bounded over-allocation
            // and few copies of the arena.
            let extra_tiles = (t / 4).max(16);
            self.cells.reserve_exact(extra_tiles);
        }
        self.cells.push([0; TILE_CELLS]);
        self.coords.push((tx, ty));
        self.dirty.push(false);
        t
    }

    /// Re-lays the tile index to include tile (tx, ty), with slack so a robot
    /// driving steadily in one direction re-indexes only logarithmically often.
    fn grow_index(&mut self, tx: i32, ty: i32) {
        let (old_x0, old_y0) = (
            i64::from(self.index_origin_tx),
            i64::from(self.index_origin_ty),
        );
        let (old_w, old_h) = (self.index_w as i64, self.index_h as i64);
        let (tx, ty) = (i64::from(tx), i64::from(ty));
        let (mut x0, mut y0, mut x1, mut y1) = if old_w == 0 {
            (tx, ty, tx + 1, ty + 1)
        } else {
            (old_x0, old_y0, old_x0 + old_w, old_y0 + old_h)
        };
        let slack_x = (x1 - x0).max(4);
        let slack_y = (y1 - y0).max(4);
        if tx < x0 {
            x0 = tx - slack_x;
        }
        if tx >= x1 {
            x1 = tx + 1 + slack_x;
        }
        if ty < y0 {
            y0 = ty - slack_y;
        }
        if ty >= y1 {
            y1 = ty + 1 + slack_y;
        }
        // The slack never reaches past the extent: the index covers at most
        // the extent's tiles.
        let (lo, hi) = (i64::from(self.tile_lo), i64::from(self.tile_hi) + 1);
        let clamp = |v: i64| v.clamp(lo, hi);
        let (x0, y0, x1, y1) = (clamp(x0), clamp(y0), clamp(x1), clamp(y1));
        let (w, h) = ((x1 - x0) as usize, (y1 - y0) as usize);
        let mut index = vec![NO_TILE; w * h];
        for oy in 0..old_h {
            for ox in 0..old_w {
                let t = self.index[(oy * old_w + ox) as usize];
                if t != NO_TILE {
                    let nx = (old_x0 + ox - x0) as usize;
                    let ny = (old_y0 + oy - y0) as usize;
                    index[ny * w + nx] = t;
                }
            }
        }
        self.index = index;
        self.index_origin_tx = x0 as i32;
        self.index_origin_ty = y0 as i32;
        self.index_w = w;
        self.index_h = h;
    }

    /// Number of allocated tiles.
    pub fn tile_count(&self) -> usize {
        self.cells.len()
    }

    /// Bytes held for cells and the tile index (not counting `Vec` headers).
    pub fn memory_bytes(&self) -> usize {
        self.cells.capacity() * std::mem::size_of::<[i16; TILE_CELLS]>()
            + self.index.len() * std::mem::size_of::<u32>()
    }

    /// Calls `f` for every cell whose log-odds is not zero (ever changed and
    /// not back at the prior), in no particular order.
    pub fn for_each_known<F: FnMut(CellIndex, i16)>(&self, mut f: F) {
        for ty in 0..self.index_h {
            for tx in 0..self.index_w {
                let t = self.index[ty * self.index_w + tx];
                if t == NO_TILE {
                    continue;
                }
                let tile = &self.cells[t as usize];
                let base_x = (self.index_origin_tx + tx as i32) << TILE_SHIFT;
                let base_y = (self.index_origin_ty + ty as i32) << TILE_SHIFT;
                for (i, &v) in tile.iter().enumerate() {
                    if v != 0 {
                        let c = CellIndex::new(
                            base_x + (i & (TILE_SIDE - 1)) as i32,
                            base_y + (i >> TILE_SHIFT) as i32,
                        );
                        f(c, v);
                    }
                }
            }
        }
    }

    /// Calls `f` with every allocated tile's coordinates and cells
    /// (row-major: cell (ix, iy) at [`tile_local`]`(ix, iy)`), in the order
    /// the tiles were allocated: the exact state, for a state file
    /// (`crate::io::state`).
    pub fn for_each_tile<F: FnMut(i32, i32, &[i16; TILE_CELLS])>(&self, mut f: F) {
        for (t, cells) in self.cells.iter().enumerate() {
            if let Some(&(tx, ty)) = self.coords.get(t) {
                f(tx, ty, cells);
            }
        }
    }

    /// Sets tile (tx, ty) to `cells` exactly (each value clamped to this
    /// grid's bounds, which a grid made with the same parameters never
    /// needs): the inverse of [`for_each_tile`](Self::for_each_tile). The
    /// tile counts as written for [`take_changes`](Self::take_changes).
    /// False (and nothing stored) for a tile beyond the extent.
    pub fn load_tile(&mut self, tx: i32, ty: i32, cells: &[i16; TILE_CELLS]) -> bool {
        if !self.tile_in_extent(tx, ty) {
            return false;
        }
        let (lo, hi) = (self.min_units, self.max_units);
        let t = self.tile_for_write(tx, ty);
        match self.cells.get_mut(t) {
            Some(tile) => {
                for (d, s) in tile.iter_mut().zip(cells.iter()) {
                    *d = (*s).clamp(lo, hi);
                }
                true
            }
            None => false,
        }
    }

    /// The tight rectangle around every known (non-prior) cell; `None` for a
    /// grid that holds no information yet.
    pub fn bounds(&self) -> Option<CellRect> {
        let mut r: Option<CellRect> = None;
        self.for_each_known(|c, _| {
            let one = CellRect { min: c, max: c };
            r = Some(match r {
                Some(b) => b.union(&one),
                None => one,
            });
        });
        r
    }
}

/// Two-bit codes of a [`ClassGrid`] cell: never changed (or back at the
/// prior), and the three classes of a cell that holds something.
const CODE_PRIOR: u8 = 0;
const CODE_UNKNOWN: u8 = 1;
const CODE_FREE: u8 = 2;
const CODE_OCCUPIED: u8 = 3;

/// Bytes of one [`ClassGrid`] tile: four cells a byte.
const CLASS_TILE_BYTES: usize = TILE_CELLS / 4;

// [`ClassGrid::bounds`] marks a tile's rows and columns in one `u64` each.
const _: () = assert!(TILE_SIDE == 64);

/// A mirror of an [`OccupancyGrid`] that keeps only what a planner asks of
/// it: per cell, whether its log-odds is off the prior (it counts for
/// [`OccupancyGrid::bounds`] and [`OccupancyGrid::for_each_known`]) and its
/// class under the grid's thresholds, two bits a cell (an eighth of the
/// log-odds grid it mirrors: 1 MB for a 100 m × 100 m floor at 0.05 m).
/// Tiled as the grid is, so its deltas ([`OccupancyGrid::take_changes`])
/// apply tile by tile; it is never written any other way.
#[derive(Clone, Debug)]
pub struct ClassGrid {
    cell_size_m: f64,
    inv_cell: f64,
    occupied_above_units: i32,
    free_below_units: i32,
    /// Tile t's codes, cell (ix, iy) of the tile in byte
    /// `tile_local / 4`, bits `2 · (tile_local % 4)`.
    tiles: Vec<[u8; CLASS_TILE_BYTES]>,
    /// Tile coordinates of each tile, in the order they came.
    coords: Vec<(i32, i32)>,
    at: std::collections::HashMap<(i32, i32), usize>,
}

impl ClassGrid {
    /// An empty mirror of grids made with `params` (repaired as
    /// [`OccupancyGrid::new`] repairs them: the same cells and thresholds).
    pub fn new(params: &GridParams) -> ClassGrid {
        let g = OccupancyGrid::new(params);
        ClassGrid {
            cell_size_m: g.params.cell_size_m,
            inv_cell: g.inv_cell,
            occupied_above_units: g.occupied_above_units,
            free_below_units: g.free_below_units,
            tiles: Vec::new(),
            coords: Vec::new(),
            at: std::collections::HashMap::new(),
        }
    }

    fn code_of(&self, units: i16) -> u8 {
        let u = i32::from(units);
        if u == 0 {
            CODE_PRIOR
        } else if u > self.occupied_above_units {
            CODE_OCCUPIED
        } else if u < self.free_below_units {
            CODE_FREE
        } else {
            CODE_UNKNOWN
        }
    }

    /// Brings the mirror up to date with a delta of the grid it mirrors.
    pub fn apply(&mut self, delta: &GridDelta) {
        for (tx, ty, cells) in &delta.tiles {
            let mut codes = [0u8; CLASS_TILE_BYTES];
            for (byte, four) in codes.iter_mut().zip(cells.chunks_exact(4)) {
                *byte = four
                    .iter()
                    .enumerate()
                    .fold(0u8, |b, (k, &u)| b | (self.code_of(u) << (2 * k)));
            }
            match self.at.get(&(*tx, *ty)) {
                Some(&t) => self.tiles[t] = codes,
                None => {
                    self.at.insert((*tx, *ty), self.tiles.len());
                    self.tiles.push(codes);
                    self.coords.push((*tx, *ty));
                }
            }
        }
    }

    /// Side of one cell, metres.
    pub fn cell_size_m(&self) -> f64 {
        self.cell_size_m
    }

    /// The cell holding world point (x, y), as [`OccupancyGrid::cell_of`].
    pub fn cell_of(&self, x_m: f64, y_m: f64) -> CellIndex {
        CellIndex::new(
            (x_m * self.inv_cell).floor() as i32,
            (y_m * self.inv_cell).floor() as i32,
        )
    }

    /// Calls `f` with every cell off the prior and its class: the cells
    /// and classes [`OccupancyGrid::for_each_known`] and
    /// [`OccupancyGrid::classify_units`] give for the mirrored grid, in no
    /// particular order.
    pub fn for_each_known<F: FnMut(CellIndex, Occupancy)>(&self, mut f: F) {
        for (codes, &(tx, ty)) in self.tiles.iter().zip(&self.coords) {
            let (base_x, base_y) = (tx << TILE_SHIFT, ty << TILE_SHIFT);
            for (b, &byte) in codes.iter().enumerate() {
                if byte == 0 {
                    continue;
                }
                for k in 0..4 {
                    let class = match (byte >> (2 * k)) & 3 {
                        CODE_PRIOR => continue,
                        CODE_FREE => Occupancy::Free,
                        CODE_OCCUPIED => Occupancy::Occupied,
                        _ => Occupancy::Unknown,
                    };
                    let i = b * 4 + k;
                    f(
                        CellIndex::new(
                            base_x + (i & (TILE_SIDE - 1)) as i32,
                            base_y + (i >> TILE_SHIFT) as i32,
                        ),
                        class,
                    );
                }
            }
        }
    }

    /// The tight rectangle around every cell off the prior, as
    /// [`OccupancyGrid::bounds`] gives it for the mirrored grid.
    pub fn bounds(&self) -> Option<CellRect> {
        let mut r: Option<CellRect> = None;
        for (codes, &(tx, ty)) in self.tiles.iter().zip(&self.coords) {
            // Rows and columns of the tile with a known cell, a bit each
            // (a tile is 64 cells a side).
            let (mut rows, mut cols) = (0u64, 0u64);
            for (b, &byte) in codes.iter().enumerate() {
                if byte == 0 {
                    continue;
                }
                let i = b * 4;
                rows |= 1u64 << (i >> TILE_SHIFT);
                for k in 0..4 {
                    if (byte >> (2 * k)) & 3 != CODE_PRIOR {
                        cols |= 1u64 << ((i + k) & (TILE_SIDE - 1));
                    }
                }
            }
            if rows == 0 {
                continue;
            }
            let (base_x, base_y) = (tx << TILE_SHIFT, ty << TILE_SHIFT);
            let one = CellRect {
                min: CellIndex::new(
                    base_x + cols.trailing_zeros() as i32,
                    base_y + rows.trailing_zeros() as i32,
                ),
                max: CellIndex::new(
                    base_x + TILE_MASK - cols.leading_zeros() as i32,
                    base_y + TILE_MASK - rows.leading_zeros() as i32,
                ),
            };
            r = Some(match r {
                Some(b) => b.union(&one),
                None => one,
            });
        }
        r
    }

    /// Number of tiles held.
    pub fn tile_count(&self) -> usize {
        self.tiles.len()
    }

    /// Bytes held for the codes (not counting the tile map).
    pub fn memory_bytes(&self) -> usize {
        self.tiles.capacity() * CLASS_TILE_BYTES
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn untouched_cells_are_unknown_and_cost_no_memory() {
        let g = OccupancyGrid::new(&GridParams::default());
        assert_eq!(g.occupancy(CellIndex::new(-5, 7)), Occupancy::Unknown);
        assert_eq!(g.probability(CellIndex::new(100, -100)), 0.5);
        assert_eq!(g.tile_count(), 0);
        assert_eq!(g.bounds(), None);
    }

    #[test]
    fn updates_clamp_at_the_configured_bounds_and_can_come_back() {
        let mut g = OccupancyGrid::new(&GridParams::default());
        let c = CellIndex::new(3, -2);
        for _ in 0..100 {
            g.add_log_odds(c, 1.0);
        }
        assert!((g.log_odds(c) - 4.0).abs() < 1e-3);
        assert_eq!(g.occupancy(c), Occupancy::Occupied);
        for _ in 0..5 {
            g.add_log_odds(c, -1.0);
        }
        // Clamped at +4, five misses make it -1 (p 0.27): no longer occupied.
        assert!((g.log_odds(c) + 1.0).abs() < 1e-3);
        assert_eq!(g.occupancy(c), Occupancy::Unknown);
        g.add_log_odds(c, -1.0);
        assert_eq!(g.occupancy(c), Occupancy::Free);
    }

    #[test]
    fn grid_grows_in_every_direction_and_keeps_old_cells() {
        let mut g = OccupancyGrid::new(&GridParams::default());
        let cells = [
            CellIndex::new(0, 0),
            CellIndex::new(-1, -1),
            CellIndex::new(5000, 3),
            CellIndex::new(-4000, -7000),
            CellIndex::new(63, 64),
        ];
        for (i, c) in cells.iter().enumerate() {
            g.add_units(*c, (i as i16 + 1) * 100);
        }
        for (i, c) in cells.iter().enumerate() {
            assert_eq!(g.units(*c), (i as i16 + 1) * 100, "cell {c:?}");
        }
        let b = g.bounds().expect("bounds");
        assert_eq!(b.min, CellIndex::new(-4000, -7000));
        assert_eq!(b.max, CellIndex::new(5000, 64));
        assert_eq!(g.tile_count(), 5);
    }

    #[test]
    fn a_building_of_100_m_square_fits_in_tens_of_mib() {
        let mut g = OccupancyGrid::new(&GridParams::default());
        // Touch one cell in every tile of a 100 m × 100 m area (2000 cells).
        for iy in (-1000..1000).step_by(TILE_SIDE) {
            for ix in (-1000..1000).step_by(TILE_SIDE) {
                g.add_units(CellIndex::new(ix, iy), 1);
            }
        }
        let mib = g.memory_bytes() as f64 / (1024.0 * 1024.0);
        assert!(mib < 12.0, "{mib:.1} MiB for one map");
        assert!(mib > 7.0, "{mib:.1} MiB is less than the cells need");
    }

    /// Every known cell with its units, in order.
    fn known(g: &OccupancyGrid) -> Vec<(CellIndex, i16)> {
        let mut v = Vec::new();
        g.for_each_known(|c, u| v.push((c, u)));
        v.sort();
        v
    }

    #[test]
    fn a_mirror_fed_the_deltas_equals_the_grid() {
        let mut g = OccupancyGrid::new(&GridParams::default());
        let mut mirror = OccupancyGrid::new(g.params());
        for round in 0..4i32 {
            for k in 0..300i32 {
                let c = CellIndex::new((k * 37 + round * 11) % 400 - 200, (k * 53) % 300 - 150);
                g.add_units(c, if k % 3 == 0 { -200 } else { 150 });
            }
            let d = g.take_changes();
            assert!(!d.is_empty());
            mirror.apply(&d);
            assert_eq!(known(&mirror), known(&g), "after round {round}");
            assert!(g.take_changes().is_empty(), "nothing written since");
        }
        // Only what was written travels.
        g.add_units(CellIndex::new(1000, 1000), 5);
        assert_eq!(g.take_changes().len(), 1);
        assert!(
            mirror.take_changes().is_empty(),
            "a mirror keeps no change list"
        );
    }

    #[test]
    fn deltas_folded_together_apply_as_both_in_order_and_keep_one_copy_a_tile() {
        let mut g = OccupancyGrid::new(&GridParams::default());
        let mut mirror = OccupancyGrid::new(g.params());
        g.add_units(CellIndex::new(0, 0), 100);
        g.add_units(CellIndex::new(500, 0), 100);
        let mut held = g.take_changes();
        // The same tile again, and a new one.
        g.add_units(CellIndex::new(1, 0), -70);
        g.add_units(CellIndex::new(0, 0), -300);
        g.add_units(CellIndex::new(-500, 0), 9);
        held.absorb(g.take_changes());
        assert_eq!(held.len(), 3, "one copy of each tile");
        mirror.apply(&held);
        assert_eq!(known(&mirror), known(&g));
    }

    #[test]
    fn nats_to_units_rounds_and_saturates_as_round_then_clamp() {
        let reference = |nats: f64| {
            let u = (nats * UNITS_PER_NAT).round();
            if u.is_nan() {
                0
            } else {
                u.clamp(f64::from(i16::MIN), f64::from(i16::MAX)) as i16
            }
        };
        let mut cases = vec![0.0, -0.0, f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 1e300];
        for k in -70_000i32..70_000 {
            let u = f64::from(k) * 0.5;
            for v in [u, u + 1e-9, u - 1e-9, u + 1e-12, u - 1e-12] {
                cases.push(v / UNITS_PER_NAT);
            }
        }
        for i in 0..20_000 {
            cases.push((f64::from(i) * 0.618_033_988_75).sin() * 40.0);
        }
        for nats in cases {
            assert_eq!(nats_to_units(nats), reference(nats), "{nats:e}");
        }
    }

    #[test]
    fn writes_beyond_the_extent_are_refused_counted_and_allocate_nothing() {
        let params = GridParams {
            max_extent_m: 100.0,
            ..GridParams::default()
        };
        let mut g = OccupancyGrid::new(&params);
        let origin = CellIndex::new(0, 0);
        g.add_units(origin, 100);
        let before = g.memory_bytes();
        // 1e5 m and 1e20 m away (the cast saturates at i32::MAX), on both
        // axes: what a corrupt pose in a log asks for.
        for (x, y) in [
            (1e5, 1e5),
            (-1e5, 3.0),
            (1e20, -1e20),
            (3.0, 101.0 + 64.0 * 0.05),
        ] {
            let c = g.cell_of(x, y);
            assert!(!g.in_extent(c), "{x} {y}");
            g.add_units(c, 100);
            g.add_units_run(&[(c, 50), (CellIndex::new(c.ix, c.iy), 50)]);
            let (t, tile) = g.tile_mut(c.ix >> TILE_SHIFT, c.iy >> TILE_SHIFT);
            assert_eq!(t, SINK);
            assert!(
                tile.iter().all(|&v| v == 0),
                "the scratch tile comes zeroed"
            );
            tile[0] = 7;
            let mut w = GridWriter::new(&mut g);
            w.add(c, 100);
            assert_eq!(w.get(c), 0);
            assert_eq!(g.units(c), 0);
        }
        assert_eq!(g.tile_count(), 1);
        assert_eq!(
            g.memory_bytes(),
            before,
            "nothing allocated beyond the extent"
        );
        // 4 points × (a cell, a run in one tile, a tile slice, a writer).
        assert_eq!(g.refused_writes(), 4 * 4);
        assert_eq!(g.units(origin), 100);
        assert_eq!(
            g.bounds(),
            Some(CellRect {
                min: origin,
                max: origin
            })
        );
        // The edge of the extent still maps (whole tiles: a little beyond).
        for (x, y) in [(99.99, -99.99), (-100.0, 100.0)] {
            let c = g.cell_of(x, y);
            assert!(g.in_extent(c), "{x} {y}");
            g.add_units(c, 10);
            assert_eq!(g.units(c), 10);
        }
        let r = g.extent_cells();
        assert!(r.min.ix <= -2000 && r.max.ix >= 1999 && r.width() <= 4000 + 2 * TILE_SIDE);
    }

    #[test]
    fn within_reach_grows_the_extent_by_the_reach() {
        let g = OccupancyGrid::new(&GridParams {
            max_extent_m: 100.0,
            ..GridParams::default()
        });
        let edge = f64::from(g.extent_cells().max.ix + 1) * 0.05;
        assert!(g.within_reach(0.0, 0.0, 0.0));
        assert!(g.within_reach(edge + 79.0, -3.0, 80.0));
        assert!(!g.within_reach(edge + 81.0, -3.0, 80.0));
        assert!(!g.within_reach(1e9, 1e9, 80.0));
        assert!(!g.within_reach(f64::NAN, 0.0, 80.0));
        assert!(!g.within_reach(0.0, f64::INFINITY, 80.0));
    }

    #[test]
    fn the_tile_index_never_grows_past_the_extent() {
        let mut g = OccupancyGrid::new(&GridParams::default());
        // Corners of the default extent, then far beyond them.
        let e = DEFAULT_MAX_EXTENT_M - 0.01;
        for (x, y) in [(-e, -e), (e, e), (5e5, 5e5), (-5e5, -5e5)] {
            g.add_log_odds(g.cell_of(x, y), 1.0);
        }
        let tiles_per_axis = (2.0 * DEFAULT_MAX_EXTENT_M / 0.05 / TILE_SIDE as f64).ceil() + 2.0;
        // The index over the whole extent, and the arena's first reserve.
        let most = tiles_per_axis * tiles_per_axis * 4.0 + 16.0 * (TILE_CELLS * 2) as f64;
        assert!(
            (g.memory_bytes() as f64) <= most,
            "{} bytes for two tiles",
            g.memory_bytes()
        );
        assert_eq!(g.refused_writes(), 2);
    }

    #[test]
    fn bad_extents_are_repaired() {
        for (asked, cell, got) in [
            (f64::NAN, 0.05, DEFAULT_MAX_EXTENT_M),
            (-3.0, 0.05, DEFAULT_MAX_EXTENT_M),
            (1e300, 0.05, MAX_EXTENT_LIMIT_M),
            (1e6, 1e-6, f64::from(1u32 << 29) * 1e-6),
        ] {
            let g = OccupancyGrid::new(&GridParams {
                max_extent_m: asked,
                cell_size_m: cell,
                ..GridParams::default()
            });
            assert_eq!(g.params().max_extent_m, got, "{asked}");
        }
    }

    #[test]
    fn cell_of_and_center_agree_for_negative_coordinates() {
        let g = OccupancyGrid::new(&GridParams::default());
        let c = g.cell_of(-0.01, -0.051);
        assert_eq!(c, CellIndex::new(-1, -2));
        let (x, y) = g.cell_center(c);
        assert!((x + 0.025).abs() < 1e-12 && (y + 0.075).abs() < 1e-12);
    }
}
