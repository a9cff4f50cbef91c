//! `bench campaign`: a Monte-Carlo sweep of leak sizes x controllers x seeds, leak-free hours
//! and the other fault kinds, run lockstep (no MCAP recording: the only sink is the
//! [`Scorer`](crate::score::Scorer)) in parallel on a local rayon pool.
//!
//! ## The runs (default [`CampaignPlan`])
//! - **Leak runs**: the four controllers (setpoint 30 cm) x leak sizes given as the leak flow
//!   at the setpoint in % of the nominal inflow Q0 (the leak-free pump flow that holds the
//!   setpoint on the true plant, eqs. (3)-(4) at steady state): 2.5, 3.5, 10, 22, 45 %. The
//!   degree bins are `none < 1 <= small < 5 <= medium < 15 <= large < 30 <= very_large`; the
//!   sizes sit inside the bins (two small ones, one per other bin) and at least 1.5 points
//!   (10 % relative) away from every bound, so that a degree error is the diagnosis' and not a
//!   rounding of the truth. The orifice is `C_dl = pct/100 * Q0 / sqrt(2 g H1)` at
//!   H1 = setpoint (eq. (2)). 1500 s, onset at 600 s + a seed-dependent jitter in [0, 200) s,
//!   abrupt.
//! - **Leak-free runs**: per controller, `leak_free_hours` in runs of 2 h (the last one
//!   shorter if the hours do not divide).
//! - **Other faults**, per controller x seeds: pump gain 0.85, level_gain 1.10, level_bias
//!   -1.0 cm, flow_bias +2.5 cm^3/s, onset and duration as for the leaks.
//!
//! Every run's seed is `mix(key ^ mix(campaign_seed))` with `mix` the splitmix64 finaliser (a
//! bijection on u64) and `key` packing (kind, controller, size, index): distinct runs have
//! distinct seeds, and the same options give the same runs and the same table.
//!
//! ## Outputs
//! `OUT/campaign.md` (settings, targets, one table per metric family, confusion table),
//! `OUT/campaign.csv` (one row per run), `OUT/runs.jsonl` (each run's full summary) and
//! `OUT/campaign.html` (the figures, from the csv and jsonl: [`crate::report::campaign`]),
//! each written atomically (temp file + rename).
//!
//! Nothing finished is lost: each run's summary is appended to `runs.jsonl` the moment the run
//! ends (one whole line per write), beside `campaign-plan.json` (a digest of the runs and the
//! calibration). A campaign stopped by SIGINT/SIGTERM (or killed) keeps them, and
//! `bench campaign --resume` with the same options runs only the others; when all are done
//! the tables are written and `runs.jsonl` is rewritten in plan order. A campaign started
//! without `--resume` first removes the previous campaign's files from the directory, and
//! the directory is locked against a second bench.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use diag_node::control::{ControllerConfig, ControllerKind};
use diag_node::diagnosis::Calibration;
use plant_emulator::faults::{FaultKind, FaultSpec};
use plant_emulator::model::{Plant, PlantParams};
use rayon::prelude::*;
use tankbench_rig::{RigProfile, Scenario, Setup};

use crate::interrupt::Interrupt;
use crate::score::Summary;
use crate::session::{self, InputError};

/// Campaign settings.
#[derive(Clone, Debug)]
pub struct CampaignOptions {
    /// Output directory (created if missing).
    pub out_dir: PathBuf,
    /// Seeds per (controller, leak size) cell and per (controller, other fault) cell.
    pub seeds: u64,
    /// Leak-free simulated hours per controller.
    pub leak_free_hours: f64,
    /// Threads (0 = all cores).
    pub threads: usize,
    /// Calibration file (default: the bundled one).
    pub calibration: Option<PathBuf>,
    /// Continue the campaign in `out_dir`: the runs already in its `runs.jsonl` are kept,
    /// the others run (the options must plan the same runs).
    pub resume: bool,
    /// Stop starting runs when this is set; the runs in flight stop at their next simulated
    /// minute and are not kept.
    pub interrupt: Option<Interrupt>,
}

/// Most seeds per cell: 36,000 runs of the default plan (about 10 h on 2 cores). The
/// campaign keeps every run's summary for its tables, so this also bounds its memory.
pub const MAX_SEEDS: u64 = 1000;

/// Most leak-free hours per controller (5,000 runs of 2 h each).
pub const MAX_LEAK_FREE_HOURS: f64 = 1e4;

/// Most worker threads (`--threads`).
pub const MAX_THREADS: usize = 256;

/// Default leak sizes: leak flow at the setpoint, % of the nominal inflow Q0 (see the module
/// docs for why these values).
pub const DEFAULT_LEAK_PCTS: [f64; 5] = [2.5, 3.5, 10.0, 22.0, 45.0];

/// Default other faults: (kind, magnitude in the unit of the kind's field).
pub const DEFAULT_OTHER_FAULTS: [(FaultKind, f64); 4] = [
    (FaultKind::Pump, 0.85),
    (FaultKind::LevelGain, 1.10),
    (FaultKind::LevelBias, -1.0),
    (FaultKind::FlowBias, 2.5),
];

/// Stage flags and diagnosis states scored per run, in table order. The last one
/// (`other_fault`) is not a leak stage and is left out of "any".
pub const STAGE_ROWS: [&str; 10] = [
    "limit",
    "slope",
    "kalman_lrt",
    "cusum",
    "rls",
    "ekf",
    "possible_leak",
    "leak_detected",
    "leak_isolated_sized",
    "other_fault",
];

/// The states that declare a fault (they latch in the fusion): a rising edge into one of them
/// in a leak-free run is a false alarm of the system.
pub const DECLARED_STATES: [&str; 3] = ["leak_detected", "leak_isolated_sized", "other_fault"];

/// What the campaign runs, beyond the CLI options. [`CampaignPlan::default`] is the campaign
/// of the task; tests use smaller plans.
#[derive(Clone, Debug)]
pub struct CampaignPlan {
    /// Controllers, in table column order.
    pub controllers: Vec<ControllerKind>,
    /// Level setpoint, cm.
    pub setpoint_cm: f64,
    /// Leak sizes: leak flow at the setpoint in % of Q0.
    pub leak_pcts: Vec<f64>,
    /// Other faults: (kind, magnitude).
    pub other_faults: Vec<(FaultKind, f64)>,
    /// Duration of a fault run, s.
    pub fault_run_s: f64,
    /// Earliest onset, s.
    pub onset_base_s: f64,
    /// Onset jitter range [0, onset_jitter_s), s, drawn from the run's seed.
    pub onset_jitter_s: f64,
    /// Length of a leak-free run, s (the leak-free hours are split into runs of this length).
    pub leak_free_run_s: f64,
    /// Seed all run seeds derive from.
    pub campaign_seed: u64,
    /// Show a progress bar on stderr (hidden anyway when stderr is not a terminal).
    pub progress: bool,
}

impl Default for CampaignPlan {
    fn default() -> Self {
        CampaignPlan {
            controllers: ControllerKind::ALL.to_vec(),
            setpoint_cm: 30.0,
            leak_pcts: DEFAULT_LEAK_PCTS.to_vec(),
            other_faults: DEFAULT_OTHER_FAULTS.to_vec(),
            fault_run_s: 1500.0,
            onset_base_s: 600.0,
            onset_jitter_s: 200.0,
            leak_free_run_s: 7200.0,
            campaign_seed: 0x7a6b_be9c_2026,
            progress: true,
        }
    }
}

/// What a run injects.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RunKind {
    /// No fault.
    LeakFree,
    /// One abrupt fault of this kind.
    Fault(FaultKind),
}

impl RunKind {
    /// `leak_free`, or the fault kind's name (`leak`, `pump`, ...).
    pub fn name(self) -> &'static str {
        match self {
            RunKind::LeakFree => "leak_free",
            RunKind::Fault(k) => k.name(),
        }
    }

    fn code(self) -> u64 {
        match self {
            RunKind::LeakFree => 0,
            RunKind::Fault(k) => k.dbc_code() as u64,
        }
    }

    /// The right final `isolated_fault` label for this kind.
    pub fn expected_isolation(self) -> &'static str {
        match self {
            RunKind::LeakFree => "none",
            RunKind::Fault(FaultKind::Leak) => "tank_leak",
            RunKind::Fault(FaultKind::Pump) => "pump",
            RunKind::Fault(FaultKind::LevelGain | FaultKind::LevelBias) => "level_sensor",
            RunKind::Fault(FaultKind::FlowBias) => "flow_sensor",
        }
    }
}

/// One run of the campaign.
#[derive(Clone, Debug, PartialEq)]
pub struct RunSpec {
    /// Scenario name, unique in the campaign (also `scenario` in its summary).
    pub name: String,
    /// Controller.
    pub controller: ControllerKind,
    /// What is injected.
    pub kind: RunKind,
    /// Fault magnitude in the unit of its kind's field (area_cm2, gain, bias_cm, bias_cm3s);
    /// 0 for a leak-free run.
    pub magnitude: f64,
    /// Leak runs: the leak flow at the setpoint, % of Q0.
    pub leak_pct: Option<f64>,
    /// Leak runs: the true leak flow at the setpoint, cm^3/s.
    pub leak_flow_at_setpoint_cm3s: Option<f64>,
    /// The scenario's seed (sensor noise).
    pub seed: u64,
    /// Fault onset, s (None for a leak-free run).
    pub onset_s: Option<f64>,
    /// Simulated duration, s.
    pub duration_s: f64,
}

/// A finished run.
#[derive(Clone, Debug)]
pub struct RunResult {
    /// What was run.
    pub spec: RunSpec,
    /// Its score.
    pub summary: Summary,
}

/// Everything a campaign produced.
#[derive(Clone, Debug)]
pub struct CampaignReport {
    /// Every run, in plan order.
    pub runs: Vec<RunResult>,
    /// `campaign.md`.
    pub markdown: String,
    /// `campaign.csv`.
    pub csv: String,
    /// Wall time of the runs, s.
    pub wall_s: f64,
    /// Worker threads used.
    pub threads: usize,
}

