//! SICK LMS 2xx (LMS 291) telegram protocol.
//!
//! Facts: `firmware-notes/lms291.md`.

pub mod frame;

pub use frame::{
    crc16, decode_telegram, encode_telegram, reply_address, Direction, Event, FrameDecoder,
    FrameError, FrameStats, Telegram,
};
