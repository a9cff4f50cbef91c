//! Live sessions on SocketCAN: `bench run --iface` (the nodes as separate processes) and
//! `bench record` (a live bus, e.g. a real rig).
//!
//! The recorder is the bench itself: it opens its own socket on the interface and records
//! every frame with its kernel receive timestamp. On Ctrl-C or SIGTERM, on the end of the
//! scenario, or when the bus goes away, the MCAP file is finalized before anything else.

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;

use anyhow::{Context, bail};
use tankbench_dbc::transport::{CanBus, TransportError};

use crate::recording::{RecordError, RecorderOptions, RecordingMode, SessionRecorder};
use crate::scenario::LoadedScenario;
use crate::score::{Scorer, Summary};

/// Where the node binaries are: `TANKBENCH_BIN_DIR`, else next to this executable.
pub fn node_binary(name: &str) -> anyhow::Result<PathBuf> {
    let dir = match std::env::var_os("TANKBENCH_BIN_DIR") {
        Some(d) => PathBuf::from(d),
        None => std::env::current_exe()
            .context("locating the bench executable")?
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_default(),
    };
    let p = dir.join(name);
    if !p.exists() {
        bail!(
            "{} not found (looked in {}): build it with `cargo build --release -p {}` or set TANKBENCH_BIN_DIR",
            name,
            dir.display(),
            name
        );
    }
    Ok(p)
}

/// Why recording stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RecordStop {
    Signal,
    Done,
}

/// Maps kernel receive timestamps (ns since the epoch) into bench time: ns since the session
/// started, times the speed factor, the time base the nodes and the scenario use. The MCAP
/// keeps the kernel timestamps; the scorer works in bench time.
#[derive(Clone, Copy, Debug)]
pub struct BenchClock {
    pub t0_epoch_ns: u64,
    pub speed: f64,
}

impl BenchClock {
    /// A clock starting now.
    pub fn start(speed: f64) -> Self {
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos() as u64)
            .unwrap_or(0);
        BenchClock {
            t0_epoch_ns: now,
            speed,
        }
    }

    /// Bench time of a kernel timestamp.
    pub fn bench_ns(&self, epoch_ns: u64) -> u64 {
        (epoch_ns.saturating_sub(self.t0_epoch_ns) as f64 * self.speed) as u64
    }
}

/// Record `bus` until `done` resolves or a signal arrives. Every frame goes to the recorder
/// (kernel timestamp) and the scorer (bench time). A bus error stops the recording with that
/// error (the caller finalizes).
pub async fn record_bus(
    bus: &CanBus,
    recorder: &mut SessionRecorder,
    scorer: &mut Scorer,
    clock: BenchClock,
    done: impl std::future::Future<Output = ()>,
) -> Result<RecordStop, LiveError> {
    let mut sigterm = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
        .map_err(|e| LiveError::Signal(e.to_string()))?;
    tokio::pin!(done);
    loop {
        tokio::select! {
            biased;
            _ = tokio::signal::ctrl_c() => return Ok(RecordStop::Signal),
            _ = sigterm.recv() => return Ok(RecordStop::Signal),
            _ = &mut done => return Ok(RecordStop::Done),
            r = bus.recv() => {
                let tf = r?;
                recorder.record(tf.t_ns, &tf.frame)?;
                scorer.observe(clock.bench_ns(tf.t_ns), &tf.frame);
            }
        }
    }
}

