//! Shortest paths on the navigation grid: where the robot can go, and how.
//!
//! Owns one Dijkstra search from the robot's cell over traversable cells
//! (8-connected; a diagonal step only where both cells beside it are
//! traversable too, so a path never cuts a corner between two walls), with
//! a step cost that grows near obstacles (a soft band beyond the robot's
//! radius: paths keep to the middle of corridors and doors without closing
//! any door the robot fits through), and the paths it yields. One search
//! gives the cost of reaching every cell, which is what frontier selection
//! needs. It must never change the grid, read a clock or do I/O.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use super::navgrid::{clearance_of, NavGrid, FREE, OCCUPIED, STEPS8};

/// How steps are priced.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CostParams {
    /// Cells nearer than this to an obstacle are not traversable (the
    /// robot's radius: a lethal inflation of exactly the inscribed radius).
    pub radius_m: f64,
    /// A step next to the radius costs (1 + this) times its length...
    pub soft_weight: f64,
    /// ...falling off exponentially with this scale beyond the radius.
    pub soft_band_m: f64,
}

/// Side of the square tiles a search keeps its costs in, as a shift (16
/// cells): only tiles holding a traversable cell get storage, so a search
/// of a large floor of narrow corridors keeps costs for the corridors, not
/// for the blocks between them.
const TILE_SHIFT: usize = 4;
const TILE: usize = 1 << TILE_SHIFT;
const TILE_CELLS: usize = TILE * TILE;

/// The result of one search: cost of the cheapest path to every reached
/// cell (metres, weighted), and the way back: four and a half bytes a cell
/// of the tiles that hold a traversable cell (the start's tile too).
#[derive(Clone, Debug)]
pub struct Reach {
    pub start: usize,
    /// Width and height of the grid searched, cells.
    width: usize,
    height: usize,
    /// Tiles a row of the grid.
    tiles_w: usize,
    /// Per tile (row-major), 0 when it has no storage, else one more than
    /// its place in `cost` (in tiles).
    slot: Vec<u32>,
    /// Per cell of the stored tiles (tile after tile, each row-major).
    cost: Vec<f32>,
    /// Per stored cell, which of the eight [`STEPS8`] led into it: four
    /// bits a cell, stored cell e's in the low half of byte e / 2 for an
    /// even e, the high half for an odd one; [`NONE`] where none did.
    pred: Vec<u8>,
}

const NONE: u8 = 0xf;

/// Cell `e`'s way in (`e` a stored cell).
#[inline]
fn pred_of(pred: &[u8], e: usize) -> Option<u8> {
    pred.get(e / 2).map(|b| (b >> (4 * (e % 2))) & 0xf)
}

#[inline]
fn set_pred(pred: &mut [u8], e: usize, d: u8) {
    if let Some(b) = pred.get_mut(e / 2) {
        let shift = 4 * (e % 2);
        *b = (*b & !(0xf << shift)) | ((d & 0xf) << shift);
    }
}

impl Reach {
    /// An empty result over a `width` × `height` grid with storage for the
    /// tiles `keep` says (by tile index).
    fn with_tiles(start: usize, width: usize, height: usize, keep: &[bool]) -> Reach {
        let tiles_w = width.div_ceil(TILE);
        let mut slot = vec![0u32; keep.len()];
        let mut kept = 0usize;
        for (s, &k) in slot.iter_mut().zip(keep) {
            if k {
                kept += 1;
                *s = kept as u32;
            }
        }
        Reach {
            start,
            width,
            height,
            tiles_w,
            slot,
            cost: vec![f32::INFINITY; kept * TILE_CELLS],
            pred: vec![NONE | (NONE << 4); (kept * TILE_CELLS).div_ceil(2)],
        }
    }

    /// Where cell (x, y)'s cost is stored, if its tile has storage.
    #[inline]
    fn stored(&self, x: usize, y: usize) -> Option<usize> {
        let t = (y >> TILE_SHIFT) * self.tiles_w + (x >> TILE_SHIFT);
        let k = *self.slot.get(t)? as usize;
        (k > 0 && x < self.width)
            .then(|| (k - 1) * TILE_CELLS + ((y & (TILE - 1)) << TILE_SHIFT) + (x & (TILE - 1)))
    }

