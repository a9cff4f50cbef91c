//! # diag-node: level control and leak diagnosis, sans-IO
//!
//! - [`control`]: on/off, P, PI and PID level controllers on H1 and the overfill interlock
//!   (paper Section II).
//! - [`diagnosis`]: the paper's stages in order of decreasing importance and increasing
//!   precision (limit checks, knowledge-based slope check, Kalman filter with LRT and CUSUM,
//!   RLS on theta, EKF), and their fusion.
//! - [`estimation`]: the numerical building blocks of the diagnosis (Kalman filter with the
//!   Riccati gain, LRT and CUSUM tests, RLS with forgetting, ARX/AIC identification, EKF).
//! - [`config`]: the node's configuration and its signal bindings by name.
//! - [`node`]: the node as a sans-IO [`tankbench_dbc::Node`].

pub mod config;
pub mod control;
pub mod diagnosis;
pub mod estimation;
pub mod node;

pub use node::DiagNode;
