//! Live sessions on SocketCAN: `bench run --iface` (the nodes as separate processes) and
//! `bench record` (a live bus, e.g. a real rig).
//!
//! The recorder is the bench itself: it opens its own socket on the interface and records
//! every frame with its kernel receive timestamp. On Ctrl-C or SIGTERM, on the end of the
//! scenario, or when the bus goes away, the MCAP file is finalized before anything else.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;

use anyhow::{Context, bail};
use tankbench_can::shell::{NodeStats, read_stats};
use tankbench_can::transport::{CanBus, TransportError};
use tankbench_rig::setup::CalibrationSource;
use tankbench_rig::{RigProfile, Setup};

use crate::forward::{Forwarder, Side};
use crate::recording::{RecordError, RecordingMode, SessionRecorder};
use crate::score::{ScoredBus, Scorer, Summary};
use crate::watch::Watch;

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
            "{} not found (looked in {}): build it with `cargo build --release -p tankbench-can` or set TANKBENCH_BIN_DIR",
            name,
            dir.display()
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

    /// Bench time now.
    pub fn now_bench_ns(&self) -> u64 {
        self.bench_ns(BenchClock::start(1.0).t0_epoch_ns)
    }

    /// Bench time of a kernel timestamp.
    pub fn bench_ns(&self, epoch_ns: u64) -> u64 {
        (epoch_ns.saturating_sub(self.t0_epoch_ns) as f64 * self.speed) as u64
    }
}

/// How often a live recording closes its chunk, so that a crash loses at most this much.
const CHUNK_FLUSH: Duration = Duration::from_secs(1);

