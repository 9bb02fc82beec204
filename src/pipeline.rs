//! The mapping pipeline: one scan or sonar sweep in, the pose estimate and
//! both maps updated. The same code serves the log replay, the simulator and
//! the robot daemon's mapping thread.
//!
//! Owns the order of one step of docs/model.md's "Incremental maximum-likelihood
//! scan matching" (match the scan by Eq. 7, then update m_l and m_f with it
//! at that pose) and the poses of sonar readings between scans (the latest
//! scan-matching correction applied to the odometry at each reading's own
//! time, so Eq. 8 fusion does not smear sonar by the robot's motion since
//! the last scan). It keeps per-scan latency (in bounded histograms) and
//! counts, and of the trajectory only its count, its last
//! [`RECENT_POSES`] poses and those not yet handed out: the trajectory goes
//! to disk through whoever takes the changes ([`Pipeline::take_changes`],
//! the writer thread's journal, docs/outputs.md), so what the pipeline
//! holds does not grow with the run's length. It never touches
//! the disk itself (files are `crate::io`'s, written by the runtime's
//! writer thread or at the end of a replay). It never reads the system
//! clock for anything but latency measurement, never blocks, and never
//! decides what a malformed input means: that is the caller's policy.
//!
//! Resuming ([`Pipeline::resume`]) takes a checkpoint read by
//! [`crate::io::checkpoint`]: both maps (exactly from its `maps.state`,
//! else each cell's class from the PGM pictures), with loop closure the
//! pose graph from its `graph.state` (else a new graph starts), and the
//! trajectory's count and last pose (the poses stay in the checkpoint's
//! journal); the first scans are then relocalised in the loaded m_l
//! ([`crate::matching::relocalise`]) before mapping goes on from the pose
//! found.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use anyhow::ensure;
use tracing::{debug, info, warn};

use crate::hal::sample::{LaserScan, Pose2, SonarSweep, Stamp};
use crate::io::checkpoint::{self, Checkpoint};
use crate::loops::front::{Corrections, Link, LoopFront};
use crate::loops::{Backend, GraphDelta, LoopsConfig};
use crate::mapping::grid::GridDelta;
use crate::mapping::{Mapper, MapperConfig};
use crate::matching::relocalise::{Relocalisation, RelocaliseConfig, Relocaliser};
use crate::matching::{
    Constraint, MatchOutcome, MatchStatus, MatcherConfig, PredictionSource, ScanMatcher,
};
use crate::stats::Histogram;

/// Poses of the trajectory the pipeline keeps for its own readers (the
/// latest pose, tests); the rest is on disk.
pub const RECENT_POSES: usize = 256;

/// Disagreements with the odometry warned about one by one; after these,
/// every hundredth.
const MAX_DISAGREEMENT_WARNINGS: u64 = 10;

/// What the pipeline is built from.
#[derive(Clone, Debug, PartialEq)]
pub struct PipelineConfig {
    pub mapper: MapperConfig,
    pub matcher: MatcherConfig,
    /// Use odometry for the prediction; false: constant velocity (laser-only
    /// mode) even where odometry is given.
    pub use_odometry: bool,
    /// Loop closure (`crate::loops`); `enabled = false` is the paper's
    /// matcher alone.
    pub loops: LoopsConfig,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        PipelineConfig {
            mapper: MapperConfig::default(),
            matcher: MatcherConfig::default(),
            use_odometry: true,
            loops: LoopsConfig::default(),
        }
    }
}

/// What one scan gave.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ScanOutcome {
    pub stamp: Stamp,
    /// The robot's estimated pose in the map frame.
    pub pose: Pose2,
    /// Match quality, 0..1 (mean likelihood-field value of the scan's points).
    pub quality: f64,
    /// The match was poor: `pose` is the motion prediction.
    pub poor_match: bool,
    /// Time spent matching (not mapping) this scan.
    pub match_time: Duration,
    /// The matcher's full report.
    pub detail: MatchOutcome,
}

