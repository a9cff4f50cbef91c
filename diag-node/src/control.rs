//! Level controllers on H1 (paper Section II, Fig. 2): on/off with hysteresis, P, PI and PID,
//! plus the overfill interlock.
//!
//! All controllers take the measured level and the time step, and return the pump command in
//! percent, clamped to `[out_min_pct, out_max_pct]`. They are sans-IO and deterministic.
//!
//! The PID law is the paper's `u(s) = (k_p + k_I/s + k_D s) e(s)`, `e = r - h_1`, in its
//! practical form:
//! - the derivative acts on the filtered measurement, not on the error (no derivative kick on
//!   a setpoint change), through a first-order filter with time constant `tf_s`;
//! - anti-windup by back-calculation: when the output saturates, the integrator is driven back
//!   by `(u_sat - u) / tt_s`;
//! - a constant `bias_pct` (manual reset) is added to the output. For a P controller it removes
//!   the steady-state error at the nominal operating point; PI and PID integrate it away anyway.

use serde::{Deserialize, Serialize};
use tankbench_dbc::msg::CtrlMode;

/// Which control law closes the loop.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ControllerKind {
    /// On/off with hysteresis (a relay).
    Onoff,
    /// Proportional, with a manual-reset bias.
    P,
    /// Proportional-integral with back-calculation anti-windup.
    Pi,
    /// PID with filtered derivative on the measurement.
    Pid,
}

impl ControllerKind {
    /// This kind in the DBC value table `PumpCmd.CtrlMode` (generated from tank.dbc; its
    /// "manual" is not a control law).
    pub fn ctrl_mode(self) -> CtrlMode {
        match self {
            ControllerKind::Onoff => CtrlMode::Onoff,
            ControllerKind::P => CtrlMode::P,
            ControllerKind::Pi => CtrlMode::Pi,
            ControllerKind::Pid => CtrlMode::Pid,
        }
    }

    /// The value of the DBC signal `PumpCmd.CtrlMode`.
    pub fn dbc_code(self) -> u8 {
        self.ctrl_mode().raw()
    }

    /// All four kinds, in the order of the paper (Figs. 6-9).
    pub const ALL: [ControllerKind; 4] = [
        ControllerKind::Onoff,
        ControllerKind::P,
        ControllerKind::Pi,
        ControllerKind::Pid,
    ];

    /// Lower-case name as used in scenario files and on the command line: the DBC label.
    pub fn as_str(self) -> &'static str {
        self.ctrl_mode().label()
    }
}

impl std::str::FromStr for ControllerKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        ControllerKind::ALL
            .into_iter()
            .find(|k| k.as_str() == s)
            .ok_or_else(|| format!("unknown controller kind {s:?}: expected onoff, p, pi or pid"))
    }
}

/// Controller settings, as in the scenario's `[controller]` table. Gains left out take the
/// documented defaults of [`ControllerConfig::defaults_for`], tuned for the default rig
/// (A1 = 100 cm^2, pump 1 cm^3/s per %, about 1.7 s of delay and lag).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControllerConfig {
    /// The control law.
    pub kind: ControllerKind,
    /// Level setpoint r for H1, cm.
    pub setpoint_cm: f64,
    /// Proportional gain k_p, % per cm.
    #[serde(default)]
    pub kp: Option<f64>,
    /// Integral gain k_I, % per (cm s).
    #[serde(default)]
    pub ki: Option<f64>,
    /// Derivative gain k_D, % s per cm.
    #[serde(default)]
    pub kd: Option<f64>,
    /// Derivative filter time constant, s.
    #[serde(default)]
    pub tf_s: Option<f64>,
    /// Anti-windup tracking time constant, s.
    #[serde(default)]
    pub tt_s: Option<f64>,
    /// Manual-reset bias added to the output, %. For P the default is the nominal
    /// leak-free command at the setpoint, given by the diag node from its calibration.
    #[serde(default)]
    pub bias_pct: Option<f64>,
    /// On/off: half-width of the hysteresis band around the setpoint, cm.
    #[serde(default)]
    pub hysteresis_cm: Option<f64>,
    /// On/off: command when on, %.
    #[serde(default)]
    pub on_pct: Option<f64>,
    /// On/off: command when off, %.
    #[serde(default)]
    pub off_pct: Option<f64>,
    /// Output clamp, %.
    #[serde(default)]
    pub out_min_pct: Option<f64>,
    /// Output clamp, %.
    #[serde(default)]
    pub out_max_pct: Option<f64>,
}

