//! The navigation grid: the fused map m_f as the planner sees it.
//!
//! Owns one dense window over the known part of m_f, cell for cell (the
//! map's own 0.05 m cells: an 0.8 m door leaves the 0.41 m robot only
//! 0.39 m of room, eight cells, and coarser cells would close it), with
//! each cell's class (free, occupied, unknown under the map's thresholds)
//! and its clearance: the Euclidean distance from its centre to the nearest
//! occupied cell's centre (an exact distance transform). A cell is
//! traversable when it is free and its clearance is at least the robot's
//! radius: the configuration space of a round robot. It must never change
//! the map, read a clock or do I/O; it is rebuilt by the planning worker
//! from its own class-only mirror of m_f ([`ClassGrid`]; never on the
//! mapping or control thread).

use crate::mapping::grid::{CellIndex, CellRect, ClassGrid, Occupancy, OccupancyGrid};

/// Cell classes (as [`NavGrid::class`] gives them: the grid holds one bit
/// a cell, whether free, an occupied cell being one at no distance from an
/// occupied cell).
pub const UNKNOWN: u8 = 0;
pub const FREE: u8 = 1;
pub const OCCUPIED: u8 = 2;

/// The most cells a navigation grid may have (a 400 m × 400 m floor at
/// 0.05 m): a larger map is planned on its part around the robot.
pub const MAX_CELLS: usize = 64_000_000;

/// Unknown cells added round the known part, so every known cell has all
/// its neighbours inside the window.
const BORDER: i32 = 2;

/// What a navigation grid is built from: a map's cells off the prior, with
/// their classes. The log-odds grid itself, or the planning worker's
/// class-only mirror of it ([`ClassGrid`]), which gives the same.
pub trait KnownCells {
    fn cell_size_m(&self) -> f64;
    fn cell_of(&self, x_m: f64, y_m: f64) -> CellIndex;
    /// The tight rectangle around every cell off the prior.
    fn bounds(&self) -> Option<CellRect>;
    /// Every cell off the prior with its class, in any order.
    fn for_each_class<F: FnMut(CellIndex, Occupancy)>(&self, f: F);
}

impl KnownCells for OccupancyGrid {
    fn cell_size_m(&self) -> f64 {
        OccupancyGrid::cell_size_m(self)
    }

    fn cell_of(&self, x_m: f64, y_m: f64) -> CellIndex {
        OccupancyGrid::cell_of(self, x_m, y_m)
    }

    fn bounds(&self) -> Option<CellRect> {
        OccupancyGrid::bounds(self)
    }

    fn for_each_class<F: FnMut(CellIndex, Occupancy)>(&self, mut f: F) {
        self.for_each_known(|cell, units| f(cell, self.classify_units(units)));
    }
}

impl KnownCells for ClassGrid {
    fn cell_size_m(&self) -> f64 {
        ClassGrid::cell_size_m(self)
    }

    fn cell_of(&self, x_m: f64, y_m: f64) -> CellIndex {
        ClassGrid::cell_of(self, x_m, y_m)
    }

    fn bounds(&self) -> Option<CellRect> {
        ClassGrid::bounds(self)
    }

    fn for_each_class<F: FnMut(CellIndex, Occupancy)>(&self, f: F) {
        self.for_each_known(f);
    }
}

/// A dense window over m_f.
#[derive(Clone, Debug, PartialEq)]
pub struct NavGrid {
    cell_m: f64,
    /// Map cell index of the window's first cell.
    ix0: i32,
    iy0: i32,
    w: usize,
    h: usize,
    /// One bit a cell, set for a free cell (cell i at bit i % 64 of word
    /// i / 64). A cell is occupied when its `sq` is 0 (only an occupied
    /// cell is at no distance from one), unknown when neither.
    free: Vec<u64>,
    /// Squared distance, in cells, from the cell's centre to the nearest
    /// occupied cell's centre: an exact integer below [`FAR`], two bytes a
    /// cell, from which the clearance in metres is one square root
    /// ([`clearance_of`]).
    sq: Vec<u16>,
}

