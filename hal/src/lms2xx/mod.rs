//! SICK LMS 2xx (LMS 291) telegram protocol.
//!
//! Layers, bottom up: [`frame`] (bytes ⇄ telegrams, CRC, resync),
//! [`message`] (telegrams ⇄ typed requests and replies, device units ⇄ SI),
//! [`session`] (start-up, probing, streaming and shutdown as a state machine
//! with time as an input), [`driver`] (the only I/O: runs a session over a
//! [`crate::transport::Link`]) and [`mock`] (a simulated LMS 291 speaking the
//! same codec from the scanner's end). Facts: `firmware-notes/lms291.md`.

pub mod driver;
pub mod frame;
pub mod message;
pub mod mock;
pub mod session;

pub use driver::{DriverConfig, DriverCounters, DriverIo, DriverSummary, LmsEvent, LmsFault};
pub use mock::{HostRate, MockLms, MockLmsConfig, MockLmsHandle, MockLmsState};

pub use frame::{
    crc16, decode_telegram, encode_telegram, reply_address, Direction, Event, FrameDecoder,
    FrameError, FrameStats, Telegram,
};
pub use message::{
    b0_wire_len, error_code_meaning, transmission_time, AngularResolution, BaudRate, DeviceStatus,
    ErrorEntry, FieldOfView, LmsConfig, MeasuredValues, MeasuringMode, MessageError, ModeResult,
    OperatingMode, Reply, ReplyBody, Request, ScanContext, ScanVariant, Severity, StatusBlock,
    StatusSummary, Unit,
};
pub use session::{Action, Fault, Session, SessionConfig, SessionStats};