/// Running figures.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PipelineStats {
    pub scans: u64,
    pub poor_matches: u64,
    /// Matched scans that left some direction to the motion model: σ of
    /// the scan alone along its weakest direction above the likelihood
    /// field's σ (`field_sigma_m`, the width of what one point can tell): a
    /// corridor whose walls are all the scan sees.
    pub weakly_constrained: u64,
    /// The median and the 90th percentile over matched scans of
    /// [`crate::matching::Constraint::weakest_sigma_m`] (σ of the scan alone
    /// along its weakest direction), metres: the larger, the less the scans
    /// pinned the pose.
    pub weakest_sigma_p50_m: f64,
    pub weakest_sigma_p90_m: f64,
    /// Scans whose match disagreed with the odometry (the scan put the
    /// robot outside the window the odometry allowed) and was trusted.
    pub odometry_disagreements: u64,
    /// Scans whose wide search set its best pose aside for another because
    /// the best put scan points where the laser map has seen through (a
    /// look-alike place); each is a debug line in the log.
    pub lookalikes_set_aside: u64,
    /// Laser hits kept out of the maps as someone moving: on news (only
    /// their free part drawn), held back in seen-through space, and of
    /// those the ones a later scan confirmed or not (`[mapping.moving]`).
    pub hits_on_news: u64,
    pub hits_held: u64,
    pub held_confirmed: u64,
    pub held_dropped: u64,
    pub sweeps: u64,
    /// Per-scan matching latency percentiles.
    pub match_p50: Duration,
    pub match_p99: Duration,
    pub match_max: Duration,
    /// Per-scan latency of matching plus both map updates.
    pub scan_p50: Duration,
    pub scan_p99: Duration,
}

/// What changed since the last [`Pipeline::take_changes`]: enough for a
/// mirror of the maps and trajectory (the writer thread's) to catch up.
#[derive(Clone, Debug, Default)]
pub struct Changes {
    pub laser: GridDelta,
    pub fused: GridDelta,
    /// Poses added to the trajectory, in order.
    pub poses: Vec<(Stamp, Pose2)>,
    /// What the pose graph gained (with loop closure, once
    /// [`Pipeline::keep_graph_state`] was called).
    pub graph: Option<Box<GraphDelta>>,
}

impl Changes {
    /// Adds the changes taken after these: the sum brings a mirror as far
    /// as both in order.
    pub fn absorb(&mut self, later: Changes) {
        self.laser.absorb(later.laser);
        self.fused.absorb(later.fused);
        self.poses.extend(later.poses);
        match (&mut self.graph, later.graph) {
            (Some(g), Some(l)) => g.absorb(*l),
            (g @ None, l) => *g = l,
            (Some(_), None) => {}
        }
    }
}

/// The pipeline's state.
pub struct Pipeline {
    config: PipelineConfig,
    matcher: ScanMatcher,
    mapper: Mapper,
    /// The trajectory's last [`RECENT_POSES`] poses.
    recent: VecDeque<(Stamp, Pose2)>,
    /// Poses in the trajectory (with a checkpoint's).
    poses: u64,
    /// Poses not yet handed out by `take_changes`, in order.
    untaken: Vec<(Stamp, Pose2)>,
    /// The latest scan, for Eq. 8, with the estimated pose it was taken at.
    latest_scan: Option<(LaserScan, Pose2)>,
    /// map ⊕ odom⁻¹ at the latest scan: odometry poses to map poses.
    correction: Option<Pose2>,
    match_time: Histogram,
    scan_time: Histogram,
    poor: u64,
    sweeps: u64,
    weak: u64,
    disagreements: u64,
    set_aside: u64,
    /// σ along the weakest direction of each matched scan, millimetres,
    /// bounded histogram (the figure is for the summary, not exact).
    weakest_mm: Histogram,
    /// Poses loaded from a checkpoint (the head of the trajectory).
    loaded_poses: u64,
    /// Added to new scans' stamps in the trajectory, so a resumed run's
    /// stamps continue after the checkpoint's (the daemon's clock restarts
    /// at zero with the process).
    stamp_offset_ns: i64,
    /// Waiting to find the robot in the loaded map.
    pending: Option<Box<Relocaliser>>,
    relocalisation: Option<Relocalisation>,
    /// Loop closure's frontend side, when enabled.
    loops: Option<LoopFront>,
    /// After [`Pipeline::finish_loops`]: the optimised trajectory and the
    /// maps redrawn at it, which the outputs then hold.
    closed: Option<Closed>,
    /// Where the live maps are ([`Pipeline::live_frame`]).
    live_frame: Pose2,
}

