//! The diagnosis off the rig it was tuned on, end to end (lockstep, the same nodes and frames
//! as `bench run`): calibration refusals (a leak or a flow-sensor offset inside the
//! calibration data whatever the scenario says, a run without pump excitation, another
//! sample spacing than declared), the rig check (another period, another rig, more noise),
//! two faults at once, and a small random-rig campaign calibrated as a user would.

use diag_node::diagnosis::Calibration;
use tankbench::calibrate::{RigDeclaration, SampleSource, calibrate_setup, identify};
use tankbench::score::Summary;
use tankbench::session::{SessionOptions, run_session, run_session_with};
use tankbench_dbc::TimedFrame;
use tankbench_rig::{RigProfile, Scenario, Setup, SourceFile};

fn parse(toml: &str) -> (Scenario, SourceFile, RigProfile) {
    let src = SourceFile {
        path: "<test>".into(),
        text: toml.to_string(),
    };
    let (s, rig) = Scenario::from_source(&src, None).expect("valid scenario");
    (s, src, rig)
}

fn setup(toml: &str, cal: Calibration) -> Setup {
    let (s, _, rig) = parse(toml);
    Setup::from_parts(s, rig, cal).expect("setup")
}

fn run(toml: &str, cal: Calibration) -> Summary {
    run_session(&setup(toml, cal), &SessionOptions::default())
        .expect("run")
        .summary
}

/// The frames of a run, as a recording of it would hold them.
fn frames(toml: &str) -> Vec<TimedFrame> {
    let mut out = Vec::new();
    run_session_with(
        &setup(toml, Calibration::bundled()),
        &SessionOptions::default(),
        &mut |t_ns, frame| {
            out.push(TimedFrame {
                t_ns,
                frame: *frame,
            })
        },
    )
    .expect("run");
    out
}

/// The default rig's calibration run (on/off, 1800 s) with `extra` appended.
fn calibration_run(extra: &str) -> String {
    format!(
        "name = \"cal\"\nduration_s = 1800\nseed = 77\n[controller]\nkind = \"onoff\"\nsetpoint_cm = 30\n{extra}"
    )
}

fn state_edges<'a>(s: &'a Summary, states: &[&str]) -> Vec<&'a str> {
    s.false_alarms
        .iter()
        .filter(|f| states.contains(&f.stage.as_str()))
        .map(|f| f.stage.as_str())
        .collect()
}

const LEAK_STATES: [&str; 2] = ["leak_detected", "leak_isolated_sized"];

#[test]
fn a_leak_or_a_flow_offset_in_the_calibration_data_is_refused_whatever_the_metadata_say() {
    // The rig is declared leak-free (the scenario without its fault); the data hold a 3 % leak
    // (1.3 cm^3/s), then a +1.5 cm^3/s flow-sensor offset.
    let declared = RigDeclaration::from_scenario(&parse(&calibration_run("")).0);
    let roles = RigProfile::bundled().resolved;
    for (fault, what) in [
        ("kind = \"leak\"\nat_s = 300\narea_cm2 = 0.0055", "leak"),
        (
            "kind = \"flow_bias\"\nat_s = 300\nbias_cm3s = 1.5",
            "flow offset",
        ),
    ] {
        let f = frames(&calibration_run(&format!("[[fault]]\n{fault}\n")));
        let e = identify(&SampleSource::Frames(&f, &roles), "cal.mcap", &declared)
            .err()
            .unwrap_or_else(|| panic!("a calibration run with a {what} was accepted"));
        let msg = format!("{e:#}");
        assert!(
            msg.contains("calibration refused") && msg.contains("tank 1 loses"),
            "{what}: {msg}"
        );
        assert!(
            e.chain().any(|c| c.is::<tankbench::session::InputError>()),
            "a refusal is bad input (exit 2)"
        );
    }
    // The same run without the fault is accepted, and says what it ruled out.
    let f = frames(&calibration_run(""));
    let ok = identify(&SampleSource::Frames(&f, &roles), "cal.mcap", &declared).expect("leak-free");
    assert!(
        ok.calibration
            .verdict
            .notes
            .iter()
            .any(|n| n.contains("no leak in the data")),
        "{:?}",
        ok.calibration.verdict.notes
    );
}

