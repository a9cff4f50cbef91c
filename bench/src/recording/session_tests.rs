//! Session-level tests: round trip through the `mcap` crate, python's `mcap`, our own
//! streaming reader, truncation, determinism and bounded memory.

use std::collections::BTreeMap;
use std::path::PathBuf;

use base64::Engine as _;
use tankbench_dbc::msg::{self, MESSAGES};
use tankbench_dbc::{CanFrame, TimedFrame};

use super::*;

fn tmp_path(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("tankbench-rec-{}-{name}.mcap", std::process::id()))
}

/// splitmix64: deterministic test data without a rand dependency.
struct Mix(u64);
impl Mix {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
}

/// A bus-like mix: every DBC message with random payloads, plus unknown IDs, wrong DLCs,
/// RTR, error and extended frames; t_ns strictly increasing.
fn frames(n: usize, seed: u64) -> Vec<TimedFrame> {
    let mut rng = Mix(seed);
    let mut t_ns = 1_000_000u64;
    (0..n)
        .map(|i| {
            t_ns += 1 + rng.next() % 20_000_000;
            let data = rng.next().to_le_bytes();
            let pick = rng.next() % 100;
            let frame = if pick < 85 {
                let m = &MESSAGES[i % MESSAGES.len()];
                let mut f = CanFrame::new(m.id, &data[..usize::from(m.dlc)]);
                f.extended = m.extended;
                f
            } else if pick < 89 {
                CanFrame::new(0x123, &data[..(rng.next() % 9) as usize]) // unknown id
            } else if pick < 93 {
                let m = &MESSAGES[(rng.next() as usize) % MESSAGES.len()];
                let dlc = (usize::from(m.dlc) + 1 + (rng.next() % 7) as usize) % 9;
                CanFrame::new(m.id, &data[..dlc]) // wrong dlc (never the DBC one)
            } else if pick < 95 {
                let m = &MESSAGES[0];
                CanFrame {
                    rtr: true,
                    ..CanFrame::new(m.id, &[])
                }
            } else if pick < 97 {
                CanFrame {
                    error: true,
                    ..CanFrame::new(0x4, &data)
                }
            } else {
                CanFrame::try_new(0x18DA_F110, true, &data[..8]).unwrap()
            };
            TimedFrame { t_ns, frame }
        })
        .collect()
}

fn options(chunk_size: usize) -> RecorderOptions {
    let mut scenario = BTreeMap::new();
    scenario.insert("name".to_owned(), "leak_step".to_owned());
    scenario.insert("toml".to_owned(), "[plant]\narea_cm2 = 154\n".to_owned());
    let mut o = RecorderOptions::new(RecordingMode::Lockstep, "lockstep");
    o.metadata.push(("scenario".to_owned(), scenario));
    o.chunk_size = chunk_size;
    o
}

fn record_file(name: &str, input: &[TimedFrame], chunk_size: usize) -> (PathBuf, RecordStats) {
    let path = tmp_path(name);
    let mut rec = SessionRecorder::create(&path, options(chunk_size)).unwrap();
    for tf in input {
        rec.record(tf.t_ns, &tf.frame).unwrap();
    }
    let stats = rec.finish().unwrap();
    (path, stats)
}

/// Physical values of a frame from the DBC metadata (independent of the generated code).
fn expected_values(frame: &CanFrame) -> (&'static str, BTreeMap<String, f64>) {
    let meta = msg::meta_by_id(frame.id, frame.extended).unwrap();
    let le = u64::from_le_bytes(frame.data);
    let mut out = BTreeMap::new();
    for s in meta.signals {
        assert!(
            s.little_endian,
            "test decoder handles Intel signals only ({})",
            s.name
        );
        let mask = if s.size == 64 {
            u64::MAX
        } else {
            (1u64 << s.size) - 1
        };
        let raw = (le >> s.start_bit) & mask;
        let raw = if s.signed && s.size < 64 && raw >> (s.size - 1) == 1 {
            raw as i64 - (1i64 << s.size)
        } else {
            raw as i64
        };
        out.insert(s.name.to_owned(), raw as f64 * s.factor + s.offset);
    }
    (meta.name, out)
}

fn is_decodable(f: &CanFrame) -> bool {
    !f.error && !f.rtr && msg::meta_by_id(f.id, f.extended).is_some_and(|m| m.dlc == f.dlc)
}

