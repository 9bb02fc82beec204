//! The world × seed matrix: `fusemapd bench sim`.
//!
//! Owns running many simulated runs (each the same [`run_sim`] that
//! `fusemapd sim` calls, with the robot's config as given) on a pool of
//! threads, one [`BenchRow`] per run built from its [`RunSummary`] and true
//! trajectory, the per-world mean and maximum over seeds, and the two forms
//! of the result: a fixed-width table for a person and `bench.json` for a
//! program. It never changes a world or a config, and never judges a run
//! (a bench reports; the targets are in `BENCHMARKS.md`).
//!
//! A new figure becomes a new column in three steps: a field in
//! [`BenchRow`], filled in [`BenchRow::from_outcome`], and an entry in
//! [`COLUMNS`] (header, JSON key, decimals, how to read it). The table, the
//! per-world summary and the JSON all follow [`COLUMNS`].

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use serde::Serialize;

use crate::config::Config;
use crate::runtime::simrun::{run_sim, SimOptions, SimOutcome};
use crate::runtime::summary::RunSummary;
use crate::sim::{SimConfig, World};

/// Most seeds one bench runs (a typo like `1-100000` is refused).
pub const MAX_SEEDS: usize = 1000;

/// How to run the matrix.
#[derive(Clone)]
pub struct BenchOptions {
    /// The worlds, each with the name the table shows.
    pub worlds: Vec<(String, World)>,
    pub seeds: Vec<u64>,
    /// Simulated time of each run.
    pub duration: Duration,
    /// Each run writes into `out_dir/<world>/seed-<n>/`; the matrix into
    /// `out_dir/bench.json`.
    pub out_dir: PathBuf,
    /// Runs at once (at least 1).
    pub jobs: usize,
    /// Odometry noise of the simulated base, as `fusemapd sim`.
    pub odometry_noise_frac: f64,
    /// Where the robot's config came from, for the report.
    pub config_source: String,
    /// The command line, for the report.
    pub command: String,
    /// A line on stderr as each run finishes.
    pub progress: bool,
    /// Set (by a signal) to start no more runs; the running ones end early.
    pub stop: Option<Arc<AtomicBool>>,
}

/// One run's figures: the table's row and `bench.json`'s `runs` entry.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct BenchRow {
    pub world: String,
    pub seed: u64,
    pub sim_time_s: f64,
    /// Length of the true path.
    pub distance_m: f64,
    pub trajectory_rms_m: f64,
    pub trajectory_max_m: f64,
    /// Trajectory RMS as a share of the distance driven, percent.
    pub trajectory_rms_pct_of_distance: f64,
    pub heading_rms_deg: f64,
    pub collisions: u64,
    /// Share of the reachable floor the fused map knows as free at the
    /// end, percent.
    pub coverage_pct: f64,
    /// Simulated seconds until that share first reached 95 %; `None`
    /// (the table's `-`, JSON `null`): never.
    pub t95_s: Option<f64>,
    /// The same once the map is placed on the world as well as it fits:
    /// how much was explored, a pose error apart.
    pub aligned_coverage_pct: f64,
    /// Where the robot really ended, from where it started.
    pub end_from_start_m: f64,
    pub poor_matches: u64,
    /// Exploring: the simulated time at which the robot stood at its start
    /// with the building explored; `None` (the table's `-`, JSON `null`):
    /// it did not (following the wall, or not done in time).
    pub home_at_s: Option<f64>,
    pub scans: u64,
    /// m_l and m_f against the true world at 0.15 m (`src/sim/score.rs`);
    /// NaN where the world has no glass or no low obstacle in view.
    pub ml_precision: f64,
    pub ml_recall: f64,
    pub mf_precision: f64,
    pub mf_recall: f64,
    pub mf_recall_glass: f64,
    pub mf_recall_low: f64,
    pub wall_time_s: f64,
    /// Why the run did not finish; its figures are then zero.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

