//! Which signal of the bus plays which role in a report: the one place that maps a
//! recording's frames to the figures.
//!
//! The rig's own signals (the levels, the inflow, the pump command) are bound exactly as the
//! nodes bind them: the rig profile's roles ([`tankbench_dbc::roles`]) resolved against its
//! bus. The diag node's outputs (DiagStatus, DiagEstimate) and the emulator's ground truth
//! (TruthLeak) are the bundled tank.dbc messages, bound when the rig's profile lets them onto
//! its bus (the node publishes them with the generated codecs whatever the rig's DBC).

use std::collections::HashMap;

use tankbench_dbc::CanFrame;
use tankbench_dbc::generic::{Database, SignalBinding};
use tankbench_dbc::roles::Bound;
use tankbench_rig::RigProfile;

/// A quantity a report plots.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Role {
    H1Cm,
    H2Cm,
    QiCm3s,
    PumpCmdPct,
    DiagState,
    LimitFlag,
    SlopeFlag,
    KalmanLrtFlag,
    CusumFlag,
    RlsFlag,
    EkfFlag,
    SensorTimeout,
    Interlock,
    ResidualNorm,
    CusumStat,
    LeakAreaCm2,
    LeakFlowCm3s,
    LeakFlowCi95Cm3s,
    AHat,
    TrueLeakAreaCm2,
    TrueFaultActive,
}

/// Number of roles.
pub const ROLE_COUNT: usize = 21;

impl Role {
    /// Every role, in index order.
    pub const ALL: [Role; ROLE_COUNT] = [
        Role::H1Cm,
        Role::H2Cm,
        Role::QiCm3s,
        Role::PumpCmdPct,
        Role::DiagState,
        Role::LimitFlag,
        Role::SlopeFlag,
        Role::KalmanLrtFlag,
        Role::CusumFlag,
        Role::RlsFlag,
        Role::EkfFlag,
        Role::SensorTimeout,
        Role::Interlock,
        Role::ResidualNorm,
        Role::CusumStat,
        Role::LeakAreaCm2,
        Role::LeakFlowCm3s,
        Role::LeakFlowCi95Cm3s,
        Role::AHat,
        Role::TrueLeakAreaCm2,
        Role::TrueFaultActive,
    ];

    /// Index into per-role arrays.
    pub fn index(self) -> usize {
        self as usize
    }

    /// The role's name, as the report lists it.
    pub fn name(self) -> &'static str {
        match self {
            Role::H1Cm => "h1_cm",
            Role::H2Cm => "h2_cm",
            Role::QiCm3s => "qi_cm3s",
            Role::PumpCmdPct => "pump_cmd_pct",
            Role::DiagState => "diag_state",
            Role::LimitFlag => "limit_flag",
            Role::SlopeFlag => "slope_flag",
            Role::KalmanLrtFlag => "kalman_lrt_flag",
            Role::CusumFlag => "cusum_flag",
            Role::RlsFlag => "rls_flag",
            Role::EkfFlag => "ekf_flag",
            Role::SensorTimeout => "sensor_timeout",
            Role::Interlock => "interlock",
            Role::ResidualNorm => "residual_norm",
            Role::CusumStat => "cusum_stat",
            Role::LeakAreaCm2 => "leak_area_cm2",
            Role::LeakFlowCm3s => "leak_flow_cm3s",
            Role::LeakFlowCi95Cm3s => "leak_flow_ci95_cm3s",
            Role::AHat => "a_hat",
            Role::TrueLeakAreaCm2 => "true_leak_area_cm2",
            Role::TrueFaultActive => "true_fault_active",
        }
    }

    /// The tank.dbc signal of a diag-node output or ground-truth role; `None` for the rig's
    /// own signals (bound through the rig's roles).
    fn tank_signal(self) -> Option<(&'static str, &'static str)> {
        Some(match self {
            Role::H1Cm | Role::H2Cm | Role::QiCm3s | Role::PumpCmdPct => return None,
            Role::DiagState => ("DiagStatus", "DiagState"),
            Role::LimitFlag => ("DiagStatus", "LimitFlag"),
            Role::SlopeFlag => ("DiagStatus", "SlopeFlag"),
            Role::KalmanLrtFlag => ("DiagStatus", "KalmanLrtFlag"),
            Role::CusumFlag => ("DiagStatus", "CusumFlag"),
            Role::RlsFlag => ("DiagStatus", "RlsFlag"),
            Role::EkfFlag => ("DiagStatus", "EkfFlag"),
            Role::SensorTimeout => ("DiagStatus", "SensorTimeout"),
            Role::Interlock => ("DiagStatus", "Interlock"),
            Role::ResidualNorm => ("DiagStatus", "ResidualNorm"),
            Role::CusumStat => ("DiagStatus", "CusumStat"),
            Role::LeakAreaCm2 => ("DiagEstimate", "LeakArea_cm2"),
            Role::LeakFlowCm3s => ("DiagEstimate", "LeakFlow_cm3s"),
            Role::LeakFlowCi95Cm3s => ("DiagEstimate", "LeakFlowCi95_cm3s"),
            Role::AHat => ("DiagEstimate", "AHat"),
            Role::TrueLeakAreaCm2 => ("TruthLeak", "TrueLeakArea_cm2"),
            Role::TrueFaultActive => ("TruthLeak", "TrueFaultActive"),
        })
    }
}