#[test]
fn recording_reads_back_through_mcap_crate_with_same_frames_values_and_counts() {
    let input = frames(20_000, 7);
    let (path, stats) = record_file("roundtrip", &input, 64 * 1024);
    let bytes = std::fs::read(&path).unwrap();
    let _ = std::fs::remove_file(&path);

    let mut raw_seen = 0usize;
    let mut decoded_seen = 0u64;
    let mut last_raw: Option<TimedFrame> = None;
    let mut decoded_after_raw = false;
    for m in
        mcap::MessageStream::new_with_options(&bytes, mcap::read::Options::ValidateChunkCrcs.into())
            .unwrap()
    {
        let m = m.unwrap();
        assert_eq!(m.log_time, m.publish_time);
        assert_eq!(m.channel.message_encoding, "json");
        let schema = m.channel.schema.as_ref().unwrap();
        assert_eq!(schema.encoding, "jsonschema");
        let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
        if m.channel.topic == RAW_TOPIC {
            assert_eq!(schema.name, "tankbench.CanFrame");
            if let Some(prev) = last_raw {
                assert!(
                    !is_decodable(&prev.frame) || decoded_after_raw,
                    "decoded message missing for {prev:?}"
                );
            }
            let want = input[raw_seen];
            assert_eq!(m.log_time, want.t_ns);
            assert_eq!(v["id"].as_u64().unwrap(), u64::from(want.frame.id));
            assert_eq!(v["extended"].as_bool().unwrap(), want.frame.extended);
            assert_eq!(v["rtr"].as_bool().unwrap(), want.frame.rtr);
            assert_eq!(v["error"].as_bool().unwrap(), want.frame.error);
            assert_eq!(v["dlc"].as_u64().unwrap(), u64::from(want.frame.dlc));
            assert_eq!(v["interface"].as_str().unwrap(), "lockstep");
            let data = base64::engine::general_purpose::STANDARD
                .decode(v["data"].as_str().unwrap())
                .unwrap();
            assert_eq!(data, want.frame.payload());
            last_raw = Some(want);
            decoded_after_raw = false;
            raw_seen += 1;
        } else {
            let prev = last_raw.expect("a decoded message follows its raw frame");
            assert!(!decoded_after_raw, "two decoded messages for one frame");
            assert!(
                is_decodable(&prev.frame),
                "undecodable frame {prev:?} was decoded"
            );
            assert_eq!(m.log_time, prev.t_ns);
            let (name, want) = expected_values(&prev.frame);
            assert_eq!(m.channel.topic, format!("/can/{name}"));
            assert_eq!(schema.name, format!("tankbench.{name}"));
            let obj = v.as_object().unwrap();
            assert_eq!(obj.len(), want.len());
            for (k, x) in &want {
                let got = obj[k].as_f64().unwrap();
                assert!(
                    (got - x).abs() <= 1e-9 * x.abs().max(1.0),
                    "{name}.{k}: {got} vs {x}"
                );
            }
            decoded_after_raw = true;
            decoded_seen += 1;
        }
    }
    assert_eq!(raw_seen, input.len());
    let decodable = input.iter().filter(|tf| is_decodable(&tf.frame)).count() as u64;
    assert_eq!(decoded_seen, decodable);

    assert_eq!(stats.raw_frames, input.len() as u64);
    assert_eq!(
        stats.per_message.iter().map(|m| m.count).sum::<u64>(),
        decodable
    );
    assert_eq!(stats.undecodable(), input.len() as u64 - decodable);
    assert!(stats.unknown_id > 0 && stats.bad_dlc > 0 && stats.rtr > 0 && stats.error_frames > 0);
    assert!(
        stats.chunks > 5,
        "64 KiB chunks must give several chunks, got {}",
        stats.chunks
    );

    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let st = summary.stats.clone().unwrap();
    assert_eq!(st.message_count, input.len() as u64 + decodable);
    assert_eq!(st.chunk_count, stats.chunks);
    assert_eq!(st.message_start_time, input[0].t_ns);
    assert_eq!(st.message_end_time, input.last().unwrap().t_ns);
    for (id, n) in &st.channel_message_counts {
        let topic = &summary.channels[id].topic;
        let want = if topic == RAW_TOPIC {
            stats.raw_frames
        } else {
            stats.count(topic.trim_start_matches("/can/"))
        };
        assert_eq!(*n, want, "{topic}");
    }
    assert_eq!(summary.attachment_indexes.len(), 1);
    let att = mcap::read::attachment(&bytes, &summary.attachment_indexes[0]).unwrap();
    assert_eq!(att.name, "tank.dbc");
    assert_eq!(att.media_type, "text/x-dbc");
    assert_eq!(att.data.as_ref(), tankbench_dbc::TANK_DBC.as_bytes());
    let md: BTreeMap<String, BTreeMap<String, String>> = summary
        .metadata_indexes
        .iter()
        .map(|i| {
            let m = mcap::read::metadata(&bytes, i).unwrap();
            (m.name, m.metadata)
        })
        .collect();
    assert_eq!(md["tankbench"]["mode"], "lockstep");
    assert_eq!(md["tankbench"]["interface"], "lockstep");
    assert_eq!(md["tankbench"]["version"], env!("CARGO_PKG_VERSION"));
    assert_eq!(md["scenario"]["name"], "leak_step");
}

