//! Bus faults end to end, lockstep in process (`[[fault]] kind = "bus"`: the injector between
//! the nodes, the E2E checks of both nodes, the diag node's safe states): what a faulty bus
//! must never do to the loop and the diagnosis.

use diag_node::diagnosis::Calibration;
use tankbench::score::Summary;
use tankbench::session::{RecordTo, SessionOptions, run_session, run_session_with};
use tankbench_dbc::CanFrame;
use tankbench_dbc::msg::{PlantInflow, PlantLevels, PumpCmd};
use tankbench_rig::{RigProfile, Scenario, Setup, SourceFile};

fn setup(toml: &str) -> Setup {
    let src = SourceFile {
        path: "<test>".into(),
        text: toml.to_string(),
    };
    let (s, rig) = Scenario::from_source(&src, None).expect("valid scenario");
    Setup::from_parts(s, rig, Calibration::bundled()).expect("setup")
}

fn run(toml: &str) -> Summary {
    run_session(&setup(toml), &SessionOptions::default())
        .expect("run")
        .summary
}

/// The run's summary and every frame that crossed the bus (what the recorder records), with
/// its time in s since the start.
fn run_tapped(toml: &str) -> (Summary, Vec<(f64, CanFrame)>) {
    let setup = setup(toml);
    let start = setup.scenario.start_utc_ns;
    let mut frames = Vec::new();
    let out = run_session_with(&setup, &SessionOptions::default(), &mut |t, f| {
        frames.push(((t - start) as f64 * 1e-9, *f))
    })
    .expect("run");
    (out.summary, frames)
}

fn scenario(kind: &str, seed: u64, duration_s: f64, faults: &str) -> String {
    format!(
        "name = \"t\"\nduration_s = {duration_s}\nseed = {seed}\n[controller]\nkind = \"{kind}\"\nsetpoint_cm = 30\n{faults}"
    )
}

/// 20 % of the emulator's sensor frames lost at random, from the start.
const SENSOR_LOSS_20: &str = "[[fault]]\nkind = \"bus\"\nat_s = 0\nmessages = [\"PlantLevels\", \"PlantInflow\"]\nsender = \"emulator\"\nloss_rate = 0.2\n";

/// The leak area of `pct` % of the nominal inflow (42.87 cm^3/s at H1 = 30 cm), eq. 2.
fn leak_area(pct: f64) -> f64 {
    pct / 100.0 * 42.87 / (2.0f64 * 980.0 * 30.0).sqrt()
}

fn leak_delay(s: &Summary) -> Option<f64> {
    s.detections
        .iter()
        .find(|d| d.stage == "leak_detected" || d.stage == "leak_isolated_sized")
        .map(|d| d.delay_s)
}

/// True when a frame of a protected sensor message fails its E2E check (CRC or DLC).
fn fails_e2e(rig: &RigProfile, f: &CanFrame) -> bool {
    [
        &rig.resolved.level_e2e,
        &rig.resolved.flow_e2e,
        &rig.resolved.cmd_e2e,
    ]
    .into_iter()
    .flatten()
    .any(|p| p.matches(f) && p.check(f).is_none())
}

