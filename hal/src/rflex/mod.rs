//! RFLEX: the serial protocol of the RWI/iRobot RFLEX controller (Magellan Pro).
//!
//! Layers, bottom up: [`frame`] (bytes ⇄ frames), [`message`] (frames ⇄
//! typed commands and reports, device units ⇄ SI), [`session`] (the init,
//! keep-alive, odometry and shutdown procedures as a state machine with time
//! as an input, run over a link by `crate::driver`) and `mock` (a
//! simulated Magellan Pro base speaking the same codec from the other end).
//! Facts: `firmware-notes/rflex.md`, `firmware-notes/magellan-pro.md`.

pub mod frame;
pub mod message;
#[cfg(feature = "mock")]
pub mod mock;
pub mod session;

pub use frame::{DecoderStats, Frame, FrameDecoder, FrameError};
pub use message::{Axis, Command, Conversions, Report};
#[cfg(feature = "mock")]
pub use mock::{MockBase, MockBaseConfig, MockBaseHandle};
pub use session::{
    Event, Fault, Sample, Session, SessionConfig, SessionStats, SonarLayout, SonarTiming,
};

/// The line rate of every RFLEX controller (8N1).
pub const BAUD: u32 = 115_200;

#[cfg(feature = "tokio")]
/// The driver's settings for an RFLEX base.
pub type DriverConfig = crate::driver::DriverConfig<SessionConfig>;
#[cfg(feature = "tokio")]
/// The driver's channels for an RFLEX base.
pub type DriverIo = crate::driver::DriverIo<Session>;
