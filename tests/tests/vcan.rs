//! End-to-end tests on a real SocketCAN bus (vcan0), with the nodes as separate processes and
//! the can-utils / python-can tools beside them. Without the `vcan` feature every test is
//! ignored (`cargo test` lists it as ignored, never as passed); `tests/vcan/run-tests` builds them
//! with `--features vcan` and runs them where vcan0 exists (a qemu guest on these machines).
//!
//! The tests share vcan0, so they run one at a time (a process-wide lock). The pace is
//! `TANKBENCH_VCAN_SPEED` times real time (default 5; the guest is TCG-emulated and at 10 the
//! debug-built nodes fall behind: about 40 % of the sensor frames are sent).

use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

use tankbench::recording::read_session;
use tankbench_dbc::CanFrame;
use tankbench_dbc::msg::{DiagStatus, PlantHeartbeat, PumpCmd, TruthState};
use tankbench_tests::{
    LiveChild, Running, TempDir, bench_run, command, decode_signals, raw_frames, read_mcap,
    read_summary, signal, spawn_captured, spawn_live, watch_live, write_scenario, ws_path,
};

const IFACE: &str = "vcan0";
const SIGINT: i32 = 2;
const SIGTERM: i32 = 15;

static BUS: Mutex<()> = Mutex::new(());

/// Exclusive use of vcan0 for one test.
fn bus_lock() -> MutexGuard<'static, ()> {
    BUS.lock().unwrap_or_else(|e| e.into_inner())
}

