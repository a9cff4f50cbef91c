//! The diag node as a sans-IO [`Node`]: frames in, frames out, time passed in.
//!
//! Pipeline for each sensor sample (paced by the H1 frame):
//! 1. decode the bound signals (unknown IDs and wrong DLCs are counted, never decoded);
//! 2. interlock and controller -> pump command, sent at once;
//! 3. when the sample is complete (H1 and, if bound, Qi and H2 of the same period), the
//!    diagnosis ([`crate::diagnosis::Diagnosis`]) runs its stages in order;
//! 4. timers publish DiagStatus (100 ms), DiagEstimate, DiagCounters, DiagHeartbeat and
//!    DiagTrust (1 s; DiagTrust also at the next status tick after a change of the rig check or
//!    the fault set).
//!
//! A sensor that stops arriving raises the sensor-timeout fault: the node commands the pump
//! off (safe state) and says so on the bus; a stale value is never reused for control or
//! diagnosis.
//!
//! End-to-end protection ([`tankbench_dbc::e2e`]): a sensor message the roles protect is
//! checked on intake, before any of its values is read; a corrupted or repeated frame is
//! dropped whole (its sample is missing, as if the frame were lost: the sensor-timeout and
//! stale-sample paths take it from there), and the counts go out in DiagE2E. The pump command
//! gets its CRC after every other signal.

use std::collections::BTreeMap;

use tankbench_dbc::e2e::{E2eCounts, E2eReceiver};
use tankbench_dbc::generic::Database;
use tankbench_dbc::msg::{
    DiagCounters, DiagE2E, DiagEstimate, DiagHeartbeat, DiagStatus, DiagTrust, NodeState,
    TruthLeak, TruthState,
};
use tankbench_dbc::roles::ResolvedRoles;
use tankbench_dbc::{CanFrame, Node};

use crate::config::{ConfigError, DiagNodeConfig};
use crate::control::{Controller, ControllerParams, Interlock};
use crate::diagnosis::{Calibration, DiagReport, Diagnosis, NodeContext, Sample};

/// The emulator-only ground truth of tank.dbc (IDs 0x780-0x7FF): the diag node refuses to
/// bind a role to these messages.
pub const GROUND_TRUTH: [(&str, u32); 2] = [
    (TruthLeak::NAME, TruthLeak::ID),
    (TruthState::NAME, TruthState::ID),
];

/// Counters the node keeps (also published in DiagCounters).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct NodeCounters {
    /// Frames whose ID is not in the node's DBC.
    pub unknown_id_frames: u64,
    /// Frames of a known message with the wrong DLC (or a bound signal that failed to decode).
    pub bad_dlc_frames: u64,
    /// Sensor-timeout events (rising edges).
    pub sensor_timeouts: u64,
    /// Samples the diagnosis had to skip or run without a fresh Qi/H2.
    pub stale_samples: u64,
    /// Control steps run.
    pub control_steps: u64,
    /// E2E checks of the sensor messages, summed (all zero when none is protected).
    pub sensor_e2e: E2eCounts,
    /// Frames received and sent per CAN ID.
    pub rx_by_id: BTreeMap<u32, u64>,
    pub tx_by_id: BTreeMap<u32, u64>,
}

/// The diag node.
pub struct DiagNode {
    cfg: DiagNodeConfig,
    db: Database,
    b: ResolvedRoles,
    ctrl: Controller,
    interlock: Interlock,
    /// None: control only, no diagnosis ([`DiagNode::control_only`]).
    diag: Option<Diagnosis>,
    idle_report: DiagReport,
    period_ns: u64,
    timeout_ns: u64,
    // Sample assembly.
    last_h1_ns: Option<u64>,
    pending: Option<Sample>,
    pending_t_ns: u64,
    latest_qi: Option<(u64, f64)>,
    latest_h2: Option<(u64, f64)>,
    // Status.
    timed_out: bool,
    qi_silent: bool,
    next_status_ns: u64,
    next_slow_ns: u64,
    next_safe_cmd_ns: u64,
    start_ns: u64,
    status_seq: u8,
    cmd_seq: u8,
    alive: u8,
    last_u_pct: f64,
    counters: NodeCounters,
    pump_template: CanFrame,
    pump_flags: Option<(bool, bool)>,
    /// (RigCheck, Rig* flags, Fault* flags) of the last DiagTrust sent.
    trust_sent: Option<(u8, u8, u8)>,
    /// E2E checks of the protected sensor messages.
    e2e_rx: Vec<E2eReceiver>,
}

