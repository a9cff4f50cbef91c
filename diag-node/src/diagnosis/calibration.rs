//! The calibration: everything the diagnosis knows about the leak-free rig.
//!
//! Written by `bench calibrate` from a leak-free run (a scenario or a recording) and loaded by
//! the diag node. It holds the identified leak-free models theta0 (the flow model of eq. 21
//! and the height model of eq. 20, orders chosen by the AIC and the pole locations), the AIC
//! table of every candidate order, the discharge coefficients identified from the leak-free
//! operating point, the noise levels (R), the Kalman process-noise scale (Q) and the decision
//! thresholds. The bundled default, `diag-node/calibration/default.toml`, was produced by
//! `bench calibrate scenarios/calibrate-default.toml` on the default rig.

use serde::{Deserialize, Serialize};

/// The bundled calibration of the default rig.
pub const DEFAULT_CALIBRATION_TOML: &str = include_str!("../../calibration/default.toml");
/// Where the bundled calibration lives in the repository, as named in messages.
pub const BUNDLED_CALIBRATION_PATH: &str = "diag-node/calibration/default.toml";

/// 1-based line and column of a byte offset.
fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let offset = offset.min(text.len());
    let before = &text[..offset];
    let line = before.matches('\n').count() + 1;
    let column = before.rfind('\n').map_or(offset + 1, |i| offset - i);
    (line, column)
}

/// A calibration that is unusable; the message names the field.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationError {
    #[error("{origin}: line {line}, column {column}: {message}")]
    Parse {
        origin: String,
        line: usize,
        column: usize,
        message: String,
    },
    #[error("calibration field {field}: {reason}")]
    Invalid { field: String, reason: String },
}

/// What is known of the rig's construction (datasheet values and identified coefficients).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RigKnowledge {
    /// Link valve closed (Section VI single-tank configuration).
    pub single_tank: bool,
    pub area1_cm2: f64,
    pub area2_cm2: f64,
    pub height1_cm: f64,
    pub height2_cm: f64,
    pub g_cm_s2: f64,
    /// Identified from the leak-free operating point: Q = C_db sqrt(2g(H1-H2)) (eq. 3).
    pub c_db_cm2: f64,
    /// Identified from the leak-free operating point: Q = C_do sqrt(2g H2) (eq. 4).
    pub c_do_cm2: f64,
    /// Steady pump gain, cm^3/s per % (from the flow model's DC gain).
    pub pump_gain_cm3s_per_pct: f64,
    /// Pump lags of eq. (1), 1/s (from the flow model's poles).
    pub pump_a_per_s: f64,
    pub pump_b_per_s: f64,
    /// Pump pure delay, s (from the flow model's delay d).
    pub pump_delay_s: f64,
}

/// Sensor noise standard deviations (R of eq. 11).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoiseLevels {
    pub level_sigma_cm: f64,
    pub flow_sigma_cm3s: f64,
}

/// An identified ARX model y(k) = sum a_i y(k-i) + sum b_j u(k-d-j) + c.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArxModel {
    /// Output and input of the model, e.g. "qi_cm3s" and "u_pct".
    pub output: String,
    pub input: String,
    pub na: usize,
    pub nb: usize,
    /// Pure delay in samples.
    pub d: usize,
    pub a: Vec<f64>,
    pub b: Vec<f64>,
    pub c: f64,
    /// Residual variance.
    pub sigma2: f64,
    /// Poles as [re, im].
    pub poles: Vec<[f64; 2]>,
}

impl ArxModel {
    /// Steady-state gain sum(b) / (1 - sum(a)).
    pub fn dc_gain(&self) -> f64 {
        let sa: f64 = self.a.iter().sum();
        let sb: f64 = self.b.iter().sum();
        sb / (1.0 - sa)
    }
}

/// theta0 of the two RLS models of stage 4 (eqs. 20-21, first order with an offset, as in
/// the paper): `[a, b, c]` and the input delay in samples.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RlsTheta0 {
    /// Flow model, eq. (21): qi(k) = a qi(k-1) + b u(k-1-d) + c.
    pub flow_theta0: Vec<f64>,
    pub flow_delay: usize,
    /// Height model, eq. (20): h1(k) = a h1(k-1) + b u(k-d) + c.
    pub height_theta0: Vec<f64>,
    pub height_delay: usize,
}

