//! `bench campaign --rigs N`: the diagnosis on random rigs nobody tuned it for.
//!
//! Each rig is drawn from the documented ranges ([`RIG_RANGES`]), then treated as a user would
//! treat a new rig:
//! 1. a leak-free on/off run of the rig with its own seed is calibrated by the same code as
//!    `bench calibrate` ([`crate::calibrate::calibrate_setup`]); nothing the campaign knows
//!    about the rig reaches the diagnosis except through that calibration (the declared
//!    geometry of the scenario's `[plant]` table, the period and setpoint, as for a real rig);
//!    a refusal is recorded with its reason and the rig gets no further runs;
//! 2. the rig's controller is tuned from its calibration (SIMC rules on the identified pump
//!    gain, delay and lags, [`tune_controller`]), as an engineer would;
//! 3. the runs, each with the rig's calibration: leak-free hours; leaks of 2, 5, 10 and 20 % of
//!    the operating inflow, as steps and as 300 s ramps; a leak of 10 % opening 300 s into a
//!    pump fault (gain 0.85).
//!
//! The operating inflow is the true leak-free inflow at the setpoint (eqs. 3-4 at steady
//! state); the single tank has none (its pump idles at the setpoint), and uses the pump's flow
//! at 50 % command, as the diagnosis does for its degrees. A leak of p % has the orifice
//! `C_dl = p/100 Q / sqrt(2 g H1)` at the setpoint (eq. 2). Onsets are drawn after the rig has
//! settled: 120 s after the rig check first said ok in the rig's leak-free runs (the latest of
//! them; without leak-free runs, twice the calibration run's time to reach the setpoint plus
//! 400 s), at least 600 s, plus a jitter of [0, 200) s.
//!
//! Interrupted runs: each rig's result is written to `OUT/rigNNN/result.json` the moment the
//! rig is done; a signal (SIGINT, SIGTERM) stops the runs in progress, writes no tables and
//! says how many rigs finished; `bench campaign --rigs N --resume` with the same options
//! (checked against `OUT/rig-campaign-plan.json`) keeps the finished rigs and runs only the
//! others, and its tables equal an uninterrupted campaign's.
//!
//! Outputs (written atomically): `OUT/rig-campaign.html` (one row per rig with its outcome,
//! and the targets: `bench report OUT` remakes it), `OUT/rig-campaign.md` (targets, per-size, per-controller,
//! per-period tables, the calibration's own coverage, refused and flagged rigs),
//! `OUT/rig-runs.csv` (one row per run), `OUT/rigs.csv` (one row per rig: its parameters and
//! calibration), `OUT/rig-runs.jsonl` (every run's summary), and per rig `OUT/rigNNN/`: the
//! calibration run's scenario, the calibration, and every run's scenario (whose
//! `[diagnosis] calibration` points at it), so any run is reproduced by
//! `bench run OUT/rigNNN/RUN.toml`.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use diag_node::control::{ControllerConfig, ControllerKind};
use diag_node::diagnosis::Calibration;
use plant_emulator::faults::{FaultKind, FaultSpec};
use plant_emulator::model::{PlantParams, TankConfig};
use plant_emulator::node::EmulatorConfig;
use plant_emulator::sensors::SensorParams;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::campaign::{
    CampaignInterrupted, csv_field, fmt_rate, median, mix64, pct_of, percentile, write_atomic,
};
use crate::interrupt::Interrupt;
use crate::score::Summary;
use crate::session::{self, InputError};
use tankbench_rig::RigProfile;
use tankbench_rig::scenario::{NodeSettings, Scenario};
use tankbench_rig::setup::Setup;
use tankbench_rig::source::SourceFile;

/// The documented ranges rigs are drawn from (uniform unless noted).
pub struct RigRanges {
    /// Tank cross-sections A1, A2, cm^2.
    pub area_cm2: (f64, f64),
    /// Link and outlet discharge coefficients C_db, C_do, cm^2.
    pub coeff_cm2: (f64, f64),
    /// Tank heights, cm.
    pub height_cm: (f64, f64),
    /// Pump lags (time constants 1/a, 1/b) and pure delay, s.
    pub pump_time_s: (f64, f64),
    /// The leak-free operating command, % (the pump gain follows: K = Q0 / u0); single tank:
    /// the pump gain itself, cm^3/s per %.
    pub operating_command_pct: (f64, f64),
    pub single_tank_pump_gain: (f64, f64),
    /// Largest pump flow, cm^3/s (the DBC's Qi range is +-327.67).
    pub max_pump_flow_cm3s: f64,
    /// Level and flow noise, factor on the defaults (0.05 cm, 0.3 cm^3/s), log-uniform.
    pub noise_factor: (f64, f64),
    /// Sample periods, ms (one of).
    pub periods_ms: [u32; 3],
    /// Setpoint, fraction of tank 1's height.
    pub setpoint_frac: (f64, f64),
    /// Tank 2's steady level stays below this fraction of its height.
    pub h2_max_frac: f64,
    /// Every this-many-th rig is single-tank (the others two-tank).
    pub single_tank_every: usize,
}

/// The ranges of the task (issue 7).
pub const RIG_RANGES: RigRanges = RigRanges {
    area_cm2: (50.0, 300.0),
    coeff_cm2: (0.1, 0.5),
    height_cm: (40.0, 100.0),
    pump_time_s: (0.2, 3.0),
    operating_command_pct: (25.0, 65.0),
    single_tank_pump_gain: (0.3, 3.0),
    max_pump_flow_cm3s: 300.0,
    noise_factor: (0.5, 4.0),
    periods_ms: [50, 100, 200],
    setpoint_frac: (0.25, 0.75),
    h2_max_frac: 0.9,
    single_tank_every: 4,
};

/// Leak sizes, % of the operating inflow.
pub const LEAK_PCTS: [f64; 4] = [2.0, 5.0, 10.0, 20.0];
/// Ramp length of the ramped leaks, s.
pub const RAMP_S: f64 = 300.0;
/// Time from the onset to the end of a leak run, s.
pub const AFTER_ONSET_S: f64 = 900.0;
/// The pump fault of the two-fault run, and the leak that opens during it.
pub const PUMP_FAULT_GAIN: f64 = 0.85;
pub const PUMP_THEN_LEAK_PCT: f64 = 10.0;
pub const PUMP_THEN_LEAK_AFTER_S: f64 = 300.0;
/// Duration of the calibration run, s.
pub const CALIBRATION_RUN_S: f64 = 2400.0;

/// One random rig.
#[derive(Clone, Debug, PartialEq)]
pub struct RigSpec {
    pub index: usize,
    pub seed: u64,
    pub plant: PlantParams,
    pub sensors: SensorParams,
    pub controller: ControllerKind,
    pub setpoint_cm: f64,
    /// The operating inflow the leak sizes refer to, cm^3/s.
    pub operating_inflow_cm3s: f64,
}

impl RigSpec {
    /// The rig is the single-tank configuration.
    pub fn single_tank(&self) -> bool {
        matches!(self.plant.config, TankConfig::SingleTank)
    }
}

fn uniform(rng: &mut ChaCha8Rng, (lo, hi): (f64, f64)) -> f64 {
    lo + (hi - lo) * rng.random::<f64>()
}

fn log_uniform(rng: &mut ChaCha8Rng, (lo, hi): (f64, f64)) -> f64 {
    (lo.ln() + (hi.ln() - lo.ln()) * rng.random::<f64>()).exp()
}

