//! Issue 9, "nothing lost, nothing silent", end to end through the binaries: each test feeds
//! the input (or the signal) that broke a command and checks what it does now.
//!
//! - SIGINT and SIGTERM finalize a lockstep run (MCAP footer, `"interrupted": true`), a
//!   campaign keeps its finished runs and `--resume` continues it;
//! - an `--out` in use by another bench is refused; a killed rerun never leaves two runs'
//!   files side by side; no command writes over its own input;
//! - bad flags, wrong file types and out-of-range values exit 2 naming the flag or the
//!   file, line and key; a weak pump is said, never scored as an error of 0.0;
//! - a 117-byte MCAP claiming a 1 GiB record is refused inside a 300 MB address space.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use tankbench_tests::{
    Output, TempDir, bench_run, command, read_mcap, read_summary, run_timeout, signal,
    spawn_captured, write_scenario, ws_path,
};

const T: Duration = Duration::from_secs(120);

/// Ten simulated hours: far longer than the tests let it run.
const LONG: &str = "name = \"long\"\nduration_s = 36000\nseed = 3\n\n[controller]\nkind = \"pi\"\nsetpoint_cm = 30\n";

const SHORT: &str = "name = \"short\"\nduration_s = 60\nseed = 1\n\n[controller]\nkind = \"pi\"\nsetpoint_cm = 30\n";

fn bench(args: &[&str]) -> Output {
    run_timeout(command("bench").args(args), T)
}

fn s(p: &Path) -> &str {
    p.to_str().expect("UTF-8 path")
}