#[test]
fn a_corrupted_sensor_frame_is_dropped_whole_the_loop_and_diagnosis_run_as_if_it_never_came() {
    // Ten windows of 0.35 s in which every sensor frame is corrupted (one random bit), against
    // the same windows with every sensor frame lost: if any corrupted value reached the
    // controller or the diagnosis, the diag node's frames would differ.
    let windows: Vec<f64> = (0..10).map(|k| 200.0 + 30.0 * f64::from(k)).collect();
    let faults = |effect: &str| -> String {
        windows
            .iter()
            .map(|w| {
                format!(
                    "[[fault]]\nkind = \"bus\"\nat_s = {w}\nuntil_s = {}\nmessages = [\"PlantLevels\", \"PlantInflow\"]\n{effect}\n",
                    w + 0.35
                )
            })
            .collect()
    };
    let (corrupted, a) = run_tapped(&scenario("pi", 4, 560.0, &faults("corrupt_rate = 1.0")));
    let (lost, b) = run_tapped(&scenario("pi", 4, 560.0, &faults("silent = true")));
    let bus = corrupted.bus_faults.expect("bus fault counts");
    assert_eq!(
        bus.corrupted, 80,
        "4 frames of each sensor message per window"
    );
    assert_eq!(lost.bus_faults.expect("counts").dropped, 80);
    let rig = RigProfile::bundled();
    let crossed_corrupted = a.iter().filter(|(_, f)| fails_e2e(&rig, f)).count();
    assert_eq!(
        crossed_corrupted, 80,
        "the recording shows the corrupted frames"
    );
    let e2e = corrupted.e2e.diag_node.expect("DiagE2E frames");
    assert_eq!(
        e2e.crc_errors, 80,
        "every corrupted frame detected: {e2e:?}"
    );
    let in_window = |t: f64| windows.iter().any(|w| t >= *w && t < w + 0.35);
    let comparable = |frames: &[(f64, CanFrame)]| -> Vec<(f64, CanFrame)> {
        frames
            .iter()
            .filter(|(t, f)| {
                let sensor = f.id == PlantLevels::ID || f.id == PlantInflow::ID;
                !(sensor && in_window(*t)) && f.id != tankbench_dbc::msg::DiagE2E::ID
            })
            .copied()
            .collect()
    };
    let (ca, cb) = (comparable(&a), comparable(&b));
    assert_eq!(ca.len(), cb.len());
    if let Some(i) = (0..ca.len()).find(|&i| ca[i] != cb[i]) {
        panic!(
            "frame {i} differs: corrupted run {:?}, lost run {:?}",
            ca[i], cb[i]
        );
    }
    assert!(
        corrupted.false_alarms.is_empty(),
        "{:?}",
        corrupted.false_alarms
    );
}

#[test]
fn every_corrupted_protected_frame_is_counted_as_a_crc_error_by_its_receiver() {
    // 5 % of the sensor frames and of the pump commands corrupted over 590 s; the counts of
    // both receivers (DiagE2E, PlantE2E) against the injector's, after the last E2E frames.
    let fault = "[[fault]]\nkind = \"bus\"\nat_s = 0\nuntil_s = 590\nmessages = [\"PlantLevels\", \"PlantInflow\", \"PumpCmd\"]\ncorrupt_rate = 0.05\n";
    let (s, frames) = run_tapped(&scenario("pi", 9, 600.0, fault));
    let bus = s.bus_faults.expect("bus fault counts");
    let diag = s.e2e.diag_node.expect("DiagE2E");
    let emu = s.e2e.emulator.expect("PlantE2E");
    assert!(bus.corrupted > 500, "{bus:?}");
    assert_eq!(
        diag.crc_errors + emu.crc_errors,
        bus.corrupted,
        "diag {diag:?}, emulator {emu:?}, injector {bus:?}"
    );
    let rig = RigProfile::bundled();
    let crossed = frames.iter().filter(|(_, f)| fails_e2e(&rig, f)).count() as u64;
    assert_eq!(
        crossed, bus.corrupted,
        "the recording shows every corrupted frame"
    );
    assert!(s.false_alarms.is_empty(), "{:?}", s.false_alarms);
    assert!(s.control.setpoint_reached, "{:?}", s.control);
}

/// The states that are a false leak alarm in a leak-free run: leak_detected or worse.
const LEAK_ALARMS: [&str; 3] = ["leak_detected", "leak_isolated_sized", "other_fault"];

/// What leak-free runs under one controller raised: the false leak alarms (leak_detected or
/// worse) and the other rising edges (stage flags, possible_leak, rig_mismatch).
#[derive(Debug, Default)]
struct LeakFree {
    kind: String,
    hours: f64,
    dropped: u64,
    leak_alarms: Vec<String>,
    other_edges: usize,
    end_states: Vec<String>,
}

