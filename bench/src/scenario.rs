//! Scenario files (TOML): what a bench run simulates.
//!
//! ```toml
//! name = "pi-leak"
//! duration_s = 1800
//! seed = 7
//!
//! [plant]                 # every parameter optional (plant_emulator::model::PlantParams)
//! config = "two-tank"     # or "single-tank" (link valve closed, paper Section VI)
//!
//! [sensors]               # plant_emulator::sensors::SensorParams
//! period_ms = 100
//! level_noise_cm = 0.05
//! flow_noise_cm3s = 0.3
//!
//! [controller]            # diag_node::control::ControllerConfig
//! kind = "pi"             # onoff | p | pi | pid
//! setpoint_cm = 30
//!
//! [[fault]]               # plant_emulator::faults::FaultSpec, any number
//! kind = "leak"           # leak | pump | level_gain | level_bias | flow_bias
//! at_s = 900
//! area_cm2 = 0.02
//! ramp_s = 0
//! ```
//!
//! Optional tables: `[emulator]` (watchdog_ms, slow_period_ms) and `[node]` (the diag node's
//! timers and interlock: sensor_timeout_ms, interlock_cm, interlock_hysteresis_cm,
//! status_period_ms, slow_period_ms) and `[diagnosis]` (calibration = "CAL.toml").
//! Unknown keys anywhere are errors, reported with the file, line and column.

use std::path::{Path, PathBuf};

use diag_node::config::line_col;
use diag_node::control::ControllerConfig;
use plant_emulator::faults::{FaultSchedule, FaultSpec};
use plant_emulator::model::PlantParams;
use plant_emulator::node::EmulatorConfig;
use plant_emulator::sensors::SensorParams;
use serde::{Deserialize, Serialize};

/// The diag node's settings a scenario may override.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NodeSettings {
    pub sensor_timeout_ms: u32,
    pub interlock_cm: f64,
    pub interlock_hysteresis_cm: f64,
    pub status_period_ms: u32,
    pub slow_period_ms: u32,
}

impl Default for NodeSettings {
    fn default() -> Self {
        NodeSettings {
            sensor_timeout_ms: 500,
            interlock_cm: 55.0,
            interlock_hysteresis_cm: 2.0,
            status_period_ms: 100,
            slow_period_ms: 1000,
        }
    }
}

/// Diagnosis settings of a scenario.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DiagnosisSettings {
    /// Calibration file; relative paths are relative to the scenario file. Default: the
    /// bundled calibration of the default rig.
    pub calibration: Option<PathBuf>,
}

/// A scenario.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    pub name: String,
    pub duration_s: f64,
    #[serde(default)]
    pub seed: u64,
    #[serde(default)]
    pub plant: PlantParams,
    #[serde(default)]
    pub sensors: SensorParams,
    pub controller: ControllerConfig,
    #[serde(default)]
    pub emulator: EmulatorConfig,
    #[serde(default)]
    pub node: NodeSettings,
    #[serde(default)]
    pub diagnosis: DiagnosisSettings,
    #[serde(default, rename = "fault")]
    pub faults: Vec<FaultSpec>,
}

/// Why a scenario was refused. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    /// (The io error is part of the message, not a `source`: printing the chain would repeat it.)
    #[error("{path}: {cause}")]
    Read {
        path: PathBuf,
        cause: std::io::Error,
    },
    #[error("{path}: line {line}, column {column}: {message}")]
    Parse {
        path: PathBuf,
        line: usize,
        column: usize,
        message: String,
    },
    #[error("{path}: {field}: {reason}")]
    Invalid {
        path: PathBuf,
        field: String,
        reason: String,
    },
}

/// A scenario with where it came from.
#[derive(Clone, Debug)]
pub struct LoadedScenario {
    pub scenario: Scenario,
    /// The file text, recorded verbatim in the MCAP metadata.
    pub text: String,
    pub path: PathBuf,
}

impl Scenario {
    /// Read, parse and validate a scenario file.
    pub fn load(path: &Path) -> Result<LoadedScenario, ScenarioError> {
        let text = std::fs::read_to_string(path).map_err(|cause| ScenarioError::Read {
            path: path.into(),
            cause,
        })?;
        let scenario = Scenario::parse(&text, path)?;
        Ok(LoadedScenario {
            scenario,
            text,
            path: path.into(),
        })
    }