fn speed() -> f64 {
    std::env::var("TANKBENCH_VCAN_SPEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .filter(|s: &f64| *s > 0.0)
        .unwrap_or(5.0)
}

/// Wall time of `bench_s` bench seconds at [`speed`].
fn wall(bench_s: f64) -> Duration {
    Duration::from_secs_f64(bench_s / speed())
}

/// CAN receivers registered on `iface` (from /proc/net/can/rcvlist_all), if readable.
fn receivers(iface: &str) -> Option<usize> {
    let text = std::fs::read_to_string("/proc/net/can/rcvlist_all").ok()?;
    Some(
        text.lines()
            .filter(|l| l.split_whitespace().next() == Some(iface))
            .count(),
    )
}

/// Waits until a receiver beyond the `before` ones is registered on `iface` (so a frame sent
/// now cannot be missed); without procfs, waits one second.
fn wait_for_receiver(iface: &str, before: Option<usize>, what: &str) {
    let Some(before) = before else {
        std::thread::sleep(Duration::from_secs(1));
        return;
    };
    let t0 = Instant::now();
    while receivers(iface).unwrap_or(0) <= before {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "{what} did not open {iface} within 30 s"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Starts `bench record --iface vcan0 --out PATH` and waits until it listens.
fn start_record(path: &Path) -> Running {
    let before = receivers(IFACE);
    let mut c = command("bench");
    c.args(["record", "--iface", IFACE, "--out"]).arg(path);
    let r = spawn_captured(&mut c).expect("start bench record");
    wait_for_receiver(IFACE, before, "bench record");
    r
}

/// SIGINT to `bench record`, then its output (it must finalize and exit 0).
fn stop_record(r: Running) {
    signal(&r.child, SIGINT);
    r.wait(Duration::from_secs(60))
        .expect("bench record exits after SIGINT")
        .assert_success("bench record (SIGINT)");
}

fn start_plant(extra: &[&str]) -> Running {
    let before = receivers(IFACE);
    let mut c = command("plant-emulator");
    c.args(["--iface", IFACE, "--speed", &speed().to_string()])
        .args(extra);
    let r = spawn_captured(&mut c).expect("start plant-emulator");
    wait_for_receiver(IFACE, before, "plant-emulator");
    r
}

fn start_diag(extra: &[&str]) -> Running {
    let before = receivers(IFACE);
    let mut c = command("diag-node");
    c.args([
        "--iface",
        IFACE,
        "--speed",
        &speed().to_string(),
        "--controller",
        "pi",
        "--setpoint-cm",
        "30",
    ])
    .args(extra);
    let r = spawn_captured(&mut c).expect("start diag-node");
    wait_for_receiver(IFACE, before, "diag-node");
    r
}

/// Stops a node we started (SIGTERM, then SIGKILL after 10 s) and ignores its status.
fn stop(r: Running) {
    signal(&r.child, SIGTERM);
    let _ = r.wait(Duration::from_secs(10));
}

fn scenario_text(name: &str, ctrl: &str, duration_s: u32, fault: &str) -> String {
    format!(
        "name = \"{name}\"\nduration_s = {duration_s}\nseed = 5\n\n[controller]\nkind = \"{ctrl}\"\nsetpoint_cm = 30\n{fault}"
    )
}

/// `bench run SCENARIO --iface vcan0 --speed S` with a generous timeout.
fn run_on_vcan(scenario: &Path, out: &Path, duration_s: f64) -> tankbench_tests::Output {
    let speed_s = speed().to_string();
    let o = bench_run(
        scenario,
        out,
        &["--iface", IFACE, "--speed", &speed_s],
        wall(duration_s) * 3 + Duration::from_secs(60),
    );
    o.assert_success(&format!("bench run {} --iface vcan0", scenario.display()));
    o
}

#[test]
#[cfg_attr(
    not(feature = "vcan"),
    ignore = "needs vcan0: run tests/vcan/run-tests"
)]
fn vcan_each_controller_holds_the_setpoint() {
    let _bus = bus_lock();
    let tmp = TempDir::new("vcan-ctrl");
    let mut failures = Vec::new();
    for (ctrl, max_err_cm) in [("onoff", 2.5), ("p", 1.0), ("pi", 1.0), ("pid", 1.0)] {
        let sc = write_scenario(
            &tmp,
            &format!("{ctrl}.toml"),
            &scenario_text(ctrl, ctrl, 150, ""),
        );
        let out = tmp.join(ctrl);
        let o = run_on_vcan(&sc, &out, 150.0);
        let s = read_summary(&out);
        println!(
            "{ctrl}: {} ({:.1} s wall)",
            o.stdout.trim(),
            o.wall.as_secs_f64()
        );
        if s["mode"] != "socketcan" {
            failures.push(format!("{ctrl}: mode {}", s["mode"]));
        }
        let settled = s["control"]["settled_at_s"].as_f64();
        if !settled.is_some_and(|t| t < 120.0) {
            failures.push(format!("{ctrl}: settled_at_s {settled:?}"));
        }
        let e = s["control"]["max_abs_error_cm"]
            .as_f64()
            .unwrap_or(f64::NAN);
        if e.is_nan() || e >= max_err_cm {
            failures.push(format!("{ctrl}: max |e| after settling {e} cm"));
        }
        for (name, c) in s["frames"].as_object().expect("frames") {
            let sent = c["sent"].as_u64().unwrap_or(0);
            let rec = c["recorded"].as_u64().unwrap_or(0);
            if sent != rec {
                println!("{ctrl}: {name}: sent {sent}, recorded {rec}");
            }
            // The bench stops recording 200 ms (wall) before it stops the nodes: they may send
            // up to half a bench second more (measured in the guest: at most 4 DiagStatus).
            if sent.abs_diff(rec) > 5 || rec == 0 {
                failures.push(format!("{ctrl}: {name}: sent {sent}, recorded {rec}"));
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
#[cfg_attr(
    not(feature = "vcan"),
    ignore = "needs vcan0: run tests/vcan/run-tests"
)]
fn vcan_leak_injected_mid_run_is_detected_and_sized() {
    let _bus = bus_lock();
    let tmp = TempDir::new("vcan-leak");
    let sc = write_scenario(
        &tmp,
        "leak.toml",
        &scenario_text(
            "vcan-leak",
            "pi",
            500,
            // At 300 s: well after the rig check's baseline (120 s from the settled loop's
            // first full stage-2 window, which in the guest comes as late as ~160 s).
            "\n[[fault]]\nkind = \"leak\"\nat_s = 300\narea_cm2 = 0.01\n",
        ),
    );
    let out = tmp.join("out");
    let o = run_on_vcan(&sc, &out, 500.0);
    println!("{} ({:.1} s wall)", o.stdout.trim(), o.wall.as_secs_f64());
    let s = read_summary(&out);
    let det = s["detections"].as_array().expect("detections");
    assert!(
        det.iter().any(|d| d["stage"] == "leak_detected"),
        "no leak_detected: {det:?}"
    );
    let area = s["estimate"]["leak_area_cm2"].as_f64().unwrap_or(f64::NAN);
    assert!(
        (area - 0.01).abs() <= 0.25 * 0.01,
        "estimated leak area {area} cm2, true 0.01 (25 % allowed); estimate {}",
        s["estimate"]
    );
}

/// The diag node's interface of the forwarded runs (`--diag-iface`): tests/vcan/run brings up
/// vcan0 and vcan1.
const DIAG_IFACE: &str = "vcan1";

/// `bench run SCENARIO --iface vcan0 --diag-iface vcan1 --speed S`: the emulator on vcan0, the
/// diag node on vcan1, the bench forwarding between them through the scenario's bus faults.
fn run_forwarded(scenario: &Path, out: &Path, duration_s: f64) -> tankbench_tests::Output {
    let speed_s = speed().to_string();
    let o = bench_run(
        scenario,
        out,
        &[
            "--iface",
            IFACE,
            "--diag-iface",
            DIAG_IFACE,
            "--speed",
            &speed_s,
        ],
        wall(duration_s) * 3 + Duration::from_secs(60),
    );
    o.assert_success(&format!(
        "bench run {} --iface {IFACE} --diag-iface {DIAG_IFACE}",
        scenario.display()
    ));
    o
}

#[test]
#[cfg_attr(
    not(feature = "vcan"),
    ignore = "needs vcan0 and vcan1: run tests/vcan/run-tests"
)]
fn vcan_bus_faults_forwarded_from_vcan0_to_vcan1_lose_sensor_frames_and_a_silent_sensor_node_trips_the_sensor_timeout()
 {
    let _bus = bus_lock();
    let tmp = TempDir::new("vcan-bus-faults");
    let mut failures = Vec::new();

    // 1. A fifth of the sensor frames lost between the emulator (vcan0) and the diag node
    //    (vcan1): the injector's count, the diag node's E2E lost-frame count (DiagE2E, as it
    //    reached the recorder on vcan1) and the frames missing from the recording agree.
    let loss = "\n[[fault]]\nkind = \"bus\"\nat_s = 0\nmessages = [\"PlantLevels\", \"PlantInflow\"]\nsender = \"emulator\"\nloss_rate = 0.2\n";
    let sc = write_scenario(
        &tmp,
        "loss.toml",
        &scenario_text("vcan-bus-loss", "pi", 120, loss),
    );
    let out = tmp.join("loss");
    let o = run_forwarded(&sc, &out, 120.0);
    println!(
        "loss: {} ({:.1} s wall)",
        o.stdout.trim(),
        o.wall.as_secs_f64()
    );
    let s = read_summary(&out);
    let bf = &s["bus_faults"];
    let (selected, dropped) = (
        bf["selected"].as_u64().unwrap_or(0),
        bf["dropped"].as_u64().unwrap_or(0),
    );
    println!("loss: bus_faults {bf}, e2e {}", s["e2e"]);
    if s["mode"] != "socketcan" {
        failures.push(format!("loss: mode {}", s["mode"]));
    }
    // PlantLevels and PlantInflow every 100 ms for 120 s: 2400 frames (fewer if the emulator
    // fell behind in the guest).
    if selected < 1000 {
        failures.push(format!("loss: only {selected} sensor frames selected"));
    }
    let rate = dropped as f64 / selected.max(1) as f64;
    if !(0.15..=0.25).contains(&rate) {
        failures.push(format!("loss: {dropped} of {selected} dropped ({rate:.3})"));
    }
    // The diag node counts a gap in a protected message's alive counter as lost frames. It
    // misses the ones dropped before its socket opened and after its last DiagE2E frame.
    let lost = s["e2e"]["diag_node"]["lost_frames"].as_u64();
    let slack = dropped / 20 + 10;
    if !lost.is_some_and(|l| l <= dropped + 2 && l + slack >= dropped) {
        failures.push(format!(
            "loss: the diag node's E2E lost frames {lost:?}, the injector dropped {dropped}"
        ));
    }
    // What the emulator sent and the recording of vcan1 lacks is what the forwarder dropped.
    let mut missing = 0i64;
    for name in ["PlantLevels", "PlantInflow"] {
        let c = &s["frames"][name];
        missing += c["sent"].as_i64().unwrap_or(0) - c["recorded"].as_i64().unwrap_or(0);
    }
    if missing.abs_diff(dropped as i64) > slack {
        failures.push(format!(
            "loss: {missing} sensor frames sent and not recorded on {DIAG_IFACE}, {dropped} dropped"
        ));
    }
    let det = s["detections"].as_array().cloned().unwrap_or_default();
    if det.iter().any(|d| d["stage"] == "leak_detected") {
        failures.push(format!("loss: a false leak alarm under loss: {det:?}"));
    }

    // 2. The sensor node silent from 40 s: the diag node's sensor timeout trips, every pump
    //    command from then on is the safe one (0 %, SensorTimeout = 1).
    let silent = "\n[[fault]]\nkind = \"bus\"\nat_s = 40\nsender = \"emulator\"\nsilent = true\n";
    let sc = write_scenario(
        &tmp,
        "silent.toml",
        &scenario_text("vcan-bus-silent", "pi", 70, silent),
    );
    let out = tmp.join("silent");
    let o = run_forwarded(&sc, &out, 70.0);
    println!(
        "silent: {} ({:.1} s wall)",
        o.stdout.trim(),
        o.wall.as_secs_f64()
    );
    let s = read_summary(&out);
    println!("silent: bus_faults {}", s["bus_faults"]);
    if s["bus_faults"]["dropped"].as_u64().is_none_or(|d| d <= 100) {
        failures.push(format!("silent: bus_faults {}", s["bus_faults"]));
    }
    if s["diag_counters"]["sensor_timeouts"]
        .as_u64()
        .is_none_or(|n| n == 0)
    {
        failures.push(format!("silent: diag_counters {}", s["diag_counters"]));
    }
    let mcap = read_mcap(&out.join("session.mcap")).expect("session.mcap");
    let frames = raw_frames(&mcap.messages);
    let t0 = frames.first().map_or(0, |(t, _)| *t);
    // Seconds since the first recorded frame: the bench's clock (the fault's 40 s) started
    // before the nodes, so the onset is at most 40 s into the recording.
    let rel = |t: u64| t.saturating_sub(t0) as f64 * 1e-9 * speed();
    let late_sensor = frames
        .iter()
        .filter(|(t, f)| rel(*t) > 40.5 && f.id == tankbench_dbc::msg::PlantLevels::ID)
        .count();
    if late_sensor > 0 {
        failures.push(format!(
            "silent: {late_sensor} PlantLevels frames reached {DIAG_IFACE} after the onset"
        ));
    }
    let cmds: Vec<(f64, PumpCmd)> = frames
        .iter()
        .filter(|(_, f)| f.id == PumpCmd::ID)
        .map(|(t, f)| (rel(*t), PumpCmd::decode(f).expect("PumpCmd")))
        .collect();
    let driving = cmds
        .iter()
        .filter(|(t, c)| (20.0..35.0).contains(t) && c.pump_cmd_pct > 10.0 && c.sensor_timeout == 0)
        .count();
    if driving == 0 {
        failures.push("silent: no pump command above 10 % between 20 and 35 s".into());
    }
    // The timeout is 500 ms after the last H1; 1.5 s of slack for the guest's scheduling.
    let after: Vec<&PumpCmd> = cmds
        .iter()
        .filter(|(t, _)| *t >= 42.0)
        .map(|(_, c)| c)
        .collect();
    if after.len() < 100 {
        failures.push(format!(
            "silent: only {} pump commands after 42 s",
            after.len()
        ));
    }
    if let Some(c) = after
        .iter()
        .find(|c| c.pump_cmd_pct != 0.0 || c.sensor_timeout != 1)
    {
        failures.push(format!(
            "silent: a pump command after 42 s is not the safe state: {c:?}"
        ));
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// Parses `candump -L` lines into (id, data).
fn parse_candump(text: &str) -> Vec<(u32, Vec<u8>)> {
    text.lines()
        .filter_map(|l| {
            let frame = l.split_whitespace().nth(2)?;
            let (id, data) = frame.split_once('#')?;
            let id = u32::from_str_radix(id, 16).ok()?;
            let bytes = (0..data.len() / 2)
                .map(|i| u8::from_str_radix(&data[2 * i..2 * i + 2], 16))
                .collect::<Result<Vec<_>, _>>()
                .ok()?;
            Some((id, bytes))
        })
        .collect()
}

fn raw_id_data(frames: &[(u64, CanFrame)]) -> Vec<(u32, Vec<u8>)> {
    frames
        .iter()
        .map(|(_, f)| (f.id, f.payload().to_vec()))
        .collect()
}

#[test]
#[cfg_attr(
    not(feature = "vcan"),
    ignore = "needs vcan0: run tests/vcan/run-tests"
)]
fn vcan_candump_sees_the_same_frames_as_the_recording() {
    let _bus = bus_lock();
    let tmp = TempDir::new("vcan-candump");
    let dump_path = tmp.join("candump.log");
    let dump_file = std::fs::File::create(&dump_path).expect("candump.log");
    let before = receivers(IFACE);
    let mut dump = Command::new("candump")
        .args(["-L", IFACE])
        .stdin(Stdio::null())
        .stdout(dump_file)
        .stderr(Stdio::piped())
        .spawn()
        .expect("candump (apt-get install can-utils)");
    wait_for_receiver(IFACE, before, "candump");
    let sc = write_scenario(&tmp, "pi.toml", &scenario_text("candump", "pi", 60, ""));
    let out = tmp.join("out");
    let run = std::panic::catch_unwind(|| run_on_vcan(&sc, &out, 60.0));
    let _ = Command::new("kill")
        .arg("-INT")
        .arg(dump.id().to_string())
        .status();
    let _ = dump.wait();
    run.unwrap_or_else(|e| std::panic::resume_unwind(e));

    let dumped = parse_candump(&std::fs::read_to_string(&dump_path).expect("candump.log"));
    let mcap = read_mcap(&out.join("session.mcap")).expect("session.mcap");
    let recorded = raw_id_data(&raw_frames(&mcap.messages));
    assert!(
        recorded.len() > 200,
        "only {} frames recorded",
        recorded.len()
    );
    // Align on the first common frame (either may have started first), then require equality
    // over the overlap.
    let mut best = None;
    'outer: for (i, d) in dumped.iter().enumerate().take(200) {
        for (j, r) in recorded.iter().enumerate().take(200) {
            if d == r {
                best = Some((i, j));
                break 'outer;
            }
        }
    }
    let (i, j) = best.expect("candump and the recording share no frame among their first 200");
    // vcan keeps each sending socket's frames in order for every receiver, but on a 2-CPU
    // guest two senders' frames may interleave differently at two receivers (each CPU's
    // backlog is drained on its own): a physical bus has one order, vcan only per sender. So
    // compare the stream of each sender (the plant emulator's, the diag node's) in order.
    let sender = |id: u32| {
        if (0x200..0x300).contains(&id) || id == 0x602 {
            1usize
        } else {
            0
        }
    };
    type Stream = Vec<(u32, Vec<u8>)>;
    // [candump, recording][plant-emulator, diag-node]
    let mut streams: [[Stream; 2]; 2] = Default::default();
    for f in &dumped[i..] {
        streams[0][sender(f.0)].push(f.clone());
    }
    for f in &recorded[j..] {
        streams[1][sender(f.0)].push(f.clone());
    }
    let mut n = 0;
    for (who, name) in ["plant-emulator", "diag-node"].iter().enumerate() {
        let (d, r) = (&streams[0][who], &streams[1][who]);
        let m = d.len().min(r.len());
        for k in 0..m {
            if d[k] != r[k] {
                let lo = k.saturating_sub(3);
                let hi = (k + 4).min(m);
                panic!(
                    "{name}'s frame {k} of the overlap differs\ncandump:   {:?}\nrecording: {:?}",
                    &d[lo..hi],
                    &r[lo..hi]
                );
            }
        }
        assert!(
            m as f64 >= 0.98 * r.len() as f64,
            "{name}: overlap {m} frames of {} recorded / {} dumped",
            r.len(),
            d.len()
        );
        n += m;
    }
    println!(
        "candump {} frames, recording {}, overlap {n} (offsets {i}, {j})",
        dumped.len(),
        recorded.len()
    );
}

