//! Recording and the live view: what a run's loops publish, and the thread
//! that writes it out.
//!
//! Owns the one publisher seam of the runtime, [`Tap`]: the mapping loop
//! hands it every odometry report it takes, every scan and sonar sweep with
//! the odometry it was mapped with, the pose estimate, and the maps' changes
//! at a bounded rate. The tap never blocks a loop on the robot: its queue
//! is bounded and what does not fit is dropped and counted. In simulated
//! time it waits instead (a wait there stops the simulated clock, not the
//! robot, so a recording of a simulation is complete and the run is the
//! same with or without it).
//!
//! The recorder thread ([`Recorder`]) alone touches the disk and the
//! network: it writes the raw stream as a CARMEN log that replays exactly
//! ([`crate::io::carmen_write`], rotated by size, flushed and synced every
//! second), the Foxglove messages ([`foxglove`]) into an MCAP file
//! ([`mcap_file`], a chunk closed every second so a killed run leaves a
//! file readable to its last chunk), and hands the same messages to the
//! live view ([`crate::runtime::live`]), which skips what a slow client
//! cannot take.

pub mod foxglove;
pub mod mcap_file;

use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::thread;
use std::time::{Duration, Instant};

use anyhow::Context;
use crossbeam_channel::{bounded, Receiver, RecvTimeoutError, Sender, TrySendError};
use serde::Serialize;
use tracing::{info, warn};

use self::foxglove::{Channel, PercentTable, Time};
use crate::hal::sample::{LaserScan, Odometry, Pose2, SonarSweep, Stamp};
use crate::io::carmen_write::{self, Line, RotatingLog, RotationPolicy};
use crate::mapping::grid::GridDelta;
use crate::mapping::{GridParams, OccupancyGrid};
use crate::runtime::live::{LiveOptions, LiveServer};

/// What the loops publish.
#[derive(Clone, Debug)]
pub enum Event {
    /// An odometry report, as the mapping loop took it.
    Odometry(Odometry),
    /// A scan as the pipeline was given it, and what it made of it.
    Scan {
        scan: Arc<LaserScan>,
        /// The odometry pose handed to the pipeline with the scan.
        odom: Option<Pose2>,
        /// The base's latest velocities, m/s and rad/s.
        velocity: (f64, f64),
        /// The pose estimate in the map frame.
        estimate: Pose2,
    },
    /// A sweep, each reading's odometry pose as the pipeline placed it.
    Sonar {
        sweep: Arc<SonarSweep>,
        odom: Vec<Option<Pose2>>,
    },
    /// What changed in both maps since the last `Maps`.
    Maps {
        stamp: Stamp,
        laser: GridDelta,
        fused: GridDelta,
    },
}

/// Counts shared by the tap and the recorder, for the summary.
#[derive(Debug, Default)]
pub struct RecordCounters {
    pub published: AtomicU64,
    /// Events the recorder's queue had no room for (robot only).
    pub dropped: AtomicU64,
    pub carmen_lines: AtomicU64,
    pub carmen_bytes: AtomicU64,
    pub mcap_messages: AtomicU64,
    pub write_errors: AtomicU64,
    /// Messages the live view's queue had no room for.
    pub live_dropped: AtomicU64,
}

/// The publisher seam: cheap to call, never blocking on the robot.
pub struct Tap {
    tx: Option<Sender<Event>>,
    lossless: bool,
    maps_period: Option<Duration>,
    next_maps: Option<Stamp>,
    pub counters: Arc<RecordCounters>,
}

impl Tap {
    /// A tap that publishes nothing.
    pub fn off() -> Tap {
        Tap {
            tx: None,
            lossless: false,
            maps_period: None,
            next_maps: None,
            counters: Arc::default(),
        }
    }

    /// True when something listens.
    pub fn is_on(&self) -> bool {
        self.tx.is_some()
    }

    /// Wait for room instead of dropping: only for simulated time, where a
    /// wait stops the simulated clock.
    pub fn set_lossless(&mut self, lossless: bool) {
        self.lossless = lossless;
    }

