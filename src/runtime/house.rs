//! One runtime for the robot and the simulator.
//!
//! Owns the daemon's wiring, built once by [`House::build`] whatever runs
//! it: the drivers (over serial ports or in-memory links, [`Links`]), the
//! router, the mapping loop (which hands checkpoints to the writer thread),
//! the control loop with the status step after it, the writer, and the
//! shutdown order (stop the robot first, then the drivers' stop sequences,
//! then the last maps and the summary). Two executors run that same house:
//!
//! - [`House::run_threads`] (the robot, and real-time runs against the
//!   mocks): an I/O thread with a current-thread tokio runtime for both
//!   drivers, a router thread, the mapping and control loops on their own
//!   threads at fixed rates (late loops skip ticks, never burst), the
//!   writer thread. Monotonic clock.
//! - [`House::run_simulated`] (`fusemapd sim`, deterministic tests): the
//!   drivers and the mock devices as tasks on one tokio runtime whose clock
//!   is paused, the loops stepped in a fixed order at their own rates, so
//!   simulated time passes only when every task waits and a run repeats
//!   exactly. The writer is the same thread as on the robot.
//!
//! Only the clock and the links are handed in; an [`Observer`] (the
//! simulator's world: truth, bumpers, collisions) may watch either.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread;
use std::time::{Duration, Instant};

use anyhow::Context;
use crossbeam_channel::select;
use tracing::{error, info, warn};

use super::devices::{DriverEvents, Drivers, IoTask, Links};
use super::explore::{explore_params, ControlFeedback, ExploreWorker};
use super::health::{Beat, Health};
use super::hub::{DeviceFlags, Router, RouterCounters};
use super::notify::Notifier;
use super::stats::Schedule;
use super::status::StatusWorker;
use super::summary::{RunSummary, SimReport};
use super::workers::{ControlWorker, MappingWorker, NavDelta, NavFeed, PoseEstimate};
use super::writer::{JournalStart, LastGeneration, WriteFn, Writer};
use crate::config::Config;
use crate::control::{ControlOutput, Controller, DriveMode, Plan};
use crate::hal::clock::Clock;
use crate::hal::latest::{latest, LatestSender};
use crate::hal::sample::{Stamp, VelocityCommand};
use crate::io::checkpoint::{self, Presence, Written};
use crate::matching::relocalise::RelocaliseConfig;
use crate::pipeline::Pipeline;
use crate::record::{RecordOptions, RecordReport, Recorder, RobotParams};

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

/// The run's time as its loops last saw it, readable from any thread: the
/// writer's clock (a thread outside the simulation's runtime cannot read
/// simulated time itself). Set by the executors.
#[derive(Debug, Default)]
pub struct RelayClock(std::sync::atomic::AtomicI64);

impl RelayClock {
    fn set(&self, now: Stamp) {
        self.0.store(now.0, Ordering::Release);
    }
}

impl Clock for RelayClock {
    fn now(&self) -> Stamp {
        Stamp(self.0.load(Ordering::Acquire))
    }
}

/// Something that watches a run from outside the daemon (the simulator's
/// world): sampled at its own period, told every control output.
pub trait Observer: Send {
    /// How often [`sample`](Self::sample) runs.
    fn period(&self) -> Duration;
    /// One look at the world; `last` is the latest control output.
    fn sample(&mut self, now: Stamp, last: Option<&ControlOutput>);
    /// After every control tick.
    fn after_control(&mut self, _now: Stamp, _out: &ControlOutput) {}
    /// After every mapping tick, with the maps as they now are (in
    /// simulated time only: on the robot's threads the maps live on the
    /// mapping thread, and [`report`](Self::report) sees them at the end).
    fn after_mapping(&mut self, _now: Stamp, _pipeline: &Pipeline) {}
    /// The figures for the summary, given the final maps and the
    /// trajectory (in the `journal`, synced, read back streaming).
    fn report(&mut self, _pipeline: &Pipeline, _journal: &Path) -> Option<SimReport> {
        None
    }
    /// More files for the last generation (by name).
    fn files(&self) -> Vec<(&'static str, Vec<u8>)> {
        Vec::new()
    }
    /// More files for the last generation streamed from these journals
    /// (by name).
    fn copies(&self) -> Vec<(&'static str, PathBuf)> {
        Vec::new()
    }
}

