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
    NoiseLevels, RigKnowledge, Uncertainty, Verdict, default_thresholds,
};
use diag_node::diagnosis::noise::{FlowModelSim, NoiseEstimator, NoiseMeter};
use diag_node::diagnosis::{
    Sample, kalman_stage::KalmanStage, rls_stage::RlsStage, slope::SlopeCheck,
};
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
/// Chunks of the flow moments (the jackknife of the pump's flow), s, and how many are kept
/// before adjacent ones are merged (memory bound).
const CHUNK_S: f64 = 60.0;
const MAX_CHUNKS: usize = 32;
/// Window records kept before adjacent ones are merged (memory bound).
const MAX_WINDOWS: usize = 4096;
/// Batches of the jackknife standard errors, and their least length in windows.
const MAX_BATCHES: usize = 30;
const MIN_BATCH: usize = 8;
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

/// Contiguous batches of `n` windows: up to [`MAX_BATCHES`], at least [`MIN_BATCH`] windows
/// each (neighbouring windows may share a slow misfit; batches that long are nearly
/// independent).
fn batches(n: usize) -> Vec<std::ops::Range<usize>> {
    let b = (n / MIN_BATCH).clamp(1, MAX_BATCHES);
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

/// Weighted least squares over windows, with the covariance under an AR(1) model of the
/// residuals: the regressors and response of window i are `f(w_i)`, its weight the span.
/// Returns the estimate and its covariance `B^-1 (sum_ij w_i w_j x_i x_j' v rho^|i-j|) B^-1`,
/// `B = sum w x x'`, with `v` and `rho` the variance and lag-one correlation of the residuals
/// (neighbouring windows may share a slow misfit). For the fits that lean on the fill: a
/// stretch of the run holds most of the information there, where a delete-a-batch jackknife
/// has nothing left to fit and sandwich estimators (White's, Newey-West's) see the fill's
/// errors fitted away in its residuals and fall well short (measured: about 0.6 of the true
/// spread with correlated residuals; this one stays within a few per cent, see the tests).
fn ar1_fit(w: &[WinAvg], p: usize, f: &dyn Fn(&WinAvg) -> ([f64; 2], f64)) -> (Vec<f64>, Vec<f64>) {
    // p <= 2: the 2 x 2 algebra by hand (a matrix crate for it would be the only use here).
    let inv = |m: [[f64; 2]; 2]| -> Option<[[f64; 2]; 2]> {
        if p == 1 {
            return (m[0][0] != 0.0).then(|| [[1.0 / m[0][0], 0.0], [0.0, 0.0]]);
        }
        let det = m[0][0] * m[1][1] - m[0][1] * m[1][0];
        (det.abs() > 1e-300 && det.is_finite()).then(|| {
            [
                [m[1][1] / det, -m[0][1] / det],
                [-m[1][0] / det, m[0][0] / det],
            ]
        })
    };
    let mul = |a: [[f64; 2]; 2], b: [[f64; 2]; 2]| -> [[f64; 2]; 2] {
        let mut c = [[0.0; 2]; 2];
        for i in 0..2 {
            for j in 0..2 {
                c[i][j] = a[i][0] * b[0][j] + a[i][1] * b[1][j];
            }
        }
        c
    };
    let mut bm = [[0.0; 2]; 2];
    let mut r = [0.0; 2];
    for win in w {
        let (x, y) = f(win);
        for i in 0..p {
            r[i] += win.span * x[i] * y;
            for j in 0..p {
                bm[i][j] += win.span * x[i] * x[j];
            }
        }
    }
    let n = w.len();
    let Some(b_inv) = inv(bm).filter(|_| n > p + 1) else {
        return (vec![f64::NAN; p], vec![f64::NAN; p * p]);
    };
    let theta = [
        b_inv[0][0] * r[0] + b_inv[0][1] * r[1],
        b_inv[1][0] * r[0] + b_inv[1][1] * r[1],
    ];
    let mut a = Vec::with_capacity(n);
    let mut e = Vec::with_capacity(n);
    for win in w {
        let (x, y) = f(win);
        let x1 = if p == 2 { x[1] } else { 0.0 };
        e.push(y - x[0] * theta[0] - x1 * theta[1]);
        a.push([win.span * x[0], win.span * x1]);
    }
    let v = e.iter().map(|x| x * x).sum::<f64>() / (n - p) as f64;
    let ss: f64 = e.iter().map(|x| x * x).sum();
    let rho = if ss > 0.0 {
        (e.windows(2).map(|p| p[0] * p[1]).sum::<f64>() / ss).clamp(0.0, 0.95)
    } else {
        0.0
    };
    // sum_j rho^|i-j| a_j by a forward and a backward recursion (O(n)).
    let mut fwd = vec![[0.0; 2]; n];
    let mut bwd = vec![[0.0; 2]; n];
    for i in 0..n {
        for c in 0..2 {
            fwd[i][c] = a[i][c] + if i > 0 { rho * fwd[i - 1][c] } else { 0.0 };
        }
    }
    for i in (0..n).rev() {
        for c in 0..2 {
            bwd[i][c] = a[i][c] + if i + 1 < n { rho * bwd[i + 1][c] } else { 0.0 };
        }
    }
    let mut sm = [[0.0; 2]; 2];
    for i in 0..n {
        for r in 0..2 {
            for c in 0..2 {
                sm[r][c] += v * a[i][r] * (fwd[i][c] + bwd[i][c] - a[i][c]);
            }
        }
    }
    let cov = mul(mul(b_inv, sm), b_inv);
    let theta: Vec<f64> = theta[..p].to_vec();
    let cov: Vec<f64> = (0..p * p).map(|k| cov[k / p][k % p]).collect();
    (theta, cov)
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

/// C_do with a given C_db (tank 2's balance): C_do x2 = C_db x1 - y2.
fn c_do_given(w: &[WinAvg], c_db: f64, keep: Keep<'_>) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for r in kept(w, keep) {
        num += r.span * r.x2 * (c_db * r.x1 - r.y2);
        den += r.span * r.x2 * r.x2;
    }
    num / den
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
    /// The flow moments in chunks of [`CHUNK_S`] (merged pairwise past [`MAX_CHUNKS`]): their
    /// sum is the whole record's, and the jackknife of the pump's flow deletes one at a time.
    flow_chunks: Vec<ArxMoments>,
    chunk_samples: u64,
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
            flow_chunks: Vec::new(),
            chunk_samples: 0,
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
        self.chunk_samples += 1;
        if self.chunk_samples as f64 * self.decl.period_s >= CHUNK_S {
            self.close_chunk();
        }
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

    fn close_chunk(&mut self) {
        self.chunk_samples = 0;
        let c = self.flow.take_sums();
        if c.samples() == 0 {
            return;
        }
        self.flow_chunks.push(c);
        if self.flow_chunks.len() > MAX_CHUNKS {
            let merged: Vec<ArxMoments> = self
                .flow_chunks
                .chunks(2)
                .map(|p| {
                    let mut a = p[0].clone();
                    if let Some(b) = p.get(1) {
                        a.add(b, 1.0);
                    }
                    a
                })
                .collect();
            self.flow_chunks = merged;
        }
    }

    /// All flow moments, the chunks summed (closes the last chunk).
    fn flow_total(&mut self) -> ArxMoments {
        self.close_chunk();
        let mut t = self.flow.take_sums();
        for c in &self.flow_chunks {
            t.add(c, 1.0);
        }
        t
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
    let flow_all = p1.flow_total();
    let mut table = arx::select_order_from(&flow_all, &grid, true, &arx::PoleCheck::default());
    reject_negative_poles(&mut table);
    let Some(best) = table.best_row().cloned() else {
        return Err(refuse(
            source,
            "no flow model order passed the pole check: the pump was not excited enough; calibrate from an on/off run".into(),
        ));
    };
    let fit = flow_all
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
    let flow_model = model_of(&fit, "qi_cm3s");
    let aic_table = compact_table(&table);
    let pump_gain = flow_model.dc_gain();
    let (pump_a, pump_b) = pump_lags(&flow_model, period);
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
    // Tank 2 on its own (eq. 4, levels only: A2 dH2/dt = C_db x1 - C_do x2) and tank 1 with
    // its area free (mean Qi = C_db x1 + A1 dH1/dt; single tank: C_db = 0), over the whole
    // run: they lean on the fill, so least squares with the covariance of AR(1) residuals (`ar1_fit`).
    let (t2, cov_t2) = ar1_fit(&whole, 2, &|r| ([r.x1, -r.x2], r.y2));
    let (fa, cov_a1) = if single {
        ar1_fit(&whole, 1, &|r| ([r.dh1, 0.0], r.qm))
    } else {
        ar1_fit(&whole, 2, &|r| ([r.x1, r.dh1], r.qm))
    };
    let (c_db1, c_db2) = if single {
        (0.0, 0.0)
    } else {
        (tank1_c_db(&settled, &every), t2[0])
    };
    let c_do = if single {
        1.0 // not used on one tank; kept valid (> 0)
    } else {
        c_do_given(&settled, c_db1, &every)
    };
    let area1 = if single { fa[0] } else { fa[1] };
    let jk_db = jackknife(settled.len(), &|k| tank1_c_db(&settled, k));
    let jk_do = jackknife(settled.len(), &|k| {
        c_do_given(&settled, tank1_c_db(&settled, k), k)
    });
    let (se_db, se_do) = if single {
        (0.0, 0.0)
    } else {
        (jack_se(&jk_db), jack_se(&jk_do))
    };
    let se_db2 = if single {
        0.0
    } else {
        cov_t2[0].max(0.0).sqrt()
    };
    let se_a1 = if single {
        cov_a1[0].max(0.0).sqrt()
    } else {
        cov_a1[3].max(0.0).sqrt()
    };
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
    // A leak in the data must be ruled out down to 10 % of the inflow (4 standard errors);
    // the figure it is ruled out to is in the notes.
    if !single && (se_extra.is_nan() || 4.0 * se_extra > 0.10 * q_ref) {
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
        "no leak in the data: tank 1's unexplained outflow {extra:+.3} +- {se_extra:.3} cm^3/s ({:+.2} % of the inflow); a leak above {:.1} % of the inflow is ruled out (4 SE)",
        100.0 * extra / q_ref.max(1e-9),
        100.0 * 4.0 * se_extra / q_ref.max(1e-9)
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
    // A preliminary level noise (all second differences), pooled over H1 and H2; pass 2
    // measures it as the rig check does.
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
            flow_window_sigma_cm3s: 0.0,
            kalman_residual_lrv: 1.0,
        },
        verdict: Verdict {
            status: "ok".into(),
            notes: vec![],
        },
        aic_table,
    };
    // ---- Pass 2.
    let mut p2 = Pass2::new(&cal, reached);
    src.for_each(decl.period_s, &mut |s| p2.sample(s))?;
    // The noise (R, eq. 11) as the rig check measures it (`NoiseMeter`).
    let (level, level_se) = p2.noise.level();
    let (flow_sigma, flow_se) = p2.noise.flow();
    if !(level.is_finite() && level > 0.0 && flow_sigma.is_finite() && flow_sigma > 0.0) {
        return Err(refuse(
            source,
            "the sensor noise could not be measured (too few samples away from the pump's transients)".into(),
        ));
    }
    cal.noise.level_sigma_cm = level;
    cal.uncertainty.level_sigma_cm = level_se;
    cal.noise.flow_sigma_cm3s = flow_sigma;
    cal.uncertainty.flow_sigma_cm3s = flow_se;
    // The delivered flow is judged at the operating command (the single tank idles at the
    // setpoint: there at half the pump's range).
    let u_op = cal.nominal_u_pct(decl.setpoint_cm);
    let u_op = if u_op < 5.0 { 50.0 } else { u_op };
    // The flow model refitted with the measured flow noise compensated (the noise in its
    // lagged outputs biases plain least squares), when that keeps its poles acceptable.
    let var_q = flow_sigma * flow_sigma;
    let fit = match flow_all.fit_compensated(fit.order, true, var_q) {
        Ok(c)
            if arx::PoleCheck::default().check(&c).is_ok()
                && c.poles().iter().all(|p| p.0 >= -0.05) =>
        {
            c
        }
        _ => {
            notes.push(
                "the flow model could not be bias-compensated; plain least squares kept".into(),
            );
            fit
        }
    };
    cal.flow_model = model_of(&fit, "qi_cm3s");
    cal.rig.pump_gain_cm3s_per_pct = cal.flow_model.dc_gain();
    (cal.rig.pump_a_per_s, cal.rig.pump_b_per_s) = pump_lags(&cal.flow_model, period);
    let rel = pump_flow_rel(&p1.flow_chunks, &fit, u_op, var_q);
    // Stage 4 flags a pump that delivers `rls_gain_change` (5 %) less: the delivered flow must
    // be known to a third of that.
    let gain_change = cal.thresholds.rls_gain_change;
    if rel.is_nan() || 3.0 * rel > gain_change {
        return Err(refuse(
            source,
            format!(
                "the pump's delivered flow is not pinned by the data (relative standard error {:.2} %, at most {:.2} % to see a {:.0} % pump fault); calibrate from a longer on/off run that switches the pump fully",
                100.0 * rel,
                100.0 * gain_change / 3.0,
                100.0 * gain_change
            ),
        ));
    }
    notes.push(format!(
        "pump: delivered flow at the operating point known to {:.2} %, steady gain to {:.2} % (the flow model's covariance)",
        100.0 * rel,
        100.0 * dc_rel_se
    ));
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
    cal.fit.flow_window_sigma_cm3s = p3.flow_window_spread();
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

/// The pump's lags of eq. (1), 1/s, from the flow model's real poles in (0, 1) (both the
/// sample rate when there is none).
fn pump_lags(m: &ArxModel, period: f64) -> (f64, f64) {
    let rates: Vec<f64> = m
        .poles
        .iter()
        .filter(|p| p[1].abs() < 1e-9 && p[0] > 0.0 && p[0] < 1.0)
        .map(|p| -p[0].ln() / period)
        .collect();
    if rates.is_empty() {
        return (1.0 / period, 1.0 / period);
    }
    (
        rates.iter().copied().fold(f64::INFINITY, f64::min),
        rates.iter().copied().fold(f64::NEG_INFINITY, f64::max),
    )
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

/// The Kalman Q grid of the likelihood search: 1 to 1000, four points a decade. The floor is
/// deliberate: with a flow model close to the truth (the bias-compensated fit) the likelihood
/// on a calibration run prefers Q near 0.03, and a filter that slow cannot absorb the
/// linearisation error of an on/off loop's swing around the setpoint: the CUSUM then drifted
/// into false alarms in leak-free on/off hours of the default rig (tests/tests/diagnosis.rs).
fn q_grid() -> Vec<f64> {
    diag_node::estimation::kalman::log_grid(1.0, 1e3, 13)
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

/// Pass 2: the sensor noise as the rig check measures it, and the flow model's residual.
struct Pass2 {
    settle_from: f64,
    sim: FlowModelSim,
    noise: NoiseMeter,
    resid2: f64,
    resid_n: f64,
}

impl Pass2 {
    fn new(cal: &Calibration, reached: f64) -> Self {
        let m = &cal.flow_model;
        Pass2 {
            settle_from: reached + SETTLE_S,
            sim: FlowModelSim::new(&m.a, &m.b, m.c, m.d),
            // The preliminary noise levels of pass 1 set which differences are left out.
            noise: NoiseMeter::new(
                cal.noise.level_sigma_cm,
                cal.noise.flow_sigma_cm3s,
                cal.rig.area1_cm2,
                cal.period_s,
                cal.rig.single_tank,
            ),
            resid2: 0.0,
            resid_n: 0.0,
        }
    }

    fn sample(&mut self, s: &CalSample) {
        let q_model = self.sim.step(s.u_pct);
        if s.t_s < self.settle_from {
            return;
        }
        self.noise
            .push(s.h1_cm, Some(s.h2_cm), Some(s.qi_cm3s), q_model);
        let r = s.qi_cm3s - q_model;
        self.resid2 += r * r;
        self.resid_n += 1.0;
    }

    fn flow_resid_rms(&self) -> f64 {
        (self.resid2 / self.resid_n.max(1.0)).sqrt()
    }
}

/// The steady flow of an ARX model at command `u`: (sum b u + c) / (1 - sum a).
fn steady_flow(m: &arx::ArxModel, u: f64) -> f64 {
    let sa: f64 = m.a.iter().sum();
    let sb: f64 = m.b.iter().sum();
    (sb * u + m.constant.unwrap_or(0.0)) / (1.0 - sa)
}

/// Relative standard error of the flow model's steady flow at `u` (what stage 4 compares the
/// pump with): the delete-one-chunk jackknife of the selected order fitted on the moments of
/// all chunks but one (the chunk moments add up exactly; an equation-error covariance would
/// take the measurement noise for white equation noise). When one chunk holds most of the
/// information (the single tank's fill) its replicate is ill-posed, and the model's
/// least-squares covariance (delta method) is used instead.
fn pump_flow_rel(chunks: &[ArxMoments], fit: &arx::ArxModel, u: f64, noise_var: f64) -> f64 {
    let q = steady_flow(fit, u);
    let Some(total) = chunks.iter().cloned().reduce(|mut a, b| {
        a.add(&b, 1.0);
        a
    }) else {
        return f64::NAN;
    };
    let reps: Vec<f64> = chunks
        .iter()
        .filter_map(|c| {
            let mut m = total.clone();
            m.add(c, -1.0);
            m.fit_compensated(fit.order, true, noise_var)
                .ok()
                .map(|f| steady_flow(&f, u))
        })
        .collect();
    let fragile = reps.len() < chunks.len()
        || reps.len() < 2
        || reps
            .iter()
            .any(|r| !r.is_finite() || (r - q).abs() > 0.5 * q.abs());
    if fragile {
        return steady_flow_rel_ls(fit, u);
    }
    jack_se(&reps) / q.abs().max(1e-9)
}

/// Relative standard error of the steady flow at `u` from the least-squares covariance.
fn steady_flow_rel_ls(m: &arx::ArxModel, u: f64) -> f64 {
    let (na, nb) = (m.a.len(), m.b.len());
    let p = m.params().len();
    let sa: f64 = m.a.iter().sum();
    let q = steady_flow(m, u);
    let mut grad = vec![0.0; p];
    for g in grad.iter_mut().take(na) {
        *g = q / (1.0 - sa);
    }
    for g in grad.iter_mut().skip(na).take(nb) {
        *g = u / (1.0 - sa);
    }
    if m.constant.is_some() {
        grad[p - 1] = 1.0 / (1.0 - sa);
    }
    let mut var = 0.0;
    for r in 0..p {
        for c in 0..p {
            var += grad[r] * m.covariance[r * p + c] * grad[c];
        }
    }
    var.max(0.0).sqrt() / q.abs().max(1e-9)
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
    rls: RlsStage,
    flow_windows: Vec<f64>,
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
        let rls = RlsStage::new(cal, cal.period_s)
            .map_err(|e| anyhow::anyhow!("stage 4 on the calibration: {e}"))?;
        Ok(Pass3 {
            rls,
            flow_windows: Vec::new(),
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
        // Stage 4's model sees every command (its delay line), the rest the settled data.
        self.rls.observe_input(s.u_pct);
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
        let r = self.rls.update(&sample);
        let w = self.slope.update(&sample);
        if w.fresh && w.valid && self.eps.len() < 1 << 16 {
            self.eps.push(w.eps1_cm3s);
            self.flow_windows.push(r.flow_residual_window_cm3s);
        }
    }

    /// The measured standard deviation of stage 4's window residual.
    fn flow_window_spread(&self) -> f64 {
        let n = self.flow_windows.len() as f64;
        if self.flow_windows.len() < 10 {
            return 0.0;
        }
        let m = self.flow_windows.iter().sum::<f64>() / n;
        (self
            .flow_windows
            .iter()
            .map(|x| (x - m).powi(2))
            .sum::<f64>()
            / (n - 1.0))
            .sqrt()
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
        "  fit: stage 2 excess spread {:.3} cm^3/s (noise predicts {:.3}); flow model residual {:.3} cm^3/s, over a window {:.3}",
        c.fit.eps1_sigma_cm3s,
        c.fit.eps1_sigma_predicted_cm3s,
        c.fit.flow_model_residual_cm3s,
        c.fit.flow_window_sigma_cm3s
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

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    /// Coverage of `estimate +- 1.96 SE` over many seeds must be near 95 %.
    fn assert_coverage(hits: usize, n: usize, what: &str) {
        let c = hits as f64 / n as f64;
        assert!(
            (0.90..=0.985).contains(&c),
            "{what}: coverage {c:.3} ({hits}/{n})"
        );
    }

    /// Windows of a two-tank on/off run: the link regressor swings with the level, the
    /// balances are exact plus AR(1) noise (neighbouring windows share a slow misfit).
    fn windows(rng: &mut ChaCha8Rng, n: usize, c_db: f64, c_do: f64, fill: usize) -> Vec<WinAvg> {
        let e = Normal::new(0.0, 0.05).unwrap();
        let mut ar = 0.0;
        (0..n)
            .map(|i| {
                // The fill: tank 2 far from its balance, the regressors far apart.
                let (x1, x2) = if i < fill {
                    let f = i as f64 / fill as f64;
                    (120.0 + 60.0 * (1.0 - f), 60.0 + 100.0 * f)
                } else {
                    let s = ((i * 7919) % 13) as f64 / 13.0 - 0.5;
                    (171.0 + 4.0 * s, 171.5 - 1.0 * s)
                };
                ar = 0.5 * ar + e.sample(rng);
                let y1 = c_db * x1 + ar;
                let y2 = c_db * x1 - c_do * x2 + 0.7 * ar + 0.5 * e.sample(rng);
                WinAvg {
                    span: 15.0,
                    x1,
                    x2,
                    y1,
                    y2,
                    qm: y1,
                    dh1: 0.0,
                }
            })
            .collect()
    }

    #[test]
    fn mass_balance_standard_errors_cover_the_true_coefficients_over_many_seeds() {
        let (c_db, c_do) = (0.25, 0.31);
        let (mut hit1, mut hit2, mut hit3) = (0, 0, 0);
        let seeds = 400;
        for seed in 0..seeds {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let w = windows(&mut rng, 120, c_db, c_do, 0);
            let every = |_: usize| true;
            // Tank 1 (settled windows): jackknife over batches.
            let est = tank1_c_db(&w, &every);
            let se = jack_se(&jackknife(w.len(), &|k| tank1_c_db(&w, k)));
            hit1 += ((est - c_db).abs() <= 1.96 * se) as usize;
            // C_do given tank 1's C_db, with the jackknife carrying both.
            let est_do = c_do_given(&w, est, &every);
            let se_do = jack_se(&jackknife(w.len(), &|k| {
                c_do_given(&w, tank1_c_db(&w, k), k)
            }));
            hit2 += ((est_do - c_do).abs() <= 1.96 * se_do) as usize;
            // Tank 2 on its own over a run with a fill: least squares, AR(1) residuals.
            let whole = windows(&mut rng, 140, c_db, c_do, 20);
            let (t, cov) = ar1_fit(&whole, 2, &|r| ([r.x1, -r.x2], r.y2));
            hit3 += ((t[0] - c_db).abs() <= 1.96 * cov[0].sqrt()) as usize;
        }
        assert_coverage(hit1, seeds as usize, "tank 1's C_db");
        assert_coverage(hit2, seeds as usize, "C_do");
        assert_coverage(hit3, seeds as usize, "tank 2's own C_db");
    }

    #[test]
    fn the_pump_flow_jackknife_covers_the_true_steady_flow_over_many_seeds() {
        // A pump q(k) = 0.8 q(k-1) + 0.2 K u(k-3), measured with white noise, on/off switched
        // every 20-60 samples; chunks of moments as the calibration keeps them.
        let (k_pump, u_op) = (1.3, 43.0);
        let truth = k_pump * u_op;
        let seeds = 200;
        let mut hits = 0;
        for seed in 0..seeds {
            let mut rng = ChaCha8Rng::seed_from_u64(1000 + seed);
            let noise = Normal::new(0.0, 0.6).unwrap();
            let mut m = ArxMoments::new(3, 7);
            let mut chunks = Vec::new();
            let (mut q, mut u_hist) = (0.0f64, [0.0f64; 4]);
            let mut on = true;
            let mut next_switch = 30;
            for k in 0..12_000 {
                if k == next_switch {
                    on = !on;
                    next_switch += 20 + (mix(seed, k) % 40) as usize;
                }
                let u = if on { 100.0 } else { 0.0 };
                u_hist = [u, u_hist[0], u_hist[1], u_hist[2]];
                q = 0.8 * q + 0.2 * k_pump * u_hist[3];
                m.push(q + noise.sample(&mut rng), u);
                if k % 600 == 599 {
                    chunks.push(m.take_sums());
                }
            }
            let mut total = m.take_sums();
            for c in &chunks {
                total.add(c, 1.0);
            }
            let fit = total
                .fit_compensated(ArxOrder { na: 1, nb: 1, d: 3 }, true, 0.36)
                .expect("the pump model fits");
            let est = steady_flow(&fit, u_op);
            let rel = pump_flow_rel(&chunks, &fit, u_op, 0.36);
            hits += ((est - truth).abs() <= 1.96 * rel * est.abs()) as usize;
        }
        assert_coverage(hits, seeds as usize, "the pump's steady flow");
    }

    fn mix(seed: u64, k: usize) -> u64 {
        crate::campaign::mix64(seed ^ (k as u64).wrapping_mul(0x9e37_79b9))
    }

    #[test]
    fn windows_of_a_noise_free_tank_balance_exactly_whatever_the_pump_does() {
        // One tank filled by a pump switching every 3 s (noise-free samples): the quarter-mean
        // level change and the matched trapezoid integrals give Qi - A1 dH1/dt = C_db x1
        // to the integration error of the samples.
        let (a1, c_db, g2) = (80.0, 0.3, 1960.0f64);
        let (mut h1, h2) = (20.0f64, 5.0f64);
        let mut wb = WindowBuilder::new(0.1, 980.0);
        let dt = 0.001;
        for k in 0..4000 {
            let t = k as f64 * 0.1;
            let qi_at = |t: f64| {
                if (t / 3.0).floor() as i64 % 2 == 0 {
                    90.0
                } else {
                    10.0
                }
            };
            wb.push(&CalSample {
                t_s: t,
                h1_cm: h1,
                h2_cm: h2,
                qi_cm3s: qi_at(t),
                u_pct: 0.0,
            });
            for j in 0..100 {
                // The pump's flow ramps over the sample (so the trapezoid is exact).
                let tt = t + j as f64 * dt;
                let f = (tt - t) / 0.1;
                let q = (1.0 - f) * qi_at(t) + f * qi_at(t + 0.1);
                h1 += dt * (q - c_db * (g2 * (h1 - h2)).sqrt()) / a1;
            }
        }
        let w: Vec<WinAvg> = wb.windows.iter().map(|r| averages(r, a1, 100.0)).collect();
        assert!(w.len() >= 15);
        let est = tank1_c_db(&w, &|_| true);
        assert!((est / c_db - 1.0).abs() < 2e-3, "C_db {est}");
    }
}