/// Both maps redrawn at the optimised poses and the corrections that make
/// the optimised trajectory from the journal's, owned: for the writer's
/// last generation.
#[derive(Clone, Debug)]
pub struct ClosedOutputs {
    pub laser: crate::mapping::OccupancyGrid,
    pub fused: crate::mapping::OccupancyGrid,
    pub corrections: Corrections,
}

/// The outputs once loops were closed at the end of a run.
struct Closed {
    corrections: Corrections,
    mapper: Mapper,
}

impl Pipeline {
    pub fn new(config: PipelineConfig) -> Pipeline {
        let loops = config.loops.enabled.then(|| {
            let backend = Backend::new(config.loops.clone(), config.matcher.clone());
            LoopFront::new(config.loops.clone(), Link::Inline(Box::new(backend)))
        });
        Pipeline {
            loops,
            closed: None,
            live_frame: Pose2::IDENTITY,
            matcher: ScanMatcher::new(config.matcher.clone()),
            mapper: Mapper::new(config.mapper.clone()),
            config,
            recent: VecDeque::with_capacity(RECENT_POSES),
            poses: 0,
            untaken: Vec::new(),
            latest_scan: None,
            correction: None,
            match_time: Histogram::new(),
            scan_time: Histogram::new(),
            poor: 0,
            sweeps: 0,
            weak: 0,
            disagreements: 0,
            set_aside: 0,
            weakest_mm: Histogram::new(),
            loaded_poses: 0,
            stamp_offset_ns: 0,
            pending: None,
            relocalisation: None,
        }
    }

    pub fn config(&self) -> &PipelineConfig {
        &self.config
    }

