//! # tankbench-dbc: the bus contract
//!
//! - [`frame`]: the shared [`CanFrame`] type and the sans-IO [`Node`] trait.
//! - [`msg`]: typed encode/decode for every message of `dbc/tank.dbc`, generated at build
//!   time by `build.rs`.
//! - [`generic`]: a run-time decoder for any DBC file, looked up by message and signal name
//!   (recordings, rigs that bring their own DBC).
//! - [`roles`]: which signal carries which quantity of the tank rig (H1, Qi, the pump
//!   command...), with its unit conversion: what both nodes read and write by.
//!
//! No I/O lives here (no tokio, no sockets): the SocketCAN transport and the tokio shell that
//! puts a [`Node`] on a bus are in the `tankbench-can` crate, as quinn is to quinn-proto.

mod codegen_shared;
pub mod frame;
pub mod generic;
pub mod msg;
pub mod roles;

pub use frame::{CanFrame, FrameError, Node, TimedFrame};
pub use msg::DecodeError;

/// The bundled DBC text, `dbc/tank.dbc`.
pub const TANK_DBC: &str = include_str!("../tank.dbc");
