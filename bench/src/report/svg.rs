//! Inline SVG charts generated in Rust: the report needs no plotting library and no script.
//!
//! A [`Chart`] is drawn as a `<figure class="chart">` holding one `<svg>` with its axes
//! (`g.axis.x`, `g.axis.y`, optional `g.axis.y2`, each with tick labels and a title), one
//! `g.series` per series (`data-name`, `data-mark` and `data-points`: the number of points,
//! rectangles, circles or lines drawn, which the browser tests count back), and a
//! `g.legend` with one `g.legend-item` per series. Time charts of one report share the
//! same x mapping (same width and margins), so they line up on one time axis.
//!
//! Hand-written rather than a plotting crate: the crates that draw SVG (plotters, charming)
//! either pull in font rendering or emit JavaScript, and none lays out the envelope, band
//! and lane marks the figures need with stable, testable markup.

use std::fmt::Write as _;

/// Width of every chart, px (the page scales it).
pub const WIDTH: f64 = 1100.0;
/// Left margin (y tick labels, lane names), px. The same for every chart: time axes align.
pub const LEFT: f64 = 150.0;
/// Right margin (second y axis), px.
pub const RIGHT: f64 = 70.0;
const BOTTOM: f64 = 44.0;
const LEGEND_ROW: f64 = 18.0;
const TOP_PAD: f64 = 10.0;

/// Okabe-Ito palette (colour-blind safe) and neutrals.
pub mod color {
    pub const BLUE: &str = "#0072B2";
    pub const VERMILLION: &str = "#D55E00";
    pub const GREEN: &str = "#009E73";
    pub const PURPLE: &str = "#CC79A7";
    pub const ORANGE: &str = "#E69F00";
    pub const SKY: &str = "#56B4E9";
    pub const YELLOW: &str = "#B59F00";
    pub const BLACK: &str = "#222222";
    pub const GREY: &str = "#888888";
    pub const RED: &str = "#C0392B";
}

/// Escape text for HTML/SVG content and attribute values.
pub fn esc(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => o.push_str("&amp;"),
            '<' => o.push_str("&lt;"),
            '>' => o.push_str("&gt;"),
            '"' => o.push_str("&quot;"),
            '\'' => o.push_str("&#39;"),
            c => o.push(c),
        }
    }
    o
}

/// The x scale of a chart.
#[derive(Clone, Debug)]
pub enum XScale {
    /// Session time, s, from 0 to `end_s` (tick labels in s, or h:mm:ss for long sessions).
    Time { end_s: f64 },
    /// A numeric axis on a log scale (e.g. leak size), `min > 0`.
    Log { min: f64, max: f64 },
    /// Categories (bar groups), in order.
    Category(Vec<String>),
}

/// Which y axis a series uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Side {
    Left,
    Right,
}

/// How a series is drawn; coordinates are (x in the scale's unit, y).
#[derive(Clone, Debug)]
pub enum Mark {
    /// Polylines (one per segment).
    Line {
        segments: Vec<Vec<(f64, f64)>>,
        dashed: bool,
    },
    /// Filled polygons (a band).
    Area { polygons: Vec<Vec<(f64, f64)>> },
    /// Horizontal spans `[x0, x1)` in lane `lane` of the y categories.
    Spans { lane: usize, spans: Vec<(f64, f64)> },
    /// Circles, each with a tooltip.
    Points { points: Vec<(f64, f64, String)> },
    /// One bar per category (`None`: no bar), drawn as member `group` of `groups` side by
    /// side, each with a tooltip.
    Bars {
        values: Vec<Option<f64>>,
        group: usize,
        groups: usize,
        tips: Vec<String>,
    },
    /// Vertical event lines at x with a label (e.g. fault onsets).
    VLines { lines: Vec<(f64, String)> },
}

