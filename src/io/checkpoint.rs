//! The daemon's output directory: the maps written as whole generations,
//! and a checkpoint read back to resume from.
//!
//! Owns the directory's layout and the order of its writes (docs/outputs.md).
//! Each write is a generation, `gen/NNNNNNNN/`, holding every file of that
//! moment (both map pairs, `map.png`, the trajectory, and at the end of a
//! run the summary and whatever else the caller adds). The trajectory of a
//! running daemon is not copied into each generation: it lies in the run's
//! append-only journal beside them ([`crate::io::journal`]), and each
//! generation's `journal.json` records the prefix that belongs to it; the
//! last generation also streams that prefix into `trajectory.tum`. A generation is written into a temp
//! directory, each file fsync'd, and renamed into place whole; then the
//! symlink `current` is swapped to it in one rename. The names people and
//! nav2 open (`laser.yaml`, `fused.pgm`, ...) are symlinks at the top of the
//! directory through `current`. So a full disk or a kill in the middle of a
//! write leaves the previous generation current and untouched, and a reader
//! going through `current/` always sees one consistent set; one going
//! through the top-level names sees one too unless a new generation lands
//! between two of its opens. The generation before the current one is kept
//! (a reader that opened it keeps a valid set); older ones are removed.
//!
//! Besides the pictures, a generation written by the daemon holds its
//! state ([`crate::io::state`]): `maps.state`, both grids' exact log-odds,
//! and with loop closure `graph.state`, the pose graph. [`read`] prefers
//! them; one that is missing (a checkpoint from before state files) or
//! refused (torn, damaged) leaves the resume to the PGM picture, with a
//! warning for a refused one.
//!
//! A directory from before generations (regular files at the top) still
//! reads as a checkpoint; its files are replaced by the links at the first
//! write. Temp files and half-written generations that a killed process
//! left are removed by [`remove_stale`]. Never decides when to write.

use std::fs;
use std::io;
use std::os::unix::fs::symlink;
use std::path::{Path, PathBuf};

use anyhow::{ensure, Context};
use tracing::warn;

use crate::hal::sample::{Pose2, Stamp};
use crate::io::atomic::{temp_file_pid, temp_path, write_atomic, write_atomic_with};
use crate::io::journal::{self, Mark};
use crate::io::mapfile::{self, LoadedMap};
use crate::io::mapimage::{write_png_traced, PathTrace};
use crate::io::state::{self as state_file, MapsState, GRAPH_STATE, MAPS_STATE};
use crate::io::tum;
use crate::loops::GraphState;
use crate::mapping::{CellIndex, Occupancy, OccupancyGrid};

/// The map files a checkpoint needs to be resumed from; besides them, its
/// trajectory: `journal.json` (the journal's prefix, [`JOURNAL_MANIFEST`])
/// or, in a directory from before journals, `trajectory.tum`.
pub const CHECKPOINT_FILES: [&str; 4] = ["laser.yaml", "laser.pgm", "fused.yaml", "fused.pgm"];

/// A generation's record of its part of the trajectory journal.
pub const JOURNAL_MANIFEST: &str = "journal.json";

/// Every name a generation may hold, for the top-level links: the map
/// files and the trajectory first, then what a caller may add.
const KNOWN_FILES: [&str; 12] = [
    "laser.yaml",
    "laser.pgm",
    "fused.yaml",
    "fused.pgm",
    "map.png",
    "trajectory.tum",
    "trajectory-online.tum",
    "truth.tum",
    "summary.json",
    "journal.json",
    MAPS_STATE,
    GRAPH_STATE,
];

/// Generations live here, under the output directory.
const GEN_DIR: &str = "gen";
/// The link to the current generation.
const CURRENT: &str = "current";

/// What one generation holds.
pub struct Outputs<'a> {
    pub laser: &'a OccupancyGrid,
    /// m_f; `None` writes no fused pair (a log without sonar), and the
    /// PNG shows m_l.
    pub fused: Option<&'a OccupancyGrid>,
    pub trajectory: Trajectory<'a>,
    /// More files, by name (one of the known names, e.g. `summary.json`).
    pub extras: &'a [(&'a str, Vec<u8>)],
    /// More files streamed from these (whole lines of a journal, e.g. the
    /// simulator's `truth.tum`).
    pub copies: &'a [(&'a str, PathBuf)],
    /// The state to resume from losslessly (`maps.state`, `graph.state`);
    /// `None` writes only the pictures.
    pub state: Option<StateOutputs<'a>>,
}

/// What a generation's state files hold.
#[derive(Clone, Copy)]
pub struct StateOutputs<'a> {
    /// The grids the mapping goes on from (the online ones: with loop
    /// closure the last generation's pictures may be redrawn, the state's
    /// maps are still those the frontend matched against).
    pub laser: &'a OccupancyGrid,
    pub fused: &'a OccupancyGrid,
    /// The pose graph, with loop closure.
    pub graph: Option<&'a GraphState>,
}