    /// Matches `scan` (Eq. 7) and adds it to both maps at the estimate.
    /// `odom` is the odometry pose at the scan's stamp (interpolated by the
    /// caller); ignored in laser-only mode.
    ///
    /// After [`resume`](Self::resume), the first scans are first
    /// relocalised in the loaded m_l; a scan that is not (and is not the
    /// last attempt) is neither matched nor mapped, and comes back flagged
    /// poor at the last loaded pose.
    pub fn on_scan(&mut self, scan: &LaserScan, odom: Option<Pose2>) -> ScanOutcome {
        let t0 = Instant::now();
        let odom = odom.filter(|_| self.config.use_odometry);
        let mut flag_poor = false;
        if let Some(mut r) = self.pending.take() {
            match r.attempt(scan) {
                Some(found) => {
                    flag_poor = !found.accepted;
                    if found.accepted {
                        info!(
                            x_m = found.pose.x_m,
                            y_m = found.pose.y_m,
                            theta_deg = found.pose.theta_rad.to_degrees(),
                            score = found.score,
                            attempts = found.attempts,
                            "relocalised in the loaded map"
                        );
                    } else {
                        warn!(
                            best_score = found.score,
                            attempts = found.attempts,
                            "relocalisation failed: mapping on from the last checkpoint pose (flagged)"
                        );
                    }
                    self.matcher.set_initial_pose(scan.stamp, found.pose);
                    if found.accepted {
                        // Match on against the old walls too, so the new
                        // map lies on the old one.
                        let (near, reach) = r.into_seed();
                        self.matcher.seed(near, &found.pose, reach);
                    }
                    self.relocalisation = Some(found);
                }
                None => {
                    let anchor = r.anchor();
                    self.pending = Some(r);
                    return self.unmapped(scan, anchor, t0);
                }
            }
        }
        let ml = self.mapper.laser_map();
        let m = self.matcher.step_with(scan, odom, |x, y, r, below| {
            ml.seen_free_around(x, y, r, below)
        });
        let match_time = t0.elapsed();
        self.mapper
            .integrate_laser_news(scan, &m.pose, self.matcher.news_beams());
        self.correction = odom.map(|o| m.pose.compose(&o.inverse()));
        match &mut self.latest_scan {
            Some((s, p)) => {
                s.clone_from(scan);
                *p = m.pose;
            }
            None => self.latest_scan = Some((scan.clone(), m.pose)),
        }
        let stamp = Stamp(scan.stamp.0.saturating_add(self.stamp_offset_ns));
        self.push_pose((stamp, m.pose));
        if let Some(l) = &mut self.loops {
            l.on_scan(stamp, m.pose, &m.information, scan);
        }
        self.adopt_live_redraw();
        let poor = m.status == MatchStatus::Poor || flag_poor;
        self.poor += u64::from(poor);
        debug!(
            stamp_s = scan.stamp.0 as f64 * 1e-9,
            x_m = m.pose.x_m,
            y_m = m.pose.y_m,
            theta_deg = m.pose.theta_rad.to_degrees(),
            status = ?m.status,
            quality = m.quality,
            points = m.points,
            weakest_sigma_m = m.constraint.weakest_sigma_m,
            scan_share = m.constraint.scan_share,
            disagreement = m.disagreement,
            "scan matched"
        );
        if m.status == MatchStatus::Matched {
            // Judged on the scan alone, not on its share against the
            // motion model: with good odometry (the simulator's) the motion
            // model carries most of every scan's weakest direction, and the
            // count would say nothing about the building.
            self.weak +=
                u64::from(m.constraint.weakest_sigma_m > self.config.matcher.field_sigma_m);
            // Recorded as a duration of that many microseconds: the
            // histogram's unit, reused for millimetres.
            let mm = (m.constraint.weakest_sigma_m * 1e3).min(1e9);
            self.weakest_mm.record(Duration::from_micros(mm as u64));
        }
        if m.lookalike_set_aside {
            self.set_aside += 1;
            debug!(
                stamp_s = scan.stamp.0 as f64 * 1e-9,
                total = self.set_aside,
                "a look-alike pose set aside: the best match put scan points in seen-through space"
            );
        }
        if m.disagreement {
            self.disagreements += 1;
            let d = m.predicted.between(&m.pose);
            if self.disagreements <= MAX_DISAGREEMENT_WARNINGS
                || self.disagreements.is_multiple_of(100)
            {
                warn!(
                    stamp_s = scan.stamp.0 as f64 * 1e-9,
                    off_m = d.x_m.hypot(d.y_m),
                    off_deg = d.theta_rad.to_degrees(),
                    quality = m.quality,
                    from_constant_velocity = m.chosen != m.source,
                    total = self.disagreements,
                    "the scan disagrees with the odometry: trusted the scan"
                );
            }
        }
        self.match_time.record(match_time);
        self.scan_time.record(t0.elapsed());
        ScanOutcome {
            stamp: scan.stamp,
            pose: m.pose,
            quality: m.quality,
            poor_match: poor,
            match_time,
            detail: m,
        }
    }

    /// Adds a sonar sweep to m_f by Eq. 8 against the latest scan. Each
    /// reading is placed at the robot's pose at its own stamp: the latest
    /// correction applied to `odom_at(stamp)`; without odometry (or before
    /// the first scan's correction), the latest estimate.
    /// Before a resumed run has found its pose, sweeps are not used.
    pub fn on_sonar(&mut self, sweep: &SonarSweep, odom_at: &dyn Fn(Stamp) -> Option<Pose2>) {
        self.sweeps += 1;
        if self.pending.is_some() {
            return;
        }
        let latest = self.last_pose().map(|s| s.1);
        let Some(reference) = self.latest_scan.as_ref().map(|s| s.1).or(latest) else {
            // Nothing to place the sonar against yet (no scan, no pose).
            return;
        };
        let pose_at = |t: Stamp| -> Pose2 {
            match (self.correction, self.config.use_odometry) {
                (Some(c), true) => odom_at(t).map_or(reference, |o| c.compose(&o)),
                _ => reference,
            }
        };
        // Mapper::integrate_sonar takes one robot pose per sweep and compares
        // each reading's mount with the scan in the robot frame. Expressing
        // every reading's mount in the frame of the latest scan's pose makes
        // both exact: the cells land where the sonar was at its stamp, and
        // Eq. 8 compares cone and beams in the same frame.
        let inv = reference.inverse();
        let mut local = sweep.clone();
        // Where the robot was at each reading, seen from the reference:
        // loop closure keeps the sweep as these and the mounts.
        let mut places = Vec::with_capacity(local.readings.len());
        for r in &mut local.readings {
            let place = inv.compose(&pose_at(r.stamp));
            r.mount = place.compose(&r.mount);
            places.push(place);
        }
        let scan = self.latest_scan.as_ref().map(|s| &s.0);
        self.mapper.integrate_sonar(&local, &reference, scan);
        if let Some(l) = &mut self.loops {
            l.on_sweep_placed(sweep, &places, &reference);
        }
    }