#[test]
#[cfg_attr(
    not(feature = "vcan"),
    ignore = "needs vcan0: run tests/vcan/run-tests"
)]
fn vcan_garbage_frames_are_counted_and_the_loop_holds() {
    let _bus = bus_lock();
    let tmp = TempDir::new("vcan-garbage");
    let sc = write_scenario(&tmp, "pi.toml", &scenario_text("garbage", "pi", 150, ""));
    let out = tmp.join("out");
    let speed_s = speed().to_string();
    let mut c = command("bench");
    c.arg("run")
        .arg(&sc)
        .arg("--out")
        .arg(&out)
        .args(["--iface", IFACE, "--speed", &speed_s]);
    let before = receivers(IFACE);
    let run = spawn_captured(&mut c).expect("bench run");
    wait_for_receiver(IFACE, before, "bench run");
    std::thread::sleep(wall(20.0));
    let garbage = [
        "7FF#00",
        "100#01",
        "101#DEADBEEF00",
        "123#DEADBEEF",
        "200#",
        "7FF#0102030405060708",
    ];
    for _ in 0..3 {
        for g in garbage {
            let st = Command::new("cansend")
                .args([IFACE, g])
                .status()
                .expect("cansend");
            assert!(st.success(), "cansend {IFACE} {g}: {st}");
        }
        std::thread::sleep(wall(5.0));
    }
    let o = run
        .wait(wall(150.0) * 3 + Duration::from_secs(60))
        .expect("bench run ends");
    o.assert_success("bench run with garbage");
    let s = read_summary(&out);
    println!("{}", s["frames"]);
    println!("diag_counters {}", s["diag_counters"]);
    let unknown = s["frames"]["unknown_0x7FF"]["recorded"].as_u64();
    assert_eq!(unknown, Some(6), "frames.unknown_0x7FF: {}", s["frames"]);
    assert!(
        s["diag_counters"]["unknown_id_frames"]
            .as_u64()
            .is_some_and(|n| n > 0),
        "diag_counters {}",
        s["diag_counters"]
    );
    assert!(
        s["diag_counters"]["bad_dlc_frames"]
            .as_u64()
            .is_some_and(|n| n > 0),
        "diag_counters {}",
        s["diag_counters"]
    );
    assert!(
        s["control"]["settled_at_s"].as_f64().is_some(),
        "control {}",
        s["control"]
    );
    let e = s["control"]["max_abs_error_cm"]
        .as_f64()
        .unwrap_or(f64::NAN);
    assert!(
        e < 1.0,
        "max |e| after settling {e} cm with garbage on the bus"
    );
    assert!(
        s["undecodable_frames"].as_u64().is_some_and(|n| n > 0),
        "undecodable_frames {}",
        s["undecodable_frames"]
    );
}