/// Leak-free runs of `duration_s` under each controller with 20 % of the sensor frames lost.
fn leak_free_under_loss(seeds: &[u64], duration_s: f64) -> Vec<LeakFree> {
    let mut out = Vec::new();
    for kind in ["onoff", "p", "pi", "pid"] {
        let mut r = LeakFree {
            kind: kind.to_string(),
            ..LeakFree::default()
        };
        for &seed in seeds {
            let s = run(&scenario(kind, seed, duration_s, SENSOR_LOSS_20));
            let bus = s.bus_faults.expect("counts");
            let loss = bus.dropped as f64 / bus.selected as f64;
            assert!((0.19..0.21).contains(&loss), "{kind}: loss {loss}");
            r.dropped += bus.dropped;
            r.hours += duration_s / 3600.0;
            for a in &s.false_alarms {
                if LEAK_ALARMS.contains(&a.stage.as_str()) {
                    r.leak_alarms
                        .push(format!("seed {seed}: {} at {:.1} s", a.stage, a.t_s));
                } else {
                    r.other_edges += 1;
                }
            }
            r.end_states.push(s.estimate.state.clone());
        }
        eprintln!("{r:?}");
        out.push(r);
    }
    out
}

#[test]
fn twenty_percent_sensor_frame_loss_raises_no_false_leak_alarm_in_an_hour_under_each_controller() {
    for r in leak_free_under_loss(&[31], 3600.0) {
        assert!(r.dropped > 10_000, "{r:?}");
        assert!(r.leak_alarms.is_empty(), "{r:?}");
    }
}

/// The full target: 10 leak-free hours per controller under 20 % sensor frame loss.
#[test]
#[ignore = "benchmark: 10 leak-free hours per controller under 20 % sensor frame loss; run in release: cargo test --release -p tankbench-tests --test bus_faults -- --ignored --nocapture"]
fn twenty_percent_sensor_frame_loss_raises_no_false_leak_alarm_in_ten_hours_under_each_controller()
{
    let seeds: Vec<u64> = (100..110).collect();
    let results = leak_free_under_loss(&seeds, 3600.0);
    for r in &results {
        eprintln!(
            "{}: {} leak-free hours, {} sensor frames lost, {} false leak alarms, {} other rising edges",
            r.kind,
            r.hours,
            r.dropped,
            r.leak_alarms.len(),
            r.other_edges
        );
    }
    for r in results {
        assert!(r.leak_alarms.is_empty(), "{r:?}");
    }
}

/// A 5 % leak at 600 s under `kind`, without and with 20 % of the sensor frames lost.
fn leak_5_percent(kind: &str) -> (Summary, Summary) {
    let leak = format!(
        "[[fault]]\nkind = \"leak\"\nat_s = 600\narea_cm2 = {}\n",
        leak_area(5.0)
    );
    let clean = run(&scenario(kind, 12, 900.0, &leak));
    let lossy = run(&scenario(
        kind,
        12,
        900.0,
        &format!("{leak}{SENSOR_LOSS_20}"),
    ));
    (clean, lossy)
}

fn stage_delay(s: &Summary, stages: &[&str]) -> Option<f64> {
    s.detections
        .iter()
        .filter(|d| stages.contains(&d.stage.as_str()))
        .map(|d| d.delay_s)
        .min_by(f64::total_cmp)
}