    /// Publishes one event (dropped and counted when the queue is full,
    /// unless lossless).
    pub fn send(&self, ev: Event) {
        let Some(tx) = &self.tx else { return };
        let sent = if self.lossless {
            tx.send(ev).is_ok()
        } else {
            match tx.try_send(ev) {
                Ok(()) => true,
                Err(TrySendError::Full(_)) => {
                    let n = self.counters.dropped.fetch_add(1, Ordering::Relaxed) + 1;
                    if n.is_power_of_two() {
                        warn!(dropped = n, "recorder queue full: events dropped");
                    }
                    false
                }
                Err(TrySendError::Disconnected(_)) => false,
            }
        };
        if sent {
            self.counters.published.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// True once per maps period (the first time at the first call):
    /// the caller then sends the maps' changes.
    pub fn maps_due(&mut self, now: Stamp) -> bool {
        let (Some(period), true) = (self.maps_period, self.tx.is_some()) else {
            return false;
        };
        let next = *self.next_maps.get_or_insert(now);
        if now >= next {
            self.next_maps = Some(now.plus(period));
            true
        } else {
            false
        }
    }

    /// Stops publishing; the recorder ends once it has written the rest.
    pub fn close(&mut self) {
        self.tx = None;
    }
}

/// What to record, and where.
#[derive(Clone, Debug, PartialEq)]
pub struct RecordOptions {
    /// Root directory of the CARMEN logs (a `run-NNNN` directory per run).
    pub carmen_dir: Option<PathBuf>,
    /// A CARMEN log part is closed at this size.
    pub max_file_bytes: u64,
    /// The MCAP file.
    pub mcap: Option<PathBuf>,
    /// Compress the MCAP file's chunks.
    pub mcap_compression: mcap_file::Compression,
    /// The live view.
    pub live: Option<LiveOptions>,
    /// How often the maps are published (MCAP and live view).
    pub maps_period: Duration,
    /// The most cells of one published map (a larger one is coarsened).
    pub max_map_cells: usize,
}

impl Default for RecordOptions {
    fn default() -> Self {
        RecordOptions {
            carmen_dir: None,
            max_file_bytes: 64 * 1024 * 1024,
            mcap: None,
            mcap_compression: mcap_file::Compression::default(),
            live: None,
            maps_period: Duration::from_secs(1),
            max_map_cells: 4_000_000,
        }
    }
}

impl RecordOptions {
    /// True when anything is asked for.
    pub fn any(&self) -> bool {
        self.carmen_dir.is_some() || self.mcap.is_some() || self.live.is_some()
    }

    /// True when the Foxglove messages are needed.
    fn foxglove(&self) -> bool {
        self.mcap.is_some() || self.live.is_some()
    }
}

/// What the recording wrote, for the summary.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct RecordReport {
    pub events: u64,
    pub dropped: u64,
    /// The run's CARMEN log directory.
    pub carmen_dir: Option<String>,
    pub carmen_parts: u32,
    pub carmen_bytes: u64,
    pub mcap: Option<String>,
    pub mcap_messages: u64,
    pub mcap_bytes: u64,
    pub write_errors: u64,
    pub live_clients: u64,
    pub live_skipped: u64,
    pub live_dropped: u64,
}

/// The run's settings for the CARMEN header (`PARAM` lines).
#[derive(Clone, Debug, Default)]
pub struct RobotParams {
    pub name: String,
    /// `(name, value)` pairs, written as `PARAM` lines after the version.
    pub params: Vec<(String, String)>,
    pub sonar_cone_rad: f64,
}

/// The recorder thread, and the live view's server when one was asked for.
pub struct Recorder {
    thread: thread::JoinHandle<RecordReport>,
    counters: Arc<RecordCounters>,
    live_addr: Option<std::net::SocketAddr>,
}

impl Recorder {
    /// Starts the recorder for `opts` (nothing when nothing is asked for):
    /// the files are created and the live view listens before this returns,
    /// so a bad path or a taken port stops the start. `epoch_ns` is added
    /// to the run's stamps for the Foxglove messages' times (Foxglove
    /// shows dates); the CARMEN log keeps the run's own stamps.
    pub fn start(
        opts: &RecordOptions,
        robot: &RobotParams,
        grid: &GridParams,
        epoch_ns: u64,
    ) -> anyhow::Result<(Option<Recorder>, Tap)> {
        if !opts.any() {
            return Ok((None, Tap::off()));
        }
        let counters = Arc::new(RecordCounters::default());
        let line = Line::new(&robot.name);
        let carmen = match &opts.carmen_dir {
            Some(root) => {
                let dir = carmen_write::next_run_dir(root)
                    .with_context(|| format!("--record {}", root.display()))?;
                let mut header = vec![line.param(
                    carmen_write::LOG_VERSION_PARAM,
                    &carmen_write::LOG_VERSION.to_string(),
                )];
                header.extend(robot.params.iter().map(|(k, v)| line.param(k, v)));
                let log = RotatingLog::create(
                    &dir,
                    header,
                    RotationPolicy {
                        max_file_bytes: opts.max_file_bytes,
                    },
                )
                .with_context(|| format!("creating the sensor log in {}", dir.display()))?;
                info!(dir = %dir.display(), "recording the sensor stream");
                Some((dir, log))
            }
            None => None,
        };
        let mcap = match &opts.mcap {
            Some(p) => Some((
                p.clone(),
                mcap_file::McapFile::create(p, opts.mcap_compression)
                    .with_context(|| format!("creating the MCAP file {}", p.display()))?,
            )),
            None => None,
        };
        let live = match &opts.live {
            Some(l) => Some(
                LiveServer::start(l, &foxglove::CHANNELS)
                    .with_context(|| format!("starting the live view on {}", l.listen))?,
            ),
            None => None,
        };
        let live_addr = live.as_ref().map(|l| l.local_addr());
        let (tx, rx) = bounded(4096);
        let sink = Sinks {
            line,
            cone: robot.sonar_cone_rad,
            carmen,
            mcap,
            live,
            foxglove: opts.foxglove(),
            epoch_ns,
            mirror: opts.foxglove().then(|| Mirror {
                laser: OccupancyGrid::new(grid),
                fused: OccupancyGrid::new(grid),
            }),
            table: opts.foxglove().then(PercentTable::new),
            max_map_cells: opts.max_map_cells,
            last_correction: None,
            counters: counters.clone(),
        };
        let thread = thread::Builder::new()
            .name("fusemap-record".into())
            .spawn(move || serve(rx, sink))
            .context("starting the recorder thread")?;
        let tap = Tap {
            tx: Some(tx),
            lossless: false,
            maps_period: opts.foxglove().then_some(opts.maps_period),
            next_maps: None,
            counters: counters.clone(),
        };
        Ok((
            Some(Recorder {
                thread,
                counters,
                live_addr,
            }),
            tap,
        ))
    }