/// The trajectory of a generation.
#[derive(Clone, Copy)]
pub enum Trajectory<'a> {
    /// Held whole: written as `trajectory.tum` (tests, tools).
    Poses(&'a [(Stamp, Pose2)]),
    /// The first poses of a journal in the output directory.
    Journal(JournalOutputs<'a>),
}

/// A generation's part of the trajectory journal (docs/outputs.md).
#[derive(Clone, Copy)]
pub struct JournalOutputs<'a> {
    /// The journal, a file directly in the output directory.
    pub path: &'a Path,
    /// The prefix that belongs to this generation (synced).
    pub mark: Mark,
    /// The path drawn on `map.png`.
    pub trace: &'a PathTrace,
    /// The last generation: `trajectory.tum` streamed from the journal
    /// (checkpoints record only the mark, in `journal.json`).
    pub whole: bool,
    /// With loop closure, for the last generation: `trajectory.tum` is the
    /// journal's poses through these (the optimised trajectory) and
    /// `trajectory-online.tum` the journal's own.
    pub corrections: Option<Correct<'a>>,
}

/// The optimised pose of a trajectory's `j`-th pose.
pub type Correct<'a> = &'a (dyn Fn(u64, &Pose2) -> Pose2 + Sync);

/// `journal.json`: which journal, and how much of it.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct JournalManifest {
    /// The journal's file name, in the output directory.
    pub journal: String,
    pub poses: u64,
    pub bytes: u64,
}

impl Outputs<'_> {
    /// The names of the files a generation of these outputs holds, in the
    /// order they are written.
    pub fn file_names(&self) -> Vec<&str> {
        let mut v = vec!["laser.pgm", "laser.yaml"];
        if self.fused.is_some() {
            v.extend(["fused.pgm", "fused.yaml"]);
        }
        v.push("map.png");
        match &self.trajectory {
            Trajectory::Poses(_) => v.push("trajectory.tum"),
            Trajectory::Journal(j) => {
                if j.whole {
                    v.push("trajectory.tum");
                    if j.corrections.is_some() {
                        v.push("trajectory-online.tum");
                    }
                }
                v.push(JOURNAL_MANIFEST);
            }
        }
        if let Some(st) = &self.state {
            v.push(MAPS_STATE);
            if st.graph.is_some() {
                v.push(GRAPH_STATE);
            }
        }
        v.extend(self.extras.iter().map(|(n, _)| *n));
        v.extend(self.copies.iter().map(|(n, _)| *n));
        v
    }
}

/// A generation that was written.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Written {
    pub generation: u64,
    /// Its directory.
    pub dir: PathBuf,
    /// The top-level names of its files, in the order written.
    pub files: Vec<PathBuf>,
    /// The state files' bytes and the time they took to write (zero
    /// without them).
    pub state_bytes: u64,
    pub state_time: std::time::Duration,
}

