//! Scenario files (TOML): an experiment on a rig.
//!
//! ```toml
//! name = "pi-leak"
//! duration_s = 1800
//! seed = 7
//! start_utc = 2026-01-01T00:00:00Z   # the session's time base (default: this instant)
//! rig = "../rigs/lab-rig.toml"       # the rig profile (default: the bundled rigs/tank.toml)
//!
//! [plant]                 # overrides of the rig profile's [plant], key by key
//! config = "two-tank"     # or "single-tank" (link valve closed, paper Section VI)
//! [sensors]               # overrides of the profile's [sensors] (period_ms, noise, ...)
//! [emulator]              # overrides of the profile's [emulator] (watchdog_ms, ...)
//! [node]                  # overrides of the profile's [node] (timers, interlock)
//!
//! [controller]            # diag_node::control::ControllerConfig
//! kind = "pi"             # onoff | p | pi | pid
//! setpoint_cm = 30
//!
//! [diagnosis]
//! calibration = "my.cal.toml"   # relative to this file; default: the bundled calibration
//!
//! [[fault]]               # plant_emulator::faults::FaultSpec, any number
//! kind = "leak"           # leak | pump | level_gain | level_bias | flow_bias
//! at_s = 900
//! area_cm2 = 0.02
//!
//! [[fault]]               # a bus fault: crate::bus_fault::BusFaultSpec
//! kind = "bus"
//! at_s = 0
//! loss_rate = 0.2
//!
//! [expect]                # what the run must achieve ([`Expectations`]), checked by the bench
//! leak_detected_within_s = 60
//! isolated = "tank_leak"
//! leak_area_within_pct = 10
//! no_false_alarm = true
//! ```
//!
//! Unknown keys anywhere are errors; every refusal names the file, the line and the key
//! ([`crate::source`]). A key of `[plant]`, `[sensors]`, `[emulator]` or `[node]` that the
//! scenario sets wins over the rig profile's; the others come from the profile.

use std::path::{Path, PathBuf};

use diag_node::control::ControllerConfig;
use plant_emulator::faults::{FaultSchedule, FaultSpec};
use plant_emulator::model::PlantParams;
use plant_emulator::node::EmulatorConfig;
use plant_emulator::sensors::SensorParams;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use tankbench_dbc::msg::{DiagState, IsolatedFault, LeakDegree};
use toml::value::Datetime;

use crate::bus_fault::BusFaultSpec;
use crate::profile::RigProfile;
use crate::source::{InputError, SourceFile};
use crate::timebase;

/// The diag node's timers and interlock on a rig (the `[node]` table).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NodeSettings {
    /// H1 silent this long -> sensor-timeout fault, pump off, ms.
    pub sensor_timeout_ms: u32,
    /// Overfill interlock on H1, cm.
    pub interlock_cm: f64,
    /// The interlock releases this far below `interlock_cm`, cm.
    pub interlock_hysteresis_cm: f64,
    /// DiagStatus period, ms.
    pub status_period_ms: u32,
    /// DiagEstimate, DiagCounters, DiagHeartbeat period, ms.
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

/// What a run of the scenario must achieve: the `[expect]` table. Every key is optional; the
/// bench checks the ones present against the run's summary at the end of `bench run` and
/// `bench replay` (`tankbench::verdict`), one verdict per key. Times after an onset count from
/// the first `[[fault]]`'s `at_s`; the end state is the diag node's last DiagStatus and
/// DiagEstimate; the control figures are `summary.json`'s `control` (measured H1 against the
/// setpoint, after the level entered the settling band and stayed 30 s).
#[derive(Clone, Debug, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Expectations {
    /// DiagState reaches `leak_detected` (or `leak_isolated_sized`) within this many seconds
    /// of the onset.
    #[serde(default)]
    pub leak_detected_within_s: Option<f64>,
    /// DiagState reaches an isolation (`leak_isolated_sized` or `other_fault`) within this
    /// many seconds of the onset.
    #[serde(default)]
    pub isolated_within_s: Option<f64>,
    /// The isolated fault at the end of the run (DiagStatus.IsolatedFault's label).
    #[serde(default, deserialize_with = "dbc_label")]
    pub isolated: Option<IsolatedFault>,
    /// The leak degree at the end of the run (DiagStatus.LeakDegree's label).
    #[serde(default, deserialize_with = "dbc_label")]
    pub degree: Option<LeakDegree>,
    /// The diagnosis state at the end of the run (DiagStatus.DiagState's label).
    #[serde(default, deserialize_with = "dbc_label")]
    pub final_state: Option<DiagState>,
    /// The EKF's leak area at the end within this many percent of the true area.
    #[serde(default)]
    pub leak_area_within_pct: Option<f64>,
    /// No stage flag or state rose before the first onset (anywhere in a fault-free run).
    /// Only `true` is accepted: leave the key out not to check.
    #[serde(default)]
    pub no_false_alarm: Option<bool>,
    /// The level settled (entered the band and stayed 30 s) by this many seconds after the
    /// start.
    #[serde(default)]
    pub setpoint_reached_within_s: Option<f64>,
    /// Largest |setpoint - H1| after settling, cm.
    #[serde(default)]
    pub max_error_after_settling_cm: Option<f64>,
    /// Mean |setpoint - H1| after settling, cm.
    #[serde(default)]
    pub mean_error_after_settling_cm: Option<f64>,
}

