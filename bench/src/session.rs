//! A bench session: a lockstep run of a scenario, recorded to `DIR/session.mcap` and scored to
//! `DIR/summary.json`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use diag_node::control::ControllerKind;
use diag_node::diagnosis::Calibration;
use tankbench_dbc::CanFrame;

use crate::lockstep::{FrameSink, Lockstep, Sender};
use crate::recording::{RecordError, RecorderOptions, RecordingMode, SessionRecorder};
use crate::scenario::{LoadedScenario, Scenario};
use crate::score::{Scorer, Summary, TruthFault};

/// Errors of a session that are the user's input (exit code 2).
#[derive(Debug, thiserror::Error)]
pub enum InputError {
    #[error(transparent)]
    Scenario(#[from] crate::scenario::ScenarioError),
    /// (Causes are part of the messages, not `source`s: printing the chain would repeat them.)
    #[error("{}", calibration_message(path, cause))]
    Calibration {
        path: PathBuf,
        cause: diag_node::diagnosis::CalibrationError,
    },
    #[error("{path}: cannot read: {cause}")]
    Read {
        path: PathBuf,
        cause: std::io::Error,
    },
    #[error("{0}")]
    Other(String),
}

/// A parse error already names the file; a validation error gets it prefixed.
fn calibration_message(path: &Path, cause: &diag_node::diagnosis::CalibrationError) -> String {
    match cause {
        diag_node::diagnosis::CalibrationError::Parse { .. } => cause.to_string(),
        _ => format!("{}: {cause}", path.display()),
    }
}

/// Load the calibration a scenario asks for: an explicit path wins, then the scenario's
/// `[diagnosis] calibration` (relative to the scenario file), then the bundled default.
pub fn load_calibration(
    explicit: Option<&Path>,
    scenario: Option<&LoadedScenario>,
) -> Result<Calibration, InputError> {
    let path = explicit.map(Path::to_path_buf).or_else(|| {
        let ls = scenario?;
        let p = ls.scenario.diagnosis.calibration.as_ref()?;
        Some(if p.is_absolute() {
            p.clone()
        } else {
            ls.path.parent().unwrap_or(Path::new(".")).join(p)
        })
    });
    match path {
        None => Ok(Calibration::bundled()),
        Some(path) => {
            let text = std::fs::read_to_string(&path).map_err(|cause| InputError::Read {
                path: path.clone(),
                cause,
            })?;
            Calibration::from_toml(&text, &path.display().to_string())
                .map_err(|cause| InputError::Calibration { path, cause })
        }
    }
}

/// The ground truth of a scenario.
pub fn truth_faults(s: &Scenario) -> Vec<TruthFault> {
    s.faults
        .iter()
        .map(|f| TruthFault {
            kind: f.kind.name().to_string(),
            onset_s: f.at_s,
            magnitude: f.magnitude(),
            ramp_s: f.ramp_s,
            until_s: f.until_s,
        })
        .collect()
}

/// A scorer for a scenario.
pub fn scorer_for(s: &Scenario, mode: &str) -> Scorer {
    Scorer::new(
        &s.name,
        mode,
        truth_faults(s),
        s.controller.setpoint_cm,
        s.controller.kind == ControllerKind::Onoff,
    )
}

/// The metadata records of a session: the scenario (its file verbatim), the calibration the
/// diag node used (so `bench replay` reproduces the run without being told), and the pace.
pub fn session_metadata(
    ls: &LoadedScenario,
    cal: &Calibration,
    speed: Option<f64>,
) -> Vec<(String, BTreeMap<String, String>)> {
    let mut m = BTreeMap::new();
    m.insert("name".to_string(), ls.scenario.name.clone());
    m.insert("path".to_string(), ls.path.display().to_string());
    m.insert("toml".to_string(), ls.text.clone());
    m.insert("seed".to_string(), ls.scenario.seed.to_string());
    m.insert("duration_s".to_string(), ls.scenario.duration_s.to_string());
    m.insert(
        "controller".to_string(),
        ls.scenario.controller.kind.as_str().to_string(),
    );
    m.insert("calibration_toml".to_string(), cal.to_toml());
    if let Some(speed) = speed {
        m.insert("speed".to_string(), speed.to_string());
    }
    vec![("scenario".to_string(), m)]
}

/// Recorder + scorer as one sink.
pub struct RecordAndScore<'a> {
    pub recorder: Option<&'a mut SessionRecorder>,
    pub scorer: &'a mut Scorer,
}