    /// Where the live view listens (its port, when 0 was asked for).
    pub fn live_addr(&self) -> Option<std::net::SocketAddr> {
        self.live_addr
    }

    pub fn counters(&self) -> &Arc<RecordCounters> {
        &self.counters
    }

    /// True once the thread has ended (every tap closed, all written).
    pub fn is_finished(&self) -> bool {
        self.thread.is_finished()
    }

    /// Waits for the thread (close every [`Tap`] first).
    pub fn join(self) -> RecordReport {
        self.thread.join().unwrap_or_else(|_| {
            warn!("the recorder thread panicked");
            RecordReport::default()
        })
    }
}

struct Mirror {
    laser: OccupancyGrid,
    fused: OccupancyGrid,
}

/// Everything the recorder thread writes to.
struct Sinks {
    line: Line,
    cone: f64,
    carmen: Option<(PathBuf, RotatingLog)>,
    mcap: Option<(PathBuf, mcap_file::McapFile)>,
    live: Option<LiveServer>,
    foxglove: bool,
    epoch_ns: u64,
    mirror: Option<Mirror>,
    table: Option<PercentTable>,
    max_map_cells: usize,
    /// map ⊕ odom⁻¹ at the latest scan that had odometry.
    last_correction: Option<Pose2>,
    counters: Arc<RecordCounters>,
}

impl Sinks {
    fn time(&self, t: Stamp) -> (u64, Time) {
        let ns = self
            .epoch_ns
            .saturating_add(u64::try_from(t.0).unwrap_or(0));
        (ns, Time::from_ns(ns))
    }

    fn carmen(&mut self, text: &str) {
        if let Some((_, log)) = &mut self.carmen {
            match log.write_line(text) {
                Ok(()) => {
                    self.counters.carmen_lines.fetch_add(1, Ordering::Relaxed);
                }
                Err(e) => {
                    let n = self.counters.write_errors.fetch_add(1, Ordering::Relaxed) + 1;
                    if n.is_power_of_two() {
                        warn!(error = %e, errors = n, "writing the sensor log failed");
                    }
                }
            }
            self.counters
                .carmen_bytes
                .store(log.total_bytes, Ordering::Relaxed);
        }
    }

    fn publish(&mut self, ch: Channel, t_ns: u64, data: Vec<u8>) {
        let data: Arc<[u8]> = data.into();
        if let Some((_, m)) = &mut self.mcap {
            match m.write(ch, t_ns, &data) {
                Ok(()) => {
                    self.counters.mcap_messages.fetch_add(1, Ordering::Relaxed);
                }
                Err(e) => {
                    let n = self.counters.write_errors.fetch_add(1, Ordering::Relaxed) + 1;
                    if n.is_power_of_two() {
                        warn!(error = %format!("{e:#}"), errors = n, "writing the MCAP file failed");
                    }
                }
            }
        }
        if let Some(l) = &self.live {
            l.publish(ch, t_ns, data);
        }
    }

