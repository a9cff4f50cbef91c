//! # tankbench: the bench library behind the `bench` binary
//!
//! - [`scenario`]: scenario files (TOML).
//! - [`lockstep`]: plant emulator and diag node in one process over the in-memory bus.
//! - [`recording`]: the MCAP writer and reader.
//! - [`score`]: `summary.json` from the frames that crossed the bus.
//! - [`session`]: a recorded, scored lockstep session.
//! - [`report`]: the HTML reports of a session and of a campaign.

pub mod calibrate;
pub mod campaign;
pub mod candump;
pub mod live;
pub mod lockstep;
pub mod perf;
pub mod recording;
pub mod replay;
pub mod report;
pub mod scenario;
pub mod score;
pub mod session;
