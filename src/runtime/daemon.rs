//! The daemon on real threads: what `fusemapd run` (and the end-to-end
//! simulation over pseudo-terminals) runs.
//!
//! Owns the process's shape: an I/O thread with a current-thread tokio
//! runtime running both drivers; a router thread fanning their events out;
//! the mapping and control loops on their own std threads at fixed rates
//! (late loops skip ticks, never burst); checkpoints at the configured
//! interval; the systemd notifications; and the shutdown order (stop the
//! robot first, then the drivers' stop sequences, then the final maps).
//! It never decides what a tick does: that is in [`super::workers`].

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread;
use std::time::{Duration, Instant};

use anyhow::Context;
use crossbeam_channel::{bounded, select, Receiver};
use tracing::{error, info, warn};

use super::health::{Beat, Health};
use super::hub::{from_base, from_laser, Device, Router};
use super::notify::Notifier;
use super::stats::Schedule;
use super::summary::{write_summary, RunSummary};
use super::workers::{ControlWorker, MappingWorker, PoseEstimate};
use crate::config::Config;
use crate::control::Controller;
use crate::hal::clock::{Clock, MonotonicClock};
use crate::hal::driver::{self, DriverCounters};
use crate::hal::latest::latest;
use crate::hal::sample::{Stamp, VelocityCommand};
use crate::hal::transport::open_serial;
use crate::hal::{lms2xx, rflex};
use crate::pipeline::{checkpoint_presence, CheckpointPresence, Pipeline, RelocaliseConfig};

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
}

/// A shared "please stop" flag, set by signals or by the caller.
#[derive(Clone, Debug, Default)]
pub struct StopFlag(Arc<AtomicBool>);

impl StopFlag {
    pub fn new() -> StopFlag {
        StopFlag::default()
    }

    /// Wraps a flag someone else sets (e.g. a signal handler's).
    pub fn from_shared(flag: Arc<AtomicBool>) -> StopFlag {
        StopFlag(flag)
    }

    pub fn request(&self) {
        self.0.store(true, Ordering::Release);
    }

    pub fn requested(&self) -> bool {
        self.0.load(Ordering::Acquire)
    }
}

fn sleep_until(clock: &dyn Clock, t_ns: i64, stop: &StopFlag) {
    loop {
        let now = clock.now().0;
        if now >= t_ns || stop.requested() {
            return;
        }
        let left = Duration::from_nanos((t_ns - now) as u64);
        thread::sleep(left.min(Duration::from_millis(20)));
    }
}