#[test]
fn a_run_that_does_not_excite_the_pump_or_has_another_spacing_is_refused_with_what_to_do() {
    // A PI loop at a steady setpoint: the pump barely moves.
    let (pi, src, rig) = parse(
        "name = \"pi\"\nduration_s = 1800\nseed = 5\n[controller]\nkind = \"pi\"\nsetpoint_cm = 30\n",
    );
    let pi = Setup::control_only(pi, src, rig).expect("setup");
    let e = calibrate_setup(&pi, "pi.toml")
        .err()
        .expect("a PI run is refused");
    let msg = format!("{e:#}");
    assert!(
        msg.contains("not excited") && msg.contains("onoff"),
        "{msg}"
    );
    // A recording whose samples are 100 ms apart declared at 50 ms.
    let f = frames(&calibration_run(""));
    let mut declared = RigDeclaration::from_scenario(&parse(&calibration_run("")).0);
    declared.period_s = 0.05;
    let roles = RigProfile::bundled().resolved;
    let msg = format!(
        "{:#}",
        identify(&SampleSource::Frames(&f, &roles), "x.mcap", &declared)
            .err()
            .expect("refused")
    );
    assert!(
        msg.contains("100.0 ms apart") && msg.contains("50.0 ms"),
        "{msg}"
    );
}

#[test]
fn a_calibration_of_another_period_is_refused_before_the_run_naming_both_periods() {
    // The rig samples at 50 ms; the bundled calibration was identified at 100 ms.
    let (s, _, rig) = parse(
        "name = \"p50\"\nduration_s = 600\nseed = 3\n[sensors]\nperiod_ms = 50\n[controller]\nkind = \"pi\"\nsetpoint_cm = 30\n[[fault]]\nkind = \"leak\"\nat_s = 400\narea_cm2 = 0.02\n",
    );
    let e = Setup::from_parts(s, rig, Calibration::bundled())
        .expect_err("a calibration of another period is refused");
    let msg = e.to_string();
    assert!(msg.contains("period"), "{msg}");
    assert!(msg.contains("50") && msg.contains("100"), "{msg}");
}

#[test]
fn another_rig_with_the_bundled_calibration_is_a_model_mismatch_not_a_leak_alarm() {
    // Larger tanks and other valves than the bundled calibration knows.
    let s = String::from(
        "name = \"other\"\nduration_s = 1800\nseed = 9\n[plant]\narea1_cm2 = 180\narea2_cm2 = 140\nc_db_cm2 = 0.35\nc_do_cm2 = 0.2\n[controller]\nkind = \"pi\"\nsetpoint_cm = 30\n",
    );
    let sum = run(&s, Calibration::bundled());
    assert!(
        sum.rig_check
            .events
            .iter()
            .any(|e| e.reason == "model_mismatch"),
        "{:?}",
        sum.rig_check
    );
    assert_eq!(sum.estimate.state, "rig_mismatch");
    assert!(
        state_edges(&sum, &LEAK_STATES).is_empty()
            && state_edges(&sum, &["other_fault"]).is_empty(),
        "{:?}",
        sum.false_alarms
    );
}

#[test]
fn three_times_the_calibrated_level_noise_is_flagged_and_raises_no_alarm() {
    for kind in ["onoff", "pi"] {
        let s = format!(
            "name = \"noisy\"\nduration_s = 1800\nseed = 12\n[sensors]\nlevel_noise_cm = 0.15\n[controller]\nkind = \"{kind}\"\nsetpoint_cm = 30\n"
        );
        let sum = run(&s, Calibration::bundled());
        assert!(
            sum.rig_check.reasons.contains(&"level_noise".to_string()),
            "{kind}: {:?}",
            sum.rig_check
        );
        assert!(
            (sum.rig_check.level_noise_ratio - 3.0).abs() < 0.4,
            "{kind}"
        );
        assert!(
            state_edges(&sum, &LEAK_STATES).is_empty()
                && state_edges(&sum, &["other_fault"]).is_empty(),
            "{kind}: {:?}",
            sum.false_alarms
        );
    }
}

/// A two-fault run of the default rig under PI: the first fault at 400 s, the second at 700 s.
fn two_faults(first: &str, second: &str) -> Summary {
    let s = format!(
        "name = \"two\"\nduration_s = 1300\nseed = 41\n[controller]\nkind = \"pi\"\nsetpoint_cm = 30\n[[fault]]\n{first}\nat_s = 400\n[[fault]]\n{second}\nat_s = 700\n"
    );
    run(&s, Calibration::bundled())
}

fn isolated(s: &Summary) -> Vec<&str> {
    s.isolated_faults.iter().map(|f| f.fault.as_str()).collect()
}

fn leak_detected_after(s: &Summary, t: f64) -> bool {
    s.detections
        .iter()
        .any(|d| d.stage == "leak_detected" && d.t_s >= t)
}

// A 10 % leak of the default rig's 42.87 cm^3/s at 30 cm.
const LEAK_10: &str = "kind = \"leak\"\narea_cm2 = 0.0245";

