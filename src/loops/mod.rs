//! Loop closure: what the paper's incremental matcher cannot do, revise
//! past poses once the robot recognises a place it has mapped before.
//!
//! Owns the back end of the mapping (`docs/loops.md`): the key scans (a
//! scan becomes a node of the pose graph when the robot has moved
//! `node_min_travel_m` or turned `node_min_turn_deg` since the last node)
//! with the sonar sweeps taken after each, grouped into submaps of
//! `submap_nodes` consecutive nodes; the search for loops (each new node
//! against the finished submaps near its estimate but far back along the
//! trajectory, by [`correlative`] branch and bound in a window sized by the
//! drift the graph allows); their verification; the pose graph
//! ([`crate::graph`]) and when it is optimised; and the redraw of m_l and
//! m_f from the optimised poses. [`front`] is the mapping thread's side.
//!
//! A submap is searched only when one of its nodes, near the node's
//! estimate, faced the same way (`max_view_*`: the laser sees 180°). A
//! candidate becomes a loop only when (1) its score reaches `min_score`;
//! (2) no pose at least `ambiguity_distance_m` away scores within
//! `ambiguity_margin` of it (a corridor, or a row of identical rooms, has
//! such a second peak); (3) the correction it implies lies inside the
//! window, i.e. within three standard deviations of the drift accrued
//! along the graph's shortest path between the two places; (4) neither
//! the scan's beams pass through the submap's walls nor the submap's
//! beams through the scan's ([`MatchGrid::crossings`], both ways); (4b) the
//! frontend's matcher, run against a local map of the submap's scans,
//! finds the same pose within `refine_max_*` (it also refines it and gives
//! the edge its information); (5) a
//! correction larger than `confirm_above_m` is confirmed by a second
//! candidate from a node `confirm_min_separation_m` away implying the
//! same correction; (6) after the optimisation the loop is not the edge
//! the solution contradicts most beyond `reject_mahalanobis`. Every
//! refusal is counted by reason.
//!
//! Never touches the disk, never reads a clock but for the reports'
//! durations, and is deterministic: the same scans in the same order give
//! the same graph, loops and poses.

pub mod correlative;
pub mod front;
pub mod kept;
pub mod state;

use std::cmp::Reverse;
use std::collections::{BinaryHeap, VecDeque};
use std::sync::Arc;
use std::time::Instant;

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use crate::graph::{self, Edge, EdgeKind, SolveOptions};
use crate::hal::sample::{wrap_angle, LaserScan, Pose2, SonarSweep, Stamp};
use crate::mapping::{Mapper, MapperConfig};
use crate::matching::local_map::LocalMap;
use crate::matching::search::{self, Prior, Window};
use crate::matching::{scan_points, scan_points_with_normals, surface_points, MatcherConfig};
use correlative::{MatchGrid, SearchWindow};
pub use kept::{KeptReadings, KeptScan};
pub use state::{GraphDelta, GraphState, KeptSweep, NodeInput};

/// `[loops]`: loop closure's settings.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoopsConfig {
    /// Off: the paper's behaviour (no pose is ever revised). Off by
    /// default: with the frontend's 1000-scan local map, measured loop
    /// closure does not yet beat the frontend alone (`docs/loops.md`,
    /// "Why off by default").
    pub enabled: bool,
    /// A scan becomes a node after this much travel ...
    pub node_min_travel_m: f64,
    /// ... or this much turn since the last node.
    pub node_min_turn_deg: f64,
    /// Consecutive nodes per submap.
    pub submap_nodes: usize,
    /// A submap is searched only once the trajectory has gone this far
    /// past its last node (closer, the sequential edges hold it already).
    pub min_path_gap_m: f64,
    /// ... and only when the node's estimate is within this distance of the
    /// submap's centre.
    pub max_distance_m: f64,
    /// ... and only when one of its nodes, no farther than
    /// `max_view_distance_m` from the node's estimate, faced within
    /// `max_view_turn_deg` of its heading (the laser sees 180°: what is
    /// seen from elsewhere, or facing away, shares too little to match).
    pub max_view_turn_deg: f64,
    pub max_view_distance_m: f64,
    /// Of those, the nearest this many are searched.
    pub max_submaps_per_node: usize,
    /// A node made while the robot turned faster than this is not
    /// searched: the scan's stamp is good to a few tens of milliseconds,
    /// which at a fast turn is a degree or more of heading, and a loop
    /// from it would bend the graph by that much.
    pub search_max_turn_rate_deg_s: f64,
    /// Only every this many nodes is searched ...
    pub search_every_nodes: usize,
    /// ... and a submap not again for this many nodes after a loop to it
    /// was accepted.
    pub submap_rest_nodes: usize,
    /// Points the scans give the search, thinned to this spacing.
    pub point_spacing_m: f64,
    /// The match grid's cell and the width of its Gaussian.
    pub cell_size_m: f64,
    pub grid_sigma_m: f64,
    /// Levels of the precomputed grids (box widths up to 2^(depth−1)).
    pub search_depth: usize,
    /// Drift the graph allows per metre of its shortest path between two
    /// places (σ), plus a floor; the window is 3σ, within the bounds.
    pub drift_xy_per_m: f64,
    pub drift_xy_m: f64,
    pub drift_theta_deg_per_m: f64,
    pub drift_theta_deg: f64,
    pub window_min_xy_m: f64,
    pub window_max_xy_m: f64,
    pub window_min_theta_deg: f64,
    pub window_max_theta_deg: f64,
    /// Mean grid value of the scan's points the best pose must reach, 0..1.
    pub min_score: f64,
    /// A second peak this far away ...
    pub ambiguity_distance_m: f64,
    /// ... scoring within this of the best makes the match ambiguous.
    pub ambiguity_margin: f64,
    /// At the best pose, a beam of the scan may not pass through what the
    /// submap saw more than this before its own end ...
    pub crossing_margin_m: f64,
    /// ... for more than this part of the beams cast.
    pub max_crossing_fraction: f64,
    /// Corrections larger than this need a second, agreeing candidate ...
    pub confirm_above_m: f64,
    /// ... from a node at least this far along the trajectory from the
    /// first (its neighbour sees the same thing and confirms nothing).
    pub confirm_min_separation_m: f64,
    /// Two candidates agree when their corrections differ by less than this.
    pub agree_xy_m: f64,
    pub agree_theta_deg: f64,
    /// Pending candidates expire after this many nodes.
    pub confirm_within_nodes: usize,
    /// Loop edges' σ (the information is their inverse square).
    pub loop_sigma_xy_m: f64,
    pub loop_sigma_theta_deg: f64,
    /// Sequential edges' σ: a floor plus a part of the step.
    pub seq_sigma_xy_m: f64,
    pub seq_sigma_xy_per_m: f64,
    pub seq_sigma_theta_deg: f64,
    pub seq_sigma_theta_per_rad: f64,
    /// The matcher's information (its Gauss-Newton Hessian) counted at
    /// this fraction, for sequential and loop edges alike: neighbouring
    /// points' errors are not independent, so the Hessian claims more
    /// than the scan knows.
    pub scan_information_scale: f64,
    /// The frontend matches each scan against a local map of the scans
    /// of the last `frontend_memory_m` of travel or so: within that reach
    /// two poses are tied by the same map, not by a chain of steps. Each
    /// node gets edges to the nodes 2, 4, 8, ... `memory_max_span_nodes`
    /// back while they lie within that reach (information from the two
    /// matches, as for the step; node k only to k − 2ⁱ where 2ⁱ divides
    /// k), so the graph is as stiff as the frontend was. 0 m: steps only.
    pub frontend_memory_m: f64,
    pub memory_max_span_nodes: usize,
    /// A loop found by the correlative search is refined by the
    /// frontend's matcher against the submap within this window ...
    pub refine_window_xy_m: f64,
    pub refine_window_theta_deg: f64,
    /// ... and refused when the refinement moves it farther than this
    /// (the two matchers disagree: the match is not pinned).
    pub refine_max_shift_m: f64,
    pub refine_max_turn_deg: f64,
    /// Huber's threshold (Mahalanobis distance) on loop edges.
    pub huber_delta: f64,
    /// After a solve, the most contradicted loop beyond this is dropped.
    pub reject_mahalanobis: f64,
    /// Levenberg-Marquardt iterations per solve.
    pub max_iterations: usize,
    /// Sonar sweeps kept for the redraw per node (later ones at the same
    /// node are left out).
    pub max_sweeps_per_node: usize,
    /// Redraw the maps from scratch once a node has moved this far (or
    /// turned `redraw_min_turn_deg`) since it was drawn.
    pub redraw_min_move_m: f64,
    pub redraw_min_turn_deg: f64,
    /// While running, redraw the live maps (the ones the planner and the
    /// fused map's users read) from scratch once a solve has moved a node
    /// this far from where they drew it (`sim` and `run`; a replay
    /// redraws at the end only). Off by default: measured on the 100 m
    /// floor it has not paid yet (`docs/loops.md`).
    pub redraw_live: bool,
    pub redraw_live_min_move_m: f64,
}

