//! Diag-node configuration: the controller, the timers, and the signal bindings by name.
//!
//! The node never hard-codes a CAN ID: it reads and writes the signals named here, looked
//! up in a DBC (the bundled `dbc/tank.dbc` by default). A rig with its own DBC and IDs is
//! attached by a config file such as:
//!
//! ```toml
//! dbc = "rig.dbc"
//! [controller]
//! kind = "pi"
//! setpoint_cm = 25
//! [bindings.h1_cm]
//! message = "TankLevel"
//! signal = "Level1_mm"
//! scale = 0.1            # mm -> cm
//! [bindings.qi_cm3s]
//! message = "FlowMeter"
//! signal = "Flow_lpm"
//! scale = 16.6667        # l/min -> cm^3/s
//! [bindings.pump_cmd_pct]
//! message = "PumpDrive"
//! signal = "Speed_pct"
//! ```

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tankbench_dbc::generic::{Database, SignalBinding};

use crate::control::ControllerConfig;

/// A signal named by message and signal, with a linear conversion to the bench's unit:
/// `bench_value = scale * dbc_value + offset` (and the inverse on output).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SignalRef {
    pub message: String,
    pub signal: String,
    #[serde(default = "one")]
    pub scale: f64,
    #[serde(default)]
    pub offset: f64,
}

fn one() -> f64 {
    1.0
}

impl SignalRef {
    /// A binding without conversion.
    pub fn new(message: &str, signal: &str) -> Self {
        SignalRef {
            message: message.into(),
            signal: signal.into(),
            scale: 1.0,
            offset: 0.0,
        }
    }
}

/// Which signals the node reads and writes. Without a `[bindings]` table: the bundled DBC's
/// signals ([`Bindings::default`]). A `[bindings]` table replaces them all: `h1_cm` and
/// `pump_cmd_pct` are required, every other role is absent unless given (a rig's DBC rarely
/// has a CtrlMode or sequence counter).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Bindings {
    /// Level of tank 1, cm (required: the controlled variable). Its message paces the loop.
    pub h1_cm: SignalRef,
    /// Level of tank 2, cm (optional).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub h2_cm: Option<SignalRef>,
    /// Inflow (pump discharge), cm^3/s (optional, but the diagnosis needs it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub qi_cm3s: Option<SignalRef>,
    /// The pump command the node sends, %.
    pub pump_cmd_pct: SignalRef,
    /// Optional extra signals of the pump command message.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ctrl_mode: Option<SignalRef>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub interlock: Option<SignalRef>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sensor_timeout: Option<SignalRef>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cmd_seq: Option<SignalRef>,
}

impl Default for Bindings {
    fn default() -> Self {
        Bindings {
            h1_cm: SignalRef::new("PlantLevels", "H1_cm"),
            h2_cm: Some(SignalRef::new("PlantLevels", "H2_cm")),
            qi_cm3s: Some(SignalRef::new("PlantInflow", "Qi_cm3s")),
            pump_cmd_pct: SignalRef::new("PumpCmd", "PumpCmd_pct"),
            ctrl_mode: Some(SignalRef::new("PumpCmd", "CtrlMode")),
            interlock: Some(SignalRef::new("PumpCmd", "Interlock")),
            sensor_timeout: Some(SignalRef::new("PumpCmd", "SensorTimeout")),
            cmd_seq: Some(SignalRef::new("PumpCmd", "CmdSeq")),
        }
    }
}

