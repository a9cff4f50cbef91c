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

/// Smallest accepted RK4 sub-step (s): 10,000 sub-steps per simulated second bound the work
/// of a run (a 30-day scenario at this step is about 2.6e10 sub-steps, not days of work; the
/// default 0.02 s is already far below the rig's fastest time constant).
pub const MIN_RK4_STEP_S: f64 = 1e-4;

/// Largest tank cross-section accepted (cm^2): 100 m^2.
pub const MAX_AREA_CM2: f64 = 1e6;

/// Largest tank height accepted (cm): 100 m.
pub const MAX_HEIGHT_CM: f64 = 1e4;

/// Largest pump gain accepted (cm^3/s per %): 10 m^3/s at 100 %.
pub const MAX_PUMP_GAIN: f64 = 1e5;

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
    /// Fixed RK4 sub-step (s). Default 0.02 (5 sub-steps per 100 ms sample).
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
            rk4_step_s: 0.02,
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

impl ParamError {
    /// The field at fault, as in the TOML table `[plant]`.
    pub fn field(&self) -> &'static str {
        match self {
            ParamError::OutOfRange { field, .. } => field,
        }
    }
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
        let within = |v: f64, lo: f64, hi: f64| (lo..=hi).contains(&v);
        check(
            "area1_cm2",
            "in [1, 1e6] cm^2",
            self.area1_cm2,
            within(self.area1_cm2, 1.0, MAX_AREA_CM2),
        )?;
        check(
            "area2_cm2",
            "in [1, 1e6] cm^2",
            self.area2_cm2,
            within(self.area2_cm2, 1.0, MAX_AREA_CM2),
        )?;
        check(
            "height1_cm",
            "in [1, 1e4] cm",
            self.height1_cm,
            within(self.height1_cm, 1.0, MAX_HEIGHT_CM),
        )?;
        check(
            "height2_cm",
            "in [1, 1e4] cm",
            self.height2_cm,
            within(self.height2_cm, 1.0, MAX_HEIGHT_CM),
        )?;
        // A discharge area (coefficient x orifice) cannot exceed the tank it drains.
        let link_max = self.area1_cm2.min(self.area2_cm2);
        check(
            "c_db_cm2",
            "in [0, min(area1_cm2, area2_cm2)]",
            self.c_db_cm2,
            within(self.c_db_cm2, 0.0, link_max),
        )?;
        check(
            "c_do_cm2",
            "in [0, area2_cm2]",
            self.c_do_cm2,
            within(self.c_do_cm2, 0.0, self.area2_cm2),
        )?;
        check(
            "g_cm_s2",
            "in [1, 1e4] cm/s^2",
            self.g_cm_s2,
            within(self.g_cm_s2, 1.0, 1e4),
        )?;
        let k = self.pump_gain_cm3s_per_pct;
        check(
            "pump_gain_cm3s_per_pct",
            "in (0, 1e5] cm^3/s per %",
            k,
            k > 0.0 && k <= MAX_PUMP_GAIN,
        )?;
        check(
            "pump_a_per_s",
            "in [1e-4, 1e3] 1/s",
            self.pump_a_per_s,
            within(self.pump_a_per_s, 1e-4, 1e3),
        )?;
        check(
            "pump_b_per_s",
            "in [1e-4, 1e3] 1/s",
            self.pump_b_per_s,
            within(self.pump_b_per_s, 1e-4, 1e3),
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
        check(
            "rk4_step_s",
            "in [1e-4, 1] s (at most 10,000 RK4 sub-steps per simulated second)",
            h,
            within(h, MIN_RK4_STEP_S, 1.0),
        )?;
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

/// Derived constants used by the right-hand side, with the tank areas folded in so the
/// level derivatives need no division and one multiplication less on the critical path.
#[derive(Clone, Copy, Debug)]
struct Coeffs {
    inv_a1: f64,
    /// C_db sqrt(2g), 0 in single-tank.
    k_link: f64,
    /// C_do sqrt(2g).
    k_out: f64,
    sqrt_2g: f64,
    /// k_link / A1, k_link / A2, k_out / A2, sqrt(2g) / A1.
    k_link_a1: f64,
    k_link_a2: f64,
    k_out_a2: f64,
    sqrt_2g_a1: f64,
    /// k_link / A1 + k_link / A2: the link root's weight in d(H1 - H2)/dt.
    k_link_sum: f64,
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
        let k_link = c_db * sqrt_2g;
        let k_out = p.c_do_cm2 * sqrt_2g;
        Coeffs {
            inv_a1: 1.0 / p.area1_cm2,
            k_link,
            k_out,
            sqrt_2g,
            k_link_a1: k_link / p.area1_cm2,
            k_link_a2: k_link / p.area2_cm2,
            k_out_a2: k_out / p.area2_cm2,
            sqrt_2g_a1: sqrt_2g / p.area1_cm2,
            k_link_sum: k_link / p.area1_cm2 + k_link / p.area2_cm2,
            pump_k: p.pump_gain_cm3s_per_pct,
            a: p.pump_a_per_s,
            b: p.pump_b_per_s,
        }
    }

    /// Flows (link, out, leak) in cm^3/s for levels h1, h2 (clamped at 0) and leak area.
    fn flows(&self, h1_cm: f64, h2_cm: f64, leak_area_cm2: f64) -> (f64, f64, f64) {
        let h1 = h1_cm.max(0.0);
        let h2 = h2_cm.max(0.0);
        let dh = h1 - h2;
        let q_link = self.k_link * dh.abs().sqrt().copysign(dh); // eqs. (3), (4), signed
        let q_out = self.k_out * h2.sqrt(); // eq. (4)
        let q_leak = leak_area_cm2 * self.sqrt_2g * h1.sqrt(); // eq. (2)
        (q_link, q_out, q_leak)
    }

    /// The square roots of one right-hand-side evaluation, on levels clamped at 0 (so no
    /// square root of a negative number is ever taken): sqrt|H1 - H2| with the sign of
    /// H1 - H2 (`dh_cm`, computed by the caller) kept apart, sqrt(H2), and sqrt(H1) only when there is a leak. Negative stage
    /// levels (an RK4 overshoot near an empty tank) take the rare, out-of-line path.
    #[inline(always)]
    fn roots(h1_cm: f64, h2_cm: f64, dh_cm: f64, leak_area_cm2: f64) -> Roots {
        if h1_cm < 0.0 || h2_cm < 0.0 {
            return Self::roots_clamped(h1_cm, h2_cm, leak_area_cm2);
        }
        let dh = dh_cm;
        Roots {
            link_abs: dh.abs().sqrt(),
            link_sign: 1.0_f64.copysign(dh),
            out: h2_cm.sqrt(),
            leak: if leak_area_cm2 > 0.0 {
                h1_cm.sqrt()
            } else {
                0.0
            },
        }
    }

    #[cold]
    #[inline(never)]
    fn roots_clamped(h1_cm: f64, h2_cm: f64, leak_area_cm2: f64) -> Roots {
        let h1 = h1_cm.max(0.0);
        let h2 = h2_cm.max(0.0);
        let dh = h1 - h2;
        Roots {
            link_abs: dh.abs().sqrt(),
            link_sign: 1.0_f64.copysign(dh),
            out: h2.sqrt(),
            leak: if leak_area_cm2 > 0.0 { h1.sqrt() } else { 0.0 },
        }
    }

    /// dH1/dt and dH2/dt (cm/s) from the roots, pump flow `qi` (>= 0) and leak area:
    /// eqs. (2)-(4) divided by the areas.
    #[inline(always)]
    fn level_rates(&self, r: &Roots, qi: f64, leak_area_cm2: f64) -> [f64; 2] {
        [
            qi * self.inv_a1
                - (self.k_link_a1 * r.link_sign) * r.link_abs
                - leak_area_cm2 * self.sqrt_2g_a1 * r.leak,
            (self.k_link_a2 * r.link_sign) * r.link_abs - self.k_out_a2 * r.out,
        ]
    }

    /// H + c dH/dt for both levels, with the rates of (`r`, `qi`, `leak`), and their
    /// difference H1 - H2, associated so that sqrt|H1 - H2|, the last value to arrive, meets
    /// only one multiply and one add on the way to the next square root. Returns
    /// [H1, H2, H1 - H2].
    #[inline(always)]
    fn levels_after(
        &self,
        h: [f64; 2],
        c: f64,
        r: &Roots,
        qi: f64,
        leak_area_cm2: f64,
    ) -> [f64; 3] {
        let pump_part = (c * self.inv_a1) * qi;
        let leak_part = (c * leak_area_cm2 * self.sqrt_2g_a1) * r.leak;
        let out_part = (c * self.k_out_a2) * r.out;
        let signed_c = c * r.link_sign;
        let base1 = (h[0] + pump_part) - leak_part;
        [
            base1 - (signed_c * self.k_link_a1) * r.link_abs,
            (h[1] - out_part) + (signed_c * self.k_link_a2) * r.link_abs,
            // d(H1 - H2)/dt directly: the outlet root meets one multiply and two adds.
            ((h[0] - h[1]) + pump_part - leak_part + out_part)
                - (signed_c * self.k_link_sum) * r.link_abs,
        ]
    }

    /// d(x_a)/dt and dQi/dt (cm^3/s^2), eq. (1), for the delayed command times the pump
    /// factor.
    #[inline(always)]
    fn pump_rates(&self, xa: f64, qi: f64, u_eff_pct: f64) -> [f64; 2] {
        [self.a * (self.pump_k * u_eff_pct - xa), self.b * (xa - qi)]
    }

    /// One classical RK4 step of length `dt` of the state x = [H1, H2, x_a, Qi] with the
    /// delayed command `u_d` (%), the leak areas and pump factors at t, t + dt/2, t + dt.
    ///
    /// Mathematically the textbook scheme (k1..k4 at x, x + dt/2 k1, x + dt/2 k2, x + dt k3;
    /// x + dt/6 (k1 + 2 k2 + 2 k3 + k4)); the level updates are only re-associated (see
    /// [`Coeffs::levels_after`]) to shorten the square-root dependency chain, which bounds the
    /// speed.
    #[inline(always)]
    fn rk4_step(
        &self,
        x: &[f64; 4],
        dt: f64,
        u_d: f64,
        leak: [f64; 3],
        gain: [f64; 3],
    ) -> [f64; 4] {
        let half = 0.5 * dt;
        let h = [x[0], x[1]];
        // Stage 1 at x.
        let q1 = x[3].max(0.0);
        let r1 = Self::roots(x[0], x[1], x[0] - x[1], leak[0]);
        let d1 = self.level_rates(&r1, q1, leak[0]);
        let p1 = self.pump_rates(x[2], x[3], u_d * gain[0]);
        // Stage 2 at x + dt/2 k1.
        let h2s = self.levels_after(h, half, &r1, q1, leak[0]);
        let (xa2, qi2) = (x[2] + half * p1[0], x[3] + half * p1[1]);
        let q2 = qi2.max(0.0);
        let r2 = Self::roots(h2s[0], h2s[1], h2s[2], leak[1]);
        let d2 = self.level_rates(&r2, q2, leak[1]);
        let p2 = self.pump_rates(xa2, qi2, u_d * gain[1]);
        // Stage 3 at x + dt/2 k2.
        let h3s = self.levels_after(h, half, &r2, q2, leak[1]);
        let (xa3, qi3) = (x[2] + half * p2[0], x[3] + half * p2[1]);
        let q3 = qi3.max(0.0);
        let r3 = Self::roots(h3s[0], h3s[1], h3s[2], leak[1]);
        let d3 = self.level_rates(&r3, q3, leak[1]);
        let p3 = self.pump_rates(xa3, qi3, u_d * gain[1]);
        // Stage 4 at x + dt k3.
        let h4s = self.levels_after(h, dt, &r3, q3, leak[1]);
        let (xa4, qi4) = (x[2] + dt * p3[0], x[3] + dt * p3[1]);
        let q4 = qi4.max(0.0);
        let r4 = Self::roots(h4s[0], h4s[1], h4s[2], leak[2]);
        let p4 = self.pump_rates(xa4, qi4, u_d * gain[2]);
        // Combination: x + dt/6 (k1 + 2 k2 + 2 k3 + k4), the k4 level rates folded in last.
        let w = dt / 6.0;
        let partial = [
            h[0] + w * (d1[0] + 2.0 * (d2[0] + d3[0])),
            h[1] + w * (d1[1] + 2.0 * (d2[1] + d3[1])),
        ];
        let levels = self.levels_after(partial, w, &r4, q4, leak[2]);
        [
            levels[0],
            levels[1],
            x[2] + w * (p1[0] + 2.0 * (p2[0] + p3[0]) + p4[0]),
            x[3] + w * (p1[1] + 2.0 * (p2[1] + p3[1]) + p4[1]),
        ]
    }
}

