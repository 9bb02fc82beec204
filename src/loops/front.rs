//! The mapping thread's side of loop closure.
//!
//! Owns which scans become nodes (the motion gate), the hand-over of nodes
//! and sonar sweeps to the [`Backend`], and the application of the back
//! end's solutions: the frontend keeps matching in its own frame, never
//! waits for the back end, and every pose it made is corrected by the
//! latest solution of its node (the key scan at or before it): corrected =
//! optimised(node) ∘ online(node)⁻¹ ∘ online. Poses after the newest solved
//! node take that node's correction. The back end runs inline (a replay:
//! after every node, deterministic) or on its own thread (the daemon:
//! [`crate::runtime::loops`]), reached through channels that never block
//! the sender. The frontend also decides which sonar sweeps are kept
//! (`max_sweeps_per_node` per node) and places them relative to their
//! node, so that it can hand the writer what the graph gained since the
//! last checkpoint ([`GraphDelta`], `Arc`s the back end shares) without
//! asking the back end; and it continues a graph read back from a state
//! file ([`LoopFront::restore`]).

use std::sync::Arc;

use crossbeam_channel::{Receiver, Sender};
use nalgebra::Matrix3;

use super::kept::{KeptReadings, KeptScan, Layout};
use super::{
    Backend, GraphDelta, GraphState, KeptSweep, LoopStats, LoopsConfig, NodeInput, Solution,
};
use crate::hal::latest::LatestReceiver;
use crate::hal::sample::{LaserScan, Pose2, SonarSweep, Stamp};
use crate::mapping::Mapper;

/// What the mapping thread hands the back end.
#[derive(Clone, Debug)]
pub enum ToBackend {
    Node {
        stamp: Stamp,
        online: Pose2,
        scan: Arc<KeptScan>,
        /// The matcher's information about `online` (map frame; zero
        /// when the scan was not matched).
        information: Matrix3<f64>,
    },
    /// A sweep kept for the redraw, placed relative to its node.
    Sweep(KeptSweep),
}

/// Where the back end runs.
pub enum Link {
    /// In this thread, after every node (replays, tests).
    Inline(Box<Backend>),
    /// On another thread: nodes go out on `tx` (unbounded: a node is never
    /// dropped, and the back end's queue is counted), solutions come back
    /// through a latest-value slot; `stats` is the back end's latest count.
    Remote {
        tx: Sender<ToBackend>,
        solutions: LatestReceiver<Solution>,
        stats: Receiver<LoopStats>,
        last_stats: Box<LoopStats>,
        /// Live maps the back end redrew ([`Backend::redraw_live`]).
        redraws: LatestReceiver<LiveRedraw>,
    },
}

/// Both live maps redrawn by a remote back end, holding its first `nodes`
/// nodes.
pub struct LiveRedraw {
    pub mapper: Mapper,
    pub nodes: usize,
    /// Where the maps are: the optimised frame's p is drawn at frame ∘ p.
    pub frame: Pose2,
}

/// A node's scan and kept sweeps, kept by the frontend a while so that a
/// remote back end's redraw, made before they reached it, can be completed.
struct RecentNode {
    k: usize,
    scan: Arc<KeptScan>,
    sweeps: Vec<Arc<KeptReadings>>,
}

/// Nodes the frontend keeps for completing a redraw (a remote back end
/// lags by a few at most).
const RECENT_NODES: usize = 256;

/// What a redraw of the live maps needs drawn on top: scans at their
/// online poses, each with its sweeps.
pub type Completion = Vec<(LaserScan, Pose2, Vec<SonarSweep>)>;