    /// Where cell `i`'s cost is stored.
    #[inline]
    fn stored_at(&self, i: usize) -> Option<usize> {
        if self.width == 0 || i >= self.width * self.height {
            return None;
        }
        self.stored(i % self.width, i / self.width)
    }

    /// The weighted cost of reaching cell `i`, if reached.
    pub fn cost(&self, i: usize) -> Option<f64> {
        self.stored_at(i)
            .and_then(|e| self.cost.get(e).copied())
            .filter(|c| c.is_finite())
            .map(f64::from)
    }

    pub fn reached(&self, i: usize) -> bool {
        self.cost(i).is_some()
    }

    /// Cells from the start to `goal` (both included), if reached.
    pub fn path_to(&self, goal: usize) -> Option<Vec<usize>> {
        if !self.reached(goal) {
            return None;
        }
        let mut out = vec![goal];
        let mut i = goal;
        let w = self.width as i64;
        let cells = self.width * self.height;
        while i != self.start {
            let p = pred_of(&self.pred, self.stored_at(i)?)?;
            let &(dx, dy, _) = STEPS8.get(usize::from(p))?;
            if out.len() > cells {
                return None;
            }
            i = usize::try_from(i as i64 - dx - dy * w).ok()?;
            out.push(i);
        }
        out.reverse();
        Some(out)
    }
}

/// Each cell's price per metre of step: (1 + `soft_weight` · e^(−beyond /
/// `soft_band_m`)) for a traversable cell `beyond` metres past the robot's
/// radius from the nearest obstacle, 1 elsewhere. The price depends on the
/// cell only through its squared clearance in cells, so it is tabled by
/// that (a few thousand entries where a full-size grid of prices would
/// take four bytes a cell), the same `f32` a direct computation gives.
struct Prices {
    /// Squared clearance at and above which a free cell is traversable.
    from_sq: u64,
    /// Prices for squared clearances `from_sq`, `from_sq + 1`, ….
    table: Vec<f32>,
    /// Past the table every price is exactly 1 (the band has died out).
    flat_after: bool,
    cell_m: f64,
    radius_m: f64,
    weight: f64,
    band_m: f64,
}

/// The most entries a price table holds (4 MB); past it prices are
/// computed one by one.
const MAX_TABLE: u64 = 1 << 20;

impl Prices {
    fn new(grid: &NavGrid, p: &CostParams) -> Prices {
        let mut prices = Prices {
            from_sq: grid.traversable_sq(p.radius_m),
            table: Vec::new(),
            flat_after: false,
            cell_m: grid.cell_m(),
            radius_m: p.radius_m,
            weight: p.soft_weight,
            band_m: p.soft_band_m.max(1e-3),
        };
        let mut k = prices.from_sq;
        while k < u64::from(u32::MAX) && k - prices.from_sq < MAX_TABLE {
            let price = prices.compute(k as u32);
            prices.table.push(price);
            // The soft term only falls with distance: once the sum rounds
            // to 1 it stays 1.
            if price == 1.0 && prices.weight >= 0.0 {
                prices.flat_after = true;
                break;
            }
            k += 1;
        }
        prices
    }

    fn compute(&self, sq: u32) -> f32 {
        let clear = f64::from(clearance_of(sq, self.cell_m));
        let beyond = (clear - self.radius_m).max(0.0);
        (1.0 + self.weight * (-beyond / self.band_m).exp()) as f32
    }

    /// The price of a cell with squared clearance `sq`, traversable or not.
    #[inline]
    fn at(&self, traversable: bool, sq: u32) -> f32 {
        if !traversable {
            return 1.0;
        }
        let k = u64::from(sq) - self.from_sq;
        match self.table.get(k as usize) {
            Some(&price) => price,
            None if self.flat_after => 1.0,
            None => self.compute(sq),
        }
    }
}

/// Dijkstra from `start` over the traversable cells of `grid`. A start that
/// is not traversable itself is still expanded (the caller picked it as the
/// nearest sensible cell), but only into traversable cells.
pub fn search(grid: &NavGrid, start: usize, p: &CostParams) -> Reach {
    dijkstra(grid, start, p, &[])
}

/// [`search`], stopped once every cell of `until` is settled: their costs
/// are final, those of cells not yet settled are not.
pub fn search_until(grid: &NavGrid, start: usize, p: &CostParams, until: &[usize]) -> Reach {
    dijkstra(grid, start, p, until)
}

