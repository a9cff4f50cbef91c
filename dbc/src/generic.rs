//! Run-time decoder for any DBC file (being written).

pub use crate::codegen_shared::{DbcError, MessageDef, SignalDef};