/// The eight steps to a neighbour, in the order they are tried: column and
/// row offsets and the length in cells (1 or √2).
pub const STEPS8: [(i64, i64, f64); 8] = [
    (1, 0, 1.0),
    (-1, 0, 1.0),
    (0, 1, 1.0),
    (0, -1, 1.0),
    (1, 1, std::f64::consts::SQRT_2),
    (1, -1, std::f64::consts::SQRT_2),
    (-1, 1, std::f64::consts::SQRT_2),
    (-1, -1, std::f64::consts::SQRT_2),
];

/// The squared distance of a cell with nothing occupied nearer than 255
/// cells (12.75 m at 0.05 m): such a cell is "infinitely" clear. Nothing
/// the planner asks needs more (the robot's radius is a few cells and the
/// soft band's price has died out within a few metres), and two bytes a
/// cell instead of four is 8 MB on a 100 m × 100 m floor.
pub const FAR: u32 = u16::MAX as u32;

/// Metres from a centre to an occupied centre `sq` squared cells away, as
/// the grid reports it (rounded to `f32`; infinite for [`FAR`] and above).
#[inline]
pub fn clearance_of(sq: u32, cell_m: f64) -> f32 {
    if sq >= FAR {
        f32::INFINITY
    } else {
        (f64::from(sq).sqrt() * cell_m) as f32
    }
}

impl NavGrid {
    /// The window over everything `map` knows, or `None` when it knows
    /// nothing yet. When the known part is larger than [`MAX_CELLS`], the
    /// window is cut to a square of that many cells centred on `around`
    /// (the robot's position, metres).
    pub fn from_map<M: KnownCells>(map: &M, around: (f64, f64)) -> Option<NavGrid> {
        let b = map.bounds()?;
        let cell_m = map.cell_size_m();
        let (mut x0, mut y0) = (b.min.ix - BORDER, b.min.iy - BORDER);
        let (mut x1, mut y1) = (b.max.ix + BORDER, b.max.iy + BORDER);
        let side = (MAX_CELLS as f64).sqrt() as i64;
        let c = map.cell_of(around.0, around.1);
        let cut = |lo: &mut i32, hi: &mut i32, at: i32| {
            if i64::from(*hi) - i64::from(*lo) + 1 > side {
                let half = (side / 2) as i32;
                *lo = (*lo).max(at.saturating_sub(half));
                *hi = (*hi).min(at.saturating_add(half));
            }
        };
        cut(&mut x0, &mut x1, c.ix);
        cut(&mut y0, &mut y1, c.iy);
        if x1 < x0 || y1 < y0 {
            return None;
        }
        let w = (i64::from(x1) - i64::from(x0) + 1) as usize;
        let h = (i64::from(y1) - i64::from(y0) + 1) as usize;
        // The classes go straight into the two grids: occupied cells are
        // the distance transform's sources, free ones set their bit.
        let mut sq = vec![FAR as u16; w * h];
        let mut free = vec![0u64; (w * h).div_ceil(64)];
        map.for_each_class(|cell, occupancy| {
            let (dx, dy) = (
                i64::from(cell.ix) - i64::from(x0),
                i64::from(cell.iy) - i64::from(y0),
            );
            if dx < 0 || dy < 0 || dx as usize >= w || dy as usize >= h {
                return;
            }
            let i = dy as usize * w + dx as usize;
            match occupancy {
                Occupancy::Free => free[i / 64] |= 1 << (i % 64),
                Occupancy::Occupied => sq[i] = 0,
                Occupancy::Unknown => {}
            }
        });
        distance_transform(&mut sq, w, h);
        Some(NavGrid {
            cell_m,
            ix0: x0,
            iy0: y0,
            w,
            h,
            free,
            sq,
        })
    }

