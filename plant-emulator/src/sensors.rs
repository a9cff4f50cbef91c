//! The rig's sensors: H1 and H2 level sensors and the Qi flow meter.
//!
//! Each reading is the true value, distorted by the active sensor faults (H1 gain and bias,
//! Qi bias: see [`crate::faults`]), plus zero-mean Gaussian noise, quantised to the sensor
//! resolution:
//!
//! ```text
//! H1_m = round((g_l(t) H1 + b_l(t) + n_1) / r_l) r_l
//! H2_m = round((H2 + n_2) / r_l) r_l
//! Qi_m = round((Qi + b_q(t) + n_q) / r_q) r_q
//! ```
//!
//! Noise comes from a [`ChaCha8Rng`] seeded by the caller: the same seed gives the same
//! sequence on every platform. Every sample draws exactly three normal variates (H1, H2, Qi,
//! in that order) whatever the parameters, so changing one noise level does not reshuffle the
//! others.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::faults::FaultSchedule;
use crate::model::PlantState;

/// Sensor parameters: the scenario TOML table `[sensors]`; every field optional.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorParams {
    /// Sampling period (ms). Default 100.
    pub period_ms: u32,
    /// Level noise standard deviation (cm), Gaussian, on H1 and H2. Default 0.05.
    pub level_noise_cm: f64,
    /// Flow noise standard deviation (cm^3/s), Gaussian. Default 0.3.
    pub flow_noise_cm3s: f64,
    /// Level quantisation step (cm); 0 = none. Default 0.01 (the DBC signal's resolution).
    pub level_resolution_cm: f64,
    /// Flow quantisation step (cm^3/s); 0 = none. Default 0.01.
    pub flow_resolution_cm3s: f64,
}

impl Default for SensorParams {
    fn default() -> Self {
        SensorParams {
            period_ms: 100,
            level_noise_cm: 0.05,
            flow_noise_cm3s: 0.3,
            level_resolution_cm: 0.01,
            flow_resolution_cm3s: 0.01,
        }
    }
}

/// An invalid sensor parameter; the message names the field, e.g.
/// `sensors.level_noise_cm must be finite and >= 0, got -1`.
#[derive(Clone, Debug, PartialEq, Error)]
pub enum SensorParamError {
    /// A field is outside its accepted range.
    #[error("sensors.{field} must be {requirement}, got {value}")]
    OutOfRange {
        /// The field at fault.
        field: &'static str,
        /// The accepted range.
        requirement: &'static str,
        /// The offending value.
        value: f64,
    },
}

impl SensorParams {
    /// Rejects unusable values with an error naming the field.
    pub fn validate(&self) -> Result<(), SensorParamError> {
        if !(1..=60_000).contains(&self.period_ms) {
            return Err(SensorParamError::OutOfRange {
                field: "period_ms",
                requirement: "in [1, 60000] ms",
                value: f64::from(self.period_ms),
            });
        }
        let fields = [
            ("level_noise_cm", self.level_noise_cm),
            ("flow_noise_cm3s", self.flow_noise_cm3s),
            ("level_resolution_cm", self.level_resolution_cm),
            ("flow_resolution_cm3s", self.flow_resolution_cm3s),
        ];
        for (field, value) in fields {
            if !(value.is_finite() && value >= 0.0) {
                return Err(SensorParamError::OutOfRange {
                    field,
                    requirement: "finite and >= 0",
                    value,
                });
            }
        }
        Ok(())
    }

    /// Sampling period (s).
    pub fn period_s(&self) -> f64 {
        f64::from(self.period_ms) * 1e-3
    }
}

/// One sample of the three sensors.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SensorReading {
    /// Measured H1 (cm): gain and bias faults, noise, quantisation.
    pub h1_cm: f64,
    /// Measured H2 (cm): noise, quantisation.
    pub h2_cm: f64,
    /// Measured Qi (cm^3/s): bias fault, noise, quantisation.
    pub qi_cm3s: f64,
}

/// Seeded sensor model.
#[derive(Clone, Debug)]
pub struct Sensors {
    params: SensorParams,
    rng: ChaCha8Rng,
}

/// Usable standard deviation: a non-finite or negative value (rejected by
/// [`SensorParams::validate`]) reads as its magnitude, or 0 if not finite.
fn sanitize(v: f64) -> f64 {
    if v.is_finite() { v.abs() } else { 0.0 }
}

/// Rounds `x` to the nearest multiple of `step`; `step <= 0` (or not finite) leaves `x`.
#[inline]
fn quantise(x: f64, step: f64) -> f64 {
    if step > 0.0 && step.is_finite() {
        (x / step).round() * step
    } else {
        x
    }
}

impl Sensors {
    /// Sensors with the given parameters and noise seed. Never fails: call
    /// [`SensorParams::validate`] on untrusted parameters first; an invalid noise level reads
    /// as its magnitude (0 if not finite) and an invalid resolution as no quantisation.
    pub fn new(params: SensorParams, seed: u64) -> Sensors {
        let params = SensorParams {
            level_noise_cm: sanitize(params.level_noise_cm),
            flow_noise_cm3s: sanitize(params.flow_noise_cm3s),
            ..params
        };
        Sensors {
            params,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// The parameters in use.
    pub fn params(&self) -> &SensorParams {
        &self.params
    }

    /// Samples the sensors on the true `state`, with the sensor faults of `faults` evaluated
    /// at `t_s` (the sample instant, normally `state.t_s`).
    pub fn sample(
        &mut self,
        state: &PlantState,
        faults: &FaultSchedule,
        t_s: f64,
    ) -> SensorReading {
        let n1: f64 = StandardNormal.sample(&mut self.rng);
        let n2: f64 = StandardNormal.sample(&mut self.rng);
        let nq: f64 = StandardNormal.sample(&mut self.rng);
        let p = &self.params;
        let h1 = faults.level_gain(t_s) * state.h1_cm
            + faults.level_bias_cm(t_s)
            + p.level_noise_cm * n1;
        let h2 = state.h2_cm + p.level_noise_cm * n2;
        let qi = state.qi_cm3s + faults.flow_bias_cm3s(t_s) + p.flow_noise_cm3s * nq;
        SensorReading {
            h1_cm: quantise(h1, p.level_resolution_cm),
            h2_cm: quantise(h2, p.level_resolution_cm),
            qi_cm3s: quantise(qi, p.flow_resolution_cm3s),
        }
    }
}
