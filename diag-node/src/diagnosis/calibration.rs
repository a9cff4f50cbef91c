//! The calibration: everything the diagnosis knows about the leak-free rig, with how well it is
//! known and what it was measured on.
//!
//! Written by `bench calibrate` from a leak-free run (a scenario or a recording) and loaded by
//! the diag node. It holds
//! - what the data were (`[data]`: configuration, sample period as configured and as measured,
//!   duration, the operating range covered, the pump steps seen) and the tankbench version;
//! - the rig: declared geometry (areas, heights, configuration) and the identified discharge
//!   coefficients and pump (eqs. 1, 3, 4), with their standard errors (`[uncertainty]`);
//! - the sensor noise (R of eq. 11) with its standard error;
//! - theta0 of the flow model (eq. 21; orders chosen by the AIC and the pole locations, the
//!   AIC table of the candidates), which stage 4's RLS compares the pump with;
//! - the fit report (`[fit]`: the declared tank area against the one the data give, the
//!   leak-in-the-data check, how well the leak-free model explains the data) and the verdict;
//! - the decision settings of the stages (`[thresholds]`, `[degrees]`).
//!
//! The bundled default, `diag-node/calibration/default.toml`, was produced by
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

/// Longest window of a stage (stage 2's slope window, stage 3's LRT window), s.
pub const MAX_WINDOW_S: f64 = 3600.0;
/// Longest pure delay of a model (the pump's), s.
pub const MAX_DELAY_S: f64 = 60.0;
/// Longest arming or baseline hold, s.
pub const MAX_HOLD_S: f64 = 86_400.0;
/// Longest calibration data, s (a scenario's longest run).
pub const MAX_DATA_S: f64 = 30.0 * 86_400.0;
/// Largest ARX order (na, nb) of the flow model.
pub const MAX_MODEL_ORDER: usize = 10;

/// The longest delay (samples) a calibration at `period_s` identified on `duration_s` of data
/// can hold: [`MAX_DELAY_S`], and a tenth of the data (a delay the data barely span is not
/// identified).
pub fn max_delay_samples(period_s: f64, duration_s: f64) -> usize {
    (MAX_DELAY_S.min(duration_s / 10.0) / period_s).floor() as usize
}

/// The calibration file format this build reads and writes. Files of another format are
/// refused (recalibrate with `bench calibrate`).
pub const CALIBRATION_FORMAT: u32 = 2;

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

/// What is known of the rig's construction (declared geometry) and what was identified.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RigKnowledge {
    /// Link valve closed (Section VI single-tank configuration). Declared.
    pub single_tank: bool,
    /// Tank cross-sections and tops, declared (the rig's construction).
    pub area1_cm2: f64,
    pub area2_cm2: f64,
    pub height1_cm: f64,
    pub height2_cm: f64,
    pub g_cm_s2: f64,
    /// Identified from the leak-free data: tank 1's mass balance, Q = C_db sqrt(2g(H1-H2))
    /// (eq. 3). 0 in the single-tank configuration.
    pub c_db_cm2: f64,
    /// Identified from tank 2's mass balance, Q = C_do sqrt(2g H2) (eq. 4). Not used in the
    /// single-tank configuration.
    pub c_do_cm2: f64,
    /// Steady pump gain, cm^3/s per % (the flow model's DC gain).
    pub pump_gain_cm3s_per_pct: f64,
    /// Pump lags of eq. (1), 1/s (from the flow model's poles).
    pub pump_a_per_s: f64,
    pub pump_b_per_s: f64,
    /// Pump pure delay, s (from the flow model's delay d).
    pub pump_delay_s: f64,
}

/// What the calibration data were.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataRecord {
    /// "two-tank" or "single-tank" (the declared configuration).
    pub tank_config: String,
    /// The controller of the calibration run, when known ("onoff", ..., or "unknown").
    pub controller: String,
    /// Complete samples used.
    pub samples: u64,
    /// From the first to the last sample, s.
    pub duration_s: f64,
    /// The median spacing of the samples, s (the configured period is `period_s`).
    pub period_measured_s: f64,
    /// Breaks in the sample stream longer than 1.5 periods (fits never straddle one).
    pub gaps: u64,
    /// When H1 first reached the setpoint, s after the first sample; the operating-point
    /// quantities use the data from 60 s later on.
    pub reached_setpoint_s: f64,
    /// Steps of the pump command larger than 20 % of its range (the pump's excitation).
    pub pump_steps: u64,
    /// The operating range covered after settling: [min, max].
    pub h1_range_cm: [f64; 2],
    pub h2_range_cm: [f64; 2],
    pub qi_range_cm3s: [f64; 2],
    pub u_range_pct: [f64; 2],
}

