//! Scoring a session from the frames that crossed the bus: the same code for a lockstep run, a
//! SocketCAN run and a replayed recording. Writes `summary.json`.
//!
//! - `frames`: per message, frames sent (by the nodes), received (by a node) and recorded;
//! - `faults`: the ground truth (from the scenario, bus faults with `kind = "bus"` and their
//!   spec); the emulator-only `TruthLeak` frames give the true leak beside the estimate;
//! - `detections`: per stage flag and diagnosis state, the first rising edge at or after the
//!   first plant fault's onset, with its delay;
//! - `false_alarms`: every rising edge before the first plant fault's onset (or in a run
//!   without one: a bus fault alone is no onset);
//! - `e2e`: the E2E checks of both nodes, from their DiagE2E and PlantE2E frames;
//! - `estimate`: the last `DiagEstimate`/`DiagStatus` beside the true leak;
//! - `control`: IAE and max |e| of the measured H1 after settling (a protected frame that fails
//!   its E2E CRC is not read, as its receiver drops it);
//! - `latency`: sensor frame to pump command, p50/p99/max (from the frames' timestamps);
//! - `rig_check`: the diag node's rig check (DiagTrust): its last state and reasons, and every
//!   reason with the times it was raised and cleared;
//! - `isolated_faults`: every fault the diagnosis isolated (DiagTrust's fault set), with the
//!   time it was isolated and the delay after the onset of the ground-truth fault of its kind.
//!
//! The bus is the rig's ([`tankbench_rig::RigProfile::bus`]): H1 and the pump command are read
//! through the rig's roles, the diag node's status and the emulator's ground truth through the
//! tank.dbc messages, when the rig's profile lets them onto the bus (a rig that keeps the diag
//! node's status off its bus has no detections to score from frames: `diagnosis_observed` is
//! false). Times in the summary are seconds since the session's start (`start_ns` on the bus's
//! clock: the UTC time base of a lockstep run, the first frame of a recording).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use tankbench_dbc::CanFrame;
use tankbench_dbc::generic::Database;
use tankbench_dbc::msg::{self, DiagEstimate, DiagStatus, DiagTrust, TruthLeak};
use tankbench_dbc::roles::ResolvedRoles;

use crate::lockstep::{FrameSink, Sender};

/// Per-message frame counts.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct FrameCounts {
    pub sent: u64,
    pub received: u64,
    pub recorded: u64,
}

/// One fault of the ground truth.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TruthFault {
    /// A plant fault's kind, or `"bus"` ([`TruthFault::BUS`]).
    pub kind: String,
    pub onset_s: f64,
    /// The plant fault's magnitude (0 for a bus fault: its effects are in `bus`).
    pub magnitude: f64,
    pub ramp_s: f64,
    /// The end, s (`None`: to the end of the run).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub until_s: Option<f64>,
    /// A bus fault's spec, as the scenario gives it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bus: Option<tankbench_rig::bus_fault::BusFaultSpec>,
}

impl TruthFault {
    /// The kind of a bus fault.
    pub const BUS: &str = "bus";

    /// True for a bus fault (not an onset for detections).
    pub fn is_bus(&self) -> bool {
        self.kind == Self::BUS
    }
}

/// A node's E2E checks of the protected messages it receives (DiagE2E, PlantE2E), counted
/// over the run: the frames' 16-bit counters unwrapped.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct E2eFigures {
    pub ok_frames: u64,
    pub lost_frames: u64,
    pub repeated_frames: u64,
    pub crc_errors: u64,
}

/// The E2E checks of both nodes (`None`: the node's E2E frame never crossed the bus).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct E2eReport {
    /// The diag node's checks of the sensor frames (DiagE2E).
    pub diag_node: Option<E2eFigures>,
    /// The emulator's checks of the pump command (PlantE2E).
    pub emulator: Option<E2eFigures>,
}

/// Unwraps a node's 16-bit E2E counters frame by frame: each step adds the signed 16-bit
/// difference to the last frame (counts only grow; a frame lost in between costs nothing, a
/// corrupted one is undone by the next), never below 0.
#[derive(Clone, Copy, Debug, Default)]
struct E2eUnwrap {
    last: Option<[u16; 4]>,
    total: [u64; 4],
}

