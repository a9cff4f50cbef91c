//! Roles: which DBC signal carries which quantity of the tank rig, with its unit conversion.
//!
//! The nodes never hard-code a CAN ID: the plant emulator writes the sensor roles and reads the
//! pump command, the diag node reads the sensor roles and writes the pump command, each through
//! the signal bound here, looked up by message and signal name in the bus's DBC. The bundled
//! `dbc/tank.dbc` bus is [`RoleBindings::default`]; a rig with its own DBC binds its own signals
//! (a rig profile's `[roles]` table), e.g.
//!
//! ```toml
//! [roles.h1_cm]
//! message = "TankLevels"
//! signal = "Level1_mm"
//! scale = 0.1              # mm -> cm: bench value = scale * DBC value + offset
//! ```
//!
//! Rules (checked by [`ResolvedRoles::resolve`], errors name the role):
//! - `h1_cm` and `pump_cmd_pct` are required; every other role is absent unless bound;
//! - the pump command's extras (`ctrl_mode`, `interlock`, `sensor_timeout`, `cmd_seq`) live in
//!   the pump command's message; `level_seq`/`level_status` in H1's message, `flow_seq`/
//!   `flow_status` in Qi's message;
//! - no message carries both a sensor role and the pump command (they go opposite ways);
//! - `scale` is finite and non-zero, `offset` finite.
//!
//! End-to-end protection ([`crate::e2e`]) is bound the same way: `level_crc`, `flow_crc` and
//! `cmd_crc` name the CRC signal of H1's, Qi's and the pump command's message with the
//! message's data ID, and protect that message with its counter (`level_seq`, `flow_seq`,
//! `cmd_seq`, which must be bound):
//!
//! ```toml
//! [roles.level_crc]
//! message = "PlantLevels"
//! signal = "LevelCrc"
//! data_id = 0x0100
//! ```
//!
//! A rig without them runs unprotected; the bundled bus protects all three messages.

use serde::{Deserialize, Serialize};

use crate::CanFrame;
use crate::e2e::E2eProtection;
use crate::generic::{Database, DbcError, DecodeError, MessageDef, SignalBinding};

/// A signal named by message and signal, with a linear conversion to the bench's unit:
/// `bench_value = scale * dbc_value + offset` (and the inverse on output).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SignalRef {
    pub message: String,
    pub signal: String,
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub scale: f64,
    #[serde(default, skip_serializing_if = "is_zero")]
    pub offset: f64,
}

fn one() -> f64 {
    1.0
}
fn is_one(x: &f64) -> bool {
    *x == 1.0
}
fn is_zero(x: &f64) -> bool {
    *x == 0.0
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

/// The CRC signal of an end-to-end protected message, with the message's data ID
/// ([`crate::e2e`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CrcRef {
    pub message: String,
    pub signal: String,
    /// The 16-bit data ID the CRC covers (not sent): distinct for every protected message.
    pub data_id: u16,
}

impl CrcRef {
    /// The CRC `signal` of `message` with `data_id`.
    pub fn new(message: &str, signal: &str, data_id: u16) -> Self {
        CrcRef {
            message: message.into(),
            signal: signal.into(),
            data_id,
        }
    }
}

/// Which signal carries each role. Without a `[roles]` table: the bundled tank.dbc signals
/// ([`RoleBindings::default`]). A `[roles]` table replaces them all.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RoleBindings {
    /// Level of tank 1, cm (required: the controlled variable). Its message paces the loop.
    pub h1_cm: SignalRef,
    /// Level of tank 2, cm.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub h2_cm: Option<SignalRef>,
    /// Inflow (pump discharge), cm^3/s (the diagnosis needs it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub qi_cm3s: Option<SignalRef>,
    /// Sample counter of the level message.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub level_seq: Option<SignalRef>,
    /// Level sensor status (0 ok, 1 overflow).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub level_status: Option<SignalRef>,
    /// Sample counter of the inflow message.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub flow_seq: Option<SignalRef>,
    /// Inflow sensor status.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub flow_status: Option<SignalRef>,
    /// The pump command, %.
    pub pump_cmd_pct: SignalRef,
    /// Controller mode code (tank.dbc CtrlMode).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ctrl_mode: Option<SignalRef>,
    /// 1 while the overfill interlock holds the pump off.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub interlock: Option<SignalRef>,
    /// 1 while the level sensor is silent (safe state).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sensor_timeout: Option<SignalRef>,
    /// Counter of the pump command message.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cmd_seq: Option<SignalRef>,
    /// E2E CRC of H1's message (its counter is `level_seq`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub level_crc: Option<CrcRef>,
    /// E2E CRC of Qi's message (its counter is `flow_seq`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub flow_crc: Option<CrcRef>,
    /// E2E CRC of the pump command's message (its counter is `cmd_seq`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cmd_crc: Option<CrcRef>,
}