/// Writes `o` as a new generation in `out_dir` and makes it current. On an
/// error the previous generation stays current and the new one is removed;
/// the message says which file failed.
pub fn write(out_dir: &Path, o: &Outputs<'_>) -> anyhow::Result<Written> {
    let gens = out_dir.join(GEN_DIR);
    fs::create_dir_all(&gens).with_context(|| format!("creating {}", gens.display()))?;
    let n = generations(&gens).last().map_or(1, |&(g, _)| g + 1);
    let name = format!("{n:08}");
    let tmp = temp_path(&gens.join(&name))?;
    fs::create_dir(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
    let filled = fill(&tmp, o);
    let (names, (state_bytes, state_time)) = match filled.and_then(|(names, state)| {
        sync_dir(&tmp)?;
        let dir = gens.join(&name);
        fs::rename(&tmp, &dir).with_context(|| format!("renaming {}", tmp.display()))?;
        sync_dir(&gens)?;
        Ok((names, state))
    }) {
        Ok(names) => names,
        Err(e) => {
            let _ = fs::remove_dir_all(&tmp);
            return Err(e);
        }
    };
    replace_link(&out_dir.join(CURRENT), &Path::new(GEN_DIR).join(&name))?;
    for known in KNOWN_FILES {
        let top = out_dir.join(known);
        if names.iter().any(|n| n == known) {
            let target = Path::new(CURRENT).join(known);
            if fs::read_link(&top).ok().as_deref() != Some(target.as_path()) {
                replace_link(&top, &target)?;
            }
        } else if fs::read_link(&top).is_ok_and(|t| t.starts_with(CURRENT)) {
            // A link into `current` for a file this generation lacks.
            let _ = fs::remove_file(&top);
        }
    }
    sync_dir(out_dir)?;
    // Keep the current generation and the one before it, and the
    // journals they refer to.
    let mut kept = Vec::new();
    for (g, path) in generations(&gens) {
        if g + 1 < n {
            let _ = fs::remove_dir_all(path);
        } else {
            kept.push(path);
        }
    }
    remove_unused_journals(out_dir, &kept);
    Ok(Written {
        generation: n,
        dir: gens.join(&name),
        files: names.iter().map(|f| out_dir.join(f)).collect(),
        state_bytes,
        state_time,
    })
}

/// Writes every file of `o` into `dir`; returns their names, and the
/// state files' bytes and write time.
fn fill(dir: &Path, o: &Outputs<'_>) -> anyhow::Result<(Vec<String>, (u64, std::time::Duration))> {
    // Extras may only add names the generation does not write itself.
    let added = o.extras.len() + o.copies.len();
    let names = o.file_names();
    let (own, more) = names.split_at(names.len() - added);
    for name in more {
        ensure!(
            KNOWN_FILES.contains(name)
                && !own.contains(name)
                && !KNOWN_FILES[..6].contains(name)
                && *name != JOURNAL_MANIFEST
                && *name != MAPS_STATE
                && *name != GRAPH_STATE,
            "{name}: not an extra file the output directory knows"
        );
    }
    mapfile::write_ros_map(dir, "laser", o.laser)?;
    if let Some(f) = o.fused {
        mapfile::write_ros_map(dir, "fused", f)?;
    }
    let png = dir.join("map.png");
    let (map, laser_only) = match o.fused {
        Some(f) => (f, Some(o.laser)),
        None => (o.laser, None),
    };
    let traj = dir.join("trajectory.tum");
    match &o.trajectory {
        Trajectory::Poses(t) => {
            let poses: Vec<Pose2> = t.iter().map(|s| s.1).collect();
            mapfile::write_png(&png, map, laser_only, &poses)?;
            tum::write(&traj, t).with_context(|| format!("writing {}", traj.display()))?;
        }
        Trajectory::Journal(j) => {
            write_png_traced(&png, map, laser_only, &[], Some(j.trace))?;
            if j.whole {
                let limit = Some(j.mark.bytes);
                match j.corrections {
                    Some(c) => {
                        let mut i = 0u64;
                        write_atomic_with(&traj, |w| {
                            journal::for_each_line(j.path, limit, |t, p, _| {
                                tum::write_line(w, t, &c(i, &p))?;
                                i += 1;
                                Ok(())
                            })
                            .map_err(io::Error::other)
                            .map(|_| ())
                        })
                        .with_context(|| format!("writing {}", traj.display()))?;
                        copy_journal(j.path, limit, &dir.join("trajectory-online.tum"))?;
                    }
                    None => copy_journal(j.path, limit, &traj)?,
                }
            }
            let name = j
                .path
                .file_name()
                .and_then(|n| n.to_str())
                .with_context(|| format!("{}: not a journal's name", j.path.display()))?;
            let manifest = JournalManifest {
                journal: name.to_string(),
                poses: j.mark.poses,
                bytes: j.mark.bytes,
            };
            let json = serde_json::to_vec_pretty(&manifest).context("encoding journal.json")?;
            write_atomic(&dir.join(JOURNAL_MANIFEST), &json)
                .with_context(|| format!("writing {}", dir.join(JOURNAL_MANIFEST).display()))?;
        }
    }
    for (name, bytes) in o.extras {
        let p = dir.join(name);
        write_atomic(&p, bytes).with_context(|| format!("writing {}", p.display()))?;
    }
    for (name, from) in o.copies {
        copy_journal(from, None, &dir.join(name))?;
    }
    let mut state = (0, std::time::Duration::ZERO);
    if let Some(st) = &o.state {
        let t0 = std::time::Instant::now();
        let p = dir.join(MAPS_STATE);
        state.0 += state_file::write_maps(&p, st.laser, st.fused)
            .with_context(|| format!("writing {}", p.display()))?;
        if let Some(g) = st.graph {
            let p = dir.join(GRAPH_STATE);
            state.0 += state_file::write_graph(&p, g)
                .with_context(|| format!("writing {}", p.display()))?;
        }
        state.1 = t0.elapsed();
    }
    Ok((
        o.file_names().into_iter().map(String::from).collect(),
        state,
    ))
}

/// Streams the whole lines of the journal `from` (up to `limit` bytes)
/// into the file `to`, atomically.
fn copy_journal(from: &Path, limit: Option<u64>, to: &Path) -> anyhow::Result<()> {
    write_atomic_with(to, |w| {
        journal::copy_lines(from, limit, w)
            .map_err(io::Error::other)
            .map(|_| ())
    })
    .with_context(|| format!("writing {} from {}", to.display(), from.display()))
}

/// Removes the journals in `out_dir` that none of the kept generations
/// `kept` refers to (a fresh run's journal replaces the last run's once
/// no generation of it is left).
fn remove_unused_journals(out_dir: &Path, kept: &[PathBuf]) {
    let used: Vec<String> = kept
        .iter()
        .filter_map(|g| read_manifest(g).ok().flatten())
        .map(|m| m.journal)
        .collect();
    let Ok(entries) = fs::read_dir(out_dir) else {
        return;
    };
    for e in entries.flatten() {
        let name = e.file_name();
        let Some(name) = name.to_str() else { continue };
        if is_journal_name(name) && !used.iter().any(|u| u == name) {
            let _ = fs::remove_file(e.path());
        }
    }
}

/// `trajectory.NNNNNNNN.journal`: the name a run's journal gets, NNNNNNNN
/// the first generation the run writes.
pub fn journal_name(first_generation: u64) -> String {
    format!("trajectory.{first_generation:08}.journal")
}

fn is_journal_name(name: &str) -> bool {
    name.strip_prefix("trajectory.")
        .and_then(|r| r.strip_suffix(".journal"))
        .is_some_and(|d| !d.is_empty() && d.bytes().all(|b| b.is_ascii_digit()))
}

/// The path of a new run's journal in `out_dir`: named for the next
/// generation, which no generation there refers to yet.
pub fn new_journal_path(out_dir: &Path) -> PathBuf {
    let n = generations(&out_dir.join(GEN_DIR))
        .last()
        .map_or(1, |&(g, _)| g + 1);
    out_dir.join(journal_name(n))
}

/// A generation's `journal.json`, if it has one.
fn read_manifest(dir: &Path) -> anyhow::Result<Option<JournalManifest>> {
    let p = dir.join(JOURNAL_MANIFEST);
    if !p.is_file() {
        return Ok(None);
    }
    let text = fs::read(&p).with_context(|| format!("reading {}", p.display()))?;
    let m: JournalManifest =
        serde_json::from_slice(&text).with_context(|| format!("in {}", p.display()))?;
    ensure!(
        is_journal_name(&m.journal),
        "{}: {:?} is not a journal's name",
        p.display(),
        m.journal
    );
    Ok(Some(m))
}

/// The finished generations under `gens`, oldest first.
fn generations(gens: &Path) -> Vec<(u64, PathBuf)> {
    let mut v: Vec<(u64, PathBuf)> = fs::read_dir(gens)
        .map(|rd| {
            rd.flatten()
                .filter_map(|e| {
                    let name = e.file_name();
                    let name = name.to_str()?;
                    let digits = !name.is_empty() && name.bytes().all(|b| b.is_ascii_digit());
                    let dir = e.file_type().is_ok_and(|t| t.is_dir());
                    (digits && dir)
                        .then(|| name.parse().ok())
                        .flatten()
                        .map(|g| (g, e.path()))
                })
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

/// Points the symlink `link` at `target` in one rename.
fn replace_link(link: &Path, target: &Path) -> anyhow::Result<()> {
    let tmp = temp_path(link)?;
    symlink(target, &tmp).with_context(|| format!("creating the link {}", tmp.display()))?;
    fs::rename(&tmp, link).with_context(|| {
        let _ = fs::remove_file(&tmp);
        format!("replacing {}", link.display())
    })
}

fn sync_dir(dir: &Path) -> anyhow::Result<()> {
    fs::File::open(dir)
        .and_then(|d| d.sync_all())
        .with_context(|| format!("syncing the directory {}", dir.display()))
}

/// Where a checkpoint's files are read from: the current generation, or
/// the top of a directory from before generations.
fn checkpoint_dir(out_dir: &Path) -> PathBuf {
    let current = out_dir.join(CURRENT);
    if current.is_dir() {
        current
    } else {
        out_dir.to_path_buf()
    }
}

/// How much of a checkpoint a directory holds.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Presence {
    /// None of its files.
    Absent,
    /// Some of them: these are missing.
    Partial(Vec<&'static str>),
    Complete,
}

/// Looks for a checkpoint's files in `out_dir`.
pub fn presence(out_dir: &Path) -> Presence {
    let dir = checkpoint_dir(out_dir);
    let mut missing: Vec<&'static str> = CHECKPOINT_FILES
        .iter()
        .copied()
        .filter(|f| !dir.join(f).is_file())
        .collect();
    if !dir.join(JOURNAL_MANIFEST).is_file() && !dir.join("trajectory.tum").is_file() {
        missing.push("trajectory.tum");
    }
    match missing.len() {
        0 => Presence::Complete,
        n if n == CHECKPOINT_FILES.len() + 1 => Presence::Absent,
        _ => Presence::Partial(missing),
    }
}

/// A checkpoint read back.
#[derive(Clone, Debug)]
pub struct Checkpoint {
    /// The directory its files came from.
    pub dir: PathBuf,
    pub laser: LoadedMap,
    pub fused: LoadedMap,
    pub trajectory: CheckpointTrajectory,
    /// Both grids exactly (`maps.state`), when the generation has them and
    /// they were read whole; else the resume fills the grids from the
    /// pictures.
    pub maps_state: Option<MapsState>,
    /// The pose graph (`graph.state`), when the generation has one, it was
    /// read whole and it covers exactly the trajectory's poses.
    pub graph_state: Option<GraphState>,
    /// Why a state file there was not used, one line each (also logged as
    /// warnings).
    pub refused: Vec<String>,
}

/// A checkpoint's trajectory, read through once (never held whole).
#[derive(Clone, Debug, PartialEq)]
pub struct CheckpointTrajectory {
    pub poses: u64,
    pub last: Option<(Stamp, Pose2)>,
    pub source: TrajectorySource,
}

/// Where a checkpoint's trajectory lies.
#[derive(Clone, Debug, PartialEq)]
pub enum TrajectorySource {
    /// The first `mark` of this journal.
    Journal { path: PathBuf, mark: Mark },
    /// A whole TUM file (a last generation, or a directory from before
    /// journals) of which these whole lines are read.
    Tum { path: PathBuf, mark: Mark },
}

impl TrajectorySource {
    /// The file and how much of it is the trajectory.
    pub fn file(&self) -> (&Path, Mark) {
        match self {
            TrajectorySource::Journal { path, mark } | TrajectorySource::Tum { path, mark } => {
                (path, *mark)
            }
        }
    }
}

/// The trajectory of the current generation in `out_dir` (what a reader
/// sees: exactly that generation's poses), streamed into `each`.
pub fn for_each_pose(out_dir: &Path, each: impl FnMut(Stamp, Pose2)) -> anyhow::Result<u64> {
    let t = read_trajectory(&checkpoint_dir(out_dir), out_dir)?;
    let (path, mark) = t.source.file();
    Ok(journal::for_each(path, Some(mark.bytes), each)?.mark.poses)
}

/// The trajectory of the current generation in `out_dir`, whole: for
/// tests and tools.
pub fn read_poses(out_dir: &Path) -> anyhow::Result<Vec<(Stamp, Pose2)>> {
    let mut v = Vec::new();
    for_each_pose(out_dir, |t, p| v.push((t, p)))?;
    Ok(v)
}

/// The trajectory of the generation in `dir`: its journal's prefix where
/// it records one, else its `trajectory.tum`.
fn read_trajectory(dir: &Path, out_dir: &Path) -> anyhow::Result<CheckpointTrajectory> {
    let mut last = None;
    let source = match read_manifest(dir)? {
        Some(m) => {
            let path = out_dir.join(&m.journal);
            let r = journal::for_each(&path, Some(m.bytes), |t, p| last = Some((t, p)))?;
            let mark = Mark {
                poses: m.poses,
                bytes: m.bytes,
            };
            ensure!(
                r.mark == mark,
                "{}: {} poses in {} bytes where {} records {} in {}",
                path.display(),
                r.mark.poses,
                r.mark.bytes,
                dir.join(JOURNAL_MANIFEST).display(),
                m.poses,
                m.bytes
            );
            TrajectorySource::Journal { path, mark }
        }
        None => {
            let path = dir.join("trajectory.tum");
            let r = journal::for_each(&path, None, |t, p| last = Some((t, p)))?;
            TrajectorySource::Tum { path, mark: r.mark }
        }
    };
    let (_, mark) = source.file();
    Ok(CheckpointTrajectory {
        poses: mark.poses,
        last,
        source,
    })
}

/// Reads the checkpoint in `out_dir`; errors name the file.
pub fn read(out_dir: &Path) -> anyhow::Result<Checkpoint> {
    let dir = checkpoint_dir(out_dir);
    let laser = mapfile::read_ros_map(&dir.join("laser.yaml"))?;
    let fused = mapfile::read_ros_map(&dir.join("fused.yaml"))?;
    let trajectory = read_trajectory(&dir, out_dir)?;
    ensure!(
        (laser.meta.resolution_m - fused.meta.resolution_m).abs() <= 1e-9 * laser.meta.resolution_m,
        "{}: the laser and fused maps have different resolutions ({} m, {} m)",
        dir.display(),
        laser.meta.resolution_m,
        fused.meta.resolution_m
    );
    let mut refused = Vec::new();
    let mut refuse = |what: &str, e: anyhow::Error| {
        let line = format!("{what} not used ({e:#})");
        warn!("{line}");
        refused.push(line);
    };
    let p = dir.join(MAPS_STATE);
    let maps_state = match p.is_file().then(|| state_file::read_maps(&p)) {
        None => None,
        Some(Ok(m)) => Some(m),
        Some(Err(e)) => {
            refuse(
                "maps.state: the exact maps are lost, resuming from the PGM picture;",
                e,
            );
            None
        }
    };
    let p = dir.join(GRAPH_STATE);
    let graph_state = match p.is_file().then(|| state_file::read_graph(&p)) {
        None => None,
        Some(Ok(g)) if g.first_scan.checked_add(g.scans()) == Some(trajectory.poses) => Some(g),
        Some(Ok(g)) => {
            refuse(
                "graph.state: a new pose graph is started;",
                anyhow::anyhow!(
                    "it covers {} scans from pose {}, the trajectory has {} poses",
                    g.scans(),
                    g.first_scan,
                    trajectory.poses
                ),
            );
            None
        }
        Some(Err(e)) => {
            refuse("graph.state: a new pose graph is started;", e);
            None
        }
    };
    Ok(Checkpoint {
        dir,
        laser,
        fused,
        trajectory,
        maps_state,
        graph_state,
        refused,
    })
}

/// Writes a loaded map's classes into an empty grid: occupied at the upper
/// clamp, free at the lower one, unknown left at 0 (a PGM keeps only each
/// cell's class, so this is lossy). Returns (occupied, free).
pub fn fill_grid(grid: &mut OccupancyGrid, map: &LoadedMap) -> (usize, usize) {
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

/// Removes what a killed process left in `out_dir`: temp files and links
/// (ours by name, from another process) at the top and in the current
/// generation, and half-written generations. Returns what was removed;
/// anything else is left alone.
pub fn remove_stale(out_dir: &Path) -> Vec<PathBuf> {
    let mut removed = Vec::new();
    for dir in [
        out_dir.to_path_buf(),
        out_dir.join(GEN_DIR),
        out_dir.join(CURRENT),
    ] {
        let Ok(entries) = fs::read_dir(&dir) else {
            continue;
        };
        let me = std::process::id();
        for e in entries.flatten() {
            let name = e.file_name();
            let stale = name
                .to_str()
                .and_then(temp_file_pid)
                .is_some_and(|pid| pid != me);
            if !stale {
                continue;
            }
            let p = e.path();
            let gone = match e.file_type() {
                Ok(t) if t.is_dir() => fs::remove_dir_all(&p),
                Ok(_) => fs::remove_file(&p),
                Err(err) => Err(err),
            };
            match gone {
                Ok(()) => removed.push(p),
                Err(err) => {
                    tracing::warn!(file = %p.display(), error = %err, "cannot remove a stale temp file")
                }
            }
        }
    }
    removed
}

/// Whether an error from [`write`] was the disk (full, read-only, gone),
/// as opposed to a bug: for the log's wording.
pub fn is_io(e: &anyhow::Error) -> bool {
    e.chain().any(|c| c.downcast_ref::<io::Error>().is_some())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mapping::GridParams;

    fn scratch(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("fusemap-ckpt-{name}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&d);
        fs::create_dir_all(&d).expect("scratch");
        d
    }

    fn grid(occupied: &[(i32, i32)]) -> OccupancyGrid {
        let mut g = OccupancyGrid::new(&GridParams::default());
        for &(x, y) in occupied {
            g.add_units(CellIndex::new(x, y), 4000);
        }
        g.add_units(CellIndex::new(0, 0), -4000);
        g
    }

    #[test]
    fn a_map_written_read_and_filled_into_a_grid_is_the_same_map_cell_for_cell() {
        let d = scratch("fill");
        let mut g = grid(&[(-83, -82), (-83, 40), (12, -82), (12, 40), (0, 1)]);
        g.add_units(CellIndex::new(-7, 3), -4000);
        crate::io::mapfile::write_ros_map(&d, "m", &g).expect("write");
        let loaded = crate::io::mapfile::read_ros_map(&d.join("m.yaml")).expect("read");
        let mut back = OccupancyGrid::new(&GridParams::default());
        assert_eq!(fill_grid(&mut back, &loaded), (5, 2));
        assert_eq!(back.bounds(), g.bounds());
        let rect = g.bounds().expect("cells");
        for iy in rect.min.iy..=rect.max.iy {
            for ix in rect.min.ix..=rect.max.ix {
                let c = CellIndex::new(ix, iy);
                assert_eq!(back.occupancy(c), g.occupancy(c), "{c:?}");
            }
        }
        let _ = fs::remove_dir_all(&d);
    }

    #[test]
    fn generations_replace_each_other_and_two_are_kept() {
        let d = scratch("gens");
        let traj = [(Stamp(1_000), Pose2::new(0.1, 0.2, 0.3))];
        for k in 1..=4 {
            let l = grid(&[(k, 0)]);
            let w = write(&d, &held(&l, &traj, &[])).expect("write");
            assert_eq!(w.generation, k as u64);
        }
        assert_eq!(presence(&d), Presence::Complete);
        let c = read(&d).expect("read");
        assert_eq!(c.trajectory.poses, 1);
        // The latest generation's map: occupied at (4, 0).
        assert_eq!(
            c.laser.class_at(4.0 * 0.05 + 0.01, 0.01),
            Some(Occupancy::Occupied)
        );
        let gens: Vec<u64> = generations(&d.join(GEN_DIR)).iter().map(|g| g.0).collect();
        assert_eq!(gens, vec![3, 4]);
        // The top-level names read through `current`.
        let top = fs::read(d.join("laser.pgm")).expect("top");
        let cur = fs::read(d.join("gen/00000004/laser.pgm")).expect("gen");
        assert_eq!(top, cur);
        fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn a_failed_write_leaves_the_previous_generation_current() {
        let d = scratch("fail");
        let l = grid(&[(1, 1)]);
        let traj = [(Stamp(5), Pose2::IDENTITY)];
        let ok = held(&l, &traj, &[]);
        write(&d, &ok).expect("first");
        let before = fs::read(d.join("trajectory.tum")).expect("traj");
        // An extra with a name the directory does not know fails the
        // generation after the maps were written into it.
        let l2 = grid(&[(2, 2)]);
        let traj2 = [(Stamp(5), Pose2::IDENTITY), (Stamp(6), Pose2::IDENTITY)];
        let escape = [("../escape", b"x".to_vec())];
        let bad = held(&l2, &traj2, &escape);
        assert!(write(&d, &bad).is_err());
        assert_eq!(fs::read(d.join("trajectory.tum")).expect("traj"), before);
        let gens = generations(&d.join(GEN_DIR));
        assert_eq!(gens.len(), 1, "{gens:?}");
        let leftovers: Vec<_> = fs::read_dir(d.join(GEN_DIR))
            .expect("ls")
            .flatten()
            .map(|e| e.file_name())
            .collect();
        assert_eq!(leftovers.len(), 1, "{leftovers:?}");
        fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn a_directory_from_before_generations_reads_and_is_taken_over() {
        let d = scratch("old");
        let l = grid(&[(3, 3)]);
        mapfile::write_ros_map(&d, "laser", &l).expect("laser");
        mapfile::write_ros_map(&d, "fused", &l).expect("fused");
        tum::write(&d.join("trajectory.tum"), &[(Stamp(9), Pose2::IDENTITY)]).expect("tum");
        assert_eq!(presence(&d), Presence::Complete);
        assert_eq!(read(&d).expect("old layout").trajectory.poses, 1);
        let traj = [(Stamp(10), Pose2::IDENTITY), (Stamp(11), Pose2::IDENTITY)];
        write(&d, &held(&l, &traj, &[("summary.json", b"{}".to_vec())])).expect("write");
        assert!(fs::symlink_metadata(d.join("laser.pgm"))
            .expect("meta")
            .file_type()
            .is_symlink());
        assert_eq!(read(&d).expect("new layout").trajectory.poses, 2);
        assert_eq!(fs::read(d.join("summary.json")).expect("summary"), b"{}");
        fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn stale_temps_and_half_written_generations_are_removed() {
        let d = scratch("stale");
        let l = grid(&[(1, 1)]);
        let traj = [(Stamp(1), Pose2::IDENTITY)];
        write(
            &d,
            &Outputs {
                laser: &l,
                fused: None,
                trajectory: Trajectory::Poses(&traj),
                copies: &[],
                extras: &[],
                state: None,
            },
        )
        .expect("write");
        fs::create_dir_all(d.join("gen/00000002.99999999.0.tmp")).expect("half gen");
        fs::write(d.join("laser.pgm.99999999.1.tmp"), b"x").expect("temp");
        fs::write(d.join("notes.tmp"), b"x").expect("other");
        let mut removed = remove_stale(&d);
        removed.sort();
        assert_eq!(
            removed,
            vec![
                d.join("gen/00000002.99999999.0.tmp"),
                d.join("laser.pgm.99999999.1.tmp"),
            ]
        );
        assert!(d.join("notes.tmp").exists());
        assert_eq!(
            presence(&d),
            Presence::Partial(vec!["fused.yaml", "fused.pgm"])
        );
        fs::remove_dir_all(&d).ok();
    }

    fn journal_poses(n: usize, from: usize) -> Vec<(Stamp, Pose2)> {
        (from..from + n)
            .map(|i| {
                (
                    Stamp(i as i64 * 1_000_000),
                    Pose2::new(0.01 * i as f64, 0.0, 0.0),
                )
            })
            .collect()
    }

    /// A generation of `l` as both maps and `traj` held whole, with
    /// `extras`.
    fn held<'a>(
        l: &'a OccupancyGrid,
        traj: &'a [(Stamp, Pose2)],
        extras: &'a [(&'a str, Vec<u8>)],
    ) -> Outputs<'a> {
        Outputs {
            laser: l,
            fused: Some(l),
            trajectory: Trajectory::Poses(traj),
            copies: &[],
            extras,
            state: None,
        }
    }

    /// What a generation needs besides the journal: a scratch output
    /// directory, a one-cell map and an empty path trace.
    struct Gens {
        d: PathBuf,
        l: OccupancyGrid,
        trace: PathTrace,
    }

    impl Gens {
        fn new(name: &str) -> Gens {
            Gens {
                d: scratch(name),
                l: grid(&[(1, 1)]),
                trace: PathTrace::new(0.05),
            }
        }

        /// One generation with what `j` has synced; `last`: the run's last.
        fn write(&self, j: &journal::JournalWriter, last: bool) -> anyhow::Result<Written> {
            write(&self.d, &journal_outputs(&self.l, j, &self.trace, last))
        }
    }

    /// A new journal in `d` holding `n` synced poses from stamp 0, and its
    /// path.
    fn synced_journal(d: &Path, n: usize) -> (PathBuf, journal::JournalWriter) {
        let path = new_journal_path(d);
        let mut j = journal::JournalWriter::create(&path).expect("journal");
        j.append(&journal_poses(n, 0));
        j.sync().expect("sync");
        (path, j)
    }

    fn journal_outputs<'a>(
        l: &'a OccupancyGrid,
        j: &'a journal::JournalWriter,
        trace: &'a PathTrace,
        whole: bool,
    ) -> Outputs<'a> {
        Outputs {
            laser: l,
            fused: Some(l),
            trajectory: Trajectory::Journal(JournalOutputs {
                path: j.path(),
                mark: j.synced(),
                trace,
                whole,
                corrections: None,
            }),
            extras: &[],
            copies: &[],
            state: None,
        }
    }

    #[test]
    fn a_generation_shows_exactly_its_own_poses_however_far_the_journal_grew() {
        let g = Gens::new("journal-gens");
        let d = g.d.clone();
        let (_, mut j) = synced_journal(&d, 5);
        g.write(&j, false).expect("gen 1");
        // The checkpoint has no trajectory.tum of its own, only its mark.
        assert!(!d.join("current/trajectory.tum").exists());
        assert_eq!(presence(&d), Presence::Complete);
        // More poses land in the journal (synced, even), no new generation.
        j.append(&journal_poses(7, 5));
        j.sync().expect("sync");
        let seen = read_poses(&d).expect("read");
        assert_eq!(seen.len(), 5, "generation 1's poses only");
        assert_eq!(seen[4].0, Stamp(4_000_000));
        let c = read(&d).expect("checkpoint");
        assert_eq!(c.trajectory.poses, 5);
        assert_eq!(c.trajectory.last.map(|l| l.0), Some(Stamp(4_000_000)));
        // The next generation: all twelve. The last one writes them out.
        g.write(&j, false).expect("gen 2");
        assert_eq!(read_poses(&d).expect("read").len(), 12);
        j.append(&journal_poses(3, 12));
        g.write(&j, true).expect("gen 3");
        let tum = tum::read(&d.join("trajectory.tum")).expect("trajectory.tum");
        assert_eq!(tum.len(), 12, "the synced poses, not the 3 buffered");
        assert_eq!(tum, read_poses(&d).expect("read"));
        fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn a_torn_journal_line_after_a_kill_is_skipped_and_resume_cuts_it_off() {
        use std::io::Write as _;
        let g = Gens::new("journal-torn");
        let d = g.d.clone();
        let (path, mut j) = synced_journal(&d, 4);
        g.write(&j, false).expect("gen 1");
        j.append(&journal_poses(2, 4));
        j.sync().expect("sync");
        drop(j);
        // Killed in the middle of an append.
        let mut f = fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .expect("open");
        f.write_all(b"0.000006 0.06").expect("torn");
        drop(f);
        let whole = journal::for_each(&path, None, |_, _| {}).expect("read");
        assert!(whole.torn);
        assert_eq!(whole.mark.poses, 6, "the torn line is skipped");
        let c = read(&d).expect("checkpoint");
        assert_eq!(c.trajectory.poses, 4);
        let TrajectorySource::Journal { path: p, mark } = &c.trajectory.source else {
            panic!("a journal: {:?}", c.trajectory.source);
        };
        let mut j = journal::JournalWriter::resume(p, *mark).expect("resume");
        j.append(&journal_poses(1, 100));
        j.sync().expect("sync");
        let all = journal::read_all(p, None).expect("read");
        assert_eq!(all.len(), 5);
        assert_eq!(all[4].0, Stamp(100_000_000));
        fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn journals_no_kept_generation_refers_to_are_removed() {
        let g = Gens::new("journal-prune");
        let d = g.d.clone();
        let (first, j) = synced_journal(&d, 2);
        g.write(&j, true).expect("run 1");
        // A new run: a new journal, named for its first generation.
        let (second, k) = synced_journal(&d, 3);
        assert_ne!(first, second);
        g.write(&k, false).expect("run 2, gen 1");
        assert!(
            first.exists(),
            "the kept previous generation still refers to it"
        );
        g.write(&k, false).expect("run 2, gen 2");
        assert!(!first.exists(), "no kept generation refers to it");
        assert_eq!(read_poses(&d).expect("read").len(), 3);
        fs::remove_dir_all(&d).ok();
    }
}