/// A value-table label of tank.dbc (e.g. `"tank_leak"`), parsed into its generated enum; an
/// unknown label is refused with the table's labels (and the line, by `toml`).
fn dbc_label<'de, D, T>(d: D) -> Result<Option<T>, D::Error>
where
    D: serde::Deserializer<'de>,
    T: std::str::FromStr,
    T::Err: std::fmt::Display,
{
    let s = String::deserialize(d)?;
    s.parse().map(Some).map_err(serde::de::Error::custom)
}

impl Expectations {
    /// True when the table asks for nothing.
    pub fn is_empty(&self) -> bool {
        *self == Expectations::default()
    }
}

/// The scenario file's schema (read by [`Scenario::from_source`], written by
/// [`Scenario::to_toml`]).
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
struct ScenarioFile {
    name: String,
    duration_s: f64,
    #[serde(default)]
    seed: u64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    start_utc: Option<Datetime>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    rig: Option<PathBuf>,
    #[serde(default)]
    plant: PlantParams,
    #[serde(default)]
    sensors: SensorParams,
    #[serde(default)]
    emulator: EmulatorConfig,
    #[serde(default)]
    node: NodeSettings,
    controller: ControllerConfig,
    #[serde(default)]
    diagnosis: DiagnosisSettings,
    #[serde(default, rename = "fault")]
    faults: Vec<toml::Table>,
    /// Written only when empty ([`Scenario::to_toml`] refuses a scenario with expectations).
    #[serde(default, skip_serializing)]
    expect: Expectations,
}

/// One `[[fault]]` table: a plant fault, or a bus fault (`kind = "bus"`), told apart by `kind`.
#[derive(Clone, Debug)]
enum FaultTable {
    Plant(FaultSpec),
    Bus(BusFaultSpec),
}

impl FaultTable {
    /// The `i`-th `[[fault]]` table of `source`, read as its kind says; a refusal names the
    /// key (`fault[1].loss_rat`), else the table.
    fn read(source: &SourceFile, i: usize, mut t: toml::Table) -> Result<FaultTable, InputError> {
        let at = format!("fault[{i}]");
        let refuse = |e: toml::de::Error| {
            let msg = e.message().trim_end().to_string();
            // serde's own words name an unknown key: point at its line.
            let key = msg
                .strip_prefix("unknown field `")
                .and_then(|r| r.split('`').next())
                .map_or_else(|| at.clone(), |k| format!("{at}.{k}"));
            source.invalid(&key, msg)
        };
        match t.get("kind").and_then(toml::Value::as_str) {
            Some("bus") => {
                t.remove("kind");
                toml::Value::Table(t)
                    .try_into()
                    .map(|mut b: BusFaultSpec| {
                        b.table_index = i;
                        FaultTable::Bus(b)
                    })
                    .map_err(refuse)
            }
            Some(k)
                if !plant_emulator::faults::FaultKind::ALL
                    .iter()
                    .any(|p| p.name() == k) =>
            {
                let kinds: Vec<&str> = plant_emulator::faults::FaultKind::ALL
                    .iter()
                    .map(|p| p.name())
                    .chain(["bus"])
                    .collect();
                Err(source.invalid(
                    &format!("{at}.kind"),
                    format!(
                        "unknown fault kind `{k}`, expected one of {}",
                        kinds.join(", ")
                    ),
                ))
            }
            _ => toml::Value::Table(t)
                .try_into()
                .map(FaultTable::Plant)
                .map_err(refuse),
        }
    }
}

/// A scenario with every value in effect (the rig profile's where the file sets none).
#[derive(Clone, Debug, PartialEq)]
pub struct Scenario {
    pub name: String,
    /// Simulated seconds.
    pub duration_s: f64,
    /// Sensor-noise seed: same seed, same run, same bytes.
    pub seed: u64,
    /// The UTC instant simulated time 0 stands for, ns since the UNIX epoch.
    pub start_utc_ns: u64,
    pub plant: PlantParams,
    pub sensors: SensorParams,
    pub emulator: EmulatorConfig,
    pub node: NodeSettings,
    pub controller: ControllerConfig,
    pub diagnosis: DiagnosisSettings,
    /// The plant faults (the `[[fault]]` tables of a plant kind).
    pub faults: Vec<FaultSpec>,
    /// The bus faults (the `[[fault]]` tables with `kind = "bus"`), applied by the bench
    /// between the nodes.
    pub bus_faults: Vec<BusFaultSpec>,
    /// What the run must achieve (the `[expect]` table; empty: nothing is checked).
    pub expect: Expectations,
}

