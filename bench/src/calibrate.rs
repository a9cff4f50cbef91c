//! `bench calibrate`: identify the leak-free rig from a leak-free run (a scenario, run
//! lockstep, or a recording), measure how well each quantity is known, check that the data
//! can pin the model and hold no fault, and write the calibration the diag node loads.
//!
//! Everything comes from the frames that crossed the bus (so a real rig's recording works the
//! same), turned into aligned samples by [`SampleAligner`] (the one place that turns frames
//! into H1, H2, Qi and the pump command, through the rig's roles). Two streaming passes over the samples keep
//! the memory flat whatever the length of the recording (fixed-size sums, one window buffer,
//! window records merged pairwise past a cap); the time is linear in the samples, with a
//! bounded cost per sample.
//!
//! ## Pass 1
//! 1. The sample period as measured (median spacing) against the configured one; gaps.
//! 2. The operating range covered after settling (from 60 s after H1 first reached the
//!    setpoint), the pump steps (the excitation).
//! 3. R (eq. 11): the level noise from second differences, per block, robustly
//!    ([`diag_node::diagnosis::noise`], the same estimator the running rig check uses).
//! 4. The mass balances over disjoint windows of 20 s (exact for any trajectory: quarter-mean
//!    level changes, flows integrated over exactly the matching intervals, as stage 2 does):
//!    - tank 1 (eq. 3): `Qi - A1 dH1/dt = C_db sqrt(2g(H1-H2))` gives C_db;
//!    - tank 2 (eq. 4): `A2 dH2/dt + C_do sqrt(2g H2) = C_db sqrt(2g(H1-H2))` gives C_do
//!      (with tank 1's C_db), and on its own (levels only) C_db again;
//!    - tank 1 with its area free: the area the data give against the declared one.
//!
//!    Tank 2's own C_db does not move with a leak in tank 1 or a flow-sensor offset; tank 1's
//!    does. Their difference times the link regressor is the outflow of tank 1 that tank 2 does
//!    not receive: the leak-in-the-data check, whatever the scenario or metadata say.
//! 5. The flow model u -> Qi (eq. 21): ARX fits of every candidate order and delay from
//!    streaming lagged moments, the AIC and the pole locations (Sections V and VII).
//!
//! ## Pass 2 (needs the models of pass 1)
//! 6. The flow noise: second differences of `Qi - Qi_model(u)` (the pump's own response
//!    removed), the same estimator as the running rig check.
//! 7. theta0 of stage 4 (output-error b, c on the filtered input) and the delivered flow at
//!    the operating point with its standard error.
//! 8. Q (eq. 10): the Kalman process-noise scale that maximises the innovation likelihood of
//!    stage 3 over the data, and the long-run variance of its normalised level residual.
//! 9. Stage 2 itself over the data: the measured spread of its excess against the predicted.
//!
//! ## Standard errors
//! By batch means: the windows (and samples) are cut into up to 30 contiguous batches, each
//! batch gives its own estimate, and the standard error is their standard deviation over the
//! square root of their number. It carries the noise and any misfit that varies over the run,
//! and needs no model of the noise's correlation.
//!
//! ## Refusals (exit 2, with what to do)
//! Another sample spacing than configured; H1 never at the setpoint; too short after settling;
//! the pump not excited (too few command steps or a flow model it cannot pin); tank 2 not
//! excited enough to rule out a leak in the data; a leak (or flow-sensor offset) in the data;
//! a declared tank area the data contradict.

use std::path::Path;

use anyhow::Context;
use diag_node::control::{ControllerConfig, ControllerKind};
use diag_node::diagnosis::calibration::{
    AicEntry, ArxModel, CALIBRATION_FORMAT, Calibration, DataRecord, DegreeBounds, FitReport,
    NoiseLevels, RigKnowledge, RlsTheta0, Uncertainty, Verdict, default_thresholds,
};
use diag_node::diagnosis::noise::{FlowModelSim, NoiseEstimator};
use diag_node::diagnosis::{Sample, kalman_stage::KalmanStage, slope::SlopeCheck};
use diag_node::estimation::arx::{self, ArxMoments, ArxOrder};
use tankbench_dbc::TimedFrame;
use tankbench_dbc::roles::ResolvedRoles;
use tankbench_rig::{Scenario, Setup};

use crate::recorded::{self, RecordedOverrides};
use crate::session::InputError;

/// One aligned sample of a run: what the diagnosis sees.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CalSample {
    /// Time since the first sample, s.
    pub t_s: f64,
    pub h1_cm: f64,
    pub h2_cm: f64,
    pub qi_cm3s: f64,
    /// The command sent in reaction to the sample, %.
    pub u_pct: f64,
}

/// A sample being assembled: the H1 frame's time, H1, H2, the level counter, Qi.
#[derive(Clone, Copy, Debug)]
struct OpenSample {
    t_ns: u64,
    h1_cm: f64,
    h2_cm: f64,
    level_seq: Option<f64>,
    qi_cm3s: Option<f64>,
}

/// Assembles samples from frames in bus order, through the rig's roles: the frame carrying H1
/// opens a sample (with H2 and the level counter if they share its message), the inflow of
/// the same sample completes it (same counter when both counters are bound, else within half
/// a period), and the next pump command closes it. Incomplete samples are dropped (never
/// patched with stale values); a rig without H2 gives NaN for H2. Times are relative to the
/// first sample (recordings carry epoch timestamps).
#[derive(Clone, Debug)]
pub struct SampleAligner {
    roles: ResolvedRoles,
    half_period_ns: u64,
    t0_ns: Option<u64>,
    open: Option<OpenSample>,
}

impl SampleAligner {
    /// An aligner for the rig whose roles are `roles`, sampled every `period_s`.
    pub fn new(roles: &ResolvedRoles, period_s: f64) -> Self {
        SampleAligner {
            roles: roles.clone(),
            half_period_ns: (period_s * 0.5e9) as u64,
            t0_ns: None,
            open: None,
        }
    }

    /// Feed one frame; returns the sample it completes, if any.
    pub fn push(&mut self, tf: &TimedFrame) -> Option<CalSample> {
        let f = &tf.frame;
        if f.rtr || f.error {
            return None;
        }
        let r = &self.roles;
        let read = |b: Option<&tankbench_dbc::roles::Bound>| b.and_then(|b| b.read(f)?.ok());
        if let Some(Ok(h1_cm)) = r.h1_cm.read(f) {
            self.open = Some(OpenSample {
                t_ns: tf.t_ns,
                h1_cm,
                h2_cm: read(r.h2_cm.as_ref()).unwrap_or(f64::NAN),
                level_seq: read(r.level_seq.as_ref()),
                qi_cm3s: read(r.qi_cm3s.as_ref()),
            });
            return None;
        }
        if r.is_command(f) {
            let u_pct = read(Some(&r.pump_cmd_pct))?;
            let o = self.open.take()?;
            let qi_cm3s = o.qi_cm3s?;
            let t0 = *self.t0_ns.get_or_insert(o.t_ns);
            return Some(CalSample {
                t_s: o.t_ns.saturating_sub(t0) as f64 * 1e-9,
                h1_cm: o.h1_cm,
                h2_cm: o.h2_cm,
                qi_cm3s,
                u_pct,
            });
        }
        let half = self.half_period_ns;
        if let Some(o) = self.open.as_mut() {
            if let Some(qi) = read(r.qi_cm3s.as_ref()) {
                let same = match (o.level_seq, read(r.flow_seq.as_ref())) {
                    (Some(a), Some(b)) => a == b,
                    _ => tf.t_ns.abs_diff(o.t_ns) <= half,
                };
                if same {
                    o.qi_cm3s = Some(qi);
                }
            }
            if let Some(h2) = read(r.h2_cm.as_ref())
                && tf.t_ns.abs_diff(o.t_ns) <= half
            {
                o.h2_cm = h2;
            }
        }
        None
    }
}