#[test]
#[cfg_attr(
    not(feature = "vcan"),
    ignore = "needs vcan0: run tests/vcan/run-tests"
)]
fn vcan_python_can_drives_the_plant_and_cantools_decodes_like_tankbench() {
    let _bus = bus_lock();
    let tmp = TempDir::new("vcan-python");
    let rec_path = tmp.join("rec.mcap");
    let rec = start_record(&rec_path);
    // python-can first (its import is slow under TCG), then the emulator, alone.
    let ready = tmp.join("ready");
    let log = tmp.join("python-log.json");
    let py_speed = 2.0;
    let mut py = tankbench_tests::python().command();
    py.arg(ws_path("tests/py/vcan_plant.py"))
        .arg(IFACE)
        .arg(py_speed.to_string())
        .arg(ws_path("dbc/tank.dbc"))
        .arg(&ready)
        .arg(&log)
        .stdin(Stdio::null());
    let py = spawn_captured(&mut py).expect("python3 tests/py/vcan_plant.py");
    let t0 = Instant::now();
    while !ready.exists() {
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "vcan_plant.py not ready after 120 s"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let before = receivers(IFACE);
    let mut c = command("plant-emulator");
    c.args([
        "--iface",
        IFACE,
        "--speed",
        &py_speed.to_string(),
        "--forever",
    ]);
    let plant = spawn_captured(&mut c).expect("plant-emulator");
    wait_for_receiver(IFACE, before, "plant-emulator");
    let py_out = py.wait(Duration::from_secs(180));
    stop(plant);
    stop_record(rec);
    let py_out = py_out.expect("vcan_plant.py finishes");
    println!("{}", py_out.stdout.trim());
    py_out.assert_success("tests/py/vcan_plant.py (PumpCmd obeyed, leak injected)");

    // Every frame python-can received is in the recording, in the same order, and cantools
    // decodes it to the values tankbench_dbc decodes.
    let entries: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(&log).expect("python log")).expect("json");
    assert!(
        entries.len() > 100,
        "python-can received {} frames",
        entries.len()
    );
    let mcap = read_mcap(&rec_path).expect("rec.mcap");
    let recorded = raw_frames(&mcap.messages);
    let mut j = 0;
    let mut compared = 0;
    for (k, e) in entries.iter().enumerate() {
        let id = e["id"].as_u64().expect("id") as u32;
        let hex = e["data"].as_str().expect("data");
        let data: Vec<u8> = (0..hex.len() / 2)
            .map(|i| u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).expect("hex"))
            .collect();
        while j < recorded.len()
            && !(recorded[j].1.id == id && recorded[j].1.payload() == data.as_slice())
        {
            j += 1;
        }
        assert!(
            j < recorded.len(),
            "python frame {k} ({id:03X}#{hex}) is not in the recording (in order)"
        );
        if let Some(values) = e["values"].as_object() {
            let ours = decode_signals(&recorded[j].1).expect("tankbench_dbc decodes it");
            assert_eq!(values.len(), ours.len(), "{id:03X}: signals");
            for (sig, v) in values {
                let v = v.as_f64().expect("number");
                let o = ours[sig.as_str()];
                assert!(
                    (v - o).abs() <= 1e-9 * (1.0 + o.abs()),
                    "{id:03X}.{sig}: cantools {v}, tankbench_dbc {o}"
                );
            }
            compared += 1;
        }
        j += 1;
    }
    println!(
        "{compared} frames decoded alike by cantools and tankbench_dbc; {} recorded",
        recorded.len()
    );
}