impl Mark {
    fn kind(&self) -> &'static str {
        match self {
            Mark::Line { .. } => "line",
            Mark::Area { .. } => "area",
            Mark::Spans { .. } => "rect",
            Mark::Points { .. } => "circle",
            Mark::Bars { .. } => "rect",
            Mark::VLines { .. } => "vline",
        }
    }
}

/// One series of a chart.
#[derive(Clone, Debug)]
pub struct Series {
    pub name: String,
    pub color: &'static str,
    pub side: Side,
    pub mark: Mark,
    /// The y range covers this series (false: it is clipped to the others' range).
    pub fit: bool,
}

impl Series {
    /// A series on the left axis.
    pub fn new(name: impl Into<String>, color: &'static str, mark: Mark) -> Self {
        Series {
            name: name.into(),
            color,
            side: Side::Left,
            mark,
            fit: true,
        }
    }

    /// The y range ignores this series: it is clipped to the plotting area.
    pub fn clipped(mut self) -> Self {
        self.fit = false;
        self
    }

    /// The same series on the right axis.
    pub fn right(mut self) -> Self {
        self.side = Side::Right;
        self
    }

    fn y_values(&self) -> Box<dyn Iterator<Item = f64> + '_> {
        match &self.mark {
            Mark::Line { segments, .. } => Box::new(segments.iter().flatten().map(|p| p.1)),
            Mark::Area { polygons } => Box::new(polygons.iter().flatten().map(|p| p.1)),
            Mark::Points { points } => Box::new(points.iter().map(|p| p.1)),
            Mark::Bars { values, .. } => {
                Box::new(values.iter().flatten().copied().chain(std::iter::once(0.0)))
            }
            Mark::Spans { .. } | Mark::VLines { .. } => Box::new(std::iter::empty()),
        }
    }
}

/// A chart: see the module docs for its markup.
#[derive(Clone, Debug)]
pub struct Chart {
    /// Element id (unique in the page).
    pub id: String,
    pub title: String,
    pub x: XScale,
    pub x_title: String,
    pub y_title: String,
    /// Title of the right axis (series with [`Side::Right`]).
    pub y2_title: Option<String>,
    /// Lane names (top to bottom) for a chart of [`Mark::Spans`]; the y axis is categorical.
    pub lanes: Option<Vec<String>>,
    pub series: Vec<Series>,
    /// Text under the chart (what is derived, what is missing).
    pub notes: Vec<String>,
    /// Height of the plotting area, px.
    pub plot_height: f64,
    /// Fixed y range of the left axis (e.g. [0, 100] %), else from the data.
    pub y_range: Option<(f64, f64)>,
}

impl Chart {
    /// A chart with no series yet.
    pub fn new(id: &str, title: &str, x: XScale, x_title: &str, y_title: &str) -> Self {
        Chart {
            id: id.into(),
            title: title.into(),
            x,
            x_title: x_title.into(),
            y_title: y_title.into(),
            y2_title: None,
            lanes: None,
            series: Vec::new(),
            notes: Vec::new(),
            plot_height: 200.0,
            y_range: None,
        }
    }

    /// Points (or rectangles, circles, lines) drawn by this series.
    pub fn drawn(mark: &Mark) -> usize {
        match mark {
            Mark::Line { segments, .. } => segments
                .iter()
                .filter(|s| !s.is_empty())
                .map(Vec::len)
                .sum(),
            Mark::Area { polygons } => polygons.iter().filter(|p| p.len() >= 3).map(Vec::len).sum(),
            Mark::Spans { spans, .. } => spans.len(),
            Mark::Points { points } => points.len(),
            Mark::Bars { values, .. } => values.iter().flatten().count(),
            Mark::VLines { lines } => lines.len(),
        }
    }
}