impl Default for LoopsConfig {
    fn default() -> Self {
        LoopsConfig {
            enabled: false,
            node_min_travel_m: 0.2,
            node_min_turn_deg: 10.0,
            submap_nodes: 15,
            min_path_gap_m: 8.0,
            max_distance_m: 10.0,
            max_view_turn_deg: 60.0,
            max_view_distance_m: 3.0,
            max_submaps_per_node: 3,
            search_max_turn_rate_deg_s: 10.0,
            search_every_nodes: 2,
            submap_rest_nodes: 10,
            point_spacing_m: 0.1,
            cell_size_m: 0.05,
            grid_sigma_m: 0.05,
            search_depth: 6,
            drift_xy_per_m: 0.02,
            drift_xy_m: 0.1,
            drift_theta_deg_per_m: 0.2,
            drift_theta_deg: 2.0,
            window_min_xy_m: 0.5,
            window_max_xy_m: 4.0,
            window_min_theta_deg: 5.0,
            window_max_theta_deg: 30.0,
            min_score: 0.65,
            ambiguity_distance_m: 0.25,
            ambiguity_margin: 0.05,
            crossing_margin_m: 0.15,
            max_crossing_fraction: 0.015,
            confirm_above_m: 0.05,
            confirm_min_separation_m: 1.0,
            agree_xy_m: 0.1,
            agree_theta_deg: 1.0,
            confirm_within_nodes: 30,
            loop_sigma_xy_m: 0.05,
            loop_sigma_theta_deg: 1.0,
            seq_sigma_xy_m: 0.01,
            seq_sigma_xy_per_m: 0.02,
            seq_sigma_theta_deg: 0.3,
            seq_sigma_theta_per_rad: 0.02,
            scan_information_scale: 1.0,
            frontend_memory_m: 100.0,
            memory_max_span_nodes: 512,
            refine_window_xy_m: 0.15,
            refine_window_theta_deg: 3.0,
            refine_max_shift_m: 0.1,
            refine_max_turn_deg: 3.0,
            huber_delta: 2.0,
            reject_mahalanobis: 5.0,
            max_iterations: 20,
            max_sweeps_per_node: 8,
            redraw_min_move_m: 0.025,
            redraw_min_turn_deg: 0.2,
            redraw_live: false,
            redraw_live_min_move_m: 0.1,
        }
    }
}

/// Counts and times for the summary (and a state file, which carries
/// them over a restart).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct LoopStats {
    pub nodes: u64,
    pub submaps: u64,
    /// Nodes not searched because the robot turned fast there.
    pub searches_skipped_turning: u64,
    /// Node × submap pairs searched.
    pub loops_tried: u64,
    pub loops_accepted: u64,
    /// Refused, all reasons together ...
    pub loops_rejected: u64,
    /// ... no pose scored `min_score` ...
    pub rejected_score: u64,
    /// ... a second peak almost as good ...
    pub rejected_ambiguous: u64,
    /// ... beams of the scan through the submap's walls ...
    pub rejected_crossing: u64,
    /// ... a large correction never confirmed ...
    pub rejected_unconfirmed: u64,
    /// ... the refinement moved it too far or found no match ...
    pub rejected_refine: u64,
    /// ... dropped after a solve as the edge most contradicted.
    pub rejected_after_solve: u64,
    pub optimisations: u64,
    pub optimisation_ms_total: f64,
    pub optimisation_ms_max: f64,
    pub optimisation_ms_last: f64,
    pub search_ms_total: f64,
    /// Full redraws of both maps and their total time.
    pub redraws: u64,
    pub redraw_ms_total: f64,
    /// Of `redraws`, those of the live maps while running.
    pub live_redraws: u64,
    /// How far the last optimisation moved the newest node, metres.
    pub last_correction_m: f64,
    /// Sweeps past `max_sweeps_per_node`, not kept.
    pub sweeps_not_kept: u64,
    /// What the back end holds (key scans, their points, kept sweeps,
    /// cached match grids, edges), bytes, as of the last report.
    pub memory_bytes: u64,
}

/// A key scan: a node of the graph.
#[derive(Clone, Debug)]
struct Node {
    stamp: Stamp,
    /// The frontend's estimate when the node was made.
    online: Pose2,
    /// The matcher's information about `online` (map frame).
    information: Matrix3<f64>,
    /// The scan, kept compactly: [`KeptScan::scan`] gives it back.
    scan: Arc<KeptScan>,
    /// Path length along the online trajectory up to here.
    path_m: f64,
    /// How fast the robot turned since the previous node, rad/s.
    turn_rate_radps: f64,
}

/// Consecutive nodes `first..end`, matched in the frame of `first`.
#[derive(Clone, Copy, Debug)]
struct Submap {
    first: usize,
    end: usize,
}

/// A verified candidate waiting for a second, agreeing one.
#[derive(Clone, Copy, Debug)]
struct Pending {
    node: usize,
    edge: Edge,
    /// Correction it implies: where node `node` must move, as
    /// (new ∘ old⁻¹).
    correction: Pose2,
}

/// The optimised poses of the first `poses.len()` nodes, handed to the
/// mapping thread, with the graph they solve (what a state file needs to
/// continue it: [`state`]).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Solution {
    /// Increases with every optimisation.
    pub generation: u64,
    pub poses: Vec<Pose2>,
    /// Every edge of the graph at the solve, in the back end's order.
    pub edges: Arc<Vec<Edge>>,
    /// Per submap, the newest node a loop to it was accepted from.
    pub last_loop: Arc<Vec<Option<usize>>>,
}

/// What was recorded, in order (scans and sweeps interleave).
#[derive(Clone, Copy, Debug)]
enum Record {
    Node(usize),
    Sweep(usize),
}

/// The back end: nodes, submaps, graph, loop search, redraw.
pub struct Backend {
    cfg: LoopsConfig,
    matcher: MatcherConfig,
    nodes: Vec<Node>,
    /// Current estimates, one per node.
    estimates: Vec<Pose2>,
    edges: Vec<Edge>,
    submaps: Vec<Submap>,
    /// Per submap, the newest node a loop to it was accepted from.
    last_loop: Vec<Option<usize>>,
    /// Grids of recently searched submaps (index, grid), newest last.
    grids: VecDeque<(usize, Arc<MatchGrid>)>,
    sweeps: Vec<KeptSweep>,
    records: Vec<Record>,
    /// Nodes whose loop search is still to do.
    queue: VecDeque<usize>,
    pending: Vec<Pending>,
    /// A loop was accepted since the last optimisation.
    dirty: bool,
    generation: u64,
    stats: LoopStats,
    /// Poses each node was drawn at in the redrawn maps.
    drawn: Vec<Pose2>,
    /// Poses each node was drawn at in the live maps (its online pose, or
    /// where the last live redraw put it).
    live: Vec<Pose2>,
    redrawn: Option<Mapper>,
    /// Records already drawn into `redrawn`.
    drawn_records: usize,
}

/// Draws `records` (nodes' scans and their sweeps, in the order they came)
/// into `mapper`, node k at `poses[k]`.
fn draw_records(
    mapper: &mut Mapper,
    nodes: &[Node],
    sweeps: &[KeptSweep],
    records: &[Record],
    poses: &[Pose2],
) {
    // The scan of the node last drawn (its sweeps follow it), as it came.
    let mut scan: Option<(usize, LaserScan)> = None;
    let scan_of = |last: Option<(usize, LaserScan)>, k: usize| match last {
        Some((n, s)) if n == k => s,
        _ => nodes[k].scan.scan(),
    };
    for r in records {
        match *r {
            Record::Node(k) => {
                let s = scan_of(scan.take(), k);
                mapper.integrate_laser(&s, &poses[k]);
                scan = Some((k, s));
            }
            Record::Sweep(i) => {
                let sw = &sweeps[i];
                let n = sw.node;
                let s = scan_of(scan.take(), n);
                mapper.integrate_sonar(&sw.sweep.sweep(), &poses[n], Some(&s));
                scan = Some((n, s));
            }
        }
    }
}

