//! `bench`: the tankbench entry point. See `bench --help`.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};
use tankbench::interrupt::Interrupt;
use tankbench::output::{OutputDir, refuse_overwrite};
use tankbench::recorded::RecordedOverrides;
use tankbench::session::{self, InputError};
use tankbench_rig::{Overrides, RigProfile, Setup};

/// tankbench: a hardware-in-the-loop bench for leak diagnosis on a two-tank rig over CAN.
///
/// The plant emulator and the diagnosis node exchange CAN frames described by the rig's DBC
/// (the bundled dbc/tank.dbc, or a rig profile's own: --rig); every frame is recorded to MCAP
/// (open it in Foxglove, or with the `mcap` Python package) and the run is scored against the
/// emulator's ground truth in summary.json.
///
/// Exit codes: 0 success, 1 runtime failure (bus, file system), 2 bad input (scenario,
/// calibration, configuration, arguments), 3 the run finished but an expectation of the
/// scenario's [expect] table failed (`bench run`, `bench replay`).
#[derive(Parser)]
#[command(name = "bench", version, about, long_about)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run a scenario and record it: OUT/session.mcap and OUT/summary.json.
    ///
    /// By default the plant emulator and the diag node run lockstep in this process over the
    /// in-memory bus, in simulated time (no CAN, no privileges, thousands of times faster than
    /// real time). With --iface they run as separate processes (`plant-emulator`,
    /// `diag-node`, found next to `bench` or in TANKBENCH_BIN_DIR) on that SocketCAN
    /// interface, paced at --speed times real time, and the bench records the bus.
    Run {
        /// Scenario file (TOML), e.g. scenarios/pi-leak.toml. See README for the format.
        scenario: PathBuf,
        /// Output directory.
        #[arg(long, default_value = "out")]
        out: PathBuf,
        /// Calibration file (from `bench calibrate`); default: the scenario's
        /// [diagnosis] calibration, else the bundled calibration of the default rig.
        #[arg(long)]
        calibration: Option<PathBuf>,
        /// Rig profile (TOML: the rig's DBC, the roles of its signals, its plant); default:
        /// the scenario's `rig`, else the bundled rigs/tank.toml. Both nodes speak this bus.
        #[arg(long)]
        rig: Option<PathBuf>,
        /// Run the nodes as separate processes on this SocketCAN interface (e.g. vcan0).
        #[arg(long)]
        iface: Option<String>,
        /// With --iface: run the diag node on this second interface (e.g. vcan1) and the
        /// plant emulator on --iface, the bench forwarding every frame between the two
        /// through the scenario's bus faults ([[fault]] kind = "bus") and recording this
        /// interface (what the diag node received and sent). Needed for bus faults on SocketCAN.
        #[arg(long, value_name = "IFACE", requires = "iface")]
        diag_iface: Option<String>,
        /// With --iface, or lockstep with --live: run this many times faster than real time.
        #[arg(long, default_value_t = 1.0, value_parser = tankbench_can::shell::parse_speed)]
        speed: f64,
        /// Serve the bus live to Foxglove over its WebSocket protocol on ADDR (IP:PORT or PORT;
        /// default 127.0.0.1:8765; port 0 picks a free one, printed on stderr): the
        /// recording's channels /can/raw and /can/<Message>; layout
        /// foxglove/tankbench-layout.json. A lockstep run served live is paced at --speed
        /// times real time (same frames, same recording), so it can be watched.
        #[arg(long, value_name = "ADDR", num_args = 0..=1, require_equals = true,
              default_missing_value = "127.0.0.1:8765",
              value_parser = tankbench_can::live::parse_live_addr)]
        live: Option<std::net::SocketAddr>,
        /// Write the verdicts of the scenario's [expect] table as JUnit XML (one test case per
        /// expectation) to this file, for CI. A failed expectation exits with code 3.
        #[arg(long, value_name = "FILE")]
        junit: Option<PathBuf>,
    },
    /// Record a live bus (a real rig, or vcan0) to MCAP until Ctrl-C or SIGTERM, then finalize.
    Record {
        /// SocketCAN interface.
        #[arg(long)]
        iface: String,
        /// Output file.
        #[arg(long)]
        out: PathBuf,
        /// Rig profile of the bus (its DBC: every message gets a decoded channel, attached
        /// with the profile to the file). Default: the bundled rigs/tank.toml (tank.dbc).
        #[arg(long)]
        rig: Option<PathBuf>,
        /// Stop after this many seconds.
        #[arg(long, value_parser = tankbench_can::shell::parse_duration_s)]
        duration_s: Option<f64>,
        #[arg(long, value_name = "ADDR", num_args = 0..=1, require_equals = true,
              default_missing_value = "127.0.0.1:8765",
              value_parser = tankbench_can::live::parse_live_addr,
              help = tankbench_can::live::LIVE_HELP)]
        live: Option<std::net::SocketAddr>,
    },
    /// Identify the leak-free rig (discharge coefficients, pump model with its AIC table and
    /// poles, Q, R) with a standard error for each, from a leak-free scenario (run lockstep) or
    /// a recording, and write a calibration file that the diag node loads.
    ///
    /// The data must pin the model: an on/off run of at least 1800 s at the setpoint the rig
    /// will run at (the pump must be switched, tank 2 must move). The data are checked for a
    /// leak or a flow-sensor offset whatever the scenario says (tank 2's mass balance against
    /// tank 1's), and for a declared tank area they contradict. Refused data exit with code 2
    /// and what to do instead.
    Calibrate {
        /// A leak-free scenario (.toml) or a session recording (.mcap).
        input: PathBuf,
        /// Output calibration file.
        #[arg(long)]
        out: PathBuf,
        /// For a recording without a scenario in its metadata: the scenario that was run.
        #[arg(long)]
        scenario: Option<PathBuf>,
        /// Rig profile (default: the scenario's, or the one a recording carries).
        #[arg(long)]
        rig: Option<PathBuf>,
    },
    /// Run the diagnosis offline over a recording (MCAP, or a candump -L log with --candump),
    /// with the same code as the live diag node. For a lockstep session it reproduces the
    /// recorded DiagStatus frames exactly, and says so.
    Replay {
        /// Recording (.mcap), or a candump -L log with --candump.
        input: PathBuf,
        /// The input is a candump -L log (e.g. from `candump -L vcan0 > log`).
        #[arg(long)]
        candump: bool,
        /// Calibration file (default: the recorded scenario's, else the bundled one).
        #[arg(long)]
        calibration: Option<PathBuf>,
        /// Scenario describing the run (default: the one recorded in the MCAP metadata).
        #[arg(long)]
        scenario: Option<PathBuf>,
        /// Rig profile of the recording's bus (default: the one the recording carries).
        #[arg(long)]
        rig: Option<PathBuf>,
        /// Write the replay's summary.json here.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Write the verdicts of the scenario's [expect] table, checked on the replay, as
        /// JUnit XML to this file. A failed expectation exits with code 3.
        #[arg(long, value_name = "FILE")]
        junit: Option<PathBuf>,
    },
    /// Export a recording to another format: candump -L (for canplayer, cantools, python-can).
    Export {
        /// Recording (.mcap).
        input: PathBuf,
        /// Write candump -L format (`(1436509052.249713) vcan0 123#DEADBEEF`).
        #[arg(long)]
        candump: bool,
        /// Output file (default: stdout).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Interface name to write (default: the recorded one).
        #[arg(long)]
        iface: Option<String>,
    },
    /// Monte-Carlo sweep: leak sizes x the four controllers x seeds, leak-free runs and the
    /// other fault kinds, in parallel on all cores. Writes OUT/campaign.md, OUT/campaign.csv,
    /// OUT/runs.jsonl and OUT/campaign.html: per stage and controller, detection rate, delay,
    /// false alarms per hour, leak-size error, degree and isolation accuracy.
    Campaign {
        /// Output directory (default: out/campaign; with --rigs, out/rig-campaign, so that
        /// the two kinds of campaign never share a directory by default).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Seeds per (controller, leak size) cell, at most 1000.
        #[arg(long, default_value_t = 3, conflicts_with = "rigs",
              value_parser = clap::value_parser!(u64).range(0..=tankbench::campaign::MAX_SEEDS))]
        seeds: u64,
        /// Leak-free simulated hours per controller, in [0, 10000].
        #[arg(long, default_value_t = 10.0, value_parser = parse_leak_free_hours,
              conflicts_with = "rigs")]
        leak_free_hours: f64,
        /// Worker threads (0 = all cores), at most 256.
        #[arg(long, default_value_t = 0, value_parser = parse_threads)]
        threads: usize,
        /// Calibration file (default: the bundled one). Not with --rigs: each random rig is
        /// calibrated on its own run.
        #[arg(long, conflicts_with = "rigs")]
        calibration: Option<PathBuf>,
        /// Instead of the default rig: this many random rigs from the documented ranges, each
        /// calibrated by `bench calibrate` on its own leak-free run, then run leak-free and
        /// with leaks and a leak during a pump fault. Writes OUT/rig-campaign.md,
        /// rig-runs.csv, rigs.csv, rig-runs.jsonl.
        #[arg(long)]
        rigs: Option<usize>,
        // No `default_value` on the two below, so that `run` sees whether they were given:
        // they mean nothing without --rigs. (clap's `requires` is skipped for an argument with
        // a default, clap-rs/clap#3076, and when a conflicting one such as --seeds is given.)
        /// With --rigs: leak-free simulated hours per rig, in [0, 10000] [default: 4].
        #[arg(long, value_parser = parse_leak_free_hours)]
        rig_hours: Option<f64>,
        /// With --rigs: the seed the rigs are drawn from (the same seed, the same rigs)
        /// [default: 1592590343, the rigs of README's figures].
        #[arg(long)]
        rig_seed: Option<u64>,
        /// Continue an interrupted campaign in --out (same options): the runs already in
        /// its runs.jsonl are kept, only the others run; with --rigs, the rigs already
        /// finished (OUT/rigNNN/result.json) are kept.
        #[arg(long)]
        resume: bool,
    },
    /// Write a self-contained HTML report (opens offline): for a session (a directory with
    /// session.mcap, or a .mcap file) the levels, pump and inflow, Kalman residual with its
    /// LRT, CUSUM, RLS and EKF estimates and a timeline of the stage flags on one time axis,
    /// beside the detection table, control figures and verdicts of summary.json (computed
    /// from the frames when there is none); for a campaign directory, campaign.html; for a
    /// random-rig campaign directory (`bench campaign --rigs N`), rig-campaign.html with one
    /// row per rig.
    Report {
        /// Session directory, recording (.mcap), campaign or random-rig campaign directory.
        input: PathBuf,
        /// Output file (default: DIR/report.html, FILE.html beside a recording, or
        /// DIR/campaign.html).
        #[arg(long)]
        out: Option<PathBuf>,
        /// For a session: show this summary.json (e.g. from `bench replay --out`) beside the
        /// figures instead of the session directory's.
        #[arg(long)]
        summary: Option<PathBuf>,
    },
    /// Check, print or decode with a DBC file, like cantools: `bench dbc check|dump|decode`.
    Dbc {
        #[command(subcommand)]
        cmd: tankbench::dbc_tool::DbcCmd,
    },
    /// Measure the lockstep loop on simulated hours at a 100 ms sample period: with full
    /// recording, without recording, and the plant + controller alone; `bench report` of the
    /// recorded session; and peak memory.
    Perf {
        /// Simulated hours per run, in (0, 720].
        #[arg(long, default_value_t = 1.0, value_parser = parse_perf_hours)]
        hours: f64,
        /// Runs per case (the best is reported), 1 to 100.
        #[arg(long, default_value_t = 3, value_parser = parse_repeat)]
        repeat: usize,
        /// Run only this case in this process (used internally for clean peak-RSS figures).
        #[arg(long, value_parser = clap::builder::PossibleValuesParser::new(tankbench::perf::CASES))]
        case: Option<String>,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
        /// Compare `bench run` of the simulated hours, process start to summary, with this
        /// Python peer bench (../shared/peer/peer_bench.py), in turn, on this machine.
        #[arg(long)]
        peer: Option<PathBuf>,
        /// With --peer: the interpreter that has python-can, cantools, mcap and numpy.
        #[arg(long, default_value = "python3")]
        python: PathBuf,
        /// With --peer: pairs of runs (medians of the pairwise ratios are reported).
        #[arg(long, default_value_t = 5)]
        pairs: usize,
        /// With --peer: also time this scenario on the tankbench side (e.g. a rig's own bus).
        #[arg(long)]
        peer_scenario: Option<PathBuf>,
    },
}

