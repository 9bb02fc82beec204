//! The pose graph as a state that survives a restart (docs/outputs.md,
//! "State files"): what a resumed run needs to continue the same graph.
//!
//! Owns the graph's hand-over from the mapping thread to the writer
//! thread and its restored form. The mapping thread never copies the graph:
//! it hands over only what was added since the last hand-over
//! ([`GraphDelta`]: the new key scans, behind the same `Arc` the back end
//! holds, the new kept sweeps, the node of each new scan) and the latest
//! solution as the `Arc` it already holds; the writer folds the deltas into
//! a [`GraphState`] and writes it whole ([`crate::io::state`]).
//!
//! What is kept is what cannot be recomputed: each node's inputs (stamp,
//! online pose, the matcher's information, the scan), the kept sweeps, the
//! back end's latest solution (optimised poses, every edge with its
//! information, the submaps' last loops), its counts, and which node each
//! scan of the trajectory belongs to. The rest (the scans' thinned points,
//! the path lengths, the submaps, the sequential edges of nodes added after
//! the solution) is a pure function of those and is rebuilt on restore by
//! the same code that built it ([`super::Backend::restore`]). Never touches
//! the disk.

use std::sync::Arc;

use nalgebra::Matrix3;

use super::kept::{KeptReadings, KeptScan};
use super::{LoopStats, Solution};
use crate::hal::sample::{Pose2, Stamp};

/// A key scan as the frontend made it: what a node is built from.
#[derive(Clone, Debug, PartialEq)]
pub struct NodeInput {
    pub stamp: Stamp,
    /// The frontend's estimate when the node was made.
    pub online: Pose2,
    /// The matcher's information about `online` (map frame; zero when the
    /// scan was not matched).
    pub information: Matrix3<f64>,
    /// The scan, as the back end keeps it ([`KeptScan::scan`] gives it
    /// back exactly).
    pub scan: Arc<KeptScan>,
}

/// A sonar sweep kept for the redraw: its readings' mounts relative to
/// node `node`'s online pose ([`KeptReadings::sweep`] gives them).
#[derive(Clone, Debug, PartialEq)]
pub struct KeptSweep {
    pub node: usize,
    pub sweep: Arc<KeptReadings>,
}

/// What the graph gained since the last hand-over.
#[derive(Clone, Debug, Default)]
pub struct GraphDelta {
    /// Nodes, in order, following those handed over before.
    pub nodes: Vec<NodeInput>,
    pub sweeps: Vec<KeptSweep>,
    /// Per scan of the trajectory since, the node at or before it.
    pub scan_nodes: Vec<u32>,
    /// The frontend's latest solution, when it changed.
    pub solution: Option<Arc<Solution>>,
    /// Nodes the back end had searched for loops, as last known.
    pub searched: usize,
    /// The back end's counts, as last known.
    pub stats: LoopStats,
    /// The trajectory's index of the graph's first scan (see
    /// [`GraphState::first_scan`]).
    pub first_scan: u64,
}

impl GraphDelta {
    /// Adds a delta taken after this one.
    pub fn absorb(&mut self, later: GraphDelta) {
        self.nodes.extend(later.nodes);
        self.sweeps.extend(later.sweeps);
        self.scan_nodes.extend(later.scan_nodes);
        if later.solution.is_some() {
            self.solution = later.solution;
        }
        self.searched = later.searched;
        self.stats = later.stats;
        self.first_scan = later.first_scan;
    }
}

/// The whole graph: the deltas folded together, or a state file read back.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GraphState {
    pub nodes: Vec<NodeInput>,
    /// Sorted by node (a sweep always belongs to the newest node).
    pub sweeps: Vec<KeptSweep>,
    /// The back end's latest solution as the frontend had it: its poses
    /// are those of the first `solution.poses.len()` nodes.
    pub solution: Arc<Solution>,
    /// Nodes searched for loops (the rest are searched after a restore).
    pub searched: usize,
    pub stats: LoopStats,
    /// The node of each scan of the trajectory, run-length coded:
    /// (node, scans), in order. Scans only ever go to the newest node,
    /// so a run per node.
    pub scan_runs: Vec<(u32, u32)>,
    /// The trajectory's index of the first of those scans: 0 for a graph
    /// begun with the trajectory, the poses loaded before it for one begun
    /// by a run resumed from pictures (the loaded poses have no nodes).
    pub first_scan: u64,
}

impl GraphState {
    /// Brings the state up to date with a delta taken after it.
    pub fn apply(&mut self, d: &GraphDelta) {
        self.nodes.extend(d.nodes.iter().cloned());
        self.sweeps.extend(d.sweeps.iter().cloned());
        for &n in &d.scan_nodes {
            match self.scan_runs.last_mut() {
                Some((node, count)) if *node == n => *count = count.saturating_add(1),
                _ => self.scan_runs.push((n, 1)),
            }
        }
        if let Some(s) = &d.solution {
            self.solution = s.clone();
        }
        self.searched = d.searched;
        self.stats = d.stats.clone();
        self.first_scan = d.first_scan;
    }

    /// Scans of the trajectory the state covers.
    pub fn scans(&self) -> u64 {
        self.scan_runs.iter().map(|&(_, n)| u64::from(n)).sum()
    }

    /// Whether the parts refer to each other consistently: sweeps and scans
    /// to existing nodes in order, the solution's poses and edges to
    /// existing nodes. What a state file read back must be before it is
    /// restored; the reason when not.
    pub fn check(&self) -> Result<(), String> {
        let n = self.nodes.len();
        let mut last = 0;
        for s in &self.sweeps {
            if s.node >= n || s.node < last {
                return Err(format!("a sweep of node {} (of {n}) out of order", s.node));
            }
            last = s.node;
        }
        let mut last = None;
        for &(node, count) in &self.scan_runs {
            if node as usize >= n || last.is_some_and(|l| node <= l) || count == 0 {
                return Err(format!(
                    "a run of scans of node {node} (of {n}) out of order"
                ));
            }
            last = Some(node);
        }
        if self.solution.poses.len() > n {
            return Err(format!(
                "a solution of {} poses for {n} nodes",
                self.solution.poses.len()
            ));
        }
        let solved = self.solution.poses.len();
        if let Some(e) = self
            .solution
            .edges
            .iter()
            .find(|e| e.from >= solved || e.to >= solved || e.from == e.to)
        {
            return Err(format!(
                "an edge {} -> {} beyond the solution's {solved} nodes",
                e.from, e.to
            ));
        }
        if let Some(l) = self
            .solution
            .last_loop
            .iter()
            .flatten()
            .find(|&&l| l >= solved)
        {
            return Err(format!(
                "a submap's last loop from node {l}, beyond the solution's {solved} nodes"
            ));
        }
        let finite = |p: &Pose2| p.x_m.is_finite() && p.y_m.is_finite() && p.theta_rad.is_finite();
        if let Some(k) = self
            .nodes
            .iter()
            .position(|n| !finite(&n.online) || n.information.iter().any(|v| !v.is_finite()))
        {
            return Err(format!(
                "node {k}: a pose or information that is not a number"
            ));
        }
        if let Some(k) = self.solution.poses.iter().position(|p| !finite(p)) {
            return Err(format!("the solution's pose {k} is not a number"));
        }
        if let Some(e) = self
            .solution
            .edges
            .iter()
            .find(|e| !finite(&e.z) || e.information.iter().any(|v| !v.is_finite()))
        {
            return Err(format!(
                "an edge {} -> {} that is not a number",
                e.from, e.to
            ));
        }
        Ok(())
    }
}
