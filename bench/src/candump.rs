//! candump `-L` log format: export a recording, import a log (being written).

use std::path::Path;

use tankbench_dbc::TimedFrame;

/// Write the frames of `mcap` in candump `-L` format to `out` (stdout when `None`); returns
/// the number of frames written.
pub fn export_candump(mcap: &Path, out: Option<&Path>, iface_override: Option<&str>) -> anyhow::Result<u64> {
    let _ = (mcap, out, iface_override);
    anyhow::bail!("bench export: being written")
}

/// Read a candump `-L` log: frames with their timestamps (ns since the epoch) and interface.
pub fn read_candump(path: &Path) -> anyhow::Result<Vec<(TimedFrame, String)>> {
    let _ = path;
    anyhow::bail!("candump import: being written")
}
