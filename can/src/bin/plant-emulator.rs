//! `plant-emulator`: the two-tank rig emulator as its own process on a SocketCAN interface.
//!
//! It integrates the nonlinear tanks in (accelerated) real time and speaks the rig's bus (the
//! bundled tank.dbc, or a rig profile's own DBC and roles): it sends the sensor messages every
//! sensor period, applies pump commands as they arrive, obeys BenchFaultCmd frames and
//! publishes the emulator-only ground truth (with the bus's emulator extras), and stops the
//! pump when pump commands stop arriving for the watchdog time (safe state).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use plant_emulator::faults::FaultSchedule;
use plant_emulator::node::{EmulatorCounters, EmulatorNode};
use serde::Serialize;
use tankbench_can::driver::{DriveOptions, DriveStats};
use tankbench_can::live::{self, LiveServer};
use tankbench_can::shell::{self, InputError};
use tankbench_rig::{Overrides, RigProfile, Setup};

/// Emulate the two-tank rig on a SocketCAN interface.
#[derive(Parser)]
#[command(name = "plant-emulator", version, about, long_about = None)]
struct Args {
    /// SocketCAN interface, e.g. vcan0.
    #[arg(long)]
    iface: String,
    /// Scenario file: its rig, [plant], [sensors], [emulator], [[fault]] and seed are used.
    /// Without it: the rig profile's plant, no faults, until Ctrl-C/SIGTERM.
    #[arg(long)]
    scenario: Option<PathBuf>,
    /// Rig profile (its DBC, roles and plant); overrides the scenario's `rig`. Default: the
    /// bundled rigs/tank.toml.
    #[arg(long)]
    rig: Option<PathBuf>,
    /// Run this many times faster than real time (every node on the bus must agree).
    #[arg(long, default_value_t = 1.0, value_parser = shell::parse_speed)]
    speed: f64,
    /// Stop after this many simulated seconds (default: the scenario's duration_s; without a
    /// scenario, run until Ctrl-C/SIGTERM).
    #[arg(long, value_parser = shell::parse_duration_s)]
    duration_s: Option<f64>,
    /// Run until Ctrl-C/SIGTERM even if the scenario has a duration.
    #[arg(long)]
    forever: bool,
    /// Override the watchdog: stop the pump after this many ms without a pump command.
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=60_000))]
    watchdog_ms: Option<u32>,
    #[arg(long, value_name = "ADDR", num_args = 0..=1, require_equals = true,
          default_missing_value = "127.0.0.1:8765", value_parser = live::parse_live_addr,
          help = live::LIVE_HELP)]
    live: Option<SocketAddr>,
    /// Write the frame counters as JSON to this file at exit.
    #[arg(long)]
    stats_out: Option<PathBuf>,
}

/// The emulator's part of `--stats-out`.
#[derive(Serialize)]
struct EmulatorStats<'a> {
    counters: &'a EmulatorCounters,
    watchdog_tripped: bool,
}

fn main() -> ExitCode {
    shell::init_logging("info");
    match run(Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => shell::exit_with("plant-emulator", &e),
    }
}

/// `--watchdog-ms` shorter than the sample period would trip between two pump commands.
fn check_watchdog(w: u32, period_ms: u32) -> Result<(), InputError> {
    if w < period_ms {
        return Err(InputError(format!(
            "--watchdog-ms {w}: must be at least the sample period ({period_ms} ms)"
        )));
    }
    Ok(())
}

/// The live view of what this node sends and receives, when `--live` asks for it.
fn live_server(
    addr: Option<SocketAddr>,
    bus: tankbench_dbc::generic::Database,
    iface: &str,
) -> anyhow::Result<Option<LiveServer>> {
    let Some(addr) = addr else { return Ok(None) };
    let l = LiveServer::start(addr, bus, iface, "tankbench plant-emulator")?;
    eprintln!(
        "plant-emulator: live view on {} (Foxglove: Open connection, Foxglove WebSocket)",
        l.url()
    );
    Ok(Some(l))
}

fn run(args: Args) -> anyhow::Result<()> {
    let (mut node, duration_s, bus) = match &args.scenario {
        Some(p) => {
            let o = Overrides {
                rig: args.rig.clone(),
                calibration: None,
            };
            let mut setup = Setup::load(p, &o)?;
            if !setup.scenario.bus_faults.is_empty() {
                tracing::warn!(
                    "{}: its {} bus fault(s) are not injected by this node (it sends its frames unfaulted): the bench injects them, lockstep or between two interfaces (bench run --iface A --diag-iface B)",
                    p.display(),
                    setup.scenario.bus_faults.len()
                );
            }
            if let Some(w) = args.watchdog_ms {
                check_watchdog(w, setup.scenario.sensors.period_ms)?;
                setup.scenario.emulator.watchdog_ms = w;
            }
            // Bench time since the shell started (the driver's clock), as the diag node's;
            // the scenario's UTC time base is the lockstep bus's.
            let node = setup
                .emulator_node_at(0)
                .map_err(|e| InputError(e.to_string()))?;
            (
                node,
                Some(setup.scenario.duration_s),
                setup.rig().bus.clone(),
            )
        }
        None => {
            let rig = match &args.rig {
                Some(p) => RigProfile::load(p)?,
                None => RigProfile::bundled(),
            };
            let mut emulator = rig.emulator.clone();
            if let Some(w) = args.watchdog_ms {
                check_watchdog(w, rig.sensors.period_ms)?;
                emulator.watchdog_ms = w;
            }
            let node = EmulatorNode::new(
                rig.plant.clone(),
                rig.sensors.clone(),
                FaultSchedule::default(),
                emulator,
                0,
                0,
                rig.emulator_bus(),
            )
            .map_err(|e| InputError(e.to_string()))?;
            (node, None, rig.bus.clone())
        }
    };
    let duration = if args.forever {
        None
    } else {
        args.duration_s.or(duration_s)
    };
    let mut live = live_server(args.live, bus, &args.iface)?;
    let mut stats = DriveStats::default();
    let result = shell::run_on_bus(
        &mut node,
        &args.iface,
        DriveOptions {
            speed: args.speed,
            stop_after_ns: duration.map(|d| (d * 1e9) as u64),
        },
        &mut stats,
        &mut |t_ns, f| {
            if let Some(l) = live.as_mut() {
                l.publish(t_ns, f);
            }
        },
    );
    shell::finish(
        "plant-emulator",
        &args.iface,
        args.stats_out.as_deref(),
        result,
        stats,
        EmulatorStats {
            counters: node.counters(),
            watchdog_tripped: node.watchdog_tripped(),
        },
    )
}
