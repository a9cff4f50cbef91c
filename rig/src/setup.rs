//! The one typed path from a scenario (or a rig profile alone) to both nodes.
//!
//! [`Setup`] owns a validated scenario, its rig profile and the calibration the diag node
//! uses, and every check that spans them (the calibration's sample period against the rig's,
//! the pump's reach against the setpoint). It builds the plant emulator
//! ([`Setup::emulator_node`]) and the diag node ([`DiagSetup::node`]) the same way for a
//! lockstep run, for the two node processes on SocketCAN, for a replay and for a campaign.

use std::path::{Path, PathBuf};

use diag_node::DiagNode;
use diag_node::config::{ConfigError, DiagNodeConfig};
use diag_node::control::ControllerConfig;
use diag_node::diagnosis::{Calibration, CalibrationError};
use plant_emulator::node::EmulatorNode;

use crate::profile::RigProfile;
use crate::scenario::{NodeSettings, Scenario};
use crate::source::{InputError, SourceFile};

/// Inputs that override the scenario's own choices (the command line's `--rig`,
/// `--calibration`).
#[derive(Clone, Debug, Default)]
pub struct Overrides {
    pub rig: Option<PathBuf>,
    pub calibration: Option<PathBuf>,
}

/// Where the calibration came from.
#[derive(Clone, Debug, PartialEq)]
pub enum CalibrationSource {
    /// The bundled calibration of the default rig.
    Bundled,
    /// A calibration file.
    File(SourceFile),
    /// Built in code (a campaign's own calibration run).
    InCode,
}

impl CalibrationSource {
    /// The path as named in messages and metadata.
    pub fn describe(&self) -> String {
        match self {
            CalibrationSource::Bundled => {
                diag_node::diagnosis::calibration::BUNDLED_CALIBRATION_PATH.to_string()
            }
            CalibrationSource::File(f) => f.path.display().to_string(),
            CalibrationSource::InCode => "(identified in this run)".to_string(),
        }
    }
}

/// Reads and validates a calibration file; errors name the file, line and key.
pub fn load_calibration(path: &Path) -> Result<(Calibration, SourceFile), InputError> {
    let source = SourceFile::read(path)?;
    let cal =
        Calibration::from_toml(&source.text, &path.display().to_string()).map_err(|e| match e {
            CalibrationError::Parse {
                line,
                column,
                message,
                ..
            } => InputError {
                path: path.to_path_buf(),
                location: Some((line, column)),
                key: None,
                reason: message,
            },
            CalibrationError::Invalid { field, reason } => source.invalid(&field, reason),
        })?;
    Ok((cal, source))
}

/// What the diag node runs with: the rig, the controller, its timers and the calibration.
#[derive(Clone, Debug)]
pub struct DiagSetup {
    pub rig: RigProfile,
    pub controller: ControllerConfig,
    pub node: NodeSettings,
    /// The sample period, ms (the rig's sensors').
    pub period_ms: u32,
    pub calibration: Calibration,
    pub calibration_source: CalibrationSource,
    /// False for a calibration run: the node closes the loop but runs no diagnosis (and the
    /// calibration above is not used).
    pub diagnosis: bool,
    /// The rig's tank configuration (the scenario's `[plant] config`, else the profile's),
    /// checked by the diag node against the calibration's.
    pub tank_config: diag_node::config::TankConfig,
}

/// The diag node's view of a plant's configuration.
fn tank_config(p: &plant_emulator::model::PlantParams) -> diag_node::config::TankConfig {
    match p.config {
        plant_emulator::model::TankConfig::TwoTank => diag_node::config::TankConfig::TwoTank,
        plant_emulator::model::TankConfig::SingleTank => diag_node::config::TankConfig::SingleTank,
    }
}

