//! Frontier-based exploration to completion: which frontier next, when to
//! give one up, when the building is done, and the way home.
//!
//! Owns the exploration's state machine, one step per planning period
//! (about 1 Hz), after Yamauchi (1997) and the `explore_lite` package as
//! restated in `docs/control.md` ("Exploration"):
//!
//! 1. One search from the robot's cell over the traversable cells of the
//!    navigation grid ([`super::planner::search`]).
//! 2. Frontier cells: reached cells with an unknown 4-neighbour (the free
//!    side of the border, so every target is reachable by construction),
//!    minus those near a given-up target; grouped 8-connected, groups
//!    shorter than `frontier_min_m` dropped.
//! 3. Each group's target is its reached cell nearest the group's
//!    centroid (not its cheapest: see `docs/control.md`); the score is the
//!    path cost less a bonus for the group's length plus a cost for turning
//!    towards it; the current goal is kept unless another scores better by
//!    `hysteresis_m` (no flapping between two doors).
//! 4. A goal is given up (its place listed, so no frontier near it is
//!    chosen again) when the path to it has not shortened by
//!    `goal_progress_m` in `goal_timeout`, when the controller reports the
//!    robot stuck, or when the robot stands at it, has swept round, and
//!    the frontier is still there (unknown cells it cannot see).
//! 5. No frontier left: drive back to the start (the map frame's origin),
//!    and once there, stand: explored. A home that cannot be reached ends
//!    exploration where the robot is, said so in the figures.
//!
//! It never steers (the controller follows the plan's path), never reads a
//! clock (time is the step's `now`) and never touches a map: it reads the
//! [`NavGrid`] the planning worker built.

use std::time::Duration;

use fusemap_hal::sample::{wrap_angle, Pose2, Stamp};
use serde::Serialize;

use super::navgrid::{NavGrid, UNKNOWN};
use super::plan::{ExploreState, Plan};
use super::planner::{self, CostParams, Reach};

/// How exploration decides (see the module doc for what each does).
#[derive(Clone, Debug, PartialEq)]
pub struct ExploreParams {
    /// The robot's radius: cells nearer an obstacle are not traversable.
    pub radius_m: f64,
    /// Step costs near obstacles (see [`CostParams`]).
    pub soft_weight: f64,
    pub soft_band_m: f64,
    /// Frontier groups shorter than this are ignored.
    pub frontier_min_m: f64,
    /// Score bonus per metre of frontier, up to [`MAX_GAIN_M`] metres.
    pub gain_per_m: f64,
    /// Score cost per radian between the heading and the target.
    pub turn_cost_m_per_rad: f64,
    /// Another frontier must score this much better to replace the goal.
    pub hysteresis_m: f64,
    /// A target between walls this near each other, across some direction,
    /// lies in a passage (a corridor): its frontier leads on (see
    /// [`Later`] and [`in_passage`]).
    pub passage_width_m: f64,
    /// What a tour pays, per frontier still to come after it, for taking
    /// a frontier that leads on before them.
    pub leads_on_m: f64,
    /// The path to the goal must shorten by `goal_progress_m` within this.
    pub goal_timeout: Duration,
    pub goal_progress_m: f64,
    /// Frontier cells this near a given-up target are not chosen again.
    pub blacklist_radius_m: f64,
    /// Standing this near its target, the robot has arrived.
    pub arrive_m: f64,
    /// After arriving (and sweeping), a frontier still there this long is
    /// given up.
    pub linger: Duration,
    /// Home is reached this near the start.
    pub home_tolerance_m: f64,
    /// Path points are every this many cells.
    pub path_every: usize,
}

/// Longest frontier the gain counts.
pub const MAX_GAIN_M: f64 = 2.0;

/// A stuck report farther than this from the goal sets the goal aside
/// for a while instead of giving it up for good.
pub const STUCK_NEAR_GOAL_M: f64 = 1.0;

/// How often exploration may go back from returning to exploring (a
/// frontier found on the way home); after that it goes home regardless.
pub const MAX_RETURNS: u64 = 3;

/// A returning robot that makes no progress home for this long stops
/// where it is (home unreachable).
pub const HOME_TIMEOUT: Duration = Duration::from_secs(60);

impl Default for ExploreParams {
    fn default() -> Self {
        ExploreParams {
            radius_m: 0.203,
            soft_weight: 2.0,
            soft_band_m: 0.2,
            frontier_min_m: 0.3,
            gain_per_m: 1.0,
            turn_cost_m_per_rad: 0.3,
            hysteresis_m: 1.0,
            passage_width_m: 2.4,
            leads_on_m: 4.0,
            goal_timeout: Duration::from_secs(20),
            goal_progress_m: 0.3,
            blacklist_radius_m: 0.6,
            arrive_m: 0.35,
            linger: Duration::from_secs(10),
            home_tolerance_m: 0.3,
            path_every: 2,
        }
    }
}

/// One frontier: a connected group of frontier cells.
#[derive(Clone, Debug, PartialEq)]
pub struct Frontier {
    /// Cells in the group.
    pub cells: usize,
    /// Its length (cells × cell size).
    pub length_m: f64,
    /// Its target, the reached cell nearest its centroid (window index),
    /// and that cell's path cost.
    pub target: usize,
    pub cost_m: f64,
    /// Mean of its cells' centres.
    pub centroid: (f64, f64),
}

/// Unknown space behind a frontier must be at least this large (square
/// metres) for the frontier to count: a smaller pocket of unknown cells
/// closed in by known ones is a hole in what was seen (the shadow of a
/// person who walked past, the trace of one fading from the map, the
/// floor behind a table leg), not a way into unexplored floor. A doorway
/// counts: the room behind it is unknown as a whole.
pub const MIN_UNKNOWN_M2: f64 = 1.0;

/// Whether the unknown cells next to `cells` (4-connected through unknown
/// cells) hold more than `limit` cells or reach the window's edge (beyond
/// which everything is unknown). Visits at most `limit` + 1 cells.
fn opens_onto_unknown(grid: &NavGrid, cells: &[usize], limit: usize) -> bool {
    let mut seen = std::collections::HashSet::new();
    let mut stack: Vec<usize> = Vec::new();
    for &i in cells {
        for j in grid.neighbours4(i) {
            if grid.class(j) == UNKNOWN && seen.insert(j) {
                stack.push(j);
            }
        }
    }
    let (w, h) = (grid.width(), grid.height());
    while let Some(i) = stack.pop() {
        let (x, y) = grid.xy(i);
        if seen.len() > limit || x == 0 || y == 0 || x + 1 == w || y + 1 == h {
            return true;
        }
        for j in grid.neighbours4(i) {
            if grid.class(j) == UNKNOWN && seen.insert(j) {
                stack.push(j);
            }
        }
    }
    seen.len() > limit
}