/// One row of the AIC table.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AicEntry {
    pub model: String,
    pub na: usize,
    pub nb: usize,
    pub d: usize,
    pub sigma2: f64,
    pub aic: f64,
    pub poles: Vec<[f64; 2]>,
    pub accepted: bool,
    pub selected: bool,
    pub note: String,
}

/// Decision thresholds of the stages.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Thresholds {
    /// Diagnosis arms once |H1 - r| stayed below this band for `arm_s`.
    pub arm_band_cm: f64,
    pub arm_s: f64,
    /// Stage 2: window length, s, and alarm threshold on the mass-balance excess, in sigma.
    pub slope_window_s: f64,
    pub slope_sigma: f64,
    /// Stage 3: LRT window (samples) and false-alarm probability per window.
    pub lrt_window: usize,
    pub lrt_pfa: f64,
    /// Stage 3: CUSUM drift and threshold, in sigma.
    pub cusum_drift: f64,
    pub cusum_h: f64,
    /// Stage 3: Kalman process noise scale (Q = q_scale x the calibrated shape).
    pub kalman_q_scale: f64,
    /// Stage 4: RLS forgetting factor and covariance trace bound.
    pub rls_lambda: f64,
    pub rls_trace_max: f64,
    /// Stage 4: relative change of the pump DC gain that counts as a fault.
    pub rls_gain_change: f64,
    /// Stage 5: EKF random-walk standard deviation of the leak area per sample, cm^2.
    pub ekf_leak_walk_cm2: f64,
    /// Stage 5: alarm when the leak-area lower 95 % bound exceeds this, cm^2.
    pub ekf_area_min_cm2: f64,
}

/// Degree bounds (Section VI: none, small, medium, large, very large), as leak flow in percent
/// of the nominal inflow: `[small, medium, large, very_large]` lower bounds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DegreeBounds {
    pub lower_pct: [f64; 4],
    /// The nominal inflow the percentages refer to, cm^3/s.
    pub nominal_inflow_cm3s: f64,
}

/// The calibration file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    /// What it was identified from.
    pub source: String,
    pub period_s: f64,
    /// Setpoint of the calibration run, cm.
    pub setpoint_cm: f64,
    pub rig: RigKnowledge,
    pub noise: NoiseLevels,
    /// theta0 of the flow model, eq. (21): u -> Qi.
    pub flow_model: ArxModel,
    /// theta0 of the height model, eq. (20): u -> H1.
    pub height_model: ArxModel,
    /// theta0 of the stage-4 RLS models.
    pub rls: RlsTheta0,
    pub thresholds: Thresholds,
    pub degrees: DegreeBounds,
    /// Every candidate order tried, with its AIC and poles.
    #[serde(default)]
    pub aic_table: Vec<AicEntry>,
}

impl Calibration {
    /// The bundled default calibration (identified on the default rig).
    pub fn bundled() -> Calibration {
        Calibration::from_toml(DEFAULT_CALIBRATION_TOML, BUNDLED_CALIBRATION_PATH)
            .expect("the bundled calibration parses (checked by a unit test)")
    }

    /// Parse a calibration file.
    pub fn from_toml(text: &str, origin: &str) -> Result<Calibration, CalibrationError> {
        let cal: Calibration = toml::from_str(text).map_err(|e| {
            let (line, column) = e.span().map(|s| line_col(text, s.start)).unwrap_or((0, 0));
            CalibrationError::Parse {
                origin: origin.to_string(),
                line,
                column,
                message: e.message().to_string(),
            }
        })?;
        cal.validate()?;
        Ok(cal)
    }

