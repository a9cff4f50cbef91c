//! `bench dbc check|dump|decode`, the real binary: exit codes 0 and 2, and decoded output that
//! matches cantools 45.1.0 value by value (the reference decodes of
//! `dbc/tests/fixtures/vectors/features.json`, made by `gen_vectors.py`, for the frames of
//! `dbc/tests/fixtures/logs/features.log`), and an MCAP recording decoded like its raw frames.

use std::time::Duration;

use serde_json::Value as Json;
use tankbench_dbc::generic::{Database, JsonStyle};
use tankbench_tests::{
    Output, TempDir, bench_run, command, raw_frames, read_mcap, run_timeout, write_scenario,
    ws_path,
};

const T: Duration = Duration::from_secs(120);

fn bench_dbc(args: &[&str]) -> Output {
    let mut c = command("bench");
    c.arg("dbc").args(args);
    run_timeout(&mut c, T)
}

fn fixture(name: &str) -> String {
    ws_path("dbc/tests/fixtures")
        .join(name)
        .display()
        .to_string()
}

#[test]
fn check_exits_0_on_loadable_files_and_2_naming_file_and_line_otherwise() {
    for ok in [
        "features.dbc",
        "tesla_model3_party.dbc",
        "_hyundai_canfd_common.dbc",
    ] {
        let o = bench_dbc(&["check", &fixture(ok)]);
        o.assert_success(ok);
        assert!(o.stdout.contains(": loads"), "{ok}: {}", o.stdout);
    }
    let o = bench_dbc(&["check", &fixture("_hyundai_canfd_common.dbc")]);
    assert!(o.stdout.contains("36 CAN FD"), "{}", o.stdout);
    let o = bench_dbc(&["check", &fixture("chrysler_cusw.dbc")]);
    assert_eq!(o.code(), Some(2), "{}", o.stderr);
    assert!(
        o.stderr.contains("chrysler_cusw.dbc:182: message BSM_LEFT"),
        "{}",
        o.stderr
    );
    // Strict by default, as cantools: vw_pq.dbc has overlapping signals.
    let o = bench_dbc(&["check", &fixture("vw_pq.dbc")]);
    assert_eq!(o.code(), Some(2), "{}", o.stderr);
    assert!(
        o.stderr.contains("vw_pq.dbc:158") && o.stderr.contains("overlap"),
        "{}",
        o.stderr
    );
    let o = bench_dbc(&["check", "--no-strict", &fixture("vw_pq.dbc")]);
    o.assert_success("vw_pq --no-strict");
    assert!(
        o.stdout.contains("skipped messages:") && o.stdout.contains("Lenkhilfe_1"),
        "{}",
        o.stdout
    );
    let tmp = TempDir::new("dbc-syntax");
    let bad = tmp.join("bad.dbc");
    std::fs::write(&bad, "VERSION \"\"\nNS_ :\nBS_:\nBU_: A\nBO_ 1 M 8 A\n")
        .unwrap_or_else(|e| panic!("{e}"));
    let o = bench_dbc(&["check", &bad.display().to_string()]);
    assert_eq!(o.code(), Some(2), "{}", o.stderr);
    assert!(
        o.stderr.contains("bad.dbc:5: DBC parse error"),
        "{}",
        o.stderr
    );
}

#[test]
fn dump_lists_every_message_with_its_id_and_signals() {
    let o = bench_dbc(&["dump", &fixture("toyota_tss2_adas.dbc")]);
    o.assert_success("dump");
    let db = Database::from_file(&ws_path("dbc/tests/fixtures/toyota_tss2_adas.dbc"))
        .unwrap_or_else(|e| panic!("{e}"));
    for m in db.messages() {
        assert!(
            o.stdout.contains(&format!(
                "  Name:       {}\n  Id:         0x{:x}",
                m.name, m.id
            )),
            "{}",
            m.name
        );
        for s in &m.signals {
            let line = format!(
                "    {} : {}|{}@{}{}",
                s.name,
                s.start_bit,
                s.size,
                if s.little_endian { 1 } else { 0 },
                if s.signed { '-' } else { '+' }
            );
            assert!(o.stdout.contains(&line), "{line}");
        }
    }
}

fn close(got: &Json, want: &Json, factor: f64) -> bool {
    match (got, want) {
        (Json::Null, Json::String(_)) => true, // non-finite: null in JSON
        _ if want.is_i64() || want.is_u64() => got == want,
        _ => {
            let (g, w) = (
                got.as_f64().unwrap_or(f64::NAN),
                want.as_f64().unwrap_or(f64::NAN),
            );
            g == w || (g - w).abs() <= 1e-9 * g.abs().max(w.abs()) + 1e-9 * factor.abs()
        }
    }
}