/// What the calibration is told about the rig: its construction (the declared geometry) and
/// how the run was made. Everything else is identified.
#[derive(Clone, Debug, PartialEq)]
pub struct RigDeclaration {
    pub single_tank: bool,
    pub area1_cm2: f64,
    pub area2_cm2: f64,
    pub height1_cm: f64,
    pub height2_cm: f64,
    pub g_cm_s2: f64,
    /// The configured sample period, s.
    pub period_s: f64,
    /// The run's setpoint, cm.
    pub setpoint_cm: f64,
    /// The run's controller, when known.
    pub controller: Option<ControllerKind>,
}

impl RigDeclaration {
    /// From a scenario's `[plant]`, `[sensors]` and `[controller]`.
    pub fn from_scenario(s: &Scenario) -> Self {
        RigDeclaration {
            single_tank: matches!(
                s.plant.config,
                plant_emulator::model::TankConfig::SingleTank
            ),
            area1_cm2: s.plant.area1_cm2,
            area2_cm2: s.plant.area2_cm2,
            height1_cm: s.plant.height1_cm,
            height2_cm: s.plant.height2_cm,
            g_cm_s2: s.plant.g_cm_s2,
            period_s: s.sensors.period_ms as f64 / 1000.0,
            setpoint_cm: s.controller.setpoint_cm,
            controller: Some(s.controller.kind),
        }
    }
}

/// Where the samples come from; every pass reads them again (memory stays flat).
pub enum SampleSource<'a> {
    /// A scenario's setup, run lockstep with a control-only diag node (deterministic: every
    /// pass sees the same frames).
    Scenario(&'a Setup),
    /// A recording of the rig whose roles are given.
    Recording(&'a Path, &'a ResolvedRoles),
    /// Frames in memory (tests) of the rig whose roles are given.
    Frames(&'a [TimedFrame], &'a ResolvedRoles),
}

impl SampleSource<'_> {
    /// Feed every sample to `f`, in order.
    pub fn for_each(&self, period_s: f64, f: &mut dyn FnMut(&CalSample)) -> anyhow::Result<()> {
        match self {
            SampleSource::Scenario(setup) => {
                let mut aligner = SampleAligner::new(&setup.rig().resolved, period_s);
                crate::session::run_session_with(
                    setup,
                    &crate::session::SessionOptions {
                        progress: true,
                        ..Default::default()
                    },
                    &mut |t_ns, frame| {
                        let tf = TimedFrame {
                            t_ns,
                            frame: *frame,
                        };
                        if let Some(s) = aligner.push(&tf) {
                            f(&s);
                        }
                    },
                )
                .context("running the calibration run")?;
            }
            SampleSource::Recording(path, roles) => {
                let mut aligner = SampleAligner::new(roles, period_s);
                let reader = crate::recording::read_session(path)
                    .with_context(|| format!("reading {}", path.display()))?;
                let mut frames = reader.frames();
                let mut bar = crate::progress::Progress::bytes(
                    frames.progress().1,
                    format!("reading {}", path.display()),
                    true,
                );
                let mut n = 0u64;
                while let Some(tf) = frames.next() {
                    let tf = tf.with_context(|| format!("reading frames of {}", path.display()))?;
                    if let Some(s) = aligner.push(&tf) {
                        f(&s);
                    }
                    n += 1;
                    if n.is_multiple_of(4096) {
                        bar.set_position(frames.progress().0);
                    }
                }
                bar.finish();
            }
            SampleSource::Frames(frames, roles) => {
                let mut aligner = SampleAligner::new(roles, period_s);
                for tf in frames.iter() {
                    if let Some(s) = aligner.push(tf) {
                        f(&s);
                    }
                }
            }
        }
        Ok(())
    }
}

/// The leak-free operating part of a run starts this long after H1 first reached the setpoint.
pub const SETTLE_S: f64 = 60.0;
/// Least settled duration a calibration accepts, s.
pub const MIN_SETTLED_S: f64 = 900.0;
/// Mass-balance window, s (stage 2's).
pub const WINDOW_S: f64 = 20.0;
/// Window records kept before adjacent ones are merged (memory bound).
const MAX_WINDOWS: usize = 4096;
/// Batches of the batch-means standard errors.
const MAX_BATCHES: usize = 30;
/// Command steps larger than this (percentage points) count as pump excitation.
const STEP_PCT: f64 = 20.0;

/// One mass-balance window: integrals over the matched intervals and the level changes.
#[derive(Clone, Copy, Debug, Default)]
struct WindowRec {
    /// Span of the level change, s.
    span: f64,
    /// Integrals over the span (cm^3 and cm^3/s * s of the regressors).
    q: f64,
    x1: f64,
    x2: f64,
    x3: f64,
    /// Level changes (quarter means), cm.
    d1: f64,
    d2: f64,
}

impl WindowRec {
    fn merge(self, o: WindowRec) -> WindowRec {
        WindowRec {
            span: self.span + o.span,
            q: self.q + o.q,
            x1: self.x1 + o.x1,
            x2: self.x2 + o.x2,
            x3: self.x3 + o.x3,
            d1: self.d1 + o.d1,
            d2: self.d2 + o.d2,
        }
    }
}

/// Builds the windows from consecutive samples.
struct WindowBuilder {
    n: usize,
    q: usize,
    weights: Vec<f64>,
    buf: Vec<CalSample>,
    period_s: f64,
    two_g: f64,
    windows: Vec<WindowRec>,
    merged: u32,
}

impl WindowBuilder {
    fn new(period_s: f64, g: f64) -> Self {
        let n = ((WINDOW_S / period_s).round() as usize).max(8);
        let q = n / 4;
        let s = n - q;
        // w(j) = #{i in [0, q): i <= j < i + s}, interval j..j+1 (stage 2's weights).
        let weights = (0..n - 1)
            .map(|j| {
                let lo = (j + 1).saturating_sub(s);
                let hi = j.min(q - 1);
                if hi < lo { 0.0 } else { (hi - lo + 1) as f64 }
            })
            .collect();
        WindowBuilder {
            n,
            q,
            weights,
            buf: Vec::with_capacity(n),
            period_s,
            two_g: 2.0 * g,
            windows: Vec::new(),
            merged: 0,
        }
    }

    fn break_history(&mut self) {
        self.buf.clear();
    }

    fn push(&mut self, s: &CalSample) {
        self.buf.push(*s);
        if self.buf.len() < self.n {
            return;
        }
        let (n, q) = (self.n, self.q);
        let tg = self.two_g;
        let b = &self.buf;
        let link = |s: &CalSample| {
            let dh = s.h1_cm - s.h2_cm;
            dh.signum() * (tg * dh.abs()).sqrt()
        };
        let out2 = |s: &CalSample| (tg * s.h2_cm.max(0.0)).sqrt();
        let root1 = |s: &CalSample| (tg * s.h1_cm.max(0.0)).sqrt();
        let scale = 0.5 * self.period_s / q as f64;
        let mut r = WindowRec {
            span: (n - q) as f64 * self.period_s,
            ..Default::default()
        };
        for (j, w) in self.weights.iter().enumerate() {
            if *w == 0.0 {
                continue;
            }
            let (a, c) = (&b[j], &b[j + 1]);
            r.q += w * (a.qi_cm3s + c.qi_cm3s);
            r.x1 += w * (link(a) + link(c));
            r.x2 += w * (out2(a) + out2(c));
            r.x3 += w * (root1(a) + root1(c));
        }
        r.q *= scale;
        r.x1 *= scale;
        r.x2 *= scale;
        r.x3 *= scale;
        let inv_q = 1.0 / q as f64;
        let s0 = n - q;
        r.d1 = (b[s0..].iter().map(|s| s.h1_cm).sum::<f64>()
            - b[..q].iter().map(|s| s.h1_cm).sum::<f64>())
            * inv_q;
        r.d2 = (b[s0..].iter().map(|s| s.h2_cm).sum::<f64>()
            - b[..q].iter().map(|s| s.h2_cm).sum::<f64>())
            * inv_q;
        self.buf.clear();
        self.windows.push(r);
        if self.windows.len() >= MAX_WINDOWS {
            // Merge adjacent pairs: the sums add exactly.
            let merged: Vec<WindowRec> = self
                .windows
                .chunks(2)
                .map(|c| if c.len() == 2 { c[0].merge(c[1]) } else { c[0] })
                .collect();
            self.windows = merged;
            self.merged += 1;
        }
    }
}

