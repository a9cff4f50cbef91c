//! The two-tank rig: motor-pump with pure delay (paper eq. (1)) feeding tank 1, link valve to
//! tank 2, tank 2 outlet, and the tank 1 leak (eqs. (2)-(4)). Sans-IO: time is passed in.
//!
//! States: H1, H2 (cm) and the two pump lag states x_a (after lag a) and Qi (after lag b), both
//! cm^3/s, so that Qi(s)/u(s) = K g_p a b e^{-s T_d} / ((s+a)(s+b)) (eq. (1)), K the pump gain
//! and g_p the pump degradation factor (1 when healthy):
//!
//! ```text
//! dx_a/dt = a (K g_p u(t - T_d) - x_a)                                  eq. (1), first lag
//! dQi/dt  = b (x_a - Qi)                                                eq. (1), second lag
//! A1 dH1/dt = Qi - sign(H1-H2) C_db sqrt(2g|H1-H2|) - C_dl sqrt(2g H1)  eqs. (2), (3)
//! A2 dH2/dt = sign(H1-H2) C_db sqrt(2g|H1-H2|) - C_do sqrt(2g H2)       eq. (4)
//! ```
//!
//! The link flow is signed (it flows back when H2 > H1) and is 0 in the single-tank
//! configuration (link valve closed, paper Section VI).
//!
//! # Integration
//! Fixed-step classical RK4 with sub-step `rk4_step_s`, measured from the start of each
//! *segment*. A segment ends at the requested time, at an instant where the delayed input
//! u(t - T_d) changes, or at a leak/pump fault breakpoint (onset, ramp end, end), so no RK4 step
//! straddles a discontinuity; the last step of a segment is shortened to land exactly on its
//! end. Breakpoints closer than [`TIME_EPS_S`] to a segment start or the requested time are
//! merged with it, which avoids sub-nanosecond steps from floating-point rounding.
//!
//! # Empty and full tanks
//! sqrt(h) has an infinite slope at h = 0, and an RK4 stage can overshoot below 0 near an empty
//! tank. The right-hand side therefore evaluates every square root on max(h, 0) (no water, no
//! outflow) and the pump flow on max(Qi, 0) (the pump cannot run backwards). After each step
//! the levels are clamped to [0, top]: the excess above a tank top is the spilled volume
//! (reported, with an overflow flag), and the (tiny, numerical) water added by clamping an
//! overshoot at 0 is reported too, so volume bookkeeping stays exact.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::faults::{Fault, FaultKind, FaultSchedule};

/// Two instants closer than this (s) are treated as one by the integrator (see module docs).
pub const TIME_EPS_S: f64 = 1e-9;

/// Largest accepted pump delay T_d (s).
pub const MAX_PUMP_DELAY_S: f64 = 3600.0;

/// Rig configuration.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Deserialize, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum TankConfig {
    /// Two tanks coupled by the link valve (paper Section II, Fig. 1). Default.
    #[default]
    TwoTank,
    /// Link valve closed (paper Section VI): tank 1's only outflow is the leak, so with no
    /// leak H1 integrates the inflow; tank 2 just drains.
    SingleTank,
}

/// Physical parameters of the rig: the scenario TOML table `[plant]`. Every field is optional
/// and defaults to the value documented on it.
///
/// With the defaults the two-tank operating point at H1 = 30 cm is H2 = 15 cm,
/// Qi = 0.25 sqrt(2 * 980 * 15) = 42.87 cm^3/s, u = 42.87 %.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlantParams {
    /// `"two-tank"` (default) or `"single-tank"` (link valve closed, Section VI).
    pub config: TankConfig,
    /// Cross-section A1 of tank 1 (cm^2). Default 100.
    pub area1_cm2: f64,
    /// Cross-section A2 of tank 2 (cm^2). Default 100.
    pub area2_cm2: f64,
    /// Height of tank 1's top (cm); water above it spills. Default 60.
    pub height1_cm: f64,
    /// Height of tank 2's top (cm). Default 60.
    pub height2_cm: f64,
    /// Link valve discharge coefficient times area, C_db (cm^2), eqs. (3), (4). Default 0.25.
    pub c_db_cm2: f64,
    /// Tank 2 outlet discharge coefficient times area, C_do (cm^2), eq. (4). Default 0.25.
    pub c_do_cm2: f64,
    /// Gravitational acceleration g (cm/s^2). Default 980 (paper).
    pub g_cm_s2: f64,
    /// Pump gain K: steady flow per % of command (cm^3/s per %). Default 1 (100 % -> 100 cm^3/s).
    pub pump_gain_cm3s_per_pct: f64,
    /// Pump lag a of eq. (1) (1/s). Default 2.
    pub pump_a_per_s: f64,
    /// Pump lag b of eq. (1) (1/s). Default 5.
    pub pump_b_per_s: f64,
    /// Pump pure delay T_d of eq. (1) (s). Default 1.
    pub pump_delay_s: f64,
    /// Initial H1 (cm). Default 0.
    pub h1_init_cm: f64,
    /// Initial H2 (cm). Default 0.
    pub h2_init_cm: f64,
    /// Fixed RK4 sub-step (s). Default 0.01.
    pub rk4_step_s: f64,
}

