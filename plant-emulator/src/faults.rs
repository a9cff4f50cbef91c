//! Fault schedule: the leak valve (paper eq. (2)), pump degradation and sensor faults.
//!
//! A scenario lists faults as TOML `[[fault]]` tables, each a [`FaultSpec`]. Every fault has a
//! start time `at_s`, an optional linear ramp `ramp_s` over which its magnitude grows from the
//! neutral value (0 for a leak area or a bias, 1 for a gain) to the target, and an optional end
//! `until_s` at which it disappears at once. A [`FaultSchedule`] holds the validated list and
//! answers the fault values at any time, plus the instants where they stop being smooth (for the
//! integrator, see [`FaultSchedule::next_breakpoint_after`]).
//!
//! Several faults of the same kind combine physically: leak areas and biases add (two orifices
//! leak like one of the summed area), gains multiply.
//!
//! ```
//! use plant_emulator::faults::{FaultKind, FaultSchedule, FaultSpec};
//! let spec: FaultSpec = toml::from_str("kind = \"leak\"\nat_s = 100.0\nramp_s = 50.0\narea_cm2 = 0.04").unwrap();
//! let schedule = FaultSchedule::new(vec![spec]).unwrap();
//! assert_eq!(schedule.leak_area_cm2(99.0), 0.0);
//! assert!((schedule.leak_area_cm2(125.0) - 0.02).abs() < 1e-12);
//! assert_eq!(FaultKind::Leak.dbc_code(), 1);
//! ```

use serde::{Deserialize, Serialize};
use tankbench_dbc::msg;
use thiserror::Error;

/// Largest accepted fault time (s): about 31.7 years of simulated time. Larger values are
/// rejected so that time arithmetic stays exact to well below a millisecond.
pub const MAX_FAULT_TIME_S: f64 = 1.0e9;

/// The kinds of fault the emulator can inject (DBC value table `FaultKind` of BenchFaultCmd).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum FaultKind {
    /// Tank 1 drain valve opened: leak orifice of effective area C_dl (cm^2), eq. (2).
    Leak,
    /// Pump degradation: the pump gain K of eq. (1) is multiplied by a factor.
    Pump,
    /// H1 level sensor gain error: measured = gain * true.
    LevelGain,
    /// H1 level sensor offset (cm).
    LevelBias,
    /// Qi flow sensor offset (cm^3/s).
    FlowBias,
}

impl FaultKind {
    /// All kinds, in DBC code order.
    pub const ALL: [FaultKind; 5] = [
        FaultKind::Leak,
        FaultKind::Pump,
        FaultKind::LevelGain,
        FaultKind::LevelBias,
        FaultKind::FlowBias,
    ];

    /// This kind in the DBC value table `FaultKind` (generated from tank.dbc; its "none" is
    /// not a kind).
    pub fn dbc(self) -> msg::FaultKind {
        match self {
            FaultKind::Leak => msg::FaultKind::Leak,
            FaultKind::Pump => msg::FaultKind::Pump,
            FaultKind::LevelGain => msg::FaultKind::LevelGain,
            FaultKind::LevelBias => msg::FaultKind::LevelBias,
            FaultKind::FlowBias => msg::FaultKind::FlowBias,
        }
    }

    /// Code of this kind in the DBC value table `FaultKind`.
    pub fn dbc_code(self) -> u8 {
        self.dbc().raw()
    }

    /// Kind for a DBC `FaultKind` code; `None` for 0 ("none") and unknown codes.
    pub fn from_dbc_code(code: u8) -> Option<FaultKind> {
        FaultKind::ALL.into_iter().find(|k| k.dbc_code() == code)
    }