impl DiagNode {
    /// Build a node from its config, the bus's DBC its roles refer to, and a calibration.
    /// `start_ns` is the time the node starts (its timers count from there).
    pub fn new(
        cfg: DiagNodeConfig,
        db: Database,
        cal: Calibration,
        start_ns: u64,
    ) -> Result<Self, ConfigError> {
        DiagNode::build(cfg, db, Some(cal), start_ns)
    }

    /// A node that closes the loop but runs no diagnosis (a calibration run on a rig that has
    /// no calibration yet): its status stays `normal`, its estimates zero. A P controller
    /// without `bias_pct` gets no bias (there is no calibrated operating point).
    pub fn control_only(
        cfg: DiagNodeConfig,
        db: Database,
        start_ns: u64,
    ) -> Result<Self, ConfigError> {
        DiagNode::build(cfg, db, None, start_ns)
    }

    fn build(
        cfg: DiagNodeConfig,
        db: Database,
        cal: Option<Calibration>,
        start_ns: u64,
    ) -> Result<Self, ConfigError> {
        cfg.validate()?;
        let b = ResolvedRoles::resolve(&db, &cfg.roles)?;
        for (role, bound) in b.sensor_roles() {
            let truth = GROUND_TRUTH.iter().any(|&(name, id)| {
                bound.binding.message() == name
                    && bound.binding.id() == id
                    && !bound.binding.extended()
            });
            if truth {
                return Err(ConfigError::Roles(tankbench_dbc::roles::RoleError::Shape {
                    role,
                    reason: format!(
                        "{} is the emulator-only ground truth (IDs 0x780-0x7FF); the diag node never reads it",
                        bound.binding.message()
                    ),
                }));
            }
        }
        let nominal_u = cal
            .as_ref()
            .map_or(0.0, |c| c.nominal_u_pct(cfg.controller.setpoint_cm));
        let params: ControllerParams = cfg.controller.resolve(nominal_u)?;
        let period_s = cfg.period_ms as f64 / 1000.0;
        let ctx = NodeContext {
            period_s,
            single_tank: cfg
                .tank_config
                .map(|c| c == crate::config::TankConfig::SingleTank),
            has_h2: b.h2_cm.is_some(),
            has_qi: b.qi_cm3s.is_some(),
            setpoint_cm: cfg.controller.setpoint_cm,
        };
        let diag = cal
            .map(|cal| {
                Diagnosis::new(&cal, &params, &ctx)
                    .map_err(|e| ConfigError::Calibration(e.to_string()))
            })
            .transpose()?;
        let mut pump_template = b.command_template();
        if let Some(m) = &b.ctrl_mode {
            m.write(params.kind.dbc_code() as f64, &mut pump_template.data);
        }
        let e2e_rx = [&b.level_e2e, &b.flow_e2e]
            .into_iter()
            .flatten()
            .cloned()
            .map(E2eReceiver::new)
            .collect();
        Ok(DiagNode {
            e2e_rx,
            period_ns: cfg.period_ms as u64 * 1_000_000,
            timeout_ns: cfg.sensor_timeout_ms as u64 * 1_000_000,
            next_status_ns: start_ns,
            next_slow_ns: start_ns,
            next_safe_cmd_ns: start_ns + cfg.sensor_timeout_ms as u64 * 1_000_000,
            start_ns,
            interlock: Interlock::new(cfg.interlock_cm, cfg.interlock_hysteresis_cm),
            ctrl: Controller::new(params),
            diag,
            idle_report: DiagReport::default(),
            db,
            b,
            cfg,
            last_h1_ns: None,
            pending: None,
            pending_t_ns: 0,
            latest_qi: None,
            latest_h2: None,
            timed_out: false,
            qi_silent: false,
            status_seq: 0,
            cmd_seq: 0,
            alive: 0,
            last_u_pct: 0.0,
            counters: NodeCounters::default(),
            pump_template,
            pump_flags: None,
            trust_sent: None,
        })
    }

    /// The node's counters.
    pub fn counters(&self) -> &NodeCounters {
        &self.counters
    }

    /// The latest diagnosis report (the idle report of a control-only node).
    pub fn report(&self) -> &DiagReport {
        self.diag
            .as_ref()
            .map_or(&self.idle_report, Diagnosis::report)
    }

    /// The diagnosis (for offline inspection); `None` for a control-only node.
    pub fn diagnosis(&self) -> Option<&Diagnosis> {
        self.diag.as_ref()
    }

    /// True while the sensor-timeout fault is active.
    pub fn sensor_timeout(&self) -> bool {
        self.timed_out
    }