#[test]
fn session_reader_returns_frames_metadata_attachment_and_statistics() {
    let input = frames(5_000, 11);
    let (path, stats) = record_file("session", &input, 32 * 1024);
    let session = read_session(&path).unwrap();
    let mut stream = session.frames();
    let back: Vec<TimedFrame> = stream.by_ref().collect::<Result<_, _>>().unwrap();
    assert!(stream.is_complete());
    assert_eq!(back, input);
    assert!(session.has_summary());
    let st = session.statistics().unwrap();
    assert_eq!(st.per_topic[RAW_TOPIC], 5_000);
    for m in &stats.per_message {
        assert_eq!(st.per_topic[&format!("/can/{}", m.name)], m.count);
    }
    assert_eq!(st.chunk_count, stats.chunks);
    assert_eq!(
        session.metadata_record("scenario").unwrap()["toml"],
        "[plant]\narea_cm2 = 154\n"
    );
    assert_eq!(
        session.metadata_record("tankbench").unwrap()["mode"],
        "lockstep"
    );
    assert_eq!(
        session.attachments()[0].data,
        tankbench_dbc::TANK_DBC.as_bytes()
    );
    assert_eq!(stats.file_bytes, std::fs::metadata(&path).unwrap().len());
    let _ = std::fs::remove_file(&path);
}

#[test]
fn python_mcap_reader_counts_the_same_messages() {
    let input = frames(8_000, 3);
    let (path, stats) = record_file("python", &input, 64 * 1024);
    let script = r#"
import sys, json
try:
    from mcap.reader import make_reader
except ImportError:
    print("MISSING_MCAP"); sys.exit(3)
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
    let out = std::process::Command::new("python3")
        .arg("-c")
        .arg(script)
        .arg(&path)
        .output()
        .expect("python3 is needed for this test: install python3, then `pip install mcap`");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        !stdout.contains("MISSING_MCAP"),
        "python's mcap package is missing: run `pip install mcap`"
    );
    assert!(
        out.status.success(),
        "python mcap reader failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    assert_eq!(v["counts"][RAW_TOPIC].as_u64().unwrap(), stats.raw_frames);
    for m in &stats.per_message {
        let topic = format!("/can/{}", m.name);
        assert_eq!(v["counts"][&topic].as_u64().unwrap(), m.count, "{topic}");
        assert_eq!(v["stats"][&topic].as_u64().unwrap(), m.count, "{topic}");
    }
    assert_eq!(
        v["counts"].as_object().unwrap().len(),
        stats.per_message.len() + 1
    );
    assert_eq!(v["attachments"], serde_json::json!(["tank.dbc"]));
    assert_eq!(v["metadata"], serde_json::json!(["scenario", "tankbench"]));
    let _ = std::fs::remove_file(&path);
}

