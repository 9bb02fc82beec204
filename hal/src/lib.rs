//! Hardware abstraction for fusemap: the RFLEX base of a Magellan Pro and
//! the SICK LMS 2xx laser, as codecs, sans-IO sessions, one driver and mock
//! devices.
//!
//! Every device is split the same way (`hal/README.md` shows how a third
//! one is added):
//!
//! - `frame`: bytes ⇄ frames, sans-IO, bounded, resynchronising after
//!   garbage;
//! - `message`: frames ⇄ typed messages, device units ⇄ SI units;
//! - `session`: the protocol as a state machine with time as an input,
//!   implementing [`device::Session`]: bytes and times in,
//!   [`device::Action`]s and [`device::Event`]s (`Up`, `Down`, `Warning`,
//!   `Data`) out;
//! - `mock` (feature `mock`): a simulated device speaking the same codec from
//!   the other end of the link.
//!
//! One generic driver, `driver::run` (feature `tokio`), runs any session over
//! a `transport::Link` (a serial port, a pty or an in-memory link): it opens,
//! initialises, watches, reopens with backoff, restarts a failed session and
//! shuts down. It is the only code here with I/O.
//!
//! - [`rflex`]: the RWI/iRobot RFLEX controller of the Magellan Pro (base
//!   odometry, velocity, brake, sonar, bumpers, IR, battery);
//!   `firmware-notes/rflex.md`, `firmware-notes/magellan-pro.md`.
//! - [`lms2xx`]: the SICK LMS 2xx laser (LMS 291) telegram protocol;
//!   `firmware-notes/lms291.md`.
//!
//! What the rest of a program sees is in [`sample`]: SI units with
//! timestamps, never bytes.
//!
//! Features: `tokio` (the driver, the transports, the tokio clock) and
//! `mock` (the mock devices, the `world` they measure, their noise); both
//! on by default. Without them the crate is the sans-IO core alone.

#![warn(missing_docs)]

pub mod clock;
pub mod device;
#[cfg(feature = "tokio")]
pub mod driver;
pub mod latest;
pub mod lms2xx;
#[cfg(feature = "mock")]
pub mod mock;
pub mod rflex;
#[cfg(feature = "mock")]
pub mod rng;
pub mod sample;
#[cfg(feature = "tokio")]
mod shutdown;
#[cfg(feature = "tokio")]
pub mod transport;
#[cfg(feature = "mock")]
pub mod world;

pub use sample::{
    BatteryState, BeamStatus, Bumpers, LaserScan, Odometry, Pose2, SonarReading, SonarStatus,
    SonarSweep, Stamp, VelocityCommand,
};

/// The README's example, compiled as a doctest so it cannot rot.
#[cfg(all(doctest, feature = "tokio"))]
#[doc = include_str!("../README.md")]
pub struct ReadmeDoctests;
