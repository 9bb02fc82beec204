//! What the daemon tells the service manager and the log about itself.
//!
//! Owns the systemd notifications after start-up: `READY=1` once both
//! devices are initialised, `WATCHDOG=1` only while every loop's heartbeat
//! is fresh, and the `STATUS=` line (devices, the controller's mode, the
//! pose the mapping loop published, the battery voltage), sent at once whenever the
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
use crate::control::{ControlMode, ExploreState};
use crate::hal::latest::LatestReceiver;
use crate::hal::sample::{BatteryState, Stamp};

/// How often the STATUS line is refreshed when nothing but the pose changed.
const REFRESH: Duration = Duration::from_secs(2);

/// The status step.
pub struct StatusWorker {
    notifier: Arc<Notifier>,
    flags: Arc<DeviceFlags>,
    health: Arc<Health>,
    pose: LatestReceiver<PoseEstimate>,
    /// The newest pose the mapping loop published.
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
        pose: LatestReceiver<PoseEstimate>,
        watchdog_limit: Duration,
    ) -> StatusWorker {
        StatusWorker {
            notifier,
            flags,
            health,
            pose,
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

    /// One step, after the control tick that chose `mode`, with the newest
    /// battery report the control loop has and exploration's phase (when
    /// the robot explores: "explored" once it is done).
    pub fn tick(
        &mut self,
        now: Stamp,
        mode: &ControlMode,
        battery: Option<&BatteryState>,
        explore: Option<ExploreState>,
    ) {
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
        let mut key = format!("base {}, laser {}, mode {mode:?}", up(base), up(laser));
        if let Some(e) = explore {
            key.push_str(", ");
            key.push_str(e.word());
        }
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
            if let Some(b) = battery {
                text.push_str(&format!(", battery {:.1} V", b.volts));
            }
            self.notifier.status(&text);
            self.sent += 1;
            self.last_key = key;
            self.last_sent = Some(now);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::StopReason;
    use crate::hal::latest::latest;
    use std::os::unix::net::UnixDatagram;

    fn received(sock: &UnixDatagram) -> Vec<String> {
        let mut out = Vec::new();
        let mut buf = [0u8; 512];
        while let Ok(n) = sock.recv(&mut buf) {
            out.push(String::from_utf8_lossy(&buf[..n]).to_string());
        }
        out
    }

    #[test]
    fn status_goes_out_at_once_on_a_device_or_mode_change_and_is_refreshed_otherwise() {
        let path = std::env::temp_dir().join(format!("fusemap-status-{}.sock", std::process::id()));
        let _ = std::fs::remove_file(&path);
        let sock = UnixDatagram::bind(&path).expect("bind");
        sock.set_nonblocking(true).expect("nonblocking");
        let notifier = Arc::new(Notifier::new(path.to_str()));
        let flags = Arc::new(DeviceFlags::default());
        let ms = |m: i64| Stamp(m * 1_000_000);
        let health = Arc::new(Health::new(ms(0)));
        let (_pose_tx, pose_rx) = latest::<PoseEstimate>();
        let mut st = StatusWorker::new(
            notifier,
            flags.clone(),
            health,
            pose_rx,
            Duration::from_millis(500),
        );
        let stop = ControlMode::Stop(StopReason::NoData);
        st.tick(ms(0), &stop, None, None);
        let first = received(&sock);
        assert_eq!(first.len(), 1, "{first:?}");
        assert!(first[0].contains("base DOWN, laser DOWN"), "{first:?}");
        st.tick(ms(50), &stop, None, None);
        assert!(received(&sock).is_empty(), "nothing changed");
        flags
            .base_up
            .store(true, std::sync::atomic::Ordering::Release);
        flags
            .laser_up
            .store(true, std::sync::atomic::Ordering::Release);
        st.tick(ms(100), &ControlMode::Follow, None, None);
        let up = received(&sock);
        assert!(up.iter().any(|m| m == "READY=1"), "{up:?}");
        assert!(
            up.iter()
                .any(|m| m.contains("base up, laser up, mode Follow")),
            "{up:?}"
        );
        st.tick(ms(150), &ControlMode::Avoid, None, None);
        let avoid = received(&sock);
        assert!(avoid.iter().any(|m| m.contains("mode Avoid")), "{avoid:?}");
        st.tick(ms(200), &ControlMode::Avoid, None, None);
        assert!(
            received(&sock).iter().all(|m| !m.starts_with("STATUS=")),
            "no STATUS without a change"
        );
        let battery = BatteryState {
            stamp: ms(2000),
            volts: 12.3,
            brake_engaged: false,
        };
        st.tick(ms(2200), &ControlMode::Avoid, Some(&battery), None);
        let refresh = received(&sock);
        assert!(
            refresh.iter().any(|m| m.contains("battery 12.3 V")),
            "refreshed after 2 s: {refresh:?}"
        );
        // Exploring, then done: the change goes out at once, saying so.
        st.tick(
            ms(2250),
            &ControlMode::Navigate,
            Some(&battery),
            Some(ExploreState::Exploring),
        );
        let exploring = received(&sock);
        assert!(
            exploring
                .iter()
                .any(|m| m.contains("mode Navigate, exploring")),
            "{exploring:?}"
        );
        st.tick(
            ms(2300),
            &ControlMode::Explored,
            Some(&battery),
            Some(ExploreState::Explored),
        );
        let done = received(&sock);
        assert!(
            done.iter().any(|m| m.contains("mode Explored, explored")),
            "{done:?}"
        );
        let _ = std::fs::remove_file(&path);
    }
}
