//! The campaign report, `campaign.html`: detection delay against leak size per controller,
//! false alarms per hour, the leak-sizing error, the confusion matrix of the isolation, and a
//! table per rig for a random-rig campaign.
//!
//! Built from the campaign's own files, `campaign.csv` (one row per run: the schema
//! [`crate::campaign`] writes) and `runs.jsonl` (each run's full summary, joined on
//! `scenario` = the csv's `run`), so `bench campaign` and `bench report DIR` write the same
//! page. Rows of `runs.jsonl` that carry a `rig` object make the per-rig table.

use std::collections::{BTreeMap, HashMap};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde_json::Value;

use super::ReportError;
use super::html::{self, esc, num, table};
use super::svg::{self, Chart, Mark, Series, XScale, color};

/// Palette of the controllers, in column order.
const CTRL_COLORS: [&str; 6] = [
    color::BLUE,
    color::VERMILLION,
    color::GREEN,
    color::PURPLE,
    color::ORANGE,
    color::SKY,
];

/// The states that declare a fault (as in `campaign.md`).
const DECLARED: [&str; 3] = ["leak_detected", "leak_isolated_sized", "other_fault"];

/// One run, from its csv row.
#[derive(Clone, Debug)]
struct Run {
    run: String,
    controller: String,
    kind: String,
    leak_pct: Option<f64>,
    duration_s: f64,
    delay_detected_s: Option<f64>,
    false_alarms: u64,
    false_alarms_declared: u64,
    est_state: String,
    est_isolated: String,
    true_isolation: String,
    area_rel_error: Option<f64>,
}

fn parse_runs(csv_text: &str, origin: &str) -> Result<Vec<Run>, ReportError> {
    let mut rd = csv::ReaderBuilder::new().from_reader(csv_text.as_bytes());
    let headers = rd
        .headers()
        .map_err(|e| ReportError::Input(format!("{origin}: {e}")))?
        .clone();
    let col = |name: &str| {
        headers.iter().position(|h| h == name).ok_or_else(|| {
            ReportError::Input(format!(
                "{origin}: no column {name:?} (not a campaign.csv of this bench?)"
            ))
        })
    };
    let c = [
        col("run")?,
        col("controller")?,
        col("kind")?,
        col("leak_pct")?,
        col("duration_s")?,
        col("delay_reached_leak_detected_s")?,
        col("false_alarms")?,
        col("false_alarms_declared")?,
        col("est_state")?,
        col("est_isolated")?,
        col("true_isolation")?,
        col("area_rel_error")?,
    ];
    let mut runs = Vec::new();
    for (i, rec) in rd.records().enumerate() {
        let line = i + 2;
        let rec = rec.map_err(|e| ReportError::Input(format!("{origin}: line {line}: {e}")))?;
        let field = |k: usize| rec.get(c[k]).unwrap_or("");
        let opt = |k: usize| -> Result<Option<f64>, ReportError> {
            let v = field(k);
            if v.is_empty() {
                return Ok(None);
            }
            v.parse::<f64>().map(Some).map_err(|_| {
                ReportError::Input(format!(
                    "{origin}: line {line}: column {}: not a number: {v:?}",
                    &headers[c[k]]
                ))
            })
        };
        let req = |k: usize| -> Result<f64, ReportError> {
            opt(k)?.ok_or_else(|| {
                ReportError::Input(format!(
                    "{origin}: line {line}: column {}: empty",
                    &headers[c[k]]
                ))
            })
        };
        runs.push(Run {
            run: field(0).to_string(),
            controller: field(1).to_string(),
            kind: field(2).to_string(),
            leak_pct: opt(3)?,
            duration_s: req(4)?,
            delay_detected_s: opt(5)?,
            false_alarms: req(6)? as u64,
            false_alarms_declared: req(7)? as u64,
            est_state: field(8).to_string(),
            est_isolated: field(9).to_string(),
            true_isolation: field(10).to_string(),
            area_rel_error: opt(11)?,
        });
    }
    Ok(runs)
}