/// Frames of a recording with their times, ns.
fn recording_frames(path: &Path) -> Vec<(u64, CanFrame)> {
    let s = read_session(path).expect("read the recording");
    assert!(
        s.has_summary(),
        "{} has no summary: bench record did not finalize",
        path.display()
    );
    s.frames()
        .collect::<Result<Vec<_>, _>>()
        .expect("frames")
        .into_iter()
        .map(|tf| (tf.t_ns, tf.frame))
        .collect()
}

#[test]
#[cfg_attr(
    not(feature = "vcan"),
    ignore = "needs vcan0: run tests/vcan/run-tests"
)]
fn vcan_killed_emulator_makes_the_diag_node_report_silence_and_stop_the_pump() {
    let _bus = bus_lock();
    let tmp = TempDir::new("vcan-kill-plant");
    let rec_path = tmp.join("rec.mcap");
    let rec = start_record(&rec_path);
    let diag = start_diag(&["--sensor-timeout-ms", "500"]);
    let mut plant = start_plant(&["--forever"]);
    std::thread::sleep(wall(40.0));
    plant.child.kill().expect("SIGKILL plant-emulator");
    let _ = plant.child.wait();
    std::thread::sleep(wall(20.0).max(Duration::from_secs(2)));
    stop_record(rec);
    stop(diag);
    let _ = plant.wait(Duration::from_secs(5));

    let frames = recording_frames(&rec_path);
    let plant_ids = [0x100, 0x101, 0x601, 0x780, 0x781];
    let t_last = frames
        .iter()
        .filter(|(_, f)| plant_ids.contains(&f.id))
        .map(|(t, _)| *t)
        .max()
        .expect("plant frames recorded");
    let first_timeout = frames
        .iter()
        .filter(|(t, f)| *t > t_last && f.id == DiagStatus::ID)
        .find(|(_, f)| DiagStatus::decode(f).is_ok_and(|d| d.sensor_timeout == 1))
        .map(|(t, _)| *t)
        .expect("no DiagStatus with SensorTimeout = 1 after the emulator died");
    let delay = Duration::from_nanos(first_timeout - t_last);
    let limit = wall(0.5 + 0.2) + Duration::from_millis(500);
    println!("sensor timeout reported {delay:?} after the last plant frame (limit {limit:?})");
    assert!(
        delay <= limit,
        "SensorTimeout after {delay:?}, limit {limit:?}"
    );
    let cmds: Vec<PumpCmd> = frames
        .iter()
        .filter(|(t, f)| *t > first_timeout && f.id == PumpCmd::ID)
        .filter_map(|(_, f)| PumpCmd::decode(f).ok())
        .collect();
    assert!(
        !cmds.is_empty(),
        "no PumpCmd after the sensor timeout was reported"
    );
    assert!(
        cmds.iter()
            .all(|c| c.pump_cmd_pct == 0.0 && c.sensor_timeout == 1),
        "PumpCmd after the timeout: {:?}",
        &cmds[..cmds.len().min(5)]
    );
}