impl Default for RoleBindings {
    fn default() -> Self {
        RoleBindings {
            h1_cm: SignalRef::new("PlantLevels", "H1_cm"),
            h2_cm: Some(SignalRef::new("PlantLevels", "H2_cm")),
            qi_cm3s: Some(SignalRef::new("PlantInflow", "Qi_cm3s")),
            level_seq: Some(SignalRef::new("PlantLevels", "LevelSeq")),
            level_status: Some(SignalRef::new("PlantLevels", "LevelStatus")),
            flow_seq: Some(SignalRef::new("PlantInflow", "FlowSeq")),
            flow_status: Some(SignalRef::new("PlantInflow", "FlowStatus")),
            pump_cmd_pct: SignalRef::new("PumpCmd", "PumpCmd_pct"),
            ctrl_mode: Some(SignalRef::new("PumpCmd", "CtrlMode")),
            interlock: Some(SignalRef::new("PumpCmd", "Interlock")),
            sensor_timeout: Some(SignalRef::new("PumpCmd", "SensorTimeout")),
            cmd_seq: Some(SignalRef::new("PumpCmd", "CmdSeq")),
            level_crc: Some(CrcRef::new("PlantLevels", "LevelCrc", 0x0100)),
            flow_crc: Some(CrcRef::new("PlantInflow", "FlowCrc", 0x0101)),
            cmd_crc: Some(CrcRef::new("PumpCmd", "CmdCrc", 0x0200)),
        }
    }
}

/// Why role bindings do not fit a DBC. Every variant names the role.
#[derive(Debug, thiserror::Error)]
pub enum RoleError {
    /// The message or signal is not in the DBC.
    #[error("roles.{role}: {source}")]
    Lookup {
        role: &'static str,
        #[source]
        source: DbcError,
    },
    /// The binding breaks one of the rules of this module.
    #[error("roles.{role}: {reason}")]
    Shape { role: &'static str, reason: String },
}

impl RoleError {
    /// The role named.
    pub fn role(&self) -> &'static str {
        match self {
            RoleError::Lookup { role, .. } | RoleError::Shape { role, .. } => role,
        }
    }
}

/// A role resolved against a DBC, with its unit conversion.
#[derive(Clone, Debug)]
pub struct Bound {
    pub binding: SignalBinding,
    pub scale: f64,
    pub offset: f64,
}

impl Bound {
    fn resolve(db: &Database, role: &'static str, r: &SignalRef) -> Result<Bound, RoleError> {
        if !(r.scale.is_finite() && r.scale != 0.0 && r.offset.is_finite()) {
            return Err(RoleError::Shape {
                role,
                reason: format!(
                    "scale must be finite and non-zero, offset finite (got {}, {})",
                    r.scale, r.offset
                ),
            });
        }
        let binding = db
            .signal(&r.message, &r.signal)
            .map_err(|source| RoleError::Lookup { role, source })?;
        Ok(Bound {
            binding,
            scale: r.scale,
            offset: r.offset,
        })
    }

    /// The value in the bench's unit, if `frame` is this signal's message.
    #[inline]
    pub fn read(&self, frame: &CanFrame) -> Option<Result<f64, DecodeError>> {
        if !self.binding.matches(frame) {
            return None;
        }
        Some(
            self.binding
                .decode(frame)
                .map(|v| self.scale * v + self.offset),
        )
    }

    /// Writes a value given in the bench's unit into `data` (round, saturate to the DBC range).
    #[inline]
    pub fn write(&self, value: f64, data: &mut [u8; 8]) {
        self.binding
            .encode_into((value - self.offset) / self.scale, data);
    }