    fn handle(&mut self, ev: Event) {
        match ev {
            Event::Odometry(o) => {
                let text = self.line.odom(&o);
                self.carmen(&text);
                if self.foxglove {
                    let (ns, t) = self.time(o.stamp);
                    self.publish(
                        Channel::Odometry,
                        ns,
                        foxglove::pose_in_frame(t, foxglove::ODOM_FRAME, &o.pose),
                    );
                    self.publish(
                        Channel::OdomTransform,
                        ns,
                        foxglove::odometry_transform(t, &o),
                    );
                }
            }
            Event::Scan {
                scan,
                odom,
                velocity,
                estimate,
            } => {
                let text = self.line.robot_laser(&scan, odom, velocity.0, velocity.1);
                self.carmen(&text);
                if self.foxglove {
                    let (ns, t) = self.time(scan.stamp);
                    self.publish(Channel::Scan, ns, foxglove::laser_scan(t, &scan));
                    self.publish(
                        Channel::Pose,
                        ns,
                        foxglove::pose_in_frame(t, foxglove::MAP_FRAME, &estimate),
                    );
                    if let Some(o) = odom {
                        self.last_correction = Some(estimate.compose(&o.inverse()));
                    }
                    let mut tf = vec![(foxglove::BASE_FRAME, foxglove::LASER_FRAME, scan.mount)];
                    if let Some(c) = self.last_correction {
                        tf.push((foxglove::MAP_FRAME, foxglove::ODOM_FRAME, c));
                    }
                    self.publish(Channel::Transforms, ns, foxglove::transforms(t, &tf));
                }
            }
            Event::Sonar { sweep, odom } => {
                let text = self.line.stamped_sonar(&sweep, &odom, self.cone);
                self.carmen(&text);
                if self.foxglove {
                    let (ns, t) = self.time(sweep.stamp);
                    let epoch = self.epoch_ns;
                    let msg = foxglove::sonar_sweep(t, &sweep, &odom, |s| {
                        Time::from_ns(epoch.saturating_add(u64::try_from(s.0).unwrap_or(0)))
                    });
                    self.publish(Channel::Sonar, ns, msg);
                }
            }
            Event::Maps {
                stamp,
                laser,
                fused,
            } => {
                let (ns, t) = self.time(stamp);
                let (Some(m), Some(table)) = (&mut self.mirror, &self.table) else {
                    return;
                };
                m.laser.apply(&laser);
                m.fused.apply(&fused);
                let max = self.max_map_cells;
                let l = foxglove::grid(t, &m.laser, max, table);
                let f = foxglove::grid(t, &m.fused, max, table);
                if let Some(l) = l {
                    self.publish(Channel::LaserMap, ns, l);
                }
                if let Some(f) = f {
                    self.publish(Channel::FusedMap, ns, f);
                }
            }
        }
    }

    /// What a killed run keeps: the log synced, the MCAP chunk closed.
    fn sync(&mut self) {
        let mut failed = false;
        if let Some((_, log)) = &mut self.carmen {
            failed |= log.sync().is_err();
        }
        if let Some((_, m)) = &mut self.mcap {
            failed |= m.flush().is_err();
        }
        if failed {
            self.counters.write_errors.fetch_add(1, Ordering::Relaxed);
        }
    }

    fn finish(mut self) -> RecordReport {
        self.sync();
        let c = &self.counters;
        let mut r = RecordReport {
            events: c.published.load(Ordering::Relaxed),
            dropped: c.dropped.load(Ordering::Relaxed),
            carmen_dir: self.carmen.as_ref().map(|(d, _)| d.display().to_string()),
            carmen_parts: self.carmen.as_ref().map_or(0, |(_, l)| l.parts()),
            carmen_bytes: self.carmen.as_ref().map_or(0, |(_, l)| l.total_bytes),
            mcap: self.mcap.as_ref().map(|(p, _)| p.display().to_string()),
            mcap_messages: c.mcap_messages.load(Ordering::Relaxed),
            ..RecordReport::default()
        };
        if let Some((p, m)) = self.mcap.take() {
            match m.finish() {
                Ok(bytes) => r.mcap_bytes = bytes,
                Err(e) => {
                    c.write_errors.fetch_add(1, Ordering::Relaxed);
                    warn!(file = %p.display(), error = %format!("{e:#}"), "finishing the MCAP file failed");
                }
            }
        }
        if let Some(l) = self.live.take() {
            let s = l.stop();
            r.live_clients = s.clients;
            r.live_skipped = s.skipped;
            r.live_dropped = s.dropped;
            c.live_dropped.store(s.dropped, Ordering::Relaxed);
        }
        r.write_errors = c.write_errors.load(Ordering::Relaxed);
        r
    }
}

/// The recorder thread: events until every tap is closed, a sync every
/// second.
fn serve(rx: Receiver<Event>, mut sink: Sinks) -> RecordReport {
    let mut last_sync = Instant::now();
    loop {
        match rx.recv_timeout(Duration::from_millis(200)) {
            Ok(ev) => sink.handle(ev),
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => break,
        }
        if last_sync.elapsed() >= Duration::from_secs(1) {
            sink.sync();
            last_sync = Instant::now();
        }
    }
    sink.finish()
}