/// splitmix64 finaliser: a bijection on u64 with good avalanche.
pub(crate) fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The seed of run `index` of a cell: distinct for distinct (kind, controller, size, index).
pub fn run_seed(
    campaign_seed: u64,
    kind: RunKind,
    controller: ControllerKind,
    size_index: usize,
    index: u64,
) -> u64 {
    let key = (kind.code() << 56)
        | ((controller.dbc_code() as u64) << 48)
        | (((size_index as u64) & 0xffff) << 32)
        | (index & 0xffff_ffff);
    mix64(key ^ mix64(campaign_seed ^ 0x9e37_79b9_7f4a_7c15))
}

/// The onset of a fault run: `base + jitter`, jitter in [0, jitter_s) from the seed, on the
/// 0.1 s grid.
pub fn onset_for_seed(seed: u64, base_s: f64, jitter_s: f64) -> f64 {
    let u = (mix64(seed ^ 0x6a09_e667_f3bc_c909) >> 11) as f64 / (1u64 << 53) as f64;
    base_s + (u * jitter_s * 10.0).floor() / 10.0
}

/// Nominal inflow Q0 at `setpoint_cm` on the true plant (leak-free steady state, eqs. (3)-(4)).
pub fn nominal_inflow_cm3s(plant: &PlantParams, setpoint_cm: f64) -> Result<f64, InputError> {
    Plant::steady_state(plant, setpoint_cm)
        .map(|op| op.qi_cm3s)
        .ok_or_else(|| {
            InputError::Other(format!(
                "campaign: no leak-free steady state at setpoint {setpoint_cm} cm"
            ))
        })
}

/// Leak orifice C_dl (cm^2) whose flow at H1 = `h1_cm` is `pct` % of `q0_cm3s` (eq. (2)).
pub fn leak_area_for_pct(pct: f64, q0_cm3s: f64, h1_cm: f64, g_cm_s2: f64) -> f64 {
    pct / 100.0 * q0_cm3s / (2.0 * g_cm_s2 * h1_cm).sqrt()
}

/// The true degree of a leak of `pct` % of the nominal inflow, with the calibration's bounds.
pub fn degree_for_pct(pct: f64, lower_pct: &[f64; 4]) -> &'static str {
    if pct < lower_pct[0] {
        "none"
    } else if pct < lower_pct[1] {
        "small"
    } else if pct < lower_pct[2] {
        "medium"
    } else if pct < lower_pct[3] {
        "large"
    } else {
        "very_large"
    }
}

fn bad(field: &str, reason: String) -> InputError {
    InputError::Other(format!("campaign: {field}: {reason}"))
}

/// The runs of a campaign, in order: leak runs (controller, size, seed), leak-free runs
/// (controller, part), other faults (controller, kind, seed).
pub fn plan_runs(
    plan: &CampaignPlan,
    seeds: u64,
    leak_free_hours: f64,
) -> Result<Vec<RunSpec>, InputError> {
    if seeds > MAX_SEEDS {
        return Err(bad(
            "seeds",
            format!("at most {MAX_SEEDS} per cell, got {seeds}"),
        ));
    }
    if !(leak_free_hours.is_finite() && (0.0..=MAX_LEAK_FREE_HOURS).contains(&leak_free_hours)) {
        return Err(bad(
            "leak_free_hours",
            format!("must be in [0, {MAX_LEAK_FREE_HOURS}], got {leak_free_hours}"),
        ));
    }
    if plan.controllers.is_empty() {
        return Err(bad("controllers", "none given".into()));
    }
    if !(plan.leak_free_run_s.is_finite() && plan.leak_free_run_s >= 1.0) {
        return Err(bad(
            "leak_free_run_s",
            format!("must be >= 1 s, got {}", plan.leak_free_run_s),
        ));
    }
    let onset_max = plan.onset_base_s + plan.onset_jitter_s;
    if !(plan.onset_base_s >= 0.0
        && plan.onset_jitter_s >= 0.0
        && onset_max.is_finite()
        && onset_max < plan.fault_run_s)
    {
        return Err(bad(
            "onset",
            format!(
                "onset {} + jitter {} s must end before the run's end ({} s)",
                plan.onset_base_s, plan.onset_jitter_s, plan.fault_run_s
            ),
        ));
    }
    for &p in &plan.leak_pcts {
        if !(p.is_finite() && p > 0.0) {
            return Err(bad("leak_pcts", format!("must be > 0 %, got {p}")));
        }
    }
    let plant = PlantParams::default();
    let q0 = nominal_inflow_cm3s(&plant, plan.setpoint_cm)?;
    let mut runs = Vec::new();
    let fault_run = |controller: ControllerKind,
                     kind: FaultKind,
                     size_index: usize,
                     i: u64,
                     magnitude: f64,
                     label: String| {
        let rk = RunKind::Fault(kind);
        let seed = run_seed(plan.campaign_seed, rk, controller, size_index, i);
        RunSpec {
            name: format!(
                "campaign-{}-{}-{label}-s{i}",
                controller.as_str(),
                kind.name()
            ),
            controller,
            kind: rk,
            magnitude,
            leak_pct: None,
            leak_flow_at_setpoint_cm3s: None,
            seed,
            onset_s: Some(onset_for_seed(seed, plan.onset_base_s, plan.onset_jitter_s)),
            duration_s: plan.fault_run_s,
        }
    };
    for &c in &plan.controllers {
        for (si, &pct) in plan.leak_pcts.iter().enumerate() {
            for i in 0..seeds {
                let area = leak_area_for_pct(pct, q0, plan.setpoint_cm, plant.g_cm_s2);
                let mut r = fault_run(c, FaultKind::Leak, si, i, area, format!("{pct}pct"));
                r.leak_pct = Some(pct);
                r.leak_flow_at_setpoint_cm3s = Some(pct / 100.0 * q0);
                runs.push(r);
            }
        }
    }
    let total_ms = (leak_free_hours * 3.6e6).round() as u64;
    let part_ms = (plan.leak_free_run_s * 1e3).round() as u64;
    for &c in &plan.controllers {
        let mut left = total_ms;
        let mut i = 0u64;
        while left >= 1000 {
            let ms = left.min(part_ms);
            left -= ms;
            runs.push(RunSpec {
                name: format!("campaign-{}-leak_free-s{i}", c.as_str()),
                controller: c,
                kind: RunKind::LeakFree,
                magnitude: 0.0,
                leak_pct: None,
                leak_flow_at_setpoint_cm3s: None,
                seed: run_seed(plan.campaign_seed, RunKind::LeakFree, c, 0, i),
                onset_s: None,
                duration_s: ms as f64 / 1e3,
            });
            i += 1;
        }
    }
    for &c in &plan.controllers {
        for (ki, &(kind, magnitude)) in plan.other_faults.iter().enumerate() {
            if kind == FaultKind::Leak {
                return Err(bad("other_faults", "leaks belong in leak_pcts".into()));
            }
            for i in 0..seeds {
                runs.push(fault_run(c, kind, ki, i, magnitude, format!("{magnitude}")));
            }
        }
    }
    Ok(runs)
}

impl RunSpec {
    /// The setup of this run on `rig` (its plant, sensors and timers), validated like a
    /// scenario file.
    pub fn setup(
        &self,
        rig: &RigProfile,
        setpoint_cm: f64,
        cal: &Calibration,
    ) -> Result<Setup, InputError> {
        let mut s = Scenario::on_rig(
            &self.name,
            self.duration_s,
            ControllerConfig::new(self.controller, setpoint_cm),
            rig,
        );
        s.seed = self.seed;
        if let (RunKind::Fault(k), Some(at_s)) = (self.kind, self.onset_s) {
            s.faults = vec![FaultSpec::new(k, at_s, self.magnitude)];
        }
        Ok(Setup::from_parts(s, rig.clone(), cal.clone())?)
    }
}

/// Run one campaign run lockstep, scored, not recorded.
pub fn run_one(
    spec: &RunSpec,
    rig: &RigProfile,
    setpoint_cm: f64,
    cal: &Calibration,
) -> anyhow::Result<Summary> {
    run_one_with(spec, rig, setpoint_cm, cal, None)
}

/// As [`run_one`], stopping at `interrupt` (the summary then says `interrupted`).
pub fn run_one_with(
    spec: &RunSpec,
    rig: &RigProfile,
    setpoint_cm: f64,
    cal: &Calibration,
    interrupt: Option<Interrupt>,
) -> anyhow::Result<Summary> {
    let setup = spec.setup(rig, setpoint_cm, cal)?;
    let opts = session::SessionOptions {
        interrupt,
        ..Default::default()
    };
    let out =
        session::run_session(&setup, &opts).with_context(|| format!("running {}", spec.name))?;
    Ok(out.summary)
}

