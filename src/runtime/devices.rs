//! The daemon's two devices: which byte links they use and how their
//! drivers are started. The only place in the daemon that knows the HAL's
//! driver API.
//!
//! Owns [`Links`] (serial ports on the robot, in-memory links to the mock
//! devices in simulation: the one thing besides the clock that differs
//! between the two) and [`Drivers::futures`], which builds both drivers'
//! futures for whichever I/O runtime the executor runs them on. The
//! drivers publish into bounded channels that the router drains; they never
//! block on them.

use std::future::Future;
use std::path::PathBuf;
use std::pin::Pin;
use std::sync::Arc;

use crossbeam_channel::{bounded, Receiver};
use tokio::sync::watch;
use tracing::{error, info};

use super::hub::{from_base, from_laser, SensorEvent};
use crate::config::Config;
use crate::hal::clock::Clock;
use crate::hal::latest::LatestReceiver;
use crate::hal::sample::VelocityCommand;
use crate::hal::transport::{open_serial, MemLink};
use crate::hal::{lms2xx, rflex};

/// A future the I/O runtime runs (drivers, and the mock devices in
/// simulation).
pub type IoTask = Pin<Box<dyn Future<Output = ()> + Send + 'static>>;

/// Where the devices are.
pub enum Links {
    /// Serial ports (the robot): reopened with backoff when they vanish.
    Serial { base: PathBuf, laser: PathBuf },
    /// In-memory links to mock devices (simulation, tests): each opens
    /// once; a link that is gone stays gone (the driver gives up after a
    /// few attempts).
    Memory { base: MemLink, laser: MemLink },
}

/// The events both drivers publish, for the router.
pub struct DriverEvents {
    pub base: Receiver<rflex::Event>,
    pub laser: Receiver<lms2xx::driver::LmsEvent>,
}

impl DriverEvents {
    /// Everything published so far, in the daemon's terms (base first).
    pub fn drain(&self) -> impl Iterator<Item = SensorEvent> + '_ {
        self.base
            .try_iter()
            .filter_map(from_base)
            .chain(self.laser.try_iter().filter_map(from_laser))
    }
}

/// Both drivers, ready to be run.
pub struct Drivers {
    pub base: IoTask,
    pub laser: IoTask,
}

impl Drivers {
    /// The two drivers' futures over `links`, publishing into the returned
    /// channels, taking commands from `commands`, stopping (with their
    /// shutdown sequences) when `shutdown` turns true.
    pub fn futures(
        cfg: &Config,
        links: Links,
        commands: LatestReceiver<VelocityCommand>,
        shutdown: watch::Receiver<bool>,
        clock: Arc<dyn Clock>,
    ) -> (Drivers, DriverEvents) {
        let (base_tx, base_rx) = bounded::<rflex::Event>(4096);
        let (laser_tx, laser_rx) = bounded::<lms2xx::driver::LmsEvent>(1024);
        let base_io = rflex::DriverIo {
            events: base_tx,
            commands,
            shutdown: shutdown.clone(),
            clock: clock.clone(),
            counters: Arc::new(rflex::driver::DriverCounters::default()),
        };
        let laser_io = lms2xx::driver::DriverIo {
            events: laser_tx,
            shutdown,
            clock,
            counters: Arc::new(lms2xx::driver::DriverCounters::default()),
        };
        let mut base_cfg = cfg.base.clone();
        let mut laser_cfg = laser_driver_config(cfg);
        let (base, laser): (IoTask, IoTask) = match links {
            Links::Serial { base, laser } => {
                let (bp, lp) = (
                    base.to_string_lossy().to_string(),
                    laser.to_string_lossy().to_string(),
                );
                (
                    Box::pin(report_base(rflex::driver::run(
                        move || {
                            let p = bp.clone();
                            async move { open_serial(&p, rflex::driver::RFLEX_BAUD) }
                        },
                        base_cfg,
                        base_io,
                    ))),
                    Box::pin(report_laser(lms2xx::driver::run(
                        move || {
                            let p = lp.clone();
                            async move { open_serial(&p, 9600) }
                        },
                        laser_cfg,
                        laser_io,
                    ))),
                )
            }
            Links::Memory { base, laser } => {
                base_cfg.max_reopen_attempts = Some(3);
                laser_cfg.max_reopen_attempts = Some(3);
                let (mut b, mut l) = (Some(base), Some(laser));
                (
                    Box::pin(report_base(rflex::driver::run(
                        move || {
                            let link = b.take();
                            async move { link.ok_or_else(|| gone("base")) }
                        },
                        base_cfg,
                        base_io,
                    ))),
                    Box::pin(report_laser(lms2xx::driver::run(
                        move || {
                            let link = l.take();
                            async move { link.ok_or_else(|| gone("laser")) }
                        },
                        laser_cfg,
                        laser_io,
                    ))),
                )
            }
        };
        (
            Drivers { base, laser },
            DriverEvents {
                base: base_rx,
                laser: laser_rx,
            },
        )
    }
}

fn gone(what: &str) -> std::io::Error {
    std::io::Error::new(std::io::ErrorKind::NotFound, format!("{what} link gone"))
}

async fn report_base(f: impl Future<Output = std::io::Result<rflex::driver::DriverSummary>>) {
    match f.await {
        Ok(s) => info!(reconnects = s.reconnects, "base driver stopped"),
        Err(e) => error!(error = %e, "base driver failed"),
    }
}

async fn report_laser(f: impl Future<Output = std::io::Result<lms2xx::driver::DriverSummary>>) {
    match f.await {
        Ok(s) => info!(clean = s.stopped_cleanly, "laser driver stopped"),
        Err(e) => error!(error = %e, "laser driver failed"),
    }
}

/// The laser driver's settings from the config.
fn laser_driver_config(cfg: &Config) -> lms2xx::driver::DriverConfig {
    let l = &cfg.laser;
    lms2xx::driver::DriverConfig {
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
        ..lms2xx::driver::DriverConfig::default()
    }
}