/// The frontiers reachable in `reach`, groups of at least `min_cells`
/// opening onto at least [`MIN_UNKNOWN_M2`] of unknown space, leaving out
/// cells for which `excluded` holds. In window order of their first cell
/// (deterministic).
pub fn frontiers(
    grid: &NavGrid,
    reach: &Reach,
    min_cells: usize,
    excluded: impl Fn((f64, f64)) -> bool,
) -> Vec<Frontier> {
    let n = grid.len();
    // Frontier cells not yet taken into a group, one bit a cell (the
    // grid can hold millions of cells).
    let mut open = Bits::new(n);
    for i in 0..n {
        if reach.reached(i)
            && grid.neighbours4(i).any(|j| grid.class(j) == UNKNOWN)
            && !excluded(grid.centre(i))
        {
            open.set(i);
        }
    }
    let mut out = Vec::new();
    let mut stack = Vec::new();
    let mut members = Vec::new();
    let hole_cells = (MIN_UNKNOWN_M2 / (grid.cell_m() * grid.cell_m())).ceil() as usize;
    for s in 0..n {
        if !open.take(s) {
            continue;
        }
        stack.push(s);
        let (mut cells, mut sx, mut sy) = (0usize, 0.0, 0.0);
        members.clear();
        while let Some(i) = stack.pop() {
            cells += 1;
            members.push(i);
            let (x, y) = grid.centre(i);
            sx += x;
            sy += y;
            for (j, _) in grid.neighbours8(i) {
                if open.take(j) {
                    stack.push(j);
                }
            }
        }
        if cells < min_cells.max(1) || !opens_onto_unknown(grid, &members, hole_cells) {
            continue;
        }
        let centroid = (sx / cells as f64, sy / cells as f64);
        // The target is the reached member nearest the group's centroid
        // (ties: the cheaper, then the first in window order).
        let mut best: Option<(f64, f64, usize)> = None;
        for &i in &members {
            let Some(c) = reach.cost(i) else { continue };
            let (x, y) = grid.centre(i);
            let d = (x - centroid.0).hypot(y - centroid.1);
            if best
                .is_none_or(|(bd, bc, bi)| d < bd || (d == bd && (c < bc || (c == bc && i < bi))))
            {
                best = Some((d, c, i));
            }
        }
        if let Some((_, cost_m, target)) = best {
            out.push(Frontier {
                cells,
                length_m: cells as f64 * grid.cell_m(),
                target,
                cost_m,
                centroid,
            });
        }
    }
    out
}

/// A set of cell indices, one bit each.
struct Bits(Vec<u64>);

impl Bits {
    fn new(n: usize) -> Bits {
        Bits(vec![0; n.div_ceil(64)])
    }

    fn set(&mut self, i: usize) {
        if let Some(w) = self.0.get_mut(i / 64) {
            *w |= 1 << (i % 64);
        }
    }

    /// Whether `i` was in the set; it is not afterwards.
    fn take(&mut self, i: usize) -> bool {
        let Some(w) = self.0.get_mut(i / 64) else {
            return false;
        };
        let bit = 1u64 << (i % 64);
        let was = *w & bit != 0;
        *w &= !bit;
        was
    }
}

/// How far a passage must run on either side of a target for the target
/// to lie in it (metres): a person standing 1.2 m from a wall makes no
/// corridor.
pub const PASSAGE_RUN_M: f64 = 1.0;

/// Whether cell `i` lies in a passage: between two occupied cells at most
/// `width_m` apart on a line through it (one of eight directions), and so
/// do the points [`PASSAGE_RUN_M`] either side of it along the passage. In
/// a corridor, that is, not by a single wall of a hall or a room, nor
/// between a wall and a person. Unknown cells are no wall.
pub fn in_passage(grid: &NavGrid, i: usize, width_m: f64) -> bool {
    let step = grid.cell_m();
    let wall_within = |(x0, y0): (f64, f64), c: f64, s: f64, reach: f64| -> Option<f64> {
        let mut r = step;
        while r <= reach {
            let hit = grid
                .index_of(x0 + r * c, y0 + r * s)
                .is_some_and(|j| grid.class(j) == super::navgrid::OCCUPIED);
            if hit {
                return Some(r);
            }
            r += step;
        }
        None
    };
    let across = |p: (f64, f64), c: f64, s: f64| {
        wall_within(p, c, s, width_m)
            .and_then(|a| wall_within(p, -c, -s, width_m - a))
            .is_some()
    };
    let (x, y) = grid.centre(i);
    (0..8).any(|k| {
        let (s, c) = (k as f64 * std::f64::consts::PI / 8.0).sin_cos();
        // The passage runs across the direction (c, s): along (-s, c).
        let (ax, ay) = (-s * PASSAGE_RUN_M, c * PASSAGE_RUN_M);
        across((x, y), c, s) && across((x + ax, y + ay), c, s) && across((x - ax, y - ay), c, s)
    })
}

/// What exploration has done, for the summary.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct ExploreStats {
    /// Plans made.
    pub plans: u64,
    /// Goals chosen (a goal is a frontier target, or home).
    pub goals: u64,
    /// Goals left for another and taken up again soon after (their clock
    /// kept: see `Explorer::track`); not counted in `goals`.
    pub goals_resumed: u64,
    /// Targets given up: no progress, stuck, or still unknown on arrival.
    pub given_up: u64,
    pub given_up_no_progress: u64,
    pub given_up_stuck: u64,
    pub given_up_unseen: u64,
    /// Of the stuck reports, those that set a distant goal aside for a
    /// while instead (counted in `given_up_stuck`, not in `given_up`).
    pub set_aside: u64,
    /// Frontiers in the last plan.
    pub frontiers: usize,
    /// Times a frontier turned up on the way home.
    pub returns_to_exploring: u64,
    /// Sweeps asked for because there was nowhere to go.
    pub refresh_sweeps: u64,
    /// Seconds from the first plan to standing at home; `None`: not done.
    pub explored_after_s: Option<f64>,
    /// Whether exploration ended at the start (false: home unreachable).
    pub home_reached: bool,
}

/// The goal being driven to.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Goal {
    at: (f64, f64),
    best_cost: f64,
    since: Stamp,
    /// When the robot stood at it, and the sweep asked for then.
    arrived: Option<(Stamp, u64)>,
}

impl Goal {
    /// The goal's target is now at `at`, `cost` away: nearer than its best
    /// by `progress_m` restarts its clock.
    fn seen_at(&mut self, now: Stamp, at: (f64, f64), cost: f64, progress_m: f64) {
        self.at = at;
        if cost < self.best_cost - progress_m {
            self.best_cost = cost;
            self.since = now;
        }
    }
}

/// Targets this near each other are the same goal (see
/// [`Explorer::track`]).
const SAME_GOAL_M: f64 = 0.5;

/// A robot with nowhere to go sweeps round at most this often (the sweep
/// refreshes the map round it: a person's trace across a corridor, seen
/// free again, no longer closes the way).
pub const REFRESH_SWEEP_EVERY: Duration = Duration::from_secs(20);

/// One step's inputs.
#[derive(Clone, Copy, Debug)]
pub struct ExploreInput<'a> {
    pub now: Stamp,
    /// The robot's pose in the map frame, if mapping has one.
    pub pose: Option<Pose2>,
    pub grid: Option<&'a NavGrid>,
    /// How many times the controller has found the robot stuck, all run.
    pub stuck_events: u64,
}