/// Run the campaign of `plan`, write OUT/campaign.md, OUT/campaign.csv and OUT/runs.jsonl.
pub fn run_campaign_with(
    opts: &CampaignOptions,
    plan: &CampaignPlan,
) -> anyhow::Result<CampaignReport> {
    let cal = match &opts.calibration {
        Some(p) => {
            tankbench_rig::setup::load_calibration(p)
                .map_err(InputError::from)?
                .0
        }
        None => Calibration::bundled(),
    };
    let rig = RigProfile::bundled();
    let specs = plan_runs(plan, opts.seeds, opts.leak_free_hours)?;
    let dir = crate::output::OutputDir::claim(&opts.out_dir, "--out")?;
    let mut log = RunLog::open(&dir, &specs, &cal, opts.resume)?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(opts.threads)
        .thread_name(|i| format!("campaign-{i}"))
        .build()
        .context("building the campaign thread pool")?;
    let threads = pool.current_num_threads();
    let bar = if plan.progress {
        let b = indicatif::ProgressBar::new(specs.len() as u64);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{spinner} campaign [{bar:40}] {pos}/{len} runs ({elapsed}, eta {eta})",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        b.set_position(log.done.len() as u64);
        b
    } else {
        indicatif::ProgressBar::hidden()
    };
    let todo: Vec<&RunSpec> = specs
        .iter()
        .filter(|s| !log.done.contains_key(&s.name))
        .collect();
    let t0 = Instant::now();
    let appender = &log.appender;
    let fresh: Vec<(String, Summary)> = pool.install(|| {
        todo.par_iter()
            .filter_map(|spec| {
                if opts.interrupt.as_ref().is_some_and(Interrupt::is_set) {
                    return None;
                }
                let r = run_one_with(spec, &rig, plan.setpoint_cm, &cal, opts.interrupt.clone())
                    .and_then(|s| {
                        if !s.interrupted {
                            appender.append(&s)?;
                        }
                        Ok(s)
                    });
                bar.inc(1);
                match r {
                    Ok(s) if s.interrupted => None,
                    Ok(s) => Some(Ok((spec.name.clone(), s))),
                    Err(e) => Some(Err(e)),
                }
            })
            .collect::<anyhow::Result<Vec<_>>>()
    })?;
    bar.finish_and_clear();
    let wall_s = t0.elapsed().as_secs_f64();
    log.done.extend(fresh);
    if log.done.len() < specs.len() {
        return Err(CampaignInterrupted::new(
            opts.interrupt.as_ref(),
            opts.out_dir.join(RUNS_JSONL).display().to_string(),
            "runs",
            log.done.len(),
            specs.len(),
        )
        .into());
    }
    let runs: Vec<RunResult> = specs
        .into_iter()
        .map(|spec| match log.done.remove(&spec.name) {
            Some(summary) => Ok(RunResult { spec, summary }),
            None => Err(anyhow::anyhow!("campaign: run {} has no result", spec.name)),
        })
        .collect::<anyhow::Result<_>>()?;
    let csv = csv_table(&runs, &cal);
    let mut jsonl = String::new();
    for r in &runs {
        jsonl.push_str(&serde_json::to_string(&r.summary).context("serialising a run summary")?);
        jsonl.push('\n');
    }
    let markdown = markdown(plan, opts, &cal, &runs, wall_s, threads)?;
    write_atomic(&opts.out_dir.join("campaign.csv"), csv.as_bytes())?;
    // The log of finished runs, rewritten in plan order.
    write_atomic(&opts.out_dir.join(RUNS_JSONL), jsonl.as_bytes())?;
    write_atomic(&opts.out_dir.join("campaign.md"), markdown.as_bytes())?;
    crate::report::campaign::write_campaign_html(&opts.out_dir, &csv, &jsonl)?;
    Ok(CampaignReport {
        runs,
        markdown,
        csv,
        wall_s,
        threads,
    })
}

/// The campaign's log of finished runs: each run's summary, one JSON line, appended the
/// moment the run ends (rewritten in plan order when the campaign completes).
pub const RUNS_JSONL: &str = "runs.jsonl";

/// What a campaign's runs were planned from, beside [`RUNS_JSONL`]: `--resume` continues only
/// a campaign of the same runs and calibration.
pub const CAMPAIGN_PLAN_JSON: &str = "campaign-plan.json";

/// A campaign stopped by a signal before all its runs (or, with `--rigs`, its rigs) ended:
/// the finished ones are kept (`runs.jsonl`, or each rig's `result.json`); `bench campaign
/// --resume` with the same options runs the rest.
#[derive(Debug, thiserror::Error)]
#[error(
    "interrupted by {signal}: {done} of {total} {what} finished, kept in {kept}; run the same command with --resume to continue"
)]
pub struct CampaignInterrupted {
    /// Where the finished ones are, e.g. `out/campaign/runs.jsonl`.
    pub kept: String,
    /// What was counted: "runs" or "rigs".
    pub what: &'static str,
    pub done: usize,
    pub total: usize,
    pub signal: &'static str,
    /// 128 + the signal.
    pub exit_code: u8,
}

impl CampaignInterrupted {
    /// `done` of `total` finished when `interrupt` stopped the campaign.
    pub(crate) fn new(
        interrupt: Option<&Interrupt>,
        kept: String,
        what: &'static str,
        done: usize,
        total: usize,
    ) -> CampaignInterrupted {
        CampaignInterrupted {
            kept,
            what,
            done,
            total,
            signal: interrupt.map_or("a signal", Interrupt::name),
            exit_code: interrupt.map_or(130, Interrupt::exit_code),
        }
    }
}

/// The plan file of a campaign directory: on `resume`, `plan` must equal the one recorded
/// there (else a refusal naming the file, with both plans as `describe` puts them); otherwise
/// the previous campaign's `stale` files go first and `plan` is recorded.
pub(crate) fn open_plan<P>(
    dir: &crate::output::OutputDir,
    file: &str,
    plan: &P,
    resume: bool,
    stale: &[&str],
    describe: impl Fn(&P) -> String,
) -> anyhow::Result<()>
where
    P: serde::Serialize + serde::de::DeserializeOwned + PartialEq,
{
    let plan_path = dir.join(file);
    if resume {
        let text = std::fs::read_to_string(&plan_path).map_err(|e| {
            InputError::Other(format!(
                "--resume: {} has no campaign to resume ({}: {e}); run without --resume",
                dir.path().display(),
                plan_path.display()
            ))
        })?;
        let old: P = serde_json::from_str(&text)
            .map_err(|e| InputError::Other(format!("--resume: {}: {e}", plan_path.display())))?;
        if old != *plan {
            return Err(InputError::Other(format!(
                "--resume: {} holds a campaign of other runs ({}), these options plan {}: give the options it was started with, or run without --resume to start over",
                dir.path().display(),
                describe(&old),
                describe(plan)
            ))
            .into());
        }
        return Ok(());
    }
    let mut stale = stale.to_vec();
    stale.push(file);
    dir.publish(&stale, &[])?;
    write_atomic(
        &plan_path,
        serde_json::to_string_pretty(plan)
            .context("serialising the campaign plan")?
            .as_bytes(),
    )
}

/// The identity of a campaign's plan: every run (name, kind, size, seed, duration) and the
/// calibration, as a digest.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
struct PlanRecord {
    runs: usize,
    runs_digest: String,
    calibration_digest: String,
    tankbench_version: String,
}

impl PlanRecord {
    fn of(specs: &[RunSpec], cal: &Calibration) -> PlanRecord {
        let mut h = crc32fast::Hasher::new();
        for s in specs {
            h.update(format!("{s:?}\n").as_bytes());
        }
        PlanRecord {
            runs: specs.len(),
            runs_digest: format!("{:08x}", h.finalize()),
            calibration_digest: format!("{:08x}", crc32fast::hash(cal.to_toml().as_bytes())),
            tankbench_version: env!("CARGO_PKG_VERSION").to_string(),
        }
    }
}

/// Appends finished runs to `runs.jsonl`, one whole line per write.
struct Appender {
    file: std::sync::Mutex<std::fs::File>,
}

impl Appender {
    fn append(&self, s: &Summary) -> anyhow::Result<()> {
        use std::io::Write as _;
        let mut line = serde_json::to_vec(s).context("serialising a run summary")?;
        line.push(b'\n');
        let mut f = self
            .file
            .lock()
            .map_err(|_| anyhow::anyhow!("the runs.jsonl writer panicked"))?;
        f.write_all(&line).context("appending to runs.jsonl")?;
        f.flush().context("appending to runs.jsonl")?;
        Ok(())
    }
}

/// The runs already finished (resumed) and the appender of the new ones.
struct RunLog {
    done: BTreeMap<String, Summary>,
    appender: Appender,
}

impl RunLog {
    /// A fresh campaign removes the previous one's files (the directory never mixes two
    /// campaigns) and records its plan; `resume` checks the plan and keeps the runs already
    /// in `runs.jsonl` (a line cut by a kill is dropped: that run runs again).
    fn open(
        dir: &crate::output::OutputDir,
        specs: &[RunSpec],
        cal: &Calibration,
        resume: bool,
    ) -> anyhow::Result<RunLog> {
        let plan = PlanRecord::of(specs, cal);
        open_plan(
            dir,
            CAMPAIGN_PLAN_JSON,
            &plan,
            resume,
            &[RUNS_JSONL, "campaign.md", "campaign.csv", "campaign.html"],
            |p| format!("{} runs, calibration {}", p.runs, p.calibration_digest),
        )?;
        let runs_path = dir.join(RUNS_JSONL);
        let mut done = BTreeMap::new();
        if resume {
            let wanted: std::collections::BTreeSet<&str> =
                specs.iter().map(|s| s.name.as_str()).collect();
            let text = match std::fs::read_to_string(&runs_path) {
                Ok(t) => t,
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
                Err(e) => {
                    return Err(e).with_context(|| format!("reading {}", runs_path.display()));
                }
            };
            let mut dropped = 0;
            for line in text.lines().filter(|l| !l.trim().is_empty()) {
                match serde_json::from_str::<Summary>(line) {
                    Ok(s) if wanted.contains(s.scenario.as_str()) && !s.interrupted => {
                        done.insert(s.scenario.clone(), s);
                    }
                    _ => dropped += 1,
                }
            }
            if dropped > 0 {
                tracing::warn!(
                    "{}: {dropped} line(s) not a finished run of this campaign (cut by a kill?): those runs run again",
                    runs_path.display()
                );
            }
            // The kept lines only, so that appending continues after a whole line.
            let mut kept = String::new();
            for s in done.values() {
                kept.push_str(&serde_json::to_string(s).context("serialising a run summary")?);
                kept.push('\n');
            }
            write_atomic(&runs_path, kept.as_bytes())?;
        }
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&runs_path)
            .with_context(|| format!("opening {}", runs_path.display()))?;
        Ok(RunLog {
            done,
            appender: Appender {
                file: std::sync::Mutex::new(file),
            },
        })
    }
}

/// Run the campaign, write OUT/campaign.md and OUT/campaign.csv; returns the Markdown table.
pub fn run_campaign(opts: &CampaignOptions) -> anyhow::Result<String> {
    run_campaign_with(opts, &CampaignPlan::default()).map(|r| r.markdown)
}

pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path)
        .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Per-run figures.

/// Delay of the first rising edge of `stage` at or after the onset, s.
fn delay(s: &Summary, stage: &str) -> Option<f64> {
    s.detections
        .iter()
        .find(|d| d.stage == stage)
        .map(|d| d.delay_s)
}