/// A controller setting that is out of range; the message names the field.
#[derive(Debug, thiserror::Error, PartialEq)]
#[error("controller.{field}: {reason} (got {value})")]
pub struct ControllerConfigError {
    pub field: &'static str,
    pub reason: &'static str,
    pub value: f64,
}

/// Fully resolved controller parameters (every default filled in).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ControllerParams {
    pub kind: ControllerKind,
    pub setpoint_cm: f64,
    pub kp: f64,
    pub ki: f64,
    pub kd: f64,
    pub tf_s: f64,
    pub tt_s: f64,
    pub bias_pct: f64,
    pub hysteresis_cm: f64,
    pub on_pct: f64,
    pub off_pct: f64,
    pub out_min_pct: f64,
    pub out_max_pct: f64,
}

impl ControllerConfig {
    /// A config of the given kind with every gain at its default.
    pub fn new(kind: ControllerKind, setpoint_cm: f64) -> Self {
        ControllerConfig {
            kind,
            setpoint_cm,
            kp: None,
            ki: None,
            kd: None,
            tf_s: None,
            tt_s: None,
            bias_pct: None,
            hysteresis_cm: None,
            on_pct: None,
            off_pct: None,
            out_min_pct: None,
            out_max_pct: None,
        }
    }

    /// Default gains per kind, tuned with the SIMC rules for an integrating process
    /// (k' = 1/A1 = 0.01 cm/s per cm^3/s, theta ~ 1.7 s, tau_c = 5 s):
    /// - onoff: hysteresis 0.5 cm, on 100 %, off 0 %;
    /// - p: kp 15 %/cm, bias = the nominal command (`nominal_u_pct`);
    /// - pi: kp 10 %/cm, ki 0.3 %/(cm s);
    /// - pid: kp 15 %/cm, ki 0.5 %/(cm s), kd 5 % s/cm, tf 1 s.
    ///
    /// Anti-windup tt = 10 s, output clamp 0..100 %.
    pub fn resolve(&self, nominal_u_pct: f64) -> Result<ControllerParams, ControllerConfigError> {
        let (kp, ki, kd) = match self.kind {
            ControllerKind::Onoff => (0.0, 0.0, 0.0),
            ControllerKind::P => (15.0, 0.0, 0.0),
            ControllerKind::Pi => (10.0, 0.3, 0.0),
            ControllerKind::Pid => (15.0, 0.5, 5.0),
        };
        let bias_default = match self.kind {
            ControllerKind::P => nominal_u_pct,
            _ => 0.0,
        };
        let p = ControllerParams {
            kind: self.kind,
            setpoint_cm: self.setpoint_cm,
            kp: self.kp.unwrap_or(kp),
            ki: self.ki.unwrap_or(ki),
            kd: self.kd.unwrap_or(kd),
            tf_s: self.tf_s.unwrap_or(1.0),
            tt_s: self.tt_s.unwrap_or(10.0),
            bias_pct: self.bias_pct.unwrap_or(bias_default),
            hysteresis_cm: self.hysteresis_cm.unwrap_or(0.5),
            on_pct: self.on_pct.unwrap_or(100.0),
            off_pct: self.off_pct.unwrap_or(0.0),
            out_min_pct: self.out_min_pct.unwrap_or(0.0),
            out_max_pct: self.out_max_pct.unwrap_or(100.0),
        };
        let check = |field: &'static str, value: f64, ok: bool, reason: &'static str| {
            if ok && value.is_finite() {
                Ok(())
            } else {
                Err(ControllerConfigError {
                    field,
                    reason,
                    value,
                })
            }
        };
        check(
            "setpoint_cm",
            p.setpoint_cm,
            p.setpoint_cm > 0.0,
            "must be > 0",
        )?;
        // Gains beyond MAX_GAIN turn a 0.01 cm quantisation step into a full-scale command:
        // no loop on a real rig runs there, and the integrator would overflow to inf.
        let gain = |v: f64| (0.0..=MAX_GAIN).contains(&v);
        check("kp", p.kp, gain(p.kp), "must be in [0, 1e4]")?;
        check("ki", p.ki, gain(p.ki), "must be in [0, 1e4]")?;
        check("kd", p.kd, gain(p.kd), "must be in [0, 1e4]")?;
        let time = |v: f64| v > 0.0 && v <= MAX_TIME_S;
        check("tf_s", p.tf_s, time(p.tf_s), "must be in (0, 1e5] s")?;
        check("tt_s", p.tt_s, time(p.tt_s), "must be in (0, 1e5] s")?;
        check(
            "bias_pct",
            p.bias_pct,
            (-100.0..=100.0).contains(&p.bias_pct),
            "must be in [-100, 100] %",
        )?;
        check(
            "hysteresis_cm",
            p.hysteresis_cm,
            (0.0..=1e4).contains(&p.hysteresis_cm),
            "must be in [0, 1e4] cm",
        )?;
        check(
            "out_min_pct",
            p.out_min_pct,
            (0.0..=100.0).contains(&p.out_min_pct),
            "must be in 0..=100",
        )?;
        check(
            "out_max_pct",
            p.out_max_pct,
            p.out_max_pct > p.out_min_pct && p.out_max_pct <= 100.0,
            "must be in (out_min_pct, 100]",
        )?;
        check(
            "on_pct",
            p.on_pct,
            (p.out_min_pct..=p.out_max_pct).contains(&p.on_pct),
            "must be within the output clamp",
        )?;
        check(
            "off_pct",
            p.off_pct,
            (p.out_min_pct..=p.out_max_pct).contains(&p.off_pct),
            "must be within the output clamp",
        )?;
        Ok(p)
    }
}