impl DiagSetup {
    /// The diag node on `rig` with `controller`, the calibration at `calibration` (else the
    /// bundled one), the rig's timers and sample period. Checks the calibration against the rig.
    pub fn new(
        rig: RigProfile,
        controller: ControllerConfig,
        calibration: Option<&Path>,
    ) -> Result<DiagSetup, InputError> {
        let (calibration, calibration_source) = match calibration {
            Some(p) => {
                let (c, s) = load_calibration(p)?;
                (c, CalibrationSource::File(s))
            }
            None => (Calibration::bundled(), CalibrationSource::Bundled),
        };
        let d = DiagSetup {
            tank_config: tank_config(&rig.plant),
            node: rig.node.clone(),
            period_ms: rig.sensors.period_ms,
            rig,
            controller,
            calibration,
            calibration_source,
            diagnosis: true,
        };
        d.check_calibration(|key| d.rig.source.invalid(key, ""))?;
        Ok(d)
    }

    /// The calibration must describe the rig at the sample period it runs at: a calibration
    /// identified at another period would feed the stages models of the wrong time step.
    fn check_calibration(
        &self,
        period_origin: impl Fn(&str) -> InputError,
    ) -> Result<(), InputError> {
        let cal_ms = self.calibration.period_s * 1000.0;
        if (cal_ms - f64::from(self.period_ms)).abs() > 1e-6 {
            let mut e = period_origin("sensors.period_ms");
            e.reason = format!(
                "the sample period is {} ms but the calibration {} was identified at {} ms: calibrate this rig at {} ms (`bench calibrate` on a leak-free run of it) and use that calibration",
                self.period_ms,
                self.calibration_source.describe(),
                cal_ms,
                self.period_ms
            );
            return Err(e);
        }
        Ok(())
    }

    /// The diag node's configuration.
    pub fn config(&self) -> DiagNodeConfig {
        let mut c = DiagNodeConfig::new(self.controller.clone());
        c.period_ms = self.period_ms;
        c.sensor_timeout_ms = self.node.sensor_timeout_ms;
        c.interlock_cm = self.node.interlock_cm;
        c.interlock_hysteresis_cm = self.node.interlock_hysteresis_cm;
        c.status_period_ms = self.node.status_period_ms;
        c.slow_period_ms = self.node.slow_period_ms;
        c.publish = self.rig.publish;
        c.roles = self.rig.roles.clone();
        c.tank_config = Some(self.tank_config);
        c
    }

    /// A diag node whose timers start at `start_ns`.
    pub fn node(&self, start_ns: u64) -> Result<DiagNode, ConfigError> {
        if self.diagnosis {
            DiagNode::new(
                self.config(),
                self.rig.bus.clone(),
                self.calibration.clone(),
                start_ns,
            )
        } else {
            DiagNode::control_only(self.config(), self.rig.bus.clone(), start_ns)
        }
    }
}

/// A validated scenario on its rig, with the diag node's calibration.
#[derive(Clone, Debug)]
pub struct Setup {
    pub scenario: Scenario,
    /// The scenario file (recorded verbatim in a session's metadata).
    pub source: SourceFile,
    pub diag: DiagSetup,
    /// Things that will make the run say less than it could, said before it starts (e.g. a
    /// pump too weak to reach the setpoint).
    pub warnings: Vec<String>,
}

impl Setup {
    /// Loads a scenario file, its rig profile and its calibration, and checks them together.
    pub fn load(path: &Path, o: &Overrides) -> Result<Setup, InputError> {
        let (scenario, rig, source) = Scenario::load(path, o.rig.as_deref())?;
        let cal_path = match (&o.calibration, &scenario.diagnosis.calibration) {
            (Some(p), _) => Some(p.clone()),
            (None, Some(p)) => Some(source.resolve(p)),
            (None, None) => None,
        };
        let cal = match cal_path {
            Some(p) => {
                let (c, s) = load_calibration(&p)?;
                (c, CalibrationSource::File(s))
            }
            None => (Calibration::bundled(), CalibrationSource::Bundled),
        };
        Setup::assemble(scenario, source, rig, cal, true)
    }

    /// A calibration run of a scenario: the diag node closes the loop without a diagnosis, so
    /// no calibration is needed (or checked) yet.
    pub fn load_control_only(path: &Path, o: &Overrides) -> Result<Setup, InputError> {
        let (scenario, rig, source) = Scenario::load(path, o.rig.as_deref())?;
        Setup::control_only(scenario, source, rig)
    }