/// No observer: the robot.
pub struct Unobserved;

impl Observer for Unobserved {
    fn period(&self) -> Duration {
        Duration::from_secs(3600)
    }

    fn sample(&mut self, _now: Stamp, _last: Option<&ControlOutput>) {}
}

/// How a run is set up, beyond the config.
pub struct Spec {
    /// Where the maps, checkpoints and summary go.
    pub out_dir: PathBuf,
    /// Continue the checkpoint in `out_dir`, if there is one.
    pub resume: bool,
    /// Send systemd notifications (READY, WATCHDOG, STATUS, STOPPING).
    pub notify: bool,
    /// Stop after this long on the run's clock; `None` runs until `stop`.
    pub duration: Option<Duration>,
    pub stop: StopFlag,
    pub links: Links,
    /// More tasks for the I/O runtime (the mock devices in simulation);
    /// stopped after the drivers.
    pub io_tasks: Vec<IoTask>,
    /// How files are written: [`super::writer::disk_writer`] but in tests.
    pub write: Arc<WriteFn>,
    /// Print progress on stderr once a second (simulation).
    pub progress: bool,
    /// The recording and the live view (off by default).
    pub record: RecordOptions,
    /// End the run once exploration is done and the robot stands at the
    /// start (simulation); the robot's daemon stands and keeps running.
    pub end_when_explored: bool,
}

/// What a run leaves behind.
pub struct Finished<O> {
    pub summary: RunSummary,
    /// The last generation of files.
    pub written: Written,
    pub pipeline: Pipeline,
    pub observer: O,
}

/// The daemon's parts, wired.
pub struct House {
    cfg: Config,
    clock: Arc<dyn Clock>,
    health: Arc<Health>,
    router: Router,
    events: DriverEvents,
    drivers: Drivers,
    mapping: MappingWorker,
    control: ControlWorker,
    /// The exploration planner (`control.mode = "explore"`).
    explore: Option<ExploreWorker>,
    status: StatusWorker,
    notifier: Arc<Notifier>,
    relay: Arc<RelayClock>,
    cmd_tx: LatestSender<VelocityCommand>,
    shutdown_tx: tokio::sync::watch::Sender<bool>,
    spec: Spec,
    closing: Closing,
}

/// What the end of every run needs, whichever executor ran it.
struct Closing {
    writer: Writer,
    recorder: Option<Recorder>,
    router_counters: Arc<RouterCounters>,
    flags: Arc<DeviceFlags>,
    started: Instant,
}