/// Runs the daemon until `stop` is set (or the duration passes).
pub fn run(cfg: &Config, opts: &RunOptions, stop: StopFlag) -> anyhow::Result<RunSummary> {
    let clock: Arc<dyn Clock> = Arc::new(MonotonicClock::new());
    let started = Instant::now();
    std::fs::create_dir_all(&opts.out_dir)
        .with_context(|| format!("creating the output directory {}", opts.out_dir.display()))?;
    let notifier = Arc::new(if opts.notify {
        Notifier::from_env()
    } else {
        Notifier::new(None)
    });
    notifier.status("starting: opening the base and the laser");
    for p in remove_stale_temp_files(&opts.out_dir) {
        info!(file = %p.display(), "removed a temp file left by an earlier run");
    }

    let health = Arc::new(Health::new(clock.now()));
    let (router, outputs) = Router::new(256);
    let flags = router.flags.clone();
    let router_counters = router.counters.clone();
    let (cmd_tx, cmd_rx) = latest::<VelocityCommand>();
    let (pose_tx, pose_rx) = latest::<PoseEstimate>();
    let (shutdown_tx, shutdown_rx) = tokio::sync::watch::channel(false);

    // I/O thread: both drivers on one current-thread runtime.
    let (base_ev_tx, base_ev_rx) = bounded::<rflex::Event>(1024);
    let (laser_ev_tx, laser_ev_rx) = bounded::<lms2xx::Event>(256);
    let base_counters = Arc::new(DriverCounters::default());
    let laser_counters = Arc::new(DriverCounters::default());
    let base_io = rflex::DriverIo {
        events: base_ev_tx,
        commands: Some(cmd_rx),
        shutdown: shutdown_rx.clone(),
        clock: clock.clone(),
        counters: base_counters.clone(),
    };
    let laser_io = lms2xx::DriverIo {
        events: laser_ev_tx,
        commands: None,
        shutdown: shutdown_rx,
        clock: clock.clone(),
        counters: laser_counters.clone(),
    };
    let base_cfg = cfg.base.clone();
    let laser_cfg = laser_driver_config(cfg);
    let base_path = opts.base_path.to_string_lossy().to_string();
    let laser_path = opts.laser_path.to_string_lossy().to_string();
    let io_health = health.clone();
    let io_clock = clock.clone();
    let io_stop = stop.clone();
    let io_thread = thread::Builder::new()
        .name("fusemap-io".into())
        .spawn(move || -> anyhow::Result<()> {
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .context("starting the I/O runtime")?;
            rt.block_on(async move {
                let bp = base_path.clone();
                let base = tokio::spawn(driver::run(
                    move || {
                        let p = bp.clone();
                        async move { open_serial(&p, rflex::BAUD) }
                    },
                    base_cfg,
                    base_io,
                ));
                let lp = laser_path.clone();
                let laser = tokio::spawn(driver::run(
                    move || {
                        let p = lp.clone();
                        async move { open_serial(&p, 9600) }
                    },
                    laser_cfg,
                    laser_io,
                ));
                let beat = tokio::spawn(async move {
                    let mut t = tokio::time::interval(Duration::from_millis(100));
                    loop {
                        t.tick().await;
                        io_health.beat(Beat::Io, io_clock.now());
                        if io_stop.requested() {
                            break;
                        }
                    }
                });
                let (b, l) = tokio::join!(base, laser);
                beat.abort();
                match b {
                    Ok(Ok(s)) => info!(reconnects = s.reconnects, "base driver stopped"),
                    Ok(Err(e)) => error!(error = %e, "base driver failed"),
                    Err(e) => error!(error = %e, "base driver panicked"),
                }
                match l {
                    Ok(Ok(s)) => info!(clean = s.stopped_cleanly, "laser driver stopped"),
                    Ok(Err(e)) => error!(error = %e, "laser driver failed"),
                    Err(e) => error!(error = %e, "laser driver panicked"),
                }
            });
            Ok(())
        })
        .context("starting the I/O thread")?;

    // Router thread: blocks on both drivers' channels, never on a loop.
    let router_stop = stop.clone();
    let router_thread = thread::Builder::new()
        .name("fusemap-router".into())
        .spawn(move || route_forever(router, base_ev_rx, laser_ev_rx, router_stop))
        .context("starting the router thread")?;

    // Mapping thread.
    let mut pipeline = Pipeline::new(cfg.pipeline_config());
    match (opts.resume, checkpoint_presence(&opts.out_dir)) {
        (true, CheckpointPresence::Complete) => {
            // A checkpoint that does not load stops the start: mapping on
            // from nothing would overwrite it at the first checkpoint.
            let r = pipeline
                .resume_from(&opts.out_dir, &RelocaliseConfig::default())
                .with_context(|| {
                    format!(
                        "resuming from the checkpoint in {} (move it away to start a new map)",
                        opts.out_dir.display()
                    )
                })?;
            info!(
                poses = r.poses,
                laser_occupied = r.laser_cells.0,
                laser_free = r.laser_cells.1,
                fused_occupied = r.fused_cells.0,
                "resumed from the checkpoint; relocalising on the first scans"
            );
            notifier.status(&format!(
                "starting: resumed {} poses from {}; opening the base and the laser",
                r.poses,
                opts.out_dir.display()
            ));
        }
        (true, CheckpointPresence::Absent) => {
            info!(dir = %opts.out_dir.display(), "no checkpoint to resume: starting a new map");
        }
        (true, CheckpointPresence::Partial(missing)) => {
            // Only a run killed during its very first checkpoint leaves this.
            warn!(
                dir = %opts.out_dir.display(),
                missing = missing.join(", "),
                "incomplete checkpoint: starting a new map"
            );
        }
        (false, CheckpointPresence::Absent) => {}
        (false, _) => warn!(
            dir = %opts.out_dir.display(),
            "the output directory holds a checkpoint; this run replaces it (--resume continues it)"
        ),
    }
    let mut mapping = MappingWorker::new(
        pipeline,
        outputs.map,
        pose_tx,
        health.clone(),
        cfg.mapping_period,
    );
    let map_clock = clock.clone();
    let map_stop = stop.clone();
    let out_dir = opts.out_dir.clone();
    let checkpoint = cfg.checkpoint_interval;
    let mapping_thread = thread::Builder::new()
        .name("fusemap-mapping".into())
        .spawn(move || {
            let mut sch = Schedule::new(mapping.period, map_clock.now().0);
            let mut next_checkpoint = map_clock.now().plus(checkpoint);
            while !map_stop.requested() {
                sleep_until(map_clock.as_ref(), sch.next_ns(), &map_stop);
                let now = map_clock.now();
                mapping.stats.skipped(sch.advance(now.0));
                mapping.tick(now);
                if now >= next_checkpoint {
                    next_checkpoint = now.plus(checkpoint);
                    match mapping.pipeline.write_outputs(&out_dir, true) {
                        Ok(files) => info!(files = files.len(), "checkpoint written"),
                        Err(e) => {
                            warn!(error = %e, "checkpoint failed; the previous one is intact")
                        }
                    }
                }
            }
            mapping.flush(map_clock.now());
            mapping
        })
        .context("starting the mapping thread")?;

    // Control thread.
    let controller = Controller::new(cfg.control.clone());
    let mut control = ControlWorker::new(
        controller,
        outputs.control,
        flags.clone(),
        health.clone(),
        cmd_tx.clone(),
        cfg.control_period,
    );
    let ctl_clock = clock.clone();
    let ctl_stop = stop.clone();
    let ctl_notifier = notifier.clone();
    let ctl_health = health.clone();
    let ctl_flags = flags.clone();
    let watchdog_limit = (cfg.control_period * 10).max(Duration::from_millis(500));
    let control_thread = thread::Builder::new()
        .name("fusemap-control".into())
        .spawn(move || {
            let mut sch = Schedule::new(control.period, ctl_clock.now().0);
            let mut ready_sent = false;
            let mut last_status = Stamp(i64::MIN);
            while !ctl_stop.requested() {
                sleep_until(ctl_clock.as_ref(), sch.next_ns(), &ctl_stop);
                if ctl_stop.requested() {
                    break;
                }
                let now = ctl_clock.now();
                control.stats.skipped(sch.advance(now.0));
                let out = control.tick(now);
                let both_up = ctl_flags.is_up(Device::Base) && ctl_flags.is_up(Device::Laser);
                if both_up && !ready_sent {
                    ready_sent = true;
                    ctl_notifier.ready();
                    info!("both devices initialised: mapping and driving");
                }
                // WATCHDOG=1 only while every loop keeps its deadline.
                if ready_sent && ctl_health.all_fresh(now, watchdog_limit) {
                    ctl_notifier.watchdog();
                }
                if now.since(last_status) >= Duration::from_secs(2) {
                    last_status = now;
                    ctl_notifier.status(&format!(
                        "base {}, laser {}, mode {:?}",
                        if ctl_flags.is_up(Device::Base) {
                            "up"
                        } else {
                            "DOWN"
                        },
                        if ctl_flags.is_up(Device::Laser) {
                            "up"
                        } else {
                            "DOWN"
                        },
                        out.mode
                    ));
                }
            }
            control
        })
        .context("starting the control thread")?;

    // Wait for a signal or the duration.
    while !stop.requested() {
        if opts.duration.is_some_and(|d| started.elapsed() >= d) {
            stop.request();
            break;
        }
        thread::sleep(Duration::from_millis(20));
    }
    info!("stopping: robot first, then devices, then maps");
    notifier.stopping();
    // 1. The robot: the control loop has stopped; command zero at once.
    cmd_tx.send(VelocityCommand::STOP);
    let control = control_thread
        .join()
        .map_err(|_| anyhow::anyhow!("control thread panicked"))?;
    cmd_tx.send(VelocityCommand::STOP);
    // 2. The drivers' stop sequences (stop + brake; laser output off).
    let _ = shutdown_tx.send(true);
    let _ = io_thread
        .join()
        .map_err(|_| anyhow::anyhow!("I/O thread panicked"))?;
    let _ = router_thread.join();
    // 3. The maps.
    let mapping = mapping_thread
        .join()
        .map_err(|_| anyhow::anyhow!("mapping thread panicked"))?;
    let files = mapping
        .pipeline
        .write_outputs(&opts.out_dir, true)
        .with_context(|| format!("writing the maps to {}", opts.out_dir.display()))?;
    let _ = pose_rx.take();
    let summary = RunSummary::collect(
        started.elapsed(),
        &mapping,
        &control,
        &router_counters,
        &flags,
        None,
    );
    write_summary(&opts.out_dir, &summary)?;
    info!(files = files.len(), dir = %opts.out_dir.display(), "maps written");
    Ok(summary)
}

