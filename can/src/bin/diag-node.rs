//! `diag-node`: the level controller and the leak diagnosis as their own process on a
//! SocketCAN interface.
//!
//! It reads the sensor signals of its rig's bus (the bundled tank.dbc, or a rig profile's own
//! DBC and roles), closes the level loop (on/off, P, PI or PID) by sending pump commands, runs
//! the five diagnosis stages and publishes the status messages the rig profile lets onto the
//! bus (on the bundled bus: DiagStatus, DiagEstimate, DiagCounters, DiagHeartbeat). A silent
//! level sensor raises the sensor-timeout fault and commands the pump off.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use diag_node::control::{ControllerConfig, ControllerKind};
use diag_node::diagnosis::DiagReport;
use diag_node::node::NodeCounters;
use serde::Serialize;
use tankbench_can::driver::{DriveOptions, DriveStats};
use tankbench_can::live::{self, LiveServer};
use tankbench_can::shell::{self, InputError};
use tankbench_rig::{DiagSetup, Overrides, RigProfile, Setup};

/// Level control and leak diagnosis on a SocketCAN interface.
#[derive(Parser)]
#[command(name = "diag-node", version, about, long_about = None)]
struct Args {
    /// SocketCAN interface, e.g. vcan0.
    #[arg(long)]
    iface: String,
    /// Scenario file: its rig, controller, [node] timers and calibration are used.
    #[arg(long)]
    scenario: Option<PathBuf>,
    /// Rig profile (its DBC, roles, timers, which status messages may go on its bus);
    /// overrides the scenario's `rig`. Default: the bundled rigs/tank.toml.
    #[arg(long)]
    rig: Option<PathBuf>,
    /// Controller: onoff, p, pi or pid (overrides the scenario's; default pi).
    #[arg(long)]
    controller: Option<ControllerKind>,
    /// Level setpoint for H1, cm (overrides the scenario's; default 30).
    #[arg(long)]
    setpoint_cm: Option<f64>,
    /// Calibration file from `bench calibrate` (default: the scenario's, else the bundled one).
    #[arg(long)]
    calibration: Option<PathBuf>,
    /// Bench time runs this many times faster than real time (must match the plant's).
    #[arg(long, default_value_t = 1.0, value_parser = shell::parse_speed)]
    speed: f64,
    /// Stop after this many (bench) seconds; default: until Ctrl-C/SIGTERM.
    #[arg(long, value_parser = shell::parse_duration_s)]
    duration_s: Option<f64>,
    /// Override the sensor timeout, ms.
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=60_000))]
    sensor_timeout_ms: Option<u32>,
    #[arg(long, value_name = "ADDR", num_args = 0..=1, require_equals = true,
          default_missing_value = "127.0.0.1:8765", value_parser = live::parse_live_addr,
          help = live::LIVE_HELP)]
    live: Option<SocketAddr>,
    /// Write the frame counters and the last diagnosis report as JSON to this file at exit.
    #[arg(long)]
    stats_out: Option<PathBuf>,
}

/// The diag node's part of `--stats-out`.
#[derive(Serialize)]
struct DiagStats<'a> {
    counters: &'a NodeCounters,
    sensor_timeout: bool,
    report: &'a DiagReport,
}

fn main() -> ExitCode {
    shell::init_logging("info");
    match run(Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => shell::exit_with("diag-node", &e),
    }
}

fn setup(args: &Args) -> anyhow::Result<DiagSetup> {
    let mut d = match &args.scenario {
        Some(p) => {
            let o = Overrides {
                rig: args.rig.clone(),
                calibration: args.calibration.clone(),
            };
            Setup::load(p, &o)?.diag
        }
        None => {
            let rig = match &args.rig {
                Some(p) => RigProfile::load(p)?,
                None => RigProfile::bundled(),
            };
            let ctrl = ControllerConfig::new(ControllerKind::Pi, 30.0);
            DiagSetup::new(rig, ctrl, args.calibration.as_deref())?
        }
    };
    if let Some(k) = args.controller {
        d.controller = ControllerConfig::new(k, d.controller.setpoint_cm);
    }
    if let Some(sp) = args.setpoint_cm {
        let top = d.rig.plant.height1_cm;
        if !(sp > 0.0 && sp < top && sp < d.node.interlock_cm) {
            return Err(InputError(format!(
                "--setpoint-cm {sp}: must lie inside tank 1 (0 < setpoint < {top} cm) and below the interlock ({} cm) of rig {}",
                d.node.interlock_cm, d.rig.name
            ))
            .into());
        }
        d.controller.setpoint_cm = sp;
    }
    if let Some(t) = args.sensor_timeout_ms {
        if t < d.period_ms {
            return Err(InputError(format!(
                "--sensor-timeout-ms {t}: must be at least the sample period ({} ms) of rig {}",
                d.period_ms, d.rig.name
            ))
            .into());
        }
        d.node.sensor_timeout_ms = t;
    }
    Ok(d)
}

fn run(args: Args) -> anyhow::Result<()> {
    let d = setup(&args)?;
    let mut node = d.node(0).map_err(|e| InputError(e.to_string()))?;
    if let Some(why) = node.diagnosis().and_then(|d| d.refused()) {
        tracing::warn!(
            "diagnosis refused: {why}; the loop runs, only stage 1 diagnoses (DiagTrust.RigCheck = refused)"
        );
    }
    let mut live = match args.live {
        Some(addr) => {
            let l = LiveServer::start(addr, d.rig.bus.clone(), &args.iface, "tankbench diag-node")?;
            eprintln!(
                "diag-node: live view on {} (Foxglove: Open connection, Foxglove WebSocket)",
                l.url()
            );
            Some(l)
        }
        None => None,
    };
    let mut stats = DriveStats::default();
    let result = shell::run_on_bus(
        &mut node,
        &args.iface,
        DriveOptions {
            speed: args.speed,
            stop_after_ns: args.duration_s.map(|d| (d * 1e9) as u64),
        },
        &mut stats,
        &mut |t_ns, f| {
            if let Some(l) = live.as_mut() {
                l.publish(t_ns, f);
            }
        },
    );
    shell::finish(
        "diag-node",
        &args.iface,
        args.stats_out.as_deref(),
        result,
        stats,
        DiagStats {
            counters: node.counters(),
            sensor_timeout: node.sensor_timeout(),
            report: node.report(),
        },
    )
}
