//! The emulator as a sans-IO [`Node`]: it integrates the plant lazily up to each event,
//! samples the sensors every period and sends them, applies pump commands at the instant they
//! arrive, obeys fault-injection frames, and stops the pump when commands stop arriving
//! (watchdog, safe state).
//!
//! The emulator speaks the bus through roles ([`tankbench_dbc::roles`]): every sensor period
//! it sends the messages that carry the sensor roles (on the bundled bus `PlantLevels` and
//! `PlantInflow`; on a rig's bus the rig's own messages, in the rig's units), and it reads the
//! pump command from the signal bound to `pump_cmd_pct`. With the bus's emulator extras it also
//! sends `PlantHeartbeat` every second and the emulator-only ground truth `TruthLeak` (every
//! second and at every fault change) and `TruthState` (every second), in the ID range
//! 0x780-0x7FF, and obeys `BenchFaultCmd`.
//!
//! End-to-end protection ([`tankbench_dbc::e2e`]): a sensor message the roles protect gets its
//! CRC after every other signal is written; a protected pump command is checked before it is
//! applied (a corrupted or repeated command is dropped, as if it had not arrived: the watchdog
//! still counts from the last good one), and with the extras the emulator publishes its counts
//! in `PlantE2E` beside the heartbeat.

use serde::{Deserialize, Serialize};
use tankbench_dbc::e2e::{E2eCounts, E2eProtection, E2eReceiver};
use tankbench_dbc::msg::{
    BenchFaultCmd, FaultAction, FlowStatus, LevelStatus, NodeState, PlantE2E, PlantHeartbeat,
    TruthLeak, TruthState,
};
use tankbench_dbc::roles::{Bound, ResolvedRoles};
use tankbench_dbc::{CanFrame, Node};

use crate::faults::{Fault, FaultKind, FaultSchedule};
use crate::model::{ParamError, Plant, PlantParams};
use crate::sensors::{SensorParams, Sensors};

/// Emulator timers (the `[emulator]` table of a scenario).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EmulatorConfig {
    /// Stop the pump when no PumpCmd arrived for this long, ms (safe state).
    pub watchdog_ms: u32,
    /// Heartbeat and ground-truth period, ms.
    pub slow_period_ms: u32,
}

impl Default for EmulatorConfig {
    fn default() -> Self {
        EmulatorConfig {
            watchdog_ms: 500,
            slow_period_ms: 1000,
        }
    }
}

/// What the emulator sends and reads on its bus.
#[derive(Clone, Debug)]
pub struct EmulatorBus {
    /// The roles resolved against the bus's DBC.
    pub roles: ResolvedRoles,
    /// Send PlantHeartbeat and the ground truth (TruthLeak, TruthState), obey BenchFaultCmd.
    pub extras: bool,
}

/// A quantity the emulator writes into a sensor message.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Quantity {
    H1,
    H2,
    Qi,
    Seq,
    LevelStatus,
    FlowStatus,
}

/// A sensor message and the roles it carries.
#[derive(Clone, Debug)]
struct SensorFrame {
    template: CanFrame,
    fields: Vec<(Quantity, Bound)>,
    /// The message's E2E protection (its CRC is written last).
    e2e: Option<E2eProtection>,
}

/// Counters of the emulator.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EmulatorCounters {
    pub samples: u64,
    pub pump_cmds: u64,
    pub fault_cmds: u64,
    pub rejected_fault_cmds: u64,
    pub bad_frames: u64,
    pub watchdog_trips: u64,
    /// E2E checks of the pump command (all zero when it is not protected).
    pub cmd_e2e: E2eCounts,
}

/// The emulator node.
pub struct EmulatorNode {
    plant: Plant,
    sensors: Sensors,
    cfg: EmulatorConfig,
    start_ns: u64,
    period_ns: u64,
    next_sample_ns: u64,
    next_slow_ns: u64,
    last_cmd_ns: u64,
    tripped: bool,
    seq: u8,
    alive: u8,
    last_truth_fault: (u8, bool),
    counters: EmulatorCounters,
    roles: ResolvedRoles,
    sensor_frames: Vec<SensorFrame>,
    extras: bool,
    /// E2E check of the pump command, when the roles protect it.
    cmd_rx: Option<E2eReceiver>,
}