/// Errors of a live session.
#[derive(Debug, thiserror::Error)]
pub enum LiveError {
    #[error(transparent)]
    Bus(#[from] TransportError),
    #[error(transparent)]
    Record(#[from] RecordError),
    #[error("installing the signal handler: {0}")]
    Signal(String),
}

/// `bench record`: record a live bus until Ctrl-C/SIGTERM (or `duration_s`), then finalize.
pub fn record(
    iface: &str,
    out: &Path,
    dbc: Option<&Path>,
    duration_s: Option<f64>,
) -> anyhow::Result<crate::recording::RecordStats> {
    let mut opts = RecorderOptions::new(RecordingMode::SocketCan, iface);
    if let Some(p) = dbc {
        opts.dbc_text =
            std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
        opts.dbc_name = p
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "rig.dbc".into());
    }
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    rt.block_on(async {
        let bus = CanBus::open(iface, &[])?;
        let mut recorder = SessionRecorder::create(out, opts)?;
        let mut scorer = Scorer::new("record", "socketcan", vec![], 0.0, false);
        let done = async {
            match duration_s {
                Some(d) => tokio::time::sleep(Duration::from_secs_f64(d)).await,
                None => std::future::pending::<()>().await,
            }
        };
        let r = record_bus(
            &bus,
            &mut recorder,
            &mut scorer,
            BenchClock::start(1.0),
            done,
        )
        .await;
        let stats = recorder
            .finish()
            .with_context(|| format!("finalizing {}", out.display()))?;
        r.with_context(|| {
            format!(
                "recording {iface} to {} (the file was finalized)",
                out.display()
            )
        })?;
        Ok(stats)
    })
}

/// Counters a node wrote with `--stats-out`.
fn read_node_stats(path: &Path) -> Option<serde_json::Value> {
    serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()
}

fn add_counts(scorer: &mut Scorer, stats: &serde_json::Value, key: &str, sent: bool) {
    if let Some(map) = stats.get(key).and_then(|v| v.as_object()) {
        for (k, v) in map {
            let (ext, id) = match k.strip_prefix('x') {
                Some(rest) => (true, rest),
                None => (false, k.as_str()),
            };
            if let (Ok(id), Some(n)) = (id.parse::<u32>(), v.as_u64()) {
                if sent {
                    scorer.add_sent(id, ext, n);
                } else {
                    scorer.add_received(id, ext, n);
                }
            }
        }
    }
}

/// `bench run --iface`: the plant emulator and the diag node as separate processes on
/// `iface`, the bench recording the bus.
pub fn run_socketcan(
    ls: &LoadedScenario,
    iface: &str,
    speed: f64,
    out_dir: &Path,
    calibration: Option<&Path>,
) -> anyhow::Result<Summary> {
    let s = &ls.scenario;
    if !(speed.is_finite() && speed > 0.0) {
        bail!("--speed must be > 0, got {speed}");
    }
    let plant_bin = node_binary("plant-emulator")?;
    let diag_bin = node_binary("diag-node")?;
    std::fs::create_dir_all(out_dir).with_context(|| format!("creating {}", out_dir.display()))?;
    // The diag node's configuration for this scenario, as a file.
    let mut node_cfg = s.node_config();
    if let Some(c) = calibration {
        node_cfg.calibration = Some(c.to_path_buf());
    } else if let Some(c) = &node_cfg.calibration
        && c.is_relative()
    {
        node_cfg.calibration = Some(ls.path.parent().unwrap_or(Path::new(".")).join(c));
    }
    let cfg_path = out_dir.join("diag-node.toml");
    std::fs::write(
        &cfg_path,
        toml::to_string_pretty(&node_cfg).context("serialising the diag node config")?,
    )
    .with_context(|| format!("writing {}", cfg_path.display()))?;
    let plant_stats = out_dir.join("plant-stats.json");
    let diag_stats = out_dir.join("diag-stats.json");
    let _ = std::fs::remove_file(&plant_stats);
    let _ = std::fs::remove_file(&diag_stats);
    let mcap_path = out_dir.join("session.mcap");
    let mut opts = RecorderOptions::new(RecordingMode::SocketCan, iface);
    let cal = crate::session::load_calibration(calibration, Some(ls))?;
    opts.metadata = crate::session::session_metadata(ls, &cal, Some(speed));
    let mut scorer = crate::session::scorer_for(s, "socketcan").with_speed(speed);

    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let summary = rt.block_on(async {
        let bus = CanBus::open(iface, &[])?;
        let mut recorder = SessionRecorder::create(&mcap_path, opts)?;
        let speed_s = format!("{speed}");
        let clock = BenchClock::start(speed);
        let mut plant = tokio::process::Command::new(&plant_bin)
            .args(["--iface", iface, "--speed", &speed_s, "--stats-out"])
            .arg(&plant_stats)
            .arg("--scenario")
            .arg(&ls.path)
            .stdin(Stdio::null())
            .kill_on_drop(true)
            .spawn()
            .with_context(|| format!("starting {}", plant_bin.display()))?;
        let mut diag = tokio::process::Command::new(&diag_bin)
            .args(["--iface", iface, "--speed", &speed_s, "--stats-out"])
            .arg(&diag_stats)
            .arg("--config")
            .arg(&cfg_path)
            .stdin(Stdio::null())
            .kill_on_drop(true)
            .spawn()
            .with_context(|| format!("starting {}", diag_bin.display()))?;
        // Record until the plant has run the scenario's duration.
        let plant_done = async {
            let _ = plant.wait().await;
        };
        let r = record_bus(&bus, &mut recorder, &mut scorer, clock, plant_done).await;
        // Stop the diag node and keep recording until it has exited (its last frames are on
        // the bus by then), plus a short drain for frames still in the socket.
        if let Some(pid) = diag.id() {
            // SAFETY: sending SIGTERM to our own child.
            unsafe { libc::kill(pid as i32, libc::SIGTERM) };
        }
        if let Some(pid) = plant.id() {
            // SAFETY: as above (on a signal stop the plant is still running).
            unsafe { libc::kill(pid as i32, libc::SIGTERM) };
        }
        if matches!(r, Ok(RecordStop::Done)) {
            let diag_done = async {
                let _ = tokio::time::timeout(Duration::from_secs(5), diag.wait()).await;
                tokio::time::sleep(Duration::from_millis(100)).await;
            };
            let _ = record_bus(&bus, &mut recorder, &mut scorer, clock, diag_done).await;
        }
        let _ = tokio::time::timeout(Duration::from_secs(5), diag.wait()).await;
        let _ = tokio::time::timeout(Duration::from_secs(5), plant.wait()).await;
        let stats = recorder
            .finish()
            .with_context(|| format!("finalizing {}", mcap_path.display()))?;
        r.with_context(|| {
            format!(
                "recording {iface} (the file {} was finalized)",
                mcap_path.display()
            )
        })?;
        for (path, _node) in [(&plant_stats, "plant-emulator"), (&diag_stats, "diag-node")] {
            if let Some(v) = read_node_stats(path) {
                add_counts(&mut scorer, &v, "tx_by_id", true);
                add_counts(&mut scorer, &v, "rx_by_id", false);
            }
        }
        let mut summary = scorer.finish(s.duration_s);
        summary.undecodable_frames = summary.undecodable_frames.max(stats.undecodable());
        anyhow::Ok(summary)
    })?;
    crate::session::write_summary(&out_dir.join("summary.json"), &summary)?;
    Ok(summary)
}
