//! SICK LMS 2xx (LMS 291) telegram protocol.
//!
//! Facts: `firmware-notes/lms291.md`.

pub mod frame;
pub mod message;
pub mod session;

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
