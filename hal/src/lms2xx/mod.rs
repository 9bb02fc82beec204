//! SICK LMS 2xx (LMS 291) telegram protocol.
//!
//! Layers, bottom up: [`frame`] (bytes ⇄ telegrams, CRC, resync),
//! [`message`] (telegrams ⇄ typed requests and replies, device units ⇄ SI),
//! [`session`] (start-up, probing, streaming and shutdown as a state machine
//! with time as an input, run over a link by `crate::driver`) and
//! `mock` (a simulated LMS 291 speaking the same codec from the scanner's
//! end). Facts: `firmware-notes/lms291.md`.

pub mod frame;
pub mod message;
#[cfg(feature = "mock")]
pub mod mock;
pub mod session;

#[cfg(feature = "mock")]
pub use mock::{HostRate, MockLms, MockLmsConfig, MockLmsHandle, MockLmsState};

pub use frame::{
    crc16, decode_telegram, encode_telegram, reply_address, Direction, Frame, FrameDecoder,
    FrameError, FrameStats, Telegram,
};
pub use message::{
    b0_wire_len, error_code_meaning, transmission_time, AngularResolution, BaudRate, DeviceStatus,
    ErrorEntry, FieldOfView, LmsConfig, MeasuredValues, MeasuringMode, MessageError, ModeResult,
    OperatingMode, Reduction, Reply, ReplyBody, Request, ScanContext, ScanVariant, Severity,
    StatusBlock, StatusSummary, StreamMode, Unit,
};
pub use session::{Event, Fault, Session, SessionConfig, SessionStats};

#[cfg(feature = "tokio")]
/// The driver's settings for an LMS.
pub type DriverConfig = crate::driver::DriverConfig<SessionConfig>;
#[cfg(feature = "tokio")]
/// The driver's channels for an LMS.
pub type DriverIo = crate::driver::DriverIo<Session>;
