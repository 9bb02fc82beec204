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

use super::navgrid::{NavGrid, FREE, OCCUPIED};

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

/// The result of one search: cost of the cheapest path to every reached
/// cell (metres, weighted), and the way back.
#[derive(Clone, Debug)]
pub struct Reach {
    pub start: usize,
    cost: Vec<f32>,
    pred: Vec<u32>,
}

const NONE: u32 = u32::MAX;

impl Reach {
    /// The weighted cost of reaching cell `i`, if reached.
    pub fn cost(&self, i: usize) -> Option<f64> {
        self.cost
            .get(i)
            .copied()
            .filter(|c| c.is_finite())
            .map(f64::from)
    }

    pub fn reached(&self, i: usize) -> bool {
        self.cost.get(i).is_some_and(|c| c.is_finite())
    }

    /// Cells from the start to `goal` (both included), if reached.
    pub fn path_to(&self, goal: usize) -> Option<Vec<usize>> {
        if !self.reached(goal) {
            return None;
        }
        let mut out = vec![goal];
        let mut i = goal;
        while i != self.start {
            let p = *self.pred.get(i)?;
            if p == NONE || out.len() > self.pred.len() {
                return None;
            }
            i = p as usize;
            out.push(i);
        }
        out.reverse();
        Some(out)
    }
}

/// Each cell's price per metre of step: (1 + `soft_weight` · e^(−beyond /
/// `soft_band_m`)) for a traversable cell `beyond` metres past the robot's
/// radius from the nearest obstacle, 1 elsewhere; once a search.
fn prices(grid: &NavGrid, p: &CostParams) -> Vec<f32> {
    let band = p.soft_band_m.max(1e-3);
    (0..grid.len())
        .map(|i| {
            if grid.traversable(i, p.radius_m) {
                let beyond = (grid.clearance_m(i) - p.radius_m).max(0.0);
                (1.0 + p.soft_weight * (-beyond / band).exp()) as f32
            } else {
                1.0
            }
        })
        .collect()
}

/// Dijkstra from `start` over the traversable cells of `grid`. A start that
/// is not traversable itself is still expanded (the caller picked it as the
/// nearest sensible cell), but only into traversable cells.
pub fn search(grid: &NavGrid, start: usize, p: &CostParams) -> Reach {
    dijkstra(grid, start, p, &prices(grid, p), &[])
}

/// [`search`], stopped once every cell of `until` is settled: their costs
/// are final, those of cells not yet settled are not.
pub fn search_until(grid: &NavGrid, start: usize, p: &CostParams, until: &[usize]) -> Reach {
    dijkstra(grid, start, p, &prices(grid, p), until)
}

fn dijkstra(grid: &NavGrid, start: usize, p: &CostParams, soft: &[f32], until: &[usize]) -> Reach {
    let n = grid.len();
    let mut cost = vec![f32::INFINITY; n];
    let mut pred = vec![NONE; n];
    if start >= n || soft.len() != n {
        return Reach { start, cost, pred };
    }
    let cell = grid.cell_m();
    let ok = |i: usize| grid.traversable(i, p.radius_m);
    let mut waiting: Vec<usize> = until.iter().copied().filter(|&t| t < n).collect();
    waiting.sort_unstable();
    waiting.dedup();
    let stop_early = !waiting.is_empty();
    let mut heap = BinaryHeap::new();
    cost[start] = 0.0;
    heap.push(Reverse((0u32, start as u32)));
    while let Some(Reverse((bits, i))) = heap.pop() {
        let i = i as usize;
        let c = f32::from_bits(bits);
        if c > cost[i] {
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
        let (x, y) = grid.xy(i);
        for (j, l) in grid.neighbours8(i) {
            if !ok(j) {
                continue;
            }
            if l > 1.0 {
                // Diagonal: both cells beside the step must be open.
                let (jx, jy) = grid.xy(j);
                let a = y * grid.width() + jx;
                let b = jy * grid.width() + x;
                if !ok(a) || !ok(b) {
                    continue;
                }
            }
            let nc = c + (l * cell) as f32 * 0.5 * (soft[i] + soft[j]);
            if nc < cost[j] {
                cost[j] = nc;
                pred[j] = i as u32;
                // Non-negative floats order as their bits do.
                heap.push(Reverse((nc.to_bits(), j as u32)));
            }
        }
    }
    Reach { start, cost, pred }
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
    fn points_keep_the_ends() {
        let g = NavGrid::from_rows(&["......"], 0.1);
        let cells: Vec<usize> = (0..6).collect();
        let p = points(&g, &cells, 2);
        assert_eq!(p.first().map(|q| q.0), Some(0.05));
        assert!((p.last().map_or(0.0, |q| q.0) - 0.55).abs() < 1e-9);
    }
}
