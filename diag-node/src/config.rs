//! Diag-node configuration: the controller, the timers, the roles it reads and writes, and
//! which of its status messages it may send.
//!
//! The node never hard-codes a CAN ID: it reads the sensor roles and writes the pump command
//! through [`tankbench_dbc::roles`], looked up by name in the bus's DBC. This struct is built by
//! `tankbench_rig::DiagSetup` from a rig profile and a scenario (one typed path for every
//! mode); it is not a file format of its own.

use tankbench_dbc::msg::{
    DiagCounters, DiagE2E, DiagEstimate, DiagHeartbeat, DiagStatus, DiagTrust,
};
use tankbench_dbc::roles::RoleBindings;

use crate::control::ControllerConfig;

/// Which of its tank.dbc status messages the diag node sends. On a rig's own bus: only those
/// the rig profile names (`[bus] diag_publish`), so nothing of the node's lands on a bus that
/// has no room for it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct DiagPublish {
    /// DiagStatus (state, stage flags, residual), every `status_period_ms`.
    pub status: bool,
    /// DiagEstimate (leak area and flow, a_hat), every `slow_period_ms`.
    pub estimate: bool,
    /// DiagCounters, every `slow_period_ms`.
    pub counters: bool,
    /// DiagHeartbeat, every `slow_period_ms`.
    pub heartbeat: bool,
    /// DiagTrust (rig check, faults, noise ratios), every `slow_period_ms` and on a change.
    pub trust: bool,
    /// DiagE2E (the E2E checks of the sensor messages), every `slow_period_ms`, when the roles
    /// protect a sensor message.
    pub e2e: bool,
}

impl DiagPublish {
    /// The message names, in the order of the fields.
    pub const ALL_NAMES: [&'static str; 6] = [
        DiagStatus::NAME,
        DiagEstimate::NAME,
        DiagCounters::NAME,
        DiagHeartbeat::NAME,
        DiagTrust::NAME,
        DiagE2E::NAME,
    ];

    /// Every status message.
    pub fn all() -> DiagPublish {
        DiagPublish {
            status: true,
            estimate: true,
            counters: true,
            heartbeat: true,
            trust: true,
            e2e: true,
        }
    }

    /// From tank.dbc message names; an unknown name is an error listing the valid ones.
    pub fn from_names(names: &[String]) -> Result<DiagPublish, String> {
        let mut p = DiagPublish::default();
        for n in names {
            match n.as_str() {
                n if n == DiagStatus::NAME => p.status = true,
                n if n == DiagEstimate::NAME => p.estimate = true,
                n if n == DiagCounters::NAME => p.counters = true,
                n if n == DiagHeartbeat::NAME => p.heartbeat = true,
                n if n == DiagTrust::NAME => p.trust = true,
                n if n == DiagE2E::NAME => p.e2e = true,
                other => {
                    return Err(format!(
                        "{other:?} is not a diag node message; the diag node can send {}",
                        DiagPublish::ALL_NAMES.join(", ")
                    ));
                }
            }
        }
        Ok(p)
    }

    /// The names of the messages sent.
    pub fn names(&self) -> Vec<&'static str> {
        [
            self.status,
            self.estimate,
            self.counters,
            self.heartbeat,
            self.trust,
            self.e2e,
        ]
        .iter()
        .zip(DiagPublish::ALL_NAMES)
        .filter_map(|(on, n)| on.then_some(n))
        .collect()
    }

    /// True when any message of the slow timer is sent.
    pub fn any_slow(&self) -> bool {
        self.estimate || self.counters || self.heartbeat || self.trust || self.e2e
    }
}

/// Everything the diag node needs to run.
#[derive(Clone, Debug, PartialEq)]
pub struct DiagNodeConfig {
    /// The level controller.
    pub controller: ControllerConfig,
    /// Nominal sensor period, ms (the controller's and the diagnosis's sample time).
    pub period_ms: u32,
    /// A sensor frame missing for this long raises the sensor-timeout fault, ms.
    pub sensor_timeout_ms: u32,
    /// Overfill interlock level for H1, cm.
    pub interlock_cm: f64,
    /// Interlock release band, cm.
    pub interlock_hysteresis_cm: f64,
    /// DiagStatus period, ms.
    pub status_period_ms: u32,
    /// DiagEstimate, DiagCounters and DiagHeartbeat period, ms.
    pub slow_period_ms: u32,
    /// Which status messages go on the bus.
    pub publish: DiagPublish,
    /// The signals the node reads and writes.
    pub roles: RoleBindings,
    /// The rig's tank configuration, checked against the calibration's at start (a mismatch
    /// refuses the diagnosis); `None` = not checked.
    pub tank_config: Option<TankConfig>,
}

