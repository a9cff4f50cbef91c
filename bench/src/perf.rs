//! `bench perf`: the lockstep loop's speed on one simulated hour at a 100 ms sample period.
//!
//! Cases (each best of `repeat` runs, single thread):
//! - `record`: the whole bench on one thread: plant, diag node with all five diagnosis stages,
//!   scoring, and full MCAP recording (raw + decoded channels, zstd chunks) to a file;
//! - `record-bg`: the same with the zstd chunk compression on a second thread (same bytes);
//! - `record-thread`: the same with the whole recorder on a second thread (same bytes; what
//!   `bench run` does);
//! - `no-record`: the same without the recorder;
//! - `plant-controller`: the plant model and a PI controller alone, no CAN, no diagnosis;
//! - `report`: `bench report` of the recorded session (recorded first, untimed), run as a
//!   child process: process start to the HTML file written, and the child's peak memory.
//!
//! Peak memory is the process's maximum resident set size (getrusage), measured for each
//! case in a fresh child process (`bench perf --case NAME`), so the cases don't mask each
//! other.

use std::path::Path;
use std::time::Instant;

use diag_node::control::{Controller, ControllerConfig, ControllerKind};
use diag_node::diagnosis::Calibration;
use plant_emulator::model::{Plant, PlantParams};
use plant_emulator::sensors::{SensorParams, Sensors};
use serde::Serialize;

use tankbench_rig::{Setup, SourceFile};

use crate::session::{RecordThreads, RecordTo, SessionOptions, run_session};

/// The perf cases.
pub const CASES: [&str; 6] = [
    "record",
    "record-bg",
    "record-thread",
    "no-record",
    "plant-controller",
    "report",
];

/// One measured case.
#[derive(Clone, Debug, Serialize)]
pub struct PerfResult {
    pub case: String,
    pub simulated_s: f64,
    pub best_wall_s: f64,
    /// CPU time of the process (all threads) of the run with the best wall time.
    pub cpu_s: f64,
    pub realtime_factor: f64,
    pub frames: u64,
    pub peak_rss_mb: f64,
    pub mcap_bytes: u64,
    /// `report`: size of the HTML report, bytes.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub report_bytes: Option<u64>,
}

/// The scenario of the benchmark on the bundled rig: PID (the most expensive controller), a
/// leak at half time.
pub fn perf_setup(hours: f64) -> Setup {
    let text = format!(
        r#"
name = "perf"
duration_s = {}
seed = 1
[controller]
kind = "pid"
setpoint_cm = 30
[[fault]]
kind = "leak"
at_s = {}
area_cm2 = 0.02
"#,
        hours * 3600.0,
        hours * 1800.0
    );
    let src = SourceFile {
        path: "<perf>".into(),
        text,
    };
    let (s, rig) =
        tankbench_rig::Scenario::from_source(&src, None).expect("the perf scenario is valid");
    Setup::with_calibration(
        s,
        src,
        rig,
        (
            Calibration::bundled(),
            tankbench_rig::setup::CalibrationSource::Bundled,
        ),
    )
    .expect("the perf setup is valid")
}

/// Peak RSS of this process, MB.
pub fn peak_rss_mb() -> f64 {
    // SAFETY: getrusage only writes into the struct we pass.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    let rc = unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut ru) };
    if rc == 0 {
        ru.ru_maxrss as f64 / 1024.0
    } else {
        f64::NAN
    }
}

/// CPU time of this process (all threads), s.
pub fn process_cpu_s() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime only writes into the struct we pass.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    if rc == 0 {
        ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
    } else {
        f64::NAN
    }
}

/// The children's resource usage: (peak RSS of the largest child, MB; CPU time of all the
/// children waited for, s).
fn children_usage() -> (f64, f64) {
    // SAFETY: getrusage only writes into the struct we pass.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    if unsafe { libc::getrusage(libc::RUSAGE_CHILDREN, &mut ru) } != 0 {
        return (f64::NAN, f64::NAN);
    }
    let tv = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    (
        ru.ru_maxrss as f64 / 1024.0,
        tv(ru.ru_utime) + tv(ru.ru_stime),
    )
}