    /// The name used in scenario files: the DBC value table's label.
    pub fn name(self) -> &'static str {
        self.dbc().label()
    }

    /// The neutral (fault-free) value: 1 for gains, 0 for areas and biases.
    pub fn neutral_value(self) -> f64 {
        match self {
            FaultKind::Pump | FaultKind::LevelGain => 1.0,
            FaultKind::Leak | FaultKind::LevelBias | FaultKind::FlowBias => 0.0,
        }
    }

    /// True for the kinds that change the plant dynamics (leak, pump); the others only
    /// change what the sensors report.
    pub fn affects_dynamics(self) -> bool {
        matches!(self, FaultKind::Leak | FaultKind::Pump)
    }

    /// Name of the [`FaultSpec`] field that carries this kind's magnitude.
    pub fn magnitude_field(self) -> &'static str {
        match self {
            FaultKind::Leak => "area_cm2",
            FaultKind::Pump | FaultKind::LevelGain => "gain",
            FaultKind::LevelBias => "bias_cm",
            FaultKind::FlowBias => "bias_cm3s",
        }
    }

    /// Checks a magnitude for this kind; `Err(requirement)` describes the accepted range.
    fn check_magnitude(self, value: f64) -> Result<(), &'static str> {
        let ok = value.is_finite()
            && match self {
                FaultKind::Leak => (0.0..=MAX_LEAK_AREA_CM2).contains(&value),
                FaultKind::Pump => value > 0.0 && value <= 2.0,
                FaultKind::LevelGain => value > 0.0 && value <= 2.0,
                FaultKind::LevelBias => value.abs() <= MAX_LEVEL_BIAS_CM,
                FaultKind::FlowBias => value.abs() <= MAX_FLOW_BIAS_CM3S,
            };
        if ok {
            Ok(())
        } else {
            Err(match self {
                FaultKind::Leak => "in [0, 100] cm^2",
                FaultKind::Pump | FaultKind::LevelGain => "in (0, 2]",
                FaultKind::LevelBias => "in [-100, 100] cm",
                FaultKind::FlowBias => "in [-300, 300] cm^3/s",
            })
        }
    }
}

/// Largest accepted leak area (cm^2): the whole tank bottom of the default rig.
pub const MAX_LEAK_AREA_CM2: f64 = 100.0;
/// Largest accepted |H1 sensor bias| (cm).
pub const MAX_LEVEL_BIAS_CM: f64 = 100.0;
/// Largest accepted |Qi sensor bias| (cm^3/s).
pub const MAX_FLOW_BIAS_CM3S: f64 = 300.0;

impl std::fmt::Display for FaultKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// An invalid fault: names the fault (its index in the schedule, when known), the field and
/// what is wrong.
#[derive(Clone, Debug, PartialEq, Error)]
pub enum FaultError {
    /// A numeric field is out of its physical range.
    #[error("{at}.{field} must be {requirement}, got {value}")]
    OutOfRange {
        /// Which fault, e.g. `fault[2] (leak)`.
        at: String,
        /// The field at fault, e.g. `area_cm2`.
        field: &'static str,
        /// The accepted range.
        requirement: &'static str,
        /// The offending value.
        value: f64,
    },
    /// The magnitude field this kind needs is missing.
    #[error("{at}.{field} is required for a {kind} fault")]
    MissingField {
        /// Which fault.
        at: String,
        /// The missing field.
        field: &'static str,
        /// The fault kind.
        kind: FaultKind,
    },
    /// A field that belongs to another kind was given (e.g. `bias_cm` on a leak).
    #[error("{at}.{field} does not belong to a {kind} fault (it takes {expected})")]
    ForeignField {
        /// Which fault.
        at: String,
        /// The field that does not belong.
        field: &'static str,
        /// The fault kind.
        kind: FaultKind,
        /// The field this kind takes instead.
        expected: &'static str,
    },
    /// `until_s` is not after `at_s`.
    #[error("{at}.until_s must be > at_s = {at_s}, got {until_s}")]
    EndsBeforeStart {
        /// Which fault.
        at: String,
        /// Start time (s).
        at_s: f64,
        /// End time (s).
        until_s: f64,
    },
}

impl FaultError {
    /// The field at fault, as in the `[[fault]]` table.
    pub fn field(&self) -> &'static str {
        match self {
            FaultError::OutOfRange { field, .. }
            | FaultError::MissingField { field, .. }
            | FaultError::ForeignField { field, .. } => field,
            FaultError::EndsBeforeStart { .. } => "until_s",
        }
    }
}

