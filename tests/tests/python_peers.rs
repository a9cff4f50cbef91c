//! tankbench's files read and written by the Python tools users already have: the `mcap`
//! package reads a recording with a mix of good and bad frames, python-can carries a candump
//! export through Vector ASC and back. The peers come from tests/requirements.txt, installed on
//! first use (tests/src/python.rs).

use std::collections::BTreeMap;

use tankbench::candump::{CandumpReader, export_candump};
use tankbench::recording::{RecorderOptions, RecordingMode, SessionRecorder};
use tankbench::testing::synthetic_bus;
use tankbench_dbc::TimedFrame;
use tankbench_tests::{TempDir, python, run_timeout};

/// Installs the pinned peers (the host part of tests/vcan/run-tests runs this before it boots
/// the guest, which has no network) and proves the interpreter imports them.
#[test]
fn python_peers_are_installed_and_import() {
    let mut c = python().command();
    c.args([
        "-c",
        "import can, cantools, mcap; print(can.__version__, cantools.__version__)",
    ]);
    let o = run_timeout(&mut c, std::time::Duration::from_secs(120));
    o.assert_success("python -c 'import can, cantools, mcap'");
    assert!(o.stdout.starts_with("4.6.1 45.1.0"), "{}", o.stdout);
}

fn record(
    path: &std::path::Path,
    frames: &[TimedFrame],
    chunk_size: usize,
) -> tankbench::recording::RecordStats {
    let mut meta = BTreeMap::new();
    meta.insert("name".to_owned(), "synthetic".to_owned());
    let mut opts = RecorderOptions::for_rig(
        &tankbench_rig::RigProfile::bundled(),
        RecordingMode::SocketCan,
        "vcan0",
    );
    opts.metadata.push(("scenario".to_owned(), meta));
    opts.chunk_size = chunk_size;
    let mut rec = SessionRecorder::create(path, opts).expect("create recording");
    for tf in frames {
        rec.record(tf.t_ns, &tf.frame).expect("record");
    }
    rec.finish().expect("finish")
}

#[test]
fn python_mcap_reader_counts_the_same_messages_as_the_recorder_with_bad_frames_in_the_mix() {
    let tmp = TempDir::new("py-mcap");
    let path = tmp.join("s.mcap");
    let input = synthetic_bus(8_000, 3);
    let stats = record(&path, &input, 64 * 1024);
    assert_eq!(stats.raw_frames, input.len() as u64);
    let script = r#"
import sys, json
from mcap.reader import make_reader
counts = {}
with open(sys.argv[1], "rb") as f:
    r = make_reader(f, validate_crcs=True)
    for schema, channel, message in r.iter_messages():
        assert message.log_time == message.publish_time
        json.loads(message.data)
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
    s = r.get_summary()
    stat = {s.channels[k].topic: v for k, v in s.statistics.channel_message_counts.items()}
    atts = [a.name for a in r.iter_attachments()]
    metas = sorted(m.name for m in r.iter_metadata())
print(json.dumps({"counts": counts, "stats": stat, "attachments": atts, "metadata": metas}))
"#;
    let mut c = python().command();
    c.arg("-c").arg(script).arg(&path);
    let o = run_timeout(&mut c, std::time::Duration::from_secs(120));
    o.assert_success("python mcap reader");
    let v: serde_json::Value = serde_json::from_str(o.stdout.trim()).expect("JSON");
    assert_eq!(v["counts"]["/can/raw"].as_u64(), Some(stats.raw_frames));
    assert!(stats.unknown_id + stats.bad_dlc + stats.rtr + stats.error_frames > 0);
    for m in &stats.per_message {
        let topic = format!("/can/{}", m.name);
        assert_eq!(v["counts"][&topic].as_u64(), Some(m.count), "{topic}");
        assert_eq!(v["stats"][&topic].as_u64(), Some(m.count), "{topic}");
    }
    let topics = v["counts"].as_object().expect("counts").len();
    assert_eq!(topics, stats.per_message.len() + 1, "{}", v["counts"]);
    assert_eq!(v["attachments"], serde_json::json!(["tank.dbc"]));
    assert_eq!(v["metadata"], serde_json::json!(["scenario", "tankbench"]));
}

/// Our candump export goes through python-can's candump reader (which must parse every line),
/// its Vector ASC writer and reader, and its candump writer; our reader must parse the result
/// to the same frames with the same time deltas (to the microsecond: python-can keeps float
/// seconds). Error frames are left out: ASC keeps no error class.
#[test]
fn candump_export_round_trips_through_python_can_and_vector_asc() {
    let tmp = TempDir::new("py-asc");
    let frames: Vec<TimedFrame> = synthetic_bus(400, 11)
        .into_iter()
        .filter(|tf| !tf.frame.error)
        .map(|tf| TimedFrame {
            t_ns: 1_436_509_052_249_713_000 + tf.t_ns / 1000 * 1000,
            frame: tf.frame,
        })
        .collect();
    let mcap = tmp.join("s.mcap");
    record(&mcap, &frames, 1 << 20);
    let log = tmp.join("s.log");
    let n = export_candump(&mcap, Some(&log), None).expect("export");
    assert_eq!(n, frames.len() as u64);
    let asc = tmp.join("s.asc");
    let back = tmp.join("back.log");
    let mut c = python().command();
    c.arg("tests/py/asc_roundtrip.py")
        .arg(&log)
        .arg(&asc)
        .arg(&back);
    let o = run_timeout(&mut c, std::time::Duration::from_secs(120));
    o.assert_success("tests/py/asc_roundtrip.py");
    let v: serde_json::Value = serde_json::from_str(o.stdout.trim()).expect("JSON");
    assert_eq!(
        v["read"].as_u64(),
        Some(frames.len() as u64),
        "python-can read"
    );
    assert_eq!(v["asc"].as_u64(), Some(frames.len() as u64), "through ASC");
    let got: Vec<TimedFrame> = CandumpReader::open(&back)
        .expect("open")
        .map(|r| r.expect("python-can's candump parses").frame)
        .collect();
    assert_eq!(got.len(), frames.len());
    for (i, (g, w)) in got.iter().zip(&frames).enumerate() {
        assert_eq!(g.frame, w.frame, "frame {i}");
        let dg = g.t_ns as i64 - got[0].t_ns as i64;
        let dw = w.t_ns as i64 - frames[0].t_ns as i64;
        assert!(
            (dg - dw).abs() <= 1_000,
            "time delta of frame {i}: {dg} vs {dw} ns"
        );
    }
}