#[test]
fn truncated_file_streams_exactly_the_frames_of_complete_chunks() {
    let input = frames(6_000, 5);
    let (path, _) = record_file("truncate-src", &input, 16 * 1024);
    let bytes = std::fs::read(&path).unwrap();
    let _ = std::fs::remove_file(&path);
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let raw_id = summary
        .channels
        .values()
        .find(|c| c.topic == RAW_TOPIC)
        .unwrap()
        .id;
    // Raw frames in each chunk, from the message indexes.
    let per_chunk: Vec<usize> = summary
        .chunk_indexes
        .iter()
        .map(|ci| {
            let idx = summary.read_message_indexes(&bytes, ci).unwrap();
            idx.iter()
                .filter(|(c, _)| c.id == raw_id)
                .map(|(_, e)| e.len())
                .sum()
        })
        .collect();
    assert!(per_chunk.len() >= 6);
    let cut_path = tmp_path("truncate-cut");
    for k in [0usize, 1, 3, per_chunk.len() - 1] {
        let ci = &summary.chunk_indexes[k];
        let complete: usize = per_chunk[..k].iter().sum();
        // 70 % into chunk k, and inside its message indexes.
        for cut in [
            ci.chunk_start_offset + ci.chunk_length * 7 / 10,
            ci.chunk_start_offset + ci.chunk_length + ci.message_index_length / 2,
        ] {
            let keep =
                if cut == ci.chunk_start_offset + ci.chunk_length + ci.message_index_length / 2 {
                    complete + per_chunk[k]
                } else {
                    complete
                };
            std::fs::write(&cut_path, &bytes[..cut as usize]).unwrap();
            let items: Vec<_> = read_frames_streaming(&cut_path).collect();
            let (last, ok) = items.split_last().unwrap();
            let ok: Vec<TimedFrame> = ok.iter().map(|r| *r.as_ref().unwrap()).collect();
            assert_eq!(ok.len(), keep, "cut at byte {cut} in chunk {k}");
            assert_eq!(ok[..], input[..keep]);
            assert!(
                matches!(last, Err(RecordError::Truncated { .. })),
                "{last:?}"
            );
            let session = read_session(&cut_path).unwrap();
            assert!(!session.has_summary());
            assert_eq!(
                session.metadata_record("scenario").unwrap()["name"],
                "leak_step"
            );
            assert_eq!(session.attachments().len(), 1);
        }
    }
    let _ = std::fs::remove_file(&cut_path);
}

#[test]
fn killed_recorder_leaves_every_flushed_chunk_readable() {
    let input = frames(6_000, 9);
    let path = tmp_path("killed");
    let mut opts = options(16 * 1024);
    opts.background_compression = false;
    let mut rec = SessionRecorder::create(&path, opts).unwrap();
    let mut flushed_through = None;
    for (i, tf) in input.iter().enumerate() {
        let before = rec.writer.summary().chunk_count;
        rec.record(tf.t_ns, &tf.frame).unwrap();
        if rec.writer.summary().chunk_count > before {
            flushed_through = Some(i);
        }
    }
    // Simulate a kill: no finish, no Drop, no flush of the open chunk.
    std::mem::forget(rec);
    let items: Vec<_> = read_frames_streaming(&path).collect();
    let (last, ok) = items.split_last().unwrap();
    let ok: Vec<TimedFrame> = ok.iter().map(|r| *r.as_ref().unwrap()).collect();
    let keep = flushed_through.unwrap() + 1;
    assert_eq!(ok[..], input[..keep]);
    assert!(matches!(last, Err(RecordError::Truncated { .. })));
    let _ = std::fs::remove_file(&path);
}

#[test]
fn killed_background_recorder_leaves_a_chunk_aligned_prefix() {
    let input = frames(6_000, 19);
    // Where each chunk ends, in raw frames (same bytes as the inline writer).
    let (ref_path, _) = record_file("killed-bg-ref", &input, 16 * 1024);
    let bytes = std::fs::read(&ref_path).unwrap();
    let _ = std::fs::remove_file(&ref_path);
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let raw_id = summary
        .channels
        .values()
        .find(|c| c.topic == RAW_TOPIC)
        .unwrap()
        .id;
    let mut boundaries = vec![0usize];
    for ci in &summary.chunk_indexes {
        let idx = summary.read_message_indexes(&bytes, ci).unwrap();
        let n: usize = idx
            .iter()
            .filter(|(c, _)| c.id == raw_id)
            .map(|(_, e)| e.len())
            .sum();
        boundaries.push(boundaries.last().unwrap() + n);
    }
    let path = tmp_path("killed-bg");
    let mut rec = SessionRecorder::create(&path, options(16 * 1024)).unwrap();
    for tf in &input {
        rec.record(tf.t_ns, &tf.frame).unwrap();
    }
    std::mem::forget(rec);
    std::thread::sleep(std::time::Duration::from_millis(200));
    let items: Vec<_> = read_frames_streaming(&path).collect();
    let (last, ok) = items.split_last().unwrap();
    let ok: Vec<TimedFrame> = ok.iter().map(|r| *r.as_ref().unwrap()).collect();
    assert!(
        boundaries.contains(&ok.len()),
        "{} frames is not a chunk boundary",
        ok.len()
    );
    assert!(
        ok.len() >= boundaries[boundaries.len().saturating_sub(4)],
        "too few frames: {}",
        ok.len()
    );
    assert_eq!(ok[..], input[..ok.len()]);
    assert!(matches!(last, Err(RecordError::Truncated { .. })));
    let _ = std::fs::remove_file(&path);
}

