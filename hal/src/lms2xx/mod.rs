//! SICK LMS 2xx (LMS 291) telegram protocol.
//!
//! Facts: `firmware-notes/lms291.md`.