impl House {
    /// Wires the daemon for `cfg` and `spec` on `clock`: output directory
    /// ready (stale temp files removed, a checkpoint resumed when asked),
    /// nothing started yet.
    pub fn build(cfg: &Config, mut spec: Spec, clock: Arc<dyn Clock>) -> anyhow::Result<House> {
        let started = Instant::now();
        let out = spec.out_dir.clone();
        std::fs::create_dir_all(&out)
            .with_context(|| format!("creating the output directory {}", out.display()))?;
        let notifier = Arc::new(if spec.notify {
            Notifier::from_env()
        } else {
            Notifier::new(None)
        });
        notifier.status("starting: opening the base and the laser");
        for p in checkpoint::remove_stale(&out) {
            info!(file = %p.display(), "removed a temp file left by an earlier run");
        }
        let (pipeline, journal) = resume_or_new(cfg, &spec, &notifier)?;
        let health = Arc::new(Health::new(clock.now()));
        let (router, outputs) = Router::new(256);
        let flags = router.flags.clone();
        let router_counters = router.counters.clone();
        let (cmd_tx, cmd_rx) = latest::<VelocityCommand>();
        let (pose_tx, pose_rx) = latest::<PoseEstimate>();
        let mut pose_txs = vec![pose_tx];
        let (shutdown_tx, shutdown_rx) = tokio::sync::watch::channel(false);
        let links = std::mem::replace(
            &mut spec.links,
            Links::Serial {
                base: PathBuf::new(),
                laser: PathBuf::new(),
            },
        );
        let (drivers, events) = Drivers::futures(cfg, links, cmd_rx, shutdown_rx, clock.clone());
        let relay = Arc::new(RelayClock::default());
        relay.set(clock.now());
        let writer = Writer::start(
            out,
            &cfg.mapping.grid,
            true,
            spec.write.clone(),
            relay.clone(),
            journal,
        )?;
        let mut control = ControlWorker::new(
            Controller::new(cfg.control.clone()),
            outputs.control,
            flags.clone(),
            health.clone(),
            cmd_tx.clone(),
            cfg.control_period,
        );
        // Exploration: the planner gets m_f's changes and the pose, the
        // control loop the pose and the plans, the planner the stuck count.
        let mut nav_feed = None;
        let explore = match cfg.control.mode {
            DriveMode::WallFollow => None,
            DriveMode::Explore => {
                let period = Duration::from_millis(cfg.control.plan_period_ms);
                let (delta_tx, delta_rx) = crossbeam_channel::bounded::<NavDelta>(8);
                nav_feed = Some(NavFeed::new(delta_tx, period));
                let (ctl_pose_tx, ctl_pose_rx) = latest::<PoseEstimate>();
                let (plan_pose_tx, plan_pose_rx) = latest::<PoseEstimate>();
                pose_txs.push(ctl_pose_tx);
                pose_txs.push(plan_pose_tx);
                let (plan_tx, plan_rx) = latest::<Arc<Plan>>();
                let (fb_tx, fb_rx) = latest::<ControlFeedback>();
                control = control.with_explore(ctl_pose_rx, plan_rx, fb_tx);
                Some(ExploreWorker::new(
                    explore_params(&cfg.control),
                    &cfg.mapping.grid,
                    delta_rx,
                    plan_pose_rx,
                    fb_rx,
                    plan_tx,
                    period,
                ))
            }
        };
        let mut mapping = MappingWorker::new(
            pipeline,
            outputs.map,
            pose_txs,
            health.clone(),
            writer.handle(),
            cfg.mapping_period,
            cfg.checkpoint_interval,
        );
        if let Some(feed) = nav_feed {
            mapping = mapping.with_nav(feed);
        }
        let epoch_ns = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX));
        let (recorder, tap) = Recorder::start(
            &spec.record,
            &robot_params(cfg),
            &cfg.mapping.grid,
            epoch_ns,
        )?;
        mapping.tap = tap;
        let status = StatusWorker::new(
            notifier.clone(),
            flags.clone(),
            health.clone(),
            pose_rx,
            (cfg.control_period * 10).max(Duration::from_millis(500)),
        );
        Ok(House {
            cfg: cfg.clone(),
            clock,
            health,
            router,
            events,
            drivers,
            mapping,
            control,
            explore,
            status,
            notifier,
            relay,
            cmd_tx,
            shutdown_tx,
            spec,
            closing: Closing {
                writer,
                recorder,
                router_counters,
                flags,
                started,
            },
        })
    }

    /// Where the live view listens, when there is one.
    pub fn live_addr(&self) -> Option<std::net::SocketAddr> {
        self.closing.recorder.as_ref().and_then(Recorder::live_addr)
    }

    fn end(&self) -> Option<Stamp> {
        self.spec.duration.map(|d| Stamp::ZERO.plus(d))
    }

    /// Runs on real threads until the stop flag or the duration.
    pub fn run_threads<O: Observer + 'static>(
        mut self,
        observer: O,
    ) -> anyhow::Result<Finished<O>> {
        let (clock, health) = (self.clock.clone(), self.health.clone());
        let (drivers, router, events) = (self.drivers, self.router, self.events);
        let (mut mapping, mut control) = (self.mapping, self.control);
        let (explore, mut status) = (self.explore, self.status);
        let stop = self.spec.stop.clone();
        let end = self.spec.duration.map(|d| clock.now().plus(d));

        // I/O thread: both drivers (and any mock devices) on one runtime.
        let io_tasks = std::mem::take(&mut self.spec.io_tasks);
        let (io_health, io_clock, io_stop) = (health.clone(), clock.clone(), stop.clone());
        let io_thread = thread::Builder::new()
            .name("fusemap-io".into())
            .spawn(move || -> anyhow::Result<()> {
                let rt = tokio::runtime::Builder::new_current_thread()
                    .enable_all()
                    .build()
                    .context("starting the I/O runtime")?;
                rt.block_on(async move {
                    let extra: Vec<_> = io_tasks.into_iter().map(tokio::spawn).collect();
                    let base = tokio::spawn(drivers.base);
                    let laser = tokio::spawn(drivers.laser);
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
                    for (what, r) in [("base", base.await), ("laser", laser.await)] {
                        if let Err(e) = r {
                            error!(error = %e, "{what} driver panicked");
                        }
                    }
                    beat.abort();
                    for t in extra {
                        t.abort();
                    }
                });
                Ok(())
            })
            .context("starting the I/O thread")?;

        // Router thread: blocks on both drivers' channels, never on a loop.
        let router_stop = stop.clone();
        let router_thread = thread::Builder::new()
            .name("fusemap-router".into())
            .spawn(move || route_forever(router, events, router_stop))
            .context("starting the router thread")?;

        // Loop closure's back end, off the real-time threads.
        let loops_thread = super::loops::spawn(&mut mapping.pipeline)?;

        // Mapping thread. A panic in a tick stops the robot at once (the
        // control loop reads `mapping_failed`) and ends the loop; the
        // watchdog then lets systemd restart the daemon.
        let (map_clock, map_stop, map_health) = (clock.clone(), stop.clone(), health.clone());
        let mapping_thread = thread::Builder::new()
            .name("fusemap-mapping".into())
            .spawn(move || {
                let mut sch = Schedule::new(mapping.period, map_clock.now().0);
                while !map_stop.requested() {
                    sleep_until(map_clock.as_ref(), sch.next_ns(), &map_stop);
                    let now = map_clock.now();
                    mapping.stats.skipped(sch.advance(now.0));
                    let ticked = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                        mapping.tick(now)
                    }));
                    if ticked.is_err() {
                        map_health.mapping_failed.store(true, Ordering::Release);
                        error!("the mapping loop failed: the robot stops");
                        break;
                    }
                }
                mapping
            })
            .context("starting the mapping thread")?;

        // Planning thread (exploration): heavy work the control loop must
        // not wait for; the control loop reads its newest plan.
        let explore_thread = match explore {
            None => None,
            Some(mut worker) => {
                let (exp_clock, exp_stop) = (clock.clone(), stop.clone());
                Some(
                    thread::Builder::new()
                        .name("fusemap-explore".into())
                        .spawn(move || {
                            let mut sch = Schedule::new(worker.period, exp_clock.now().0);
                            while !exp_stop.requested() {
                                sleep_until(exp_clock.as_ref(), sch.next_ns(), &exp_stop);
                                if exp_stop.requested() {
                                    break;
                                }
                                let now = exp_clock.now();
                                worker.stats.skipped(sch.advance(now.0));
                                worker.tick(now);
                            }
                            worker
                        })
                        .context("starting the planning thread")?,
                )
            }
        };

        // Control thread, with the status step and the observer.
        let (ctl_clock, ctl_stop) = (clock.clone(), stop.clone());
        let mut observer = observer;
        let control_thread = thread::Builder::new()
            .name("fusemap-control".into())
            .spawn(move || {
                let t0 = ctl_clock.now().0;
                let mut sch = Schedule::new(control.period, t0);
                let mut obs = Schedule::new(observer.period(), t0);
                while !ctl_stop.requested() {
                    let next = sch.next_ns().min(obs.next_ns());
                    sleep_until(ctl_clock.as_ref(), next, &ctl_stop);
                    if ctl_stop.requested() {
                        break;
                    }
                    let now = ctl_clock.now();
                    let due = ControlDue {
                        control: &mut sch,
                        observer: &mut obs,
                    };
                    due.step(now, &mut control, &mut status, &mut observer);
                }
                (control, status, observer)
            })
            .context("starting the control thread")?;

        // Wait for a signal, the duration, or (simulation) the end of
        // exploration.
        let relay = self.relay;
        while !stop.requested() {
            relay.set(clock.now());
            let explored = self.spec.end_when_explored && health.explored.load(Ordering::Acquire);
            if explored || end.is_some_and(|e| clock.now() >= e) {
                stop.request();
                break;
            }
            thread::sleep(Duration::from_millis(20));
        }
        info!("stopping: robot first, then devices, then maps");
        self.notifier.stopping();
        // 1. The robot: the control loop has stopped; command zero at once.
        self.cmd_tx.send(VelocityCommand::STOP);
        let (control, _status, observer) = control_thread
            .join()
            .map_err(|_| anyhow::anyhow!("control thread panicked"))?;
        self.cmd_tx.send(VelocityCommand::STOP);
        // 2. The drivers' stop sequences (stop + brake; laser output off).
        let _ = self.shutdown_tx.send(true);
        io_thread
            .join()
            .map_err(|_| anyhow::anyhow!("I/O thread panicked"))??;
        let _ = router_thread.join();
        let explore = match explore_thread {
            Some(t) => Some(
                t.join()
                    .map_err(|_| anyhow::anyhow!("planning thread panicked"))?,
            ),
            None => None,
        };
        // 3. The maps.
        let mut mapping = mapping_thread
            .join()
            .map_err(|_| anyhow::anyhow!("mapping thread panicked"))?;
        mapping.flush(clock.now());
        super::loops::rejoin(&mut mapping.pipeline, loops_thread);
        // The writer's clock is the relay: keep it going while the writer
        // takes the last poses into the journal, then the last generation,
        // and writes it.
        let mut flush = self.closing.flush(&mut mapping);
        while !flush.done() {
            thread::sleep(HAND_OVER_POLL);
            relay.set(clock.now());
        }
        let (last, mut hand_over) =
            self.closing
                .last(mapping, &control, explore.as_ref(), observer)?;
        while !hand_over.done() {
            thread::sleep(HAND_OVER_POLL);
            relay.set(clock.now());
        }
        hand_over.finish(last)
    }

    /// Runs in simulated time on the current tokio runtime, whose clock
    /// must be paused and be the house's clock (a
    /// [`crate::hal::clock::TokioClock`] made on it).
    pub async fn run_simulated<O: Observer>(mut self, observer: O) -> anyhow::Result<Finished<O>> {
        let end = self.end();
        let clock = self.clock.clone();
        let mut observer = observer;
        // Loop closure inline but outside the mapping tick (deterministic).
        super::loops::defer(&mut self.mapping.pipeline);
        // Simulated time waits for the recorder rather than drop: the
        // recording is whole and the run the same.
        self.mapping.tap.set_lossless(true);
        let extra: Vec<_> = std::mem::take(&mut self.spec.io_tasks)
            .into_iter()
            .map(tokio::spawn)
            .collect();
        let base_driver = tokio::spawn(self.drivers.base);
        let laser_driver = tokio::spawn(self.drivers.laser);
        let t0 = clock.now();
        let end = end.map(|e| t0.plus(Duration::from_nanos(e.0.max(0) as u64)));
        let mut s_map = Schedule::new(self.cfg.mapping_period, t0.0);
        let mut s_ctl = Schedule::new(self.cfg.control_period, t0.0);
        let mut s_obs = Schedule::new(observer.period(), t0.0);
        let mut s_exp = self.explore.as_ref().map(|e| Schedule::new(e.period, t0.0));
        let mut last_progress = Instant::now();
        let mapping = &mut self.mapping;
        loop {
            let next = s_map
                .next_ns()
                .min(s_ctl.next_ns())
                .min(s_obs.next_ns())
                .min(s_exp.map_or(i64::MAX, |s| s.next_ns()));
            sleep_until_sim(clock.as_ref(), next).await;
            let now = clock.now();
            self.relay.set(now);
            for ev in self.events.drain() {
                self.router.route(ev);
            }
            self.health.beat(Beat::Io, now);
            let due = ControlDue {
                control: &mut s_ctl,
                observer: &mut s_obs,
            };
            due.step(now, &mut self.control, &mut self.status, &mut observer);
            if now.0 >= s_map.next_ns() {
                mapping.stats.skipped(s_map.advance(now.0));
                mapping.tick(now);
                super::loops::step_simulated(&mut mapping.pipeline);
                observer.after_mapping(now, &mapping.pipeline);
            }
            if let (Some(sch), Some(worker)) = (s_exp.as_mut(), self.explore.as_mut()) {
                if now.0 >= sch.next_ns() {
                    worker.stats.skipped(sch.advance(now.0));
                    worker.tick(now);
                }
            }
            let spec = &self.spec;
            if spec.progress && last_progress.elapsed() >= Duration::from_secs(1) {
                last_progress = Instant::now();
                eprintln!(
                    "sim: {:>6.1} / {} s simulated, {} scans mapped",
                    now.secs_since(t0),
                    spec.duration
                        .map_or("-".to_string(), |d| format!("{:.0}", d.as_secs_f64())),
                    mapping.pipeline.stats().scans
                );
            }
            let explored = spec.end_when_explored && self.health.explored.load(Ordering::Acquire);
            if explored || end.is_some_and(|e| now >= e) || spec.stop.requested() {
                break;
            }
        }
        self.notifier.stopping();
        // Stop: robot first, then the drivers' stop sequences, then the maps.
        self.cmd_tx.send(VelocityCommand::STOP);
        let _ = self.shutdown_tx.send(true);
        let stop_deadline = Duration::from_secs(5);
        let _ = tokio::time::timeout(stop_deadline, base_driver).await;
        let _ = tokio::time::timeout(stop_deadline, laser_driver).await;
        for ev in self.events.drain() {
            self.router.route(ev);
        }
        self.mapping.flush(clock.now());
        // The writer works in the daemon's clock's time (a test's slow
        // writer waits on it): let simulated time pass while it takes the
        // last poses into the journal, the last generation, and writes it.
        let mut flush = self.closing.flush(&mut self.mapping);
        while !flush.done() {
            tokio::time::sleep(HAND_OVER_POLL).await;
            self.relay.set(clock.now());
        }
        let (last, mut hand_over) =
            self.closing
                .last(self.mapping, &self.control, self.explore.as_ref(), observer)?;
        for t in extra {
            t.abort();
        }
        while !hand_over.done() {
            tokio::time::sleep(HAND_OVER_POLL).await;
            self.relay.set(clock.now());
        }
        hand_over.finish(last)
    }
}

