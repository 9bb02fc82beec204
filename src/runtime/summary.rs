//! The run summary: what a run did, measured, as `summary.json`.
//!
//! Owns the figures a person reads after a run (loop timing and overruns,
//! dropped messages, device outages, wall following, and in simulation the
//! trajectory error against the truth and the collisions), gathered from
//! the loops at the end; the writer thread puts it into the last
//! generation of files. Never measures anything itself.

use std::sync::atomic::Ordering;
use std::time::Duration;

use serde::Serialize;

pub use super::coverage::CoverageReport;
use super::explore::ExploreWorker;
use super::hub::{DeviceFlags, RouterCounters};
use super::stats::LoopReport;
use super::workers::{ControlWorker, MappingWorker, WallStats};
use super::writer::WriterCounters;
use crate::control::explore::ExploreStats;
use crate::sim::score::MapScores;

/// Simulation-only figures.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct SimReport {
    pub sim_time_s: f64,
    pub trajectory_rms_m: f64,
    pub trajectory_max_m: f64,
    pub heading_rms_deg: f64,
    pub poses_compared: u64,
    pub collisions: u64,
    /// The true distance to the followed wall while following a straight
    /// stretch of it (corners and doorways left out).
    pub true_wall_distance: WallStats,
    /// How much of the reachable floor the fused map knows as free.
    pub coverage: CoverageReport,
    /// Where the robot really ended, from where it really started.
    pub end_distance_from_start_m: f64,
    /// How fast it was really moving at the end.
    pub end_speed_mps: f64,
    pub end_turn_radps: f64,
    /// m_l and m_f against the true world: precision and recall at 0.15 m
    /// (`src/sim/score.rs`).
    pub maps: MapScores,
}

#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct MappingReport {
    pub timing: LoopReport,
    pub scans: u64,
    pub poor_matches: u64,
    /// Matched scans that left some direction to the motion model: the
    /// scan alone pinned its weakest direction less well than the
    /// likelihood field's σ (a corridor whose walls are all it sees).
    pub weakly_constrained_scans: u64,
    /// Median and 90th percentile over matched scans of the scan's own σ
    /// along its weakest direction (1/√ of its information matrix's
    /// smallest eigenvalue, heading counted at a 1 m lever arm), metres.
    pub weakest_sigma_p50_m: f64,
    pub weakest_sigma_p90_m: f64,
    /// Scans that put the robot outside the window the odometry allowed
    /// (a slipping wheel, a frozen or jumping encoder): the scan was
    /// trusted, and each is a warning in the log.
    pub odometry_disagreements: u64,
    /// Scans whose wide search set its best pose aside for another because
    /// the best put scan points where the laser map has seen through (a
    /// look-alike place); each is a debug line in the log.
    pub lookalikes_set_aside: u64,
    /// Laser hits on someone moving, kept out of both maps: hits on what
    /// the recent scans saw through (drawn free only), hits held back in
    /// space the map had seen free, and of those the ones a scan a moment
    /// later confirmed (drawn whole) or not (`[mapping.moving]`).
    pub hits_on_news: u64,
    pub hits_held: u64,
    pub held_confirmed: u64,
    pub held_dropped: u64,
    pub match_p50_ms: f64,
    pub match_p99_ms: f64,
    /// Matching plus both map updates, per scan.
    pub scan_p50_ms: f64,
    pub scan_p99_ms: f64,
}

#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct ControlReport {
    pub timing: LoopReport,
    /// Wall distance as the controller measured it while following.
    pub wall_distance: WallStats,
    pub safety_stop_ticks: u64,
    /// Of those, ticks stopped because the mapping loop had stalled.
    pub mapping_stall_stop_ticks: u64,
    pub bumper_hits: u64,
    /// `control.mode`: "explore" or "wall_follow".
    pub mode: String,
    /// Times the progress monitor found the robot getting nowhere.
    pub stuck_events: u64,
}

/// What exploration did (`control.mode = "explore"`).
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct ExploreReport {
    /// Where it ended: "exploring", "returning", or "explored".
    pub state: String,
    /// Seconds from the first plan to standing at the start; `None`: not
    /// done.
    pub explored_after_s: Option<f64>,
    /// The planning loop's timing (a tick is one plan).
    pub timing: LoopReport,
    #[serde(flatten)]
    pub stats: ExploreStats,
}