/// Reach of the local map a loop is refined in, metres (beams beyond it
/// are left out of the map, not the scan).
const LOOP_MAP_REACH_M: f64 = 15.0;

/// Grids kept for reuse.
const GRID_CACHE: usize = 8;
/// Largest match grid, cells (a 60 m × 60 m submap at 5 cm).
const MAX_GRID_CELLS: usize = 1_440_000;

impl Backend {
    pub fn new(cfg: LoopsConfig, matcher: MatcherConfig) -> Backend {
        Backend {
            cfg,
            matcher,
            nodes: Vec::new(),
            estimates: Vec::new(),
            edges: Vec::new(),
            submaps: Vec::new(),
            last_loop: Vec::new(),
            grids: VecDeque::new(),
            sweeps: Vec::new(),
            records: Vec::new(),
            queue: VecDeque::new(),
            pending: Vec::new(),
            dirty: false,
            generation: 0,
            stats: LoopStats::default(),
            drawn: Vec::new(),
            live: Vec::new(),
            redrawn: None,
            drawn_records: 0,
        }
    }

    pub fn config(&self) -> &LoopsConfig {
        &self.cfg
    }

    /// The counts, with the memory held now.
    pub fn stats(&self) -> LoopStats {
        LoopStats {
            memory_bytes: self.memory_bytes() as u64,
            ..self.stats.clone()
        }
    }

    /// The counts without the memory held (which takes a walk over the
    /// nodes): cheap enough for the mapping tick.
    pub fn counts(&self) -> LoopStats {
        self.stats.clone()
    }

    pub fn node_count(&self) -> usize {
        self.nodes.len()
    }

    /// Current estimate of every node.
    pub fn estimates(&self) -> &[Pose2] {
        &self.estimates
    }

    /// Every edge (sequential and accepted loops).
    pub fn edges(&self) -> &[Edge] {
        &self.edges
    }

    /// Adds a key scan at the frontend's `online` pose, with the matcher's
    /// `information` about that pose (map frame, zero when unmatched); its
    /// loop search is queued for [`step`](Self::step).
    pub fn add_node(
        &mut self,
        stamp: Stamp,
        online: Pose2,
        information: Matrix3<f64>,
        scan: Arc<KeptScan>,
    ) -> usize {
        let k = self.nodes.len();
        let turn_rate_radps = self.nodes.last().map_or(0.0, |prev| {
            let dt = stamp.0.saturating_sub(prev.stamp.0) as f64 * 1e-9;
            let turn = wrap_angle(online.theta_rad - prev.online.theta_rad).abs();
            if dt > 0.0 {
                turn / dt
            } else {
                f64::INFINITY
            }
        });
        let (estimate, path_m) = match self.nodes.last() {
            Some(prev) => {
                let z = prev.online.between(&online);
                let scans = relative_information(
                    &prev.online,
                    &prev.information,
                    &online,
                    &information,
                    self.cfg.scan_information_scale,
                );
                self.edges.push(Edge {
                    from: k - 1,
                    to: k,
                    z,
                    information: sequential_information(&self.cfg, &z) + scans,
                    kind: EdgeKind::Sequential,
                    robust: false,
                });
                (
                    self.estimates[k - 1].compose(&z),
                    prev.path_m + z.x_m.hypot(z.y_m),
                )
            }
            None => (online, 0.0),
        };
        // Edges across the frontend's memory.
        let mut span = 2;
        // Node k reaches back `span` nodes only when k is a multiple of it
        // (a skip list): any two nodes are a few edges apart, each node has
        // two such edges on average, and the factor stays sparse.
        while span <= self.cfg.memory_max_span_nodes && span <= k && k.is_multiple_of(span) {
            let j = k - span;
            let prev = &self.nodes[j];
            if path_m - prev.path_m > self.cfg.frontend_memory_m {
                break;
            }
            let info = relative_information(
                &prev.online,
                &prev.information,
                &online,
                &information,
                self.cfg.scan_information_scale,
            );
            if info.iter().any(|v| *v != 0.0) {
                self.edges.push(Edge {
                    from: j,
                    to: k,
                    z: prev.online.between(&online),
                    information: info,
                    kind: EdgeKind::Sequential,
                    robust: false,
                });
            }
            span *= 2;
        }
        self.nodes.push(Node {
            stamp,
            online,
            information,
            scan,
            path_m,
            turn_rate_radps,
        });
        self.estimates.push(estimate);
        self.records.push(Record::Node(k));
        self.stats.nodes += 1;
        match self.submaps.last_mut() {
            Some(s) if s.end - s.first < self.cfg.submap_nodes.max(1) => s.end = k + 1,
            _ => {
                self.submaps.push(Submap {
                    first: k,
                    end: k + 1,
                });
                self.last_loop.push(None);
                self.stats.submaps += 1;
            }
        }
        self.queue.push_back(k);
        k
    }

    /// Keeps a sonar sweep for the redraw; its readings' mounts are given
    /// relative to `reference`, a pose on the frontend's trajectory.
    pub fn add_sweep(&mut self, sweep: &SonarSweep, reference: &Pose2) {
        let Some(node) = self.nodes.len().checked_sub(1) else {
            return;
        };
        // A robot standing still sends sweeps for ever: at one place, the
        // first few say what the rest would (memory grows with the path
        // travelled, not with the time the run lasts).
        let at_node = self
            .sweeps
            .iter()
            .rev()
            .take_while(|s| s.node == node)
            .count();
        if at_node >= self.cfg.max_sweeps_per_node {
            self.stats.sweeps_not_kept += 1;
            return;
        }
        let rel = self.nodes[node].online.between(reference);
        let mut s = sweep.clone();
        for r in &mut s.readings {
            r.mount = rel.compose(&r.mount);
        }
        self.add_kept_sweep(KeptSweep {
            node,
            sweep: Arc::new(KeptReadings::plain(&s)),
        });
    }

    /// Keeps a sweep already placed relative to its node (the frontend
    /// keeps the sweeps: [`front::LoopFront::on_sweep`]). A sweep of a node
    /// other than the newest is left out.
    pub fn add_kept_sweep(&mut self, sweep: KeptSweep) {
        if sweep.node + 1 != self.nodes.len() {
            return;
        }
        self.records.push(Record::Sweep(self.sweeps.len()));
        self.sweeps.push(sweep);
    }

    /// Nodes whose loop search is done.
    pub fn searched(&self) -> usize {
        self.nodes.len() - self.queue.len()
    }

    /// Continues the graph `g` (a state file's) in this fresh back end:
    /// every node and sweep added again in order (their points, path
    /// lengths, submaps and sequential edges rebuilt by the code that made
    /// them), then the solution's poses and edges put in place of what
    /// was rebuilt for the nodes it covers, the later nodes chained from
    /// it as they were, the counts carried over and the nodes not yet
    /// searched queued. Refused (false, nothing changed) unless the back
    /// end is fresh and `g` is consistent ([`GraphState::check`]).
    pub fn restore(&mut self, g: &GraphState) -> bool {
        if !self.nodes.is_empty() || g.check().is_err() {
            return false;
        }
        let solved = g.solution.poses.len();
        let mut boundary = 0;
        let mut sweeps = g.sweeps.iter().peekable();
        for (k, n) in g.nodes.iter().enumerate() {
            if k == solved {
                boundary = self.edges.len();
            }
            self.add_node(n.stamp, n.online, n.information, n.scan.clone());
            while let Some(s) = sweeps.next_if(|s| s.node == k) {
                self.add_kept_sweep(s.clone());
            }
        }
        if solved == g.nodes.len() {
            boundary = self.edges.len();
        }
        if solved > 0 {
            let later = self.edges.split_off(boundary);
            self.edges = g.solution.edges.as_ref().clone();
            self.edges.extend(later);
            self.estimates[..solved].copy_from_slice(&g.solution.poses);
            for k in solved.max(1)..self.nodes.len() {
                let z = self.nodes[k - 1].online.between(&self.nodes[k].online);
                self.estimates[k] = self.estimates[k - 1].compose(&z);
            }
        }
        for (s, l) in g.solution.last_loop.iter().enumerate() {
            if let Some(slot) = self.last_loop.get_mut(s) {
                *slot = *l;
            }
        }
        self.queue.clear();
        self.queue
            .extend(g.searched.min(self.nodes.len())..self.nodes.len());
        self.generation = g.solution.generation;
        self.stats = LoopStats {
            nodes: self.stats.nodes,
            submaps: self.stats.submaps,
            memory_bytes: 0,
            ..g.stats.clone()
        };
        self.dirty = false;
        true
    }

