//! The bodies of the two fixed-rate loops: mapping and control.
//!
//! Owns what one tick of each loop does, as plain `tick(now)` functions that
//! never sleep and never block (they drain their inboxes with `try_recv`), so
//! the same code runs on real threads and under simulated time. Mapping:
//! odometry into a short history, each scan matched and integrated by the
//! shared [`Pipeline`] at its own stamp, sonar integrated at each reading's
//! pose, the pose published. Control: the newest sensor data into the
//! [`Controller`], whose command goes to the base driver; any fault (a device
//! down, the mapping loop stalled) stops the robot in the same tick.

use std::collections::VecDeque;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, Sender, TrySendError};
use serde::Serialize;

use super::explore::ControlFeedback;
use super::health::{Beat, Health};
use super::hub::{ControlFeed, Device, DeviceFlags, MapInput};
use super::odom_buffer::OdomBuffer;
use super::stats::LoopStats;
use super::writer::WriterHandle;
use crate::control::{
    ControlInputs, ControlMode, ControlOutput, Controller, ExploreState, Guidance, Plan,
};
use crate::hal::latest::{LatestReceiver, LatestSender};
use crate::hal::sample::{
    BatteryState, Bumpers, LaserScan, Odometry, Pose2, SonarReading, SonarSweep, Stamp,
    VelocityCommand,
};
use crate::mapping::grid::GridDelta;
use crate::pipeline::{Changes, Pipeline, ScanOutcome};
use crate::record::{Event, Tap};

/// The pose estimate the mapping loop publishes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PoseEstimate {
    pub stamp: Stamp,
    pub pose: Pose2,
    pub poor_match: bool,
    /// The odometry pose at the same stamp, when odometry covered it: a
    /// reader with newer odometry carries the estimate forward by the
    /// odometry's motion since.
    pub odom: Option<Pose2>,
}

impl PoseEstimate {
    /// The estimate carried forward to the odometry pose `odom_now`.
    pub fn at_odometry(&self, odom_now: Option<Pose2>) -> Pose2 {
        match (self.odom, odom_now) {
            (Some(then), Some(now)) => self.pose.compose(&then.inverse().compose(&now)),
            _ => self.pose,
        }
    }
}

/// What the planner gets from the mapping loop: the fused map's tiles
/// written since the last hand-over (copies, in proportion to what changed).
pub type NavDelta = GridDelta;

/// The mapping loop's feed of m_f to the planning worker.
pub struct NavFeed {
    tx: Sender<NavDelta>,
    /// Deltas the planner's inbox had no room for, folded together.
    pending: Option<NavDelta>,
    period: Duration,
    next: Option<Stamp>,
}

impl NavFeed {
    /// A feed handing over every `period` into `tx`.
    pub fn new(tx: Sender<NavDelta>, period: Duration) -> NavFeed {
        NavFeed {
            tx,
            pending: None,
            period,
            next: None,
        }
    }
}

/// How long a scan may wait for the odometry that covers its stamp.
const ODOM_WAIT: Duration = Duration::from_millis(250);

/// When checkpoints come due, and whether one is waiting for the writer.
#[derive(Clone, Copy, Debug)]
struct CheckpointClock {
    interval: Duration,
    next: Option<Stamp>,
    due: bool,
}

/// The mapping loop.
pub struct MappingWorker {
    pub pipeline: Pipeline,
    inbox: Receiver<MapInput>,
    odom: OdomBuffer,
    scans: VecDeque<Arc<LaserScan>>,
    sonar: VecDeque<Arc<SonarSweep>>,
    pose_tx: Vec<LatestSender<PoseEstimate>>,
    health: Arc<Health>,
    writer: WriterHandle,
    checkpoint: CheckpointClock,
    /// m_f's changes to the planner, when one runs.
    nav: Option<NavFeed>,
    /// Exploration's end was seen (and its checkpoint asked for).
    explored_seen: bool,
    pub stats: LoopStats,
    pub period: Duration,
    pub last: Option<ScanOutcome>,
    /// What the loop publishes for the recording and the live view.
    pub tap: Tap,
    /// Changes taken for the tap's maps or the planner and not yet handed
    /// to the writer (folded: bounded by the maps' tiles).
    held: Changes,
    /// Both maps' changes not yet published on the tap (when it is on).
    tap_maps: Option<(GridDelta, GridDelta)>,
}