/// Which rig profile a scenario runs on.
enum RigChoice<'a> {
    /// The scenario file's `rig` key, else the bundled profile.
    File,
    /// This profile file, whatever the scenario says.
    Path(&'a Path),
    /// A profile already loaded.
    Loaded(Box<RigProfile>),
}

impl<'a> From<Option<&'a Path>> for RigChoice<'a> {
    fn from(p: Option<&'a Path>) -> Self {
        p.map_or(RigChoice::File, RigChoice::Path)
    }
}

/// Longest scenario, simulated.
pub const MAX_DURATION_S: f64 = 30.0 * 86_400.0;

/// `over`'s keys named in `keys` replace `base`'s (both are flat tables of the same type).
fn overlay<T: Serialize + DeserializeOwned + Clone>(base: &T, over: &T, keys: &[String]) -> T {
    let (Ok(mut b), Ok(o)) = (toml::Table::try_from(base), toml::Table::try_from(over)) else {
        return base.clone();
    };
    for k in keys {
        match o.get(k) {
            Some(v) => {
                b.insert(k.clone(), v.clone());
            }
            None => {
                b.remove(k);
            }
        }
    }
    b.try_into().unwrap_or_else(|_| base.clone())
}

/// Checks the tables a rig profile and a scenario share (`[plant]`, `[sensors]`,
/// `[emulator]`, `[node]`), each on its own and against each other: every value finite and in
/// its physical range, every timer bounded by the sample period. `Err((key, reason))` names
/// the dotted key (`node.interlock_cm`) as it is written in the file.
pub fn check_rig_tables(
    plant: &PlantParams,
    sensors: &SensorParams,
    emulator: &EmulatorConfig,
    node: &NodeSettings,
) -> Result<(), (String, String)> {
    let bad = |key: &str, reason: String| Err((key.to_string(), reason));
    if let Err(e) = plant.validate() {
        return bad(&format!("plant.{}", e.field()), e.to_string());
    }
    if let Err(e) = sensors.validate() {
        return bad(&format!("sensors.{}", e.field()), e.to_string());
    }
    // A sensor's noise or resolution beyond the quantity's whole range measures nothing.
    let level_range = plant.height1_cm.min(plant.height2_cm);
    let flow_range = 100.0 * plant.pump_gain_cm3s_per_pct;
    for (key, v, range, what) in [
        (
            "sensors.level_noise_cm",
            sensors.level_noise_cm,
            level_range,
            "the lower tank height",
        ),
        (
            "sensors.level_resolution_cm",
            sensors.level_resolution_cm,
            level_range,
            "the lower tank height",
        ),
        (
            "sensors.flow_noise_cm3s",
            sensors.flow_noise_cm3s,
            flow_range,
            "the pump's full flow (100 % x plant.pump_gain_cm3s_per_pct)",
        ),
        (
            "sensors.flow_resolution_cm3s",
            sensors.flow_resolution_cm3s,
            flow_range,
            "the pump's full flow (100 % x plant.pump_gain_cm3s_per_pct)",
        ),
    ] {
        if v > range {
            return bad(key, format!("{v} exceeds {what} ({range})"));
        }
    }
    let n = node;
    if !(n.interlock_cm.is_finite() && n.interlock_cm > 0.0 && n.interlock_cm <= plant.height1_cm) {
        return bad(
            "node.interlock_cm",
            format!(
                "must be in (0, plant.height1_cm = {} cm] (an interlock above the tank top never trips), got {}",
                plant.height1_cm, n.interlock_cm
            ),
        );
    }
    if !(n.interlock_hysteresis_cm.is_finite()
        && n.interlock_hysteresis_cm >= 0.0
        && n.interlock_hysteresis_cm < n.interlock_cm)
    {
        return bad(
            "node.interlock_hysteresis_cm",
            format!(
                "must be in [0, interlock_cm), got {}",
                n.interlock_hysteresis_cm
            ),
        );
    }
    let period = sensors.period_ms;
    for (key, v) in [
        ("node.sensor_timeout_ms", n.sensor_timeout_ms),
        ("emulator.watchdog_ms", emulator.watchdog_ms),
    ] {
        if v < period || v > 60_000 {
            return bad(
                key,
                format!("must be in [sensors.period_ms = {period}, 60000] ms, got {v}"),
            );
        }
    }
    for (key, v) in [
        ("node.status_period_ms", n.status_period_ms),
        ("node.slow_period_ms", n.slow_period_ms),
        ("emulator.slow_period_ms", emulator.slow_period_ms),
    ] {
        if !(10..=60_000).contains(&v) {
            return bad(key, format!("must be in [10, 60000] ms, got {v}"));
        }
    }
    Ok(())
}