    /// Whether a solve has ever moved the estimates off the online poses
    /// (this run's or a restored graph's): until then a redraw would draw
    /// the online maps again, from fewer scans.
    pub fn moved(&self) -> bool {
        self.generation > 0
    }

    /// True when searches or an optimisation are waiting.
    pub fn busy(&self) -> bool {
        !self.queue.is_empty() || self.dirty
    }

    /// Does the waiting work: every queued node's loop search, then one
    /// optimisation if a loop was accepted. Returns the new solution, if
    /// the poses changed.
    pub fn step(&mut self) -> Option<Solution> {
        // The nodes that came since the last step were drawn live at
        // their estimates, which only a solve changes.
        let n = self.live.len();
        self.live
            .extend(self.nodes.iter().skip(n).map(|node| node.online));
        while let Some(k) = self.queue.pop_front() {
            let t0 = Instant::now();
            self.search_node(k);
            self.stats.search_ms_total += t0.elapsed().as_secs_f64() * 1e3;
        }
        if self.dirty {
            self.dirty = false;
            return Some(self.optimise());
        }
        None
    }

    /// The final solve (more iterations) and solution.
    pub fn finish(&mut self) -> Solution {
        self.step();
        if self.stats.loops_accepted > 0 {
            let iters = self.cfg.max_iterations;
            self.cfg.max_iterations = iters.max(50);
            let s = self.optimise();
            self.cfg.max_iterations = iters;
            return s;
        }
        self.solution()
    }

    /// The current estimates as a solution.
    pub fn solution(&self) -> Solution {
        Solution {
            generation: self.generation,
            poses: self.estimates.clone(),
            edges: Arc::new(self.edges.clone()),
            last_loop: Arc::new(self.last_loop.clone()),
        }
    }

    fn optimise(&mut self) -> Solution {
        let opts = SolveOptions {
            max_iterations: self.cfg.max_iterations,
            huber_delta: self.cfg.huber_delta,
            min_relative_decrease: 1e-6,
        };
        let before = self.estimates.last().copied();
        let mut poses = self.estimates.clone();
        let (report, dropped) = graph::optimise_rejecting(
            &mut poses,
            &self.edges,
            &opts,
            self.cfg.reject_mahalanobis,
            3,
        );
        if !report.failed {
            self.estimates = poses;
            if !dropped.is_empty() {
                let mut i = 0;
                self.edges.retain(|_| {
                    let keep = !dropped.contains(&i);
                    i += 1;
                    keep
                });
                self.stats.rejected_after_solve += dropped.len() as u64;
                self.stats.loops_rejected += dropped.len() as u64;
                self.stats.loops_accepted -= (dropped.len() as u64).min(self.stats.loops_accepted);
            }
        }
        let ms = report.total_time.as_secs_f64() * 1e3;
        self.stats.optimisations += 1;
        self.stats.optimisation_ms_total += ms;
        self.stats.optimisation_ms_max = self.stats.optimisation_ms_max.max(ms);
        self.stats.optimisation_ms_last = ms;
        if let (Some(b), Some(a)) = (before, self.estimates.last()) {
            self.stats.last_correction_m = (a.x_m - b.x_m).hypot(a.y_m - b.y_m);
        }
        // Submap grids are drawn from the estimates: they moved.
        self.grids.clear();
        self.generation += 1;
        self.solution()
    }

    /// Searches node `k` against every eligible finished submap.
    fn search_node(&mut self, k: usize) {
        self.expire_pending(k);
        if !k.is_multiple_of(self.cfg.search_every_nodes.max(1)) {
            return;
        }
        if self.nodes[k].turn_rate_radps > self.cfg.search_max_turn_rate_deg_s.to_radians() {
            self.stats.searches_skipped_turning += 1;
            return;
        }
        let here = self.estimates[k];
        let path_k = self.nodes[k].path_m;
        let max_turn = self.cfg.max_view_turn_deg.to_radians();
        let mut near: Vec<(f64, usize)> = (0..self.submaps.len())
            .filter_map(|s| {
                let sm = self.submaps[s];
                let finished = sm.end - sm.first >= self.cfg.submap_nodes.max(1) && sm.end <= k;
                if !finished || path_k - self.nodes[sm.end - 1].path_m < self.cfg.min_path_gap_m {
                    return None;
                }
                let c = self.submap_centre(s);
                let d = (c.0 - here.x_m).hypot(c.1 - here.y_m);
                // A 180° scanner facing the other way sees the other half
                // of the place: nothing to match but the side walls, which
                // slide. Only a submap with a node looking the same way.
                let facing = self.estimates[sm.first..sm.end].iter().any(|p| {
                    wrap_angle(p.theta_rad - here.theta_rad).abs() <= max_turn
                        && (p.x_m - here.x_m).hypot(p.y_m - here.y_m)
                            <= self.cfg.max_view_distance_m
                });
                (d <= self.cfg.max_distance_m && facing).then_some((d, s))
            })
            .collect();
        near.retain(|&(_, s)| {
            self.last_loop[s].is_none_or(|n| k - n >= self.cfg.submap_rest_nodes)
        });
        near.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let candidates: Vec<usize> = near
            .iter()
            .take(self.cfg.max_submaps_per_node.max(1))
            .map(|&(_, s)| s)
            .collect();
        if candidates.is_empty() {
            return;
        }
        let graph_dist = self.graph_distances(k);
        let points = self.node_points(k);
        for s in candidates {
            self.try_loop(k, s, &points, graph_dist[self.submaps[s].first]);
        }
    }

    /// Node `k`'s matchable points (robot frame), at the loop search's
    /// spacing: made again from its scan when needed rather than kept, so a
    /// node costs its scan alone (a grid is built once per submap and kept
    /// while the estimates stand; a search makes one node's points).
    fn node_points(&self, k: usize) -> Vec<(f64, f64)> {
        let mut pts = Vec::new();
        let mcfg = MatcherConfig {
            point_spacing_m: self.cfg.point_spacing_m,
            ..self.matcher.clone()
        };
        scan_points(&self.nodes[k].scan.scan(), &mcfg, &mut pts);
        pts
    }

    /// Centre of a submap's nodes (current estimates).
    fn submap_centre(&self, s: usize) -> (f64, f64) {
        let sm = self.submaps[s];
        let n = (sm.end - sm.first) as f64;
        let (sx, sy) = self.estimates[sm.first..sm.end]
            .iter()
            .fold((0.0, 0.0), |a, p| (a.0 + p.x_m, a.1 + p.y_m));
        (sx / n, sy / n)
    }

    /// Shortest path length through the graph from node `k` to every node
    /// (sequential edges weigh their step's length, loop edges nothing): how
    /// far drift can have built up between two places since they were last
    /// tied together.
    fn graph_distances(&self, k: usize) -> Vec<f64> {
        let n = self.nodes.len();
        let mut adj: Vec<Vec<(usize, f64)>> = vec![Vec::new(); n];
        for e in &self.edges {
            let w = match e.kind {
                EdgeKind::Sequential => e.z.x_m.hypot(e.z.y_m),
                EdgeKind::Loop => 0.0,
            };
            adj[e.from].push((e.to, w));
            adj[e.to].push((e.from, w));
        }
        let mut dist = vec![f64::INFINITY; n];
        let mut heap = BinaryHeap::new();
        dist[k] = 0.0;
        heap.push(Reverse((OrdF64(0.0), k)));
        while let Some(Reverse((OrdF64(d), v))) = heap.pop() {
            if d > dist[v] {
                continue;
            }
            for &(u, w) in &adj[v] {
                let nd = d + w;
                if nd < dist[u] {
                    dist[u] = nd;
                    heap.push(Reverse((OrdF64(nd), u)));
                }
            }
        }
        dist
    }

    /// The match grid of submap `s`, built from its nodes' points at their
    /// current estimates, in the frame of its first node.
    fn grid(&mut self, s: usize) -> Option<Arc<MatchGrid>> {
        if let Some(pos) = self.grids.iter().position(|(i, _)| *i == s) {
            let g = self.grids[pos].1.clone();
            return Some(g);
        }
        let sm = self.submaps[s];
        let anchor_inv = self.estimates[sm.first].inverse();
        let mut pts = Vec::new();
        for j in sm.first..sm.end {
            let rel = anchor_inv.compose(&self.estimates[j]);
            pts.extend(
                self.node_points(j)
                    .iter()
                    .map(|&(x, y)| rel.transform_point(x, y)),
            );
        }
        let g = Arc::new(MatchGrid::build(
            &pts,
            self.cfg.cell_size_m,
            self.cfg.grid_sigma_m,
            self.cfg.search_depth,
            MAX_GRID_CELLS,
        )?);
        if self.grids.len() >= GRID_CACHE {
            self.grids.pop_front();
        }
        self.grids.push_back((s, g.clone()));
        Some(g)
    }