/// One scheduled fault, as written in a scenario's `[[fault]]` table.
///
/// Exactly the magnitude field of its kind must be given: `area_cm2` for `leak`, `gain` for
/// `pump` and `level_gain`, `bias_cm` for `level_bias`, `bias_cm3s` for `flow_bias`.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct FaultSpec {
    /// What fails.
    pub kind: FaultKind,
    /// Onset time (s of simulated time).
    pub at_s: f64,
    /// Linear ramp duration (s) from the neutral value to the magnitude; 0 = abrupt (default).
    #[serde(default)]
    pub ramp_s: f64,
    /// Time (s) at which the fault disappears at once; `None` = never.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub until_s: Option<f64>,
    /// Leak: effective orifice area C_dl (cm^2) of eq. (2).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub area_cm2: Option<f64>,
    /// Pump: flow factor on the pump gain K (e.g. 0.85); level_gain: H1 sensor gain (e.g. 1.05).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gain: Option<f64>,
    /// Level_bias: H1 sensor offset (cm).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bias_cm: Option<f64>,
    /// Flow_bias: Qi sensor offset (cm^3/s).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bias_cm3s: Option<f64>,
}

impl FaultSpec {
    /// A spec of `kind` starting at `at_s` with the given target `magnitude` (stored in the
    /// field of that kind), no ramp and no end. Not validated: call [`FaultSpec::validate`].
    pub fn new(kind: FaultKind, at_s: f64, magnitude: f64) -> FaultSpec {
        let mut spec = FaultSpec {
            kind,
            at_s,
            ramp_s: 0.0,
            until_s: None,
            area_cm2: None,
            gain: None,
            bias_cm: None,
            bias_cm3s: None,
        };
        *spec.field_mut(kind.magnitude_field()) = Some(magnitude);
        spec
    }

    fn field_mut(&mut self, name: &str) -> &mut Option<f64> {
        match name {
            "area_cm2" => &mut self.area_cm2,
            "gain" => &mut self.gain,
            "bias_cm" => &mut self.bias_cm,
            _ => &mut self.bias_cm3s,
        }
    }

    fn magnitude_fields(&self) -> [(&'static str, Option<f64>); 4] {
        [
            ("area_cm2", self.area_cm2),
            ("gain", self.gain),
            ("bias_cm", self.bias_cm),
            ("bias_cm3s", self.bias_cm3s),
        ]
    }

    /// The target magnitude (value once any ramp is over), or the neutral value if the
    /// magnitude field is missing (which [`FaultSpec::validate`] rejects).
    pub fn magnitude(&self) -> f64 {
        let wanted = self.kind.magnitude_field();
        self.magnitude_fields()
            .into_iter()
            .find(|(name, _)| *name == wanted)
            .and_then(|(_, v)| v)
            .unwrap_or(self.kind.neutral_value())
    }

    /// Checks the spec alone; errors name the field as `fault.<field>`.
    pub fn validate(&self) -> Result<(), FaultError> {
        self.validate_at(&format!("fault ({})", self.kind))
    }

    /// Checks the spec; `at` names the fault in error messages (e.g. `fault[2] (leak)`).
    pub fn validate_at(&self, at: &str) -> Result<(), FaultError> {
        let range = |field, requirement, value| FaultError::OutOfRange {
            at: at.to_owned(),
            field,
            requirement,
            value,
        };
        if !(self.at_s.is_finite() && (0.0..=MAX_FAULT_TIME_S).contains(&self.at_s)) {
            return Err(range("at_s", "in [0, 1e9] s", self.at_s));
        }
        if !(self.ramp_s.is_finite() && (0.0..=MAX_FAULT_TIME_S).contains(&self.ramp_s)) {
            return Err(range("ramp_s", "in [0, 1e9] s", self.ramp_s));
        }
        if let Some(until_s) = self.until_s {
            if !(until_s.is_finite() && until_s <= MAX_FAULT_TIME_S) {
                return Err(range("until_s", "finite and <= 1e9 s", until_s));
            }
            if until_s <= self.at_s {
                return Err(FaultError::EndsBeforeStart {
                    at: at.to_owned(),
                    at_s: self.at_s,
                    until_s,
                });
            }
        }
        let wanted = self.kind.magnitude_field();
        for (field, value) in self.magnitude_fields() {
            match (field == wanted, value) {
                (true, None) => {
                    return Err(FaultError::MissingField {
                        at: at.to_owned(),
                        field,
                        kind: self.kind,
                    });
                }
                (true, Some(v)) => {
                    self.kind
                        .check_magnitude(v)
                        .map_err(|requirement| range(field, requirement, v))?;
                }
                (false, Some(_)) => {
                    return Err(FaultError::ForeignField {
                        at: at.to_owned(),
                        field,
                        kind: self.kind,
                        expected: wanted,
                    });
                }
                (false, None) => {}
            }
        }
        Ok(())
    }

    /// True if the fault has started and not ended at `t_s` (its value may still be ramping).
    pub fn is_active(&self, t_s: f64) -> bool {
        t_s >= self.at_s && self.until_s.is_none_or(|until| t_s < until)
    }

    /// The fault's value at `t_s`: neutral before `at_s` and from `until_s` on, the target
    /// magnitude after the ramp, linear in between.
    pub fn value_at(&self, t_s: f64) -> f64 {
        let neutral = self.kind.neutral_value();
        if !self.is_active(t_s) {
            return neutral;
        }
        let elapsed_s = t_s - self.at_s;
        let fraction = if self.ramp_s > 0.0 && elapsed_s < self.ramp_s {
            elapsed_s / self.ramp_s
        } else {
            1.0
        };
        neutral + fraction * (self.magnitude() - neutral)
    }

    /// The instants (s) where this fault's value is not smooth: onset, ramp end, end.
    pub fn breakpoints(&self) -> impl Iterator<Item = f64> + '_ {
        let ramp_end = (self.ramp_s > 0.0).then_some(self.at_s + self.ramp_s);
        std::iter::once(self.at_s)
            .chain(ramp_end)
            .chain(self.until_s)
    }
}