/// A finite number in `[lo, hi]` (`open_lo`: `lo` excluded), for clap.
fn parse_f64_in(s: &str, lo: f64, hi: f64, open_lo: bool) -> Result<f64, String> {
    let v: f64 = s
        .parse()
        .map_err(|e| format!("{s:?} is not a number: {e}"))?;
    let above = if open_lo { v > lo } else { v >= lo };
    if v.is_finite() && above && v <= hi {
        Ok(v)
    } else {
        Err(format!(
            "must be in {}{lo}, {hi}], got {s}",
            if open_lo { "(" } else { "[" }
        ))
    }
}

fn parse_leak_free_hours(s: &str) -> Result<f64, String> {
    parse_f64_in(s, 0.0, tankbench::campaign::MAX_LEAK_FREE_HOURS, false)
}

fn parse_perf_hours(s: &str) -> Result<f64, String> {
    parse_f64_in(s, 0.0, 720.0, true)
}

/// An integer in `[lo, hi]`, for clap.
fn parse_usize_in(s: &str, lo: usize, hi: usize) -> Result<usize, String> {
    let v: usize = s
        .parse()
        .map_err(|e| format!("{s:?} is not a whole number: {e}"))?;
    if (lo..=hi).contains(&v) {
        Ok(v)
    } else {
        Err(format!("must be in [{lo}, {hi}], got {s}"))
    }
}