/// The exploration state machine.
#[derive(Clone, Debug)]
pub struct Explorer {
    p: ExploreParams,
    state: ExploreState,
    seq: u64,
    goal: Option<Goal>,
    sweep_ids: u64,
    /// The last sweep asked for because there was nowhere to go.
    refresh: Option<(Stamp, u64)>,
    blacklist: Vec<(f64, f64)>,
    /// Goals set aside after a stuck report far from them, each until the
    /// time given (see [`STUCK_NEAR_GOAL_M`]).
    set_aside: Vec<((f64, f64), Stamp)>,
    stuck_seen: u64,
    t0: Option<Stamp>,
    stats: ExploreStats,
    /// Where the targets of the last plan's tour were: see
    /// [`Explorer::choose`].
    last_tour: Vec<(f64, f64)>,
    /// Goals left for another (not given up), each with when it was left:
    /// see [`Explorer::track`].
    left: Vec<(Goal, Stamp)>,
}

impl Explorer {
    pub fn new(p: ExploreParams) -> Explorer {
        Explorer {
            p,
            state: ExploreState::Starting,
            seq: 0,
            goal: None,
            sweep_ids: 0,
            refresh: None,
            blacklist: Vec::new(),
            set_aside: Vec::new(),
            stuck_seen: 0,
            t0: None,
            stats: ExploreStats::default(),
            last_tour: Vec::new(),
            left: Vec::new(),
        }
    }

    pub fn state(&self) -> ExploreState {
        self.state
    }

    pub fn stats(&self) -> &ExploreStats {
        &self.stats
    }

    /// Places given up so far.
    pub fn given_up(&self) -> &[(f64, f64)] {
        &self.blacklist
    }

    fn cost_params(&self) -> CostParams {
        CostParams {
            radius_m: self.p.radius_m,
            soft_weight: self.p.soft_weight,
            soft_band_m: self.p.soft_band_m,
        }
    }

    fn plan(&mut self, now: Stamp, path: Vec<(f64, f64)>, sweep: Option<u64>) -> Plan {
        self.seq += 1;
        self.stats.plans += 1;
        Plan {
            seq: self.seq,
            stamp: now,
            state: self.state,
            path,
            sweep,
        }
    }

    fn idle(&mut self, now: Stamp) -> Plan {
        self.plan(now, Vec::new(), None)
    }

    fn new_sweep(&mut self) -> u64 {
        self.sweep_ids += 1;
        self.sweep_ids
    }

    /// Nowhere to go this step: stand, and sweep round now and then.
    fn stuck_here(&mut self, now: Stamp) -> Plan {
        let id = match self.refresh {
            Some((t, id)) if now.since(t) < REFRESH_SWEEP_EVERY => id,
            _ => {
                let id = self.new_sweep();
                self.refresh = Some((now, id));
                self.stats.refresh_sweeps += 1;
                id
            }
        };
        self.plan(now, Vec::new(), Some(id))
    }

    fn give_up(&mut self, at: (f64, f64)) {
        self.blacklist.push(at);
        self.stats.given_up += 1;
        self.goal = None;
    }

    /// A stuck report says the robot got nowhere where it stands, not that
    /// its goal cannot be reached: a goal farther than
    /// [`STUCK_NEAR_GOAL_M`] is set aside for `goal_timeout` (the robot
    /// goes elsewhere, and the place comes back), a goal the robot was
    /// stuck near, or one set aside before, is given up.
    fn give_up_stuck(&mut self, now: Stamp, at: (f64, f64), robot: (f64, f64)) {
        let r = self.p.blacklist_radius_m;
        let again = self
            .set_aside
            .iter()
            .any(|(b, _)| (b.0 - at.0).hypot(b.1 - at.1) < r);
        if again || (robot.0 - at.0).hypot(robot.1 - at.1) < STUCK_NEAR_GOAL_M {
            self.give_up(at);
        } else {
            self.set_aside.push((at, now.plus(self.p.goal_timeout)));
            self.stats.set_aside += 1;
            self.goal = None;
        }
    }

    fn listed(&self, now: Stamp, p: (f64, f64)) -> bool {
        let r = self.p.blacklist_radius_m;
        let near = |b: &(f64, f64)| (b.0 - p.0).hypot(b.1 - p.1) < r;
        self.blacklist.iter().any(near)
            || self
                .set_aside
                .iter()
                .any(|(b, until)| now < *until && near(b))
    }

    /// Tracks the goal at `at` with path cost `cost`: a target that moved
    /// is a new goal (its clock starts again), one that came nearer by
    /// `goal_progress_m` resets the clock.
    ///
    /// A goal left for another within the last `goal_timeout` comes back
    /// with its clock: a robot that goes to and fro between two goals
    /// reaches neither, and were each switch a new goal, neither would ever
    /// time out.
    fn track(&mut self, now: Stamp, at: (f64, f64), cost: f64) -> Goal {
        let same = |a: (f64, f64), b: (f64, f64)| (a.0 - b.0).hypot(a.1 - b.1) < SAME_GOAL_M;
        let progress_m = self.p.goal_progress_m;
        match self.goal {
            Some(mut g) if same(g.at, at) => {
                g.seen_at(now, at, cost, progress_m);
                self.goal = Some(g);
                g
            }
            previous => {
                let timeout = self.p.goal_timeout;
                self.left.retain(|(_, t)| now.since(*t) <= timeout);
                if let Some(old) = previous {
                    self.left.retain(|(g, _)| !same(g.at, old.at));
                    self.left.push((old, now));
                }
                // The same place as `same` takes it: a target that moves on
                // as the robot sees further (down a corridor) is a new goal
                // each time, as before.
                let back = self.left.iter().position(|(g, _)| same(g.at, at));
                let g = match back {
                    Some(k) => {
                        let (mut g, _) = self.left.swap_remove(k);
                        self.stats.goals_resumed += 1;
                        g.seen_at(now, at, cost, progress_m);
                        g
                    }
                    None => {
                        self.stats.goals += 1;
                        Goal {
                            at,
                            best_cost: cost,
                            since: now,
                            arrived: None,
                        }
                    }
                };
                self.goal = Some(g);
                g
            }
        }
    }

