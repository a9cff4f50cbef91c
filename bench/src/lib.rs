//! # tankbench: the bench library behind the `bench` binary
//!
//! - [`recording`]: the MCAP writer and reader.

pub mod recording;