/// The schedules of the control loop and of the observer, for one step of
/// the control thread (or of the simulated loop).
struct ControlDue<'a> {
    control: &'a mut Schedule,
    observer: &'a mut Schedule,
}

impl ControlDue<'_> {
    /// At `now`: the observer's look when due, then the control tick when
    /// due, with the status step and the observer told after it.
    fn step<O: Observer>(
        self,
        now: Stamp,
        control: &mut ControlWorker,
        status: &mut StatusWorker,
        observer: &mut O,
    ) {
        if now.0 >= self.observer.next_ns() {
            self.observer.advance(now.0);
            observer.sample(now, control.last.as_ref());
        }
        if now.0 >= self.control.next_ns() {
            control.stats.skipped(self.control.advance(now.0));
            let out = control.tick(now);
            status.tick(
                now,
                &out.mode,
                control.battery.as_ref(),
                control.explore_state(),
            );
            observer.after_control(now, &out);
        }
    }
}

/// How often an executor looks whether the writer has taken and written
/// the last generation.
const HAND_OVER_POLL: Duration = Duration::from_millis(5);

/// The last poses on their way into the journal.
struct Flush<'a> {
    writer: &'a Writer,
    handle: super::writer::WriterHandle,
    changes: Option<crate::pipeline::Changes>,
}

