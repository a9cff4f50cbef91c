//! # diag-node: level control and leak diagnosis, sans-IO
//!
//! - [`estimation`]: the numerical building blocks of the diagnosis (Kalman filter with the
//!   Riccati gain, LRT and CUSUM tests, RLS with forgetting, ARX/AIC identification, EKF).

pub mod estimation;