    /// Searches node `k` in submap `s`, `dist_m` apart along the graph;
    /// verifies and records what it finds.
    fn try_loop(&mut self, k: usize, s: usize, points: &[(f64, f64)], dist_m: f64) {
        let c = &self.cfg;
        let anchor = self.submaps[s].first;
        let sxy = c.drift_xy_m + c.drift_xy_per_m * dist_m;
        let sth = (c.drift_theta_deg + c.drift_theta_deg_per_m * dist_m).to_radians();
        let window = SearchWindow {
            xy_m: (3.0 * sxy).clamp(c.window_min_xy_m, c.window_max_xy_m),
            theta_rad: (3.0 * sth).clamp(
                c.window_min_theta_deg.to_radians(),
                c.window_max_theta_deg.to_radians(),
            ),
        };
        let predicted = self.estimates[anchor].between(&self.estimates[k]);
        let (min_score, excl, margin) = (c.min_score, c.ambiguity_distance_m, c.ambiguity_margin);
        let Some(grid) = self.grid(s) else {
            return;
        };
        self.stats.loops_tried += 1;
        let Some(m) = correlative::search(&grid, points, &predicted, &window, min_score, excl)
        else {
            self.stats.rejected_score += 1;
            self.stats.loops_rejected += 1;
            return;
        };
        if m.second_score > m.score - margin {
            self.stats.rejected_ambiguous += 1;
            self.stats.loops_rejected += 1;
            return;
        }
        let (crossed, cast) = grid.crossings(
            &self.nodes[k].scan.scan(),
            &m.pose,
            self.cfg.crossing_margin_m,
            0.5,
            20.0,
        );
        if crossed as f64 > self.cfg.max_crossing_fraction * cast as f64 {
            tracing::debug!(
                node = k,
                submap = s,
                crossed,
                cast,
                "loop refused: beams through walls"
            );
            self.stats.rejected_crossing += 1;
            self.stats.loops_rejected += 1;
            return;
        }
        if !self.reverse_free(k, s, points, &m.pose) {
            self.stats.rejected_crossing += 1;
            self.stats.loops_rejected += 1;
            return;
        }
        // The heading and position checked and refined by the frontend's
        // own matcher (sub-cell, sub-step), which also says how well the
        // match pins each direction: the edge's information.
        let Some((z, information)) = self.refine_loop(k, s, &m.pose) else {
            self.stats.rejected_refine += 1;
            self.stats.loops_rejected += 1;
            return;
        };
        let edge = Edge {
            from: anchor,
            to: k,
            z,
            information,
            kind: EdgeKind::Loop,
            robust: true,
        };
        let m = correlative::Match { pose: z, ..m };
        // Where node k must go for this loop to hold.
        let target = self.estimates[anchor].compose(&m.pose);
        let correction = target.compose(&self.estimates[k].inverse());
        let size = (target.x_m - self.estimates[k].x_m).hypot(target.y_m - self.estimates[k].y_m);
        if size <= self.cfg.confirm_above_m {
            self.accept(edge);
            return;
        }
        // A large correction: accept only with an agreeing candidate from
        // another node.
        let (axy, ath) = (self.cfg.agree_xy_m, self.cfg.agree_theta_deg.to_radians());
        let agreeing = self.pending.iter().position(|p| {
            (self.nodes[k].path_m - self.nodes[p.node].path_m).abs()
                >= self.cfg.confirm_min_separation_m
                && {
                    let d = p.correction.between(&correction);
                    // Compare where both corrections send node k.
                    let a = p.correction.compose(&self.estimates[k]);
                    let b = correction.compose(&self.estimates[k]);
                    (a.x_m - b.x_m).hypot(a.y_m - b.y_m) <= axy && d.theta_rad.abs() <= ath
                }
        });
        match agreeing {
            Some(i) => {
                let p = self.pending.remove(i);
                self.accept(p.edge);
                self.accept(edge);
            }
            None => {
                if !self.pending.iter().any(|p| p.node == k) {
                    self.pending.push(Pending {
                        node: k,
                        edge,
                        correction,
                    });
                }
            }
        }
    }

    /// Node `k`'s scan matched by the frontend's matcher against submap
    /// `s`'s scans (a local map of them in the submap's frame), starting
    /// from `guess`: the refined pose and the scan's information about it
    /// (scaled, with the fallback σ where it says nothing), or `None` when
    /// the match is poor or lands farther from `guess` than the
    /// `refine_max_*` allow.
    fn refine_loop(&self, k: usize, s: usize, guess: &Pose2) -> Option<(Pose2, Matrix3<f64>)> {
        let sm = self.submaps[s];
        let mc = &self.matcher;
        let anchor_inv = self.estimates[sm.first].inverse();
        let clouds: Vec<Vec<(f64, f64)>> = (sm.first..sm.end)
            .map(|j| {
                let rel = anchor_inv.compose(&self.estimates[j]);
                surface_points(&self.nodes[j].scan.scan(), mc, &rel)
            })
            .collect();
        // The window: the scan's own points around the guess (what is
        // outside cannot be matched).
        let reach = mc.max_range_m.min(LOOP_MAP_REACH_M);
        let mut map = LocalMap::new(
            mc.cell_size_m,
            2.0 * reach + 2.0 * mc.field_sigma_m * 3.0,
            mc.field_sigma_m,
            clouds.len().max(1),
        );
        map.recentre(guess.x_m, guess.y_m);
        for c in clouds {
            map.push_scan(c);
        }
        let (mut pts, mut nrm) = (Vec::new(), Vec::new());
        scan_points_with_normals(&self.nodes[k].scan.scan(), mc, &mut pts, &mut nrm);
        if pts.len() < mc.min_points {
            return None;
        }
        let c = &self.cfg;
        let prior = Prior {
            mean: *guess,
            // Wide: the scan decides inside the window.
            sigma_xy_m: 1.0,
            sigma_theta_rad: 0.5,
        };
        let window = Window {
            xy_m: c.refine_window_xy_m,
            theta_rad: c.refine_window_theta_deg.to_radians(),
            centre: None,
        };
        let found = search::search(&map, &pts, &nrm, &prior, &window, &mc.search_params());
        let d = guess.between(&found.pose);
        let far = d.x_m.hypot(d.y_m) > c.refine_max_shift_m
            || d.theta_rad.abs() > c.refine_max_turn_deg.to_radians();
        if found.at_edge || far || found.quality < c.min_score {
            tracing::debug!(
                node = k,
                submap = s,
                shift_m = d.x_m.hypot(d.y_m),
                turn_deg = d.theta_rad.to_degrees(),
                quality = found.quality,
                at_edge = found.at_edge,
                "loop refused: the refinement disagrees"
            );
            return None;
        }
        // The Hessian is about the pose in the submap's frame, which is
        // the edge's frame (the anchor's).
        let info = found.information * c.scan_information_scale + loop_information(c);
        let info = 0.5 * (info + info.transpose());
        Some((found.pose, info))
    }

    /// The free-space check the other way round: node `k`'s points, placed
    /// at `pose` in submap `s`'s frame, may not stand in the way of the
    /// beams the submap's nodes cast (a look-alike place whose walls the
    /// scan sees nearer than the submap did: the shift the first check,
    /// from the node's beams, cannot see).
    fn reverse_free(&self, k: usize, s: usize, points: &[(f64, f64)], pose: &Pose2) -> bool {
        let sm = self.submaps[s];
        let pts: Vec<(f64, f64)> = points
            .iter()
            .map(|&(x, y)| pose.transform_point(x, y))
            .collect();
        let Some(g) = MatchGrid::build(
            &pts,
            self.cfg.cell_size_m,
            self.cfg.grid_sigma_m,
            1,
            MAX_GRID_CELLS,
        ) else {
            return false;
        };
        let anchor_inv = self.estimates[sm.first].inverse();
        let (mut crossed, mut cast) = (0, 0);
        // Every third node: neighbours see nearly the same.
        for j in (sm.first..sm.end).step_by(3) {
            let at = anchor_inv.compose(&self.estimates[j]);
            let (c, n) = g.crossings(
                &self.nodes[j].scan.scan(),
                &at,
                self.cfg.crossing_margin_m,
                0.5,
                20.0,
            );
            crossed += c;
            cast += n;
        }
        let ok = crossed as f64 <= self.cfg.max_crossing_fraction * cast as f64;
        if !ok {
            tracing::debug!(
                node = k,
                submap = s,
                crossed,
                cast,
                "loop refused: the scan's walls in the submap's beams"
            );
        }
        ok
    }