/// A fault to inject now (e.g. from a BenchFaultCmd frame): kind, target magnitude and ramp.
///
/// Built only through [`Fault::new`], which validates, so a `Fault` is always physical.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Fault {
    kind: FaultKind,
    magnitude: f64,
    ramp_s: f64,
}

impl Fault {
    /// A validated fault: `magnitude` is the leak area (cm^2), the pump or level gain factor,
    /// the level bias (cm) or the flow bias (cm^3/s), as in BenchFaultCmd.FaultMagnitude.
    pub fn new(kind: FaultKind, magnitude: f64, ramp_s: f64) -> Result<Fault, FaultError> {
        let mut spec = FaultSpec::new(kind, 0.0, magnitude);
        spec.ramp_s = ramp_s;
        spec.validate_at(&format!("injected fault ({kind})"))?;
        Ok(Fault {
            kind,
            magnitude,
            ramp_s,
        })
    }

    /// The fault kind.
    pub fn kind(&self) -> FaultKind {
        self.kind
    }

    /// The target magnitude.
    pub fn magnitude(&self) -> f64 {
        self.magnitude
    }

    /// The ramp duration (s).
    pub fn ramp_s(&self) -> f64 {
        self.ramp_s
    }

    /// The spec of this fault starting at `at_s`, without end.
    pub fn to_spec(&self, at_s: f64) -> FaultSpec {
        let mut spec = FaultSpec::new(self.kind, at_s, self.magnitude);
        spec.ramp_s = self.ramp_s;
        spec
    }
}

/// The value of one active fault at some instant (for the ground-truth frames).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ActiveFault {
    /// The fault kind.
    pub kind: FaultKind,
    /// Its current value (ramped).
    pub value: f64,
}

/// A validated list of faults, queried by time.
///
/// Deserializes from a list of [`FaultSpec`] (a scenario's `[[fault]]` array) and validates on
/// the way in.
#[derive(Clone, Debug, Default, PartialEq, Deserialize, Serialize)]
#[serde(try_from = "Vec<FaultSpec>", into = "Vec<FaultSpec>")]
pub struct FaultSchedule {
    specs: Vec<FaultSpec>,
}

impl TryFrom<Vec<FaultSpec>> for FaultSchedule {
    type Error = FaultError;
    fn try_from(specs: Vec<FaultSpec>) -> Result<Self, Self::Error> {
        FaultSchedule::new(specs)
    }
}

impl From<FaultSchedule> for Vec<FaultSpec> {
    fn from(schedule: FaultSchedule) -> Self {
        schedule.specs
    }
}

