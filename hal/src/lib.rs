//! Hardware abstraction layer for fusemap.
//!
//! Two device families, each split the same way (see `../shared/STYLE.md` and
//! `firmware-notes/`): a sans-IO `frame` codec, typed `message`s, a `session`
//! state machine that takes time as an argument, a `driver` that is the only
//! place with I/O, and a `mock` device that speaks the same codec from the other
//! end of the link.
//!
//! - [`rflex`]: the RWI/iRobot RFLEX controller of the Magellan Pro (base
//!   odometry, velocity, brake, sonar, bumpers, IR, battery).
//! - [`lms2xx`]: the SICK LMS 2xx laser (LMS 291) telegram protocol.
//!
//! Everything the rest of the daemon sees is in [`sample`]: SI units with
//! timestamps, never bytes.

pub mod clock;
pub mod device;
#[cfg(feature = "tokio")]
pub mod driver;
pub mod latest;
pub mod lms2xx;
pub mod rflex;
#[cfg(feature = "mock")]
pub mod rng;
pub mod sample;
#[cfg(feature = "tokio")]
pub mod shutdown;
#[cfg(feature = "tokio")]
pub mod transport;
#[cfg(feature = "mock")]
pub mod world;

pub use sample::{
    BatteryState, BeamStatus, Bumpers, LaserScan, Odometry, Pose2, SonarReading, SonarStatus,
    SonarSweep, Stamp, VelocityCommand,
};