/// Record `bus` until `done` resolves or a signal arrives. Every frame goes to the recorder
/// (kernel timestamp) and the scorer (bench time); the open chunk is written every
/// [`CHUNK_FLUSH`]; `watch` sees every frame too (live view, status line). A bus error stops the recording with that error (the caller finalizes).
pub async fn record_bus(
    bus: &CanBus,
    recorder: &mut SessionRecorder,
    scorer: &mut Scorer,
    watch: &mut Watch,
    clock: BenchClock,
    done: impl std::future::Future<Output = ()>,
) -> Result<RecordStop, LiveError> {
    let mut sigterm = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
        .map_err(|e| LiveError::Signal(e.to_string()))?;
    tokio::pin!(done);
    let mut flush = tokio::time::interval(CHUNK_FLUSH);
    flush.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            biased;
            _ = tokio::signal::ctrl_c() => return Ok(RecordStop::Signal),
            _ = sigterm.recv() => return Ok(RecordStop::Signal),
            _ = &mut done => return Ok(RecordStop::Done),
            _ = flush.tick() => recorder.flush_chunk()?,
            r = bus.recv() => {
                let tf = r?;
                recorder.record(tf.t_ns, &tf.frame)?;
                let bench_ns = clock.bench_ns(tf.t_ns);
                scorer.observe(bench_ns, &tf.frame);
                watch.on_frame(tf.t_ns, bench_ns, &tf.frame);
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
/// Every message of the rig's bus (its profile's DBC and the tank.dbc messages it lets on)
/// gets its decoded channel; the profile is recorded so the file replays and calibrates on
/// its own.
pub fn record(
    iface: &str,
    out: &Path,
    rig: &RigProfile,
    duration_s: Option<f64>,
    live: Option<SocketAddr>,
) -> anyhow::Result<crate::recording::RecordStats> {
    let mut opts = crate::recording::RecorderOptions::for_rig(rig, RecordingMode::SocketCan, iface);
    opts.metadata = vec![("rig".to_string(), crate::session::rig_metadata(rig))];
    let bus = ScoredBus::of(rig);
    let mut watch = Watch::start(rig, live, iface, &format!("bench record {iface}"))?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    rt.block_on(async {
        let can = CanBus::open(iface)?;
        let mut recorder = SessionRecorder::create(out, opts)?;
        let mut scorer = Scorer::new("record", "socketcan", bus, 0, vec![], 0.0, false);
        let done = async {
            match duration_s {
                Some(d) => tokio::time::sleep(Duration::from_secs_f64(d)).await,
                None => std::future::pending::<()>().await,
            }
        };
        let r = record_bus(
            &can,
            &mut recorder,
            &mut scorer,
            &mut watch,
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

/// Adds the frames a node sent and received (its `--stats-out` file) to the scorer's counts.
fn add_node_counts(scorer: &mut Scorer, path: &Path) {
    match read_stats::<serde::de::IgnoredAny>(path) {
        Ok(NodeStats { drive, .. }) => {
            for (k, n) in drive.tx_by_id {
                scorer.add_sent(k.id, k.extended, n);
            }
            for (k, n) in drive.rx_by_id {
                scorer.add_received(k.id, k.extended, n);
            }
        }
        Err(e) => tracing::warn!("no node counts: {e}"),
    }
}

/// The bench between the emulator's and the diag node's interface (`bench run --iface A
/// --diag-iface B`): a tokio shell around the sans-IO [`Forwarder`], copying every frame
/// received on one interface to the other through the scenario's bus faults, until `stop`
/// resolves (or its sender is dropped). Returns the forwarder (its counts) or the first bus
/// error. Each bus is a socket of its own with our own frames off, so nothing it sends comes
/// back to it; the nodes and the recorder see its frames (loopback is on).
async fn forward(
    emulator: CanBus,
    diag: CanBus,
    mut fwd: Forwarder,
    clock: BenchClock,
    mut stop: tokio::sync::oneshot::Receiver<()>,
) -> Result<Forwarder, LiveError> {
    let mut out: Vec<(Side, tankbench_dbc::CanFrame)> = Vec::with_capacity(16);
    loop {
        let wakeup_ns = fwd.next_wakeup_ns();
        // Bench time runs `speed` times faster than the wall clock.
        let until_wakeup = (wakeup_ns != u64::MAX).then(|| {
            let now_ns = clock.now_bench_ns();
            Duration::from_secs_f64(wakeup_ns.saturating_sub(now_ns) as f64 * 1e-9 / clock.speed)
        });
        let timer = async {
            match until_wakeup {
                Some(d) => tokio::time::sleep(d).await,
                None => std::future::pending().await,
            }
        };
        tokio::select! {
            biased;
            _ = &mut stop => return Ok(fwd),
            r = emulator.recv() => {
                let tf = r?;
                fwd.on_frame(clock.bench_ns(tf.t_ns), Side::Emulator, tf.frame, &mut out);
            }
            r = diag.recv() => {
                let tf = r?;
                fwd.on_frame(clock.bench_ns(tf.t_ns), Side::DiagNode, tf.frame, &mut out);
            }
            _ = timer => {
                fwd.poll(clock.now_bench_ns(), &mut out);
            }
        }
        for (side, f) in out.drain(..) {
            match side {
                Side::Emulator => emulator.send(&f).await?,
                Side::DiagNode => diag.send(&f).await?,
            }
        }
    }
}

/// `bench run --iface`: the plant emulator and the diag node as separate processes on
/// `iface`, the bench recording the bus.
///
/// With `diag_iface` (`--diag-iface`) the diag node runs on that interface instead, and the
/// bench is the only path between the two: it forwards every frame both ways through the
/// scenario's bus faults ([`Forwarder`]) and records the diag node's interface, i.e. the
/// emulator's frames as they reached the diag node and the diag node's frames as it sent them
/// (before the bus faults act on their way to the emulator); `summary.json`'s `bus_faults`
/// counts what the forwarder's injector did.
///
/// Both nodes load the same scenario file with the same rig profile and calibration as the
/// bench (the one typed path, [`tankbench_rig::Setup`]), so the three agree by construction.
pub fn run_socketcan(
    setup: &Setup,
    iface: &str,
    diag_iface: Option<&str>,
    speed: f64,
    out_dir: &Path,
    live: Option<SocketAddr>,
) -> anyhow::Result<Summary> {
    let s = &setup.scenario;
    let plant_bin = node_binary("plant-emulator")?;
    let diag_bin = node_binary("diag-node")?;
    // Built before anything starts: a bus fault that cannot act on this bus is bad input.
    let forwarder = diag_iface
        .map(|_| Forwarder::new(setup))
        .transpose()
        .context("the scenario's bus faults")?;
    // The interface the diag node runs on and the bench records.
    let recorded_iface = diag_iface.unwrap_or(iface);
    std::fs::create_dir_all(out_dir).with_context(|| format!("creating {}", out_dir.display()))?;
    // What the nodes are told: the scenario file, and the rig and calibration it resolved to.
    let mut setup_args: Vec<std::ffi::OsString> =
        vec!["--scenario".into(), setup.source.path.clone().into()];
    if setup.rig().source.path != Path::new(tankbench_rig::profile::BUNDLED_PROFILE_PATH) {
        setup_args.push("--rig".into());
        setup_args.push(setup.rig().source.path.clone().into());
    }
    let mut diag_args = setup_args.clone();
    if let CalibrationSource::File(f) = &setup.diag.calibration_source {
        diag_args.push("--calibration".into());
        diag_args.push(f.path.clone().into());
    }
    let plant_stats = out_dir.join("plant-stats.json");
    let diag_stats = out_dir.join("diag-stats.json");
    let _ = std::fs::remove_file(&plant_stats);
    let _ = std::fs::remove_file(&diag_stats);
    // Written under temporary names and put in place at the end (crate::output).
    let final_mcap = out_dir.join("session.mcap");
    let mcap_path = crate::output::partial_path(&final_mcap);
    let mut opts = crate::recording::RecorderOptions::for_rig(
        setup.rig(),
        RecordingMode::SocketCan,
        recorded_iface,
    );
    opts.metadata = crate::session::session_metadata(setup, Some(speed));
    let mut scorer = crate::session::scorer_for(setup, "socketcan", 0).with_speed(speed);
    let mut watch = Watch::start(setup.rig(), live, recorded_iface, &s.name)?;

    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let summary = rt.block_on(async {
        let bus = CanBus::open(recorded_iface)?;
        let speed_s = format!("{speed}");
        let clock = BenchClock::start(speed);
        // The forwarder runs as a task of its own, up before either node starts; `alive`
        // resolves when it ends (a bus error ends the session).
        let (stop_forwarder, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let (alive_tx, mut alive) = tokio::sync::oneshot::channel::<()>();
        let forwarder = match (forwarder, diag_iface) {
            (Some(fwd), Some(d)) => {
                let emulator_side = CanBus::open(iface)?;
                let diag_side = CanBus::open(d)?;
                Some(tokio::spawn(async move {
                    let _alive = alive_tx;
                    forward(emulator_side, diag_side, fwd, clock, stop_rx).await
                }))
            }
            _ => None,
        };
        let mut recorder = SessionRecorder::create(&mcap_path, opts)?;
        let mut plant = tokio::process::Command::new(&plant_bin)
            .args(["--iface", iface, "--speed", &speed_s, "--stats-out"])
            .arg(&plant_stats)
            .args(&setup_args)
            .stdin(Stdio::null())
            .kill_on_drop(true)
            .spawn()
            .with_context(|| format!("starting {}", plant_bin.display()))?;
        let mut diag = tokio::process::Command::new(&diag_bin)
            .args(["--iface", recorded_iface, "--speed", &speed_s, "--stats-out"])
            .arg(&diag_stats)
            .args(&diag_args)
            .stdin(Stdio::null())
            .kill_on_drop(true)
            .spawn()
            .with_context(|| format!("starting {}", diag_bin.display()))?;
        // Record until the plant has run the scenario's duration (or the forwarder failed).
        let plant_done = async {
            if forwarder.is_some() {
                tokio::select! {
                    _ = plant.wait() => {}
                    _ = &mut alive => {}
                }
            } else {
                let _ = plant.wait().await;
            }
        };
        let r = record_bus(
            &bus,
            &mut recorder,
            &mut scorer,
            &mut watch,
            clock,
            plant_done,
        )
        .await;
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
            let _ = record_bus(
                &bus,
                &mut recorder,
                &mut scorer,
                &mut watch,
                clock,
                diag_done,
            )
            .await;
        }
        let _ = tokio::time::timeout(Duration::from_secs(5), diag.wait()).await;
        let _ = tokio::time::timeout(Duration::from_secs(5), plant.wait()).await;
        let _ = stop_forwarder.send(());
        let forwarded = match forwarder {
            Some(task) => Some(match task.await {
                Ok(r) => r.map_err(anyhow::Error::from),
                Err(e) => Err(anyhow::anyhow!("the forwarder task failed: {e}")),
            }),
            None => None,
        };
        let stats = recorder
            .finish()
            .with_context(|| format!("finalizing {}", mcap_path.display()))?;
        let stopped_by_signal = matches!(r, Ok(RecordStop::Signal));
        r.with_context(|| {
            format!(
                "recording {recorded_iface} (the file {} was finalized)",
                mcap_path.display()
            )
        })?;
        let forwarded = forwarded
            .transpose()
            .with_context(|| {
                format!(
                    "forwarding between {iface} and {recorded_iface} (the file {} was finalized)",
                    mcap_path.display()
                )
            })?;
        for path in [&plant_stats, &diag_stats] {
            add_node_counts(&mut scorer, path);
        }
        let mut summary = scorer.finish(s.duration_s);
        summary.undecodable_frames = summary.undecodable_frames.max(stats.undecodable());
        summary.warnings = setup.warnings.clone();
        if let Some(fwd) = &forwarded {
            summary.bus_faults = fwd.bus_fault_counts();
            let [emu, diag] = fwd.not_forwarded().error_frames;
            if emu + diag > 0 {
                summary.warnings.push(format!(
                    "error frames received and not forwarded: {emu} on {iface}, {diag} on {recorded_iface}"
                ));
            }
        }
        if stopped_by_signal {
            summary.interrupted = true;
            summary.reached_s = (clock.now_bench_ns() as f64 * 1e-9).min(s.duration_s);
        }
        summary.verdicts = crate::verdict::check(&s.expect, &summary);
        anyhow::Ok(summary)
    })?;
    let summary_json = out_dir.join("summary.json");
    let partial_summary = crate::output::partial_path(&summary_json);
    crate::session::write_summary(&partial_summary, &summary)?;
    crate::output::publish(
        out_dir,
        &crate::session::SESSION_FILES,
        &[(mcap_path, final_mcap), (partial_summary, summary_json)],
    )?;
    Ok(summary)
}