/// Contiguous batches of `n` items: up to [`MAX_BATCHES`], at least 2 items each.
fn batches(n: usize) -> Vec<std::ops::Range<usize>> {
    let b = (n / 2).clamp(1, MAX_BATCHES);
    (0..b).map(|i| (i * n / b)..((i + 1) * n / b)).collect()
}

/// Which windows an estimator uses (by index).
type Keep<'a> = &'a dyn Fn(usize) -> bool;

/// Delete-one-batch jackknife replicates of an estimator `f` over `n` items cut into
/// contiguous batches: `f` is given which items to use. Each replicate uses all but one
/// batch, so an estimator that is ill-conditioned on one batch alone (tank 2's own C_db) is
/// judged at nearly the full data's conditioning.
fn jackknife(n: usize, f: &dyn Fn(Keep<'_>) -> f64) -> Vec<f64> {
    batches(n)
        .iter()
        .map(|r| f(&|i: usize| !r.contains(&i)))
        .collect()
}

/// Jackknife covariance of two replicate sets: `(B-1)/B sum (a_b - mean a)(c_b - mean c)`.
fn jack_cov(a: &[f64], c: &[f64]) -> f64 {
    let b = a.len().min(c.len());
    if b < 2 {
        return f64::NAN;
    }
    let ma = a.iter().sum::<f64>() / b as f64;
    let mc = c.iter().sum::<f64>() / b as f64;
    let s: f64 = a.iter().zip(c).map(|(x, y)| (x - ma) * (y - mc)).sum();
    (b as f64 - 1.0) / b as f64 * s
}

/// Jackknife standard error of a replicate set.
fn jack_se(a: &[f64]) -> f64 {
    jack_cov(a, a).max(0.0).sqrt()
}

/// Per-window averages of a window (regressors and balances over its span).
#[derive(Clone, Copy, Debug)]
struct WinAvg {
    span: f64,
    x1: f64,
    x2: f64,
    /// Tank 1: Qi - A1 dH1/dt.
    y1: f64,
    /// Tank 2: A2 dH2/dt.
    y2: f64,
    qm: f64,
    dh1: f64,
}

fn averages(w: &WindowRec, a1: f64, a2: f64) -> WinAvg {
    let s = w.span;
    WinAvg {
        span: s,
        x1: w.x1 / s,
        x2: w.x2 / s,
        y1: (w.q - a1 * w.d1) / s,
        y2: a2 * w.d2 / s,
        qm: w.q / s,
        dh1: w.d1 / s,
    }
}

/// Solve the symmetric 2x2 system [[a, b], [b, d]] x = [u, v] (NaN when singular).
fn solve2(a: f64, b: f64, d: f64, u: f64, v: f64) -> (f64, f64) {
    let det = a * d - b * b;
    if det.is_nan() || det.abs() <= 1e-12 * (a * d).abs().max(1e-300) {
        (f64::NAN, f64::NAN)
    } else {
        ((d * u - b * v) / det, (a * v - b * u) / det)
    }
}

/// The windows `keep` selects.
fn kept<'a>(w: &'a [WinAvg], keep: Keep<'a>) -> impl Iterator<Item = &'a WinAvg> + 'a {
    w.iter()
        .enumerate()
        .filter(|(i, _)| keep(*i))
        .map(|(_, r)| r)
}

/// Tank 1 (eq. 3) through the origin: y1 = C_db x1.
fn tank1_c_db(w: &[WinAvg], keep: Keep<'_>) -> f64 {
    let (mut xx, mut xy) = (0.0, 0.0);
    for r in kept(w, keep) {
        xx += r.span * r.x1 * r.x1;
        xy += r.span * r.x1 * r.y1;
    }
    xy / xx
}

/// Tank 2 (eq. 4) on its own, levels only: y2 = C_db x1 - C_do x2; returns C_db.
fn tank2_c_db(w: &[WinAvg], keep: Keep<'_>) -> f64 {
    let (mut a11, mut a12, mut a22, mut b1, mut b2) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for r in kept(w, keep) {
        let s = r.span;
        a11 += s * r.x1 * r.x1;
        a12 -= s * r.x1 * r.x2;
        a22 += s * r.x2 * r.x2;
        b1 += s * r.x1 * r.y2;
        b2 -= s * r.x2 * r.y2;
    }
    solve2(a11, a12, a22, b1, b2).0
}

/// C_do with a given C_db (tank 2's balance): C_do x2 = C_db x1 - y2.
fn c_do_given(w: &[WinAvg], c_db: f64, keep: Keep<'_>) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for r in kept(w, keep) {
        num += r.span * r.x2 * (c_db * r.x1 - r.y2);
        den += r.span * r.x2 * r.x2;
    }
    num / den
}

/// Tank 1 with its area free: mean Qi = C_db x1 + A1 dH1/dt (single tank: C_db = 0).
fn area1_fit(w: &[WinAvg], single: bool, keep: Keep<'_>) -> f64 {
    let (mut c11, mut c12, mut c22, mut e1, mut e2) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for r in kept(w, keep) {
        let s = r.span;
        c11 += s * r.x1 * r.x1;
        c12 += s * r.x1 * r.dh1;
        c22 += s * r.dh1 * r.dh1;
        e1 += s * r.x1 * r.qm;
        e2 += s * r.dh1 * r.qm;
    }
    if single {
        if c22 > 0.0 { e2 / c22 } else { f64::NAN }
    } else {
        solve2(c11, c12, c22, e1, e2).1
    }
}

/// The mean of tank 1's balance (single tank: any outflow is extra).
fn mean_y1(w: &[WinAvg], keep: Keep<'_>) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for r in kept(w, keep) {
        num += r.span * r.y1;
        den += r.span;
    }
    num / den
}

/// Pass 1: everything that needs only the samples.
struct Pass1 {
    decl: RigDeclaration,
    dt_hist: std::collections::BTreeMap<u64, u64>,
    last_t: Option<f64>,
    last_u: Option<f64>,
    samples: u64,
    gaps: u64,
    t_end: f64,
    reached_s: Option<f64>,
    settled_samples: u64,
    pump_steps: u64,
    ranges: [[f64; 2]; 4],
    level1: NoiseEstimator,
    level2: NoiseEstimator,
    windows: WindowBuilder,
    all_windows: WindowBuilder,
    flow: ArxMoments,
    d_max: usize,
}

impl Pass1 {
    fn new(decl: &RigDeclaration) -> Self {
        let d_max = ((4.0 / decl.period_s).ceil() as usize).clamp(5, 100);
        Pass1 {
            decl: decl.clone(),
            dt_hist: Default::default(),
            last_t: None,
            last_u: None,
            samples: 0,
            gaps: 0,
            t_end: 0.0,
            reached_s: None,
            settled_samples: 0,
            pump_steps: 0,
            ranges: [[f64::INFINITY, f64::NEG_INFINITY]; 4],
            level1: NoiseEstimator::new(),
            level2: NoiseEstimator::new(),
            windows: WindowBuilder::new(decl.period_s, decl.g_cm_s2),
            all_windows: WindowBuilder::new(decl.period_s, decl.g_cm_s2),
            flow: ArxMoments::new(3, d_max + 2),
            d_max,
        }
    }

