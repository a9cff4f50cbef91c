//! Rig profiles: a rig's own bus and its physical plant, in one TOML file.
//!
//! ```toml
//! name = "lab-rig"
//! dbc = "lab-rig.dbc"            # relative to this file; omitted: the bundled dbc/tank.dbc
//!
//! [roles.h1_cm]                  # tankbench_dbc::roles: which signal is which quantity
//! message = "TankLevels"
//! signal = "Level1_mm"
//! scale = 0.1                    # mm -> cm (bench value = scale * DBC value + offset)
//! [roles.qi_cm3s]
//! message = "PumpFlow"
//! signal = "Flow_lpm"
//! scale = 16.666666666666668     # l/min -> cm^3/s
//! [roles.pump_cmd_pct]
//! message = "PumpDrive"
//! signal = "Speed_pct"
//!
//! [bus]
//! diag_publish = []              # tank.dbc status messages the diag node may send here
//! emulator_extras = true         # the emulator's heartbeat, ground truth and fault input
//!
//! [sensors]                      # the rig's sensors (period = the sample period, ms)
//! period_ms = 50
//! [plant]                        # the physical rig the emulator emulates
//! area1_cm2 = 154
//! [emulator]                     # the emulator's watchdog
//! [node]                         # the diag node's timers and interlock on this rig
//! interlock_cm = 45
//! ```
//!
//! The bundled profile ([`RigProfile::bundled`], the file `rigs/tank.toml`) is the default rig
//! on the bundled tank.dbc, not a special case: it goes through the same code.
//!
//! The bus a profile describes ([`RigProfile::bus`]) is the rig's DBC plus the tank.dbc
//! messages the profile lets onto it: the diag node's status messages it names in
//! `diag_publish`, and with `emulator_extras` the emulator's `PlantHeartbeat`, its emulator-only
//! ground truth `TruthLeak`/`TruthState` (0x780-0x781) and the bench's `BenchFaultCmd` input. A
//! bundled message whose ID the rig's DBC already uses for another message is refused, naming
//! both.

use std::path::{Path, PathBuf};

use diag_node::config::DiagPublish;
use plant_emulator::model::PlantParams;
use plant_emulator::node::EmulatorConfig;
use plant_emulator::sensors::SensorParams;
use serde::{Deserialize, Serialize};
use tankbench_dbc::generic::{Database, MessageDef};
use tankbench_dbc::msg;
use tankbench_dbc::roles::{ResolvedRoles, RoleBindings};

use crate::scenario::NodeSettings;
use crate::source::{InputError, SourceFile};

/// The bundled profile's text (`rigs/tank.toml`).
pub const BUNDLED_PROFILE_TOML: &str = include_str!("../../rigs/tank.toml");
/// Where the bundled profile lives in the repository, as named in messages.
pub const BUNDLED_PROFILE_PATH: &str = "rigs/tank.toml";

/// Which tank.dbc messages go on the rig's bus beside its own.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BusSettings {
    /// The diag node's status messages it may send (names from tank.dbc: DiagStatus,
    /// DiagEstimate, DiagCounters, DiagHeartbeat). Default: all four on the bundled bus, none
    /// on a rig's own DBC.
    #[serde(default)]
    pub diag_publish: Option<Vec<String>>,
    /// The emulator's PlantHeartbeat, PlantE2E, TruthLeak, TruthState and its BenchFaultCmd
    /// input (tank.dbc 0x601, 0x603, 0x780, 0x781, 0x300). Default true. Only an emulator sends them; a real
    /// rig has none.
    #[serde(default = "yes")]
    pub emulator_extras: bool,
}

fn yes() -> bool {
    true
}

impl Default for BusSettings {
    fn default() -> Self {
        BusSettings {
            diag_publish: None,
            emulator_extras: true,
        }
    }
}

/// The profile file's schema.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ProfileFile {
    name: String,
    #[serde(default)]
    dbc: Option<PathBuf>,
    #[serde(default)]
    roles: Option<RoleBindings>,
    #[serde(default)]
    bus: BusSettings,
    #[serde(default)]
    plant: PlantParams,
    #[serde(default)]
    sensors: SensorParams,
    #[serde(default)]
    emulator: EmulatorConfig,
    #[serde(default)]
    node: NodeSettings,
}