/// One bound role.
#[derive(Clone, Debug)]
pub struct RoleBinding {
    bound: Bound,
    /// `Message.Signal` as named in its DBC.
    pub label: String,
    /// The message's cycle time, ms (from its DBC), if it has one.
    pub cycle_ms: Option<u32>,
    /// The signal's value table (raw value, label).
    pub values: Vec<(i64, String)>,
}

/// Every role bound to a signal (or unbound), with a dispatch by CAN identifier.
#[derive(Clone, Debug)]
pub struct RoleMap {
    roles: Vec<Option<RoleBinding>>,
    by_id: HashMap<(u32, bool), Vec<Role>>,
    /// Where the rig's signals come from (the DBC's origin).
    pub rig_dbc: String,
}

/// Values decoded from one frame, per role.
pub type RoleValues = [Option<f64>; ROLE_COUNT];

fn binding(db: &Database, bound: Bound) -> RoleBinding {
    let b: &SignalBinding = &bound.binding;
    let m = db.message_by_name(b.message());
    RoleBinding {
        label: format!("{}.{}", b.message(), b.signal().name),
        cycle_ms: m.and_then(|m| m.cycle_time_ms),
        values: b.signal().values.clone(),
        bound,
    }
}

impl RoleMap {
    /// The rig's signals bound by its profile's roles (as the nodes bind them), the diag
    /// node's outputs and the ground truth from tank.dbc when they are on the rig's bus.
    pub fn resolve(rig: &RigProfile) -> RoleMap {
        let bus = &rig.bus;
        let r = &rig.resolved;
        let mut roles: Vec<Option<RoleBinding>> = vec![None; ROLE_COUNT];
        roles[Role::H1Cm.index()] = Some(binding(bus, r.h1_cm.clone()));
        roles[Role::H2Cm.index()] = r.h2_cm.clone().map(|b| binding(bus, b));
        roles[Role::QiCm3s.index()] = r.qi_cm3s.clone().map(|b| binding(bus, b));
        roles[Role::PumpCmdPct.index()] = Some(binding(bus, r.pump_cmd_pct.clone()));
        let tank = Database::bundled();
        for role in Role::ALL {
            let Some((message, signal)) = role.tank_signal() else {
                continue;
            };
            // Bound only when the very tank.dbc message is on this bus (same name, same ID).
            let on_bus = match (tank.message_by_name(message), bus.message_by_name(message)) {
                (Some(t), Some(b)) => t.id == b.id && t.extended == b.extended,
                _ => false,
            };
            if let (true, Ok(b)) = (on_bus, bus.signal(message, signal)) {
                roles[role.index()] = Some(binding(
                    bus,
                    Bound {
                        binding: b,
                        scale: 1.0,
                        offset: 0.0,
                    },
                ));
            }
        }
        let mut by_id: HashMap<(u32, bool), Vec<Role>> = HashMap::new();
        for role in Role::ALL {
            if let Some(rb) = &roles[role.index()] {
                let b = &rb.bound.binding;
                by_id.entry((b.id(), b.extended())).or_default().push(role);
            }
        }
        RoleMap {
            roles,
            by_id,
            rig_dbc: rig.dbc_name.clone(),
        }
    }

    /// The bundled rig on tank.dbc.
    pub fn bundled() -> RoleMap {
        RoleMap::resolve(&RigProfile::bundled())
    }

    /// The binding of a role, if bound.
    pub fn get(&self, role: Role) -> Option<&RoleBinding> {
        self.roles[role.index()].as_ref()
    }