/// `runs.jsonl`: each line's summary by its `scenario` name.
fn parse_jsonl(text: &str, origin: &str) -> Result<HashMap<String, Value>, ReportError> {
    let mut out = HashMap::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let v: Value = serde_json::from_str(line)
            .map_err(|e| ReportError::Input(format!("{origin}: line {}: {e}", i + 1)))?;
        let name = v
            .get("scenario")
            .and_then(Value::as_str)
            .ok_or_else(|| {
                ReportError::Input(format!("{origin}: line {}: no \"scenario\" name", i + 1))
            })?
            .to_string();
        out.insert(name, v);
    }
    Ok(out)
}

fn median(v: &mut [f64]) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    })
}

/// Nearest-rank percentile, as in campaign.md.
fn percentile(v: &mut [f64], p: f64) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let rank = ((p * v.len() as f64).ceil() as usize).clamp(1, v.len());
    Some(v[rank - 1])
}

/// A deterministic jitter in [-0.22, 0.22] for the strip plot.
fn jitter(i: usize) -> f64 {
    let x = (i as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15) >> 11;
    (x as f64 / (1u64 << 53) as f64 - 0.5) * 0.44
}

/// A rendered campaign page.
#[derive(Clone, Debug)]
pub struct CampaignPage {
    pub html: String,
    /// Runs (rows of campaign.csv).
    pub runs: usize,
}