impl E2eUnwrap {
    fn add(&mut self, now: [u16; 4]) {
        for i in 0..4 {
            self.total[i] = match self.last {
                None => u64::from(now[i]),
                Some(last) => {
                    let d = i64::from(now[i].wrapping_sub(last[i]) as i16);
                    self.total[i].saturating_add_signed(d)
                }
            };
        }
        self.last = Some(now);
    }

    fn figures(&self) -> Option<E2eFigures> {
        self.last.map(|_| E2eFigures {
            ok_frames: self.total[0],
            lost_frames: self.total[1],
            repeated_frames: self.total[2],
            crc_errors: self.total[3],
        })
    }
}

/// One reason of the rig check, raised at `from_s` and cleared at `until_s` (None: still
/// raised at the end).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RigCheckEvent {
    pub reason: String,
    pub from_s: f64,
    pub until_s: Option<f64>,
}

/// The rig check as the diag node published it (DiagTrust).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RigCheckReport {
    /// The last state: starting, ok, mismatch or refused ("" when no DiagTrust was seen).
    pub state: String,
    /// The reasons raised at the end.
    pub reasons: Vec<String>,
    /// Every reason with its times.
    pub events: Vec<RigCheckEvent>,
    /// When the rig check first said ok (its baseline done and nothing raised).
    pub ok_from_s: Option<f64>,
    /// Measured over calibrated noise at the end (0 until measured).
    pub level_noise_ratio: f64,
    pub flow_noise_ratio: f64,
}

/// A fault the diagnosis isolated.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct IsolatedFaultReport {
    /// tank_leak, pump, level_sensor or flow_sensor.
    pub fault: String,
    pub t_s: f64,
    /// After the onset of the first ground-truth fault of the matching kind (None: there is
    /// none, a wrong isolation).
    pub delay_s: Option<f64>,
}

/// A detection: a stage flag or state that rose at or after the onset.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Detection {
    pub stage: String,
    pub t_s: f64,
    pub delay_s: f64,
}

/// A false alarm: a stage flag or state that rose before any fault.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FalseAlarm {
    pub stage: String,
    pub t_s: f64,
}

/// Estimates beside the ground truth at the end of the run.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EstimateReport {
    pub state: String,
    pub isolated_fault: String,
    pub degree: String,
    pub leak_area_cm2: f64,
    pub leak_flow_cm3s: f64,
    pub leak_flow_ci95_cm3s: f64,
    pub a_hat: f64,
    pub true_leak_area_cm2: f64,
    pub true_leak_flow_cm3s: f64,
    pub true_fault_kind: String,
}

/// Control performance. The error figures are measured after settling; when the level never
/// settled (`setpoint_reached` false) they are `null`, never a flattering 0.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ControlReport {
    pub setpoint_cm: f64,
    /// True once the level entered the settling band and stayed there 30 s.
    pub setpoint_reached: bool,
    /// First time the level entered the settling band and stayed there 30 s.
    pub settled_at_s: Option<f64>,
    pub settle_band_cm: f64,
    /// Integral of |r - H1| dt after settling, cm s.
    pub iae_cm_s: Option<f64>,
    pub max_abs_error_cm: Option<f64>,
    /// Mean |e| after settling, cm.
    pub mean_abs_error_cm: Option<f64>,
}

/// Loop latency statistics, ms.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LatencyReport {
    pub samples: u64,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
}

