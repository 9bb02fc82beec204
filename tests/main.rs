//! Daemon end-to-end tests: one binary, a module per area, and `rig`, the
//! helpers they share (directories, the binary, configs, segment worlds).

mod control;
mod e2e;
mod fused;
mod hardening_input;
mod io;
mod live;
mod loops;
mod mapping;
mod mock_cli;
mod poses;
mod replay;
mod rig;
mod sim;
mod soak;
mod state;
mod worlds;