    /// Loop closure's frontend side, when enabled.
    pub fn loops(&self) -> Option<&LoopFront> {
        self.loops.as_ref()
    }

    pub fn loops_mut(&mut self) -> Option<&mut LoopFront> {
        self.loops.as_mut()
    }

    /// The latest loop-closure solution's corrections of the trajectory's
    /// poses (by their index in it, a checkpoint's first); `None` without
    /// loop closure.
    pub fn corrections(&self) -> Option<Corrections> {
        self.loops.as_ref().map(|l| {
            // A restored graph covers the checkpoint's poses too.
            l.corrections(self.loaded_poses.saturating_sub(l.restored_scans()))
        })
    }

    /// From now on [`take_changes`](Self::take_changes) hands over what
    /// the pose graph gained too (the writer's `graph.state`); without loop
    /// closure nothing changes. A replay, which writes no state, does not
    /// call this.
    pub fn keep_graph_state(&mut self) {
        if let Some(l) = &mut self.loops {
            l.keep_state();
        }
    }

    /// Ends a run with loop closure inline: the final solve, then both
    /// maps redrawn from the kept scans and sweeps at the optimised poses;
    /// [`outputs`](Self::outputs) holds those from then on. When no solve
    /// moved a pose (no loop accepted) the online maps stay the outputs.
    /// Without loop closure (or with the back end on another thread, or after a resume
    /// from pictures without a graph, whose loaded maps have no scans to
    /// redraw) nothing changes.
    pub fn finish_loops(&mut self) {
        let mapper_cfg = self.config.mapper.clone();
        let resumed = self
            .loops
            .as_ref()
            .is_some_and(|l| self.loaded_poses > l.restored_scans());
        let Some(l) = &mut self.loops else { return };
        let Some(_) = l.backend() else { return };
        l.finish_inline();
        if resumed {
            // The loaded maps are pictures, not the scans that made them:
            // a redraw from this run's scans alone would lose them.
            warn!("resumed run: the maps are not redrawn at the optimised poses");
            return;
        }
        if !l.backend().is_some_and(Backend::moved) {
            // No loop moved a pose: the online maps are the maps (a redraw
            // at the same poses, from the kept scans only, adds nothing).
            return;
        }
        let mapper = l.backend_mut().and_then(|b| {
            b.redraw(&mapper_cfg);
            b.take_redrawn()
        });
        if let Some(mapper) = mapper {
            self.set_closed(mapper);
        }
    }

    /// While running with the back end inline: once its latest solve has
    /// moved a node far enough from where the live maps drew it
    /// ([`crate::loops::LoopsConfig::redraw_live_min_move_m`]), both live
    /// maps are redrawn from the kept scans and sweeps at the optimised
    /// poses, in the frontend's frame ([`crate::loops::Backend::redraw_live`]),
    /// and take the old ones' place (the next changes taken hold the whole
    /// of both, for the writer's and the planner's mirrors). True when it
    /// redrew. Not after a resume from pictures without a graph
    /// (the loaded maps have no scans to redraw them from).
    pub fn redraw_live(&mut self) -> bool {
        let Some(mapper_cfg) = self.live_redraw_config() else {
            return false;
        };
        let Some((redrawn, _, frame)) = self
            .loops
            .as_mut()
            .and_then(|l| l.backend_mut())
            .and_then(|b| b.redraw_live(&mapper_cfg))
        else {
            return false;
        };
        self.mapper.adopt(redrawn);
        self.live_frame = frame;
        info!("live maps redrawn at the optimised poses");
        true
    }

