//! The session harness: one lockstep run of a [`Setup`], scored, optionally recorded to MCAP.
//! Every in-process run goes through [`run_session`]: `bench run`, `bench campaign`,
//! `bench perf`, `bench calibrate` of a scenario, and the end-to-end tests.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use tankbench_dbc::CanFrame;
use tankbench_rig::Setup;

use crate::interrupt::Interrupt;
use crate::lockstep::{FrameSink, Lockstep, Sender};
use crate::output::{OutputDir, partial_path};
use crate::recording::thread::RecorderThread;
use crate::recording::{RecordError, RecordStats, RecorderOptions, RecordingMode, SessionRecorder};
use crate::score::{ScoredBus, Scorer, Summary, TruthFault};

/// Errors of a session that are the user's input (exit code 2).
#[derive(Debug, thiserror::Error)]
pub enum InputError {
    #[error(transparent)]
    Input(#[from] tankbench_rig::InputError),
    #[error("{0}")]
    Other(String),
}

/// The ground truth of a scenario: its plant faults, then its bus faults.
pub fn truth_faults(setup: &Setup) -> Vec<TruthFault> {
    let s = &setup.scenario;
    let plant = s.faults.iter().map(|f| TruthFault {
        kind: f.kind.name().to_string(),
        onset_s: f.at_s,
        magnitude: f.magnitude(),
        ramp_s: f.ramp_s,
        until_s: f.until_s,
        bus: None,
    });
    let bus = s.bus_faults.iter().map(|b| TruthFault {
        kind: TruthFault::BUS.to_string(),
        onset_s: b.at_s,
        magnitude: 0.0,
        ramp_s: 0.0,
        until_s: b.until_s,
        bus: Some(b.clone()),
    });
    plant.chain(bus).collect()
}

/// A scorer for a setup's run, on its bus from its time base.
pub fn scorer_for(setup: &Setup, mode: &str, start_ns: u64) -> Scorer {
    let s = &setup.scenario;
    Scorer::new(
        &s.name,
        mode,
        ScoredBus::of(setup.rig()),
        start_ns,
        truth_faults(setup),
        s.controller.setpoint_cm,
        s.controller.kind == diag_node::control::ControllerKind::Onoff,
    )
}

/// The metadata records of a session: the scenario (its file verbatim and its time base), the
/// rig profile (so a recording of a rig's bus is decoded and replayed without being told), the
/// calibration the diag node used (so `bench replay` reproduces the run), and the pace.
pub fn session_metadata(
    setup: &Setup,
    speed: Option<f64>,
) -> Vec<(String, BTreeMap<String, String>)> {
    let s = &setup.scenario;
    let mut m = BTreeMap::new();
    m.insert("name".to_string(), s.name.clone());
    m.insert("path".to_string(), setup.source.path.display().to_string());
    m.insert("toml".to_string(), setup.source.text.clone());
    m.insert("seed".to_string(), s.seed.to_string());
    m.insert("duration_s".to_string(), s.duration_s.to_string());
    m.insert(
        "controller".to_string(),
        s.controller.kind.as_str().to_string(),
    );
    m.insert(
        "start_utc".to_string(),
        tankbench_rig::timebase::format_utc(s.start_utc_ns),
    );
    m.insert("start_ns".to_string(), s.start_utc_ns.to_string());
    m.insert(
        "calibration_toml".to_string(),
        setup.calibration().to_toml(),
    );
    m.insert(
        "calibration_path".to_string(),
        setup.diag.calibration_source.describe(),
    );
    if let Some(speed) = speed {
        m.insert("speed".to_string(), speed.to_string());
    }
    vec![
        ("scenario".to_string(), m),
        ("rig".to_string(), rig_metadata(setup.rig())),
    ]
}

/// The `rig` metadata record: the profile verbatim and the DBC it names.
pub fn rig_metadata(rig: &tankbench_rig::RigProfile) -> BTreeMap<String, String> {
    let mut r = BTreeMap::new();
    r.insert("name".to_string(), rig.name.clone());
    r.insert("path".to_string(), rig.source.path.display().to_string());
    r.insert("toml".to_string(), rig.source.text.clone());
    r.insert("dbc_name".to_string(), rig.dbc_name.clone());
    r
}

/// The recorder of a session, on the loop's thread or on its own.
enum Recorder {
    Inline(Box<SessionRecorder>),
    Thread(RecorderThread),
}

impl Recorder {
    #[inline]
    fn record(&mut self, t_ns: u64, frame: &CanFrame) -> Result<(), RecordError> {
        match self {
            Recorder::Inline(r) => r.record(t_ns, frame),
            Recorder::Thread(r) => r.record(t_ns, frame),
        }
    }