    /// One planning step.
    pub fn step(&mut self, inp: &ExploreInput) -> Plan {
        let now = inp.now;
        if self.state == ExploreState::Explored {
            return self.idle(now);
        }
        let (Some(pose), Some(grid)) = (inp.pose, inp.grid) else {
            return self.idle(now);
        };
        let t0 = *self.t0.get_or_insert(now);
        let r = self.p.radius_m;
        let Some(start) = grid.nearest_traversable(pose.x_m, pose.y_m, r, 0.6) else {
            // Off the known floor (the map is young, something stands
            // round the robot, or the pose jumped): look round.
            return self.stuck_here(now);
        };
        let reach = planner::search(grid, start, &self.cost_params());
        if inp.stuck_events > self.stuck_seen {
            self.stuck_seen = inp.stuck_events;
            if let (Some(g), ExploreState::Exploring) = (self.goal, self.state) {
                self.stats.given_up_stuck += 1;
                self.give_up_stuck(now, g.at, (pose.x_m, pose.y_m));
            }
        }
        let min_cells = (self.p.frontier_min_m / grid.cell_m()).ceil() as usize;
        // The reached cell nearest the start: when the pose has drifted,
        // the map may hold the start's walls twice, and the traversable
        // cell nearest the start can be in a pocket between the copies.
        // The tour ends there, and so does the way home.
        let home = grid.nearest_where(0.0, 0.0, 1.0, |i| {
            grid.traversable(i, r) && reach.reached(i)
        });
        if matches!(self.state, ExploreState::Starting | ExploreState::Exploring) {
            self.state = ExploreState::Exploring;
            for _ in 0..4 {
                let found = frontiers(grid, &reach, min_cells, |c| self.listed(now, c));
                self.stats.frontiers = found.len();
                let Some(best) = self.choose(grid, &found, &pose, home) else {
                    self.state = ExploreState::Returning;
                    self.goal = None;
                    break;
                };
                let at = grid.centre(best.target);
                let mut g = self.track(now, at, best.cost_m);
                let near = (pose.x_m - at.0).hypot(pose.y_m - at.1) < self.p.arrive_m;
                if near && g.arrived.is_none() {
                    g.arrived = Some((now, self.new_sweep()));
                    self.goal = Some(g);
                }
                if let Some((a, _)) = g.arrived {
                    if now.since(a) > self.p.linger {
                        self.stats.given_up_unseen += 1;
                        self.give_up(at);
                        continue;
                    }
                } else if now.since(g.since) > self.p.goal_timeout {
                    self.stats.given_up_no_progress += 1;
                    self.give_up(at);
                    continue;
                }
                let Some(cells) = reach.path_to(best.target) else {
                    self.give_up(at);
                    continue;
                };
                let path = planner::points(grid, &cells, self.p.path_every);
                let sweep = g.arrived.map(|(_, id)| id);
                return self.plan(now, path, sweep);
            }
            if self.state == ExploreState::Exploring {
                // Every candidate given up within this step: try again at
                // the next, looking round meanwhile.
                return self.stuck_here(now);
            }
        }
        // Returning.
        let found = frontiers(grid, &reach, 2 * min_cells, |c| self.listed(now, c));
        if !found.is_empty() && self.stats.returns_to_exploring < MAX_RETURNS {
            self.stats.returns_to_exploring += 1;
            self.state = ExploreState::Exploring;
            self.goal = None;
            return self.idle(now);
        }
        self.stats.frontiers = 0;
        let tol = self.p.home_tolerance_m;
        let near = |(x, y): (f64, f64)| (pose.x_m - x).hypot(pose.y_m - y) < tol;
        // Home: at the start, or at the nearest the map lets it come to it.
        if near((0.0, 0.0)) || home.is_some_and(|h| near(grid.centre(h))) {
            if self.set_aside.iter().any(|(_, until)| now < *until) {
                // A goal set aside comes back soon: wait for it at home.
                return self.stuck_here(now);
            }
            self.finish(now, t0, true);
            return self.idle(now);
        }
        let g = match home.and_then(|h| reach.cost(h)) {
            Some(c) => self.track(now, (0.0, 0.0), c),
            None => self.track(now, (0.0, 0.0), f64::INFINITY),
        };
        if now.since(g.since) > HOME_TIMEOUT {
            self.finish(now, t0, false);
            return self.idle(now);
        }
        match home.and_then(|h| reach.path_to(h)) {
            Some(cells) => {
                let mut path = planner::points(grid, &cells, self.p.path_every);
                // The last step onto the start itself.
                path.push((0.0, 0.0));
                self.plan(now, path, None)
            }
            // No way home in the map as it is: look round (what closed the
            // way may have been a person), and try again.
            None => self.stuck_here(now),
        }
    }

    fn finish(&mut self, now: Stamp, t0: Stamp, home: bool) {
        self.state = ExploreState::Explored;
        self.goal = None;
        self.stats.explored_after_s = Some(now.secs_since(t0));
        self.stats.home_reached = home;
    }

    /// The frontier to go to next: the first of the shortest tour that
    /// visits the candidates and ends at home, keeping the current goal
    /// unless another first step is better by the hysteresis.
    ///
    /// Each candidate's first leg costs its path cost, less the gain for its
    /// length, plus the turn towards it (the greedy score); the rest of the
    /// tour is path costs between targets and from the last to `home`
    /// (after Kulich, Faigl and Přeučil 2011: ordering frontiers by such a
    /// tour explores faster than going to the nearest). A frontier the
    /// robot would otherwise have to come back for is taken on the way.
    fn choose<'f>(
        &mut self,
        grid: &NavGrid,
        found: &'f [Frontier],
        pose: &Pose2,
        home: Option<usize>,
    ) -> Option<&'f Frontier> {
        let score = |f: &Frontier| {
            let (tx, ty) = grid.centre(f.target);
            let bearing = (ty - pose.y_m).atan2(tx - pose.x_m);
            let turn = if (tx - pose.x_m).hypot(ty - pose.y_m) > 0.3 {
                wrap_angle(bearing - pose.theta_rad).abs()
            } else {
                0.0
            };
            f.cost_m - self.p.gain_per_m * f.length_m.min(MAX_GAIN_M)
                + self.p.turn_cost_m_per_rad * turn
        };
        // The tour orders the best MAX_TOUR by the greedy score, where the
        // last plan's candidates and the current goal count TOUR_KEEP_M
        // better: a newcomer takes a place in the set only when it is
        // clearly better than one there. Otherwise a near tie at the set's
        // tail decides which goal's tour is shortest (a far candidate in or
        // out changes the tours' totals by tens of metres, far beyond the
        // hysteresis), and the tie turns with the robot: on a 100 m floor,
        // turning towards one goal put a far frontier in, the other goal won,
        // turning towards it put the far frontier out, and the robot went to
        // and fro between two goals for 1700 s.
        let near = |i: usize, p: (f64, f64)| {
            let c = grid.centre(found[i].target);
            (c.0 - p.0).hypot(c.1 - p.1) < SAME_TARGET_M
        };
        let goal = self.goal.map(|g| g.at);
        let incumbent = |i: usize| {
            goal.is_some_and(|g| near(i, g)) || self.last_tour.iter().any(|&p| near(i, p))
        };
        let scores: Vec<f64> = found.iter().map(score).collect();
        let ranked: Vec<f64> = (0..found.len())
            .map(|i| scores[i] - if incumbent(i) { TOUR_KEEP_M } else { 0.0 })
            .collect();
        let mut order: Vec<usize> = (0..found.len()).collect();
        order.sort_by(|&a, &b| ranked[a].total_cmp(&ranked[b]).then(a.cmp(&b)));
        // The current goal is always compared, whatever its place.
        if let Some(k) = goal.and_then(|g| order.iter().position(|&i| near(i, g))) {
            if k >= MAX_TOUR {
                let i = order.remove(k);
                order.insert(MAX_TOUR - 1, i);
            }
        }
        order.truncate(MAX_TOUR);
        self.last_tour = order
            .iter()
            .map(|&i| grid.centre(found[i].target))
            .collect();
        let first: Vec<f64> = order.iter().map(|&i| scores[i]).collect();
        let targets: Vec<usize> = order.iter().map(|&i| found[i].target).collect();
        let leads_on: Vec<bool> = targets
            .iter()
            .map(|&t| in_passage(grid, t, self.p.passage_width_m))
            .collect();
        let later = Later {
            leads_on: &leads_on,
            per_frontier_m: self.p.leads_on_m,
        };
        let total = tour_costs(grid, &self.cost_params(), &first, &targets, home, &later);
        let best = (0..order.len()).min_by(|&a, &b| total[a].total_cmp(&total[b]))?;
        if tracing::enabled!(tracing::Level::TRACE) {
            for (k, &i) in order.iter().enumerate() {
                let c = grid.centre(found[i].target);
                tracing::trace!(
                    x = c.0,
                    y = c.1,
                    cost = found[i].cost_m,
                    len = found[i].length_m,
                    first = first[k],
                    total = total[k],
                    leads = leads_on[k],
                    "cand"
                );
            }
            tracing::trace!(px = pose.x_m, py = pose.y_m, th = pose.theta_rad, "pose");
        }
        if let Some(g) = goal {
            if let Some(cur) = (0..order.len()).find(|&k| near(order[k], g)) {
                if total[best] > total[cur] - self.p.hysteresis_m {
                    return Some(&found[order[cur]]);
                }
            }
        }
        Some(&found[order[best]])
    }
}

