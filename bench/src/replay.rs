//! `bench replay`: the diagnosis offline over a recording (being written).

use std::path::PathBuf;

/// What to replay.
#[derive(Clone, Debug)]
pub struct ReplayOptions {
    /// A session recording (.mcap) or, with `candump`, a candump -L log.
    pub input: PathBuf,
    pub candump: bool,
    /// Calibration (default: the recording's scenario's, else the bundled one).
    pub calibration: Option<PathBuf>,
    /// Scenario describing the run (default: the one recorded in the MCAP metadata).
    pub scenario: Option<PathBuf>,
    /// Write the replay's summary.json here.
    pub out: Option<PathBuf>,
}

/// Run the replay; prints a report and returns the process exit code.
pub fn run_replay(opts: &ReplayOptions) -> anyhow::Result<std::process::ExitCode> {
    let _ = opts;
    anyhow::bail!("bench replay: being written")
}