#[test]
fn dropping_recorder_without_finish_still_writes_the_summary() {
    let input = frames(3_000, 13);
    let path = tmp_path("dropped");
    {
        let mut rec = SessionRecorder::create(&path, options(16 * 1024)).unwrap();
        for tf in &input {
            rec.record(tf.t_ns, &tf.frame).unwrap();
        }
    }
    let session = read_session(&path).unwrap();
    assert!(session.has_summary());
    let back: Vec<TimedFrame> = session.frames().collect::<Result<_, _>>().unwrap();
    assert_eq!(back, input);
    let _ = std::fs::remove_file(&path);
}

#[test]
fn two_recordings_of_the_same_frames_are_byte_identical() {
    let input = frames(10_000, 21);
    let (a, _) = record_file("det-a", &input, 64 * 1024);
    let (b, _) = record_file("det-b", &input, 64 * 1024);
    let (ba, bb) = (std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    let _ = (std::fs::remove_file(&a), std::fs::remove_file(&b));
    assert!(ba.len() > 10_000);
    assert!(ba == bb, "recordings differ");
}

fn record_two_million_frames(background: bool, bound: usize) {
    const CHUNK: usize = 1 << 20;
    let input = frames(4096, 17);
    let mut opts = options(CHUNK);
    opts.background_compression = background;
    let mut rec = SessionRecorder::create(Path::new("/dev/null"), opts).unwrap();
    let mut max_cap = 0;
    let mut t_ns = 0u64;
    for i in 0..2_000_000usize {
        let tf = &input[i % input.len()];
        t_ns += 1_000;
        rec.record(t_ns, &tf.frame).unwrap();
        if i % 4096 == 0 {
            max_cap = max_cap.max(rec.buffer_capacity());
            assert!(
                rec.buffer_capacity() < bound,
                "buffers {} B at frame {i}",
                rec.buffer_capacity()
            );
        }
    }
    let stats = rec.finish().unwrap();
    assert_eq!(stats.raw_frames, 2_000_000);
    assert!(stats.chunks > 100, "{} chunks", stats.chunks);
    assert!(max_cap < bound);
}

#[test]
fn two_million_frames_record_with_bounded_buffers_inline() {
    // One chunk buffer (chunk + one message) with its message index (16 B per message of
    // >= 60 B) + compressor output (compress bound) + scratch, with slack.
    const CHUNK: usize = 1 << 20;
    record_two_million_frames(
        false,
        CHUNK + CHUNK / 2 + zstd::compress_bound(CHUNK + 4096) + 256 * 1024,
    );
}

#[test]
fn two_million_frames_record_with_bounded_buffers_in_background() {
    // Three chunk buffers (open + two in flight) + the worker's compressor output.
    const CHUNK: usize = 1 << 20;
    record_two_million_frames(
        true,
        3 * (CHUNK + CHUNK / 2) + zstd::compress_bound(CHUNK + 4096) + 256 * 1024,
    );
}

#[test]
fn create_error_names_the_path() {
    let p = Path::new("/nonexistent-dir-tankbench/x.mcap");
    let e = SessionRecorder::create(p, options(1 << 20)).err().unwrap();
    assert!(
        e.to_string().contains("/nonexistent-dir-tankbench/x.mcap"),
        "{e}"
    );
}

#[test]
fn non_mcap_file_is_refused_with_its_path() {
    let p = tmp_path("notmcap");
    std::fs::write(&p, b"hello world, not an mcap").unwrap();
    let e = read_session(&p).err().unwrap();
    assert!(matches!(e, RecordError::NotMcap { .. }), "{e}");
    assert!(e.to_string().contains(p.to_str().unwrap()));
    let mut s = read_frames_streaming(&p);
    assert!(matches!(s.next(), Some(Err(RecordError::NotMcap { .. }))));
    assert!(s.next().is_none());
    let _ = std::fs::remove_file(&p);
}