    /// A grid from classes given row by row (`rows[0]` is the lowest y),
    /// `.` free, `#` occupied, anything else unknown, with cell (0, 0) of
    /// the map at the first character of the first row. For tests.
    pub fn from_rows(rows: &[&str], cell_m: f64) -> NavGrid {
        let h = rows.len();
        let w = rows.iter().map(|r| r.len()).max().unwrap_or(0);
        let mut class = vec![UNKNOWN; w * h];
        for (y, r) in rows.iter().enumerate() {
            for (x, ch) in r.bytes().enumerate() {
                class[y * w + x] = match ch {
                    b'.' => FREE,
                    b'#' => OCCUPIED,
                    _ => UNKNOWN,
                };
            }
        }
        NavGrid::from_classes(class, w, h, cell_m)
    }

    /// A grid of `w` × `h` cells from their classes (row by row, the
    /// lowest y first; missing cells and values other than [`FREE`] and
    /// [`OCCUPIED`] are unknown), with cell (0, 0) of the map at its first
    /// cell.
    pub fn from_classes(class: Vec<u8>, w: usize, h: usize, cell_m: f64) -> NavGrid {
        let n = w * h;
        let mut sq = vec![FAR as u16; n];
        let mut free = vec![0u64; n.div_ceil(64)];
        for (i, &c) in class.iter().take(n).enumerate() {
            match c {
                FREE => free[i / 64] |= 1 << (i % 64),
                OCCUPIED => sq[i] = 0,
                _ => {}
            }
        }
        distance_transform(&mut sq, w, h);
        NavGrid {
            cell_m,
            ix0: 0,
            iy0: 0,
            w,
            h,
            free,
            sq,
        }
    }

    pub fn cell_m(&self) -> f64 {
        self.cell_m
    }

    pub fn width(&self) -> usize {
        self.w
    }

    pub fn height(&self) -> usize {
        self.h
    }

    /// Cells in the window.
    pub fn len(&self) -> usize {
        self.sq.len()
    }

    pub fn is_empty(&self) -> bool {
        self.sq.is_empty()
    }

    /// The window index of the cell holding map point (x, y), if inside.
    pub fn index_of(&self, x_m: f64, y_m: f64) -> Option<usize> {
        if !(x_m.is_finite() && y_m.is_finite()) {
            return None;
        }
        let ix = (x_m / self.cell_m).floor() - f64::from(self.ix0);
        let iy = (y_m / self.cell_m).floor() - f64::from(self.iy0);
        if ix < 0.0 || iy < 0.0 || ix >= self.w as f64 || iy >= self.h as f64 {
            return None;
        }
        Some(iy as usize * self.w + ix as usize)
    }

    /// The map point at the centre of window cell `i`.
    pub fn centre(&self, i: usize) -> (f64, f64) {
        let (x, y) = (i % self.w, i / self.w);
        (
            (f64::from(self.ix0) + x as f64 + 0.5) * self.cell_m,
            (f64::from(self.iy0) + y as f64 + 0.5) * self.cell_m,
        )
    }

    /// The map cell of window cell `i`.
    pub fn map_cell(&self, i: usize) -> CellIndex {
        CellIndex::new(
            self.ix0 + (i % self.w) as i32,
            self.iy0 + (i / self.w) as i32,
        )
    }

    /// Column and row of window cell `i`.
    pub fn xy(&self, i: usize) -> (usize, usize) {
        (i % self.w, i / self.w)
    }

    /// Cell `i`'s class ([`UNKNOWN`] outside the window).
    pub fn class(&self, i: usize) -> u8 {
        match self.sq.get(i) {
            None => UNKNOWN,
            Some(0) => OCCUPIED,
            Some(_) if self.is_free(i) => FREE,
            Some(_) => UNKNOWN,
        }
    }