/// The frontend's loop-closure state.
pub struct LoopFront {
    cfg: LoopsConfig,
    link: Link,
    /// Online pose of every node.
    node_online: Vec<Pose2>,
    /// Per scan given to `on_scan`, the node at or before it.
    scan_node: Vec<u32>,
    solution: Arc<Solution>,
    /// The graph's growth since the last [`take_delta`](Self::take_delta),
    /// when someone takes it ([`keep_state`](Self::keep_state)).
    delta: Option<GraphDelta>,
    /// The solution changed since the last delta was taken.
    solution_changed: bool,
    /// Sweeps kept at the newest node, and those left out over all.
    sweeps_at_node: usize,
    sweeps_not_kept: u64,
    /// Scans of the trajectory that came with a restored graph.
    restored_scans: u64,
    /// The trajectory's index of the first scan this graph has.
    first_scan: u64,
    /// Inline: search and solve right after each node (a replay); false
    /// when the caller steps the back end itself ([`step_inline`](Self::step_inline)).
    step_on_scan: bool,
    /// The sonar's mounts on the robot, shared by the placed sweeps.
    layout: Layout,
    /// Nodes lost because the back end's thread had gone.
    pub lost_nodes: u64,
    /// The latest nodes, with a remote back end ([`RECENT_NODES`]).
    recent: std::collections::VecDeque<RecentNode>,
}

impl LoopFront {
    pub fn new(cfg: LoopsConfig, link: Link) -> LoopFront {
        LoopFront {
            cfg,
            link,
            node_online: Vec::new(),
            scan_node: Vec::new(),
            solution: Arc::default(),
            delta: None,
            solution_changed: false,
            sweeps_at_node: 0,
            sweeps_not_kept: 0,
            restored_scans: 0,
            first_scan: 0,
            step_on_scan: true,
            layout: Layout::default(),
            lost_nodes: 0,
            recent: std::collections::VecDeque::new(),
        }
    }

    /// An inline back end is no longer stepped inside [`on_scan`](Self::on_scan):
    /// the caller runs [`step_inline`](Self::step_inline) outside the
    /// mapping tick (the simulated executor, which stays deterministic).
    pub fn defer_steps(&mut self) {
        self.step_on_scan = false;
    }

    /// Inline: the waiting searches and solve, the solution applied. True
    /// when the poses changed.
    pub fn step_inline(&mut self) -> bool {
        let Link::Inline(b) = &mut self.link else {
            return false;
        };
        match b.step() {
            Some(s) => {
                self.set_solution(s);
                true
            }
            None => false,
        }
    }

    fn set_solution(&mut self, s: Solution) {
        self.solution = Arc::new(s);
        self.solution_changed = true;
    }

    /// From now on, what the graph gains is kept for [`take_delta`](Self::take_delta)
    /// (the writer's state file); a caller that never takes it does not
    /// call this.
    pub fn keep_state(&mut self) {
        self.delta.get_or_insert_with(GraphDelta::default);
    }

    /// What the graph gained since the last call (since
    /// [`keep_state`](Self::keep_state), or the restored graph whole, the
    /// first time), with the latest solution when it changed: `None`
    /// unless kept. Cheap: `Arc`s and the nodes' indices, no scan copied.
    pub fn take_delta(&mut self) -> Option<GraphDelta> {
        let searched = self.searched();
        let mut stats = match &self.link {
            Link::Inline(b) => b.counts(),
            Link::Remote { last_stats, .. } => (**last_stats).clone(),
        };
        stats.sweeps_not_kept += self.sweeps_not_kept;
        let d = self.delta.as_mut()?;
        let mut out = std::mem::take(d);
        if std::mem::take(&mut self.solution_changed) {
            out.solution = Some(self.solution.clone());
        }
        out.searched = searched;
        out.stats = stats;
        out.first_scan = self.first_scan;
        Some(out)
    }

    /// The trajectory's first `n` poses came before this graph (a run
    /// resumed from pictures, with no graph to continue).
    pub fn set_first_scan(&mut self, n: u64) {
        self.first_scan = n;
    }

    /// Nodes the back end has searched for loops (inline: now; remote: as
    /// its last report says).
    fn searched(&self) -> usize {
        match &self.link {
            Link::Inline(b) => b.searched(),
            Link::Remote { last_stats, .. } => usize::try_from(last_stats.nodes).unwrap_or(0),
        }
    }

