//! The run summary: what a run did, measured, as `summary.json`.
//!
//! Owns the figures a person reads after a run (loop timing and overruns,
//! dropped messages, device outages, wall following, and in simulation the
//! trajectory error against the truth and the collisions), gathered from
//! the loops at the end and written atomically. Never measures anything
//! itself.

use std::path::Path;
use std::sync::atomic::Ordering;
use std::time::Duration;

use serde::Serialize;

use super::hub::{DeviceFlags, RouterCounters};
use super::stats::LoopReport;
use super::workers::{ControlWorker, MappingWorker, WallStats};
use crate::io::atomic::write_atomic;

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
}

#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct MappingReport {
    pub timing: LoopReport,
    pub scans: u64,
    pub poor_matches: u64,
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
    pub bumper_hits: u64,
}

#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct DroppedReport {
    pub mapping_queue: u64,
    pub control_sonar: u64,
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
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sim: Option<SimReport>,
}

impl RunSummary {
    pub fn collect(
        wall: Duration,
        mapping: &MappingWorker,
        control: &ControlWorker,
        router: &RouterCounters,
        flags: &DeviceFlags,
        sim: Option<SimReport>,
    ) -> RunSummary {
        let ps = mapping.pipeline.stats();
        RunSummary {
            wall_time_s: wall.as_secs_f64(),
            mapping: MappingReport {
                timing: mapping.stats.report(),
                scans: ps.scans,
                poor_matches: ps.poor_matches,
                match_p50_ms: ps.match_p50.as_secs_f64() * 1e3,
                match_p99_ms: ps.match_p99.as_secs_f64() * 1e3,
                scan_p50_ms: ps.scan_p50.as_secs_f64() * 1e3,
                scan_p99_ms: ps.scan_p99.as_secs_f64() * 1e3,
            },
            control: ControlReport {
                timing: control.stats.report(),
                wall_distance: control.wall_stats(),
                safety_stop_ticks: control.safety_stops,
                bumper_hits: control.bumper_hits,
            },
            dropped: DroppedReport {
                mapping_queue: router.map_dropped.load(Ordering::Relaxed),
                control_sonar: router.control_sonar_dropped.load(Ordering::Relaxed),
            },
            devices: DeviceReport {
                base_outages: flags.base_downs.load(Ordering::Relaxed),
                laser_outages: flags.laser_downs.load(Ordering::Relaxed),
            },
            sim,
        }
    }
}

/// Writes `summary.json` into `dir`, atomically.
pub fn write_summary(dir: &Path, s: &RunSummary) -> anyhow::Result<()> {
    let text = serde_json::to_string_pretty(s)?;
    write_atomic(&dir.join("summary.json"), text.as_bytes())?;
    Ok(())
}
