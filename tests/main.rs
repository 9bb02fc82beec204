//! Daemon end-to-end tests: one binary, a module per area.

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
mod sim;
mod soak;
mod worlds;