    /// Serialize to TOML.
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).unwrap_or_else(|e| format!("# serialisation failed: {e}\n"))
    }

    /// Nominal values of the default rig, from its datasheet rather than identified: the
    /// starting point of a calibration and of unit tests.
    pub fn nominal() -> Calibration {
        Calibration {
            source: "nominal datasheet values of the default rig".into(),
            period_s: 0.1,
            setpoint_cm: 30.0,
            rig: RigKnowledge {
                single_tank: false,
                area1_cm2: 100.0,
                area2_cm2: 100.0,
                height1_cm: 60.0,
                height2_cm: 60.0,
                g_cm_s2: 980.0,
                c_db_cm2: 0.25,
                c_do_cm2: 0.25,
                pump_gain_cm3s_per_pct: 1.0,
                pump_a_per_s: 2.0,
                pump_b_per_s: 5.0,
                pump_delay_s: 1.0,
            },
            noise: NoiseLevels {
                level_sigma_cm: 0.05,
                flow_sigma_cm3s: 0.3,
            },
            flow_model: ArxModel {
                output: "qi_cm3s".into(),
                input: "u_pct".into(),
                na: 2,
                nb: 1,
                d: 10,
                a: vec![(-0.2f64).exp() + (-0.5f64).exp(), -(-0.7f64).exp()],
                b: vec![(1.0 - (-0.2f64).exp()) * (1.0 - (-0.5f64).exp())],
                c: 0.0,
                sigma2: 0.09,
                poles: vec![[(-0.2f64).exp(), 0.0], [(-0.5f64).exp(), 0.0]],
            },
            height_model: ArxModel {
                output: "h1_cm".into(),
                input: "u_pct".into(),
                na: 1,
                nb: 1,
                d: 17,
                a: vec![0.9986],
                b: vec![0.001],
                c: 0.0,
                sigma2: 0.0025,
                poles: vec![[0.9986, 0.0]],
            },
            rls: RlsTheta0 {
                flow_theta0: vec![0.867, 0.133, 0.0],
                flow_delay: 10,
                height_theta0: vec![0.9986, 0.001, 0.0],
                height_delay: 17,
            },
            thresholds: Thresholds {
                arm_band_cm: 2.5,
                arm_s: 60.0,
                slope_window_s: 20.0,
                slope_sigma: 5.0,
                lrt_window: 200,
                lrt_pfa: 1e-7,
                cusum_drift: 0.25,
                cusum_h: 25.0,
                kalman_q_scale: 1.0,
                rls_lambda: 0.999,
                rls_trace_max: 1e4,
                rls_gain_change: 0.05,
                ekf_leak_walk_cm2: 2e-5,
                ekf_area_min_cm2: 0.0015,
            },
            degrees: DegreeBounds {
                lower_pct: [1.0, 5.0, 15.0, 30.0],
                nominal_inflow_cm3s: 42.87,
            },
            aic_table: vec![],
        }
    }

    /// Check every field that the stages rely on.
    pub fn validate(&self) -> Result<(), CalibrationError> {
        let bad = |field: &str, reason: String| {
            Err(CalibrationError::Invalid {
                field: field.into(),
                reason,
            })
        };
        let pos = |field: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                bad(field, format!("must be > 0, got {v}"))
            }
        };
        pos("period_s", self.period_s)?;
        pos("setpoint_cm", self.setpoint_cm)?;
        pos("rig.area1_cm2", self.rig.area1_cm2)?;
        pos("rig.area2_cm2", self.rig.area2_cm2)?;
        pos("rig.height1_cm", self.rig.height1_cm)?;
        pos("rig.height2_cm", self.rig.height2_cm)?;
        pos("rig.g_cm_s2", self.rig.g_cm_s2)?;
        pos("rig.c_do_cm2", self.rig.c_do_cm2)?;
        if !self.rig.single_tank {
            pos("rig.c_db_cm2", self.rig.c_db_cm2)?;
        }
        pos(
            "rig.pump_gain_cm3s_per_pct",
            self.rig.pump_gain_cm3s_per_pct,
        )?;
        pos("rig.pump_a_per_s", self.rig.pump_a_per_s)?;
        pos("rig.pump_b_per_s", self.rig.pump_b_per_s)?;
        pos("noise.level_sigma_cm", self.noise.level_sigma_cm)?;
        pos("noise.flow_sigma_cm3s", self.noise.flow_sigma_cm3s)?;
        for (name, m) in [
            ("flow_model", &self.flow_model),
            ("height_model", &self.height_model),
        ] {
            if m.a.len() != m.na || m.b.len() != m.nb || m.nb == 0 {
                return bad(
                    name,
                    format!(
                        "na = {}, nb = {} but {} a and {} b coefficients",
                        m.na,
                        m.nb,
                        m.a.len(),
                        m.b.len()
                    ),
                );
            }
            if m.a.iter().chain(&m.b).any(|x| !x.is_finite()) {
                return bad(name, "coefficients must be finite".into());
            }
        }
        let t = &self.thresholds;
        if !(t.rls_lambda > 0.9 && t.rls_lambda <= 1.0) {
            return bad(
                "thresholds.rls_lambda",
                format!("must be in (0.9, 1], got {}", t.rls_lambda),
            );
        }
        if t.lrt_window == 0 {
            return bad("thresholds.lrt_window", "must be > 0".into());
        }
        if !(t.lrt_pfa > 0.0 && t.lrt_pfa < 0.5) {
            return bad(
                "thresholds.lrt_pfa",
                format!("must be in (0, 0.5), got {}", t.lrt_pfa),
            );
        }
        pos("thresholds.cusum_h", t.cusum_h)?;
        pos("thresholds.slope_window_s", t.slope_window_s)?;
        pos("thresholds.kalman_q_scale", t.kalman_q_scale)?;
        pos(
            "degrees.nominal_inflow_cm3s",
            self.degrees.nominal_inflow_cm3s,
        )?;
        if !self.degrees.lower_pct.windows(2).all(|w| w[0] < w[1]) {
            return bad("degrees.lower_pct", "bounds must increase".into());
        }
        Ok(())
    }

    /// Leak-free operating point at level `h1_cm` from the Torricelli relations (eqs. 3-4):
    /// returns (H2 cm, Q cm^3/s). Single tank: no outflow but the leak, so Q = 0.
    pub fn operating_point(&self, h1_cm: f64) -> (f64, f64) {
        let r = &self.rig;
        if r.single_tank {
            return (0.0, 0.0);
        }
        // C_db^2 (H1 - H2) = C_do^2 H2  =>  H2 = H1 C_db^2 / (C_db^2 + C_do^2).
        let (cb2, co2) = (r.c_db_cm2 * r.c_db_cm2, r.c_do_cm2 * r.c_do_cm2);
        let h2 = h1_cm * cb2 / (cb2 + co2);
        let q = r.c_do_cm2 * (2.0 * r.g_cm_s2 * h2).sqrt();
        (h2, q)
    }

    /// The leak-free pump command that holds `h1_cm`, %.
    pub fn nominal_u_pct(&self, h1_cm: f64) -> f64 {
        self.operating_point(h1_cm).1 / self.rig.pump_gain_cm3s_per_pct
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bundled_calibration_parses_and_validates() {
        let c = Calibration::bundled();
        assert!(c.validate().is_ok());
    }

    #[test]
    fn nominal_operating_point_at_30_cm_is_15_cm_and_42_87_cm3s() {
        let (h2, q) = Calibration::nominal().operating_point(30.0);
        assert!((h2 - 15.0).abs() < 1e-12);
        assert!((q - 0.25 * (2.0f64 * 980.0 * 15.0).sqrt()).abs() < 1e-12);
    }

    #[test]
    fn calibration_round_trips_through_toml() {
        let c = Calibration::nominal();
        let back = Calibration::from_toml(&c.to_toml(), "x").unwrap();
        assert_eq!(c, back);
    }

    #[test]
    fn unknown_key_in_calibration_is_an_error_naming_line_and_key() {
        let text = Calibration::nominal()
            .to_toml()
            .replacen("period_s", "perid_s", 1);
        let e = Calibration::from_toml(&text, "cal.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("cal.toml") && e.contains("perid_s"), "{e}");
    }
}
