//! The diagnosis end to end, lockstep in process (the same nodes and frames as `bench run`,
//! without the recorder): detection and sizing under each controller, no alarm on leak-free
//! runs over several seeds, and the isolation of each fault kind.

use std::path::Path;

use diag_node::diagnosis::Calibration;
use tankbench::recorded::RecordedOverrides;
use tankbench::score::Summary;
use tankbench::session::{SessionOptions, run_session};
use tankbench_rig::{Overrides, Scenario, Setup, SourceFile};

fn run(toml: &str) -> Summary {
    let src = SourceFile {
        path: "<test>".into(),
        text: toml.to_string(),
    };
    let (s, rig) = Scenario::from_source(&src, None).expect("valid scenario");
    let setup = Setup::from_parts(s, rig, Calibration::bundled()).expect("setup");
    run_session(&setup, &SessionOptions::default())
        .expect("run")
        .summary
}

fn scenario(kind: &str, seed: u64, duration_s: f64, fault: &str) -> String {
    format!(
        "name = \"t\"\nduration_s = {duration_s}\nseed = {seed}\n[controller]\nkind = \"{kind}\"\nsetpoint_cm = 30\n{fault}"
    )
}

fn detected(s: &Summary, stage: &str) -> Option<f64> {
    s.detections
        .iter()
        .find(|d| d.stage == stage)
        .map(|d| d.delay_s)
}

#[test]
fn a_3_percent_and_a_10_percent_leak_are_detected_isolated_and_sized_under_each_controller() {
    // 3 % and 10 % of the nominal inflow (42.87 cm^3/s) at H1 = 30 cm: C_dl = pct Q0 / sqrt(2 g H1).
    for (pct, degree) in [(3.0, "small"), (10.0, "medium")] {
        let area = pct / 100.0 * 42.87 / (2.0f64 * 980.0 * 30.0).sqrt();
        for kind in ["onoff", "p", "pi", "pid"] {
            let fault = format!("[[fault]]\nkind = \"leak\"\nat_s = 400\narea_cm2 = {area}\n");
            let s = run(&scenario(kind, 11, 700.0, &fault));
            assert!(
                s.false_alarms.is_empty(),
                "{kind} {pct} %: false alarms {:?}",
                s.false_alarms
            );
            let delay = detected(&s, "leak_detected")
                .or(detected(&s, "leak_isolated_sized"))
                .unwrap_or_else(|| panic!("{kind} {pct} %: leak not detected: {:?}", s.detections));
            assert!(delay <= 60.0, "{kind} {pct} %: detected after {delay} s");
            assert_eq!(s.estimate.state, "leak_isolated_sized", "{kind} {pct} %");
            assert_eq!(s.estimate.isolated_fault, "tank_leak", "{kind} {pct} %");
            assert_eq!(s.estimate.degree, degree, "{kind} {pct} %");
            let err = (s.estimate.leak_area_cm2 - area).abs() / area;
            assert!(
                err < 0.1,
                "{kind} {pct} %: area {} vs {area}",
                s.estimate.leak_area_cm2
            );
        }
    }
}

#[test]
fn leak_free_runs_raise_no_alarm_over_several_seeds_under_each_controller() {
    for kind in ["onoff", "p", "pi", "pid"] {
        for seed in [21, 22, 23] {
            let s = run(&scenario(kind, seed, 1800.0, ""));
            assert!(
                s.false_alarms.is_empty(),
                "{kind} seed {seed}: {:?}",
                s.false_alarms
            );
            assert_eq!(s.estimate.state, "normal", "{kind} seed {seed}");
        }
    }
}

#[test]
fn each_non_leak_fault_kind_is_isolated_as_itself_not_as_a_leak() {
    let cases = [
        ("kind = \"pump\"\ngain = 0.85", "pump"),
        ("kind = \"level_gain\"\ngain = 1.1", "level_sensor"),
        ("kind = \"level_bias\"\nbias_cm = -1.0", "level_sensor"),
        ("kind = \"flow_bias\"\nbias_cm3s = 2.5", "flow_sensor"),
    ];
    for kind in ["onoff", "pi"] {
        for (fault, expected) in cases {
            let s = run(&scenario(
                kind,
                31,
                800.0,
                &format!("[[fault]]\n{fault}\nat_s = 400\n"),
            ));
            assert_eq!(
                s.estimate.state, "other_fault",
                "{kind} / {fault}: {:?}",
                s.detections
            );
            assert_eq!(s.estimate.isolated_fault, expected, "{kind} / {fault}");
        }
    }
}

