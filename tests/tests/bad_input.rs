//! Bad input to `bench run`: exit code 2 with a message naming the file (and line, key) at
//! fault, and no recording left behind; a missing CAN interface is a runtime failure naming it.

use std::time::Duration;

use tankbench_tests::{Output, TempDir, bench_run, write_scenario, ws_path};

const T: Duration = Duration::from_secs(60);

const GOOD: &str =
    "name = \"x\"\nduration_s = 10\nseed = 1\n\n[controller]\nkind = \"pi\"\nsetpoint_cm = 30\n";

fn assert_input_error(o: &Output, what: &str, must_mention: &[&str]) {
    assert_eq!(
        o.code(),
        Some(2),
        "{what}: exit code {:?}, want 2 (bad input)\nstderr:\n{}",
        o.code(),
        o.stderr
    );
    for m in must_mention {
        assert!(
            o.stderr.contains(m),
            "{what}: stderr does not mention {m:?}:\n{}",
            o.stderr
        );
    }
}

#[test]
fn unknown_scenario_key_exits_2_naming_file_line_and_key_and_writes_no_recording() {
    let tmp = TempDir::new("unknown-key");
    let sc = write_scenario(
        &tmp,
        "unknown.toml",
        &GOOD.replace("seed = 1\n", "seed = 1\nleak_size_cm2 = 3\n"),
    );
    let out = tmp.join("out");
    let o = bench_run(&sc, &out, &[], T);
    assert_input_error(
        &o,
        "unknown key",
        &[&sc.display().to_string(), "line 4", "leak_size_cm2"],
    );
    assert!(
        !out.join("session.mcap").exists(),
        "a bad scenario left {}",
        out.join("session.mcap").display()
    );
}

#[test]
fn unknown_key_in_a_nested_table_names_its_line() {
    let tmp = TempDir::new("unknown-nested");
    let sc = write_scenario(
        &tmp,
        "nested.toml",
        &format!("{GOOD}\n[[fault]]\nkind = \"leak\"\nat_s = 5\narea_cm2 = 0.01\nsize = 2\n"),
    );
    let o = bench_run(&sc, &tmp.join("out"), &[], T);
    assert_input_error(&o, "unknown fault key", &["nested.toml", "line 13", "size"]);
    assert!(!tmp.join("out/session.mcap").exists());
}

#[test]
fn malformed_toml_exits_2_naming_the_file() {
    let tmp = TempDir::new("malformed");
    let sc = write_scenario(&tmp, "bad.toml", "name = \"x\nduration_s = 10\n");
    let o = bench_run(&sc, &tmp.join("out"), &[], T);
    assert_input_error(&o, "malformed TOML", &["bad.toml", "line 1"]);
    assert!(!tmp.join("out/session.mcap").exists());
}

#[test]
fn missing_scenario_file_is_bad_input_exit_2() {
    let tmp = TempDir::new("missing");
    let sc = tmp.join("no-such-scenario.toml");
    let o = bench_run(&sc, &tmp.join("out"), &[], T);
    assert_input_error(&o, "missing scenario", &["no-such-scenario.toml"]);
}

#[test]
fn bad_calibration_file_exits_2_naming_it() {
    let tmp = TempDir::new("bad-cal");
    let scenario = ws_path("scenarios/pi.toml");
    let garbled = write_scenario(&tmp, "garbled.toml", "rig = [\n");
    let o = bench_run(
        &scenario,
        &tmp.join("o1"),
        &["--calibration", &garbled.display().to_string()],
        T,
    );
    assert_input_error(&o, "garbled calibration", &["garbled.toml"]);
    let old = write_scenario(&tmp, "old.toml", "source = \"x\"\n");
    let o = bench_run(
        &scenario,
        &tmp.join("o0"),
        &["--calibration", &old.display().to_string()],
        T,
    );
    assert_input_error(&o, "calibration of an old format", &["old.toml", "format"]);
    let unknown = write_scenario(&tmp, "unknown.toml", "format = 2\nflux_capacitor = 1\n");
    let o = bench_run(
        &scenario,
        &tmp.join("o2"),
        &["--calibration", &unknown.display().to_string()],
        T,
    );
    assert_input_error(
        &o,
        "calibration with an unknown key",
        &["unknown.toml", "flux_capacitor"],
    );
    let missing = tmp.join("none.toml");
    let o = bench_run(
        &scenario,
        &tmp.join("o3"),
        &["--calibration", &missing.display().to_string()],
        T,
    );
    assert_input_error(&o, "missing calibration", &["none.toml"]);
    for d in ["o0", "o1", "o2", "o3"] {
        assert!(
            !tmp.join(d).join("session.mcap").exists(),
            "{d} got a recording"
        );
    }
}

#[test]
fn absent_can_interface_fails_naming_it_and_the_os_error() {
    let tmp = TempDir::new("no-iface");
    let o = bench_run(
        &ws_path("scenarios/pi.toml"),
        &tmp.join("out"),
        &["--iface", "tbnope0", "--speed", "5"],
        T,
    );
    assert!(
        !o.status.success(),
        "bench run --iface tbnope0 succeeded?\n{}",
        o.stdout
    );
    assert_ne!(
        o.code(),
        Some(2),
        "an absent interface is not bad input: {}",
        o.stderr
    );
    assert!(
        o.stderr.contains("tbnope0"),
        "stderr does not name the interface:\n{}",
        o.stderr
    );
    assert!(
        o.stderr.contains("os error"),
        "stderr lacks the OS error:\n{}",
        o.stderr
    );
    assert!(!tmp.join("out/session.mcap").exists());
}