/// Square roots of one right-hand-side evaluation (see [`Coeffs::roots`]).
#[derive(Clone, Copy, Debug)]
struct Roots {
    /// sqrt|H1 - H2| (cm^0.5).
    link_abs: f64,
    /// sign(H1 - H2) as +-1 (the link flow's direction).
    link_sign: f64,
    /// sqrt(H2) (cm^0.5).
    out: f64,
    /// sqrt(H1) (cm^0.5), 0 without leak.
    leak: f64,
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
    rk4_steps: u64,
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
            rk4_steps: 0,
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
            self.prune_history();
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
        self.prune_history();
    }

    /// Drops the commands superseded before the current time minus T_d: the front entry is
    /// then u(t - T_d) now.
    fn prune_history(&mut self) {
        let td = self.params.pump_delay_s;
        while self.history.len() >= 2 && self.history[1].0 + td <= self.t_s + TIME_EPS_S {
            self.history.pop_front();
        }
    }

    /// RK4 over [t0, t1] where u_d is constant and fault values are smooth.
    fn integrate_segment(&mut self, t0: f64, t1: f64, u_d: f64, h: f64) {
        let c = self.coeffs;
        let ramping = self.faults.dynamics_ramping_within(t0, t1);
        let t_mid = 0.5 * (t0 + t1);
        let (leak_const, gain_const) = self.faults.dynamics_at(t_mid);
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
            let t_half = t + 0.5 * dt;
            x = if ramping {
                let f = &self.faults;
                let (l0, g0) = f.dynamics_at(t);
                let (lh, gh) = f.dynamics_at(t_half);
                let (l1, g1) = f.dynamics_at(t_next);
                c.rk4_step(&x, dt, u_d, [l0, lh, l1], [g0, gh, g1])
            } else {
                c.rk4_step(&x, dt, u_d, [leak_const; 3], [gain_const; 3])
            };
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
            self.rk4_steps += 1;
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
            .rev()
            .find(|e| e.0 <= self.t_s + TIME_EPS_S)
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

    /// Number of RK4 steps taken since the start (partial steps included).
    pub fn rk4_step_count(&self) -> u64 {
        self.rk4_steps
    }

    /// Number of stored command-history entries (bounded: commands older than T_d are
    /// pruned as time advances).
    pub fn command_history_len(&self) -> usize {
        self.history.len()
    }

    /// The leak-free inflow that holds H1 at `h1_cm` (eqs. (3), (4) at steady state), whatever
    /// the pump can give: the water tank 2's outlet lets out, 0 for the single tank. `None` if
    /// the parameters are invalid, H1 is outside tank 1, or tank 2 would overflow.
    pub fn leak_free_inflow_cm3s(params: &PlantParams, h1_cm: f64) -> Option<f64> {
        // The strongest pump a plant may have (its validation bounds the gain).
        let strong = PlantParams {
            pump_gain_cm3s_per_pct: MAX_PUMP_GAIN,
            ..params.clone()
        };
        Plant::steady_state(&strong, h1_cm).map(|op| op.qi_cm3s)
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::faults::FaultSpec;
    use proptest::prelude::*;

    /// Textbook right-hand side of eqs. (1)-(4), written independently of [`Coeffs`].
    fn reference_rhs(p: &PlantParams, x: [f64; 4], u_d: f64, leak_cm2: f64) -> [f64; 4] {
        let two_g = 2.0 * p.g_cm_s2;
        let (h1, h2) = (x[0].max(0.0), x[1].max(0.0));
        let c_db = if p.config == TankConfig::TwoTank {
            p.c_db_cm2
        } else {
            0.0
        };
        let q_link = (h1 - h2).signum() * c_db * (two_g * (h1 - h2).abs()).sqrt();
        let q_out = p.c_do_cm2 * (two_g * h2).sqrt();
        let q_leak = leak_cm2 * (two_g * h1).sqrt();
        [
            (x[3].max(0.0) - q_link - q_leak) / p.area1_cm2,
            (q_link - q_out) / p.area2_cm2,
            p.pump_a_per_s * (p.pump_gain_cm3s_per_pct * u_d - x[2]),
            p.pump_b_per_s * (x[2] - x[3]),
        ]
    }

    /// Classical RK4 of [`reference_rhs`] over segments (t0, t1, u_d, leak), `n` equal steps
    /// per second of segment (at least one).
    fn reference_solution(p: &PlantParams, segments: &[(f64, f64, f64, f64)], n: f64) -> [f64; 4] {
        let mut x = [p.h1_init_cm, p.h2_init_cm, 0.0, 0.0];
        for &(t0, t1, u, l) in segments {
            let steps = ((t1 - t0) * n).ceil().max(1.0);
            let h = (t1 - t0) / steps;
            for _ in 0..steps as u64 {
                let add = |x: [f64; 4], c: f64, k: [f64; 4]| {
                    [
                        x[0] + c * k[0],
                        x[1] + c * k[1],
                        x[2] + c * k[2],
                        x[3] + c * k[3],
                    ]
                };
                let k1 = reference_rhs(p, x, u, l);
                let k2 = reference_rhs(p, add(x, h / 2.0, k1), u, l);
                let k3 = reference_rhs(p, add(x, h / 2.0, k2), u, l);
                let k4 = reference_rhs(p, add(x, h, k3), u, l);
                for j in 0..4 {
                    x[j] += h / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j]);
                }
            }
        }
        x
    }

    fn plant(p: PlantParams) -> Plant {
        Plant::new(p).expect("valid params")
    }

    /// Advances in `dt` calls up to `t_end`.
    fn run(plant: &mut Plant, t_end: f64, dt: f64) {
        let mut k = (plant.time_s() / dt).round() as u64;
        while plant.time_s() < t_end {
            k += 1;
            plant.advance_to((k as f64 * dt).min(t_end));
        }
    }

    /// The 200 s scenario of the accuracy tests: commands and an abrupt leak at instants
    /// that are not multiples of the RK4 sub-step.
    fn accuracy_scenario(call_dt: f64) -> Plant {
        let p = PlantParams {
            h1_init_cm: 20.0,
            h2_init_cm: 5.0,
            ..PlantParams::default()
        };
        let mut pl = plant(p);
        pl.set_faults(
            FaultSchedule::new(vec![FaultSpec::new(FaultKind::Leak, 120.0071, 0.03)]).unwrap(),
        );
        pl.set_pump_cmd(0.0, 60.0);
        run(&mut pl, 80.003, call_dt);
        pl.set_pump_cmd(80.003, 30.0);
        run(&mut pl, 200.0, call_dt);
        pl
    }

    #[test]
    fn rk4_matches_64x_finer_independent_reference_within_1e_6_cm_over_200_s() {
        let pl = accuracy_scenario(0.1);
        let p = pl.params().clone();
        let segments = [
            (0.0, 1.0, 0.0, 0.0),
            (1.0, 81.003, 60.0, 0.0),
            (81.003, 120.0071, 30.0, 0.0),
            (120.0071, 200.0, 30.0, 0.03),
        ];
        let x = reference_solution(&p, &segments, 6400.0);
        let s = pl.state();
        assert!(
            (s.h1_cm - x[0]).abs() < 1e-6,
            "H1 {} vs reference {}",
            s.h1_cm,
            x[0]
        );
        assert!(
            (s.h2_cm - x[1]).abs() < 1e-6,
            "H2 {} vs reference {}",
            s.h2_cm,
            x[1]
        );
        assert!(
            (s.qi_cm3s - x[3]).abs() < 1e-6,
            "Qi {} vs reference {}",
            s.qi_cm3s,
            x[3]
        );
        // The scenario really exercised the dynamics (not a trivially flat run).
        assert!(s.h1_cm > 5.0 && s.leak_flow_cm3s > 1.0 && (s.h1_cm - 20.0).abs() > 1.0);
    }

    #[test]
    fn results_do_not_depend_on_call_granularity_within_1e_9_cm() {
        let a = accuracy_scenario(0.1).state();
        let b = accuracy_scenario(0.037).state();
        let c = accuracy_scenario(200.0).state();
        for other in [b, c] {
            assert!(
                (a.h1_cm - other.h1_cm).abs() < 1e-9,
                "{} vs {}",
                a.h1_cm,
                other.h1_cm
            );
            assert!(
                (a.h2_cm - other.h2_cm).abs() < 1e-9,
                "{} vs {}",
                a.h2_cm,
                other.h2_cm
            );
        }
    }

    #[test]
    fn mass_balance_a1_dh1_plus_a2_dh2_equals_integrated_net_inflow() {
        let p = PlantParams {
            h1_init_cm: 10.0,
            h2_init_cm: 2.0,
            ..PlantParams::default()
        };
        let mut leak = FaultSpec::new(FaultKind::Leak, 100.0, 0.04);
        leak.ramp_s = 200.0;
        let mut pl = plant(p.clone());
        pl.set_faults(FaultSchedule::new(vec![leak]).unwrap());
        let v0 = p.area1_cm2 * p.h1_init_cm + p.area2_cm2 * p.h2_init_cm;
        let net = |s: &PlantState| s.qi_cm3s - s.q_out_cm3s - s.leak_flow_cm3s;
        let mut prev = pl.state();
        let mut integral_cm3 = 0.0;
        let dt = 0.005;
        pl.set_pump_cmd(0.0, 10.0);
        for k in 1..=120_000u32 {
            let t = f64::from(k) * dt;
            if k % 20_000 == 0 {
                pl.set_pump_cmd(t, f64::from(k / 20_000 + 1) * 10.0);
            }
            pl.advance_to(t);
            let s = pl.state();
            integral_cm3 += 0.5 * dt * (net(&prev) + net(&s)); // trapezoid
            prev = s;
        }
        let s = pl.state();
        assert!(s.spilled_cm3 == 0.0 && s.empty_clamp_cm3 == 0.0, "{s:?}");
        let dv = p.area1_cm2 * s.h1_cm + p.area2_cm2 * s.h2_cm - v0;
        assert!(dv.abs() > 1000.0, "the run must move water: dV = {dv}");
        assert!(
            (dv - integral_cm3).abs() < 1e-4,
            "A1 dH1 + A2 dH2 = {dv} cm^3, integral of Qi - Qo - Ql = {integral_cm3} cm^3"
        );
    }

    #[test]
    fn overflow_holds_level_at_top_and_spills_qi_minus_link_flow() {
        let mut pl = plant(PlantParams::default());
        pl.set_pump_cmd(0.0, 100.0);
        run(&mut pl, 2000.0, 0.1);
        let s0 = pl.state();
        assert_eq!(s0.h1_cm, 60.0);
        assert!(s0.overflow);
        assert!(s0.h2_cm < 60.0);
        run(&mut pl, 2010.0, 0.1);
        let s1 = pl.state();
        let expected = (100.0 - s1.q_link_cm3s) * 10.0;
        assert!(
            ((s1.spilled_cm3 - s0.spilled_cm3) - expected).abs() < 1e-3 * expected,
            "spilled {} vs {expected}",
            s1.spilled_cm3 - s0.spilled_cm3
        );
        // Stop the pump: the level drops and the overflow flag clears.
        pl.set_pump_cmd(2010.0, 0.0);
        run(&mut pl, 2030.0, 0.1);
        assert!(!pl.state().overflow && pl.state().h1_cm < 60.0);
    }

    #[test]
    fn default_operating_point_at_h1_30_cm_is_h2_15_q_42_87_u_42_87() {
        let op = Plant::steady_state(&PlantParams::default(), 30.0).unwrap();
        assert!((op.h2_cm - 15.0).abs() < 1e-12);
        let q = 0.25 * (2.0_f64 * 980.0 * 15.0).sqrt();
        assert!((op.qi_cm3s - q).abs() < 1e-9 && (q - 42.87).abs() < 0.005);
        assert!((op.u_pct - q).abs() < 1e-9);
        assert!((op.q_link_cm3s - op.q_out_cm3s).abs() < 1e-9);
        assert_eq!(op.leak_flow_cm3s, 0.0);
        assert!(Plant::steady_state(&PlantParams::default(), 61.0).is_none());
        let weak = PlantParams {
            pump_gain_cm3s_per_pct: 0.5,
            ..PlantParams::default()
        };
        assert!(Plant::steady_state(&weak, 60.0).is_none(), "needs > 100 %");
        assert!(Plant::steady_state_with_leak(&PlantParams::default(), 30.0, -0.1).is_none());
    }

    #[test]
    fn constant_command_converges_to_analytic_steady_state() {
        let p = PlantParams {
            h1_init_cm: 25.0,
            h2_init_cm: 12.0,
            ..PlantParams::default()
        };
        let op = Plant::steady_state(&p, 30.0).unwrap();
        let mut pl = plant(p);
        pl.set_pump_cmd(0.0, op.u_pct);
        pl.advance_to(5000.0);
        let s = pl.state();
        assert!((s.h1_cm - 30.0).abs() < 1e-6, "H1 = {}", s.h1_cm);
        assert!((s.h2_cm - op.h2_cm).abs() < 1e-6, "H2 = {}", s.h2_cm);
        assert!((s.qi_cm3s - op.qi_cm3s).abs() < 1e-9, "Qi = {}", s.qi_cm3s);
        assert!((s.q_out_cm3s - op.q_out_cm3s).abs() < 1e-6);
    }

    /// The H1 whose steady command (with leak) is `u_pct`, by bisection.
    fn steady_h1_for(p: &PlantParams, u_pct: f64, leak_cm2: f64) -> f64 {
        let (mut lo, mut hi) = (0.0, p.height1_cm);
        for _ in 0..200 {
            let mid = 0.5 * (lo + hi);
            match Plant::steady_state_with_leak(p, mid, leak_cm2) {
                Some(op) if op.u_pct < u_pct => lo = mid,
                _ => hi = mid,
            }
        }
        0.5 * (lo + hi)
    }

    #[test]
    fn leak_lowers_open_loop_steady_h1_to_the_predicted_level() {
        let p = PlantParams {
            h1_init_cm: 30.0,
            h2_init_cm: 15.0,
            ..PlantParams::default()
        };
        let u = Plant::steady_state(&p, 30.0).unwrap().u_pct;
        let predicted = steady_h1_for(&p, u, 0.05);
        assert!(
            predicted < 29.0,
            "a 0.05 cm^2 leak must lower H1 visibly: {predicted}"
        );
        let mut pl = plant(p.clone());
        pl.set_pump_cmd(0.0, u);
        pl.inject(Fault::new(FaultKind::Leak, 0.05, 0.0).unwrap(), 0.0);
        pl.advance_to(6000.0);
        let s = pl.state();
        assert!(
            (s.h1_cm - predicted).abs() < 1e-5,
            "H1 {} vs {predicted}",
            s.h1_cm
        );
        let op = Plant::steady_state_with_leak(&p, predicted, 0.05).unwrap();
        assert!((s.leak_flow_cm3s - op.leak_flow_cm3s).abs() < 1e-5);
        assert!((s.h2_cm - op.h2_cm).abs() < 1e-5);
    }

    #[test]
    fn leak_ramp_area_and_flow_follow_the_schedule() {
        let p = PlantParams {
            h1_init_cm: 40.0,
            ..PlantParams::default()
        };
        let mut spec = FaultSpec::new(FaultKind::Leak, 50.0, 0.04);
        spec.ramp_s = 100.0;
        let mut pl = plant(p);
        pl.set_faults(FaultSchedule::new(vec![spec]).unwrap());
        pl.advance_to(50.0);
        assert_eq!(pl.state().leak_area_cm2, 0.0);
        assert_eq!(pl.state().leak_flow_cm3s, 0.0);
        pl.advance_to(100.0);
        let s = pl.state();
        assert!((s.leak_area_cm2 - 0.02).abs() < 1e-15);
        let q = 0.02 * (2.0 * 980.0 * s.h1_cm).sqrt();
        assert!((s.leak_flow_cm3s - q).abs() < 1e-12);
        pl.advance_to(200.0);
        assert_eq!(pl.state().leak_area_cm2, 0.04);
        // Clearing stops the leak at once.
        pl.clear(FaultKind::Leak, 200.0);
        pl.advance_to(200.5);
        assert_eq!(pl.state().leak_flow_cm3s, 0.0);
    }

    #[test]
    fn pump_flow_stays_zero_until_the_delay_then_follows_the_second_order_lag() {
        // 10 ms sub-steps: this checks the delay and lag semantics to 1e-6 (the default
        // 20 ms step is within 1e-5 of the analytic response).
        let p = PlantParams {
            h1_init_cm: 10.0,
            h2_init_cm: 5.0,
            rk4_step_s: 0.01,
            ..PlantParams::default()
        };
        let (k, a, b, td) = (
            p.pump_gain_cm3s_per_pct,
            p.pump_a_per_s,
            p.pump_b_per_s,
            p.pump_delay_s,
        );
        let mut pl = plant(p);
        let t_step = 10.003; // not on the 10 ms grid
        pl.advance_to(t_step);
        pl.set_pump_cmd(t_step, 50.0);
        pl.advance_to(t_step + td - 1e-4);
        assert_eq!(pl.state().qi_cm3s, 0.0, "flow before T_d");
        assert_eq!(pl.state().pump_cmd_delayed_pct, 0.0);
        assert_eq!(pl.state().pump_cmd_pct, 50.0);
        for tau in [1e-3, 0.05, 0.3, 1.0, 2.5, 6.0] {
            pl.advance_to(t_step + td + tau);
            let analytic =
                k * 50.0 * (1.0 - (b * (-a * tau).exp() - a * (-b * tau).exp()) / (b - a));
            let qi = pl.state().qi_cm3s;
            assert!(
                (qi - analytic).abs() < 1e-6,
                "tau {tau}: Qi {qi} vs {analytic}"
            );
            assert_eq!(pl.state().pump_cmd_delayed_pct, 50.0);
        }
    }

    #[test]
    fn pump_fault_scales_steady_flow_by_its_gain() {
        let mut pl = plant(PlantParams::default());
        pl.set_pump_cmd(0.0, 40.0);
        pl.inject(Fault::new(FaultKind::Pump, 0.85, 0.0).unwrap(), 0.0);
        pl.advance_to(30.0);
        assert!(
            (pl.state().qi_cm3s - 34.0).abs() < 1e-9,
            "{}",
            pl.state().qi_cm3s
        );
        pl.clear(FaultKind::Pump, 30.0);
        pl.advance_to(60.0);
        assert!((pl.state().qi_cm3s - 40.0).abs() < 1e-9);
    }

    #[test]
    fn single_tank_without_leak_integrates_qi_over_a1_and_tank2_drains() {
        let p = PlantParams {
            config: TankConfig::SingleTank,
            h1_init_cm: 10.0,
            h2_init_cm: 20.0,
            ..PlantParams::default()
        };
        let mut pl = plant(p);
        pl.set_pump_cmd(0.0, 50.0);
        pl.advance_to(30.0);
        let s0 = pl.state();
        pl.advance_to(40.0);
        let s1 = pl.state();
        assert_eq!(s1.q_link_cm3s, 0.0);
        let rise = s1.h1_cm - s0.h1_cm;
        assert!((rise - 50.0 / 100.0 * 10.0).abs() < 1e-9, "rise {rise}");
        assert!(s1.h2_cm < s0.h2_cm && s0.h2_cm < 20.0);
        let op = Plant::steady_state_with_leak(pl.params(), 20.0, 0.02).unwrap();
        assert_eq!(op.h2_cm, 0.0);
        assert!((op.qi_cm3s - op.leak_flow_cm3s).abs() < 1e-12);
    }

    #[test]
    fn link_flow_is_negative_when_h2_exceeds_h1_and_refills_tank_1() {
        let p = PlantParams {
            h1_init_cm: 5.0,
            h2_init_cm: 40.0,
            ..PlantParams::default()
        };
        let mut pl = plant(p);
        let s = pl.state();
        let expected = -0.25 * (2.0 * 980.0 * 35.0_f64).sqrt();
        assert!(
            (s.q_link_cm3s - expected).abs() < 1e-12,
            "{}",
            s.q_link_cm3s
        );
        pl.advance_to(1.0);
        assert!(pl.state().h1_cm > 5.0 && pl.state().h2_cm < 40.0);
    }

    #[test]
    fn empty_tanks_without_inflow_stay_exactly_empty() {
        let mut pl = plant(PlantParams::default());
        pl.inject(Fault::new(FaultKind::Leak, 0.1, 0.0).unwrap(), 0.0);
        pl.advance_to(100.0);
        let s = pl.state();
        assert_eq!((s.h1_cm, s.h2_cm, s.qi_cm3s), (0.0, 0.0, 0.0));
        assert_eq!(s.empty_clamp_cm3, 0.0);
    }

    #[test]
    fn command_history_stays_bounded_over_a_long_run() {
        let mut pl = plant(PlantParams::default());
        for k in 1..=100_000u32 {
            let t = f64::from(k) * 0.1;
            pl.set_pump_cmd(t, f64::from(k % 97));
            pl.advance_to(t);
            assert!(
                pl.command_history_len() <= 12,
                "len {}",
                pl.command_history_len()
            );
        }
    }

    #[test]
    fn pump_command_is_clamped_and_nan_stops_the_pump() {
        let mut pl = plant(PlantParams::default());
        pl.set_pump_cmd(0.0, 150.0);
        assert_eq!(pl.state().pump_cmd_pct, 100.0);
        pl.advance_to(1.0);
        pl.set_pump_cmd(1.0, f64::NAN);
        assert_eq!(pl.state().pump_cmd_pct, 0.0);
        pl.set_pump_cmd(0.5, 20.0); // in the past: takes effect now
        assert_eq!(pl.state().pump_cmd_pct, 20.0);
        pl.advance_to(f64::INFINITY);
        pl.advance_to(f64::NAN);
        pl.advance_to(0.5);
        assert_eq!(pl.time_s(), 1.0);
    }

    #[test]
    fn validation_errors_name_the_field() {
        let p = PlantParams {
            area1_cm2: -3.0,
            ..PlantParams::default()
        };
        assert_eq!(
            Plant::new(p).unwrap_err().to_string(),
            "plant.area1_cm2 must be in [1, 1e6] cm^2, got -3"
        );
        type Edit = fn(&mut PlantParams);
        let cases: [(Edit, &str); 8] = [
            (
                |p| p.height2_cm = 0.0,
                "plant.height2_cm must be in [1, 1e4] cm",
            ),
            (
                |p| p.c_do_cm2 = f64::NAN,
                "plant.c_do_cm2 must be in [0, area2_cm2]",
            ),
            (
                |p| p.pump_b_per_s = 0.0,
                "plant.pump_b_per_s must be in [1e-4, 1e3] 1/s",
            ),
            (
                |p| p.pump_delay_s = -1.0,
                "plant.pump_delay_s must be in [0, 3600] s",
            ),
            (
                |p| p.h1_init_cm = 70.0,
                "plant.h1_init_cm must be in [0, height1_cm], got 70",
            ),
            (
                |p| p.rk4_step_s = 1e-9,
                "plant.rk4_step_s must be in [1e-4, 1] s",
            ),
            (
                |p| p.rk4_step_s = 0.5,
                "plant.rk4_step_s must be <= 2 / max(",
            ),
            (
                |p| p.g_cm_s2 = f64::INFINITY,
                "plant.g_cm_s2 must be in [1, 1e4]",
            ),
        ];
        for (edit, msg) in cases {
            let mut p = PlantParams::default();
            edit(&mut p);
            let err = p.validate().unwrap_err().to_string();
            assert!(err.starts_with(msg), "{err:?} should start with {msg:?}");
        }
        assert!(PlantParams::default().validate().is_ok());
    }

    #[test]
    fn plant_table_deserializes_with_defaults_and_rejects_unknown_fields() {
        let p: PlantParams = toml::from_str("config = \"single-tank\"\narea1_cm2 = 50.0").unwrap();
        assert_eq!(p.config, TankConfig::SingleTank);
        assert_eq!(p.area1_cm2, 50.0);
        assert_eq!(p.area2_cm2, 100.0);
        assert_eq!(p.pump_delay_s, 1.0);
        let empty: PlantParams = toml::from_str("").unwrap();
        assert_eq!(empty, PlantParams::default());
        let err = toml::from_str::<PlantParams>("area_cm2 = 5.0")
            .unwrap_err()
            .to_string();
        assert!(err.contains("area_cm2"), "{err}");
        let back: PlantParams = toml::from_str(&toml::to_string(&p).unwrap()).unwrap();
        assert_eq!(back, p);
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]
        #[test]
        fn levels_stay_within_zero_and_top_for_random_command_sequences(
            single in any::<bool>(),
            h1_init in 0.0..60.0f64,
            h2_init in 0.0..60.0f64,
            leak in prop_oneof![Just(0.0), 0.0..2.0f64],
            commands in proptest::collection::vec((0.01..20.0f64, 0.0..100.0f64), 1..25),
        ) {
            let p = PlantParams {
                config: if single { TankConfig::SingleTank } else { TankConfig::TwoTank },
                h1_init_cm: h1_init,
                h2_init_cm: h2_init,
                ..PlantParams::default()
            };
            let mut pl = Plant::new(p).unwrap();
            pl.inject(Fault::new(FaultKind::Leak, leak, 0.0).unwrap(), 0.0);
            let mut t = 0.0;
            for (dt, u) in commands {
                pl.set_pump_cmd(t, u);
                t += dt;
                pl.advance_to(t);
                let s = pl.state();
                prop_assert!((0.0..=60.0).contains(&s.h1_cm), "H1 {}", s.h1_cm);
                prop_assert!((0.0..=60.0).contains(&s.h2_cm), "H2 {}", s.h2_cm);
                prop_assert!(s.qi_cm3s >= 0.0 && s.qi_cm3s <= 100.0 + 1e-9);
                prop_assert!(s.q_out_cm3s.is_finite() && s.leak_flow_cm3s.is_finite());
                if s.overflow {
                    prop_assert!(s.h1_cm == 60.0 || s.h2_cm == 60.0);
                }
                if single {
                    prop_assert_eq!(s.q_link_cm3s, 0.0);
                }
            }
        }
    }
}