/// Everything the diag node needs to run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DiagNodeConfig {
    /// The DBC the bindings refer to; `None` = the bundled `dbc/tank.dbc`.
    #[serde(default)]
    pub dbc: Option<PathBuf>,
    /// The level controller.
    pub controller: ControllerConfig,
    /// Nominal sensor period, ms (the controller's and the diagnosis's sample time).
    #[serde(default = "d_period")]
    pub period_ms: u32,
    /// A sensor frame missing for this long raises the sensor-timeout fault, ms.
    #[serde(default = "d_timeout")]
    pub sensor_timeout_ms: u32,
    /// Overfill interlock level for H1, cm.
    #[serde(default = "d_interlock")]
    pub interlock_cm: f64,
    /// Interlock release band, cm.
    #[serde(default = "d_interlock_hyst")]
    pub interlock_hysteresis_cm: f64,
    /// Publish DiagStatus every this many ms.
    #[serde(default = "d_status")]
    pub status_period_ms: u32,
    /// Publish DiagEstimate, DiagCounters and DiagHeartbeat every this many ms.
    #[serde(default = "d_slow")]
    pub slow_period_ms: u32,
    /// Publish the bundled status messages (DiagStatus, DiagEstimate, DiagCounters,
    /// DiagHeartbeat). Turn off on a rig whose IDs collide with them.
    #[serde(default = "d_true")]
    pub publish_status: bool,
    /// Signal bindings.
    #[serde(default)]
    pub bindings: Bindings,
    /// Calibration file (from `bench calibrate`); `None` = the bundled default calibration.
    #[serde(default)]
    pub calibration: Option<PathBuf>,
    /// The rig's tank configuration, checked against the calibration's at start (a mismatch
    /// refuses the diagnosis); `None` = not checked.
    #[serde(default)]
    pub tank_config: Option<TankConfig>,
}

/// The rig's tank configuration as the node is told it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TankConfig {
    TwoTank,
    SingleTank,
}

fn d_period() -> u32 {
    100
}
fn d_timeout() -> u32 {
    500
}
fn d_interlock() -> f64 {
    55.0
}
fn d_interlock_hyst() -> f64 {
    2.0
}
fn d_status() -> u32 {
    100
}
fn d_slow() -> u32 {
    1000
}
fn d_true() -> bool {
    true
}

impl DiagNodeConfig {
    /// A config with every default and the given controller.
    pub fn new(controller: ControllerConfig) -> Self {
        DiagNodeConfig {
            dbc: None,
            controller,
            period_ms: d_period(),
            sensor_timeout_ms: d_timeout(),
            interlock_cm: d_interlock(),
            interlock_hysteresis_cm: d_interlock_hyst(),
            status_period_ms: d_status(),
            slow_period_ms: d_slow(),
            publish_status: true,
            bindings: Bindings::default(),
            calibration: None,
            tank_config: None,
        }
    }

    /// Parse a TOML config; errors name the file, line and key.
    pub fn from_toml(text: &str, origin: &Path) -> Result<Self, ConfigError> {
        toml::from_str(text).map_err(|e| ConfigError::parse(origin, text, &e))
    }

    /// Validate the timers.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |field: &'static str, reason: String| Err(ConfigError::Invalid { field, reason });
        if self.period_ms == 0 {
            return bad("period_ms", "must be > 0".into());
        }
        if self.sensor_timeout_ms < self.period_ms {
            return bad(
                "sensor_timeout_ms",
                format!(
                    "must be at least period_ms ({}), got {}",
                    self.period_ms, self.sensor_timeout_ms
                ),
            );
        }
        if self.status_period_ms == 0 || self.slow_period_ms == 0 {
            return bad("status_period_ms", "status periods must be > 0".into());
        }
        if self.interlock_cm.is_nan() || self.interlock_cm <= 0.0 {
            return bad(
                "interlock_cm",
                format!("must be > 0, got {}", self.interlock_cm),
            );
        }
        Ok(())
    }
}

