//! fusemap: online map building for a Magellan Pro by fusing laser and sonar.
//!
//! The library behind the `fusemapd` binary. Policy (CLI, logging set-up) is in
//! `main.rs`; everything a test needs to drive the daemon in-process is here.

pub mod bench;
pub mod config;
pub mod control;
pub mod graph;
pub mod io;
pub mod loops;
pub mod mapping;
pub mod matching;
pub mod mockpty;
pub mod pipeline;
pub mod record;
pub mod replay;
pub mod runtime;
pub mod sim;
pub mod soak;
pub mod stats;
#[cfg(test)]
mod testkit;

pub use fusemap_hal as hal;
