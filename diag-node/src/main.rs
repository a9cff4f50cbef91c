//! `diag-node`: the level controller and the leak diagnosis as their own process on a
//! SocketCAN interface.
//!
//! It reads the signals bound in its configuration (default: the bundled dbc/tank.dbc), closes
//! the level loop (on/off, P, PI or PID) by sending pump commands, runs the five diagnosis
//! stages and publishes DiagStatus, DiagEstimate, DiagCounters and DiagHeartbeat. A silent
//! level sensor raises the sensor-timeout fault and commands the pump off.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Parser;
use diag_node::DiagNode;
use diag_node::config::DiagNodeConfig;
use diag_node::control::{ControllerConfig, ControllerKind};
use diag_node::diagnosis::Calibration;
use tankbench_dbc::driver::{DriveOptions, DriveStats, StopReason, drive};
use tankbench_dbc::generic::Database;
use tankbench_dbc::transport::CanBus;

/// Level control and leak diagnosis on a SocketCAN interface.
#[derive(Parser)]
#[command(name = "diag-node", version, about, long_about = None)]
struct Args {
    /// SocketCAN interface, e.g. vcan0.
    #[arg(long)]
    iface: String,
    /// Controller: onoff, p, pi or pid (overrides the config file's).
    #[arg(long)]
    controller: Option<ControllerKind>,
    /// Level setpoint for H1, cm (overrides the config file's; default 30).
    #[arg(long)]
    setpoint_cm: Option<f64>,
    /// Node configuration (TOML): controller, timers, DBC and signal bindings by name. See
    /// diag_node::config for the format.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Calibration file from `bench calibrate` (default: the bundled calibration).
    #[arg(long)]
    calibration: Option<PathBuf>,
    /// Bench time runs this many times faster than real time (must match the plant's).
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    /// Stop after this many (bench) seconds; default: until Ctrl-C/SIGTERM.
    #[arg(long)]
    duration_s: Option<f64>,
    /// Override the sensor timeout, ms.
    #[arg(long)]
    sensor_timeout_ms: Option<u32>,
    /// Write the frame counters as JSON to this file at exit.
    #[arg(long)]
    stats_out: Option<PathBuf>,
}

#[derive(Debug, thiserror::Error)]
#[error("{0}")]
struct InputError(String);

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let args = Args::parse();
    match run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("diag-node: error: {e:#}");
            ExitCode::from(if e.chain().any(|c| c.is::<InputError>()) {
                2
            } else {
                1
            })
        }
    }
}

fn run(args: Args) -> anyhow::Result<()> {
    let mut cfg = match &args.config {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            DiagNodeConfig::from_toml(&text, p).map_err(|e| InputError(e.to_string()))?
        }
        None => DiagNodeConfig::new(ControllerConfig::new(ControllerKind::Pi, 30.0)),
    };
    if let Some(k) = args.controller {
        cfg.controller = ControllerConfig {
            kind: k,
            ..ControllerConfig::new(k, cfg.controller.setpoint_cm)
        };
    }
    if let Some(sp) = args.setpoint_cm {
        cfg.controller.setpoint_cm = sp;
    }
    if let Some(t) = args.sensor_timeout_ms {
        cfg.sensor_timeout_ms = t;
    }
    if let Some(c) = args.calibration.clone() {
        cfg.calibration = Some(c);
    }
    let db = match &cfg.dbc {
        Some(p) => Database::from_file(p).map_err(|e| InputError(e.to_string()))?,
        None => Database::bundled(),
    };
    let cal = match &cfg.calibration {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            Calibration::from_toml(&text, &p.display().to_string())
                .map_err(|e| InputError(e.to_string()))?
        }
        None => Calibration::bundled(),
    };
    if !(args.speed.is_finite() && args.speed > 0.0) {
        return Err(InputError(format!("--speed must be > 0, got {}", args.speed)).into());
    }
    let mut node = DiagNode::new(cfg, db, cal, 0).map_err(|e| InputError(e.to_string()))?;
    if let Some(why) = node.diagnosis().refused() {
        tracing::warn!(
            "diagnosis refused: {why}; the loop runs, only stage 1 diagnoses (DiagTrust.RigCheck = refused)"
        );
    }
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let mut stats = DriveStats::default();
    let result = rt.block_on(async {
        let bus = CanBus::open(&args.iface, &[])?;
        tracing::info!(iface = %args.iface, speed = args.speed, "diag node running");
        drive(
            &mut node,
            &bus,
            DriveOptions {
                speed: args.speed,
                stop_after_ns: args.duration_s.map(|d| (d * 1e9) as u64),
            },
            &mut stats,
        )
        .await
    });
    if let Some(path) = &args.stats_out {
        let r = node.report();
        let json = serde_json::json!({
            "node": "diag-node",
            "tx_by_id": DriveStats::counts_json(&stats.tx_by_id),
            "rx_by_id": DriveStats::counts_json(&stats.rx_by_id),
            "counters": node.counters(),
            "sensor_timeout": node.sensor_timeout(),
            "report": r,
        });
        tankbench_dbc::driver::write_json_atomic(path, &json)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    match result {
        Ok(StopReason::Signal) => tracing::info!("stopped by signal"),
        Ok(StopReason::Duration) => tracing::info!("duration reached"),
        Err(e) => return Err(e).context(format!("on {}", args.iface)),
    }
    Ok(())
}
