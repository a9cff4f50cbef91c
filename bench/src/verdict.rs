//! Verdicts: a scenario's `[expect]` table ([`Expectations`]) checked against the summary of
//! its run, one [`Verdict`] per expectation, and the JUnit XML of them for CI pipelines.
//!
//! The same check runs at the end of `bench run` (lockstep and `--iface`) and `bench replay`,
//! on the summary the scorer built from the frames ([`crate::score`]); the verdicts go into
//! `summary.json` (`verdicts`), and a failed one makes the command exit with
//! [`EXIT_EXPECTATION_FAILED`]. Every verdict says what was measured and by how much it passed
//! or failed (`margin`: the limit minus the measurement, in the expectation's unit: negative
//! when it failed).

use std::path::Path;
use std::time::Duration;

use anyhow::Context;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use tankbench_rig::scenario::Expectations;

use crate::score::Summary;

/// Exit code of `bench run` and `bench replay` when the run finished but an expectation of the
/// scenario's `[expect]` table failed (0 success, 1 runtime failure, 2 bad input).
pub const EXIT_EXPECTATION_FAILED: u8 = 3;

/// One expectation, checked.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Verdict {
    /// The expectation as written: `leak_detected_within_s = 60`.
    pub name: String,
    /// Its key in `[expect]`.
    pub key: String,
    pub passed: bool,
    /// What was measured, against what, and by how much it passed or failed.
    pub detail: String,
    /// The measurement in the expectation's unit (a label for the label keys); `null` when
    /// there was nothing to measure (e.g. never detected, never settled).
    pub measured: Value,
    /// Limit minus measurement, in the expectation's unit, for the numeric keys: the headroom
    /// of a pass, how far over the limit a failure is (negative). `null` otherwise.
    pub margin: Option<f64>,
}

/// Two decimals, trailing zeros dropped (`7.25`, `60`, `0.1`).
fn n(v: f64) -> String {
    let s = format!("{v:.2}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" { "0".into() } else { s.into() }
}

/// A limit as the file wrote it (`60`, `1.5`).
fn lim(v: f64) -> String {
    format!("{v}")
}

struct Checker<'a> {
    s: &'a Summary,
    out: Vec<Verdict>,
}

impl Checker<'_> {
    fn push(
        &mut self,
        key: &str,
        value: String,
        passed: bool,
        detail: String,
        measured: Value,
        margin: Option<f64>,
    ) {
        self.out.push(Verdict {
            name: format!("{key} = {value}"),
            key: key.to_string(),
            passed,
            detail,
            measured,
            margin,
        });
    }

    /// `measured <= limit`, with the margin.
    fn at_most(
        &mut self,
        key: &str,
        limit: f64,
        measured: Option<f64>,
        unit: &str,
        what: impl Fn(f64) -> String,
        missing: &str,
    ) {
        match measured {
            Some(m) if m.is_finite() => {
                let margin = limit - m;
                let passed = margin >= 0.0;
                let by = if passed {
                    format!("{} {unit} to spare", n(margin))
                } else {
                    format!("{} {unit} over", n(-margin))
                };
                let detail = format!("{} (limit {} {unit}: {by})", what(m), lim(limit));
                self.push(key, lim(limit), passed, detail, m.into(), Some(margin));
            }
            _ => self.push(
                key,
                lim(limit),
                false,
                format!("{missing} (limit {} {unit})", lim(limit)),
                Value::Null,
                None,
            ),
        }
    }

    /// The first rise, at or after the onset, of any of `stages`.
    fn first_of(&self, stages: &[&str]) -> Option<&crate::score::Detection> {
        self.s
            .detections
            .iter()
            .filter(|d| stages.contains(&d.stage.as_str()))
            .min_by(|a, b| a.delay_s.total_cmp(&b.delay_s))
    }

    fn within_onset(&mut self, key: &str, limit: Option<f64>, stages: &[&str], what: &str) {
        let Some(limit) = limit else { return };
        let Some(onset) = onset_s(self.s) else {
            let detail = "the run has no fault onset to count from".to_string();
            self.push(key, lim(limit), false, detail, Value::Null, None);
            return;
        };
        if !self.s.diagnosis_observed {
            return self.unobserved(key, lim(limit));
        }
        let first = self.first_of(stages).map(|d| (d.stage.clone(), d.delay_s));
        let after = self.s.duration_s - onset;
        self.at_most(
            key,
            limit,
            first.as_ref().map(|f| f.1),
            "s",
            |d| {
                let stage = first.as_ref().map_or("", |f| f.0.as_str());
                format!("{stage} {} s after the onset at {} s", n(d), n(onset))
            },
            &format!(
                "never reached {what} in the {} s after the onset at {} s",
                n(after),
                n(onset)
            ),
        );
    }

    fn unobserved(&mut self, key: &str, value: String) {
        self.push(
            key,
            value,
            false,
            "the diag node's DiagStatus is not on this bus: nothing to check it against".into(),
            Value::Null,
            None,
        );
    }

    fn label(&mut self, key: &str, want: Option<&str>, got: &str, what: &str) {
        let Some(want) = want else { return };
        let value = format!("\"{want}\"");
        if !self.s.diagnosis_observed {
            return self.unobserved(key, value);
        }
        let passed = got == want;
        let detail = if passed {
            format!("{what} {got} at the end of the run")
        } else if got.is_empty() {
            format!("no {what} at the end of the run (no DiagStatus frame), expected {want}")
        } else {
            format!("{what} {got} at the end of the run, expected {want}")
        };
        self.push(key, value, passed, detail, got.into(), None);
    }
}