    /// Whether cell `i` is free (false outside the window): `class(i) ==
    /// FREE`, one bit read.
    #[inline]
    pub fn is_free(&self, i: usize) -> bool {
        self.free
            .get(i / 64)
            .is_some_and(|word| word & (1 << (i % 64)) != 0)
    }

    /// Metres from cell `i`'s centre to the nearest occupied cell's centre.
    pub fn clearance_m(&self, i: usize) -> f64 {
        self.sq
            .get(i)
            .map_or(0.0, |&k| f64::from(clearance_of(u32::from(k), self.cell_m)))
    }

    /// Cell `i`'s squared distance in cells to the nearest occupied cell
    /// ([`FAR`] when none; 0 outside the window).
    pub fn clearance_sq(&self, i: usize) -> u32 {
        self.sq.get(i).copied().map_or(0, u32::from)
    }

    /// The least squared cell distance whose clearance is at least
    /// `radius_m`: a free cell is traversable exactly when its
    /// [`NavGrid::clearance_sq`] is at least this (the clearance grows with
    /// the squared distance, so one comparison of integers replaces a
    /// square root). `u64::MAX` when no cell can be (a NaN radius).
    pub fn traversable_sq(&self, radius_m: f64) -> u64 {
        if radius_m.is_nan() {
            return u64::MAX;
        }
        let reaches = |k: u32| f64::from(clearance_of(k, self.cell_m)) >= radius_m;
        let guess = (radius_m / self.cell_m).max(0.0).powi(2);
        let mut k = if guess >= f64::from(FAR) {
            FAR
        } else {
            guess as u32
        };
        while k > 0 && reaches(k - 1) {
            k -= 1;
        }
        while !reaches(k) {
            k += 1;
        }
        u64::from(k)
    }

    /// Free, and at least `radius_m` from everything occupied.
    pub fn traversable(&self, i: usize, radius_m: f64) -> bool {
        self.is_free(i) && self.clearance_m(i) >= radius_m
    }

    /// The 4-neighbours of cell `i` inside the window.
    pub fn neighbours4(&self, i: usize) -> impl Iterator<Item = usize> {
        let (x, y) = self.xy(i);
        let (w, h) = (self.w, self.h);
        [
            (x + 1 < w).then(|| i + 1),
            (x > 0).then(|| i - 1),
            (y + 1 < h).then(|| i + w),
            (y > 0).then(|| i - w),
        ]
        .into_iter()
        .flatten()
    }

    /// The 8-neighbours of cell `i` inside the window, with their step
    /// lengths in cells (1 or √2).
    pub fn neighbours8(&self, i: usize) -> impl Iterator<Item = (usize, f64)> {
        let (x, y) = self.xy(i);
        let (w, h) = (self.w as i64, self.h as i64);
        let (x, y) = (x as i64, y as i64);
        STEPS8.into_iter().filter_map(move |(dx, dy, l)| {
            let (nx, ny) = (x + dx, y + dy);
            (nx >= 0 && ny >= 0 && nx < w && ny < h).then_some(((ny * w + nx) as usize, l))
        })
    }

    /// The traversable cell nearest to map point (x, y) within `reach_m`
    /// (the point's own cell first), searching outwards ring by ring.
    pub fn nearest_traversable(
        &self,
        x_m: f64,
        y_m: f64,
        radius_m: f64,
        reach_m: f64,
    ) -> Option<usize> {
        self.nearest_where(x_m, y_m, reach_m, |i| self.traversable(i, radius_m))
    }