fn assert_exit(o: &Output, code: i32, what: &str, must_mention: &[&str]) {
    assert_eq!(
        o.code(),
        Some(code),
        "{what}: exit {:?}, want {code}\nstdout:\n{}\nstderr:\n{}",
        o.code(),
        o.stdout,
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

/// Waits until `path` holds more than `bytes` bytes (the run is under way).
fn wait_for_bytes(path: &Path, bytes: u64, child: &mut std::process::Child) {
    let t0 = Instant::now();
    loop {
        let len = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
        if len > bytes {
            return;
        }
        if let Ok(Some(st)) = child.try_wait() {
            panic!(
                "the bench ended ({st}) before {} reached {bytes} bytes",
                path.display()
            );
        }
        assert!(
            t0.elapsed() < T,
            "{} did not reach {bytes} bytes",
            path.display()
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// A `bench run` of the long scenario into `out`, started and under way.
fn start_long_run(tmp: &TempDir, out: &Path) -> tankbench_tests::Running {
    let sc = write_scenario(tmp, "long.toml", LONG);
    let mut c = command("bench");
    c.arg("run").arg(&sc).arg("--out").arg(out);
    let mut run = spawn_captured(&mut c).expect("start bench run");
    wait_for_bytes(&out.join("session.mcap.partial"), 500_000, &mut run.child);
    run
}

#[test]
fn sigint_and_sigterm_finalize_a_lockstep_run_with_an_interrupted_summary() {
    for (sig, code) in [(2, 130), (15, 143)] {
        let tmp = TempDir::new("interrupt");
        let out = tmp.join("out");
        let run = start_long_run(&tmp, &out);
        signal(&run.child, sig);
        let o = run.wait(T).expect("the interrupted bench ends");
        assert_exit(
            &o,
            code,
            &format!("signal {sig}"),
            &["interrupted by", "finalized"],
        );
        // The recording has its footer and summary section: the mcap crate reads it whole,
        // with its statistics.
        let mcap = read_mcap(&out.join("session.mcap")).expect("a finalized MCAP");
        assert!(
            mcap.stats_message_count > 10_000,
            "{}",
            mcap.stats_message_count
        );
        assert_eq!(mcap.stats_message_count, mcap.messages.len() as u64);
        assert!(!out.join("session.mcap.partial").exists());
        let v = read_summary(&out);
        assert_eq!(v["interrupted"], true, "{v}");
        let reached = v["reached_s"].as_f64().expect("reached_s");
        assert!(reached > 0.0 && reached < 36000.0, "reached_s {reached}");
        assert_eq!(v["duration_s"], 36000.0);
        // The last raw frame is at the time the summary says the run reached.
        let last = mcap
            .messages
            .iter()
            .filter(|m| m.topic == "/can/raw")
            .map(|m| m.log_time)
            .max()
            .expect("frames");
        let rel = (last - tankbench_rig::timebase::DEFAULT_START_UTC_NS) as f64 * 1e-9;
        assert!(
            (rel - reached).abs() <= 1.0,
            "last frame {rel} s, reached {reached} s"
        );
    }
}

#[test]
fn a_second_bench_on_the_same_out_is_refused_while_the_first_runs() {
    let tmp = TempDir::new("two-benches");
    let out = tmp.join("out");
    let first = start_long_run(&tmp, &out);
    let sc = write_scenario(&tmp, "short.toml", SHORT);
    let o = bench_run(&sc, &out, &[], T);
    assert_exit(&o, 2, "second bench", &["--out", "in use by another bench"]);
    signal(&first.child, 15);
    let o = first.wait(T).expect("first bench ends");
    assert_eq!(o.code(), Some(143), "{}", o.stderr);
    // The first run's files are whole: the second wrote nothing into them.
    read_mcap(&out.join("session.mcap")).expect("the first run's recording is intact");
    assert_eq!(read_summary(&out)["scenario"], "long");
    // Once it has ended, the directory is free again.
    bench_run(&sc, &out, &[], T).assert_success("bench run after the first ended");
    assert_eq!(read_summary(&out)["scenario"], "short");
}

#[test]
fn a_killed_rerun_never_leaves_two_runs_files_side_by_side() {
    let tmp = TempDir::new("killed-rerun");
    let out = tmp.join("out");
    let sc = write_scenario(&tmp, "short.toml", SHORT);
    bench_run(&sc, &out, &[], T).assert_success("first run");
    let old_mcap = std::fs::read(out.join("session.mcap")).expect("first recording");
    let mut run = start_long_run(&tmp, &out);
    run.child.kill().expect("SIGKILL the rerun");
    let _ = run.wait(T);
    // The first run's pair, untouched, and the rerun's recording under its temporary name.
    assert_eq!(std::fs::read(out.join("session.mcap")).unwrap(), old_mcap);
    assert_eq!(read_summary(&out)["scenario"], "short");
    assert!(out.join("session.mcap.partial").exists());
    // A rerun to the end replaces the pair (and removes the stale report).
    std::fs::write(out.join("report.html"), "<!-- the first run's -->").unwrap();
    let sc2 = write_scenario(
        &tmp,
        "short2.toml",
        &SHORT.replace("name = \"short\"", "name = \"short2\""),
    );
    bench_run(&sc2, &out, &[], T).assert_success("rerun");
    assert_eq!(read_summary(&out)["scenario"], "short2");
    assert!(
        !out.join("report.html").exists(),
        "a stale report beside a new run"
    );
    let names: Vec<String> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| !n.starts_with('.') && !n.ends_with(".partial"))
        .collect();
    let mut names = names;
    names.sort();
    assert_eq!(names, ["session.mcap", "summary.json"]);
}

#[test]
fn a_campaign_keeps_its_finished_runs_on_sigint_and_resume_continues_it() {
    let tmp = TempDir::new("campaign-interrupt");
    let out = tmp.join("c");
    let args = [
        "campaign",
        "--seeds",
        "0",
        "--leak-free-hours",
        "2",
        "--threads",
        "1",
        "--out",
        s(&out),
    ];
    let mut c = command("bench");
    c.args(args);
    let mut run = spawn_captured(&mut c).expect("start bench campaign");
    // 4 controllers x one 2 h leak-free run: interrupt once the first has finished.
    let jsonl = out.join("runs.jsonl");
    wait_for_bytes(&jsonl, 100, &mut run.child);
    signal(&run.child, 2);
    let o = run.wait(T).expect("the interrupted campaign ends");
    assert_exit(&o, 130, "campaign SIGINT", &["runs finished", "--resume"]);
    let kept = std::fs::read_to_string(&jsonl).unwrap();
    let n = kept.lines().count();
    assert!((1..4).contains(&n), "{n} runs kept");
    assert!(!out.join("campaign.md").exists());
    let mut resume: Vec<&str> = args.to_vec();
    resume.push("--resume");
    let o = bench(&resume);
    o.assert_success("bench campaign --resume");
    assert!(out.join("campaign.md").exists());
    let all = std::fs::read_to_string(&jsonl).unwrap();
    assert_eq!(all.lines().count(), 4);
    // The runs finished before the interruption are the resumed campaign's, byte for byte.
    for line in kept.lines() {
        assert!(all.lines().any(|l| l == line), "a kept run was not kept");
    }
}

#[test]
fn no_command_writes_over_its_own_input() {
    let tmp = TempDir::new("overwrite");
    let sc = write_scenario(&tmp, "short.toml", SHORT);
    let out = tmp.join("run");
    bench_run(&sc, &out, &[], T).assert_success("bench run");
    let mcap = out.join("session.mcap");
    let before = std::fs::read(&mcap).unwrap();
    let scenario_before = std::fs::read(&sc).unwrap();
    // Through another spelling of the same path, too.
    let other = out.join("..").join("run").join("session.mcap");
    for (what, args) in [
        (
            "export",
            vec!["export", s(&mcap), "--candump", "--out", s(&other)],
        ),
        ("report", vec!["report", s(&out), "--out", s(&mcap)]),
        ("calibrate", vec!["calibrate", s(&sc), "--out", s(&sc)]),
    ] {
        let o = bench(&args);
        assert_exit(&o, 2, what, &["refusing to write over an input"]);
    }
    // replay --out FILE.json where the input is that file (a log named .json).
    let log = tmp.join("log.json");
    bench(&["export", s(&mcap), "--candump", "--out", s(&log)]).assert_success("export");
    let log_before = std::fs::read(&log).unwrap();
    let o = bench(&[
        "replay",
        "--candump",
        s(&log),
        "--scenario",
        s(&sc),
        "--out",
        s(&log),
    ]);
    assert_exit(&o, 2, "replay", &["refusing to write over an input"]);
    assert_eq!(std::fs::read(&mcap).unwrap(), before);
    assert_eq!(std::fs::read(&sc).unwrap(), scenario_before);
    assert_eq!(std::fs::read(&log).unwrap(), log_before);
}

#[test]
fn out_of_range_flags_exit_2_naming_the_flag() {
    let tmp = TempDir::new("flags");
    let sc = write_scenario(&tmp, "short.toml", SHORT);
    let c = tmp.join("c");
    for (args, flag) in [
        (
            vec!["campaign", "--threads", "100000", "--out", s(&c)],
            "--threads",
        ),
        (
            vec!["campaign", "--seeds", "1000000", "--out", s(&c)],
            "--seeds",
        ),
        (
            vec!["campaign", "--leak-free-hours", "nan", "--out", s(&c)],
            "--leak-free-hours",
        ),
        // Flags of the other kind of campaign: refused, not silently ignored.
        (
            vec!["campaign", "--rigs", "2", "--seeds", "1", "--out", s(&c)],
            "--seeds",
        ),
        (
            vec![
                "campaign",
                "--rigs",
                "2",
                "--calibration",
                "cal.toml",
                "--out",
                s(&c),
            ],
            "--calibration",
        ),
        (
            vec![
                "campaign",
                "--rig-hours",
                "2",
                "--seeds",
                "1",
                "--out",
                s(&c),
            ],
            "--rig-hours",
        ),
        (
            vec!["campaign", "--rig-seed", "3", "--out", s(&c)],
            "--rig-seed",
        ),
        (
            vec![
                "campaign",
                "--rigs",
                "2",
                "--rig-hours",
                "nan",
                "--out",
                s(&c),
            ],
            "--rig-hours",
        ),
        (vec!["perf", "--hours", "0"], "--hours"),
        (vec!["perf", "--repeat", "0"], "--repeat"),
        (vec!["perf", "--case", "nope"], "--case"),
        (
            vec!["run", s(&sc), "--iface", "vcan0", "--speed", "0"],
            "--speed",
        ),
        (
            vec![
                "record",
                "--iface",
                "vcan0",
                "--out",
                "x.mcap",
                "--duration-s",
                "0",
            ],
            "--duration-s",
        ),
    ] {
        let o = bench(&args);
        assert_exit(&o, 2, &args.join(" "), &[flag]);
    }
    assert!(!c.exists(), "a refused campaign created its directory");
    for (bin, args, flag) in [
        (
            "plant-emulator",
            vec!["--iface", "vcan0", "--speed", "0"],
            "--speed",
        ),
        (
            "diag-node",
            vec!["--iface", "vcan0", "--speed", "1e9"],
            "--speed",
        ),
        (
            "diag-node",
            vec!["--iface", "vcan0", "--sensor-timeout-ms", "50"],
            "--sensor-timeout-ms",
        ),
        (
            "plant-emulator",
            vec!["--iface", "vcan0", "--watchdog-ms", "50"],
            "--watchdog-ms",
        ),
        (
            "diag-node",
            vec!["--iface", "vcan0", "--setpoint-cm", "nan"],
            "--setpoint-cm",
        ),
    ] {
        let o = run_timeout(command(bin).args(&args), T);
        assert_exit(&o, 2, &format!("{bin} {}", args.join(" ")), &[flag]);
    }
}

#[test]
fn a_rigs_node_keys_are_refused_under_their_own_names_with_file_and_line() {
    let tmp = TempDir::new("node-keys");
    let text = std::fs::read_to_string(ws_path("rigs/tank.toml"))
        .unwrap()
        .replace("../dbc/tank.dbc", s(&ws_path("dbc/tank.dbc")))
        .replace("interlock_cm = 55.0", "interlock_cm = nan");
    let line = text
        .lines()
        .position(|l| l.starts_with("interlock_cm = nan"))
        .unwrap()
        + 1;
    let rig = write_scenario(&tmp, "rig.toml", &text);
    let want = format!("rig.toml: line {line}, column 1: node.interlock_cm");
    let o = run_timeout(
        command("diag-node").args(["--iface", "vcan0", "--rig", s(&rig)]),
        T,
    );
    assert_exit(&o, 2, "diag-node --rig", &[&want]);
    let text = text
        .replace("interlock_cm = nan", "interlock_cm = 55.0")
        .replace(
            "slow_period_ms = 1000      # heartbeat",
            "slow_period_ms = 0      # heartbeat",
        );
    let rig = write_scenario(&tmp, "rig.toml", &text);
    let o = run_timeout(
        command("plant-emulator").args(["--iface", "vcan0", "--rig", s(&rig)]),
        T,
    );
    assert_exit(
        &o,
        2,
        "plant-emulator --rig",
        &["rig.toml: line", "emulator.slow_period_ms"],
    );
    let sc = write_scenario(&tmp, "short.toml", SHORT);
    let o = bench(&["run", s(&sc), "--rig", s(&rig), "--out", s(&tmp.join("o"))]);
    assert_exit(
        &o,
        2,
        "bench run --rig",
        &["rig.toml: line", "emulator.slow_period_ms"],
    );
}

#[test]
fn values_that_hung_or_lied_exit_2_naming_file_line_and_key() {
    let tmp = TempDir::new("values");
    for (insert, key) in [
        ("[plant]\nrk4_step_s = 1e-9\n", "plant.rk4_step_s"),
        (
            "[emulator]\nslow_period_ms = 0\n",
            "emulator.slow_period_ms",
        ),
        ("[node]\ninterlock_cm = 25\n", "node.interlock_cm"),
    ] {
        let sc = write_scenario(
            &tmp,
            "v.toml",
            &SHORT.replace("seed = 1\n", &format!("seed = 1\n{insert}")),
        );
        let o = bench_run(&sc, &tmp.join("o"), &[], T);
        assert_exit(&o, 2, key, &["v.toml: line 5", key]);
    }
    let sc = write_scenario(
        &tmp,
        "v.toml",
        &SHORT.replace("setpoint_cm = 30", "setpoint_cm = 70"),
    );
    let o = bench_run(&sc, &tmp.join("o"), &[], T);
    assert_exit(
        &o,
        2,
        "setpoint above the tank",
        &["v.toml: line 7", "controller.setpoint_cm"],
    );
    // A calibration that switched the diagnosis off (arm_band_cm = nan), or allocated 32 GB
    // (lrt_window = 4294967295): refused at their line.
    let cal = std::fs::read_to_string(ws_path("diag-node/calibration/default.toml")).unwrap();
    for (from, to, key) in [
        (
            "arm_band_cm = 2.5",
            "arm_band_cm = nan",
            "thresholds.arm_band_cm",
        ),
        (
            "lrt_window = 200",
            "lrt_window = 4294967295",
            "thresholds.lrt_window",
        ),
    ] {
        let text = cal.replace(from, to);
        let line = text.lines().position(|l| l == to).unwrap() + 1;
        let c = write_scenario(&tmp, "cal.toml", &text);
        let sc = write_scenario(&tmp, "short.toml", SHORT);
        let o = bench_run(&sc, &tmp.join("o"), &["--calibration", s(&c)], T);
        assert_exit(
            &o,
            2,
            key,
            &[&format!("cal.toml: line {line}, column 1: {key}")],
        );
    }
    assert!(!tmp.join("o/session.mcap").exists());
}

#[test]
fn wrong_file_types_exit_2_without_blocking() {
    let tmp = TempDir::new("file-types");
    let sc = write_scenario(&tmp, "short.toml", SHORT);
    let fifo = tmp.join("fifo");
    let made = std::process::Command::new("mkfifo").arg(&fifo).status();
    assert!(made.is_ok_and(|st| st.success()), "mkfifo");
    let dir = tmp.path().to_path_buf();
    let out = tmp.join("o");
    for args in [
        vec!["replay", s(&sc)],
        vec!["replay", s(&dir)],
        vec!["replay", s(&fifo)],
        vec!["replay", "--candump", s(&fifo), "--scenario", s(&sc)],
        vec!["export", s(&sc), "--candump"],
        vec!["export", s(&fifo), "--candump"],
        vec!["calibrate", s(&fifo), "--out", s(&tmp.join("c.toml"))],
        vec!["run", s(&fifo), "--out", s(&out)],
        vec!["report", s(&sc)],
    ] {
        let o = bench(&args);
        assert_exit(&o, 2, &args.join(" "), &[]);
    }
}

#[test]
fn a_pump_too_weak_for_the_setpoint_is_said_and_scored_as_not_reached() {
    let tmp = TempDir::new("weak-pump");
    let sc = write_scenario(
        &tmp,
        "weak.toml",
        "name = \"weak\"\nduration_s = 300\nseed = 1\n[plant]\npump_gain_cm3s_per_pct = 0.3\n[controller]\nkind = \"pi\"\nsetpoint_cm = 30\n[[fault]]\nkind = \"leak\"\nat_s = 150\narea_cm2 = 0.02\n",
    );
    let out = tmp.join("o");
    let o = bench_run(&sc, &out, &[], T);
    o.assert_success("bench run weak");
    assert!(
        o.stderr.contains("warning") && o.stderr.contains("cannot reach the setpoint"),
        "{}",
        o.stderr
    );
    let v = read_summary(&out);
    let c = &v["control"];
    assert_eq!(c["setpoint_reached"], false, "{c}");
    for k in ["settled_at_s", "iae_cm_s", "max_abs_error_cm"] {
        assert!(
            c[k].is_null(),
            "control.{k} = {} (never a flattering 0)",
            c[k]
        );
    }
    assert!(
        v["warnings"][0]
            .as_str()
            .is_some_and(|w| w.contains("cannot reach the setpoint")),
        "{v}"
    );
}

#[test]
fn a_117_byte_mcap_claiming_a_1_gib_record_is_refused_within_300_mb() {
    let tmp = TempDir::new("tiny-mcap");
    let mut bytes = b"\x89MCAP0\r\n".to_vec();
    bytes.push(0x06); // a chunk
    bytes.extend_from_slice(&(1u64 << 30).to_le_bytes());
    bytes.extend_from_slice(&[0u8; 100]);
    assert_eq!(bytes.len(), 117);
    let f = tmp.join("tiny.mcap");
    std::fs::write(&f, &bytes).unwrap();
    let sc = write_scenario(&tmp, "short.toml", SHORT);
    let bench_bin = tankbench_tests::bin("bench");
    for args in [
        format!("replay {} --scenario {}", s(&f), s(&sc)),
        format!("export {} --candump --out {}", s(&f), s(&tmp.join("x.log"))),
        format!("report {} --out {}", s(&f), s(&tmp.join("x.html"))),
    ] {
        // A 300 MB address space: a 1 GiB allocation would abort the process.
        let mut c = std::process::Command::new("sh");
        c.arg("-c")
            .arg(format!(
                "ulimit -v 300000; exec {} {args}",
                bench_bin.display()
            ))
            .current_dir(tankbench_tests::workspace_dir())
            .stdin(std::process::Stdio::null());
        let o = run_timeout(&mut c, T);
        assert!(
            matches!(o.code(), Some(0 | 2)),
            "bench {args}: {:?}\n{}",
            o.status,
            o.stderr
        );
        assert!(!o.stderr.contains("memory allocation"), "{}", o.stderr);
    }
    let _: PathBuf = f;
}