/// One-sigma standard errors of the identified quantities, from the spread of independent
/// batches of the calibration data (batch means: it carries the noise and any model misfit
/// that varies over the run).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Uncertainty {
    /// Independent batches the standard errors come from.
    pub batches: u32,
    pub c_db_cm2: f64,
    pub c_do_cm2: f64,
    /// Correlation of the C_db and C_do errors.
    pub c_db_c_do_corr: f64,
    /// Relative standard error of the flow model's steady flow at the operating command (the
    /// pump's delivered flow stage 4 compares with; single tank: at 50 %).
    pub pump_flow_rel: f64,
    /// The leak-free inflow at the calibration setpoint, Q0 (cm^3/s), and its standard error.
    pub operating_inflow_cm3s: f64,
    pub operating_inflow_se_cm3s: f64,
    /// Standard errors of the noise levels.
    pub level_sigma_cm: f64,
    pub flow_sigma_cm3s: f64,
}

/// Sensor noise standard deviations (R of eq. 11), measured on the calibration data the same
/// way the running rig check measures them (see `diagnosis::noise`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoiseLevels {
    /// H1 (and H2, same sensor type) level noise, cm.
    pub level_sigma_cm: f64,
    /// Qi flow noise, cm^3/s.
    pub flow_sigma_cm3s: f64,
}

/// An identified ARX model y(k) = sum a_i y(k-i) + sum b_j u(k-d-j+1) + c.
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

/// One row of the AIC table (the best delay of each candidate order, and the selected model).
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

/// How well the leak-free model explains the calibration data.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FitReport {
    /// Tank 1's area as the data give it (mass balance with the area free) and its standard
    /// error, against the declared `rig.area1_cm2`. NaN when the level did not move enough.
    pub area1_identified_cm2: f64,
    pub area1_se_cm2: f64,
    /// C_db from tank 2's mass balance alone (levels only; eq. 4), and its standard error. A
    /// leak in tank 1 or a flow-sensor offset does not move it; tank 1's C_db (`rig.c_db_cm2`)
    /// would move.
    pub tank2_c_db_cm2: f64,
    pub tank2_c_db_se_cm2: f64,
    /// Tank 1's outflow that tank 2's view of the link valve does not explain, cm^3/s, and its
    /// standard error: a leak or a flow-sensor offset in the calibration data shows here.
    pub extra_outflow_cm3s: f64,
    pub extra_outflow_se_cm3s: f64,
    /// Measured spread of tank 1's mass-balance excess over stage-2 windows (cm^3/s) against
    /// the spread the noise levels predict: about 1 when the model explains the data.
    pub eps1_sigma_cm3s: f64,
    pub eps1_sigma_predicted_cm3s: f64,
    /// Residual of the selected flow model simulated from u, cm^3/s (1 sigma).
    pub flow_model_residual_cm3s: f64,
    /// Measured spread of that residual averaged over stage-2 windows, cm^3/s (stage 4's
    /// window residual never claims less).
    pub flow_window_sigma_cm3s: f64,
    /// Long-run variance of stage 3's normalised level residual (1 for white residuals): the
    /// LRT and CUSUM thresholds scale with its square root.
    pub kalman_residual_lrv: f64,
}

/// The calibration's verdict. A refused calibration is never written.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Verdict {
    /// "ok".
    pub status: String,
    /// What the checks found (each check with its figure).
    pub notes: Vec<String>,
}

/// Decision settings of the stages.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Thresholds {
    /// Diagnosis arms once |H1 - r| stayed below this band (widened to the calibrated range
    /// when the node runs at the calibration setpoint) for `arm_s`.
    pub arm_band_cm: f64,
    pub arm_s: f64,
    /// The rig check's baseline after arming, s: an excess already present there is a model
    /// mismatch (or a leak older than the start), not a new leak.
    pub baseline_s: f64,
    /// Stage 2: window length, s, and alarm threshold on the mass-balance excess, in sigma.
    pub slope_window_s: f64,
    pub slope_sigma: f64,
    /// Calibration errors are allowed this many standard errors before they raise an alarm.
    pub calibration_k: f64,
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
    /// Stage 4: relative change of the pump's delivered flow that counts as a fault.
    pub rls_gain_change: f64,
    /// Stage 5: EKF random-walk standard deviation of the leak area per sqrt(s), cm^2.
    pub ekf_leak_walk_cm2: f64,
    /// Stage 5: alarm when the leak-area lower 95 % bound exceeds this, cm^2.
    pub ekf_area_min_cm2: f64,
    /// Rig check: measured over calibrated noise outside [1/r, r] is a noise mismatch.
    pub noise_ratio_max: f64,
}