impl BenchRow {
    /// The row of a finished run.
    pub fn from_outcome(world: &str, seed: u64, o: &SimOutcome) -> BenchRow {
        let mut row = BenchRow::from_summary(world, seed, &o.summary);
        row.distance_m = o
            .truth
            .windows(2)
            .map(|w| (w[1].1.x_m - w[0].1.x_m).hypot(w[1].1.y_m - w[0].1.y_m))
            .sum();
        row.trajectory_rms_pct_of_distance = if row.distance_m > 0.0 {
            100.0 * row.trajectory_rms_m / row.distance_m
        } else {
            0.0
        };
        row
    }

    /// The figures the summary alone holds (no distance driven).
    pub fn from_summary(world: &str, seed: u64, s: &RunSummary) -> BenchRow {
        let sim = s.sim.clone().unwrap_or_default();
        BenchRow {
            world: world.to_string(),
            seed,
            sim_time_s: sim.sim_time_s,
            distance_m: 0.0,
            trajectory_rms_m: sim.trajectory_rms_m,
            trajectory_max_m: sim.trajectory_max_m,
            trajectory_rms_pct_of_distance: 0.0,
            heading_rms_deg: sim.heading_rms_deg,
            collisions: sim.collisions,
            coverage_pct: sim.coverage.final_pct,
            t95_s: sim.coverage.t95_s,
            aligned_coverage_pct: sim.coverage.aligned_pct,
            end_from_start_m: sim.end_distance_from_start_m,
            poor_matches: s.mapping.poor_matches,
            home_at_s: s
                .explore
                .as_ref()
                .filter(|e| e.state == "explored" && e.stats.home_reached)
                .map(|_| sim.sim_time_s),
            scans: s.mapping.scans,
            ml_precision: sim.maps.laser.precision,
            ml_recall: sim.maps.laser.recall,
            mf_precision: sim.maps.fused.precision,
            mf_recall: sim.maps.fused.recall,
            mf_recall_glass: sim.maps.fused.recall_glass.unwrap_or(f64::NAN),
            mf_recall_low: sim.maps.fused.recall_low.unwrap_or(f64::NAN),
            wall_time_s: s.wall_time_s,
            error: None,
        }
    }

    /// The row of a run that failed.
    pub fn failed(world: &str, seed: u64, error: String) -> BenchRow {
        BenchRow {
            world: world.to_string(),
            seed,
            error: Some(error),
            ..BenchRow::default()
        }
    }
}

/// One column of the table and of the per-world summary.
pub struct Column {
    /// In the table's header.
    pub header: &'static str,
    /// In `bench.json`'s per-world `mean` and `max`.
    pub key: &'static str,
    pub decimals: usize,
    pub value: fn(&BenchRow) -> f64,
}

/// A column: header, JSON key, decimals shown, how to read it off a row.
const fn col(
    header: &'static str,
    key: &'static str,
    decimals: usize,
    value: fn(&BenchRow) -> f64,
) -> Column {
    Column {
        header,
        key,
        decimals,
        value,
    }
}

/// The table's figures, left to right (world and seed come first).
pub const COLUMNS: &[Column] = &[
    col("sim s", "sim_time_s", 0, |r| r.sim_time_s),
    col("dist m", "distance_m", 1, |r| r.distance_m),
    col("rms m", "trajectory_rms_m", 3, |r| r.trajectory_rms_m),
    col("max m", "trajectory_max_m", 3, |r| r.trajectory_max_m),
    col("rms %dist", "trajectory_rms_pct_of_distance", 2, |r| {
        r.trajectory_rms_pct_of_distance
    }),
    col("hdg rms deg", "heading_rms_deg", 2, |r| r.heading_rms_deg),
    col("collisions", "collisions", 0, |r| r.collisions as f64),
    col("cover %", "coverage_pct", 1, |r| r.coverage_pct),
    col("aligned %", "aligned_coverage_pct", 1, |r| {
        r.aligned_coverage_pct
    }),
    col("t95 s", "t95_s", 0, |r| r.t95_s.unwrap_or(f64::NAN)),
    col("end m", "end_from_start_m", 2, |r| r.end_from_start_m),
    col("home at s", "home_at_s", 0, |r| {
        r.home_at_s.unwrap_or(f64::NAN)
    }),
    col("poor matches", "poor_matches", 0, |r| r.poor_matches as f64),
    col("m_l prec", "ml_precision", 3, |r| r.ml_precision),
    col("m_l rec", "ml_recall", 3, |r| r.ml_recall),
    col("m_f prec", "mf_precision", 3, |r| r.mf_precision),
    col("m_f rec", "mf_recall", 3, |r| r.mf_recall),
    col("m_f glass", "mf_recall_glass", 3, |r| r.mf_recall_glass),
    col("m_f low", "mf_recall_low", 3, |r| r.mf_recall_low),
];