/// The `summary.json` document.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub scenario: String,
    pub mode: String,
    /// The rig profile's name.
    pub rig: String,
    /// The session's time 0 on the bus's clock, RFC 3339 UTC (lockstep: the scenario's
    /// `start_utc`).
    pub start_utc: String,
    pub duration_s: f64,
    /// True when the run was stopped early (SIGINT or SIGTERM): the figures cover the
    /// simulated time up to `reached_s` only.
    #[serde(default)]
    pub interrupted: bool,
    /// Simulated seconds the run reached (`duration_s` unless interrupted).
    #[serde(default)]
    pub reached_s: f64,
    /// False when the diag node's DiagStatus is not on this bus (a rig profile that keeps it
    /// off): detections and false alarms could not be scored from the frames.
    pub diagnosis_observed: bool,
    pub frames: BTreeMap<String, FrameCounts>,
    pub undecodable_frames: u64,
    pub faults: Vec<TruthFault>,
    pub detections: Vec<Detection>,
    pub false_alarms: Vec<FalseAlarm>,
    pub estimate: EstimateReport,
    pub control: ControlReport,
    pub latency: LatencyReport,
    /// The diag node's own counters (from its last DiagCounters frame).
    pub diag_counters: BTreeMap<String, u64>,
    pub rig_check: RigCheckReport,
    pub isolated_faults: Vec<IsolatedFaultReport>,
    /// Both nodes' E2E checks (from their DiagE2E and PlantE2E frames).
    #[serde(default)]
    pub e2e: E2eReport,
    /// What the bus fault injector did (lockstep runs with bus faults; absent otherwise).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bus_faults: Option<crate::bus_fault::BusFaultCounts>,
    /// What made this run say less than it could (e.g. a pump too weak for the setpoint).
    pub warnings: Vec<String>,
    /// The scenario's `[expect]` table checked against this summary, one per key (empty when
    /// the scenario expects nothing): [`crate::verdict`].
    pub verdicts: Vec<crate::verdict::Verdict>,
}

const STAGES: [&str; 6] = ["limit", "slope", "kalman_lrt", "cusum", "rls", "ekf"];
/// Edge slots: the six stage flags, then the DiagState values 1.. (their names come from the
/// DBC value table).
const EDGE_SLOTS: usize = 11;

/// Latency quantiles in bounded memory whatever the session length: a histogram with bins
/// 1 % wide on a log scale (a quantile is reported within 1 %), plus the exact maximum.
#[derive(Clone, Debug)]
pub struct LatencyHistogram {
    bins: Vec<u64>,
    count: u64,
    max_ns: u64,
}

const LAT_RATIO: f64 = 1.01;

impl LatencyHistogram {
    /// Bins from 1 ns to about 1000 s.
    pub fn new() -> Self {
        LatencyHistogram {
            bins: vec![0; 2800],
            count: 0,
            max_ns: 0,
        }
    }

    fn bin(ns: u64) -> usize {
        if ns == 0 {
            0
        } else {
            1 + ((ns as f64).ln() / LAT_RATIO.ln()) as usize
        }
    }

    /// Add one latency.
    pub fn add(&mut self, ns: u64) {
        let b = Self::bin(ns).min(self.bins.len() - 1);
        self.bins[b] += 1;
        self.count += 1;
        self.max_ns = self.max_ns.max(ns);
    }

    /// The `p` quantile (nearest rank), ns: the geometric middle of its bin.
    pub fn quantile_ns(&self, p: f64) -> f64 {
        if self.count == 0 {
            return 0.0;
        }
        let rank = ((self.count - 1) as f64 * p).round() as u64 + 1;
        let mut seen = 0;
        for (b, &n) in self.bins.iter().enumerate() {
            seen += n;
            if seen >= rank {
                return if b == 0 {
                    0.0
                } else {
                    LAT_RATIO.powf(b as f64 - 0.5).min(self.max_ns as f64)
                };
            }
        }
        self.max_ns as f64
    }
}

impl Default for LatencyHistogram {
    fn default() -> Self {
        Self::new()
    }
}

/// What the scorer knows of the bus: names, roles, which tank.dbc messages are on it.
#[derive(Clone, Debug)]
pub struct ScoredBus {
    pub db: Database,
    pub roles: ResolvedRoles,
    /// The rig profile's name.
    pub rig: String,
}

impl ScoredBus {
    /// The bundled bus.
    pub fn bundled() -> ScoredBus {
        let rig = tankbench_rig::RigProfile::bundled();
        ScoredBus {
            db: rig.bus,
            roles: rig.resolved,
            rig: rig.name,
        }
    }

    /// The bus of a rig profile.
    pub fn of(rig: &tankbench_rig::RigProfile) -> ScoredBus {
        ScoredBus {
            db: rig.bus.clone(),
            roles: rig.resolved.clone(),
            rig: rig.name.clone(),
        }
    }

    /// True when tank.dbc's message `name` (ID `id`) is on this bus.
    fn has(&self, name: &str, id: u32) -> bool {
        self.db
            .message_by_name(name)
            .is_some_and(|m| m.id == id && !m.extended)
    }
}