impl FaultSchedule {
    /// An empty schedule (no faults, ever).
    pub fn empty() -> FaultSchedule {
        FaultSchedule::default()
    }

    /// Validates every spec; errors name the fault as `fault[i] (kind)` and the field.
    pub fn new(specs: Vec<FaultSpec>) -> Result<FaultSchedule, FaultError> {
        for (i, spec) in specs.iter().enumerate() {
            spec.validate_at(&format!("fault[{i}] ({})", spec.kind))?;
        }
        Ok(FaultSchedule { specs })
    }

    /// The specs, in insertion order.
    pub fn specs(&self) -> &[FaultSpec] {
        &self.specs
    }

    /// True if no fault is scheduled.
    pub fn is_empty(&self) -> bool {
        self.specs.is_empty()
    }

    /// Adds `fault` starting at `at_s` (no end).
    pub fn inject(&mut self, fault: Fault, at_s: f64) {
        self.specs.push(fault.to_spec(at_s));
    }

    /// Ends, at `t_s`, every fault of `kind` that has started by `t_s` and would still be
    /// present then. Faults scheduled to start after `t_s` are kept.
    pub fn clear(&mut self, kind: FaultKind, t_s: f64) {
        self.specs.retain_mut(|spec| {
            let present = spec.kind == kind
                && spec.at_s <= t_s
                && spec.until_s.is_none_or(|until| until > t_s);
            if !present {
                return true;
            }
            if spec.at_s == t_s {
                // Cleared at its very onset: it never acts, drop it.
                return false;
            }
            spec.until_s = Some(t_s);
            true
        });
    }

    /// Drops the faults that ended at or before `t_s` (they no longer affect any time >= `t_s`),
    /// so that a long run with many inject/clear commands keeps bounded memory.
    pub fn prune_ended(&mut self, t_s: f64) {
        self.specs
            .retain(|s| s.until_s.is_none_or(|until| until > t_s));
    }

    fn combined(&self, kind: FaultKind, t_s: f64) -> f64 {
        let mut value = kind.neutral_value();
        for spec in self.specs.iter().filter(|s| s.kind == kind) {
            let v = spec.value_at(t_s);
            match kind {
                FaultKind::Pump | FaultKind::LevelGain => value *= v,
                FaultKind::Leak | FaultKind::LevelBias | FaultKind::FlowBias => value += v,
            }
        }
        value
    }

    /// The value of `kind` at `t_s` (all faults of that kind combined; neutral if none).
    pub fn value(&self, kind: FaultKind, t_s: f64) -> f64 {
        self.combined(kind, t_s)
    }

    /// Total leak orifice area C_dl (cm^2) at `t_s`, eq. (2).
    pub fn leak_area_cm2(&self, t_s: f64) -> f64 {
        self.combined(FaultKind::Leak, t_s)
    }

    /// Factor on the pump gain K at `t_s` (1 = healthy).
    pub fn pump_gain(&self, t_s: f64) -> f64 {
        self.combined(FaultKind::Pump, t_s)
    }

    /// H1 sensor gain at `t_s` (1 = healthy).
    pub fn level_gain(&self, t_s: f64) -> f64 {
        self.combined(FaultKind::LevelGain, t_s)
    }

    /// H1 sensor offset (cm) at `t_s`.
    pub fn level_bias_cm(&self, t_s: f64) -> f64 {
        self.combined(FaultKind::LevelBias, t_s)
    }

    /// Qi sensor offset (cm^3/s) at `t_s`.
    pub fn flow_bias_cm3s(&self, t_s: f64) -> f64 {
        self.combined(FaultKind::FlowBias, t_s)
    }

    /// (leak area C_dl in cm^2, pump factor) at `t_s` in one pass: the two values the plant
    /// dynamics need, as [`FaultSchedule::leak_area_cm2`] and [`FaultSchedule::pump_gain`].
    pub fn dynamics_at(&self, t_s: f64) -> (f64, f64) {
        let mut leak_area_cm2 = 0.0;
        let mut pump_gain = 1.0;
        for spec in &self.specs {
            match spec.kind {
                FaultKind::Leak => leak_area_cm2 += spec.value_at(t_s),
                FaultKind::Pump => pump_gain *= spec.value_at(t_s),
                _ => {}
            }
        }
        (leak_area_cm2, pump_gain)
    }