impl Default for PlantParams {
    fn default() -> Self {
        PlantParams {
            config: TankConfig::TwoTank,
            area1_cm2: 100.0,
            area2_cm2: 100.0,
            height1_cm: 60.0,
            height2_cm: 60.0,
            c_db_cm2: 0.25,
            c_do_cm2: 0.25,
            g_cm_s2: 980.0,
            pump_gain_cm3s_per_pct: 1.0,
            pump_a_per_s: 2.0,
            pump_b_per_s: 5.0,
            pump_delay_s: 1.0,
            h1_init_cm: 0.0,
            h2_init_cm: 0.0,
            rk4_step_s: 0.01,
        }
    }
}

/// A non-physical plant parameter; the message names the field, e.g.
/// `plant.area1_cm2 must be > 0, got -3`.
#[derive(Clone, Debug, PartialEq, Error)]
pub enum ParamError {
    /// A field is outside its physical range.
    #[error("plant.{field} must be {requirement}, got {value}")]
    OutOfRange {
        /// The field at fault (as in the TOML table `[plant]`).
        field: &'static str,
        /// The accepted range.
        requirement: &'static str,
        /// The offending value.
        value: f64,
    },
}

impl PlantParams {
    /// Rejects non-physical values with an error naming the field.
    pub fn validate(&self) -> Result<(), ParamError> {
        let check = |field, requirement, value: f64, ok: bool| {
            if value.is_finite() && ok {
                Ok(())
            } else {
                Err(ParamError::OutOfRange {
                    field,
                    requirement,
                    value,
                })
            }
        };
        check("area1_cm2", "> 0", self.area1_cm2, self.area1_cm2 > 0.0)?;
        check("area2_cm2", "> 0", self.area2_cm2, self.area2_cm2 > 0.0)?;
        check("height1_cm", "> 0", self.height1_cm, self.height1_cm > 0.0)?;
        check("height2_cm", "> 0", self.height2_cm, self.height2_cm > 0.0)?;
        check("c_db_cm2", ">= 0", self.c_db_cm2, self.c_db_cm2 >= 0.0)?;
        check("c_do_cm2", ">= 0", self.c_do_cm2, self.c_do_cm2 >= 0.0)?;
        check("g_cm_s2", "> 0", self.g_cm_s2, self.g_cm_s2 > 0.0)?;
        let k = self.pump_gain_cm3s_per_pct;
        check("pump_gain_cm3s_per_pct", "> 0", k, k > 0.0)?;
        check(
            "pump_a_per_s",
            "> 0",
            self.pump_a_per_s,
            self.pump_a_per_s > 0.0,
        )?;
        check(
            "pump_b_per_s",
            "> 0",
            self.pump_b_per_s,
            self.pump_b_per_s > 0.0,
        )?;
        let td = self.pump_delay_s;
        check(
            "pump_delay_s",
            "in [0, 3600] s",
            td,
            (0.0..=MAX_PUMP_DELAY_S).contains(&td),
        )?;
        let h1 = self.h1_init_cm;
        check(
            "h1_init_cm",
            "in [0, height1_cm]",
            h1,
            (0.0..=self.height1_cm).contains(&h1),
        )?;
        let h2 = self.h2_init_cm;
        check(
            "h2_init_cm",
            "in [0, height2_cm]",
            h2,
            (0.0..=self.height2_cm).contains(&h2),
        )?;
        let h = self.rk4_step_s;
        check("rk4_step_s", "in (0, 1] s", h, h > 0.0 && h <= 1.0)?;
        let fastest = self.pump_a_per_s.max(self.pump_b_per_s);
        check(
            "rk4_step_s",
            "<= 2 / max(pump_a_per_s, pump_b_per_s) for RK4 stability",
            h,
            h * fastest <= 2.0,
        )?;
        Ok(())
    }
}