/// A loaded, validated rig profile.
#[derive(Clone, Debug)]
pub struct RigProfile {
    pub name: String,
    /// The profile file (the bundled one has the path [`BUNDLED_PROFILE_PATH`]).
    pub source: SourceFile,
    /// The rig's DBC: file name (as attached to recordings) and text.
    pub dbc_name: String,
    pub dbc_text: String,
    /// The rig's own DBC, parsed.
    pub rig_dbc: Database,
    /// The whole bus: the rig's DBC and the tank.dbc messages let onto it.
    pub bus: Database,
    pub roles: RoleBindings,
    /// Resolved against [`RigProfile::bus`] (checked at load).
    pub resolved: ResolvedRoles,
    pub publish: DiagPublish,
    pub emulator_extras: bool,
    pub plant: PlantParams,
    pub sensors: SensorParams,
    pub emulator: EmulatorConfig,
    pub node: NodeSettings,
}

/// The tank.dbc messages of the emulator's extras.
const EMULATOR_EXTRAS: [&str; 5] = [
    msg::BenchFaultCmd::NAME,
    msg::PlantHeartbeat::NAME,
    msg::PlantE2E::NAME,
    msg::TruthLeak::NAME,
    msg::TruthState::NAME,
];

impl RigProfile {
    /// The bundled profile: the default rig on dbc/tank.dbc.
    pub fn bundled() -> RigProfile {
        // Loaded once per process, then cloned (campaigns build thousands of setups).
        static BUNDLED: std::sync::OnceLock<RigProfile> = std::sync::OnceLock::new();
        BUNDLED.get_or_init(RigProfile::load_bundled).clone()
    }

    fn load_bundled() -> RigProfile {
        let source = SourceFile {
            path: PathBuf::from(BUNDLED_PROFILE_PATH),
            text: BUNDLED_PROFILE_TOML.to_string(),
        };
        let dbc = ("tank.dbc".to_string(), tankbench_dbc::TANK_DBC.to_string());
        // A unit test loads this exact text through `from_source`; it cannot fail here.
        RigProfile::from_source(source, Some(dbc)).expect("the bundled rig profile is valid")
    }
    /// A profile as a recording carries it: the profile's text (the `rig` metadata record) and
    /// its DBC (the recording's attachment), so the recording decodes without the files.
    pub fn from_recorded(
        origin: &str,
        profile_toml: &str,
        dbc_name: &str,
        dbc_text: &str,
    ) -> Result<RigProfile, InputError> {
        let source = SourceFile {
            path: PathBuf::from(origin),
            text: profile_toml.to_string(),
        };
        RigProfile::from_source(source, Some((dbc_name.to_string(), dbc_text.to_string())))
    }

    /// Reads and validates a profile file (its DBC path is relative to the file).
    pub fn load(path: &Path) -> Result<RigProfile, InputError> {
        let source = SourceFile::read(path)?;
        RigProfile::from_source(source, None)
    }