    /// The mapping core's settings for redrawing the live maps, `None` when
    /// they are not to be redrawn: no loop closure, or a resume from
    /// pictures without a graph (the loaded maps have no scans to redraw
    /// them from).
    /// Where the live maps are: the optimised frame's point p lies at
    /// this ∘ p in them (identity until a live redraw,
    /// [`redraw_live`](Self::redraw_live)).
    pub fn live_frame(&self) -> Pose2 {
        self.live_frame
    }

    /// [`live_frame`](Self::live_frame) for the
    /// [`output_mapper`](Self::output_mapper)'s maps: identity once the
    /// maps were redrawn at the optimised poses.
    pub fn output_frame(&self) -> Pose2 {
        if self.closed.is_some() {
            Pose2::IDENTITY
        } else {
            self.live_frame
        }
    }

    pub fn live_redraw_config(&self) -> Option<MapperConfig> {
        let l = self.loops.as_ref()?;
        (self.loaded_poses <= l.restored_scans()).then(|| self.config.mapper.clone())
    }

    /// Takes a remote back end's redraw of the live maps, if one came
    /// ([`LoopFront::take_live_redraw`]), and draws on it what it lacks.
    fn adopt_live_redraw(&mut self) {
        let Some((redrawn, frame, rest)) = self.loops.as_mut().and_then(|l| l.take_live_redraw())
        else {
            return;
        };
        self.mapper.adopt(redrawn);
        self.live_frame = frame;
        // The live maps counted these when they first drew them.
        self.mapper.redraw_uncounted(|m| {
            for (scan, pose, sweeps) in &rest {
                m.integrate_laser(scan, pose);
                for sweep in sweeps {
                    m.integrate_sonar(sweep, pose, Some(scan));
                }
            }
        });
        info!(
            drawn_after = rest.len(),
            "live maps redrawn at the optimised poses"
        );
    }

    /// Copies of the outputs made by [`finish_loops`](Self::finish_loops):
    /// (m_l, m_f, optimised trajectory).
    pub fn closed_outputs(&self) -> Option<ClosedOutputs> {
        self.closed.as_ref().map(|c| ClosedOutputs {
            laser: c.mapper.laser_map().clone(),
            fused: c.mapper.fused_map().clone(),
            corrections: c.corrections.clone(),
        })
    }

    /// Makes `mapper` (maps redrawn at the optimised poses) and the
    /// optimised trajectory the outputs.
    pub fn set_closed(&mut self, mapper: Mapper) {
        let corrections = self.corrections().unwrap_or_default();
        self.closed = Some(Closed {
            corrections,
            mapper,
        });
    }

    /// The closed maps (after [`finish_loops`](Self::finish_loops)
    /// redrew them), else the online ones.
    pub fn output_mapper(&self) -> &Mapper {
        self.closed.as_ref().map_or(&self.mapper, |c| &c.mapper)
    }

    pub fn mapper(&self) -> &Mapper {
        &self.mapper
    }

    pub fn matcher(&self) -> &ScanMatcher {
        &self.matcher
    }