/// The campaign page from the texts of campaign.csv and runs.jsonl (`None`: not there), each
/// with the origin (file name) its errors name.
pub fn campaign_html(
    csv_text: &str,
    csv_origin: &str,
    jsonl: Option<(&str, &str)>,
) -> Result<CampaignPage, ReportError> {
    let runs = parse_runs(csv_text, csv_origin)?;
    if runs.is_empty() {
        return Err(ReportError::Input(format!("{csv_origin}: no runs")));
    }
    let summaries = match jsonl {
        Some((text, origin)) => Some(parse_jsonl(text, origin)?),
        None => None,
    };
    let mut ctrls: Vec<String> = Vec::new();
    for r in &runs {
        if !ctrls.contains(&r.controller) {
            ctrls.push(r.controller.clone());
        }
    }
    let ci = |c: &str| ctrls.iter().position(|x| x == c).unwrap_or(0);
    let leak: Vec<&Run> = runs.iter().filter(|r| r.kind == "leak").collect();
    let leak_free: Vec<&Run> = runs.iter().filter(|r| r.kind == "leak_free").collect();
    let mut sizes: Vec<f64> = leak.iter().filter_map(|r| r.leak_pct).collect();
    sizes.sort_by(f64::total_cmp);
    sizes.dedup();
    let mut figures = String::new();
    let mut below = String::new();

    // A. Detection delay against leak size.
    if let (Some(&lo), Some(&hi)) = (sizes.first(), sizes.last()) {
        let mut c = Chart::new(
            "fig-delay",
            "Delay to leak_detected against leak size, per controller",
            XScale::Log {
                min: lo / 1.35,
                max: hi * 1.35,
            },
            "leak flow at the setpoint (% of the nominal inflow Q0, log scale)",
            "delay after onset (s)",
        );
        let n = ctrls.len() as f64;
        let mut ymax: f64 = 1.0;
        for (k, name) in ctrls.iter().enumerate() {
            let shift = 1.0 + 0.035 * (k as f64 - (n - 1.0) / 2.0);
            let mine: Vec<&&Run> = leak.iter().filter(|r| &r.controller == name).collect();
            let points: Vec<(f64, f64, String)> = mine
                .iter()
                .filter_map(|r| {
                    let (p, d) = (r.leak_pct?, r.delay_detected_s?);
                    ymax = ymax.max(d);
                    Some((p * shift, d, format!("{}: {p} %, {d:.1} s", r.run)))
                })
                .collect();
            let medians: Vec<(f64, f64)> = sizes
                .iter()
                .filter_map(|&p| {
                    let mut d: Vec<f64> = mine
                        .iter()
                        .filter(|r| r.leak_pct == Some(p))
                        .filter_map(|r| r.delay_detected_s)
                        .collect();
                    median(&mut d).map(|m| (p * shift, m))
                })
                .collect();
            let col = CTRL_COLORS[k % CTRL_COLORS.len()];
            c.series.push(Series::new(
                format!("{name} runs"),
                col,
                Mark::Points { points },
            ));
            c.series.push(Series::new(
                format!("{name} median"),
                col,
                Mark::Line {
                    segments: vec![medians],
                    dashed: false,
                },
            ));
        }
        c.y_range = Some((0.0, ymax * 1.08));
        c.plot_height = 260.0;
        c.notes.push(
            "Each point is a leak run that reached leak_detected (or leak_isolated_sized); the line joins the medians per size. Runs that were not detected are counted in the table below."
                .into(),
        );
        svg::render(&c, &mut figures);
        // Detected / runs per size and controller.
        let mut rows = Vec::new();
        for &p in &sizes {
            let mut row = vec![format!("{p}")];
            for name in &ctrls {
                let rs: Vec<&&Run> = leak
                    .iter()
                    .filter(|r| &r.controller == name && r.leak_pct == Some(p))
                    .collect();
                let mut d: Vec<f64> = rs.iter().filter_map(|r| r.delay_detected_s).collect();
                let k = d.len();
                let p95 = percentile(&mut d, 0.95);
                row.push(format!(
                    "{k}/{}, median {}, p95 {}",
                    rs.len(),
                    median(&mut d)
                        .map(|m| format!("{m:.1} s"))
                        .unwrap_or_else(|| "–".into()),
                    p95.map(|m| format!("{m:.1} s"))
                        .unwrap_or_else(|| "–".into())
                ));
            }
            rows.push(row);
        }
        let mut head = vec!["leak (% of Q0)"];
        head.extend(ctrls.iter().map(String::as_str));
        figures.push_str("<h2>Reached leak_detected: detected/runs and delay, by leak size</h2>");
        table(&mut figures, "detection-by-size", &head, &rows);
    }

    // B. False alarms per hour in the leak-free runs.
    let lf_hours: Vec<f64> = ctrls
        .iter()
        .map(|n| {
            leak_free
                .iter()
                .filter(|r| &r.controller == n)
                .map(|r| r.duration_s)
                .sum::<f64>()
                / 3600.0
        })
        .collect();
    {
        let cats = ctrls.clone();
        let mut c = Chart::new(
            "fig-false-alarms",
            "False alarms per hour in the leak-free runs",
            XScale::Category(cats),
            "controller",
            "false alarms per hour",
        );
        let per_hour = |f: &dyn Fn(&Run) -> u64| -> (Vec<Option<f64>>, Vec<String>) {
            let mut vals = Vec::new();
            let mut tips = Vec::new();
            for (i, n) in ctrls.iter().enumerate() {
                let k: u64 = leak_free
                    .iter()
                    .filter(|r| &r.controller == n)
                    .map(|r| f(r))
                    .sum();
                if lf_hours[i] > 0.0 {
                    vals.push(Some(k as f64 / lf_hours[i]));
                    tips.push(format!("{n}: {k} in {:.1} h", lf_hours[i]));
                } else {
                    vals.push(None);
                    tips.push(format!("{n}: no leak-free runs"));
                }
            }
            (vals, tips)
        };
        let (v1, t1) = per_hour(&|r: &Run| r.false_alarms_declared);
        let (v2, t2) = per_hour(&|r: &Run| r.false_alarms);
        c.series.push(Series::new(
            "declared (edges into leak_detected, leak_isolated_sized, other_fault)",
            color::VERMILLION,
            Mark::Bars {
                values: v1,
                group: 0,
                groups: 2,
                tips: t1,
            },
        ));
        c.series.push(Series::new(
            "any stage flag or state edge",
            color::GREY,
            Mark::Bars {
                values: v2,
                group: 1,
                groups: 2,
                tips: t2,
            },
        ));
        let all_zero = c.series.iter().all(|s| match &s.mark {
            Mark::Bars { values, .. } => values.iter().flatten().all(|v| *v == 0.0),
            _ => true,
        });
        if all_zero {
            c.y_range = Some((0.0, 1.0));
        }
        c.plot_height = 180.0;
        c.notes.push(format!(
            "Leak-free hours per controller: {}. A false alarm is a rising edge in a leak-free run.",
            ctrls
                .iter()
                .zip(&lf_hours)
                .map(|(n, h)| format!("{n} {h:.1} h"))
                .collect::<Vec<_>>()
                .join(", ")
        ));
        svg::render(&c, &mut figures);
        if let Some(sums) = &summaries {
            // Per stage, from each leak-free run's summary.
            let mut per: BTreeMap<String, Vec<u64>> = BTreeMap::new();
            for r in &leak_free {
                if let Some(fa) = sums
                    .get(&r.run)
                    .and_then(|s| s.get("false_alarms"))
                    .and_then(Value::as_array)
                {
                    for f in fa {
                        if let Some(st) = f.get("stage").and_then(Value::as_str) {
                            per.entry(st.to_string())
                                .or_insert_with(|| vec![0; ctrls.len()])[ci(&r.controller)] += 1;
                        }
                    }
                }
            }
            if !per.is_empty() {
                let mut head = vec!["stage / state"];
                head.extend(ctrls.iter().map(String::as_str));
                let rows: Vec<Vec<String>> = per
                    .iter()
                    .map(|(st, counts)| {
                        let mut row = vec![if DECLARED.contains(&st.as_str()) {
                            format!("{st} (declared)")
                        } else {
                            st.clone()
                        }];
                        row.extend(counts.iter().zip(&lf_hours).map(|(k, h)| {
                            if *h > 0.0 {
                                format!("{:.2}/h ({k})", *k as f64 / h)
                            } else {
                                "–".into()
                            }
                        }));
                        row
                    })
                    .collect();
                figures.push_str("<h2>False alarms per hour by stage (leak-free runs)</h2>");
                table(&mut figures, "false-alarms-by-stage", &head, &rows);
            }
        }
    }

    // C. Sizing error.
    {
        let mut c = Chart::new(
            "fig-sizing",
            "Leak-area error of the EKF at the end of each leak run",
            XScale::Category(ctrls.clone()),
            "controller",
            "|estimated − true| / true leak area (%)",
        );
        let mut rows = Vec::new();
        for (k, name) in ctrls.iter().enumerate() {
            let mine: Vec<&&Run> = leak.iter().filter(|r| &r.controller == name).collect();
            let points: Vec<(f64, f64, String)> = mine
                .iter()
                .enumerate()
                .filter_map(|(i, r)| {
                    let e = r.area_rel_error? * 100.0;
                    Some((
                        k as f64 + jitter(i),
                        e,
                        format!(
                            "{}: {} % leak, error {e:.2} %",
                            r.run,
                            r.leak_pct.unwrap_or(f64::NAN)
                        ),
                    ))
                })
                .collect();
            let mut e: Vec<f64> = points.iter().map(|p| p.1).collect();
            let within = e.iter().filter(|&&x| x <= 10.0).count();
            let n = e.len();
            let p95 = percentile(&mut e, 0.95);
            rows.push(vec![
                name.clone(),
                n.to_string(),
                median(&mut e)
                    .map(|m| num(m, 2, "%"))
                    .unwrap_or_else(|| "–".into()),
                p95.map(|m| num(m, 2, "%")).unwrap_or_else(|| "–".into()),
                e.last()
                    .map(|m| num(*m, 2, "%"))
                    .unwrap_or_else(|| "–".into()),
                if n > 0 {
                    format!("{within}/{n}")
                } else {
                    "–".into()
                },
            ]);
            c.series.push(Series::new(
                name.clone(),
                CTRL_COLORS[k % CTRL_COLORS.len()],
                Mark::Points { points },
            ));
        }
        let ymax = c
            .series
            .iter()
            .flat_map(|s| match &s.mark {
                Mark::Points { points } => points.iter().map(|p| p.1).collect::<Vec<_>>(),
                _ => vec![],
            })
            .fold(1.0f64, f64::max);
        c.y_range = Some((0.0, ymax * 1.08));
        c.plot_height = 220.0;
        svg::render(&c, &mut figures);
        figures.push_str("<h2>Leak-area error</h2>");
        table(
            &mut figures,
            "sizing",
            &[
                "controller",
                "leak runs",
                "median",
                "p95",
                "max",
                "within 10 %",
            ],
            &rows,
        );
    }

    // D. Confusion matrix of the isolation.
    let mut truths: Vec<String> = Vec::new();
    let mut ests: Vec<String> = Vec::new();
    for r in &runs {
        if !truths.contains(&r.true_isolation) {
            truths.push(r.true_isolation.clone());
        }
        if !ests.contains(&r.est_isolated) {
            ests.push(r.est_isolated.clone());
        }
    }
    for t in &truths {
        if !ests.contains(t) {
            ests.push(t.clone());
        }
    }
    let mut counts: HashMap<(&str, &str), usize> = HashMap::new();
    for r in &runs {
        *counts
            .entry((r.true_isolation.as_str(), r.est_isolated.as_str()))
            .or_default() += 1;
    }
    let mut aside = String::new();
    aside.push_str("<h2>Isolation: confusion matrix</h2><p class=\"muted\">Rows: the injected fault's right isolation; columns: the diagnosis' isolated fault at the end of the run (all controllers).</p>");
    let _ = write!(
        aside,
        "<table class=\"confusion\"><thead><tr><th>true \\ isolated</th>"
    );
    for e in &ests {
        let _ = write!(aside, "<th>{}</th>", esc(e));
    }
    aside.push_str("<th>right</th></tr></thead><tbody>");
    for t in &truths {
        let total: usize = ests
            .iter()
            .map(|e| counts.get(&(t.as_str(), e.as_str())).copied().unwrap_or(0))
            .sum();
        let _ = write!(aside, "<tr><th>{}</th>", esc(t));
        for e in &ests {
            let k = counts.get(&(t.as_str(), e.as_str())).copied().unwrap_or(0);
            let frac = if total > 0 {
                k as f64 / total as f64
            } else {
                0.0
            };
            let (r, g, b) = if t == e { (0, 158, 115) } else { (213, 94, 0) };
            let _ = write!(
                aside,
                "<td class=\"heat\" style=\"background: rgba({r}, {g}, {b}, {:.2})\">{k}</td>",
                if k > 0 { 0.12 + 0.6 * frac } else { 0.0 }
            );
        }
        let right = counts.get(&(t.as_str(), t.as_str())).copied().unwrap_or(0);
        let _ = write!(aside, "<td class=\"num\">{right}/{total}</td></tr>");
    }
    aside.push_str("</tbody></table>");
    // Per controller: isolation right, declared false alarms, detection.
    aside.push_str("<h2>Per controller</h2>");
    let rows: Vec<Vec<String>> = ctrls
        .iter()
        .enumerate()
        .map(|(i, n)| {
            let mine: Vec<&Run> = runs.iter().filter(|r| &r.controller == n).collect();
            let right = mine
                .iter()
                .filter(|r| r.est_isolated == r.true_isolation)
                .count();
            let l: Vec<&&Run> = leak.iter().filter(|r| &r.controller == n).collect();
            let det = l.iter().filter(|r| r.delay_detected_s.is_some()).count();
            let declared: u64 = leak_free
                .iter()
                .filter(|r| &r.controller == n)
                .map(|r| r.false_alarms_declared)
                .sum();
            vec![
                n.clone(),
                format!("{right}/{}", mine.len()),
                format!("{det}/{}", l.len()),
                format!("{declared} in {:.1} h", lf_hours[i]),
            ]
        })
        .collect();
    table(
        &mut aside,
        "per-controller",
        &[
            "controller",
            "isolation right",
            "leaks detected",
            "declared false alarms",
        ],
        &rows,
    );
    let hours: f64 = runs.iter().map(|r| r.duration_s).sum::<f64>() / 3600.0;
    let _ = write!(
        aside,
        "<h2>Runs</h2><p>{} runs ({} leak, {} leak-free, {} other faults), {hours:.1} simulated hours; controllers {}.</p>",
        runs.len(),
        leak.len(),
        leak_free.len(),
        runs.len() - leak.len() - leak_free.len(),
        esc(&ctrls.join(", "))
    );
    if summaries.is_none() {
        aside.push_str("<p class=\"muted\">No runs.jsonl beside campaign.csv: no per-stage false alarms, no per-rig table.</p>");
    }

    // E. Random-rig campaign: one row per rig.
    if let Some(sums) = &summaries {
        let rigged: Vec<(&Run, &Value)> = runs
            .iter()
            .filter_map(|r| {
                sums.get(&r.run)
                    .and_then(|s| s.get("rig"))
                    .filter(|v| v.is_object())
                    .map(|v| (r, v))
            })
            .collect();
        if !rigged.is_empty() {
            let mut keys: Vec<String> = Vec::new();
            for (_, rig) in &rigged {
                for (k, v) in rig.as_object().into_iter().flatten() {
                    if !v.is_object() && !v.is_array() && !keys.contains(k) {
                        keys.push(k.clone());
                    }
                }
            }
            let mut head: Vec<&str> = keys.iter().map(String::as_str).collect();
            head.extend([
                "run",
                "controller",
                "fault",
                "state",
                "isolated",
                "isolation right",
                "delay to leak_detected",
                "false alarms",
                "area error",
            ]);
            let rows: Vec<Vec<String>> = rigged
                .iter()
                .map(|(r, rig)| {
                    let mut row: Vec<String> = keys
                        .iter()
                        .map(|k| match rig.get(k) {
                            Some(Value::String(s)) => s.clone(),
                            Some(Value::Number(n)) => n.to_string(),
                            Some(Value::Bool(b)) => b.to_string(),
                            _ => "–".into(),
                        })
                        .collect();
                    row.extend([
                        r.run.clone(),
                        r.controller.clone(),
                        r.kind.clone(),
                        r.est_state.clone(),
                        r.est_isolated.clone(),
                        (r.est_isolated == r.true_isolation).to_string(),
                        r.delay_detected_s
                            .map(|d| format!("{d:.1} s"))
                            .unwrap_or_else(|| "–".into()),
                        r.false_alarms.to_string(),
                        r.area_rel_error
                            .map(|e| num(e * 100.0, 2, "%"))
                            .unwrap_or_else(|| "–".into()),
                    ]);
                    row
                })
                .collect();
            below.push_str("<section class=\"wide\"><h2>Random rigs: one row per rig</h2>");
            table(&mut below, "rigs", &head, &rows);
            below.push_str("</section>");
        }
    }

    let header = format!(
        "<h1>tankbench campaign report</h1><p>campaign.csv{} · {} runs · {hours:.1} simulated hours</p>",
        if summaries.is_some() {
            " and runs.jsonl"
        } else {
            ""
        },
        runs.len()
    );
    Ok(CampaignPage {
        html: html::page(
            "tankbench campaign report",
            &header,
            &[],
            &figures,
            &aside,
            &below,
        ),
        runs: runs.len(),
    })
}

