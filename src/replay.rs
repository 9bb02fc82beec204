//! Replay of a CARMEN log through the mapping pipeline, as fast as it goes.
//!
//! Owns the replay's procedure: read the log (plain or gzip) with
//! `io::carmen`, interpolate odometry at every scan's stamp
//! (`OdometryTrack`: `ODOM` lines, or the laser lines' own odometry pose),
//! feed scans and sonar sweeps in log order to the same [`Pipeline`] the
//! daemon runs, then write the pipeline's outputs and `summary.json`. Also
//! the policy for bad logs the CLI asks for: an unknown message is counted
//! and skipped; a malformed line is an error naming its line number that
//! stops the replay with `strict` (and nothing is written) or is skipped
//! and counted. Every file is written atomically; a stop request (SIGINT or
//! SIGTERM, through [`crate::runtime::signals::stop_on_signals`]) ends the replay early and still
//! writes what it has. It never changes the pipeline's results: the maps and
//! trajectory are exactly those of a live run over the same samples.

use std::collections::BTreeMap;
use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use serde::Serialize;

use crate::hal::sample::Stamp;
use crate::io::carmen::{
    CarmenOptions, CarmenReader, OdomSource, OdometryTrack, Record, DEFAULT_SONAR_MAX_RANGE_M,
};
use crate::io::checkpoint;
use crate::pipeline::{Pipeline, PipelineConfig};

/// Malformed lines whose messages are kept for the summary.
const MAX_REPORTED_ERRORS: usize = 20;

/// What to replay and how.
#[derive(Clone, Debug)]
pub struct ReplayOptions {
    pub log: PathBuf,
    pub out_dir: PathBuf,
    pub pipeline: PipelineConfig,
    /// Overrides the laser's max range (no return at or beyond), metres.
    pub laser_max_range_m: Option<f32>,
    /// Sonar "no echo" at or beyond this, metres.
    pub sonar_max_range_m: f32,
    /// Stop at the first malformed line.
    pub strict: bool,
    /// Draw a progress bar on stderr (the CLI sets it when stderr is a
    /// terminal).
    pub progress: bool,
}

impl ReplayOptions {
    /// Defaults for `log` into `out_dir`.
    pub fn new(log: &Path, out_dir: &Path) -> ReplayOptions {
        ReplayOptions {
            log: log.to_path_buf(),
            out_dir: out_dir.to_path_buf(),
            pipeline: PipelineConfig::default(),
            laser_max_range_m: None,
            sonar_max_range_m: DEFAULT_SONAR_MAX_RANGE_M,
            strict: false,
            progress: false,
        }
    }
}

/// `summary.json`.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct ReplaySummary {
    pub log: String,
    pub scans: u64,
    pub sonar_sweeps: u64,
    /// Where the odometry came from: "odom_lines", "laser_lines" or "none".
    pub odometry: String,
    /// Scans that had no odometry at their stamp (outside the track).
    pub scans_without_odometry: u64,
    /// Wall time of reading, matching and mapping (not of writing), seconds.
    pub wall_time_s: f64,
    /// Time from the first scan to the last in the log, seconds.
    pub log_duration_s: f64,
    /// `log_duration_s / wall_time_s`.
    pub real_time_factor: f64,
    pub match_latency_p50_ms: f64,
    pub match_latency_p99_ms: f64,
    pub match_latency_max_ms: f64,
    /// Matching plus both map updates, per scan.
    pub scan_latency_p50_ms: f64,
    pub scan_latency_p99_ms: f64,
    pub poor_matches: u64,
    pub unknown_lines: u64,
    pub unknown_by_name: BTreeMap<String, u64>,
    pub malformed_lines: u64,
    /// The first malformed lines' errors, each naming its line.
    pub malformed: Vec<String>,
    /// A stop was requested: the outputs cover the log up to that point.
    pub interrupted: bool,
    /// Files written (summary.json last, not listed).
    pub files: Vec<String>,
}