/// Candidates the tour orders at most (the best by the greedy score); the
/// rest wait for a later plan. Each costs one coarse search a plan.
pub const MAX_TOUR: usize = 7;

/// How much better by the greedy score a candidate must be to take the
/// place of one in the last plan's tour (see [`Explorer::choose`]).
const TOUR_KEEP_M: f64 = 5.0;

/// Two targets this close are one (a target moves a little as the map
/// grows).
const SAME_TARGET_M: f64 = 1.0;

/// Stands for a path cost between two targets the search did not reach.
const UNREACHED_M: f64 = 1.0e4;

/// Which candidates lead on, and what taking one early costs.
///
/// Over the known floor, a tour that goes on along a corridor and comes
/// back for a room it passed costs the same as one that enters the room
/// first: the way back is known and passes the door again. But a frontier
/// in a corridor leads on out of sight, and a corridor often joins others
/// (round a ring, the way on is the way home), so the robot may never come
/// back that way. A frontier in a room is bounded by the room's walls. So
/// each tour pays `per_frontier_m` for every candidate it still has to visit
/// after it takes a frontier that leads on: in a tie the rooms come first,
/// and the corridor last.
#[derive(Clone, Copy, Debug)]
pub struct Later<'a> {
    pub leads_on: &'a [bool],
    pub per_frontier_m: f64,
}

impl Later<'_> {
    /// No candidate leads on.
    pub const NONE: Later<'static> = Later {
        leads_on: &[],
        per_frontier_m: 0.0,
    };

    /// What taking candidate `b` costs with `left` candidates still to come.
    fn charge(&self, b: usize, left: usize) -> f64 {
        if self.leads_on.get(b).copied().unwrap_or(false) {
            self.per_frontier_m * left as f64
        } else {
            0.0
        }
    }
}

