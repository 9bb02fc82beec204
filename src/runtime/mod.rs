//! The daemon's runtime: threads, channels, clocks, loop timing, health.
//!
//! Owns how the parts run together as one process: the I/O thread with both
//! drivers, the router that fans their events out, the fixed-rate mapping
//! and control loops, the writer thread that alone touches the disk, the
//! status line, and the summary of a run. One wiring ([`house::House`])
//! serves the robot ([`daemon`]) and the simulator ([`simrun`]): only the
//! clock and the byte links differ. The loops' bodies are plain
//! `tick(now)` functions, so the same code runs on real threads with the
//! monotonic clock and on one tokio runtime with paused, simulated time
//! (deterministic tests, `fusemapd sim`).

pub mod coverage;
pub mod daemon;
pub mod devices;
pub mod explore;
pub mod health;
pub mod house;
pub mod hub;
pub mod live;
pub mod loops;
pub mod notify;
pub mod odom_buffer;
pub mod signals;
pub mod simrun;
pub mod stats;
pub mod status;
pub mod summary;
pub mod workers;
pub mod writer;

pub use house::StopFlag;