/// Builds a [`Summary`] from the frames.
pub struct Scorer {
    bus: ScoredBus,
    /// Which tank.dbc messages are on the bus: DiagStatus, DiagEstimate, DiagCounters,
    /// TruthLeak.
    has_status: bool,
    has_estimate: bool,
    has_counters: bool,
    has_truth: bool,
    has_trust: bool,
    has_diag_e2e: bool,
    has_plant_e2e: bool,
    diag_e2e: E2eUnwrap,
    plant_e2e: E2eUnwrap,
    /// The session's time 0 on the bus's clock, ns.
    start_ns: u64,
    faults: Vec<TruthFault>,
    onset_ns: Option<u64>,
    setpoint_cm: f64,
    band_cm: f64,
    // Counts per CAN id: (sent, received, recorded).
    counts: BTreeMap<(u32, bool), (u64, u64, u64)>,
    undecodable: u64,
    prev_flags: [bool; 6],
    prev_state: u8,
    detected: [bool; EDGE_SLOTS],
    detections: Vec<Detection>,
    false_alarms: Vec<FalseAlarm>,
    last_status: Option<DiagStatus>,
    last_estimate: Option<DiagEstimate>,
    last_truth: Option<TruthLeak>,
    diag_counters: Option<msg::DiagCounters>,
    last_trust: Option<DiagTrust>,
    rig_ok_ns: Option<u64>,
    rig_events: Vec<RigCheckEvent>,
    isolated: Vec<IsolatedFaultReport>,
    // Control.
    last_level_ns: Option<u64>,
    band_since_ns: Option<u64>,
    settled_ns: Option<u64>,
    iae: f64,
    max_e: f64,
    sum_e: f64,
    n_e: u64,
    // Latency.
    last_sensor_ns: Option<u64>,
    latencies: LatencyHistogram,
    mode: String,
    scenario: String,
    end_ns: u64,
    /// Bench time runs this many times faster than the kernel clock (live runs at --speed):
    /// latencies are reported in real time.
    speed: f64,
    /// Check the E2E CRC of protected frames before reading them.
    check_e2e: bool,
}

impl Scorer {
    /// A scorer for a run on `bus` starting at `start_ns` (the bus's clock), with known ground
    /// truth (`faults`, from the scenario; onsets in seconds since the start) and setpoint.
    pub fn new(
        scenario: &str,
        mode: &str,
        bus: ScoredBus,
        start_ns: u64,
        faults: Vec<TruthFault>,
        setpoint_cm: f64,
        onoff: bool,
    ) -> Self {
        let onset_ns = faults
            .iter()
            .filter(|f| !f.is_bus())
            .map(|f| start_ns.saturating_add((f.onset_s * 1e9) as u64))
            .min();
        Scorer {
            has_status: bus.has(DiagStatus::NAME, DiagStatus::ID),
            has_estimate: bus.has(DiagEstimate::NAME, DiagEstimate::ID),
            has_counters: bus.has(msg::DiagCounters::NAME, msg::DiagCounters::ID),
            has_truth: bus.has(TruthLeak::NAME, TruthLeak::ID),
            has_trust: bus.has(DiagTrust::NAME, DiagTrust::ID),
            has_diag_e2e: bus.has(msg::DiagE2E::NAME, msg::DiagE2E::ID),
            has_plant_e2e: bus.has(msg::PlantE2E::NAME, msg::PlantE2E::ID),
            diag_e2e: E2eUnwrap::default(),
            plant_e2e: E2eUnwrap::default(),
            bus,
            start_ns,
            faults,
            onset_ns,
            setpoint_cm,
            band_cm: if onoff { 2.0 } else { 1.0 },
            counts: BTreeMap::new(),
            undecodable: 0,
            prev_flags: [false; 6],
            prev_state: 0,
            detected: [false; EDGE_SLOTS],
            detections: vec![],
            false_alarms: vec![],
            last_status: None,
            last_estimate: None,
            last_truth: None,
            diag_counters: None,
            last_trust: None,
            rig_ok_ns: None,
            rig_events: vec![],
            isolated: vec![],
            last_level_ns: None,
            band_since_ns: None,
            settled_ns: None,
            iae: 0.0,
            max_e: 0.0,
            sum_e: 0.0,
            n_e: 0,
            last_sensor_ns: None,
            latencies: LatencyHistogram::new(),
            mode: mode.into(),
            scenario: scenario.into(),
            end_ns: 0,
            speed: 1.0,
            check_e2e: true,
        }
    }