    /// The trajectory's last poses (at most [`RECENT_POSES`]), in order:
    /// the whole trajectory is on disk (docs/outputs.md).
    pub fn recent_trajectory(&self) -> impl ExactSizeIterator<Item = &(Stamp, Pose2)> + '_ {
        self.recent.iter()
    }

    /// The trajectory's last pose.
    pub fn last_pose(&self) -> Option<(Stamp, Pose2)> {
        self.recent.back().copied()
    }

    /// Poses in the trajectory, a checkpoint's included.
    pub fn pose_count(&self) -> u64 {
        self.poses
    }

    /// Poses held in memory (the recent window and those not yet taken):
    /// bounded as long as someone takes the changes.
    pub fn poses_held(&self) -> usize {
        self.recent.len() + self.untaken.len()
    }

    /// The poses added since the last call (or `take_changes`), in order.
    pub fn take_poses(&mut self) -> Vec<(Stamp, Pose2)> {
        std::mem::take(&mut self.untaken)
    }

    fn push_pose(&mut self, pose: (Stamp, Pose2)) {
        if self.recent.len() == RECENT_POSES {
            self.recent.pop_front();
        }
        self.recent.push_back(pose);
        self.untaken.push(pose);
        self.poses += 1;
    }

    pub fn stats(&self) -> PipelineStats {
        PipelineStats {
            scans: self.poses - self.loaded_poses,
            poor_matches: self.poor,
            weakly_constrained: self.weak,
            weakest_sigma_p50_m: self.weakest_mm.percentile(50.0).as_micros() as f64 * 1e-3,
            weakest_sigma_p90_m: self.weakest_mm.percentile(90.0).as_micros() as f64 * 1e-3,
            odometry_disagreements: self.disagreements,
            lookalikes_set_aside: self.set_aside,
            hits_on_news: self.mapper.stats().beams_news,
            hits_held: self.mapper.stats().beams_held,
            held_confirmed: self.mapper.stats().held_confirmed,
            held_dropped: self.mapper.stats().held_dropped,
            sweeps: self.sweeps,
            match_p50: self.match_time.percentile(50.0),
            match_p99: self.match_time.percentile(99.0),
            match_max: self.match_time.max(),
            scan_p50: self.scan_time.percentile(50.0),
            scan_p99: self.scan_time.percentile(99.0),
        }
    }

    /// The tiles of both maps written, and the poses added, since the last
    /// call (everything, the first time): cheap on the mapping tick, the
    /// copy is proportional to what changed.
    pub fn take_changes(&mut self) -> Changes {
        let (laser, fused) = self.mapper.maps_mut();
        Changes {
            laser: laser.take_changes(),
            fused: fused.take_changes(),
            poses: std::mem::take(&mut self.untaken),
            graph: self
                .loops
                .as_mut()
                .and_then(LoopFront::take_delta)
                .map(Box::new),
        }
    }

    /// Continues the checkpoint `ckpt` in this fresh pipeline: both maps
    /// (exactly, from its maps state; else lossy: each cell's class comes
    /// back at the grid's clamp bounds), with loop closure its pose graph
    /// (from its graph state, so new nodes append to it and loops may close
    /// against the nodes from before; else a new graph), and the
    /// trajectory; the next scans are relocalised against the loaded m_l
    /// around the trajectory's last pose (see [`RelocaliseConfig`]). The
    /// pipeline is unchanged on error.
    pub fn resume(
        &mut self,
        ckpt: &Checkpoint,
        reloc: &RelocaliseConfig,
    ) -> anyhow::Result<ResumeInfo> {
        ensure!(
            self.poses == 0 && self.mapper.laser_map().bounds().is_none(),
            "resuming needs a fresh pipeline"
        );
        let cell = self.mapper.laser_map().cell_size_m();
        let res = ckpt.laser.meta.resolution_m;
        ensure!(
            (res - cell).abs() <= 1e-9 * cell,
            "{}: resolution {res} m differs from the grid's cell size {cell} m",
            ckpt.dir.display()
        );
        let exact = ckpt.maps_state.as_ref().filter(|m| {
            let same = (m.cell_size_m - cell).abs() <= 1e-12 * cell;
            if !same {
                warn!(
                    state_cell_m = m.cell_size_m,
                    grid_cell_m = cell,
                    "maps.state: another cell size; resuming from the PGM picture"
                );
            }
            same
        });
        let (grid_l, grid_f) = self.mapper.maps_mut();
        let (laser_cells, fused_cells) = match exact {
            Some(m) => {
                let beyond = m.laser.load_into(grid_l) + m.fused.load_into(grid_f);
                if beyond > 0 {
                    warn!(
                        tiles = beyond,
                        "maps.state: tiles beyond the grid's extent left out"
                    );
                }
                (class_counts(grid_l), class_counts(grid_f))
            }
            None => (
                checkpoint::fill_grid(grid_l, &ckpt.laser),
                checkpoint::fill_grid(grid_f, &ckpt.fused),
            ),
        };
        let mut graph_nodes = None;
        if let (Some(l), Some(g)) = (&mut self.loops, &ckpt.graph_state) {
            if l.restore(g) {
                graph_nodes = Some(g.nodes.len());
            } else {
                warn!("graph.state: not restored (inconsistent); a new pose graph is started");
            }
        }
        if let (Some(l), None) = (&mut self.loops, graph_nodes) {
            // A new graph: the loaded poses have no nodes in it.
            l.set_first_scan(ckpt.trajectory.poses);
        }
        let last = ckpt.trajectory.last;
        self.loaded_poses = ckpt.trajectory.poses;
        self.poses = ckpt.trajectory.poses;
        self.stamp_offset_ns = last.map_or(0, |(t, _)| t.0.max(0));
        // The loaded poses stay in the checkpoint's journal, which the
        // writer continues; only the last is kept here.
        self.recent.clear();
        self.recent.extend(last);
        let anchor = last.map_or(Pose2::IDENTITY, |(_, p)| p);
        self.pending = Some(Box::new(Relocaliser::new(
            &ckpt.laser.surface_centres(),
            anchor,
            reloc.clone(),
            &self.config.matcher,
        )));
        Ok(ResumeInfo {
            poses: self.loaded_poses,
            last,
            laser_cells,
            fused_cells,
            exact_maps: exact.is_some(),
            graph_nodes,
        })
    }

    /// Relocalisation after a resume: `None` before a resume or while it is
    /// still looking.
    pub fn relocalisation(&self) -> Option<&Relocalisation> {
        self.relocalisation.as_ref()
    }

    /// True while a resumed run has not yet found (or given up finding) its
    /// pose.
    pub fn relocalising(&self) -> bool {
        self.pending.is_some()
    }

    /// Poses in the trajectory that came from a checkpoint.
    pub fn loaded_poses(&self) -> u64 {
        self.loaded_poses
    }

    /// A scan seen while relocalising: not matched, not mapped.
    fn unmapped(&mut self, scan: &LaserScan, at: Pose2, t0: Instant) -> ScanOutcome {
        self.poor += 1;
        let match_time = t0.elapsed();
        ScanOutcome {
            stamp: scan.stamp,
            pose: at,
            quality: 0.0,
            poor_match: true,
            match_time,
            detail: MatchOutcome {
                pose: at,
                predicted: at,
                source: PredictionSource::Odometry,
                status: MatchStatus::Poor,
                quality: 0.0,
                points: 0,
                window_xy_m: 0.0,
                window_theta_rad: 0.0,
                information: nalgebra::Matrix3::zeros(),
                constraint: Constraint::NONE,
                disagreement: false,
                chosen: PredictionSource::Odometry,
                inserted: false,
                lookalike_set_aside: false,
            },
        }
    }
}

/// What [`Pipeline::resume`] loaded.
#[derive(Clone, Debug, PartialEq)]
pub struct ResumeInfo {
    /// Poses of the loaded trajectory.
    pub poses: u64,
    /// Its last pose (where relocalisation searches around), if any.
    pub last: Option<(Stamp, Pose2)>,
    /// Cells loaded into m_l and m_f as (occupied, free).
    pub laser_cells: (usize, usize),
    pub fused_cells: (usize, usize),
    /// The maps came from the state file, exactly (else from the pictures).
    pub exact_maps: bool,
    /// Nodes of the pose graph restored (`None`: no graph was restored).
    pub graph_nodes: Option<usize>,
}

/// A grid's (occupied, free) cells.
fn class_counts(g: &crate::mapping::OccupancyGrid) -> (usize, usize) {
    let (mut occ, mut free) = (0, 0);
    g.for_each_known(|_, u| match g.classify_units(u) {
        crate::mapping::Occupancy::Occupied => occ += 1,
        crate::mapping::Occupancy::Free => free += 1,
        crate::mapping::Occupancy::Unknown => {}
    });
    (occ, free)
}