#[test]
fn a_leak_during_a_pump_fault_is_detected_and_both_faults_are_isolated() {
    let s = two_faults("kind = \"pump\"\ngain = 0.85", LEAK_10);
    assert_eq!(
        isolated(&s),
        ["pump", "tank_leak"],
        "{:?}",
        s.isolated_faults
    );
    assert!(leak_detected_after(&s, 700.0), "{:?}", s.detections);
    assert_eq!(s.estimate.state, "leak_isolated_sized");
    assert!(
        (s.estimate.leak_area_cm2 / 0.0245 - 1.0).abs() < 0.1,
        "{:?}",
        s.estimate
    );
    // Each isolated fault carries its delay after its own onset.
    assert!(
        s.isolated_faults
            .iter()
            .all(|f| f.delay_s.is_some_and(|d| d < 120.0))
    );
    // The summary lists both ground-truth faults with their times.
    assert_eq!(s.faults.len(), 2);
    assert_eq!((s.faults[0].onset_s, s.faults[1].onset_s), (400.0, 700.0));
}

#[test]
fn a_pump_fault_after_a_leak_keeps_the_leak_and_adds_the_pump() {
    let s = two_faults(LEAK_10, "kind = \"pump\"\ngain = 0.85");
    assert_eq!(
        isolated(&s),
        ["tank_leak", "pump"],
        "{:?}",
        s.isolated_faults
    );
    assert_eq!(s.estimate.state, "leak_isolated_sized");
    assert_eq!(s.estimate.isolated_fault, "tank_leak");
}

#[test]
fn a_leak_during_a_flow_or_level_sensor_fault_is_detected_and_sized() {
    for (sensor, name) in [
        ("kind = \"flow_bias\"\nbias_cm3s = 2.5", "flow_sensor"),
        ("kind = \"level_bias\"\nbias_cm = -1.0", "level_sensor"),
    ] {
        let s = two_faults(sensor, LEAK_10);
        assert_eq!(
            isolated(&s),
            [name, "tank_leak"],
            "{name}: {:?}",
            s.isolated_faults
        );
        assert!(leak_detected_after(&s, 700.0), "{name}: {:?}", s.detections);
        // The sensor's share is removed from the size.
        let err = (s.estimate.leak_area_cm2 / 0.0245 - 1.0).abs();
        assert!(err < 0.15, "{name}: {:?}", s.estimate);
    }
}

#[test]
fn a_small_random_rig_campaign_calibrates_each_rig_as_a_user_would_and_holds_its_targets() {
    use tankbench::rig_campaign::{
        RIG_TUNING_SEED, RigCampaignOptions, RigPlan, RigRunKind, run_rig_campaign,
    };
    let dir = std::env::temp_dir().join(format!("tankbench-rigs-{}", std::process::id()));
    let report = run_rig_campaign(&RigCampaignOptions {
        out_dir: dir.clone(),
        rigs: 3,
        plan: RigPlan {
            leak_free_hours: 0.25,
            leak_pcts: vec![10.0],
            ramps: false,
            pump_then_leak: true,
        },
        threads: 0,
        campaign_seed: RIG_TUNING_SEED,
        progress: false,
        resume: false,
        interrupt: None,
    })
    .expect("campaign");
    for f in [
        "rig-campaign.md",
        "rig-runs.csv",
        "rigs.csv",
        "rig-runs.jsonl",
        "rig-campaign.html",
    ] {
        assert!(dir.join(f).exists(), "{f}");
    }
    // The HTML report: one row per rig.
    let page = std::fs::read_to_string(dir.join("rig-campaign.html")).expect("rig-campaign.html");
    assert_eq!(page.matches("<tr><td>rig0").count(), 3, "one row per rig");
    assert!(dir.join("rig000/calibration.toml").exists());
    assert!(report.markdown.contains("## Targets"));
    assert_eq!(report.rigs.len(), 3);
    for rig in &report.rigs {
        let i = rig.spec.index;
        let Ok(cal) = &rig.calibration else {
            // A refusal is an answer, with its reason.
            let why = rig.calibration.as_ref().err().unwrap();
            assert!(why.contains("calibration refused"), "rig {i}: {why}");
            continue;
        };
        // Calibrated on its own run: the identified valves are the rig's, within their errors.
        if !rig.spec.single_tank() {
            let z = (cal.rig.c_db_cm2 - rig.spec.plant.c_db_cm2) / cal.uncertainty.c_db_cm2;
            assert!(z.abs() < 4.0, "rig {i}: C_db off by {z} SE");
        }
        for r in &rig.runs {
            assert_eq!(
                r.false_leak_alarms(),
                0,
                "rig {i} {}: {:?}",
                r.name,
                r.summary.false_alarms
            );
            if matches!(r.kind, RigRunKind::LeakFree) {
                continue;
            }
            let d = r
                .leak_detected_delay()
                .unwrap_or_else(|| panic!("rig {i} {}: leak missed", r.name));
            assert!(d <= 90.0, "rig {i} {}: detected after {d} s", r.name);
            let err = r.area_rel_error().unwrap();
            assert!(err < 0.15, "rig {i} {}: area off by {err}", r.name);
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}
