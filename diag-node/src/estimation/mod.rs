//! Numerical building blocks of the leak diagnosis (paper Sections IV, V, VII, VIII).
//!
//! Every block is sans-IO and deterministic: time enters as sample indices or a sample period,
//! memory is allocated at construction only, and the per-sample paths use fixed-size nalgebra
//! matrices (`SMatrix`/`SVector`) or plain arrays. Design-time routines (Riccati solution,
//! ARX/AIC fitting, eigenvalues) may use `DMatrix`.
//!
//! - [`kalman`]: steady-state Kalman filter with the Riccati gain and the input delay, eqs.
//!   (8)-(13) and (18)-(19), state-space builders from ARX models, noise covariance estimation.
//! - [`detect`]: decisions on the residual: sliding-window likelihood ratio test (eqs. 14-15)
//!   and two-sided CUSUM, with the threshold helpers (inverse normal CDF, Siegmund ARL).
//! - [`rls`]: recursive least squares with forgetting, eqs. (22)-(25), Bierman UD form.
//! - [`arx`]: offline batch least-squares ARX fits and order selection by AIC plus the pole
//!   locations (Sections V and VII).
//! - [`ekf`]: extended Kalman filter on the nonlinear model (2)-(4) with the leak orifice area
//!   as an augmented random-walk state (the extension called for in Section IX).

pub mod arx;
pub mod detect;
pub mod ekf;
pub mod kalman;
mod linalg;
pub mod rls;