/// Whether `name` is one of [`crate::io::atomic`]'s temp names,
/// `NAME.PID.N.tmp` (NAME non-empty, PID and N decimal), and the PID in it.
fn temp_file_pid(name: &str) -> Option<u32> {
    let rest = name.strip_suffix(".tmp")?;
    let (rest, n) = rest.rsplit_once('.')?;
    let (stem, pid) = rest.rsplit_once('.')?;
    let decimal = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
    if stem.is_empty() || !decimal(n) || !decimal(pid) {
        return None;
    }
    pid.parse().ok()
}

/// Removes the temp files a killed run left in `dir` (ours by name, from
/// another process); returns those removed. Anything else is left alone.
pub fn remove_stale_temp_files(dir: &std::path::Path) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let me = std::process::id();
    let mut removed = Vec::new();
    for e in entries.flatten() {
        let name = e.file_name();
        let stale = name
            .to_str()
            .and_then(temp_file_pid)
            .is_some_and(|pid| pid != me);
        let file = e.file_type().is_ok_and(|t| t.is_file());
        if stale && file {
            let p = e.path();
            match std::fs::remove_file(&p) {
                Ok(()) => removed.push(p),
                Err(err) => {
                    warn!(file = %p.display(), error = %err, "cannot remove a stale temp file")
                }
            }
        }
    }
    removed
}