#[test]
fn a_5_percent_leak_under_20_percent_sensor_frame_loss_is_still_flagged_by_the_model_based_stages()
{
    // The Kalman LRT, the CUSUM and the EKF flag the leak with a fifth of the sensor frames
    // lost, under the continuous controllers: they predict through the lost periods instead
    // of stepping over them.
    for kind in ["p", "pi", "pid"] {
        let (clean, lossy) = leak_5_percent(kind);
        let d0 = leak_delay(&clean)
            .unwrap_or_else(|| panic!("{kind} loss-free: not detected {:?}", clean.detections));
        let model = ["kalman_lrt", "cusum", "ekf"];
        let (m0, m1) = (stage_delay(&clean, &model), stage_delay(&lossy, &model));
        eprintln!(
            "{kind}: 5 % leak: leak_detected after {d0:.1} s loss-free; first of stages 3/5 after {m0:?} s loss-free, {m1:?} s with 20 % sensor frames lost"
        );
        assert!(d0 <= 60.0, "{kind}: {d0} s");
        let m1 = m1
            .unwrap_or_else(|| panic!("{kind} 20 % loss: no stage flagged {:?}", lossy.detections));
        assert!(m1 <= 60.0, "{kind}: flagged after {m1} s under loss");
        for s in [&clean, &lossy] {
            assert!(s.false_alarms.is_empty(), "{kind}: {:?}", s.false_alarms);
        }
    }
}

#[test]
fn a_5_percent_leak_under_20_percent_sensor_frame_loss_reaches_leak_detected_under_each_controller()
{
    for kind in ["onoff", "p", "pi", "pid"] {
        let (clean, lossy) = leak_5_percent(kind);
        let (d0, d1) = (leak_delay(&clean), leak_delay(&lossy));
        eprintln!(
            "{kind}: 5 % leak detected after {d0:?} s loss-free, {d1:?} s with 20 % sensor frames lost"
        );
        assert!(
            d0.is_some_and(|d| d <= 60.0),
            "{kind} loss-free: {:?}",
            clean.detections
        );
        assert!(
            d1.is_some_and(|d| d <= 60.0),
            "{kind} 20 % loss: {:?}",
            lossy.detections
        );
    }
}

#[test]
fn a_silent_sensor_node_trips_the_diag_nodes_sensor_timeout_with_the_pump_off() {
    let fault = "[[fault]]\nkind = \"bus\"\nat_s = 300\nsender = \"emulator\"\nsilent = true\n";
    let (s, frames) = run_tapped(&scenario("pi", 5, 330.0, fault));
    use tankbench_dbc::msg::{PlantE2E, PlantHeartbeat, TruthLeak, TruthState};
    let emulator_ids = [
        PlantLevels::ID,
        PlantInflow::ID,
        PlantHeartbeat::ID,
        PlantE2E::ID,
        TruthLeak::ID,
        TruthState::ID,
    ];
    assert!(
        frames
            .iter()
            .all(|(t, f)| *t < 300.0 || !emulator_ids.contains(&f.id)),
        "no emulator frame crosses after 300 s"
    );
    let cmds: Vec<(f64, PumpCmd)> = frames
        .iter()
        .filter(|(_, f)| f.id == PumpCmd::ID)
        .map(|(t, f)| (*t, PumpCmd::decode(f).expect("PumpCmd")))
        .collect();
    let before = cmds
        .iter()
        .rev()
        .find(|(t, _)| *t < 300.0)
        .expect("commands")
        .1;
    assert!(
        before.pump_cmd_pct > 10.0 && before.sensor_timeout == 0,
        "{before:?}"
    );
    // H1 silent for sensor_timeout_ms (500 ms): from then on every command is the safe state.
    let after: Vec<&PumpCmd> = cmds
        .iter()
        .filter(|(t, _)| *t >= 300.5)
        .map(|(_, c)| c)
        .collect();
    assert!(
        after.len() >= 250,
        "the safe command repeats every period: {}",
        after.len()
    );
    assert!(
        after
            .iter()
            .all(|c| c.pump_cmd_pct == 0.0 && c.sensor_timeout == 1),
        "{:?}",
        after
            .iter()
            .find(|c| c.pump_cmd_pct != 0.0 || c.sensor_timeout != 1)
    );
    assert_eq!(s.diag_counters.get("sensor_timeouts"), Some(&1));
}

