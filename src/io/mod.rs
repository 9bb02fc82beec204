//! Files in and out: map files, CARMEN logs, trajectories, evaluation.
//!
//! Everything the daemon writes goes through [`atomic::write_atomic`], so a
//! crash or power cut never leaves a half-written file behind.

pub mod atomic;
pub mod carmen;
pub mod carmen_write;
pub mod checkpoint;
pub mod eval;
pub mod journal;
pub mod lines;
pub mod mapfile;
pub mod mapimage;
pub mod state;
pub mod tum;
