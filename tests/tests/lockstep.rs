//! End-to-end tests of `bench run` in lockstep mode (no CAN): control, recording, ground
//! truth, determinism and the summary, checked with independent readers (the `mcap` crate,
//! Python `mcap` and cantools).

use std::collections::BTreeMap;
use std::time::Duration;

use tankbench_dbc::msg::TruthLeak;
use tankbench_tests::{
    McapMessage, TempDir, bench_run, close, decode_signals, frames_total, python, raw_frames,
    read_mcap, read_summary, run_timeout, ws_path,
};

const RUN_TIMEOUT: Duration = Duration::from_secs(120);

#[test]
fn lockstep_each_controller_reaches_and_holds_the_setpoint() {
    let tmp = TempDir::new("controllers");
    let mut failures = Vec::new();
    for (ctrl, max_err_cm) in [("onoff", 2.0), ("p", 0.6), ("pi", 0.6), ("pid", 0.6)] {
        let out = tmp.join(ctrl);
        bench_run(
            &ws_path(&format!("scenarios/{ctrl}.toml")),
            &out,
            &[],
            RUN_TIMEOUT,
        )
        .assert_success(&format!("bench run scenarios/{ctrl}.toml"));
        let s = read_summary(&out);
        let c = &s["control"];
        match c["settled_at_s"].as_f64() {
            Some(t) if t < 300.0 => {}
            other => failures.push(format!("{ctrl}: settled_at_s {other:?}, want < 300 s")),
        }
        let e = c["max_abs_error_cm"].as_f64().unwrap_or(f64::NAN);
        if e.is_nan() || e >= max_err_cm {
            failures.push(format!(
                "{ctrl}: max_abs_error_cm after settling {e}, want < {max_err_cm}"
            ));
        }
        let fa = s["false_alarms"]
            .as_array()
            .map(Vec::len)
            .unwrap_or(usize::MAX);
        if fa != 0 {
            failures.push(format!(
                "{ctrl}: {fa} false alarm(s) in a leak-free run: {}",
                s["false_alarms"]
            ));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// Topic counts of a message list.
fn topic_counts(messages: &[McapMessage]) -> BTreeMap<String, u64> {
    let mut m = BTreeMap::new();
    for msg in messages {
        *m.entry(msg.topic.clone()).or_insert(0) += 1;
    }
    m
}

#[test]
fn session_mcap_holds_exactly_the_frames_that_crossed_the_bus() {
    let tmp = TempDir::new("session");
    let scenario = ws_path("scenarios/pi-leak.toml");
    let out = tmp.join("out");
    bench_run(&scenario, &out, &[], RUN_TIMEOUT).assert_success("bench run pi-leak");
    let s = read_summary(&out);
    let mcap = read_mcap(&out.join("session.mcap")).expect("the mcap crate reads session.mcap");

    // Sent == recorded for every message (the in-memory bus loses nothing).
    let frames = s["frames"].as_object().expect("summary.frames");
    assert!(frames.len() >= 10, "summary.frames has only {frames:?}");
    for (name, c) in frames {
        assert_eq!(c["sent"], c["recorded"], "{name}: sent != recorded: {c}");
        assert!(
            c["recorded"].as_u64().unwrap_or(0) > 0,
            "{name}: nothing recorded"
        );
    }

    // /can/raw holds every recorded frame; each decoded channel holds its message's frames.
    let counts = topic_counts(&mcap.messages);
    assert_eq!(
        counts.get("/can/raw").copied().unwrap_or(0),
        frames_total(&s, "recorded"),
        "/can/raw count vs the summary's recorded total"
    );
    for (name, c) in frames {
        assert_eq!(
            counts.get(&format!("/can/{name}")).copied().unwrap_or(0),
            c["recorded"].as_u64().unwrap_or(0),
            "/can/{name} count vs summary.frames.{name}.recorded"
        );
    }

    // The Statistics record agrees with what is in the file.
    assert_eq!(mcap.stats_per_topic, counts, "statistics per topic");
    assert_eq!(mcap.stats_message_count, mcap.messages.len() as u64);

    // Timestamps never go back; log time == publish time.
    for w in mcap.messages.windows(2) {
        assert!(
            w[0].log_time <= w[1].log_time,
            "log time goes back: {} then {} ({} then {})",
            w[0].log_time,
            w[1].log_time,
            w[0].topic,
            w[1].topic
        );
    }
    assert!(mcap.messages.iter().all(|m| m.log_time == m.publish_time));

    // Each decoded message follows its raw frame and carries the values tankbench_dbc decodes
    // from it (every 5th message is checked in full: debug builds parse JSON slowly).
    let mut last_raw: Option<&McapMessage> = None;
    let mut checked = 0u64;
    for (i, m) in mcap.messages.iter().enumerate() {
        if m.topic == "/can/raw" {
            last_raw = Some(m);
            continue;
        }
        let raw = last_raw
            .take()
            .unwrap_or_else(|| panic!("{} at {} ns follows no raw frame", m.topic, m.log_time));
        assert_eq!(raw.log_time, m.log_time, "{} vs its raw frame", m.topic);
        if i % 5 != 0 && checked > 0 {
            continue;
        }
        let frame = tankbench_tests::raw_json_to_frame(&raw.data).expect("raw json");
        let ours = decode_signals(&frame)
            .unwrap_or_else(|| panic!("{}: its raw frame {frame:?} does not decode", m.topic));
        let v: serde_json::Value = serde_json::from_slice(&m.data).expect("decoded json");
        let obj = v.as_object().expect("decoded message is a JSON object");
        // Value-table labels ride beside their numbers (`LevelStatus_label`): the numbers are
        // the signals.
        assert_eq!(
            obj.keys().filter(|k| !k.ends_with("_label")).count(),
            ours.len(),
            "{}: signals {obj:?} vs {ours:?}",
            m.topic
        );
        for (sig, val) in &ours {
            let rec = obj
                .get(sig)
                .and_then(|x| x.as_f64())
                .unwrap_or_else(|| panic!("{}: no signal {sig} in {obj:?}", m.topic));
            assert!(
                close(rec, *val),
                "{}.{sig} at {} ns: recorded {rec}, tankbench_dbc decodes {val}",
                m.topic,
                m.log_time
            );
        }
        checked += 1;
    }
    assert!(checked > 10_000, "only {checked} decoded messages checked");

    // The DBC attachment is dbc/tank.dbc; the scenario metadata is the scenario file.
    let dbc = std::fs::read(ws_path("dbc/tank.dbc")).expect("dbc/tank.dbc");
    let att: Vec<_> = mcap
        .attachments
        .iter()
        .filter(|(n, _, _)| n == "tank.dbc")
        .collect();
    assert_eq!(
        att.len(),
        1,
        "attachments: {:?}",
        mcap.attachments.iter().map(|a| &a.0).collect::<Vec<_>>()
    );
    assert_eq!(att[0].1, "text/x-dbc");
    assert!(
        att[0].2 == dbc,
        "the tank.dbc attachment differs from dbc/tank.dbc"
    );
    let meta = mcap
        .metadata
        .iter()
        .find(|(n, _)| n == "scenario")
        .map(|(_, m)| m)
        .expect("metadata record `scenario`");
    let text = std::fs::read_to_string(&scenario).expect("scenario file");
    assert_eq!(meta.get("toml"), Some(&text), "metadata scenario.toml");
    assert_eq!(meta.get("name").map(String::as_str), Some("pi-leak"));
}

#[test]
fn python_tools_open_the_recording() {
    let tmp = TempDir::new("python");
    let out = tmp.join("out");
    bench_run(&ws_path("scenarios/pid.toml"), &out, &[], RUN_TIMEOUT)
        .assert_success("bench run pid");
    let mcap_path = out.join("session.mcap");
    let mut c = python().command();
    c.arg(ws_path("tests/py/check_recording.py"))
        .arg("full")
        .arg(&mcap_path)
        .arg(ws_path("dbc/tank.dbc"));
    let o = run_timeout(&mut c, Duration::from_secs(300));
    o.assert_success("tests/py/check_recording.py full");
    let py: serde_json::Value = serde_json::from_str(o.stdout.trim()).expect("script prints JSON");
    let s = read_summary(&out);
    let recorded = frames_total(&s, "recorded");
    assert_eq!(py["raw"].as_u64(), Some(recorded), "python /can/raw count");
    // Every frame of this run is a tank.dbc message: cantools checked all of them.
    assert_eq!(
        py["decoded_checked"].as_u64(),
        Some(recorded),
        "cantools-checked frames"
    );
    assert_eq!(py["attachments"], serde_json::json!(["tank.dbc"]));
    assert!(
        py["metadata"]
            .as_array()
            .is_some_and(|m| m.iter().any(|x| x == "scenario")),
        "metadata {}",
        py["metadata"]
    );
}

#[test]
fn leak_scenario_records_the_leak_in_the_ground_truth() {
    let tmp = TempDir::new("leak");
    let out = tmp.join("out");
    bench_run(&ws_path("scenarios/pi-leak.toml"), &out, &[], RUN_TIMEOUT)
        .assert_success("bench run pi-leak");
    let mcap = read_mcap(&out.join("session.mcap")).expect("read session.mcap");
    let mut before = 0;
    let mut after = 0;
    for (t_ns, f) in raw_frames(&mcap.messages) {
        if f.id != TruthLeak::ID {
            continue;
        }
        let tl = TruthLeak::decode(&f).expect("TruthLeak decodes");
        // Simulated seconds: the recording's times are on the scenario's UTC time base.
        let t_s = (t_ns - tankbench_rig::timebase::DEFAULT_START_UTC_NS) as f64 * 1e-9;
        if t_s < 900.0 {
            assert_eq!(
                tl.true_leak_area_cm2, 0.0,
                "TruthLeak area at {t_s} s (before the leak)"
            );
            assert_eq!(tl.true_fault_active, 0, "TruthLeak active at {t_s} s");
            before += 1;
        } else if t_s > 900.5 {
            assert!(
                (tl.true_leak_area_cm2 - 0.01).abs() < 1e-5,
                "TruthLeak area at {t_s} s: {} cm2, want 0.01",
                tl.true_leak_area_cm2
            );
            assert_eq!(tl.true_fault_active, 1, "TruthLeak active at {t_s} s");
            assert!(tl.true_leak_flow_cm3s > 0.0, "leak flow at {t_s} s");
            after += 1;
        }
    }
    assert!(
        before >= 890 && after >= 890,
        "TruthLeak frames: {before} before, {after} after"
    );

    let s = read_summary(&out);
    let faults = s["faults"].as_array().expect("summary.faults");
    assert!(
        faults
            .iter()
            .any(|f| f["kind"] == "leak" && f["onset_s"].as_f64() == Some(900.0)),
        "summary.faults {faults:?} lacks the leak at 900 s"
    );
    let det = s["detections"].as_array().expect("summary.detections");
    assert!(
        det.iter()
            .any(|d| d["delay_s"].as_f64().is_some_and(|x| x > 0.0)),
        "no detection with a positive delay: {det:?}"
    );
}

#[test]
fn same_scenario_gives_a_byte_identical_recording() {
    let tmp = TempDir::new("determinism");
    let scenario = ws_path("scenarios/pi-leak.toml");
    let (a, b) = (tmp.join("a"), tmp.join("b"));
    bench_run(&scenario, &a, &[], RUN_TIMEOUT).assert_success("first run");
    bench_run(&scenario, &b, &[], RUN_TIMEOUT).assert_success("second run");
    let ma = std::fs::read(a.join("session.mcap")).expect("a/session.mcap");
    let mb = std::fs::read(b.join("session.mcap")).expect("b/session.mcap");
    assert!(
        ma.len() > 1_000_000,
        "suspiciously small recording: {} bytes",
        ma.len()
    );
    if ma != mb {
        let first = ma.iter().zip(&mb).position(|(x, y)| x != y);
        panic!(
            "recordings differ: {} vs {} bytes, first difference at byte {first:?}",
            ma.len(),
            mb.len()
        );
    }
    assert_eq!(read_summary(&a), read_summary(&b), "summary.json differs");
}

#[test]
fn summary_json_has_the_required_top_level_keys() {
    let tmp = TempDir::new("summary");
    let out = tmp.join("out");
    let sc = tankbench_tests::write_scenario(
        &tmp,
        "short.toml",
        "name = \"short\"\nduration_s = 120\nseed = 3\n\n[controller]\nkind = \"p\"\nsetpoint_cm = 25\n",
    );
    bench_run(&sc, &out, &[], RUN_TIMEOUT).assert_success("bench run short");
    let s = read_summary(&out);
    for key in [
        "scenario",
        "duration_s",
        "frames",
        "faults",
        "detections",
        "false_alarms",
        "estimate",
        "control",
    ] {
        assert!(s.get(key).is_some(), "summary.json lacks `{key}`: {s}");
    }
    assert_eq!(s["scenario"], "short");
    assert_eq!(s["duration_s"].as_f64(), Some(120.0));
    assert!(s["frames"].is_object() && s["estimate"].is_object() && s["control"].is_object());
    assert!(s["faults"].as_array().is_some_and(Vec::is_empty));
    assert!(s["detections"].is_array() && s["false_alarms"].is_array());
    assert_eq!(s["control"]["setpoint_cm"].as_f64(), Some(25.0));
    // 120 s at 100 ms: 1201 PlantLevels frames (t = 0 included).
    assert_eq!(s["frames"]["PlantLevels"]["recorded"].as_u64(), Some(1201));
}