    fn sample(&mut self, s: &CalSample) {
        // A single-tank rig needs no H2 (tank 2 only drains): a rig without its sensor is fine.
        let finite = s.h1_cm.is_finite()
            && (self.decl.single_tank || s.h2_cm.is_finite())
            && s.qi_cm3s.is_finite()
            && s.u_pct.is_finite();
        if !finite {
            self.break_history();
            return;
        }
        if let Some(t) = self.last_t {
            let dt = s.t_s - t;
            // Spacing in 0.1 ms bins, up to 10 s.
            let bin = (dt * 1e4).round().clamp(0.0, 1e5) as u64;
            *self.dt_hist.entry(bin).or_insert(0) += 1;
            if dt > 1.5 * self.decl.period_s {
                self.gaps += 1;
                self.break_history();
            }
        }
        self.last_t = Some(s.t_s);
        self.t_end = s.t_s;
        self.samples += 1;
        if let Some(u0) = self.last_u
            && (s.u_pct - u0).abs() > STEP_PCT
        {
            self.pump_steps += 1;
        }
        self.last_u = Some(s.u_pct);
        self.flow.push(s.qi_cm3s, s.u_pct);
        self.all_windows.push(s);
        if self.reached_s.is_none() && s.h1_cm >= self.decl.setpoint_cm - 0.5 {
            self.reached_s = Some(s.t_s);
        }
        let settled = self.reached_s.is_some_and(|t| s.t_s >= t + SETTLE_S);
        if !settled {
            return;
        }
        self.settled_samples += 1;
        for (r, v) in self
            .ranges
            .iter_mut()
            .zip([s.h1_cm, s.h2_cm, s.qi_cm3s, s.u_pct])
        {
            r[0] = r[0].min(v);
            r[1] = r[1].max(v);
        }
        self.level1.push(s.h1_cm);
        if !self.decl.single_tank {
            self.level2.push(s.h2_cm);
        }
        self.windows.push(s);
    }

    fn break_history(&mut self) {
        self.flow.break_history();
        self.level1.break_history();
        self.level2.break_history();
        self.windows.break_history();
        self.all_windows.break_history();
        self.last_u = None;
    }

    fn median_period(&self) -> f64 {
        let total: u64 = self.dt_hist.values().sum();
        let mut seen = 0;
        for (&bin, &n) in &self.dt_hist {
            seen += n;
            if 2 * seen >= total {
                return bin as f64 * 1e-4;
            }
        }
        f64::NAN
    }
}

/// What `bench calibrate` identified, with the report it prints.
pub struct CalibrationResult {
    pub calibration: Calibration,
    pub samples: usize,
    /// The human-readable report (parameters with standard errors, excitation, fit, verdict).
    pub report: String,
}

/// A refusal: the data cannot give a trustworthy calibration (exit code 2).
fn refuse(source: &str, why: String) -> anyhow::Error {
    InputError::Other(format!("{source}: calibration refused: {why}")).into()
}