    /// The cell nearest to map point (x, y) within `reach_m` for which
    /// `keep` holds, searching outwards ring by ring.
    pub fn nearest_where(
        &self,
        x_m: f64,
        y_m: f64,
        reach_m: f64,
        keep: impl Fn(usize) -> bool,
    ) -> Option<usize> {
        let (cx, cy) = (
            (x_m / self.cell_m).floor() as i64 - i64::from(self.ix0),
            (y_m / self.cell_m).floor() as i64 - i64::from(self.iy0),
        );
        let rings = (reach_m / self.cell_m).ceil().max(0.0) as i64;
        let mut best: Option<(f64, usize)> = None;
        for k in 0..=rings {
            for dy in -k..=k {
                for dx in -k..=k {
                    if dx.abs() != k && dy.abs() != k {
                        continue;
                    }
                    let (x, y) = (cx + dx, cy + dy);
                    if x < 0 || y < 0 || x >= self.w as i64 || y >= self.h as i64 {
                        continue;
                    }
                    let i = y as usize * self.w + x as usize;
                    if !keep(i) {
                        continue;
                    }
                    let (px, py) = self.centre(i);
                    let d = (px - x_m).hypot(py - y_m);
                    if d <= reach_m && best.is_none_or(|(b, _)| d < b) {
                        best = Some((d, i));
                    }
                }
            }
            // A ring further out cannot hold anything nearer than what an
            // inner ring found, once past one cell diagonal.
            if best.is_some_and(|(b, _)| b < (k as f64 - 1.0) * self.cell_m) {
                break;
            }
        }
        best.map(|(_, i)| i)
    }
}

/// Squared clearance of every cell, in cells, in place of `g` (0 at the
/// occupied cells, [`FAR`] elsewhere): the exact Euclidean distance
/// transform of the occupied cells (Felzenszwalb and Huttenlocher's lower
/// envelope of parabolas, by columns then by rows), saturated at [`FAR`].
/// Squared distances between cell centres are integers, exact in `f64`;
/// saturating the columns' pass loses nothing below the cap (a result
/// under it comes from column values under it), so the transform works in
/// the grid's own two bytes a cell and needs no other full-size buffer.
fn distance_transform(g: &mut [u16], w: usize, h: usize) {
    const INF: f64 = 1e20;
    let far = FAR as u16;
    let n = w.max(h);
    let mut f = vec![0.0f64; n];
    let mut d = vec![0.0f64; n];
    let mut v = vec![0usize; n];
    let mut z = vec![0.0f64; n + 1];
    let to_f = |k: u16| if k == far { INF } else { f64::from(k) };
    let to_k = |x: f64| {
        if x >= f64::from(far) {
            far
        } else {
            x as u16
        }
    };
    // Columns.
    for x in 0..w {
        for y in 0..h {
            f[y] = to_f(g[y * w + x]);
        }
        dt_1d(&f[..h], &mut d[..h], &mut v, &mut z);
        for y in 0..h {
            g[y * w + x] = to_k(d[y]);
        }
    }
    // Rows.
    for y in 0..h {
        for (fx, &k) in f[..w].iter_mut().zip(&g[y * w..y * w + w]) {
            *fx = to_f(k);
        }
        dt_1d(&f[..w], &mut d[..w], &mut v, &mut z);
        for (k, &dx) in g[y * w..y * w + w].iter_mut().zip(&d[..w]) {
            *k = to_k(dx);
        }
    }
}