    /// The last pump command sent, %.
    pub fn last_u_pct(&self) -> f64 {
        self.last_u_pct
    }

    fn send(&mut self, frame: CanFrame, tx: &mut Vec<CanFrame>) {
        *self.counters.tx_by_id.entry(frame.id).or_insert(0) += 1;
        tx.push(frame);
    }

    fn pump_frame(&mut self, u_pct: f64) -> CanFrame {
        // The mode never changes and the two status bits rarely do: they live in the
        // template, rewritten only on a change (this runs every sample).
        let flags = (self.interlock.active(), self.timed_out);
        if Some(flags) != self.pump_flags {
            if let Some(i) = &self.b.interlock {
                i.write(flags.0 as u8 as f64, &mut self.pump_template.data);
            }
            if let Some(s) = &self.b.sensor_timeout {
                s.write(flags.1 as u8 as f64, &mut self.pump_template.data);
            }
            self.pump_flags = Some(flags);
        }
        let mut f = self.pump_template;
        let b = &self.b;
        b.pump_cmd_pct.write(u_pct, &mut f.data);
        if let Some(s) = &b.cmd_seq {
            s.write(self.cmd_seq as f64, &mut f.data);
        }
        if let Some(p) = &b.cmd_e2e {
            p.protect(&mut f.data);
        }
        self.cmd_seq = self.cmd_seq.wrapping_add(1);
        f
    }

    fn on_h1(&mut self, now_ns: u64, h1_cm: f64, tx: &mut Vec<CanFrame>) {
        // A pending sample that never got its Qi is diagnosed without it (counted as stale).
        if self.pending.is_some() {
            self.flush_pending(false);
        }
        let dt_s = match self.last_h1_ns {
            Some(t) if now_ns > t => ((now_ns - t) as f64 / 1e9).min(self.timeout_ns as f64 / 1e9),
            _ => self.period_ns as f64 / 1e9,
        };
        self.last_h1_ns = Some(now_ns);
        if self.timed_out {
            self.timed_out = false;
        }
        let interlocked = self.interlock.update(h1_cm);
        let u = if interlocked {
            self.ctrl.hold(0.0);
            0.0
        } else {
            self.ctrl.step(h1_cm, dt_s)
        };
        self.counters.control_steps += 1;
        self.last_u_pct = u;
        let f = self.pump_frame(u);
        self.send(f, tx);

        let half = self.period_ns / 2;
        let fresh = |v: Option<(u64, f64)>| {
            v.filter(|(t, _)| now_ns.abs_diff(*t) <= half)
                .map(|(_, x)| x)
        };
        let sample = Sample {
            t_s: (now_ns - self.start_ns.min(now_ns)) as f64 / 1e9,
            h1_cm,
            h2_cm: fresh(self.latest_h2),
            qi_cm3s: fresh(self.latest_qi),
            u_pct: u,
            loop_closed: !interlocked,
        };
        let complete = self.complete(&sample);
        self.pending = Some(sample);
        self.pending_t_ns = now_ns;
        if complete {
            self.flush_pending(true);
        }
    }

    /// A sample is complete when every bound sensor of its period has arrived.
    fn complete(&self, s: &Sample) -> bool {
        (self.b.qi_cm3s.is_none() || s.qi_cm3s.is_some())
            && (self.b.h2_cm.is_none() || s.h2_cm.is_some())
    }

    fn flush_pending(&mut self, complete: bool) {
        if let Some(s) = self.pending.take() {
            if !complete {
                self.counters.stale_samples += 1;
            }
            if let Some(d) = self.diag.as_mut() {
                d.update(&s);
            }
        }
    }

    fn fill_pending(&mut self, now_ns: u64) {
        let half = self.period_ns / 2;
        if let Some(p) = &mut self.pending
            && now_ns.abs_diff(self.pending_t_ns) <= half
        {
            if let Some((t, v)) = self.latest_qi
                && t.abs_diff(self.pending_t_ns) <= half
            {
                p.qi_cm3s = Some(v);
            }
            if let Some((t, v)) = self.latest_h2
                && t.abs_diff(self.pending_t_ns) <= half
            {
                p.h2_cm = Some(v);
            }
            let p = *p;
            if self.complete(&p) {
                self.flush_pending(true);
            }
        }
    }

