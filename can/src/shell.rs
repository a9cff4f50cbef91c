//! What both node processes share: logging, the runtime and the bus loop, the typed stats file
//! the bench reads back, and the exit code of an error.

use std::path::Path;
use std::process::ExitCode;

use serde::{Deserialize, Serialize};
use tankbench_dbc::Node;

use crate::driver::{DriveOptions, DriveStats, StopReason, drive_observed, shutdown_signal};
use crate::transport::{CanBus, TransportError};

/// Logs to stderr through `tracing`, filtered by `RUST_LOG` (default `default`).
pub fn init_logging(default: &str) {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| default.into()),
        )
        .with_writer(std::io::stderr)
        .init();
}

/// A refused input of a node process (exit code 2).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct InputError(pub String);

/// Exit code 2 for bad input (anything in the chain is a [`InputError`] or a
/// [`tankbench_rig::InputError`]), 1 for a runtime failure; prints the chain.
pub fn exit_with(program: &str, e: &anyhow::Error) -> ExitCode {
    eprintln!("{program}: error: {e:#}");
    let input = e
        .chain()
        .any(|c| c.is::<InputError>() || c.is::<tankbench_rig::InputError>());
    ExitCode::from(if input { 2 } else { 1 })
}

/// Largest `--speed`: beyond it the shell's timers are shorter than the OS can sleep and the
/// nodes would only fall behind.
pub const MAX_SPEED: f64 = 1000.0;

/// clap value parser of `--speed`: finite, > 0, at most [`MAX_SPEED`].
pub fn parse_speed(s: &str) -> Result<f64, String> {
    let v: f64 = s
        .parse()
        .map_err(|e| format!("{s:?} is not a number: {e}"))?;
    if v.is_finite() && v > 0.0 && v <= MAX_SPEED {
        Ok(v)
    } else {
        Err(format!("must be in (0, {MAX_SPEED}], got {s}"))
    }
}

/// clap value parser of a duration in seconds: finite, > 0, at most 30 days.
pub fn parse_duration_s(s: &str) -> Result<f64, String> {
    let v: f64 = s
        .parse()
        .map_err(|e| format!("{s:?} is not a number: {e}"))?;
    if v.is_finite() && v > 0.0 && v <= tankbench_rig::scenario::MAX_DURATION_S {
        Ok(v)
    } else {
        Err(format!("must be in (0, 2592000] s, got {s}"))
    }
}

/// Opens `iface` and drives `node` on it until Ctrl-C/SIGTERM, the duration, or a bus error,
/// on a current-thread tokio runtime; every frame the node sends or receives is handed to
/// `observe` ([`crate::driver::drive_observed`]).
pub fn run_on_bus<N: Node>(
    node: &mut N,
    iface: &str,
    opts: DriveOptions,
    stats: &mut DriveStats,
    observe: &mut dyn FnMut(u64, &tankbench_dbc::CanFrame),
) -> Result<StopReason, TransportError> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|source| TransportError::Io {
            iface: iface.to_string(),
            op: "start the tokio runtime",
            source,
        })?;
    rt.block_on(async {
        let bus = CanBus::open(iface)?;
        tracing::info!(iface, speed = opts.speed, "running");
        drive_observed(node, &bus, opts, stats, shutdown_signal(), observe).await
    })
}

/// What a node process writes with `--stats-out` at exit: the shell's counters and the node's
/// own (`T`). The bench reads it back with the same type.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct NodeStats<T> {
    /// `plant-emulator` or `diag-node`.
    pub node: String,
    pub iface: String,
    /// Why the loop ended; `None` after a bus error.
    pub stop: Option<StopReason>,
    /// The bus error that ended the loop, if any.
    pub error: Option<String>,
    pub drive: DriveStats,
    /// The node's own counters.
    pub node_stats: T,
}

/// Writes `stats` as JSON, atomically (a temp file renamed over `path`).
pub fn write_stats<T: Serialize>(path: &Path, stats: &NodeStats<T>) -> std::io::Result<()> {
    let json = serde_json::to_string_pretty(stats).map_err(std::io::Error::other)?;
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, json + "\n")?;
    std::fs::rename(&tmp, path)
}

/// The end of a node process, the same for both binaries: its stats to `stats_out` (when
/// asked), then why it stopped (logged), or the bus error that stopped it, with the interface.
pub fn finish<T: Serialize>(
    node: &str,
    iface: &str,
    stats_out: Option<&Path>,
    result: Result<StopReason, crate::transport::TransportError>,
    drive: DriveStats,
    node_stats: T,
) -> anyhow::Result<()> {
    use anyhow::Context as _;
    if let Some(path) = stats_out {
        let s = NodeStats {
            node: node.to_string(),
            iface: iface.to_string(),
            stop: result.as_ref().ok().copied(),
            error: result.as_ref().err().map(ToString::to_string),
            drive,
            node_stats,
        };
        write_stats(path, &s).with_context(|| format!("writing {}", path.display()))?;
    }
    match result {
        Ok(StopReason::Shutdown) => tracing::info!("stopped by signal"),
        Ok(StopReason::Duration) => tracing::info!("duration reached"),
        Err(e) => return Err(e).context(format!("on {iface}")),
    }
    Ok(())
}

/// Reads a stats file written by [`write_stats`].
pub fn read_stats<T: serde::de::DeserializeOwned>(path: &Path) -> Result<NodeStats<T>, String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("{}: cannot read: {e}", path.display()))?;
    serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn speed_and_duration_flags_are_bounded() {
        assert_eq!(parse_speed("5"), Ok(5.0));
        for bad in ["0", "-1", "nan", "inf", "1e9", "x"] {
            assert!(parse_speed(bad).is_err(), "{bad}");
        }
        assert!(parse_duration_s("0").is_err());
        assert!(parse_duration_s("1e12").is_err());
        assert_eq!(parse_duration_s("60"), Ok(60.0));
    }

    #[test]
    fn stats_round_trip_typed() {
        let dir = std::env::temp_dir().join(format!("tb-stats-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("s.json");
        let mut drive = DriveStats::default();
        drive.tx_by_id.insert(
            crate::driver::FrameKey {
                id: 0x200,
                extended: false,
            },
            7,
        );
        let s = NodeStats {
            node: "diag-node".into(),
            iface: "vcan0".into(),
            stop: Some(StopReason::Shutdown),
            error: None,
            drive,
            node_stats: 42u32,
        };
        write_stats(&p, &s).unwrap();
        let back: NodeStats<u32> = read_stats(&p).unwrap();
        assert_eq!(back.drive, s.drive);
        assert_eq!(back.node_stats, 42);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