impl MappingWorker {
    /// A loop ticking every `period`, publishing each pose to every
    /// `pose_tx`, handing a checkpoint to `writer` every
    /// `checkpoint_interval` (the first one interval after the first tick).
    pub fn new(
        pipeline: Pipeline,
        inbox: Receiver<MapInput>,
        pose_tx: Vec<LatestSender<PoseEstimate>>,
        health: Arc<Health>,
        writer: WriterHandle,
        period: Duration,
        checkpoint_interval: Duration,
    ) -> MappingWorker {
        MappingWorker {
            pipeline,
            inbox,
            // 20 s of 10 Hz odometry; extrapolate at most 0.3 s.
            odom: OdomBuffer::new(200, 300_000_000),
            scans: VecDeque::new(),
            sonar: VecDeque::new(),
            pose_tx,
            health,
            writer,
            checkpoint: CheckpointClock {
                interval: checkpoint_interval,
                next: None,
                due: false,
            },
            stats: LoopStats::default(),
            period,
            last: None,
            tap: Tap::off(),
            held: Changes::default(),
            tap_maps: None,
            nav: None,
            explored_seen: false,
        }
    }

    /// Feeds m_f's changes to a planner through `feed`.
    pub fn with_nav(mut self, feed: NavFeed) -> MappingWorker {
        self.nav = Some(feed);
        self
    }

    /// Asks for a checkpoint at the next tick (exploration is done: the
    /// maps should be on disk now, not a minute later).
    pub fn checkpoint_now(&mut self) {
        self.checkpoint.due = true;
    }

    /// Hands the planner what changed in m_f since the last time, when due.
    /// The changes are taken from the maps once, for both readers: the
    /// writer's share waits in `held` for the next checkpoint.
    fn feed_nav(&mut self, now: Stamp) {
        let Some(nav) = &mut self.nav else { return };
        let next = *nav.next.get_or_insert(now);
        if now < next {
            return;
        }
        nav.next = Some(next.plus(nav.period).max(now));
        self.collect();
        let Some(nav) = &mut self.nav else { return };
        if let Some(delta) = nav.pending.take().filter(|d| !d.is_empty()) {
            match nav.tx.try_send(delta) {
                Ok(()) => {}
                Err(TrySendError::Full(back)) => nav.pending = Some(back),
                // No planner any more: nothing to keep for it.
                Err(TrySendError::Disconnected(_)) => {}
            }
        }
    }

    /// Takes the maps' changes once for every reader: the planner's share
    /// (m_f) and the tap's (both maps) wait for their next hand-over, the
    /// writer's in `held` for the next checkpoint. Each reader gets every
    /// change whoever took it from the maps.
    fn collect(&mut self) {
        let c = self.pipeline.take_changes();
        if let Some(nav) = &mut self.nav {
            nav.pending
                .get_or_insert_with(Default::default)
                .absorb(c.fused.clone());
        }
        if self.tap.is_on() {
            let (laser, fused) = self.tap_maps.get_or_insert_with(Default::default);
            laser.absorb(c.laser.clone());
            fused.absorb(c.fused.clone());
        }
        self.held.absorb(c);
    }

    /// One tick: take what arrived, match and map what is ready, offer a
    /// checkpoint to the writer when one is due. Never touches the disk.
    pub fn tick(&mut self, now: Stamp) {
        let started = Instant::now();
        self.take_inbox();
        self.process(now, false);
        self.publish_maps(now);
        self.feed_nav(now);
        if !self.explored_seen && self.health.explored.load(Ordering::Acquire) {
            // Done exploring: the maps go to disk now.
            self.explored_seen = true;
            self.checkpoint_now();
        }
        self.offer_checkpoint(now);
        self.health.beat(Beat::Mapping, now);
        self.stats.record(started.elapsed(), self.period);
    }

    /// Hands the changes since the last checkpoint to the writer when one
    /// is due and the writer is free; a checkpoint that finds it busy
    /// waits (the changes stay in the grids) and is offered again next tick.
    fn offer_checkpoint(&mut self, now: Stamp) {
        let ck = &mut self.checkpoint;
        let next = *ck.next.get_or_insert(now.plus(ck.interval));
        if now >= next {
            if ck.due {
                // The one before never got out: it and this one are one.
                self.writer
                    .counters
                    .checkpoints_merged
                    .fetch_add(1, Ordering::Relaxed);
            }
            ck.due = true;
            ck.next = Some(now.plus(ck.interval));
        }
        if ck.due {
            let writer = self.writer.clone();
            if writer.offer_checkpoint(|| self.changes_for_writer()) {
                self.checkpoint.due = false;
            }
        }
    }