    fn status_frame(&mut self) -> CanFrame {
        let r = *self.report();
        let s = DiagStatus {
            diag_state: r.state as u8,
            limit_flag: r.flags.limit as u8,
            slope_flag: r.flags.slope as u8,
            kalman_lrt_flag: r.flags.kalman_lrt as u8,
            cusum_flag: r.flags.cusum as u8,
            rls_flag: r.flags.rls as u8,
            ekf_flag: r.flags.ekf as u8,
            sensor_timeout: (self.timed_out || self.qi_silent) as u8,
            interlock: self.interlock.active() as u8,
            isolated_fault: r.isolated as u8,
            leak_degree: r.degree as u8,
            residual_norm: r.residual_norm,
            cusum_stat: r.cusum_stat,
            status_seq: self.status_seq,
            bad_frame_count: ((self.counters.unknown_id_frames + self.counters.bad_dlc_frames)
                & 0xFF) as u8,
        };
        self.status_seq = self.status_seq.wrapping_add(1);
        s.encode()
    }

    fn trust_key(&self) -> (u8, u8, u8) {
        let r = self.report();
        (r.rig_check as u8, r.rig_reasons, r.faults)
    }

    fn trust_frame(&mut self) -> CanFrame {
        use crate::diagnosis::fusion::fault_set;
        use crate::diagnosis::rig_check::reason;
        let r = *self.report();
        let bit = |set: u8, b: u8| (set & b != 0) as u8;
        let first_reason = reason::NAMES
            .iter()
            .position(|(b, _)| r.rig_reasons & b != 0)
            .map(|i| i as u8 + 1)
            .unwrap_or(0);
        let ratio = |x: f64| if x.is_finite() { x } else { 0.0 };
        let f = DiagTrust {
            rig_check: r.rig_check as u8,
            rig_reason: first_reason,
            rig_period_mismatch: bit(r.rig_reasons, reason::PERIOD),
            rig_config_mismatch: bit(r.rig_reasons, reason::CONFIG),
            rig_model_mismatch: bit(r.rig_reasons, reason::MODEL),
            rig_level_noise: bit(r.rig_reasons, reason::LEVEL_NOISE),
            rig_flow_noise: bit(r.rig_reasons, reason::FLOW_NOISE),
            rig_out_of_range: bit(r.rig_reasons, reason::OUT_OF_RANGE),
            fault_tank_leak: bit(r.faults, fault_set::TANK_LEAK),
            fault_pump: bit(r.faults, fault_set::PUMP),
            fault_level_sensor: bit(r.faults, fault_set::LEVEL_SENSOR),
            fault_flow_sensor: bit(r.faults, fault_set::FLOW_SENSOR),
            level_noise_ratio: ratio(r.level_noise_ratio),
            flow_noise_ratio: ratio(r.flow_noise_ratio),
            pump_gain_ratio: ratio(r.pump_gain_ratio),
            reference_inflow_cm3s: ratio(r.reference_inflow_cm3s),
        }
        .encode();
        self.trust_sent = Some(self.trust_key());
        f
    }

    fn slow_frames(&mut self, tx: &mut Vec<CanFrame>) {
        let r = *self.report();
        let p = self.cfg.publish;
        let est = DiagEstimate {
            leak_area_cm2: r.leak_area_cm2,
            leak_flow_cm3s: r.leak_flow_cm3s,
            leak_flow_ci95_cm3s: r.leak_flow_ci95_cm3s,
            a_hat: r.a_hat,
        }
        .encode();
        let c = &self.counters;
        let sat = |x: u64| x.min(u16::MAX as u64) as u16;
        let counters = DiagCounters {
            unknown_id_frames: sat(c.unknown_id_frames),
            bad_dlc_frames: sat(c.bad_dlc_frames),
            sensor_timeouts: sat(c.sensor_timeouts),
            stale_samples: sat(c.stale_samples),
        }
        .encode();
        let state = if self.timed_out {
            NodeState::SafeState
        } else {
            NodeState::Running
        }
        .raw();
        let hb = DiagHeartbeat {
            diag_alive: self.alive,
            diag_node_state: state,
        }
        .encode();
        self.alive = (self.alive + 1) & 0x0F;
        let trust = self.trust_frame();
        // The E2E counts wrap at the signals' 16 bits (the bench unwraps them).
        let e = self.counters.sensor_e2e;
        let w = |x: u64| (x & 0xFFFF) as u16;
        let e2e = DiagE2E {
            e2e_ok_frames: w(e.ok),
            e2e_lost_frames: w(e.lost),
            e2e_repeated_frames: w(e.repeated),
            e2e_crc_errors: w(e.crc_errors),
        }
        .encode();
        for (on, f) in [
            (p.estimate, est),
            (p.counters, counters),
            (p.heartbeat, hb),
            (p.trust, trust),
            (p.e2e && !self.e2e_rx.is_empty(), e2e),
        ] {
            if on {
                self.send(f, tx);
            }
        }
    }
}