/// Identify a calibration from the leak-free data of `src`.
pub fn identify(
    src: &SampleSource<'_>,
    source: &str,
    decl: &RigDeclaration,
) -> anyhow::Result<CalibrationResult> {
    // ---- Pass 1.
    let mut p1 = Pass1::new(decl);
    src.for_each(decl.period_s, &mut |s| p1.sample(s))?;
    let period = decl.period_s;
    if p1.samples < 100 {
        return Err(refuse(
            source,
            format!(
                "{} complete samples (H1, H2, Qi and the pump command of one period); record a leak-free on/off run of at least {} s",
                p1.samples,
                MIN_SETTLED_S * 2.0
            ),
        ));
    }
    let measured_period = p1.median_period();
    if measured_period.is_nan() || (measured_period / period - 1.0).abs() > 0.02 {
        return Err(refuse(
            source,
            format!(
                "the samples are {:.1} ms apart but the configured period is {:.1} ms: give the rig's real period ([sensors] period_ms)",
                measured_period * 1e3,
                period * 1e3
            ),
        ));
    }
    let Some(reached) = p1.reached_s else {
        return Err(refuse(
            source,
            format!(
                "H1 never reached the setpoint {} cm; run the calibration at a setpoint the pump can reach",
                decl.setpoint_cm
            ),
        ));
    };
    let settled_s = p1.settled_samples as f64 * period;
    if settled_s < MIN_SETTLED_S {
        return Err(refuse(
            source,
            format!(
                "only {settled_s:.0} s of data after the level settled (H1 reached the setpoint at {reached:.0} s, plus {SETTLE_S} s); record a leak-free on/off run with at least {MIN_SETTLED_S} s after that"
            ),
        ));
    }
    let single = decl.single_tank;
    let min_steps = if single { 1 } else { 10 };
    if p1.pump_steps < min_steps {
        return Err(refuse(
            source,
            format!(
                "the pump was not excited: {} command steps larger than {STEP_PCT} % (at least {min_steps} needed); calibrate from an on/off run ([controller] kind = \"onoff\")",
                p1.pump_steps
            ),
        ));
    }
    let mut notes = Vec::new();
    // Flow model (eq. 21) and the AIC table.
    let grid = arx::ArxGrid {
        na: vec![1, 2, 3],
        nb: vec![1, 2, 3],
        d: (1..=p1.d_max).collect(),
    };
    let mut table = arx::select_order_from(&p1.flow, &grid, true, &arx::PoleCheck::default());
    reject_negative_poles(&mut table);
    let Some(best) = table.best_row().cloned() else {
        return Err(refuse(
            source,
            "no flow model order passed the pole check: the pump was not excited enough; calibrate from an on/off run".into(),
        ));
    };
    let fit = p1
        .flow
        .fit(
            ArxOrder {
                na: best.na,
                nb: best.nb,
                d: best.d,
            },
            true,
        )
        .map_err(|e| refuse(source, format!("flow model: {e}")))?;
    let dc_rel_se = dc_gain_rel_se(&fit);
    if dc_rel_se.is_nan() || dc_rel_se > 0.01 {
        return Err(refuse(
            source,
            format!(
                "the pump's gain is not pinned by the data (relative standard error {:.1} %); calibrate from an on/off run that switches the pump fully",
                100.0 * dc_rel_se
            ),
        ));
    }
    let flow_model = model_of(&fit, "qi_cm3s");
    let aic_table = compact_table(&table);
    // First-order model with offset for stage 4 (eq. 21 as in the paper).
    let first = (1..=p1.d_max)
        .filter_map(|d| {
            p1.flow
                .fit(ArxOrder { na: 1, nb: 1, d }, true)
                .ok()
                .map(|m| (d, m))
        })
        .filter(|(_, m)| m.a[0].abs() < 1.0)
        .min_by(|a, b| a.1.sigma2.total_cmp(&b.1.sigma2))
        .ok_or_else(|| refuse(source, "no first-order flow model fits".into()))?;
    // Pump: DC gain and lags from the poles, delay from d.
    let pump_gain = flow_model.dc_gain();
    let rates: Vec<f64> = flow_model
        .poles
        .iter()
        .filter(|p| p[1].abs() < 1e-9 && p[0] > 0.0 && p[0] < 1.0)
        .map(|p| -p[0].ln() / period)
        .collect();
    let pump_a = rates.iter().copied().fold(f64::INFINITY, f64::min);
    let pump_b = rates.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let (pump_a, pump_b) = if rates.is_empty() {
        (1.0 / period, 1.0 / period)
    } else {
        (pump_a, pump_b)
    };
    // Mass balances.
    let (a1, a2) = (decl.area1_cm2, decl.area2_cm2);
    let settled: Vec<WinAvg> = p1
        .windows
        .windows
        .iter()
        .map(|w| averages(w, a1, a2))
        .collect();
    let whole: Vec<WinAvg> = p1
        .all_windows
        .windows
        .iter()
        .map(|w| averages(w, a1, a2))
        .collect();
    if settled.len() < 8 {
        return Err(refuse(
            source,
            format!(
                "only {} complete {WINDOW_S} s windows after settling (gaps?)",
                settled.len()
            ),
        ));
    }
    let every = |_: usize| true;
    // Operating values from the settled data; tank 2's own C_db and the area from the whole
    // run (the fill is what excites tank 2).
    let (c_db1, c_db2) = if single {
        (0.0, 0.0)
    } else {
        (tank1_c_db(&settled, &every), tank2_c_db(&whole, &every))
    };
    let c_do = if single {
        1.0 // not used on one tank; kept valid (> 0)
    } else {
        c_do_given(&settled, c_db1, &every)
    };
    let area1 = area1_fit(&whole, single, &every);
    let jk_db = jackknife(settled.len(), &|k| tank1_c_db(&settled, k));
    let jk_do = jackknife(settled.len(), &|k| {
        c_do_given(&settled, tank1_c_db(&settled, k), k)
    });
    let jk_db2 = jackknife(whole.len(), &|k| tank2_c_db(&whole, k));
    let jk_a1 = jackknife(whole.len(), &|k| area1_fit(&whole, single, k));
    let (se_db, se_do) = if single {
        (0.0, 0.0)
    } else {
        (jack_se(&jk_db), jack_se(&jk_do))
    };
    let se_db2 = if single { 0.0 } else { jack_se(&jk_db2) };
    let se_a1 = jack_se(&jk_a1);
    let corr = if single {
        0.0
    } else {
        jack_cov(&jk_db, &jk_do) / (se_db * se_do)
    };
    let g = decl.g_cm_s2;
    let rig = RigKnowledge {
        single_tank: single,
        area1_cm2: a1,
        area2_cm2: a2,
        height1_cm: decl.height1_cm,
        height2_cm: decl.height2_cm,
        g_cm_s2: g,
        c_db_cm2: c_db1,
        c_do_cm2: c_do,
        pump_gain_cm3s_per_pct: pump_gain,
        pump_a_per_s: pump_a,
        pump_b_per_s: pump_b,
        pump_delay_s: flow_model.d.saturating_sub(1) as f64 * period,
    };
    // The leak-free inflow at the setpoint (eqs. 3-4) and its standard error.
    let h2_of = |db: f64, dob: f64| {
        let (cb2, co2) = (db * db, dob * dob);
        decl.setpoint_cm * cb2 / (cb2 + co2)
    };
    let q0_of = |db: f64, dob: f64| dob * (2.0 * g * h2_of(db, dob)).sqrt();
    let (q0, q0_se) = if single {
        (0.0, 0.0)
    } else {
        let reps: Vec<f64> = jk_db
            .iter()
            .zip(&jk_do)
            .map(|(&a, &b)| q0_of(a, b))
            .collect();
        (q0_of(c_db1, c_do), jack_se(&reps))
    };
    // The leak-in-the-data check: tank 1's outflow at the operating point that tank 2's view
    // of the link valve does not explain (two tanks), or any outflow at all (one tank).
    let q_ref = if single { pump_gain * 50.0 } else { q0 };
    let (extra, se_extra) = if single {
        let reps = jackknife(settled.len(), &|k| mean_y1(&settled, k));
        (mean_y1(&settled, &every), jack_se(&reps))
    } else {
        let x1_op = (2.0 * g * (decl.setpoint_cm - h2_of(c_db1, c_do)).max(0.0)).sqrt();
        ((c_db1 - c_db2) * x1_op, se_db.hypot(se_db2) * x1_op)
    };
    if !single && (se_extra.is_nan() || 3.0 * se_extra > 0.03 * q_ref) {
        return Err(refuse(
            source,
            format!(
                "tank 2's mass balance was not excited enough to rule out a leak in the data (tank 1's unexplained outflow is known only to {:.2} cm^3/s, {:.1} % of the inflow {:.1} cm^3/s); record a leak-free on/off run that starts from empty tanks (the fill excites tank 2), or a longer one",
                se_extra,
                100.0 * se_extra / q_ref,
                q_ref
            ),
        ));
    }
    if extra.abs() > 4.0 * se_extra && extra.abs() > 0.005 * q_ref {
        return Err(refuse(
            source,
            format!(
                "tank 1 {} {:.2} +- {:.2} cm^3/s ({:.1} % of the inflow) that tank 2's mass balance does not explain: a leak in tank 1 or a flow-sensor offset in the calibration data (whatever the scenario says), or a wrong declared tank area; calibrate from a run without it",
                if extra > 0.0 { "loses" } else { "gains" },
                extra.abs(),
                se_extra,
                100.0 * extra.abs() / q_ref.max(1e-9)
            ),
        ));
    }
    notes.push(format!(
        "no leak in the data: tank 1's unexplained outflow {extra:+.3} +- {se_extra:.3} cm^3/s ({:+.2} % of the inflow)",
        100.0 * extra / q_ref.max(1e-9)
    ));
    if area1.is_finite() && se_a1.is_finite() {
        let dev = area1 - a1;
        if dev.abs() > 4.0 * se_a1 && dev.abs() > 0.03 * a1 {
            return Err(refuse(
                source,
                format!(
                    "the declared area1_cm2 = {a1} but the data give {:.1} +- {:.1} cm^2: correct the rig's [plant] area1_cm2",
                    area1, se_a1
                ),
            ));
        }
        notes.push(format!(
            "declared area1 {a1} cm^2, the data give {:.1} +- {:.1}",
            area1, se_a1
        ));
    }
    // Noise (R, eq. 11), pooled over H1 and H2 as the rig check does.
    let (l1, l1se) = (p1.level1.mean(), p1.level1.standard_error());
    let (level, level_se) = if single || p1.level2.blocks() < 2 {
        (l1, l1se)
    } else {
        let (l2, l2se) = (p1.level2.mean(), p1.level2.standard_error());
        (
            ((l1 * l1 + l2 * l2) / 2.0).sqrt(),
            0.5 * (l1se * l1se + l2se * l2se).sqrt(),
        )
    };
    if !(level.is_finite() && level > 0.0) {
        return Err(refuse(
            source,
            "the level noise could not be measured (quantised flat signal?)".into(),
        ));
    }
    let mut thresholds = default_thresholds(period);
    let nominal_inflow = if single { pump_gain * 50.0 } else { q0 };
    let mut cal = Calibration {
        format: CALIBRATION_FORMAT,
        tankbench_version: env!("CARGO_PKG_VERSION").into(),
        source: source.into(),
        period_s: period,
        setpoint_cm: decl.setpoint_cm,
        data: DataRecord {
            tank_config: if single { "single-tank" } else { "two-tank" }.into(),
            controller: decl
                .controller
                .map(|k| k.as_str().to_string())
                .unwrap_or_else(|| "unknown".into()),
            samples: p1.samples,
            duration_s: p1.t_end,
            period_measured_s: measured_period,
            gaps: p1.gaps,
            reached_setpoint_s: reached,
            pump_steps: p1.pump_steps,
            h1_range_cm: p1.ranges[0],
            // A single-tank rig without an H2 sensor covered no H2 range: recorded as [0, 0].
            h2_range_cm: if p1.ranges[1][0] <= p1.ranges[1][1] {
                p1.ranges[1]
            } else {
                [0.0, 0.0]
            },
            qi_range_cm3s: p1.ranges[2],
            u_range_pct: p1.ranges[3],
        },
        rig,
        uncertainty: Uncertainty {
            batches: jk_db.len() as u32,
            c_db_cm2: if single { 0.0 } else { se_db },
            c_do_cm2: if single { 0.0 } else { se_do },
            c_db_c_do_corr: if corr.is_finite() { corr } else { 0.0 },
            pump_flow_rel: 0.0,
            operating_inflow_cm3s: q0,
            operating_inflow_se_cm3s: q0_se,
            level_sigma_cm: level_se,
            flow_sigma_cm3s: 0.0,
        },
        noise: NoiseLevels {
            level_sigma_cm: level,
            flow_sigma_cm3s: fit.sigma2.sqrt(),
        },
        flow_model: flow_model.clone(),
        rls: RlsTheta0 {
            flow_theta0: vec![first.1.a[0], 0.0, 0.0],
            flow_delay: first.0.saturating_sub(1),
        },
        thresholds: thresholds.clone(),
        degrees: DegreeBounds {
            lower_pct: [1.0, 5.0, 15.0, 30.0],
            nominal_inflow_cm3s: nominal_inflow.max(1e-6),
        },
        fit: FitReport {
            area1_identified_cm2: area1,
            area1_se_cm2: se_a1,
            tank2_c_db_cm2: c_db2,
            tank2_c_db_se_cm2: se_db2,
            extra_outflow_cm3s: extra,
            extra_outflow_se_cm3s: se_extra,
            eps1_sigma_cm3s: 0.0,
            eps1_sigma_predicted_cm3s: 0.0,
            flow_model_residual_cm3s: 0.0,
            kalman_residual_lrv: 1.0,
        },
        verdict: Verdict {
            status: "ok".into(),
            notes: vec![],
        },
        aic_table,
    };
    // ---- Pass 2.
    let mut p2 = Pass2::new(&cal, &first.1, reached, p1.samples)?;
    src.for_each(decl.period_s, &mut |s| p2.sample(s))?;
    let (flow_sigma, flow_se) = (p2.flow_noise.mean(), p2.flow_noise.standard_error());
    if !(flow_sigma.is_finite() && flow_sigma > 0.0) {
        return Err(refuse(
            source,
            "the flow noise could not be measured".into(),
        ));
    }
    cal.noise.flow_sigma_cm3s = flow_sigma;
    cal.uncertainty.flow_sigma_cm3s = flow_se;
    // The delivered flow is judged at the operating command (the single tank idles at the
    // setpoint: there at half the pump's range).
    let u_op = cal.nominal_u_pct(decl.setpoint_cm);
    let u_op = if u_op < 5.0 { 50.0 } else { u_op };
    let (b_oe, c_oe, rel) = p2.output_error(u_op, &first.1)?;
    cal.rls.flow_theta0 = vec![first.1.a[0], b_oe, c_oe];
    cal.uncertainty.pump_flow_rel = rel;
    cal.fit.flow_model_residual_cm3s = p2.flow_resid_rms();
    // ---- Pass 3: Q by likelihood, the stage-3 residual's long-run variance, stage 2's spread.
    let mut p3 = Pass3::new(&cal, reached)?;
    src.for_each(decl.period_s, &mut |s| p3.sample(s))?;
    let best = p3.best();
    thresholds.kalman_q_scale = best.q;
    cal.thresholds = thresholds;
    cal.fit.kalman_residual_lrv = p3.lrv(best);
    let (eps_sd, eps_pred) = p3.eps1_spread();
    cal.fit.eps1_sigma_cm3s = eps_sd;
    cal.fit.eps1_sigma_predicted_cm3s = eps_pred;
    if eps_sd > 2.0 * eps_pred {
        notes.push(format!(
            "the leak-free model explains tank 1's balance only to {eps_sd:.3} cm^3/s per window against {eps_pred:.3} the noise predicts: thresholds use the measured spread"
        ));
    }
    let detectable = cal.thresholds.slope_sigma * eps_sd.max(eps_pred)
        + cal.thresholds.calibration_k * cal.link_flow_se_cm3s(decl.setpoint_cm);
    notes.push(format!(
        "smallest leak stage 2 declares at the setpoint: {detectable:.2} cm^3/s ({:.1} % of the inflow {:.1} cm^3/s)",
        100.0 * detectable / cal.reference_inflow_cm3s(decl.setpoint_cm),
        cal.reference_inflow_cm3s(decl.setpoint_cm)
    ));
    cal.verdict.notes = notes;
    cal.validate()
        .map_err(|e| anyhow::anyhow!("{source}: identified calibration is unusable: {e}"))?;
    let report = report(&cal);
    Ok(CalibrationResult {
        calibration: cal,
        samples: p1.samples as usize,
        report,
    })
}