    /// Continues the graph `g` (read back from a state file) in this fresh
    /// frontend and its inline back end: the nodes, the solution and which
    /// node each of the trajectory's scans belongs to, so a resumed run's
    /// nodes append to the same graph and its loops may close against the
    /// nodes from before the restart. When taken, the first delta holds the
    /// restored graph whole (a new writer starts with nothing). False, and
    /// nothing changed, when the frontend is not fresh, the back end not
    /// inline, or `g` inconsistent.
    pub fn restore(&mut self, g: &GraphState) -> bool {
        if !self.node_online.is_empty() || !self.scan_node.is_empty() {
            return false;
        }
        let Link::Inline(b) = &mut self.link else {
            return false;
        };
        if !b.restore(g) {
            return false;
        }
        self.node_online = g.nodes.iter().map(|n| n.online).collect();
        for &(node, count) in &g.scan_runs {
            self.scan_node
                .extend(std::iter::repeat_n(node, count as usize));
        }
        self.restored_scans = self.scan_node.len() as u64;
        self.first_scan = g.first_scan;
        self.solution = g.solution.clone();
        self.sweeps_at_node = g
            .sweeps
            .iter()
            .rev()
            .take_while(|s| s.node + 1 == g.nodes.len())
            .count();
        self.sweeps_not_kept = 0;
        if let Some(d) = &mut self.delta {
            d.nodes = g.nodes.clone();
            d.sweeps = g.sweeps.clone();
            d.scan_nodes = self.scan_node.clone();
            self.solution_changed = true;
        }
        true
    }

    /// Scans of the trajectory that came with a restored graph (0 without).
    pub fn restored_scans(&self) -> u64 {
        self.restored_scans
    }

    /// Puts `link` in place of the current one; the back end it held, if it
    /// ran inline.
    pub fn replace_link(&mut self, link: Link) -> Option<Backend> {
        match std::mem::replace(&mut self.link, link) {
            Link::Inline(b) => Some(*b),
            Link::Remote { .. } => None,
        }
    }

    /// Swaps a remote link's sender for `other` (dropping ours closes the
    /// back end's channel); false when inline.
    pub fn close_sender(&mut self, other: Sender<ToBackend>) -> bool {
        match &mut self.link {
            Link::Remote { tx, .. } => {
                *tx = other;
                true
            }
            Link::Inline(_) => false,
        }
    }

    /// The back end when it runs inline.
    pub fn backend(&self) -> Option<&Backend> {
        match &self.link {
            Link::Inline(b) => Some(b),
            Link::Remote { .. } => None,
        }
    }

    pub fn backend_mut(&mut self) -> Option<&mut Backend> {
        match &mut self.link {
            Link::Inline(b) => Some(b),
            Link::Remote { .. } => None,
        }
    }

    /// One scan at the frontend's pose `online`, with the matcher's
    /// information about it: a node when the robot has moved enough since
    /// the last.
    /// `stamp` is the scan's in the trajectory (a resumed run's continue
    /// the checkpoint's).
    pub fn on_scan(
        &mut self,
        stamp: Stamp,
        online: Pose2,
        information: &Matrix3<f64>,
        scan: &LaserScan,
    ) {
        let is_node = self.node_online.last().is_none_or(|last| {
            let d = last.between(&online);
            d.x_m.hypot(d.y_m) >= self.cfg.node_min_travel_m
                || d.theta_rad.abs() >= self.cfg.node_min_turn_deg.to_radians()
        });
        if is_node {
            let k = self.node_online.len();
            self.node_online.push(online);
            self.sweeps_at_node = 0;
            let scan = Arc::new(KeptScan::new(scan).with_stamp(stamp));
            if let Some(d) = &mut self.delta {
                d.nodes.push(NodeInput {
                    stamp,
                    online,
                    information: *information,
                    scan: scan.clone(),
                });
            }
            match &mut self.link {
                Link::Inline(b) => {
                    b.add_node(stamp, online, *information, scan);
                    if self.step_on_scan {
                        if let Some(s) = b.step() {
                            self.set_solution(s);
                        }
                    }
                }
                Link::Remote { tx, .. } => {
                    if self.recent.len() >= RECENT_NODES {
                        self.recent.pop_front();
                    }
                    self.recent.push_back(RecentNode {
                        k,
                        scan: scan.clone(),
                        sweeps: Vec::new(),
                    });
                    let msg = ToBackend::Node {
                        stamp,
                        online,
                        scan,
                        information: *information,
                    };
                    if tx.send(msg).is_err() {
                        self.lost_nodes += 1;
                    }
                }
            }
            self.scan_node.push(k as u32);
        } else {
            self.scan_node
                .push(self.node_online.len().saturating_sub(1) as u32);
        }
        if let (Some(d), Some(&k)) = (&mut self.delta, self.scan_node.last()) {
            d.scan_nodes.push(k);
        }
        self.poll();
    }