fn parse_threads(s: &str) -> Result<usize, String> {
    parse_usize_in(s, 0, tankbench::campaign::MAX_THREADS)
}

fn parse_repeat(s: &str) -> Result<usize, String> {
    parse_usize_in(s, 1, 100)
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    match run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            let input = e.chain().any(|c| {
                c.is::<InputError>()
                    || c.is::<tankbench_rig::InputError>()
                    || c.is::<diag_node::diagnosis::CalibrationError>()
                    || c.is::<diag_node::config::ConfigError>()
                    || c.downcast_ref::<tankbench::report::ReportError>()
                        .is_some_and(|r| r.is_input())
                    || c.downcast_ref::<tankbench::dbc_tool::DbcToolError>()
                        .is_some_and(|e| e.is_input())
                    || c.downcast_ref::<tankbench::recording::RecordError>()
                        .is_some_and(|r| r.is_input())
                    || c.downcast_ref::<tankbench::candump::CandumpError>()
                        .is_some_and(|r| r.is_input())
            });
            ExitCode::from(if input { 2 } else { 1 })
        }
    }
}

/// A campaign's tables on stdout, or the interruption's message and its exit code (130, 143).
fn campaign_exit(r: anyhow::Result<String>) -> anyhow::Result<ExitCode> {
    match r {
        Ok(tables) => {
            println!("{tables}");
            Ok(ExitCode::SUCCESS)
        }
        Err(e) => match e.downcast_ref::<tankbench::campaign::CampaignInterrupted>() {
            Some(i) => {
                eprintln!("{i}");
                Ok(ExitCode::from(i.exit_code))
            }
            None => Err(e),
        },
    }
}