#[test]
#[cfg_attr(
    not(feature = "vcan"),
    ignore = "needs vcan0: run tests/vcan/run-tests"
)]
fn vcan_killed_diag_node_trips_the_emulator_watchdog_into_safe_state() {
    let _bus = bus_lock();
    let tmp = TempDir::new("vcan-kill-diag");
    let rec_path = tmp.join("rec.mcap");
    let rec = start_record(&rec_path);
    let mut diag = start_diag(&[]);
    let plant = start_plant(&["--forever", "--watchdog-ms", "500"]);
    std::thread::sleep(wall(40.0));
    diag.child.kill().expect("SIGKILL diag-node");
    let _ = diag.child.wait();
    std::thread::sleep(wall(20.0).max(Duration::from_secs(2)));
    stop_record(rec);
    stop(plant);
    let _ = diag.wait(Duration::from_secs(5));

    let frames = recording_frames(&rec_path);
    let t_kill = frames
        .iter()
        .filter(|(_, f)| f.id == PumpCmd::ID)
        .map(|(t, _)| *t)
        .max()
        .expect("PumpCmd frames recorded");
    // Before the kill the pump ran; after watchdog + one slow period it is off, in safe state.
    let before: Vec<f64> = frames
        .iter()
        .filter(|(t, f)| *t < t_kill && f.id == TruthState::ID)
        .filter_map(|(_, f)| TruthState::decode(f).ok())
        .map(|s| s.true_pump_cmd_pct)
        .collect();
    assert!(
        before.iter().any(|p| *p > 0.0),
        "the pump never ran before the kill: {before:?}"
    );
    let limit_ns = (wall(0.5 + 1.0) + Duration::from_millis(500)).as_nanos() as u64;
    let safe_hb = frames
        .iter()
        .filter(|(t, f)| *t > t_kill && f.id == PlantHeartbeat::ID)
        .find(|(_, f)| PlantHeartbeat::decode(f).is_ok_and(|h| h.plant_state == 2))
        .map(|(t, _)| *t)
        .expect("no PlantHeartbeat with PlantState = safe_state (2) after the diag node died");
    println!(
        "safe_state heartbeat {:?} after the last PumpCmd",
        Duration::from_nanos(safe_hb - t_kill)
    );
    assert!(
        safe_hb - t_kill <= limit_ns,
        "safe_state after {} ns, limit {limit_ns} ns",
        safe_hb - t_kill
    );
    let after: Vec<(u64, f64)> = frames
        .iter()
        .filter(|(t, f)| *t > t_kill + limit_ns && f.id == TruthState::ID)
        .filter_map(|(t, f)| {
            TruthState::decode(f)
                .ok()
                .map(|s| (*t, s.true_pump_cmd_pct))
        })
        .collect();
    assert!(!after.is_empty(), "no TruthState after the watchdog time");
    assert!(
        after.iter().all(|(_, p)| *p == 0.0),
        "TruePumpCmd_pct after the watchdog: {:?}",
        &after[..after.len().min(5)]
    );
}