/// One world over its seeds: the mean and the maximum of every column, over
/// the runs that finished.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct WorldSummary {
    pub world: String,
    pub runs: usize,
    pub failed: usize,
    pub mean: BTreeMap<&'static str, f64>,
    pub max: BTreeMap<&'static str, f64>,
}

impl WorldSummary {
    /// The summary of `rows` (all of one world).
    pub fn of(world: &str, rows: &[&BenchRow]) -> WorldSummary {
        let ok: Vec<&&BenchRow> = rows.iter().filter(|r| r.error.is_none()).collect();
        let mut mean = BTreeMap::new();
        let mut max = BTreeMap::new();
        if !ok.is_empty() {
            for c in COLUMNS {
                let vs: Vec<f64> = ok.iter().map(|r| (c.value)(r)).collect();
                // A figure some run never reached (NaN) has no mean or
                // maximum: the table shows `-`, the JSON null.
                let never = vs.iter().any(|v| v.is_nan());
                let m = vs.iter().sum::<f64>() / vs.len() as f64;
                let top = vs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                mean.insert(c.key, if never { f64::NAN } else { m });
                max.insert(c.key, if never { f64::NAN } else { top });
            }
        }
        WorldSummary {
            world: world.to_string(),
            runs: rows.len(),
            failed: rows.len() - ok.len(),
            mean,
            max,
        }
    }
}

/// The whole matrix: `bench.json`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct BenchReport {
    pub command: String,
    pub config: String,
    pub duration_s: f64,
    pub seeds: Vec<u64>,
    pub jobs: usize,
    pub wall_time_s: f64,
    /// True when a signal ended the bench before every run was made.
    pub interrupted: bool,
    /// World by world in the order given, seeds in the order given.
    pub runs: Vec<BenchRow>,
    pub worlds: Vec<WorldSummary>,
}

impl BenchReport {
    /// The runs' rows and then the per-world mean and max, as text.
    pub fn table(&self) -> String {
        let name_w = self
            .runs
            .iter()
            .map(|r| r.world.len())
            .chain(std::iter::once("world".len()))
            .max()
            .unwrap_or(5);
        let widths: Vec<usize> = COLUMNS.iter().map(|c| c.header.len().max(8)).collect();
        let header = |first: &str| {
            let mut s = format!("{:<name_w$}  {first:>5}", "world");
            for (c, w) in COLUMNS.iter().zip(&widths) {
                let _ = write!(s, "  {:>w$}", c.header);
            }
            s.push('\n');
            s
        };
        let mut out = header("seed");
        for r in &self.runs {
            let _ = write!(out, "{:<name_w$}  {:>5}", r.world, r.seed);
            match &r.error {
                Some(e) => {
                    let _ = write!(out, "  failed: {e}");
                }
                None => {
                    for (c, w) in COLUMNS.iter().zip(&widths) {
                        let _ = write!(out, "  {:>w$}", cell((c.value)(r), c.decimals));
                    }
                }
            }
            out.push('\n');
        }
        out.push('\n');
        out += &header("over");
        for s in &self.worlds {
            for (label, values) in [("mean", &s.mean), ("max", &s.max)] {
                let _ = write!(out, "{:<name_w$}  {label:>5}", s.world);
                if values.is_empty() {
                    let _ = write!(out, "  no run finished");
                }
                for (c, w) in COLUMNS.iter().zip(&widths) {
                    if let Some(v) = values.get(c.key) {
                        // A mean of counts keeps one decimal.
                        let d = if label == "mean" && c.decimals == 0 {
                            1
                        } else {
                            c.decimals
                        };
                        let _ = write!(out, "  {:>w$}", cell(*v, d));
                    }
                }
                if s.failed > 0 {
                    let _ = write!(out, "  ({} of {} runs failed)", s.failed, s.runs);
                }
                out.push('\n');
            }
        }
        out
    }

