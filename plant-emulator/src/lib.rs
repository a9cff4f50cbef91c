//! # plant-emulator: the two-tank rig, sans-IO
//!
//! - [`model`]: the nonlinear tanks (paper eqs. 2-4) and the motor-pump (eq. 1) with its
//!   pure delay, integrated with fixed-step RK4.
//! - [`sensors`]: seeded sensor noise, quantisation and sensor faults.
//! - [`faults`]: the fault schedule (leak valve, pump degradation, sensor faults).
//! - [`node`]: the emulator as a sans-IO [`tankbench_dbc::Node`] (frames in, frames out).

pub mod faults;
pub mod model;
pub mod node;
pub mod sensors;