    /// Whether protected frames are CRC-checked before they are read (default: yes). A
    /// lockstep run without bus faults corrupts no frame: it skips the work.
    pub fn with_e2e_checks(mut self, on: bool) -> Self {
        self.check_e2e = on;
        self
    }

    /// Frames are observed in bench time that runs `speed` times faster than real time:
    /// latencies are converted back to real time.
    pub fn with_speed(mut self, speed: f64) -> Self {
        if speed.is_finite() && speed > 0.0 {
            self.speed = speed;
        }
        self
    }

    /// Count a frame sent by a node (SocketCAN runs report these from the nodes' stats).
    pub fn add_sent(&mut self, id: u32, extended: bool, n: u64) {
        self.counts.entry((id, extended)).or_default().0 += n;
    }

    /// Count frames received by a node.
    pub fn add_received(&mut self, id: u32, extended: bool, n: u64) {
        self.counts.entry((id, extended)).or_default().1 += n;
    }

    /// Seconds since the session's start.
    fn rel_s(&self, t_ns: u64) -> f64 {
        t_ns.saturating_sub(self.start_ns) as f64 * 1e-9
    }

    fn edge(&mut self, idx: usize, name: &str, t_ns: u64) {
        let t_s = self.rel_s(t_ns);
        match self.onset_ns {
            Some(on) if t_ns >= on => {
                if !self.detected[idx] {
                    self.detected[idx] = true;
                    self.detections.push(Detection {
                        stage: name.into(),
                        t_s,
                        delay_s: (t_ns - on) as f64 * 1e-9,
                    });
                }
            }
            _ => self.false_alarms.push(FalseAlarm {
                stage: name.into(),
                t_s,
            }),
        }
    }

    /// Record a frame as seen on the bus (counted as recorded).
    pub fn observe(&mut self, t_ns: u64, f: &CanFrame) {
        self.end_ns = self.end_ns.max(t_ns);
        self.counts.entry((f.id, f.extended)).or_default().2 += 1;
        if f.error {
            return;
        }
        let Some(def) = self.bus.db.message_by_id(f.id, f.extended) else {
            self.undecodable += 1;
            return;
        };
        if f.rtr || f.dlc != def.dlc {
            self.undecodable += 1;
            return;
        }
        // A protected frame that fails its CRC is dropped by its receiver: not read here
        // either (a corrupted H1 is no level of the plant).
        let r = &self.bus.roles;
        if self.check_e2e
            && [&r.level_e2e, &r.flow_e2e, &r.cmd_e2e]
                .into_iter()
                .flatten()
                .any(|p| p.matches(f) && p.check(f).is_none())
        {
            return;
        }
        if let Some(Ok(h1_cm)) = self.bus.roles.h1_cm.read(f) {
            self.on_level(t_ns, h1_cm);
        }
        if self.bus.roles.is_command(f) {
            if let Some(s) = self.last_sensor_ns.take() {
                self.latencies.add(t_ns.saturating_sub(s));
            }
            return;
        }
        if f.extended {
            return;
        }
        match f.id {
            DiagStatus::ID if self.has_status => {
                if let Ok(s) = DiagStatus::decode(f) {
                    self.on_status(t_ns, s);
                }
            }
            DiagEstimate::ID if self.has_estimate => {
                self.last_estimate = DiagEstimate::decode(f).ok().or(self.last_estimate);
            }
            msg::DiagCounters::ID if self.has_counters => {
                self.diag_counters = msg::DiagCounters::decode(f).ok().or(self.diag_counters);
            }
            msg::DiagE2E::ID if self.has_diag_e2e => {
                if let Ok(c) = msg::DiagE2E::decode(f) {
                    self.diag_e2e.add([
                        c.e2e_ok_frames,
                        c.e2e_lost_frames,
                        c.e2e_repeated_frames,
                        c.e2e_crc_errors,
                    ]);
                }
            }
            msg::PlantE2E::ID if self.has_plant_e2e => {
                if let Ok(c) = msg::PlantE2E::decode(f) {
                    self.plant_e2e.add([
                        c.e2e_ok_frames,
                        c.e2e_lost_frames,
                        c.e2e_repeated_frames,
                        c.e2e_crc_errors,
                    ]);
                }
            }
            TruthLeak::ID if self.has_truth => {
                self.last_truth = TruthLeak::decode(f).ok().or(self.last_truth);
            }
            DiagTrust::ID if self.has_trust => {
                if let Ok(t) = DiagTrust::decode(f) {
                    self.on_trust(t_ns, t);
                }
            }
            _ => {}
        }
    }