#[test]
fn a_babbling_high_priority_node_does_not_stall_the_control_loop() {
    // ID 0x000 every 0.1 ms for 30 s: 300,000 frames that outrank every frame of tank.dbc.
    let fault = "[[fault]]\nkind = \"bus\"\nat_s = 300\nuntil_s = 330\nbabble_id = 0\nbabble_period_ms = 0.1\n";
    let (s, frames) = run_tapped(&scenario("pi", 6, 400.0, fault));
    let bus = s.bus_faults.expect("counts");
    assert_eq!(bus.babbled, 300_000);
    let babble = frames.iter().filter(|(_, f)| f.id == 0).count();
    assert_eq!(babble, 300_000, "the babble is recorded");
    assert_eq!(s.frames["unknown_0x0"].recorded, 300_000);
    // Counted by the diag node (its 16-bit counter saturates).
    assert_eq!(
        s.diag_counters["unknown_id_frames"], 65_535,
        "{:?}",
        s.diag_counters
    );
    // During the babble the diag node commands the pump every period and H1 stays at the
    // setpoint.
    let cmds = frames
        .iter()
        .filter(|(t, f)| f.id == PumpCmd::ID && (300.0..330.0).contains(t))
        .count();
    assert!((299..=301).contains(&cmds), "{cmds} commands in 30 s");
    let h1: Vec<f64> = frames
        .iter()
        .filter(|(t, f)| f.id == PlantLevels::ID && (300.0..330.0).contains(t))
        .map(|(_, f)| PlantLevels::decode(f).expect("levels").h1_cm)
        .collect();
    assert_eq!(h1.len(), 300);
    assert!(h1.iter().all(|h| (h - 30.0).abs() < 0.5), "{h1:?}");
    assert!(s.false_alarms.is_empty(), "{:?}", s.false_alarms);
}

#[test]
fn a_bus_fault_run_records_the_same_bytes_on_every_rerun() {
    let text = scenario(
        "pi",
        8,
        120.0,
        "[[fault]]\nkind = \"bus\"\nat_s = 10\nloss_rate = 0.1\ncorrupt_rate = 0.02\nduplicate_rate = 0.02\nreorder_rate = 0.02\ndelay_ms = 1\njitter_ms = 3\n",
    );
    let dir = tankbench_tests::TempDir::new("bus-fault-rerun");
    let mut bytes = Vec::new();
    for k in 0..2 {
        let path = dir.join(&format!("run{k}.mcap"));
        let opts = SessionOptions {
            record: Some(RecordTo {
                path: path.clone(),
                threads: tankbench::session::RecordThreads::Inline,
            }),
            ..SessionOptions::default()
        };
        let out = run_session(&setup(&text), &opts).expect("run");
        let c = out.summary.bus_faults.expect("counts");
        assert!(
            c.dropped > 0
                && c.corrupted > 0
                && c.duplicated > 0
                && c.reordered > 0
                && c.delayed > 0,
            "{c:?}"
        );
        bytes.push(std::fs::read(&path).expect("recording"));
    }
    assert!(
        bytes[0] == bytes[1],
        "two runs of one scenario recorded different bytes"
    );
}

#[test]
fn the_bundled_bus_loss_scenario_meets_its_expectations() {
    let path = tankbench_tests::ws_path("scenarios/bus-loss.toml");
    let setup = Setup::load(&path, &tankbench_rig::Overrides::default()).expect("bus-loss.toml");
    let s = run_session(&setup, &SessionOptions::default())
        .expect("run")
        .summary;
    let bus = s.bus_faults.expect("bus fault counts");
    assert!(
        bus.dropped > 5_000 && bus.corrupted > 100 && bus.delayed > 20_000,
        "{bus:?}"
    );
    let diag = s.e2e.diag_node.expect("DiagE2E");
    let emu = s.e2e.emulator.expect("PlantE2E");
    assert_eq!(
        diag.crc_errors + emu.crc_errors,
        bus.corrupted,
        "{diag:?} {emu:?}"
    );
    assert_eq!(s.faults.iter().filter(|f| f.is_bus()).count(), 2);
    assert!(!s.verdicts.is_empty());
    for v in &s.verdicts {
        assert!(v.passed, "{}: {}", v.name, v.detail);
    }
}

