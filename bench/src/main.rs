//! `bench`: the tankbench entry point. See `bench --help`.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};
use tankbench::scenario::Scenario;
use tankbench::session::{self, InputError, LockstepOptions};

/// tankbench: a hardware-in-the-loop bench for leak diagnosis on a two-tank rig over CAN.
///
/// The plant emulator and the diagnosis node exchange CAN frames described by dbc/tank.dbc;
/// every frame is recorded to MCAP (open it in Foxglove, or with the `mcap` Python package)
/// and the run is scored against the emulator's ground truth in summary.json.
#[derive(Parser)]
#[command(name = "bench", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run a scenario: lockstep in one process by default (no CAN, no privileges, faster than
    /// real time), or as separate processes over SocketCAN with --iface. Writes
    /// OUT/session.mcap and OUT/summary.json.
    Run {
        /// Scenario file (TOML), e.g. scenarios/pi-leak.toml.
        scenario: PathBuf,
        /// Output directory.
        #[arg(long, default_value = "out")]
        out: PathBuf,
        /// Calibration file (from `bench calibrate`); default: the scenario's, else the
        /// bundled calibration of the default rig.
        #[arg(long)]
        calibration: Option<PathBuf>,
    },
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()))
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    match run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            let input = e.chain().any(|c| c.is::<InputError>() || c.is::<tankbench::scenario::ScenarioError>());
            ExitCode::from(if input { 2 } else { 1 })
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.cmd {
        Cmd::Run { scenario, out, calibration } => {
            let ls = Scenario::load(&scenario).map_err(InputError::from)?;
            let cal = session::load_calibration(calibration.as_deref(), Some(&ls))?;
            let summary = session::run_lockstep_session(&ls, LockstepOptions { out_dir: &out, calibration: cal, progress: true })
                .with_context(|| format!("running {}", scenario.display()))?;
            println!(
                "{}: {} s simulated, {} frames recorded, {} detections, {} false alarms -> {}",
                summary.scenario,
                summary.duration_s,
                summary.frames.values().map(|c| c.recorded).sum::<u64>(),
                summary.detections.len(),
                summary.false_alarms.len(),
                out.join("session.mcap").display()
            );
            Ok(ExitCode::SUCCESS)
        }
    }
}