    /// Everything the writer has not had yet (for the final generation).
    pub fn take_changes(&mut self) -> Changes {
        self.changes_for_writer()
    }

    /// Processes everything still queued (at shutdown).
    pub fn flush(&mut self, now: Stamp) {
        self.take_inbox();
        self.process(now, true);
    }

    fn take_inbox(&mut self) {
        for m in self.inbox.try_iter() {
            match m {
                MapInput::Odometry(o) => {
                    self.tap.send(Event::Odometry(o));
                    self.odom.push(o);
                }
                MapInput::Scan(s) => self.scans.push_back(s),
                MapInput::Sonar(s) => self.sonar.push_back(s),
            }
        }
    }

    /// The maps' changes for the tap once per its period; they are kept
    /// for the writer's next checkpoint as well.
    fn publish_maps(&mut self, now: Stamp) {
        if !self.tap.maps_due(now) {
            return;
        }
        self.collect();
        let (laser, fused) = self.tap_maps.take().unwrap_or_default();
        self.tap.send(Event::Maps {
            stamp: now,
            laser,
            fused,
        });
    }

    /// Everything not yet handed to the writer: what the tap's maps took
    /// and what changed since.
    fn changes_for_writer(&mut self) -> Changes {
        self.collect();
        std::mem::take(&mut self.held)
    }

    fn ready(&self, stamp: Stamp, now: Stamp, all: bool) -> bool {
        all || self.odom.newest().is_some_and(|o| o.stamp >= stamp) || now.since(stamp) >= ODOM_WAIT
    }

    fn process(&mut self, now: Stamp, all: bool) {
        // Scans and sweeps in time order, each once the odometry covers it.
        loop {
            let next_scan = self.scans.front().map(|s| s.stamp);
            let next_sonar = self.sonar.front().map(|s| s.stamp);
            let take_scan = match (next_scan, next_sonar) {
                (Some(a), Some(b)) => a <= b,
                (Some(_), None) => true,
                (None, Some(_)) => false,
                (None, None) => break,
            };
            if take_scan {
                let Some(scan) = self.scans.front().cloned() else {
                    break;
                };
                if !self.ready(scan.stamp, now, all) {
                    break;
                }
                self.scans.pop_front();
                let odom = self.odom.pose_at(scan.stamp);
                let out = self.pipeline.on_scan(&scan, odom);
                if self.tap.is_on() {
                    let velocity = self
                        .odom
                        .newest()
                        .map_or((0.0, 0.0), |o| (o.v_mps, o.omega_radps));
                    self.tap.send(Event::Scan {
                        scan: scan.clone(),
                        odom,
                        velocity,
                        estimate: out.pose,
                    });
                }
                let estimate = PoseEstimate {
                    stamp: out.stamp,
                    pose: out.pose,
                    poor_match: out.poor_match,
                    odom,
                };
                for tx in &self.pose_tx {
                    tx.send(estimate);
                }
                self.last = Some(out);
            } else {
                let Some(sweep) = self.sonar.front().cloned() else {
                    break;
                };
                if !self.ready(sweep.stamp, now, all) {
                    break;
                }
                self.sonar.pop_front();
                let odom = &self.odom;
                self.pipeline.on_sonar(&sweep, &|t| odom.pose_at(t));
                if self.tap.is_on() {
                    let at = sweep
                        .readings
                        .iter()
                        .map(|r| odom.pose_at(r.stamp))
                        .collect();
                    self.tap.send(Event::Sonar { sweep, odom: at });
                }
            }
        }
    }
}

/// Distances to the followed wall seen while following, for the summary.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct WallStats {
    pub samples: u64,
    pub mean_m: f64,
    pub std_m: f64,
    pub min_m: f64,
    pub max_m: f64,
}

#[derive(Clone, Debug, Default)]
pub struct WallStatsBuilder {
    n: u64,
    mean: f64,
    m2: f64,
    min: f64,
    max: f64,
}

impl WallStatsBuilder {
    pub fn add(&mut self, x: f64) {
        if self.n == 0 {
            self.min = x;
            self.max = x;
        }
        self.n += 1;
        let d = x - self.mean;
        self.mean += d / self.n as f64;
        self.m2 += d * (x - self.mean);
        self.min = self.min.min(x);
        self.max = self.max.max(x);
    }