#[test]
fn decode_of_a_candump_log_matches_cantools_frame_by_frame() {
    let o = bench_dbc(&[
        "decode",
        &fixture("features.dbc"),
        &fixture("logs/features.log"),
    ]);
    o.assert_success("decode");
    let vectors: Json = serde_json::from_str(
        &std::fs::read_to_string(ws_path("dbc/tests/fixtures/vectors/features.json"))
            .unwrap_or_else(|e| panic!("{e}")),
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let db = Database::from_file(&ws_path("dbc/tests/fixtures/features.dbc"))
        .unwrap_or_else(|e| panic!("{e}"));
    let lines: Vec<Json> = o
        .stdout
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect();
    let mut k = 0;
    let mut values = 0;
    for m in vectors["messages"].as_array().unwrap_or(&Vec::new()) {
        let name = m["name"].as_str().unwrap_or("");
        let def = db.message_by_name(name).unwrap_or_else(|| panic!("{name}"));
        for f in m["frames"].as_array().unwrap_or(&Vec::new()) {
            let line = &lines[k];
            k += 1;
            assert_eq!(line["message"], name, "line {k}: {line}");
            let signals = line["signals"]
                .as_object()
                .unwrap_or_else(|| panic!("{line}"));
            let want = f["signals"].as_object().unwrap_or_else(|| panic!("{f}"));
            let labels = f.get("labels").and_then(Json::as_object);
            let mut got_names: Vec<&String> =
                signals.keys().filter(|n| !n.ends_with("_label")).collect();
            let mut want_names: Vec<&String> = want.keys().collect();
            got_names.sort();
            want_names.sort();
            assert_eq!(got_names, want_names, "line {k}: {line}");
            for (n, w) in want {
                let factor = def.signal(n).map_or(1.0, |s| s.factor);
                assert!(
                    close(&signals[n], w, factor),
                    "line {k} {name}.{n}: {} vs cantools {w}",
                    signals[n]
                );
                let label = labels.and_then(|l| l.get(n));
                assert_eq!(
                    signals.get(&format!("{n}_label")),
                    label,
                    "line {k} {name}.{n} label"
                );
                values += 1;
            }
        }
    }
    assert!(values >= 250, "compared only {values} values");
    // The two frames after the vectors: an unknown ID, and a known one of the wrong length.
    assert_eq!(lines.len(), k + 2);
    assert!(
        lines[k]["error"]
            .as_str()
            .is_some_and(|e| e.contains("no such message")),
        "{}",
        lines[k]
    );
    assert!(
        lines[k + 1]["error"]
            .as_str()
            .is_some_and(|e| e.contains("DLC 2")),
        "{}",
        lines[k + 1]
    );
    let o = bench_dbc(&[
        "decode",
        "--skip-unknown",
        &fixture("features.dbc"),
        &fixture("logs/features.log"),
    ]);
    o.assert_success("decode --skip-unknown");
    assert_eq!(o.stdout.lines().count(), k + 1);
    let o = bench_dbc(&[
        "decode",
        "--csv",
        &fixture("features.dbc"),
        &fixture("logs/features.log"),
    ]);
    o.assert_success("decode --csv");
    assert_eq!(
        o.stdout.lines().count(),
        1 + k + 2,
        "header and one row per frame"
    );
    assert!(
        o.stdout
            .starts_with("t,interface,id,extended,message,FloatLE.F32,"),
        "{}",
        &o.stdout[..200]
    );
}

#[test]
fn decode_of_an_mcap_recording_decodes_its_raw_frames_and_bad_logs_exit_2() {
    let tmp = TempDir::new("dbc-decode-mcap");
    let sc = write_scenario(
        &tmp,
        "short.toml",
        "name = \"short\"\nduration_s = 5\nseed = 1\n\n[controller]\nkind = \"pi\"\nsetpoint_cm = 30\n",
    );
    bench_run(&sc, &tmp.join("out"), &[], T).assert_success("bench run");
    let mcap = tmp.join("out/session.mcap");
    let o = bench_dbc(&["decode", "dbc/tank.dbc", &mcap.display().to_string()]);
    o.assert_success("decode mcap");
    let file = read_mcap(&mcap).unwrap_or_else(|e| panic!("{e:#}"));
    let frames = raw_frames(&file.messages);
    let lines: Vec<Json> = o
        .stdout
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect();
    assert_eq!(lines.len(), frames.len());
    let db = Database::bundled();
    for ((t_ns, frame), line) in frames.iter().zip(&lines) {
        let mut want = Vec::new();
        let m = db
            .write_json(frame, &mut want, JsonStyle::Labels)
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(line["message"], m.name.as_str());
        let want: Json = serde_json::from_slice(&want).unwrap_or_default();
        assert_eq!(line["signals"], want);
        let t = line["t"].as_f64().unwrap_or(f64::NAN);
        assert!((t - *t_ns as f64 / 1e9).abs() < 1e-6, "{t} vs {t_ns}");
    }
    assert!(
        lines
            .iter()
            .any(|l| l["signals"]["DiagState_label"].is_string())
    );
    // A truncated recording: the frames before the cut, then exit 2 naming the file.
    let bytes = std::fs::read(&mcap).unwrap_or_default();
    let cut = tmp.join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap_or_else(|e| panic!("{e}"));
    let o = bench_dbc(&["decode", "dbc/tank.dbc", &cut.display().to_string()]);
    assert_eq!(o.code(), Some(2), "{}", o.stderr);
    assert!(
        o.stderr.contains("cut.mcap") && o.stderr.contains("truncated"),
        "{}",
        o.stderr
    );
    // A malformed candump line names file and line.
    let log = tmp.join("bad.log");
    std::fs::write(&log, "(1.0) can0 100#0102030405060708\n(2.0) can0 10#01\n")
        .unwrap_or_else(|e| panic!("{e}"));
    let o = bench_dbc(&["decode", "dbc/tank.dbc", &log.display().to_string()]);
    assert_eq!(o.code(), Some(2), "{}", o.stderr);
    assert!(o.stderr.contains("bad.log:2"), "{}", o.stderr);
}