    /// As [`Setup::load_control_only`], from a scenario already parsed.
    pub fn control_only(
        scenario: Scenario,
        source: SourceFile,
        rig: RigProfile,
    ) -> Result<Setup, InputError> {
        Setup::assemble(
            scenario,
            source,
            rig,
            (Calibration::nominal(), CalibrationSource::InCode),
            false,
        )
    }

    /// A setup built in code (campaigns, tests): `source` stands for the scenario file.
    pub fn from_parts(
        scenario: Scenario,
        rig: RigProfile,
        calibration: Calibration,
    ) -> Result<Setup, InputError> {
        let source = SourceFile {
            path: PathBuf::from(format!("<{}>", scenario.name)),
            text: String::new(),
        };
        scenario.validate(|_| &source)?;
        Setup::assemble(
            scenario,
            source,
            rig,
            (calibration, CalibrationSource::InCode),
            true,
        )
    }

    /// A setup from a scenario already parsed (e.g. the one a recording carries) with the
    /// calibration given.
    pub fn with_calibration(
        scenario: Scenario,
        source: SourceFile,
        rig: RigProfile,
        calibration: (Calibration, CalibrationSource),
    ) -> Result<Setup, InputError> {
        Setup::assemble(scenario, source, rig, calibration, true)
    }

    fn assemble(
        scenario: Scenario,
        source: SourceFile,
        rig: RigProfile,
        (calibration, calibration_source): (Calibration, CalibrationSource),
        diagnosis: bool,
    ) -> Result<Setup, InputError> {
        let diag = DiagSetup {
            diagnosis,
            tank_config: tank_config(&scenario.plant),
            node: scenario.node.clone(),
            period_ms: scenario.sensors.period_ms,
            controller: scenario.controller.clone(),
            rig,
            calibration,
            calibration_source,
        };
        let setup = Setup {
            warnings: Vec::new(),
            scenario,
            source,
            diag,
        };
        if diagnosis {
            setup.diag.check_calibration(|key| {
                let table = key.split('.').next().unwrap_or("");
                let field = key.split('.').nth(1).unwrap_or("");
                if setup.source.table_keys(table).iter().any(|k| k == field) {
                    setup.source.invalid(key, "")
                } else {
                    setup.diag.rig.source.invalid(key, "")
                }
            })?;
        }
        let mut setup = setup;
        setup.warnings = setup.reach_warnings();
        Ok(setup)
    }

    /// A pump that cannot hold the setpoint on the true plant: the run goes on, but says so.
    fn reach_warnings(&self) -> Vec<String> {
        let s = &self.scenario;
        let p = &s.plant;
        let sp = s.controller.setpoint_cm;
        let max_u = s.controller.out_max_pct.unwrap_or(100.0).min(100.0);
        let max_q = p.pump_gain_cm3s_per_pct * max_u;
        let Some(need) = plant_emulator::model::Plant::leak_free_inflow_cm3s(p, sp) else {
            return Vec::new();
        };
        if need > max_q {
            vec![format!(
                "the pump cannot reach the setpoint: holding H1 = {sp} cm takes {need:.1} cm^3/s, the pump gives at most {max_q:.1} cm^3/s at {max_u} %; the run will report the setpoint as not reached"
            )]
        } else {
            Vec::new()
        }
    }

    /// The plant emulator for this scenario, its timers starting at the time base (the
    /// lockstep bus's clock).
    pub fn emulator_node(&self) -> Result<EmulatorNode, plant_emulator::model::ParamError> {
        self.emulator_node_at(self.scenario.start_utc_ns)
    }

    /// The plant emulator for this scenario, its timers starting at `start_ns`: 0 on
    /// SocketCAN, where a node lives in bench time since its shell started
    /// (`tankbench_can::driver`), as the diag node does.
    pub fn emulator_node_at(
        &self,
        start_ns: u64,
    ) -> Result<EmulatorNode, plant_emulator::model::ParamError> {
        let s = &self.scenario;
        EmulatorNode::new(
            s.plant.clone(),
            s.sensors.clone(),
            s.fault_schedule(),
            s.emulator.clone(),
            s.seed,
            start_ns,
            self.diag.rig.emulator_bus(),
        )
    }

