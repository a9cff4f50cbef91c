//! The live view on the host (no CAN): `bench run --live` of a lockstep session, paced, served
//! over the Foxglove WebSocket protocol, watched by a Python client speaking that protocol
//! (tests/py/foxglove_client.py, with the pinned `websockets`). The SocketCAN paths
//! (`bench run --iface --live`, `bench record --live`, the nodes' `--live`) are tested in the
//! vcan guest (tests/tests/vcan.rs).

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::Stdio;
use std::sync::mpsc;
use std::time::Duration;

use tankbench_tests::{TempDir, bench_run, command, python, run_timeout, write_scenario};

/// A leak-free PI run of 120 simulated s: 12 s of wall time at --speed 10.
const SCENARIO: &str = "name = \"live\"\nduration_s = 120\nseed = 3\n\n[controller]\nkind = \"pi\"\nsetpoint_cm = 30\n";

/// (topic, schema name, schema encoding, schema) of every channel of a recording.
fn recorded_channels(path: &Path) -> BTreeMap<String, (String, String, String)> {
    let bytes = std::fs::read(path).expect("read the recording");
    let summary = mcap::Summary::read(&bytes)
        .expect("summary")
        .expect("a summary section");
    summary
        .channels
        .values()
        .map(|c| {
            let s = c.schema.as_ref().expect("every channel has a schema");
            (
                c.topic.clone(),
                (
                    s.name.clone(),
                    s.encoding.clone(),
                    String::from_utf8_lossy(&s.data).into_owned(),
                ),
            )
        })
        .collect()
}

#[test]
fn lockstep_run_served_live_delivers_every_channel_of_its_recording_and_records_the_same_bytes() {
    let tmp = TempDir::new("live-lockstep");
    let sc = write_scenario(&tmp, "live.toml", SCENARIO);
    let out = tmp.join("live");
    let py = python();
    let mut c = command("bench");
    c.arg("run")
        .arg(&sc)
        .arg("--out")
        .arg(&out)
        .args(["--live=127.0.0.1:0", "--speed", "10"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    let mut bench = c.spawn().expect("start bench run --live");
    // The address (port 0: a free one) is the first thing on stderr.
    let stderr = bench.stderr.take().expect("stderr");
    let (tx, rx) = mpsc::channel();
    let reader = std::thread::spawn(move || {
        let mut all = String::new();
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            if let Some(i) = line.find("ws://") {
                let url: String = line[i..]
                    .chars()
                    .take_while(|c| !c.is_whitespace())
                    .collect();
                let _ = tx.send(url);
            }
            all.push_str(&line);
            all.push('\n');
        }
        all
    });
    let url = match rx.recv_timeout(Duration::from_secs(60)) {
        Ok(u) => u,
        Err(_) => {
            let _ = bench.kill();
            let _ = bench.wait();
            panic!(
                "bench run --live printed no ws:// address:\n{}",
                reader.join().unwrap_or_default()
            );
        }
    };
    let expected = [
        "/can/raw",
        "/can/PlantLevels",
        "/can/PlantInflow",
        "/can/PumpCmd",
        "/can/DiagStatus",
        "/can/DiagEstimate",
        "/can/DiagCounters",
        "/can/DiagTrust",
        "/can/PlantHeartbeat",
        "/can/DiagHeartbeat",
        "/can/TruthLeak",
        "/can/TruthState",
    ];
    let mut client = py.command();
    client.arg("tests/py/foxglove_client.py").arg(&url).args([
        "--timeout",
        "60",
        "--min",
        "3",
        "--settle",
        "2",
    ]);
    for t in expected {
        client.args(["--expect-topic", t]);
    }
    let o = run_timeout(&mut client, Duration::from_secs(90));
    let status = bench.wait().expect("bench run ends");
    let bench_err = reader.join().unwrap_or_default();
    assert!(status.success(), "bench run --live: {status}\n{bench_err}");
    o.assert_success("the Foxglove client (every advertised channel delivered messages)");
    let report: serde_json::Value = serde_json::from_str(&o.stdout)
        .unwrap_or_else(|e| panic!("client report: {e}\n{}", o.stdout));
    assert_eq!(report["errors"], serde_json::json!([]), "{report}");
    assert_eq!(report["server"], "tankbench live");
    // The live channels are the recording's: same topics, schema names, encodings, schemas.
    let live: BTreeMap<String, (String, String, String)> = report["channels"]
        .as_object()
        .expect("channels")
        .iter()
        .map(|(t, c)| {
            assert_eq!(c["encoding"], "json", "{t}");
            assert!(c["count"].as_u64().unwrap_or(0) >= 3, "{t}: {c}");
            (
                t.clone(),
                (
                    c["schemaName"].as_str().unwrap_or_default().to_string(),
                    c["schemaEncoding"].as_str().unwrap_or_default().to_string(),
                    c["schema"].as_str().unwrap_or_default().to_string(),
                ),
            )
        })
        .collect();
    let recorded = recorded_channels(&out.join("session.mcap"));
    assert_eq!(live, recorded);
    // Decoded values arrive as numbers under the DBC's signal names, at simulated UTC time.
    let levels = &report["channels"]["/can/PlantLevels"];
    assert!(levels["sample"]["H1_cm"].is_number(), "{levels}");
    let t0 = 1_767_225_600_000_000_000u64; // the default time base, 2026-01-01T00:00:00Z
    let first = levels["first_log_time"].as_u64().expect("log time");
    assert!((t0..t0 + 120_000_000_000).contains(&first), "{first}");
    // Pacing changes the wall time, not the run: the same recording, byte for byte, and the
    // same summary as the same scenario run without --live.
    let plain = tmp.join("plain");
    bench_run(&sc, &plain, &[], Duration::from_secs(120)).assert_success("bench run");
    let a = std::fs::read(out.join("session.mcap")).expect("live recording");
    let b = std::fs::read(plain.join("session.mcap")).expect("plain recording");
    assert!(
        a == b,
        "the recordings differ ({} vs {} bytes)",
        a.len(),
        b.len()
    );
    assert_eq!(
        std::fs::read_to_string(out.join("summary.json")).unwrap(),
        std::fs::read_to_string(plain.join("summary.json")).unwrap()
    );
}

#[test]
fn a_bad_live_address_is_refused_with_exit_2_and_a_taken_port_with_exit_1() {
    let tmp = TempDir::new("live-bad");
    let sc = write_scenario(&tmp, "live.toml", SCENARIO);
    let o = bench_run(
        &sc,
        &tmp.join("a"),
        &["--live=not-an-address"],
        Duration::from_secs(30),
    );
    assert_eq!(o.code(), Some(2), "{}", o.stderr);
    assert!(o.stderr.contains("IP:PORT"), "{}", o.stderr);
    // A port someone else serves on.
    let taken = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
    let port = taken.local_addr().expect("addr").port();
    let o = bench_run(
        &sc,
        &tmp.join("b"),
        &[&format!("--live=127.0.0.1:{port}")],
        Duration::from_secs(30),
    );
    assert_eq!(o.code(), Some(1), "{}", o.stderr);
    assert!(
        o.stderr
            .contains(&format!("cannot serve on 127.0.0.1:{port}")),
        "{}",
        o.stderr
    );
}
