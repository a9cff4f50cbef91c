//! A recording whose writer was killed mid-run still reads back, in order, up to its last
//! complete chunk: with tankbench's streaming reader and with Python mcap's StreamReader.

use std::time::{Duration, Instant};

use tankbench::recording::{RecordError, read_frames_streaming};
use tankbench_tests::{
    TempDir, command, python, run_timeout, spawn_captured, write_scenario, ws_path,
};

#[test]
fn crashed_recording_reads_back_up_to_the_last_complete_chunk() {
    let tmp = TempDir::new("crash");
    // Four simulated hours: far longer than the test lets it run.
    let sc = write_scenario(
        &tmp,
        "long.toml",
        "name = \"long\"\nduration_s = 14400\nseed = 11\n\n[controller]\nkind = \"pi\"\nsetpoint_cm = 30\n\n[[fault]]\nkind = \"leak\"\nat_s = 600\narea_cm2 = 0.01\n",
    );
    let out = tmp.join("out");
    // A run records under a temporary name, renamed to session.mcap when it ends: a killed
    // run leaves session.mcap.partial.
    let mcap = out.join("session.mcap.partial");
    let mut c = command("bench");
    c.arg("run").arg(&sc).arg("--out").arg(&out);
    let mut run = spawn_captured(&mut c).expect("start bench run");
    let child = &mut run.child;
    let t0 = Instant::now();
    let killed_at = loop {
        let len = std::fs::metadata(&mcap).map(|m| m.len()).unwrap_or(0);
        if len > 3_000_000 {
            child.kill().expect("SIGKILL bench");
            break len;
        }
        if let Ok(Some(st)) = child.try_wait() {
            panic!("bench run ended ({st}) before the file reached 3 MB ({len} bytes)");
        }
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "no 3 MB of recording after 120 s"
        );
        std::thread::sleep(Duration::from_millis(5));
    };
    let o = run
        .wait(Duration::from_secs(10))
        .expect("wait for the killed bench");
    assert!(
        !o.status.success(),
        "bench was killed, yet exited with {}",
        o.status
    );
    assert!(
        !out.join("summary.json").exists(),
        "a killed run must not leave a summary.json"
    );
    assert!(
        !out.join("session.mcap").exists(),
        "a killed run must not leave a session.mcap beside nothing"
    );

    let mut n = 0u64;
    let mut last_t = 0u64;
    let mut end = None;
    for item in read_frames_streaming(&mcap) {
        match item {
            Ok(tf) => {
                assert!(
                    tf.t_ns >= last_t,
                    "frame {n} at {} ns after {last_t} ns",
                    tf.t_ns
                );
                last_t = tf.t_ns;
                n += 1;
            }
            Err(e) => {
                end = Some(e);
                break;
            }
        }
    }
    match &end {
        Some(RecordError::Truncated { path, .. }) => assert_eq!(path, &mcap),
        Some(other) => panic!("after {n} frames: {other} (want Truncated or the end)"),
        None => {}
    }
    // At least the first chunks (1 MiB uncompressed each, ~14,000 frames) are there, and in a
    // killed 4 h run not all of them.
    assert!(
        n > 10_000,
        "only {n} frames read back from {killed_at} bytes"
    );
    // Times are on the scenario's UTC time base (the default start_utc).
    let base = tankbench_rig::timebase::DEFAULT_START_UTC_NS;
    let rel_t = last_t - base;
    assert!(
        rel_t < 14_400_000_000_000,
        "the run cannot have finished: last frame at {rel_t} ns"
    );
    assert!(rel_t > 60_000_000_000, "last frame at {rel_t} ns");

    // The frames are exactly the first n frames of the same run recorded to its end: run the
    // same scenario cut shortly after the last frame read back.
    let cut_s = (rel_t / 1_000_000_000) + 5;
    let sc2 = write_scenario(
        &tmp,
        "cut.toml",
        &std::fs::read_to_string(&sc)
            .expect("long.toml")
            .replace("duration_s = 14400", &format!("duration_s = {cut_s}")),
    );
    let out2 = tmp.join("cut");
    tankbench_tests::bench_run(&sc2, &out2, &[], Duration::from_secs(120))
        .assert_success("bench run cut");
    let reference: Vec<_> = read_frames_streaming(&out2.join("session.mcap"))
        .collect::<Result<Vec<_>, _>>()
        .expect("the finished reference recording reads back whole");
    let crashed: Vec<_> = read_frames_streaming(&mcap)
        .take(n as usize)
        .map(|r| r.expect("frame"))
        .collect();
    assert!(
        reference.len() as u64 > n,
        "reference has {} frames, crashed {n}",
        reference.len()
    );
    if let Some(i) = crashed.iter().zip(&reference).position(|(a, b)| a != b) {
        panic!(
            "frame {i} differs: crashed {:?}, reference {:?}",
            crashed[i], reference[i]
        );
    }

    // Python mcap's non-seeking StreamReader reads the same number of /can/raw frames.
    let mut py = python().command();
    py.arg(ws_path("tests/py/check_recording.py"))
        .arg("stream")
        .arg(&mcap);
    let o = run_timeout(&mut py, Duration::from_secs(120));
    o.assert_success("check_recording.py stream");
    let v: serde_json::Value = serde_json::from_str(o.stdout.trim()).expect("script prints JSON");
    assert_eq!(
        v["raw"].as_u64(),
        Some(n),
        "python StreamReader count ({})",
        v["end"]
    );
    assert_eq!(v["last_log_time"].as_u64(), Some(last_t));
    if end.is_some() {
        assert_ne!(
            v["end"], "complete",
            "python read a truncated file as complete"
        );
    }
}
