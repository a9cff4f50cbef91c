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

impl SensorParamError {
    /// The field at fault, as in the TOML table `[sensors]`.
    pub fn field(&self) -> &'static str {
        match self {
            SensorParamError::OutOfRange { field, .. } => field,
        }
    }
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::faults::{FaultKind, FaultSpec};
    use crate::model::{Plant, PlantParams};

    fn state(h1_cm: f64, h2_cm: f64, qi_cm3s: f64) -> PlantState {
        let p = PlantParams {
            h1_init_cm: h1_cm,
            h2_init_cm: h2_cm,
            ..PlantParams::default()
        };
        PlantState {
            qi_cm3s,
            ..Plant::new(p).unwrap().state()
        }
    }

    fn quiet() -> SensorParams {
        SensorParams {
            level_noise_cm: 0.0,
            flow_noise_cm3s: 0.0,
            ..SensorParams::default()
        }
    }

    #[test]
    fn same_seed_gives_the_same_sequence_and_another_seed_differs() {
        let s = state(30.0, 15.0, 42.87);
        let f = FaultSchedule::empty();
        let mut a = Sensors::new(SensorParams::default(), 7);
        let mut b = Sensors::new(SensorParams::default(), 7);
        let mut c = Sensors::new(SensorParams::default(), 8);
        let ra: Vec<_> = (0..1000).map(|_| a.sample(&s, &f, 0.0)).collect();
        let rb: Vec<_> = (0..1000).map(|_| b.sample(&s, &f, 0.0)).collect();
        let rc: Vec<_> = (0..1000).map(|_| c.sample(&s, &f, 0.0)).collect();
        assert_eq!(ra, rb);
        assert_ne!(ra, rc);
        // Noisy, not constant.
        assert!(ra.iter().any(|r| r.h1_cm != ra[0].h1_cm));
    }

    #[test]
    fn noise_std_dev_is_within_5_percent_over_1e5_samples_and_zero_mean() {
        let params = SensorParams {
            level_noise_cm: 0.05,
            flow_noise_cm3s: 0.3,
            ..SensorParams::default()
        };
        let truth = state(30.0, 15.0, 42.87);
        let f = FaultSchedule::empty();
        let mut s = Sensors::new(params, 2024);
        let n = 100_000;
        let (mut sum, mut sq) = ([0.0; 3], [0.0; 3]);
        for _ in 0..n {
            let r = s.sample(&truth, &f, 0.0);
            let e = [r.h1_cm - 30.0, r.h2_cm - 15.0, r.qi_cm3s - 42.87];
            for j in 0..3 {
                sum[j] += e[j];
                sq[j] += e[j] * e[j];
            }
        }
        let nf = f64::from(n);
        for (j, sigma) in [0.05, 0.05, 0.3].into_iter().enumerate() {
            let mean = sum[j] / nf;
            let std = (sq[j] / nf - mean * mean).sqrt();
            assert!(
                (std / sigma - 1.0).abs() < 0.05,
                "channel {j}: std {std} vs {sigma}"
            );
            assert!(
                mean.abs() < 5.0 * sigma / nf.sqrt() + 0.005,
                "channel {j}: mean {mean}"
            );
        }
    }

    #[test]
    fn readings_are_quantised_to_the_resolution() {
        let params = SensorParams {
            level_resolution_cm: 0.05,
            flow_resolution_cm3s: 0.2,
            ..SensorParams::default()
        };
        let truth = state(30.123, 15.456, 42.87);
        let f = FaultSchedule::empty();
        let mut s = Sensors::new(params, 1);
        for _ in 0..1000 {
            let r = s.sample(&truth, &f, 0.0);
            for (x, step) in [(r.h1_cm, 0.05), (r.h2_cm, 0.05), (r.qi_cm3s, 0.2)] {
                let k = x / step;
                assert!((k - k.round()).abs() < 1e-9, "{x} not a multiple of {step}");
            }
        }
        let mut exact = Sensors::new(quiet(), 1);
        let r = exact.sample(&truth, &f, 0.0);
        assert!((r.h1_cm - 30.12).abs() < 1e-12 && (r.h2_cm - 15.46).abs() < 1e-12);
        assert!((r.qi_cm3s - 42.87).abs() < 1e-12);
        let raw = SensorParams {
            level_resolution_cm: 0.0,
            flow_resolution_cm3s: 0.0,
            ..quiet()
        };
        let r = Sensors::new(raw, 1).sample(&truth, &f, 0.0);
        assert_eq!((r.h1_cm, r.h2_cm, r.qi_cm3s), (30.123, 15.456, 42.87));
    }

    #[test]
    fn sensor_faults_distort_h1_and_qi_but_not_h2() {
        let truth = state(30.0, 15.0, 40.0);
        let specs = vec![
            FaultSpec::new(FaultKind::LevelGain, 10.0, 1.05),
            FaultSpec::new(FaultKind::LevelBias, 10.0, 0.5),
            FaultSpec::new(FaultKind::FlowBias, 20.0, -2.0),
            FaultSpec::new(FaultKind::Leak, 0.0, 0.1), // not a sensor fault
        ];
        let f = FaultSchedule::new(specs).unwrap();
        let mut s = Sensors::new(quiet(), 3);
        let before = s.sample(&truth, &f, 5.0);
        assert_eq!(
            (before.h1_cm, before.h2_cm, before.qi_cm3s),
            (30.0, 15.0, 40.0)
        );
        let mid = s.sample(&truth, &f, 15.0);
        assert!(
            (mid.h1_cm - (1.05 * 30.0 + 0.5)).abs() < 1e-9,
            "{}",
            mid.h1_cm
        );
        assert_eq!((mid.h2_cm, mid.qi_cm3s), (15.0, 40.0));
        let late = s.sample(&truth, &f, 25.0);
        assert!((late.qi_cm3s - 38.0).abs() < 1e-9 && late.h2_cm == 15.0);
    }

    #[test]
    fn validation_errors_name_the_field() {
        let bad = SensorParams {
            level_noise_cm: -1.0,
            ..SensorParams::default()
        };
        assert_eq!(
            bad.validate().unwrap_err().to_string(),
            "sensors.level_noise_cm must be finite and >= 0, got -1"
        );
        let bad = SensorParams {
            period_ms: 0,
            ..SensorParams::default()
        };
        assert!(
            bad.validate()
                .unwrap_err()
                .to_string()
                .starts_with("sensors.period_ms")
        );
        let bad = SensorParams {
            flow_resolution_cm3s: f64::NAN,
            ..SensorParams::default()
        };
        assert!(
            bad.validate()
                .unwrap_err()
                .to_string()
                .contains("flow_resolution_cm3s")
        );
        assert!(SensorParams::default().validate().is_ok());
        // Invalid values never panic the sampler.
        let weird = SensorParams {
            level_noise_cm: f64::NAN,
            flow_noise_cm3s: -0.3,
            level_resolution_cm: -1.0,
            ..SensorParams::default()
        };
        let r = Sensors::new(weird, 0).sample(&state(1.0, 1.0, 1.0), &FaultSchedule::empty(), 0.0);
        assert!(r.h1_cm.is_finite() && r.qi_cm3s.is_finite());
    }

    #[test]
    fn sensors_table_deserializes_with_defaults_and_rejects_unknown_fields() {
        let p: SensorParams = toml::from_str("period_ms = 50\nflow_noise_cm3s = 0.1").unwrap();
        assert_eq!(p.period_ms, 50);
        assert_eq!(p.period_s(), 0.05);
        assert_eq!(p.flow_noise_cm3s, 0.1);
        assert_eq!(p.level_noise_cm, 0.05);
        let err = toml::from_str::<SensorParams>("noise = 1.0")
            .unwrap_err()
            .to_string();
        assert!(err.contains("noise"), "{err}");
    }
}