    /// Validates a profile. `dbc_override` supplies the DBC text instead of reading the file
    /// the profile names (used for the bundled profile, whose DBC is compiled in).
    fn from_source(
        source: SourceFile,
        dbc_override: Option<(String, String)>,
    ) -> Result<RigProfile, InputError> {
        let f: ProfileFile = source.parse()?;
        if f.name.trim().is_empty() {
            return Err(source.invalid("name", "must not be empty"));
        }
        let (dbc_name, dbc_text, dbc_origin) = match (dbc_override, &f.dbc) {
            (Some((name, text)), _) => {
                let origin = if text == tankbench_dbc::TANK_DBC {
                    "dbc/tank.dbc".to_string()
                } else {
                    name.clone()
                };
                (name, text, origin)
            }
            (None, None) => (
                "tank.dbc".to_string(),
                tankbench_dbc::TANK_DBC.to_string(),
                "dbc/tank.dbc".to_string(),
            ),
            (None, Some(p)) => {
                let path = source.resolve(p);
                let bytes = std::fs::read(&path).map_err(|e| {
                    source.invalid("dbc", format!("cannot read {}: {e}", path.display()))
                })?;
                let name = path.file_name().map_or_else(
                    || "rig.dbc".to_string(),
                    |n| n.to_string_lossy().into_owned(),
                );
                (name, decode_dbc_bytes(&bytes), path.display().to_string())
            }
        };
        // A profile on the bundled tank.dbc gets the bundled bus's defaults.
        let bundled_dbc = dbc_text == tankbench_dbc::TANK_DBC;
        // tank.dbc itself is parsed once per process (`Database::bundled`, same origin).
        let rig_dbc = if bundled_dbc {
            Database::bundled()
        } else {
            Database::parse(&dbc_text, &dbc_origin)
                .map_err(|e| source.invalid("dbc", e.to_string()))?
        };
        let roles = match f.roles {
            Some(r) => r,
            None if bundled_dbc => RoleBindings::default(),
            None => {
                return Err(source.invalid(
                    "roles",
                    "a rig with its own DBC needs a [roles] table binding at least h1_cm and pump_cmd_pct",
                ));
            }
        };
        let publish_names = match &f.bus.diag_publish {
            Some(v) => v.clone(),
            None if bundled_dbc => DiagPublish::ALL_NAMES
                .iter()
                .map(|s| s.to_string())
                .collect(),
            None => Vec::new(),
        };
        let publish = DiagPublish::from_names(&publish_names)
            .map_err(|e| source.invalid("bus.diag_publish", e))?;
        let bus = compose_bus(&rig_dbc, &publish_names, f.bus.emulator_extras)
            .map_err(|e| source.invalid("bus", e))?;
        let resolved = ResolvedRoles::resolve(&bus, &roles)
            .map_err(|e| source.invalid(&format!("roles.{}", e.role()), e.to_string()))?;
        crate::scenario::check_rig_tables(&f.plant, &f.sensors, &f.emulator, &f.node)
            .map_err(|(key, reason)| source.invalid(&key, reason))?;
        Ok(RigProfile {
            name: f.name,
            dbc_name,
            dbc_text,
            rig_dbc,
            bus,
            roles,
            resolved,
            publish,
            emulator_extras: f.bus.emulator_extras,
            plant: f.plant,
            sensors: f.sensors,
            emulator: f.emulator,
            node: f.node,
            source,
        })
    }

    /// What the plant emulator sends and reads on this bus.
    pub fn emulator_bus(&self) -> plant_emulator::node::EmulatorBus {
        plant_emulator::node::EmulatorBus {
            roles: self.resolved.clone(),
            extras: self.emulator_extras,
        }
    }

    /// True for the bundled tank.dbc bus.
    pub fn is_bundled_bus(&self) -> bool {
        self.dbc_text == tankbench_dbc::TANK_DBC
    }
}

/// DBC files are often CP-1252: bytes that are not UTF-8 are decoded as CP-1252.
fn decode_dbc_bytes(b: &[u8]) -> String {
    match std::str::from_utf8(b) {
        Ok(t) => t.to_string(),
        Err(_) => b.iter().map(|&c| cp1252(c)).collect(),
    }
}

fn cp1252(c: u8) -> char {
    const HIGH: [char; 32] = [
        '€', '\u{81}', '‚', 'ƒ', '„', '…', '†', '‡', 'ˆ', '‰', 'Š', '‹', 'Œ', '\u{8D}', 'Ž',
        '\u{8F}', '\u{90}', '‘', '’', '“', '”', '•', '–', '—', '˜', '™', 'š', '›', 'œ', '\u{9D}',
        'ž', 'Ÿ',
    ];
    match c {
        0x80..=0x9F => HIGH[(c - 0x80) as usize],
        _ => char::from(c),
    }
}