    /// True when this role lives in the message `(id, extended)`.
    pub fn in_message(&self, id: u32, extended: bool) -> bool {
        self.binding.id() == id && self.binding.extended() == extended
    }
}

/// A message the emulator sends, with the sensor roles it carries.
#[derive(Clone, Debug)]
pub struct SensorMessage {
    /// An all-zero frame of the message (ID, DLC) that each sample is written into.
    pub template: CanFrame,
    /// The message name.
    pub name: String,
}

/// Every role resolved against one DBC.
#[derive(Clone, Debug)]
pub struct ResolvedRoles {
    pub h1_cm: Bound,
    pub h2_cm: Option<Bound>,
    pub qi_cm3s: Option<Bound>,
    pub level_seq: Option<Bound>,
    pub level_status: Option<Bound>,
    pub flow_seq: Option<Bound>,
    pub flow_status: Option<Bound>,
    pub pump_cmd_pct: Bound,
    pub ctrl_mode: Option<Bound>,
    pub interlock: Option<Bound>,
    pub sensor_timeout: Option<Bound>,
    pub cmd_seq: Option<Bound>,
    /// E2E protection of H1's, Qi's and the pump command's message, when bound.
    pub level_e2e: Option<E2eProtection>,
    pub flow_e2e: Option<E2eProtection>,
    pub cmd_e2e: Option<E2eProtection>,
    /// The messages carrying sensor roles, H1's first, then in role order.
    pub sensor_messages: Vec<SensorMessage>,
}

/// The E2E protection a CRC role binds, with its message's counter `seq` (role `seq_role`).
fn e2e(
    db: &Database,
    role: &'static str,
    crc: &Option<CrcRef>,
    seq: Option<&Bound>,
    seq_role: &str,
) -> Result<Option<E2eProtection>, RoleError> {
    let Some(c) = crc else { return Ok(None) };
    let binding = db
        .signal(&c.message, &c.signal)
        .map_err(|source| RoleError::Lookup { role, source })?;
    let Some(seq) = seq else {
        return Err(RoleError::Shape {
            role,
            reason: format!("needs the counter role {seq_role}, which is not bound"),
        });
    };
    if !seq.in_message(binding.id(), binding.extended()) {
        return Err(RoleError::Shape {
            role,
            reason: format!(
                "must be a signal of {seq_role}'s message {} (it is in {})",
                seq.binding.message(),
                binding.message()
            ),
        });
    }
    if seq.scale != 1.0 || seq.offset != 0.0 {
        return Err(RoleError::Shape {
            role,
            reason: format!(
                "the counter {seq_role} must have no unit conversion (scale 1, offset 0)"
            ),
        });
    }
    E2eProtection::new(&seq.binding, &binding, c.data_id)
        .map(Some)
        .map_err(|reason| RoleError::Shape { role, reason })
}

fn template(m: &MessageDef) -> CanFrame {
    CanFrame {
        id: m.id,
        extended: m.extended,
        rtr: false,
        error: false,
        dlc: m.dlc.min(8),
        data: [0; 8],
    }
}

