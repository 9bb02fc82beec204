//! `fusemapd bench soak`: a long simulated run that watches the process's
//! resident memory.
//!
//! The daemon is meant to run for weeks. What it holds must not grow with
//! running time except the products it is there to build: the maps (which
//! stop growing once the building is mapped); the trajectory and the
//! simulator's true one go to journals on disk as they come
//! (docs/outputs.md), so the process keeps only their recent poses. The soak
//! runs one world in simulated time for hours, samples the resident set
//! size every few simulated minutes, and fits a line through the samples
//! after a warm-up (the first hour, or the first quarter of a shorter run,
//! while the robot is still discovering the building and the allocator is
//! finding its sizes). The slope, in MiB per hour, is the figure
//! `BENCHMARKS.md` records, beside how fast the journal grows on disk.

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use serde::Serialize;

use crate::config::Config;
use crate::control::DriveMode;
use crate::io::atomic::write_atomic;
use crate::runtime::simrun::{run_sim, MemorySample, SimOptions};
use crate::sim::{SimConfig, World};

/// What to soak.
pub struct SoakOptions {
    pub world_name: String,
    pub world: World,
    pub duration: Duration,
    pub every: Duration,
    pub seed: u64,
    pub out_dir: PathBuf,
    pub progress: bool,
    pub stop: Option<Arc<AtomicBool>>,
    /// The command line, for the report.
    pub command: String,
}

/// What a soak measured.
#[derive(Debug, Clone, Serialize)]
pub struct SoakReport {
    pub command: String,
    pub world: String,
    pub seed: u64,
    pub sim_hours: f64,
    pub wall_time_s: f64,
    pub scans: u64,
    /// Samples from this simulated time on are fitted.
    pub warm_up_h: f64,
    /// Least-squares slope of the resident memory after the warm-up.
    pub slope_mib_per_h: f64,
    /// How fast the trajectory journal grew on disk (it is not held in
    /// memory).
    pub journal_mib_per_h: f64,
    /// Poses of the trajectory the pipeline held at the end (its recent
    /// window and those not yet handed to the writer).
    pub poses_held: usize,
    pub rss_first_mib: f64,
    pub rss_peak_mib: f64,
    pub rss_last_mib: f64,
    /// Both maps' cells at the end.
    pub maps_mib: f64,
    pub samples: Vec<MemorySample>,
}

const MIB: f64 = 1024.0 * 1024.0;

/// Runs the soak and writes `DIR/soak.json`. The robot follows the wall
/// for the whole run (exploring would finish the building and stand), so
/// the loops work at their full rate all along.
pub fn run_soak(cfg: &Config, opts: &SoakOptions) -> anyhow::Result<SoakReport> {
    let mut cfg = cfg.clone();
    cfg.control.mode = DriveMode::WallFollow;
    let cfg = &cfg;
    let sim = SimOptions {
        seed: opts.seed,
        sim: SimConfig {
            seed: opts.seed,
            ..SimConfig::default()
        },
        progress: opts.progress,
        stop: opts.stop.clone(),
        keep_commands: false,
        memory_every: Some(opts.every),
        end_when_explored: false,
        load_trajectories: false,
        ..SimOptions::new(opts.world.clone(), opts.duration, opts.out_dir.clone())
    };
    let o = run_sim(cfg, &sim)?;
    let sim_s = o.summary.sim.as_ref().map_or(0.0, |s| s.sim_time_s);
    let scans = o.summary.mapping.scans;
    let warm_up_s = if sim_s >= 2.0 * 3600.0 {
        3600.0
    } else {
        0.25 * sim_s
    };
    let fitted: Vec<(f64, f64)> = o
        .memory
        .iter()
        .filter(|m| m.sim_s >= warm_up_s)
        .map(|m| (m.sim_s / 3600.0, m.rss_bytes as f64 / MIB))
        .collect();
    let mib = |m: Option<&MemorySample>| m.map_or(0.0, |m| m.rss_bytes as f64 / MIB);
    let journal_bytes = o
        .files
        .iter()
        .find(|f| f.file_name().is_some_and(|n| n == "trajectory.tum"))
        .and_then(|f| std::fs::metadata(f).ok())
        .map_or(0, |m| m.len());
    let per_h = |bytes: f64| {
        if sim_s > 0.0 {
            bytes / MIB / (sim_s / 3600.0)
        } else {
            0.0
        }
    };
    let mapper = o.pipeline.mapper();
    let report = SoakReport {
        command: opts.command.clone(),
        world: opts.world_name.clone(),
        seed: opts.seed,
        sim_hours: sim_s / 3600.0,
        wall_time_s: o.summary.wall_time_s,
        scans,
        warm_up_h: warm_up_s / 3600.0,
        slope_mib_per_h: slope(&fitted).unwrap_or(0.0),
        journal_mib_per_h: per_h(journal_bytes as f64),
        poses_held: o.pipeline.poses_held(),
        rss_first_mib: mib(o.memory.first()),
        rss_peak_mib: o
            .memory
            .iter()
            .map(|m| m.rss_bytes as f64 / MIB)
            .fold(0.0, f64::max),
        rss_last_mib: mib(o.memory.last()),
        maps_mib: (mapper.laser_map().memory_bytes() + mapper.fused_map().memory_bytes()) as f64
            / MIB,
        samples: o.memory,
    };
    let json = serde_json::to_vec_pretty(&report).context("soak report")?;
    write_atomic(&opts.out_dir.join("soak.json"), &json)
        .with_context(|| format!("writing {}", opts.out_dir.join("soak.json").display()))?;
    Ok(report)
}