/// The laser driver's settings from the config.
pub fn laser_driver_config(cfg: &Config) -> lms2xx::DriverConfig {
    let l = &cfg.laser;
    lms2xx::DriverConfig {
        session: lms2xx::session::SessionConfig {
            baud: l.baud,
            probe_500k: l.probe_500k,
            variant: l.variant,
            unit: l.unit,
            mount: l.mount,
            stall_periods: l.stall_periods,
            restore_9600_on_shutdown: l.restore_9600_on_shutdown,
            ..lms2xx::session::SessionConfig::default()
        },
        ..lms2xx::DriverConfig::default()
    }
}

fn route_forever(
    router: Router,
    base: Receiver<rflex::Event>,
    laser: Receiver<lms2xx::Event>,
    stop: StopFlag,
) {
    // A closed channel is swapped for one that never fires, so the select
    // does not spin on it.
    let (mut base, mut laser) = (base, laser);
    let (mut base_open, mut laser_open) = (true, true);
    while base_open || laser_open {
        select! {
            recv(base) -> m => match m {
                Ok(e) => if let Some(ev) = from_base(e) { router.route(ev) },
                Err(_) => { base_open = false; base = crossbeam_channel::never(); }
            },
            recv(laser) -> m => match m {
                Ok(e) => if let Some(ev) = from_laser(e) { router.route(ev) },
                Err(_) => { laser_open = false; laser = crossbeam_channel::never(); }
            },
            default(Duration::from_millis(100)) => {
                if stop.requested() && !base_open && !laser_open {
                    break;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn temp_names_are_recognised_only_in_the_atomic_writers_pattern() {
        assert_eq!(temp_file_pid("laser.pgm.4242.7.tmp"), Some(4242));
        assert_eq!(temp_file_pid("trajectory.tum.1.0.tmp"), Some(1));
        for other in [
            "notes.tmp",
            ".1.2.tmp",
            "laser.pgm.x.7.tmp",
            "laser.pgm.12..tmp",
            "laser.pgm.12.3",
            "laser.pgm",
        ] {
            assert_eq!(temp_file_pid(other), None, "{other}");
        }
    }

    #[test]
    fn stale_temp_files_are_removed_and_nothing_else() {
        let d = std::env::temp_dir().join(format!("fusemap-stale-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).expect("dir");
        let mine = format!("fused.pgm.{}.3.tmp", std::process::id());
        for f in [
            "laser.pgm.99999999.1.tmp",
            "notes.tmp",
            "laser.pgm",
            mine.as_str(),
        ] {
            std::fs::write(d.join(f), b"x").expect("write");
        }
        let removed = remove_stale_temp_files(&d);
        assert_eq!(removed, vec![d.join("laser.pgm.99999999.1.tmp")]);
        for f in ["notes.tmp", "laser.pgm", mine.as_str()] {
            assert!(d.join(f).exists(), "{f} kept");
        }
        let _ = std::fs::remove_dir_all(&d);
    }
}