    fn finish(self) -> Result<RecordStats, RecordError> {
        match self {
            Recorder::Inline(r) => (*r).finish(),
            Recorder::Thread(r) => r.finish(),
        }
    }
}

/// Recorder + scorer (+ an optional tap that sees every frame) as one sink.
struct RecordAndScore<'a, 'b> {
    recorder: Option<&'a mut Recorder>,
    scorer: &'a mut Scorer,
    tap: &'a mut (dyn FnMut(u64, &CanFrame) + 'b),
}

impl FrameSink for RecordAndScore<'_, '_> {
    type Error = RecordError;
    #[inline]
    fn on_frame(&mut self, t_ns: u64, frame: &CanFrame, sender: Sender) -> Result<(), RecordError> {
        if let Some(r) = self.recorder.as_deref_mut() {
            r.record(t_ns, frame)?;
        }
        let _ = self.scorer.on_frame(t_ns, frame, sender);
        (self.tap)(t_ns, frame);
        Ok(())
    }
}

/// Which threads record a session. The file is the same, byte for byte, in every case.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RecordThreads {
    /// Everything on the loop's thread (the one-core figure; deterministic tests).
    Inline,
    /// The zstd chunk compression on a second thread, the JSON on the loop's.
    BackgroundCompression,
    /// The whole recorder (JSON, MCAP framing, zstd, write) on a second thread
    /// ([`RecorderThread`]): the loop only copies frames. What `bench run` does.
    RecorderThread,
}

/// Where and how a session is recorded.
#[derive(Clone, Debug)]
pub struct RecordTo {
    pub path: PathBuf,
    pub threads: RecordThreads,
}

/// How a session runs.
#[derive(Clone, Debug, Default)]
pub struct SessionOptions {
    /// Record every frame to this MCAP file.
    pub record: Option<RecordTo>,
    /// A progress bar on stderr once the run has taken a few seconds.
    pub progress: bool,
    /// Stop early when this is set (checked every simulated second): the recording is
    /// finalized and the summary says `interrupted` and how far the run got.
    pub interrupt: Option<Interrupt>,
}

/// A finished session.
#[derive(Clone, Debug)]
pub struct SessionOutcome {
    pub summary: Summary,
    pub record: Option<RecordStats>,
}

/// Runs a setup lockstep to its end (or to an interrupt): scores it, records it if asked.
/// The recording is finalized whatever happens (nothing recorded is lost).
pub fn run_session(setup: &Setup, opts: &SessionOptions) -> anyhow::Result<SessionOutcome> {
    run_session_with(setup, opts, &mut |_, _| {})
}