impl Scenario {
    /// A scenario on `rig` with the rig's plant and timers, the default time base, no faults.
    pub fn on_rig(
        name: &str,
        duration_s: f64,
        controller: ControllerConfig,
        rig: &RigProfile,
    ) -> Scenario {
        Scenario {
            name: name.to_string(),
            duration_s,
            seed: 0,
            start_utc_ns: timebase::DEFAULT_START_UTC_NS,
            plant: rig.plant.clone(),
            sensors: rig.sensors.clone(),
            emulator: rig.emulator.clone(),
            node: rig.node.clone(),
            controller,
            diagnosis: DiagnosisSettings::default(),
            faults: Vec::new(),
            bus_faults: Vec::new(),
            expect: Expectations::default(),
        }
    }

    /// Parses a scenario file and the rig profile it runs on (`rig_override`, else the file's
    /// `rig`, else the bundled profile), merges the profile's tables under the file's, and
    /// validates everything that involves only the scenario and the rig.
    pub fn load(
        path: &Path,
        rig_override: Option<&Path>,
    ) -> Result<(Scenario, RigProfile, SourceFile), InputError> {
        let source = SourceFile::read(path)?;
        let (s, rig) = Scenario::from_source(&source, rig_override)?;
        Ok((s, rig, source))
    }

    /// As [`Scenario::load`], from text already read.
    pub fn from_source(
        source: &SourceFile,
        rig_override: Option<&Path>,
    ) -> Result<(Scenario, RigProfile), InputError> {
        Scenario::from_source_with(source, RigChoice::from(rig_override))
    }

    /// As [`Scenario::from_source`], on a rig profile already loaded (e.g. the one a recording
    /// carries): the file's own `rig` key is not followed.
    pub fn on_loaded_rig(
        source: &SourceFile,
        rig: RigProfile,
    ) -> Result<(Scenario, RigProfile), InputError> {
        Scenario::from_source_with(source, RigChoice::Loaded(Box::new(rig)))
    }

    fn from_source_with(
        source: &SourceFile,
        choice: RigChoice<'_>,
    ) -> Result<(Scenario, RigProfile), InputError> {
        let f: ScenarioFile = source.parse()?;
        let rig = match (choice, &f.rig) {
            (RigChoice::Loaded(r), _) => *r,
            (RigChoice::Path(p), _) => RigProfile::load(p)?,
            (RigChoice::File, Some(p)) => RigProfile::load(&source.resolve(p)).map_err(|e| {
                if e.path == source.resolve(p) && e.location.is_none() && e.key.is_none() {
                    source.invalid("rig", e.reason)
                } else {
                    e
                }
            })?,
            (RigChoice::File, None) => RigProfile::bundled(),
        };
        let start_utc_ns = match &f.start_utc {
            Some(dt) => {
                timebase::epoch_ns(dt).map_err(|e| source.invalid("start_utc", e.to_string()))?
            }
            None => timebase::DEFAULT_START_UTC_NS,
        };
        let mut faults = Vec::new();
        let mut bus_faults = Vec::new();
        for (i, table) in f.faults.into_iter().enumerate() {
            match FaultTable::read(source, i, table)? {
                FaultTable::Plant(p) => faults.push(p),
                FaultTable::Bus(b) => bus_faults.push(b),
            }
        }
        let s = Scenario {
            plant: overlay(&rig.plant, &f.plant, &source.table_keys("plant")),
            sensors: overlay(&rig.sensors, &f.sensors, &source.table_keys("sensors")),
            emulator: overlay(&rig.emulator, &f.emulator, &source.table_keys("emulator")),
            node: overlay(&rig.node, &f.node, &source.table_keys("node")),
            name: f.name,
            duration_s: f.duration_s,
            seed: f.seed,
            start_utc_ns,
            controller: f.controller,
            diagnosis: f.diagnosis,
            faults,
            bus_faults,
            expect: f.expect,
        };
        s.validate(|key| {
            let table = key.split('.').next().unwrap_or("");
            let from_scenario = !matches!(table, "plant" | "sensors" | "emulator" | "node")
                || source
                    .table_keys(table)
                    .iter()
                    .any(|k| key.split('.').nth(1) == Some(k.as_str()));
            if from_scenario { source } else { &rig.source }
        })?;
        s.validate_bus_faults(Some(&rig.bus))
            .map_err(|(key, reason)| source.invalid(&key, reason))?;
        Ok((s, rig))
    }

    /// The scenario as a file of its own (every table written out, so it runs the same on any
    /// rig profile given with `rig`), for scenarios built in code (e.g. the rigs of a random-rig
    /// campaign, each run reproducible with `bench run FILE`). An `[expect]` table is not
    /// written: a scenario with expectations is refused.
    pub fn to_toml(&self, rig: Option<&Path>) -> Result<String, String> {
        if !self.expect.is_empty() {
            return Err(format!(
                "{}: a scenario with an [expect] table is not written by tankbench",
                self.name
            ));
        }
        let start_utc = timebase::format_utc(self.start_utc_ns)
            .parse::<Datetime>()
            .map_err(|e| format!("{}: start_utc: {e}", self.name))?;
        let f = ScenarioFile {
            name: self.name.clone(),
            duration_s: self.duration_s,
            seed: self.seed,
            start_utc: Some(start_utc),
            rig: rig.map(Path::to_path_buf),
            plant: self.plant.clone(),
            sensors: self.sensors.clone(),
            emulator: self.emulator.clone(),
            node: self.node.clone(),
            controller: self.controller.clone(),
            diagnosis: self.diagnosis.clone(),
            faults: self.fault_tables()?,
            expect: Expectations::default(),
        };
        toml::to_string(&f).map_err(|e| format!("{}: {e}", self.name))
    }

