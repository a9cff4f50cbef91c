//! # tankbench: the bench library behind the `bench` binary
//!
//! Scenarios, rig profiles and the nodes' setup come from `tankbench-rig`; the SocketCAN
//! transport from `tankbench-can`.
//!
//! - [`lockstep`]: plant emulator and diag node in one process over an in-memory bus;
//!   [`bus_fault`]: the scenario's bus faults injected on it.
//! - [`session`]: the session harness: a scored, optionally recorded lockstep run.
//! - [`recording`]: the MCAP writer and reader.
//! - [`score`]: `summary.json` from the frames that crossed the bus.
//! - [`verdict`]: the scenario's `[expect]` table checked against the summary; JUnit XML.
//! - [`live`]: SocketCAN sessions (the nodes as processes) and `bench record`.
//! - [`watch`]: a session watched while it runs: the live Foxglove view, the terminal status
//!   line, the pace of a lockstep run served live.
//! - [`report`]: the HTML reports of a session and of a campaign.
//! - [`calibrate`], [`replay`], [`candump`], [`campaign`], [`perf`]: the other commands.

pub mod bus_fault;
pub mod calibrate;
pub mod campaign;
pub mod candump;
pub mod dbc_tool;
pub mod forward;
pub mod interrupt;
pub mod live;
pub mod lockstep;
pub mod output;
pub mod perf;
pub mod progress;
pub mod recorded;
pub mod recording;
pub mod replay;
pub mod report;
pub mod rig_campaign;
pub mod score;
pub mod session;
#[cfg(any(test, feature = "test-support"))]
pub mod testing;
pub mod verdict;
pub mod watch;
