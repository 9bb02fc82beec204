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
//!
//! Resuming ([`Pipeline::resume_from`]) loads a checkpoint the daemon wrote:
//! both maps, the trajectory, and a likelihood field of the loaded m_l in
//! which the first scans are relocalised (a correlative search around the
//! last pose, coarse to fine) before mapping goes on from the pose found.
//! The step is lossy: a PGM keeps only each cell's class, so an occupied
//! cell comes back at the grid's upper clamp, a free one at the lower clamp
//! and an unknown one at 0, whatever evidence it had before.

use std::io;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::ensure;
use tracing::{info, warn};

use crate::hal::sample::{wrap_angle, BeamStatus, LaserScan, Pose2, SonarSweep, Stamp};
use crate::io::mapfile::LoadedMap;
use crate::io::{mapfile, tum};
use crate::mapping::{CellIndex, Mapper, MapperConfig, Occupancy, OccupancyGrid};
use crate::matching::{MatchOutcome, MatchStatus, MatcherConfig, PredictionSource, ScanMatcher};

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
    /// Poses loaded from a checkpoint (the head of `trajectory`).
    loaded_poses: usize,
    /// Added to new scans' stamps in the trajectory, so a resumed run's
    /// stamps continue after the checkpoint's (the daemon's clock restarts
    /// at zero with the process).
    stamp_offset_ns: i64,
    /// Waiting to find the robot in the loaded map.
    pending: Option<Box<Relocaliser>>,
    relocalisation: Option<Relocalisation>,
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
    /// After [`resume_from`](Self::resume_from), the first scans are first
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
                    self.relocalisation = Some(found);
                }
                None => {
                    let anchor = r.anchor;
                    self.pending = Some(r);
                    return self.unmapped(scan, anchor, t0);
                }
            }
        }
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
        let stamp = Stamp(scan.stamp.0.saturating_add(self.stamp_offset_ns));
        self.trajectory.push((stamp, m.pose));
        let poor = m.status == MatchStatus::Poor || flag_poor;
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
    /// Before a resumed run has found its pose, sweeps are not used.
    pub fn on_sonar(&mut self, sweep: &SonarSweep, odom_at: &dyn Fn(Stamp) -> Option<Pose2>) {
        self.sweeps += 1;
        if self.pending.is_some() {
            return;
        }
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
            scans: (self.trajectory.len() - self.loaded_poses) as u64,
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

/// The files of a checkpoint, as [`Pipeline::write_outputs`] names them.
pub const CHECKPOINT_FILES: [&str; 5] = [
    "laser.yaml",
    "laser.pgm",
    "fused.yaml",
    "fused.pgm",
    "trajectory.tum",
];

/// How much of a checkpoint a directory holds.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum CheckpointPresence {
    /// None of its files.
    Absent,
    /// Some of them: these are missing.
    Partial(Vec<&'static str>),
    Complete,
}

/// Looks for a checkpoint's files in `dir`.
pub fn checkpoint_presence(dir: &Path) -> CheckpointPresence {
    let missing: Vec<&'static str> = CHECKPOINT_FILES
        .iter()
        .copied()
        .filter(|f| !dir.join(f).is_file())
        .collect();
    match missing.len() {
        0 => CheckpointPresence::Complete,
        n if n == CHECKPOINT_FILES.len() => CheckpointPresence::Absent,
        _ => CheckpointPresence::Partial(missing),
    }
}

/// What [`Pipeline::resume_from`] loaded.
#[derive(Clone, Debug, PartialEq)]
pub struct ResumeInfo {
    pub dir: PathBuf,
    /// Poses of the loaded trajectory.
    pub poses: usize,
    /// Its last pose (where relocalisation searches around), if any.
    pub last: Option<(Stamp, Pose2)>,
    /// Cells loaded into m_l and m_f as (occupied, free).
    pub laser_cells: (usize, usize),
    pub fused_cells: (usize, usize),
}

/// Settings of the relocalisation after a resume.
#[derive(Clone, Debug, PartialEq)]
pub struct RelocaliseConfig {
    /// Search half-width around the last pose, metres and degrees.
    pub window_xy_m: f64,
    pub window_theta_deg: f64,
    /// σ of the likelihood blur around the loaded map's occupied cells,
    /// metres (the fine stage; the coarse one uses 3σ).
    pub blur_sigma_m: f64,
    /// Accept a pose whose mean likelihood (0..1) is at least this...
    pub min_score: f64,
    /// ...from at least this many scan points.
    pub min_points: usize,
    /// Scans tried before mapping on from the last pose, flagged.
    pub attempts: usize,
}

impl Default for RelocaliseConfig {
    fn default() -> Self {
        RelocaliseConfig {
            window_xy_m: 1.5,
            window_theta_deg: 45.0,
            blur_sigma_m: 0.1,
            min_score: 0.5,
            min_points: 20,
            attempts: 5,
        }
    }
}

/// Where the resumed run found the robot.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Relocalisation {
    /// The pose mapping went on from (the last loaded pose when not
    /// accepted).
    pub pose: Pose2,
    /// The best candidate's mean likelihood, 0..1.
    pub score: f64,
    pub accepted: bool,
    /// Scans it took.
    pub attempts: usize,
}