/// As [`run_session`], handing every frame that crosses the bus to `tap` as well (in bus
/// order, with its time on the bus's clock), e.g. to calibrate from a run without a file.
pub fn run_session_with(
    setup: &Setup,
    opts: &SessionOptions,
    tap: &mut dyn FnMut(u64, &CanFrame),
) -> anyhow::Result<SessionOutcome> {
    let s = &setup.scenario;
    let mut lockstep = Lockstep::new(setup).context("building the lockstep run")?;
    let mut recorder = match &opts.record {
        Some(r) => {
            let mut ro = RecorderOptions::for_rig(setup.rig(), RecordingMode::Lockstep, "lockstep");
            ro.metadata = session_metadata(setup, None);
            ro.background_compression = r.threads == RecordThreads::BackgroundCompression;
            let rec = SessionRecorder::create(&r.path, ro)?;
            Some(match r.threads {
                RecordThreads::RecorderThread => match RecorderThread::spawn(rec) {
                    Ok(t) => Recorder::Thread(t),
                    Err((e, rec)) => {
                        // Same bytes inline, only slower.
                        tracing::warn!(
                            "the recorder thread could not start ({e}): recording on the loop's thread"
                        );
                        Recorder::Inline(rec)
                    }
                },
                RecordThreads::Inline | RecordThreads::BackgroundCompression => {
                    Recorder::Inline(Box::new(rec))
                }
            })
        }
        None => None,
    };
    let start_ns = s.start_utc_ns;
    // Without bus faults no frame of this bus is corrupted: no CRC work in the scorer.
    let mut scorer = scorer_for(setup, "lockstep", start_ns)
        .with_e2e_checks(!setup.scenario.bus_faults.is_empty());
    let end_ns = lockstep.end_ns();
    let mut bar = crate::progress::Progress::new(
        Some(s.duration_s as u64),
        "{spinner} {msg} [{bar:40}] {pos}/{len} simulated s ({eta})",
        s.name.clone(),
        opts.progress,
    );
    // One simulated second per step: the interrupt check and the progress bar's grain (a
    // paced run, --live at --speed 1, stops within a second of wall time).
    let step_ns = 1_000_000_000u64;
    let mut t = start_ns;
    let mut interrupted = false;
    let result = loop {
        if opts.interrupt.as_ref().is_some_and(Interrupt::is_set) {
            interrupted = true;
            break Ok(());
        }
        t = t.saturating_add(step_ns).min(end_ns);
        let mut sink = RecordAndScore {
            recorder: recorder.as_mut(),
            scorer: &mut scorer,
            tap: &mut *tap,
        };
        match lockstep.run_until(t, &mut sink) {
            Ok(more) => {
                bar.set_position((t - start_ns) / 1_000_000_000);
                if !more || t >= end_ns {
                    break Ok(());
                }
            }
            Err(e) => break Err(e),
        }
    };
    bar.finish();
    // Finalize the recording whatever happened: nothing recorded is lost.
    let stats = recorder.map(Recorder::finish).transpose();
    let path = opts.record.as_ref().map(|r| r.path.display().to_string());
    result.with_context(|| format!("recording {}", path.clone().unwrap_or_default()))?;
    let stats = stats.with_context(|| format!("finalizing {}", path.unwrap_or_default()))?;
    let mut summary = scorer.finish(s.duration_s);
    summary.bus_faults = lockstep.bus_fault_counts();
    if let Some(st) = &stats {
        summary.undecodable_frames = summary.undecodable_frames.max(st.undecodable());
    }
    summary.warnings = setup.warnings.clone();
    if interrupted {
        summary.interrupted = true;
        summary.reached_s = (t - start_ns) as f64 * 1e-9;
    }
    summary.verdicts = crate::verdict::check(&s.expect, &summary);
    Ok(SessionOutcome {
        summary,
        record: stats,
    })
}

/// A function handed every frame that crosses the bus, with its time on the bus's clock.
pub type FrameTap<'a> = &'a mut dyn FnMut(u64, &CanFrame);

/// `bench run` lockstep: `out_dir/session.mcap` and `out_dir/summary.json`.
pub fn run_lockstep_session(setup: &Setup, out_dir: &Path) -> anyhow::Result<Summary> {
    run_lockstep_session_with(setup, out_dir, None, None)
}

/// Files of a session directory that belong to one run (removed before a new run's files
/// are put in place). `report.html` is made from the other two by `bench report`.
pub const SESSION_FILES: [&str; 3] = ["session.mcap", "summary.json", "report.html"];

/// As [`run_lockstep_session`], stopping at `interrupt` (the recording is finalized and the
/// summary says `"interrupted": true`) and handing every frame to `tap` too (e.g. the live
/// view, [`crate::watch`]; the progress bar is left out then, the tap shows its own status).
/// The directory is held with a lock for the run (a second bench on it is refused); the
/// files are written as `session.mcap.partial` and `summary.json.partial` and renamed in
/// place at the end, after the previous run's files are removed: the directory never holds
/// the files of two runs. A crash leaves `session.mcap.partial`, readable up to its last
/// complete chunk.
pub fn run_lockstep_session_with(
    setup: &Setup,
    out_dir: &Path,
    interrupt: Option<Interrupt>,
    tap: Option<FrameTap<'_>>,
) -> anyhow::Result<Summary> {
    let dir = OutputDir::claim(out_dir, "--out")?;
    let mcap = dir.join("session.mcap");
    let summary_json = dir.join("summary.json");
    let opts = SessionOptions {
        record: Some(RecordTo {
            path: partial_path(&mcap),
            threads: RecordThreads::RecorderThread,
        }),
        progress: tap.is_none(),
        interrupt,
    };
    let out = match tap {
        Some(tap) => run_session_with(setup, &opts, tap)?,
        None => run_session(setup, &opts)?,
    };
    write_summary(&partial_path(&summary_json), &out.summary)?;
    dir.publish(
        &SESSION_FILES,
        &[
            (partial_path(&mcap), mcap),
            (partial_path(&summary_json), summary_json),
        ],
    )?;
    Ok(out.summary)
}

/// Write `summary.json` atomically (temp file + rename: never half-written).
pub fn write_summary(path: &Path, summary: &Summary) -> anyhow::Result<()> {
    let json = serde_json::to_string_pretty(summary).context("serialising the summary")?;
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, json + "\n").with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path)
        .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
    Ok(())
}
