//! The live view on the host (no CAN): `bench run --live` of a lockstep session, paced, served
//! over the Foxglove WebSocket protocol, watched by a Python client speaking that protocol
//! (tests/py/foxglove_client.py, with the pinned `websockets`). The SocketCAN paths
//! (`bench run --iface --live`, `bench record --live`, the nodes' `--live`) are tested in the
//! vcan guest (tests/tests/vcan.rs).

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;

use tankbench_tests::{TempDir, bench_run, command, spawn_live, watch_live, write_scenario};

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
    let mut c = command("bench");
    c.arg("run")
        .arg(&sc)
        .arg("--out")
        .arg(&out)
        .args(["--live=127.0.0.1:0", "--speed", "10"]);
    // The address (port 0: a free one) is printed on stderr.
    let bench = spawn_live(&mut c, Duration::from_secs(60)).expect("bench run --live");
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
    let report = watch_live(&bench.url, &expected, Duration::from_secs(60));
    bench
        .wait(Duration::from_secs(120))
        .expect("bench run ends")
        .assert_success("bench run --live");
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
    // Every channel the bundled Foxglove layout plots is served.
    for (topic, _) in layout_paths() {
        if !topic.starts_with("/studio_script/") {
            assert!(
                live.contains_key(&topic),
                "the layout plots {topic}, not served"
            );
        }
    }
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

/// (topic, field) of every message path the bundled layout plots or shows.
fn layout_paths() -> Vec<(String, Option<String>)> {
    let layout = layout();
    let mut out = Vec::new();
    for (id, cfg) in layout["configById"].as_object().expect("configById") {
        if let Some(paths) = cfg["paths"].as_array() {
            for p in paths {
                let v = p["value"]
                    .as_str()
                    .unwrap_or_else(|| panic!("{id}: path {p}"));
                let (topic, field) = v
                    .rsplit_once('.')
                    .unwrap_or_else(|| panic!("{id}: {v} has no field"));
                out.push((topic.to_string(), Some(field.to_string())));
            }
        }
        if let Some(t) = cfg["topicPath"].as_str() {
            out.push((t.to_string(), None));
        }
    }
    out
}

fn layout() -> serde_json::Value {
    let p = tankbench_tests::ws_path("foxglove/tankbench-layout.json");
    let text = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// The panel ids at the leaves of a layout's mosaic tree.
fn mosaic_leaves(node: &serde_json::Value, out: &mut Vec<String>) {
    match node {
        serde_json::Value::String(id) => out.push(id.clone()),
        serde_json::Value::Object(m) => {
            for k in ["first", "second"] {
                mosaic_leaves(m.get(k).unwrap_or_else(|| panic!("split without {k}")), out);
            }
        }
        other => panic!("not a mosaic node: {other}"),
    }
}

#[test]
fn the_foxglove_layout_shows_signals_of_tank_dbc_and_every_panel_is_placed() {
    let layout = layout();
    let mut plotted = std::collections::BTreeSet::new();
    for (topic, field) in layout_paths() {
        if let Some(msg) = topic.strip_prefix("/can/") {
            let m = tankbench_dbc::msg::MESSAGES
                .iter()
                .find(|m| m.name == msg)
                .unwrap_or_else(|| panic!("the layout names {topic}: no such message in tank.dbc"));
            if let Some(f) = field {
                assert!(
                    m.signal(&f).is_some(),
                    "{topic}.{f}: no such signal in tank.dbc"
                );
                plotted.insert(format!("{msg}.{f}"));
            }
        } else {
            // The layout's own script: the setpoint is not on the bus.
            assert_eq!(topic, "/studio_script/setpoint", "{topic}");
            let f = field.unwrap_or_default();
            assert!(["setpoint_cm", "error_cm"].contains(&f.as_str()), "{f}");
        }
    }
    // What the issue asks the layout for: levels, pump and inflow, residual and CUSUM, leak
    // estimate, states.
    for want in [
        "PlantLevels.H1_cm",
        "PlantLevels.H2_cm",
        "PumpCmd.PumpCmd_pct",
        "PlantInflow.Qi_cm3s",
        "DiagStatus.ResidualNorm",
        "DiagStatus.CusumStat",
        "DiagEstimate.LeakArea_cm2",
        "DiagStatus.DiagState",
    ] {
        assert!(plotted.contains(want), "the layout does not show {want}");
    }
    let scripts = layout["userNodes"].as_object().expect("userNodes");
    let src = scripts.values().next().expect("the setpoint script")["sourceCode"]
        .as_str()
        .expect("sourceCode");
    assert!(src.contains("export const output = \"/studio_script/setpoint\";"));
    assert!(src.contains("export const inputs = [\"/can/PlantLevels\"];"));
    let mut leaves = Vec::new();
    mosaic_leaves(&layout["layout"], &mut leaves);
    leaves.sort();
    let mut ids: Vec<String> = layout["configById"]
        .as_object()
        .expect("configById")
        .keys()
        .cloned()
        .collect();
    ids.sort();
    assert_eq!(
        leaves, ids,
        "every configured panel placed once, no unknown panel"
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