impl Pipeline {
    /// Loads the checkpoint in `dir` (both maps, the trajectory) into a
    /// fresh pipeline; the next scans are relocalised against the loaded
    /// m_l around the trajectory's last pose (see [`RelocaliseConfig`]).
    /// Lossy: each cell's class comes back at the grid's clamp bounds (see
    /// the module notes). Errors name the file; the pipeline is unchanged
    /// on error.
    pub fn resume_from(
        &mut self,
        dir: &Path,
        reloc: &RelocaliseConfig,
    ) -> anyhow::Result<ResumeInfo> {
        ensure!(
            self.trajectory.is_empty() && self.mapper.laser_map().bounds().is_none(),
            "resume_from needs a fresh pipeline"
        );
        let laser = mapfile::read_ros_map(&dir.join("laser.yaml"))?;
        let fused = mapfile::read_ros_map(&dir.join("fused.yaml"))?;
        let traj_path = dir.join("trajectory.tum");
        let trajectory = tum::read(&traj_path)?;
        let cell = self.mapper.laser_map().cell_size_m();
        for (name, m) in [("laser.yaml", &laser), ("fused.yaml", &fused)] {
            let res = m.meta.resolution_m;
            ensure!(
                (res - cell).abs() <= 1e-9 * cell,
                "{}: resolution {res} m differs from the grid's cell size {cell} m",
                dir.join(name).display()
            );
        }
        let (grid_l, grid_f) = self.mapper.maps_mut();
        let laser_cells = load_classes(grid_l, &laser);
        let fused_cells = load_classes(grid_f, &fused);
        let last = trajectory.last().copied();
        self.loaded_poses = trajectory.len();
        self.stamp_offset_ns = last.map_or(0, |(t, _)| t.0.max(0));
        self.trajectory = trajectory;
        let anchor = last.map_or(Pose2::IDENTITY, |(_, p)| p);
        self.pending = Some(Box::new(Relocaliser::new(
            &laser,
            anchor,
            reloc.clone(),
            &self.config.matcher,
        )));
        Ok(ResumeInfo {
            dir: dir.to_path_buf(),
            poses: self.loaded_poses,
            last,
            laser_cells,
            fused_cells,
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
    pub fn loaded_poses(&self) -> usize {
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
                inserted: false,
            },
        }
    }
}

/// Writes a loaded map's classes into an empty grid: occupied at the upper
/// clamp, free at the lower one, unknown left at 0. Returns (occupied, free).
fn load_classes(grid: &mut OccupancyGrid, map: &LoadedMap) -> (usize, usize) {
    let res = map.meta.resolution_m;
    let ix0 = (map.meta.origin[0] / res).round() as i32;
    let iy0 = (map.meta.origin[1] / res).round() as i32;
    let (mut occ, mut free) = (0, 0);
    for (i, class) in map.classes.iter().enumerate() {
        let (row, col) = (i / map.width, i % map.width);
        let c = CellIndex::new(ix0 + col as i32, iy0 + (map.height - 1 - row) as i32);
        // add_units clamps, so these land exactly on the bounds.
        match class {
            Occupancy::Occupied => {
                grid.add_units(c, i16::MAX);
                occ += 1;
            }
            Occupancy::Free => {
                grid.add_units(c, i16::MIN);
                free += 1;
            }
            Occupancy::Unknown => {}
        }
    }
    (occ, free)
}

/// A likelihood field over a loaded map: at each cell, exp(−d²/2σ²) for the
/// distance d to the nearest occupied cell (0 beyond 3σ), in 0..1.
struct Field {
    res: f64,
    ix0: i64,
    iy0: i64,
    w: usize,
    h: usize,
    v: Vec<f32>,
}

impl Field {
    fn build(map: &LoadedMap, sigma_m: f64) -> Field {
        let res = map.meta.resolution_m;
        let r = ((3.0 * sigma_m) / res).ceil().max(1.0) as i64;
        let ix0 = (map.meta.origin[0] / res).round() as i64 - r;
        let iy0 = (map.meta.origin[1] / res).round() as i64 - r;
        let w = map.width + 2 * r as usize;
        let h = map.height + 2 * r as usize;
        let mut v = vec![0f32; w * h];
        let kernel: Vec<(i64, i64, f32)> = (-r..=r)
            .flat_map(|dy| (-r..=r).map(move |dx| (dx, dy)))
            .filter_map(|(dx, dy)| {
                let d2 = ((dx * dx + dy * dy) as f64) * res * res;
                let k = (-d2 / (2.0 * sigma_m * sigma_m)).exp();
                (d2 <= 9.0 * sigma_m * sigma_m).then_some((dx, dy, k as f32))
            })
            .collect();
        for (i, class) in map.classes.iter().enumerate() {
            if *class != Occupancy::Occupied {
                continue;
            }
            // Field coordinates of the cell: the map's columns, rows from
            // the bottom, shifted by the margin.
            let fx = (i % map.width) as i64 + r;
            let fy = (map.height - 1 - i / map.width) as i64 + r;
            for &(dx, dy, k) in &kernel {
                let j = (fy + dy) as usize * w + (fx + dx) as usize;
                if v[j] < k {
                    v[j] = k;
                }
            }
        }
        Field {
            res,
            ix0,
            iy0,
            w,
            h,
            v,
        }
    }