/// The first plant fault's onset, s since the start (a bus fault is no onset: what the
/// diagnosis raises under one alone is a false alarm).
fn onset_s(s: &Summary) -> Option<f64> {
    s.faults
        .iter()
        .filter(|f| !f.is_bus())
        .map(|f| f.onset_s)
        .min_by(f64::total_cmp)
}

/// Checks `expect` against a run's summary: one verdict per key present, in the order of
/// [`Expectations`]' fields.
pub fn check(expect: &Expectations, s: &Summary) -> Vec<Verdict> {
    let mut c = Checker { s, out: Vec::new() };
    c.within_onset(
        "leak_detected_within_s",
        expect.leak_detected_within_s,
        &["leak_detected", "leak_isolated_sized"],
        "leak_detected",
    );
    c.within_onset(
        "isolated_within_s",
        expect.isolated_within_s,
        &["leak_isolated_sized", "other_fault"],
        "an isolation (leak_isolated_sized or other_fault)",
    );
    let e = &s.estimate;
    c.label(
        "isolated",
        expect.isolated.map(|v| v.label()),
        &e.isolated_fault,
        "isolated fault",
    );
    c.label(
        "degree",
        expect.degree.map(|v| v.label()),
        &e.degree,
        "leak degree",
    );
    c.label(
        "final_state",
        expect.final_state.map(|v| v.label()),
        &e.state,
        "state",
    );
    if let Some(limit) = expect.leak_area_within_pct {
        let truth = e.true_leak_area_cm2;
        if truth > 0.0 {
            let err_pct = 100.0 * (e.leak_area_cm2 - truth).abs() / truth;
            c.at_most(
                "leak_area_within_pct",
                limit,
                Some(err_pct),
                "%",
                |p| {
                    format!(
                        "leak area {:.5} cm^2 against the true {:.5} cm^2: {} % off",
                        e.leak_area_cm2,
                        truth,
                        n(p)
                    )
                },
                "",
            );
        } else {
            c.push(
                "leak_area_within_pct",
                lim(limit),
                false,
                "no true leak area at the end of the run (no TruthLeak frame with an open leak on the bus)"
                    .into(),
                Value::Null,
                None,
            );
        }
    }
    if expect.no_false_alarm == Some(true) {
        let key = "no_false_alarm";
        if !s.diagnosis_observed {
            c.unobserved(key, "true".into());
        } else {
            let window = match onset_s(s) {
                Some(o) => format!("before the onset at {} s", n(o)),
                None => format!("in the {} s of the run", n(s.duration_s)),
            };
            let fa = &s.false_alarms;
            let detail = if fa.is_empty() {
                format!("no stage flag or state rose {window}")
            } else {
                let list: Vec<String> = fa
                    .iter()
                    .take(5)
                    .map(|f| format!("{} at {} s", f.stage, n(f.t_s)))
                    .collect();
                format!(
                    "{} false alarm{} {window}: {}{}",
                    fa.len(),
                    if fa.len() == 1 { "" } else { "s" },
                    list.join(", "),
                    if fa.len() > 5 { ", ..." } else { "" }
                )
            };
            let measured = Value::from(fa.len());
            c.push(key, "true".into(), fa.is_empty(), detail, measured, None);
        }
    }
    let ctl = &s.control;
    let never = format!(
        "the level never settled (within ±{} cm of {} cm for 30 s)",
        n(ctl.settle_band_cm),
        n(ctl.setpoint_cm)
    );
    if let Some(limit) = expect.setpoint_reached_within_s {
        c.at_most(
            "setpoint_reached_within_s",
            limit,
            ctl.settled_at_s,
            "s",
            |t| format!("settled at {} s", n(t)),
            &never,
        );
    }
    if let Some(limit) = expect.max_error_after_settling_cm {
        c.at_most(
            "max_error_after_settling_cm",
            limit,
            ctl.max_abs_error_cm,
            "cm",
            |v| format!("max |e| {} cm after settling", n(v)),
            &never,
        );
    }
    if let Some(limit) = expect.mean_error_after_settling_cm {
        c.at_most(
            "mean_error_after_settling_cm",
            limit,
            ctl.mean_abs_error_cm,
            "cm",
            |v| format!("mean |e| {} cm after settling", n(v)),
            &never,
        );
    }
    c.out
}