/// True values of the plant at one instant.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlantState {
    /// Simulated time (s).
    pub t_s: f64,
    /// Level in tank 1, H1 (cm).
    pub h1_cm: f64,
    /// Level in tank 2, H2 (cm).
    pub h2_cm: f64,
    /// Pump discharge Qi (cm^3/s), never negative.
    pub qi_cm3s: f64,
    /// Link flow tank 1 -> tank 2 (cm^3/s), negative when it flows back; 0 in single-tank.
    pub q_link_cm3s: f64,
    /// Tank 2 outlet flow Q_o = C_do sqrt(2g H2) (cm^3/s).
    pub q_out_cm3s: f64,
    /// Leak orifice area C_dl (cm^2) now.
    pub leak_area_cm2: f64,
    /// Leak flow Q_l = C_dl sqrt(2g H1) (cm^3/s), eq. (2).
    pub leak_flow_cm3s: f64,
    /// True if a tank spilled over its top during the last integration sub-step.
    pub overflow: bool,
    /// The pump command acting on the pump lags now, u(t - T_d) (%).
    pub pump_cmd_delayed_pct: f64,
    /// The latest pump command in effect now, undelayed u(t) (%).
    pub pump_cmd_pct: f64,
    /// Total volume spilled over the tank tops since the start (cm^3).
    pub spilled_cm3: f64,
    /// Total volume added by clamping RK4 overshoots below empty to 0 (cm^3): a numerical
    /// artefact near empty tanks, normally ~0; kept for exact volume bookkeeping.
    pub empty_clamp_cm3: f64,
}

/// Analytic steady state of the rig for a given H1.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OperatingPoint {
    /// Level in tank 1 (cm).
    pub h1_cm: f64,
    /// Level in tank 2 (cm).
    pub h2_cm: f64,
    /// Pump discharge needed (cm^3/s).
    pub qi_cm3s: f64,
    /// Link flow (cm^3/s).
    pub q_link_cm3s: f64,
    /// Tank 2 outlet flow (cm^3/s).
    pub q_out_cm3s: f64,
    /// Leak flow (cm^3/s).
    pub leak_flow_cm3s: f64,
    /// Pump command needed with a healthy pump (%).
    pub u_pct: f64,
}

/// Derived constants used by the right-hand side.
#[derive(Clone, Copy, Debug)]
struct Coeffs {
    inv_a1: f64,
    inv_a2: f64,
    /// C_db sqrt(2g), 0 in single-tank.
    k_link: f64,
    /// C_do sqrt(2g).
    k_out: f64,
    sqrt_2g: f64,
    pump_k: f64,
    a: f64,
    b: f64,
}

impl Coeffs {
    fn new(p: &PlantParams) -> Coeffs {
        let sqrt_2g = (2.0 * p.g_cm_s2).sqrt();
        let c_db = match p.config {
            TankConfig::TwoTank => p.c_db_cm2,
            TankConfig::SingleTank => 0.0,
        };
        Coeffs {
            inv_a1: 1.0 / p.area1_cm2,
            inv_a2: 1.0 / p.area2_cm2,
            k_link: c_db * sqrt_2g,
            k_out: p.c_do_cm2 * sqrt_2g,
            sqrt_2g,
            pump_k: p.pump_gain_cm3s_per_pct,
            a: p.pump_a_per_s,
            b: p.pump_b_per_s,
        }
    }

    /// Flows (link, out, leak) for levels h1, h2 (clamped at 0) and leak area.
    #[inline(always)]
    fn flows(&self, h1_cm: f64, h2_cm: f64, leak_area_cm2: f64) -> (f64, f64, f64) {
        let h1 = h1_cm.max(0.0);
        let h2 = h2_cm.max(0.0);
        let dh = h1 - h2;
        let q_link = self.k_link * dh.abs().sqrt().copysign(dh); // eqs. (3), (4), signed
        let q_out = self.k_out * h2.sqrt(); // eq. (4)
        let q_leak = if leak_area_cm2 > 0.0 {
            leak_area_cm2 * self.sqrt_2g * h1.sqrt() // eq. (2)
        } else {
            0.0
        };
        (q_link, q_out, q_leak)
    }

