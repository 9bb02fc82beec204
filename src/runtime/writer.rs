//! The writer thread: every file the daemon writes while it runs.
//!
//! Owns a mirror of both maps and of the trajectory, brought up to date from
//! the [`Changes`] the mapping loop hands over (copies of the tiles written
//! since the last hand-over, never the whole grid), and the writing of
//! checkpoints and of the final generation through
//! [`crate::io::checkpoint`]. The mapping and control loops never touch the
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
use crate::hal::sample::{Pose2, Stamp};
use crate::io::checkpoint::{self, Outputs, Written};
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
    /// Apply these changes and write the last generation.
    Final(LastGeneration),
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
}

/// The mapping loop's end of the writer.
#[derive(Clone)]
pub struct WriterHandle {
    tx: Sender<Job>,
    pub counters: Arc<WriterCounters>,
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

    /// Hands over the last generation if the inbox has room now; gives it
    /// back otherwise (simulated time: the caller lets time pass and
    /// tries again).
    pub fn try_finish(&self, last: LastGeneration) -> Result<(), LastGeneration> {
        match self.tx.try_send(Job::Final(last)) {
            Ok(()) | Err(TrySendError::Disconnected(_)) => Ok(()),
            Err(TrySendError::Full(Job::Final(l))) => Err(l),
            Err(TrySendError::Full(Job::Checkpoint(_))) => Ok(()),
        }
    }
}

/// The last changes of a run and the files that go with them (the
/// summary, the true trajectory in simulation).
pub struct LastGeneration {
    pub changes: Changes,
    /// With loop closure: both maps redrawn at the optimised poses and the
    /// optimised trajectory, written instead of the mirror.
    pub closed: Option<Box<ClosedOutputs>>,
    pub extras: Vec<(&'static str, Vec<u8>)>,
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
    ) -> anyhow::Result<Writer> {
        let (tx, rx) = bounded::<Job>(1);
        let counters = Arc::new(WriterCounters::default());
        let c = counters.clone();
        let grid = grid.clone();
        let thread = thread::Builder::new()
            .name("fusemap-writer".into())
            .spawn(move || {
                serve(
                    rx,
                    &out_dir,
                    &grid,
                    with_fused,
                    &|d: &Path, o: &Outputs<'_>| write(d, o, clock.as_ref()),
                    &c,
                )
            })
            .context("starting the writer thread")?;
        Ok(Writer {
            handle: WriterHandle { tx, counters },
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

struct Mirror {
    laser: OccupancyGrid,
    fused: OccupancyGrid,
    trajectory: Vec<(Stamp, Pose2)>,
}

impl Mirror {
    fn apply(&mut self, c: &Changes) {
        self.laser.apply(&c.laser);
        self.fused.apply(&c.fused);
        self.trajectory.extend_from_slice(&c.poses);
    }
}

fn serve(
    rx: Receiver<Job>,
    out_dir: &Path,
    grid: &GridParams,
    with_fused: bool,
    write: &dyn Fn(&Path, &Outputs<'_>) -> anyhow::Result<Written>,
    counters: &WriterCounters,
) -> anyhow::Result<Option<Written>> {
    let mut m = Mirror {
        laser: OccupancyGrid::new(grid),
        fused: OccupancyGrid::new(grid),
        trajectory: Vec::new(),
    };
    for job in rx.iter() {
        counters.busy.store(true, Ordering::Release);
        match job {
            Job::Checkpoint(c) => {
                m.apply(&c);
                let o = Outputs {
                    laser: &m.laser,
                    fused: with_fused.then_some(&m.fused),
                    trajectory: &m.trajectory,
                    extras: &[],
                };
                match write(out_dir, &o) {
                    Ok(w) => {
                        counters.checkpoints_written.fetch_add(1, Ordering::Relaxed);
                        info!(
                            generation = w.generation,
                            files = w.files.len(),
                            "checkpoint written"
                        );
                    }
                    Err(e) => {
                        counters.checkpoints_failed.fetch_add(1, Ordering::Relaxed);
                        warn!(error = %format!("{e:#}"), "checkpoint failed; the previous one is intact");
                    }
                }
            }
            Job::Final(last) => {
                m.apply(&last.changes);
                let o = match &last.closed {
                    Some(c) => Outputs {
                        laser: &c.laser,
                        fused: with_fused.then_some(&c.fused),
                        trajectory: &c.trajectory,
                        extras: &last.extras,
                    },
                    None => Outputs {
                        laser: &m.laser,
                        fused: with_fused.then_some(&m.fused),
                        trajectory: &m.trajectory,
                        extras: &last.extras,
                    },
                };
                let w = write(out_dir, &o)
                    .with_context(|| format!("writing the maps to {}", out_dir.display()));
                counters.busy.store(false, Ordering::Release);
                return w.map(Some);
            }
        }
        counters.busy.store(false, Ordering::Release);
    }
    Ok(None)
}
