//! # tankbench: the bench library behind the `bench` binary
//!
//! - [`scenario`]: scenario files (TOML).
//! - [`lockstep`]: plant emulator and diag node in one process over the in-memory bus.
//! - [`recording`]: the MCAP writer and reader.
//! - [`score`]: `summary.json` from the frames that crossed the bus.
//! - [`session`]: a recorded, scored lockstep session.

pub mod calibrate;
pub mod campaign;
pub mod candump;
pub mod dbc_tool;
pub mod live;
pub mod lockstep;
pub mod perf;
pub mod recording;
pub mod replay;
pub mod scenario;
pub mod score;
pub mod session;