impl Flush<'_> {
    /// One look, never blocking: hands the changes over if the writer
    /// takes them now; true once it has synced a flush (or has stopped).
    fn done(&mut self) -> bool {
        if let Some(c) = self.changes.take() {
            if let Err(back) = self.handle.try_flush(c) {
                self.changes = Some(back);
                return false;
            }
        }
        self.handle.counters.flushes.load(Ordering::Acquire) > 0 || self.writer.is_finished()
    }
}

/// The last generation on its way to the writer.
struct HandOver {
    writer: Writer,
    handle: Option<super::writer::WriterHandle>,
    job: Option<LastGeneration>,
}

impl HandOver {
    /// One look, never blocking: hands the last generation over if the
    /// writer takes it now; true once it has and has finished writing.
    fn done(&mut self) -> bool {
        if let Some(job) = self.job.take() {
            let taken = self.handle.as_ref().map(|h| h.try_finish(job));
            if let Some(Err(back)) = taken {
                self.job = Some(*back);
                return false;
            }
            self.handle = None;
        }
        self.writer.is_finished()
    }

    /// Waits for the writer's last generation.
    fn finish<O>(self, last: Last<O>) -> anyhow::Result<Finished<O>> {
        let written = self
            .writer
            .join()?
            .ok_or_else(|| anyhow::anyhow!("the writer ended without writing the maps"))?;
        Ok(Finished {
            summary: last.summary,
            written,
            pipeline: last.pipeline,
            observer: last.observer,
        })
    }
}