    fn on_level(&mut self, t_ns: u64, h1_cm: f64) {
        self.last_sensor_ns = Some(t_ns);
        let e = (self.setpoint_cm - h1_cm).abs();
        let dt = self
            .last_level_ns
            .map(|p| t_ns.saturating_sub(p) as f64 * 1e-9)
            .unwrap_or(0.0);
        self.last_level_ns = Some(t_ns);
        if self.settled_ns.is_some() {
            self.iae += e * dt;
            self.max_e = self.max_e.max(e);
            self.sum_e += e;
            self.n_e += 1;
        } else if e < self.band_cm {
            let since = *self.band_since_ns.get_or_insert(t_ns);
            if t_ns - since >= 30_000_000_000 {
                self.settled_ns = Some(since);
            }
        } else {
            self.band_since_ns = None;
        }
    }

    fn on_status(&mut self, t_ns: u64, s: DiagStatus) {
        let flags = [
            s.limit_flag,
            s.slope_flag,
            s.kalman_lrt_flag,
            s.cusum_flag,
            s.rls_flag,
            s.ekf_flag,
        ];
        for (i, &fl) in flags.iter().enumerate() {
            let on = fl != 0;
            if on && !self.prev_flags[i] {
                self.edge(i, STAGES[i], t_ns);
            }
            self.prev_flags[i] = on;
        }
        let slot = STAGES.len() + s.diag_state as usize - 1;
        if s.diag_state != self.prev_state && s.diag_state > 0 && slot < EDGE_SLOTS {
            let name = value_label("DiagStatus", "DiagState", s.diag_state);
            self.edge(slot, &name, t_ns);
        }
        self.prev_state = s.diag_state;
        self.last_status = Some(s);
    }

    fn on_trust(&mut self, t_ns: u64, t: DiagTrust) {
        let t_s = self.rel_s(t_ns);
        if self.rig_ok_ns.is_none() && value_label("DiagTrust", "RigCheck", t.rig_check) == "ok" {
            self.rig_ok_ns = Some(t_ns);
        }
        let prev = self.last_trust;
        for (name, now, was) in trust_flags(&t, prev.as_ref()) {
            if now && !was {
                self.rig_events.push(RigCheckEvent {
                    reason: name.into(),
                    from_s: t_s,
                    until_s: None,
                });
            } else if !now
                && was
                && let Some(e) = self
                    .rig_events
                    .iter_mut()
                    .rev()
                    .find(|e| e.reason == name && e.until_s.is_none())
            {
                e.until_s = Some(t_s);
            }
        }
        for (name, kind, now, was) in fault_flags(&t, prev.as_ref()) {
            if now && !was {
                let delay_s = self
                    .faults
                    .iter()
                    .filter(|f| kind.contains(&f.kind.as_str()) && f.onset_s <= t_s)
                    .map(|f| t_s - f.onset_s)
                    .fold(None, |m: Option<f64>, d| Some(m.map_or(d, |m| m.min(d))));
                self.isolated.push(IsolatedFaultReport {
                    fault: name.into(),
                    t_s,
                    delay_s,
                });
            }
        }
        self.last_trust = Some(t);
    }