    /// Parse and validate scenario text; `path` is only used in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Scenario, ScenarioError> {
        let s: Scenario = toml::from_str(text).map_err(|e| {
            let (line, column) = e
                .span()
                .map(|sp| line_col(text, sp.start))
                .unwrap_or((0, 0));
            ScenarioError::Parse {
                path: path.into(),
                line,
                column,
                message: e.message().trim().to_string(),
            }
        })?;
        s.validate(path)?;
        Ok(s)
    }

    fn validate(&self, path: &Path) -> Result<(), ScenarioError> {
        let invalid = |field: &str, reason: String| ScenarioError::Invalid {
            path: path.into(),
            field: field.into(),
            reason,
        };
        if self.name.trim().is_empty() {
            return Err(invalid("name", "must not be empty".into()));
        }
        if !(self.duration_s.is_finite()
            && self.duration_s > 0.0
            && self.duration_s <= 30.0 * 86400.0)
        {
            return Err(invalid(
                "duration_s",
                format!("must be in (0, 30 days], got {}", self.duration_s),
            ));
        }
        self.plant
            .validate()
            .map_err(|e| invalid("plant", e.to_string()))?;
        self.sensors
            .validate()
            .map_err(|e| invalid("sensors", e.to_string()))?;
        self.controller
            .resolve(0.0)
            .map_err(|e| invalid("controller", e.to_string()))?;
        for (i, f) in self.faults.iter().enumerate() {
            f.validate_at(&format!("fault[{i}]"))
                .map_err(|e| invalid(&format!("fault[{i}]"), e.to_string()))?;
            if f.at_s > self.duration_s {
                return Err(invalid(
                    &format!("fault[{i}].at_s"),
                    format!(
                        "{} is after the end of the run ({} s)",
                        f.at_s, self.duration_s
                    ),
                ));
            }
        }
        if self.node.sensor_timeout_ms < self.sensors.period_ms {
            return Err(invalid(
                "node.sensor_timeout_ms",
                format!(
                    "must be at least sensors.period_ms ({})",
                    self.sensors.period_ms
                ),
            ));
        }
        if self.emulator.watchdog_ms < self.sensors.period_ms {
            return Err(invalid(
                "emulator.watchdog_ms",
                format!(
                    "must be at least sensors.period_ms ({})",
                    self.sensors.period_ms
                ),
            ));
        }
        Ok(())
    }

    /// The fault schedule for the emulator.
    pub fn fault_schedule(&self) -> FaultSchedule {
        FaultSchedule::new(self.faults.clone())
            .expect("faults were validated when the scenario was loaded")
    }

    /// The diag node's configuration for this scenario (bundled DBC bindings).
    pub fn node_config(&self) -> diag_node::config::DiagNodeConfig {
        let mut c = diag_node::config::DiagNodeConfig::new(self.controller.clone());
        c.period_ms = self.sensors.period_ms;
        c.sensor_timeout_ms = self.node.sensor_timeout_ms;
        c.interlock_cm = self.node.interlock_cm;
        c.interlock_hysteresis_cm = self.node.interlock_hysteresis_cm;
        c.status_period_ms = self.node.status_period_ms;
        c.slow_period_ms = self.node.slow_period_ms;
        c.calibration = self.diagnosis.calibration.clone();
        c.tank_config = Some(match self.plant.config {
            plant_emulator::model::TankConfig::TwoTank => diag_node::config::TankConfig::TwoTank,
            plant_emulator::model::TankConfig::SingleTank => {
                diag_node::config::TankConfig::SingleTank
            }
        });
        c
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"
name = "t"
duration_s = 60
seed = 3
[controller]
kind = "pi"
setpoint_cm = 30
[[fault]]
kind = "leak"
at_s = 30
area_cm2 = 0.02
"#;

    #[test]
    fn good_scenario_parses_with_defaults() {
        let s = Scenario::parse(GOOD, Path::new("t.toml")).unwrap();
        assert_eq!(s.faults.len(), 1);
        assert_eq!(s.sensors.period_ms, 100);
    }

    #[test]
    fn unknown_key_is_an_error_naming_file_line_and_key() {
        let text = GOOD.replace("seed = 3", "seed = 3\nsede = 4");
        let e = Scenario::parse(&text, Path::new("x.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("x.toml: line 5"), "{e}");
        assert!(e.contains("sede"), "{e}");
    }

    #[test]
    fn unknown_key_in_a_nested_table_names_its_line() {
        let text = GOOD.replace("setpoint_cm = 30", "setpoint_cm = 30\nkpp = 3");
        let e = Scenario::parse(&text, Path::new("x.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 8") && e.contains("kpp"), "{e}");
    }

    #[test]
    fn fault_after_the_end_is_refused() {
        let text = GOOD.replace("at_s = 30", "at_s = 300");
        let e = Scenario::parse(&text, Path::new("x.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("fault[0].at_s"), "{e}");
    }

    #[test]
    fn malformed_toml_names_the_line() {
        let e = Scenario::parse("name = \"x\"\nduration_s = = 3\n", Path::new("m.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("m.toml: line 2"), "{e}");
    }
}