    pub fn report(&self) -> WallStats {
        WallStats {
            samples: self.n,
            mean_m: self.mean,
            std_m: if self.n > 1 {
                (self.m2 / (self.n - 1) as f64).sqrt()
            } else {
                0.0
            },
            min_m: self.min,
            max_m: self.max,
        }
    }
}

/// How a stop for a stale mapping heartbeat is worded.
const MAPPING_STALLED: &str = "mapping loop stalled";

/// The control loop.
pub struct ControlWorker {
    pub controller: Controller,
    feed: ControlFeed,
    flags: Arc<DeviceFlags>,
    health: Arc<Health>,
    cmd_tx: LatestSender<VelocityCommand>,
    scan: Option<Arc<LaserScan>>,
    sonar: Vec<Option<SonarReading>>,
    bumpers: Bumpers,
    odometry: Option<Odometry>,
    /// The newest battery report, and whether it has stopped the robot.
    pub battery: Option<BatteryState>,
    battery_low: bool,
    /// The mapping loop's heartbeat older than this stops the robot.
    pub mapping_stale: Duration,
    pub stats: LoopStats,
    pub period: Duration,
    pub last: Option<ControlOutput>,
    follow: WallStatsBuilder,
    pub safety_stops: u64,
    /// Ticks stopped because the mapping loop's heartbeat was stale.
    pub mapping_stall_stops: u64,
    pub bumper_hits: u64,
    last_bumped: bool,
    /// Exploration's links, when a planner runs.
    nav: Option<ControlNav>,
}

/// The control loop's links to the planner: the pose from mapping, the
/// plans, and the stuck count back.
struct ControlNav {
    pose: LatestReceiver<PoseEstimate>,
    estimate: Option<PoseEstimate>,
    plans: LatestReceiver<Arc<Plan>>,
    plan: Option<Arc<Plan>>,
    feedback: LatestSender<ControlFeedback>,
    stuck_sent: u64,
}

impl ControlWorker {
    pub fn new(
        controller: Controller,
        feed: ControlFeed,
        flags: Arc<DeviceFlags>,
        health: Arc<Health>,
        cmd_tx: LatestSender<VelocityCommand>,
        period: Duration,
    ) -> ControlWorker {
        ControlWorker {
            controller,
            feed,
            flags,
            health,
            cmd_tx,
            scan: None,
            sonar: vec![],
            bumpers: Bumpers::default(),
            odometry: None,
            battery: None,
            battery_low: false,
            mapping_stale: (period * 10).max(Duration::from_secs(1)),
            stats: LoopStats::default(),
            period,
            last: None,
            follow: WallStatsBuilder::default(),
            safety_stops: 0,
            mapping_stall_stops: 0,
            bumper_hits: 0,
            last_bumped: false,
            nav: None,
        }
    }

    /// Follows the planner's plans: poses from mapping, plans in, the
    /// stuck count out.
    pub fn with_explore(
        mut self,
        pose: LatestReceiver<PoseEstimate>,
        plans: LatestReceiver<Arc<Plan>>,
        feedback: LatestSender<ControlFeedback>,
    ) -> ControlWorker {
        self.nav = Some(ControlNav {
            pose,
            estimate: None,
            plans,
            plan: None,
            feedback,
            stuck_sent: 0,
        });
        self
    }

    /// Exploration's phase as the newest plan says, when a planner runs.
    pub fn explore_state(&self) -> Option<ExploreState> {
        let nav = self.nav.as_ref()?;
        Some(
            nav.plan
                .as_ref()
                .map_or(ExploreState::Starting, |p| p.state),
        )
    }

    /// Exploration is done and the robot stands still at its end.
    pub fn explored(&self) -> bool {
        let standing = self
            .odometry
            .is_some_and(|o| o.v_mps.abs() < 0.01 && o.omega_radps.abs() < 0.05);
        standing
            && matches!(
                self.last.as_ref().map(|o| &o.mode),
                Some(ControlMode::Explored)
            )
    }