    /// The `[[fault]]` tables in the file's order: the plant faults and the bus faults (with
    /// `kind = "bus"`) at their tables' positions.
    fn fault_tables(&self) -> Result<Vec<toml::Table>, String> {
        let table = |v: Result<toml::Table, toml::ser::Error>| {
            v.map_err(|e| format!("{}: a fault: {e}", self.name))
        };
        let mut plant = self.faults.iter();
        let mut out = Vec::with_capacity(self.faults.len() + self.bus_faults.len());
        let total = self.faults.len() + self.bus_faults.len();
        for i in 0..total {
            if let Some(b) = self.bus_faults.iter().find(|b| b.table_index == i) {
                let mut t = table(toml::Table::try_from(b))?;
                t.insert("kind".into(), toml::Value::String("bus".into()));
                out.push(t);
            } else if let Some(f) = plant.next() {
                out.push(table(toml::Table::try_from(f))?);
            }
        }
        Ok(out)
    }

    /// Checks every value that involves only the scenario and its rig; `origin` names the file
    /// a key came from (the scenario's, or the rig profile's for values it did not set).
    pub fn validate<'a>(&self, origin: impl Fn(&str) -> &'a SourceFile) -> Result<(), InputError> {
        let bad = |key: &str, reason: String| Err(origin(key).invalid(key, reason));
        if self.name.trim().is_empty() {
            return bad("name", "must not be empty".into());
        }
        if !(self.duration_s.is_finite()
            && self.duration_s > 0.0
            && self.duration_s <= MAX_DURATION_S)
        {
            return bad(
                "duration_s",
                format!("must be in (0, 30 days], got {}", self.duration_s),
            );
        }
        if let Err((key, reason)) =
            check_rig_tables(&self.plant, &self.sensors, &self.emulator, &self.node)
        {
            return bad(&key, reason);
        }
        if let Err(e) = self.controller.resolve(0.0) {
            return bad(&format!("controller.{}", e.field), e.to_string());
        }
        let sp = self.controller.setpoint_cm;
        if !(sp > 0.0 && sp < self.plant.height1_cm) {
            return bad(
                "controller.setpoint_cm",
                format!(
                    "must lie inside tank 1 (0 < setpoint < plant.height1_cm = {} cm), got {sp}",
                    self.plant.height1_cm
                ),
            );
        }
        let n = &self.node;
        if n.interlock_cm <= sp {
            return bad(
                "node.interlock_cm",
                format!(
                    "{} cm is not above the setpoint ({sp} cm): the interlock would hold the pump off at the operating point",
                    n.interlock_cm
                ),
            );
        }
        // A plant fault's position among all `[[fault]]` tables (bus faults take places too).
        let mut plant_tables =
            (0..).filter(|i| !self.bus_faults.iter().any(|b| b.table_index == *i));
        for f in self.faults.iter() {
            let at = format!("fault[{}]", plant_tables.next().unwrap_or_default());
            if let Err(e) = f.validate_at(&at) {
                return bad(&format!("{at}.{}", e.field()), e.to_string());
            }
            if f.at_s > self.duration_s {
                return bad(
                    &format!("{at}.at_s"),
                    format!(
                        "{} is after the end of the run ({} s)",
                        f.at_s, self.duration_s
                    ),
                );
            }
        }
        if let Err(e) = FaultSchedule::new(self.faults.clone()) {
            return bad("fault", e.to_string());
        }
        if let Err((key, reason)) = self.validate_bus_faults(None) {
            return bad(&key, reason);
        }
        self.validate_expect(|key, reason| origin(key).invalid(key, reason))
    }

    /// Checks the bus faults (against the bus's DBC when given: message names). `Err((key,
    /// reason))` names the key as written (`fault[1].loss_rate`).
    pub fn validate_bus_faults(
        &self,
        bus: Option<&tankbench_dbc::generic::Database>,
    ) -> Result<(), (String, String)> {
        if let Some(b) = self.bus_faults.get(crate::bus_fault::MAX_BUS_FAULTS) {
            return Err((
                format!("fault[{}]", b.table_index),
                format!(
                    "at most {} bus faults in a scenario",
                    crate::bus_fault::MAX_BUS_FAULTS
                ),
            ));
        }
        for b in &self.bus_faults {
            b.validate(self.duration_s, bus)
                .map_err(|(key, reason)| (format!("fault[{}].{key}", b.table_index), reason))?;
        }
        Ok(())
    }

    /// Checks the `[expect]` table against the scenario: limits finite and positive, an onset
    /// for the keys that count from one, a leak for the one that sizes it.
    fn validate_expect(&self, bad: impl Fn(&str, String) -> InputError) -> Result<(), InputError> {
        let e = &self.expect;
        let has_fault = !self.faults.is_empty();
        let has_leak = self
            .faults
            .iter()
            .any(|f| f.kind == plant_emulator::faults::FaultKind::Leak);
        let positive = |key: &str, v: Option<f64>, upper: f64| -> Result<(), InputError> {
            match v {
                Some(v) if !(v.is_finite() && v > 0.0 && v <= upper) => Err(bad(
                    &format!("expect.{key}"),
                    format!("must be in (0, {upper}], got {v}"),
                )),
                _ => Ok(()),
            }
        };
        for (key, v) in [
            ("leak_detected_within_s", e.leak_detected_within_s),
            ("isolated_within_s", e.isolated_within_s),
        ] {
            positive(key, v, MAX_DURATION_S)?;
            if v.is_some() && !has_fault {
                return Err(bad(
                    &format!("expect.{key}"),
                    "the scenario has no [[fault]]: there is no onset to count from".into(),
                ));
            }
        }
        positive("leak_area_within_pct", e.leak_area_within_pct, 1000.0)?;
        if e.leak_area_within_pct.is_some() && !has_leak {
            return Err(bad(
                "expect.leak_area_within_pct",
                "the scenario has no leak ([[fault]] kind = \"leak\"): there is no true area to size against".into(),
            ));
        }
        if e.no_false_alarm == Some(false) {
            return Err(bad(
                "expect.no_false_alarm",
                "only `true` is an expectation; leave the key out not to check false alarms".into(),
            ));
        }
        positive(
            "setpoint_reached_within_s",
            e.setpoint_reached_within_s,
            self.duration_s,
        )?;
        positive(
            "max_error_after_settling_cm",
            e.max_error_after_settling_cm,
            self.plant.height1_cm,
        )?;
        positive(
            "mean_error_after_settling_cm",
            e.mean_error_after_settling_cm,
            self.plant.height1_cm,
        )?;
        Ok(())
    }

    /// The fault schedule for the emulator.
    pub fn fault_schedule(&self) -> FaultSchedule {
        FaultSchedule::new(self.faults.clone())
            .expect("faults were validated when the scenario was loaded")
    }

    /// The end of the run, ns of simulated time.
    pub fn duration_ns(&self) -> u64 {
        (self.duration_s * 1e9).round() as u64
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

    fn parse(text: &str) -> Result<Scenario, InputError> {
        let src = SourceFile {
            path: PathBuf::from("x.toml"),
            text: text.to_string(),
        };
        Scenario::from_source(&src, None).map(|(s, _)| s)
    }

    /// A scenario built in code (the random-rig campaign's) is written as a file that reads
    /// back as the same scenario: plant and bus faults at their tables' positions.
    #[test]
    fn to_toml_writes_a_file_that_reads_back_as_the_same_scenario() {
        let text = format!(
            "{GOOD}[[fault]]\nkind = \"bus\"\nat_s = 10\nloss_rate = 0.2\nmessages = [\"PlantLevels\"]\n[[fault]]\nkind = \"pump\"\nat_s = 40\ngain = 0.85\n"
        );
        let s = parse(&text).unwrap();
        assert_eq!((s.faults.len(), s.bus_faults.len()), (2, 1));
        let again = parse(&s.to_toml(None).unwrap()).unwrap();
        assert_eq!(again, s);
        let mut with_expect = s.clone();
        with_expect.expect.no_false_alarm = Some(true);
        assert!(with_expect.to_toml(None).is_err());
    }

    #[test]
    fn good_scenario_parses_with_the_bundled_rigs_values() {
        let s = parse(GOOD).unwrap();
        assert_eq!(s.faults.len(), 1);
        assert_eq!(s.sensors.period_ms, 100);
        assert_eq!(s.start_utc_ns, timebase::DEFAULT_START_UTC_NS);
        assert_eq!(s.plant, RigProfile::bundled().plant);
    }

    #[test]
    fn scenario_keys_override_the_profile_key_by_key() {
        let s = parse(&GOOD.replace(
            "seed = 3",
            "seed = 3\n[plant]\narea1_cm2 = 154\n[sensors]\nlevel_noise_cm = 0.15\n",
        ))
        .unwrap();
        assert_eq!(s.plant.area1_cm2, 154.0);
        assert_eq!(s.plant.area2_cm2, 100.0, "from the profile");
        assert_eq!(s.sensors.level_noise_cm, 0.15);
        assert_eq!(s.sensors.period_ms, 100, "from the profile");
    }

    #[test]
    fn unknown_key_is_an_error_naming_file_line_and_key() {
        let e = parse(&GOOD.replace("seed = 3", "seed = 3\nsede = 4"))
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("x.toml: line 5"), "{e}");
        assert!(e.contains("sede"), "{e}");
    }

    #[test]
    fn out_of_range_values_name_their_line_and_key() {
        let e = parse(&GOOD.replace("seed = 3", "seed = 3\n[plant]\narea1_cm2 = -1"))
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("x.toml: line 6, column 1: plant.area1_cm2"),
            "{e}"
        );
        let e = parse(&GOOD.replace("at_s = 30", "at_s = 300"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 10") && e.contains("fault[0].at_s"), "{e}");
    }

    #[test]
    fn a_setpoint_outside_the_tank_or_above_the_interlock_is_refused() {
        let e = parse(&GOOD.replace("setpoint_cm = 30", "setpoint_cm = 70"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("controller.setpoint_cm") && e.contains("inside tank 1"),
            "{e}"
        );
        let e = parse(&GOOD.replace("seed = 3", "seed = 3\n[node]\ninterlock_cm = 25"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("node.interlock_cm") && e.contains("not above the setpoint"),
            "{e}"
        );
    }

    #[test]
    fn start_utc_sets_the_time_base() {
        let s =
            parse(&GOOD.replace("seed = 3", "seed = 3\nstart_utc = 2024-02-29T12:34:56Z")).unwrap();
        assert_eq!(s.start_utc_ns, 1_709_210_096_000_000_000);
        let e = parse(&GOOD.replace("seed = 3", "seed = 3\nstart_utc = 2024-02-29T12:34:56"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("start_utc") && e.contains("offset"), "{e}");
    }

    #[test]
    fn the_expect_table_parses_labels_into_the_dbc_value_tables() {
        let s = parse(&format!(
            "{GOOD}[expect]\nleak_detected_within_s = 60\nisolated = \"tank_leak\"\ndegree = \"medium\"\nfinal_state = \"leak_isolated_sized\"\nleak_area_within_pct = 10\nno_false_alarm = true\nsetpoint_reached_within_s = 50\nmax_error_after_settling_cm = 1.5\n"
        ))
        .unwrap();
        let e = &s.expect;
        assert_eq!(e.leak_detected_within_s, Some(60.0));
        assert_eq!(e.isolated, Some(IsolatedFault::TankLeak));
        assert_eq!(e.degree, Some(LeakDegree::Medium));
        assert_eq!(e.final_state, Some(DiagState::LeakIsolatedSized));
        assert_eq!(e.no_false_alarm, Some(true));
        assert!(!e.is_empty());
        assert!(parse(GOOD).unwrap().expect.is_empty());
    }

    #[test]
    fn a_bad_expectation_names_its_line_and_key() {
        // GOOD ends on line 11; [expect] is line 12, its key line 13.
        let with = |body: &str| {
            parse(&format!("{GOOD}[expect]\n{body}\n"))
                .unwrap_err()
                .to_string()
        };
        let e = with("isolated = \"tank\"");
        assert!(e.contains("line 13") && e.contains("tank_leak"), "{e}");
        let e = with("leak_detectd_within_s = 60");
        assert!(
            e.contains("line 13") && e.contains("leak_detectd_within_s"),
            "{e}"
        );
        let e = with("leak_area_within_pct = -5");
        assert!(
            e.contains("line 13") && e.contains("expect.leak_area_within_pct"),
            "{e}"
        );
        let e = with("no_false_alarm = false");
        assert!(
            e.contains("expect.no_false_alarm") && e.contains("leave the key out"),
            "{e}"
        );
        let e = with("setpoint_reached_within_s = 100");
        assert!(
            e.contains("expect.setpoint_reached_within_s") && e.contains("(0, 60]"),
            "{e}"
        );
        // Keys that need an onset or a leak.
        let no_fault = GOOD
            .split("[[fault]]")
            .next()
            .unwrap_or_default()
            .to_string();
        let e = parse(&format!(
            "{no_fault}[expect]\nleak_detected_within_s = 60\n"
        ))
        .unwrap_err()
        .to_string();
        assert!(e.contains("no onset"), "{e}");
        let pump = GOOD
            .replace("kind = \"leak\"", "kind = \"pump\"")
            .replace("area_cm2 = 0.02", "gain = 0.8");
        let e = parse(&format!("{pump}[expect]\nleak_area_within_pct = 10\n"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("expect.leak_area_within_pct") && e.contains("no leak"),
            "{e}"
        );
    }

    #[test]
    fn a_bus_fault_parses_beside_plant_faults_and_its_errors_name_line_and_key() {
        // GOOD ends on line 11: the bus fault's [[fault]] is line 12, its keys 13-16.
        let text = format!(
            "{GOOD}[[fault]]\nkind = \"bus\"\nat_s = 0\nmessages = [\"PlantLevels\"]\nloss_rate = 0.2\n"
        );
        let s = parse(&text).unwrap();
        assert_eq!(s.faults.len(), 1);
        assert_eq!(s.bus_faults.len(), 1);
        assert_eq!(s.bus_faults[0].table_index, 1);
        assert_eq!(s.bus_faults[0].loss_rate, 0.2);
        let at = |text: &str| {
            let e = parse(text).unwrap_err();
            (e.key.clone(), e.location.map(|l| l.0), e.to_string())
        };
        let (key, line, _) = at(&text.replace("loss_rate = 0.2", "loss_rate = 2"));
        assert_eq!(
            (key.as_deref(), line),
            (Some("fault[1].loss_rate"), Some(16))
        );
        let (key, line, msg) = at(&text.replace("\"PlantLevels\"", "\"PlantLevel\""));
        assert_eq!(
            (key.as_deref(), line),
            (Some("fault[1].messages[0]"), Some(15)),
            "{msg}"
        );
        assert!(msg.contains("PlantLevel") && msg.contains("DBC"), "{msg}");
        let (_, line, msg) = at(&text.replace("loss_rate", "loss_rat"));
        assert!(
            line == Some(16) && msg.contains("fault[1].loss_rat"),
            "{msg}"
        );
        let (_, _, msg) = at(&text.replace("\"bus\"", "\"buss\""));
        assert!(
            msg.contains("buss") && msg.contains("bus") && msg.contains("leak"),
            "{msg}"
        );
        // A plant fault after a bus fault keeps its own table index in messages.
        let bus_first = GOOD.replace(
            "[[fault]]",
            "[[fault]]\nkind = \"bus\"\nat_s = 0\nsilent = true\n[[fault]]",
        );
        assert_eq!(parse(&bus_first).unwrap().bus_faults[0].table_index, 0);
        let many = format!(
            "{GOOD}{}",
            "[[fault]]\nkind = \"bus\"\nat_s = 0\nsilent = true\n".repeat(65)
        );
        let (key, _, msg) = at(&many);
        assert_eq!(key.as_deref(), Some("fault[65]"), "{msg}");
        let (key, _, msg) = at(&bus_first.replace("at_s = 30", "at_s = 300"));
        assert_eq!(key.as_deref(), Some("fault[1].at_s"), "{msg}");
    }

    #[test]
    fn malformed_toml_names_the_line() {
        let e = parse("name = \"x\"\nduration_s = = 3\n")
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("x.toml: line 2"), "{e}");
    }

    /// Issue 9: values a scenario accepted that hung the run (`rk4_step_s = 1e-9`: days of
    /// RK4 work; `[emulator] slow_period_ms = 0`: frames until the disk is full) or made it
    /// silently meaningless (an interlock above the tank top, a tank of 1e300 cm^2, noise
    /// larger than the tank, a gain of 1e300): each refused at its line and key.
    #[test]
    fn hanging_and_absurd_values_are_refused_at_their_line_and_key() {
        for (insert, key, line) in [
            ("[plant]\nrk4_step_s = 1e-9", "plant.rk4_step_s", 6),
            ("[plant]\narea1_cm2 = 1e300", "plant.area1_cm2", 6),
            ("[plant]\ng_cm_s2 = 1e300", "plant.g_cm_s2", 6),
            ("[plant]\npump_a_per_s = 1e-9", "plant.pump_a_per_s", 6),
            ("[plant]\nc_db_cm2 = 1e300", "plant.c_db_cm2", 6),
            (
                "[emulator]\nslow_period_ms = 0",
                "emulator.slow_period_ms",
                6,
            ),
            ("[node]\nslow_period_ms = 0", "node.slow_period_ms", 6),
            ("[node]\ninterlock_cm = 1e300", "node.interlock_cm", 6),
            ("[node]\ninterlock_cm = nan", "node.interlock_cm", 6),
            (
                "[sensors]\nlevel_noise_cm = 1e300",
                "sensors.level_noise_cm",
                6,
            ),
            (
                "[sensors]\nflow_resolution_cm3s = 1e300",
                "sensors.flow_resolution_cm3s",
                6,
            ),
        ] {
            let text = GOOD.replace("seed = 3", &format!("seed = 3\n{insert}"));
            let e = parse(&text).unwrap_err();
            assert_eq!(e.key.as_deref(), Some(key), "{insert}: {e}");
            assert_eq!(e.location.map(|l| l.0), Some(line), "{insert}: {e}");
        }
        for (from, to, key) in [
            (
                "setpoint_cm = 30",
                "setpoint_cm = 30\nkp = 1e300",
                "controller.kp",
            ),
            (
                "setpoint_cm = 30",
                "setpoint_cm = 30\nbias_pct = 1e300",
                "controller.bias_pct",
            ),
            (
                "setpoint_cm = 30",
                "setpoint_cm = 30\ntt_s = 1e300",
                "controller.tt_s",
            ),
        ] {
            let e = parse(&GOOD.replace(from, to)).unwrap_err();
            assert_eq!(e.key.as_deref(), Some(key), "{to}: {e}");
            assert_eq!(e.location.map(|l| l.0), Some(8), "{to}: {e}");
        }
    }
}
