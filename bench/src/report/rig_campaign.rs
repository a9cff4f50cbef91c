//! The HTML report of a random-rig campaign (`bench campaign --rigs N`): one row per rig with
//! what it was (configuration, controller, period, setpoint, noise), what `bench calibrate`
//! said, what the rig check raised, and its outcome (false leak alarms, leaks reaching
//! leak_detected and their delays, sizing, interval coverage, the leak during a pump fault),
//! then the campaign's targets as `rig-campaign.md` states them. Read from the campaign's own
//! files (`rigs.csv`, `rig-runs.csv`, `rig-campaign.md`), so `bench report DIR` remakes it.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde::Deserialize;

use super::ReportError;
use super::html::{self, esc};

/// One row of `rigs.csv` (the columns the report shows).
#[derive(Debug, Deserialize)]
struct RigRow {
    rig: usize,
    config: String,
    controller: String,
    period_ms: u32,
    setpoint_cm: f64,
    level_noise_cm: f64,
    flow_noise_cm3s: f64,
    operating_inflow_cm3s: f64,
    calibration: String,
}

/// One row of `rig-runs.csv` (the columns the report uses).
#[derive(Debug, Deserialize)]
struct RunRow {
    rig: usize,
    kind: String,
    leak_pct: Option<f64>,
    duration_s: f64,
    delay_leak_detected_s: Option<f64>,
    false_leak_alarms: u64,
    isolated_faults: String,
    area_rel_error: Option<f64>,
    covers: Option<bool>,
    rig_check_reasons_seen: String,
}

fn read_csv<T: for<'de> Deserialize<'de>>(text: &str, origin: &str) -> Result<Vec<T>, ReportError> {
    csv::Reader::from_reader(text.as_bytes())
        .deserialize()
        .enumerate()
        .map(|(i, r)| r.map_err(|e| ReportError::Input(format!("{origin}: row {}: {e}", i + 2))))
        .collect()
}

/// What a rig's runs add up to.
#[derive(Default)]
struct Outcome {
    leak_free_h: f64,
    false_leak_alarms: u64,
    leaks: u32,
    detected: u32,
    delays: Vec<f64>,
    worst_area_err: Option<f64>,
    covered: u32,
    with_interval: u32,
    pump_then_leak: Option<String>,
    reasons: Vec<String>,
}

/// The page of the campaign in `dir` (its `rigs.csv`, `rig-runs.csv` and, when present,
/// `rig-campaign.md`), and the number of rigs.
pub fn rig_campaign_page(dir: &std::path::Path) -> Result<(String, usize), ReportError> {
    let read = |name: &str| {
        let p = dir.join(name);
        std::fs::read_to_string(&p)
            .map(|t| (t, p.display().to_string()))
            .map_err(|e| ReportError::Input(format!("{}: cannot read: {e}", p.display())))
    };
    let (rigs, rigs_origin) = read("rigs.csv")?;
    let (runs, runs_origin) = read("rig-runs.csv")?;
    let md = read("rig-campaign.md").ok().map(|(t, _)| t);
    rig_campaign_html((&rigs, &rigs_origin), (&runs, &runs_origin), md.as_deref())
}