#[test]
#[cfg_attr(
    not(feature = "vcan"),
    ignore = "needs vcan0: run tests/vcan/run-tests"
)]
fn vcan_sigint_bench_record_leaves_a_complete_mcap() {
    let _bus = bus_lock();
    let tmp = TempDir::new("vcan-record");
    let rec_path = tmp.join("rec.mcap");
    let rec = start_record(&rec_path);
    for g in ["123#DEADBEEF", "100#0102030405060708", "7FF#00"] {
        let st = Command::new("cansend")
            .args([IFACE, g])
            .status()
            .expect("cansend");
        assert!(st.success());
    }
    std::thread::sleep(Duration::from_millis(300));
    stop_record(rec);
    let s = read_session(&rec_path).expect("read rec.mcap");
    assert!(s.has_summary(), "no summary section after SIGINT");
    let frames: Vec<_> = s.frames().collect::<Result<Vec<_>, _>>().expect("frames");
    assert_eq!(frames.len(), 3, "frames {frames:?}");
    assert_eq!(frames[1].frame.id, 0x100);
    let m = read_mcap(&rec_path).expect("mcap crate reads it");
    assert_eq!(
        m.stats_per_topic.get("/can/PlantLevels").copied(),
        Some(1),
        "{:?}",
        m.stats_per_topic
    );
    let meta = s.metadata_record("tankbench").expect("tankbench metadata");
    assert_eq!(meta.get("interface").map(String::as_str), Some(IFACE));
}

/// The lab rig's scenario, shortened, with its paths made absolute (it is copied to a temp dir).
fn lab_rig_scenario(tmp: &TempDir, duration_s: u32, leak_at_s: u32) -> std::path::PathBuf {
    let text = std::fs::read_to_string(ws_path("rigs/lab-rig/pi-leak.toml"))
        .expect("rigs/lab-rig/pi-leak.toml")
        .replace("duration_s = 1800", &format!("duration_s = {duration_s}"))
        .replace("at_s = 900", &format!("at_s = {leak_at_s}"))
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
        );
    write_scenario(tmp, "lab-rig.toml", &text)
}

#[test]
#[cfg_attr(
    not(feature = "vcan"),
    ignore = "needs vcan0: run tests/vcan/run-tests"
)]
fn vcan_a_rig_with_its_own_dbc_runs_as_processes_on_its_own_bus() {
    let _bus = bus_lock();
    let tmp = TempDir::new("vcan-lab-rig");
    let sc = lab_rig_scenario(&tmp, 300, 200);
    let out = tmp.join("out");
    run_on_vcan(&sc, &out, 300.0);
    let s = read_summary(&out);
    assert_eq!(s["rig"], "lab-rig");
    let frames = &s["frames"];
    for name in ["TankLevels", "PumpFlow", "PumpDrive", "DiagStatus"] {
        assert!(
            frames[name]["recorded"].as_u64().is_some_and(|n| n > 100),
            "{name}: {}",
            frames[name]
        );
    }
    assert!(
        frames.get("PlantLevels").is_none() && frames.get("PumpCmd").is_none(),
        "tank.dbc sensor/command frames on the lab rig's bus: {frames}"
    );
    assert_eq!(s["control"]["setpoint_reached"], true, "{}", s["control"]);
    // The recording decodes the rig's own messages.
    let mcap = read_mcap(&out.join("session.mcap")).expect("recording");
    assert!(
        mcap.stats_per_topic.contains_key("/can/TankLevels"),
        "{:?}",
        mcap.stats_per_topic
    );
}