/// Draw rig `index` of a campaign (deterministic: same seed and index, same rig). Draws that
/// violate a feasibility rule (tank 2 above 90 % of its height, pump flow beyond the DBC's Qi
/// range) are drawn again.
pub fn draw_rig(campaign_seed: u64, index: usize) -> RigSpec {
    let r = &RIG_RANGES;
    let seed = mix64(campaign_seed ^ mix64(0x5249_4753 ^ index as u64));
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let controller = ControllerKind::ALL[index % 4];
    let single = (index / 4) % r.single_tank_every == r.single_tank_every - 1;
    loop {
        let area1 = uniform(&mut rng, r.area_cm2);
        let area2 = uniform(&mut rng, r.area_cm2);
        let c_db = uniform(&mut rng, r.coeff_cm2);
        let c_do = uniform(&mut rng, r.coeff_cm2);
        let height1 = uniform(&mut rng, r.height_cm);
        let height2 = uniform(&mut rng, r.height_cm);
        let lag_a = uniform(&mut rng, r.pump_time_s);
        let lag_b = uniform(&mut rng, r.pump_time_s);
        let delay = uniform(&mut rng, r.pump_time_s);
        let u0 = uniform(&mut rng, r.operating_command_pct);
        let k_single = uniform(&mut rng, r.single_tank_pump_gain);
        let level_f = log_uniform(&mut rng, r.noise_factor);
        let flow_f = log_uniform(&mut rng, r.noise_factor);
        let period = r.periods_ms[rng.random_range(0..3)];
        let sp_frac = uniform(&mut rng, r.setpoint_frac);
        let setpoint = (sp_frac * height1 * 10.0).round() / 10.0;
        let mut plant = PlantParams {
            config: if single {
                TankConfig::SingleTank
            } else {
                TankConfig::TwoTank
            },
            area1_cm2: area1,
            area2_cm2: area2,
            height1_cm: height1,
            height2_cm: height2,
            c_db_cm2: c_db,
            c_do_cm2: c_do,
            pump_a_per_s: 1.0 / lag_a,
            pump_b_per_s: 1.0 / lag_b,
            pump_delay_s: delay,
            ..PlantParams::default()
        };
        let q_op = if single {
            plant.pump_gain_cm3s_per_pct = k_single;
            k_single * 50.0
        } else {
            let (cb2, co2) = (c_db * c_db, c_do * c_do);
            let h2 = setpoint * cb2 / (cb2 + co2);
            if h2 > r.h2_max_frac * height2 {
                continue;
            }
            let q0 = c_do * (2.0 * plant.g_cm_s2 * h2).sqrt();
            plant.pump_gain_cm3s_per_pct = q0 / u0;
            q0
        };
        if plant.pump_gain_cm3s_per_pct * 100.0 > r.max_pump_flow_cm3s {
            continue;
        }
        let sensors = SensorParams {
            period_ms: period,
            level_noise_cm: 0.05 * level_f,
            flow_noise_cm3s: 0.3 * flow_f,
            ..SensorParams::default()
        };
        return RigSpec {
            index,
            seed,
            plant,
            sensors,
            controller,
            setpoint_cm: setpoint,
            operating_inflow_cm3s: q_op,
        };
    }
}

/// The controller an engineer would set up from the rig's calibration: SIMC rules for an
/// integrating process (tank 1 at the setpoint; the link valve only makes it easier), with
/// gain k' = K / A1 (cm/s per %), the effective delay theta = the pump's delay plus its lags
/// plus half a sample, and a closed-loop time constant tau_c = max(5 s, 3 theta) (margin for
/// the noise and the model's error): Kc = 1 / (k' (tau_c + theta)), Ti = 4 (tau_c + theta);
/// PID adds Td = the pump's larger lag (series form, derivative filter Td / 5). On/off keeps
/// its defaults (hysteresis 0.5 cm, 0/100 %).
pub fn tune_controller(kind: ControllerKind, cal: &Calibration) -> ControllerConfig {
    let mut c = ControllerConfig::new(kind, cal.setpoint_cm);
    let r = &cal.rig;
    let k = r.pump_gain_cm3s_per_pct / r.area1_cm2;
    let lags = 1.0 / r.pump_a_per_s + 1.0 / r.pump_b_per_s;
    let theta = r.pump_delay_s + lags + 0.5 * cal.period_s;
    let tau_c = (3.0 * theta).max(5.0);
    let kc = 1.0 / (k * (tau_c + theta));
    let ti = 4.0 * (tau_c + theta);
    match kind {
        ControllerKind::Onoff => {}
        ControllerKind::P => c.kp = Some(kc),
        ControllerKind::Pi => {
            c.kp = Some(kc);
            c.ki = Some(kc / ti);
        }
        ControllerKind::Pid => {
            let td = 1.0 / r.pump_a_per_s.min(r.pump_b_per_s);
            c.kp = Some(kc);
            c.ki = Some(kc / ti);
            c.kd = Some(kc * td);
            c.tf_s = Some((td / 5.0).max(cal.period_s));
        }
    }
    c
}

/// What a rig run injects.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RigRunKind {
    LeakFree,
    /// A leak of this % of the operating inflow, ramped over [`RAMP_S`] when `ramp`.
    Leak {
        pct: f64,
        ramp: bool,
    },
    /// A pump fault, then a leak of [`PUMP_THEN_LEAK_PCT`] % during it.
    PumpThenLeak,
}

impl RigRunKind {
    fn name(&self) -> String {
        match self {
            RigRunKind::LeakFree => "leak_free".into(),
            RigRunKind::Leak { pct, ramp } => {
                format!("leak{pct}pct-{}", if *ramp { "ramp" } else { "step" })
            }
            RigRunKind::PumpThenLeak => "pump_then_leak".into(),
        }
    }

    fn leak_pct(&self) -> Option<f64> {
        match self {
            RigRunKind::LeakFree => None,
            RigRunKind::Leak { pct, .. } => Some(*pct),
            RigRunKind::PumpThenLeak => Some(PUMP_THEN_LEAK_PCT),
        }
    }
}

/// One run of a rig.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RigRun {
    pub rig: usize,
    pub kind: RigRunKind,
    pub name: String,
    pub seed: u64,
    pub duration_s: f64,
    /// The leak's onset, s.
    pub leak_onset_s: Option<f64>,
    /// The true leak area, cm^2.
    pub leak_area_cm2: f64,
    pub summary: Summary,
}

/// A rig and how it went.
#[derive(Clone, Debug, PartialEq)]
pub struct RigResult {
    pub spec: RigSpec,
    /// The calibration, or why `bench calibrate` refused the rig.
    pub calibration: Result<Calibration, String>,
    pub runs: Vec<RigRun>,
}

/// Options of a random-rig campaign.
#[derive(Clone, Debug)]
pub struct RigCampaignOptions {
    pub out_dir: PathBuf,
    pub rigs: usize,
    /// What each rig runs.
    pub plan: RigPlan,
    pub threads: usize,
    pub campaign_seed: u64,
    pub progress: bool,
    /// Keep the rigs an interrupted campaign of the same options finished in `out_dir`.
    pub resume: bool,
    /// Stop at this flag: the runs in progress end, the finished rigs stay on disk.
    pub interrupt: Option<Interrupt>,
}

/// What each rig of a campaign runs ([`RigPlan::default`] is the campaign of the task; tests
/// use smaller plans).
#[derive(Clone, Debug, PartialEq)]
pub struct RigPlan {
    /// Leak-free hours per rig (in runs of at most 2 h).
    pub leak_free_hours: f64,
    /// Leak sizes, % of the operating inflow.
    pub leak_pcts: Vec<f64>,
    /// Each leak also as a [`RAMP_S`] ramp.
    pub ramps: bool,
    /// The leak during a pump fault.
    pub pump_then_leak: bool,
}

impl RigPlan {
    /// The campaign of the task with `leak_free_hours` per rig.
    pub fn with_hours(leak_free_hours: f64) -> Self {
        RigPlan {
            leak_free_hours,
            leak_pcts: LEAK_PCTS.to_vec(),
            ramps: true,
            pump_then_leak: true,
        }
    }
}

/// The default campaign seed: the rigs the report in README comes from. They were not looked
/// at while the diagnosis was developed; that was done on [`RIG_TUNING_SEED`].
pub const RIG_CAMPAIGN_SEED: u64 = 0x5eed_0007;
/// The seed of the rigs (0-23) the diagnosis was developed on: kept apart from the report.
pub const RIG_TUNING_SEED: u64 = 0x7269_6773_2026;

fn scenario_for(
    spec: &RigSpec,
    name: &str,
    seed: u64,
    duration_s: f64,
    controller: ControllerConfig,
    faults: Vec<FaultSpec>,
) -> Result<(Scenario, SourceFile), InputError> {
    let rig = RigProfile::bundled();
    let mut s = Scenario::on_rig(name, duration_s, controller, &rig);
    s.seed = seed;
    s.plant = spec.plant.clone();
    s.sensors = spec.sensors.clone();
    s.emulator = EmulatorConfig::default();
    s.node = NodeSettings {
        interlock_cm: 0.95 * spec.plant.height1_cm,
        ..NodeSettings::default()
    };
    s.faults = faults;
    // Through TOML and back: exactly what `bench run` would do with that file.
    let text = s.to_toml(None).map_err(InputError::Other)?;
    let source = SourceFile {
        path: PathBuf::from(format!("{name}.toml")),
        text,
    };
    let (s, _) = Scenario::on_loaded_rig(&source, rig)?;
    Ok((s, source))
}

