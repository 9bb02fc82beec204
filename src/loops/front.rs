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
//! the sender.

use std::sync::Arc;

use crossbeam_channel::{Receiver, Sender};
use nalgebra::Matrix3;

use super::{Backend, LoopStats, LoopsConfig, Solution};
use crate::hal::latest::LatestReceiver;
use crate::hal::sample::{LaserScan, Pose2, SonarSweep, Stamp};

/// What the mapping thread hands the back end.
#[derive(Clone, Debug)]
pub enum ToBackend {
    Node {
        stamp: Stamp,
        online: Pose2,
        scan: Arc<LaserScan>,
        /// The matcher's information about `online` (map frame; zero
        /// when the scan was not matched).
        information: Matrix3<f64>,
    },
    /// A sweep whose readings' mounts are relative to `reference`.
    Sweep { sweep: SonarSweep, reference: Pose2 },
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
    },
}

/// The frontend's loop-closure state.
pub struct LoopFront {
    cfg: LoopsConfig,
    link: Link,
    /// Online pose of every node.
    node_online: Vec<Pose2>,
    /// Per scan given to `on_scan`, the node at or before it.
    scan_node: Vec<u32>,
    solution: Solution,
    /// Inline: search and solve right after each node (a replay); false
    /// when the caller steps the back end itself ([`step_inline`](Self::step_inline)).
    step_on_scan: bool,
    /// Nodes lost because the back end's thread had gone.
    pub lost_nodes: u64,
}

impl LoopFront {
    pub fn new(cfg: LoopsConfig, link: Link) -> LoopFront {
        LoopFront {
            cfg,
            link,
            node_online: Vec::new(),
            scan_node: Vec::new(),
            solution: Solution::default(),
            step_on_scan: true,
            lost_nodes: 0,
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
                self.solution = s;
                true
            }
            None => false,
        }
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
    pub fn on_scan(&mut self, online: Pose2, information: &Matrix3<f64>, scan: &LaserScan) {
        let is_node = self.node_online.last().is_none_or(|last| {
            let d = last.between(&online);
            d.x_m.hypot(d.y_m) >= self.cfg.node_min_travel_m
                || d.theta_rad.abs() >= self.cfg.node_min_turn_deg.to_radians()
        });
        if is_node {
            let k = self.node_online.len();
            self.node_online.push(online);
            let scan = Arc::new(scan.clone());
            match &mut self.link {
                Link::Inline(b) => {
                    b.add_node(scan.stamp, online, *information, scan);
                    if self.step_on_scan {
                        if let Some(s) = b.step() {
                            self.solution = s;
                        }
                    }
                }
                Link::Remote { tx, .. } => {
                    let msg = ToBackend::Node {
                        stamp: scan.stamp,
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
        self.poll();
    }

    /// A sweep placed by the pipeline: readings' mounts relative to
    /// `reference`.
    pub fn on_sweep(&mut self, sweep: &SonarSweep, reference: &Pose2) {
        if self.node_online.is_empty() {
            return;
        }
        match &mut self.link {
            Link::Inline(b) => b.add_sweep(sweep, reference),
            Link::Remote { tx, .. } => {
                let _ = tx.send(ToBackend::Sweep {
                    sweep: sweep.clone(),
                    reference: *reference,
                });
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
                    self.solution = s;
                }
            }
            if let Some(s) = stats.try_iter().last() {
                **last_stats = s;
            }
        }
    }

    /// Installs a solution (the final one of a remote back end).
    pub fn apply(&mut self, s: Solution) {
        if s.generation >= self.solution.generation {
            self.solution = s;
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
        match &self.link {
            Link::Inline(b) => b.stats(),
            Link::Remote { last_stats, .. } => (**last_stats).clone(),
        }
    }

    pub fn solution(&self) -> &Solution {
        &self.solution
    }

    /// Inline: the final solve, applied.
    pub fn finish_inline(&mut self) {
        if let Link::Inline(b) = &mut self.link {
            let s = b.finish();
            self.solution = s;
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