    fn accept(&mut self, edge: Edge) {
        let at = self.estimates[edge.from].compose(&edge.z);
        let now = self.estimates[edge.to];
        tracing::debug!(
            from = edge.from,
            to = edge.to,
            t_from = self.nodes[edge.from].stamp.0,
            t_to = self.nodes[edge.to].stamp.0,
            zx = edge.z.x_m,
            zy = edge.z.y_m,
            zt = edge.z.theta_rad,
            move_m = (at.x_m - now.x_m).hypot(at.y_m - now.y_m),
            turn_deg = wrap_angle(at.theta_rad - now.theta_rad).to_degrees(),
            x_m = now.x_m,
            y_m = now.y_m,
            "loop accepted"
        );
        if let Some(s) = self.submaps.iter().position(|s| s.first == edge.from) {
            self.last_loop[s] = Some(edge.to);
        }
        self.edges.push(edge);
        self.stats.loops_accepted += 1;
        self.dirty = true;
    }

    /// Pending candidates older than `confirm_within_nodes` are refused.
    fn expire_pending(&mut self, k: usize) {
        let within = self.cfg.confirm_within_nodes;
        let before = self.pending.len();
        self.pending.retain(|p| k - p.node <= within);
        let gone = (before - self.pending.len()) as u64;
        self.stats.rejected_unconfirmed += gone;
        self.stats.loops_rejected += gone;
    }

    /// Both maps drawn from every kept scan and sweep at the current
    /// estimates: incrementally while no drawn node has moved by more than
    /// the redraw thresholds, from scratch otherwise.
    pub fn redraw(&mut self, mapper: &MapperConfig) -> &Mapper {
        let (mv, turn) = (
            self.cfg.redraw_min_move_m,
            self.cfg.redraw_min_turn_deg.to_radians(),
        );
        let moved = self.drawn.iter().zip(&self.estimates).any(|(d, e)| {
            (d.x_m - e.x_m).hypot(d.y_m - e.y_m) > mv
                || wrap_angle(d.theta_rad - e.theta_rad).abs() > turn
        });
        if moved || self.redrawn.is_none() {
            let t0 = Instant::now();
            self.redrawn = Some(Mapper::new(mapper.clone()));
            self.drawn.clear();
            self.drawn_records = 0;
            self.draw_from(0);
            self.stats.redraws += 1;
            self.stats.redraw_ms_total += t0.elapsed().as_secs_f64() * 1e3;
        } else {
            self.draw_from(self.drawn_records);
        }
        self.redrawn
            .get_or_insert_with(|| Mapper::new(mapper.clone()))
    }

    /// Both maps drawn from scratch from every kept scan and sweep, to take
    /// the place of the live maps, when the latest solve has moved a node
    /// farther than [`LoopsConfig::redraw_live_min_move_m`] from where the
    /// live maps drew it; `None` otherwise (or with
    /// [`LoopsConfig::redraw_live`] off, or no node). The live maps are in
    /// the frontend's own (online) frame, which the matcher and the planner
    /// go on working in: the nodes are drawn at their optimised poses moved
    /// as a whole so that the newest lands on its online pose (the loops
    /// closed, the robot where it believes it is). Returns the maps, the
    /// nodes they hold and that move (the optimised frame's p is drawn at
    /// move ∘ p).
    pub fn redraw_live(&mut self, mapper: &MapperConfig) -> Option<(Mapper, usize, Pose2)> {
        if !self.cfg.redraw_live {
            return None;
        }
        let (last, newest) = (self.nodes.last()?, self.estimates.last()?);
        let to_online = last.online.compose(&newest.inverse());
        let mv = self.cfg.redraw_live_min_move_m;
        let moved = self.live.iter().zip(&self.estimates).any(|(d, e)| {
            let e = to_online.compose(e);
            (d.x_m - e.x_m).hypot(d.y_m - e.y_m) > mv
        });
        if !moved {
            return None;
        }
        let t0 = Instant::now();
        let at: Vec<Pose2> = self
            .estimates
            .iter()
            .map(|e| to_online.compose(e))
            .collect();
        let mut drawn = Mapper::new(mapper.clone());
        draw_records(&mut drawn, &self.nodes, &self.sweeps, &self.records, &at);
        self.stats.redraws += 1;
        self.stats.live_redraws += 1;
        self.stats.redraw_ms_total += t0.elapsed().as_secs_f64() * 1e3;
        self.live = at;
        Some((drawn, self.nodes.len(), to_online))
    }

    /// The maps as last redrawn.
    pub fn redrawn(&self) -> Option<&Mapper> {
        self.redrawn.as_ref()
    }

    /// Takes the redrawn maps out (the next redraw starts from scratch).
    pub fn take_redrawn(&mut self) -> Option<Mapper> {
        self.drawn.clear();
        self.drawn_records = 0;
        self.redrawn.take()
    }

    fn draw_from(&mut self, first: usize) {
        let Some(mapper) = self.redrawn.as_mut() else {
            return;
        };
        let records = self.records.get(first..).unwrap_or_default();
        draw_records(mapper, &self.nodes, &self.sweeps, records, &self.estimates);
        for r in records {
            if let Record::Node(k) = *r {
                if self.drawn.len() == k {
                    self.drawn.push(self.estimates[k]);
                }
            }
        }
        self.drawn_records = self.records.len();
    }

    /// Every accepted loop as (stamp of the submap's first node, stamp of
    /// the matched node, the matched node's pose in the first's frame):
    /// what tests compare with the truth.
    pub fn loop_constraints(&self) -> Vec<(Stamp, Stamp, Pose2)> {
        self.edges
            .iter()
            .filter(|e| e.kind == EdgeKind::Loop)
            .map(|e| (self.nodes[e.from].stamp, self.nodes[e.to].stamp, e.z))
            .collect()
    }

    /// The stamp of node `k`.
    pub fn stamp(&self, k: usize) -> Option<Stamp> {
        self.nodes.get(k).map(|n| n.stamp)
    }

    /// Bytes held for the redraw and the search (scans, points, sweeps,
    /// cached grids), roughly.
    pub fn memory_bytes(&self) -> usize {
        let scans: usize = self.nodes.iter().map(|n| n.scan.memory_bytes() + 160).sum();
        let sweeps: usize = self
            .sweeps
            .iter()
            .map(|s| s.sweep.memory_bytes() + 40)
            .sum();
        let grids: usize = self.grids.iter().map(|(_, g)| g.memory_bytes()).sum();
        scans + sweeps + grids + self.edges.len() * 120
    }
}

/// Total order for the Dijkstra heap (distances are never NaN).
#[derive(Clone, Copy, Debug, PartialEq)]
struct OrdF64(f64);
impl Eq for OrdF64 {}
impl PartialOrd for OrdF64 {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for OrdF64 {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        self.0.total_cmp(&other.0)
    }
}

/// The information of a sequential edge of step `z`: σ grows with the
/// step. One function, so the matcher's own per-scan information can
/// replace this default where it is given.
pub fn sequential_information(cfg: &LoopsConfig, z: &Pose2) -> Matrix3<f64> {
    let sxy = cfg.seq_sigma_xy_m + cfg.seq_sigma_xy_per_m * z.x_m.hypot(z.y_m);
    let sth =
        cfg.seq_sigma_theta_deg.to_radians() + cfg.seq_sigma_theta_per_rad * z.theta_rad.abs();
    diag_information(sxy, sth)
}

