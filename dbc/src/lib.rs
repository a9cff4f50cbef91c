//! # tankbench-dbc: the bus contract
//!
//! - [`frame`]: the shared [`CanFrame`] type and the sans-IO [`Node`] trait.
//! - [`msg`]: typed encode/decode for every message of `dbc/tank.dbc`, generated at build
//!   time by `build.rs`.
//! - [`generic`]: a run-time decoder for any DBC file, looked up by message and signal name
//!   (recordings, rigs that bring their own DBC).
//! - [`transport`]: SocketCAN (socketcan 4 + tokio, kernel timestamps, ID filters) and the
//!   in-memory bus of the lockstep run.

mod codegen_shared;
pub mod driver;
pub mod frame;
pub mod generic;
pub mod msg;
pub mod transport;

pub use frame::{CanFrame, FrameError, Node, TimedFrame};
pub use msg::DecodeError;

/// The bundled DBC text, `dbc/tank.dbc`.
pub const TANK_DBC: &str = include_str!("../tank.dbc");