    /// The summary.
    pub fn finish(&self, duration_s: f64) -> Summary {
        let mut frames = BTreeMap::new();
        for (&(id, ext), &(sent, received, recorded)) in &self.counts {
            let name = self
                .bus
                .db
                .message_by_id(id, ext)
                .map(|m| m.name.clone())
                .unwrap_or_else(|| format!("unknown_0x{id:X}{}", if ext { "x" } else { "" }));
            let e: &mut FrameCounts = frames.entry(name).or_default();
            e.sent += sent;
            e.received += received;
            e.recorded += recorded;
        }
        let lat = &self.latencies;
        let pct = |p: f64| -> f64 { lat.quantile_ns(p) * 1e-6 / self.speed };
        let s = self.last_status;
        let e = self.last_estimate;
        let t = self.last_truth;
        let mut diag_counters = BTreeMap::new();
        if let Some(c) = &self.diag_counters {
            diag_counters.insert("unknown_id_frames".into(), c.unknown_id_frames as u64);
            diag_counters.insert("bad_dlc_frames".into(), c.bad_dlc_frames as u64);
            diag_counters.insert("sensor_timeouts".into(), c.sensor_timeouts as u64);
            diag_counters.insert("stale_samples".into(), c.stale_samples as u64);
        }
        Summary {
            scenario: self.scenario.clone(),
            mode: self.mode.clone(),
            rig: self.bus.rig.clone(),
            start_utc: tankbench_rig::timebase::format_utc(self.start_ns),
            duration_s,
            interrupted: false,
            reached_s: duration_s,
            diagnosis_observed: self.has_status,
            frames,
            undecodable_frames: self.undecodable,
            faults: self.faults.clone(),
            detections: self.detections.clone(),
            false_alarms: self.false_alarms.clone(),
            estimate: EstimateReport {
                state: s
                    .map(|s| value_label("DiagStatus", "DiagState", s.diag_state))
                    .unwrap_or_default(),
                isolated_fault: s
                    .map(|s| value_label("DiagStatus", "IsolatedFault", s.isolated_fault))
                    .unwrap_or_default(),
                degree: s
                    .map(|s| value_label("DiagStatus", "LeakDegree", s.leak_degree))
                    .unwrap_or_default(),
                leak_area_cm2: e.map(|e| e.leak_area_cm2).unwrap_or(0.0),
                leak_flow_cm3s: e.map(|e| e.leak_flow_cm3s).unwrap_or(0.0),
                leak_flow_ci95_cm3s: e.map(|e| e.leak_flow_ci95_cm3s).unwrap_or(0.0),
                a_hat: e.map(|e| e.a_hat).unwrap_or(0.0),
                true_leak_area_cm2: t.map(|t| t.true_leak_area_cm2).unwrap_or(0.0),
                true_leak_flow_cm3s: t.map(|t| t.true_leak_flow_cm3s).unwrap_or(0.0),
                true_fault_kind: t
                    .map(|t| fault_label(t.true_fault_kind))
                    .unwrap_or_default(),
            },
            control: ControlReport {
                setpoint_cm: self.setpoint_cm,
                setpoint_reached: self.settled_ns.is_some(),
                settled_at_s: self.settled_ns.map(|n| self.rel_s(n)),
                settle_band_cm: self.band_cm,
                iae_cm_s: self.settled_ns.map(|_| self.iae),
                max_abs_error_cm: self.settled_ns.map(|_| self.max_e),
                mean_abs_error_cm: (self.n_e > 0).then(|| self.sum_e / self.n_e as f64),
            },
            latency: LatencyReport {
                samples: lat.count,
                p50_ms: pct(0.5),
                p99_ms: pct(0.99),
                max_ms: lat.max_ns as f64 * 1e-6 / self.speed,
            },
            diag_counters,
            rig_check: RigCheckReport {
                state: self
                    .last_trust
                    .map(|t| value_label("DiagTrust", "RigCheck", t.rig_check))
                    .unwrap_or_default(),
                reasons: self
                    .last_trust
                    .map(|t| {
                        trust_flags(&t, None)
                            .into_iter()
                            .filter(|(_, on, _)| *on)
                            .map(|(n, _, _)| n.to_string())
                            .collect()
                    })
                    .unwrap_or_default(),
                events: self.rig_events.clone(),
                ok_from_s: self.rig_ok_ns.map(|t| self.rel_s(t)),
                level_noise_ratio: self.last_trust.map(|t| t.level_noise_ratio).unwrap_or(0.0),
                flow_noise_ratio: self.last_trust.map(|t| t.flow_noise_ratio).unwrap_or(0.0),
            },
            isolated_faults: self.isolated.clone(),
            e2e: E2eReport {
                diag_node: self.diag_e2e.figures(),
                emulator: self.plant_e2e.figures(),
            },
            bus_faults: None,
            warnings: Vec::new(),
            verdicts: Vec::new(),
        }
    }
}