    /// The diag node for this scenario, its timers starting at the time base.
    pub fn diag_node(&self) -> Result<DiagNode, ConfigError> {
        self.diag.node(self.scenario.start_utc_ns)
    }

    /// The rig profile.
    pub fn rig(&self) -> &RigProfile {
        &self.diag.rig
    }

    /// The calibration the diag node uses.
    pub fn calibration(&self) -> &Calibration {
        &self.diag.calibration
    }

    /// The end of the run on the bus's clock, ns since the epoch.
    pub fn end_ns(&self) -> u64 {
        self.scenario.start_utc_ns + self.scenario.duration_ns()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Issue 9: a pump too weak for the setpoint ran silently ("max_abs_error_cm 0.0"). The
    /// setup warns before the run (the run reports the setpoint as not reached).
    #[test]
    fn a_pump_too_weak_for_the_setpoint_is_a_warning() {
        let text = "name = \"weak\"\nduration_s = 60\n[plant]\npump_gain_cm3s_per_pct = 0.3\n[controller]\nkind = \"pi\"\nsetpoint_cm = 30\n";
        let source = SourceFile {
            path: PathBuf::from("weak.toml"),
            text: text.to_string(),
        };
        let (s, rig) = Scenario::from_source(&source, None).unwrap();
        let setup = Setup::with_calibration(
            s.clone(),
            source.clone(),
            rig.clone(),
            (Calibration::bundled(), CalibrationSource::Bundled),
        )
        .unwrap();
        assert_eq!(setup.warnings.len(), 1, "{:?}", setup.warnings);
        assert!(
            setup.warnings[0].contains("cannot reach the setpoint")
                && setup.warnings[0].contains("42.9 cm^3/s")
                && setup.warnings[0].contains("30.0 cm^3/s"),
            "{}",
            setup.warnings[0]
        );
        let strong = Scenario {
            plant: rig.plant.clone(),
            ..s
        };
        let setup = Setup::with_calibration(
            strong,
            source,
            rig,
            (Calibration::bundled(), CalibrationSource::Bundled),
        )
        .unwrap();
        assert!(setup.warnings.is_empty(), "{:?}", setup.warnings);
    }

    /// The vcan suite caught it: the emulator process, built at the scenario's UTC time base
    /// but driven in bench time from 0, never sent a sensor frame. Built for SocketCAN it
    /// samples from 0 as the diag node's timers do; built for lockstep, from the time base.
    #[test]
    fn an_emulator_built_for_socketcan_samples_from_bench_time_0_and_one_for_lockstep_from_the_time_base()
     {
        use tankbench_dbc::Node;
        let source = SourceFile {
            path: PathBuf::from("t.toml"),
            text: "name = \"t\"\nduration_s = 60\n[controller]\nkind = \"pi\"\nsetpoint_cm = 30\n"
                .to_string(),
        };
        let (s, rig) = Scenario::from_source(&source, None).unwrap();
        let setup = Setup::from_parts(s, rig, Calibration::bundled()).unwrap();
        let period_ns = setup.scenario.sensors.period_ms as u64 * 1_000_000;
        let mut tx = Vec::new();
        let mut emulator = setup.emulator_node_at(0).unwrap();
        let diag = setup.diag.node(0).unwrap();
        assert!(emulator.next_wakeup_ns() <= period_ns);
        assert!(diag.next_wakeup_ns() <= period_ns);
        emulator.poll(emulator.next_wakeup_ns(), &mut tx);
        let levels = tankbench_dbc::msg::PlantLevels::ID;
        assert!(tx.iter().any(|f| f.id == levels), "{tx:?}");
        let lockstep = setup.emulator_node().unwrap();
        assert!(lockstep.next_wakeup_ns() >= setup.scenario.start_utc_ns);
        assert!(setup.scenario.start_utc_ns > 1_000_000_000 * 1_000_000_000);
    }
}
