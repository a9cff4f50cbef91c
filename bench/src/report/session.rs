//! The report of one session (a lockstep or SocketCAN run, a `bench record` of a rig): its
//! frames streamed once from the MCAP file, decoded through the [`RoleMap`], decimated into
//! [`Envelopes`], and drawn on one time axis beside the session's summary.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use diag_node::diagnosis::Calibration;
use diag_node::estimation::detect::LrtDetector;
use serde_json::Value;

use super::envelope::{Envelopes, LaneId, SeriesId};
use super::html::{self, esc, num, table};
use super::roles::{ROLE_COUNT, Role, RoleMap, RoleValues};
use super::svg::{self, Chart, Mark, Series, XScale, color};
use super::{MAX_BUCKETS, ReportError};
use crate::recording::{RecordError, SessionReader, read_session};
use crate::score::Scorer;
use tankbench_rig::{RigProfile, Setup};

/// What the report shows beside the figures: a `summary.json` or the scorer's summary.
#[derive(Clone, Debug)]
pub enum SummarySource {
    /// Read from this file (the session directory's `summary.json`, or `--summary`).
    File(PathBuf),
    /// Computed from the recording's frames by [`Scorer`].
    Frames,
}

/// A rendered session report.
#[derive(Clone, Debug)]
pub struct SessionReport {
    pub html: String,
    /// Frames read from the recording.
    pub frames: u64,
    /// Set when the recording was cut short (crashed recorder): the report shows the frames
    /// before the cut.
    pub truncated: Option<String>,
}

/// The recorded settings a report needs, from the MCAP metadata.
struct Recorded {
    lockstep: bool,
    mode: String,
    version: String,
    /// The recorded scenario on its rig, with its calibration (None: no scenario recorded).
    setup: Option<Setup>,
    rig: RigProfile,
    scenario_name: String,
    calibration: Calibration,
    speed: f64,
    /// A lockstep session's time 0 on the recording's clock (its UTC time base; 0 for
    /// recordings made before time bases were recorded).
    start_ns: Option<u64>,
    dbc_name: String,
    notes: Vec<String>,
}

fn recorded(reader: &SessionReader, path: &Path) -> Result<Recorded, ReportError> {
    let mut notes = Vec::new();
    let tb = reader.metadata_record("tankbench");
    let mode = tb
        .and_then(|m| m.get("mode"))
        .cloned()
        .unwrap_or_else(|| "unknown".into());
    let version = tb
        .and_then(|m| m.get("version"))
        .cloned()
        .unwrap_or_default();
    let rig =
        crate::recorded::rig_of(reader, None).map_err(|e| ReportError::Input(e.to_string()))?;
    let sc = reader.metadata_record("scenario");
    let setup = match crate::recorded::setup_of(
        reader,
        &crate::recorded::RecordedOverrides::default(),
        crate::recorded::Diagnosis::On,
    ) {
        Ok(s) => s,
        Err(e) => {
            notes.push(format!(
                "The recorded scenario does not load ({e}): no setpoint, no fault list."
            ));
            None
        }
    };
    if sc.is_none() {
        notes.push(
            "The recording carries no scenario (e.g. `bench record` of a rig): no setpoint, no fault list, no ground truth unless the bus carries TruthLeak.".into(),
        );
    }
    let calibration = match &setup {
        Some(s) => s.calibration().clone(),
        None => {
            notes.push(
                "No calibration recorded: thresholds and theta0 of the bundled calibration.".into(),
            );
            Calibration::bundled()
        }
    };
    let speed = sc
        .and_then(|m| m.get("speed"))
        .and_then(|s| s.parse::<f64>().ok())
        .filter(|s| s.is_finite() && *s > 0.0)
        .unwrap_or(1.0);
    let lockstep = mode == "lockstep";
    let start_ns = lockstep.then(|| {
        sc.and_then(|m| m.get("start_ns"))
            .and_then(|v| v.parse().ok())
            .unwrap_or(0)
    });
    Ok(Recorded {
        lockstep,
        scenario_name: sc
            .and_then(|m| m.get("name"))
            .cloned()
            .or_else(|| setup.as_ref().map(|s| s.scenario.name.clone()))
            .unwrap_or_else(|| {
                path.file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default()
            }),
        dbc_name: rig.dbc_name.clone(),
        mode,
        version,
        setup,
        rig,
        calibration,
        speed,
        start_ns,
        notes,
    })
}

/// Lanes of the timeline, top to bottom.
const FLAG_ROLES: [(Role, &str); 6] = [
    (Role::LimitFlag, "stage 1 limit"),
    (Role::SlopeFlag, "stage 2 slope"),
    (Role::KalmanLrtFlag, "stage 3 Kalman LRT"),
    (Role::CusumFlag, "stage 3 CUSUM"),
    (Role::RlsFlag, "stage 4 RLS"),
    (Role::EkfFlag, "stage 5 EKF"),
];
const STATE_CODES: [u8; 4] = [1, 2, 3, 4];

/// The stage-3 LRT statistic recomputed from the residuals on the bus with the diag node's
/// own detector (the node's statistic is not on the bus).
struct LrtRecon {
    det: LrtDetector,
}

impl LrtRecon {
    fn new(cal: &Calibration) -> Result<Self, ReportError> {
        let t = &cal.thresholds;
        let det = LrtDetector::new(t.lrt_window, t.lrt_pfa, 1).map_err(|e| {
            ReportError::Input(format!("calibration thresholds lrt_window/lrt_pfa: {e}"))
        })?;
        Ok(LrtRecon { det })
    }

    /// The threshold on `|mean| sqrt(N)`: Φ^-1(1 - p_fa / 2).
    fn threshold(&self) -> f64 {
        self.det.threshold()
    }

    /// Add a residual; the statistic the node compares with its threshold (|mean| sqrt(n)
    /// over the window), signed by the window mean: a leak pulls it below -threshold.
    fn update(&mut self, z: f64) -> f64 {
        let d = self.det.update(z);
        if self.det.mean() < 0.0 {
            -d.statistic
        } else {
            d.statistic
        }
    }
}

struct Extract {
    roles: RoleMap,
    env: Envelopes,
    series: [Option<SeriesId>; ROLE_COUNT],
    lrt: Option<(LrtRecon, SeriesId)>,
    area_hi: SeriesId,
    area_lo: SeriesId,
    flag_lanes: [LaneId; 6],
    state_lanes: [LaneId; 4],
    timeout_lane: LaneId,
    interlock_lane: LaneId,
    truth_lane: LaneId,
    seen: [u64; ROLE_COUNT],
    last_h1: Option<f64>,
    two_g: f64,
}

impl Extract {
    fn new(
        roles: RoleMap,
        env: Envelopes,
        cal: &Calibration,
        lrt_on: bool,
    ) -> Result<Self, ReportError> {
        let mut env = env;
        let gap = |roles: &RoleMap, r: Role| -> u64 {
            let ms = roles.get(r).and_then(|b| b.cycle_ms).unwrap_or(1000) as u64;
            10 * ms * 1_000_000
        };
        let mut series = [None; ROLE_COUNT];
        for r in [
            Role::H1Cm,
            Role::H2Cm,
            Role::QiCm3s,
            Role::PumpCmdPct,
            Role::ResidualNorm,
            Role::CusumStat,
            Role::AHat,
            Role::LeakAreaCm2,
            Role::TrueLeakAreaCm2,
        ] {
            if roles.get(r).is_some() {
                series[r.index()] = Some(env.add_series(gap(&roles, r)));
            }
        }
        let lrt = if lrt_on {
            let recon = LrtRecon::new(cal)?;
            Some((recon, env.add_series(gap(&roles, Role::ResidualNorm))))
        } else {
            None
        };
        let est_gap = gap(&roles, Role::LeakAreaCm2);
        let area_hi = env.add_series(est_gap);
        let area_lo = env.add_series(est_gap);
        let hold =
            |r: Role| roles.get(r).and_then(|b| b.cycle_ms).unwrap_or(100) as u64 * 1_000_000;
        let status_hold = hold(Role::DiagState);
        let flag_lanes = [(); 6].map(|_| env.add_lane(status_hold));
        let state_lanes = [(); 4].map(|_| env.add_lane(status_hold));
        let timeout_lane = env.add_lane(status_hold);
        let interlock_lane = env.add_lane(status_hold);
        let truth_lane = env.add_lane(hold(Role::TrueFaultActive));
        Ok(Extract {
            roles,
            env,
            series,
            lrt,
            area_hi,
            area_lo,
            flag_lanes,
            state_lanes,
            timeout_lane,
            interlock_lane,
            truth_lane,
            seen: [0; ROLE_COUNT],
            last_h1: None,
            two_g: 2.0 * cal.rig.g_cm_s2,
        })
    }