impl ResolvedRoles {
    /// Resolve every role against `db` and check the rules of this module.
    pub fn resolve(db: &Database, b: &RoleBindings) -> Result<Self, RoleError> {
        let opt = |role: &'static str, r: &Option<SignalRef>| -> Result<Option<Bound>, RoleError> {
            r.as_ref().map(|r| Bound::resolve(db, role, r)).transpose()
        };
        let h1 = Bound::resolve(db, "h1_cm", &b.h1_cm)?;
        let qi = opt("qi_cm3s", &b.qi_cm3s)?;
        let pump = Bound::resolve(db, "pump_cmd_pct", &b.pump_cmd_pct)?;
        let same = |role: &'static str,
                    x: Option<Bound>,
                    home: Option<&Bound>,
                    home_role: &str|
         -> Result<Option<Bound>, RoleError> {
            if let Some(x) = &x {
                let ok = home.is_some_and(|h| x.in_message(h.binding.id(), h.binding.extended()));
                if !ok {
                    return Err(RoleError::Shape {
                        role,
                        reason: match home {
                            Some(h) => format!(
                                "must be a signal of {home_role}'s message {} (it is in {})",
                                h.binding.message(),
                                x.binding.message()
                            ),
                            None => format!("needs the role {home_role}, which is not bound"),
                        },
                    });
                }
            }
            Ok(x)
        };
        let r = ResolvedRoles {
            h2_cm: opt("h2_cm", &b.h2_cm)?,
            level_seq: same(
                "level_seq",
                opt("level_seq", &b.level_seq)?,
                Some(&h1),
                "h1_cm",
            )?,
            level_status: same(
                "level_status",
                opt("level_status", &b.level_status)?,
                Some(&h1),
                "h1_cm",
            )?,
            flow_seq: same(
                "flow_seq",
                opt("flow_seq", &b.flow_seq)?,
                qi.as_ref(),
                "qi_cm3s",
            )?,
            flow_status: same(
                "flow_status",
                opt("flow_status", &b.flow_status)?,
                qi.as_ref(),
                "qi_cm3s",
            )?,
            ctrl_mode: same(
                "ctrl_mode",
                opt("ctrl_mode", &b.ctrl_mode)?,
                Some(&pump),
                "pump_cmd_pct",
            )?,
            interlock: same(
                "interlock",
                opt("interlock", &b.interlock)?,
                Some(&pump),
                "pump_cmd_pct",
            )?,
            sensor_timeout: same(
                "sensor_timeout",
                opt("sensor_timeout", &b.sensor_timeout)?,
                Some(&pump),
                "pump_cmd_pct",
            )?,
            cmd_seq: same(
                "cmd_seq",
                opt("cmd_seq", &b.cmd_seq)?,
                Some(&pump),
                "pump_cmd_pct",
            )?,
            h1_cm: h1,
            qi_cm3s: qi,
            pump_cmd_pct: pump,
            level_e2e: None,
            flow_e2e: None,
            cmd_e2e: None,
            sensor_messages: Vec::new(),
        };
        let mut r = r;
        r.level_e2e = e2e(
            db,
            "level_crc",
            &b.level_crc,
            r.level_seq.as_ref(),
            "level_seq",
        )?;
        r.flow_e2e = e2e(db, "flow_crc", &b.flow_crc, r.flow_seq.as_ref(), "flow_seq")?;
        r.cmd_e2e = e2e(db, "cmd_crc", &b.cmd_crc, r.cmd_seq.as_ref(), "cmd_seq")?;
        if let (Some(l), Some(f)) = (&r.level_e2e, &r.flow_e2e)
            && l.message() == f.message()
        {
            return Err(RoleError::Shape {
                role: "flow_crc",
                reason: format!(
                    "{} is protected by level_crc already (H1 and Qi share it): bind one CRC",
                    f.message()
                ),
            });
        }
        let ids = [
            ("level_crc", &r.level_e2e),
            ("flow_crc", &r.flow_e2e),
            ("cmd_crc", &r.cmd_e2e),
        ];
        for (i, (role, a)) in ids.iter().enumerate() {
            for (other, b) in &ids[..i] {
                if let (Some(a), Some(b)) = (a, b)
                    && a.data_id() == b.data_id()
                {
                    return Err(RoleError::Shape {
                        role,
                        reason: format!(
                            "data_id 0x{:04X} is {other}'s too: every protected message needs its own",
                            a.data_id()
                        ),
                    });
                }
            }
        }
        for (role, s) in r.sensor_roles() {
            if s.in_message(
                r.pump_cmd_pct.binding.id(),
                r.pump_cmd_pct.binding.extended(),
            ) {
                return Err(RoleError::Shape {
                    role,
                    reason: format!(
                        "message {} carries the pump command too; sensors and the command go opposite ways",
                        s.binding.message()
                    ),
                });
            }
        }
        let mut msgs: Vec<SensorMessage> = Vec::new();
        for (_, s) in r.sensor_roles() {
            let (id, ext) = (s.binding.id(), s.binding.extended());
            if !msgs
                .iter()
                .any(|m| m.template.id == id && m.template.extended == ext)
                && let Some(m) = db.message_by_id(id, ext)
            {
                msgs.push(SensorMessage {
                    template: template(m),
                    name: m.name.clone(),
                });
            }
        }
        r.sensor_messages = msgs;
        Ok(r)
    }

    /// The sensor roles that are bound, H1 first.
    pub fn sensor_roles(&self) -> impl Iterator<Item = (&'static str, &Bound)> {
        [
            ("h1_cm", Some(&self.h1_cm)),
            ("h2_cm", self.h2_cm.as_ref()),
            ("qi_cm3s", self.qi_cm3s.as_ref()),
            ("level_seq", self.level_seq.as_ref()),
            ("level_status", self.level_status.as_ref()),
            ("flow_seq", self.flow_seq.as_ref()),
            ("flow_status", self.flow_status.as_ref()),
        ]
        .into_iter()
        .filter_map(|(n, b)| b.map(|b| (n, b)))
    }

    /// An all-zero frame of the pump command's message.
    pub fn command_template(&self) -> CanFrame {
        let b = &self.pump_cmd_pct.binding;
        CanFrame {
            id: b.id(),
            extended: b.extended(),
            rtr: false,
            error: false,
            dlc: b.dlc().min(8),
            data: [0; 8],
        }
    }

    /// True when `frame` is the pump command's message.
    pub fn is_command(&self, frame: &CanFrame) -> bool {
        self.pump_cmd_pct.binding.matches(frame)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const RIG_DBC: &str = r#"VERSION ""
NS_ :
BS_:
BU_: Rig Ctrl
BO_ 2415919360 TankLevel: 4 Rig
 SG_ Level1_mm : 7|16@0+ (0.1,0) [0|6553.5] "mm" Ctrl
 SG_ Level2_mm : 23|16@0+ (0.1,0) [0|6553.5] "mm" Ctrl
BO_ 1281 FlowMeter: 2 Rig
 SG_ Flow_lpm : 0|16@1+ (0.001,0) [0|65.535] "l/min" Ctrl
BO_ 1536 PumpDrive: 2 Ctrl
 SG_ Speed_pct : 0|16@1+ (0.01,0) [0|100] "%" Rig
"#;

    fn rig_roles() -> RoleBindings {
        RoleBindings {
            h1_cm: SignalRef {
                scale: 0.1,
                ..SignalRef::new("TankLevel", "Level1_mm")
            },
            h2_cm: None,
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
        }
    }

    #[test]
    fn bundled_roles_resolve_with_the_levels_message_first() {
        let db = Database::bundled();
        let r = ResolvedRoles::resolve(&db, &RoleBindings::default()).unwrap();
        let names: Vec<&str> = r.sensor_messages.iter().map(|m| m.name.as_str()).collect();
        assert_eq!(names, ["PlantLevels", "PlantInflow"]);
        assert_eq!(r.command_template().id, 0x200);
    }

    #[test]
    fn a_rig_role_converts_units_both_ways_through_a_motorola_extended_signal() {
        let db = Database::parse(RIG_DBC, "rig.dbc").unwrap();
        let r = ResolvedRoles::resolve(&db, &rig_roles()).unwrap();
        let m = &r.sensor_messages[0];
        assert_eq!((m.template.id, m.template.extended), (0x1000_0100, true));
        let mut f = m.template;
        r.h1_cm.write(30.04, &mut f.data);
        // 300.4 mm at 0.1 mm per bit, Motorola: raw 3004 = 0x0BBC in bytes 0-1, MSB first.
        assert_eq!(&f.data[..2], &[0x0B, 0xBC]);
        let back = r.h1_cm.read(&f).unwrap().unwrap();
        assert!((back - 30.04).abs() < 1e-9, "{back}");
        assert!(r.h2_cm.is_none());
        assert!(
            r.qi_cm3s.as_ref().unwrap().read(&f).is_none(),
            "other message"
        );
    }

    #[test]
    fn role_rules_are_errors_naming_the_role() {
        let db = Database::parse(RIG_DBC, "rig.dbc").unwrap();
        let mut b = rig_roles();
        b.cmd_seq = Some(SignalRef::new("FlowMeter", "Flow_lpm"));
        let e = ResolvedRoles::resolve(&db, &b).unwrap_err();
        assert_eq!(e.role(), "cmd_seq");
        assert!(e.to_string().contains("PumpDrive"), "{e}");

        let mut b = rig_roles();
        b.flow_seq = Some(SignalRef::new("FlowMeter", "Flow_lpm"));
        b.qi_cm3s = None;
        let e = ResolvedRoles::resolve(&db, &b).unwrap_err();
        assert!(
            e.to_string()
                .starts_with("roles.flow_seq: needs the role qi_cm3s"),
            "{e}"
        );

        let mut b = rig_roles();
        b.h2_cm = Some(SignalRef::new("PumpDrive", "Speed_pct"));
        let e = ResolvedRoles::resolve(&db, &b).unwrap_err();
        assert!(e.to_string().contains("opposite ways"), "{e}");

        let mut b = rig_roles();
        b.h1_cm.signal = "Level1mm".into();
        let e = ResolvedRoles::resolve(&db, &b).unwrap_err().to_string();
        assert!(
            e.starts_with("roles.h1_cm") && e.contains("Level1_mm"),
            "{e}"
        );

        let mut b = rig_roles();
        b.h1_cm.scale = 0.0;
        let e = ResolvedRoles::resolve(&db, &b).unwrap_err().to_string();
        assert!(e.contains("non-zero"), "{e}");
    }

    #[test]
    fn the_bundled_bus_protects_levels_inflow_and_command_and_rules_name_the_crc_role() {
        let db = Database::bundled();
        let r = ResolvedRoles::resolve(&db, &RoleBindings::default()).unwrap();
        let names: Vec<&str> = [&r.level_e2e, &r.flow_e2e, &r.cmd_e2e]
            .iter()
            .map(|p| p.as_ref().unwrap().message())
            .collect();
        assert_eq!(names, ["PlantLevels", "PlantInflow", "PumpCmd"]);

        let b = RoleBindings {
            level_seq: None,
            ..RoleBindings::default()
        };
        let e = ResolvedRoles::resolve(&db, &b).unwrap_err();
        assert_eq!(e.role(), "level_crc");
        assert!(e.to_string().contains("level_seq"), "{e}");

        let b = RoleBindings {
            flow_crc: Some(CrcRef::new("PlantLevels", "LevelCrc", 7)),
            ..RoleBindings::default()
        };
        let e = ResolvedRoles::resolve(&db, &b).unwrap_err().to_string();
        assert!(
            e.starts_with("roles.flow_crc") && e.contains("PlantInflow"),
            "{e}"
        );

        let mut b = RoleBindings::default();
        b.cmd_crc.as_mut().unwrap().data_id = 0x0100;
        let e = ResolvedRoles::resolve(&db, &b).unwrap_err().to_string();
        assert!(
            e.starts_with("roles.cmd_crc") && e.contains("level_crc"),
            "{e}"
        );

        let mut b = RoleBindings::default();
        b.cmd_crc.as_mut().unwrap().signal = "CtrlMode".into();
        let e = ResolvedRoles::resolve(&db, &b).unwrap_err().to_string();
        assert!(e.contains("8-bit"), "{e}");

        // Without the CRC roles the bus is unprotected.
        let mut b = RoleBindings::default();
        (b.level_crc, b.flow_crc, b.cmd_crc) = (None, None, None);
        let r = ResolvedRoles::resolve(&db, &b).unwrap();
        assert!(r.level_e2e.is_none() && r.flow_e2e.is_none() && r.cmd_e2e.is_none());

        let t: RoleBindings = toml::from_str(
            "[h1_cm]\nmessage = \"PlantLevels\"\nsignal = \"H1_cm\"\n\
             [pump_cmd_pct]\nmessage = \"PumpCmd\"\nsignal = \"PumpCmd_pct\"\n\
             [level_seq]\nmessage = \"PlantLevels\"\nsignal = \"LevelSeq\"\n\
             [level_crc]\nmessage = \"PlantLevels\"\nsignal = \"LevelCrc\"\ndata_id = 0x0100\n",
        )
        .unwrap();
        assert_eq!(t.level_crc, RoleBindings::default().level_crc);
    }

    #[test]
    fn a_roles_table_without_the_required_roles_is_refused() {
        let e = toml::from_str::<RoleBindings>("[h2_cm]\nmessage = \"A\"\nsignal = \"B\"\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("h1_cm"), "{e}");
    }
}