/// For each candidate k, the cost of the cheapest tour that starts with it
/// (`first[k]`), visits every other candidate and ends at `home` (nowhere in
/// particular when `None`), with the charges of `later` for frontiers that
/// lead on. Exact (dynamic programming over subsets); the path costs
/// between targets come from one early-stopping search per target on a
/// coarse copy of the grid ([`planner::Coarse`]).
fn tour_costs(
    grid: &NavGrid,
    p: &CostParams,
    first: &[f64],
    targets: &[usize],
    home: Option<usize>,
    later: &Later,
) -> Vec<f64> {
    let k = targets.len();
    if k <= 1 {
        return first.to_vec();
    }
    // Blocks of the robot's radius at most: see `planner::Coarse`.
    let factor = ((p.radius_m / grid.cell_m()).floor() as usize).clamp(1, 4);
    let coarse = planner::Coarse::new(grid, p.radius_m, factor);
    let mut to: Vec<usize> = targets.iter().map(|&t| coarse.block_of(grid, t)).collect();
    to.extend(home.map(|h| coarse.block_of(grid, h)));
    // d[a][b] between targets, d[a][k] from a to home.
    let d: Vec<Vec<f64>> = (0..k)
        .map(|a| {
            let mut row: Vec<f64> = coarse
                .costs_between(to[a], &to)
                .into_iter()
                .map(|c| c.unwrap_or(UNREACHED_M))
                .collect();
            if home.is_none() {
                row.push(0.0);
            }
            row
        })
        .collect();
    // rest[mask][a]: the cheapest way from target a through every target not
    // in `mask` (a is in it) and home, with the charges for taking them.
    let full = (1usize << k) - 1;
    let mut rest = vec![vec![f64::INFINITY; k]; 1 << k];
    for a in 0..k {
        rest[full][a] = d[a][k];
    }
    for mask in (1..full).rev() {
        for a in 0..k {
            if mask & (1 << a) == 0 {
                continue;
            }
            let mut best = f64::INFINITY;
            for b in 0..k {
                if mask & (1 << b) == 0 {
                    let m = mask | (1 << b);
                    let left = k - m.count_ones() as usize;
                    best = best.min(d[a][b] + later.charge(b, left) + rest[m][b]);
                }
            }
            rest[mask][a] = best;
        }
    }
    (0..k)
        .map(|a| first[a] + later.charge(a, k - 1) + rest[1 << a][a])
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    fn at(s: f64) -> Stamp {
        Stamp::from_secs_f64(s)
    }

    /// A corridor 2 m wide (0.05 m cells) running east, known for its first
    /// 3 m, unknown beyond; walls north and south.
    fn corridor(known_m: f64) -> NavGrid {
        let len = 120;
        let known = (known_m / 0.05) as usize;
        let mut rows = Vec::new();
        rows.push("#".repeat(known) + &"?".repeat(len - known));
        for _ in 0..40 {
            rows.push(".".repeat(known) + &"?".repeat(len - known));
        }
        rows.push("#".repeat(known) + &"?".repeat(len - known));
        let rows: Vec<&str> = rows.iter().map(String::as_str).collect();
        NavGrid::from_rows(&rows, 0.05)
    }

    fn input<'a>(now: f64, pose: Pose2, grid: &'a NavGrid) -> ExploreInput<'a> {
        ExploreInput {
            now: at(now),
            pose: Some(pose),
            grid: Some(grid),
            stuck_events: 0,
        }
    }

    #[test]
    fn the_frontier_is_the_free_side_of_the_border_and_the_plan_leads_there() {
        let g = corridor(3.0);
        let mut e = Explorer::new(ExploreParams::default());
        let pose = Pose2::new(0.5, 1.05, 0.0);
        let plan = e.step(&input(0.0, pose, &g));
        assert_eq!(plan.state, ExploreState::Exploring);
        let goal = plan.goal().expect("a goal");
        // The last known column is x 2.95 .. 3.0.
        assert!((goal.0 - 2.975).abs() < 1e-9, "{goal:?}");
        let first = plan.path.first().expect("path");
        assert!((first.0 - 0.5).abs() < 0.1 && (first.1 - 1.05).abs() < 0.1);
        assert_eq!(e.stats().frontiers, 1);
    }

    /// The corridor as the robot's 8 m laser leaves it, the robot at its
    /// west end facing east: the beams near the axis return nothing, so an
    /// unknown wedge starts just ahead of the robot (half-width d / 8 at
    /// d metres) and fills the corridor from 8 m on.
    fn corridor_with_wedge() -> NavGrid {
        let (len, half) = (240usize, 20usize);
        let mut rows = vec!["#".repeat(len)];
        for r in 0..2 * half {
            let off = (r as f64 + 0.5 - half as f64).abs() * 0.05;
            let row: String = (0..len)
                .map(|c| {
                    let d = (c as f64 + 0.5) * 0.05 - 0.5;
                    if d > 0.3 && off < d / 8.0 {
                        '?'
                    } else {
                        '.'
                    }
                })
                .collect();
            rows.push(row);
        }
        rows.push("#".repeat(len));
        let rows: Vec<&str> = rows.iter().map(String::as_str).collect();
        NavGrid::from_rows(&rows, 0.05)
    }

    #[test]
    fn a_wedge_of_unknown_starting_at_the_robot_sends_it_metres_ahead_not_to_its_nose() {
        let g = corridor_with_wedge();
        let mut e = Explorer::new(ExploreParams::default());
        let pose = Pose2::new(0.5, 1.05, 0.0);
        let plan = e.step(&input(0.0, pose, &g));
        let goal = plan.goal().expect("a goal");
        // The wedge's border is a frontier from 0.3 m ahead of the robot
        // on; arriving within 0.35 m of a target there would show nothing
        // new. The target lies well down the corridor.
        assert!(goal.0 - pose.x_m > 2.0, "{goal:?}");
        assert_eq!(e.stats().frontiers, 1);
    }

    #[test]
    fn the_tour_starts_with_the_frontier_that_saves_the_trip_back() {
        // A corridor 10 m long, known throughout; targets at x = 2 m and
        // 6 m on its middle line. The robot's first legs to them cost 2 and
        // 6 (it stands at the west end).
        let rows: Vec<String> = (0..42)
            .map(|r| {
                let c = if r == 0 || r == 41 { '#' } else { '.' };
                std::iter::repeat_n(c, 200).collect()
            })
            .collect();
        let rows: Vec<&str> = rows.iter().map(String::as_str).collect();
        let g = NavGrid::from_rows(&rows, 0.05);
        let p = ExploreParams::default();
        let cp = CostParams {
            radius_m: p.radius_m,
            soft_weight: p.soft_weight,
            soft_band_m: p.soft_band_m,
        };
        let at = |x: f64| g.index_of(x, 1.025).expect("in the corridor");
        let targets = [at(2.0), at(6.0)];
        // Home at the east end: the near target first, then the far one,
        // then home (2 + 4 + 3 = 9); the far one first must come back for
        // the near one and go all the way again (6 + 4 + 7 = 17).
        let t = tour_costs(&g, &cp, &[2.0, 6.0], &targets, Some(at(9.0)), &Later::NONE);
        assert!(
            (t[0] - 9.0).abs() < 0.3 && (t[1] - 17.0).abs() < 0.3,
            "{t:?}"
        );
        // Home at the west end, behind the robot: going on to the far one
        // and taking the near one on the way home costs no more than the
        // other way round (6 + 4 + 2 = 12 against 2 + 4 + 6 = 12).
        let t = tour_costs(&g, &cp, &[2.0, 6.0], &targets, Some(at(0.3)), &Later::NONE);
        assert!(
            (t[0] - t[1]).abs() < 0.3 && (t[0] - 12.0).abs() < 0.4,
            "{t:?}"
        );
        // No home: an open path.
        let t = tour_costs(&g, &cp, &[2.0, 6.0], &targets, None, &Later::NONE);
        assert!(
            (t[0] - 6.0).abs() < 0.3 && (t[1] - 10.0).abs() < 0.3,
            "{t:?}"
        );
    }

    /// A corridor 2 m wide running east, its floor known for 6 m and its
    /// walls for 8 m (the laser sees them further than it clears the
    /// floor on the corridor's axis), with a 0.9 m door in its north wall at
    /// x 2 .. 2.9 m into a room (x 0.55 .. 4.95 m) known for its first 2 m
    /// and unknown beyond.
    fn corridor_passing_a_room() -> NavGrid {
        let mut rows = vec!["#".repeat(160) + &"?".repeat(40)];
        for _ in 0..40 {
            rows.push(".".repeat(120) + &"?".repeat(80));
        }
        rows.push("#".repeat(40) + &".".repeat(18) + &"#".repeat(102) + &"?".repeat(40));
        for _ in 0..40 {
            rows.push("?".repeat(10) + "#" + &".".repeat(88) + "#" + &"?".repeat(101));
        }
        for _ in 0..40 {
            rows.push("?".repeat(200));
        }
        let rows: Vec<&str> = rows.iter().map(String::as_str).collect();
        NavGrid::from_rows(&rows, 0.05)
    }

    #[test]
    fn a_corridor_is_a_passage_a_hall_by_its_wall_or_a_person_by_a_wall_is_not() {
        // 6 m x 6 m known: a wall along the south edge (row 0); a corridor
        // wall at y = 2.05 m from x = 0 to 4 m; a person (0.5 m blob) at
        // x 4.75 .. 5.25 m, y 1.0 .. 1.5 m.
        let rows: Vec<String> = (0..120)
            .map(|r| {
                (0..120)
                    .map(|c| {
                        let person = (95..105).contains(&c) && (20..30).contains(&r);
                        if r == 0 || (r == 41 && c < 80) || person {
                            '#'
                        } else {
                            '.'
                        }
                    })
                    .collect()
            })
            .collect();
        let rows: Vec<&str> = rows.iter().map(String::as_str).collect();
        let g = NavGrid::from_rows(&rows, 0.05);
        let cell = |x: f64, y: f64| g.index_of(x, y).expect("inside");
        // Between the two walls, 2 m apart.
        assert!(in_passage(&g, cell(2.0, 1.0), 2.4));
        // Beside the south wall alone, 4 m on.
        assert!(!in_passage(&g, cell(2.0, 4.0), 2.4));
        // Between the south wall and the person: the way is 1 m wide there
        // but not a metre either side.
        assert!(!in_passage(&g, cell(5.0, 0.5), 2.4));
    }

    #[test]
    fn passing_a_room_the_robot_enters_it_before_going_on_along_the_corridor() {
        let g = corridor_passing_a_room();
        // At the door, facing east along the corridor.
        let pose = Pose2::new(2.45, 1.0, 0.0);
        let goal_with = |p: ExploreParams| {
            let mut e = Explorer::new(p);
            let plan = e.step(&input(0.0, pose, &g));
            assert_eq!(e.stats().frontiers, 2);
            plan.goal().expect("a goal")
        };
        // Over the known floor alone, the corridor's end first and the room
        // on the way back is the cheaper tour (no turn into the door now).
        let plain = goal_with(ExploreParams {
            leads_on_m: 0.0,
            ..ExploreParams::default()
        });
        assert!(plain.0 > 5.0 && plain.1 < 2.0, "{plain:?}");
        // The corridor's frontier leads on (the robot may not come back this
        // way): the room first.
        let goal = goal_with(ExploreParams::default());
        assert!(goal.1 > 2.5, "{goal:?}");
    }

    #[test]
    fn a_goal_without_progress_is_given_up_and_with_none_left_the_robot_goes_home() {
        let g = corridor(3.0);
        let mut e = Explorer::new(ExploreParams::default());
        let pose = Pose2::new(1.5, 1.05, 0.0);
        let first = e.step(&input(0.0, pose, &g));
        assert_eq!(first.state, ExploreState::Exploring);
        // The robot never moves: after the timeout the frontier is given up;
        // it was the only one, so the plan leads home.
        let later = e.step(&input(21.0, pose, &g));
        assert_eq!(e.stats().given_up_no_progress, 1);
        assert_eq!(later.state, ExploreState::Returning);
        let home = later.goal().expect("home");
        assert_eq!(home, (0.0, 0.0));
        // At home: explored, and it stays so.
        let done = e.step(&input(30.0, Pose2::new(0.1, 0.1, 0.0), &g));
        assert_eq!(done.state, ExploreState::Explored);
        assert!(done.path.is_empty());
        assert!(e.stats().home_reached);
        let after = e.stats().explored_after_s.expect("done");
        assert!((after - 30.0).abs() < 1e-9, "{after}");
        let after = e.step(&input(31.0, Pose2::new(3.0, 1.0, 0.0), &g));
        assert_eq!(after.state, ExploreState::Explored);
    }

    #[test]
    fn a_stuck_report_gives_the_goal_up_at_once() {
        let g = corridor(3.0);
        let mut e = Explorer::new(ExploreParams::default());
        let pose = Pose2::new(1.5, 1.05, 0.0);
        e.step(&input(0.0, pose, &g));
        let mut inp = input(1.0, pose, &g);
        inp.stuck_events = 1;
        let p = e.step(&inp);
        assert_eq!(e.stats().given_up_stuck, 1);
        assert_eq!(p.state, ExploreState::Returning);
    }

    #[test]
    fn stuck_far_from_the_goal_sets_it_aside_for_a_while_and_twice_gives_it_up() {
        let g = corridor(3.0);
        let mut e = Explorer::new(ExploreParams::default());
        let pose = Pose2::new(0.5, 1.05, 0.0);
        let first = e.step(&input(0.0, pose, &g)).goal().expect("a goal");
        let mut inp = input(1.0, pose, &g);
        inp.stuck_events = 1;
        let p = e.step(&inp);
        // 2.5 m from its goal: set aside, not listed for good.
        assert_eq!((e.stats().set_aside, e.given_up().len()), (1, 0));
        assert_ne!(p.state, ExploreState::Exploring, "{p:?}");
        // Back once the goal's timeout is over (the way home found it).
        let mut t = 2.0;
        let back = loop {
            let mut inp = input(t, pose, &g);
            inp.stuck_events = 1;
            let p = e.step(&inp);
            if let (ExploreState::Exploring, Some(goal)) = (p.state, p.goal()) {
                break (t, goal);
            }
            t += 1.0;
            assert!(t < 30.0, "the goal never came back: {p:?}");
        };
        assert!(back.0 > 20.0, "back after {} s, before its timeout", back.0);
        assert!((back.1 .0 - first.0).hypot(back.1 .1 - first.1) < 0.1);
        // Stuck on the way to it again: given up for good.
        let mut inp = input(back.0 + 1.0, pose, &g);
        inp.stuck_events = 2;
        e.step(&inp);
        assert_eq!((e.stats().set_aside, e.given_up().len()), (1, 1));
        // Stuck within a metre of a goal gives it up at once.
        let mut e = Explorer::new(ExploreParams::default());
        let near = Pose2::new(2.3, 1.05, 0.0);
        e.step(&input(0.0, near, &g));
        let mut inp = input(1.0, near, &g);
        inp.stuck_events = 1;
        e.step(&inp);
        assert_eq!((e.stats().set_aside, e.given_up().len()), (0, 1));
    }

    #[test]
    fn arriving_at_a_frontier_that_stays_asks_for_a_sweep_then_gives_it_up() {
        let g = corridor(3.0);
        let mut e = Explorer::new(ExploreParams::default());
        let pose = Pose2::new(2.9, 1.0, 0.0);
        let p = e.step(&input(0.0, pose, &g));
        assert!(p.sweep.is_some(), "{p:?}");
        let p2 = e.step(&input(5.0, pose, &g));
        assert_eq!(p2.sweep, p.sweep, "the same sweep, not a new one");
        let p3 = e.step(&input(11.0, pose, &g));
        assert_eq!(e.stats().given_up_unseen, 1);
        // What is left of that frontier is at least the listing's radius
        // away (or there is none and the robot goes home).
        let gone = e.given_up()[0];
        let next = p3.goal().expect("a goal or home");
        assert!(
            (next.0 - gone.0).hypot(next.1 - gone.1) >= 0.6 - 1e-9,
            "{p3:?} {gone:?}"
        );
        assert_ne!(p3.sweep, p.sweep);
    }

    #[test]
    fn the_nearer_of_two_frontiers_wins_and_is_kept_against_a_slightly_better_one() {
        // Known 2 m of a corridor both ways from x = 3: frontiers at x = 1
        // (west) and x = 5 (east).
        let len = 120;
        let mut rows = Vec::new();
        let line = |c: char| "?".repeat(20) + &c.to_string().repeat(80) + &"?".repeat(len - 100);
        rows.push(line('#'));
        for _ in 0..40 {
            rows.push(line('.'));
        }
        rows.push(line('#'));
        let rows: Vec<&str> = rows.iter().map(String::as_str).collect();
        let g = NavGrid::from_rows(&rows, 0.05);
        let mut e = Explorer::new(ExploreParams::default());
        // Facing east, a little east of the middle.
        let p = e.step(&input(0.0, Pose2::new(3.2, 1.05, 0.0), &g));
        assert!(p.goal().expect("goal").0 > 4.0, "{:?}", p.goal());
        // A little west of the middle, still facing east: the east goal is
        // kept (hysteresis) although the west one is now slightly nearer.
        let p = e.step(&input(1.0, Pose2::new(2.8, 1.05, 0.0), &g));
        assert!(p.goal().expect("goal").0 > 4.0, "{:?}", p.goal());
    }

    #[test]
    fn going_to_and_fro_between_two_goals_runs_down_both_clocks() {
        // The corridor of the test above: frontiers at x = 1 and x = 5.
        let len = 120;
        let line = |c: char| "?".repeat(20) + &c.to_string().repeat(80) + &"?".repeat(len - 100);
        let mut rows = vec![line('#')];
        rows.extend((0..40).map(|_| line('.')));
        rows.push(line('#'));
        let rows: Vec<&str> = rows.iter().map(String::as_str).collect();
        let g = NavGrid::from_rows(&rows, 0.05);
        let mut e = Explorer::new(ExploreParams::default());
        // Something turns the robot back every 2 s: 0.7 m from the west
        // frontier facing it, then 0.7 m from the east one facing it. Each
        // time the frontier ahead wins, and neither ever comes nearer.
        let mut goals = Vec::new();
        for k in 0..30 {
            let pose = if k % 2 == 0 {
                Pose2::new(1.7, 1.05, PI)
            } else {
                Pose2::new(4.3, 1.05, 0.0)
            };
            for j in 0..2 {
                let p = e.step(&input(f64::from(2 * k + j), pose, &g));
                if let Some(goal) = p.goal() {
                    goals.push(goal.0 > 3.0);
                }
            }
        }
        // It went to and fro (the premise), both goals came back with their
        // clocks, and a goal was given up for want of progress once its
        // clock, not reset by the switches, ran past goal_timeout (20 s).
        assert!(
            goals.windows(2).filter(|w| w[0] != w[1]).count() >= 8,
            "{goals:?}"
        );
        let st = e.stats();
        assert!(st.goals_resumed >= 6, "{st:?}");
        assert!(st.given_up_no_progress >= 1, "{st:?}");
        assert!(st.goals <= 4, "{st:?}");
    }

    #[test]
    fn a_near_tie_at_the_tour_s_tail_does_not_turn_with_the_robot() {
        // An open floor 30 m square (0.2 m cells), the robot in its middle;
        // six frontiers round it within 3-6 m and two 12 m away, east and
        // west, tied but for the turn towards them: the tour has room for
        // seven, so the robot's heading alone decides which far one is in.
        let n = 150;
        let mut rows = vec!["#".repeat(n)];
        rows.extend((0..n - 2).map(|_| "#".to_string() + &".".repeat(n - 2) + "#"));
        rows.push("#".repeat(n));
        let rows: Vec<&str> = rows.iter().map(String::as_str).collect();
        let g = NavGrid::from_rows(&rows, 0.2);
        let (cx, cy) = (15.1, 15.1);
        let near = [
            (3.0, 0.4),
            (4.0, 1.3),
            (3.5, 2.2),
            (5.0, 3.1),
            (6.0, 4.0),
            (4.5, 5.0),
        ];
        let far = [(12.0, 0.0), (12.0, PI)];
        let found: Vec<Frontier> = near
            .iter()
            .chain(far.iter())
            .map(|&(r, a): &(f64, f64)| {
                let (x, y) = (cx + r * a.cos(), cy + r * a.sin());
                Frontier {
                    cells: 10,
                    length_m: 1.0,
                    target: g.index_of(x, y).expect("on the floor"),
                    cost_m: r,
                    centroid: (x, y),
                }
            })
            .collect();
        let mut e = Explorer::new(ExploreParams::default());
        let mut sets = Vec::new();
        let mut goals = Vec::new();
        for k in 0..6 {
            // Facing east, then west, then east...
            let heading = if k % 2 == 0 { 0.0 } else { PI };
            let pose = Pose2::new(cx, cy, heading);
            let best = e.choose(&g, &found, &pose, None).expect("a goal");
            let goal_at = g.centre(best.target);
            e.track(at(k as f64), goal_at, best.cost_m);
            let mut set = e.last_tour.clone();
            set.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
            sets.push(set);
            goals.push(best.target);
        }
        // Whichever far frontier the first heading let in stays in.
        assert!(sets.iter().all(|s| *s == sets[0]), "{sets:?}");
        assert!(goals.iter().all(|&t| t == goals[0]), "{goals:?}");
    }

    /// A corridor 2 m wide and 6 m long, all known, with a pocket of
    /// `hole` × `hole` unknown cells in its middle, and a doorway in its
    /// north wall at x 1 .. 2 m into a room of `room_m` unknown metres.
    fn corridor_with_hole_and_door(hole: usize, room_m: f64) -> NavGrid {
        let len = 120;
        let room = (room_m / 0.05) as usize;
        let mut rows = Vec::new();
        rows.push("#".repeat(len));
        for y in 0..40 {
            let mut r: Vec<u8> = ".".repeat(len).into_bytes();
            if (20 - hole / 2..20 - hole / 2 + hole).contains(&y) {
                for c in r.iter_mut().skip(80).take(hole) {
                    *c = b'?';
                }
            }
            rows.push(String::from_utf8(r).expect("ascii"));
        }
        // North wall with the doorway, then the room (walled, unknown).
        rows.push("#".repeat(20) + &".".repeat(20) + &"#".repeat(len - 40));
        for _ in 0..room {
            rows.push("#".to_string() + &"?".repeat(58) + "#");
        }
        rows.push("#".repeat(60));
        let rows: Vec<&str> = rows.iter().map(String::as_str).collect();
        NavGrid::from_rows(&rows, 0.05)
    }

    #[test]
    fn a_small_pocket_of_unknown_inside_known_floor_is_no_frontier_a_room_is() {
        let reach_of = |g: &NavGrid| {
            let start = g
                .nearest_traversable(0.5, 1.0, 0.203, 0.5)
                .expect("the robot's cell");
            planner::search(
                g,
                start,
                &CostParams {
                    radius_m: 0.203,
                    soft_weight: 2.0,
                    soft_band_m: 0.2,
                },
            )
        };
        // A pocket of 10 × 10 cells (0.25 m²) at x 4 .. 4.5: a person's
        // shadow. The room behind the doorway (3 m deep, closed) is the
        // only frontier.
        let g = corridor_with_hole_and_door(10, 3.0);
        let found = frontiers(&g, &reach_of(&g), 6, |_| false);
        assert_eq!(found.len(), 1, "{found:?}");
        let (x, y) = found[0].centroid;
        assert!((1.0..2.0).contains(&x) && y > 1.9, "{found:?}");
        // A pocket of 30 × 30 cells (2.25 m²) is unexplored floor.
        let g = corridor_with_hole_and_door(30, 3.0);
        let found = frontiers(&g, &reach_of(&g), 6, |_| false);
        assert_eq!(found.len(), 2, "{found:?}");
        assert!(found.iter().any(|f| (3.9..5.6).contains(&f.centroid.0)));
        // A recess 2.9 m × 0.2 m (0.58 m²) behind the doorway is a pocket
        // too.
        let g = corridor_with_hole_and_door(10, 0.2);
        let found = frontiers(&g, &reach_of(&g), 6, |_| false);
        assert!(found.is_empty(), "{found:?}");
    }

    #[test]
    fn a_start_cut_off_by_a_copy_of_its_wall_is_reached_as_near_as_the_map_lets() {
        // Everything known; a wall 0.05 m thick at x 0.5 .. 0.55 closes the
        // start (0, 0) into a pocket, as a pose that drifted draws the start's
        // end wall a second time. The robot is east of it.
        let rows: Vec<String> = (0..40)
            .map(|_| ".".repeat(10) + "#" + &".".repeat(50))
            .collect();
        let rows: Vec<&str> = rows.iter().map(String::as_str).collect();
        let g = NavGrid::from_rows(&rows, 0.05);
        let mut e = Explorer::new(ExploreParams::default());
        let first = e.step(&input(0.0, Pose2::new(2.0, 1.0, 0.0), &g));
        assert_eq!(first.state, ExploreState::Returning);
        // The plan leads to the reached cell nearest the start (0.75 m east
        // of it: the wall plus the robot's radius), then on to the start.
        let p = e.step(&input(1.0, Pose2::new(2.0, 1.0, 0.0), &g));
        assert_eq!(p.goal(), Some((0.0, 0.0)), "{p:?}");
        let end = p.path[p.path.len() - 2];
        assert!((end.0 - 0.775).abs() < 1e-9 && end.1 < 0.1, "{p:?}");
        // Standing there is home.
        let done = e.step(&input(20.0, Pose2::new(0.8, 0.05, PI), &g));
        assert_eq!(done.state, ExploreState::Explored);
        assert!(e.stats().home_reached);
    }
}