    /// A sweep placed by the pipeline: readings' mounts relative to
    /// `reference`.
    /// At most `max_sweeps_per_node` are kept per node: a robot standing
    /// still sends sweeps for ever, and at one place the first few say
    /// what the rest would (memory grows with the path travelled, not with
    /// the run's duration).
    pub fn on_sweep(&mut self, sweep: &SonarSweep, reference: &Pose2) {
        let Some((node, rel)) = self.keep_sweep(reference) else {
            return;
        };
        let mut s = sweep.clone();
        for r in &mut s.readings {
            r.mount = rel.compose(&r.mount);
        }
        self.hand_over(node, KeptReadings::plain(&s));
    }

    /// A sweep as the sonar gave it (mounts on the robot), with the robot's
    /// place at each reading seen from `reference`: the same sweep
    /// [`on_sweep`](Self::on_sweep) keeps given the readings' mounts
    /// `place ∘ mount`, kept as those parts ([`KeptReadings::placed`]).
    pub fn on_sweep_placed(&mut self, sweep: &SonarSweep, places: &[Pose2], reference: &Pose2) {
        let Some((node, rel)) = self.keep_sweep(reference) else {
            return;
        };
        let kept = KeptReadings::placed(sweep, places, &rel, &mut self.layout);
        self.hand_over(node, kept);
    }

    /// Whether a sweep now is kept: its node and the node's view of
    /// `reference`, counted.
    fn keep_sweep(&mut self, reference: &Pose2) -> Option<(usize, Pose2)> {
        let node = self.node_online.len().checked_sub(1)?;
        if self.sweeps_at_node >= self.cfg.max_sweeps_per_node {
            self.sweeps_not_kept += 1;
            return None;
        }
        self.sweeps_at_node += 1;
        Some((node, self.node_online[node].between(reference)))
    }

    fn hand_over(&mut self, node: usize, sweep: KeptReadings) {
        let kept = KeptSweep {
            node,
            sweep: Arc::new(sweep),
        };
        if let Some(d) = &mut self.delta {
            d.sweeps.push(kept.clone());
        }
        match &mut self.link {
            Link::Inline(b) => b.add_kept_sweep(kept),
            Link::Remote { tx, .. } => {
                if let Some(r) = self.recent.back_mut().filter(|r| r.k == node) {
                    r.sweeps.push(kept.sweep.clone());
                }
                let _ = tx.send(ToBackend::Sweep(kept));
            }
        }
    }

    /// Takes the back end's newest solution, if one came.
    pub fn poll(&mut self) {
        if let Link::Remote {
            solutions,
            stats,
            last_stats,
            ..
        } = &mut self.link
        {
            if let Some(s) = solutions.take() {
                if s.generation > self.solution.generation {
                    self.solution = Arc::new(s);
                    self.solution_changed = true;
                }
            }
            if let Some(s) = stats.try_iter().last() {
                **last_stats = s;
            }
        }
    }