/// A run's end, handed to the writer and waiting for it.
struct Last<O> {
    summary: RunSummary,
    pipeline: Pipeline,
    observer: O,
}

impl Closing {
    /// The last poses on their way into the journal: poll
    /// [`Flush::done`] until the writer has taken and synced them (or has
    /// stopped), before the last generation reads the journal back.
    fn flush(&self, mapping: &mut MappingWorker) -> Flush<'_> {
        Flush {
            writer: &self.writer,
            handle: self.writer.handle(),
            changes: Some(mapping.take_changes()),
        }
    }

    /// The last steps of every run once the loops and drivers have
    /// stopped: the recording closed, the summary, and the last generation
    /// (the last changes, the summary, the observer's files) on its way to
    /// the writer.
    fn last<O: Observer>(
        self,
        mut mapping: MappingWorker,
        control: &ControlWorker,
        explore: Option<&ExploreWorker>,
        mut observer: O,
    ) -> anyhow::Result<(Last<O>, HandOver)> {
        let record = finish_recording(&mut mapping, self.recorder);
        let writer = self.writer;
        // The final solve and the maps redrawn at it (with loop closure).
        mapping.pipeline.finish_loops();
        let sim = observer.report(&mapping.pipeline, writer.handle().journal_path());
        let mut summary = RunSummary::collect(
            self.started.elapsed(),
            &mapping,
            control,
            explore,
            &self.router_counters,
            &self.flags,
            &writer.handle().counters,
            sim,
        );
        summary.record = record;
        let mut extras = observer.files();
        extras.push(("summary.json", summary.to_json()?));
        // With loop closure, trajectory.tum is the journal through the
        // solution's corrections and trajectory-online.tum the journal's own.
        let job = LastGeneration {
            changes: mapping.take_changes(),
            closed: mapping.pipeline.closed_outputs().map(Box::new),
            corrections: mapping.pipeline.corrections().map(Box::new),
            extras,
            copies: observer.copies(),
        };
        let handle = Some(writer.handle());
        Ok((
            Last {
                summary,
                pipeline: mapping.pipeline,
                observer,
            },
            HandOver {
                writer,
                handle,
                job: Some(job),
            },
        ))
    }
}