/// `report`: record the session (untimed), then time `bench report` on it as a child
/// process, best of `repeat`.
fn report_case(setup: &Setup, repeat: usize, tmp: &Path) -> anyhow::Result<PerfResult> {
    use anyhow::Context;
    let path = tmp.join("perf-report.mcap");
    let opts = SessionOptions {
        record: Some(RecordTo {
            path: path.clone(),
            threads: RecordThreads::RecorderThread,
        }),
        progress: false,
        interrupt: None,
    };
    let stats = run_session(setup, &opts)?.record.unwrap_or_default();
    let s = &setup.scenario;
    let html = tmp.join("perf-report.html");
    let exe = std::env::current_exe()?;
    let (mut best, mut best_cpu) = (f64::INFINITY, f64::NAN);
    for _ in 0..repeat.max(1) {
        let (_, c0) = children_usage();
        let t0 = Instant::now();
        let out = std::process::Command::new(&exe)
            .arg("report")
            .arg(&path)
            .arg("--out")
            .arg(&html)
            .output()
            .context("running bench report")?;
        let wall = t0.elapsed().as_secs_f64();
        if !out.status.success() {
            anyhow::bail!(
                "bench report failed: {}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
        if wall < best {
            best = wall;
            best_cpu = children_usage().1 - c0;
        }
    }
    let report_bytes = std::fs::metadata(&html).map(|m| m.len()).ok();
    let _ = std::fs::remove_file(&path);
    let _ = std::fs::remove_file(&html);
    Ok(PerfResult {
        case: "report".into(),
        simulated_s: s.duration_s,
        best_wall_s: best,
        cpu_s: best_cpu,
        realtime_factor: s.duration_s / best,
        frames: stats.raw_frames,
        peak_rss_mb: children_usage().0,
        mcap_bytes: stats.file_bytes,
        report_bytes,
    })
}

/// Run one case `repeat` times in this process; `tmp` holds the recording.
pub fn run_case(case: &str, hours: f64, repeat: usize, tmp: &Path) -> anyhow::Result<PerfResult> {
    let setup = perf_setup(hours);
    if case == "report" {
        return report_case(&setup, repeat, tmp);
    }
    let s = &setup.scenario;
    let cal = setup.calibration().clone();
    let mut best = f64::INFINITY;
    let mut best_cpu = f64::NAN;
    let mut frames = 0;
    let mut mcap_bytes = 0;
    for rep in 0..repeat.max(1) {
        // A fresh file per repetition, removed after the timing (truncating the previous
        // run's file inside the timed region would measure the file system, not the bench).
        let path = tmp.join(format!("perf-{rep}.mcap"));
        let t0 = Instant::now();
        let c0 = process_cpu_s();
        match case {
            "record" | "record-bg" | "record-thread" => {
                // "record": everything on one thread (the one-core figure); "record-bg": the
                // chunk compression on a second thread; "record-thread": the whole recorder on
                // a second thread, as `bench run` does (same bytes in all three).
                let threads = match case {
                    "record" => RecordThreads::Inline,
                    "record-bg" => RecordThreads::BackgroundCompression,
                    _ => RecordThreads::RecorderThread,
                };
                let opts = SessionOptions {
                    record: Some(RecordTo {
                        path: path.clone(),
                        threads,
                    }),
                    progress: false,
                    interrupt: None,
                };
                let out = run_session(&setup, &opts)?;
                let stats = out.record.unwrap_or_default();
                frames = stats.raw_frames;
                mcap_bytes = stats.file_bytes;
            }
            "no-record" => {
                let out = run_session(&setup, &SessionOptions::default())?;
                frames = out.summary.frames.values().map(|c| c.recorded).sum();
            }
            "plant-controller" => {
                let mut plant = Plant::new(PlantParams::default())?;
                let mut sensors = Sensors::new(SensorParams::default(), 1);
                let p = ControllerConfig::new(ControllerKind::Pi, 30.0)
                    .resolve(cal.nominal_u_pct(30.0))?;
                let mut ctrl = Controller::new(p);
                let n = (hours * 36_000.0) as usize;
                let mut acc = 0.0;
                for k in 0..n {
                    let t = k as f64 * 0.1;
                    plant.advance_to(t);
                    let r = sensors.sample(&plant.state(), plant.faults(), t);
                    let u = ctrl.step(r.h1_cm, 0.1);
                    plant.set_pump_cmd(t, u);
                    acc += u;
                }
                std::hint::black_box(acc);
                frames = 0;
            }
            other => anyhow::bail!("unknown perf case {other:?}: expected one of {CASES:?}"),
        }
        let wall = t0.elapsed().as_secs_f64();
        let _ = std::fs::remove_file(&path);
        if wall < best {
            best = wall;
            best_cpu = process_cpu_s() - c0;
        }
    }
    Ok(PerfResult {
        case: case.into(),
        simulated_s: s.duration_s,
        best_wall_s: best,
        cpu_s: best_cpu,
        realtime_factor: s.duration_s / best,
        frames,
        peak_rss_mb: peak_rss_mb(),
        mcap_bytes,
        report_bytes: None,
    })
}

/// What `bench perf --peer` compares.
#[derive(Clone, Debug)]
pub struct PeerOptions {
    /// The Python peer bench (`../shared/peer/peer_bench.py`).
    pub peer: std::path::PathBuf,
    /// The interpreter with python-can, cantools, mcap and numpy.
    pub python: std::path::PathBuf,
    /// Pairs of runs (tankbench, peer), alternated.
    pub pairs: usize,
    /// Simulated hours per run.
    pub hours: f64,
    /// Also run the tankbench side on this scenario (e.g. a rig with its own DBC).
    pub extra_scenario: Option<std::path::PathBuf>,
}

/// One process run: wall and CPU (user + system, all threads) seconds.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct ProcessRun {
    pub wall_s: f64,
    pub cpu_s: f64,
}

/// Runs `cmd` to completion; its wall time, and its CPU time from the children's rusage.
fn time_process(cmd: &mut std::process::Command) -> anyhow::Result<ProcessRun> {
    use anyhow::Context;
    let (_, c0) = children_usage();
    let t0 = Instant::now();
    let out = cmd
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .output()
        .with_context(|| format!("running {cmd:?}"))?;
    let wall_s = t0.elapsed().as_secs_f64();
    if !out.status.success() {
        anyhow::bail!(
            "{cmd:?} failed ({}): {}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let (_, c1) = children_usage();
    Ok(ProcessRun {
        wall_s,
        cpu_s: c1 - c0,
    })
}

/// One row of the comparison: a tankbench scenario against the peer.
#[derive(Clone, Debug, Serialize)]
pub struct PeerComparison {
    pub scenario: String,
    pub tankbench: Vec<ProcessRun>,
    pub peer: Vec<ProcessRun>,
    /// Medians of the pairwise ratios peer / tankbench.
    pub wall_ratio_median: f64,
    pub cpu_ratio_median: f64,
    /// MCAP bytes per recorded frame of the tankbench run.
    pub bytes_per_frame: f64,
    pub frames: u64,
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// `bench perf --peer`: `bench run` of a simulated hour with full recording, process start to
/// summary, against the Python peer bench (`peer_bench.py --sim-seconds N --mcap ...`) on the
/// same machine, in turn (A B A B ...), as its README asks; medians of the pairwise ratios.
pub fn vs_peer(o: &PeerOptions, tmp: &Path) -> anyhow::Result<Vec<PeerComparison>> {
    use anyhow::Context;
    let exe = std::env::current_exe().context("locating the bench executable")?;
    let setup = perf_setup(o.hours);
    let bundled = tmp.join("perf.toml");
    std::fs::write(&bundled, &setup.source.text)
        .with_context(|| format!("writing {}", bundled.display()))?;
    let mut scenarios = vec![bundled];
    if let Some(p) = &o.extra_scenario {
        scenarios.push(p.clone());
    }
    let sim_s = (o.hours * 3600.0).round().to_string();
    let mut out = Vec::new();
    for sc in &scenarios {
        let (mut tb, mut py) = (Vec::new(), Vec::new());
        let mut frames = 0;
        let mut bytes = 0;
        for k in 0..o.pairs.max(1) {
            let dir = tmp.join(format!("run-{k}"));
            let _ = std::fs::remove_dir_all(&dir);
            tb.push(time_process(
                std::process::Command::new(&exe)
                    .arg("run")
                    .arg(sc)
                    .arg("--out")
                    .arg(&dir),
            )?);
            let summary: serde_json::Value = serde_json::from_str(
                &std::fs::read_to_string(dir.join("summary.json"))
                    .with_context(|| format!("reading the summary of {}", sc.display()))?,
            )?;
            frames = summary["frames"].as_object().map_or(0, |m| {
                m.values().filter_map(|c| c["recorded"].as_u64()).sum()
            });
            bytes = std::fs::metadata(dir.join("session.mcap")).map_or(0, |m| m.len());
            let _ = std::fs::remove_dir_all(&dir);
            let peer_mcap = tmp.join("peer.mcap");
            py.push(time_process(
                std::process::Command::new(&o.python)
                    .arg(&o.peer)
                    .args(["--sim-seconds", &sim_s, "--mcap"])
                    .arg(&peer_mcap),
            )?);
            let _ = std::fs::remove_file(&peer_mcap);
        }
        let mut wr: Vec<f64> = tb
            .iter()
            .zip(&py)
            .map(|(a, b)| b.wall_s / a.wall_s)
            .collect();
        let mut cr: Vec<f64> = tb.iter().zip(&py).map(|(a, b)| b.cpu_s / a.cpu_s).collect();
        out.push(PeerComparison {
            scenario: sc.display().to_string(),
            wall_ratio_median: median(&mut wr),
            cpu_ratio_median: median(&mut cr),
            bytes_per_frame: bytes as f64 / frames.max(1) as f64,
            frames,
            tankbench: tb,
            peer: py,
        });
    }
    Ok(out)
}