    #[inline]
    fn frame(&mut self, t_ns: u64, frame: &tankbench_dbc::CanFrame) {
        let mut v: RoleValues = [None; ROLE_COUNT];
        if !self.roles.decode(frame, &mut v) {
            return;
        }
        for (i, x) in v.iter().enumerate() {
            if let Some(x) = *x {
                self.seen[i] += 1;
                if let Some(id) = self.series[i] {
                    self.env.push(id, t_ns, x);
                }
            }
        }
        let get = |r: Role| v[r.index()];
        if let Some(h1) = get(Role::H1Cm) {
            self.last_h1 = Some(h1);
        }
        if let (Some(z), Some((recon, id))) = (get(Role::ResidualNorm), self.lrt.as_mut()) {
            let stat = recon.update(z);
            self.env.push(*id, t_ns, stat);
        }
        for (k, (r, _)) in FLAG_ROLES.iter().enumerate() {
            if let Some(f) = get(*r) {
                self.env.push_lane(self.flag_lanes[k], t_ns, f != 0.0);
            }
        }
        if let Some(s) = get(Role::DiagState) {
            for (k, code) in STATE_CODES.iter().enumerate() {
                self.env
                    .push_lane(self.state_lanes[k], t_ns, s == *code as f64);
            }
        }
        if let Some(f) = get(Role::SensorTimeout) {
            self.env.push_lane(self.timeout_lane, t_ns, f != 0.0);
        }
        if let Some(f) = get(Role::Interlock) {
            self.env.push_lane(self.interlock_lane, t_ns, f != 0.0);
        }
        if let Some(f) = get(Role::TrueFaultActive) {
            self.env.push_lane(self.truth_lane, t_ns, f != 0.0);
        }
        if let (Some(area), Some(ci)) = (get(Role::LeakAreaCm2), get(Role::LeakFlowCi95Cm3s)) {
            // The bus carries the flow's 95 % half-width, not the area's: Q_l = C_dl
            // sqrt(2 g H1) (eq. 2) converts it at the measured level.
            if let Some(h1) = self.last_h1.filter(|h| *h > 0.5) {
                let half = ci / (self.two_g * h1).sqrt();
                self.env.push(self.area_hi, t_ns, area + half);
                self.env.push(self.area_lo, t_ns, area - half);
            }
        }
    }
}

/// Maps recorded timestamps to session time: simulated ns in lockstep; for a SocketCAN
/// recording (kernel timestamps), ns since the first frame times the run's speed.
struct TimeBase {
    t0_ns: Option<u64>,
    speed: f64,
}

impl TimeBase {
    #[inline]
    fn session_ns(&mut self, t_ns: u64) -> u64 {
        let t0 = *self.t0_ns.get_or_insert(t_ns);
        let d = t_ns.saturating_sub(t0);
        if self.speed == 1.0 {
            d
        } else {
            (d as f64 * self.speed) as u64
        }
    }
}

fn s(ns: u64) -> f64 {
    ns as f64 * 1e-9
}

fn line(env: &Envelopes, id: SeriesId) -> Mark {
    Mark::Line {
        segments: env
            .segments(id)
            .into_iter()
            .map(|seg| seg.into_iter().map(|(t, v)| (s(t), v)).collect())
            .collect(),
        dashed: false,
    }
}

fn hline(end_s: f64, v: f64) -> Mark {
    Mark::Line {
        segments: vec![vec![(0.0, v), (end_s, v)]],
        dashed: true,
    }
}

/// Read `summary.json` (any JSON object; the report shows the fields it knows).
pub fn read_summary_file(path: &Path) -> Result<Value, ReportError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| ReportError::Input(format!("{}: cannot read: {e}", path.display())))?;
    let v: Value = serde_json::from_str(&text)
        .map_err(|e| ReportError::Input(format!("{}: not JSON: {e}", path.display())))?;
    if !v.is_object() {
        return Err(ReportError::Input(format!(
            "{}: not a summary (a JSON object expected)",
            path.display()
        )));
    }
    Ok(v)
}

/// Build the report of the recording `mcap`; beside the figures the summary of `summary`.
///
/// `roles` binds the recording's signals to the figures; `None`: the bundled tank.dbc with the
/// diag node's default bindings. (A rig profile recorded in the metadata resolves its own
/// map with [`RoleMap::resolve`] from the rig's DBC and bindings.)
pub fn session_report(
    mcap: &Path,
    summary_source: &SummarySource,
    roles: Option<RoleMap>,
) -> Result<SessionReport, ReportError> {
    let summary_file = match summary_source {
        SummarySource::File(p) => Some(read_summary_file(p)?),
        SummarySource::Frames => None,
    };
    let reader = read_session(mcap).map_err(ReportError::Record)?;
    let rec = recorded(&reader, mcap)?;
    let roles = roles.unwrap_or_else(|| RoleMap::resolve(&rec.rig));
    let speed = if rec.lockstep { 1.0 } else { rec.speed };
    let mut tb = TimeBase {
        t0_ns: rec.start_ns,
        speed,
    };
    // The grid: when the file's statistics give its span, a width with no merge.
    let width = match reader.statistics() {
        Some(st) if st.message_end_ns > 0 => {
            let start = rec.start_ns.unwrap_or(st.message_start_ns);
            let span = (st.message_end_ns.saturating_sub(start) as f64 * speed) as u64;
            Envelopes::width_for_span(span, MAX_BUCKETS)
        }
        _ => 100_000_000,
    };
    let lrt_on = rec
        .setup
        .as_ref()
        .is_none_or(|s| s.scenario.node.status_period_ms == s.scenario.sensors.period_ms);
    let mut ex = Extract::new(
        roles,
        Envelopes::new(width, MAX_BUCKETS),
        &rec.calibration,
        lrt_on,
    )?;
    // Beside the figures: the summary file, or the scorer's summary over the same frames.
    enum Beside {
        File(Value),
        Scorer(Box<Scorer>),
    }
    // The scorer sees session time (0 at the session's start), as the figures do.
    let mut beside = match (summary_file, &rec.setup) {
        (Some(v), _) => Beside::File(v),
        (None, Some(setup)) => Beside::Scorer(Box::new(
            crate::session::scorer_for(setup, &rec.mode, 0).with_speed(speed),
        )),
        (None, None) => Beside::Scorer(Box::new(Scorer::new(
            &rec.scenario_name,
            &rec.mode,
            crate::score::ScoredBus::of(&rec.rig),
            0,
            vec![],
            f64::NAN,
            false,
        ))),
    };
    let mut frames = 0u64;
    let mut truncated = None;
    for item in reader.frames() {
        match item {
            Ok(tf) => {
                frames += 1;
                let t = tb.session_ns(tf.t_ns);
                if let Beside::Scorer(sc) = &mut beside {
                    sc.observe(t, &tf.frame);
                }
                ex.frame(t, &tf.frame);
            }
            // The caller says so (SessionReport::truncated); the page shows a warning.
            Err(e @ RecordError::Truncated { .. }) => truncated = Some(e.to_string()),
            Err(e) => return Err(ReportError::Record(e)),
        }
    }
    if frames == 0 {
        return Err(ReportError::Input(format!(
            "{}: no frames to report",
            mcap.display()
        )));
    }
    let summary = match beside {
        Beside::File(v) => v,
        Beside::Scorer(sc) => {
            let dur = rec
                .setup
                .as_ref()
                .map(|s| s.scenario.duration_s)
                .unwrap_or(s(ex.env.end_ns()));
            // A Summary always serialises (non-finite numbers become null).
            serde_json::to_value(sc.finish(dur)).unwrap_or(Value::Null)
        }
    };
    let source = match summary_source {
        SummarySource::File(p) => format!("from {}", p.display()),
        SummarySource::Frames => {
            "computed from the recording's frames by the bench's scorer".to_string()
        }
    };
    let html = render(
        mcap,
        &rec,
        &ex,
        &summary,
        &source,
        frames,
        truncated.as_deref(),
    );
    Ok(SessionReport {
        html,
        frames,
        truncated,
    })
}