/// The rig check's reason flags of a DiagTrust frame: (reason, set now, set before).
fn trust_flags(t: &DiagTrust, prev: Option<&DiagTrust>) -> [(&'static str, bool, bool); 6] {
    let f = |t: &DiagTrust| {
        [
            t.rig_period_mismatch,
            t.rig_config_mismatch,
            t.rig_model_mismatch,
            t.rig_level_noise,
            t.rig_flow_noise,
            t.rig_out_of_range,
        ]
    };
    let now = f(t);
    let was = prev.map(f).unwrap_or([0; 6]);
    let names = [
        "period_mismatch",
        "config_mismatch",
        "model_mismatch",
        "level_noise",
        "flow_noise",
        "out_of_range",
    ];
    std::array::from_fn(|i| (names[i], now[i] != 0, was[i] != 0))
}

/// The fault flags of a DiagTrust frame: (fault, the ground-truth kinds it stands for, set
/// now, set before).
fn fault_flags(
    t: &DiagTrust,
    prev: Option<&DiagTrust>,
) -> [(&'static str, &'static [&'static str], bool, bool); 4] {
    let f = |t: &DiagTrust| {
        [
            t.fault_tank_leak,
            t.fault_pump,
            t.fault_level_sensor,
            t.fault_flow_sensor,
        ]
    };
    let now = f(t);
    let was = prev.map(f).unwrap_or([0; 4]);
    const KINDS: [(&str, &[&str]); 4] = [
        ("tank_leak", &["leak"]),
        ("pump", &["pump"]),
        ("level_sensor", &["level_gain", "level_bias"]),
        ("flow_sensor", &["flow_bias"]),
    ];
    std::array::from_fn(|i| (KINDS[i].0, KINDS[i].1, now[i] != 0, was[i] != 0))
}

/// The label of `code` in the value table of `message.signal` of tank.dbc.
pub fn value_label(message: &str, signal: &str, code: u8) -> String {
    msg::MESSAGES
        .iter()
        .find(|m| m.name == message)
        .and_then(|m| m.signals.iter().find(|s| s.name == signal))
        .and_then(|s| s.values.iter().find(|(v, _)| *v == code as i64))
        .map(|(_, l)| l.to_string())
        .unwrap_or_else(|| format!("invalid({code})"))
}

fn fault_label(code: u8) -> String {
    value_label("TruthLeak", "TrueFaultKind", code)
}

/// In lockstep every frame is sent by one node and received by the other.
impl FrameSink for Scorer {
    type Error = std::convert::Infallible;
    #[inline]
    fn on_frame(
        &mut self,
        t_ns: u64,
        frame: &CanFrame,
        _sender: Sender,
    ) -> Result<(), Self::Error> {
        let c = self.counts.entry((frame.id, frame.extended)).or_default();
        c.0 += 1;
        c.1 += 1;
        self.observe(t_ns, frame);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn e2e_counters_unwrap_past_16_bits_and_a_corrupted_frame_is_undone_by_the_next() {
        let mut u = E2eUnwrap::default();
        assert_eq!(u.figures(), None);
        u.add([65_000, 0, 0, 3]);
        u.add([64, 1, 0, 3]); // wrapped: 600 more
        assert_eq!(u.figures().unwrap().ok_frames, 65_600);
        u.add([64 ^ 0x400, 1, 0, 3]); // a flipped bit
        u.add([100, 1, 0, 4]);
        let f = u.figures().unwrap();
        assert_eq!((f.ok_frames, f.lost_frames, f.crc_errors), (65_636, 1, 4));
    }

    #[test]
    fn latency_histogram_quantiles_are_within_one_percent_and_memory_is_bounded() {
        let mut h = LatencyHistogram::new();
        for ns in 1..=100_000u64 {
            h.add(ns * 1000);
        }
        let p50 = h.quantile_ns(0.5);
        assert!((p50 / 50_000_000.0 - 1.0).abs() < 0.01, "{p50}");
        let p99 = h.quantile_ns(0.99);
        assert!((p99 / 99_000_000.0 - 1.0).abs() < 0.01, "{p99}");
        assert_eq!(h.max_ns, 100_000_000);
        assert_eq!(h.bins.len(), 2800);
        h.add(0);
        assert_eq!(LatencyHistogram::new().quantile_ns(0.5), 0.0);
    }
}
