//! What a recording says about itself: its rig, its scenario and its calibration.
//!
//! A session recording is self-contained: the `rig` metadata record holds the rig profile
//! verbatim and names its DBC, which is attached; the `scenario` record holds the scenario
//! file verbatim and the calibration the diag node used. [`rig_of`] and [`setup_of`] rebuild
//! them from the file, so `bench replay`, `bench calibrate` and `bench report` need no other
//! file. The command line overrides each: `--rig`, `--scenario`, `--calibration`. A recording
//! of a live bus made without a profile (`bench record` on the bundled bus) runs on the
//! bundled profile.

use std::path::{Path, PathBuf};

use diag_node::diagnosis::Calibration;
use tankbench_rig::setup::{CalibrationSource, load_calibration};
use tankbench_rig::{InputError, RigProfile, Scenario, Setup, SourceFile};

use crate::recording::SessionReader;

/// The rig profile of a recording: `rig_override`, else the one it carries, else the bundled.
pub fn rig_of(
    reader: &SessionReader,
    rig_override: Option<&Path>,
) -> Result<RigProfile, InputError> {
    if let Some(p) = rig_override {
        return RigProfile::load(p);
    }
    let origin = format!("{} (rig metadata)", reader.path().display());
    let Some(meta) = reader.metadata_record("rig") else {
        return Ok(RigProfile::bundled());
    };
    let (Some(toml), Some(dbc_name)) = (meta.get("toml"), meta.get("dbc_name")) else {
        return Err(InputError::file(
            reader.path(),
            "the rig metadata record lacks its toml or dbc_name: pass --rig",
        ));
    };
    let Some(att) = reader.attachments().iter().find(|a| &a.name == dbc_name) else {
        return Err(InputError::file(
            reader.path(),
            &format!("the rig's DBC {dbc_name} is not attached: pass --rig"),
        ));
    };
    let dbc_text = String::from_utf8_lossy(&att.data);
    RigProfile::from_recorded(&origin, toml, dbc_name, &dbc_text)
}

/// What to take from the command line instead of the recording.
#[derive(Clone, Debug, Default)]
pub struct RecordedOverrides {
    pub scenario: Option<PathBuf>,
    pub rig: Option<PathBuf>,
    pub calibration: Option<PathBuf>,
}

/// How the diag node of the rebuilt setup runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Diagnosis {
    /// With the calibration (given, recorded, or the bundled one).
    On,
    /// Control only, no calibration (a calibration of the recording is what is being made).
    Off,
}

/// The scenario of a recording on its rig, with the calibration the diag node used. `None`
/// when the recording carries no scenario and none is given (a live bus recorded by
/// `bench record`).
pub fn setup_of(
    reader: &SessionReader,
    o: &RecordedOverrides,
    diagnosis: Diagnosis,
) -> Result<Option<Setup>, InputError> {
    let rig = rig_of(reader, o.rig.as_deref())?;
    let recorded = reader.metadata_record("scenario");
    let (scenario, rig, source) = match (&o.scenario, recorded.and_then(|m| m.get("toml"))) {
        (Some(p), _) => {
            let source = SourceFile::read(p)?;
            let (s, r) = Scenario::on_loaded_rig(&source, rig)?;
            (s, r, source)
        }
        (None, Some(text)) => {
            let source = SourceFile {
                path: PathBuf::from(format!("{} (scenario metadata)", reader.path().display())),
                text: text.clone(),
            };
            let (s, r) = Scenario::on_loaded_rig(&source, rig)?;
            (s, r, source)
        }
        (None, None) => return Ok(None),
    };
    if diagnosis == Diagnosis::Off {
        return Setup::control_only(scenario, source, rig).map(Some);
    }
    let cal = match (
        &o.calibration,
        recorded.and_then(|m| m.get("calibration_toml")),
    ) {
        (Some(p), _) => {
            let (c, s) = load_calibration(p)?;
            (c, CalibrationSource::File(s))
        }
        (None, Some(text)) => {
            let origin = format!("{} (recorded calibration)", reader.path().display());
            let src = SourceFile {
                path: PathBuf::from(&origin),
                text: text.clone(),
            };
            let c = Calibration::from_toml(text, &origin)
                .map_err(|e| src.invalid("calibration", e.to_string()))?;
            (c, CalibrationSource::File(src))
        }
        (None, None) => (Calibration::bundled(), CalibrationSource::Bundled),
    };
    Setup::with_calibration(scenario, source, rig, cal).map(Some)
}