/// "Nice" ticks covering [lo, hi]: about `target` steps of 1, 2 or 5 times a power of ten.
pub fn nice_ticks(lo: f64, hi: f64, target: usize) -> (Vec<f64>, usize) {
    let span = (hi - lo).abs().max(1e-12);
    let raw = span / target.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| span / s <= target as f64 + 0.5)
        .unwrap_or(10.0 * mag);
    let decimals = if step >= 1.0 {
        0
    } else {
        (-step.log10().floor()) as usize
    };
    let first = (lo / step).ceil() as i64;
    let last = (hi / step).floor() as i64;
    let ticks = (first..=last).map(|k| k as f64 * step).collect();
    (ticks, decimals.min(9))
}

/// Time ticks for [0, end_s] and their labels; the axis title's unit.
pub fn time_ticks(end_s: f64) -> (Vec<(f64, String)>, &'static str) {
    const STEPS: [f64; 22] = [
        0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 15.0, 30.0, 60.0, 120.0, 300.0, 600.0, 900.0, 1800.0,
        3600.0, 7200.0, 10800.0, 21600.0, 43200.0, 86400.0, 172800.0,
    ];
    let end = end_s.max(1e-3);
    let step = STEPS
        .iter()
        .copied()
        .find(|s| end / s <= 10.0)
        .unwrap_or_else(|| (end / 10.0 / 86400.0).ceil() * 86400.0);
    let n = (end / step).floor() as u64;
    let hms = end >= 600.0;
    let ticks = (0..=n)
        .map(|k| {
            let t = k as f64 * step;
            let label = if hms {
                let s = t.round() as u64;
                format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
            } else if step < 1.0 {
                format!("{t:.1}")
            } else {
                format!("{t:.0}")
            };
            (t, label)
        })
        .collect();
    (ticks, if hms { "h:mm:ss" } else { "s" })
}

fn fmt_tick(v: f64, decimals: usize) -> String {
    let s = format!("{v:.decimals$}");
    if s == "-0" || s.starts_with("-0.") && s.trim_start_matches(['-', '0', '.']).is_empty() {
        s.trim_start_matches('-').to_string()
    } else {
        s
    }
}

struct YMap {
    lo: f64,
    hi: f64,
    top: f64,
    height: f64,
}

impl YMap {
    fn from_values(values: impl Iterator<Item = f64>, fixed: Option<(f64, f64)>) -> Option<Self> {
        let (lo, hi) = match fixed {
            Some(r) => r,
            None => {
                let (lo, hi) = values
                    .filter(|v| v.is_finite())
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
                        (a.min(v), b.max(v))
                    });
                if !lo.is_finite() {
                    return None;
                }
                let pad = if hi > lo {
                    0.06 * (hi - lo)
                } else {
                    lo.abs().max(1.0) * 0.1
                };
                (lo - pad, hi + pad)
            }
        };
        Some(YMap {
            lo,
            hi,
            top: 0.0,
            height: 0.0,
        })
    }
    fn y(&self, v: f64) -> f64 {
        self.top + self.height * (1.0 - (v - self.lo) / (self.hi - self.lo))
    }
}

struct XMap<'a> {
    scale: &'a XScale,
    left: f64,
    width: f64,
}

impl XMap<'_> {
    fn x(&self, v: f64) -> f64 {
        let f = match self.scale {
            XScale::Time { end_s } => v / end_s.max(1e-9),
            XScale::Log { min, max } => (v.max(1e-12).ln() - min.ln()) / (max.ln() - min.ln()),
            XScale::Category(c) => (v + 0.5) / c.len().max(1) as f64,
        };
        self.left + self.width * f
    }
    fn band(&self) -> f64 {
        match self.scale {
            XScale::Category(c) => self.width / c.len().max(1) as f64,
            _ => 0.0,
        }
    }
}

/// A series' legend text: its name, and its axis when the chart has two.
fn legend_label(chart: &Chart, s: &Series) -> String {
    match (chart.y2_title.is_some(), s.side) {
        (false, _) => s.name.clone(),
        (true, _) if matches!(s.mark, Mark::VLines { .. }) => s.name.clone(),
        (true, Side::Left) => format!("{} (left axis)", s.name),
        (true, Side::Right) => format!("{} (right axis)", s.name),
    }
}