    /// Right-hand side: x = [H1, H2, x_a, Qi], u_d = u(t - T_d) (%), pump factor g_p.
    #[inline(always)]
    fn rhs(&self, x: &[f64; 4], u_d: f64, leak_area_cm2: f64, pump_factor: f64) -> [f64; 4] {
        let (q_link, q_out, q_leak) = self.flows(x[0], x[1], leak_area_cm2);
        let qi = x[3].max(0.0);
        [
            (qi - q_link - q_leak) * self.inv_a1,              // eq. (3)
            (q_link - q_out) * self.inv_a2,                    // eq. (4)
            self.a * (self.pump_k * pump_factor * u_d - x[2]), // eq. (1), lag a
            self.b * (x[2] - x[3]),                            // eq. (1), lag b
        ]
    }
}

#[inline(always)]
fn axpy(x: &[f64; 4], h: f64, k: &[f64; 4]) -> [f64; 4] {
    [
        x[0] + h * k[0],
        x[1] + h * k[1],
        x[2] + h * k[2],
        x[3] + h * k[3],
    ]
}

/// The rig emulator: deterministic, time passed in.
#[derive(Clone, Debug)]
pub struct Plant {
    params: PlantParams,
    coeffs: Coeffs,
    t_s: f64,
    /// [H1 cm, H2 cm, x_a cm^3/s, Qi cm^3/s].
    x: [f64; 4],
    /// Piecewise-constant command history (effective time s, u %), sorted by time. The front
    /// entry is the one u(t - T_d) reads now; older entries are pruned.
    history: VecDeque<(f64, f64)>,
    faults: FaultSchedule,
    overflow: bool,
    spilled_cm3: f64,
    empty_clamp_cm3: f64,
}

impl Plant {
    /// A plant at t = 0 with the initial levels of `params`, pump at rest, command 0 %.
    pub fn new(params: PlantParams) -> Result<Plant, ParamError> {
        params.validate()?;
        let mut history = VecDeque::with_capacity(64);
        history.push_back((f64::NEG_INFINITY, 0.0));
        Ok(Plant {
            coeffs: Coeffs::new(&params),
            t_s: 0.0,
            x: [params.h1_init_cm, params.h2_init_cm, 0.0, 0.0],
            history,
            faults: FaultSchedule::empty(),
            overflow: false,
            spilled_cm3: 0.0,
            empty_clamp_cm3: 0.0,
            params,
        })
    }

    /// The parameters.
    pub fn params(&self) -> &PlantParams {
        &self.params
    }

    /// Current simulated time (s).
    pub fn time_s(&self) -> f64 {
        self.t_s
    }

    /// The fault schedule (also needed by the sensors for sensor faults).
    pub fn faults(&self) -> &FaultSchedule {
        &self.faults
    }

    /// Sets the pump command `u_pct` (clamped to 0..=100; NaN reads as 0, pump off) taking
    /// effect at `t_s`. A time before the current time, or before a previously set command,
    /// is moved up to that time (commands apply in call order).
    pub fn set_pump_cmd(&mut self, t_s: f64, u_pct: f64) {
        let u = if u_pct.is_nan() {
            0.0
        } else {
            u_pct.clamp(0.0, 100.0)
        };
        let last = self
            .history
            .back()
            .copied()
            .unwrap_or((f64::NEG_INFINITY, 0.0));
        let t_eff = t_s.max(self.t_s).max(last.0);
        if u == last.1 {
            return; // no change in the piecewise-constant input
        }
        match self.history.back_mut() {
            Some(entry) if entry.0 == t_eff => entry.1 = u,
            _ => self.history.push_back((t_eff, u)),
        }
    }

    /// Replaces the fault schedule (faults before the current time act from now on).
    pub fn set_faults(&mut self, faults: FaultSchedule) {
        self.faults = faults;
    }

    /// Injects `fault` at `t_s` (moved up to the current time if earlier).
    pub fn inject(&mut self, fault: Fault, t_s: f64) {
        let at_s = t_s.max(self.t_s);
        self.faults.prune_ended(self.t_s);
        self.faults.inject(fault, at_s);
    }