fn print_summary(s: &tankbench::score::Summary, out: &std::path::Path) {
    println!(
        "{}: {} s simulated ({}), {} frames recorded, {} detections, {} false alarms; state {}, isolated {}, leak {:.5} cm^2 -> {}",
        s.scenario,
        s.reached_s,
        s.mode,
        s.frames.values().map(|c| c.recorded).sum::<u64>(),
        s.detections.len(),
        s.false_alarms.len(),
        s.estimate.state,
        s.estimate.isolated_fault,
        s.estimate.leak_area_cm2,
        out.display()
    );
}

/// `bench run` lockstep; with `live`, served live and paced at `speed` times real time
/// ([`tankbench::watch`]).
fn run_lockstep(
    setup: &Setup,
    out: &std::path::Path,
    live: Option<std::net::SocketAddr>,
    speed: f64,
    interrupt: Interrupt,
) -> anyhow::Result<tankbench::score::Summary> {
    let Some(addr) = live else {
        return session::run_lockstep_session_with(setup, out, Some(interrupt), None);
    };
    let start_ns = setup.scenario.start_utc_ns;
    let mut watch =
        tankbench::watch::Watch::start(setup.rig(), Some(addr), "lockstep", &setup.scenario.name)?;
    watch.pacer = Some(tankbench::watch::Pacer::new(speed, start_ns));
    let mut tap = |t_ns: u64, f: &tankbench_dbc::CanFrame| {
        watch.on_frame(t_ns, t_ns.saturating_sub(start_ns), f)
    };
    session::run_lockstep_session_with(setup, out, Some(interrupt), Some(&mut tap))
}

fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.cmd {
        Cmd::Run {
            scenario,
            out,
            calibration,
            rig,
            iface,
            diag_iface,
            speed,
            junit,
            live,
        } => {
            let started = std::time::Instant::now();
            for file in tankbench::session::SESSION_FILES {
                refuse_overwrite(
                    &out.join(file),
                    "--out",
                    &[
                        ("scenario", Some(&scenario)),
                        ("--calibration", calibration.as_deref()),
                        ("--rig", rig.as_deref()),
                    ],
                )?;
            }
            let setup = Setup::load(&scenario, &Overrides { rig, calibration })
                .map_err(InputError::from)?;
            for w in &setup.warnings {
                eprintln!("warning: {}: {w}", scenario.display());
            }
            let summary = match iface {
                None => {
                    let interrupt =
                        Interrupt::install().context("installing the signal handlers")?;
                    let summary = run_lockstep(&setup, &out, live, speed, interrupt.clone())
                        .with_context(|| format!("running {}", scenario.display()))?;
                    if summary.interrupted {
                        print_summary(&summary, &out);
                        eprintln!(
                            "interrupted by {} at {:.1} of {} simulated s: {} and {} are finalized and say so (\"interrupted\": true)",
                            interrupt.name(),
                            summary.reached_s,
                            summary.duration_s,
                            out.join("session.mcap").display(),
                            out.join("summary.json").display()
                        );
                        return Ok(ExitCode::from(interrupt.exit_code()));
                    }
                    summary
                }
                Some(iface) => {
                    if let Some(b) = setup.scenario.bus_faults.first()
                        && diag_iface.is_none()
                    {
                        // Refused rather than run without them: its expectations assume them.
                        return Err(InputError::Input(setup.source.invalid(
                            &format!("fault[{}]", b.table_index),
                            format!(
                                "bus faults on SocketCAN need a second interface for the diag node, the bench forwarding between the two through them: pass --diag-iface (e.g. --iface {iface} --diag-iface vcan1), or run lockstep without --iface"
                            ),
                        ))
                        .into());
                    }
                    if diag_iface.as_deref() == Some(iface.as_str()) {
                        return Err(InputError::Other(format!(
                            "--diag-iface {iface} is --iface itself: the bench forwards between two interfaces, give the diag node another one (e.g. vcan1)"
                        ))
                        .into());
                    }
                    let _dir = OutputDir::claim(&out, "--out")?;
                    let on = match &diag_iface {
                        Some(d) => format!("{iface} and {d}"),
                        None => iface.clone(),
                    };
                    tankbench::live::run_socketcan(
                        &setup,
                        &iface,
                        diag_iface.as_deref(),
                        speed,
                        &out,
                        live,
                    )
                    .with_context(|| format!("running {} on {on}", scenario.display()))?
                }
            };
            print_summary(&summary, &out);
            if let Some(path) = &junit {
                let command = format!("bench run {}", scenario.display());
                tankbench::verdict::write_junit(path, &summary, &command, started.elapsed())?;
            }
            Ok(tankbench::verdict::print(
                &summary.scenario,
                &summary.verdicts,
            ))
        }
        Cmd::Record {
            iface,
            out,
            rig,
            duration_s,
            live,
        } => {
            let rig = match rig {
                Some(p) => RigProfile::load(&p).map_err(InputError::from)?,
                None => RigProfile::bundled(),
            };
            let stats = tankbench::live::record(&iface, &out, &rig, duration_s, live)?;
            println!(
                "{}: {} frames recorded ({} undecodable)",
                out.display(),
                stats.raw_frames,
                stats.undecodable()
            );
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Calibrate {
            input,
            out,
            scenario,
            rig,
        } => {
            refuse_overwrite(
                &out,
                "--out",
                &[
                    ("input", Some(&input)),
                    ("--scenario", scenario.as_deref()),
                    ("--rig", rig.as_deref()),
                ],
            )?;
            let o = RecordedOverrides {
                scenario,
                rig,
                calibration: None,
            };
            let r = tankbench::calibrate::calibrate_from_path(&input, &o)?;
            let text = format!(
                "# tankbench calibration, written by `bench calibrate {}`.\n# {} samples.\n{}",
                input.display(),
                r.samples,
                r.calibration.to_toml()
            );
            let tmp = out.with_extension("toml.tmp");
            std::fs::write(&tmp, text).with_context(|| format!("writing {}", tmp.display()))?;
            std::fs::rename(&tmp, &out).with_context(|| format!("writing {}", out.display()))?;
            print!("{}", r.report);
            println!("written to {}", out.display());
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Replay {
            input,
            candump,
            calibration,
            scenario,
            rig,
            out,
            junit,
        } => {
            if let Some(o) = &out {
                refuse_overwrite(
                    &tankbench::replay::summary_path_of(o),
                    "--out",
                    &[
                        ("input", Some(&input)),
                        ("--calibration", calibration.as_deref()),
                        ("--scenario", scenario.as_deref()),
                        ("--rig", rig.as_deref()),
                    ],
                )?;
            }
            let interrupt = Interrupt::install().context("installing the signal handlers")?;
            tankbench::replay::run_replay_with(
                &tankbench::replay::ReplayOptions {
                    input,
                    candump,
                    calibration,
                    scenario,
                    rig,
                    out,
                    junit,
                },
                Some(&interrupt),
            )
        }
        Cmd::Export {
            input,
            candump,
            out,
            iface,
        } => {
            if !candump {
                return Err(
                    InputError::Other("bench export: choose a format (--candump)".into()).into(),
                );
            }
            if let Some(o) = &out {
                refuse_overwrite(o, "--out", &[("input", Some(&input))])?;
            }
            let interrupt = Interrupt::install().context("installing the signal handlers")?;
            let n = tankbench::candump::export_candump_with(
                &input,
                out.as_deref(),
                iface.as_deref(),
                Some(&interrupt),
            )?;
            if interrupt.is_set() {
                match &out {
                    Some(o) => eprintln!(
                        "interrupted by {} after {n} frames: {} not written",
                        interrupt.name(),
                        o.display()
                    ),
                    None => eprintln!(
                        "interrupted by {}: stdout holds the first {n} frames",
                        interrupt.name()
                    ),
                }
                return Ok(ExitCode::from(interrupt.exit_code()));
            }
            if out.is_some() {
                eprintln!("{n} frames exported");
            }
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Campaign {
            out,
            rigs: Some(rigs),
            rig_hours,
            rig_seed,
            threads,
            resume,
            ..
        } => {
            let interrupt = Interrupt::install().context("installing the signal handlers")?;
            let r = tankbench::rig_campaign::run_rig_campaign(
                &tankbench::rig_campaign::RigCampaignOptions {
                    out_dir: out.unwrap_or_else(|| PathBuf::from("out/rig-campaign")),
                    rigs,
                    plan: tankbench::rig_campaign::RigPlan::with_hours(rig_hours.unwrap_or(4.0)),
                    threads,
                    campaign_seed: rig_seed.unwrap_or(tankbench::rig_campaign::RIG_CAMPAIGN_SEED),
                    progress: true,
                    resume,
                    interrupt: Some(interrupt),
                },
            );
            campaign_exit(r.map(|r| r.markdown))
        }
        Cmd::Campaign {
            out,
            seeds,
            leak_free_hours,
            threads,
            calibration,
            resume,
            rigs: None,
            rig_hours,
            rig_seed,
        } => {
            if rig_hours.is_some() || rig_seed.is_some() {
                return Err(InputError::Other(
                    "campaign: --rig-hours and --rig-seed apply only with --rigs N (the random-rig campaign)"
                        .into(),
                )
                .into());
            }
            let interrupt = Interrupt::install().context("installing the signal handlers")?;
            let r = tankbench::campaign::run_campaign(&tankbench::campaign::CampaignOptions {
                out_dir: out.unwrap_or_else(|| PathBuf::from("out/campaign")),
                seeds,
                leak_free_hours,
                threads,
                calibration,
                resume,
                interrupt: Some(interrupt),
            });
            campaign_exit(r)
        }
        Cmd::Report {
            input,
            out,
            summary,
        } => {
            if let Some(o) = &out {
                // A directory's report reads the files in it.
                let in_dir = |f: &str| input.is_dir().then(|| input.join(f));
                let (mcap, sum, runs, csv) = (
                    in_dir("session.mcap"),
                    in_dir("summary.json"),
                    in_dir("runs.jsonl"),
                    in_dir("campaign.csv"),
                );
                refuse_overwrite(
                    o,
                    "--out",
                    &[
                        ("input", Some(&input)),
                        ("input", mcap.as_deref()),
                        ("input", sum.as_deref()),
                        ("input", runs.as_deref()),
                        ("input", csv.as_deref()),
                        ("--summary", summary.as_deref()),
                    ],
                )?;
            }
            let w = tankbench::report::write_report(&tankbench::report::ReportOptions {
                input,
                out,
                summary,
            })?;
            if let Some(t) = &w.truncated {
                eprintln!("warning: {t}; the report shows the frames before the cut");
            }
            println!(
                "{}: {} report, {} {}, {} bytes",
                w.path.display(),
                w.kind,
                w.items,
                if w.kind == "campaign" {
                    "runs"
                } else {
                    "frames"
                },
                w.bytes
            );
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Dbc { cmd } => {
            let stdout = std::io::stdout();
            let mut lock = stdout.lock();
            match tankbench::dbc_tool::run(&cmd, &mut lock) {
                Ok(()) => Ok(ExitCode::SUCCESS),
                // `bench dbc decode ... | head`: the reader went away, not an error of ours.
                Err(tankbench::dbc_tool::DbcToolError::Output(e))
                    if e.kind() == std::io::ErrorKind::BrokenPipe =>
                {
                    Ok(ExitCode::SUCCESS)
                }
                Err(e) => Err(e.into()),
            }
        }
        Cmd::Perf {
            hours,
            repeat,
            case,
            json,
            peer,
            python,
            pairs,
            peer_scenario,
        } => {
            let tmp = std::env::temp_dir().join(format!("tankbench-perf-{}", std::process::id()));
            std::fs::create_dir_all(&tmp)?;
            if let Some(peer) = peer {
                let rows = tankbench::perf::vs_peer(
                    &tankbench::perf::PeerOptions {
                        peer,
                        python,
                        pairs,
                        hours,
                        extra_scenario: peer_scenario,
                    },
                    &tmp,
                );
                let _ = std::fs::remove_dir_all(&tmp);
                let rows = rows?;
                if json {
                    println!("{}", serde_json::to_string_pretty(&rows)?);
                } else {
                    println!(
                        "| scenario | tankbench wall / CPU (median) | peer wall / CPU (median) | wall ratio | CPU ratio | B/frame |"
                    );
                    println!("|---|---|---|---|---|---|");
                    for r in &rows {
                        let med = |v: &[tankbench::perf::ProcessRun], f: fn(&tankbench::perf::ProcessRun) -> f64| {
                            let mut x: Vec<f64> = v.iter().map(f).collect();
                            x.sort_by(|a, b| a.total_cmp(b));
                            x[x.len() / 2]
                        };
                        println!(
                            "| {} | {:.3} s / {:.3} s | {:.2} s / {:.2} s | {:.0}x | {:.0}x | {:.1} |",
                            r.scenario,
                            med(&r.tankbench, |p| p.wall_s),
                            med(&r.tankbench, |p| p.cpu_s),
                            med(&r.peer, |p| p.wall_s),
                            med(&r.peer, |p| p.cpu_s),
                            r.wall_ratio_median,
                            r.cpu_ratio_median,
                            r.bytes_per_frame
                        );
                    }
                }
                return Ok(ExitCode::SUCCESS);
            }
            let results = match case {
                Some(c) => vec![tankbench::perf::run_case(&c, hours, repeat, &tmp)?],
                None => {
                    let exe = std::env::current_exe()?;
                    let mut v = Vec::new();
                    for c in tankbench::perf::CASES {
                        let o = std::process::Command::new(&exe)
                            .args([
                                "perf",
                                "--json",
                                "--case",
                                c,
                                "--hours",
                                &hours.to_string(),
                                "--repeat",
                                &repeat.to_string(),
                            ])
                            .output()
                            .with_context(|| format!("running perf case {c}"))?;
                        if !o.status.success() {
                            anyhow::bail!(
                                "perf case {c} failed: {}",
                                String::from_utf8_lossy(&o.stderr)
                            );
                        }
                        let r: Vec<serde_json::Value> = serde_json::from_slice(&o.stdout)?;
                        v.extend(r);
                    }
                    let _ = std::fs::remove_dir_all(&tmp);
                    if json {
                        println!("{}", serde_json::to_string_pretty(&v)?);
                    } else {
                        println!(
                            "| case | simulated | wall (best of {repeat}) | CPU | x real time | frames | peak RSS | MCAP size |"
                        );
                        println!("|---|---|---|---|---|---|---|---|");
                        for r in &v {
                            println!(
                                "| {} | {} s | {:.4} s | {:.4} s | {:.0} | {} | {:.1} MB | {:.1} MB |",
                                r["case"].as_str().unwrap_or(""),
                                r["simulated_s"],
                                r["best_wall_s"].as_f64().unwrap_or(f64::NAN),
                                r["cpu_s"].as_f64().unwrap_or(f64::NAN),
                                r["realtime_factor"].as_f64().unwrap_or(f64::NAN),
                                r["frames"],
                                r["peak_rss_mb"].as_f64().unwrap_or(f64::NAN),
                                r["mcap_bytes"].as_f64().unwrap_or(0.0) / 1e6
                            );
                        }
                    }
                    return Ok(ExitCode::SUCCESS);
                }
            };
            let _ = std::fs::remove_dir_all(&tmp);
            println!("{}", serde_json::to_string(&results)?);
            Ok(ExitCode::SUCCESS)
        }
    }
}