/// Errors of the configuration and of binding it to a DBC.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{path}: line {line}, column {column}: {message}")]
    Parse {
        path: PathBuf,
        line: usize,
        column: usize,
        message: String,
    },
    #[error("config field {field}: {reason}")]
    Invalid { field: &'static str, reason: String },
    #[error("binding {role}: {source}")]
    Binding {
        role: &'static str,
        #[source]
        source: tankbench_dbc::generic::DbcError,
    },
    #[error("binding {role}: {reason}")]
    BindingShape { role: &'static str, reason: String },
    #[error(transparent)]
    Dbc(#[from] tankbench_dbc::generic::DbcError),
    #[error("controller: {0}")]
    Controller(#[from] crate::control::ControllerConfigError),
    #[error("calibration: {0}")]
    Calibration(String),
}

impl ConfigError {
    /// Turn a toml error into one that names the file, line and column.
    pub fn parse(path: &Path, text: &str, e: &toml::de::Error) -> Self {
        let (line, column) = e.span().map(|s| line_col(text, s.start)).unwrap_or((0, 0));
        ConfigError::Parse {
            path: path.to_path_buf(),
            line,
            column,
            message: e.message().to_string(),
        }
    }
}

/// 1-based line and column of a byte offset.
pub fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let offset = offset.min(text.len());
    let before = &text[..offset];
    let line = before.matches('\n').count() + 1;
    let column = before.rfind('\n').map(|i| offset - i).unwrap_or(offset + 1);
    (line, column)
}

/// A binding resolved against a DBC, with its unit conversion.
#[derive(Clone, Debug)]
pub struct Bound {
    pub binding: SignalBinding,
    pub scale: f64,
    pub offset: f64,
}

impl Bound {
    fn resolve(db: &Database, role: &'static str, r: &SignalRef) -> Result<Bound, ConfigError> {
        if !(r.scale.is_finite() && r.scale != 0.0 && r.offset.is_finite()) {
            return Err(ConfigError::BindingShape {
                role,
                reason: format!(
                    "scale must be finite and non-zero, offset finite (got {}, {})",
                    r.scale, r.offset
                ),
            });
        }
        let binding = db
            .signal(&r.message, &r.signal)
            .map_err(|source| ConfigError::Binding { role, source })?;
        Ok(Bound {
            binding,
            scale: r.scale,
            offset: r.offset,
        })
    }

    /// Physical value in the bench's unit, if the frame carries this signal.
    #[inline]
    pub fn read(
        &self,
        frame: &tankbench_dbc::CanFrame,
    ) -> Option<Result<f64, tankbench_dbc::generic::DecodeError>> {
        if !self.binding.matches(frame) {
            return None;
        }
        Some(
            self.binding
                .decode(frame)
                .map(|v| self.scale * v + self.offset),
        )
    }

    /// Write a value given in the bench's unit.
    #[inline]
    pub fn write(&self, value: f64, data: &mut [u8; 8]) {
        self.binding
            .encode_into((value - self.offset) / self.scale, data);
    }
}

/// All bindings resolved against one DBC.
#[derive(Clone, Debug)]
pub struct ResolvedBindings {
    pub h1_cm: Bound,
    pub h2_cm: Option<Bound>,
    pub qi_cm3s: Option<Bound>,
    pub pump_cmd_pct: Bound,
    pub ctrl_mode: Option<Bound>,
    pub interlock: Option<Bound>,
    pub sensor_timeout: Option<Bound>,
    pub cmd_seq: Option<Bound>,
}

impl ResolvedBindings {
    /// Resolve every binding; the pump command's extra signals must live in the pump
    /// command's message.
    pub fn resolve(db: &Database, b: &Bindings) -> Result<Self, ConfigError> {
        let opt =
            |role: &'static str, r: &Option<SignalRef>| -> Result<Option<Bound>, ConfigError> {
                r.as_ref().map(|r| Bound::resolve(db, role, r)).transpose()
            };
        let pump = Bound::resolve(db, "pump_cmd_pct", &b.pump_cmd_pct)?;
        let same_msg =
            |role: &'static str, x: Option<Bound>| -> Result<Option<Bound>, ConfigError> {
                if let Some(x) = &x
                    && (x.binding.id() != pump.binding.id()
                        || x.binding.extended() != pump.binding.extended())
                {
                    return Err(ConfigError::BindingShape {
                        role,
                        reason: format!(
                            "must be a signal of the pump command's message {}",
                            b.pump_cmd_pct.message
                        ),
                    });
                }
                Ok(x)
            };
        Ok(ResolvedBindings {
            h1_cm: Bound::resolve(db, "h1_cm", &b.h1_cm)?,
            h2_cm: opt("h2_cm", &b.h2_cm)?,
            qi_cm3s: opt("qi_cm3s", &b.qi_cm3s)?,
            ctrl_mode: same_msg("ctrl_mode", opt("ctrl_mode", &b.ctrl_mode)?)?,
            interlock: same_msg("interlock", opt("interlock", &b.interlock)?)?,
            sensor_timeout: same_msg("sensor_timeout", opt("sensor_timeout", &b.sensor_timeout)?)?,
            cmd_seq: same_msg("cmd_seq", opt("cmd_seq", &b.cmd_seq)?)?,
            pump_cmd_pct: pump,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::DiagNode;
    use crate::diagnosis::Calibration;
    use tankbench_dbc::{CanFrame, Node};

    const RIG_DBC: &str = r#"VERSION ""
NS_ :
BS_:
BU_: Rig Ctrl
BO_ 1280 TankLevel: 4 Rig
 SG_ Level1_mm : 0|16@1+ (0.1,0) [0|6553.5] "mm" Ctrl
 SG_ Level2_mm : 16|16@1+ (0.1,0) [0|6553.5] "mm" Ctrl
BO_ 1281 FlowMeter: 2 Rig
 SG_ Flow_lpm : 0|16@1+ (0.001,0) [0|65.535] "l/min" Ctrl
BO_ 1536 PumpDrive: 2 Ctrl
 SG_ Speed_pct : 0|16@1+ (0.01,0) [0|100] "%" Rig
"#;

    const RIG_CONFIG: &str = r#"
dbc = "rig.dbc"
[controller]
kind = "pi"
setpoint_cm = 30
[bindings.h1_cm]
message = "TankLevel"
signal = "Level1_mm"
scale = 0.1
[bindings.h2_cm]
message = "TankLevel"
signal = "Level2_mm"
scale = 0.1
[bindings.qi_cm3s]
message = "FlowMeter"
signal = "Flow_lpm"
scale = 16.666666666666668
[bindings.pump_cmd_pct]
message = "PumpDrive"
signal = "Speed_pct"
"#;

    #[test]
    fn a_rig_with_its_own_dbc_and_ids_is_attached_by_configuration_alone() {
        let cfg = DiagNodeConfig::from_toml(RIG_CONFIG, Path::new("rig.toml")).unwrap();
        assert!(
            cfg.bindings.ctrl_mode.is_none(),
            "roles not given are absent"
        );
        let db = Database::parse(RIG_DBC, "rig.dbc").unwrap();
        let mut node = DiagNode::new(cfg, db, Calibration::bundled(), 0).unwrap();
        // Level 250 mm = 25 cm (below the 30 cm setpoint): the PI controller must pump.
        let level = CanFrame::new(0x500, &[0xC4, 0x09, 0xE2, 0x04]); // 2500, 1250 (x0.1 mm)
        let mut tx = Vec::new();
        node.on_frame(1_000_000, &level, &mut tx);
        let cmd = tx
            .iter()
            .find(|f| f.id == 0x600)
            .expect("a PumpDrive frame with the rig's ID");
        assert_eq!(cmd.dlc, 2);
        let speed = u16::from_le_bytes([cmd.data[0], cmd.data[1]]) as f64 * 0.01;
        assert!(speed > 40.0, "PI on a 5 cm error commands {speed} %");
        assert_eq!(node.counters().unknown_id_frames, 0);
        // A frame of the bundled DBC is unknown on this rig: counted, not decoded.
        node.on_frame(2_000_000, &CanFrame::new(0x100, &[0; 8]), &mut tx);
        assert_eq!(node.counters().unknown_id_frames, 1);
    }

    #[test]
    fn a_bindings_table_without_the_required_roles_is_an_error_naming_the_key() {
        let text = "[controller]\nkind = \"pi\"\nsetpoint_cm = 30\n[bindings.h2_cm]\nmessage = \"A\"\nsignal = \"B\"\n";
        let e = DiagNodeConfig::from_toml(text, Path::new("c.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("c.toml") && e.contains("h1_cm"), "{e}");
    }
}