    /// Clears, at `t_s` (moved up to the current time if earlier), every present fault of
    /// `kind`.
    pub fn clear(&mut self, kind: FaultKind, t_s: f64) {
        let at_s = t_s.max(self.t_s);
        self.faults.clear(kind, at_s);
        self.faults.prune_ended(self.t_s);
    }

    /// The command u(t - T_d) acting at `t_s` (>= the history front).
    fn delayed_cmd_at(&self, t_s: f64) -> f64 {
        let td = self.params.pump_delay_s;
        self.history
            .iter()
            .take_while(|e| e.0 + td <= t_s + TIME_EPS_S)
            .last()
            .map_or(0.0, |e| e.1)
    }

    /// Integrates from the current time to `t_s`. A time not after the current time, or not
    /// finite, does nothing.
    pub fn advance_to(&mut self, t_s: f64) {
        if !(t_s.is_finite() && t_s > self.t_s) {
            return;
        }
        let td = self.params.pump_delay_s;
        let h = self.params.rk4_step_s;
        while self.t_s < t_s {
            let t0 = self.t_s;
            // Drop commands superseded before t0 - T_d; the front is u(t0 - T_d).
            while self.history.len() >= 2 && self.history[1].0 + td <= t0 + TIME_EPS_S {
                self.history.pop_front();
            }
            let u_d = self.history.front().map_or(0.0, |e| e.1);
            let mut t1 = t_s;
            if let Some(next) = self.history.get(1) {
                t1 = t1.min(next.0 + td);
            }
            if let Some(bp) = self.faults.next_breakpoint_after(t0 + TIME_EPS_S) {
                t1 = t1.min(bp);
            }
            if t_s - t1 < TIME_EPS_S {
                t1 = t_s;
            }
            self.integrate_segment(t0, t1, u_d, h);
        }
    }

    /// RK4 over [t0, t1] where u_d is constant and fault values are smooth.
    fn integrate_segment(&mut self, t0: f64, t1: f64, u_d: f64, h: f64) {
        let c = self.coeffs;
        let ramping = self.faults.dynamics_ramping_within(t0, t1);
        let t_mid = 0.5 * (t0 + t1);
        let leak_const = self.faults.leak_area_cm2(t_mid);
        let gain_const = self.faults.pump_gain(t_mid);
        let top1 = self.params.height1_cm;
        let top2 = self.params.height2_cm;
        let a1 = self.params.area1_cm2;
        let a2 = self.params.area2_cm2;
        let mut x = self.x;
        let mut t = t0;
        let mut i: u64 = 1;
        loop {
            #[allow(clippy::cast_precision_loss)]
            let mut t_next = t0 + (i as f64) * h;
            if t_next >= t1 - TIME_EPS_S {
                t_next = t1;
            }
            let dt = t_next - t;
            let (k1, k2, k3, k4);
            if ramping {
                let f = &self.faults;
                let th = t + 0.5 * dt;
                k1 = c.rhs(&x, u_d, f.leak_area_cm2(t), f.pump_gain(t));
                let (l, g) = (f.leak_area_cm2(th), f.pump_gain(th));
                k2 = c.rhs(&axpy(&x, 0.5 * dt, &k1), u_d, l, g);
                k3 = c.rhs(&axpy(&x, 0.5 * dt, &k2), u_d, l, g);
                k4 = c.rhs(
                    &axpy(&x, dt, &k3),
                    u_d,
                    f.leak_area_cm2(t_next),
                    f.pump_gain(t_next),
                );
            } else {
                k1 = c.rhs(&x, u_d, leak_const, gain_const);
                k2 = c.rhs(&axpy(&x, 0.5 * dt, &k1), u_d, leak_const, gain_const);
                k3 = c.rhs(&axpy(&x, 0.5 * dt, &k2), u_d, leak_const, gain_const);
                k4 = c.rhs(&axpy(&x, dt, &k3), u_d, leak_const, gain_const);
            }
            let w = dt / 6.0;
            for j in 0..4 {
                x[j] += w * (k1[j] + 2.0 * (k2[j] + k3[j]) + k4[j]);
            }
            // Levels stay in [0, top]: spill the excess, account for clamps at empty.
            let mut spilled = false;
            if x[0] > top1 {
                self.spilled_cm3 += (x[0] - top1) * a1;
                x[0] = top1;
                spilled = true;
            } else if x[0] < 0.0 {
                self.empty_clamp_cm3 -= x[0] * a1;
                x[0] = 0.0;
            }
            if x[1] > top2 {
                self.spilled_cm3 += (x[1] - top2) * a2;
                x[1] = top2;
                spilled = true;
            } else if x[1] < 0.0 {
                self.empty_clamp_cm3 -= x[1] * a2;
                x[1] = 0.0;
            }
            self.overflow = spilled;
            t = t_next;
            if t >= t1 {
                break;
            }
            i += 1;
        }
        self.x = x;
        self.t_s = t1;
    }