/// The page, and the number of rigs in it.
pub fn rig_campaign_html(
    rigs_csv: (&str, &str),
    runs_csv: (&str, &str),
    markdown: Option<&str>,
) -> Result<(String, usize), ReportError> {
    let rigs: Vec<RigRow> = read_csv(rigs_csv.0, rigs_csv.1)?;
    let runs: Vec<RunRow> = read_csv(runs_csv.0, runs_csv.1)?;
    if rigs.is_empty() {
        return Err(ReportError::Input(format!("{}: no rig", rigs_csv.1)));
    }
    let mut by_rig: BTreeMap<usize, Outcome> = BTreeMap::new();
    for r in &runs {
        let o = by_rig.entry(r.rig).or_default();
        o.false_leak_alarms += r.false_leak_alarms;
        for reason in r.rig_check_reasons_seen.split_whitespace() {
            if !o.reasons.iter().any(|x| x == reason) {
                o.reasons.push(reason.to_string());
            }
        }
        if r.kind == "leak_free" {
            o.leak_free_h += r.duration_s / 3600.0;
            continue;
        }
        if r.kind == "pump_then_leak" {
            o.pump_then_leak = Some(format!(
                "leak {}; isolated {}",
                r.delay_leak_detected_s
                    .map_or("missed".to_string(), |d| format!("after {d:.1} s")),
                if r.isolated_faults.is_empty() {
                    "nothing"
                } else {
                    &r.isolated_faults
                }
            ));
            continue;
        }
        if r.leak_pct.is_some_and(|p| p >= 5.0) {
            o.leaks += 1;
            if let Some(d) = r.delay_leak_detected_s {
                o.detected += 1;
                o.delays.push(d);
            }
            if let Some(e) = r.area_rel_error {
                o.worst_area_err = Some(o.worst_area_err.map_or(e.abs(), |w: f64| w.max(e.abs())));
            }
        }
        if let Some(c) = r.covers {
            o.with_interval += 1;
            o.covered += u32::from(c);
        }
    }
    let mut rows = Vec::with_capacity(rigs.len());
    let (mut refused, mut flagged) = (0, 0);
    for g in &rigs {
        let o = by_rig.remove(&g.rig).unwrap_or_default();
        let ok = g.calibration == "ok";
        refused += usize::from(!ok);
        flagged += usize::from(!o.reasons.is_empty());
        let delays = if o.delays.is_empty() {
            "–".to_string()
        } else {
            let mut d = o.delays.clone();
            d.sort_by(f64::total_cmp);
            format!("{:.1} / {:.1} s", d[d.len() / 2], d[d.len() - 1])
        };
        rows.push(vec![
            format!("rig{:03}", g.rig),
            g.config.clone(),
            g.controller.clone(),
            format!("{} ms", g.period_ms),
            html::num(g.setpoint_cm, 1, "cm"),
            format!("{:.3} cm, {:.2} cm³/s", g.level_noise_cm, g.flow_noise_cm3s),
            html::num(g.operating_inflow_cm3s, 1, "cm³/s"),
            if ok {
                "ok".into()
            } else {
                g.calibration.clone()
            },
            if o.reasons.is_empty() {
                "–".into()
            } else {
                o.reasons.join(", ")
            },
            format!("{} in {:.1} h", o.false_leak_alarms, o.leak_free_h),
            if o.leaks == 0 {
                "–".into()
            } else {
                format!("{}/{}", o.detected, o.leaks)
            },
            delays,
            o.worst_area_err
                .map_or("–".into(), |e| format!("{:.1} %", 100.0 * e)),
            if o.with_interval == 0 {
                "–".into()
            } else {
                format!("{}/{}", o.covered, o.with_interval)
            },
            o.pump_then_leak.unwrap_or_else(|| "–".into()),
        ]);
    }
    let mut below = String::new();
    below.push_str("<section class=\"wide\"><h2>One row per rig</h2>");
    html::table(
        &mut below,
        "rigs",
        &[
            "rig",
            "configuration",
            "controller",
            "period",
            "setpoint",
            "noise (level, flow)",
            "operating inflow",
            "bench calibrate",
            "rig check raised",
            "false leak alarms",
            "leaks ≥ 5 % reaching leak_detected",
            "delay median / max",
            "worst area error (≥ 5 %)",
            "95 % interval covers",
            "10 % leak during a pump fault",
        ],
        &rows,
    );
    below.push_str("</section>");
    if let Some(md) = markdown {
        // The campaign's own targets table, as rig-campaign.md states it.
        let lines: Vec<&str> = md
            .lines()
            .skip_while(|l| !l.starts_with("## Targets"))
            .skip(1)
            .skip_while(|l| !l.starts_with('|'))
            .take_while(|l| l.starts_with('|'))
            .collect();
        if lines.len() > 2 {
            let cells = |l: &str| -> Vec<String> {
                l.trim_matches('|')
                    .split('|')
                    .map(|c| c.trim().to_string())
                    .collect()
            };
            let head = cells(lines[0]);
            let head: Vec<&str> = head.iter().map(String::as_str).collect();
            let body: Vec<Vec<String>> = lines[2..].iter().map(|l| cells(l)).collect();
            below.push_str("<section class=\"wide\"><h2>Targets</h2>");
            html::table(&mut below, "targets", &head, &body);
            below.push_str("</section>");
        }
    }
    let mut header = String::new();
    let _ = write!(
        header,
        "<h1>tankbench random-rig campaign</h1><p class=\"muted\">{} rigs, {} runs; {} refused by bench calibrate, {} flagged by the rig check. Each rig was calibrated on its own leak-free run; nothing else about it reached its diagnosis.</p>",
        rigs.len(),
        runs.len(),
        refused,
        flagged
    );
    let aside = format!(
        "<h2>Files</h2><p>{}<br/>{}</p>",
        esc(rigs_csv.1),
        esc(runs_csv.1)
    );
    Ok((
        html::page(
            "tankbench random-rig campaign",
            &header,
            &[],
            "",
            &aside,
            &below,
        ),
        rigs.len(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    const RIGS: &str = "rig,config,controller,period_ms,setpoint_cm,level_noise_cm,flow_noise_cm3s,operating_inflow_cm3s,calibration,extra\n\
0,two-tank,pi,100,30,0.05,0.3,42.9,ok,x\n\
1,single-tank,onoff,50,20,0.1,0.6,50,refused: the pump was not excited,x\n";
    const RUNS: &str = "run,rig,kind,leak_pct,seed,duration_s,delay_leak_detected_s,false_leak_alarms,isolated_faults,area_rel_error,covers,rig_check_reasons_seen\n\
r0,0,leak_free,,1,7200,,0,,,,\n\
r1,0,leak5pct-step,5,2,1500,12.5,0,tank_leak,0.02,true,\n\
r2,0,leak10pct-step,10,3,1500,4.0,0,tank_leak,-0.05,false,level_noise\n\
r3,0,pump_then_leak,10,4,1800,30.0,0,pump tank_leak,0.01,true,\n";

    #[test]
    fn one_row_per_rig_with_its_calibration_rig_check_and_outcome() {
        let md = "# x\n\n## Targets\n\n| figure | target | measured |\n|---|---|---|\n| false | 0 | PASS 0 |\n\n## Next\n";
        let (page, n) =
            rig_campaign_html((RIGS, "rigs.csv"), (RUNS, "rig-runs.csv"), Some(md)).unwrap();
        assert_eq!(n, 2);
        assert_eq!(page.matches("<tr><td>rig0").count(), 2, "one row per rig");
        assert!(page.contains("0 in 2.0 h"));
        assert!(
            page.contains("<td>2/2</td>"),
            "both leaks of rig 0 detected"
        );
        assert!(page.contains("level_noise"));
        assert!(page.contains("refused: the pump was not excited"));
        assert!(page.contains("leak after 30.0 s; isolated pump tank_leak"));
        assert!(page.contains("5.0 %"), "worst area error");
        assert!(page.contains("PASS 0"), "the targets table");
        assert!(page.contains("1 refused by bench calibrate, 1 flagged"));
    }

    #[test]
    fn a_bad_row_is_refused_naming_the_file_and_row() {
        let bad = RUNS.replace(
            "r1,0,leak5pct-step,5,2,1500",
            "r1,zero,leak5pct-step,5,2,1500",
        );
        let e = rig_campaign_html((RIGS, "rigs.csv"), (&bad, "rig-runs.csv"), None).unwrap_err();
        assert!(e.to_string().contains("rig-runs.csv: row 3"), "{e}");
    }
}