/// Replays `opts.log`; `stop` ends it early (outputs are still written).
pub fn run(opts: &ReplayOptions, stop: &AtomicBool) -> anyhow::Result<ReplaySummary> {
    let log = opts.log.display().to_string();
    let started = Instant::now();
    let carmen = CarmenOptions {
        laser_max_range_m: opts.laser_max_range_m,
        sonar_max_range_m: opts.sonar_max_range_m,
        strict: opts.strict,
    };
    let reader =
        CarmenReader::open(&opts.log, &carmen).with_context(|| format!("opening {log}"))?;
    let mut summary = ReplaySummary {
        log: log.clone(),
        ..ReplaySummary::default()
    };
    // The whole log first: interpolation needs the odometry after each scan,
    // and the biggest benchmark log is a few MB of samples.
    let mut records = Vec::new();
    let mut reader = reader;
    for item in reader.by_ref() {
        if stop.load(Ordering::Relaxed) {
            summary.interrupted = true;
            break;
        }
        match item {
            Ok(r @ (Record::Laser(_) | Record::Odom(_) | Record::Sonar(_))) => records.push(r),
            Ok(_) => {}
            Err(e) => {
                if opts.strict {
                    bail!(
                        "{log}: {e} (stopped: strict; nothing written to {})",
                        opts.out_dir.display()
                    );
                }
                tracing::warn!("{log}: {e} (skipped)");
                if summary.malformed.len() < MAX_REPORTED_ERRORS {
                    summary.malformed.push(e.to_string());
                }
            }
        }
    }
    let counts = reader.counts().clone();
    summary.unknown_lines = counts.unknown;
    summary.unknown_by_name = counts.unknown_by_name.clone();
    summary.malformed_lines = counts.malformed;
    let use_odom = opts.pipeline.use_odometry;
    let track = if use_odom {
        OdometryTrack::from_records(&records, OdomSource::Auto)
    } else {
        OdometryTrack::default()
    };
    summary.odometry = if track.is_empty() {
        "none"
    } else if counts.odom > 0 {
        "odom_lines"
    } else {
        "laser_lines"
    }
    .to_string();
    let total_scans = records
        .iter()
        .filter(|r| matches!(r, Record::Laser(_)))
        .count();
    let mut pipeline = Pipeline::new(opts.pipeline.clone());
    let mut bar = Progress::new(opts.progress, total_scans);
    let (mut first, mut last): (Option<Stamp>, Option<Stamp>) = (None, None);
    let odom_at = |t: Stamp| track.at(t);
    for r in &records {
        if stop.load(Ordering::Relaxed) {
            summary.interrupted = true;
            break;
        }
        match r {
            Record::Laser(l) => {
                let odom = track.at(l.scan.stamp);
                summary.scans_without_odometry += u64::from(use_odom && odom.is_none());
                pipeline.on_scan(&l.scan, odom);
                first.get_or_insert(l.scan.stamp);
                last = Some(l.scan.stamp);
                bar.tick(started.elapsed());
            }
            Record::Sonar(s) => pipeline.on_sonar(&s.sweep, &odom_at),
            _ => {}
        }
    }
    bar.finish();
    let wall = started.elapsed();
    let stats = pipeline.stats();
    let ms = |d: Duration| d.as_secs_f64() * 1e3;
    summary.scans = stats.scans;
    summary.sonar_sweeps = stats.sweeps;
    summary.wall_time_s = wall.as_secs_f64();
    summary.log_duration_s = match (first, last) {
        (Some(a), Some(b)) => b.secs_since(a),
        _ => 0.0,
    };
    summary.real_time_factor = if summary.wall_time_s > 0.0 {
        summary.log_duration_s / summary.wall_time_s
    } else {
        0.0
    };
    summary.match_latency_p50_ms = ms(stats.match_p50);
    summary.match_latency_p99_ms = ms(stats.match_p99);
    summary.match_latency_max_ms = ms(stats.match_max);
    summary.scan_latency_p50_ms = ms(stats.scan_p50);
    summary.scan_latency_p99_ms = ms(stats.scan_p99);
    summary.poor_matches = stats.poor_matches;
    let with_fused = stats.sweeps > 0;
    summary.files = pipeline
        .outputs(with_fused, &[])
        .file_names()
        .into_iter()
        .chain(["summary.json"])
        .map(|n| opts.out_dir.join(n).display().to_string())
        .collect();
    let json = serde_json::to_vec_pretty(&summary).context("encoding summary.json")?;
    let extras = [("summary.json", json)];
    checkpoint::write(&opts.out_dir, &pipeline.outputs(with_fused, &extras))
        .with_context(|| format!("writing the outputs to {}", opts.out_dir.display()))?;
    Ok(summary)
}

/// A one-line progress bar on stderr, redrawn at most every percent.
struct Progress {
    enabled: bool,
    total: usize,
    done: usize,
    shown_pct: Option<usize>,
}

impl Progress {
    fn new(enabled: bool, total: usize) -> Progress {
        Progress {
            enabled: enabled && std::io::stderr().is_terminal(),
            total,
            done: 0,
            shown_pct: None,
        }
    }

    fn tick(&mut self, elapsed: Duration) {
        self.done += 1;
        if !self.enabled || self.total == 0 {
            return;
        }
        let pct = self.done * 100 / self.total;
        if self.shown_pct == Some(pct) {
            return;
        }
        self.shown_pct = Some(pct);
        let width = 30;
        let filled = pct * width / 100;
        let bar: String = (0..width)
            .map(|i| if i < filled { '=' } else { ' ' })
            .collect();
        let mut err = std::io::stderr().lock();
        let _ = write!(
            err,
            "\r[{bar}] {pct:3}% {}/{} scans {:.1} s",
            self.done,
            self.total,
            elapsed.as_secs_f64()
        );
        let _ = err.flush();
    }

    fn finish(&mut self) {
        if self.enabled && self.shown_pct.is_some() {
            let _ = writeln!(std::io::stderr());
        }
    }
}