/// Relative standard error of the DC gain sum(b)/(1 - sum(a)) (delta method on the ARX
/// covariance).
fn dc_gain_rel_se(m: &arx::ArxModel) -> f64 {
    let (na, nb) = (m.a.len(), m.b.len());
    let p = m.params().len();
    let sa: f64 = m.a.iter().sum();
    let sb: f64 = m.b.iter().sum();
    let k = sb / (1.0 - sa);
    let mut grad = vec![0.0; p];
    for g in grad.iter_mut().take(na) {
        *g = sb / (1.0 - sa).powi(2);
    }
    for g in grad.iter_mut().skip(na).take(nb) {
        *g = 1.0 / (1.0 - sa);
    }
    let mut var = 0.0;
    for r in 0..p {
        for c in 0..p {
            var += grad[r] * m.covariance[r * p + c] * grad[c];
        }
    }
    var.max(0.0).sqrt() / k.abs()
}

/// A pole with a negative real part is no sampled image of the rig's dynamics (a pump with
/// lags of a second sampled at 0.05-0.2 s has poles e^{sT} on the positive real axis, near 1):
/// it models the noise. Such candidates are rejected and the order re-selected by AIC among
/// the rest.
fn reject_negative_poles(t: &mut arx::AicTable) {
    for row in t.rows.iter_mut() {
        if row.accepted && row.poles.iter().any(|&(re, _)| re < -0.05) {
            row.accepted = false;
            row.note = "pole with a negative real part: no sampled image of the pump's lags (noise artifact)".into();
        }
    }
    t.best = t
        .rows
        .iter()
        .enumerate()
        .filter(|(_, r)| r.accepted && r.aic.is_finite())
        .min_by(|a, b| a.1.aic.total_cmp(&b.1.aic))
        .map(|(i, _)| i);
}

/// The AIC table as the calibration file keeps it: per order, the delay of lowest AIC (the
/// selected model among them).
fn compact_table(t: &arx::AicTable) -> Vec<AicEntry> {
    let best = t.best_row().map(|r| (r.na, r.nb, r.d));
    let mut out: Vec<AicEntry> = Vec::new();
    for row in &t.rows {
        let entry = AicEntry {
            model: "flow".into(),
            na: row.na,
            nb: row.nb,
            d: row.d,
            sigma2: row.sigma2,
            aic: row.aic,
            poles: row.poles.iter().map(|&(re, im)| [re, im]).collect(),
            accepted: row.accepted,
            selected: best == Some((row.na, row.nb, row.d)),
            note: row.note.clone(),
        };
        match out.iter_mut().find(|e| e.na == row.na && e.nb == row.nb) {
            None => out.push(entry),
            Some(e) => {
                let better = (entry.selected && !e.selected)
                    || (!e.selected
                        && entry.aic.is_finite()
                        && (!e.aic.is_finite() || entry.aic < e.aic));
                if better {
                    *e = entry;
                }
            }
        }
    }
    out
}

fn model_of(m: &arx::ArxModel, output: &str) -> ArxModel {
    ArxModel {
        output: output.into(),
        input: "u_pct".into(),
        na: m.a.len(),
        nb: m.b.len(),
        d: m.order.d,
        a: m.a.clone(),
        b: m.b.clone(),
        c: m.constant.unwrap_or(0.0),
        sigma2: m.sigma2,
        poles: m.poles().iter().map(|&(re, im)| [re, im]).collect(),
    }
}

/// The Kalman Q grid of the likelihood search.
fn q_grid() -> Vec<f64> {
    diag_node::estimation::kalman::log_grid(1e-2, 1e3, 21)
}

fn ctrl_for(cal: &Calibration) -> anyhow::Result<diag_node::control::ControllerParams> {
    Ok(ControllerConfig::new(ControllerKind::Pi, cal.setpoint_cm).resolve(0.0)?)
}

fn sample_of(s: &CalSample, single: bool) -> Sample {
    Sample {
        t_s: s.t_s,
        h1_cm: s.h1_cm,
        h2_cm: if single { None } else { Some(s.h2_cm) },
        qi_cm3s: Some(s.qi_cm3s),
        u_pct: s.u_pct,
        loop_closed: true,
    }
}