    pub fn to_json(&self) -> anyhow::Result<Vec<u8>> {
        let mut v = serde_json::to_vec_pretty(self)?;
        v.push(b'\n');
        Ok(v)
    }
}

/// One figure as the table prints it: `-` for one that was never reached.
fn cell(v: f64, decimals: usize) -> String {
    if v.is_nan() {
        "-".to_string()
    } else {
        format!("{v:.decimals$}")
    }
}

/// Runs every world × seed (up to `opts.jobs` at once), writes
/// `out_dir/bench.json`, and returns the report. A run that fails is a row
/// with its error, not the bench's failure.
pub fn run_bench(cfg: &Config, opts: &BenchOptions) -> anyhow::Result<BenchReport> {
    let started = Instant::now();
    let tasks: Vec<(usize, u64)> = (0..opts.worlds.len())
        .flat_map(|w| opts.seeds.iter().map(move |&s| (w, s)))
        .collect();
    let results: Mutex<Vec<Option<BenchRow>>> = Mutex::new(vec![None; tasks.len()]);
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let stopped = || {
        opts.stop
            .as_ref()
            .is_some_and(|s| s.load(Ordering::Relaxed))
    };
    let workers = opts.jobs.clamp(1, tasks.len().max(1));
    std::thread::scope(|scope| {
        for _ in 0..workers {
            scope.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::SeqCst);
                if i >= tasks.len() || stopped() {
                    break;
                }
                let (w, seed) = tasks[i];
                let (name, world) = &opts.worlds[w];
                let row = run_one(cfg, opts, name, world, seed);
                let n = done.fetch_add(1, Ordering::SeqCst) + 1;
                if opts.progress {
                    eprintln!("[{n}/{}] {}", tasks.len(), progress_line(&row));
                }
                let mut guard = results.lock().unwrap_or_else(|e| e.into_inner());
                guard[i] = Some(row);
            });
        }
    });
    let rows: Vec<BenchRow> = results
        .into_inner()
        .unwrap_or_else(|e| e.into_inner())
        .into_iter()
        .flatten()
        .collect();
    let interrupted = rows.len() < tasks.len();
    let worlds = opts
        .worlds
        .iter()
        .map(|(name, _)| {
            let of: Vec<&BenchRow> = rows.iter().filter(|r| &r.world == name).collect();
            WorldSummary::of(name, &of)
        })
        .collect();
    let report = BenchReport {
        command: opts.command.clone(),
        config: opts.config_source.clone(),
        duration_s: opts.duration.as_secs_f64(),
        seeds: opts.seeds.clone(),
        jobs: workers,
        wall_time_s: started.elapsed().as_secs_f64(),
        interrupted,
        runs: rows,
        worlds,
    };
    std::fs::create_dir_all(&opts.out_dir)
        .with_context(|| format!("creating {}", opts.out_dir.display()))?;
    let path = opts.out_dir.join("bench.json");
    crate::io::atomic::write_atomic(&path, &report.to_json()?)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(report)
}