fn onset_series(rec: &Recorded) -> Option<Series> {
    let sc = &rec.setup.as_ref()?.scenario;
    let mut lines = Vec::new();
    for f in &sc.faults {
        lines.push((
            f.at_s,
            format!(
                "{} onset at {} s ({} = {})",
                f.kind.name(),
                f.at_s,
                f.kind.magnitude_field(),
                f.magnitude()
            ),
        ));
        if let Some(u) = f.until_s {
            lines.push((u, format!("{} ends at {u} s", f.kind.name())));
        }
    }
    (!lines.is_empty()).then(|| Series::new("fault onset", color::RED, Mark::VLines { lines }))
}

fn time_chart(id: &str, title: &str, end_s: f64, y_title: &str) -> Chart {
    let (_, unit) = svg::time_ticks(end_s);
    Chart::new(
        id,
        title,
        XScale::Time { end_s },
        &format!("session time ({unit})"),
        y_title,
    )
}

fn render(
    mcap: &Path,
    rec: &Recorded,
    ex: &Extract,
    summary: &Value,
    source: &str,
    frames: u64,
    truncated: Option<&str>,
) -> String {
    let env = &ex.env;
    let duration_s = rec
        .setup
        .as_ref()
        .map(|s| s.scenario.duration_s)
        .unwrap_or(0.0);
    let end_s = s(env.end_ns()).max(duration_s).max(1e-3);
    let cal = &rec.calibration;
    let onsets = onset_series(rec);
    let sid = |r: Role| ex.series[r.index()];
    let has = |r: Role| sid(r).is_some_and(|id| env.samples(id) > 0);
    let with_onsets = |mut c: Chart| {
        if let Some(o) = &onsets {
            c.series.push(o.clone());
        }
        c
    };
    let mut charts = Vec::new();

    // 1. Levels with the setpoint.
    let mut c = time_chart(
        "fig-levels",
        "Levels H1 and H2 with the setpoint",
        end_s,
        "level (cm)",
    );
    for (r, name, col) in [
        (Role::H1Cm, "H1", color::BLUE),
        (Role::H2Cm, "H2", color::SKY),
    ] {
        if let Some(id) = sid(r) {
            c.series.push(Series::new(name, col, line(env, id)));
        }
    }
    if let Some(sc) = rec.setup.as_ref().map(|s| &s.scenario)
        && (has(Role::H1Cm) || has(Role::H2Cm))
    {
        c.series.push(Series::new(
            format!("setpoint {} cm", sc.controller.setpoint_cm),
            color::BLACK,
            hline(end_s, sc.controller.setpoint_cm),
        ));
    }
    charts.push(with_onsets(c));

    // 2. Pump command and inflow.
    let mut c = time_chart(
        "fig-pump",
        "Pump command and inflow Qi",
        end_s,
        "pump command (%)",
    );
    c.y2_title = Some("inflow Qi (cm³/s)".into());
    if let Some(id) = sid(Role::PumpCmdPct) {
        c.series
            .push(Series::new("pump command", color::ORANGE, line(env, id)));
    }
    if let Some(id) = sid(Role::QiCm3s) {
        c.series
            .push(Series::new("Qi", color::GREEN, line(env, id)).right());
    }
    charts.push(with_onsets(c));

    // 3. Kalman residual and its LRT.
    let t = &cal.thresholds;
    let mut c = time_chart(
        "fig-residual",
        "Stage 3: Kalman residual and likelihood-ratio test",
        end_s,
        "normalised residual (σ)",
    );
    if let Some(id) = sid(Role::ResidualNorm) {
        c.series.push(Series::new(
            "residual e/σ (ResidualNorm)",
            color::GREY,
            line(env, id),
        ));
    }
    if let Some((det, id)) = &ex.lrt {
        if env.samples(*id) > 0 {
            c.series.push(Series::new(
                format!("LRT statistic, window of {}", t.lrt_window),
                color::BLUE,
                line(env, *id),
            ));
            c.series.push(Series::new(
                format!("LRT threshold −{:.2} (p_fa {})", det.threshold(), t.lrt_pfa),
                color::RED,
                hline(end_s, -det.threshold()),
            ));
        }
        c.notes.push(format!(
            "The node raises kalman_lrt when the mean of the last N = {} normalised residuals times √N falls below −Φ⁻¹(1 − p_fa/2) = −{:.3} (eqs. 14-15). The bus carries the residual, not this statistic: it is recomputed here from DiagStatus.ResidualNorm (0.01 σ steps) with the node's own detector; it differs from the node's during the first window after the filter arms.",
            t.lrt_window,
            det.threshold()
        ));
    } else {
        c.notes.push(
            "The LRT statistic is not recomputed: the DiagStatus period differs from the sample period, so the residuals on the bus are not the node's samples.".into(),
        );
    }
    charts.push(with_onsets(c));

    // 4. CUSUM.
    let mut c = time_chart(
        "fig-cusum",
        "Stage 3: CUSUM of the residual",
        end_s,
        "CUSUM g⁻ (σ)",
    );
    if let Some(id) = sid(Role::CusumStat)
        && env.samples(id) > 0
    {
        c.series.push(Series::new(
            "CUSUM statistic (CusumStat)",
            color::PURPLE,
            line(env, id),
        ));
        c.series.push(Series::new(
            format!("threshold h = {}", t.cusum_h),
            color::RED,
            hline(end_s, t.cusum_h),
        ));
    }
    c.notes.push(format!(
        "One-sided CUSUM g⁻(k) = max(0, g⁻(k−1) − z(k) − ν), ν = {}; cusum raises when g⁻ > h.",
        t.cusum_drift
    ));
    charts.push(with_onsets(c));

    // 5. RLS.
    let mut c = time_chart(
        "fig-rls",
        "Stage 4: RLS estimate a_hat against theta0",
        end_s,
        "a_hat (eq. 20)",
    );
    if let Some(id) = sid(Role::AHat)
        && env.samples(id) > 0
    {
        c.series
            .push(Series::new("a_hat (AHat)", color::BLUE, line(env, id)));
        // eq. 20's pole of the leak-free tank is 1 at any operating point (DiagEstimate.AHat).
        c.series.push(Series::new(
            "leak-free: a = 1",
            color::BLACK,
            hline(end_s, 1.0),
        ));
    }
    c.notes.push(
        "The pump gain ratio (the flow the pump delivers at the operating point over theta0's, stage 4's pump fingerprint) is not on the bus: not plotted.".into(),
    );
    charts.push(with_onsets(c));

    // 6. EKF leak area.
    let mut c = time_chart(
        "fig-leak",
        "Stage 5: EKF leak area with its 95 % band against the ground truth",
        end_s,
        "leak area C_dl (cm²)",
    );
    if env.samples(ex.area_hi) > 0 {
        let upper = env.edge(ex.area_hi, true);
        let lower = env.edge(ex.area_lo, false);
        let polygons = upper
            .into_iter()
            .zip(lower)
            .map(|(u, l)| {
                u.into_iter()
                    .chain(l.into_iter().rev())
                    .map(|(t, v)| (s(t), v))
                    .collect()
            })
            .collect();
        c.series
            .push(Series::new("95 % band", color::SKY, Mark::Area { polygons }).clipped());
    }
    if let Some(id) = sid(Role::LeakAreaCm2) {
        c.series.push(Series::new(
            "EKF estimate (LeakArea_cm2)",
            color::BLUE,
            line(env, id),
        ));
    }
    if let Some(id) = sid(Role::TrueLeakAreaCm2)
        && env.samples(id) > 0
    {
        c.series.push(Series::new(
            "ground truth (TrueLeakArea_cm2)",
            color::BLACK,
            line(env, id),
        ));
    }
    c.notes.push(
        "The band is the leak flow's 95 % half-width (LeakFlowCi95_cm3s) over sqrt(2 g H1) (eq. 2) at the measured H1: the area's own half-width is not on the bus, and this conversion leaves out the level's uncertainty. The y axis fits the estimate and the truth; the band (wide while the filter forgets its initial covariance) is clipped to it.".into(),
    );
    charts.push(with_onsets(c));

    // 7. Timeline.
    let state_label = |code: u8| {
        ex.roles
            .get(Role::DiagState)
            .and_then(|b| b.values.iter().find(|(v, _)| *v == code as i64))
            .map(|(_, l)| l.clone())
            .unwrap_or_else(|| format!("state {code}"))
    };
    let mut lanes: Vec<(String, LaneId, &'static str)> = Vec::new();
    for (k, (_, name)) in FLAG_ROLES.iter().enumerate() {
        lanes.push((name.to_string(), ex.flag_lanes[k], color::BLUE));
    }
    for (k, code) in STATE_CODES.iter().enumerate() {
        let col = if *code == 4 {
            color::PURPLE
        } else {
            color::VERMILLION
        };
        lanes.push((
            format!("state {}", state_label(*code)),
            ex.state_lanes[k],
            col,
        ));
    }
    lanes.push(("sensor timeout".into(), ex.timeout_lane, color::GREY));
    lanes.push(("interlock".into(), ex.interlock_lane, color::GREY));
    lanes.push(("truth: fault active".into(), ex.truth_lane, color::GREEN));
    let mut c = time_chart(
        "fig-timeline",
        "Stage flags, diagnosis states and the ground truth",
        end_s,
        "flag / state",
    );
    c.lanes = Some(lanes.iter().map(|l| l.0.clone()).collect());
    for (i, (name, id, col)) in lanes.iter().enumerate() {
        let spans = env
            .spans(*id)
            .into_iter()
            .map(|(a, b)| (s(a), s(b)))
            .collect();
        c.series.push(Series::new(
            name.clone(),
            col,
            Mark::Spans { lane: i, spans },
        ));
    }
    charts.push(with_onsets(c));

    let mut figures = String::with_capacity(512 * 1024);
    for c in &charts {
        svg::render(c, &mut figures);
    }

    // Header.
    let name = summary
        .get("scenario")
        .and_then(Value::as_str)
        .filter(|s| !s.is_empty())
        .unwrap_or(&rec.scenario_name);
    let mut header = String::new();
    let _ = write!(
        header,
        "<h1>tankbench session report: {}</h1><p>{} · mode {} · {:.1} s of session time · {} frames · DBC {} · tankbench {}</p>",
        esc(name),
        esc(&mcap.display().to_string()),
        esc(summary
            .get("mode")
            .and_then(Value::as_str)
            .unwrap_or(&rec.mode)),
        end_s,
        frames,
        esc(&rec.dbc_name),
        esc(&rec.version)
    );
    let mut warnings: Vec<String> = Vec::new();
    if let Some(t) = truncated {
        warnings.push(format!("The recording is incomplete: {t}."));
    }
    let aside = aside(rec, ex, summary, source);
    html::page(
        &format!("tankbench report: {name}"),
        &header,
        &warnings,
        &figures,
        &aside,
        "",
    )
}

fn fmt_v(v: Option<&Value>, d: usize, unit: &str) -> String {
    match v {
        Some(Value::Number(n)) => num(n.as_f64().unwrap_or(f64::NAN), d, unit),
        Some(Value::String(s)) if !s.is_empty() => s.clone(),
        Some(Value::Bool(b)) => b.to_string(),
        _ => "–".into(),
    }
}

fn aside(rec: &Recorded, ex: &Extract, summary: &Value, source: &str) -> String {
    let mut o = String::new();
    let _ = write!(o, "<p class=\"muted\">Summary {}.</p>", esc(source));
    let g = |k: &str| summary.get(k);
    // Verdicts (a list of {name, passed, detail}) when the summary carries them.
    if let Some(Value::Array(vs)) = g("verdicts")
        && !vs.is_empty()
    {
        o.push_str("<h2>Verdicts</h2>");
        let rows: Vec<Vec<String>> = vs
            .iter()
            .map(|v| {
                let passed = v.get("passed").and_then(Value::as_bool);
                vec![
                    esc(&fmt_v(v.get("name"), 3, "")),
                    match passed {
                        Some(true) => "<span class=\"pass\">PASS</span>".into(),
                        Some(false) => "<span class=\"fail\">FAIL</span>".into(),
                        None => "–".into(),
                    },
                    esc(&fmt_v(v.get("detail"), 3, "")),
                ]
            })
            .collect();
        html::raw_cell_table(
            &mut o,
            "verdicts",
            &["expectation", "verdict", "detail"],
            &rows,
        );
    }
    // Detections.
    o.push_str("<h2>Detections</h2>");
    let det: Vec<Vec<String>> = g("detections")
        .and_then(Value::as_array)
        .map(|a| {
            a.iter()
                .map(|d| {
                    vec![
                        fmt_v(d.get("stage"), 0, ""),
                        fmt_v(d.get("t_s"), 1, "s"),
                        fmt_v(d.get("delay_s"), 1, "s"),
                    ]
                })
                .collect()
        })
        .unwrap_or_default();
    if det.is_empty() {
        o.push_str("<p class=\"muted\">No stage flag or state rose at or after a fault onset.</p>");
    } else {
        table(
            &mut o,
            "detections",
            &["stage / state", "at", "delay after onset"],
            &det,
        );
    }
    let fa = g("false_alarms").and_then(Value::as_array);
    let n_fa = fa.map(Vec::len).unwrap_or(0);
    let _ = write!(o, "<h2>False alarms ({n_fa})</h2>");
    if let Some(fa) = fa.filter(|a| !a.is_empty()) {
        let rows: Vec<Vec<String>> = fa
            .iter()
            .take(20)
            .map(|d| vec![fmt_v(d.get("stage"), 0, ""), fmt_v(d.get("t_s"), 1, "s")])
            .collect();
        table(&mut o, "false-alarms", &["stage / state", "at"], &rows);
        if n_fa > 20 {
            let _ = write!(o, "<p class=\"muted\">… and {} more.</p>", n_fa - 20);
        }
    } else {
        o.push_str("<p class=\"muted\">None before the first fault onset.</p>");
    }
    // Ground truth.
    if let Some(f) = g("faults")
        .and_then(Value::as_array)
        .filter(|a| !a.is_empty())
    {
        o.push_str("<h2>Faults (ground truth)</h2>");
        let rows: Vec<Vec<String>> = f
            .iter()
            .map(|x| {
                vec![
                    fmt_v(x.get("kind"), 0, ""),
                    fmt_v(x.get("onset_s"), 1, "s"),
                    fmt_v(x.get("magnitude"), 5, ""),
                    fmt_v(x.get("ramp_s"), 1, "s"),
                ]
            })
            .collect();
        table(
            &mut o,
            "faults",
            &["kind", "onset", "magnitude", "ramp"],
            &rows,
        );
    }
    // Estimate against the truth.
    if let Some(e) = g("estimate") {
        o.push_str("<h2>Estimate at the end against the truth</h2>");
        let ge = |k: &str| e.get(k);
        let rows = vec![
            vec!["state".into(), fmt_v(ge("state"), 0, ""), "".into()],
            vec![
                "isolated fault".into(),
                fmt_v(ge("isolated_fault"), 0, ""),
                fmt_v(ge("true_fault_kind"), 0, ""),
            ],
            vec!["degree".into(), fmt_v(ge("degree"), 0, ""), "".into()],
            vec![
                "leak area".into(),
                fmt_v(ge("leak_area_cm2"), 5, "cm²"),
                fmt_v(ge("true_leak_area_cm2"), 5, "cm²"),
            ],
            vec![
                "leak flow".into(),
                format!(
                    "{} ± {}",
                    fmt_v(ge("leak_flow_cm3s"), 2, ""),
                    fmt_v(ge("leak_flow_ci95_cm3s"), 2, "cm³/s")
                ),
                fmt_v(ge("true_leak_flow_cm3s"), 2, "cm³/s"),
            ],
            vec![
                "a_hat".into(),
                fmt_v(ge("a_hat"), 5, ""),
                "leak-free 1".to_string(),
            ],
        ];
        table(&mut o, "estimate", &["", "diagnosis", "truth"], &rows);
    }
    // Control.
    if let Some(c) = g("control") {
        o.push_str("<h2>Control</h2>");
        let sp = c.get("setpoint_cm").and_then(Value::as_f64);
        if sp.is_none_or(|v| !v.is_finite()) {
            o.push_str("<p class=\"muted\">No setpoint known (the recording has no scenario): no control figures.</p>");
        } else {
            let rows = vec![
                vec!["setpoint".into(), fmt_v(c.get("setpoint_cm"), 2, "cm")],
                vec![
                    format!(
                        "settled (±{} cm for 30 s)",
                        fmt_v(c.get("settle_band_cm"), 1, "")
                    ),
                    match c.get("settled_at_s") {
                        Some(Value::Null) | None => "never".into(),
                        v => fmt_v(v, 1, "s"),
                    },
                ],
                vec![
                    "IAE after settling".into(),
                    fmt_v(c.get("iae_cm_s"), 1, "cm s"),
                ],
                vec![
                    "max |e| after settling".into(),
                    fmt_v(c.get("max_abs_error_cm"), 3, "cm"),
                ],
                vec![
                    "mean |e| after settling".into(),
                    fmt_v(c.get("mean_abs_error_cm"), 3, "cm"),
                ],
            ];
            table(&mut o, "control", &["", ""], &rows);
        }
    }
    if let Some(l) =
        g("latency").filter(|l| l.get("samples").and_then(Value::as_u64).unwrap_or(0) > 0)
    {
        o.push_str("<h2>Loop latency (sensor frame to pump command)</h2>");
        let rows = vec![vec![
            fmt_v(l.get("p50_ms"), 3, "ms"),
            fmt_v(l.get("p99_ms"), 3, "ms"),
            fmt_v(l.get("max_ms"), 3, "ms"),
            fmt_v(l.get("samples"), 0, ""),
        ]];
        table(&mut o, "latency", &["p50", "p99", "max", "samples"], &rows);
    }
    // Signals and what the bus lacks.
    o.push_str("<h2>Signals</h2>");
    let rows: Vec<Vec<String>> = Role::ALL
        .iter()
        .map(|&r| {
            let b = ex.roles.get(r);
            vec![
                r.name().to_string(),
                b.map(|b| b.label.clone())
                    .unwrap_or_else(|| "not bound".into()),
                ex.seen[r.index()].to_string(),
            ]
        })
        .collect();
    table(&mut o, "signals", &["role", "signal", "values"], &rows);
    o.push_str("<h2>Not on the bus</h2><ul class=\"missing\">");
    for m in MISSING {
        let _ = write!(o, "<li>{}</li>", esc(m));
    }
    for &r in &Role::ALL {
        match ex.roles.get(r) {
            None => {
                let _ = write!(o, "<li>{}: not bound for this rig.</li>", esc(r.name()));
            }
            Some(b) if ex.seen[r.index()] == 0 => {
                let _ = write!(
                    o,
                    "<li>{} ({}): no frames in this recording.</li>",
                    esc(r.name()),
                    esc(&b.label)
                );
            }
            Some(_) => {}
        }
    }
    o.push_str("</ul>");
    if !rec.notes.is_empty() {
        o.push_str("<h2>Notes</h2><ul class=\"missing\">");
        for n in &rec.notes {
            let _ = write!(o, "<li>{}</li>", esc(n));
        }
        o.push_str("</ul>");
    }
    o
}

/// What the figures would show but the bus does not carry.
pub const MISSING: [&str; 4] = [
    "Stage 3 LRT statistic (the diag node's KalmanOutput.lrt_stat): recomputed from ResidualNorm.",
    "Stage 3 flow-channel residual and alarm (flow_residual_norm, flow_alarm): the isolation's pump/flow-sensor evidence.",
    "Stage 4 pump gain ratio and its sigma (RlsOutput.pump_gain_ratio, pump_gain_sigma): not plotted.",
    "Stage 5 leak-area 95 % half-width (EkfOutput.area_ci95_cm2): derived from LeakFlowCi95_cm3s.",
];

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lockstep::{FrameSink, Lockstep, Sender};
    use crate::report::{ReportInput, ReportOptions, write_report};
    use tankbench_dbc::CanFrame;
    use tankbench_dbc::msg::{
        DiagEstimate, DiagStatus, PlantInflow, PlantLevels, PumpCmd, TruthLeak,
    };

    const LEAK_SCENARIO: &str = r#"
name = "report-leak"
duration_s = 700
seed = 3
[controller]
kind = "pi"
setpoint_cm = 30
[[fault]]
kind = "leak"
at_s = 400
area_cm2 = 0.02
"#;

    /// A temporary directory, removed when dropped unless the test failed.
    struct TmpDir(PathBuf);
    impl TmpDir {
        fn new(tag: &str) -> TmpDir {
            let d =
                std::env::temp_dir().join(format!("tankbench-report-{tag}-{}", std::process::id()));
            let _ = std::fs::remove_dir_all(&d);
            std::fs::create_dir_all(&d).unwrap();
            TmpDir(d)
        }
    }
    impl std::ops::Deref for TmpDir {
        type Target = Path;
        fn deref(&self) -> &Path {
            &self.0
        }
    }
    impl Drop for TmpDir {
        fn drop(&mut self) {
            if !std::thread::panicking() {
                let _ = std::fs::remove_dir_all(&self.0);
            }
        }
    }

    /// A recorded lockstep session: DIR/session.mcap and DIR/summary.json.
    fn session_dir(tag: &str) -> TmpDir {
        let dir = TmpDir::new(tag);
        let path = dir.join("report-leak.toml");
        std::fs::write(&path, LEAK_SCENARIO).unwrap();
        let setup = Setup::load(&path, &tankbench_rig::Overrides::default()).unwrap();
        crate::session::run_lockstep_session(&setup, &dir).unwrap();
        dir
    }

    /// A setup of scenario text on the bundled rig with the bundled calibration.
    fn setup_of_text(text: &str) -> Setup {
        let src = tankbench_rig::SourceFile {
            path: "leak.toml".into(),
            text: text.to_string(),
        };
        let (s, rig) = tankbench_rig::Scenario::from_source(&src, None).unwrap();
        Setup::from_parts(s, rig, Calibration::bundled()).unwrap()
    }

    fn parse(html: &str) -> roxmltree::Document<'_> {
        roxmltree::Document::parse_with_options(
            html,
            roxmltree::ParsingOptions {
                allow_dtd: true,
                ..Default::default()
            },
        )
        .unwrap_or_else(|e| panic!("the report is not well-formed: {e}"))
    }

    /// Rows of the table of class `class`, as cell texts.
    fn table_rows(doc: &roxmltree::Document, class: &str) -> Vec<Vec<String>> {
        doc.descendants()
            .filter(|n| n.has_tag_name("table") && n.attribute("class") == Some(class))
            .flat_map(|t| t.descendants().filter(|n| n.has_tag_name("tr")).skip(1))
            .map(|tr| {
                tr.children()
                    .filter(|c| c.is_element())
                    .map(|c| {
                        c.descendants()
                            .filter(|d| d.is_text())
                            .filter_map(|d| d.text())
                            .collect::<String>()
                    })
                    .collect()
            })
            .collect()
    }

    fn series<'a>(doc: &'a roxmltree::Document, fig: &str) -> Vec<roxmltree::Node<'a, 'a>> {
        let f = doc
            .descendants()
            .find(|n| n.attribute("id") == Some(fig))
            .unwrap_or_else(|| panic!("no figure {fig}"));
        f.descendants()
            .filter(|n| n.attribute("class") == Some("series"))
            .collect()
    }

    #[test]
    fn session_report_is_well_formed_self_contained_and_draws_every_figure() {
        let dir = session_dir("figures");
        let w = write_report(&ReportOptions {
            input: dir.to_path_buf(),
            out: None,
            summary: None,
        })
        .unwrap();
        assert_eq!(w.path, dir.join("report.html"));
        let html = std::fs::read_to_string(&w.path).unwrap();
        assert!(
            !html.contains("http://") && !html.contains("https://"),
            "an external URL"
        );
        for tag in [
            "<script", "<link", "<img", "<iframe", "<object", "@import", "url(http",
        ] {
            assert!(!html.contains(tag), "the page contains {tag}");
        }
        let doc = parse(&html);
        for n in doc.descendants() {
            for a in ["src", "href"] {
                assert!(n.attribute(a).is_none(), "{a} on <{}>", n.tag_name().name());
            }
        }
        let figs = [
            "fig-levels",
            "fig-pump",
            "fig-residual",
            "fig-cusum",
            "fig-rls",
            "fig-leak",
            "fig-timeline",
        ];
        for fig in figs {
            let ss = series(&doc, fig);
            assert!(!ss.is_empty(), "{fig}: no series");
            for s in &ss {
                let name = s.attribute("data-name").unwrap();
                let claimed: usize = s.attribute("data-points").unwrap().parse().unwrap();
                let drawn: usize = s
                    .descendants()
                    .map(|n| match n.tag_name().name() {
                        "polyline" | "polygon" => n.attribute("points").unwrap().split(' ').count(),
                        "rect" | "circle" | "line" => 1,
                        _ => 0,
                    })
                    .sum();
                assert_eq!(claimed, drawn, "{fig}/{name}: data-points vs drawn");
            }
            // The data series of each figure have points (the timeline: the slope lane).
            let first = &ss[0];
            assert!(
                first.attribute("data-points").unwrap() != "0" || fig == "fig-timeline",
                "{fig}: {} drew nothing",
                first.attribute("data-name").unwrap()
            );
        }
        // The fault onset is marked on every figure, the threshold lines are drawn.
        for fig in figs {
            assert!(
                series(&doc, fig)
                    .iter()
                    .any(|s| s.attribute("data-name") == Some("fault onset")),
                "{fig}: no fault onset"
            );
        }
        assert!(html.contains("LRT threshold −5.33"));
        assert!(html.contains("threshold h = 25"));
        let slope = series(&doc, "fig-timeline")
            .into_iter()
            .find(|s| s.attribute("data-name") == Some("stage 2 slope"))
            .unwrap();
        assert_ne!(
            slope.attribute("data-points"),
            Some("0"),
            "the slope flag never rose"
        );
        // Beside the figures: the summary's detections, and no verdicts block without verdicts.
        let det = table_rows(&doc, "detections");
        assert!(det.iter().any(|r| r[0] == "leak_detected"), "{det:?}");
        assert!(!html.contains("Verdicts"));
    }

    #[test]
    fn a_bare_recording_gets_the_scorers_summary_and_a_summary_with_verdicts_shows_them() {
        let dir = session_dir("bare");
        let out = dir.join("r.html");
        write_report(&ReportOptions {
            input: dir.join("session.mcap"),
            out: Some(out.clone()),
            summary: None,
        })
        .unwrap();
        let bare = std::fs::read_to_string(&out).unwrap();
        let from_dir = session_report(
            &dir.join("session.mcap"),
            &SummarySource::File(dir.join("summary.json")),
            None,
        )
        .unwrap()
        .html;
        assert!(bare.contains("computed from the recording&#39;s frames"));
        // The scorer over the recorded frames finds the same detections as the run.
        let (a, b) = (parse(&bare), parse(&from_dir));
        assert_eq!(table_rows(&a, "detections"), table_rows(&b, "detections"));
        assert_eq!(table_rows(&a, "control"), table_rows(&b, "control"));
        // Verdicts, when the summary carries them.
        let mut v: Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap())
                .unwrap();
        v["verdicts"] = serde_json::json!([
            {"name": "leak_detected within 60 s", "passed": true, "detail": "after 19.2 s"},
            {"name": "no false alarm", "passed": false, "detail": "1 false alarm <cusum>"}
        ]);
        let sp = out.with_file_name("with-verdicts.json");
        std::fs::write(&sp, v.to_string()).unwrap();
        let html = session_report(&dir.join("session.mcap"), &SummarySource::File(sp), None)
            .unwrap()
            .html;
        let doc = parse(&html);
        let rows = table_rows(&doc, "verdicts");
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[0][1], "PASS");
        assert_eq!(rows[1][1], "FAIL");
        assert_eq!(rows[1][2], "1 false alarm <cusum>");
    }

    struct StatusSink(Vec<(u64, DiagStatus)>);
    impl FrameSink for StatusSink {
        type Error = std::convert::Infallible;
        fn on_frame(&mut self, t: u64, f: &CanFrame, _: Sender) -> Result<(), Self::Error> {
            if f.id == DiagStatus::ID
                && let Ok(s) = DiagStatus::decode(f)
            {
                self.0.push((t, s));
            }
            Ok(())
        }
    }

    #[test]
    fn the_recomputed_lrt_statistic_crosses_the_threshold_where_the_node_raises_kalman_lrt() {
        let setup = setup_of_text(LEAK_SCENARIO);
        let base = setup.scenario.start_utc_ns;
        let cal = Calibration::bundled();
        let mut ls = Lockstep::new(&setup).unwrap();
        let mut sink = StatusSink(Vec::new());
        ls.run(&mut sink).unwrap();
        let mut recon = LrtRecon::new(&cal).unwrap();
        let thr = recon.threshold();
        let (mut agree, mut total, mut flagged) = (0, 0, 0);
        for (t, s) in &sink.0 {
            let stat = recon.update(s.residual_norm);
            // From 300 s on the node's window is full (it arms about a minute after the fill).
            if *t >= base + 300_000_000_000 {
                total += 1;
                flagged += s.kalman_lrt_flag as usize;
                // The bus rounds the residual to 0.01 sigma: allow that much at the threshold.
                let ours = stat <= -thr;
                let near = (stat + thr).abs() < 0.01 * (cal.thresholds.lrt_window as f64).sqrt();
                if ours == (s.kalman_lrt_flag == 1) || near {
                    agree += 1;
                }
            }
        }
        assert!(
            flagged > 100,
            "the node's LRT flag rose on {flagged} frames only"
        );
        assert!(
            agree as f64 >= 0.995 * total as f64,
            "agree on {agree}/{total} frames"
        );
    }

    fn frame_stream(hours: f64, mut f: impl FnMut(u64, &CanFrame)) {
        let n = (hours * 36_000.0) as u64;
        for k in 0..n {
            let t = k * 100_000_000;
            let x = k as f64;
            let noise = ((x * 12.9898).sin() * 43_758.545).fract();
            let h1 = 30.0 + 0.05 * noise + if k % 50_000 == 7 { 5.0 } else { 0.0 };
            f(
                t,
                &PlantLevels {
                    h1_cm: h1,
                    h2_cm: 15.0 + 0.05 * noise,
                    level_seq: (k % 256) as u8,
                    level_status: 0,
                    level_crc: 0,
                }
                .encode(),
            );
            f(
                t,
                &PlantInflow {
                    qi_cm3s: 42.9 + 0.3 * noise,
                    flow_seq: (k % 256) as u8,
                    flow_status: 0,
                    flow_crc: 0,
                }
                .encode(),
            );
            f(
                t,
                &PumpCmd {
                    pump_cmd_pct: 43.0 + noise,
                    ctrl_mode: 3,
                    ..Default::default()
                }
                .encode(),
            );
            f(
                t,
                &DiagStatus {
                    diag_state: if k > n / 2 { 3 } else { 0 },
                    slope_flag: (k > n / 2) as u8,
                    // A flag that flaps every few samples: its lane must stay bounded.
                    kalman_lrt_flag: (k > n / 2 && k % 3 == 0) as u8,
                    residual_norm: 2.0 * noise - 1.0,
                    cusum_stat: if k > n / 2 { 30.0 } else { 0.0 },
                    ..Default::default()
                }
                .encode(),
            );
            if k % 10 == 0 {
                f(
                    t,
                    &DiagEstimate {
                        leak_area_cm2: 0.01,
                        leak_flow_cm3s: 2.4,
                        leak_flow_ci95_cm3s: 0.06,
                        a_hat: 0.99,
                    }
                    .encode(),
                );
                f(
                    t,
                    &TruthLeak {
                        true_leak_area_cm2: 0.01,
                        true_fault_kind: 1,
                        true_fault_active: (k > n / 2) as u8,
                        ..Default::default()
                    }
                    .encode(),
                );
            }
        }
    }

    fn synthetic_report(hours: f64) -> String {
        let setup = crate::perf::perf_setup(hours);
        let rec = Recorded {
            lockstep: true,
            mode: "lockstep".into(),
            version: String::new(),
            scenario_name: setup.scenario.name.clone(),
            rig: setup.rig().clone(),
            setup: Some(setup),
            calibration: Calibration::bundled(),
            speed: 1.0,
            start_ns: Some(0),
            dbc_name: "tank.dbc".into(),
            notes: vec![],
        };
        let env = Envelopes::new(100_000_000, MAX_BUCKETS);
        let mut ex = Extract::new(RoleMap::bundled(), env, &rec.calibration, true).unwrap();
        let mut frames = 0;
        frame_stream(hours, |t, f| {
            frames += 1;
            ex.frame(t, f);
        });
        assert!(ex.env.buckets_in_use() <= MAX_BUCKETS);
        render(
            Path::new("synthetic.mcap"),
            &rec,
            &ex,
            &serde_json::json!({}),
            "test",
            frames,
            None,
        )
    }

    #[test]
    fn the_report_of_a_ten_hour_session_is_as_small_as_that_of_one_hour() {
        let one = synthetic_report(1.0);
        let ten = synthetic_report(10.0);
        parse(&ten);
        assert!(ten.len() < 1_500_000, "10 h: {} bytes", ten.len());
        assert!(
            (ten.len() as f64) < 1.25 * one.len() as f64,
            "10 h: {} bytes against {} for 1 h",
            ten.len(),
            one.len()
        );
        // The one-sample level spikes (every 50,000 samples) survive the decimation.
        let doc = parse(&ten);
        let h1 = series(&doc, "fig-levels")
            .into_iter()
            .find(|s| s.attribute("data-name") == Some("H1"))
            .unwrap();
        let n: usize = h1.attribute("data-points").unwrap().parse().unwrap();
        assert!(n <= 2 * MAX_BUCKETS, "{n} points");
        let levels = doc
            .descendants()
            .find(|n| n.attribute("id") == Some("fig-levels"))
            .unwrap();
        let ys: Vec<f64> = h1
            .descendants()
            .filter_map(|p| p.attribute("points"))
            .flat_map(|p| {
                p.split(' ')
                    .map(|xy| xy.split(',').nth(1).unwrap().parse::<f64>().unwrap())
            })
            .collect();
        let top = ys.iter().copied().fold(f64::INFINITY, f64::min);
        let typical = ys[ys.len() / 2];
        assert!(
            typical - top > 30.0,
            "the 5 cm spikes are lost: top {top}, typical {typical}"
        );
        assert!(
            levels.descendants().any(|n| n.text() == Some("10:00:00")),
            "no 10 h tick"
        );
    }

    #[test]
    fn a_truncated_recording_is_reported_up_to_the_cut_with_a_warning() {
        let dir = session_dir("cut");
        let bytes = std::fs::read(dir.join("session.mcap")).unwrap();
        let cut = dir.join("cut.mcap");
        std::fs::write(&cut, &bytes[..bytes.len() * 6 / 10]).unwrap();
        let r = session_report(&cut, &SummarySource::Frames, None).unwrap();
        assert!(r.truncated.is_some());
        assert!(r.frames > 1000);
        assert!(r.html.contains("The recording is incomplete"));
        parse(&r.html);
    }

    #[test]
    fn bad_inputs_are_input_errors_that_name_the_file() {
        let d = TmpDir::new("bad");
        let session = session_dir("bad-session");
        let check = |e: ReportError, what: &str| {
            assert!(e.is_input(), "{e} is not an input error");
            assert!(e.to_string().contains(what), "{e} does not name {what}");
        };
        let missing = d.join("missing.mcap");
        check(ReportInput::of(&missing).unwrap_err(), "missing.mcap");
        check(
            ReportInput::of(&d).unwrap_err(),
            "neither a session directory",
        );
        let txt = d.join("notes.mcap");
        std::fs::write(&txt, "hello").unwrap();
        check(
            session_report(&txt, &SummarySource::Frames, None).unwrap_err(),
            "notes.mcap",
        );
        let bad = d.join("summary.json");
        std::fs::write(&bad, "{ not json").unwrap();
        check(
            session_report(
                &session.join("session.mcap"),
                &SummarySource::File(bad.clone()),
                None,
            )
            .unwrap_err(),
            "summary.json",
        );
        // No half-written report on failure.
        let out = d.join("r.html");
        let e = write_report(&ReportOptions {
            input: session.to_path_buf(),
            out: Some(out.clone()),
            summary: Some(bad),
        })
        .unwrap_err();
        assert!(e.is_input());
        assert!(!out.exists());
    }
    /// A rig with its own DBC: levels in mm on extended IDs, flow in l/min, no H2.
    const RIG_DBC: &str = "VERSION \"\"\nNS_ :\nBS_:\nBU_: Rig Ctrl\n\
BO_ 2147488000 TankLevel: 2 Rig\n SG_ Level1_mm : 0|16@1+ (0.1,0) [0|6553.5] \"mm\" Ctrl\n\
BO_ 1281 FlowMeter: 2 Rig\n SG_ Flow_lpm : 0|16@1+ (0.001,0) [0|65.535] \"l/min\" Ctrl\n\
BO_ 1536 PumpDrive: 2 Ctrl\n SG_ Speed_pct : 0|16@1+ (0.01,0) [0|100] \"%\" Rig\n";
    /// Its rig profile: its own roles, the diag node's DiagStatus let onto its bus.
    const RIG_PROFILE: &str = "name = \"lab\"\ndbc = \"rig.dbc\"\n\
[roles.h1_cm]\nmessage = \"TankLevel\"\nsignal = \"Level1_mm\"\nscale = 0.1\n\
[roles.qi_cm3s]\nmessage = \"FlowMeter\"\nsignal = \"Flow_lpm\"\nscale = 16.666666666666668\n\
[roles.pump_cmd_pct]\nmessage = \"PumpDrive\"\nsignal = \"Speed_pct\"\n\
[bus]\ndiag_publish = [\"DiagStatus\"]\nemulator_extras = false\n";

    #[test]
    fn a_rig_recording_with_its_own_dbc_is_plotted_through_the_role_bindings() {
        use crate::recording::{RecorderOptions, RecordingMode, SessionRecorder};
        let dir = TmpDir::new("rig");
        std::fs::write(dir.join("rig.dbc"), RIG_DBC).unwrap();
        std::fs::write(dir.join("rig.toml"), RIG_PROFILE).unwrap();
        let rig = RigProfile::load(&dir.join("rig.toml")).unwrap();
        let db = rig.bus.clone();
        let mut opts = RecorderOptions::for_rig(&rig, RecordingMode::SocketCan, "can0");
        opts.metadata = vec![("rig".to_string(), crate::session::rig_metadata(&rig))];
        let path = dir.join("rig.mcap");
        let mut rec = SessionRecorder::create(&path, opts).unwrap();
        let msg = |n: &str| db.message_by_name(n).unwrap();
        let t0 = 1_700_000_000_000_000_000u64; // kernel (epoch) timestamps
        for k in 0..3000u64 {
            let t = t0 + k * 100_000_000;
            let level_mm = 250.0 + 50.0 * (k as f64 / 3000.0); // 25 cm rising to 30 cm
            rec.record(t, &msg("TankLevel").encode(&[level_mm]))
                .unwrap();
            rec.record(t, &msg("FlowMeter").encode(&[2.4])).unwrap(); // 40 cm^3/s
            rec.record(t, &msg("PumpDrive").encode(&[41.0])).unwrap();
            // The diag node publishes its status with the tank.dbc codecs.
            rec.record(
                t,
                &DiagStatus {
                    residual_norm: 0.5,
                    ..Default::default()
                }
                .encode(),
            )
            .unwrap();
        }
        rec.finish().unwrap();
        // The recording carries its rig profile: the report binds the rig's signals by itself.
        let r = session_report(&path, &SummarySource::Frames, None).unwrap();
        let doc = parse(&r.html);
        let pts = |fig: &str, name: &str| -> usize {
            series(&doc, fig)
                .into_iter()
                .find(|s| s.attribute("data-name") == Some(name))
                .map(|s| s.attribute("data-points").unwrap().parse().unwrap())
                .unwrap_or(0)
        };
        assert!(pts("fig-levels", "H1") > 100);
        assert!(pts("fig-pump", "Qi") > 0 && pts("fig-pump", "pump command") > 0);
        assert!(pts("fig-residual", "residual e/σ (ResidualNorm)") > 0);
        // H1 in cm: the y axis of the levels spans 25-30 cm.
        let levels = doc
            .descendants()
            .find(|n| n.attribute("id") == Some("fig-levels"))
            .unwrap();
        let ticks: Vec<&str> = levels
            .descendants()
            .filter(|n| n.has_tag_name("g") && n.attribute("class") == Some("axis y"))
            .flat_map(|a| a.descendants().filter_map(|t| t.text()))
            .collect();
        assert!(ticks.contains(&"26") && ticks.contains(&"30"), "{ticks:?}");
        // Kernel (epoch) timestamps become session time from the first frame: 0 to 299.9 s.
        assert!(r.html.contains(">270<") && r.html.contains("session time (s)"));
        let rows = table_rows(&doc, "signals");
        assert!(
            rows.iter()
                .any(|r| r[0] == "h1_cm" && r[1] == "TankLevel.Level1_mm" && r[2] == "3000"),
            "{rows:?}"
        );
        assert!(
            rows.iter().any(|r| r[0] == "h2_cm" && r[1] == "not bound"),
            "{rows:?}"
        );
        assert!(r.html.contains("h2_cm: not bound for this rig."));
        // Bound explicitly to the same rig, the page is the same.
        let again =
            session_report(&path, &SummarySource::Frames, Some(RoleMap::resolve(&rig))).unwrap();
        assert_eq!(again.html, r.html);
    }
    #[test]
    fn a_socketcan_recording_at_speed_five_is_drawn_in_session_time() {
        use crate::recording::{RecorderOptions, RecordingMode, SessionRecorder};
        let dir = TmpDir::new("speed");
        let sc_path = dir.join("fast.toml");
        std::fs::write(
            &sc_path,
            "name = \"fast\"\nduration_s = 60\n[controller]\nkind = \"pi\"\nsetpoint_cm = 30\n[[fault]]\nkind = \"leak\"\nat_s = 40\narea_cm2 = 0.01\n",
        )
        .unwrap();
        let setup = Setup::load(&sc_path, &tankbench_rig::Overrides::default()).unwrap();
        let mut opts = RecorderOptions::for_rig(setup.rig(), RecordingMode::SocketCan, "vcan0");
        opts.metadata = crate::session::session_metadata(&setup, Some(5.0));
        let path = dir.join("session.mcap");
        let mut rec = SessionRecorder::create(&path, opts).unwrap();
        let t0 = 1_700_000_000_000_000_000u64;
        // 100 ms of bench time are 20 ms of kernel time at --speed 5: 600 samples in 12 s.
        for k in 0..600u64 {
            let f = PlantLevels {
                h1_cm: 30.0,
                h2_cm: 15.0,
                level_seq: (k % 256) as u8,
                level_status: 0,
                level_crc: 0,
            };
            rec.record(t0 + k * 20_000_000, &f.encode()).unwrap();
        }
        rec.finish().unwrap();
        let r = session_report(&path, &SummarySource::Frames, None).unwrap();
        assert!(
            r.html.contains("60.0 s of session time"),
            "not in bench time"
        );
        let doc = parse(&r.html);
        let onset = series(&doc, "fig-levels")
            .into_iter()
            .find(|s| s.attribute("data-name") == Some("fault onset"))
            .unwrap();
        let line = onset
            .descendants()
            .find(|n| n.has_tag_name("line"))
            .unwrap();
        let x: f64 = line.attribute("x1").unwrap().parse().unwrap();
        let want = svg::LEFT + (svg::WIDTH - svg::LEFT - svg::RIGHT) * 40.0 / 60.0;
        assert!((x - want).abs() < 0.2, "onset at x = {x}, want {want}");
        let h1 = series(&doc, "fig-levels")
            .into_iter()
            .find(|s| s.attribute("data-name") == Some("H1"))
            .unwrap();
        let last_x: f64 = h1
            .descendants()
            .filter_map(|p| p.attribute("points"))
            .flat_map(|p| {
                p.split(' ')
                    .map(|xy| xy.split(',').next().unwrap().parse::<f64>().unwrap())
            })
            .fold(0.0, f64::max);
        let end = svg::LEFT + (svg::WIDTH - svg::LEFT - svg::RIGHT) * 59.9 / 60.0;
        assert!(
            (last_x - end).abs() < 0.2,
            "last sample at x = {last_x}, want {end}"
        );
    }
}