/// Closes the mapping loop's tap and waits for the recorder to write what
/// it was handed (the loops have stopped: nothing waits on this).
fn finish_recording(
    mapping: &mut MappingWorker,
    recorder: Option<Recorder>,
) -> Option<RecordReport> {
    mapping.tap.close();
    let r = recorder?.join();
    info!(
        events = r.events,
        dropped = r.dropped,
        carmen_bytes = r.carmen_bytes,
        mcap_bytes = r.mcap_bytes,
        live_clients = r.live_clients,
        live_skipped = r.live_skipped,
        "recording finished"
    );
    Some(r)
}

/// The robot's settings as the CARMEN log's `PARAM` lines.
fn robot_params(cfg: &Config) -> RobotParams {
    let m = cfg.laser.mount;
    let s = &cfg.mapping.sonar;
    RobotParams {
        name: cfg.robot_name.clone(),
        params: vec![
            ("robot_name".into(), cfg.robot_name.clone()),
            ("robot_radius".into(), cfg.robot_radius_m.to_string()),
            ("robot_frontlaser_offset".into(), m.x_m.to_string()),
            ("robot_frontlaser_side_offset".into(), m.y_m.to_string()),
            (
                "robot_frontlaser_angular_offset".into(),
                m.theta_rad.to_string(),
            ),
            (
                "laser_front_laser_resolution".into(),
                (f64::from(cfg.laser.variant.resolution().centidegrees()) * 0.01).to_string(),
            ),
            (
                "laser_front_laser_fov".into(),
                cfg.laser.variant.fov().degrees().to_string(),
            ),
            (
                "sonar_cone_half_angle_deg".into(),
                s.cone_half_angle_deg.to_string(),
            ),
            (
                "mapping_cell_size".into(),
                cfg.mapping.grid.cell_size_m.to_string(),
            ),
            ("fusemap_config".into(), cfg.source.clone()),
        ],
        sonar_cone_rad: 2.0 * s.cone_half_angle_deg.to_radians(),
    }
}

