//! The router between the drivers and the loops.
//!
//! Owns the fan-out of driver events: scans, sonar sweeps and odometry go to
//! the mapping loop's bounded queue; the newest scan, odometry and bumpers go
//! to the control loop through latest-value channels (only the newest
//! matters there), sonar sweeps through a small bounded queue; device up /
//! down and faults set shared flags the control loop's safety reads. Every
//! message that does not fit is dropped and counted; nothing ever blocks a
//! driver. Lock-free: crossbeam channels and atomics only.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

use crossbeam_channel::{bounded, Receiver, Sender, TrySendError};

use crate::hal::latest::{latest, LatestReceiver, LatestSender};
use crate::hal::sample::{BatteryState, Bumpers, LaserScan, Odometry, SonarSweep};

/// Which device an event is about.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Device {
    /// The RFLEX base (odometry, sonar, bumpers).
    Base,
    /// The LMS laser.
    Laser,
}

impl Device {
    pub fn name(self) -> &'static str {
        match self {
            Device::Base => "base",
            Device::Laser => "laser",
        }
    }
}

/// What the drivers report, in the daemon's terms.
#[derive(Clone, Debug)]
pub enum SensorEvent {
    Odometry(Odometry),
    Scan(Arc<LaserScan>),
    Sonar(Arc<SonarSweep>),
    Bumpers(Bumpers),
    Battery(BatteryState),
    /// Initialised and delivering data.
    Up(Device),
    /// Lost (unplugged, silent, stalled): motion must stop.
    Down(Device, String),
    /// Something worth logging that does not stop motion.
    Warning(Device, String),
}

/// What the mapping loop receives.
#[derive(Clone, Debug)]
pub enum MapInput {
    Odometry(Odometry),
    Scan(Arc<LaserScan>),
    Sonar(Arc<SonarSweep>),
}

/// Device health flags shared by the router, the control loop and status.
#[derive(Debug, Default)]
pub struct DeviceFlags {
    pub base_up: AtomicBool,
    pub laser_up: AtomicBool,
    /// Times each device went down.
    pub base_downs: AtomicU64,
    pub laser_downs: AtomicU64,
}

impl DeviceFlags {
    pub fn is_up(&self, d: Device) -> bool {
        match d {
            Device::Base => self.base_up.load(Ordering::Acquire),
            Device::Laser => self.laser_up.load(Ordering::Acquire),
        }
    }