    #[inline]
    fn at(&self, x_m: f64, y_m: f64) -> f32 {
        let ix = (x_m / self.res).floor() as i64 - self.ix0;
        let iy = (y_m / self.res).floor() as i64 - self.iy0;
        if ix < 0 || iy < 0 || ix >= self.w as i64 || iy >= self.h as i64 {
            return 0.0;
        }
        self.v[iy as usize * self.w + ix as usize]
    }
}

/// Finds the robot in a loaded m_l: correlative search around `anchor`.
struct Relocaliser {
    anchor: Pose2,
    config: RelocaliseConfig,
    min_range_m: f64,
    max_range_m: f64,
    coarse: Field,
    fine: Field,
    tried: usize,
    best: Option<(f64, Pose2)>,
}

impl Relocaliser {
    fn new(
        map: &LoadedMap,
        anchor: Pose2,
        config: RelocaliseConfig,
        matcher: &MatcherConfig,
    ) -> Relocaliser {
        let sigma = config.blur_sigma_m.max(map.meta.resolution_m);
        Relocaliser {
            anchor,
            coarse: Field::build(map, 3.0 * sigma),
            fine: Field::build(map, sigma),
            config,
            min_range_m: matcher.min_range_m,
            max_range_m: matcher.max_range_m,
            tried: 0,
            best: None,
        }
    }

    /// Robot-frame end points of the valid beams, at most one per 0.1 m
    /// along the scan.
    fn points(&self, scan: &LaserScan) -> Vec<(f64, f64)> {
        let mut out: Vec<(f64, f64)> = Vec::new();
        for (i, (&r, &st)) in scan.ranges_m.iter().zip(&scan.status).enumerate() {
            let r = f64::from(r);
            if st != BeamStatus::Valid
                || !(r.is_finite() && r >= self.min_range_m && r <= self.max_range_m)
            {
                continue;
            }
            let (s, c) = scan.beam_angle_rad(i).sin_cos();
            let p = scan.mount.transform_point(r * c, r * s);
            if out
                .last()
                .is_some_and(|q| (p.0 - q.0).powi(2) + (p.1 - q.1).powi(2) < 0.01)
            {
                continue;
            }
            out.push(p);
        }
        out
    }