/// True when every verdict passed (also when there are none).
pub fn all_passed(verdicts: &[Verdict]) -> bool {
    verdicts.iter().all(|v| v.passed)
}

/// One line per verdict: `PASS leak_detected_within_s = 60: leak_detected 7.8 s after ...`.
pub fn verdict_line(v: &Verdict) -> String {
    format!(
        "{} {}: {}",
        if v.passed { "PASS" } else { "FAIL" },
        v.name,
        v.detail
    )
}

/// Prints the verdicts (passes on stdout, failures on stderr, then how many failed) and
/// returns the exit code they call for: [`EXIT_EXPECTATION_FAILED`] when one failed, else
/// success. A closed stdout or stderr (`| head`) is not an error: the exit code still tells.
pub fn print(scenario: &str, verdicts: &[Verdict]) -> std::process::ExitCode {
    use std::io::Write;
    let failed = verdicts.iter().filter(|v| !v.passed).count();
    for v in verdicts {
        let _ = if v.passed {
            writeln!(std::io::stdout(), "{}", verdict_line(v))
        } else {
            writeln!(std::io::stderr(), "{}", verdict_line(v))
        };
    }
    if failed > 0 {
        let _ = writeln!(
            std::io::stderr(),
            "{scenario}: {failed} of {} expectations failed (exit code {EXIT_EXPECTATION_FAILED})",
            verdicts.len()
        );
        std::process::ExitCode::from(EXIT_EXPECTATION_FAILED)
    } else {
        std::process::ExitCode::SUCCESS
    }
}

/// The JUnit XML of a run's verdicts: one `<testsuite>` named after the scenario, one
/// `<testcase>` per expectation (`classname` = `tankbench.<scenario>`, `name` = the
/// expectation as written), a failed one with `<failure message="..." type="expectation">`
/// carrying the detail. The shape Jenkins' JUnit plugin and GitLab's test reports read.
pub fn junit_xml(summary: &Summary, command: &str, wall: Duration) -> anyhow::Result<String> {
    use quick_junit::{NonSuccessKind, Report, TestCase, TestCaseStatus, TestSuite};
    let mut suite = TestSuite::new(summary.scenario.as_str());
    suite.set_time(wall);
    suite.add_property(("mode", summary.mode.as_str()));
    suite.add_property(("rig", summary.rig.as_str()));
    suite.add_property(("command", command));
    for v in &summary.verdicts {
        let status = if v.passed {
            TestCaseStatus::success()
        } else {
            let mut st = TestCaseStatus::non_success(NonSuccessKind::Failure);
            st.set_message(v.detail.as_str());
            st.set_type("expectation");
            st.set_description(format!("{}\n{}", v.name, v.detail));
            st
        };
        let mut tc = TestCase::new(v.name.as_str(), status);
        tc.set_classname(format!("tankbench.{}", summary.scenario));
        tc.set_system_out(v.detail.as_str());
        suite.add_test_case(tc);
    }
    let mut report = Report::new("tankbench");
    report.set_time(wall);
    report.add_test_suite(suite);
    report.to_string().context("serialising the JUnit report")
}