/// Batch sums of the output-error fit `y = b x + c`.
#[derive(Clone, Copy, Debug, Default)]
struct OeSums {
    n: f64,
    sx: f64,
    sy: f64,
    sxx: f64,
    sxy: f64,
    syy: f64,
}

impl OeSums {
    fn add(&mut self, x: f64, y: f64) {
        self.n += 1.0;
        self.sx += x;
        self.sy += y;
        self.sxx += x * x;
        self.sxy += x * y;
        self.syy += y * y;
    }

    /// The centred spread of x: the information the batch holds about the slope.
    fn info(&self) -> f64 {
        if self.n > 0.0 {
            (self.sxx - self.sx * self.sx / self.n).max(0.0)
        } else {
            0.0
        }
    }
    fn merge(&mut self, o: &OeSums) {
        self.n += o.n;
        self.sx += o.sx;
        self.sy += o.sy;
        self.sxx += o.sxx;
        self.sxy += o.sxy;
        self.syy += o.syy;
    }
    fn solve(&self) -> Option<(f64, f64)> {
        let det = self.n * self.sxx - self.sx * self.sx;
        (det.abs() > 1e-9 * (self.n * self.sxx).abs().max(1e-300)).then(|| {
            (
                (self.n * self.sxy - self.sx * self.sy) / det,
                (self.sxx * self.sy - self.sx * self.sxy) / det,
            )
        })
    }
}

/// Pass 2: flow noise and stage 4's theta0.
struct Pass2 {
    settle_from: f64,
    sim: FlowModelSim,
    flow_noise: NoiseEstimator,
    resid2: f64,
    resid_n: f64,
    // Output-error fit.
    a_q: f64,
    d: usize,
    u_hist: Vec<f64>,
    x: f64,
    batch_len: u64,
    seen: u64,
    batches: Vec<OeSums>,
}

impl Pass2 {
    fn new(
        cal: &Calibration,
        first: &arx::ArxModel,
        reached: f64,
        samples: u64,
    ) -> anyhow::Result<Self> {
        let m = &cal.flow_model;
        let d = first.order.d.saturating_sub(1);
        Ok(Pass2 {
            settle_from: reached + SETTLE_S,
            sim: FlowModelSim::new(&m.a, &m.b, m.c, m.d),
            flow_noise: NoiseEstimator::new(),
            resid2: 0.0,
            resid_n: 0.0,
            a_q: first.a[0],
            d,
            u_hist: vec![f64::NAN; d + 2],
            x: 0.0,
            batch_len: (samples / MAX_BATCHES as u64).max(1),
            seen: 0,
            batches: vec![OeSums::default()],
        })
    }

    fn sample(&mut self, s: &CalSample) {
        let q_model = self.sim.step(s.u_pct);
        // Stage 4's filtered input x(k) = a x(k-1) + u(k-1-d).
        self.u_hist.rotate_right(1);
        self.u_hist[0] = s.u_pct;
        let u_del = self.u_hist[self.d + 1];
        self.x = self.a_q * self.x + if u_del.is_finite() { u_del } else { s.u_pct };
        // The output-error fit uses the whole run (the fill is the single tank's only pump
        // excitation), in batches of equal sample counts for the jackknife.
        if self.seen >= self.batch_len * self.batches.len() as u64
            && self.batches.len() < MAX_BATCHES
        {
            self.batches.push(OeSums::default());
        }
        self.seen += 1;
        if let Some(b) = self.batches.last_mut() {
            b.add(self.x, s.qi_cm3s);
        }
        if s.t_s < self.settle_from {
            return;
        }
        let r = s.qi_cm3s - q_model;
        self.flow_noise.push(r);
        self.resid2 += r * r;
        self.resid_n += 1.0;
    }

    fn flow_resid_rms(&self) -> f64 {
        (self.resid2 / self.resid_n.max(1.0)).sqrt()
    }

    /// theta0's (b, c) and the relative standard error of the delivered flow at the
    /// operating command `u0`.
    fn output_error(&self, u0: f64, first: &arx::ArxModel) -> anyhow::Result<(f64, f64, f64)> {
        let mut all = OeSums::default();
        for b in &self.batches {
            all.merge(b);
        }
        let (b, c) = all.solve().ok_or_else(|| {
            anyhow::anyhow!("stage 4's flow model (output-error fit) is not identifiable: the pump was not excited")
        })?;
        // At the operating point x = u0 / (1 - a).
        let x_op = u0 / (1.0 - first.a[0]);
        let q_op = b * x_op + c;
        // Jackknife (delete one batch at a time), unless one batch holds most of the
        // information (the single tank's fill): deleting it leaves nothing to fit, and the
        // least-squares covariance with the residual variance is the honest figure.
        let without = |skip: usize| {
            let mut s = OeSums::default();
            for (i, bs) in self.batches.iter().enumerate() {
                if i != skip {
                    s.merge(bs);
                }
            }
            s
        };
        let fragile = (0..self.batches.len()).any(|k| without(k).info() < 0.5 * all.info());
        if fragile || self.batches.len() < 2 {
            let s2 = ((all.syy - b * all.sxy - c * all.sy) / (all.n - 2.0).max(1.0)).max(0.0);
            let det = all.n * all.sxx - all.sx * all.sx;
            let var = s2 * (all.n * x_op * x_op - 2.0 * all.sx * x_op + all.sxx) / det;
            let rel = var.max(0.0).sqrt() / q_op.abs().max(1e-9);
            return Ok((b, c, rel));
        }
        let reps: Vec<f64> = (0..self.batches.len())
            .filter_map(|k| without(k).solve().map(|(bb, cc)| bb * x_op + cc))
            .collect();
        let se = jack_se(&reps);
        let rel = if q_op.abs() > 1e-6 && se.is_finite() {
            se / q_op.abs()
        } else {
            0.0
        };
        Ok((b, c, rel))
    }
}

/// One stage-3 filter of the Q grid: its likelihood and its residual's window means.
struct QCandidate {
    q: f64,
    stage: KalmanStage,
    ln_det: f64,
    nll: f64,
    n: u64,
    z_sum: f64,
    z_n: usize,
    z2: f64,
    means: Vec<f64>,
}

/// Pass 3: Q by likelihood (every candidate of the grid at once), stage 3's residual
/// long-run variance, stage 2's spread.
struct Pass3 {
    single: bool,
    settle_from: f64,
    candidates: Vec<QCandidate>,
    slope: SlopeCheck,
    window: usize,
    eps: Vec<f64>,
    eps_pred: f64,
    k: u64,
}

/// Window means kept per candidate (the variance is what counts; 4096 give it to 2 %).
const MAX_MEANS: usize = 4096;

impl Pass3 {
    fn new(cal: &Calibration, reached: f64) -> anyhow::Result<Self> {
        let ctrl = ctrl_for(cal)?;
        let mut candidates = Vec::new();
        for q in q_grid() {
            let mut c = cal.clone();
            c.thresholds.kalman_q_scale = q;
            if let Ok(stage) = KalmanStage::new(&c, &ctrl, cal.period_s) {
                let ln_det = stage.filter().innovation_covariance().determinant().ln();
                candidates.push(QCandidate {
                    q,
                    stage,
                    ln_det,
                    nll: 0.0,
                    n: 0,
                    z_sum: 0.0,
                    z_n: 0,
                    z2: 0.0,
                    means: Vec::new(),
                });
            }
        }
        if candidates.is_empty() {
            anyhow::bail!("stage 3's filter cannot be designed for any Q of the grid");
        }
        let slope = SlopeCheck::new(cal, cal.period_s, cal.setpoint_cm);
        let eps_pred = slope.output().sigma_cm3s;
        Ok(Pass3 {
            single: cal.rig.single_tank,
            settle_from: reached + SETTLE_S,
            candidates,
            slope,
            window: cal.thresholds.lrt_window,
            eps: Vec::new(),
            eps_pred,
            k: 0,
        })
    }

