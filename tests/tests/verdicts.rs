//! Verdicts end to end: a scenario's `[expect]` table checked at the end of `bench run` and
//! `bench replay`, the exit code 3 of a failed expectation with what failed and by how much
//! (stderr, summary.json, JUnit XML), and the bundled scenarios' expectations.

use std::path::Path;
use std::time::Duration;

use tankbench_tests::{TempDir, bench_run, command, read_summary, run_timeout, write_scenario};

const T: Duration = Duration::from_secs(120);

/// A PI loop with a 10 % leak (0.02 cm^2 at 30 cm: 4.8 cm^3/s of 43) opening at 300 s, after
/// the diag node's rig check has its baseline (a leak inside it is a rig mismatch).
const LEAK: &str = "name = \"verdict-leak\"\nduration_s = 500\nseed = 7\n\n[controller]\nkind = \"pi\"\nsetpoint_cm = 30\n\n[[fault]]\nkind = \"leak\"\nat_s = 300\narea_cm2 = 0.02\n";

/// Expectations the run meets (the project's targets), and one it cannot: filling tank 1 to
/// 30 cm at the pump's full 100 cm^3/s into 100 cm^2 takes 30 s at the very least.
const EXPECT: &str = "\n[expect]\nno_false_alarm = true\nleak_detected_within_s = 60\nisolated = \"tank_leak\"\nleak_area_within_pct = 10\nsetpoint_reached_within_s = 10\n";

/// Checks the JUnit XML: the shape Jenkins' JUnit plugin and GitLab's test reports read
/// (`testsuites` > `testsuite` with `name`, `tests`, `failures`, `errors` > `testcase` with
/// `name` and `classname`, a failed one with `<failure message=...>`), one test case per
/// expectation of the summary, failed exactly where the summary's verdict failed.
fn assert_junit_matches(path: &Path, summary: &serde_json::Value) {
    let xml = std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
    let doc = roxmltree::Document::parse(&xml)
        .unwrap_or_else(|e| panic!("{} is not well-formed XML: {e}", path.display()));
    let root = doc.root_element();
    assert_eq!(root.tag_name().name(), "testsuites");
    let suites: Vec<_> = root
        .children()
        .filter(|n| n.has_tag_name("testsuite"))
        .collect();
    assert_eq!(suites.len(), 1, "{xml}");
    let suite = suites[0];
    let verdicts = summary["verdicts"].as_array().expect("verdicts");
    let failed = verdicts.iter().filter(|v| v["passed"] == false).count();
    assert_eq!(suite.attribute("name"), summary["scenario"].as_str());
    assert_eq!(
        suite.attribute("tests"),
        Some(verdicts.len().to_string().as_str())
    );
    assert_eq!(
        suite.attribute("failures"),
        Some(failed.to_string().as_str())
    );
    assert_eq!(suite.attribute("errors"), Some("0"));
    let cases: Vec<_> = suite
        .children()
        .filter(|n| n.has_tag_name("testcase"))
        .collect();
    assert_eq!(cases.len(), verdicts.len());
    for (c, v) in cases.iter().zip(verdicts) {
        assert_eq!(c.attribute("name"), v["name"].as_str());
        assert!(
            c.attribute("classname")
                .is_some_and(|n| n.starts_with("tankbench.")),
            "{xml}"
        );
        let failure = c.children().find(|n| n.has_tag_name("failure"));
        assert_eq!(failure.is_some(), v["passed"] == false, "{}", v["name"]);
        if let Some(f) = failure {
            assert_eq!(f.attribute("message"), v["detail"].as_str());
        }
    }
}

fn verdict<'a>(summary: &'a serde_json::Value, key: &str) -> &'a serde_json::Value {
    summary["verdicts"]
        .as_array()
        .and_then(|a| a.iter().find(|v| v["key"] == key))
        .unwrap_or_else(|| panic!("no verdict {key} in {}", summary["verdicts"]))
}

