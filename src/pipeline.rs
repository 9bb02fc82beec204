//! The mapping pipeline: one scan or sonar sweep in, the pose estimate and
//! both maps updated. The same code serves the log replay, the simulator and
//! the robot daemon's mapping thread.
//!
//! Owns the order of one step of model.md's "Incremental maximum-likelihood
//! scan matching" (match the scan by Eq. 7, then update m_l and m_f with it
//! at that pose) and the poses of sonar readings between scans (the latest
//! scan-matching correction applied to the odometry at each reading's own
//! time, so Eq. 8 fusion does not smear sonar by the robot's motion since
//! the last scan). It keeps the trajectory, per-scan latency and counts, and
//! writes the outputs through `crate::io` (atomically). It never reads the
//! system clock for anything but latency measurement, never blocks, and
//! never decides what a malformed input means: that is the caller's policy.

use std::io;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use crate::hal::sample::{LaserScan, Pose2, SonarSweep, Stamp};
use crate::io::{mapfile, tum};
use crate::mapping::{Mapper, MapperConfig};
use crate::matching::{MatchOutcome, MatchStatus, MatcherConfig, ScanMatcher};

/// What the pipeline is built from.
#[derive(Clone, Debug, PartialEq)]
pub struct PipelineConfig {
    pub mapper: MapperConfig,
    pub matcher: MatcherConfig,
    /// Use odometry for the prediction; false: constant velocity (laser-only
    /// mode) even where odometry is given.
    pub use_odometry: bool,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        PipelineConfig {
            mapper: MapperConfig::default(),
            matcher: MatcherConfig::default(),
            use_odometry: true,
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
    pub sweeps: u64,
    /// Per-scan matching latency percentiles.
    pub match_p50: Duration,
    pub match_p99: Duration,
    pub match_max: Duration,
    /// Per-scan latency of matching plus both map updates.
    pub scan_p50: Duration,
    pub scan_p99: Duration,
}

/// The pipeline's state.
pub struct Pipeline {
    config: PipelineConfig,
    matcher: ScanMatcher,
    mapper: Mapper,
    trajectory: Vec<(Stamp, Pose2)>,
    /// The latest scan, for Eq. 8, with the estimated pose it was taken at.
    latest_scan: Option<(LaserScan, Pose2)>,
    /// map ⊕ odom⁻¹ at the latest scan: odometry poses to map poses.
    correction: Option<Pose2>,
    match_ns: Vec<u64>,
    scan_ns: Vec<u64>,
    poor: u64,
    sweeps: u64,
}

impl Pipeline {
    pub fn new(config: PipelineConfig) -> Pipeline {
        Pipeline {
            matcher: ScanMatcher::new(config.matcher.clone()),
            mapper: Mapper::new(config.mapper.clone()),
            config,
            trajectory: Vec::new(),
            latest_scan: None,
            correction: None,
            match_ns: Vec::new(),
            scan_ns: Vec::new(),
            poor: 0,
            sweeps: 0,
        }
    }

    pub fn config(&self) -> &PipelineConfig {
        &self.config
    }