impl SoakReport {
    /// The report as a person reads it: the samples every simulated hour
    /// (or every sample, for a short run) and the fit.
    pub fn table(&self) -> String {
        let mut s = String::from("sim h   RSS MiB\n");
        let step = if self.sim_hours >= 2.0 { 3600.0 } else { 0.0 };
        let mut next = 0.0;
        for m in &self.samples {
            if m.sim_s >= next {
                s += &format!(
                    "{:5.2}  {:8.1}\n",
                    m.sim_s / 3600.0,
                    m.rss_bytes as f64 / MIB
                );
                next = m.sim_s + step;
            }
        }
        s += &format!(
            "{:.2} h simulated in {:.0} s, {} scans; RSS {:.1} MiB first, {:.1} peak, {:.1} last; \
             maps {:.1} MiB; slope after {:.2} h: {:+.3} MiB/h (the trajectory: {} poses held, \
             its journal {:.3} MiB/h on disk)\n",
            self.sim_hours,
            self.wall_time_s,
            self.scans,
            self.rss_first_mib,
            self.rss_peak_mib,
            self.rss_last_mib,
            self.maps_mib,
            self.warm_up_h,
            self.slope_mib_per_h,
            self.poses_held,
            self.journal_mib_per_h
        );
        s
    }
}

/// Least-squares slope of `y` over `x`; `None` for fewer than two distinct
/// `x`.
pub fn slope(points: &[(f64, f64)]) -> Option<f64> {
    let n = points.len() as f64;
    if points.len() < 2 {
        return None;
    }
    let mx = points.iter().map(|p| p.0).sum::<f64>() / n;
    let my = points.iter().map(|p| p.1).sum::<f64>() / n;
    let sxx: f64 = points.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let sxy: f64 = points.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    (sxx > 0.0).then(|| sxy / sxx)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slope_of_a_line_and_of_too_few_points() {
        let line: Vec<(f64, f64)> = (0..10)
            .map(|i| (f64::from(i), 3.0 + 0.5 * f64::from(i)))
            .collect();
        assert!((slope(&line).expect("slope") - 0.5).abs() < 1e-12);
        let flat_with_noise = [(0.0, 1.0), (1.0, 2.0), (2.0, 1.0), (3.0, 2.0)];
        assert!((slope(&flat_with_noise).expect("slope") - 0.2).abs() < 1e-12);
        assert_eq!(slope(&[(1.0, 1.0)]), None);
        assert_eq!(slope(&[(1.0, 1.0), (1.0, 2.0)]), None);
    }
}
