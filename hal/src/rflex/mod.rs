//! RFLEX: the serial protocol of the RWI/iRobot RFLEX controller (Magellan Pro).
//!
//! Facts: `firmware-notes/rflex.md`, `firmware-notes/magellan-pro.md`.
