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
use crate::hal::device::Session;
use crate::hal::driver::{self, DriverConfig, DriverCounters, DriverIo};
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
    pub laser: Receiver<lms2xx::Event>,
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

/// Where one device's link comes from.
enum Port {
    Serial(String, u32),
    Memory(Option<MemLink>),
}

impl Drivers {
    /// The two drivers' futures over `links`, publishing into the returned
    /// channels, the base taking commands from `commands`, both stopping
    /// (with their shutdown sequences) when `shutdown` turns true.
    pub fn futures(
        cfg: &Config,
        links: Links,
        commands: LatestReceiver<VelocityCommand>,
        shutdown: watch::Receiver<bool>,
        clock: Arc<dyn Clock>,
    ) -> (Drivers, DriverEvents) {
        let (base_tx, base_rx) = bounded::<rflex::Event>(4096);
        let (laser_tx, laser_rx) = bounded::<lms2xx::Event>(1024);
        let base_io = rflex::DriverIo {
            events: base_tx,
            commands: Some(commands),
            shutdown: shutdown.clone(),
            clock: clock.clone(),
            counters: Arc::new(DriverCounters::default()),
        };
        let laser_io = lms2xx::DriverIo {
            events: laser_tx,
            commands: None,
            shutdown,
            clock,
            counters: Arc::new(DriverCounters::default()),
        };
        let (base_port, laser_port) = match links {
            Links::Serial { base, laser } => (
                Port::Serial(base.to_string_lossy().to_string(), rflex::BAUD),
                // The session probes and sets the rate; a unit starts at 9600.
                Port::Serial(laser.to_string_lossy().to_string(), 9600),
            ),
            Links::Memory { base, laser } => (Port::Memory(Some(base)), Port::Memory(Some(laser))),
        };
        (
            Drivers {
                base: drive("base", base_port, cfg.base.clone(), base_io),
                laser: drive("laser", laser_port, laser_driver_config(cfg), laser_io),
            },
            DriverEvents {
                base: base_rx,
                laser: laser_rx,
            },
        )
    }
}

/// One driver over its port, logging how it ended. An in-memory link opens
/// once: a link that is gone stays gone, so the driver gives up after a few
/// attempts instead of retrying for ever.
fn drive<S, C>(what: &'static str, port: Port, mut cfg: DriverConfig<C>, io: DriverIo<S>) -> IoTask
where
    S: Session + From<C> + Send + 'static,
    C: Clone + Send + Sync + 'static,
    S::Command: Send,
    DriverIo<S>: Send,
{
    match port {
        Port::Serial(path, baud) => Box::pin(report(
            what,
            driver::run(
                move || {
                    let p = path.clone();
                    async move { open_serial(&p, baud) }
                },
                cfg,
                io,
            ),
        )),
        Port::Memory(mut link) => {
            cfg.max_reopen_attempts = Some(3);
            Box::pin(report(
                what,
                driver::run(
                    move || {
                        let l = link.take();
                        async move { l.ok_or_else(|| gone(what)) }
                    },
                    cfg,
                    io,
                ),
            ))
        }
    }
}

fn gone(what: &str) -> std::io::Error {
    std::io::Error::new(std::io::ErrorKind::NotFound, format!("{what} link gone"))
}

async fn report<S>(
    what: &'static str,
    f: impl Future<Output = std::io::Result<driver::DriverSummary<S>>>,
) {
    match f.await {
        Ok(s) => info!(
            reconnects = s.reconnects,
            clean = s.stopped_cleanly,
            "{what} driver stopped"
        ),
        Err(e) => error!(error = %e, "{what} driver failed"),
    }
}

/// The laser driver's settings from the config.
fn laser_driver_config(cfg: &Config) -> lms2xx::DriverConfig {
    let l = &cfg.laser;
    lms2xx::DriverConfig {
        session: lms2xx::SessionConfig {
            baud: l.baud,
            probe_500k: l.probe_500k,
            variant: l.variant,
            unit: l.unit,
            mount: l.mount,
            stall_periods: l.stall_periods,
            restore_9600_on_shutdown: l.restore_9600_on_shutdown,
            ..lms2xx::SessionConfig::default()
        },
        ..lms2xx::DriverConfig::default()
    }
}