/// Largest controller gain accepted (kp %/cm, ki %/(cm s), kd % s/cm).
pub const MAX_GAIN: f64 = 1e4;
/// Largest controller time constant accepted (tf_s, tt_s), s.
pub const MAX_TIME_S: f64 = 1e5;

/// A level controller with its internal state.
#[derive(Clone, Debug)]
pub struct Controller {
    p: ControllerParams,
    integral_pct: f64,
    y_filt_cm: Option<f64>,
    relay_on: bool,
    last_u_pct: f64,
}

impl Controller {
    /// A controller at rest (integrator empty, derivative filter unprimed, relay off).
    pub fn new(p: ControllerParams) -> Self {
        Controller {
            p,
            integral_pct: 0.0,
            y_filt_cm: None,
            relay_on: false,
            last_u_pct: p.out_min_pct,
        }
    }

    /// The resolved parameters.
    pub fn params(&self) -> &ControllerParams {
        &self.p
    }

    /// The setpoint r, cm.
    pub fn setpoint_cm(&self) -> f64 {
        self.p.setpoint_cm
    }

    /// The last command computed, %.
    pub fn last_u_pct(&self) -> f64 {
        self.last_u_pct
    }

    /// One control step: the measured level `h1_cm` and the time since the previous step
    /// `dt_s` give the pump command, %.
    pub fn step(&mut self, h1_cm: f64, dt_s: f64) -> f64 {
        let p = &self.p;
        let e = p.setpoint_cm - h1_cm;
        let u = match p.kind {
            ControllerKind::Onoff => {
                if h1_cm <= p.setpoint_cm - p.hysteresis_cm {
                    self.relay_on = true;
                } else if h1_cm >= p.setpoint_cm + p.hysteresis_cm {
                    self.relay_on = false;
                }
                if self.relay_on { p.on_pct } else { p.off_pct }
            }
            ControllerKind::P | ControllerKind::Pi | ControllerKind::Pid => {
                // Derivative on the filtered measurement: y_f' = (y - y_f)/tf, D = -kd y_f'.
                let d_term = if p.kd > 0.0 {
                    let yf_prev = self.y_filt_cm.unwrap_or(h1_cm);
                    let alpha = dt_s / (p.tf_s + dt_s);
                    let yf = yf_prev + alpha * (h1_cm - yf_prev);
                    self.y_filt_cm = Some(yf);
                    if dt_s > 0.0 {
                        -p.kd * (yf - yf_prev) / dt_s
                    } else {
                        0.0
                    }
                } else {
                    0.0
                };
                let v = p.bias_pct + p.kp * e + self.integral_pct + d_term;
                let u = v.clamp(p.out_min_pct, p.out_max_pct);
                if p.ki > 0.0 {
                    // Back-calculation anti-windup.
                    self.integral_pct += dt_s * (p.ki * e + (u - v) / p.tt_s);
                }
                u
            }
        };
        let u = u.clamp(p.out_min_pct, p.out_max_pct);
        self.last_u_pct = u;
        u
    }

