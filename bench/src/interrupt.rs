//! SIGINT and SIGTERM as a flag that the long-running commands check, so that they stop at a
//! clean point and finalize what they write (the MCAP footer, a summary saying
//! `"interrupted": true`) instead of dying mid-file. A second signal ends the process at once.
//!
//! The handlers are installed only by the commands that check the flag ([`Interrupt::install`]);
//! elsewhere the signals keep their default action.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

/// The interrupt flag: the signal that arrived, if any.
#[derive(Clone, Debug, Default)]
pub struct Interrupt {
    signal: Arc<AtomicUsize>,
}

impl Interrupt {
    /// A flag no signal sets (tests and callers that stop on their own: [`Interrupt::trigger`]).
    pub fn new() -> Interrupt {
        Interrupt::default()
    }

    /// A flag set by SIGINT and SIGTERM. A second one exits at once with 128 + the signal.
    pub fn install() -> std::io::Result<Interrupt> {
        use signal_hook::consts::{SIGINT, SIGTERM};
        let i = Interrupt::new();
        let armed = Arc::new(AtomicBool::new(false));
        for sig in [SIGINT, SIGTERM] {
            // Order matters (signal-hook's documented pattern): the shutdown action checks
            // `armed` before the flag below sets it, so only the second signal exits.
            signal_hook::flag::register_conditional_shutdown(sig, 128 + sig, armed.clone())?;
            signal_hook::flag::register(sig, armed.clone())?;
            signal_hook::flag::register_usize(sig, i.signal.clone(), sig as usize)?;
        }
        Ok(i)
    }

    /// Set the flag as signal `sig` would.
    pub fn trigger(&self, sig: i32) {
        self.signal.store(sig.max(1) as usize, Ordering::SeqCst);
    }

    /// True once a signal arrived.
    pub fn is_set(&self) -> bool {
        self.signal.load(Ordering::Relaxed) != 0
    }

    /// The signal that arrived (2 SIGINT, 15 SIGTERM).
    pub fn signal(&self) -> Option<i32> {
        match self.signal.load(Ordering::Relaxed) {
            0 => None,
            s => Some(s as i32),
        }
    }

    /// The conventional exit code of a process stopped by the signal: 128 + its number
    /// (130 after SIGINT, 143 after SIGTERM).
    pub fn exit_code(&self) -> u8 {
        128u8.saturating_add(self.signal().unwrap_or(2).clamp(1, 127) as u8)
    }

    /// The signal's name, for messages.
    pub fn name(&self) -> &'static str {
        match self.signal() {
            Some(15) => "SIGTERM",
            Some(2) => "SIGINT",
            Some(_) => "a signal",
            None => "nothing",
        }
    }
}