/// Degree bounds (Section VI: none, small, medium, large, very large), as leak flow in percent
/// of the leak-free inflow at the present operating point: `[small, medium, large,
/// very_large]` lower bounds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DegreeBounds {
    pub lower_pct: [f64; 4],
    /// The reference inflow where the rig has no leak-free outflow (single tank: the pump at
    /// 50 %), cm^3/s; the two-tank rig uses the leak-free inflow at the present level.
    pub nominal_inflow_cm3s: f64,
}

/// The calibration file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    /// File format ([`CALIBRATION_FORMAT`]).
    pub format: u32,
    /// The tankbench version that wrote it.
    pub tankbench_version: String,
    /// What it was identified from.
    pub source: String,
    /// The sample period it was identified at, s (the node refuses to diagnose at another).
    pub period_s: f64,
    /// Setpoint of the calibration run, cm.
    pub setpoint_cm: f64,
    pub data: DataRecord,
    pub rig: RigKnowledge,
    pub uncertainty: Uncertainty,
    pub noise: NoiseLevels,
    /// theta0 of the flow model, eq. (21): u -> Qi.
    pub flow_model: ArxModel,
    pub thresholds: Thresholds,
    pub degrees: DegreeBounds,
    pub fit: FitReport,
    pub verdict: Verdict,
    /// The candidate orders tried (best delay per order), with their AIC and poles.
    #[serde(default)]
    pub aic_table: Vec<AicEntry>,
}

/// Decision settings that do not depend on the rig (calibrate adapts the period-dependent
/// ones).
pub fn default_thresholds(period_s: f64) -> Thresholds {
    Thresholds {
        arm_band_cm: 2.5,
        arm_s: 60.0,
        baseline_s: 120.0,
        slope_window_s: 20.0,
        slope_sigma: 5.0,
        calibration_k: 3.0,
        lrt_window: ((20.0 / period_s).round() as usize).max(20),
        lrt_pfa: 1e-7,
        cusum_drift: 0.25,
        cusum_h: 25.0,
        kalman_q_scale: 1.0,
        // A memory of 100 s at any period.
        rls_lambda: (1.0 - period_s / 100.0).clamp(0.9001, 1.0),
        rls_trace_max: 1e4,
        rls_gain_change: 0.05,
        ekf_leak_walk_cm2: 2e-5,
        ekf_area_min_cm2: 0.0015,
        noise_ratio_max: 1.6,
    }
}

impl Calibration {
    /// The bundled default calibration (identified on the default rig).
    pub fn bundled() -> Calibration {
        Calibration::from_toml(DEFAULT_CALIBRATION_TOML, BUNDLED_CALIBRATION_PATH)
            .expect("the bundled calibration parses (checked by a unit test)")
    }