    /// Best pose over a grid of offsets around `centre`.
    fn sweep(
        field: &Field,
        points: &[(f64, f64)],
        centre: &Pose2,
        xy: (f64, f64),
        theta: (f64, f64),
        penalty: Option<(&Pose2, f64, f64)>,
    ) -> Vec<(f64, Pose2)> {
        let (half_xy, step_xy) = xy;
        let (half_th, step_th) = theta;
        let nxy = (half_xy / step_xy).round() as i64;
        let nth = (half_th / step_th).round() as i64;
        let mut out = Vec::new();
        for k in -nth..=nth {
            let th = wrap_angle(centre.theta_rad + k as f64 * step_th);
            let (s, c) = th.sin_cos();
            let rotated: Vec<(f64, f64)> = points
                .iter()
                .map(|&(x, y)| (c * x - s * y, s * x + c * y))
                .collect();
            for j in -nxy..=nxy {
                for i in -nxy..=nxy {
                    let pose = Pose2::new(
                        centre.x_m + i as f64 * step_xy,
                        centre.y_m + j as f64 * step_xy,
                        th,
                    );
                    let sum: f64 = rotated
                        .iter()
                        .map(|&(x, y)| f64::from(field.at(pose.x_m + x, pose.y_m + y)))
                        .sum();
                    let mut score = sum / rotated.len().max(1) as f64;
                    // A slight preference for the last pose breaks ties in
                    // symmetric rooms; it never outweighs a clearly better fit.
                    if let Some((a, wxy, wth)) = penalty {
                        let d = a.between(&pose);
                        let u = (d.x_m.hypot(d.y_m) / wxy).powi(2) + (d.theta_rad / wth).powi(2);
                        score -= 0.02 * u;
                    }
                    out.push((score, pose));
                }
            }
        }
        out
    }

    /// Tries one scan; `Some` when done (accepted, or out of attempts).
    fn attempt(&mut self, scan: &LaserScan) -> Option<Relocalisation> {
        self.tried += 1;
        let points = self.points(scan);
        let last_try = self.tried >= self.config.attempts.max(1);
        if points.len() >= self.config.min_points {
            let cfg = &self.config;
            let wth = cfg.window_theta_deg.to_radians();
            // The coarse stage (some 44 000 poses) takes every k-th point.
            let k = points.len().div_ceil(60).max(1);
            let sparse: Vec<(f64, f64)> = points.iter().step_by(k).copied().collect();
            let mut coarse = Self::sweep(
                &self.coarse,
                &sparse,
                &self.anchor,
                (cfg.window_xy_m, 0.1),
                (wth, 2f64.to_radians()),
                Some((&self.anchor, cfg.window_xy_m, wth)),
            );
            coarse.sort_by(|a, b| b.0.total_cmp(&a.0));
            // The best few distinct peaks (0.3 m or 5° apart) go on to the
            // fine stages.
            let mut peaks: Vec<Pose2> = Vec::new();
            for &(_, p) in &coarse {
                if peaks.len() >= 6 {
                    break;
                }
                let distinct = peaks.iter().all(|q| {
                    let d = q.between(&p);
                    d.x_m.hypot(d.y_m) > 0.3 || d.theta_rad.abs() > 5f64.to_radians()
                });
                if distinct {
                    peaks.push(p);
                }
            }
            let mut best: Option<(f64, Pose2)> = None;
            for cand in peaks {
                let mut at = cand;
                let mut score = 0.0;
                for (xy, th) in [
                    ((0.1, 0.025), (2f64.to_radians(), 0.5f64.to_radians())),
                    ((0.025, 0.01), (0.5f64.to_radians(), 0.2f64.to_radians())),
                ] {
                    let fine = Self::sweep(&self.fine, &points, &at, xy, th, None);
                    if let Some(&(s, p)) = fine.iter().max_by(|a, b| a.0.total_cmp(&b.0)) {
                        at = p;
                        score = s;
                    }
                }
                if best.is_none_or(|b| score > b.0) {
                    best = Some((score, at));
                }
            }
            if let Some((score, pose)) = best {
                if self.best.is_none_or(|b| score > b.0) {
                    self.best = Some((score, pose));
                }
                if score >= cfg.min_score {
                    return Some(Relocalisation {
                        pose,
                        score,
                        accepted: true,
                        attempts: self.tried,
                    });
                }
            }
        }
        last_try.then(|| Relocalisation {
            pose: self.anchor,
            score: self.best.map_or(0.0, |b| b.0),
            accepted: false,
            attempts: self.tried,
        })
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
