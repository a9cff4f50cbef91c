//! # tankbench-rig: from a scenario and a rig profile to both nodes
//!
//! - [`profile`]: rig profiles (a rig's DBC, the roles of its signals, what may go on its bus,
//!   its plant and timers); the bundled one is the default rig on `dbc/tank.dbc`.
//! - [`scenario`]: scenario files (an experiment on a rig), merged over the rig's profile;
//!   [`bus_fault`]: their bus faults (`[[fault]] kind = "bus"`).
//! - [`setup`]: the validated whole (scenario, rig, calibration) that builds the plant
//!   emulator and the diag node, for every mode: lockstep, SocketCAN processes, replay,
//!   campaigns.
//! - [`source`]: file, line and key of every refusal.
//! - [`timebase`]: the UTC instant a session's simulated time 0 stands for.
//!
//! Reading the input files is the only I/O here; everything else is checks and construction.

pub mod bus_fault;
pub mod profile;
pub mod scenario;
pub mod setup;
pub mod source;
pub mod timebase;

pub use profile::RigProfile;
pub use scenario::Scenario;
pub use setup::{DiagSetup, Overrides, Setup};
pub use source::{InputError, SourceFile};