/// Writes [`junit_xml`] to `path` atomically (a temp file renamed over it).
pub fn write_junit(
    path: &Path,
    summary: &Summary,
    command: &str,
    wall: Duration,
) -> anyhow::Result<()> {
    let xml = junit_xml(summary, command, wall)?;
    if let Some(dir) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let tmp = path.with_extension("xml.tmp");
    std::fs::write(&tmp, xml).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path)
        .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::score::{ControlReport, Detection, EstimateReport, FalseAlarm, TruthFault};
    use tankbench_dbc::msg::{DiagState, IsolatedFault, LeakDegree};

    fn leak_summary() -> Summary {
        Summary {
            scenario: "pi-leak".into(),
            mode: "lockstep".into(),
            duration_s: 1800.0,
            diagnosis_observed: true,
            faults: vec![TruthFault {
                kind: "leak".into(),
                onset_s: 900.0,
                magnitude: 0.01,
                ramp_s: 0.0,
                until_s: None,
                bus: None,
            }],
            detections: vec![
                Detection {
                    stage: "slope".into(),
                    t_s: 905.0,
                    delay_s: 5.0,
                },
                Detection {
                    stage: "leak_detected".into(),
                    t_s: 907.5,
                    delay_s: 7.5,
                },
            ],
            estimate: EstimateReport {
                state: "leak_isolated_sized".into(),
                isolated_fault: "tank_leak".into(),
                degree: "medium".into(),
                leak_area_cm2: 0.0104,
                true_leak_area_cm2: 0.01,
                ..Default::default()
            },
            control: ControlReport {
                setpoint_cm: 30.0,
                setpoint_reached: true,
                settled_at_s: Some(120.0),
                settle_band_cm: 1.0,
                iae_cm_s: Some(10.0),
                max_abs_error_cm: Some(0.6),
                mean_abs_error_cm: Some(0.1),
            },
            ..Default::default()
        }
    }

    fn all_keys() -> Expectations {
        Expectations {
            leak_detected_within_s: Some(60.0),
            isolated_within_s: Some(120.0),
            isolated: Some(IsolatedFault::TankLeak),
            degree: Some(LeakDegree::Medium),
            final_state: Some(DiagState::LeakIsolatedSized),
            leak_area_within_pct: Some(10.0),
            no_false_alarm: Some(true),
            setpoint_reached_within_s: Some(300.0),
            max_error_after_settling_cm: Some(1.0),
            mean_error_after_settling_cm: Some(0.5),
        }
    }

    fn by_key<'a>(v: &'a [Verdict], key: &str) -> &'a Verdict {
        v.iter()
            .find(|x| x.key == key)
            .unwrap_or_else(|| panic!("no verdict {key}"))
    }

    #[test]
    fn every_key_gives_one_verdict_and_a_good_run_passes_them_with_their_margins() {
        let mut s = leak_summary();
        s.detections.push(Detection {
            stage: "leak_isolated_sized".into(),
            t_s: 960.0,
            delay_s: 60.0,
        });
        let v = check(&all_keys(), &s);
        assert_eq!(v.len(), 10);
        assert!(all_passed(&v), "{v:#?}");
        let d = by_key(&v, "leak_detected_within_s");
        assert_eq!(d.name, "leak_detected_within_s = 60");
        assert_eq!(d.margin, Some(52.5));
        assert!(
            d.detail
                .contains("leak_detected 7.5 s after the onset at 900 s"),
            "{}",
            d.detail
        );
        let a = by_key(&v, "leak_area_within_pct");
        assert!((a.measured.as_f64().unwrap() - 4.0).abs() < 1e-9);
        assert!((a.margin.unwrap() - 6.0).abs() < 1e-9);
        assert_eq!(by_key(&v, "isolated").name, "isolated = \"tank_leak\"");
        assert!(check(&Expectations::default(), &s).is_empty());
    }

    #[test]
    fn failures_say_which_expectation_and_by_how_much() {
        let mut s = leak_summary();
        s.detections[1].delay_s = 75.25;
        s.estimate.isolated_fault = "pump".into();
        s.estimate.leak_area_cm2 = 0.012;
        s.false_alarms = vec![FalseAlarm {
            stage: "cusum".into(),
            t_s: 400.0,
        }];
        s.control.max_abs_error_cm = Some(1.4);
        let v = check(&all_keys(), &s);
        let d = by_key(&v, "leak_detected_within_s");
        assert!(!d.passed);
        assert_eq!(d.margin, Some(-15.25));
        assert!(d.detail.contains("15.25 s over"), "{}", d.detail);
        let i = by_key(&v, "isolated");
        assert!(!i.passed && i.detail.contains("pump") && i.detail.contains("expected tank_leak"));
        let a = by_key(&v, "leak_area_within_pct");
        assert!(!a.passed && a.detail.contains("20 % off") && a.detail.contains("10 % over"));
        let f = by_key(&v, "no_false_alarm");
        assert!(
            !f.passed
                && f.detail
                    .contains("1 false alarm before the onset at 900 s: cusum at 400 s")
        );
        let m = by_key(&v, "max_error_after_settling_cm");
        assert!(
            !m.passed && m.detail.contains("0.4 cm over"),
            "{}",
            m.detail
        );
        // The isolation never happened: no measurement, no margin.
        let iso = by_key(&v, "isolated_within_s");
        assert!(!iso.passed && iso.measured.is_null() && iso.margin.is_none());
        assert!(
            iso.detail.contains("never reached an isolation"),
            "{}",
            iso.detail
        );
        assert!(!all_passed(&v));
    }

    #[test]
    fn a_run_that_never_settled_or_never_saw_the_diagnosis_fails_rather_than_passes() {
        let mut s = leak_summary();
        s.control.settled_at_s = None;
        s.control.max_abs_error_cm = None;
        s.control.mean_abs_error_cm = None;
        s.diagnosis_observed = false;
        let v = check(&all_keys(), &s);
        for key in [
            "setpoint_reached_within_s",
            "max_error_after_settling_cm",
            "leak_detected_within_s",
            "isolated",
            "no_false_alarm",
        ] {
            let x = by_key(&v, key);
            assert!(!x.passed, "{key}: {x:?}");
        }
        assert!(
            by_key(&v, "setpoint_reached_within_s")
                .detail
                .contains("never settled")
        );
        assert!(by_key(&v, "isolated").detail.contains("not on this bus"));
        // A leak that is not open at the end has no true area to size against.
        let mut s = leak_summary();
        s.estimate.true_leak_area_cm2 = 0.0;
        let v = check(&all_keys(), &s);
        assert!(!by_key(&v, "leak_area_within_pct").passed);
    }

    #[test]
    fn junit_has_one_testcase_per_expectation_and_a_failure_with_its_message() {
        let mut s = leak_summary();
        s.detections[1].delay_s = 75.0;
        s.verdicts = check(&all_keys(), &s);
        let xml = junit_xml(&s, "bench run pi-leak.toml", Duration::from_millis(1500)).unwrap();
        let doc = roxmltree::Document::parse(&xml).unwrap();
        let root = doc.root_element();
        assert_eq!(root.tag_name().name(), "testsuites");
        let suites: Vec<_> = root
            .children()
            .filter(|n| n.has_tag_name("testsuite"))
            .collect();
        assert_eq!(suites.len(), 1);
        let suite = suites[0];
        assert_eq!(suite.attribute("name"), Some("pi-leak"));
        assert_eq!(suite.attribute("tests"), Some("10"));
        let failed = s.verdicts.iter().filter(|v| !v.passed).count();
        assert_eq!(
            suite.attribute("failures"),
            Some(failed.to_string().as_str())
        );
        assert_eq!(suite.attribute("errors"), Some("0"));
        let cases: Vec<_> = suite
            .children()
            .filter(|n| n.has_tag_name("testcase"))
            .collect();
        assert_eq!(cases.len(), 10);
        for (c, v) in cases.iter().zip(&s.verdicts) {
            assert_eq!(c.attribute("name"), Some(v.name.as_str()));
            assert_eq!(c.attribute("classname"), Some("tankbench.pi-leak"));
            let f = c.children().find(|n| n.has_tag_name("failure"));
            assert_eq!(f.is_some(), !v.passed, "{}", v.name);
            if let Some(f) = f {
                assert_eq!(f.attribute("message"), Some(v.detail.as_str()));
                assert_eq!(f.attribute("type"), Some("expectation"));
            }
        }
    }
}