impl EmulatorNode {
    /// A plant at its initial state, with the scheduled faults, starting at `start_ns`, on
    /// `bus`.
    pub fn new(
        params: PlantParams,
        sensors: SensorParams,
        faults: FaultSchedule,
        cfg: EmulatorConfig,
        seed: u64,
        start_ns: u64,
        bus: EmulatorBus,
    ) -> Result<Self, ParamError> {
        let mut plant = Plant::new(params)?;
        plant.set_faults(faults);
        let period_ns = sensors.period_ms as u64 * 1_000_000;
        let r = &bus.roles;
        let sensor_frames = r
            .sensor_messages
            .iter()
            .map(|m| {
                let (id, ext) = (m.template.id, m.template.extended);
                let fields = [
                    (Quantity::H1, Some(&r.h1_cm)),
                    (Quantity::H2, r.h2_cm.as_ref()),
                    (Quantity::Qi, r.qi_cm3s.as_ref()),
                    (Quantity::Seq, r.level_seq.as_ref()),
                    (Quantity::LevelStatus, r.level_status.as_ref()),
                    (Quantity::Seq, r.flow_seq.as_ref()),
                    (Quantity::FlowStatus, r.flow_status.as_ref()),
                ]
                .into_iter()
                .filter_map(|(q, b)| b.filter(|b| b.in_message(id, ext)).map(|b| (q, b.clone())))
                .collect();
                SensorFrame {
                    template: m.template,
                    fields,
                    e2e: [&r.level_e2e, &r.flow_e2e]
                        .into_iter()
                        .flatten()
                        .find(|p| p.matches(&m.template))
                        .cloned(),
                }
            })
            .collect();
        Ok(EmulatorNode {
            plant,
            sensors: Sensors::new(sensors, seed),
            start_ns,
            period_ns,
            next_sample_ns: start_ns,
            next_slow_ns: start_ns,
            // The watchdog counts from the start: a diag node that never speaks leaves the
            // pump off (it starts off anyway).
            last_cmd_ns: start_ns,
            tripped: false,
            seq: 0,
            alive: 0,
            last_truth_fault: (0, false),
            cfg,
            counters: EmulatorCounters::default(),
            cmd_rx: bus.roles.cmd_e2e.clone().map(E2eReceiver::new),
            roles: bus.roles,
            sensor_frames,
            extras: bus.extras,
        })
    }

    /// The plant (true state, parameters, faults).
    pub fn plant(&self) -> &Plant {
        &self.plant
    }

    /// Counters.
    pub fn counters(&self) -> &EmulatorCounters {
        &self.counters
    }

    /// True while the watchdog holds the pump off.
    pub fn watchdog_tripped(&self) -> bool {
        self.tripped
    }

    fn t_s(&self, now_ns: u64) -> f64 {
        now_ns.saturating_sub(self.start_ns) as f64 * 1e-9
    }

    fn advance(&mut self, now_ns: u64) {
        let t = self.t_s(now_ns);
        if t > self.plant.time_s() {
            self.plant.advance_to(t);
        }
    }

    fn truth_frames(&mut self, now_ns: u64, tx: &mut Vec<CanFrame>) {
        let st = self.plant.state();
        let t = self.t_s(now_ns);
        let (kind, active, magnitude) = self
            .plant
            .faults()
            .active_at(t)
            .next()
            .map(|f| (f.kind.dbc_code(), true, f.value))
            .unwrap_or((0, false, 0.0));
        self.last_truth_fault = (kind, active);
        tx.push(
            TruthLeak {
                true_leak_area_cm2: st.leak_area_cm2,
                true_leak_flow_cm3s: st.leak_flow_cm3s,
                true_fault_kind: kind,
                true_fault_active: active as u8,
                true_fault_magnitude: magnitude,
            }
            .encode(),
        );
        tx.push(
            TruthState {
                true_h1_cm: st.h1_cm,
                true_h2_cm: st.h2_cm,
                true_qi_cm3s: st.qi_cm3s,
                true_pump_cmd_pct: st.pump_cmd_pct,
            }
            .encode(),
        );
    }
}

impl Node for EmulatorNode {
    fn on_frame(&mut self, now_ns: u64, frame: &CanFrame, tx: &mut Vec<CanFrame>) {
        if frame.error || frame.rtr {
            return;
        }
        if let Some(r) = self.roles.pump_cmd_pct.read(frame) {
            let Ok(u_pct) = r else {
                self.counters.bad_frames += 1;
                return;
            };
            if let Some(rx) = &mut self.cmd_rx {
                let verdict = rx.check(frame);
                self.counters.cmd_e2e = rx.counts();
                if !verdict.accepted() {
                    return;
                }
            }
            self.advance(now_ns);
            self.counters.pump_cmds += 1;
            self.last_cmd_ns = now_ns;
            self.tripped = false;
            let t = self.plant.time_s();
            self.plant.set_pump_cmd(t, u_pct);
            return;
        }
        if !self.extras || frame.extended || frame.id != BenchFaultCmd::ID {
            return;
        }
        let Ok(cmd) = BenchFaultCmd::decode(frame) else {
            self.counters.bad_frames += 1;
            return;
        };
        self.advance(now_ns);
        let t = self.plant.time_s();
        let kind = FaultKind::from_dbc_code(cmd.fault_kind);
        let none = tankbench_dbc::msg::FaultKind::None.raw();
        match (FaultAction::from_raw(cmd.fault_action), kind) {
            (Some(FaultAction::Clear), Some(kind)) => {
                self.plant.clear(kind, t);
                self.counters.fault_cmds += 1;
            }
            (Some(FaultAction::Clear), None) if cmd.fault_kind == none => {
                for k in FaultKind::ALL {
                    self.plant.clear(k, t);
                }
                self.counters.fault_cmds += 1;
            }
            (Some(FaultAction::Inject), Some(kind)) => {
                match Fault::new(kind, cmd.fault_magnitude, cmd.fault_ramp_s) {
                    Ok(f) => {
                        self.plant.inject(f, t);
                        self.counters.fault_cmds += 1;
                    }
                    Err(e) => {
                        tracing::warn!("BenchFaultCmd refused: {e}");
                        self.counters.rejected_fault_cmds += 1;
                    }
                }
            }
            _ => self.counters.rejected_fault_cmds += 1,
        }
        // Ground truth changes are published at once.
        self.truth_frames(now_ns, tx);
    }

