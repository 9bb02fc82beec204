//! Where a round robot can go in a simulated world: a flood fill over a
//! square lattice from a point, through every cell whose centre keeps the
//! robot's radius from everything. The world library's tests use it to
//! check a world before any robot drives it (closed, doors passable).

use std::collections::{HashSet, VecDeque};

use super::SimWorld;
use crate::hal::sample::Pose2;

/// The cells of `step_m` a disc of `radius_m` reaches from a point, within
/// the world's box grown by 2 m.
pub struct FloodReach {
    seen: HashSet<(i64, i64)>,
    /// The fill reached the border of the grown box: the world is open.
    pub escaped: bool,
    x0: f64,
    y0: f64,
    step_m: f64,
}

impl FloodReach {
    /// Flood-fills `sim` (at its clock's time) from `from`.
    pub fn of(sim: &SimWorld, from: (f64, f64), radius_m: f64, step_m: f64) -> FloodReach {
        let ((x0, y0), (x1, y1)) = sim.world().bounds_m();
        let (x0, y0, x1, y1) = (x0 - 2.0, y0 - 2.0, x1 + 2.0, y1 + 2.0);
        let (nx, ny) = (((x1 - x0) / step_m) as i64, ((y1 - y0) / step_m) as i64);
        let mut r = FloodReach {
            seen: HashSet::new(),
            escaped: false,
            x0,
            y0,
            step_m,
        };
        let start = r.cell(from.0, from.1);
        let mut queue = VecDeque::from([start]);
        r.seen.insert(start);
        while let Some(c) = queue.pop_front() {
            for d in [(1, 0), (-1, 0), (0, 1), (0, -1)] {
                let n = (c.0 + d.0, c.1 + d.1);
                if n.0 < 0 || n.1 < 0 || n.0 >= nx || n.1 >= ny {
                    r.escaped = true;
                    continue;
                }
                if r.seen.contains(&n) {
                    continue;
                }
                let x = x0 + (n.0 as f64 + 0.5) * step_m;
                let y = y0 + (n.1 as f64 + 0.5) * step_m;
                if sim.collides(&Pose2::new(x, y, 0.0), radius_m) {
                    continue;
                }
                r.seen.insert(n);
                queue.push_back(n);
            }
        }
        r
    }

    fn cell(&self, x: f64, y: f64) -> (i64, i64) {
        (
            ((x - self.x0) / self.step_m).floor() as i64,
            ((y - self.y0) / self.step_m).floor() as i64,
        )
    }

    /// How many cells the fill reached.
    pub fn cells(&self) -> usize {
        self.seen.len()
    }

    /// Whether the fill reached the cell holding (x, y).
    pub fn has(&self, x: f64, y: f64) -> bool {
        self.seen.contains(&self.cell(x, y))
    }
}