fn min_delay<'a>(s: &Summary, stages: impl IntoIterator<Item = &'a str>) -> Option<f64> {
    stages
        .into_iter()
        .filter_map(|st| delay(s, st))
        .min_by(f64::total_cmp)
}

/// Delay of reaching `leak_detected` or beyond: the fusion may jump from normal straight to
/// leak_isolated_sized within one status period, which leaves no leak_detected edge.
fn reached_detected(s: &Summary) -> Option<f64> {
    min_delay(s, ["leak_detected", "leak_isolated_sized"])
}

/// The first of the stages and leak states (not other_fault).
fn any_delay(s: &Summary) -> Option<f64> {
    min_delay(s, STAGE_ROWS[..9].iter().copied())
}

/// A row of the detection table.
#[derive(Clone, Copy)]
enum DetRow {
    /// One stage flag or state.
    Stage(&'static str),
    /// Reached leak_detected or beyond.
    Reached,
    /// The first of the stages and leak states.
    Any,
}

impl DetRow {
    fn delay(self, s: &Summary) -> Option<f64> {
        match self {
            DetRow::Stage(st) => delay(s, st),
            DetRow::Reached => reached_detected(s),
            DetRow::Any => any_delay(s),
        }
    }
}

fn false_alarms_of(s: &Summary, stage: &str) -> usize {
    s.false_alarms.iter().filter(|f| f.stage == stage).count()
}

fn declared_false_alarms(s: &Summary) -> usize {
    s.false_alarms
        .iter()
        .filter(|f| DECLARED_STATES.contains(&f.stage.as_str()))
        .count()
}

/// |estimated - true| / true leak area.
fn area_rel_error(r: &RunResult) -> Option<f64> {
    (r.spec.kind == RunKind::Fault(FaultKind::Leak) && r.spec.magnitude > 0.0)
        .then(|| (r.summary.estimate.leak_area_cm2 - r.spec.magnitude).abs() / r.spec.magnitude)
}

fn true_degree(r: &RunResult, cal: &Calibration) -> &'static str {
    match r.spec.leak_pct {
        Some(p) => degree_for_pct(p, &cal.degrees.lower_pct),
        None => "none",
    }
}

// ---------------------------------------------------------------------------------------------
// Statistics.

/// Median (mean of the two middle values for an even count).
pub(crate) fn median(v: &[f64]) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let n = s.len();
    Some(if n % 2 == 1 {
        s[n / 2]
    } else {
        0.5 * (s[n / 2 - 1] + s[n / 2])
    })
}

/// Nearest-rank percentile: the smallest value with at least `p` of the values at or below it.
pub(crate) fn percentile(v: &[f64], p: f64) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let rank = ((p * s.len() as f64).ceil() as usize).clamp(1, s.len());
    Some(s[rank - 1])
}

pub(crate) fn pct_of(k: usize, n: usize) -> Option<f64> {
    (n > 0).then(|| 100.0 * k as f64 / n as f64)
}

fn fmt_opt(v: Option<f64>, decimals: usize, unit: &str) -> String {
    match v {
        Some(x) => format!("{x:.decimals$}{unit}"),
        None => "–".into(),
    }
}

pub(crate) fn fmt_rate(k: usize, n: usize) -> String {
    match pct_of(k, n) {
        Some(p) => format!("{p:.0} % ({k}/{n})"),
        None => "–".into(),
    }
}

// ---------------------------------------------------------------------------------------------
// CSV.

pub(crate) fn csv_field(out: &mut String, v: &str) {
    if v.contains([',', '"', '\n']) {
        out.push('"');
        out.push_str(&v.replace('"', "\"\""));
        out.push('"');
    } else {
        out.push_str(v);
    }
}

fn opt_num(v: Option<f64>) -> String {
    v.map(|x| x.to_string()).unwrap_or_default()
}

/// One row per run.
fn csv_table(runs: &[RunResult], cal: &Calibration) -> String {
    let mut header: Vec<String> = [
        "run",
        "controller",
        "kind",
        "magnitude",
        "leak_pct",
        "seed",
        "onset_s",
        "duration_s",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    header.extend(STAGE_ROWS.iter().map(|s| format!("delay_{s}_s")));
    header.extend(
        [
            "delay_reached_leak_detected_s",
            "delay_any_s",
            "false_alarms",
            "false_alarms_declared",
            "est_state",
            "est_isolated",
            "est_degree",
            "est_area_cm2",
            "est_flow_cm3s",
            "est_flow_ci95_cm3s",
            "true_kind",
            "true_isolation",
            "true_degree",
            "true_area_cm2",
            "true_flow_at_setpoint_cm3s",
            "true_area_end_cm2",
            "true_flow_end_cm3s",
            "area_rel_error",
            "degree_right",
            "isolation_right",
            "settled_at_s",
            "max_abs_error_cm",
            "mean_abs_error_cm",
            "iae_cm_s",
        ]
        .iter()
        .map(|s| s.to_string()),
    );
    let mut out = header.join(",");
    out.push('\n');
    for r in runs {
        let s = &r.summary;
        let e = &s.estimate;
        let is_leak = r.spec.kind == RunKind::Fault(FaultKind::Leak);
        let mut row: Vec<String> = vec![
            r.spec.name.clone(),
            r.spec.controller.as_str().into(),
            r.spec.kind.name().into(),
            r.spec.magnitude.to_string(),
            opt_num(r.spec.leak_pct),
            r.spec.seed.to_string(),
            opt_num(r.spec.onset_s),
            r.spec.duration_s.to_string(),
        ];
        row.extend(STAGE_ROWS.iter().map(|st| opt_num(delay(s, st))));
        row.extend([
            opt_num(reached_detected(s)),
            opt_num(any_delay(s)),
            s.false_alarms.len().to_string(),
            declared_false_alarms(s).to_string(),
            e.state.clone(),
            e.isolated_fault.clone(),
            e.degree.clone(),
            e.leak_area_cm2.to_string(),
            e.leak_flow_cm3s.to_string(),
            e.leak_flow_ci95_cm3s.to_string(),
            r.spec.kind.name().into(),
            r.spec.kind.expected_isolation().into(),
            true_degree(r, cal).into(),
            if is_leak {
                r.spec.magnitude.to_string()
            } else {
                "0".into()
            },
            opt_num(r.spec.leak_flow_at_setpoint_cm3s),
            e.true_leak_area_cm2.to_string(),
            e.true_leak_flow_cm3s.to_string(),
            opt_num(area_rel_error(r)),
            if is_leak {
                (e.degree == true_degree(r, cal)).to_string()
            } else {
                String::new()
            },
            (e.isolated_fault == r.spec.kind.expected_isolation()).to_string(),
            opt_num(s.control.settled_at_s),
            opt_num(s.control.max_abs_error_cm),
            opt_num(s.control.mean_abs_error_cm),
            opt_num(s.control.iae_cm_s),
        ]);
        for (i, f) in row.iter().enumerate() {
            if i > 0 {
                out.push(',');
            }
            csv_field(&mut out, f);
        }
        out.push('\n');
    }
    out
}

// ---------------------------------------------------------------------------------------------
// Markdown.

/// The runs of one controller, split by kind.
struct Columns<'a> {
    names: Vec<&'static str>,
    leak: Vec<Vec<&'a RunResult>>,
    leak_free: Vec<Vec<&'a RunResult>>,
    by_kind: Vec<BTreeMap<&'static str, Vec<&'a RunResult>>>,
}

fn columns<'a>(plan: &CampaignPlan, runs: &'a [RunResult]) -> Columns<'a> {
    let mut c = Columns {
        names: vec![],
        leak: vec![],
        leak_free: vec![],
        by_kind: vec![],
    };
    for &k in &plan.controllers {
        let mine: Vec<&RunResult> = runs.iter().filter(|r| r.spec.controller == k).collect();
        c.names.push(k.as_str());
        c.leak.push(
            mine.iter()
                .copied()
                .filter(|r| r.spec.kind == RunKind::Fault(FaultKind::Leak))
                .collect(),
        );
        c.leak_free.push(
            mine.iter()
                .copied()
                .filter(|r| r.spec.kind == RunKind::LeakFree)
                .collect(),
        );
        let mut m: BTreeMap<&'static str, Vec<&RunResult>> = BTreeMap::new();
        for r in mine {
            if let RunKind::Fault(_) = r.spec.kind {
                m.entry(r.spec.kind.name()).or_default().push(r);
            }
        }
        c.by_kind.push(m);
    }
    c
}

fn header(out: &mut String, first: &str, names: &[&str]) {
    let _ = write!(out, "| {first} |");
    for n in names {
        let _ = write!(out, " {n} |");
    }
    out.push('\n');
    out.push_str("|---|");
    for _ in names {
        out.push_str("---|");
    }
    out.push('\n');
}

fn row(out: &mut String, first: &str, cells: impl IntoIterator<Item = String>) {
    let _ = write!(out, "| {first} |");
    for c in cells {
        let _ = write!(out, " {c} |");
    }
    out.push('\n');
}

/// "PASS"/"MISS" and the margin of a "value >= target %" figure.
fn verdict_at_least(value: Option<f64>, target: f64, detail: &str) -> String {
    match value {
        None => "n/a (no runs)".into(),
        Some(v) if v >= target => format!("PASS {v:.1} % {detail}"),
        Some(v) => format!("**MISS** {v:.1} % {detail}, {:.1} pts short", target - v),
    }
}