impl Node for DiagNode {
    fn on_frame(&mut self, now_ns: u64, frame: &CanFrame, tx: &mut Vec<CanFrame>) {
        *self.counters.rx_by_id.entry(frame.id).or_insert(0) += 1;
        if frame.error || frame.rtr {
            return;
        }
        let Some(def) = self.db.message_by_id(frame.id, frame.extended) else {
            self.counters.unknown_id_frames += 1;
            return;
        };
        if def.dlc != frame.dlc {
            self.counters.bad_dlc_frames += 1;
            return;
        }
        if let Some(rx) = self.e2e_rx.iter_mut().find(|rx| rx.matches(frame)) {
            let verdict = rx.check(frame);
            let mut sum = E2eCounts::default();
            for rx in &self.e2e_rx {
                sum += rx.counts();
            }
            self.counters.sensor_e2e = sum;
            if !verdict.accepted() {
                return;
            }
        }
        let mut got_h1 = None;
        if let Some(r) = self.b.h1_cm.read(frame) {
            match r {
                Ok(v) => got_h1 = Some(v),
                Err(_) => {
                    self.counters.bad_dlc_frames += 1;
                    return;
                }
            }
        }
        if let Some(Ok(v)) = self.b.h2_cm.as_ref().and_then(|b| b.read(frame)) {
            self.latest_h2 = Some((now_ns, v));
        }
        if let Some(Ok(v)) = self.b.qi_cm3s.as_ref().and_then(|b| b.read(frame)) {
            self.latest_qi = Some((now_ns, v));
            self.qi_silent = false;
        }
        if let Some(h1) = got_h1 {
            self.on_h1(now_ns, h1, tx);
        } else if self.pending.is_some() {
            self.fill_pending(now_ns);
        }
    }

    fn poll(&mut self, now_ns: u64, tx: &mut Vec<CanFrame>) {
        // Sensor timeout: H1 silent -> safe state (pump off), repeated every period.
        let last = self.last_h1_ns.unwrap_or(self.start_ns);
        if now_ns >= last + self.timeout_ns {
            if !self.timed_out {
                self.timed_out = true;
                self.counters.sensor_timeouts += 1;
                self.pending = None;
                self.ctrl.hold(0.0);
                self.next_safe_cmd_ns = now_ns;
            }
            if now_ns >= self.next_safe_cmd_ns {
                self.last_u_pct = 0.0;
                let f = self.pump_frame(0.0);
                self.send(f, tx);
                self.next_safe_cmd_ns = now_ns + self.period_ns;
            }
        }
        if self.b.qi_cm3s.is_some() {
            let last_qi = self.latest_qi.map(|(t, _)| t).unwrap_or(self.start_ns);
            if now_ns >= last_qi + self.timeout_ns {
                self.qi_silent = true;
            }
        }
        let publish = self.cfg.publish;
        {
            if publish.status && now_ns >= self.next_status_ns {
                let f = self.status_frame();
                self.send(f, tx);
                // DiagTrust at once on a change (besides its 1 s cycle).
                if publish.trust && self.trust_sent.is_some_and(|k| k != self.trust_key()) {
                    let t = self.trust_frame();
                    self.send(t, tx);
                }
                self.next_status_ns += self.cfg.status_period_ms as u64 * 1_000_000;
                if self.next_status_ns <= now_ns {
                    self.next_status_ns = now_ns + self.cfg.status_period_ms as u64 * 1_000_000;
                }
            }
            if publish.any_slow() && now_ns >= self.next_slow_ns {
                self.slow_frames(tx);
                self.next_slow_ns += self.cfg.slow_period_ms as u64 * 1_000_000;
                if self.next_slow_ns <= now_ns {
                    self.next_slow_ns = now_ns + self.cfg.slow_period_ms as u64 * 1_000_000;
                }
            }
        }
    }

    fn next_wakeup_ns(&self) -> u64 {
        let timeout = if self.timed_out {
            self.next_safe_cmd_ns
        } else {
            self.last_h1_ns.unwrap_or(self.start_ns) + self.timeout_ns
        };
        let mut t = timeout;
        if self.cfg.publish.status {
            t = t.min(self.next_status_ns);
        }
        if self.cfg.publish.any_slow() {
            t = t.min(self.next_slow_ns);
        }
        t
    }
}