/// Write `DIR/campaign.html` from the campaign's csv and jsonl texts (`bench campaign`).
pub fn write_campaign_html(
    dir: &Path,
    csv_text: &str,
    jsonl: &str,
) -> Result<PathBuf, ReportError> {
    let csv_path = dir.join("campaign.csv");
    let jsonl_path = dir.join("runs.jsonl");
    let page = campaign_html(
        csv_text,
        &csv_path.display().to_string(),
        Some((jsonl, &jsonl_path.display().to_string())),
    )?;
    let out = dir.join("campaign.html");
    html::write_atomic(&out, &page.html).map_err(|source| ReportError::Write {
        path: out.clone(),
        source,
    })?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::campaign::{CampaignOptions, CampaignPlan, run_campaign_with};
    use crate::report::{ReportOptions, write_report};
    use diag_node::control::ControllerKind;
    use plant_emulator::faults::FaultKind;

    fn tiny_campaign(tag: &str) -> (PathBuf, crate::campaign::CampaignReport) {
        let dir = std::env::temp_dir().join(format!(
            "tankbench-report-campaign-{tag}-{}",
            std::process::id()
        ));
        let _ = std::fs::remove_dir_all(&dir);
        let plan = CampaignPlan {
            controllers: vec![ControllerKind::Pi, ControllerKind::Onoff],
            leak_pcts: vec![10.0, 22.0],
            other_faults: vec![(FaultKind::Pump, 0.85)],
            fault_run_s: 400.0,
            onset_base_s: 250.0,
            onset_jitter_s: 50.0,
            leak_free_run_s: 360.0,
            progress: false,
            ..CampaignPlan::default()
        };
        let opts = CampaignOptions {
            out_dir: dir.clone(),
            seeds: 1,
            leak_free_hours: 0.2,
            threads: 2,
            calibration: None,
            resume: false,
            interrupt: None,
        };
        let r = run_campaign_with(&opts, &plan).unwrap();
        (dir, r)
    }

    fn doc(html: &str) -> roxmltree::Document<'_> {
        roxmltree::Document::parse_with_options(
            html,
            roxmltree::ParsingOptions {
                allow_dtd: true,
                ..Default::default()
            },
        )
        .unwrap_or_else(|e| panic!("campaign.html is not well-formed: {e}"))
    }

    fn series_points(d: &roxmltree::Document, fig: &str, name: &str) -> (usize, usize) {
        let f = d
            .descendants()
            .find(|n| n.attribute("id") == Some(fig))
            .unwrap();
        let s = f
            .descendants()
            .find(|n| {
                n.attribute("class") == Some("series") && n.attribute("data-name") == Some(name)
            })
            .unwrap_or_else(|| panic!("{fig}: no series {name}"));
        let claimed = s.attribute("data-points").unwrap().parse().unwrap();
        let drawn = s
            .descendants()
            .map(|n| match n.tag_name().name() {
                "circle" | "rect" => 1,
                "polyline" => n.attribute("points").unwrap().split(' ').count(),
                _ => 0,
            })
            .sum();
        (claimed, drawn)
    }

    #[test]
    fn bench_campaign_writes_campaign_html_and_bench_report_on_the_directory_writes_the_same() {
        let (dir, r) = tiny_campaign("same");
        let html = std::fs::read_to_string(dir.join("campaign.html")).unwrap();
        let out = dir.join("again.html");
        let w = write_report(&ReportOptions {
            input: dir.clone(),
            out: Some(out.clone()),
            summary: None,
        })
        .unwrap();
        assert_eq!(w.kind, "campaign");
        assert_eq!(w.items, r.runs.len() as u64);
        assert_eq!(
            std::fs::read_to_string(&out).unwrap(),
            html,
            "not the same page"
        );
        assert!(
            !html.contains("http://") && !html.contains("https://") && !html.contains("<script")
        );
        let d = doc(&html);
        // Delay against size: one circle per detected PI leak run.
        let detected = r
            .runs
            .iter()
            .filter(|x| {
                x.spec.controller == ControllerKind::Pi
                    && x.spec.kind == crate::campaign::RunKind::Fault(FaultKind::Leak)
                    && x.summary
                        .detections
                        .iter()
                        .any(|d| d.stage == "leak_detected" || d.stage == "leak_isolated_sized")
            })
            .count();
        assert!(detected > 0);
        assert_eq!(
            series_points(&d, "fig-delay", "pi runs"),
            (detected, detected)
        );
        assert_eq!(
            series_points(&d, "fig-false-alarms", "any stage flag or state edge"),
            (2, 2)
        );
        let (c, n) = series_points(&d, "fig-sizing", "onoff");
        assert_eq!((c, n), (2, 2), "one point per onoff leak run");
        // The confusion matrix counts every run once.
        let total: usize = d
            .descendants()
            .filter(|n| n.has_tag_name("table") && n.attribute("class") == Some("confusion"))
            .flat_map(|t| {
                t.descendants()
                    .filter(|n| n.attribute("class") == Some("heat"))
            })
            .map(|c| c.text().unwrap().parse::<usize>().unwrap())
            .sum();
        assert_eq!(total, r.runs.len());
        assert!(!html.contains("Random rigs"), "a rig table without rigs");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn runs_with_a_rig_object_get_one_row_per_rig_and_a_bad_csv_is_an_input_error() {
        let (dir, r) = tiny_campaign("rigs");
        let jsonl = std::fs::read_to_string(dir.join("runs.jsonl")).unwrap();
        let rigged: String = jsonl
            .lines()
            .enumerate()
            .map(|(i, l)| {
                let mut v: Value = serde_json::from_str(l).unwrap();
                v["rig"] = serde_json::json!({"name": format!("rig-{i}"), "area1_cm2": 80.0 + i as f64, "dbc": {"skip": true}});
                v.to_string() + "\n"
            })
            .collect();
        let csv_text = std::fs::read_to_string(dir.join("campaign.csv")).unwrap();
        let html = campaign_html(&csv_text, "campaign.csv", Some((&rigged, "runs.jsonl")))
            .unwrap()
            .html;
        let d = doc(&html);
        let rows: Vec<roxmltree::Node> = d
            .descendants()
            .filter(|n| n.has_tag_name("table") && n.attribute("class") == Some("rigs"))
            .flat_map(|t| t.descendants().filter(|n| n.has_tag_name("tr")).skip(1))
            .collect();
        assert_eq!(rows.len(), r.runs.len());
        assert!(html.contains("rig-3") && html.contains("area1_cm2"));
        // Without runs.jsonl: the figures, and a note.
        let html = campaign_html(&csv_text, "campaign.csv", None).unwrap().html;
        assert!(html.contains("No runs.jsonl"));
        doc(&html);
        // A csv that is not a campaign's.
        let e = campaign_html("a,b\n1,2\n", "x/campaign.csv", None).unwrap_err();
        assert!(
            e.is_input()
                && e.to_string().contains("x/campaign.csv")
                && e.to_string().contains("\"run\""),
            "{e}"
        );
        let mut lines = csv_text.lines();
        let hdr: Vec<&str> = lines.next().unwrap().split(',').collect();
        let mut cols: Vec<String> = lines.next().unwrap().split(',').map(String::from).collect();
        let k = hdr.iter().position(|h| *h == "duration_s").unwrap();
        cols[k] = "abc".into();
        let text = format!("{}\n{}\n", hdr.join(","), cols.join(","));
        let e = campaign_html(&text, "c.csv", None).unwrap_err();
        assert!(
            e.to_string().contains("line 2") && e.to_string().contains("duration_s"),
            "{e}"
        );
        let e = campaign_html(&csv_text, "c.csv", Some(("{\"x\": 1}\n", "r.jsonl"))).unwrap_err();
        assert!(e.to_string().contains("r.jsonl: line 1"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