    /// The faults active at `t_s` with their current values, in insertion order.
    pub fn active_at(&self, t_s: f64) -> impl Iterator<Item = ActiveFault> + '_ {
        self.specs
            .iter()
            .filter(move |s| s.is_active(t_s))
            .map(move |s| ActiveFault {
                kind: s.kind,
                value: s.value_at(t_s),
            })
    }

    /// All breakpoints (onsets, ramp ends, ends) of all faults, unsorted.
    pub fn breakpoints(&self) -> impl Iterator<Item = f64> + '_ {
        self.specs.iter().flat_map(FaultSpec::breakpoints)
    }

    /// The earliest breakpoint strictly after `t_s` of the faults that change the plant
    /// dynamics (leak, pump), or `None`. The integrator never steps across one.
    pub fn next_breakpoint_after(&self, t_s: f64) -> Option<f64> {
        self.specs
            .iter()
            .filter(|s| s.kind.affects_dynamics())
            .flat_map(FaultSpec::breakpoints)
            .filter(|&b| b > t_s)
            .reduce(f64::min)
    }

    /// True if a leak or pump fault is ramping somewhere inside the open interval
    /// (`t0_s`, `t1_s`), i.e. the dynamics' fault values are not constant there.
    pub fn dynamics_ramping_within(&self, t0_s: f64, t1_s: f64) -> bool {
        self.specs.iter().any(|s| {
            s.kind.affects_dynamics()
                && s.ramp_s > 0.0
                && s.at_s < t1_s
                && s.at_s + s.ramp_s > t0_s
                && s.until_s.is_none_or(|until| until > t0_s)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn leak(at_s: f64, ramp_s: f64, area_cm2: f64) -> FaultSpec {
        let mut s = FaultSpec::new(FaultKind::Leak, at_s, area_cm2);
        s.ramp_s = ramp_s;
        s
    }

    #[test]
    fn dbc_codes_match_the_dbc_value_table() {
        // VAL_ 768 FaultKind 0 "none" 1 "leak" 2 "pump" 3 "level_gain" 4 "level_bias" 5 "flow_bias"
        let dbc = include_str!("../../dbc/tank.dbc");
        let line = dbc
            .lines()
            .find(|l| l.starts_with("VAL_ 768 FaultKind"))
            .expect("value table present in dbc/tank.dbc");
        for kind in FaultKind::ALL {
            let entry = format!("{} \"{}\"", kind.dbc_code(), kind.name());
            assert!(line.contains(&entry), "{entry} not in {line}");
            assert_eq!(FaultKind::from_dbc_code(kind.dbc_code()), Some(kind));
        }
        assert_eq!(FaultKind::from_dbc_code(0), None);
        assert_eq!(FaultKind::from_dbc_code(6), None);
    }

    #[test]
    fn toml_fault_list_deserializes_and_names_kinds_in_snake_case() {
        #[derive(Deserialize)]
        struct Scenario {
            fault: FaultSchedule,
        }
        let text = r#"
            [[fault]]
            kind = "leak"
            at_s = 600.0
            ramp_s = 120.0
            area_cm2 = 0.05
            [[fault]]
            kind = "level_gain"
            at_s = 10.0
            until_s = 20.0
            gain = 1.05
            [[fault]]
            kind = "flow_bias"
            at_s = 5.0
            bias_cm3s = -2.0
        "#;
        let s: Scenario = toml::from_str(text).unwrap();
        assert_eq!(s.fault.specs().len(), 3);
        assert_eq!(s.fault.specs()[0].ramp_s, 120.0);
        assert_eq!(s.fault.specs()[2].ramp_s, 0.0);
        assert_eq!(s.fault.level_gain(15.0), 1.05);
        assert_eq!(s.fault.level_gain(20.0), 1.0);
        assert_eq!(s.fault.flow_bias_cm3s(5.0), -2.0);
        assert_eq!(s.fault.flow_bias_cm3s(4.999), 0.0);
        // Round trip through TOML.
        #[derive(Serialize)]
        struct Out<'a> {
            fault: &'a FaultSchedule,
        }
        let back = toml::to_string(&Out { fault: &s.fault }).unwrap();
        let again: Scenario = toml::from_str(&back).unwrap();
        assert_eq!(again.fault, s.fault);
    }

    #[test]
    fn toml_rejects_unknown_field_and_invalid_fault_naming_the_field() {
        let unknown: Result<FaultSpec, _> =
            toml::from_str("kind = \"leak\"\nat_s = 1.0\narea_cm2 = 0.1\nsize = 3");
        assert!(unknown.unwrap_err().to_string().contains("size"));

        #[derive(Debug, Deserialize)]
        #[allow(dead_code)]
        struct Scenario {
            fault: FaultSchedule,
        }
        let bad = "[[fault]]\nkind = \"leak\"\nat_s = 1.0\narea_cm2 = 0.1\n\
                   [[fault]]\nkind = \"pump\"\nat_s = 1.0\ngain = 3.0\n";
        let msg = toml::from_str::<Scenario>(bad).unwrap_err().to_string();
        assert!(
            msg.contains("fault[1] (pump).gain must be in (0, 2], got 3"),
            "{msg}"
        );
    }

    #[test]
    fn validation_errors_name_the_field() {
        let mut s = leak(10.0, 0.0, -0.1);
        assert_eq!(
            s.validate().unwrap_err().to_string(),
            "fault (leak).area_cm2 must be in [0, 100] cm^2, got -0.1"
        );
        s.area_cm2 = Some(0.1);
        s.bias_cm = Some(1.0);
        assert_eq!(
            s.validate().unwrap_err().to_string(),
            "fault (leak).bias_cm does not belong to a leak fault (it takes area_cm2)"
        );
        let mut p = FaultSpec::new(FaultKind::Pump, 0.0, 0.85);
        p.gain = None;
        assert_eq!(
            p.validate().unwrap_err().to_string(),
            "fault (pump).gain is required for a pump fault"
        );
        let mut p = FaultSpec::new(FaultKind::Pump, 0.0, 0.0);
        assert!(
            p.validate()
                .unwrap_err()
                .to_string()
                .contains(".gain must be in (0, 2]")
        );
        p.gain = Some(0.85);
        p.ramp_s = -1.0;
        assert!(
            p.validate()
                .unwrap_err()
                .to_string()
                .contains(".ramp_s must be")
        );
        p.ramp_s = 0.0;
        p.at_s = f64::NAN;
        assert!(
            p.validate()
                .unwrap_err()
                .to_string()
                .contains(".at_s must be")
        );
        p.at_s = 5.0;
        p.until_s = Some(5.0);
        assert!(
            p.validate()
                .unwrap_err()
                .to_string()
                .contains(".until_s must be > at_s")
        );
        let g = FaultSpec::new(FaultKind::LevelGain, 0.0, f64::INFINITY);
        assert!(
            g.validate()
                .unwrap_err()
                .to_string()
                .contains(".gain must be")
        );
        let b = FaultSpec::new(FaultKind::FlowBias, 0.0, 400.0);
        assert!(
            b.validate()
                .unwrap_err()
                .to_string()
                .contains(".bias_cm3s must be")
        );
        let err = FaultSchedule::new(vec![leak(0.0, 0.0, 0.1), leak(0.0, 0.0, 200.0)]).unwrap_err();
        assert!(
            err.to_string().starts_with("fault[1] (leak).area_cm2"),
            "{err}"
        );
        assert!(Fault::new(FaultKind::Leak, -1.0, 0.0).is_err());
        assert!(Fault::new(FaultKind::LevelBias, 2.0, 0.0).is_ok());
    }

    #[test]
    fn leak_ramps_linearly_from_zero_to_area_then_holds() {
        let s = FaultSchedule::new(vec![leak(100.0, 50.0, 0.04)]).unwrap();
        assert_eq!(s.leak_area_cm2(0.0), 0.0);
        assert_eq!(s.leak_area_cm2(100.0), 0.0);
        assert!((s.leak_area_cm2(110.0) - 0.008).abs() < 1e-15);
        assert!((s.leak_area_cm2(137.5) - 0.03).abs() < 1e-15);
        assert_eq!(s.leak_area_cm2(150.0), 0.04);
        assert_eq!(s.leak_area_cm2(1e6), 0.04);
    }

    #[test]
    fn gain_ramps_from_one_and_gains_multiply_while_biases_add() {
        let mut p = FaultSpec::new(FaultKind::Pump, 0.0, 0.8);
        p.ramp_s = 10.0;
        let q = FaultSpec::new(FaultKind::Pump, 0.0, 0.5);
        let b1 = FaultSpec::new(FaultKind::LevelBias, 0.0, 1.0);
        let b2 = FaultSpec::new(FaultKind::LevelBias, 0.0, -0.25);
        let s = FaultSchedule::new(vec![p, q, b1, b2]).unwrap();
        assert!((s.pump_gain(5.0) - 0.9 * 0.5).abs() < 1e-15);
        assert!((s.pump_gain(20.0) - 0.4).abs() < 1e-15);
        assert_eq!(s.level_bias_cm(1.0), 0.75);
        assert_eq!(s.level_gain(1.0), 1.0);
        assert_eq!(s.active_at(1.0).count(), 4);
    }

    #[test]
    fn inject_then_clear_ends_the_fault_and_prune_bounds_memory() {
        let mut s = FaultSchedule::empty();
        for i in 0..1000 {
            let t = f64::from(i) * 10.0;
            s.inject(Fault::new(FaultKind::Leak, 0.1, 0.0).unwrap(), t);
            assert_eq!(s.leak_area_cm2(t + 1.0), 0.1);
            s.clear(FaultKind::Leak, t + 5.0);
            assert_eq!(s.leak_area_cm2(t + 5.0), 0.0);
            s.prune_ended(t + 5.0);
        }
        assert!(s.is_empty());
        // Clearing at the very onset instant removes the fault.
        s.inject(Fault::new(FaultKind::Pump, 0.5, 0.0).unwrap(), 3.0);
        s.clear(FaultKind::Pump, 3.0);
        assert!(s.is_empty());
        // A future fault survives a clear before its onset.
        s.inject(Fault::new(FaultKind::Pump, 0.5, 0.0).unwrap(), 30.0);
        s.clear(FaultKind::Pump, 20.0);
        assert_eq!(s.pump_gain(31.0), 0.5);
    }

    #[test]
    fn next_breakpoint_ignores_sensor_faults_and_sees_ramp_end_and_until() {
        let mut l = leak(100.0, 50.0, 0.04);
        l.until_s = Some(400.0);
        let g = FaultSpec::new(FaultKind::LevelGain, 10.0, 1.1);
        let s = FaultSchedule::new(vec![l, g]).unwrap();
        assert_eq!(s.next_breakpoint_after(0.0), Some(100.0));
        assert_eq!(s.next_breakpoint_after(100.0), Some(150.0));
        assert_eq!(s.next_breakpoint_after(150.0), Some(400.0));
        assert_eq!(s.next_breakpoint_after(400.0), None);
        assert!(s.dynamics_ramping_within(120.0, 130.0));
        assert!(!s.dynamics_ramping_within(150.0, 160.0));
        assert!(!s.dynamics_ramping_within(0.0, 100.0));
        assert_eq!(s.breakpoints().count(), 4);
    }

    proptest! {
        #[test]
        fn leak_value_stays_between_zero_and_area(
            at_s in 0.0..1000.0f64, ramp_s in 0.0..500.0f64,
            area in 0.0..1.0f64, t in -10.0..2000.0f64,
        ) {
            let s = FaultSchedule::new(vec![leak(at_s, ramp_s, area)]).unwrap();
            let v = s.leak_area_cm2(t);
            prop_assert!((0.0..=area).contains(&v));
            if t >= at_s + ramp_s { prop_assert_eq!(v, area); }
            if t < at_s { prop_assert_eq!(v, 0.0); }
        }

        #[test]
        fn dbc_code_round_trips_for_every_byte(code in any::<u8>()) {
            match FaultKind::from_dbc_code(code) {
                Some(k) => prop_assert_eq!(k.dbc_code(), code),
                None => prop_assert!(code == 0 || code > 5),
            }
        }
    }
}