#[test]
fn calibration_from_a_scenario_and_from_its_recording_agree_and_recover_the_rig() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let scenario = root.join("scenarios/calibrate-default.toml");
    let dir = std::env::temp_dir().join(format!("tankbench-cal-{}", std::process::id()));
    let setup = Setup::load(&scenario, &Overrides::default()).expect("scenario");
    tankbench::session::run_lockstep_session(&setup, &dir).expect("session");
    let none = RecordedOverrides::default();
    let from_scenario = tankbench::calibrate::calibrate_from_path(&scenario, &none)
        .expect("from scenario")
        .calibration;
    let from_mcap = tankbench::calibrate::calibrate_from_path(&dir.join("session.mcap"), &none)
        .expect("from mcap")
        .calibration;
    let _ = std::fs::remove_dir_all(&dir);
    let mut a = from_scenario.clone();
    a.source = from_mcap.source.clone();
    assert_eq!(a, from_mcap, "the same frames give the same calibration");
    let rig = &from_scenario.rig;
    assert!(
        (rig.c_db_cm2 - 0.25).abs() < 0.0025,
        "C_db {}",
        rig.c_db_cm2
    );
    assert!(
        (rig.c_do_cm2 - 0.25).abs() < 0.0025,
        "C_do {}",
        rig.c_do_cm2
    );
    assert!(
        (rig.pump_gain_cm3s_per_pct - 1.0).abs() < 0.02,
        "pump gain {}",
        rig.pump_gain_cm3s_per_pct
    );
    assert!((from_scenario.noise.level_sigma_cm - 0.05).abs() < 0.005);
    assert!(
        from_scenario
            .aic_table
            .iter()
            .filter(|r| r.selected)
            .count()
            == 1,
        "one selected order of the flow model"
    );
    // Every identified quantity comes with its standard error, and the true rig is inside
    // the intervals.
    let u = &from_scenario.uncertainty;
    assert!(u.c_db_cm2 > 0.0 && (rig.c_db_cm2 - 0.25).abs() < 4.0 * u.c_db_cm2 + 1e-4);
    assert!(u.c_do_cm2 > 0.0 && (rig.c_do_cm2 - 0.25).abs() < 4.0 * u.c_do_cm2 + 1e-4);
    assert!(u.level_sigma_cm > 0.0 && u.flow_sigma_cm3s > 0.0 && u.pump_flow_rel > 0.0);
    assert_eq!(from_scenario.verdict.status, "ok");
    assert_eq!(from_scenario.data.tank_config, "two-tank");
    assert_eq!(from_scenario.data.controller, "onoff");
    assert!((from_scenario.data.period_measured_s - 0.1).abs() < 1e-6);
    // The bundled calibration is this one (written by a release build: equal to rounding).
    let bundled = Calibration::bundled();
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-6 * a.abs().max(b.abs()).max(1e-9);
    assert!(close(bundled.rig.c_db_cm2, rig.c_db_cm2) && close(bundled.rig.c_do_cm2, rig.c_do_cm2));
    assert!(close(
        bundled.rig.pump_gain_cm3s_per_pct,
        rig.pump_gain_cm3s_per_pct
    ));
    let (fb, fs) = (&bundled.flow_model, &from_scenario.flow_model);
    assert_eq!((fb.na, fb.nb, fb.d), (fs.na, fs.nb, fs.d));
    // The least-squares fits are ill-conditioned enough that debug and release builds differ
    // in the 5th digit: compare the coefficients to 1e-3.
    let near = |a: f64, b: f64| (a - b).abs() <= 1e-3 * a.abs().max(b.abs()).max(1e-6);
    assert!(
        fb.a.iter()
            .zip(&fs.a)
            .chain(fb.b.iter().zip(&fs.b))
            .all(|(x, y)| near(*x, *y)),
        "{fb:?} vs {fs:?}"
    );
    assert_eq!(
        bundled.thresholds.kalman_q_scale.round(),
        from_scenario.thresholds.kalman_q_scale.round()
    );
}