/// The rig's DBC plus the tank.dbc messages let onto the bus.
fn compose_bus(rig: &Database, publish: &[String], extras: bool) -> Result<Database, String> {
    let bundled = Database::bundled();
    let mut wanted: Vec<&str> = publish.iter().map(String::as_str).collect();
    if extras {
        wanted.extend(EMULATOR_EXTRAS);
    }
    let mut messages: Vec<MessageDef> = rig.messages().to_vec();
    let mut added = false;
    for name in wanted {
        let Some(m) = bundled.message_by_name(name) else {
            return Err(format!("{name} is not a message of tank.dbc"));
        };
        match (
            rig.message_by_id(m.id, m.extended),
            rig.message_by_name(&m.name),
        ) {
            (Some(same), _) if same == m => continue,
            (Some(other), _) => {
                return Err(format!(
                    "tank.dbc's {} (0x{:X}) would share its ID with the rig's {}; leave it off this bus{}",
                    m.name,
                    m.id,
                    other.name,
                    if EMULATOR_EXTRAS.contains(&name) {
                        " (emulator_extras = false)"
                    } else {
                        " (remove it from diag_publish)"
                    }
                ));
            }
            (None, Some(other)) => {
                return Err(format!(
                    "the rig's DBC has a message named {} with ID 0x{:X}, tank.dbc's has 0x{:X}",
                    other.name, other.id, m.id
                ));
            }
            (None, None) => {
                messages.push(m.clone());
                added = true;
            }
        }
    }
    if !added {
        // Every message wanted is the rig's own already (the bundled bus): the rig's DBC is the
        // bus, its decoding plans built once.
        return Ok(rig.clone());
    }
    Database::from_messages(messages, &format!("{} + tank.dbc", rig.origin()))
        .map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_bundled_profile_is_the_default_rig_on_tank_dbc() {
        let p = RigProfile::bundled();
        assert!(p.is_bundled_bus());
        assert_eq!(p.bus.messages().len(), Database::bundled().messages().len());
        assert_eq!(p.plant, PlantParams::default());
        assert_eq!(p.publish, DiagPublish::all());
        assert!(p.emulator_extras);
        // The bundled profile's [roles] are the bundled bus's defaults, E2E included.
        assert_eq!(p.roles, tankbench_dbc::roles::RoleBindings::default());
        assert!(p.resolved.level_e2e.is_some() && p.resolved.cmd_e2e.is_some());
    }

    #[test]
    fn cp1252_bytes_decode() {
        assert_eq!(decode_dbc_bytes(b"caf\xe9 \x80"), "café €");
    }

    /// Issue 9: a profile's `[emulator]` and `[node]` were not checked (only a scenario's
    /// merged values were), so `plant-emulator --rig` accepted `slow_period_ms = 0` and
    /// `diag-node --rig` refused `interlock_cm = nan` as "config field interlock_cm" without
    /// the file or line. Now the profile is refused at its own line and key.
    #[test]
    fn a_profiles_emulator_and_node_tables_are_checked_at_their_line_and_key() {
        for (from, to, key) in [
            (
                "slow_period_ms = 1000      # heartbeat",
                "slow_period_ms = 0      # heartbeat",
                "emulator.slow_period_ms",
            ),
            (
                "interlock_cm = 55.0",
                "interlock_cm = nan",
                "node.interlock_cm",
            ),
            (
                "status_period_ms = 100",
                "status_period_ms = 0",
                "node.status_period_ms",
            ),
            ("rk4_step_s = 0.02", "rk4_step_s = 1e-9", "plant.rk4_step_s"),
        ] {
            assert!(BUNDLED_PROFILE_TOML.contains(from), "{from}");
            let text = BUNDLED_PROFILE_TOML.replace(from, to);
            let line = text
                .lines()
                .position(|l| l.starts_with(to.split(' ').next().unwrap()) && l.contains(to))
                .unwrap()
                + 1;
            let source = SourceFile {
                path: PathBuf::from("lab.toml"),
                text,
            };
            let dbc = ("tank.dbc".to_string(), tankbench_dbc::TANK_DBC.to_string());
            let e = RigProfile::from_source(source, Some(dbc)).unwrap_err();
            assert_eq!(e.key.as_deref(), Some(key), "{e}");
            assert_eq!(e.location.map(|l| l.0), Some(line), "{e}");
            assert!(e.to_string().starts_with("lab.toml: line "), "{e}");
        }
    }
}