    /// Hold the controller while the loop is open (interlock or sensor timeout): the
    /// integrator keeps its value, the relay turns off, and the output is recorded as `u_pct`.
    pub fn hold(&mut self, u_pct: f64) {
        self.relay_on = false;
        self.last_u_pct = u_pct;
    }
}

/// Overfill interlock: forces the pump off above `trip_cm` whatever the controller says,
/// and releases below `trip_cm - hysteresis_cm`.
#[derive(Clone, Copy, Debug)]
pub struct Interlock {
    pub trip_cm: f64,
    pub hysteresis_cm: f64,
    active: bool,
}

impl Interlock {
    /// A released interlock.
    pub fn new(trip_cm: f64, hysteresis_cm: f64) -> Self {
        Interlock {
            trip_cm,
            hysteresis_cm,
            active: false,
        }
    }

    /// Update with the measured level; true while the pump must be off.
    pub fn update(&mut self, h1_cm: f64) -> bool {
        if h1_cm >= self.trip_cm {
            self.active = true;
        } else if h1_cm < self.trip_cm - self.hysteresis_cm {
            self.active = false;
        }
        self.active
    }

    /// True while tripped.
    pub fn active(&self) -> bool {
        self.active
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A simple integrating tank with input delay for controller unit tests:
    /// A dh/dt = K u(t - d) - c sqrt(h).
    struct TestTank {
        h_cm: f64,
        delay: std::collections::VecDeque<f64>,
    }

    impl TestTank {
        fn new(h_cm: f64, delay_steps: usize) -> Self {
            TestTank {
                h_cm,
                delay: std::iter::repeat_n(0.0, delay_steps).collect(),
            }
        }
        fn step(&mut self, u_pct: f64, dt_s: f64) -> f64 {
            self.delay.push_back(u_pct);
            let ud = self.delay.pop_front().unwrap_or(u_pct);
            let out = 0.25 * (2.0 * 980.0 * self.h_cm.max(0.0) / 2.0).sqrt();
            self.h_cm += dt_s * (ud - out) / 100.0;
            self.h_cm
        }
    }

    fn run(kind: ControllerKind, seconds: f64) -> (Vec<f64>, Vec<f64>) {
        let cfg = ControllerConfig::new(kind, 30.0);
        // Nominal command at H1 = 30 cm for this tank: 0.25 sqrt(980*30) = 42.87 %.
        let mut c = Controller::new(cfg.resolve(42.87).unwrap());
        let mut tank = TestTank::new(0.0, 17);
        let (mut hs, mut us) = (vec![], vec![]);
        let mut h = 0.0;
        for _ in 0..(seconds / 0.1) as usize {
            let u = c.step(h, 0.1);
            h = tank.step(u, 0.1);
            hs.push(h);
            us.push(u);
        }
        (hs, us)
    }

    #[test]
    fn pi_and_pid_step_responses_settle_at_the_setpoint_without_offset() {
        for kind in [ControllerKind::Pi, ControllerKind::Pid] {
            let (hs, _) = run(kind, 1200.0);
            let tail = &hs[hs.len() - 1000..];
            let max_err = tail.iter().map(|h| (h - 30.0).abs()).fold(0.0, f64::max);
            assert!(
                max_err < 0.05,
                "{kind:?}: max |e| in the last 100 s = {max_err}"
            );
        }
    }

    #[test]
    fn p_with_nominal_bias_settles_near_the_setpoint() {
        let (hs, _) = run(ControllerKind::P, 600.0);
        let last = *hs.last().unwrap();
        assert!((last - 30.0).abs() < 0.1, "P final level {last}");
    }

    #[test]
    fn onoff_limit_cycles_around_the_setpoint_within_hysteresis_plus_delay_overshoot() {
        let (hs, us) = run(ControllerKind::Onoff, 900.0);
        let tail = &hs[hs.len() - 3000..];
        let (lo, hi) = tail
            .iter()
            .fold((f64::MAX, f64::MIN), |(l, h), &x| (l.min(x), h.max(x)));
        assert!(lo > 28.0 && hi < 32.0, "limit cycle {lo}..{hi}");
        assert!(us.iter().all(|&u| u == 0.0 || u == 100.0));
        assert!(us[us.len() - 3000..].contains(&0.0));
        assert!(us[us.len() - 3000..].contains(&100.0));
    }

    #[test]
    fn output_is_clamped_and_integrator_does_not_wind_up_during_saturation() {
        let cfg = ControllerConfig::new(ControllerKind::Pi, 30.0);
        let mut c = Controller::new(cfg.resolve(0.0).unwrap());
        // 200 s far below the setpoint: output saturates at 100.
        for _ in 0..2000 {
            assert_eq!(c.step(0.0, 0.1), 100.0);
        }
        // Back-calculation keeps the integrator near u_max - kp e: once the level crosses the
        // setpoint, the output leaves saturation at once.
        let u = c.step(30.5, 0.1);
        assert!(
            u < 100.0,
            "windup: u = {u} right after crossing the setpoint"
        );
    }

    #[test]
    fn pid_derivative_acts_on_measurement_so_a_setpoint_step_gives_no_kick() {
        let mut cfg = ControllerConfig::new(ControllerKind::Pid, 30.0);
        cfg.ki = Some(0.0);
        let mut p = cfg.resolve(0.0).unwrap();
        let mut c = Controller::new(p);
        let u0 = c.step(30.0, 0.1);
        p.setpoint_cm = 31.0;
        c.p = p;
        let u1 = c.step(30.0, 0.1);
        assert!((u1 - u0 - p.kp).abs() < 1e-9, "kick: {u0} -> {u1}");
    }

    #[test]
    fn interlock_trips_above_the_high_level_and_releases_below_the_band() {
        let mut i = Interlock::new(55.0, 2.0);
        assert!(!i.update(54.9));
        assert!(i.update(55.0));
        assert!(i.update(53.5));
        assert!(!i.update(52.9));
    }

    #[test]
    fn bad_gain_is_rejected_with_the_field_name() {
        let mut cfg = ControllerConfig::new(ControllerKind::Pid, 30.0);
        cfg.kp = Some(-1.0);
        let e = cfg.resolve(0.0).unwrap_err();
        assert_eq!(e.field, "kp");
        assert!(e.to_string().contains("controller.kp"));
    }
}