#[test]
fn a_failed_expectation_exits_3_and_says_which_and_by_how_much_in_stderr_summary_and_junit() {
    let tmp = TempDir::new("verdict-fail");
    let sc = write_scenario(&tmp, "leak.toml", &format!("{LEAK}{EXPECT}"));
    let out = tmp.join("out");
    let junit = tmp.join("junit/leak.xml");
    let o = bench_run(&sc, &out, &["--junit", junit.to_str().unwrap()], T);
    assert_eq!(
        o.code(),
        Some(3),
        "stdout:\n{}\nstderr:\n{}",
        o.stdout,
        o.stderr
    );
    // Which expectation failed, and by how much, on stderr; the passes on stdout.
    let fail = o
        .stderr
        .lines()
        .find(|l| l.starts_with("FAIL setpoint_reached_within_s = 10: settled at "))
        .unwrap_or_else(|| panic!("no FAIL line:\n{}", o.stderr));
    assert!(fail.contains(" s over)"), "{fail}");
    assert!(
        o.stderr
            .contains("1 of 5 expectations failed (exit code 3)")
    );
    for key in [
        "no_false_alarm",
        "leak_detected_within_s",
        "isolated",
        "leak_area_within_pct",
    ] {
        assert!(
            o.stdout
                .lines()
                .any(|l| l.starts_with(&format!("PASS {key} = "))),
            "{key} did not pass:\n{}\n{}",
            o.stdout,
            o.stderr
        );
    }
    // The same in summary.json, with the measurement and the (negative) margin.
    let s = read_summary(&out);
    let v = verdict(&s, "setpoint_reached_within_s");
    assert_eq!(v["passed"], false);
    let settled = s["control"]["settled_at_s"].as_f64().expect("settled");
    assert!(settled > 30.0, "{settled}");
    assert_eq!(v["measured"].as_f64(), Some(settled));
    assert!((v["margin"].as_f64().unwrap() - (10.0 - settled)).abs() < 1e-9);
    let d = verdict(&s, "leak_detected_within_s");
    assert_eq!(d["passed"], true);
    assert!(d["margin"].as_f64().unwrap() > 0.0);
    assert_junit_matches(&junit, &s);
}

#[test]
fn bench_replay_checks_the_expectations_of_the_recorded_or_the_given_scenario() {
    let tmp = TempDir::new("verdict-replay");
    let failing = write_scenario(&tmp, "leak.toml", &format!("{LEAK}{EXPECT}"));
    let out = tmp.join("out");
    assert_eq!(bench_run(&failing, &out, &[], T).code(), Some(3));
    let mcap = out.join("session.mcap");
    // The recorded scenario's expectations, on the replayed diagnosis: the same failure.
    let junit = tmp.join("replay.xml");
    let mut c = command("bench");
    c.arg("replay")
        .arg(&mcap)
        .args(["--out", tmp.join("replay").to_str().unwrap()])
        .args(["--junit", junit.to_str().unwrap()]);
    let o = run_timeout(&mut c, T);
    assert_eq!(
        o.code(),
        Some(3),
        "stdout:\n{}\nstderr:\n{}",
        o.stdout,
        o.stderr
    );
    assert!(o.stdout.contains("exact match"), "{}", o.stdout);
    assert!(o.stderr.contains("FAIL setpoint_reached_within_s = 10"));
    let s = read_summary(&tmp.join("replay"));
    assert_eq!(s["mode"], "replay-lockstep");
    assert_junit_matches(&junit, &s);
    // The same run with expectations it meets (the nodes are the same: still an exact replay).
    let meets = write_scenario(
        &tmp,
        "meets.toml",
        &format!(
            "{LEAK}{}",
            EXPECT.replace(
                "setpoint_reached_within_s = 10",
                "setpoint_reached_within_s = 150"
            )
        ),
    );
    let mut c = command("bench");
    c.arg("replay").arg(&mcap).arg("--scenario").arg(&meets);
    let o = run_timeout(&mut c, T);
    o.assert_success("replay with expectations the run meets");
    assert!(o.stdout.contains("exact match"), "{}", o.stdout);
    assert_eq!(o.stdout.matches("\nPASS ").count(), 5, "{}", o.stdout);
}

#[test]
fn every_bundled_scenario_carries_expectations() {
    let dir = tankbench_tests::ws_path("scenarios");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        // Calibration files (`*.cal.toml`) live beside the scenarios.
        if !name.ends_with(".toml") || name.ends_with(".cal.toml") {
            continue;
        }
        let (s, _, _) = tankbench_rig::Scenario::load(&p, None)
            .unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        assert!(
            !s.expect.is_empty(),
            "{} has no [expect] table",
            p.display()
        );
        let leak = s.faults.iter().any(|f| f.kind.name() == "leak");
        if leak {
            let e = &s.expect;
            assert!(
                e.leak_detected_within_s.is_some()
                    && e.isolated.is_some()
                    && e.leak_area_within_pct.is_some(),
                "{}: a leak scenario expects its detection, isolation and size",
                p.display()
            );
        }
        if s.expect.no_false_alarm.is_none() {
            assert_eq!(name, "calibrate-single-tank.toml", "{name}: no_false_alarm");
        }
        n += 1;
    }
    assert!(n >= 14, "{n} scenarios in {}", dir.display());
}
