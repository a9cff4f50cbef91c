//! # tankbench-can: the I/O around the sans-IO nodes
//!
//! As quinn is to quinn-proto: the contract and the nodes (`tankbench-dbc`, `plant-emulator`,
//! `diag-node`) do no I/O; this crate puts them on a SocketCAN bus.
//!
//! - [`transport`]: SocketCAN (socketcan 4 + tokio, kernel receive timestamps, CAN FD frames
//!   skipped by name).
//! - [`driver`]: the tokio loop that drives a [`tankbench_dbc::Node`] on a bus, in bench time,
//!   until a shutdown future resolves.
//! - [`live`]: the live view, a bus served over the Foxglove WebSocket protocol (`--live`).
//! - [`shell`]: what both node processes share (logging, the runtime, the typed stats file).
//! - the binaries `plant-emulator` and `diag-node` (`src/bin/`).

pub mod driver;
pub mod live;
pub mod shell;
pub mod transport;