/// The rig's tank configuration as the node is told it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TankConfig {
    TwoTank,
    SingleTank,
}

impl DiagNodeConfig {
    /// The bundled bus's defaults with the given controller.
    pub fn new(controller: ControllerConfig) -> Self {
        DiagNodeConfig {
            controller,
            period_ms: 100,
            sensor_timeout_ms: 500,
            interlock_cm: 55.0,
            interlock_hysteresis_cm: 2.0,
            status_period_ms: 100,
            slow_period_ms: 1000,
            publish: DiagPublish::all(),
            roles: RoleBindings::default(),
            tank_config: None,
        }
    }

    /// Validate the timers (the scenario loader checks them with file and line first; this
    /// keeps a node built in code from starting with values that would stall or flood it).
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |field: &'static str, reason: String| Err(ConfigError::Invalid { field, reason });
        if !(1..=60_000).contains(&self.period_ms) {
            return bad(
                "period_ms",
                format!("must be in [1, 60000], got {}", self.period_ms),
            );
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
        for (field, v) in [
            ("status_period_ms", self.status_period_ms),
            ("slow_period_ms", self.slow_period_ms),
        ] {
            if !(1..=60_000).contains(&v) {
                return bad(field, format!("must be in [1, 60000], got {v}"));
            }
        }
        if !(self.interlock_cm.is_finite() && self.interlock_cm > 0.0) {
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
    #[error("config field {field}: {reason}")]
    Invalid { field: &'static str, reason: String },
    #[error(transparent)]
    Roles(#[from] tankbench_dbc::roles::RoleError),
    #[error("controller: {0}")]
    Controller(#[from] crate::control::ControllerConfigError),
    #[error("calibration: {0}")]
    Calibration(String),
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::DiagNode;
    use crate::control::ControllerKind;
    use crate::diagnosis::Calibration;
    use tankbench_dbc::generic::Database;
    use tankbench_dbc::roles::SignalRef;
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

    fn rig_config() -> DiagNodeConfig {
        let mut c = DiagNodeConfig::new(ControllerConfig::new(ControllerKind::Pi, 30.0));
        c.publish = DiagPublish::default();
        c.roles = RoleBindings {
            h1_cm: SignalRef {
                scale: 0.1,
                ..SignalRef::new("TankLevel", "Level1_mm")
            },
            h2_cm: Some(SignalRef {
                scale: 0.1,
                ..SignalRef::new("TankLevel", "Level2_mm")
            }),
            qi_cm3s: Some(SignalRef {
                scale: 1000.0 / 60.0,
                ..SignalRef::new("FlowMeter", "Flow_lpm")
            }),
            level_seq: None,
            level_status: None,
            flow_seq: None,
            flow_status: None,
            pump_cmd_pct: SignalRef::new("PumpDrive", "Speed_pct"),
            ctrl_mode: None,
            interlock: None,
            sensor_timeout: None,
            cmd_seq: None,
            level_crc: None,
            flow_crc: None,
            cmd_crc: None,
        };
        c
    }

    #[test]
    fn a_rig_with_its_own_dbc_and_ids_is_attached_by_configuration_alone() {
        let db = Database::parse(RIG_DBC, "rig.dbc").unwrap();
        let mut node = DiagNode::new(rig_config(), db, Calibration::bundled(), 0).unwrap();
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
    fn without_diag_publish_the_node_sends_nothing_but_the_pump_command() {
        let db = Database::parse(RIG_DBC, "rig.dbc").unwrap();
        let mut node = DiagNode::new(rig_config(), db, Calibration::bundled(), 0).unwrap();
        let mut tx = Vec::new();
        let level = CanFrame::new(0x500, &[0xC4, 0x09, 0xE2, 0x04]);
        for k in 0..50u64 {
            let t = k * 100_000_000;
            node.poll(t, &mut tx);
            node.on_frame(t, &level, &mut tx);
        }
        assert!(!tx.is_empty());
        assert!(
            tx.iter().all(|f| f.id == 0x600),
            "{:?}",
            tx.iter().map(|f| f.id).collect::<Vec<_>>()
        );
    }

    #[test]
    fn diag_publish_names_are_checked() {
        let p = DiagPublish::from_names(&["DiagStatus".into(), "DiagHeartbeat".into()]).unwrap();
        assert_eq!(p.names(), ["DiagStatus", "DiagHeartbeat"]);
        let e = DiagPublish::from_names(&["PumpCmd".into()]).unwrap_err();
        assert!(e.contains("DiagEstimate"), "{e}");
    }
}