    /// A remote back end's newest redraw of the live maps, if one came,
    /// with what it lacks: the scans and sweeps of the nodes it had not
    /// had yet, at their online poses (the frame the redraw is in).
    pub fn take_live_redraw(&mut self) -> Option<(Mapper, Pose2, Completion)> {
        let Link::Remote { redraws, .. } = &mut self.link else {
            return None;
        };
        let r = redraws.take()?;
        if self.recent.front().is_some_and(|n| n.k > r.nodes) {
            tracing::warn!(
                drawn = r.nodes,
                first_kept = self.recent.front().map_or(0, |n| n.k),
                "the live maps' redraw lags more nodes than are kept: some are not drawn again"
            );
        }
        let rest = self
            .recent
            .iter()
            .filter(|n| n.k >= r.nodes)
            .filter_map(|n| {
                let online = *self.node_online.get(n.k)?;
                let sweeps = n.sweeps.iter().map(|s| s.sweep()).collect();
                Some((n.scan.scan(), online, sweeps))
            })
            .collect();
        Some((r.mapper, r.frame, rest))
    }

    /// Installs a solution (the final one of a remote back end).
    pub fn apply(&mut self, s: Solution) {
        if s.generation >= self.solution.generation {
            self.set_solution(s);
        }
    }

    /// The correction (optimised ∘ online⁻¹) for poses made at or after
    /// node `k`.
    fn correction_at(&self, k: usize) -> Pose2 {
        let solved = self.solution.poses.len().min(self.node_online.len());
        if solved == 0 {
            return Pose2::IDENTITY;
        }
        let k = k.min(solved - 1);
        self.solution.poses[k].compose(&self.node_online[k].inverse())
    }

    /// The correction for the newest pose: what the published pose takes.
    pub fn correction(&self) -> Pose2 {
        self.correction_at(usize::MAX)
    }

    /// The optimised pose of the `i`-th scan given to `on_scan`, whose
    /// online pose was `online`.
    pub fn corrected(&self, i: usize, online: &Pose2) -> Pose2 {
        let k = self.scan_node.get(i).map_or(usize::MAX, |&k| k as usize);
        self.correction_at(k).compose(online)
    }

    /// The latest solution's corrections, owned, for whoever has only the
    /// online poses (the writer streaming the journal): the `j`-th pose of
    /// a trajectory whose first `first` poses came before this frontend
    /// (a checkpoint's) is corrected as [`corrected`](Self::corrected)
    /// corrects the `(j - first)`-th scan.
    pub fn corrections(&self, first: u64) -> Corrections {
        let solved = self.solution.poses.len().min(self.node_online.len());
        Corrections {
            first,
            per_node: (0..solved).map(|k| self.correction_at(k)).collect(),
            scan_node: self.scan_node.clone(),
        }
    }

    /// Scans seen.
    pub fn scans(&self) -> usize {
        self.scan_node.len()
    }

    /// The back end's counts (inline: now; remote: as last reported).
    pub fn stats(&self) -> LoopStats {
        let mut s = match &self.link {
            Link::Inline(b) => b.stats(),
            Link::Remote { last_stats, .. } => (**last_stats).clone(),
        };
        s.sweeps_not_kept += self.sweeps_not_kept;
        s
    }

    pub fn solution(&self) -> &Solution {
        &self.solution
    }

    /// Inline: the final solve, applied.
    pub fn finish_inline(&mut self) {
        if let Link::Inline(b) = &mut self.link {
            let s = b.finish();
            self.set_solution(s);
        }
    }
}

/// A solution's corrections by scan: see [`LoopFront::corrections`].
#[derive(Clone, Debug, Default)]
pub struct Corrections {
    first: u64,
    per_node: Vec<Pose2>,
    scan_node: Vec<u32>,
}

impl Corrections {
    /// The optimised pose of the trajectory's `j`-th pose `online`.
    pub fn apply(&self, j: u64, online: &Pose2) -> Pose2 {
        let Some(i) = j.checked_sub(self.first) else {
            return *online;
        };
        let Some(last) = self.per_node.len().checked_sub(1) else {
            return *online;
        };
        let k = usize::try_from(i)
            .ok()
            .and_then(|i| self.scan_node.get(i))
            .map_or(last, |&k| (k as usize).min(last));
        self.per_node[k].compose(online)
    }
}