fn run_scored(
    s: &Scenario,
    cal: &Calibration,
    interrupt: Option<&Interrupt>,
) -> anyhow::Result<Summary> {
    let setup = Setup::from_parts(s.clone(), RigProfile::bundled(), cal.clone())
        .map_err(InputError::from)
        .with_context(|| format!("building run {}", s.name))?;
    let opts = session::SessionOptions {
        interrupt: interrupt.cloned(),
        ..Default::default()
    };
    let out = session::run_session(&setup, &opts).with_context(|| format!("running {}", s.name))?;
    Ok(out.summary)
}

/// Write a scenario file (TOML) into `dir` as `NAME.toml`, with the rig's calibration.
fn write_scenario(dir: &Path, s: &Scenario, calibration: Option<&str>) -> anyhow::Result<()> {
    let mut s = s.clone();
    s.diagnosis.calibration = calibration.map(PathBuf::from);
    let text = s.to_toml(None).map_err(anyhow::Error::msg)?;
    write_atomic(&dir.join(format!("{}.toml", s.name)), text.as_bytes())
}

/// Calibrate and run one rig; its files go to `dir`. `None` when `interrupt` stopped it
/// before all its runs ended.
pub fn run_rig(
    spec: &RigSpec,
    rig_plan: &RigPlan,
    dir: &Path,
    interrupt: Option<&Interrupt>,
) -> anyhow::Result<Option<RigResult>> {
    let leak_free_hours = rig_plan.leak_free_hours;
    let base = format!("rig{:03}", spec.index);
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let (cal_scenario, cal_source) = scenario_for(
        spec,
        &format!("{base}-calibration"),
        mix64(spec.seed ^ 0xca1),
        CALIBRATION_RUN_S,
        ControllerConfig::new(ControllerKind::Onoff, spec.setpoint_cm),
        vec![],
    )?;
    write_scenario(dir, &cal_scenario, None)?;
    let calibrated = Setup::control_only(cal_scenario.clone(), cal_source, RigProfile::bundled())
        .map_err(|e| anyhow::Error::from(InputError::from(e)))
        .and_then(|setup| crate::calibrate::calibrate_setup(&setup, &cal_scenario.name));
    let cal = match calibrated {
        Ok(r) => {
            write_atomic(
                &dir.join("calibration.toml"),
                r.calibration.to_toml().as_bytes(),
            )?;
            r.calibration
        }
        Err(e) => {
            // A refusal (bad input) is an answer; anything else is a failure of the bench.
            if e.chain().any(|c| c.is::<InputError>()) {
                return Ok(Some(RigResult {
                    spec: spec.clone(),
                    calibration: Err(format!("{e:#}")),
                    runs: vec![],
                }));
            }
            return Err(e);
        }
    };
    let stopped = || interrupt.is_some_and(Interrupt::is_set);
    if stopped() {
        return Ok(None);
    }
    let ctrl = tune_controller(spec.controller, &cal);
    let g = spec.plant.g_cm_s2;
    let area_for =
        |pct: f64| pct / 100.0 * spec.operating_inflow_cm3s / (2.0 * g * spec.setpoint_cm).sqrt();
    let mut plan: Vec<(RigRunKind, u64, f64)> = Vec::new();
    let total_s = (leak_free_hours * 3600.0).round();
    let part_s = 7200.0;
    let mut left = total_s;
    let mut i = 0u64;
    while left >= 1.0 {
        let d = left.min(part_s);
        plan.push((RigRunKind::LeakFree, i, d));
        left -= d;
        i += 1;
    }
    for (k, &pct) in rig_plan.leak_pcts.iter().enumerate() {
        for ramp in [false, true] {
            if ramp && !rig_plan.ramps {
                continue;
            }
            plan.push((
                RigRunKind::Leak { pct, ramp },
                100 + 2 * k as u64 + ramp as u64,
                0.0,
            ));
        }
    }
    if rig_plan.pump_then_leak {
        plan.push((RigRunKind::PumpThenLeak, 200, 0.0));
    }
    // The leak-free runs first: the first of them tells when the rig check's baseline is done
    // (the leaks open after it, or the rig check would rightly call them a mismatch).
    let (free, faulty): (Vec<_>, Vec<_>) =
        plan.into_iter().partition(|p| p.0 == RigRunKind::LeakFree);
    let run = |(kind, key, leak_free_s): (RigRunKind, u64, f64), onset_base: f64| {
        let seed = mix64(spec.seed ^ mix64(key + 1));
        let jitter = (mix64(seed ^ 0x0e5e7) >> 11) as f64 / (1u64 << 53) as f64 * 200.0;
        let onset = ((onset_base + jitter) * 10.0).round() / 10.0;
        let (faults, duration, leak_onset, area) = match kind {
            RigRunKind::LeakFree => (vec![], leak_free_s, None, 0.0),
            RigRunKind::Leak { pct, ramp } => {
                let a = area_for(pct);
                let mut f = FaultSpec::new(FaultKind::Leak, onset, a);
                if ramp {
                    f.ramp_s = RAMP_S;
                }
                (vec![f], onset + AFTER_ONSET_S, Some(onset), a)
            }
            RigRunKind::PumpThenLeak => {
                let a = area_for(PUMP_THEN_LEAK_PCT);
                let at = onset + PUMP_THEN_LEAK_AFTER_S;
                (
                    vec![
                        FaultSpec::new(FaultKind::Pump, onset, PUMP_FAULT_GAIN),
                        FaultSpec::new(FaultKind::Leak, at, a),
                    ],
                    at + AFTER_ONSET_S,
                    Some(at),
                    a,
                )
            }
        };
        let name = format!("{base}-{}-s{key}", kind.name());
        let (s, _) = scenario_for(spec, &name, seed, duration, ctrl.clone(), faults)?;
        write_scenario(dir, &s, Some("calibration.toml"))?;
        let summary = run_scored(&s, &cal, interrupt)?;
        Ok(RigRun {
            rig: spec.index,
            kind,
            name,
            seed,
            duration_s: duration,
            leak_onset_s: leak_onset,
            leak_area_cm2: area,
            summary,
        })
    };
    let mut runs = free
        .into_par_iter()
        .map(|p| run(p, 0.0))
        .collect::<anyhow::Result<Vec<_>>>()?;
    if stopped() || runs.iter().any(|r| r.summary.interrupted) {
        return Ok(None);
    }
    let ok_from = runs
        .iter()
        .filter_map(|r| r.summary.rig_check.ok_from_s)
        .fold(None, |m: Option<f64>, t| Some(m.map_or(t, |m| m.max(t))));
    let onset_base = match ok_from {
        Some(t) => (t + 120.0).max(600.0),
        None => (2.0 * cal.data.reached_setpoint_s + 400.0).max(600.0),
    };
    runs.extend(
        faulty
            .into_par_iter()
            .map(|p| run(p, onset_base))
            .collect::<anyhow::Result<Vec<_>>>()?,
    );
    if runs.iter().any(|r| r.summary.interrupted) {
        return Ok(None);
    }
    Ok(Some(RigResult {
        spec: spec.clone(),
        calibration: Ok(cal),
        runs,
    }))
}

/// What a random-rig campaign was planned from, beside its rigs' results: `--resume`
/// continues only a campaign of the same rigs and plan.
pub const RIG_PLAN_JSON: &str = "rig-campaign-plan.json";
/// A finished rig's result, in its directory (`OUT/rigNNN/result.json`).
pub const RIG_RESULT_JSON: &str = "result.json";
/// The campaign's tables and pages (removed when a fresh campaign starts in the directory).
const RIG_TABLES: [&str; 5] = [
    "rig-campaign.md",
    "rig-campaign.html",
    "rig-runs.csv",
    "rigs.csv",
    "rig-runs.jsonl",
];

/// The identity of a rig campaign: the rigs (count and seed), what each runs, the bench.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
struct RigPlanRecord {
    rigs: usize,
    campaign_seed: u64,
    plan_digest: String,
    tankbench_version: String,
}

impl RigPlanRecord {
    fn of(opts: &RigCampaignOptions) -> RigPlanRecord {
        RigPlanRecord {
            rigs: opts.rigs,
            campaign_seed: opts.campaign_seed,
            plan_digest: format!(
                "{:08x}",
                crc32fast::hash(format!("{:?}", opts.plan).as_bytes())
            ),
            tankbench_version: env!("CARGO_PKG_VERSION").to_string(),
        }
    }
}

