//! `plant-emulator`: the two-tank rig emulator as its own process on a SocketCAN interface.
//!
//! It integrates the nonlinear tanks in (accelerated) real time, sends PlantLevels and
//! PlantInflow every sensor period, applies PumpCmd frames as they arrive, obeys BenchFaultCmd
//! frames, publishes the emulator-only ground truth (IDs 0x780-0x7FF), and stops the pump when
//! pump commands stop arriving for `--watchdog-ms` (safe state).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Parser;
use plant_emulator::faults::FaultSchedule;
use plant_emulator::model::PlantParams;
use plant_emulator::node::{EmulatorConfig, EmulatorNode};
use plant_emulator::sensors::SensorParams;
use serde::Deserialize;
use tankbench_dbc::driver::{DriveOptions, DriveStats, StopReason, drive};
use tankbench_dbc::transport::CanBus;

/// Emulate the two-tank rig on a SocketCAN interface.
#[derive(Parser)]
#[command(name = "plant-emulator", version, about, long_about = None)]
struct Args {
    /// SocketCAN interface, e.g. vcan0.
    #[arg(long)]
    iface: String,
    /// Scenario file: its [plant], [sensors], [emulator], [[fault]] and seed are used (the
    /// other tables are ignored). Default: the default rig, no faults.
    #[arg(long)]
    scenario: Option<PathBuf>,
    /// Run this many times faster than real time (every node on the bus must agree).
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    /// Stop after this many simulated seconds (default: the scenario's duration_s; without a
    /// scenario, run until Ctrl-C/SIGTERM).
    #[arg(long)]
    duration_s: Option<f64>,
    /// Run until Ctrl-C/SIGTERM even if the scenario has a duration.
    #[arg(long)]
    forever: bool,
    /// Override the watchdog: stop the pump after this many ms without PumpCmd.
    #[arg(long)]
    watchdog_ms: Option<u32>,
    /// Write the frame counters as JSON to this file at exit.
    #[arg(long)]
    stats_out: Option<PathBuf>,
}

/// The part of a scenario file the emulator reads (the bench's scenario schema is checked
/// by `bench`; unknown tables are ignored here).
#[derive(Deserialize, Default)]
struct PlantScenario {
    #[serde(default)]
    duration_s: Option<f64>,
    #[serde(default)]
    seed: u64,
    #[serde(default)]
    plant: PlantParams,
    #[serde(default)]
    sensors: SensorParams,
    #[serde(default)]
    emulator: EmulatorConfig,
    #[serde(default, rename = "fault")]
    faults: Vec<plant_emulator::faults::FaultSpec>,
}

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
            eprintln!("plant-emulator: error: {e:#}");
            ExitCode::from(if e.chain().any(|c| c.is::<InputError>()) {
                2
            } else {
                1
            })
        }
    }
}

#[derive(Debug, thiserror::Error)]
#[error("{0}")]
struct InputError(String);

fn run(args: Args) -> anyhow::Result<()> {
    let sc: PlantScenario = match &args.scenario {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            toml::from_str(&text).map_err(|e| {
                let line = e
                    .span()
                    .map(|s| text[..s.start].matches('\n').count() + 1)
                    .unwrap_or(0);
                InputError(format!(
                    "{}: line {line}: {}",
                    p.display(),
                    e.message().trim()
                ))
            })?
        }
        None => PlantScenario::default(),
    };
    let mut emu_cfg = sc.emulator.clone();
    if let Some(w) = args.watchdog_ms {
        emu_cfg.watchdog_ms = w;
    }
    let faults = FaultSchedule::new(sc.faults.clone()).map_err(|e| InputError(e.to_string()))?;
    let mut node = EmulatorNode::new(
        sc.plant.clone(),
        sc.sensors.clone(),
        faults,
        emu_cfg,
        sc.seed,
        0,
    )
    .map_err(|e| InputError(e.to_string()))?;
    if !(args.speed.is_finite() && args.speed > 0.0) {
        return Err(InputError(format!("--speed must be > 0, got {}", args.speed)).into());
    }
    let duration = if args.forever {
        None
    } else {
        args.duration_s.or(sc.duration_s)
    };
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let mut stats = DriveStats::default();
    let result = rt.block_on(async {
        let bus = CanBus::open(&args.iface, &[])?;
        tracing::info!(iface = %args.iface, speed = args.speed, "plant emulator running");
        drive(
            &mut node,
            &bus,
            DriveOptions {
                speed: args.speed,
                stop_after_ns: duration.map(|d| (d * 1e9) as u64),
            },
            &mut stats,
        )
        .await
    });
    if let Some(path) = &args.stats_out {
        let json = serde_json::json!({
            "node": "plant-emulator",
            "tx_by_id": DriveStats::counts_json(&stats.tx_by_id),
            "rx_by_id": DriveStats::counts_json(&stats.rx_by_id),
            "counters": node.counters(),
            "watchdog_tripped": node.watchdog_tripped(),
        });
        tankbench_dbc::driver::write_json_atomic(path, &json)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    match result {
        Ok(StopReason::Signal) => tracing::info!("stopped by signal"),
        Ok(StopReason::Duration) => tracing::info!("scenario duration reached"),
        Err(e) => return Err(e).context(format!("on {}", args.iface)),
    }
    Ok(())
}
