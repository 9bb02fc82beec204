//! The daemon's runtime: threads, channels, clocks, loop timing, health.
//!
//! Owns how the parts run together as one process: the I/O thread with both
//! drivers, the router that fans their events out, the fixed-rate mapping
//! and control loops, and the summary of a run. The loops' bodies are plain
//! `tick(now)` functions, so the same code runs on real threads with the
//! monotonic clock (the robot) and on one tokio runtime with paused,
//! simulated time (deterministic tests, `fusemapd sim`).

pub mod daemon;
pub mod health;
pub mod hub;
pub mod notify;
pub mod odom_buffer;
pub mod simrun;
pub mod stats;
pub mod summary;
pub mod workers;
