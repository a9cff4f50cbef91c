//! `bench calibrate`: identify the leak-free rig from a leak-free run (a scenario, run
//! lockstep, or a recording) and write the calibration the diag node loads.
//!
//! Steps, all from the frames that crossed the bus (so a real rig's recording works the same):
//! 1. samples: H1, H2, Qi and the pump command sent in reaction, read through the rig's roles
//!    (on the bundled bus PlantLevels, PlantInflow with the same sequence number, PumpCmd);
//! 2. R (eq. 11): the sensor noise from the second differences of each signal (robust: the
//!    median absolute deviation, so the pump's switching does not inflate it);
//! 3. the discharge coefficients C_db and C_do by least squares on the mass balances of tank 1
//!    and tank 2 (eqs. 3-4) over 10 s windows;
//! 4. the flow model u -> Qi (eq. 21) and the height model u -> H1 (eq. 20): batch ARX fits
//!    for every candidate order and delay, the AIC and the pole locations of each (Sections V
//!    and VII), the selected orders, and the first-order models with offset that stage 4's RLS
//!    starts from (theta0);
//! 5. Q (eq. 10): the Kalman process-noise scale that maximises the innovation likelihood of
//!    the stage-3 filter over the calibration data.

use std::path::Path;

use anyhow::{Context, bail};
use diag_node::control::ControllerConfig;
use diag_node::diagnosis::calibration::{AicEntry, ArxModel, Calibration, RlsTheta0};
use diag_node::estimation::arx;
use tankbench_dbc::TimedFrame;
use tankbench_dbc::roles::ResolvedRoles;

/// Aligned samples of a run.
#[derive(Clone, Debug, Default)]
pub struct CalData {
    pub period_s: f64,
    pub t_s: Vec<f64>,
    pub h1_cm: Vec<f64>,
    pub h2_cm: Vec<f64>,
    pub qi_cm3s: Vec<f64>,
    /// The command sent in reaction to the sample, %.
    pub u_pct: Vec<f64>,
}

impl CalData {
    /// Assemble samples from frames in bus order, through the rig's roles: the frame carrying
    /// H1 opens a sample (with H2 and the level counter if they share its message), the inflow
    /// of the same sample completes it (same counter when both counters are bound, else within
    /// half a period), and the next pump command closes it. Incomplete samples are dropped
    /// (never patched with stale values); a rig without H2 gives NaN for H2.
    pub fn from_frames(
        frames: impl IntoIterator<Item = TimedFrame>,
        roles: &ResolvedRoles,
        period_s: f64,
    ) -> CalData {
        let mut d = CalData {
            period_s,
            ..Default::default()
        };
        let half_ns = (period_s * 0.5e9) as u64;
        let mut open: Option<OpenSample> = None;
        // Times relative to the first sample: recordings carry epoch timestamps.
        let mut t0_ns: Option<u64> = None;
        for tf in frames {
            let f = &tf.frame;
            if f.rtr || f.error {
                continue;
            }
            if let Some(Ok(h1)) = roles.h1_cm.read(f) {
                let h2 = match roles.h2_cm.as_ref().and_then(|b| b.read(f)) {
                    Some(Ok(v)) => v,
                    _ => f64::NAN,
                };
                let seq = roles
                    .level_seq
                    .as_ref()
                    .and_then(|b| b.read(f))
                    .and_then(Result::ok);
                let qi = roles
                    .qi_cm3s
                    .as_ref()
                    .and_then(|b| b.read(f))
                    .and_then(Result::ok);
                open = Some((tf.t_ns, h1, h2, seq, qi));
            } else if let (Some(Some(Ok(qi))), Some(o)) =
                (roles.qi_cm3s.as_ref().map(|b| b.read(f)), open.as_mut())
            {
                let seq = roles
                    .flow_seq
                    .as_ref()
                    .and_then(|b| b.read(f))
                    .and_then(Result::ok);
                let same = match (o.3, seq) {
                    (Some(a), Some(b)) => a == b,
                    _ => tf.t_ns.abs_diff(o.0) <= half_ns,
                };
                if same {
                    o.4 = Some(qi);
                }
                if roles
                    .h2_cm
                    .as_ref()
                    .is_some_and(|b| b.in_message(f.id, f.extended))
                    && let Some(Some(Ok(h2))) = roles.h2_cm.as_ref().map(|b| b.read(f))
                {
                    o.2 = h2;
                }
            }
            if roles.is_command(f)
                && let Some(Ok(u)) = roles.pump_cmd_pct.read(f)
                && let Some((t_ns, h1, h2, _, Some(qi))) = open.take()
            {
                let t0 = *t0_ns.get_or_insert(t_ns);
                d.t_s.push(t_ns.saturating_sub(t0) as f64 * 1e-9);
                d.h1_cm.push(h1);
                d.h2_cm.push(h2);
                d.qi_cm3s.push(qi);
                d.u_pct.push(u);
            }
        }
        d
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.t_s.len()
    }

    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.t_s.is_empty()
    }

    /// Keep the samples from `t0_s` on.
    pub fn from_time(&self, t0_s: f64) -> CalData {
        let k0 = self
            .t_s
            .iter()
            .position(|&t| t >= t0_s)
            .unwrap_or(self.len());
        CalData {
            period_s: self.period_s,
            t_s: self.t_s[k0..].to_vec(),
            h1_cm: self.h1_cm[k0..].to_vec(),
            h2_cm: self.h2_cm[k0..].to_vec(),
            qi_cm3s: self.qi_cm3s[k0..].to_vec(),
            u_pct: self.u_pct[k0..].to_vec(),
        }
    }
}

