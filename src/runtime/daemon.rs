//! The robot: `fusemapd run --config FILE`.
//!
//! Owns what is particular to running on the robot's computer: the serial
//! ports named by the config, the monotonic clock, systemd notifications,
//! and the signals that stop it. Everything else (threads, loops,
//! checkpoints, the shutdown order) is the shared [`House`], run on real
//! threads.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use super::devices::Links;
use super::house::{House, Spec, StopFlag, Unobserved};
use super::summary::RunSummary;
use super::writer::disk_writer;
use crate::config::Config;
use crate::hal::clock::{Clock, MonotonicClock};

/// Where the daemon's devices are and where its files go.
#[derive(Clone, Debug)]
pub struct RunOptions {
    pub base_path: PathBuf,
    pub laser_path: PathBuf,
    pub out_dir: PathBuf,
    /// Stop after this long (tests); `None` runs until a signal.
    pub duration: Option<Duration>,
    /// Send systemd notifications (READY, WATCHDOG, STATUS, STOPPING).
    pub notify: bool,
    /// Continue the checkpoint in `out_dir`, if there is one: keep its maps
    /// and trajectory and find the robot in the laser map again.
    pub resume: bool,
    /// The recording and the live view (off by default).
    pub record: crate::record::RecordOptions,
}

/// Runs the daemon until `stop` is set (or the duration passes).
pub fn run(cfg: &Config, opts: &RunOptions, stop: StopFlag) -> anyhow::Result<RunSummary> {
    let clock: Arc<dyn Clock> = Arc::new(MonotonicClock::new());
    let spec = Spec {
        out_dir: opts.out_dir.clone(),
        resume: opts.resume,
        notify: opts.notify,
        duration: opts.duration,
        stop,
        links: Links::Serial {
            base: opts.base_path.clone(),
            laser: opts.laser_path.clone(),
        },
        io_tasks: Vec::new(),
        write: disk_writer(),
        progress: false,
        record: opts.record.clone(),
        end_when_explored: false,
    };
    let done = House::build(cfg, spec, clock)?.run_threads(Unobserved)?;
    tracing::info!(
        files = done.written.files.len(),
        dir = %opts.out_dir.display(),
        "maps written"
    );
    Ok(done.summary)
}
