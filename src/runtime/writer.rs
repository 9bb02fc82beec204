//! The writer thread: every file the daemon writes while it runs.
//!
//! Owns a mirror of both maps, brought up to date from the [`Changes`] the
//! mapping loop hands over (copies of the tiles written since the last
//! hand-over, never the whole grid), the run's trajectory journal (the
//! hand-over's poses appended to it and fsynced at each checkpoint, never
//! held: [`crate::io::journal`], docs/outputs.md) with the path's trace for
//! `map.png`, with loop closure a mirror of the pose graph (folded from
//! the [`crate::loops::GraphDelta`]s, which share the back end's scans),
//! and the writing of checkpoints and of the final generation
//! through [`crate::io::checkpoint`], each recording the journal's prefix
//! it belongs to and holding the state to resume from (`maps.state`,
//! `graph.state`: [`crate::io::state`]). The mapping and control loops never touch the
//! disk: a slow SD card slows this thread only. The inbox holds at most one
//! hand-over; while it is taken, the mapping loop leaves its changes in the
//! grids (their change lists grow, nothing is copied) and offers them again
//! on a later tick, so memory stays bounded however slow the disk.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread;

use anyhow::Context;
use crossbeam_channel::{bounded, Receiver, Sender, TrySendError};
use tracing::{info, warn};

use crate::hal::clock::Clock;
use crate::hal::sample::Pose2;
use crate::io::checkpoint::{
    self, Correct, JournalOutputs, Outputs, StateOutputs, Trajectory, TrajectorySource, Written,
};
use crate::io::journal::{self, JournalWriter};
use crate::io::mapimage::PathTrace;
use crate::loops::front::Corrections;
use crate::loops::GraphState;
use crate::mapping::{GridParams, OccupancyGrid};
use crate::pipeline::{Changes, ClosedOutputs};