fn dijkstra(grid: &NavGrid, start: usize, p: &CostParams, until: &[usize]) -> Reach {
    let n = grid.len();
    let (w, h) = (grid.width(), grid.height());
    if start >= n {
        return Reach::with_tiles(start, w, h, &[]);
    }
    let prices = Prices::new(grid, p);
    let cell = grid.cell_m();
    let ok = |i: usize| grid.is_free(i) && u64::from(grid.clearance_sq(i)) >= prices.from_sq;
    let price = |i: usize| prices.at(ok(i), grid.clearance_sq(i));
    // Storage for the tiles a search can reach: those holding a
    // traversable cell, and the start's.
    let tiles_w = w.div_ceil(TILE);
    let mut keep = vec![false; tiles_w * h.div_ceil(TILE)];
    for y in 0..h {
        let row = (y >> TILE_SHIFT) * tiles_w;
        for x in 0..w {
            let i = y * w + x;
            if ok(i) {
                keep[row + (x >> TILE_SHIFT)] = true;
            }
        }
    }
    let (sx, sy) = grid.xy(start);
    if let Some(k) = keep.get_mut((sy >> TILE_SHIFT) * tiles_w + (sx >> TILE_SHIFT)) {
        *k = true;
    }
    let mut reach = Reach::with_tiles(start, w, h, &keep);
    drop(keep);
    let mut waiting: Vec<usize> = until.iter().copied().filter(|&t| t < n).collect();
    waiting.sort_unstable();
    waiting.dedup();
    let stop_early = !waiting.is_empty();
    let mut heap = BinaryHeap::new();
    if let Some(e) = reach.stored(sx, sy) {
        reach.cost[e] = 0.0;
    }
    heap.push(Reverse((0u32, start as u32)));
    let (wi, hi) = (w as i64, h as i64);
    while let Some(Reverse((bits, i))) = heap.pop() {
        let i = i as usize;
        let c = f32::from_bits(bits);
        let (x, y) = grid.xy(i);
        if reach.stored(x, y).is_none_or(|e| c > reach.cost[e]) {
            continue;
        }
        if stop_early {
            if let Ok(k) = waiting.binary_search(&i) {
                waiting.remove(k);
                if waiting.is_empty() {
                    break;
                }
            }
        }
        let soft_i = price(i);
        for (d, &(dx, dy, l)) in STEPS8.iter().enumerate() {
            let (nx, ny) = (x as i64 + dx, y as i64 + dy);
            if nx < 0 || ny < 0 || nx >= wi || ny >= hi {
                continue;
            }
            let (jx, jy) = (nx as usize, ny as usize);
            let j = jy * w + jx;
            if !ok(j) {
                continue;
            }
            if l > 1.0 {
                // Diagonal: both cells beside the step must be open.
                let a = y * w + jx;
                let b = jy * w + x;
                if !ok(a) || !ok(b) {
                    continue;
                }
            }
            // A traversable cell's tile has storage.
            let Some(e) = reach.stored(jx, jy) else {
                continue;
            };
            let nc = c + (l * cell) as f32 * 0.5 * (soft_i + price(j));
            if nc < reach.cost[e] {
                reach.cost[e] = nc;
                set_pred(&mut reach.pred, e, d as u8);
                // Non-negative floats order as their bits do.
                heap.push(Reverse((nc.to_bits(), j as u32)));
            }
        }
    }
    reach
}

/// A coarse copy of the traversable cells, for comparing tours through
/// several targets (never for driving): blocks of `factor` × `factor`
/// cells, free when any of their cells is traversable, searched with no
/// radius and no soft band, so a cost is the length of a block path.
/// Costs are good to about a block. With blocks no wider than the robot's
/// radius, free blocks on the two sides of a wall are never neighbours
/// (traversable cells keep the radius from it), so the coarse grid opens
/// no way the fine one does not have.
pub struct Coarse {
    factor: usize,
    grid: NavGrid,
}

impl Coarse {
    pub fn new(fine: &NavGrid, radius_m: f64, factor: usize) -> Coarse {
        let factor = factor.max(1);
        let w = fine.width().div_ceil(factor);
        let h = fine.height().div_ceil(factor);
        let mut class = vec![OCCUPIED; w * h];
        for i in 0..fine.len() {
            if fine.traversable(i, radius_m) {
                let (x, y) = fine.xy(i);
                class[(y / factor) * w + x / factor] = FREE;
            }
        }
        Coarse {
            factor,
            grid: NavGrid::from_classes(class, w, h, fine.cell_m() * factor as f64),
        }
    }