impl FrameSink for RecordAndScore<'_> {
    type Error = RecordError;
    #[inline]
    fn on_frame(&mut self, t_ns: u64, frame: &CanFrame, sender: Sender) -> Result<(), RecordError> {
        if let Some(r) = self.recorder.as_deref_mut() {
            r.record(t_ns, frame)?;
        }
        let _ = self.scorer.on_frame(t_ns, frame, sender);
        Ok(())
    }
}

/// Options of a lockstep session.
pub struct LockstepOptions<'a> {
    pub out_dir: &'a Path,
    pub calibration: Calibration,
    pub progress: bool,
}

/// Run a scenario lockstep, write `session.mcap` and `summary.json` into `out_dir`.
pub fn run_lockstep_session(
    ls: &LoadedScenario,
    opts: LockstepOptions<'_>,
) -> anyhow::Result<Summary> {
    use anyhow::Context;
    let s = &ls.scenario;
    let metadata = session_metadata(ls, &opts.calibration, None);
    let mut lockstep = Lockstep::new(s, opts.calibration).context("building the lockstep run")?;
    std::fs::create_dir_all(opts.out_dir)
        .with_context(|| format!("creating {}", opts.out_dir.display()))?;
    let mcap_path = opts.out_dir.join("session.mcap");
    let mut rec_opts = RecorderOptions::new(RecordingMode::Lockstep, "lockstep");
    rec_opts.metadata = metadata;
    let mut recorder = SessionRecorder::create(&mcap_path, rec_opts)?;
    let mut scorer = scorer_for(s, "lockstep");
    let end_ns = (s.duration_s * 1e9).round() as u64;
    let bar = if opts.progress && s.duration_s >= 3600.0 {
        let b = indicatif::ProgressBar::new(end_ns / 1_000_000_000);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{spinner} {msg} [{bar:40}] {pos}/{len} simulated s ({eta})",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        b.set_message(s.name.clone());
        Some(b)
    } else {
        None
    };
    let step_ns = 60_000_000_000u64;
    let mut t = 0u64;
    let result = loop {
        t = (t + step_ns).min(end_ns);
        let mut sink = RecordAndScore {
            recorder: Some(&mut recorder),
            scorer: &mut scorer,
        };
        match lockstep.run_until(t, &mut sink) {
            Ok(more) => {
                if let Some(b) = &bar {
                    b.set_position(t / 1_000_000_000);
                }
                if !more || t >= end_ns {
                    break Ok(());
                }
            }
            Err(e) => break Err(e),
        }
    };
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    // Finalize the recording whatever happened: nothing recorded is lost.
    let stats = recorder.finish();
    result.with_context(|| format!("recording {}", mcap_path.display()))?;
    let stats = stats.with_context(|| format!("finalizing {}", mcap_path.display()))?;
    let mut summary = scorer.finish(s.duration_s);
    summary.undecodable_frames = summary.undecodable_frames.max(stats.undecodable());
    write_summary(&opts.out_dir.join("summary.json"), &summary)?;
    Ok(summary)
}

/// Write `summary.json` atomically (temp file + rename: never half-written).
pub fn write_summary(path: &Path, summary: &Summary) -> anyhow::Result<()> {
    use anyhow::Context;
    let json = serde_json::to_string_pretty(summary).context("serialising the summary")?;
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, json + "\n").with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path)
        .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
    Ok(())
}
