//! RFLEX: the serial protocol of the RWI/iRobot RFLEX controller (Magellan Pro).
//!
//! Layers, bottom up: [`frame`] (bytes ⇄ frames), [`message`] (frames ⇄
//! typed commands and reports, device units ⇄ SI), [`session`] (the init,
//! keep-alive, odometry and shutdown procedures as a state machine with time
//! as an input), [`driver`] (the only I/O: runs a session over a
//! [`crate::transport::Link`]) and [`mock`] (a simulated Magellan Pro base
//! speaking the same codec from the other end). Facts:
//! `firmware-notes/rflex.md`, `firmware-notes/magellan-pro.md`.

pub mod driver;
pub mod frame;
pub mod message;
pub mod mock;
pub mod session;

pub use driver::{DriverConfig, DriverIo};
pub use frame::{DecoderStats, Frame, FrameDecoder, FrameError};
pub use message::{Axis, Command, Conversions, Report};
pub use mock::{MockBase, MockBaseConfig, MockBaseHandle};
pub use session::{Event, Fault, Session, SessionConfig, SonarLayout, SonarTiming};