/// A sample being assembled: (t_ns, H1, H2, level counter, Qi).
type OpenSample = (u64, f64, f64, Option<f64>, Option<f64>);

/// Robust noise standard deviation from second differences: for white noise of variance
/// s^2 on a smooth signal, the second difference has variance 6 s^2; the MAD (x 1.4826) of
/// the second differences estimates its standard deviation without the rare large steps.
pub fn noise_sigma(y: &[f64]) -> f64 {
    if y.len() < 4 {
        return f64::NAN;
    }
    let mut d2: Vec<f64> = y.windows(3).map(|w| w[2] - 2.0 * w[1] + w[0]).collect();
    let med = median(&mut d2.clone());
    for v in d2.iter_mut() {
        *v = (*v - med).abs();
    }
    1.4826 * median(&mut d2) / 6f64.sqrt()
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Least-squares discharge coefficients from the mass balances over windows of 10 s:
/// tank 1: mean(Qi) - A1 dH1/dt = C_db mean(sqrt(2g(H1-H2))) (eq. 3);
/// tank 2: A2 dH2/dt + C_db mean(sqrt(2g(H1-H2))) = C_do mean(sqrt(2g H2)) (eq. 4).
/// The slopes come from the means of the first and last quarter of each window.
pub fn discharge_coefficients(
    d: &CalData,
    area1: f64,
    area2: f64,
    g: f64,
    single_tank: bool,
) -> (f64, f64) {
    let w = ((10.0 / d.period_s) as usize).max(8);
    let q = w / 4;
    let span = (w - q) as f64 * d.period_s;
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    // Per window: (x1, y1, x2, A2 dH2/dt).
    let mut win = Vec::new();
    for k in (0..d.len().saturating_sub(w - 1)).step_by(w) {
        let r = k..k + w;
        let slope = |v: &[f64]| (mean(&v[k + w - q..k + w]) - mean(&v[k..k + q])) / span;
        let x1 = mean(
            &r.clone()
                .map(|i| {
                    let dh = d.h1_cm[i] - d.h2_cm[i];
                    dh.signum() * (2.0 * g * dh.abs()).sqrt()
                })
                .collect::<Vec<_>>(),
        );
        let x2 = mean(
            &r.clone()
                .map(|i| (2.0 * g * d.h2_cm[i].max(0.0)).sqrt())
                .collect::<Vec<_>>(),
        );
        let y1 = mean(&d.qi_cm3s[r]) - area1 * slope(&d.h1_cm);
        win.push((x1, y1, x2, area2 * slope(&d.h2_cm)));
    }
    let c_db = if single_tank {
        0.0
    } else {
        let (xy, xx) = win
            .iter()
            .fold((0.0, 0.0), |(a, b), w| (a + w.0 * w.1, b + w.0 * w.0));
        xy / xx.max(1e-12)
    };
    let (xy, xx) = win.iter().fold((0.0, 0.0), |(a, b), w| {
        (a + w.2 * (w.3 + c_db * w.0), b + w.2 * w.2)
    });
    (c_db, xy / xx.max(1e-12))
}

/// What `bench calibrate` identified, with the report it prints.
pub struct CalibrationResult {
    pub calibration: Calibration,
    pub samples: usize,
}

/// Identify a calibration from leak-free data of a run at `setpoint_cm`.
pub fn identify(
    data: &CalData,
    source: &str,
    setpoint_cm: f64,
    rig: &plant_emulator::model::PlantParams,
) -> anyhow::Result<CalibrationResult> {
    if data.len() < 3000 {
        bail!(
            "{source}: {} complete samples; calibration needs at least 3000 (5 minutes at 100 ms)",
            data.len()
        );
    }
    // Skip the filling transient: from the first time H1 reached the setpoint, plus 60 s.
    let t_reach = data
        .t_s
        .iter()
        .zip(&data.h1_cm)
        .find(|(_, h)| **h >= setpoint_cm - 0.5)
        .map(|(t, _)| *t)
        .with_context(|| format!("{source}: H1 never reached the setpoint {setpoint_cm} cm"))?;
    let d = data.from_time(t_reach + 60.0);
    if d.len() < 2000 {
        bail!(
            "{source}: only {} samples after the level settled; run longer",
            d.len()
        );
    }
    let single = matches!(rig.config, plant_emulator::model::TankConfig::SingleTank);
    let mut cal = Calibration::nominal();
    cal.source = source.to_string();
    cal.period_s = d.period_s;
    cal.setpoint_cm = setpoint_cm;
    cal.rig.single_tank = single;
    cal.rig.area1_cm2 = rig.area1_cm2;
    cal.rig.area2_cm2 = rig.area2_cm2;
    cal.rig.height1_cm = rig.height1_cm;
    cal.rig.height2_cm = rig.height2_cm;
    cal.rig.g_cm_s2 = rig.g_cm_s2;
    // Noise (R, eq. 11).
    cal.noise.level_sigma_cm = noise_sigma(&d.h1_cm);
    cal.noise.flow_sigma_cm3s = noise_sigma(&d.qi_cm3s);
    // Discharge coefficients (eqs. 3-4).
    let (c_db, c_do) =
        discharge_coefficients(&d, rig.area1_cm2, rig.area2_cm2, rig.g_cm_s2, single);
    cal.rig.c_db_cm2 = c_db;
    // Single tank: tank 2 receives nothing, so C_do cannot be identified (and is not used).
    cal.rig.c_do_cm2 = if single { rig.c_do_cm2 } else { c_do };
    // Models and AIC (Sections V, VII).
    let mut table = Vec::new();
    let fm = select(
        &d.qi_cm3s,
        &d.u_pct,
        "flow",
        "qi_cm3s",
        arx::ArxGrid {
            na: vec![1, 2, 3],
            nb: vec![1, 2, 3],
            d: (1..=20).collect(),
        },
        &mut table,
    )?;
    let height = select(
        &d.h1_cm,
        &d.u_pct,
        "height",
        "h1_cm",
        arx::ArxGrid {
            na: vec![1, 2],
            nb: vec![1, 2, 3],
            d: (1..=40).collect(),
        },
        &mut table,
    )?;
    cal.aic_table = table;
    let fpoles = fm.poles.clone();
    // Pump: DC gain and lags from the flow model's poles, delay from d.
    cal.rig.pump_gain_cm3s_per_pct = fm.dc_gain();
    let rates: Vec<f64> = fpoles
        .iter()
        .filter(|p| p[1].abs() < 1e-9 && p[0] > 0.0 && p[0] < 1.0)
        .map(|p| -p[0].ln() / d.period_s)
        .collect();
    if let Some(&a) = rates.iter().min_by(|x, y| x.total_cmp(y)) {
        cal.rig.pump_a_per_s = a;
    }
    if let Some(&b) = rates.iter().max_by(|x, y| x.total_cmp(y))
        && rates.len() > 1
    {
        cal.rig.pump_b_per_s = b;
    }
    cal.rig.pump_delay_s = (fm.d.saturating_sub(1)) as f64 * d.period_s;
    cal.flow_model = fm;
    cal.height_model = height;
    // theta0 of stage 4: first-order models with offset (eqs. 20-21 as in the paper).
    let f1 = best_first_order(&d.qi_cm3s, &d.u_pct, 1..=20, "qi_cm3s")?;
    let h1 = best_first_order(&d.h1_cm, &d.u_pct, 1..=40, "h1_cm")?;
    // Stage 4 estimates the flow model in output-error form (qi = b x + c on the input
    // filtered by the calibrated pole): fit theta0's b and c the same way.
    let (b_oe, c_oe) = output_error_fit(&d.qi_cm3s, &d.u_pct, f1.a[0], f1.d.saturating_sub(1));
    cal.rls = RlsTheta0 {
        flow_theta0: vec![f1.a[0], b_oe, c_oe],
        flow_delay: f1.d.saturating_sub(1),
        height_theta0: vec![h1.a[0], h1.b[0], h1.c],
        height_delay: h1.d,
    };
    let (_, q0) = cal.operating_point(setpoint_cm);
    cal.degrees.nominal_inflow_cm3s = if q0 > 0.0 {
        q0
    } else {
        rig.pump_gain_cm3s_per_pct * 50.0
    };
    // Q (eq. 10) by maximum likelihood of the stage-3 innovations.
    cal.thresholds.kalman_q_scale = kalman_q_by_likelihood(&cal, &d)?;
    cal.validate()
        .map_err(|e| anyhow::anyhow!("{source}: identified calibration is unusable: {e}"))?;
    Ok(CalibrationResult {
        calibration: cal,
        samples: d.len(),
    })
}

fn model_from_row(row: &arx::AicRow, output: &str) -> ArxModel {
    let (na, nb) = (row.na, row.nb);
    ArxModel {
        output: output.into(),
        input: "u_pct".into(),
        na,
        nb,
        d: row.d,
        a: row.params[..na].to_vec(),
        b: row.params[na..na + nb].to_vec(),
        c: if row.constant {
            row.params[na + nb]
        } else {
            0.0
        },
        sigma2: row.sigma2,
        poles: row.poles.iter().map(|&(re, im)| [re, im]).collect(),
    }
}

/// Fit every candidate order, keep the AIC table, return the selected model (lowest AIC
/// among the candidates whose poles pass the check: stable, no spurious pole at the origin,
/// no pole-zero cancellation).
fn select(
    y: &[f64],
    u: &[f64],
    name: &str,
    output: &str,
    grid: arx::ArxGrid,
    table: &mut Vec<AicEntry>,
) -> anyhow::Result<ArxModel> {
    let mut t = arx::select_order(y, u, &grid, true, &arx::PoleCheck::default())
        .map_err(|e| anyhow::anyhow!("{name} model: {e}"))?;
    // A pole on the negative real axis has no continuous-time counterpart (a sampled LTI
    // system has poles e^{sT}): it models the noise, not the rig. Reject such candidates
    // and re-select by AIC among the rest.
    for row in t.rows.iter_mut() {
        if row.accepted
            && row
                .poles
                .iter()
                .any(|&(re, im)| im.abs() < 1e-9 && re < -0.05)
        {
            row.accepted = false;
            row.note = "negative real pole: no continuous-time counterpart (noise artifact)".into();
        }
    }
    t.best = t
        .rows
        .iter()
        .enumerate()
        .filter(|(_, r)| r.accepted && r.aic.is_finite())
        .min_by(|a, b| a.1.aic.total_cmp(&b.1.aic))
        .map(|(i, _)| i);
    for (i, row) in t.rows.iter().enumerate() {
        table.push(AicEntry {
            model: name.into(),
            na: row.na,
            nb: row.nb,
            d: row.d,
            sigma2: row.sigma2,
            aic: row.aic,
            poles: row.poles.iter().map(|&(re, im)| [re, im]).collect(),
            accepted: row.accepted,
            selected: t.best == Some(i),
            note: row.note.clone(),
        });
    }
    let best = t
        .best_row()
        .with_context(|| format!("{name} model: no candidate order passed the pole check"))?;
    Ok(model_from_row(best, output))
}

/// The first-order model with offset (eqs. 20-21 as in the paper) with the delay of lowest AIC.
fn best_first_order(
    y: &[f64],
    u: &[f64],
    d: std::ops::RangeInclusive<usize>,
    output: &str,
) -> anyhow::Result<ArxModel> {
    let grid = arx::ArxGrid {
        na: vec![1],
        nb: vec![1],
        d: d.collect(),
    };
    let check = arx::PoleCheck {
        process_stable: false,
        ..arx::PoleCheck::default()
    };
    let t = arx::select_order(y, u, &grid, true, &check)
        .map_err(|e| anyhow::anyhow!("first-order {output} model: {e}"))?;
    let best = t
        .best_row()
        .with_context(|| format!("first-order {output} model: no candidate"))?;
    Ok(model_from_row(best, output))
}

/// Least squares of `y(k) = b x(k) + c` with `x(k) = a x(k-1) + u(k-1-d)` (the filtered input
/// of stage 4's flow model), after a start-up of 200 samples.
fn output_error_fit(y: &[f64], u: &[f64], a: f64, d: usize) -> (f64, f64) {
    let mut x = 0.0;
    let (mut sxx, mut sx, mut sxy, mut sy, mut n) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for k in 0..y.len() {
        let uk = if k > d { u[k - 1 - d] } else { u[0] };
        x = a * x + uk;
        if k >= 200 {
            sxx += x * x;
            sx += x;
            sxy += x * y[k];
            sy += y[k];
            n += 1.0;
        }
    }
    let det = n * sxx - sx * sx;
    if det.abs() < 1e-12 {
        return (0.0, sy / n.max(1.0));
    }
    ((n * sxy - sx * sy) / det, (sxx * sy - sx * sxy) / det)
}

/// The process-noise scale (Q = q x shape) that maximises the Gaussian likelihood of the
/// stage-3 innovations over the calibration data: minimise sum(ln det S + e' S^-1 e).
fn kalman_q_by_likelihood(cal: &Calibration, d: &CalData) -> anyhow::Result<f64> {
    use diag_node::control::ControllerKind;
    use diag_node::diagnosis::Sample;
    use diag_node::diagnosis::kalman_stage::KalmanStage;
    let ctrl = ControllerConfig::new(ControllerKind::Pi, cal.setpoint_cm).resolve(0.0)?;
    let mut best = (f64::INFINITY, 1.0);
    for q in diag_node::estimation::kalman::log_grid(1e-2, 1e3, 21) {
        let mut c = cal.clone();
        c.thresholds.kalman_q_scale = q;
        let Ok(mut st) = KalmanStage::new(&c, &ctrl, d.period_s) else {
            continue;
        };
        let ln_det = st.filter().innovation_covariance().determinant().ln();
        let mut nll = 0.0;
        let mut n = 0usize;
        for k in 0..d.len() {
            let s = Sample {
                t_s: d.t_s[k],
                h1_cm: d.h1_cm[k],
                h2_cm: Some(d.h2_cm[k]),
                qi_cm3s: Some(d.qi_cm3s[k]),
                u_pct: d.u_pct[k],
                loop_closed: true,
            };
            let out = st.update(&s);
            // Skip the filter's start-up transient.
            if k > 300 {
                nll += ln_det + out.nis;
                n += 1;
            }
        }
        if n > 0 && nll.is_finite() && nll < best.0 {
            best = (nll, q);
        }
    }
    Ok(best.1)
}

/// Calibrate from a scenario file (run lockstep, leak-free, the diag node closing the loop
/// without a diagnosis) or a recording (its own rig, scenario and metadata unless overridden).
pub fn calibrate_from_path(
    input: &Path,
    o: &crate::recorded::RecordedOverrides,
) -> anyhow::Result<CalibrationResult> {
    use crate::session::InputError;
    let is_mcap = input.extension().is_some_and(|e| e == "mcap");
    if is_mcap {
        let reader = crate::recording::read_session(input)
            .with_context(|| format!("reading {}", input.display()))?;
        let setup = crate::recorded::setup_of(&reader, o, crate::recorded::Diagnosis::Off)
            .map_err(InputError::from)?
            .ok_or_else(|| {
                InputError::Other(format!(
                    "{}: the recording carries no scenario; pass --scenario with the rig's controller (and --rig for its bus)",
                    input.display()
                ))
            })?;
        let s = &setup.scenario;
        if !s.faults.is_empty() {
            bail!(
                "{}: the recorded scenario has [[fault]] entries; calibration needs a leak-free run",
                input.display()
            );
        }
        let mut frames = Vec::new();
        for f in reader.frames() {
            frames.push(f.with_context(|| format!("reading frames of {}", input.display()))?);
        }
        let period_s = f64::from(s.sensors.period_ms) / 1000.0;
        let data = CalData::from_frames(frames, &setup.rig().resolved, period_s);
        identify(
            &data,
            &input.display().to_string(),
            s.controller.setpoint_cm,
            &s.plant,
        )
    } else {
        let overrides = tankbench_rig::Overrides {
            rig: o.rig.clone(),
            calibration: None,
        };
        let setup =
            tankbench_rig::Setup::load_control_only(input, &overrides).map_err(InputError::from)?;
        let s = &setup.scenario;
        if !s.faults.is_empty() {
            return Err(InputError::Other(format!(
                "{}: the scenario has [[fault]] entries; calibration needs a leak-free run",
                input.display()
            ))
            .into());
        }
        let mut frames = Vec::new();
        crate::session::run_session_with(
            &setup,
            &crate::session::SessionOptions::default(),
            &mut |t_ns, frame| {
                frames.push(TimedFrame {
                    t_ns,
                    frame: *frame,
                })
            },
        )?;
        let period_s = f64::from(s.sensors.period_ms) / 1000.0;
        let data = CalData::from_frames(frames, &setup.rig().resolved, period_s);
        identify(
            &data,
            &input.display().to_string(),
            s.controller.setpoint_cm,
            &s.plant,
        )
    }
}