#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct DroppedReport {
    pub mapping_queue: u64,
    pub control_sonar: u64,
}

/// What the writer thread did while the run went on.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct CheckpointReport {
    pub written: u64,
    pub failed: u64,
    /// Merged into the next one because the writer was still busy.
    pub merged: u64,
}

#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct DeviceReport {
    pub base_outages: u64,
    pub laser_outages: u64,
}

/// Everything in `summary.json`.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct RunSummary {
    pub wall_time_s: f64,
    pub mapping: MappingReport,
    pub control: ControlReport,
    pub dropped: DroppedReport,
    pub devices: DeviceReport,
    pub checkpoints: CheckpointReport,
    /// Loop closure's counts and times (absent when it is off).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub loops: Option<crate::loops::LoopStats>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub explore: Option<ExploreReport>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sim: Option<SimReport>,
    /// The recording and the live view, when there was one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub record: Option<crate::record::RecordReport>,
}

impl RunSummary {
    #[allow(clippy::too_many_arguments)]
    pub fn collect(
        wall: Duration,
        mapping: &MappingWorker,
        control: &ControlWorker,
        explore: Option<&ExploreWorker>,
        router: &RouterCounters,
        flags: &DeviceFlags,
        writer: &WriterCounters,
        sim: Option<SimReport>,
    ) -> RunSummary {
        let ps = mapping.pipeline.stats();
        RunSummary {
            wall_time_s: wall.as_secs_f64(),
            mapping: MappingReport {
                timing: mapping.stats.report(),
                scans: ps.scans,
                poor_matches: ps.poor_matches,
                weakly_constrained_scans: ps.weakly_constrained,
                weakest_sigma_p50_m: ps.weakest_sigma_p50_m,
                weakest_sigma_p90_m: ps.weakest_sigma_p90_m,
                odometry_disagreements: ps.odometry_disagreements,
                lookalikes_set_aside: ps.lookalikes_set_aside,
                hits_on_news: ps.hits_on_news,
                hits_held: ps.hits_held,
                held_confirmed: ps.held_confirmed,
                held_dropped: ps.held_dropped,
                match_p50_ms: ps.match_p50.as_secs_f64() * 1e3,
                match_p99_ms: ps.match_p99.as_secs_f64() * 1e3,
                scan_p50_ms: ps.scan_p50.as_secs_f64() * 1e3,
                scan_p99_ms: ps.scan_p99.as_secs_f64() * 1e3,
            },
            control: ControlReport {
                timing: control.stats.report(),
                wall_distance: control.wall_stats(),
                safety_stop_ticks: control.safety_stops,
                mapping_stall_stop_ticks: control.mapping_stall_stops,
                bumper_hits: control.bumper_hits,
                mode: control.controller.config().mode.name().to_string(),
                stuck_events: control.controller.stuck_events(),
            },
            explore: explore.map(|e| {
                let stats = e.explore_stats().clone();
                ExploreReport {
                    state: e.state().word().to_string(),
                    explored_after_s: stats.explored_after_s,
                    timing: e.stats.report(),
                    stats,
                }
            }),
            dropped: DroppedReport {
                mapping_queue: router.map_dropped.load(Ordering::Relaxed),
                control_sonar: router.control_sonar_dropped.load(Ordering::Relaxed),
            },
            devices: DeviceReport {
                base_outages: flags.base_downs.load(Ordering::Relaxed),
                laser_outages: flags.laser_downs.load(Ordering::Relaxed),
            },
            checkpoints: CheckpointReport {
                written: writer.checkpoints_written.load(Ordering::Relaxed),
                failed: writer.checkpoints_failed.load(Ordering::Relaxed),
                merged: writer.checkpoints_merged.load(Ordering::Relaxed),
            },
            loops: mapping.pipeline.loops().map(|l| l.stats()),
            sim,
            record: None,
        }
    }
}

impl RunSummary {
    /// `summary.json`'s contents.
    pub fn to_json(&self) -> anyhow::Result<Vec<u8>> {
        let mut v = serde_json::to_vec_pretty(self)?;
        v.push(b'\n');
        Ok(v)
    }
}