/// A rig's result as stored: the plan and rig it belongs to (digests: a file of another
/// campaign or rig is never taken for this one), the calibration or its refusal, the runs.
#[derive(serde::Serialize, serde::Deserialize)]
struct StoredRig {
    plan: RigPlanRecord,
    spec_digest: String,
    calibration: Result<Calibration, String>,
    runs: Vec<RigRun>,
}

fn spec_digest(spec: &RigSpec) -> String {
    format!("{:08x}", crc32fast::hash(format!("{spec:?}").as_bytes()))
}

fn store_rig(dir: &Path, plan: &RigPlanRecord, r: &RigResult) -> anyhow::Result<()> {
    let stored = StoredRig {
        plan: plan.clone(),
        spec_digest: spec_digest(&r.spec),
        calibration: r.calibration.clone(),
        runs: r.runs.clone(),
    };
    let text = serde_json::to_vec(&stored).context("serialising a rig's result")?;
    write_atomic(&dir.join(RIG_RESULT_JSON), &text)
}

/// The stored result of `spec` in `dir`, if it is one of this plan's (a missing file is none;
/// one of another plan, rig or bench, or unreadable, is none with a warning: the rig runs again).
fn load_rig(dir: &Path, plan: &RigPlanRecord, spec: &RigSpec) -> Option<RigResult> {
    let path = dir.join(RIG_RESULT_JSON);
    let text = match std::fs::read(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return None,
        Err(e) => {
            tracing::warn!("{}: {e}: rig {} runs again", path.display(), spec.index);
            return None;
        }
    };
    match serde_json::from_slice::<StoredRig>(&text) {
        Ok(s) if s.plan == *plan && s.spec_digest == spec_digest(spec) => Some(RigResult {
            spec: spec.clone(),
            calibration: s.calibration,
            runs: s.runs,
        }),
        Ok(_) => {
            tracing::warn!(
                "{}: the result of another campaign or rig: rig {} runs again",
                path.display(),
                spec.index
            );
            None
        }
        Err(e) => {
            tracing::warn!("{}: {e}: rig {} runs again", path.display(), spec.index);
            None
        }
    }
}

/// Everything a rig campaign produced.
pub struct RigCampaignReport {
    pub rigs: Vec<RigResult>,
    pub markdown: String,
    pub wall_s: f64,
}

/// Run the campaign, write its files.
pub fn run_rig_campaign(opts: &RigCampaignOptions) -> anyhow::Result<RigCampaignReport> {
    if opts.rigs == 0 {
        return Err(InputError::Other("campaign: --rigs must be >= 1".into()).into());
    }
    let h = opts.plan.leak_free_hours;
    if !(h.is_finite() && (0.0..=1e4).contains(&h)) {
        return Err(InputError::Other(format!(
            "campaign: leak-free hours per rig must be in [0, 1e4], got {h}"
        ))
        .into());
    }
    if let Some(p) = opts
        .plan
        .leak_pcts
        .iter()
        .find(|p| !(p.is_finite() && **p > 0.0))
    {
        return Err(
            InputError::Other(format!("campaign: leak sizes must be > 0 %, got {p}")).into(),
        );
    }
    let out = crate::output::OutputDir::claim(&opts.out_dir, "--out")?;
    let plan = RigPlanRecord::of(opts);
    // What a fresh campaign removes first: none of the previous one's tables or rig results
    // survive it (a resumed one keeps them).
    let mut stale: Vec<String> = RIG_TABLES.iter().map(|s| s.to_string()).collect();
    stale.extend((0..opts.rigs).map(|i| format!("rig{i:03}/{RIG_RESULT_JSON}")));
    crate::campaign::open_plan(
        &out,
        RIG_PLAN_JSON,
        &plan,
        opts.resume,
        &stale.iter().map(String::as_str).collect::<Vec<_>>(),
        |p| {
            format!(
                "{} rigs, seed {:#x}, plan {}, tankbench {}",
                p.rigs, p.campaign_seed, p.plan_digest, p.tankbench_version
            )
        },
    )?;
    let interrupt = opts.interrupt.as_ref();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(opts.threads)
        .thread_name(|i| format!("rigs-{i}"))
        .build()
        .context("building the campaign thread pool")?;
    let bar = if opts.progress {
        let b = indicatif::ProgressBar::new(opts.rigs as u64);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{spinner} rig campaign [{bar:40}] {pos}/{len} rigs ({elapsed}, eta {eta})",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        b
    } else {
        indicatif::ProgressBar::hidden()
    };
    let t0 = Instant::now();
    let finished: Vec<Option<RigResult>> = pool.install(|| {
        (0..opts.rigs)
            .into_par_iter()
            .map(|i| {
                let spec = draw_rig(opts.campaign_seed, i);
                let dir = opts.out_dir.join(format!("rig{i:03}"));
                if opts.resume
                    && let Some(r) = load_rig(&dir, &plan, &spec)
                {
                    bar.inc(1);
                    return Ok(Some(r));
                }
                if interrupt.is_some_and(Interrupt::is_set) {
                    return Ok(None);
                }
                let r = run_rig(&spec, &opts.plan, &dir, interrupt)?;
                if let Some(r) = &r {
                    store_rig(&dir, &plan, r)?;
                    bar.inc(1);
                }
                Ok(r)
            })
            .collect::<anyhow::Result<Vec<_>>>()
    })?;
    bar.finish_and_clear();
    let done = finished.iter().flatten().count();
    if done < opts.rigs {
        return Err(CampaignInterrupted::new(
            interrupt,
            opts.out_dir
                .join("rigNNN")
                .join(RIG_RESULT_JSON)
                .display()
                .to_string(),
            "rigs",
            done,
            opts.rigs,
        )
        .into());
    }
    let rigs: Vec<RigResult> = finished.into_iter().flatten().collect();
    let wall_s = t0.elapsed().as_secs_f64();
    let markdown = markdown(opts, &rigs, wall_s, pool.current_num_threads());
    let mut jsonl = String::new();
    for r in rigs.iter().flat_map(|r| &r.runs) {
        jsonl.push_str(&serde_json::to_string(&r.summary).context("serialising a run summary")?);
        jsonl.push('\n');
    }
    write_atomic(
        &opts.out_dir.join("rig-runs.csv"),
        runs_csv(&rigs).as_bytes(),
    )?;
    write_atomic(&opts.out_dir.join("rigs.csv"), rigs_csv(&rigs).as_bytes())?;
    write_atomic(&opts.out_dir.join("rig-runs.jsonl"), jsonl.as_bytes())?;
    write_atomic(&opts.out_dir.join("rig-campaign.md"), markdown.as_bytes())?;
    let (page, _) = crate::report::rig_campaign::rig_campaign_page(&opts.out_dir)?;
    write_atomic(&opts.out_dir.join("rig-campaign.html"), page.as_bytes())?;
    Ok(RigCampaignReport {
        rigs,
        markdown,
        wall_s,
    })
}

// ---------------------------------------------------------------------------------------------
// Per-run figures.

/// The declared leak states: a rising edge into one of them is a leak alarm.
const LEAK_STATES: [&str; 2] = ["leak_detected", "leak_isolated_sized"];

impl RigRun {
    /// Delay from the leak's onset to leak_detected (or beyond), s.
    pub fn leak_detected_delay(&self) -> Option<f64> {
        let onset = self.leak_onset_s?;
        // `detections` count from the first fault's onset; the leak may come later (after a
        // pump fault), and a leak state entered before its onset detects nothing.
        self.summary
            .detections
            .iter()
            .filter(|d| LEAK_STATES.contains(&d.stage.as_str()) && d.t_s >= onset - 1e-9)
            .map(|d| d.t_s - onset)
            .min_by(f64::total_cmp)
    }

    /// Delay from the moment the leak reached the size the targets speak of, s: the onset for
    /// a step; for a ramp the moment it reached 5 % of the inflow (leaks of 5 % and more) or
    /// its full size (smaller leaks). Negative when detected before.
    pub fn delay_at_size(&self) -> Option<f64> {
        let onset = self.leak_onset_s?;
        let reached = match self.kind {
            RigRunKind::Leak { pct, ramp: true } => onset + RAMP_S * (5.0 / pct).min(1.0),
            _ => onset,
        };
        self.summary
            .detections
            .iter()
            .filter(|d| LEAK_STATES.contains(&d.stage.as_str()) && d.t_s >= onset - 1e-9)
            .map(|d| d.t_s - reached)
            .min_by(f64::total_cmp)
    }