    /// The block holding fine cell `i` of `fine`.
    pub fn block_of(&self, fine: &NavGrid, i: usize) -> usize {
        let (x, y) = fine.xy(i);
        (y / self.factor) * self.grid.width() + x / self.factor
    }

    /// Path costs (metres) from block `from` to each of `to`.
    pub fn costs_between(&self, from: usize, to: &[usize]) -> Vec<Option<f64>> {
        let plain = CostParams {
            radius_m: 0.0,
            soft_weight: 0.0,
            soft_band_m: 1.0,
        };
        let reach = search_until(&self.grid, from, &plain, to);
        to.iter().map(|&t| reach.cost(t)).collect()
    }
}

/// The path's cell centres as map points, keeping every `every`-th cell
/// and the last.
pub fn points(grid: &NavGrid, cells: &[usize], every: usize) -> Vec<(f64, f64)> {
    let every = every.max(1);
    let mut out: Vec<(f64, f64)> = cells
        .iter()
        .step_by(every)
        .map(|&i| grid.centre(i))
        .collect();
    if let Some(&last) = cells.last() {
        if cells.len() % every != 1 || cells.len() == 1 {
            let c = grid.centre(last);
            if out.last() != Some(&c) {
                out.push(c);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> CostParams {
        CostParams {
            radius_m: 0.2,
            soft_weight: 0.0,
            soft_band_m: 0.2,
        }
    }

    #[test]
    fn the_coarse_costs_go_round_a_wall_through_its_gap_as_the_fine_path_does() {
        // 0.05 m cells, 4 m square; a wall across at y = 2 m from the west
        // side to x = 3 m, the gap east of it.
        let rows: Vec<String> = (0..80)
            .map(|r| {
                (0..80)
                    .map(|c| if r == 40 && c < 60 { '#' } else { '.' })
                    .collect()
            })
            .collect();
        let rows: Vec<&str> = rows.iter().map(String::as_str).collect();
        let g = NavGrid::from_rows(&rows, 0.05);
        let p = params();
        let coarse = Coarse::new(&g, p.radius_m, 4);
        let a = g.index_of(0.5, 1.0).expect("a");
        let b = g.index_of(0.5, 3.0).expect("b");
        let fine = search(&g, a, &p).cost(b).expect("reached");
        let got = coarse.costs_between(coarse.block_of(&g, a), &[coarse.block_of(&g, b)]);
        let c = got[0].expect("reached on the coarse grid too");
        // Round the wall's end, not 2 m straight through it; within about
        // a block per turn of the fine path.
        assert!(c > 4.5, "{c}");
        assert!((c - fine).abs() < 0.6, "coarse {c}, fine {fine}");
    }

    #[test]
    fn the_path_goes_round_a_wall_through_its_gap() {
        // 0.1 m cells; a wall across the middle with a gap at the right end.
        let rows = [
            "............",
            "............",
            "............",
            "#########...",
            "............",
            "............",
            "............",
        ];
        let g = NavGrid::from_rows(&rows, 0.1);
        let p = CostParams {
            radius_m: 0.1,
            ..params()
        };
        let start = g.index_of(0.05, 0.05).expect("start");
        let goal = g.index_of(0.05, 0.65).expect("goal");
        let r = search(&g, start, &p);
        let path = r.path_to(goal).expect("reachable through the gap");
        assert_eq!(path.first(), Some(&start));
        assert_eq!(path.last(), Some(&goal));
        // It passes the gap (x ≥ 0.95 m at the wall's row) and never a
        // cell next to the wall.
        assert!(path.iter().any(|&i| {
            let (x, y) = g.centre(i);
            (y - 0.35).abs() < 1e-9 && x > 0.9
        }));
        assert!(path.iter().all(|&i| g.traversable(i, 0.1)));
        // Longer than straight across (0.6 m), shorter than a detour twice
        // round.
        let c = r.cost(goal).expect("cost");
        assert!(c > 1.5 && c < 2.5, "{c}");
    }

    #[test]
    fn a_gap_narrower_than_the_robot_is_closed() {
        let rows = [
            "..........",
            "..........",
            "..........",
            "####.#####",
            "..........",
            "..........",
            "..........",
        ];
        let g = NavGrid::from_rows(&rows, 0.1);
        let start = g.index_of(0.05, 0.05).expect("start");
        let goal = g.index_of(0.05, 0.65).expect("goal");
        let r = search(&g, start, &params());
        assert!(r.path_to(goal).is_none());
        assert!(!r.reached(goal));
    }

    #[test]
    fn the_soft_band_pulls_the_path_to_the_middle() {
        // A 1.2 m corridor (0.05 m cells) with a bend: straight it costs the
        // same anywhere; with the band, the middle is cheapest.
        let mut rows = vec!["#".repeat(40)];
        for _ in 0..24 {
            rows.push(format!("#{}#", ".".repeat(38)));
        }
        rows.push("#".repeat(40));
        let rows: Vec<&str> = rows.iter().map(String::as_str).collect();
        let g = NavGrid::from_rows(&rows, 0.05);
        let p = CostParams {
            radius_m: 0.2,
            soft_weight: 2.0,
            soft_band_m: 0.2,
        };
        let start = g.index_of(0.3, 0.3).expect("start");
        let goal = g.index_of(1.7, 0.3).expect("goal");
        let r = search(&g, start, &p);
        let path = r.path_to(goal).expect("path");
        let mid = path[path.len() / 2];
        let (_, y) = g.centre(mid);
        assert!(y > 0.45 && y < 0.85, "middle of the path at y = {y}");
    }

    #[test]
    fn tabled_prices_are_the_prices_computed_directly() {
        // Radii and bands on and off the cell grid; a band wide enough that
        // the table is cut before it flattens out.
        let g = NavGrid::from_rows(&["#...", "...."], 0.05);
        for (radius_m, soft_weight, soft_band_m) in [
            (0.2, 2.0, 0.2),
            (0.203, 1.0, 0.05),
            (0.0, 3.0, 0.5),
            (0.21, 0.0, 0.2),
        ] {
            let p = CostParams {
                radius_m,
                soft_weight,
                soft_band_m,
            };
            let prices = Prices::new(&g, &p);
            for sq in (0..20_000u32).chain([1 << 24, u32::MAX - 1, u32::MAX]) {
                let clear = f64::from(clearance_of(sq, 0.05));
                let traversable = clear >= radius_m;
                assert_eq!(
                    traversable,
                    u64::from(sq) >= prices.from_sq,
                    "r {radius_m}, sq {sq}"
                );
                let want = if traversable {
                    let beyond = (clear - radius_m).max(0.0);
                    (1.0 + soft_weight * (-beyond / soft_band_m.max(1e-3)).exp()) as f32
                } else {
                    1.0
                };
                assert_eq!(prices.at(traversable, sq), want, "r {radius_m}, sq {sq}");
            }
        }
    }

    #[test]
    fn a_path_steps_back_through_its_directions_to_the_start() {
        // Open ground, 0.1 m cells: every step of the path is one of the
        // eight to a neighbour, and it ends where it began.
        let rows = vec!["..........".to_string(); 8];
        let rows: Vec<&str> = rows.iter().map(String::as_str).collect();
        let g = NavGrid::from_rows(&rows, 0.1);
        let p = CostParams {
            radius_m: 0.0,
            soft_weight: 0.0,
            soft_band_m: 0.2,
        };
        let start = g.index_of(0.15, 0.75).expect("start");
        let goal = g.index_of(0.85, 0.05).expect("goal");
        let path = search(&g, start, &p).path_to(goal).expect("path");
        assert_eq!((path[0], path[path.len() - 1]), (start, goal));
        for s in path.windows(2) {
            let (a, b) = (g.xy(s[0]), g.xy(s[1]));
            let d = (a.0.abs_diff(b.0), a.1.abs_diff(b.1));
            assert!(d.0 <= 1 && d.1 <= 1 && d != (0, 0), "{a:?} -> {b:?}");
        }
        // Seven columns and seven rows apart: seven diagonal steps.
        assert_eq!(path.len(), 8);
    }

    #[test]
    fn points_keep_the_ends() {
        let g = NavGrid::from_rows(&["......"], 0.1);
        let cells: Vec<usize> = (0..6).collect();
        let p = points(&g, &cells, 2);
        assert_eq!(p.first().map(|q| q.0), Some(0.05));
        assert!((p.last().map_or(0.0, |q| q.0) - 0.55).abs() < 1e-9);
    }
}