fn run_one(cfg: &Config, opts: &BenchOptions, name: &str, world: &World, seed: u64) -> BenchRow {
    let dir = opts
        .out_dir
        .join(sanitise(name))
        .join(format!("seed-{seed}"));
    let sim = SimOptions {
        seed,
        sim: SimConfig {
            seed,
            ..SimConfig::default()
        },
        odometry_noise_frac: opts.odometry_noise_frac,
        stop: opts.stop.clone(),
        keep_commands: false,
        ..SimOptions::new(world.clone(), opts.duration, dir)
    };
    match run_sim(cfg, &sim) {
        Ok(o) => BenchRow::from_outcome(name, seed, &o),
        Err(e) => BenchRow::failed(name, seed, format!("{e:#}")),
    }
}

fn progress_line(r: &BenchRow) -> String {
    match &r.error {
        Some(e) => format!("{} seed {}: failed: {e}", r.world, r.seed),
        None => format!(
            "{} seed {}: {:.0} s simulated in {:.1} s, {:.1} m driven, rms {:.3} m, max {:.3} m, {} collisions, coverage {:.1} %",
            r.world,
            r.seed,
            r.sim_time_s,
            r.wall_time_s,
            r.distance_m,
            r.trajectory_rms_m,
            r.trajectory_max_m,
            r.collisions,
            r.coverage_pct
        ),
    }
}