    /// Leak alarms in a leak-free run (edges into leak_detected or leak_isolated_sized).
    pub fn false_leak_alarms(&self) -> usize {
        self.summary
            .false_alarms
            .iter()
            .filter(|f| LEAK_STATES.contains(&f.stage.as_str()))
            .count()
    }

    /// |estimated - true| / true leak area at the end.
    pub fn area_rel_error(&self) -> Option<f64> {
        (self.leak_area_cm2 > 0.0).then(|| {
            (self.summary.estimate.leak_area_cm2 - self.leak_area_cm2).abs() / self.leak_area_cm2
        })
    }

    /// The 95 % interval of the leak flow covers the true leak flow at the end.
    pub fn covers(&self) -> Option<bool> {
        (self.leak_area_cm2 > 0.0).then(|| {
            let e = &self.summary.estimate;
            (e.leak_flow_cm3s - e.true_leak_flow_cm3s).abs() <= e.leak_flow_ci95_cm3s
        })
    }

    /// The rig check raised any reason during the run.
    pub fn flagged(&self) -> bool {
        !self.summary.rig_check.events.is_empty()
    }

    fn isolated(&self, fault: &str) -> bool {
        self.summary
            .isolated_faults
            .iter()
            .any(|f| f.fault == fault)
    }
}

// ---------------------------------------------------------------------------------------------
// Markdown.

fn leak_runs<'a>(rigs: &'a [RigResult], pred: impl Fn(&RigRun) -> bool + 'a) -> Vec<&'a RigRun> {
    rigs.iter()
        .flat_map(|r| r.runs.iter())
        .filter(|r| matches!(r.kind, RigRunKind::Leak { .. }) && pred(r))
        .collect()
}

fn det_cell(runs: &[&RigRun]) -> String {
    det_cell_with(runs, RigRun::delay_at_size)
}

fn det_cell_with(runs: &[&RigRun], delay: fn(&RigRun) -> Option<f64>) -> String {
    let delays: Vec<f64> = runs.iter().filter_map(|r| delay(r)).collect();
    format!(
        "{} ; median {} / p95 {}",
        fmt_rate(delays.len(), runs.len()),
        median(&delays)
            .map(|d| format!("{d:.1} s"))
            .unwrap_or_else(|| "–".into()),
        percentile(&delays, 0.95)
            .map(|d| format!("{d:.1} s"))
            .unwrap_or_else(|| "–".into())
    )
}

fn area_cell(runs: &[&RigRun]) -> String {
    let e: Vec<f64> = runs.iter().filter_map(|r| r.area_rel_error()).collect();
    let k = e.iter().filter(|&&x| x <= 0.10).count();
    format!(
        "{} (p95 error {})",
        fmt_rate(k, e.len()),
        percentile(&e, 0.95)
            .map(|x| format!("{:.1} %", 100.0 * x))
            .unwrap_or_else(|| "–".into())
    )
}

fn cover_cell(runs: &[&RigRun]) -> String {
    let c: Vec<bool> = runs.iter().filter_map(|r| r.covers()).collect();
    fmt_rate(c.iter().filter(|&&x| x).count(), c.len())
}

/// A group of rigs in the tables.
type RigFilter = Box<dyn Fn(&RigSpec) -> bool>;