    fn set(&self, d: Device, up: bool) {
        let (flag, downs) = match d {
            Device::Base => (&self.base_up, &self.base_downs),
            Device::Laser => (&self.laser_up, &self.laser_downs),
        };
        let was = flag.swap(up, Ordering::AcqRel);
        if was && !up {
            downs.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// Counts of what the router had to drop.
#[derive(Debug, Default)]
pub struct RouterCounters {
    pub map_dropped: AtomicU64,
    pub control_sonar_dropped: AtomicU64,
    pub routed: AtomicU64,
}

/// The control loop's inputs.
pub struct ControlFeed {
    pub scan: LatestReceiver<Arc<LaserScan>>,
    pub odometry: LatestReceiver<Odometry>,
    pub bumpers: LatestReceiver<Bumpers>,
    pub battery: LatestReceiver<BatteryState>,
    pub sonar: Receiver<Arc<SonarSweep>>,
}

/// The router: one per daemon.
pub struct Router {
    map_tx: Sender<MapInput>,
    scan_tx: LatestSender<Arc<LaserScan>>,
    odom_tx: LatestSender<Odometry>,
    bump_tx: LatestSender<Bumpers>,
    sonar_tx: Sender<Arc<SonarSweep>>,
    battery_tx: LatestSender<BatteryState>,
    pub flags: Arc<DeviceFlags>,
    pub counters: Arc<RouterCounters>,
}

/// Everything a router feeds.
pub struct RouterOutputs {
    pub map: Receiver<MapInput>,
    pub control: ControlFeed,
}

impl Router {
    /// A router with a mapping queue of `map_capacity` messages.
    pub fn new(map_capacity: usize) -> (Router, RouterOutputs) {
        let (map_tx, map_rx) = bounded(map_capacity.max(8));
        let (scan_tx, scan_rx) = latest();
        let (odom_tx, odom_rx) = latest();
        let (bump_tx, bump_rx) = latest();
        let (sonar_tx, sonar_rx) = bounded(8);
        let (battery_tx, battery_rx) = latest();
        (
            Router {
                map_tx,
                scan_tx,
                odom_tx,
                bump_tx,
                sonar_tx,
                battery_tx,
                flags: Arc::new(DeviceFlags::default()),
                counters: Arc::new(RouterCounters::default()),
            },
            RouterOutputs {
                map: map_rx,
                control: ControlFeed {
                    scan: scan_rx,
                    odometry: odom_rx,
                    bumpers: bump_rx,
                    battery: battery_rx,
                    sonar: sonar_rx,
                },
            },
        )
    }

    fn to_map(&self, m: MapInput) {
        if let Err(TrySendError::Full(_)) = self.map_tx.try_send(m) {
            let n = self.counters.map_dropped.fetch_add(1, Ordering::Relaxed) + 1;
            if n.is_power_of_two() {
                tracing::warn!(
                    dropped = n,
                    "mapping queue full: the mapping loop is behind"
                );
            }
        }
    }

    /// Routes one event; never blocks.
    pub fn route(&self, ev: SensorEvent) {
        self.counters.routed.fetch_add(1, Ordering::Relaxed);
        match ev {
            SensorEvent::Odometry(o) => {
                self.odom_tx.send(o);
                self.to_map(MapInput::Odometry(o));
            }
            SensorEvent::Scan(s) => {
                self.scan_tx.send(s.clone());
                self.to_map(MapInput::Scan(s));
            }
            SensorEvent::Sonar(s) => {
                if let Err(TrySendError::Full(_)) = self.sonar_tx.try_send(s.clone()) {
                    self.counters
                        .control_sonar_dropped
                        .fetch_add(1, Ordering::Relaxed);
                }
                self.to_map(MapInput::Sonar(s));
            }
            SensorEvent::Bumpers(b) => self.bump_tx.send(b),
            SensorEvent::Battery(b) => self.battery_tx.send(b),
            SensorEvent::Up(d) => {
                tracing::info!(device = d.name(), "device up");
                self.flags.set(d, true);
            }
            SensorEvent::Down(d, why) => {
                tracing::warn!(device = d.name(), reason = %why, "device down: motion stops");
                self.flags.set(d, false);
            }
            SensorEvent::Warning(d, what) => {
                tracing::warn!(device = d.name(), %what, "device warning")
            }
        }
    }
}

/// The daemon's view of an RFLEX driver event.
pub fn from_base(e: crate::hal::rflex::Event) -> Option<SensorEvent> {
    use crate::hal::device::Event;
    use crate::hal::rflex::Sample;
    Some(match e {
        Event::Data(Sample::Odometry(o)) => SensorEvent::Odometry(o),
        Event::Data(Sample::Sonar(s)) => SensorEvent::Sonar(Arc::new(s)),
        Event::Data(Sample::Bumpers(b)) => SensorEvent::Bumpers(b),
        Event::Data(Sample::Battery(b)) => SensorEvent::Battery(b),
        Event::Up(_) => SensorEvent::Up(Device::Base),
        Event::Down(f) => SensorEvent::Down(Device::Base, f.to_string()),
        Event::Warning(f) => SensorEvent::Warning(Device::Base, f.to_string()),
    })
}

/// The daemon's view of an LMS driver event. The session says which faults
/// stop motion (`Down`) and which do not (`Warning`: a NAK, a status byte;
/// scans may still flow, and the control loop's staleness check stops the
/// robot if they do not).
pub fn from_laser(e: crate::hal::lms2xx::Event) -> Option<SensorEvent> {
    use crate::hal::device::Event;
    Some(match e {
        Event::Data(s) => SensorEvent::Scan(Arc::new(s)),
        Event::Up(_) => SensorEvent::Up(Device::Laser),
        Event::Down(f) => SensorEvent::Down(Device::Laser, f.to_string()),
        Event::Warning(f) => SensorEvent::Warning(Device::Laser, f.to_string()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hal::sample::{Pose2, Stamp};

    fn scan(t: i64) -> Arc<LaserScan> {
        Arc::new(LaserScan {
            stamp: Stamp(t),
            mount: Pose2::IDENTITY,
            angle_min_rad: 0.0,
            angle_increment_rad: 0.1,
            max_range_m: 8.0,
            ranges_m: vec![1.0],
            status: vec![crate::hal::sample::BeamStatus::Valid],
        })
    }

    #[test]
    fn control_sees_the_newest_scan_and_mapping_sees_all_until_full() {
        let (r, out) = Router::new(8);
        for t in 0..20 {
            r.route(SensorEvent::Scan(scan(t)));
        }
        assert_eq!(out.control.scan.take().map(|s| s.stamp), Some(Stamp(19)));
        let got: Vec<_> = out.map.try_iter().collect();
        assert_eq!(got.len(), 8);
        assert_eq!(r.counters.map_dropped.load(Ordering::Relaxed), 12);
    }

    #[test]
    fn device_flags_follow_up_and_down() {
        let (r, _out) = Router::new(8);
        assert!(!r.flags.is_up(Device::Laser));
        r.route(SensorEvent::Up(Device::Laser));
        assert!(r.flags.is_up(Device::Laser));
        r.route(SensorEvent::Down(Device::Laser, "stalled".into()));
        assert!(!r.flags.is_up(Device::Laser));
        assert_eq!(r.flags.laser_downs.load(Ordering::Relaxed), 1);
    }
}