    /// Parse a calibration file.
    pub fn from_toml(text: &str, origin: &str) -> Result<Calibration, CalibrationError> {
        // A file of another format names its format before anything else goes wrong.
        if let Ok(v) = toml::from_str::<toml::Table>(text) {
            match v.get("format").and_then(|f| f.as_integer()) {
                Some(f) if f == CALIBRATION_FORMAT as i64 => {}
                other => {
                    return Err(CalibrationError::Invalid {
                        field: "format".into(),
                        reason: format!(
                            "calibration format {} but this tankbench reads format \
                             {CALIBRATION_FORMAT}: recalibrate with `bench calibrate`",
                            other
                                .map(|f| f.to_string())
                                .unwrap_or_else(|| "1 (none given)".into())
                        ),
                    });
                }
            }
        }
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

    /// Nominal values of the default rig, from its datasheet rather than identified, with
    /// standard errors of a good calibration: the starting point of unit tests.
    pub fn nominal() -> Calibration {
        let q0 = 0.25 * (2.0f64 * 980.0 * 15.0).sqrt();
        Calibration {
            format: CALIBRATION_FORMAT,
            tankbench_version: env!("CARGO_PKG_VERSION").into(),
            source: "nominal datasheet values of the default rig".into(),
            period_s: 0.1,
            setpoint_cm: 30.0,
            data: DataRecord {
                tank_config: "two-tank".into(),
                controller: "onoff".into(),
                samples: 18_000,
                duration_s: 1800.0,
                period_measured_s: 0.1,
                gaps: 0,
                reached_setpoint_s: 80.0,
                pump_steps: 100,
                h1_range_cm: [29.0, 31.0],
                h2_range_cm: [14.0, 16.0],
                qi_range_cm3s: [0.0, 100.0],
                u_range_pct: [0.0, 100.0],
            },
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
            uncertainty: Uncertainty {
                batches: 30,
                c_db_cm2: 2.5e-5,
                c_do_cm2: 2.5e-4,
                c_db_c_do_corr: 0.0,
                pump_flow_rel: 0.002,
                operating_inflow_cm3s: q0,
                operating_inflow_se_cm3s: 0.004,
                level_sigma_cm: 0.0005,
                flow_sigma_cm3s: 0.003,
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
            thresholds: default_thresholds(0.1),
            degrees: DegreeBounds {
                lower_pct: [1.0, 5.0, 15.0, 30.0],
                nominal_inflow_cm3s: 50.0,
            },
            fit: FitReport {
                area1_identified_cm2: 100.0,
                area1_se_cm2: 0.2,
                tank2_c_db_cm2: 0.25,
                tank2_c_db_se_cm2: 0.001,
                extra_outflow_cm3s: 0.0,
                extra_outflow_se_cm3s: 0.2,
                eps1_sigma_cm3s: 0.04,
                eps1_sigma_predicted_cm3s: 0.04,
                flow_model_residual_cm3s: 0.3,
                flow_window_sigma_cm3s: 0.02,
                kalman_residual_lrv: 1.0,
            },
            verdict: Verdict {
                status: "ok".into(),
                notes: vec![],
            },
            aic_table: vec![],
        }
    }

    /// Check every field: each number finite and in its physical range (NaN only in the
    /// `[fit]` figures documented as "NaN when not measurable"), window lengths and delays
    /// bounded by the sample period ([`MAX_WINDOW_S`], [`MAX_DELAY_S`]) and by the data the
    /// calibration was identified on, model orders bounded ([`MAX_MODEL_ORDER`]). A refusal
    /// names the field as it is written in the file (`thresholds.lrt_window`).
    pub fn validate(&self) -> Result<(), CalibrationError> {
        let bad = |field: &str, reason: String| {
            Err(CalibrationError::Invalid {
                field: field.into(),
                reason,
            })
        };
        // Finite and in [lo, hi] (`open_lo`: lo itself excluded).
        let range = |field: &str, v: f64, lo: f64, hi: f64, open_lo: bool| {
            let above = if open_lo { v > lo } else { v >= lo };
            if v.is_finite() && above && v <= hi {
                Ok(())
            } else {
                bad(
                    field,
                    format!(
                        "must be in {}{lo}, {hi}], got {v}",
                        if open_lo { "(" } else { "[" }
                    ),
                )
            }
        };
        let pos = |field: &str, v: f64, hi: f64| range(field, v, 0.0, hi, true);
        let non_neg = |field: &str, v: f64, hi: f64| range(field, v, 0.0, hi, false);
        if self.format != CALIBRATION_FORMAT {
            return bad(
                "format",
                format!(
                    "{} but this tankbench reads format {CALIBRATION_FORMAT}: recalibrate",
                    self.format
                ),
            );
        }
        if self.verdict.status != "ok" {
            return bad(
                "verdict.status",
                format!(
                    "{:?}: `bench calibrate` refused these data ({})",
                    self.verdict.status,
                    self.verdict.notes.join("; ")
                ),
            );
        }
        range("period_s", self.period_s, 1e-3, 60.0, false)?;
        let period = self.period_s;
        let r = &self.rig;
        let expected_config = if r.single_tank {
            "single-tank"
        } else {
            "two-tank"
        };
        if self.data.tank_config != expected_config {
            return bad(
                "data.tank_config",
                format!(
                    "{:?} disagrees with rig.single_tank = {}",
                    self.data.tank_config, r.single_tank
                ),
            );
        }
        // The rig: the same physical ranges as the emulator's plant.
        range("rig.area1_cm2", r.area1_cm2, 1.0, 1e6, false)?;
        range("rig.area2_cm2", r.area2_cm2, 1.0, 1e6, false)?;
        range("rig.height1_cm", r.height1_cm, 1.0, 1e4, false)?;
        range("rig.height2_cm", r.height2_cm, 1.0, 1e4, false)?;
        range("rig.g_cm_s2", r.g_cm_s2, 1.0, 1e4, false)?;
        pos("rig.c_do_cm2", r.c_do_cm2, r.area2_cm2)?;
        if r.single_tank {
            non_neg("rig.c_db_cm2", r.c_db_cm2, r.area1_cm2.min(r.area2_cm2))?;
        } else {
            pos("rig.c_db_cm2", r.c_db_cm2, r.area1_cm2.min(r.area2_cm2))?;
        }
        pos("rig.pump_gain_cm3s_per_pct", r.pump_gain_cm3s_per_pct, 1e5)?;
        range("rig.pump_a_per_s", r.pump_a_per_s, 1e-4, 1e3, false)?;
        range("rig.pump_b_per_s", r.pump_b_per_s, 1e-4, 1e3, false)?;
        non_neg("rig.pump_delay_s", r.pump_delay_s, MAX_DELAY_S)?;
        let full_flow = 100.0 * r.pump_gain_cm3s_per_pct;
        if !(self.setpoint_cm.is_finite()
            && self.setpoint_cm > 0.0
            && self.setpoint_cm < r.height1_cm)
        {
            return bad(
                "setpoint_cm",
                format!(
                    "must lie inside tank 1 (0 < setpoint < rig.height1_cm = {} cm), got {}",
                    r.height1_cm, self.setpoint_cm
                ),
            );
        }
        // What the data were (reported, and bounding the windows below).
        let d = &self.data;
        if d.samples == 0 {
            return bad("data.samples", "must be > 0".into());
        }
        pos("data.duration_s", d.duration_s, MAX_DATA_S)?;
        pos("data.period_measured_s", d.period_measured_s, 60.0)?;
        non_neg(
            "data.reached_setpoint_s",
            d.reached_setpoint_s,
            d.duration_s,
        )?;
        // Measured ranges: noise reads a little below 0 and above the top, never beyond twice
        // the quantity's range.
        for (f, v, span) in [
            ("data.h1_range_cm", d.h1_range_cm, r.height1_cm),
            ("data.h2_range_cm", d.h2_range_cm, r.height2_cm),
            ("data.qi_range_cm3s", d.qi_range_cm3s, full_flow),
            ("data.u_range_pct", d.u_range_pct, 100.0),
        ] {
            let within = |x: f64| x.is_finite() && x.abs() <= 2.0 * span;
            if !(within(v[0]) && within(v[1]) && v[0] <= v[1]) {
                return bad(
                    f,
                    format!(
                        "must be [min, max] within +-{} (twice the range), got {v:?}",
                        2.0 * span
                    ),
                );
            }
        }
        // Standard errors: finite, >= 0, and below the quantity they qualify (an error as
        // large as the value identified nothing, and it would widen the thresholds it enters
        // until the stage can never fire).
        let u = &self.uncertainty;
        for (f, se, of) in [
            ("uncertainty.c_db_cm2", u.c_db_cm2, r.c_db_cm2),
            ("uncertainty.c_do_cm2", u.c_do_cm2, r.c_do_cm2),
            ("uncertainty.pump_flow_rel", u.pump_flow_rel, 1.0),
            (
                "uncertainty.operating_inflow_se_cm3s",
                u.operating_inflow_se_cm3s,
                u.operating_inflow_cm3s,
            ),
            (
                "uncertainty.level_sigma_cm",
                u.level_sigma_cm,
                self.noise.level_sigma_cm,
            ),
            (
                "uncertainty.flow_sigma_cm3s",
                u.flow_sigma_cm3s,
                self.noise.flow_sigma_cm3s,
            ),
            ("fit.eps1_sigma_cm3s", self.fit.eps1_sigma_cm3s, full_flow),
            (
                "fit.flow_window_sigma_cm3s",
                self.fit.flow_window_sigma_cm3s,
                full_flow,
            ),
        ] {
            non_neg(f, se, of.abs())?;
        }
        non_neg(
            "uncertainty.operating_inflow_cm3s",
            u.operating_inflow_cm3s,
            full_flow,
        )?;
        if !(u.c_db_c_do_corr.is_finite() && u.c_db_c_do_corr.abs() <= 1.0) {
            return bad(
                "uncertainty.c_db_c_do_corr",
                format!("must be in [-1, 1], got {}", u.c_db_c_do_corr),
            );
        }
        pos(
            "noise.level_sigma_cm",
            self.noise.level_sigma_cm,
            r.height1_cm.min(r.height2_cm),
        )?;
        pos(
            "noise.flow_sigma_cm3s",
            self.noise.flow_sigma_cm3s,
            full_flow,
        )?;
        // The flow model (eq. 21) and the stage-4 RLS model.
        let m = &self.flow_model;
        if m.na > MAX_MODEL_ORDER {
            return bad(
                "flow_model.na",
                format!("must be at most {MAX_MODEL_ORDER}, got {}", m.na),
            );
        }
        if m.nb == 0 || m.nb > MAX_MODEL_ORDER {
            return bad(
                "flow_model.nb",
                format!("must be in [1, {MAX_MODEL_ORDER}], got {}", m.nb),
            );
        }
        let max_delay = max_delay_samples(period, d.duration_s);
        for (f, v) in [("flow_model.d", m.d)] {
            if v > max_delay {
                return bad(
                    f,
                    format!(
                        "{v} samples ({} s) exceeds the longest delay the data can hold: {max_delay} samples (min({MAX_DELAY_S} s, data.duration_s / 10) at period_s = {period} s)",
                        v as f64 * period
                    ),
                );
            }
        }
        if m.a.len() != m.na || m.b.len() != m.nb {
            return bad(
                "flow_model",
                format!(
                    "na = {}, nb = {} but {} a and {} b coefficients",
                    m.na,
                    m.nb,
                    m.a.len(),
                    m.b.len()
                ),
            );
        }
        if m.a.iter().chain(&m.b).any(|x| !x.is_finite()) || !m.c.is_finite() {
            return bad("flow_model", "coefficients must be finite".into());
        }
        non_neg("flow_model.sigma2", m.sigma2, full_flow * full_flow)?;
        if m.poles.iter().flatten().any(|x| !x.is_finite()) {
            return bad("flow_model.poles", "must be finite".into());
        }
        // The decision settings.
        let t = &self.thresholds;
        pos("thresholds.arm_band_cm", t.arm_band_cm, r.height1_cm)?;
        non_neg("thresholds.arm_s", t.arm_s, MAX_HOLD_S)?;
        non_neg("thresholds.baseline_s", t.baseline_s, MAX_HOLD_S)?;
        range(
            "thresholds.slope_window_s",
            t.slope_window_s,
            2.0 * period,
            MAX_WINDOW_S,
            false,
        )?;
        pos("thresholds.slope_sigma", t.slope_sigma, 1e3)?;
        non_neg("thresholds.calibration_k", t.calibration_k, 1e3)?;
        let max_window = (MAX_WINDOW_S / period).floor() as usize;
        if t.lrt_window == 0 || t.lrt_window > max_window {
            return bad(
                "thresholds.lrt_window",
                format!(
                    "must be in [1, {max_window}] samples ({MAX_WINDOW_S} s at period_s = {period} s), got {}",
                    t.lrt_window
                ),
            );
        }
        if !(t.lrt_pfa > 0.0 && t.lrt_pfa < 0.5) {
            return bad(
                "thresholds.lrt_pfa",
                format!("must be in (0, 0.5), got {}", t.lrt_pfa),
            );
        }
        non_neg("thresholds.cusum_drift", t.cusum_drift, 1e3)?;
        pos("thresholds.cusum_h", t.cusum_h, 1e6)?;
        range(
            "thresholds.kalman_q_scale",
            t.kalman_q_scale,
            1e-9,
            1e9,
            false,
        )?;
        if !(t.rls_lambda > 0.9 && t.rls_lambda <= 1.0) {
            return bad(
                "thresholds.rls_lambda",
                format!("must be in (0.9, 1], got {}", t.rls_lambda),
            );
        }
        pos("thresholds.rls_trace_max", t.rls_trace_max, 1e12)?;
        pos("thresholds.rls_gain_change", t.rls_gain_change, 1.0)?;
        pos(
            "thresholds.ekf_leak_walk_cm2",
            t.ekf_leak_walk_cm2,
            r.area1_cm2,
        )?;
        non_neg(
            "thresholds.ekf_area_min_cm2",
            t.ekf_area_min_cm2,
            r.area1_cm2,
        )?;
        if !(t.noise_ratio_max.is_finite() && t.noise_ratio_max > 1.0 && t.noise_ratio_max <= 1e3) {
            return bad(
                "thresholds.noise_ratio_max",
                format!("must be in (1, 1000], got {}", t.noise_ratio_max),
            );
        }
        pos(
            "degrees.nominal_inflow_cm3s",
            self.degrees.nominal_inflow_cm3s,
            full_flow,
        )?;
        let b = &self.degrees.lower_pct;
        if !(b.iter().all(|x| x.is_finite() && *x > 0.0 && *x <= 100.0)
            && b.windows(2).all(|w| w[0] < w[1]))
        {
            return bad(
                "degrees.lower_pct",
                format!("bounds must increase within (0, 100] %, got {b:?}"),
            );
        }
        // The fit report: the figures the stages use are bounded; the others are reported
        // only, and may be NaN where calibrate could not measure them (never infinite).
        let f = &self.fit;
        non_neg("fit.eps1_sigma_cm3s", f.eps1_sigma_cm3s, full_flow)?;
        if !(f.kalman_residual_lrv.is_finite()
            && f.kalman_residual_lrv > 0.0
            && f.kalman_residual_lrv <= 1e6)
        {
            return bad(
                "fit.kalman_residual_lrv",
                format!("must be in (0, 1e6], got {}", f.kalman_residual_lrv),
            );
        }
        for (name, v) in [
            ("fit.area1_identified_cm2", f.area1_identified_cm2),
            ("fit.area1_se_cm2", f.area1_se_cm2),
            ("fit.tank2_c_db_cm2", f.tank2_c_db_cm2),
            ("fit.tank2_c_db_se_cm2", f.tank2_c_db_se_cm2),
            ("fit.extra_outflow_cm3s", f.extra_outflow_cm3s),
            ("fit.extra_outflow_se_cm3s", f.extra_outflow_se_cm3s),
            ("fit.eps1_sigma_predicted_cm3s", f.eps1_sigma_predicted_cm3s),
            ("fit.flow_model_residual_cm3s", f.flow_model_residual_cm3s),
        ] {
            if v.is_infinite() {
                return bad(
                    name,
                    format!("must be finite (or nan: not measured), got {v}"),
                );
            }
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
        let h2 = h1_cm.max(0.0) * cb2 / (cb2 + co2);
        let q = r.c_do_cm2 * (2.0 * r.g_cm_s2 * h2).sqrt();
        (h2, q)
    }

    /// The inflow the leak degrees refer to at level `h1_cm`: the leak-free inflow there
    /// (two tanks), or the nominal inflow (single tank, which has no leak-free outflow).
    pub fn reference_inflow_cm3s(&self, h1_cm: f64) -> f64 {
        let (_, q) = self.operating_point(h1_cm);
        if self.rig.single_tank || q <= 0.0 {
            self.degrees.nominal_inflow_cm3s
        } else {
            q
        }
    }

    /// The leak-free pump command that holds `h1_cm`, %.
    pub fn nominal_u_pct(&self, h1_cm: f64) -> f64 {
        self.operating_point(h1_cm).1 / self.rig.pump_gain_cm3s_per_pct
    }

    /// Standard error of the leak-free link flow at level `h1_cm` coming from the
    /// calibration's C_db (the bias a leak estimate from tank 1's balance carries), cm^3/s.
    pub fn link_flow_se_cm3s(&self, h1_cm: f64) -> f64 {
        if self.rig.single_tank {
            return 0.0;
        }
        let (h2, _) = self.operating_point(h1_cm);
        self.uncertainty.c_db_cm2 * (2.0 * self.rig.g_cm_s2 * (h1_cm - h2).max(0.0)).sqrt()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bundled_calibration_parses_and_validates() {
        let c = Calibration::bundled();
        assert!(c.validate().is_ok());
        assert_eq!(c.format, CALIBRATION_FORMAT);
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

    #[test]
    fn a_calibration_of_the_old_format_is_refused_with_what_to_do() {
        let text = Calibration::nominal()
            .to_toml()
            .replacen("format = 2", "format = 1", 1);
        let e = Calibration::from_toml(&text, "old.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("format 1") && e.contains("recalibrate"), "{e}");
        let text = Calibration::nominal()
            .to_toml()
            .replacen("format = 2\n", "", 1);
        let e = Calibration::from_toml(&text, "older.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("none given") && e.contains("recalibrate"), "{e}");
    }

    #[test]
    fn reference_inflow_follows_the_level_on_two_tanks_and_is_nominal_on_one() {
        let c = Calibration::nominal();
        assert!((c.reference_inflow_cm3s(30.0) - c.operating_point(30.0).1).abs() < 1e-12);
        assert!(c.reference_inflow_cm3s(40.0) > c.reference_inflow_cm3s(30.0));
        let mut s = c.clone();
        s.rig.single_tank = true;
        assert_eq!(s.reference_inflow_cm3s(30.0), s.degrees.nominal_inflow_cm3s);
    }

    /// The bundled calibration with one value replaced (`table.key`, or a top-level key).
    fn with_value(key: &str, v: toml::Value) -> String {
        let mut t: toml::Table = toml::from_str(DEFAULT_CALIBRATION_TOML).unwrap();
        match key.split_once('.') {
            Some((table, k)) => {
                t[table].as_table_mut().unwrap().insert(k.into(), v);
            }
            None => {
                t.insert(key.into(), v);
            }
        }
        toml::to_string(&t).unwrap()
    }

    #[test]
    fn the_single_tank_calibration_validates() {
        let text = include_str!("../../../scenarios/single-tank.cal.toml");
        Calibration::from_toml(text, "single-tank.cal.toml").unwrap();
    }

    /// Issue 9's inputs: window lengths and delays that allocated 32-800 GB (capacity
    /// overflow, abort), NaN, negative or zero values that switched the diagnosis off, and
    /// infinite or absurd ones that widened a threshold until no stage could fire: each is
    /// refused, naming its own field.
    #[test]
    fn out_of_range_nan_and_infinite_calibration_values_are_refused_naming_the_field() {
        use toml::Value::{Float as F, Integer as I};
        let cases: Vec<(&str, toml::Value)> = vec![
            ("thresholds.lrt_window", I(4_294_967_295)),
            ("thresholds.lrt_window", I(1_000_000_000_000)),
            ("thresholds.lrt_window", I(0)),
            ("flow_model.d", I(4_294_967_295)),
            ("flow_model.d", I(1_000_000_000_000)),
            ("flow_model.na", I(1_000_000)),
            ("thresholds.slope_window_s", F(1e300)),
            ("thresholds.slope_window_s", F(0.0)),
            ("thresholds.arm_band_cm", F(f64::NAN)),
            ("thresholds.arm_band_cm", F(-1.0)),
            ("thresholds.arm_band_cm", F(0.0)),
            ("thresholds.arm_band_cm", F(f64::INFINITY)),
            ("thresholds.arm_s", F(f64::NAN)),
            ("thresholds.arm_s", F(-1.0)),
            ("thresholds.arm_s", F(1e300)),
            ("thresholds.baseline_s", F(1e300)),
            ("thresholds.slope_sigma", F(f64::NAN)),
            ("thresholds.slope_sigma", F(0.0)),
            ("thresholds.cusum_drift", F(f64::NAN)),
            ("thresholds.cusum_h", F(1e300)),
            ("thresholds.kalman_q_scale", F(1e300)),
            ("thresholds.rls_trace_max", F(1e300)),
            ("thresholds.rls_gain_change", F(f64::NAN)),
            ("thresholds.rls_gain_change", F(0.0)),
            ("thresholds.ekf_leak_walk_cm2", F(1e300)),
            ("thresholds.ekf_area_min_cm2", F(f64::NAN)),
            ("thresholds.ekf_area_min_cm2", F(-1.0)),
            ("thresholds.noise_ratio_max", F(1e300)),
            ("setpoint_cm", F(1e300)),
            ("period_s", F(1e-9)),
            ("data.samples", I(0)),
            ("data.duration_s", F(f64::NAN)),
            ("data.period_measured_s", F(f64::INFINITY)),
            ("data.reached_setpoint_s", F(-1.0)),
            ("rig.area1_cm2", F(1e300)),
            ("rig.pump_delay_s", F(f64::NAN)),
            ("rig.pump_delay_s", F(-1.0)),
            ("rig.pump_gain_cm3s_per_pct", F(1e300)),
            ("uncertainty.c_db_cm2", F(1e300)),
            ("uncertainty.operating_inflow_se_cm3s", F(1e300)),
            ("uncertainty.level_sigma_cm", F(1e300)),
            ("noise.level_sigma_cm", F(1e300)),
            ("flow_model.sigma2", F(f64::NAN)),
            ("fit.flow_window_sigma_cm3s", F(f64::NAN)),
            ("degrees.nominal_inflow_cm3s", F(1e300)),
            (
                "degrees.lower_pct",
                toml::Value::Array(vec![F(-1.0), F(5.0), F(15.0), F(f64::INFINITY)]),
            ),
            ("fit.eps1_sigma_cm3s", F(f64::NAN)),
            ("fit.kalman_residual_lrv", F(1e300)),
            ("fit.area1_se_cm2", F(f64::INFINITY)),
        ];
        for (key, v) in cases {
            let shown = v.to_string();
            match Calibration::from_toml(&with_value(key, v), "cal.toml") {
                Err(CalibrationError::Invalid { field, reason }) => {
                    assert_eq!(field, key, "{key} = {shown}: refused as {field}: {reason}")
                }
                other => panic!("{key} = {shown}: {other:?}"),
            }
        }
        // A figure calibrate could not measure is written as nan, and read back.
        Calibration::from_toml(
            &with_value("fit.area1_identified_cm2", F(f64::NAN)),
            "cal.toml",
        )
        .unwrap();
    }
}