/// Legend layout: (series index, x offset, row) per entry, and the number of rows.
fn legend_layout(chart: &Chart) -> (Vec<(usize, f64, usize)>, usize) {
    let mut out = Vec::new();
    let (mut x, mut row) = (0.0, 0usize);
    let avail = WIDTH - LEFT - RIGHT;
    for (i, s) in chart.series.iter().enumerate() {
        // 6.5 px per character of the 11 px sans-serif labels, with room to spare.
        let w = 26.0 + 6.5 * legend_label(chart, s).chars().count() as f64 + 18.0;
        if x > 0.0 && x + w > avail {
            x = 0.0;
            row += 1;
        }
        out.push((i, x, row));
        x += w;
    }
    (out, if chart.series.is_empty() { 0 } else { row + 1 })
}

fn points_attr(out: &mut String, pts: impl Iterator<Item = (f64, f64)>) {
    let mut first = true;
    for (x, y) in pts {
        if !first {
            out.push(' ');
        }
        first = false;
        let _ = write!(out, "{x:.1},{y:.1}");
    }
}

/// Append the chart's `<figure>` to `out`.
pub fn render(chart: &Chart, out: &mut String) {
    let (legend, legend_rows) = legend_layout(chart);
    let lanes = chart.lanes.as_deref();
    let plot_h = match lanes {
        Some(l) => 22.0 * l.len().max(1) as f64,
        None => chart.plot_height,
    };
    let top = TOP_PAD + LEGEND_ROW * legend_rows as f64 + 6.0;
    let height = top + plot_h + BOTTOM;
    let xm = XMap {
        scale: &chart.x,
        left: LEFT,
        width: WIDTH - LEFT - RIGHT,
    };
    let side_values = |side: Side| {
        chart
            .series
            .iter()
            .filter(move |s| s.side == side && s.fit)
            .flat_map(|s| s.y_values())
    };
    let mut y_left = YMap::from_values(side_values(Side::Left), chart.y_range);
    let mut y_right = YMap::from_values(side_values(Side::Right), None);
    for m in [&mut y_left, &mut y_right].into_iter().flatten() {
        m.top = top;
        m.height = plot_h;
    }
    let id = esc(&chart.id);
    let total: usize = chart.series.iter().map(|s| Chart::drawn(&s.mark)).sum();
    let _ = write!(
        out,
        "<figure class=\"chart\" id=\"{id}\" data-title=\"{t}\"><figcaption>{t}</figcaption>\
         <svg class=\"plot\" viewBox=\"0 0 {WIDTH} {height:.0}\" width=\"{WIDTH}\" height=\"{height:.0}\" role=\"img\" aria-label=\"{t}\">\
         <defs><clipPath id=\"clip-{id}\"><rect x=\"{LEFT}\" y=\"{top:.1}\" width=\"{w:.1}\" height=\"{plot_h:.1}\"/></clipPath></defs>\
         <rect class=\"frame\" x=\"{LEFT}\" y=\"{top:.1}\" width=\"{w:.1}\" height=\"{plot_h:.1}\"/>",
        t = esc(&chart.title),
        w = xm.width,
    );
    let bottom = top + plot_h;
    // X axis.
    let _ = write!(
        out,
        "<g class=\"axis x\" data-title=\"{}\">",
        esc(&chart.x_title)
    );
    let _ = write!(
        out,
        "<line class=\"domain\" x1=\"{LEFT}\" y1=\"{bottom:.1}\" x2=\"{:.1}\" y2=\"{bottom:.1}\"/>",
        LEFT + xm.width
    );
    let xticks: Vec<(f64, String)> = match &chart.x {
        XScale::Time { end_s } => time_ticks(*end_s).0,
        XScale::Log { min, max } => {
            let mut v = Vec::new();
            let mut p = 10f64.powf(min.log10().floor());
            while p <= *max * 1.0001 {
                let mults: &[f64] = if max / min < 20.0 {
                    &[1.0, 1.5, 2.0, 3.0, 5.0, 7.0]
                } else {
                    &[1.0, 2.0, 5.0]
                };
                for &m in mults {
                    let t = p * m;
                    if t >= *min * 0.9999 && t <= *max * 1.0001 {
                        v.push((t, fmt_tick(t, if t < 1.0 { 1 } else { 0 })));
                    }
                }
                p *= 10.0;
            }
            v
        }
        XScale::Category(c) => c
            .iter()
            .enumerate()
            .map(|(i, n)| (i as f64, n.clone()))
            .collect(),
    };
    for (v, label) in &xticks {
        let x = xm.x(*v);
        let _ = write!(
            out,
            "<g class=\"tick\"><line class=\"grid\" x1=\"{x:.1}\" y1=\"{top:.1}\" x2=\"{x:.1}\" y2=\"{bottom:.1}\"/>\
             <text x=\"{x:.1}\" y=\"{:.1}\" text-anchor=\"middle\">{}</text></g>",
            bottom + 15.0,
            esc(label)
        );
    }
    let _ = write!(
        out,
        "<text class=\"axis-title\" x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\">{}</text></g>",
        LEFT + xm.width / 2.0,
        bottom + 34.0,
        esc(&chart.x_title)
    );
    // Y axes.
    let mut y_axis = |class: &str,
                      title: &str,
                      map: Option<&YMap>,
                      x: f64,
                      anchor: &str,
                      dx: f64| {
        let _ = write!(
            out,
            "<g class=\"axis {class}\" data-title=\"{}\">",
            esc(title)
        );
        let _ = write!(
            out,
            "<line class=\"domain\" x1=\"{x:.1}\" y1=\"{top:.1}\" x2=\"{x:.1}\" y2=\"{bottom:.1}\"/>"
        );
        if let Some(lanes) = lanes.filter(|_| class == "y") {
            for (i, name) in lanes.iter().enumerate() {
                let y = top + 22.0 * (i as f64 + 0.5);
                let _ = write!(
                    out,
                    "<g class=\"tick\"><text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"end\">{}</text></g>",
                    x - 6.0,
                    y + 4.0,
                    esc(name)
                );
            }
        } else if let Some(m) = map {
            let (ticks, dec) = nice_ticks(m.lo, m.hi, 5);
            for v in ticks {
                let y = m.y(v);
                let grid = if class == "y" {
                    format!(
                        "<line class=\"grid\" x1=\"{LEFT}\" y1=\"{y:.1}\" x2=\"{:.1}\" y2=\"{y:.1}\"/>",
                        LEFT + xm.width
                    )
                } else {
                    String::new()
                };
                let _ = write!(
                    out,
                    "<g class=\"tick\">{grid}<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"{anchor}\">{}</text></g>",
                    x + dx,
                    y + 4.0,
                    fmt_tick(v, dec)
                );
            }
        }
        let tx = if class == "y" { 16.0 } else { WIDTH - 10.0 };
        let _ = write!(
            out,
            "<text class=\"axis-title\" transform=\"translate({tx:.1},{:.1}) rotate(-90)\" text-anchor=\"middle\">{}</text></g>",
            top + plot_h / 2.0,
            esc(title)
        );
    };
    y_axis("y", &chart.y_title, y_left.as_ref(), LEFT, "end", -6.0);
    if let Some(t2) = &chart.y2_title {
        y_axis("y2", t2, y_right.as_ref(), LEFT + xm.width, "start", 6.0);
    }
    // Series.
    for s in &chart.series {
        let map = match s.side {
            Side::Left => y_left.as_ref(),
            Side::Right => y_right.as_ref(),
        };
        let n = Chart::drawn(&s.mark);
        let _ = write!(
            out,
            "<g class=\"series\" data-name=\"{}\" data-mark=\"{}\" data-points=\"{n}\" clip-path=\"url(#clip-{id})\">",
            esc(&s.name),
            s.mark.kind()
        );
        match (&s.mark, map) {
            (Mark::Line { segments, dashed }, Some(m)) => {
                for seg in segments.iter().filter(|s| !s.is_empty()) {
                    let _ = write!(
                        out,
                        "<polyline class=\"{}\" stroke=\"{}\" points=\"",
                        if *dashed { "line dashed" } else { "line" },
                        s.color
                    );
                    points_attr(out, seg.iter().map(|&(x, y)| (xm.x(x), m.y(y))));
                    out.push_str("\"/>");
                }
            }
            (Mark::Area { polygons }, Some(m)) => {
                for poly in polygons.iter().filter(|p| p.len() >= 3) {
                    let _ = write!(
                        out,
                        "<polygon class=\"area\" fill=\"{}\" points=\"",
                        s.color
                    );
                    points_attr(out, poly.iter().map(|&(x, y)| (xm.x(x), m.y(y))));
                    out.push_str("\"/>");
                }
            }
            (Mark::Points { points }, Some(m)) => {
                for (x, y, tip) in points {
                    let _ = write!(
                        out,
                        "<circle cx=\"{:.1}\" cy=\"{:.1}\" r=\"3.5\" fill=\"{}\"><title>{}</title></circle>",
                        xm.x(*x),
                        m.y(*y),
                        s.color,
                        esc(tip)
                    );
                }
            }
            (
                Mark::Bars {
                    values,
                    group,
                    groups,
                    tips,
                },
                Some(m),
            ) => {
                let band = xm.band();
                let bw = band * 0.8 / (*groups).max(1) as f64;
                for (i, v) in values.iter().enumerate() {
                    let Some(v) = v else { continue };
                    let x0 = xm.x(i as f64) - band * 0.4 + bw * *group as f64;
                    let (y0, y1) = (m.y(v.max(0.0)), m.y(v.min(0.0)));
                    let _ = write!(
                        out,
                        "<rect x=\"{x0:.1}\" y=\"{y0:.1}\" width=\"{:.1}\" height=\"{:.1}\" fill=\"{}\"><title>{}</title></rect>\
                         <text class=\"bar-label\" x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\">{}</text>",
                        bw * 0.92,
                        (y1 - y0).max(0.5),
                        s.color,
                        esc(tips.get(i).map(String::as_str).unwrap_or("")),
                        x0 + bw * 0.46,
                        y0 - 3.0,
                        fmt_tick(*v, if v.abs() >= 10.0 { 1 } else { 2 })
                    );
                }
            }
            (Mark::Spans { lane, spans }, _) => {
                let y = top + 22.0 * *lane as f64 + 4.0;
                for (a, b) in spans {
                    let (x0, x1) = (xm.x(*a), xm.x(*b));
                    let _ = write!(
                        out,
                        "<rect x=\"{x0:.1}\" y=\"{y:.1}\" width=\"{:.1}\" height=\"14\" fill=\"{}\"><title>{}: {a:.1} to {b:.1} s</title></rect>",
                        (x1 - x0).max(1.0),
                        s.color,
                        esc(&s.name)
                    );
                }
            }
            (Mark::VLines { lines }, _) => {
                for (x, label) in lines {
                    let px = xm.x(*x);
                    let _ = write!(
                        out,
                        "<line class=\"vline\" stroke=\"{}\" x1=\"{px:.1}\" y1=\"{top:.1}\" x2=\"{px:.1}\" y2=\"{bottom:.1}\"><title>{}</title></line>",
                        s.color,
                        esc(label)
                    );
                }
            }
            _ => {}
        }
        out.push_str("</g>");
    }
    if total == 0 {
        let _ = write!(
            out,
            "<text class=\"no-data\" x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\">no data on the bus for this figure</text>",
            LEFT + xm.width / 2.0,
            top + plot_h / 2.0
        );
    }
    // Legend.
    out.push_str("<g class=\"legend\">");
    for (i, dx, row) in legend {
        let s = &chart.series[i];
        let (x, y) = (LEFT + dx, TOP_PAD + LEGEND_ROW * row as f64 + 8.0);
        let swatch = match &s.mark {
            Mark::Line { dashed: true, .. } => format!(
                "<line class=\"line dashed\" stroke=\"{}\" x1=\"{x:.1}\" y1=\"{y:.1}\" x2=\"{:.1}\" y2=\"{y:.1}\"/>",
                s.color,
                x + 20.0
            ),
            Mark::Line { .. } | Mark::VLines { .. } => format!(
                "<line class=\"line\" stroke=\"{}\" x1=\"{x:.1}\" y1=\"{y:.1}\" x2=\"{:.1}\" y2=\"{y:.1}\"/>",
                s.color,
                x + 20.0
            ),
            Mark::Points { .. } => format!(
                "<circle cx=\"{:.1}\" cy=\"{y:.1}\" r=\"4\" fill=\"{}\"/>",
                x + 10.0,
                s.color
            ),
            _ => format!(
                "<rect x=\"{x:.1}\" y=\"{:.1}\" width=\"20\" height=\"10\" fill=\"{}\"/>",
                y - 5.0,
                s.color
            ),
        };
        let _ = write!(
            out,
            "<g class=\"legend-item\" data-name=\"{}\">{swatch}<text x=\"{:.1}\" y=\"{:.1}\">{}</text></g>",
            esc(&s.name),
            x + 26.0,
            y + 4.0,
            esc(&legend_label(chart, s))
        );
    }
    out.push_str("</g></svg>");
    for n in &chart.notes {
        let _ = write!(out, "<p class=\"note\">{}</p>", esc(n));
    }
    out.push_str("</figure>");
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nice_ticks_cover_the_range_with_round_steps() {
        let (t, d) = nice_ticks(0.0, 60.0, 5);
        assert_eq!(t, vec![0.0, 20.0, 40.0, 60.0]);
        let (t, _) = nice_ticks(0.0, 100.0, 5);
        assert_eq!(t, vec![0.0, 20.0, 40.0, 60.0, 80.0, 100.0]);
        assert_eq!(d, 0);
        let (t, d) = nice_ticks(-0.013, 0.041, 5);
        assert_eq!(d, 2);
        assert!(t.first().unwrap() >= &-0.013 && t.last().unwrap() <= &0.041);
        assert!(t.len() >= 3 && t.len() <= 7, "{t:?}");
    }

    #[test]
    fn time_ticks_are_seconds_for_short_sessions_and_hms_for_long_ones() {
        let (t, unit) = time_ticks(300.0);
        assert_eq!(unit, "s");
        assert_eq!(t[1].1, "30");
        let (t, unit) = time_ticks(36_000.0);
        assert_eq!(unit, "h:mm:ss");
        assert_eq!(t[1].1, "1:00:00");
        assert!(t.len() <= 11);
    }

    #[test]
    fn a_chart_counts_what_it_draws_and_escapes_its_text() {
        let mut c = Chart::new(
            "c1",
            "A <b> & c",
            XScale::Time { end_s: 10.0 },
            "time (s)",
            "y",
        );
        c.series.push(Series::new(
            "s\"1",
            color::BLUE,
            Mark::Line {
                segments: vec![vec![(0.0, 1.0), (5.0, 2.0)], vec![(7.0, 1.0)]],
                dashed: false,
            },
        ));
        let mut out = String::new();
        render(&c, &mut out);
        assert!(out.contains("data-points=\"3\""), "{out}");
        assert!(out.contains("A &lt;b&gt; &amp; c"));
        assert!(out.contains("data-name=\"s&quot;1\""));
        assert_eq!(out.matches("<polyline").count(), 2);
        assert!(!out.contains("no-data"));
    }
}