/// Writes one generation of files; [`checkpoint::write`] on the robot,
/// something slower or failing in tests. The clock is the run's (in
/// simulation, simulated time as the loops last saw it).
pub type WriteFn = dyn Fn(&Path, &Outputs<'_>, &dyn Clock) -> anyhow::Result<Written> + Send + Sync;

/// The default: [`checkpoint::write`].
pub fn disk_writer() -> Arc<WriteFn> {
    Arc::new(|dir: &Path, o: &Outputs<'_>, _: &dyn Clock| checkpoint::write(dir, o))
}

/// What the writer is asked to do.
enum Job {
    /// Apply these changes and write a checkpoint.
    Checkpoint(Changes),
    /// Apply these changes and sync the journal, writing no generation
    /// (the end of a run, before the journal is read back).
    Flush(Changes),
    /// Apply these changes and write the last generation.
    Final(Box<LastGeneration>),
}

/// Counts shared with the loops and the summary.
#[derive(Debug, Default)]
pub struct WriterCounters {
    pub checkpoints_written: AtomicU64,
    pub checkpoints_failed: AtomicU64,
    /// Checkpoints merged into the next one: the writer was still busy
    /// when the next came due.
    pub checkpoints_merged: AtomicU64,
    /// Set while a job is being written.
    pub busy: AtomicBool,
    /// Flush jobs done (whether or not the journal could be synced).
    pub flushes: AtomicU64,
}

/// The mapping loop's end of the writer.
#[derive(Clone)]
pub struct WriterHandle {
    tx: Sender<Job>,
    pub counters: Arc<WriterCounters>,
    journal: Arc<PathBuf>,
}

impl WriterHandle {
    /// Hands over a checkpoint's changes when the writer can take them;
    /// otherwise gives them back untaken (`take` is not called).
    pub fn offer_checkpoint(&self, take: impl FnOnce() -> Changes) -> bool {
        if !self.tx.is_empty() {
            return false;
        }
        match self.tx.try_send(Job::Checkpoint(take())) {
            Ok(()) => true,
            // Full cannot happen (one sender, checked empty); a writer
            // that is gone has nothing to write to.
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => false,
        }
    }

    /// Hands over the run's last changes to be appended to the journal and
    /// synced if the inbox has room now; gives them back otherwise. Done
    /// when [`WriterCounters::flushes`] goes up.
    pub fn try_flush(&self, changes: Changes) -> Result<(), Changes> {
        match self.tx.try_send(Job::Flush(changes)) {
            Ok(()) | Err(TrySendError::Disconnected(_)) => Ok(()),
            Err(TrySendError::Full(Job::Flush(c))) => Err(c),
            Err(TrySendError::Full(_)) => Ok(()),
        }
    }

    /// The run's trajectory journal.
    pub fn journal_path(&self) -> &Path {
        &self.journal
    }

    /// Hands over the last generation if the inbox has room now; gives it
    /// back otherwise (simulated time: the caller lets time pass and
    /// tries again).
    pub fn try_finish(&self, last: LastGeneration) -> Result<(), Box<LastGeneration>> {
        match self.tx.try_send(Job::Final(Box::new(last))) {
            Ok(()) | Err(TrySendError::Disconnected(_)) => Ok(()),
            Err(TrySendError::Full(Job::Final(l))) => Err(l),
            Err(TrySendError::Full(Job::Checkpoint(_) | Job::Flush(_))) => Ok(()),
        }
    }
}

/// The last changes of a run and the files that go with them (the
/// summary, the true trajectory in simulation).
pub struct LastGeneration {
    pub changes: Changes,
    /// With loop closure: both maps redrawn at the optimised poses and the
    /// corrections to the journal's poses, written instead of the mirror.
    pub closed: Option<Box<ClosedOutputs>>,
    /// With loop closure but no redrawn maps: the latest solution's
    /// corrections (trajectory.tum optimised, trajectory-online.tum the
    /// journal's own).
    pub corrections: Option<Box<Corrections>>,
    pub extras: Vec<(&'static str, Vec<u8>)>,
    /// Files streamed into the generation (the simulator's truth).
    pub copies: Vec<(&'static str, PathBuf)>,
}

/// Where the run's trajectory journal starts.
#[derive(Clone, Debug)]
pub enum JournalStart {
    /// A new run: a new journal.
    New,
    /// A resumed run: the checkpoint's trajectory, continued (its journal
    /// cut back to the checkpoint's prefix, or a new journal seeded with
    /// its `trajectory.tum`).
    Continue(TrajectorySource),
}

/// The writer thread.
pub struct Writer {
    handle: WriterHandle,
    thread: thread::JoinHandle<anyhow::Result<Option<Written>>>,
}

impl Writer {
    /// Starts the thread, writing into `out_dir` with `write`. The mirror
    /// grids are made with the maps' parameters.
    pub fn start(
        out_dir: PathBuf,
        grid: &GridParams,
        with_fused: bool,
        write: Arc<WriteFn>,
        clock: Arc<dyn Clock>,
        start: JournalStart,
    ) -> anyhow::Result<Writer> {
        let (tx, rx) = bounded::<Job>(1);
        let counters = Arc::new(WriterCounters::default());
        let journal = open_journal(&out_dir, &start)?;
        let journal_path = Arc::new(journal.path().to_path_buf());
        let c = counters.clone();
        let grid = grid.clone();
        let thread = thread::Builder::new()
            .name("fusemap-writer".into())
            .spawn(move || {
                serve(
                    rx,
                    &out_dir,
                    &grid,
                    journal,
                    with_fused,
                    &|d: &Path, o: &Outputs<'_>| write(d, o, clock.as_ref()),
                    &c,
                )
            })
            .context("starting the writer thread")?;
        Ok(Writer {
            handle: WriterHandle {
                tx,
                counters,
                journal: journal_path,
            },
            thread,
        })
    }

    pub fn handle(&self) -> WriterHandle {
        self.handle.clone()
    }

    /// True once the thread has ended (after the final job).
    pub fn is_finished(&self) -> bool {
        self.thread.is_finished()
    }

    /// Waits for the thread; the final generation, if one was asked for.
    pub fn join(self) -> anyhow::Result<Option<Written>> {
        drop(self.handle);
        self.thread
            .join()
            .map_err(|_| anyhow::anyhow!("the writer thread panicked"))?
    }
}

/// Opens the run's journal in `out_dir`.
fn open_journal(out_dir: &Path, start: &JournalStart) -> anyhow::Result<JournalWriter> {
    let fresh = || {
        let p = checkpoint::new_journal_path(out_dir);
        JournalWriter::create(&p)
            .with_context(|| format!("creating the trajectory journal {}", p.display()))
    };
    match start {
        JournalStart::New => fresh(),
        JournalStart::Continue(TrajectorySource::Journal { path, mark }) => {
            JournalWriter::resume(path, *mark)
        }
        JournalStart::Continue(TrajectorySource::Tum { path, mark }) => {
            // A checkpoint from before journals (or a last generation's
            // own copy): its poses start the new journal.
            let mut j = fresh()?;
            let mut batch = Vec::with_capacity(1024);
            journal::for_each(path, Some(mark.bytes), |t, p| {
                batch.push((t, p));
                if batch.len() == batch.capacity() {
                    j.append(&batch);
                    batch.clear();
                }
            })?;
            j.append(&batch);
            j.sync()
                .with_context(|| format!("writing {}", j.path().display()))?;
            Ok(j)
        }
    }
}

struct Mirror {
    laser: OccupancyGrid,
    fused: OccupancyGrid,
    /// The pose graph, once the mapping loop hands one over.
    graph: Option<GraphState>,
    journal: JournalWriter,
    trace: PathTrace,
}

impl Mirror {
    /// Applies the maps' changes and appends the poses to the journal
    /// (buffered); then syncs the journal.
    fn apply(&mut self, c: &Changes) -> std::io::Result<()> {
        self.laser.apply(&c.laser);
        self.fused.apply(&c.fused);
        if let Some(d) = &c.graph {
            self.graph.get_or_insert_with(GraphState::default).apply(d);
        }
        self.journal.append(&c.poses);
        for (_, p) in &c.poses {
            self.trace.add(p);
        }
        self.journal.sync()?;
        Ok(())
    }

    fn outputs<'a>(
        &'a self,
        maps: Option<&'a ClosedOutputs>,
        with_fused: bool,
        whole: bool,
        corrections: Option<Correct<'a>>,
        extras: &'a [(&'a str, Vec<u8>)],
        copies: &'a [(&'a str, PathBuf)],
    ) -> Outputs<'a> {
        let (laser, fused) = match maps {
            Some(c) => (&c.laser, &c.fused),
            None => (&self.laser, &self.fused),
        };
        Outputs {
            laser,
            fused: with_fused.then_some(fused),
            trajectory: Trajectory::Journal(JournalOutputs {
                path: self.journal.path(),
                mark: self.journal.synced(),
                trace: &self.trace,
                whole,
                corrections,
            }),
            extras,
            copies,
            state: Some(StateOutputs {
                laser: &self.laser,
                fused: &self.fused,
                graph: self.graph.as_ref(),
            }),
        }
    }
}