    /// Matches `scan` (Eq. 7) and adds it to both maps at the estimate.
    /// `odom` is the odometry pose at the scan's stamp (interpolated by the
    /// caller); ignored in laser-only mode.
    pub fn on_scan(&mut self, scan: &LaserScan, odom: Option<Pose2>) -> ScanOutcome {
        let t0 = Instant::now();
        let odom = odom.filter(|_| self.config.use_odometry);
        let m = self.matcher.step(scan, odom);
        let match_time = t0.elapsed();
        self.mapper.integrate_laser(scan, &m.pose);
        self.correction = odom.map(|o| m.pose.compose(&o.inverse()));
        match &mut self.latest_scan {
            Some((s, p)) => {
                s.clone_from(scan);
                *p = m.pose;
            }
            None => self.latest_scan = Some((scan.clone(), m.pose)),
        }
        self.trajectory.push((scan.stamp, m.pose));
        let poor = m.status == MatchStatus::Poor;
        self.poor += u64::from(poor);
        self.match_ns
            .push(u64::try_from(match_time.as_nanos()).unwrap_or(u64::MAX));
        self.scan_ns
            .push(u64::try_from(t0.elapsed().as_nanos()).unwrap_or(u64::MAX));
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
    pub fn on_sonar(&mut self, sweep: &SonarSweep, odom_at: &dyn Fn(Stamp) -> Option<Pose2>) {
        self.sweeps += 1;
        let latest = self.trajectory.last().map(|s| s.1);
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
        for r in &mut local.readings {
            let at = pose_at(r.stamp);
            r.mount = inv.compose(&at).compose(&r.mount);
        }
        let scan = self.latest_scan.as_ref().map(|s| &s.0);
        self.mapper.integrate_sonar(&local, &reference, scan);
    }

    pub fn mapper(&self) -> &Mapper {
        &self.mapper
    }

    pub fn matcher(&self) -> &ScanMatcher {
        &self.matcher
    }

    /// Every scan's stamp and estimated pose, in order.
    pub fn trajectory(&self) -> &[(Stamp, Pose2)] {
        &self.trajectory
    }

    pub fn stats(&self) -> PipelineStats {
        let (match_p50, match_p99, match_max) = percentiles(&self.match_ns);
        let (scan_p50, scan_p99, _) = percentiles(&self.scan_ns);
        PipelineStats {
            scans: self.trajectory.len() as u64,
            poor_matches: self.poor,
            sweeps: self.sweeps,
            match_p50,
            match_p99,
            match_max,
            scan_p50,
            scan_p99,
        }
    }

    /// Writes `laser.pgm/.yaml`, `fused.pgm/.yaml` (when `with_fused`),
    /// `map.png` (the fused map when written, else the laser map, with the
    /// trajectory) and `trajectory.tum` into `dir`, each atomically. Returns
    /// the files written; an error says which were written before it.
    pub fn write_outputs(&self, dir: &Path, with_fused: bool) -> io::Result<Vec<PathBuf>> {
        let mut written = Vec::new();
        let result = self.write_into(dir, with_fused, &mut written);
        result.map(|()| written.clone()).map_err(|e| {
            let list: Vec<String> = written.iter().map(|p| p.display().to_string()).collect();
            io::Error::new(
                e.kind(),
                format!("{e}; written before the failure: [{}]", list.join(", ")),
            )
        })
    }

    fn write_into(
        &self,
        dir: &Path,
        with_fused: bool,
        written: &mut Vec<PathBuf>,
    ) -> io::Result<()> {
        let other = |e: anyhow::Error| io::Error::other(format!("{e:#}"));
        std::fs::create_dir_all(dir)?;
        let laser = self.mapper.laser_map();
        mapfile::write_ros_map(dir, "laser", laser).map_err(other)?;
        written.push(dir.join("laser.pgm"));
        written.push(dir.join("laser.yaml"));
        if with_fused {
            mapfile::write_ros_map(dir, "fused", self.mapper.fused_map()).map_err(other)?;
            written.push(dir.join("fused.pgm"));
            written.push(dir.join("fused.yaml"));
        }
        let poses: Vec<Pose2> = self.trajectory.iter().map(|s| s.1).collect();
        let png = dir.join("map.png");
        if with_fused {
            mapfile::write_png(&png, self.mapper.fused_map(), Some(laser), &poses)
        } else {
            mapfile::write_png(&png, laser, None, &poses)
        }
        .map_err(other)?;
        written.push(png);
        let traj = dir.join("trajectory.tum");
        tum::write(&traj, &self.trajectory)?;
        written.push(traj);
        Ok(())
    }
}

/// p50, p99 and max of nanosecond samples.
fn percentiles(ns: &[u64]) -> (Duration, Duration, Duration) {
    if ns.is_empty() {
        return (Duration::ZERO, Duration::ZERO, Duration::ZERO);
    }
    let mut v = ns.to_vec();
    v.sort_unstable();
    let at = |q: f64| {
        let i = ((v.len() - 1) as f64 * q).round() as usize;
        Duration::from_nanos(v[i.min(v.len() - 1)])
    };
    (at(0.5), at(0.99), at(1.0))
}