#[test]
#[cfg_attr(
    not(feature = "vcan"),
    ignore = "needs vcan0: run tests/vcan/run-tests"
)]
fn vcan_python_can_peer_in_place_of_the_emulator_is_controlled_on_the_rigs_bus() {
    let _bus = bus_lock();
    let tmp = TempDir::new("vcan-rig-peer");
    let rec_path = tmp.join("rec.mcap");
    // The recorder speaks the rig's bus too: decoded channels for the rig's messages.
    let before = receivers(IFACE);
    let mut c = command("bench");
    c.args(["record", "--iface", IFACE, "--rig"])
        .arg(ws_path("rigs/lab-rig/lab-rig.toml"))
        .arg("--out")
        .arg(&rec_path);
    let rec = spawn_captured(&mut c).expect("start bench record --rig");
    wait_for_receiver(IFACE, before, "bench record");
    let ready = tmp.join("ready");
    let log = tmp.join("rig-peer.json");
    let py_speed = 2.0;
    let mut py = tankbench_tests::python().command();
    py.arg(ws_path("tests/py/vcan_rig_plant.py"))
        .arg(IFACE)
        .arg(py_speed.to_string())
        .arg(ws_path("rigs/lab-rig/lab-rig.dbc"))
        .arg(&ready)
        .arg(&log);
    let py = spawn_captured(&mut py).expect("tests/py/vcan_rig_plant.py");
    let t0 = Instant::now();
    while !ready.exists() {
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "vcan_rig_plant.py not ready after 120 s"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let before = receivers(IFACE);
    let mut c = command("diag-node");
    c.args(["--iface", IFACE, "--speed", &py_speed.to_string()])
        .arg("--rig")
        .arg(ws_path("rigs/lab-rig/lab-rig.toml"))
        .arg("--calibration")
        .arg(ws_path("rigs/lab-rig/lab-rig.cal.toml"))
        // P: the peer's single tank has no outlet (a pure integrator, held by P without
        // offset; a PI's overshoot could never drain).
        .args(["--controller", "p", "--setpoint-cm", "35"]);
    let diag = spawn_captured(&mut c).expect("start diag-node --rig");
    wait_for_receiver(IFACE, before, "diag-node");
    let o = py
        .wait(wall(150.0) * 2 + Duration::from_secs(120))
        .expect("vcan_rig_plant.py ends");
    stop(diag);
    stop_record(rec);
    o.assert_success("vcan_rig_plant.py (the diag node's P loop on the rig's bus)");
    let mcap = read_mcap(&rec_path).expect("recording");
    for topic in ["/can/TankLevels", "/can/PumpFlow", "/can/PumpDrive"] {
        assert!(
            mcap.stats_per_topic.get(topic).is_some_and(|n| *n > 100),
            "{topic}: {:?}",
            mcap.stats_per_topic
        );
    }
    let names: Vec<&str> = mcap.attachments.iter().map(|a| a.0.as_str()).collect();
    assert!(names.contains(&"lab-rig.dbc"), "{names:?}");
}

/// Starts `cmd`, which opens vcan0 and serves the live view (`--live=127.0.0.1:0`), and waits
/// until it listens on the bus.
fn start_live(cmd: &mut Command, what: &str) -> LiveChild {
    let before = receivers(IFACE);
    let c = spawn_live(cmd, Duration::from_secs(60)).unwrap_or_else(|e| panic!("{what}: {e:#}"));
    wait_for_receiver(IFACE, before, what);
    c
}

/// Every message a plant emulator and a diag node put on the bundled bus, and `/can/raw`.
const BUS_TOPICS: [&str; 12] = [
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

#[test]
#[cfg_attr(
    not(feature = "vcan"),
    ignore = "needs vcan0: run tests/vcan/run-tests"
)]
fn vcan_live_view_of_bench_run_bench_record_and_both_nodes_and_the_verdicts_of_an_iface_run() {
    let _bus = bus_lock();
    let tmp = TempDir::new("vcan-live");
    let speed_s = speed().to_string();
    // bench run --iface, served live, with expectations a PI loop meets (the limits of
    // vcan_each_controller_holds_the_setpoint) checked at the end and written as JUnit. 300
    // simulated s (60 s of wall time at speed 5): with a 150 s run (30 s), the Python client
    // once found the server already gone on a TCG guest slowed by a fuzzer on the host.
    let text = format!(
        "{}\n[expect]\nno_false_alarm = true\nsetpoint_reached_within_s = 120\nmax_error_after_settling_cm = 1.0\n",
        scenario_text("live", "pi", 300, "")
    );
    let sc = write_scenario(&tmp, "live.toml", &text);
    let out = tmp.join("run");
    let junit = tmp.join("run.xml");
    let mut c = command("bench");
    c.arg("run")
        .arg(&sc)
        .arg("--out")
        .arg(&out)
        .args([
            "--iface",
            IFACE,
            "--speed",
            &speed_s,
            "--live=127.0.0.1:0",
            "--junit",
        ])
        .arg(&junit);
    let run = spawn_live(&mut c, Duration::from_secs(60)).expect("bench run --iface --live");
    let report = watch_live(&run.url, &BUS_TOPICS, Duration::from_secs(120));
    println!(
        "bench run --live: {} channels",
        report["channels"].as_object().map_or(0, |m| m.len())
    );
    let o = run
        .wait(wall(300.0) * 3 + Duration::from_secs(60))
        .expect("bench run --iface ends");
    o.assert_success("bench run --iface --live, every expectation met");
    let s = read_summary(&out);
    let verdicts = s["verdicts"].as_array().expect("verdicts");
    assert_eq!(verdicts.len(), 3, "{}", s["verdicts"]);
    assert!(
        verdicts.iter().all(|v| v["passed"] == true),
        "{}",
        s["verdicts"]
    );
    let xml = std::fs::read_to_string(&junit).expect("the JUnit file");
    assert!(
        xml.contains("tests=\"3\"") && xml.contains("failures=\"0\""),
        "{xml}"
    );

    // The two nodes and bench record, each serving its own view of the bus.
    let mut plant = command("plant-emulator");
    plant.args(["--iface", IFACE, "--speed", &speed_s, "--live=127.0.0.1:0"]);
    let plant = start_live(&mut plant, "plant-emulator --live");
    let mut diag = command("diag-node");
    diag.args(["--iface", IFACE, "--speed", &speed_s, "--live=127.0.0.1:0"])
        .args(["--controller", "pi", "--setpoint-cm", "30"]);
    let diag = start_live(&mut diag, "diag-node --live");
    let mcap = tmp.join("record.mcap");
    let mut rec = command("bench");
    rec.args(["record", "--iface", IFACE, "--live=127.0.0.1:0", "--out"])
        .arg(&mcap);
    let rec = start_live(&mut rec, "bench record --live");
    // What each sends and what it receives from the others.
    watch_live(
        &plant.url,
        &[
            "/can/raw",
            "/can/PlantLevels",
            "/can/TruthState",
            "/can/PumpCmd",
            "/can/DiagStatus",
        ],
        Duration::from_secs(60),
    );
    watch_live(
        &diag.url,
        &[
            "/can/raw",
            "/can/DiagStatus",
            "/can/PumpCmd",
            "/can/PlantLevels",
            "/can/PlantInflow",
        ],
        Duration::from_secs(60),
    );
    watch_live(&rec.url, &BUS_TOPICS, Duration::from_secs(60));
    signal(&rec.child, SIGINT);
    rec.wait(Duration::from_secs(60))
        .expect("bench record exits after SIGINT")
        .assert_success("bench record --live (SIGINT)");
    for n in [diag, plant] {
        signal(&n.child, SIGTERM);
        let _ = n.wait(Duration::from_secs(10));
    }
    assert!(
        read_mcap(&mcap).is_ok(),
        "bench record --live left a complete MCAP"
    );
}