fn markdown(opts: &RigCampaignOptions, rigs: &[RigResult], wall_s: f64, threads: usize) -> String {
    let mut md = String::new();
    let r = &RIG_RANGES;
    let calibrated: Vec<&RigResult> = rigs.iter().filter(|r| r.calibration.is_ok()).collect();
    let refused: Vec<&RigResult> = rigs.iter().filter(|r| r.calibration.is_err()).collect();
    let all_runs: Vec<&RigRun> = rigs.iter().flat_map(|r| r.runs.iter()).collect();
    let simulated_h: f64 = all_runs.iter().map(|r| r.duration_s).sum::<f64>() / 3600.0
        + rigs.len() as f64 * CALIBRATION_RUN_S / 3600.0;
    let _ = writeln!(md, "# tankbench random-rig campaign\n\n## Settings\n");
    let _ = writeln!(
        md,
        "- {} rigs (campaign seed {:#x}): tank areas {}-{} cm², link and outlet coefficients {}-{} cm², heights {}-{} cm, \
         pump lags (1/a, 1/b) and delay {}-{} s, pump gain so that the leak-free operating point needs {}-{} % of the command \
         (single tank: {}-{} cm³/s per %; full flow ≤ {} cm³/s, the DBC's Qi range), level and flow noise {}-{}× the defaults \
         (log-uniform, independently), period one of {:?} ms, setpoint {}-{} % of tank 1's height, tank 2's steady level below \
         {} % of its height, every {}th group of four rigs single-tank, the controllers in turn (onoff, p, pi, pid).",
        opts.rigs,
        opts.campaign_seed,
        r.area_cm2.0,
        r.area_cm2.1,
        r.coeff_cm2.0,
        r.coeff_cm2.1,
        r.height_cm.0,
        r.height_cm.1,
        r.pump_time_s.0,
        r.pump_time_s.1,
        r.operating_command_pct.0,
        r.operating_command_pct.1,
        r.single_tank_pump_gain.0,
        r.single_tank_pump_gain.1,
        r.max_pump_flow_cm3s,
        r.noise_factor.0,
        r.noise_factor.1,
        r.periods_ms,
        100.0 * r.setpoint_frac.0,
        100.0 * r.setpoint_frac.1,
        100.0 * r.h2_max_frac,
        r.single_tank_every,
    );
    let _ = writeln!(
        md,
        "- Per rig: `bench calibrate` on its own leak-free on/off run ({CALIBRATION_RUN_S} s, its own seed); the controller \
         tuned from that calibration (SIMC); then {} leak-free hours, leaks of {:?} % of the operating inflow as steps and as \
         {RAMP_S} s ramps ({AFTER_ONSET_S} s from onset to the end), and a {PUMP_THEN_LEAK_PCT} % leak opening \
         {PUMP_THEN_LEAK_AFTER_S} s into a pump fault (gain {PUMP_FAULT_GAIN}).",
        opts.plan.leak_free_hours, opts.plan.leak_pcts
    );
    let _ = writeln!(
        md,
        "- {} runs, {simulated_h:.0} simulated hours (calibration runs included) in {wall_s:.0} s wall on {threads} threads.\n",
        all_runs.len()
    );
    md.push_str(
        "Definitions: leak_detected means an edge into leak_detected or leak_isolated_sized at or after the leak's onset; \
         delays from the moment the leak reached the size in question (steps: the onset; ramps: when the leak reached 5 % \
         of the inflow, or its full size for the 2 % ramps; negative when detected before), and in the per-size table also \
         from the onset. Area and the interval are the last DiagEstimate of the run against the true leak \
         (TruthLeak). A run is flagged when the rig check raised any reason during it.\n\n",
    );

    // Targets.
    let leak_free: Vec<&RigRun> = all_runs
        .iter()
        .copied()
        .filter(|r| r.kind == RigRunKind::LeakFree)
        .collect();
    let lf_hours: f64 = leak_free.iter().map(|r| r.duration_s).sum::<f64>() / 3600.0;
    let false_leak: usize = leak_free.iter().map(|r| r.false_leak_alarms()).sum();
    let false_silent: usize = leak_free
        .iter()
        .filter(|r| !r.flagged())
        .map(|r| r.false_leak_alarms())
        .sum();
    let false_other: usize = leak_free
        .iter()
        .map(|r| {
            r.summary
                .false_alarms
                .iter()
                .filter(|f| f.stage == "other_fault")
                .count()
        })
        .sum();
    let big = leak_runs(rigs, |r| r.kind.leak_pct().is_some_and(|p| p >= 5.0));
    let small = leak_runs(rigs, |r| r.kind.leak_pct().is_some_and(|p| p < 5.0));
    let big_det: Vec<f64> = big.iter().filter_map(|r| r.delay_at_size()).collect();
    let big_missed_silent = big
        .iter()
        .filter(|r| r.leak_detected_delay().is_none() && !r.flagged())
        .count();
    md.push_str("## Targets\n\n| figure | target | measured |\n|---|---|---|\n");
    let _ = writeln!(
        md,
        "| false leak alarms (leak_detected or worse) per leak-free rig-hour | 0 in ≥ 200 rig-hours | {} {false_leak} in {lf_hours:.0} rig-hours ({:.4} per rig-hour; {false_silent} of them without a rig-check flag); other_fault: {false_other} |",
        if false_leak == 0 && lf_hours >= 200.0 {
            "PASS"
        } else {
            "**MISS**"
        },
        false_leak as f64 / lf_hours.max(1e-9)
    );
    let big_rate = pct_of(big_det.len(), big.len()).unwrap_or(0.0);
    let big_p95 = percentile(&big_det, 0.95).unwrap_or(f64::INFINITY);
    let _ = writeln!(
        md,
        "| leaks ≥ 5 % reaching leak_detected | ≥ 98 %, p95 delay ≤ 60 s | {} {} ({big_missed_silent} missed without a rig-check flag) |",
        if big_rate >= 98.0 && big_p95 <= 60.0 {
            "PASS"
        } else {
            "**MISS**"
        },
        det_cell(&big)
    );
    let _ = writeln!(
        md,
        "| 2 % leaks reaching leak_detected | reported | {} |",
        det_cell(&small)
    );
    let e: Vec<f64> = big.iter().filter_map(|r| r.area_rel_error()).collect();
    let within = pct_of(e.iter().filter(|&&x| x <= 0.1).count(), e.len()).unwrap_or(0.0);
    let _ = writeln!(
        md,
        "| leak area within 10 % (leaks ≥ 5 %) | ≥ 95 % | {} {} |",
        if within >= 95.0 { "PASS" } else { "**MISS**" },
        area_cell(&big)
    );
    let all_leaks = leak_runs(rigs, |_| true);
    let c: Vec<bool> = all_leaks.iter().filter_map(|r| r.covers()).collect();
    let cov = pct_of(c.iter().filter(|&&x| x).count(), c.len()).unwrap_or(0.0);
    let _ = writeln!(
        md,
        "| 95 % interval covering the true leak flow (all leaks) | 90-98 % | {} {} (leaks ≥ 5 %: {}) |",
        if (90.0..=98.0).contains(&cov) {
            "PASS"
        } else {
            "**MISS**"
        },
        cover_cell(&all_leaks),
        cover_cell(&big)
    );
    let flagged_rigs = calibrated
        .iter()
        .filter(|r| r.runs.iter().any(|x| x.flagged()))
        .count();
    let _ = writeln!(
        md,
        "| rigs refused by calibrate or flagged by the rig check | each listed with its reason | {} refused, {flagged_rigs} flagged of {} (listed below) |",
        refused.len(),
        rigs.len()
    );
    let ptl: Vec<&RigRun> = all_runs
        .iter()
        .copied()
        .filter(|r| r.kind == RigRunKind::PumpThenLeak)
        .collect();
    let ptl_leak: Vec<f64> = ptl.iter().filter_map(|r| r.leak_detected_delay()).collect();
    let ptl_pump = ptl.iter().filter(|r| r.isolated("pump")).count();
    let ptl_both = ptl
        .iter()
        .filter(|r| r.isolated("pump") && r.isolated("tank_leak"))
        .count();
    let _ = writeln!(
        md,
        "| a {PUMP_THEN_LEAK_PCT} % leak during a pump fault | detected and reported | leak detected {}, p95 delay {}; pump isolated {}; both isolated {} |\n",
        fmt_rate(ptl_leak.len(), ptl.len()),
        percentile(&ptl_leak, 0.95)
            .map(|d| format!("{d:.1} s"))
            .unwrap_or_else(|| "–".into()),
        fmt_rate(ptl_pump, ptl.len()),
        fmt_rate(ptl_both, ptl.len())
    );

    // Per size and shape.
    md.push_str("## Leaks by size and shape\n\n| leak | runs | reached leak_detected; delay at size | delay from onset | area within 10 % | 95 % interval covers |\n|---|---|---|---|---|---|\n");
    for &pct in &opts.plan.leak_pcts {
        for ramp in [false, true] {
            if ramp && !opts.plan.ramps {
                continue;
            }
            let runs = leak_runs(rigs, |r| r.kind == RigRunKind::Leak { pct, ramp });
            let _ = writeln!(
                md,
                "| {pct} % {} | {} | {} | {} | {} | {} |",
                if ramp { "ramp" } else { "step" },
                runs.len(),
                det_cell(&runs),
                det_cell_with(&runs, RigRun::leak_detected_delay),
                area_cell(&runs),
                cover_cell(&runs)
            );
        }
    }
    md.push('\n');

    // Per controller, configuration, period.
    md.push_str("## Leaks ≥ 5 % by controller, configuration and period\n\n| group | rigs | reached leak_detected; delay | area within 10 % | 95 % interval covers | false leak alarms / leak-free h |\n|---|---|---|---|---|---|\n");
    let groups: Vec<(String, RigFilter)> = {
        let mut g: Vec<(String, RigFilter)> = Vec::new();
        for k in ControllerKind::ALL {
            g.push((
                format!("controller {}", k.as_str()),
                Box::new(move |s: &RigSpec| s.controller == k),
            ));
        }
        g.push(("two-tank".into(), Box::new(|s: &RigSpec| !s.single_tank())));
        g.push((
            "single-tank".into(),
            Box::new(|s: &RigSpec| s.single_tank()),
        ));
        for p in RIG_RANGES.periods_ms {
            g.push((
                format!("period {p} ms"),
                Box::new(move |s: &RigSpec| s.sensors.period_ms == p),
            ));
        }
        g
    };
    for (name, f) in &groups {
        let members: Vec<&RigResult> = rigs.iter().filter(|r| f(&r.spec)).collect();
        let big: Vec<&RigRun> = members
            .iter()
            .flat_map(|r| r.runs.iter())
            .filter(|r| {
                matches!(r.kind, RigRunKind::Leak { .. })
                    && r.kind.leak_pct().is_some_and(|p| p >= 5.0)
            })
            .collect();
        let lf: Vec<&RigRun> = members
            .iter()
            .flat_map(|r| r.runs.iter())
            .filter(|r| r.kind == RigRunKind::LeakFree)
            .collect();
        let h: f64 = lf.iter().map(|r| r.duration_s).sum::<f64>() / 3600.0;
        let fa: usize = lf.iter().map(|r| r.false_leak_alarms()).sum();
        let _ = writeln!(
            md,
            "| {name} | {} ({} refused) | {} | {} | {} | {fa} / {h:.0} |",
            members.len(),
            members.iter().filter(|r| r.calibration.is_err()).count(),
            det_cell(&big),
            area_cell(&big),
            cover_cell(&big)
        );
    }
    md.push('\n');

    // The calibration's own intervals.
    let z: Vec<f64> = calibrated
        .iter()
        .filter(|r| !r.spec.single_tank())
        .filter_map(|r| {
            let c = r.calibration.as_ref().ok()?;
            (c.uncertainty.c_db_cm2 > 0.0)
                .then(|| (c.rig.c_db_cm2 - r.spec.plant.c_db_cm2) / c.uncertainty.c_db_cm2)
        })
        .collect();
    let zo: Vec<f64> = calibrated
        .iter()
        .filter(|r| !r.spec.single_tank())
        .filter_map(|r| {
            let c = r.calibration.as_ref().ok()?;
            (c.uncertainty.c_do_cm2 > 0.0)
                .then(|| (c.rig.c_do_cm2 - r.spec.plant.c_do_cm2) / c.uncertainty.c_do_cm2)
        })
        .collect();
    let zn: Vec<f64> = calibrated
        .iter()
        .filter_map(|r| {
            let c = r.calibration.as_ref().ok()?;
            (c.uncertainty.level_sigma_cm > 0.0).then(|| {
                (c.noise.level_sigma_cm
                    - effective_noise(
                        r.spec.sensors.level_noise_cm,
                        r.spec.sensors.level_resolution_cm,
                    ))
                    / c.uncertainty.level_sigma_cm
            })
        })
        .collect();
    let zf: Vec<f64> = calibrated
        .iter()
        .filter_map(|r| {
            let c = r.calibration.as_ref().ok()?;
            (c.uncertainty.flow_sigma_cm3s > 0.0).then(|| {
                (c.noise.flow_sigma_cm3s
                    - effective_noise(
                        r.spec.sensors.flow_noise_cm3s,
                        r.spec.sensors.flow_resolution_cm3s,
                    ))
                    / c.uncertainty.flow_sigma_cm3s
            })
        })
        .collect();
    let cover95 = |v: &[f64]| fmt_rate(v.iter().filter(|z| z.abs() <= 1.96).count(), v.len());
    md.push_str("## The calibration's own intervals (estimate ± 1.96 SE against the true rig)\n\nThe true noise is the sensor's after quantisation, sqrt(σ² + q²/12).\n\n| quantity | covered |\n|---|---|\n");
    let _ = writeln!(md, "| C_db | {} |", cover95(&z));
    let _ = writeln!(md, "| C_do | {} |", cover95(&zo));
    let _ = writeln!(md, "| level noise | {} |", cover95(&zn));
    let _ = writeln!(md, "| flow noise | {} |\n", cover95(&zf));

    // Refused and flagged rigs.
    md.push_str("## Rigs refused by calibrate\n\n");
    if refused.is_empty() {
        md.push_str("None.\n\n");
    } else {
        md.push_str("| rig | config | period | A1 / A2 cm² | C_db / C_do cm² | noise × | reason |\n|---|---|---|---|---|---|---|\n");
        for r in &refused {
            let s = &r.spec;
            let _ = writeln!(
                md,
                "| {} | {} | {} ms | {:.0} / {:.0} | {:.3} / {:.3} | {:.1} / {:.1} | {} |",
                s.index,
                if s.single_tank() { "single" } else { "two" },
                s.sensors.period_ms,
                s.plant.area1_cm2,
                s.plant.area2_cm2,
                s.plant.c_db_cm2,
                s.plant.c_do_cm2,
                s.sensors.level_noise_cm / 0.05,
                s.sensors.flow_noise_cm3s / 0.3,
                r.calibration
                    .as_ref()
                    .err()
                    .map(|e| e.replace('|', "/"))
                    .unwrap_or_default()
            );
        }
        md.push('\n');
    }
    md.push_str("## Rigs flagged by the rig check\n\n");
    let mut any = false;
    for r in &calibrated {
        let mut reasons: Vec<(String, usize)> = Vec::new();
        for run in &r.runs {
            for e in &run.summary.rig_check.events {
                match reasons.iter_mut().find(|(n, _)| *n == e.reason) {
                    Some(x) => x.1 += 1,
                    None => reasons.push((e.reason.clone(), 1)),
                }
            }
        }
        if reasons.is_empty() {
            continue;
        }
        if !any {
            md.push_str("| rig | controller | config | period | flagged runs | reasons (runs) |\n|---|---|---|---|---|---|\n");
            any = true;
        }
        let s = &r.spec;
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} ms | {}/{} | {} |",
            s.index,
            s.controller.as_str(),
            if s.single_tank() { "single" } else { "two" },
            s.sensors.period_ms,
            r.runs.iter().filter(|x| x.flagged()).count(),
            r.runs.len(),
            reasons
                .iter()
                .map(|(n, k)| format!("{n} ({k})"))
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    if !any {
        md.push_str("None.\n");
    }
    md
}

