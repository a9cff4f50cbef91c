//! `bench report`: one self-contained HTML file (inline SVG and CSS, no script, no network
//! fetch) per session or campaign, the figures a leak-diagnosis engineer looks at first.
//!
//! - A session (`DIR` with `session.mcap`, or a `.mcap` file): levels with the setpoint,
//!   pump command and inflow, the Kalman residual with its LRT and the CUSUM with their
//!   thresholds, the RLS estimate against theta0, the EKF leak area with its 95 % band
//!   against the ground truth, and a timeline of the stage flags and states with the fault
//!   onsets, all on one time axis, beside the detection table, the control figures and the
//!   verdicts of `DIR/summary.json` (or of the bench's scorer run over the frames). See
//!   [`session`].
//! - A campaign (`DIR` with `campaign.csv`): see [`campaign`].
//!
//! The frames are streamed once; every series is decimated on the fly into min/max
//! envelopes of at most [`MAX_BUCKETS`] buckets ([`envelope`]), so memory and file size are
//! bounded whatever the session's length. Which bus signal feeds which figure is one typed
//! mapping ([`roles`]).

pub mod campaign;
pub mod envelope;
pub mod html;
pub mod rig_campaign;
pub mod roles;
pub mod session;
pub mod svg;

use std::path::{Path, PathBuf};

use crate::recording::RecordError;

/// Buckets per series: about one per horizontal pixel of a chart.
pub const MAX_BUCKETS: usize = 1000;

/// Why a report could not be written.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// The input is not something a report can be made of (the message names the file).
    #[error("{0}")]
    Input(String),
    /// The recording could not be read.
    #[error(transparent)]
    Record(RecordError),
    /// Writing the report failed.
    #[error("writing {path}: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
}

impl ReportError {
    /// True for bad input (exit code 2), false for a runtime failure.
    pub fn is_input(&self) -> bool {
        match self {
            ReportError::Input(_) => true,
            ReportError::Record(RecordError::Read { source, .. }) => matches!(
                source.kind(),
                std::io::ErrorKind::NotFound | std::io::ErrorKind::PermissionDenied
            ),
            ReportError::Record(_) => true,
            ReportError::Write { .. } => false,
        }
    }
}

/// What `bench report` was pointed at.
#[derive(Clone, Debug, PartialEq)]
pub enum ReportInput {
    /// A recording, with the summary file to show beside it (if any).
    Session {
        mcap: PathBuf,
        summary: Option<PathBuf>,
    },
    /// A campaign directory.
    Campaign { dir: PathBuf },
    /// A random-rig campaign directory (`bench campaign --rigs N`).
    RigCampaign { dir: PathBuf },
}

impl ReportInput {
    /// Classify `path`: a campaign directory (`campaign.csv`), a session directory
    /// (`session.mcap`, with its `summary.json` if present), or a recording file.
    pub fn of(path: &Path) -> Result<ReportInput, ReportError> {
        let meta = std::fs::metadata(path)
            .map_err(|e| ReportError::Input(format!("{}: {e}", path.display())))?;
        if meta.is_dir() {
            if path.join("campaign.csv").is_file() {
                return Ok(ReportInput::Campaign {
                    dir: path.to_owned(),
                });
            }
            if path.join("rigs.csv").is_file() && path.join("rig-runs.csv").is_file() {
                return Ok(ReportInput::RigCampaign {
                    dir: path.to_owned(),
                });
            }
            let mcap = path.join("session.mcap");
            if mcap.is_file() {
                let summary = Some(path.join("summary.json")).filter(|p| p.is_file());
                return Ok(ReportInput::Session { mcap, summary });
            }
            return Err(ReportError::Input(format!(
                "{}: neither a session directory (no session.mcap) nor a campaign directory (no campaign.csv, no rigs.csv and rig-runs.csv)",
                path.display()
            )));
        }
        Ok(ReportInput::Session {
            mcap: path.to_owned(),
            summary: None,
        })
    }

    /// Where the report goes by default: `DIR/report.html` for a session directory,
    /// `FILE.html` beside a recording, `DIR/campaign.html` for a campaign.
    pub fn default_out(&self, given: &Path) -> PathBuf {
        match self {
            ReportInput::Campaign { dir } => dir.join("campaign.html"),
            ReportInput::RigCampaign { dir } => dir.join("rig-campaign.html"),
            ReportInput::Session { mcap, .. } if given.is_dir() => {
                mcap.parent().unwrap_or(Path::new(".")).join("report.html")
            }
            ReportInput::Session { mcap, .. } => mcap.with_extension("html"),
        }
    }
}

/// Options of `bench report`.
#[derive(Clone, Debug)]
pub struct ReportOptions {
    /// A session directory, a recording, or a campaign directory.
    pub input: PathBuf,
    /// Output file (default: see [`ReportInput::default_out`]).
    pub out: Option<PathBuf>,
    /// For a session: show this summary (e.g. a replay's) instead of the directory's.
    pub summary: Option<PathBuf>,
}

/// What was written.
#[derive(Clone, Debug)]
pub struct Written {
    pub path: PathBuf,
    pub bytes: usize,
    /// `session` or `campaign`.
    pub kind: &'static str,
    /// Frames read (session) or runs (campaign).
    pub items: u64,
    /// The recording was cut short (the report shows the frames before the cut).
    pub truncated: Option<String>,
}

/// `bench report`: write the HTML report of a session or a campaign.
pub fn write_report(opts: &ReportOptions) -> Result<Written, ReportError> {
    let input = ReportInput::of(&opts.input)?;
    let out = opts
        .out
        .clone()
        .unwrap_or_else(|| input.default_out(&opts.input));
    let (html, kind, items, truncated) = match &input {
        ReportInput::Campaign { dir } => {
            if opts.summary.is_some() {
                return Err(ReportError::Input(format!(
                    "{}: --summary applies to a session, not to a campaign",
                    dir.display()
                )));
            }
            let csv_path = dir.join("campaign.csv");
            let read = |p: &Path| {
                std::fs::read_to_string(p)
                    .map_err(|e| ReportError::Input(format!("{}: cannot read: {e}", p.display())))
            };
            let csv_text = read(&csv_path)?;
            let jsonl_path = dir.join("runs.jsonl");
            let jsonl = if jsonl_path.is_file() {
                Some(read(&jsonl_path)?)
            } else {
                None
            };
            let jsonl_origin = jsonl_path.display().to_string();
            let page = campaign::campaign_html(
                &csv_text,
                &csv_path.display().to_string(),
                jsonl.as_deref().map(|t| (t, jsonl_origin.as_str())),
            )?;
            (page.html, "campaign", page.runs as u64, None)
        }
        ReportInput::RigCampaign { dir } => {
            if opts.summary.is_some() {
                return Err(ReportError::Input(format!(
                    "{}: --summary applies to a session, not to a campaign",
                    dir.display()
                )));
            }
            let (html, rigs) = rig_campaign::rig_campaign_page(dir)?;
            (html, "rig campaign", rigs as u64, None)
        }
        ReportInput::Session { mcap, summary } => {
            let src = match opts.summary.clone().or_else(|| summary.clone()) {
                Some(p) => session::SummarySource::File(p),
                None => session::SummarySource::Frames,
            };
            let r = session::session_report(mcap, &src, None)?;
            (r.html, "session", r.frames, r.truncated)
        }
    };
    html::write_atomic(&out, &html).map_err(|source| ReportError::Write {
        path: out.clone(),
        source,
    })?;
    Ok(Written {
        path: out,
        bytes: html.len(),
        kind,
        items,
        truncated,
    })
}
