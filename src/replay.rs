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
//!
//! A log that fusemapd recorded (`run --record`; it says so with a
//! `PARAM fusemap_log_version` line, see [`crate::io::carmen_write`]) is
//! replayed with each scan's and each sonar reading's odometry as the
//! record gives it, which is what the run's pipeline was handed, so the
//! replay gives the run's trajectory again. A directory is read as such a
//! run's parts, in order.
//!
//! Bad logs, as policy: an output directory that cannot be written is
//! refused before the log is opened; a log without a single laser scan
//! (an empty file, `/etc/passwd`) is an error that says what the file held;
//! timestamps that go backwards within one message stream are warned about
//! and counted; an odometry pose beyond the map's extent
//! ([`crate::mapping::GridParams::max_extent_m`]), or one that jumps farther
//! than that extent from the pose before it, is left out of the track with a
//! warning naming its line (the scans around it are interpolated from the
//! poses kept). Warnings of one kind stop after the first few; the summary
//! counts them all.

use std::collections::{BTreeMap, HashSet};
use std::io::{IsTerminal, Read as _, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use serde::Serialize;

use crate::hal::sample::{BeamStatus, Pose2, SonarSweep, Stamp};
use crate::io::carmen::{
    apply_max_range, CarmenCounts, CarmenOptions, CarmenReader, LaserKind, OdometryTrack,
    ParseState, Record, DEFAULT_FLASER_MAX_RANGE_M, DEFAULT_SONAR_MAX_RANGE_M,
    PARAM_FRONT_LASER_MAX,
};
use crate::io::checkpoint::{JournalOutputs, Outputs, Trajectory};
use crate::io::journal::JournalWriter;
use crate::io::mapimage::PathTrace;
use crate::io::{carmen_write, checkpoint};
use crate::mapping::OccupancyGrid;
use crate::pipeline::{Pipeline, PipelineConfig};
use crate::record::{Event, RecordOptions, RecordReport, Recorder, RobotParams, Tap};

/// Malformed lines whose messages are kept for the summary.
const MAX_REPORTED_ERRORS: usize = 20;

/// Warnings of one kind (backward stamps, refused poses) printed before
/// the rest are only counted.
const MAX_WARNINGS: u64 = 20;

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
    /// Write the replay as an MCAP file too.
    pub mcap: Option<PathBuf>,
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
            mcap: None,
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
    /// Matched scans that left some direction to the motion model: the
    /// scan alone pinned its weakest direction less well than the
    /// likelihood field's σ (a corridor whose walls are all it sees).
    pub weakly_constrained_scans: u64,
    /// Median and 90th percentile over matched scans of the scan's own σ
    /// along its weakest direction (1/√ of its information matrix's smallest
    /// eigenvalue, heading counted at a 1 m lever arm), metres.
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
    pub unknown_lines: u64,
    pub unknown_by_name: BTreeMap<String, u64>,
    pub malformed_lines: u64,
    /// The first malformed lines' errors, each naming its line.
    pub malformed: Vec<String>,
    /// Records whose stamp is earlier than the previous record of the same
    /// kind (laser, odometry, sonar) in the log.
    pub stamps_backwards: u64,
    /// Odometry poses left out: beyond the map's extent, or a jump longer
    /// than it from the pose before.
    pub refused_poses: u64,
    /// The laser's no-return value: readings at or beyond it are "no
    /// return" (never mapped as hits). `None` when the lines give their own
    /// and they differ.
    pub laser_max_range_m: Option<f64>,
    /// Where that value came from: "option" (`--laser-max-range`), "param"
    /// (`PARAM robot_front_laser_max`), "per_line" (the `maximum_range` of
    /// `RAWLASER1`/`ROBOTLASER1` lines), "detected" (a large share of
    /// identical maximal `FLASER` readings), or "default" (80 m, the SICK
    /// LMS's reach, for `FLASER` lines when nothing else says).
    pub laser_max_range_source: String,
    /// The same in words, with the figures behind a detection.
    pub laser_max_range_note: String,
    /// Scans whose estimated pose still lay beyond the map's extent (their
    /// cells there were refused by the grid).
    pub scans_beyond_extent: u64,
    /// A stop was requested: the outputs cover the log up to that point.
    pub interrupted: bool,
    /// Loop closure's counts and times (`None` with `--no-loop-closure`).
    pub loops: Option<crate::loops::LoopStats>,
    /// Wall time of the final solve and the redraw, seconds (in
    /// `wall_time_s`).
    pub loop_finish_s: f64,
    /// Files written (summary.json last, not listed).
    pub files: Vec<String>,
    /// The MCAP file, when one was asked for.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub record: Option<RecordReport>,
}