    /// True values now.
    pub fn state(&self) -> PlantState {
        let leak_area_cm2 = self.faults.leak_area_cm2(self.t_s);
        let (q_link, q_out, q_leak) = self.coeffs.flows(self.x[0], self.x[1], leak_area_cm2);
        let pump_cmd_pct = self
            .history
            .iter()
            .take_while(|e| e.0 <= self.t_s + TIME_EPS_S)
            .last()
            .map_or(0.0, |e| e.1);
        PlantState {
            t_s: self.t_s,
            h1_cm: self.x[0],
            h2_cm: self.x[1],
            qi_cm3s: self.x[3].max(0.0),
            q_link_cm3s: q_link,
            q_out_cm3s: q_out,
            leak_area_cm2,
            leak_flow_cm3s: q_leak,
            overflow: self.overflow,
            pump_cmd_delayed_pct: self.delayed_cmd_at(self.t_s),
            pump_cmd_pct,
            spilled_cm3: self.spilled_cm3,
            empty_clamp_cm3: self.empty_clamp_cm3,
        }
    }

    /// Number of stored command-history entries (bounded: commands older than T_d are
    /// pruned as time advances).
    pub fn command_history_len(&self) -> usize {
        self.history.len()
    }

    /// Analytic steady state without leak for a given H1 (see [`Plant::steady_state_with_leak`]).
    pub fn steady_state(params: &PlantParams, h1_cm: f64) -> Option<OperatingPoint> {
        Plant::steady_state_with_leak(params, h1_cm, 0.0)
    }

    /// Analytic steady state for a given H1 and leak area C_dl (cm^2), healthy pump.
    ///
    /// Two-tank: Q_link = Q_out gives C_db^2 (H1 - H2) = C_do^2 H2, so
    /// H2 = C_db^2 H1 / (C_db^2 + C_do^2) (eqs. (3), (4) with zero derivatives), and
    /// Qi = Q_out + Q_leak, u = Qi / K. Single-tank: H2 = 0 (drained), Qi = Q_leak.
    /// `None` if H1 is outside [0, height1], the leak area is negative or not finite, the
    /// needed command exceeds 100 %, H2 would exceed tank 2's top, or tank 2's steady level is
    /// undefined (no outlet and no link: any level is steady).
    pub fn steady_state_with_leak(
        params: &PlantParams,
        h1_cm: f64,
        leak_area_cm2: f64,
    ) -> Option<OperatingPoint> {
        if params.validate().is_err()
            || !(0.0..=params.height1_cm).contains(&h1_cm)
            || !(leak_area_cm2.is_finite() && leak_area_cm2 >= 0.0)
        {
            return None;
        }
        let c = Coeffs::new(params);
        let h2_cm = match params.config {
            TankConfig::TwoTank => {
                let db2 = params.c_db_cm2 * params.c_db_cm2;
                let do2 = params.c_do_cm2 * params.c_do_cm2;
                if db2 + do2 == 0.0 {
                    return None;
                }
                db2 * h1_cm / (db2 + do2)
            }
            TankConfig::SingleTank => {
                if params.c_do_cm2 == 0.0 {
                    return None;
                }
                0.0
            }
        };
        if h2_cm > params.height2_cm {
            return None;
        }
        let (q_link, q_out, q_leak) = c.flows(h1_cm, h2_cm, leak_area_cm2);
        let qi = q_link + q_leak; // dH1/dt = 0, eq. (3)
        let u_pct = qi / params.pump_gain_cm3s_per_pct;
        if u_pct > 100.0 {
            return None;
        }
        Some(OperatingPoint {
            h1_cm,
            h2_cm,
            qi_cm3s: qi,
            q_link_cm3s: q_link,
            q_out_cm3s: q_out,
            leak_flow_cm3s: q_leak,
            u_pct,
        })
    }
}