/// The noise a quantised sensor shows: sqrt(sigma^2 + q^2 / 12).
fn effective_noise(sigma: f64, resolution: f64) -> f64 {
    (sigma * sigma + resolution * resolution / 12.0).sqrt()
}

// ---------------------------------------------------------------------------------------------
// CSV.

fn csv_row(out: &mut String, fields: &[String]) {
    for (i, f) in fields.iter().enumerate() {
        if i > 0 {
            out.push(',');
        }
        csv_field(out, f);
    }
    out.push('\n');
}

fn opt(v: Option<f64>) -> String {
    v.map(|x| x.to_string()).unwrap_or_default()
}

fn runs_csv(rigs: &[RigResult]) -> String {
    let mut out = String::new();
    csv_row(
        &mut out,
        &[
            "run",
            "rig",
            "kind",
            "leak_pct",
            "seed",
            "duration_s",
            "leak_onset_s",
            "delay_leak_detected_s",
            "false_leak_alarms",
            "false_alarms_all",
            "est_state",
            "est_isolated",
            "isolated_faults",
            "est_degree",
            "est_area_cm2",
            "true_area_cm2",
            "area_rel_error",
            "est_flow_cm3s",
            "est_flow_ci95_cm3s",
            "true_flow_end_cm3s",
            "covers",
            "rig_check_state",
            "rig_check_reasons_seen",
        ]
        .map(String::from),
    );
    for r in rigs.iter().flat_map(|r| &r.runs) {
        let s = &r.summary;
        let e = &s.estimate;
        let mut seen: Vec<&str> = s
            .rig_check
            .events
            .iter()
            .map(|e| e.reason.as_str())
            .collect();
        seen.dedup();
        csv_row(
            &mut out,
            &[
                r.name.clone(),
                r.rig.to_string(),
                r.kind.name(),
                opt(r.kind.leak_pct()),
                r.seed.to_string(),
                r.duration_s.to_string(),
                opt(r.leak_onset_s),
                opt(r.leak_detected_delay()),
                r.false_leak_alarms().to_string(),
                s.false_alarms.len().to_string(),
                e.state.clone(),
                e.isolated_fault.clone(),
                s.isolated_faults
                    .iter()
                    .map(|f| f.fault.as_str())
                    .collect::<Vec<_>>()
                    .join(" "),
                e.degree.clone(),
                e.leak_area_cm2.to_string(),
                r.leak_area_cm2.to_string(),
                opt(r.area_rel_error()),
                e.leak_flow_cm3s.to_string(),
                e.leak_flow_ci95_cm3s.to_string(),
                e.true_leak_flow_cm3s.to_string(),
                r.covers().map(|c| c.to_string()).unwrap_or_default(),
                s.rig_check.state.clone(),
                seen.join(" "),
            ],
        );
    }
    out
}