/// What two matched scans say about the step between them: each pose's
/// covariance (the inverse of the matcher's information times `scale`,
/// with a floor of 1 m and 1 rad where the scan says nothing) carried
/// through the step's Jacobians. Zero when `scale` is zero.
pub fn relative_information(
    a: &Pose2,
    info_a: &Matrix3<f64>,
    b: &Pose2,
    info_b: &Matrix3<f64>,
    scale: f64,
) -> Matrix3<f64> {
    if scale <= 0.0 {
        return Matrix3::zeros();
    }
    let cov = |i: &Matrix3<f64>| (i * scale + Matrix3::identity()).try_inverse();
    let (Some(ca), Some(cb)) = (cov(info_a), cov(info_b)) else {
        return Matrix3::zeros();
    };
    let (ja, jb) = graph::between_jacobians(a, b);
    let s = ja * ca * ja.transpose() + jb * cb * jb.transpose();
    match s.try_inverse() {
        Some(i) if i.iter().all(|v| v.is_finite()) => 0.5 * (i + i.transpose()),
        _ => Matrix3::zeros(),
    }
}

/// The least information of a loop edge (the fallback where the
/// refinement's Hessian says nothing).
pub fn loop_information(cfg: &LoopsConfig) -> Matrix3<f64> {
    diag_information(cfg.loop_sigma_xy_m, cfg.loop_sigma_theta_deg.to_radians())
}

fn diag_information(sxy: f64, sth: f64) -> Matrix3<f64> {
    Matrix3::from_diagonal(&Vector3::new(
        1.0 / (sxy * sxy),
        1.0 / (sxy * sxy),
        1.0 / (sth * sth),
    ))
}

#[cfg(test)]
mod tests {
    use super::front::{Link, LoopFront};
    use super::*;
    use crate::hal::sample::BeamStatus;
    use crate::mapping::segworld::{rect, scan_with, sweep, Seg};

    fn world() -> Vec<Seg> {
        let mut w = rect(-1.0, -2.0, 9.0, 3.0, true);
        w.extend(rect(2.0, 0.8, 2.6, 1.4, true));
        w.extend(rect(5.0, -1.4, 5.4, -0.9, true));
        w
    }

    /// The robot's pose at step `i`: along x, weaving, turning now and then.
    fn pose(i: usize) -> Pose2 {
        let t = i as f64;
        Pose2::new(0.05 * t, 0.3 * (0.05 * t).sin(), 0.2 * (0.03 * t).sin())
    }

    fn front(cfg: &LoopsConfig) -> LoopFront {
        let b = Backend::new(cfg.clone(), MatcherConfig::default());
        let mut f = LoopFront::new(cfg.clone(), Link::Inline(Box::new(b)));
        f.keep_state();
        f
    }

    /// The scan of `w` from `at` (8 m, no return beyond).
    fn scan_at(w: &[Seg], at: &Pose2, stamp: Stamp) -> LaserScan {
        scan_with(w, at, Pose2::IDENTITY, 8.0, stamp, |_, t| {
            if t < 8.0 {
                (t as f32, BeamStatus::Valid)
            } else {
                (8.0, BeamStatus::NoReturn)
            }
        })
    }

    /// Steps `range` of the path into `f`: a scan each, a sweep every
    /// third.
    fn drive(f: &mut LoopFront, w: &[Seg], range: std::ops::Range<usize>) {
        for i in range {
            let p = pose(i);
            let stamp = Stamp(i as i64 * 100_000_000);
            let scan = scan_at(w, &p, stamp);
            let info = Matrix3::from_diagonal(&Vector3::new(400.0, 900.0, 2500.0));
            f.on_scan(stamp, p, &info, &scan);
            if i % 3 == 0 {
                f.on_sweep(&sweep(w, &p, 5.0, stamp), &p);
            }
        }
    }

    /// A loop from node `from` to node `to`, a little off what the online
    /// poses say, accepted and solved.
    fn close(f: &mut LoopFront, from: usize, to: usize) {
        let b = f.backend_mut().expect("inline");
        let z = b.nodes[from].online.between(&b.nodes[to].online);
        let z = Pose2::new(z.x_m + 0.03, z.y_m - 0.02, z.theta_rad + 0.01);
        b.accept(Edge {
            from,
            to,
            z,
            information: loop_information(&b.cfg),
            kind: EdgeKind::Loop,
            robust: true,
        });
        assert!(f.step_inline(), "solved");
    }

    /// Share of `grid`'s occupied cells within 0.1 m of a wall of `w`
    /// seen through `frame` (world point p lies at frame ∘ p in the map).
    fn precision(grid: &crate::mapping::OccupancyGrid, w: &[Seg], frame: &Pose2) -> f64 {
        let cell = grid.cell_size_m();
        let (mut near, mut all) = (0usize, 0usize);
        let back = frame.inverse();
        grid.for_each_known(|c, _| {
            if grid.occupancy(c) != crate::mapping::Occupancy::Occupied {
                return;
            }
            all += 1;
            let (x, y) = back.transform_point(
                (f64::from(c.ix) + 0.5) * cell,
                (f64::from(c.iy) + 0.5) * cell,
            );
            let d = w
                .iter()
                .map(|s| {
                    let (dx, dy) = (s.b.0 - s.a.0, s.b.1 - s.a.1);
                    let t = (((x - s.a.0) * dx + (y - s.a.1) * dy) / (dx * dx + dy * dy))
                        .clamp(0.0, 1.0);
                    (x - s.a.0 - t * dx).hypot(y - s.a.1 - t * dy)
                })
                .fold(f64::INFINITY, f64::min);
            near += usize::from(d <= 0.1);
        });
        near as f64 / all.max(1) as f64
    }

    #[test]
    fn a_live_redraw_closes_the_drifted_map_in_the_frame_the_robot_is_in() {
        let cfg = LoopsConfig {
            enabled: true,
            redraw_live: true,
            ..LoopsConfig::default()
        };
        let w = world();
        let mut f = front(&cfg);
        // The frontend drifts: its pose turns away from the truth by 0.03°
        // and slides 2 mm a step, while the scans are the true ones.
        let drift = |i: usize| Pose2::new(0.0, 0.002 * i as f64, 0.03_f64.to_radians() * i as f64);
        let online_of = |i: usize| drift(i).compose(&pose(i));
        for i in 0..120 {
            let (truth, online) = (pose(i), online_of(i));
            let stamp = Stamp(i as i64 * 100_000_000);
            let scan = scan_at(&w, &truth, stamp);
            let info = Matrix3::from_diagonal(&Vector3::new(400.0, 900.0, 2500.0));
            f.on_scan(stamp, online, &info, &scan);
        }
        let mc = MapperConfig::default();
        let b = f.backend_mut().expect("inline");
        b.step();
        assert!(b.redraw_live(&mc).is_none(), "no solve, nothing moved");
        // The online map, every node at its online pose (the frame of the
        // newest node's online pose).
        let nodes = b.node_count();
        let steps: Vec<usize> = b
            .nodes
            .iter()
            .map(|n| (n.stamp.0 / 100_000_000) as usize)
            .collect();
        let step_of = |k: usize| steps[k];
        let mut online_map = Mapper::new(mc.clone());
        for k in 0..nodes {
            online_map.integrate_laser(&b.nodes[k].scan.scan(), &b.nodes[k].online);
        }
        // Loops with the true relative poses from the first node to every
        // third one (the robot sees the whole room from everywhere), held
        // far more firmly than the drifted chain: the solve puts every
        // node near the truth, up to one motion of the whole.
        let last = nodes - 1;
        for (from, to) in (4..nodes).step_by(3).map(|k| (1, k)) {
            let z = pose(step_of(from)).between(&pose(step_of(to)));
            b.accept(Edge {
                from,
                to,
                z,
                information: Matrix3::from_diagonal(&Vector3::new(1e6, 1e6, 1e7)),
                kind: EdgeKind::Loop,
                robust: true,
            });
        }
        assert!(f.step_inline(), "solved");
        let b = f.backend_mut().expect("inline");
        let (m, drawn, _) = b.redraw_live(&mc).expect("the solve moved nodes");
        assert_eq!(drawn, nodes);
        assert_eq!(b.stats().live_redraws, 1);
        assert!(b.redraw_live(&mc).is_none(), "drawn where they are now");
        // Both maps are in the frame where the newest node sits at its
        // online pose: the world seen through online ∘ truth⁻¹ there.
        let i_last = step_of(last);
        let frame = online_of(i_last).compose(&pose(i_last).inverse());
        let before = precision(online_map.laser_map(), &w, &frame);
        let after = precision(m.laser_map(), &w, &frame);
        let fused = precision(m.fused_map(), &w, &frame);
        assert!(
            before < 0.8,
            "the drift doubles the online map's walls: {before}"
        );
        assert!(after > 0.95, "redrawn {after} (online {before})");
        assert!(fused > 0.95, "m_f redrawn {fused}");
    }