/// One dimension of the squared distance transform: `d[q]` is the minimum
/// over p of (q − p)² + f[p].
fn dt_1d(f: &[f64], d: &mut [f64], v: &mut [usize], z: &mut [f64]) {
    let n = f.len();
    if n == 0 {
        return;
    }
    const INF: f64 = 1e20;
    // Cells with no occupied cell in reach stay "infinitely" far; the
    // envelope is built only from finite parabolas.
    let mut k: isize = -1;
    for q in 0..n {
        if f[q] >= INF * 0.5 {
            continue;
        }
        loop {
            if k < 0 {
                k = 0;
                v[0] = q;
                z[0] = -INF;
                z[1] = INF;
                break;
            }
            let p = v[k as usize];
            let s =
                ((f[q] + (q * q) as f64) - (f[p] + (p * p) as f64)) / (2.0 * (q as f64 - p as f64));
            if s <= z[k as usize] {
                k -= 1;
                continue;
            }
            k += 1;
            v[k as usize] = q;
            z[k as usize] = s;
            z[k as usize + 1] = INF;
            break;
        }
    }
    if k < 0 {
        d.iter_mut().for_each(|x| *x = INF);
        return;
    }
    let mut j = 0usize;
    for (q, dq) in d.iter_mut().enumerate() {
        while z[j + 1] < q as f64 {
            j += 1;
        }
        let p = v[j];
        let dx = q as f64 - p as f64;
        *dq = dx * dx + f[p];
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mapping::grid::GridParams;

    #[test]
    fn clearance_is_the_euclidean_distance_to_the_nearest_occupied_cell() {
        let g = NavGrid::from_rows(&["#.....", "......", "......", ".....#"], 0.1);
        // Cell (3, 1): to (0, 0) is √10, to (5, 3) is √8 cells.
        let i = g.index_of(0.35, 0.15).expect("inside");
        assert!((g.clearance_m(i) - 8f64.sqrt() * 0.1).abs() < 1e-6);
        let o = g.index_of(0.05, 0.05).expect("inside");
        assert_eq!(g.clearance_m(o), 0.0);
        // Brute force over every cell.
        for i in 0..g.len() {
            let (x, y) = g.xy(i);
            let want = [(0usize, 0usize), (5, 3)]
                .iter()
                .map(|&(ox, oy)| ((x as f64 - ox as f64).hypot(y as f64 - oy as f64)) * 0.1)
                .fold(f64::INFINITY, f64::min);
            assert!((g.clearance_m(i) - want).abs() < 1e-6, "cell {x},{y}");
        }
    }

    #[test]
    fn clearance_is_exact_to_255_cells_and_infinite_beyond() {
        // One occupied cell at the west end of a 300-cell row, and one row
        // above it free: the cells straight east and one row up.
        let row: String = std::iter::once('#')
            .chain(std::iter::repeat_n('.', 299))
            .collect();
        let up = ".".repeat(300);
        let g = NavGrid::from_rows(&[row.as_str(), up.as_str()], 0.05);
        assert_eq!(g.clearance_sq(254), 254 * 254);
        assert_eq!(g.clearance_sq(255), 255 * 255);
        assert!((g.clearance_m(255) - 12.75).abs() < 1e-5);
        // 255 cells east and one up: 255² + 1, still under the cap.
        assert_eq!(g.clearance_sq(300 + 255), 255 * 255 + 1);
        assert!(g.clearance_m(256).is_infinite());
        assert!(g.clearance_m(299).is_infinite());
        assert!(g.traversable(299, 0.2));
    }

    #[test]
    fn each_cell_keeps_its_class_from_one_bit_and_its_clearance() {
        // Rows of every class next to each other, on and off the 64-cell
        // words of the free bits.
        let rows: Vec<String> = (0..5)
            .map(|r| {
                (0..133)
                    .map(|c| ['.', '#', '?'][(c * 7 + r * 3) % 3])
                    .collect()
            })
            .collect();
        let rows: Vec<&str> = rows.iter().map(String::as_str).collect();
        let g = NavGrid::from_rows(&rows, 0.05);
        for (y, r) in rows.iter().enumerate() {
            for (x, ch) in r.chars().enumerate() {
                let i = y * g.width() + x;
                let want = match ch {
                    '.' => FREE,
                    '#' => OCCUPIED,
                    _ => UNKNOWN,
                };
                assert_eq!(g.class(i), want, "{x},{y}");
                assert_eq!(g.is_free(i), want == FREE, "{x},{y}");
                assert_eq!(g.clearance_sq(i) == 0, want == OCCUPIED, "{x},{y}");
            }
        }
        assert_eq!(g.class(g.len()), UNKNOWN);
        assert!(!g.is_free(g.len() + 64));
    }

    #[test]
    fn nothing_occupied_is_infinitely_clear() {
        let g = NavGrid::from_rows(&["....", "...."], 0.05);
        assert!(g.clearance_m(3).is_infinite());
        assert!(g.traversable(3, 0.2));
    }

    #[test]
    fn an_0_8_m_door_is_traversable_for_the_robot_down_its_middle() {
        // A wall along y = 1 m with a 0.8 m door, 0.05 m cells.
        let mut map = OccupancyGrid::new(&GridParams::default());
        for ix in -40..40 {
            for iy in -20..20 {
                map.add_log_odds(CellIndex::new(ix, iy), -3.0);
            }
        }
        for ix in -40..40 {
            if !(-8..8).contains(&ix) {
                map.add_log_odds(CellIndex::new(ix, 0), 6.0);
            }
        }
        let g = NavGrid::from_map(&map, (0.0, 0.0)).expect("known");
        let door = g.index_of(0.0, 0.025).expect("door");
        assert!(g.traversable(door, 0.203), "{}", g.clearance_m(door));
        let jamb = g.index_of(-0.3, 0.025).expect("near the jamb");
        assert!(!g.traversable(jamb, 0.203));
        // Outside the known part: unknown, never traversable.
        assert!(g.index_of(0.0, 5.0).is_none_or(|i| !g.traversable(i, 0.2)));
        let near = g
            .nearest_traversable(-0.35, 0.025, 0.203, 0.5)
            .expect("the door's middle is near");
        let (x, _) = g.centre(near);
        assert!(x > -0.3 && x < 0.0, "between the jamb and the middle: {x}");
    }

    #[test]
    fn the_class_mirror_gives_the_navigation_grid_the_log_odds_mirror_gives() {
        // Random writes to a grid, its deltas applied to both kinds of
        // mirror after every round: the same window, classes and
        // clearances. With the default thresholds, and with a free one
        // above one half, where a cell at the prior would classify as free
        // but must stay unknown (it is not known at all).
        let odd = GridParams {
            free_threshold: 0.6,
            occupied_threshold: 0.9,
            ..GridParams::default()
        };
        for params in [GridParams::default(), odd] {
            let mut grid = OccupancyGrid::new(&params);
            let mut full = OccupancyGrid::new(&params);
            let mut classes = ClassGrid::new(&params);
            let mut state = 0x9e37_79b9_7f4a_7c15u64;
            let mut next = move || {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                state
            };
            let mut written = Vec::new();
            for round in 0..40 {
                for _ in 0..400 {
                    let r = next();
                    // A few tiles' worth of cells, either side of zero.
                    let c = CellIndex::new((r % 300) as i32 - 150, ((r >> 16) % 200) as i32 - 70);
                    let delta = match (r >> 32) % 4 {
                        0 => ((r >> 40) % 6000) as i16 - 3000,
                        1 => ((r >> 40) % 5) as i16 - 2,
                        // Back to the prior exactly.
                        2 => -grid.units(c),
                        _ => 700,
                    };
                    grid.add_units(c, delta);
                    written.push(c);
                }
                if round % 7 == 3 {
                    // Every cell written so far back to the prior: a grid
                    // that knows nothing again.
                    for &c in &written {
                        let u = grid.units(c);
                        grid.add_units(c, -u);
                    }
                }
                let d = grid.take_changes();
                full.apply(&d);
                classes.apply(&d);
                for around in [(0.0, 0.0), (-3.0, 2.0)] {
                    let want = NavGrid::from_map(&full, around);
                    assert_eq!(want.is_none(), round % 7 == 3, "round {round}");
                    let got = NavGrid::from_map(&classes, around);
                    // Not assert_eq!: a grid prints as megabytes.
                    assert!(got == want, "round {round}: the grids differ");
                }
                assert_eq!(classes.bounds(), full.bounds(), "round {round}");
            }
            assert!(classes.memory_bytes() * 4 <= full.memory_bytes());
        }
    }
}