/// Replays `opts.log`; `stop` ends it early (outputs are still written).
pub fn run(opts: &ReplayOptions, stop: &AtomicBool) -> anyhow::Result<ReplaySummary> {
    let log = opts.log.display().to_string();
    // Before the log is read: a replay of an hour must not end in "cannot
    // write". Nothing is created here.
    crate::config::check_writable_dir(&opts.out_dir)
        .map_err(|e| anyhow::anyhow!("--out {}: {e}", opts.out_dir.display()))?;
    for p in checkpoint::remove_stale(&opts.out_dir) {
        tracing::info!(file = %p.display(), "removed a temp file left by an earlier run");
    }
    // The MCAP file is made before the log is read: a bad path stops here.
    let (recorder, mut tap) = Recorder::start(
        &RecordOptions {
            mcap: opts.mcap.clone(),
            ..RecordOptions::default()
        },
        &RobotParams::default(),
        &opts.pipeline.mapper.grid,
        0,
    )?;
    // Nothing waits on a replay: the recording takes every message.
    tap.set_lossless(true);
    let started = Instant::now();
    tracing::info!(log = %log, out = %opts.out_dir.display(), "replaying");
    let carmen = CarmenOptions {
        laser_max_range_m: opts.laser_max_range_m,
        sonar_max_range_m: opts.sonar_max_range_m,
        strict: opts.strict,
    };
    let reader = open_log(&opts.log, &carmen).with_context(|| format!("opening {log}"))?;
    let mut summary = ReplaySummary {
        log: log.clone(),
        ..ReplaySummary::default()
    };
    // The whole log first: interpolation needs the odometry after each scan,
    // and the biggest benchmark log is a few MB of samples.
    let mut records = Vec::new();
    let mut reader = reader;
    let mut order = StampOrder::default();
    // A log fusemapd recorded: each record carries the odometry the
    // pipeline used (see crate::io::carmen_write).
    let mut recorded = false;
    let mut no_odometry_next = false;
    let mut no_odometry_lines = HashSet::new();
    for item in reader.by_ref() {
        if stop.load(Ordering::Relaxed) {
            summary.interrupted = true;
            break;
        }
        match item {
            Ok(r @ (Record::Laser(_) | Record::Odom(_) | Record::Sonar(_))) => {
                if let Record::Laser(l) = &r {
                    if std::mem::take(&mut no_odometry_next) {
                        no_odometry_lines.insert(l.line);
                    }
                }
                order.check(&log, &r);
                records.push(r);
            }
            Ok(Record::Param { name, .. }) if name == carmen_write::LOG_VERSION_PARAM => {
                recorded = true;
            }
            Ok(Record::Comment { text, .. }) if text == carmen_write::NO_ODOMETRY_COMMENT => {
                no_odometry_next = true;
            }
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
    let max_range = laser_max_range(opts, reader.state(), &mut records);
    tracing::info!(
        source = %max_range.source,
        "{log}: laser readings at or beyond {} are no return: {}",
        max_range
            .value_m
            .map_or("each line's maximum_range".to_string(), |v| format!("{v} m")),
        max_range.note
    );
    summary.laser_max_range_m = max_range.value_m;
    summary.laser_max_range_source = max_range.source.to_string();
    summary.laser_max_range_note = max_range.note;
    tracing::debug!(
        lines = counts.lines,
        lasers = counts.lasers(),
        odom = counts.odom,
        sonar = counts.sonar,
        malformed = counts.malformed,
        unknown = counts.unknown,
        "read the log"
    );
    order.finish(&log);
    summary.stamps_backwards = order.backwards;
    summary.unknown_lines = counts.unknown;
    summary.unknown_by_name = counts.unknown_by_name.clone();
    summary.malformed_lines = counts.malformed;
    if counts.lasers() == 0 && !summary.interrupted {
        bail!(
            "{log}: {}; nothing to map, nothing written to {}",
            describe_scanless(&counts),
            opts.out_dir.display()
        );
    }
    let use_odom = opts.pipeline.use_odometry;
    let extent_m = OccupancyGrid::new(&opts.pipeline.mapper.grid)
        .params()
        .max_extent_m;
    let track = if use_odom {
        let (track, refused) = bounded_track(&log, &records, extent_m);
        summary.refused_poses = refused;
        track
    } else {
        OdometryTrack::default()
    };
    summary.odometry = if recorded {
        "records"
    } else if track.is_empty() {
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
    let mut pipeline_config = opts.pipeline.clone();
    if pipeline_config.matcher.laser_range_m.is_none() {
        pipeline_config.matcher.laser_range_m = max_range.value_m;
    }
    let mut pipeline = Pipeline::new(pipeline_config);
    // The trajectory goes to the journal as it comes (docs/outputs.md),
    // and the path's trace for map.png beside it.
    std::fs::create_dir_all(&opts.out_dir)
        .with_context(|| format!("creating {}", opts.out_dir.display()))?;
    let journal_path = checkpoint::new_journal_path(&opts.out_dir);
    let mut journal = JournalWriter::create(&journal_path)
        .with_context(|| format!("creating {}", journal_path.display()))?;
    let mut trace = PathTrace::new(opts.pipeline.mapper.grid.cell_size_m);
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
                let odom = if !recorded {
                    track.at(l.scan.stamp)
                } else if no_odometry_lines.contains(&l.line) {
                    None
                } else {
                    l.odom_pose
                };
                summary.scans_without_odometry += u64::from(use_odom && odom.is_none());
                let out = pipeline.on_scan(&l.scan, odom);
                let poses = pipeline.take_poses();
                for (_, p) in &poses {
                    trace.add(p);
                }
                journal.append(&poses);
                if journal.buffered_bytes() >= 64 * 1024 {
                    journal
                        .flush()
                        .with_context(|| format!("writing {}", journal_path.display()))?;
                }
                if tap.is_on() {
                    tap.send(Event::Scan {
                        scan: Arc::new(l.scan.clone()),
                        odom,
                        velocity: (l.tv_mps.unwrap_or(0.0), l.rv_radps.unwrap_or(0.0)),
                        estimate: out.pose,
                    });
                    if tap.maps_due(l.scan.stamp) {
                        let c = pipeline.take_changes();
                        tap.send(Event::Maps {
                            stamp: l.scan.stamp,
                            laser: c.laser,
                            fused: c.fused,
                        });
                    }
                }
                if !within(&out.pose, extent_m) {
                    summary.scans_beyond_extent += 1;
                    if summary.scans_beyond_extent <= MAX_WARNINGS {
                        tracing::warn!(
                            "{log}: line {}: the scan's estimated pose ({:.1}, {:.1}) m lies beyond \
                             the map's extent (±{extent_m} m): its cells there are not mapped",
                            l.line,
                            out.pose.x_m,
                            out.pose.y_m
                        );
                    }
                }
                // The log's span, whatever order its stamps come in.
                let t = l.scan.stamp;
                first = Some(first.map_or(t, |f: Stamp| f.min(t)));
                last = Some(last.map_or(t, |f: Stamp| f.max(t)));
                bar.tick(started.elapsed());
            }
            Record::Sonar(s) if recorded && !s.odometry.is_empty() => {
                // Each reading at the pose the run placed it at.
                let own = |t: Stamp| {
                    let i = s.sweep.readings.iter().position(|r| r.stamp == t)?;
                    s.odometry.get(i).copied().flatten()
                };
                pipeline.on_sonar(&s.sweep, &own);
                publish_sonar(&tap, &s.sweep, &own);
            }
            Record::Sonar(s) => {
                pipeline.on_sonar(&s.sweep, &odom_at);
                publish_sonar(&tap, &s.sweep, &odom_at);
            }
            Record::Odom(o) => tap.send(Event::Odometry(o.odometry)),
            _ => {}
        }
    }
    bar.finish();
    let t_finish = Instant::now();
    pipeline.finish_loops();
    let mark = journal
        .sync()
        .with_context(|| format!("writing {}", journal_path.display()))?;
    summary.loop_finish_s = t_finish.elapsed().as_secs_f64();
    summary.loops = pipeline.loops().map(|l| l.stats());
    tap.close();
    if let Some(r) = recorder.map(Recorder::join) {
        if let Some(m) = &r.mcap {
            tracing::info!(file = %m, messages = r.mcap_messages, bytes = r.mcap_bytes, "MCAP file written");
        }
        summary.record = Some(r);
    }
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
    if summary.scans_beyond_extent > MAX_WARNINGS {
        tracing::warn!(
            "{log}: {} scans in all lay beyond the map's extent",
            summary.scans_beyond_extent
        );
    }
    summary.match_latency_p50_ms = ms(stats.match_p50);
    summary.match_latency_p99_ms = ms(stats.match_p99);
    summary.match_latency_max_ms = ms(stats.match_max);
    summary.scan_latency_p50_ms = ms(stats.scan_p50);
    summary.scan_latency_p99_ms = ms(stats.scan_p99);
    summary.poor_matches = stats.poor_matches;
    summary.weakly_constrained_scans = stats.weakly_constrained;
    summary.weakest_sigma_p50_m = stats.weakest_sigma_p50_m;
    summary.weakest_sigma_p90_m = stats.weakest_sigma_p90_m;
    summary.odometry_disagreements = stats.odometry_disagreements;
    summary.lookalikes_set_aside = stats.lookalikes_set_aside;
    let with_fused = stats.sweeps > 0;
    // With loop closure, trajectory.tum is the optimised trajectory and
    // the frontend's own estimates go beside it.
    let corrections = pipeline.corrections();
    let apply = corrections
        .as_ref()
        .map(|c| move |j: u64, p: &Pose2| c.apply(j, p));
    let mapper = pipeline.output_mapper();
    let trajectory = Trajectory::Journal(JournalOutputs {
        path: &journal_path,
        mark,
        trace: &trace,
        whole: true,
        corrections: apply.as_ref().map(|f| f as checkpoint::Correct<'_>),
    });
    let mut o = Outputs {
        laser: mapper.laser_map(),
        fused: with_fused.then(|| mapper.fused_map()),
        trajectory,
        extras: &[],
        copies: &[],
        state: None,
    };
    summary.files = o
        .file_names()
        .into_iter()
        .chain(["summary.json"])
        .map(|n| opts.out_dir.join(n).display().to_string())
        .collect();
    let json = serde_json::to_vec_pretty(&summary).context("encoding summary.json")?;
    let extras = [("summary.json", json)];
    o.extras = &extras;
    checkpoint::write(&opts.out_dir, &o)
        .with_context(|| format!("writing the outputs to {}", opts.out_dir.display()))?;
    Ok(summary)
}

/// The laser's no-return value and how it was found.
struct MaxRange {
    value_m: Option<f64>,
    source: &'static str,
    note: String,
}

/// Decides the laser's no-return value (the option, a `PARAM` line, the
/// lines' own, the readings, or the default, in that order) and applies a
/// detected one to the `FLASER` scans, which the parser read with the
/// default.
fn laser_max_range(opts: &ReplayOptions, state: &ParseState, records: &mut [Record]) -> MaxRange {
    let rounded = |v: f32| (f64::from(v) * 1e4).round() / 1e4;
    if let Some(v) = opts.laser_max_range_m {
        return MaxRange {
            value_m: Some(rounded(v)),
            source: "option",
            note: "given by --laser-max-range".to_string(),
        };
    }
    let c = &state.counts;
    if c.flaser == 0 {
        let mut maxima = records.iter().filter_map(|r| match r {
            Record::Laser(l) => Some(l.scan.max_range_m),
            _ => None,
        });
        let first = maxima.next();
        let same = first.is_some_and(|f| maxima.all(|m| m == f));
        return MaxRange {
            value_m: first.filter(|_| same).map(rounded),
            source: "per_line",
            note: "the maximum_range of each RAWLASER1/ROBOTLASER1 line".to_string(),
        };
    }
    if let Some(v) = state.front_laser_max_m {
        return MaxRange {
            value_m: Some(rounded(v)),
            source: "param",
            note: format!("PARAM {PARAM_FRONT_LASER_MAX}"),
        };
    }
    let ev = state.no_return;
    let top = ev.top_m;
    let flasers = || {
        records.iter().filter_map(|r| match r {
            Record::Laser(l) if l.kind == LaserKind::Flaser => Some(&l.scan),
            _ => None,
        })
    };
    let near_below = flasers()
        .flat_map(|s| s.ranges_m.iter().zip(&s.status))
        .filter(|(&r, &st)| st == BeamStatus::Valid && r >= 0.9 * top && r < top)
        .count() as u64;
    match ev.detect(near_below) {
        Some(v) => {
            for r in records.iter_mut() {
                if let Record::Laser(l) = r {
                    if l.kind == LaserKind::Flaser {
                        apply_max_range(&mut l.scan, v);
                    }
                }
            }
            MaxRange {
                value_m: Some(rounded(v)),
                source: "detected",
                note: format!(
                    "{} of {} FLASER readings ({:.2} %) are exactly {} m, the largest value, and \
                     {near_below} lie in the tenth below it",
                    ev.top_count,
                    ev.readings,
                    100.0 * ev.share(),
                    rounded(v)
                ),
            }
        }
        None => MaxRange {
            value_m: Some(f64::from(DEFAULT_FLASER_MAX_RANGE_M)),
            source: "default",
            note: format!(
                "no PARAM {PARAM_FRONT_LASER_MAX} and no no-return value in the readings (the \
                 largest, {} m, occurs {} times): the FLASER default",
                rounded(top),
                ev.top_count
            ),
        },
    }
}

/// A sweep for the MCAP file, each reading at its odometry pose.
fn publish_sonar(tap: &Tap, sweep: &SonarSweep, odom_at: &dyn Fn(Stamp) -> Option<Pose2>) {
    if tap.is_on() {
        tap.send(Event::Sonar {
            sweep: Arc::new(sweep.clone()),
            odom: sweep.readings.iter().map(|r| odom_at(r.stamp)).collect(),
        });
    }
}

/// A reader over `path`: one log file, or a directory of a recorded run's
/// parts (`part-*.clf`, read one after the other in name order).
fn open_log(path: &Path, carmen: &CarmenOptions) -> anyhow::Result<CarmenReader> {
    if !path.is_dir() {
        return Ok(CarmenReader::open(path, carmen)?);
    }
    let parts = carmen_write::parts_of(path)?;
    if parts.is_empty() {
        bail!("the directory holds no part-*.clf files");
    }
    let mut chained: Box<dyn std::io::Read + Send> = Box::new(std::io::empty());
    for p in parts {
        let f = std::fs::File::open(&p).with_context(|| format!("opening {}", p.display()))?;
        chained = Box::new(chained.chain(f));
    }
    Ok(CarmenReader::from_reader(chained, carmen)?)
}

/// What a log without laser scans held, for the error.
fn describe_scanless(c: &CarmenCounts) -> String {
    let content = c.lines - c.blank;
    if content == 0 {
        return if c.lines == 0 {
            "the log is empty".to_string()
        } else {
            format!("the log is empty (only {} blank lines)", c.lines)
        };
    }
    let mut parts = Vec::new();
    for (n, what) in [
        (c.odom, "ODOM"),
        (c.sonar, "SONAR"),
        (c.param, "PARAM"),
        (c.comment, "comment"),
        (c.malformed, "malformed"),
    ] {
        if n > 0 {
            parts.push(format!("{n} {what}"));
        }
    }
    if c.unknown > 0 {
        let names: Vec<String> = c
            .unknown_by_name
            .iter()
            .take(5)
            .map(|(k, _)| format!("`{}`", k.chars().take(24).collect::<String>()))
            .collect();
        let more = if c.unknown_by_name.len() > 5 {
            ", …"
        } else {
            ""
        };
        parts.push(format!(
            "{} lines of unknown messages ({}{more})",
            c.unknown,
            names.join(", ")
        ));
    }
    format!(
        "no laser scans (FLASER, ROBOTLASER1 or RAWLASER1) in {} lines: {}",
        c.lines,
        parts.join(", ")
    )
}

/// True when the pose lies inside the square of half-width `extent_m`.
fn within(p: &Pose2, extent_m: f64) -> bool {
    p.x_m.abs() <= extent_m && p.y_m.abs() <= extent_m
}

/// The odometry track of `records` (as
/// [`OdomSource::Auto`](crate::io::carmen::OdomSource::Auto) picks it),
/// without the poses beyond the extent or jumping farther than it from the
/// previous kept pose (in time order). Returns it with the number refused;
/// each refusal is warned about with its line (the first few).
fn bounded_track(log: &str, records: &[Record], extent_m: f64) -> (OdometryTrack, u64) {
    let from_odom = records.iter().any(|r| matches!(r, Record::Odom(_)));
    let mut samples: Vec<(Stamp, Pose2, u64, &'static str)> = records
        .iter()
        .filter_map(|r| match r {
            Record::Odom(o) if from_odom => {
                Some((o.odometry.stamp, o.odometry.pose, o.line, "ODOM"))
            }
            Record::Laser(l) if !from_odom => l
                .odom_pose
                .map(|p| (l.scan.stamp, p, l.line, l.kind.name())),
            _ => None,
        })
        .collect();
    samples.sort_by_key(|s| s.0);
    let mut kept: Vec<(Stamp, Pose2)> = Vec::with_capacity(samples.len());
    let mut last: Option<(Pose2, u64)> = None;
    let mut refused = 0u64;
    for (t, p, line, what) in samples {
        let reason = if !within(&p, extent_m) {
            Some(format!(
                "{what} pose ({:.1}, {:.1}) m lies beyond the map's extent (±{extent_m} m)",
                p.x_m, p.y_m
            ))
        } else {
            last.and_then(|(q, qline)| {
                let jump = (p.x_m - q.x_m).hypot(p.y_m - q.y_m);
                (jump > extent_m).then(|| {
                    format!(
                        "{what} pose jumps {jump:.1} m from line {qline}'s, more than the map's \
                         extent (±{extent_m} m)"
                    )
                })
            })
        };
        match reason {
            Some(why) => {
                refused += 1;
                if refused <= MAX_WARNINGS {
                    tracing::warn!("{log}: line {line}: {why}: pose left out of the odometry");
                }
            }
            None => {
                kept.push((t, p));
                last = Some((p, line));
            }
        }
    }
    if refused > MAX_WARNINGS {
        tracing::warn!("{log}: {refused} odometry poses in all left out (beyond the map's extent)");
    }
    (OdometryTrack::new(kept), refused)
}

/// Counts records whose stamp goes back from the previous record of the
/// same stream, and warns about the first few.
#[derive(Default)]
struct StampOrder {
    /// (stamp, line) of the latest laser, odometry and sonar record.
    last: [Option<(Stamp, u64)>; 3],
    backwards: u64,
}

impl StampOrder {
    fn check(&mut self, log: &str, r: &Record) {
        let (slot, name, line) = match r {
            Record::Laser(l) => (0, l.kind.name(), l.line),
            Record::Odom(o) => (1, "ODOM", o.line),
            Record::Sonar(s) => (2, "SONAR", s.line),
            _ => return,
        };
        let Some(t) = r.stamp() else { return };
        if let Some((prev, prev_line)) = self.last[slot] {
            if t < prev {
                self.backwards += 1;
                if self.backwards <= MAX_WARNINGS {
                    tracing::warn!(
                        "{log}: line {line}: {name} stamp goes back {:.6} s from line {prev_line}'s",
                        prev.secs_since(t)
                    );
                }
            }
        }
        self.last[slot] = Some((t, line));
    }

    fn finish(&self, log: &str) {
        if self.backwards > MAX_WARNINGS {
            tracing::warn!(
                "{log}: {} records in all have a stamp earlier than the one before",
                self.backwards
            );
        }
    }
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