/// A world's name as a directory name: a file path's separators and dots
/// become `_`.
fn sanitise(name: &str) -> String {
    name.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// `--seeds`: `3`, `1-5`, `1,4,9` or a mix (`1-3,7`), each seed once, in
/// the order given.
pub fn parse_seeds(s: &str) -> anyhow::Result<Vec<u64>> {
    let mut seeds: Vec<u64> = Vec::new();
    for part in s.split(',').map(str::trim) {
        let (lo, hi) = match part.split_once('-') {
            Some((a, b)) => (a.trim(), b.trim()),
            None => (part, part),
        };
        let num = |t: &str| {
            t.parse::<u64>().map_err(|e| {
                anyhow::anyhow!("--seeds {s:?}: {t:?} is not a seed (a whole number): {e}")
            })
        };
        let (lo, hi) = (num(lo)?, num(hi)?);
        if hi < lo {
            anyhow::bail!("--seeds {s:?}: range {lo}-{hi} runs backwards");
        }
        if hi - lo >= MAX_SEEDS as u64 {
            anyhow::bail!("--seeds {s:?}: more than {MAX_SEEDS} seeds");
        }
        for seed in lo..=hi {
            if !seeds.contains(&seed) {
                seeds.push(seed);
            }
        }
        if seeds.len() > MAX_SEEDS {
            anyhow::bail!("--seeds {s:?}: more than {MAX_SEEDS} seeds");
        }
    }
    Ok(seeds)
}

/// `--worlds`: `all` (the library, in its order) or a comma-separated list
/// of library names and world files.
pub fn parse_worlds(s: &str) -> anyhow::Result<Vec<(String, World)>> {
    if s.trim() == "all" {
        return Ok(World::library()?
            .into_iter()
            .map(|(n, w)| (n.to_string(), w))
            .collect());
    }
    let mut out: Vec<(String, World)> = Vec::new();
    for name in s.split(',').map(str::trim).filter(|n| !n.is_empty()) {
        if out.iter().any(|(n, _)| n == name) {
            continue;
        }
        out.push((name.to_string(), World::by_name_or_path(name)?));
    }
    if out.is_empty() {
        anyhow::bail!("--worlds {s:?}: no world named (`all`, or names and files with commas)");
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeds_take_ranges_lists_and_mixes_once_each() {
        assert_eq!(parse_seeds("3").expect("one"), vec![3]);
        assert_eq!(parse_seeds("1-5").expect("range"), vec![1, 2, 3, 4, 5]);
        assert_eq!(parse_seeds("1-3, 7,2").expect("mix"), vec![1, 2, 3, 7]);
        assert!(parse_seeds("5-1").is_err());
        assert!(parse_seeds("x").is_err());
        assert!(parse_seeds("1-").is_err());
        assert!(parse_seeds("0-100000").is_err());
    }

    #[test]
    fn worlds_take_all_or_names_and_refuse_unknown_ones() {
        let all = parse_worlds("all").expect("library");
        assert_eq!(all.len(), crate::sim::LIBRARY.len());
        let two = parse_worlds("ring, narrow,ring").expect("two");
        let names: Vec<&str> = two.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, ["ring", "narrow"]);
        let e = parse_worlds("ring,nowhere").expect_err("unknown");
        assert!(e.to_string().contains("nowhere"), "{e}");
        assert!(parse_worlds(" , ").is_err());
    }

    fn row(world: &str, seed: u64, rms: f64, collisions: u64) -> BenchRow {
        BenchRow {
            world: world.into(),
            seed,
            sim_time_s: 100.0,
            trajectory_rms_m: rms,
            collisions,
            ..BenchRow::default()
        }
    }

    #[test]
    fn home_at_is_the_run_s_end_only_when_explored_and_standing_at_the_start() {
        use crate::runtime::summary::{ExploreReport, RunSummary, SimReport};
        let mut s = RunSummary {
            sim: Some(SimReport {
                sim_time_s: 131.5,
                ..SimReport::default()
            }),
            ..RunSummary::default()
        };
        assert_eq!(
            BenchRow::from_summary("w", 1, &s).home_at_s,
            None,
            "following"
        );
        let mut e = ExploreReport {
            state: "explored".into(),
            explored_after_s: Some(126.5),
            ..ExploreReport::default()
        };
        s.explore = Some(e.clone());
        assert_eq!(
            BenchRow::from_summary("w", 1, &s).home_at_s,
            None,
            "not home"
        );
        e.stats.home_reached = true;
        s.explore = Some(e);
        assert_eq!(BenchRow::from_summary("w", 1, &s).home_at_s, Some(131.5));
    }

    #[test]
    fn world_summary_is_mean_and_max_over_finished_runs() {
        let a = row("w", 1, 0.1, 0);
        let b = row("w", 2, 0.3, 3);
        let f = BenchRow::failed("w", 3, "boom".into());
        let s = WorldSummary::of("w", &[&a, &b, &f]);
        assert_eq!((s.runs, s.failed), (3, 1));
        assert!((s.mean["trajectory_rms_m"] - 0.2).abs() < 1e-12);
        assert!((s.max["trajectory_rms_m"] - 0.3).abs() < 1e-12);
        assert_eq!(s.max["collisions"], 3.0);
        assert_eq!(s.mean["collisions"], 1.5);
        // Every column is summarised.
        assert_eq!(s.mean.len(), COLUMNS.len());
    }

    #[test]
    fn table_has_a_row_per_run_and_two_per_world_with_every_column() {
        let runs = vec![
            row("ring", 1, 0.123, 0),
            BenchRow::failed("ring", 2, "boom".into()),
        ];
        let worlds = vec![WorldSummary::of("ring", &runs.iter().collect::<Vec<_>>())];
        let r = BenchReport {
            command: "test".into(),
            config: "test".into(),
            duration_s: 100.0,
            seeds: vec![1, 2],
            jobs: 1,
            wall_time_s: 1.0,
            interrupted: false,
            runs,
            worlds,
        };
        let t = r.table();
        let lines: Vec<&str> = t.lines().collect();
        for c in COLUMNS {
            assert!(lines[0].contains(c.header), "{}", lines[0]);
        }
        assert!(
            lines[1].starts_with("ring") && lines[1].contains("0.123"),
            "{t}"
        );
        assert!(lines[2].contains("failed: boom"), "{t}");
        assert!(
            t.contains("mean") && t.contains("(1 of 2 runs failed)"),
            "{t}"
        );
        let json: serde_json::Value =
            serde_json::from_slice(&r.to_json().expect("json")).expect("parses");
        assert_eq!(json["runs"][0]["trajectory_rms_m"], 0.123);
        assert_eq!(json["runs"][1]["error"], "boom");
        assert_eq!(json["worlds"][0]["max"]["trajectory_rms_m"], 0.123);
    }
}
