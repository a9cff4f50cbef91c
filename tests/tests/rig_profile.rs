//! A rig with its own bus, end to end in lockstep: rigs/lab-rig (29-bit IDs, Motorola signals,
//! levels in mm, flow in l/min, no level sensor on tank 2, sensors every 50 ms, DiagStatus every
//! 200 ms). Both nodes speak the rig's bus; the recording decodes the rig's own messages,
//! carries the profile and both DBCs, replays exactly without being told the rig, and cantools
//! decodes its frames with the rig's DBC like tankbench does.

use std::time::Duration;

use tankbench_tests::{
    TempDir, bench_run, command, python, raw_frames, read_mcap, read_summary, run_timeout, ws_path,
};

const T: Duration = Duration::from_secs(600);

#[test]
fn a_rig_with_its_own_dbc_runs_lockstep_on_its_own_bus_and_records_its_own_signals() {
    let tmp = TempDir::new("lab-rig");
    let out = tmp.join("out");
    bench_run(&ws_path("rigs/lab-rig/pi-leak.toml"), &out, &[], T)
        .assert_success("bench run lab-rig");
    let s = read_summary(&out);
    assert_eq!(s["rig"], "lab-rig");
    assert_eq!(s["diagnosis_observed"], true);
    // Only the rig's messages and the tank.dbc messages the profile lets on are on the bus.
    let frames = s["frames"].as_object().expect("frames");
    for name in [
        "TankLevels",
        "PumpFlow",
        "PumpDrive",
        "DiagStatus",
        "DiagEstimate",
        "DiagTrust",
    ] {
        assert!(frames.contains_key(name), "{name} missing from {frames:?}");
    }
    for absent in [
        "PlantLevels",
        "PlantInflow",
        "PumpCmd",
        "DiagCounters",
        "DiagHeartbeat",
    ] {
        assert!(
            !frames.contains_key(absent),
            "{absent} on the lab rig's bus"
        );
    }
    // 50 ms sensors, 200 ms status over 1800 s.
    assert_eq!(frames["TankLevels"]["sent"], 36_001);
    assert_eq!(frames["DiagStatus"]["sent"], 9_001);
    assert_eq!(s["control"]["setpoint_reached"], true);
    assert!(
        s["detections"]
            .as_array()
            .is_some_and(|d| d.iter().any(|d| d["stage"] == "leak_detected")),
        "the leak at 900 s is detected: {}",
        s["detections"]
    );
    assert!(
        s["false_alarms"].as_array().is_some_and(|f| f.is_empty()),
        "{}",
        s["false_alarms"]
    );

    let mcap = read_mcap(&out.join("session.mcap")).expect("read the recording");
    let names: Vec<&str> = mcap.attachments.iter().map(|a| a.0.as_str()).collect();
    assert_eq!(names, ["lab-rig.dbc", "tank.dbc"]);
    assert!(
        mcap.stats_per_topic.contains_key("/can/TankLevels"),
        "{:?}",
        mcap.stats_per_topic
    );
    let levels = mcap
        .messages
        .iter()
        .find(|m| m.topic == "/can/TankLevels")
        .expect("a decoded TankLevels message");
    let v: serde_json::Value = serde_json::from_slice(&levels.data).expect("JSON");
    assert!(
        v["Level1_mm"].is_number() && v["LevelCounter"].is_number(),
        "{v}"
    );
    let ext = raw_frames(&mcap.messages)
        .into_iter()
        .filter(|(_, f)| f.extended)
        .count();
    assert!(ext > 70_000, "{ext} extended frames on /can/raw");

    // Replay without --rig or --scenario: the recording carries both, and is exact.
    let o = run_timeout(
        command("bench").arg("replay").arg(out.join("session.mcap")),
        T,
    );
    o.assert_success("bench replay of the lab-rig session");
    assert!(o.stdout.contains("exact match"), "{}", o.stdout);
    assert!(o.stdout.contains("PumpDrive"), "{}", o.stdout);

    // cantools decodes the rig's frames with the rig's DBC as tankbench does.
    let mut c = python().command();
    c.arg(ws_path("tests/py/check_recording.py"))
        .arg("full")
        .arg(out.join("session.mcap"))
        .arg(ws_path("rigs/lab-rig/lab-rig.dbc"))
        .arg(ws_path("dbc/tank.dbc"));
    let o = run_timeout(&mut c, T);
    o.assert_success("check_recording.py full with the rig's DBC");
    let py: serde_json::Value = serde_json::from_str(o.stdout.trim()).expect("JSON");
    assert!(
        py["decoded_checked"].as_u64().is_some_and(|n| n > 100_000),
        "{py}"
    );
}

#[test]
fn a_rig_session_exports_epoch_dated_candump_with_extended_ids() {
    let tmp = TempDir::new("lab-rig-export");
    let out = tmp.join("out");
    let sc = tmp.join("short.toml");
    std::fs::write(
        &sc,
        std::fs::read_to_string(ws_path("rigs/lab-rig/pi-leak.toml"))
            .expect("scenario")
            .replace("duration_s = 1800", "duration_s = 30")
            .replace("at_s = 900", "at_s = 20")
            .replace(
                "rig = \"lab-rig.toml\"",
                &format!("rig = {:?}", ws_path("rigs/lab-rig/lab-rig.toml")),
            )
            .replace(
                "calibration = \"lab-rig.cal.toml\"",
                &format!(
                    "calibration = {:?}",
                    ws_path("rigs/lab-rig/lab-rig.cal.toml")
                ),
            ),
    )
    .expect("write");
    bench_run(&sc, &out, &[], T).assert_success("bench run short lab-rig");
    let log = tmp.join("s.log");
    let o = run_timeout(
        command("bench")
            .arg("export")
            .arg(out.join("session.mcap"))
            .arg("--candump")
            .arg("--out")
            .arg(&log),
        T,
    );
    o.assert_success("bench export --candump");
    let text = std::fs::read_to_string(&log).expect("log");
    let first = text.lines().next().expect("a line");
    // 2026-01-01T00:00:00Z, the scenario's default time base; a 29-bit ID in 8 hex digits.
    assert!(first.starts_with("(1767225600."), "{first}");
    assert!(
        text.contains(" lockstep 18FF0110#"),
        "{}",
        &text[..200.min(text.len())]
    );
}