/// Sleeps on `clock` until `t_ns` or a stop (real time, short naps).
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

/// Sleeps in tokio time until `clock` reads `t_ns`.
async fn sleep_until_sim(clock: &dyn Clock, t_ns: i64) {
    let left = t_ns - clock.now().0;
    if left > 0 {
        tokio::time::sleep(Duration::from_nanos(left as u64)).await;
    }
}

fn route_forever(router: Router, events: DriverEvents, stop: StopFlag) {
    // A closed channel is swapped for one that never fires, so the select
    // does not spin on it.
    let DriverEvents {
        mut base,
        mut laser,
    } = events;
    let (mut base_open, mut laser_open) = (true, true);
    while base_open || laser_open {
        select! {
            recv(base) -> m => match m {
                Ok(e) => if let Some(ev) = super::hub::from_base(e) { router.route(ev) },
                Err(_) => { base_open = false; base = crossbeam_channel::never(); }
            },
            recv(laser) -> m => match m {
                Ok(e) => if let Some(ev) = super::hub::from_laser(e) { router.route(ev) },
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

/// The pipeline the run maps with: the checkpoint's when resuming and one
/// is there, else a new one.
fn resume_or_new(
    cfg: &Config,
    spec: &Spec,
    notifier: &Notifier,
) -> anyhow::Result<(Pipeline, JournalStart)> {
    let mut pipeline = Pipeline::new(cfg.pipeline_config());
    // The writer keeps the pose graph for its state files.
    pipeline.keep_graph_state();
    let mut journal = JournalStart::New;
    let dir = &spec.out_dir;
    match (spec.resume, checkpoint::presence(dir)) {
        (true, Presence::Complete) => {
            // A checkpoint that does not load stops the start: mapping on
            // from nothing would overwrite it at the first checkpoint.
            let again = || {
                format!(
                    "resuming from the checkpoint in {} (move it away to start a new map)",
                    dir.display()
                )
            };
            let ckpt = checkpoint::read(dir).with_context(again)?;
            let r = pipeline
                .resume(&ckpt, &RelocaliseConfig::default())
                .with_context(again)?;
            journal = JournalStart::Continue(ckpt.trajectory.source.clone());
            info!(
                poses = r.poses,
                laser_occupied = r.laser_cells.0,
                laser_free = r.laser_cells.1,
                fused_occupied = r.fused_cells.0,
                exact_maps = r.exact_maps,
                graph_nodes = r.graph_nodes.unwrap_or(0),
                "resumed from the checkpoint; relocalising on the first scans"
            );
            notifier.status(&format!(
                "starting: resumed {} poses from {}; opening the base and the laser",
                r.poses,
                dir.display()
            ));
        }
        (true, Presence::Absent) => {
            info!(dir = %dir.display(), "no checkpoint to resume: starting a new map");
        }
        (true, Presence::Partial(missing)) => {
            // Only a run killed during its very first checkpoint leaves this.
            warn!(
                dir = %dir.display(),
                missing = missing.join(", "),
                "incomplete checkpoint: starting a new map"
            );
        }
        (false, Presence::Absent) => {}
        (false, _) => warn!(
            dir = %dir.display(),
            "the output directory holds a checkpoint; this run replaces it (--resume continues it)"
        ),
    }
    Ok((pipeline, journal))
}
