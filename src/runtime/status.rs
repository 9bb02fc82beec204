//! What the daemon tells the service manager and the log about itself.
//!
//! Owns the systemd notifications after start-up: `READY=1` once both
//! devices are initialised, `WATCHDOG=1` only while every loop's heartbeat
//! is fresh, and the `STATUS=` line (devices, the controller's mode, the
//! pose the mapping loop published, the battery), sent at once whenever the
//! devices or the mode change and refreshed every couple of seconds for
//! the pose. Runs inside the control loop's tick, after the controller:
//! cheap, never blocks (the notifier's socket is non-blocking).

use std::sync::Arc;
use std::time::Duration;

use tracing::info;

use super::health::Health;
use super::hub::{Device, DeviceFlags};
use super::notify::Notifier;
use super::workers::PoseEstimate;
use crate::control::ControlMode;
use crate::hal::latest::LatestReceiver;
use crate::hal::sample::{BatteryState, Stamp};

/// How often the STATUS line is refreshed when nothing but the pose changed.
const REFRESH: Duration = Duration::from_secs(2);

/// The status step.
pub struct StatusWorker {
    notifier: Arc<Notifier>,
    flags: Arc<DeviceFlags>,
    health: Arc<Health>,
    battery: LatestReceiver<BatteryState>,
    pose: LatestReceiver<PoseEstimate>,
    /// The newest of each.
    pub last_battery: Option<BatteryState>,
    pub last_pose: Option<PoseEstimate>,
    ready_sent: bool,
    /// Devices and mode as last sent, and when.
    last_key: String,
    last_sent: Option<Stamp>,
    watchdog_limit: Duration,
    /// STATUS lines sent.
    pub sent: u64,
}

impl StatusWorker {
    pub fn new(
        notifier: Arc<Notifier>,
        flags: Arc<DeviceFlags>,
        health: Arc<Health>,
        battery: LatestReceiver<BatteryState>,
        pose: LatestReceiver<PoseEstimate>,
        watchdog_limit: Duration,
    ) -> StatusWorker {
        StatusWorker {
            notifier,
            flags,
            health,
            battery,
            pose,
            last_battery: None,
            last_pose: None,
            ready_sent: false,
            last_key: String::new(),
            last_sent: None,
            watchdog_limit,
            sent: 0,
        }
    }

    /// Sends a STATUS line now (start-up and shutdown phases).
    pub fn say(&self, text: &str) {
        self.notifier.status(text);
    }

    /// True once both devices have been up.
    pub fn ready(&self) -> bool {
        self.ready_sent
    }

    /// One step, after the control tick that chose `mode`.
    pub fn tick(&mut self, now: Stamp, mode: &ControlMode) {
        if let Some(b) = self.battery.take() {
            self.last_battery = Some(b);
        }
        if let Some(p) = self.pose.take() {
            self.last_pose = Some(p);
        }
        let (base, laser) = (
            self.flags.is_up(Device::Base),
            self.flags.is_up(Device::Laser),
        );
        if base && laser && !self.ready_sent {
            self.ready_sent = true;
            self.notifier.ready();
            info!("both devices initialised: mapping and driving");
        }
        if self.ready_sent && self.health.all_fresh(now, self.watchdog_limit) {
            self.notifier.watchdog();
        }
        let up = |u: bool| if u { "up" } else { "DOWN" };
        let key = format!("base {}, laser {}, mode {mode:?}", up(base), up(laser));
        let due = self.last_sent.is_none_or(|t| now.since(t) >= REFRESH);
        if key != self.last_key || due {
            let mut text = key.clone();
            if let Some(p) = &self.last_pose {
                text.push_str(&format!(
                    ", pose {:.2} {:.2} {:.0}°{}",
                    p.pose.x_m,
                    p.pose.y_m,
                    p.pose.theta_rad.to_degrees(),
                    if p.poor_match { " (poor match)" } else { "" }
                ));
            }
            if let Some(b) = &self.last_battery {
                text.push_str(&format!(", battery {:.1} V", b.volts));
            }
            self.notifier.status(&text);
            self.sent += 1;
            self.last_key = key;
            self.last_sent = Some(now);
        }
    }
}