#[test]
fn a_bus_loss_session_through_the_binary_keeps_its_summary_keys_and_replays_exactly_where_the_bus_spared_the_diag_node()
 {
    use std::time::Duration;
    let dir = tankbench_tests::TempDir::new("bus-loss-replay");
    let scenario = tankbench_tests::ws_path("scenarios/bus-loss.toml");
    let out = dir.join("out");
    tankbench_tests::bench_run(&scenario, &out, &[], Duration::from_secs(300))
        .assert_success("bench run scenarios/bus-loss.toml");
    let s = tankbench_tests::read_summary(&out);
    assert!(
        s["bus_faults"]["dropped"].as_u64() > Some(5_000),
        "{}",
        s["bus_faults"]
    );
    assert!(
        s["e2e"]["diag_node"]["crc_errors"].as_u64() > Some(100),
        "{}",
        s["e2e"]
    );
    assert_eq!(s["faults"][0]["kind"], "bus");
    assert_eq!(s["faults"][0]["bus"]["loss_rate"], 0.2);
    let mut c = tankbench_tests::command("bench");
    c.arg("replay").arg(out.join("session.mcap"));
    let o = tankbench_tests::run_timeout(&mut c, Duration::from_secs(300));
    o.assert_success("bench replay of a bus-loss session");
    // The sensor frames' faults reach the replayed node as they reached the running one; the
    // corrupted pump commands are what crossed the bus, not what the node sent.
    assert!(
        o.stdout
            .contains("exact match: 18001/18001 DiagStatus frames"),
        "{}",
        o.stdout
    );
    assert!(o.stdout.contains("not required to match"), "{}", o.stdout);
}

#[test]
fn bench_run_iface_refuses_a_scenario_with_bus_faults_naming_the_fault() {
    let dir = tankbench_tests::TempDir::new("bus-loss-iface");
    let scenario = tankbench_tests::ws_path("scenarios/bus-loss.toml");
    let o = tankbench_tests::bench_run(
        &scenario,
        &dir.join("out"),
        &["--iface", "vcan0"],
        std::time::Duration::from_secs(60),
    );
    assert_eq!(o.code(), Some(2), "{}", o.stderr);
    assert!(
        o.stderr.contains("bus-loss.toml: line 13")
            && o.stderr.contains("fault[0]")
            && o.stderr
                .contains("pass --diag-iface (e.g. --iface vcan0 --diag-iface vcan1)"),
        "{}",
        o.stderr
    );
}

#[test]
fn bench_run_refuses_a_diag_iface_that_is_the_iface_itself_or_comes_without_iface() {
    let dir = tankbench_tests::TempDir::new("bus-loss-diag-iface");
    let scenario = tankbench_tests::ws_path("scenarios/bus-loss.toml");
    let same = tankbench_tests::bench_run(
        &scenario,
        &dir.join("same"),
        &["--iface", "vcan0", "--diag-iface", "vcan0"],
        std::time::Duration::from_secs(60),
    );
    assert_eq!(same.code(), Some(2), "{}", same.stderr);
    assert!(
        same.stderr.contains("--diag-iface vcan0 is --iface itself"),
        "{}",
        same.stderr
    );
    let alone = tankbench_tests::bench_run(
        &scenario,
        &dir.join("alone"),
        &["--diag-iface", "vcan1"],
        std::time::Duration::from_secs(60),
    );
    assert_eq!(alone.code(), Some(2), "{}", alone.stderr);
    assert!(alone.stderr.contains("--iface"), "{}", alone.stderr);
    assert!(!dir.join("same").exists() && !dir.join("alone").exists());
}