fn markdown(
    plan: &CampaignPlan,
    opts: &CampaignOptions,
    cal: &Calibration,
    runs: &[RunResult],
    wall_s: f64,
    threads: usize,
) -> anyhow::Result<String> {
    let plant = PlantParams::default();
    let q0 = nominal_inflow_cm3s(&plant, plan.setpoint_cm)?;
    let cols = columns(plan, runs);
    let names = &cols.names;
    let n_ctrl = names.len();
    let mut md = String::new();
    let simulated_h: f64 = runs.iter().map(|r| r.spec.duration_s).sum::<f64>() / 3600.0;
    let count = |k: RunKind| runs.iter().filter(|r| r.spec.kind == k).count();
    let leak_free_h: Vec<f64> = cols
        .leak_free
        .iter()
        .map(|v| v.iter().map(|r| r.spec.duration_s).sum::<f64>() / 3600.0)
        .collect();

    // Settings.
    md.push_str("# tankbench campaign\n\n## Settings\n\n");
    let _ = writeln!(
        md,
        "- Lockstep runs over the in-memory bus, scored from the frames (no recording); calibration `{}`; setpoint {} cm; \
         controllers {}.",
        opts.calibration
            .as_ref()
            .map(|p| p.display().to_string())
            .unwrap_or_else(|| format!("bundled ({})", cal.source)),
        plan.setpoint_cm,
        names.join(", ")
    );
    let _ = writeln!(
        md,
        "- Q0 = {q0:.2} cm³/s: leak-free inflow holding the setpoint on the true plant (eqs. 3-4). Leak flow in % of Q0 at \
         H1 = setpoint; orifice C_dl = pct/100 · Q0 / sqrt(2 g H1) (eq. 2, g = {} cm/s²).",
        plant.g_cm_s2
    );
    let b = cal.degrees.lower_pct;
    let sizes: Vec<String> = plan
        .leak_pcts
        .iter()
        .map(|&p| {
            format!(
                "{p} % ({}, {:.5} cm²)",
                degree_for_pct(p, &b),
                leak_area_for_pct(p, q0, plan.setpoint_cm, plant.g_cm_s2)
            )
        })
        .collect();
    let _ = writeln!(
        md,
        "- Leak sizes: {}. Degree bins (% of the nominal inflow, calibration): none < {} ≤ small < {} ≤ medium < {} ≤ large < \
         {} ≤ very_large; the sizes sit inside the bins, away from the bounds.",
        sizes.join(", "),
        b[0],
        b[1],
        b[2],
        b[3]
    );
    let others: Vec<String> = plan
        .other_faults
        .iter()
        .map(|(k, m)| format!("{} {} = {m}", k.name(), k.magnitude_field()))
        .collect();
    let _ = writeln!(
        md,
        "- Other faults: {}.",
        if others.is_empty() {
            "none".into()
        } else {
            others.join(", ")
        }
    );
    let _ = writeln!(
        md,
        "- Fault runs: {} s, abrupt onset at {} s + a seed-dependent jitter in [0, {}) s; {} seeds per cell (campaign seed \
         {:#x}; every run's seed distinct).",
        plan.fault_run_s, plan.onset_base_s, plan.onset_jitter_s, opts.seeds, plan.campaign_seed
    );
    let _ = writeln!(
        md,
        "- Leak-free: {} h per controller in runs of ≤ {} h. Every run starts from empty tanks: the fill transient \
         is part of the leak-free time.",
        opts.leak_free_hours,
        plan.leak_free_run_s / 3600.0
    );
    let _ = writeln!(
        md,
        "- {} runs ({} leak, {} leak-free, {} other faults), {simulated_h:.1} simulated hours in {wall_s:.1} s wall on {threads} \
         {}.\n",
        runs.len(),
        count(RunKind::Fault(FaultKind::Leak)),
        count(RunKind::LeakFree),
        runs.len() - count(RunKind::Fault(FaultKind::Leak)) - count(RunKind::LeakFree),
        if threads == 1 { "thread" } else { "threads" }
    );
    md.push_str(
        "Definitions: a detection is the first rising edge of a stage flag or state at or after the onset; \
         \"reached leak_detected\" is the first edge into leak_detected or leak_isolated_sized (the fusion may skip \
         leak_detected within one status period); \"any\" is the first of the six stages and three leak states. Delays are \
         over detected runs; p95 is nearest-rank. A false alarm is a rising edge in a leak-free run; \"declared\" counts \
         edges into the latched fault states leak_detected, leak_isolated_sized and other_fault. Estimates, degree and \
         isolation are the last DiagStatus/DiagEstimate of the run.\n\n",
    );

    // Targets.
    md.push_str("## Targets\n\n");
    header(&mut md, "target", names);
    let fa_cells = (0..n_ctrl).map(|i| {
        let lf = &cols.leak_free[i];
        let declared: usize = lf.iter().map(|r| declared_false_alarms(&r.summary)).sum();
        let any: usize = lf.iter().map(|r| r.summary.false_alarms.len()).sum();
        let hours_note = if leak_free_h[i] + 1e-9 < 10.0 {
            format!("; only {:.1} h of the ≥ 10 h", leak_free_h[i])
        } else {
            String::new()
        };
        if lf.is_empty() {
            "n/a (no leak-free runs)".into()
        } else if declared == 0 {
            format!(
                "PASS 0 in {:.1} h (all edges: {any}){hours_note}",
                leak_free_h[i]
            )
        } else {
            format!(
                "**MISS** {declared} in {:.1} h, {declared} over (all edges: {any}){hours_note}",
                leak_free_h[i]
            )
        }
    });
    row(
        &mut md,
        "0 declared false alarms in the leak-free hours (≥ 10 h)",
        fa_cells.collect::<Vec<_>>(),
    );
    let det_cells = (0..n_ctrl).map(|i| {
        let l = &cols.leak[i];
        let k = l
            .iter()
            .filter(|r| reached_detected(&r.summary).is_some())
            .count();
        verdict_at_least(pct_of(k, l.len()), 100.0, &format!("({k}/{})", l.len()))
    });
    row(
        &mut md,
        "every leak ≥ 2 % reaches leak_detected (100 %)",
        det_cells.collect::<Vec<_>>(),
    );
    let delay_cells = (0..n_ctrl).map(|i| {
        let d: Vec<f64> = cols.leak[i]
            .iter()
            .filter_map(|r| reached_detected(&r.summary))
            .collect();
        match percentile(&d, 0.95) {
            None => "**MISS** (nothing detected)".into(),
            Some(p) if p <= 60.0 => format!("PASS {p:.1} s ({:.1} s to spare)", 60.0 - p),
            Some(p) => format!("**MISS** {p:.1} s, {:.1} s over", p - 60.0),
        }
    });
    row(
        &mut md,
        "p95 delay to leak_detected ≤ 60 s",
        delay_cells.collect::<Vec<_>>(),
    );
    let area_cells = (0..n_ctrl).map(|i| {
        let e: Vec<f64> = cols.leak[i]
            .iter()
            .filter(|r| r.spec.leak_pct.is_some_and(|p| p >= 5.0))
            .filter_map(|r| area_rel_error(r))
            .collect();
        let k = e.iter().filter(|&&x| x <= 0.10).count();
        verdict_at_least(
            pct_of(k, e.len()),
            100.0,
            &format!("within 10 % ({k}/{})", e.len()),
        )
    });
    row(
        &mut md,
        "leak area within 10 % for leaks ≥ 5 % (fraction)",
        area_cells.collect::<Vec<_>>(),
    );
    let degree_cells = (0..n_ctrl).map(|i| {
        let l = &cols.leak[i];
        let k = l
            .iter()
            .filter(|r| r.summary.estimate.degree == true_degree(r, cal))
            .count();
        verdict_at_least(pct_of(k, l.len()), 95.0, &format!("({k}/{})", l.len()))
    });
    row(
        &mut md,
        "degree right ≥ 95 %",
        degree_cells.collect::<Vec<_>>(),
    );
    let kinds: Vec<RunKind> = std::iter::once(RunKind::Fault(FaultKind::Leak))
        .chain(plan.other_faults.iter().map(|&(k, _)| RunKind::Fault(k)))
        .fold(Vec::new(), |mut v, k| {
            if !v.contains(&k) {
                v.push(k);
            }
            v
        });
    for &kind in &kinds {
        let cells = (0..n_ctrl).map(|i| {
            let rs = cols.by_kind[i]
                .get(kind.name())
                .map(Vec::as_slice)
                .unwrap_or(&[]);
            let k = rs
                .iter()
                .filter(|r| r.summary.estimate.isolated_fault == kind.expected_isolation())
                .count();
            verdict_at_least(pct_of(k, rs.len()), 95.0, &format!("({k}/{})", rs.len()))
        });
        row(
            &mut md,
            &format!(
                "isolation ≥ 95 %: {} → {}",
                kind.name(),
                kind.expected_isolation()
            ),
            cells.collect::<Vec<_>>(),
        );
    }
    md.push('\n');

    // Detection rate and delays.
    let n_leak: Vec<usize> = cols.leak.iter().map(Vec::len).collect();
    let _ = writeln!(
        md,
        "## Leak detection: rate, median / p95 delay (s)\n\nLeak runs of all sizes (≥ 2 %), {} per controller.\n",
        n_leak
            .iter()
            .map(|n| n.to_string())
            .collect::<Vec<_>>()
            .join(" / ")
    );
    header(&mut md, "stage", names);
    let mut det_rows: Vec<(String, DetRow)> = STAGE_ROWS
        .iter()
        .map(|&st| (st.to_string(), DetRow::Stage(st)))
        .collect();
    det_rows.push(("**reached leak_detected**".into(), DetRow::Reached));
    det_rows.push(("**any**".into(), DetRow::Any));
    for (label, which) in &det_rows {
        let cells = (0..n_ctrl).map(|i| {
            let d: Vec<f64> = cols.leak[i]
                .iter()
                .filter_map(|r| which.delay(&r.summary))
                .collect();
            match pct_of(d.len(), cols.leak[i].len()) {
                None => "–".into(),
                Some(p) if d.is_empty() => format!("{p:.0} %"),
                Some(p) => format!(
                    "{p:.0} %, {} / {}",
                    fmt_opt(median(&d), 1, ""),
                    fmt_opt(percentile(&d, 0.95), 1, "")
                ),
            }
        });
        row(&mut md, label, cells.collect::<Vec<_>>());
    }
    md.push('\n');

    md.push_str("## Reached leak_detected by leak size: detected/runs, median delay (s)\n\n");
    header(&mut md, "leak (% of Q0)", names);
    for &pct in &plan.leak_pcts {
        let cells = (0..n_ctrl).map(|i| {
            let rs: Vec<&&RunResult> = cols.leak[i]
                .iter()
                .filter(|r| r.spec.leak_pct == Some(pct))
                .collect();
            let d: Vec<f64> = rs
                .iter()
                .filter_map(|r| reached_detected(&r.summary))
                .collect();
            format!("{}/{}, {}", d.len(), rs.len(), fmt_opt(median(&d), 1, " s"))
        });
        row(
            &mut md,
            &format!("{pct} ({})", degree_for_pct(pct, &b)),
            cells.collect::<Vec<_>>(),
        );
    }
    md.push('\n');

    // False alarms.
    let _ = writeln!(
        md,
        "## False alarms in leak-free runs: per hour (count)\n\nLeak-free hours per controller: {}.\n",
        leak_free_h
            .iter()
            .map(|h| format!("{h:.1}"))
            .collect::<Vec<_>>()
            .join(" / ")
    );
    header(&mut md, "stage", names);
    let fa_row = |md: &mut String, label: &str, count: &dyn Fn(&Summary) -> usize| {
        let cells = (0..n_ctrl).map(|i| {
            let n: usize = cols.leak_free[i].iter().map(|r| count(&r.summary)).sum();
            if leak_free_h[i] > 0.0 {
                format!("{:.2} ({n})", n as f64 / leak_free_h[i])
            } else {
                "–".into()
            }
        });
        row(md, label, cells.collect::<Vec<_>>());
    };
    for st in STAGE_ROWS {
        fa_row(&mut md, st, &|s: &Summary| false_alarms_of(s, st));
    }
    fa_row(
        &mut md,
        "**declared** (leak_detected, leak_isolated_sized, other_fault)",
        &declared_false_alarms,
    );
    fa_row(&mut md, "**any** (every edge)", &|s: &Summary| {
        s.false_alarms.len()
    });
    let cells = (0..n_ctrl).map(|i| {
        let lf = &cols.leak_free[i];
        format!(
            "{}/{}",
            lf.iter()
                .filter(|r| !r.summary.false_alarms.is_empty())
                .count(),
            lf.len()
        )
    });
    row(
        &mut md,
        "runs with any false alarm",
        cells.collect::<Vec<_>>(),
    );
    // The fault runs before their onset: more fault-free time, scored the same way.
    let pre = |i: usize, count: &dyn Fn(&Summary) -> usize| -> String {
        let mine: Vec<&RunResult> = runs
            .iter()
            .filter(|r| r.spec.controller == plan.controllers[i] && r.spec.onset_s.is_some())
            .collect();
        let h: f64 = mine.iter().filter_map(|r| r.spec.onset_s).sum::<f64>() / 3600.0;
        let n: usize = mine.iter().map(|r| count(&r.summary)).sum();
        if h > 0.0 {
            format!("{:.2} ({n} in {h:.1} h)", n as f64 / h)
        } else {
            "–".into()
        }
    };
    row(
        &mut md,
        "fault runs before the onset: declared",
        (0..n_ctrl)
            .map(|i| pre(i, &declared_false_alarms))
            .collect::<Vec<_>>(),
    );
    row(
        &mut md,
        "fault runs before the onset: any",
        (0..n_ctrl)
            .map(|i| pre(i, &|s: &Summary| s.false_alarms.len()))
            .collect::<Vec<_>>(),
    );
    md.push('\n');

    // Leak size and degree.
    md.push_str("## Leak size and degree (final estimate)\n\n");
    header(&mut md, "metric", names);
    let big_errors: Vec<Vec<f64>> = cols
        .leak
        .iter()
        .map(|l| {
            l.iter()
                .filter(|r| r.spec.leak_pct.is_some_and(|p| p >= 5.0))
                .filter_map(|r| area_rel_error(r))
                .collect()
        })
        .collect();
    row(
        &mut md,
        "area error, median (leaks ≥ 5 %)",
        big_errors
            .iter()
            .map(|e| fmt_opt(median(e).map(|x| 100.0 * x), 1, " %"))
            .collect::<Vec<_>>(),
    );
    row(
        &mut md,
        "area error, p95 (leaks ≥ 5 %)",
        big_errors
            .iter()
            .map(|e| fmt_opt(percentile(e, 0.95).map(|x| 100.0 * x), 1, " %"))
            .collect::<Vec<_>>(),
    );
    row(
        &mut md,
        "area within 10 % (leaks ≥ 5 %)",
        big_errors
            .iter()
            .map(|e| fmt_rate(e.iter().filter(|&&x| x <= 0.10).count(), e.len()))
            .collect::<Vec<_>>(),
    );
    row(
        &mut md,
        "degree right (all leak runs)",
        cols.leak
            .iter()
            .map(|l| {
                fmt_rate(
                    l.iter()
                        .filter(|r| r.summary.estimate.degree == true_degree(r, cal))
                        .count(),
                    l.len(),
                )
            })
            .collect::<Vec<_>>(),
    );
    md.push('\n');
    md.push_str("Median area error by leak size:\n\n");
    header(&mut md, "leak (% of Q0)", names);
    for &pct in &plan.leak_pcts {
        let cells = (0..n_ctrl).map(|i| {
            let e: Vec<f64> = cols.leak[i]
                .iter()
                .filter(|r| r.spec.leak_pct == Some(pct))
                .filter_map(|r| area_rel_error(r))
                .collect();
            fmt_opt(median(&e).map(|x| 100.0 * x), 1, " %")
        });
        row(&mut md, &format!("{pct}"), cells.collect::<Vec<_>>());
    }
    md.push('\n');

    md.push_str("Final degree said, by leak size (count of runs):\n\n");
    header(&mut md, "leak (% of Q0) → true degree", names);
    for &pct in &plan.leak_pcts {
        let cells = (0..n_ctrl).map(|i| {
            let mut said: BTreeMap<&str, usize> = BTreeMap::new();
            for r in cols.leak[i].iter().filter(|r| r.spec.leak_pct == Some(pct)) {
                let d = r.summary.estimate.degree.as_str();
                *said
                    .entry(if d.is_empty() { "(no status)" } else { d })
                    .or_default() += 1;
            }
            said.iter()
                .map(|(d, n)| format!("{d} {n}"))
                .collect::<Vec<_>>()
                .join(", ")
        });
        row(
            &mut md,
            &format!("{pct} → {}", degree_for_pct(pct, &b)),
            cells.collect::<Vec<_>>(),
        );
    }
    md.push('\n');

    md.push_str(
        "## Other faults: detected (any stage or state) and isolated (other_fault state): runs, median delay (s)\n\n",
    );
    header(&mut md, "fault", names);
    for &kind in kinds
        .iter()
        .filter(|k| **k != RunKind::Fault(FaultKind::Leak))
    {
        let cells = (0..n_ctrl).map(|i| {
            let rs = cols.by_kind[i]
                .get(kind.name())
                .map(Vec::as_slice)
                .unwrap_or(&[]);
            let any: Vec<f64> = rs
                .iter()
                .filter_map(|r| min_delay(&r.summary, STAGE_ROWS))
                .collect();
            let iso: Vec<f64> = rs
                .iter()
                .filter_map(|r| delay(&r.summary, "other_fault"))
                .collect();
            format!(
                "any {}/{} {}; other_fault {}/{} {}",
                any.len(),
                rs.len(),
                fmt_opt(median(&any), 1, " s"),
                iso.len(),
                rs.len(),
                fmt_opt(median(&iso), 1, " s")
            )
        });
        row(&mut md, kind.name(), cells.collect::<Vec<_>>());
    }
    md.push('\n');

    // Isolation.
    md.push_str("## Isolation accuracy (final isolated_fault)\n\n");
    header(&mut md, "fault → expected", names);
    for &kind in &kinds {
        let cells = (0..n_ctrl).map(|i| {
            let rs = cols.by_kind[i]
                .get(kind.name())
                .map(Vec::as_slice)
                .unwrap_or(&[]);
            fmt_rate(
                rs.iter()
                    .filter(|r| r.summary.estimate.isolated_fault == kind.expected_isolation())
                    .count(),
                rs.len(),
            )
        });
        row(
            &mut md,
            &format!("{} → {}", kind.name(), kind.expected_isolation()),
            cells.collect::<Vec<_>>(),
        );
    }
    md.push('\n');

    md.push_str(
        "## Confusion: true fault (rows) vs final isolated_fault (columns), all controllers\n\n",
    );
    let mut labels: Vec<String> = [
        "none",
        "tank_leak",
        "pump",
        "level_sensor",
        "flow_sensor",
        "unknown",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    for r in runs {
        if !labels.contains(&r.summary.estimate.isolated_fault) {
            labels.push(r.summary.estimate.isolated_fault.clone());
        }
    }
    let label_names: Vec<&str> = labels
        .iter()
        .map(|l| {
            if l.is_empty() {
                "(no status)"
            } else {
                l.as_str()
            }
        })
        .collect();
    header(&mut md, "true \\ said", &label_names);
    let mut conf_kinds = kinds.clone();
    conf_kinds.push(RunKind::LeakFree);
    for kind in conf_kinds {
        let rs: Vec<&RunResult> = runs.iter().filter(|r| r.spec.kind == kind).collect();
        if rs.is_empty() {
            continue;
        }
        let cells = labels.iter().map(|l| {
            let n = rs
                .iter()
                .filter(|r| &r.summary.estimate.isolated_fault == l)
                .count();
            if l == kind.expected_isolation() {
                format!("**{n}**")
            } else {
                n.to_string()
            }
        });
        row(&mut md, kind.name(), cells.collect::<Vec<_>>());
    }
    md.push('\n');

    // Control.
    md.push_str("## Control in leak-free runs (after settling; medians over runs)\n\n");
    header(&mut md, "metric", names);
    let ctrl = |f: fn(&Summary) -> Option<f64>| -> Vec<Vec<f64>> {
        cols.leak_free
            .iter()
            .map(|l| l.iter().filter_map(|r| f(&r.summary)).collect())
            .collect()
    };
    // (row label, the summary's figure, digits)
    type Median = (&'static str, fn(&Summary) -> Option<f64>, usize);
    let medians: [Median; 4] = [
        ("max abs error (cm)", |s| s.control.max_abs_error_cm, 3),
        ("mean abs error (cm)", |s| s.control.mean_abs_error_cm, 4),
        ("IAE per run (cm·s)", |s| s.control.iae_cm_s, 1),
        ("settled at (s)", |s| s.control.settled_at_s, 1),
    ];
    for (label, f, digits) in medians {
        row(
            &mut md,
            label,
            ctrl(f)
                .iter()
                .map(|v| fmt_opt(median(v), digits, ""))
                .collect::<Vec<_>>(),
        );
    }
    row(
        &mut md,
        "runs settled",
        cols.leak_free
            .iter()
            .map(|l| {
                format!(
                    "{}/{}",
                    l.iter()
                        .filter(|r| r.summary.control.settled_at_s.is_some())
                        .count(),
                    l.len()
                )
            })
            .collect::<Vec<_>>(),
    );
    Ok(md)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A plan small enough for a debug build: two controllers, one leak size, one other fault,
    /// short runs.
    fn tiny_plan() -> CampaignPlan {
        CampaignPlan {
            controllers: vec![ControllerKind::Pi, ControllerKind::Onoff],
            leak_pcts: vec![22.0],
            other_faults: vec![(FaultKind::Pump, 0.85)],
            fault_run_s: 400.0,
            onset_base_s: 250.0,
            onset_jitter_s: 50.0,
            leak_free_run_s: 360.0,
            progress: false,
            ..CampaignPlan::default()
        }
    }

    fn tiny_opts(dir: &Path) -> CampaignOptions {
        CampaignOptions {
            out_dir: dir.to_path_buf(),
            seeds: 1,
            leak_free_hours: 0.2,
            threads: 2,
            calibration: None,
            resume: false,
            interrupt: None,
        }
    }

    fn tmpdir(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!(
            "tankbench-campaign-test-{tag}-{}",
            std::process::id()
        ));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn default_plan_has_the_task_run_counts_and_distinct_seeds() {
        let runs = plan_runs(&CampaignPlan::default(), 3, 10.0).unwrap();
        let leak = runs
            .iter()
            .filter(|r| r.kind == RunKind::Fault(FaultKind::Leak))
            .count();
        let free: Vec<&RunSpec> = runs
            .iter()
            .filter(|r| r.kind == RunKind::LeakFree)
            .collect();
        assert_eq!(leak, 4 * 5 * 3);
        assert_eq!(free.len(), 4 * 5);
        assert!(free.iter().all(|r| r.duration_s == 7200.0));
        assert_eq!(runs.len() - leak - free.len(), 4 * 4 * 3);
        let mut seeds: Vec<u64> = runs.iter().map(|r| r.seed).collect();
        seeds.sort_unstable();
        seeds.dedup();
        assert_eq!(seeds.len(), runs.len());
        let mut names: Vec<&str> = runs.iter().map(|r| r.name.as_str()).collect();
        names.sort_unstable();
        names.dedup();
        assert_eq!(names.len(), runs.len());
    }

    #[test]
    fn onsets_are_in_600_to_800_s_and_depend_on_the_seed() {
        let runs = plan_runs(&CampaignPlan::default(), 3, 0.0).unwrap();
        let onsets: Vec<f64> = runs.iter().filter_map(|r| r.onset_s).collect();
        assert_eq!(onsets.len(), runs.len());
        assert!(
            onsets.iter().all(|&t| (600.0..800.0).contains(&t)),
            "{onsets:?}"
        );
        let mut distinct = onsets.clone();
        distinct.sort_by(f64::total_cmp);
        distinct.dedup();
        assert!(
            distinct.len() > runs.len() / 2,
            "jitter barely varies: {distinct:?}"
        );
    }

    #[test]
    fn leak_flow_at_the_setpoint_is_the_requested_share_of_q0() {
        let plant = PlantParams::default();
        let q0 = nominal_inflow_cm3s(&plant, 30.0).unwrap();
        assert!(
            (q0 - 0.25 * (2.0f64 * 980.0 * 15.0).sqrt()).abs() < 1e-9,
            "{q0}"
        );
        for pct in DEFAULT_LEAK_PCTS {
            let a = leak_area_for_pct(pct, q0, 30.0, 980.0);
            let op = Plant::steady_state_with_leak(&plant, 30.0, a).unwrap();
            assert!(
                (op.leak_flow_cm3s / q0 * 100.0 - pct).abs() < 1e-9,
                "{pct}: {}",
                op.leak_flow_cm3s
            );
        }
    }

    #[test]
    fn default_sizes_fall_inside_their_degree_bins_away_from_the_bounds() {
        let b = Calibration::bundled().degrees.lower_pct;
        let got: Vec<&str> = DEFAULT_LEAK_PCTS
            .iter()
            .map(|&p| degree_for_pct(p, &b))
            .collect();
        assert_eq!(got, ["small", "small", "medium", "large", "very_large"]);
        for p in DEFAULT_LEAK_PCTS {
            assert!(
                b.iter()
                    .all(|&x| (p - x).abs() >= 1.5 - 1e-9 && (p - x).abs() >= 0.1 * x),
                "{p} too close to a bound of {b:?}"
            );
        }
    }

    #[test]
    fn leak_free_hours_split_into_two_hour_runs_with_a_shorter_last() {
        let plan = CampaignPlan {
            controllers: vec![ControllerKind::Pi],
            ..CampaignPlan::default()
        };
        let runs = plan_runs(&plan, 0, 5.0).unwrap();
        let d: Vec<f64> = runs.iter().map(|r| r.duration_s).collect();
        assert_eq!(d, [7200.0, 7200.0, 3600.0]);
    }

    #[test]
    fn bad_options_are_input_errors_naming_the_field() {
        let e = plan_runs(&CampaignPlan::default(), 1, -1.0)
            .unwrap_err()
            .to_string();
        assert!(e.contains("leak_free_hours"), "{e}");
        let plan = CampaignPlan {
            onset_base_s: 1400.0,
            ..CampaignPlan::default()
        };
        let e = plan_runs(&plan, 1, 0.0).unwrap_err().to_string();
        assert!(e.contains("onset"), "{e}");
        let plan = CampaignPlan {
            leak_pcts: vec![f64::NAN],
            ..CampaignPlan::default()
        };
        assert!(
            plan_runs(&plan, 1, 0.0)
                .unwrap_err()
                .to_string()
                .contains("leak_pcts")
        );
    }

    #[test]
    fn run_scenarios_validate_and_carry_the_fault() {
        let runs = plan_runs(&CampaignPlan::default(), 1, 2.0).unwrap();
        let rig = RigProfile::bundled();
        let cal = Calibration::bundled();
        for r in &runs {
            let setup = r.setup(&rig, 30.0, &cal).unwrap();
            let s = &setup.scenario;
            assert_eq!(s.seed, r.seed);
            assert_eq!(s.duration_s, r.duration_s);
            match r.kind {
                RunKind::LeakFree => assert!(s.faults.is_empty()),
                RunKind::Fault(k) => {
                    assert_eq!(s.faults.len(), 1);
                    assert_eq!(s.faults[0].kind, k);
                    assert_eq!(s.faults[0].magnitude(), r.magnitude);
                    assert_eq!(Some(s.faults[0].at_s), r.onset_s);
                }
            }
        }
    }

    #[test]
    fn statistics_median_and_nearest_rank_p95() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), Some(2.5));
        assert_eq!(median(&[]), None);
        let v: Vec<f64> = (1..=20).map(f64::from).collect();
        assert_eq!(percentile(&v, 0.95), Some(19.0));
        assert_eq!(percentile(&[5.0], 0.95), Some(5.0));
        assert_eq!(percentile(&[1.0, 2.0, 3.0], 0.95), Some(3.0));
    }

    #[test]
    fn tiny_campaign_writes_one_csv_row_per_run_and_is_deterministic() {
        let plan = tiny_plan();
        let (d1, d2) = (tmpdir("a"), tmpdir("b"));
        let a = run_campaign_with(&tiny_opts(&d1), &plan).unwrap();
        // 2 controllers x (1 leak + 1 pump) + 2 x 0.2 h in 360 s runs (2 each) = 8 runs.
        assert_eq!(a.runs.len(), 8);
        let csv = std::fs::read_to_string(d1.join("campaign.csv")).unwrap();
        assert_eq!(csv, a.csv);
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines.len(), 1 + a.runs.len());
        let ncols = lines[0].split(',').count();
        assert!(
            lines.iter().all(|l| l.split(',').count() == ncols),
            "ragged CSV"
        );
        let jsonl = std::fs::read_to_string(d1.join("runs.jsonl")).unwrap();
        assert_eq!(jsonl.lines().count(), a.runs.len());
        for (line, r) in jsonl.lines().zip(&a.runs) {
            let v: serde_json::Value = serde_json::from_str(line).unwrap();
            assert_eq!(v["scenario"], r.spec.name.as_str());
        }
        let md = std::fs::read_to_string(d1.join("campaign.md")).unwrap();
        assert_eq!(md, a.markdown);
        assert!(
            md.contains("## Targets") && md.contains("## Confusion"),
            "{md}"
        );
        // The runs really ran: every run has its full duration and the leak-free ones no onset.
        for r in &a.runs {
            assert_eq!(r.summary.duration_s, r.spec.duration_s);
            assert!(
                r.summary.frames.values().map(|c| c.recorded).sum::<u64>()
                    > (r.spec.duration_s * 10.0) as u64
            );
            if r.spec.kind == RunKind::LeakFree {
                assert!(r.summary.detections.is_empty());
            }
        }
        // The planned leak is the one the plant's truth frames report (TruthLeak quantum 1e-5 cm^2).
        let leak = a
            .runs
            .iter()
            .find(|r| r.spec.kind == RunKind::Fault(FaultKind::Leak))
            .unwrap();
        let (truth, planned) = (
            leak.summary.estimate.true_leak_area_cm2,
            leak.spec.magnitude,
        );
        assert!(
            (truth - planned).abs() <= 0.6e-5,
            "truth {truth} vs planned {planned}"
        );
        let b = run_campaign_with(
            &CampaignOptions {
                threads: 1,
                ..tiny_opts(&d2)
            },
            &plan,
        )
        .unwrap();
        assert_eq!(a.csv, b.csv, "same options, different table");
        let _ = std::fs::remove_dir_all(&d1);
        let _ = std::fs::remove_dir_all(&d2);
    }

    fn detection(stage: &str, delay_s: f64) -> crate::score::Detection {
        crate::score::Detection {
            stage: stage.into(),
            t_s: 700.0 + delay_s,
            delay_s,
        }
    }

    fn false_alarm(stage: &str) -> crate::score::FalseAlarm {
        crate::score::FalseAlarm {
            stage: stage.into(),
            t_s: 100.0,
        }
    }

    /// Hand-built summaries with known outcomes: the table must say exactly what they hold.
    #[test]
    fn table_cells_follow_hand_built_summaries() {
        let plan = CampaignPlan {
            controllers: vec![ControllerKind::Pi],
            leak_pcts: vec![10.0, 45.0],
            other_faults: vec![(FaultKind::Pump, 0.85)],
            progress: false,
            ..CampaignPlan::default()
        };
        let specs = plan_runs(&plan, 1, 2.0).unwrap();
        assert_eq!(specs.len(), 4);
        let cal = Calibration::bundled();
        let runs: Vec<RunResult> = specs
            .into_iter()
            .map(|spec| {
                let mut s = Summary::default();
                match (spec.kind, spec.leak_pct) {
                    // 10 %: the fusion jumped to leak_isolated_sized (no leak_detected edge).
                    (RunKind::Fault(FaultKind::Leak), Some(10.0)) => {
                        s.detections = vec![
                            detection("slope", 5.0),
                            detection("leak_isolated_sized", 30.0),
                        ];
                        s.estimate.leak_area_cm2 = 1.05 * spec.magnitude;
                        s.estimate.degree = "medium".into();
                        s.estimate.isolated_fault = "tank_leak".into();
                    }
                    // 45 %: detected at 2 s, area 20 % off, degree wrong.
                    (RunKind::Fault(FaultKind::Leak), _) => {
                        s.detections =
                            vec![detection("cusum", 2.0), detection("leak_detected", 2.0)];
                        s.estimate.leak_area_cm2 = 1.2 * spec.magnitude;
                        s.estimate.degree = "large".into();
                        s.estimate.isolated_fault = "tank_leak".into();
                    }
                    (RunKind::LeakFree, _) => {
                        s.false_alarms = vec![false_alarm("ekf"), false_alarm("other_fault")];
                        s.estimate.isolated_fault = "pump".into();
                    }
                    _ => s.estimate.isolated_fault = "level_sensor".into(),
                }
                RunResult { spec, summary: s }
            })
            .collect();
        let opts = tiny_opts(Path::new("unused"));
        let md = markdown(
            &plan,
            &CampaignOptions {
                leak_free_hours: 2.0,
                ..opts
            },
            &cal,
            &runs,
            1.0,
            1,
        )
        .unwrap();
        let line = |start: &str| -> String {
            md.lines()
                .find(|l| l.starts_with(start))
                .unwrap_or_else(|| panic!("no row {start:?} in\n{md}"))
                .to_string()
        };
        assert!(
            line("| 0 declared false alarms")
                .contains("**MISS** 1 in 2.0 h, 1 over (all edges: 2)"),
            "{md}"
        );
        assert!(line("| every leak").contains("PASS 100.0 % (2/2)"), "{md}");
        // Nearest-rank p95 of {2, 30} is 30.
        assert!(
            line("| p95 delay").contains("PASS 30.0 s (30.0 s to spare)"),
            "{md}"
        );
        assert!(
            line("| leak area within 10 %")
                .contains("**MISS** 50.0 % within 10 % (1/2), 50.0 pts short"),
            "{md}"
        );
        assert!(
            line("| degree right ≥ 95 %").contains("**MISS** 50.0 % (1/2), 45.0 pts short"),
            "{md}"
        );
        assert!(
            line("| isolation ≥ 95 %: leak").contains("PASS 100.0 % (2/2)"),
            "{md}"
        );
        assert!(
            line("| isolation ≥ 95 %: pump").contains("**MISS** 0.0 % (0/1)"),
            "{md}"
        );
        assert!(
            line("| **reached leak_detected**").contains("100 %, 16.0 / 30.0"),
            "{md}"
        );
        assert!(
            line("| leak_detected |").contains("50 %, 2.0 / 2.0"),
            "{md}"
        );
        // The detection table has its ekf row first (0 %), then the false-alarm table's.
        assert!(md.lines().any(|l| l == "| ekf | 0.50 (1) |"), "{md}");
        // Confusion rows (the other-faults table also has a "pump" row).
        assert!(
            md.lines()
                .any(|l| l == "| pump | 0 | 0 | **0** | 1 | 0 | 0 |"),
            "{md}"
        );
        assert!(
            md.lines()
                .any(|l| l == "| pump | any 0/1 –; other_fault 0/1 – |"),
            "{md}"
        );
        assert_eq!(
            line("| leak_free |"),
            "| leak_free | **0** | 0 | 1 | 0 | 0 | 0 |"
        );
        let csv = csv_table(&runs, &cal);
        let rows: Vec<Vec<&str>> = csv.lines().map(|l| l.split(',').collect()).collect();
        let col = |name: &str| rows[0].iter().position(|h| *h == name).unwrap();
        assert_eq!(rows.len(), 5);
        assert_eq!(rows[1][col("delay_reached_leak_detected_s")], "30");
        assert_eq!(rows[1][col("delay_leak_detected_s")], "");
        assert_eq!(rows[1][col("true_degree")], "medium");
        assert_eq!(rows[2][col("degree_right")], "false");
        assert_eq!(rows[3][col("false_alarms_declared")], "1");
        assert_eq!(rows[4][col("isolation_right")], "false");
    }

    /// Issue 9: an interrupted campaign kept nothing. Each run's summary is now appended to
    /// runs.jsonl as it finishes, and `--resume` runs only the missing ones (a line cut by a
    /// kill runs again): the resumed campaign's tables equal an uninterrupted one's.
    #[test]
    fn a_resumed_campaign_keeps_the_finished_runs_and_runs_only_the_rest() {
        let plan = tiny_plan();
        let (d1, d2) = (tmpdir("whole"), tmpdir("resumed"));
        let whole = run_campaign_with(&tiny_opts(&d1), &plan).unwrap();
        let lines: Vec<String> = std::fs::read_to_string(d1.join(RUNS_JSONL))
            .unwrap()
            .lines()
            .map(String::from)
            .collect();
        // d2: the plan record and three finished runs (one of them marked, to see it kept
        // rather than run again), then a line cut by a kill.
        std::fs::create_dir_all(&d2).unwrap();
        std::fs::copy(d1.join(CAMPAIGN_PLAN_JSON), d2.join(CAMPAIGN_PLAN_JSON)).unwrap();
        let mut marked: Summary = serde_json::from_str(&lines[1]).unwrap();
        marked
            .warnings
            .push("kept from before the interruption".into());
        let mut log = format!(
            "{}\n{}\n{}\n",
            lines[0],
            serde_json::to_string(&marked).unwrap(),
            lines[2]
        );
        log.push_str(&lines[3][..lines[3].len() / 2]);
        std::fs::write(d2.join(RUNS_JSONL), log).unwrap();
        let resumed = run_campaign_with(
            &CampaignOptions {
                resume: true,
                ..tiny_opts(&d2)
            },
            &plan,
        )
        .unwrap();
        assert_eq!(resumed.runs.len(), whole.runs.len());
        let kept = &resumed.runs[1].summary;
        assert_eq!(
            kept.warnings.last().map(String::as_str),
            Some("kept from before the interruption")
        );
        marked.warnings.pop();
        assert_eq!(marked, whole.runs[1].summary);
        for (a, b) in whole
            .runs
            .iter()
            .zip(&resumed.runs)
            .filter(|(a, _)| a.spec.name != whole.runs[1].spec.name)
        {
            assert_eq!(a.summary, b.summary, "{}", a.spec.name);
        }
        let jsonl = std::fs::read_to_string(d2.join(RUNS_JSONL)).unwrap();
        assert_eq!(jsonl.lines().count(), whole.runs.len());

        // Other options than the campaign's: refused, nothing touched.
        let e = run_campaign_with(
            &CampaignOptions {
                resume: true,
                seeds: 2,
                ..tiny_opts(&d2)
            },
            &plan,
        )
        .unwrap_err();
        assert!(e.chain().any(|c| c.is::<InputError>()), "{e:#}");
        assert!(format!("{e:#}").contains("other runs"), "{e:#}");
        let _ = std::fs::remove_dir_all(&d1);
        let _ = std::fs::remove_dir_all(&d2);
    }

    /// An interrupt stops the campaign: it says how many runs finished, writes no tables,
    /// and a fresh (not resumed) campaign in the same directory first removes the previous
    /// campaign's files.
    #[test]
    fn an_interrupted_campaign_keeps_its_log_and_writes_no_tables() {
        let plan = tiny_plan();
        let d = tmpdir("interrupted");
        run_campaign_with(&tiny_opts(&d), &plan).unwrap();
        assert!(d.join("campaign.md").exists());
        let i = Interrupt::new();
        i.trigger(15);
        let e = run_campaign_with(
            &CampaignOptions {
                interrupt: Some(i),
                ..tiny_opts(&d)
            },
            &plan,
        )
        .unwrap_err();
        let ci = e.downcast_ref::<CampaignInterrupted>().unwrap();
        assert_eq!((ci.done, ci.total, ci.exit_code), (0, 8, 143));
        assert!(ci.to_string().contains("--resume"), "{ci}");
        for f in ["campaign.md", "campaign.csv", "campaign.html"] {
            assert!(
                !d.join(f).exists(),
                "{f} of the previous campaign left beside a new log"
            );
        }
        assert!(d.join(CAMPAIGN_PLAN_JSON).exists());
        let r = run_campaign_with(
            &CampaignOptions {
                resume: true,
                ..tiny_opts(&d)
            },
            &plan,
        )
        .unwrap();
        assert_eq!(r.runs.len(), 8);
        let _ = std::fs::remove_dir_all(&d);
    }
}