fn rigs_csv(rigs: &[RigResult]) -> String {
    let mut out = String::new();
    csv_row(
        &mut out,
        &[
            "rig",
            "config",
            "controller",
            "period_ms",
            "setpoint_cm",
            "area1_cm2",
            "area2_cm2",
            "height1_cm",
            "height2_cm",
            "c_db_cm2",
            "c_do_cm2",
            "pump_gain",
            "pump_lag_a_s",
            "pump_lag_b_s",
            "pump_delay_s",
            "level_noise_cm",
            "flow_noise_cm3s",
            "operating_inflow_cm3s",
            "calibration",
            "cal_c_db_cm2",
            "cal_c_db_se",
            "cal_c_do_cm2",
            "cal_c_do_se",
            "cal_level_sigma_cm",
            "cal_flow_sigma_cm3s",
            "cal_extra_outflow_cm3s",
            "cal_extra_outflow_se",
        ]
        .map(String::from),
    );
    for r in rigs {
        let s = &r.spec;
        let p = &s.plant;
        let mut row = vec![
            s.index.to_string(),
            if s.single_tank() {
                "single-tank"
            } else {
                "two-tank"
            }
            .into(),
            s.controller.as_str().into(),
            s.sensors.period_ms.to_string(),
            s.setpoint_cm.to_string(),
            p.area1_cm2.to_string(),
            p.area2_cm2.to_string(),
            p.height1_cm.to_string(),
            p.height2_cm.to_string(),
            p.c_db_cm2.to_string(),
            p.c_do_cm2.to_string(),
            p.pump_gain_cm3s_per_pct.to_string(),
            (1.0 / p.pump_a_per_s).to_string(),
            (1.0 / p.pump_b_per_s).to_string(),
            p.pump_delay_s.to_string(),
            s.sensors.level_noise_cm.to_string(),
            s.sensors.flow_noise_cm3s.to_string(),
            s.operating_inflow_cm3s.to_string(),
        ];
        match &r.calibration {
            Ok(c) => row.extend([
                "ok".into(),
                c.rig.c_db_cm2.to_string(),
                c.uncertainty.c_db_cm2.to_string(),
                c.rig.c_do_cm2.to_string(),
                c.uncertainty.c_do_cm2.to_string(),
                c.noise.level_sigma_cm.to_string(),
                c.noise.flow_sigma_cm3s.to_string(),
                c.fit.extra_outflow_cm3s.to_string(),
                c.fit.extra_outflow_se_cm3s.to_string(),
            ]),
            Err(e) => {
                row.push(format!("refused: {e}"));
                row.extend(std::iter::repeat_n(String::new(), 8));
            }
        }
        csv_row(&mut out, &row);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use plant_emulator::model::Plant;

    #[test]
    fn rigs_are_drawn_inside_the_documented_ranges_and_are_feasible() {
        let r = &RIG_RANGES;
        let inside = |v: f64, (lo, hi): (f64, f64)| v >= lo - 1e-9 && v <= hi + 1e-9;
        let mut configs = [0usize; 2];
        let mut kinds = [0usize; 4];
        let mut periods = std::collections::BTreeSet::new();
        for i in 0..64 {
            let s = draw_rig(RIG_CAMPAIGN_SEED, i);
            assert_eq!(s, draw_rig(RIG_CAMPAIGN_SEED, i), "deterministic");
            let p = &s.plant;
            assert!(inside(p.area1_cm2, r.area_cm2) && inside(p.area2_cm2, r.area_cm2));
            assert!(inside(p.c_db_cm2, r.coeff_cm2) && inside(p.c_do_cm2, r.coeff_cm2));
            assert!(inside(p.height1_cm, r.height_cm) && inside(p.height2_cm, r.height_cm));
            for t in [1.0 / p.pump_a_per_s, 1.0 / p.pump_b_per_s, p.pump_delay_s] {
                assert!(inside(t, r.pump_time_s), "{t}");
            }
            assert!(p.pump_gain_cm3s_per_pct * 100.0 <= r.max_pump_flow_cm3s + 1e-9);
            let f = s.sensors.level_noise_cm / 0.05;
            assert!(inside(f, r.noise_factor));
            let sp = s.setpoint_cm / p.height1_cm;
            assert!(sp > 0.24 && sp < 0.76, "{sp}");
            p.validate().unwrap();
            s.sensors.validate().unwrap();
            if !s.single_tank() {
                let op = Plant::steady_state(p, s.setpoint_cm).expect("a steady state exists");
                assert!(op.h2_cm <= r.h2_max_frac * p.height2_cm);
                assert!((op.qi_cm3s - s.operating_inflow_cm3s).abs() < 1e-9);
                let u0 = op.u_pct;
                assert!(inside(u0, r.operating_command_pct), "{u0}");
            }
            configs[s.single_tank() as usize] += 1;
            kinds[i % 4] += 1;
            periods.insert(s.sensors.period_ms);
        }
        assert_eq!(configs, [48, 16]);
        assert_eq!(kinds, [16; 4]);
        assert_eq!(periods.len(), 3);
    }

    #[test]
    fn the_default_rig_tuned_from_its_calibration_gets_gains_near_the_hand_tuned_ones() {
        let cal = Calibration::bundled();
        let pi = tune_controller(ControllerKind::Pi, &cal);
        let kp = pi.kp.unwrap();
        // The hand-tuned defaults: P 15 %/cm, PI 10 %/cm (SIMC with tau_c = 5 s).
        assert!(kp > 5.0 && kp < 20.0, "{kp}");
        assert!(pi.ki.unwrap() > 0.0);
        let on = tune_controller(ControllerKind::Onoff, &cal);
        assert_eq!(
            on,
            ControllerConfig::new(ControllerKind::Onoff, cal.setpoint_cm)
        );
    }

    fn small_campaign(
        dir: &Path,
        resume: bool,
        interrupt: Option<Interrupt>,
    ) -> RigCampaignOptions {
        RigCampaignOptions {
            out_dir: dir.to_path_buf(),
            rigs: 2,
            plan: RigPlan {
                leak_free_hours: 0.1,
                leak_pcts: vec![10.0],
                ramps: false,
                pump_then_leak: false,
            },
            threads: 1,
            campaign_seed: RIG_TUNING_SEED,
            progress: false,
            resume,
            interrupt,
        }
    }

    fn rig_tmpdir(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!(
            "tankbench-rig-campaign-test-{tag}-{}",
            std::process::id()
        ));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    /// A signal in the middle of a rig campaign keeps the rigs that finished (their
    /// result.json) and writes no tables; `--resume` runs only the others, and the resumed
    /// campaign's rigs and tables equal an uninterrupted campaign's.
    #[test]
    fn an_interrupted_rig_campaign_resumes_with_only_the_unfinished_rigs_and_equal_tables() {
        use std::os::unix::fs::MetadataExt;
        let (whole_dir, dir) = (rig_tmpdir("whole"), rig_tmpdir("resumed"));
        let whole = run_rig_campaign(&small_campaign(&whole_dir, false, None)).expect("whole");

        // One worker: rig 0 runs first; the signal arrives once its result is on disk.
        let interrupt = Interrupt::new();
        let first = dir.join("rig000").join(RIG_RESULT_JSON);
        let ended = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let watcher = {
            let (i, first, ended) = (interrupt.clone(), first.clone(), ended.clone());
            std::thread::spawn(move || {
                while !first.exists() && !ended.load(std::sync::atomic::Ordering::SeqCst) {
                    std::thread::sleep(std::time::Duration::from_millis(2));
                }
                i.trigger(2);
            })
        };
        let r = run_rig_campaign(&small_campaign(&dir, false, Some(interrupt)));
        ended.store(true, std::sync::atomic::Ordering::SeqCst);
        watcher.join().unwrap();
        let e = r.err().expect("the signal stops the campaign");
        let stopped = e
            .downcast_ref::<CampaignInterrupted>()
            .unwrap_or_else(|| panic!("{e:#}"));
        assert_eq!(
            (stopped.done, stopped.total, stopped.exit_code),
            (1, 2, 130)
        );
        assert!(e.to_string().contains("--resume"), "{e}");
        assert!(first.exists());
        assert!(!dir.join("rig001").join(RIG_RESULT_JSON).exists());
        for f in RIG_TABLES {
            assert!(
                !dir.join(f).exists(),
                "{f} written by an interrupted campaign"
            );
        }
        let kept = std::fs::metadata(&first).unwrap().ino();

        let resumed = run_rig_campaign(&small_campaign(&dir, true, None)).expect("resumed");
        assert_eq!(
            std::fs::metadata(&first).unwrap().ino(),
            kept,
            "rig 0 ran again"
        );
        assert_eq!(resumed.rigs, whole.rigs);
        for f in ["rig-runs.csv", "rigs.csv", "rig-runs.jsonl"] {
            assert_eq!(
                std::fs::read(dir.join(f)).unwrap(),
                std::fs::read(whole_dir.join(f)).unwrap(),
                "{f}"
            );
        }
        let tables = |m: &str| -> String {
            m.lines()
                .filter(|l| !l.contains("wall"))
                .collect::<Vec<_>>()
                .join("\n")
        };
        assert_eq!(tables(&resumed.markdown), tables(&whole.markdown));

        // A fresh campaign in the directory drops the previous results: nothing is kept.
        let e = run_rig_campaign(&small_campaign(&dir, false, Some(stopped_flag())))
            .err()
            .expect("stopped at once");
        assert_eq!(e.downcast_ref::<CampaignInterrupted>().unwrap().done, 0);
        assert!(!first.exists());
        assert!(!dir.join("rig-campaign.md").exists());
        let _ = std::fs::remove_dir_all(&whole_dir);
        let _ = std::fs::remove_dir_all(&dir);
    }

    fn stopped_flag() -> Interrupt {
        let i = Interrupt::new();
        i.trigger(15);
        i
    }

    /// `--resume` of a directory without a rig campaign, or of one started with other options,
    /// is refused with a message naming the plan file or the options; nothing runs.
    #[test]
    fn resume_refuses_a_directory_without_a_rig_campaign_or_of_other_options() {
        let dir = rig_tmpdir("refused");
        let e = run_rig_campaign(&small_campaign(&dir, true, None))
            .err()
            .expect("nothing to resume");
        assert!(e.to_string().contains(RIG_PLAN_JSON), "{e}");
        assert!(e.chain().any(|c| c.is::<InputError>()), "{e:#}");
        // Started (and stopped at once: the plan is on disk, no rig ran).
        let e = run_rig_campaign(&small_campaign(&dir, false, Some(stopped_flag())))
            .err()
            .unwrap();
        assert_eq!(
            e.downcast_ref::<CampaignInterrupted>().unwrap().exit_code,
            143
        );
        let mut other = small_campaign(&dir, true, None);
        other.rigs = 3;
        let e = run_rig_campaign(&other).err().expect("other options");
        assert!(e.to_string().contains("other runs"), "{e}");
        assert!(e.chain().any(|c| c.is::<InputError>()), "{e:#}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