    fn poll(&mut self, now_ns: u64, tx: &mut Vec<CanFrame>) {
        // Watchdog: no command for watchdog_ms -> pump off at exactly that instant.
        let wd_ns = self.last_cmd_ns + self.cfg.watchdog_ms as u64 * 1_000_000;
        if !self.tripped && now_ns >= wd_ns {
            self.advance(wd_ns);
            let t = self.plant.time_s();
            self.plant.set_pump_cmd(t, 0.0);
            self.tripped = true;
            if self.counters.pump_cmds > 0 {
                self.counters.watchdog_trips += 1;
                tracing::warn!(
                    t_s = t,
                    "pump commands stopped: watchdog stops the pump (safe state)"
                );
            }
        }
        if now_ns >= self.next_sample_ns {
            self.advance(now_ns);
            let st = self.plant.state();
            let t = self.t_s(now_ns);
            let r = self.sensors.sample(&st, self.plant.faults(), t);
            let status = f64::from(
                if st.overflow {
                    LevelStatus::Overflow
                } else {
                    LevelStatus::Ok
                }
                .raw(),
            );
            for sf in &self.sensor_frames {
                let mut f = sf.template;
                for (q, b) in &sf.fields {
                    let v = match q {
                        Quantity::H1 => r.h1_cm,
                        Quantity::H2 => r.h2_cm,
                        Quantity::Qi => r.qi_cm3s,
                        // A counter wraps at its signal's width (a 4-bit alive counter counts
                        // 0..15), not saturates.
                        Quantity::Seq => (u64::from(self.seq) & b.binding.signal().mask()) as f64,
                        Quantity::LevelStatus => status,
                        Quantity::FlowStatus => f64::from(FlowStatus::Ok.raw()),
                    };
                    b.write(v, &mut f.data);
                }
                if let Some(p) = &sf.e2e {
                    p.protect(&mut f.data);
                }
                tx.push(f);
            }
            self.seq = self.seq.wrapping_add(1);
            self.counters.samples += 1;
            self.next_sample_ns += self.period_ns;
            if self.next_sample_ns <= now_ns {
                // Fell behind (a stalled host): skip missed samples rather than bursting them.
                self.next_sample_ns = now_ns + self.period_ns;
            }
        }
        if self.extras && now_ns >= self.next_slow_ns {
            self.advance(now_ns);
            let state = if self.tripped && self.counters.pump_cmds > 0 {
                NodeState::SafeState
            } else {
                NodeState::Running
            }
            .raw();
            tx.push(
                PlantHeartbeat {
                    plant_alive: self.alive,
                    plant_state: state,
                }
                .encode(),
            );
            self.alive = (self.alive + 1) & 0x0F;
            if self.cmd_rx.is_some() {
                // The counts wrap at the signals' 16 bits (the bench unwraps them).
                let c = self.counters.cmd_e2e;
                let w = |x: u64| (x & 0xFFFF) as u16;
                tx.push(
                    PlantE2E {
                        e2e_ok_frames: w(c.ok),
                        e2e_lost_frames: w(c.lost),
                        e2e_repeated_frames: w(c.repeated),
                        e2e_crc_errors: w(c.crc_errors),
                    }
                    .encode(),
                );
            }
            self.truth_frames(now_ns, tx);
            self.next_slow_ns += self.cfg.slow_period_ms as u64 * 1_000_000;
            if self.next_slow_ns <= now_ns {
                self.next_slow_ns = now_ns + self.cfg.slow_period_ms as u64 * 1_000_000;
            }
        } else if self.extras {
            // A scheduled fault that starts or ends between slow ticks is published at once.
            let t = self.t_s(now_ns);
            let now_fault = self
                .plant
                .faults()
                .active_at(t)
                .next()
                .map(|f| (f.kind.dbc_code(), true))
                .unwrap_or((0, false));
            if now_fault != self.last_truth_fault {
                self.truth_frames(now_ns, tx);
            }
        }
    }

    fn next_wakeup_ns(&self) -> u64 {
        let mut t = if self.extras {
            self.next_sample_ns.min(self.next_slow_ns)
        } else {
            self.next_sample_ns
        };
        if !self.tripped {
            t = t.min(self.last_cmd_ns + self.cfg.watchdog_ms as u64 * 1_000_000);
        }
        t
    }
}