fn serve(
    rx: Receiver<Job>,
    out_dir: &Path,
    grid: &GridParams,
    journal: JournalWriter,
    with_fused: bool,
    write: &dyn Fn(&Path, &Outputs<'_>) -> anyhow::Result<Written>,
    counters: &WriterCounters,
) -> anyhow::Result<Option<Written>> {
    let mut m = Mirror {
        laser: OccupancyGrid::new(grid),
        fused: OccupancyGrid::new(grid),
        graph: None,
        journal,
        trace: PathTrace::new(grid.cell_size_m),
    };
    for job in rx.iter() {
        counters.busy.store(true, Ordering::Release);
        match job {
            Job::Checkpoint(c) => {
                // A journal that cannot be synced keeps its poses buffered
                // for the next checkpoint; this one records what is durable.
                if let Err(e) = m.apply(&c) {
                    warn!(error = %e, journal = %m.journal.path().display(), "the trajectory journal could not be written; retried at the next checkpoint");
                }
                let o = m.outputs(None, with_fused, false, None, &[], &[]);
                match write(out_dir, &o) {
                    Ok(w) => {
                        counters.checkpoints_written.fetch_add(1, Ordering::Relaxed);
                        info!(
                            generation = w.generation,
                            files = w.files.len(),
                            state_bytes = w.state_bytes,
                            state_ms = w.state_time.as_secs_f64() * 1e3,
                            "checkpoint written"
                        );
                    }
                    Err(e) => {
                        counters.checkpoints_failed.fetch_add(1, Ordering::Relaxed);
                        warn!(error = %format!("{e:#}"), "checkpoint failed; the previous one is intact");
                    }
                }
            }
            Job::Flush(c) => {
                if let Err(e) = m.apply(&c) {
                    warn!(error = %e, journal = %m.journal.path().display(), "the trajectory journal could not be written");
                }
                counters.flushes.fetch_add(1, Ordering::Release);
            }
            Job::Final(last) => {
                let synced = m
                    .apply(&last.changes)
                    .with_context(|| format!("writing the journal {}", m.journal.path().display()));
                let corrections = last
                    .closed
                    .as_ref()
                    .map(|c| &c.corrections)
                    .or(last.corrections.as_deref());
                let apply = corrections.map(|c| move |j: u64, p: &Pose2| c.apply(j, p));
                let apply_ref = apply.as_ref().map(|f| f as Correct<'_>);
                let o = m.outputs(
                    last.closed.as_deref(),
                    with_fused,
                    true,
                    apply_ref,
                    &last.extras,
                    &last.copies,
                );
                let w = synced.and_then(|()| {
                    write(out_dir, &o)
                        .with_context(|| format!("writing the maps to {}", out_dir.display()))
                });
                counters.busy.store(false, Ordering::Release);
                return w.map(Some);
            }
        }
        counters.busy.store(false, Ordering::Release);
    }
    Ok(None)
}