    fn sample(&mut self, s: &CalSample) {
        if s.t_s < self.settle_from {
            return;
        }
        let sample = sample_of(s, self.single);
        self.k += 1;
        let window = self.window;
        for c in self.candidates.iter_mut() {
            let out = c.stage.update(&sample);
            // Skip the filter's start-up; then sum(ln det S + e' S^-1 e) and the residual.
            if self.k <= 300 || !out.nis.is_finite() || !out.residual_norm.is_finite() {
                continue;
            }
            c.nll += c.ln_det + out.nis;
            c.n += 1;
            let z = out.residual_norm;
            c.z2 += z * z;
            c.z_sum += z;
            c.z_n += 1;
            if c.z_n == window {
                if c.means.len() < MAX_MEANS {
                    c.means.push(c.z_sum / window as f64);
                }
                c.z_sum = 0.0;
                c.z_n = 0;
            }
        }
        let w = self.slope.update(&sample);
        if w.fresh && w.valid && self.eps.len() < 1 << 16 {
            self.eps.push(w.eps1_cm3s);
        }
    }

    /// The maximum-likelihood candidate.
    fn best(&self) -> &QCandidate {
        self.candidates
            .iter()
            .filter(|c| c.n > 0 && c.nll.is_finite())
            .min_by(|a, b| a.nll.total_cmp(&b.nll))
            .unwrap_or(&self.candidates[0])
    }

    /// N var(window mean) / var(z) of a candidate: 1 for white residuals.
    fn lrv(&self, c: &QCandidate) -> f64 {
        if c.means.len() < 10 || c.n < 10 {
            return 1.0;
        }
        let n = c.means.len() as f64;
        let m = c.means.iter().sum::<f64>() / n;
        let var_mean = c.means.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0);
        let var_z = c.z2 / c.n as f64;
        (self.window as f64 * var_mean / var_z.max(1e-12)).max(1e-3)
    }

    /// The measured standard deviation of stage 2's excess, and the predicted one.
    fn eps1_spread(&self) -> (f64, f64) {
        let n = self.eps.len() as f64;
        if self.eps.len() < 10 {
            return (self.eps_pred, self.eps_pred);
        }
        let m = self.eps.iter().sum::<f64>() / n;
        let sd = (self.eps.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
        (sd, self.eps_pred)
    }
}

/// The report `bench calibrate` prints.
pub fn report(c: &Calibration) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let u = &c.uncertainty;
    let d = &c.data;
    let _ = writeln!(s, "calibration of {} ({})", c.source, d.tank_config);
    let _ = writeln!(
        s,
        "  data: {} samples over {:.0} s at {:.1} ms (measured {:.2} ms, {} gaps); controller {}; setpoint {} cm reached at {:.0} s; {} pump steps",
        d.samples,
        d.duration_s,
        c.period_s * 1e3,
        d.period_measured_s * 1e3,
        d.gaps,
        d.controller,
        c.setpoint_cm,
        d.reached_setpoint_s,
        d.pump_steps
    );
    let _ = writeln!(
        s,
        "  range covered: H1 {:.2}..{:.2} cm, H2 {:.2}..{:.2} cm, Qi {:.1}..{:.1} cm^3/s, u {:.0}..{:.0} %",
        d.h1_range_cm[0],
        d.h1_range_cm[1],
        d.h2_range_cm[0],
        d.h2_range_cm[1],
        d.qi_range_cm3s[0],
        d.qi_range_cm3s[1],
        d.u_range_pct[0],
        d.u_range_pct[1]
    );
    if !c.rig.single_tank {
        let _ = writeln!(
            s,
            "  C_db = {:.5} +- {:.5} cm^2, C_do = {:.5} +- {:.5} cm^2 (corr {:+.2}; {} batches); leak-free inflow at the setpoint {:.3} +- {:.3} cm^3/s",
            c.rig.c_db_cm2,
            u.c_db_cm2,
            c.rig.c_do_cm2,
            u.c_do_cm2,
            u.c_db_c_do_corr,
            u.batches,
            u.operating_inflow_cm3s,
            u.operating_inflow_se_cm3s
        );
        let _ = writeln!(
            s,
            "  tank 2's own C_db = {:.5} +- {:.5} cm^2",
            c.fit.tank2_c_db_cm2, c.fit.tank2_c_db_se_cm2
        );
    }
    let f = &c.flow_model;
    let _ = writeln!(
        s,
        "  pump: gain {:.4} cm^3/s per % (delivered flow at the operating point known to {:.2} %), lags {:.2} / {:.2} 1/s, delay {:.2} s; flow model na={} nb={} d={} poles {:?}",
        c.rig.pump_gain_cm3s_per_pct,
        100.0 * u.pump_flow_rel,
        c.rig.pump_a_per_s,
        c.rig.pump_b_per_s,
        c.rig.pump_delay_s,
        f.na,
        f.nb,
        f.d,
        f.poles
    );
    let _ = writeln!(
        s,
        "  noise: level {:.4} +- {:.4} cm, flow {:.4} +- {:.4} cm^3/s; Kalman q {:.3}, residual long-run variance {:.2}",
        c.noise.level_sigma_cm,
        u.level_sigma_cm,
        c.noise.flow_sigma_cm3s,
        u.flow_sigma_cm3s,
        c.thresholds.kalman_q_scale,
        c.fit.kalman_residual_lrv
    );
    let _ = writeln!(
        s,
        "  fit: stage 2 excess spread {:.3} cm^3/s (noise predicts {:.3}); flow model residual {:.3} cm^3/s",
        c.fit.eps1_sigma_cm3s, c.fit.eps1_sigma_predicted_cm3s, c.fit.flow_model_residual_cm3s
    );
    let _ = writeln!(s, "  verdict: {}", c.verdict.status);
    for n in &c.verdict.notes {
        let _ = writeln!(s, "    - {n}");
    }
    s
}

/// Calibrate from a scenario file (run lockstep, leak-free, the diag node closing the loop
/// without a diagnosis) or a recording (its own rig, scenario and metadata unless overridden).
pub fn calibrate_from_path(
    input: &Path,
    o: &RecordedOverrides,
) -> anyhow::Result<CalibrationResult> {
    let is_mcap = input.extension().is_some_and(|e| e == "mcap");
    if is_mcap {
        let reader = crate::recording::read_session(input)
            .with_context(|| format!("reading {}", input.display()))?;
        let setup = recorded::setup_of(&reader, o, recorded::Diagnosis::Off)
            .map_err(InputError::from)?
            .ok_or_else(|| {
                InputError::Other(format!(
                    "{}: the recording carries no scenario; pass --scenario with the rig's [plant], [sensors] and [controller] tables (and --rig for its bus)",
                    input.display()
                ))
            })?;
        // The data are checked for faults whatever the scenario says (see `identify`).
        identify(
            &SampleSource::Recording(input, &setup.rig().resolved),
            &input.display().to_string(),
            &RigDeclaration::from_scenario(&setup.scenario),
        )
    } else {
        let overrides = tankbench_rig::Overrides {
            rig: o.rig.clone(),
            calibration: None,
        };
        let setup = Setup::load_control_only(input, &overrides).map_err(InputError::from)?;
        if !setup.scenario.faults.is_empty() {
            return Err(InputError::Other(format!(
                "{}: the scenario has [[fault]] entries; calibration needs a leak-free run",
                input.display()
            ))
            .into());
        }
        calibrate_setup(&setup, &input.display().to_string())
    }
}

/// Calibrate from a leak-free scenario run lockstep (what `bench calibrate SCENARIO.toml`
/// does; the random-rig campaign calls it for each rig). The setup's diag node is run
/// control-only whatever it says.
pub fn calibrate_setup(setup: &Setup, source: &str) -> anyhow::Result<CalibrationResult> {
    let mut run = setup.clone();
    run.diag.diagnosis = false;
    identify(
        &SampleSource::Scenario(&run),
        source,
        &RigDeclaration::from_scenario(&setup.scenario),
    )
}