    /// What stops motion right now, if anything.
    fn fault(&self, now: Stamp) -> Option<String> {
        if self.battery_low {
            let v = self.battery.map_or(f32::NAN, |b| b.volts);
            return Some(format!(
                "battery low: {v:.1} V (stops below {:.1} V)",
                self.controller.config().low_battery_stop_v
            ));
        }
        if !self.flags.is_up(Device::Base) {
            return Some("base down".into());
        }
        if !self.flags.is_up(Device::Laser) {
            return Some("laser down".into());
        }
        if self.health.mapping_failed.load(Ordering::Acquire) {
            return Some("mapping failed".into());
        }
        let age = self.health.age(Beat::Mapping, now);
        (age > self.mapping_stale).then(|| format!("{MAPPING_STALLED} for {} ms", age.as_millis()))
    }

    /// One tick: newest data in, one command out.
    pub fn tick(&mut self, now: Stamp) -> ControlOutput {
        let started = Instant::now();
        if let Some(s) = self.feed.scan.take() {
            self.scan = Some(s);
        }
        if let Some(o) = self.feed.odometry.take() {
            self.odometry = Some(o);
        }
        if let Some(b) = self.feed.bumpers.take() {
            self.bumpers = b;
        }
        if let Some(b) = self.feed.battery.take() {
            self.battery = Some(b);
            let stop_v = self.controller.config().low_battery_stop_v;
            let v = f64::from(b.volts);
            // Latched: a sagging battery recovers a little at rest.
            if stop_v > 0.0 && v < stop_v && !self.battery_low {
                self.battery_low = true;
                tracing::warn!(volts = v, stop_v, "battery low: the robot stops");
            } else if self.battery_low && (stop_v <= 0.0 || v >= stop_v + 0.5) {
                self.battery_low = false;
                tracing::info!(volts = v, "battery charged again: driving on");
            }
        }
        for sweep in self.feed.sonar.try_iter() {
            for r in &sweep.readings {
                let i = r.index as usize;
                if self.sonar.len() <= i {
                    self.sonar.resize(i + 1, None);
                }
                self.sonar[i] = Some(*r);
            }
        }
        let sonar: Vec<SonarReading> = self.sonar.iter().flatten().copied().collect();
        let fault = self.fault(now);
        if fault
            .as_deref()
            .is_some_and(|f| f.starts_with(MAPPING_STALLED))
        {
            self.mapping_stall_stops += 1;
        }
        let velocity = self
            .odometry
            .map(|o| VelocityCommand {
                v_mps: o.v_mps,
                omega_radps: o.omega_radps,
            })
            .unwrap_or(VelocityCommand::STOP);
        let odom_pose = self.odometry.map(|o| o.pose);
        if let Some(nav) = &mut self.nav {
            if let Some(e) = nav.pose.take() {
                nav.estimate = Some(e);
            }
            if let Some(p) = nav.plans.take() {
                nav.plan = Some(p);
            }
        }
        let guidance = match &self.nav {
            Some(nav) => Guidance {
                odom_pose,
                map_pose: nav.estimate.map(|e| e.at_odometry(odom_pose)),
                plan: nav.plan.as_deref(),
            },
            None => Guidance {
                odom_pose,
                ..Guidance::default()
            },
        };
        let out = self.controller.step(&ControlInputs {
            now,
            laser: self.scan.as_deref(),
            sonar: &sonar,
            bumpers: self.bumpers,
            velocity,
            fault: fault.as_deref(),
            guidance,
        });
        self.cmd_tx.send(out.cmd);
        if let Some(nav) = &mut self.nav {
            let stuck = self.controller.stuck_events();
            if stuck > nav.stuck_sent {
                nav.stuck_sent = stuck;
                nav.feedback.send(ControlFeedback {
                    stuck_events: stuck,
                });
            }
        }
        match &out.mode {
            ControlMode::Follow => {
                if let Some(d) = out.d_right_m {
                    self.follow.add(d);
                }
            }
            ControlMode::Stop(_) => self.safety_stops += 1,
            _ => {}
        }
        if self.bumpers.any() && !self.last_bumped {
            self.bumper_hits += 1;
        }
        self.last_bumped = self.bumpers.any();
        self.health.beat(Beat::Control, now);
        self.last = Some(out.clone());
        if self.nav.is_some() && !self.health.explored.load(Ordering::Relaxed) && self.explored() {
            self.health.explored.store(true, Ordering::Release);
            tracing::info!("exploration done: standing at the start");
        }
        self.stats.record(started.elapsed(), self.period);
        out
    }

    /// The followed-wall distance statistics so far.
    pub fn wall_stats(&self) -> WallStats {
        self.follow.report()
    }
}