    #[test]
    fn a_remote_redraw_comes_with_the_nodes_it_lacked_at_their_online_poses() {
        let cfg = LoopsConfig {
            enabled: true,
            ..LoopsConfig::default()
        };
        let (tx, rx) = crossbeam_channel::unbounded::<super::front::ToBackend>();
        let (_sol_tx, sol_rx) = crate::hal::latest::latest::<Solution>();
        let (_stats_tx, stats_rx) = crossbeam_channel::bounded::<LoopStats>(1);
        let (redraw_tx, redraw_rx) = crate::hal::latest::latest::<super::front::LiveRedraw>();
        let mut f = LoopFront::new(
            cfg.clone(),
            Link::Remote {
                tx,
                solutions: sol_rx,
                stats: stats_rx,
                last_stats: Box::default(),
                redraws: redraw_rx,
            },
        );
        let w = world();
        drive(&mut f, &w, 0..60);
        // What the back end got: every node, with its sweeps.
        let mut nodes = Vec::new();
        let mut sweep_nodes = Vec::new();
        for m in rx.try_iter() {
            match m {
                super::front::ToBackend::Node { online, .. } => nodes.push(online),
                super::front::ToBackend::Sweep(s) => sweep_nodes.push(s.node),
            }
        }
        assert!(nodes.len() > 14, "{} nodes", nodes.len());
        assert!(f.take_live_redraw().is_none(), "nothing redrawn yet");
        // A redraw of the first nodes but the last two.
        let drawn = nodes.len() - 2;
        redraw_tx.send(super::front::LiveRedraw {
            mapper: Mapper::new(MapperConfig::default()),
            nodes: drawn,
            frame: Pose2::new(0.5, -0.2, 0.1),
        });
        let (_, frame, rest) = f.take_live_redraw().expect("sent");
        assert_eq!(frame, Pose2::new(0.5, -0.2, 0.1));
        assert_eq!(rest.len(), 2, "the two nodes it lacked");
        for (k, (scan, pose, _)) in rest.iter().enumerate() {
            assert_eq!(*pose, nodes[drawn + k], "at its online pose");
            assert!(!scan.ranges_m.is_empty());
        }
        for (k, (_, _, s)) in rest.iter().enumerate() {
            let sent = sweep_nodes.iter().filter(|&&n| n == drawn + k).count();
            assert_eq!(s.len(), sent, "node {}: its sweeps", drawn + k);
        }
        assert!(
            rest.iter().any(|(_, _, s)| !s.is_empty()),
            "the last nodes have sweeps"
        );
        assert!(f.take_live_redraw().is_none(), "taken once");
    }

    #[test]
    fn a_graph_handed_over_written_read_and_restored_continues_as_the_same_graph() {
        let cfg = LoopsConfig {
            enabled: true,
            ..LoopsConfig::default()
        };
        let w = world();
        let mut a = front(&cfg);
        let mut state = GraphState::default();
        drive(&mut a, &w, 0..60);
        state.apply(&a.take_delta().expect("kept"));
        drive(&mut a, &w, 60..80);
        close(&mut a, 2, 15);
        drive(&mut a, &w, 80..100);
        state.apply(&a.take_delta().expect("kept"));
        assert_eq!(state.scans(), 100);
        let nodes = a.backend().expect("inline").node_count();
        assert_eq!(state.nodes.len(), nodes);
        assert!(nodes > 20, "{nodes} nodes");
        assert!(state.solution.poses.len() < nodes, "nodes after the solve");
        assert!(!state.sweeps.is_empty());

        // Through the file and back.
        let dir = std::env::temp_dir().join(format!("fusemap-loops-state-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let p = dir.join("graph.state");
        crate::io::state::write_graph(&p, &state).expect("write");
        let read = crate::io::state::read_graph(&p).expect("read");
        std::fs::remove_dir_all(&dir).ok();
        assert_eq!(read, state);

        let mut b = front(&cfg);
        assert!(b.restore(&read));
        let (ba, bb) = (a.backend().expect("a"), b.backend().expect("b"));
        assert_eq!(bb.node_count(), ba.node_count());
        assert_eq!(bb.estimates(), ba.estimates(), "the same poses");
        assert_eq!(
            bb.edges(),
            ba.edges(),
            "the same edges, information and order"
        );
        assert_eq!(bb.sweeps.len(), ba.sweeps.len());
        assert_eq!(bb.submaps.len(), ba.submaps.len());
        assert_eq!(bb.last_loop, ba.last_loop);
        assert_eq!(bb.searched(), ba.searched());
        assert_eq!(b.stats().loops_accepted, 1);
        assert_eq!(b.stats(), a.stats(), "the counts and the memory held");
        assert_eq!(b.solution(), a.solution());
        let (ca, cb) = (a.corrections(0), b.corrections(0));
        for j in 0..100u64 {
            let p = pose(j as usize);
            assert_eq!(cb.apply(j, &p), ca.apply(j, &p), "pose {j}");
        }
        // The first delta of the restored frontend is the graph whole.
        let mut again = GraphState::default();
        again.apply(&b.take_delta().expect("kept"));
        assert_eq!(again, state);

        // Both go on alike: new nodes append, a loop closes against a node
        // from before the restart.
        for f in [&mut a, &mut b] {
            drive(f, &w, 100..130);
            let last = f.backend().expect("inline").node_count() - 1;
            close(f, 5, last);
        }
        let (ba, bb) = (a.backend().expect("a"), b.backend().expect("b"));
        assert_eq!(bb.node_count(), ba.node_count());
        assert_eq!(bb.edges(), ba.edges());
        assert_eq!(bb.estimates(), ba.estimates());
        assert_eq!(b.stats().loops_accepted, 2);
    }

    /// Loop closure on, the front end driven through the test world's
    /// first 40 scans, and the graph state it handed over.
    fn state_after_40_scans() -> (LoopsConfig, GraphState) {
        let cfg = LoopsConfig {
            enabled: true,
            ..LoopsConfig::default()
        };
        let mut a = front(&cfg);
        drive(&mut a, &world(), 0..40);
        let mut g = GraphState::default();
        g.apply(&a.take_delta().expect("kept"));
        (cfg, g)
    }

    #[test]
    fn an_inconsistent_graph_is_not_restored() {
        let (cfg, g) = state_after_40_scans();
        let mut bad = g.clone();
        bad.sweeps.push(KeptSweep {
            node: bad.nodes.len(),
            sweep: Arc::new(SonarSweep::default().into()),
        });
        let mut b = front(&cfg);
        assert!(!b.restore(&bad));
        assert_eq!(b.backend().expect("b").node_count(), 0);
        assert!(b.restore(&g));
        // Not twice.
        assert!(!b.restore(&g));
    }

    #[test]
    fn a_graph_with_a_pose_that_is_not_a_number_is_not_restored() {
        let (cfg, mut g) = state_after_40_scans();
        // A solved graph: the online poses and one edge between the first
        // two nodes.
        let solution = Arc::make_mut(&mut g.solution);
        solution.poses = g.nodes.iter().map(|n| n.online).collect();
        solution.edges = Arc::new(vec![Edge {
            from: 0,
            to: 1,
            z: g.nodes[0].online.between(&g.nodes[1].online),
            information: Matrix3::identity(),
            kind: EdgeKind::Sequential,
            robust: false,
        }]);
        assert!(g.check().is_ok());
        let mut in_node = g.clone();
        in_node.nodes[5].online.y_m = f64::NAN;
        let mut in_solution = g.clone();
        Arc::make_mut(&mut in_solution.solution).poses[7].theta_rad = f64::INFINITY;
        let mut in_edge = g.clone();
        Arc::make_mut(&mut Arc::make_mut(&mut in_edge.solution).edges)[0].information[(1, 1)] =
            f64::NAN;
        for bad in [in_node, in_solution, in_edge] {
            assert!(bad.check().is_err());
            let mut b = front(&cfg);
            assert!(!b.restore(&bad));
            assert_eq!(b.backend().expect("b").node_count(), 0);
        }
        assert!(front(&cfg).restore(&g));
    }

    #[test]
    fn nodes_not_yet_searched_when_the_state_was_taken_are_searched_after_the_restore() {
        let (cfg, mut g) = state_after_40_scans();
        let n = g.nodes.len();
        g.searched = 3;
        let mut b = front(&cfg);
        assert!(b.restore(&g));
        let bb = b.backend_mut().expect("inline");
        assert_eq!(bb.searched(), 3);
        assert!(bb.busy());
        bb.step();
        assert_eq!(bb.searched(), n);
    }
}