    /// Decode every role `frame` carries into `out` (other entries untouched); returns
    /// whether the frame carries any role. A frame of a bound message with a wrong DLC, an
    /// RTR or error frame carries none.
    #[inline]
    pub fn decode(&self, frame: &CanFrame, out: &mut RoleValues) -> bool {
        let Some(roles) = self.by_id.get(&(frame.id, frame.extended)) else {
            return false;
        };
        let mut any = false;
        for &role in roles {
            if let Some(rb) = &self.roles[role.index()]
                && let Some(Ok(v)) = rb.bound.read(frame)
            {
                out[role.index()] = Some(v);
                any = true;
            }
        }
        any
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tankbench_dbc::msg::{DiagStatus, PlantLevels};

    #[test]
    fn bundled_roles_decode_the_tank_dbc_frames() {
        let map = RoleMap::bundled();
        assert!(Role::ALL.iter().all(|&r| map.get(r).is_some()));
        assert_eq!(
            Role::ALL
                .iter()
                .enumerate()
                .filter(|(i, r)| r.index() != *i)
                .count(),
            0
        );
        let mut v: RoleValues = [None; ROLE_COUNT];
        let f = PlantLevels {
            h1_cm: 29.5,
            h2_cm: 14.25,
            level_seq: 3,
            level_status: 0,
            level_crc: 0,
        }
        .encode();
        assert!(map.decode(&f, &mut v));
        assert_eq!(v[Role::H1Cm.index()], Some(29.5));
        assert_eq!(v[Role::H2Cm.index()], Some(14.25));
        let s = DiagStatus {
            diag_state: 2,
            kalman_lrt_flag: 1,
            residual_norm: -3.5,
            cusum_stat: 12.0,
            ..Default::default()
        }
        .encode();
        assert!(map.decode(&s, &mut v));
        assert_eq!(v[Role::DiagState.index()], Some(2.0));
        assert_eq!(v[Role::KalmanLrtFlag.index()], Some(1.0));
        assert_eq!(v[Role::ResidualNorm.index()], Some(-3.5));
        let labels = &map.get(Role::DiagState).unwrap().values;
        assert!(labels.contains(&(2, "leak_detected".to_string())));
        assert_eq!(map.get(Role::H1Cm).unwrap().cycle_ms, Some(100));
    }

    #[test]
    fn a_rig_dbc_binds_its_own_signals_with_their_unit_conversion() {
        let dir = std::env::temp_dir().join(format!("tb-report-roles-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(
            dir.join("rig.dbc"),
            "VERSION \"\"\nNS_ :\nBS_:\nBU_: Rig\nBO_ 1280 TankLevel: 2 Rig\n SG_ Level1_mm : 0|16@1+ (0.1,0) [0|6553.5] \"mm\" Rig\nBO_ 1536 PumpDrive: 2 Rig\n SG_ Speed_pct : 0|16@1+ (0.01,0) [0|100] \"%\" Rig\n",
        )
        .unwrap();
        let profile = "name = \"rig\"\ndbc = \"rig.dbc\"\n[roles.h1_cm]\nmessage = \"TankLevel\"\nsignal = \"Level1_mm\"\nscale = 0.1\n[roles.pump_cmd_pct]\nmessage = \"PumpDrive\"\nsignal = \"Speed_pct\"\n[bus]\ndiag_publish = [\"DiagStatus\"]\n";
        std::fs::write(dir.join("rig.toml"), profile).unwrap();
        let rig = RigProfile::load(&dir.join("rig.toml")).unwrap();
        let map = RoleMap::resolve(&rig);
        assert!(map.get(Role::H2Cm).is_none() && map.get(Role::QiCm3s).is_none());
        let m = rig.bus.message_by_name("TankLevel").unwrap();
        let f = m.encode(&[305.0]);
        let mut v: RoleValues = [None; ROLE_COUNT];
        assert!(map.decode(&f, &mut v));
        let h1 = v[Role::H1Cm.index()].unwrap();
        assert!((h1 - 30.5).abs() < 1e-9, "{h1}");
        assert_eq!(map.get(Role::H1Cm).unwrap().label, "TankLevel.Level1_mm");
        // The diag node's status is on this bus, its estimate is not.
        assert_eq!(
            map.get(Role::CusumStat).unwrap().label,
            "DiagStatus.CusumStat"
        );
        assert!(map.get(Role::LeakAreaCm2).is_none());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
